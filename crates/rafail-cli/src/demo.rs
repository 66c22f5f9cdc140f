//! `rafail demo`: the main job on the built-in default. Generates the simulated benchmark for
//! every compiled task, trains each task's detector on its demonstrations (tasks in parallel),
//! exports the bundles to ONNX, evaluates on the rollouts and writes one report; prints the
//! overall table and the report's path.
//!
//! Layout under `--out`: `<task>/demos.zarr`, `<task>/rollouts.zarr`, `<task>/fresh-demos.zarr`
//! (demonstrations never trained or calibrated on: the measured false-alarm rate),
//! `<task>/model.rfb`, `<task>/model.untrained-encoder.rfb` (the random-encoder row's bundle),
//! `<task>/training-report/`, `<task>/onnx/`, and `report/` (the evaluation). With `--seeds`,
//! that layout once per seed under `seed-<N>/`, and the summary over the seeds in
//! `replicates.csv` and `replicates.md` (see `rafail_eval::replicates`). A finished seed also
//! leaves `seed-<N>/finished.json` and `seed-<N>/evals.postcard`, which `--resume` keeps
//! (`crate::finished`).
//!
//! Seeds: `--seeds frozen` is the evaluation set ([`FROZEN_SEEDS`], [`FROZEN_ROLLOUTS`] rollouts
//! per task): for reporting only. Designs, defaults and hyperparameters are chosen on the
//! development seeds (7, 8, 9), never on the frozen ones, so the frozen-seed numbers stay an
//! estimate of what the shipped detector does on benchmarks nobody tuned it on.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Mutex, PoisonError};
use std::time::Instant;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use rafail::runtime::bundle::Bundle;
use rafail::runtime::tables::TaskTable;
use rafail_sim::generate::{Counts, generate};
use rafail_sim::scenario::Scenario;
use rafail_train::{Preferences, TrainConfig};

use crate::fail;

/// Arguments of `rafail demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output directory (with `--force`, what an earlier run wrote there is replaced: the task
    /// directories, `report`, `seed-N` and the replicate tables; other files stay).
    #[arg(long, default_value = "rafail-demo")]
    out: PathBuf,
    /// A small run for tests and a first look (4 demonstrations, 6 rollouts and 2 fresh
    /// demonstrations per task, short training): minutes instead of a quarter hour, numbers not
    /// meaningful.
    #[arg(long)]
    quick: bool,
    /// Seed of the benchmark and of training.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Replicates: the whole demo once per seed (comma-separated, e.g. `7,8,9`, the development
    /// seeds; each under `seed-<N>/`, about a quarter hour each), then every row's overall
    /// balanced accuracy over the seeds (per seed, mean with a 95% bootstrap interval over
    /// seeds and rollouts, std, range, seeds it was best on, paired difference to the best
    /// baseline with its interval) in `replicates.csv` and `replicates.md`. `frozen`: the
    /// evaluation set, seeds 101-105 with 120 rollouts and 100 fresh demonstrations per task
    /// (unless `--rollouts`, `--fresh-demos`), for reporting only: never choose a design, a
    /// default or a hyperparameter on them (develop on 7-9).
    #[arg(long, value_parser = parse_seeds, conflicts_with = "seed")]
    seeds: Option<SeedSet>,
    /// Demonstrations per task (default 12, `--quick` 4; at most 10000).
    #[arg(long, allow_negative_numbers = true, value_parser = crate::sim::bounded_count(0, crate::sim::MAX_EPISODES))]
    demos: Option<usize>,
    /// Rollouts per task (default 60, `--seeds frozen` 120, `--quick` 6; at most 10000).
    #[arg(long, allow_negative_numbers = true, value_parser = crate::sim::bounded_count(0, crate::sim::MAX_EPISODES))]
    rollouts: Option<usize>,
    /// Fresh demonstrations per task (`fresh-demos.zarr`, never trained or calibrated on), on
    /// which the detector's false-alarm rate is measured with a 95% interval per calibration
    /// rule (default 30: an interval about 25 points wide per task at a 10% rate; `--seeds
    /// frozen` 100: about 13 points; `--quick` 2; 0: none; at most 10000).
    #[arg(long, allow_negative_numbers = true, value_parser = crate::sim::bounded_count(0, crate::sim::MAX_EPISODES))]
    fresh_demos: Option<usize>,
    /// Only these tasks (repeatable; default: every compiled task).
    #[arg(long = "task")]
    tasks: Vec<String>,
    /// Replace an existing output directory.
    #[arg(long)]
    force: bool,
    /// Leave out the Scene ablation and the OOD baselines (RND, PCA-kmeans, logpZO, logpO).
    #[arg(long)]
    no_baselines: bool,
    /// The policy benchmark: each task's rollouts come from the learned point-cloud policy
    /// trained on its demonstrations (`<task>/policy.rfp`, closed loop from varied scenes as
    /// `rafail sim --policy`), and the evaluation adds the rows that read the policy (the OOD
    /// baselines on its embedding, ACE, FIPER, the detector fed by its heads), as
    /// `rafail eval --policy`. Without it the rollouts are the scripted controller's.
    #[arg(long)]
    policy: bool,
    /// With `--seeds`: how many seeds run at the same time (each trains its tasks in parallel;
    /// about 1.5 GB of memory per seed). A single seed leaves cores idle while its slowest task
    /// finishes; two fill them. Results do not depend on it.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=16))]
    parallel_seeds: u16,
    /// With `--seeds`: continue an interrupted run in the same `--out`. A seed that finished
    /// with the same settings (`seed-<N>/finished.json`: seed, counts, tasks and their spec
    /// hashes, scenario, training, baseline and policy configuration, and a hash of this binary)
    /// is kept, a seed without a usable record is run again from scratch, and a seed finished
    /// with other settings stops the run before any work; the tables are those of an
    /// uninterrupted run.
    #[arg(long, requires = "seeds", conflicts_with = "force")]
    resume: bool,
}

