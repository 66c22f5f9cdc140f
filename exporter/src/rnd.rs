//! `rnd_<relationship>.onnx`: one relationship's FiLM-conditioned RND scorer, the math of
//! `firmware_like_runtime::rnd`:
//!
//! ```text
//! u      = (latent - mean) * inv_std                 inv_std = 1 / std, in f32 here
//! t      = target(u)                                 ReLU hidden, linear output
//! film   = W2 ReLU(W1 progress + b1) + b2            [1, 2H]: per hidden layer gamma, beta
//! h_l    = ReLU(gamma_l * (W_l h_{l-1} + c_l) + beta_l)
//! q      = W_out h_n + c_out
//! score  = ReduceMean((t - q)^2, axes=[1], keepdims=0)   [1]
//! ```
//!
//! `gamma_l` and `beta_l` are `Slice`s of the FiLM output at the runtime's offsets.

use firmware_like_runtime::layout::{Mlp, RndLayout};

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
    let mean = g.floats("norm.mean", &[n], &params[layout.mean..layout.mean + n]);
    let inv_std: Vec<f32> = params[layout.std..layout.std + n]
        .iter()
        .map(|&s| 1.0 / s)
        .collect();
    let inv_std = g.floats("norm.inv_std", &[n], &inv_std);
    let centred = g.op("Sub", "norm.centred", &[&latent, &mean], &[]);
    let u = g.op("Mul", "norm", &[&centred, &inv_std], &[]);

    // Target.
    let t = mlp(&mut g, "target", &layout.target, params, &u, None);

    // FiLM parameters from progress.
    let fh = layout.film_hidden;
    let film = g.dense(
        "film.hidden",
        &progress,
        fh.fan_in,
        fh.fan_out,
        &params[fh.weight..fh.bias],
        Some(&params[fh.bias..fh.end()]),
    );
    let film = g.op("Relu", "film.hidden.act", &[&film], &[]);
    let fo = layout.film_out;
    let film = g.dense(
        "film.out",
        &film,
        fo.fan_in,
        fo.fan_out,
        &params[fo.weight..fo.bias],
        Some(&params[fo.bias..fo.end()]),
    );

    // Predictor and score.
    let q = mlp(
        &mut g,
        "predictor",
        &layout.predictor,
        params,
        &u,
        Some(&film),
    );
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

/// The MLP `prefix` on `x`: hidden layers ReLU, FiLM-modulated when `film` names the FiLM
/// output (gamma then beta per hidden layer); the output layer linear.
fn mlp(
    g: &mut Graph,
    prefix: &str,
    mlp: &Mlp,
    params: &[f32],
    x: &str,
    film: Option<&str>,
) -> String {
    let layers = mlp.layers();
    let last = layers.len() - 1;
    let mut h = x.to_string();
    let mut film_at = 0;
    for (l, layer) in layers.iter().enumerate() {
        let p = format!("{prefix}.{l}");
        h = g.dense(
            &p,
            &h,
            layer.fan_in,
            layer.fan_out,
            &params[layer.weight..layer.bias],
            Some(&params[layer.bias..layer.end()]),
        );
        if l == last {
            break;
        }
        if let Some(film) = film {
            let w = layer.fan_out;
            let gamma = slice(g, &format!("{p}.gamma"), film, film_at, film_at + w);
            let beta = slice(g, &format!("{p}.beta"), film, film_at + w, film_at + 2 * w);
            film_at += 2 * w;
            let scaled = g.op("Mul", &format!("{p}.scaled"), &[&gamma, &h], &[]);
            h = g.op("Add", &format!("{p}.shifted"), &[&scaled, &beta], &[]);
        }
        h = g.op("Relu", &format!("{p}.act"), &[&h], &[]);
    }
    h
}

/// Columns `start..end` of the `[1, 2H]` value `x`.
fn slice(g: &mut Graph, name: &str, x: &str, start: usize, end: usize) -> String {
    let starts = g.ints(&format!("{name}.starts"), &[1], &[start as i64]);
    let ends = g.ints(&format!("{name}.ends"), &[1], &[end as i64]);
    let axes = g.ints(&format!("{name}.axes"), &[1], &[1]);
    g.op("Slice", name, &[x, &starts, &ends, &axes], &[])
}
