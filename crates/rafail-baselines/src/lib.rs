//! The Scene ablation and the OOD baselines of RAFAIL's evaluation (paper section IV, Table I
//! baselines and Table II "Scene"; METHOD.md 3), as extra rows of `rafail_eval`'s tables.
//!
//! - **Scene**: the task's encoder network trained on the whole observation point cloud (every
//!   point of the frame, entities, background and distractors, as a point-cloud policy's
//!   encoder sees it; [`scene`]) with the scene triplet rule and the relationship encoder's
//!   training budget, and one FiLM-RND (RAFAIL's code, sizes and budget) on its latent,
//!   conditioned on the progress the deployed detector uses (the bundle's estimator,
//!   [`progress`]; on the calibration demonstrations the progress of RAFAIL's held-out
//!   records, [`Folds::held_out`]). No relationship importance.
//! - **Baselines** on a global scene latent: the mean- and the max-pool over the points of the
//!   Scene encoder's concatenated EdgeConv features of the same whole cloud (the paper pools
//!   the policy's tokens; we pool the same encoder's per-point features), each pooling its own
//!   row: FIPER-style RND, PCA-kmeans, logpZO and logpO ([`scorers`]).
//! - **Policy rows** ([`policy`], `rafail eval --policy`): the same scorers on the learned
//!   policy's observation embedding, ACE and FIPER on the chunks it samples ([`ace`]), fitted
//!   and calibrated on the same demonstrations and folds (`FitPlan`, `calibrate_row`).
//! - **Thresholds** ([`calibrate`]): split CP on the held-out successful demonstrations'
//!   episode maxima at the task's alpha, with the cross-fitting folds of RAFAIL's training
//!   report, so every row has the same calibration episodes and reaches the same alpha: each
//!   fold is scored by scorers fitted on the other training demonstrations, and the deployed
//!   scorers (the ones applied to the rollouts) are fitted on all of them. The Scene encoder is
//!   trained once on all training demonstrations, as RAFAIL's encoder is under cross-fitting.
//!   FAIL-Detect's time-varying CP band gives extra rows (`<row> + CP band`), its parts chosen
//!   so that its quantile reaches the task's alpha when the held-out count allows
//!   ([`BandConfig::reach_alpha`]); every row's hyperparameters name the achieved alpha.
//!
//! Entry points: [`fit`] on the demonstrations, then [`score_store`] (or [`score_episodes`])
//! on the rollouts; both report their seconds per stage. Rollouts and demonstrations are the
//! only data: no rollout trains or calibrates anything, and a rollout store that is the
//! bundle's demonstration store is refused.

// Loops over frames and fits address several parallel arrays at once.
#![allow(clippy::needless_range_loop)]

pub mod ace;
pub mod calibrate;
pub mod config;
pub mod policy;
pub mod progress;
pub mod scene;
pub mod scorers;

use std::path::Path;
use std::time::Instant;

use burn::tensor::{Device, Tensor, TensorData};
use firmware_like_runtime::bundle::{Bundle, Shapes};
use firmware_like_runtime::tables::TaskTable;
use rafail_data::EpisodeStore;
use rafail_eval::{MethodEval, Verdict};
use rafail_train::conformal::Quantile;
use rafail_train::data::{EpisodeData, load_episode, store_hash};
use rafail_train::encoder::floats;
use rafail_train::fit::{EncoderConfig, FrameLabels, RndConfig, train_rnds};
use rafail_train::replay::StepRecord;
use rafail_train::rnd::Rnd;
use rayon::prelude::*;

pub use calibrate::Band;
pub use config::{
    AceConfig, BandConfig, BandRows, BaselineConfig, FlowConfig, GlobalRndConfig, PcaKmeansConfig,
    SceneConfig,
};
use progress::ProgressEstimator;
use scene::{Latents, SCENE_POINTS, SceneClouds, embed, latent_widths, train_scene_encoder};
use scorers::{FlowBank, PcaKmeans, RndBank};

/// Which demonstrations train and which calibrate: the training report's
/// `training_episodes` and `folds` (store episode indices of successful demonstrations).
#[derive(Clone, Copy, Debug)]
pub struct Folds<'a> {
    /// Demonstrations that train the Scene encoder and the deployed scorers.
    pub training: &'a [usize],
    /// Calibration folds: fold `f` is scored by scorers fitted on `training` minus fold `f`.
    /// Cross-fitting: a partition of `training`; split calibration: one fold disjoint from it.
    pub folds: &'a [Vec<usize>],
    /// The progress RAFAIL's own calibration used on each calibration demonstration, so the
    /// Scene row is calibrated on the same held-out progress (with cross-fitting each fold's
    /// estimator's, which never saw the fold). `None`: the bundle's estimator on every
    /// demonstration (in-sample for a cross-fitted bundle).
    pub held_out: Option<HeldOutProgress<'a>>,
}

/// RAFAIL's held-out calibration records (the training report's `calibration_episodes` and
/// `calibration_traces`, in the same order).
#[derive(Clone, Copy, Debug)]
pub struct HeldOutProgress<'a> {
    /// Store indices of the calibration demonstrations.
    pub episodes: &'a [usize],
    /// Their per-step records; only `progress` is read.
    pub traces: &'a [Vec<StepRecord>],
}

/// The pooled global latent a baseline row uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pool {
    /// Mean over points.
    Mean,
    /// Max over points.
    Max,
}

impl Pool {
    fn name(self) -> &'static str {
        match self {
            Pool::Mean => "mean",
            Pool::Max => "max",
        }
    }
}

