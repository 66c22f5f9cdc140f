//! `train.toml`: every training hyperparameter, with defaults (what `rafail train` uses without
//! `--config`). Unknown fields are errors. `rafail train --print-config` writes the defaults.

use rafail_labelers::{ImportanceConfig, ProgressConfig};
use serde::{Deserialize, Serialize};

use crate::fit::{EncoderConfig, EstimatorConfig, RndConfig};

/// The whole training configuration.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Seed of every random draw (same seed, same bundle on the same machine).
    pub seed: u64,
    /// Training / calibration split of the demonstrations.
    pub split: SplitConfig,
    /// Preference annotation when no `--prefs` file is given (oracle on ground truth).
    pub annotation: AnnotationConfig,
    /// Importance labeler.
    pub importance: ImportanceConfig,
    /// Progress labeler.
    pub progress: ProgressConfig,
    /// Relationship encoder.
    pub encoder: EncoderConfig,
    /// FiLM-RND scorers.
    pub rnd: RndConfig,
    /// Auxiliary estimator.
    pub estimator: EstimatorConfig,
    /// Threshold calibration (the rule itself is the spec's `detection.calibration`).
    pub calibration: CalibrationConfig,
    /// Extra models trained beside the deployed one, for evaluation rows.
    pub variants: VariantsConfig,
}

/// `[calibration]`: settings of the detector-level rule (`detection.calibration = "detector"`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrationConfig {
    /// Quantile of a relationship's RND scores on the training frames of its scorer that is
    /// its scale `c_k` (`conformal::training_scale`). 0.95: the detector's statistic lives in
    /// the upper tail (an episode maximum), so the scales should equalise the relationships'
    /// tails, not their bulk (a median would); the single largest frame (1.0) would let one
    /// outlying training frame set a relationship's scale. In-sample scores are low for every
    /// relationship alike, so only the ratio between relationships matters. Any value keeps
    /// the guarantee: the scales never see the calibration episodes.
    pub scale_quantile: f32,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        CalibrationConfig {
            scale_quantile: 0.95,
        }
    }
}

/// `[variants]`: models trained beside the deployed one, for `rafail eval`'s rows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VariantsConfig {
    /// `RAFAIL (gate, untrained encoder)`: the relationship encoder left at its seeded
    /// initialisation, RND scorers (deployed and per fold) trained on its latents, calibrated
    /// as usual with the same fold estimators as the deployed model. Costs `folds + 1` RND
    /// trainings and the calibration replays. Only with a trained encoder (`encoder.steps >
    /// 0`): the default deploys the untrained one, so the variant would repeat it.
    pub untrained_encoder: bool,
}

impl Default for VariantsConfig {
    fn default() -> Self {
        VariantsConfig {
            untrained_encoder: true,
        }
    }
}

/// How the thresholds are calibrated (METHOD.md 2.F).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CalibrationMethod {
    /// Hold out `calibration_episodes` demonstrations; the rest train the encoder, the RND
    /// scorers and the estimator.
    Split,
    /// K-fold cross-fitting: every demonstration trains the encoder, the estimator and the
    /// deployed RND scorers; each fold is scored by RND scorers and an estimator trained on the
    /// other folds (the encoder is shared), so every demonstration gives one held-out episode
    /// maximum (the CV+ / jackknife+ idea).
    CrossFit,
}

/// How demonstrations are split between training and calibration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SplitConfig {
    /// `cross-fit` (default) or `split`.
    pub method: CalibrationMethod,
    /// Folds of `cross-fit` (each fold's RND scorers and estimator train on the other folds).
    pub folds: usize,
    /// Demonstrations held out by `split`. With `n` calibration episodes the finite-sample
    /// quantile exists for `alpha >= 1 / (n + 1)`; below that the largest calibration score is
    /// used and the report states the achieved alpha (cross-fitting gives `n` = every
    /// demonstration).
    pub calibration_episodes: usize,
    /// `cross-fit` only: also train one relationship encoder per fold on the other folds, so a
    /// calibration demonstration's latents come from an encoder that never saw it. Off by
    /// default: it multiplies the longest training stage by `folds + 1`.
    pub cross_fit_encoder: bool,
}

impl Default for SplitConfig {
    fn default() -> Self {
        SplitConfig {
            method: CalibrationMethod::CrossFit,
            folds: 4,
            calibration_episodes: 3,
            cross_fit_encoder: false,
        }
    }
}

/// Oracle annotation settings (see `rafail_annotate::OracleConfig`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AnnotationConfig {
    /// Window pairs to draw.
    pub pairs: usize,
    /// Window importances closer than this are equal.
    pub importance_margin: f32,
    /// Window progresses closer than this are equal.
    pub progress_margin: f32,
    /// Probability that a strict label is wrong.
    pub error_rate: f64,
    /// Probability that a strict label is made a tie.
    pub tie_rate: f64,
}

impl Default for AnnotationConfig {
    fn default() -> Self {
        let oracle = rafail_annotate::OracleConfig::default();
        AnnotationConfig {
            pairs: 600,
            importance_margin: oracle.importance_margin,
            progress_margin: oracle.progress_margin,
            error_rate: oracle.error_rate,
            tie_rate: oracle.tie_rate,
        }
    }
}

impl AnnotationConfig {
    /// The oracle's settings.
    pub fn oracle(&self) -> rafail_annotate::OracleConfig {
        rafail_annotate::OracleConfig {
            importance_margin: self.importance_margin,
            progress_margin: self.progress_margin,
            error_rate: self.error_rate,
            tie_rate: self.tie_rate,
        }
    }
}

