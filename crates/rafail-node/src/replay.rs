//! The replay publisher (`rafail replay`): one stored episode published as live observations
//! at the task's rate, so that a node can be tried end to end on one machine.
//!
//! Observations are filled exactly as `rafail run` fills them (the same points, state, and with
//! `Labels::Store` the store's progress and importance): step `s` has `seq = s + 1` and
//! `stamp_ns = s * period`, so the node's alarm `seq` is `rafail run`'s alarm step plus one.
//! Before the first observation the replay sends `Reset` and `Start { episode }` on
//! `.../control` and waits until the node reports the new episode; it listens to the node's
//! reports and alarms throughout and returns the node's verdict.
//!
//! `lockstep` waits for the node's report of each observation before sending the next (as
//! fast as the node ticks, never overwriting one): the mode for comparing with `rafail run`
//! on a loaded machine, where a 10 Hz publisher and a 10 Hz loop can drift into each other's
//! phase and the newest-wins slot then drops observations (counted as `overwritten`).
//!
//! `rafail replay --mcap FILE` ([`replay_recording`]) replays one episode of a node's MCAP
//! recording ([`crate::record`]) the same way: each frame's points, state and labels as the
//! recorded node received them, numbered anew (`seq = step + 1`, `stamp_ns = step * period`).

use std::path::Path;
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::time::{Duration, Instant};

use rafail::TaskTable;
use rafail::runtime::observation::{EePose, Observation};
use rafail::runtime::prng::SplitMix64;
use rafail::runtime::report::Alarm;
use rafail_data::{DataError, EpisodeStore};
use zenoh::Wait;
use zenoh::qos::CongestionControl;

use crate::config::{DEFAULT_ROBOT, ZenohSettings};
use crate::keys::Keys;
use crate::node::zenoh_error;
use crate::record::{RecordedFrame, Recording};
use crate::security::{Role, Security};
use crate::wire::{self, Command, Faults};

/// Where the observations' importance and progress come from (as `rafail run --labels`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Labels {
    /// None sent: the node's auxiliary estimator fills them in (a policy without heads).
    #[default]
    Estimator,
    /// The store's ground-truth `data/importance` and `data/progress`.
    Store,
    /// The store's `data/policy_importance` and `data/policy_progress`: what the learned
    /// policy's own heads said in a closed-loop rollout (`rafail sim --policy`), as the paper
    /// runs the detector.
    Policy,
}

/// Progress (`[T]`) and importance (`[T * R]`) of a run of frames, each `None` when absent.
type ProgressImportance = (Option<Vec<f32>>, Option<Vec<f32>>);

impl Labels {
    /// The option's value (`--labels`).
    pub fn name(self) -> &'static str {
        match self {
            Labels::Estimator => "estimator",
            Labels::Store => "store",
            Labels::Policy => "policy",
        }
    }

    /// The arrays these labels are read from (for the error of a store without them).
    pub fn arrays(self) -> &'static str {
        match self {
            Labels::Policy => {
                "data/policy_progress and data/policy_importance (a store of `rafail sim --policy`)"
            }
            Labels::Estimator | Labels::Store => "data/progress and data/importance",
        }
    }

    /// Progress and importance of global frames `frames` of `store` from these labels' arrays
    /// (the ground truth for `Estimator`, which sends none); `None` where the store has none.
    pub fn read(
        self,
        store: &EpisodeStore,
        frames: std::ops::Range<usize>,
    ) -> Result<ProgressImportance, DataError> {
        if self == Labels::Policy {
            Ok((
                store.policy_progress(frames.clone())?,
                store.policy_importance(frames)?,
            ))
        } else {
            Ok((store.progress(frames.clone())?, store.importance(frames)?))
        }
    }

    /// The labels a `--labels` value names.
    pub fn from_name(name: &str) -> Option<Labels> {
        [Labels::Estimator, Labels::Store, Labels::Policy]
            .into_iter()
            .find(|l| l.name() == name)
    }
}

/// Faults a replay injects into its own stream of observations (`rafail replay --faults`), to
/// try a node and its network under the faults a real link has. Each observation draws once:
/// with probability `drop` it is not sent, `duplicate` sent twice, `reorder` held back and sent
/// after the next one, `truncate` cut at a random byte, `corrupt` one random byte replaced; else
/// sent as it is. The episode's last observation is always sent intact, so the replay can wait
/// for the node's word on it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FaultPlan {
    /// Probability of dropping an observation.
    pub drop: f64,
    /// Probability of sending it twice.
    pub duplicate: f64,
    /// Probability of sending it after the next one.
    pub reorder: f64,
    /// Probability of sending a prefix of it.
    pub truncate: f64,
    /// Probability of replacing one of its bytes.
    pub corrupt: f64,
    /// Seed of the draws (the same seed, the same faults).
    pub seed: u64,
}

