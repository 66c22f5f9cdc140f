//! The scene of one tick: points grouped by entity, a fixed sample of each entity, per-entity
//! summaries, and the pair clouds built from them.
//!
//! # Pair cloud of relationship `(a, b)` (METHOD.md 1.1)
//! `P / 2` points of entity `a` then `P / 2` of entity `b`:
//!
//! - **Sampling** (entity with `n >= P / 2` points): the first `P / 2` entries of a fixed-seed
//!   random permutation of the entity's points in observation order, i.e. a partial
//!   Fisher-Yates shuffle driven by [`SplitMix64`] seeded with [`SAMPLE_SEED`] `^ e` for entity
//!   `e`, restarted every tick. A uniformly random subset (no spatial bias, no aliasing with the
//!   camera's raster order), reproducible: the same observation gives the same sample, and so do
//!   the training tools that call this builder.
//! - **Padding** (`n < P / 2`): all `n` points in observation order, repeated cyclically.
//! - An entity with fewer than `min_points_per_entity` points is *unobserved*: its relationships
//!   are not evaluated this tick and cannot fire.
//! - **Features**: xyz minus the centroid of the `P` sampled points (accumulated in `f64`), then
//!   the one-hot `(1, 0)` for `a`, `(0, 1)` for `b`.
//!
//! Sampling happens once per entity per tick, not per relationship: every pair containing an
//! entity sees the same sample of it.
//!
//! # Environment entities: the part near the partner
//! An environment entity (a table top) spans the camera's view, so a uniform sample of it spreads
//! over the whole frame and the pair cloud encodes where the partner stands on it and the
//! sample's noise, not the contact between them. With [`EntitySampling::NearPartner`] the pair
//! takes the `P / 2` points of that entity nearest to the partner's centroid instead (ties by
//! point index; fewer points are repeated in order of distance), so the relationship sees the
//! patch the partner stands on or hovers over, and moving both along the table changes nothing.

use heapless::binary_heap::{BinaryHeap, Max};

use crate::layout::PAIR_FEATURES;
use crate::limits::BACKGROUND_ENTITY;
use crate::observation::ObservedPoint;
use crate::prng::SplitMix64;
use crate::report::InputReport;
use crate::tables::{RelationshipInfo, TaskTable};

/// Seed of the per-entity sampling permutation (entity `e` uses `SAMPLE_SEED ^ e`).
pub const SAMPLE_SEED: u64 = 0x5241_4641_494c_0001;

/// Which points of an entity a pair cloud takes (see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum EntitySampling {
    /// The entity's fixed-seed sample, the same in every pair.
    #[default]
    Sample,
    /// The `P / 2` points of the entity nearest to the partner entity's centroid.
    NearPartner,
}

/// Summary of one entity's accepted points, the auxiliary estimator's input.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EntitySummary {
    /// Accepted points of the entity.
    pub count: u32,
    /// Mean position (zero without points).
    pub centroid: [f32; 3],
    /// Extent per axis, max minus min (zero without points).
    pub extent: [f32; 3],
}

/// Points of one tick grouped by entity and sampled, for `E` entities, `N` observation points
/// and pair clouds of `P` points. Integers and floats only (valid when all-zero).
#[derive(Debug)]
pub struct Scene<const N: usize, const E: usize, const P: usize> {
    /// Indices of the accepted points, grouped by entity, observation order within a group.
    order: [u16; N],
    start: [u32; E],
    count: [u32; E],
    /// Per entity, the `P / 2` sampled point indices.
    samples: [[u16; P]; E],
    summary: [EntitySummary; E],
    /// Positions of the tick's points (copied so that sampling does not hold the observation).
    xyz: [[f32; 3]; N],
    min_points: u32,
}

impl<const N: usize, const E: usize, const P: usize> Default for Scene<N, E, P> {
    fn default() -> Self {
        Scene::new()
    }
}

