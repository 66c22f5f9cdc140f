//! The baselines on the learned policy (`rafail eval --policy`): the paper's baselines read the
//! policy that produced the rollouts, its observation embedding and its sampled action chunks,
//! where [`crate::fit`]'s read a scene encoder of this benchmark's own.
//!
//! - **OOD baselines on the policy's embedding**: `RND (policy)`, `PCA-kmeans (policy)`,
//!   `logpZO (policy)` and `logpO (policy)` are the scorers of [`crate::scorers`] with the
//!   policy's observation embedding of each frame (`rafail_policy::Decision::embedding`, the
//!   vector its velocity field and heads read; `Policy::observe` gives the same one for the
//!   same seed) as the latent, in place of the Scene encoder's pooled features. One latent, so
//!   one row each (the paper pools the policy's tokens by mean and by max; this policy
//!   max-pools its points inside, before the fusion with the state).
//! - **ACE** ([`crate::ace`]): at every frame `samples` chunks are sampled from independent
//!   noise (`Policy::decide`) and their TCP positions give FIPER's action-chunk entropy on a
//!   grid whose cell size comes from every position sampled on the calibration
//!   demonstrations ([`ace::cell_size`]); the trace is FIPER's running sum over
//!   [`AceConfig::window`](crate::AceConfig) steps.
//! - **FIPER**: `RND (policy)` AND `ACE`, each over its own threshold at the same step
//!   ([`ace::fiper_first_alarm`]).
//! - **Calibration**: exactly the scene baselines' ([`crate::fit`]): split CP on the held-out
//!   successful demonstrations' episode maxima at the task's alpha, in the cross-fitting folds
//!   of RAFAIL's training report (each fold scored by scorers fitted on the other training
//!   demonstrations, the rollouts by the scorers fitted on all of them), and FAIL-Detect's CP
//!   band for the rows [`BandRows`] names. ACE fits nothing: its held-out trace is the same
//!   under every fold.
//! - **Frames and seeds**: each frame is the store's point cloud, point labels and robot
//!   state, as the policy read it in the loop; the point draw and the noise of a frame are
//!   seeded by [`frame_seed`] (the configuration's seed, the store's fingerprint, the episode
//!   and the step), so the same stores and policy give the same rows.
//! - **In-sample caveat**: the policy is trained on every demonstration, the calibration ones
//!   included, so on them its embedding and its chunks are in-sample (as the Scene encoder's
//!   features are, trained once on all training demonstrations): their held-out scores can be
//!   lower than on unseen successes, and the rows' false-alarm rate on unseen data can exceed
//!   alpha. The rows' hyperparameters say so.

use std::path::Path;

use burn::tensor::Device;
use firmware_like_runtime::bundle::Bundle;
use firmware_like_runtime::tables::TaskTable;
use rafail_data::EpisodeStore;
use rafail_eval::MethodEval;
use rafail_policy::{Frame, Policy, PolicyConfig};
use rafail_train::conformal::Quantile;
use rafail_train::data::store_hash;
use rayon::prelude::*;

use crate::config::{BandRows, BaselineConfig};
use crate::scorers::{FlowBank, PcaKmeans, RndBank};
use crate::{
    Band, Clock, FitPlan, Folds, Scored, ace, alarm_verdict, alpha_text, calibrate, calibrate_row,
    calibration_entry, fit_global_scorers, flow_scorer, pca_scorer, rnd_scorer, threshold_entries,
};

/// The row combining `RND (policy)` and `ACE` (FIPER's "and").
pub const FIPER: &str = "FIPER";

/// A policy row with a calibration of its own (FIPER combines two of them).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PolicyMethod {
    /// FIPER-style RND on the policy embedding.
    Rnd,
    /// PCA + KMeans on the policy embedding.
    PcaKmeans,
    /// FAIL-Detect's logpZO on the policy embedding.
    LogpZO,
    /// FAIL-Detect's logpO on the policy embedding.
    LogpO,
    /// FIPER's action-chunk entropy of the policy's sampled chunks.
    Ace,
}

