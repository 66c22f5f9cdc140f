//! RAFAIL's ONNX exporter: a trained model bundle to ONNX models that compute what the native
//! runtime (`firmware-like-runtime`) computes, plus a manifest.
//!
//! [`export`] checks a [`Bundle`] against the compiled task it is for (name, spec hash, shapes,
//! parameter counts, values: what the runtime's loader refuses, it refuses) and builds:
//!
//! - `encoder.onnx`: `cloud` `[1, P, 5]` to `latent` `[1, L]`, the DGCNN with its dynamic kNN
//!   (TopK + Gather) in the decomposed EdgeConv form (the `encoder` module; [`encoder_model`]);
//! - `rnd_<relationship>.onnx` per relationship: `latent` `[1, L]` and `progress` `[1, 1]` to
//!   `score` `[1]` (the `rnd` module; [`rnd_model`]);
//! - `aux.onnx`: the raw estimator `features` `[1, D]` to `estimate` `[1, R + 1]`, the
//!   importances in spec order then the progress (the `aux` module; [`aux_model`]);
//! - `manifest.json` ([`Manifest`]).
//!
//! Models use IR version [`IR_VERSION`] and opset [`OPSET`] of the default domain, float32
//! tensors (int64 indices), statically shaped inputs and outputs, and weights as raw
//! little-endian initializers named after their layer (`edge0.a_weight`, `target.1.bias`).
//! Derived constants (`W_a - W_b`, `1 / std`) are computed in `f32` exactly as the runtime's
//! loader computes them. The protobuf messages are hand-written prost types ([`proto`]).
//!
//! Modules: [`proto`] (the `onnx.proto` subset), `graph` (graph builder and serialisation),
//! `encoder`, `rnd`, `aux` (one model each), [`manifest`] (the JSON manifest).

use std::fmt;
use std::path::{Path, PathBuf};

use firmware_like_runtime::bundle::{self, Bundle, Shapes};
use firmware_like_runtime::layout::{
    AuxLayout, EncoderLayout, PAIR_FEATURES, RndLayout, aux_inputs,
};
use firmware_like_runtime::tables::{GateMode, TaskTable};

mod aux;
mod encoder;
mod graph;
pub mod manifest;
pub mod proto;
mod rnd;

pub use manifest::{CalibrationRecord, Manifest, ModelEntry, ModelRole, TensorSpec, Threshold};

/// Opset version of the default ONNX domain the models import.
pub const OPSET: i64 = 17;
/// ONNX IR version of the model files (IR 8 is the one opset 17 shipped with).
pub const IR_VERSION: i64 = 8;
/// `producer_name` of the model files.
pub const PRODUCER_NAME: &str = "rafail-exporter";
/// The exporter's version (`producer_version`, the manifest's `exporter_version`).
pub const EXPORTER_VERSION: &str = env!("CARGO_PKG_VERSION");

/// The encoder's input: the pair cloud `[1, P, 5]`.
pub const ENCODER_INPUT: &str = "cloud";
/// The encoder's output: the L2-normalised latent `[1, L]`.
pub const ENCODER_OUTPUT: &str = "latent";
/// An RND model's latent input `[1, L]`.
pub const RND_LATENT_INPUT: &str = "latent";
/// An RND model's progress input `[1, 1]`.
pub const RND_PROGRESS_INPUT: &str = "progress";
/// An RND model's output: the score `[1]`.
pub const RND_OUTPUT: &str = "score";
/// The estimator's input: the raw features `[1, D]`.
pub const AUX_INPUT: &str = "features";
/// The estimator's output: importances then progress `[1, R + 1]`.
pub const AUX_OUTPUT: &str = "estimate";

/// File name of the encoder model.
pub const ENCODER_FILE: &str = "encoder.onnx";
/// File name of the estimator model.
pub const AUX_FILE: &str = "aux.onnx";
/// File name of the manifest.
pub const MANIFEST_FILE: &str = "manifest.json";

/// The file name of `relationship`'s RND model: `rnd_<name>.onnx`, every character outside
/// `[A-Za-z0-9_-]` replaced by `_`.
pub fn rnd_file_name(relationship: &str) -> String {
    let safe: String = relationship
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    format!("rnd_{safe}.onnx")
}

