//! Every fault the node survives, each counted in its reports, and the node still evaluating
//! good observations afterwards.

use std::time::Duration;

use rafail::runtime::report::TickStatus;
use rafail::{pickplace, pouring};
use rafail_node::config::{LoopSettings, Mode, NodeConfig, ZenohSettings};
use rafail_node::wire::{self, Command, Faults, Kind, SCHEMA_VERSION};
use zenoh::Wait;

use crate::common::*;

#[test]
fn malformed_truncated_wrong_version_and_other_task_payloads_are_counted() {
    let port = free_port();
    let node = start_node(
        &peer_config("faults-wire", port, Some(50.0)),
        Default::default(),
    );
    let peer = Peer::new(
        &ZenohSettings::loopback(Mode::Peer, None, Some(port)),
        "faults-wire",
    );
    peer.put(&blind(1, None), 0);
    assert!(peer.wait_evaluated(0, 1));

    let good = {
        let mut buf = vec![0; wire::observation_max_len(pickplace::OBSERVATION_POINTS, R)];
        let n =
            wire::encode_observation(&blind(2, None), pickplace::SPEC_HASH, 0, &mut buf).unwrap();
        buf.truncate(n);
        buf
    };
    // Truncated three ways: inside the header, inside the fields, inside the points.
    peer.put_raw(&good[..1]);
    peer.put_raw(&good[..20]);
    peer.put_raw(&good[..good.len() - 5]);
    // Malformed: garbage, trailing bytes, a report's kind byte on the observation key.
    peer.put_raw(&[
        SCHEMA_VERSION,
        Kind::Observation as u8,
        0xff,
        0xff,
        0xff,
        0xff,
        0xff,
        0xff,
        0xff,
        0xff,
        0xff,
        0xff,
        0x7f,
    ]);
    let mut trailing = good.clone();
    trailing.push(0);
    peer.put_raw(&trailing);
    let mut kind = good.clone();
    kind[1] = Kind::Report as u8;
    peer.put_raw(&kind);
    // Another schema version.
    let mut version = good.clone();
    version[0] = SCHEMA_VERSION + 1;
    peer.put_raw(&version);
    // Observations for another task: pouring's spec hash, and pouring's own observation.
    peer.put_for(&blind(2, None), 0, pouring::SPEC_HASH);
    let mut pour = Box::<pouring::Observation>::default();
    pour.clear(2, 0);
    let mut buf = vec![0; wire::observation_max_len(8, pouring::RELATIONSHIPS)];
    let n = wire::encode_observation(&*pour, pouring::SPEC_HASH, 0, &mut buf).unwrap();
    peer.put_raw(&buf[..n]);
    // A control message for another task, and a truncated one: not applied.
    let mut ctl = [0; wire::CONTROL_MAX_LEN];
    let n = wire::encode_control(pouring::SPEC_HASH, Command::Reset, &mut ctl).unwrap();
    let control = peer
        .session
        .declare_publisher(node.keys().control.clone())
        .wait()
        .unwrap();
    control.put(&ctl[..n]).wait().unwrap();
    control.put(&ctl[..3]).wait().unwrap();
    // And the good observation still goes through.
    peer.put_raw(&good);
    assert!(
        peer.wait_evaluated(0, 2),
        "the node evaluates after the bad payloads"
    );
    assert!(peer.wait_for(TIMEOUT, |c| {
        c.reports.last().is_some_and(|m| m.faults.received == 11)
    }));
    let f = peer.last().faults;
    assert_eq!(
        (
            f.received,
            f.accepted,
            f.truncated,
            f.malformed,
            f.wrong_version,
            f.other_task
        ),
        (11, 2, 4, 3, 1, 3),
        "{f:?}"
    );
    assert_eq!(
        (f.controls, f.episodes),
        (0, 1),
        "the bad controls were not applied"
    );
    assert_eq!(peer.last().episode, Some(0));
    node.stop().unwrap();
}

