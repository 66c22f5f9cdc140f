//! Synthetic observations for tests, benches and smoke runs (no simulator needed): every entity
//! a cloud of points around a centre that moves with the tick, background points, and a robot
//! state. Deterministic for a seed; no allocation.

use crate::limits::BACKGROUND_ENTITY;
use crate::observation::Observation;
use crate::prng::SplitMix64;
use crate::tables::TaskTable;

/// How to fill an observation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SceneSpec {
    /// Points per entity (capped so that everything fits the observation).
    pub points_per_entity: usize,
    /// Background points added after the entities (capped likewise).
    pub background: usize,
    /// Radius of an entity's cloud in metres.
    pub radius: f32,
    /// Policy importance for every relationship (`None`: the policy has no head).
    pub importance: Option<f32>,
    /// Policy progress (`None`: no head).
    pub progress: Option<f32>,
}

impl SceneSpec {
    /// A full scene at the task's budget: the observation filled to `observation_points`,
    /// entities first (twice `points_per_entity` each when it fits), the policy giving
    /// importance 0.9 and progress 0.5.
    pub fn full(task: &TaskTable) -> SceneSpec {
        let b = &task.budget;
        let entities = task.entities.len();
        let per_entity = (2 * b.points_per_entity).min(b.observation_points / entities);
        SceneSpec {
            points_per_entity: per_entity,
            background: b.observation_points - per_entity * entities,
            radius: 0.05,
            importance: Some(0.9),
            progress: Some(0.5),
        }
    }
}

/// Fills `observation` (cleared first) with sequence number `seq` and stamp `stamp_ns`: the
/// entity centres follow slow circles parametrised by `seq`, points are drawn uniformly in a
/// cube of side `2 radius` around them with a generator seeded by `seed ^ seq`.
pub fn fill<const N: usize, const R: usize>(
    observation: &mut Observation<N, R>,
    task: &TaskTable,
    spec: &SceneSpec,
    seed: u64,
    seq: u64,
    stamp_ns: u64,
) {
    observation.clear(seq, stamp_ns);
    let mut rng = SplitMix64::new(seed ^ seq.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    let phase = seq as f32 * 0.05;
    let entities = task.entities.len();
    let per_entity = spec.points_per_entity.min(N / entities.max(1));
    for e in 0..entities {
        let angle = phase + e as f32 * 2.1;
        let centre = [
            0.4 + 0.15 * libm::cosf(angle),
            0.15 * libm::sinf(angle),
            0.05 + 0.04 * e as f32,
        ];
        for _ in 0..per_entity {
            let xyz = core::array::from_fn(|axis| centre[axis] + spec.radius * rng.next_signed());
            if observation.push_point(xyz, e as u8).is_err() {
                break;
            }
        }
    }
    for _ in 0..spec.background {
        let xyz = [rng.next_signed(), rng.next_signed(), 0.5 * rng.next_f32()];
        if observation.push_point(xyz, BACKGROUND_ENTITY).is_err() {
            break;
        }
    }
    observation.ee_pose.position = [0.4 + 0.1 * libm::cosf(phase), 0.1 * libm::sinf(phase), 0.3];
    observation.gripper = if seq % 40 < 20 { 0.0 } else { 1.0 };
    observation.importance = spec.importance.map(|v| [v; R]);
    observation.progress = spec.progress;
}
