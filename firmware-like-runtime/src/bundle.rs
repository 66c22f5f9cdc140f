//! Model bundles: one versioned file with everything a detector needs, checked against the
//! compiled task before a single weight is used.
//!
//! # File format (version 3)
//!
//! | offset | size | content |
//! |---|---|---|
//! | 0 | 8 | magic `RAFAILMB` |
//! | 8 | 2 | format version, `u16` little-endian ([`FORMAT_VERSION`]) |
//! | 10 | 2 | reserved, 0 |
//! | 12 | 4 | payload length in bytes, `u32` little-endian |
//! | 16 | 4 | CRC-32 (ISO-HDLC, as zlib) of the payload, `u32` little-endian |
//! | 20 | .. | payload: the postcard encoding of the fields below, in order |
//!
//! Payload fields: task name (string); spec hash (`u64`); the shapes, each a `u32` or a
//! sequence of `u32` (entities, relationships, points per pair, k, EdgeConv widths, shared
//! width, latent size, RND hidden widths, RND outputs, FiLM width, estimator hidden widths);
//! gate mode (`u8`: 0 gate, 1 weight, 2 none); `theta_imp` (`f32`); the thresholds (sequence of
//! `R` `f32`); the progress regression's threshold (`Option<f32>`: present exactly when the
//! spec's `detection.progress_regression` is on); the encoder parameters (sequence of `f32`); per relationship its RND parameters,
//! normalisation included (a sequence of `R` sequences of `f32`); the estimator's parameters,
//! normalisation included (sequence of `f32`); the calibration record (target `alpha` `f32`,
//! achieved `alpha` `f32`, calibration episodes `u32`, method `u8`: 0 split, 1 cross-fit, and the
//! `u64` hash of the demonstration store the model was trained and calibrated on: tools use it
//! to refuse evaluating on the same episodes; the detector reads and ignores it). Version 2
//! added the calibration record; version 3 the target's FiLM network in every RND block and the
//! progress regression's threshold (a version 2 bundle is refused: retrain it). Parameter order within each block: see [`crate::layout`]. The header is fixed-size so that a reader rejects another version before
//! interpreting any payload.
//!
//! # Loading
//! [`Detector::load`](crate::engine::Detector::load) (no `std`, no allocation) checks the
//! header, the checksum, the task name, the spec hash, every shape against the compiled
//! capacities and the detection settings against the spec, then streams the parameters from the
//! bytes straight into the detector's storage, validating each (finite; standard deviations and
//! thresholds positive). Every refusal is a [`BundleError`] saying what differs.
//!
//! With the `std` feature, `Bundle` is the owned form: what training writes
//! (`Bundle::to_bytes`) and tools read (`Bundle::from_bytes`); `Bundle::random` makes a
//! seeded random bundle for tests and benches.

use core::fmt;

use crate::plan::ValueDefect;
use crate::tables::GateMode;

/// File magic.
pub const MAGIC: [u8; 8] = *b"RAFAILMB";
/// The format version this build reads and writes.
pub const FORMAT_VERSION: u16 = 3;
/// Bytes before the payload.
pub const HEADER_LEN: usize = 20;

const CRC: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);

/// CRC-32 of `payload` as stored in the header.
pub fn checksum(payload: &[u8]) -> u32 {
    CRC.checksum(payload)
}

/// The gate mode's code in a bundle.
pub const fn gate_mode_code(mode: GateMode) -> u8 {
    match mode {
        GateMode::Gate => 0,
        GateMode::Weight => 1,
        GateMode::None => 2,
    }
}

/// The gate mode of a bundle code.
pub const fn gate_mode_from_code(code: u8) -> Option<GateMode> {
    match code {
        0 => Some(GateMode::Gate),
        1 => Some(GateMode::Weight),
        2 => Some(GateMode::None),
        _ => None,
    }
}

/// A name as found in a bundle, kept without allocation (`Copy`; longer names are cut).
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct Name {
    bytes: [u8; crate::limits::MAX_NAME_LEN],
    len: u8,
    truncated: bool,
}

