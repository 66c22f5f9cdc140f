//! A plain single-precision matrix product on the encoder's own register tiles: the benches'
//! yardstick of one core's throughput at each [`SimdLevel`]. `benches/runtime.rs` divides an
//! encoder's operations ([`crate::cost`]) by the best measured throughput (this product, or an
//! independent sgemm at the best level) and reports the encoder's time as a share of that floor.
//!
//! The product is the same [`kernels::gemm`] the encoder runs (the tile shapes of
//! `kernels::*_TILE`), on caller-owned buffers, so it allocates nothing.

use crate::kernels::{self, Mat, MulAdd, PANEL, Panels, SimdLevel};
#[cfg(target_arch = "x86_64")]
use crate::kernels::{Fma256, Fma512};

/// Rows of `k` values of the product's scratch (see [`matmul`]).
pub const SCRATCH_ROWS: usize = kernels::BLOCK_ROWS;

/// Values [`to_panels`] writes for a `rows x cols` matrix (the panel layout has no padding).
pub const fn panel_len(rows: usize, cols: usize) -> usize {
    rows * cols
}

/// Copies the row-major `rows x cols` matrix `b` into `out` in the panel-major layout the
/// product reads (columns in panels of 32, each panel a contiguous block).
///
/// # Panics
/// When `b` or `out` is shorter than `rows * cols`.
pub fn to_panels(b: &[f32], rows: usize, cols: usize, out: &mut [f32]) {
    let (b, out) = (&b[..rows * cols], &mut out[..rows * cols]);
    for (r, row) in b.chunks_exact(cols).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            out[kernels::panel_index(r, c, rows, cols)] = v;
        }
    }
}

/// `c = a b` for the row-major `m x k` matrix `a`, the `k x n` matrix `b_panels` (from
/// [`to_panels`]) and the row-major `m x n` output `c`, at `level`; `scratch` holds at least
/// `SCRATCH_ROWS * k` values. Returns `false` (and computes nothing) when this CPU lacks `level`.
///
/// # Panics
/// When a buffer is shorter than its shape says.
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    level: SimdLevel,
    a: &[f32],
    b_panels: &[f32],
    (m, k, n): (usize, usize, usize),
    scratch: &mut [f32],
    c: &mut [f32],
) -> bool {
    if !level.is_supported() {
        return false;
    }
    let x = Mat {
        data: &a[..m * k],
        stride: k,
        rows: m,
        cols: k,
    };
    let w = Panels {
        data: &b_panels[..k * n],
        rows: k,
        cols: n,
    };
    let c = &mut c[..m * n];
    let block = &mut scratch[..SCRATCH_ROWS * k];
    let mut store = |r: usize, o0: usize, v: &[f32]| c[r * n + o0..][..v.len()].copy_from_slice(v);
    match level {
        #[cfg(target_arch = "x86_64")]
        SimdLevel::Avx512 => {
            // SAFETY: `level.is_supported()` was checked above.
            unsafe { matmul_avx512(x, w, block, &mut store) }
        }
        #[cfg(target_arch = "x86_64")]
        SimdLevel::Avx2 => {
            // SAFETY: as above.
            unsafe { matmul_avx2(x, w, block, &mut store) }
        }
        _ => {
            const { assert!(PANEL.is_multiple_of(kernels::PORTABLE_TILE.1)) };
            kernels::gemm::<{ kernels::PORTABLE_TILE.0 }, { kernels::PORTABLE_TILE.1 }, _>(
                MulAdd, x, w, None, block, store,
            );
        }
    }
    true
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,popcnt")]
fn matmul_avx2(
    x: Mat<'_>,
    w: Panels<'_>,
    block: &mut [f32],
    store: &mut dyn FnMut(usize, usize, &[f32]),
) {
    // SAFETY: only called when AVX2 and FMA are supported (see `matmul`).
    let kernel = unsafe { Fma256::new_unchecked() };
    kernels::gemm::<{ kernels::AVX2_TILE.0 }, { kernels::AVX2_TILE.1 }, _>(
        kernel, x, w, None, block, store,
    );
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,popcnt")]
fn matmul_avx512(
    x: Mat<'_>,
    w: Panels<'_>,
    block: &mut [f32],
    store: &mut dyn FnMut(usize, usize, &[f32]),
) {
    // SAFETY: only called when AVX-512F is supported (see `matmul`).
    let kernel = unsafe { Fma512::new_unchecked() };
    kernels::gemm::<{ kernels::AVX512_TILE.0 }, { kernels::AVX512_TILE.1 }, _>(
        kernel, x, w, None, block, store,
    );
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::prng::SplitMix64;
    use std::vec;
    use std::vec::Vec;

    #[test]
    fn the_product_matches_a_plain_triple_loop_at_every_level() {
        // Shapes off every tile and panel width.
        let (m, k, n) = (37, 29, 45);
        let mut rng = SplitMix64::new(3);
        let a: Vec<f32> = (0..m * k).map(|_| rng.next_signed()).collect();
        let b: Vec<f32> = (0..k * n).map(|_| rng.next_signed()).collect();
        let mut panels = vec![0.0; panel_len(k, n)];
        to_panels(&b, k, n, &mut panels);
        let mut want = vec![0.0_f64; m * n];
        for i in 0..m {
            for j in 0..n {
                want[i * n + j] = (0..k)
                    .map(|c| f64::from(a[i * k + c]) * f64::from(b[c * n + j]))
                    .sum();
            }
        }
        let mut scratch = vec![0.0; SCRATCH_ROWS * k];
        for level in SimdLevel::ALL {
            let mut c = vec![f32::NAN; m * n];
            if !matmul(level, &a, &panels, (m, k, n), &mut scratch, &mut c) {
                continue;
            }
            let worst = c
                .iter()
                .zip(&want)
                .map(|(&g, &w)| (f64::from(g) - w).abs())
                .fold(0.0, f64::max);
            // 29 products of values in [-1, 1]: a few ulps of the sum's magnitude.
            assert!(worst < 1e-5, "{level:?}: max abs error {worst}");
        }
    }
}
