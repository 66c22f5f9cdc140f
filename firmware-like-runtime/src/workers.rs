//! Worker threads that share one tick's relationships (`std`).
//!
//! A [`Workers`] pool is created once, at start-up, by
//! [`Detector::start_workers`](crate::engine::Detector::start_workers): `threads - 1` OS threads,
//! each owning a copy of the detector's encoder (weights and buffers) and RND scratch, optionally
//! pinned to a core. [`Detector::evaluate_parallel`](crate::engine::Detector::evaluate_parallel)
//! then hands each tick's observed relationships out by a fixed rule (the `i`-th observed
//! relationship to lane `i % threads`; lane 0 is the calling thread) and waits for all of them
//! before any decision is taken, in spec order, on the calling thread.
//!
//! What it guarantees:
//! - **Bit-identical to one thread**: every relationship is computed by the same code on the
//!   same weights at the same instruction-set level, whichever lane runs it; only the
//!   decisions carry state between relationships, and those stay sequential.
//! - **No allocation and no thread creation per tick**: the hand-off is a mutex and two
//!   condition variables per worker (futexes on Linux), the job a borrowed closure.
//! - A worker that panics makes the tick panic on the calling thread (never a silent hang or a
//!   missing score); dropping the pool stops and joins its threads.

use std::boxed::Box;
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::vec::Vec;

use crate::engine::{Fanout, Job};
use crate::rnd::RndScratch;

/// Most threads of one pool (the calling thread included).
pub const MAX_THREADS: usize = 64;

/// Why a pool did not start.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WorkersError {
    /// `threads` was 0 or above [`MAX_THREADS`].
    Threads(usize),
    /// `pin` named fewer cores than threads.
    PinCount {
        /// Threads asked for.
        threads: usize,
        /// Cores given.
        cores: usize,
    },
    /// A worker could not be pinned to this core (absent, not allowed, or no pinning on this OS).
    Pin(usize),
    /// The operating system refused to create a thread.
    Spawn,
    /// The detector's encoder layout did not fit (cannot happen for a detector that started).
    Layout,
}

impl core::fmt::Display for WorkersError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            WorkersError::Threads(n) => write!(f, "{n} threads: must be 1 to {MAX_THREADS}"),
            WorkersError::PinCount { threads, cores } => {
                write!(f, "{threads} threads but {cores} cores to pin them to")
            }
            WorkersError::Pin(core) => write!(f, "cannot pin a thread to core {core}"),
            WorkersError::Spawn => f.write_str("the operating system refused a worker thread"),
            WorkersError::Layout => f.write_str("the encoder layout does not fit a worker"),
        }
    }
}

impl std::error::Error for WorkersError {}

/// A posted job: the closure with its lifetime erased, and which items this lane takes.
struct Posted<Enc: 'static> {
    job: *const Job<'static, Enc>,
    count: usize,
    lane: usize,
    lanes: usize,
}

// SAFETY: the pointer is to a `Sync` closure, and it is only dereferenced while the posting
// thread is blocked in `Workers::run`, which outlives every use (see there).
unsafe impl<Enc> Send for Posted<Enc> {}

/// A worker's state, behind its mutex.
struct Slot<Enc: 'static> {
    encoder: Box<Enc>,
    scratch: Box<RndScratch>,
    posted: Option<Posted<Enc>>,
    /// Jobs posted and finished so far (the worker is idle when they are equal).
    generation: u64,
    finished: u64,
    panicked: bool,
    quit: bool,
}

struct Shared<Enc: 'static> {
    slot: Mutex<Slot<Enc>>,
    /// The worker waits here for a job or `quit`.
    wake: Condvar,
    /// The caller waits here for `finished == generation`.
    done: Condvar,
}

impl<Enc> Shared<Enc> {
    fn lock(&self) -> MutexGuard<'_, Slot<Enc>> {
        // A panic is caught inside the worker and reported, so poisoning carries no extra news.
        self.slot.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

/// One worker: its shared slot and its thread (taken when joined).
struct Lane<Enc: 'static> {
    shared: Arc<Shared<Enc>>,
    thread: Option<JoinHandle<()>>,
}

/// A fixed set of worker threads for one detector; see the module docs.
pub struct Workers<Enc: Send + 'static> {
    lanes: Vec<Lane<Enc>>,
    /// The detector model version (weights, level) the lanes' encoders hold.
    version: u64,
}