impl<const N: usize, const E: usize, const P: usize> Scene<N, E, P> {
    /// An empty scene (what training and tools use to build exactly the runtime's pair clouds).
    pub const fn new() -> Self {
        Scene {
            order: [0; N],
            start: [0; E],
            count: [0; E],
            samples: [[0; P]; E],
            summary: [EntitySummary {
                count: 0,
                centroid: [0.0; 3],
                extent: [0.0; 3],
            }; E],
            xyz: [[0.0; 3]; N],
            min_points: 0,
        }
    }

    /// Groups, validates, summarises and samples the points of one tick (at most `N` are read);
    /// counts what was dropped in `input`. `min_points` is the task's `min_points_per_entity`.
    pub fn ingest(&mut self, points: &[ObservedPoint], min_points: usize, input: &mut InputReport) {
        let n = points.len().min(N);
        self.min_points = min_points as u32;
        self.count = [0; E];
        input.points = n as u32;
        // Pass 1: classify and count per entity.
        for (i, point) in points[..n].iter().enumerate() {
            self.xyz[i] = point.xyz;
            let entity = usize::from(point.entity);
            if point.entity == BACKGROUND_ENTITY {
                input.background += 1;
            } else if entity >= E {
                input.unknown_entity += 1;
            } else if !point.xyz.iter().all(|v| v.is_finite()) {
                input.non_finite += 1;
            } else {
                self.count[entity] += 1;
            }
        }
        // Pass 2: group by entity (a stable counting sort).
        let mut at = 0;
        for (start, &count) in self.start.iter_mut().zip(&self.count) {
            *start = at;
            at += count;
        }
        let mut cursor = self.start;
        input.accepted = at;
        for (i, point) in points[..n].iter().enumerate() {
            let entity = usize::from(point.entity);
            if entity < E && point.xyz.iter().all(|v| v.is_finite()) {
                self.order[cursor[entity] as usize] = i as u16;
                cursor[entity] += 1;
            }
        }
        for e in 0..E {
            self.summary[e] = self.summarise(e);
            if !self.observed(e) {
                input.unobserved_entities |= 1 << e;
            }
            self.sample(e);
        }
    }

    /// Whether entity `e` had at least `min_points` points this tick.
    pub fn observed(&self, e: usize) -> bool {
        self.count[e] >= self.min_points.max(1)
    }

    /// Summary of entity `e`'s accepted points.
    pub fn summary(&self, e: usize) -> &EntitySummary {
        &self.summary[e]
    }

    fn group(&self, e: usize) -> &[u16] {
        &self.order[self.start[e] as usize..][..self.count[e] as usize]
    }

    fn summarise(&self, e: usize) -> EntitySummary {
        let group = self.group(e);
        if group.is_empty() {
            return EntitySummary::default();
        }
        let mut sum = [0.0_f64; 3];
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for &i in group {
            let p = self.xyz[usize::from(i)];
            for axis in 0..3 {
                sum[axis] += f64::from(p[axis]);
                lo[axis] = lo[axis].min(p[axis]);
                hi[axis] = hi[axis].max(p[axis]);
            }
        }
        let n = group.len() as f64;
        EntitySummary {
            count: group.len() as u32,
            centroid: core::array::from_fn(|axis| (sum[axis] / n) as f32),
            extent: core::array::from_fn(|axis| hi[axis] - lo[axis]),
        }
    }

    /// The fixed-seed sample of entity `e` (see the module docs).
    fn sample(&mut self, e: usize) {
        let m = P / 2;
        let (start, n) = (self.start[e] as usize, self.count[e] as usize);
        if n == 0 {
            return;
        }
        if n < m {
            for s in 0..m {
                self.samples[e][s] = self.order[start + s % n];
            }
            return;
        }
        let group = &mut self.order[start..start + n];
        let mut rng = SplitMix64::new(SAMPLE_SEED ^ e as u64);
        for s in 0..m {
            let r = s + rng.below((n - s) as u32) as usize;
            group.swap(s, r);
            self.samples[e][s] = group[s];
        }
    }

