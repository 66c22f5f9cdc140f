//! Static tables of one compiled task.
//!
//! The root crate's `build.rs` writes one [`TaskTable`] per task spec as `static` items; nothing
//! here allocates or is built at run time. [`TaskTable::validate`] is a `const fn`, so the
//! generated code checks every table while compiling (`const _: () = ...`), and a generator bug
//! can never reach a robot as a malformed table.

use crate::limits;
use crate::pair::EntitySampling;

/// What an entity is in the scene: documents the spec, lets tools (the simulator, the labelers)
/// treat robot parts differently, and decides one thing at run time: an environment entity's
/// points in a pair cloud are its part near the partner ([`TaskTable::pair_sampling`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum EntityKind {
    /// A part of the robot, for example the gripper.
    RobotPart,
    /// An object the task moves: a cup, a cylinder, a ball.
    MovableObject,
    /// A fixed part of the environment: the table, a shelf.
    Environment,
}

impl EntityKind {
    /// Every kind, in spec order.
    pub const ALL: [EntityKind; 3] = [
        EntityKind::RobotPart,
        EntityKind::MovableObject,
        EntityKind::Environment,
    ];

    /// The spelling used in task spec files.
    pub const fn as_str(self) -> &'static str {
        match self {
            EntityKind::RobotPart => "robot_part",
            EntityKind::MovableObject => "movable_object",
            EntityKind::Environment => "environment",
        }
    }

    /// Parses the spec spelling.
    pub fn from_name(name: &str) -> Option<EntityKind> {
        EntityKind::ALL
            .into_iter()
            .find(|kind| kind.as_str() == name)
    }
}

/// How the importance of a relationship enters its alarm (METHOD.md section 1, step 4).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum GateMode {
    /// `fired = importance > theta_imp && score > threshold` (the paper's detector).
    Gate,
    /// `fired = importance * score > threshold` (ablation).
    Weight,
    /// `fired = score > threshold`, importance ignored (ablation, theta_imp = 0).
    None,
}

impl GateMode {
    /// Every mode, in spec order.
    pub const ALL: [GateMode; 3] = [GateMode::Gate, GateMode::Weight, GateMode::None];

    /// The spelling used in task spec files.
    pub const fn as_str(self) -> &'static str {
        match self {
            GateMode::Gate => "gate",
            GateMode::Weight => "weight",
            GateMode::None => "none",
        }
    }

    /// Parses the spec spelling.
    pub fn from_name(name: &str) -> Option<GateMode> {
        GateMode::ALL.into_iter().find(|mode| mode.as_str() == name)
    }
}

/// How the per-relationship thresholds are calibrated (METHOD.md 2.F). The runtime runs the
/// same rule either way (the spec's `combine`): only what the thresholds bound differs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum CalibrationRule {
    /// One conformal threshold per relationship (the paper's rule): alpha bounds each
    /// relationship's false-alarm rate, the detector's only by `R * alpha` (union bound).
    Relationship,
    /// One conformal threshold `theta` on the episode statistic `max_k max_t g_k s_k / c_k`
    /// (with `Combine::Sum`, `max_t sum_k g_k s_k / c_k`; scales `c_k` fitted on training data
    /// only), deployed as thresholds `theta * c_k`: alpha bounds the whole detector's
    /// false-alarm rate.
    Detector,
}

impl CalibrationRule {
    /// Every rule, in spec order.
    pub const ALL: [CalibrationRule; 2] =
        [CalibrationRule::Relationship, CalibrationRule::Detector];

    /// The spelling used in task spec files.
    pub const fn as_str(self) -> &'static str {
        match self {
            CalibrationRule::Relationship => "relationship",
            CalibrationRule::Detector => "detector",
        }
    }

    /// Parses the spec spelling.
    pub fn from_name(name: &str) -> Option<CalibrationRule> {
        CalibrationRule::ALL
            .into_iter()
            .find(|rule| rule.as_str() == name)
    }
}

