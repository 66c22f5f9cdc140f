//! RAFAIL's evaluation harness (METHOD.md section 4; the paper's Tables I and II): a trained
//! model bundle on a labelled rollout store, the detector and its ablations as rows, the
//! metrics per task and pooled, and the report.
//!
//! Modules:
//! - [`mod@evaluate`]: replaying the rollouts through the runtime detector, the rows (the
//!   detector, the other calibration rule, the untrained encoder, the ablations), the alpha
//!   sweep, the false alarms on fresh demonstrations ([`Coverage`]), the detector fed by a
//!   learned policy's heads ([`evaluate::policy_heads_row`]), and the refusal of data the
//!   bundle was calibrated on;
//! - [`method`]: rows ([`MethodEval`], [`Verdict`]), offline decision rules with the runtime's
//!   decide/attribute/latch, a rule's thresholds under a calibration rule (training's
//!   `conformal::calibrate`);
//! - [`labels`]: the importance and progress the detector used against the stores'
//!   ground-truth labels, per group of episodes ([`labels::LabelTally`]);
//! - [`metrics`]: TPR, FPR, balanced accuracy, delay, attribution, the rollout subsets
//!   ([`metrics::Subsets`]) and the Clopper-Pearson interval (pure functions);
//! - [`report`]: `episodes.csv`, `steps.csv`, `metrics.csv`, `subsets.csv`, `coverage.csv`,
//!   `labels.csv`,
//!   `eval.json`, `report.md`;
//! - [`plots`]: the plots, each as SVG and PNG;
//! - [`replicates`]: the summary of the same evaluation over several seeds.

pub mod evaluate;
pub mod labels;
pub mod method;
pub mod metrics;
pub mod plots;
pub mod replicates;
pub mod report;

pub use evaluate::{
    CalibrationData, Coverage, EpisodeTrace, EpisodeTruth, Extras, SweepPoint, TaskEval,
    TracePoint, evaluate, evaluate_with,
};
pub use method::{MethodEval, Rule, Verdict};
pub use metrics::Metrics;
pub use report::{recompute_from_episodes_csv, write_report};
