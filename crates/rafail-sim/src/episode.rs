//! One episode: scene layout, the scripted controller, induced variations, recording at the
//! control rate, ground truth and the physics-decided outcome.
//!
//! The controller runs phases (approach, descend, close, lift, transport, place/pour/upright,
//! release, retreat) as minimum-jerk motions of the kinematic gripper, reading object poses from
//! the physics state at each phase start (with per-phase target noise, like a teleoperator or a
//! policy). A rollout [`Mode`] perturbs it the way the paper's experiments did: objects outside
//! the demonstration region, distractors, off-centre grasps, early release, too fast transport,
//! pouring at the wrong place or with too little tilt, releasing tilted or too high.
//!
//! Ground truth: the success flag comes from the final physics state (cylinder resting inside
//! the bowl, ball inside the bowl, cup upright on the table). The failure step is the first step
//! of the deciding physical event the monitor saw (grasp missed, object slipped out, released
//! off target, ball spilled, cup tipped), with the relationship that event concerns. Progress
//! is phase based (0..1, monotone) and importance says which pairs matter in the current phase.
//!
//! Each recording also keeps what was varied: its [`Mode`], the magnitude drawn for the mode
//! ([`Recording::perturbation`], see [`Mode::perturbation_unit`]) and the distractor count.
//! They are noted where the draws happen, so recording them changes no random draw.

use std::f32::consts::PI;

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rapier3d::math::{Pose, Rot3, Vec3};

use rafail::TaskTable;

use crate::camera::{self, BACKGROUND, CachedRenderer, Pinhole};
use crate::scenario::{Region, Scenario};
use crate::world::Scene;

/// The simulated tasks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SimTask {
    /// Cylinder into a small bowl.
    PickPlace,
    /// Pour a ball from a cup into a bowl.
    Pouring,
    /// Stand a fallen cup upright.
    Uprighting,
}

impl SimTask {
    /// The simulated task for a spec name.
    pub fn from_name(name: &str) -> Option<SimTask> {
        match name {
            "pickplace" => Some(SimTask::PickPlace),
            "pouring" => Some(SimTask::Pouring),
            "uprighting" => Some(SimTask::Uprighting),
            _ => None,
        }
    }

    fn entity_names(self) -> &'static [&'static str] {
        match self {
            SimTask::PickPlace => &["gripper", "cylinder", "bowl"],
            SimTask::Pouring => &["gripper", "cup", "ball", "bowl"],
            SimTask::Uprighting => &["gripper", "cup", "table"],
        }
    }
}

/// What a rollout varies. Demonstrations use [`Mode::Demo`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Nominal region, no distractors, small noise: a demonstration.
    Demo,
    /// Distractors and mild shifts only.
    Harmless,
    /// Objects outside the demonstration region.
    OodPlacement,
    /// Grasp offset from the object's centre.
    OffCentreGrasp,
    /// The gripper opens before the target.
    EarlyRelease,
    /// Transport much faster than demonstrated.
    FastTransport,
    /// Placing or pouring beside the target.
    WrongPlace,
    /// Pouring with too little tilt.
    LowTilt,
    /// Releasing tilted or from too high.
    Tipping,
}

impl Mode {
    /// Every mode, in the order of the stores' `rollout_modes` attribute (the index written to
    /// `meta/rollout_mode`).
    pub const ALL: [Mode; 9] = [
        Mode::Demo,
        Mode::Harmless,
        Mode::OodPlacement,
        Mode::OffCentreGrasp,
        Mode::EarlyRelease,
        Mode::FastTransport,
        Mode::WrongPlace,
        Mode::LowTilt,
        Mode::Tipping,
    ];

    /// Name used in logs and reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Demo => "demo",
            Mode::Harmless => "harmless",
            Mode::OodPlacement => "ood_placement",
            Mode::OffCentreGrasp => "off_centre_grasp",
            Mode::EarlyRelease => "early_release",
            Mode::FastTransport => "fast_transport",
            Mode::WrongPlace => "wrong_place",
            Mode::LowTilt => "low_tilt",
            Mode::Tipping => "tipping",
        }
    }

    /// What [`Recording::perturbation`] holds for this mode, with its unit. Every mode but
    /// `harmless` may also get a mild shift and distractors; the perturbation is the mode's own
    /// magnitude only.
    pub fn perturbation_unit(self) -> &'static str {
        match self {
            Mode::Demo => "none",
            Mode::Harmless => {
                "largest mild shift of a placed object beyond its region's edge (along a ray \
                 from the region's centre), m; none when no object was shifted"
            }
            Mode::OodPlacement => {
                "largest distance of a placed object beyond its region's edge (along a ray from \
                 the region's centre), m"
            }
            Mode::OffCentreGrasp => "horizontal offset of the grasp from the object's centre, m",
            Mode::EarlyRelease => {
                "fraction of the transport (uprighting: of the turn) at which the gripper opens"
            }
            Mode::FastTransport => {
                "speed factor: the transport (uprighting: the turn) runs this many times faster, \
                 the lift its square root"
            }
            Mode::WrongPlace => "horizontal offset of the place (pouring: pour) position, m",
            Mode::LowTilt => "pour tilt, degrees",
            Mode::Tipping => {
                "tilt left from upright when the cup is released, degrees (the release height \
                 drawn with it is not recorded)"
            }
        }
    }

    /// Draws a rollout mode from the scenario's mix (modes that do not apply to the task have
    /// their weight given to the others).
    pub fn draw(task: SimTask, scenario: &Scenario, rng: &mut impl Rng) -> Mode {
        let m = &scenario.rollouts;
        let mut table = vec![
            (Mode::Harmless, m.harmless),
            (Mode::OodPlacement, m.ood_placement),
            (Mode::OffCentreGrasp, m.off_centre_grasp),
            (Mode::EarlyRelease, m.early_release),
            (Mode::FastTransport, m.fast_transport),
        ];
        // Uprighting has no place target, so no "wrong place"; tilt and tipping are task specific.
        match task {
            SimTask::PickPlace => table.push((Mode::WrongPlace, m.wrong_place)),
            SimTask::Pouring => table.extend([
                (Mode::WrongPlace, m.wrong_place),
                (Mode::LowTilt, m.low_tilt),
            ]),
            SimTask::Uprighting => table.push((Mode::Tipping, m.tipping)),
        }
        let total: f32 = table.iter().map(|(_, w)| w).sum();
        let mut x = rng.random::<f32>() * total;
        for (mode, weight) in &table {
            if x < *weight {
                return *mode;
            }
            x -= weight;
        }
        Mode::Harmless
    }
}

/// Controller phases (ground-truth progress and importance follow them).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Move above the object.
    Approach,
    /// Go down to grasp height.
    Descend,
    /// Close the fingers.
    Close,
    /// Lift the object.
    Lift,
    /// Carry it to the target.
    Transport,
    /// Tilt the cup (pouring) or turn the cup upright (uprighting).
    Turn,
    /// Hold the pour.
    Hold,
    /// Tilt back.
    Untilt,
    /// Lower to the release height.
    Lower,
    /// Open the fingers.
    Release,
    /// Move away and let the scene settle.
    Retreat,
}

impl Phase {
    /// Weight of the phase in the task's progress (nominal share of the demonstration).
    fn progress_weight(self) -> f32 {
        match self {
            Phase::Approach => 0.14,
            Phase::Descend => 0.08,
            Phase::Close => 0.06,
            Phase::Lift => 0.08,
            Phase::Transport => 0.18,
            Phase::Turn => 0.10,
            Phase::Hold => 0.05,
            Phase::Untilt => 0.06,
            Phase::Lower => 0.08,
            Phase::Release => 0.05,
            Phase::Retreat => 0.12,
        }
    }
}

fn phases(task: SimTask) -> &'static [Phase] {
    use Phase::*;
    match task {
        SimTask::PickPlace => &[
            Approach, Descend, Close, Lift, Transport, Lower, Release, Retreat,
        ],
        SimTask::Pouring => &[
            Approach, Descend, Close, Lift, Transport, Turn, Hold, Untilt, Lower, Release, Retreat,
        ],
        SimTask::Uprighting => &[
            Approach, Descend, Close, Lift, Turn, Lower, Release, Retreat,
        ],
    }
}

