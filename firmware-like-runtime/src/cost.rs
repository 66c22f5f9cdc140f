//! The work one tick costs, from the task's budget alone: floating-point operations of the
//! encoder, the RND scorers and the auxiliary estimator, the bytes of the weights, and the
//! sustained throughput a machine needs to meet the deadline. Machine-independent: `rafail tasks`
//! prints it, `rafail bench` divides it by measured tick times.
//!
//! # What is counted
//! Every multiply-add of the matrix products is 2 operations (fused or not), every maximum of
//! the neighbour gather and of the pooling 1, every element of a bias, activation or
//! normalisation pass 1 per operation it applies. The k-smallest selection is compares and
//! moves, not arithmetic: it is not counted, although it takes real time (the bench's measured
//! throughput includes it). The worst tick is the one where every relationship is observed and
//! the policy supplies neither importance nor progress, so the estimator runs too.

use crate::layout::{PAIR_FEATURES, aux_inputs, sum};
use crate::tables::{Budget, TaskTable};

/// The sizes a tick's cost depends on: a compiled task's ([`CostShape::of_task`]), or a spec's
/// before it is compiled (the build's budget check).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CostShape<'a> {
    /// Points sampled per entity (a pair cloud holds twice as many).
    pub points_per_entity: usize,
    /// Neighbours in the kNN graph.
    pub knn_k: usize,
    /// EdgeConv output widths.
    pub encoder_widths: &'a [usize],
    /// Shared layer width.
    pub shared_width: usize,
    /// Latent size.
    pub latent_dim: usize,
    /// RND hidden widths.
    pub rnd_widths: &'a [usize],
    /// RND output size.
    pub rnd_output_dim: usize,
    /// FiLM hidden width.
    pub film_width: usize,
    /// Estimator hidden widths.
    pub aux_widths: &'a [usize],
    /// Entities of the task.
    pub entities: usize,
    /// Relationships of the task.
    pub relationships: usize,
}

impl CostShape<'static> {
    /// The shape of a compiled task.
    pub fn of_task(task: &TaskTable) -> CostShape<'static> {
        let b: &Budget = &task.budget;
        CostShape {
            points_per_entity: b.points_per_entity,
            knn_k: b.knn_k,
            encoder_widths: b.encoder_widths,
            shared_width: b.shared_width,
            latent_dim: b.latent_dim,
            rnd_widths: b.rnd_widths,
            rnd_output_dim: b.rnd_output_dim,
            film_width: b.film_width,
            aux_widths: b.aux_widths,
            entities: task.entities.len(),
            relationships: task.relationships.len(),
        }
    }
}

/// Floating-point operations of one tick's parts (see the module docs for what counts).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TickCost {
    /// The DGCNN encoder on one pair cloud.
    pub encoder_per_pair: u64,
    /// One relationship's FiLM-RND score (FiLM, target, predictor, distance).
    pub rnd_per_relationship: u64,
    /// The auxiliary estimator (runs when the policy lacks importance or progress).
    pub estimator: u64,
    /// Relationships of the task (each is encoded and scored when observed).
    pub relationships: u64,
}

impl TickCost {
    /// The cost of `task`'s ticks.
    pub fn of(task: &TaskTable) -> TickCost {
        TickCost::of_shape(&CostShape::of_task(task))
    }

    /// The cost of ticks of a task of this shape.
    pub fn of_shape(shape: &CostShape<'_>) -> TickCost {
        TickCost {
            encoder_per_pair: encoder_flop(shape),
            rnd_per_relationship: rnd_flop(shape),
            estimator: estimator_flop(shape),
            relationships: shape.relationships as u64,
        }
    }

    /// The worst tick: every relationship observed, the estimator run.
    pub const fn worst_tick(&self) -> u64 {
        self.relationships * (self.encoder_per_pair + self.rnd_per_relationship) + self.estimator
    }

    /// Sustained operations per second the worst tick needs to finish within `deadline_ns`.
    pub fn required_per_second(&self, deadline_ns: u64) -> f64 {
        self.worst_tick() as f64 * 1e9 / deadline_ns.max(1) as f64
    }
}

/// Bytes of every weight a loaded detector holds (`f32` encoder, one RND per relationship, the
/// estimator): what a bundle carries and the engine stores.
pub fn weight_bytes(task: &TaskTable) -> u64 {
    let b = &task.budget;
    let encoder = crate::layout::encoder_params(b.encoder_widths, b.shared_width, b.latent_dim);
    let rnd = crate::layout::rnd_params(b.latent_dim, b.rnd_widths, b.rnd_output_dim, b.film_width);
    let aux =
        crate::layout::aux_params(task.entities.len(), task.relationships.len(), b.aux_widths);
    let params = encoder + task.relationships.len() * rnd + aux;
    (params * core::mem::size_of::<f32>()) as u64
}

