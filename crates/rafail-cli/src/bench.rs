//! `rafail bench`: a timing certificate for one task's detector on this machine. Runs the
//! compiled detector on worst-case observations (synthetic, or recorded frames of a store) at a
//! chosen instruction-set level on one or more threads, and reports p50, p99, p99.9 and the
//! maximum tick time against the task's deadline, with the margin and a verdict, as text and as
//! JSON. `--calibrate` times every compiled task instead and writes a machine file: the
//! detector's worst-case throughput on this machine, which `RAFAIL_MACHINE=FILE cargo build`
//! checks every task's budget against (`rafail_spec::machine`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use crate::fail;

use rafail::runtime::SimdLevel;
use rafail::runtime::bundle::Bundle;
use rafail::runtime::cost::TickCost;
use rafail::runtime::observation::Observation;
use rafail::runtime::report::TickStatus;
use rafail::runtime::schedule::Slot;
use rafail::runtime::synthetic::{self, SceneSpec};
use rafail_data::EpisodeStore;

/// Most timed ticks of one run (8 bytes of memory each).
const MAX_TICKS: usize = 10_000_000;
/// Observations cycled through (synthetic ones, or the first frames of a store).
const OBSERVATIONS: usize = 64;

/// Options of `rafail bench`.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Task (compiled into this build).
    #[arg(long, required_unless_present = "calibrate")]
    pub task: Option<String>,
    /// Time every compiled task and write a machine file (to `--out`, default
    /// `rafail-machine.toml`) for the build's budget check instead of one task's certificate.
    #[arg(long, conflicts_with_all = ["task", "model", "data"])]
    pub calibrate: bool,
    /// Instruction-set level of the encoder's kernels (default: the best this CPU has).
    #[arg(long, value_parser = ["portable", "avx2", "avx512"])]
    pub level: Option<String>,
    /// Threads sharing each tick's relationships (this one included; workers started once,
    /// before the first tick). Reports are bit-identical to one thread.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Pin the threads to these cores, one per thread, the benchmarking thread first
    /// (for example `--pin 2,3`; Linux).
    #[arg(long, value_delimiter = ',')]
    pub pin: Option<Vec<usize>>,
    /// Timed ticks (1 to 10^7).
    #[arg(long, default_value_t = 10_000)]
    pub ticks: usize,
    /// Untimed ticks before them (caches, page faults, frequency).
    #[arg(long, default_value_t = 200)]
    pub warmup: usize,
    /// Model bundle of the task (default: seeded random weights; the time does not depend on
    /// the weights' values).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Episode store of the task whose first frames are replayed instead of synthetic
    /// observations (importance and progress withheld, so the estimator runs every tick).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Where the JSON certificate goes (default `rafail-bench-<task>.json`), or with
    /// `--calibrate` the machine file (default `rafail-machine.toml`).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Tick-time quantiles of one run, in nanoseconds.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Quantiles {
    p50: u64,
    p99: u64,
    p999: u64,
    max: u64,
    mean: f64,
}

impl Quantiles {
    /// Nearest-rank quantiles of `times` (sorted here; not empty).
    fn of(times: &mut [u64]) -> Quantiles {
        times.sort_unstable();
        let rank =
            |q: f64| times[((q * times.len() as f64).ceil() as usize).clamp(1, times.len()) - 1];
        Quantiles {
            p50: rank(0.5),
            p99: rank(0.99),
            p999: rank(0.999),
            max: times[times.len() - 1],
            mean: times.iter().map(|&t| t as f64).sum::<f64>() / times.len() as f64,
        }
    }
}

/// Runs `rafail bench`. Exit status 0 when the worst tick met the deadline (with
/// `--calibrate`: when the machine file was written), 1 when it did not (or on an error).
pub fn run(args: &BenchArgs) -> ExitCode {
    if !(1..=MAX_TICKS).contains(&args.ticks) {
        return fail(&format!("--ticks {}: must be 1 to {MAX_TICKS}", args.ticks));
    }
    if args.warmup > MAX_TICKS {
        return fail(&format!(
            "--warmup {}: must be at most {MAX_TICKS}",
            args.warmup
        ));
    }
    let level = match chosen_level(args.level.as_deref()) {
        Ok(level) => level,
        Err(message) => return fail(&message),
    };
    // Read once per run, for the record.
    let cpu = cpu_model();
    if args.calibrate {
        return calibrate(args, level, &cpu);
    }
    let Some(task_name) = args.task.as_deref() else {
        return fail("--task is required (or --calibrate)");
    };
    let certificate = match certify(args, task_name, level, &cpu) {
        Ok(certificate) => certificate,
        Err(message) => return fail(&message),
    };
    print!("{}", certificate.text());
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("rafail-bench-{task_name}.json")));
    let json = match serde_json::to_string_pretty(&certificate.json()) {
        Ok(json) => json,
        Err(e) => return fail(&format!("cannot encode the certificate: {e}")),
    };
    if let Err(e) = std::fs::write(&out, json + "\n") {
        return fail(&format!("{}: cannot write: {e}", out.display()));
    }
    println!("wrote {}", out.display());
    if certificate.meets() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}