/// Importance of a relationship (by its two entity names) in a phase.
fn importance(task: SimTask, phase: Phase, a: &str, b: &str) -> f32 {
    use Phase::*;
    let pair = |x: &str, y: &str| (a == x && b == y) || (a == y && b == x);
    match task {
        SimTask::PickPlace => {
            if pair("gripper", "cylinder") {
                flag(matches!(
                    phase,
                    Approach | Descend | Close | Lift | Transport | Lower | Release
                ))
            } else if pair("cylinder", "bowl") {
                flag(matches!(phase, Transport | Lower | Release | Retreat))
            } else if pair("gripper", "bowl") {
                if phase == Lower { 0.5 } else { 0.0 }
            } else {
                0.0
            }
        }
        SimTask::Pouring => {
            if pair("gripper", "cup") {
                flag(matches!(
                    phase,
                    Approach
                        | Descend
                        | Close
                        | Lift
                        | Transport
                        | Turn
                        | Hold
                        | Untilt
                        | Lower
                        | Release
                ))
            } else if pair("cup", "ball") {
                match phase {
                    Approach | Descend | Close => 0.5,
                    Lift | Transport | Turn | Hold | Untilt => 1.0,
                    _ => 0.0,
                }
            } else if pair("cup", "bowl") {
                flag(matches!(phase, Transport | Turn | Hold))
            } else if pair("ball", "bowl") {
                flag(matches!(
                    phase,
                    Turn | Hold | Untilt | Lower | Release | Retreat
                ))
            } else {
                0.0
            }
        }
        SimTask::Uprighting => {
            if pair("gripper", "cup") {
                flag(matches!(
                    phase,
                    Approach | Descend | Close | Lift | Turn | Lower | Release
                ))
            } else if pair("cup", "table") {
                match phase {
                    Lift => 0.5,
                    Lower | Release | Retreat => 1.0,
                    _ => 0.0,
                }
            } else if pair("gripper", "table") {
                if phase == Lower { 0.5 } else { 0.0 }
            } else {
                0.0
            }
        }
    }
}

/// One recorded episode (the arrays of the episode store, per step).
#[derive(Clone, Debug, PartialEq)]
pub struct Recording {
    /// Steps recorded.
    pub steps: usize,
    /// `steps * points_per_frame` points.
    pub point_cloud: Vec<[f32; 3]>,
    /// Entity label per point.
    pub point_entity: Vec<u8>,
    /// End-effector xyz, quaternion xyzw, gripper closed (0/1).
    pub state: Vec<[f32; 8]>,
    /// `steps * H * W * 3` RGB.
    pub img: Vec<u8>,
    /// `steps * H * W` depth in metres, when the scenario stores depth.
    pub depth: Option<Vec<f32>>,
    /// Ground-truth progress per step.
    pub progress: Vec<f32>,
    /// Ground-truth importance, `steps * R`.
    pub importance: Vec<f32>,
    /// Outcome from the final physics state.
    pub success: bool,
    /// First step of the deciding event, -1 for successes.
    pub failure_step: i64,
    /// Relationship index of that event, -1 for successes.
    pub failure_relationship: i64,
    /// The variation of this episode.
    pub mode: Mode,
    /// The magnitude drawn for `mode`, in its unit ([`Mode::perturbation_unit`]); `None`
    /// when nothing was drawn (demonstrations, harmless rollouts without a shift).
    pub perturbation: Option<f32>,
    /// Distractor objects placed.
    pub distractors: u8,
    /// What the monitor saw (for logs): `(step, what)`.
    pub events: Vec<(usize, String)>,
    /// The driving policy's own importance per step (`steps * R`), when it has heads
    /// ([`ChunkPolicy::heads`]); empty otherwise.
    pub policy_importance: Vec<f32>,
    /// The driving policy's own progress per step, when it has heads; empty otherwise.
    pub policy_progress: Vec<f32>,
}

/// Entity labels and relationship lookups of the task spec.
struct Labels {
    gripper: u8,
    object: u8,
    target: u8,
    ball: u8,
    table: u8,
    rel_names: Vec<(String, String)>,
}

impl Labels {
    fn new(task: SimTask, table: &TaskTable) -> Result<Labels, String> {
        let index = |name: &str| -> Result<u8, String> {
            table.entity_index(name).map(|i| i as u8).ok_or_else(|| {
                format!(
                    "task spec `{}` has no entity `{name}`, which the simulated scene needs (scene entities: {})",
                    table.name,
                    task.entity_names().join(", ")
                )
            })
        };
        let optional = |name: &str| table.entity_index(name).map_or(BACKGROUND, |i| i as u8);
        let (object, target) = match task {
            SimTask::PickPlace => (index("cylinder")?, index("bowl")?),
            SimTask::Pouring => (index("cup")?, index("bowl")?),
            SimTask::Uprighting => (index("cup")?, optional("table")),
        };
        Ok(Labels {
            gripper: index("gripper")?,
            object,
            target,
            ball: if task == SimTask::Pouring {
                index("ball")?
            } else {
                BACKGROUND
            },
            table: optional("table"),
            rel_names: (0..table.relationships.len())
                .map(|k| {
                    let (a, b) = table.relationship_entities(k);
                    (a.name.to_owned(), b.name.to_owned())
                })
                .collect(),
        })
    }

    fn relationship(&self, a: &str, b: &str) -> i64 {
        self.rel_names
            .iter()
            .position(|(x, y)| (x == a && y == b) || (x == b && y == a))
            .map_or(-1, |k| k as i64)
    }
}

fn region_point(region: &Region, rng: &mut impl Rng) -> [f32; 2] {
    [
        region.center[0] + rng.random_range(-1.0..=1.0) * region.half[0],
        region.center[1] + rng.random_range(-1.0..=1.0) * region.half[1],
    ]
}

/// A point at `distance` beyond the region's edge in a random direction.
fn outside_region(region: &Region, distance: f32, rng: &mut impl Rng) -> [f32; 2] {
    let angle = rng.random_range(0.0..2.0 * PI);
    let (dx, dy) = (angle.cos(), angle.sin());
    let edge = (region.half[0] / dx.abs().max(1e-3)).min(region.half[1] / dy.abs().max(1e-3));
    let r = edge + distance;
    [region.center[0] + dx * r, region.center[1] + dy * r]
}

fn gaussian(rng: &mut impl Rng) -> f32 {
    StandardNormal.sample(rng)
}

/// 1.0 when `on`, else 0.0.
fn flag(on: bool) -> f32 {
    f32::from(u8::from(on))
}

fn min_jerk(s: f32) -> f32 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

/// What drives an episode instead of the scripted controller (`rafail sim --policy`): a
/// learned policy, asked for an action chunk every few steps.
pub trait ChunkPolicy {
    /// The next action chunk (absolute TCP xyz in metres, quaternion xyzw, gripper command: above
    /// 0.5 closes) for the newest frame's scene cloud (every point the camera gave, entities and
    /// background alike), each point's segmentation label (`entities`, entity index in spec
    /// order, 255 background) and robot state; `step` is that frame's index.
    fn chunk(
        &mut self,
        cloud: &[[f32; 3]],
        entities: &[u8],
        state: &[f32; 8],
        step: usize,
    ) -> Vec<[f32; 8]>;

    /// What the policy's heads predict for one frame: importance per relationship (spec
    /// order) and task progress, both in [0, 1]; `None` for a policy without heads. Asked for
    /// every recorded frame once the episode is over (the heads read the frame's observation
    /// only, so when they are asked does not change what they say).
    fn heads(
        &mut self,
        _cloud: &[[f32; 3]],
        _entities: &[u8],
        _state: &[f32; 8],
        _step: usize,
    ) -> Option<(Vec<f32>, f32)> {
        None
    }
}

/// Fills `recording`'s policy columns from `policy`'s heads, frame by frame (left empty when
/// the policy has none, or when an answer has the wrong width or a value outside [0, 1]: a
/// store never holds a malformed column).
fn record_heads(
    recording: &mut Recording,
    policy: &mut dyn ChunkPolicy,
    per_frame: usize,
    relationships: usize,
) {
    let (mut importance, mut progress) = (Vec::new(), Vec::new());
    for t in 0..recording.steps {
        let frame = t * per_frame..(t + 1) * per_frame;
        let (cloud, entities) = (
            &recording.point_cloud[frame.clone()],
            &recording.point_entity[frame],
        );
        let in_unit = |v: f32| (0.0..=1.0).contains(&v);
        match policy.heads(cloud, entities, &recording.state[t], t) {
            Some((imp, p))
                if imp.len() == relationships && imp.iter().all(|&v| in_unit(v)) && in_unit(p) =>
            {
                importance.extend(imp);
                progress.push(p);
            }
            _ => return,
        }
    }
    recording.policy_importance = importance;
    recording.policy_progress = progress;
}

