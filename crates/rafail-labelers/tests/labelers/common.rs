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
    let t = std::time::Instant::now();
    rafail_sim::generate::generate(
        rafail::task("pickplace").unwrap(),
        &rafail_sim::scenario::Scenario::default(),
        rafail_sim::generate::Counts {
            demos,
            rollouts: 0,
            fresh_demos: 0,
        },
        seed,
        &dir,
        &|| {},
    )
    .unwrap();
    let data = read_store(&dir.join("demos.zarr"));
    eprintln!(
        "simulated {demos} demonstrations in {:.1} s",
        t.elapsed().as_secs_f32()
    );
    let _ = std::fs::remove_dir_all(&dir);
    data
}

/// Inserts, in every episode, a pause: frame `at` held for `len` more frames (`at` and `len`
/// drawn per episode from `seed`: `at` in the middle half, `len` a `fraction` of the episode).
/// Ground truth stands still during the pause, so progress is no longer close to normalised
/// time and a labeler has to see that nothing moves.
pub fn with_pauses(data: &mut Data, fraction: f32, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let r = data.relationships;
    for e in 0..data.images.len() {
        let img = &mut data.images[e];
        let t = img.frames;
        let at = rng.random_range(t / 4..3 * t / 4);
        let len = ((t as f32 * fraction * rng.random_range(0.5..1.5)) as usize).max(1);
        let frame = img.height * img.width * 3;
        let held: Vec<u8> = img.rgb[at * frame..(at + 1) * frame].repeat(len);
        img.rgb.splice((at + 1) * frame..(at + 1) * frame, held);
        img.frames += len;
        let p = data.progress[e][at];
        data.progress[e].splice(at + 1..at + 1, std::iter::repeat_n(p, len));
        let imp: Vec<f32> = data.importance[e][at * r..(at + 1) * r].repeat(len);
        data.importance[e].splice((at + 1) * r..(at + 1) * r, imp);
    }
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
