//! The harness on a tiny simulated store (3 demonstrations, 4 rollouts, 3 fresh demonstrations
//! of pickplace) with a seeded random bundle calibrated on the demonstrations: the refusals, the
//! offline gate recomputation against the detector's latch, evaluate + write_report end to end,
//! the other calibration rule's row, the untrained-encoder row and the fresh-demonstration
//! coverage.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use firmware_like_runtime::bundle::Bundle;
use firmware_like_runtime::decision::Evidence;
use firmware_like_runtime::tables::{CalibrationRule, Combine, Detection, GateMode, TaskTable};
use rafail_data::EpisodeStore;
use rafail_eval::evaluate::{
    CROSS_FIT, CalibrationData, DETECTOR_CALIBRATION, Extras, GATE, NO_EVIDENCE, NO_REGRESSION,
    RELATIONSHIP_CALIBRATION, THETA_IMP_ZERO, UNTRAINED_ENCODER, WEIGHT, WITH_PERSISTENCE,
    calibration_records, evaluate, evaluate_with, replay_calibration,
};
use rafail_eval::method::{Rule, Scales, calibrate, detector_verdict, latch};
use rafail_eval::metrics::clopper_pearson;
use rafail_eval::report::{read_metrics_csv, split_csv};
use rafail_eval::{recompute_from_episodes_csv, write_report};
use rafail_train::data::{load_episode, store_hash};
use rafail_train::replay::{StepRecord, replay};

const DEMO_EPISODES: [usize; 3] = [0, 1, 2];
const ALPHA: f32 = 0.25;

/// The compiled pickplace task, as shipped (its spec calibrates the whole detector).
fn shipped() -> &'static TaskTable {
    rafail::task("pickplace").expect("pickplace is compiled")
}

/// The fixture most tests share: the shipped task with the paper's gate, per-relationship rule
/// and maximum over relationships, and the progress regression rule on (as in the shipped
/// specs; the same spec hash, so its bundles load), so the tests see both rules' calibration and
/// the regression's ablation row;
/// `each_calibration_rule_has_its_row_calibrated_by_trainings_code` runs both calibration rules.
fn task() -> &'static TaskTable {
    static TASK: OnceLock<TaskTable> = OnceLock::new();
    TASK.get_or_init(|| TaskTable {
        detection: Detection {
            gate_mode: GateMode::Gate,
            calibration: CalibrationRule::Relationship,
            combine: Combine::Max,
            progress_regression: true,
            ..shipped().detection
        },
        ..*shipped()
    })
}

/// The simulated stores, generated once per test binary.
fn stores() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("rafail-eval-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        rafail_sim::generate::generate(
            task(),
            &rafail_sim::scenario::Scenario::default(),
            rafail_sim::generate::Counts {
                demos: 3,
                rollouts: 4,
                fresh_demos: 3,
            },
            5,
            &dir,
            &|| {},
        )
        .expect("simulated stores");
        dir
    })
}

fn demos() -> PathBuf {
    stores().join("demos.zarr")
}

fn rollouts() -> PathBuf {
    stores().join("rollouts.zarr")
}

fn fresh_demos() -> PathBuf {
    stores().join("fresh-demos.zarr")
}

/// Stand-in scales `c_k` of the detector-level rule (any positive values: they only share the
/// alarms among the relationships).
fn scales() -> &'static [f32] {
    static SCALES: OnceLock<Vec<f32>> = OnceLock::new();
    SCALES.get_or_init(|| {
        (0..task().relationships.len())
            .map(|k| 0.5 + 0.5 * k as f32)
            .collect()
    })
}

/// Split calibration data on the demonstrations, with the stand-in scales.
fn split_calibration(demos: &Path) -> CalibrationData<'_> {
    CalibrationData {
        demos,
        episodes: &DEMO_EPISODES,
        alpha: ALPHA,
        heldout: None,
        scales: Some(scales()),
        fold_scales: None,
    }
}

fn hash_of(path: &Path) -> u64 {
    store_hash(&EpisodeStore::open_for_task(path, task()).unwrap()).unwrap()
}

/// The demonstrations replayed through the random bundle of seed 3 (once per test binary: a
/// replay takes seconds). Scores, importances and progress do not depend on the thresholds, so
/// they serve every calibration rule.
fn demo_replays() -> &'static [Vec<StepRecord>] {
    static REPLAYS: OnceLock<Vec<Vec<StepRecord>>> = OnceLock::new();
    REPLAYS.get_or_init(|| {
        let mut bundle = Bundle::random(task(), 3);
        bundle.calibration.data_hash = hash_of(&demos());
        let demos = demos();
        replay_calibration(task(), &bundle, &split_calibration(&demos), &mut |_, _| {}).unwrap()
    })
}