impl<Enc: Send + 'static> core::fmt::Debug for Workers<Enc> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Workers")
            .field("threads", &self.threads())
            .field("version", &self.version)
            .finish()
    }
}

impl<Enc: Send + 'static> Workers<Enc> {
    /// Starts `threads - 1` workers, each with an encoder from `make`, the first pinned to
    /// `pin[1]` and so on (`pin[0]` is for the calling thread: see [`pin_current_thread`]).
    pub(crate) fn start(
        threads: usize,
        pin: Option<&[usize]>,
        version: u64,
        mut make: impl FnMut() -> Option<Box<Enc>>,
    ) -> Result<Self, WorkersError> {
        if !(1..=MAX_THREADS).contains(&threads) {
            return Err(WorkersError::Threads(threads));
        }
        if let Some(cores) = pin
            && cores.len() < threads
        {
            return Err(WorkersError::PinCount {
                threads,
                cores: cores.len(),
            });
        }
        let mut workers = Workers {
            lanes: Vec::with_capacity(threads - 1),
            version,
        };
        for lane in 1..threads {
            let shared = Arc::new(Shared {
                slot: Mutex::new(Slot {
                    encoder: make().ok_or(WorkersError::Layout)?,
                    scratch: Box::new(RndScratch::new()),
                    posted: None,
                    generation: 0,
                    finished: 0,
                    panicked: false,
                    quit: false,
                }),
                wake: Condvar::new(),
                done: Condvar::new(),
            });
            let core = pin.map(|cores| cores[lane]);
            let (started, ready) = std::sync::mpsc::sync_channel(1);
            let worker = Arc::clone(&shared);
            let handle = std::thread::Builder::new()
                .name(std::format!("rafail-worker-{lane}"))
                .spawn(move || {
                    let pinned = core.is_none_or(pin_current_thread);
                    let _ = started.send(pinned);
                    if pinned {
                        serve(&worker);
                    }
                })
                .map_err(|_| WorkersError::Spawn)?;
            workers.lanes.push(Lane {
                shared,
                thread: Some(handle),
            });
            if ready.recv() != Ok(true) {
                return Err(WorkersError::Pin(core.unwrap_or(0)));
            }
        }
        Ok(workers)
    }

    /// Threads of the pool, the calling thread included.
    pub fn threads(&self) -> usize {
        self.lanes.len() + 1
    }

    /// Brings every worker's encoder to model `version` with `copy` (after a bundle load or a
    /// level change of the detector); nothing when it is there already. Workers are idle here.
    pub(crate) fn sync(&mut self, version: u64, copy: impl Fn(&mut Enc)) {
        if self.version == version {
            return;
        }
        for lane in &self.lanes {
            copy(&mut lane.shared.lock().encoder);
        }
        self.version = version;
    }
}

impl<Enc: Send + 'static> Fanout<Enc> for Workers<Enc> {
    fn run(&mut self, main: &mut Enc, scratch: &mut RndScratch, count: usize, job: &Job<'_, Enc>) {
        let lanes = self.threads();
        // SAFETY: only the lifetime is erased. Every worker that receives the pointer has
        // finished with it (`finished == generation`, checked below under its mutex) before
        // this function returns, so the closure outlives every call through it.
        let erased: *const Job<'static, Enc> = unsafe { core::mem::transmute(job) };
        for (index, lane) in self.lanes.iter().enumerate() {
            let mut slot = lane.shared.lock();
            slot.posted = Some(Posted {
                job: erased,
                count,
                lane: index + 1,
                lanes,
            });
            slot.generation += 1;
            lane.shared.wake.notify_one();
        }
        // The workers must be done with `job` before this frame can unwind: a panic of this
        // lane's share is resumed only after them.
        let own = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            for i in (0..count).step_by(lanes) {
                job(main, scratch, i);
            }
        }));
        let mut panicked = false;
        for lane in &self.lanes {
            let mut slot = lane.shared.lock();
            while slot.finished != slot.generation {
                slot = lane
                    .shared
                    .done
                    .wait(slot)
                    .unwrap_or_else(PoisonError::into_inner);
            }
            panicked |= core::mem::take(&mut slot.panicked);
        }
        if let Err(payload) = own {
            std::panic::resume_unwind(payload);
        }
        assert!(!panicked, "a rafail worker thread panicked during a tick");
    }
}

