//! `rafail_train::train` end to end on a small simulated store with a quick configuration:
//! every loss goes down, the bundle loads into the detector and replays, the thresholds come
//! from the calibration episodes under either calibration rule, the untrained-encoder variant
//! shares the estimators, and the report files are written.

use burn::tensor::Device;
use firmware_like_runtime::bundle::{Bundle, Shapes};
use firmware_like_runtime::tables::{CalibrationRule, Combine, Detection, TaskTable};
use rafail_train::conformal::{Scales, Setting, calibrate};
use rafail_train::replay::StepRecord;
use rafail_train::report::first_last;
use rafail_train::{Preferences, TrainConfig, TrainingReport, train, write_report};

fn quick_config() -> TrainConfig {
    let mut config = TrainConfig::default();
    config.annotation.pairs = 200;
    config.importance.steps = 40;
    config.progress.steps = 40;
    config.encoder.steps = 16;
    config.encoder.anchors = 4;
    config.rnd.steps = 150;
    config.estimator.steps = 300;
    config.split.folds = 2;
    config
}

/// The thresholds `conformal::calibrate` gives under `rule` from a report's traces and scales
/// (what `rafail eval` recomputes either rule from).
fn recalibrate(task: &TaskTable, report: &TrainingReport, rule: CalibrationRule) -> Vec<f32> {
    let setting = Setting {
        rule,
        ..Setting::of(&task.detection)
    };
    let scales = Scales {
        folds: &report.fold_scales,
        deployed: &report.scales,
    };
    calibrate(setting, &report.calibration_traces, scales)
        .unwrap()
        .thresholds
}

/// Per calibration episode, its fold's index (`report.folds`).
fn fold_of(report: &TrainingReport) -> Vec<usize> {
    report
        .calibration_episodes
        .iter()
        .map(|e| report.folds.iter().position(|f| f.contains(e)).unwrap())
        .collect()
}