/// What a [`FaultPlan`] did to one observation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Fault {
    None,
    Drop,
    Duplicate,
    Reorder,
    Truncate,
    Corrupt,
}

impl FaultPlan {
    /// Parses `drop=0.03,duplicate=0.03,reorder=0.03,truncate=0.02,corrupt=0.01` (any subset;
    /// each a probability, their sum at most 1).
    pub fn parse(text: &str, seed: u64) -> Result<FaultPlan, ReplayError> {
        let mut plan = FaultPlan {
            seed,
            ..FaultPlan::default()
        };
        for item in text.split(',').map(str::trim).filter(|i| !i.is_empty()) {
            let shown = item.escape_debug();
            let Some((name, value)) = item.split_once('=') else {
                return Err(ReplayError(format!(
                    "--faults `{shown}`: expected name=probability, e.g. drop=0.03"
                )));
            };
            let p: f64 = value.trim().parse().map_err(|_| {
                ReplayError(format!(
                    "--faults `{shown}`: `{}` is not a number",
                    value.escape_debug()
                ))
            })?;
            if !(0.0..=1.0).contains(&p) {
                return Err(ReplayError(format!(
                    "--faults `{shown}`: a probability must be in [0, 1]"
                )));
            }
            let slot = match name.trim() {
                "drop" => &mut plan.drop,
                "duplicate" => &mut plan.duplicate,
                "reorder" => &mut plan.reorder,
                "truncate" => &mut plan.truncate,
                "corrupt" => &mut plan.corrupt,
                _ => {
                    return Err(ReplayError(format!(
                        "--faults `{shown}`: unknown fault (drop, duplicate, reorder, truncate, corrupt)"
                    )));
                }
            };
            *slot = p;
        }
        let total = plan.drop + plan.duplicate + plan.reorder + plan.truncate + plan.corrupt;
        if total > 1.0 + 1e-9 {
            return Err(ReplayError(format!(
                "--faults `{}`: the probabilities add up to {total}, more than 1",
                text.escape_debug()
            )));
        }
        Ok(plan)
    }

    /// The fault for a draw `u` in [0, 1).
    fn pick(&self, u: f64) -> Fault {
        let mut edge = 0.0;
        for (p, fault) in [
            (self.drop, Fault::Drop),
            (self.duplicate, Fault::Duplicate),
            (self.reorder, Fault::Reorder),
            (self.truncate, Fault::Truncate),
            (self.corrupt, Fault::Corrupt),
        ] {
            edge += p;
            if u < edge {
                return fault;
            }
        }
        Fault::None
    }
}

/// What the fault plan did over the replay.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Injected {
    /// Observations not sent.
    pub dropped: u64,
    /// Observations sent twice.
    pub duplicated: u64,
    /// Observations sent after their successor.
    pub reordered: u64,
    /// Observations cut short.
    pub truncated: u64,
    /// Observations with a byte replaced.
    pub corrupted: u64,
}

/// The replay's fault draws: the runtime's SplitMix64 (small, seeded, the same on every
/// platform), with 53-bit uniforms for the probabilities.
struct Draws(SplitMix64);

impl Draws {
    fn next(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Settings of a replay.
#[derive(Clone, Debug)]
pub struct ReplayConfig {
    /// The robot name of the node's keys.
    pub robot: String,
    /// How to reach the node.
    pub zenoh: ZenohSettings,
    /// How to authenticate, and whose reports and alarms to take.
    pub security: Security,
    /// Observations per second (default: the task's rate).
    pub rate_hz: Option<f64>,
    /// Importance and progress source (not used for a recording, whose frames carry their
    /// own).
    pub labels: Labels,
    /// Episode id sent to the node (default: the store's episode index, or the recorded one).
    pub episode_id: Option<u32>,
    /// Wait for the node's report of each observation before sending the next.
    pub lockstep: bool,
    /// How long to wait for the node's subscription, and for its acknowledgements.
    pub wait_for_node: Duration,
    /// Faults to inject into the observations (none by default).
    pub faults: Option<FaultPlan>,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
            robot: DEFAULT_ROBOT.to_owned(),
            zenoh: ZenohSettings::default(),
            security: Security::default(),
            rate_hz: None,
            labels: Labels::Estimator,
            episode_id: None,
            lockstep: false,
            wait_for_node: Duration::from_secs(10),
            faults: None,
        }
    }
}

/// A replay that could not run; the message says how to fix it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ReplayError(pub String);

impl core::fmt::Display for ReplayError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for ReplayError {}

