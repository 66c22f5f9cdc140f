//! A trained policy: observation in, action chunk (and the heads' importance and progress, and
//! the observation embedding) out.

use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::PolicyConfig;
use crate::dataset::{
    Demonstrations, Stats, crop, draw_points, frame_origin, out_of_frame, point_width,
};
use crate::model::{PolicyNet, STATE_DIM, floats};

/// A trained policy for one task.
#[derive(Debug)]
pub struct Policy {
    /// The task it was trained on.
    pub task: String,
    /// Relationships of the task (the importance head's outputs).
    pub relationships: usize,
    /// Segmentation classes of the point encoder's one-hot (0: coordinates only).
    pub entity_classes: usize,
    /// Its configuration.
    pub config: PolicyConfig,
    /// Normalisation of points and states.
    pub stats: Stats,
    /// The network (inference device).
    pub net: PolicyNet,
    /// Where it runs.
    pub device: Device,
}

/// What the policy says about one observation.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    /// `samples` action chunks of `horizon` steps (TCP xyz, quaternion xyzw, gripper 0 or 1
    /// from the gripper head, the same in every sample).
    pub chunks: Vec<Vec<[f32; STATE_DIM]>>,
    /// Importance per relationship, in (0, 1).
    pub importance: Vec<f32>,
    /// Task progress, in (0, 1).
    pub progress: f32,
    /// The observation embedding (what the OOD baselines read).
    pub embedding: Vec<f32>,
}

/// One observation as the policy reads it.
#[derive(Clone, Copy, Debug)]
pub struct Frame<'a> {
    /// The scene points (any count; `config.points` are drawn).
    pub cloud: &'a [[f32; 3]],
    /// Each point's segmentation label (entity index in spec order, 255 background); read
    /// only by a policy with `entity_channels` (missing labels read as background).
    pub entities: &'a [u8],
    /// The robot state.
    pub state: &'a [f32; STATE_DIM],
}

impl Policy {
    /// Decides on one observation: `samples` chunks are integrated from independent noise
    /// (one to act on, several for the action-chunk entropy of ACE). `seed` fixes the point
    /// draw and the noise: the same inputs and seed give the same decision.
    pub fn decide(&self, frame: Frame<'_>, samples: usize, seed: u64) -> Decision {
        let samples = samples.max(1);
        let c = &self.config;
        let state = frame.state;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let embedding = self.embed(frame, &mut rng);
        let (importance, progress) = self.net.heads(embedding.clone());
        let width = c.horizon * STATE_DIM;
        let noise: Vec<f32> = (0..samples * width)
            .map(|_| StandardNormal.sample(&mut rng))
            .collect();
        let mut x = Tensor::<2>::from_data(TensorData::new(noise, [samples, width]), &self.device);
        let e = embedding.clone().repeat_dim(0, samples);
        let dt = 1.0 / c.integration_steps as f32;
        for k in 0..c.integration_steps {
            let t = Tensor::<2>::full([samples, 1], k as f32 * dt, &self.device);
            x = x.clone() + self.net.velocity(e.clone(), x, t) * dt;
        }
        let values = floats(x);
        let closed: Vec<f32> = floats(self.net.gripper_logits(embedding.clone()))
            .into_iter()
            .map(|logit| if logit > 0.0 { 1.0 } else { 0.0 })
            .collect();
        let chunks = values
            .chunks_exact(width)
            .map(|chunk| {
                chunk
                    .chunks_exact(STATE_DIM)
                    .zip(&closed)
                    .map(|(step, &closed)| {
                        let mut action =
                            out_of_frame(self.stats.unaction(step), state, c.tcp_frame);
                        action[STATE_DIM - 1] = closed;
                        action
                    })
                    .collect()
            })
            .collect();
        Decision {
            chunks,
            importance: floats(importance),
            progress: floats(progress)[0],
            embedding: floats(embedding),
        }
    }
}

