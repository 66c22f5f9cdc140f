//! The onnxruntime backend of the RAFAIL detector.
//!
//! [`OrtNetworks`] runs the models of `rafail-exporter` (`encoder.onnx`, `rnd_<rel>.onnx`,
//! `aux.onnx`) in onnxruntime sessions and implements the runtime's
//! [`Networks`](firmware_like_runtime::Networks) trait, so
//! `Detector::evaluate_with(observation, slot, &mut networks)` makes the same decisions as the
//! native `Detector::evaluate` with onnxruntime computing the numbers: same input validation,
//! pair clouds, gating, attribution and latch (the engine's), the networks swapped.
//!
//! # The shared library
//! `ort` is built with `load-dynamic`: nothing links against onnxruntime at build time.
//! [`OrtOptions::library`], else `ORT_DYLIB_PATH`, else the workspace's
//! `.onnxruntime/libonnxruntime.so` (what `bash scripts/setup-onnxruntime.sh` fetches from the
//! pinned PyPI wheel) is loaded once per process; a missing file is an error that names the
//! setup step.
//!
//! Unlike the native path this backend allocates per call (onnxruntime's outputs); it is the
//! reference deployments compare against, not the no-allocation loop.

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use firmware_like_runtime::bundle::Bundle;
use firmware_like_runtime::layout::PAIR_FEATURES;
use firmware_like_runtime::networks::{InferenceError, Network, Networks};
use firmware_like_runtime::tables::TaskTable;
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::TensorRef;
use rafail_exporter::{AUX_FILE, ENCODER_FILE, Exported};

/// The onnxruntime release `scripts/setup-onnxruntime.sh` pins.
pub const ONNXRUNTIME_VERSION: &str = "1.23.2";

/// The setup command named in errors.
pub const SETUP: &str = "bash scripts/setup-onnxruntime.sh";

/// Where the workspace's setup script puts the library.
fn workspace_library() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(".onnxruntime/libonnxruntime.so")
}

/// The library this process would load: `explicit`, else `ORT_DYLIB_PATH`, else the workspace's.
pub fn library_path(explicit: Option<&Path>) -> PathBuf {
    match (explicit, std::env::var_os("ORT_DYLIB_PATH")) {
        (Some(path), _) => path.to_path_buf(),
        (None, Some(path)) => PathBuf::from(path),
        (None, None) => workspace_library(),
    }
}

/// Whether the library [`library_path`] names exists (tests use this to decide whether to run).
pub fn library_available() -> bool {
    library_path(None).is_file()
}

/// What went wrong setting the backend up or running it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum OrtError {
    /// The shared library is missing or could not be loaded.
    Library {
        /// The file tried.
        path: PathBuf,
        /// Why it failed.
        reason: String,
    },
    /// onnxruntime could not create its environment.
    Environment(String),
    /// A model could not be loaded into a session.
    Model {
        /// The model's file name.
        file: String,
        /// onnxruntime's error.
        reason: String,
    },
    /// The export of the bundle failed.
    Export(String),
    /// A model ran but failed or returned an unexpected shape.
    Run {
        /// The model's file name.
        file: String,
        /// What failed.
        reason: String,
    },
}

impl fmt::Display for OrtError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            OrtError::Library { path, reason } => write!(
                f,
                "onnxruntime library {}: {reason}; run `{SETUP}` (fetches onnxruntime \
                 {ONNXRUNTIME_VERSION} from PyPI) or set ORT_DYLIB_PATH",
                path.display()
            ),
            OrtError::Environment(e) => write!(f, "onnxruntime environment: {e}"),
            OrtError::Model { file, reason } => {
                write!(f, "{file}: onnxruntime cannot load it: {reason}")
            }
            OrtError::Export(e) => write!(f, "export to ONNX failed: {e}"),
            OrtError::Run { file, reason } => write!(f, "{file}: onnxruntime run failed: {reason}"),
        }
    }
}

impl std::error::Error for OrtError {}

/// Backend options.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OrtOptions {
    /// onnxruntime intra-op threads per session (default 1: the same single core the native
    /// loop uses).
    pub intra_threads: usize,
    /// The shared library (default: see [`library_path`]).
    pub library: Option<PathBuf>,
}

impl Default for OrtOptions {
    fn default() -> Self {
        OrtOptions {
            intra_threads: 1,
            library: None,
        }
    }
}

