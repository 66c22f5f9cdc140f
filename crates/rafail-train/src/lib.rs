//! RAFAIL's offline training (paper section III, METHOD.md section 2): everything the detector
//! needs, learned from successful demonstrations only, written as the runtime's model bundle.
//!
//! Modules:
//! - [`pipeline`]: `rafail train` end to end, and who sees which demonstrations;
//! - [`config`]: `train.toml`, every hyperparameter with its default;
//! - [`data`]: pair clouds and estimator features built with the runtime's own code;
//! - [`encoder`]: the DGCNN in burn, the triplet loss, BatchNorm folding and export;
//! - [`rnd`]: the FiLM-RND scorer and the estimator MLP in burn, and their export;
//! - [`fit`]: the optimisation loops (triplet mining, RND, estimator);
//! - [`replay`]: episodes through the runtime detector (calibration, parity checks);
//! - [`conformal`]: split-CP thresholds under either calibration rule (per relationship, or
//!   one for the whole detector over per-relationship scales);
//! - [`report`]: `training-report/` (loss curves, labeler quality, calibration).
//!
//! The labelers are `rafail_labelers`, the preference annotation `rafail_annotate`.

// Loops over relationship and frame indices address several parallel arrays at once (scores,
// importances, counts); index loops say that more plainly than zipped iterators.
#![allow(clippy::needless_range_loop)]

pub mod config;
pub mod conformal;
pub mod data;
pub mod encoder;
pub mod fit;
pub mod pipeline;
pub mod replay;
pub mod report;
pub mod rnd;
#[cfg(test)]
mod trainable;

pub use config::TrainConfig;
pub use pipeline::{Preferences, Stage, Trained, TrainingReport, VariantReport, train};
pub use report::write_report;
