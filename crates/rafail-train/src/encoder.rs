//! The relationship encoder in burn: the runtime's DGCNN (see
//! `firmware_like_runtime::encoder` for the network) with trainable BatchNorm, its
//! importance-weighted triplet loss (METHOD.md 2.D), and the export of its weights, BatchNorm
//! folded, in bundle order.
//!
//! The EdgeConv layers use the exact decomposition the runtime uses: the pre-activation of edge
//! `(i, j)` is `A_i + B_j + b` with `A = X (W_a - W_b)^T`, `B = X W_b^T`, so the maximum over
//! the `k` neighbours is `A_i + b + max_j B_j`. BatchNorm comes after that maximum, with its
//! statistics over the points (not the `k` times more edges) and a positive scale `|gamma|`;
//! then LeakyReLU(0.2). A positive affine map and LeakyReLU are increasing, so
//! `act(s (A_i + b + max_j B_j) + c) = max_j act(s (A_i + B_j + b) + c)`: the network is exactly
//! the runtime's `max_j LeakyReLU(BN(W [x_i, x_j - x_i]))` with BatchNorm folded into `W`. What
//! differs from DGCNN's reference training is only which batch statistics BatchNorm sees; the
//! benefit is that no per-edge tensor is normalised, activated or back-propagated through (the
//! per-edge form spent most of a training step on those elementwise passes).

use burn::module::Module;
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig};
use burn::tensor::activation::leaky_relu;
use burn::tensor::module::linear;
use burn::tensor::{Device, Int, Tensor, TensorData};
use firmware_like_runtime::bundle::Shapes;
use firmware_like_runtime::layout::{EncoderLayout, PAIR_FEATURES};

/// LeakyReLU slope of the DGCNN.
pub const LEAKY_SLOPE: f64 = 0.2;

/// One EdgeConv layer: the dense map of the edge feature and its BatchNorm.
#[derive(Module, Debug)]
pub struct EdgeConv {
    /// `2 c_in -> c_out` (burn stores the weight `[in, out]`).
    pub linear: Linear,
    /// BatchNorm over the edges' pre-activations.
    pub norm: BatchNorm,
}

/// The DGCNN pair encoder.
#[derive(Module, Debug)]
pub struct PairEncoder {
    /// EdgeConv layers in order.
    pub edges: Vec<EdgeConv>,
    /// Shared 1x1 layer over the concatenated EdgeConv outputs.
    pub shared: Linear,
    /// Its BatchNorm.
    pub shared_norm: BatchNorm,
    /// `[max-pool, mean-pool] -> latent`.
    pub latent: Linear,
    /// Neighbours per point (the point itself included).
    pub k: usize,
}

impl PairEncoder {
    /// A freshly initialised encoder of the bundle shapes `shapes`.
    pub fn new(shapes: &Shapes, device: &Device) -> PairEncoder {
        let mut c_in = PAIR_FEATURES;
        let mut edges = Vec::new();
        for &w in &shapes.encoder_widths {
            let w = w as usize;
            edges.push(EdgeConv {
                linear: LinearConfig::new(2 * c_in, w).init(device),
                norm: BatchNormConfig::new(w).init(device),
            });
            c_in = w;
        }
        let concat: usize = shapes.encoder_widths.iter().map(|&w| w as usize).sum();
        let shared = shapes.shared_width as usize;
        PairEncoder {
            edges,
            shared: LinearConfig::new(concat, shared).init(device),
            shared_norm: BatchNormConfig::new(shared).init(device),
            latent: LinearConfig::new(2 * shared, shapes.latent_dim as usize).init(device),
            k: shapes.knn_k as usize,
        }
    }

