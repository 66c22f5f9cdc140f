//! The physical scene: rapier3d bodies and colliders for the table, the task objects, the
//! distractors and the parallel-jaw gripper, plus the grasp model.
//!
//! Frame: robot base, z up, table top at z = 0. Objects are dynamic rigid bodies with mass and
//! friction; bowls and cups are concave compound colliders (a bottom disc and a ring of wall
//! boxes). The gripper is one kinematic body (palm and two finger colliders whose offsets follow
//! the opening) that tracks the controller's pose.
//!
//! Grasp model: closing the fingers probes the object along the closing axis. A grasp forms only
//! when both pads touch the object with contact normals inside the friction cone (an off-centre
//! grasp on a round object squeezes it out instead). A formed grasp is a fixed joint that breaks
//! when the force or the torque needed to carry the object (gravity plus the gripper's
//! acceleration) exceeds what pad friction can transmit: fast motion and off-centre grasps slip.
//! Outcomes are then whatever the physics does with the object.

use std::f32::consts::FRAC_PI_2;

use rapier3d::math::{Pose, Rot3, Vec3};
use rapier3d::prelude::*;

use crate::camera::{BACKGROUND, Primitive, PrimitiveShape};
use crate::scenario::{GripperConfig, ObjectConfig};

/// Material colours (RGB albedo), indexed by the material id stored in collider user data.
pub const PALETTE: [[f32; 3]; 10] = [
    [0.55, 0.42, 0.30], // 0 table (wood)
    [0.25, 0.25, 0.28], // 1 gripper (dark metal)
    [0.85, 0.55, 0.25], // 2 cylinder (light wood)
    [0.85, 0.85, 0.90], // 3 bowl (white ceramic)
    [0.80, 0.15, 0.15], // 4 cup (red plastic)
    [0.95, 0.85, 0.10], // 5 ball (yellow)
    [0.20, 0.60, 0.30], // 6 distractor green
    [0.45, 0.25, 0.65], // 7 distractor purple
    [0.15, 0.55, 0.75], // 8 distractor cyan
    [0.60, 0.60, 0.62], // 9 robot arm (grey)
];

/// The kind of task object.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObjectKind {
    /// A solid upright cylinder (pickplace).
    Cylinder,
    /// An open bowl (target).
    Bowl,
    /// An open cup.
    Cup,
    /// A ball.
    Ball,
    /// Anything in the background.
    Distractor,
}

/// A dynamic object in the scene.
#[derive(Clone, Copy, Debug)]
pub struct SceneObject {
    /// What it is.
    pub kind: ObjectKind,
    /// Its body.
    pub body: RigidBodyHandle,
    /// Entity label (spec index) or background.
    pub label: u8,
}

/// An active grasp: a fixed joint between the gripper and an object.
#[derive(Clone, Copy, Debug)]
pub struct Grasp {
    /// Index into [`Scene::objects`].
    pub object: usize,
    joint: ImpulseJointHandle,
    /// Cosine of the contact normal tilt (1 for a centred grasp).
    normal_cos: f32,
}

/// Why a grasp ended without a release.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SlipCause {
    /// The carried force exceeded pad friction.
    Force,
    /// The torque about the closing axis exceeded pad friction.
    Torque,
}

/// The whole physical scene.
#[allow(missing_debug_implementations)] // rapier's PhysicsWorld has no Debug
pub struct Scene {
    /// rapier state.
    pub world: PhysicsWorld,
    /// The kinematic gripper body.
    pub gripper: RigidBodyHandle,
    palm: ColliderHandle,
    fingers: [ColliderHandle; 2],
    /// Current finger opening between the pads.
    pub opening: f32,
    /// Task objects and distractors.
    pub objects: Vec<SceneObject>,
    /// The current grasp.
    pub grasp: Option<Grasp>,
    gripper_config: GripperConfig,
    gripper_label: u8,
    physics_dt: f32,
    /// Gripper positions after the last three physics steps (oldest first).
    previous_positions: [Vec3; 3],
    /// Gripper orientations after the last three physics steps (oldest first).
    previous_rotations: [Rot3; 3],
}

