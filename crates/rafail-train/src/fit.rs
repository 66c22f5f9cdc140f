//! The optimisation loops of the relationship encoder (triplet mining, METHOD.md 2.D), the
//! per-relationship FiLM-RND scorers (2.E) and the auxiliary estimator, on demonstration data
//! labelled by the labelers.

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use firmware_like_runtime::bundle::Shapes;
use firmware_like_runtime::layout::PAIR_FEATURES;
use rafail_labelers::{LossCurve, TrainStep, seeded_init};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::data::EpisodeData;
use crate::encoder::{PairEncoder, cloud_batch, floats, triplet_loss};
use crate::rnd::{Estimator, FilmMlp, Mlp, Rnd, column_stats};

/// Frame-wise labels of one episode from the labelers.
#[derive(Clone, Debug)]
pub struct FrameLabels {
    /// Progress per frame.
    pub progress: Vec<f32>,
    /// Importance `[frame][relationship]`.
    pub importance: Vec<f32>,
}

/// Encoder training settings (`[encoder]` of train.toml).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncoderConfig {
    /// Optimisation steps of the triplet loss. 0 (the default) deploys the encoder at its seeded
    /// initialisation: a fixed random DGCNN, the deeper analogue of RND's own random target.
    /// On the development seeds the triplet-trained encoder (100 steps, the previous default)
    /// detected worse at the same false-alarm rate (docs/results.md): the objective rewards
    /// telling progress bins and relationships apart, not keeping the geometry a failure
    /// changes, and 12 demonstrations are few to learn a representation from.
    pub steps: usize,
    /// Anchors per step (each brings one positive and three negatives: 5 clouds).
    pub anchors: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Triplet margin `m_rel`.
    pub margin: f32,
    /// Augmentation: each cloud is rotated about the vertical axis by a uniform angle in
    /// `[-yaw_deg, yaw_deg]` (relationships are invariant to the robot's yaw around them).
    pub yaw_deg: f32,
    /// Augmentation: Gaussian jitter of every point, metres (depth noise).
    pub jitter_m: f32,
    /// The "other progress" negatives come from progress bins (of the spec's
    /// `training.progress_tolerance`) at least this many bins from the anchor's. 1 (the
    /// default) takes any other bin, the adjacent one included, so a frame at p = 0.101 can be
    /// a negative for an anchor at 0.099; 2 leaves the adjacent bins out.
    pub negative_gap_bins: usize,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        EncoderConfig {
            steps: 0,
            anchors: 8,
            learning_rate: 1e-3,
            margin: 0.2,
            yaw_deg: 10.0,
            jitter_m: 0.002,
            negative_gap_bins: 1,
        }
    }
}

/// RND training settings (`[rnd]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RndConfig {
    /// Optimisation steps per relationship.
    pub steps: usize,
    /// Latents per step.
    pub batch: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Floor of the latent standard deviations used for normalisation.
    pub std_floor: f32,
    /// Half-width of a uniform perturbation added to each training frame's progress label (then
    /// clamped to `[0, 1]`), in progress units; 0 trains on the labels as they are. The
    /// detector conditions on the estimator's progress, not the labeler's: trained on exact
    /// labels, the FiLM predictor can resolve progress more finely than the estimator delivers
    /// it, and every estimation error then raises the score of a successful episode.
    pub progress_jitter: f32,
    /// How strongly the frozen random target depends on progress: the standard deviation, over
    /// progress uniform in [0, 1], of each FiLM scale (mean 1) and shift (mean 0) of the target's
    /// hidden units (`rnd::FilmMlp::random_target`). 0 is the unconditioned target of plain RND,
    /// which the predictor can match everywhere by ignoring progress; then a latent normal at
    /// another stage of the task scores low. The scale is relative to the target's
    /// pre-activations (about 0.6 standard deviations on normalised latents).
    pub target_progress_strength: f32,
    /// Which progress the scorers train on: the labeler's frame labels (`labels`, the paper's),
    /// or the auxiliary estimator's cross-fitted prediction (`estimator`: each demonstration's
    /// frames predicted by the estimator trained on the other calibration folds, as the
    /// detector will see progress on a new episode; needs `split.method = "cross-fit"`). The
    /// FiLM conditioning then learns the progress it is given at run time, estimation error
    /// included. The folds' estimators are then trained before the scorers (their time counts
    /// in the `rnd` stage) and reused by the calibration.
    pub train_progress: TrainProgress,
}

