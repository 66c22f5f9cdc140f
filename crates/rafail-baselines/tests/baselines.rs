//! The baselines' pieces on hand-made data (CP band, PCA-kmeans, flow matching, RND), and a
//! quick fit + score end to end on a tiny simulated pickplace store with a seeded random bundle
//! whose estimator is trained on the store's ground-truth labels (so its progress varies as a
//! trained one does): well-formed rows, the same rows for the same seed, the progress of the
//! detector's replay, and the refusals.

use std::path::PathBuf;
use std::sync::OnceLock;

use burn::tensor::Device;
use firmware_like_runtime::bundle::{Bundle, Shapes};
use firmware_like_runtime::tables::{Detection, TaskTable};
use rafail_baselines::calibrate::{Band, first_alarm};
use rafail_baselines::scorers::{FlowBank, PcaKmeans, RndBank};
use rafail_baselines::{
    BaselineConfig, FlowConfig, Folds, GlobalRndConfig, HeldOutProgress, Method, PcaKmeansConfig,
    fit, score_store,
};
use rafail_data::EpisodeStore;
use rafail_train::data::{EpisodeData, load_episode, store_hash};
use rafail_train::fit::{EstimatorConfig, FrameLabels, train_estimator};
use rafail_train::replay::{StepRecord, replay};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

fn task() -> &'static TaskTable {
    rafail::task("pickplace").expect("pickplace is compiled")
}

#[test]
fn cp_band_matches_the_hand_computation() {
    // First part: [1, 2, 3] and [3, 2, 1]: mu = [2, 2, 2], s = [1, 0, 1]; the floor 0.5 x mean
    // s (2/3) = 1/3 lifts s(1) to 1/3.
    let heldout = vec![
        vec![1.0, 2.0, 3.0],
        vec![3.0, 2.0, 1.0],
        vec![2.0, 2.0, 2.0], // max (y - mu) / s = 0
        vec![4.0, 2.0, 2.0], // 2 / 1 = 2
        vec![2.0, 3.0, 2.0], // 1 / (1/3) = 3
    ];
    let band = Band::fit(&heldout, &[0, 1], &[2, 3, 4], 0.25, 0.5).unwrap();
    assert_eq!(band.mu, vec![2.0, 2.0, 2.0]);
    assert!((band.s[1] - 1.0 / 3.0).abs() < 1e-6, "{:?}", band.s);
    assert_eq!((band.s[0], band.s[2]), (1.0, 1.0));
    // n = 3, alpha = 0.25: rank ceil(4 * 0.75) = 3: h = the largest band score, 3.
    assert!((band.h.threshold - 3.0).abs() < 1e-5, "{:?}", band.h);
    assert_eq!(band.h.rank, 3);
    // threshold(t) = mu + h s = [5, 3, 5]; beyond the traces, the last step's values.
    assert!((band.threshold(1) - 3.0).abs() < 1e-5);
    assert!((band.threshold(0) - 5.0).abs() < 1e-5);
    assert!((band.threshold(9) - 5.0).abs() < 1e-5);
    assert_eq!(band.first_alarm(&[4.0, 3.5, 0.0]), Some(1));
    assert_eq!(band.first_alarm(&[4.9, 2.9, 4.9, 4.9]), None);
    assert_eq!(band.first_alarm(&[0.0, f32::NAN, 0.0, 5.5]), Some(3));
    // The fixed sign: a score below the mean never alarms, however wide the band.
    assert_eq!(band.first_alarm(&[-100.0, -100.0]), None);
    assert_eq!(first_alarm(&[1.0, 2.0], 1.5, 1), Some(1));
}