const FINGER_HALF: Vec3 = Vec3::new(0.010, 0.006, 0.0);
const PAD_TIP_BELOW_ORIGIN: f32 = 0.015;
const PALM_HALF: Vec3 = Vec3::new(0.025, 0.06, 0.015);

fn user_data(label: u8, material: u8) -> u128 {
    u128::from(label) | (u128::from(material) << 8)
}

fn z_cylinder(half_height: f32, radius: f32) -> (Rot3, SharedShape) {
    (
        Rot3::from_rotation_x(FRAC_PI_2),
        SharedShape::cylinder(half_height, radius),
    )
}

/// Compound collider of an open container: a bottom disc and a ring of wall boxes.
fn container(
    outer_radius: f32,
    height: f32,
    wall: f32,
    segments: usize,
) -> Vec<(Pose, SharedShape)> {
    let mut parts = Vec::with_capacity(segments + 1);
    let (rotation, disc) = z_cylinder(wall / 2.0, outer_radius);
    parts.push((
        Pose::from_parts(Vec3::new(0.0, 0.0, wall / 2.0), rotation),
        disc,
    ));
    let ring = outer_radius - wall / 2.0;
    let tangential = std::f32::consts::PI * ring / segments as f32 * 1.08;
    for i in 0..segments {
        let angle = i as f32 / segments as f32 * std::f32::consts::TAU;
        let centre = Vec3::new(ring * angle.cos(), ring * angle.sin(), height / 2.0);
        parts.push((
            Pose::from_parts(centre, Rot3::from_rotation_z(angle)),
            SharedShape::cuboid(wall / 2.0, tangential, height / 2.0),
        ));
    }
    parts
}

impl Scene {
    /// An empty scene with the table and the open gripper at `gripper_pose`.
    pub fn new(
        gripper_config: &GripperConfig,
        gripper_label: u8,
        table_label: u8,
        friction: f32,
        physics_dt: f32,
        gripper_pose: Pose,
    ) -> Scene {
        let mut world = PhysicsWorld::new();
        world.gravity = Vec3::new(0.0, 0.0, -9.81);
        world.integration_parameters.dt = physics_dt;
        world.integration_parameters.num_solver_iterations = 8;
        world.insert(
            RigidBodyBuilder::fixed().translation(Vec3::new(0.55, 0.0, -0.02)),
            ColliderBuilder::cuboid(0.6, 0.6, 0.02)
                .friction(friction)
                .user_data(user_data(table_label, 0)),
        );
        let gripper =
            world.insert_body(RigidBodyBuilder::kinematic_position_based().pose(gripper_pose));
        let palm_z = gripper_config.finger_length - PAD_TIP_BELOW_ORIGIN + PALM_HALF.z;
        let palm = world.insert_collider(
            ColliderBuilder::cuboid(PALM_HALF.x, PALM_HALF.y, PALM_HALF.z)
                .translation(Vec3::new(0.0, 0.0, palm_z))
                .friction(gripper_config.pad_friction)
                .user_data(user_data(gripper_label, 1)),
            Some(gripper),
        );
        let finger_half_z = gripper_config.finger_length / 2.0;
        let fingers = [-1.0_f32, 1.0].map(|side| {
            world.insert_collider(
                ColliderBuilder::cuboid(FINGER_HALF.x, FINGER_HALF.y, finger_half_z)
                    .translation(Scene::finger_offset(
                        gripper_config,
                        gripper_config.max_opening,
                        side,
                    ))
                    .friction(gripper_config.pad_friction)
                    .user_data(user_data(gripper_label, 1)),
                Some(gripper),
            )
        });
        Scene {
            world,
            gripper,
            palm,
            fingers,
            opening: gripper_config.max_opening,
            objects: Vec::new(),
            grasp: None,
            gripper_config: gripper_config.clone(),
            gripper_label,
            physics_dt,
            previous_positions: [gripper_pose.translation; 3],
            previous_rotations: [gripper_pose.rotation; 3],
        }
    }

