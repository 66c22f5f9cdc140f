//! The scenario file: every variation parameter of the benchmark in one TOML document.
//!
//! `rafail sim --print-scenario` prints [`Scenario::default`] as TOML; `--scenario FILE` reads a
//! (possibly partial) file over the defaults. All lengths are metres, masses kilograms, angles
//! degrees, times seconds, in the robot base frame (z up, table top at z = 0).

use serde::{Deserialize, Serialize};

/// All parameters of scene generation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[derive(Default)]
pub struct Scenario {
    /// The depth camera.
    pub camera: CameraConfig,
    /// Sensor and segmentation noise.
    pub noise: NoiseConfig,
    /// Point-cloud cropping and sampling.
    pub sampling: SamplingConfig,
    /// Object sizes, masses and friction.
    pub objects: ObjectConfig,
    /// The gripper and its grasp model.
    pub gripper: GripperConfig,
    /// Where objects are placed in demonstrations (nominal regions).
    pub regions: RegionConfig,
    /// The scripted controller.
    pub controller: ControllerConfig,
    /// Background distractor objects.
    pub distractors: DistractorConfig,
    /// The mix of harmless variations and failure modes in rollouts.
    pub rollouts: RolloutMix,
    /// Physics integration.
    pub physics: PhysicsConfig,
}

impl Scenario {
    /// Parses a scenario; missing fields take their defaults, unknown fields are errors.
    pub fn from_toml(text: &str) -> Result<Scenario, String> {
        let scenario: Scenario = toml::from_str(text).map_err(|e| e.to_string())?;
        scenario.validate()?;
        Ok(scenario)
    }

    /// The scenario as TOML (what `--print-scenario` prints).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a scenario always serialises")
    }

    /// Checks values that would make generation meaningless or crash.
    pub fn validate(&self) -> Result<(), String> {
        let c = &self.camera;
        if c.width == 0 || c.height == 0 || c.rgb_width == 0 || c.rgb_height == 0 {
            return Err("camera: image sizes must be positive".into());
        }
        if !(c.fx > 0.0 && c.fy > 0.0) {
            return Err("camera: fx and fy must be positive".into());
        }
        if self.sampling.points_per_frame == 0 {
            return Err("sampling.points_per_frame must be positive".into());
        }
        if !(self.physics.substeps >= 1 && self.physics.control_hz > 0.0) {
            return Err("physics: substeps >= 1 and control_hz > 0 required".into());
        }
        let m = &self.rollouts;
        let weights = [
            m.harmless,
            m.ood_placement,
            m.off_centre_grasp,
            m.early_release,
            m.fast_transport,
            m.wrong_place,
            m.low_tilt,
            m.tipping,
        ];
        if weights.iter().any(|w| w.is_nan() || *w < 0.0) || weights.iter().sum::<f32>() <= 0.0 {
            return Err("rollouts: mode weights must be >= 0 and not all zero".into());
        }
        Ok(())
    }
}

/// Pinhole depth camera, like an Azure Kinect in NFOV unbinned mode (640x576) at half
/// resolution with the intrinsics scaled by 0.5.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// Depth image width in pixels.
    pub width: usize,
    /// Depth image height in pixels.
    pub height: usize,
    /// Focal length x in pixels.
    pub fx: f32,
    /// Focal length y in pixels.
    pub fy: f32,
    /// Principal point x in pixels.
    pub cx: f32,
    /// Principal point y in pixels.
    pub cy: f32,
    /// Camera centre in the base frame.
    pub position: [f32; 3],
    /// Point the optical axis goes through.
    pub look_at: [f32; 3],
    /// Returns beyond this range are dropped (metres).
    pub max_range: f32,
    /// RGB image width (for the labelers).
    pub rgb_width: usize,
    /// RGB image height.
    pub rgb_height: usize,
    /// Also store the depth image (`data/depth`); large.
    pub store_depth: bool,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            width: 320,
            height: 288,
            fx: 252.0,
            fy: 252.0,
            cx: 160.0,
            cy: 144.0,
            position: [1.20, 0.0, 0.78],
            look_at: [0.52, 0.0, 0.0],
            max_range: 3.0,
            rgb_width: 96,
            rgb_height: 96,
            store_depth: false,
        }
    }
}

