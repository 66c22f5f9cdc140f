//! The crate's integration tests, in one test binary (each binary links zarrs; linking is a
//! large share of CI time on 2 cores).
//!
//! - `roundtrip`: writer -> reader round trips, byte-determinism, writer checks, the summary;
//! - `reader_errors`: every malformed store is refused with an error that says what and where;
//! - `task_binding`: mapping a store's entities onto a task spec by name;
//! - `hostile`: issue 20's hostile stores: declared sizes beyond the limits, missing chunks,
//!   flipped bits, forged chunk headers, implausible values;
//! - `render`: the frame PNG;
//! - `python_interop`: stores written by zarr-python are read here and the other way round.

#[path = "data/common.rs"]
mod common;
#[path = "data/hostile.rs"]
mod hostile;
#[path = "data/python_interop.rs"]
mod python_interop;
#[path = "data/reader_errors.rs"]
mod reader_errors;
#[path = "data/render.rs"]
mod render;
#[path = "data/roundtrip.rs"]
mod roundtrip;
#[path = "data/task_binding.rs"]
mod task_binding;