impl PolicyMethod {
    /// Every method, in row order.
    pub const ALL: [PolicyMethod; 5] = [
        PolicyMethod::Rnd,
        PolicyMethod::PcaKmeans,
        PolicyMethod::LogpZO,
        PolicyMethod::LogpO,
        PolicyMethod::Ace,
    ];

    /// Row name, e.g. `RND (policy)`.
    pub fn name(self) -> &'static str {
        match self {
            PolicyMethod::Rnd => "RND (policy)",
            PolicyMethod::PcaKmeans => "PCA-kmeans (policy)",
            PolicyMethod::LogpZO => "logpZO (policy)",
            PolicyMethod::LogpO => "logpO (policy)",
            PolicyMethod::Ace => "ACE",
        }
    }

    fn banded(self, rows: BandRows) -> bool {
        match rows {
            BandRows::None => false,
            BandRows::All => true,
            BandRows::FailDetect => matches!(self, PolicyMethod::LogpZO | PolicyMethod::LogpO),
        }
    }
}

/// One policy row's calibration.
#[derive(Clone, Debug)]
pub struct PolicyRowCalibration {
    /// The method.
    pub method: PolicyMethod,
    /// Held-out score trace of every calibration demonstration (order of
    /// [`PolicyFitted::calibration_episodes`]).
    pub heldout: Vec<Vec<f32>>,
    /// The split-CP threshold of the episode maxima (alarm on the first step over it).
    pub threshold: Quantile,
    /// The time-varying band, when this row has one.
    pub band: Option<Band>,
}

/// What the policy says about every frame of one episode.
#[derive(Clone, Debug, PartialEq)]
pub struct PolicyFrames {
    /// Frames.
    pub frames: usize,
    /// Width of the embedding.
    pub width: usize,
    /// The observation embedding of each frame, `[frame][width]`.
    pub embedding: Vec<f32>,
    /// The TCP positions of the sampled chunks, `[frame][sample][horizon step]`.
    pub positions: Vec<Vec<Vec<[f32; 3]>>>,
}

impl PolicyFrames {
    /// ACE of every frame on a grid of `cell` sized cells, then FIPER's running sum over
    /// `window` steps.
    pub fn ace_trace(&self, cell: [f32; 3], window: usize) -> Vec<f32> {
        let mut trace: Vec<f32> = self
            .positions
            .iter()
            .map(|chunks| ace::action_chunk_entropy(chunks, cell))
            .collect();
        ace::window_sum(&mut trace, window);
        trace
    }
}