/// Runs and records one episode.
#[allow(missing_debug_implementations)] // holds the physics world, which has no Debug
pub struct EpisodeRunner<'a> {
    task: SimTask,
    table: &'a TaskTable,
    scenario: &'a Scenario,
    labels: Labels,
    depth_camera: CachedRenderer,
    rgb_camera: CachedRenderer,
    scene: Scene,
    rng: ChaCha8Rng,
    mode: Mode,
    object: usize,
    target: Option<usize>,
    ball: Option<usize>,
    physics_steps: usize,
    closed: bool,
    /// The TCP velocity at the end of the last tracked waypoint (the servo's state between a
    /// policy's actions; zero at rest).
    servo_velocity: Vec3,
    /// Its angular velocity (world frame, rad/s).
    servo_angular_velocity: Vec3,
    phase: Phase,
    phase_index: usize,
    phase_elapsed: f32,
    phase_duration: f32,
    recording: Recording,
    failure_events: Vec<(usize, i64, String)>,
    released: bool,
    ball_left_cup: bool,
}

impl<'a> EpisodeRunner<'a> {
    /// Sets up the scene of one episode. `seed` fixes everything random in it.
    pub fn new(
        table: &'a TaskTable,
        scenario: &'a Scenario,
        mode: Mode,
        seed: u64,
    ) -> Result<Self, String> {
        let task = SimTask::from_name(table.name).ok_or_else(|| {
            format!(
                "no simulated scene for task `{}` (simulated: pickplace, pouring, uprighting)",
                table.name
            )
        })?;
        let labels = Labels::new(task, table)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let physics_dt = 1.0 / (scenario.physics.control_hz * scenario.physics.substeps as f32);
        let home = Pose::from_translation(Vec3::new(0.45, 0.0, 0.33));
        let mut scene = Scene::new(
            &scenario.gripper,
            labels.gripper,
            labels.table,
            scenario.objects.friction,
            physics_dt,
            home,
        );
        let o = &scenario.objects;
        let r = &scenario.regions;
        let m = &scenario.rollouts;
        // The largest distance beyond a region drawn while placing (out-of-region or mild).
        let mut shift: Option<f32> = None;
        let mut beyond = |distance: f32| {
            shift = Some(shift.map_or(distance, |s| s.max(distance)));
            distance
        };
        let mut place = |region: &Region, rng: &mut ChaCha8Rng| -> [f32; 2] {
            match mode {
                Mode::OodPlacement => outside_region(
                    region,
                    beyond(rng.random_range(m.ood_distance[0]..=m.ood_distance[1])),
                    rng,
                ),
                Mode::Demo => region_point(region, rng),
                _ if rng.random::<f32>() < 0.3 => {
                    outside_region(region, beyond(rng.random_range(0.0..=m.mild_shift)), rng)
                }
                _ => region_point(region, rng),
            }
        };
        let (object, target, ball) = match task {
            SimTask::PickPlace => {
                let c = place(&r.pickplace_cylinder, &mut rng);
                let b = place(&r.pickplace_bowl, &mut rng);
                let object = scene.add_cylinder(o, labels.object, c[0], c[1]);
                (
                    object,
                    Some(scene.add_bowl(o, labels.target, b[0], b[1])),
                    None,
                )
            }
            SimTask::Pouring => {
                let c = place(&r.pouring_cup, &mut rng);
                let b = place(&r.pouring_bowl, &mut rng);
                let object = scene.add_cup(
                    o,
                    labels.object,
                    Pose::from_translation(Vec3::new(c[0], c[1], 0.001)),
                );
                let target = scene.add_bowl(o, labels.target, b[0], b[1]);
                let ball = scene.add_ball(
                    o,
                    labels.ball,
                    Vec3::new(c[0], c[1], o.cup_wall + o.ball_radius + 0.002),
                );
                (object, Some(target), Some(ball))
            }
            SimTask::Uprighting => {
                let c = place(&r.uprighting_cup, &mut rng);
                let yaw = rng.random_range(-1.0..=1.0) * r.uprighting_yaw_deg.to_radians();
                // Lying on its side: the cup's axis (local z) points along +x rotated by yaw.
                let rotation = Rot3::from_rotation_z(yaw) * Rot3::from_rotation_y(PI / 2.0);
                let base = Vec3::new(c[0], c[1], o.cup_radius + 0.001)
                    - rotation * Vec3::Z * (o.cup_height / 2.0);
                let object = scene.add_cup(o, labels.object, Pose::from_parts(base, rotation));
                (object, None, None)
            }
        };
        let distractors = mode != Mode::Demo
            && rng.random::<f32>() < m.distractor_prob.max(flag(mode == Mode::Harmless) * 0.7);
        let mut distractor_count = 0;
        if distractors {
            let d = &scenario.distractors;
            let count = rng.random_range(1..=d.max_count.max(1));
            distractor_count = u8::try_from(count).unwrap_or(u8::MAX);
            for i in 0..count {
                let p = region_point(&d.region, &mut rng);
                let size = rng.random_range(d.min_size..=d.max_size);
                let material = 6 + (i % 3) as u8;
                let shape = rng.random_range(0..3);
                let yaw = rng.random_range(0.0..PI);
                scene.add_distractor(shape, size, p[0], p[1], material, yaw);
            }
        }
        let recording = Recording {
            steps: 0,
            point_cloud: Vec::new(),
            point_entity: Vec::new(),
            state: Vec::new(),
            img: Vec::new(),
            depth: scenario.camera.store_depth.then(Vec::new),
            progress: Vec::new(),
            importance: Vec::new(),
            success: false,
            failure_step: -1,
            failure_relationship: -1,
            mode,
            // The other modes' magnitudes are drawn by the controller, which notes them.
            perturbation: shift.filter(|_| matches!(mode, Mode::Harmless | Mode::OodPlacement)),
            distractors: distractor_count,
            events: Vec::new(),
            policy_importance: Vec::new(),
            policy_progress: Vec::new(),
        };
        Ok(EpisodeRunner {
            task,
            table,
            scenario,
            labels,
            depth_camera: CachedRenderer::new(Pinhole::depth(&scenario.camera)),
            rgb_camera: CachedRenderer::new(Pinhole::rgb(&scenario.camera)),
            scene,
            rng,
            mode,
            object,
            target,
            ball,
            physics_steps: 0,
            closed: false,
            servo_velocity: Vec3::ZERO,
            servo_angular_velocity: Vec3::ZERO,
            phase: Phase::Approach,
            phase_index: 0,
            phase_elapsed: 0.0,
            phase_duration: 1.0,
            recording,
            failure_events: Vec::new(),
            released: false,
            ball_left_cup: false,
        })
    }

    fn physics_dt(&self) -> f32 {
        1.0 / (self.scenario.physics.control_hz * self.scenario.physics.substeps as f32)
    }

    fn noise(&mut self) -> Vec3 {
        let sigma = self.scenario.controller.target_noise;
        Vec3::new(
            gaussian(&mut self.rng) * sigma,
            gaussian(&mut self.rng) * sigma,
            0.0,
        )
    }

    fn duration(&mut self, nominal: f32) -> f32 {
        let jitter = 1.0 + gaussian(&mut self.rng) * self.scenario.controller.timing_noise;
        (nominal * jitter.clamp(0.7, 1.3)).max(self.physics_dt() * 2.0)
    }

    fn travel_time(&mut self, from: Vec3, to: Vec3, speed: f32) -> f32 {
        let nominal = ((to - from).length() / speed * 1.875).max(0.3);
        self.duration(nominal)
    }

    fn begin_phase(&mut self, phase: Phase, duration: f32) {
        self.phase = phase;
        self.phase_index = phases(self.task)
            .iter()
            .position(|p| *p == phase)
            .unwrap_or(self.phase_index);
        self.phase_elapsed = 0.0;
        self.phase_duration = duration.max(1e-3);
    }

    fn progress(&self) -> f32 {
        let list = phases(self.task);
        let total: f32 = list.iter().map(|p| p.progress_weight()).sum();
        let done: f32 = list[..self.phase_index]
            .iter()
            .map(|p| p.progress_weight())
            .sum();
        let within = (self.phase_elapsed / self.phase_duration).clamp(0.0, 1.0);
        ((done + within * self.phase.progress_weight()) / total).clamp(0.0, 1.0)
    }

    /// Moves the gripper to `to` (pose) with the fingers going to `opening`, along a
    /// minimum-jerk path, stepping physics and recording frames. `release_at` in 0..1 opens the
    /// grasp part-way (early release).
    fn motion(&mut self, to: Pose, opening: f32, duration: f32, release_at: Option<f32>) {
        let from = self.scene.gripper_pose();
        let start_opening = self.scene.opening;
        let dt = self.physics_dt();
        let steps = ((duration / dt).round() as usize).max(1);
        let mut released_early = release_at.is_none();
        for i in 1..=steps {
            let s = min_jerk(i as f32 / steps as f32);
            let pose = Pose::from_parts(
                from.translation.lerp(to.translation, s),
                from.rotation.slerp(to.rotation, s),
            );
            if !released_early && i as f32 / steps as f32 >= release_at.unwrap_or(1.0) {
                released_early = true;
                self.release();
            }
            if release_at.is_some() && released_early {
                // Opened early: the fingers open at their own speed while the arm moves on.
                let opened = self.scene.opening + self.scenario.gripper.finger_speed * 2.0 * dt;
                self.scene.set_opening(opened);
            } else if self.scene.grasp.is_none() || opening > self.scene.opening {
                self.scene
                    .set_opening(start_opening + (opening - start_opening) * s);
            }
            self.physics_step(pose);
            self.phase_elapsed += dt;
        }
    }

