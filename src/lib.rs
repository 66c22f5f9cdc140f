//! RAFAIL: relationship-aware failure detection for robot manipulation.
//!
//! This crate is what a task-specific build links: the static tables of the tasks compiled from
//! `task-specs/` by `build.rs` (one module per task, e.g. [`pickplace`] when it is built), the
//! list [`TASKS`], and the capacities over all of them in [`compiled`]. The engine types come
//! from [`runtime`] (`firmware-like-runtime`). `no_std`, no allocation.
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
