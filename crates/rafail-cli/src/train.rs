//! `rafail train`: the offline pipeline from a demonstration store to a model bundle and a
//! training report (see `rafail_train::pipeline`), and beside the bundle the untrained-encoder
//! variant's bundle ([`untrained_encoder_path`]) when the configuration trains it
//! (`variants.untrained_encoder`, on by default).

use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use rafail_train::{Preferences, Stage, TrainConfig};

use crate::fail;

/// Arguments of `rafail train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Demonstration store (zarr): successful episodes with RGB frames.
    #[arg(long, required_unless_present = "print_config")]
    data: Option<PathBuf>,
    /// Output model bundle.
    #[arg(long, required_unless_present = "print_config")]
    out: Option<PathBuf>,
    /// Training configuration (train.toml); every field is optional, see `--print-config`.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Preferences from `rafail annotate` (default: annotate with the oracle on the store's
    /// ground truth, `[annotation]` of the config).
    #[arg(long)]
    prefs: Option<PathBuf>,
    /// Task (default: the store's `task` attribute).
    #[arg(long)]
    task: Option<String>,
    /// Where to write the report (default: `training-report/` beside the bundle).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Compute device: `cpu` (burn's flex backend) or, in a build with the `cuda` feature,
    /// `cuda` / `cuda:N`.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Seed (overrides the config's `seed`).
    #[arg(long)]
    seed: Option<u64>,
    /// Print the default configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
    /// Replace an existing bundle.
    #[arg(long)]
    force: bool,
}

/// Where the untrained-encoder variant of the bundle at `model` is written (and where `rafail
/// eval` looks for it): `<stem>.untrained-encoder.rfb` beside it.
pub fn untrained_encoder_path(model: &Path) -> PathBuf {
    model.with_extension("untrained-encoder.rfb")
}

/// Runs `rafail train`.
pub fn run(args: &TrainArgs) -> ExitCode {
    match train(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => fail(&e),
    }
}

fn train(args: &TrainArgs) -> Result<(), String> {
    let mut config = match &args.config {
        Some(path) => {
            let text = crate::input::read_text_bounded(
                path,
                crate::input::MAX_CONFIG_BYTES,
                "training configuration",
            )?;
            TrainConfig::from_toml(&text).map_err(|e| format!("{}: {e}", path.display()))?
        }
        None => TrainConfig::default(),
    };
    if args.print_config {
        print!("{}", config.to_toml());
        return Ok(());
    }
    let (Some(data), Some(out)) = (&args.data, &args.out) else {
        return Err("--data and --out are required".into());
    };
    if let Some(seed) = args.seed {
        config.seed = seed;
    }
    crate::output::refuse_existing(out, args.force)?;
    // Before hours of training: the bundle's directory must be writable.
    crate::output::ensure_writable_parent(out)?;
    // And the report's: a bundle without its report cannot be evaluated with the ablations.
    let report_dir = args.report.clone().unwrap_or_else(|| {
        out.parent()
            .map(|p| p.join("training-report"))
            .unwrap_or_else(|| PathBuf::from("training-report"))
    });
    crate::output::ensure_writable_dir(&report_dir)?;
    let task_name = match &args.task {
        Some(t) => t.clone(),
        None => rafail_data::EpisodeStore::open(data)
            .map_err(|e| e.to_string())?
            .layout()
            .task
            .clone(),
    };
    let task = rafail::task(&task_name).ok_or_else(|| {
        let names: Vec<&str> = rafail::TASKS.iter().map(|t| t.name).collect();
        format!(
            "task `{task_name}` is not compiled into this build (compiled: {})",
            names.join(", ")
        )
    })?;
    let preferences = match &args.prefs {
        None => Preferences::Oracle,
        Some(path) => {
            let file = std::fs::File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
            let (header, prefs) = rafail_annotate::read_jsonl(&mut BufReader::new(file))
                .map_err(|e| format!("{}: {e}", path.display()))?;
            if header.task != task.name || header.spec_hash != task.spec_hash {
                return Err(format!(
                    "{}: preferences for task `{}` (spec hash {:016x}), training task `{}` ({:016x}); annotate this store again",
                    path.display(),
                    header.task,
                    header.spec_hash,
                    task.name,
                    task.spec_hash
                ));
            }
            Preferences::Given(prefs)
        }
    };
    let device = rafail_labelers::device(&args.device)?;
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>20} [{bar:30}] {pos}/{len} {msg} ({elapsed})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let mut current = None;
    let started = std::time::Instant::now();
    let trained = rafail_train::train(
        task,
        data,
        preferences,
        &config,
        &device,
        &mut |stage, step| {
            if current != Some(stage) {
                if let Some(done) = current {
                    finish_line(&bar, done);
                }
                current = Some(stage);
                bar.reset();
                bar.set_prefix(stage.name());
                bar.set_length(0);
                bar.set_message("");
            }
            if let Some(step) = step {
                bar.set_length(step.total_steps as u64);
                bar.set_position(step.step as u64);
                if step.loss != 0.0 {
                    bar.set_message(format!("loss {:.4}", step.loss));
                }
            }
        },
    )?;
    if let Some(done) = current {
        finish_line(&bar, done);
    }
    bar.finish_and_clear();
    trained
        .bundle
        .write_file(out)
        .map_err(|e| format!("{}: {e}", out.display()))?;
    let variant = untrained_encoder_path(out);
    match &trained.untrained_encoder {
        Some(bundle) => bundle
            .write_file(&variant)
            .map_err(|e| format!("{}: {e}", variant.display()))?,
        // A variant left by an earlier run would be evaluated against this run's report.
        None if variant.exists() => std::fs::remove_file(&variant).map_err(|e| {
            format!(
                "{}: cannot remove the stale variant: {e}",
                variant.display()
            )
        })?,
        None => {}
    }
    rafail_train::write_report(&report_dir, &trained.report)?;
    let r = &trained.report;
    let thresholds: Vec<String> = r
        .calibration
        .iter()
        .map(|c| format!("{} {:.4}", c.name, c.threshold))
        .collect();
    println!(
        "trained {} on {} demonstrations ({} calibration, {}) in {:.0} s: {}",
        task.name,
        {
            let mut used = r.training_episodes.clone();
            used.extend(&r.calibration_episodes);
            used.sort_unstable();
            used.dedup();
            used.len()
        },
        r.calibration_episodes.len(),
        match r.calibration_method {
            rafail_train::config::CalibrationMethod::Split => "split".to_string(),
            rafail_train::config::CalibrationMethod::CrossFit =>
                format!("cross-fit, {} folds", r.folds.len()),
        },
        started.elapsed().as_secs_f64(),
        out.display()
    );
    println!(
        "thresholds (alpha {} target, {} achieved): {}",
        r.alpha,
        r.achieved_alpha,
        thresholds.join(", ")
    );
    if let Some(q) = &r.quality {
        let mean =
            q.progress_spearman.iter().sum::<f64>() / q.progress_spearman.len().max(1) as f64;
        println!("progress labeler Spearman vs ground truth: mean {mean:.3}");
    }
    if trained.untrained_encoder.is_some() {
        println!("untrained-encoder variant: {}", variant.display());
    }
    println!("report: {}", report_dir.join("report.md").display());
    Ok(())
}

/// Prints the finished stage's line (visible in logs without a terminal too).
fn finish_line(bar: &ProgressBar, stage: Stage) {
    let line = format!(
        "{:>20} done in {:.1} s",
        stage.name(),
        bar.elapsed().as_secs_f64()
    );
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}
