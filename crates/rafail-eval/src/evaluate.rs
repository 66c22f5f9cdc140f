//! [`evaluate`]: a trained bundle on a labelled rollout store. Every rollout is replayed through
//! the runtime detector (native engine, logical 10 Hz clock, importance and progress from the
//! bundle's estimator); the detector's own latched alarm is the first row, `RAFAIL (gate)` or
//! `RAFAIL (weight)` after the spec's gate mode (its
//! thresholds calibrated under the bundle's rule, the spec's `detection.calibration`). The other
//! calibration rule's row and the ablations are recomputed offline from the same recorded scores
//! with thresholds from `rafail_train::conformal::calibrate` on the held-out calibration records
//! (the ablations under the bundle's rule, each for its own statistic). [`evaluate_with`] adds
//! the [`Extras`]: the untrained-encoder variant's row, and the false-alarm rate on fresh
//! demonstrations per calibration rule ([`Coverage`]). [`policy_heads_row`] is the detector's
//! row with a learned policy's own importance and progress heads (`rafail eval --policy`).
//!
//! Who sees which data: rollouts and fresh demonstrations are only scored, never used to train
//! or calibrate; a rollout or fresh-demonstration store the bundle was calibrated on is refused,
//! and calibration demonstrations must be the store the bundle records.

use std::path::Path;

use firmware_like_runtime::bundle::Bundle;
use firmware_like_runtime::tables::{CalibrationRule, Combine, GateMode, TaskTable};
use rafail_data::EpisodeStore;
use rafail_train::conformal::Calibrated;
use rafail_train::data::{EpisodeData, load_episode, store_hash};
use rafail_train::replay::{GivenLabels, StepRecord, replay};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::labels::{self, LabelTally};
use crate::method::{
    MethodEval, Rule, Scales, Verdict, calibrate, describe_calibration, detector_verdict,
    float_list, latch,
};
use crate::metrics::{Confusion, clopper_pearson};

/// Each variant row's name, from one literal: `$full` the gate detector's row
/// (`RAFAIL (gate, <what>)`), `$what` what the variant adds inside any detector's parentheses
/// ([`variant_name`]: a weight detector's row is `RAFAIL (weight, <what>)`).
macro_rules! variant_rows {
    ($($(#[doc = $doc:literal])* $full:ident, $what:ident = $text:literal;)*) => {
        $(
            $(#[doc = $doc])*
            pub const $full: &str = concat!("RAFAIL (gate, ", $text, ")");
            #[doc = concat!("What the [`", stringify!($full), "`] row adds to a detector's name.")]
            pub const $what: &str = $text;
        )*
    };
}

variant_rows! {
    /// The detector's rule with per-relationship thresholds (the paper's calibration), when the
    /// bundle is detector-calibrated.
    RELATIONSHIP_CALIBRATION, RELATIONSHIP_CALIBRATION_WHAT = "relationship calibration";
    /// The detector's rule with one detector-level threshold, when the bundle is
    /// relationship-calibrated.
    DETECTOR_CALIBRATION, DETECTOR_CALIBRATION_WHAT = "detector calibration";
    /// The same pipeline with the relationship encoder left at its seeded initialisation.
    UNTRAINED_ENCODER, UNTRAINED_ENCODER_WHAT = "untrained encoder";
    /// Ablation of the progress regression when the spec sets it: the detector's rule without it.
    NO_REGRESSION, NO_REGRESSION_WHAT = "no progress regression";
    /// Ablation of the progress regression when the spec does not set it: the detector's rule
    /// with it (`detection.progress_regression`).
    WITH_REGRESSION, WITH_REGRESSION_WHAT = "progress regression";
    /// Ablation of the persistence when the spec sets one (`persistence_ticks > 1`): the
    /// detector's rule firing on the first step over the threshold, the paper's instantaneous
    /// rule.
    NO_PERSISTENCE, NO_PERSISTENCE_WHAT = "persistence 1";
    /// Ablation of the persistence when the spec sets none (the paper's rule, the shipped
    /// specs'): the detector's rule firing once it held on [`STUDIED_PERSISTENCE`] consecutive
    /// steps.
    WITH_PERSISTENCE, WITH_PERSISTENCE_WHAT = "persistence 3";
    /// Ablation of the averaging when the spec sets one (`evidence_ticks > 1`, the shipped
    /// specs'): the detector's rule on each tick's own gated score, the paper's statistic.
    NO_EVIDENCE, NO_EVIDENCE_WHAT = "per-tick score";
    /// Ablation of the averaging when the spec sets none: the detector's rule on the moving
    /// average of the gated score over [`STUDIED_EVIDENCE`] ticks.
    WITH_EVIDENCE, WITH_EVIDENCE_WHAT = "averaged over 5 ticks";
}

/// The gate detector's row (the detector's when the spec's `gate_mode` is `gate`, else its
/// ablation).
pub const GATE: &str = "RAFAIL (gate)";
/// The weight detector's row, `f = [r * s > theta]` (the detector's when the spec's `gate_mode`
/// is `weight`, else its ablation).
pub const WEIGHT: &str = "RAFAIL (weight)";
/// Ablation: the gate with `theta_imp = 0`.
pub const THETA_IMP_ZERO: &str = "RAFAIL (theta_imp = 0)";
/// The persistence of the [`WITH_PERSISTENCE`] row (0.3 s at 10 Hz).
pub const STUDIED_PERSISTENCE: u16 = 3;
/// The time constant of the [`WITH_EVIDENCE`] row (0.5 s at 10 Hz).
pub const STUDIED_EVIDENCE: u16 = 5;
/// What the combination ablation adds to the detector's name when the detector sums the
/// relationships' evidence (`detection.combine = "sum"`): each relationship on its own.
pub const MAX_OVER_RELATIONSHIPS: &str = "max over relationships";
/// What the combination ablation adds when the detector takes each relationship on its own:
/// the relationships' shares of their thresholds summed.
pub const SUMMED_EVIDENCE: &str = "summed evidence";
/// Confidence of the fresh-demonstration false-alarm intervals.
pub const COVERAGE_CONFIDENCE: f64 = 0.95;

/// The calibration alphas of the sweep plot.
pub const SWEEP_ALPHAS: [f32; 10] = [0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5];

/// The demonstrations the bundle was calibrated on (the training report's
/// `calibration_episodes` of its demonstration store), for calibrating the other rows.
#[derive(Clone, Copy, Debug)]
pub struct CalibrationData<'a> {
    /// The demonstration store (its fingerprint must be the bundle's `data_hash`).
    pub demos: &'a Path,
    /// Calibration episode indices in that store (successful demonstrations).
    pub episodes: &'a [usize],
    /// Target miscoverage of the recalibrated rows' thresholds.
    pub alpha: f32,
    /// The held-out per-step records of `episodes` from training (the training report's
    /// `calibration_traces`). Required for a cross-fitted bundle, whose deployed scorers trained
    /// on every demonstration: replaying them would give in-sample scores. Without them (split
    /// calibration) the episodes are replayed through the bundle.
    pub heldout: Option<&'a [Vec<StepRecord>]>,
    /// The deployed model's per-relationship scales `c_k` (the training report's `scales`),
    /// needed by the detector-level calibration rule; `None` (a report written before the rule
    /// existed) leaves the rows that need it out, with a note.
    pub scales: Option<&'a [f32]>,
    /// Per calibration episode (in `episodes` order), the scales of the model that scored its
    /// held-out record (the training report's `fold_scales`). Without held-out records the
    /// episodes are replayed through the bundle, so `scales` applies to each when this is
    /// `None`.
    pub fold_scales: Option<&'a [Vec<f32>]>,
}

/// What [`evaluate_with`] adds to [`evaluate`].
#[derive(Clone, Copy, Default)]
pub struct Extras<'a> {
    /// A store of fresh demonstrations (`rafail sim --fresh-demos`: the demonstration
    /// distribution, never used for training or calibration): the false-alarm rate on them per
    /// calibration rule ([`TaskEval::coverage`]).
    pub fresh_demos: Option<&'a Path>,
    /// The untrained-encoder variant (the training report's `untrained_encoder`: its bundle and
    /// its calibration data): the [`UNTRAINED_ENCODER`] row, with the variant's own thresholds.
    pub untrained_encoder: Option<(&'a Bundle, CalibrationData<'a>)>,
}

impl std::fmt::Debug for Extras<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Extras")
            .field("fresh_demos", &self.fresh_demos)
            .field(
                "untrained_encoder",
                &self
                    .untrained_encoder
                    .map(|(b, cal)| (b.task.as_str(), cal)),
            )
            .finish()
    }
}

