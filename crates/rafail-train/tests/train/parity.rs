//! The bundle's native forward (runtime core) equals burn's forward on the same inputs:
//! encoder latents, RND scores and estimator outputs, max abs error at most 1e-4 (the issue's
//! tolerance; measured values are printed). BatchNorm statistics are made non-trivial by a few
//! training steps before the export, so folding is exercised.

use std::path::PathBuf;

use burn::tensor::{Device, Tensor, TensorData};
use firmware_like_runtime::bundle::{Calibration, Shapes};
use firmware_like_runtime::layout::aux_inputs;
use firmware_like_runtime::reference::NaiveEncoder;
use rafail_data::EpisodeStore;
use rafail_train::data::load_episode;
use rafail_train::encoder::{PairEncoder, floats};
use rafail_train::fit::{
    EncoderConfig, EstimatorConfig, FrameLabels, RndConfig, embed, train_encoder, train_estimator,
    train_rnds,
};
use rafail_train::pipeline::Networks;
use rafail_train::replay::{GivenLabels, replay};

const TOLERANCE: f32 = 1e-4;

fn demo_store(dir: &std::path::Path) -> PathBuf {
    let task = rafail::task("pickplace").unwrap();
    rafail_sim::generate::generate(
        task,
        &rafail_sim::scenario::Scenario::default(),
        rafail_sim::generate::Counts {
            demos: 2,
            rollouts: 0,
            fresh_demos: 0,
        },
        11,
        dir,
        &|| {},
    )
    .unwrap();
    dir.join("demos.zarr")
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn native_runtime_equals_burn_forward() {
    let task = rafail::task("pickplace").unwrap();
    let dir = std::env::temp_dir().join(format!("rafail-parity-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let store = EpisodeStore::open_for_task(&demo_store(&dir), task).unwrap();
    let demos: Vec<_> = (0..store.len())
        .map(|e| load_episode(task, &store, e).unwrap())
        .collect();
    let r = task.relationships.len();
    // Synthetic labels: linear progress, importance varying over the episode.
    let labels: Vec<FrameLabels> = demos
        .iter()
        .map(|d| FrameLabels {
            progress: (0..d.frames)
                .map(|t| t as f32 / (d.frames - 1) as f32)
                .collect(),
            importance: (0..d.frames * r)
                .map(|i| ((i * 7) % 10) as f32 / 10.0)
                .collect(),
        })
        .collect();
    let device = Device::flex();
    let shapes = Shapes::of(task);
    let quick = EncoderConfig {
        steps: 3,
        anchors: 2,
        ..EncoderConfig::default()
    };
    let (encoder, _) = train_encoder(
        &device,
        &shapes,
        &demos,
        &labels,
        0.25,
        &quick,
        1,
        &mut |_| {},
    )
    .unwrap();
    let latents: Vec<Vec<f32>> = demos.iter().map(|d| embed(&encoder, d, &device)).collect();
    let rnd_quick = RndConfig {
        steps: 5,
        ..RndConfig::default()
    };
    let (rnds, _) = train_rnds(
        &device,
        &shapes,
        &demos,
        &latents,
        &labels,
        &rnd_quick,
        2,
        &mut |_| {},
    )
    .unwrap();
    let est_quick = EstimatorConfig {
        steps: 5,
        ..EstimatorConfig::default()
    };
    let (estimator, _) = train_estimator(
        &device,
        &shapes,
        &demos,
        &labels,
        &est_quick,
        3,
        &mut |_| {},
    )
    .unwrap();
    let networks = Networks {
        encoder,
        rnds,
        estimator,
    };
    let calibration = Calibration {
        alpha: 0.1,
        achieved_alpha: 0.1,
        episodes: 0,
        method: 0,
        data_hash: 0,
    };
    let bundle = networks.bundle(task, vec![1.0; r], calibration);

    // BatchNorm was trained away from identity, so folding matters.
    let running_mean = floats(networks.encoder.edges[0].norm.running_mean.value());
    assert!(
        running_mean.iter().any(|m| m.abs() > 1e-3),
        "BatchNorm statistics still at init"
    );

    // 1. Encoder latents: burn vs the runtime's naive reference and its fast engine path.
    let naive = NaiveEncoder {
        layout: shapes.encoder_layout().unwrap(),
        k: shapes.knn_k as usize,
        weights: bundle.encoder.clone(),
    };
    let mut fast =
        rafail::pickplace::Encoder::boxed(shapes.encoder_layout().unwrap(), shapes.knn_k as usize)
            .unwrap();
    fast.set_weights(&bundle.encoder).unwrap();
    // The detector's instruction set, so that part 2 sees the detector's own latents.
    fast.set_simd_level(firmware_like_runtime::SimdLevel::detect());
    let (mut worst_naive, mut worst_fast, mut compared) = (0.0_f32, 0.0_f32, 0);
    let latent = shapes.latent_dim as usize;
    for (d, demo) in demos.iter().enumerate() {
        for t in (0..demo.frames).step_by(9) {
            for k in 0..r {
                if !demo.is_observed(t, k) {
                    continue;
                }
                let cloud: Vec<[f32; 5]> = demo
                    .cloud(t, k)
                    .chunks_exact(5)
                    .map(|c| c.try_into().unwrap())
                    .collect();
                let burn_z = &latents[d][(t * r + k) * latent..][..latent];
                // The naive reference is slow (full sorts, edge features): a subset.
                if t % 27 == 0 {
                    worst_naive = worst_naive.max(max_abs(burn_z, &naive.forward(&cloud)));
                }
                fast.cloud_mut().copy_from_slice(&cloud);
                worst_fast = worst_fast.max(max_abs(burn_z, fast.forward()));
                compared += 1;
            }
        }
    }
    println!(
        "encoder: {compared} clouds, max abs error burn vs naive {worst_naive:.2e}, vs engine {worst_fast:.2e}"
    );
    assert!(compared >= 20, "too few observed clouds ({compared})");
    assert!(worst_naive <= TOLERANCE && worst_fast <= TOLERANCE);

    // 2. RND scores with given labels, and 3. estimator outputs without them, through the
    // detector.
    let (mut worst_score_rel, mut worst_aux, mut scores) = (0.0_f32, 0.0_f32, 0);
    let d_in = aux_inputs(task.entities.len());
    for (d, demo) in demos.iter().enumerate() {
        let given = GivenLabels {
            progress: &labels[d].progress,
            importance: &labels[d].importance,
        };
        let steps = replay(task, &bundle, demo, Some(given)).unwrap();
        for (t, step) in steps.iter().enumerate() {
            for k in 0..r {
                if !step.observed[k] {
                    continue;
                }
                if t % 3 != 0 {
                    continue;
                }
                // The runtime's own latent, so that only the RND is compared (RND scores
                // amplify the encoder's 1e-5 differences where target and predictor agree).
                let cloud: Vec<[f32; 5]> = demo
                    .cloud(t, k)
                    .chunks_exact(5)
                    .map(|c| c.try_into().unwrap())
                    .collect();
                fast.cloud_mut().copy_from_slice(&cloud);
                let z = Tensor::<2>::from_data(
                    TensorData::new(fast.forward().to_vec(), [1, latent]),
                    &device,
                );
                let p = Tensor::<2>::from_data(
                    TensorData::new(vec![labels[d].progress[t]], [1, 1]),
                    &device,
                );
                let burn_score = floats(networks.rnds[k].score(z, p))[0];
                let rel = (burn_score - step.score[k]).abs() / burn_score.abs().max(1e-6);
                worst_score_rel = worst_score_rel.max(rel);
                scores += 1;
            }
        }
        let steps = replay(task, &bundle, demo, None).unwrap();
        let x = Tensor::<2>::from_data(
            TensorData::new(demo.features.clone(), [demo.frames, d_in]),
            &device,
        );
        let out = floats(networks.estimator.forward(x));
        for (t, step) in steps.iter().enumerate() {
            let mut native = step.importance.clone();
            native.push(step.progress);
            worst_aux = worst_aux.max(max_abs(&out[t * (r + 1)..(t + 1) * (r + 1)], &native));
        }
    }
    println!(
        "rnd: {scores} scores, max relative error {worst_score_rel:.2e}; estimator max abs error {worst_aux:.2e}"
    );
    assert!(scores >= 20);
    assert!(
        worst_score_rel <= TOLERANCE,
        "RND relative error {worst_score_rel}"
    );
    assert!(worst_aux <= TOLERANCE, "estimator error {worst_aux}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn fresh_encoder_exports_the_runtime_layout() {
    let task = rafail::task("pouring").unwrap();
    let shapes = Shapes::of(task);
    let encoder = PairEncoder::new(&shapes, &Device::flex());
    let layout = shapes.encoder_layout().unwrap();
    assert_eq!(encoder.export(&layout).len(), layout.total);
}
