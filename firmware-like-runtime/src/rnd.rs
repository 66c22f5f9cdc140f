//! The per-relationship out-of-distribution scorer: random network distillation conditioned
//! on progress by FiLM (METHOD.md 1.3).
//!
//! For relationship `k`, latent `z` (from [`crate::encoder`]) and progress `p`:
//!
//! ```text
//! u      = (z - mean_k) / std_k                        latent normalisation
//! (g, b) = F(p) = W2 ReLU(W1 p + b1) + b2              a FiLM network, per hidden layer l:
//!                                                      gamma_l, beta_l
//! h_0    = u,  h_l = ReLU(gamma_l * (W_l h_{l-1} + c_l) + beta_l)
//! t      = T_k(u; F_T(p))                              frozen random target, frozen random FiLM
//! q      = P_k(u; F_P(p))                              trained predictor, trained FiLM
//! score  = mean over the outputs of (t - q)^2
//! ```
//!
//! Hidden layers use ReLU, output layers are linear. Both networks are FiLM-modulated: the
//! target is a fixed random function of the latent *and* of progress, so what is normal is a
//! latent at its stage of the task. With a target that ignored progress the predictor could
//! meet it everywhere by ignoring progress too, and a latent that is normal at another stage
//! (a fallen cup looks like the start of uprighting) would not score high. A target FiLM of
//! identity modulation (output weights 0, gamma biases 1, beta biases 0) is the unconditioned
//! target. The parameter order in a bundle is in [`crate::layout`].

use crate::kernels::{affine, relu};
use crate::layout::{Dense, MAX_FILM_OUTPUTS, Mlp, RndLayout};
use crate::limits::{MAX_LATENT, MAX_WIDTH};

/// Buffers of one RND evaluation (sized by the engine limits; about 26 KiB).
#[derive(Debug)]
pub struct RndScratch {
    input: [f32; MAX_LATENT],
    a: [f32; MAX_WIDTH],
    b: [f32; MAX_WIDTH],
    target: [f32; MAX_WIDTH],
    film_hidden: [f32; MAX_WIDTH],
    film: [f32; MAX_FILM_OUTPUTS],
}

impl RndScratch {
    /// Zeroed buffers.
    pub const fn new() -> Self {
        RndScratch {
            input: [0.0; MAX_LATENT],
            a: [0.0; MAX_WIDTH],
            b: [0.0; MAX_WIDTH],
            target: [0.0; MAX_WIDTH],
            film_hidden: [0.0; MAX_WIDTH],
            film: [0.0; MAX_FILM_OUTPUTS],
        }
    }
}

impl Default for RndScratch {
    fn default() -> Self {
        RndScratch::new()
    }
}

/// The score of `latent` at `progress` for the relationship whose parameters (engine storage
/// layout) are `w`.
pub fn score(
    layout: &RndLayout,
    w: &[f32],
    latent: &[f32],
    progress: f32,
    s: &mut RndScratch,
) -> f32 {
    let n = layout.latent;
    for (((u, &z), &mean), &inv_std) in s.input[..n]
        .iter_mut()
        .zip(latent)
        .zip(&w[layout.mean..layout.mean + n])
        .zip(&w[layout.std..layout.std + n])
    {
        *u = (z - mean) * inv_std;
    }

    // Target, modulated by its frozen FiLM.
    let fo = film(
        layout.target_film_hidden,
        layout.target_film_out,
        w,
        progress,
        &mut s.film_hidden,
        &mut s.film,
    );
    let out = mlp(
        &layout.target,
        w,
        &s.input[..n],
        &mut s.a,
        &mut s.b,
        Some(&s.film[..fo]),
    );
    let outputs = out.len();
    s.target[..outputs].copy_from_slice(out);

    // The predictor's FiLM parameters.
    let fo = film(
        layout.film_hidden,
        layout.film_out,
        w,
        progress,
        &mut s.film_hidden,
        &mut s.film,
    );

    // Predictor.
    let q = mlp(
        &layout.predictor,
        w,
        &s.input[..n],
        &mut s.a,
        &mut s.b,
        Some(&s.film[..fo]),
    );
    let mut sum = 0.0_f32;
    for (&t, &q) in s.target[..outputs].iter().zip(q) {
        let d = t - q;
        sum += d * d;
    }
    sum / outputs as f32
}

/// Evaluates the FiLM network `hidden -> ReLU -> out` at `progress` into `film` and returns the
/// number of outputs (`gamma_l, beta_l` per hidden layer).
fn film(
    hidden: Dense,
    out: Dense,
    w: &[f32],
    progress: f32,
    film_hidden: &mut [f32; MAX_WIDTH],
    film: &mut [f32; MAX_FILM_OUTPUTS],
) -> usize {
    affine(
        &[progress],
        &w[hidden.weight..hidden.bias],
        &w[hidden.bias..hidden.end()],
        &mut film_hidden[..hidden.fan_out],
    );
    for v in &mut film_hidden[..hidden.fan_out] {
        *v = relu(*v);
    }
    affine(
        &film_hidden[..hidden.fan_out],
        &w[out.weight..out.bias],
        &w[out.bias..out.end()],
        &mut film[..out.fan_out],
    );
    out.fan_out
}

