//! `manifest.json`: what a deployment needs beside the ONNX files. The task and spec hash the
//! models were trained for, the bundle they came from (format version, CRC), the detection
//! settings (gate mode, `theta_imp`, persistence ticks, per-relationship thresholds), the calibration record, and
//! per model file its role and the names and shapes of its inputs and outputs.

use serde::{Deserialize, Serialize};

/// The manifest of one export.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// `rafail-exporter`.
    pub exporter: String,
    /// The exporter's version (the workspace version).
    pub exporter_version: String,
    /// Task name.
    pub task: String,
    /// Spec hash the models were trained for, `0x` and 16 hex digits.
    pub spec_hash: String,
    /// Format version of the source bundle.
    pub bundle_format_version: u16,
    /// CRC-32 of the source bundle's payload (the value in its header), `0x` and 8 hex digits.
    pub bundle_checksum: String,
    /// ONNX IR version of the model files.
    pub ir_version: i64,
    /// Opset of the default ONNX domain the model files import.
    pub opset: i64,
    /// How importance enters the alarm, as the spec names it (`gate`, `weight`, `none`).
    pub gate_mode: String,
    /// Importance gate.
    pub theta_imp: f32,
    /// Consecutive ticks a relationship's rule must hold before it fires (the spec's
    /// `detection.persistence_ticks`; the thresholds were calibrated for it). Absent in
    /// manifests written before it existed, which were all 1.
    #[serde(default = "one_tick")]
    pub persistence_ticks: u16,
    /// Time constant, in ticks, of the moving average of the gated statistic the thresholds
    /// compare (the spec's `detection.evidence_ticks`; 1: none). Absent in manifests written
    /// before it existed, which were all 1.
    #[serde(default = "one_tick")]
    pub evidence_ticks: u16,
    /// Whether the RND is conditioned on the episode's running maximum of the progress input
    /// instead of each tick's own (the spec's `detection.monotone_progress`). Absent in
    /// manifests written before it existed, which were all `false`.
    #[serde(default)]
    pub monotone_progress: bool,
    /// Whether the detector also alarms when the averaged progress falls below the episode's
    /// running maximum by more than a calibrated threshold (the spec's
    /// `detection.progress_regression`). Absent in manifests written before it existed, which
    /// were all `false`.
    #[serde(default)]
    pub progress_regression: bool,
    /// The progress regression's threshold on the drop of the `evidence_ticks`-tick average of
    /// progress below the episode's peak (present exactly when `progress_regression`). An
    /// alarm it raises goes to the most important observed relationship of the tick.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub progress_threshold: Option<f32>,
    /// The spec's `detection.calibration` rule the thresholds were calibrated under
    /// (`relationship` or `detector`). Absent in manifests written before it existed, which
    /// were all `relationship`.
    #[serde(default = "relationship_rule")]
    pub calibration_rule: String,
    /// The spec's `detection.combine`: `max` (a relationship fires over its own threshold) or
    /// `sum` (the detector fires when the relationships' shares of their thresholds add up to
    /// more than 1, attributed to the largest). Absent in manifests written before it
    /// existed, which were all `max`.
    #[serde(default = "max_combine")]
    pub combine: String,
    /// Conformal threshold per relationship, in spec order.
    pub thresholds: Vec<Threshold>,
    /// How the thresholds were calibrated.
    pub calibration: CalibrationRecord,
    /// The model files, in the order they are written.
    pub models: Vec<ModelEntry>,
}

/// One relationship's threshold.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Threshold {
    /// Relationship name from the task table.
    pub relationship: String,
    /// Score threshold.
    pub threshold: f32,
}

/// The bundle's calibration record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationRecord {
    /// Target miscoverage (the spec's `alpha`).
    pub alpha: f32,
    /// The miscoverage the finite-sample quantile could honour.
    pub achieved_alpha: f32,
    /// Calibration episodes.
    pub episodes: u32,
    /// `split` or `cross-fit` (`unknown-<code>` for a code this build does not know).
    pub method: String,
    /// Hash of the demonstration store trained and calibrated on, `0x` and 16 hex digits.
    pub data_hash: String,
}

/// What a model file computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelRole {
    /// The shared DGCNN encoder.
    Encoder,
    /// One relationship's RND scorer.
    Rnd,
    /// The auxiliary importance and progress estimator.
    Aux,
}

/// One model file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelEntry {
    /// File name inside the export directory.
    pub file: String,
    /// What it computes.
    pub role: ModelRole,
    /// The relationship (RND models only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub relationship: Option<String>,
    /// Graph inputs in order.
    pub inputs: Vec<TensorSpec>,
    /// Graph outputs in order.
    pub outputs: Vec<TensorSpec>,
}

/// A graph input or output.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TensorSpec {
    /// Value name.
    pub name: String,
    /// Element type (`float32`).
    pub dtype: String,
    /// Static shape.
    pub shape: Vec<usize>,
}

impl TensorSpec {
    pub(crate) fn float(name: &str, shape: &[usize]) -> TensorSpec {
        TensorSpec {
            name: name.to_string(),
            dtype: "float32".to_string(),
            shape: shape.to_vec(),
        }
    }
}

impl Manifest {
    /// Pretty JSON with a final newline.
    pub fn to_json(&self) -> String {
        let mut s = serde_json::to_string_pretty(self).expect("a Manifest always serialises");
        s.push('\n');
        s
    }

    /// Parses a manifest.
    pub fn from_json(text: &str) -> Result<Manifest, serde_json::Error> {
        serde_json::from_str(text)
    }
}

/// `0x` and 16 hex digits.
pub(crate) fn hex64(v: u64) -> String {
    format!("{v:#018x}")
}

/// `0x` and 8 hex digits.
pub(crate) fn hex32(v: u32) -> String {
    format!("{v:#010x}")
}

/// The calibration method's name.
pub(crate) fn method_name(code: u8) -> String {
    match code {
        0 => "split".to_string(),
        1 => "cross-fit".to_string(),
        other => format!("unknown-{other}"),
    }
}

fn max_combine() -> String {
    "max".to_string()
}

fn relationship_rule() -> String {
    "relationship".to_string()
}

fn one_tick() -> u16 {
    1
}
