//! `rafail train`: annotation, labelers, encoder, RND, estimator, calibration, bundle, in that
//! order (paper section III; METHOD.md section 2), from successful demonstrations only.
//!
//! Who sees which demonstrations: the labelers learn from preferences over every demonstration
//! (they only produce labels), and the importance labels are anchored on every successful
//! demonstration's range (`importance.anchor_levels`, `rafail_labelers::levels`) before anything
//! learns from them. With `split.method = "cross-fit"` (the default) the encoder, the
//! estimator and the deployed RND scorers learn from every successful demonstration, and the
//! demonstrations are cut into K folds: each fold is scored by RND scorers and an estimator
//! trained on the other folds only, so every demonstration gives one held-out episode maximum
//! whose importance and progress are predicted as on a new episode (the encoder is shared
//! unless `split.cross_fit_encoder`: K more encoders multiply the longest stage by K + 1).
//! With `"split"` the networks learn from the training split and the calibration split is scored by the finished
//! networks. Either way scores come from the runtime detector (so thresholds are calibrated on
//! the deployed arithmetic), and the held-out per-step records go into the report, where
//! `rafail eval` recalibrates its ablations from them.
//!
//! The thresholds follow the spec's `detection.calibration` (`conformal::calibrate`). For the
//! detector rule every scorer (deployed, and each fold's) gets per-relationship scales `c_k`
//! from the frames of the demonstrations it was trained on, never from the episodes it scores;
//! the report keeps the scales beside the traces so either rule can be recomputed.
//! `variants.untrained_encoder` repeats RND training and calibration with the encoder at its
//! seeded initialisation (the same fold estimators), for `RAFAIL (gate, untrained encoder)`;
//! skipped when the deployed encoder is untrained itself (`encoder.steps = 0`, the default).

use std::path::Path;
use std::time::Instant;

use burn::tensor::Device;
use firmware_like_runtime::bundle::{Bundle, Calibration, Shapes};
use firmware_like_runtime::tables::{CalibrationRule, Combine, TaskTable};
use rafail_annotate::{AnnotateOptions, Annotator, Preference};
use rafail_data::EpisodeStore;
use rafail_labelers::{
    EpisodeImages, ImportanceConfig, ImportanceLevels, LossCurve, RelationshipLevel, TrainStep,
    spearman,
};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize, Serializer};

use crate::config::{CalibrationMethod, SplitConfig, TrainConfig};
use crate::conformal::{
    Calibrated, Scales, Setting, Temporal, calibrate, episode_statistics, relationship_quantile,
    training_scale,
};
use crate::data::{EpisodeData, load_episode, store_hash};
use crate::encoder::PairEncoder;
use crate::fit::{
    FrameLabels, TrainProgress, embed_native, estimated_progress, train_encoder, train_estimator,
    train_rnds, training_scores, untrained_encoder,
};
use crate::replay::{StepRecord, replay};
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
    /// Conformal calibration (with cross-fitting: training each fold's RND scorers, then
    /// scoring the held-out folds).
    Calibrate,
    /// The untrained-encoder variant (`variants.untrained_encoder`; skipped when off): its RND
    /// scorers, deployed and per fold, and its calibration replays.
    UntrainedEncoder,
}