/// Ground truth of one rollout.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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
    /// Rollout mode (`meta/rollout_mode`), `None` when the store has none.
    pub mode: Option<String>,
    /// Drawn perturbation magnitude in the mode's unit (`meta/perturbation`).
    pub perturbation: Option<f32>,
    /// Distractor objects in the scene (`meta/distractors`).
    pub distractors: Option<u8>,
}

/// One relationship at one step of a replay.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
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
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeTrace {
    /// Episode index in the rollout store.
    pub episode: usize,
    /// Per step: the task progress the detector used.
    pub progress: Vec<f32>,
    /// Per step, per relationship.
    pub steps: Vec<Vec<TracePoint>>,
}

/// TPR and FPR of the detector's rule with thresholds recalibrated at one alpha.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SweepPoint {
    /// Target alpha.
    pub alpha: f32,
    /// Achieved alpha (relationship rule: the worst relationship's).
    pub achieved_alpha: f32,
    /// TPR on the rollouts.
    pub tpr: f64,
    /// FPR on the rollouts.
    pub fpr: f64,
}

/// The false-alarm rate of one calibration rule's thresholds on fresh demonstrations: the
/// direct check of the conformal claim.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Coverage {
    /// The calibration rule (`detector` or `relationship`).
    pub rule: String,
    /// The row whose thresholds were applied.
    pub method: String,
    /// The thresholds are the bundle's (otherwise recalibrated from the held-out records).
    pub deployed: bool,
    /// Fresh demonstrations the detector alarmed on.
    pub false_alarms: usize,
    /// Fresh demonstrations replayed.
    pub demos: usize,
    /// `false_alarms / demos` (NaN without demonstrations).
    pub rate: f64,
    /// 95% Clopper-Pearson interval of the rate (`[NaN, NaN]` without demonstrations).
    pub interval: [f64; 2],
    /// The rule's target alpha.
    pub target_alpha: f32,
    /// The alpha its thresholds achieve (at least `1 / (n + 1)`).
    pub achieved_alpha: f32,
    /// The false-alarm rate of the whole detector the rule claims: the achieved alpha
    /// (detector rule), the union bound `min(1, R * achieved alpha)` (relationship rule).
    pub claimed_bound: f64,
    /// How `claimed_bound` follows from the rule.
    pub bound: String,
}