/// The seed of the policy's point draw and noise at `step` of `episode` of the store with
/// fingerprint `store`: a fixed mix of the four (splitmix64's finaliser), so that every frame
/// has its own stream and the same inputs give the same rows.
pub fn frame_seed(seed: u64, store: u64, episode: usize, step: usize) -> u64 {
    let mut z = seed
        ^ store.rotate_left(29)
        ^ (episode as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ (step as u64).wrapping_mul(0xd1b5_4a32_d192_ed03);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Refuses a policy of another task (or of another relationship count).
pub fn check_policy(task: &TaskTable, policy: &Policy) -> Result<(), String> {
    if policy.task != task.name {
        return Err(format!(
            "a policy for task `{}`, not `{}`",
            policy.task, task.name
        ));
    }
    if policy.relationships != task.relationships.len() {
        return Err(format!(
            "a policy with {} relationships; task `{}` has {}",
            policy.relationships,
            task.name,
            task.relationships.len()
        ));
    }
    Ok(())
}

/// The policy's embedding and `samples` sampled chunks at every frame of `episode` of `store`
/// (fingerprint `store_hash`), each frame seeded by [`frame_seed`].
pub fn policy_frames(
    policy: &Policy,
    store: &EpisodeStore,
    store_hash: u64,
    episode: usize,
    samples: usize,
    seed: u64,
) -> Result<PolicyFrames, String> {
    let at = |err: rafail_data::DataError| {
        format!("{} episode {episode}: {err}", store.path().display())
    };
    let range = store.episode_range(episode);
    let frames = range.len();
    let (points, labels) = store.points(range.clone()).map_err(at)?;
    let states = store.states(range).map_err(at)?;
    let n = points.len() / frames.max(1);
    let mut out = PolicyFrames {
        frames,
        width: policy.config.embedding,
        embedding: Vec::with_capacity(frames * policy.config.embedding),
        positions: Vec::with_capacity(frames),
    };
    for (t, state) in states.iter().enumerate() {
        let frame = Frame {
            cloud: &points[t * n..(t + 1) * n],
            entities: &labels[t * n..(t + 1) * n],
            state,
        };
        let decision = policy.decide(frame, samples, frame_seed(seed, store_hash, episode, t));
        if decision.embedding.len() != out.width {
            return Err(format!(
                "the policy's embedding has {} values, its configuration says {}",
                decision.embedding.len(),
                out.width
            ));
        }
        out.embedding.extend_from_slice(&decision.embedding);
        out.positions.push(
            decision
                .chunks
                .iter()
                .map(|chunk| chunk.iter().map(|a| [a[0], a[1], a[2]]).collect())
                .collect(),
        );
    }
    Ok(out)
}

/// The policy on one store: what [`policy_frames`] needs besides the episode.
struct Observer<'a> {
    policy: &'a Policy,
    store: &'a EpisodeStore,
    store_hash: u64,
    samples: usize,
    seed: u64,
}

impl Observer<'_> {
    /// [`policy_frames`] of `episodes`, in parallel a few per core at a time (progress as
    /// they finish, under `stage`), each reduced by `keep` at once; in `episodes` order.
    fn episodes<T: Send>(
        &self,
        episodes: &[usize],
        keep: &(dyn Fn(PolicyFrames) -> T + Sync),
        stage: &str,
        on_progress: &mut dyn FnMut(&str, usize, usize),
    ) -> Result<Vec<T>, String> {
        let mut out = Vec::with_capacity(episodes.len());
        let batch = 2 * rayon::current_num_threads().max(1);
        for chunk in episodes.chunks(batch) {
            let observed: Vec<Result<T, String>> = chunk
                .par_iter()
                .map(|&e| {
                    policy_frames(
                        self.policy,
                        self.store,
                        self.store_hash,
                        e,
                        self.samples,
                        self.seed,
                    )
                    .map(keep)
                })
                .collect();
            for one in observed {
                out.push(one?);
            }
            on_progress(stage, out.len(), episodes.len());
        }
        Ok(out)
    }
}

/// Everything fitted on the demonstrations for the policy rows.
#[derive(Debug)]
pub struct PolicyFitted {
    /// Task name.
    pub task: String,
    /// The configuration (`rnd`, `pca_kmeans`, `flow`, `band`, `ace`, `seed`, `std_floor`).
    pub config: BaselineConfig,
    /// Fingerprint of the demonstration store.
    pub data_hash: u64,
    /// Training demonstrations (store indices).
    pub training_episodes: Vec<usize>,
    /// Calibration demonstrations, the folds concatenated (store indices).
    pub calibration_episodes: Vec<usize>,
    /// The folds.
    pub folds: Vec<Vec<usize>>,
    /// Target alpha (the task's).
    pub alpha: f32,
    /// Chunks sampled per frame for ACE.
    pub samples: usize,
    /// ACE's cell size per axis (m).
    pub cell: [f32; 3],
    /// The policy's configuration (sizes, for the hyperparameters).
    pub policy: PolicyConfig,
    /// Per row.
    pub rows: Vec<PolicyRowCalibration>,
    /// Seconds per stage.
    pub seconds: Vec<(String, f64)>,
    /// Fits `0..J`, the last the deployed one.
    rnd: RndBank,
    pca: PcaKmeans,
    flow: FlowBank,
    fits: usize,
    device: Device,
}

