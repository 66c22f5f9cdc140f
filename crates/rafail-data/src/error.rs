//! [`DataError`], the one error type of the crate.
//!
//! Every message starts with where the problem is (an array such as `data/point_entity`, a root
//! attribute, a file), then says what is wrong and, where there is one, how to fix it, in the
//! `where: problem; help: fix` style of the rest of the project's messages.

use std::fmt;
use std::path::PathBuf;

/// What went wrong while writing, reading or rendering an episode store.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum DataError {
    /// A filesystem problem with the store directory or an output file.
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What failed.
        problem: String,
        /// How to fix it.
        help: String,
    },
    /// The directory holds no zarr group (neither `zarr.json` nor `.zgroup` at its root).
    NotAStore {
        /// The directory that was opened.
        path: PathBuf,
        /// Details.
        problem: String,
    },
    /// A required array is absent.
    MissingArray {
        /// Array path inside the store, e.g. `data/point_cloud`.
        array: String,
        /// How to fix it.
        help: String,
    },
    /// An array has another data type than the format requires.
    WrongDtype {
        /// Array path inside the store.
        array: String,
        /// The data type found.
        found: String,
        /// The data type(s) accepted.
        expected: String,
    },
    /// An array's rank or shape does not fit the format or the other arrays.
    WrongShape {
        /// Array path inside the store.
        array: String,
        /// The shape found.
        found: Vec<u64>,
        /// What was expected, in words (e.g. `[T=120, N=1024, C>=3]`).
        expected: String,
    },
    /// An array holds values the format does not allow.
    InvalidValue {
        /// Array path inside the store.
        array: String,
        /// What is wrong, with the offending index.
        problem: String,
        /// How to fix it.
        help: String,
    },
    /// A root group attribute (`task`, `entities`, `fps`, ...) is missing or invalid.
    Attribute {
        /// Attribute name.
        name: String,
        /// What is wrong.
        problem: String,
        /// How to fix it.
        help: String,
    },
    /// The store's `task` attribute names another task than the table it is opened for.
    TaskMismatch {
        /// The store's `task` attribute.
        store: String,
        /// The task table's name.
        table: String,
    },
    /// An entity of the task spec is not among the store's `entities`.
    MissingEntity {
        /// The spec entity that is missing.
        entity: String,
        /// The task.
        task: String,
        /// The store's `entities` attribute.
        store_entities: Vec<String>,
    },
    /// A chunk inside an array's declared shape is not stored. Zarr would read it as the fill
    /// value (zeros), which in an episode store is never data: the store is incomplete.
    MissingChunk {
        /// Array path inside the store.
        array: String,
        /// The chunk's grid indices.
        chunk: Vec<u64>,
        /// The elements it covers, e.g. `[128..256, 0..1024, 0..3]`.
        covers: String,
        /// The chunk's key (file path inside the store).
        key: String,
    },
    /// A declared size (array shape, chunk shape, chunk count, episode length, or the decoded
    /// size a chunk file claims) is beyond one of the reader's [`limits`](crate::limits).
    Limit {
        /// Array path inside the store (or attribute name).
        array: String,
        /// What is too large, in words (`frames T`, `decoded size of chunk [0, 0]`, ...).
        what: String,
        /// The declared value.
        value: u64,
        /// The limit.
        limit: u64,
        /// The limit's constant in [`limits`](crate::limits).
        constant: &'static str,
        /// How to fix it.
        help: String,
    },
    /// The zarr library failed on an array (unsupported codec, corrupt chunk, storage error).
    Zarr {
        /// Array or group path inside the store.
        array: String,
        /// The library's message.
        problem: String,
    },
    /// A [`StoreLayout`](crate::StoreLayout) given to the writer is unusable.
    InvalidLayout {
        /// The layout field.
        field: String,
        /// What is wrong.
        problem: String,
    },
    /// An [`Episode`](crate::Episode) given to the writer does not fit its layout.
    InvalidEpisode {
        /// Index the episode would have had in the store.
        episode: usize,
        /// The episode field.
        field: String,
        /// What is wrong.
        problem: String,
    },
    /// An episode, step or frame index beyond the store.
    OutOfRange {
        /// What was indexed (`episode`, `episode 3 step`, `frame`).
        what: String,
        /// The index asked for.
        index: usize,
        /// How many there are.
        len: usize,
    },
    /// Drawing or encoding a PNG failed.
    Render {
        /// The output file.
        path: PathBuf,
        /// What failed.
        problem: String,
    },
}

impl DataError {
    /// The store array (or, for attribute errors, `attribute NAME`) the error is about, if any.
    pub fn array(&self) -> Option<&str> {
        match self {
            DataError::MissingArray { array, .. }
            | DataError::WrongDtype { array, .. }
            | DataError::WrongShape { array, .. }
            | DataError::InvalidValue { array, .. }
            | DataError::MissingChunk { array, .. }
            | DataError::Limit { array, .. }
            | DataError::Zarr { array, .. } => Some(array),
            DataError::Attribute { name, .. } => Some(name),
            _ => None,
        }
    }

    pub(crate) fn invalid(
        array: impl Into<String>,
        problem: impl Into<String>,
        help: impl Into<String>,
    ) -> Self {
        DataError::InvalidValue {
            array: array.into(),
            problem: problem.into(),
            help: help.into(),
        }
    }

    pub(crate) fn zarr(array: impl Into<String>, err: impl fmt::Display) -> Self {
        DataError::Zarr {
            array: array.into(),
            problem: err.to_string(),
        }
    }

    pub(crate) fn attribute(
        name: impl Into<String>,
        problem: impl Into<String>,
        help: impl Into<String>,
    ) -> Self {
        DataError::Attribute {
            name: name.into(),
            problem: problem.into(),
            help: help.into(),
        }
    }