/// The evaluation of one task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskEval {
    /// Task name.
    pub task: String,
    /// Relationship names in spec order (verdicts' `firing_relationship` indexes them).
    pub relationships: Vec<String>,
    /// Rollout store path.
    pub rollouts: String,
    /// The bundle's calibration rule (`detection.calibration`: `relationship` or `detector`).
    pub calibration_rule: String,
    /// Longest successful rollout, in steps: the delay normaliser. When no rollout succeeded,
    /// the longest calibration demonstration (see `max_success_len_from`); 0 when neither.
    pub max_success_len: usize,
    /// Where `max_success_len` comes from.
    pub max_success_len_from: String,
    /// The rows: the detector first, then the other calibration rule, the untrained encoder
    /// and the ablations (those that were given their data).
    pub methods: Vec<MethodEval>,
    /// Ground truth per rollout, in store order.
    pub episodes: Vec<EpisodeTruth>,
    /// Per rollout replay records (scores, the detector's thresholds, importances) for plotting.
    #[serde(skip)]
    pub traces: Vec<EpisodeTrace>,
    /// The detector rule's TPR/FPR over [`SWEEP_ALPHAS`] under the bundle's calibration rule
    /// (empty without calibration data).
    pub alpha_sweep: Vec<SweepPoint>,
    /// Rollouts where the offline recomputation of the detector's rule disagrees with its
    /// latched alarm (empty unless something is broken).
    pub gate_recomputation_mismatches: Vec<usize>,
    /// Largest relative difference between the bundle's thresholds and the detector rule's
    /// thresholds recomputed from the calibration demonstrations at the bundle's alpha.
    pub gate_threshold_deviation: Option<f32>,
    /// Calibration demonstrations used for the recalibrated rows (0 without).
    pub calibration_episodes: usize,
    /// The fresh-demonstration store (`Extras::fresh_demos`).
    pub fresh_demos: Option<String>,
    /// False alarms on the fresh demonstrations, per calibration rule (the bundle's first).
    pub coverage: Vec<Coverage>,
    /// The importance and progress the detector used against the stores' ground-truth labels:
    /// the fresh demonstrations, then the rollouts per mode and all (empty without labels).
    pub label_errors: Vec<LabelTally>,
    /// Things the report must say (rows omitted and why, fallbacks).
    pub notes: Vec<String>,
}

/// [`evaluate_with`] without [`Extras`].
pub fn evaluate(
    task: &'static TaskTable,
    bundle: &Bundle,
    rollouts: &Path,
    calibration: Option<CalibrationData<'_>>,
    on_episode: &mut dyn FnMut(usize, usize),
) -> Result<TaskEval, String> {
    evaluate_with(
        task,
        bundle,
        rollouts,
        calibration,
        Extras::default(),
        on_episode,
    )
}

/// `<base>` with `what` added inside its parentheses: `RAFAIL (gate)` + `untrained encoder` =
/// `RAFAIL (gate, untrained encoder)`.
pub fn variant_name(base: &str, what: &str) -> String {
    match base.strip_suffix(')') {
        Some(open) => format!("{open}, {what})"),
        None => format!("{base} ({what})"),
    }
}

/// The other calibration rule.
pub fn other_rule(rule: CalibrationRule) -> CalibrationRule {
    match rule {
        CalibrationRule::Relationship => CalibrationRule::Detector,
        CalibrationRule::Detector => CalibrationRule::Relationship,
    }
}

/// Checks that `bundle` belongs to `task` (name and threshold count).
fn check_bundle(task: &TaskTable, bundle: &Bundle, what: &str) -> Result<(), String> {
    if bundle.task != task.name {
        return Err(format!(
            "the {what} is for task `{}`, not `{}`",
            bundle.task, task.name
        ));
    }
    let r = task.relationships.len();
    if bundle.thresholds.len() != r {
        return Err(format!(
            "the {what} has {} thresholds; task `{}` has {r} relationships",
            bundle.thresholds.len(),
            task.name
        ));
    }
    Ok(())
}

/// Opens a store to be scored only, refusing the bundle's own training data.
fn open_unseen(
    task: &'static TaskTable,
    bundle: &Bundle,
    path: &Path,
) -> Result<EpisodeStore, String> {
    let store =
        EpisodeStore::open_for_task(path, task).map_err(|e| format!("{}: {e}", path.display()))?;
    if store_hash(&store)? == bundle.calibration.data_hash {
        return Err(format!(
            "{}: the bundle was trained and calibrated on this very store (its fingerprint is \
             the bundle's data_hash {:016x}); evaluate on data the model has not seen",
            path.display(),
            bundle.calibration.data_hash
        ));
    }
    Ok(store)
}

/// The calibration episodes' held-out records with the scales for either rule.
struct HeldOut {
    records: Vec<Vec<StepRecord>>,
    /// `(fold scales, deployed scales)`, when known.
    scales: Option<(Vec<Vec<f32>>, Vec<f32>)>,
    alpha: f32,
}

impl HeldOut {
    fn new(records: Vec<Vec<StepRecord>>, cal: &CalibrationData<'_>) -> HeldOut {
        let scales = match (cal.scales, cal.fold_scales, cal.heldout) {
            (Some(deployed), Some(folds), _) => Some((folds.to_vec(), deployed.to_vec())),
            // Replayed through the deployed bundle: its scales scored every episode.
            (Some(deployed), None, None) => {
                Some((vec![deployed.to_vec(); records.len()], deployed.to_vec()))
            }
            _ => None,
        };
        HeldOut {
            records,
            scales,
            alpha: cal.alpha,
        }
    }

    fn scales(&self) -> Option<Scales<'_>> {
        self.scales
            .as_ref()
            .map(|(folds, deployed)| Scales { folds, deployed })
    }

    /// A row: the decision `rule` with thresholds recalibrated under `calibration_rule` at the
    /// held-out alpha, latched on every rollout's `records`; and those thresholds.
    fn row(
        &self,
        name: &str,
        calibration_rule: CalibrationRule,
        rule: Rule,
        records: &[Vec<StepRecord>],
        calibration: &Option<CalibrationData<'_>>,
    ) -> Result<(MethodEval, Calibrated), String> {
        let c = self.calibrate(calibration_rule, rule, self.alpha)?;
        let mut hyperparameters = rule.describe();
        hyperparameters.extend(calibration_hyper(
            &c,
            calibration_rule,
            self.alpha,
            calibration,
        ));
        let row = MethodEval {
            name: name.to_string(),
            hyperparameters,
            verdicts: records
                .iter()
                .map(|s| latch(rule, &c.thresholds, c.progress_threshold, s))
                .collect(),
        };
        Ok((row, c))
    }

    /// Whether `rule` can be calibrated (the detector rule needs the scales).
    fn supports(&self, rule: CalibrationRule) -> bool {
        rule == CalibrationRule::Relationship || self.scales.is_some()
    }

    fn calibrate(
        &self,
        calibration: CalibrationRule,
        rule: Rule,
        alpha: f32,
    ) -> Result<Calibrated, String> {
        calibrate(calibration, rule, &self.records, self.scales(), alpha)
    }
}