/// The stand-in scales of every calibration episode (split calibration: the deployed model's).
fn fold_scales() -> &'static [Vec<f32>] {
    static FOLDS: OnceLock<Vec<Vec<f32>>> = OnceLock::new();
    FOLDS.get_or_init(|| vec![scales().to_vec(); DEMO_EPISODES.len()])
}

fn stand_in_scales() -> Option<Scales<'static>> {
    Some(Scales {
        folds: fold_scales(),
        deployed: scales(),
    })
}

/// The random bundle of seed 3 with its thresholds calibrated (detector rule, the task's
/// calibration rule, alpha 0.25) on the demonstrations, as training would leave it.
fn calibrated_bundle_for(task: &'static TaskTable) -> Bundle {
    let mut bundle = Bundle::random(task, 3);
    bundle.calibration.data_hash = hash_of(&demos());
    bundle.calibration.alpha = ALPHA;
    let rule = task.detection.calibration;
    let c = calibrate(
        rule,
        Rule::detector(task),
        demo_replays(),
        stand_in_scales(),
        ALPHA,
    )
    .unwrap();
    bundle.thresholds = c.thresholds;
    bundle.calibration.achieved_alpha = c.achieved_alpha;
    bundle.calibration.episodes = DEMO_EPISODES.len() as u32;
    bundle
}

fn calibrated_bundle() -> Bundle {
    calibrated_bundle_for(task())
}

/// The per-step records of an evaluation's rollouts, back from its traces (what the offline
/// rules read), so that a test needs no second replay.
fn records_of(eval: &rafail_eval::TaskEval) -> Vec<Vec<StepRecord>> {
    eval.traces
        .iter()
        .map(|trace| {
            trace
                .steps
                .iter()
                .zip(&trace.progress)
                .map(|(points, &progress)| StepRecord {
                    tick_progress: None,
                    progress,
                    observed: points.iter().map(|p| p.observed).collect(),
                    score: points.iter().map(|p| p.score).collect(),
                    importance: points.iter().map(|p| p.importance).collect(),
                    fired: points.iter().map(|p| p.fired).collect(),
                    alarm: None,
                })
                .collect()
        })
        .collect()
}

/// Calibration data carrying the demonstrations' replays as the held-out records (no second
/// replay).
fn with_records(demos: &Path) -> CalibrationData<'_> {
    CalibrationData {
        heldout: Some(demo_replays()),
        fold_scales: Some(fold_scales()),
        ..split_calibration(demos)
    }
}

#[test]
fn refuses_data_the_bundle_was_calibrated_on() {
    let rollouts = rollouts();
    let mut bundle = Bundle::random(task(), 3);
    bundle.calibration.data_hash = hash_of(&rollouts);
    let err = evaluate(task(), &bundle, &rollouts, None, &mut |_, _| {}).unwrap_err();
    assert!(err.contains("calibrated on this very store"), "{err}");

    // Calibration demonstrations that are not the bundle's store.
    bundle.calibration.data_hash = hash_of(&demos()) ^ 1;
    let demos = demos();
    let cal = split_calibration(&demos);
    let err = evaluate(task(), &bundle, &rollouts, Some(cal), &mut |_, _| {}).unwrap_err();
    assert!(
        err.contains("these are not the demonstrations the bundle was calibrated on"),
        "{err}"
    );
    // A missing rollout store is an error, not a panic.
    let err = evaluate(
        task(),
        &bundle,
        &stores().join("missing.zarr"),
        None,
        &mut |_, _| {},
    )
    .unwrap_err();
    assert!(err.contains("missing.zarr"), "{err}");
}

/// The fixture with another `detection.persistence_ticks` and `detection.evidence_ticks` (same
/// hash, so its bundles load).
fn with_temporal(persistence_ticks: u16, evidence_ticks: u16) -> &'static TaskTable {
    Box::leak(Box::new(TaskTable {
        detection: Detection {
            persistence_ticks,
            evidence_ticks,
            progress_regression: false,
            ..task().detection
        },
        ..*task()
    }))
}

/// The fixture summing the relationships' evidence (`detection.combine = "sum"`, detector
/// calibration), in `mode`, with the shipped averaging and a persistence of `persistence_ticks`.
fn summed(mode: GateMode, persistence_ticks: u16) -> &'static TaskTable {
    Box::leak(Box::new(TaskTable {
        detection: Detection {
            gate_mode: mode,
            persistence_ticks,
            calibration: CalibrationRule::Detector,
            combine: Combine::Sum,
            progress_regression: false,
            ..task().detection
        },
        ..*task()
    }))
}