impl Name {
    /// `name`, cut to [`crate::limits::MAX_NAME_LEN`] bytes at a character boundary.
    pub fn new(name: &str) -> Name {
        let mut len = name.len().min(crate::limits::MAX_NAME_LEN);
        while !name.is_char_boundary(len) {
            len -= 1;
        }
        let mut bytes = [0; crate::limits::MAX_NAME_LEN];
        bytes[..len].copy_from_slice(&name.as_bytes()[..len]);
        Name {
            bytes,
            len: len as u8,
            truncated: len < name.len(),
        }
    }

    /// The (possibly cut) name.
    pub fn as_str(&self) -> &str {
        core::str::from_utf8(&self.bytes[..usize::from(self.len)]).unwrap_or("?")
    }
}

impl fmt::Debug for Name {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self.as_str(), f)
    }
}

impl fmt::Display for Name {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())?;
        if self.truncated {
            f.write_str("...")?;
        }
        Ok(())
    }
}

/// A shape recorded in a bundle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Shape {
    /// Number of entities.
    Entities,
    /// Number of relationships.
    Relationships,
    /// Points per pair cloud.
    PointsPerPair,
    /// k of the kNN graph.
    KnnK,
    /// Number of EdgeConv layers.
    EncoderLayers,
    /// Width of EdgeConv layer `n`.
    EncoderWidth(u8),
    /// Width of the shared layer.
    SharedWidth,
    /// Latent size.
    LatentDim,
    /// Number of RND hidden layers.
    RndLayers,
    /// Width of RND hidden layer `n`.
    RndWidth(u8),
    /// RND output size.
    RndOutputDim,
    /// FiLM hidden width.
    FilmWidth,
    /// Number of estimator hidden layers.
    AuxLayers,
    /// Width of estimator hidden layer `n`.
    AuxWidth(u8),
    /// Number of thresholds.
    Thresholds,
    /// Number of encoder parameters.
    EncoderParams,
    /// Number of RND parameter blocks.
    RndBlocks,
    /// Number of parameters of relationship `n`'s RND.
    RndParams(u8),
    /// Number of estimator parameters.
    AuxParams,
}

impl Shape {
    /// The field's name without its index (for [`BundleError::Malformed`]).
    pub const fn name(self) -> &'static str {
        match self {
            Shape::Entities => "entities",
            Shape::Relationships => "relationships",
            Shape::PointsPerPair => "points per pair",
            Shape::KnnK => "knn_k",
            Shape::EncoderLayers => "EdgeConv layers",
            Shape::EncoderWidth(_) => "encoder_widths",
            Shape::SharedWidth => "shared_width",
            Shape::LatentDim => "latent_dim",
            Shape::RndLayers => "RND hidden layers",
            Shape::RndWidth(_) => "rnd_widths",
            Shape::RndOutputDim => "rnd_output_dim",
            Shape::FilmWidth => "film_width",
            Shape::AuxLayers => "estimator hidden layers",
            Shape::AuxWidth(_) => "aux_widths",
            Shape::Thresholds => "thresholds",
            Shape::EncoderParams => "encoder parameters",
            Shape::RndBlocks => "RND parameter blocks",
            Shape::RndParams(_) => "RND parameters",
            Shape::AuxParams => "estimator parameters",
        }
    }
}

impl fmt::Display for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Shape::Entities => f.write_str("entities"),
            Shape::Relationships => f.write_str("relationships"),
            Shape::PointsPerPair => f.write_str("points per pair"),
            Shape::KnnK => f.write_str("knn_k"),
            Shape::EncoderLayers => f.write_str("EdgeConv layers"),
            Shape::EncoderWidth(n) => write!(f, "encoder_widths[{n}]"),
            Shape::SharedWidth => f.write_str("shared_width"),
            Shape::LatentDim => f.write_str("latent_dim"),
            Shape::RndLayers => f.write_str("RND hidden layers"),
            Shape::RndWidth(n) => write!(f, "rnd_widths[{n}]"),
            Shape::RndOutputDim => f.write_str("rnd_output_dim"),
            Shape::FilmWidth => f.write_str("film_width"),
            Shape::AuxLayers => f.write_str("estimator hidden layers"),
            Shape::AuxWidth(n) => write!(f, "aux_widths[{n}]"),
            Shape::Thresholds => f.write_str("thresholds"),
            Shape::EncoderParams => f.write_str("encoder parameters"),
            Shape::RndBlocks => f.write_str("RND parameter blocks"),
            Shape::RndParams(n) => write!(f, "RND parameters of relationship {n}"),
            Shape::AuxParams => f.write_str("estimator parameters"),
        }
    }
}

