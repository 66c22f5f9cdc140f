//! The simulated benchmark: RAFAIL's three tasks in a rapier3d physics scene seen by a
//! ray-cast depth camera, written as episode stores.
//!
//! - [`scenario`]: every variation parameter (TOML).
//! - [`world`]: bodies, colliders, the gripper and the grasp model.
//! - [`camera`]: depth rendering, noise, segmentation, RGB, point-cloud sampling.
//! - [`episode`]: the scripted controller, induced variations, ground truth and outcomes.
//! - [`generate`]: demonstrations and rollouts of a task, in parallel, into a store.

pub mod camera;
pub mod episode;
pub mod generate;
pub mod scenario;
pub mod world;
