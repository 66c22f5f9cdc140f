//! Shared test data: a small simulated pickplace store and an oracle annotator over its ground
//! truth (a stand-in for rafail-annotate's, so these tests depend only on its types).

#![allow(dead_code)]

use std::path::Path;

use rafail_annotate::{Preference, WINDOW_LEN, Window};
use rafail_labelers::EpisodeImages;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Episodes of a store with their ground truth.
pub struct Data {
    pub images: Vec<EpisodeImages>,
    /// Ground-truth progress per episode, `[T]`.
    pub progress: Vec<Vec<f32>>,
    /// Ground-truth importance per episode, `[T * R]`.
    pub importance: Vec<Vec<f32>>,
    pub relationships: usize,
}

/// Reads every episode of the store at `path` (opened for `pickplace`).
pub fn read_store(path: &Path) -> Data {
    let table = rafail::task("pickplace").unwrap();
    let store = rafail_data::EpisodeStore::open_for_task(path, table).unwrap();
    let (h, w) = store.layout().image_hw.expect("store has images");
    let r = store.layout().relationships;
    let mut data = Data {
        images: Vec::new(),
        progress: Vec::new(),
        importance: Vec::new(),
        relationships: r,
    };
    for e in 0..store.len() {
        let range = store.episode_range(e);
        data.images.push(EpisodeImages {
            height: h,
            width: w,
            frames: range.len(),
            rgb: store.images(range.clone()).unwrap().unwrap(),
        });
        data.progress
            .push(store.progress(range.clone()).unwrap().unwrap());
        data.importance
            .push(store.importance(range).unwrap().unwrap());
    }
    data
}

/// Generates `demos` pickplace demonstrations into a fresh directory and reads them.
pub fn simulated(demos: usize, seed: u64, name: &str) -> Data {
    let dir = std::env::temp_dir().join(format!("rafail-labelers-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    rafail_sim::generate::generate(
        rafail::task("pickplace").unwrap(),
        &rafail_sim::scenario::Scenario::default(),
        rafail_sim::generate::Counts { demos, rollouts: 0 },
        seed,
        &dir,
        &|| {},
    )
    .unwrap();
    let data = read_store(&dir.join("demos.zarr"));
    let _ = std::fs::remove_dir_all(&dir);
    data
}

fn window_mean(values: &[f32], stride: usize, col: usize, start: usize) -> f32 {
    let t = values.len() / stride;
    (0..WINDOW_LEN)
        .map(|j| values[(start + j).min(t - 1) * stride + col])
        .sum::<f32>()
        / WINDOW_LEN as f32
}

fn sign(d: f32, threshold: f32) -> i8 {
    if d > threshold {
        1
    } else if d < -threshold {
        -1
    } else {
        0
    }
}

/// `n` random window pairs among `episodes`, labelled from ground truth: importance `+1` when
/// window 1's mean importance exceeds window 0's by more than 0.1; progress `+1` when window 0's
/// mean progress is below window 1's by more than 0.02 (0 within).
pub fn oracle(data: &Data, episodes: &[usize], n: usize, seed: u64) -> Vec<Preference> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let r = data.relationships;
    (0..n)
        .map(|_| {
            let mut window = || {
                let e = episodes[rng.random_range(0..episodes.len())];
                let t = data.images[e].frames;
                let start = rng.random_range(0..=t.saturating_sub(WINDOW_LEN));
                (e, start)
            };
            let (e0, s0) = window();
            let (e1, s1) = window();
            let importance = (0..r)
                .map(|k| {
                    let m0 = window_mean(&data.importance[e0], r, k, s0);
                    let m1 = window_mean(&data.importance[e1], r, k, s1);
                    sign(m1 - m0, 0.1)
                })
                .collect();
            let p0 = window_mean(&data.progress[e0], 1, 0, s0);
            let p1 = window_mean(&data.progress[e1], 1, 0, s1);
            Preference {
                window0: Window {
                    episode: e0 as u32,
                    start: s0 as u32,
                },
                window1: Window {
                    episode: e1 as u32,
                    start: s1 as u32,
                },
                importance,
                progress: sign(p1 - p0, 0.02),
            }
        })
        .collect()
}

/// Mean of the first and of the last `k` values.
pub fn first_last(values: &[f32], k: usize) -> (f32, f32) {
    let k = k.min(values.len() / 2).max(1);
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    (mean(&values[..k]), mean(&values[values.len() - k..]))
}