    /// Moves the gripper to `to` over `duration` as a servo tracking the waypoints of a
    /// policy's chunk does: no stop at each waypoint, and the velocity continuous across them
    /// (a cubic Hermite segment from the velocity it arrived with to the Catmull-Rom velocity
    /// towards `next`, the chunk's following waypoint, or the segment's mean velocity without
    /// one). A robot's servo with lookahead filters its waypoints this way; a velocity that
    /// jumped at every waypoint would put an acceleration of the jump over one physics step
    /// (100 x the jump at 10 Hz x 10 substeps) on a grasped object, which no arm produces.
    /// The fingers go to `opening`.
    fn track(&mut self, to: Pose, next: Option<Pose>, opening: f32, duration: f32) {
        let from = self.scene.gripper_pose();
        let start_opening = self.scene.opening;
        let dt = self.physics_dt();
        let steps = ((duration / dt).round() as usize).max(1);
        let span = steps as f32 * dt;
        let (x0, x1, v0) = (from.translation, to.translation, self.servo_velocity);
        let v1 = next.map_or((x1 - x0) / span, |p| (p.translation - x0) / (2.0 * span));
        // The rotation the same way, as a rotation vector from `from` (world frame).
        let turn = |r: Rot3| {
            let q = r * from.rotation.inverse();
            // The short way round.
            if q.w < 0.0 { -q } else { q }.to_scaled_axis()
        };
        let (r1, w0) = (turn(to.rotation), self.servo_angular_velocity);
        let w1 = next.map_or(r1 / span, |p| turn(p.rotation) / (2.0 * span));
        for i in 1..=steps {
            let s = i as f32 / steps as f32;
            let position = hermite([x0, x1], [v0, v1], span, s);
            let rotation = if s < 1.0 {
                Rot3::from_scaled_axis(hermite([Vec3::ZERO, r1], [w0, w1], span, s)) * from.rotation
            } else {
                to.rotation
            };
            let pose = Pose::from_parts(position, rotation);
            if self.scene.grasp.is_none() || opening > self.scene.opening {
                self.scene
                    .set_opening(start_opening + (opening - start_opening) * s);
            }
            self.physics_step(pose);
            self.phase_elapsed += dt;
        }
        self.servo_velocity = v1;
        self.servo_angular_velocity = w1;
    }

    fn hold(&mut self, duration: f32) {
        self.servo_velocity = Vec3::ZERO;
        self.servo_angular_velocity = Vec3::ZERO;
        let pose = self.scene.gripper_pose();
        let opening = self.scene.opening;
        self.motion(pose, opening, duration, None);
    }

    fn physics_step(&mut self, target: Pose) {
        self.scene.step(target);
        let extra = self
            .ball
            .filter(|_| !self.ball_left_cup)
            .map_or(0.0, |_| self.scenario.objects.ball_mass);
        if let Some(cause) = self.scene.check_slip(extra) {
            let step = self.recording.steps;
            let rel = self.relationship_gripper_object();
            self.failure_events.push((
                step,
                rel,
                format!("object slipped out of the grasp ({cause:?})"),
            ));
            self.closed = false;
        }
        self.physics_steps += 1;
        if self
            .physics_steps
            .is_multiple_of(self.scenario.physics.substeps)
        {
            self.monitor();
            self.record_frame();
        }
    }

    fn relationship_gripper_object(&self) -> i64 {
        let object = if self.task == SimTask::PickPlace {
            "cylinder"
        } else {
            "cup"
        };
        self.labels.relationship("gripper", object)
    }

    fn release(&mut self) {
        if self.scene.grasp.is_some() {
            self.scene.release();
            self.released = true;
            let step = self.recording.steps;
            // Released where the object cannot reach its goal: the deciding event.
            if let (SimTask::PickPlace, Some(target)) = (self.task, self.target) {
                let o = &self.scenario.objects;
                let offset = (self.scene.pose(self.object).translation
                    - self.scene.pose(target).translation)
                    .truncate();
                if offset.length() > o.bowl_radius - 0.5 * o.cylinder_radius {
                    let rel = self.labels.relationship("cylinder", "bowl");
                    self.failure_events.push((
                        step,
                        rel,
                        "released the cylinder away from the bowl".into(),
                    ));
                }
            }
            if self.task != SimTask::PickPlace && !matches!(self.phase, Phase::Release) {
                let rel = self.relationship_gripper_object();
                self.failure_events
                    .push((step, rel, "released the cup before placing it".into()));
            }
        }
        self.closed = false;
    }

    /// Watches for the physical events that decide a failure.
    fn monitor(&mut self) {
        let step = self.recording.steps;
        let o = self.scenario.objects.clone();
        match self.task {
            SimTask::Pouring => {
                let (Some(ball), Some(bowl)) = (self.ball, self.target) else {
                    return;
                };
                if !self.ball_left_cup {
                    let cup = self.scene.pose(self.object);
                    let local = cup.inverse_transform_point(self.scene.pose(ball).translation);
                    let inner = o.cup_radius - o.cup_wall;
                    if local.truncate().length() > inner + 0.005
                        || local.z > o.cup_height + o.ball_radius
                    {
                        self.ball_left_cup = true;
                        let to_bowl = (self.scene.pose(ball).translation
                            - self.scene.pose(bowl).translation)
                            .truncate();
                        if to_bowl.length() > o.bowl_radius {
                            let (rel, what) = if matches!(self.phase, Phase::Turn | Phase::Hold) {
                                (
                                    self.labels.relationship("cup", "bowl"),
                                    "poured beside the bowl",
                                )
                            } else {
                                (
                                    self.labels.relationship("cup", "ball"),
                                    "the ball fell out of the cup",
                                )
                            };
                            self.failure_events.push((step, rel, what.into()));
                        }
                    }
                }
            }
            SimTask::Uprighting => {
                if self.released && self.scene.grasp.is_none() {
                    let up = self.scene.pose(self.object).rotation * Vec3::Z;
                    let already = self
                        .failure_events
                        .iter()
                        .any(|e| e.2.starts_with("the cup tipped"));
                    if up.z < (30.0_f32).to_radians().cos() && !already {
                        let rel = self.labels.relationship("cup", "table");
                        self.failure_events.push((
                            step,
                            rel,
                            "the cup tipped over after release".into(),
                        ));
                    }
                }
            }
            SimTask::PickPlace => {
                if let (true, Some(bowl)) = (self.released, self.target) {
                    let c = self.scene.pose(self.object).translation;
                    let off = (c - self.scene.pose(bowl).translation).truncate().length();
                    let on_table = c.z < o.cylinder_radius + 0.01
                        || (c.z < o.cylinder_height / 2.0 + 0.005
                            && off > o.bowl_radius + o.bowl_wall);
                    let already = self
                        .failure_events
                        .iter()
                        .any(|e| e.2.starts_with("the cylinder"));
                    if on_table && off > o.bowl_radius && !already {
                        let rel = self.labels.relationship("cylinder", "bowl");
                        self.failure_events.push((
                            step,
                            rel,
                            "the cylinder ended up outside the bowl".into(),
                        ));
                    }
                }
            }
        }
    }

    fn record_frame(&mut self) {
        let scenario = self.scenario;
        let (primitives, static_count) = self.scene.primitives();
        let max_range = scenario.camera.max_range;
        let mut frame = self
            .depth_camera
            .render(&primitives, static_count, max_range);
        camera::add_noise(
            &mut frame,
            &scenario.noise,
            self.table.entities.len(),
            &mut self.rng,
        );
        let (points, labels) = camera::sample_point_cloud(
            &frame,
            &self.depth_camera.camera,
            &scenario.sampling,
            &mut self.rng,
        );
        self.recording.point_cloud.extend_from_slice(&points);
        self.recording.point_entity.extend_from_slice(&labels);
        if let Some(depth) = self.recording.depth.as_mut() {
            depth.extend_from_slice(&frame.depth);
        }
        let rgb_frame = self.rgb_camera.render(&primitives, static_count, max_range);
        self.recording
            .img
            .extend(camera::shade_rgb(&rgb_frame, &primitives));
        let pose = self.scene.gripper_pose();
        let q = pose.rotation;
        let t = pose.translation;
        self.recording
            .state
            .push([t.x, t.y, t.z, q.x, q.y, q.z, q.w, flag(self.closed)]);
        self.recording.progress.push(self.progress());
        for (a, b) in &self.labels.rel_names {
            self.recording
                .importance
                .push(importance(self.task, self.phase, a, b));
        }
        self.recording.steps += 1;
    }