impl TrainConfig {
    /// A short training in which every stage runs, briefly (`rafail demo --quick` and the
    /// tests that train end to end): numbers not meaningful.
    pub fn quick(seed: u64) -> TrainConfig {
        let mut config = TrainConfig {
            seed,
            ..TrainConfig::default()
        };
        config.annotation.pairs = 150;
        config.importance.steps = 30;
        config.progress.steps = 30;
        config.encoder.steps = 8;
        config.encoder.anchors = 4;
        config.rnd.steps = 100;
        config.estimator.steps = 200;
        config.split.folds = 2;
        config
    }

    /// Parses a `train.toml`.
    pub fn from_toml(text: &str) -> Result<TrainConfig, String> {
        let config: TrainConfig = toml::from_str(text).map_err(|e| e.to_string())?;
        config.validate()?;
        Ok(config)
    }

    /// The configuration as TOML (`--print-config`).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("the config always serialises")
    }

    /// Checks the values that the loops cannot run with.
    pub fn validate(&self) -> Result<(), String> {
        self.importance.validate()?;
        self.progress.validate()?;
        let positive = [
            ("encoder.anchors", self.encoder.anchors),
            ("encoder.negative_gap_bins", self.encoder.negative_gap_bins),
            ("rnd.batch", self.rnd.batch),
            ("estimator.batch", self.estimator.batch),
            ("annotation.pairs", self.annotation.pairs),
            (
                "split.calibration_episodes",
                self.split.calibration_episodes,
            ),
        ];
        if self.split.method == CalibrationMethod::CrossFit && self.split.folds < 2 {
            return Err(format!(
                "split.folds must be at least 2 for cross-fit (got {}); use method = \"split\" \
                 for a single held-out set",
                self.split.folds
            ));
        }
        for (name, value) in positive {
            if value == 0 {
                return Err(format!("{name} must be at least 1"));
            }
        }
        let rates = [
            ("encoder.learning_rate", self.encoder.learning_rate),
            ("rnd.learning_rate", self.rnd.learning_rate),
            ("estimator.learning_rate", self.estimator.learning_rate),
        ];
        for (name, value) in rates {
            if !(value > 0.0 && value.is_finite()) {
                return Err(format!("{name} must be a positive number (got {value})"));
            }
        }
        let q = self.calibration.scale_quantile;
        if !(q > 0.0 && q <= 1.0) {
            return Err(format!(
                "calibration.scale_quantile must lie in (0, 1] (got {q}); 0.95 is the default"
            ));
        }
        let jitter = self.rnd.progress_jitter;
        if !(0.0..=0.5).contains(&jitter) {
            return Err(format!(
                "rnd.progress_jitter must lie in [0, 0.5] (got {jitter}): a half-width in progress \
                 units"
            ));
        }
        if self.rnd.train_progress == crate::fit::TrainProgress::Estimator
            && self.split.method != CalibrationMethod::CrossFit
        {
            return Err(
                "rnd.train_progress = \"estimator\" needs split.method = \"cross-fit\": each \
                 demonstration's progress is predicted by the estimator trained on the other folds"
                    .into(),
            );
        }
        let strength = self.rnd.target_progress_strength;
        if !(0.0..=4.0).contains(&strength) {
            return Err(format!(
                "rnd.target_progress_strength must lie in [0, 4] (got {strength}): the standard \
                 deviation of the target's FiLM scale and shift over progress; 0 is an \
                 unconditioned target"
            ));
        }
        if !(self.encoder.jitter_m >= 0.0 && self.encoder.yaw_deg >= 0.0) {
            return Err("encoder.jitter_m and encoder.yaw_deg must be >= 0".into());
        }
        self.annotation.oracle().validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_and_unknown_fields_are_refused() {
        let config = TrainConfig::default();
        let text = config.to_toml();
        assert_eq!(TrainConfig::from_toml(&text).unwrap(), config);
        let err = TrainConfig::from_toml("[encoder]\nstep = 3\n").unwrap_err();
        assert!(err.contains("unknown field `step`"), "{err}");
        let err = TrainConfig::from_toml("[rnd]\nlearning_rate = -1.0\n").unwrap_err();
        assert!(err.contains("rnd.learning_rate"), "{err}");
        let err = TrainConfig::from_toml("[calibration]\nscale_quantile = 0.0\n").unwrap_err();
        assert!(err.contains("calibration.scale_quantile"), "{err}");
        let err = TrainConfig::from_toml("[encoder]\nnegative_gap_bins = 0\n").unwrap_err();
        assert!(
            err.contains("encoder.negative_gap_bins must be at least 1"),
            "{err}"
        );
        let config = TrainConfig::from_toml("[variants]\nuntrained_encoder = false\n").unwrap();
        assert!(!config.variants.untrained_encoder);
        assert!(TrainConfig::default().variants.untrained_encoder);
    }

    #[test]
    fn rnd_progress_options_are_checked() {
        let err = TrainConfig::from_toml("[rnd]\ntarget_progress_strength = -0.1\n").unwrap_err();
        assert!(err.contains("rnd.target_progress_strength"), "{err}");
        let config = TrainConfig::from_toml("[rnd]\ntrain_progress = \"estimator\"\n").unwrap();
        assert_eq!(
            config.rnd.train_progress,
            crate::fit::TrainProgress::Estimator
        );
        let err = TrainConfig::from_toml(
            "[rnd]\ntrain_progress = \"estimator\"\n[split]\nmethod = \"split\"\n",
        )
        .unwrap_err();
        assert!(
            err.contains("rnd.train_progress = \"estimator\" needs split.method = \"cross-fit\""),
            "{err}"
        );
        let err = TrainConfig::from_toml("[rnd]\ntrain_progress = \"oracle\"\n").unwrap_err();
        assert!(err.contains("unknown variant `oracle`"), "{err}");
    }
}