/// A parameter block of a bundle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Section {
    /// `theta_imp`.
    ThetaImp,
    /// The thresholds.
    Thresholds,
    /// The encoder.
    Encoder,
    /// The RND of relationship `n`.
    Rnd(u8),
    /// The estimator.
    Estimator,
}

impl Section {
    /// The block's name without its index (for [`BundleError::Malformed`]).
    pub const fn name(self) -> &'static str {
        match self {
            Section::ThetaImp => "theta_imp",
            Section::Thresholds => "thresholds",
            Section::Encoder => "encoder parameters",
            Section::Rnd(_) => "RND parameters",
            Section::Estimator => "estimator parameters",
        }
    }
}

impl fmt::Display for Section {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Section::ThetaImp => f.write_str("theta_imp"),
            Section::Thresholds => f.write_str("thresholds"),
            Section::Encoder => f.write_str("encoder"),
            Section::Rnd(n) => write!(f, "RND of relationship {n}"),
            Section::Estimator => f.write_str("estimator"),
        }
    }
}

/// Why a bundle was refused. `Copy`, no allocation; `Display` says what to do.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BundleError {
    /// Shorter than its header or than the payload length it declares.
    Truncated {
        /// Bytes the header (and its length field) require.
        needed: u64,
        /// Bytes present.
        found: u64,
    },
    /// Not a model bundle.
    BadMagic,
    /// A format version this build does not read.
    UnsupportedVersion {
        /// Version in the file.
        found: u16,
        /// The version this build reads.
        supported: u16,
    },
    /// The payload does not match its checksum (a damaged file).
    Checksum {
        /// CRC in the header.
        stored: u32,
        /// CRC of the payload.
        computed: u32,
    },
    /// The payload does not decode as the format (a writer bug).
    Malformed {
        /// The field that failed (e.g. `thresholds`, `encoder parameters`).
        field: &'static str,
        /// Payload offset where that field starts (the file offset is `HEADER_LEN` more).
        offset: u64,
    },
    /// Bytes after the last field.
    TrailingBytes {
        /// How many.
        count: u64,
    },
    /// Made for another task.
    WrongTask {
        /// The compiled task.
        expected: &'static str,
        /// The bundle's task.
        found: Name,
    },
    /// Made for another version of this task's spec.
    SpecHash {
        /// The compiled spec's hash.
        expected: u64,
        /// The bundle's.
        found: u64,
    },
    /// A shape differs from the compiled task's.
    Shape {
        /// Which shape.
        shape: Shape,
        /// The compiled value.
        expected: u64,
        /// The bundle's.
        found: u64,
    },
    /// The gate mode, `theta_imp` or the presence of the progress regression threshold differs
    /// from the spec the thresholds must be used with.
    DetectionMismatch,
    /// A value is not usable: NaN or infinite, or a standard deviation, threshold or
    /// `theta_imp` out of range.
    BadValue {
        /// Where.
        section: Section,
        /// Index within the section (bundle order).
        index: u32,
    },
}

impl fmt::Display for BundleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            BundleError::Truncated { needed, found } => write!(
                f,
                "model bundle truncated: {found} bytes, {needed} needed; copy the file again"
            ),
            BundleError::BadMagic => {
                f.write_str("not a RAFAIL model bundle (bad magic); pass a file written by training")
            }
            BundleError::UnsupportedVersion { found, supported } => write!(
                f,
                "model bundle format version {found}, this build reads version {supported}; re-export the model with a matching build"
            ),
            BundleError::Checksum { stored, computed } => write!(
                f,
                "model bundle checksum mismatch (stored {stored:#010x}, computed {computed:#010x}): the file is damaged"
            ),
            BundleError::Malformed { field, offset } => write!(
                f,
                "model bundle field `{field}` does not decode at payload byte {offset} (file byte {}): a writer bug or a foreign file",
                offset + HEADER_LEN as u64
            ),
            BundleError::TrailingBytes { count } => {
                write!(f, "model bundle has {count} unexpected bytes after its last field")
            }
            BundleError::WrongTask { expected, found } => write!(
                f,
                "model bundle is for task `{found}`, this detector runs `{expected}`; pass the `{expected}` bundle"
            ),
            BundleError::SpecHash { expected, found } => write!(
                f,
                "model bundle was trained for spec hash {found:#018x}, this build compiled spec hash {expected:#018x}; retrain, or build with the spec the model was trained on"
            ),
            BundleError::Shape {
                shape,
                expected,
                found,
            } => write!(
                f,
                "model bundle {shape} is {found}, the compiled task has {expected}; retrain for this spec"
            ),
            BundleError::DetectionMismatch => f.write_str(
                "model bundle gate mode, theta_imp or progress regression differs from the spec its thresholds must be used with; recalibrate",
            ),
            BundleError::BadValue { section, index } => write!(
                f,
                "model bundle value {index} of the {section} is not usable (non-finite, or a non-positive threshold or standard deviation)"
            ),
        }
    }
}