    pub(crate) fn episode(episode: usize, field: &str, problem: impl Into<String>) -> Self {
        DataError::InvalidEpisode {
            episode,
            field: field.to_string(),
            problem: problem.into(),
        }
    }

    pub(crate) fn layout(field: &str, problem: impl Into<String>) -> Self {
        DataError::InvalidLayout {
            field: field.to_string(),
            problem: problem.into(),
        }
    }
}

impl fmt::Display for DataError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DataError::Io {
                path,
                problem,
                help,
            } => write!(f, "{}: {problem}; help: {help}", path.display()),
            DataError::NotAStore { path, problem } => write!(
                f,
                "{}: not a zarr episode store: {problem}; help: pass the store's root directory \
                 (the one holding `zarr.json` for zarr v3 or `.zgroup` for zarr v2)",
                path.display()
            ),
            DataError::MissingArray { array, help } => {
                write!(f, "{array}: missing array; help: {help}")
            }
            DataError::WrongDtype {
                array,
                found,
                expected,
            } => write!(
                f,
                "{array}: data type is {found}, expected {expected}; help: convert the array, \
                 e.g. `numpy.asarray(x, dtype=...)` before writing it"
            ),
            DataError::WrongShape {
                array,
                found,
                expected,
            } => write!(
                f,
                "{array}: shape is {found:?}, expected {expected}; help: every data/ array is \
                 concatenated over episodes along axis 0 (T frames) and every meta/ array has \
                 one entry per episode (E)"
            ),
            DataError::InvalidValue {
                array,
                problem,
                help,
            } => write!(f, "{array}: {problem}; help: {help}"),
            DataError::Attribute {
                name,
                problem,
                help,
            } => write!(f, "root attribute `{name}`: {problem}; help: {help}"),
            DataError::TaskMismatch { store, table } => write!(
                f,
                "root attribute `task`: the store holds task `{store}`, not `{table}`; help: open \
                 it for task `{store}` or pass the store of task `{table}`"
            ),
            DataError::MissingEntity {
                entity,
                task,
                store_entities,
            } => write!(
                f,
                "root attribute `entities`: task `{task}` needs entity `{entity}`, which the store \
                 does not list (it has: {}); help: segment and label `{entity}` in the episodes, \
                 or fix the name in the store's `entities` if it is spelled differently",
                store_entities.join(", ")
            ),
            DataError::MissingChunk {
                array,
                chunk,
                covers,
                key,
            } => write!(
                f,
                "{array}: chunk {chunk:?} (elements {covers}) is missing: no `{key}` in the \
                 store, and reading it would give fill values (zeros) instead of data; help: the \
                 store is incomplete (an interrupted copy or write?), copy or write it again; \
                 zarr-python 3 leaves out chunks equal to the fill value unless told otherwise, \
                 so write with `zarr.config.set({{\"array.write_empty_chunks\": True}})`"
            ),
            DataError::Limit {
                array,
                what,
                value,
                limit,
                constant,
                help,
            } => write!(
                f,
                "{array}: {what} is {value}, above the reader's limit of {limit} \
                 (rafail_data::limits::{constant}); help: {help}"
            ),
            DataError::Zarr { array, problem } => write!(
                f,
                "{array}: cannot be read or written: {problem}; help: check that the store is \
                 complete and readable, and that it uses codecs this reader supports (blosc, \
                 zstd, gzip, crc32c, transpose, sharding, bytes)"
            ),
            DataError::InvalidLayout { field, problem } => {
                write!(f, "store layout: {field}: {problem}")
            }
            DataError::InvalidEpisode {
                episode,
                field,
                problem,
            } => write!(f, "episode {episode}: {field}: {problem}"),
            DataError::OutOfRange { what, index, len } => {
                write!(f, "{what} {index} is out of range: {len} available")
            }
            DataError::Render { path, problem } => {
                write!(f, "{}: cannot render the frame: {problem}", path.display())
            }
        }
    }
}

impl std::error::Error for DataError {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_start_with_the_array_and_end_with_help() {
        let err = DataError::invalid("data/point_entity", "value 7 at frame 3", "fix the labels");
        assert_eq!(err.array(), Some("data/point_entity"));
        assert_eq!(
            err.to_string(),
            "data/point_entity: value 7 at frame 3; help: fix the labels"
        );
        let err = DataError::WrongDtype {
            array: "data/state".into(),
            found: "float64".into(),
            expected: "float32".into(),
        };
        assert!(
            err.to_string()
                .starts_with("data/state: data type is float64, expected float32")
        );
        let err = DataError::MissingChunk {
            array: "data/state".into(),
            chunk: vec![1, 0],
            covers: "[128..256, 0..8]".into(),
            key: "data/state/c/1/0".into(),
        };
        assert_eq!(err.array(), Some("data/state"));
        assert!(
            err.to_string().starts_with(
                "data/state: chunk [1, 0] (elements [128..256, 0..8]) is missing: no \
                 `data/state/c/1/0` in the store"
            ),
            "{err}"
        );
        let err = DataError::Limit {
            array: "data/point_cloud".into(),
            what: "the number of frames T".into(),
            value: 7,
            limit: 5,
            constant: "MAX_FRAMES",
            help: "split the store".into(),
        };
        assert_eq!(err.array(), Some("data/point_cloud"));
        assert_eq!(
            err.to_string(),
            "data/point_cloud: the number of frames T is 7, above the reader's limit of 5 \
             (rafail_data::limits::MAX_FRAMES); help: split the store"
        );
        let err = DataError::attribute("fps", "is missing", "set it");
        assert_eq!(
            err.to_string(),
            "root attribute `fps`: is missing; help: set it"
        );
    }
}
