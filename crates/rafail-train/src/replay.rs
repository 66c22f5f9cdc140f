//! Replaying an episode through the runtime detector (native engine, logical 10 Hz clock):
//! the per-step scores, importances and progress exactly as the robot would compute them. Used
//! for calibration (so thresholds are calibrated on the deployed arithmetic) and for the
//! parity checks between burn and the runtime.

use firmware_like_runtime::bundle::Bundle;
use firmware_like_runtime::networks::Networks;
use firmware_like_runtime::observation::{EePose, Observation};
use firmware_like_runtime::report::TickStatus;
use firmware_like_runtime::schedule::Slot;
use firmware_like_runtime::tables::TaskTable;

use serde::{Deserialize, Serialize};

use crate::data::EpisodeData;

/// What the detector reported at one step. Serialised (in training reports' held-out traces)
/// without `fired` and `alarm`, which depend on the thresholds of the bundle that replayed it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    /// Progress the detector used (under `detection.monotone_progress` the episode's highest
    /// so far).
    pub progress: f32,
    /// The step's own progress where it differs from `progress` (under
    /// `detection.monotone_progress`), which the progress regression reads; see
    /// [`StepRecord::own_progress`]. Absent in traces written before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tick_progress: Option<f32>,
    /// Per relationship: observed this step.
    pub observed: Vec<bool>,
    /// Per relationship: RND score (0 when unobserved).
    pub score: Vec<f32>,
    /// Per relationship: importance the detector used.
    pub importance: Vec<f32>,
    /// Per relationship: fired this step.
    #[serde(skip)]
    pub fired: Vec<bool>,
    /// The episode's latched alarm, if any, after this step: (step, relationship).
    #[serde(skip)]
    pub alarm: Option<(u64, u8)>,
}

impl StepRecord {
    /// The step's own progress (the policy's or the estimator's), what the progress regression
    /// reads: `progress` unless `detection.monotone_progress` held a higher one.
    pub fn own_progress(&self) -> f32 {
        self.tick_progress.unwrap_or(self.progress)
    }
}

/// Labels to put into the observations instead of letting the estimator predict them.
#[derive(Clone, Copy, Debug)]
pub struct GivenLabels<'a> {
    /// Progress per frame.
    pub progress: &'a [f32],
    /// Importance `[frame][relationship]`.
    pub importance: &'a [f32],
}

/// Runs `episode` through a detector loaded with `bundle`; with `labels`, the observations carry
/// them (as a policy with auxiliary heads would), otherwise the bundle's estimator supplies them.
pub fn replay(
    task: &'static TaskTable,
    bundle: &Bundle,
    episode: &EpisodeData,
    labels: Option<GivenLabels<'_>>,
) -> Result<Vec<StepRecord>, String> {
    replay_on(task, bundle, episode, labels, None)
}

/// [`replay`] with the networks computed by `networks` (an onnxruntime backend, say) through
/// `Detector::evaluate_with`; the bundle still gives the thresholds.
pub fn replay_with(
    task: &'static TaskTable,
    bundle: &Bundle,
    episode: &EpisodeData,
    labels: Option<GivenLabels<'_>>,
    networks: &mut dyn Networks,
) -> Result<Vec<StepRecord>, String> {
    replay_on(task, bundle, episode, labels, Some(networks))
}

/// Writes step `step` of `episode` into `observation` (sequence number `step + 1`, time stamp on
/// the task's period): its points, the robot state and, with `labels`, the policy's importance
/// and progress. Points beyond the observation's capacity are dropped, as a bounded input
/// would.
pub fn fill_observation<const N: usize, const R: usize>(
    observation: &mut Observation<N, R>,
    episode: &EpisodeData,
    step: usize,
    period_ns: u64,
    labels: Option<GivenLabels<'_>>,
) {
    let n = episode.points_per_frame();
    observation.clear(step as u64 + 1, step as u64 * period_ns);
    let points = &episode.raw_points[step * n..(step + 1) * n];
    let entities = &episode.raw_entities[step * n..(step + 1) * n];
    for (xyz, &entity) in points.iter().zip(entities) {
        if observation.push_point(*xyz, entity).is_err() {
            break;
        }
    }
    let s = episode.states[step];
    observation.ee_pose = EePose {
        position: [s[0], s[1], s[2]],
        orientation: [s[3], s[4], s[5], s[6]],
    };
    observation.gripper = s[7];
    if let Some(given) = labels {
        observation.progress = Some(given.progress[step]);
        let mut row = [0.0_f32; R];
        row.copy_from_slice(&given.importance[step * R..(step + 1) * R]);
        observation.importance = Some(row);
    }
}

fn replay_on(
    task: &'static TaskTable,
    bundle: &Bundle,
    episode: &EpisodeData,
    labels: Option<GivenLabels<'_>>,
    mut networks: Option<&mut dyn Networks>,
) -> Result<Vec<StepRecord>, String> {
    rafail::with_task!(task.name, t => {
        // The given table (a compiled one, or a test's variant of it with other detection
        // settings), checked against the compiled task's capacities by `boxed`.
        let mut detector = t::Detector::boxed(task).map_err(|e| e.to_string())?;
        detector.load_bundle(bundle).map_err(|e| format!("bundle refused: {e}"))?;
        let mut observation = Box::new(t::Observation::default());
        let mut out = Vec::with_capacity(episode.frames);
        for step in 0..episode.frames {
            fill_observation(&mut observation, episode, step, t::PERIOD_NS, labels);
            let slot = Slot { tick: step as u64, release_ns: step as u64 * t::PERIOD_NS };
            let status = match networks.as_deref_mut() {
                None => detector.evaluate(Some(&observation), slot),
                Some(networks) => detector.evaluate_with(Some(&observation), slot, networks),
            }
            .status;
            if status == TickStatus::InferenceFailed {
                return Err(format!("step {step}: network inference failed"));
            }
            let tick_progress = detector.tick_progress();
            let report = detector.report();
            out.push(StepRecord {
                progress: report.progress,
                tick_progress: (tick_progress.to_bits() != report.progress.to_bits())
                    .then_some(tick_progress),
                observed: report.relationships.iter().map(|x| x.observed).collect(),
                score: report.relationships.iter().map(|x| x.score).collect(),
                importance: report.relationships.iter().map(|x| x.importance).collect(),
                fired: report.relationships.iter().map(|x| x.fired).collect(),
                alarm: report.alarm.map(|a| (a.tick, a.relationship)),
            });
        }
        Ok(out)
    }, _ => Err(format!("task `{}` is not compiled into this build", task.name)))
}
