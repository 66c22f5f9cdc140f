//! A tiny deterministic PRNG (SplitMix64).
//!
//! Used where the runtime needs reproducible randomness: the fixed-seed point sampling of the
//! pair-cloud builder, and the seeded random model bundles of tests and benches (training comes
//! later). SplitMix64 passes BigCrush, is two multiplies per draw and has no state beyond a `u64`,
//! so a sampling decision depends only on its seed and the draw count, on every platform.

/// SplitMix64 (Steele, Lea and Flood, 2014).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// A generator whose sequence is fixed by `seed`.
    pub const fn new(seed: u64) -> Self {
        SplitMix64 { state: seed }
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// A value in `0..bound` by multiply-shift (Lemire) without rejection: the bias is below
    /// `bound / 2^32`, irrelevant for sampling points, and the draw count stays fixed (one per
    /// call), which keeps the sequence independent of the values drawn. `bound` must be >= 1.
    pub fn below(&mut self, bound: u32) -> u32 {
        let high = (self.next_u64() >> 32) as u32;
        ((u64::from(high) * u64::from(bound)) >> 32) as u32
    }

    /// A uniform `f32` in `[0, 1)` (24 random bits).
    pub fn next_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }

    /// A uniform `f32` in `[-1, 1)`.
    pub fn next_signed(&mut self) -> f32 {
        2.0 * self.next_f32() - 1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequence_is_fixed_by_the_seed() {
        // Reference values of SplitMix64 seeded with 0 (from the published algorithm).
        let mut rng = SplitMix64::new(0);
        assert_eq!(rng.next_u64(), 0xe220_a839_7b1d_cdaf);
        assert_eq!(rng.next_u64(), 0x6e78_9e6a_a1b9_65f4);
        let mut a = SplitMix64::new(42);
        let mut b = SplitMix64::new(42);
        for _ in 0..100 {
            assert_eq!(a.next_u64(), b.next_u64());
        }
    }

    #[test]
    fn bounded_draws_stay_in_range() {
        let mut rng = SplitMix64::new(7);
        for bound in [1u32, 2, 3, 255, 1000] {
            for _ in 0..1000 {
                assert!(rng.below(bound) < bound);
            }
        }
        for _ in 0..1000 {
            let x = rng.next_f32();
            assert!((0.0..1.0).contains(&x));
            let y = rng.next_signed();
            assert!((-1.0..1.0).contains(&y));
        }
    }
}
