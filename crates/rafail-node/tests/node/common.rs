//! Shared helpers: free loopback ports, scratch directories, synthetic episode stores, bundles
//! with known alarms, a test publisher and a report collector.
#![allow(dead_code)]

use std::path::Path;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use rafail::pickplace;
use rafail::runtime::bundle::Bundle;
use rafail::runtime::synthetic::{self, SceneSpec};
use rafail_data::{Episode, StoreLayout, StoreWriter, ZarrFormat};
use rafail_node::config::{LoopSettings, Mode, NodeConfig, ZenohSettings};
use rafail_node::wire::{self, Command, ReportMessage};
use rafail_node::{Hooks, Keys, Node};
use zenoh::Wait;

/// Generous: the CI machine has 2 cores and runs other builds.
pub const TIMEOUT: Duration = Duration::from_secs(30);

pub type Obs = pickplace::Observation;
pub const R: usize = pickplace::RELATIONSHIPS;

/// A loopback port that was free a moment ago.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

#[path = "../../../../tests/support/scratch.rs"]
mod scratch;
pub use scratch::Scratch;

/// A pickplace bundle (seeded random weights) whose thresholds are tiny: every observed
/// relationship scores above its threshold, so a relationship fires once its importance is
/// above 0 (the spec's weight) or above `theta_imp` (0.5, a gate) on [`persistence`] consecutive
/// evaluated observations. The importance a test sends decides the alarm step.
pub fn bundle_bytes(seed: u64) -> Vec<u8> {
    let mut bundle = Bundle::random(&pickplace::TASK, seed);
    for t in &mut bundle.thresholds {
        *t = 1e-12;
    }
    bundle.to_bytes()
}

/// Consecutive evaluated observations whose rule holds before a relationship fires (the
/// pickplace spec's `detection.persistence_ticks`).
pub fn persistence() -> u64 {
    u64::from(pickplace::TASK.detection.persistence_ticks)
}

/// A small scene: each entity well above `min_points_per_entity`, some background.
pub fn small_scene(importance: Option<f32>) -> SceneSpec {
    SceneSpec {
        points_per_entity: 40,
        background: 20,
        radius: 0.04,
        importance,
        progress: Some(0.5),
    }
}

/// Points kept of an entity that is to be unobserved (below `min_points_per_entity`).
const UNOBSERVED_POINTS: usize = 4;

/// Keeps every point of the first `observed` entities and of the background, and only
/// [`UNOBSERVED_POINTS`] of each other entity.
fn limit(o: &mut Obs, observed: usize) {
    let mut kept = [0_usize; pickplace::ENTITIES];
    o.points.retain(|p| {
        let e = usize::from(p.entity);
        if e >= observed && e < pickplace::ENTITIES {
            kept[e] += 1;
            kept[e] <= UNOBSERVED_POINTS
        } else {
            true
        }
    });
}

/// A synthetic pickplace observation whose first `observed` entities are observed (0: no
/// relationship is evaluated, 2: only gripper-cylinder, 3: all three).
pub fn scene(seq: u64, importance: Option<f32>, observed: usize) -> Box<Obs> {
    let mut o = Box::<Obs>::default();
    synthetic::fill(
        &mut o,
        &pickplace::TASK,
        &small_scene(importance),
        11,
        seq,
        seq * 1_000,
    );
    limit(&mut o, observed);
    o
}

/// The tests' usual observation: gripper and cylinder observed, the bowl not, so one
/// relationship (gripper-cylinder) is evaluated. A debug build of the detector costs about
/// 0.4 s per evaluated relationship (the runtime's kernels are instantiated in this crate,
/// unoptimised), so the tests keep evaluations few.
pub fn observation(seq: u64, importance: Option<f32>) -> Box<Obs> {
    scene(seq, importance, 2)
}

/// An observation in which nothing is observed (cheap: no relationship is evaluated).
pub fn blind(seq: u64, importance: Option<f32>) -> Box<Obs> {
    scene(seq, importance, 0)
}

