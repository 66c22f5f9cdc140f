//! The policy's settings (`policy.toml`; every field optional): the network's sizes, the action
//! chunk, the flow's integration and the training budget.

use serde::{Deserialize, Serialize};

/// Everything that shapes a policy and its training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyConfig {
    /// Scene points per observation (entities and background alike, as a camera gives them),
    /// drawn without replacement from the observation's cloud.
    pub points: usize,
    /// Steps of TCP pose (positions in the policy's frame, see `tcp_frame`) and gripper
    /// command in one action chunk.
    pub horizon: usize,
    /// Steps of each chunk executed before the policy is asked again (receding horizon).
    pub execute: usize,
    /// Euler steps integrating the learned velocity field from noise to a chunk.
    pub integration_steps: usize,
    /// Chunks sampled at each decision in the loop; their mean is executed. Trained on 12
    /// demonstrations the flow has not concentrated: at one observation the samples spread
    /// 2-3 cm around a mean within 1 cm of the demonstration, wider than the 1-1.5 cm a grasp
    /// of the cylinder tolerates. The batch is also what ACE's entropy reads.
    pub act_samples: usize,
    /// Whether each new chunk's first steps are blended with the steps the previous chunk had
    /// planned for the same instants (weights moving linearly from the old plan to the new,
    /// as ACT's temporal ensembling): without it the path jumps where one chunk hands over to
    /// the next, and so does the load on a grasped object.
    pub blend_chunks: bool,
    /// Points at or below this height (metres, robot base frame) are left out before the
    /// draw, as DP3 crops its cloud to the workspace: the table's points say nothing about where
    /// the objects are and would be most of the draw. `None`: every point.
    pub crop_below_z: Option<f32>,
    /// Widths of the per-point shared MLP (max-pooled over the points).
    pub point_widths: Vec<usize>,
    /// Widths of the robot-state MLP.
    pub state_widths: Vec<usize>,
    /// Width of the observation embedding (what the OOD baselines read).
    pub embedding: usize,
    /// Hidden widths of the velocity network.
    pub velocity_widths: Vec<usize>,
    /// Training steps (one Adam step per batch).
    pub steps: usize,
    /// Frames per batch.
    pub batch: usize,
    /// Noise draws and flow times per frame of a batch: the observation embedding (the point
    /// encoder, nearly all of a step's cost) is computed once per frame and the flow loss is
    /// taken at this many `(x0, t)` pairs on it. One pair per frame leaves the velocity field
    /// seen at a few hundred thousand points over a training run, where diffusion policies
    /// train for thousands of epochs.
    pub flow_draws: usize,
    /// Adam learning rate (cosine-decayed to a tenth).
    pub learning_rate: f64,
    /// Weight of the importance and progress heads' MSE beside the flow loss.
    pub head_weight: f32,
    /// Half-width (metres) of the random shift in the table plane applied at training to a
    /// frame's cloud, its robot state and its action chunk together: the task does not change
    /// when the whole scene moves on the table, and without the shift 12 demonstrations show
    /// 12 object positions, too few to learn where to grasp from the cloud. 0: no shift.
    pub translation_augmentation: f32,
    /// Half-width (metres) of a random displacement of the gripper against the scene applied
    /// at training to half of the frames in which the gripper is open (the gripper's own points
    /// move with it, the rest of the scene stays), with the chunk steered back onto the
    /// demonstration over `execute` steps: the demonstrations only ever show the gripper on
    /// their own path, so a policy a few centimetres off it in the loop sees what it was never
    /// shown and does not correct (DART's argument for noise injected into demonstrations).
    /// 0: no displacement.
    pub recovery_shift: f32,
    /// Points and action positions relative to the TCP's position (the gripper's frame,
    /// unrotated) instead of the robot base: what the gripper must do next is where the object
    /// is relative to it, the same wherever the scene stands. The robot state stays absolute.
    pub tcp_frame: bool,
    /// Whether the TCP's absolute position is an input of the state MLP. Without it (only with
    /// `tcp_frame`) the policy sees where things are only through the cloud, relative to the
    /// gripper: from an absolute position a network fitted on 12 demonstrations learns to
    /// follow their mean path and, once off it, runs further away.
    pub state_position: bool,
    /// A one-hot of each point's segmentation label (the task's entities and the background)
    /// beside its coordinates: which points are the object to grasp, the place to put it and the
    /// gripper, as the detector's segmented observation has them. Without it the point MLP
    /// must tell the object from the gripper and the bowl by shape alone, which 12
    /// demonstrations did not teach it (the grasp landed 2-6 cm off).
    pub entity_channels: bool,
    /// Seed of the initialisation, the point draws and the noise.
    pub seed: u64,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            // 256 of the cropped cloud locate the objects as well as 512 did (open-loop error
            // 2.3 against 3.1 cm, with 10000 steps instead of 4000) at half the encoder's cost.
            points: 256,
            horizon: 16,
            execute: 8,
            integration_steps: 10,
            act_samples: 16,
            blend_chunks: true,
            crop_below_z: Some(0.005),
            // Sized for training on one CPU core within minutes (about 60 ms a step here):
            // widths 64-128-256 and 64 frames a batch took 280 ms a step (14 min for 3000).
            point_widths: vec![32, 64, 128],
            state_widths: vec![64],
            embedding: 128,
            velocity_widths: vec![256, 256],
            // Uprighting's nominal scenes: 8 of 16 after 10000 steps, 15 of 16 after 20000
            // (pickplace 12 and 14 of 15); about 5 minutes a task here.
            steps: 20_000,
            batch: 32,
            flow_draws: 8,
            learning_rate: 1e-3,
            head_weight: 1.0,
            // In the TCP frame without the absolute position a shift of the whole scene
            // changes nothing the policy reads; the shift is for base-frame policies.
            translation_augmentation: 0.0,
            // The policy's own errors in the loop are 1-4 cm.
            recovery_shift: 0.03,
            tcp_frame: true,
            state_position: false,
            entity_channels: false,
            seed: 7,
        }
    }
}

