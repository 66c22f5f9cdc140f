//! The task progress the deployed detector uses, from the bundle's auxiliary estimator, without
//! replaying the encoders: the estimator's MLP evaluated on the raw estimator features the
//! training data loader computes with the runtime's own `estimator::features`
//! (`EpisodeData::features`). The arithmetic is the runtime's (`(x - mean) * (1 / std)`, ReLU
//! hidden layers, sigmoid outputs, progress last); the summation order of the dot products may
//! differ from the engine's kernels by rounding only (the tests compare with a replay). With
//! the task's `detection.monotone_progress` it is the episode's running maximum, as in the
//! engine.

use firmware_like_runtime::bundle::{Bundle, Shapes};
use firmware_like_runtime::layout::AuxLayout;
use firmware_like_runtime::tables::TaskTable;
use rafail_train::data::EpisodeData;

/// The bundle's estimator, for progress.
#[derive(Clone, Debug, PartialEq)]
pub struct ProgressEstimator {
    layout: AuxLayout,
    params: Vec<f32>,
    /// The task's `detection.monotone_progress`: the episode's running maximum is used.
    monotone: bool,
}

impl ProgressEstimator {
    /// The estimator of `bundle` (which must be `task`'s).
    pub fn of(task: &TaskTable, bundle: &Bundle) -> Result<ProgressEstimator, String> {
        if bundle.task != task.name {
            return Err(format!(
                "the bundle is for task `{}`, not `{}`",
                bundle.task, task.name
            ));
        }
        let layout = Shapes::of(task)
            .aux_layout()
            .ok_or_else(|| format!("task `{}` has no valid estimator layout", task.name))?;
        if bundle.estimator.len() != layout.total {
            return Err(format!(
                "the bundle's estimator has {} parameters; task `{}` needs {}",
                bundle.estimator.len(),
                task.name,
                layout.total
            ));
        }
        Ok(ProgressEstimator {
            layout,
            params: bundle.estimator.clone(),
            monotone: task.detection.monotone_progress,
        })
    }

    /// Progress of every frame of `episode` (with `detection.monotone_progress`, the running
    /// maximum over the episode's frames, as the runtime conditions on it).
    pub fn progress(&self, episode: &EpisodeData) -> Vec<f32> {
        let mut progress = self.per_frame(episode);
        if self.monotone {
            let mut high = 0.0_f32;
            for p in &mut progress {
                high = high.max(*p);
                *p = high;
            }
        }
        progress
    }

    /// The estimator's progress of each frame on its own.
    fn per_frame(&self, episode: &EpisodeData) -> Vec<f32> {
        let d = self.layout.inputs;
        let w = &self.params;
        let mut x = vec![0.0_f32; d];
        let mut next = Vec::new();
        let layers = self.layout.mlp.layers();
        let last = layers.len() - 1;
        (0..episode.frames)
            .map(|f| {
                x.clear();
                x.extend(
                    episode.features[f * d..(f + 1) * d]
                        .iter()
                        .zip(&w[self.layout.mean..self.layout.mean + d])
                        .zip(&w[self.layout.std..self.layout.std + d])
                        .map(|((&v, &mean), &std)| (v - mean) * (1.0 / std)),
                );
                for (l, layer) in layers.iter().enumerate() {
                    next.clear();
                    for o in 0..layer.fan_out {
                        let row = &w[layer.weight + o * layer.fan_in..][..layer.fan_in];
                        let mut acc = w[layer.bias + o];
                        for (a, b) in row.iter().zip(&x) {
                            acc += a * b;
                        }
                        next.push(if l < last {
                            acc.max(0.0)
                        } else {
                            1.0 / (1.0 + (-acc).exp())
                        });
                    }
                    std::mem::swap(&mut x, &mut next);
                }
                *x.last().expect("progress output")
            })
            .collect()
    }
}
