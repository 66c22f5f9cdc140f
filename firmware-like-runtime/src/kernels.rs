//! The numeric kernels: a register-tiled matrix product, neighbour selection, small helpers,
//! and the instruction-set dispatch of the hot loops.
//!
//! # Determinism
//! Every output element of a matrix product is one fixed sequence of operations:
//! `acc = bias (or 0); for c in 0..c_in (ascending) { acc = acc + x[c] * w[c] }`. Tiling,
//! vector width and remainders never change it, so results do not depend on the shapes of the
//! register tiles. What the [`SimdLevel`] decides is how one step rounds:
//!
//! - [`SimdLevel::Portable`]: a separate multiply and add (two roundings). Rust never fuses or
//!   reassociates floating-point operations on its own, so this is exact IEEE-754 semantics
//!   whatever vectors the compiler picks (SSE2 on x86-64, NEON on aarch64).
//! - [`SimdLevel::Avx2`] and [`SimdLevel::Avx512`]: a fused multiply-add (one rounding), about
//!   twice the throughput. The two give bit-identical results (FMA is exactly rounded).
//!
//! The level is chosen once (detected, or forced) and fixed, so replays on one machine are
//! byte-identical; between a fused and an unfused level results differ by rounding only. Every
//! other loop (norms, activations, the small MLPs) uses separate multiply and add at every level.
//!
//! # Vectorisation
//! The portable tile is plain Rust over fixed-size arrays (`[[f32; CB]; RB]` accumulators over
//! contiguous weight rows) that LLVM keeps in vector registers. The fused tiles are the one place
//! with intrinsics: stable `no_std` Rust has no other way to a vector FMA (`f32::mul_add` needs
//! `std` and is scalar). The whole encoder forward is compiled once per level
//! (`#[target_feature]` wrappers in [`crate::encoder`]) and selected at run time by `cpuid`.

use crate::limits;

/// The instruction set the encoder's hot loops run with.
///
/// `repr(u8)` with `Portable = 0`: engine storage holding a level is valid when all-zero.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum SimdLevel {
    /// The target's baseline (SSE2 on x86-64, NEON on aarch64).
    Portable = 0,
    /// x86-64 with AVX2, FMA and POPCNT (256-bit vectors, fused multiply-add).
    Avx2 = 1,
    /// x86-64 with AVX-512F (512-bit vectors, fused multiply-add).
    Avx512 = 2,
}

impl SimdLevel {
    /// Every level, slowest first.
    pub const ALL: [SimdLevel; 3] = [SimdLevel::Portable, SimdLevel::Avx2, SimdLevel::Avx512];

    /// The best level this CPU supports.
    pub fn detect() -> SimdLevel {
        if SimdLevel::Avx512.is_supported() {
            SimdLevel::Avx512
        } else if SimdLevel::Avx2.is_supported() {
            SimdLevel::Avx2
        } else {
            SimdLevel::Portable
        }
    }

    /// Whether this CPU (and its operating system, which must save the wide registers) supports
    /// the level.
    pub fn is_supported(self) -> bool {
        match self {
            SimdLevel::Portable => true,
            #[cfg(target_arch = "x86_64")]
            SimdLevel::Avx2 => x86::has_avx2(),
            #[cfg(target_arch = "x86_64")]
            SimdLevel::Avx512 => x86::has_avx512f(),
            #[cfg(not(target_arch = "x86_64"))]
            SimdLevel::Avx2 | SimdLevel::Avx512 => false,
        }
    }

    /// Name for reports and bench labels.
    pub const fn as_str(self) -> &'static str {
        match self {
            SimdLevel::Portable => "portable",
            SimdLevel::Avx2 => "avx2",
            SimdLevel::Avx512 => "avx512",
        }
    }
}

/// Feature detection without `std` (`is_x86_feature_detected!` needs it): `cpuid` for the CPU,
/// `xgetbv` for the operating system's register saving.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use core::arch::x86_64::{__cpuid, __cpuid_count, _xgetbv};

    /// XCR0 bits, or 0 when the OS has not enabled `xgetbv` (then no wide registers are saved).
    fn xcr0() -> u64 {
        let leaf1 = __cpuid(1);
        let osxsave = leaf1.ecx & (1 << 27) != 0;
        if !osxsave {
            return 0;
        }
        // SAFETY: CPUID.1:ECX.OSXSAVE (checked above) means the OS enabled XSAVE and `xgetbv`
        // with ECX = 0 is a valid instruction on this CPU.
        unsafe { _xgetbv(0) }
    }

    fn leaf7_ebx() -> u32 {
        if __cpuid(0).eax < 7 {
            return 0;
        }
        __cpuid_count(7, 0).ebx
    }

    /// AVX2 with FMA and POPCNT (every AVX2 CPU has POPCNT; the mask counts of the neighbour
    /// selection need it to be one instruction).
    pub(super) fn has_avx2() -> bool {
        let ecx = __cpuid(1).ecx;
        let (avx, fma, popcnt) = (
            ecx & (1 << 28) != 0,
            ecx & (1 << 12) != 0,
            ecx & (1 << 23) != 0,
        );
        // XMM and YMM state saved by the OS.
        avx && fma && popcnt && xcr0() & 0b110 == 0b110 && leaf7_ebx() & (1 << 5) != 0
    }

    pub(super) fn has_avx512f() -> bool {
        // XMM, YMM, opmask, ZMM_Hi256 and Hi16_ZMM state saved by the OS.
        has_avx2() && xcr0() & 0xe6 == 0xe6 && leaf7_ebx() & (1 << 16) != 0
    }
}

/// A row-major matrix view: `rows` rows of `cols` values, row `r` at `data[r * stride..]`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Mat<'a> {
    pub data: &'a [f32],
    pub stride: usize,
    pub rows: usize,
    pub cols: usize,
}

impl<'a> Mat<'a> {
    #[inline(always)]
    pub fn row(&self, r: usize) -> &'a [f32] {
        &self.data[r * self.stride..][..self.cols]
    }

    /// Rows `from..from + rows`.
    #[inline(always)]
    pub fn rows(&self, from: usize, rows: usize) -> Mat<'a> {
        Mat {
            data: &self.data[from * self.stride..],
            stride: self.stride,
            rows,
            cols: self.cols,
        }
    }
}

/// Register tiles (rows, columns) of the matrix products at each level: the encoder and the
/// bench yardstick ([`crate::yardstick`]) use the same. Rows divide the kNN key tile (24).
/// Portable: 6 x 8 in 12 four-lane accumulators of the 16 SSE2 registers (4 x 8 is as fast,
/// narrower or taller tiles measured slower).
pub(crate) const PORTABLE_TILE: (usize, usize) = (6, 8);
/// AVX2: 6 x 16, twelve 256-bit accumulators, two weight vectors and a broadcast.
pub(crate) const AVX2_TILE: (usize, usize) = (6, 16);
/// AVX-512: 8 x 32, sixteen 512-bit accumulators.
pub(crate) const AVX512_TILE: (usize, usize) = (8, 32);
/// Rows (of `c_in` values) of [`gemm`]'s block scratch: the portable tile's row block with
/// every value broadcast to four lanes; the fused tiles use one row of it, zeros, to pad the
/// last row block.
pub const BLOCK_ROWS: usize = 4 * PORTABLE_TILE.0;