impl Stage {
    /// Every stage in order.
    pub const ALL: [Stage; 9] = [
        Stage::Load,
        Stage::Annotate,
        Stage::Importance,
        Stage::Progress,
        Stage::Encoder,
        Stage::Rnd,
        Stage::Estimator,
        Stage::Calibrate,
        Stage::UntrainedEncoder,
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
            Stage::UntrainedEncoder => "untrained encoder",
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
    /// Estimator importance accuracy on the calibration demonstrations, per relationship (with
    /// cross-fitting the estimator trained on them too: in-sample).
    pub estimator_importance_accuracy: Vec<f64>,
}

/// The anchors the frame importance labels were mapped with (`rafail_labelers::levels`).
#[derive(Clone, Debug, Serialize)]
pub struct LevelReport {
    /// Importance of the unranked relationships.
    pub unranked_level: f32,
    /// Per relationship (spec order): its name and anchors.
    pub relationships: Vec<(String, RelationshipLevel)>,
}

/// Anchors every episode's importance labels on the successful demonstrations' score range
/// (`rafail_labelers::levels`); returns the anchors, `None` when the config turns it off.
fn anchor_importance(
    config: &ImportanceConfig,
    labels: &mut [FrameLabels],
    successes: &[usize],
    relationships: usize,
) -> Option<ImportanceLevels> {
    let demos: Vec<&[f32]> = successes
        .iter()
        .map(|&e| labels[e].importance.as_slice())
        .collect();
    let levels = config.levels(&demos, relationships)?;
    for episode in labels.iter_mut() {
        levels.apply(&mut episode.importance);
    }
    Some(levels)
}

/// Per relationship calibration results.
#[derive(Clone, Debug, Serialize)]
pub struct RelationshipCalibration {
    /// Relationship name.
    pub name: String,
    /// Each calibration episode's statistic: its maximum gated score, with a persistence of
    /// more than one tick its maximum over time of the running minimum of that many
    /// (`conformal::episode_statistics`; the ungated one on the fallback). Under the detector
    /// rule these are unnormalised: its quantile is of their maximum over relationships, each
    /// divided by the fold's scale (with `detection.combine = "sum"`, of the per-tick sum, which
    /// these per-relationship maxima do not show).
    pub episode_maxima: Vec<f32>,
    /// The threshold (relationship rule: before the bundle's positive floor; detector rule:
    /// the bundle's `theta * c_k`).
    pub threshold: f32,
    /// 1-based rank of the threshold among the maxima (detector rule: of `theta` among the
    /// episode statistics).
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
    /// Store episode indices whose held-out scores calibrate the thresholds (cross-fit: every
    /// successful demonstration).
    pub calibration_episodes: Vec<usize>,
    /// How: `split` or `cross-fit`.
    pub calibration_method: CalibrationMethod,
    /// Cross-fit folds (store episode indices); one fold, the calibration split, for `split`.
    pub folds: Vec<Vec<usize>>,
    /// Per calibration episode (order of `calibration_episodes`), its held-out per-step records
    /// from the runtime detector: what `rafail eval` recalibrates the ablations from.
    pub calibration_traces: Vec<Vec<StepRecord>>,
    /// Preference pairs used.
    pub preference_pairs: usize,
    /// The importance labeler's anchors (`importance.anchor_levels`), `None` when off.
    pub importance_levels: Option<LevelReport>,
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
    /// The spec's `detection.calibration`, the rule the bundle's thresholds follow
    /// (`relationship` or `detector`).
    #[serde(serialize_with = "rule_name")]
    pub calibration_rule: CalibrationRule,
    /// The spec's `detection.combine`: `max` (each relationship on its own) or `sum` (the
    /// detector statistic is the relationships' summed normalised evidence).
    #[serde(serialize_with = "combine_name")]
    pub combine: Combine,
    /// The deployed scorers' per-relationship scales `c_k`
    /// (`conformal::training_scale` of their scores on every training demonstration's frames;
    /// the detector rule's thresholds are `detector_threshold * scales`).
    pub scales: Vec<f32>,
    /// Per calibration episode (order of `calibration_episodes`), the scales of the scorers
    /// that produced its held-out trace (its fold's, fitted on the other folds; with `split`
    /// the deployed scorers', fitted on the training split).
    pub fold_scales: Vec<Vec<f32>>,
    /// `theta`, the detector rule's quantile of the episode statistic (detector rule only).
    pub detector_threshold: Option<f32>,
    /// The progress regression's threshold (`detection.progress_regression`): the quantile of
    /// the calibration episodes' largest drops of averaged progress, at half of alpha; under the
    /// summed rule `theta` times the largest of them (the drop's share is `drop / threshold`).
    #[serde(default)]
    pub progress_threshold: Option<f32>,
    /// The untrained-encoder variant (`variants.untrained_encoder`).
    pub untrained_encoder: Option<VariantReport>,
    /// The configuration used.
    pub config: TrainConfig,
}

/// A variant model's calibration, for `rafail eval`'s rows (same fields as the deployed
/// model's in [`TrainingReport`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VariantReport {
    /// Its bundle's thresholds, under the spec's calibration rule.
    pub thresholds: Vec<f32>,
    /// Its bundle's progress regression threshold (`detection.progress_regression`).
    #[serde(default)]
    pub progress_threshold: Option<f32>,
    /// Its deployed scorers' scales.
    pub scales: Vec<f32>,
    /// Per calibration episode, the scales of its fold's scorers.
    pub fold_scales: Vec<Vec<f32>>,
    /// Per calibration episode, its held-out per-step records.
    pub calibration_traces: Vec<Vec<StepRecord>>,
    /// Achieved alpha of its thresholds.
    pub achieved_alpha: f32,
}

/// `CalibrationRule` by its spec spelling.
fn rule_name<S: Serializer>(rule: &CalibrationRule, serializer: S) -> Result<S::Ok, S::Error> {
    serializer.serialize_str(rule.as_str())
}

fn combine_name<S: Serializer>(combine: &Combine, serializer: S) -> Result<S::Ok, S::Error> {
    serializer.serialize_str(combine.as_str())
}

