//! The seam between the detector's per-tick logic and the networks that compute its numbers.
//!
//! [`Detector::evaluate`](crate::engine::Detector::evaluate) runs the bundle's networks on the
//! engine's own no-allocation kernels. [`Detector::evaluate_with`](crate::engine::Detector::evaluate_with)
//! hands the three network calls of a tick to another implementation of [`Networks`] (the
//! onnxruntime backend of `rafail-ort`, say) while everything else stays the engine's: input
//! validation, sampling, pair clouds, the estimator's features, gating, attribution and the
//! latch. Both paths therefore make the same decisions whenever the networks agree.

use crate::layout::PAIR_FEATURES;

/// A failed network call of an external backend. The tick is reported
/// [`TickStatus::InferenceFailed`](crate::report::TickStatus::InferenceFailed); the latched
/// alarm is kept.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct InferenceError {
    /// Which call failed.
    pub network: Network,
    /// The relationship, for [`Network::Rnd`].
    pub relationship: u8,
}

/// The three networks of a tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Network {
    /// The DGCNN relationship encoder.
    Encoder,
    /// A relationship's FiLM-RND scorer.
    Rnd,
    /// The auxiliary importance and progress estimator.
    Estimator,
}

impl core::fmt::Display for InferenceError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self.network {
            Network::Encoder => f.write_str("encoder inference failed"),
            Network::Rnd => write!(
                f,
                "RND inference failed (relationship {})",
                self.relationship
            ),
            Network::Estimator => f.write_str("estimator inference failed"),
        }
    }
}

/// The network calls of one tick, in the engine's order: per observed relationship in spec
/// order `encode` then `score`; `estimate` before them when the policy did not supply
/// importance or progress.
pub trait Networks {
    /// Writes the L2-normalised latent of `cloud` (`P` points of `[xyz, one-hot a, one-hot b]`)
    /// into `latent` (the task's latent size).
    fn encode(
        &mut self,
        cloud: &[[f32; PAIR_FEATURES]],
        latent: &mut [f32],
    ) -> Result<(), InferenceError>;

    /// The RND score of `latent` at `progress` for relationship `relationship` (spec order).
    fn score(
        &mut self,
        relationship: usize,
        latent: &[f32],
        progress: f32,
    ) -> Result<f32, InferenceError>;

    /// From the raw estimator features (see [`crate::estimator::features`]) writes the `R`
    /// importances and then the progress into `out` (`R + 1` values in `(0, 1)`).
    fn estimate(&mut self, features: &[f32], out: &mut [f32]) -> Result<(), InferenceError>;
}

/// The type of "no external networks": [`Detector::evaluate`](crate::engine::Detector::evaluate)
/// is `evaluate_with` over an `Option` of this uninhabited type, so the native path carries no
/// dispatch.
#[derive(Debug)]
pub enum NativeOnly {}

impl Networks for NativeOnly {
    fn encode(&mut self, _: &[[f32; PAIR_FEATURES]], _: &mut [f32]) -> Result<(), InferenceError> {
        match *self {}
    }
    fn score(&mut self, _: usize, _: &[f32], _: f32) -> Result<f32, InferenceError> {
        match *self {}
    }
    fn estimate(&mut self, _: &[f32], _: &mut [f32]) -> Result<(), InferenceError> {
        match *self {}
    }
}
