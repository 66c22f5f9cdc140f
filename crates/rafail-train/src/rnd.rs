//! The per-relationship FiLM-RND scorer in burn (METHOD.md 1.3 and 2.E; the network is the
//! runtime's, see `firmware_like_runtime::rnd`) and the auxiliary estimator's MLP, with their
//! exports in bundle order.
//!
//! The target is a frozen random function of the latent and of progress (a FiLM-modulated MLP
//! whose FiLM is drawn by [`FilmMlp::random_target`]): it is never part of a module the
//! optimiser sees.

use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::{Device, Tensor, TensorData};
use firmware_like_runtime::layout::{Dense, Mlp as MlpLayout, RndLayout};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::encoder::fold;

/// A plain MLP: ReLU hidden layers, linear output.
#[derive(Module, Debug)]
pub struct Mlp {
    /// Hidden layers then the output layer.
    pub layers: Vec<Linear>,
}

impl Mlp {
    /// `input -> hidden.. -> output`, burn's default (Kaiming-uniform) initialisation.
    pub fn new(input: usize, hidden: &[usize], output: usize, device: &Device) -> Mlp {
        let mut layers = Vec::new();
        let mut fan_in = input;
        for &h in hidden.iter().chain([&output]) {
            layers.push(LinearConfig::new(fan_in, h).init(device));
            fan_in = h;
        }
        Mlp { layers }
    }

    /// `[B, input] -> [B, output]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        let mut h = x;
        for (l, layer) in self.layers.iter().enumerate() {
            h = layer.forward(h);
            if l < last {
                h = relu(h);
            }
        }
        h
    }

    /// Writes the weights `[out][in]` and biases at the offsets of `layout` in `out`.
    pub fn export_into(&self, layout: &MlpLayout, out: &mut [f32]) {
        for (layer, place) in self.layers.iter().zip(layout.layers()) {
            let (w, b) = fold(layer, None);
            out[place.weight..place.bias].copy_from_slice(&w);
            out[place.bias..place.end()].copy_from_slice(&b);
        }
    }
}

/// An MLP whose hidden layers are FiLM-modulated by progress: one relationship's trained
/// predictor, or its frozen random target.
#[derive(Module, Debug)]
pub struct FilmMlp {
    /// Hidden layers then the output layer.
    pub layers: Vec<Linear>,
    /// FiLM `1 -> film_width`.
    pub film_hidden: Linear,
    /// FiLM `film_width -> 2 H`: per hidden layer `gamma` then `beta`.
    pub film_out: Linear,
}

impl FilmMlp {
    /// A predictor for `latent -> widths.. -> output` with FiLM width `film`. The FiLM output
    /// starts at `gamma = 1, beta = 0` (output weights zero, gamma biases one) so training
    /// begins from the unmodulated predictor.
    pub fn new(
        latent: usize,
        widths: &[usize],
        output: usize,
        film: usize,
        device: &Device,
    ) -> FilmMlp {
        let mlp = Mlp::new(latent, widths, output, device);
        let hidden: usize = widths.iter().sum();
        let mut film_out = LinearConfig::new(film, 2 * hidden).init(device);
        let mut bias = vec![0.0_f32; 2 * hidden];
        let mut at = 0;
        for &w in widths {
            bias[at..at + w].fill(1.0);
            at += 2 * w;
        }
        // `Param::from_tensor` marks the values trainable; `Param::map` to a fresh tensor
        // would not (the new tensor does not require a gradient): FiLM would stay frozen at
        // the identity and the predictor would ignore progress.
        film_out.weight = Param::from_tensor(Tensor::<2>::zeros([film, 2 * hidden], device));
        film_out.bias = Some(Param::from_tensor(Tensor::<1>::from_floats(
            bias.as_slice(),
            device,
        )));
        FilmMlp {
            layers: mlp.layers,
            film_hidden: LinearConfig::new(1, film).init(device),
            film_out,
        }
    }