    fn finger_offset(config: &GripperConfig, opening: f32, side: f32) -> Vec3 {
        Vec3::new(
            0.0,
            side * (opening / 2.0 + FINGER_HALF.y),
            config.finger_length / 2.0 - PAD_TIP_BELOW_ORIGIN,
        )
    }

    fn add_object(
        &mut self,
        kind: ObjectKind,
        label: u8,
        body: RigidBodyBuilder,
        collider: ColliderBuilder,
    ) -> usize {
        let (body, _) = self.world.insert(body, collider);
        self.objects.push(SceneObject { kind, body, label });
        self.objects.len() - 1
    }

    /// An upright solid cylinder standing on the table at (x, y).
    pub fn add_cylinder(&mut self, o: &ObjectConfig, label: u8, x: f32, y: f32) -> usize {
        let (rotation, shape) = z_cylinder(o.cylinder_height / 2.0, o.cylinder_radius);
        self.add_object(
            ObjectKind::Cylinder,
            label,
            RigidBodyBuilder::dynamic()
                .translation(Vec3::new(x, y, o.cylinder_height / 2.0 + 0.001))
                .ccd_enabled(true),
            ColliderBuilder::new(shape)
                .rotation(rotation.to_scaled_axis())
                .mass(o.cylinder_mass)
                .friction(o.friction)
                .user_data(user_data(label, 2)),
        )
    }

    /// The open bowl on the table at (x, y).
    pub fn add_bowl(&mut self, o: &ObjectConfig, label: u8, x: f32, y: f32) -> usize {
        let outer = o.bowl_radius + o.bowl_wall;
        self.add_object(
            ObjectKind::Bowl,
            label,
            RigidBodyBuilder::dynamic().translation(Vec3::new(x, y, 0.001)),
            ColliderBuilder::compound(container(
                outer,
                o.bowl_height,
                o.bowl_wall,
                o.wall_segments,
            ))
            .mass(o.bowl_mass)
            .friction(o.friction)
            .user_data(user_data(label, 3)),
        )
    }

    /// The open cup with its base centre at `pose` (upright: identity rotation).
    pub fn add_cup(&mut self, o: &ObjectConfig, label: u8, pose: Pose) -> usize {
        self.add_object(
            ObjectKind::Cup,
            label,
            RigidBodyBuilder::dynamic().pose(pose).ccd_enabled(true),
            ColliderBuilder::compound(container(
                o.cup_radius,
                o.cup_height,
                o.cup_wall,
                o.wall_segments,
            ))
            .mass(o.cup_mass)
            .friction(o.friction)
            .user_data(user_data(label, 4)),
        )
    }

    /// A ball at `centre`.
    pub fn add_ball(&mut self, o: &ObjectConfig, label: u8, centre: Vec3) -> usize {
        self.add_object(
            ObjectKind::Ball,
            label,
            RigidBodyBuilder::dynamic()
                .translation(centre)
                .ccd_enabled(true),
            ColliderBuilder::ball(o.ball_radius)
                .mass(o.ball_mass)
                .friction(o.friction)
                .restitution(0.2)
                .user_data(user_data(label, 5)),
        )
    }

    /// A background distractor: shape 0 box, 1 cylinder, 2 sphere, with half size `size`.
    pub fn add_distractor(
        &mut self,
        shape: usize,
        size: f32,
        x: f32,
        y: f32,
        material: u8,
        yaw: f32,
    ) -> usize {
        let (collider, half_height) = match shape % 3 {
            0 => (ColliderBuilder::cuboid(size, size * 0.8, size), size),
            1 => {
                let (rotation, shape) = z_cylinder(size * 1.3, size * 0.7);
                (
                    ColliderBuilder::new(shape).rotation(rotation.to_scaled_axis()),
                    size * 1.3,
                )
            }
            _ => (ColliderBuilder::ball(size), size),
        };
        self.add_object(
            ObjectKind::Distractor,
            BACKGROUND,
            RigidBodyBuilder::dynamic()
                .translation(Vec3::new(x, y, half_height + 0.001))
                .rotation(Vec3::new(0.0, 0.0, yaw)),
            collider
                .density(300.0)
                .friction(0.6)
                .user_data(user_data(BACKGROUND, material)),
        )
    }

