//! The DGCNN relationship encoder: one pair cloud to an L2-normalised latent `z`.
//!
//! Owns the encoder's weights (engine storage layout, see [`crate::layout`]) and every buffer
//! of its forward pass; sized by const parameters, allocation-free, one thread, a fixed order of
//! operations.
//!
//! # Network
//! Input: `P` points of [`PAIR_FEATURES`] features (xyz centred on the pair centroid, one-hot
//! of entity a / b). Then:
//!
//! 1. EdgeConv layers `l = 1..=n` (widths from the spec). Each builds a kNN graph on its *input*
//!    features (all channels, as in DGCNN's classification network; for the first layer xyz and
//!    the one-hot, so points of the other entity are `sqrt 2` further away), k neighbours per
//!    point, the point itself included, exact, ties broken by the lower index. Then
//!    `y_i = max_{j in N(i)} LeakyReLU_0.2(BN(W [x_i, x_j - x_i]))`.
//! 2. The outputs of all EdgeConv layers are concatenated per point, then a shared 1x1 layer
//!    `LeakyReLU_0.2(BN(W h_i))` of `shared_width` channels.
//! 3. Global max pooling and mean pooling over the points, concatenated (`2 shared_width`).
//! 4. A linear layer to `latent_dim`, then `z / max(|z|, 1e-12)` (PyTorch's `F.normalize`).
//!
//! BatchNorm is folded into the weights and biases when the model is exported; the bundle holds
//! the folded `W` and `b` (`BN(W u + c) = diag(s) W u + s (c - mu) + beta`, `s = gamma / sqrt(var + eps)`).
//!
//! # The exact EdgeConv decomposition
//! Split the folded weight `W = [W_a | W_b]` into the columns that act on `x_i` and on
//! `x_j - x_i`. The pre-activation of edge `(i, j)` is
//!
//! ```text
//! u_ij = W_a x_i + W_b (x_j - x_i) + b = (W_a - W_b) x_i + W_b x_j + b = A_i + B_j + b,
//! A = X (W_a - W_b)^T,   B = X W_b^T.
//! ```
//!
//! LeakyReLU is strictly increasing, so `max_j act(u_ij) = act(max_j u_ij)`, and as `A_i + b`
//! does not depend on `j`, `max_j u_ij = A_i + b + max_j B_j` (channel-wise). Hence
//!
//! ```text
//! y_i = act(A_i + b + max_{j in N(i)} B_j).
//! ```
//!
//! The sign of the BatchNorm scale does not matter: it is folded into `W` before the maximum,
//! and the maximum is taken of the actual pre-activations. (What a negative scale breaks is the
//! other order, BN after the max: `max_j s u_j = s min_j u_j` for `s < 0`.) A layer then costs two
//! 1x1 convolutions, `O(N C_in C_out)`, plus the gather-max `O(N k C_out)`, instead of the
//! `O(N k C_in C_out)` of convolving every edge feature.
//!
//! In floating point the identity `max_j fl(c + B_j) = fl(c + max_j B_j)` is exact too, since
//! rounding is monotone (`x <= y` implies `fl(c + x) <= fl(c + y)`). What differs from the
//! edge-feature form is only the rounding of `(W_a - W_b) x_i + W_b x_j` against
//! `W_a x_i + W_b (x_j - x_i)`: a few ulps of the pre-activation. The tests compare this fast
//! path with a naive edge-feature implementation that applies BatchNorm after the convolution
//! (unfolded, with negative scales): max abs error at most `1e-5` (measured values are in the
//! test's output).
//!
//! # kNN and neighbour selection
//! Distances are ranked by the key `|x_j|^2 - 2 x_i . x_j`, the squared distance minus the
//! row constant `|x_i|^2`; the dot products are one matrix product (`X X^T`, by tiles of rows
//! that stay in L1), and each row's k smallest keys are selected as soon as the row's keys exist
//! (no `N x N` matrix, no sort): see [`crate::kernels`]. The gather of the neighbours' `B_j` is
//! fused with their maximum.

