//! The baselines' per-frame OOD scores on a latent (METHOD.md 3), each fitted several times at
//! once ("fits": one per cross-fitting fold plus the deployed one), every fit on its own
//! training rows:
//!
//! - [`RndBank`]: FIPER-style RND. Target and predictor are ReLU MLPs with orthogonal weights
//!   (gain `sqrt(2)`) and zero biases; the target is frozen (its outputs on the training rows
//!   are computed once); the predictor minimises the mean squared difference with AdamW; the
//!   score is the L2 distance `||target(u) - predictor(u)||_2` of the standardised latent `u`.
//! - [`FlowBank`]: flow matching as in FAIL-Detect. With `x0` a standardised training latent,
//!   `eps ~ N(0, I)` and `t ~ U(0, 1)`: `x_t = x0 + t (eps - x0)`, and the velocity MLP
//!   `v(x, t)` regresses the target velocity `eps - x0` (mean squared error). One Euler step of
//!   the flow from `t = 0` to `t = 1` maps a latent `x` to `z = x + v(x, 0)`.
//!   - logpZO: `||z||^2`, summed over dimensions.
//!   - logpO (FAIL-Detect's `logpO_UQ`, negated as its evaluation negates it): the negative
//!     log-density of that one-step change of variables, `-log N(z; 0, I) - log|det(I +
//!     dv/dx)|` with the log-determinant taken to first order, the divergence `tr(dv/dx)` at
//!     `t = 0`: `0.5 ||z||^2 + 0.5 D ln(2 pi) - tr(dv/dx)` (`D` the latent width). The trace is
//!     Hutchinson's estimate with `M` seeded Rademacher probes `e_m`, `tr(J) ~ (1/M) sum_m e_m^T
//!     J e_m`, each `J^T e_m` one exact reverse-mode pass (FAIL-Detect: one fixed Gaussian probe
//!     and a finite difference `(v(x + sigma e) - v(x)) / sigma`; both estimators are unbiased,
//!     Rademacher probes have the smaller variance and are exact on a diagonal Jacobian).
//!     Near the training data a well-fitted field is `v(x, 0) ~ -x` (the target `eps - x0` at
//!     `t = 0` has mean `-x0`), whose divergence is the constant `-D`: there logpO is about half
//!     logpZO plus a constant, and only away from the data does the divergence move.
//! - [`PcaKmeans`]: PCA (centred, `components` dimensions, linfa's truncated SVD) and KMeans
//!   (linfa, k-means++, fixed seed) in the PCA space; score = Euclidean distance to the nearest
//!   centroid.
//!
//! Standardisation ([`Standardiser`]) uses each fit's own training rows. The Scene row's
//! FiLM-RND is RAFAIL's own code (`rafail_train::fit::train_rnds`), see [`crate::fit`].