/// A score of a row.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    /// FiLM-RND on the Scene latent with progress.
    Scene,
    /// FIPER-style RND on a global latent.
    Rnd(Pool),
    /// PCA + KMeans on a global latent.
    PcaKmeans(Pool),
    /// FAIL-Detect's logpZO on a global latent.
    LogpZO(Pool),
    /// FAIL-Detect's logpO on a global latent.
    LogpO(Pool),
}

impl Method {
    /// Every method, in row order.
    pub const ALL: [Method; 9] = [
        Method::Scene,
        Method::Rnd(Pool::Mean),
        Method::Rnd(Pool::Max),
        Method::PcaKmeans(Pool::Mean),
        Method::PcaKmeans(Pool::Max),
        Method::LogpZO(Pool::Mean),
        Method::LogpZO(Pool::Max),
        Method::LogpO(Pool::Mean),
        Method::LogpO(Pool::Max),
    ];

    /// Row name, e.g. `RND (mean)`.
    pub fn name(self) -> String {
        match self {
            Method::Scene => "Scene".to_string(),
            Method::Rnd(p) => format!("RND ({})", p.name()),
            Method::PcaKmeans(p) => format!("PCA-kmeans ({})", p.name()),
            Method::LogpZO(p) => format!("logpZO ({})", p.name()),
            Method::LogpO(p) => format!("logpO ({})", p.name()),
        }
    }

    fn banded(self, rows: BandRows) -> bool {
        match rows {
            BandRows::None => false,
            BandRows::All => true,
            BandRows::FailDetect => matches!(self, Method::LogpZO(_) | Method::LogpO(_)),
        }
    }
}

/// One row's calibration.
#[derive(Clone, Debug)]
pub struct RowCalibration {
    /// The method.
    pub method: Method,
    /// Held-out score trace of every calibration demonstration (order of
    /// [`Fitted::calibration_episodes`]).
    pub heldout: Vec<Vec<f32>>,
    /// Consecutive steps over the threshold an alarm needs: the task's
    /// `detection.persistence_ticks` for the Scene ablation (RAFAIL's rule on another
    /// representation), 1 for the baselines (their published rule).
    pub persistence_ticks: u16,
    /// The episode-statistic split-CP threshold ([`calibrate::episode_threshold`]).
    pub threshold: Quantile,
    /// The time-varying band, when this row has one.
    pub band: Option<Band>,
}

/// Everything fitted on the demonstrations.
#[derive(Debug)]
pub struct Fitted {
    /// Task name.
    pub task: String,
    /// The configuration.
    pub config: BaselineConfig,
    /// Fingerprint of the demonstration store.
    pub data_hash: u64,
    /// Training demonstrations (store indices).
    pub training_episodes: Vec<usize>,
    /// Calibration demonstrations, the folds concatenated (store indices).
    pub calibration_episodes: Vec<usize>,
    /// The folds.
    pub folds: Vec<Vec<usize>>,
    /// Whether the calibration traces used RAFAIL's held-out progress ([`Folds::held_out`])
    /// rather than the bundle estimator's.
    pub held_out_progress: bool,
    /// Target alpha (the task's).
    pub alpha: f32,
    /// Scene encoder weights in bundle order (BatchNorm folded).
    pub scene_weights: Vec<f32>,
    /// Scene encoder triplet loss per step.
    pub encoder_curve: Vec<f32>,
    /// Per row.
    pub rows: Vec<RowCalibration>,
    /// Seconds per stage.
    pub seconds: Vec<(String, f64)>,
    /// The task's `detection.evidence_ticks`: the Scene ablation's trace is the moving average
    /// of its scores, like RAFAIL's detector's statistic.
    scene_evidence_ticks: u16,
    estimator: ProgressEstimator,
    /// Scene FiLM-RND, one per fit (folds then deployed).
    scene_rnds: Vec<Rnd>,
    /// Fits `0..J` on mean latents, `J..2J` on max latents.
    rnd: RndBank,
    pca: PcaKmeans,
    flow: FlowBank,
    fits: usize,
    concat: usize,
    latent: usize,
    device: Device,
}

/// Rows for the rollouts.
#[derive(Debug)]
pub struct Scored {
    /// One row per method (and band), verdicts in rollout order.
    pub methods: Vec<MethodEval>,
    /// Seconds per stage.
    pub seconds: Vec<(String, f64)>,
}

struct Clock {
    at: Instant,
    seconds: Vec<(String, f64)>,
}

impl Clock {
    fn new() -> Clock {
        Clock {
            at: Instant::now(),
            seconds: Vec::new(),
        }
    }

    fn lap(&mut self, stage: &str) {
        self.seconds
            .push((stage.to_string(), self.at.elapsed().as_secs_f64()));
        self.at = Instant::now();
    }
}

/// Per-demo inputs after loading.
struct Demo {
    clouds: SceneClouds,
    progress: Vec<f32>,
}

fn load(
    task: &'static TaskTable,
    store: &EpisodeStore,
    episode: usize,
) -> Result<EpisodeData, String> {
    let mut data = load_episode(task, store, episode)
        .map_err(|e| format!("{} episode {episode}: {e}", store.path().display()))?;
    data.images = None;
    Ok(data)
}

/// The row's alpha: the target and the achieved one, and why they differ.
fn alpha_text(target: f32, q: &Quantile, n: usize) -> String {
    if q.clamped {
        format!(
            "{:.4} achieved, NOT the target {target}: {n} calibration scores reach at best \
             1/(n+1) (the largest score is the threshold)",
            q.achieved_alpha
        )
    } else {
        format!("{} achieved (target {target})", q.achieved_alpha)
    }
}