    /// Latents `[B, L]` (unit length) of pair clouds `[B, P, PAIR_FEATURES]`.
    pub fn forward(&self, clouds: Tensor<3>) -> Tensor<2> {
        let [batch, points, _] = clouds.dims();
        let mut x = clouds;
        let mut outputs = Vec::with_capacity(self.edges.len());
        for edge in &self.edges {
            let neighbours = knn(&x, self.k.min(points));
            x = edge.forward(x, neighbours);
            outputs.push(x.clone());
        }
        let h = self.shared.forward(Tensor::cat(outputs, 2)); // [B, P, S]
        let s = h.dims()[2];
        let h = leaky_relu(
            channel_norm(&self.shared_norm, h.reshape([batch * points, s]), false),
            LEAKY_SLOPE,
        )
        .reshape([batch, points, s]);
        let pooled = Tensor::cat(vec![max_over_points(h.clone()), h.mean_dim(1)], 2);
        let z = self.latent.forward(pooled.reshape([batch, 2 * s]));
        let norm = z.clone().square().sum_dim(1).sqrt().clamp_min(1e-12);
        z / norm
    }

    /// The weights in bundle order with BatchNorm folded (see `firmware_like_runtime::layout`).
    pub fn export(&self, layout: &EncoderLayout) -> Vec<f32> {
        let mut out = vec![0.0_f32; layout.total];
        for (edge, place) in self.edges.iter().zip(layout.edge_layers()) {
            let (w, b) = fold(&edge.linear, Some((&edge.norm, true)));
            out[place.weight..place.bias].copy_from_slice(&w);
            out[place.bias..place.bias + place.c_out].copy_from_slice(&b);
        }
        let (w, b) = fold(&self.shared, Some((&self.shared_norm, false)));
        out[layout.shared.weight..layout.shared.bias].copy_from_slice(&w);
        out[layout.shared.bias..layout.shared.end()].copy_from_slice(&b);
        let (w, b) = fold(&self.latent, None);
        out[layout.latent.weight..layout.latent.bias].copy_from_slice(&w);
        out[layout.latent.bias..layout.latent.end()].copy_from_slice(&b);
        out
    }
}

impl EdgeConv {
    /// `[B, P, C] -> [B, P, C_out]` over the neighbour indices `[B, P, k]`.
    fn forward(&self, x: Tensor<3>, neighbours: Tensor<3, Int>) -> Tensor<3> {
        let [batch, points, c_in] = x.dims();
        let k = neighbours.dims()[2];
        let weight = self.linear.weight.val(); // [2 c_in, c_out]
        let c_out = weight.dims()[1];
        let w_a = weight.clone().narrow(0, 0, c_in);
        let w_b = weight.narrow(0, c_in, c_in);
        let a = linear(x.clone(), w_a - w_b.clone(), None); // [B, P, O]
        let b = linear(x, w_b, None).reshape([batch * points, c_out]);
        // Row indices into the flattened batch: one index per edge, not per edge and channel.
        let device = neighbours.device();
        let offsets = (Tensor::<1, Int>::arange(0..batch as i64, &device) * points as i64)
            .reshape([batch, 1, 1]);
        let rows = (neighbours + offsets).reshape([batch * points * k]);
        // The neighbour maximum first, BatchNorm (positive scale) after it: see the module docs.
        // Channels first, so that the maximum runs over the last (contiguous) axis: burn's
        // kernel for an inner axis (and its backward scatter) indexes every element through a
        // division and was the largest cost of a training step. Same values, same gradients.
        let nearest = b
            .swap_dims(0, 1) // [O, B P]
            .select(1, rows) // [O, B P k]
            .reshape([c_out, batch * points, k])
            .max_dim(2)
            .reshape([c_out, batch * points])
            .swap_dims(0, 1)
            .reshape([batch, points, c_out]);
        let mut u = a + nearest;
        if let Some(bias) = &self.linear.bias {
            u = u + bias.val().reshape([1, 1, c_out]);
        }
        let u = channel_norm(&self.norm, u.reshape([batch * points, c_out]), true);
        leaky_relu(u, LEAKY_SLOPE).reshape([batch, points, c_out])
    }
}

