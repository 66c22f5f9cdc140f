//! Soaks: 3,000 ticks of the node at an accelerated rate (in CI), and 36,000 (an hour of
//! ticks at 10 Hz, accelerated; ignored: `cargo test --release -p rafail-node --test node
//! soak_36000 -- --ignored`), fed by a publisher faster
//! than the loop (overwrites), with pauses (stale ticks), episodes started by control messages
//! and by observations, and an alarm in every episode. The loop thread's heap allocations are
//! counted from its first tick to its last (none allowed), and the reports show that no latch
//! is ever lost: once an episode's alarm is reported, every later report of that episode
//! carries the same alarm, and every episode whose alarm observation was evaluated has one.
//! The live page and the recorder are attached throughout, with one page connection that reads
//! its events and one that never reads: the loop's allocations and latches are checked with
//! them, and both keep working.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use rafail_node::config::{Mode, ZenohSettings};
use rafail_node::record::RecorderTap;
use rafail_node::wire::{self, Command};
use rafail_node::{Hooks, LiveView, LoopProbe};

use crate::common::*;

/// Observations per episode. In every `ALARM_EVERY`-th episode the `persistence()`
/// observations up to `ALARM_SEQ` show gripper and cylinder with high importance (the last one
/// trips the latch); every other observation observes nothing. A debug build's detector costs about 0.25 s per evaluated relationship
/// (about 80 us for an observation of nothing), so evaluations are kept few.
const EPISODE_LEN: u64 = 40;
const ALARM_SEQ: u64 = 12;
const ALARM_EVERY: u32 = 3;

static LOOP_ALLOCATIONS: AtomicU64 = AtomicU64::new(u64::MAX);

fn probe_started() {
    crate::start_counting();
}

fn probe_finished() {
    LOOP_ALLOCATIONS.store(crate::stop_counting(), Ordering::SeqCst);
}

#[test]
fn a_3000_tick_soak_allocates_nothing_in_the_loop_and_never_loses_a_latch() {
    soak(3_000, 400.0);
}

#[test]
#[ignore = "an hour of 10 Hz ticks at 400 Hz (90 s); release build"]
fn soak_36000_ticks_allocates_nothing_in_the_loop_and_never_loses_a_latch() {
    soak(36_000, 400.0);
}

