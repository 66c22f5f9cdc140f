//! The labelers' loss math and the progress construction (paper section III-B), as plain
//! functions over tensors so that each can be checked against hand-computed values.
//!
//! Labels are the paper's `-1 / 0 / +1`; a function over a subset (strict: `y != 0`, tie or
//! same: `y == 0`) averages over that subset and is `0` (still part of the graph) when the
//! subset is empty.

use burn::tensor::activation::{relu, softplus};
use burn::tensor::{Device, Int, Tensor, TensorData};

/// A `[n]` float tensor from values.
pub(crate) fn floats(values: Vec<f32>, device: &Device) -> Tensor<1> {
    let n = values.len();
    Tensor::from_data(TensorData::new(values, [n]), device)
}

/// A `[n]` index tensor.
pub(crate) fn indices(values: &[usize], device: &Device) -> Tensor<1, Int> {
    let v: Vec<i64> = values.iter().map(|&i| i as i64).collect();
    Tensor::from_data(TensorData::new(v, [values.len()]), device)
}

/// A tensor's values on the host.
pub(crate) fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data_as::<f32>()
        .try_into_vec::<f32>()
        .expect("f32 data reads back as f32")
}

/// Mean of `values` over the entries where `mask` is 1 (`0` for an empty mask).
fn masked_mean(values: Tensor<1>, mask: Vec<f32>) -> Tensor<1> {
    let count: f32 = mask.iter().sum();
    let device = values.device();
    (values * floats(mask, &device)).sum() / count.max(1.0)
}

fn strict_mask(y: &[i8]) -> Vec<f32> {
    y.iter().map(|&v| f32::from(u8::from(v != 0))).collect()
}

fn tie_mask(y: &[i8]) -> Vec<f32> {
    y.iter().map(|&v| f32::from(u8::from(v == 0))).collect()
}

fn signs(y: &[i8], device: &Device) -> Tensor<1> {
    floats(y.iter().map(|&v| f32::from(v)).collect(), device)
}

/// Importance strict-preference loss: mean over `y != 0` of
/// `log(1 + exp(-y * delta / tau))`, with `delta = r1 - r0`.
pub fn strict_loss(delta: Tensor<1>, y: &[i8], tau: f32) -> Tensor<1> {
    let device = delta.device();
    let z = (signs(y, &device) * delta).neg() / tau;
    masked_mean(softplus(z, 1.0), strict_mask(y))
}

/// Importance tie loss: mean over `y == 0` of `max(0, |delta| - margin)^2`.
pub fn tie_loss(delta: Tensor<1>, y: &[i8], margin: f32) -> Tensor<1> {
    masked_mean(relu(delta.abs() - margin).powi_scalar(2), tie_mask(y))
}

/// Progress ranking loss: mean over `y != 0` of `log(1 + exp(y * delta / tau))`, with
/// `delta = p0 - p1`. The sign is the paper's: `y = +1` says window 0 comes first, so a good
/// prediction has `delta < 0` and a small loss.
pub fn rank_loss(delta: Tensor<1>, y: &[i8], tau: f32) -> Tensor<1> {
    let device = delta.device();
    let z = signs(y, &device) * delta / tau;
    masked_mean(softplus(z, 1.0), strict_mask(y))
}

/// Progress same-margin loss: mean over `y == 0` of `max(0, |delta| - margin)^2` (the form of
/// [`tie_loss`]).
pub fn same_loss(delta: Tensor<1>, y: &[i8], margin: f32) -> Tensor<1> {
    tie_loss(delta, y, margin)
}

/// Positive progress increments from the head's raw outputs:
/// `Delta = log(1 + softplus(z)) + eps`.
pub fn increments<const D: usize>(z: Tensor<D>, eps: f32) -> Tensor<D> {
    softplus(z, 1.0).log1p() + eps
}