/// The result of [`train`].
#[derive(Debug)]
pub struct Trained {
    /// The model bundle.
    pub bundle: Bundle,
    /// The untrained-encoder variant's bundle (`variants.untrained_encoder`): the same
    /// estimator, its own RND scorers and thresholds, the encoder at its seeded initialisation.
    pub untrained_encoder: Option<Bundle>,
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
        self.bundle_with(
            task,
            &self.encoder,
            &self.rnds,
            &self.estimator,
            thresholds,
            calibration,
        )
    }

    /// [`Networks::bundle`] with another encoder, RND scorers and estimator (a cross-fit
    /// fold's).
    pub fn bundle_with(
        &self,
        task: &TaskTable,
        encoder: &PairEncoder,
        rnds: &[Rnd],
        estimator: &Estimator,
        thresholds: Vec<f32>,
        calibration: Calibration,
    ) -> Bundle {
        let mut bundle = Bundle::zeroed(task);
        let shapes = &bundle.shapes;
        bundle.encoder = encoder.export(&shapes.encoder_layout().expect("valid task table"));
        let rnd_layout = shapes.rnd_layout().expect("valid task table");
        for (block, rnd) in bundle.rnd.iter_mut().zip(rnds) {
            block.params = rnd.export(&rnd_layout);
        }
        let aux = shapes.aux_layout().expect("valid task table");
        let mut exported = vec![0.0_f32; aux.total];
        exported[aux.mean..aux.mean + aux.inputs].copy_from_slice(&estimator.mean);
        exported[aux.std..aux.std + aux.inputs].copy_from_slice(&estimator.std);
        estimator.mlp.export_into(&aux.mlp, &mut exported);
        bundle.estimator = exported;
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
    let Split {
        train: train_idx,
        calibration: cal_idx,
        folds,
    } = split_demos(&successes, &config.split, config.seed).map_err(|e| {
        format!(
            "{}: {} successful demonstrations; {e}",
            data.display(),
            successes.len()
        )
    })?;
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
    // Nothing to learn from when no demonstration frame shows a relationship (every entity
    // under its point minimum: all background, or a segmentation that failed).
    let observes_any = |e: &usize| episodes[*e].observed.iter().any(|&o| o);
    if !train_idx.iter().chain(&cal_idx).any(observes_any) {
        return Err(format!(
            "{}: no frame of the successful demonstrations observes a relationship: every entity \
             has fewer than budget.min_points_per_entity = {} points (are the points' \
             data/point_entity labels all background, 255?)",
            data.display(),
            task.budget.min_points_per_entity
        ));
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
    let mut labels: Vec<FrameLabels> = images
        .iter()
        .map(|img| FrameLabels {
            progress: prog_labeler.label_frames(img),
            importance: imp_labeler.label_frames(img).concat(),
        })
        .collect();
    let importance_levels = anchor_importance(&config.importance, &mut labels, &successes, r);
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

    // The folds' estimators, trained before the scorers when these train on the estimator's
    // cross-fitted progress (and reused by the calibration below), else trained there.
    let (rnd_labels, early_estimators) = match config.rnd.train_progress {
        TrainProgress::Labels => (train_labels.clone(), Vec::new()),
        TrainProgress::Estimator => {
            on_event(Stage::Estimator, None);
            cross_fitted_progress(
                device,
                &shapes,
                task,
                config,
                &train_idx,
                &folds,
                &train_demos,
                &train_labels,
            )?
        }
    };
    let mut early_estimators = early_estimators.into_iter();

    on_event(Stage::Rnd, None);
    let latents = latents_of(task, &shapes, &encoder, &train_demos)?;
    let (rnds, rnd_curve) = train_rnds(
        device,
        &shapes,
        &train_demos,
        &latents,
        &rnd_labels,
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
    let method_code = match config.split.method {
        CalibrationMethod::Split => 0,
        CalibrationMethod::CrossFit => 1,
    };
    let setup = CalibrationSetup {
        task,
        shapes: &shapes,
        device,
        config,
        episodes: &episodes,
        train_idx: &train_idx,
        train_demos: &train_demos,
        rnd_labels: &rnd_labels,
        cal_idx: &cal_idx,
        folds: &folds,
        provisional: Calibration {
            alpha,
            achieved_alpha: alpha,
            episodes: cal_idx.len() as u32,
            method: method_code,
            data_hash,
        },
    };
    let r = task.relationships.len();
    // The deployed scorers' scales, from the frames they were trained on.
    let scales = setup.scales(&networks.rnds, &train_demos, &latents, &rnd_labels)?;
    let mut held_out = HeldOut::new(cal_idx.len());
    let mut fold_estimators = Vec::new();
    let mut replayed = 0;
    match config.split.method {
        CalibrationMethod::Split => {
            let provisional = networks.bundle(task, vec![1.0; r], setup.provisional);
            setup.replay_members(&provisional, &cal_idx, &scales, &mut held_out, &mut |n| {
                replayed += n;
                on_event(
                    Stage::Calibrate,
                    Some(TrainStep {
                        step: replayed,
                        total_steps: cal_idx.len(),
                        loss: 0.0,
                    }),
                );
            })?;
        }
        CalibrationMethod::CrossFit => {
            let encoder_steps = if config.split.cross_fit_encoder {
                config.encoder.steps
            } else {
                0
            };
            let fold_steps = encoder_steps + config.rnd.steps + config.estimator.steps;
            let total = folds.len() * fold_steps + cal_idx.len();
            for (f, fold) in folds.iter().enumerate() {
                let keep = setup.kept(fold);
                let keep_demos: Vec<EpisodeData> =
                    keep.iter().map(|&i| train_demos[i].clone()).collect();
                let keep_labels: Vec<FrameLabels> =
                    keep.iter().map(|&i| train_labels[i].clone()).collect();
                let keep_rnd_labels: Vec<FrameLabels> =
                    keep.iter().map(|&i| rnd_labels[i].clone()).collect();
                let before = f * fold_steps + replayed;
                let mut progress = |s: TrainStep, offset: usize| {
                    on_event(
                        Stage::Calibrate,
                        Some(TrainStep {
                            step: before + offset + s.step,
                            total_steps: total,
                            loss: s.loss,
                        }),
                    );
                };
                // The fold's encoder and its latents of the kept demonstrations, or the shared ones.
                let fold_encoder = if config.split.cross_fit_encoder {
                    let (encoder, _) = train_encoder(
                        device,
                        &shapes,
                        &keep_demos,
                        &keep_labels,
                        task.training.progress_tolerance,
                        &config.encoder,
                        config.seed,
                        &mut |s| progress(s, 0),
                    )?;
                    Some(encoder)
                } else {
                    None
                };
                let fold_latents = match &fold_encoder {
                    Some(encoder) => latents_of(task, &shapes, encoder, &keep_demos)?,
                    None => keep.iter().map(|&i| latents[i].clone()).collect(),
                };
                let (fold_rnds, _) = train_rnds(
                    device,
                    &shapes,
                    &keep_demos,
                    &fold_latents,
                    &keep_rnd_labels,
                    &config.rnd,
                    config.seed,
                    &mut |s| progress(s, encoder_steps),
                )?;
                let fold_estimator = match early_estimators.next() {
                    Some(estimator) => estimator,
                    None => {
                        train_estimator(
                            device,
                            &shapes,
                            &keep_demos,
                            &keep_labels,
                            &config.estimator,
                            config.seed,
                            &mut |s| progress(s, encoder_steps + config.rnd.steps),
                        )?
                        .0
                    }
                };
                let fold_scales =
                    setup.scales(&fold_rnds, &keep_demos, &fold_latents, &keep_rnd_labels)?;
                let fold_bundle = networks.bundle_with(
                    task,
                    fold_encoder.as_ref().unwrap_or(&networks.encoder),
                    &fold_rnds,
                    &fold_estimator,
                    vec![1.0; r],
                    setup.provisional,
                );
                setup.replay_members(
                    &fold_bundle,
                    fold,
                    &fold_scales,
                    &mut held_out,
                    &mut |n| {
                        replayed += n;
                        on_event(
                            Stage::Calibrate,
                            Some(TrainStep {
                                step: (f + 1) * fold_steps + replayed,
                                total_steps: total,
                                loss: 0.0,
                            }),
                        );
                    },
                )?;
                fold_estimators.push(fold_estimator);
            }
        }
    }
    let (records, fold_scales) = held_out.finish();
    let mut est_spearman = Vec::new();
    let mut est_agree = vec![(0usize, 0usize); r];
    for (steps, &e) in records.iter().zip(&cal_idx) {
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
    }
    let calibrated = setup.calibrate(&records, &fold_scales, &scales)?;
    let calibration = relationship_report(task, &records, &calibrated)?;
    let mut bundle = networks.bundle(
        task,
        calibrated.thresholds.clone(),
        Calibration {
            achieved_alpha: calibrated.achieved_alpha,
            ..setup.provisional
        },
    );
    bundle.progress_threshold = calibrated.progress_threshold;
    lap(Stage::Calibrate, &mut seconds);

    let untrained = if config.variants.untrained_encoder && config.encoder.steps > 0 {
        on_event(Stage::UntrainedEncoder, None);
        let variant = untrained_variant(&setup, &networks, &fold_estimators, &mut |step| {
            on_event(Stage::UntrainedEncoder, Some(step));
        })?;
        lap(Stage::UntrainedEncoder, &mut seconds);
        Some(variant)
    } else {
        None
    };
    let (untrained_bundle, untrained_report) = untrained.unzip();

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
        untrained_encoder: untrained_bundle,
        report: TrainingReport {
            task: task.name.to_string(),
            data: data.display().to_string(),
            data_hash,
            training_episodes: train_idx,
            calibration_episodes: cal_idx,
            calibration_method: config.split.method,
            folds,
            calibration_traces: records,
            preference_pairs: prefs.len(),
            importance_levels: importance_levels.map(|levels| {
                let names = task.relationships.iter().map(|rel| rel.name.to_string());
                LevelReport {
                    unranked_level: levels.unranked_level,
                    relationships: names.zip(levels.relationships).collect(),
                }
            }),
            curves: vec![imp_curve, prog_curve, enc_curve, rnd_curve, est_curve],
            seconds,
            quality,
            alpha,
            achieved_alpha: calibrated.achieved_alpha,
            calibration,
            calibration_rule: task.detection.calibration,
            combine: task.detection.combine,
            scales,
            fold_scales,
            detector_threshold: calibrated.detector_threshold,
            progress_threshold: calibrated.progress_threshold,
            untrained_encoder: untrained_report,
            config: config.clone(),
        },
    })
}

