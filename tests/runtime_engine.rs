//! The detector engine on the compiled tasks: full ticks, the alarm latch and its attribution,
//! stale input, reset, bad input, and byte-identical replays.

use rafail::runtime::bundle::Bundle;
use rafail::runtime::clock::{MockClock, StdClock};
use rafail::runtime::report::{Source, TickStatus};
use rafail::runtime::synthetic::{self, SceneSpec};
use rafail::runtime::{Runner, Slot};

fn slot(tick: u64) -> Slot {
    Slot {
        tick,
        release_ns: tick * 100_000_000,
    }
}

#[test]
fn every_compiled_task_evaluates_a_full_tick() {
    for name in rafail::compiled::TASK_NAMES {
        rafail::with_task!(name, t => {
            let mut detector = t::Detector::boxed(&t::TASK).unwrap();
            let mut obs = Box::new(t::Observation::default());
            let spec = SceneSpec::full(&t::TASK);
            synthetic::fill(&mut obs, &t::TASK, &spec, 7, 1, 0);
            assert_eq!(obs.points.len(), t::OBSERVATION_POINTS);
            // No model yet: nothing evaluated.
            assert_eq!(detector.evaluate(Some(&obs), slot(0)).status, TickStatus::NoModel);
            detector.load_bundle(&Bundle::random(&t::TASK, 3)).unwrap();
            let report = *detector.evaluate(Some(&obs), slot(1));
            assert_eq!(report.status, TickStatus::Evaluated, "{name}");
            assert_eq!(report.input.accepted as usize, t::ENTITIES * spec.points_per_entity);
            assert_eq!(report.input.unobserved_relationships, 0);
            assert_eq!(report.importance_source, Source::Policy);
            assert_eq!(report.progress, 0.5);
            for rel in &report.relationships {
                assert!(rel.observed && rel.score.is_finite() && rel.score > 0.0, "{name}: {rel:?}");
                assert_eq!(rel.importance, 0.9);
                assert_eq!(rel.threshold, 1.0);
            }
            let mut buf = [0u8; 1024];
            let bytes = report.encode(&mut buf).unwrap();
            assert_eq!(t::TickReport::decode(bytes).unwrap(), report);
        }, _ => unreachable!("{name} is compiled"));
    }
    assert!(rafail::with_task!("no-such-task", t => Some(t::NAME), _ => None).is_none());
}

#[cfg(rafail_task_pickplace)]
mod pickplace_episodes {
    use super::*;
    use rafail::pickplace as t;
    use rafail::runtime::tables::{Combine, Detection, GateMode, TaskTable};

    fn detector(thresholds: Option<[f32; t::RELATIONSHIPS]>) -> Box<t::Detector> {
        detector_for(&t::TASK, thresholds)
    }

    fn detector_for(
        task: &'static TaskTable,
        thresholds: Option<[f32; t::RELATIONSHIPS]>,
    ) -> Box<t::Detector> {
        let mut bundle = Bundle::random(task, 11);
        if let Some(th) = thresholds {
            bundle.thresholds = th.to_vec();
        }
        let mut detector = t::Detector::boxed(task).unwrap();
        detector.load_bundle(&bundle).unwrap();
        detector
    }

    fn observation(seq: u64, importance: f32) -> Box<t::Observation> {
        let mut obs = Box::new(t::Observation::default());
        let spec = SceneSpec {
            importance: Some(importance),
            ..SceneSpec::full(&t::TASK)
        };
        synthetic::fill(&mut obs, &t::TASK, &spec, 5, seq, seq * 100_000_000);
        obs
    }