/// The frozen evaluation seeds (`--seeds frozen`): for reporting only.
pub const FROZEN_SEEDS: [u64; 5] = [101, 102, 103, 104, 105];
/// Rollouts per task on the frozen seeds: a task's FPR then rests on 30-60 successful rollouts.
pub const FROZEN_ROLLOUTS: usize = 120;
/// Fresh demonstrations per task on the frozen seeds: a 95% Clopper-Pearson interval of a 10%
/// false-alarm rate is [4.9%, 17.6%] per task (300 pooled over three tasks: [6.8%, 13.9%]).
pub const FROZEN_FRESH_DEMOS: usize = 100;
/// Fresh demonstrations per task of a single run: [2.1%, 26.5%] at 3 of 30, enough to see a
/// rule far off its bound; about 20 s of simulation and replay for three tasks.
pub const FRESH_DEMOS: usize = 30;

/// What `--seeds` names.
#[derive(Clone, Debug, PartialEq)]
pub enum SeedSet {
    /// [`FROZEN_SEEDS`] with the frozen counts.
    Frozen,
    /// These seeds, each once, in order.
    List(Vec<u64>),
}

impl SeedSet {
    /// The seeds to run, each once.
    fn seeds(&self) -> Vec<u64> {
        let listed: &[u64] = match self {
            SeedSet::Frozen => &FROZEN_SEEDS,
            SeedSet::List(seeds) => seeds,
        };
        let mut seeds: Vec<u64> = Vec::with_capacity(listed.len());
        for &seed in listed {
            if !seeds.contains(&seed) {
                seeds.push(seed);
            }
        }
        seeds
    }
}

/// `frozen`, or comma-separated seeds.
fn parse_seeds(text: &str) -> Result<SeedSet, String> {
    if text == "frozen" {
        return Ok(SeedSet::Frozen);
    }
    let seeds = text
        .split(',')
        .map(|s| {
            s.trim().parse::<u64>().map_err(|_| {
                format!("`{s}` is not a seed (expected `frozen` or seeds like `7,8,9`)")
            })
        })
        .collect::<Result<Vec<u64>, String>>()?;
    Ok(SeedSet::List(seeds))
}

/// Runs `rafail demo`.
pub fn run(args: &DemoArgs) -> ExitCode {
    match demo(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => fail(&e),
    }
}

fn bar(len: usize, prefix: &str) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>10} [{bar:30}] {pos}/{len} {msg} ({elapsed})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_prefix(prefix.to_string());
    bar
}