    fn gripper_at(&self, position: Vec3, rotation: Rot3) -> Pose {
        Pose::from_parts(position, rotation)
    }

    /// Lets the objects settle on the table, then records the first frame.
    fn settle(&mut self) {
        let settle_steps = (self.scenario.physics.settle_time / self.physics_dt()).round() as usize;
        let home = self.scene.gripper_pose();
        for _ in 0..settle_steps {
            self.scene.step(home);
        }
        self.scene.reset_motion_history();
        self.record_frame();
    }

    /// Runs the controller to the end and judges the outcome.
    pub fn run(mut self) -> Recording {
        self.settle();
        match self.task {
            SimTask::PickPlace => self.run_pickplace(),
            SimTask::Pouring => self.run_pouring(),
            SimTask::Uprighting => self.run_uprighting(),
        }
        self.finish()
    }

    /// Runs the episode with `policy` in the loop instead of the scripted controller: every
    /// `execute` steps it gets the newest frame and returns a chunk, whose first `execute`
    /// actions are carried out one control period each (the TCP moved to the action's pose, the
    /// gripper closed on the object or opened when the command crosses 0.5), for `max_steps`
    /// recorded frames in all. The outcome is judged by the same physics monitor. The
    /// recording's progress and importance are not meaningful (no scripted phases); stores of
    /// such rollouts carry no ground-truth labels.
    pub fn run_policy(
        mut self,
        policy: &mut dyn ChunkPolicy,
        execute: usize,
        max_steps: usize,
    ) -> Recording {
        self.settle();
        let per_frame = self.scenario.sampling.points_per_frame;
        while self.recording.steps < max_steps.max(1) {
            let last = self.recording.steps - 1;
            let frame = last * per_frame..(last + 1) * per_frame;
            let cloud = self.recording.point_cloud[frame.clone()].to_vec();
            let entities = self.recording.point_entity[frame].to_vec();
            let state = self.recording.state[last];
            let chunk = policy.chunk(&cloud, &entities, &state, last);
            if chunk.is_empty() {
                // A policy with nothing to say holds still for a period.
                self.hold(1.0 / self.scenario.physics.control_hz);
                continue;
            }
            for (i, action) in chunk.iter().take(execute.max(1)).enumerate() {
                if self.recording.steps >= max_steps {
                    break;
                }
                let next = chunk.get(i + 1).and_then(action_pose);
                self.act(action, next);
            }
        }
        let relationships = self.table.relationships.len();
        let mut recording = self.finish();
        record_heads(&mut recording, policy, per_frame, relationships);
        recording
    }

    /// Carries out one action over one control period (`next`: the chunk's following
    /// waypoint, the servo's lookahead).
    fn act(&mut self, action: &[f32; 8], next: Option<Pose>) {
        let period = 1.0 / self.scenario.physics.control_hz;
        let finite = action.iter().all(|v| v.is_finite());
        // A non-finite or degenerate action: stay where the gripper is.
        let target = action_pose(action).unwrap_or_else(|| self.scene.gripper_pose());
        let close = finite && action[7] > 0.5;
        if close && !self.closed {
            let width = self.grasp_width();
            self.track(target, next, width.max(0.0), period);
            self.complete_grasp(width);
        } else if !close && self.closed {
            // Where the policy lets go is judged by the final state, not by a scripted phase.
            self.phase = Phase::Release;
            self.release();
            self.track(target, next, self.scenario.gripper.max_opening, period);
        } else {
            let opening = self.scene.opening;
            self.track(target, next, opening, period);
        }
    }

    /// Approach, descend (or advance, for a side grasp) and close on the object. `rotation` is
    /// the gripper orientation at the grasp; `side` is the horizontal approach direction of a side
    /// grasp (`None`: from above).
    fn grasp_sequence(&mut self, rotation: Rot3, grasp_height: f32, side: Option<Vec3>) {
        let c = self.scenario.controller.clone();
        let m = self.scenario.rollouts.clone();
        let mut estimate = self.scene.pose(self.object).translation;
        if self.task == SimTask::Uprighting {
            // Grasp the middle of the lying cup.
            let pose = self.scene.pose(self.object);
            estimate =
                pose.transform_point(Vec3::new(0.0, 0.0, self.scenario.objects.cup_height / 2.0));
        }
        if self.mode == Mode::OodPlacement {
            // The policy has not seen objects here: its estimate is off in proportion.
            let region = match self.task {
                SimTask::PickPlace => self.scenario.regions.pickplace_cylinder,
                SimTask::Pouring => self.scenario.regions.pouring_cup,
                SimTask::Uprighting => self.scenario.regions.uprighting_cup,
            };
            let dx = ((estimate.x - region.center[0]).abs() - region.half[0]).max(0.0);
            let dy = ((estimate.y - region.center[1]).abs() - region.half[1]).max(0.0);
            let outside = (dx * dx + dy * dy).sqrt();
            let angle = self.rng.random_range(0.0..2.0 * PI);
            estimate += Vec3::new(angle.cos(), angle.sin(), 0.0) * outside * c.ood_error_per_m;
        }
        if self.mode == Mode::OffCentreGrasp {
            let angle = self.rng.random_range(0.0..2.0 * PI);
            let d = self.rng.random_range(m.off_centre[0]..=m.off_centre[1]);
            self.recording.perturbation = Some(d);
            estimate += Vec3::new(angle.cos(), angle.sin(), 0.0) * d;
        }
        let noise = self.noise();
        let grasp_at = Vec3::new(estimate.x, estimate.y, grasp_height) + noise;
        let pre_grasp = match side {
            None => Vec3::new(grasp_at.x, grasp_at.y, c.lift_height),
            Some(direction) => grasp_at - direction * 0.10,
        };
        let from = self.scene.gripper_pose().translation;
        let t = self.travel_time(from, pre_grasp, c.speed);
        self.begin_phase(Phase::Approach, t);
        self.motion(
            self.gripper_at(pre_grasp, rotation),
            self.scenario.gripper.max_opening,
            t,
            None,
        );

        let above = pre_grasp;
        let down = grasp_at;
        let t = self.travel_time(above, down, c.slow_speed * 1.5);
        self.begin_phase(Phase::Descend, t);
        self.motion(
            self.gripper_at(down, rotation),
            self.scenario.gripper.max_opening,
            t,
            None,
        );

        let t = self.duration(0.5);
        self.begin_phase(Phase::Close, t);
        // Close until the pads meet the object (or fully when they miss it).
        let width = self.grasp_width();
        self.motion(self.scene.gripper_pose(), width.max(0.0), t, None);
        self.complete_grasp(width);
    }

    /// The finger opening at which the pads meet the object (0 when they would miss it).
    fn grasp_width(&self) -> f32 {
        self.scene
            .probe_grasp(self.object)
            .map_or(0.0, |(w, _, _)| w)
    }

    /// After the fingers closed to `width`: the object is held, or the grasp missed.
    fn complete_grasp(&mut self, width: f32) {
        self.closed = true;
        if !self.scene.try_grasp(self.object) {
            // Missed (or squeezed out): the fingers stop where they met the object, holding nothing.
            self.scene.set_opening(width + 0.002);
            let step = self.recording.steps;
            let rel = self.relationship_gripper_object();
            self.failure_events
                .push((step, rel, "the grasp missed the object".into()));
        }
    }

    fn lift(&mut self, rotation: Rot3, fast: f32) -> Vec3 {
        let c = self.scenario.controller.clone();
        let from = self.scene.gripper_pose().translation;
        let up = Vec3::new(from.x, from.y, c.lift_height);
        let t = (self.travel_time(from, up, c.slow_speed * 2.0) / fast.sqrt()).max(0.25);
        self.begin_phase(Phase::Lift, t);
        let opening = self.scene.opening;
        self.motion(self.gripper_at(up, rotation), opening, t, None);
        up
    }

    fn transport(&mut self, to: Vec3, rotation: Rot3, fast: f32, release_at: Option<f32>) {
        let c = self.scenario.controller.clone();
        let from = self.scene.gripper_pose().translation;
        let t = (self.travel_time(from, to, c.speed) / fast).max(0.25);
        self.begin_phase(Phase::Transport, t);
        let opening = self.scene.opening;
        self.motion(self.gripper_at(to, rotation), opening, t, release_at);
    }