/// Columns per weight panel. Matrices that [`gemm`] multiplies by are stored panel-major:
/// columns in panels of `PANEL`, each panel a contiguous `rows x width` block (`width = PANEL`
/// except for a last, narrower panel). A panel is then read with a 128-byte stride, which keeps
/// it in L1 (row-major rows of 1 KiB would alias to a few cache sets) and lets the prefetcher
/// stream it. Every tile width divides `PANEL`.
pub(crate) const PANEL: usize = 32;

/// Where element `(row, col)` of a panel-major `rows x cols` matrix lives.
#[inline(always)]
pub(crate) const fn panel_index(row: usize, col: usize, rows: usize, cols: usize) -> usize {
    let p = col / PANEL;
    let start = p * PANEL;
    let width = if cols - start < PANEL {
        cols - start
    } else {
        PANEL
    };
    start * rows + row * width + (col - start)
}

/// A panel-major matrix (see [`PANEL`]).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Panels<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
}

/// One `RB x CB` register tile of a matrix product, and one scalar step: the instruction-set
/// specific part of [`gemm`].
pub(crate) trait TileKernel<const RB: usize, const CB: usize>: Copy {
    /// `RB` rows of `c_in` values each (`rows[r][c]`, all the same length) times columns
    /// `0..CB` of `panel` (row `c` at `c * stride`), starting from `bias` (or zero).
    fn tile(
        self,
        rows: &[&[f32]; RB],
        panel: &[f32],
        stride: usize,
        bias: Option<&[f32]>,
    ) -> [[f32; CB]; RB];

    /// One accumulation step `acc + x * w`, rounded like [`TileKernel::tile`].
    fn step(self, acc: f32, x: f32, w: f32) -> f32;

    /// The whole product of [`gemm`] in the loop order and packing that suit the tile (by
    /// default [`gemm_panels`]).
    #[inline(always)]
    fn gemm(
        self,
        x: Mat<'_>,
        w: Panels<'_>,
        bias: Option<&[f32]>,
        block: &mut [f32],
        epilogue: impl FnMut(usize, usize, &[f32]),
    ) {
        gemm_panels::<RB, CB, Self>(self, x, w, bias, block, epilogue);
    }
}

/// The instruction-set specific compaction of the neighbour selection.
pub(crate) trait Compare: Copy {
    /// Writes the entries `l` of `block` with `block[l] <= t`, in order, as `(block[l],
    /// base + l)` to the front of `keys` and `index` (each at least 16 long; entries past the
    /// returned count may be overwritten); returns how many.
    fn compact_le(
        self,
        block: &[f32; 16],
        base: u32,
        t: f32,
        keys: &mut [f32],
        index: &mut [u32],
    ) -> usize;

    /// The rank of each of the first `n` values in `(value, position)` order into `rank[..n]`:
    /// `#{d : v_d < v_c} + #{d < c : v_d == v_c}`. `v` holds [`RANK_LIMIT`] values, +inf past
    /// `n`; entries of `rank` past `n` are scratch.
    ///
    /// Counted value by value into blocks of 8 lanes (fixed-size inner loops the compiler
    /// vectorises): each `v_d` adds one to every lane `c` it ranks before.
    #[inline(always)]
    fn ranks(self, v: &[f32; RANK_LIMIT], n: usize, rank: &mut [u32; RANK_LIMIT]) {
        let used = n.div_ceil(8);
        let (values, _) = v.as_chunks::<8>();
        let (counts, _) = rank.as_chunks_mut::<8>();
        let counts = &mut counts[..used];
        counts.fill([0; 8]);
        for (d, &vd) in v.iter().enumerate().take(n) {
            for (b, (count, vs)) in counts.iter_mut().zip(values).enumerate() {
                for l in 0..8 {
                    let before = (vd < vs[l]) | ((vd == vs[l]) & (d < 8 * b + l));
                    count[l] += u32::from(before);
                }
            }
        }
    }
}

/// Always store, advance only for a kept entry: no branch to mispredict.
#[inline(always)]
fn compact_le_scalar(
    block: &[f32; 16],
    base: u32,
    t: f32,
    keys: &mut [f32],
    index: &mut [u32],
) -> usize {
    let (keys, index) = (&mut keys[..16], &mut index[..16]);
    let mut count = 0;
    for (l, &v) in block.iter().enumerate() {
        keys[count] = v;
        index[count] = base + l as u32;
        // count <= l here, so the writes stay in the 16 entries.
        count += usize::from(v <= t);
    }
    count
}

/// Separate multiply and add, vectorised by the compiler.
#[derive(Clone, Copy, Debug)]
pub(crate) struct MulAdd;

/// Four lanes as one value: written as whole-value updates, LLVM keeps each in one vector
/// register (SSE2, NEON). Over plain `[[f32; CB]; RB]` accumulators its SLP vectoriser groups
/// lanes across rows and spills the tile to the stack (measured: 25% slower at 4 x 8).
#[derive(Clone, Copy)]
#[repr(C, align(16))]
struct Lanes4([f32; 4]);

impl Lanes4 {
    #[inline(always)]
    fn load(v: &[f32]) -> Lanes4 {
        Lanes4(v[..4].try_into().expect("4 lanes"))
    }

    /// `self + x * w` with a lane of `x` per lane (two roundings).
    #[inline(always)]
    fn mul_add_lanes(self, x: [f32; 4], w: Lanes4) -> Lanes4 {
        let (a, w) = (self.0, w.0);
        Lanes4([
            a[0] + x[0] * w[0],
            a[1] + x[1] * w[1],
            a[2] + x[2] * w[2],
            a[3] + x[3] * w[3],
        ])
    }
}

/// The portable tile of `RB` rows by `CB = 4 NV` columns in [`Lanes4`] accumulators, over rows
/// packed pre-broadcast (`xb[c][r]` is row `r`, channel `c`, in all four lanes): a plain vector
/// load per row instead of a scalar load and a shuffle (with them, a third of the SSE2 loop's
/// instructions; measured 2.88 against 2.50 ms per 256-point encoder). Not inlined: inside the
/// whole forward pass LLVM splits the lanes and spills the tile (measured 5.1 ms against 2.9 ms
/// per 256-point encoder); on its own it keeps all of it in registers.
#[inline(never)]
fn tile_broadcast<const RB: usize, const NV: usize, const CB: usize>(
    xb: &[[[f32; 4]; RB]],
    panel: &[f32],
    stride: usize,
    bias: Option<&[f32]>,
) -> [[f32; CB]; RB] {
    const { assert!(CB == 4 * NV) };
    let init: [Lanes4; NV] = match bias {
        Some(bias) => core::array::from_fn(|q| Lanes4::load(&bias[4 * q..])),
        None => [Lanes4([0.0; 4]); NV],
    };
    let mut acc = [init; RB];
    let cin = xb.len();
    assert!(
        cin == 0 || (cin - 1) * stride + CB <= panel.len(),
        "panel bounds"
    );
    for (c, xs) in xb.iter().enumerate() {
        // SAFETY: the assertion above: `c * stride + CB <= panel.len()` for every `c < cin`.
        let row = unsafe { panel.get_unchecked(c * stride..c * stride + CB) };
        let w: [Lanes4; NV] = core::array::from_fn(|q| Lanes4::load(&row[4 * q..]));
        for r in 0..RB {
            for q in 0..NV {
                acc[r][q] = acc[r][q].mul_add_lanes(xs[r], w[q]);
            }
        }
    }
    let mut out = [[0.0_f32; CB]; RB];
    for (out, acc) in out.iter_mut().zip(&acc) {
        for (q, v) in acc.iter().enumerate() {
            out[4 * q..4 * q + 4].copy_from_slice(&v.0);
        }
    }
    out
}

