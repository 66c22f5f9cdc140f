//! Every hyperparameter of the Scene ablation and the baselines (those on the learned policy
//! too), with its default ([`BaselineConfig::default`], sized for `rafail demo`'s time
//! budget) and the short [`BaselineConfig::quick`] (for `rafail demo --quick` and tests). All
//! of them are reported beside the rows (see [`crate::Fitted::hyperparameters`]).

use rafail_train::TrainConfig;
use rafail_train::fit::{EncoderConfig, RndConfig};
use serde::{Deserialize, Serialize};

/// The Scene ablation: RAFAIL's encoder and FiLM-RND on the whole scene cloud.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SceneConfig {
    /// Training of the scene encoder (same network as the task's relationship encoder). Each
    /// anchor brings one positive and two negatives (4 clouds), see [`crate::scene`]. Default:
    /// `rafail_train`'s `[encoder]` defaults (optimiser, margin, augmentation) with
    /// [`SCENE_ENCODER_STEPS`] steps of 8 anchors; [`BaselineConfig::with_training_budget`]
    /// copies a training configuration's.
    pub encoder: EncoderConfig,
    /// The FiLM-RND on the scene latent (the task's RND sizes), conditioned on progress.
    /// Default: RAFAIL's (`[rnd]` defaults).
    pub rnd: RndConfig,
    /// The value of both one-hot columns of every scene point: one constant for all points (a
    /// policy's encoder has no entity labels; `0.5, 0.5` says "neither a nor b").
    pub one_hot: f32,
}

/// Triplet steps of the scene encoder when RAFAIL's relationship encoder is deployed untrained
/// (`encoder.steps = 0`, the default): the budget the relationship encoder was trained with
/// before that default (8 anchors per step). The OOD baselines score the scene encoder's
/// features, so they keep a learned representation whatever RAFAIL deploys.
pub const SCENE_ENCODER_STEPS: usize = 100;

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            encoder: EncoderConfig {
                steps: SCENE_ENCODER_STEPS,
                anchors: 8,
                ..EncoderConfig::default()
            },
            rnd: RndConfig::default(),
            one_hot: 0.5,
        }
    }
}

/// FIPER-style RND on a pooled global latent: a frozen random target MLP and a deeper
/// predictor MLP, orthogonal initialisation with gain `sqrt(2)`, zero biases; score = L2
/// distance of their outputs. FIPER's sizes (emb -> 1024 -> 2048 -> 4096 -> 512) are scaled
/// down to the budget.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GlobalRndConfig {
    /// Target hidden widths.
    pub target_widths: Vec<usize>,
    /// Predictor hidden widths (one layer deeper than the target, as in FIPER).
    pub predictor_widths: Vec<usize>,
    /// Output size of both.
    pub output: usize,
    /// Optimisation steps (all fits train together, each on its own minibatches).
    pub steps: usize,
    /// Latents per step and fit.
    pub batch: usize,
    /// AdamW learning rate (FIPER: 1e-4 over many more steps).
    pub learning_rate: f64,
    /// AdamW weight decay.
    pub weight_decay: f32,
}

impl Default for GlobalRndConfig {
    fn default() -> Self {
        GlobalRndConfig {
            target_widths: vec![128, 128],
            predictor_widths: vec![128, 128, 128],
            output: 64,
            steps: 200,
            batch: 128,
            learning_rate: 1e-3,
            weight_decay: 1e-4,
        }
    }
}

/// PCA + KMeans (FIPER's PCA-kmeans): score = distance to the nearest centroid in the PCA space.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PcaKmeansConfig {
    /// PCA components (centred, not whitened).
    pub components: usize,
    /// KMeans clusters (fewer when a fit has fewer than `clusters * min_frames_per_cluster`
    /// frames: then `frames / min_frames_per_cluster`, at least 1).
    pub clusters: usize,
    /// See `clusters`.
    pub min_frames_per_cluster: usize,
    /// KMeans restarts (k-means++ initialisation, linfa's seeded generator).
    pub runs: usize,
    /// KMeans iterations per run at most.
    pub max_iterations: u64,
}