#[test]
fn pca_kmeans_scores_the_distance_to_the_nearest_centroid() {
    // Two clusters {(0,0), (0,2)} and {(10,0), (10,2)}: centroids (0,1) and (10,1). With both
    // components kept, PCA is a rotation about the mean, so distances are the original ones.
    let rows = vec![0.0, 0.0, 0.0, 2.0, 10.0, 0.0, 10.0, 2.0];
    let config = PcaKmeansConfig {
        components: 2,
        clusters: 2,
        min_frames_per_cluster: 1,
        runs: 4,
        max_iterations: 100,
    };
    let model = PcaKmeans::fit(&[rows], 2, &config).unwrap();
    assert_eq!(model.sizes, vec![(2, 2)]);
    let scores = model.score(0, &[3.0, 1.0, 10.0, 5.0, 0.0, 1.0], 2);
    let expected = [3.0, 4.0, 0.0];
    for (s, e) in scores.iter().zip(expected) {
        assert!((s - e).abs() < 1e-4, "{scores:?} vs {expected:?}");
    }
    // Fewer clusters than configured when there are few frames: 4 frames, 2 per cluster.
    let few = PcaKmeansConfig {
        clusters: 64,
        min_frames_per_cluster: 2,
        ..config
    };
    let model = PcaKmeans::fit(&[vec![0.0, 0.0, 0.0, 2.0, 10.0, 0.0, 10.0, 2.0]], 2, &few).unwrap();
    assert_eq!(model.sizes, vec![(2, 2)]);
}

fn gaussian_rows(n: usize, width: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let normal = Normal::new(0.0_f32, 1.0).unwrap();
    // Correlated columns: column c = base + 0.5 c (a shifted, stretched cloud).
    (0..n)
        .flat_map(|_| {
            let base: f32 = normal.sample(&mut rng);
            (0..width)
                .map(|c| base * (1.0 + c as f32 * 0.2) + 0.3 * normal.sample(&mut rng) + c as f32)
                .collect::<Vec<_>>()
        })
        .collect()
}

fn head_tail(curve: &[f32]) -> (f32, f32) {
    let k = (curve.len() / 5).max(1);
    let mean = |xs: &[f32]| xs.iter().sum::<f32>() / xs.len() as f32;
    (mean(&curve[..k]), mean(&curve[curve.len() - k..]))
}

#[test]
fn flow_matching_and_rnd_learn_and_score_outliers_higher() {
    let device = Device::flex();
    let width = 8;
    let train = gaussian_rows(400, width, 1);
    let flow_config = FlowConfig {
        widths: vec![64, 64],
        steps: 150,
        batch: 64,
        learning_rate: 2e-3,
        probes: 8,
    };
    let flow = FlowBank::fit(
        &device,
        &[train.clone(), train.clone()],
        width,
        &flow_config,
        1e-3,
        3,
    )
    .unwrap();
    let (first, last) = head_tail(&flow.curve);
    assert!(last < 0.8 * first, "flow-matching loss {first} -> {last}");
    let inliers = gaussian_rows(50, width, 2);
    let outliers: Vec<f32> = inliers.iter().map(|v| v + 6.0).collect();
    let mean = |xs: Vec<f32>| xs.iter().sum::<f32>() / xs.len() as f32;
    for (name, score) in [
        (
            "logpZO",
            FlowBank::logpzo as fn(&FlowBank, usize, &[f32], &Device) -> Vec<f32>,
        ),
        ("logpO", FlowBank::logpo),
    ] {
        let (a, b) = (
            mean(score(&flow, 0, &inliers, &device)),
            mean(score(&flow, 0, &outliers, &device)),
        );
        assert!(b > a, "{name}: outliers {b} not above inliers {a}");
    }
    // Deterministic probes: the same rows, the same logpO.
    assert_eq!(
        flow.logpo(1, &inliers, &device),
        flow.logpo(1, &inliers, &device)
    );

    let rnd_config = GlobalRndConfig {
        target_widths: vec![32],
        predictor_widths: vec![32, 32],
        output: 16,
        steps: 150,
        batch: 64,
        learning_rate: 2e-3,
        weight_decay: 1e-4,
    };
    let rnd = RndBank::fit(&device, &[train], width, &rnd_config, 1e-3, 3).unwrap();
    let (first, last) = head_tail(&rnd.curve);
    assert!(last < 0.8 * first, "RND loss {first} -> {last}");
    let (a, b) = (
        mean(rnd.score(0, &inliers, &device)),
        mean(rnd.score(0, &outliers, &device)),
    );
    assert!(b > a, "RND: outliers {b} not above inliers {a}");
}