#[test]
fn offline_gate_recomputation_equals_the_detector_latch() {
    // The fixture's rule (the shipped 5-tick average), the paper's per-tick score, a
    // persistence of 3 ticks, and a persistence with an average.
    assert_eq!(task().detection.persistence_ticks, 1);
    assert_eq!(task().detection.evidence_ticks, 5);
    recomputation_case(task());
    recomputation_case(with_temporal(1, 1));
    recomputation_case(with_temporal(3, 1));
    recomputation_case(with_temporal(2, 3));
    // The summed rule: one decision for the detector, the largest share named.
    recomputation_case(summed(GateMode::Gate, 1));
    recomputation_case(summed(GateMode::Weight, 2));
}

fn recomputation_case(task: &'static TaskTable) {
    let store = EpisodeStore::open_for_task(&rollouts(), task).unwrap();
    let rule = Rule::detector(task);
    let r = task.relationships.len();
    let mut bundle = Bundle::random(task, 3);
    let episodes: Vec<_> = (0..store.len())
        .map(|e| load_episode(task, &store, e).unwrap())
        .collect();
    // Thresholds at the median gated-in score of the rollouts, so that alarms fire at various
    // steps and relationships (a test setting, not a calibration).
    let mut gated_in = vec![Vec::new(); r];
    for ep in &episodes {
        for s in replay(task, &bundle, ep, None).unwrap() {
            for k in (0..r).filter(|&k| s.observed[k] && s.importance[k] > rule.theta_imp) {
                gated_in[k].push(s.score[k]);
            }
        }
    }
    bundle.thresholds = gated_in
        .iter_mut()
        .map(|xs| {
            xs.sort_by(f32::total_cmp);
            xs.get(xs.len() / 2).copied().unwrap_or(1.0).max(1e-6)
        })
        .collect();
    let mut alarms = 0;
    for ep in &episodes {
        let steps = replay(task, &bundle, ep, None).unwrap();
        // Step by step, the rule held on `persistence_ticks` consecutive steps exactly when the
        // detector's relationship fired.
        let mut run = vec![0_u16; r];
        let mut evidence = vec![Evidence::default(); r];
        for s in steps.iter().filter(|_| rule.combine == Combine::Max) {
            for (k, run) in run.iter_mut().enumerate() {
                let held = if s.observed[k] {
                    let e = &mut evidence[k];
                    rule.tick(s.importance[k], s.score[k], bundle.thresholds[k], e)
                        .held
                } else {
                    evidence[k].update(0.0, rule.evidence_ticks);
                    false
                };
                *run = if held { *run + 1 } else { 0 };
                assert_eq!(*run >= rule.persistence_ticks, s.fired[k]);
            }
        }
        let detector = detector_verdict(&steps);
        assert_eq!(
            latch(rule, &bundle.thresholds, bundle.progress_threshold, &steps),
            detector
        );
        alarms += usize::from(detector.predicted_failure);
    }
    assert!(
        alarms > 0,
        "no alarm at all: the comparison would be vacuous"
    );
}