/// Why a row needing the detector rule's scales is left out.
fn no_scales(rows: &str) -> String {
    format!(
        "{rows} omitted: the detector-level calibration rule needs the scales c_k of the models \
         that scored the calibration episodes (the training report's `scales` and \
         `fold_scales`), and none were given"
    )
}

/// One rollout replayed: its ground truth, the detector's records and (with an untrained-encoder
/// bundle) the variant's, and its labels' comparison (`None` without labels).
type Replayed = (
    EpisodeTruth,
    Vec<StepRecord>,
    Option<Vec<StepRecord>>,
    Option<LabelTally>,
);

/// `steps` against the episode's ground-truth labels, `None` when the store has none.
fn label_tally(
    task: &TaskTable,
    episode: &EpisodeData,
    steps: &[StepRecord],
) -> Option<LabelTally> {
    let (progress, importance) = (
        episode.true_progress.as_ref()?,
        episode.true_importance.as_ref()?,
    );
    let mut tally = LabelTally::new("", task.relationships.len());
    tally.add(steps, progress, importance, task.detection.theta_imp);
    Some(tally)
}

/// Replays rollout `e` of `store` through `bundle` (and `variant`).
fn replay_rollout(
    task: &'static TaskTable,
    bundle: &Bundle,
    variant: Option<&Bundle>,
    store: &EpisodeStore,
    rollouts: &Path,
    e: usize,
) -> Result<Replayed, String> {
    let at = rollouts.display();
    let labels = store.labels(e).map_err(|err| format!("{at}: {err}"))?;
    let variation = store.variation(e).map_err(|err| format!("{at}: {err}"))?;
    let episode = load_episode(task, store, e)?;
    let steps =
        replay(task, bundle, &episode, None).map_err(|err| format!("{at} episode {e}: {err}"))?;
    let truth = EpisodeTruth {
        episode: e,
        success: labels.success,
        failure_step: usize::try_from(labels.failure_step).ok(),
        failure_relationship: usize::try_from(labels.failure_relationship)
            .ok()
            .and_then(|k| task.relationships.get(k))
            .map(|rel| rel.name.to_string()),
        length: steps.len(),
        mode: variation.mode,
        perturbation: variation.perturbation,
        distractors: variation.distractors,
    };
    let variant_steps = variant
        .map(|v| {
            replay(task, v, &episode, None)
                .map_err(|err| format!("{at} episode {e} (untrained encoder): {err}"))
        })
        .transpose()?;
    let labels = label_tally(task, &episode, &steps);
    Ok((truth, steps, variant_steps, labels))
}

