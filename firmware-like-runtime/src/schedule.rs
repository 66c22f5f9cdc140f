//! The fixed-rate loop: release times on a fixed grid, deadline accounting, the overrun policy.
//!
//! Tick `n` is released at `first_release + n * period`: the grid never drifts, whatever the
//! ticks cost. A tick's *response time* is its end minus its release; above the deadline it is
//! a *miss*. **Overrun policy: skip and report.** A tick that ends after the next release(s)
//! does not make the loop run late ticks back to back: every release that passed while it ran
//! is skipped (counted in that tick's [`TickTiming::skipped`] and in [`DeadlineStats`]), and the
//! loop waits for the first release at or after the end. Stale input (no new observation this
//! period) is the engine's business: it reports the tick stale and keeps its alarm latched.

use serde::{Deserialize, Serialize};

use crate::clock::Clock;
use crate::report::TickTiming;
use crate::tables::TaskTable;

/// One scheduled tick.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Slot {
    /// Tick index on the grid.
    pub tick: u64,
    /// Release time.
    pub release_ns: u64,
}

/// Something the loop can tick: evaluate, then receive the timing and hand out the report.
pub trait Engine {
    /// The per-tick input.
    type Input;
    /// The per-tick report.
    type Report;
    /// Evaluates one tick on the newest input (or none this period).
    fn evaluate(&mut self, input: Option<&Self::Input>, slot: Slot);
    /// Records the tick's timing; returns its report.
    fn finish(&mut self, timing: TickTiming) -> &Self::Report;
}

/// Histogram buckets: 32 of `deadline / 16` each, covering `[0, 2 deadline)`; the last also
/// holds everything longer.
pub const HISTOGRAM_BUCKETS: usize = 32;

/// Response-time accounting of a loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct DeadlineStats {
    /// Ticks run.
    pub ticks: u64,
    /// Ticks whose response time exceeded the deadline.
    pub misses: u64,
    /// Releases skipped by the overrun policy.
    pub skipped: u64,
    /// Longest response time (release to end).
    pub worst_response_ns: u64,
    /// Longest evaluation (start to end).
    pub worst_compute_ns: u64,
    /// Width of a histogram bucket (`deadline / 16`, at least 1).
    pub bucket_ns: u64,
    /// Response times in buckets of `bucket_ns`.
    pub histogram: [u32; HISTOGRAM_BUCKETS],
}

impl DeadlineStats {
    /// Empty statistics for `deadline_ns`.
    pub const fn new(deadline_ns: u64) -> Self {
        let bucket = deadline_ns / 16;
        DeadlineStats {
            ticks: 0,
            misses: 0,
            skipped: 0,
            worst_response_ns: 0,
            worst_compute_ns: 0,
            bucket_ns: if bucket == 0 { 1 } else { bucket },
            histogram: [0; HISTOGRAM_BUCKETS],
        }
    }

    /// Adds one tick.
    pub fn record(&mut self, timing: &TickTiming) {
        let response = timing.response_ns();
        self.ticks += 1;
        self.misses += u64::from(timing.missed);
        self.skipped += u64::from(timing.skipped);
        self.worst_response_ns = self.worst_response_ns.max(response);
        self.worst_compute_ns = self.worst_compute_ns.max(timing.compute_ns());
        let bucket = (response / self.bucket_ns).min(HISTOGRAM_BUCKETS as u64 - 1) as usize;
        self.histogram[bucket] = self.histogram[bucket].saturating_add(1);
    }

    /// An upper bound on the `q`-quantile of the response time (`q` in `[0, 1]`): the upper
    /// edge of the bucket holding it, or the worst time when that is the overflow bucket.
    /// Zero without ticks.
    pub fn quantile_ns(&self, q: f32) -> u64 {
        let total: u64 = self.histogram.iter().map(|&n| u64::from(n)).sum();
        if total == 0 {
            return 0;
        }
        let rank = libm::ceil(f64::from(q.clamp(0.0, 1.0)) * total as f64).max(1.0) as u64;
        let mut seen = 0;
        for (i, &n) in self.histogram.iter().enumerate() {
            seen += u64::from(n);
            if seen >= rank {
                return if i == HISTOGRAM_BUCKETS - 1 {
                    self.worst_response_ns
                } else {
                    ((i as u64 + 1) * self.bucket_ns).min(self.worst_response_ns)
                };
            }
        }
        self.worst_response_ns
    }
}