/// The FIPER-style RND scorer on `width`-dim rows, for the hyperparameters.
pub(crate) fn rnd_scorer(c: &BaselineConfig, width: usize) -> String {
    format!(
        "FIPER-style RND: target {} -> {:?} -> {} (frozen), predictor {} -> \
         {:?} -> {}, ReLU, orthogonal init gain sqrt(2), zero bias; score = L2 \
         distance; {} steps, batch {}, AdamW {} (weight decay {})",
        width,
        c.rnd.target_widths,
        c.rnd.output,
        width,
        c.rnd.predictor_widths,
        c.rnd.output,
        c.rnd.steps,
        c.rnd.batch,
        c.rnd.learning_rate,
        c.rnd.weight_decay
    )
}

/// PCA-kmeans with the deployed fit's `(components, clusters)`, for the hyperparameters.
pub(crate) fn pca_scorer(c: &BaselineConfig, (comp, k): (usize, usize)) -> String {
    format!(
        "PCA {comp} components (centred, linfa) + KMeans {k} clusters (linfa, \
         k-means++, {} runs, <= {} iterations; configured {} clusters, at \
         least {} frames per cluster); score = distance to the nearest \
         centroid",
        c.pca_kmeans.runs,
        c.pca_kmeans.max_iterations,
        c.pca_kmeans.clusters,
        c.pca_kmeans.min_frames_per_cluster
    )
}

/// Flow matching with logpZO's or (`logpo`) logpO's score, for the hyperparameters.
pub(crate) fn flow_scorer(c: &BaselineConfig, logpo: bool) -> String {
    let score = if !logpo {
        "FAIL-Detect's logpZO, ||x + v(x, 0)||^2".to_string()
    } else {
        format!(
            "FAIL-Detect's logpO, negated: -log N(z; 0, I) - tr(dv/dx at t = 0) = \
             0.5 ||z||^2 + 0.5 D ln(2 pi) - div v with z = x + v(x, 0), the \
             divergence by Hutchinson's estimator with {} seeded Rademacher probes \
             (exact reverse-mode products; FAIL-Detect: one Gaussian probe, finite \
             difference)",
            c.flow.probes
        )
    };
    format!(
        "flow matching x_t = x0 + t (eps - x0), target eps - x0; velocity MLP \
         [x, t] -> {:?} -> x (ReLU); {} steps, batch {}, Adam {}; score = {score}",
        c.flow.widths, c.flow.steps, c.flow.batch, c.flow.learning_rate
    )
}

/// The threshold, persistence and alpha entries of a row calibrated on `heldout` traces
/// (split CP threshold `q`), or of its band row when `band` is given.
pub(crate) fn threshold_entries(
    c: &BaselineConfig,
    alpha: f32,
    heldout: usize,
    q: &Quantile,
    persistence_ticks: u16,
    band: Option<&Band>,
) -> Vec<(String, String)> {
    let kv = |k: &str, v: String| (k.to_string(), v);
    let mut out = Vec::new();
    if let Some(b) = band {
        let share = if c.band.reach_alpha
            && b.first.len()
                < (c.band.first_part * (b.first.len() + b.rest.len()) as f32).round() as usize
        {
            format!(
                " (fewer than FAIL-Detect's {}% so that the {} left reach alpha {})",
                (c.band.first_part * 100.0).round(),
                b.rest.len(),
                alpha
            )
        } else {
            String::new()
        };
        out.push(kv(
            "threshold",
            format!(
                "FAIL-Detect time-varying CP band (fixed sign): mu(t) + h s(t), mu/s from \
                 {} held-out demos{share}, h = {:.4e} from the other {} (rank {}{}), s floor \
                 {} x mean s",
                b.first.len(),
                b.h.threshold,
                b.rest.len(),
                b.h.rank,
                if b.h.clamped { ", clamped" } else { "" },
                c.band.s_floor
            ),
        ));
        out.push(kv("alpha", alpha_text(alpha, &b.h, b.rest.len())));
    } else {
        out.push(kv(
            "threshold",
            format!(
                "{:.4e} (split CP on held-out episode maxima, rank {} of {}{})",
                q.threshold,
                q.rank,
                heldout,
                if q.clamped { ", clamped" } else { "" }
            ),
        ));
        out.push(kv(
            "persistence_ticks",
            if persistence_ticks > 1 {
                format!(
                    "{} (alarm when {} consecutive steps exceed the threshold, calibrated on \
                     each episode's maximum of the running minimum of {} steps; the task's \
                     detection rule)",
                    persistence_ticks, persistence_ticks, persistence_ticks
                )
            } else {
                "1 (alarm on the first step over the threshold)".to_string()
            },
        ));
        out.push(kv("alpha", alpha_text(alpha, q, heldout)));
    }
    out
}

/// The calibration episodes entry: the `calibration` demonstrations cross-fitted in `folds`
/// folds, the rollouts scored by the fit on all `training` demonstrations.
pub(crate) fn calibration_entry(
    calibration: &[usize],
    folds: usize,
    training: usize,
) -> (String, String) {
    (
        "calibration episodes".to_string(),
        format!(
            "{calibration:?} (cross-fitted in RAFAIL's {folds} folds: each fold scored by a fit \
             on the other training demonstrations; rollouts scored by the fit on all {training})"
        ),
    )
}

/// The verdict of a row that alarms at `alarm` (no attribution: the baselines score the whole
/// observation).
pub(crate) fn alarm_verdict(alarm: Option<usize>) -> Verdict {
    Verdict {
        predicted_failure: alarm.is_some(),
        first_alarm_step: alarm,
        firing_relationship: None,
    }
}

/// Where the Scene encoder's steps and anchors come from, for the hyperparameters.
fn budget_note(encoder: &EncoderConfig) -> String {
    let d = SceneConfig::default().encoder;
    if (encoder.steps, encoder.anchors) == (d.steps, d.anchors) {
        format!(
            "the scene encoder's default budget (config::SCENE_ENCODER_STEPS = {} steps of {} \
             anchors)",
            d.steps, d.anchors
        )
    } else {
        format!(
            "not the scene encoder's default budget ({} x {}): the training configuration's when \
             set by BaselineConfig::with_training_budget",
            d.steps, d.anchors
        )
    }
}

