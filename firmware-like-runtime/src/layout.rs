//! Parameter layouts: how many `f32` each network has and where each tensor lives.
//!
//! One layout serves two arrangements of the same numbers:
//!
//! - **bundle order** (what a model bundle stores, the training framework's convention): the
//!   tensors one after the other in the order listed below, each dense weight row-major as
//!   `[out][in]` (PyTorch's `Linear.weight`), then its bias `[out]`;
//! - **engine storage**: the same tensors at the same offsets, but every weight transposed to
//!   `[in][out]` so the kernels stream contiguous output rows (`y += x[c] * W[c][..]`), and the
//!   EdgeConv weights decomposed (see [`crate::encoder`]). Standard deviations are stored as
//!   their reciprocals.
//!
//! The counts are `const fn`s so the generated per-task modules can size the engine's storage
//! with them (`ENCODER_PARAMS`, `RND_PARAMS`, `AUX_PARAMS`).
//!
//! # Encoder (shared by all relationships)
//! For each EdgeConv layer `l` with input width `c_in` (5 for the first layer: xyz + one-hot,
//! then the previous layer's width) and output width `c_out`: weight `[c_out][2 c_in]` acting on
//! the edge feature `[x_i, x_j - x_i]`, BatchNorm folded in, then bias `[c_out]`. Then the shared
//! layer: weight `[shared][concat]` (concat = sum of EdgeConv widths), bias `[shared]`, BatchNorm
//! folded. Then the latent layer: weight `[latent][2 shared]` over `[max-pool, mean-pool]`, bias
//! `[latent]`.
//!
//! # RND of one relationship
//! Latent normalisation `mean[latent]`, `std[latent]`; the target MLP
//! `latent -> rnd_widths.. -> rnd_output`; the predictor MLP of the same shape; the predictor's
//! FiLM network `1 -> film_width -> 2 H` (H = sum of `rnd_widths`) whose output is, per hidden
//! layer `l` in order, `gamma_l[h_l]` then `beta_l[h_l]`; then the target's FiLM network of the
//! same shape (frozen and random like the target; bundle format 3). Each MLP layer is weight
//! then bias.
//!
//! # Auxiliary estimator
//! Feature normalisation `mean[D]`, `std[D]` with `D = 7 E + 8` (see [`crate::estimator`]),
//! then the MLP `D -> aux_widths.. -> R + 1`.

use crate::limits;

/// Features per pair-cloud point: xyz centred on the pair centroid, then the one-hot of
/// entity a / entity b.
pub const PAIR_FEATURES: usize = 5;
/// Summary features per entity for the auxiliary estimator: centroid xyz, extent xyz, point
/// fraction.
pub const ENTITY_FEATURES: usize = 7;
/// Robot-state features for the auxiliary estimator: end-effector xyz, quaternion xyzw, gripper.
pub const STATE_FEATURES: usize = 8;
/// Most auxiliary-estimator inputs of any task.
pub const MAX_AUX_INPUTS: usize = aux_inputs(limits::MAX_ENTITIES);
/// Most FiLM outputs of any task (gamma and beta for every RND hidden layer).
pub const MAX_FILM_OUTPUTS: usize = 2 * limits::MAX_MLP_LAYERS * limits::MAX_WIDTH;

/// Sum of `xs`.
pub const fn sum(xs: &[usize]) -> usize {
    let mut total = 0;
    let mut i = 0;
    while i < xs.len() {
        total += xs[i];
        i += 1;
    }
    total
}

/// Largest of `xs` (0 when empty).
pub const fn max(xs: &[usize]) -> usize {
    let mut best = 0;
    let mut i = 0;
    while i < xs.len() {
        if xs[i] > best {
            best = xs[i];
        }
        i += 1;
    }
    best
}

/// Parameters of an MLP `input -> hidden.. -> output` (weights and biases).
pub const fn mlp_params(input: usize, hidden: &[usize], output: usize) -> usize {
    let mut total = 0;
    let mut fan_in = input;
    let mut i = 0;
    while i < hidden.len() {
        total += fan_in * hidden[i] + hidden[i];
        fan_in = hidden[i];
        i += 1;
    }
    total + fan_in * output + output
}