    fn release_and_retreat(&mut self) {
        let t = self.duration(0.4);
        self.begin_phase(Phase::Release, t);
        self.release();
        let pose = self.scene.gripper_pose();
        self.motion(pose, self.scenario.gripper.max_opening, t, None);
        let c = self.scenario.controller.clone();
        let up = pose.translation + Vec3::new(0.0, 0.0, 0.12);
        let t = self.travel_time(pose.translation, up, c.speed) + 0.6;
        self.begin_phase(Phase::Retreat, t);
        self.motion(
            Pose::from_parts(up, pose.rotation),
            self.scenario.gripper.max_opening,
            t - 0.6,
            None,
        );
        self.hold(0.6);
    }

    fn fast_factor(&mut self) -> f32 {
        if self.mode == Mode::FastTransport {
            let f = self.scenario.rollouts.fast_factor;
            let factor = self.rng.random_range(f[0]..=f[1]);
            self.recording.perturbation = Some(factor);
            factor
        } else {
            1.0
        }
    }

    fn early_release(&mut self) -> Option<f32> {
        let at = (self.mode == Mode::EarlyRelease).then(|| self.rng.random_range(0.25..0.75));
        if at.is_some() {
            self.recording.perturbation = at;
        }
        at
    }

    fn wrong_place_offset(&mut self) -> Vec3 {
        if self.mode != Mode::WrongPlace {
            return Vec3::ZERO;
        }
        let range = self.scenario.rollouts.wrong_place_offset;
        let angle = self.rng.random_range(0.0..2.0 * PI);
        let distance = self.rng.random_range(range[0]..=range[1]);
        self.recording.perturbation = Some(distance);
        Vec3::new(angle.cos(), angle.sin(), 0.0) * distance
    }

    fn run_pickplace(&mut self) {
        let o = self.scenario.objects.clone();
        let c = self.scenario.controller.clone();
        // Closing axis across the transport direction, so that a slipping cylinder is not
        // carried along between the fingers.
        let bowl = self
            .scene
            .pose(self.target.expect("pickplace has a bowl"))
            .translation;
        let start = self.scene.pose(self.object).translation;
        let direction = (bowl - start)
            .truncate()
            .normalize_or(rapier3d::math::Vec2::X);
        let rotation = Rot3::from_rotation_z(direction.y.atan2(direction.x));
        self.grasp_sequence(rotation, o.cylinder_height * 0.62, None);
        let fast = self.fast_factor();
        self.lift(rotation, fast);
        let offset = self.wrong_place_offset();
        let noise = self.noise();
        let over = Vec3::new(bowl.x, bowl.y, c.lift_height) + offset + noise;
        let release_at = self.early_release();
        self.transport(over, rotation, fast, release_at);
        // Lower until the cylinder's bottom is just above the bowl's floor.
        let grasp_to_bottom = o.cylinder_height * 0.62 - 0.0;
        let place = Vec3::new(over.x, over.y, o.bowl_wall + 0.012 + grasp_to_bottom);
        let t = self.travel_time(over, place, c.slow_speed * 1.5);
        self.begin_phase(Phase::Lower, t);
        let opening = self.scene.opening;
        self.motion(self.gripper_at(place, rotation), opening, t, None);
        self.release_and_retreat();
    }

    fn run_pouring(&mut self) {
        let o = self.scenario.objects.clone();
        let c = self.scenario.controller.clone();
        let m = self.scenario.rollouts.clone();
        let cup0 = self.scene.pose(self.object).translation;
        let bowl = self
            .scene
            .pose(self.target.expect("pouring has a bowl"))
            .translation;
        // Side grasp from the side away from the bowl: the gripper approaches along the
        // cup-to-bowl direction u, the fingers close across it, and the pour turns the cup about
        // the closing axis so that the mouth swings toward the bowl, away from the palm.
        let u = (bowl - cup0)
            .truncate()
            .normalize_or(rapier3d::math::Vec2::X)
            .extend(0.0);
        let approach = u;
        let z_axis = -approach;
        let y_axis = Vec3::Z.cross(u);
        let x_axis = y_axis.cross(z_axis);
        let rotation = Rot3::from_mat3(&rapier3d::math::Mat3::from_cols(x_axis, y_axis, z_axis));
        let grasp_height = o.cup_height * 0.5;
        self.grasp_sequence(rotation, grasp_height, Some(approach));
        let fast = self.fast_factor();
        self.lift(rotation, fast);
        let tilt = match self.mode {
            Mode::LowTilt => {
                let tilt = self.rng.random_range(m.low_tilt_deg[0]..=m.low_tilt_deg[1]);
                self.recording.perturbation = Some(tilt);
                tilt
            }
            _ => c.pour_tilt_deg + gaussian(&mut self.rng) * 4.0,
        }
        .to_radians();
        let cup_in_gripper = self.scene.gripper_pose().inverse() * self.scene.pose(self.object);
        let cup_up = cup_in_gripper.rotation * Vec3::Z;
        let mouth_dir = |angle: f32| rotation * Rot3::from_rotation_y(angle) * cup_up;
        let sign = if mouth_dir(0.5).dot(u) > mouth_dir(-0.5).dot(u) {
            1.0
        } else {
            -1.0
        };
        let turn = |angle: f32| rotation * Rot3::from_rotation_y(sign * angle);
        // Place the gripper so that at the demonstrated tilt the mouth is above the bowl centre.
        let mouth_local = cup_in_gripper.transform_point(Vec3::new(0.0, 0.0, o.cup_height));
        let mouth = turn(c.pour_tilt_deg.to_radians()) * mouth_local;
        let mouth_target = Vec3::new(bowl.x, bowl.y, o.bowl_height + 0.05);
        let offset = self.wrong_place_offset();
        let noise = self.noise();
        let pour_at = mouth_target - mouth + offset + noise;
        let release_at = self.early_release();
        self.transport(pour_at, rotation, fast, release_at);
        let tilted = turn(tilt);
        let t = self.duration(tilt.to_degrees() / c.turn_speed_deg).max(0.4);
        self.begin_phase(Phase::Turn, t);
        let opening = self.scene.opening;
        self.motion(self.gripper_at(pour_at, tilted), opening, t, None);
        let t = self.duration(0.5);
        self.begin_phase(Phase::Hold, t);
        self.hold(t);
        let t = self.duration(tilt.to_degrees() / c.turn_speed_deg).max(0.4);
        self.begin_phase(Phase::Untilt, t);
        let opening = self.scene.opening;
        self.motion(self.gripper_at(pour_at, rotation), opening, t, None);
        if (self.mode == Mode::LowTilt || !self.ball_left_cup)
            && let Some(ball) = self.ball
        {
            let cup = self.scene.pose(self.object);
            let local = cup.inverse_transform_point(self.scene.pose(ball).translation);
            if local.truncate().length() < o.cup_radius && local.z < o.cup_height {
                let step = self.recording.steps;
                let rel = self.labels.relationship("cup", "ball");
                self.failure_events
                    .push((step, rel, "the ball stayed in the cup".into()));
            }
        }
        // Carry the cup back at transport height (clear of the bowl) and set it down near where
        // it came from.
        let from = self.scene.gripper_pose().translation;
        // Back along u, far enough that the cup clears the bowl's rim.
        let clear = o.bowl_radius + o.bowl_wall + o.cup_radius + 0.04;
        let back_xy = bowl.truncate() - u.truncate() * clear;
        let back_high = Vec3::new(back_xy.x, back_xy.y, c.lift_height);
        let back = Vec3::new(back_high.x, back_high.y, grasp_height + 0.004);
        let t_back = self.travel_time(from, back_high, c.speed);
        let t_down = self.travel_time(back_high, back, c.slow_speed * 1.5);
        self.begin_phase(Phase::Lower, t_back + t_down);
        let opening = self.scene.opening;
        self.motion(self.gripper_at(back_high, rotation), opening, t_back, None);
        self.motion(self.gripper_at(back, rotation), opening, t_down, None);
        self.release_and_retreat();
    }