#[test]
fn evaluate_and_write_report_end_to_end() {
    let bundle = calibrated_bundle();
    let (demos, rollouts) = (demos(), rollouts());
    let cal = split_calibration(&demos);
    let mut progress = Vec::new();
    let eval = evaluate(task(), &bundle, &rollouts, Some(cal), &mut |done, total| {
        progress.push((done, total));
    })
    .unwrap();
    assert_eq!(progress.last(), Some(&(7, 7)));
    let names: Vec<&str> = eval.methods.iter().map(|m| m.name.as_str()).collect();
    // The fixture is relationship-calibrated (the shipped spec is not): the other rule's row is
    // the detector's.
    assert_eq!(shipped().detection.calibration, CalibrationRule::Detector);
    assert_eq!(task().detection.calibration, CalibrationRule::Relationship);
    assert_eq!(
        names,
        [
            GATE,
            DETECTOR_CALIBRATION,
            WITH_PERSISTENCE,
            NO_EVIDENCE,
            WEIGHT,
            THETA_IMP_ZERO,
            NO_REGRESSION
        ]
    );
    assert_eq!(eval.episodes.len(), 4);
    assert_eq!(eval.traces.len(), 4);
    assert!(eval.methods.iter().all(|m| m.verdicts.len() == 4));
    assert!(eval.gate_recomputation_mismatches.is_empty());
    // The bundle's thresholds were calibrated on the same demonstrations at the same alpha.
    assert_eq!(eval.gate_threshold_deviation, Some(0.0));
    assert_eq!(eval.alpha_sweep.len(), 10);
    assert_eq!(eval.calibration_episodes, 3);
    let store = EpisodeStore::open_for_task(&rollouts, task()).unwrap();
    for (e, truth) in eval.episodes.iter().enumerate() {
        let labels = store.labels(e).unwrap();
        assert_eq!(truth.success, labels.success);
        assert_eq!(truth.length, store.episode_len(e));
        assert_eq!(
            truth.failure_step.map(|s| s as i64).unwrap_or(-1),
            labels.failure_step
        );
        let variation = store.variation(e).unwrap();
        assert!(
            variation.mode.is_some(),
            "the simulator records rollout modes"
        );
        assert_eq!(
            (&truth.mode, truth.perturbation, truth.distractors),
            (
                &variation.mode,
                variation.perturbation,
                variation.distractors
            )
        );
    }
    println!(
        "rollouts: {} successful, {} failed; verdicts {:?}",
        eval.episodes.iter().filter(|t| t.success).count(),
        eval.episodes.iter().filter(|t| !t.success).count(),
        eval.methods
            .iter()
            .map(|m| m.verdicts.iter().filter(|v| v.predicted_failure).count())
            .collect::<Vec<_>>()
    );

    assert!(eval.coverage.is_empty() && eval.fresh_demos.is_none());
    // Without calibration data only the detector's row, and the report says why.
    let plain = evaluate(task(), &bundle, &rollouts, None, &mut |_, _| {}).unwrap();
    assert_eq!(plain.methods.len(), 1);
    assert_eq!(plain.methods[0].verdicts, eval.methods[0].verdicts);
    assert!(plain.notes.iter().any(|n| n.contains("omitted")));
    assert!(plain.alpha_sweep.is_empty());

    let out = stores().join("report");
    let _ = std::fs::remove_dir_all(&out);
    let written = write_report(&out, std::slice::from_ref(&eval)).unwrap();
    let mut expected = vec![
        "episodes.csv".to_string(),
        "steps.csv".to_string(),
        "metrics.csv".to_string(),
        "subsets.csv".to_string(),
        "eval.json".to_string(),
        "report.md".to_string(),
        "delay_pickplace.svg".to_string(),
        "alpha_sweep_pickplace.svg".to_string(),
    ];
    for success in [false, true] {
        if let Some(t) = eval.episodes.iter().find(|t| t.success == success) {
            expected.push(format!("traces_pickplace_ep{}.svg", t.episode));
        }
    }
    for name in &expected {
        let path = out.join(name);
        assert!(written.contains(&path), "{name} not reported as written");
        let len = std::fs::metadata(&path).unwrap().len();
        assert!(len > 0, "{name} is empty");
    }
    for path in written
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "svg"))
    {
        let svg = std::fs::read_to_string(path).unwrap();
        assert!(svg.starts_with("<svg"), "{}", path.display());
        // Its PNG twin: the signature, then the IHDR chunk with the SVG's pixel size.
        let png_path = path.with_extension("png");
        assert!(
            written.contains(&png_path),
            "{} not written",
            png_path.display()
        );
        let png = std::fs::read(&png_path).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{}", png_path.display());
        assert_eq!(&png[12..16], b"IHDR");
        let width = u32::from_be_bytes(png[16..20].try_into().unwrap());
        let height = u32::from_be_bytes(png[20..24].try_into().unwrap());
        let declared = format!("width=\"{width}\" height=\"{height}\"");
        assert!(
            svg.contains(&declared),
            "{}: {declared}",
            png_path.display()
        );
    }

    let episodes_csv = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
    assert_eq!(
        episodes_csv.lines().next(),
        Some(
            "episode,task,success,method,predicted_failure,first_alarm_step,failure_step,firing_relationship,annotated_relationship,mode,perturbation,distractors"
        )
    );
    assert_eq!(episodes_csv.lines().count(), 1 + 7 * 4);
    check_steps_csv(&out.join("steps.csv"), &eval);
    let from_metrics = read_metrics_csv(&out.join("metrics.csv")).unwrap();
    let recomputed = recompute_from_episodes_csv(&out.join("episodes.csv")).unwrap();
    // Seven methods on pickplace, and their Overall rows.
    assert_eq!(from_metrics.len(), 14);
    assert_eq!(recomputed.len(), from_metrics.len());
    for (a, b) in from_metrics.iter().zip(&recomputed) {
        assert_eq!((&a.0, &a.1), (&b.0, &b.1));
        assert!(
            (a.2.is_nan() && b.2.is_nan()) || (a.2 - b.2).abs() < 1e-12,
            "{a:?} vs {b:?}"
        );
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("| Method | pickplace Acc. | pickplace TPR | pickplace FPR | Overall Acc.")
    );
    for name in [
        GATE,
        DETECTOR_CALIBRATION,
        WITH_PERSISTENCE,
        NO_EVIDENCE,
        WEIGHT,
        THETA_IMP_ZERO,
        NO_REGRESSION,
    ] {
        assert!(md.contains(&format!("| {name} |")), "{name} row missing");
    }
    assert!(md.contains("## Subsets of the rollouts"));
    assert!(md.contains("Not measured: no fresh demonstrations"));
    assert!(md.contains("![") && md.contains("delay_pickplace.svg"));
    assert!(md.contains("PNG"));
}