/// The portable product: row blocks outermost, each packed once pre-broadcast into `block`
/// (`RB x c_in x 4` values, in L1) and multiplied by every column tile, the weights streaming
/// from L2; [`gemm_panels`]'s order would need the whole of `x` four times over. Per output
/// element the operation order is [`gemm`]'s, and per column the rows still reach `epilogue`
/// in ascending order.
#[inline(always)]
fn gemm_broadcast<const RB: usize, const NV: usize, const CB: usize>(
    x: Mat<'_>,
    w: Panels<'_>,
    bias: Option<&[f32]>,
    block: &mut [f32],
    mut epilogue: impl FnMut(usize, usize, &[f32]),
) {
    const { assert!(PANEL.is_multiple_of(CB)) };
    let cin = x.cols;
    assert_eq!(w.rows, cin, "inner dimensions");
    let (lanes, _) = block[..4 * RB * cin].as_chunks_mut::<4>();
    let mut b0 = 0;
    while b0 < x.rows {
        let rows = RB.min(x.rows - b0);
        for r in 0..RB {
            if r < rows {
                for (c, &v) in x.row(b0 + r).iter().enumerate() {
                    lanes[c * RB + r] = [v; 4];
                }
            } else {
                for c in 0..cin {
                    lanes[c * RB + r] = [0.0; 4];
                }
            }
        }
        let (xb, _) = lanes.as_chunks::<RB>();
        let mut start = 0;
        while start < w.cols {
            let width = PANEL.min(w.cols - start);
            let panel = &w.data[start * cin..][..width * cin];
            let mut sub = 0;
            while sub + CB <= width {
                let o0 = start + sub;
                let bias = bias.map(|bias| &bias[o0..o0 + CB]);
                let acc = tile_broadcast::<RB, NV, CB>(xb, &panel[sub..], width, bias);
                for (r, acc) in acc.iter().enumerate().take(rows) {
                    epilogue(b0 + r, o0, acc);
                }
                sub += CB;
            }
            if sub < width {
                let cols = (start, sub, width);
                let step = |acc: f32, x: f32, w: f32| acc + x * w;
                narrow_columns(step, x.rows(b0, rows), b0, panel, cols, bias, &mut epilogue);
            }
            start += width;
        }
        b0 += rows;
    }
}

/// Column by column: tiles narrower than one [`Lanes4`].
#[inline(always)]
fn tile_scalar<const RB: usize, const CB: usize>(
    rows: &[&[f32]; RB],
    panel: &[f32],
    stride: usize,
    bias: Option<&[f32]>,
) -> [[f32; CB]; RB] {
    let mut acc = [[0.0_f32; CB]; RB];
    if let Some(bias) = bias {
        let bias: &[f32; CB] = bias[..CB].try_into().expect("CB columns");
        acc.fill(*bias);
    }
    for c in 0..rows[0].len() {
        let wrow = &panel[c * stride..c * stride + CB];
        for r in 0..RB {
            for l in 0..CB {
                acc[r][l] += rows[r][c] * wrow[l];
            }
        }
    }
    acc
}

/// The portable tiles: `CB` a multiple of 4 through [`gemm_broadcast`] (in [`Lanes4`]),
/// narrower ones column by column through [`gemm_panels`] (the tests' reference order).
macro_rules! mul_add_tiles {
    ($($cb:literal $(=> $nv:literal)?;)*) => {$(
        impl<const RB: usize> TileKernel<RB, $cb> for MulAdd {
            #[inline(always)]
            fn tile(
                self,
                rows: &[&[f32]; RB],
                panel: &[f32],
                stride: usize,
                bias: Option<&[f32]>,
            ) -> [[f32; $cb]; RB] {
                tile_scalar::<RB, $cb>(rows, panel, stride, bias)
            }

            #[inline(always)]
            fn step(self, acc: f32, x: f32, w: f32) -> f32 {
                acc + x * w
            }
            $(
                #[inline(always)]
                fn gemm(
                    self,
                    x: Mat<'_>,
                    w: Panels<'_>,
                    bias: Option<&[f32]>,
                    block: &mut [f32],
                    epilogue: impl FnMut(usize, usize, &[f32]),
                ) {
                    gemm_broadcast::<RB, $nv, $cb>(x, w, bias, block, epilogue);
                }
            )?
        }
    )*};
}

mul_add_tiles! {
    1;
    2;
    4 => 1;
    8 => 2;
    16 => 4;
    32 => 8;
}

