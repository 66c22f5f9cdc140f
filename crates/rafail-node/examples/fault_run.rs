//! A wall-clock run of the node with faults, for the README's figures:
//! `cargo run --release -p rafail-node --example fault_run -- [MINUTES] [SEED]` (default 30).
//!
//! A zenoh router on loopback; the node (pickplace, a random bundle whose thresholds are tiny so
//! that every episode alarms once importance rises) as a client of it at the task's 10 Hz; a
//! publisher client sending 60-observation episodes at 10 Hz with random faults: dropped,
//! duplicated, reordered and truncated observations; the publisher killed and restarted (a new
//! session) every few minutes and the router restarted every few minutes. A monitor client
//! counts alarms. At the end the node's summary and counters are printed.

use std::time::{Duration, Instant};

use rafail::pickplace as t;
use rafail::runtime::bundle::Bundle;
use rafail::runtime::prng::SplitMix64;
use rafail::runtime::synthetic::{self, SceneSpec};
use rafail_node::config::{LoopSettings, Mode, NodeConfig, ZenohSettings};
use rafail_node::wire::{self, Command};
use rafail_node::{Hooks, Keys, Node};
use zenoh::Wait;

const ROBOT: &str = "fault-run";
const EPISODE_LEN: u64 = 60;
/// Importance rises (and the tiny thresholds make the relationship fire) from this step on.
const RISE: u64 = 30;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