/// How the relationships' evidence becomes the detector's decision at a tick (spec
/// `detection.combine`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Combine {
    /// Each relationship on its own: the detector fires when one relationship's statistic
    /// exceeds its threshold (the paper's rule).
    Max,
    /// The detector fires when the sum over the observed relationships of statistic over
    /// threshold exceeds 1, and names the relationship with the largest share. A failure
    /// usually moves several relationships at once (a dropped cup leaves the gripper and
    /// approaches nothing it should); harmless noise in one rarely coincides with noise in
    /// another. Needs `calibration = "detector"`: the thresholds share one `theta` on the
    /// episode statistic `max_t sum_k e_k(t) / c_k`.
    Sum,
}

impl Combine {
    /// Every rule, in spec order.
    pub const ALL: [Combine; 2] = [Combine::Max, Combine::Sum];

    /// The spelling used in task spec files.
    pub const fn as_str(self) -> &'static str {
        match self {
            Combine::Max => "max",
            Combine::Sum => "sum",
        }
    }

    /// Parses the spec spelling.
    pub fn from_name(name: &str) -> Option<Combine> {
        Combine::ALL.into_iter().find(|c| c.as_str() == name)
    }
}

/// The summed rule's thresholds share one detector-level `theta`; the per-relationship rule
/// gives none.
const fn combine_calibrated(combine: Combine, calibration: CalibrationRule) -> bool {
    !matches!(
        (combine, calibration),
        (Combine::Sum, CalibrationRule::Relationship)
    )
}

/// One entity of a task: a segmented point set in every observation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EntityInfo {
    /// Identifier, unique in the task (`[a-z][a-z0-9_]*`).
    pub name: &'static str,
    /// Text prompt for the open-vocabulary segmenter that finds this entity.
    pub prompt: &'static str,
    /// What the entity is.
    pub kind: EntityKind,
}

/// One relationship: an unordered pair of distinct entities, stored as `a < b` in spec order
/// unless the spec lists the pair the other way round.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RelationshipInfo {
    /// `"<a>-<b>"`, unique in the task; used in file names such as `rnd_<name>.onnx`.
    pub name: &'static str,
    /// Index of the first entity in the task's entity table (one-hot channel 0).
    pub a: u8,
    /// Index of the second entity (one-hot channel 1).
    pub b: u8,
}

/// The fixed compute and memory budget of a task. Every size here is a compile-time capacity.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Budget {
    /// Points sampled from each entity of a relationship; a pair cloud holds twice as many.
    pub points_per_entity: usize,
    /// Fewer points than this and the entity is unobserved for the tick.
    pub min_points_per_entity: usize,
    /// Most points accepted in one observation.
    pub observation_points: usize,
    /// Neighbours per point in the encoder's dynamic kNN graph.
    pub knn_k: usize,
    /// Output channels of the EdgeConv layers, in order.
    pub encoder_widths: &'static [usize],
    /// Channels of the shared 1x1 layer after concatenating the EdgeConv outputs.
    pub shared_width: usize,
    /// Size of the L2-normalised relationship latent.
    pub latent_dim: usize,
    /// Hidden widths of the RND target and predictor networks.
    pub rnd_widths: &'static [usize],
    /// Output size of the RND networks (the score is the mean squared difference over it).
    pub rnd_output_dim: usize,
    /// Hidden width of the FiLM network mapping progress to (gamma, beta).
    pub film_width: usize,
    /// Hidden widths of the auxiliary importance and progress estimator.
    pub aux_widths: &'static [usize],
    /// Per-tick compute deadline in nanoseconds (at most the control period).
    pub deadline_ns: u64,
}

impl Budget {
    /// Points in one relationship's pair cloud.
    pub const fn points_per_pair(&self) -> usize {
        2 * self.points_per_entity
    }

    /// Features per pair-cloud point: xyz plus the one-hot of entity a or b.
    pub const fn pair_features(&self) -> usize {
        3 + 2
    }
}

