//! `rafail eval`: a trained bundle on a rollout store, through the runtime detector on a logical
//! 10 Hz clock, to `episodes.csv`, `steps.csv`, `metrics.csv`, `report.md` and plots (see
//! `rafail_eval`).
//!
//! The ablation rows need the bundle's calibration demonstrations: the demo store and the
//! calibration episode indices come from the training report (`report.json`, by default the
//! one `rafail train` wrote beside the bundle), the store path overridable with `--demos`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use rafail::runtime::bundle::Bundle;
use rafail_train::replay::StepRecord;

use crate::fail;

/// Arguments of `rafail eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Model bundle from `rafail train`.
    #[arg(long)]
    model: PathBuf,
    /// Rollout store (zarr) of the bundle's task: successful and failed executions, labelled.
    /// Never the demonstrations the bundle was calibrated on (refused).
    #[arg(long)]
    data: PathBuf,
    /// Report directory.
    #[arg(long)]
    out: PathBuf,
    /// The training report (default: `training-report/report.json` beside the bundle); gives
    /// the calibration episodes for the ablation rows.
    #[arg(long)]
    training_report: Option<PathBuf>,
    /// The demonstration store the bundle was trained on (default: the training report's).
    #[arg(long)]
    demos: Option<PathBuf>,
    /// Leave out the Scene ablation and the OOD baselines (fitted here on the training report's
    /// demonstrations and folds, about a minute per task).
    #[arg(long)]
    no_baselines: bool,
}

/// Runs `rafail eval`.
pub fn run(args: &EvalArgs) -> ExitCode {
    match eval(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => fail(&e),
    }
}

/// What `rafail eval` needs from a training report.
struct TrainingReport {
    /// Calibration episode indices.
    episodes: Vec<usize>,
    /// Target alpha.
    alpha: f32,
    /// The demonstration store.
    demos: PathBuf,
    /// Held-out per-step records of the calibration episodes (`calibration_traces`; reports
    /// written before cross-fitting have none).
    heldout: Option<Vec<Vec<StepRecord>>>,
    /// Training episodes and calibration folds (`training_episodes`, `folds`), for fitting the
    /// baselines the same way; `None` in reports written before cross-fitting.
    folds: Option<(Vec<usize>, Vec<Vec<usize>>)>,
}

fn training_report(path: &Path) -> Result<TrainingReport, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let json: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let bad = |what: &str| format!("{}: no valid `{what}`", path.display());
    let episodes = json["calibration_episodes"]
        .as_array()
        .ok_or_else(|| bad("calibration_episodes"))?
        .iter()
        .map(|v| {
            v.as_u64()
                .map(|e| e as usize)
                .ok_or_else(|| bad("calibration_episodes"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let alpha = json["alpha"].as_f64().ok_or_else(|| bad("alpha"))? as f32;
    let data = json["data"].as_str().ok_or_else(|| bad("data"))?;
    let heldout = match json.get("calibration_traces") {
        None => None,
        Some(traces) => Some(
            serde_json::from_value(traces.clone())
                .map_err(|e| format!("{}: `calibration_traces`: {e}", path.display()))?,
        ),
    };
    let folds = match (json.get("training_episodes"), json.get("folds")) {
        (Some(training), Some(folds)) => Some((
            serde_json::from_value(training.clone())
                .map_err(|e| format!("{}: `training_episodes`: {e}", path.display()))?,
            serde_json::from_value(folds.clone())
                .map_err(|e| format!("{}: `folds`: {e}", path.display()))?,
        )),
        _ => None,
    };
    Ok(TrainingReport {
        episodes,
        alpha,
        demos: PathBuf::from(data),
        heldout,
        folds,
    })
}

fn eval(args: &EvalArgs) -> Result<(), String> {
    let bundle = Bundle::from_bytes(
        &std::fs::read(&args.model).map_err(|e| format!("{}: {e}", args.model.display()))?,
    )
    .map_err(|e| format!("{}: {e}", args.model.display()))?;
    let task = rafail::task(&bundle.task).ok_or_else(|| {
        format!(
            "{}: the bundle is for task `{}`, which is not compiled into this build",
            args.model.display(),
            bundle.task
        )
    })?;
    let report_path = args.training_report.clone().unwrap_or_else(|| {
        args.model
            .parent()
            .unwrap_or(Path::new("."))
            .join("training-report/report.json")
    });
    let calibration = if report_path.is_file() {
        let mut report = training_report(&report_path)?;
        if let Some(demos) = &args.demos {
            report.demos = demos.clone();
        }
        Some(report)
    } else {
        eprintln!(
            "no training report at {}: the ablation rows (recalibrated thresholds) are left out; \
             pass --training-report",
            report_path.display()
        );
        None
    };
    let store =
        rafail_data::EpisodeStore::open_for_task(&args.data, task).map_err(|e| e.to_string())?;
    let progress = ProgressBar::new(store.len() as u64);
    progress.set_style(
        ProgressStyle::with_template("{prefix:>10} [{bar:30}] {pos}/{len} ({elapsed})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    progress.set_prefix("evaluate");
    let eval = rafail_eval::evaluate(
        task,
        &bundle,
        &args.data,
        calibration
            .as_ref()
            .map(|report| rafail_eval::CalibrationData {
                demos: &report.demos,
                episodes: &report.episodes,
                alpha: report.alpha,
                heldout: report.heldout.as_deref(),
            }),
        &mut |_, _| progress.inc(1),
    )?;
    progress.finish_and_clear();
    let mut eval = eval;
    match calibration
        .as_ref()
        .and_then(|r| r.folds.as_ref().map(|f| (r, f)))
    {
        _ if args.no_baselines => {}
        Some((report, (training, folds))) => {
            eprintln!(
                "fitting the Scene ablation and the baselines on {}",
                report.demos.display()
            );
            let config = rafail_baselines::BaselineConfig::default();
            let fitted = rafail_baselines::fit(
                task,
                &bundle,
                &report.demos,
                rafail_baselines::Folds {
                    training,
                    folds,
                    held_out: report.heldout.as_deref().map(|traces| {
                        rafail_baselines::HeldOutProgress {
                            episodes: &report.episodes,
                            traces,
                        }
                    }),
                },
                &config,
                &mut |_, _, _| {},
            )?;
            let scored =
                rafail_baselines::score_store(task, &fitted, &args.data, &mut |_, _, _| {})?;
            eval.methods.extend(scored.methods);
            eval.notes.extend(fitted.notes());
        }
        None => eval.notes.push(
            "The Scene ablation and the baselines are omitted: they are fitted on the \
             demonstrations and folds of the training report (`training_episodes`, `folds`), \
             which was not given or predates them."
                .to_string(),
        ),
    }
    let written = rafail_eval::write_report(&args.out, std::slice::from_ref(&eval))?;
    for path in written {
        println!("wrote {}", path.display());
    }
    Ok(())
}