/// Writes a pickplace store of `episodes` (steps, alarm step): synthetic scenes with gripper
/// and cylinder observed (as [`observation`]), importance 0 for every relationship before the
/// alarm step (nothing can fire: weighted by 0, or gated out) and 0.9 from it on (`None`:
/// never).
pub fn write_store(path: &Path, episodes: &[(usize, Option<usize>)]) {
    let spec = small_scene(None);
    let points = spec.points_per_entity * 2 + UNOBSERVED_POINTS + spec.background;
    let layout = StoreLayout {
        task: "pickplace".into(),
        entities: pickplace::TASK
            .entities
            .iter()
            .map(|e| e.name.to_string())
            .collect(),
        relationships: R,
        fps: 10.0,
        points_per_frame: points,
        image_hw: None,
        depth_hw: None,
        ground_truth: true,
        policy_heads: false,
        zarr_format: ZarrFormat::V3,
        rollout_modes: None,
    };
    let mut writer = StoreWriter::create(path, layout).unwrap();
    let mut o = Box::<Obs>::default();
    for (e, &(steps, alarm)) in episodes.iter().enumerate() {
        let mut episode = Episode {
            steps,
            point_cloud: Vec::new(),
            point_entity: Vec::new(),
            state: Vec::new(),
            img: None,
            depth: None,
            success: alarm.is_none(),
            failure_step: alarm.map_or(-1, |s| s as i64),
            failure_relationship: if alarm.is_some() { 0 } else { -1 },
            progress: Some(Vec::new()),
            importance: Some(Vec::new()),
            variation: Default::default(),
            policy_progress: None,
            policy_importance: None,
        };
        for step in 0..steps {
            synthetic::fill(
                &mut o,
                &pickplace::TASK,
                &spec,
                100 + e as u64,
                step as u64,
                0,
            );
            limit(&mut o, 2);
            assert_eq!(o.points.len(), points);
            for p in &o.points {
                episode.point_cloud.push(p.xyz);
                episode.point_entity.push(p.entity);
            }
            let pos = o.ee_pose.position;
            let q = o.ee_pose.orientation;
            episode
                .state
                .push([pos[0], pos[1], pos[2], q[0], q[1], q[2], q[3], o.gripper]);
            let progress = step as f32 / steps as f32;
            episode.progress.as_mut().unwrap().push(progress);
            let imp = if alarm.is_some_and(|a| step >= a) {
                0.9
            } else {
                0.0
            };
            episode.importance.as_mut().unwrap().extend([imp; R]);
        }
        writer.append(&episode).unwrap();
    }
    writer.finish().unwrap();
}

/// A node configuration for `robot`: loopback, listening on `port` as a peer.
pub fn peer_config(robot: &str, port: u16, rate_hz: Option<f64>) -> NodeConfig {
    NodeConfig {
        robot: robot.to_owned(),
        zenoh: ZenohSettings::loopback(Mode::Peer, Some(port), None),
        timing: LoopSettings {
            rate_hz,
            ..LoopSettings::default()
        },
        security: Default::default(),
    }
}

/// Starts a node or fails the test with the node's message.
pub fn start_node(config: &NodeConfig, hooks: Hooks) -> Node {
    Node::start(&bundle_bytes(3), config, hooks).unwrap_or_else(|e| panic!("node: {e}"))
}

