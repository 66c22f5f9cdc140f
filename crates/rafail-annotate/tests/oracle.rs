//! The oracle annotator on small stores: labels equal to the recomputed ground truth, failed
//! episodes skipped, byte-identical files per seed, noise rates, and the refusals.

mod common;

use common::*;
use rafail_annotate::{
    AnnotateOptions, Annotation, Annotator, OracleConfig, VlmConfig, WINDOW_LEN, Window, annotate,
    read_jsonl,
};

fn options(pairs: usize, seed: u64, config: OracleConfig) -> AnnotateOptions {
    AnnotateOptions {
        pairs,
        seed,
        annotator: Annotator::Oracle(config),
    }
}

const NOISELESS: OracleConfig = OracleConfig {
    importance_margin: 0.15,
    progress_margin: 0.05,
    error_rate: 0.0,
    tie_rate: 0.0,
};

/// Mean ground truth of a window, recomputed from the formulas of the test store.
fn window_truth(window: Window) -> (Vec<f32>, f32) {
    let steps = EPISODES[window.episode as usize].0;
    let r = table().relationships.len();
    let frames = window.start as usize..window.start as usize + WINDOW_LEN;
    let p = frames.clone().map(|s| progress(s, steps)).sum::<f32>() / WINDOW_LEN as f32;
    let imp = (0..r)
        .map(|k| {
            frames
                .clone()
                .map(|s| importance(s, steps, k, r))
                .sum::<f32>()
                / WINDOW_LEN as f32
        })
        .collect();
    (imp, p)
}

fn expected_label(value0: f32, value1: f32, margin: f32) -> i8 {
    if (value1 - value0).abs() <= margin {
        0
    } else if value1 > value0 {
        1
    } else {
        -1
    }
}

fn to_bytes(annotation: &Annotation) -> Vec<u8> {
    let mut bytes = Vec::new();
    annotation.write(&mut bytes).unwrap();
    bytes
}

#[test]
fn noiseless_labels_are_the_ground_truth_comparisons() {
    let scratch = Scratch::new("oracle-truth");
    let store = write_store(&scratch.path("demos.zarr"), &EPISODES, false, true);
    let annotation = annotate(&store, table(), &options(400, 5, NOISELESS), &|| {}).unwrap();
    assert_eq!(annotation.prefs.len(), 400);
    assert_eq!(annotation.header.annotator, "oracle");
    assert_eq!(annotation.header.task, table().name);
    assert_eq!(annotation.header.spec_hash, table().spec_hash);
    assert!(annotation.vlm.is_none());
    let mut seen = [false; 4];
    for pref in &annotation.prefs {
        for w in [pref.window0, pref.window1] {
            seen[w.episode as usize] = true;
            assert!(w.start as usize + WINDOW_LEN <= EPISODES[w.episode as usize].0);
        }
        let (imp0, p0) = window_truth(pref.window0);
        let (imp1, p1) = window_truth(pref.window1);
        let importance: Vec<i8> = imp0
            .iter()
            .zip(&imp1)
            .map(|(a, b)| expected_label(*a, *b, NOISELESS.importance_margin))
            .collect();
        assert_eq!(pref.importance, importance, "{pref:?}");
        assert_eq!(
            pref.progress,
            expected_label(p0, p1, NOISELESS.progress_margin),
            "{pref:?}"
        );
        // The sign convention, directly: window 0 clearly earlier gives +1.
        if p1 - p0 > 0.05 {
            assert_eq!(pref.progress, 1);
        }
    }
    assert_eq!(
        seen,
        [true, false, true, true],
        "the failed episode 1 is skipped"
    );
    let counts = annotation.counts();
    assert!(counts.importance_strict > 0 && counts.importance_ties > 0);
    assert!(counts.progress_strict > 0 && counts.progress_ties > 0);
    assert_eq!(
        counts.importance_strict + counts.importance_ties,
        400 * table().relationships.len()
    );
}