/// Detection settings (METHOD.md sections 1.4 and 2.F).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Detection {
    /// Importance gate: a relationship can fire only when its importance exceeds this.
    pub theta_imp: f32,
    /// Conformal miscoverage level used to calibrate the per-relationship thresholds.
    pub alpha: f32,
    /// How importance enters the alarm.
    pub gate_mode: GateMode,
    /// A relationship's alarm condition must hold on this many consecutive evaluated ticks
    /// before it fires (1: the paper's instantaneous rule). Calibration uses the same rule.
    pub persistence_ticks: u16,
    /// Time constant, in evaluated ticks, of the moving average of a relationship's gated
    /// statistic compared with its threshold (`decision::Evidence`; 1: the tick's own
    /// statistic, the paper's rule). Calibration uses the same average.
    pub evidence_ticks: u16,
    /// Condition the scores on the episode's highest progress so far (the running maximum
    /// over evaluated ticks since the last reset) instead of each tick's own: task progress
    /// never goes back in a successful execution, so a scene that regresses (a cup that
    /// falls back on its side, an object dropped) is scored at the stage the task had reached,
    /// not explained away as an earlier one. Calibration replays use the same rule.
    pub monotone_progress: bool,
    /// Also raise an alarm when the task's estimated progress falls back: the moving average
    /// of progress (the same recursion and time constant as `evidence_ticks`) drops below its
    /// running maximum in the episode (since the last reset) by more than a conformal
    /// threshold calibrated on the held-out demonstrations (the largest drop they show, at
    /// `alpha`; the bundle carries it). Progress never goes back in a successful execution,
    /// and a scene sent back to an earlier stage (a fallen cup, a dropped object) looks normal
    /// to the relationship scores at that stage. The alarm is attributed to the most important
    /// observed relationship at that tick. It reads each tick's own progress, also under
    /// `monotone_progress` (whose held value never falls). `false`: the paper's detector.
    pub progress_regression: bool,
    /// What the conformal thresholds bound (spec `detection.calibration`).
    pub calibration: CalibrationRule,
    /// How the relationships' evidence combines into the decision (spec `detection.combine`).
    pub combine: Combine,
}

/// Settings of the offline training that the spec fixes because the model depends on them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Training {
    /// Width of the progress bins: two frames have "the same progress" for the triplet loss
    /// when their progress labels fall in the same bin of this width.
    pub progress_tolerance: f32,
}

/// Everything compiled from one task spec.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TaskTable {
    /// Task identifier (`[a-z][a-z0-9_]*`), also the name of its module in the `rafail` crate.
    pub name: &'static str,
    /// Human description of the task, its start and goal states.
    pub description: &'static str,
    /// Stable hash of the normalised spec; a model trained for another spec is refused.
    pub spec_hash: u64,
    /// Control rate in Hz.
    pub rate_hz: f32,
    /// Control period in nanoseconds (rounded from `rate_hz`).
    pub period_ns: u64,
    /// Entities in spec order; observation entity ids index this table.
    pub entities: &'static [EntityInfo],
    /// Relationships in spec order.
    pub relationships: &'static [RelationshipInfo],
    /// Fixed compute and memory budget.
    pub budget: Budget,
    /// Detection settings.
    pub detection: Detection,
    /// Training settings the model depends on.
    pub training: Training,
}

/// What is wrong with a task table. Only a generator bug produces one: the spec compiler
/// rejects every spec that would.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TableDefect {
    /// Fewer than two or more than [`limits::MAX_ENTITIES`] entities.
    EntityCount,
    /// No relationship, or more than [`limits::MAX_RELATIONSHIPS`].
    RelationshipCount,
    /// A relationship names an entity index beyond the entity table.
    RelationshipEntityOutOfRange,
    /// A relationship pairs an entity with itself.
    SelfRelationship,
    /// Two relationships pair the same entities.
    DuplicateRelationship,
    /// Two entities share a name.
    DuplicateEntityName,
    /// A budget size is zero or beyond its limit.
    BudgetOutOfRange,
    /// The deadline is zero or longer than the period.
    Deadline,
    /// theta_imp, alpha, the persistence or evidence ticks or the progress tolerance is outside
    /// its range.
    DetectionSetting,
}