use burn::module::{Module, Param};
use burn::nn::{Initializer, LinearConfig};
use burn::optim::{AdamConfig, AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use linfa::DatasetBase;
use linfa::traits::{Fit, Predict};
use linfa_clustering::KMeans;
use linfa_reduction::Pca;
use ndarray::Array2;
use rafail_labelers::seeded_init;
use rafail_train::encoder::floats;
use rafail_train::rnd::{Mlp, column_stats};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::{FlowConfig, GlobalRndConfig, PcaKmeansConfig};

/// Rows scored per batch.
const CHUNK: usize = 512;

/// Per-dimension standardisation `(x - mean) / std`, `std` floored.
#[derive(Clone, Debug, PartialEq)]
pub struct Standardiser {
    /// Means.
    pub mean: Vec<f32>,
    /// Standard deviations (floored).
    pub std: Vec<f32>,
}

impl Standardiser {
    /// The statistics of `rows` (`width` values each).
    pub fn of(rows: &[f32], width: usize, floor: f32) -> Standardiser {
        let (mean, std) = column_stats(rows, width, floor);
        Standardiser { mean, std }
    }

    /// `rows` standardised.
    pub fn apply(&self, rows: &[f32]) -> Vec<f32> {
        let w = self.mean.len();
        let mut out = rows.to_vec();
        for row in out.chunks_exact_mut(w) {
            for ((v, m), s) in row.iter_mut().zip(&self.mean).zip(&self.std) {
                *v = (*v - m) / s;
            }
        }
        out
    }
}

fn rows_tensor(rows: &[f32], width: usize, device: &Device) -> Tensor<2> {
    Tensor::from_data(
        TensorData::new(rows.to_vec(), [rows.len() / width, width]),
        device,
    )
}

fn batch(rows: &[f32], width: usize, pick: &[usize], device: &Device) -> Tensor<2> {
    let data: Vec<f32> = pick
        .iter()
        .flat_map(|&i| rows[i * width..(i + 1) * width].iter().copied())
        .collect();
    Tensor::from_data(TensorData::new(data, [pick.len(), width]), device)
}

/// An MLP with orthogonal weights (gain `sqrt(2)`) and zero biases.
fn orthogonal_mlp(input: usize, hidden: &[usize], output: usize, device: &Device) -> Mlp {
    let mut layers = Vec::new();
    let mut fan_in = input;
    for &h in hidden.iter().chain([&output]) {
        let mut layer = LinearConfig::new(fan_in, h)
            .with_initializer(Initializer::Orthogonal {
                gain: std::f64::consts::SQRT_2,
            })
            .with_bias(false)
            .init(device);
        layer.bias = Some(Param::from_tensor(Tensor::<1>::zeros([h], device)));
        layers.push(layer);
        fan_in = h;
    }
    Mlp { layers }
}

/// Networks trained together (one optimiser step updates all; their losses are independent).
#[derive(Module, Debug)]
struct Bank {
    nets: Vec<Mlp>,
}

/// Minibatch indices for every fit.
fn minibatches(rng: &mut ChaCha8Rng, sizes: &[usize], batch: usize) -> Vec<Vec<usize>> {
    sizes
        .iter()
        .map(|&n| (0..batch.min(n)).map(|_| rng.random_range(0..n)).collect())
        .collect()
}

/// How long and in what steps a [`Bank`] trains.
struct Schedule {
    steps: usize,
    batch: usize,
    learning_rate: f64,
}

/// Trains every net of `bank` at once: each step draws one minibatch per fit (of `sizes[i]`
/// training rows), sums the fits' losses `fit_loss(net, fit, minibatch, rng)` (independent, so
/// each net follows its own gradient) and takes one optimiser step. Returns the trained bank
/// and the mean loss per fit at every step.
fn train_bank(
    mut bank: Bank,
    mut optim: ModuleOptimizer,
    schedule: &Schedule,
    sizes: &[usize],
    rng: &mut ChaCha8Rng,
    mut fit_loss: impl FnMut(&Mlp, usize, &[usize], &mut ChaCha8Rng) -> Tensor<1>,
) -> (Bank, Vec<f32>) {
    let mut curve = Vec::with_capacity(schedule.steps);
    for _ in 0..schedule.steps {
        let picks = minibatches(rng, sizes, schedule.batch);
        let mut loss: Option<Tensor<1>> = None;
        for (fit, (net, pick)) in bank.nets.iter().zip(&picks).enumerate() {
            let l = fit_loss(net, fit, pick, rng);
            loss = Some(match loss {
                None => l,
                Some(sum) => sum + l,
            });
        }
        let loss = loss.expect("at least one fit");
        curve.push(floats(loss.clone())[0] / sizes.len() as f32);
        let grads = GradientsParams::from_grads(loss.backward(), &bank);
        bank = optim.step(schedule.learning_rate, bank, grads);
    }
    (bank, curve)
}

/// FIPER-style RND, one per fit.
#[derive(Debug)]
pub struct RndBank {
    /// Per fit.
    pub standardisers: Vec<Standardiser>,
    targets: Vec<Mlp>,
    predictors: Vec<Mlp>,
    /// Mean loss over the fits per step.
    pub curve: Vec<f32>,
}

impl RndBank {
    /// Trains one RND per entry of `fits` (each the raw training rows of that fit, `width`
    /// values per row).
    pub fn fit(
        device: &Device,
        fits: &[Vec<f32>],
        width: usize,
        config: &GlobalRndConfig,
        std_floor: f32,
        seed: u64,
    ) -> Result<RndBank, String> {
        check_fits(fits, width, "RND")?;
        let ad = device.clone().autodiff();
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0f1e_0002);
        let mut standardisers = Vec::new();
        let mut targets = Vec::new();
        let mut data = Vec::new();
        for (fit, rows) in fits.iter().enumerate() {
            let s = Standardiser::of(rows, width, std_floor);
            let u = s.apply(rows);
            let target = seeded_init(device, seed ^ 0x0f1e_0000 ^ ((fit as u64) << 32), || {
                orthogonal_mlp(width, &config.target_widths, config.output, device)
            });
            let t = floats(target.forward(rows_tensor(&u, width, device)));
            data.push((u, t));
            standardisers.push(s);
            targets.push(target);
        }
        let bank = seeded_init(&ad, seed ^ 0x0f1e_0001, || Bank {
            nets: fits
                .iter()
                .map(|_| orthogonal_mlp(width, &config.predictor_widths, config.output, &ad))
                .collect(),
        });
        let optim = AdamWConfig::new()
            .with_weight_decay(config.weight_decay)
            .init();
        let schedule = Schedule {
            steps: config.steps,
            batch: config.batch,
            learning_rate: config.learning_rate,
        };
        let sizes: Vec<usize> = fits.iter().map(|r| r.len() / width).collect();
        let (bank, curve) = train_bank(
            bank,
            optim,
            &schedule,
            &sizes,
            &mut rng,
            |net, fit, pick, _| {
                let (u, t) = &data[fit];
                let x = batch(u, width, pick, &ad);
                let y = batch(t, config.output, pick, &ad);
                (net.forward(x) - y).square().mean()
            },
        );
        Ok(RndBank {
            standardisers,
            targets,
            predictors: bank.valid().nets,
            curve,
        })
    }

    /// Scores of raw `rows` under fit `fit`.
    pub fn score(&self, fit: usize, rows: &[f32], device: &Device) -> Vec<f32> {
        let width = self.standardisers[fit].mean.len();
        let u = self.standardisers[fit].apply(rows);
        let mut out = Vec::with_capacity(rows.len() / width);
        for chunk in u.chunks(CHUNK * width) {
            let x = rows_tensor(chunk, width, device);
            let d = (self.targets[fit].forward(x.clone()) - self.predictors[fit].forward(x))
                .square()
                .sum_dim(1)
                .sqrt();
            out.extend(floats(d));
        }
        out
    }
}

