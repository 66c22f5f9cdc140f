//! Efficacy: the trained detector sees a clear relationship anomaly and ignores a harmless
//! scene change, end to end on simulated data with a tiny training configuration.
//!
//! Five pickplace demonstrations (development seed 7) train the detector. The anomaly is a
//! rollout whose cylinder is released 10 cm beside the bowl (`wrong_place`, the only mode of
//! its scenario, index 0); the harmless rollout has distractors and nothing else (`harmless`,
//! no shift). The anomaly's statistic for the relationship it breaks (cylinder-bowl, the
//! store's annotation) must clear every calibration episode's maximum by [`MARGIN`], and the
//! detector must alarm on it; the harmless rollout must not alarm. A seeded random bundle,
//! calibrated the same way on its own replays of the demonstrations, must NOT separate the
//! anomaly (its ratio stays near 1): the margin is what training bought, not a property of any
//! network on this episode. Measured (this 2-core machine, test profile, another build on the
//! other core): cylinder-bowl ratio 3.6 trained, 1.0 random; harmless largest ratio 0.8.

use std::path::Path;
use std::time::Instant;

use firmware_like_runtime::bundle::Bundle;
use firmware_like_runtime::tables::TaskTable;
use rafail_data::EpisodeStore;
use rafail_sim::generate::{Counts, generate};
use rafail_sim::scenario::Scenario;
use rafail_train::conformal::{Temporal, episode_statistics};
use rafail_train::replay::{StepRecord, replay};
use rafail_train::{Preferences, TrainConfig, train};

/// The anomaly's statistic over the largest calibration maximum of its relationship, at least.
const MARGIN: f32 = 2.0;
/// The random bundle's ratio on the anomaly, at most: no separation worth the name.
const RANDOM_AT_MOST: f32 = 1.2;

fn task() -> &'static TaskTable {
    rafail::task("pickplace").unwrap()
}

/// `rafail demo --quick`'s training without the untrained-encoder variant (about a minute on one
/// free core).
fn tiny_config() -> TrainConfig {
    let mut config = TrainConfig::quick(0);
    config.variants.untrained_encoder = false;
    config
}

/// A scenario whose rollouts are all of one kind.
fn only(set: impl FnOnce(&mut rafail_sim::scenario::RolloutMix)) -> Scenario {
    let mut scenario = Scenario::default();
    let m = &mut scenario.rollouts;
    for w in [
        &mut m.harmless,
        &mut m.ood_placement,
        &mut m.off_centre_grasp,
        &mut m.early_release,
        &mut m.fast_transport,
        &mut m.wrong_place,
        &mut m.low_tilt,
        &mut m.tipping,
    ] {
        *w = 0.0;
    }
    set(m);
    scenario
}

/// Episode 0 of `store`, replayed through `bundle`.
fn replay_first(bundle: &Bundle, store: &EpisodeStore) -> Vec<StepRecord> {
    let episode = rafail_train::data::load_episode(task(), store, 0).unwrap();
    replay(task(), bundle, &episode, None).unwrap()
}

/// Per relationship, the detector rule's episode statistic (what calibration takes maxima of).
fn statistics(steps: &[StepRecord]) -> Vec<f32> {
    let d = &task().detection;
    (0..task().relationships.len())
        .map(|k| episode_statistics(d.gate_mode, d.theta_imp, Temporal::of(d), steps, k).0)
        .collect()
}

fn open(path: &Path) -> EpisodeStore {
    EpisodeStore::open_for_task(path, task()).unwrap()
}