/// Prints a line above the bar, or to stderr when the bar is hidden (no terminal).
fn say(bar: &ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

struct Trained {
    task: &'static TaskTable,
    dir: PathBuf,
    bundle: Bundle,
    /// The `RAFAIL (<gate mode>, untrained encoder)` row's bundle.
    untrained_encoder: Option<Bundle>,
    report: rafail_train::TrainingReport,
    /// The Scene ablation and the baselines, fitted on the same demonstrations and folds.
    baselines: Option<rafail_baselines::Fitted>,
    /// With `--policy`: the learned policy and its rows, fitted on the same demonstrations and
    /// folds.
    policy: Option<(
        rafail_policy::Policy,
        rafail_baselines::policy::PolicyFitted,
    )>,
}

/// Whether `name`, an entry of the output directory, is something `rafail demo` writes: a task's
/// directory, the report, a seed's directory, the replicate tables.
fn is_own_output(name: &str) -> bool {
    rafail::TASKS.iter().any(|t| t.name == name)
        || matches!(name, "report" | "replicates.csv" | "replicates.md")
        || name
            .strip_prefix("seed-")
            .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
}

/// `--force`: removes what an earlier run wrote into `out`, and nothing else.
fn remove_own_outputs(out: &Path) -> Result<(), String> {
    let entries = std::fs::read_dir(out).map_err(|e| format!("{}: {e}", out.display()))?;
    for entry in entries {
        let entry = entry.map_err(|e| format!("{}: {e}", out.display()))?;
        let name = entry.file_name();
        if !name.to_str().is_some_and(is_own_output) {
            continue;
        }
        let path = entry.path();
        let removed = if path.is_dir() {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        removed.map_err(|e| format!("{}: cannot remove: {e}", path.display()))?;
    }
    Ok(())
}

fn demo(args: &DemoArgs) -> Result<(), String> {
    let started = Instant::now();
    if !args.resume {
        crate::output::refuse_existing(&args.out, args.force)?;
    }
    // An argument mistake must not cost the earlier run's outputs.
    check_args(args)?;
    if args.out.exists() && !args.resume {
        remove_own_outputs(&args.out)?;
    }
    crate::output::ensure_writable_dir(&args.out)?;
    let Some(seed_set) = &args.seeds else {
        let evals = run_once(args, args.seed, &args.out)?;
        print_overall(&evals);
        print_coverage(&evals);
        println!(
            "report: {} (total {:.0} s)",
            args.out.join("report").join("report.md").display(),
            started.elapsed().as_secs_f64()
        );
        return Ok(());
    };
    let seeds = seed_set.seeds();
    if args.resume {
        check_resumable(args, &seeds)?;
    }
    let mut runs = Vec::with_capacity(seeds.len());
    for (&seed, evals) in seeds.iter().zip(run_seeds(args, &seeds)) {
        runs.push((seed, evals?));
    }
    let bootstrap = rafail_eval::replicates::Bootstrap::default();
    let rows = rafail_eval::replicates::summarise(&runs, &bootstrap);
    let write = |name: &str, text: String| {
        let path = args.out.join(name);
        std::fs::write(&path, text).map_err(|e| format!("{}: {e}", path.display()))
    };
    write(
        "replicates.csv",
        rafail_eval::replicates::csv(&seeds, &rows),
    )?;
    write(
        "replicates.md",
        rafail_eval::replicates::markdown(&seeds, &rows, &bootstrap)
            + &rafail_eval::replicates::pooled_markdown(&runs),
    )?;
    print_replicates(&seeds, &rows);
    println!(
        "replicates: {} (total {:.0} s)",
        args.out.join("replicates.md").display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Every seed's run, `--parallel-seeds` at a time, in seed order; after a failure no further
/// seed starts. A seed's tables are printed as it finishes (whole, not interleaved with
/// another's); the per-step traces are dropped, the summary needs the verdicts only (they are in
/// each seed's report).
fn run_seeds(args: &DemoArgs, seeds: &[u64]) -> Vec<SeedResult> {
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let slots: Vec<Mutex<Option<SeedResult>>> = seeds.iter().map(|_| Mutex::new(None)).collect();
    let workers = usize::from(args.parallel_seeds).clamp(1, seeds.len().max(1));
    std::thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| {
                while !failed.load(Ordering::Relaxed) {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(&seed) = seeds.get(i) else { break };
                    eprintln!("== seed {seed} ({}/{})", i + 1, seeds.len());
                    let result = run_seed(args, seed).inspect(|evals| {
                        let _whole = std::io::stdout().lock();
                        println!("== seed {seed}");
                        print_overall(evals);
                        print_coverage(evals);
                    });
                    failed.fetch_or(result.is_err(), Ordering::Relaxed);
                    *slots[i].lock().unwrap_or_else(PoisonError::into_inner) = Some(result);
                }
            });
        }
    });
    slots
        .into_iter()
        .zip(seeds)
        .map(|(slot, seed)| {
            slot.into_inner()
                .unwrap_or_else(PoisonError::into_inner)
                .unwrap_or_else(|| Err(format!("seed {seed}: not run (an earlier seed failed)")))
        })
        .collect()
}

/// One seed's evaluations, or why it failed.
type SeedResult = Result<Vec<rafail_eval::TaskEval>, String>;

/// Before a resumed run does any work: no seed finished with other settings (a mistyped flag
/// must not cost finished seeds; `--force` starts over), and the previous summary is removed
/// (it is written again at the end).
fn check_resumable(args: &DemoArgs, seeds: &[u64]) -> Result<(), String> {
    let tasks = task_names(args)?;
    for &seed in seeds {
        let dir = args.out.join(format!("seed-{seed}"));
        if let crate::finished::Record::OtherSettings(why) =
            crate::finished::load(&dir, &seed_settings(args, seed)?, &tasks)
        {
            return Err(format!(
                "{why}: resume with the flags and the build that started the run, or pass \
                 --force instead of --resume to start over"
            ));
        }
    }
    for name in ["replicates.csv", "replicates.md"] {
        let path = args.out.join(name);
        if path.exists() {
            std::fs::remove_file(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        }
    }
    Ok(())
}

/// One seed of `--seeds` into `OUT/seed-<N>/`, without the per-step traces (the summary needs
/// the verdicts only; they are in the seed's report). With `--resume` a seed finished with the
/// same settings is read back instead; a finished seed is recorded for a later `--resume`.
fn run_seed(args: &DemoArgs, seed: u64) -> SeedResult {
    use crate::finished::Record;
    let out = args.out.join(format!("seed-{seed}"));
    let settings = seed_settings(args, seed)?;
    if args.resume {
        match crate::finished::load(&out, &settings, &task_names(args)?) {
            Record::Kept(evals) => {
                eprintln!("== seed {seed}: finished earlier with these settings, kept");
                return Ok(evals);
            }
            Record::Absent => {}
            // `check_resumable` stopped the run before any work.
            Record::OtherSettings(why) => return Err(why),
            Record::Unusable(why) => eprintln!("== seed {seed}: {why}; running it again"),
        }
        if out.exists() {
            std::fs::remove_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
        }
    }
    let mut evals = run_once(args, seed, &out)?;
    evals.iter_mut().for_each(|e| e.traces = Vec::new());
    crate::finished::record(&out, &settings, &evals)?;
    Ok(evals)
}

/// The names of the tasks a run evaluates, in order.
fn task_names(args: &DemoArgs) -> Result<Vec<&'static str>, String> {
    Ok(tasks(args)?.iter().map(|t| t.name).collect())
}