/// Simulated stores and a bundle for them, made once per test binary.
struct Fixture {
    dir: PathBuf,
    bundle: Bundle,
}

fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("rafail-baselines-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        rafail_sim::generate::generate(
            task(),
            &rafail_sim::scenario::Scenario::default(),
            rafail_sim::generate::Counts {
                demos: 4,
                rollouts: 3,
                ..Default::default()
            },
            11,
            &dir,
            &|| {},
        )
        .expect("simulated stores");
        let store = EpisodeStore::open_for_task(&dir.join("demos.zarr"), task()).unwrap();
        let demos: Vec<EpisodeData> = (0..store.len())
            .map(|e| load_episode(task(), &store, e).unwrap())
            .collect();
        let labels: Vec<FrameLabels> = demos
            .iter()
            .map(|d| FrameLabels {
                progress: d.true_progress.clone().expect("simulated ground truth"),
                importance: d.true_importance.clone().expect("simulated ground truth"),
            })
            .collect();
        let shapes = Shapes::of(task());
        let config = EstimatorConfig {
            steps: 300,
            ..EstimatorConfig::default()
        };
        let (estimator, _) = train_estimator(
            &Device::flex(),
            &shapes,
            &demos,
            &labels,
            &config,
            1,
            &mut |_| {},
        )
        .unwrap();
        let mut bundle = Bundle::random(task(), 3);
        let aux = shapes.aux_layout().unwrap();
        let mut params = vec![0.0_f32; aux.total];
        params[aux.mean..aux.mean + aux.inputs].copy_from_slice(&estimator.mean);
        params[aux.std..aux.std + aux.inputs].copy_from_slice(&estimator.std);
        estimator.mlp.export_into(&aux.mlp, &mut params);
        bundle.estimator = params;
        bundle.calibration.data_hash = store_hash(&store).unwrap();
        Fixture { dir, bundle }
    })
}

const TRAINING: [usize; 4] = [0, 1, 2, 3];

fn folds() -> Vec<Vec<usize>> {
    vec![vec![0, 2], vec![1, 3]]
}

