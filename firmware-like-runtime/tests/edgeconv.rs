//! The fast EdgeConv (decomposed, BatchNorm folded, gather fused with the max) against a naive
//! edge-feature implementation with the BatchNorm unfolded and negative scales, layer by layer,
//! on random clouds, at every instruction-set level this CPU has.
//!
//! Each layer is compared on identical inputs and the same neighbour graph (the fast path's), so
//! the difference is the decomposition's rounding alone. The graph itself is checked separately:
//! at the unfused level it equals the naive kNN exactly (same keys, full sort); at the fused
//! levels every selected neighbour is at most 1e-5 (in key) beyond the exact k-th nearest.

use firmware_like_runtime::encoder::Encoder;
use firmware_like_runtime::kernels::SimdLevel;
use firmware_like_runtime::layout::{self, EncoderLayout, PAIR_FEATURES};
use firmware_like_runtime::prng::SplitMix64;
use firmware_like_runtime::reference::{self, EdgeConvBn, NaiveEncoder};

/// Max abs error allowed between fast and naive EdgeConv outputs.
const TOLERANCE: f32 = 1e-5;

fn edge_layer(rng: &mut SplitMix64, c_in: usize, c_out: usize) -> EdgeConvBn {
    let bound = (6.0 / (2 * c_in + c_out) as f32).sqrt();
    let mut v = |n: usize, scale: f32, offset: f32| -> Vec<f32> {
        (0..n).map(|_| offset + scale * rng.next_signed()).collect()
    };
    let weight = v(c_out * 2 * c_in, bound, 0.0);
    let bias = v(c_out, 0.2, 0.0);
    // Scales of both signs, some small: what a trained BatchNorm can hold.
    let gamma = v(c_out, 1.5, 0.0);
    let beta = v(c_out, 0.5, 0.0);
    let mean = v(c_out, 0.5, 0.0);
    let var = v(c_out, 0.75, 1.25);
    EdgeConvBn {
        c_in,
        c_out,
        weight,
        bias,
        gamma,
        beta,
        mean,
        var,
        eps: 1e-5,
    }
}

struct Case {
    layers: Vec<EdgeConvBn>,
    layout: EncoderLayout,
    weights: Vec<f32>,
}

fn case(seed: u64, widths: &[usize], shared: usize, latent: usize) -> Case {
    let mut rng = SplitMix64::new(seed);
    let layout = EncoderLayout::new(widths, shared, latent).unwrap();
    let mut weights = vec![0.0; layout.total];
    let mut layers = Vec::new();
    for edge in layout.edge_layers() {
        let layer = edge_layer(&mut rng, edge.c_in, edge.c_out);
        let (w, b) = layer.folded();
        weights[edge.weight..edge.bias].copy_from_slice(&w);
        weights[edge.bias..edge.bias + edge.c_out].copy_from_slice(&b);
        layers.push(layer);
    }
    for dense in [layout.shared, layout.latent] {
        let bound = (6.0 / (dense.fan_in + dense.fan_out) as f32).sqrt();
        for v in &mut weights[dense.weight..dense.end()] {
            *v = bound * rng.next_signed();
        }
    }
    assert!(
        layers.iter().flat_map(|l| &l.gamma).any(|&g| g < 0.0),
        "negative BatchNorm scales present"
    );
    Case {
        layers,
        layout,
        weights,
    }
}

fn random_cloud<const P: usize>(rng: &mut SplitMix64, cloud: &mut [[f32; PAIR_FEATURES]; P]) {
    for (i, p) in cloud.iter_mut().enumerate() {
        let a = i < P / 2;
        let offset = if a { -0.05 } else { 0.05 };
        *p = [
            offset + 0.08 * rng.next_signed(),
            0.08 * rng.next_signed(),
            0.08 * rng.next_signed(),
            if a { 1.0 } else { 0.0 },
            if a { 0.0 } else { 1.0 },
        ];
    }
}

/// Exact squared distances in f64 between rows of `x`.
fn dist(x: &[f32], c: usize, i: usize, j: usize) -> f64 {
    (0..c)
        .map(|d| f64::from(x[i * c + d]) - f64::from(x[j * c + d]))
        .map(|v| v * v)
        .sum()
}