/// What the calibration of the deployed model and of its variants shares: who is in which
/// fold, the training data, the provisional calibration record of the scoring bundles.
struct CalibrationSetup<'a> {
    task: &'static TaskTable,
    shapes: &'a Shapes,
    device: &'a Device,
    config: &'a TrainConfig,
    episodes: &'a [EpisodeData],
    train_idx: &'a [usize],
    train_demos: &'a [EpisodeData],
    /// The labels the RND scorers train on (progress per `rnd.train_progress`).
    rnd_labels: &'a [FrameLabels],
    cal_idx: &'a [usize],
    folds: &'a [Vec<usize>],
    provisional: Calibration,
}

/// Positions in the training split `train_idx` of the demonstrations outside `fold`.
fn kept(train_idx: &[usize], fold: &[usize]) -> Vec<usize> {
    (0..train_idx.len())
        .filter(|&i| !fold.contains(&train_idx[i]))
        .collect()
}

/// The training labels with each demonstration's progress replaced by the one the estimator
/// trained on the other folds predicts for it (the detector's `monotone_progress` applied), and
/// those fold estimators in fold order. Needs cross-fitting's folds.
#[allow(clippy::too_many_arguments)]
fn cross_fitted_progress(
    device: &Device,
    shapes: &Shapes,
    task: &TaskTable,
    config: &TrainConfig,
    train_idx: &[usize],
    folds: &[Vec<usize>],
    train_demos: &[EpisodeData],
    train_labels: &[FrameLabels],
) -> Result<(Vec<FrameLabels>, Vec<Estimator>), String> {
    if folds.is_empty() {
        return Err(
            "rnd.train_progress = \"estimator\" needs split.method = \"cross-fit\" (the folds \
             that predict each demonstration's progress)"
                .into(),
        );
    }
    let r = task.relationships.len();
    let mut labels = train_labels.to_vec();
    let mut estimators = Vec::with_capacity(folds.len());
    for fold in folds {
        let keep = kept(train_idx, fold);
        let held = (0..train_idx.len()).filter(|i| !keep.contains(i));
        let keep_demos: Vec<EpisodeData> = keep.iter().map(|&i| train_demos[i].clone()).collect();
        let keep_labels: Vec<FrameLabels> = keep.iter().map(|&i| train_labels[i].clone()).collect();
        let (estimator, _) = train_estimator(
            device,
            shapes,
            &keep_demos,
            &keep_labels,
            &config.estimator,
            config.seed,
            &mut |_| {},
        )?;
        for i in held {
            labels[i].progress = estimated_progress(
                device,
                &estimator,
                &train_demos[i],
                r,
                task.detection.monotone_progress,
            );
        }
        estimators.push(estimator);
    }
    Ok((labels, estimators))
}