/// `steps.csv` has every rollout step of every relationship, and the detector's alarm is its
/// first step with a `fired` row, at the relationship episodes.csv names.
fn check_steps_csv(path: &Path, eval: &rafail_eval::TaskEval) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("task,episode,step,relationship,observed,progress,importance,score,threshold,fired")
    );
    let rows: Vec<Vec<String>> = lines.map(split_csv).collect();
    let r = eval.relationships.len();
    let steps: usize = eval.episodes.iter().map(|t| t.length).sum();
    assert_eq!(rows.len(), steps * r);
    let gate = &eval.methods[0];
    for (truth, verdict) in eval.episodes.iter().zip(&gate.verdicts) {
        let episode = truth.episode.to_string();
        let mine: Vec<&Vec<String>> = rows.iter().filter(|row| row[1] == episode).collect();
        assert_eq!(mine.len(), truth.length * r);
        for row in &mine {
            assert_eq!(row.len(), 10, "{row:?}");
            let score: f32 = row[7].parse().unwrap();
            assert!(score.is_finite() && score >= 0.0, "{row:?}");
        }
        let first_fired = mine.iter().find(|row| row[9] == "true");
        assert_eq!(
            first_fired.map(|row| row[2].parse::<usize>().unwrap()),
            verdict.first_alarm_step,
            "episode {episode}"
        );
        let fired_name = verdict
            .firing_relationship
            .map(|k| eval.relationships[k].as_str());
        if let (Some(row), Some(name)) = (first_fired, fired_name) {
            // Several relationships can fire on the alarm step; the named one is among them.
            assert!(
                mine.iter()
                    .any(|x| x[2] == row[2] && x[3] == name && x[9] == "true"),
                "episode {episode}: {name} did not fire at step {}",
                row[2]
            );
        }
    }
}

#[test]
fn a_cross_fitted_bundle_recalibrates_from_held_out_records_only() {
    let mut bundle = calibrated_bundle();
    let demos = demos();
    let split = split_calibration(&demos);
    let replays = replay_calibration(task(), &bundle, &split, &mut |_, _| {}).unwrap();
    // Given records are used as they are (no replay): the same records, the same result.
    let given = CalibrationData {
        heldout: Some(&replays),
        ..split
    };
    let from_records = calibration_records(task(), &bundle, &given, &mut |_, _| {}).unwrap();
    assert_eq!(from_records, replays);
    // A cross-fitted bundle's scorers trained on every demonstration: replaying is refused.
    bundle.calibration.method = CROSS_FIT;
    let err = calibration_records(task(), &bundle, &split, &mut |_, _| {}).unwrap_err();
    assert!(err.contains("cross-fitted"), "{err}");
    assert!(calibration_records(task(), &bundle, &given, &mut |_, _| {}).is_ok());
    // Records of the wrong count or width are errors.
    let short = CalibrationData {
        heldout: Some(&replays[..2]),
        ..split
    };
    let err = calibration_records(task(), &bundle, &short, &mut |_, _| {}).unwrap_err();
    assert!(
        err.contains("2 held-out calibration records for 3"),
        "{err}"
    );
    let mut narrow = replays.clone();
    narrow[1][0].score.pop();
    let bad = CalibrationData {
        heldout: Some(&narrow),
        ..split
    };
    let err = calibration_records(task(), &bundle, &bad, &mut |_, _| {}).unwrap_err();
    assert!(err.contains("calibration episode 1"), "{err}");
}

/// The compiled pickplace table with another `detection.calibration`.
fn with_calibration(rule: CalibrationRule) -> &'static TaskTable {
    Box::leak(Box::new(TaskTable {
        detection: Detection {
            calibration: rule,
            combine: Combine::Max,
            ..task().detection
        },
        ..*task()
    }))
}