impl Compare for MulAdd {
    #[inline(always)]
    fn compact_le(
        self,
        block: &[f32; 16],
        base: u32,
        t: f32,
        keys: &mut [f32],
        index: &mut [u32],
    ) -> usize {
        compact_le_scalar(block, base, t, keys, index)
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use fused::{Fma256, Fma512};

/// The fused tiles (x86-64). Each kernel is a zero-sized token that can only be made where its
/// instruction set is known to be present, so the safe trait methods can call the
/// `#[target_feature]` functions.
#[cfg(target_arch = "x86_64")]
mod fused {
    use super::RANK_LIMIT;
    use super::{Compare, TileKernel};
    use core::arch::x86_64::{
        __m256, __m256i, __m512, _CMP_EQ_OQ, _CMP_LE_OQ, _CMP_LT_OQ, _mm_cvtss_f32, _mm_fmadd_ss,
        _mm_loadl_epi64, _mm_set_ss, _mm256_add_epi32, _mm256_and_si256, _mm256_castps_si256,
        _mm256_cmp_ps, _mm256_cmpgt_epi32, _mm256_cvtepu8_epi32, _mm256_fmadd_ps, _mm256_loadu_ps,
        _mm256_movemask_ps, _mm256_or_si256, _mm256_permutevar8x32_epi32, _mm256_permutevar8x32_ps,
        _mm256_set1_epi32, _mm256_set1_ps, _mm256_setr_epi32, _mm256_setzero_ps,
        _mm256_setzero_si256, _mm256_storeu_ps, _mm256_storeu_si256, _mm256_sub_epi32,
        _mm512_add_epi32, _mm512_cmp_ps_mask, _mm512_fmadd_ps, _mm512_loadu_ps,
        _mm512_maskz_compress_epi32, _mm512_maskz_compress_ps, _mm512_set_epi32, _mm512_set1_epi32,
        _mm512_set1_ps, _mm512_setzero_ps, _mm512_storeu_ps, _mm512_storeu_si512,
    };

    /// AVX2 + FMA tiles of 16 columns (two 256-bit vectors per row).
    #[derive(Clone, Copy, Debug)]
    pub(crate) struct Fma256(());

    /// AVX-512F tiles of 32 columns (two 512-bit vectors per row).
    #[derive(Clone, Copy, Debug)]
    pub(crate) struct Fma512(());

    impl Fma256 {
        /// # Safety
        /// The CPU must support AVX2, FMA and POPCNT ([`super::SimdLevel::Avx2`] is supported).
        pub(crate) const unsafe fn new_unchecked() -> Fma256 {
            Fma256(())
        }
    }

    impl Fma512 {
        /// # Safety
        /// The CPU must support AVX-512F ([`super::SimdLevel::Avx512`] is supported).
        pub(crate) const unsafe fn new_unchecked() -> Fma512 {
            Fma512(())
        }
    }

    /// The common length of a tile's rows and their start pointers (the broadcasts index them
    /// without a bounds check per value).
    #[inline(always)]
    fn row_pointers<const RB: usize>(rows: &[&[f32]; RB]) -> (usize, [*const f32; RB]) {
        let cin = rows.first().map_or(0, |r| r.len());
        assert!(
            rows.iter().all(|r| r.len() == cin),
            "tile rows of one length"
        );
        (cin, core::array::from_fn(|r| rows[r].as_ptr()))
    }

    /// The panel rows a tile reads: `c * stride .. c * stride + width` for every `c < cin`.
    #[inline(always)]
    fn check_panel(panel: &[f32], stride: usize, cin: usize, width: usize) {
        assert!(
            cin == 0 || (cin - 1) * stride + width <= panel.len(),
            "panel bounds"
        );
    }

    impl<const RB: usize> TileKernel<RB, 16> for Fma256 {
        #[inline(always)]
        fn tile(
            self,
            rows: &[&[f32]; RB],
            panel: &[f32],
            stride: usize,
            bias: Option<&[f32]>,
        ) -> [[f32; 16]; RB] {
            // SAFETY: an `Fma256` exists only when AVX2 and FMA are supported.
            unsafe { tile256::<RB>(rows, panel, stride, bias) }
        }

        #[inline(always)]
        fn step(self, acc: f32, x: f32, w: f32) -> f32 {
            // SAFETY: as above; FMA is supported.
            unsafe { step_fma(acc, x, w) }
        }
    }

    impl<const RB: usize> TileKernel<RB, 32> for Fma512 {
        #[inline(always)]
        fn tile(
            self,
            rows: &[&[f32]; RB],
            panel: &[f32],
            stride: usize,
            bias: Option<&[f32]>,
        ) -> [[f32; 32]; RB] {
            // SAFETY: an `Fma512` exists only when AVX-512F is supported.
            unsafe { tile512::<RB, 2, 32>(rows, panel, stride, bias) }
        }

        #[inline(always)]
        fn step(self, acc: f32, x: f32, w: f32) -> f32 {
            // SAFETY: as above; AVX-512F implies FMA.
            unsafe { step_fma(acc, x, w) }
        }
    }

    impl<const RB: usize> TileKernel<RB, 16> for Fma512 {
        #[inline(always)]
        fn tile(
            self,
            rows: &[&[f32]; RB],
            panel: &[f32],
            stride: usize,
            bias: Option<&[f32]>,
        ) -> [[f32; 16]; RB] {
            // SAFETY: an `Fma512` exists only when AVX-512F is supported.
            unsafe { tile512::<RB, 1, 16>(rows, panel, stride, bias) }
        }

        #[inline(always)]
        fn step(self, acc: f32, x: f32, w: f32) -> f32 {
            // SAFETY: as above; AVX-512F implies FMA.
            unsafe { step_fma(acc, x, w) }
        }
    }

    impl Compare for Fma256 {
        #[inline(always)]
        fn compact_le(
            self,
            block: &[f32; 16],
            base: u32,
            t: f32,
            keys: &mut [f32],
            index: &mut [u32],
        ) -> usize {
            // SAFETY: an `Fma256` exists only when AVX2 is supported.
            unsafe { compact_le256(block, base, t, keys, index) }
        }

        #[inline(always)]
        fn ranks(self, v: &[f32; RANK_LIMIT], n: usize, rank: &mut [u32; RANK_LIMIT]) {
            // SAFETY: as above.
            unsafe { ranks256(v, n, rank) }
        }
    }

    /// For every 8-bit mask, the positions of its set bits in ascending order (then zeros):
    /// the lane permutation that packs the kept lanes of an 8-lane compare to the front.
    static PACK8: [[u8; 8]; 256] = {
        let mut table = [[0_u8; 8]; 256];
        let mut mask = 0;
        while mask < 256 {
            let (mut lane, mut kept) = (0, 0);
            while lane < 8 {
                if mask & (1 << lane) != 0 {
                    table[mask][kept] = lane as u8;
                    kept += 1;
                }
                lane += 1;
            }
            mask += 1;
        }
        table
    };

    /// The AVX2 compaction: per 8 lanes a compare mask, a permutation from [`PACK8`], one
    /// whole-register store of keys and of indices at the running count.
    #[target_feature(enable = "avx2,popcnt")]
    #[inline]
    fn compact_le256(
        block: &[f32; 16],
        base: u32,
        t: f32,
        keys: &mut [f32],
        index: &mut [u32],
    ) -> usize {
        let (keys, index) = (&mut keys[..16], &mut index[..16]);
        let threshold = _mm256_set1_ps(t);
        let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let mut count = 0;
        for half in 0..2 {
            // SAFETY: `block` holds 16 values; `keys` and `index` hold 16 and `count <= 8`
            // here, so the 8-lane stores at `count` stay inside; unaligned loads and stores.
            unsafe {
                let v = _mm256_loadu_ps(block.as_ptr().add(8 * half));
                let mask = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(v, threshold)) as usize;
                let order = _mm_loadl_epi64(PACK8[mask & 0xff].as_ptr().cast());
                let perm = _mm256_cvtepu8_epi32(order);
                let idx =
                    _mm256_add_epi32(_mm256_set1_epi32((base + 8 * half as u32) as i32), lanes);
                _mm256_storeu_ps(
                    keys.as_mut_ptr().add(count),
                    _mm256_permutevar8x32_ps(v, perm),
                );
                _mm256_storeu_si256(
                    index.as_mut_ptr().add(count).cast(),
                    _mm256_permutevar8x32_epi32(idx, perm),
                );
                count += mask.count_ones() as usize;
            }
        }
        count
    }

    /// Ranks with the counts in vector lanes: for each value `v_d` in turn, every candidate
    /// lane `c` adds one where `v_d < v_c`, or `v_d == v_c` and `d < c`. No mask leaves the
    /// vector unit (against a population count per compare mask: 1.16 -> 1.09 ms per
    /// 256-point encoder).
    #[target_feature(enable = "avx2")]
    #[inline]
    fn ranks256(v: &[f32; RANK_LIMIT], n: usize, rank: &mut [u32; RANK_LIMIT]) {
        const BLOCKS: usize = RANK_LIMIT / 8;
        let used = n.div_ceil(8);
        // SAFETY: `v` holds RANK_LIMIT = 8 * BLOCKS values; unaligned loads.
        let lanes: [__m256; BLOCKS] =
            core::array::from_fn(|b| unsafe { _mm256_loadu_ps(v.as_ptr().add(8 * b)) });
        let position: [__m256i; BLOCKS] = core::array::from_fn(|b| {
            let base = (8 * b) as i32;
            _mm256_add_epi32(
                _mm256_set1_epi32(base),
                _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
            )
        });
        let mut counts = [_mm256_setzero_si256(); BLOCKS];
        for (d, &vd) in v.iter().enumerate().take(n) {
            let x = _mm256_set1_ps(vd);
            let dv = _mm256_set1_epi32(d as i32);
            for b in 0..used {
                let lt = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_LT_OQ>(x, lanes[b]));
                let eq = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_EQ_OQ>(x, lanes[b]));
                let after = _mm256_cmpgt_epi32(position[b], dv);
                // Compare masks are -1 where true: subtracting adds one.
                let hit = _mm256_or_si256(lt, _mm256_and_si256(eq, after));
                counts[b] = _mm256_sub_epi32(counts[b], hit);
            }
        }
        for (b, count) in counts.iter().enumerate().take(used) {
            // SAFETY: `rank` holds RANK_LIMIT = 8 * BLOCKS values; unaligned store.
            unsafe { _mm256_storeu_si256(rank.as_mut_ptr().add(8 * b).cast(), *count) };
        }
    }

    impl Compare for Fma512 {
        #[inline(always)]
        fn compact_le(
            self,
            block: &[f32; 16],
            base: u32,
            t: f32,
            keys: &mut [f32],
            index: &mut [u32],
        ) -> usize {
            // SAFETY: an `Fma512` exists only when AVX-512F is supported.
            unsafe { compact_le512(block, base, t, keys, index) }
        }

        #[inline(always)]
        fn ranks(self, v: &[f32; RANK_LIMIT], n: usize, rank: &mut [u32; RANK_LIMIT]) {
            // SAFETY: as above.
            unsafe { ranks512(v, n, rank) }
        }
    }

    /// Ranks by mask population counts: per value, one compare per 16 values for `<` and one
    /// for `==`, the latter restricted to the positions before it.
    #[target_feature(enable = "avx512f,popcnt")]
    #[inline]
    fn ranks512(v: &[f32; RANK_LIMIT], n: usize, rank: &mut [u32; RANK_LIMIT]) {
        const BLOCKS: usize = RANK_LIMIT / 16;
        // SAFETY: `v` holds RANK_LIMIT = 16 * BLOCKS values; unaligned loads.
        let lanes: [__m512; BLOCKS] =
            core::array::from_fn(|b| unsafe { _mm512_loadu_ps(v.as_ptr().add(16 * b)) });
        let used = n.div_ceil(16);
        for (c, (r, &vc)) in rank.iter_mut().zip(v).enumerate().take(n) {
            let x = _mm512_set1_ps(vc);
            let mut count = 0;
            for (b, &lane) in lanes.iter().enumerate().take(used) {
                let lt = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(lane, x);
                let eq = _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(lane, x);
                // Positions 16 b + l before c.
                let shift = c.saturating_sub(16 * b).min(16);
                let before = ((1_u32 << shift) - 1) as u16;
                count += lt.count_ones() + (eq & before).count_ones();
            }
            *r = count;
        }
    }

    /// `vcompressps`: the kept lanes packed to the front of a register, stored whole.
    #[target_feature(enable = "avx512f,popcnt")]
    #[inline]
    fn compact_le512(
        block: &[f32; 16],
        base: u32,
        t: f32,
        keys: &mut [f32],
        index: &mut [u32],
    ) -> usize {
        let (keys, index) = (&mut keys[..16], &mut index[..16]);
        // SAFETY: `block`, `keys` and `index` hold 16 values each; unaligned loads and stores.
        unsafe {
            let v = _mm512_loadu_ps(block.as_ptr());
            let mask = _mm512_cmp_ps_mask::<_CMP_LE_OQ>(v, _mm512_set1_ps(t));
            let lanes = _mm512_add_epi32(
                _mm512_set1_epi32(base as i32),
                _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
            );
            _mm512_storeu_ps(keys.as_mut_ptr(), _mm512_maskz_compress_ps(mask, v));
            _mm512_storeu_si512(
                index.as_mut_ptr().cast(),
                _mm512_maskz_compress_epi32(mask, lanes),
            );
            mask.count_ones() as usize
        }
    }

    #[target_feature(enable = "fma")]
    #[inline]
    fn step_fma(acc: f32, x: f32, w: f32) -> f32 {
        _mm_cvtss_f32(_mm_fmadd_ss(_mm_set_ss(x), _mm_set_ss(w), _mm_set_ss(acc)))
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn tile256<const RB: usize>(
        rows: &[&[f32]; RB],
        panel: &[f32],
        stride: usize,
        bias: Option<&[f32]>,
    ) -> [[f32; 16]; RB] {
        let (cin, x) = row_pointers(rows);
        check_panel(panel, stride, cin, 16);
        let init = match bias {
            Some(bias) => {
                let bias = &bias[..16];
                // SAFETY: `bias` has 16 values; unaligned loads.
                unsafe {
                    [
                        _mm256_loadu_ps(bias.as_ptr()),
                        _mm256_loadu_ps(bias.as_ptr().add(8)),
                    ]
                }
            }
            None => [_mm256_setzero_ps(); 2],
        };
        let mut acc: [[__m256; 2]; RB] = [init; RB];
        for c in 0..cin {
            // SAFETY: `check_panel` above: `c * stride + 16 <= panel.len()` for
            // every `c < cin`.
            let w = unsafe {
                let p = panel.as_ptr().add(c * stride);
                [_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8))]
            };
            for r in 0..RB {
                // SAFETY: every row holds `cin` values (`row_pointers`).
                let xv = _mm256_set1_ps(unsafe { *x[r].add(c) });
                acc[r][0] = _mm256_fmadd_ps(xv, w[0], acc[r][0]);
                acc[r][1] = _mm256_fmadd_ps(xv, w[1], acc[r][1]);
            }
        }
        let mut out = [[0.0_f32; 16]; RB];
        for (out, acc) in out.iter_mut().zip(&acc) {
            // SAFETY: `out` rows hold 16 values.
            unsafe {
                _mm256_storeu_ps(out.as_mut_ptr(), acc[0]);
                _mm256_storeu_ps(out.as_mut_ptr().add(8), acc[1]);
            }
        }
        out
    }

    /// `NV` 512-bit vectors per row, `CB = 16 NV` columns.
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn tile512<const RB: usize, const NV: usize, const CB: usize>(
        rows: &[&[f32]; RB],
        panel: &[f32],
        stride: usize,
        bias: Option<&[f32]>,
    ) -> [[f32; CB]; RB] {
        const { assert!(CB == 16 * NV) };
        let (cin, x) = row_pointers(rows);
        check_panel(panel, stride, cin, CB);
        let init: [__m512; NV] = match bias {
            Some(bias) => {
                let bias = &bias[..CB];
                // SAFETY: `bias` has CB = 16 NV values; unaligned loads.
                core::array::from_fn(|q| unsafe { _mm512_loadu_ps(bias.as_ptr().add(16 * q)) })
            }
            None => [_mm512_setzero_ps(); NV],
        };
        let mut acc: [[__m512; NV]; RB] = [init; RB];
        for c in 0..cin {
            // SAFETY: `check_panel` above: `c * stride + CB <= panel.len()` for every
            // `c < cin`.
            let w: [__m512; NV] = core::array::from_fn(|q| unsafe {
                _mm512_loadu_ps(panel.as_ptr().add(c * stride + 16 * q))
            });
            for r in 0..RB {
                // SAFETY: every row holds `cin` values (`row_pointers`).
                let xv = _mm512_set1_ps(unsafe { *x[r].add(c) });
                for q in 0..NV {
                    acc[r][q] = _mm512_fmadd_ps(xv, w[q], acc[r][q]);
                }
            }
        }
        let mut out = [[0.0_f32; CB]; RB];
        for (out, acc) in out.iter_mut().zip(&acc) {
            for (q, &v) in acc.iter().enumerate() {
                // SAFETY: `out` rows hold CB = 16 NV values.
                unsafe { _mm512_storeu_ps(out.as_mut_ptr().add(16 * q), v) };
            }
        }
        out
    }
}