/// Depth noise, flying pixels, dropout and segmentation noise.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NoiseConfig {
    /// Depth noise standard deviation at 1 m; it grows with z^2 (metres).
    pub depth_sigma_at_1m: f32,
    /// Probability that a pixel at a depth edge becomes a flying pixel (depth between both sides).
    pub flying_pixel_prob: f32,
    /// Probability that any pixel returns nothing.
    pub dropout_prob: f32,
    /// Extra dropout at grazing incidence (scaled by 1 - |cos| of the surface angle).
    pub grazing_dropout: f32,
    /// Probability that a mask edge pixel is eroded (to background) or dilated (to the neighbour).
    pub mask_edge_flip_prob: f32,
    /// Probability per frame and entity that the segmenter loses the entity's mask entirely.
    pub mask_loss_prob: f32,
}

impl Default for NoiseConfig {
    fn default() -> Self {
        NoiseConfig {
            depth_sigma_at_1m: 0.0015,
            flying_pixel_prob: 0.5,
            dropout_prob: 0.005,
            grazing_dropout: 0.15,
            mask_edge_flip_prob: 0.3,
            mask_loss_prob: 0.01,
        }
    }
}

/// Workspace crop and per-frame sampling.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SamplingConfig {
    /// Points per stored frame.
    pub points_per_frame: usize,
    /// Most points an entity keeps per frame (all when it has fewer); background fills the rest.
    pub entity_quota: usize,
    /// Workspace box, minimum corner.
    pub workspace_min: [f32; 3],
    /// Workspace box, maximum corner.
    pub workspace_max: [f32; 3],
}

impl Default for SamplingConfig {
    fn default() -> Self {
        SamplingConfig {
            points_per_frame: 2048,
            entity_quota: 256,
            workspace_min: [0.15, -0.45, -0.01],
            workspace_max: [0.95, 0.45, 0.60],
        }
    }
}

/// Object geometry and materials.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObjectConfig {
    /// Cylinder (pickplace) radius.
    pub cylinder_radius: f32,
    /// Cylinder height.
    pub cylinder_height: f32,
    /// Cylinder mass.
    pub cylinder_mass: f32,
    /// Bowl inner radius at the rim.
    pub bowl_radius: f32,
    /// Bowl wall height.
    pub bowl_height: f32,
    /// Bowl wall thickness.
    pub bowl_wall: f32,
    /// Bowl mass.
    pub bowl_mass: f32,
    /// Cup outer radius.
    pub cup_radius: f32,
    /// Cup height.
    pub cup_height: f32,
    /// Cup wall thickness.
    pub cup_wall: f32,
    /// Cup mass.
    pub cup_mass: f32,
    /// Ball (pouring) radius.
    pub ball_radius: f32,
    /// Ball mass.
    pub ball_mass: f32,
    /// Friction coefficient of objects and table.
    pub friction: f32,
    /// Wall segments of the compound bowl and cup colliders.
    pub wall_segments: usize,
}

impl Default for ObjectConfig {
    fn default() -> Self {
        ObjectConfig {
            cylinder_radius: 0.022,
            cylinder_height: 0.09,
            cylinder_mass: 0.08,
            bowl_radius: 0.075,
            bowl_height: 0.05,
            bowl_wall: 0.008,
            bowl_mass: 0.6,
            cup_radius: 0.036,
            cup_height: 0.10,
            cup_wall: 0.005,
            cup_mass: 0.05,
            ball_radius: 0.016,
            ball_mass: 0.02,
            friction: 0.6,
            wall_segments: 10,
        }
    }
}

/// Parallel-jaw gripper and the grasp model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GripperConfig {
    /// Maximum opening between the finger pads.
    pub max_opening: f32,
    /// Finger length (pad depth below the palm).
    pub finger_length: f32,
    /// Squeeze force of each finger (N).
    pub grip_force: f32,
    /// Pad friction coefficient.
    pub pad_friction: f32,
    /// Radius of the contact patch that resists torsion about the closing axis.
    pub patch_radius: f32,
    /// Opening/closing speed of each finger (m/s).
    pub finger_speed: f32,
}