#[test]
fn same_seed_same_bytes_and_the_file_reads_back() {
    let scratch = Scratch::new("oracle-bytes");
    let store = write_store(&scratch.path("demos.zarr"), &EPISODES, false, true);
    let config = OracleConfig::default();
    let a = to_bytes(&annotate(&store, table(), &options(300, 11, config), &|| {}).unwrap());
    let b = to_bytes(&annotate(&store, table(), &options(300, 11, config), &|| {}).unwrap());
    let c = to_bytes(&annotate(&store, table(), &options(300, 12, config), &|| {}).unwrap());
    assert!(a == b, "same seed, different bytes");
    assert!(a != c, "another seed, same bytes");
    let (header, prefs) = read_jsonl(&mut a.as_slice()).unwrap();
    assert_eq!(header.relationships as usize, table().relationships.len());
    assert_eq!(prefs.len(), 300);

    // The windows do not depend on the noise settings: only the labels do.
    let noiseless = annotate(&store, table(), &options(300, 11, NOISELESS), &|| {}).unwrap();
    let windows = |prefs: &[rafail_annotate::Preference]| {
        prefs
            .iter()
            .map(|p| (p.window0, p.window1))
            .collect::<Vec<_>>()
    };
    assert_eq!(windows(&noiseless.prefs), windows(&prefs));
    assert_ne!(
        noiseless.prefs, prefs,
        "the default noise changes some labels"
    );

    let calls = std::cell::Cell::new(0);
    annotate(&store, table(), &options(7, 1, config), &|| {
        calls.set(calls.get() + 1);
    })
    .unwrap();
    assert_eq!(calls.get(), 7, "one progress call per pair");
}

#[test]
fn noise_reverses_and_ties_strict_labels_at_the_configured_rates() {
    let scratch = Scratch::new("oracle-noise");
    let store = write_store(&scratch.path("demos.zarr"), &EPISODES, false, true);
    let n = 3000;
    let clean = annotate(&store, table(), &options(n, 2, NOISELESS), &|| {}).unwrap();
    let noisy_config = OracleConfig {
        error_rate: 0.3,
        tie_rate: 0.1,
        ..NOISELESS
    };
    let noisy = annotate(&store, table(), &options(n, 2, noisy_config), &|| {}).unwrap();
    let (mut strict, mut reversed, mut tied, mut tie_changed) = (0, 0, 0, 0);
    for (c, d) in clean.prefs.iter().zip(&noisy.prefs) {
        let labels = c.importance.iter().chain([&c.progress]);
        let noisy_labels = d.importance.iter().chain([&d.progress]);
        for (&y, &z) in labels.zip(noisy_labels) {
            if y == 0 {
                tie_changed += i32::from(z != 0);
                continue;
            }
            strict += 1;
            if z == -y {
                reversed += 1;
            } else if z == 0 {
                tied += 1;
            }
        }
    }
    let share = |k: i32| f64::from(k) / f64::from(strict);
    assert_eq!(tie_changed, 0, "ties stay ties");
    assert!(strict > 2000, "{strict} strict labels");
    // Reversed: 0.3 / 2 = 0.15; tied: 0.1 + 0.3 / 2 = 0.25.
    assert!((share(reversed) - 0.15).abs() < 0.03, "{}", share(reversed));
    assert!((share(tied) - 0.25).abs() < 0.03, "{}", share(tied));
}

#[test]
fn refusals_name_the_problem() {
    let scratch = Scratch::new("oracle-refusals");
    let no_truth = write_store(&scratch.path("no-truth.zarr"), &EPISODES, true, false);
    let err = annotate(
        &no_truth,
        table(),
        &options(5, 0, OracleConfig::default()),
        &|| {},
    )
    .unwrap_err();
    assert!(err.contains("no ground truth"), "{err}");
    assert!(err.contains("--annotator vlm"), "{err}");

    let failed = write_store(
        &scratch.path("failed.zarr"),
        &[(10, false), (3, true)],
        false,
        true,
    );
    let err = annotate(
        &failed,
        table(),
        &options(5, 0, OracleConfig::default()),
        &|| {},
    )
    .unwrap_err();
    assert!(
        err.contains("no successful episode with at least 4 steps"),
        "{err}"
    );
    assert!(err.contains("1 failed, 1 successful but shorter"), "{err}");

    let store = write_store(&scratch.path("ok.zarr"), &EPISODES, false, true);
    let bad = OracleConfig {
        tie_rate: -0.1,
        ..OracleConfig::default()
    };
    let err = annotate(&store, table(), &options(5, 0, bad), &|| {}).unwrap_err();
    assert!(err.contains("tie rate is -0.1"), "{err}");

    // The VLM annotator needs images; the store has none (nothing is sent anywhere).
    let vlm = AnnotateOptions {
        pairs: 1,
        seed: 0,
        annotator: Annotator::Vlm(VlmConfig::new("http://127.0.0.1:9", "m")),
    };
    let err = annotate(&store, table(), &vlm, &|| {}).unwrap_err();
    assert!(err.contains("no RGB images"), "{err}");
}