#[test]
fn quick_fit_and_score_give_well_formed_deterministic_rows() {
    let f = fixture();
    let folds = folds();
    // Three fits below: the Scene encoder (512-point clouds) gets a token budget here.
    let mut config = BaselineConfig::quick();
    config.scene.encoder.steps = 2;
    config.scene.encoder.anchors = 2;
    let demos = f.dir.join("demos.zarr");
    let rollouts = f.dir.join("rollouts.zarr");
    let split = Folds {
        training: &TRAINING,
        folds: &folds,
        held_out: None,
    };
    let mut stages = Vec::new();
    let fitted = fit(
        task(),
        &f.bundle,
        &demos,
        split,
        &config,
        &mut |stage, _, _| {
            if stages.last().is_none_or(|s| s != stage) {
                stages.push(stage.to_string());
            }
        },
    )
    .unwrap();
    println!("fit seconds: {:?}", fitted.seconds);
    assert!(stages.iter().any(|s| s == "scene encoder"), "{stages:?}");
    assert_eq!(fitted.calibration_episodes, vec![0, 2, 1, 3]);
    assert_eq!(fitted.rows.len(), Method::ALL.len());
    let (first, last) = (
        fitted.encoder_curve[0],
        *fitted.encoder_curve.last().unwrap(),
    );
    println!("scene encoder loss {first} -> {last}");
    for row in &fitted.rows {
        assert_eq!(row.heldout.len(), 4, "{}", row.method.name());
        assert!(row.threshold.threshold.is_finite());
        // Four held-out episodes at the task's alpha 0.1: clamped to the largest maximum,
        // alpha 1/5 achieved, as RAFAIL with the same folds.
        assert!(row.threshold.clamped);
        assert_eq!(row.threshold.achieved_alpha, 0.2);
        let banded = matches!(row.method, Method::LogpZO(_) | Method::LogpO(_));
        assert_eq!(row.band.is_some(), banded, "{}", row.method.name());
        for trace in &row.heldout {
            assert!(trace.iter().any(|v| v.is_finite()), "{}", row.method.name());
        }
    }

    let scored = score_store(task(), &fitted, &rollouts, &mut |_, _, _| {}).unwrap();
    println!("score seconds: {:?}", scored.seconds);
    let names: Vec<&str> = scored.methods.iter().map(|m| m.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "Scene",
            "RND (mean)",
            "RND (max)",
            "PCA-kmeans (mean)",
            "PCA-kmeans (max)",
            "logpZO (mean)",
            "logpZO (mean) + CP band",
            "logpZO (max)",
            "logpZO (max) + CP band",
            "logpO (mean)",
            "logpO (mean) + CP band",
            "logpO (max)",
            "logpO (max) + CP band",
        ]
    );
    let store = EpisodeStore::open_for_task(&rollouts, task()).unwrap();
    for m in &scored.methods {
        assert_eq!(m.verdicts.len(), store.len(), "{}", m.name);
        for (e, v) in m.verdicts.iter().enumerate() {
            assert_eq!(v.predicted_failure, v.first_alarm_step.is_some());
            assert!(v.firing_relationship.is_none());
            if let Some(step) = v.first_alarm_step {
                assert!(step < store.episode_range(e).len());
            }
        }
        for key in ["threshold", "alpha", "calibration episodes"] {
            assert!(
                m.hyperparameters.iter().any(|(k, _)| k == key),
                "{} lacks {key}",
                m.name
            );
        }
    }

    // The same seed gives the same thresholds and rows.
    let again = fit(task(), &f.bundle, &demos, split, &config, &mut |_, _, _| {}).unwrap();
    for (a, b) in fitted.rows.iter().zip(&again.rows) {
        assert_eq!(a.threshold, b.threshold, "{}", a.method.name());
        assert_eq!(a.heldout, b.heldout, "{}", a.method.name());
    }
    let rescored = score_store(task(), &again, &rollouts, &mut |_, _, _| {}).unwrap();
    assert_eq!(rescored.methods, scored.methods);

    // RAFAIL's held-out progress replaces the bundle estimator's on the calibration
    // demonstrations: the Scene row (the one conditioned on progress) is recalibrated on it,
    // the other rows are unchanged.
    let store_demos = EpisodeStore::open_for_task(&demos, task()).unwrap();
    let episodes: Vec<usize> = fitted.calibration_episodes.clone();
    let record = |progress: f32| StepRecord {
        tick_progress: None,
        progress,
        observed: Vec::new(),
        score: Vec::new(),
        importance: Vec::new(),
        fired: Vec::new(),
        alarm: None,
    };
    let traces: Vec<Vec<StepRecord>> = episodes
        .iter()
        .map(|&e| {
            let frames = store_demos.episode_range(e).len();
            (0..frames)
                .map(|t| record(t as f32 / frames as f32))
                .collect()
        })
        .collect();
    let fit_with = |traces: &[Vec<StepRecord>]| {
        let held_out = Folds {
            held_out: Some(HeldOutProgress {
                episodes: &episodes,
                traces,
            }),
            ..split
        };
        fit(
            task(),
            &f.bundle,
            &demos,
            held_out,
            &config,
            &mut |_, _, _| {},
        )
    };
    let ramp = fit_with(&traces).unwrap();
    assert!(ramp.held_out_progress && !fitted.held_out_progress);
    for (a, b) in fitted.rows.iter().zip(&ramp.rows) {
        if a.method == Method::Scene {
            assert_ne!(a.heldout, b.heldout, "Scene ignored the held-out progress");
        } else {
            assert_eq!(a.heldout, b.heldout, "{}", a.method.name());
        }
    }
    let short = vec![vec![record(0.0); 3]; episodes.len()];
    let err = fit_with(&short).unwrap_err();
    assert!(err.contains("frames but its trace 3 steps"), "{err}");

    // The whole observation cloud: moving only the background and distractor points (label
    // 255) changes the latents; relabelling every point does not (no label reaches them).
    let episode = load_episode(task(), &store_demos, 0).unwrap();
    let background = episode.raw_entities.iter().filter(|&&l| l == 255).count();
    assert!(
        background > episode.raw_entities.len() / 4,
        "the simulated frames hold background points ({background})"
    );
    let base = fitted.latents(task(), &episode).unwrap();
    let mut moved = episode.clone();
    for (p, &l) in moved.raw_points.iter_mut().zip(&episode.raw_entities) {
        if l == 255 {
            p[2] += 0.05;
        }
    }
    assert_ne!(
        fitted.latents(task(), &moved).unwrap(),
        base,
        "background ignored"
    );
    let mut relabelled = episode.clone();
    relabelled
        .raw_entities
        .iter_mut()
        .for_each(|l| *l = l.wrapping_add(7));
    assert_eq!(
        fitted.latents(task(), &relabelled).unwrap(),
        base,
        "labels leak"
    );

    // The band rows name their achieved alpha: 2 band-quantile traces reach only 1/3.
    for m in scored
        .methods
        .iter()
        .filter(|m| m.name.ends_with("+ CP band"))
    {
        let alpha = &m
            .hyperparameters
            .iter()
            .find(|(k, _)| k == "alpha")
            .unwrap()
            .1;
        assert!(
            alpha.starts_with("0.3333 achieved, NOT the target 0.1"),
            "{alpha}"
        );
    }

    // The demonstrations are not rollouts.
    let err = score_store(task(), &fitted, &demos, &mut |_, _, _| {}).unwrap_err();
    assert!(err.contains("demonstration store"), "{err}");
}

