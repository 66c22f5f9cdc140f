//! Clocks for the loop: a monotonic nanosecond time and a way to wait for it.
//!
//! [`MockClock`] is deterministic (replays and tests); `StdClock` (`std` feature) is the
//! operating system's monotonic clock. On a bare-metal target, implement [`Clock`] over a
//! hardware timer.

/// A monotonic clock in nanoseconds.
pub trait Clock {
    /// The current time. Never decreases.
    fn now_ns(&mut self) -> u64;
    /// Returns once `now_ns() >= deadline_ns` (at once if it already is).
    fn sleep_until_ns(&mut self, deadline_ns: u64);
}

/// A clock that moves only when told: [`MockClock::advance`], [`MockClock::set`], sleeping
/// (which jumps to the deadline), and an optional fixed step after every reading. A
/// [`Runner`](crate::schedule::Runner) reads the clock before and after evaluating a tick, so a
/// step `s` makes every evaluation measure `s` (and the clock run `2 s` per tick). With step 0
/// (the default) replays are exactly on the grid and their reports are deterministic.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MockClock {
    now: u64,
    step: u64,
}

impl MockClock {
    /// A clock at `now_ns` that advances only when told.
    pub const fn new(now_ns: u64) -> Self {
        MockClock {
            now: now_ns,
            step: 0,
        }
    }

    /// The current time without advancing.
    pub const fn peek(&self) -> u64 {
        self.now
    }

    /// Moves the clock forward by `ns`.
    pub fn advance(&mut self, ns: u64) {
        self.now = self.now.saturating_add(ns);
    }

    /// Moves the clock to `ns` if that is later (a monotonic clock never goes back).
    pub fn set(&mut self, ns: u64) {
        self.now = self.now.max(ns);
    }

    /// Time added after every [`Clock::now_ns`] reading.
    pub fn set_step(&mut self, ns: u64) {
        self.step = ns;
    }
}

impl Clock for MockClock {
    fn now_ns(&mut self) -> u64 {
        let now = self.now;
        self.now = self.now.saturating_add(self.step);
        now
    }

    fn sleep_until_ns(&mut self, deadline_ns: u64) {
        self.set(deadline_ns);
    }
}

/// The operating system's monotonic clock (`std::time::Instant`), zero at construction.
#[cfg(feature = "std")]
#[derive(Clone, Copy, Debug)]
pub struct StdClock {
    origin: std::time::Instant,
}

#[cfg(feature = "std")]
impl StdClock {
    /// A clock reading zero now.
    pub fn new() -> Self {
        StdClock {
            origin: std::time::Instant::now(),
        }
    }
}

#[cfg(feature = "std")]
impl Default for StdClock {
    fn default() -> Self {
        StdClock::new()
    }
}

#[cfg(feature = "std")]
impl Clock for StdClock {
    fn now_ns(&mut self) -> u64 {
        u64::try_from(self.origin.elapsed().as_nanos()).unwrap_or(u64::MAX)
    }

    fn sleep_until_ns(&mut self, deadline_ns: u64) {
        // Sleep may wake early; loop until the deadline has passed.
        loop {
            let now = self.now_ns();
            if now >= deadline_ns {
                return;
            }
            std::thread::sleep(std::time::Duration::from_nanos(deadline_ns - now));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mock_clock_is_monotonic_and_steps() {
        let mut clock = MockClock::new(100);
        assert_eq!(clock.now_ns(), 100);
        clock.set(50);
        assert_eq!(clock.now_ns(), 100);
        clock.sleep_until_ns(300);
        assert_eq!(clock.now_ns(), 300);
        clock.set_step(7);
        assert_eq!(clock.now_ns(), 300);
        assert_eq!(clock.now_ns(), 307);
        clock.advance(3);
        assert_eq!(clock.peek(), 317);
    }

    #[cfg(feature = "std")]
    #[test]
    fn std_clock_sleeps_until_the_deadline() {
        let mut clock = StdClock::new();
        let t0 = clock.now_ns();
        clock.sleep_until_ns(t0 + 2_000_000);
        assert!(clock.now_ns() >= t0 + 2_000_000);
    }
}
