//! `encoder.onnx`: the DGCNN relationship encoder as an ONNX graph, in the decomposed EdgeConv
//! form the runtime computes (see `firmware_like_runtime::encoder`).
//!
//! Per EdgeConv layer with input `X [P, C]`:
//!
//! ```text
//! keys    = ReduceSumSquare(X, axes=[1], keepdims=0) [P]  -  2 * (X X^T)    [P, P]
//! nbr     = TopK(keys, k, axis=-1, largest=0, sorted=1).indices              [P, k]
//! A       = X (W_a - W_b)^T + b                                              [P, Cout]
//! B       = X W_b^T                                                          [P, Cout]
//! y       = LeakyRelu_0.2(A + ReduceMax(Gather(B, nbr, axis=0), axes=[1]))  [P, Cout]
//! ```
//!
//! The key row `|x_j|^2` broadcasts over the rows `i`, so `keys[i][j] = |x_j|^2 - 2 x_i . x_j`,
//! the runtime's key: the point itself is a candidate and TopK breaks ties by the lower index,
//! as the runtime's selection does. Then the shared layer on the concatenated EdgeConv outputs,
//! max and mean pooling over the points, the latent layer and `z / max(|z|_2, 1e-12)`.
//! `W_a - W_b` is computed here in `f32`, as the runtime's loader does.

use firmware_like_runtime::layout::{EncoderLayout, PAIR_FEATURES};

use crate::graph::{Attr, Graph};
use crate::{ENCODER_INPUT, ENCODER_OUTPUT};

/// The DGCNN's LeakyReLU negative slope (`firmware_like_runtime::kernels::leaky`).
pub(crate) const LEAKY_SLOPE: f32 = 0.2;

/// The smallest norm the latent is divided by (PyTorch's `F.normalize`, the runtime's).
pub(crate) const NORM_EPS: f32 = 1e-12;