/// Parameters of the DGCNN encoder.
pub const fn encoder_params(widths: &[usize], shared: usize, latent: usize) -> usize {
    let mut total = 0;
    let mut c_in = PAIR_FEATURES;
    let mut i = 0;
    while i < widths.len() {
        total += 2 * c_in * widths[i] + widths[i];
        c_in = widths[i];
        i += 1;
    }
    total + sum(widths) * shared + shared + 2 * shared * latent + latent
}

/// Parameters of one FiLM network of an RND (the predictor's or the target's).
pub const fn film_params(film: usize, rnd_widths: &[usize]) -> usize {
    let outputs = 2 * sum(rnd_widths);
    film + film + film * outputs + outputs
}

/// Parameters (normalisation included) of one relationship's RND.
pub const fn rnd_params(latent: usize, widths: &[usize], output: usize, film: usize) -> usize {
    2 * latent + 2 * mlp_params(latent, widths, output) + 2 * film_params(film, widths)
}

/// Inputs of the auxiliary estimator for a task with `entities` entities.
pub const fn aux_inputs(entities: usize) -> usize {
    ENTITY_FEATURES * entities + STATE_FEATURES
}

/// Parameters (normalisation included) of the auxiliary estimator.
pub const fn aux_params(entities: usize, relationships: usize, widths: &[usize]) -> usize {
    let inputs = aux_inputs(entities);
    2 * inputs + mlp_params(inputs, widths, relationships + 1)
}

/// Up to [`limits::MAX_MLP_LAYERS`] layer widths, `Copy` and without references (the engine's
/// storage must be valid when all-zero, see [`crate::engine`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Widths {
    count: usize,
    widths: [usize; limits::MAX_MLP_LAYERS],
}

impl Widths {
    /// The widths of `xs`, or `None` when there are more than [`limits::MAX_MLP_LAYERS`].
    pub const fn new(xs: &[usize]) -> Option<Widths> {
        if xs.len() > limits::MAX_MLP_LAYERS {
            return None;
        }
        let mut widths = [0; limits::MAX_MLP_LAYERS];
        let mut i = 0;
        while i < xs.len() {
            widths[i] = xs[i];
            i += 1;
        }
        Some(Widths {
            count: xs.len(),
            widths,
        })
    }

    /// The widths as a slice.
    pub fn as_slice(&self) -> &[usize] {
        &self.widths[..self.count]
    }
}

/// One dense layer in a parameter block: offsets of its weight and bias.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Dense {
    /// Input width.
    pub fan_in: usize,
    /// Output width.
    pub fan_out: usize,
    /// Offset of the weight (`fan_in * fan_out` values).
    pub weight: usize,
    /// Offset of the bias (`fan_out` values).
    pub bias: usize,
}

impl Dense {
    const fn at(offset: usize, fan_in: usize, fan_out: usize) -> Dense {
        Dense {
            fan_in,
            fan_out,
            weight: offset,
            bias: offset + fan_in * fan_out,
        }
    }

    /// Offset just past the bias.
    pub const fn end(&self) -> usize {
        self.bias + self.fan_out
    }
}

/// Most layers of an MLP: every hidden layer plus the output layer.
pub const MAX_MLP_DENSE: usize = limits::MAX_MLP_LAYERS + 1;

/// An MLP `input -> hidden.. -> output` in a parameter block.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Mlp {
    /// Hidden layers then the output layer; only the first `count` are used.
    pub layers: [Dense; MAX_MLP_DENSE],
    /// Number of layers (hidden + 1).
    pub count: usize,
}

impl Mlp {
    /// The MLP whose first weight starts at `offset`.
    pub const fn new(offset: usize, input: usize, hidden: &Widths, output: usize) -> Mlp {
        let mut layers = [Dense {
            fan_in: 0,
            fan_out: 0,
            weight: 0,
            bias: 0,
        }; MAX_MLP_DENSE];
        let mut at = offset;
        let mut fan_in = input;
        let mut i = 0;
        while i < hidden.count {
            layers[i] = Dense::at(at, fan_in, hidden.widths[i]);
            at = layers[i].end();
            fan_in = hidden.widths[i];
            i += 1;
        }
        layers[i] = Dense::at(at, fan_in, output);
        Mlp {
            layers,
            count: hidden.count + 1,
        }
    }

    /// The layers in order.
    pub fn layers(&self) -> &[Dense] {
        &self.layers[..self.count]
    }

