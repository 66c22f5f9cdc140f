//! The runtime core of RAFAIL: what runs on the edge computer beside the robot.
//!
//! `no_std` without `alloc`. Everything here is sized at compile time: the task tables that the
//! root crate's `build.rs` generates from `task-specs/` are `static` values of the types in
//! [`tables`], their capacities stay inside the hard [`limits`] of this engine, and the same
//! build instantiates the generic [`engine::Detector`] once per task with those capacities
//! (`rafail::<task>::Detector`). After start-up no tick allocates.
//!
//! Modules, each owning one part of METHOD.md section 1:
//!
//! - [`tables`], [`limits`]: the compiled task tables and the engine's hard limits.
//! - [`observation`]: the per-tick input and how bad values in it are treated.
//! - [`pair`]: points grouped by entity, deterministic sampling, pair clouds.
//! - [`encoder`]: the DGCNN relationship encoder (the exact EdgeConv decomposition is derived
//!   in its docs); [`kernels`]: its matrix product, neighbour selection and instruction-set
//!   dispatch.
//! - [`rnd`]: the per-relationship FiLM-conditioned RND scorer; [`estimator`]: the auxiliary
//!   importance/progress estimator; [`decision`]: gate, attribution, latch.
//! - [`networks`]: the seam to external network backends (onnxruntime) that keep the
//!   engine's per-tick logic.
//! - [`report`]: the per-tick report (postcard-encodable without allocation).
//! - [`engine`]: the detector that ties them together.
//! - [`layout`]: parameter counts and orders; [`bundle`]: the versioned model-bundle file and
//!   its loader.
//! - [`clock`], [`schedule`]: clocks, the fixed-rate loop, deadline accounting, overrun policy;
//!   [`cost`]: the operations and weight bytes of a tick, from the budget alone;
//!   [`yardstick`]: a plain matrix product on the encoder's tiles, the benches' throughput
//!   yardstick.
//! - [`hash`]: FNV-1a 64 (spec hashes, store fingerprints, cache keys).
//! - [`prng`]: the small deterministic generator behind sampling and random test bundles;
//!   [`synthetic`]: synthetic observations for tests, benches and smoke runs.
//! - `reference` (`std`): naive implementations the fast paths are tested against;
//!   `workers` (`std`): a fixed pool of threads sharing each tick's relationships.
//!
//! Feature `std` adds the owned `bundle::Bundle` (writer, reader, seeded random bundles), `files`
//! (files written complete or not at all),
//! boxed constructors, the monotonic `clock::StdClock` and `reference`. Without it the crate
//! uses neither `std` nor `alloc`.
#![no_std]
#![warn(missing_docs)]

#[cfg(feature = "std")]
extern crate std;

pub mod bundle;
pub mod clock;
pub mod cost;
pub mod decision;
pub mod encoder;
pub mod engine;
pub mod estimator;
#[cfg(feature = "std")]
pub mod files;
pub mod hash;
pub mod kernels;
pub mod layout;
pub mod limits;
pub mod networks;
pub mod observation;
pub mod pair;
pub(crate) mod plan;
pub mod prng;
#[cfg(feature = "std")]
pub mod reference;
pub mod report;
pub mod rnd;
pub mod schedule;
pub(crate) mod serde_array;
pub mod synthetic;
pub mod tables;
#[cfg(feature = "std")]
pub mod workers;
pub mod yardstick;

pub use bundle::BundleError;
pub use clock::{Clock, MockClock};
pub use engine::{Detector, InitError};
pub use kernels::SimdLevel;
pub use networks::{InferenceError, Networks};
pub use observation::{EePose, Observation, ObservedPoint};
pub use plan::ValueDefect;
pub use report::{Alarm, RelationshipReport, TickReport, TickStatus};
pub use schedule::{DeadlineStats, Engine, Runner, Schedule, Slot};
