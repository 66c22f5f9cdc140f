//! The training frames: every frame of every demonstration with its scene cloud, robot state,
//! the action chunk that followed it (the next `horizon` states, the last one repeated past the
//! episode's end) and its importance and progress labels; the normalisation statistics.

use rafail_data::EpisodeStore;
use rand::Rng;
use rand::seq::index;
use serde::{Deserialize, Serialize};

use crate::config::PolicyConfig;
use crate::model::STATE_DIM;

/// Per-channel normalisation: `(x - mean) / std`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Mean of the scene points' x, y, z.
    pub point_mean: [f32; 3],
    /// Their standard deviation (floored).
    pub point_std: [f32; 3],
    /// Mean of each state value (TCP xyz, quaternion xyzw, gripper).
    pub state_mean: [f32; STATE_DIM],
    /// Their standard deviation (floored).
    pub state_std: [f32; STATE_DIM],
    /// Mean of each action value in the policy's frame (see `PolicyConfig::tcp_frame`).
    pub action_mean: [f32; STATE_DIM],
    /// Their standard deviation (floored).
    pub action_std: [f32; STATE_DIM],
}

/// The floor of every standard deviation (a value that never changes normalises to 0).
const STD_FLOOR: f32 = 1e-3;

impl Stats {
    /// A normalised point.
    pub fn point(&self, p: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|i| (p[i] - self.point_mean[i]) / self.point_std[i])
    }

    /// A normalised state.
    pub fn state(&self, s: &[f32; STATE_DIM]) -> [f32; STATE_DIM] {
        std::array::from_fn(|i| (s[i] - self.state_mean[i]) / self.state_std[i])
    }

    /// The state MLP's input: the normalised state, its TCP position left out (0, the mean)
    /// without `state_position`.
    pub fn state_input(&self, s: &[f32; STATE_DIM], state_position: bool) -> [f32; STATE_DIM] {
        let mut input = self.state(s);
        if !state_position {
            input[..3].fill(0.0);
        }
        input
    }

    /// A normalised action (in the policy's frame).
    pub fn action(&self, a: &[f32; STATE_DIM]) -> [f32; STATE_DIM] {
        std::array::from_fn(|i| (a[i] - self.action_mean[i]) / self.action_std[i])
    }

    /// An action (in the policy's frame) back from its normalised values.
    pub fn unaction(&self, a: &[f32]) -> [f32; STATE_DIM] {
        std::array::from_fn(|i| a[i] * self.action_std[i] + self.action_mean[i])
    }

    /// Whether every value is finite and every deviation positive.
    pub fn is_valid(&self) -> bool {
        let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
        finite(&self.point_mean)
            && finite(&self.state_mean)
            && finite(&self.action_mean)
            && self
                .point_std
                .iter()
                .chain(&self.state_std)
                .chain(&self.action_std)
                .all(|&s| s.is_finite() && s > 0.0)
    }
}

/// One demonstration frame.
#[derive(Clone, Debug)]
pub struct Sample {
    /// The scene cloud (all of the frame's points, entities and background).
    pub points: Vec<[f32; 3]>,
    /// Each point's segmentation label (entity index in spec order, 255 background).
    pub entities: Vec<u8>,
    /// The robot state.
    pub state: [f32; STATE_DIM],
    /// The next `horizon` states (the action chunk), quaternions on the state's hemisphere.
    pub chunk: Vec<[f32; STATE_DIM]>,
    /// Importance per relationship.
    pub importance: Vec<f32>,
    /// Task progress.
    pub progress: f32,
}

/// Every frame of a demonstration store, ready to batch.
#[derive(Clone, Debug)]
pub struct Demonstrations {
    /// The frames.
    pub samples: Vec<Sample>,
    /// Relationships (length of each importance vector).
    pub relationships: usize,
    /// Segmentation classes of the point encoder's one-hot: the task's entities and the
    /// background (0 without `entity_channels`).
    pub entity_classes: usize,
    /// Normalisation of points and states.
    pub stats: Stats,
    /// The segmentation label of the gripper's points (the entity named `gripper`), which move
    /// with the TCP when `recovery_shift` displaces it; `None` when the store has no such
    /// entity.
    pub gripper_entity: Option<u8>,
    /// Episodes read.
    pub episodes: usize,
}