/// Evaluates `bundle` on the rollouts in `rollouts` (see the module docs), with the rows and
/// checks of `extras`. `on_episode(done, total)` reports progress over every replay: the
/// calibration demonstrations (when replayed), the rollouts, the untrained encoder's rollouts
/// and calibration demonstrations, and the fresh demonstrations, in that order.
pub fn evaluate_with(
    task: &'static TaskTable,
    bundle: &Bundle,
    rollouts: &Path,
    calibration: Option<CalibrationData<'_>>,
    extras: Extras<'_>,
    on_episode: &mut dyn FnMut(usize, usize),
) -> Result<TaskEval, String> {
    check_bundle(task, bundle, "bundle")?;
    if let Some((variant, _)) = extras.untrained_encoder {
        check_bundle(task, variant, "untrained-encoder bundle")?;
        if variant.calibration.data_hash != bundle.calibration.data_hash {
            return Err(format!(
                "the untrained-encoder bundle was trained on other demonstrations (data_hash \
                 {:016x}, the bundle's {:016x})",
                variant.calibration.data_hash, bundle.calibration.data_hash
            ));
        }
    }
    let store = open_unseen(task, bundle, rollouts)?;
    let fresh = extras
        .fresh_demos
        .map(|path| open_unseen(task, bundle, path).map(|s| (path, s)))
        .transpose()?;

    let replays_of = |cal: Option<&CalibrationData<'_>>| {
        cal.map_or(0, |c| {
            if c.heldout.is_some() {
                0
            } else {
                c.episodes.len()
            }
        })
    };
    let variant_cal = extras.untrained_encoder.map(|(_, cal)| cal);
    let total = replays_of(calibration.as_ref())
        + store.len() * (1 + usize::from(variant_cal.is_some()))
        + replays_of(variant_cal.as_ref())
        + fresh.as_ref().map_or(0, |(_, s)| s.len());
    let mut done = 0;
    let mut tick = |n: usize| {
        done += n;
        on_episode(done, total);
    };
    tick(0);
    let held = match calibration {
        Some(cal) => {
            let records = calibration_records(task, bundle, &cal, &mut |_, _| {
                tick(usize::from(cal.heldout.is_none()));
            })?;
            Some(HeldOut::new(records, &cal))
        }
        None => None,
    };

    let mut truths = Vec::with_capacity(store.len());
    let mut records: Vec<Vec<StepRecord>> = Vec::with_capacity(store.len());
    let mut variant_records: Vec<Vec<StepRecord>> = Vec::new();
    let mut rollout_labels = Vec::new();
    // The rollouts in parallel (each replay is independent and single-threaded), a few per core
    // at a time so that progress is reported as they finish; results kept in store order.
    let variant = extras.untrained_encoder.map(|(v, _)| v);
    let batch = 2 * rayon::current_num_threads().max(1);
    for start in (0..store.len()).step_by(batch) {
        let end = (start + batch).min(store.len());
        let replayed: Vec<Result<Replayed, String>> = (start..end)
            .into_par_iter()
            .map(|e| replay_rollout(task, bundle, variant, &store, rollouts, e))
            .collect();
        for one in replayed {
            let (truth, steps, variant_steps, labels) = one?;
            if let Some(labels) = labels {
                rollout_labels.push((truth.mode.clone(), labels));
            }
            truths.push(truth);
            records.push(steps);
            tick(1);
            if let Some(v) = variant_steps {
                variant_records.push(v);
                tick(1);
            }
        }
    }

    let mut notes = Vec::new();
    let detector = Rule::detector(task);
    let bundle_rule = task.detection.calibration;
    let detector_name = detector_name(detector);
    let mut gate_hyper = detector.describe();
    gate_hyper.extend([
        (
            "calibration rule".to_string(),
            bundle_rule.as_str().to_string(),
        ),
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
        name: detector_name.clone(),
        hyperparameters: gate_hyper,
        verdicts: records.iter().map(|s| detector_verdict(s)).collect(),
    }];
    let gate_recomputation_mismatches: Vec<usize> = records
        .iter()
        .zip(&methods[0].verdicts)
        .enumerate()
        .filter(|(_, (steps, v))| {
            latch(
                detector,
                &bundle.thresholds,
                bundle.progress_threshold,
                steps,
            ) != **v
        })
        .map(|(e, _)| e)
        .collect();

    // The other calibration rule's thresholds for the detector's rule, kept for the coverage.
    let other = other_rule(bundle_rule);
    let other_name = variant_name(
        &detector_name,
        match other {
            CalibrationRule::Relationship => RELATIONSHIP_CALIBRATION_WHAT,
            CalibrationRule::Detector => DETECTOR_CALIBRATION_WHAT,
        },
    );
    let mut other_thresholds: Option<Calibrated> = None;
    if let Some(held) = &held {
        if held.supports(other) {
            let rule = detector.under(other);
            let (row, c) = held.row(&other_name, other, rule, &records, &calibration)?;
            methods.push(row);
            other_thresholds = Some(c);
        } else {
            notes.push(no_scales(&format!("The {other_name} row is")));
        }
    }

    if let Some((variant, cal)) = extras.untrained_encoder {
        methods.push(untrained_row(
            task,
            variant,
            &cal,
            &detector_name,
            &variant_records,
            &mut tick,
        )?);
    }

    let mut alpha_sweep = Vec::new();
    let mut gate_threshold_deviation = None;
    let mut calibration_episodes = 0;
    let mut demo_max_len = 0;
    match &held {
        Some(held) if held.supports(bundle_rule) => {
            calibration_episodes = held.records.len();
            demo_max_len = held.records.iter().map(Vec::len).max().unwrap_or(0);
            for (name, rule) in ablations(detector, bundle_rule) {
                let (row, _) = held.row(&name, bundle_rule, rule, &records, &calibration)?;
                methods.push(row);
            }
            let recomputed = held.calibrate(bundle_rule, detector, bundle.calibration.alpha)?;
            gate_threshold_deviation = Some(relative_deviation(
                &recomputed.thresholds,
                &bundle.thresholds,
            ));
            for alpha in SWEEP_ALPHAS {
                let c = held.calibrate(bundle_rule, detector, alpha)?;
                let confusion = Confusion::count(records.iter().zip(&truths).map(|(s, truth)| {
                    (
                        truth.success,
                        latch(detector, &c.thresholds, c.progress_threshold, s).predicted_failure,
                    )
                }));
                alpha_sweep.push(SweepPoint {
                    alpha,
                    achieved_alpha: c.achieved_alpha,
                    tpr: confusion.tpr(),
                    fpr: confusion.fpr(),
                });
            }
        }
        Some(held) => {
            calibration_episodes = held.records.len();
            demo_max_len = held.records.iter().map(Vec::len).max().unwrap_or(0);
            notes.push(no_scales(&format!(
                "The ablation rows (the other gate mode, {THETA_IMP_ZERO}, the persistence, \
                 averaging and combination rows) and the alpha sweep are"
            )));
        }
        None => notes.push(format!(
            "The other calibration rule's row, the ablation rows (the other gate mode, \
             {THETA_IMP_ZERO}, ...) and the alpha sweep are omitted: no calibration \
             demonstrations were given, and their thresholds must be calibrated for their own \
             score on the demonstrations the bundle was calibrated on (never on the rollouts)."
        )),
    }

    let r = task.relationships.len();
    let mut label_errors = Vec::new();
    let mut coverage = Vec::new();
    if let Some((path, fresh)) = &fresh {
        let mut fresh_labels = LabelTally::new("fresh demonstrations", r);
        coverage = fresh_coverage(
            task,
            bundle,
            (path, fresh),
            &other_name,
            &detector_name,
            other_thresholds
                .as_ref()
                .map(|c| (c, held.as_ref().map_or(0.0, |h| h.alpha))),
            &mut fresh_labels,
            &mut tick,
        )?;
        if fresh_labels.episodes > 0 {
            label_errors.push(fresh_labels);
        }
        if other_thresholds.is_none() {
            notes.push(format!(
                "Fresh-demonstration coverage of the {} rule is omitted: its thresholds need the \
                 calibration records{}.",
                other.as_str(),
                if held.is_some() {
                    " and the scales"
                } else {
                    ""
                }
            ));
        }
    }

    label_errors.extend(labels::rollout_groups(rollout_labels, r));

    let unknown = truths.iter().filter(|t| t.mode.is_none()).count();
    if unknown > 0 {
        notes.push(format!(
            "{unknown} of {} rollouts have no rollout mode (a store without `meta/rollout_mode`): \
             their successes are counted as `unknown`, neither harmless nor perturbed, and their \
             failures under failure mode `unknown`.",
            truths.len()
        ));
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

    Ok(TaskEval {
        task: task.name.to_string(),
        relationships: task
            .relationships
            .iter()
            .map(|k| k.name.to_string())
            .collect(),
        rollouts: rollouts.display().to_string(),
        calibration_rule: bundle_rule.as_str().to_string(),
        max_success_len,
        max_success_len_from,
        methods,
        traces: traces(&records, &truths, &bundle.thresholds),
        episodes: truths,
        alpha_sweep,
        gate_recomputation_mismatches,
        gate_threshold_deviation,
        calibration_episodes,
        fresh_demos: fresh.as_ref().map(|(p, _)| p.display().to_string()),
        coverage,
        label_errors,
        notes,
    })
}

