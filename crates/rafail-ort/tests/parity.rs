//! onnxruntime running the exported models equals the native runtime, for every compiled task,
//! on pair clouds recorded from simulated episodes:
//!
//! - encoder latents: max abs error at most 1e-4 (on at least 100 clouds per task);
//! - RND scores: relative error at most 1e-4 (on the detector's own latents, through
//!   `Detector::evaluate_with`);
//! - estimator outputs: max abs error at most 1e-4;
//! - the per-tick decisions (fired relationships, latched alarm) are identical.
//!
//! Measured errors are printed. Needs onnxruntime's shared library (`bash
//! scripts/setup-onnxruntime.sh`); without it the test says so and passes, unless
//! `RAFAIL_REQUIRE_ORT` is set (CI sets it), then it fails.

use std::io::Write;

use firmware_like_runtime::SimdLevel;
use firmware_like_runtime::bundle::{Bundle, Shapes};
use firmware_like_runtime::tables::{Detection, TaskTable};
use rafail_data::EpisodeStore;
use rafail_ort::{OrtNetworks, OrtOptions, library_available, library_path};
use rafail_train::data::{EpisodeData, load_episode};
use rafail_train::replay::{GivenLabels, StepRecord, replay, replay_with};

const LATENT_TOLERANCE: f32 = 1e-4;
const SCORE_RELATIVE_TOLERANCE: f32 = 1e-4;
const ESTIMATE_TOLERANCE: f32 = 1e-4;

fn ort_or_skip() -> bool {
    if library_available() {
        return true;
    }
    let why = format!("no onnxruntime library at {}", library_path(None).display());
    assert!(
        std::env::var_os("RAFAIL_REQUIRE_ORT").is_none(),
        "RAFAIL_REQUIRE_ORT is set but {why}; run `{}`",
        rafail_ort::SETUP
    );
    // Straight to stderr: the harness captures `eprintln!`, and the skip must show.
    let _ = writeln!(
        std::io::stderr(),
        "skipping the onnxruntime parity test: {why}; run `{}`",
        rafail_ort::SETUP
    );
    false
}