/// What a seed's tables depend on beyond the code: `--resume` keeps a seed only if these are
/// equal.
fn seed_settings(args: &DemoArgs, seed: u64) -> Result<serde_json::Value, String> {
    let tasks: Vec<serde_json::Value> = tasks(args)?
        .iter()
        .map(
            |t| serde_json::json!({ "name": t.name, "spec_hash": format!("{:016x}", t.spec_hash) }),
        )
        .collect();
    let counts = counts(args);
    let to_value = |v: Result<serde_json::Value, serde_json::Error>| v.map_err(|e| e.to_string());
    let config = train_config(args, seed);
    Ok(serde_json::json!({
        "format": 1,
        "rafail": env!("CARGO_PKG_VERSION"),
        "build": crate::finished::build_hash()?,
        "seed": seed,
        "demos": counts.demos,
        "rollouts": counts.rollouts,
        "fresh_demos": counts.fresh_demos,
        "quick": args.quick,
        "baselines": !args.no_baselines,
        "tasks": tasks,
        "scenario": to_value(serde_json::to_value(Scenario::default()))?,
        "training": to_value(serde_json::to_value(&config))?,
        "baseline_config": to_value(serde_json::to_value(baseline_config(args, seed, &config)))?,
        "policy": if args.policy {
            to_value(serde_json::to_value(crate::policy::demo_config(args.quick, seed)))?
        } else {
            serde_json::Value::Null
        },
    }))
}

/// The baselines' configuration of a run with `seed` (the Scene row on `config`'s budget).
fn baseline_config(
    args: &DemoArgs,
    seed: u64,
    config: &TrainConfig,
) -> rafail_baselines::BaselineConfig {
    if args.quick {
        rafail_baselines::BaselineConfig::quick()
    } else {
        rafail_baselines::BaselineConfig {
            seed,
            ..Default::default()
        }
    }
    .with_training_budget(config)
}

/// The detector's training configuration of a run with `seed`.
fn train_config(args: &DemoArgs, seed: u64) -> TrainConfig {
    if args.quick {
        TrainConfig::quick(seed)
    } else {
        TrainConfig {
            seed,
            ..TrainConfig::default()
        }
    }
}

/// Episodes per task: the flags, else the frozen set's, the quick run's or the defaults.
fn counts(args: &DemoArgs) -> Counts {
    Counts {
        demos: args.demos.unwrap_or(if args.quick { 4 } else { 12 }),
        rollouts: args.rollouts.unwrap_or(match (&args.seeds, args.quick) {
            (Some(SeedSet::Frozen), _) => FROZEN_ROLLOUTS,
            (_, true) => 6,
            (_, false) => 60,
        }),
        fresh_demos: args.fresh_demos.unwrap_or(match (&args.seeds, args.quick) {
            (Some(SeedSet::Frozen), _) => FROZEN_FRESH_DEMOS,
            (_, true) => 2,
            (_, false) => FRESH_DEMOS,
        }),
    }
}

/// The tasks `--task` names (default: every compiled task).
fn tasks(args: &DemoArgs) -> Result<Vec<&'static TaskTable>, String> {
    if args.tasks.is_empty() {
        return Ok(rafail::TASKS.to_vec());
    }
    args.tasks
        .iter()
        .map(|name| {
            rafail::task(name).ok_or_else(|| {
                let names: Vec<&str> = rafail::TASKS.iter().map(|t| t.name).collect();
                format!(
                    "task `{name}` is not compiled into this build (compiled: {})",
                    names.join(", ")
                )
            })
        })
        .collect()
}

/// Refuses arguments that cannot run, before `--force` removes anything.
fn check_args(args: &DemoArgs) -> Result<(), String> {
    if args.quick && args.seeds == Some(SeedSet::Frozen) {
        return Err(
            "--quick with --seeds frozen: the frozen seeds report the shipped configuration; \
             a quick run's numbers are not meaningful"
                .into(),
        );
    }
    tasks(args).map(drop)
}