impl From<(Section, u32, ValueDefect)> for BundleError {
    fn from((section, index, _): (Section, u32, ValueDefect)) -> Self {
        BundleError::BadValue { section, index }
    }
}

/// Checks the header and checksum of `bytes`; returns the payload.
pub fn payload(bytes: &[u8]) -> Result<&[u8], BundleError> {
    if bytes.len() < HEADER_LEN {
        if bytes.len() >= MAGIC.len() && bytes[..MAGIC.len()] != MAGIC {
            return Err(BundleError::BadMagic);
        }
        return Err(BundleError::Truncated {
            needed: HEADER_LEN as u64,
            found: bytes.len() as u64,
        });
    }
    if bytes[..8] != MAGIC {
        return Err(BundleError::BadMagic);
    }
    let version = u16::from_le_bytes([bytes[8], bytes[9]]);
    if version != FORMAT_VERSION {
        return Err(BundleError::UnsupportedVersion {
            found: version,
            supported: FORMAT_VERSION,
        });
    }
    let len = u32::from_le_bytes([bytes[12], bytes[13], bytes[14], bytes[15]]) as usize;
    let stored = u32::from_le_bytes([bytes[16], bytes[17], bytes[18], bytes[19]]);
    let body = &bytes[HEADER_LEN..];
    if body.len() < len {
        return Err(BundleError::Truncated {
            needed: (HEADER_LEN + len) as u64,
            found: bytes.len() as u64,
        });
    }
    if body.len() > len {
        return Err(BundleError::TrailingBytes {
            count: (body.len() - len) as u64,
        });
    }
    let computed = checksum(body);
    if computed != stored {
        return Err(BundleError::Checksum { stored, computed });
    }
    Ok(body)
}

/// The header for `payload`.
pub fn header(payload: &[u8]) -> [u8; HEADER_LEN] {
    let mut h = [0; HEADER_LEN];
    h[..8].copy_from_slice(&MAGIC);
    h[8..10].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    h[12..16].copy_from_slice(&(payload.len() as u32).to_le_bytes());
    h[16..20].copy_from_slice(&checksum(payload).to_le_bytes());
    h
}

/// Streams the payload's fields (no allocation).
#[derive(Debug)]
pub(crate) struct Reader<'a> {
    rest: &'a [u8],
    total: usize,
}

impl<'a> Reader<'a> {
    pub(crate) fn new(payload: &'a [u8]) -> Reader<'a> {
        Reader {
            rest: payload,
            total: payload.len(),
        }
    }

    fn malformed(&self, field: &'static str) -> BundleError {
        BundleError::Malformed {
            field,
            offset: (self.total - self.rest.len()) as u64,
        }
    }

    /// The next value (postcard), the bundle's `field`.
    pub(crate) fn take<T: serde::Deserialize<'a>>(
        &mut self,
        field: &'static str,
    ) -> Result<T, BundleError> {
        let (value, rest) =
            postcard::take_from_bytes::<T>(self.rest).map_err(|_| self.malformed(field))?;
        self.rest = rest;
        Ok(value)
    }

    /// A sequence length, of the bundle's `field`.
    pub(crate) fn len(&mut self, field: &'static str) -> Result<usize, BundleError> {
        self.take::<usize>(field)
    }

