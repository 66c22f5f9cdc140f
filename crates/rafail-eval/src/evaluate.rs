//! [`evaluate`]: a trained bundle on a labelled rollout store. Every rollout is replayed through
//! the runtime detector (native engine, logical 10 Hz clock, importance and progress from the
//! bundle's estimator); the detector's own latched alarm is the `RAFAIL (gate)` row and the
//! ablations are recomputed offline from the same recorded scores with thresholds calibrated
//! for their own statistic on the calibration demonstrations.
//!
//! Who sees which data: rollouts are only scored, never used to train or calibrate; a rollout
//! store the bundle was calibrated on is refused, and calibration demonstrations must be the
//! store the bundle records.

use std::path::Path;

use firmware_like_runtime::bundle::Bundle;
use firmware_like_runtime::tables::{GateMode, TaskTable};
use rafail_data::EpisodeStore;
use rafail_train::data::{load_episode, store_hash};
use rafail_train::replay::{StepRecord, replay};
use serde::Serialize;

use crate::method::{
    MethodEval, Rule, Thresholds, detector_verdict, episode_maxima, float_list, latch, thresholds,
};
use crate::metrics::Confusion;

/// The detector's row.
pub const GATE: &str = "RAFAIL (gate)";
/// Ablation: `f = [r * s > theta]`.
pub const WEIGHT: &str = "RAFAIL (weight)";
/// Ablation: the gate with `theta_imp = 0`.
pub const THETA_IMP_ZERO: &str = "RAFAIL (theta_imp = 0)";
/// Ablation of the persistence when the spec sets one (`persistence_ticks > 1`): the detector's
/// rule firing on the first step over the threshold, the paper's instantaneous rule.
pub const NO_PERSISTENCE: &str = "RAFAIL (gate, persistence 1)";
/// Ablation of the persistence when the spec sets none (the paper's rule, the shipped specs):
/// the detector's rule firing once it held on [`STUDIED_PERSISTENCE`] consecutive steps.
pub const WITH_PERSISTENCE: &str = "RAFAIL (gate, persistence 3)";
/// The persistence of the [`WITH_PERSISTENCE`] row (0.3 s at 10 Hz).
pub const STUDIED_PERSISTENCE: u16 = 3;

/// The calibration alphas of the sweep plot.
pub const SWEEP_ALPHAS: [f32; 10] = [0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5];

/// The demonstrations the bundle was calibrated on (the training report's
/// `calibration_episodes` of its demonstration store), for calibrating the ablations.
#[derive(Clone, Copy, Debug)]
pub struct CalibrationData<'a> {
    /// The demonstration store (its fingerprint must be the bundle's `data_hash`).
    pub demos: &'a Path,
    /// Calibration episode indices in that store (successful demonstrations).
    pub episodes: &'a [usize],
    /// Target miscoverage of the ablations' thresholds.
    pub alpha: f32,
    /// The held-out per-step records of `episodes` from training (the training report's
    /// `calibration_traces`). Required for a cross-fitted bundle, whose deployed scorers trained
    /// on every demonstration: replaying them would give in-sample scores. Without them (split
    /// calibration) the episodes are replayed through the bundle.
    pub heldout: Option<&'a [Vec<StepRecord>]>,
}

/// Ground truth of one rollout.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct EpisodeTruth {
    /// Episode index in the rollout store.
    pub episode: usize,
    /// The execution succeeded.
    pub success: bool,
    /// Annotated failure step.
    pub failure_step: Option<usize>,
    /// Annotated failing relationship (name).
    pub failure_relationship: Option<String>,
    /// Steps.
    pub length: usize,
}

/// One relationship at one step of a replay.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct TracePoint {
    /// Both entities were observed (otherwise the score is 0 and nothing could fire).
    pub observed: bool,
    /// RND score.
    pub score: f32,
    /// Threshold of the gate method.
    pub threshold: f32,
    /// Importance the detector used.
    pub importance: f32,
    /// The detector fired this relationship this step (its rule, after the persistence).
    pub fired: bool,
}

/// A replayed rollout, for the trace plots: `steps[step][relationship]`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EpisodeTrace {
    /// Episode index in the rollout store.
    pub episode: usize,
    /// Per step: the task progress the detector used.
    pub progress: Vec<f32>,
    /// Per step, per relationship.
    pub steps: Vec<Vec<TracePoint>>,
}