/// `q` or `-q`, whichever is nearer `reference` (the same rotation; chunks stay continuous).
fn same_hemisphere(mut s: [f32; STATE_DIM], reference: &[f32; STATE_DIM]) -> [f32; STATE_DIM] {
    let dot: f32 = (3..7).map(|i| s[i] * reference[i]).sum();
    if dot < 0.0 {
        for v in &mut s[3..7] {
            *v = -*v;
        }
    }
    s
}

impl Demonstrations {
    /// Reads every successful episode of `store` for chunks of `horizon` steps. Importance and
    /// progress come from the store's `data/importance` and `data/progress` (the labels a
    /// simulated benchmark records; a store without them is refused).
    pub fn from_store(
        store: &EpisodeStore,
        config: &PolicyConfig,
    ) -> Result<Demonstrations, String> {
        let (horizon, crop_below_z) = (config.horizon, config.crop_below_z);
        let name = store.path().display().to_string();
        let mut samples = Vec::new();
        let mut relationships = None;
        let mut episodes = 0;
        for e in 0..store.len() {
            let labels = store.labels(e).map_err(|err| err.to_string())?;
            if !labels.success {
                continue;
            }
            episodes += 1;
            let frames = store.episode_range(e);
            let (points, labels_of_points) = store
                .points(frames.clone())
                .map_err(|err| err.to_string())?;
            let states = store
                .states(frames.clone())
                .map_err(|err| err.to_string())?;
            let progress = store
                .progress(frames.clone())
                .map_err(|err| err.to_string())?;
            let importance = store
                .importance(frames.clone())
                .map_err(|err| err.to_string())?;
            let (Some(progress), Some(importance)) = (progress, importance) else {
                return Err(format!(
                    "{name}: the policy's heads learn from data/progress and data/importance, which this store does not have"
                ));
            };
            let steps = states.len();
            let r = importance.len() / steps.max(1);
            if *relationships.get_or_insert(r) != r {
                return Err(format!("{name}: episode {e} has {r} importance columns"));
            }
            let per_frame = points.len() / steps.max(1);
            for t in 0..steps {
                let chunk = (1..=horizon)
                    .map(|k| same_hemisphere(states[(t + k).min(steps - 1)], &states[t]))
                    .collect();
                let frame = t * per_frame..(t + 1) * per_frame;
                let (cloud, entities) = crop(
                    &points[frame.clone()],
                    &labels_of_points[frame],
                    crop_below_z,
                );
                samples.push(Sample {
                    points: cloud,
                    entities,
                    state: states[t],
                    chunk,
                    importance: importance[t * r..(t + 1) * r].to_vec(),
                    progress: progress[t],
                });
            }
        }
        if samples.is_empty() {
            return Err(format!(
                "{name}: no successful episode to learn from (a demonstration store is needed)"
            ));
        }
        let stats = Self::stats(&samples, config.tcp_frame);
        let entity_classes = if config.entity_channels {
            store.layout().entities.len() + 1
        } else {
            0
        };
        let gripper_entity = store
            .layout()
            .entities
            .iter()
            .position(|name| name == GRIPPER_ENTITY)
            .and_then(|i| u8::try_from(i).ok());
        if config.recovery_shift > 0.0 && gripper_entity.is_none() {
            return Err(format!(
                "{name}: policy.recovery_shift moves the gripper's points, but the store has no entity named `{GRIPPER_ENTITY}`"
            ));
        }
        Ok(Demonstrations {
            relationships: relationships.unwrap_or(0),
            gripper_entity,
            entity_classes,
            samples,
            stats,
            episodes,
        })
    }

    fn stats(samples: &[Sample], tcp_frame: bool) -> Stats {
        fn mean_std<const D: usize>(rows: impl Iterator<Item = [f32; D]>) -> ([f32; D], [f32; D]) {
            let (mut n, mut sum, mut sq) = (0f64, [0f64; D], [0f64; D]);
            for row in rows {
                n += 1.0;
                for i in 0..D {
                    sum[i] += f64::from(row[i]);
                    sq[i] += f64::from(row[i]).powi(2);
                }
            }
            let n = n.max(1.0);
            let mean = std::array::from_fn(|i| (sum[i] / n) as f32);
            let std = std::array::from_fn(|i| {
                ((sq[i] / n - (sum[i] / n).powi(2)).max(0.0).sqrt() as f32).max(STD_FLOOR)
            });
            (mean, std)
        }
        let (point_mean, point_std) = mean_std(samples.iter().flat_map(|s| {
            let origin = frame_origin(&s.state, tcp_frame);
            s.points
                .iter()
                .map(move |p| std::array::from_fn(|i| p[i] - origin[i]))
        }));
        let (state_mean, state_std) = mean_std(samples.iter().map(|s| s.state));
        let (action_mean, action_std) = mean_std(
            samples
                .iter()
                .flat_map(|s| s.chunk.iter().map(|a| into_frame(*a, &s.state, tcp_frame))),
        );
        Stats {
            point_mean,
            point_std,
            state_mean,
            state_std,
            action_mean,
            action_std,
        }
    }
}

