//! The deployment node end to end, loopback only (`tcp/127.0.0.1:<free port>`, multicast
//! scouting off, a robot name of its own per test, so tests never see each other):
//!
//! - `equivalence`: an episode replayed through the node gives `rafail run`'s verdict, alarm
//!   step and, observation by observation, the same scores and decisions;
//! - `faults`: every fault the node survives, each counted in its reports: malformed and
//!   truncated payloads, a wrong schema version, another task, duplicate and out-of-order
//!   sequence numbers, an old episode, a publisher that stops, a burst faster than the loop,
//!   the router going away and coming back;
//! - `soak`: 3,000 ticks at an accelerated rate, with episodes and alarms, counting the loop
//!   thread's heap allocations (none) and checking that no latch is ever lost;
//! - `wire_fuzz`: every wire decoder on 100,000 valid and 100,000 mutated messages each (no
//!   panic, valid ones round-trip);
//! - `python`: the Python alarm monitor (`examples/zenoh/alarms.py`) against a node;
//! - `record`: MCAP recordings written and read back bit for bit, hostile files refused, a
//!   node's recording read by Foxglove's Python `mcap` library and replayed to the same alarm;
//! - `security`: a node under mutual TLS takes observations and control only from the policy's
//!   certificate, reports only to the policy and monitors; sessions without a certificate of
//!   the network's CA get no link at all.
//!
//! One test binary for the crate (link time on a 2-core CI). Its global allocator counts the
//! allocations of threads that switched counting on (the loop thread, through the node's
//! `LoopProbe`); every other thread is not counted.

#[path = "node/common.rs"]
mod common;
#[path = "../../../tests/support/counting_alloc.rs"]
mod counting_alloc;
#[path = "node/equivalence.rs"]
mod equivalence;
#[path = "node/faults.rs"]
mod faults;
#[path = "node/python.rs"]
mod python;
#[path = "node/record.rs"]
mod record;
#[path = "node/security.rs"]
mod security;
#[path = "node/soak.rs"]
mod soak;
#[path = "node/wire_fuzz.rs"]
mod wire_fuzz;

pub use counting_alloc::{start_counting, stop_counting};

#[test]
fn the_counter_counts() {
    start_counting();
    let v = std::hint::black_box(vec![1_u8; 100]);
    let n = stop_counting();
    drop(v);
    assert!(n >= 1);
}