/// The progress the RND scorers train on (`rnd.train_progress`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrainProgress {
    /// The progress labeler's frame labels.
    #[default]
    Labels,
    /// The auxiliary estimator's cross-fitted prediction.
    Estimator,
}

impl Default for RndConfig {
    fn default() -> Self {
        RndConfig {
            steps: 400,
            batch: 256,
            learning_rate: 1e-3,
            std_floor: 1e-3,
            progress_jitter: 0.0,
            target_progress_strength: 0.0,
            train_progress: TrainProgress::Labels,
        }
    }
}

/// Estimator training settings (`[estimator]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EstimatorConfig {
    /// Optimisation steps.
    pub steps: usize,
    /// Frames per step.
    pub batch: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Floor of the feature standard deviations.
    pub std_floor: f32,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        EstimatorConfig {
            steps: 1500,
            batch: 128,
            learning_rate: 2e-3,
            std_floor: 1e-3,
        }
    }
}

/// One sample: episode (index into the training slice), frame, relationship.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Sample {
    demo: usize,
    frame: usize,
    rel: usize,
}

/// Frames per (demo, relationship, progress bin) where the relationship is observed.
struct BinIndex {
    bins: usize,
    /// Smallest distance in bins between an anchor and its "other progress" negatives.
    gap: usize,
    relationships: usize,
    /// `[demo][rel][bin] -> frames`.
    frames: Vec<Vec<Vec<Vec<usize>>>>,
    bin_of: Vec<Vec<usize>>,
}

impl BinIndex {
    fn new(demos: &[EpisodeData], labels: &[FrameLabels], tolerance: f32, gap: usize) -> BinIndex {
        let bins = (1.0 / tolerance).ceil().max(1.0) as usize;
        let relationships = demos.first().map_or(0, |d| d.relationships);
        let mut frames = vec![vec![vec![Vec::new(); bins]; relationships]; demos.len()];
        let mut bin_of = Vec::new();
        for (d, (demo, label)) in demos.iter().zip(labels).enumerate() {
            let of: Vec<usize> = label
                .progress
                .iter()
                .map(|&p| ((p / tolerance).floor().max(0.0) as usize).min(bins - 1))
                .collect();
            for (t, &b) in of.iter().enumerate() {
                for k in 0..relationships {
                    if demo.is_observed(t, k) {
                        frames[d][k][b].push(t);
                    }
                }
            }
            bin_of.push(of);
        }
        BinIndex {
            bins,
            gap: gap.max(1),
            relationships,
            frames,
            bin_of,
        }
    }