/// Times every compiled task and writes the machine file.
fn calibrate(args: &BenchArgs, level: SimdLevel, cpu: &str) -> ExitCode {
    let mut certificates = Vec::new();
    for task in rafail::TASKS {
        match certify(args, task.name, level, cpu) {
            Ok(certificate) => {
                println!(
                    "calibrate: {}: p99.9 {:.3} ms, {:.1} GFLOP/s at p99.9",
                    task.name,
                    ms(certificate.quantiles.p999 as f64),
                    certificate.p999_throughput() / 1e9
                );
                certificates.push(certificate);
            }
            Err(message) => return fail(&format!("{}: {message}", task.name)),
        }
    }
    let Some(text) = machine_file(&certificates) else {
        return fail("no task is compiled into this build");
    };
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("rafail-machine.toml"));
    if let Err(e) = std::fs::write(&out, text) {
        return fail(&format!("{}: cannot write: {e}", out.display()));
    }
    println!(
        "wrote {} (check budgets with RAFAIL_MACHINE={} cargo build)",
        out.display(),
        out.display()
    );
    ExitCode::SUCCESS
}

/// The machine file of a calibration run: the worst-case throughput is the lowest over the
/// tasks of the operations of a worst tick over its p99.9 time. `None` without certificates.
fn machine_file(certificates: &[Certificate]) -> Option<String> {
    let first = certificates.first()?;
    let worst = certificates
        .iter()
        .map(Certificate::p999_throughput)
        .fold(f64::INFINITY, f64::min);
    // TOML basic strings: keep printable ASCII without quotes and backslashes.
    let cpu: String = first
        .cpu
        .chars()
        .filter(|c| c.is_ascii_graphic() && *c != '"' && *c != '\\' || *c == ' ')
        .take(200)
        .collect();
    let mut text = format!(
        "# rafail machine file: the detector's measured worst-case throughput on one machine.\n\
         # Written by `rafail bench --calibrate` ({} timed ticks per task after {} warm-up).\n\
         # RAFAIL_MACHINE=<this file> cargo build checks every task's predicted worst tick\n\
         # against its deadline less budget.deadline_margin.\n\
         [machine]\n\
         cpu = \"{cpu}\"\n\
         level = \"{}\"\n\
         threads = {}\n\
         # Operations per second (as `rafail tasks` counts them) at the p99.9 tick time, the\n\
         # lowest over the tasks below.\n\
         worst_case_flops = {:e}\n",
        first.ticks,
        first.warmup,
        first.level.as_str(),
        first.threads,
        worst.floor()
    );
    for c in certificates {
        text.push_str(&format!(
            "\n[[calibrated]]\ntask = \"{}\"\np999_ms = {:.4}\nflops = {:e}\n",
            c.task.name,
            ms(c.quantiles.p999 as f64),
            c.p999_throughput().floor()
        ));
    }
    Some(text)
}

