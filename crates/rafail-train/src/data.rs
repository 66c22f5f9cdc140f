//! Training inputs from an episode store, computed with the runtime's own code so that what the
//! networks learn from is bit for bit what the detector feeds them on the robot: pair clouds
//! from `pair::Scene` (same sampling, centring and one-hot), estimator features from
//! `estimator::features`, observations built the way `rafail run` builds them.

use firmware_like_runtime::estimator;
use firmware_like_runtime::layout::{PAIR_FEATURES, aux_inputs};
use firmware_like_runtime::observation::{EePose, ObservedPoint};
use firmware_like_runtime::pair::Scene;
use firmware_like_runtime::report::InputReport;
use firmware_like_runtime::tables::TaskTable;
use rafail_data::EpisodeStore;
use rafail_labelers::EpisodeImages;

/// Everything training needs from one episode.
#[derive(Clone, Debug)]
pub struct EpisodeData {
    /// Episode index in the store.
    pub episode: usize,
    /// Frames.
    pub frames: usize,
    /// Relationships of the task.
    pub relationships: usize,
    /// Points per pair cloud.
    pub points: usize,
    /// Pair clouds, `[frame][relationship][point][PAIR_FEATURES]` (zeros where unobserved).
    pub clouds: Vec<f32>,
    /// Whether both entities of the relationship were observed, `[frame][relationship]`.
    pub observed: Vec<bool>,
    /// Raw (unnormalised) estimator features, `[frame][D]`.
    pub features: Vec<f32>,
    /// Points of each frame as the store holds them (for replay through the detector).
    pub raw_points: Vec<[f32; 3]>,
    /// Entity label of each raw point.
    pub raw_entities: Vec<u8>,
    /// Robot state per frame.
    pub states: Vec<[f32; 8]>,
    /// RGB frames for the labelers (`None` when the store has no images).
    pub images: Option<EpisodeImages>,
    /// Ground-truth progress, when the store has it.
    pub true_progress: Option<Vec<f32>>,
    /// Ground-truth importance `[frame][relationship]`, when the store has it.
    pub true_importance: Option<Vec<f32>>,
}

impl EpisodeData {
    /// The pair cloud of `relationship` at `frame` (`points * PAIR_FEATURES` values).
    pub fn cloud(&self, frame: usize, relationship: usize) -> &[f32] {
        let size = self.points * PAIR_FEATURES;
        let at = (frame * self.relationships + relationship) * size;
        &self.clouds[at..at + size]
    }

    /// Whether `relationship` was observed at `frame`.
    pub fn is_observed(&self, frame: usize, relationship: usize) -> bool {
        self.observed[frame * self.relationships + relationship]
    }

    /// Points per frame in the raw arrays.
    pub fn points_per_frame(&self) -> usize {
        self.raw_points.len() / self.frames.max(1)
    }
}

/// Loads episode `episode` of `store` for `task` (any compiled task).
pub fn load_episode(
    task: &'static TaskTable,
    store: &EpisodeStore,
    episode: usize,
) -> Result<EpisodeData, String> {
    rafail::with_task!(task.name, t => {
        load_with::<{ t::OBSERVATION_POINTS }, { t::ENTITIES }, { t::POINTS_PER_PAIR }>(task, store, episode)
    }, _ => Err(format!("task `{}` is not compiled into this build", task.name)))
}

fn load_with<const N: usize, const E: usize, const P: usize>(
    task: &TaskTable,
    store: &EpisodeStore,
    episode: usize,
) -> Result<EpisodeData, String> {
    let range = store.episode_range(episode);
    let frames = range.len();
    let err = |e: rafail_data::DataError| format!("{}: {e}", store.path().display());
    let (raw_points, raw_entities) = store.points(range.clone()).map_err(err)?;
    let states = store.states(range.clone()).map_err(err)?;
    let image_hw = store.layout().image_hw;
    let images =
        store
            .images(range.clone())
            .map_err(err)?
            .zip(image_hw)
            .map(|(rgb, (height, width))| EpisodeImages {
                height,
                width,
                frames,
                rgb,
            });
    let true_progress = store.progress(range.clone()).map_err(err)?;
    let true_importance = store.importance(range).map_err(err)?;
    let r = task.relationships.len();
    let d = aux_inputs(E);
    let n = raw_points.len() / frames.max(1);
    let mut scene: Box<Scene<N, E, P>> = Box::default();
    let mut cloud = Box::new([[0.0_f32; PAIR_FEATURES]; P]);
    let mut points: Vec<ObservedPoint> = Vec::with_capacity(n);
    let mut clouds = vec![0.0_f32; frames * r * P * PAIR_FEATURES];
    let mut observed = vec![false; frames * r];
    let mut features = vec![0.0_f32; frames * d];
    for f in 0..frames {
        points.clear();
        points.extend(
            raw_points[f * n..(f + 1) * n]
                .iter()
                .zip(&raw_entities[f * n..(f + 1) * n])
                .map(|(&xyz, &entity)| ObservedPoint { xyz, entity }),
        );
        let mut input = InputReport::default();
        scene.ingest(&points, task.budget.min_points_per_entity, &mut input);
        for (k, rel) in task.relationships.iter().enumerate() {
            let (a, b) = (usize::from(rel.a), usize::from(rel.b));
            if scene.observed(a) && scene.observed(b) {
                scene.relationship_cloud(task, rel, &mut cloud);
                let at = (f * r + k) * P * PAIR_FEATURES;
                clouds[at..at + P * PAIR_FEATURES].copy_from_slice(cloud.as_flattened());
                observed[f * r + k] = true;
            }
        }
        let summaries: [_; E] = core::array::from_fn(|e| *scene.summary(e));
        let s = states[f];
        let ee = EePose {
            position: [s[0], s[1], s[2]],
            orientation: [s[3], s[4], s[5], s[6]],
        };
        estimator::features(
            &summaries,
            task.budget.observation_points,
            &ee,
            s[7],
            &mut features[f * d..(f + 1) * d],
        );
    }
    Ok(EpisodeData {
        episode,
        frames,
        relationships: r,
        points: P,
        clouds,
        observed,
        features,
        raw_points,
        raw_entities,
        states,
        images,
        true_progress,
        true_importance,
    })
}

/// A fingerprint of a store's episodes (FNV-1a 64 over the task name, every episode's length and
/// its robot states): the bundle records it for the demonstrations it was trained and
/// calibrated on, so evaluation can refuse to test on those same episodes.
pub fn store_hash(store: &EpisodeStore) -> Result<u64, String> {
    let mut hash = firmware_like_runtime::hash::Fnv1a64::new();
    hash.write(store.layout().task.as_bytes());
    hash.write(&(store.len() as u64).to_le_bytes());
    for e in 0..store.len() {
        let range = store.episode_range(e);
        hash.write(&(range.len() as u64).to_le_bytes());
        let states = store
            .states(range)
            .map_err(|err| format!("{}: {err}", store.path().display()))?;
        for s in states {
            for v in s {
                hash.write(&v.to_le_bytes());
            }
        }
    }
    Ok(hash.finish())
}