impl CalibrationSetup<'_> {
    /// Positions in the training split of the demonstrations outside `fold`.
    fn kept(&self, fold: &[usize]) -> Vec<usize> {
        kept(self.train_idx, fold)
    }

    /// The detector rule's scales of `rnds` from the demonstrations they were trained on.
    fn scales(
        &self,
        rnds: &[Rnd],
        demos: &[EpisodeData],
        latents: &[Vec<f32>],
        labels: &[FrameLabels],
    ) -> Result<Vec<f32>, String> {
        let quantile = self.config.calibration.scale_quantile;
        training_scores(self.device, rnds, demos, latents, labels)
            .iter()
            .enumerate()
            .map(|(k, scores)| {
                training_scale(scores, quantile).ok_or_else(|| {
                    format!(
                        "relationship {}: no finite RND score on its training frames to fit \
                         its scale",
                        self.task.relationships[k].name
                    )
                })
            })
            .collect()
    }

    /// Replays the calibration episodes `members` through `bundle` (whose scorers have
    /// `scales`) into `held_out`; `on_replayed(1)` after each.
    fn replay_members(
        &self,
        bundle: &Bundle,
        members: &[usize],
        scales: &[f32],
        held_out: &mut HeldOut,
        on_replayed: &mut dyn FnMut(usize),
    ) -> Result<(), String> {
        for &e in members {
            let position = self
                .cal_idx
                .iter()
                .position(|&c| c == e)
                .expect("fold member");
            let steps = replay(self.task, bundle, &self.episodes[e], None)?;
            held_out.records[position] = Some((steps, scales.to_vec()));
            on_replayed(1);
        }
        Ok(())
    }

    /// The spec's calibration rule on held-out records.
    fn calibrate(
        &self,
        records: &[Vec<StepRecord>],
        fold_scales: &[Vec<f32>],
        scales: &[f32],
    ) -> Result<Calibrated, String> {
        let scales = Scales {
            folds: fold_scales,
            deployed: scales,
        };
        calibrate(Setting::of(&self.task.detection), records, scales)
    }
}