fn open_router(port: u16) -> zenoh::Session {
    let settings = ZenohSettings {
        mode: None,
        ..ZenohSettings::loopback(Mode::Peer, Some(port), None)
    };
    let mut config = settings.to_zenoh().expect("router config");
    config
        .insert_json5("mode", "\"router\"")
        .expect("router mode");
    for _ in 0..100 {
        if let Ok(session) = zenoh::open(config.clone()).wait() {
            return session;
        }
        // The port was just closed: retry binding it.
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("cannot reopen the router on port {port}");
}

fn client(port: u16) -> zenoh::Session {
    let config = ZenohSettings::loopback(Mode::Client, None, Some(port))
        .to_zenoh()
        .expect("client config");
    zenoh::open(config).wait().expect("client session")
}

fn observation(seq: u64, episode: u32) -> Vec<u8> {
    let importance = if seq >= RISE { 0.9 } else { 0.1 };
    let spec = SceneSpec {
        points_per_entity: 40,
        background: 20,
        radius: 0.04,
        importance: Some(importance),
        progress: Some(seq as f32 / EPISODE_LEN as f32),
    };
    let mut o = Box::<t::Observation>::default();
    synthetic::fill(&mut o, &t::TASK, &spec, 11, seq, seq * 100_000_000);
    let mut buf = vec![0; wire::observation_max_len(t::OBSERVATION_POINTS, t::RELATIONSHIPS)];
    let n = wire::encode_observation(&*o, t::SPEC_HASH, episode, &mut buf).expect("encodes");
    buf.truncate(n);
    buf
}

fn control(command: Command) -> Vec<u8> {
    let mut buf = [0; wire::CONTROL_MAX_LEN];
    let n = wire::encode_control(t::SPEC_HASH, command, &mut buf).expect("encodes");
    buf[..n].to_vec()
}

/// What the publisher did, for the final line.
#[derive(Debug, Default)]
struct Sent {
    observations: u64,
    dropped: u64,
    duplicated: u64,
    reordered: u64,
    truncated: u64,
    publisher_restarts: u64,
    router_restarts: u64,
    episodes: u64,
}

fn main() {
    let mut args = std::env::args().skip(1);
    let minutes: f64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(30.0);
    let seed: u64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(7);
    let mut rng = SplitMix64::new(seed);
    let port = free_port();
    let mut router = Some(open_router(port));

    let mut bundle = Bundle::random(&t::TASK, 3);
    for threshold in &mut bundle.thresholds {
        *threshold = 1e-12;
    }
    let config = NodeConfig {
        robot: ROBOT.to_owned(),
        zenoh: ZenohSettings::loopback(Mode::Client, None, Some(port)),
        timing: LoopSettings::default(),
        security: Default::default(),
    };
    let node = Node::start(&bundle.to_bytes(), &config, Hooks::default()).expect("node");
    let keys = Keys::new(ROBOT, t::TASK.name).expect("keys");

    let monitor = client(port);
    let alarms = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let counted = alarms.clone();
    let _alarm_subscriber = monitor
        .declare_subscriber(keys.alarm.clone())
        .callback(move |_| {
            counted.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        })
        .wait()
        .expect("alarm subscriber");

    let mut publisher = Some(client(port));
    let mut sent = Sent::default();
    let started = Instant::now();
    let end = started + Duration::from_secs_f64(minutes * 60.0);
    let period = Duration::from_millis(100);
    let mut next_publisher_kill = started + Duration::from_secs(150);
    let mut next_router_restart = started + Duration::from_secs(270);
    let mut episode = 0_u32;
    let mut held: Option<Vec<u8>> = None;
    println!("fault run: {minutes} min, seed {seed}, router on tcp/127.0.0.1:{port}");
    while Instant::now() < end {
        let session = publisher.as_ref().expect("a publisher");
        let put = |session: &zenoh::Session, key: &str, bytes: &[u8]| {
            // A put during a router restart fails: that is one of the faults.
            let _ = session.put(key, bytes).wait();
        };
        put(session, &keys.control, &control(Command::Start { episode }));
        sent.episodes += 1;
        for seq in 1..=EPISODE_LEN {
            let tick = Instant::now();
            let payload = observation(seq, episode);
            let roll = rng.next_u64() % 100;
            match roll {
                0..=2 => sent.dropped += 1,
                3..=5 => {
                    put(session, &keys.obs, &payload);
                    put(session, &keys.obs, &payload);
                    sent.duplicated += 1;
                }
                6..=8 if held.is_none() => {
                    held = Some(payload);
                    sent.reordered += 1;
                }
                9..=10 => {
                    let cut = (rng.next_u64() as usize) % payload.len();
                    put(session, &keys.obs, &payload[..cut]);
                    sent.truncated += 1;
                }
                _ => put(session, &keys.obs, &payload),
            }
            if roll > 8
                && let Some(late) = held.take()
            {
                put(session, &keys.obs, &late);
            }
            sent.observations += 1;
            std::thread::sleep(period.saturating_sub(tick.elapsed()));
        }
        episode += 1;
        let now = Instant::now();
        if now >= next_publisher_kill {
            // The publisher dies and comes back with a new session.
            drop(publisher.take());
            std::thread::sleep(Duration::from_secs(2));
            publisher = Some(client(port));
            sent.publisher_restarts += 1;
            next_publisher_kill = now + Duration::from_secs(150 + rng.next_u64() % 60);
        }
        if now >= next_router_restart {
            drop(router.take());
            std::thread::sleep(Duration::from_secs(1));
            router = Some(open_router(port));
            sent.router_restarts += 1;
            next_router_restart = now + Duration::from_secs(270 + rng.next_u64() % 60);
        }
    }
    std::thread::sleep(Duration::from_secs(1));
    let summary = node.stop().expect("node stops");
    drop(router);
    println!(
        "after {:.1} min: sent {sent:?}; alarms seen by the monitor {}",
        started.elapsed().as_secs_f64() / 60.0,
        alarms.load(std::sync::atomic::Ordering::Relaxed)
    );
    println!(
        "node: {} ticks, {} evaluated, worst response {:.2} ms, {} deadline misses; {:?}",
        summary.ticks,
        summary.evaluated,
        summary.deadline.worst_response_ns as f64 / 1e6,
        summary.faults.deadline_misses,
        summary.faults
    );
}