/// The estimator's progress is the detector's, step by step (to rounding).
fn assert_same_progress(progress: &[f32], records: &[StepRecord]) {
    assert_eq!(progress.len(), records.len());
    for (t, (a, r)) in progress.iter().zip(records).enumerate() {
        assert!(
            (a - r.progress).abs() < 1e-4,
            "step {t}: {a} vs detector {}",
            r.progress
        );
    }
}

#[test]
fn progress_is_the_detectors_and_wrong_inputs_are_refused() {
    let f = fixture();
    let demos = f.dir.join("demos.zarr");
    let store = EpisodeStore::open_for_task(&demos, task()).unwrap();
    let episode = load_episode(task(), &store, 1).unwrap();
    let estimator = rafail_baselines::progress::ProgressEstimator::of(task(), &f.bundle).unwrap();
    let mine = estimator.progress(&episode);
    let records = replay(task(), &f.bundle, &episode, None).unwrap();
    let spread =
        mine.iter().fold(0.0_f32, |a, &b| a.max(b)) - mine.iter().fold(1.0_f32, |a, &b| a.min(b));
    assert!(
        spread > 0.2,
        "the fixture's estimator progress barely moves ({spread})"
    );
    assert_same_progress(&mine, &records);
    // With detection.monotone_progress, the running maximum the detector conditions on.
    let monotone: &'static TaskTable = Box::leak(Box::new(TaskTable {
        detection: Detection {
            monotone_progress: true,
            ..task().detection
        },
        ..*task()
    }));
    let estimator = rafail_baselines::progress::ProgressEstimator::of(monotone, &f.bundle).unwrap();
    let high = estimator.progress(&episode);
    let records = replay(monotone, &f.bundle, &episode, None).unwrap();
    assert!(high.windows(2).all(|w| w[1] >= w[0]), "{high:?}");
    assert!(high.iter().zip(&mine).all(|(h, m)| h >= m));
    assert_ne!(
        high, mine,
        "the fixture's progress never goes back: nothing was tested"
    );
    assert_same_progress(&high, &records);

    let folds = folds();
    let config = BaselineConfig::quick();
    // The rollouts are not the bundle's demonstrations.
    let split = Folds {
        training: &TRAINING,
        folds: &folds,
        held_out: None,
    };
    let err = fit(
        task(),
        &f.bundle,
        &f.dir.join("rollouts.zarr"),
        split,
        &config,
        &mut |_, _, _| {},
    )
    .unwrap_err();
    assert!(err.contains("not the demonstrations"), "{err}");
    // A fold that leaves fewer than 2 training demonstrations.
    let bad = vec![vec![0, 1, 2], vec![3]];
    let split = Folds {
        training: &TRAINING,
        folds: &bad,
        held_out: None,
    };
    let err = fit(task(), &f.bundle, &demos, split, &config, &mut |_, _, _| {}).unwrap_err();
    assert!(err.contains("at least 2"), "{err}");
    // Another task's bundle.
    let other = Bundle::random(rafail::task("pouring").unwrap(), 1);
    let split = Folds {
        training: &TRAINING,
        folds: &folds,
        held_out: None,
    };
    let err = fit(task(), &other, &demos, split, &config, &mut |_, _, _| {}).unwrap_err();
    assert!(err.contains("pouring"), "{err}");
}