/// `ticks` ticks at `rate_hz` with the publisher below; checks every property in the module
/// docs and one report per tick.
fn soak(ticks: u64, rate_hz: f64) {
    let started = std::time::Instant::now();
    let port = free_port();
    let mut config = peer_config("soak", port, Some(rate_hz));
    config.timing.max_ticks = Some(ticks);
    let view = LiveView::serve("127.0.0.1:0".parse().unwrap()).unwrap();
    let scratch = Scratch::new("soak-record");
    let recording = scratch.path("soak.mcap");
    let recorder = RecorderTap::create(&recording).unwrap();
    let hooks = Hooks {
        on_publish: None,
        loop_probe: Some(LoopProbe {
            started: probe_started,
            finished: probe_finished,
        }),
        taps: vec![view.tap(), recorder.clone()],
    };
    let node = start_node(&config, hooks);
    let stalled = open_events(view.local_addr());
    let reader = {
        let mut stream = open_events(view.local_addr());
        std::thread::spawn(move || {
            let mut events = Vec::new();
            let _ = std::io::Read::read_to_end(&mut stream, &mut events);
            String::from_utf8_lossy(&events)
                .matches("event: tick\n")
                .count()
        })
    };
    let peer = Arc::new(Peer::new(
        &ZenohSettings::loopback(Mode::Peer, None, Some(port)),
        "soak",
    ));
    let done = Arc::new(AtomicBool::new(false));
    let publisher = {
        let (peer, done) = (peer.clone(), done.clone());
        std::thread::spawn(move || {
            let mut sent = 0_u64;
            let mut episode = 0_u32;
            'outer: loop {
                // Even episodes are started by a control message, odd ones by their first
                // observation.
                if episode.is_multiple_of(2) {
                    peer.command(Command::Start { episode });
                }
                for seq in 1..=EPISODE_LEN {
                    if done.load(Ordering::Relaxed) {
                        break 'outer;
                    }
                    let shown = seq > ALARM_SEQ - persistence() && seq <= ALARM_SEQ;
                    let importance = if seq > ALARM_SEQ - persistence() {
                        0.9
                    } else {
                        0.1
                    };
                    if shown && episode.is_multiple_of(ALARM_EVERY) {
                        peer.put(&observation(seq, Some(importance)), episode);
                        // The streak needs every shown observation evaluated (a debug build
                        // takes longer per evaluation than the pauses).
                        peer.wait_evaluated(episode, seq);
                    } else {
                        peer.put(&blind(seq, Some(importance)), episode);
                    }
                    sent += 1;
                    // Mostly faster than the loop (overwrites), sometimes a pause (stale);
                    // a pause after each alarm observation, so that the loop takes it.
                    let pause = if seq % 10 == 0 || shown { 40 } else { 2 };
                    std::thread::sleep(Duration::from_millis(pause));
                }
                episode += 1;
            }
            sent
        })
    };
    let budget = Duration::from_secs_f64(ticks as f64 / rate_hz * 3.0 + 60.0);
    assert!(
        eventually(budget, || node.is_finished()),
        "the soak did not finish"
    );
    done.store(true, Ordering::Relaxed);
    let sent = publisher.join().unwrap();
    let summary = node.wait().unwrap();
    let state = get_state(view.local_addr());
    drop(view);
    drop(stalled);
    let ticks_streamed = reader.join().unwrap();
    let recorded = recorder.finish().unwrap();
    assert_eq!(summary.ticks, ticks);
    assert_eq!(
        LOOP_ALLOCATIONS.load(Ordering::SeqCst),
        0,
        "heap allocations on the loop thread during {ticks} ticks"
    );
    let f = summary.faults;
    assert!(
        sent > 0 && f.accepted > 0 && summary.evaluated > 0,
        "{summary:?}"
    );
    assert!(f.episodes >= 3, "several episodes: {f:?}");
    // The page kept its last 30 s (300 ticks at the task's 10 Hz) and streamed every tick it
    // was given to the reading connection; the recorder wrote what it was handed.
    let history = state["ticks"].as_array().unwrap().len();
    assert_eq!(history as u64, ticks.min(300), "{}", state["deadline"]);
    assert!(
        ticks_streamed as u64 >= ticks / 2,
        "{ticks_streamed} ticks streamed"
    );
    assert!(
        recorded.frames > 0
            && recorded.ticks + recorded.dropped + summary.tap_messages_dropped >= ticks / 2,
        "{recorded:?}, {} missed by the taps",
        summary.tap_messages_dropped
    );
    assert!(f.stale_ticks > 0, "some stale ticks: {f:?}");
    assert_eq!(
        f.malformed + f.truncated + f.wrong_version + f.other_task,
        0
    );

    // No latch lost: per episode, the reports after the first one with an alarm all carry it;
    // the alarm is observation ALARM_SEQ's, and its report (when it arrived) has the alarm.
    std::thread::sleep(Duration::from_millis(200));
    let collected = peer.collected();
    assert!(
        collected.reports.len() as u64 > ticks / 2,
        "most reports arrived"
    );
    let mut episodes_with_alarm = 0;
    let mut current: Option<(Option<u32>, Option<rafail::runtime::report::Alarm>)> = None;
    for m in &collected.reports {
        if current.is_none_or(|(e, _)| e != m.episode) {
            current = Some((m.episode, None));
        }
        let (_, alarm) = current.as_mut().unwrap();
        match (*alarm, m.report.alarm) {
            (Some(kept), now) => assert_eq!(now, Some(kept), "latch lost in {:?}", m.episode),
            (None, Some(new)) => {
                assert_eq!(new.seq, ALARM_SEQ, "the alarm observation fired: {new:?}");
                *alarm = Some(new);
                episodes_with_alarm += 1;
            }
            (None, None) => assert!(
                !(m.report.status == rafail::runtime::report::TickStatus::Evaluated
                    && m.report.seq == ALARM_SEQ
                    && m.episode.is_some_and(|e| e.is_multiple_of(ALARM_EVERY))),
                "episode {:?} evaluated the alarm observation without an alarm",
                m.episode
            ),
        }
    }
    assert!(episodes_with_alarm >= 2, "alarms in several episodes");
    assert!(
        f.episodes >= u64::from(ALARM_EVERY) * 2,
        "episodes with and without alarms: {f:?}"
    );
    // One alarm message per episode that had one (alarms are never dropped).
    let alarm_episodes: Vec<Option<u32>> = collected
        .alarms
        .iter()
        .map(|p| wire::decode_alarm(p).unwrap().episode)
        .collect();
    let mut unique = alarm_episodes.clone();
    unique.dedup();
    assert_eq!(unique, alarm_episodes, "one alarm message per episode");
    assert!(alarm_episodes.len() >= episodes_with_alarm - 1);
    // One report per tick: every tick's report was published (none replaced in the outbox).
    assert_eq!(f.reports_dropped, 0, "{f:?}");
    println!(
        "soak: {ticks} ticks at {rate_hz} Hz in {:.1} s: {} evaluated, {} episodes, {} with an alarm, worst response {:.2} ms, loop allocations 0, tap messages missed {}; {f:?}",
        started.elapsed().as_secs_f64(),
        summary.evaluated,
        f.episodes,
        episodes_with_alarm,
        summary.deadline.worst_response_ns as f64 / 1e6,
        summary.tap_messages_dropped
    );
}

/// A connection to the page's event stream, its request sent.
fn open_events(addr: std::net::SocketAddr) -> std::net::TcpStream {
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    std::io::Write::write_all(&mut stream, b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    stream
}

/// The page's `/state` document.
fn get_state(addr: std::net::SocketAddr) -> serde_json::Value {
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    std::io::Write::write_all(&mut stream, b"GET /state HTTP/1.1\r\n\r\n").unwrap();
    let mut response = String::new();
    std::io::Read::read_to_string(&mut stream, &mut response).unwrap();
    let body = response.split_once("\r\n\r\n").unwrap().1;
    serde_json::from_str(body).unwrap()
}
