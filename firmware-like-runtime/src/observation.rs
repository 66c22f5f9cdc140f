//! What the detector receives every tick: the segmented scene, the robot state, and the
//! policy's auxiliary estimates when it has them.
//!
//! Fixed capacity: at most `N` points (the task's `OBSERVATION_POINTS`), `R` importances. Serde
//! with postcard for replay files and the wire; an observation is about `16 N` bytes, so keep
//! one per producer and refill it ([`Observation::clear`]) rather than building new ones.
//!
//! How the detector treats malformed values (nothing panics, everything is counted in the
//! report's [`InputReport`](crate::report::InputReport)):
//!
//! - a point with a NaN or infinite coordinate is dropped;
//! - a point whose entity id is neither a task entity nor
//!   [`BACKGROUND_ENTITY`](crate::limits::BACKGROUND_ENTITY) is dropped; background points are
//!   ignored;
//! - an importance or progress value that is finite but outside `[0, 1]` is **clamped** into it
//!   (a policy head slightly overshooting is still information); a NaN or infinite one is
//!   **rejected** and replaced by the auxiliary estimator's value for that entry;
//! - a NaN or infinite end-effector pose or gripper value is replaced by 0 in the estimator's
//!   inputs.

use heapless::Vec;
use serde::{Deserialize, Serialize};

/// One segmented point.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ObservedPoint {
    /// Position in metres, robot base frame.
    pub xyz: [f32; 3],
    /// Entity index in spec order, or [`BACKGROUND_ENTITY`](crate::limits::BACKGROUND_ENTITY).
    pub entity: u8,
}

/// End-effector pose in the robot base frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EePose {
    /// Position in metres.
    pub position: [f32; 3],
    /// Orientation as a unit quaternion `[x, y, z, w]`.
    pub orientation: [f32; 4],
}

impl Default for EePose {
    fn default() -> Self {
        EePose {
            position: [0.0; 3],
            orientation: [0.0, 0.0, 0.0, 1.0],
        }
    }
}

/// The points buffer is full.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PointsFull {
    /// The capacity (`OBSERVATION_POINTS`).
    pub capacity: usize,
}

impl core::fmt::Display for PointsFull {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "observation holds at most {} points", self.capacity)
    }
}

/// One tick's input, for a task with at most `N` observation points and `R` relationships.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observation<const N: usize, const R: usize> {
    /// Sequence number from the producer, increasing; an observation whose `seq` is not above
    /// the last evaluated one is stale (see [`crate::engine`]).
    pub seq: u64,
    /// Capture time in nanoseconds (producer's clock; reported, not used for scheduling).
    pub stamp_ns: u64,
    /// The segmented scene: every point labelled with its entity.
    pub points: Vec<ObservedPoint, N>,
    /// End-effector pose.
    pub ee_pose: EePose,
    /// Gripper state, 0 open to 1 closed.
    pub gripper: f32,
    /// Relationship importances in spec order from the policy's auxiliary head, if it has one.
    #[serde(with = "crate::serde_array::option")]
    pub importance: Option<[f32; R]>,
    /// Task progress in `[0, 1]` from the policy's auxiliary head, if it has one.
    pub progress: Option<f32>,
}

impl<const N: usize, const R: usize> Default for Observation<N, R> {
    fn default() -> Self {
        Observation::new(0, 0)
    }
}

impl<const N: usize, const R: usize> Observation<N, R> {
    /// An empty observation (no points, no policy estimates).
    pub const fn new(seq: u64, stamp_ns: u64) -> Self {
        Observation {
            seq,
            stamp_ns,
            points: Vec::new(),
            ee_pose: EePose {
                position: [0.0; 3],
                orientation: [0.0, 0.0, 0.0, 1.0],
            },
            gripper: 0.0,
            importance: None,
            progress: None,
        }
    }

    /// Empties the observation for reuse and sets its sequence number and stamp.
    pub fn clear(&mut self, seq: u64, stamp_ns: u64) {
        self.seq = seq;
        self.stamp_ns = stamp_ns;
        self.points.clear();
        self.ee_pose = EePose::default();
        self.gripper = 0.0;
        self.importance = None;
        self.progress = None;
    }

    /// Appends a point; `Err` when the observation already holds `N` points.
    pub fn push_point(&mut self, xyz: [f32; 3], entity: u8) -> Result<(), PointsFull> {
        self.points
            .push(ObservedPoint { xyz, entity })
            .map_err(|_| PointsFull { capacity: N })
    }
}