/// A tiny policy trained briefly on the fixture's demonstrations (its rows are well formed,
/// not meaningful).
fn tiny_policy(demos: &std::path::Path) -> rafail_policy::Policy {
    let config = rafail_policy::PolicyConfig::from_toml(
        "points = 32\nhorizon = 4\nexecute = 2\npoint_widths = [16]\nstate_widths = [8]\n\
         embedding = 16\nvelocity_widths = [32]\nbatch = 8\nsteps = 20\n",
    )
    .unwrap();
    let store = EpisodeStore::open_for_task(demos, task()).unwrap();
    let data = rafail_policy::Demonstrations::from_store(&store, &config).unwrap();
    rafail_policy::train(task().name, &data, &config, &Device::flex(), &mut |_| {})
        .unwrap()
        .0
}

#[test]
fn policy_rows_are_calibrated_like_the_baselines_and_deterministic() {
    use rafail_baselines::policy::{self, PolicyMethod};
    let f = fixture();
    let folds = folds();
    let demos = f.dir.join("demos.zarr");
    let rollouts = f.dir.join("rollouts.zarr");
    let policy = tiny_policy(&demos);
    let split = Folds {
        training: &TRAINING,
        folds: &folds,
        held_out: None,
    };
    let config = BaselineConfig::quick();
    let fit_with = |config: &BaselineConfig| {
        policy::fit(
            task(),
            &f.bundle,
            &policy,
            &demos,
            split,
            config,
            &mut |_, _, _| {},
        )
    };
    let fitted = fit_with(&config).unwrap();
    println!("policy fit seconds: {:?}", fitted.seconds);
    assert_eq!(fitted.calibration_episodes, vec![0, 2, 1, 3]);
    assert_eq!(fitted.samples, policy.config.act_samples);
    assert!(fitted.cell.iter().all(|c| c.is_finite() && *c > 0.0));
    let bits = (fitted.samples as f32).log2();
    for row in &fitted.rows {
        let name = row.method.name();
        assert_eq!(row.heldout.len(), 4, "{name}");
        // Four held-out episodes at alpha 0.1: the largest maximum, as every baseline row.
        assert!(
            row.threshold.threshold.is_finite() && row.threshold.clamped,
            "{name}"
        );
        assert_eq!(row.threshold.achieved_alpha, 0.2, "{name}");
        let banded = matches!(row.method, PolicyMethod::LogpZO | PolicyMethod::LogpO);
        assert_eq!(row.band.is_some(), banded, "{name}");
        for trace in &row.heldout {
            assert!(trace.iter().all(|v| v.is_finite()), "{name}");
            if row.method == PolicyMethod::Ace {
                assert!(trace.iter().all(|&v| (0.0..=bits + 1e-4).contains(&v)));
            }
        }
    }

    let scored =
        policy::score_store(task(), &fitted, &policy, &rollouts, &mut |_, _, _| {}).unwrap();
    let names: Vec<&str> = scored.methods.iter().map(|m| m.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "RND (policy)",
            "PCA-kmeans (policy)",
            "logpZO (policy)",
            "logpZO (policy) + CP band",
            "logpO (policy)",
            "logpO (policy) + CP band",
            "ACE",
            "FIPER",
        ]
    );
    let store = EpisodeStore::open_for_task(&rollouts, task()).unwrap();
    let row = |name: &str| scored.methods.iter().find(|m| m.name == name).unwrap();
    for m in &scored.methods {
        assert_eq!(m.verdicts.len(), store.len(), "{}", m.name);
        for (e, v) in m.verdicts.iter().enumerate() {
            assert_eq!(v.predicted_failure, v.first_alarm_step.is_some());
            assert!(v.firing_relationship.is_none());
            if let Some(step) = v.first_alarm_step {
                assert!(step < store.episode_range(e).len());
            }
        }
        for key in ["threshold", "alpha", "calibration episodes", "seed"] {
            assert!(
                m.hyperparameters.iter().any(|(k, _)| k == key),
                "{} lacks {key}",
                m.name
            );
        }
    }
    // FIPER alarms only where both of its parts do, and not before either.
    for ((fiper, rnd), ace) in row("FIPER")
        .verdicts
        .iter()
        .zip(&row("RND (policy)").verdicts)
        .zip(&row("ACE").verdicts)
    {
        if let Some(step) = fiper.first_alarm_step {
            assert!(rnd.first_alarm_step.is_some_and(|s| s <= step));
            assert!(ace.first_alarm_step.is_some_and(|s| s <= step));
        }
    }
    let in_sample = &row("ACE")
        .hyperparameters
        .iter()
        .find(|(k, _)| k == "scorer")
        .unwrap()
        .1;
    assert!(in_sample.contains("in-sample"), "{in_sample}");

    // The same inputs give the same thresholds and rows.
    let again = fit_with(&config).unwrap();
    for (a, b) in fitted.rows.iter().zip(&again.rows) {
        assert_eq!(a.heldout, b.heldout, "{}", a.method.name());
        assert_eq!(a.threshold, b.threshold, "{}", a.method.name());
    }
    let rescored =
        policy::score_store(task(), &again, &policy, &rollouts, &mut |_, _, _| {}).unwrap();
    assert_eq!(rescored.methods, scored.methods);

    // FIPER's window is a running sum of ACE before calibration; the other rows do not see it.
    // Fewer samples: at most log2 of their count.
    let mut windowed = config.clone();
    windowed.ace.window = 3;
    windowed.ace.samples = Some(4);
    let w = fit_with(&windowed).unwrap();
    assert_eq!(w.samples, 4);
    let ace = |fitted: &policy::PolicyFitted| {
        fitted
            .rows
            .iter()
            .find(|r| r.method == PolicyMethod::Ace)
            .unwrap()
            .heldout
            .clone()
    };
    for trace in ace(&w) {
        assert!(trace.iter().all(|&v| (0.0..=3.0 * 2.0 + 1e-4).contains(&v)));
    }
    let mut four = config.clone();
    four.ace.samples = Some(4);
    let unwindowed = fit_with(&four).unwrap();
    for (mut raw, summed) in ace(&unwindowed).into_iter().zip(ace(&w)) {
        rafail_baselines::ace::window_sum(&mut raw, 3);
        assert_eq!(raw, summed);
    }
    assert_eq!(
        unwindowed.rows[0].heldout, w.rows[0].heldout,
        "RND saw the window"
    );

    // Refusals: a policy of another task, a batch without entropy, the demonstrations.
    let mut one = config.clone();
    one.ace.samples = Some(1);
    assert!(fit_with(&one).unwrap_err().contains("ace.samples"));
    let err = policy::score_store(task(), &fitted, &policy, &demos, &mut |_, _, _| {}).unwrap_err();
    assert!(err.contains("demonstration store"), "{err}");
    let mut other = policy;
    other.task = "pouring".to_string();
    let err = policy::fit(
        task(),
        &f.bundle,
        &other,
        &demos,
        split,
        &config,
        &mut |_, _, _| {},
    )
    .unwrap_err();
    assert!(
        err.contains("a policy for task `pouring`, not `pickplace`"),
        "{err}"
    );
}