/// Held-out records of the calibration episodes (order of `calibration_episodes`), each with
/// the scales of the model that scored it, filled fold by fold.
struct HeldOut {
    records: Vec<Option<(Vec<StepRecord>, Vec<f32>)>>,
}

impl HeldOut {
    fn new(episodes: usize) -> HeldOut {
        HeldOut {
            records: vec![None; episodes],
        }
    }

    /// `(records, fold_scales)`, in calibration-episode order.
    fn finish(self) -> (Vec<Vec<StepRecord>>, Vec<Vec<f32>>) {
        self.records
            .into_iter()
            .map(|r| r.expect("every calibration episode is in one fold"))
            .unzip()
    }
}

/// The per-relationship rows of the training report. Relationship rule: each relationship's
/// quantile of its statistics. Detector rule: its (unnormalised) statistics, its deployed
/// threshold `theta * c_k` and the detector quantile's rank.
fn relationship_report(
    task: &TaskTable,
    records: &[Vec<StepRecord>],
    calibrated: &Calibrated,
) -> Result<Vec<RelationshipCalibration>, String> {
    let d = &task.detection;
    (0..task.relationships.len())
        .map(|k| {
            let q = relationship_quantile(
                d.gate_mode,
                d.theta_imp,
                Temporal::of(d),
                records,
                k,
                d.alpha,
            )?;
            let name = task.relationships[k].name.to_string();
            Ok(match d.calibration {
                CalibrationRule::Relationship => RelationshipCalibration {
                    name,
                    episode_maxima: q.statistics,
                    threshold: q.quantile.threshold,
                    rank: q.quantile.rank,
                    clamped: q.quantile.clamped,
                    ungated_fallback: q.ungated_fallback,
                },
                CalibrationRule::Detector => {
                    let fallback = calibrated.ungated_fallback[k];
                    RelationshipCalibration {
                        name,
                        episode_maxima: records
                            .iter()
                            .map(|steps| {
                                let (g, u) = episode_statistics(
                                    d.gate_mode,
                                    d.theta_imp,
                                    Temporal::of(d),
                                    steps,
                                    k,
                                );
                                if fallback { u } else { g }
                            })
                            .collect(),
                        threshold: calibrated.thresholds[k],
                        rank: calibrated.rank,
                        clamped: calibrated.clamped,
                        ungated_fallback: fallback,
                    }
                }
            })
        })
        .collect()
}