impl Default for PcaKmeansConfig {
    fn default() -> Self {
        PcaKmeansConfig {
            components: 10,
            clusters: 64,
            min_frames_per_cluster: 4,
            runs: 2,
            max_iterations: 200,
        }
    }
}

/// Flow matching on a pooled global latent (FAIL-Detect's logpZO and logpO).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FlowConfig {
    /// Hidden widths of the velocity MLP `[x, t] -> v` (ReLU).
    pub widths: Vec<usize>,
    /// Optimisation steps (all fits train together).
    pub steps: usize,
    /// Latents per step and fit.
    pub batch: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Rademacher probes of logpO's Hutchinson divergence estimate.
    pub probes: usize,
}

impl Default for FlowConfig {
    fn default() -> Self {
        FlowConfig {
            widths: vec![128, 128],
            steps: 300,
            batch: 128,
            learning_rate: 1e-3,
            probes: 4,
        }
    }
}

/// ACE and FIPER on the learned policy ([`crate::ace`], [`crate::policy`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AceConfig {
    /// Chunks sampled per frame for the entropy (`None`: the policy's own `act_samples`, the
    /// batch its executor averages; 16 by default). At least 2.
    pub samples: Option<usize>,
    /// FIPER's window: ACE's trace is its running sum over the last `window` steps before it
    /// is calibrated and applied ([`crate::ace::window_sum`]; 1: each step's own score).
    /// Default 1: FIPER's code chooses the window by a search on its test rollouts, which
    /// this evaluation does not do (nothing is tuned on rollouts), so no window is the
    /// choice that needs no tuning.
    pub window: usize,
}

impl Default for AceConfig {
    fn default() -> Self {
        AceConfig {
            samples: None,
            window: 1,
        }
    }
}

/// Which rows also get FAIL-Detect's time-varying CP band.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BandRows {
    /// No band rows.
    None,
    /// logpZO and logpO (FAIL-Detect's own pairing of scores and band).
    FailDetect,
    /// Every baseline row and Scene.
    All,
}

/// FAIL-Detect's time-varying CP band (METHOD.md 3, with the fixed sign).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BandConfig {
    /// Which rows get a band row.
    pub rows: BandRows,
    /// Share of the held-out demonstrations that estimate `mu(t)` and `s(t)` (at least 2 of
    /// them, and at least 1 left for the band quantile).
    pub first_part: f32,
    /// Floor of `s(t)`, relative to the mean of `s` over time (keeps steps where the few
    /// first-part traces agree from dividing by ~0).
    pub s_floor: f32,
    /// Shrink the first part below `first_part` (to at least 2 traces) when the rest would be
    /// too few for the band quantile to reach the task's alpha (it needs `ceil(1 / alpha) - 1`
    /// traces: 9 at alpha 0.1; FAIL-Detect's 30% of 12 leaves 8, which reaches only 1/9).
    pub reach_alpha: bool,
}

impl Default for BandConfig {
    fn default() -> Self {
        BandConfig {
            rows: BandRows::FailDetect,
            first_part: 0.3,
            s_floor: 0.05,
            reach_alpha: true,
        }
    }
}

/// Everything [`crate::fit`] needs besides the data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BaselineConfig {
    /// Seed of every random choice (triplets, initialisations, minibatches, probes).
    pub seed: u64,
    /// The Scene ablation.
    pub scene: SceneConfig,
    /// RND on the global latents.
    pub rnd: GlobalRndConfig,
    /// PCA-kmeans on the global latents.
    pub pca_kmeans: PcaKmeansConfig,
    /// logpZO / logpO on the global latents.
    pub flow: FlowConfig,
    /// Floor of the per-dimension standard deviation when the global latents are standardised
    /// for RND and flow matching (the statistics of each fit's own training frames).
    pub std_floor: f32,
    /// The time-varying CP band rows.
    pub band: BandConfig,
    /// ACE and FIPER on the learned policy (the rows of `rafail eval --policy`).
    pub ace: AceConfig,
}

impl Default for BaselineConfig {
    fn default() -> Self {
        BaselineConfig {
            seed: 7,
            scene: SceneConfig::default(),
            rnd: GlobalRndConfig::default(),
            pca_kmeans: PcaKmeansConfig::default(),
            flow: FlowConfig::default(),
            std_floor: 1e-3,
            band: BandConfig::default(),
            ace: AceConfig::default(),
        }
    }
}