/// `y[r][o] = bias[o] + sum_c x[r][c] * w[c][o]` for every row of `x` and column of the
/// panel-major `w` (`x.cols == w.rows`), handed to `epilogue(r, o0, &y[r][o0..o0 + n])` piece by
/// piece; every element is handed over exactly once, and for each column the rows arrive in
/// ascending order.
///
/// `block` is scratch of at least [`BLOCK_ROWS`] `* x.cols` values. The loop order and packing
/// are the tile's ([`TileKernel::gemm`]): [`gemm_panels`] for the fused tiles,
/// [`gemm_broadcast`] for the portable ones.
#[inline(always)]
pub(crate) fn gemm<const RB: usize, const CB: usize, T>(
    kernel: T,
    x: Mat<'_>,
    w: Panels<'_>,
    bias: Option<&[f32]>,
    block: &mut [f32],
    epilogue: impl FnMut(usize, usize, &[f32]),
) where
    T: TileKernel<RB, CB>,
{
    kernel.gemm(x, w, bias, block, epilogue);
}

/// [`gemm`] with the columns outermost: `CB` columns of a panel (`c_in x CB`, read with the
/// panel's 128-byte stride) stay in L1 while all row blocks stream past, each tile reading its
/// `RB` rows where they are (no packing: a broadcast per row and channel is one load from any
/// address). The rows after the last full block go as a full block padded with a zero row
/// (from `block`), whose padding rows are computed and dropped: a one-row tile would leave the
/// FMA units waiting on two accumulators (measured 10% of a 256 x 256 product at 6 rows per
/// tile). Columns after the last full `CB` take the same operation order one at a time, so the
/// tiling never changes a value. `CB` divides [`PANEL`].
#[inline(always)]
pub(crate) fn gemm_panels<const RB: usize, const CB: usize, T>(
    kernel: T,
    x: Mat<'_>,
    w: Panels<'_>,
    bias: Option<&[f32]>,
    block: &mut [f32],
    mut epilogue: impl FnMut(usize, usize, &[f32]),
) where
    T: TileKernel<RB, CB>,
{
    const { assert!(PANEL.is_multiple_of(CB)) };
    let cin = x.cols;
    assert_eq!(w.rows, cin, "inner dimensions");
    let zeros = &mut block[..cin];
    zeros.fill(0.0);
    let zeros = &*zeros;
    let mut start = 0;
    while start < w.cols {
        let width = PANEL.min(w.cols - start);
        let panel = &w.data[start * cin..][..width * cin];
        let mut sub = 0;
        while sub + CB <= width {
            let o0 = start + sub;
            let cols = &panel[sub..];
            let bias = bias.map(|bias| &bias[o0..o0 + CB]);
            let mut b0 = 0;
            while b0 < x.rows {
                let rows = RB.min(x.rows - b0);
                let xs: [&[f32]; RB] =
                    core::array::from_fn(|r| if r < rows { x.row(b0 + r) } else { zeros });
                let acc = kernel.tile(&xs, cols, width, bias);
                for (r, acc) in acc.iter().enumerate().take(rows) {
                    epilogue(b0 + r, o0, acc);
                }
                b0 += rows;
            }
            sub += CB;
        }
        if sub < width {
            let cols = (start, sub, width);
            let step = |acc, x, w| kernel.step(acc, x, w);
            narrow_columns(step, x, 0, panel, cols, bias, &mut epilogue);
        }
        start += width;
    }
}