/// The encoder model alone, for a network `layout` outside any compiled task (benches,
/// experiments): `points` points, `k` neighbours, bundle-order `weights`. [`export`] is the
/// checked path; this one does not check values.
///
/// # Panics
/// When `weights` does not hold `layout.total` values or `k` is not in `1..=points`.
pub fn encoder_model(layout: &EncoderLayout, points: usize, k: usize, weights: &[f32]) -> Vec<u8> {
    assert_eq!(
        weights.len(),
        layout.total,
        "encoder weights for the layout"
    );
    assert!((1..=points).contains(&k), "k = {k} for {points} points");
    encoder::model(layout, points, k, weights)
}

/// One RND model alone, for a `layout` outside any compiled task: bundle-order `params` of
/// the relationship called `name` (used in the model's documentation only). Unchecked, like
/// [`encoder_model`].
///
/// # Panics
/// When `params` does not hold `layout.total` values.
pub fn rnd_model(layout: &RndLayout, name: &str, params: &[f32]) -> Vec<u8> {
    assert_eq!(params.len(), layout.total, "RND parameters for the layout");
    rnd::model(layout, name, params)
}

/// The estimator model alone, for a `layout` outside any compiled task. Unchecked, like
/// [`encoder_model`].
///
/// # Panics
/// When `params` does not hold `layout.total` values.
pub fn aux_model(layout: &AuxLayout, params: &[f32]) -> Vec<u8> {
    assert_eq!(
        params.len(),
        layout.total,
        "estimator parameters for the layout"
    );
    aux::model(layout, params)
}

/// The exported models (serialised `ModelProto`s) and their manifest.
#[derive(Clone, Debug)]
pub struct Exported {
    /// `encoder.onnx`.
    pub encoder: Vec<u8>,
    /// One RND model per relationship, in spec order.
    pub rnds: Vec<ExportedRnd>,
    /// `aux.onnx`.
    pub aux: Vec<u8>,
    /// `manifest.json`'s content.
    pub manifest: Manifest,
}

/// One relationship's RND model.
#[derive(Clone, Debug)]
pub struct ExportedRnd {
    /// Relationship name from the task table.
    pub relationship: String,
    /// File name ([`rnd_file_name`]).
    pub file: String,
    /// The serialised `ModelProto`.
    pub model: Vec<u8>,
}

impl Exported {
    /// Every file as (name, bytes), in the manifest's order, the manifest last.
    pub fn files(&self) -> Vec<(String, Vec<u8>)> {
        let mut files = Vec::with_capacity(self.rnds.len() + 3);
        files.push((ENCODER_FILE.to_string(), self.encoder.clone()));
        for rnd in &self.rnds {
            files.push((rnd.file.clone(), rnd.model.clone()));
        }
        files.push((AUX_FILE.to_string(), self.aux.clone()));
        files.push((
            MANIFEST_FILE.to_string(),
            self.manifest.to_json().into_bytes(),
        ));
        files
    }

    /// Writes every file into `dir` (created with its parents when missing, existing files
    /// replaced); returns the paths written, in order.
    pub fn write_dir(&self, dir: &Path) -> std::io::Result<Vec<PathBuf>> {
        std::fs::create_dir_all(dir)?;
        let mut written = Vec::new();
        for (name, bytes) in self.files() {
            let path = dir.join(name);
            // Each model complete or absent under its name (onnxruntime loads them).
            firmware_like_runtime::files::write_atomically(&path, &bytes)?;
            written.push(path);
        }
        Ok(written)
    }
}

/// A parameter block of a bundle, for error messages.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Block {
    /// The per-relationship thresholds.
    Thresholds,
    /// The encoder parameters.
    Encoder,
    /// The RND parameters of relationship `index`.
    Rnd {
        /// Index in spec order.
        index: usize,
        /// Its name.
        relationship: String,
    },
    /// The list of RND blocks (one per relationship).
    RndBlocks,
    /// The estimator parameters.
    Estimator,
}

impl fmt::Display for Block {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Block::Thresholds => f.write_str("thresholds"),
            Block::Encoder => f.write_str("encoder parameters"),
            Block::Rnd {
                index,
                relationship,
            } => write!(
                f,
                "RND parameters of relationship {index} (`{relationship}`)"
            ),
            Block::RndBlocks => f.write_str("RND parameter blocks"),
            Block::Estimator => f.write_str("estimator parameters"),
        }
    }
}

