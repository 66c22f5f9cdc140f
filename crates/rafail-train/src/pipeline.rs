//! `rafail train`: annotation, labelers, encoder, RND, estimator, calibration, bundle, in that
//! order (paper section III; METHOD.md section 2), from successful demonstrations only.
//!
//! Who sees which demonstrations: the labelers learn from preferences over every demonstration
//! (they only produce labels); the encoder, the RND scorers and the estimator learn from the
//! training split; the calibration split is scored by the runtime detector loaded with the
//! finished networks (so thresholds are calibrated on the deployed arithmetic) and never trains
//! anything.

use std::path::Path;
use std::time::Instant;

use burn::tensor::Device;
use firmware_like_runtime::bundle::{Bundle, Calibration, Shapes};
use firmware_like_runtime::tables::TaskTable;
use rafail_annotate::{AnnotateOptions, Annotator, Preference};
use rafail_data::EpisodeStore;
use rafail_labelers::{EpisodeImages, LossCurve, TrainStep, spearman};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::config::TrainConfig;
use crate::conformal::{gated_score, split_quantile};
use crate::data::{EpisodeData, load_episode, store_hash};
use crate::encoder::PairEncoder;
use crate::fit::{FrameLabels, embed_native, train_encoder, train_estimator, train_rnds};
use crate::replay::replay;
use crate::rnd::{Estimator, Rnd};

/// The stages of a training run, in order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Stage {
    /// Loading the store and building pair clouds.
    Load,
    /// Preference annotation (oracle).
    Annotate,
    /// Importance labeler.
    Importance,
    /// Progress labeler.
    Progress,
    /// Relationship encoder.
    Encoder,
    /// FiLM-RND scorers.
    Rnd,
    /// Auxiliary estimator.
    Estimator,
    /// Conformal calibration.
    Calibrate,
}

impl Stage {
    /// Every stage in order.
    pub const ALL: [Stage; 8] = [
        Stage::Load,
        Stage::Annotate,
        Stage::Importance,
        Stage::Progress,
        Stage::Encoder,
        Stage::Rnd,
        Stage::Estimator,
        Stage::Calibrate,
    ];

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Load => "load",
            Stage::Annotate => "annotate",
            Stage::Importance => "importance labeler",
            Stage::Progress => "progress labeler",
            Stage::Encoder => "encoder",
            Stage::Rnd => "rnd",
            Stage::Estimator => "estimator",
            Stage::Calibrate => "calibrate",
        }
    }
}

/// Where the preferences come from.
#[derive(Clone, Debug)]
pub enum Preferences {
    /// Annotate with the oracle on the store's ground truth (`[annotation]` of the config).
    Oracle,
    /// Given (a `prefs.jsonl` from `rafail annotate`).
    Given(Vec<Preference>),
}

/// Labeler quality against the store's ground truth.
#[derive(Clone, Debug, Serialize)]
pub struct LabelerQuality {
    /// Spearman correlation of labelled and true progress, per demonstration.
    pub progress_spearman: Vec<f64>,
    /// Share of (frame, relationship) where labelled and true importance are on the same side
    /// of `theta_imp`, per relationship.
    pub importance_accuracy: Vec<f64>,
    /// The same for the estimator on the calibration demonstrations (what the detector uses
    /// when the policy gives no labels): progress Spearman per episode.
    pub estimator_progress_spearman: Vec<f64>,
    /// Estimator importance accuracy on the calibration demonstrations, per relationship.
    pub estimator_importance_accuracy: Vec<f64>,
}

/// Per relationship calibration results.
#[derive(Clone, Debug, Serialize)]
pub struct RelationshipCalibration {
    /// Relationship name.
    pub name: String,
    /// Each calibration episode's maximum gated score.
    pub episode_maxima: Vec<f32>,
    /// The threshold.
    pub threshold: f32,
    /// 1-based rank of the threshold among the maxima.
    pub rank: usize,
    /// The quantile was clamped to the largest score (too few episodes for alpha).
    pub clamped: bool,
    /// No calibration step passed the gate: the threshold comes from the ungated maxima.
    pub ungated_fallback: bool,
}