    /// The compiled table with gate mode `mode` and combination `combine`, deciding on each
    /// tick's own statistic with a persistence of `ticks` (same hash, so the compiled task's
    /// bundles load). The averaged statistic of the shipped spec has its tick-by-tick checks in
    /// rafail-eval's recomputation test and in conformal's.
    fn per_tick(mode: GateMode, combine: Combine, ticks: u16) -> &'static TaskTable {
        Box::leak(Box::new(TaskTable {
            detection: Detection {
                gate_mode: mode,
                combine,
                persistence_ticks: ticks,
                evidence_ticks: 1,
                ..t::TASK.detection
            },
            ..t::TASK
        }))
    }

    #[test]
    fn the_summed_rule_fires_on_shares_that_add_up_and_names_the_largest() {
        for persistence in [1_u16, 2] {
            let task = per_tick(GateMode::Weight, Combine::Sum, persistence);
            let obs = observation(1, 0.9);
            let scores = detector_for(task, None)
                .evaluate(Some(&obs), slot(0))
                .relationships
                .map(|r| r.score);
            // Thresholds giving the weighted statistic 0.9 * s_k the shares `shares`.
            let with_shares = |shares: [f32; 3]| {
                let th: [f32; 3] = core::array::from_fn(|k| 0.9 * scores[k] / shares[k]);
                detector_for(task, Some(th))
            };
            // Every share under 1, together 1.1: the largest (relationship 0) is named.
            let mut det = with_shares([0.5, 0.2, 0.4]);
            for seq in 1..u64::from(persistence) {
                let report = *det.evaluate(Some(&obs_with_seq(&obs, seq)), slot(seq));
                assert_eq!((report.fired, report.alarm), (None, None), "seq {seq}");
            }
            let seq = u64::from(persistence);
            let report = *det.evaluate(Some(&obs_with_seq(&obs, seq)), slot(seq));
            assert_eq!(report.fired, Some(0), "persistence {persistence}");
            assert!(!report.relationships[1].fired && !report.relationships[2].fired);
            assert!((report.relationships[0].ratio - 1.1).abs() < 1e-4);
            assert!(
                (report.relationships[2].ratio - 0.4).abs() < 1e-4,
                "its own share"
            );
            let alarm = report.alarm.expect("latched");
            assert_eq!((alarm.seq, alarm.relationship), (seq, 0));
            assert!((alarm.ratio - 1.1).abs() < 1e-4, "{}", alarm.ratio);
            // A new episode restarts the detector's streak: with a persistence, its first tick
            // does not fire again.
            det.reset();
            let report = *det.evaluate(Some(&obs_with_seq(&obs, 1)), slot(10));
            assert_eq!(report.fired.is_some(), persistence == 1);
            // Together 0.95: nothing fires, however long.
            let mut det = with_shares([0.5, 0.2, 0.25]);
            for seq in 1..4 {
                let report = *det.evaluate(Some(&obs_with_seq(&obs, seq)), slot(seq));
                assert_eq!((report.fired, report.alarm), (None, None));
            }
        }
    }

    #[test]
    fn the_alarm_latches_names_the_highest_ratio_and_survives_stale_ticks() {
        // The paper's instantaneous rule, and the same with a persistence of 3 ticks.
        // The paper's gate, each relationship on its own.
        latch_case(per_tick(GateMode::Gate, Combine::Max, 1));
        latch_case(per_tick(GateMode::Gate, Combine::Max, 3));
    }

    fn latch_case(task: &'static TaskTable) {
        // Measure the scores of one observation, then set thresholds so that relationships 0
        // and 2 are over theirs (2 by the larger ratio) and 1 is under.
        let obs = observation(1, 0.9);
        let scores = detector_for(task, None)
            .evaluate(Some(&obs), slot(0))
            .relationships
            .map(|r| r.score);
        let thresholds = [scores[0] / 1.5, scores[1] * 2.0, scores[2] / 3.0];
        let mut det = detector_for(task, Some(thresholds));

        // Importance below theta_imp: over threshold but gated.
        let report = *det.evaluate(Some(&observation(1, 0.3)), slot(0));
        assert_eq!(report.fired, None);
        assert!(report.relationships[2].ratio > 1.0 && !report.relationships[2].fired);
        assert_eq!(report.alarm, None);

        // From seq 2 the rule holds for relationships 0 and 2; they fire on the
        // `persistence_ticks`-th consecutive evaluated tick. A stale tick in between neither
        // counts nor restarts the streak.
        let persistence = u64::from(task.detection.persistence_ticks);
        let mut tick = 1;
        for seq in 2..persistence + 1 {
            let report = *det.evaluate(Some(&obs_with_seq(&obs, seq)), slot(tick));
            assert!(report.relationships[0].ratio > 1.0 && report.relationships[2].ratio > 1.0);
            assert!(report.relationships.iter().all(|r| !r.fired), "seq {seq}");
            assert_eq!((report.fired, report.alarm), (None, None));
            let stale = *det.evaluate(Some(&obs_with_seq(&obs, seq)), slot(tick + 1));
            assert_eq!((stale.status, stale.alarm), (TickStatus::Stale, None));
            tick += 2;
        }
        let seq = persistence + 1;
        let report = *det.evaluate(Some(&obs_with_seq(&obs, seq)), slot(tick));
        assert!(report.relationships[0].fired && !report.relationships[1].fired);
        assert_eq!(report.fired, Some(2));
        let alarm = report.alarm.expect("latched");
        assert_eq!((alarm.tick, alarm.seq, alarm.relationship), (tick, seq, 2));
        assert!((alarm.ratio - 3.0).abs() < 1e-3, "{}", alarm.ratio);

        // Stale: the same observation again, and none at all. The alarm stays.
        let report = *det.evaluate(Some(&obs_with_seq(&obs, seq)), slot(tick + 1));
        assert_eq!(report.status, TickStatus::Stale);
        assert_eq!(report.alarm, Some(alarm));
        assert!(report.relationships.iter().all(|r| !r.observed && !r.fired));
        let report = *det.evaluate(None, slot(tick + 2));
        assert_eq!(
            (report.status, report.seq, report.alarm),
            (TickStatus::Stale, seq, Some(alarm))
        );

        // A later quiet tick does not clear it either.
        let report = *det.evaluate(Some(&observation(seq + 1, 0.1)), slot(tick + 3));
        assert_eq!((report.fired, report.alarm), (None, Some(alarm)));
        assert_eq!(det.episode_stats().stale, persistence + 1);

        // Reset starts a new episode and its streaks; a lower seq is accepted again.
        det.reset();
        assert_eq!(det.alarm(), None);
        let report = *det.evaluate(Some(&obs_with_seq(&obs, 1)), slot(0));
        assert_eq!(report.status, TickStatus::Evaluated);
        if persistence == 1 {
            // The instantaneous rule fires at once: the new episode's own alarm.
            let alarm = report.alarm.map(|a| (a.tick, a.seq, a.relationship));
            assert_eq!(alarm, Some((0, 1, 2)));
        } else {
            // The streaks restarted: nothing fires on the new episode's first tick.
            assert_eq!(report.alarm, None);
            assert!(report.relationships.iter().all(|r| !r.fired));
        }
    }

    fn obs_with_seq(obs: &t::Observation, seq: u64) -> t::Observation {
        let mut o = obs.clone();
        o.seq = seq;
        o
    }

    /// The compiled table with `detection.monotone_progress` set as given (same hash).
    fn with_monotone_progress(monotone_progress: bool) -> &'static TaskTable {
        Box::leak(Box::new(TaskTable {
            detection: Detection {
                monotone_progress,
                ..t::TASK.detection
            },
            ..t::TASK
        }))
    }

    #[test]
    fn monotone_progress_scores_a_regressed_scene_at_the_highest_progress_until_reset() {
        // One scene, told at different progress.
        let scene = observation(1, 0.9);
        let at = |seq: u64, progress: f32| {
            let mut obs = obs_with_seq(&scene, seq);
            obs.progress = Some(progress);
            obs
        };
        let scores = |det: &mut t::Detector, obs: &t::Observation| {
            let report = *det.evaluate(Some(obs), slot(obs.seq));
            (report.progress, report.relationships.map(|r| r.score))
        };
        let mut plain = detector_for(with_monotone_progress(false), None);
        let (_, at_high) = scores(&mut plain, &at(1, 0.8));
        let (_, at_low) = scores(&mut plain, &at(2, 0.3));
        assert_ne!(at_high, at_low, "progress conditions the scores");

        let mut monotone = detector_for(with_monotone_progress(true), None);
        assert_eq!(scores(&mut monotone, &at(1, 0.8)), (0.8, at_high));
        // The progress input went back: the scores stay those at the highest progress.
        assert_eq!(scores(&mut monotone, &at(2, 0.3)), (0.8, at_high));
        // A new episode starts from its own progress again.
        monotone.reset();
        assert_eq!(scores(&mut monotone, &at(1, 0.3)), (0.3, at_low));
    }

    /// Per tick, weighted, the progress regression on, relationships combined by `combine`.
    fn regression_per_tick(combine: Combine) -> &'static TaskTable {
        Box::leak(Box::new(TaskTable {
            detection: Detection {
                progress_regression: true,
                monotone_progress: false,
                ..per_tick(GateMode::Weight, combine, 1).detection
            },
            ..t::TASK
        }))
    }

    /// Progress 0.8, then 0.66: a drop of 0.14 against a threshold of 0.2 is a share of 0.7,
    /// relationship 0's weighted score a share of 0.4 on that tick. Under the sum the two add up
    /// to 1.1 and the alarm goes to the most important observed relationship (the regression's
    /// share is the larger); taken each on its own (the maximum) nothing fires.
    #[test]
    fn the_summed_rule_adds_the_progress_drop_to_the_relationships_shares() {
        let at = |seq: u64, progress: f32| {
            let mut obs = observation(seq, 0.9);
            obs.importance = Some([0.2, 0.9, 0.4]);
            obs.progress = Some(progress);
            obs
        };
        let probe = detector_for(per_tick(GateMode::Weight, Combine::Sum, 1), None)
            .evaluate(Some(&at(1, 0.66)), slot(1))
            .relationships[0]
            .score;
        let thresholds = [0.2 * probe / 0.4, 1e30, 1e30];
        for combine in [Combine::Sum, Combine::Max] {
            let mut bundle = Bundle::random(&t::TASK, 11);
            bundle.thresholds = thresholds.to_vec();
            bundle.progress_threshold = Some(0.2);
            let mut det = t::Detector::boxed(regression_per_tick(combine)).unwrap();
            det.load_bundle(&bundle).unwrap();
            for seq in 1..4 {
                let report = *det.evaluate(Some(&at(seq, 0.8)), slot(seq));
                assert_eq!(report.fired, None, "{combine:?} seq {seq}");
            }
            let report = *det.evaluate(Some(&at(4, 0.66)), slot(4));
            assert!((report.relationships[0].ratio - 0.4).abs() < 1e-4);
            match combine {
                Combine::Sum => {
                    assert_eq!(report.fired, Some(1), "the most important relationship");
                    assert!((report.relationships[1].ratio - 1.1).abs() < 1e-4);
                }
                Combine::Max => assert_eq!(report.fired, None),
            }
        }
    }

    /// The compiled table with `detection.progress_regression` set as given (same hash).
    fn with_progress_regression(progress_regression: bool) -> &'static TaskTable {
        Box::leak(Box::new(TaskTable {
            detection: Detection {
                progress_regression,
                monotone_progress: false,
                ..t::TASK.detection
            },
            ..t::TASK
        }))
    }

    /// Progress told 0.8, then 0.1: the relationships never fire (their thresholds are out of
    /// reach), the progress regression does once the 5-tick average has fallen by more than its
    /// threshold 0.2 (on the second low tick: 0.7 * (1 - 0.8^2) = 0.252), on the most important
    /// observed relationship, and not before; a new episode starts from its own peak.
    #[test]
    fn a_progress_regression_fires_on_the_most_important_relationship() {
        let table = with_progress_regression(true);
        assert_eq!(table.detection.evidence_ticks, 5, "the shipped average");
        let mut bundle = Bundle::random(&t::TASK, 11);
        bundle.thresholds = vec![1e30; t::RELATIONSHIPS];
        bundle.progress_threshold = Some(0.2);
        let mut det = t::Detector::boxed(table).unwrap();
        det.load_bundle(&bundle).unwrap();
        let mut seq = 0;
        let mut tell = |det: &mut t::Detector, progress: f32| {
            seq += 1;
            let mut obs = observation(seq, 0.9);
            obs.importance = Some([0.2, 0.9, 0.4]);
            obs.progress = Some(progress);
            *det.evaluate(Some(&obs), slot(seq))
        };
        for _ in 0..6 {
            assert_eq!(tell(&mut det, 0.8).fired, None);
        }
        assert_eq!(tell(&mut det, 0.1).fired, None, "0.7 * 0.2 = 0.14: not yet");
        let report = tell(&mut det, 0.1);
        assert_eq!(report.fired, Some(1), "the most important relationship");
        assert!((report.relationships[1].ratio - 0.252 / 0.2).abs() < 1e-4);
        assert_eq!(report.alarm.map(|a| a.relationship), Some(1));
        det.reset();
        assert_eq!(
            tell(&mut det, 0.1).fired,
            None,
            "the new episode's peak is its own"
        );

        // Without the rule nothing fires, and a bundle must match the spec either way.
        let plain = with_progress_regression(false);
        let mut det = t::Detector::boxed(plain).unwrap();
        assert_eq!(
            det.load_bundle(&bundle),
            Err(rafail::runtime::bundle::BundleError::DetectionMismatch)
        );
        bundle.progress_threshold = None;
        det.load_bundle(&bundle).unwrap();
        for progress in [0.8, 0.8, 0.8, 0.1, 0.1, 0.1] {
            assert_eq!(tell(&mut det, progress).fired, None);
        }
        let mut det = t::Detector::boxed(table).unwrap();
        assert_eq!(
            det.load_bundle(&bundle),
            Err(rafail::runtime::bundle::BundleError::DetectionMismatch)
        );
    }

    /// `monotone_progress` and `progress_regression` together: the scores stay at the highest
    /// progress told (0.8) while the regression reads each tick's own (0.1) and fires as it
    /// does without the hold (the test above's second low tick).
    #[test]
    fn a_held_progress_still_counts_its_fall_as_a_regression() {
        let table: &'static TaskTable = Box::leak(Box::new(TaskTable {
            detection: Detection {
                monotone_progress: true,
                ..with_progress_regression(true).detection
            },
            ..t::TASK
        }));
        let mut bundle = Bundle::random(&t::TASK, 11);
        bundle.thresholds = vec![1e30; t::RELATIONSHIPS];
        bundle.progress_threshold = Some(0.2);
        let mut det = t::Detector::boxed(table).unwrap();
        det.load_bundle(&bundle).unwrap();
        let mut tell = |seq: u64, progress: f32| {
            let mut obs = observation(seq, 0.9);
            obs.importance = Some([0.2, 0.9, 0.4]);
            obs.progress = Some(progress);
            *det.evaluate(Some(&obs), slot(seq))
        };
        for seq in 1..=6 {
            assert_eq!(tell(seq, 0.8).fired, None);
        }
        let held = tell(7, 0.1);
        assert_eq!(
            (held.progress, held.fired),
            (0.8, None),
            "held, 0.14 not yet"
        );
        let report = tell(8, 0.1);
        assert_eq!(report.progress, 0.8, "the scores' progress stays held");
        assert_eq!(report.fired, Some(1), "the fall of the own progress fires");
        assert!((report.relationships[1].ratio - 0.252 / 0.2).abs() < 1e-4);
        assert_eq!(det.tick_progress(), 0.1);
    }

    #[test]
    fn bad_input_is_dropped_counted_clamped_or_estimated_and_never_panics() {
        // Each tick's own progress, so that every case below shows what it was given.
        let mut det = detector_for(with_monotone_progress(false), None);
        let mut obs = observation(1, 0.9);
        obs.points[0].xyz[1] = f32::NAN;
        obs.points[1].xyz[2] = f32::INFINITY;
        obs.points[2].entity = 7; // beyond the task's three entities, not background
        obs.importance = Some([1.7, f32::NAN, -0.2]);
        obs.progress = Some(1.3);
        let report = *det.evaluate(Some(&obs), slot(0));
        assert_eq!(report.status, TickStatus::Evaluated);
        assert_eq!(
            (report.input.non_finite, report.input.unknown_entity),
            (2, 1)
        );
        assert_eq!(
            report.input.accepted,
            report.input.points - 3 - report.input.background
        );
        // Finite values outside [0, 1] are clamped, the NaN one comes from the estimator.
        assert_eq!(report.input.importance_clamped, 2);
        assert_eq!(report.input.importance_rejected, 1);
        assert_eq!(report.relationships[0].importance, 1.0);
        assert_eq!(report.relationships[2].importance, 0.0);
        let estimated = report.relationships[1].importance;
        assert!(estimated > 0.0 && estimated < 1.0, "{estimated}");
        assert_eq!(report.importance_source, Source::Mixed);
        assert!(report.input.progress_clamped);
        assert_eq!(
            (report.progress, report.progress_source),
            (1.0, Source::Policy)
        );

        // NaN progress and robot state: estimator progress, state counted.
        let mut obs = observation(2, 0.9);
        obs.progress = Some(f32::NAN);
        obs.gripper = f32::INFINITY;
        let report = *det.evaluate(Some(&obs), slot(1));
        assert!(report.input.progress_rejected && report.input.state_rejected);
        assert_eq!(report.progress_source, Source::Estimator);
        assert!(report.progress > 0.0 && report.progress < 1.0);

        // An empty observation, and one with only background and NaN points.
        let mut empty = Box::new(t::Observation::new(3, 0));
        let report = *det.evaluate(Some(&empty), slot(2));
        assert_eq!(report.status, TickStatus::Evaluated);
        assert_eq!(report.input.unobserved_entities, 0b111);
        assert_eq!(
            report.input.unobserved_relationships as usize,
            t::RELATIONSHIPS
        );
        assert!(report.relationships.iter().all(|r| !r.observed && !r.fired));
        assert_eq!(report.importance_source, Source::Estimator);
        empty.clear(4, 0);
        empty.push_point([0.0; 3], 255).unwrap();
        empty.push_point([f32::NAN; 3], 0).unwrap();
        let report = *det.evaluate(Some(&empty), slot(3));
        assert_eq!((report.input.background, report.input.non_finite), (1, 1));

        // The bowl below min_points_per_entity: only gripper-cylinder is evaluated.
        let mut obs = observation(5, 0.9);
        let bowl = t::TASK.entity_index("bowl").unwrap() as u8;
        let mut kept = 0;
        obs.points.retain(|p| {
            p.entity != bowl || {
                kept += 1;
                kept < t::MIN_POINTS_PER_ENTITY
            }
        });
        let report = *det.evaluate(Some(&obs), slot(4));
        assert_eq!(report.input.unobserved_entities, 1 << bowl);
        assert_eq!(report.input.unobserved_relationships, 2);
        let observed: Vec<bool> = report.relationships.iter().map(|r| r.observed).collect();
        assert_eq!(observed, [true, false, false]);
        assert_eq!(det.episode_stats().unobserved_relationships, 3 + 3 + 2);
    }

    /// One episode through the loop on a mock clock; every report postcard-encoded.
    fn replay(det: &mut t::Detector) -> Vec<Vec<u8>> {
        let mut runner = Runner::for_task(MockClock::new(0), &t::TASK);
        let mut out = Vec::new();
        let mut buf = [0u8; t::TickReport::MAX_ENCODED_LEN];
        for seq in 1..=6_u64 {
            let mut obs = observation(seq, if seq % 2 == 0 { 0.9 } else { 0.2 });
            if seq == 3 {
                obs.importance = None; // the estimator's turn
            }
            let input = if seq == 4 { None } else { Some(&*obs) };
            let report = runner.tick(det, input);
            out.push(report.encode(&mut buf).unwrap().to_vec());
        }
        assert_eq!(runner.stats().ticks, 6);
        out
    }

    #[test]
    fn replaying_the_same_observations_gives_byte_identical_reports() {
        let mut det = detector(None);
        let first = replay(&mut det);
        det.reset();
        let second = replay(&mut det);
        let third = replay(&mut detector(None));
        assert_eq!(first, second);
        assert_eq!(first, third);
        // Not vacuous: the reports differ from tick to tick.
        assert_ne!(first[0], first[1]);
        let stale = t::TickReport::decode(&first[3]).unwrap();
        assert_eq!(stale.status, TickStatus::Stale);
        assert_eq!(stale.timing.release_ns, 3 * t::PERIOD_NS);
    }

    #[test]
    fn the_std_clock_loop_records_real_timing() {
        let mut det = detector(None);
        let mut runner = Runner::new(StdClock::new(), 1_000_000, 500_000);
        let obs = observation(1, 0.9);
        let report = *runner.tick(&mut *det, Some(&obs));
        assert!(report.timing.end_ns > report.timing.start_ns);
        assert_eq!(runner.stats().ticks, 1);
    }
}