impl TableDefect {
    /// A short description for messages.
    pub const fn as_str(self) -> &'static str {
        match self {
            TableDefect::EntityCount => "entity count outside 2..=MAX_ENTITIES",
            TableDefect::RelationshipCount => "relationship count outside 1..=MAX_RELATIONSHIPS",
            TableDefect::RelationshipEntityOutOfRange => "relationship names a missing entity",
            TableDefect::SelfRelationship => "relationship of an entity with itself",
            TableDefect::DuplicateRelationship => "two relationships pair the same entities",
            TableDefect::DuplicateEntityName => "two entities share a name",
            TableDefect::BudgetOutOfRange => "budget size zero or over its limit",
            TableDefect::Deadline => "deadline zero or longer than the period",
            TableDefect::DetectionSetting => {
                "theta_imp, alpha, persistence or evidence ticks or progress tolerance out of \
                 range, or summed evidence without detector-level calibration"
            }
        }
    }
}

const fn str_eq(left: &str, right: &str) -> bool {
    let (left, right) = (left.as_bytes(), right.as_bytes());
    if left.len() != right.len() {
        return false;
    }
    let mut i = 0;
    while i < left.len() {
        if left[i] != right[i] {
            return false;
        }
        i += 1;
    }
    true
}

const fn within(value: usize, max: usize) -> bool {
    value >= 1 && value <= max
}

const fn widths_within(widths: &[usize], max_layers: usize) -> bool {
    if !within(widths.len(), max_layers) {
        return false;
    }
    let mut i = 0;
    while i < widths.len() {
        if !within(widths[i], limits::MAX_WIDTH) {
            return false;
        }
        i += 1;
    }
    true
}

const fn open_unit(value: f32) -> bool {
    value > 0.0 && value < 1.0
}

const fn progress_tolerance_ok(value: f32) -> bool {
    value > 0.0 && value <= 0.5
}

impl TaskTable {
    /// How relationship `rel`'s pair cloud takes each of its entities' points (`pair` module
    /// docs): an environment entity contributes its part near the partner, any other its sample.
    pub fn pair_sampling(&self, rel: &RelationshipInfo) -> [EntitySampling; 2] {
        [rel.a, rel.b].map(|e| match self.entities[usize::from(e)].kind {
            EntityKind::Environment => EntitySampling::NearPartner,
            EntityKind::RobotPart | EntityKind::MovableObject => EntitySampling::Sample,
        })
    }