    /// Writes the pair cloud of entities `a` and `b` (both observed) into `cloud`, each side's
    /// points chosen by its `sampling`.
    pub fn pair_cloud(
        &self,
        a: usize,
        b: usize,
        sampling: [EntitySampling; 2],
        cloud: &mut [[f32; PAIR_FEATURES]; P],
    ) {
        let m = P / 2;
        let mut near = [0_u16; P];
        let mut sum = [0.0_f64; 3];
        for (k, (&e, partner)) in [a, b].iter().zip([b, a]).enumerate() {
            let chosen: &[u16] = match sampling[k] {
                EntitySampling::Sample => &self.samples[e][..m],
                EntitySampling::NearPartner => {
                    self.nearest(e, self.summary[partner].centroid, &mut near[..m]);
                    &near[..m]
                }
            };
            for (s, &index) in chosen.iter().enumerate() {
                let p = self.xyz[usize::from(index)];
                let row = &mut cloud[k * m + s];
                row[..3].copy_from_slice(&p);
                row[3] = if k == 0 { 1.0 } else { 0.0 };
                row[4] = if k == 0 { 0.0 } else { 1.0 };
                for axis in 0..3 {
                    sum[axis] += f64::from(p[axis]);
                }
            }
        }
        let centroid: [f32; 3] = core::array::from_fn(|axis| (sum[axis] / (2 * m) as f64) as f32);
        for row in cloud[..2 * m].iter_mut() {
            for axis in 0..3 {
                row[axis] -= centroid[axis];
            }
        }
    }

    /// Writes the pair cloud of `task`'s relationship `rel` (both entities observed) into
    /// `cloud`, each entity's points chosen as the task's table says
    /// ([`TaskTable::pair_sampling`]): what the engine and the training tools encode.
    pub fn relationship_cloud(
        &self,
        task: &TaskTable,
        rel: &RelationshipInfo,
        cloud: &mut [[f32; PAIR_FEATURES]; P],
    ) {
        let (a, b) = (usize::from(rel.a), usize::from(rel.b));
        self.pair_cloud(a, b, task.pair_sampling(rel), cloud);
    }

    /// Fills `out` with the indices of entity `e`'s points nearest to `to`, nearest first (ties
    /// by point index), repeating them in that order when the entity has fewer points than `out`
    /// holds. A bounded max-heap of `(distance, index)` keys: `O(n log P)`, no allocation.
    fn nearest(&self, e: usize, to: [f32; 3], out: &mut [u16]) {
        let mut heap: BinaryHeap<u64, Max, P> = BinaryHeap::new();
        for &index in self.group(e) {
            let key = nearness_key(self.xyz[usize::from(index)], to, index);
            if heap.len() < out.len() {
                // Cannot fail: the heap holds at most `out.len() <= P` keys.
                let _ = heap.push(key);
            } else if heap.peek().is_some_and(|&worst| key < worst) {
                let _ = heap.pop();
                let _ = heap.push(key);
            }
        }
        let found = heap.len();
        if found == 0 {
            return;
        }
        // Popped farthest first: fill from the back so that `out` runs nearest first.
        for slot in (0..found).rev() {
            out[slot] = heap.pop().map_or(0, |key| key as u16);
        }
        for s in found..out.len() {
            out[s] = out[s % found];
        }
    }
}