    /// Pose of an object's body.
    pub fn pose(&self, object: usize) -> Pose {
        *self.world.bodies[self.objects[object].body].position()
    }

    /// Linear speed of an object.
    pub fn speed(&self, object: usize) -> f32 {
        self.world.bodies[self.objects[object].body]
            .linvel()
            .length()
    }

    /// The gripper's current pose (the point between the pads).
    pub fn gripper_pose(&self) -> Pose {
        *self.world.bodies[self.gripper].position()
    }

    /// Renderable primitives of every collider, plus the robot's wrist link above the gripper,
    /// with the number of leading primitives that never move (fixed bodies).
    pub fn primitives(&self) -> (Vec<Primitive>, usize) {
        let mut out = Vec::with_capacity(64);
        let mut static_count = 0;
        let is_fixed = |collider: &Collider| {
            collider
                .parent()
                .is_some_and(|body| self.world.bodies[body].is_fixed())
        };
        for fixed in [true, false] {
            for (_, collider) in self
                .world
                .colliders
                .iter()
                .filter(|(_, c)| is_fixed(c) == fixed)
            {
                let data = collider.user_data;
                let label = (data & 0xff) as u8;
                let color = PALETTE[((data >> 8) & 0xff) as usize % PALETTE.len()];
                push_primitives(
                    &mut out,
                    *collider.position(),
                    collider.shape(),
                    label,
                    color,
                );
            }
            if fixed {
                static_count = out.len();
            }
        }
        let gripper = self.gripper_pose();
        let top = self.gripper_config.finger_length - PAD_TIP_BELOW_ORIGIN + 2.0 * PALM_HALF.z;
        out.push(Primitive {
            pose: gripper
                * Pose::from_parts(
                    Vec3::new(0.0, 0.0, top + 0.10),
                    Rot3::from_rotation_x(FRAC_PI_2),
                ),
            shape: PrimitiveShape::Cylinder(0.10, 0.035),
            label: BACKGROUND,
            color: PALETTE[9],
        });
        (out, static_count)
    }

    fn object_primitives(&self, object: usize) -> Vec<Primitive> {
        let body = &self.world.bodies[self.objects[object].body];
        let mut out = Vec::new();
        for &handle in body.colliders() {
            let collider = &self.world.colliders[handle];
            push_primitives(
                &mut out,
                *collider.position(),
                collider.shape(),
                0,
                [0.0; 3],
            );
        }
        out
    }

    /// Moves the fingers to `opening` (they are collider offsets of the kinematic body).
    pub fn set_opening(&mut self, opening: f32) {
        let opening = opening.clamp(0.0, self.gripper_config.max_opening);
        self.opening = opening;
        for (side, handle) in [-1.0_f32, 1.0].into_iter().zip(self.fingers) {
            let offset = Scene::finger_offset(&self.gripper_config, opening, side);
            self.world.colliders[handle].set_position_wrt_parent(Pose::from_translation(offset));
        }
    }

    /// Probes along the closing axis at three pad heights: `(width, centre offset along the axis,
    /// smallest normal cosine)` where both pads would touch `object`, or `None` when they do not.
    pub fn probe_grasp(&self, object: usize) -> Option<(f32, f32, f32)> {
        let pose = self.gripper_pose();
        let axis = pose.transform_vector(Vec3::Y);
        let reach = self.gripper_config.max_opening / 2.0 + 0.01;
        let primitives = self.object_primitives(object);
        let cast = |origin: Vec3, dir: Vec3| {
            primitives
                .iter()
                .filter_map(|p| p.intersect(origin, dir))
                .min_by(|a, b| a.0.total_cmp(&b.0))
        };
        let mut best: Option<(f32, f32, f32)> = None;
        for level in [-0.008_f32, 0.0, 0.008] {
            let centre = pose.transform_point(Vec3::new(0.0, 0.0, level));
            let (Some((t_plus, n_plus)), Some((t_minus, n_minus))) = (
                cast(centre + axis * reach, -axis),
                cast(centre - axis * reach, axis),
            ) else {
                continue;
            };
            let (y_plus, y_minus) = (reach - t_plus, t_minus - reach);
            if y_plus <= y_minus {
                continue;
            }
            let cos = n_plus.dot(axis).abs().min(n_minus.dot(axis).abs());
            let candidate = (y_plus - y_minus, (y_plus + y_minus) / 2.0, cos);
            if best.is_none_or(|b| candidate.2 > b.2) {
                best = Some(candidate);
            }
        }
        best
    }

