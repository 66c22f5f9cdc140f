//! The crate's integration tests, in one test binary: each binary links burn, and linking is
//! a large share of CI time on 2 cores.
//!
//! - `parity`: the bundle's native forward equals burn's (max abs error at most 1e-4);
//! - `pipeline`: `rafail_train::train` end to end on a small simulated store.

#[path = "train/parity.rs"]
mod parity;
#[path = "train/pipeline.rs"]
mod pipeline;