/// The demonstrations of a fit, checked: the store (the bundle's own), which demonstrations
/// calibrate and which each fit trains on. Shared by [`fit`] and [`policy::fit`], so every row
/// is fitted and calibrated on the same episodes.
pub(crate) struct FitPlan {
    /// The demonstration store.
    pub store: EpisodeStore,
    /// Its fingerprint (the bundle's `data_hash`).
    pub data_hash: u64,
    /// Calibration demonstrations, the folds concatenated.
    pub calibration: Vec<usize>,
    /// Every demonstration read (training and calibration), sorted.
    pub needed: Vec<usize>,
    /// Training demonstrations of each fit: one per fold (training minus the fold), then the
    /// deployed one (all training).
    pub fit_sets: Vec<Vec<usize>>,
}

impl FitPlan {
    /// Opens `demos` for `task` and checks it against `bundle` and `folds`.
    pub fn of(
        task: &'static TaskTable,
        bundle: &Bundle,
        demos: &Path,
        folds: Folds<'_>,
    ) -> Result<FitPlan, String> {
        let at = demos.display();
        let store = EpisodeStore::open_for_task(demos, task).map_err(|e| format!("{at}: {e}"))?;
        let data_hash = store_hash(&store)?;
        if data_hash != bundle.calibration.data_hash {
            return Err(format!(
                "{at}: these are not the demonstrations the bundle was trained on (store \
                 fingerprint {data_hash:016x}, the bundle's data_hash {:016x}); pass the training \
                 report's demonstration store",
                bundle.calibration.data_hash
            ));
        }
        if folds.folds.is_empty() || folds.folds.iter().any(Vec::is_empty) {
            return Err(
                "no calibration folds (or an empty one): pass the training report's \
                        `folds`"
                    .to_string(),
            );
        }
        let calibration: Vec<usize> = folds.folds.concat();
        let mut needed: Vec<usize> = folds.training.iter().chain(&calibration).copied().collect();
        needed.sort_unstable();
        needed.dedup();
        for &e in &needed {
            if e >= store.len() {
                return Err(format!(
                    "{at}: demonstration {e} does not exist (the store has {} episodes); is the \
                     training report of this store?",
                    store.len()
                ));
            }
            if !store
                .labels(e)
                .map_err(|err| format!("{at}: {err}"))?
                .success
            {
                return Err(format!(
                    "{at}: episode {e} is not a successful demonstration"
                ));
            }
        }
        // Fits: one per fold (training minus the fold), then the deployed one (all training).
        let mut fit_sets: Vec<Vec<usize>> = folds
            .folds
            .iter()
            .map(|fold| {
                folds
                    .training
                    .iter()
                    .copied()
                    .filter(|e| !fold.contains(e))
                    .collect()
            })
            .collect();
        fit_sets.push(folds.training.to_vec());
        if let Some(f) = fit_sets.iter().position(|s| s.len() < 2) {
            return Err(format!(
                "fit {f} would have {} training demonstrations; every fold needs at least 2 \
                 training demonstrations outside it",
                fit_sets[f].len()
            ));
        }
        Ok(FitPlan {
            store,
            data_hash,
            calibration,
            needed,
            fit_sets,
        })
    }
}

/// A row's thresholds from its held-out traces at `alpha`: the split-CP threshold of the
/// episode statistics with a persistence of `persistence_ticks` and, when `banded`, the
/// FAIL-Detect CP band with `config.band`'s parts. `name` prefixes the errors.
pub(crate) fn calibrate_row(
    heldout: &[Vec<f32>],
    name: &str,
    persistence_ticks: u16,
    banded: bool,
    alpha: f32,
    config: &BaselineConfig,
) -> Result<(Quantile, Option<Band>), String> {
    let threshold = calibrate::episode_threshold(heldout, alpha, persistence_ticks)
        .map_err(|err| format!("{name}: {err}"))?;
    let band = if banded {
        let (first, rest) = calibrate::band_parts(
            heldout.len(),
            config.band.first_part,
            alpha,
            config.band.reach_alpha,
            config.seed,
        )
        .ok_or_else(|| {
            format!(
                "the CP band needs at least 3 calibration demonstrations (got {}); set \
                 band.rows = \"none\"",
                heldout.len()
            )
        })?;
        Some(
            Band::fit(heldout, &first, &rest, alpha, config.band.s_floor)
                .map_err(|err| format!("{name}: {err}"))?,
        )
    } else {
        None
    };
    Ok((threshold, band))
}

/// The three whole-observation scorers (RND, PCA-kmeans, flow matching) fitted on `fits` (one
/// row set per fit, `width` values per frame), each reported and timed under its `stages` name:
/// the pooled scene latents and the policy's embeddings are fitted alike.
pub(crate) fn fit_global_scorers(
    device: &Device,
    fits: &[Vec<f32>],
    width: usize,
    config: &BaselineConfig,
    stages: [&str; 3],
    on_progress: &mut dyn FnMut(&str, usize, usize),
    clock: &mut Clock,
) -> Result<(RndBank, PcaKmeans, FlowBank), String> {
    let [rnd_stage, pca_stage, flow_stage] = stages;
    on_progress(rnd_stage, 0, 1);
    let rnd = RndBank::fit(
        device,
        fits,
        width,
        &config.rnd,
        config.std_floor,
        config.seed,
    )?;
    clock.lap(rnd_stage);
    on_progress(pca_stage, 0, 1);
    let pca = PcaKmeans::fit(fits, width, &config.pca_kmeans)?;
    clock.lap(pca_stage);
    on_progress(flow_stage, 0, 1);
    let flow = FlowBank::fit(
        device,
        fits,
        width,
        &config.flow,
        config.std_floor,
        config.seed,
    )?;
    clock.lap(flow_stage);
    Ok((rnd, pca, flow))
}

