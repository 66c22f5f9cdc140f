//! `rafail eval`: a trained bundle on a rollout store, through the runtime detector on a logical
//! 10 Hz clock, to `episodes.csv`, `steps.csv`, `metrics.csv`, `report.md` and plots (see
//! `rafail_eval`).
//!
//! The ablation rows need the bundle's calibration demonstrations: the demo store and the
//! calibration episode indices come from the training report (`report.json`, by default the
//! one `rafail train` wrote beside the bundle), the store path overridable with `--demos`; the
//! detector-level rule's row needs the report's scales too.
//!
//! Optional extras: `--fresh-demos` (demonstrations never trained or calibrated on: the measured
//! false-alarm rate of each calibration rule), the untrained-encoder variant
//! (`--untrained-encoder`, by default `<model stem>.untrained-encoder.rfb` beside the model when
//! it exists, calibrated from the report's `untrained_encoder`) and `--policy` (the learned
//! policy of the rollouts: the baselines on its embedding, ACE and FIPER,
//! `rafail_baselines::policy`, and the detector fed by its heads,
//! `rafail_eval::evaluate::policy_heads_row`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use rafail::runtime::bundle::Bundle;
use rafail_train::pipeline::VariantReport;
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
    /// A store of fresh demonstrations of the task (`rafail sim --fresh-demos`), never trained
    /// or calibrated on: `report.md` gives the detector's false-alarm rate on them with a 95%
    /// interval, per calibration rule (the direct check of the conformal claim).
    #[arg(long, value_name = "STORE")]
    fresh_demos: Option<PathBuf>,
    /// The untrained-encoder variant's bundle for the `RAFAIL (<gate mode>, untrained encoder)`
    /// row (default: `<model stem>.untrained-encoder.rfb` beside the model, when it exists);
    /// calibrated from the training report's `untrained_encoder`.
    #[arg(long, value_name = "BUNDLE")]
    untrained_encoder: Option<PathBuf>,
    /// Leave out the Scene ablation and the OOD baselines on the scene cloud (fitted here on the
    /// training report's demonstrations and folds, about a minute per task); the rows of
    /// `--policy` stay.
    #[arg(long)]
    no_baselines: bool,
    /// The learned policy that produced the rollouts (`rafail sim --policy`): adds the rows that
    /// read it, the OOD baselines on its observation embedding (`RND (policy)`, `PCA-kmeans
    /// (policy)`, `logpZO (policy)`, `logpO (policy)`), `ACE` and `FIPER` on the chunks it
    /// samples at every frame (fitted and calibrated like the baselines, on the training
    /// report's demonstrations and folds, which should be the policy's training
    /// demonstrations), and, when the rollout store holds the policy's heads, the detector fed
    /// by them (`RAFAIL (<gate mode>, policy heads)`).
    #[arg(long, value_name = "POLICY.rfp")]
    policy: Option<PathBuf>,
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
    /// The deployed scorers' scales and, per calibration episode, its fold's (`scales`,
    /// `fold_scales`), for the detector-level rule; `None` in reports written before it.
    scales: Option<(Vec<f32>, Vec<Vec<f32>>)>,
    /// The untrained-encoder variant's calibration (`untrained_encoder`; `None` when training
    /// made none).
    untrained_encoder: Option<VariantReport>,
    /// The training configuration (`config`): the Scene row gets its encoder and RND budget.
    config: Option<rafail_train::TrainConfig>,
}