    /// Offset just past the last bias.
    pub const fn end(&self) -> usize {
        self.layers[self.count - 1].end()
    }
}

/// One EdgeConv layer of the encoder.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EdgeLayer {
    /// Input width.
    pub c_in: usize,
    /// Output width.
    pub c_out: usize,
    /// Offset of the weight (`2 c_in c_out` values).
    pub weight: usize,
    /// Offset of the bias (`c_out` values).
    pub bias: usize,
    /// First column of this layer's output in the concatenated features.
    pub concat_offset: usize,
}

/// Parameter layout of the DGCNN encoder.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EncoderLayout {
    /// EdgeConv layers; only the first `count` are used.
    pub edge: [EdgeLayer; limits::MAX_ENCODER_LAYERS],
    /// Number of EdgeConv layers.
    pub count: usize,
    /// Width of the concatenated EdgeConv outputs.
    pub concat: usize,
    /// Widest EdgeConv layer.
    pub max_width: usize,
    /// The shared 1x1 layer `concat -> shared`.
    pub shared: Dense,
    /// The latent layer `2 shared -> latent`.
    pub latent: Dense,
    /// Total parameters.
    pub total: usize,
}

impl EncoderLayout {
    /// The layout for EdgeConv `widths`, a shared layer of `shared` channels and a latent of
    /// `latent` dimensions. `None` for more than [`limits::MAX_ENCODER_LAYERS`] layers or none.
    pub const fn new(widths: &[usize], shared: usize, latent: usize) -> Option<EncoderLayout> {
        if widths.is_empty() || widths.len() > limits::MAX_ENCODER_LAYERS {
            return None;
        }
        let mut edge = [EdgeLayer {
            c_in: 0,
            c_out: 0,
            weight: 0,
            bias: 0,
            concat_offset: 0,
        }; limits::MAX_ENCODER_LAYERS];
        let mut at = 0;
        let mut c_in = PAIR_FEATURES;
        let mut concat = 0;
        let mut i = 0;
        while i < widths.len() {
            let c_out = widths[i];
            edge[i] = EdgeLayer {
                c_in,
                c_out,
                weight: at,
                bias: at + 2 * c_in * c_out,
                concat_offset: concat,
            };
            at += 2 * c_in * c_out + c_out;
            concat += c_out;
            c_in = c_out;
            i += 1;
        }
        let shared_layer = Dense::at(at, concat, shared);
        let latent_layer = Dense::at(shared_layer.end(), 2 * shared, latent);
        Some(EncoderLayout {
            edge,
            count: widths.len(),
            concat,
            max_width: max(widths),
            shared: shared_layer,
            latent: latent_layer,
            total: latent_layer.end(),
        })
    }

    /// The EdgeConv layers in order.
    pub fn edge_layers(&self) -> &[EdgeLayer] {
        &self.edge[..self.count]
    }
}

/// Parameter layout of one relationship's FiLM-conditioned RND.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RndLayout {
    /// Latent size.
    pub latent: usize,
    /// Offset of the latent mean (`latent` values).
    pub mean: usize,
    /// Offset of the latent standard deviation (`latent` values; reciprocal in storage).
    pub std: usize,
    /// The frozen target network.
    pub target: Mlp,
    /// The trained predictor network (hidden layers FiLM-modulated).
    pub predictor: Mlp,
    /// The predictor's FiLM hidden layer `1 -> film_width`.
    pub film_hidden: Dense,
    /// The predictor's FiLM output layer `film_width -> 2 H`.
    pub film_out: Dense,
    /// The target's FiLM hidden layer `1 -> film_width` (frozen).
    pub target_film_hidden: Dense,
    /// The target's FiLM output layer `film_width -> 2 H` (frozen).
    pub target_film_out: Dense,
    /// Total parameters.
    pub total: usize,
}

