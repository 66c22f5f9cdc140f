//! A small flow-matching point-cloud policy in the style of DP3 and ManiFlow, trained on a
//! task's demonstrations (issue 21): the learned policy whose own failures the detector is
//! judged on, with the importance and progress heads the paper's policy has.
//!
//! Input: the observation's scene cloud (`points` drawn from it, entities and background
//! alike, as a camera gives them; by default relative to the TCP's position) and the robot
//! state. Output: action chunks of `horizon` steps of TCP pose and gripper command (positions
//! in the policy's frame, returned absolute), sampled by integrating the learned velocity field
//! from noise ([`model`]), executed receding-horizon (`execute` steps per decision); importance
//! per relationship and progress from two sigmoid heads trained jointly (MSE) on the
//! demonstrations' labels.
//!
//! Modules, each owning one part:
//!
//! - [`config`]: sizes and the training budget (`policy.toml`).
//! - [`dataset`]: the training frames and the normalisation.
//! - [`model`]: the network and the flow.
//! - [`train`]: the training loop and its report.
//! - [`policy`]: a trained policy's decisions.
//! - [`file`]: the `.rfp` file.

pub mod config;
pub mod dataset;
pub mod file;
pub mod model;
pub mod policy;
pub mod train;

pub use config::PolicyConfig;
pub use dataset::Demonstrations;
pub use policy::{
    Decision, Executor, Frame, Observed, Policy, blend_with_plan, chunk_rmse, mean_chunk,
};
pub use train::{Step, TrainingReport, train};