    /// A frozen random target: the MLP at burn's default initialisation (as drawn by the
    /// caller's seeded generator), then a FiLM whose every modulation is a random
    /// piecewise-linear function of progress with mean 1 (gamma) or 0 (beta) and standard
    /// deviation `strength` over progress uniform in [0, 1]. Its hidden units are ramps
    /// `max(0, p - j / film)` with knots spread evenly over [0, 1]; the output weights are
    /// Gaussian, rescaled per modulation. `strength = 0` is the identity modulation: the
    /// unconditioned target of plain RND.
    pub fn random_target(
        latent: usize,
        widths: &[usize],
        output: usize,
        film: usize,
        strength: f32,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> FilmMlp {
        let mut net = FilmMlp::new(latent, widths, output, film, device);
        let knots: Vec<f32> = (0..film).map(|j| j as f32 / film as f32).collect();
        net.film_hidden.weight = Param::from_tensor(Tensor::<2>::ones([1, film], device));
        net.film_hidden.bias = Some(Param::from_tensor(Tensor::<1>::from_floats(
            knots.iter().map(|&c| -c).collect::<Vec<f32>>().as_slice(),
            device,
        )));
        let outputs = 2 * widths.iter().sum::<usize>();
        let (weight, bias) =
            random_modulations(&knots, outputs, &widths_gamma(widths), strength, rng);
        net.film_out.weight = Param::from_tensor(Tensor::<2>::from_data(
            TensorData::new(weight, [film, outputs]),
            device,
        ));
        net.film_out.bias = Some(Param::from_tensor(Tensor::<1>::from_floats(
            bias.as_slice(),
            device,
        )));
        net.no_grad()
    }

    /// Writes the MLP at `mlp` and the FiLM network's two layers at `film` in `out`.
    pub fn export_into(&self, mlp: &MlpLayout, film: [Dense; 2], out: &mut [f32]) {
        Mlp {
            layers: self.layers.clone(),
        }
        .export_into(mlp, out);
        for (layer, place) in [&self.film_hidden, &self.film_out].into_iter().zip(film) {
            let (w, b) = fold(layer, None);
            out[place.weight..place.bias].copy_from_slice(&w);
            out[place.bias..place.end()].copy_from_slice(&b);
        }
    }

    /// Predictions `[B, output]` for normalised latents `u` `[B, L]` and progress `[B, 1]`.
    pub fn forward(&self, u: Tensor<2>, progress: Tensor<2>) -> Tensor<2> {
        let film = self
            .film_out
            .forward(relu(self.film_hidden.forward(progress)));
        let last = self.layers.len() - 1;
        let mut h = u;
        let mut at = 0;
        for (l, layer) in self.layers.iter().enumerate() {
            h = layer.forward(h);
            if l < last {
                let width = h.dims()[1];
                let gamma = film.clone().narrow(1, at, width);
                let beta = film.clone().narrow(1, at + width, width);
                h = relu(h * gamma + beta);
                at += 2 * width;
            }
        }
        h
    }
}

/// Per FiLM output, whether it is a gamma (`true`) or a beta: per hidden layer `gamma[h_l]`
/// then `beta[h_l]`.
fn widths_gamma(widths: &[usize]) -> Vec<bool> {
    widths
        .iter()
        .flat_map(|&w| std::iter::repeat_n(true, w).chain(std::iter::repeat_n(false, w)))
        .collect()
}

/// Progress values the modulations are standardised over (uniform on [0, 1]).
const PROGRESS_GRID: usize = 101;

/// The FiLM output layer of a random target: weights `[film][outputs]` (burn's `[in][out]`)
/// and biases such that each output, as a function of progress through the ramps at `knots`,
/// has mean 1 (`gamma[o]`) or 0 and standard deviation `strength` over [`PROGRESS_GRID`] even
/// progress values.
fn random_modulations(
    knots: &[f32],
    outputs: usize,
    gamma: &[bool],
    strength: f32,
    rng: &mut ChaCha8Rng,
) -> (Vec<f32>, Vec<f32>) {
    let film = knots.len();
    let mut weight = vec![0.0_f32; film * outputs];
    let mut bias: Vec<f32> = gamma.iter().map(|&g| if g { 1.0 } else { 0.0 }).collect();
    if strength == 0.0 {
        return (weight, bias);
    }
    let ramps: Vec<Vec<f64>> = (0..PROGRESS_GRID)
        .map(|i| {
            let p = i as f64 / (PROGRESS_GRID - 1) as f64;
            knots.iter().map(|&c| (p - f64::from(c)).max(0.0)).collect()
        })
        .collect();
    for o in 0..outputs {
        let a: Vec<f64> = (0..film)
            .map(|_| Distribution::<f64>::sample(&StandardNormal, rng))
            .collect();
        let values: Vec<f64> = ramps
            .iter()
            .map(|h| h.iter().zip(&a).map(|(h, a)| h * a).sum())
            .collect();
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / values.len() as f64;
        let scale = f64::from(strength) / var.sqrt().max(1e-12);
        for (j, &aj) in a.iter().enumerate() {
            weight[j * outputs + o] = (aj * scale) as f32;
        }
        bias[o] -= (mean * scale) as f32;
    }
    (weight, bias)
}

/// Per-sample RND scores `[B]`: the mean squared difference of target and prediction.
pub fn rnd_score(target: Tensor<2>, prediction: Tensor<2>) -> Tensor<1> {
    let [batch, _] = target.dims();
    (target - prediction).square().mean_dim(1).reshape([batch])
}

/// One relationship's complete RND: normalisation, frozen target, trained predictor.
#[derive(Debug)]
pub struct Rnd {
    /// Latent mean.
    pub mean: Vec<f32>,
    /// Latent standard deviation (floored, positive).
    pub std: Vec<f32>,
    /// The frozen random target, FiLM-modulated by progress.
    pub target: FilmMlp,
    /// The trained predictor.
    pub predictor: FilmMlp,
}

impl Rnd {
    /// Normalised latents `(z - mean) / std`.
    pub fn normalise(&self, z: Tensor<2>) -> Tensor<2> {
        let device = z.device();
        let l = self.mean.len();
        let mean = Tensor::<1>::from_floats(self.mean.as_slice(), &device).reshape([1, l]);
        let std = Tensor::<1>::from_floats(self.std.as_slice(), &device).reshape([1, l]);
        (z - mean) / std
    }