    /// Checks every invariant the runtime relies on. `const`, so generated tables are checked
    /// by the compiler.
    pub const fn validate(&self) -> Result<(), TableDefect> {
        let entities = self.entities;
        if entities.len() < 2 || entities.len() > limits::MAX_ENTITIES {
            return Err(TableDefect::EntityCount);
        }
        let mut i = 0;
        while i < entities.len() {
            let mut j = i + 1;
            while j < entities.len() {
                if str_eq(entities[i].name, entities[j].name) {
                    return Err(TableDefect::DuplicateEntityName);
                }
                j += 1;
            }
            i += 1;
        }

        let relationships = self.relationships;
        if !within(relationships.len(), limits::MAX_RELATIONSHIPS) {
            return Err(TableDefect::RelationshipCount);
        }
        let mut i = 0;
        while i < relationships.len() {
            let (a, b) = (relationships[i].a, relationships[i].b);
            if a as usize >= entities.len() || b as usize >= entities.len() {
                return Err(TableDefect::RelationshipEntityOutOfRange);
            }
            if a == b {
                return Err(TableDefect::SelfRelationship);
            }
            let mut j = i + 1;
            while j < relationships.len() {
                let (c, d) = (relationships[j].a, relationships[j].b);
                if (a == c && b == d) || (a == d && b == c) {
                    return Err(TableDefect::DuplicateRelationship);
                }
                j += 1;
            }
            i += 1;
        }

        let budget = &self.budget;
        if !within(budget.points_per_entity, limits::MAX_POINTS_PER_ENTITY)
            || !within(budget.min_points_per_entity, budget.points_per_entity)
            || !within(budget.observation_points, limits::MAX_OBSERVATION_POINTS)
            || !within(budget.knn_k, limits::MAX_KNN_K)
            || budget.knn_k >= budget.points_per_pair()
            || !widths_within(budget.encoder_widths, limits::MAX_ENCODER_LAYERS)
            || !within(budget.shared_width, limits::MAX_WIDTH)
            || !within(budget.latent_dim, limits::MAX_LATENT)
            || !widths_within(budget.rnd_widths, limits::MAX_MLP_LAYERS)
            || !within(budget.rnd_output_dim, limits::MAX_WIDTH)
            || !within(budget.film_width, limits::MAX_WIDTH)
            || !widths_within(budget.aux_widths, limits::MAX_MLP_LAYERS)
        {
            return Err(TableDefect::BudgetOutOfRange);
        }
        if budget.deadline_ns == 0 || budget.deadline_ns > self.period_ns || self.period_ns == 0 {
            return Err(TableDefect::Deadline);
        }
        let training = &self.training;
        if !open_unit(self.detection.theta_imp)
            || !open_unit(self.detection.alpha)
            || self.detection.persistence_ticks == 0
            || self.detection.persistence_ticks > limits::MAX_PERSISTENCE_TICKS
            || self.detection.evidence_ticks == 0
            || self.detection.evidence_ticks > limits::MAX_EVIDENCE_TICKS
            || !progress_tolerance_ok(training.progress_tolerance)
            || !combine_calibrated(self.detection.combine, self.detection.calibration)
        {
            return Err(TableDefect::DetectionSetting);
        }
        Ok(())
    }

    /// Index of the entity called `name`.
    pub fn entity_index(&self, name: &str) -> Option<usize> {
        self.entities.iter().position(|entity| entity.name == name)
    }

    /// Index of the relationship called `name` (`"<a>-<b>"`).
    pub fn relationship_index(&self, name: &str) -> Option<usize> {
        self.relationships.iter().position(|rel| rel.name == name)
    }

    /// Index of the relationship pairing entities `a` and `b`, in either order.
    pub fn relationship_between(&self, a: usize, b: usize) -> Option<usize> {
        self.relationships.iter().position(|rel| {
            let (x, y) = (usize::from(rel.a), usize::from(rel.b));
            (x == a && y == b) || (x == b && y == a)
        })
    }