/// Operations of a dense layer `fan_in -> fan_out` on `rows` rows, bias included.
const fn dense(rows: usize, fan_in: usize, fan_out: usize) -> u64 {
    (rows * fan_out * (2 * fan_in + 1)) as u64
}

/// Operations of an MLP `input -> hidden.. -> output` on one row, an activation per hidden unit.
fn mlp(input: usize, hidden: &[usize], output: usize) -> u64 {
    let mut total = 0;
    let mut fan_in = input;
    for &h in hidden {
        total += dense(1, fan_in, h) + h as u64;
        fan_in = h;
    }
    total + dense(1, fan_in, output)
}

/// The encoder on one pair cloud of `2 points_per_entity` points (also the benches' floor:
/// these operations at the measured matrix-product throughput).
pub fn encoder_flop(b: &CostShape<'_>) -> u64 {
    let n = 2 * b.points_per_entity;
    let mut total = 0_u64;
    let mut c_in = PAIR_FEATURES;
    for &c_out in b.encoder_widths {
        let norms = 2 * n * c_in;
        let keys = n * n * (2 * c_in + 2); // x_i . x_j, then |x_j|^2 - 2 dot
        let projections = 2 * dense(n, c_in, c_out) as usize; // A (with bias) and B
        let gather = n * b.knn_k * c_out + 2 * n * c_out; // max over k, + A_i, activation
        total += (norms + keys + projections + gather) as u64;
        c_in = c_out;
    }
    let shared = dense(n, sum(b.encoder_widths), b.shared_width) + (n * b.shared_width) as u64;
    let pooling = (2 * n * b.shared_width) as u64;
    let latent = dense(1, 2 * b.shared_width, b.latent_dim) + 3 * b.latent_dim as u64;
    total + shared + pooling + latent
}

/// One relationship's RND score at one progress value.
fn rnd_flop(b: &CostShape<'_>) -> u64 {
    let hidden = sum(b.rnd_widths) as u64;
    let normalise = 2 * b.latent_dim as u64;
    let film = mlp(1, &[b.film_width], 2 * hidden as usize);
    let target = mlp(b.latent_dim, b.rnd_widths, b.rnd_output_dim);
    let modulation = 2 * hidden; // gamma * h + beta on one network's hidden units
    let distance = 3 * b.rnd_output_dim as u64;
    // Target and predictor are both FiLM-modulated.
    normalise + 2 * (film + target + modulation) + distance
}

/// The estimator: normalised entity and state features through its MLP.
fn estimator_flop(b: &CostShape<'_>) -> u64 {
    let inputs = aux_inputs(b.entities);
    2 * inputs as u64 + mlp(inputs, b.aux_widths, b.relationships + 1) + b.relationships as u64 + 1
}

#[cfg(test)]
mod tests {
    use super::*;

    fn budget(points_per_entity: usize, widths: &'static [usize]) -> CostShape<'static> {
        CostShape {
            points_per_entity,
            knn_k: 16,
            encoder_widths: widths,
            shared_width: 256,
            latent_dim: 64,
            rnd_widths: &[128, 128],
            rnd_output_dim: 64,
            film_width: 32,
            aux_widths: &[64],
            entities: 3,
            relationships: 3,
        }
    }

    #[test]
    fn encoder_count_matches_a_hand_derivation_at_the_shipped_budget() {
        // 256 points, 5 -> 64 -> 64 -> 128, k 16, shared 256, latent 64, term by term.
        let n = 256_u64;
        let layer = |c_in: u64, c_out: u64| {
            2 * n * c_in
                + n * n * (2 * c_in + 2)
                + 2 * n * c_out * (2 * c_in + 1)
                + n * 16 * c_out
                + 2 * n * c_out
        };
        let edge = layer(5, 64) + layer(64, 64) + layer(64, 128);
        let shared = n * 256 * (2 * 256 + 1) + n * 256;
        let tail = 2 * n * 256 + 64 * (2 * 512 + 1) + 3 * 64;
        let expected = edge + shared + tail;
        assert_eq!(encoder_flop(&budget(128, &[64, 64, 128])), expected);
        // The two products that dominate: the kNN keys and the shared layer, about 66 MFLOP.
        assert!((60_000_000..72_000_000).contains(&expected), "{expected}");
    }

    #[test]
    fn encoder_count_grows_quadratically_in_points_through_the_knn() {
        let small = encoder_flop(&budget(64, &[64, 64, 128]));
        let large = encoder_flop(&budget(128, &[64, 64, 128]));
        // Twice the points: linear parts double, the kNN keys quadruple.
        assert!(large > 2 * small && large < 4 * small, "{small} -> {large}");
    }

    #[test]
    fn rnd_count_is_two_film_modulated_mlps() {
        let b = budget(128, &[64, 64, 128]);
        let target = 128 * 129 + 128 + 128 * 257 + 128 + 64 * 257;
        let film = 32 * 3 + 32 + 512 * 65;
        assert_eq!(rnd_flop(&b), 128 + 2 * (film + target + 512) + 192);
    }
}
