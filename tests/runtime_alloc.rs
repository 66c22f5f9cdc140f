//! Zero heap allocations after start-up: a counting global allocator around more than 1,000
//! ticks of every compiled task through the 10 Hz loop (mock clock), with every kind of tick:
//! full observations at the task's budget, stale ticks, missing and bad policy estimates, bad
//! points, empty scenes, episode resets, report encoding.
//!
//! Only allocations of the test's own thread are counted (the harness may allocate on others).
//! Start-up (the boxed detector, loading a bundle, the observation buffers) is excluded.
//!
//! Budget note: with `--release` every tick is a full observation at the task's budget. A debug
//! build is about 100x slower, so there every 100th tick is a full observation and the ticks
//! between are the cheaper kinds (stale, empty, bad input); all kinds still run, and every tick
//! is counted.

#[path = "support/counting_alloc.rs"]
mod counting_alloc;

use counting_alloc::counted;
use rafail::runtime::Runner;
use rafail::runtime::bundle::Bundle;
use rafail::runtime::clock::MockClock;
use rafail::runtime::report::TickStatus;
use rafail::runtime::synthetic::{self, SceneSpec};

const TICKS: u64 = 1_200;

#[test]
fn the_counter_counts() {
    let (_, n) = counted(|| std::hint::black_box(vec![1u8; 100]));
    assert!(n >= 1);
}

#[test]
fn no_tick_allocates_after_start_up() {
    for name in rafail::compiled::TASK_NAMES {
        rafail::with_task!(name, t => {
            // Start-up: allocations allowed.
            let mut det = t::Detector::boxed(&t::TASK).unwrap();
            det.load_bundle(&Bundle::random(&t::TASK, 2)).unwrap();
            let mut obs = Box::new(t::Observation::default());
            let mut runner = Runner::for_task(MockClock::new(0), &t::TASK);
            let mut buf = [0u8; t::TickReport::MAX_ENCODED_LEN];
            let full = SceneSpec::full(&t::TASK);
            // How far apart the full ticks are in this build (see the module docs).
            let stride = if cfg!(debug_assertions) { 100 } else { 1 };
            let ((evaluated, full_ticks), allocations) = counted(|| {
                let mut evaluated = 0_u64;
                let mut full_ticks = 0_u64;
                for i in 0..TICKS {
                    let seq = i + 1;
                    let kind = if i % stride == 0 { 0 } else { 1 + i % 5 };
                    let input = match kind {
                        0 => {
                            synthetic::fill(&mut obs, &t::TASK, &full, 3, seq, seq * 1000);
                            if i % 3 == 1 {
                                obs.importance = None; // the estimator's turn
                            }
                            full_ticks += 1;
                            Some(&*obs)
                        }
                        1 => Some(&*obs), // stale: the previous observation again
                        2 => None,        // stale: nothing arrived
                        3 => {
                            obs.clear(seq, 0); // empty scene, no policy estimates
                            Some(&*obs)
                        }
                        4 => {
                            obs.clear(seq, 0);
                            let _ = obs.push_point([f32::NAN; 3], 0);
                            let _ = obs.push_point([0.0; 3], 200);
                            obs.importance = Some([f32::NAN; t::RELATIONSHIPS]);
                            obs.progress = Some(7.0);
                            Some(&*obs)
                        }
                        _ => {
                            if i % 400 == 5 {
                                det.reset(); // a new episode
                            }
                            None
                        }
                    };
                    let report = runner.tick(&mut *det, input);
                    evaluated += u64::from(report.status == TickStatus::Evaluated);
                    let bytes = report.encode(&mut buf).unwrap();
                    std::hint::black_box(bytes);
                }
                (evaluated, full_ticks)
            });
            eprintln!(
                "{name}: {TICKS} ticks ({full_ticks} at the full budget, {evaluated} evaluated): {allocations} allocations"
            );
            assert_eq!(allocations, 0, "{name}: ticks allocated");
            assert_eq!(runner.stats().ticks, TICKS);
            assert_eq!(full_ticks, TICKS.div_ceil(stride));
            assert!(evaluated >= full_ticks);
        }, _ => unreachable!());
    }
}