/// One demo run with `seed` into `out`: benchmark, training, export, evaluation and report;
/// returns the evaluations.
fn run_once(args: &DemoArgs, seed: u64, out: &Path) -> Result<Vec<rafail_eval::TaskEval>, String> {
    let started = Instant::now();
    let counts = counts(args);
    let config = train_config(args, seed);
    let tasks = tasks(args)?;

    // 1. The benchmark.
    let scenario = Scenario::default();
    let sim = bar(
        tasks.len() * (counts.demos + counts.rollouts + counts.fresh_demos),
        "simulate",
    );
    // With --policy the rollouts are the policy's (below), not the scripted controller's.
    let scripted = Counts {
        rollouts: if args.policy { 0 } else { counts.rollouts },
        ..counts
    };
    for &task in &tasks {
        let dir = out.join(task.name);
        generate(task, &scenario, scripted, seed, &dir, &|| sim.inc(1))
            .map_err(|e| format!("{}: {e}", task.name))?;
    }
    sim.finish_and_clear();
    if args.policy {
        policy_rollouts(args, &tasks, &scenario, counts.rollouts, seed, out)?;
    }
    eprintln!(
        "simulated {} tasks ({} demonstrations, {} rollouts, {} fresh demonstrations each) in \
         {:.0} s",
        tasks.len(),
        counts.demos,
        counts.rollouts,
        counts.fresh_demos,
        started.elapsed().as_secs_f64()
    );

    // 2. Training, the tasks in parallel (burn's CPU backend uses one core per task).
    // The Scene row trains with RAFAIL's encoder and RND budget: the rows differ in input only.
    let baseline_config = baseline_config(args, seed, &config);
    let train_started = Instant::now();
    let total_stages = tasks.len() * rafail_train::Stage::ALL.len();
    let progress = bar(total_stages, "train");
    let trained: Vec<Result<Trained, String>> = std::thread::scope(|scope| {
        let handles: Vec<_> = tasks
            .iter()
            .map(|&task| {
                let (progress, config) = (&progress, &config);
                let (baseline_config, no_baselines) = (&baseline_config, args.no_baselines);
                let policy_rows = args.policy;
                scope.spawn(move || -> Result<Trained, String> {
                    let dir = out.join(task.name);
                    let device = rafail_labelers::device("cpu")?;
                    let trained = rafail_train::train(
                        task,
                        &dir.join("demos.zarr"),
                        Preferences::Oracle,
                        config,
                        &device,
                        &mut |stage, step| {
                            if step.is_none() {
                                progress.inc(1);
                                progress.set_message(format!("{}: {}", task.name, stage.name()));
                            }
                        },
                    )
                    .map_err(|e| format!("{}: training: {e}", task.name))?;
                    let baselines = if no_baselines {
                        None
                    } else {
                        progress.set_message(format!("{}: baselines", task.name));
                        let folds = report_folds(&trained.report);
                        Some(
                            rafail_baselines::fit(
                                task,
                                &trained.bundle,
                                &dir.join("demos.zarr"),
                                folds,
                                baseline_config,
                                &mut |_, _, _| {},
                            )
                            .map_err(|e| format!("{}: baselines: {e}", task.name))?,
                        )
                    };
                    let policy = if policy_rows {
                        progress.set_message(format!("{}: policy rows", task.name));
                        Some(fit_policy_rows(task, &dir, &trained, baseline_config)?)
                    } else {
                        None
                    };
                    Ok(Trained {
                        task,
                        dir,
                        bundle: trained.bundle,
                        untrained_encoder: trained.untrained_encoder,
                        report: trained.report,
                        baselines,
                        policy,
                    })
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err("a training thread panicked".into()))
            })
            .collect()
    });
    progress.finish_and_clear();
    let trained: Vec<Trained> = trained.into_iter().collect::<Result<_, _>>()?;
    eprintln!(
        "trained {} tasks in {:.0} s",
        trained.len(),
        train_started.elapsed().as_secs_f64()
    );

    // 3. Bundles, training reports and ONNX exports.
    for t in &trained {
        let bundle_path = t.dir.join("model.rfb");
        t.bundle
            .write_file(&bundle_path)
            .map_err(|e| format!("{}: {e}", bundle_path.display()))?;
        if let Some(variant) = &t.untrained_encoder {
            let path = crate::train::untrained_encoder_path(&bundle_path);
            variant
                .write_file(&path)
                .map_err(|e| format!("{}: {e}", path.display()))?;
        }
        rafail_train::write_report(&t.dir.join("training-report"), &t.report)?;
        let exported = rafail_exporter::export(t.task, &t.bundle)
            .map_err(|e| format!("{}: export: {e}", t.task.name))?;
        exported
            .write_dir(&t.dir.join("onnx"))
            .map_err(|e| format!("{}: {e}", t.dir.join("onnx").display()))?;
    }

    // 4. Evaluation on the rollouts (the ablations recalibrated on training's held-out records)
    // and on the fresh demonstrations, the tasks in parallel (each replay is single-threaded).
    let eval_started = Instant::now();
    let progress = bar(0, "evaluate");
    let fresh = counts.fresh_demos > 0;
    let evals: Vec<Result<rafail_eval::TaskEval, String>> = std::thread::scope(|scope| {
        let handles: Vec<_> = trained
            .iter()
            .map(|t| {
                let progress = &progress;
                scope.spawn(move || evaluate_task(t, fresh, progress))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err("an evaluation thread panicked".into()))
            })
            .collect()
    });
    let evals: Vec<rafail_eval::TaskEval> = evals.into_iter().collect::<Result<_, _>>()?;
    progress.finish_and_clear();
    rafail_eval::write_report(&out.join("report"), &evals)?;
    say(
        &progress,
        format!(
            "evaluated in {:.0} s (seed {seed}: {:.0} s in all)",
            eval_started.elapsed().as_secs_f64(),
            started.elapsed().as_secs_f64()
        ),
    );
    Ok(evals)
}