/// The columns `start + sub..start + width` of a product (fewer than one tile, at the end of
/// the last panel, `panel` being that panel) one element at a time, in the tiles' operation
/// order (`step` rounds like the tiles), for the rows of `x`, reported to `epilogue` as rows
/// `row0..`.
#[inline(always)]
fn narrow_columns(
    step: impl Fn(f32, f32, f32) -> f32,
    x: Mat<'_>,
    row0: usize,
    panel: &[f32],
    (start, sub, width): (usize, usize, usize),
    bias: Option<&[f32]>,
    epilogue: &mut impl FnMut(usize, usize, &[f32]),
) {
    let mut out = [0.0_f32; PANEL];
    let out = &mut out[..width - sub];
    for r in 0..x.rows {
        let xr = x.row(r);
        for (t, out) in out.iter_mut().enumerate() {
            let mut acc = bias.map_or(0.0, |bias| bias[start + sub + t]);
            for (c, &xv) in xr.iter().enumerate() {
                let wv = panel[c * width + sub + t];
                acc = step(acc, xv, wv);
            }
            *out = acc;
        }
        epilogue(row0 + r, start + sub, out);
    }
}

/// `y = bias + sum_c x[c] * w[c][..]` for one input vector (`w` is `[x.len()][y.len()]`),
/// in the same operation order as [`gemm`].
pub(crate) fn affine(x: &[f32], w: &[f32], bias: &[f32], y: &mut [f32]) {
    let n = y.len();
    y.copy_from_slice(&bias[..n]);
    for (&xv, wrow) in x.iter().zip(w.chunks_exact(n)) {
        for (y, &w) in y.iter_mut().zip(wrow) {
            *y += xv * w;
        }
    }
}