/// TPR and FPR of the detector's rule with thresholds recalibrated at one alpha.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SweepPoint {
    /// Target alpha.
    pub alpha: f32,
    /// Achieved alpha (worst over relationships).
    pub achieved_alpha: f32,
    /// TPR on the rollouts.
    pub tpr: f64,
    /// FPR on the rollouts.
    pub fpr: f64,
}

/// The evaluation of one task.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TaskEval {
    /// Task name.
    pub task: String,
    /// Relationship names in spec order (verdicts' `firing_relationship` indexes them).
    pub relationships: Vec<String>,
    /// Rollout store path.
    pub rollouts: String,
    /// Longest successful rollout, in steps: the delay normaliser. When no rollout succeeded,
    /// the longest calibration demonstration (see `max_success_len_from`); 0 when neither.
    pub max_success_len: usize,
    /// Where `max_success_len` comes from.
    pub max_success_len_from: String,
    /// The rows: the detector first, then the ablations (when calibration data was given).
    pub methods: Vec<MethodEval>,
    /// Ground truth per rollout, in store order.
    pub episodes: Vec<EpisodeTruth>,
    /// Per rollout replay records (scores, gate thresholds, importances) for plotting.
    #[serde(skip)]
    pub traces: Vec<EpisodeTrace>,
    /// The detector rule's TPR/FPR over [`SWEEP_ALPHAS`] (empty without calibration data).
    pub alpha_sweep: Vec<SweepPoint>,
    /// Rollouts where the offline recomputation of the detector's rule disagrees with its
    /// latched alarm (empty unless something is broken).
    pub gate_recomputation_mismatches: Vec<usize>,
    /// Largest relative difference between the bundle's thresholds and the detector rule's
    /// thresholds recomputed from the calibration demonstrations at the bundle's alpha.
    pub gate_threshold_deviation: Option<f32>,
    /// Calibration demonstrations used for the ablations (0 without).
    pub calibration_episodes: usize,
    /// Things the report must say (rows omitted and why, fallbacks).
    pub notes: Vec<String>,
}