impl RndLayout {
    /// The layout for a latent of `latent`, hidden `widths`, `output` outputs and a FiLM network
    /// of `film` hidden channels.
    pub const fn new(latent: usize, widths: &Widths, output: usize, film: usize) -> RndLayout {
        let target = Mlp::new(2 * latent, latent, widths, output);
        let predictor = Mlp::new(target.end(), latent, widths, output);
        let film_hidden = Dense::at(predictor.end(), 1, film);
        let mut hidden = 0;
        let mut i = 0;
        while i < widths.count {
            hidden += widths.widths[i];
            i += 1;
        }
        let film_out = Dense::at(film_hidden.end(), film, 2 * hidden);
        let target_film_hidden = Dense::at(film_out.end(), 1, film);
        let target_film_out = Dense::at(target_film_hidden.end(), film, 2 * hidden);
        RndLayout {
            latent,
            mean: 0,
            std: latent,
            target,
            predictor,
            film_hidden,
            film_out,
            target_film_hidden,
            target_film_out,
            total: target_film_out.end(),
        }
    }
}

/// Parameter layout of the auxiliary estimator.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct AuxLayout {
    /// Number of input features.
    pub inputs: usize,
    /// Offset of the feature mean (`inputs` values).
    pub mean: usize,
    /// Offset of the feature standard deviation (`inputs` values; reciprocal in storage).
    pub std: usize,
    /// The MLP `inputs -> aux_widths.. -> R + 1`.
    pub mlp: Mlp,
    /// Total parameters.
    pub total: usize,
}

impl AuxLayout {
    /// The layout for `entities` entities, `relationships` relationships and hidden `widths`.
    pub const fn new(entities: usize, relationships: usize, widths: &Widths) -> AuxLayout {
        let inputs = aux_inputs(entities);
        let mlp = Mlp::new(2 * inputs, inputs, widths, relationships + 1);
        AuxLayout {
            inputs,
            mean: 0,
            std: inputs,
            mlp,
            total: mlp.end(),
        }
    }
}

/// A compiled capacity (a const parameter of an engine type) that cannot hold what a task or a
/// network needs. Only a mismatched instantiation produces one: the generated per-task type
/// aliases always fit their task.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CapacityError {
    /// The capacity, named as in the generated task module (`POINTS_PER_PAIR`, ...).
    pub what: &'static str,
    /// What the task or network needs.
    pub needed: usize,
    /// What the type provides.
    pub capacity: usize,
}

impl core::fmt::Display for CapacityError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "capacity {} is {} but {} is needed",
            self.what, self.capacity, self.needed
        )
    }
}

/// `Err` unless `capacity` equals `needed` (sizes that define the computation).
pub(crate) const fn exactly(
    what: &'static str,
    needed: usize,
    capacity: usize,
) -> Result<(), CapacityError> {
    if needed == capacity {
        Ok(())
    } else {
        Err(CapacityError {
            what,
            needed,
            capacity,
        })
    }
}

/// `Err` unless `capacity` holds `needed` (buffer sizes).
pub(crate) const fn at_least(
    what: &'static str,
    needed: usize,
    capacity: usize,
) -> Result<(), CapacityError> {
    if needed <= capacity {
        Ok(())
    } else {
        Err(CapacityError {
            what,
            needed,
            capacity,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_agree_with_the_counts() {
        let enc = EncoderLayout::new(&[64, 64, 128], 256, 64).unwrap();
        assert_eq!(enc.total, encoder_params(&[64, 64, 128], 256, 64));
        assert_eq!(enc.concat, 256);
        assert_eq!(enc.edge[1].c_in, 64);
        assert_eq!(enc.edge[2].concat_offset, 128);
        assert_eq!(enc.edge[0].bias, 2 * 5 * 64);
        let widths = Widths::new(&[128, 128]).unwrap();
        let rnd = RndLayout::new(64, &widths, 64, 32);
        assert_eq!(rnd.total, rnd_params(64, &[128, 128], 64, 32));
        assert_eq!(rnd.target.count, 3);
        assert_eq!(rnd.film_out.fan_out, 512);
        assert_eq!(rnd.target_film_hidden.weight, rnd.film_out.end());
        assert_eq!(rnd.target_film_out.fan_out, 512);
        let aux = AuxLayout::new(3, 3, &Widths::new(&[64]).unwrap());
        assert_eq!(aux.inputs, 29);
        assert_eq!(aux.total, aux_params(3, 3, &[64]));
        assert_eq!(aux.mlp.layers()[1].fan_out, 4);
        assert!(EncoderLayout::new(&[], 1, 1).is_none());
        assert!(EncoderLayout::new(&[1; 5], 1, 1).is_none());
    }
}
