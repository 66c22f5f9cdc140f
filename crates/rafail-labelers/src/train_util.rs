//! What both trainers share: input checks, the preprocessed frame bank on the device, window
//! gathering, brightness jitter and the learning-rate schedule.

use std::sync::Mutex;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor, TensorData};
use rafail_annotate::{Preference, WINDOW_LEN, Window};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::images::{self, ChannelStats, EpisodeImages};
use crate::losses::{floats, indices};

/// The preprocessed frames of every referenced episode, concatenated in one `[N, 3, S, S]`
/// tensor on the training device (converted once, gathered per step).
pub(crate) struct FrameBank {
    /// Input side S.
    pub size: usize,
    /// Normalisation statistics (of the referenced episodes).
    pub stats: ChannelStats,
    /// Per episode of the input slice: first frame in the bank (`None`: not referenced).
    pub offsets: Vec<Option<usize>>,
    /// Per episode of the input slice: its frame count.
    pub lengths: Vec<usize>,
    /// The referenced episodes, ascending.
    pub used: Vec<usize>,
    /// `[N, 3, S, S]`.
    pub frames: Tensor<4>,
}

/// Checks the preferences against the episodes: indices in range, windows starting inside
/// their episode, images present and consistent; `relationships` (when given) is the length of
/// every importance vector.
pub(crate) fn check_inputs(
    episodes: &[EpisodeImages],
    prefs: &[Preference],
    relationships: Option<usize>,
) -> Result<(), String> {
    if prefs.is_empty() {
        return Err("no preferences to train on".into());
    }
    let check_window = |i: usize, which: &str, w: &Window| -> Result<(), String> {
        let e = w.episode as usize;
        let Some(ep) = episodes.get(e) else {
            return Err(format!(
                "preference {i}: {which} names episode {e}, but only {} episodes were given",
                episodes.len()
            ));
        };
        if w.start as usize >= ep.frames {
            return Err(format!(
                "preference {i}: {which} starts at step {}, but episode {e} has {} frames",
                w.start, ep.frames
            ));
        }
        Ok(())
    };
    for (i, p) in prefs.iter().enumerate() {
        check_window(i, "window0", &p.window0)?;
        check_window(i, "window1", &p.window1)?;
        if let Some(r) = relationships
            && p.importance.len() != r
        {
            return Err(format!(
                "preference {i}: {} importance labels for {r} relationships",
                p.importance.len()
            ));
        }
        if p.importance
            .iter()
            .chain([&p.progress])
            .any(|y| !(-1..=1).contains(y))
        {
            return Err(format!("preference {i}: labels must be -1, 0 or +1"));
        }
    }
    for e in referenced(prefs, episodes.len()) {
        episodes[e]
            .validate()
            .map_err(|err| format!("episode {e}: {err}"))?;
    }
    Ok(())
}

/// Episode indices the preferences reference, ascending.
pub(crate) fn referenced(prefs: &[Preference], episodes: usize) -> Vec<usize> {
    let mut used = vec![false; episodes];
    for p in prefs {
        used[p.window0.episode as usize] = true;
        used[p.window1.episode as usize] = true;
    }
    (0..episodes).filter(|&e| used[e]).collect()
}

impl FrameBank {
    pub(crate) fn new(
        device: &Device,
        episodes: &[EpisodeImages],
        used: Vec<usize>,
        size: usize,
    ) -> Self {
        let resized: Vec<Vec<f32>> = used
            .iter()
            .map(|&e| images::resize_frames(&episodes[e], size))
            .collect();
        let stats = images::channel_stats(resized.iter().map(Vec::as_slice), size);
        let mut offsets = vec![None; episodes.len()];
        let mut all = Vec::new();
        let mut n = 0;
        for (&e, mut values) in used.iter().zip(resized) {
            offsets[e] = Some(n);
            n += episodes[e].frames;
            images::normalise(&mut values, size, &stats);
            all.extend(values);
        }
        let frames = Tensor::from_data(TensorData::new(all, [n, 3, size, size]), device);
        FrameBank {
            size,
            stats,
            offsets,
            lengths: episodes.iter().map(|e| e.frames).collect(),
            used,
            frames,
        }
    }