/// Runs the per-layer comparison for an encoder type; returns the max abs error seen.
fn compare<
    const P: usize,
    const K: usize,
    const W: usize,
    const CAT: usize,
    const S: usize,
    const L: usize,
    const ENC: usize,
>(
    seeds: std::ops::Range<u64>,
    widths: &[usize],
    shared: usize,
    latent: usize,
) -> f32 {
    let mut worst = 0.0_f32;
    for seed in seeds {
        let case = case(seed, widths, shared, latent);
        let mut enc = Encoder::<P, K, W, CAT, S, L, ENC>::boxed(case.layout, K).unwrap();
        enc.set_weights(&case.weights).unwrap();
        let mut rng = SplitMix64::new(seed ^ 0xc10d);
        random_cloud(&mut rng, enc.cloud_mut());
        let cloud: Vec<f32> = enc.cloud().iter().flatten().copied().collect();
        for level in SimdLevel::ALL {
            if !enc.set_simd_level(level) {
                continue;
            }
            let z = enc.forward().to_vec();
            let mut input = cloud.clone();
            for (l, (edge, layer)) in case
                .layout
                .edge_layers()
                .iter()
                .zip(&case.layers)
                .enumerate()
            {
                let nbr: Vec<Vec<u16>> = enc.neighbours(l).iter().map(|row| row.to_vec()).collect();
                let exact = reference::knn(&input, P, edge.c_in, K);
                if level == SimdLevel::Portable {
                    assert_eq!(nbr, exact, "seed {seed} layer {l}: kNN graph");
                } else {
                    for (i, row) in nbr.iter().enumerate() {
                        let mut all: Vec<f64> =
                            (0..P).map(|j| dist(&input, edge.c_in, i, j)).collect();
                        let kth = *all.select_nth_unstable_by(K - 1, f64::total_cmp).1;
                        for &j in row {
                            let d = dist(&input, edge.c_in, i, usize::from(j));
                            assert!(
                                d <= kth + 1e-5,
                                "seed {seed} layer {l} row {i}: {d} vs k-th {kth}"
                            );
                        }
                    }
                }
                let naive = layer.forward(&input, P, &nbr);
                let fast: Vec<f32> = enc
                    .edge_features()
                    .iter()
                    .flat_map(|row| {
                        row[edge.concat_offset..edge.concat_offset + edge.c_out]
                            .iter()
                            .copied()
                    })
                    .collect();
                let err = naive
                    .iter()
                    .zip(&fast)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f32::max);
                assert!(
                    err <= TOLERANCE,
                    "seed {seed} layer {l} {level:?}: max abs error {err:e}"
                );
                worst = worst.max(err);
                input = fast;
            }
            // End to end against the naive encoder from the folded weights: the latent agrees
            // up to rounding (a near-tie in a deeper kNN graph could pick another neighbour, so
            // this bound is on the cosine, the per-layer bound above is the exact one).
            let naive = NaiveEncoder {
                layout: case.layout,
                k: K,
                weights: case.weights.clone(),
            }
            .forward(enc.cloud());
            let cosine: f32 = naive.iter().zip(&z).map(|(a, b)| a * b).sum();
            assert!(
                cosine > 0.9999,
                "seed {seed} {level:?}: latent cosine {cosine}"
            );
        }
    }
    worst
}

#[test]
fn fast_edgeconv_matches_naive_edge_features_at_the_default_budget() {
    const ENC: usize = layout::encoder_params(&[64, 64, 128], 256, 64);
    let worst = compare::<256, 16, 128, 256, 256, 64, ENC>(0..2, &[64, 64, 128], 256, 64);
    eprintln!("max abs error fast vs naive EdgeConv (256 points, 64/64/128): {worst:e}");
}

#[test]
fn fast_edgeconv_matches_naive_with_ragged_widths() {
    // Widths that are not multiples of the tile and panel widths, a point count that is not a
    // multiple of the row tiles: every remainder path.
    const ENC: usize = layout::encoder_params(&[20, 37], 50, 7);
    let worst = compare::<70, 5, 37, 57, 50, 7, ENC>(10..14, &[20, 37], 50, 7);
    eprintln!("max abs error fast vs naive EdgeConv (70 points, 20/37): {worst:e}");
}