    /// Tries to grasp `object` with the fingers closed on it. Returns whether a grasp formed.
    pub fn try_grasp(&mut self, object: usize) -> bool {
        let Some((width, offset, cos)) = self.probe_grasp(object) else {
            return false;
        };
        let mu = self.gripper_config.pad_friction;
        // Friction cone: the pads hold only if the contact normals tilt less than atan(mu).
        if width > self.gripper_config.max_opening || cos < 1.0 / (1.0 + mu * mu).sqrt() {
            return false;
        }
        self.set_opening(width);
        // Closing centres the object between the pads: it shifts by the centre offset.
        let gripper = self.gripper_pose();
        let mut object_pose = self.pose(object);
        object_pose.translation -= gripper.transform_vector(Vec3::new(0.0, offset, 0.0));
        let body = self.objects[object].body;
        self.world.bodies[body].set_position(object_pose, true);
        self.world.bodies[body].set_linvel(Vec3::ZERO, true);
        let relative = gripper.inverse() * object_pose;
        let joint = FixedJointBuilder::new()
            .local_frame1(relative)
            .local_frame2(Pose::IDENTITY)
            .contacts_enabled(false);
        let joint = self
            .world
            .impulse_joints
            .insert(self.gripper, body, joint, true);
        self.grasp = Some(Grasp {
            object,
            joint,
            normal_cos: cos,
        });
        true
    }

    /// Opens the grasp (release) and the fingers.
    pub fn release(&mut self) {
        if let Some(grasp) = self.grasp.take() {
            self.world.impulse_joints.remove(grasp.joint, true);
        }
    }

    /// Checks the held object against pad friction after a physics step; breaks the grasp when
    /// it cannot be carried. `extra_mass` is carried load not in the object (a ball in a cup).
    pub fn check_slip(&mut self, extra_mass: f32) -> Option<SlipCause> {
        let grasp = self.grasp?;
        let gripper = self.gripper_pose();
        let p = gripper.translation;
        let dt = self.physics_dt;
        let [p0, p1, p2] = self.previous_positions;
        let acceleration = (p2 - 2.0 * p1 + p0) / (dt * dt);
        let body = &self.world.bodies[self.objects[grasp.object].body];
        let mass = body.mass() + extra_mass;
        let load = (acceleration - self.world.gravity) * mass;
        let normal_force = 2.0 * self.gripper_config.grip_force * grasp.normal_cos;
        let force_capacity = self.gripper_config.pad_friction * normal_force;
        let axis = gripper.transform_vector(Vec3::Y);
        let lever = body.center_of_mass() - p;
        // Turning the object about the pad axis also takes torque: its inertia about that axis
        // (from its bounding box) times the gripper's angular acceleration.
        let [q0, q1, q2] = self.previous_rotations;
        let angular_velocity = |a: Rot3, b: Rot3| (b * a.inverse()).to_scaled_axis() / dt;
        let angular_acceleration = (angular_velocity(q1, q2) - angular_velocity(q0, q1)) / dt;
        let inertia = self.inertia_about(grasp.object, axis);
        let torque = (lever.cross(load).dot(axis) + inertia * angular_acceleration.dot(axis)).abs();
        let torque_capacity = force_capacity * self.gripper_config.patch_radius;
        // Load along the closing axis presses into a pad (taken by its normal force); only the
        // load tangential to the pads has to be carried by friction.
        let tangential = load - axis * load.dot(axis);
        let cause = if tangential.length() > force_capacity {
            Some(SlipCause::Force)
        } else if torque > torque_capacity {
            Some(SlipCause::Torque)
        } else {
            None
        };
        if cause.is_some() {
            self.release();
            // The pads no longer squeeze: back off so the object is free to slide out.
            let opening = self.opening + 0.01;
            self.set_opening(opening);
        }
        cause
    }