/// One task's evaluation: RAFAIL's rows (with the fresh demonstrations when `fresh`), then the
/// Scene ablation and the baselines scored on the same rollouts. Adds its replays to `progress`.
fn evaluate_task(
    t: &Trained,
    fresh: bool,
    progress: &ProgressBar,
) -> Result<rafail_eval::TaskEval, String> {
    let demos = t.dir.join("demos.zarr");
    let fresh_demos = t.dir.join("fresh-demos.zarr");
    let r = &t.report;
    let calibration = rafail_eval::CalibrationData {
        demos: &demos,
        episodes: &r.calibration_episodes,
        alpha: r.alpha,
        heldout: Some(&r.calibration_traces),
        scales: Some(&r.scales),
        fold_scales: Some(&r.fold_scales),
    };
    let extras = rafail_eval::evaluate::Extras {
        fresh_demos: fresh.then_some(fresh_demos.as_path()),
        untrained_encoder: variant(t, &demos),
    };
    let (mut seen, mut sized) = (0, false);
    let mut eval = rafail_eval::evaluate::evaluate_with(
        t.task,
        &t.bundle,
        &t.dir.join("rollouts.zarr"),
        Some(calibration),
        extras,
        &mut |done, total| {
            if !sized {
                progress.inc_length(total as u64);
                sized = true;
            }
            progress.inc(done.saturating_sub(seen) as u64);
            seen = seen.max(done);
        },
    )
    .map_err(|e| format!("{}: evaluation: {e}", t.task.name))?;
    if let Some(fitted) = &t.baselines {
        let scored = rafail_baselines::score_store(
            t.task,
            fitted,
            &t.dir.join("rollouts.zarr"),
            &mut |_, _, _| {},
        )
        .map_err(|e| format!("{}: baselines: {e}", t.task.name))?;
        eval.methods.extend(scored.methods);
        eval.notes.extend(fitted.notes());
    }
    if let Some((policy, fitted)) = &t.policy {
        let rollouts = t.dir.join("rollouts.zarr");
        if let Some(row) =
            rafail_eval::evaluate::policy_heads_row(t.task, &t.bundle, &rollouts, &mut |_, _| {})
                .map_err(|e| format!("{}: policy heads: {e}", t.task.name))?
        {
            eval.methods.push(row);
        }
        let scored = rafail_baselines::policy::score_store(
            t.task,
            fitted,
            policy,
            &rollouts,
            &mut |_, _, _| {},
        )
        .map_err(|e| format!("{}: policy rows: {e}", t.task.name))?;
        eval.methods.extend(scored.methods);
        eval.notes.extend(fitted.notes());
    }
    Ok(eval)
}