fn check_fits(fits: &[Vec<f32>], width: usize, what: &str) -> Result<(), String> {
    if fits.is_empty() {
        return Err(format!("{what}: nothing to fit"));
    }
    if let Some(i) = fits.iter().position(|r| r.len() < width) {
        return Err(format!(
            "{what}: fit {i} has no training frames (a fold left no observed scene)"
        ));
    }
    Ok(())
}

/// The flow-matching velocity networks, one per fit (logpZO and logpO).
#[derive(Debug)]
pub struct FlowBank {
    /// Per fit.
    pub standardisers: Vec<Standardiser>,
    /// Trained on the autodiff device (logpO differentiates through them).
    bank: Bank,
    width: usize,
    probes: usize,
    seed: u64,
    /// Mean loss over the fits per step.
    pub curve: Vec<f32>,
}

/// `[x, t]` as the velocity network's input.
fn with_time(x: Tensor<2>, t: Tensor<2>) -> Tensor<2> {
    Tensor::cat(vec![x, t], 1)
}

impl FlowBank {
    /// Trains one velocity network per entry of `fits`.
    pub fn fit(
        device: &Device,
        fits: &[Vec<f32>],
        width: usize,
        config: &FlowConfig,
        std_floor: f32,
        seed: u64,
    ) -> Result<FlowBank, String> {
        check_fits(fits, width, "flow matching")?;
        let ad = device.clone().autodiff();
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xf10e_0002);
        let standardisers: Vec<Standardiser> = fits
            .iter()
            .map(|rows| Standardiser::of(rows, width, std_floor))
            .collect();
        let data: Vec<Vec<f32>> = fits
            .iter()
            .zip(&standardisers)
            .map(|(rows, s)| s.apply(rows))
            .collect();
        let bank = seeded_init(&ad, seed ^ 0xf10e_0001, || Bank {
            nets: fits
                .iter()
                .map(|_| Mlp::new(width + 1, &config.widths, width, &ad))
                .collect(),
        });
        let schedule = Schedule {
            steps: config.steps,
            batch: config.batch,
            learning_rate: config.learning_rate,
        };
        let sizes: Vec<usize> = fits.iter().map(|r| r.len() / width).collect();
        let optim = AdamConfig::new().init();
        let (bank, curve) = train_bank(
            bank,
            optim,
            &schedule,
            &sizes,
            &mut rng,
            |net, fit, pick, rng| {
                let b = pick.len();
                let x0 = batch(&data[fit], width, pick, &ad);
                let eps: Vec<f32> = (0..b * width).map(|_| StandardNormal.sample(rng)).collect();
                let eps = Tensor::<2>::from_data(TensorData::new(eps, [b, width]), &ad);
                let t: Vec<f32> = (0..b).map(|_| rng.random::<f32>()).collect();
                let t = Tensor::<2>::from_data(TensorData::new(t, [b, 1]), &ad);
                let velocity = eps - x0.clone();
                let xt = x0 + velocity.clone() * t.clone();
                (net.forward(with_time(xt, t)) - velocity).square().mean()
            },
        );
        Ok(FlowBank {
            standardisers,
            bank,
            width,
            probes: config.probes,
            seed,
            curve,
        })
    }

    /// logpZO scores of raw `rows` under fit `fit`: `||x + v(x, 0)||^2`.
    pub fn logpzo(&self, fit: usize, rows: &[f32], device: &Device) -> Vec<f32> {
        let w = self.width;
        let net = self.bank.nets[fit].clone().valid();
        let u = self.standardisers[fit].apply(rows);
        let mut out = Vec::with_capacity(rows.len() / w);
        for chunk in u.chunks(CHUNK * w) {
            let x = rows_tensor(chunk, w, device);
            let b = x.dims()[0];
            let z = x.clone() + net.forward(with_time(x, Tensor::zeros([b, 1], device)));
            out.extend(floats(z.square().sum_dim(1)));
        }
        out
    }

    /// logpO scores of raw `rows` under fit `fit`: `0.5 ||z||^2 + 0.5 D ln(2 pi) - tr(dv/dx)`
    /// with `z = x + v(x, 0)` and the trace by Hutchinson's estimator (see the module docs). The
    /// probes are drawn in row order from a generator seeded by the bank's seed: the same rows
    /// give the same scores.
    pub fn logpo(&self, fit: usize, rows: &[f32], device: &Device) -> Vec<f32> {
        let w = self.width;
        let m = self.probes;
        let ad = device.clone().autodiff();
        let net = &self.bank.nets[fit];
        let u = self.standardisers[fit].apply(rows);
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ 0x10e0_0003);
        // -log N(z; 0, I) = 0.5 ||z||^2 + 0.5 D ln(2 pi).
        let normaliser = 0.5 * w as f32 * (2.0 * std::f32::consts::PI).ln();
        let mut out = Vec::with_capacity(rows.len() / w);
        for chunk in u.chunks((CHUNK / m).max(1) * w) {
            let b = chunk.len() / w;
            // Every row repeated M times, each copy with its own probe.
            let mut repeated = Vec::with_capacity(m * chunk.len());
            for row in chunk.chunks_exact(w) {
                for _ in 0..m {
                    repeated.extend_from_slice(row);
                }
            }
            let probes: Vec<f32> = (0..m * b * w)
                .map(|_| if rng.random::<bool>() { 1.0 } else { -1.0 })
                .collect();
            let x =
                Tensor::<2>::from_data(TensorData::new(repeated, [m * b, w]), &ad).require_grad();
            let e_ad = Tensor::<2>::from_data(TensorData::new(probes.clone(), [m * b, w]), &ad);
            let v = net.forward(with_time(x.clone(), Tensor::zeros([m * b, 1], &ad)));
            let z2 = floats((x.clone() + v.clone()).detach().square().sum_dim(1));
            let grads = (v * e_ad).sum().backward();
            let jte = x.grad(&grads).expect("the input requires its gradient");
            let e = Tensor::<2>::from_data(TensorData::new(probes, [m * b, w]), &jte.device());
            let quad = floats((jte * e).sum_dim(1));
            for i in 0..b {
                let trace = quad[i * m..(i + 1) * m].iter().sum::<f32>() / m as f32;
                out.push(0.5 * z2[i * m] + normaliser - trace);
            }
        }
        out
    }
}

