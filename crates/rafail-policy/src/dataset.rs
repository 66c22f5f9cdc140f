//! The training frames: every frame of every demonstration with its scene cloud, robot state,
//! the action chunk that followed it (the next `horizon` states, the last one repeated past the
//! episode's end) and its importance and progress labels; the normalisation statistics.

use rafail_data::EpisodeStore;
use rand::Rng;
use rand::seq::index;
use serde::{Deserialize, Serialize};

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

    /// A state back from its normalised values.
    pub fn unstate(&self, s: &[f32]) -> [f32; STATE_DIM] {
        std::array::from_fn(|i| s[i] * self.state_std[i] + self.state_mean[i])
    }

    /// Whether every value is finite and every deviation positive.
    pub fn is_valid(&self) -> bool {
        let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
        finite(&self.point_mean)
            && finite(&self.state_mean)
            && self
                .point_std
                .iter()
                .chain(&self.state_std)
                .all(|&s| s.is_finite() && s > 0.0)
    }
}

/// One demonstration frame.
#[derive(Clone, Debug)]
pub struct Sample {
    /// The scene cloud (all of the frame's points, entities and background).
    pub points: Vec<[f32; 3]>,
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
    /// Normalisation of points and states.
    pub stats: Stats,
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
        horizon: usize,
        crop_below_z: Option<f32>,
    ) -> Result<Demonstrations, String> {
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
            let (points, _) = store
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
                samples.push(Sample {
                    points: crop(&points[t * per_frame..(t + 1) * per_frame], crop_below_z)
                        .into_owned(),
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
        let stats = Self::stats(&samples);
        Ok(Demonstrations {
            relationships: relationships.unwrap_or(0),
            samples,
            stats,
            episodes,
        })
    }

    fn stats(samples: &[Sample]) -> Stats {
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
        let (point_mean, point_std) =
            mean_std(samples.iter().flat_map(|s| s.points.iter().copied()));
        let (state_mean, state_std) = mean_std(
            samples
                .iter()
                .flat_map(|s| std::iter::once(s.state).chain(s.chunk.iter().copied())),
        );
        Stats {
            point_mean,
            point_std,
            state_mean,
            state_std,
        }
    }
}

/// The points of `cloud` above `crop_below_z` (all of them without a crop, or when none is
/// above it).
pub fn crop(cloud: &[[f32; 3]], crop_below_z: Option<f32>) -> std::borrow::Cow<'_, [[f32; 3]]> {
    match crop_below_z {
        Some(z) => {
            let kept: Vec<[f32; 3]> = cloud.iter().copied().filter(|p| p[2] > z).collect();
            if kept.is_empty() {
                std::borrow::Cow::Borrowed(cloud)
            } else {
                std::borrow::Cow::Owned(kept)
            }
        }
        None => std::borrow::Cow::Borrowed(cloud),
    }
}

/// `count` normalised points of `cloud` (without replacement when it has enough, with
/// replacement otherwise), appended to `out` as x, y, z.
pub fn draw_points(
    cloud: &[[f32; 3]],
    count: usize,
    stats: &Stats,
    rng: &mut impl Rng,
    out: &mut Vec<f32>,
) {
    if cloud.is_empty() {
        out.extend(std::iter::repeat_n(0.0, 3 * count));
        return;
    }
    let mut push = |i: usize| out.extend(stats.point(cloud[i]));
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