#[test]
fn duplicate_out_of_order_and_old_episode_observations_are_refused() {
    let port = free_port();
    let node = start_node(
        &peer_config("faults-seq", port, Some(50.0)),
        Default::default(),
    );
    let peer = Peer::new(
        &ZenohSettings::loopback(Mode::Peer, None, Some(port)),
        "faults-seq",
    );
    peer.command(Command::Start { episode: 3 });
    for seq in [1, 2, 2, 1, 3, 3] {
        peer.put(&blind(seq, None), 3);
    }
    assert!(peer.wait_evaluated(3, 3));
    // Episode 4 starts by its first observation; episode 3 is then old.
    peer.put(&blind(1, None), 4);
    peer.put(&blind(4, None), 3);
    peer.put(&blind(2, None), 4);
    assert!(peer.wait_evaluated(4, 2));
    assert!(peer.wait_for(TIMEOUT, |c| {
        c.reports.last().is_some_and(|m| m.faults.received == 9)
    }));
    let last = peer.last();
    let f = last.faults;
    assert_eq!(
        (
            f.received,
            f.accepted,
            f.duplicate,
            f.out_of_order,
            f.old_episode
        ),
        (9, 5, 2, 1, 1),
        "{f:?}"
    );
    assert_eq!((f.episodes, f.controls), (2, 1));
    assert_eq!(last.episode, Some(4));
    // No report ever went backwards in sequence within an episode.
    let reports = peer.collected().reports;
    for pair in reports.windows(2) {
        if pair[0].episode == pair[1].episode {
            assert!(pair[1].report.seq >= pair[0].report.seq, "{pair:?}");
        }
    }
    node.stop().unwrap();
}

#[test]
fn a_publisher_that_stops_makes_stale_ticks_and_a_gap_and_the_latch_holds() {
    let port = free_port();
    let mut config = peer_config("faults-stale", port, Some(50.0));
    config.timing.stale_after_ticks = 5;
    let node = start_node(&config, Default::default());
    let peer = Peer::new(
        &ZenohSettings::loopback(Mode::Peer, None, Some(port)),
        "faults-stale",
    );
    // Importance 0.9: the first `persistence` observations fire the latch (the next two
    // observe nothing).
    let fires_at = persistence();
    let last_seq = fires_at + 2;
    for seq in 1..=fires_at {
        peer.put(&observation(seq, Some(0.9)), 1);
        assert!(peer.wait_evaluated(1, seq));
    }
    for seq in fires_at + 1..=last_seq {
        peer.put(&blind(seq, Some(0.9)), 1);
        assert!(peer.wait_evaluated(1, seq));
    }
    let fired = peer.last().report.alarm.expect("the alarm fired");
    assert_eq!(fired.seq, fires_at);
    // The publisher stops: stale ticks, one gap, the alarm kept on every stale report.
    assert!(peer.wait_for(TIMEOUT, |c| {
        c.reports
            .last()
            .is_some_and(|m| m.faults.stale_streak >= 15)
    }));
    let reports = peer.collected().reports;
    let after = reports
        .iter()
        .position(|m| m.report.seq == last_seq)
        .unwrap();
    let stale: Vec<_> = reports[after..]
        .iter()
        .filter(|m| m.report.status == TickStatus::Stale)
        .collect();
    assert!(stale.len() >= 10);
    assert!(
        stale.iter().all(|m| m.report.alarm == Some(fired)),
        "latch kept"
    );
    assert!(stale.iter().all(|m| m.report.seq == last_seq));
    let f = peer.last().faults;
    assert_eq!(f.stale_gaps, 1);
    assert!(f.stale_ticks >= 15);
    // It comes back: evaluated again, the streak ends, still one gap, still the first alarm.
    peer.put(&blind(last_seq + 1, Some(0.9)), 1);
    assert!(peer.wait_for(TIMEOUT, |c| {
        c.reports.iter().any(|m| {
            m.report.seq == last_seq + 1
                && m.report.status == TickStatus::Evaluated
                && m.faults.stale_streak == 0
        })
    }));
    let last = peer.last();
    assert_eq!(last.faults.stale_gaps, 1);
    assert_eq!(last.report.alarm, Some(fired));
    node.stop().unwrap();
}