/// `--policy`: trains each task's policy on its demonstrations (the tasks in parallel, one core
/// each) into `<task>/policy.rfp`, then rolls it out in `rollouts` closed-loop scenes into
/// `<task>/rollouts.zarr` (replacing the empty scripted store).
fn policy_rollouts(
    args: &DemoArgs,
    tasks: &[&'static TaskTable],
    scenario: &Scenario,
    rollouts: usize,
    seed: u64,
    out: &Path,
) -> Result<(), String> {
    let started = Instant::now();
    let config = crate::policy::demo_config(args.quick, seed);
    let progress = bar(tasks.len() * (config.steps + rollouts), "policy");
    let results: Vec<Result<(), String>> = std::thread::scope(|scope| {
        let handles: Vec<_> = tasks
            .iter()
            .map(|&task| {
                let (progress, config) = (&progress, &config);
                scope.spawn(move || -> Result<(), String> {
                    let dir = out.join(task.name);
                    let policy = dir.join("policy.rfp");
                    crate::policy::train_to_file(
                        &dir.join("demos.zarr"),
                        config,
                        &policy,
                        &mut |_| progress.inc(1),
                    )
                    .map_err(|e| format!("{}: policy training: {e}", task.name))?;
                    let store = dir.join("rollouts.zarr");
                    if store.exists() {
                        std::fs::remove_dir_all(&store)
                            .map_err(|e| format!("{}: {e}", store.display()))?;
                    }
                    let sim = crate::policy::PolicySim {
                        policy: &policy,
                        table: task,
                        scenario,
                        count: rollouts,
                        max_steps: crate::policy::DEFAULT_MAX_STEPS,
                        seed,
                        out: &store,
                    };
                    let stats = crate::policy::simulate(&sim, &|| progress.inc(1))
                        .map_err(|e| format!("{}: policy rollouts: {e}", task.name))?;
                    say(
                        progress,
                        format!(
                            "{}: policy rollouts {}",
                            task.name,
                            crate::sim::describe(&stats)
                        ),
                    );
                    Ok(())
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err("a policy thread panicked".into()))
            })
            .collect()
    });
    progress.finish_and_clear();
    results.into_iter().collect::<Result<(), String>>()?;
    eprintln!(
        "trained and rolled out {} policies in {:.0} s",
        tasks.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The training report's demonstrations, folds and held-out records, as the baselines and the
/// policy rows are fitted and calibrated on them.
fn report_folds(report: &rafail_train::TrainingReport) -> rafail_baselines::Folds<'_> {
    rafail_baselines::Folds {
        training: &report.training_episodes,
        folds: &report.folds,
        held_out: Some(rafail_baselines::HeldOutProgress {
            episodes: &report.calibration_episodes,
            traces: &report.calibration_traces,
        }),
    }
}

/// The policy rows of one task (`--policy`): its policy loaded from `<task>/policy.rfp` and
/// fitted on the demonstrations and folds the detector was trained and calibrated on.
fn fit_policy_rows(
    task: &'static TaskTable,
    dir: &Path,
    trained: &rafail_train::Trained,
    config: &rafail_baselines::BaselineConfig,
) -> Result<
    (
        rafail_policy::Policy,
        rafail_baselines::policy::PolicyFitted,
    ),
    String,
> {
    let path = dir.join("policy.rfp");
    let policy = rafail_policy::file::load(&path, &burn::tensor::Device::flex())?;
    let folds = report_folds(&trained.report);
    let fitted = rafail_baselines::policy::fit(
        task,
        &trained.bundle,
        &policy,
        &dir.join("demos.zarr"),
        folds,
        config,
        &mut |_, _, _| {},
    )
    .map_err(|e| format!("{}: policy rows: {e}", task.name))?;
    Ok((policy, fitted))
}

/// The untrained-encoder variant of `t` with its own calibration data (from the training
/// report), when training made one.
fn variant<'a>(
    t: &'a Trained,
    demos: &'a Path,
) -> Option<(&'a Bundle, rafail_eval::CalibrationData<'a>)> {
    let (bundle, v) = (
        t.untrained_encoder.as_ref()?,
        t.report.untrained_encoder.as_ref()?,
    );
    Some((
        bundle,
        rafail_eval::CalibrationData {
            demos,
            episodes: &t.report.calibration_episodes,
            alpha: t.report.alpha,
            heldout: Some(&v.calibration_traces),
            scales: Some(&v.scales),
            fold_scales: Some(&v.fold_scales),
        },
    ))
}

/// Prints the replicate summary: per row, the overall balanced accuracy per seed, the mean
/// with its interval, std, and the paired difference to the best baseline with its interval.
fn print_replicates(seeds: &[u64], rows: &[rafail_eval::replicates::ReplicateRow]) {
    let show = |v: f64| rafail_eval::metrics::show(v, 3);
    let interval = |[lo, hi]: [f64; 2]| format!("[{}, {}]", show(lo), show(hi));
    let mut header = format!("{:<38}", "Overall Acc.");
    for seed in seeds {
        header.push_str(&format!(" {:>8}", format!("seed {seed}")));
    }
    println!(
        "{header} {:>6} {:>14} {:>6} {:>7} {:>7} {:>16}",
        "mean", "95% CI", "std", "best on", "diff", "diff 95% CI"
    );
    for row in rows {
        let mut line = format!("{:<38}", row.method);
        for a in &row.accuracy {
            line.push_str(&format!(" {:>8}", a.map_or("n/a".to_string(), show)));
        }
        let (diff, diff_ci) = row.difference.as_ref().map_or_else(
            || ("n/a".to_string(), "n/a".to_string()),
            |d| (show(d.mean), interval(d.interval)),
        );
        println!(
            "{line} {:>6} {:>14} {:>6} {:>7} {diff:>7} {diff_ci:>16}",
            show(row.mean),
            interval(row.interval),
            show(row.std),
            row.best_on
        );
    }
    if let Some(d) = rows.iter().find_map(|r| r.difference.as_ref()) {
        println!(
            "diff: against {} (the best baseline by mean), paired",
            d.reference
        );
    }
}

/// Prints the false-alarm rate on the fresh demonstrations per calibration rule, pooled over the
/// tasks (the one task's when there is one), beside the bound the rule claims.
fn print_coverage(evals: &[rafail_eval::TaskEval]) {
    let Some((scope, rows)) = rafail_eval::report::coverage_groups(evals).pop() else {
        return;
    };
    let show = |v: f64| rafail_eval::metrics::show(v, 3);
    for c in rows {
        println!(
            "fresh demonstrations ({scope}), {} rule ({}): {}/{} false alarms, {} [{}, {}] \
             (95% CI), claimed at most {}",
            c.rule,
            c.method,
            c.false_alarms,
            c.demos,
            show(c.rate),
            show(c.interval[0]),
            show(c.interval[1]),
            show(c.claimed_bound)
        );
    }
}

/// Prints the pooled (`Overall`) rows: method, balanced accuracy, TPR, FPR.
fn print_overall(evals: &[rafail_eval::TaskEval]) {
    println!("{:<38} {:>6} {:>6} {:>6}", "Overall", "Acc.", "TPR", "FPR");
    for (method, m) in rafail_eval::metrics::overall(evals) {
        let show = |v: f64| rafail_eval::metrics::show(v, 2);
        println!(
            "{method:<38} {:>6} {:>6} {:>6}",
            show(m.balanced_accuracy),
            show(m.tpr),
            show(m.fpr)
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, clap::Parser)]
    struct Cli {
        #[command(flatten)]
        demo: DemoArgs,
    }

    fn parse(args: &[&str]) -> Result<DemoArgs, clap::Error> {
        use clap::Parser;
        Cli::try_parse_from(std::iter::once("demo").chain(args.iter().copied())).map(|c| c.demo)
    }

    #[test]
    fn frozen_seeds_have_their_own_counts_unless_given() {
        let frozen = parse(&["--seeds", "frozen"]).unwrap();
        assert_eq!(frozen.seeds, Some(SeedSet::Frozen));
        let c = counts(&frozen);
        assert_eq!((c.demos, c.rollouts, c.fresh_demos), (12, 120, 100));
        let given = parse(&[
            "--seeds",
            "frozen",
            "--rollouts",
            "30",
            "--fresh-demos",
            "0",
        ])
        .unwrap();
        let c = counts(&given);
        assert_eq!((c.rollouts, c.fresh_demos), (30, 0));
        let c = counts(&parse(&["--seeds", "7,8,9"]).unwrap());
        assert_eq!((c.demos, c.rollouts, c.fresh_demos), (12, 60, 30));
        let c = counts(&parse(&["--quick"]).unwrap());
        assert_eq!((c.demos, c.rollouts, c.fresh_demos), (4, 6, 2));
        assert!(parse(&["--seeds", "seven"]).is_err());
        assert!(parse(&["--seed", "3", "--seeds", "frozen"]).is_err());
    }

    #[test]
    fn seeds_are_a_list_or_the_frozen_set() {
        assert_eq!(parse_seeds("frozen"), Ok(SeedSet::Frozen));
        assert_eq!(SeedSet::Frozen.seeds(), [101, 102, 103, 104, 105]);
        let listed = parse_seeds("7, 8,9,7").unwrap();
        assert_eq!(listed.seeds(), [7, 8, 9], "repeated seeds run once");
        let err = parse_seeds("7,frozen").unwrap_err();
        assert!(err.contains("`frozen` is not a seed"), "{err}");
    }

    #[test]
    fn argument_mistakes_are_refused_before_force_removes_anything() {
        let out = std::env::temp_dir().join(format!("rafail-demo-args-{}", std::process::id()));
        std::fs::create_dir_all(out.join("report")).unwrap();
        let dir = out.to_str().unwrap();
        let err = demo(&parse(&["--out", dir, "--force", "--task", "bogus"]).unwrap()).unwrap_err();
        assert!(err.contains("task `bogus` is not compiled"), "{err}");
        let err = demo(&parse(&["--out", dir, "--force", "--quick", "--seeds", "frozen"]).unwrap())
            .unwrap_err();
        assert!(err.contains("--quick with --seeds frozen"), "{err}");
        assert!(
            out.join("report").is_dir(),
            "the earlier run's report was removed"
        );
        std::fs::remove_dir_all(out).unwrap();
    }

    #[test]
    fn episode_counts_are_bounded_and_negative_ones_name_the_bound() {
        let err = parse(&["--rollouts", "99999999999"])
            .unwrap_err()
            .to_string();
        assert!(err.contains("99999999999 is not in 0..=10000"), "{err}");
        let err = parse(&["--demos", "-1"]).unwrap_err().to_string();
        assert!(
            err.contains("invalid value '-1' for '--demos <DEMOS>': -1 is not in 0..=10000"),
            "{err}"
        );
        assert_eq!(
            parse(&["--fresh-demos", "10000"]).unwrap().fresh_demos,
            Some(10000)
        );
    }

    #[test]
    fn force_removes_only_what_a_demo_writes() {
        let out = std::env::temp_dir().join(format!("rafail-demo-force-{}", std::process::id()));
        for dir in ["pickplace", "report", "seed-7", "seed-x", "data"] {
            std::fs::create_dir_all(out.join(dir)).unwrap();
        }
        for file in ["replicates.md", "notes.txt"] {
            std::fs::write(out.join(file), "x").unwrap();
        }
        remove_own_outputs(&out).unwrap();
        let mut left: Vec<String> = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(left, ["data", "notes.txt", "seed-x"]);
        std::fs::remove_dir_all(out).unwrap();
    }
}
