//! `rafail run` (replay stored episodes through the detector on a logical 10 Hz clock) and
//! `rafail model random` (a seeded, untrained bundle to try the pipeline before training).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use crate::fail;

use rafail::runtime::bundle::Bundle;
use rafail::runtime::observation::Observation;
use rafail::runtime::report::TickReport;
use rafail::runtime::report::TickStatus;
use rafail::runtime::schedule::Slot;
use rafail_data::EpisodeStore;
use rafail_node::record::Recorder;
use rafail_node::replay::{EpisodeFrames, Labels};
use rafail_node::tap::{AlarmRecord, FrameTap, TickRecord};
use rafail_node::wire::Faults;

/// Options of `rafail run`.
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// Model bundle (`.rafail` file: magic, version, task, spec hash, weights, CRC).
    #[arg(long)]
    pub model: PathBuf,
    /// Episode store (zarr) of the bundle's task.
    #[arg(long)]
    pub data: PathBuf,
    /// Replay only this episode (default: all).
    #[arg(long)]
    pub episode: Option<usize>,
    /// Per-tick output: `table` (readable) or `jsonl` (one JSON TickReport per line).
    #[arg(long, default_value = "table", value_parser = ["table", "jsonl"])]
    pub format: String,
    /// Where importance and progress come from: `estimator` (the bundle's auxiliary estimator,
    /// as with a policy without auxiliary heads), `store` (the store's ground-truth
    /// data/importance and data/progress) or `policy` (data/policy_importance and
    /// data/policy_progress: what the learned policy's own heads said, `rafail sim --policy`).
    #[arg(long, default_value = "estimator", value_parser = ["estimator", "store", "policy"])]
    pub labels: String,
    /// Who computes the networks: `native` (the no-allocation engine) or `ort` (the bundle
    /// exported to ONNX and run by onnxruntime; needs `bash scripts/setup-onnxruntime.sh`).
    /// Everything else (sampling, gating, latch) is the engine's either way.
    #[arg(long, default_value = "native", value_parser = ["native", "ort"])]
    pub backend: String,
    /// onnxruntime intra-op threads (`--backend ort`; 1 to 256).
    #[arg(long, default_value_t = 1, value_parser = crate::count_from(1, crate::MAX_THREADS))]
    pub threads: usize,
    /// Record every observation (points per entity), tick report and alarm to this MCAP file
    /// (Foxglove opens it; `rafail replay --mcap` plays it into a node). Log times are the
    /// logical clock's, episodes one after another.
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<PathBuf>,
    /// Replace an existing --record file.
    #[arg(long)]
    pub force: bool,
}