/// `[B, P, S] -> [B, 1, S]`: the maximum over the points, taken over the last axis (see
/// `EdgeConv::forward` for why).
fn max_over_points(h: Tensor<3>) -> Tensor<3> {
    h.swap_dims(1, 2).max_dim(2).swap_dims(1, 2)
}

/// BatchNorm over rows `[M, C]` (channels last): batch statistics and a running-average update
/// on an autodiff device (training), the running statistics otherwise; the biased batch
/// variance in both places, which is what folding assumes. With `positive_scale` the scale is
/// `|gamma|`.
pub fn channel_norm(norm: &BatchNorm, x: Tensor<2>, positive_scale: bool) -> Tensor<2> {
    let c = x.dims()[1];
    let gamma = scale(norm, positive_scale).reshape([1, c]);
    let beta = norm.beta.val().reshape([1, c]);
    let training = x.device().is_autodiff() && norm.training.is_enabled();
    let (mean, var) = if training {
        let mean = x.clone().mean_dim(0);
        let var = (x.clone() - mean.clone()).square().mean_dim(0);
        let m = norm.momentum;
        let device = x.device();
        let old_mean = norm.running_mean.value_sync().to_device(&device);
        let old_var = norm.running_var.value_sync().to_device(&device);
        norm.running_mean
            .update((old_mean * (1.0 - m) + mean.clone().detach().reshape([c]) * m).detach());
        norm.running_var
            .update((old_var * (1.0 - m) + var.clone().detach().reshape([c]) * m).detach());
        (mean, var)
    } else {
        let device = x.device();
        (
            norm.running_mean.value().to_device(&device).reshape([1, c]),
            norm.running_var.value().to_device(&device).reshape([1, c]),
        )
    };
    (x - mean) / (var + norm.epsilon).sqrt() * gamma + beta
}

/// The BatchNorm scale: `|gamma|` for the EdgeConv layers (see the module docs), `gamma`
/// otherwise.
fn scale(norm: &BatchNorm, positive: bool) -> Tensor<1> {
    if positive {
        norm.gamma.val().abs()
    } else {
        norm.gamma.val()
    }
}

/// Indices `[B, P, k]` of each point's `k` nearest points by squared distance over all
/// channels (the point itself included), ties broken by the lower index, as the runtime ranks
/// them. The key matrix `|x_j|^2 - 2 x_i . x_j` is one batched matrix product; the selection
/// runs on the host (a partial selection per row: burn's top-k sorts every row in full, which
/// was the largest single cost of a training step). No gradient flows through the indices.
pub fn knn(x: &Tensor<3>, k: usize) -> Tensor<3, Int> {
    let [batch, points, _] = x.dims();
    let device = x.device();
    let x = x.clone().detach();
    let inner = x.clone().matmul(x.clone().swap_dims(1, 2)); // [B, P, P]
    let norms = x.square().sum_dim(2).swap_dims(1, 2); // [B, 1, P]
    let keys = floats(norms - inner * 2.0);
    let mut index = vec![0_i64; batch * points * k];
    let mut order: Vec<u32> = Vec::with_capacity(points);
    for (row, out) in keys.chunks_exact(points).zip(index.chunks_exact_mut(k)) {
        order.clear();
        order.extend(0..points as u32);
        let by_key =
            |a: &u32, b: &u32| row[*a as usize].total_cmp(&row[*b as usize]).then(a.cmp(b));
        if k < points {
            order.select_nth_unstable_by(k - 1, by_key);
        }
        for (o, &j) in out.iter_mut().zip(&order[..k]) {
            *o = i64::from(j);
        }
    }
    Tensor::from_data(TensorData::new(index, [batch, points, k]), &device)
}

