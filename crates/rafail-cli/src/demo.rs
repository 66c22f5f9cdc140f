//! `rafail demo`: the main job on the built-in default. Generates the simulated benchmark for
//! every compiled task, trains each task's detector on its demonstrations (tasks in parallel),
//! exports the bundles to ONNX, evaluates on the rollouts and writes one report; prints the
//! overall table and the report's path.
//!
//! Layout under `--out`: `<task>/demos.zarr`, `<task>/rollouts.zarr`, `<task>/model.rfb`,
//! `<task>/training-report/`, `<task>/onnx/`, and `report/` (the evaluation). With `--seeds`,
//! that layout once per seed under `seed-<N>/`, and the summary over the seeds in
//! `replicates.csv` and `replicates.md` (see `rafail_eval::replicates`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use rafail::runtime::tables::TaskTable;
use rafail_sim::generate::{Counts, generate};
use rafail_sim::scenario::Scenario;
use rafail_train::{Preferences, TrainConfig};

use crate::fail;

/// Arguments of `rafail demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output directory (replaced with `--force`).
    #[arg(long, default_value = "rafail-demo")]
    out: PathBuf,
    /// A small run for tests and a first look (4 demonstrations and 6 rollouts per task, short
    /// training): minutes instead of a quarter hour, numbers not meaningful.
    #[arg(long)]
    quick: bool,
    /// Seed of the benchmark and of training.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Replicates: the whole demo once per seed (comma-separated, e.g. `7,8,9`; each under
    /// `seed-<N>/`, about a quarter hour each), then the overall balanced accuracy of every row
    /// over the seeds (mean, std, range, seeds it was best on) in `replicates.csv` and
    /// `replicates.md`.
    #[arg(long, value_delimiter = ',', conflicts_with = "seed")]
    seeds: Vec<u64>,
    /// Demonstrations per task (default 12, `--quick` 4).
    #[arg(long)]
    demos: Option<usize>,
    /// Rollouts per task (default 60, `--quick` 6).
    #[arg(long)]
    rollouts: Option<usize>,
    /// Only these tasks (repeatable; default: every compiled task).
    #[arg(long = "task")]
    tasks: Vec<String>,
    /// Replace an existing output directory.
    #[arg(long)]
    force: bool,
    /// Leave out the Scene ablation and the OOD baselines (RND, PCA-kmeans, logpZO, logpO).
    #[arg(long)]
    no_baselines: bool,
}

/// Runs `rafail demo`.
pub fn run(args: &DemoArgs) -> ExitCode {
    match demo(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => fail(&e),
    }
}

/// The quick training configuration: every stage runs, briefly.
fn quick_config(seed: u64) -> TrainConfig {
    let mut config = TrainConfig {
        seed,
        ..TrainConfig::default()
    };
    config.annotation.pairs = 150;
    config.importance.steps = 30;
    config.progress.steps = 30;
    config.encoder.steps = 8;
    config.encoder.anchors = 4;
    config.rnd.steps = 100;
    config.estimator.steps = 200;
    config.split.folds = 2;
    config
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
    bundle: rafail::runtime::bundle::Bundle,
    report: rafail_train::TrainingReport,
    /// The Scene ablation and the baselines, fitted on the same demonstrations and folds.
    baselines: Option<rafail_baselines::Fitted>,
}