    /// Bank indices of a window's frames (clipped at the episode's end).
    pub(crate) fn window_frames(&self, w: &Window, out: &mut Vec<usize>) {
        let e = w.episode as usize;
        let off = self.offsets[e].expect("window of a referenced episode");
        let len = self.lengths[e];
        for j in 0..WINDOW_LEN {
            out.push(off + (w.start as usize + j).min(len - 1));
        }
    }

    /// The frames at bank indices `idx`, `[idx.len(), 3, S, S]`.
    pub(crate) fn gather(&self, idx: &[usize]) -> Tensor<4> {
        let device = self.frames.device();
        self.frames.clone().select(0, indices(idx, &device))
    }
}

/// Multiplies the raw (unnormalised) intensity of each of `x`'s `[B, C, S, S]` samples by a
/// factor drawn from `1 +- jitter`, in normalised space:
/// `x' = x * b + (b - 1) * mean / std` per channel (channels cycle RGB).
pub(crate) fn brightness_jitter(
    x: Tensor<4>,
    jitter: f32,
    stats: &ChannelStats,
    rng: &mut ChaCha8Rng,
) -> Tensor<4> {
    if jitter <= 0.0 {
        return x;
    }
    let device = x.device();
    let [b, c, _, _] = x.dims();
    let factors: Vec<f32> = (0..b)
        .map(|_| 1.0 + rng.random_range(-jitter..=jitter))
        .collect();
    let mut shift = Vec::with_capacity(b * c);
    for &f in &factors {
        for ch in 0..c {
            shift.push((f - 1.0) * stats.mean[ch % 3] / stats.std[ch % 3]);
        }
    }
    let scale: Tensor<4> = floats(factors, &device).reshape([b, 1, 1, 1]);
    let shift: Tensor<4> = floats(shift, &device).reshape([b, c, 1, 1]);
    x * scale + shift
}

/// Cosine decay from `lr` to `lr / 10` over `steps`.
pub(crate) fn learning_rate(lr: f64, step: usize, steps: usize) -> f64 {
    let t = step as f64 / steps.max(1) as f64;
    lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * t).cos()))
}

/// The training device: `device` with autodiff.
pub(crate) fn autodiff_device(device: &Device) -> Device {
    device.clone().autodiff()
}

/// Forces every (lazily initialised) float parameter to draw its value now.
struct Materialize;

impl ModuleVisitor for Materialize {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let _ = param.val();
    }
}

/// Serialises seeded initialisations: burn's CPU generator is global, so two trainings
/// initialising at once (parallel tests, the demo's per-task threads) would interleave their
/// draws.
static INIT: Mutex<()> = Mutex::new(());

/// Builds a module with `init` on `device` seeded with `seed` and draws all its parameters
/// before returning, so the initial weights depend on the seed alone, whatever other threads
/// initialise meanwhile. Every trainer in the workspace builds its networks through this.
pub fn seeded_init<M: Module>(device: &Device, seed: u64, init: impl FnOnce() -> M) -> M {
    let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
    device.seed(seed);
    let module = init();
    module.visit(&mut Materialize);
    module
}

/// Checks a positive count field.
pub(crate) fn positive(table: &str, name: &str, v: usize) -> Result<(), String> {
    if v == 0 {
        return Err(format!("{table}.{name} must be at least 1"));
    }
    Ok(())
}

/// Checks a positive finite float field.
pub(crate) fn positive_f(table: &str, name: &str, v: f64) -> Result<(), String> {
    if !(v > 0.0 && v.is_finite()) {
        return Err(format!(
            "{table}.{name} is {v}; expected a finite value > 0"
        ));
    }
    Ok(())
}

/// Checks a non-negative finite float field.
pub(crate) fn non_negative(table: &str, name: &str, v: f64) -> Result<(), String> {
    if !(v >= 0.0 && v.is_finite()) {
        return Err(format!(
            "{table}.{name} is {v}; expected a finite value >= 0"
        ));
    }
    Ok(())
}