/// The most of any size a configuration may ask for (a file is outside input).
const MAX_SIZE: usize = 1 << 16;
/// The most chunks a decision may sample (each is a full integration of the flow).
const MAX_ACT_SAMPLES: usize = 256;

impl PolicyConfig {
    /// Reads a `policy.toml`; missing fields take the defaults, unknown ones are errors.
    pub fn from_toml(text: &str) -> Result<PolicyConfig, String> {
        let config: PolicyConfig = toml::from_str(text).map_err(|e| e.to_string())?;
        config.validate()?;
        Ok(config)
    }

    /// The configuration as TOML (`rafail policy train --print-config`).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a policy configuration serialises")
    }

    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), String> {
        let positive = |name: &str, v: usize| {
            if v == 0 || v > MAX_SIZE {
                Err(format!("policy.{name} is {v}; expected 1..={MAX_SIZE}"))
            } else {
                Ok(())
            }
        };
        positive("points", self.points)?;
        positive("horizon", self.horizon)?;
        positive("integration_steps", self.integration_steps)?;
        if self.act_samples == 0 || self.act_samples > MAX_ACT_SAMPLES {
            return Err(format!(
                "policy.act_samples is {}; expected 1..={MAX_ACT_SAMPLES}",
                self.act_samples
            ));
        }
        positive("embedding", self.embedding)?;
        positive("batch", self.batch)?;
        positive("flow_draws", self.flow_draws)?;
        if self.steps > 10_000_000 {
            return Err(format!("policy.steps is {}; at most 10000000", self.steps));
        }
        if self.execute == 0 || self.execute > self.horizon {
            return Err(format!(
                "policy.execute is {}; expected 1..=horizon ({})",
                self.execute, self.horizon
            ));
        }
        for (name, widths) in [
            ("point_widths", &self.point_widths),
            ("state_widths", &self.state_widths),
            ("velocity_widths", &self.velocity_widths),
        ] {
            if widths.is_empty() || widths.len() > 8 {
                return Err(format!("policy.{name} needs 1 to 8 widths"));
            }
            for &w in widths {
                positive(name, w)?;
            }
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return Err(format!(
                "policy.learning_rate is {}; expected a finite value > 0",
                self.learning_rate
            ));
        }
        if self.crop_below_z.is_some_and(|z| !z.is_finite()) {
            return Err("policy.crop_below_z must be a finite height in metres".into());
        }
        if !(self.head_weight.is_finite() && self.head_weight >= 0.0) {
            return Err(format!(
                "policy.head_weight is {}; expected a finite value >= 0",
                self.head_weight
            ));
        }
        if !(self.translation_augmentation.is_finite()
            && (0.0..=1.0).contains(&self.translation_augmentation))
        {
            return Err(format!(
                "policy.translation_augmentation is {}; expected 0..=1 metres",
                self.translation_augmentation
            ));
        }
        if !(self.recovery_shift.is_finite() && (0.0..=0.2).contains(&self.recovery_shift)) {
            return Err(format!(
                "policy.recovery_shift is {}; expected 0..=0.2 metres",
                self.recovery_shift
            ));
        }
        if !self.state_position && !self.tcp_frame {
            return Err(
                "policy.state_position = false needs policy.tcp_frame = true (the cloud in the \
                 base frame says nothing of where the gripper is)"
                    .into(),
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_round_trip_and_bad_fields_are_named() {
        let config = PolicyConfig::default();
        assert_eq!(PolicyConfig::from_toml(&config.to_toml()).unwrap(), config);
        assert_eq!(PolicyConfig::from_toml("").unwrap(), config);
        for (text, expected) in [
            ("points = 0", "policy.points is 0"),
            ("execute = 17", "policy.execute is 17"),
            ("learning_rate = -1.0", "policy.learning_rate"),
            ("velocity_widths = []", "policy.velocity_widths needs"),
            ("speed = 3", "unknown field"),
        ] {
            let err = PolicyConfig::from_toml(text).unwrap_err();
            assert!(err.contains(expected), "{text}: {err}");
        }
    }
}
