//! `rnd_<relationship>.onnx`: one relationship's FiLM-conditioned RND scorer, the math of
//! `firmware_like_runtime::rnd`:
//!
//! ```text
//! u      = (latent - mean) * inv_std                 inv_std = 1 / std, in f32 here
//! film   = W2 ReLU(W1 progress + b1) + b2            [1, 2H]: per hidden layer gamma, beta;
//!                                                    one FiLM for the target, one for the
//!                                                    predictor
//! h_l    = ReLU(gamma_l * (W_l h_{l-1} + c_l) + beta_l)
//! t      = W_out h_n + c_out                         target (its FiLM), linear output
//! q      = W_out h_n + c_out                         predictor (its FiLM)
//! score  = ReduceMean((t - q)^2, axes=[1], keepdims=0)   [1]
//! ```
//!
//! `gamma_l` and `beta_l` are `Slice`s of the FiLM output at the runtime's offsets.

use firmware_like_runtime::layout::{Dense, RndLayout};

use crate::graph::{Attr, Graph};
use crate::{RND_LATENT_INPUT, RND_OUTPUT, RND_PROGRESS_INPUT};

/// The RND model of relationship `name` from its bundle-order `params` (already checked
/// against `layout`: finite, standard deviations positive).
pub(crate) fn model(layout: &RndLayout, name: &str, params: &[f32]) -> Vec<u8> {
    let n = layout.latent;
    let mut g = Graph::new(
        "rafail_rnd",
        &format!(
            "FiLM-RND scorer of relationship `{name}`: latent [1, L], progress [1, 1] to score [1]"
        ),
    );
    let latent = g.input(RND_LATENT_INPUT, &[1, n]);
    let progress = g.input(RND_PROGRESS_INPUT, &[1, 1]);

    // Normalisation, with the reciprocal the runtime's loader stores.
    let u = g.normalise(
        &latent,
        &params[layout.mean..layout.mean + n],
        &params[layout.std..layout.std + n],
    );

    // Target, modulated by its frozen FiLM.
    let target_film = film(
        &mut g,
        "target_film",
        &progress,
        [layout.target_film_hidden, layout.target_film_out],
        params,
    );
    let t = g.mlp("target", &layout.target, params, &u, Some(&target_film));

    // The predictor's FiLM parameters from progress.
    let film = film(
        &mut g,
        "film",
        &progress,
        [layout.film_hidden, layout.film_out],
        params,
    );

    // Predictor and score.
    let q = g.mlp("predictor", &layout.predictor, params, &u, Some(&film));
    let d = g.op("Sub", "score.diff", &[&t, &q], &[]);
    let d2 = g.op("Mul", "score.sq", &[&d, &d], &[]);
    g.node(
        "ReduceMean",
        "score",
        &[&d2],
        &[RND_OUTPUT],
        &[("axes", Attr::Ints(vec![1])), ("keepdims", Attr::Int(0))],
    );
    g.output(RND_OUTPUT, &[1]);
    g.into_model(&format!("RAFAIL FiLM-RND scorer of relationship `{name}`"))
}

/// The FiLM network `hidden -> ReLU -> out` on `progress`, its nodes named `<name>.hidden`,
/// `<name>.hidden.act` and `<name>.out`.
fn film(g: &mut Graph, name: &str, progress: &str, layers: [Dense; 2], params: &[f32]) -> String {
    let [hidden, out] = layers;
    let h = g.dense(&format!("{name}.hidden"), progress, hidden, params);
    let h = g.op("Relu", &format!("{name}.hidden.act"), &[&h], &[]);
    g.dense(&format!("{name}.out"), &h, out, params)
}