/// Polls `condition` every 10 ms until it holds or `timeout` passes.
pub fn eventually(timeout: Duration, mut condition: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    loop {
        if condition() {
            return true;
        }
        if Instant::now() >= deadline {
            return false;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Collects the decoded reports of a node (and raw alarm payloads).
#[derive(Clone, Default)]
pub struct Collected {
    pub reports: Vec<ReportMessage<R>>,
    pub alarms: Vec<Vec<u8>>,
}

/// A test-side zenoh session beside a node: publishes observations and control messages,
/// collects the node's reports and alarms.
pub struct Peer {
    pub session: zenoh::Session,
    keys: Keys,
    obs: zenoh::pubsub::Publisher<'static>,
    control: zenoh::pubsub::Publisher<'static>,
    seen: Arc<(Mutex<Collected>, Condvar)>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl Peer {
    /// A session with `settings` for the keys of `robot`/pickplace, waiting (up to
    /// [`TIMEOUT`]) until a node subscribes to the observations.
    pub fn new(settings: &ZenohSettings, robot: &str) -> Peer {
        Self::with_wait(settings, robot, true)
    }

    pub fn with_wait(settings: &ZenohSettings, robot: &str, wait: bool) -> Peer {
        Self::from_config(settings.to_zenoh().unwrap(), robot, wait)
    }

    /// A session opened with a ready zenoh configuration (see [`Peer::with_wait`]).
    pub fn from_config(config: zenoh::Config, robot: &str, wait: bool) -> Peer {
        let session = zenoh::open(config).wait().unwrap();
        let keys = Keys::new(robot, "pickplace").unwrap();
        let seen = Arc::new((Mutex::new(Collected::default()), Condvar::new()));
        let s = seen.clone();
        let reports = session
            .declare_subscriber(keys.report.clone())
            .callback(move |sample| {
                let payload = sample.payload().to_bytes();
                let message = wire::decode_report::<R>(&payload).expect("a valid report");
                s.0.lock().unwrap().reports.push(message);
                s.1.notify_all();
            })
            .wait()
            .unwrap();
        let s = seen.clone();
        let alarms = session
            .declare_subscriber(keys.alarm.clone())
            .callback(move |sample| {
                s.0.lock()
                    .unwrap()
                    .alarms
                    .push(sample.payload().to_bytes().into_owned());
                s.1.notify_all();
            })
            .wait()
            .unwrap();
        let obs = session.declare_publisher(keys.obs.clone()).wait().unwrap();
        let control = session
            .declare_publisher(keys.control.clone())
            .wait()
            .unwrap();
        let peer = Peer {
            session,
            keys,
            obs,
            control,
            seen,
            _subscribers: vec![reports, alarms],
        };
        if wait {
            assert!(
                eventually(TIMEOUT, || peer.node_subscribed()),
                "no node subscribed to {}",
                peer.keys.obs
            );
            assert!(
                peer.wait_for(TIMEOUT, |c| !c.reports.is_empty()),
                "no reports from the node"
            );
        }
        peer
    }

    pub fn node_subscribed(&self) -> bool {
        self.obs
            .matching_status()
            .wait()
            .is_ok_and(|s| s.matching())
    }

    /// Publishes raw bytes on the observation key.
    pub fn put_raw(&self, payload: &[u8]) {
        self.obs.put(payload).wait().unwrap();
    }

    /// Publishes an observation of `episode`.
    pub fn put(&self, observation: &Obs, episode: u32) {
        self.put_for(observation, episode, pickplace::SPEC_HASH);
    }

    /// Publishes an observation with another spec hash.
    pub fn put_for(&self, observation: &Obs, episode: u32, task_hash: u64) {
        let mut buf = vec![0; wire::observation_max_len(pickplace::OBSERVATION_POINTS, R)];
        let n = wire::encode_observation(observation, task_hash, episode, &mut buf).unwrap();
        self.put_raw(&buf[..n]);
    }

    /// Publishes a control command.
    pub fn command(&self, command: Command) {
        let mut buf = [0; wire::CONTROL_MAX_LEN];
        let n = wire::encode_control(pickplace::SPEC_HASH, command, &mut buf).unwrap();
        self.control.put(&buf[..n]).wait().unwrap();
    }

    /// Waits until `done` holds for what was collected.
    pub fn wait_for(&self, timeout: Duration, mut done: impl FnMut(&Collected) -> bool) -> bool {
        let deadline = Instant::now() + timeout;
        let mut seen = self.seen.0.lock().unwrap();
        loop {
            if done(&seen) {
                return true;
            }
            let now = Instant::now();
            if now >= deadline {
                return false;
            }
            seen = self.seen.1.wait_timeout(seen, deadline - now).unwrap().0;
        }
    }

    /// Waits until a report says the node evaluated observation `seq` of `episode`.
    pub fn wait_evaluated(&self, episode: u32, seq: u64) -> bool {
        self.wait_for(TIMEOUT, |c| {
            c.reports
                .iter()
                .any(|m| m.episode == Some(episode) && m.report.seq >= seq)
        })
    }

    /// The reports so far.
    pub fn collected(&self) -> Collected {
        self.seen.0.lock().unwrap().clone()
    }

    /// The latest report.
    pub fn last(&self) -> ReportMessage<R> {
        *self
            .seen
            .0
            .lock()
            .unwrap()
            .reports
            .last()
            .expect("a report")
    }
}

/// Exactly what `rafail run --labels store|estimator` does for one episode (a copy of its
/// loop in `crates/rafail-cli/src/run.rs`): the reports, one per step.
pub fn run_reference(
    store: &Path,
    episode: usize,
    model: &[u8],
    use_store: bool,
) -> Vec<pickplace::TickReport> {
    use rafail::runtime::observation::EePose;
    use rafail::runtime::schedule::Slot;
    let mut detector = pickplace::Detector::boxed(&pickplace::TASK).unwrap();
    detector.load(model).unwrap();
    let store = rafail_data::EpisodeStore::open_for_task(store, &pickplace::TASK).unwrap();
    let range = store.episode_range(episode);
    let steps = range.len();
    let (points, entities) = store.points(range.clone()).unwrap();
    let states = store.states(range.clone()).unwrap();
    let progress = store.progress(range.clone()).unwrap();
    let importance = store.importance(range).unwrap();
    let n = points.len() / steps.max(1);
    let mut observation = Box::<Obs>::default();
    let mut out = Vec::new();
    detector.reset();
    for step in 0..steps {
        let stamp = step as u64 * pickplace::PERIOD_NS;
        observation.clear(step as u64 + 1, stamp);
        for (xyz, &entity) in points[step * n..(step + 1) * n]
            .iter()
            .zip(&entities[step * n..(step + 1) * n])
        {
            if observation.push_point(*xyz, entity).is_err() {
                break;
            }
        }
        let s = states[step];
        observation.ee_pose = EePose {
            position: [s[0], s[1], s[2]],
            orientation: [s[3], s[4], s[5], s[6]],
        };
        observation.gripper = s[7];
        if use_store {
            observation.progress = progress.as_ref().map(|p| p[step]);
            let mut row = [0.0; R];
            row.copy_from_slice(&importance.as_ref().unwrap()[step * R..(step + 1) * R]);
            observation.importance = Some(row);
        }
        let slot = Slot {
            tick: step as u64,
            release_ns: stamp,
        };
        out.push(*detector.evaluate(Some(&observation), slot));
    }
    out
}