/// Runs `mlp` on `input` ping-ponging between `a` and `b`; hidden layers ReLU (FiLM-modulated
/// when `film` holds `gamma_l, beta_l` per hidden layer), the output linear. Returns the output.
fn mlp<'s>(
    mlp: &Mlp,
    w: &[f32],
    input: &[f32],
    a: &'s mut [f32; MAX_WIDTH],
    b: &'s mut [f32; MAX_WIDTH],
    film: Option<&[f32]>,
) -> &'s [f32] {
    let layers = mlp.layers();
    let last = layers.len() - 1;
    let mut film_at = 0;
    let (mut cur, mut next) = (a, b);
    for (l, layer) in layers.iter().enumerate() {
        let x: &[f32] = if l == 0 { input } else { &cur[..layer.fan_in] };
        let y = &mut next[..layer.fan_out];
        affine(
            x,
            &w[layer.weight..layer.bias],
            &w[layer.bias..layer.end()],
            y,
        );
        if l < last {
            match film {
                Some(film) => {
                    let (gamma, beta) =
                        film[film_at..film_at + 2 * layer.fan_out].split_at(layer.fan_out);
                    for ((v, &g), &b) in y.iter_mut().zip(gamma).zip(beta) {
                        *v = relu(g * *v + b);
                    }
                    film_at += 2 * layer.fan_out;
                }
                None => {
                    for v in y.iter_mut() {
                        *v = relu(*v);
                    }
                }
            }
        }
        core::mem::swap(&mut cur, &mut next);
    }
    &cur[..layers[last].fan_out]
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::layout::Widths;
    use crate::plan::Plan;
    use crate::prng::SplitMix64;
    use std::vec::Vec;

    /// Bundle-order parameters: random target, predictor = target, both FiLM networks with
    /// positive hidden weights (every unit active, varying with p), output weights zero, gamma
    /// bias 1 and beta bias 0 (identity modulation), unless `film_weights` (random predictor
    /// FiLM output weights) or `target_film_weights` (random target FiLM output weights).
    fn params(layout: &RndLayout, film_weights: bool, target_film_weights: bool) -> Vec<f32> {
        let mut rng = SplitMix64::new(4);
        let mut p = std::vec![0.0; layout.total];
        p[layout.std..layout.std + layout.latent].fill(1.0);
        for dense in layout.target.layers() {
            for v in &mut p[dense.weight..dense.end()] {
                *v = 0.3 * rng.next_signed();
            }
        }
        let (t0, t1) = (layout.target.layers()[0].weight, layout.target.end());
        let p0 = layout.predictor.layers()[0].weight;
        p.copy_within(t0..t1, p0);
        for (hidden, out, random) in [
            (layout.film_hidden, layout.film_out, film_weights),
            (
                layout.target_film_hidden,
                layout.target_film_out,
                target_film_weights,
            ),
        ] {
            for v in &mut p[hidden.weight..hidden.end()] {
                *v = 0.5 + 0.5 * rng.next_f32();
            }
            if random {
                for v in &mut p[out.weight..out.bias] {
                    *v = 0.5 * rng.next_signed();
                }
            }
            let mut at = out.bias;
            for &width in [16usize, 8].iter() {
                p[at..at + width].fill(1.0); // gamma bias
                at += 2 * width;
            }
        }
        p
    }

    fn layout() -> RndLayout {
        RndLayout::new(6, &Widths::new(&[16, 8]).unwrap(), 5, 4)
    }

    fn placed(layout: &RndLayout, params: &[f32]) -> Vec<f32> {
        let mut storage = std::vec![0.0; layout.total];
        Plan::rnd(layout).place_all(&mut storage, params).unwrap();
        storage
    }

    const Z: [f32; 6] = [0.3, -0.2, 0.5, 0.1, -0.4, 0.2];

    #[test]
    fn score_is_zero_when_the_predictor_matches_and_film_is_the_identity() {
        let layout = layout();
        let mut s = RndScratch::new();
        let mut storage = placed(&layout, &params(&layout, false, false));
        for p in [0.0, 0.5, 1.0] {
            assert_eq!(score(&layout, &storage, &Z, p, &mut s), 0.0);
        }
        // A progress-dependent modulation makes the score depend on progress.
        storage = placed(&layout, &params(&layout, true, false));
        let a = score(&layout, &storage, &Z, 0.1, &mut s);
        let b = score(&layout, &storage, &Z, 0.9, &mut s);
        assert!(a > 0.0 && b > 0.0 && a != b, "{a} {b}");
        // Normalisation: a shifted mean moves the input, so the score changes.
        storage[layout.mean] = 0.7;
        assert_ne!(score(&layout, &storage, &Z, 0.9, &mut s), b);
    }

    /// The target is conditioned on progress: a predictor with the target's weights but
    /// identity modulation scores above zero, differently at two progress values, once the
    /// target's FiLM varies with progress; one that copies the target's FiLM too scores zero.
    #[test]
    fn the_target_depends_on_progress_through_its_film() {
        let layout = layout();
        let mut s = RndScratch::new();
        let mut p = params(&layout, false, true);
        let storage = placed(&layout, &p);
        let a = score(&layout, &storage, &Z, 0.1, &mut s);
        let b = score(&layout, &storage, &Z, 0.9, &mut s);
        assert!(a > 0.0 && b > 0.0 && a != b, "{a} {b}");
        let (src, dst) = (layout.target_film_hidden.weight, layout.film_hidden.weight);
        p.copy_within(src..layout.target_film_out.end(), dst);
        let storage = placed(&layout, &p);
        for progress in [0.0, 0.3, 1.0] {
            assert_eq!(score(&layout, &storage, &Z, progress, &mut s), 0.0);
        }
    }
}