/// Where the policy's frame has its origin for an observation with robot `state`: the TCP's
/// position with `tcp_frame`, the robot base's otherwise.
pub fn frame_origin(state: &[f32; STATE_DIM], tcp_frame: bool) -> [f32; 3] {
    if tcp_frame {
        [state[0], state[1], state[2]]
    } else {
        [0.0; 3]
    }
}

/// An absolute action step in the policy's frame for an observation with robot `state`.
pub fn into_frame(
    action: [f32; STATE_DIM],
    state: &[f32; STATE_DIM],
    tcp_frame: bool,
) -> [f32; STATE_DIM] {
    let o = frame_origin(state, tcp_frame);
    shifted(action, [-o[0], -o[1], -o[2]])
}

/// An action step in the policy's frame back to absolute for robot `state`.
pub fn out_of_frame(
    action: [f32; STATE_DIM],
    state: &[f32; STATE_DIM],
    tcp_frame: bool,
) -> [f32; STATE_DIM] {
    shifted(action, frame_origin(state, tcp_frame))
}

/// `state` (or an action step) with its TCP position moved by `shift`.
pub fn shifted(mut state: [f32; STATE_DIM], shift: [f32; 3]) -> [f32; STATE_DIM] {
    for (v, d) in state.iter_mut().zip(shift) {
        *v += d;
    }
    state
}

/// The points of `cloud` above `crop_below_z` and their labels (all of them without a crop,
/// or when none is above it). `entities` is the label of each point (missing labels read as
/// background).
pub fn crop(
    cloud: &[[f32; 3]],
    entities: &[u8],
    crop_below_z: Option<f32>,
) -> (Vec<[f32; 3]>, Vec<u8>) {
    let label = |i: usize| entities.get(i).copied().unwrap_or(BACKGROUND);
    let all = || (cloud.to_vec(), (0..cloud.len()).map(label).collect());
    let Some(z) = crop_below_z else {
        return all();
    };
    let kept: Vec<usize> = (0..cloud.len()).filter(|&i| cloud[i][2] > z).collect();
    if kept.is_empty() {
        return all();
    }
    (
        kept.iter().map(|&i| cloud[i]).collect(),
        kept.iter().map(|&i| label(i)).collect(),
    )
}

/// The name of the robot's gripper among a task's entities.
pub const GRIPPER_ENTITY: &str = "gripper";

/// The segmentation label of a background point.
pub const BACKGROUND: u8 = 255;

/// Values per point the encoder reads: x, y, z and `entity_classes` one-hot channels.
pub fn point_width(entity_classes: usize) -> usize {
    3 + entity_classes
}

/// `count` normalised points of `cloud`, each moved by `shift` first (without replacement
/// when it has enough, with replacement otherwise), appended to `out` as x, y, z and, with
/// `entity_classes > 0`, the one-hot of its label in `entities` (an entity index beyond the
/// classes, or the background, in the last channel).
#[allow(clippy::too_many_arguments)] // one call per frame; a struct would only rename them
pub fn draw_points(
    cloud: &[[f32; 3]],
    entities: &[u8],
    entity_classes: usize,
    count: usize,
    stats: &Stats,
    shift: [f32; 3],
    rng: &mut impl Rng,
    out: &mut Vec<f32>,
) {
    let width = point_width(entity_classes);
    if cloud.is_empty() {
        out.extend(std::iter::repeat_n(0.0, width * count));
        return;
    }
    let mut push = |i: usize| {
        let p = cloud[i];
        out.extend(stats.point([p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]]));
        if entity_classes > 0 {
            let label = usize::from(entities.get(i).copied().unwrap_or(BACKGROUND));
            let channel = label.min(entity_classes - 1);
            out.extend((0..entity_classes).map(|c| if c == channel { 1.0 } else { 0.0 }));
        }
    };
    if cloud.len() >= count {
        for i in index::sample(rng, cloud.len(), count) {
            push(i);
        }
    } else {
        for _ in 0..count {
            push(rng.random_range(0..cloud.len()));
        }
    }
}