/// The process's onnxruntime environment (onnxruntime allows one), created on first use from
/// the first library path asked for.
fn environment(library: Option<&Path>) -> Result<&'static ort::environment::Environment, OrtError> {
    static ENVIRONMENT: OnceLock<Result<ort::environment::Environment, OrtError>> = OnceLock::new();
    let result = ENVIRONMENT.get_or_init(|| {
        let path = library_path(library);
        if !path.is_file() {
            return Err(OrtError::Library {
                path,
                reason: "no such file".into(),
            });
        }
        let builder = ort::init_from(&path).map_err(|e| OrtError::Library {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        builder
            .with_name("rafail")
            .with_telemetry(false)
            .build()
            .map_err(|e| OrtError::Environment(e.to_string()))
    });
    result.as_ref().map_err(Clone::clone)
}

/// One ONNX model in an onnxruntime session, with its file name for errors.
#[derive(Debug)]
pub struct OrtModel {
    file: String,
    session: Session,
}

/// Internal short name.
type Model = OrtModel;

impl OrtModel {
    /// Loads `bytes` (an ONNX model; `file` names it in errors) with `options`.
    pub fn from_bytes(
        file: &str,
        bytes: &[u8],
        options: &OrtOptions,
    ) -> Result<OrtModel, OrtError> {
        let env = environment(options.library.as_deref())?;
        OrtModel::load(env, file, bytes, options.intra_threads.max(1))
    }

    fn load(
        env: &ort::environment::Environment,
        file: &str,
        bytes: &[u8],
        threads: usize,
    ) -> Result<OrtModel, OrtError> {
        let err = |e: &dyn fmt::Display| OrtError::Model {
            file: file.to_string(),
            reason: e.to_string(),
        };
        let session = Session::builder(env)
            .map_err(|e| err(&e))?
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(|e| err(&e))?
            .with_intra_threads(threads)
            .map_err(|e| err(&e))?
            .with_inter_threads(1)
            .map_err(|e| err(&e))?
            .commit_from_memory(bytes)
            .map_err(|e| err(&e))?;
        Ok(Model {
            file: file.to_string(),
            session,
        })
    }

    /// Runs the model on float32 inputs `(shape, data)` (one or two); copies output 0, which
    /// must have `out.len()` values, into `out`.
    pub fn run(&mut self, inputs: &[(&[usize], &[f32])], out: &mut [f32]) -> Result<(), OrtError> {
        let err = |e: &dyn fmt::Display| OrtError::Run {
            file: self.file.clone(),
            reason: e.to_string(),
        };
        fn tensor<'a>((shape, data): (&'a [usize], &'a [f32])) -> ort::Result<TensorRef<'a, f32>> {
            TensorRef::from_array_view((shape, data))
        }
        let outputs = match *inputs {
            [a] => {
                let a = tensor(a).map_err(|e| err(&e))?;
                self.session.run(ort::inputs![a])
            }
            [a, b] => {
                let a = tensor(a).map_err(|e| err(&e))?;
                let b = tensor(b).map_err(|e| err(&e))?;
                self.session.run(ort::inputs![a, b])
            }
            _ => return Err(err(&format!("{} inputs are not supported", inputs.len()))),
        }
        .map_err(|e| err(&e))?;
        let (_, data) = outputs[0]
            .try_extract_tensor::<f32>()
            .map_err(|e| err(&e))?;
        if data.len() != out.len() {
            return Err(err(&format!(
                "output has {} values, expected {}",
                data.len(),
                out.len()
            )));
        }
        out.copy_from_slice(data);
        Ok(())
    }
}

/// The exported networks of one bundle in onnxruntime sessions.
#[derive(Debug)]
pub struct OrtNetworks {
    encoder: Model,
    rnds: Vec<Model>,
    aux: Model,
    points: usize,
    latent: usize,
    aux_inputs: usize,
    last_error: Option<OrtError>,
}

impl OrtNetworks {
    /// Exports `bundle` (checked against `task`) in memory and loads the models.
    pub fn from_bundle(
        task: &'static TaskTable,
        bundle: &Bundle,
        options: &OrtOptions,
    ) -> Result<OrtNetworks, OrtError> {
        let exported =
            rafail_exporter::export(task, bundle).map_err(|e| OrtError::Export(e.to_string()))?;
        OrtNetworks::from_exported(task, &exported, options)
    }

    /// Loads already exported models.
    pub fn from_exported(
        task: &'static TaskTable,
        exported: &Exported,
        options: &OrtOptions,
    ) -> Result<OrtNetworks, OrtError> {
        let env = environment(options.library.as_deref())?;
        let threads = options.intra_threads.max(1);
        let encoder = Model::load(env, ENCODER_FILE, &exported.encoder, threads)?;
        let rnds = exported
            .rnds
            .iter()
            .map(|r| Model::load(env, &r.file, &r.model, threads))
            .collect::<Result<Vec<_>, _>>()?;
        let aux = Model::load(env, AUX_FILE, &exported.aux, threads)?;
        Ok(OrtNetworks::assemble(task, encoder, rnds, aux))
    }

    /// Loads the models of an export directory (`rafail export --out DIR`): an unreadable or
    /// unloadable file is an error naming it.
    pub fn from_dir(
        task: &'static TaskTable,
        dir: &Path,
        options: &OrtOptions,
    ) -> Result<OrtNetworks, OrtError> {
        let read = |file: &str| {
            std::fs::read(dir.join(file)).map_err(|e| OrtError::Model {
                file: dir.join(file).display().to_string(),
                reason: e.to_string(),
            })
        };
        let env = environment(options.library.as_deref())?;
        let threads = options.intra_threads.max(1);
        let named = |file: &str| dir.join(file).display().to_string();
        let encoder = Model::load(env, &named(ENCODER_FILE), &read(ENCODER_FILE)?, threads)?;
        let rnds = task
            .relationships
            .iter()
            .map(|r| {
                let file = rafail_exporter::rnd_file_name(r.name);
                Model::load(env, &named(&file), &read(&file)?, threads)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let aux = Model::load(env, &named(AUX_FILE), &read(AUX_FILE)?, threads)?;
        Ok(OrtNetworks::assemble(task, encoder, rnds, aux))
    }

    /// The loaded models with `task`'s input sizes.
    fn assemble(
        task: &'static TaskTable,
        encoder: Model,
        rnds: Vec<Model>,
        aux: Model,
    ) -> OrtNetworks {
        OrtNetworks {
            encoder,
            rnds,
            aux,
            points: task.budget.points_per_pair(),
            latent: task.budget.latent_dim,
            aux_inputs: firmware_like_runtime::layout::aux_inputs(task.entities.len()),
            last_error: None,
        }
    }

    /// The error behind the last [`InferenceError`], with onnxruntime's message.
    pub fn last_error(&self) -> Option<&OrtError> {
        self.last_error.as_ref()
    }

    /// The encoder alone (benches, parity tests): the latent of one pair cloud.
    pub fn encode_cloud(
        &mut self,
        cloud: &[[f32; PAIR_FEATURES]],
        latent: &mut [f32],
    ) -> Result<(), OrtError> {
        let shape = [1, cloud.len(), PAIR_FEATURES];
        self.encoder.run(&[(&shape, cloud.as_flattened())], latent)
    }

    /// One relationship's RND score (benches, parity tests).
    pub fn score_latent(
        &mut self,
        relationship: usize,
        latent: &[f32],
        progress: f32,
    ) -> Result<f32, OrtError> {
        let mut score = [0.0_f32];
        let model = self
            .rnds
            .get_mut(relationship)
            .ok_or_else(|| OrtError::Run {
                file: format!("rnd #{relationship}"),
                reason: "no such relationship".into(),
            })?;
        model.run(
            &[(&[1, latent.len()], latent), (&[1, 1], &[progress])],
            &mut score,
        )?;
        Ok(score[0])
    }

    /// The estimator on raw features (benches, parity tests).
    pub fn estimate_features(&mut self, features: &[f32], out: &mut [f32]) -> Result<(), OrtError> {
        self.aux.run(&[(&[1, features.len()], features)], out)
    }

    fn record<T>(
        &mut self,
        result: Result<T, OrtError>,
        network: Network,
        relationship: usize,
    ) -> Result<T, InferenceError> {
        result.map_err(|e| {
            self.last_error = Some(e);
            InferenceError {
                network,
                relationship: u8::try_from(relationship).unwrap_or(u8::MAX),
            }
        })
    }
}

impl Networks for OrtNetworks {
    fn encode(
        &mut self,
        cloud: &[[f32; PAIR_FEATURES]],
        latent: &mut [f32],
    ) -> Result<(), InferenceError> {
        let result = if cloud.len() != self.points || latent.len() != self.latent {
            Err(OrtError::Run {
                file: self.encoder.file.clone(),
                reason: format!(
                    "cloud of {} points / latent of {} values, the model takes {} / {}",
                    cloud.len(),
                    latent.len(),
                    self.points,
                    self.latent
                ),
            })
        } else {
            self.encode_cloud(cloud, latent)
        };
        self.record(result, Network::Encoder, 0)
    }

    fn score(
        &mut self,
        relationship: usize,
        latent: &[f32],
        progress: f32,
    ) -> Result<f32, InferenceError> {
        let result = self.score_latent(relationship, latent, progress);
        self.record(result, Network::Rnd, relationship)
    }

    fn estimate(&mut self, features: &[f32], out: &mut [f32]) -> Result<(), InferenceError> {
        let result = if features.len() == self.aux_inputs {
            self.estimate_features(features, out)
        } else {
            Err(OrtError::Run {
                file: self.aux.file.clone(),
                reason: format!(
                    "{} features, the model takes {}",
                    features.len(),
                    self.aux_inputs
                ),
            })
        };
        self.record(result, Network::Estimator, 0)
    }
}