/// The untrained-encoder variant: the relationship encoder at its seeded initialisation, RND
/// scorers (deployed and per fold) trained on its latents, each fold replayed with the deployed
/// model's fold estimator (`fold_estimators`, in fold order; the estimator does not read the
/// encoder, so it is reused, not retrained), calibrated under the spec's rule.
fn untrained_variant(
    setup: &CalibrationSetup<'_>,
    networks: &Networks,
    fold_estimators: &[Estimator],
    on_step: &mut dyn FnMut(TrainStep),
) -> Result<(Bundle, VariantReport), String> {
    let (task, config) = (setup.task, setup.config);
    let r = task.relationships.len();
    let encoder = untrained_encoder(setup.device, setup.shapes, config.seed);
    let latents = latents_of(task, setup.shapes, &encoder, setup.train_demos)?;
    let cross_fit = config.split.method == CalibrationMethod::CrossFit;
    let trainings = if cross_fit { setup.folds.len() + 1 } else { 1 };
    let mut progress = VariantProgress {
        done: 0,
        total: trainings * config.rnd.steps + setup.cal_idx.len(),
        on_step,
    };
    let rnds = progress.train_rnds(setup, setup.train_demos, &latents, setup.rnd_labels)?;
    let scales = setup.scales(&rnds, setup.train_demos, &latents, setup.rnd_labels)?;
    let mut held_out = HeldOut::new(setup.cal_idx.len());
    if cross_fit {
        for (fold, estimator) in setup.folds.iter().zip(fold_estimators) {
            let keep = setup.kept(fold);
            let keep_demos: Vec<EpisodeData> =
                keep.iter().map(|&i| setup.train_demos[i].clone()).collect();
            let keep_labels: Vec<FrameLabels> =
                keep.iter().map(|&i| setup.rnd_labels[i].clone()).collect();
            let keep_latents: Vec<Vec<f32>> = keep.iter().map(|&i| latents[i].clone()).collect();
            let fold_rnds = progress.train_rnds(setup, &keep_demos, &keep_latents, &keep_labels)?;
            let fold_scales = setup.scales(&fold_rnds, &keep_demos, &keep_latents, &keep_labels)?;
            let bundle = networks.bundle_with(
                task,
                &encoder,
                &fold_rnds,
                estimator,
                vec![1.0; r],
                setup.provisional,
            );
            setup.replay_members(&bundle, fold, &fold_scales, &mut held_out, &mut |n| {
                progress.advance(n);
            })?;
        }
    } else {
        let bundle = networks.bundle_with(
            task,
            &encoder,
            &rnds,
            &networks.estimator,
            vec![1.0; r],
            setup.provisional,
        );
        setup.replay_members(&bundle, setup.cal_idx, &scales, &mut held_out, &mut |n| {
            progress.advance(n);
        })?;
    }
    let (records, fold_scales) = held_out.finish();
    let calibrated = setup.calibrate(&records, &fold_scales, &scales)?;
    let mut bundle = networks.bundle_with(
        task,
        &encoder,
        &rnds,
        &networks.estimator,
        calibrated.thresholds.clone(),
        Calibration {
            achieved_alpha: calibrated.achieved_alpha,
            ..setup.provisional
        },
    );
    bundle.progress_threshold = calibrated.progress_threshold;
    Ok((
        bundle,
        VariantReport {
            progress_threshold: calibrated.progress_threshold,
            thresholds: calibrated.thresholds,
            scales,
            fold_scales,
            calibration_traces: records,
            achieved_alpha: calibrated.achieved_alpha,
        },
    ))
}

/// The untrained-encoder stage's progress: RND steps and replays, counted together.
struct VariantProgress<'a> {
    done: usize,
    total: usize,
    on_step: &'a mut dyn FnMut(TrainStep),
}

impl VariantProgress<'_> {
    fn advance(&mut self, steps: usize) {
        self.done += steps;
        (self.on_step)(TrainStep {
            step: self.done,
            total_steps: self.total,
            loss: 0.0,
        });
    }

    /// One RND training, its steps reported as the stage's.
    fn train_rnds(
        &mut self,
        setup: &CalibrationSetup<'_>,
        demos: &[EpisodeData],
        latents: &[Vec<f32>],
        labels: &[FrameLabels],
    ) -> Result<Vec<Rnd>, String> {
        let (before, total) = (self.done, self.total);
        let on_step = &mut *self.on_step;
        let (rnds, _) = train_rnds(
            setup.device,
            setup.shapes,
            demos,
            latents,
            labels,
            &setup.config.rnd,
            setup.config.seed,
            &mut |s| {
                on_step(TrainStep {
                    step: before + s.step,
                    total_steps: total,
                    loss: s.loss,
                });
            },
        )?;
        self.done += setup.config.rnd.steps;
        Ok(rnds)
    }
}

/// The runtime encoder's latents of `demos` with `encoder`'s exported weights.
fn latents_of(
    task: &'static TaskTable,
    shapes: &Shapes,
    encoder: &PairEncoder,
    demos: &[EpisodeData],
) -> Result<Vec<Vec<f32>>, String> {
    let weights = encoder.export(&shapes.encoder_layout().expect("valid task table"));
    demos
        .iter()
        .map(|d| embed_native(task, &weights, d))
        .collect()
}

/// Which demonstrations train and which calibrate.
#[derive(Debug, PartialEq)]
struct Split {
    /// Train the encoder, the estimator and the deployed RND scorers (sorted).
    train: Vec<usize>,
    /// Give held-out episode maxima (sorted).
    calibration: Vec<usize>,
    /// Cross-fit folds (each sorted), or the calibration split alone.
    folds: Vec<Vec<usize>>,
}