/// LeakyReLU with negative slope 0.2 (the DGCNN activation); strictly increasing.
#[inline(always)]
pub(crate) fn leaky(x: f32) -> f32 {
    if x > 0.0 { x } else { 0.2 * x }
}

/// ReLU.
#[inline(always)]
pub(crate) fn relu(x: f32) -> f32 {
    if x > 0.0 { x } else { 0.0 }
}

/// The logistic sigmoid.
pub(crate) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + libm::expf(-x))
}

/// The larger of two values without `f32::max`'s NaN handling (which costs a compare and a
/// blend per lane); inputs here are finite.
#[inline(always)]
pub(crate) fn fast_max(a: f32, b: f32) -> f32 {
    if b > a { b } else { a }
}

/// The smaller of two values, like [`fast_max`].
#[inline(always)]
pub(crate) fn fast_min(a: f32, b: f32) -> f32 {
    if b < a { b } else { a }
}

/// Most candidates [`select_smallest`] ranks by counting; with more (many equal keys, e.g.
/// repeated padding points) it falls back to an insertion list, linear in the candidates.
pub(crate) const RANK_LIMIT: usize = 64;

/// Keys per block of the candidate scan (a bit mask per block).
const SCAN_BLOCK: usize = 16;

/// Indices of the `K` smallest `keys` into `out`, ascending by `(key, index)`: exact selection,
/// ties broken by the lower index. `K <= keys.len()`, `K <= MAX_KNN_K`; `cand_key` and
/// `cand_idx` are scratch of at least `keys.len()` entries.
///
/// Instead of a sort, mostly branch-free vector passes:
/// 1. Threshold: view the keys as rows of `2K` and take each column's minimum; the `K`-th
///    smallest of these minima, `t`, is at or above `K` distinct keys (one per column), so the
///    `K` smallest keys all satisfy `key <= t`. For random keys about 1.3 K keys pass.
/// 2. Candidates: the keys `<= t` and their indices compacted in index order, 16 keys at a time
///    without a branch (`vcompressps` on AVX-512, a lookup-table lane permutation on AVX2).
/// 3. Ranks by counting: the rank of candidate `c`, `#{d : key_d < key_c} + #{d < c : key_d ==
///    key_c}`, is its position in `(key, index)` order, so ranks below `K` go straight to their
///    output slot (population counts of compare masks on AVX-512, counts kept in vector lanes
///    on AVX2 and in the portable code).
///
/// Keys are finite in practice; a NaN key never panics, it only leaves the chosen set
/// unspecified (every output is still an index below `keys.len()`).
#[inline(always)]
pub(crate) fn select_smallest<const K: usize>(
    kernel: impl Compare,
    keys: &[f32],
    cand_key: &mut [f32],
    cand_idx: &mut [u32],
    out: &mut [u16; K],
) {
    let n = keys.len();
    debug_assert!(K >= 1 && K <= n && K <= limits::MAX_KNN_K);
    // A block's compaction writes 16 entries from the running count, which is at most the
    // block's start: every write stays below `n`.
    assert!(
        cand_key.len() >= n && cand_idx.len() >= n,
        "candidate scratch"
    );
    const MAX_COLS: usize = 2 * limits::MAX_KNN_K;
    let cols = 2 * K;
    let mut minima = [f32::INFINITY; MAX_COLS];
    {
        let minima = &mut minima[..cols];
        let mut b = 0;
        while b + cols <= n {
            for (m, &v) in minima.iter_mut().zip(&keys[b..b + cols]) {
                *m = fast_min(*m, v);
            }
            b += cols;
        }
        for (m, &v) in minima.iter_mut().zip(&keys[b..]) {
            *m = fast_min(*m, v);
        }
    }
    // Empty columns (n < 2K) and the unused lanes hold +inf and rank last.
    // t = the K-th smallest minimum: the largest minimum with fewer than K minima below it
    // (ties need no order here, only the value). Masked, then a tree of maxima.
    let mut minima_ranks = [0_u32; MAX_COLS];
    for &vd in &minima[..cols] {
        for (r, &vc) in minima_ranks[..cols].iter_mut().zip(&minima[..cols]) {
            *r += u32::from(vd < vc);
        }
    }
    let mut chosen = [f32::NEG_INFINITY; MAX_COLS];
    for ((c, &m), &rank) in chosen.iter_mut().zip(&minima).zip(&minima_ranks).take(cols) {
        *c = if rank < K as u32 {
            m
        } else {
            f32::NEG_INFINITY
        };
    }
    let t = max_tree(&mut chosen);

    let mut count = 0;
    let (blocks, rest) = keys.as_chunks::<SCAN_BLOCK>();
    for (b, block) in blocks.iter().enumerate() {
        count += kernel.compact_le(
            block,
            (b * SCAN_BLOCK) as u32,
            t,
            &mut cand_key[count..],
            &mut cand_idx[count..],
        );
    }
    let base = blocks.len() * SCAN_BLOCK;
    for (l, &v) in rest.iter().enumerate() {
        cand_key[count] = v;
        cand_idx[count] = (base + l) as u32;
        count += usize::from(v <= t);
    }

    for (q, o) in out.iter_mut().enumerate() {
        *o = q as u16;
    }
    if count <= RANK_LIMIT {
        let mut values = [f32::INFINITY; RANK_LIMIT];
        values[..count].copy_from_slice(&cand_key[..count]);
        let mut cand_ranks = [0_u32; RANK_LIMIT];
        kernel.ranks(&values, count, &mut cand_ranks);
        // One spare slot absorbs every rank >= K without a branch.
        let mut slots = [0_u16; limits::MAX_KNN_K + 1];
        slots[..K].copy_from_slice(out);
        for (&rank, &idx) in cand_ranks[..count].iter().zip(&cand_idx[..count]) {
            slots[(rank as usize).min(K)] = idx as u16;
        }
        out.copy_from_slice(&slots[..K]);
    } else {
        let mut best = [f32::INFINITY; limits::MAX_KNN_K];
        let mut index = [0_u16; limits::MAX_KNN_K];
        let mut len = 0;
        for (&key, &idx) in cand_key[..count].iter().zip(&cand_idx[..count]) {
            if len < K || key < best[K - 1] {
                insert(&mut best, &mut index, len, K, key, idx as u16);
                len = (len + 1).min(K);
            }
        }
        out.copy_from_slice(&index[..K]);
    }
}

/// The largest value of `v` by a tree of pairwise maxima (vectorisable, unlike a running max).
#[inline(always)]
fn max_tree<const N: usize>(v: &mut [f32; N]) -> f32 {
    let mut width = N / 2;
    while width >= 1 {
        let (lo, hi) = v.split_at_mut(width);
        for (a, &b) in lo.iter_mut().zip(&hi[..width]) {
            *a = fast_max(*a, b);
        }
        width /= 2;
    }
    v[0]
}

