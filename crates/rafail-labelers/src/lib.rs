//! Importance and progress labelers (METHOD.md 2.C), trained with burn from window preferences.
//!
//! Both labelers learn from the pairwise window comparisons of
//! [`rafail_annotate::Preference`] and then label every frame of an episode:
//!
//! - [`importance`]: `Imp(X) -> r in [0,1]^R`, a ResNet-style CNN over a 4-frame window stacked as
//!   12 channels, an MLP head and a sigmoid; trained with the paper's strict/tie losses; frame
//!   labels are the moving average of the scores of the windows covering each frame.
//! - [`progress`]: `Prog(I_1:T) -> p`, a per-frame CNN, a BiLSTM over the episode and an MLP
//!   predicting positive increments whose normalised cumulative sum is the (monotone, 0..1)
//!   progress; trained with the rank/same/jump losses on filtered comparisons ([`filter`]).
//! - [`levels`]: the importance scale anchored on the labelled demonstrations (the losses fix
//!   only the order).
//! - [`losses`]: the loss math and the progress construction as plain tensor functions.
//! - [`resnet`]: the residual CNN both labelers use.
//! - [`images`]: [`EpisodeImages`], resizing and per-channel normalisation.
//! - [`metrics`]: rank correlation for checking labels against ground truth.
//!
//! The device is a runtime choice ([`device`]); training enables autodiff on it internally,
//! labelling runs without autodiff.

#![warn(missing_docs)]

pub mod filter;
pub mod images;
pub mod importance;
pub mod levels;
pub mod losses;
pub mod metrics;
pub mod progress;
pub mod resnet;
mod train_util;

pub use burn::tensor::Device;
pub use images::EpisodeImages;
pub use importance::{ImportanceConfig, ImportanceLabeler, train_importance};
pub use levels::{ImportanceLevels, RelationshipLevel};
pub use metrics::spearman;
pub use progress::{ProgressConfig, ProgressLabeler, train_progress};
pub use resnet::CnnConfig;
pub use train_util::seeded_init;

/// Per-step losses of one training run (one entry per optimisation step).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LossCurve {
    /// Which model the curve belongs to (`importance`, `progress`).
    pub name: String,
    /// The total (weighted) loss per step.
    pub total: Vec<f32>,
    /// The unweighted loss components per step, by name (`strict`, `tie`; `rank`, `same`,
    /// `jump`).
    pub components: Vec<(String, Vec<f32>)>,
}

impl LossCurve {
    fn new(name: &str, components: &[&str]) -> Self {
        LossCurve {
            name: name.to_string(),
            total: Vec::new(),
            components: components
                .iter()
                .map(|c| (c.to_string(), Vec::new()))
                .collect(),
        }
    }

    fn push(&mut self, total: f32, components: &[f32]) {
        self.total.push(total);
        for ((_, values), &v) in self.components.iter_mut().zip(components) {
            values.push(v);
        }
    }
}

/// Progress report of one optimisation step, for progress bars.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrainStep {
    /// Steps done so far (1-based: the step just finished).
    pub step: usize,
    /// Steps the run will take.
    pub total_steps: usize,
    /// The total loss of the step just finished.
    pub loss: f32,
}

/// The compute device named `name`: `cpu` (burn's pure-Rust `flex` backend) or, in builds with
/// the `cuda` feature, `cuda` / `cuda:N`.
pub fn device(name: &str) -> Result<Device, String> {
    match name {
        "cpu" => Ok(Device::flex()),
        #[cfg(feature = "cuda")]
        "cuda" => Ok(Device::cuda(0)),
        #[cfg(feature = "cuda")]
        _ if name.starts_with("cuda:") => {
            let index: usize = name["cuda:".len()..].parse().map_err(|_| {
                format!("device `{name}`: expected `cuda:N` with N a GPU index (0, 1, ...)")
            })?;
            Ok(Device::cuda(index))
        }
        #[cfg(not(feature = "cuda"))]
        _ if name == "cuda" || name.starts_with("cuda:") => Err(format!(
            "device `{name}`: this build has no CUDA support; rebuild with `--features cuda` or use `cpu`"
        )),
        _ => Err(format!(
            "unknown device `{name}`; expected `cpu`{}",
            if cfg!(feature = "cuda") {
                ", `cuda` or `cuda:N`"
            } else {
                " (CUDA needs a build with `--features cuda`)"
            }
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_names() {
        assert!(device("cpu").is_ok());
        let err = device("tpu").unwrap_err();
        assert!(err.contains("unknown device `tpu`"), "{err}");
        #[cfg(not(feature = "cuda"))]
        {
            let err = device("cuda:1").unwrap_err();
            assert!(err.contains("--features cuda"), "{err}");
        }
    }

    #[test]
    fn loss_curve_push() {
        let mut c = LossCurve::new("x", &["a", "b"]);
        c.push(3.0, &[1.0, 2.0]);
        assert_eq!(c.total, vec![3.0]);
        assert_eq!(c.components[1], ("b".to_string(), vec![2.0]));
    }
}