#[test]
fn small_store_trains_calibrates_and_replays() {
    // The shipped spec calibrates the whole detector. The first training takes the paper's
    // per-relationship rule (a table like the compiled one but for `detection.calibration`;
    // same hash, so its bundles load), the second the shipped rule. Both also take the progress
    // regression (on in the shipped specs), so both of its calibrations are checked.
    let shipped = rafail::task("pickplace").unwrap();
    assert_eq!(shipped.detection.calibration, CalibrationRule::Detector);
    let with_regression = |calibration| -> &'static TaskTable {
        Box::leak(Box::new(TaskTable {
            detection: Detection {
                calibration,
                // The per-relationship rule has no shared threshold to sum against.
                combine: match calibration {
                    CalibrationRule::Relationship => Combine::Max,
                    CalibrationRule::Detector => shipped.detection.combine,
                },
                progress_regression: true,
                ..shipped.detection
            },
            ..*shipped
        }))
    };
    let task = with_regression(CalibrationRule::Relationship);
    let dir = std::env::temp_dir().join(format!("rafail-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    rafail_sim::generate::generate(
        task,
        &rafail_sim::scenario::Scenario::default(),
        rafail_sim::generate::Counts {
            demos: 5,
            rollouts: 0,
            fresh_demos: 0,
        },
        5,
        &dir,
        &|| {},
    )
    .unwrap();
    let data = dir.join("demos.zarr");
    let config = quick_config();
    let mut stages = Vec::new();
    let trained = train(
        task,
        &data,
        Preferences::Oracle,
        &config,
        &Device::flex(),
        &mut |stage, step| {
            if step.is_none() {
                stages.push(stage);
            }
        },
    )
    .unwrap();
    assert_eq!(stages, rafail_train::Stage::ALL.to_vec());
    let report = &trained.report;
    println!("seconds per stage: {:?}", report.seconds);
    for curve in &report.curves {
        let (first, last) = first_last(&curve.total);
        println!("{}: {first:.5} -> {last:.5}", curve.name);
        assert!(
            last < first,
            "{} loss did not go down: {first} -> {last}",
            curve.name
        );
    }
    // Cross-fitting (the default, 2 folds here): every demonstration trains the deployed
    // networks and gives one held-out maximum.
    assert_eq!(report.calibration_episodes.len(), 5);
    assert_eq!(report.training_episodes, report.calibration_episodes);
    assert_eq!(report.folds.len(), 2);
    let mut in_folds = report.folds.concat();
    in_folds.sort_unstable();
    assert_eq!(in_folds, report.calibration_episodes);
    assert_eq!(report.calibration_traces.len(), 5);
    // Five calibration episodes allow alpha >= 1/6 only: the largest maximum is the threshold,
    // of the relationship scores and (the progress regression, alpha / 2 each) of the progress
    // drops; the achieved alpha is the sum of the two.
    assert_eq!(report.achieved_alpha, 2.0 / 6.0);
    let largest_drop = report
        .calibration_traces
        .iter()
        .map(|steps| rafail_train::conformal::progress_drop(steps, task.detection.evidence_ticks))
        .fold(0.0, f32::max);
    assert_eq!(
        report.progress_threshold,
        Some(largest_drop.max(f32::MIN_POSITIVE))
    );
    assert_eq!(trained.bundle.progress_threshold, report.progress_threshold);
    let r = task.relationships.len();
    // The importance labels were anchored: one entry per relationship, in spec order, a ranked
    // one spanning a positive range of labeler scores.
    let levels = report
        .importance_levels
        .as_ref()
        .expect("anchored by default");
    assert_eq!(levels.relationships.len(), r);
    for ((name, _), rel) in levels.relationships.iter().zip(task.relationships) {
        assert_eq!(name, rel.name);
    }
    // The oracle ranks pickplace's gripper-cylinder and cylinder-bowl (their ground truth
    // changes between phases), so their labeler scores span a range.
    for k in [0, 2] {
        let (name, level) = &levels.relationships[k];
        assert!(
            level.ranked && level.high > level.low + 0.1,
            "{name}: {level:?}"
        );
    }
    for (k, (c, &t)) in report
        .calibration
        .iter()
        .zip(&trained.bundle.thresholds)
        .enumerate()
    {
        assert_eq!(c.episode_maxima.len(), 5);
        assert!(c.clamped);
        let max = c.episode_maxima.iter().cloned().fold(0.0, f32::max);
        assert_eq!(t, max.max(f32::MIN_POSITIVE), "{}", c.name);
        // The statistics are the held-out traces' (the report carries what calibrated): the
        // best window of `persistence_ticks` consecutive observed steps, by its smallest
        // moving average (over `evidence_ticks`) of the gated score.
        if !c.ungated_fallback {
            let d = &task.detection;
            let m = usize::from(d.persistence_ticks);
            for (trace, &stat) in report.calibration_traces.iter().zip(&c.episode_maxima) {
                let mut evidence = firmware_like_runtime::decision::Evidence::default();
                let averaged: Vec<Option<f32>> = trace
                    .iter()
                    .map(|s| {
                        let g = firmware_like_runtime::decision::gated_statistic(
                            d.gate_mode,
                            d.theta_imp,
                            s.importance[k],
                            s.score[k],
                        );
                        let e =
                            evidence.update(if s.observed[k] { g } else { 0.0 }, d.evidence_ticks);
                        s.observed[k].then_some(e)
                    })
                    .collect();
                let from_trace = averaged
                    .windows(m)
                    .filter(|w| w.iter().all(Option::is_some))
                    .map(|w| w.iter().flatten().fold(f32::INFINITY, |a, &b| a.min(b)))
                    .fold(0.0, f32::max);
                assert_eq!(from_trace, stat, "{}", c.name);
            }
        }
        assert!(
            report
                .calibration_traces
                .iter()
                .all(|t| t.iter().all(|s| s.score.len() == r))
        );
    }
    // Relationship rule: the report's traces reproduce the thresholds through `calibrate`.
    assert_eq!(report.calibration_rule, CalibrationRule::Relationship);
    assert_eq!(report.detector_threshold, None);
    assert_eq!(
        recalibrate(task, report, CalibrationRule::Relationship),
        trained.bundle.thresholds
    );
    assert_eq!(report.scales.len(), r);
    assert!(report.scales.iter().all(|&c| c > 0.0 && c.is_finite()));
    // Scales belong to the scorers: one set per fold, none equal to the deployed scorers'.
    let folds = fold_of(report);
    assert_eq!(report.fold_scales.len(), 5);
    for (i, scales) in report.fold_scales.iter().enumerate() {
        assert_ne!(
            scales, &report.scales,
            "episode {i} has the deployed scales"
        );
        for (j, other) in report.fold_scales.iter().enumerate() {
            assert_eq!(folds[i] == folds[j], scales == other, "episodes {i}, {j}");
        }
    }
    // The untrained-encoder variant: the encoder at the trained one's seeded initialisation,
    // its own RND scorers, the same estimator; its held-out traces come from the same fold
    // estimators (progress and importance equal the deployed model's), its scores do not.
    let untrained = trained
        .untrained_encoder
        .as_ref()
        .expect("variant on by default");
    let variant = report.untrained_encoder.as_ref().unwrap();
    let shapes = Shapes::of(task);
    let init = rafail_train::fit::untrained_encoder(&Device::flex(), &shapes, config.seed);
    assert_eq!(
        untrained.encoder,
        init.export(&shapes.encoder_layout().unwrap())
    );
    assert_ne!(untrained.encoder, trained.bundle.encoder);
    assert_ne!(untrained.rnd, trained.bundle.rnd);
    assert_eq!(untrained.estimator, trained.bundle.estimator);
    assert_eq!(untrained.thresholds, variant.thresholds);
    assert_eq!(
        (variant.calibration_traces.len(), variant.fold_scales.len()),
        (5, 5)
    );
    assert_eq!(variant.scales.len(), r);
    let same = |a: &[StepRecord], b: &[StepRecord], what: fn(&StepRecord) -> Vec<f32>| {
        a.iter().zip(b).all(|(x, y)| what(x) == what(y))
    };
    for (v, m) in variant
        .calibration_traces
        .iter()
        .zip(&report.calibration_traces)
    {
        assert!(same(v, m, |s| vec![s.progress]) && same(v, m, |s| s.importance.clone()));
        assert!(
            !same(v, m, |s| s.score.clone()),
            "variant scores equal the trained encoder's"
        );
    }
    // The compiled detector with this test's rule (the progress regression on).
    let mut detector = rafail::pickplace::Detector::boxed(task).unwrap();
    detector.load(&untrained.to_bytes()).unwrap();
    // The bundle file round-trips and loads into the detector.
    let bytes = trained.bundle.to_bytes();
    assert_eq!(Bundle::from_bytes(&bytes).unwrap(), trained.bundle);
    let mut detector = rafail::pickplace::Detector::boxed(task).unwrap();
    detector.load(&bytes).unwrap();
    // A table without the progress regression (the paper's) refuses a bundle that carries its
    // threshold.
    let without_regression: &'static TaskTable = Box::leak(Box::new(TaskTable {
        detection: Detection {
            progress_regression: false,
            ..task.detection
        },
        ..*task
    }));
    let mut paper_detector = rafail::pickplace::Detector::boxed(without_regression).unwrap();
    assert!(paper_detector.load(&bytes).is_err());
    assert_eq!(trained.bundle.calibration.episodes, 5);
    assert_eq!(trained.bundle.calibration.method, 1);
    assert_ne!(trained.bundle.calibration.data_hash, 0);
    // Held-out scores are not the deployed scorers' in-sample scores: each fold was scored by
    // RND scorers that never saw it ...
    let store = rafail_data::EpisodeStore::open_for_task(&data, task).unwrap();
    let e = report.calibration_episodes[0];
    let episode = rafail_train::data::load_episode(task, &store, e).unwrap();
    let in_sample = rafail_train::replay::replay(task, &trained.bundle, &episode, None).unwrap();
    let heldout = &report.calibration_traces[0];
    assert_eq!(in_sample.len(), heldout.len());
    assert!(
        in_sample
            .iter()
            .zip(heldout)
            .any(|(a, b)| a.score != b.score),
        "held-out trace of episode {e} equals the deployed scorers' replay"
    );
    // ... and its importance and progress came from an estimator that never saw it either.
    assert!(
        in_sample
            .iter()
            .zip(heldout)
            .any(|(a, b)| a.progress != b.progress && a.importance != b.importance),
        "held-out estimates of episode {e} equal the deployed estimator's"
    );
    // The report's traces survive report.json (what `rafail eval` reads).
    let json = serde_json::to_value(report).unwrap();
    let traces: Vec<Vec<rafail_train::replay::StepRecord>> =
        serde_json::from_value(json["calibration_traces"].clone()).unwrap();
    assert_eq!(traces.len(), 5);
    assert_eq!(traces[0][3].score, heldout[3].score);
    assert_eq!(json["calibration_rule"], "relationship");
    let variant_json: rafail_train::pipeline::VariantReport =
        serde_json::from_value(json["untrained_encoder"].clone()).unwrap();
    assert_eq!(variant_json.thresholds, variant.thresholds);
    // Cross-fitting the encoder too changes the held-out records and so the thresholds, and
    // nothing the deployed detector runs. This run also takes the shipped detector rule and
    // leaves the variant out.
    let mut with_encoders = config.clone();
    with_encoders.split.cross_fit_encoder = true;
    with_encoders.variants.untrained_encoder = false;
    let detector_task = with_regression(CalibrationRule::Detector);
    let refit = train(
        detector_task,
        &data,
        Preferences::Oracle,
        &with_encoders,
        &Device::flex(),
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(refit.bundle.encoder, trained.bundle.encoder);
    assert_eq!(refit.bundle.rnd, trained.bundle.rnd);
    assert_eq!(refit.bundle.estimator, trained.bundle.estimator);
    assert!(refit.untrained_encoder.is_none() && refit.report.untrained_encoder.is_none());
    let rr = &refit.report;
    assert_eq!(rr.calibration_rule, CalibrationRule::Detector);
    let theta = rr.detector_threshold.expect("detector rule");
    assert!(theta > 0.0);
    let expected: Vec<f32> = rr.scales.iter().map(|&c| theta * c).collect();
    assert_eq!(refit.bundle.thresholds, expected);
    assert_eq!(
        detector_task.detection.combine,
        Combine::Sum,
        "the shipped rule"
    );
    assert_eq!(
        recalibrate(detector_task, rr, CalibrationRule::Detector),
        expected
    );
    let guarantee = rafail_train::report::guarantee(rr);
    assert!(
        guarantee.contains("P(false alarm on a new demonstration exchangeable"),
        "{guarantee}"
    );
    assert!(rafail_train::report::guarantee(report).contains("R * alpha"));
    let refit_trace = &refit.report.calibration_traces[0];
    assert!(
        refit_trace
            .iter()
            .zip(heldout)
            .any(|(a, b)| a.score != b.score),
        "the fold encoders did not change the held-out scores"
    );
    assert!(
        refit_trace
            .iter()
            .zip(heldout)
            .all(|(a, b)| a.progress == b.progress && a.importance == b.importance),
        "the estimator does not read the encoder"
    );
    let out = dir.join("training-report");
    write_report(&out, report).unwrap();
    for file in [
        "report.md",
        "report.json",
        "loss_encoder.svg",
        "loss_progress.svg",
        "loss_importance.svg",
        "loss_rnd.svg",
        "loss_estimator.svg",
    ] {
        assert!(out.join(file).is_file(), "{file} missing");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_store_whose_points_are_all_background_is_refused_before_training() {
    let task = rafail::task("pickplace").unwrap();
    let dir = std::env::temp_dir().join(format!("rafail-train-blank-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    rafail_sim::generate::generate(
        task,
        &rafail_sim::scenario::Scenario::default(),
        rafail_sim::generate::Counts {
            demos: 4,
            rollouts: 0,
            fresh_demos: 0,
        },
        6,
        &dir,
        &|| {},
    )
    .unwrap();
    // The same demonstrations with every point labelled background (255).
    let store = rafail_data::EpisodeStore::open(&dir.join("demos.zarr")).unwrap();
    let blank = dir.join("blank.zarr");
    let mut writer = rafail_data::StoreWriter::create(&blank, store.layout().clone()).unwrap();
    for e in 0..store.len() {
        let mut episode = store.episode(e).unwrap();
        episode.point_entity.fill(255);
        writer.append(&episode).unwrap();
    }
    writer.finish().unwrap();
    let Err(err) = train(
        task,
        &blank,
        Preferences::Oracle,
        &quick_config(),
        &Device::flex(),
        &mut |_, _| {},
    ) else {
        panic!("an all-background store is refused");
    };
    assert!(
        err.contains("no frame of the successful demonstrations observes a relationship"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