/// A worker's loop: wait for a job, run its items, report, until `quit`.
fn serve<Enc>(shared: &Shared<Enc>) {
    let mut slot = shared.lock();
    loop {
        while slot.posted.is_none() && !slot.quit {
            slot = shared
                .wake
                .wait(slot)
                .unwrap_or_else(PoisonError::into_inner);
        }
        if slot.quit {
            return;
        }
        if let Some(Posted {
            job,
            count,
            lane,
            lanes,
        }) = slot.posted.take()
        {
            let state = &mut *slot;
            let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                // SAFETY: the poster is blocked in `Workers::run` until `finished` catches up
                // with `generation`, which happens below, after the last call.
                let job = unsafe { &*job };
                for i in (lane..count).step_by(lanes) {
                    job(&mut state.encoder, &mut state.scratch, i);
                }
            }));
            state.panicked |= outcome.is_err();
            state.finished = state.generation;
            shared.done.notify_one();
        }
    }
}

impl<Enc: Send + 'static> Drop for Workers<Enc> {
    fn drop(&mut self) {
        for lane in &self.lanes {
            lane.shared.lock().quit = true;
            lane.shared.wake.notify_one();
        }
        for lane in &mut self.lanes {
            if let Some(thread) = lane.thread.take() {
                let _ = thread.join();
            }
        }
    }
}

/// Pins the calling thread to `core`; `false` when that is not possible (no such core, not
/// allowed, or an OS without thread affinity here).
pub fn pin_current_thread(core: usize) -> bool {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: `cpu_set_t` is plain bits (all-zero is the empty set); `CPU_SET` only writes
        // inside it for `core < CPU_SETSIZE` (checked); `sched_setaffinity(0, ..)` reads the
        // set and changes only the calling thread.
        unsafe {
            if core >= libc::CPU_SETSIZE as usize {
                return false;
            }
            let mut set: libc::cpu_set_t = core::mem::zeroed();
            libc::CPU_SET(core, &mut set);
            libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set) == 0
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = core;
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::sync::atomic::{AtomicU32, Ordering};

    fn pool(threads: usize) -> Workers<u64> {
        Workers::start(threads, None, 0, || Some(Box::new(0))).unwrap()
    }

    #[test]
    fn every_item_runs_once_on_its_lane() {
        for threads in 1..=4 {
            let mut workers = pool(threads);
            let done: [AtomicU32; 11] = core::array::from_fn(|_| AtomicU32::new(0));
            let (mut main, mut scratch) = (0_u64, RndScratch::new());
            for _ in 0..3 {
                workers.run(&mut main, &mut scratch, done.len(), &|lane_items, _, i| {
                    *lane_items += 1;
                    done[i].fetch_add(1, Ordering::Relaxed);
                });
            }
            assert!(
                done.iter().all(|n| n.load(Ordering::Relaxed) == 3),
                "{threads}"
            );
            // Lane 0 (this thread) took items 0, threads, 2 threads, ...
            assert_eq!(main, 3 * done.len().div_ceil(threads) as u64, "{threads}");
        }
    }

    #[test]
    fn a_panicking_worker_fails_the_tick_and_the_pool_goes_on() {
        let mut workers = pool(3);
        let (mut main, mut scratch) = (0_u64, RndScratch::new());
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            workers.run(&mut main, &mut scratch, 6, &|_, _, i| {
                assert_ne!(i, 4, "item 4");
            });
        }));
        assert!(outcome.is_err());
        let sum = AtomicU32::new(0);
        workers.run(&mut main, &mut scratch, 6, &|_, _, i| {
            sum.fetch_add(i as u32, Ordering::Relaxed);
        });
        assert_eq!(sum.load(Ordering::Relaxed), 15);
    }

    #[test]
    fn sync_copies_only_a_new_version() {
        let mut workers = pool(3);
        let copies = AtomicU32::new(0);
        let copy = |value: &mut u64| {
            *value = 7;
            copies.fetch_add(1, Ordering::Relaxed);
        };
        workers.sync(0, copy);
        assert_eq!(copies.load(Ordering::Relaxed), 0);
        workers.sync(1, copy);
        workers.sync(1, copy);
        assert_eq!(copies.load(Ordering::Relaxed), 2); // once per worker
        let seen = AtomicU32::new(0);
        let (mut main, mut scratch) = (0_u64, RndScratch::new());
        workers.run(&mut main, &mut scratch, 3, &|value, _, _| {
            seen.fetch_add(*value as u32, Ordering::Relaxed);
        });
        assert_eq!(seen.load(Ordering::Relaxed), 14); // the two workers' copies; lane 0 holds 0
    }
}