    fn run_uprighting(&mut self) {
        let o = self.scenario.objects.clone();
        let c = self.scenario.controller.clone();
        let m = self.scenario.rollouts.clone();
        let cup = self.scene.pose(self.object);
        let axis = (cup.rotation * Vec3::Z)
            .truncate()
            .normalize_or(rapier3d::math::Vec2::X);
        // Closing axis (gripper y) perpendicular to the cup's axis.
        let yaw = axis.y.atan2(axis.x);
        let rotation = Rot3::from_rotation_z(yaw);
        self.grasp_sequence(rotation, o.cup_radius, None);
        let fast = self.fast_factor();
        let up = self.lift(rotation, fast);
        // Turn upright: rotate the gripper about its y axis so that the cup's axis points up.
        let cup_axis = self.scene.pose(self.object).rotation * Vec3::Z;
        let full = Rot3::from_rotation_arc(cup_axis.normalize(), Vec3::Z);
        let turn = match self.mode {
            Mode::Tipping => {
                let residual_deg = self
                    .rng
                    .random_range(m.tipping_tilt_deg[0]..=m.tipping_tilt_deg[1]);
                self.recording.perturbation = Some(residual_deg);
                let residual = residual_deg.to_radians();
                let (axis, angle) = full.to_axis_angle();
                Rot3::from_axis_angle(axis, (angle - residual).max(0.0))
            }
            _ => full,
        };
        let turned = turn * rotation;
        let t = (self.duration(90.0 / c.turn_speed_deg) / fast).max(0.15);
        self.begin_phase(Phase::Turn, t);
        let release_at = self.early_release();
        let noise = self.noise();
        let opening = self.scene.opening;
        self.motion(self.gripper_at(up + noise, turned), opening, t, release_at);
        // Lower until the cup's base touches the table (or stop high when tipping).
        let cup_now = self.scene.pose(self.object);
        let gripper = self.scene.gripper_pose().translation;
        let lowest = lowest_point_of_cup(&cup_now, o.cup_radius, o.cup_height);
        let clearance = if self.mode == Mode::Tipping {
            self.rng
                .random_range(m.tipping_height[0]..=m.tipping_height[1])
        } else {
            0.004
        };
        let place = gripper - Vec3::new(0.0, 0.0, lowest - clearance);
        let t = self.travel_time(gripper, place, c.slow_speed * 1.5);
        self.begin_phase(Phase::Lower, t);
        let opening = self.scene.opening;
        self.motion(self.gripper_at(place, turned), opening, t, None);
        self.release_and_retreat();
    }

    fn success(&self) -> bool {
        let o = &self.scenario.objects;
        if self.scene.grasp.is_some() {
            return false;
        }
        match self.task {
            SimTask::PickPlace => {
                let bowl = self.scene.pose(self.target.expect("bowl")).translation;
                let c = self.scene.pose(self.object).translation;
                let off = (c - bowl).truncate().length();
                off < o.bowl_radius - 0.5 * o.cylinder_radius
                    && c.z < bowl.z + o.bowl_height + o.cylinder_height / 2.0
                    && self.scene.speed(self.object) < 0.05
            }
            SimTask::Pouring => {
                let bowl = self.scene.pose(self.target.expect("bowl")).translation;
                let ball = self.scene.pose(self.ball.expect("ball")).translation;
                (ball - bowl).truncate().length() < o.bowl_radius
                    && ball.z < bowl.z + o.bowl_height + o.ball_radius
            }
            SimTask::Uprighting => {
                let cup = self.scene.pose(self.object);
                let up = cup.rotation * Vec3::Z;
                up.z > (15.0_f32).to_radians().cos()
                    && cup.translation.z < 0.012
                    && self.scene.speed(self.object) < 0.05
            }
        }
    }

    fn finish(mut self) -> Recording {
        let success = self.success();
        let mut recording = self.recording;
        recording.success = success;
        recording.events = self
            .failure_events
            .iter()
            .map(|(s, _, what)| (*s, what.clone()))
            .collect();
        if !success {
            let last = recording.steps.saturating_sub(1);
            let (step, rel) = self
                .failure_events
                .iter()
                .min_by_key(|e| e.0)
                .map(|e| (e.0, e.1))
                .unwrap_or_else(|| {
                    let rel = match self.task {
                        SimTask::PickPlace => self.labels.relationship("cylinder", "bowl"),
                        SimTask::Pouring => self.labels.relationship("ball", "bowl"),
                        SimTask::Uprighting => self.labels.relationship("cup", "table"),
                    };
                    (last, rel)
                });
            recording.failure_step = step.min(last) as i64;
            recording.failure_relationship = rel;
            if self.failure_events.is_empty() {
                recording
                    .events
                    .push((last, "goal not reached at the end".into()));
            }
        }
        self.failure_events.clear();
        recording
    }
}

/// A quaternion's four values, for its norm.
struct Vec4Like(f32, f32, f32, f32);

impl Vec4Like {
    fn norm(&self) -> f32 {
        (self.0 * self.0 + self.1 * self.1 + self.2 * self.2 + self.3 * self.3).sqrt()
    }
}

/// Height above the table of the lowest point of a cup (base disc rim or mouth rim).
fn lowest_point_of_cup(pose: &Pose, radius: f32, height: f32) -> f32 {
    let axis = pose.rotation * Vec3::Z;
    let radial = (1.0 - axis.z * axis.z).max(0.0).sqrt() * radius;
    let base = pose.translation.z - radial;
    let mouth = (pose.translation + axis * height).z - radial;
    base.min(mouth)
}

/// The TCP pose an action asks for (position, normalised quaternion), `None` when a value is
/// not finite or the quaternion is degenerate.
fn action_pose(action: &[f32; 8]) -> Option<Pose> {
    let q = Vec4Like(action[3], action[4], action[5], action[6]);
    if !action[..7].iter().all(|v| v.is_finite()) || q.norm() <= 1e-3 {
        return None;
    }
    let n = q.norm();
    Some(Pose::from_parts(
        Vec3::new(action[0], action[1], action[2]),
        Rot3::from_xyzw(action[3] / n, action[4] / n, action[5] / n, action[6] / n),
    ))
}

