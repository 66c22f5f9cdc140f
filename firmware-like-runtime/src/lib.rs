//! The runtime core of RAFAIL: what runs on the edge computer beside the robot.
//!
//! `no_std` without `alloc`. Everything here is sized at compile time: the task tables that the
//! root crate's `build.rs` generates from `task-specs/` are `static` values of the types in
//! [`tables`], and the capacities they declare stay inside the hard [`limits`] of this engine.
//!
//! - [`limits`]: the largest budget the engine accepts (checked by the spec compiler and again,
//!   at compile time, by [`tables::TaskTable::validate`]).
//! - [`tables`]: entity, relationship, budget and detection tables of one compiled task.
#![no_std]
#![warn(missing_docs)]

pub mod limits;
pub mod tables;