/// Evaluates `bundle` on the rollouts in `rollouts` (see the module docs). `on_episode(done,
/// total)` reports progress over the calibration demonstrations and the rollouts.
pub fn evaluate(
    task: &'static TaskTable,
    bundle: &Bundle,
    rollouts: &Path,
    calibration: Option<CalibrationData<'_>>,
    on_episode: &mut dyn FnMut(usize, usize),
) -> Result<TaskEval, String> {
    if bundle.task != task.name {
        return Err(format!(
            "the bundle is for task `{}`, not `{}`",
            bundle.task, task.name
        ));
    }
    let r = task.relationships.len();
    if bundle.thresholds.len() != r {
        return Err(format!(
            "the bundle has {} thresholds; task `{}` has {r} relationships",
            bundle.thresholds.len(),
            task.name
        ));
    }
    let store = EpisodeStore::open_for_task(rollouts, task)
        .map_err(|e| format!("{}: {e}", rollouts.display()))?;
    if store_hash(&store)? == bundle.calibration.data_hash {
        return Err(format!(
            "{}: the bundle was trained and calibrated on this very store (its fingerprint is \
             the bundle's data_hash {:016x}); evaluate on rollouts the model has not seen",
            rollouts.display(),
            bundle.calibration.data_hash
        ));
    }
    let done_before = calibration.map_or(0, |cal| cal.episodes.len());
    let total = done_before + store.len();
    on_episode(0, total);
    let demos = match calibration {
        Some(cal) => Some(calibration_records(task, bundle, &cal, &mut |done, _| {
            on_episode(done, total);
        })?),
        None => None,
    };

    let mut truths = Vec::with_capacity(store.len());
    let mut records: Vec<Vec<StepRecord>> = Vec::with_capacity(store.len());
    for e in 0..store.len() {
        let labels = store
            .labels(e)
            .map_err(|err| format!("{}: {err}", rollouts.display()))?;
        let episode = load_episode(task, &store, e)?;
        let steps = replay(task, bundle, &episode, None)
            .map_err(|err| format!("{} episode {e}: {err}", rollouts.display()))?;
        truths.push(EpisodeTruth {
            episode: e,
            success: labels.success,
            failure_step: usize::try_from(labels.failure_step).ok(),
            failure_relationship: usize::try_from(labels.failure_relationship)
                .ok()
                .and_then(|k| task.relationships.get(k))
                .map(|rel| rel.name.to_string()),
            length: steps.len(),
        });
        records.push(steps);
        on_episode(done_before + e + 1, total);
    }

    let mut notes = Vec::new();
    let detector = Rule::detector(task);
    let detector_name = match detector.mode {
        GateMode::Gate => GATE.to_string(),
        GateMode::Weight => WEIGHT.to_string(),
        GateMode::None => "RAFAIL (no gate)".to_string(),
    };
    let mut gate_hyper = detector.describe();
    gate_hyper.extend([
        ("thresholds".to_string(), float_list(&bundle.thresholds)),
        (
            "alpha (bundle)".to_string(),
            format!(
                "{} target, {} achieved",
                bundle.calibration.alpha, bundle.calibration.achieved_alpha
            ),
        ),
        (
            "calibration episodes (bundle)".to_string(),
            bundle.calibration.episodes.to_string(),
        ),
        ("labels".to_string(), "bundle estimator".to_string()),
    ]);
    let mut methods = vec![MethodEval {
        name: detector_name,
        hyperparameters: gate_hyper,
        verdicts: records.iter().map(|s| detector_verdict(s)).collect(),
    }];
    let gate_recomputation_mismatches: Vec<usize> = records
        .iter()
        .zip(&methods[0].verdicts)
        .enumerate()
        .filter(|(_, (steps, v))| latch(detector, &bundle.thresholds, steps) != **v)
        .map(|(e, _)| e)
        .collect();

    let mut alpha_sweep = Vec::new();
    let mut gate_threshold_deviation = None;
    let mut calibration_episodes = 0;
    let mut demo_max_len = 0;
    match (&calibration, &demos) {
        (Some(cal), Some(demos)) => {
            calibration_episodes = demos.len();
            demo_max_len = demos.iter().map(Vec::len).max().unwrap_or(0);
            // Each ablation changes one thing of the detector's rule.
            let mut ablations = Vec::new();
            if detector.mode == GateMode::Gate {
                let (name, persistence_ticks) = if detector.persistence_ticks > 1 {
                    (NO_PERSISTENCE, 1)
                } else {
                    (WITH_PERSISTENCE, STUDIED_PERSISTENCE)
                };
                ablations.push((
                    name,
                    Rule {
                        persistence_ticks,
                        ..detector
                    },
                ));
            }
            if detector.mode != GateMode::Weight {
                ablations.push((
                    WEIGHT,
                    Rule {
                        mode: GateMode::Weight,
                        ..detector
                    },
                ));
            }
            ablations.push((
                THETA_IMP_ZERO,
                Rule {
                    mode: GateMode::Gate,
                    theta_imp: 0.0,
                    ..detector
                },
            ));
            for (name, rule) in ablations {
                let t = thresholds(&episode_maxima(rule, r, demos), cal.alpha)?;
                let mut hyper = rule.describe();
                hyper.extend(calibration_hyper(&t, cal));
                methods.push(MethodEval {
                    name: name.to_string(),
                    hyperparameters: hyper,
                    verdicts: records
                        .iter()
                        .map(|s| latch(rule, &t.thresholds, s))
                        .collect(),
                });
            }
            let gate_maxima = episode_maxima(detector, r, demos);
            let recomputed = thresholds(&gate_maxima, bundle.calibration.alpha)?;
            gate_threshold_deviation = Some(
                recomputed
                    .thresholds
                    .iter()
                    .zip(&bundle.thresholds)
                    .map(|(a, b)| (a - b).abs() / b.abs().max(f32::MIN_POSITIVE))
                    .fold(0.0, f32::max),
            );
            for alpha in SWEEP_ALPHAS {
                let t = thresholds(&gate_maxima, alpha)?;
                let c = Confusion::count(records.iter().zip(&truths).map(|(s, truth)| {
                    (
                        truth.success,
                        latch(detector, &t.thresholds, s).predicted_failure,
                    )
                }));
                alpha_sweep.push(SweepPoint {
                    alpha,
                    achieved_alpha: t.achieved_alpha,
                    tpr: c.tpr(),
                    fpr: c.fpr(),
                });
            }
        }
        _ => notes.push(format!(
            "The ablation rows ({WEIGHT}, {THETA_IMP_ZERO}) and the alpha sweep are omitted: no \
             calibration demonstrations were given, and their thresholds must be calibrated for \
             their own score on the demonstrations the bundle was calibrated on (never on the \
             rollouts)."
        )),
    }

    let rollout_max_len = truths.iter().filter(|t| t.success).map(|t| t.length).max();
    let (max_success_len, max_success_len_from) = match rollout_max_len {
        Some(len) => (len, "successful rollouts".to_string()),
        None if demo_max_len > 0 => {
            notes.push(
                "No rollout succeeded: detection delays are normalised by the longest \
                 calibration demonstration instead."
                    .to_string(),
            );
            (demo_max_len, "calibration demonstrations".to_string())
        }
        None => {
            notes.push(
                "No successful execution is known: detection delays are undefined.".to_string(),
            );
            (0, "none".to_string())
        }
    };

    let traces = records
        .iter()
        .zip(&truths)
        .map(|(steps, truth)| EpisodeTrace {
            episode: truth.episode,
            progress: steps.iter().map(|s| s.progress).collect(),
            steps: steps
                .iter()
                .map(|s| {
                    (0..r)
                        .map(|k| TracePoint {
                            observed: s.observed[k],
                            score: s.score[k],
                            threshold: bundle.thresholds[k],
                            importance: s.importance[k],
                            fired: s.fired[k],
                        })
                        .collect()
                })
                .collect(),
        })
        .collect();
    Ok(TaskEval {
        task: task.name.to_string(),
        relationships: task
            .relationships
            .iter()
            .map(|k| k.name.to_string())
            .collect(),
        rollouts: rollouts.display().to_string(),
        max_success_len,
        max_success_len_from,
        methods,
        episodes: truths,
        traces,
        alpha_sweep,
        gate_recomputation_mismatches,
        gate_threshold_deviation,
        calibration_episodes,
        notes,
    })
}

