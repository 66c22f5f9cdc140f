//! A stored episode replayed through the node (zenoh, slot, fixed-rate loop) against
//! `rafail run`'s loop on the same episode: the same verdict, alarm step and relationship, and
//! for every observation the node evaluated the same scores, decisions and input report.

use std::time::Duration;

use rafail::pickplace;
use rafail::runtime::report::{TickReport, TickStatus};
use rafail_node::config::{Mode, ZenohSettings};
use rafail_node::replay::{self, Labels, ReplayConfig, ReplayOutcome};
use rafail_node::wire;

use crate::common::*;

/// `rafail run`'s verdict line for the reference reports.
fn run_verdict(reports: &[TickReport<R>]) -> String {
    match reports.last().and_then(|r| r.alarm) {
        Some(alarm) => format!(
            "FAILURE at step {} (relationship {}, score/threshold {:.2})",
            alarm.tick,
            pickplace::TASK.relationships[usize::from(alarm.relationship)].name,
            alarm.ratio
        ),
        None => "no alarm".to_owned(),
    }
}

/// Checks every report of `episode` the node evaluated against the reference of its step;
/// returns how many there were. Once the node has skipped an observation (a paced replay's
/// slot may drop one when the machine stalls a whole period), its moving averages, streaks
/// and progress peak have seen a different history from the reference's: from then on only
/// what each observation gives on its own (scores, observations, importances, progress, input)
/// is compared, not the decisions.
fn compare(outcome: &ReplayOutcome, episode: u32, reference: &[TickReport<R>]) -> usize {
    let mut evaluated = 0;
    let mut next_seq = 1;
    let mut skipped = false;
    for payload in &outcome.reports {
        let message = wire::decode_report::<R>(payload).expect("a valid report");
        if message.episode != Some(episode) || message.report.status != TickStatus::Evaluated {
            continue;
        }
        let node = &message.report;
        skipped |= node.seq != next_seq;
        next_seq = node.seq + 1;
        let step = usize::try_from(node.seq - 1).unwrap();
        let want = &reference[step];
        assert_eq!(node.seq, want.seq, "step {step}");
        let own = |r: &TickReport<R>| r.relationships.map(|x| (x.observed, x.score, x.importance));
        assert_eq!(own(node), own(want), "step {step}: relationships");
        assert_eq!(
            node.progress.to_bits(),
            want.progress.to_bits(),
            "step {step}: progress"
        );
        assert_eq!(
            (node.progress_source, node.importance_source),
            (want.progress_source, want.importance_source),
            "step {step}: sources"
        );
        assert_eq!(node.input, want.input, "step {step}: input");
        if !skipped {
            assert_eq!(
                node.relationships, want.relationships,
                "step {step}: decisions"
            );
            assert_eq!(node.fired, want.fired, "step {step}: fired");
            assert_eq!(
                node.alarm
                    .map(|a| (a.seq, a.relationship, a.ratio.to_bits())),
                want.alarm
                    .map(|a| (a.seq, a.relationship, a.ratio.to_bits())),
                "step {step}: latched alarm"
            );
        }
        evaluated += 1;
    }
    evaluated
}

#[test]
fn a_replayed_episode_gives_rafail_runs_verdict_alarm_step_and_scores() {
    let dir = Scratch::new("equivalence");
    let store = dir.path("episodes.zarr");
    write_store(&store, &[(10, Some(4)), (8, None)]);
    let model = bundle_bytes(3);
    let port = free_port();
    let node = start_node(&peer_config("equiv", port, Some(50.0)), Default::default());
    let config = ReplayConfig {
        robot: "equiv".to_owned(),
        zenoh: ZenohSettings::loopback(Mode::Peer, None, Some(port)),
        labels: Labels::Store,
        lockstep: true,
        wait_for_node: TIMEOUT,
        ..ReplayConfig::default()
    };

    // Episode 0 with the store's labels: the rule holds from step 4, so the alarm comes
    // `persistence - 1` steps later, as `rafail run` finds it.
    let reference = run_reference(&store, 0, &model, true);
    let run_alarm = reference
        .last()
        .unwrap()
        .alarm
        .expect("rafail run raises an alarm");
    assert_eq!(run_alarm.tick, 4 + persistence() - 1);
    let outcome = replay::replay(&store, 0, None, &config).unwrap();
    assert!(outcome.completed, "the node reported the last observation");
    assert_eq!((outcome.sent, outcome.timeouts), (10, 0));
    assert_eq!(outcome.verdict(), run_verdict(&reference));
    let alarm = outcome.alarm.as_ref().unwrap();
    assert_eq!(alarm.step, run_alarm.tick);
    assert_eq!(alarm.alarm.relationship, run_alarm.relationship);
    assert!(
        alarm.message_received,
        "the alarm message arrived on .../alarm"
    );
    // Lockstep: every observation was evaluated, none overwritten.
    assert_eq!(compare(&outcome, 0, &reference), 10);
    assert_eq!(outcome.node_faults.unwrap().overwritten, 0);

    // Episode 1 with the estimator's labels, paced at 25 Hz against the node's 50 Hz (not
    // lockstep): every observation the node evaluated matches, and so does the verdict when
    // none was overwritten (the slot may drop one if the machine stalls a whole period).
    let reference = run_reference(&store, 1, &model, false);
    let paced = ReplayConfig {
        labels: Labels::Estimator,
        lockstep: false,
        rate_hz: Some(25.0),
        episode_id: Some(7),
        ..config
    };
    let before = node.faults().overwritten;
    let outcome = replay::replay(&store, 1, Some("pickplace"), &paced).unwrap();
    assert!(outcome.completed);
    assert_eq!(outcome.episode_id, 7);
    let evaluated = compare(&outcome, 7, &reference);
    let overwritten = outcome.node_faults.unwrap().overwritten - before;
    assert_eq!(evaluated as u64 + overwritten, 8);
    if overwritten == 0 {
        assert_eq!(outcome.verdict(), run_verdict(&reference));
    }
    let summary = node.stop().unwrap();
    assert_eq!(summary.faults.episodes, 2);
    assert!(summary.ticks > 0);
}

#[test]
fn replay_refuses_a_missing_episode_and_a_missing_node() {
    let dir = Scratch::new("replay-errors");
    let store = dir.path("episodes.zarr");
    write_store(&store, &[(3, None)]);
    let config = ReplayConfig {
        robot: "nobody".to_owned(),
        zenoh: ZenohSettings::loopback(Mode::Peer, None, Some(free_port())),
        wait_for_node: Duration::from_millis(300),
        ..ReplayConfig::default()
    };
    let err = replay::replay(&store, 5, None, &config).unwrap_err().0;
    assert!(
        err.contains("episode 5 does not exist (the store has 1)"),
        "{err}"
    );
    let err = replay::replay(&store, 0, None, &config).unwrap_err().0;
    assert!(
        err.contains("no node subscribed to `rafail/nobody/pickplace/obs`"),
        "{err}"
    );
}