/// Times `task_name`'s detector as `args` say, on the CPU `cpu` (for the record).
fn certify(
    args: &BenchArgs,
    task_name: &str,
    level: SimdLevel,
    cpu: &str,
) -> Result<Certificate, String> {
    rafail::with_task!(task_name, t => {
        let mut detector = match t::Detector::boxed(&t::TASK) {
            Ok(detector) => detector,
            Err(e) => return Err(e.to_string()),
        };
        let bundle = match &args.model {
            Some(path) => read_bundle(path)?,
            None => Bundle::random(&t::TASK, 1),
        };
        if bundle.task != t::TASK.name {
            return Err(format!("the bundle is for task `{}`, not `{task_name}`", bundle.task));
        }
        if let Err(e) = detector.load_bundle(&bundle) {
            return Err(e.to_string());
        }
        if !detector.set_simd_level(level) {
            return Err(format!("level {} is not supported here", level.as_str()));
        }
        let mut workers = match (args.threads, &args.pin) {
            (1, None) => None,
            (threads, pin) => match detector.start_workers(threads, pin.as_deref()) {
                Ok(workers) => Some(workers),
                Err(e) => return Err(format!("--threads {threads}: {e}")),
            },
        };
        let mut observations: Vec<Box<t::Observation>> = match &args.data {
            None => {
                let spec = SceneSpec { importance: None, progress: None, ..SceneSpec::full(&t::TASK) };
                (0..OBSERVATIONS as u64)
                    .map(|i| {
                        let mut obs = Box::new(t::Observation::default());
                        synthetic::fill(&mut obs, &t::TASK, &spec, 9, i + 1, 0);
                        obs
                    })
                    .collect()
            }
            Some(path) => recorded(path, &t::TASK)?,
        };

        let frames = observations.len();
        let mut seq = 0_u64;
        let mut tick = |detector: &mut t::Detector| -> Result<u64, String> {
            seq += 1;
            let obs = &mut observations[seq as usize % frames];
            obs.seq = seq; // a fresh observation every tick (never stale)
            let slot = Slot { tick: seq, release_ns: 0 };
            let start = Instant::now();
            let report = match workers.as_mut() {
                Some(workers) => detector.evaluate_parallel(Some(&**obs), slot, workers),
                None => detector.evaluate(Some(&**obs), slot),
            };
            let ns = start.elapsed().as_nanos() as u64;
            match report.status {
                TickStatus::Evaluated => Ok(ns),
                other => Err(format!("tick {seq}: status {other:?}")),
            }
        };
        for _ in 0..args.warmup {
            tick(&mut detector)?;
        }
        let mut times = Vec::with_capacity(args.ticks);
        for _ in 0..args.ticks {
            times.push(tick(&mut detector)?);
        }
        let over = times.iter().filter(|&&ns| ns > t::DEADLINE_NS).count();
        let quantiles = Quantiles::of(&mut times);
        let source = match &args.data {
            None => format!("synthetic worst case ({} points, every relationship observed, estimator run)", t::OBSERVATION_POINTS),
            Some(path) => format!("{frames} frames of {} (estimator run)", path.display()),
        };
        let certificate = Certificate {
            task: &t::TASK,
            level,
            threads: args.threads,
            ticks: args.ticks,
            warmup: args.warmup,
            source,
            cpu: cpu.to_owned(),
            quantiles,
            over,
            cost: TickCost::of(&t::TASK),
        };
        Ok(certificate)
    }, _ => Err(format!(
        "task `{task_name}` is not compiled into this build (compiled: {})",
        rafail::TASKS.iter().map(|t| t.name).collect::<Vec<_>>().join(", ")
    )))
}

/// The first [`OBSERVATIONS`] frames of the store at `path` as observations of `task`, without
/// importance and progress (the estimator runs).
fn recorded<const N: usize, const R: usize>(
    path: &Path,
    task: &'static rafail::TaskTable,
) -> Result<Vec<Box<Observation<N, R>>>, String> {
    let store = EpisodeStore::open_for_task(path, task).map_err(|e| e.to_string())?;
    let mut frames = Vec::with_capacity(OBSERVATIONS);
    for episode in 0..store.len() {
        let data = rafail_train::data::load_episode(task, &store, episode)?;
        for step in 0..data.frames.min(OBSERVATIONS - frames.len()) {
            let mut obs = Box::new(Observation::<N, R>::default());
            rafail_train::replay::fill_observation(&mut obs, &data, step, 0, None);
            frames.push(obs);
        }
        if frames.len() == OBSERVATIONS {
            break;
        }
    }
    if frames.is_empty() {
        return Err(format!("{}: the store has no frames", path.display()));
    }
    Ok(frames)
}

/// The level asked for, or the best one here; an error naming the best level when this CPU
/// lacks the one asked for.
fn chosen_level(asked: Option<&str>) -> Result<SimdLevel, String> {
    let best = SimdLevel::detect();
    let Some(name) = asked else {
        return Ok(best);
    };
    let level = SimdLevel::ALL
        .into_iter()
        .find(|level| level.as_str() == name)
        .ok_or_else(|| format!("--level {name}: unknown (portable, avx2, avx512)"))?;
    if level.is_supported() {
        Ok(level)
    } else {
        Err(format!(
            "--level {name}: this CPU does not support it (best here: {})",
            best.as_str()
        ))
    }
}

fn read_bundle(path: &Path) -> Result<Bundle, String> {
    let bytes = crate::input::read_bounded(path, crate::input::MAX_MODEL_BYTES, "model bundle")?;
    Bundle::from_bytes(&bytes).map_err(|e| format!("{}: {e}", path.display()))
}