    /// `n` `f32` (postcard writes each as 4 little-endian bytes) handed to `sink(k, value)`.
    pub(crate) fn floats(
        &mut self,
        n: usize,
        mut sink: impl FnMut(usize, f32) -> Result<(), ValueDefect>,
        section: Section,
    ) -> Result<(), BundleError> {
        let bytes = n
            .checked_mul(4)
            .ok_or_else(|| self.malformed(section.name()))?;
        if self.rest.len() < bytes {
            return Err(self.malformed(section.name()));
        }
        let (data, rest) = self.rest.split_at(bytes);
        for (k, chunk) in data.chunks_exact(4).enumerate() {
            let value = f32::from_le_bytes([chunk[0], chunk[1], chunk[2], chunk[3]]);
            sink(k, value).map_err(|_| BundleError::BadValue {
                section,
                index: k as u32,
            })?;
        }
        self.rest = rest;
        Ok(())
    }

    /// Bytes left.
    pub(crate) fn remaining(&self) -> usize {
        self.rest.len()
    }
}

#[cfg(feature = "std")]
pub use owned::{Bundle, Calibration, RndBlock, Shapes};

#[cfg(feature = "std")]
mod owned {
    use std::string::{String, ToString};
    use std::vec::Vec;

    use serde::{Deserialize, Serialize};

    use super::{BundleError, gate_mode_code, gate_mode_from_code, header, payload};
    use crate::layout::{self, AuxLayout, EncoderLayout, RndLayout, Widths};
    use crate::prng::SplitMix64;
    use crate::tables::{GateMode, TaskTable};

    /// The shapes a bundle records (see the format in [`crate::bundle`]).
    #[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
    pub struct Shapes {
        /// Entities.
        pub entities: u32,
        /// Relationships.
        pub relationships: u32,
        /// Points per pair cloud.
        pub points_per_pair: u32,
        /// k of the kNN graph.
        pub knn_k: u32,
        /// EdgeConv widths.
        pub encoder_widths: Vec<u32>,
        /// Shared layer width.
        pub shared_width: u32,
        /// Latent size.
        pub latent_dim: u32,
        /// RND hidden widths.
        pub rnd_widths: Vec<u32>,
        /// RND outputs.
        pub rnd_output_dim: u32,
        /// FiLM hidden width.
        pub film_width: u32,
        /// Estimator hidden widths.
        pub aux_widths: Vec<u32>,
    }

    fn usizes(xs: &[u32]) -> Vec<usize> {
        xs.iter().map(|&x| x as usize).collect()
    }

    impl Shapes {
        /// The shapes of `task`'s networks.
        pub fn of(task: &TaskTable) -> Shapes {
            let b = &task.budget;
            let u = |xs: &[usize]| xs.iter().map(|&x| x as u32).collect();
            Shapes {
                entities: task.entities.len() as u32,
                relationships: task.relationships.len() as u32,
                points_per_pair: b.points_per_pair() as u32,
                knn_k: b.knn_k as u32,
                encoder_widths: u(b.encoder_widths),
                shared_width: b.shared_width as u32,
                latent_dim: b.latent_dim as u32,
                rnd_widths: u(b.rnd_widths),
                rnd_output_dim: b.rnd_output_dim as u32,
                film_width: b.film_width as u32,
                aux_widths: u(b.aux_widths),
            }
        }

        /// Layout of the encoder parameters (`None` for an impossible layer count).
        pub fn encoder_layout(&self) -> Option<EncoderLayout> {
            EncoderLayout::new(
                &usizes(&self.encoder_widths),
                self.shared_width as usize,
                self.latent_dim as usize,
            )
        }

        /// Layout of one relationship's RND parameters.
        pub fn rnd_layout(&self) -> Option<RndLayout> {
            Some(RndLayout::new(
                self.latent_dim as usize,
                &Widths::new(&usizes(&self.rnd_widths))?,
                self.rnd_output_dim as usize,
                self.film_width as usize,
            ))
        }

        /// Layout of the estimator parameters.
        pub fn aux_layout(&self) -> Option<AuxLayout> {
            Some(AuxLayout::new(
                self.entities as usize,
                self.relationships as usize,
                &Widths::new(&usizes(&self.aux_widths))?,
            ))
        }
    }