/// Why a bundle was not exported.
#[derive(Clone, Debug, PartialEq)]
pub enum ExportError {
    /// The bundle is for another task.
    WrongTask {
        /// The task exported for.
        expected: &'static str,
        /// The bundle's task.
        found: String,
    },
    /// The bundle was trained for another version of the task's spec.
    SpecHash {
        /// The compiled spec's hash.
        expected: u64,
        /// The bundle's.
        found: u64,
    },
    /// A recorded network shape differs from the compiled task's.
    Shape {
        /// Which shape (as the spec names it).
        field: &'static str,
        /// The compiled value.
        expected: String,
        /// The bundle's.
        found: String,
    },
    /// The gate mode code is not one the format defines, or differs from the spec's.
    GateMode {
        /// The spec's mode.
        expected: GateMode,
        /// The bundle's code.
        found: u8,
    },
    /// `theta_imp` differs from the spec's (the thresholds were calibrated for the spec's).
    ThetaImp {
        /// The spec's value.
        expected: f32,
        /// The bundle's.
        found: f32,
    },
    /// A block does not have the number of values the layout calls for.
    ParamCount {
        /// Which block.
        block: Block,
        /// Values the layout has.
        expected: usize,
        /// Values in the bundle.
        found: usize,
    },
    /// A value is NaN or infinite.
    NotFinite {
        /// Which block.
        block: Block,
        /// Index within the block (bundle order).
        index: usize,
    },
    /// A standard deviation or a threshold is zero or negative.
    NotPositive {
        /// Which block.
        block: Block,
        /// Index within the block (bundle order).
        index: usize,
        /// The value.
        value: f32,
    },
    /// Two relationships map to the same file name.
    FileNameClash {
        /// The file name.
        file: String,
        /// The relationships.
        relationships: [String; 2],
    },
}

impl fmt::Display for ExportError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ExportError::WrongTask { expected, found } => write!(
                f,
                "model bundle is for task `{found}`, not `{expected}`; export it with the `{found}` task compiled in"
            ),
            ExportError::SpecHash { expected, found } => write!(
                f,
                "model bundle was trained for spec hash {found:#018x}, this build compiled spec hash {expected:#018x}; retrain, or build with the spec the model was trained on"
            ),
            ExportError::Shape {
                field,
                expected,
                found,
            } => write!(
                f,
                "model bundle {field} is {found}, the compiled task has {expected}; retrain for this spec"
            ),
            ExportError::GateMode { expected, found } => write!(
                f,
                "model bundle gate mode code {found} is not the spec's `{}`; recalibrate for this spec",
                expected.as_str()
            ),
            ExportError::ThetaImp { expected, found } => write!(
                f,
                "model bundle theta_imp is {found}, the spec's is {expected}; recalibrate for this spec"
            ),
            ExportError::ParamCount {
                block,
                expected,
                found,
            } => write!(
                f,
                "model bundle has {found} {block}, the layout has {expected} (writer bug or foreign file)"
            ),
            ExportError::NotFinite { block, index } => write!(
                f,
                "model bundle value {index} of the {block} is not finite; retrain"
            ),
            ExportError::NotPositive {
                block,
                index,
                value,
            } => write!(
                f,
                "model bundle value {index} of the {block} is {value}, it must be positive (a standard deviation or threshold); retrain"
            ),
            ExportError::FileNameClash {
                file,
                relationships: [a, b],
            } => write!(
                f,
                "relationships `{a}` and `{b}` both map to the file name `{file}`; rename one in the spec"
            ),
        }
    }
}

impl std::error::Error for ExportError {}

/// The layouts of `task`'s networks.
struct Layouts {
    encoder: EncoderLayout,
    rnd: RndLayout,
    aux: AuxLayout,
}

fn layouts(task: &TaskTable) -> Layouts {
    // A compiled task table is validated at build time: its widths always make layouts.
    let shapes = Shapes::of(task);
    Layouts {
        encoder: shapes
            .encoder_layout()
            .expect("compiled task table: EdgeConv layer count in limits"),
        rnd: shapes
            .rnd_layout()
            .expect("compiled task table: MLP depth in limits"),
        aux: shapes
            .aux_layout()
            .expect("compiled task table: MLP depth in limits"),
    }
}