impl Default for GripperConfig {
    fn default() -> Self {
        GripperConfig {
            max_opening: 0.10,
            finger_length: 0.05,
            grip_force: 0.8,
            pad_friction: 0.7,
            patch_radius: 0.012,
            finger_speed: 0.10,
        }
    }
}

/// A rectangle on the table: centre and half extents in x, y.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Region {
    /// Centre (x, y).
    pub center: [f32; 2],
    /// Half extents (x, y).
    pub half: [f32; 2],
}

/// Nominal regions of demonstrations.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RegionConfig {
    /// Pickplace: the cylinder.
    pub pickplace_cylinder: Region,
    /// Pickplace: the bowl.
    pub pickplace_bowl: Region,
    /// Pouring: the cup with the ball.
    pub pouring_cup: Region,
    /// Pouring: the bowl.
    pub pouring_bowl: Region,
    /// Uprighting: the fallen cup.
    pub uprighting_cup: Region,
    /// Yaw variation of the fallen cup's axis (degrees either side of +x).
    pub uprighting_yaw_deg: f32,
}

impl Default for RegionConfig {
    fn default() -> Self {
        RegionConfig {
            pickplace_cylinder: Region {
                center: [0.48, -0.16],
                half: [0.035, 0.035],
            },
            pickplace_bowl: Region {
                center: [0.55, 0.14],
                half: [0.03, 0.03],
            },
            pouring_cup: Region {
                center: [0.46, -0.15],
                half: [0.03, 0.03],
            },
            pouring_bowl: Region {
                center: [0.56, 0.12],
                half: [0.03, 0.03],
            },
            uprighting_cup: Region {
                center: [0.52, 0.0],
                half: [0.04, 0.04],
            },
            uprighting_yaw_deg: 10.0,
        }
    }
}

/// Scripted controller speeds and per-phase noise.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControllerConfig {
    /// Cruise speed of free motion (m/s).
    pub speed: f32,
    /// Speed of the final approach and placing (m/s).
    pub slow_speed: f32,
    /// Rotation speed for pouring and uprighting (degrees/s).
    pub turn_speed_deg: f32,
    /// Clearance above objects for transport (m).
    pub lift_height: f32,
    /// Standard deviation of the per-phase target error (m), like a teleoperator or policy.
    pub target_noise: f32,
    /// Standard deviation of per-phase duration scaling (fraction).
    pub timing_noise: f32,
    /// Pour tilt in demonstrations (degrees).
    pub pour_tilt_deg: f32,
    /// Error of the controller's object position estimate per metre outside the nominal region.
    pub ood_error_per_m: f32,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig {
            speed: 0.3,
            slow_speed: 0.08,
            turn_speed_deg: 200.0,
            lift_height: 0.16,
            target_noise: 0.003,
            timing_noise: 0.08,
            pour_tilt_deg: 120.0,
            ood_error_per_m: 0.35,
        }
    }
}

/// Distractor objects: task-irrelevant, labelled background.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DistractorConfig {
    /// Most distractors in a scene with distractors.
    pub max_count: usize,
    /// Smallest half size (m).
    pub min_size: f32,
    /// Largest half size (m).
    pub max_size: f32,
    /// Where distractors stand (away from the task objects).
    pub region: Region,
}

impl Default for DistractorConfig {
    fn default() -> Self {
        DistractorConfig {
            max_count: 3,
            min_size: 0.02,
            max_size: 0.05,
            region: Region {
                center: [0.80, 0.0],
                half: [0.07, 0.35],
            },
        }
    }
}