/// Inserts `(key, idx)` into the sorted prefix `best[..len]` (growing it up to `k`, dropping
/// the last entry when full), after any equal keys.
#[inline(always)]
fn insert(
    best: &mut [f32; limits::MAX_KNN_K],
    index: &mut [u16; limits::MAX_KNN_K],
    len: usize,
    k: usize,
    key: f32,
    idx: u16,
) {
    // Position: first held entry strictly greater than the key.
    let mut pos = len;
    while pos > 0 && best[pos - 1] > key {
        pos -= 1;
    }
    let last = if len < k { len } else { k - 1 };
    let mut q = last;
    while q > pos {
        best[q] = best[q - 1];
        index[q] = index[q - 1];
        q -= 1;
    }
    if pos <= last {
        best[pos] = key;
        index[pos] = idx;
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::prng::SplitMix64;
    use std::vec::Vec;

    type Sink<'a> = dyn FnMut(usize, usize, &[f32]) + 'a;

    fn check_selection_with<const K: usize>(kernel: impl Compare, keys: &[f32]) {
        let n = keys.len();
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| keys[a].total_cmp(&keys[b]).then(a.cmp(&b)));
        let (mut ck, mut ci) = (std::vec![0.0; n], std::vec![0u32; n]);
        let mut got = [0u16; K];
        select_smallest::<K>(kernel, keys, &mut ck, &mut ci, &mut got);
        let want: Vec<u16> = order[..K].iter().map(|&i| i as u16).collect();
        assert_eq!(&got[..], &want[..], "keys {keys:?}");
    }

    /// Every compaction kernel this CPU has.
    fn check_selection<const K: usize>(keys: &[f32]) {
        check_selection_with::<K>(MulAdd, keys);
        #[cfg(target_arch = "x86_64")]
        {
            if SimdLevel::Avx2.is_supported() {
                // SAFETY: support checked just above.
                check_selection_with::<K>(unsafe { Fma256::new_unchecked() }, keys);
            }
            if SimdLevel::Avx512.is_supported() {
                // SAFETY: support checked just above.
                check_selection_with::<K>(unsafe { Fma512::new_unchecked() }, keys);
            }
        }
    }

    #[test]
    fn selection_matches_a_full_sort_with_index_ties() {
        let mut rng = SplitMix64::new(3);
        for trial in 0..300 {
            let n = 32 + (trial % 300);
            // Continuous keys, keys with few distinct values (ties everywhere, both the ranking
            // and the insertion path), and all-equal keys.
            let distinct = [0, 7, 2, 1][trial % 4];
            let keys: Vec<f32> = (0..n)
                .map(|_| match distinct {
                    0 => rng.next_signed(),
                    d => rng.below(d) as f32 - 3.0,
                })
                .collect();
            check_selection::<1>(&keys);
            check_selection::<3>(&keys);
            check_selection::<16>(&keys);
            check_selection::<32>(&keys);
        }
        // Fewer keys than a block of K, and exactly K.
        check_selection::<16>(&[3.0; 16]);
        check_selection::<4>(&[3.0, 1.0, 2.0, 1.0, 0.5]);
    }

    #[test]
    fn selection_survives_nan_keys() {
        let mut keys = std::vec![1.0_f32; 64];
        keys[3] = f32::NAN;
        keys[40] = f32::NAN;
        let (mut ck, mut ci) = (std::vec![0.0; 64], std::vec![0u32; 64]);
        let mut got = [0u16; 16];
        select_smallest::<16>(MulAdd, &keys, &mut ck, &mut ci, &mut got);
        assert!(got.iter().all(|&i| i < 64));
        keys.fill(f32::NAN);
        select_smallest::<16>(MulAdd, &keys, &mut ck, &mut ci, &mut got);
        assert!(got.iter().all(|&i| i < 64));
    }

    #[test]
    fn gemm_tiles_do_not_change_values() {
        let mut rng = SplitMix64::new(9);
        let (rows, cin, cout) = (13, 7, 77);
        let x: Vec<f32> = (0..rows * cin).map(|_| rng.next_signed()).collect();
        let w: Vec<f32> = (0..cin * cout).map(|_| rng.next_signed()).collect();
        let bias: Vec<f32> = (0..cout).map(|_| rng.next_signed()).collect();
        let xm = Mat {
            data: &x,
            stride: cin,
            rows,
            cols: cin,
        };
        let mut wp = std::vec![0.0; cin * cout];
        for c in 0..cin {
            for o in 0..cout {
                wp[panel_index(c, o, cin, cout)] = w[c * cout + o];
            }
        }
        let wm = Panels {
            data: &wp,
            rows: cin,
            cols: cout,
        };
        // Every element exactly once; the product as a dense `rows x cout` matrix.
        let run = |product: &mut dyn FnMut(&mut Sink<'_>)| {
            let mut out = std::vec![f32::NAN; rows * cout];
            let mut seen = std::vec![0u8; rows * cout];
            product(&mut |r, o0, v: &[f32]| {
                for (t, &v) in v.iter().enumerate() {
                    out[r * cout + o0 + t] = v;
                    seen[r * cout + o0 + t] += 1;
                }
            });
            assert!(seen.iter().all(|&s| s == 1));
            out
        };
        // NaN scratch: the zero padding of the tail block must not depend on what was there.
        let mut block = std::vec![f32::NAN; BLOCK_ROWS * cin];
        let a = run(&mut |e| gemm::<4, 16, _>(MulAdd, xm, wm, Some(&bias), &mut block, e));
        let b = run(&mut |e| gemm::<1, 1, _>(MulAdd, xm, wm, Some(&bias), &mut block, e));
        let c = run(&mut |e| gemm::<3, 16, _>(MulAdd, xm, wm, Some(&bias), &mut block, e));
        assert_eq!(a, b);
        assert_eq!(a, c);
        #[cfg(target_arch = "x86_64")]
        {
            // The fused tiles agree with each other bitwise, and with the unfused ones closely.
            let mut fused = std::vec::Vec::new();
            if SimdLevel::Avx2.is_supported() {
                // SAFETY: support checked just above.
                let k = unsafe { Fma256::new_unchecked() };
                fused.push(run(&mut |e| {
                    gemm::<6, 16, _>(k, xm, wm, Some(&bias), &mut block, e);
                }));
            }
            if SimdLevel::Avx512.is_supported() {
                // SAFETY: support checked just above.
                let k = unsafe { Fma512::new_unchecked() };
                fused.push(run(&mut |e| {
                    gemm::<8, 32, _>(k, xm, wm, Some(&bias), &mut block, e);
                }));
            }
            for f in &fused {
                assert_eq!(f, &fused[0]);
                for (f, a) in f.iter().zip(&a) {
                    assert!((f - a).abs() <= 1e-5, "{f} vs {a}");
                }
            }
        }
        let mut y = std::vec![0.0; cout];
        affine(&x[..cin], &w, &bias, &mut y);
        assert_eq!(&y[..], &a[..cout]);
    }

    #[test]
    fn the_detected_level_is_supported() {
        assert!(SimdLevel::detect().is_supported());
        assert!(SimdLevel::Portable.is_supported());
    }
}