fn recorded_episode(task: &'static firmware_like_runtime::tables::TaskTable) -> EpisodeData {
    let dir = std::env::temp_dir().join(format!("rafail-ort-{}-{}", task.name, std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    rafail_sim::generate::generate(
        task,
        &rafail_sim::scenario::Scenario::default(),
        rafail_sim::generate::Counts {
            demos: 1,
            rollouts: 0,
            fresh_demos: 0,
        },
        21,
        &dir,
        &|| {},
    )
    .unwrap();
    let store = EpisodeStore::open_for_task(&dir.join("demos.zarr"), task).unwrap();
    let episode = load_episode(task, &store, 0).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    episode
}

/// Native latents of every observed pair cloud of `episode` (the engine at the detector's
/// instruction set).
fn native_latents(
    task: &'static firmware_like_runtime::tables::TaskTable,
    bundle: &Bundle,
    episode: &EpisodeData,
) -> Vec<(Vec<[f32; 5]>, Vec<f32>)> {
    let shapes = Shapes::of(task);
    rafail::with_task!(task.name, t => {
        let mut encoder = t::Encoder::boxed(shapes.encoder_layout().unwrap(), shapes.knn_k as usize).unwrap();
        encoder.set_weights(&bundle.encoder).unwrap();
        encoder.set_simd_level(SimdLevel::detect());
        let mut out = Vec::new();
        for frame in 0..episode.frames {
            for k in 0..episode.relationships {
                if !episode.is_observed(frame, k) {
                    continue;
                }
                let cloud: Vec<[f32; 5]> = episode
                    .cloud(frame, k)
                    .chunks_exact(5)
                    .map(|c| c.try_into().unwrap())
                    .collect();
                encoder.cloud_mut().copy_from_slice(&cloud);
                let z = encoder.forward().to_vec();
                out.push((cloud, z));
            }
        }
        out
    }, _ => panic!("task {} not compiled", task.name))
}

/// Per step: which relationships fired, and the latched alarm (step, relationship).
type Decisions = Vec<(Vec<bool>, Option<(u64, u8)>)>;

fn decisions(steps: &[StepRecord]) -> Decisions {
    steps.iter().map(|s| (s.fired.clone(), s.alarm)).collect()
}

#[test]
fn onnxruntime_equals_the_native_runtime() {
    if !ort_or_skip() {
        return;
    }
    for task in rafail::TASKS.iter().copied() {
        // Each tick's own score: the thresholds below sit in a gap between per-tick scores, a
        // margin a moving average would not keep (same spec hash, so the bundles load).
        let task: &'static TaskTable = Box::leak(Box::new(TaskTable {
            detection: Detection {
                evidence_ticks: 1,
                ..task.detection
            },
            ..*task
        }));
        let episode = recorded_episode(task);
        let mut bundle = Bundle::random(task, 17);
        let mut networks = OrtNetworks::from_bundle(task, &bundle, &OrtOptions::default())
            .unwrap_or_else(|e| panic!("{}: {e}", task.name));
        // 1. Encoder latents.
        let recorded = native_latents(task, &bundle, &episode);
        assert!(
            recorded.len() >= 100,
            "{}: only {} clouds",
            task.name,
            recorded.len()
        );
        let mut worst_latent = 0.0_f32;
        let mut latent = vec![0.0_f32; task.budget.latent_dim];
        for (cloud, native) in &recorded {
            networks.encode_cloud(cloud, &mut latent).unwrap();
            for (a, b) in latent.iter().zip(native) {
                worst_latent = worst_latent.max((a - b).abs());
            }
        }
        // 2. Scores and decisions with the store's labels as the policy's, thresholds at the
        // median native score so that relationships both fire and stay quiet.
        let (progress, importance) = (
            episode.true_progress.clone().unwrap(),
            episode.true_importance.clone().unwrap(),
        );
        let labels = GivenLabels {
            progress: &progress,
            importance: &importance,
        };
        let native = replay(task, &bundle, &episode, Some(labels)).unwrap();
        for k in 0..episode.relationships {
            let mut scores: Vec<f32> = native
                .iter()
                .filter(|s| s.observed[k])
                .map(|s| s.score[k])
                .collect();
            scores.sort_by(f32::total_cmp);
            // The middle of the widest gap between neighbouring scores in the middle half: no
            // score lies within rounding distance of the threshold.
            let n = scores.len();
            if let Some(i) = (n / 4..(3 * n / 4).min(n.saturating_sub(1))).max_by(|&a, &b| {
                (scores[a + 1] - scores[a]).total_cmp(&(scores[b + 1] - scores[b]))
            }) {
                bundle.thresholds[k] = (0.5 * (scores[i] + scores[i + 1])).max(f32::MIN_POSITIVE);
            }
        }
        let native = replay(task, &bundle, &episode, Some(labels)).unwrap();
        let onnx = replay_with(task, &bundle, &episode, Some(labels), &mut networks).unwrap();
        let mut worst_score = 0.0_f32;
        let mut fired = 0;
        for (n, o) in native.iter().zip(&onnx) {
            assert_eq!(n.observed, o.observed);
            for k in 0..episode.relationships {
                if n.observed[k] {
                    let rel = (n.score[k] - o.score[k]).abs() / n.score[k].abs().max(1e-12);
                    worst_score = worst_score.max(rel);
                }
            }
            fired += n.fired.iter().filter(|&&f| f).count();
        }
        assert!(
            fired > 0,
            "{}: no relationship fired: the decision check would be vacuous",
            task.name
        );
        assert_eq!(
            decisions(&native),
            decisions(&onnx),
            "{}: decisions differ",
            task.name
        );

        // 3. The estimator (no labels given).
        let native = replay(task, &bundle, &episode, None).unwrap();
        let onnx = replay_with(task, &bundle, &episode, None, &mut networks).unwrap();
        let mut worst_estimate = 0.0_f32;
        for (n, o) in native.iter().zip(&onnx) {
            worst_estimate = worst_estimate.max((n.progress - o.progress).abs());
            for (a, b) in n.importance.iter().zip(&o.importance) {
                worst_estimate = worst_estimate.max((a - b).abs());
            }
        }
        assert_eq!(
            decisions(&native),
            decisions(&onnx),
            "{}: decisions differ (estimator)",
            task.name
        );

        println!(
            "{}: {} clouds, latent max abs error {worst_latent:.2e}; {} steps, score max relative \
             error {worst_score:.2e}, estimator max abs error {worst_estimate:.2e}, {fired} firings, \
             decisions identical",
            task.name,
            recorded.len(),
            native.len()
        );
        assert!(
            worst_latent <= LATENT_TOLERANCE,
            "{}: latent error {worst_latent}",
            task.name
        );
        assert!(
            worst_score <= SCORE_RELATIVE_TOLERANCE,
            "{}: score error {worst_score}",
            task.name
        );
        assert!(
            worst_estimate <= ESTIMATE_TOLERANCE,
            "{}: estimator error {worst_estimate}",
            task.name
        );
    }
}

#[test]
fn a_model_onnxruntime_cannot_load_names_its_file() {
    if !ort_or_skip() {
        return;
    }
    let task = rafail::TASKS[0];
    let bundle = Bundle::random(task, 1);
    let mut exported = rafail_exporter::export(task, &bundle).unwrap();
    exported.aux.truncate(exported.aux.len() / 2);
    let err = OrtNetworks::from_exported(task, &exported, &OrtOptions::default()).unwrap_err();
    let message = err.to_string();
    assert!(
        message.starts_with("aux.onnx: onnxruntime cannot load it"),
        "{message}"
    );
}