/// Relative weights of what happens in a rollout, and magnitudes. Harmless rollouts get
/// distractors and mild shifts; the other modes are induced execution errors or out-of-region
/// placements that may (physics decides) end in failure.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RolloutMix {
    /// Weight of harmless variation only (distractors, mild shifts).
    pub harmless: f32,
    /// Weight of objects placed outside the demonstration region.
    pub ood_placement: f32,
    /// Weight of off-centre grasps.
    pub off_centre_grasp: f32,
    /// Weight of early release.
    pub early_release: f32,
    /// Weight of too fast transport.
    pub fast_transport: f32,
    /// Weight of placing or pouring at the wrong place.
    pub wrong_place: f32,
    /// Weight of pouring with too little tilt (pouring only; others redistribute).
    pub low_tilt: f32,
    /// Weight of releasing tilted or from too high (uprighting only; others redistribute).
    pub tipping: f32,
    /// Probability of distractors in any rollout.
    pub distractor_prob: f32,
    /// Mild shift of harmless rollouts beyond the region edge (m).
    pub mild_shift: f32,
    /// Range of out-of-region distance (m).
    pub ood_distance: [f32; 2],
    /// Range of grasp offset (m).
    pub off_centre: [f32; 2],
    /// Range of transport speed factor for fast transport.
    pub fast_factor: [f32; 2],
    /// Range of placement error for wrong place (m).
    pub wrong_place_offset: [f32; 2],
    /// Range of tilt for low tilt (degrees).
    pub low_tilt_deg: [f32; 2],
    /// Range of release height for tipping (m above the table).
    pub tipping_height: [f32; 2],
    /// Range of residual tilt at release for tipping (degrees).
    pub tipping_tilt_deg: [f32; 2],
}

impl Default for RolloutMix {
    fn default() -> Self {
        RolloutMix {
            harmless: 0.10,
            ood_placement: 0.14,
            off_centre_grasp: 0.14,
            early_release: 0.12,
            fast_transport: 0.12,
            wrong_place: 0.18,
            low_tilt: 0.18,
            tipping: 0.18,
            distractor_prob: 0.5,
            mild_shift: 0.02,
            ood_distance: [0.08, 0.16],
            off_centre: [0.02, 0.04],
            fast_factor: [4.0, 8.0],
            wrong_place_offset: [0.09, 0.16],
            low_tilt_deg: [25.0, 50.0],
            tipping_height: [0.06, 0.12],
            tipping_tilt_deg: [45.0, 70.0],
        }
    }
}

/// Physics integration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PhysicsConfig {
    /// Control and recording rate (Hz).
    pub control_hz: f32,
    /// Physics steps per control step.
    pub substeps: usize,
    /// Seconds the scene settles before the first frame.
    pub settle_time: f32,
}

impl Default for PhysicsConfig {
    fn default() -> Self {
        PhysicsConfig {
            control_hz: 10.0,
            substeps: 10,
            settle_time: 0.3,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_round_trips_through_toml() {
        let text = Scenario::default().to_toml();
        assert_eq!(Scenario::from_toml(&text).unwrap(), Scenario::default());
    }

    #[test]
    fn the_documented_shifted_sensor_changes_only_camera_noise_and_object_sizes() {
        let text = include_str!("../../../docs/scenarios/shifted-sensor.toml");
        let shifted = Scenario::from_toml(text).unwrap();
        let default = Scenario::default();
        assert_eq!(shifted.camera.position, [1.05, -0.45, 0.9]);
        assert_eq!(shifted.noise.depth_sigma_at_1m, 0.0045);
        assert_eq!(shifted.objects.cup_radius, 0.04);
        // Everything else is the default benchmark.
        let restored = Scenario {
            camera: CameraConfig {
                position: default.camera.position,
                ..shifted.camera.clone()
            },
            noise: default.noise.clone(),
            objects: ObjectConfig {
                cylinder_radius: default.objects.cylinder_radius,
                cup_radius: default.objects.cup_radius,
                bowl_radius: default.objects.bowl_radius,
                ..shifted.objects.clone()
            },
            ..shifted
        };
        assert_eq!(restored, default);
    }

    #[test]
    fn partial_files_take_defaults_and_typos_are_errors() {
        let scenario = Scenario::from_toml("[camera]\nwidth = 160\nheight = 144\n").unwrap();
        assert_eq!(scenario.camera.width, 160);
        assert_eq!(scenario.noise, NoiseConfig::default());
        let error = Scenario::from_toml("[camera]\nwidht = 160\n").unwrap_err();
        assert!(error.contains("widht"), "{error}");
    }
}