/// The progress construction. `delta` is `[E, Tmax - 1]`: row `e` holds the increments
/// `Delta_1..Delta_{T_e - 1}` of an episode of `lengths[e] = T_e >= 2` frames (entries past
/// `T_e - 1` are ignored). Returns the weights `w = Delta / max(sum Delta, eps)` (`[E, Tmax - 1]`,
/// zero past `T_e - 1`) and the progress `p` (`[E, Tmax]`): `p_1 = 0`,
/// `p_t = sum_{n<t} w_n`, so `p_{T_e} = 1`; entries past `T_e` repeat 1.
pub fn progress_from_increments(
    delta: Tensor<2>,
    lengths: &[usize],
    eps: f32,
) -> (Tensor<2>, Tensor<2>) {
    let device = delta.device();
    let [e, cols] = delta.dims();
    assert_eq!(e, lengths.len(), "one length per row");
    let mut mask = vec![0.0f32; e * cols];
    for (row, &len) in lengths.iter().enumerate() {
        assert!(
            (2..=cols + 1).contains(&len),
            "episode length {len} for {cols} increments"
        );
        mask[row * cols..row * cols + len - 1].fill(1.0);
    }
    let mask: Tensor<2> = floats(mask, &device).reshape([e, cols]);
    let delta = delta * mask;
    let total = delta.clone().sum_dim(1).clamp_min(eps);
    let w = delta / total;
    let p = Tensor::cat(vec![Tensor::zeros([e, 1], &device), w.clone().cumsum(1)], 1);
    (w, p)
}

/// Jump penalty on weights `w` (`[E, Tmax - 1]` as from [`progress_from_increments`]): per
/// episode the mean over `t` of `[max(0, (T - 1) * w_t - gamma)]^2`, averaged over episodes.
/// Measuring `w_t` in units of the uniform step `1 / (T - 1)` keeps the penalty (and its
/// weight) independent of the episode length; it is the paper's `w_t > gamma / (T - 1)`.
pub fn jump_loss(w: Tensor<2>, lengths: &[usize], gamma: f32) -> Tensor<1> {
    let device = w.device();
    let [e, cols] = w.dims();
    let (mut scale, mut weight) = (vec![0.0f32; e * cols], vec![0.0f32; e * cols]);
    for (row, &len) in lengths.iter().enumerate() {
        let steps = len - 1;
        scale[row * cols..row * cols + steps].fill(steps as f32);
        weight[row * cols..row * cols + steps].fill(1.0 / (steps * e) as f32);
    }
    let scale: Tensor<2> = floats(scale, &device).reshape([e, cols]);
    let weight: Tensor<2> = floats(weight, &device).reshape([e, cols]);
    // Padded entries have scale 0, so relu(0 - gamma) = 0 there for gamma >= 0.
    let excess = relu(w * scale - gamma).powi_scalar(2);
    (excess * weight).sum()
}

