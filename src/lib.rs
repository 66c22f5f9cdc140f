//! RAFAIL: relationship-aware failure detection for robot manipulation.
//!
//! This crate is what a task-specific build links: the static tables of the tasks compiled from
//! `task-specs/` by `build.rs` (one module per task, e.g. [`pickplace`] when it is built), the
//! list [`TASKS`], and the capacities over all of them in [`compiled`]. `no_std`, no allocation.
//!
//! Each task module also instantiates the generic engine of [`runtime`]
//! (`firmware-like-runtime`) with the task's compile-time capacities: `<task>::Detector` (the
//! complete per-tick detector), `<task>::Encoder`, `<task>::Observation` and
//! `<task>::TickReport`, plus the parameter counts `ENCODER_PARAMS`, `RND_PARAMS` and
//! `AUX_PARAMS` that size its storage. [`with_task!`] dispatches on a task name at run time:
//!
//! ```ignore
//! rafail::with_task!(name, t => {
//!     let mut detector = t::Detector::boxed(&t::TASK)?;   // std; or Detector::init in place
//!     detector.load(&bundle_bytes)?;
//!     let mut runner = rafail::runtime::Runner::for_task(clock, &t::TASK);
//!     let report: &t::TickReport = runner.tick(&mut *detector, Some(&observation));
//! }, _ => return Err(unknown_task(name)))
//! ```
//!
//! Which tasks are built is chosen when compiling: `RAFAIL_TASKS=pickplace,pouring` keeps those
//! (default: every spec), `RAFAIL_SPEC_DIR=DIR` reads specs from another directory. Each built
//! task also sets `--cfg rafail_task_<name>`.
#![no_std]
#![warn(missing_docs)]

pub use firmware_like_runtime as runtime;
pub use runtime::tables::TaskTable;

include!(concat!(env!("OUT_DIR"), "/tasks.rs"));

/// The compiled task called `name`.
pub fn task(name: &str) -> Option<&'static TaskTable> {
    TASKS.iter().copied().find(|task| task.name == name)
}