/// What a run did, for `training-report/`.
#[derive(Clone, Debug, Serialize)]
pub struct TrainingReport {
    /// Task name.
    pub task: String,
    /// Store path.
    pub data: String,
    /// Store fingerprint (also in the bundle).
    pub data_hash: u64,
    /// Store episode indices of the training split.
    pub training_episodes: Vec<usize>,
    /// Store episode indices of the calibration split.
    pub calibration_episodes: Vec<usize>,
    /// Preference pairs used.
    pub preference_pairs: usize,
    /// Loss curves, one per trained model.
    #[serde(skip)]
    pub curves: Vec<LossCurve>,
    /// Seconds per stage.
    pub seconds: Vec<(String, f64)>,
    /// Labeler quality (when the store has ground truth).
    pub quality: Option<LabelerQuality>,
    /// Target alpha.
    pub alpha: f32,
    /// Achieved alpha (the bundle's).
    pub achieved_alpha: f32,
    /// Calibration per relationship.
    pub calibration: Vec<RelationshipCalibration>,
    /// The configuration used.
    pub config: TrainConfig,
}

/// The result of [`train`].
#[derive(Debug)]
pub struct Trained {
    /// The model bundle.
    pub bundle: Bundle,
    /// The report.
    pub report: TrainingReport,
}

/// The trained networks before calibration.
#[derive(Debug)]
pub struct Networks {
    /// Encoder (inference mode).
    pub encoder: PairEncoder,
    /// One RND per relationship.
    pub rnds: Vec<Rnd>,
    /// Estimator.
    pub estimator: Estimator,
}

impl Networks {
    /// A bundle of these networks with `thresholds` and `calibration`.
    pub fn bundle(
        &self,
        task: &TaskTable,
        thresholds: Vec<f32>,
        calibration: Calibration,
    ) -> Bundle {
        let mut bundle = Bundle::zeroed(task);
        let shapes = &bundle.shapes;
        bundle.encoder = self
            .encoder
            .export(&shapes.encoder_layout().expect("valid task table"));
        let rnd_layout = shapes.rnd_layout().expect("valid task table");
        for (block, rnd) in bundle.rnd.iter_mut().zip(&self.rnds) {
            block.params = rnd.export(&rnd_layout);
        }
        let aux = shapes.aux_layout().expect("valid task table");
        let mut estimator = vec![0.0_f32; aux.total];
        estimator[aux.mean..aux.mean + aux.inputs].copy_from_slice(&self.estimator.mean);
        estimator[aux.std..aux.std + aux.inputs].copy_from_slice(&self.estimator.std);
        self.estimator.mlp.export_into(&aux.mlp, &mut estimator);
        bundle.estimator = estimator;
        bundle.thresholds = thresholds;
        bundle.calibration = calibration;
        bundle
    }
}