/// Mean progress of windows of `window_len` frames: `p` is `[E, Tmax]`, `windows[i]` is
/// `(row, start, length of that row's episode)`; frames past the episode's end repeat its last
/// frame. Returns `[windows.len()]`.
pub fn window_progress(
    p: Tensor<2>,
    windows: &[(usize, usize, usize)],
    window_len: usize,
) -> Tensor<1> {
    let device = p.device();
    let [_, cols] = p.dims();
    let mut idx = Vec::with_capacity(windows.len() * window_len);
    for &(row, start, len) in windows {
        for j in 0..window_len {
            idx.push(row * cols + (start + j).min(len - 1));
        }
    }
    let flat: Tensor<1> = p.reshape([-1]);
    flat.select(0, indices(&idx, &device))
        .reshape([windows.len(), window_len])
        .mean_dim(1)
        .reshape([-1])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dev() -> Device {
        Device::flex()
    }

    fn scalar<const D: usize>(t: Tensor<D>) -> f32 {
        to_vec(t)[0]
    }

    fn sp(x: f32) -> f32 {
        (1.0 + x.exp()).ln()
    }

    #[test]
    fn strict_and_tie_by_hand() {
        let delta = floats(vec![0.3, -0.2, 0.05, -0.4], &dev());
        let y = [1, 1, 0, 0];
        let tau = 0.1;
        let expected = (sp(-3.0) + sp(2.0)) / 2.0;
        assert!((scalar(strict_loss(delta.clone(), &y, tau)) - expected).abs() < 1e-5);
        // Ties: |0.05| - 0.1 < 0 -> 0; |-0.4| - 0.1 = 0.3 -> 0.09; mean 0.045.
        assert!((scalar(tie_loss(delta.clone(), &y, 0.1)) - 0.045).abs() < 1e-6);
        // y = -1 flips the sign.
        let expected = (sp(3.0) + sp(-2.0)) / 2.0;
        assert!((scalar(strict_loss(delta, &[-1, -1, 0, 0], tau)) - expected).abs() < 1e-5);
    }

    #[test]
    fn empty_subsets_are_zero() {
        let delta = floats(vec![0.5, -0.5], &dev());
        assert_eq!(scalar(strict_loss(delta.clone(), &[0, 0], 0.1)), 0.0);
        assert_eq!(scalar(tie_loss(delta.clone(), &[1, -1], 0.1)), 0.0);
        assert_eq!(scalar(rank_loss(delta.clone(), &[0, 0], 0.1)), 0.0);
        assert_eq!(scalar(same_loss(delta, &[1, 1], 0.0)), 0.0);
    }

    #[test]
    fn rank_and_same_by_hand() {
        // delta = p0 - p1; y = +1 (window 0 first) with delta = -0.2 is right: small loss.
        let delta = floats(vec![-0.2, 0.1, 0.02, 0.3], &dev());
        let y = [1, 1, 0, 0];
        let expected = (sp(-2.0) + sp(1.0)) / 2.0;
        assert!((scalar(rank_loss(delta.clone(), &y, 0.1)) - expected).abs() < 1e-5);
        // Same: margin 0.05 -> [0, 0.25^2] mean.
        assert!((scalar(same_loss(delta, &y, 0.05)) - 0.0625 / 2.0).abs() < 1e-6);
    }

    #[test]
    fn increments_by_hand() {
        let z = floats(vec![0.0, 2.0, -30.0], &dev());
        let d = to_vec(increments(z, 1e-3));
        assert!((d[0] - (1.0 + sp(0.0)).ln() - 1e-3).abs() < 1e-6);
        assert!((d[1] - (1.0 + sp(2.0)).ln() - 1e-3).abs() < 1e-6);
        assert!((d[2] - 1e-3).abs() < 1e-6);
    }

    #[test]
    fn progress_construction() {
        // Two episodes: T = 4 (increments 1, 2, 1) and T = 3 (increments 3, 1, pad 9).
        let delta: Tensor<2> = floats(vec![1.0, 2.0, 1.0, 3.0, 1.0, 9.0], &dev()).reshape([2, 3]);
        let (w, p) = progress_from_increments(delta, &[4, 3], 1e-6);
        let w = to_vec(w);
        let p = to_vec(p);
        let expected_w = [0.25, 0.5, 0.25, 0.75, 0.25, 0.0];
        let expected_p = [0.0, 0.25, 0.75, 1.0, 0.0, 0.75, 1.0, 1.0];
        for (a, b) in w.iter().zip(expected_w) {
            assert!((a - b).abs() < 1e-6, "{w:?}");
        }
        for (a, b) in p.iter().zip(expected_p) {
            assert!((a - b).abs() < 1e-6, "{p:?}");
        }
    }

    #[test]
    fn progress_is_monotone_from_zero_to_one() {
        let raw: Vec<f32> = (0..40)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) * 1.7)
            .collect();
        let delta = increments(floats(raw, &dev()).reshape([1, 40]), 1e-4);
        let (_, p) = progress_from_increments(delta, &[41], 1e-4);
        let p = to_vec(p);
        assert_eq!(p[0], 0.0);
        assert!(p.windows(2).all(|w| w[1] > w[0]), "{p:?}");
        assert!((p[40] - 1.0).abs() < 1e-5);
    }

    #[test]
    fn jump_by_hand() {
        // T = 5: uniform w = 0.25; (T-1) w = [0.4, 2.4, 0.8, 0.4] for w below; gamma = 2
        // -> excess [0, 0.4, 0, 0] -> squared mean 0.16 / 4 = 0.04. Second episode T = 3,
        // w = [0.5, 0.5] -> (T-1) w = 1 -> 0. Average over episodes: 0.02.
        let w: Tensor<2> =
            floats(vec![0.1, 0.6, 0.2, 0.1, 0.5, 0.5, 0.0, 0.0], &dev()).reshape([2, 4]);
        let j = scalar(jump_loss(w, &[5, 3], 2.0));
        assert!((j - 0.02).abs() < 1e-6, "{j}");
    }

    #[test]
    fn window_means_clip_at_the_end() {
        let p: Tensor<2> = floats(vec![0.0, 0.2, 0.4, 0.6, 0.8, 1.0], &dev()).reshape([2, 3]);
        let v = to_vec(window_progress(p, &[(0, 0, 3), (1, 1, 3)], 4));
        // Row 0 frames 0,1,2,2 -> (0 + .2 + .4 + .4) / 4; row 1 frames 1,2,2,2 -> (.8 + 3) / 4.
        assert!((v[0] - 0.25).abs() < 1e-6);
        assert!((v[1] - 0.95).abs() < 1e-6);
    }
}