impl From<crate::node::NodeError> for ReplayError {
    fn from(e: crate::node::NodeError) -> Self {
        ReplayError(e.to_string())
    }
}

/// The node's alarm as the replay saw it.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplayAlarm {
    /// The runtime's latched alarm (`seq` is the step plus one, `tick` the node's tick).
    pub alarm: Alarm,
    /// The store step of the observation that fired.
    pub step: u64,
    /// The relationship's name.
    pub relationship: String,
    /// Whether the alarm message on `.../alarm` arrived too (the verdict comes from the
    /// report's latch).
    pub message_received: bool,
}

/// What a replay did and what the node said.
#[derive(Clone, Debug, Default)]
pub struct ReplayOutcome {
    /// The task.
    pub task: &'static str,
    /// The store episode replayed (a recording's: its recorded episode id).
    pub store_episode: usize,
    /// The episode id sent to the node.
    pub episode_id: u32,
    /// Steps of the episode.
    pub steps: usize,
    /// Observations published.
    pub sent: usize,
    /// The node reported the episode's last observation (evaluated or overwritten).
    pub completed: bool,
    /// The node's verdict from its last report of the episode.
    pub alarm: Option<ReplayAlarm>,
    /// The node's fault counters in that report.
    pub node_faults: Option<Faults>,
    /// Lockstep waits or acknowledgements that timed out.
    pub timeouts: u64,
    /// What the fault plan did (all 0 without one).
    pub injected: Injected,
    /// Every report payload received during the replay, in arrival order.
    pub reports: Vec<Vec<u8>>,
}

impl ReplayOutcome {
    /// The verdict line, worded like `rafail run`'s.
    pub fn verdict(&self) -> String {
        match &self.alarm {
            Some(a) => format!(
                "FAILURE at step {} (relationship {}, score/threshold {:.2})",
                a.step, a.relationship, a.alarm.ratio
            ),
            None => "no alarm".to_owned(),
        }
    }
}

/// Where the frames' progress and importance come from.
#[derive(Debug)]
enum FrameLabels {
    /// A store's label arrays (progress `[T]`, importance `[T * R]`, `None` where the store has
    /// none), sent as [`Labels`] says.
    Store {
        progress: Option<Vec<f32>>,
        importance: Option<Vec<f32>>,
    },
    /// Each frame's own, as the node received it (a recording): sent as they are.
    Recorded {
        progress: Vec<Option<f32>>,
        importance: Vec<Option<Vec<f32>>>,
    },
}

/// One episode's frames, loaded once, filling observations the way `rafail run` does. A frame
/// has any number of points (a store's frames all have the store's `points_per_frame`, a
/// recording's what the policy sent).
///
/// Frames of a store ([`EpisodeFrames::load`]) carry the store's labels, which
/// [`EpisodeFrames::fill`] sends as its `labels` say. Frames of a recording
/// ([`EpisodeFrames::from_recording`]) carry their own labels
/// ([`EpisodeFrames::carries_own_labels`]): each frame's progress and importance as the node
/// received them (none where the policy sent none), which `fill` sends as they are, whatever
/// its `labels` say: a recording replays as it was received.
#[derive(Debug)]
pub struct EpisodeFrames {
    steps: usize,
    /// Step `s`'s points are `offsets[s]..offsets[s + 1]` of `points` and `entities`.
    offsets: Vec<usize>,
    points: Vec<[f32; 3]>,
    entities: Vec<u8>,
    states: Vec<[f32; 8]>,
    /// The frames' labels, and whether they are their own.
    labels: FrameLabels,
    /// The episode recorded (frames of a recording).
    episode: Option<u32>,
}

impl EpisodeFrames {
    /// Loads episode `episode` of `store`, with the importance and progress of `labels` (the
    /// ground truth for `Estimator`, which sends none).
    pub fn load(
        store: &EpisodeStore,
        episode: usize,
        labels: Labels,
    ) -> Result<EpisodeFrames, ReplayError> {
        if episode >= store.len() {
            return Err(ReplayError(format!(
                "{}: episode {episode} does not exist (the store has {}) — pick one with --episode",
                store.path().display(),
                store.len()
            )));
        }
        let range = store.episode_range(episode);
        let err = |e: DataError| ReplayError(e.to_string());
        let (points, entities) = store.points(range.clone()).map_err(err)?;
        let (progress, importance) = labels.read(store, range.clone()).map_err(err)?;
        let steps = range.len();
        let n = points.len() / steps.max(1);
        Ok(EpisodeFrames {
            steps,
            offsets: (0..=steps).map(|s| s * n).collect(),
            points,
            entities,
            states: store.states(range).map_err(err)?,
            labels: FrameLabels::Store {
                progress,
                importance,
            },
            episode: None,
        })
    }