/// Orders points by their squared distance to `to`, then by index: the distance's bits (a
/// non-negative float's bits order like its value; NaN, impossible for finite points, last)
/// above the point index.
fn nearness_key(p: [f32; 3], to: [f32; 3], index: u16) -> u64 {
    let d2: f32 = (0..3)
        .map(|axis| (p[axis] - to[axis]) * (p[axis] - to[axis]))
        .sum();
    let bits = if d2.is_nan() { u32::MAX } else { d2.to_bits() };
    (u64::from(bits) << 16) | u64::from(index)
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use std::boxed::Box;
    use std::vec;
    use std::vec::Vec;

    type TestScene = Scene<64, 3, 8>;

    fn scene() -> Box<TestScene> {
        zeroed_scene()
    }

    fn zeroed_scene<const N: usize, const E: usize, const P: usize>() -> Box<Scene<N, E, P>> {
        let mut slot = Box::<Scene<N, E, P>>::new_uninit();
        // SAFETY: a Scene is valid when all-zero (integers and floats only).
        unsafe {
            slot.as_mut_ptr().write_bytes(0, 1);
            slot.assume_init()
        }
    }

    fn points(spec: &[(u8, usize)]) -> Vec<ObservedPoint> {
        let mut out = Vec::new();
        for &(entity, n) in spec {
            for i in 0..n {
                out.push(ObservedPoint {
                    xyz: [i as f32, f32::from(entity), 0.5],
                    entity,
                });
            }
        }
        out
    }

    #[test]
    fn sampling_is_deterministic_padding_repeats_and_pairs_are_centred() {
        let mut s = scene();
        let mut input = InputReport::default();
        let pts = points(&[(0, 10), (1, 2), (2, 1), (255, 3), (7, 2)]);
        s.ingest(&pts, 2, &mut input);
        assert_eq!(input.background, 3);
        assert_eq!(input.unknown_entity, 2);
        assert_eq!(input.accepted, 13);
        assert_eq!(input.unobserved_entities, 0b100);
        assert!(s.observed(0) && s.observed(1) && !s.observed(2));
        // Entity 1 has 2 points for 4 slots: repeated in order.
        let e1: Vec<u16> = s.samples[1][..4].to_vec();
        assert_eq!(e1, [10, 11, 10, 11]);
        // Entity 0: 4 distinct points of its 10, the same every time.
        let e0: Vec<u16> = s.samples[0][..4].to_vec();
        let mut again = scene();
        again.ingest(&pts, 2, &mut InputReport::default());
        assert_eq!(&again.samples[0][..4], &e0[..]);
        let mut distinct = e0.clone();
        distinct.sort_unstable();
        distinct.dedup();
        assert_eq!(distinct.len(), 4);
        assert!(e0.iter().all(|&i| i < 10));

        let mut cloud = [[0.0; PAIR_FEATURES]; 8];
        s.pair_cloud(0, 1, [EntitySampling::Sample; 2], &mut cloud);
        for axis in 0..3 {
            let mean: f32 = cloud.iter().map(|r| r[axis]).sum::<f32>() / 8.0;
            assert!(mean.abs() < 1e-6);
        }
        assert!(cloud[..4].iter().all(|r| r[3] == 1.0 && r[4] == 0.0));
        assert!(cloud[4..].iter().all(|r| r[3] == 0.0 && r[4] == 1.0));
        assert_eq!(s.summary(1).count, 2);
        assert_eq!(s.summary(1).extent, [1.0, 0.0, 0.0]);
    }

    #[test]
    fn near_partner_takes_the_nearest_points_nearest_first_ties_by_index_and_repeats() {
        let mut s = scene();
        // Entity 0: one point at x = 2.5; entity 1 (the environment): 6 points on the x axis,
        // two of them equally near.
        let mut pts = vec![ObservedPoint {
            xyz: [2.5, 0.0, 0.0],
            entity: 0,
        }];
        for x in [9.0, 2.0, 3.0, 0.0, 2.4, 7.0] {
            pts.push(ObservedPoint {
                xyz: [x, 0.0, 0.0],
                entity: 1,
            });
        }
        s.ingest(&pts, 1, &mut InputReport::default());
        let mut near = [0_u16; 4];
        s.nearest(1, s.summary(0).centroid, &mut near);
        // Distances 0.1 (index 5), 0.5 (2 and 3, by index), then 2.5 (index 4).
        assert_eq!(near, [5, 2, 3, 4]);
        let mut cloud = [[0.0; PAIR_FEATURES]; 8];
        let sampling = [EntitySampling::Sample, EntitySampling::NearPartner];
        s.pair_cloud(0, 1, sampling, &mut cloud);
        let xs: Vec<f32> = cloud[4..].iter().map(|r| r[0]).collect();
        let shift = cloud[0][0] - 2.5;
        assert_eq!(xs, [2.4 + shift, 2.0 + shift, 3.0 + shift, 0.0 + shift]);
        // Fewer points than the pair's half: all of them, repeated nearest first.
        let mut few = scene();
        few.ingest(&pts[..3], 1, &mut InputReport::default());
        let mut near = [0_u16; 4];
        few.nearest(1, few.summary(0).centroid, &mut near);
        assert_eq!(near, [2, 1, 2, 1]);
        // Hostile coordinates: squared distances overflow to infinity and fall back on the
        // index order, never on NaN.
        let mut far = scene();
        let huge: Vec<ObservedPoint> = [(0, 0.0), (1, 3e38), (1, -3e38), (1, 2e38), (1, 1.0)]
            .iter()
            .map(|&(entity, x)| ObservedPoint {
                xyz: [x, x, x],
                entity,
            })
            .collect();
        far.ingest(&huge, 1, &mut InputReport::default());
        let mut near = [0_u16; 4];
        far.nearest(1, far.summary(0).centroid, &mut near);
        assert_eq!(near, [4, 1, 2, 3]);
    }

    #[test]
    fn near_partner_clouds_do_not_change_when_the_partner_moves_over_a_uniform_environment() {
        // A 40 x 40 grid of 1/64 m (the table) and a small object over it; the object moved by
        // whole grid steps sees the same patch; the whole-table sample does not. Binary
        // fractions keep every distance exact, so ties fall the same way at both places.
        type Big = Scene<2048, 2, 64>;
        let step = 1.0 / 64.0;
        let cloud_at = |offset: [f32; 2], sampling: [EntitySampling; 2]| {
            let mut pts = Vec::new();
            for i in 0..40 {
                for j in 0..40 {
                    pts.push(ObservedPoint {
                        xyz: [i as f32 * step, j as f32 * step, 0.0],
                        entity: 1,
                    });
                }
            }
            for k in 0..32 {
                let (dx, dz) = ((k % 4) as f32 / 128.0, (k / 4) as f32 / 64.0);
                pts.push(ObservedPoint {
                    xyz: [
                        0.125 + offset[0] + dx,
                        0.25 + 1.0 / 256.0 + offset[1],
                        0.03125 + dz,
                    ],
                    entity: 0,
                });
            }
            let mut s: Box<Big> = zeroed_scene();
            s.ingest(&pts, 1, &mut InputReport::default());
            let mut cloud = [[0.0; PAIR_FEATURES]; 64];
            s.pair_cloud(0, 1, sampling, &mut cloud);
            cloud
        };
        let moved_by = [8.0 * step, 6.0 * step];
        let near = [EntitySampling::Sample, EntitySampling::NearPartner];
        let (here, there) = (cloud_at([0.0; 2], near), cloud_at(moved_by, near));
        for (a, b) in here.iter().zip(&there) {
            for axis in 0..3 {
                assert!((a[axis] - b[axis]).abs() < 1e-5, "{a:?} against {b:?}");
            }
        }
        let whole = [EntitySampling::Sample; 2];
        let (here, there) = (cloud_at([0.0; 2], whole), cloud_at(moved_by, whole));
        let moved = here
            .iter()
            .zip(&there)
            .any(|(a, b)| (a[0] - b[0]).abs() > 0.01);
        assert!(
            moved,
            "the whole-view sample encodes where the object stands"
        );
    }

    #[test]
    fn non_finite_points_are_dropped_and_counted() {
        let mut s = scene();
        let mut input = InputReport::default();
        let mut pts = points(&[(0, 5), (1, 5)]);
        pts[1].xyz[0] = f32::NAN;
        pts[7].xyz[2] = f32::INFINITY;
        pts.push(ObservedPoint {
            xyz: [f32::NAN; 3],
            entity: 255,
        });
        s.ingest(&pts, 1, &mut input);
        assert_eq!(input.non_finite, 2);
        assert_eq!(input.background, 1);
        assert_eq!(input.accepted, 8);
        assert_eq!(s.summary(0).count, 4);
        assert!(s.summary(0).centroid.iter().all(|v| v.is_finite()));
    }
}