#[test]
fn each_calibration_rule_has_its_row_calibrated_by_trainings_code() {
    let (demos, rollouts) = (demos(), rollouts());
    for (rule, other_row) in [
        (CalibrationRule::Relationship, DETECTOR_CALIBRATION),
        (CalibrationRule::Detector, RELATIONSHIP_CALIBRATION),
    ] {
        let task = with_calibration(rule);
        let bundle = calibrated_bundle_for(task);
        let cal = with_records(&demos);
        let eval = evaluate(task, &bundle, &rollouts, Some(cal), &mut |_, _| {}).unwrap();
        assert_eq!(eval.calibration_rule, rule.as_str());
        assert_eq!(eval.methods[0].name, GATE);
        assert_eq!(eval.methods[1].name, other_row);
        // The bundle's own rule reproduces its thresholds exactly.
        assert_eq!(eval.gate_threshold_deviation, Some(0.0), "{rule:?}");
        let (replays, scales) = (demo_replays(), stand_in_scales());
        let other = match rule {
            CalibrationRule::Relationship => CalibrationRule::Detector,
            CalibrationRule::Detector => CalibrationRule::Relationship,
        };
        let detector = Rule::detector(task);
        let want = calibrate(other, detector, replays, scales, ALPHA).unwrap();
        assert_ne!(
            want.thresholds, bundle.thresholds,
            "{rule:?}: the rules agree"
        );
        let verdicts: Vec<_> = records_of(&eval)
            .iter()
            .map(|s| latch(detector, &want.thresholds, want.progress_threshold, s))
            .collect();
        assert_eq!(eval.methods[1].verdicts, verdicts);
        let shown = rafail_eval::method::float_list(&want.thresholds);
        assert!(
            eval.methods[1]
                .hyperparameters
                .contains(&("thresholds".to_string(), shown)),
            "{:?}",
            eval.methods[1].hyperparameters
        );
        // The ablations calibrate under the bundle's rule.
        let weight = eval.methods.iter().find(|m| m.name == WEIGHT).unwrap();
        let weight_rule = Rule {
            mode: firmware_like_runtime::tables::GateMode::Weight,
            ..detector
        };
        let t = calibrate(rule, weight_rule, replays, scales, ALPHA).unwrap();
        let shown = rafail_eval::method::float_list(&t.thresholds);
        assert!(
            weight
                .hyperparameters
                .contains(&("thresholds".to_string(), shown))
        );
        assert!(
            weight
                .hyperparameters
                .contains(&("calibration rule".to_string(), rule.as_str().to_string()))
        );

        // Without the scales the detector-level thresholds cannot be computed: those rows are
        // left out and the report says so.
        let bare = CalibrationData {
            scales: None,
            fold_scales: None,
            ..cal
        };
        let eval = evaluate(task, &bundle, &rollouts, Some(bare), &mut |_, _| {}).unwrap();
        let names: Vec<&str> = eval.methods.iter().map(|m| m.name.as_str()).collect();
        match rule {
            CalibrationRule::Relationship => {
                assert!(!names.contains(&DETECTOR_CALIBRATION) && names.contains(&WEIGHT));
            }
            CalibrationRule::Detector => {
                assert_eq!(names, [GATE, RELATIONSHIP_CALIBRATION]);
                assert!(eval.alpha_sweep.is_empty());
            }
        }
        assert!(
            eval.notes.iter().any(|n| n.contains("scales c_k")),
            "{:?}",
            eval.notes
        );
    }
}