/// The CPU's model name (Linux), for the record.
fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| {
            info.lines()
                .find_map(|line| line.strip_prefix("model name"))
                .and_then(|rest| rest.split_once(':'))
                .map(|(_, name)| name.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown".to_owned())
}

/// What one run measured, against the task's deadline.
struct Certificate {
    task: &'static rafail::TaskTable,
    level: SimdLevel,
    threads: usize,
    ticks: usize,
    warmup: usize,
    source: String,
    cpu: String,
    quantiles: Quantiles,
    over: usize,
    cost: TickCost,
}

fn ms(ns: f64) -> f64 {
    ns / 1e6
}

impl Certificate {
    fn deadline_ns(&self) -> u64 {
        self.task.budget.deadline_ns
    }

    /// The worst timed tick finished within the deadline.
    fn meets(&self) -> bool {
        self.quantiles.max <= self.deadline_ns()
    }

    /// Deadline minus the worst tick (negative when it missed).
    fn margin_ns(&self) -> f64 {
        self.deadline_ns() as f64 - self.quantiles.max as f64
    }

    /// Sustained operations per second at the p99.9 tick (what a machine file records).
    fn p999_throughput(&self) -> f64 {
        self.cost.worst_tick() as f64 * 1e9 / self.quantiles.p999.max(1) as f64
    }

    /// Sustained operations per second at the median tick.
    fn median_throughput(&self) -> f64 {
        self.cost.worst_tick() as f64 * 1e9 / self.quantiles.p50.max(1) as f64
    }

    fn text(&self) -> String {
        let q = &self.quantiles;
        let deadline = self.deadline_ns() as f64;
        let verdict = if self.meets() {
            "MEETS the deadline"
        } else {
            "MISSES the deadline"
        };
        format!(
            "rafail bench: {}, level {}, {} thread(s), {} ticks after {} warm-up; {}\n\
             \x20 cpu: {}\n\
             \x20 tick time: p50 {:.3} ms, p99 {:.3} ms, p99.9 {:.3} ms, max {:.3} ms (mean {:.3} ms)\n\
             \x20 deadline {} ms: margin {:.3} ms at the maximum ({:.1}% of the deadline), {} tick(s) over\n\
             \x20 work: {:.1} MFLOP per tick, {:.1} GFLOP/s at the median (the deadline needs {:.1})\n\
             \x20 verdict: {verdict} on this machine (worst of {} ticks)\n",
            self.task.name,
            self.level.as_str(),
            self.threads,
            self.ticks,
            self.warmup,
            self.source,
            self.cpu,
            ms(q.p50 as f64),
            ms(q.p99 as f64),
            ms(q.p999 as f64),
            ms(q.max as f64),
            ms(q.mean),
            ms(deadline),
            ms(self.margin_ns()),
            100.0 * self.margin_ns() / deadline,
            self.over,
            self.cost.worst_tick() as f64 / 1e6,
            self.median_throughput() / 1e9,
            self.cost.required_per_second(self.deadline_ns()) / 1e9,
            self.ticks,
        )
    }

    fn json(&self) -> serde_json::Value {
        let q = &self.quantiles;
        serde_json::json!({
            "task": self.task.name,
            "spec_hash": format!("{:016x}", self.task.spec_hash),
            "rafail_version": env!("CARGO_PKG_VERSION"),
            "cpu": self.cpu,
            "level": self.level.as_str(),
            "threads": self.threads,
            "ticks": self.ticks,
            "warmup": self.warmup,
            "observations": self.source,
            "deadline_ms": ms(self.deadline_ns() as f64),
            "p50_ms": ms(q.p50 as f64),
            "p99_ms": ms(q.p99 as f64),
            "p999_ms": ms(q.p999 as f64),
            "max_ms": ms(q.max as f64),
            "mean_ms": ms(q.mean),
            "ticks_over_deadline": self.over,
            "margin_ms": ms(self.margin_ns()),
            "margin_fraction": self.margin_ns() / self.deadline_ns() as f64,
            "flop_per_tick": self.cost.worst_tick(),
            "gflops_at_median": self.median_throughput() / 1e9,
            "gflops_needed": self.cost.required_per_second(self.deadline_ns()) / 1e9,
            "verdict": if self.meets() { "meets" } else { "misses" },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_are_nearest_rank() {
        let mut times: Vec<u64> = (1..=1000).rev().collect();
        let q = Quantiles::of(&mut times);
        assert_eq!((q.p50, q.p99, q.p999, q.max), (500, 990, 999, 1000));
        assert!((q.mean - 500.5).abs() < 1e-9);
        let q = Quantiles::of(&mut [7]);
        assert_eq!((q.p50, q.p99, q.p999, q.max), (7, 7, 7, 7));
    }

    #[test]
    fn levels_are_named_and_checked() {
        assert_eq!(chosen_level(Some("portable")), Ok(SimdLevel::Portable));
        assert_eq!(chosen_level(None), Ok(SimdLevel::detect()));
        assert!(chosen_level(Some("neon")).unwrap_err().contains("unknown"));
        for level in SimdLevel::ALL.into_iter().filter(|l| !l.is_supported()) {
            let message = chosen_level(Some(level.as_str())).unwrap_err();
            assert!(message.contains("does not support"), "{message}");
        }
    }
}