fn calibration_hyper(t: &Thresholds, cal: &CalibrationData<'_>) -> Vec<(String, String)> {
    let mut out = vec![
        ("thresholds".to_string(), float_list(&t.thresholds)),
        (
            "alpha".to_string(),
            format!("{} target, {} achieved", t.alpha, t.achieved_alpha),
        ),
        (
            "calibration episodes".to_string(),
            format!("{:?}", cal.episodes),
        ),
        (
            "calibration scores".to_string(),
            if cal.heldout.is_some() {
                "held-out records of the training report".to_string()
            } else {
                "replayed through the bundle (split calibration)".to_string()
            },
        ),
        ("labels".to_string(), "bundle estimator".to_string()),
    ];
    let flagged = |flags: &[bool]| -> Vec<usize> {
        flags
            .iter()
            .enumerate()
            .filter(|(_, f)| **f)
            .map(|(k, _)| k)
            .collect()
    };
    let clamped = flagged(&t.clamped);
    if !clamped.is_empty() {
        out.push((
            "clamped (too few episodes for alpha)".to_string(),
            format!("relationships {clamped:?}"),
        ));
    }
    let fallback = flagged(&t.ungated_fallback);
    if !fallback.is_empty() {
        out.push((
            "ungated fallback (never gated in)".to_string(),
            format!("relationships {fallback:?}"),
        ));
    }
    out
}

/// The calibration episodes' held-out records: `cal.heldout` when given, otherwise (split
/// calibration only) [`replay_calibration`].
pub fn calibration_records(
    task: &'static TaskTable,
    bundle: &Bundle,
    cal: &CalibrationData<'_>,
    on_episode: &mut dyn FnMut(usize, usize),
) -> Result<Vec<Vec<StepRecord>>, String> {
    let Some(records) = cal.heldout else {
        if bundle.calibration.method == CROSS_FIT {
            return Err(
                "the bundle's thresholds were cross-fitted: its scorers trained on every \
                 demonstration, so the ablations need the held-out records of its training \
                 report (`calibration_traces` in report.json; pass --training-report)"
                    .to_string(),
            );
        }
        return replay_calibration(task, bundle, cal, on_episode);
    };
    if records.len() != cal.episodes.len() {
        return Err(format!(
            "{} held-out calibration records for {} calibration episodes",
            records.len(),
            cal.episodes.len()
        ));
    }
    let r = task.relationships.len();
    let width_ok =
        |s: &StepRecord| s.observed.len() == r && s.score.len() == r && s.importance.len() == r;
    if let Some(i) = records.iter().position(|steps| !steps.iter().all(width_ok)) {
        return Err(format!(
            "held-out record of calibration episode {} does not have {r} relationships per \
             step (a report of another task?)",
            cal.episodes[i]
        ));
    }
    if !(cal.alpha > 0.0 && cal.alpha < 1.0) {
        return Err(format!("calibration alpha {} is not in (0, 1)", cal.alpha));
    }
    on_episode(records.len(), records.len());
    Ok(records.to_vec())
}

/// The bundle's calibration method code of cross-fitting (`Calibration::method`).
pub const CROSS_FIT: u8 = 1;