impl BaselineConfig {
    /// A few seconds per task: every stage runs, briefly; numbers mean nothing. The Scene
    /// encoder and RND get the budget of `rafail demo --quick`'s training configuration (8 steps
    /// of 4 anchors, 100 RND steps).
    pub fn quick() -> BaselineConfig {
        let mut c = BaselineConfig::default();
        c.scene.encoder.steps = 8;
        c.scene.encoder.anchors = 4;
        c.scene.rnd.steps = 100;
        c.rnd.target_widths = vec![64];
        c.rnd.predictor_widths = vec![64, 64];
        c.rnd.output = 32;
        c.rnd.steps = 60;
        c.rnd.batch = 64;
        c.pca_kmeans.clusters = 16;
        c.pca_kmeans.runs = 2;
        c.flow.widths = vec![64];
        c.flow.steps = 80;
        c.flow.batch = 64;
        c.flow.probes = 2;
        c
    }

    /// This configuration with the Scene ablation trained with the budget of `training`: its
    /// `[encoder]` section (steps, anchors per step, optimiser, margin, augmentation) and its
    /// `[rnd]` section, so the Scene row and RAFAIL differ in their input only; except that an
    /// untrained relationship encoder (`encoder.steps = 0`) leaves the scene encoder its own
    /// trained budget ([`SCENE_ENCODER_STEPS`]): the OOD baselines score its features too, and
    /// a random scene representation would weaken them. Pass the training report's `config`
    /// when there is one.
    pub fn with_training_budget(mut self, training: &TrainConfig) -> BaselineConfig {
        if training.encoder.steps > 0 {
            self.scene.encoder = training.encoder.clone();
        } else {
            self.scene.encoder = EncoderConfig {
                steps: self.scene.encoder.steps,
                anchors: self.scene.encoder.anchors,
                ..training.encoder.clone()
            };
        }
        self.scene.rnd = training.rnd.clone();
        self
    }

    /// Refuses values no fit can use, saying which and why.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("scene.encoder.anchors", self.scene.encoder.anchors),
            ("scene.rnd.steps", self.scene.rnd.steps),
            ("scene.rnd.batch", self.scene.rnd.batch),
            ("rnd.output", self.rnd.output),
            ("rnd.steps", self.rnd.steps),
            ("rnd.batch", self.rnd.batch),
            ("pca_kmeans.components", self.pca_kmeans.components),
            ("pca_kmeans.clusters", self.pca_kmeans.clusters),
            (
                "pca_kmeans.min_frames_per_cluster",
                self.pca_kmeans.min_frames_per_cluster,
            ),
            ("pca_kmeans.runs", self.pca_kmeans.runs),
            ("flow.steps", self.flow.steps),
            ("flow.batch", self.flow.batch),
            ("flow.probes", self.flow.probes),
        ];
        for (name, value) in positive {
            if value == 0 {
                return Err(format!("{name} is 0; it must be at least 1"));
            }
        }
        for (name, widths) in [
            ("rnd.target_widths", &self.rnd.target_widths),
            ("rnd.predictor_widths", &self.rnd.predictor_widths),
            ("flow.widths", &self.flow.widths),
        ] {
            if widths.contains(&0) {
                return Err(format!("{name} {widths:?} has a zero width"));
            }
        }
        if !(self.band.first_part > 0.0 && self.band.first_part < 1.0) {
            return Err(format!(
                "band.first_part {} is not in (0, 1): it is the share of held-out \
                 demonstrations that estimate mu(t) and s(t)",
                self.band.first_part
            ));
        }
        if self.ace.samples.is_some_and(|b| b < 2) {
            return Err(format!(
                "ace.samples = {:?}: the entropy of fewer than 2 sampled chunks is always 0",
                self.ace.samples
            ));
        }
        if self.ace.window == 0 {
            return Err("ace.window is 0; it must be at least 1 (1: no window)".to_string());
        }
        if !(self.std_floor > 0.0 && self.band.s_floor >= 0.0) {
            return Err("std_floor must be positive and band.s_floor non-negative".to_string());
        }
        Ok(())
    }
}