#[test]
fn a_summed_detector_is_replayed_exactly_and_keeps_its_ablations() {
    let (demos, rollouts) = (demos(), rollouts());
    let task = summed(GateMode::Weight, 1);
    let bundle = calibrated_bundle_for(task);
    let eval = evaluate(
        task,
        &bundle,
        &rollouts,
        Some(with_records(&demos)),
        &mut |_, _| {},
    )
    .unwrap();
    assert!(eval.gate_recomputation_mismatches.is_empty());
    assert_eq!(eval.gate_threshold_deviation, Some(0.0));
    let names: Vec<&str> = eval.methods.iter().map(|m| m.name.as_str()).collect();
    assert_eq!(
        names,
        [
            WEIGHT,
            "RAFAIL (weight, relationship calibration)",
            "RAFAIL (weight, persistence 3)",
            "RAFAIL (weight, per-tick score)",
            GATE,
            THETA_IMP_ZERO,
            "RAFAIL (weight, max over relationships)",
            "RAFAIL (weight, progress regression)",
        ]
    );
    // The maximum row is the same rule with each relationship on its own, calibrated by
    // training's code under the detector rule; the relationship rule's row cannot sum.
    let (replays, scales) = (demo_replays(), stand_in_scales());
    let detector = Rule::detector(task);
    for (row, rule, calibration) in [
        (
            6,
            Rule {
                combine: Combine::Max,
                ..detector
            },
            CalibrationRule::Detector,
        ),
        (
            1,
            Rule {
                combine: Combine::Max,
                ..detector
            },
            CalibrationRule::Relationship,
        ),
        (
            4,
            Rule {
                mode: GateMode::Gate,
                ..detector
            },
            CalibrationRule::Detector,
        ),
    ] {
        let c = calibrate(calibration, rule, replays, scales, ALPHA).unwrap();
        let verdicts: Vec<_> = records_of(&eval)
            .iter()
            .map(|s| latch(rule, &c.thresholds, c.progress_threshold, s))
            .collect();
        assert_eq!(eval.methods[row].verdicts, verdicts, "{}", names[row]);
    }
    assert!(
        eval.methods[0]
            .hyperparameters
            .iter()
            .any(|(k, v)| k == "combine" && v.starts_with("sum")),
        "{:?}",
        eval.methods[0].hyperparameters
    );
}

/// The label comparison: fresh demonstrations first, the rollouts' modes, then all rollouts,
/// whose counts are recomputed here from the replay records and the store's labels.
fn check_label_errors(eval: &rafail_eval::TaskEval, fresh: &Path) {
    let groups: Vec<(&str, usize)> = eval
        .label_errors
        .iter()
        .map(|g| (g.group.as_str(), g.episodes))
        .collect();
    let fresh_store = EpisodeStore::open_for_task(fresh, task()).unwrap();
    assert_eq!(
        groups.first(),
        Some(&("fresh demonstrations", fresh_store.len()))
    );
    assert_eq!(groups.last(), Some(&("rollouts: all", eval.episodes.len())));
    let all = eval.label_errors.last().unwrap();
    let store = EpisodeStore::open_for_task(&rollouts(), task()).unwrap();
    let theta = task().detection.theta_imp;
    let r = task().relationships.len();
    let (mut steps, mut agree, mut important, mut gated_out) =
        (0, vec![0; r], vec![0; r], vec![0; r]);
    for (e, records) in records_of(eval).iter().enumerate() {
        let episode = load_episode(task(), &store, e).unwrap();
        let truth = episode.true_importance.unwrap();
        steps += records.len();
        for (f, step) in records.iter().enumerate() {
            for k in 0..r {
                let (used, wanted) = (step.importance[k] > theta, truth[f * r + k] > theta);
                agree[k] += usize::from(used == wanted);
                important[k] += usize::from(wanted);
                gated_out[k] += usize::from(wanted && !used);
            }
        }
    }
    assert_eq!(all.steps, steps);
    for k in 0..r {
        let t = &all.relationships[k];
        assert_eq!(
            (t.agree, t.important, t.gated_out),
            (agree[k], important[k], gated_out[k])
        );
    }
    assert!(all.progress_mae().is_finite() && all.progress_mae() < 1.0);
}

