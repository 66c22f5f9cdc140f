//! Naive reference implementations (`std` feature): the textbook forms the fast paths are
//! tested and benchmarked against. Slow on purpose; never used by the engine.
//!
//! - [`knn`]: full sort of every row by `(key, index)`, with the same key as the fast path.
//! - [`EdgeConvBn`]: one EdgeConv layer with its BatchNorm *unfolded*, computed edge by edge:
//!   `max_j LeakyReLU(BN(W [x_i, x_j - x_i] + c))`.
//! - [`NaiveEncoder`]: the whole DGCNN from bundle-order (folded) weights, edge by edge.

use std::vec;
use std::vec::Vec;

use crate::kernels::leaky;
use crate::layout::{EncoderLayout, PAIR_FEATURES};

/// kNN graph of the `n` rows of `x` (`c` features each): per row the `k` smallest keys
/// `|x_j|^2 - 2 x_i . x_j` (the squared distance minus a row constant), sorted by
/// `(key, index)`. Keys are computed in the fast path's order (ascending channel).
pub fn knn(x: &[f32], n: usize, c: usize, k: usize) -> Vec<Vec<u16>> {
    let row = |i: usize| &x[i * c..(i + 1) * c];
    let norms: Vec<f32> = (0..n)
        .map(|j| {
            let mut s = 0.0_f32;
            for &v in row(j) {
                s += v * v;
            }
            s
        })
        .collect();
    (0..n)
        .map(|i| {
            let keys: Vec<f32> = (0..n)
                .map(|j| {
                    let mut dot = 0.0_f32;
                    for (&a, &b) in row(i).iter().zip(row(j)) {
                        dot += a * b;
                    }
                    norms[j] - 2.0 * dot
                })
                .collect();
            let mut order: Vec<usize> = (0..n).collect();
            order.sort_by(|&a, &b| keys[a].total_cmp(&keys[b]).then(a.cmp(&b)));
            order[..k].iter().map(|&j| j as u16).collect()
        })
        .collect()
}

/// One EdgeConv layer with an unfolded BatchNorm.
#[derive(Clone, Debug, PartialEq)]
pub struct EdgeConvBn {
    /// Input width.
    pub c_in: usize,
    /// Output width.
    pub c_out: usize,
    /// Convolution weight `[c_out][2 c_in]` over `[x_i, x_j - x_i]`.
    pub weight: Vec<f32>,
    /// Convolution bias `[c_out]`.
    pub bias: Vec<f32>,
    /// BatchNorm scale (may be negative).
    pub gamma: Vec<f32>,
    /// BatchNorm shift.
    pub beta: Vec<f32>,
    /// BatchNorm running mean.
    pub mean: Vec<f32>,
    /// BatchNorm running variance.
    pub var: Vec<f32>,
    /// BatchNorm epsilon.
    pub eps: f32,
}

impl EdgeConvBn {
    /// The folded weight `[c_out][2 c_in]` and bias `[c_out]` the exporter writes:
    /// `W' = diag(s) W`, `b' = s (c - mean) + beta`, `s = gamma / sqrt(var + eps)`.
    pub fn folded(&self) -> (Vec<f32>, Vec<f32>) {
        let mut weight = self.weight.clone();
        let mut bias = vec![0.0; self.c_out];
        for o in 0..self.c_out {
            let s = self.gamma[o] / (self.var[o] + self.eps).sqrt();
            for w in &mut weight[o * 2 * self.c_in..(o + 1) * 2 * self.c_in] {
                *w *= s;
            }
            bias[o] = s * (self.bias[o] - self.mean[o]) + self.beta[o];
        }
        (weight, bias)
    }

