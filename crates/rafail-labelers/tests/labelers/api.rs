//! Seeded reproducibility, input checks and configuration parsing, on tiny synthetic episodes.

use rafail_annotate::{Preference, Window};
use rafail_labelers::{
    CnnConfig, EpisodeImages, ImportanceConfig, ProgressConfig, device, train_importance,
    train_progress,
};

/// A bright square sliding left to right over `frames` frames of 12x12 pixels.
fn episode(frames: usize, shade: u8) -> EpisodeImages {
    let (h, w) = (12, 12);
    let mut rgb = vec![shade; frames * h * w * 3];
    for t in 0..frames {
        let x0 = t * (w - 3) / frames.max(2).saturating_sub(1).max(1);
        for y in 4..7 {
            for x in x0..(x0 + 3).min(w) {
                let i = ((t * h + y) * w + x) * 3;
                rgb[i..i + 3].copy_from_slice(&[250, 240, 230]);
            }
        }
    }
    EpisodeImages {
        height: h,
        width: w,
        frames,
        rgb,
    }
}

fn prefs() -> Vec<Preference> {
    let w = |episode, start| Window { episode, start };
    vec![
        Preference {
            window0: w(0, 0),
            window1: w(1, 8),
            importance: vec![1, 0],
            progress: 1,
        },
        Preference {
            window0: w(1, 2),
            window1: w(0, 2),
            importance: vec![0, -1],
            progress: 0,
        },
        Preference {
            window0: w(2, 9),
            window1: w(0, 1),
            importance: vec![-1, 1],
            progress: -1,
        },
        Preference {
            window0: w(2, 3),
            window1: w(1, 3),
            importance: vec![0, 0],
            progress: 0,
        },
    ]
}

fn tiny_cnn() -> CnnConfig {
    CnnConfig {
        input_size: 8,
        width: 2,
        blocks: vec![1, 1],
        stem_stride: 1,
        stem_pool: false,
    }
}

fn episodes() -> Vec<EpisodeImages> {
    vec![episode(12, 20), episode(14, 40), episode(13, 30)]
}

#[test]
fn importance_is_reproducible_and_seed_dependent() {
    let dev = device("cpu").unwrap();
    let config = ImportanceConfig {
        cnn: tiny_cnn(),
        hidden: 4,
        steps: 3,
        batch_pairs: 2,
        brightness_jitter: 0.1,
        ..ImportanceConfig::default()
    };
    let eps = episodes();
    let run = |seed| {
        let mut seen = Vec::new();
        let (labeler, curve) = train_importance(&dev, &eps, &prefs(), 2, &config, seed, &mut |s| {
            seen.push(s);
        })
        .unwrap();
        assert_eq!(seen.len(), 3);
        assert_eq!((seen[2].step, seen[2].total_steps), (3, 3));
        (labeler.label_frames(&eps[1]), curve)
    };
    let (labels_a, curve_a) = run(5);
    let (labels_b, curve_b) = run(5);
    let (labels_c, _) = run(6);
    assert_eq!(curve_a, curve_b);
    assert_eq!(labels_a, labels_b);
    assert_ne!(labels_a, labels_c);
    assert_eq!(labels_a.len(), 14);
    assert_eq!(curve_a.name, "importance");
    assert_eq!(curve_a.components.len(), 2);
}

#[test]
fn progress_is_reproducible_and_monotone() {
    let dev = device("cpu").unwrap();
    let config = ProgressConfig {
        cnn: tiny_cnn(),
        lstm_hidden: 3,
        head_hidden: 4,
        steps: 3,
        episodes_per_step: 2,
        refilter_every: 2,
        ..ProgressConfig::default()
    };
    let eps = episodes();
    let run = |seed| {
        let (labeler, curve) =
            train_progress(&dev, &eps, &prefs(), &config, seed, &mut |_| {}).unwrap();
        (labeler.label_frames(&eps[2]), curve)
    };
    let (p_a, curve_a) = run(5);
    let (p_b, curve_b) = run(5);
    assert_eq!(curve_a, curve_b);
    assert_eq!(p_a, p_b);
    assert_eq!(p_a.len(), 13);
    assert_eq!(p_a[0], 0.0);
    assert!(p_a.windows(2).all(|w| w[1] >= w[0]));
    assert!((p_a[12] - 1.0).abs() < 1e-5);
    assert_eq!(curve_a.components.len(), 3);
}

#[test]
fn bad_inputs_are_refused_with_the_reason() {
    let dev = device("cpu").unwrap();
    let eps = episodes();
    let config = ImportanceConfig {
        cnn: tiny_cnn(),
        steps: 1,
        ..ImportanceConfig::default()
    };
    let err = train_importance(&dev, &eps, &prefs(), 3, &config, 0, &mut |_| {}).unwrap_err();
    assert!(
        err.contains("2 importance labels for 3 relationships"),
        "{err}"
    );
    let mut far = prefs();
    far[1].window1.start = 40;
    let err = train_importance(&dev, &eps, &far, 2, &config, 0, &mut |_| {}).unwrap_err();
    assert!(
        err.contains("starts at step 40, but episode 0 has 12 frames"),
        "{err}"
    );
    let mut missing = prefs();
    missing[0].window0.episode = 9;
    let err = train_progress(
        &dev,
        &eps,
        &missing,
        &ProgressConfig::default(),
        0,
        &mut |_| {},
    )
    .unwrap_err();
    assert!(err.contains("names episode 9"), "{err}");
    let err = train_importance(&dev, &eps, &[], 2, &config, 0, &mut |_| {}).unwrap_err();
    assert!(err.contains("no preferences"), "{err}");
    let bad = ImportanceConfig {
        tau_imp: 0.0,
        ..config
    };
    let err = train_importance(&dev, &eps, &prefs(), 2, &bad, 0, &mut |_| {}).unwrap_err();
    assert!(err.contains("importance.tau_imp"), "{err}");
    for (bad, field) in [
        (
            ImportanceConfig {
                min_range: 1.0,
                ..ImportanceConfig::default()
            },
            "importance.min_range is 1; expected a value in 0..1",
        ),
        (
            ImportanceConfig {
                unranked_level: -0.5,
                ..ImportanceConfig::default()
            },
            "importance.unranked_level is -0.5; expected a value in 0..=1",
        ),
    ] {
        assert_eq!(bad.validate().unwrap_err(), field);
    }
}

#[test]
fn configs_parse_from_toml_tables() {
    let imp: ImportanceConfig = toml::from_str("steps = 10\n[cnn]\nwidth = 4\n").unwrap();
    assert_eq!(imp.steps, 10);
    assert_eq!(imp.cnn.width, 4);
    assert_eq!(imp.cnn.input_size, CnnConfig::default().input_size);
    let prog: ProgressConfig =
        toml::from_str("gamma = 2.5\n[filter]\nkeep_equal_fraction = 0.5\n").unwrap();
    assert_eq!(prog.gamma, 2.5);
    assert_eq!(prog.filter.keep_equal_fraction, 0.5);
    assert!(prog.filter.enabled);
    let err = toml::from_str::<ProgressConfig>("gama = 2.5\n").unwrap_err();
    assert!(err.to_string().contains("gama"), "{err}");
    // Defaults round-trip.
    let text = toml::to_string(&ProgressConfig::default()).unwrap();
    assert_eq!(
        toml::from_str::<ProgressConfig>(&text).unwrap(),
        ProgressConfig::default()
    );
    ImportanceConfig::default().validate().unwrap();
    ProgressConfig::default().validate().unwrap();
}
