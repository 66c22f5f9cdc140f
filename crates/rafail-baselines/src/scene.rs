//! The whole-scene cloud, the Scene encoder's training with the scene triplet rule of the
//! paper's ablation, and the per-frame latents every row scores.
//!
//! # Scene cloud
//! The observation point cloud as a point-cloud policy's encoder receives it: every point of the
//! frame as the store holds it (entities, background and distractors, label 255, alike; points
//! with a non-finite coordinate dropped; labels are never read), sampled to [`SCENE_POINTS`]
//! points: the first `SCENE_POINTS` entries of a partial Fisher-Yates shuffle driven by
//! `SplitMix64(SAMPLE_SEED ^ SCENE_SALT)` restarted every frame (uniform sampling without
//! replacement, the same draw for the same frame), or, with fewer points, all of them repeated
//! cyclically. Features: xyz minus the centroid of the sampled points (accumulated in `f64`),
//! then both one-hot columns set to the same constant [`crate::SceneConfig::one_hot`] for every
//! point, so they carry no label information. A frame with fewer than `min_points_per_entity`
//! finite points is unobserved (no score, cannot alarm).
//!
//! # Scene triplet rule
//! An anchor (demo `d`, frame `t`, progress bin `b`) with one positive, the same bin in another
//! demonstration, and two negatives: another bin of the same demonstration, another bin of
//! another demonstration (bins at least `encoder.negative_gap_bins` from the anchor's). Bins are the task's `progress_tolerance` wide, on the progress the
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
use firmware_like_runtime::encoder::Encoder;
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

/// Points of a scene cloud. A DP3-style point-cloud policy samples 512 to 1024 points of the
/// observation; 512 keeps the Scene encoder's kNN (quadratic in points: 4x a 256-point pair
/// cloud's per cloud) inside the demo's time budget with the relationship encoder's steps and
/// anchors.
pub const SCENE_POINTS: usize = 512;

/// The scene clouds of one episode.
#[derive(Clone, Debug)]
pub struct SceneClouds {
    /// Frames.
    pub frames: usize,
    /// Points per cloud ([`SCENE_POINTS`]).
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
        let p = SCENE_POINTS;
        let n = episode.points_per_frame();
        let min_points = task.budget.min_points_per_entity;
        let mut clouds = vec![0.0_f32; episode.frames * p * PAIR_FEATURES];
        let mut observed = vec![false; episode.frames];
        let mut accepted: Vec<usize> = Vec::with_capacity(n.max(p));
        for f in 0..episode.frames {
            let xyz = &episode.raw_points[f * n..(f + 1) * n];
            let out = &mut clouds[f * p * PAIR_FEATURES..(f + 1) * p * PAIR_FEATURES];
            observed[f] = scene_cloud(xyz, min_points, one_hot, &mut accepted, out);
        }
        SceneClouds {
            frames: episode.frames,
            points: p,
            clouds,
            observed,
        }
    }
}