    /// One relationship's RND parameters in bundle order (see [`crate::layout`]).
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    pub struct RndBlock {
        /// Latent mean, std, target, predictor, FiLM: `layout::rnd_params(..)` values.
        pub params: Vec<f32>,
    }

    /// An owned model bundle (`std`): the serde form of the file's payload.
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    pub struct Bundle {
        /// Task name.
        pub task: String,
        /// Spec hash of the task the model was trained for.
        pub spec_hash: u64,
        /// Network shapes.
        pub shapes: Shapes,
        /// Gate mode code ([`gate_mode_code`]).
        pub gate_mode: u8,
        /// Importance gate.
        pub theta_imp: f32,
        /// Conformal threshold per relationship.
        pub thresholds: Vec<f32>,
        /// Conformal threshold of the progress regression (`detection.progress_regression`):
        /// `Some` exactly when the spec turns the rule on.
        pub progress_threshold: Option<f32>,
        /// Encoder parameters in bundle order.
        pub encoder: Vec<f32>,
        /// Per relationship, its RND block.
        pub rnd: Vec<RndBlock>,
        /// Estimator parameters in bundle order (normalisation first).
        pub estimator: Vec<f32>,
        /// How the thresholds were calibrated.
        pub calibration: Calibration,
    }

    /// How a bundle's thresholds were calibrated (the payload's last record).
    #[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
    pub struct Calibration {
        /// Target miscoverage: the spec's `alpha` (share of successful episodes allowed to alarm).
        pub alpha: f32,
        /// The smallest `alpha` the finite-sample quantile could honour with this many episodes,
        /// `max(alpha, 1 / (n + 1))`.
        pub achieved_alpha: f32,
        /// Calibration episodes (one maximum score each).
        pub episodes: u32,
        /// 0 split (held-out demonstrations), 1 cross-fit (every demonstration held out once).
        pub method: u8,
        /// Hash of the demonstration store used for training and calibration (0 unknown).
        pub data_hash: u64,
    }

    /// Glorot-uniform weights, small biases, identity normalisation: a network that runs and
    /// gives varied, finite outputs.
    struct Filler {
        rng: SplitMix64,
    }

    impl Filler {
        fn dense(&mut self, out: &mut [f32], fan_in: usize, fan_out: usize) {
            let bound = (6.0 / (fan_in + fan_out) as f32).sqrt();
            let (w, b) = out.split_at_mut(fan_in * fan_out);
            for v in w {
                *v = bound * self.rng.next_signed();
            }
            for v in b {
                *v = 0.1 * self.rng.next_signed();
            }
        }
    }

    impl Bundle {
        /// A bundle for `task` with every parameter zero, standard deviations 1, thresholds 1.
        pub fn zeroed(task: &TaskTable) -> Bundle {
            let shapes = Shapes::of(task);
            let encoder = shapes.encoder_layout().expect("valid task table");
            let rnd = shapes.rnd_layout().expect("valid task table");
            let aux = shapes.aux_layout().expect("valid task table");
            let mut block = std::vec![0.0; rnd.total];
            block[rnd.std..rnd.std + rnd.latent].fill(1.0);
            let mut estimator = std::vec![0.0; aux.total];
            estimator[aux.std..aux.std + aux.inputs].fill(1.0);
            let relationships = task.relationships.len();
            Bundle {
                task: task.name.to_string(),
                spec_hash: task.spec_hash,
                shapes,
                gate_mode: gate_mode_code(task.detection.gate_mode),
                theta_imp: task.detection.theta_imp,
                thresholds: std::vec![1.0; relationships],
                progress_threshold: task.detection.progress_regression.then_some(1.0),
                encoder: std::vec![0.0; encoder.total],
                rnd: std::vec![RndBlock { params: block }; relationships],
                estimator,
                calibration: Calibration {
                    alpha: task.detection.alpha,
                    achieved_alpha: 1.0,
                    episodes: 0,
                    method: 0,
                    data_hash: 0,
                },
            }
        }