    fn pick(
        &self,
        rng: &mut ChaCha8Rng,
        demo: usize,
        rel: usize,
        same_bin: Option<usize>,
        far_from: Option<usize>,
    ) -> Option<usize> {
        let candidates: Vec<&Vec<usize>> = (0..self.bins)
            .filter(|&b| {
                same_bin.is_none_or(|s| s == b)
                    && far_from.is_none_or(|o| b.abs_diff(o) >= self.gap)
            })
            .map(|b| &self.frames[demo][rel][b])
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

    /// An anchor with its positive and three negatives (the paper's table), or `None` when this
    /// draw has no valid set.
    fn draw(&self, rng: &mut ChaCha8Rng, demos: &[EpisodeData]) -> Option<[Sample; 5]> {
        let n = demos.len();
        let d = rng.random_range(0..n);
        let t = rng.random_range(0..demos[d].frames);
        let k = rng.random_range(0..self.relationships);
        if !demos[d].is_observed(t, k) || n < 2 {
            return None;
        }
        let bin = self.bin_of[d][t];
        let other = |rng: &mut ChaCha8Rng| {
            let o = rng.random_range(0..n - 1);
            if o >= d { o + 1 } else { o }
        };
        // Positive: same relationship, same progress, other demonstration.
        let dp = other(rng);
        let tp = self.pick(rng, dp, k, Some(bin), None)?;
        // Negative 1: other relationship, same demonstration, same frame.
        let others: Vec<usize> = (0..self.relationships)
            .filter(|&j| j != k && demos[d].is_observed(t, j))
            .collect();
        if others.is_empty() {
            return None;
        }
        let k1 = others[rng.random_range(0..others.len())];
        // Negative 2: same relationship, other progress (`gap` bins or more away), same
        // demonstration.
        let t2 = self.pick(rng, d, k, None, Some(bin))?;
        // Negative 3: same relationship, other progress, other demonstration.
        let d3 = other(rng);
        let t3 = self.pick(rng, d3, k, None, Some(bin))?;
        Some([
            Sample {
                demo: d,
                frame: t,
                rel: k,
            },
            Sample {
                demo: dp,
                frame: tp,
                rel: k,
            },
            Sample {
                demo: d,
                frame: t,
                rel: k1,
            },
            Sample {
                demo: d,
                frame: t2,
                rel: k,
            },
            Sample {
                demo: d3,
                frame: t3,
                rel: k,
            },
        ])
    }
}

/// Rows `batch` of the row-major `src` (`width` values per row) as a `[batch, width]` tensor.
/// `x` as a tensor on `device` (without autodiff history).
fn on_device(x: Tensor<2>, device: &Device) -> Tensor<2> {
    Tensor::<2>::from_data(x.into_data(), device)
}

fn batch_rows(src: &[f32], width: usize, batch: &[usize], device: &Device) -> Tensor<2> {
    let rows: Vec<f32> = batch
        .iter()
        .flat_map(|&i| src[i * width..(i + 1) * width].iter().copied())
        .collect();
    Tensor::<2>::from_data(TensorData::new(rows, [batch.len(), width]), device)
}

/// A finished optimisation step: its loss on the curve and to the caller's progress.
fn record_step(
    curve: &mut LossCurve,
    on_step: &mut dyn FnMut(TrainStep),
    step: usize,
    total_steps: usize,
    loss: f32,
) {
    curve.total.push(loss);
    on_step(TrainStep {
        step: step + 1,
        total_steps,
        loss,
    });
}

/// The encoder's training augmentation of one cloud (`PAIR_FEATURES` per point): a random yaw
/// in `[-yaw_deg, yaw_deg]` about the vertical axis and Gaussian jitter of `jitter_m`.
pub fn augment(cloud: &mut [f32], rng: &mut ChaCha8Rng, config: &EncoderConfig) {
    let angle = (config.yaw_deg.to_radians()) * (2.0 * rng.random::<f32>() - 1.0);
    let (s, c) = angle.sin_cos();
    let jitter = Normal::new(0.0_f32, config.jitter_m.max(0.0)).expect("finite jitter");
    for p in cloud.chunks_exact_mut(PAIR_FEATURES) {
        let (x, y) = (p[0], p[1]);
        p[0] = c * x - s * y;
        p[1] = s * x + c * y;
        if config.jitter_m > 0.0 {
            for v in &mut p[..3] {
                *v += jitter.sample(rng);
            }
        }
    }
}

/// Trains the relationship encoder with the importance-weighted triplet loss.
#[allow(clippy::too_many_arguments)]
pub fn train_encoder(
    device: &Device,
    shapes: &Shapes,
    demos: &[EpisodeData],
    labels: &[FrameLabels],
    tolerance: f32,
    config: &EncoderConfig,
    seed: u64,
    on_step: &mut dyn FnMut(TrainStep),
) -> Result<(PairEncoder, LossCurve), String> {
    if demos.len() < 2 {
        return Err(format!(
            "the encoder's triplets need at least 2 training demonstrations (got {})",
            demos.len()
        ));
    }
    let ad = device.clone().autodiff();
    let encoder = initial_encoder(&ad, shapes, seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xe4c0_de00);
    let index = BinIndex::new(demos, labels, tolerance, config.negative_gap_bins);
    let mut curve = LossCurve {
        name: "encoder".into(),
        total: Vec::new(),
        components: Vec::new(),
    };
    let training = TripletTraining {
        config,
        points: shapes.points_per_pair as usize,
        exhausted: "cannot find triplets: the demonstrations need the same progress bins in two \
                    demos and another observed relationship per frame (is the progress labeler \
                    degenerate?)",
    };
    let encoder = fit_triplet_encoder(
        encoder,
        &ad,
        &mut rng,
        &training,
        |rng| {
            let set = index.draw(rng, demos)?;
            Some(set.map(|s| {
                let importance = labels[s.demo].importance[s.frame * index.relationships + s.rel];
                (demos[s.demo].cloud(s.frame, s.rel), importance)
            }))
        },
        |step, loss| record_step(&mut curve, on_step, step, config.steps, loss),
    )?;
    Ok((encoder, curve))
}

/// The relationship encoder's seeded initialisation on `device`: where [`train_encoder`] starts
/// from, and (in inference mode, [`untrained_encoder`]) the untrained-encoder variant.
fn initial_encoder(device: &Device, shapes: &Shapes, seed: u64) -> PairEncoder {
    seeded_init(device, seed, || PairEncoder::new(shapes, device))
}

/// The relationship encoder [`train_encoder`] would start from with `seed`, untrained, for
/// inference: what the untrained-encoder variant scores with.
pub fn untrained_encoder(device: &Device, shapes: &Shapes, seed: u64) -> PairEncoder {
    initial_encoder(&device.clone().autodiff(), shapes, seed).valid()
}

/// How [`fit_triplet_encoder`] trains, besides the data.
#[derive(Clone, Copy, Debug)]
pub struct TripletTraining<'a> {
    /// Steps, anchors per step, learning rate, margin, augmentation.
    pub config: &'a EncoderConfig,
    /// Points per cloud.
    pub points: usize,
    /// The error when `1000 * anchors` draws did not fill one step's anchors.
    pub exhausted: &'a str,
}

