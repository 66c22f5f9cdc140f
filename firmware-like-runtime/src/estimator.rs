//! The auxiliary importance and progress estimator, for policies without auxiliary heads
//! (beyond the paper, which takes both from the policy).
//!
//! Input features, `D = 7 E + 8`, in this order: per entity in spec order its centroid (xyz),
//! extent (max minus min, xyz) and point fraction (accepted points over `OBSERVATION_POINTS`),
//! all computed from the entity's accepted points of the tick (zeros without points); then the
//! end-effector position (xyz), orientation (quaternion xyzw) and gripper. Each feature is
//! normalised as `(x - mean) / std` with the bundle's constants, then an MLP with ReLU hidden
//! layers maps them to `R + 1` sigmoid outputs: the `R` importances in spec order and the
//! progress. The parameter order in a bundle is in [`crate::layout`].

use crate::kernels::{affine, relu, sigmoid};
use crate::layout::{AuxLayout, ENTITY_FEATURES, MAX_AUX_INPUTS};
use crate::limits::{MAX_RELATIONSHIPS, MAX_WIDTH};
use crate::observation::EePose;
use crate::pair::EntitySummary;

/// Buffers of one estimator evaluation.
#[derive(Debug)]
pub struct AuxScratch {
    features: [f32; MAX_AUX_INPUTS],
    a: [f32; MAX_WIDTH],
    b: [f32; MAX_WIDTH],
}

impl AuxScratch {
    /// Zeroed buffers.
    pub const fn new() -> Self {
        AuxScratch {
            features: [0.0; MAX_AUX_INPUTS],
            a: [0.0; MAX_WIDTH],
            b: [0.0; MAX_WIDTH],
        }
    }
}

impl Default for AuxScratch {
    fn default() -> Self {
        AuxScratch::new()
    }
}

/// Estimator outputs: importances then progress, in `(0, 1)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimate {
    /// Importance per relationship (first `R` used).
    pub importance: [f32; MAX_RELATIONSHIPS],
    /// Task progress.
    pub progress: f32,
}

/// Writes the `D` raw (unnormalised) features; returns whether the robot state had a
/// non-finite value (replaced by 0).
pub fn features(
    entities: &[EntitySummary],
    observation_points: usize,
    ee: &EePose,
    gripper: f32,
    out: &mut [f32],
) -> bool {
    for (e, summary) in entities.iter().enumerate() {
        let f = &mut out[e * ENTITY_FEATURES..(e + 1) * ENTITY_FEATURES];
        f[..3].copy_from_slice(&summary.centroid);
        f[3..6].copy_from_slice(&summary.extent);
        f[6] = summary.count as f32 / observation_points as f32;
    }
    let state = &mut out[entities.len() * ENTITY_FEATURES..][..8];
    state[..3].copy_from_slice(&ee.position);
    state[3..7].copy_from_slice(&ee.orientation);
    state[7] = gripper;
    let mut rejected = false;
    for v in state.iter_mut() {
        if !v.is_finite() {
            *v = 0.0;
            rejected = true;
        }
    }
    rejected
}

/// Runs the estimator (engine storage layout `w`) on `entities` and the robot state; returns
/// the estimate and whether the robot state had a non-finite value.
pub fn estimate(
    layout: &AuxLayout,
    w: &[f32],
    entities: &[EntitySummary],
    observation_points: usize,
    ee: &EePose,
    gripper: f32,
    s: &mut AuxScratch,
) -> (Estimate, bool) {
    let d = layout.inputs;
    let rejected = features(
        entities,
        observation_points,
        ee,
        gripper,
        &mut s.features[..d],
    );
    for ((x, &mean), &inv_std) in s.features[..d]
        .iter_mut()
        .zip(&w[layout.mean..layout.mean + d])
        .zip(&w[layout.std..layout.std + d])
    {
        *x = (*x - mean) * inv_std;
    }
    let layers = layout.mlp.layers();
    let last = layers.len() - 1;
    let (mut cur, mut next) = (&mut s.a, &mut s.b);
    for (l, layer) in layers.iter().enumerate() {
        let x: &[f32] = if l == 0 {
            &s.features[..d]
        } else {
            &cur[..layer.fan_in]
        };
        let y = &mut next[..layer.fan_out];
        affine(
            x,
            &w[layer.weight..layer.bias],
            &w[layer.bias..layer.end()],
            y,
        );
        for v in y.iter_mut() {
            *v = if l < last { relu(*v) } else { sigmoid(*v) };
        }
        core::mem::swap(&mut cur, &mut next);
    }
    let out = &cur[..layers[last].fan_out];
    let r = out.len() - 1;
    let mut importance = [0.0; MAX_RELATIONSHIPS];
    importance[..r].copy_from_slice(&out[..r]);
    (
        Estimate {
            importance,
            progress: out[r],
        },
        rejected,
    )
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::layout::Widths;
    use crate::plan::Plan;

    #[test]
    fn features_follow_the_documented_order_and_outputs_are_probabilities() {
        let entities = [
            EntitySummary {
                count: 10,
                centroid: [1.0, 2.0, 3.0],
                extent: [0.1, 0.2, 0.3],
            },
            EntitySummary::default(),
        ];
        let ee = EePose {
            position: [0.5, 0.6, 0.7],
            orientation: [0.0, 0.0, f32::NAN, 1.0],
        };
        let mut f = [0.0; 22];
        assert!(features(&entities, 100, &ee, 1.0, &mut f));
        assert_eq!(&f[..7], &[1.0, 2.0, 3.0, 0.1, 0.2, 0.3, 0.1]);
        assert_eq!(&f[7..14], &[0.0; 7]);
        assert_eq!(&f[14..], &[0.5, 0.6, 0.7, 0.0, 0.0, 0.0, 1.0, 1.0]);

        let layout = AuxLayout::new(2, 1, &Widths::new(&[4]).unwrap());
        let mut values = std::vec![0.25; layout.total];
        values[layout.std..layout.std + layout.inputs].fill(2.0);
        let mut storage = std::vec![0.0; layout.total];
        Plan::aux(&layout).place_all(&mut storage, &values).unwrap();
        let mut s = AuxScratch::new();
        let (estimate, rejected) = estimate(&layout, &storage, &entities, 100, &ee, 0.5, &mut s);
        assert!(rejected);
        for v in [estimate.importance[0], estimate.progress] {
            assert!(v > 0.0 && v < 1.0, "{v}");
        }
    }
}