impl Policy {
    /// The observation embedding `[1, E]` (the point draw from `rng`).
    fn embed(&self, frame: Frame<'_>, rng: &mut ChaCha8Rng) -> Tensor<2> {
        let c = &self.config;
        let width = point_width(self.entity_classes);
        let mut points = Vec::with_capacity(c.points * width);
        let (cloud, entities) = crop(frame.cloud, frame.entities, c.crop_below_z);
        let origin = frame_origin(frame.state, c.tcp_frame);
        let to_frame = [-origin[0], -origin[1], -origin[2]];
        draw_points(
            &cloud,
            &entities,
            self.entity_classes,
            c.points,
            &self.stats,
            to_frame,
            rng,
            &mut points,
        );
        let points =
            Tensor::<3>::from_data(TensorData::new(points, [1, c.points, width]), &self.device);
        let s = self.stats.state_input(frame.state, c.state_position);
        let s = Tensor::<2>::from_data(TensorData::new(s.to_vec(), [1, STATE_DIM]), &self.device);
        self.net.embed(points, s)
    }

    /// What the heads say about one observation, without sampling a chunk: `decide`'s
    /// importance, progress and embedding for the same inputs and seed, at a fraction of the
    /// cost (what a rollout records at every frame).
    pub fn observe(&self, frame: Frame<'_>, seed: u64) -> Observed {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let embedding = self.embed(frame, &mut rng);
        let (importance, progress) = self.net.heads(embedding.clone());
        Observed {
            importance: floats(importance),
            progress: floats(progress)[0],
            embedding: floats(embedding),
        }
    }
}

/// The element-wise mean of sampled chunks: positions averaged, quaternions averaged on one
/// hemisphere and normalised, the gripper command of the first (the gripper head's, the same
/// in every sample).
pub fn mean_chunk(chunks: &[Vec<[f32; STATE_DIM]>]) -> Vec<[f32; STATE_DIM]> {
    let Some(first) = chunks.first() else {
        return Vec::new();
    };
    let n = chunks.len() as f32;
    (0..first.len())
        .map(|k| {
            let mut step = [0.0; STATE_DIM];
            for chunk in chunks {
                let aligned = on_hemisphere(chunk[k], &first[k]);
                for (sum, v) in step.iter_mut().zip(aligned) {
                    *sum += v / n;
                }
            }
            normalise_quaternion(&mut step);
            step[STATE_DIM - 1] = first[k][STATE_DIM - 1];
            step
        })
        .collect()
}

/// `step` with its quaternion negated when that brings it nearer `reference`'s.
fn on_hemisphere(mut step: [f32; STATE_DIM], reference: &[f32; STATE_DIM]) -> [f32; STATE_DIM] {
    if (3..7).map(|i| step[i] * reference[i]).sum::<f32>() < 0.0 {
        step[3..7].iter_mut().for_each(|v| *v = -*v);
    }
    step
}

fn normalise_quaternion(step: &mut [f32; STATE_DIM]) {
    let norm = step[3..7].iter().map(|v| v * v).sum::<f32>().sqrt();
    if norm > 1e-6 {
        step[3..7].iter_mut().for_each(|v| *v /= norm);
    }
}

/// `chunk`'s first steps blended with `planned`, what the previous chunk had for the same
/// instants: step k takes `(k + 1) / (n + 1)` of the new chunk and the rest of the old plan
/// (n = the overlap), so the hand-over from one chunk to the next is continuous. The gripper
/// command stays the new chunk's.
pub fn blend_with_plan(planned: &[[f32; STATE_DIM]], chunk: &mut [[f32; STATE_DIM]]) {
    let n = planned.len().min(chunk.len());
    for k in 0..n {
        let w = (k + 1) as f32 / (n + 1) as f32;
        let old = on_hemisphere(planned[k], &chunk[k]);
        for i in 0..STATE_DIM - 1 {
            chunk[k][i] = (1.0 - w) * old[i] + w * chunk[k][i];
        }
        normalise_quaternion(&mut chunk[k]);
    }
}

/// A policy in the loop for one episode: at each decision the mean of `act_samples` sampled
/// chunks, blended with the previous chunk's plan (`blend_chunks`), of which the caller
/// executes `execute` steps before asking again.
#[derive(Debug)]
pub struct Executor {
    /// The policy.
    pub policy: Policy,
    /// The steps of the last chunk not executed (what it planned beyond `execute`).
    planned: Vec<[f32; STATE_DIM]>,
}

