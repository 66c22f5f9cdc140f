//! The validated form of a task spec, with every default filled in and the relationship list
//! expanded. Only [`crate::parse_spec`] builds one, so holding a [`TaskSpec`] means every rule
//! of `task-specs/README.md` holds.

use firmware_like_runtime::tables::{CalibrationRule, Combine, EntityKind, GateMode};

/// Defaults of the optional fields (documented in `task-specs/README.md`).
pub mod defaults {
    /// `task.rate_hz`: the paper's 10 Hz.
    pub const RATE_HZ: f64 = 10.0;
    /// `budget.points_per_entity`: 128, so a pair cloud has 256 points.
    pub const POINTS_PER_ENTITY: usize = 128;
    /// `budget.min_points_per_entity`.
    pub const MIN_POINTS_PER_ENTITY: usize = 16;
    /// `budget.observation_points`: the benchmark's 2048 sampled points per frame.
    pub const OBSERVATION_POINTS: usize = 2048;
    /// `budget.knn_k`: DGCNN's k.
    pub const KNN_K: usize = 16;
    /// `budget.encoder_widths`.
    pub const ENCODER_WIDTHS: [usize; 3] = [64, 64, 128];
    /// `budget.shared_width`.
    pub const SHARED_WIDTH: usize = 256;
    /// `budget.latent_dim`.
    pub const LATENT_DIM: usize = 64;
    /// `budget.rnd_widths`.
    pub const RND_WIDTHS: [usize; 2] = [128, 128];
    /// `budget.rnd_output_dim`.
    pub const RND_OUTPUT_DIM: usize = 64;
    /// `budget.film_width`.
    pub const FILM_WIDTH: usize = 32;
    /// `budget.aux_widths`.
    pub const AUX_WIDTHS: [usize; 1] = [64];
    /// `budget.deadline_ms`.
    pub const DEADLINE_MS: f64 = 10.0;
    /// `budget.deadline_margin`: the share of the deadline a predicted worst tick leaves free
    /// (the build's budget check against a machine file).
    pub const DEADLINE_MARGIN: f64 = 0.2;
    /// `detection.theta_imp`: the paper's importance gate.
    pub const THETA_IMP: f64 = 0.5;
    /// `detection.alpha`: reachable with 12 demonstrations by cross-fitting (needs alpha >= 1/13).
    pub const ALPHA: f64 = 0.1;
    /// `detection.gate_mode`.
    pub const GATE_MODE: &str = "gate";
    /// `detection.persistence_ticks`: the paper's instantaneous rule.
    pub const PERSISTENCE_TICKS: u16 = 1;
    /// `detection.evidence_ticks`: no averaging, each tick's statistic on its own (the paper's).
    pub const EVIDENCE_TICKS: u16 = 1;
    /// `detection.monotone_progress`: each tick's progress as given (the paper's).
    pub const MONOTONE_PROGRESS: bool = false;
    /// `detection.progress_regression`: no alarm on progress falling back (the paper's).
    pub const PROGRESS_REGRESSION: bool = false;
    /// `detection.calibration`: the paper's per-relationship rule.
    pub const CALIBRATION: super::CalibrationRule = super::CalibrationRule::Relationship;
    /// `detection.combine`: each relationship on its own (the paper's).
    pub const COMBINE: super::Combine = super::Combine::Max;
    /// `training.progress_tolerance`: progress bins of width 0.1.
    pub const PROGRESS_TOLERANCE: f64 = 0.1;
}

/// One entity of a task.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EntitySpec {
    /// Identifier, unique in the task.
    pub name: String,
    /// Segmentation text prompt.
    pub prompt: String,
    /// What the entity is.
    pub kind: EntityKind,
}

/// One relationship, as indices into the entity list.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RelationshipSpec {
    /// `"<a>-<b>"`.
    pub name: String,
    /// First entity (one-hot channel 0).
    pub a: usize,
    /// Second entity (one-hot channel 1).
    pub b: usize,
}