    /// The two entities of relationship `index`.
    pub fn relationship_entities(
        &self,
        index: usize,
    ) -> (&'static EntityInfo, &'static EntityInfo) {
        let rel = &self.relationships[index];
        (
            &self.entities[usize::from(rel.a)],
            &self.entities[usize::from(rel.b)],
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ENTITIES: [EntityInfo; 3] = [
        EntityInfo {
            name: "gripper",
            prompt: "gripper",
            kind: EntityKind::RobotPart,
        },
        EntityInfo {
            name: "cup",
            prompt: "cup",
            kind: EntityKind::MovableObject,
        },
        EntityInfo {
            name: "table",
            prompt: "table",
            kind: EntityKind::Environment,
        },
    ];
    const RELATIONSHIPS: [RelationshipInfo; 2] = [
        RelationshipInfo {
            name: "gripper-cup",
            a: 0,
            b: 1,
        },
        RelationshipInfo {
            name: "cup-table",
            a: 1,
            b: 2,
        },
    ];
    const TABLE: TaskTable = TaskTable {
        name: "upright",
        description: "stand the cup up",
        spec_hash: 1,
        rate_hz: 10.0,
        period_ns: 100_000_000,
        entities: &ENTITIES,
        relationships: &RELATIONSHIPS,
        budget: Budget {
            points_per_entity: 128,
            min_points_per_entity: 16,
            observation_points: 2048,
            knn_k: 16,
            encoder_widths: &[64, 64, 128],
            shared_width: 256,
            latent_dim: 64,
            rnd_widths: &[128, 128],
            rnd_output_dim: 64,
            film_width: 32,
            aux_widths: &[64],
            deadline_ns: 10_000_000,
        },
        detection: Detection {
            theta_imp: 0.5,
            alpha: 0.1,
            gate_mode: GateMode::Gate,
            persistence_ticks: 1,
            evidence_ticks: 1,
            monotone_progress: false,
            progress_regression: false,
            calibration: CalibrationRule::Relationship,
            combine: Combine::Max,
        },
        training: Training {
            progress_tolerance: 0.1,
        },
    };
    const _: () = assert!(TABLE.validate().is_ok());

    #[test]
    fn lookups_follow_spec_order() {
        assert_eq!(TABLE.entity_index("table"), Some(2));
        assert_eq!(TABLE.relationship_index("cup-table"), Some(1));
        assert_eq!(TABLE.relationship_between(2, 1), Some(1));
        assert_eq!(TABLE.relationship_between(0, 2), None);
        assert_eq!(TABLE.relationship_entities(0).1.name, "cup");
    }

    #[test]
    fn validate_catches_each_defect() {
        let mut table = TABLE;
        table.relationships = &[RelationshipInfo {
            name: "cup-cup",
            a: 1,
            b: 1,
        }];
        assert_eq!(table.validate(), Err(TableDefect::SelfRelationship));
        table.relationships = &[RelationshipInfo {
            name: "cup-x",
            a: 1,
            b: 7,
        }];
        assert_eq!(
            table.validate(),
            Err(TableDefect::RelationshipEntityOutOfRange)
        );
        table.relationships = &[
            RELATIONSHIPS[0],
            RelationshipInfo {
                name: "cup-gripper",
                a: 1,
                b: 0,
            },
        ];
        assert_eq!(table.validate(), Err(TableDefect::DuplicateRelationship));

        let mut table = TABLE;
        table.budget.knn_k = 256;
        assert_eq!(table.validate(), Err(TableDefect::BudgetOutOfRange));
        let mut table = TABLE;
        table.budget.encoder_widths = &[];
        assert_eq!(table.validate(), Err(TableDefect::BudgetOutOfRange));
        let mut table = TABLE;
        table.budget.deadline_ns = table.period_ns + 1;
        assert_eq!(table.validate(), Err(TableDefect::Deadline));
        let mut table = TABLE;
        table.detection.alpha = 1.0;
        assert_eq!(table.validate(), Err(TableDefect::DetectionSetting));
        for ticks in [0, limits::MAX_PERSISTENCE_TICKS + 1] {
            let mut table = TABLE;
            table.detection.persistence_ticks = ticks;
            assert_eq!(table.validate(), Err(TableDefect::DetectionSetting));
        }
        for ticks in [0, limits::MAX_EVIDENCE_TICKS + 1] {
            let mut table = TABLE;
            table.detection.evidence_ticks = ticks;
            assert_eq!(table.validate(), Err(TableDefect::DetectionSetting));
        }
        let mut table = TABLE;
        table.detection.combine = Combine::Sum;
        assert_eq!(table.validate(), Err(TableDefect::DetectionSetting));
        table.detection.calibration = CalibrationRule::Detector;
        assert_eq!(table.validate(), Ok(()));
        let mut table = TABLE;
        table.entities = &ENTITIES[..1];
        assert_eq!(table.validate(), Err(TableDefect::EntityCount));
    }

    #[test]
    fn spellings_round_trip() {
        for kind in EntityKind::ALL {
            assert_eq!(EntityKind::from_name(kind.as_str()), Some(kind));
        }
        for mode in GateMode::ALL {
            assert_eq!(GateMode::from_name(mode.as_str()), Some(mode));
        }
        assert_eq!(GateMode::from_name("gated"), None);
        for rule in CalibrationRule::ALL {
            assert_eq!(CalibrationRule::from_name(rule.as_str()), Some(rule));
        }
        assert_eq!(CalibrationRule::from_name("episode"), None);
        for combine in Combine::ALL {
            assert_eq!(Combine::from_name(combine.as_str()), Some(combine));
        }
        assert_eq!(Combine::from_name("mean"), None);
    }
}