    /// The frames of one episode of `recording` (default: the episode of its first frame), in
    /// the order recorded, up to the first frame whose `seq` is not above the one before (the
    /// same episode id sent again after a reset). Their labels are their own (see the type's
    /// docs); their `seq` and stamps are not kept (a replay numbers its observations anew).
    pub fn from_recording(
        recording: &Recording,
        episode: Option<u32>,
    ) -> Result<EpisodeFrames, ReplayError> {
        let Some(first) = recording.frames.first() else {
            return Err(ReplayError(format!(
                "the recording of {} holds no observations: nothing to replay",
                recording.task
            )));
        };
        let wanted = episode.or(first.episode);
        let mut chosen: Vec<&RecordedFrame> = Vec::new();
        for frame in recording.frames.iter().skip_while(|f| f.episode != wanted) {
            if frame.episode != wanted || chosen.last().is_some_and(|last| frame.seq <= last.seq) {
                break;
            }
            chosen.push(frame);
        }
        if chosen.is_empty() {
            let mut episodes: Vec<u32> =
                recording.frames.iter().filter_map(|f| f.episode).collect();
            episodes.sort_unstable();
            episodes.dedup();
            let shown = |e: Option<u32>| e.map_or("none".to_owned(), |e| e.to_string());
            return Err(ReplayError(format!(
                "the recording has no observations of episode {} (its episodes: {}) — pick one with --episode",
                shown(wanted),
                episodes
                    .iter()
                    .map(|e| e.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        }
        let mut offsets = Vec::with_capacity(chosen.len() + 1);
        offsets.push(0);
        let total = chosen.iter().map(|f| f.points.len()).sum();
        let mut points = Vec::with_capacity(total);
        let mut entities = Vec::with_capacity(total);
        let mut states = Vec::with_capacity(chosen.len());
        for frame in &chosen {
            points.extend(frame.points.iter().map(|p| p.xyz));
            entities.extend(frame.points.iter().map(|p| p.entity));
            offsets.push(points.len());
            let [x, y, z] = frame.ee_pose.position;
            let [qx, qy, qz, qw] = frame.ee_pose.orientation;
            states.push([x, y, z, qx, qy, qz, qw, frame.gripper]);
        }
        Ok(EpisodeFrames {
            steps: chosen.len(),
            offsets,
            points,
            entities,
            states,
            labels: FrameLabels::Recorded {
                progress: chosen.iter().map(|f| f.progress).collect(),
                importance: chosen.iter().map(|f| f.importance.clone()).collect(),
            },
            episode: wanted,
        })
    }

    /// Steps in the episode.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Points of step `step`.
    pub fn points_at(&self, step: usize) -> usize {
        self.offsets[step + 1] - self.offsets[step]
    }

    /// Whether the store has progress and importance labels (frames that carry their own
    /// have them by definition, whether or not the policy sent any).
    pub fn has_labels(&self) -> bool {
        match &self.labels {
            FrameLabels::Store {
                progress,
                importance,
            } => progress.is_some() && importance.is_some(),
            FrameLabels::Recorded { .. } => true,
        }
    }

    /// Whether the frames carry their own labels (a recording's), which [`EpisodeFrames::fill`]
    /// sends whatever its `labels` say.
    pub fn carries_own_labels(&self) -> bool {
        matches!(self.labels, FrameLabels::Recorded { .. })
    }

    /// The episode recorded (frames of a recording; `None` for a store's, or a recording of a
    /// node that had no episode).
    pub fn episode(&self) -> Option<u32> {
        self.episode
    }

    /// Fills `observation` with step `step` (`seq = step + 1`, `stamp_ns = step * period_ns`);
    /// progress and importance as `labels` say, or the frame's own (see the type's docs).
    pub fn fill<const N: usize, const R: usize>(
        &self,
        step: usize,
        period_ns: u64,
        labels: Labels,
        observation: &mut Observation<N, R>,
    ) {
        observation.clear(step as u64 + 1, step as u64 * period_ns);
        let frame = self.offsets[step]..self.offsets[step + 1];
        for (xyz, &entity) in self.points[frame.clone()].iter().zip(&self.entities[frame]) {
            if observation.push_point(*xyz, entity).is_err() {
                break;
            }
        }
        let s = self.states[step];
        observation.ee_pose = EePose {
            position: [s[0], s[1], s[2]],
            orientation: [s[3], s[4], s[5], s[6]],
        };
        observation.gripper = s[7];
        match &self.labels {
            FrameLabels::Recorded {
                progress,
                importance,
            } => {
                observation.progress = progress[step];
                observation.importance = importance[step].as_ref().map(|values| {
                    let mut row = [0.0; R];
                    for (to, from) in row.iter_mut().zip(values) {
                        *to = *from;
                    }
                    row
                });
            }
            FrameLabels::Store {
                progress,
                importance,
            } => {
                if labels != Labels::Estimator {
                    observation.progress = progress.as_ref().map(|p| p[step]);
                    let mut row = [0.0; R];
                    if let Some(imp) = importance {
                        row.copy_from_slice(&imp[step * R..(step + 1) * R]);
                    }
                    observation.importance = Some(row);
                }
            }
        }
    }

    /// An error when a frame's importance row is not `r` long (frames of a recording of
    /// another task).
    fn check_relationships(&self, r: usize) -> Result<(), ReplayError> {
        if let FrameLabels::Recorded { importance, .. } = &self.labels
            && let Some((step, row)) = importance.iter().enumerate().find_map(|(s, row)| {
                row.as_ref()
                    .filter(|row| row.len() != r)
                    .map(|row| (s, row))
            })
        {
            return Err(ReplayError(format!(
                "recorded frame {step} has {} importances, the task {r} relationships",
                row.len()
            )));
        }
        Ok(())
    }
}

/// The task a store was written for (its `task` attribute).
pub fn store_task(store: &Path) -> Result<String, ReplayError> {
    EpisodeStore::open(store)
        .map(|s| s.layout().task.clone())
        .map_err(|e| ReplayError(e.to_string()))
}

/// Replays episode `episode` of the store at `store` (for `task`, default the store's) to the
/// node of `config.robot`.
pub fn replay(
    store: &Path,
    episode: usize,
    task: Option<&str>,
    config: &ReplayConfig,
) -> Result<ReplayOutcome, ReplayError> {
    let name = match task {
        Some(name) => name.to_owned(),
        None => store_task(store)?,
    };
    rafail::with_task!(name.as_str(), t => {
        replay_store::<{ t::OBSERVATION_POINTS }, { t::RELATIONSHIPS }>(&t::TASK, store, episode, config)
    }, _ => Err(ReplayError(format!(
        "{}: task `{name}` is not compiled into this build (compiled: {})",
        store.display(),
        rafail::TASKS.iter().map(|t| t.name).collect::<Vec<_>>().join(", ")
    ))))
}

/// Replays one episode of the recording at `path` (default: the episode of its first frame) to
/// the node of `config.robot`, each frame as the node received it: its points, state and own
/// labels (`config.labels` is not used). Observations are numbered anew as a store's are
/// (`seq = step + 1`, `stamp_ns = step * period`; the recorded ones are not sent). The episode
/// id sent is `config.episode_id`, else the recorded one (0 if it had none). The recording must
/// be of a compiled task with the same spec hash.
pub fn replay_recording(
    path: &Path,
    episode: Option<u32>,
    config: &ReplayConfig,
) -> Result<ReplayOutcome, ReplayError> {
    let recording = crate::record::read_recording(path)?;
    let frames = EpisodeFrames::from_recording(&recording, episode)
        .map_err(|e| ReplayError(format!("{}: {e}", path.display())))?;
    let name = recording.task.as_str();
    rafail::with_task!(name, t => {
        if t::TASK.spec_hash != recording.spec_hash {
            return Err(ReplayError(format!(
                "{}: recorded for another spec of {name} (spec hash {:016x}, this build's {:016x}) — replay it with the build that recorded it, or record again",
                path.display(),
                recording.spec_hash,
                t::TASK.spec_hash
            )));
        }
        let id = frames.episode().unwrap_or(0);
        replay_frames::<{ t::OBSERVATION_POINTS }, { t::RELATIONSHIPS }>(
            &t::TASK,
            &frames,
            usize::try_from(id).unwrap_or(usize::MAX),
            id,
            config,
        )
    }, _ => Err(ReplayError(format!(
        "{}: task `{}` is not compiled into this build (compiled: {})",
        path.display(),
        name.escape_debug(),
        rafail::TASKS.iter().map(|t| t.name).collect::<Vec<_>>().join(", ")
    ))))
}

/// What the replay's subscribers saw.
#[derive(Debug, Default)]
struct Seen<const R: usize> {
    reports: Vec<Vec<u8>>,
    last: Option<wire::ReportMessage<R>>,
    alarm: Option<(Option<u32>, Alarm, String)>,
}

type Shared<const R: usize> = Arc<(Mutex<Seen<R>>, Condvar)>;

/// Waits until `done` holds for what was seen, or `timeout`; returns whether it held.
fn wait_for<const R: usize>(
    shared: &Shared<R>,
    timeout: Duration,
    mut done: impl FnMut(&Seen<R>) -> bool,
) -> bool {
    let (lock, cond) = &**shared;
    let deadline = Instant::now() + timeout;
    let mut seen = lock.lock().unwrap_or_else(PoisonError::into_inner);
    loop {
        if done(&seen) {
            return true;
        }
        let now = Instant::now();
        if now >= deadline {
            return false;
        }
        seen = cond
            .wait_timeout(seen, deadline - now)
            .unwrap_or_else(PoisonError::into_inner)
            .0;
    }
}

/// Replays episode `episode` of the store at `store_path`.
fn replay_store<const N: usize, const R: usize>(
    task: &'static TaskTable,
    store_path: &Path,
    episode: usize,
    config: &ReplayConfig,
) -> Result<ReplayOutcome, ReplayError> {
    let store =
        EpisodeStore::open_for_task(store_path, task).map_err(|e| ReplayError(e.to_string()))?;
    let frames = EpisodeFrames::load(&store, episode, config.labels)?;
    if config.labels != Labels::Estimator && !frames.has_labels() {
        return Err(ReplayError(format!(
            "{}: --labels {} needs {} — use --labels estimator",
            store_path.display(),
            config.labels.name(),
            config.labels.arrays()
        )));
    }
    let episode_id = u32::try_from(episode).unwrap_or(u32::MAX);
    replay_frames::<N, R>(task, &frames, episode, episode_id, config)
}

/// Replays `frames` (`store_episode` in the outcome; `default_id` the episode id sent unless
/// `config.episode_id` says another).
fn replay_frames<const N: usize, const R: usize>(
    task: &'static TaskTable,
    frames: &EpisodeFrames,
    store_episode: usize,
    default_id: u32,
    config: &ReplayConfig,
) -> Result<ReplayOutcome, ReplayError> {
    frames.check_relationships(R)?;
    let keys = Keys::new(&config.robot, task.name).map_err(|e| ReplayError(e.to_string()))?;
    let period = match config.rate_hz {
        Some(rate) if rate.is_finite() && rate > 0.0 => Duration::from_secs_f64(1.0 / rate),
        Some(rate) => {
            return Err(ReplayError(format!("--rate-hz {rate}: must be above 0")));
        }
        None => Duration::from_nanos(task.period_ns),
    };
    let episode_id = config.episode_id.unwrap_or(default_id);
    let zenoh_config = config
        .zenoh
        .to_zenoh_secured(&config.security, Role::Policy, &keys)
        .map_err(|e| ReplayError(e.to_string()))?;
    let session = zenoh::open(zenoh_config)
        .wait()
        .map_err(zenoh_error("open the session"))?;

    let shared: Shared<R> = Arc::new((Mutex::new(Seen::default()), Condvar::new()));
    let on_report = shared.clone();
    let _reports = session
        .declare_subscriber(keys.report.clone())
        .callback(move |sample| {
            let payload = sample.payload().to_bytes();
            let (lock, cond) = &*on_report;
            let mut seen = lock.lock().unwrap_or_else(PoisonError::into_inner);
            if let Ok(message) = wire::decode_report::<R>(&payload) {
                seen.last = Some(message);
            }
            seen.reports.push(payload.into_owned());
            cond.notify_all();
        })
        .wait()
        .map_err(zenoh_error("subscribe to the node's reports"))?;
    let on_alarm = shared.clone();
    let _alarms = session
        .declare_subscriber(keys.alarm.clone())
        .callback(move |sample| {
            let payload = sample.payload().to_bytes();
            if let Ok(message) = wire::decode_alarm(&payload) {
                let (lock, cond) = &*on_alarm;
                let mut seen = lock.lock().unwrap_or_else(PoisonError::into_inner);
                seen.alarm = Some((
                    message.episode,
                    message.alarm,
                    message.relationship.to_owned(),
                ));
                cond.notify_all();
            }
        })
        .wait()
        .map_err(zenoh_error("subscribe to the node's alarms"))?;
    let observations = session
        .declare_publisher(keys.obs.clone())
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(zenoh_error("declare the observation publisher"))?;
    let control = session
        .declare_publisher(keys.control.clone())
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(zenoh_error("declare the control publisher"))?;

    // The node must be subscribed and reporting before anything is sent.
    let deadline = Instant::now() + config.wait_for_node;
    let matched =
        |p: &zenoh::pubsub::Publisher<'_>| p.matching_status().wait().is_ok_and(|s| s.matching());
    while !(matched(&observations) && matched(&control)) {
        if Instant::now() >= deadline {
            return Err(ReplayError(format!(
                "no node subscribed to `{}` within {:.0?} — start `rafail node --model <bundle of {}>` with the same --robot, and make it reachable (--connect to its --listen endpoint, or the same router)",
                keys.obs, config.wait_for_node, task.name
            )));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let reporting = wait_for(&shared, config.wait_for_node, |seen| seen.last.is_some());
    if !reporting {
        return Err(ReplayError(format!(
            "the node publishes no reports on `{}` — is it the node of this robot and task?",
            keys.report
        )));
    }

    let mut outcome = ReplayOutcome {
        task: task.name,
        store_episode,
        episode_id,
        steps: frames.steps(),
        ..ReplayOutcome::default()
    };
    let mut buf = vec![0_u8; wire::CONTROL_MAX_LEN.max(wire::observation_max_len(N, R))];
    for command in [
        Command::Reset,
        Command::Start {
            episode: episode_id,
        },
    ] {
        let n = wire::encode_control(task.spec_hash, command, &mut buf)
            .map_err(|e| ReplayError(e.to_string()))?;
        control
            .put(&buf[..n])
            .wait()
            .map_err(zenoh_error("publish a control message"))?;
    }
    let started = wait_for(&shared, config.wait_for_node, |seen| {
        seen.last
            .is_some_and(|m| m.episode == Some(episode_id) && m.report.seq == 0)
    });
    outcome.timeouts += u64::from(!started);

    let mut observation = Box::<Observation<N, R>>::default();
    let mut injector = config.faults.map(Injector::new);
    let t0 = Instant::now();
    for step in 0..frames.steps() {
        frames.fill(step, task.period_ns, config.labels, &mut observation);
        let n = wire::encode_observation(&observation, task.spec_hash, episode_id, &mut buf)
            .map_err(|e| ReplayError(e.to_string()))?;
        let last = step + 1 == frames.steps();
        let mut put = |payload: &[u8]| {
            observations
                .put(payload)
                .wait()
                .map_err(zenoh_error("publish an observation"))
        };
        match injector.as_mut() {
            Some(injector) => injector.send(&buf[..n], last, &mut outcome.injected, &mut put)?,
            None => put(&buf[..n])?,
        }
        outcome.sent += 1;
        let seq = observation.seq;
        if config.lockstep {
            let acknowledged = wait_for(&shared, config.wait_for_node, |seen| {
                seen.last
                    .is_some_and(|m| m.episode == Some(episode_id) && m.report.seq >= seq)
            });
            outcome.timeouts += u64::from(!acknowledged);
        } else {
            let next = t0 + period * (step as u32 + 1);
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            }
        }
    }
    // The node's word on the last observation (never overwritten: nothing newer follows).
    let last_seq = frames.steps() as u64;
    outcome.completed = wait_for(&shared, config.wait_for_node, |seen| {
        seen.last
            .is_some_and(|m| m.episode == Some(episode_id) && m.report.seq == last_seq)
    });
    // One more report, so the alarm message (sent before the report of the same tick) is in.
    let count = shared
        .0
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .reports
        .len();
    let _ = wait_for(&shared, period * 3, |seen| seen.reports.len() > count);

    let (lock, _) = &*shared;
    let mut seen = lock.lock().unwrap_or_else(PoisonError::into_inner);
    if let Some(last) = seen.last.filter(|m| m.episode == Some(episode_id)) {
        outcome.node_faults = Some(last.faults);
        outcome.alarm = last.report.alarm.map(|alarm| ReplayAlarm {
            alarm,
            step: alarm.seq.saturating_sub(1),
            relationship: task
                .relationships
                .get(usize::from(alarm.relationship))
                .map_or("?", |r| r.name)
                .to_owned(),
            message_received: seen
                .alarm
                .as_ref()
                .is_some_and(|(e, a, _)| *e == Some(episode_id) && a.seq == alarm.seq),
        });
    }
    outcome.reports = std::mem::take(&mut seen.reports);
    drop(seen);
    let _ = session.close().wait();
    Ok(outcome)
}

/// Applies a [`FaultPlan`] to a stream of observation payloads.
struct Injector {
    plan: FaultPlan,
    draws: Draws,
    /// An observation held back, sent after the next one.
    held: Option<Vec<u8>>,
}

impl Injector {
    fn new(plan: FaultPlan) -> Injector {
        Injector {
            plan,
            draws: Draws(SplitMix64::new(plan.seed)),
            held: None,
        }
    }

    /// Sends `payload` through `put` with this step's fault; `last` sends it intact (after any
    /// held one).
    fn send<E>(
        &mut self,
        payload: &[u8],
        last: bool,
        injected: &mut Injected,
        put: &mut impl FnMut(&[u8]) -> Result<(), E>,
    ) -> Result<(), E> {
        let fault = if last {
            Fault::None
        } else {
            self.plan.pick(self.draws.unit())
        };
        match fault {
            Fault::Drop => injected.dropped += 1,
            Fault::Duplicate => {
                put(payload)?;
                put(payload)?;
                injected.duplicated += 1;
            }
            Fault::Reorder if self.held.is_none() => {
                self.held = Some(payload.to_vec());
                injected.reordered += 1;
                return Ok(());
            }
            Fault::Truncate => {
                let cut = (self.draws.next() % payload.len() as u64) as usize;
                put(&payload[..cut])?;
                injected.truncated += 1;
            }
            Fault::Corrupt => {
                let mut bad = payload.to_vec();
                let at = (self.draws.next() % bad.len() as u64) as usize;
                bad[at] ^= 1 + (self.draws.next() % 255) as u8;
                put(&bad)?;
                injected.corrupted += 1;
            }
            Fault::Reorder | Fault::None => put(payload)?,
        }
        if let Some(late) = self.held.take() {
            put(&late)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_sources_are_named_as_the_cli_names_them() {
        for labels in [Labels::Estimator, Labels::Store, Labels::Policy] {
            assert_eq!(Labels::from_name(labels.name()), Some(labels));
        }
        assert_eq!(Labels::from_name("heads"), None);
    }

    #[test]
    fn fault_plans_parse_with_clear_errors() {
        let plan = FaultPlan::parse(
            "drop=0.03, duplicate=0.03,reorder=0.03,truncate=0.02,corrupt=0.01",
            5,
        )
        .unwrap();
        assert_eq!((plan.drop, plan.corrupt, plan.seed), (0.03, 0.01, 5));
        assert_eq!(FaultPlan::parse("", 0).unwrap(), FaultPlan::default());
        for (text, expected) in [
            ("drop", "expected name=probability"),
            ("drop=x", "is not a number"),
            ("drop=1.5", "must be in [0, 1]"),
            ("lose=0.1", "unknown fault"),
            ("drop=0.6,duplicate=0.6", "add up to"),
            ("drop=NaN", "must be in [0, 1]"),
        ] {
            let err = FaultPlan::parse(text, 0).unwrap_err().0;
            assert!(err.contains(expected), "{text}: {err}");
        }
    }

    #[test]
    fn the_injector_does_what_it_counts_and_sends_the_last_intact() {
        let plan = FaultPlan::parse(
            "drop=0.2,duplicate=0.2,reorder=0.2,truncate=0.1,corrupt=0.1",
            9,
        )
        .unwrap();
        let mut injector = Injector::new(plan);
        let mut injected = Injected::default();
        let mut sent: Vec<Vec<u8>> = Vec::new();
        let steps = 2000_u16;
        // A step's payload: its number, then 30 bytes that depend on all of its bits.
        let payload_of = |step: u16| -> Vec<u8> {
            let h = u32::from(step).wrapping_mul(2_654_435_761);
            let body = (0..30u32).map(|k| (h >> (k % 24)) as u8 ^ k as u8);
            step.to_le_bytes().into_iter().chain(body).collect()
        };
        for step in 0..steps {
            let payload = payload_of(step);
            injector
                .send(
                    &payload,
                    step + 1 == steps,
                    &mut injected,
                    &mut |p: &[u8]| {
                        sent.push(p.to_vec());
                        Ok::<(), ()>(())
                    },
                )
                .unwrap();
        }
        let intact =
            |p: &Vec<u8>| p.len() == 32 && *p == payload_of(u16::from_le_bytes([p[0], p[1]]));
        let total = injected.dropped + injected.reordered;
        assert!(injected.dropped > 300 && injected.duplicated > 300 && injected.reordered > 200);
        assert!(
            injected.truncated > 100 && injected.corrupted > 100,
            "{injected:?}"
        );
        // Every payload is sent once, except the dropped (none), duplicated (twice), truncated
        // and corrupted (once, damaged).
        assert_eq!(
            sent.len() as u64,
            u64::from(steps) - injected.dropped + injected.duplicated,
            "{injected:?}, {total}"
        );
        assert_eq!(
            sent.iter().filter(|p| !intact(p)).count() as u64,
            injected.truncated + injected.corrupted
        );
        let last = sent.last().unwrap();
        assert_eq!(u16::from_le_bytes([last[0], last[1]]), steps - 1);
        assert!(intact(last));
        // The same seed, the same faults.
        let mut again = Injector::new(plan);
        let mut counts = Injected::default();
        for step in 0..steps {
            let payload = payload_of(step);
            again
                .send(
                    &payload,
                    step + 1 == steps,
                    &mut counts,
                    &mut |_: &[u8]| Ok::<(), ()>(()),
                )
                .unwrap();
        }
        assert_eq!(counts, injected);
    }
}
