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
    let mean = g.floats("norm.mean", &[d], &params[layout.mean..layout.mean + d]);
    let inv_std: Vec<f32> = params[layout.std..layout.std + d]
        .iter()
        .map(|&s| 1.0 / s)
        .collect();
    let inv_std = g.floats("norm.inv_std", &[d], &inv_std);
    let centred = g.op("Sub", "norm.centred", &[&features, &mean], &[]);
    let mut h = g.op("Mul", "norm", &[&centred, &inv_std], &[]);
    let layers = layout.mlp.layers();
    let last = layers.len() - 1;
    for (l, layer) in layers.iter().enumerate() {
        let p = format!("mlp.{l}");
        h = g.dense(
            &p,
            &h,
            layer.fan_in,
            layer.fan_out,
            &params[layer.weight..layer.bias],
            Some(&params[layer.bias..layer.end()]),
        );
        if l < last {
            h = g.op("Relu", &format!("{p}.act"), &[&h], &[]);
        } else {
            g.node("Sigmoid", "estimate", &[&h], &[AUX_OUTPUT], &[]);
        }
    }
    g.output(AUX_OUTPUT, &[1, layers[last].fan_out]);
    g.into_model("RAFAIL auxiliary importance and progress estimator")
}