/// The triplet optimisation loop shared by the relationship encoder and the Scene ablation's
/// encoder: every step draws `anchors` sets of `ROLES` clouds with their importance weights
/// (anchor, positive, then `ROLES - 2` negatives; `draw` returns `None` for a failed try),
/// augments every cloud (role-major order), and takes one Adam step on the weighted triplet
/// loss (`encoder::triplet_loss`). `on_step(step, loss)` follows each step. Returns the trained
/// encoder for inference.
pub fn fit_triplet_encoder<'d, const ROLES: usize>(
    mut encoder: PairEncoder,
    autodiff: &Device,
    rng: &mut ChaCha8Rng,
    training: &TripletTraining<'_>,
    mut draw: impl FnMut(&mut ChaCha8Rng) -> Option<[(&'d [f32], f32); ROLES]>,
    mut on_step: impl FnMut(usize, f32),
) -> Result<PairEncoder, String> {
    // An anchor, a positive and at least one negative.
    const { assert!(ROLES >= 3) };
    let config = training.config;
    let mut optim = AdamConfig::new().init();
    for step in 0..config.steps {
        let mut sets = Vec::with_capacity(config.anchors);
        let mut tries = 0;
        while sets.len() < config.anchors {
            tries += 1;
            if tries > 1000 * config.anchors.max(1) {
                return Err(training.exhausted.to_string());
            }
            if let Some(set) = draw(rng) {
                sets.push(set);
            }
        }
        // Cloud order: role-major (all anchors, all positives, then each negative).
        let mut clouds: Vec<Vec<f32>> = Vec::with_capacity(ROLES * sets.len());
        let mut weights = Vec::with_capacity(ROLES * sets.len());
        for role in 0..ROLES {
            for set in &sets {
                let (cloud, weight) = set[role];
                let mut cloud = cloud.to_vec();
                augment(&mut cloud, rng, config);
                clouds.push(cloud);
                weights.push(weight);
            }
        }
        let refs: Vec<&[f32]> = clouds.iter().map(Vec::as_slice).collect();
        let z = encoder.forward(cloud_batch(&refs, training.points, autodiff));
        let b = sets.len();
        let negatives = ROLES - 2;
        let latent = z.dims()[1];
        let r = Tensor::<1>::from_data(TensorData::new(weights, [ROLES * b]), autodiff);
        let anchor = z.clone().narrow(0, 0, b);
        let positive = z.clone().narrow(0, b, b);
        let negative = z
            .narrow(0, 2 * b, negatives * b)
            .reshape([negatives, b, latent])
            .swap_dims(0, 1);
        let r_neg = r
            .clone()
            .narrow(0, 2 * b, negatives * b)
            .reshape([negatives, b])
            .swap_dims(0, 1);
        let loss = triplet_loss(
            anchor,
            positive,
            negative,
            r.clone().narrow(0, 0, b),
            r.narrow(0, b, b),
            r_neg,
            config.margin,
        );
        let value = floats(loss.clone())[0];
        let grads = GradientsParams::from_grads(loss.backward(), &encoder);
        encoder = optim.step(config.learning_rate, encoder, grads);
        on_step(step, value);
    }
    Ok(encoder.valid())
}

/// Latents `[frame][relationship][L]` of an episode (zeros where unobserved), computed with the
/// encoder in inference mode.
pub fn embed(encoder: &PairEncoder, demo: &EpisodeData, device: &Device) -> Vec<f32> {
    let latent = encoder.latent.weight.val().dims()[1];
    let r = demo.relationships;
    let mut out = vec![0.0_f32; demo.frames * r * latent];
    let todo: Vec<(usize, usize)> = (0..demo.frames)
        .flat_map(|t| (0..r).map(move |k| (t, k)))
        .filter(|&(t, k)| demo.is_observed(t, k))
        .collect();
    for chunk in todo.chunks(64) {
        let refs: Vec<&[f32]> = chunk.iter().map(|&(t, k)| demo.cloud(t, k)).collect();
        let z = floats(encoder.forward(cloud_batch(&refs, demo.points, device)));
        for (i, &(t, k)) in chunk.iter().enumerate() {
            let at = (t * r + k) * latent;
            out[at..at + latent].copy_from_slice(&z[i * latent..(i + 1) * latent]);
        }
    }
    out
}

/// All relationships' predictors, trained together (one optimiser step updates every one, each
/// on its own relationship's minibatch; the losses are independent, so this equals training
/// them one after the other at a fraction of the per-step overhead).
#[derive(Module, Debug)]
struct Predictors {
    nets: Vec<FilmMlp>,
}

/// Trains one FiLM-RND per relationship on the training latents and their progress labels.
/// `latents[d]` is the `[frame][relationship][L]` latent array of `demos[d]`.
#[allow(clippy::too_many_arguments)]
pub fn train_rnds(
    device: &Device,
    shapes: &Shapes,
    demos: &[EpisodeData],
    latents: &[Vec<f32>],
    labels: &[FrameLabels],
    config: &RndConfig,
    seed: u64,
    on_step: &mut dyn FnMut(TrainStep),
) -> Result<(Vec<Rnd>, LossCurve), String> {
    let latent = shapes.latent_dim as usize;
    let r = shapes.relationships as usize;
    let widths: Vec<usize> = shapes.rnd_widths.iter().map(|&w| w as usize).collect();
    let output = shapes.rnd_output_dim as usize;
    let film = shapes.film_width as usize;
    let ad = device.clone().autodiff();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0052_4e44);
    let mut curve = LossCurve {
        name: "rnd".into(),
        total: Vec::with_capacity(config.steps),
        components: Vec::new(),
    };
    // Per relationship: the scaffold (normalisation, frozen target), normalised latents, the
    // target's outputs on them at their progress labels (fixed, computed once without autodiff;
    // with progress jitter the target runs on each minibatch instead) and the labels.
    let mut scaffolds = Vec::with_capacity(r);
    let mut data = Vec::with_capacity(r);
    for k in 0..r {
        let (z, p) = observed_frames(demos, latents, labels, r, k, latent);
        let n = p.len();
        if n == 0 {
            return Err(format!(
                "relationship {k} is never observed in the training demonstrations"
            ));
        }
        let (mean, std) = column_stats(&z, latent, config.std_floor);
        // The scaffold's predictor is a placeholder (replaced by the trained one, never drawn).
        let target_seed = seed ^ 0x52_4e44 ^ ((k as u64) << 32);
        let mut film_rng = ChaCha8Rng::seed_from_u64(target_seed ^ 0xf1_1a00);
        let scaffold = Rnd {
            mean,
            std,
            target: seeded_init(device, target_seed, || {
                FilmMlp::random_target(
                    latent,
                    &widths,
                    output,
                    film,
                    config.target_progress_strength,
                    &mut film_rng,
                    device,
                )
            }),
            predictor: FilmMlp::new(latent, &widths, output, film, device),
        };
        let all_z = Tensor::<2>::from_data(TensorData::new(z, [n, latent]), device);
        let u = scaffold.normalise(all_z);
        let labels = Tensor::<2>::from_data(TensorData::new(p.clone(), [n, 1]), device);
        let t = floats(scaffold.target.forward(u.clone(), labels));
        data.push((floats(u), t, p));
        scaffolds.push(scaffold);
    }
    let mut predictors = seeded_init(&ad, seed ^ 0x52_4e45, || Predictors {
        nets: (0..r)
            .map(|_| FilmMlp::new(latent, &widths, output, film, &ad))
            .collect(),
    });
    let mut optim = AdamConfig::new().init();
    for step in 0..config.steps {
        let mut loss: Option<Tensor<1>> = None;
        for ((net, (u_all, t_all, p)), scaffold) in
            predictors.nets.iter().zip(&data).zip(&scaffolds)
        {
            let n = p.len();
            let batch: Vec<usize> = (0..config.batch.min(n))
                .map(|_| rng.random_range(0..n))
                .collect();
            let u = batch_rows(u_all, latent, &batch, &ad);
            let (t, prog) = if config.progress_jitter > 0.0 {
                let jittered: Vec<f32> = batch
                    .iter()
                    .map(|&i| {
                        let offset = config.progress_jitter * (2.0 * rng.random::<f32>() - 1.0);
                        (p[i] + offset).clamp(0.0, 1.0)
                    })
                    .collect();
                let prog =
                    Tensor::<2>::from_data(TensorData::new(jittered, [batch.len(), 1]), device);
                let t = scaffold
                    .target
                    .forward(batch_rows(u_all, latent, &batch, device), prog.clone());
                (on_device(t, &ad), on_device(prog, &ad))
            } else {
                (
                    batch_rows(t_all, output, &batch, &ad),
                    batch_rows(p, 1, &batch, &ad),
                )
            };
            let l = crate::rnd::rnd_score(t, net.forward(u, prog)).mean();
            loss = Some(match loss {
                None => l,
                Some(sum) => sum + l,
            });
        }
        let loss = loss.expect("at least one relationship");
        let value = floats(loss.clone())[0] / r as f32;
        let grads = GradientsParams::from_grads(loss.backward(), &predictors);
        predictors = optim.step(config.learning_rate, predictors, grads);
        record_step(&mut curve, on_step, step, config.steps, value);
    }
    let predictors = predictors.valid();
    let rnds = scaffolds
        .into_iter()
        .zip(predictors.nets)
        .map(|(scaffold, predictor)| Rnd {
            predictor,
            ..scaffold
        })
        .collect();
    Ok((rnds, curve))
}

