//! The per-relationship FiLM-RND scorer in burn (METHOD.md 1.3 and 2.E; the network is the
//! runtime's, see `firmware_like_runtime::rnd`) and the auxiliary estimator's MLP, with their
//! exports in bundle order.
//!
//! The target MLP is a frozen random function: it is never part of a module the optimiser
//! sees; its outputs on the training latents are computed once.

use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::{Device, Tensor};
use firmware_like_runtime::layout::{Mlp as MlpLayout, RndLayout};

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

/// The trained part of one relationship's RND: the FiLM-modulated predictor.
#[derive(Module, Debug)]
pub struct FilmPredictor {
    /// Hidden layers then the output layer.
    pub layers: Vec<Linear>,
    /// FiLM `1 -> film_width`.
    pub film_hidden: Linear,
    /// FiLM `film_width -> 2 H`: per hidden layer `gamma` then `beta`.
    pub film_out: Linear,
}

impl FilmPredictor {
    /// A predictor for `latent -> widths.. -> output` with FiLM width `film`. The FiLM output
    /// starts at `gamma = 1, beta = 0` (output weights zero, gamma biases one) so training
    /// begins from the unmodulated predictor.
    pub fn new(
        latent: usize,
        widths: &[usize],
        output: usize,
        film: usize,
        device: &Device,
    ) -> FilmPredictor {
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
        FilmPredictor {
            layers: mlp.layers,
            film_hidden: LinearConfig::new(1, film).init(device),
            film_out,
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
    /// The frozen random target.
    pub target: Mlp,
    /// The trained predictor.
    pub predictor: FilmPredictor,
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
            self.target.forward(u.clone()),
            self.predictor.forward(u, progress),
        )
    }

    /// The block in bundle order (`layout::rnd_params` values).
    pub fn export(&self, layout: &RndLayout) -> Vec<f32> {
        let mut out = vec![0.0_f32; layout.total];
        out[layout.mean..layout.mean + layout.latent].copy_from_slice(&self.mean);
        out[layout.std..layout.std + layout.latent].copy_from_slice(&self.std);
        self.target.export_into(&layout.target, &mut out);
        let predictor = Mlp {
            layers: self.predictor.layers.clone(),
        };
        predictor.export_into(&layout.predictor, &mut out);
        for (layer, place) in [
            (&self.predictor.film_hidden, layout.film_hidden),
            (&self.predictor.film_out, layout.film_out),
        ] {
            let (w, b) = fold(layer, None);
            out[place.weight..place.bias].copy_from_slice(&w);
            out[place.bias..place.end()].copy_from_slice(&b);
        }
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
    use burn::tensor::TensorData;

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
        let predictor = FilmPredictor::new(4, &[3, 2], 2, 5, &device);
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
        let mut predictor = rafail_labelers::seeded_init(&device, 11, || {
            FilmPredictor::new(4, &[3, 2], 2, 32, &device)
        });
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