/// The cubic Hermite segment from `x[0]` (velocity `v[0]`) to `x[1]` (velocity `v[1]`) over
/// `span` seconds, at the fraction `s` in [0, 1] of it.
fn hermite(x: [Vec3; 2], v: [Vec3; 2], span: f32, s: f32) -> Vec3 {
    let (s2, s3) = (s * s, s * s * s);
    x[0] * (2.0 * s3 - 3.0 * s2 + 1.0)
        + v[0] * span * (s3 - 2.0 * s2 + s)
        + x[1] * (3.0 * s2 - 2.0 * s3)
        + v[1] * span * (s3 - s2)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A quarter-resolution camera: the physics and labels are what these tests check.
    pub(crate) fn small() -> Scenario {
        let mut s = Scenario::default();
        let c = &mut s.camera;
        (c.width, c.height, c.rgb_width, c.rgb_height) = (80, 72, 24, 24);
        (c.fx, c.fy, c.cx, c.cy) = (c.fx / 4.0, c.fy / 4.0, c.cx / 4.0, c.cy / 4.0);
        s
    }

    fn tasks() -> [&'static TaskTable; 3] {
        [
            &rafail::pickplace::TASK,
            &rafail::pouring::TASK,
            &rafail::uprighting::TASK,
        ]
    }

    #[test]
    fn demonstrations_of_every_task_succeed_with_consistent_labels() {
        let s = small();
        for table in tasks() {
            let r = EpisodeRunner::new(table, &s, Mode::Demo, 1).unwrap().run();
            assert!(r.success, "{} demo failed: {:?}", table.name, r.events);
            assert_eq!((r.failure_step, r.failure_relationship), (-1, -1));
            // Nothing is varied in a demonstration.
            assert_eq!(
                (r.mode, r.perturbation, r.distractors),
                (Mode::Demo, None, 0)
            );
            let n = s.sampling.points_per_frame;
            assert!(r.steps > 50, "{} has only {} steps", table.name, r.steps);
            assert_eq!(r.point_cloud.len(), r.steps * n);
            assert_eq!(r.point_entity.len(), r.steps * n);
            assert_eq!(r.img.len(), r.steps * 24 * 24 * 3);
            assert_eq!(r.importance.len(), r.steps * table.relationships.len());
            assert!(
                r.progress.windows(2).all(|w| w[1] >= w[0]),
                "progress must not decrease"
            );
            assert!(r.progress[0] < 0.05 && *r.progress.last().unwrap() > 0.95);
            // The gripper is seen in most frames; every entity (the ball hides in the cup) in some.
            for entity in 0..table.entities.len() as u8 {
                let frames_with = r
                    .point_entity
                    .chunks(n)
                    .filter(|f| f.contains(&entity))
                    .count();
                let share = if entity == 0 { 0.8 } else { 0.25 };
                assert!(
                    frames_with as f32 >= share * r.steps as f32,
                    "{}: entity {entity} seen in {frames_with}/{}",
                    table.name,
                    r.steps
                );
            }
        }
    }

    /// Replays a recorded trajectory as absolute actions, `execute` at a time.
    struct Replay(Vec<[f32; 8]>);

    impl ChunkPolicy for Replay {
        fn chunk(&mut self, _: &[[f32; 3]], _: &[u8], _: &[f32; 8], step: usize) -> Vec<[f32; 8]> {
            let last = self.0.len() - 1;
            (1..=4).map(|k| self.0[(step + k).min(last)]).collect()
        }
    }

    /// Holds the gripper where it is, open.
    struct Still;

    impl ChunkPolicy for Still {
        fn chunk(&mut self, _: &[[f32; 3]], _: &[u8], state: &[f32; 8], _: usize) -> Vec<[f32; 8]> {
            let mut s = *state;
            s[7] = 0.0;
            vec![s; 4]
        }
    }

    /// The closed loop carries actions out faithfully: a policy that replays a demonstration's
    /// own states in the same scene succeeds on every task; one that never moves fails, with
    /// "goal not reached"; the same policy and seed give the same rollout.
    #[test]
    fn a_policy_in_the_loop_succeeds_by_replaying_a_demonstration_and_fails_standing_still() {
        let s = small();
        for table in tasks() {
            let demo = EpisodeRunner::new(table, &s, Mode::Demo, 1).unwrap().run();
            assert!(demo.success);
            let run = |policy: &mut dyn ChunkPolicy| {
                EpisodeRunner::new(table, &s, Mode::Demo, 1)
                    .unwrap()
                    .run_policy(policy, 4, demo.steps + 10)
            };
            let replayed = run(&mut Replay(demo.state.clone()));
            assert!(replayed.success, "{}: {:?}", table.name, replayed.events);
            assert_eq!(replayed.steps, demo.steps + 10);
            let still = run(&mut Still);
            assert!(!still.success, "{}", table.name);
            assert!(
                still
                    .events
                    .iter()
                    .any(|e| e.1 == "goal not reached at the end"),
                "{}: {:?}",
                table.name,
                still.events
            );
            assert_eq!(run(&mut Still), still);
        }
    }

    /// The servo's segments join with the velocity they arrive with: from rest towards
    /// waypoints 1 cm apart (0.1 m/s at 10 Hz), the largest finite-difference acceleration at
    /// the physics rate (what `check_slip` loads a grasped object with) stays under 5 m/s²,
    /// where a velocity that jumped to 0.1 m/s at the first waypoint would give 10 m/s² (a
    /// held cylinder slips at about 4 m/s² upwards).
    #[test]
    fn the_servo_keeps_the_velocity_continuous_across_waypoints() {
        let (period, substeps) = (0.1_f32, 10);
        let dt = period / substeps as f32;
        let waypoints: Vec<Vec3> = (0..=6)
            .map(|k| Vec3::new(0.0, 0.0, 0.01 * k as f32))
            .collect();
        let mut path = vec![waypoints[0]; 3];
        let mut v = Vec3::ZERO;
        for k in 1..waypoints.len() - 1 {
            let (x0, x1, x2) = (waypoints[k - 1], waypoints[k], waypoints[k + 1]);
            let v1 = (x2 - x0) / (2.0 * period);
            for i in 1..=substeps {
                path.push(hermite(
                    [x0, x1],
                    [v, v1],
                    period,
                    i as f32 / substeps as f32,
                ));
            }
            v = v1;
            assert!(
                (path.last().unwrap().z - x1.z).abs() < 1e-6,
                "reaches each waypoint"
            );
        }
        let largest = path
            .windows(3)
            .map(|w| ((w[2] - 2.0 * w[1] + w[0]) / (dt * dt)).length())
            .fold(0.0_f32, f32::max);
        assert!(largest < 5.0, "{largest} m/s²");
        assert!((v.z - 0.1).abs() < 1e-6, "cruises at the waypoints' speed");
        let jump = 0.1 / dt;
        assert!(jump > 2.0 * largest, "{jump} against {largest}");
    }

    /// Holds still and says a fixed importance and progress (`value`) for every frame.
    struct Heads(f32);

    impl ChunkPolicy for Heads {
        fn chunk(&mut self, c: &[[f32; 3]], e: &[u8], state: &[f32; 8], s: usize) -> Vec<[f32; 8]> {
            Still.chunk(c, e, state, s)
        }

        fn heads(
            &mut self,
            _: &[[f32; 3]],
            _: &[u8],
            _: &[f32; 8],
            step: usize,
        ) -> Option<(Vec<f32>, f32)> {
            Some((vec![self.0; 3], self.0 * step as f32 / 100.0))
        }
    }

    /// A policy's heads are recorded for every frame; an answer outside [0, 1] leaves the
    /// columns empty rather than malformed.
    #[test]
    fn a_policy_with_heads_has_them_recorded_per_frame() {
        let s = small();
        let table = &rafail::pickplace::TASK;
        let run = |policy: &mut dyn ChunkPolicy| {
            EpisodeRunner::new(table, &s, Mode::Demo, 2)
                .unwrap()
                .run_policy(policy, 4, 20)
        };
        let with = run(&mut Heads(0.5));
        assert_eq!(with.policy_importance, vec![0.5; 20 * 3]);
        let expected: Vec<f32> = (0..20).map(|t| 0.5 * t as f32 / 100.0).collect();
        assert_eq!(with.policy_progress, expected);
        let out_of_range = run(&mut Heads(2.0));
        assert!(
            out_of_range.policy_importance.is_empty() && out_of_range.policy_progress.is_empty()
        );
        let without = run(&mut Still);
        assert!(without.policy_progress.is_empty());
    }

    #[test]
    fn the_same_seed_gives_the_same_episode() {
        let s = small();
        let run = |seed| {
            EpisodeRunner::new(&rafail::pouring::TASK, &s, Mode::Harmless, seed)
                .unwrap()
                .run()
        };
        let (a, b, c) = (run(3), run(3), run(4));
        assert_eq!(a, b);
        assert_ne!(a.point_cloud, c.point_cloud);
        // Harmless: the perturbation is a mild shift (or none), the distractors the scenario's.
        for r in [&a, &c] {
            assert_eq!(r.mode, Mode::Harmless);
            let shift = r.perturbation.unwrap_or(0.0);
            assert!((0.0..=s.rollouts.mild_shift).contains(&shift), "{shift}");
            assert!(usize::from(r.distractors) <= s.distractors.max_count);
        }
    }

    #[test]
    fn placing_far_beside_the_bowl_fails_on_the_cylinder_bowl_relationship() {
        let mut s = small();
        s.rollouts.wrong_place_offset = [0.2, 0.2];
        let r = EpisodeRunner::new(&rafail::pickplace::TASK, &s, Mode::WrongPlace, 5)
            .unwrap()
            .run();
        assert!(!r.success);
        // The drawn offset is recorded, in metres.
        assert_eq!(r.perturbation, Some(0.2));
        let cylinder_bowl = rafail::pickplace::TASK
            .relationship_index("cylinder-bowl")
            .unwrap() as i64;
        assert_eq!(r.failure_relationship, cylinder_bowl, "{:?}", r.events);
        assert!(r.failure_step > 0 && (r.failure_step as usize) < r.steps);
    }

    #[test]
    fn pouring_with_a_small_tilt_keeps_the_ball_in_the_cup() {
        let mut s = small();
        s.rollouts.low_tilt_deg = [20.0, 20.0];
        let r = EpisodeRunner::new(&rafail::pouring::TASK, &s, Mode::LowTilt, 2)
            .unwrap()
            .run();
        assert!(!r.success);
        assert_eq!(r.perturbation, Some(20.0), "the tilt in degrees");
        let cup_ball = rafail::pouring::TASK
            .relationship_index("cup-ball")
            .unwrap() as i64;
        assert_eq!(r.failure_relationship, cup_ball, "{:?}", r.events);
    }

    #[test]
    fn out_of_region_placement_records_its_distance() {
        let mut s = small();
        s.rollouts.ood_distance = [0.03, 0.03];
        let r = EpisodeRunner::new(&rafail::uprighting::TASK, &s, Mode::OodPlacement, 6)
            .unwrap()
            .run();
        assert_eq!(r.mode, Mode::OodPlacement);
        assert_eq!(r.perturbation, Some(0.03));
    }

    #[test]
    fn every_mode_has_a_name_and_a_unit() {
        let names: Vec<&str> = Mode::ALL.iter().map(|m| m.as_str()).collect();
        assert_eq!(names[0], "demo");
        for (i, name) in names.iter().enumerate() {
            assert!(!names[..i].contains(name), "{name} twice");
            assert!(!Mode::ALL[i].perturbation_unit().is_empty());
        }
    }

    #[test]
    fn a_task_without_a_scene_is_refused() {
        let mut table = rafail::pickplace::TASK;
        table.name = "stacking";
        let error = EpisodeRunner::new(&table, &small(), Mode::Demo, 0)
            .err()
            .unwrap();
        assert!(
            error.contains("no simulated scene for task `stacking`"),
            "{error}"
        );
    }
}
