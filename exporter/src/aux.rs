//! `aux.onnx`: the auxiliary importance and progress estimator, the math of
//! `firmware_like_runtime::estimator::estimate` after its feature extraction:
//!
//! ```text
//! x        = (features - mean) * inv_std          inv_std = 1 / std, in f32 here; no clamping
//! estimate = Sigmoid(MLP(x))                      ReLU hidden layers   [1, R + 1]
//! ```
//!
//! The input is the raw `D = 7 E + 8` features `estimator::features` writes (non-finite robot
//! state already replaced by 0 there); the outputs are the `R` importances in spec order, then
//! the progress.

use firmware_like_runtime::layout::AuxLayout;

use crate::graph::Graph;
use crate::{AUX_INPUT, AUX_OUTPUT};

/// The estimator model from bundle-order `params` (already checked against `layout`).
pub(crate) fn model(layout: &AuxLayout, params: &[f32]) -> Vec<u8> {
    let d = layout.inputs;
    let mut g = Graph::new(
        "rafail_aux",
        "Auxiliary estimator: raw features [1, D] to importances and progress [1, R + 1]",
    );
    let features = g.input(AUX_INPUT, &[1, d]);
    let normalised = g.normalise(
        &features,
        &params[layout.mean..layout.mean + d],
        &params[layout.std..layout.std + d],
    );
    let logits = g.mlp("mlp", &layout.mlp, params, &normalised, None);
    g.node("Sigmoid", "estimate", &[&logits], &[AUX_OUTPUT], &[]);
    let outputs = layout.mlp.layers().last().map_or(0, |l| l.fan_out);
    g.output(AUX_OUTPUT, &[1, outputs]);
    g.into_model("RAFAIL auxiliary importance and progress estimator")
}
