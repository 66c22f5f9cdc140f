//! The harness on a tiny simulated store (3 demonstrations, 4 rollouts of pickplace) with a
//! seeded random bundle calibrated on the demonstrations: the refusals, the offline gate
//! recomputation against the detector's latch, and evaluate + write_report end to end.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use firmware_like_runtime::bundle::Bundle;
use firmware_like_runtime::tables::{Detection, TaskTable};
use rafail_data::EpisodeStore;
use rafail_eval::evaluate::{
    CROSS_FIT, CalibrationData, GATE, THETA_IMP_ZERO, WEIGHT, WITH_PERSISTENCE,
    calibration_records, evaluate, replay_calibration,
};
use rafail_eval::method::{Rule, detector_verdict, episode_maxima, latch, thresholds};
use rafail_eval::report::{read_metrics_csv, split_csv};
use rafail_eval::{recompute_from_episodes_csv, write_report};
use rafail_train::data::{load_episode, store_hash};
use rafail_train::replay::replay;

const DEMO_EPISODES: [usize; 3] = [0, 1, 2];
const ALPHA: f32 = 0.25;

fn task() -> &'static TaskTable {
    rafail::task("pickplace").expect("pickplace is compiled")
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

fn hash_of(path: &Path) -> u64 {
    store_hash(&EpisodeStore::open_for_task(path, task()).unwrap()).unwrap()
}

/// A random bundle whose thresholds are calibrated (detector rule, alpha 0.25) on the
/// demonstrations, as training would leave it.
fn calibrated_bundle() -> Bundle {
    let mut bundle = Bundle::random(task(), 3);
    bundle.calibration.data_hash = hash_of(&demos());
    bundle.calibration.alpha = ALPHA;
    let demos = demos();
    let cal = CalibrationData {
        demos: &demos,
        episodes: &DEMO_EPISODES,
        alpha: ALPHA,
        heldout: None,
    };
    let replays = replay_calibration(task(), &bundle, &cal, &mut |_, _| {}).unwrap();
    let r = task().relationships.len();
    let t = thresholds(&episode_maxima(Rule::detector(task()), r, &replays), ALPHA).unwrap();
    bundle.thresholds = t.thresholds;
    bundle.calibration.achieved_alpha = t.achieved_alpha;
    bundle.calibration.episodes = DEMO_EPISODES.len() as u32;
    bundle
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
    let cal = CalibrationData {
        demos: &demos,
        episodes: &DEMO_EPISODES,
        alpha: ALPHA,
        heldout: None,
    };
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

/// The compiled pickplace table with another `detection.persistence_ticks` (same hash, so its
/// bundles load).
fn with_persistence(ticks: u16) -> &'static TaskTable {
    Box::leak(Box::new(TaskTable {
        detection: Detection {
            persistence_ticks: ticks,
            ..task().detection
        },
        ..*task()
    }))
}

#[test]
fn offline_gate_recomputation_equals_the_detector_latch() {
    // The shipped spec's instantaneous rule, and the same with a persistence of 3 ticks.
    assert_eq!(task().detection.persistence_ticks, 1);
    recomputation_case(task());
    recomputation_case(with_persistence(3));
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
        for s in &steps {
            for (k, run) in run.iter_mut().enumerate() {
                let held = s.observed[k]
                    && rule
                        .decide(s.importance[k], s.score[k], bundle.thresholds[k])
                        .0;
                *run = if held { *run + 1 } else { 0 };
                assert_eq!(*run >= rule.persistence_ticks, s.fired[k]);
            }
        }
        let detector = detector_verdict(&steps);
        assert_eq!(latch(rule, &bundle.thresholds, &steps), detector);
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
    let cal = CalibrationData {
        demos: &demos,
        episodes: &DEMO_EPISODES,
        alpha: ALPHA,
        heldout: None,
    };
    let mut progress = Vec::new();
    let eval = evaluate(task(), &bundle, &rollouts, Some(cal), &mut |done, total| {
        progress.push((done, total));
    })
    .unwrap();
    assert_eq!(progress.last(), Some(&(7, 7)));
    let names: Vec<&str> = eval.methods.iter().map(|m| m.name.as_str()).collect();
    assert_eq!(names, [GATE, WITH_PERSISTENCE, WEIGHT, THETA_IMP_ZERO]);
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
            "episode,task,success,method,predicted_failure,first_alarm_step,failure_step,firing_relationship,annotated_relationship"
        )
    );
    assert_eq!(episodes_csv.lines().count(), 1 + 4 * 4);
    check_steps_csv(&out.join("steps.csv"), &eval);
    let from_metrics = read_metrics_csv(&out.join("metrics.csv")).unwrap();
    let recomputed = recompute_from_episodes_csv(&out.join("episodes.csv")).unwrap();
    // Four methods on pickplace, and their Overall rows.
    assert_eq!(from_metrics.len(), 8);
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
    for name in [GATE, WITH_PERSISTENCE, WEIGHT, THETA_IMP_ZERO] {
        assert!(md.contains(&format!("| {name} |")), "{name} row missing");
    }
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
    let split = CalibrationData {
        demos: &demos,
        episodes: &DEMO_EPISODES,
        alpha: ALPHA,
        heldout: None,
    };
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
