//! The whole-scene cloud, the Scene encoder's training with the scene triplet rule of the
//! paper's ablation, and the per-frame latents every row scores.
//!
//! # Scene cloud
//! Every accepted point of a frame (entity label below the task's entity count, finite; the
//! background and unknown labels are left out; at most `OBSERVATION_POINTS` points read, as the
//! runtime reads them), sampled to the task's `POINTS_PER_PAIR` points exactly the way
//! `firmware_like_runtime::pair` samples an entity: the first `P` entries of a partial
//! Fisher-Yates shuffle driven by `SplitMix64(SAMPLE_SEED ^ SCENE_SALT)` restarted every frame,
//! or, with fewer than `P` points, all points repeated cyclically. Features: xyz minus the
//! centroid of the `P` sampled points (accumulated in `f64`), then both one-hot columns set to
//! [`crate::SceneConfig::one_hot`]. A frame with fewer than `min_points_per_entity` accepted
//! points is unobserved (scores 0, cannot alarm).
//!
//! # Scene triplet rule
//! An anchor (demo `d`, frame `t`, progress bin `b`) with one positive, the same bin in another
//! demonstration, and two negatives: another bin of the same demonstration, another bin of
//! another demonstration. Bins are the task's `progress_tolerance` wide, on the progress the
//! deployed detector uses (the bundle's estimator). Importance weights are 1 (the ablation
//! uses no importance), so the loss is `mean_j max(0, d(a, +) - d(a, -_j) + m_rel)`.
//!
//! # Latents
//! Per frame, computed by the runtime encoder with the trained weights: the L2-normalised
//! scene latent (the Scene row's input) and the mean- and max-pool over the points of the
//! concatenated EdgeConv features (the baselines' global latents).

use burn::tensor::Device;
use firmware_like_runtime::SimdLevel;
use firmware_like_runtime::bundle::Shapes;
use firmware_like_runtime::layout::PAIR_FEATURES;
use firmware_like_runtime::pair::SAMPLE_SEED;
use firmware_like_runtime::prng::SplitMix64;
use firmware_like_runtime::tables::TaskTable;
use rafail_labelers::seeded_init;
use rafail_train::data::EpisodeData;
use rafail_train::encoder::PairEncoder;
use rafail_train::fit::{EncoderConfig, TripletTraining, fit_triplet_encoder};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Salt of the scene sampler's seed (entity samplers use `SAMPLE_SEED ^ entity`, entities are
/// below 64, so this seed is distinct from theirs).
pub const SCENE_SALT: u64 = 0x5ce0_0000;

/// The scene clouds of one episode.
#[derive(Clone, Debug)]
pub struct SceneClouds {
    /// Frames.
    pub frames: usize,
    /// Points per cloud.
    pub points: usize,
    /// `[frame][point][PAIR_FEATURES]` (zeros where unobserved).
    pub clouds: Vec<f32>,
    /// Whether the frame had enough points.
    pub observed: Vec<bool>,
}

impl SceneClouds {
    /// The cloud of `frame`.
    pub fn cloud(&self, frame: usize) -> &[f32] {
        let size = self.points * PAIR_FEATURES;
        &self.clouds[frame * size..(frame + 1) * size]
    }

    /// Builds the scene clouds of `episode` (see the module docs).
    pub fn of(task: &TaskTable, episode: &EpisodeData, one_hot: f32) -> SceneClouds {
        let p = task.budget.points_per_pair();
        let n = episode.points_per_frame();
        let mut clouds = vec![0.0_f32; episode.frames * p * PAIR_FEATURES];
        let mut observed = vec![false; episode.frames];
        let mut accepted: Vec<usize> = Vec::with_capacity(n);
        for f in 0..episode.frames {
            let xyz = &episode.raw_points[f * n..(f + 1) * n];
            let entity = &episode.raw_entities[f * n..(f + 1) * n];
            let out = &mut clouds[f * p * PAIR_FEATURES..(f + 1) * p * PAIR_FEATURES];
            observed[f] = scene_cloud(task, xyz, entity, one_hot, &mut accepted, out);
        }
        SceneClouds {
            frames: episode.frames,
            points: p,
            clouds,
            observed,
        }
    }
}

