//! The crate's integration tests, in one test binary: each binary links burn and instantiates
//! its training loops, and compiling and linking them is a large share of CI time on 2 cores.
//!
//! - `api`: seeded reproducibility, input checks, configuration parsing;
//! - `train_sim`: both labelers trained on a small simulated store;
//! - `devstore`: a manual benchmark on an existing store (ignored by default).

#[path = "labelers/api.rs"]
mod api;
#[path = "labelers/common.rs"]
mod common;
#[path = "labelers/devstore.rs"]
mod devstore;
#[path = "labelers/train_sim.rs"]
mod train_sim;