/// PCA + KMeans, one per fit.
#[derive(Debug)]
pub struct PcaKmeans {
    /// Per fit: the PCA and the centroids `[k][components]` in its space.
    fits: Vec<(Pca<f64>, Array2<f64>)>,
    /// Per fit: `(components, clusters)` actually used.
    pub sizes: Vec<(usize, usize)>,
}

impl PcaKmeans {
    /// Fits PCA and KMeans per entry of `fits`.
    pub fn fit(
        fits: &[Vec<f32>],
        width: usize,
        config: &PcaKmeansConfig,
    ) -> Result<PcaKmeans, String> {
        check_fits(fits, width, "PCA-kmeans")?;
        let mut out = PcaKmeans {
            fits: Vec::new(),
            sizes: Vec::new(),
        };
        for (i, rows) in fits.iter().enumerate() {
            let n = rows.len() / width;
            let x = to_array(rows, width);
            let components = config.components.min(width).min(n.saturating_sub(1)).max(1);
            let pca = Pca::params(components)
                .fit(&DatasetBase::from(x.clone()))
                .map_err(|e| {
                    format!("PCA of fit {i} ({n} frames, {components} components): {e}")
                })?;
            let projected: Array2<f64> = pca.predict(&x);
            let clusters = config
                .clusters
                .min(n / config.min_frames_per_cluster.max(1))
                .max(1);
            let kmeans = KMeans::params(clusters)
                .n_runs(config.runs)
                .max_n_iterations(config.max_iterations)
                .tolerance(1e-4)
                .fit(&DatasetBase::from(projected))
                .map_err(|e| format!("KMeans of fit {i} ({n} frames, {clusters} clusters): {e}"))?;
            out.sizes.push((components, clusters));
            out.fits.push((pca, kmeans.centroids().clone()));
        }
        Ok(out)
    }