    /// The layer over the `n` rows of `x` with the neighbour lists `nbr`, edge by edge, BN after
    /// the convolution, the activation, then the max: `n x c_out` values.
    pub fn forward(&self, x: &[f32], n: usize, nbr: &[Vec<u16>]) -> Vec<f32> {
        let (c_in, c_out) = (self.c_in, self.c_out);
        let mut y = vec![f32::NEG_INFINITY; n * c_out];
        let mut edge = vec![0.0_f32; 2 * c_in];
        for i in 0..n {
            let xi = &x[i * c_in..(i + 1) * c_in];
            for &j in &nbr[i] {
                let xj = &x[usize::from(j) * c_in..(usize::from(j) + 1) * c_in];
                for c in 0..c_in {
                    edge[c] = xi[c];
                    edge[c_in + c] = xj[c] - xi[c];
                }
                for o in 0..c_out {
                    let w = &self.weight[o * 2 * c_in..(o + 1) * 2 * c_in];
                    let mut u = self.bias[o];
                    for (&w, &e) in w.iter().zip(&edge) {
                        u += w * e;
                    }
                    let bn = self.gamma[o] * (u - self.mean[o]) / (self.var[o] + self.eps).sqrt()
                        + self.beta[o];
                    let v = leaky(bn);
                    if v > y[i * c_out + o] {
                        y[i * c_out + o] = v;
                    }
                }
            }
        }
        y
    }
}

/// The whole DGCNN computed naively from bundle-order (BatchNorm folded) weights: every edge
/// feature convolved, neighbours by full sorts.
#[derive(Clone, Debug)]
pub struct NaiveEncoder {
    /// The network layout.
    pub layout: EncoderLayout,
    /// Neighbours per point.
    pub k: usize,
    /// Weights in bundle order.
    pub weights: Vec<f32>,
}

impl NaiveEncoder {
    /// The latent of `cloud`.
    pub fn forward(&self, cloud: &[[f32; PAIR_FEATURES]]) -> Vec<f32> {
        let n = cloud.len();
        let w = &self.weights;
        let mut x: Vec<f32> = cloud.iter().flatten().copied().collect();
        let mut c_in = PAIR_FEATURES;
        let mut concat: Vec<Vec<f32>> = vec![Vec::new(); n];
        for layer in self.layout.edge_layers() {
            let nbr = knn(&x, n, c_in, self.k);
            let c_out = layer.c_out;
            let weight = &w[layer.weight..layer.bias];
            let bias = &w[layer.bias..layer.bias + c_out];
            let mut y = vec![0.0_f32; n * c_out];
            for i in 0..n {
                for o in 0..c_out {
                    let wo = &weight[o * 2 * c_in..(o + 1) * 2 * c_in];
                    let mut best = f32::NEG_INFINITY;
                    for &j in &nbr[i] {
                        let j = usize::from(j);
                        let mut u = bias[o];
                        for c in 0..c_in {
                            u += wo[c] * x[i * c_in + c];
                        }
                        for c in 0..c_in {
                            u += wo[c_in + c] * (x[j * c_in + c] - x[i * c_in + c]);
                        }
                        best = best.max(leaky(u));
                    }
                    y[i * c_out + o] = best;
                }
                concat[i].extend_from_slice(&y[i * c_out..(i + 1) * c_out]);
            }
            x = y;
            c_in = c_out;
        }
        let shared = self.layout.shared;
        let mut max = vec![f32::NEG_INFINITY; shared.fan_out];
        let mut sum = vec![0.0_f32; shared.fan_out];
        for h in &concat {
            for o in 0..shared.fan_out {
                let wo = &w[shared.weight + o * shared.fan_in..][..shared.fan_in];
                let mut u = w[shared.bias + o];
                for (&w, &h) in wo.iter().zip(h) {
                    u += w * h;
                }
                let v = leaky(u);
                max[o] = max[o].max(v);
                sum[o] += v;
            }
        }
        let pooled: Vec<f32> = max
            .into_iter()
            .chain(sum.into_iter().map(|s| s / n as f32))
            .collect();
        let latent = self.layout.latent;
        let mut z: Vec<f32> = (0..latent.fan_out)
            .map(|o| {
                let wo = &w[latent.weight + o * latent.fan_in..][..latent.fan_in];
                let mut u = w[latent.bias + o];
                for (&w, &g) in wo.iter().zip(&pooled) {
                    u += w * g;
                }
                u
            })
            .collect();
        let norm = z.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        for v in &mut z {
            *v /= norm;
        }
        z
    }
}