fn check_shapes(task: &TaskTable, found: &Shapes) -> Result<(), ExportError> {
    let expected = Shapes::of(task);
    let scalar = |field, e: u32, f: u32| {
        if e == f {
            Ok(())
        } else {
            Err(ExportError::Shape {
                field,
                expected: e.to_string(),
                found: f.to_string(),
            })
        }
    };
    let list = |field, e: &[u32], f: &[u32]| {
        if e == f {
            Ok(())
        } else {
            Err(ExportError::Shape {
                field,
                expected: format!("{e:?}"),
                found: format!("{f:?}"),
            })
        }
    };
    scalar("entities", expected.entities, found.entities)?;
    scalar("relationships", expected.relationships, found.relationships)?;
    scalar(
        "points per pair",
        expected.points_per_pair,
        found.points_per_pair,
    )?;
    scalar("knn_k", expected.knn_k, found.knn_k)?;
    list(
        "encoder_widths",
        &expected.encoder_widths,
        &found.encoder_widths,
    )?;
    scalar("shared_width", expected.shared_width, found.shared_width)?;
    scalar("latent_dim", expected.latent_dim, found.latent_dim)?;
    list("rnd_widths", &expected.rnd_widths, &found.rnd_widths)?;
    scalar(
        "rnd_output_dim",
        expected.rnd_output_dim,
        found.rnd_output_dim,
    )?;
    scalar("film_width", expected.film_width, found.film_width)?;
    list("aux_widths", &expected.aux_widths, &found.aux_widths)
}

/// Checks `values` of `block`: `expected` of them, all finite, those in `positive` above 0.
fn check_block(
    block: impl Fn() -> Block,
    values: &[f32],
    expected: usize,
    positive: std::ops::Range<usize>,
) -> Result<(), ExportError> {
    if values.len() != expected {
        return Err(ExportError::ParamCount {
            block: block(),
            expected,
            found: values.len(),
        });
    }
    for (index, &value) in values.iter().enumerate() {
        if !value.is_finite() {
            return Err(ExportError::NotFinite {
                block: block(),
                index,
            });
        }
        if positive.contains(&index) && value <= 0.0 {
            return Err(ExportError::NotPositive {
                block: block(),
                index,
                value,
            });
        }
    }
    Ok(())
}

/// Checks `bundle` against `task` like the runtime's loader does; the layouts on success.
fn check(task: &'static TaskTable, bundle: &Bundle) -> Result<Layouts, ExportError> {
    if bundle.task != task.name {
        return Err(ExportError::WrongTask {
            expected: task.name,
            found: bundle.task.clone(),
        });
    }
    if bundle.spec_hash != task.spec_hash {
        return Err(ExportError::SpecHash {
            expected: task.spec_hash,
            found: bundle.spec_hash,
        });
    }
    check_shapes(task, &bundle.shapes)?;
    if bundle.gate_mode() != Some(task.detection.gate_mode) {
        return Err(ExportError::GateMode {
            expected: task.detection.gate_mode,
            found: bundle.gate_mode,
        });
    }
    // Compared exactly, as the loader does (so NaN never passes).
    if bundle.theta_imp != task.detection.theta_imp {
        return Err(ExportError::ThetaImp {
            expected: task.detection.theta_imp,
            found: bundle.theta_imp,
        });
    }
    let r = task.relationships.len();
    let layouts = layouts(task);
    check_block(|| Block::Thresholds, &bundle.thresholds, r, 0..r)?;
    check_block(
        || Block::Encoder,
        &bundle.encoder,
        layouts.encoder.total,
        0..0,
    )?;
    if bundle.rnd.len() != r {
        return Err(ExportError::ParamCount {
            block: Block::RndBlocks,
            expected: r,
            found: bundle.rnd.len(),
        });
    }
    let rnd = &layouts.rnd;
    for (index, (block, info)) in bundle.rnd.iter().zip(task.relationships).enumerate() {
        check_block(
            || Block::Rnd {
                index,
                relationship: info.name.to_string(),
            },
            &block.params,
            rnd.total,
            rnd.std..rnd.std + rnd.latent,
        )?;
    }
    let aux = &layouts.aux;
    check_block(
        || Block::Estimator,
        &bundle.estimator,
        aux.total,
        aux.std..aux.std + aux.inputs,
    )?;
    Ok(layouts)
}