impl Executor {
    /// An executor at the start of an episode (nothing planned yet).
    pub fn new(policy: Policy) -> Executor {
        Executor {
            policy,
            planned: Vec::new(),
        }
    }

    /// The chunk to execute at this observation, and the decision it came from (its sampled
    /// chunks, heads and embedding). `seed` as for [`Policy::decide`].
    pub fn next_chunk(&mut self, frame: Frame<'_>, seed: u64) -> (Vec<[f32; STATE_DIM]>, Decision) {
        let c = &self.policy.config;
        let decision = self.policy.decide(frame, c.act_samples, seed);
        let mut chunk = mean_chunk(&decision.chunks);
        if c.blend_chunks {
            blend_with_plan(&self.planned, &mut chunk);
        }
        self.planned = chunk.get(c.execute..).unwrap_or_default().to_vec();
        (chunk, decision)
    }
}

/// The heads' outputs and the embedding of one observation ([`Policy::observe`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Observed {
    /// Importance per relationship, in (0, 1).
    pub importance: Vec<f32>,
    /// Task progress, in (0, 1).
    pub progress: f32,
    /// The observation embedding.
    pub embedding: Vec<f32>,
}

/// Root-mean-square distance (metres) between the TCP positions of a chunk the policy samples
/// and the demonstrated chunk, over every `every`-th frame of `demos` (seeded by the frame
/// index): how well it reproduces what it was shown, open loop.
pub fn chunk_rmse(policy: &Policy, demos: &Demonstrations, every: usize) -> f32 {
    let (mut total, mut n) = (0.0_f64, 0_usize);
    for (i, s) in demos.samples.iter().enumerate().step_by(every.max(1)) {
        let frame = Frame {
            cloud: &s.points,
            entities: &s.entities,
            state: &s.state,
        };
        let decision = policy.decide(frame, 1, i as u64);
        for (a, b) in decision.chunks[0].iter().zip(&s.chunk) {
            total += (0..3).map(|k| f64::from(a[k] - b[k]).powi(2)).sum::<f64>();
            n += 1;
        }
    }
    (total / n.max(1) as f64).sqrt() as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(x: f32, q: [f32; 4], gripper: f32) -> [f32; STATE_DIM] {
        [x, 0.0, 0.0, q[0], q[1], q[2], q[3], gripper]
    }

    #[test]
    fn the_mean_chunk_averages_positions_and_rotations_on_one_hemisphere() {
        let q = [0.0, 0.0, 0.6, 0.8];
        let a = vec![step(0.0, q, 1.0), step(1.0, q, 1.0)];
        assert_eq!(mean_chunk(&[a.clone(), a.clone()]), a);
        // The same rotation written with the opposite sign does not cancel out.
        let b = vec![step(2.0, q.map(|v| -v), 0.0), step(3.0, q.map(|v| -v), 0.0)];
        let mean = mean_chunk(&[a, b]);
        for (k, m) in mean.iter().enumerate() {
            assert!((m[0] - (1.0 + k as f32)).abs() < 1e-6);
            assert!(
                (m[5] - 0.6).abs() < 1e-6 && (m[6] - 0.8).abs() < 1e-6,
                "{m:?}"
            );
            assert_eq!(m[7], 1.0, "the first sample's gripper command");
        }
        assert!(mean_chunk(&[]).is_empty());
    }

    #[test]
    fn blending_moves_from_the_old_plan_to_the_new_chunk() {
        let q = [0.0, 0.0, 0.0, 1.0];
        let planned = vec![step(0.0, q, 0.0); 3];
        let mut chunk = vec![step(4.0, q, 1.0); 5];
        blend_with_plan(&planned, &mut chunk);
        let xs: Vec<f32> = chunk.iter().map(|s| s[0]).collect();
        assert_eq!(xs, vec![1.0, 2.0, 3.0, 4.0, 4.0]);
        assert!(chunk.iter().all(|s| s[7] == 1.0 && s[6] == 1.0));
        let mut alone = vec![step(4.0, q, 1.0); 2];
        blend_with_plan(&[], &mut alone);
        assert_eq!(alone, vec![step(4.0, q, 1.0); 2]);
    }
}