    /// Scores of raw `rows` under fit `fit`: distance to the nearest centroid.
    pub fn score(&self, fit: usize, rows: &[f32], width: usize) -> Vec<f32> {
        let (pca, centroids) = &self.fits[fit];
        let projected: Array2<f64> = pca.predict(&to_array(rows, width));
        projected
            .rows()
            .into_iter()
            .map(|p| nearest_centroid_distance(p.as_slice().expect("standard layout"), centroids))
            .collect()
    }
}

/// The Euclidean distance from `point` to the nearest row of `centroids`.
pub fn nearest_centroid_distance(point: &[f64], centroids: &Array2<f64>) -> f32 {
    centroids
        .rows()
        .into_iter()
        .map(|c| {
            c.iter()
                .zip(point)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
        })
        .fold(f64::INFINITY, f64::min)
        .sqrt() as f32
}

fn to_array(rows: &[f32], width: usize) -> Array2<f64> {
    Array2::from_shape_vec(
        (rows.len() / width, width),
        rows.iter().map(|&v| f64::from(v)).collect(),
    )
    .expect("whole rows")
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::Linear;

    /// A linear layer `[fan_in] -> [fan_out]` with weights `w[in][out]` and biases `b`.
    fn layer(w: &[&[f32]], b: &[f32], device: &Device) -> Linear {
        let (fan_in, fan_out) = (w.len(), b.len());
        let flat: Vec<f32> = w.iter().flat_map(|row| row.iter().copied()).collect();
        Linear {
            weight: Param::from_tensor(Tensor::from_data(
                TensorData::new(flat, [fan_in, fan_out]),
                device,
            )),
            bias: Some(Param::from_tensor(Tensor::from_data(
                TensorData::new(b.to_vec(), [fan_out]),
                device,
            ))),
        }
    }

    /// A flow bank with one hand-set velocity network on unstandardised `width`-dim rows.
    fn bank(layers: Vec<Linear>, width: usize, probes: usize) -> FlowBank {
        FlowBank {
            standardisers: vec![Standardiser {
                mean: vec![0.0; width],
                std: vec![1.0; width],
            }],
            bank: Bank {
                nets: vec![Mlp { layers }],
            },
            width,
            probes,
            seed: 5,
            curve: Vec::new(),
        }
    }

    fn normaliser(width: usize) -> f32 {
        0.5 * width as f32 * (2.0 * std::f32::consts::PI).ln()
    }

    #[test]
    fn logpo_adds_the_divergence_of_a_linear_field() {
        let device = Device::flex();
        let ad = device.clone().autodiff();
        // v(x, t) = A x + 0.7 t + b with A = diag(-2, -1, 0.5, -3): divergence -5.5 everywhere.
        // A Rademacher probe gives e^T A e = tr A exactly for a diagonal A.
        let a: [&[f32]; 5] = [
            &[-2.0, 0.0, 0.0, 0.0],
            &[0.0, -1.0, 0.0, 0.0],
            &[0.0, 0.0, 0.5, 0.0],
            &[0.0, 0.0, 0.0, -3.0],
            &[0.7, 0.7, 0.7, 0.7],
        ];
        let b = [0.1, -0.2, 0.3, 0.0];
        let flow = bank(vec![layer(&a, &b, &ad)], 4, 2);
        let rows = [0.5, -1.0, 2.0, 0.25, -3.0, 0.0, 1.0, 1.5];
        let zo = flow.logpzo(0, &rows, &device);
        let o = flow.logpo(0, &rows, &device);
        for (i, row) in rows.chunks(4).enumerate() {
            let z: f32 = (0..4)
                .map(|d| (row[d] + a[d][d] * row[d] + b[d]).powi(2))
                .sum();
            assert!(
                (zo[i] - z).abs() < 1e-4 * z.max(1.0),
                "logpZO {} vs {z}",
                zo[i]
            );
            let expected = 0.5 * z + normaliser(4) + 5.5;
            assert!(
                (o[i] - expected).abs() < 1e-4,
                "logpO {} vs {expected}",
                o[i]
            );
        }

        // A non-diagonal A (tr = -4): e^T A e = tr A + sum_{i<j} (A_ij + A_ji) e_i e_j, variance
        // sum_{i<j} (A_ij + A_ji)^2 = 0.52; 400 probes: sd 0.036, tolerance 5 sd.
        let a: [&[f32]; 5] = [
            &[-1.0, 0.4, 0.0, -0.3],
            &[0.2, -1.0, 0.5, 0.0],
            &[0.0, -0.5, -1.0, 0.3],
            &[0.3, 0.0, 0.1, -1.0],
            &[0.0, 0.0, 0.0, 0.0],
        ];
        let flow = bank(vec![layer(&a, &[0.0; 4], &ad)], 4, 400);
        let o = flow.logpo(0, &rows, &device);
        let zo = flow.logpzo(0, &rows, &device);
        for i in 0..2 {
            let divergence = 0.5 * zo[i] + normaliser(4) - o[i];
            assert!(
                (divergence + 4.0).abs() < 0.18,
                "divergence {divergence} vs -4"
            );
        }
    }

    #[test]
    fn logpo_and_logpzo_disagree_where_the_divergence_varies() {
        let device = Device::flex();
        let ad = device.clone().autodiff();
        // 1-D field v(x) = 2 relu(x) + relu(-x): v = 2x (divergence 2) for x > 0, v = -x
        // (divergence -1, z = 0) for x < 0. Hidden [relu(x), relu(-x)], t ignored.
        let hidden = layer(&[&[1.0, -1.0], &[0.0, 0.0]], &[0.0, 0.0], &ad);
        let output = layer(&[&[2.0], &[1.0]], &[0.0], &ad);
        let flow = bank(vec![hidden, output], 1, 1);
        let rows = [0.5, -0.5];
        let zo = flow.logpzo(0, &rows, &device);
        let o = flow.logpo(0, &rows, &device);
        // logpZO: z = 1.5 and 0, so x = 0.5 is the more anomalous.
        assert!((zo[0] - 2.25).abs() < 1e-5 && zo[1].abs() < 1e-6, "{zo:?}");
        // logpO: 0.5 * 2.25 - 2 vs 0 + 1 (plus the same constant): x = -0.5 is.
        let c = normaliser(1);
        assert!((o[0] - (1.125 - 2.0 + c)).abs() < 1e-5, "{o:?}");
        assert!((o[1] - (1.0 + c)).abs() < 1e-5, "{o:?}");
        assert!(
            zo[0] > zo[1] && o[0] < o[1],
            "the divergence term reorders the rows"
        );
    }
}