/// Runs `rafail run`.
pub fn run(args: &RunArgs) -> ExitCode {
    let bytes = match crate::input::read_bounded(
        &args.model,
        crate::input::MAX_MODEL_BYTES,
        "model bundle",
    ) {
        Ok(bytes) => bytes,
        Err(e) => return fail(&e),
    };
    let bundle = match Bundle::from_bytes(&bytes) {
        Ok(bundle) => bundle,
        Err(e) => return fail(&format!("{}: {e}", args.model.display())),
    };
    let task_name = bundle.task.clone();
    rafail::with_task!(task_name.as_str(), t => {
        let mut detector = match t::Detector::boxed(&t::TASK) {
            Ok(detector) => detector,
            Err(e) => return fail(&e.to_string()),
        };
        if let Err(e) = detector.load(&bytes) {
            return fail(&format!("{}: {e}", args.model.display()));
        }
        let mut onnx = if args.backend == "ort" {
            let options = rafail_ort::OrtOptions { intra_threads: args.threads, ..Default::default() };
            match rafail_ort::OrtNetworks::from_bundle(&t::TASK, &bundle, &options) {
                Ok(networks) => Some(networks),
                Err(e) => return fail(&format!("{}: {e}", args.model.display())),
            }
        } else {
            None
        };
        let store = match EpisodeStore::open_for_task(&args.data, &t::TASK) {
            Ok(store) => store,
            Err(e) => return fail(&e.to_string()),
        };
        let episodes: Vec<usize> = match args.episode {
            Some(e) if e < store.len() => vec![e],
            Some(e) => return fail(&format!("{}: episode {e} does not exist (the store has {})", args.data.display(), store.len())),
            None => (0..store.len()).collect(),
        };
        let mut recorder = match args.record.as_deref().map(|path| open_recording(path, args.force, &t::TASK)).transpose() {
            Ok(recorder) => recorder,
            Err(e) => return fail(&e),
        };
        // Log time of the next recorded step: the episodes follow each other on one timeline.
        let mut log_ns = 0_u64;
        let labels = Labels::from_name(&args.labels).unwrap_or_default();
        let names: Vec<&str> = t::TASK.relationships.iter().map(|r| r.name).collect();
        let mut observation = Box::new(t::Observation::default());
        let mut alarms = 0;
        for episode in episodes {
            // Filled exactly as `rafail replay` fills the observations it publishes.
            let frames = match EpisodeFrames::load(&store, episode, labels) {
                Ok(frames) => frames,
                Err(e) => return fail(&e.to_string()),
            };
            if labels != Labels::Estimator && !frames.has_labels() {
                return fail(&format!("{}: --labels {} needs {}", args.data.display(), labels.name(), labels.arrays()));
            }
            let steps = frames.steps();
            detector.reset();
            if args.format == "table" {
                println!("episode {episode} ({steps} steps)");
                println!("  tick  status     progress  {}", names.iter().map(|n| format!("{n:>22}")).collect::<String>());
            }
            for step in 0..steps {
                // Logical clock: one period per step, as recorded at the task's rate.
                let stamp = step as u64 * t::PERIOD_NS;
                frames.fill(step, t::PERIOD_NS, labels, &mut observation);
                let slot = Slot { tick: step as u64, release_ns: stamp };
                let report = match onnx.as_mut() {
                    None => detector.evaluate(Some(&observation), slot),
                    Some(networks) => {
                        let report = detector.evaluate_with(Some(&observation), slot, networks);
                        if report.status == TickStatus::InferenceFailed {
                            let why = networks.last_error().map(ToString::to_string).unwrap_or_default();
                            return fail(&format!("episode {episode} step {step}: {why}"));
                        }
                        report
                    }
                };
                if let Some(recorder) = recorder.as_mut() {
                    record_step(recorder, episode, &observation, report, names.as_slice(), log_ns + stamp);
                }
                if args.format == "jsonl" {
                    match serde_json::to_string(report) {
                        Ok(line) => println!("{{\"episode\":{episode},\"report\":{line}}}"),
                        Err(e) => return fail(&format!("cannot encode report: {e}")),
                    }
                } else {
                    let cells: String = report
                        .relationships
                        .iter()
                        .map(|rel| {
                            let mark = if rel.fired { '!' } else if rel.observed { ' ' } else { '-' };
                            format!("{:>9.3}/{:<9.3}{mark}{:>2}", rel.score, rel.threshold, "")
                        })
                        .collect();
                    println!("  {:>4}  {:<9}  {:>8.3}  {cells}", report.tick, format!("{:?}", report.status), report.progress);
                }
            }
            let verdict = match detector.alarm() {
                Some(alarm) => {
                    alarms += 1;
                    format!(
                        "FAILURE at step {} (relationship {}, score/threshold {:.2})",
                        alarm.tick,
                        names.get(usize::from(alarm.relationship)).copied().unwrap_or("?"),
                        alarm.ratio
                    )
                }
                None => "no alarm".to_owned(),
            };
            log_ns += steps as u64 * t::PERIOD_NS;
            if args.format == "jsonl" {
                eprintln!("episode {episode}: {verdict}");
            } else {
                println!("episode {episode}: {verdict}");
            }
        }
        if args.format == "table" {
            println!("{alarms} episode(s) with an alarm");
        }
        if let (Some(recorder), Some(path)) = (recorder, &args.record) {
            match recorder.finish() {
                Ok(s) => eprintln!("recorded {} observations, {} reports and {} alarm(s) to {}", s.frames, s.ticks, s.alarms, path.display()),
                Err(e) => return fail(&e.to_string()),
            }
        }
        ExitCode::SUCCESS
    }, _ => fail(&format!(
        "{}: the bundle is for task `{task_name}`, which is not compiled into this build (compiled: {})",
        args.model.display(),
        rafail::TASKS.iter().map(|t| t.name).collect::<Vec<_>>().join(", ")
    )))
}

/// Creates the `--record` file (refusing to replace one without `--force`).
fn open_recording(
    path: &Path,
    force: bool,
    task: &'static rafail::TaskTable,
) -> Result<Recorder, String> {
    crate::output::check_new_file(path, force)?;
    Recorder::create(path, task).map_err(|e| e.to_string())
}

/// Records one step of `rafail run`: its observation, its report and, on the tick the episode's
/// alarm latched, the alarm.
fn record_step<const N: usize, const R: usize>(
    recorder: &mut Recorder,
    episode: usize,
    observation: &Observation<N, R>,
    report: &TickReport<R>,
    names: &[&str],
    log_ns: u64,
) {
    let episode = u32::try_from(episode).ok();
    recorder.frame(&FrameTap::of(observation, episode), log_ns);
    recorder.tick(
        &TickRecord::new(episode, report, &Faults::default()),
        log_ns,
    );
    if let Some(alarm) = report.alarm.filter(|a| a.tick == report.tick) {
        let record = AlarmRecord {
            episode,
            alarm,
            stamp_ns: observation.stamp_ns,
            relationship: names
                .get(usize::from(alarm.relationship))
                .copied()
                .unwrap_or("?")
                .to_owned(),
        };
        recorder.alarm(&record, log_ns);
    }
}

/// Runs `rafail model random`: writes a bundle with seeded random (untrained) weights.
pub fn random_model(task: &str, seed: u64, out: &Path, force: bool) -> ExitCode {
    let Some(table) = rafail::task(task) else {
        return fail(&format!("task `{task}` is not compiled into this build"));
    };
    if let Err(e) = crate::output::refuse_existing(out, force) {
        return fail(&e);
    }
    if let Err(e) = Bundle::random(table, seed).write_file(out) {
        return fail(&format!("{}: cannot write: {e}", out.display()));
    }
    println!(
        "wrote {} (task {task}, seed {seed}; random untrained weights, for trying the pipeline)",
        out.display()
    );
    ExitCode::SUCCESS
}