/// The detector's row name for its rule's gate mode.
fn detector_name(detector: Rule) -> String {
    match detector.mode {
        GateMode::Gate => GATE.to_string(),
        GateMode::Weight => WEIGHT.to_string(),
        GateMode::None => "RAFAIL (no gate)".to_string(),
    }
}

/// What [`POLICY_HEADS`] adds to the detector's row name.
pub const POLICY_HEADS: &str = "policy heads";

/// The detector's row with the learned policy's own heads as its importance and progress, as
/// the paper runs it: every rollout of `rollouts` replayed with the store's
/// `data/policy_importance` and `data/policy_progress` (what the policy's heads said at each
/// frame of its closed-loop rollout, `rafail sim --policy`) in the observations instead of the
/// bundle's estimator, the detector's own latched alarm with the bundle's thresholds (named
/// `RAFAIL (gate, policy heads)` for the gate). Those thresholds were calibrated with the
/// estimator's labels: the held-out calibration records cannot be rescored under other labels
/// (the scorers that made them are not in the bundle, and the RND conditions on progress).
/// `None` when the store has no policy heads. `on_episode(done, total)` reports progress.
pub fn policy_heads_row(
    task: &'static TaskTable,
    bundle: &Bundle,
    rollouts: &Path,
    on_episode: &mut dyn FnMut(usize, usize),
) -> Result<Option<MethodEval>, String> {
    check_bundle(task, bundle, "bundle")?;
    let store = open_unseen(task, bundle, rollouts)?;
    if !store.layout().policy_heads {
        return Ok(None);
    }
    let at = rollouts.display();
    let replay_with_heads = |e: usize| -> Result<Verdict, String> {
        let range = store.episode_range(e);
        let missing = || format!("{at} episode {e}: no policy heads");
        let err = |err: rafail_data::DataError| format!("{at}: {err}");
        let progress = store
            .policy_progress(range.clone())
            .map_err(err)?
            .ok_or_else(missing)?;
        let importance = store
            .policy_importance(range)
            .map_err(err)?
            .ok_or_else(missing)?;
        let episode = load_episode(task, &store, e)?;
        let given = GivenLabels {
            progress: &progress,
            importance: &importance,
        };
        let steps = replay(task, bundle, &episode, Some(given))
            .map_err(|err| format!("{at} episode {e} (policy heads): {err}"))?;
        Ok(detector_verdict(&steps))
    };
    let mut verdicts = Vec::with_capacity(store.len());
    let batch = 2 * rayon::current_num_threads().max(1);
    for start in (0..store.len()).step_by(batch) {
        let end = (start + batch).min(store.len());
        let replayed: Vec<Result<Verdict, String>> = (start..end)
            .into_par_iter()
            .map(replay_with_heads)
            .collect();
        for one in replayed {
            verdicts.push(one?);
        }
        on_episode(end, store.len());
    }
    let detector = Rule::detector(task);
    let mut hyperparameters = detector.describe();
    hyperparameters.extend([
        (
            "calibration rule".to_string(),
            task.detection.calibration.as_str().to_string(),
        ),
        (
            "thresholds".to_string(),
            format!(
                "{} (the bundle's, calibrated with its estimator's labels on the \
                 demonstrations: the held-out records cannot be rescored under the policy's)",
                float_list(&bundle.thresholds)
            ),
        ),
        (
            "alpha (bundle)".to_string(),
            format!(
                "{} target, {} achieved",
                bundle.calibration.alpha, bundle.calibration.achieved_alpha
            ),
        ),
        (
            "labels".to_string(),
            "the learned policy's own heads in the closed loop (data/policy_importance, \
             data/policy_progress of the rollout store, written by rafail sim --policy)"
                .to_string(),
        ),
    ]);
    Ok(Some(MethodEval {
        name: variant_name(&detector_name(detector), POLICY_HEADS),
        hyperparameters,
        verdicts,
    }))
}