use core::mem::MaybeUninit;

use crate::kernels::{self, Compare, Mat, MulAdd, PANEL, Panels, SimdLevel, TileKernel};
#[cfg(target_arch = "x86_64")]
use crate::kernels::{Fma256, Fma512};
use crate::layout::{self, CapacityError, EncoderLayout, PAIR_FEATURES};
use crate::plan::{Plan, ValueDefect};

/// Rows per tile of the kNN key computation: 24 rows of 256..1024 keys stay in L1/L2 until
/// their neighbours are selected. A multiple of every level's register-tile rows (4, 6, 8), so
/// no row of a tile takes the one-row remainder path.
const TILE: usize = 24;
const _: () = assert!(
    TILE.is_multiple_of(kernels::PORTABLE_TILE.0)
        && TILE.is_multiple_of(kernels::AVX2_TILE.0)
        && TILE.is_multiple_of(kernels::AVX512_TILE.0)
);

/// Channels per chunk of the fused gather-max: two 512-bit registers.
const GATHER: usize = 32;

/// The encoder with its weights and buffers.
///
/// Const parameters: `P` points per pair cloud, `K` neighbours, `WMAX` the widest EdgeConv layer
/// (capacity), `CAT` the concatenated EdgeConv width (capacity), `S` the shared width
/// (capacity), `L` the latent size (capacity), `ENC` the parameter count (capacity). About
/// `4 (ENC + P (CAT + 3 WMAX + 37) + 24 CAT + 2 S + L) + 6 P K` bytes (`TILE` = 24 rows of kNN keys
/// among the per-point buffers): place it in a `static` or a `Box` (see
/// [`Encoder::init`]).
///
/// Every field is an integer, a float or an array or plain struct of them, so all-zero bytes
/// are a valid `Encoder`; [`Encoder::init`] relies on that.
#[derive(Debug)]
pub struct Encoder<
    const P: usize,
    const K: usize,
    const WMAX: usize,
    const CAT: usize,
    const S: usize,
    const L: usize,
    const ENC: usize,
> {
    layout: EncoderLayout,
    level: SimdLevel,
    weights: [f32; ENC],
    cloud: [[f32; PAIR_FEATURES]; P],
    feat: [[f32; CAT]; P],
    /// A product's block scratch (see [`kernels::gemm`]).
    block: [[f32; CAT]; kernels::BLOCK_ROWS],
    ab: [[[f32; WMAX]; 2]; P],
    xt0: [[f32; P]; PAIR_FEATURES],
    xt: [[f32; P]; WMAX],
    norms: [f32; P],
    keys: [[f32; P]; TILE],
    cand_key: [f32; P],
    cand_idx: [u32; P],
    nbr: [[[u16; K]; P]; crate::limits::MAX_ENCODER_LAYERS],
    pooled: [[f32; S]; 2],
    latent: [f32; L],
}

/// A refused weight while setting the encoder's parameters.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WeightsError {
    /// The slice does not have the layout's parameter count.
    Length {
        /// Parameters the layout has.
        expected: usize,
        /// Values given.
        found: usize,
    },
    /// Value `index` (bundle order) is refused.
    Value {
        /// Index in bundle order.
        index: usize,
        /// What is wrong with it.
        defect: ValueDefect,
    },
}

impl core::fmt::Display for WeightsError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            WeightsError::Length { expected, found } => write!(
                f,
                "the encoder has {expected} parameters, {found} values were given"
            ),
            WeightsError::Value { index, defect } => {
                write!(f, "encoder parameter {index} (bundle order) {defect}")
            }
        }
    }
}

impl<
    const P: usize,
    const K: usize,
    const WMAX: usize,
    const CAT: usize,
    const S: usize,
    const L: usize,
    const ENC: usize,