/// Relationship `k`'s latents (rows of `latent`) and progress labels over the frames of `demos`
/// where both its entities were observed: what its RND trains on and is scaled on.
fn observed_frames(
    demos: &[EpisodeData],
    latents: &[Vec<f32>],
    labels: &[FrameLabels],
    r: usize,
    k: usize,
    latent: usize,
) -> (Vec<f32>, Vec<f32>) {
    let mut z = Vec::new();
    let mut p = Vec::new();
    for ((demo, lat), label) in demos.iter().zip(latents).zip(labels) {
        for t in 0..demo.frames {
            if demo.is_observed(t, k) {
                z.extend_from_slice(&lat[(t * r + k) * latent..][..latent]);
                p.push(label.progress[t]);
            }
        }
    }
    (z, p)
}

/// Per relationship, the scores of `rnds` on every observed frame of `demos` with their
/// latents (`[frame][relationship][L]`, as for [`train_rnds`]) and progress labels: the frames
/// the scorers were trained on when these are their training demonstrations. The detector
/// rule's scales are a quantile of them (`conformal::training_scale`); no replay needed.
pub fn training_scores(
    device: &Device,
    rnds: &[Rnd],
    demos: &[EpisodeData],
    latents: &[Vec<f32>],
    labels: &[FrameLabels],
) -> Vec<Vec<f32>> {
    let r = rnds.len();
    rnds.iter()
        .enumerate()
        .map(|(k, rnd)| {
            let latent = rnd.mean.len();
            let (z, p) = observed_frames(demos, latents, labels, r, k, latent);
            let n = p.len();
            if n == 0 {
                return Vec::new();
            }
            let z = Tensor::<2>::from_data(TensorData::new(z, [n, latent]), device);
            let p = Tensor::<2>::from_data(TensorData::new(p, [n, 1]), device);
            floats(rnd.score(z, p))
        })
        .collect()
}

