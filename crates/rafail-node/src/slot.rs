//! The newest-wins slot between the zenoh side and the loop: a fixed-capacity triple buffer.
//!
//! Three boxed values exist for the node's lifetime: the producer's scratch (it decodes into
//! it without holding any lock), the slot's, and the consumer's front (the loop evaluates it
//! without holding any lock). Handing over is swapping two boxes under a [`Mutex`]: a pointer
//! swap and a flag, so the critical section is a few instructions, nothing is copied and
//! nothing allocates (std's mutex is a futex on Linux and does not allocate). A value put while
//! the previous one is still unread replaces it: [`NewestSlot::put`] says so, and the caller
//! counts it ([`crate::wire::Faults::overwritten`]).
//!
//! Beside the value the slot carries the latest episode change ([`EpisodeChange`]), which the
//! consumer applies before the value: a change discards an unread value of the old episode.
//!
//! A mutex rather than an atomic triple-buffer index keeps the crate free of `unsafe`; a
//! poisoned lock (a panic while holding it, which the code inside cannot do) is recovered.

use std::sync::{Mutex, MutexGuard, PoisonError};

/// An episode change for the loop to apply before the next value.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EpisodeChange {
    /// Episode `.0` starts: reset the detector.
    Start(u32),
    /// The current episode ends: reset the detector, no current episode.
    Reset,
}

#[derive(Debug)]
struct Inner<T> {
    value: Box<T>,
    fresh: bool,
    change: Option<EpisodeChange>,
}

/// What [`NewestSlot::take`] found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Taken {
    /// The latest episode change since the last take (apply it first).
    pub change: Option<EpisodeChange>,
    /// A new value was swapped into the consumer's front buffer.
    pub fresh: bool,
}

/// A single-value, newest-wins slot of `T` (boxed: observations are tens of KiB).
#[derive(Debug)]
pub struct NewestSlot<T> {
    inner: Mutex<Inner<T>>,
}

impl<T> NewestSlot<T> {
    /// A slot holding `storage` (not fresh).
    pub fn new(storage: Box<T>) -> Self {
        NewestSlot {
            inner: Mutex::new(Inner {
                value: storage,
                fresh: false,
                change: None,
            }),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Inner<T>> {
        self.inner.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Hands `value` to the consumer by swapping it with the slot's box (the caller gets the
    /// slot's previous box back as its next scratch). Returns whether an unread value was
    /// overwritten.
    pub fn put(&self, value: &mut Box<T>) -> bool {
        let mut inner = self.lock();
        std::mem::swap(&mut inner.value, value);
        let overwritten = inner.fresh;
        inner.fresh = true;
        overwritten
    }

    /// Records an episode change; an unread value (of the old episode) is discarded. Returns
    /// whether one was.
    pub fn change_episode(&self, change: EpisodeChange) -> bool {
        let mut inner = self.lock();
        inner.change = Some(change);
        std::mem::replace(&mut inner.fresh, false)
    }

    /// Takes the latest episode change and, when there is an unread value, swaps it into
    /// `front` (whose old box becomes the slot's storage).
    pub fn take(&self, front: &mut Box<T>) -> Taken {
        let mut inner = self.lock();
        let change = inner.change.take();
        let fresh = std::mem::replace(&mut inner.fresh, false);
        if fresh {
            std::mem::swap(&mut inner.value, front);
        }
        Taken { change, fresh }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn newest_wins_and_overwrites_are_reported() {
        let slot = NewestSlot::new(Box::new(0_u32));
        let mut scratch = Box::new(0_u32);
        let mut front = Box::new(0_u32);
        assert_eq!(
            slot.take(&mut front),
            Taken {
                change: None,
                fresh: false
            }
        );
        *scratch = 1;
        assert!(!slot.put(&mut scratch));
        *scratch = 2;
        assert!(slot.put(&mut scratch));
        assert_eq!(
            slot.take(&mut front),
            Taken {
                change: None,
                fresh: true
            }
        );
        assert_eq!(*front, 2);
        assert!(!slot.take(&mut front).fresh);
        *scratch = 3;
        assert!(!slot.put(&mut scratch));
        assert!(slot.change_episode(EpisodeChange::Start(4)));
        assert_eq!(
            slot.take(&mut front),
            Taken {
                change: Some(EpisodeChange::Start(4)),
                fresh: false
            }
        );
        assert_eq!(*front, 2);
    }

    #[test]
    fn a_producer_thread_and_a_consumer_thread_lose_nothing_but_overwrites() {
        let slot = std::sync::Arc::new(NewestSlot::new(Box::new(0_u64)));
        let producer = {
            let slot = slot.clone();
            std::thread::spawn(move || {
                let mut scratch = Box::new(0_u64);
                let mut overwritten = 0;
                for v in 1..=20_000_u64 {
                    *scratch = v;
                    overwritten += u64::from(slot.put(&mut scratch));
                }
                overwritten
            })
        };
        let mut front = Box::new(0_u64);
        let (mut taken, mut last) = (0_u64, 0_u64);
        while last < 20_000 {
            if slot.take(&mut front).fresh {
                assert!(*front > last, "values arrive in order");
                last = *front;
                taken += 1;
            }
            std::hint::spin_loop();
        }
        let overwritten = producer.join().unwrap();
        assert_eq!(taken + overwritten, 20_000);
    }
}