#[test]
fn a_burst_faster_than_the_loop_is_newest_wins_with_every_overwrite_counted() {
    let port = free_port();
    // The real rate: 10 Hz.
    let node = start_node(&peer_config("faults-burst", port, None), Default::default());
    let peer = Peer::new(
        &ZenohSettings::loopback(Mode::Peer, None, Some(port)),
        "faults-burst",
    );
    // 40 observations in well under a second (a 1 kHz burst).
    for seq in 1..=40 {
        peer.put(&blind(seq, None), 0);
        std::thread::sleep(Duration::from_millis(1));
    }
    assert!(peer.wait_evaluated(0, 40), "the newest observation wins");
    let summary = node.stop().unwrap();
    let f: Faults = summary.faults;
    assert_eq!(f.accepted, 40);
    assert!(
        f.overwritten >= 20,
        "at 10 Hz most of a 1 kHz burst is overwritten: {f:?}"
    );
    // Every accepted observation was evaluated or overwritten, none lost otherwise.
    assert_eq!(summary.evaluated + f.overwritten, f.accepted, "{summary:?}");
}

#[test]
fn the_router_going_away_and_coming_back_is_survived_and_counted() {
    let router_port = free_port();
    let router_settings = ZenohSettings {
        mode: None,
        ..ZenohSettings::loopback(Mode::Peer, Some(router_port), None)
    };
    let open_router = || {
        let mut config = router_settings.to_zenoh().unwrap();
        config.insert_json5("mode", "\"router\"").unwrap();
        // The port was just closed: retry binding it for a while.
        let mut tries = 0;
        loop {
            match zenoh::open(config.clone()).wait() {
                Ok(session) => return session,
                Err(_) if tries < 50 => {
                    tries += 1;
                    std::thread::sleep(Duration::from_millis(100));
                }
                Err(e) => panic!("router: {e}"),
            }
        }
    };
    let router = open_router();
    let client = ZenohSettings::loopback(Mode::Client, None, Some(router_port));
    let config = NodeConfig {
        robot: "faults-router".to_owned(),
        zenoh: client.clone(),
        timing: LoopSettings {
            rate_hz: Some(50.0),
            ..LoopSettings::default()
        },
        security: Default::default(),
    };
    let node = start_node(&config, Default::default());
    let peer = Peer::new(&client, "faults-router");
    for seq in 1..=3 {
        peer.put(&blind(seq, None), 0);
        assert!(peer.wait_evaluated(0, seq));
    }
    assert_eq!(node.faults().disconnects, 0);

    // The router goes away: the node notices, its input goes stale, it keeps ticking.
    router.close().wait().unwrap();
    drop(router);
    assert!(
        eventually(TIMEOUT, || node.faults().disconnects >= 1),
        "{:?}",
        node.faults()
    );
    assert!(eventually(TIMEOUT, || node.faults().stale_gaps >= 1));
    std::thread::sleep(Duration::from_millis(300));
    assert!(!node.is_finished());

    // It comes back on the same port: the node reconnects, its subscription is declared again
    // and observations flow (the publisher retries until one is evaluated).
    let router = open_router();
    assert!(
        eventually(TIMEOUT, || node.faults().reconnects >= 1),
        "{:?}",
        node.faults()
    );
    let mut seq = 4;
    let resumed = eventually(TIMEOUT, || {
        peer.put(&blind(seq, None), 0);
        seq += 1;
        std::thread::sleep(Duration::from_millis(50));
        peer.collected()
            .reports
            .iter()
            .any(|m| m.report.seq >= 4 && m.report.status == TickStatus::Evaluated)
    });
    assert!(
        resumed,
        "evaluating again after the reconnect: {:?}",
        node.faults()
    );
    let summary = node.stop().unwrap();
    let f = summary.faults;
    assert!(f.disconnects >= 1 && f.reconnects >= 1, "{f:?}");
    assert!(f.stale_gaps >= 1 && f.stale_ticks >= 5, "{f:?}");
    drop(peer);
    router.close().wait().unwrap();
}