/// Writes the scene cloud of one frame into `out` (`P * PAIR_FEATURES` values); `false` (and
/// `out` untouched) when the frame has fewer than `min_points_per_entity` accepted points.
/// `accepted` is scratch space.
pub fn scene_cloud(
    task: &TaskTable,
    xyz: &[[f32; 3]],
    entity: &[u8],
    one_hot: f32,
    accepted: &mut Vec<usize>,
    out: &mut [f32],
) -> bool {
    let p = out.len() / PAIR_FEATURES;
    let limit = xyz.len().min(task.budget.observation_points);
    let entities = task.entities.len();
    accepted.clear();
    accepted
        .extend((0..limit).filter(|&i| {
            usize::from(entity[i]) < entities && xyz[i].iter().all(|v| v.is_finite())
        }));
    let n = accepted.len();
    if n < task.budget.min_points_per_entity.max(1) {
        return false;
    }
    if n >= p {
        let mut rng = SplitMix64::new(SAMPLE_SEED ^ SCENE_SALT);
        for s in 0..p {
            let r = s + rng.below((n - s) as u32) as usize;
            accepted.swap(s, r);
        }
    } else {
        for s in n..p {
            accepted.push(accepted[s % n]);
        }
    }
    let mut sum = [0.0_f64; 3];
    for &i in &accepted[..p] {
        for axis in 0..3 {
            sum[axis] += f64::from(xyz[i][axis]);
        }
    }
    let centroid: [f32; 3] = core::array::from_fn(|axis| (sum[axis] / p as f64) as f32);
    for (row, &i) in out.chunks_exact_mut(PAIR_FEATURES).zip(&accepted[..p]) {
        for axis in 0..3 {
            row[axis] = xyz[i][axis] - centroid[axis];
        }
        row[3] = one_hot;
        row[4] = one_hot;
    }
    true
}

/// Observed frames per (demo, progress bin).
struct Bins {
    bins: usize,
    /// `[demo][bin] -> frames`.
    frames: Vec<Vec<Vec<usize>>>,
    bin_of: Vec<Vec<usize>>,
}

impl Bins {
    fn new(demos: &[SceneClouds], progress: &[Vec<f32>], tolerance: f32) -> Bins {
        let bins = (1.0 / tolerance).ceil().max(1.0) as usize;
        let mut frames = vec![vec![Vec::new(); bins]; demos.len()];
        let mut bin_of = Vec::with_capacity(demos.len());
        for (d, (demo, prog)) in demos.iter().zip(progress).enumerate() {
            let of: Vec<usize> = prog
                .iter()
                .map(|&p| ((p / tolerance).floor().max(0.0) as usize).min(bins - 1))
                .collect();
            for (t, &b) in of.iter().enumerate() {
                if demo.observed[t] {
                    frames[d][b].push(t);
                }
            }
            bin_of.push(of);
        }
        Bins {
            bins,
            frames,
            bin_of,
        }
    }

    /// A frame of `demo` in bin `same` (Some) or in any bin but `other` (Some).
    fn pick(
        &self,
        rng: &mut ChaCha8Rng,
        demo: usize,
        same: Option<usize>,
        other: Option<usize>,
    ) -> Option<usize> {
        let candidates: Vec<&Vec<usize>> = (0..self.bins)
            .filter(|&b| same.is_none_or(|s| s == b) && other.is_none_or(|o| o != b))
            .map(|b| &self.frames[demo][b])
            .filter(|f| !f.is_empty())
            .collect();
        let total: usize = candidates.iter().map(|f| f.len()).sum();
        if total == 0 {
            return None;
        }
        let mut at = rng.random_range(0..total);
        for f in candidates {
            if at < f.len() {
                return Some(f[at]);
            }
            at -= f.len();
        }
        None
    }