impl TrainingReport {
    /// The calibration data of the deployed bundle.
    fn calibration(&self) -> rafail_eval::CalibrationData<'_> {
        rafail_eval::CalibrationData {
            demos: &self.demos,
            episodes: &self.episodes,
            alpha: self.alpha,
            heldout: self.heldout.as_deref(),
            scales: self.scales.as_ref().map(|(s, _)| s.as_slice()),
            fold_scales: self.scales.as_ref().map(|(_, f)| f.as_slice()),
        }
    }

    /// The calibration data of the untrained-encoder variant.
    fn variant_calibration(&self) -> Option<rafail_eval::CalibrationData<'_>> {
        let v = self.untrained_encoder.as_ref()?;
        Some(rafail_eval::CalibrationData {
            demos: &self.demos,
            episodes: &self.episodes,
            alpha: self.alpha,
            heldout: Some(&v.calibration_traces),
            scales: Some(&v.scales),
            fold_scales: Some(&v.fold_scales),
        })
    }
}

/// `json[key]` deserialised, `None` when absent or null (a macro: the target type is inferred at
/// each use, without naming serde's trait here).
macro_rules! optional {
    ($json:expr, $key:literal, $path:expr) => {
        match $json.get($key) {
            None | Some(serde_json::Value::Null) => None,
            Some(value) => Some(
                serde_json::from_value(value.clone())
                    .map_err(|e| format!("{}: `{}`: {e}", $path.display(), $key))?,
            ),
        }
    };
}

fn training_report(path: &Path) -> Result<TrainingReport, String> {
    let text =
        crate::input::read_text_bounded(path, crate::input::MAX_REPORT_BYTES, "training report")?;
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
    let heldout = optional!(json, "calibration_traces", path);
    let training: Option<Vec<usize>> = optional!(json, "training_episodes", path);
    let folds = training.zip(optional!(json, "folds", path));
    let scales: Option<Vec<f32>> = optional!(json, "scales", path);
    let scales = scales.zip(optional!(json, "fold_scales", path));
    Ok(TrainingReport {
        episodes,
        alpha,
        demos: PathBuf::from(data),
        heldout,
        folds,
        scales,
        untrained_encoder: optional!(json, "untrained_encoder", path),
        config: optional!(json, "config", path),
    })
}

fn read_bundle(path: &Path) -> Result<Bundle, String> {
    Bundle::from_bytes(&crate::input::read_bounded(
        path,
        crate::input::MAX_MODEL_BYTES,
        "model bundle",
    )?)
    .map_err(|e| format!("{}: {e}", path.display()))
}

/// The untrained-encoder variant's bundle: `--untrained-encoder`, or the default path when a
/// file is there. Named explicitly, it needs the report's calibration of the variant.
fn untrained_encoder(
    args: &EvalArgs,
    report: Option<&TrainingReport>,
) -> Result<Option<Bundle>, String> {
    let default = crate::train::untrained_encoder_path(&args.model);
    let (path, named) = match &args.untrained_encoder {
        Some(path) => (path.clone(), true),
        None if default.is_file() => (default, false),
        None => return Ok(None),
    };
    if report.is_none_or(|r| r.untrained_encoder.is_none()) {
        let why = format!(
            "{}: the training report has no `untrained_encoder` calibration for it",
            path.display()
        );
        if named {
            return Err(why);
        }
        eprintln!("{why}; the untrained-encoder row is left out");
        return Ok(None);
    }
    read_bundle(&path).map(Some)
}

/// The policy file at `path`, refused unless it is for `task`.
fn read_policy(
    path: &Path,
    task: &'static rafail::TaskTable,
) -> Result<rafail_policy::Policy, String> {
    let policy = rafail_policy::file::load(path, &burn::tensor::Device::flex())?;
    rafail_baselines::policy::check_policy(task, &policy)
        .map_err(|e| format!("{}: {e} (the bundle's task)", path.display()))?;
    Ok(policy)
}

/// The baselines' configuration for `report`'s training: the Scene row gets its encoder and RND
/// budget.
fn baseline_config(report: &TrainingReport) -> rafail_baselines::BaselineConfig {
    let config = rafail_baselines::BaselineConfig::default();
    match &report.config {
        Some(training) => config.with_training_budget(training),
        None => config,
    }
}