    /// Moment of inertia of `object` about a line through its centre of mass along `axis`,
    /// approximated by a solid box of its bounding extents.
    fn inertia_about(&self, object: usize, axis: Vec3) -> f32 {
        let body = &self.world.bodies[self.objects[object].body];
        let rotation = *body.rotation();
        let mut half = Vec3::ZERO;
        for primitive in self.object_primitives(object) {
            let extent = match primitive.shape {
                PrimitiveShape::Box(h) => h.length(),
                PrimitiveShape::Cylinder(h, r) => (h * h + r * r).sqrt(),
                PrimitiveShape::Sphere(r) => r,
            };
            let local = rotation.inverse() * (primitive.pose.translation - body.center_of_mass());
            half = half.max(local.abs() + Vec3::splat(extent * 0.5));
        }
        let a = rotation.inverse() * axis;
        let m = body.mass();
        // Box inertia about its principal axes, projected on the local axis direction.
        let ixx = m * (half.y * half.y + half.z * half.z) / 3.0;
        let iyy = m * (half.x * half.x + half.z * half.z) / 3.0;
        let izz = m * (half.x * half.x + half.y * half.y) / 3.0;
        ixx * a.x * a.x + iyy * a.y * a.y + izz * a.z * a.z
    }

    /// Moves the kinematic gripper to `target` over the next physics step and steps the world.
    pub fn step(&mut self, target: Pose) {
        self.world.bodies[self.gripper].set_next_kinematic_position(target);
        self.world.step();
        let pose = self.gripper_pose();
        let [_, p1, p2] = self.previous_positions;
        self.previous_positions = [p1, p2, pose.translation];
        let [_, q1, q2] = self.previous_rotations;
        self.previous_rotations = [q1, q2, pose.rotation];
    }

    /// Re-seeds the acceleration estimate (after placing the gripper without motion).
    pub fn reset_motion_history(&mut self) {
        let pose = self.gripper_pose();
        self.previous_positions = [pose.translation; 3];
        self.previous_rotations = [pose.rotation; 3];
    }

    /// Label of the gripper entity.
    pub fn gripper_label(&self) -> u8 {
        self.gripper_label
    }

    /// The palm collider (for tests).
    pub fn palm(&self) -> ColliderHandle {
        self.palm
    }
}