    /// `[(demo, frame); 4]`: anchor, positive, negative same demo, negative other demo.
    fn draw(&self, rng: &mut ChaCha8Rng, demos: &[SceneClouds]) -> Option<[(usize, usize); 4]> {
        let n = demos.len();
        let d = rng.random_range(0..n);
        let t = rng.random_range(0..demos[d].frames);
        if !demos[d].observed[t] || n < 2 {
            return None;
        }
        let bin = self.bin_of[d][t];
        let other = |rng: &mut ChaCha8Rng| {
            let o = rng.random_range(0..n - 1);
            if o >= d { o + 1 } else { o }
        };
        let dp = other(rng);
        let tp = self.pick(rng, dp, Some(bin), None)?;
        let t1 = self.pick(rng, d, None, Some(bin))?;
        let d2 = other(rng);
        let t2 = self.pick(rng, d2, None, Some(bin))?;
        Some([(d, t), (dp, tp), (d, t1), (d2, t2)])
    }
}

/// Trains the Scene encoder (the task's encoder network) on the demonstrations' scene clouds
/// with the scene triplet rule; `progress[d]` is the progress of every frame of `demos[d]`.
/// Returns the encoder (inference mode) and the loss per step.
#[allow(clippy::too_many_arguments)]
pub fn train_scene_encoder(
    device: &Device,
    shapes: &Shapes,
    demos: &[SceneClouds],
    progress: &[Vec<f32>],
    tolerance: f32,
    config: &EncoderConfig,
    seed: u64,
    on_step: &mut dyn FnMut(usize, usize),
) -> Result<(PairEncoder, Vec<f32>), String> {
    if demos.len() < 2 {
        return Err(format!(
            "the Scene encoder's triplets need at least 2 demonstrations (got {})",
            demos.len()
        ));
    }
    let ad = device.clone().autodiff();
    let encoder = seeded_init(&ad, seed ^ 0x5ce4_e000, || PairEncoder::new(shapes, &ad));
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x005c_e4e0);
    let bins = Bins::new(demos, progress, tolerance);
    let training = TripletTraining {
        config,
        points: shapes.points_per_pair as usize,
        exhausted: "cannot find scene triplets: two demonstrations need frames in the same \
                    progress bin and frames in other bins (is the estimator's progress \
                    constant?)",
    };
    let mut curve = Vec::with_capacity(config.steps);
    // Importance weights 1: the ablation uses no importance.
    let encoder = fit_triplet_encoder(
        encoder,
        &ad,
        &mut rng,
        &training,
        |rng| {
            let set = bins.draw(rng, demos)?;
            Some(set.map(|(d, t)| (demos[d].cloud(t), 1.0)))
        },
        |step, loss| {
            curve.push(loss);
            on_step(step + 1, config.steps);
        },
    )?;
    Ok((encoder, curve))
}

/// Per-frame latents of one episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Latents {
    /// Frames.
    pub frames: usize,
    /// Whether the frame's scene cloud exists.
    pub observed: Vec<bool>,
    /// Scene latent `[frame][latent_dim]` (zeros where unobserved).
    pub scene: Vec<f32>,
    /// Mean over points of the concatenated EdgeConv features `[frame][concat]`.
    pub mean: Vec<f32>,
    /// Max over points of the same features `[frame][concat]`.
    pub max: Vec<f32>,
}

/// Widths of [`Latents`]: `(latent_dim, concat)`.
pub fn latent_widths(task: &TaskTable) -> (usize, usize) {
    let b = &task.budget;
    (b.latent_dim, b.encoder_widths.iter().sum())
}