/// A dense layer's weight `[out][in]` and bias with an optional BatchNorm (inference
/// statistics; `true`: positive scale `|gamma|`) folded in: `s = gamma / sqrt(var + eps)`,
/// `W' = diag(s) W`, `b' = s (b - mu) + beta`.
pub fn fold(layer: &Linear, norm: Option<(&BatchNorm, bool)>) -> (Vec<f32>, Vec<f32>) {
    let weight = floats(layer.weight.val()); // [in][out]
    let [fan_in, fan_out] = layer.weight.val().dims();
    let bias = layer
        .bias
        .as_ref()
        .map(|b| floats(b.val()))
        .unwrap_or_else(|| vec![0.0; fan_out]);
    let (scale, shift): (Vec<f32>, Vec<f32>) = match norm {
        None => (vec![1.0; fan_out], bias),
        Some((bn, positive)) => {
            let gamma = floats(scale(bn, positive));
            let beta = floats(bn.beta.val());
            let mean = floats(bn.running_mean.value());
            let var = floats(bn.running_var.value());
            (0..fan_out)
                .map(|o| {
                    let s = (f64::from(gamma[o]) / (f64::from(var[o]) + bn.epsilon).sqrt()) as f32;
                    (s, s * (bias[o] - mean[o]) + beta[o])
                })
                .unzip()
        }
    };
    let mut w = vec![0.0_f32; fan_in * fan_out];
    for o in 0..fan_out {
        for i in 0..fan_in {
            w[o * fan_in + i] = scale[o] * weight[i * fan_out + o];
        }
    }
    (w, shift)
}

/// The values of a tensor as `f32`.
pub fn floats<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32 tensor data")
}

/// A `[B, P, PAIR_FEATURES]` tensor of `clouds` (each `P * PAIR_FEATURES` values).
pub fn cloud_batch(clouds: &[&[f32]], points: usize, device: &Device) -> Tensor<3> {
    let mut data = Vec::with_capacity(clouds.len() * points * PAIR_FEATURES);
    for c in clouds {
        data.extend_from_slice(c);
    }
    Tensor::from_data(
        TensorData::new(data, [clouds.len(), points, PAIR_FEATURES]),
        device,
    )
}