/// Replays the calibration demonstrations `cal.episodes` of `cal.demos` through the detector
/// loaded with `bundle` (estimator labels), after checking that the store is the one the
/// bundle was calibrated on and that every episode exists and is a successful demonstration.
/// `on_episode(done, total)` reports progress.
pub fn replay_calibration(
    task: &'static TaskTable,
    bundle: &Bundle,
    cal: &CalibrationData<'_>,
    on_episode: &mut dyn FnMut(usize, usize),
) -> Result<Vec<Vec<StepRecord>>, String> {
    let at = cal.demos.display();
    let store = EpisodeStore::open_for_task(cal.demos, task).map_err(|e| format!("{at}: {e}"))?;
    let hash = store_hash(&store)?;
    if hash != bundle.calibration.data_hash {
        return Err(format!(
            "{at}: these are not the demonstrations the bundle was calibrated on (store \
             fingerprint {hash:016x}, the bundle's data_hash {:016x})",
            bundle.calibration.data_hash
        ));
    }
    if cal.episodes.is_empty() {
        return Err(format!("{at}: no calibration episodes given"));
    }
    if !(cal.alpha > 0.0 && cal.alpha < 1.0) {
        return Err(format!("calibration alpha {} is not in (0, 1)", cal.alpha));
    }
    let mut out = Vec::with_capacity(cal.episodes.len());
    for (i, &e) in cal.episodes.iter().enumerate() {
        if e >= store.len() {
            return Err(format!(
                "{at}: calibration episode {e} does not exist (the store has {} episodes)",
                store.len()
            ));
        }
        let labels = store.labels(e).map_err(|err| format!("{at}: {err}"))?;
        if !labels.success {
            return Err(format!(
                "{at}: calibration episode {e} is not a successful demonstration"
            ));
        }
        let episode = load_episode(task, &store, e)?;
        out.push(
            replay(task, bundle, &episode, None)
                .map_err(|err| format!("{at} episode {e}: {err}"))?,
        );
        on_episode(i + 1, cal.episodes.len());
    }
    Ok(out)
}

/// Hand-made evaluations for the metric and report tests.
#[cfg(test)]
pub(crate) mod synthetic {
    use super::{EpisodeTruth, TaskEval};
    use crate::method::{MethodEval, Verdict};

    /// A method's alarms per episode, `(step, relationship index)`.
    type Alarms = Vec<Option<(usize, usize)>>;

    /// `truths`: (success, failure step, failing relationship); `rows`: per method its
    /// alarms `(step, relationship index)`.
    pub(crate) fn task(
        name: &str,
        max_success_len: usize,
        truths: &[(bool, Option<usize>, Option<&str>)],
        rows: &[(&str, Alarms)],
    ) -> TaskEval {
        TaskEval {
            task: name.to_string(),
            relationships: vec!["a-b".to_string(), "a-c".to_string()],
            rollouts: String::new(),
            max_success_len,
            max_success_len_from: "successful rollouts".to_string(),
            methods: rows
                .iter()
                .map(|(m, alarms)| MethodEval {
                    name: m.to_string(),
                    hyperparameters: vec![("k".to_string(), "v".to_string())],
                    verdicts: alarms.iter().map(|a| Verdict::from_alarm(*a)).collect(),
                })
                .collect(),
            episodes: truths
                .iter()
                .enumerate()
                .map(|(e, &(success, step, rel))| EpisodeTruth {
                    episode: e,
                    success,
                    failure_step: step,
                    failure_relationship: rel.map(str::to_string),
                    length: 10,
                })
                .collect(),
            traces: Vec::new(),
            alpha_sweep: Vec::new(),
            gate_recomputation_mismatches: Vec::new(),
            gate_threshold_deviation: None,
            calibration_episodes: 0,
            notes: Vec::new(),
        }
    }

    /// Task `a` (normaliser 10): M1 catches one of two failures and alarms on the success, M2
    /// catches the other failure only. Task `b` (normaliser 20): M1 only, perfect.
    pub(crate) fn two_tasks() -> Vec<TaskEval> {
        vec![
            task(
                "a",
                10,
                &[
                    (false, Some(2), Some("a-b")),
                    (true, None, None),
                    (false, Some(5), Some("a-c")),
                ],
                &[
                    ("M1", vec![Some((4, 0)), Some((1, 1)), None]),
                    ("M2", vec![None, None, Some((5, 1))]),
                ],
            ),
            task(
                "b",
                20,
                &[(false, Some(10), Some("a-b")), (true, None, None)],
                &[("M1", vec![Some((14, 1)), None])],
            ),
        ]
    }
}