/// The fixed budget of a task.
#[derive(Clone, Debug, PartialEq)]
pub struct BudgetSpec {
    /// Points sampled per entity for a pair cloud.
    pub points_per_entity: usize,
    /// Minimum points for an entity to count as observed.
    pub min_points_per_entity: usize,
    /// Most points in one observation.
    pub observation_points: usize,
    /// Neighbours in the kNN graph.
    pub knn_k: usize,
    /// EdgeConv output widths.
    pub encoder_widths: Vec<usize>,
    /// Shared 1x1 layer width.
    pub shared_width: usize,
    /// Latent size.
    pub latent_dim: usize,
    /// RND hidden widths.
    pub rnd_widths: Vec<usize>,
    /// RND output size.
    pub rnd_output_dim: usize,
    /// FiLM hidden width.
    pub film_width: usize,
    /// Auxiliary estimator hidden widths.
    pub aux_widths: Vec<usize>,
    /// Per-tick deadline in milliseconds.
    pub deadline_ms: f64,
    /// Share of the deadline the predicted worst tick must leave free when the build checks
    /// budgets against a machine file (`RAFAIL_MACHINE`). Timing only: not in the spec hash.
    pub deadline_margin: f64,
    /// Where some budget fields are written, for messages that point at them.
    pub lines: BudgetLines,
}

/// Lines of budget fields in the spec file (`None`: not written, the default applies).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BudgetLines {
    /// `budget.points_per_entity`.
    pub points_per_entity: Option<usize>,
    /// `budget.deadline_ms`.
    pub deadline_ms: Option<usize>,
    /// `budget.deadline_margin`.
    pub deadline_margin: Option<usize>,
}

impl BudgetSpec {
    /// Points in one pair cloud.
    pub fn points_per_pair(&self) -> usize {
        2 * self.points_per_entity
    }

    /// The deadline in whole nanoseconds.
    pub fn deadline_ns(&self) -> u64 {
        ms_to_ns(self.deadline_ms)
    }
}

/// Detection settings.
#[derive(Clone, Debug, PartialEq)]
pub struct DetectionSpec {
    /// Importance gate.
    pub theta_imp: f64,
    /// Conformal miscoverage.
    pub alpha: f64,
    /// How importance enters the alarm.
    pub gate_mode: GateMode,
    /// Consecutive evaluated ticks a relationship's rule must hold before it fires.
    pub persistence_ticks: u16,
    /// Time constant, in evaluated ticks, of the moving average of a relationship's gated
    /// statistic that its threshold is compared with (1: the tick's own statistic).
    pub evidence_ticks: u16,
    /// Condition on the episode's highest progress so far instead of each tick's own.
    pub monotone_progress: bool,
    /// Also alarm when the averaged progress falls below the episode's highest by more than a
    /// threshold calibrated on the demonstrations.
    pub progress_regression: bool,
    /// What the conformal thresholds bound: each relationship, or the whole detector.
    pub calibration: CalibrationRule,
    /// How the relationships' evidence combines: each on its own, or summed.
    pub combine: Combine,
}

/// Training settings the model depends on.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainingSpec {
    /// Progress-bin width for "same progress" in the triplet loss.
    pub progress_tolerance: f64,
}

/// A validated task spec.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskSpec {
    /// The file it came from, as shown in messages.
    pub file: String,
    /// Task identifier.
    pub name: String,
    /// Line of `task.name` in the file (for messages about the task as a whole).
    pub name_line: usize,
    /// Human description.
    pub description: String,
    /// Control rate in Hz.
    pub rate_hz: f64,
    /// Entities in declaration order.
    pub entities: Vec<EntitySpec>,
    /// Relationships in spec order (all unique pairs unless the spec lists them).
    pub relationships: Vec<RelationshipSpec>,
    /// The budget.
    pub budget: BudgetSpec,
    /// Detection settings.
    pub detection: DetectionSpec,
    /// Training settings.
    pub training: TrainingSpec,
}

impl TaskSpec {
    /// Control period in whole nanoseconds.
    pub fn period_ns(&self) -> u64 {
        (1e9 / self.rate_hz).round() as u64
    }

    /// Stable hash of the normalised spec (see [`crate::hash`]).
    pub fn spec_hash(&self) -> u64 {
        crate::hash::spec_hash(self)
    }
}

pub(crate) fn ms_to_ns(ms: f64) -> u64 {
    (ms * 1e6).round() as u64
}