/// Fits the Scene row and every baseline on the demonstrations of `demos` (the store `bundle`
/// was trained on) with RAFAIL's `folds`. `on_progress(stage, done, total)` reports progress.
pub fn fit(
    task: &'static TaskTable,
    bundle: &Bundle,
    demos: &Path,
    folds: Folds<'_>,
    config: &BaselineConfig,
    on_progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<Fitted, String> {
    config.validate()?;
    let mut clock = Clock::new();
    let device = Device::flex();
    let estimator = ProgressEstimator::of(task, bundle)?;
    let FitPlan {
        store,
        data_hash,
        calibration,
        needed,
        fit_sets,
    } = FitPlan::of(task, bundle, demos, folds)?;
    let fits = fit_sets.len();

    let one_hot = config.scene.one_hot;
    let mut loaded: Vec<Demo> = Vec::with_capacity(needed.len());
    for (i, &e) in needed.iter().enumerate() {
        let data = load(task, &store, e)?;
        loaded.push(Demo {
            clouds: SceneClouds::of(task, &data, one_hot),
            progress: estimator.progress(&data),
        });
        on_progress("load demonstrations", i + 1, needed.len());
    }
    let slot = |e: usize| needed.binary_search(&e).expect("loaded");
    // Progress of the calibration traces: RAFAIL's held-out records where given, else the
    // bundle estimator's.
    if let Some(held_out) = folds.held_out
        && held_out.episodes.len() != held_out.traces.len()
    {
        return Err(format!(
            "held-out progress: {} calibration episodes but {} traces (a truncated training \
             report?)",
            held_out.episodes.len(),
            held_out.traces.len()
        ));
    }
    let calibration_progress: Vec<Vec<f32>> = calibration
        .iter()
        .map(|&e| {
            let estimated = &loaded[slot(e)].progress;
            let Some(held_out) = folds.held_out else {
                return Ok(estimated.clone());
            };
            let at = held_out
                .episodes
                .iter()
                .position(|&h| h == e)
                .ok_or_else(|| {
                    format!(
                        "held-out progress: calibration demonstration {e} of the folds has no \
                         trace in the training report"
                    )
                })?;
            let trace = &held_out.traces[at];
            if trace.len() != estimated.len() {
                return Err(format!(
                    "held-out progress: demonstration {e} has {} frames but its trace {} steps \
                     (a report of another store?)",
                    estimated.len(),
                    trace.len()
                ));
            }
            Ok(trace.iter().map(|s| s.progress).collect())
        })
        .collect::<Result<_, String>>()?;
    clock.lap("load demonstrations");

    let shapes = Shapes::of(task);
    let train_clouds: Vec<SceneClouds> = folds
        .training
        .iter()
        .map(|&e| loaded[slot(e)].clouds.clone())
        .collect();
    let train_progress: Vec<Vec<f32>> = folds
        .training
        .iter()
        .map(|&e| loaded[slot(e)].progress.clone())
        .collect();
    let (encoder, encoder_curve) = train_scene_encoder(
        &device,
        &shapes,
        &train_clouds,
        &train_progress,
        task.training.progress_tolerance,
        &config.scene.encoder,
        config.seed,
        &mut |done, total| on_progress("scene encoder", done, total),
    )?;
    drop(train_clouds);
    let scene_weights = encoder.export(&shapes.encoder_layout().expect("valid task table"));
    clock.lap("scene encoder");

    let mut latents: Vec<Latents> = Vec::with_capacity(loaded.len());
    for (i, demo) in loaded.iter().enumerate() {
        latents.push(embed(task, &scene_weights, &demo.clouds)?);
        on_progress("embed demonstrations", i + 1, loaded.len());
    }
    clock.lap("embed demonstrations");

    let (latent, concat) = latent_widths(task);
    let rows_of = |set: &[usize], pool: Pool| -> Vec<f32> {
        let mut out = Vec::new();
        for &e in set {
            let l = &latents[slot(e)];
            let src = match pool {
                Pool::Mean => &l.mean,
                Pool::Max => &l.max,
            };
            for f in 0..l.frames {
                if l.observed[f] {
                    out.extend_from_slice(&src[f * concat..(f + 1) * concat]);
                }
            }
        }
        out
    };
    let pooled_fits: Vec<Vec<f32>> = [Pool::Mean, Pool::Max]
        .iter()
        .flat_map(|&pool| fit_sets.iter().map(move |set| (set, pool)))
        .map(|(set, pool)| rows_of(set, pool))
        .collect();

    // Scene FiLM-RND: RAFAIL's `train_rnds`, with the fits in the place of relationships (a
    // frame of a demonstration is "observed" for fit j when fit j trains on it).
    let mut rnd_shapes = shapes.clone();
    rnd_shapes.relationships = fits as u32;
    let mut fake = Vec::with_capacity(loaded.len());
    let mut fake_latents = Vec::with_capacity(loaded.len());
    let mut fake_labels = Vec::with_capacity(loaded.len());
    for (i, &e) in needed.iter().enumerate() {
        let l = &latents[i];
        let mut observed = vec![false; l.frames * fits];
        let mut z = vec![0.0_f32; l.frames * fits * latent];
        for f in 0..l.frames {
            for (j, set) in fit_sets.iter().enumerate() {
                observed[f * fits + j] = l.observed[f] && set.contains(&e);
                z[(f * fits + j) * latent..][..latent]
                    .copy_from_slice(&l.scene[f * latent..(f + 1) * latent]);
            }
        }
        fake.push(EpisodeData {
            episode: e,
            frames: l.frames,
            relationships: fits,
            points: shapes.points_per_pair as usize,
            clouds: Vec::new(),
            observed,
            features: Vec::new(),
            raw_points: Vec::new(),
            raw_entities: Vec::new(),
            states: Vec::new(),
            images: None,
            true_progress: None,
            true_importance: None,
        });
        fake_latents.push(z);
        fake_labels.push(FrameLabels {
            progress: loaded[i].progress.clone(),
            importance: vec![1.0; l.frames * fits],
        });
    }
    let steps = config.scene.rnd.steps;
    let (scene_rnds, _) = train_rnds(
        &device,
        &rnd_shapes,
        &fake,
        &fake_latents,
        &fake_labels,
        &config.scene.rnd,
        config.seed,
        &mut |s| on_progress("scene RND", s.step, steps),
    )?;
    drop((fake, fake_latents, fake_labels));
    clock.lap("scene RND");

    let (rnd, pca, flow) = fit_global_scorers(
        &device,
        &pooled_fits,
        concat,
        config,
        ["global RND", "PCA-kmeans", "flow matching"],
        on_progress,
        &mut clock,
    )?;
    drop(pooled_fits);

    let mut fitted = Fitted {
        task: task.name.to_string(),
        config: config.clone(),
        data_hash,
        training_episodes: folds.training.to_vec(),
        calibration_episodes: calibration.clone(),
        folds: folds.folds.to_vec(),
        held_out_progress: folds.held_out.is_some(),
        alpha: task.detection.alpha,
        scene_weights,
        encoder_curve,
        rows: Vec::new(),
        seconds: Vec::new(),
        scene_evidence_ticks: task.detection.evidence_ticks,
        estimator,
        scene_rnds,
        rnd,
        pca,
        flow,
        fits,
        concat,
        latent,
        device,
    };
    // Held-out traces: each calibration demonstration scored by its fold's fit.
    let fold_of = |e: usize| {
        folds
            .folds
            .iter()
            .position(|fold| fold.contains(&e))
            .expect("calibration episodes come from the folds")
    };
    let mut rows = Vec::with_capacity(Method::ALL.len());
    for (m, method) in Method::ALL.into_iter().enumerate() {
        let heldout: Vec<Vec<f32>> = calibration
            .iter()
            .zip(&calibration_progress)
            .map(|(&e, progress)| fitted.trace(method, fold_of(e), &latents[slot(e)], progress))
            .collect();
        let persistence_ticks = match method {
            Method::Scene => task.detection.persistence_ticks,
            _ => 1,
        };
        let (threshold, band) = calibrate_row(
            &heldout,
            &method.name(),
            persistence_ticks,
            method.banded(config.band.rows),
            fitted.alpha,
            config,
        )?;
        rows.push(RowCalibration {
            method,
            persistence_ticks,
            heldout,
            threshold,
            band,
        });
        on_progress("calibrate", m + 1, Method::ALL.len());
    }
    fitted.rows = rows;
    clock.lap("calibrate");
    fitted.seconds = clock.seconds;
    Ok(fitted)
}

impl Fitted {
    /// Index of the deployed fit.
    fn deployed(&self) -> usize {
        self.fits - 1
    }

    /// The per-step score trace of `method` under fit `fit` (`NaN` where unobserved); for the
    /// Scene ablation averaged over the task's `detection.evidence_ticks`.
    fn trace(&self, method: Method, fit: usize, latents: &Latents, progress: &[f32]) -> Vec<f32> {
        let frames: Vec<usize> = (0..latents.frames)
            .filter(|&f| latents.observed[f])
            .collect();
        let gather = |src: &[f32], width: usize| -> Vec<f32> {
            frames
                .iter()
                .flat_map(|&f| src[f * width..(f + 1) * width].iter().copied())
                .collect()
        };
        let pooled = |pool: Pool| match pool {
            Pool::Mean => gather(&latents.mean, self.concat),
            Pool::Max => gather(&latents.max, self.concat),
        };
        let bank = |pool: Pool| match pool {
            Pool::Mean => fit,
            Pool::Max => self.fits + fit,
        };
        let scores: Vec<f32> = match method {
            Method::Scene => {
                let z = gather(&latents.scene, self.latent);
                let p: Vec<f32> = frames.iter().map(|&f| progress[f]).collect();
                let mut out = Vec::with_capacity(frames.len());
                for (zc, pc) in z.chunks(512 * self.latent).zip(p.chunks(512)) {
                    let n = pc.len();
                    let zt = Tensor::<2>::from_data(
                        TensorData::new(zc.to_vec(), [n, self.latent]),
                        &self.device,
                    );
                    let pt =
                        Tensor::<2>::from_data(TensorData::new(pc.to_vec(), [n, 1]), &self.device);
                    out.extend(floats(self.scene_rnds[fit].score(zt, pt)));
                }
                out
            }
            Method::Rnd(pool) => self.rnd.score(bank(pool), &pooled(pool), &self.device),
            Method::PcaKmeans(pool) => self.pca.score(bank(pool), &pooled(pool), self.concat),
            Method::LogpZO(pool) => self.flow.logpzo(bank(pool), &pooled(pool), &self.device),
            Method::LogpO(pool) => self.flow.logpo(bank(pool), &pooled(pool), &self.device),
        };
        let mut out = vec![f32::NAN; latents.frames];
        for (&f, s) in frames.iter().zip(scores) {
            out[f] = s;
        }
        if method == Method::Scene {
            calibrate::average(&mut out, self.scene_evidence_ticks);
        }
        out
    }

    /// Hyperparameters of `row` for the report.
    pub fn hyperparameters(&self, row: &RowCalibration, band: bool) -> Vec<(String, String)> {
        let c = &self.config;
        let kv = |k: &str, v: String| (k.to_string(), v);
        let mut out = Vec::new();
        let enc = &c.scene.encoder;
        let training = if enc.steps == 0 {
            "untrained: the seeded initialisation (encoder.steps = 0, as RAFAIL's relationship \
             encoder)"
                .to_string()
        } else {
            format!(
                "scene triplets (positive: same progress bin, other demo; negatives: other bin \
                 same demo, other bin other demo, at least {} bin(s) from the anchor's; bins of \
                 the progress tolerance on the bundle estimator's progress; importance weights \
                 1); {} steps x {} anchors (4 clouds each), Adam {}, margin {}, yaw +-{} deg, \
                 jitter {} m ({}); trained once on the {} training demonstrations (as RAFAIL's \
                 encoder under cross-fitting)",
                enc.negative_gap_bins,
                enc.steps,
                enc.anchors,
                enc.learning_rate,
                enc.margin,
                enc.yaw_deg,
                enc.jitter_m,
                budget_note(enc),
                self.training_episodes.len()
            )
        };
        let encoder = format!(
            "the task's DGCNN (same network as the relationship encoder) on the whole \
             observation point cloud: every finite point of the frame (entities, background and \
             distractors alike, no labels read), {SCENE_POINTS} points sampled uniformly without \
             replacement (a DP3-style policy samples 512-1024), centred, both one-hot columns \
             {} on every point (no label information); {training}",
            c.scene.one_hot,
        );
        let latent = |pool: Pool| {
            format!(
                "{}-pool over the {SCENE_POINTS} points of the whole observation cloud of their \
                 Scene-encoder features (concatenated EdgeConv outputs, {} dims), standardised \
                 per fit (std floor {})",
                pool.name(),
                self.concat,
                c.std_floor
            )
        };
        match row.method {
            Method::Scene => {
                out.push(kv("encoder", encoder));
                out.push(kv(
                    "scorer",
                    format!(
                        "FiLM-RND on the {}-dim scene latent conditioned on the bundle \
                         estimator's progress (the task's RND sizes); {} steps, batch {}, Adam \
                         {}{}; no relationship importance",
                        self.latent,
                        c.scene.rnd.steps,
                        c.scene.rnd.batch,
                        c.scene.rnd.learning_rate,
                        if c.scene.rnd == RndConfig::default() {
                            " (RAFAIL's RND budget: rafail_train's [rnd] defaults)"
                        } else {
                            ""
                        }
                    ),
                ));
            }
            Method::Rnd(pool) => {
                out.push(kv("global latent", latent(pool)));
                out.push(kv("scorer", rnd_scorer(c, self.concat)));
            }
            Method::PcaKmeans(pool) => {
                out.push(kv(
                    "global latent",
                    format!(
                        "{}-pool over the {SCENE_POINTS} points of the whole observation \
                         cloud of their Scene-encoder features (concatenated EdgeConv outputs, \
                         {} dims), not standardised",
                        pool.name(),
                        self.concat
                    ),
                ));
                let deployed = match pool {
                    Pool::Mean => self.deployed(),
                    Pool::Max => self.fits + self.deployed(),
                };
                out.push(kv("scorer", pca_scorer(c, self.pca.sizes[deployed])));
            }
            Method::LogpZO(pool) | Method::LogpO(pool) => {
                out.push(kv("global latent", latent(pool)));
                out.push(kv(
                    "scorer",
                    flow_scorer(c, matches!(row.method, Method::LogpO(_))),
                ));
            }
        }
        out.extend(threshold_entries(
            c,
            self.alpha,
            row.heldout.len(),
            &row.threshold,
            row.persistence_ticks,
            if band { row.band.as_ref() } else { None },
        ));
        out.push(calibration_entry(
            &self.calibration_episodes,
            self.folds.len(),
            self.training_episodes.len(),
        ));
        out.push(kv(
            "progress",
            if self.held_out_progress {
                "bundle estimator on training demonstrations and rollouts; on the calibration \
                 demonstrations the progress of RAFAIL's held-out records (with cross-fitting \
                 each fold's estimator, as RAFAIL's thresholds)"
            } else {
                "bundle estimator"
            }
            .to_string(),
        ));
        out.push(kv("seed", c.seed.to_string()));
        out
    }

    /// The rows for `rollouts` with `progress[r][step]` the progress the detector used at each
    /// step of rollout `r` (a `StepRecord::progress`, or [`Fitted::progress`]).
    pub fn rows_for(&self, latents: &[Latents], progress: &[Vec<f32>]) -> Vec<MethodEval> {
        let mut out = Vec::new();
        let verdict = alarm_verdict;
        for row in &self.rows {
            let traces: Vec<Vec<f32>> = latents
                .iter()
                .zip(progress)
                .map(|(l, p)| self.trace(row.method, self.deployed(), l, p))
                .collect();
            out.push(MethodEval {
                name: row.method.name(),
                hyperparameters: self.hyperparameters(row, false),
                verdicts: traces
                    .iter()
                    .map(|t| {
                        verdict(calibrate::first_alarm(
                            t,
                            row.threshold.threshold,
                            row.persistence_ticks,
                        ))
                    })
                    .collect(),
            });
            if let Some(band) = &row.band {
                out.push(MethodEval {
                    name: format!("{} + CP band", row.method.name()),
                    hyperparameters: self.hyperparameters(row, true),
                    verdicts: traces
                        .iter()
                        .map(|t| verdict(band.first_alarm(t)))
                        .collect(),
                });
            }
        }
        out
    }

    /// The progress the deployed detector computes for every frame of `episode` (the bundle's
    /// estimator).
    pub fn progress(&self, episode: &EpisodeData) -> Vec<f32> {
        self.estimator.progress(episode)
    }

    /// The scene latents of `episode`.
    pub fn latents(
        &self,
        task: &'static TaskTable,
        episode: &EpisodeData,
    ) -> Result<Latents, String> {
        self.check_task(task)?;
        embed(
            task,
            &self.scene_weights,
            &SceneClouds::of(task, episode, self.config.scene.one_hot),
        )
    }

    fn check_task(&self, task: &TaskTable) -> Result<(), String> {
        if task.name != self.task {
            return Err(format!(
                "the baselines were fitted for task `{}`, not `{}`",
                self.task, task.name
            ));
        }
        Ok(())
    }

    /// Lines for the report's notes.
    pub fn notes(&self) -> Vec<String> {
        let enc = &self.config.scene.encoder;
        let mut notes = vec![format!(
            "Scene and the baselines (RND, PCA-kmeans, logpZO, logpO) read the whole observation \
             point cloud, as a point-cloud policy's encoder does: every point of the frame \
             (entities, background, distractors; no labels), {SCENE_POINTS} sampled per frame. \
             Scene scores its own encoder's latent with progress (trained {} steps x {} anchors, \
             {}), the baselines the mean- or max-pool of that encoder's per-point features (the \
             paper pools the policy's tokens; this benchmark's policy has none). Their \
             thresholds are split CP on the same {} held-out demonstrations as RAFAIL's \
             (cross-fitted in the same {} folds); `+ CP band` rows use FAIL-Detect's \
             time-varying band. Rows without attribution leave the attribution column empty.",
            enc.steps,
            enc.anchors,
            budget_note(enc),
            self.calibration_episodes.len(),
            self.folds.len()
        )];
        notes.extend(self.alpha_notes());
        notes
    }

    /// One note per kind of threshold that does not reach the task's alpha.
    fn alpha_notes(&self) -> Vec<String> {
        let mut out = Vec::new();
        if let Some(row) = self.rows.iter().find(|r| r.threshold.clamped) {
            out.push(format!(
                "Scene and baseline split-CP thresholds: alpha {} is out of reach with {} \
                 held-out demonstrations; achieved alpha {:.4} (the largest episode maximum).",
                self.alpha,
                row.heldout.len(),
                row.threshold.achieved_alpha
            ));
        }
        if let Some(band) = self
            .rows
            .iter()
            .filter_map(|r| r.band.as_ref())
            .find(|b| b.h.clamped)
        {
            out.push(format!(
                "`+ CP band` rows: alpha {} is out of reach with {} band-quantile traces (of {} \
                 held-out; {} estimate mu and s); achieved alpha {:.4}.",
                self.alpha,
                band.rest.len(),
                band.first.len() + band.rest.len(),
                band.first.len(),
                band.h.achieved_alpha
            ));
        }
        out
    }
}

/// Scores already loaded `rollouts` (their progress per step in `progress`).
pub fn score_episodes(
    task: &'static TaskTable,
    fitted: &Fitted,
    rollouts: &[EpisodeData],
    progress: &[Vec<f32>],
) -> Result<Scored, String> {
    fitted.check_task(task)?;
    if rollouts.len() != progress.len() {
        return Err(format!(
            "{} progress traces for {} rollouts",
            progress.len(),
            rollouts.len()
        ));
    }
    let mut clock = Clock::new();
    let mut latents = Vec::with_capacity(rollouts.len());
    for (r, p) in rollouts.iter().zip(progress) {
        if p.len() != r.frames {
            return Err(format!(
                "rollout {}: {} progress values for {} steps",
                r.episode,
                p.len(),
                r.frames
            ));
        }
        latents.push(fitted.latents(task, r)?);
    }
    clock.lap("embed rollouts");
    let methods = fitted.rows_for(&latents, progress);
    clock.lap("score rollouts");
    Ok(Scored {
        methods,
        seconds: clock.seconds,
    })
}

/// Loads every rollout of `rollouts` (store order, the order of `TaskEval::episodes`) and
/// scores it, with the progress of the bundle's estimator. Refuses the demonstration store.
pub fn score_store(
    task: &'static TaskTable,
    fitted: &Fitted,
    rollouts: &Path,
    on_progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<Scored, String> {
    fitted.check_task(task)?;
    let at = rollouts.display();
    let store = EpisodeStore::open_for_task(rollouts, task).map_err(|e| format!("{at}: {e}"))?;
    if store_hash(&store)? == fitted.data_hash {
        return Err(format!(
            "{at}: this is the demonstration store the baselines were fitted and calibrated \
             on; score rollouts they have not seen"
        ));
    }
    let mut clock = Clock::new();
    let mut latents = Vec::with_capacity(store.len());
    let mut progress = Vec::with_capacity(store.len());
    // The rollouts in parallel, a few per core at a time (progress as they finish), kept in
    // store order: each embedding is independent.
    let batch = 2 * rayon::current_num_threads().max(1);
    for start in (0..store.len()).step_by(batch) {
        let end = (start + batch).min(store.len());
        let embedded: Vec<Result<(Vec<f32>, Latents), String>> = (start..end)
            .into_par_iter()
            .map(|e| {
                let episode = load(task, &store, e)?;
                Ok((fitted.progress(&episode), fitted.latents(task, &episode)?))
            })
            .collect();
        for one in embedded {
            let (p, l) = one?;
            progress.push(p);
            latents.push(l);
        }
        on_progress("embed rollouts", end, store.len());
    }
    clock.lap("load and embed rollouts");
    let methods = fitted.rows_for(&latents, &progress);
    clock.lap("score rollouts");
    Ok(Scored {
        methods,
        seconds: clock.seconds,
    })
}