    /// Scores `[B]` of latents `[B, L]` at progress `[B, 1]`.
    pub fn score(&self, z: Tensor<2>, progress: Tensor<2>) -> Tensor<1> {
        let u = self.normalise(z);
        rnd_score(
            self.target.forward(u.clone(), progress.clone()),
            self.predictor.forward(u, progress),
        )
    }

    /// The block in bundle order (`layout::rnd_params` values).
    pub fn export(&self, layout: &RndLayout) -> Vec<f32> {
        let mut out = vec![0.0_f32; layout.total];
        out[layout.mean..layout.mean + layout.latent].copy_from_slice(&self.mean);
        out[layout.std..layout.std + layout.latent].copy_from_slice(&self.std);
        self.target.export_into(
            &layout.target,
            [layout.target_film_hidden, layout.target_film_out],
            &mut out,
        );
        self.predictor.export_into(
            &layout.predictor,
            [layout.film_hidden, layout.film_out],
            &mut out,
        );
        out
    }
}

/// The auxiliary estimator: feature normalisation and an MLP with sigmoid outputs
/// (importances then progress).
#[derive(Debug)]
pub struct Estimator {
    /// Feature mean.
    pub mean: Vec<f32>,
    /// Feature standard deviation (floored, positive).
    pub std: Vec<f32>,
    /// The network.
    pub mlp: Mlp,
}

impl Estimator {
    /// Outputs `[B, R + 1]` in `(0, 1)` for raw features `[B, D]`.
    pub fn forward(&self, features: Tensor<2>) -> Tensor<2> {
        let device = features.device();
        let d = self.mean.len();
        let mean = Tensor::<1>::from_floats(self.mean.as_slice(), &device).reshape([1, d]);
        let std = Tensor::<1>::from_floats(self.std.as_slice(), &device).reshape([1, d]);
        sigmoid(self.mlp.forward((features - mean) / std))
    }
}

/// Mean and standard deviation per column of `rows` (each `width` values), the deviation
/// floored at `floor` so constant columns normalise to zero instead of dividing by zero.
pub fn column_stats(rows: &[f32], width: usize, floor: f32) -> (Vec<f32>, Vec<f32>) {
    let n = (rows.len() / width.max(1)).max(1) as f64;
    let mut mean = vec![0.0_f64; width];
    for row in rows.chunks_exact(width) {
        for (m, &v) in mean.iter_mut().zip(row) {
            *m += f64::from(v);
        }
    }
    mean.iter_mut().for_each(|m| *m /= n);
    let mut var = vec![0.0_f64; width];
    for row in rows.chunks_exact(width) {
        for ((s, &v), &m) in var.iter_mut().zip(row).zip(&mean) {
            *s += (f64::from(v) - m).powi(2);
        }
    }
    let std = var
        .iter()
        .map(|&s| ((s / n).sqrt() as f32).max(floor))
        .collect();
    (mean.iter().map(|&m| m as f32).collect(), std)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rnd_score_is_the_mean_squared_difference() {
        let device = Device::flex();
        let target = Tensor::<2>::from_data(
            TensorData::new(vec![1.0_f32, 2.0, 0.0, 0.0], [2, 2]),
            &device,
        );
        let prediction = Tensor::<2>::from_data(
            TensorData::new(vec![0.0_f32, 0.0, 3.0, -1.0], [2, 2]),
            &device,
        );
        let s = crate::encoder::floats(rnd_score(target, prediction));
        // (1 + 4) / 2 = 2.5; (9 + 1) / 2 = 5.
        assert_eq!(s, vec![2.5, 5.0]);
    }

    #[test]
    fn film_starts_as_identity_modulation() {
        let device = Device::flex();
        let predictor = FilmMlp::new(4, &[3, 2], 2, 5, &device);
        let p = Tensor::<2>::from_data(TensorData::new(vec![0.3_f32], [1, 1]), &device);
        let film = crate::encoder::floats(
            predictor
                .film_out
                .forward(relu(predictor.film_hidden.forward(p))),
        );
        assert_eq!(film, vec![1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0]);
    }

    /// Every FiLM parameter trains: one backward pass gives each a gradient, and one optimiser
    /// step makes the prediction depend on progress.
    #[test]
    fn film_parameters_train_and_condition_on_progress() {
        use burn::optim::{AdamConfig, GradientsParams};
        let device = Device::flex().autodiff();
        // Seeded (burn's generator is shared with the tests running beside this one) and 32
        // FiLM units, the shipped width: with a handful, every unit's ReLU can be off at both
        // training progress values, and then no gradient reaches the FiLM output weight.
        let mut predictor =
            rafail_labelers::seeded_init(&device, 11, || FilmMlp::new(4, &[3, 2], 2, 32, &device));
        let u = Tensor::<2>::from_data(
            TensorData::new(vec![0.5_f32, -1.0, 0.25, 2.0, 1.0, 0.0, -0.5, 0.75], [2, 4]),
            &device,
        );
        let p = Tensor::<2>::from_data(TensorData::new(vec![0.1_f32, 0.9], [2, 1]), &device);
        let target = Tensor::<2>::from_data(
            TensorData::new(vec![1.0_f32, -1.0, -2.0, 0.5], [2, 2]),
            &device,
        );
        let loss = || rnd_score(target.clone(), predictor.forward(u.clone(), p.clone())).mean();
        let grads = loss().backward();
        let (frozen, total) = crate::trainable::frozen_parameters(&predictor, &grads);
        assert_eq!(
            (frozen, total),
            (0, 10),
            "FiLM predictor parameters without gradient"
        );
        let grads = GradientsParams::from_grads(loss().backward(), &predictor);
        predictor = AdamConfig::new().init().step(1e-2, predictor, grads);
        // The same latent at two progress values now predicts differently.
        let at = |progress: f32| {
            let p = Tensor::<2>::from_data(TensorData::new(vec![progress], [1, 1]), &device);
            crate::encoder::floats(predictor.forward(u.clone().narrow(0, 0, 1), p))
        };
        assert_ne!(at(0.0), at(1.0), "the prediction ignores progress");
    }

    /// The random target's FiLM: at strength 0 the identity modulation (the unconditioned
    /// target); otherwise every gamma has mean 1 and every beta mean 0 over progress, each with
    /// standard deviation `strength`, and the target's output depends on progress.
    #[test]
    fn random_target_film_has_the_stated_mean_and_spread_over_progress() {
        use rand::SeedableRng;
        let device = Device::flex();
        let widths = [6, 4];
        let grid: Vec<f32> = (0..PROGRESS_GRID)
            .map(|i| i as f32 / (PROGRESS_GRID - 1) as f32)
            .collect();
        let modulations = |net: &FilmMlp| {
            let p = Tensor::<2>::from_data(TensorData::new(grid.clone(), [grid.len(), 1]), &device);
            let film = net.film_out.forward(relu(net.film_hidden.forward(p)));
            (
                crate::encoder::floats(film),
                2 * widths.iter().sum::<usize>(),
            )
        };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let identity = FilmMlp::random_target(5, &widths, 3, 8, 0.0, &mut rng, &device);
        let (film, outputs) = modulations(&identity);
        let gamma = widths_gamma(&widths);
        for row in film.chunks_exact(outputs) {
            for (&v, &g) in row.iter().zip(&gamma) {
                assert_eq!(v, if g { 1.0 } else { 0.0 });
            }
        }
        let target = FilmMlp::random_target(5, &widths, 3, 8, 0.5, &mut rng, &device);
        let (film, outputs) = modulations(&target);
        for (o, &g) in gamma.iter().enumerate() {
            let column: Vec<f64> = film
                .chunks_exact(outputs)
                .map(|row| f64::from(row[o]))
                .collect();
            let mean = column.iter().sum::<f64>() / column.len() as f64;
            let std = (column.iter().map(|v| (v - mean).powi(2)).sum::<f64>()
                / column.len() as f64)
                .sqrt();
            let expected = if g { 1.0 } else { 0.0 };
            assert!((mean - expected).abs() < 1e-4, "output {o}: mean {mean}");
            assert!((std - 0.5).abs() < 1e-4, "output {o}: std {std}");
        }
        let u = Tensor::<2>::from_data(
            TensorData::new(vec![0.5_f32, -1.0, 0.25, 2.0, 1.0], [1, 5]),
            &device,
        );
        let at = |progress: f32| {
            let p = Tensor::<2>::from_data(TensorData::new(vec![progress], [1, 1]), &device);
            crate::encoder::floats(target.forward(u.clone(), p))
        };
        assert_ne!(at(0.1), at(0.9), "the target ignores progress");
    }

    #[test]
    fn every_mlp_parameter_trains() {
        let device = Device::flex().autodiff();
        let mlp = Mlp::new(3, &[4, 2], 2, &device);
        let x = Tensor::<2>::from_data(TensorData::new(vec![0.5_f32, -1.0, 2.0], [1, 3]), &device);
        let grads = mlp.forward(x).sum().backward();
        assert_eq!(crate::trainable::frozen_parameters(&mlp, &grads), (0, 6));
    }

    #[test]
    fn column_stats_floor_constant_columns() {
        let (mean, std) = column_stats(&[1.0, 5.0, 3.0, 5.0], 2, 1e-3);
        assert_eq!(mean, vec![2.0, 5.0]);
        assert_eq!(std, vec![1.0, 1e-3]);
    }
}
