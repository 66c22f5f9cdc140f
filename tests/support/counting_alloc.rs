//! A counting global allocator for the zero-allocation tests, shared by the test binaries that
//! need one (`#[path]`-included: `tests/runtime_alloc.rs`, `crates/rafail-node/tests/node.rs`).
//!
//! Only threads that switched counting on are counted (the test harness and other threads may
//! allocate freely), or, with [`counted_on_every_thread`], every thread of the process (for
//! code that runs on worker threads; use it in a test binary with a single test); every call is
//! forwarded to the system allocator unchanged.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

/// Counting on every thread ([`counted_on_every_thread`]).
static EVERY_THREAD: AtomicBool = AtomicBool::new(false);
static EVERY_THREAD_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

fn note() {
    if EVERY_THREAD.load(Ordering::SeqCst) {
        EVERY_THREAD_ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
    }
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

/// Runs `f` with this thread's allocations counted; returns its result and the count.
#[allow(dead_code)] // not every including test binary needs it
pub fn counted<R>(f: impl FnOnce() -> R) -> (R, u64) {
    start_counting();
    let out = f();
    (out, stop_counting())
}

/// Runs `f` with the allocations of every thread of the process counted; returns its result
/// and the count.
#[allow(dead_code)] // not every including test binary needs it
pub fn counted_on_every_thread<R>(f: impl FnOnce() -> R) -> (R, u64) {
    EVERY_THREAD_ALLOCATIONS.store(0, Ordering::SeqCst);
    EVERY_THREAD.store(true, Ordering::SeqCst);
    let out = f();
    EVERY_THREAD.store(false, Ordering::SeqCst);
    (out, EVERY_THREAD_ALLOCATIONS.load(Ordering::SeqCst))
}