/// Release times and accounting, without a clock (the pure logic of [`Runner`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Schedule {
    period_ns: u64,
    deadline_ns: u64,
    first_release_ns: u64,
    next_tick: u64,
    stats: DeadlineStats,
}

impl Schedule {
    /// Ticks every `period_ns` from `first_release_ns`, each due `deadline_ns` after release.
    pub const fn new(period_ns: u64, deadline_ns: u64, first_release_ns: u64) -> Self {
        Schedule {
            period_ns: if period_ns == 0 { 1 } else { period_ns },
            deadline_ns,
            first_release_ns,
            next_tick: 0,
            stats: DeadlineStats::new(deadline_ns),
        }
    }

    /// The next tick to run.
    pub const fn next_slot(&self) -> Slot {
        Slot {
            tick: self.next_tick,
            release_ns: self.release_ns(self.next_tick),
        }
    }

    /// Release time of tick `tick`.
    pub const fn release_ns(&self, tick: u64) -> u64 {
        self.first_release_ns
            .saturating_add(tick.saturating_mul(self.period_ns))
    }

    /// Records that `slot` ran from `start_ns` to `end_ns`; applies the overrun policy.
    pub fn complete(&mut self, slot: Slot, start_ns: u64, end_ns: u64) -> TickTiming {
        let mut next = slot.tick + 1;
        let mut skipped = 0_u32;
        let release = self.release_ns(next);
        if end_ns > release {
            let late = (end_ns - release).div_ceil(self.period_ns);
            next += late;
            skipped = u32::try_from(late).unwrap_or(u32::MAX);
        }
        self.next_tick = next;
        let timing = TickTiming {
            release_ns: slot.release_ns,
            start_ns,
            end_ns,
            missed: end_ns.saturating_sub(slot.release_ns) > self.deadline_ns,
            skipped,
        };
        self.stats.record(&timing);
        timing
    }

    /// Accounting so far.
    pub const fn stats(&self) -> &DeadlineStats {
        &self.stats
    }

    /// The period.
    pub const fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// The deadline.
    pub const fn deadline_ns(&self) -> u64 {
        self.deadline_ns
    }
}

/// The loop: a clock and a schedule. Each [`Runner::tick`] waits for the next release, evaluates
/// the engine on the newest input, and records the timing into the report and the statistics.
#[derive(Debug)]
pub struct Runner<C: Clock> {
    clock: C,
    schedule: Schedule,
}

impl<C: Clock> Runner<C> {
    /// A loop ticking every `period_ns` with `deadline_ns`, the first release now.
    pub fn new(mut clock: C, period_ns: u64, deadline_ns: u64) -> Self {
        let now = clock.now_ns();
        Runner {
            clock,
            schedule: Schedule::new(period_ns, deadline_ns, now),
        }
    }

    /// A loop at `task`'s rate and deadline.
    pub fn for_task(clock: C, task: &TaskTable) -> Self {
        Runner::new(clock, task.period_ns, task.budget.deadline_ns)
    }