#[test]
fn fresh_demonstrations_and_the_untrained_encoder() {
    let bundle = calibrated_bundle();
    // The untrained variant stands in as the same networks with thresholds a quarter of the
    // bundle's: its alarms come earlier, so its row differs from the detector's.
    let mut variant = bundle.clone();
    variant.thresholds.iter_mut().for_each(|t| *t *= 0.25);
    let (demos, rollouts, fresh) = (demos(), rollouts(), fresh_demos());
    let cal = with_records(&demos);
    let extras = Extras {
        fresh_demos: Some(&fresh),
        untrained_encoder: Some((&variant, cal)),
    };
    let mut progress = Vec::new();
    let eval = evaluate_with(
        task(),
        &bundle,
        &rollouts,
        Some(cal),
        extras,
        &mut |d, t| progress.push((d, t)),
    )
    .unwrap();
    // Calibration records given: 4 rollouts through both bundles, 3 fresh demonstrations.
    assert_eq!(progress.last(), Some(&(11, 11)));

    // The untrained encoder's row is its own detector's latched alarm with its thresholds (the
    // same scores as the bundle's here).
    let row = eval
        .methods
        .iter()
        .find(|m| m.name == UNTRAINED_ENCODER)
        .unwrap();
    let detector = Rule::detector(task());
    let want: Vec<_> = records_of(&eval)
        .iter()
        .map(|s| latch(detector, &variant.thresholds, variant.progress_threshold, s))
        .collect();
    assert_eq!(row.verdicts, want);
    assert_ne!(
        row.verdicts, eval.methods[0].verdicts,
        "a vacuous comparison"
    );
    // Its thresholds are not its held-out records' calibration, and the row says by how much.
    let deviation = row
        .hyperparameters
        .iter()
        .find(|(k, _)| k == "threshold deviation from its held-out records")
        .map(|(_, v)| v.as_str());
    assert_eq!(deviation, Some("3.000e0 (relative)"));

    // Coverage: the bundle's rule with its thresholds, then the other rule's.
    let fresh_store = EpisodeStore::open_for_task(&fresh, task()).unwrap();
    assert_eq!(fresh_store.len(), 3);
    assert_eq!(eval.coverage.len(), 2);
    let (own, other) = (&eval.coverage[0], &eval.coverage[1]);
    assert_eq!((own.rule.as_str(), own.deployed), ("relationship", true));
    assert_eq!((other.rule.as_str(), other.deployed), ("detector", false));
    assert_eq!(other.method, DETECTOR_CALIBRATION);
    let other_thresholds = calibrate(
        CalibrationRule::Detector,
        detector,
        demo_replays(),
        stand_in_scales(),
        ALPHA,
    )
    .unwrap();
    let (mut own_alarms, mut other_alarms) = (0, 0);
    for e in 0..fresh_store.len() {
        let episode = load_episode(task(), &fresh_store, e).unwrap();
        let steps = replay(task(), &bundle, &episode, None).unwrap();
        own_alarms += usize::from(detector_verdict(&steps).predicted_failure);
        other_alarms += usize::from(
            latch(
                Rule::detector(task()),
                &other_thresholds.thresholds,
                other_thresholds.progress_threshold,
                &steps,
            )
            .predicted_failure,
        );
    }
    assert_eq!((own.false_alarms, own.demos), (own_alarms, 3));
    assert_eq!((other.false_alarms, other.demos), (other_alarms, 3));
    let (lo, hi) = clopper_pearson(own_alarms, 3, 0.95).unwrap();
    assert_eq!(own.interval, [lo, hi]);
    // Relationship rule: the union bound R x alpha; detector rule: alpha. With the progress
    // regression each rule gets alpha / 2; with 3 demonstrations both quantiles clamp to the
    // largest statistic (1/4 each), and the achieved alpha is their sum.
    assert!(task().detection.progress_regression, "the fixture's rule");
    let r = task().relationships.len() as f64;
    assert!((f64::from(own.achieved_alpha) - 0.5).abs() < 1e-6);
    assert!((own.claimed_bound - (r * 0.5).min(1.0)).abs() < 1e-6);
    assert!((f64::from(other.achieved_alpha) - 0.5).abs() < 1e-6);
    assert!((other.claimed_bound - 0.5).abs() < 1e-6);

    check_label_errors(&eval, &fresh);

    let out = stores().join("report-extras");
    let _ = std::fs::remove_dir_all(&out);
    let written = write_report(&out, std::slice::from_ref(&eval)).unwrap();
    assert!(written.contains(&out.join("coverage.csv")));
    let labels = std::fs::read_to_string(out.join("labels.csv")).unwrap();
    let r = task().relationships.len();
    assert_eq!(labels.lines().count(), 1 + eval.label_errors.len() * r);
    assert!(labels.starts_with(rafail_eval::report::LABELS_HEADER));
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains(&format!("| {UNTRAINED_ENCODER} |")));
    assert!(md.contains("## Importance and progress against the ground truth"));
    assert!(md.contains(
        "| pickplace | detector | RAFAIL (gate, detector calibration) (recalibrated) | "
    ));

    // A fresh-demonstration store the bundle trained on, or a variant trained on other
    // demonstrations, is refused.
    let own_demos = Extras {
        fresh_demos: Some(&demos),
        ..Extras::default()
    };
    let err = evaluate_with(task(), &bundle, &rollouts, None, own_demos, &mut |_, _| {})
        .err()
        .unwrap();
    assert!(err.contains("calibrated on this very store"), "{err}");
    let mut stranger = variant.clone();
    stranger.calibration.data_hash ^= 1;
    let other_data = Extras {
        untrained_encoder: Some((&stranger, cal)),
        ..Extras::default()
    };
    let err = evaluate_with(task(), &bundle, &rollouts, None, other_data, &mut |_, _| {})
        .err()
        .unwrap();
    assert!(err.contains("trained on other demonstrations"), "{err}");
}
