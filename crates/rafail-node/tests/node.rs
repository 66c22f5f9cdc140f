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
//! - `python`: the Python alarm monitor (`examples/zenoh/alarms.py`) against a node.
//!
//! One test binary for the crate (link time on a 2-core CI). Its global allocator counts the
//! allocations of threads that switched counting on (the loop thread, through the node's
//! `LoopProbe`); every other thread is not counted.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

#[path = "node/common.rs"]
mod common;
#[path = "node/equivalence.rs"]
mod equivalence;
#[path = "node/faults.rs"]
mod faults;
#[path = "node/python.rs"]
mod python;
#[path = "node/soak.rs"]
mod soak;

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

fn note() {
    // `try_with`: the thread-locals may already be gone while a thread shuts down.
    let _ = COUNTING.try_with(|counting| {
        if counting.get() {
            let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
        }
    });
}

// SAFETY: forwards every call to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Starts counting this thread's allocations from zero.
pub fn start_counting() {
    ALLOCATIONS.with(|n| n.set(0));
    COUNTING.with(|c| c.set(true));
}

/// Stops counting; returns this thread's allocations since [`start_counting`].
pub fn stop_counting() -> u64 {
    COUNTING.with(|c| c.set(false));
    ALLOCATIONS.with(Cell::get)
}

#[test]
fn the_counter_counts() {
    start_counting();
    let v = std::hint::black_box(vec![1_u8; 100]);
    let n = stop_counting();
    drop(v);
    assert!(n >= 1);
}