/// The training report's demonstrations and folds, as the baselines' fits take them.
fn folds(report: &TrainingReport) -> Option<rafail_baselines::Folds<'_>> {
    let (training, folds) = report.folds.as_ref()?;
    Some(rafail_baselines::Folds {
        training,
        folds,
        held_out: report
            .heldout
            .as_deref()
            .map(|traces| rafail_baselines::HeldOutProgress {
                episodes: &report.episodes,
                traces,
            }),
    })
}

fn eval(args: &EvalArgs) -> Result<(), String> {
    // Before the evaluation: the report directory must be writable.
    crate::output::ensure_writable_dir(&args.out)?;
    let bundle = read_bundle(&args.model)?;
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
    let variant = untrained_encoder(args, calibration.as_ref())?;
    // Before the evaluation: a policy file that cannot be read, or of another task, or without
    // the demonstrations and folds its rows are calibrated on, is refused.
    let policy = match &args.policy {
        Some(path) => {
            let policy = read_policy(path, task)?;
            let report = calibration.as_ref().filter(|r| r.folds.is_some());
            if report.is_none() {
                return Err(format!(
                    "--policy: the policy rows are calibrated on the training report's \
                     demonstrations and folds (`training_episodes`, `folds`), and {} has none",
                    report_path.display()
                ));
            }
            Some((path, policy))
        }
        None => None,
    };
    let progress = ProgressBar::new(0);
    progress.set_style(
        ProgressStyle::with_template("{prefix:>10} [{bar:30}] {pos}/{len} ({elapsed})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    progress.set_prefix("evaluate");
    let extras = rafail_eval::evaluate::Extras {
        fresh_demos: args.fresh_demos.as_deref(),
        untrained_encoder: variant.as_ref().zip(
            calibration
                .as_ref()
                .and_then(TrainingReport::variant_calibration),
        ),
    };
    let eval = rafail_eval::evaluate::evaluate_with(
        task,
        &bundle,
        &args.data,
        calibration.as_ref().map(TrainingReport::calibration),
        extras,
        &mut |done, total| {
            progress.set_length(total as u64);
            progress.set_position(done as u64);
        },
    )?;
    progress.finish_and_clear();
    let mut eval = eval;
    if policy.is_some() {
        match rafail_eval::evaluate::policy_heads_row(task, &bundle, &args.data, &mut |_, _| {})? {
            Some(row) => eval.methods.push(row),
            None => eval.notes.push(format!(
                "The detector fed by the policy's heads is omitted: {} has no \
                 data/policy_importance and data/policy_progress (rollouts of `rafail sim \
                 --policy` have them).",
                args.data.display()
            )),
        }
    }
    match calibration.as_ref().and_then(|r| folds(r).map(|f| (r, f))) {
        _ if args.no_baselines => {}
        Some((report, folds)) => {
            eprintln!(
                "fitting the Scene ablation and the baselines on {}",
                report.demos.display()
            );
            let fitted = rafail_baselines::fit(
                task,
                &bundle,
                &report.demos,
                folds,
                &baseline_config(report),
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
    if let Some(((path, policy), report)) = policy.as_ref().zip(calibration.as_ref()) {
        let folds = folds(report).expect("checked before the evaluation");
        eprintln!(
            "fitting the policy rows of {} on {}",
            path.display(),
            report.demos.display()
        );
        let config = baseline_config(report);
        let fitted = rafail_baselines::policy::fit(
            task,
            &bundle,
            policy,
            &report.demos,
            folds,
            &config,
            &mut |_, _, _| {},
        )
        .map_err(|e| format!("{}: {e}", path.display()))?;
        let scored = rafail_baselines::policy::score_store(
            task,
            &fitted,
            policy,
            &args.data,
            &mut |_, _, _| {},
        )?;
        eval.methods.extend(scored.methods);
        eval.notes.extend(fitted.notes());
    }
    let written = rafail_eval::write_report(&args.out, std::slice::from_ref(&eval))?;
    for path in written {
        println!("wrote {}", path.display());
    }
    Ok(())
}