    /// Runs the next tick: sleeps until its release, evaluates `engine` on `input` (the newest
    /// observation, or `None` when none arrived this period), and returns the report with its
    /// timing.
    pub fn tick<'e, T: Engine>(
        &mut self,
        engine: &'e mut T,
        input: Option<&T::Input>,
    ) -> &'e T::Report {
        let slot = self.schedule.next_slot();
        self.clock.sleep_until_ns(slot.release_ns);
        let start = self.clock.now_ns();
        engine.evaluate(input, slot);
        let end = self.clock.now_ns();
        let timing = self.schedule.complete(slot, start, end);
        engine.finish(timing)
    }

    /// Accounting so far.
    pub fn stats(&self) -> &DeadlineStats {
        self.schedule.stats()
    }

    /// The schedule.
    pub fn schedule(&self) -> &Schedule {
        &self.schedule
    }

    /// The clock.
    pub fn clock(&self) -> &C {
        &self.clock
    }

    /// The clock, to move a [`MockClock`](crate::clock::MockClock).
    pub fn clock_mut(&mut self) -> &mut C {
        &mut self.clock
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::cell::Cell;

    const MS: u64 = 1_000_000;

    /// A clock the engine under test can move (evaluation takes time).
    struct CellClock<'a>(&'a Cell<u64>);

    impl Clock for CellClock<'_> {
        fn now_ns(&mut self) -> u64 {
            self.0.get()
        }
        fn sleep_until_ns(&mut self, deadline_ns: u64) {
            self.0.set(self.0.get().max(deadline_ns));
        }
    }

    /// Takes `cost` of clock time per evaluation; its report is the last slot and timing.
    struct Probe<'a> {
        time: &'a Cell<u64>,
        cost: u64,
        slots: u32,
        last: (Slot, TickTiming),
    }

    impl Engine for Probe<'_> {
        type Input = ();
        type Report = (Slot, TickTiming);
        fn evaluate(&mut self, _: Option<&()>, slot: Slot) {
            self.slots += 1;
            self.last.0 = slot;
            self.time.set(self.time.get() + self.cost);
        }
        fn finish(&mut self, timing: TickTiming) -> &Self::Report {
            self.last.1 = timing;
            &self.last
        }
    }

    #[test]
    fn releases_stay_on_the_grid_and_overruns_skip() {
        let time = Cell::new(1_000);
        let mut runner = Runner::new(CellClock(&time), 100 * MS, 10 * MS);
        let mut probe = Probe {
            time: &time,
            cost: 3 * MS,
            slots: 0,
            last: Default::default(),
        };
        for n in 0..2 {
            let (slot, timing) = *runner.tick(&mut probe, None);
            assert_eq!(slot.tick, n);
            assert_eq!(slot.release_ns, 1_000 + n * 100 * MS);
            assert_eq!(timing.compute_ns(), 3 * MS);
            assert!(!timing.missed);
            assert_eq!(timing.skipped, 0);
        }
        // A tick taking 250 ms: a miss, and the releases of ticks 3 and 4 pass during it.
        probe.cost = 250 * MS;
        let (slot, timing) = *runner.tick(&mut probe, None);
        assert_eq!(slot.tick, 2);
        assert!(timing.missed);
        assert_eq!(timing.skipped, 2);
        // The next tick is 5, at its grid time: no drift, no late catch-up ticks.
        probe.cost = 0;
        let (slot, timing) = *runner.tick(&mut probe, None);
        assert_eq!(slot.tick, 5);
        assert_eq!(slot.release_ns, 1_000 + 500 * MS);
        assert_eq!(timing.start_ns, slot.release_ns);
        assert!(!timing.missed);
        let stats = runner.stats();
        assert_eq!((stats.ticks, stats.misses, stats.skipped), (4, 1, 2));
        assert_eq!(stats.worst_response_ns, 250 * MS);
        assert_eq!(probe.slots, 4);
    }

    #[test]
    fn a_tick_ending_exactly_at_the_next_release_skips_nothing() {
        let mut schedule = Schedule::new(100, 10, 0);
        let slot = schedule.next_slot();
        let timing = schedule.complete(slot, 0, 100);
        assert_eq!(timing.skipped, 0);
        assert_eq!(schedule.next_slot().tick, 1);
        let timing = schedule.complete(schedule.next_slot(), 100, 201);
        assert_eq!(timing.skipped, 1);
        assert_eq!(schedule.next_slot().release_ns, 300);
    }

    #[test]
    fn quantiles_come_from_the_buckets() {
        let mut stats = DeadlineStats::new(16_000);
        for response in [500_u64, 1_500, 1_500, 2_500] {
            stats.record(&TickTiming {
                release_ns: 0,
                start_ns: 0,
                end_ns: response,
                missed: false,
                skipped: 0,
            });
        }
        assert_eq!(stats.bucket_ns, 1_000);
        assert_eq!(stats.histogram[..3], [1, 2, 1]);
        assert_eq!(stats.quantile_ns(0.25), 1_000);
        assert_eq!(stats.quantile_ns(0.5), 2_000);
        assert_eq!(stats.quantile_ns(0.99), 2_500);
        stats.record(&TickTiming {
            end_ns: 90_000,
            ..TickTiming::default()
        });
        assert_eq!(stats.histogram[HISTOGRAM_BUCKETS - 1], 1);
        assert_eq!(stats.quantile_ns(1.0), 90_000);
        assert_eq!(DeadlineStats::new(10).quantile_ns(0.5), 0);
    }
}