        /// A bundle for `task` with seeded random weights (Glorot-uniform), identity
        /// normalisation and thresholds 1: for tests and benches until training exists. The
        /// same seed gives the same bundle.
        pub fn random(task: &TaskTable, seed: u64) -> Bundle {
            let mut bundle = Bundle::zeroed(task);
            let mut fill = Filler {
                rng: SplitMix64::new(seed),
            };
            let encoder = bundle.shapes.encoder_layout().expect("valid task table");
            for layer in encoder.edge_layers() {
                fill.dense(
                    &mut bundle.encoder[layer.weight..layer.bias + layer.c_out],
                    2 * layer.c_in,
                    layer.c_out,
                );
            }
            for dense in [encoder.shared, encoder.latent] {
                fill.dense(
                    &mut bundle.encoder[dense.weight..dense.end()],
                    dense.fan_in,
                    dense.fan_out,
                );
            }
            let rnd = bundle.shapes.rnd_layout().expect("valid task table");
            for block in &mut bundle.rnd {
                for dense in rnd
                    .target
                    .layers()
                    .iter()
                    .chain(rnd.predictor.layers())
                    .chain([
                        &rnd.film_hidden,
                        &rnd.film_out,
                        &rnd.target_film_hidden,
                        &rnd.target_film_out,
                    ])
                {
                    fill.dense(
                        &mut block.params[dense.weight..dense.end()],
                        dense.fan_in,
                        dense.fan_out,
                    );
                }
                // Both FiLM networks near identity: gamma around 1.
                for out in [rnd.film_out, rnd.target_film_out] {
                    let mut at = out.bias;
                    for &width in bundle.shapes.rnd_widths.iter() {
                        for v in &mut block.params[at..at + width as usize] {
                            *v += 1.0;
                        }
                        at += 2 * width as usize;
                    }
                }
            }
            let aux = bundle.shapes.aux_layout().expect("valid task table");
            for dense in aux.mlp.layers() {
                fill.dense(
                    &mut bundle.estimator[dense.weight..dense.end()],
                    dense.fan_in,
                    dense.fan_out,
                );
            }
            bundle
        }

        /// The gate mode, if the code is valid.
        pub fn gate_mode(&self) -> Option<GateMode> {
            gate_mode_from_code(self.gate_mode)
        }

        /// The file bytes: header, then the postcard payload.
        pub fn to_bytes(&self) -> Vec<u8> {
            let body = postcard::to_allocvec(self).expect("a Bundle always serialises");
            let mut out = Vec::with_capacity(super::HEADER_LEN + body.len());
            out.extend_from_slice(&header(&body));
            out.extend_from_slice(&body);
            out
        }

        /// Reads a bundle file (header and checksum checked; the task is not: a detector's
        /// `load` checks it against its compiled task).
        pub fn from_bytes(bytes: &[u8]) -> Result<Bundle, BundleError> {
            let body = payload(bytes)?;
            // Field by field in declaration order (postcard's), so a failure names the byte
            // where the field that failed starts.
            let mut r = super::Reader::new(body);
            let bundle = Bundle {
                task: r.take("task")?,
                spec_hash: r.take("spec hash")?,
                shapes: r.take("shapes")?,
                gate_mode: r.take("gate mode")?,
                theta_imp: r.take("theta imp")?,
                thresholds: r.take("thresholds")?,
                progress_threshold: r.take("progress threshold")?,
                encoder: r.take("encoder")?,
                rnd: r.take("rnd")?,
                estimator: r.take("estimator")?,
                calibration: r.take("calibration")?,
            };
            if r.remaining() > 0 {
                return Err(BundleError::TrailingBytes {
                    count: r.remaining() as u64,
                });
            }
            Ok(bundle)
        }

        /// Writes the bundle file, complete or not at all ([`crate::files`]): a node or a
        /// script never loads a half-written bundle.
        pub fn write_file(&self, path: &std::path::Path) -> std::io::Result<()> {
            crate::files::write_atomically(path, &self.to_bytes())
        }

        /// The number of parameters the shapes call for, per block: (encoder, RND, estimator).
        pub fn expected_params(&self) -> Option<(usize, usize, usize)> {
            Some((
                layout::encoder_params(
                    &usizes(&self.shapes.encoder_widths),
                    self.shapes.shared_width as usize,
                    self.shapes.latent_dim as usize,
                ),
                self.shapes.rnd_layout()?.total,
                self.shapes.aux_layout()?.total,
            ))
        }
    }
}