/// Fits the policy rows on the demonstrations of `demos` (the store `bundle` was trained on,
/// which should be the one `policy` was trained on) with RAFAIL's `folds`. `on_progress(stage,
/// done, total)` reports progress.
pub fn fit(
    task: &'static TaskTable,
    bundle: &Bundle,
    policy: &Policy,
    demos: &Path,
    folds: Folds<'_>,
    config: &BaselineConfig,
    on_progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<PolicyFitted, String> {
    config.validate()?;
    check_policy(task, policy)?;
    let samples = config.ace.samples.unwrap_or(policy.config.act_samples);
    if samples < 2 {
        return Err(format!(
            "ACE needs at least 2 sampled chunks per frame; the policy's act_samples is {} (set \
             ace.samples)",
            policy.config.act_samples
        ));
    }
    let mut clock = Clock::new();
    let device = Device::flex();
    let plan = FitPlan::of(task, bundle, demos, folds)?;
    let fits = plan.fit_sets.len();
    let observer = Observer {
        policy,
        store: &plan.store,
        store_hash: plan.data_hash,
        samples,
        seed: config.seed,
    };
    let frames = observer.episodes(
        &plan.needed,
        &|frames| frames,
        "policy on demonstrations",
        on_progress,
    )?;
    let slot = |e: usize| plan.needed.binary_search(&e).expect("observed");
    clock.lap("policy on demonstrations");

    let cell = ace::cell_size(plan.calibration.iter().flat_map(|&e| {
        frames[slot(e)]
            .positions
            .iter()
            .flatten()
            .flatten()
            .copied()
    }))
    .ok_or_else(|| {
        "ACE: the chunks sampled on the calibration demonstrations have no finite positions \
         with a range, so there is no grid cell size"
            .to_string()
    })?;
    let ace_traces: Vec<Vec<f32>> = frames
        .iter()
        .map(|f| f.ace_trace(cell, config.ace.window))
        .collect();
    clock.lap("ACE");

    let width = policy.config.embedding;
    let fit_rows: Vec<Vec<f32>> = plan
        .fit_sets
        .iter()
        .map(|set| {
            set.iter()
                .flat_map(|&e| frames[slot(e)].embedding.iter().copied())
                .collect()
        })
        .collect();
    let (rnd, pca, flow) = fit_global_scorers(
        &device,
        &fit_rows,
        width,
        config,
        ["policy RND", "policy PCA-kmeans", "policy flow matching"],
        on_progress,
        &mut clock,
    )?;
    drop(fit_rows);

    let mut fitted = PolicyFitted {
        task: task.name.to_string(),
        config: config.clone(),
        data_hash: plan.data_hash,
        training_episodes: folds.training.to_vec(),
        calibration_episodes: plan.calibration.clone(),
        folds: folds.folds.to_vec(),
        alpha: task.detection.alpha,
        samples,
        cell,
        policy: policy.config.clone(),
        rows: Vec::new(),
        seconds: Vec::new(),
        rnd,
        pca,
        flow,
        fits,
        device,
    };
    let fold_of = |e: usize| {
        folds
            .folds
            .iter()
            .position(|fold| fold.contains(&e))
            .expect("calibration episodes come from the folds")
    };
    for (m, method) in PolicyMethod::ALL.into_iter().enumerate() {
        let heldout: Vec<Vec<f32>> = plan
            .calibration
            .iter()
            .map(|&e| fitted.trace(method, fold_of(e), &frames[slot(e)], &ace_traces[slot(e)]))
            .collect();
        let (threshold, band) = calibrate_row(
            &heldout,
            method.name(),
            1,
            method.banded(config.band.rows),
            fitted.alpha,
            config,
        )?;
        fitted.rows.push(PolicyRowCalibration {
            method,
            heldout,
            threshold,
            band,
        });
        on_progress("calibrate policy rows", m + 1, PolicyMethod::ALL.len());
    }
    clock.lap("calibrate policy rows");
    fitted.seconds = clock.seconds;
    Ok(fitted)
}

impl PolicyFitted {
    /// Index of the deployed fit.
    fn deployed(&self) -> usize {
        self.fits - 1
    }

    /// The per-step score trace of `method` under fit `fit` (`ace` is the episode's ACE trace,
    /// which no fit changes).
    fn trace(
        &self,
        method: PolicyMethod,
        fit: usize,
        frames: &PolicyFrames,
        ace: &[f32],
    ) -> Vec<f32> {
        let rows = &frames.embedding;
        match method {
            PolicyMethod::Rnd => self.rnd.score(fit, rows, &self.device),
            PolicyMethod::PcaKmeans => self.pca.score(fit, rows, frames.width),
            PolicyMethod::LogpZO => self.flow.logpzo(fit, rows, &self.device),
            PolicyMethod::LogpO => self.flow.logpo(fit, rows, &self.device),
            PolicyMethod::Ace => ace.to_vec(),
        }
    }

    fn row(&self, method: PolicyMethod) -> &PolicyRowCalibration {
        self.rows
            .iter()
            .find(|r| r.method == method)
            .expect("every method is calibrated")
    }

    /// The embedding's description, for the hyperparameters.
    fn embedding_text(&self, standardised: bool) -> String {
        let p = &self.policy;
        format!(
            "the learned policy's {}-dim observation embedding of each frame (its point MLP {:?} \
             max-pooled over {} points drawn from the scene cloud above {} m, fused with its \
             state MLP {:?}: what its velocity field and heads read), {}; the policy was trained \
             on every demonstration, so on the calibration demonstrations the embedding is \
             in-sample (as the Scene encoder's features)",
            p.embedding,
            p.point_widths,
            p.points,
            p.crop_below_z.map_or("-inf".to_string(), |z| z.to_string()),
            p.state_widths,
            if standardised {
                format!("standardised per fit (std floor {})", self.config.std_floor)
            } else {
                "not standardised".to_string()
            }
        )
    }

    /// ACE's scorer, for the hyperparameters.
    fn ace_text(&self) -> String {
        let [x, y, z] = self.cell;
        format!(
            "FIPER's action-chunk entropy: {} chunks of {} steps sampled per frame from \
             independent noise (Policy::decide, {} Euler steps), at each horizon step the \
             sampled TCP positions counted on a 3-D grid of cells [{x:.4}, {y:.4}, {z:.4}] m \
             ({} x the range of every position sampled on the calibration demonstrations) from \
             the batch's minimum less 1% of its range, Shannon entropy in bits, mean over the \
             horizon; the policy was trained on every demonstration, so on the calibration \
             demonstrations its chunks are in-sample",
            self.samples,
            self.policy.horizon,
            self.policy.integration_steps,
            ace::CELL_SIZE_FACTOR
        )
    }

    fn window_text(&self) -> String {
        let w = self.config.ace.window;
        if w > 1 {
            format!("{w} (FIPER's running sum of the last {w} steps' ACE)")
        } else {
            "1 (each step's own ACE; FIPER's code searches the window on its test rollouts)"
                .to_string()
        }
    }

    fn seed_text(&self) -> String {
        format!(
            "{} (each frame's point draw and noise: frame_seed(seed, store fingerprint, episode, \
             step))",
            self.config.seed
        )
    }

    /// Hyperparameters of `row` (its band row with `band`) for the report.
    pub fn hyperparameters(&self, row: &PolicyRowCalibration, band: bool) -> Vec<(String, String)> {
        let c = &self.config;
        let kv = |k: &str, v: String| (k.to_string(), v);
        let mut out = Vec::new();
        match row.method {
            PolicyMethod::Rnd => {
                out.push(kv("policy embedding", self.embedding_text(true)));
                out.push(kv("scorer", rnd_scorer(c, self.policy.embedding)));
            }
            PolicyMethod::PcaKmeans => {
                out.push(kv("policy embedding", self.embedding_text(false)));
                out.push(kv("scorer", pca_scorer(c, self.pca.sizes[self.deployed()])));
            }
            PolicyMethod::LogpZO | PolicyMethod::LogpO => {
                out.push(kv("policy embedding", self.embedding_text(true)));
                out.push(kv(
                    "scorer",
                    flow_scorer(c, row.method == PolicyMethod::LogpO),
                ));
            }
            PolicyMethod::Ace => {
                out.push(kv("scorer", self.ace_text()));
                out.push(kv("window", self.window_text()));
            }
        }
        out.extend(threshold_entries(
            c,
            self.alpha,
            row.heldout.len(),
            &row.threshold,
            1,
            if band { row.band.as_ref() } else { None },
        ));
        out.push(calibration_entry(
            &self.calibration_episodes,
            self.folds.len(),
            self.training_episodes.len(),
        ));
        out.push(kv("seed", self.seed_text()));
        out
    }

    /// FIPER's hyperparameters.
    fn fiper_hyperparameters(&self) -> Vec<(String, String)> {
        let kv = |k: &str, v: String| (k.to_string(), v);
        let (rnd, ace) = (self.row(PolicyMethod::Rnd), self.row(PolicyMethod::Ace));
        let n = self.calibration_episodes.len();
        vec![
            kv(
                "parts",
                format!(
                    "{} AND {}: both over their own thresholds at the same step (FIPER's \"and\": \
                     the smaller of the two score-to-threshold ratios exceeds 1)",
                    PolicyMethod::Rnd.name(),
                    PolicyMethod::Ace.name()
                ),
            ),
            kv("policy embedding", self.embedding_text(true)),
            kv(
                "RND scorer",
                rnd_scorer(&self.config, self.policy.embedding),
            ),
            kv("ACE scorer", self.ace_text()),
            kv("ACE window", self.window_text()),
            kv(
                "threshold",
                format!(
                    "RND {:.4e} (rank {} of {n}{}), ACE {:.4e} (rank {} of {n}{}): each split CP \
                     on its held-out episode maxima",
                    rnd.threshold.threshold,
                    rnd.threshold.rank,
                    if rnd.threshold.clamped {
                        ", clamped"
                    } else {
                        ""
                    },
                    ace.threshold.threshold,
                    ace.threshold.rank,
                    if ace.threshold.clamped {
                        ", clamped"
                    } else {
                        ""
                    },
                ),
            ),
            kv(
                "alpha",
                format!(
                    "RND {}; ACE {}; an alarm needs both parts, so the combination's false-alarm \
                     rate is at most the smaller part's",
                    alpha_text(self.alpha, &rnd.threshold, n),
                    alpha_text(self.alpha, &ace.threshold, n)
                ),
            ),
            calibration_entry(
                &self.calibration_episodes,
                self.folds.len(),
                self.training_episodes.len(),
            ),
            kv("seed", self.seed_text()),
        ]
    }

    /// The rows for rollouts whose policy frames are `frames` and ACE traces `ace` (store order).
    pub fn rows_for(&self, frames: &[PolicyFrames], ace: &[Vec<f32>]) -> Vec<MethodEval> {
        let mut out = Vec::new();
        let traces_of = |method: PolicyMethod| -> Vec<Vec<f32>> {
            frames
                .iter()
                .zip(ace)
                .map(|(f, a)| self.trace(method, self.deployed(), f, a))
                .collect()
        };
        let mut kept = Vec::new();
        for row in &self.rows {
            let traces = traces_of(row.method);
            out.push(MethodEval {
                name: row.method.name().to_string(),
                hyperparameters: self.hyperparameters(row, false),
                verdicts: traces
                    .iter()
                    .map(|t| alarm_verdict(calibrate::first_alarm(t, row.threshold.threshold, 1)))
                    .collect(),
            });
            if let Some(band) = &row.band {
                out.push(MethodEval {
                    name: format!("{} + CP band", row.method.name()),
                    hyperparameters: self.hyperparameters(row, true),
                    verdicts: traces
                        .iter()
                        .map(|t| alarm_verdict(band.first_alarm(t)))
                        .collect(),
                });
            }
            if matches!(row.method, PolicyMethod::Rnd | PolicyMethod::Ace) {
                kept.push((row.method, traces));
            }
        }
        let parts = |m: PolicyMethod| {
            &kept
                .iter()
                .find(|(k, _)| *k == m)
                .expect("RND and ACE are rows")
                .1
        };
        let (rnd, ace_part) = (parts(PolicyMethod::Rnd), parts(PolicyMethod::Ace));
        let (rnd_threshold, ace_threshold) = (
            self.row(PolicyMethod::Rnd).threshold.threshold,
            self.row(PolicyMethod::Ace).threshold.threshold,
        );
        out.push(MethodEval {
            name: FIPER.to_string(),
            hyperparameters: self.fiper_hyperparameters(),
            verdicts: rnd
                .iter()
                .zip(ace_part)
                .map(|(r, a)| {
                    alarm_verdict(ace::fiper_first_alarm(r, rnd_threshold, a, ace_threshold))
                })
                .collect(),
        });
        out
    }

    /// Lines for the report's notes.
    pub fn notes(&self) -> Vec<String> {
        let mut notes = vec![format!(
            "The policy rows (RND, PCA-kmeans, logpZO and logpO on the learned policy's \
             {}-dim observation embedding; ACE on the {} chunks it samples per frame; FIPER, \
             RND and ACE together) read the policy that produced the rollouts, one call per \
             frame seeded by the store, the episode and the step. Their thresholds are split CP \
             on the same {} held-out demonstrations as RAFAIL's (the scorers cross-fitted in \
             the same {} folds; ACE fits nothing). The policy was trained on every \
             demonstration, so on the calibration demonstrations its embedding and its chunks \
             are in-sample (as the Scene encoder's features): their false-alarm rate on unseen \
             successes may exceed alpha.",
            self.policy.embedding,
            self.samples,
            self.calibration_episodes.len(),
            self.folds.len()
        )];
        if let Some(row) = self.rows.iter().find(|r| r.threshold.clamped) {
            notes.push(format!(
                "Policy rows' split-CP thresholds: alpha {} is out of reach with {} held-out \
                 demonstrations; achieved alpha {:.4} (the largest episode maximum).",
                self.alpha,
                row.heldout.len(),
                row.threshold.achieved_alpha
            ));
        }
        notes
    }
}

/// Scores every rollout of `rollouts` (store order, the order of `TaskEval::episodes`) with
/// `policy` (the one `fitted` was fitted with). Refuses the demonstration store.
pub fn score_store(
    task: &'static TaskTable,
    fitted: &PolicyFitted,
    policy: &Policy,
    rollouts: &Path,
    on_progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<Scored, String> {
    check_policy(task, policy)?;
    if fitted.task != task.name || policy.config != fitted.policy {
        return Err(format!(
            "the policy rows were fitted for task `{}` with another policy configuration",
            fitted.task
        ));
    }
    let at = rollouts.display();
    let store = EpisodeStore::open_for_task(rollouts, task).map_err(|e| format!("{at}: {e}"))?;
    let hash = store_hash(&store)?;
    if hash == fitted.data_hash {
        return Err(format!(
            "{at}: this is the demonstration store the policy rows were fitted and calibrated \
             on; score rollouts they have not seen"
        ));
    }
    let mut clock = Clock::new();
    let episodes: Vec<usize> = (0..store.len()).collect();
    // Each rollout's sampled positions are reduced to its ACE trace at once: only the
    // embeddings are kept for the scorers.
    let (cell, window) = (fitted.cell, fitted.config.ace.window);
    let observer = Observer {
        policy,
        store: &store,
        store_hash: hash,
        samples: fitted.samples,
        seed: fitted.config.seed,
    };
    let observed = observer.episodes(
        &episodes,
        &|mut frames: PolicyFrames| {
            let ace = frames.ace_trace(cell, window);
            frames.positions = Vec::new();
            (frames, ace)
        },
        "policy on rollouts",
        on_progress,
    )?;
    clock.lap("policy on rollouts");
    let (frames, ace): (Vec<PolicyFrames>, Vec<Vec<f32>>) = observed.into_iter().unzip();
    let methods = fitted.rows_for(&frames, &ace);
    clock.lap("score policy rows");
    Ok(Scored {
        methods,
        seconds: clock.seconds,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `frames` frames of `samples` chunks of `horizon` steps, sample `i` of frame `t` at
    /// `spread(t) * i` on x.
    fn frames(spread: &[f32], samples: usize, horizon: usize) -> PolicyFrames {
        PolicyFrames {
            frames: spread.len(),
            width: 1,
            embedding: vec![0.0; spread.len()],
            positions: spread
                .iter()
                .map(|&d| {
                    (0..samples)
                        .map(|i| vec![[d * i as f32, 0.2, 0.1]; horizon])
                        .collect()
                })
                .collect(),
        }
    }

    #[test]
    fn the_ace_trace_is_the_entropy_per_frame_then_the_window() {
        // Cells of 1 cm: identical samples give 0 bits, 8 samples 5 cm apart 3 bits.
        let f = frames(&[0.0, 0.05, 0.05, 0.0], 8, 3);
        let cell = [0.01; 3];
        let trace = f.ace_trace(cell, 1);
        for (t, expected) in [0.0, 3.0, 3.0, 0.0].into_iter().enumerate() {
            assert!((trace[t] - expected).abs() < 1e-5, "{trace:?}");
        }
        // FIPER's window: the running sum over the last 2 steps.
        let windowed = f.ace_trace(cell, 2);
        for (t, expected) in [0.0, 3.0, 6.0, 3.0].into_iter().enumerate() {
            assert!((windowed[t] - expected).abs() < 1e-5, "{windowed:?}");
        }
    }

    #[test]
    fn frame_seeds_are_fixed_and_differ_per_frame_episode_store_and_seed() {
        let base = frame_seed(7, 0xabc, 3, 10);
        assert_eq!(base, frame_seed(7, 0xabc, 3, 10));
        let others = [
            frame_seed(7, 0xabc, 3, 11),
            frame_seed(7, 0xabc, 4, 10),
            frame_seed(7, 0xabd, 3, 10),
            frame_seed(8, 0xabc, 3, 10),
            // Episode and step do not trade places.
            frame_seed(7, 0xabc, 10, 3),
        ];
        for (i, s) in others.iter().enumerate() {
            assert_ne!(*s, base, "variant {i}");
        }
        let mut all: Vec<u64> = (0..50)
            .flat_map(|e| (0..50).map(move |t| frame_seed(7, 1, e, t)))
            .collect();
        all.sort_unstable();
        all.dedup();
        assert_eq!(all.len(), 2500, "no two frames of 50 x 50 share a seed");
    }

    #[test]
    fn only_fail_detects_scores_get_the_band_by_default() {
        let banded: Vec<&str> = PolicyMethod::ALL
            .into_iter()
            .filter(|m| m.banded(BandRows::FailDetect))
            .map(PolicyMethod::name)
            .collect();
        assert_eq!(banded, ["logpZO (policy)", "logpO (policy)"]);
        assert!(PolicyMethod::ALL.iter().all(|m| m.banded(BandRows::All)));
        assert!(!PolicyMethod::ALL.iter().any(|m| m.banded(BandRows::None)));
    }
}