/// The encoder model for `points` points, `k` neighbours and bundle-order `weights` (already
/// checked against `layout`).
pub(crate) fn model(layout: &EncoderLayout, points: usize, k: usize, weights: &[f32]) -> Vec<u8> {
    let mut g = Graph::new(
        "rafail_encoder",
        "DGCNN relationship encoder: pair cloud [1, P, 5] to L2-normalised latent [1, L]",
    );
    let cloud = g.input(ENCODER_INPUT, &[1, points, PAIR_FEATURES]);
    let axes0 = g.ints("const.axes0", &[1], &[0]);
    let two = g.floats("const.two", &[], &[2.0]);
    let mut x = g.op("Squeeze", "points", &[&cloud, &axes0], &[]);

    let mut edge_outputs = Vec::with_capacity(layout.count);
    for (l, layer) in layout.edge_layers().iter().enumerate() {
        let (c_in, c_out) = (layer.c_in, layer.c_out);
        let w = &weights[layer.weight..layer.bias];
        let bias = &weights[layer.bias..layer.bias + c_out];
        // W = [W_a | W_b], rows of 2 c_in.
        let mut a_weight = Vec::with_capacity(c_out * c_in);
        let mut b_weight = Vec::with_capacity(c_out * c_in);
        for row in w.chunks_exact(2 * c_in) {
            let (wa, wb) = row.split_at(c_in);
            a_weight.extend(wa.iter().zip(wb).map(|(&a, &b)| a - b));
            b_weight.extend_from_slice(wb);
        }
        let p = format!("edge{l}");

        // kNN keys and neighbour indices.
        let norms = g.op(
            "ReduceSumSquare",
            &format!("{p}.norms"),
            &[&x],
            &[("axes", Attr::Ints(vec![1])), ("keepdims", Attr::Int(0))],
        );
        let xt = g.op(
            "Transpose",
            &format!("{p}.xt"),
            &[&x],
            &[("perm", Attr::Ints(vec![1, 0]))],
        );
        let dots = g.op("MatMul", &format!("{p}.dots"), &[&x, &xt], &[]);
        let dots2 = g.op("Mul", &format!("{p}.dots2"), &[&dots, &two], &[]);
        let keys = g.op("Sub", &format!("{p}.keys"), &[&norms, &dots2], &[]);
        let kk = g.ints(&format!("{p}.k"), &[1], &[k as i64]);
        let nbr = format!("{p}.knn_indices");
        g.node(
            "TopK",
            &format!("{p}.knn"),
            &[&keys, &kk],
            &[&format!("{p}.knn_keys"), &nbr],
            &[
                ("axis", Attr::Int(-1)),
                ("largest", Attr::Int(0)),
                ("sorted", Attr::Int(1)),
            ],
        );

        // A = X (W_a - W_b)^T + b, B = X W_b^T.
        let aw = g.floats(&format!("{p}.a_weight"), &[c_out, c_in], &a_weight);
        let ab = g.floats(&format!("{p}.bias"), &[c_out], bias);
        let a = g.op(
            "Gemm",
            &format!("{p}.a"),
            &[&x, &aw, &ab],
            &[("transB", Attr::Int(1))],
        );
        let bw = g.floats(&format!("{p}.b_weight"), &[c_out, c_in], &b_weight);
        let b = g.op(
            "Gemm",
            &format!("{p}.b"),
            &[&x, &bw],
            &[("transB", Attr::Int(1))],
        );

        // y = act(A + max_j B_j).
        let gathered = g.op(
            "Gather",
            &format!("{p}.gather"),
            &[&b, &nbr],
            &[("axis", Attr::Int(0))],
        );
        let max = g.op(
            "ReduceMax",
            &format!("{p}.max"),
            &[&gathered],
            &[("axes", Attr::Ints(vec![1])), ("keepdims", Attr::Int(0))],
        );
        let pre = g.op("Add", &format!("{p}.pre"), &[&a, &max], &[]);
        x = g.op(
            "LeakyRelu",
            &format!("{p}.out"),
            &[&pre],
            &[("alpha", Attr::Float(LEAKY_SLOPE))],
        );
        edge_outputs.push(x.clone());
    }

    let edge_refs: Vec<&str> = edge_outputs.iter().map(String::as_str).collect();
    let concat = g.op(
        "Concat",
        "edge_concat",
        &edge_refs,
        &[("axis", Attr::Int(1))],
    );
    let h = g.dense("shared", &concat, layout.shared, weights);
    let h = g.op(
        "LeakyRelu",
        "shared.act",
        &[&h],
        &[("alpha", Attr::Float(LEAKY_SLOPE))],
    );
    let pool_attrs = [("axes", Attr::Ints(vec![0])), ("keepdims", Attr::Int(1))];
    let max = g.op("ReduceMax", "pool.max", &[&h], &pool_attrs);
    let mean = g.op("ReduceMean", "pool.mean", &[&h], &pool_attrs);
    let pooled = g.op("Concat", "pool", &[&max, &mean], &[("axis", Attr::Int(1))]);

    // Not "latent": that is the graph output's name.
    let z = g.dense("latent_layer", &pooled, layout.latent, weights);
    let norm2 = g.op(
        "ReduceSumSquare",
        "normalize.norm2",
        &[&z],
        &[("axes", Attr::Ints(vec![1])), ("keepdims", Attr::Int(1))],
    );
    let norm = g.op("Sqrt", "normalize.norm", &[&norm2], &[]);
    let eps = g.floats("const.eps", &[], &[NORM_EPS]);
    let denom = g.op("Max", "normalize.denom", &[&norm, &eps], &[]);
    g.node("Div", "normalize", &[&z, &denom], &[ENCODER_OUTPUT], &[]);
    g.output(ENCODER_OUTPUT, &[1, layout.latent.fan_out]);
    g.into_model("RAFAIL relationship encoder (DGCNN, BatchNorm folded)")
}