/// Each ablation changes one thing of the detector's rule; a row is named after the detector's
/// (`RAFAIL (gate, persistence 3)` for the gate detector, the constants above). The summed
/// rule's ablation (`detection.combine`) needs the detector-level calibration it is calibrated
/// under (`calibration`).
fn ablations(detector: Rule, calibration: CalibrationRule) -> Vec<(String, Rule)> {
    let base = detector_name(detector);
    let mut out = Vec::new();
    let (what, persistence_ticks) = other_ticks(
        detector.persistence_ticks,
        (NO_PERSISTENCE_WHAT, WITH_PERSISTENCE_WHAT),
        STUDIED_PERSISTENCE,
    );
    out.push((
        variant_name(&base, what),
        Rule {
            persistence_ticks,
            ..detector
        },
    ));
    let (what, evidence_ticks) = other_ticks(
        detector.evidence_ticks,
        (NO_EVIDENCE_WHAT, WITH_EVIDENCE_WHAT),
        STUDIED_EVIDENCE,
    );
    out.push((
        variant_name(&base, what),
        Rule {
            evidence_ticks,
            ..detector
        },
    ));
    for mode in [GateMode::Gate, GateMode::Weight] {
        if detector.mode != mode {
            let rule = Rule { mode, ..detector };
            out.push((detector_name(rule), rule));
        }
    }
    out.push((
        THETA_IMP_ZERO.to_string(),
        Rule {
            mode: GateMode::Gate,
            theta_imp: 0.0,
            ..detector
        },
    ));
    if calibration == CalibrationRule::Detector {
        let (what, combine) = match detector.combine {
            Combine::Sum => (MAX_OVER_RELATIONSHIPS, Combine::Max),
            Combine::Max => (SUMMED_EVIDENCE, Combine::Sum),
        };
        out.push((
            variant_name(&base, what),
            Rule {
                combine,
                ..detector
            },
        ));
    }
    let what = if detector.progress_regression {
        NO_REGRESSION_WHAT
    } else {
        WITH_REGRESSION_WHAT
    };
    out.push((
        variant_name(&base, what),
        Rule {
            progress_regression: !detector.progress_regression,
            ..detector
        },
    ));
    out
}

/// The ablation of a tick setting: `(without, 1)` when the detector sets more than one tick,
/// else `(with, studied)`; `names` is `(without, with)`.
fn other_ticks(
    ticks: u16,
    names: (&'static str, &'static str),
    studied: u16,
) -> (&'static str, u16) {
    if ticks > 1 {
        (names.0, 1)
    } else {
        (names.1, studied)
    }
}

/// Largest relative difference of `a` from `b`.
fn relative_deviation(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(a, b)| (a - b).abs() / b.abs().max(f32::MIN_POSITIVE))
        .fold(0.0, f32::max)
}

/// The untrained-encoder variant's row: its own latched alarms on its replays (`records`) with
/// its bundle thresholds, and how far its thresholds are from a recalibration on its held-out
/// records.
fn untrained_row(
    task: &'static TaskTable,
    variant: &Bundle,
    cal: &CalibrationData<'_>,
    detector_name: &str,
    records: &[Vec<StepRecord>],
    tick: &mut dyn FnMut(usize),
) -> Result<MethodEval, String> {
    let detector = Rule::detector(task);
    let rule = task.detection.calibration;
    let mut hyper = detector.describe();
    hyper.extend([
        (
            "relationship encoder".to_string(),
            "seeded initialisation (untrained)".to_string(),
        ),
        ("calibration rule".to_string(), rule.as_str().to_string()),
        ("thresholds".to_string(), float_list(&variant.thresholds)),
        (
            "alpha (variant bundle)".to_string(),
            format!(
                "{} target, {} achieved",
                variant.calibration.alpha, variant.calibration.achieved_alpha
            ),
        ),
    ]);
    let replays = calibration_records(task, variant, cal, &mut |_, _| {
        tick(usize::from(cal.heldout.is_none()));
    })
    .map_err(|e| format!("untrained encoder: {e}"))?;
    let held = HeldOut::new(replays, cal);
    if held.supports(rule) {
        let c = held.calibrate(rule, detector, variant.calibration.alpha)?;
        hyper.push((
            "threshold deviation from its held-out records".to_string(),
            format!(
                "{:.3e} (relative)",
                relative_deviation(&c.thresholds, &variant.thresholds)
            ),
        ));
    }
    Ok(MethodEval {
        name: variant_name(detector_name, UNTRAINED_ENCODER_WHAT),
        hyperparameters: hyper,
        verdicts: records.iter().map(|s| detector_verdict(s)).collect(),
    })
}

/// The false alarms on the fresh demonstrations of the bundle's thresholds (its own rule) and,
/// when given, of the other rule's recalibrated thresholds `(thresholds, target alpha)`.
#[allow(clippy::too_many_arguments)]
fn fresh_coverage(
    task: &'static TaskTable,
    bundle: &Bundle,
    (path, store): (&Path, &EpisodeStore),
    other_name: &str,
    detector_name: &str,
    other: Option<(&Calibrated, f32)>,
    label_errors: &mut LabelTally,
    tick: &mut dyn FnMut(usize),
) -> Result<Vec<Coverage>, String> {
    let at = path.display();
    let detector = Rule::detector(task);
    let mut own = Vec::with_capacity(store.len());
    let mut others = Vec::with_capacity(store.len());
    for e in 0..store.len() {
        let labels = store.labels(e).map_err(|err| format!("{at}: {err}"))?;
        if !labels.success {
            return Err(format!(
                "{at}: fresh demonstration {e} is not a successful execution (a fresh \
                 demonstration store holds successes only)"
            ));
        }
        let episode = load_episode(task, store, e)?;
        let steps = replay(task, bundle, &episode, None)
            .map_err(|err| format!("{at} episode {e}: {err}"))?;
        if let Some(one) = label_tally(task, &episode, &steps) {
            label_errors.merge(&one);
        }
        own.push(detector_verdict(&steps).predicted_failure);
        if let Some((c, _)) = other {
            let rule = detector.under(other_rule(task.detection.calibration));
            others.push(latch(rule, &c.thresholds, c.progress_threshold, &steps).predicted_failure);
        }
        tick(1);
    }
    let bundle_rule = task.detection.calibration;
    let r = task.relationships.len();
    let mut out = vec![coverage_row(
        bundle_rule,
        detector_name,
        true,
        &own,
        bundle.calibration.alpha,
        bundle.calibration.achieved_alpha,
        r,
    )];
    if let Some((c, alpha)) = other {
        out.push(coverage_row(
            other_rule(bundle_rule),
            other_name,
            false,
            &others,
            alpha,
            c.achieved_alpha,
            r,
        ));
    }
    Ok(out)
}