/// Exports `bundle`, trained for the compiled `task`, to ONNX models and their manifest.
/// Refuses (without building anything) a bundle for another task or spec, with other shapes,
/// parameter counts that do not match the layout, non-finite values, or non-positive standard
/// deviations or thresholds.
pub fn export(task: &'static TaskTable, bundle: &Bundle) -> Result<Exported, ExportError> {
    let layouts = check(task, bundle)?;
    let b = &task.budget;
    let (points, latent) = (b.points_per_pair(), b.latent_dim);

    let mut rnd_files: Vec<(String, &str)> = Vec::new();
    for info in task.relationships {
        let file = rnd_file_name(info.name);
        if let Some((_, other)) = rnd_files.iter().find(|(f, _)| *f == file) {
            return Err(ExportError::FileNameClash {
                file,
                relationships: [other.to_string(), info.name.to_string()],
            });
        }
        rnd_files.push((file, info.name));
    }

    let encoder = encoder::model(&layouts.encoder, points, b.knn_k, &bundle.encoder);
    let rnds: Vec<ExportedRnd> = rnd_files
        .into_iter()
        .zip(&bundle.rnd)
        .map(|((file, name), block)| ExportedRnd {
            relationship: name.to_string(),
            file,
            model: rnd::model(&layouts.rnd, name, &block.params),
        })
        .collect();
    let aux = aux::model(&layouts.aux, &bundle.estimator);

    let d = aux_inputs(task.entities.len());
    let mut models = vec![ModelEntry {
        file: ENCODER_FILE.to_string(),
        role: ModelRole::Encoder,
        relationship: None,
        inputs: vec![TensorSpec::float(
            ENCODER_INPUT,
            &[1, points, PAIR_FEATURES],
        )],
        outputs: vec![TensorSpec::float(ENCODER_OUTPUT, &[1, latent])],
    }];
    for rnd in &rnds {
        models.push(ModelEntry {
            file: rnd.file.clone(),
            role: ModelRole::Rnd,
            relationship: Some(rnd.relationship.clone()),
            inputs: vec![
                TensorSpec::float(RND_LATENT_INPUT, &[1, latent]),
                TensorSpec::float(RND_PROGRESS_INPUT, &[1, 1]),
            ],
            outputs: vec![TensorSpec::float(RND_OUTPUT, &[1])],
        });
    }
    models.push(ModelEntry {
        file: AUX_FILE.to_string(),
        role: ModelRole::Aux,
        relationship: None,
        inputs: vec![TensorSpec::float(AUX_INPUT, &[1, d])],
        outputs: vec![TensorSpec::float(
            AUX_OUTPUT,
            &[1, task.relationships.len() + 1],
        )],
    });

    let bytes = bundle.to_bytes();
    let cal = &bundle.calibration;
    let manifest = Manifest {
        exporter: PRODUCER_NAME.to_string(),
        exporter_version: EXPORTER_VERSION.to_string(),
        task: task.name.to_string(),
        spec_hash: manifest::hex64(task.spec_hash),
        bundle_format_version: bundle::FORMAT_VERSION,
        bundle_checksum: manifest::hex32(bundle::checksum(&bytes[bundle::HEADER_LEN..])),
        ir_version: IR_VERSION,
        opset: OPSET,
        gate_mode: task.detection.gate_mode.as_str().to_string(),
        theta_imp: bundle.theta_imp,
        persistence_ticks: task.detection.persistence_ticks,
        evidence_ticks: task.detection.evidence_ticks,
        monotone_progress: task.detection.monotone_progress,
        progress_regression: task.detection.progress_regression,
        progress_threshold: bundle.progress_threshold,
        calibration_rule: task.detection.calibration.as_str().to_string(),
        combine: task.detection.combine.as_str().to_string(),
        thresholds: task
            .relationships
            .iter()
            .zip(&bundle.thresholds)
            .map(|(info, &threshold)| Threshold {
                relationship: info.name.to_string(),
                threshold,
            })
            .collect(),
        calibration: CalibrationRecord {
            alpha: cal.alpha,
            achieved_alpha: cal.achieved_alpha,
            episodes: cal.episodes,
            method: manifest::method_name(cal.method),
            data_hash: manifest::hex64(cal.data_hash),
        },
        models,
    };
    Ok(Exported {
        encoder,
        rnds,
        aux,
        manifest,
    })
}