/// The importance-weighted triplet loss of the paper (section III-D) on cosine distances
/// `d(u, v) = 1 - u.v` of unit latents:
/// `mean_j max(0, a+ d(z_a, z_+) - a-_j d(z_a, z-_j) + margin)`, `a+ = max(r_a, r_+)`,
/// `a-_j = max(r_a, r-_j)`, averaged over anchors and the `J` negatives.
///
/// Shapes: `anchor`, `positive` `[B, L]`, `negatives` `[B, J, L]`; importances `r_anchor`,
/// `r_positive` `[B]`, `r_negatives` `[B, J]`.
pub fn triplet_loss(
    anchor: Tensor<2>,
    positive: Tensor<2>,
    negatives: Tensor<3>,
    r_anchor: Tensor<1>,
    r_positive: Tensor<1>,
    r_negatives: Tensor<2>,
    margin: f32,
) -> Tensor<1> {
    let [batch, j, _] = negatives.dims();
    let d_pos = (anchor.clone() * positive).sum_dim(1).neg() + 1.0; // [B, 1]
    let d_neg = (anchor.unsqueeze_dim::<3>(1) * negatives)
        .sum_dim(2)
        .reshape([batch, j])
        .neg()
        + 1.0; // [B, J]
    let a_pos = r_anchor.clone().max_pair(r_positive).reshape([batch, 1]);
    let a_neg = r_anchor
        .reshape([batch, 1])
        .expand([batch, j])
        .max_pair(r_negatives);
    let hinge = (d_pos * a_pos - d_neg * a_neg + margin).clamp_min(0.0);
    hinge.mean()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t2(rows: &[&[f32]], device: &Device) -> Tensor<2> {
        let width = rows[0].len();
        let data: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        Tensor::from_data(TensorData::new(data, [rows.len(), width]), device)
    }

    #[test]
    fn every_encoder_parameter_trains() {
        let device = Device::flex().autodiff();
        let shapes = Shapes::of(rafail::task("pickplace").unwrap());
        let encoder = PairEncoder::new(&shapes, &device);
        let points = 24;
        let cloud: Vec<f32> = (0..2 * points * PAIR_FEATURES)
            .map(|i| ((i * 37 % 101) as f32 / 101.0) - 0.5)
            .collect();
        let clouds =
            Tensor::<3>::from_data(TensorData::new(cloud, [2, points, PAIR_FEATURES]), &device);
        // A loss that depends on every latent column.
        let latent = shapes.latent_dim as usize;
        let weights = Tensor::<2>::from_data(
            TensorData::new((0..2 * latent).map(|i| i as f32).collect(), [2, latent]),
            &device,
        );
        let grads = (encoder.forward(clouds) * weights).sum().backward();
        let (frozen, total) = crate::trainable::frozen_parameters(&encoder, &grads);
        // Only the running mean and variance of each BatchNorm (EdgeConv layers and shared),
        // which the visitor sees as float parameters too.
        let running = 2 * (encoder.edges.len() + 1);
        assert_eq!(total, 6 * encoder.edges.len() + 6 + 2);
        assert_eq!(
            frozen, running,
            "{frozen} of {total} encoder parameters get no gradient"
        );
    }

    #[test]
    fn triplet_loss_matches_hand_computation() {
        let device = Device::flex();
        // One anchor; cosine distances: positive 1 - 0.6 = 0.4; negatives 1 - 0 = 1, 1 - 0.8 =
        // 0.2, 1 - (-1) = 2.
        let anchor = t2(&[&[1.0, 0.0]], &device);
        let positive = t2(&[&[0.6, 0.8]], &device);
        let negatives = t2(&[&[0.0, 1.0], &[0.8, 0.6], &[-1.0, 0.0]], &device).reshape([1, 3, 2]);
        let r_anchor = Tensor::<1>::from_floats([0.5], &device);
        let r_positive = Tensor::<1>::from_floats([0.9], &device);
        let r_negatives = t2(&[&[0.2, 0.7, 1.0]], &device);
        let loss = triplet_loss(
            anchor,
            positive,
            negatives,
            r_anchor,
            r_positive,
            r_negatives,
            0.2,
        );
        // a+ = 0.9; a- = (0.5, 0.7, 1.0); hinge_j = max(0, 0.9*0.4 - a-_j d-_j + 0.2):
        // j1: 0.36 - 0.5 + 0.2 = 0.06; j2: 0.36 - 0.14 + 0.2 = 0.42; j3: 0.36 - 2 + 0.2 < 0 -> 0.
        let expected = (0.06 + 0.42 + 0.0) / 3.0;
        let value = floats(loss)[0];
        assert!((value - expected).abs() < 1e-6, "{value} vs {expected}");
    }

    #[test]
    fn knn_ranks_like_the_runtime() {
        let device = Device::flex();
        // Points on a line with a duplicate: ties go to the lower index, self first.
        let xs = [0.0_f32, 1.0, 0.0, 3.0, 1.5];
        let data: Vec<f32> = xs.iter().flat_map(|&x| [x, 0.0, 0.0, 1.0, 0.0]).collect();
        let x = Tensor::<3>::from_data(TensorData::new(data, [1, 5, PAIR_FEATURES]), &device);
        let index: Vec<i64> = knn(&x, 3)
            .into_data()
            .convert::<i64>()
            .try_to_vec()
            .unwrap();
        let cloud: Vec<f32> = xs.iter().flat_map(|&x| [x, 0.0, 0.0, 1.0, 0.0]).collect();
        let reference = firmware_like_runtime::reference::knn(&cloud, 5, PAIR_FEATURES, 3);
        for (i, row) in index.chunks_exact(3).enumerate() {
            let mut mine: Vec<u16> = row.iter().map(|&j| j as u16).collect();
            let mut theirs = reference[i].clone();
            mine.sort_unstable();
            theirs.sort_unstable();
            assert_eq!(mine, theirs, "point {i}");
        }
    }
}