/// One [`Coverage`] from the alarm of each fresh demonstration.
fn coverage_row(
    rule: CalibrationRule,
    method: &str,
    deployed: bool,
    alarms: &[bool],
    target_alpha: f32,
    achieved_alpha: f32,
    relationships: usize,
) -> Coverage {
    let false_alarms = alarms.iter().filter(|a| **a).count();
    let (claimed_bound, bound) = claimed_bound(rule, achieved_alpha, relationships);
    let interval = clopper_pearson(false_alarms, alarms.len(), COVERAGE_CONFIDENCE)
        .map_or([f64::NAN; 2], |(lo, hi)| [lo, hi]);
    Coverage {
        rule: rule.as_str().to_string(),
        method: method.to_string(),
        deployed,
        false_alarms,
        demos: alarms.len(),
        rate: crate::metrics::ratio(false_alarms, alarms.len()),
        interval,
        target_alpha,
        achieved_alpha,
        claimed_bound,
        bound,
    }
}

/// The detector-level false-alarm rate a rule claims at `achieved_alpha`, and how.
pub fn claimed_bound(
    rule: CalibrationRule,
    achieved_alpha: f32,
    relationships: usize,
) -> (f64, String) {
    let alpha = f64::from(achieved_alpha);
    match rule {
        CalibrationRule::Detector => (alpha, "alpha (one detector-level threshold)".to_string()),
        CalibrationRule::Relationship => (
            (relationships as f64 * alpha).min(1.0),
            format!(
                "R x alpha = {relationships} x {achieved_alpha} (union bound over relationships)"
            ),
        ),
    }
}

/// The replay records as plot traces, with the deployed thresholds.
fn traces(
    records: &[Vec<StepRecord>],
    truths: &[EpisodeTruth],
    thresholds: &[f32],
) -> Vec<EpisodeTrace> {
    records
        .iter()
        .zip(truths)
        .map(|(steps, truth)| EpisodeTrace {
            episode: truth.episode,
            progress: steps.iter().map(|s| s.progress).collect(),
            steps: steps
                .iter()
                .map(|s| {
                    thresholds
                        .iter()
                        .enumerate()
                        .map(|(k, &threshold)| TracePoint {
                            observed: s.observed[k],
                            score: s.score[k],
                            threshold,
                            importance: s.importance[k],
                            fired: s.fired[k],
                        })
                        .collect()
                })
                .collect(),
        })
        .collect()
}

fn calibration_hyper(
    c: &Calibrated,
    rule: CalibrationRule,
    alpha: f32,
    cal: &Option<CalibrationData<'_>>,
) -> Vec<(String, String)> {
    let mut out = describe_calibration(c, rule, alpha);
    if let Some(cal) = cal {
        out.extend([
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
        ]);
    }
    out.push(("labels".to_string(), "bundle estimator".to_string()));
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
            calibration_rule: "relationship".to_string(),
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
                    mode: None,
                    perturbation: None,
                    distractors: None,
                })
                .collect(),
            traces: Vec::new(),
            alpha_sweep: Vec::new(),
            gate_recomputation_mismatches: Vec::new(),
            gate_threshold_deviation: None,
            calibration_episodes: 0,
            fresh_demos: None,
            coverage: Vec::new(),
            label_errors: Vec::new(),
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

    /// [`two_tasks`] with rollout modes: task `a` = (early_release fails, harmless succeeds,
    /// tipping fails), task `b` = (no mode: fails, fast_transport succeeds).
    pub(crate) fn two_tasks_with_modes() -> Vec<TaskEval> {
        let mut evals = two_tasks();
        let modes = [
            vec![Some("early_release"), Some("harmless"), Some("tipping")],
            vec![None, Some("fast_transport")],
        ];
        for (eval, modes) in evals.iter_mut().zip(modes) {
            for (truth, mode) in eval.episodes.iter_mut().zip(modes) {
                truth.mode = mode.map(str::to_string);
                truth.perturbation = mode.map(|_| 0.5);
                truth.distractors = mode.map(|_| 2);
            }
        }
        evals
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GATE_DETECTOR: Rule = Rule {
        mode: GateMode::Gate,
        theta_imp: 0.5,
        persistence_ticks: 1,
        evidence_ticks: 5,
        monotone_progress: false,
        progress_regression: false,
        combine: Combine::Max,
    };

    #[test]
    fn ablation_names_follow_the_detector_and_change_one_thing_each() {
        let names = |rule, calibration| -> Vec<String> {
            ablations(rule, calibration)
                .into_iter()
                .map(|(name, _)| name)
                .collect()
        };
        let gate = names(GATE_DETECTOR, CalibrationRule::Relationship);
        assert_eq!(
            gate,
            [
                WITH_PERSISTENCE,
                NO_EVIDENCE,
                WEIGHT,
                THETA_IMP_ZERO,
                WITH_REGRESSION
            ]
        );
        // A weight detector that sums, under the detector rule: its own names, the gate as an
        // ablation, and the maximum over relationships.
        let weight = Rule {
            mode: GateMode::Weight,
            combine: Combine::Sum,
            ..GATE_DETECTOR
        };
        let rows = ablations(weight, CalibrationRule::Detector);
        let shown: Vec<&str> = rows.iter().map(|(name, _)| name.as_str()).collect();
        assert_eq!(
            shown,
            [
                "RAFAIL (weight, persistence 3)",
                "RAFAIL (weight, per-tick score)",
                GATE,
                THETA_IMP_ZERO,
                "RAFAIL (weight, max over relationships)",
                "RAFAIL (weight, progress regression)",
            ]
        );
        assert_eq!(
            rows[4].1,
            Rule {
                combine: Combine::Max,
                ..weight
            }
        );
        assert_eq!(
            rows[2].1,
            Rule {
                mode: GateMode::Gate,
                ..weight
            }
        );
    }
}
