//! Both labelers trained on a small simulated pickplace store with oracle preferences: the
//! losses go down and the progress labeler ranks the frames of held-out demonstrations like the
//! ground truth. Every episode gets a pause (a held frame) so that progress is not simply
//! normalised time, which the untrained model already gives. Sizes are small so that the
//! debug-profile test stays fast.

use std::sync::OnceLock;

use rafail_labelers::{
    CnnConfig, ImportanceConfig, ProgressConfig, device, spearman, train_importance, train_progress,
};

const TRAIN: [usize; 6] = [0, 1, 2, 3, 4, 5];
const HELD_OUT: [usize; 2] = [6, 7];

fn data() -> &'static crate::common::Data {
    static DATA: OnceLock<crate::common::Data> = OnceLock::new();
    DATA.get_or_init(|| {
        let mut data = crate::common::simulated(8, 11, "train-sim");
        crate::common::with_pauses(&mut data, 0.3, 4);
        data
    })
}

#[test]
fn importance_training_lowers_the_losses() {
    let data = data();
    let prefs = crate::common::oracle(data, &TRAIN, 300, 5);
    let config = ImportanceConfig {
        cnn: CnnConfig {
            input_size: 24,
            width: 8,
            blocks: vec![1, 1, 1],
            stem_stride: 1,
            stem_pool: true,
        },
        hidden: 32,
        steps: 60,
        batch_pairs: 16,
        ..ImportanceConfig::default()
    };
    let dev = device("cpu").unwrap();
    let t = std::time::Instant::now();
    let mut steps = 0;
    let (labeler, curve) = train_importance(
        &dev,
        &data.images,
        &prefs,
        data.relationships,
        &config,
        7,
        &mut |s| steps = s.step,
    )
    .unwrap();
    eprintln!("importance trained in {:.1} s", t.elapsed().as_secs_f32());
    assert_eq!(steps, 60);
    assert_eq!(curve.total.len(), 60);
    let (first, last) = crate::common::first_last(&curve.total, 10);
    assert!(last < 0.8 * first, "total {first} -> {last}");
    let strict = &curve.components[0].1;
    let (first, last) = crate::common::first_last(strict, 10);
    assert!(last < 0.8 * first, "strict {first} -> {last}");

    let ep = &data.images[HELD_OUT[0]];
    let labels = labeler.label_frames(ep);
    assert_eq!(labels.len(), ep.frames);
    assert!(
        labels
            .iter()
            .all(|r| r.len() == data.relationships && r.iter().all(|v| (0.0..=1.0).contains(v)))
    );
}

#[test]
fn progress_ranks_held_out_frames() {
    let data = data();
    let prefs = crate::common::oracle(data, &TRAIN, 400, 9);
    let config = ProgressConfig {
        cnn: CnnConfig {
            input_size: 32,
            ..ProgressConfig::default().cnn
        },
        steps: 50,
        episodes_per_step: 3,
        refilter_every: 25,
        ..ProgressConfig::default()
    };
    let dev = device("cpu").unwrap();
    let t = std::time::Instant::now();
    let (labeler, curve) =
        train_progress(&dev, &data.images, &prefs, &config, 3, &mut |_| {}).unwrap();
    eprintln!("progress trained in {:.1} s", t.elapsed().as_secs_f32());
    let (first, last) = crate::common::first_last(&curve.total, 10);
    assert!(last < 0.8 * first, "total {first} -> {last}");
    let rank = &curve.components[0].1;
    let (first, last) = crate::common::first_last(rank, 10);
    assert!(last < 0.8 * first, "rank {first} -> {last}");

    let (mut predicted, mut truth) = (Vec::new(), Vec::new());
    for e in HELD_OUT {
        let p = labeler.label_frames(&data.images[e]);
        assert_eq!(p.len(), data.images[e].frames);
        assert_eq!(p[0], 0.0);
        assert!(p.windows(2).all(|w| w[1] >= w[0]));
        assert!((p[p.len() - 1] - 1.0).abs() < 1e-4);
        predicted.extend(p);
        truth.extend(&data.progress[e]);
    }
    // Pooled over the held-out demonstrations, so it measures the alignment across episodes,
    // not only the (built-in) monotonicity within one.
    let rho = spearman(&predicted, &truth);
    let time: Vec<f32> = HELD_OUT
        .iter()
        .flat_map(|&e| {
            let t = data.images[e].frames;
            (0..t).map(move |i| i as f32 / (t - 1) as f32)
        })
        .collect();
    eprintln!(
        "held-out pooled Spearman {rho:.4} (normalised time: {:.4})",
        spearman(&time, &truth)
    );
    assert!(rho > 0.9, "Spearman {rho}");
}