/// Computes the [`Latents`] of `clouds` with the runtime encoder and `weights` (bundle order).
pub fn embed(
    task: &'static TaskTable,
    weights: &[f32],
    clouds: &SceneClouds,
) -> Result<Latents, String> {
    let shapes = Shapes::of(task);
    let layout = shapes.encoder_layout().expect("valid task table");
    let (latent, concat) = latent_widths(task);
    rafail::with_task!(task.name, t => {
        let mut encoder = t::Encoder::boxed(layout, shapes.knn_k as usize).map_err(|e| format!("{e:?}"))?;
        encoder.set_weights(weights).map_err(|e| format!("scene encoder weights: {e:?}"))?;
        encoder.set_simd_level(SimdLevel::detect());
        let frames = clouds.frames;
        let mut out = Latents {
            frames,
            observed: clouds.observed.clone(),
            scene: vec![0.0; frames * latent],
            mean: vec![0.0; frames * concat],
            max: vec![0.0; frames * concat],
        };
        for f in 0..frames {
            if !clouds.observed[f] {
                continue;
            }
            for (row, chunk) in encoder.cloud_mut().iter_mut().zip(clouds.cloud(f).chunks_exact(PAIR_FEATURES)) {
                row.copy_from_slice(chunk);
            }
            out.scene[f * latent..(f + 1) * latent].copy_from_slice(encoder.forward());
            let features = encoder.edge_features();
            let mean = &mut out.mean[f * concat..(f + 1) * concat];
            let max = &mut out.max[f * concat..(f + 1) * concat];
            max.fill(f32::NEG_INFINITY);
            for point in features.iter() {
                for c in 0..concat {
                    mean[c] += point[c];
                    max[c] = max[c].max(point[c]);
                }
            }
            let inv = 1.0 / features.len() as f32;
            mean.iter_mut().for_each(|m| *m *= inv);
        }
        Ok(out)
    }, _ => Err(format!("task `{}` is not compiled into this build", task.name)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_cloud_samples_entities_only_and_centres() {
        let task = rafail::task("pickplace").unwrap();
        let p = task.budget.points_per_pair();
        let min = task.budget.min_points_per_entity;
        // `min` entity points (fewer than P: padded by repetition) and background points far
        // away, which must be left out.
        let mut xyz = Vec::new();
        let mut entity = Vec::new();
        for i in 0..min {
            xyz.push([i as f32, 1.0, 2.0]);
            entity.push((i % 3) as u8);
            xyz.push([100.0, 0.0, 0.0]);
            entity.push(255);
        }
        let mut out = vec![0.0; p * PAIR_FEATURES];
        let mut scratch = Vec::new();
        assert!(scene_cloud(
            task,
            &xyz,
            &entity,
            0.5,
            &mut scratch,
            &mut out
        ));
        let rows: Vec<&[f32]> = out.chunks_exact(PAIR_FEATURES).collect();
        for axis in 0..3 {
            let mean: f32 = rows.iter().map(|r| r[axis]).sum::<f32>() / p as f32;
            assert!(mean.abs() < 1e-4, "axis {axis} centred: {mean}");
        }
        assert!(
            rows.iter().all(|r| r[0].abs() < 50.0),
            "background left out"
        );
        assert!(rows.iter().all(|r| r[1] == 0.0 && r[2] == 0.0));
        assert!(rows.iter().all(|r| r[3] == 0.5 && r[4] == 0.5));
        // One point fewer than the minimum: unobserved, `out` untouched.
        let before = out.clone();
        assert!(!scene_cloud(
            task,
            &xyz[..2 * min - 2],
            &entity[..2 * min - 2],
            0.5,
            &mut scratch,
            &mut out
        ));
        assert_eq!(out, before);
        // Enough points: P distinct samples, the same on every call.
        let many: Vec<[f32; 3]> = (0..3 * p).map(|i| [i as f32, 0.0, 0.0]).collect();
        let labels = vec![1_u8; many.len()];
        assert!(scene_cloud(
            task,
            &many,
            &labels,
            0.5,
            &mut scratch,
            &mut out
        ));
        let mut xs: Vec<i64> = out
            .chunks_exact(PAIR_FEATURES)
            .map(|r| (r[0] * 4.0).round() as i64)
            .collect();
        let again = out.clone();
        assert!(scene_cloud(
            task,
            &many,
            &labels,
            0.5,
            &mut scratch,
            &mut out
        ));
        assert_eq!(out, again, "deterministic");
        xs.sort_unstable();
        xs.dedup();
        assert_eq!(xs.len(), p, "sampling without replacement");
    }
}