> Encoder<P, K, WMAX, CAT, S, L, ENC>
{
    /// Checks that the const parameters hold the network `layout` (and that `knn_k` is `K`).
    pub const fn check(layout: &EncoderLayout, knn_k: usize) -> Result<(), CapacityError> {
        macro_rules! check {
            ($e:expr) => {
                if let Err(e) = $e {
                    return Err(e);
                }
            };
        }
        check!(layout::exactly("KNN_K", knn_k, K));
        check!(layout::at_least("KNN_K", 1, K));
        check!(layout::at_least("POINTS_PER_PAIR", K, P));
        check!(layout::at_least(
            "POINTS_PER_PAIR (u16 indices)",
            P,
            u16::MAX as usize + 1
        ));
        check!(layout::at_least("KNN_K", K, crate::limits::MAX_KNN_K));
        check!(layout::at_least(
            "MAX_ENCODER_WIDTH",
            layout.max_width,
            WMAX
        ));
        check!(layout::at_least("ENCODER_CONCAT_WIDTH", layout.concat, CAT));
        check!(layout::at_least("SHARED_WIDTH", layout.shared.fan_out, S));
        check!(layout::at_least("LATENT_DIM", layout.latent.fan_out, L));
        check!(layout::exactly("ENCODER_PARAMS", layout.total, ENC));
        Ok(())
    }

    /// Initialises an encoder in place (zero weights, portable kernels) for `layout`, without a
    /// temporary on the stack: the struct is large. `slot` may live in a `static`
    /// (`static mut SLOT: MaybeUninit<Encoder<..>> = MaybeUninit::uninit();`, in `.bss`) or in a
    /// `Box::new_uninit()`; see also `Encoder::boxed` (`std`).
    pub fn init(
        slot: &mut MaybeUninit<Self>,
        layout: EncoderLayout,
        knn_k: usize,
    ) -> Result<&mut Self, CapacityError> {
        Self::check(&layout, knn_k)?;
        let ptr = slot.as_mut_ptr();
        // SAFETY: `ptr` points to writable memory for one `Self`; all-zero bytes are a valid
        // `Self` (every field is an integer, a float, a `repr(u8)` enum whose 0 is a variant,
        // or an array or plain struct of those; no references, no niches).
        unsafe { ptr.write_bytes(0, 1) };
        // SAFETY: initialised just above.
        let encoder = unsafe { slot.assume_init_mut() };
        encoder.layout = layout;
        Ok(encoder)
    }

    /// Sets the network layout of a zeroed encoder (the detector's in-place initialisation).
    pub(crate) fn configure(
        &mut self,
        layout: EncoderLayout,
        knn_k: usize,
    ) -> Result<(), CapacityError> {
        Self::check(&layout, knn_k)?;
        self.layout = layout;
        Ok(())
    }

    /// A heap-allocated encoder (zero weights) for `layout`; allocates once.
    #[cfg(feature = "std")]
    pub fn boxed(
        layout: EncoderLayout,
        knn_k: usize,
    ) -> Result<std::boxed::Box<Self>, CapacityError> {
        let mut slot = std::boxed::Box::<Self>::new_uninit();
        Self::init(&mut slot, layout, knn_k)?;
        // SAFETY: `init` succeeded, so every byte of the slot is initialised.
        Ok(unsafe { slot.assume_init() })
    }

    /// Takes `other`'s layout, instruction-set level and weights (a worker's copy of the
    /// detector's encoder); the buffers are scratch and need no copy.
    #[cfg(feature = "std")]
    pub(crate) fn copy_model_from(&mut self, other: &Self) {
        self.layout = other.layout;
        self.level = other.level;
        self.weights.copy_from_slice(&other.weights);
    }

    /// The network layout.
    pub fn layout(&self) -> &EncoderLayout {
        &self.layout
    }

    /// The instruction set the forward pass uses.
    pub fn simd_level(&self) -> SimdLevel {
        self.level
    }

    /// Uses `level` for the forward pass; `false` (and no change) when this CPU lacks it. Every
    /// level gives bit-identical results (see [`crate::kernels`]).
    pub fn set_simd_level(&mut self, level: SimdLevel) -> bool {
        if level.is_supported() {
            self.level = level;
            true
        } else {
            false
        }
    }

    /// Sets every weight from `values` in bundle order (see [`crate::layout`]).
    pub fn set_weights(&mut self, values: &[f32]) -> Result<(), WeightsError> {
        let plan = Plan::encoder(&self.layout);
        if values.len() != plan.len() {
            return Err(WeightsError::Length {
                expected: plan.len(),
                found: values.len(),
            });
        }
        plan.place_all(&mut self.weights, values)
            .map_err(|(index, defect)| WeightsError::Value { index, defect })
    }

    /// Weight storage, for the bundle loader.
    pub(crate) fn storage_mut(&mut self) -> &mut [f32; ENC] {
        &mut self.weights
    }

    /// The input pair cloud, written by the pair-cloud builder before [`Encoder::forward`].
    pub fn cloud_mut(&mut self) -> &mut [[f32; PAIR_FEATURES]; P] {
        &mut self.cloud
    }

    /// The input pair cloud.
    pub fn cloud(&self) -> &[[f32; PAIR_FEATURES]; P] {
        &self.cloud
    }

    /// Neighbour indices of EdgeConv layer `layer` in the latest forward pass, each row in
    /// ascending `(key, index)` order.
    pub fn neighbours(&self, layer: usize) -> &[[u16; K]; P] {
        &self.nbr[layer]
    }

    /// The concatenated EdgeConv outputs of the latest forward pass, `[P][CAT]`; layer `l`'s
    /// output is at columns `layout().edge[l].concat_offset..`.
    pub fn edge_features(&self) -> &[[f32; CAT]; P] {
        &self.feat
    }

    /// Encodes the pair cloud in [`Encoder::cloud_mut`]; returns the latent (`latent_dim`
    /// values, unit length unless the pooled features are all zero).
    pub fn forward(&mut self) -> &[f32] {
        match self.level {
            #[cfg(target_arch = "x86_64")]
            SimdLevel::Avx512 => {
                // SAFETY: `level` is only ever `Avx512` after `set_simd_level` checked that this
                // CPU and OS support AVX-512F (zero-initialised storage holds `Portable`).
                unsafe { self.forward_avx512() }
            }
            #[cfg(target_arch = "x86_64")]
            SimdLevel::Avx2 => {
                // SAFETY: as above, for AVX2.
                unsafe { self.forward_avx2() }
            }
            _ => self
                .forward_tiles::<{ kernels::PORTABLE_TILE.0 }, { kernels::PORTABLE_TILE.1 }, _>(
                    MulAdd,
                ),
        }
        &self.latent[..self.layout.latent.fan_out]
    }

    #[cfg(target_arch = "x86_64")]
    // Every feature the AVX2 kernels use: a wrapper without one cannot inline them.
    #[target_feature(enable = "avx2,fma,popcnt")]
    fn forward_avx2(&mut self) {
        // SAFETY: only called when AVX2 and FMA are supported (see `forward`).
        let kernel = unsafe { Fma256::new_unchecked() };
        self.forward_tiles::<{ kernels::AVX2_TILE.0 }, { kernels::AVX2_TILE.1 }, _>(kernel);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,popcnt")]
    fn forward_avx512(&mut self) {
        // SAFETY: only called when AVX-512F is supported (see `forward`).
        let kernel = unsafe { Fma512::new_unchecked() };
        self.forward_tiles::<{ kernels::AVX512_TILE.0 }, { kernels::AVX512_TILE.1 }, _>(kernel);
    }

    /// The forward pass with register tiles of `RB` rows by `CB` columns. `inline(always)` so
    /// each `#[target_feature]` wrapper compiles its own copy of every loop.
    #[inline(always)]
    fn forward_tiles<const RB: usize, const CB: usize, T>(&mut self, kernel: T)
    where
        T: TileKernel<RB, CB> + Compare,
    {
        let layout = self.layout;
        for (l, layer) in layout.edge_layers().iter().enumerate() {
            self.edge_conv::<RB, CB, T>(kernel, l, layer);
        }
        self.shared_and_pool::<RB, CB, T>(kernel);
        let latent = layout.latent;
        let shared = layout.shared.fan_out;
        let z = &mut self.latent[..latent.fan_out];
        kernels::affine(
            &self.pooled.as_flattened()[..2 * shared],
            &self.weights[latent.weight..latent.bias],
            &self.weights[latent.bias..latent.end()],
            z,
        );
        let mut norm2 = 0.0_f32;
        for &v in z.iter() {
            norm2 += v * v;
        }
        let denom = libm::sqrtf(norm2).max(1e-12);
        for v in z.iter_mut() {
            *v /= denom;
        }
    }

    #[inline(always)]
    fn edge_conv<const RB: usize, const CB: usize, T>(
        &mut self,
        kernel: T,
        l: usize,
        layer: &layout::EdgeLayer,
    ) where
        T: TileKernel<RB, CB> + Compare,
    {
        let (c_in, c_out) = (layer.c_in, layer.c_out);
        let x = if l == 0 {
            Mat {
                data: self.cloud.as_flattened(),
                stride: PAIR_FEATURES,
                rows: P,
                cols: c_in,
            }
        } else {
            let prev = self.layout.edge[l - 1];
            Mat {
                data: &self.feat.as_flattened()[prev.concat_offset..],
                stride: CAT,
                rows: P,
                cols: c_in,
            }
        };
        let xt = if l == 0 {
            self.xt0.as_flattened_mut()
        } else {
            self.xt.as_flattened_mut()
        };
        let block = self.block.as_flattened_mut();

        // Squared norms and the transposed features X^T, panel-major (one pass over X).
        let mut start = 0;
        while start < P {
            let width = PANEL.min(P - start);
            let panel = &mut xt[start * c_in..][..width * c_in];
            for t in 0..width {
                let row = x.row(start + t);
                let mut norm = 0.0_f32;
                for (c, &v) in row.iter().enumerate() {
                    norm += v * v;
                    panel[c * width + t] = v;
                }
                self.norms[start + t] = norm;
            }
            start += width;
        }

        // kNN: keys of TILE rows at a time, each row's k smallest selected right away.
        let xt = Panels {
            data: xt,
            rows: c_in,
            cols: P,
        };
        let keys = self.keys.as_flattened_mut();
        let norms = &self.norms;
        let mut t0 = 0;
        while t0 < P {
            let rows = TILE.min(P - t0);
            kernels::gemm::<RB, CB, T>(
                kernel,
                x.rows(t0, rows),
                xt,
                None,
                &mut *block,
                |r, o0, dots| {
                    let out = &mut keys[r * P + o0..][..dots.len()];
                    for ((key, &dot), &norm) in out.iter_mut().zip(dots).zip(&norms[o0..]) {
                        *key = norm - 2.0 * dot;
                    }
                },
            );
            for r in 0..rows {
                kernels::select_smallest::<K>(
                    kernel,
                    &keys[r * P..][..P],
                    &mut self.cand_key,
                    &mut self.cand_idx,
                    &mut self.nbr[l][t0 + r],
                );
            }
            t0 += rows;
        }

        // A | B for every point: one product with the stacked [W_a - W_b | W_b]. Row i of `ab`
        // holds A_i in columns ..c_out and B_i in columns c_out..2 c_out.
        let w = Panels {
            data: &self.weights[layer.weight..layer.bias],
            rows: c_in,
            cols: 2 * c_out,
        };
        let ab = self.ab.as_flattened_mut().as_flattened_mut();
        kernels::gemm::<RB, CB, T>(kernel, x, w, None, block, |r, o0, v| {
            ab[r * 2 * WMAX + o0..][..v.len()].copy_from_slice(v);
        });

        // y_i = act((A_i + b) + max_j B_j), the gather fused with the max.
        let ab = self.ab.as_flattened().as_flattened();
        let b_row = |j: u16| &ab[usize::from(j) * 2 * WMAX + c_out..][..c_out];
        let bias = &self.weights[layer.bias..layer.bias + c_out];
        for (i, nbr) in self.nbr[l].iter().enumerate() {
            let out = &mut self.feat[i][layer.concat_offset..][..c_out];
            let a = &ab[i * 2 * WMAX..][..c_out];
            // Chunks of GATHER channels, the running maximum in registers (a fixed-size
            // array; a runtime-length one would live in memory behind masked stores).
            let mut c0 = 0;
            while c0 < c_out {
                let n = GATHER.min(c_out - c0);
                let mut m = [f32::NEG_INFINITY; GATHER];
                if n == GATHER {
                    for &j in nbr {
                        let b: &[f32; GATHER] = b_row(j)[c0..c0 + GATHER]
                            .try_into()
                            .expect("GATHER channels");
                        for l in 0..GATHER {
                            m[l] = kernels::fast_max(m[l], b[l]);
                        }
                    }
                } else {
                    for &j in nbr {
                        for (m, &v) in m.iter_mut().zip(&b_row(j)[c0..c0 + n]) {
                            *m = kernels::fast_max(*m, v);
                        }
                    }
                }
                for (((y, &a), &b), &m) in out[c0..c0 + n]
                    .iter_mut()
                    .zip(&a[c0..])
                    .zip(&bias[c0..])
                    .zip(&m)
                {
                    *y = kernels::leaky((a + b) + m);
                }
                c0 += n;
            }
        }
    }

    /// The shared layer folded straight into max and sum pooling: the `P x shared` activations
    /// are never stored. Per channel the points arrive in ascending order (see
    /// [`kernels::gemm`]), so the sum is the sequential sum.
    #[inline(always)]
    fn shared_and_pool<const RB: usize, const CB: usize, T>(&mut self, kernel: T)
    where
        T: TileKernel<RB, CB> + Compare,
    {
        let shared = self.layout.shared;
        let width = shared.fan_out;
        let pooled = self.pooled.as_flattened_mut();
        let (max, rest) = pooled.split_at_mut(width);
        let sum = &mut rest[..width];
        max.fill(f32::NEG_INFINITY);
        sum.fill(0.0);
        let w = Panels {
            data: &self.weights[shared.weight..shared.bias],
            rows: self.layout.concat,
            cols: width,
        };
        let bias = &self.weights[shared.bias..shared.end()];
        let x = Mat {
            data: self.feat.as_flattened(),
            stride: CAT,
            rows: P,
            cols: self.layout.concat,
        };
        kernels::gemm::<RB, CB, T>(
            kernel,
            x,
            w,
            Some(bias),
            self.block.as_flattened_mut(),
            |_, o0, v| {
                let n = v.len();
                for ((m, s), &v) in max[o0..o0 + n].iter_mut().zip(&mut sum[o0..o0 + n]).zip(v) {
                    let v = kernels::leaky(v);
                    *m = kernels::fast_max(*m, v);
                    *s += v;
                }
            },
        );
        let points = P as f32;
        for s in sum.iter_mut() {
            *s /= points;
        }
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::prng::SplitMix64;
    use std::boxed::Box;
    use std::vec::Vec;

    type Small = Encoder<64, 8, 32, 80, 48, 16, { layout::encoder_params(&[16, 32, 32], 48, 16) }>;

    fn small() -> Box<MaybeUninit<Small>> {
        Box::<Small>::new_uninit()
    }

    #[test]
    fn zero_initialised_encoder_runs_and_fused_levels_agree_bitwise() {
        let layout = EncoderLayout::new(&[16, 32, 32], 48, 16).unwrap();
        let mut slot = small();
        let enc = Small::init(&mut slot, layout, 8).unwrap();
        let mut rng = SplitMix64::new(1);
        let w: Vec<f32> = (0..layout.total).map(|_| 0.3 * rng.next_signed()).collect();
        enc.set_weights(&w).unwrap();
        for (i, p) in enc.cloud_mut().iter_mut().enumerate() {
            *p = [
                0.1 * rng.next_signed(),
                0.1 * rng.next_signed(),
                0.1 * rng.next_signed(),
                if i < 32 { 1.0 } else { 0.0 },
                if i < 32 { 0.0 } else { 1.0 },
            ];
        }
        let portable: Vec<f32> = enc.forward().to_vec();
        let norm: f32 = portable.iter().map(|v| v * v).sum();
        assert!((norm - 1.0).abs() < 1e-5);
        // Fused levels agree with each other bitwise. With the unfused level only closely: the
        // roundings differ, and a near-tie in a deeper layer's kNN can pick another neighbour.
        let mut fused: Option<Vec<f32>> = None;
        for level in [SimdLevel::Avx2, SimdLevel::Avx512] {
            if enc.set_simd_level(level) {
                let z = enc.forward().to_vec();
                let cosine: f32 = z.iter().zip(&portable).map(|(a, b)| a * b).sum();
                assert!(cosine > 0.999, "{level:?}: cosine {cosine}");
                if let Some(f) = &fused {
                    assert_eq!(&z, f, "{level:?}");
                }
                fused = Some(z);
            }
        }
    }

    #[test]
    fn refused_weights_say_which_and_why() {
        use std::string::ToString;
        let layout = EncoderLayout::new(&[16, 32, 32], 48, 16).unwrap();
        let mut slot = small();
        let enc = Small::init(&mut slot, layout, 8).unwrap();
        let mut w: Vec<f32> = std::vec![0.1; layout.total];
        w[3] = f32::NAN;
        let err = enc.set_weights(&w).unwrap_err();
        assert_eq!(
            err.to_string(),
            "encoder parameter 3 (bundle order) is NaN or infinite"
        );
        let err = enc.set_weights(&w[..10]).unwrap_err();
        assert_eq!(
            err.to_string(),
            std::format!(
                "the encoder has {} parameters, 10 values were given",
                layout.total
            )
        );
    }

    #[test]
    fn the_smallest_pair_clouds_run_at_every_level() {
        // Two points per entity, k = 3: below every tile, panel and scan width.
        const ENC: usize = layout::encoder_params(&[3, 2], 4, 2);
        type Tiny = Encoder<4, 3, 3, 5, 4, 2, ENC>;
        let layout = EncoderLayout::new(&[3, 2], 4, 2).unwrap();
        let mut enc = Tiny::boxed(layout, 3).unwrap();
        let w: Vec<f32> = (0..layout.total)
            .map(|i| ((i % 7) as f32 - 3.0) * 0.1)
            .collect();
        enc.set_weights(&w).unwrap();
        *enc.cloud_mut() = [
            [0.1, 0.0, 0.0, 1.0, 0.0],
            [0.0, 0.1, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.1, 0.0, 1.0],
            [0.0, 0.0, 0.1, 0.0, 1.0],
        ];
        for level in SimdLevel::ALL {
            if enc.set_simd_level(level) {
                assert!(enc.forward().iter().all(|v| v.is_finite()), "{level:?}");
                // Each point is its own nearest neighbour (duplicates: the lower index first).
                assert_eq!(enc.neighbours(0)[0][0], 0);
                assert_eq!(enc.neighbours(0)[3][0], 2);
            }
        }
    }

    #[test]
    fn capacities_are_checked() {
        let layout = EncoderLayout::new(&[16, 32, 64], 48, 16).unwrap();
        let mut slot = small();
        let err = Small::init(&mut slot, layout, 8).unwrap_err();
        assert_eq!(err.what, "MAX_ENCODER_WIDTH");
        let layout = EncoderLayout::new(&[16, 32, 32], 48, 16).unwrap();
        assert_eq!(Small::init(&mut slot, layout, 9).unwrap_err().what, "KNN_K");
    }
}