fn push_primitives(
    out: &mut Vec<Primitive>,
    pose: Pose,
    shape: &dyn Shape,
    label: u8,
    color: [f32; 3],
) {
    let primitive = |shape| Primitive {
        pose,
        shape,
        label,
        color,
    };
    if let Some(cuboid) = shape.as_cuboid() {
        out.push(primitive(PrimitiveShape::Box(cuboid.half_extents)));
    } else if let Some(cylinder) = shape.as_cylinder() {
        out.push(primitive(PrimitiveShape::Cylinder(
            cylinder.half_height,
            cylinder.radius,
        )));
    } else if let Some(ball) = shape.as_ball() {
        out.push(primitive(PrimitiveShape::Sphere(ball.radius)));
    } else if let Some(compound) = shape.as_compound() {
        for (child_pose, child) in compound.shapes() {
            push_primitives(out, pose * *child_pose, child.as_ref(), label, color);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::Scenario;

    fn scene() -> (Scene, ObjectConfig) {
        let scenario = Scenario::default();
        let pose = Pose::from_translation(Vec3::new(0.3, 0.3, 0.4));
        (
            Scene::new(&scenario.gripper, 0, BACKGROUND, 0.6, 1.0 / 100.0, pose),
            scenario.objects,
        )
    }

    fn settle(scene: &mut Scene, seconds: f32) {
        let target = scene.gripper_pose();
        for _ in 0..(seconds * 100.0) as usize {
            scene.step(target);
        }
    }

    #[test]
    fn a_cylinder_dropped_above_the_bowl_ends_inside_it() {
        let (mut scene, o) = scene();
        let bowl = scene.add_bowl(&o, 2, 0.55, 0.1);
        let cylinder = scene.add_cylinder(&o, 1, 0.55, 0.1);
        let lifted = Pose::from_translation(Vec3::new(0.55, 0.1, 0.15));
        let body = scene.objects[cylinder].body;
        scene.world.bodies[body].set_position(lifted, true);
        settle(&mut scene, 2.0);
        let (c, b) = (
            scene.pose(cylinder).translation,
            scene.pose(bowl).translation,
        );
        let horizontal = (c - b).truncate().length();
        assert!(
            horizontal < o.bowl_radius,
            "cylinder {horizontal} m from the bowl centre"
        );
        assert!(
            c.z < o.bowl_height + o.cylinder_height / 2.0,
            "cylinder at z = {}",
            c.z
        );
    }

    #[test]
    fn a_cylinder_dropped_beside_the_bowl_does_not_end_inside() {
        let (mut scene, o) = scene();
        let bowl = scene.add_bowl(&o, 2, 0.55, 0.1);
        let cylinder = scene.add_cylinder(&o, 1, 0.55, 0.1 + o.bowl_radius + 0.06);
        let body = scene.objects[cylinder].body;
        let lifted = Pose::from_translation(Vec3::new(0.55, 0.1 + o.bowl_radius + 0.06, 0.15));
        scene.world.bodies[body].set_position(lifted, true);
        settle(&mut scene, 2.0);
        let (c, b) = (
            scene.pose(cylinder).translation,
            scene.pose(bowl).translation,
        );
        assert!((c - b).truncate().length() > o.bowl_radius + o.bowl_wall);
    }

    #[test]
    fn a_held_cylinder_stays_at_rest_and_slips_under_hard_acceleration() {
        let (mut scene, o) = scene();
        let cylinder = scene.add_cylinder(&o, 1, 0.5, 0.0);
        settle(&mut scene, 0.3);
        let grasp = Pose::from_translation(Vec3::new(0.5, 0.0, 0.06));
        scene.world.bodies[scene.gripper].set_position(grasp, true);
        scene.reset_motion_history();
        assert!(scene.try_grasp(cylinder));
        // Holding still: gravity alone is within pad friction.
        for _ in 0..50 {
            scene.step(grasp);
            assert_eq!(scene.check_slip(0.0), None);
        }
        // Slow constant velocity (2 cm/s, reached within one step at 2 m/s^2): no slip either.
        for i in 1..=50 {
            scene.step(Pose::from_translation(
                grasp.translation + Vec3::new(0.0002 * i as f32, 0.0, 0.0),
            ));
            assert_eq!(scene.check_slip(0.0), None, "step {i}");
        }
        // A jerk of 0.05 m within one 10 ms step (500 m/s^2) tears it out.
        let at = scene.gripper_pose().translation;
        scene.step(Pose::from_translation(at + Vec3::new(0.05, 0.0, 0.0)));
        assert_eq!(scene.check_slip(0.0), Some(SlipCause::Force));
        assert!(scene.grasp.is_none());
    }

    #[test]
    fn a_centred_grasp_forms_and_an_off_centre_one_squeezes_out() {
        let (mut scene, o) = scene();
        let cylinder = scene.add_cylinder(&o, 1, 0.5, 0.0);
        settle(&mut scene, 0.3);
        let at = |y: f32| Pose::from_translation(Vec3::new(0.5 + y, 0.0, 0.06));
        // Offset along the gripper's x axis (perpendicular to the closing axis y).
        scene.world.bodies[scene.gripper].set_position(at(o.cylinder_radius * 0.8), true);
        assert!(
            !scene.try_grasp(cylinder),
            "an 80% off-centre grasp must not hold"
        );
        scene.world.bodies[scene.gripper].set_position(at(0.002), true);
        assert!(scene.try_grasp(cylinder));
        assert!(
            (scene.opening - 2.0 * o.cylinder_radius).abs() < 2e-3,
            "{}",
            scene.opening
        );
    }
}