/// Runs the whole pipeline on the demonstrations in `data`. `on_event(stage, step)` reports
/// progress (`step` is `None` when a stage starts).
pub fn train(
    task: &'static TaskTable,
    data: &Path,
    preferences: Preferences,
    config: &TrainConfig,
    device: &Device,
    on_event: &mut dyn FnMut(Stage, Option<TrainStep>),
) -> Result<Trained, String> {
    config.validate()?;
    let mut seconds = Vec::new();
    let mut clock = Instant::now();
    let mut lap = |stage: Stage, seconds: &mut Vec<(String, f64)>| {
        seconds.push((stage.name().to_string(), clock.elapsed().as_secs_f64()));
        clock = Instant::now();
    };

    on_event(Stage::Load, None);
    let store = EpisodeStore::open_for_task(data, task).map_err(|e| e.to_string())?;
    let data_hash = store_hash(&store)?;
    let mut successes = Vec::new();
    for e in 0..store.len() {
        if store.labels(e).map_err(|e| e.to_string())?.success {
            successes.push(e);
        }
    }
    let needed = config.split.calibration_episodes + 2;
    if successes.len() < needed {
        return Err(format!(
            "{}: {} successful demonstrations; training needs at least {needed} (2 to train the \
             encoder's cross-demonstration triplets, {} held out for calibration: \
             split.calibration_episodes)",
            data.display(),
            successes.len(),
            config.split.calibration_episodes
        ));
    }
    let mut episodes: Vec<EpisodeData> = Vec::with_capacity(store.len());
    for e in 0..store.len() {
        episodes.push(load_episode(task, &store, e)?);
        on_event(
            Stage::Load,
            Some(TrainStep {
                step: e + 1,
                total_steps: store.len(),
                loss: 0.0,
            }),
        );
    }
    let mut images: Vec<EpisodeImages> = Vec::with_capacity(episodes.len());
    for ep in &mut episodes {
        match ep.images.take() {
            Some(img) => images.push(img),
            None => {
                return Err(format!(
                    "{}: the store has no data/img; the labelers need RGB frames",
                    data.display()
                ));
            }
        }
    }
    let mut order = successes.clone();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(config.seed ^ 0x5b11_u64));
    let cut = order.len() - config.split.calibration_episodes;
    let (mut train_idx, mut cal_idx) = (order[..cut].to_vec(), order[cut..].to_vec());
    train_idx.sort_unstable();
    cal_idx.sort_unstable();
    lap(Stage::Load, &mut seconds);

    on_event(Stage::Annotate, None);
    let prefs = match preferences {
        Preferences::Given(prefs) => prefs,
        Preferences::Oracle => {
            let options = AnnotateOptions {
                pairs: config.annotation.pairs,
                seed: config.seed,
                annotator: Annotator::Oracle(config.annotation.oracle()),
            };
            rafail_annotate::annotate(&store, task, &options, &|| {})?.prefs
        }
    };
    for p in &prefs {
        for w in [p.window0, p.window1] {
            if w.episode as usize >= store.len() {
                return Err(format!(
                    "preference window in episode {} but the store has {} episodes (prefs from another store?)",
                    w.episode,
                    store.len()
                ));
            }
        }
    }
    lap(Stage::Annotate, &mut seconds);

    let r = task.relationships.len();
    on_event(Stage::Importance, None);
    let (imp_labeler, imp_curve) = rafail_labelers::train_importance(
        device,
        &images,
        &prefs,
        r,
        &config.importance,
        config.seed,
        &mut |s| on_event(Stage::Importance, Some(s)),
    )?;
    lap(Stage::Importance, &mut seconds);
    on_event(Stage::Progress, None);
    let (prog_labeler, prog_curve) = rafail_labelers::train_progress(
        device,
        &images,
        &prefs,
        &config.progress,
        config.seed,
        &mut |s| on_event(Stage::Progress, Some(s)),
    )?;
    let labels: Vec<FrameLabels> = images
        .iter()
        .map(|img| FrameLabels {
            progress: prog_labeler.label_frames(img),
            importance: imp_labeler.label_frames(img).concat(),
        })
        .collect();
    lap(Stage::Progress, &mut seconds);

    let shapes = Shapes::of(task);
    let pick = |idx: &[usize]| -> (Vec<EpisodeData>, Vec<FrameLabels>) {
        (
            idx.iter().map(|&e| episodes[e].clone()).collect(),
            idx.iter().map(|&e| labels[e].clone()).collect(),
        )
    };
    let (train_demos, train_labels) = pick(&train_idx);
    on_event(Stage::Encoder, None);
    let (encoder, enc_curve) = train_encoder(
        device,
        &shapes,
        &train_demos,
        &train_labels,
        task.training.progress_tolerance,
        &config.encoder,
        config.seed,
        &mut |s| on_event(Stage::Encoder, Some(s)),
    )?;
    lap(Stage::Encoder, &mut seconds);

    on_event(Stage::Rnd, None);
    let weights = encoder.export(&shapes.encoder_layout().expect("valid task table"));
    let latents = train_demos
        .iter()
        .map(|d| embed_native(task, &weights, d))
        .collect::<Result<Vec<_>, _>>()?;
    let (rnds, rnd_curve) = train_rnds(
        device,
        &shapes,
        &train_demos,
        &latents,
        &train_labels,
        &config.rnd,
        config.seed,
        &mut |s| on_event(Stage::Rnd, Some(s)),
    )?;
    lap(Stage::Rnd, &mut seconds);

    on_event(Stage::Estimator, None);
    let (estimator, est_curve) = train_estimator(
        device,
        &shapes,
        &train_demos,
        &train_labels,
        &config.estimator,
        config.seed,
        &mut |s| on_event(Stage::Estimator, Some(s)),
    )?;
    lap(Stage::Estimator, &mut seconds);

    on_event(Stage::Calibrate, None);
    let networks = Networks {
        encoder,
        rnds,
        estimator,
    };
    let alpha = task.detection.alpha;
    let provisional = networks.bundle(
        task,
        vec![1.0; r],
        Calibration {
            alpha,
            achieved_alpha: alpha,
            episodes: cal_idx.len() as u32,
            method: 0,
            data_hash,
        },
    );
    let mut gated = vec![Vec::new(); r];
    let mut ungated = vec![Vec::new(); r];
    let mut est_spearman = Vec::new();
    let mut est_agree = vec![(0usize, 0usize); r];
    for (i, &e) in cal_idx.iter().enumerate() {
        let steps = replay(task, &provisional, &episodes[e], None)?;
        for k in 0..r {
            let mut g = 0.0_f32;
            let mut u = 0.0_f32;
            for s in &steps {
                if s.observed[k] {
                    g = g.max(gated_score(
                        task.detection.gate_mode,
                        task.detection.theta_imp,
                        s.importance[k],
                        s.score[k],
                    ));
                    u = u.max(s.score[k]);
                }
            }
            gated[k].push(g);
            ungated[k].push(u);
        }
        if let (Some(tp), Some(ti)) = (&episodes[e].true_progress, &episodes[e].true_importance) {
            let p: Vec<f32> = steps.iter().map(|s| s.progress).collect();
            est_spearman.push(spearman(&p, tp));
            for (t, s) in steps.iter().enumerate() {
                for k in 0..r {
                    let theta = task.detection.theta_imp;
                    est_agree[k].0 +=
                        usize::from((s.importance[k] > theta) == (ti[t * r + k] > theta));
                    est_agree[k].1 += 1;
                }
            }
        }
        on_event(
            Stage::Calibrate,
            Some(TrainStep {
                step: i + 1,
                total_steps: cal_idx.len(),
                loss: 0.0,
            }),
        );
    }
    let mut thresholds = Vec::with_capacity(r);
    let mut calibration = Vec::with_capacity(r);
    let mut achieved_alpha = alpha;
    for k in 0..r {
        let q = split_quantile(&gated[k], alpha)
            .ok_or_else(|| format!("calibration scores of relationship {k} are not finite"))?;
        // A relationship whose importance never passed the gate on a calibration episode has
        // no gated evidence; its threshold falls back to the ungated maxima (conservative).
        let (q, fallback) = if q.threshold > 0.0 {
            (q, false)
        } else {
            (
                split_quantile(&ungated[k], alpha).expect("finite scores"),
                true,
            )
        };
        achieved_alpha = achieved_alpha.max(q.achieved_alpha);
        thresholds.push(q.threshold.max(f32::MIN_POSITIVE));
        calibration.push(RelationshipCalibration {
            name: task.relationships[k].name.to_string(),
            episode_maxima: if fallback {
                ungated[k].clone()
            } else {
                gated[k].clone()
            },
            threshold: q.threshold,
            rank: q.rank,
            clamped: q.clamped,
            ungated_fallback: fallback,
        });
    }
    let bundle = networks.bundle(
        task,
        thresholds,
        Calibration {
            alpha,
            achieved_alpha,
            episodes: cal_idx.len() as u32,
            method: 0,
            data_hash,
        },
    );
    lap(Stage::Calibrate, &mut seconds);

    let quality = quality(task, &episodes, &labels, &successes).map(|mut q| {
        q.estimator_progress_spearman = est_spearman;
        q.estimator_importance_accuracy = est_agree
            .iter()
            .map(|&(a, n)| a as f64 / n.max(1) as f64)
            .collect();
        q
    });
    Ok(Trained {
        bundle,
        report: TrainingReport {
            task: task.name.to_string(),
            data: data.display().to_string(),
            data_hash,
            training_episodes: train_idx,
            calibration_episodes: cal_idx,
            preference_pairs: prefs.len(),
            curves: vec![imp_curve, prog_curve, enc_curve, rnd_curve, est_curve],
            seconds,
            quality,
            alpha,
            achieved_alpha,
            calibration,
            config: config.clone(),
        },
    })
}

fn quality(
    task: &TaskTable,
    episodes: &[EpisodeData],
    labels: &[FrameLabels],
    demos: &[usize],
) -> Option<LabelerQuality> {
    let r = task.relationships.len();
    let theta = task.detection.theta_imp;
    let mut progress_spearman = Vec::new();
    let mut agree = vec![(0usize, 0usize); r];
    for &e in demos {
        let (tp, ti) = (
            episodes[e].true_progress.as_ref()?,
            episodes[e].true_importance.as_ref()?,
        );
        progress_spearman.push(spearman(&labels[e].progress, tp));
        for (t, row) in labels[e].importance.chunks_exact(r).enumerate() {
            for k in 0..r {
                agree[k].0 += usize::from((row[k] > theta) == (ti[t * r + k] > theta));
                agree[k].1 += 1;
            }
        }
    }
    Some(LabelerQuality {
        progress_spearman,
        importance_accuracy: agree
            .iter()
            .map(|&(a, n)| a as f64 / n.max(1) as f64)
            .collect(),
        estimator_progress_spearman: Vec::new(),
        estimator_importance_accuracy: Vec::new(),
    })
}
