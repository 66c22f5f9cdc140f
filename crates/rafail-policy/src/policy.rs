//! A trained policy: observation in, action chunk (and the heads' importance and progress, and
//! the observation embedding) out.

use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::PolicyConfig;
use crate::dataset::{Stats, draw_points};
use crate::model::{PolicyNet, STATE_DIM};

/// A trained policy for one task.
#[derive(Debug)]
pub struct Policy {
    /// The task it was trained on.
    pub task: String,
    /// Relationships of the task (the importance head's outputs).
    pub relationships: usize,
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
    /// `samples` action chunks of `horizon` steps (TCP xyz, quaternion xyzw, gripper).
    pub chunks: Vec<Vec<[f32; STATE_DIM]>>,
    /// Importance per relationship, in (0, 1).
    pub importance: Vec<f32>,
    /// Task progress, in (0, 1).
    pub progress: f32,
    /// The observation embedding (what the OOD baselines read).
    pub embedding: Vec<f32>,
}

fn floats<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32 tensor data")
}

impl Policy {
    /// Decides on one observation: `cloud` the scene points (any count; `config.points` are
    /// drawn), `state` the robot state; `samples` chunks are integrated from independent noise
    /// (one to act on, several for the action-chunk entropy of ACE). `seed` fixes the point
    /// draw and the noise: the same inputs and seed give the same decision.
    pub fn decide(
        &self,
        cloud: &[[f32; 3]],
        state: &[f32; STATE_DIM],
        samples: usize,
        seed: u64,
    ) -> Decision {
        let samples = samples.max(1);
        let c = &self.config;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut points = Vec::with_capacity(c.points * 3);
        draw_points(cloud, c.points, &self.stats, &mut rng, &mut points);
        let points =
            Tensor::<3>::from_data(TensorData::new(points, [1, c.points, 3]), &self.device);
        let s = self.stats.state(state);
        let s = Tensor::<2>::from_data(TensorData::new(s.to_vec(), [1, STATE_DIM]), &self.device);
        let embedding = self.net.embed(points, s);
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
        let chunks = values
            .chunks_exact(width)
            .map(|chunk| {
                chunk
                    .chunks_exact(STATE_DIM)
                    .map(|step| self.stats.unstate(step))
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