/// Splits the successful demonstrations `successes` per `split`: a seeded shuffle, then the
/// last `calibration_episodes` held out (`split`) or round-robin folds (`cross-fit`). Errors
/// say what is missing (the caller prefixes the store and the count).
fn split_demos(successes: &[usize], split: &SplitConfig, seed: u64) -> Result<Split, String> {
    let mut order = successes.to_vec();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed ^ 0x5b11_u64));
    let n = order.len();
    match split.method {
        CalibrationMethod::Split => {
            let needed = split.calibration_episodes + 2;
            if n < needed {
                return Err(format!(
                    "training needs at least {needed} (2 to train the encoder's \
                     cross-demonstration triplets, {} held out for calibration: \
                     split.calibration_episodes)",
                    split.calibration_episodes
                ));
            }
            let cut = n - split.calibration_episodes;
            let (mut train, mut calibration) = (order[..cut].to_vec(), order[cut..].to_vec());
            train.sort_unstable();
            calibration.sort_unstable();
            Ok(Split {
                train,
                folds: vec![calibration.clone()],
                calibration,
            })
        }
        CalibrationMethod::CrossFit => {
            let k = split.folds;
            // The largest fold is ceil(n / k); what is left of the others trains its scorers.
            if n < k || n - n.div_ceil(k.max(1)) < 2 {
                return Err(format!(
                    "cross-fitting with {k} folds needs at least {} (every fold non-empty and \
                     at least 2 demonstrations outside each fold to train its RND scorers): \
                     lower split.folds or record more demonstrations",
                    (k..).find(|&m| m - m.div_ceil(k) >= 2).unwrap_or(k)
                ));
            }
            let mut folds = vec![Vec::new(); k];
            for (i, &e) in order.iter().enumerate() {
                folds[i % k].push(e);
            }
            for fold in &mut folds {
                fold.sort_unstable();
            }
            let mut all = order;
            all.sort_unstable();
            Ok(Split {
                train: all.clone(),
                calibration: all,
                folds,
            })
        }
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn cross_fit(folds: usize) -> SplitConfig {
        SplitConfig {
            method: CalibrationMethod::CrossFit,
            folds,
            ..SplitConfig::default()
        }
    }

    #[test]
    fn cross_fit_folds_partition_the_demonstrations() {
        let successes: Vec<usize> = (0..14).filter(|e| e % 5 != 3).collect();
        let split = split_demos(&successes, &cross_fit(4), 7).unwrap();
        assert_eq!(split.train, successes);
        assert_eq!(split.calibration, successes);
        assert_eq!(split.folds.len(), 4);
        let mut seen: Vec<usize> = split.folds.concat();
        seen.sort_unstable();
        assert_eq!(seen, successes, "every demonstration in exactly one fold");
        let sizes: Vec<usize> = split.folds.iter().map(Vec::len).collect();
        assert!(sizes.iter().all(|&n| n == 2 || n == 3), "{sizes:?}");
        assert_eq!(split_demos(&successes, &cross_fit(4), 7).unwrap(), split);
        assert_ne!(
            split_demos(&successes, &cross_fit(4), 8).unwrap().folds,
            split.folds
        );
    }

    #[test]
    fn split_holds_out_the_calibration_episodes() {
        let successes: Vec<usize> = (0..12).collect();
        let config = SplitConfig {
            method: CalibrationMethod::Split,
            calibration_episodes: 3,
            ..SplitConfig::default()
        };
        let split = split_demos(&successes, &config, 1).unwrap();
        assert_eq!((split.train.len(), split.calibration.len()), (9, 3));
        assert!(split.calibration.iter().all(|e| !split.train.contains(e)));
        assert_eq!(split.folds, vec![split.calibration.clone()]);
        let err = split_demos(&successes[..4], &config, 1).unwrap_err();
        assert!(err.contains("at least 5"), "{err}");
    }

    #[test]
    fn too_few_demonstrations_for_the_folds_is_an_error_with_the_minimum() {
        // 4 folds of 4 demonstrations leave 3 outside each fold; 3 demonstrations cannot fill 4.
        assert!(split_demos(&[0, 1, 2, 3], &cross_fit(4), 0).is_ok());
        let err = split_demos(&[0, 1, 2], &cross_fit(4), 0).unwrap_err();
        assert!(err.contains("at least 4"), "{err}");
        // 2 folds: 3 demonstrations leave 1 outside the larger fold.
        let err = split_demos(&[0, 1, 2], &cross_fit(2), 0).unwrap_err();
        assert!(err.contains("at least 4"), "{err}");
    }
}