/// Latents `[frame][relationship][L]` of an episode (zeros where unobserved) computed by the
/// runtime's own encoder with the exported `weights` (bundle order): the latents the detector
/// will see, and much faster than burn's inference path (the parity test shows they agree).
pub fn embed_native(
    task: &'static firmware_like_runtime::tables::TaskTable,
    weights: &[f32],
    demo: &EpisodeData,
) -> Result<Vec<f32>, String> {
    let shapes = Shapes::of(task);
    let layout = shapes.encoder_layout().expect("valid task table");
    let latent = shapes.latent_dim as usize;
    let r = demo.relationships;
    rafail::with_task!(task.name, t => {
        let mut encoder = t::Encoder::boxed(layout, shapes.knn_k as usize).map_err(|e| format!("{e}"))?;
        encoder.set_weights(weights).map_err(|e| {
            format!("the trained encoder cannot be loaded: {e} (training diverged: are the store's coordinates in metres, and is the learning rate sane?)")
        })?;
        // The CPU's widest kernels: every level gives bit-identical latents.
        encoder.set_simd_level(firmware_like_runtime::SimdLevel::detect());
        let mut out = vec![0.0_f32; demo.frames * r * latent];
        for f in 0..demo.frames {
            for k in 0..r {
                if !demo.is_observed(f, k) {
                    continue;
                }
                for (row, chunk) in encoder.cloud_mut().iter_mut().zip(demo.cloud(f, k).chunks_exact(PAIR_FEATURES)) {
                    row.copy_from_slice(chunk);
                }
                let at = (f * r + k) * latent;
                out[at..at + latent].copy_from_slice(encoder.forward());
            }
        }
        Ok(out)
    }, _ => Err(format!("task `{}` is not compiled into this build", task.name)))
}