#[test]
fn a_trained_detector_sees_a_misplaced_cylinder_and_not_a_distractor() {
    let started = Instant::now();
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("efficacy");
    let _ = std::fs::remove_dir_all(&dir);
    let counts = |demos, rollouts| Counts {
        demos,
        rollouts,
        fresh_demos: 0,
    };
    let wrong_place = only(|m| {
        m.wrong_place = 1.0;
        m.wrong_place_offset = [0.10, 0.10];
        m.distractor_prob = 0.0;
    });
    generate(
        task(),
        &wrong_place,
        counts(5, 1),
        7,
        &dir.join("a"),
        &|| {},
    )
    .unwrap();
    let harmless = only(|m| {
        m.harmless = 1.0;
        m.mild_shift = 0.0;
        m.distractor_prob = 1.0;
    });
    generate(task(), &harmless, counts(0, 1), 7, &dir.join("b"), &|| {}).unwrap();
    let demos = open(&dir.join("a/demos.zarr"));
    let anomaly = open(&dir.join("a/rollouts.zarr"));
    let distracted = open(&dir.join("b/rollouts.zarr"));
    let simulated = started.elapsed().as_secs_f64();

    // The episodes are what the test says they are.
    let labels = anomaly.labels(0).unwrap();
    assert!(!labels.success, "the misplaced cylinder must fail");
    let k = usize::try_from(labels.failure_relationship).unwrap();
    assert_eq!(task().relationships[k].name, "cylinder-bowl");
    assert!(distracted.labels(0).unwrap().success);
    let variation = distracted.variation(0).unwrap();
    assert_eq!(variation.mode.as_deref(), Some("harmless"));
    assert!(
        variation.distractors.is_some_and(|d| d > 0),
        "{variation:?}"
    );

    let trained = train(
        task(),
        &dir.join("a/demos.zarr"),
        Preferences::Oracle,
        &tiny_config(),
        &rafail_labelers::device("cpu").unwrap(),
        &mut |_, _| {},
    )
    .unwrap();
    let report = &trained.report;
    assert_eq!(report.calibration_episodes.len(), 5);
    let calibration_max: Vec<f32> = report
        .calibration
        .iter()
        .map(|c| c.episode_maxima.iter().copied().fold(0.0, f32::max))
        .collect();
    let trained_s = started.elapsed().as_secs_f64() - simulated;

    let steps = replay_first(&trained.bundle, &anomaly);
    let ratio = statistics(&steps)[k] / calibration_max[k];
    let alarm = steps.last().and_then(|s| s.alarm);
    let harmless_steps = replay_first(&trained.bundle, &distracted);
    let harmless_ratio: Vec<f32> = statistics(&harmless_steps)
        .iter()
        .zip(&calibration_max)
        .map(|(s, m)| s / m)
        .collect();

    // The blind detector: random weights, thresholds from its own replays of the same demos.
    let random = Bundle::random(task(), 3);
    let random_max = (0..demos.len())
        .map(|e| {
            let episode = rafail_train::data::load_episode(task(), &demos, e).unwrap();
            statistics(&replay(task(), &random, &episode, None).unwrap())[k]
        })
        .fold(0.0, f32::max);
    let random_ratio = statistics(&replay_first(&random, &anomaly))[k] / random_max;
    println!(
        "cylinder-bowl ratio {ratio:.2} (random bundle {random_ratio:.2}), alarm {alarm:?}; \
         harmless ratios {harmless_ratio:?}; simulated {simulated:.0} s, trained {trained_s:.0} \
         s, {:.0} s in all",
        started.elapsed().as_secs_f64()
    );

    assert!(
        ratio >= MARGIN,
        "the misplaced cylinder's cylinder-bowl statistic is only {ratio:.2} x the largest \
         calibration maximum (at least {MARGIN} expected): the detector is blind to it"
    );
    assert!(alarm.is_some(), "no alarm on the misplaced cylinder");
    assert!(
        harmless_steps.iter().all(|s| s.alarm.is_none()),
        "alarm on the harmless distractor rollout: ratios {harmless_ratio:?}"
    );
    assert!(
        random_ratio <= RANDOM_AT_MOST,
        "a random bundle separates the anomaly too ({random_ratio:.2}): the test cannot tell a \
         trained detector from a blind one"
    );
}