/// Writes the scene cloud of one frame, every finite point of `xyz` whatever its label, into
/// `out` (`P * PAIR_FEATURES` values); `false` (and `out` untouched) when the frame has fewer
/// than `min_points` (at least 1) finite points. `accepted` is scratch space.
pub fn scene_cloud(
    xyz: &[[f32; 3]],
    min_points: usize,
    one_hot: f32,
    accepted: &mut Vec<usize>,
    out: &mut [f32],
) -> bool {
    let p = out.len() / PAIR_FEATURES;
    accepted.clear();
    accepted.extend((0..xyz.len()).filter(|&i| xyz[i].iter().all(|v| v.is_finite())));
    let n = accepted.len();
    if n < min_points.max(1) {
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
    /// Smallest distance in bins between an anchor and its negatives
    /// (`encoder.negative_gap_bins`).
    gap: usize,
    /// `[demo][bin] -> frames`.
    frames: Vec<Vec<Vec<usize>>>,
    bin_of: Vec<Vec<usize>>,
}

impl Bins {
    fn new(demos: &[SceneClouds], progress: &[Vec<f32>], tolerance: f32, gap: usize) -> Bins {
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
            gap: gap.max(1),
            frames,
            bin_of,
        }
    }

    /// A frame of `demo` in bin `same` (Some) or in a bin at least `gap` bins from `other`
    /// (Some).
    fn pick(
        &self,
        rng: &mut ChaCha8Rng,
        demo: usize,
        same: Option<usize>,
        other: Option<usize>,
    ) -> Option<usize> {
        let candidates: Vec<&Vec<usize>> = (0..self.bins)
            .filter(|&b| {
                same.is_none_or(|s| s == b) && other.is_none_or(|o| b.abs_diff(o) >= self.gap)
            })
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
    if let Some(d) = demos.iter().position(|d| d.points != SCENE_POINTS) {
        return Err(format!(
            "scene clouds of demonstration {d} have {} points, not {SCENE_POINTS}",
            demos[d].points
        ));
    }
    let ad = device.clone().autodiff();
    let encoder = seeded_init(&ad, seed ^ 0x5ce4_e000, || PairEncoder::new(shapes, &ad));
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x005c_e4e0);
    let bins = Bins::new(demos, progress, tolerance, config.negative_gap_bins);
    let training = TripletTraining {
        config,
        points: SCENE_POINTS,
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

/// Computes the [`Latents`] of `clouds` with the runtime encoder and `weights` (bundle order),
/// the task's network instantiated for [`SCENE_POINTS`] points.
pub fn embed(
    task: &'static TaskTable,
    weights: &[f32],
    clouds: &SceneClouds,
) -> Result<Latents, String> {
    if clouds.points != SCENE_POINTS {
        return Err(format!(
            "scene clouds of {} points; the scene encoder reads {SCENE_POINTS}",
            clouds.points
        ));
    }
    let shapes = Shapes::of(task);
    let layout = shapes.encoder_layout().expect("valid task table");
    let (latent, concat) = latent_widths(task);
    rafail::with_task!(task.name, t => {
        type SceneEncoder = Encoder<
            SCENE_POINTS, { t::KNN_K }, { t::MAX_ENCODER_WIDTH }, { t::ENCODER_CONCAT_WIDTH },
            { t::SHARED_WIDTH }, { t::LATENT_DIM }, { t::ENCODER_PARAMS },
        >;
        let mut encoder = SceneEncoder::boxed(layout, shapes.knn_k as usize).map_err(|e| format!("scene encoder: {e}"))?;
        encoder.set_weights(weights).map_err(|e| format!("scene encoder weights: {e}"))?;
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
    fn scene_cloud_keeps_every_finite_point_whatever_its_label_and_centres() {
        let p = 16;
        let min = 4;
        // Fewer points than P (padded by repetition): entity, background (255) and distractor
        // points alike, and non-finite points, which are dropped.
        let xyz = vec![
            [1.0, 0.0, 0.0],
            [100.0, 0.0, 0.0], // background
            [f32::NAN, 0.0, 0.0],
            [3.0, 0.0, 0.0],
            [f32::INFINITY, 1.0, 1.0],
            [-4.0, 0.0, 0.0], // distractor
        ];
        let mut out = vec![0.0; p * PAIR_FEATURES];
        let mut scratch = Vec::new();
        assert!(scene_cloud(&xyz, min, 0.5, &mut scratch, &mut out));
        let rows: Vec<&[f32]> = out.chunks_exact(PAIR_FEATURES).collect();
        for axis in 0..3 {
            let mean: f32 = rows.iter().map(|r| r[axis]).sum::<f32>() / p as f32;
            assert!(mean.abs() < 1e-4, "axis {axis} centred: {mean}");
        }
        let mut xs: Vec<i64> = rows.iter().map(|r| r[0].round() as i64).collect();
        xs.sort_unstable();
        xs.dedup();
        assert_eq!(
            xs.len(),
            4,
            "the four finite points, background included: {xs:?}"
        );
        let spread = xs.last().unwrap() - xs.first().unwrap();
        assert_eq!(
            spread, 104,
            "the background point at x = 100 is in the cloud"
        );
        assert!(rows.iter().all(|r| r[1] == 0.0 && r[2] == 0.0));
        assert!(
            rows.iter().all(|r| r[3] == 0.5 && r[4] == 0.5),
            "label-free columns"
        );
        // Fewer finite points than the minimum: unobserved, `out` untouched.
        let before = out.clone();
        assert!(!scene_cloud(&xyz[..4], min, 0.5, &mut scratch, &mut out));
        assert_eq!(out, before);
        // Enough points: P distinct samples, the same on every call.
        let many: Vec<[f32; 3]> = (0..3 * p).map(|i| [i as f32, 0.0, 0.0]).collect();
        assert!(scene_cloud(&many, min, 0.5, &mut scratch, &mut out));
        let again = out.clone();
        assert!(scene_cloud(&many, min, 0.5, &mut scratch, &mut out));
        assert_eq!(out, again, "deterministic");
        let mut xs: Vec<i64> = out
            .chunks_exact(PAIR_FEATURES)
            .map(|r| (r[0] * 4.0).round() as i64)
            .collect();
        xs.sort_unstable();
        xs.dedup();
        assert_eq!(xs.len(), p, "sampling without replacement");
    }

    #[test]
    fn scene_clouds_of_a_simulated_frame_hold_background_points() {
        let task = rafail::task("pickplace").unwrap();
        // One frame: 40 points of entity 1 near the origin, 1000 background points at x >= 5.
        let mut raw_points = Vec::new();
        let mut raw_entities = Vec::new();
        for i in 0..1040 {
            let background = i >= 40;
            raw_points.push([
                if background {
                    5.0 + i as f32 * 1e-3
                } else {
                    0.0
                },
                0.0,
                0.0,
            ]);
            raw_entities.push(if background { 255 } else { 1 });
        }
        let episode = EpisodeData {
            episode: 0,
            frames: 1,
            relationships: 0,
            points: 0,
            clouds: Vec::new(),
            observed: Vec::new(),
            features: Vec::new(),
            raw_points,
            raw_entities,
            states: Vec::new(),
            images: None,
            true_progress: None,
            true_importance: None,
        };
        let clouds = SceneClouds::of(task, &episode, 0.5);
        assert_eq!(
            (clouds.points, clouds.observed.clone()),
            (SCENE_POINTS, vec![true])
        );
        // Uniform sampling: about 40/1040 of the points are the entity's (centred at the
        // sample's centroid, so the entity's points are the ones far below it).
        let entity = clouds
            .cloud(0)
            .chunks_exact(PAIR_FEATURES)
            .filter(|r| r[0] < -2.0)
            .count();
        let expected = SCENE_POINTS as f32 * 40.0 / 1040.0;
        assert!(
            (entity as f32 - expected).abs() < 0.5 * expected,
            "{entity} entity points of {SCENE_POINTS}, about {expected} expected"
        );
    }
}