/// The progress `estimator` predicts on every frame of `demo`, held at its running maximum when
/// `monotone` (the detector's `monotone_progress`).
pub fn estimated_progress(
    device: &Device,
    estimator: &Estimator,
    demo: &EpisodeData,
    r: usize,
    monotone: bool,
) -> Vec<f32> {
    let d = estimator.mean.len();
    let x = Tensor::<2>::from_data(
        TensorData::new(demo.features.clone(), [demo.frames, d]),
        device,
    );
    let out = floats(estimator.forward(x));
    let mut highest = f32::NEG_INFINITY;
    out.chunks_exact(r + 1)
        .map(|row| {
            let p = row[r];
            if monotone {
                highest = highest.max(p);
                highest
            } else {
                p
            }
        })
        .collect()
}

/// Trains the auxiliary estimator with MSE on the labelers' frame-wise outputs.
pub fn train_estimator(
    device: &Device,
    shapes: &Shapes,
    demos: &[EpisodeData],
    labels: &[FrameLabels],
    config: &EstimatorConfig,
    seed: u64,
    on_step: &mut dyn FnMut(TrainStep),
) -> Result<(Estimator, LossCurve), String> {
    let r = shapes.relationships as usize;
    let d = firmware_like_runtime::layout::aux_inputs(shapes.entities as usize);
    let widths: Vec<usize> = shapes.aux_widths.iter().map(|&w| w as usize).collect();
    let mut x = Vec::new();
    let mut y = Vec::new();
    for (demo, label) in demos.iter().zip(labels) {
        x.extend_from_slice(&demo.features);
        for t in 0..demo.frames {
            y.extend_from_slice(&label.importance[t * r..(t + 1) * r]);
            y.push(label.progress[t]);
        }
    }
    let n = y.len() / (r + 1);
    if n == 0 {
        return Err("no training frames for the estimator".into());
    }
    let (mean, std) = column_stats(&x, d, config.std_floor);
    let ad = device.clone().autodiff();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x00a0_c5e5);
    let mut net = Estimator {
        mean,
        std,
        mlp: seeded_init(&ad, seed ^ 0xa0c5, || Mlp::new(d, &widths, r + 1, &ad)),
    };
    let mut optim = AdamConfig::new().init();
    let mut curve = LossCurve {
        name: "estimator".into(),
        total: Vec::new(),
        components: Vec::new(),
    };
    for step in 0..config.steps {
        let batch: Vec<usize> = (0..config.batch.min(n))
            .map(|_| rng.random_range(0..n))
            .collect();
        let xs = batch_rows(&x, d, &batch, &ad);
        let ys = batch_rows(&y, r + 1, &batch, &ad);
        let loss = (net.forward(xs) - ys).square().mean();
        let value = floats(loss.clone())[0];
        let grads = GradientsParams::from_grads(loss.backward(), &net.mlp);
        net.mlp = optim.step(config.learning_rate, net.mlp, grads);
        record_step(&mut curve, on_step, step, config.steps, value);
    }
    net.mlp = net.mlp.valid();
    Ok((net, curve))
}