fn demo(args: &DemoArgs) -> Result<(), String> {
    let started = Instant::now();
    if args.out.exists() {
        if !args.force {
            return Err(format!(
                "{} exists; pass --force to replace it",
                args.out.display()
            ));
        }
        std::fs::remove_dir_all(&args.out)
            .map_err(|e| format!("{}: cannot remove: {e}", args.out.display()))?;
    }
    if args.seeds.is_empty() {
        let evals = run_once(args, args.seed, &args.out)?;
        print_overall(&evals);
        println!(
            "report: {} (total {:.0} s)",
            args.out.join("report").join("report.md").display(),
            started.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    let mut seeds: Vec<u64> = Vec::with_capacity(args.seeds.len());
    for &seed in &args.seeds {
        if !seeds.contains(&seed) {
            seeds.push(seed);
        }
    }
    let mut runs = Vec::with_capacity(seeds.len());
    for (i, &seed) in seeds.iter().enumerate() {
        eprintln!("== seed {seed} ({}/{})", i + 1, seeds.len());
        let out = args.out.join(format!("seed-{seed}"));
        let evals = run_once(args, seed, &out)?;
        print_overall(&evals);
        runs.push((seed, rafail_eval::metrics::overall(&evals)));
    }
    let rows = rafail_eval::replicates::summarise(&runs);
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
        rafail_eval::replicates::markdown(&seeds, &rows),
    )?;
    print_replicates(&seeds, &rows);
    println!(
        "replicates: {} (total {:.0} s)",
        args.out.join("replicates.md").display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// One demo run with `seed` into `out`: benchmark, training, export, evaluation and report;
/// returns the evaluations.
fn run_once(args: &DemoArgs, seed: u64, out: &Path) -> Result<Vec<rafail_eval::TaskEval>, String> {
    let started = Instant::now();
    let counts = Counts {
        demos: args.demos.unwrap_or(if args.quick { 4 } else { 12 }),
        rollouts: args.rollouts.unwrap_or(if args.quick { 6 } else { 60 }),
    };
    let config = if args.quick {
        quick_config(seed)
    } else {
        TrainConfig {
            seed,
            ..TrainConfig::default()
        }
    };
    let tasks: Vec<&'static TaskTable> = if args.tasks.is_empty() {
        rafail::TASKS.to_vec()
    } else {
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
            .collect::<Result<_, _>>()?
    };

    // 1. The benchmark.
    let scenario = Scenario::default();
    let sim = bar(tasks.len() * (counts.demos + counts.rollouts), "simulate");
    for &task in &tasks {
        let dir = out.join(task.name);
        generate(task, &scenario, counts, seed, &dir, &|| sim.inc(1))
            .map_err(|e| format!("{}: {e}", task.name))?;
    }
    sim.finish_and_clear();
    eprintln!(
        "simulated {} tasks ({} demonstrations, {} rollouts each) in {:.0} s",
        tasks.len(),
        counts.demos,
        counts.rollouts,
        started.elapsed().as_secs_f64()
    );

    // 2. Training, the tasks in parallel (burn's CPU backend uses one core per task).
    let baseline_config = if args.quick {
        rafail_baselines::BaselineConfig::quick()
    } else {
        rafail_baselines::BaselineConfig {
            seed,
            ..Default::default()
        }
    };
    let train_started = Instant::now();
    let total_stages = tasks.len() * rafail_train::Stage::ALL.len();
    let progress = bar(total_stages, "train");
    let trained: Vec<Result<Trained, String>> = std::thread::scope(|scope| {
        let handles: Vec<_> = tasks
            .iter()
            .map(|&task| {
                let (progress, config) = (&progress, &config);
                let (baseline_config, no_baselines) = (&baseline_config, args.no_baselines);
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
                        let folds = rafail_baselines::Folds {
                            training: &trained.report.training_episodes,
                            folds: &trained.report.folds,
                            held_out: Some(rafail_baselines::HeldOutProgress {
                                episodes: &trained.report.calibration_episodes,
                                traces: &trained.report.calibration_traces,
                            }),
                        };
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
                    Ok(Trained {
                        task,
                        dir,
                        bundle: trained.bundle,
                        report: trained.report,
                        baselines,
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
        rafail_train::write_report(&t.dir.join("training-report"), &t.report)?;
        let exported = rafail_exporter::export(t.task, &t.bundle)
            .map_err(|e| format!("{}: export: {e}", t.task.name))?;
        exported
            .write_dir(&t.dir.join("onnx"))
            .map_err(|e| format!("{}: {e}", t.dir.join("onnx").display()))?;
    }

    // 4. Evaluation on the rollouts (the ablations recalibrated on training's held-out records).
    let eval_started = Instant::now();
    let total: usize = counts.rollouts * trained.len();
    let progress = bar(total, "evaluate");
    let mut evals = Vec::with_capacity(trained.len());
    for (i, t) in trained.iter().enumerate() {
        let demos = t.dir.join("demos.zarr");
        let calibration = rafail_eval::CalibrationData {
            demos: &demos,
            episodes: &t.report.calibration_episodes,
            alpha: t.report.alpha,
            heldout: Some(&t.report.calibration_traces),
        };
        progress.set_message(t.task.name.to_string());
        let eval = rafail_eval::evaluate(
            t.task,
            &t.bundle,
            &t.dir.join("rollouts.zarr"),
            Some(calibration),
            // Rollouts only: the calibration records come from training.
            &mut |done, total| {
                let rollouts_done = done.saturating_sub(total.saturating_sub(counts.rollouts));
                progress.set_position((i * counts.rollouts + rollouts_done) as u64);
            },
        )
        .map_err(|e| format!("{}: evaluation: {e}", t.task.name))?;
        let mut eval = eval;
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
        evals.push(eval);
    }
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

/// Prints the replicate summary: per row, the overall balanced accuracy per seed, mean and std.
fn print_replicates(seeds: &[u64], rows: &[rafail_eval::replicates::ReplicateRow]) {
    let show = |v: f64| rafail_eval::metrics::show(v, 3);
    let mut header = format!("{:<28}", "Overall Acc.");
    for seed in seeds {
        header.push_str(&format!(" {:>7}", format!("seed {seed}")));
    }
    println!("{header} {:>6} {:>6} {:>7}", "mean", "std", "best on");
    for row in rows {
        let mut line = format!("{:<28}", row.method);
        for a in &row.accuracy {
            line.push_str(&format!(" {:>7}", a.map_or("n/a".to_string(), show)));
        }
        println!(
            "{line} {:>6} {:>6} {:>7}",
            show(row.mean),
            show(row.std),
            row.best_on
        );
    }
}

/// Prints the pooled (`Overall`) rows: method, balanced accuracy, TPR, FPR.
fn print_overall(evals: &[rafail_eval::TaskEval]) {
    println!("{:<28} {:>6} {:>6} {:>6}", "Overall", "Acc.", "TPR", "FPR");
    for (method, m) in rafail_eval::metrics::overall(evals) {
        let show = |v: f64| rafail_eval::metrics::show(v, 2);
        println!(
            "{method:<28} {:>6} {:>6} {:>6}",
            show(m.balanced_accuracy),
            show(m.tpr),
            show(m.fpr)
        );
    }
}