#[cfg(test)]
mod tests {
    use burn::module::Param;

    use super::*;

    /// An estimator of one feature whose progress output is `sigmoid(feature)` (importance 0.5).
    fn identity_progress_estimator(device: &Device) -> Estimator {
        let mut mlp = Mlp::new(1, &[], 2, device);
        let layer = &mut mlp.layers[0];
        layer.weight = Param::from_tensor(Tensor::<2>::from_data(
            TensorData::new(vec![0.0_f32, 1.0], [1, 2]),
            device,
        ));
        layer.bias = Some(Param::from_tensor(Tensor::<1>::zeros([2], device)));
        Estimator {
            mean: vec![0.0],
            std: vec![1.0],
            mlp,
        }
    }

    fn episode(features: Vec<f32>) -> EpisodeData {
        EpisodeData {
            episode: 0,
            frames: features.len(),
            relationships: 1,
            points: 0,
            clouds: Vec::new(),
            observed: Vec::new(),
            features,
            raw_points: Vec::new(),
            raw_entities: Vec::new(),
            states: Vec::new(),
            images: None,
            true_progress: None,
            true_importance: None,
        }
    }

    /// Two demonstrations of 20 frames, one relationship observed everywhere, progress rising
    /// linearly over 10 bins of 0.1 (two frames per bin).
    fn binned_demos() -> (Vec<EpisodeData>, Vec<FrameLabels>) {
        let frames = 20;
        let demo = |episode| EpisodeData {
            episode,
            observed: vec![true; frames],
            ..episode_of(frames)
        };
        let labels = FrameLabels {
            progress: (0..frames)
                .map(|t| (t as f32 + 0.5) / frames as f32)
                .collect(),
            importance: vec![1.0; frames],
        };
        (vec![demo(0), demo(1)], vec![labels.clone(), labels])
    }

    fn episode_of(frames: usize) -> EpisodeData {
        EpisodeData {
            frames,
            ..episode(vec![0.0; frames])
        }
    }

    #[test]
    fn other_progress_negatives_keep_the_gap_from_the_anchors_bin() {
        let (demos, labels) = binned_demos();
        for gap in [1, 2, 3] {
            let index = BinIndex::new(&demos, &labels, 0.1, gap);
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let mut distances = std::collections::BTreeSet::new();
            for _ in 0..2000 {
                let anchor_bin = rng.random_range(0..index.bins);
                let frame = index
                    .pick(&mut rng, 1, 0, None, Some(anchor_bin))
                    .expect("a far bin has frames");
                let bin = index.bin_of[1][frame];
                distances.insert(bin.abs_diff(anchor_bin));
            }
            assert_eq!(distances.first(), Some(&gap), "gap {gap}: {distances:?}");
            assert_eq!(distances.last(), Some(&9), "gap {gap}: {distances:?}");
        }
    }

    #[test]
    fn estimated_progress_is_the_estimators_and_holds_its_maximum_when_monotone() {
        let device = Device::flex();
        let estimator = identity_progress_estimator(&device);
        let demo = episode(vec![0.0, 2.0, -1.0, 3.0]);
        let sigmoid = |x: f32| 1.0 / (1.0 + (-x).exp());
        let raw = estimated_progress(&device, &estimator, &demo, 1, false);
        let expected = [sigmoid(0.0), sigmoid(2.0), sigmoid(-1.0), sigmoid(3.0)];
        for (got, want) in raw.iter().zip(expected) {
            assert!((got - want).abs() < 1e-6, "{raw:?}");
        }
        let held = estimated_progress(&device, &estimator, &demo, 1, true);
        assert_eq!(held[2], raw[1], "the running maximum holds through the dip");
        assert_eq!([held[0], held[1], held[3]], [raw[0], raw[1], raw[3]]);
    }
}
