//! The zarr plumbing shared by the writer and the reader: array and group metadata for both
//! format versions, opening arrays with errors that name them, and dtype checks.
//!
//! Metadata is built as JSON and parsed into zarrs' typed metadata rather than through
//! `ArrayBuilder`, because the builder only makes v3 arrays and because writing the JSON out
//! keeps every byte of the metadata files under this crate's control (byte-determinism, and
//! the same codec settings Python `zarr` and DP3 tools read).

use std::path::Path;
use std::sync::Arc;

use serde_json::{Map, Value, json};
use zarrs::array::data_type::{BoolDataType, Float32DataType, Int64DataType, UInt8DataType};
use zarrs::array::{
    Array, ArrayCreateError, ArrayMetadata, ArrayMetadataOptions, ArrayMetadataV2, ArrayMetadataV3,
};
use zarrs::filesystem::FilesystemStore;
use zarrs::group::{Group, GroupCreateError, GroupMetadata};
use zarrs::metadata::v2::GroupMetadataV2;
use zarrs::metadata::v3::GroupMetadataV3;

use crate::error::DataError;
use crate::layout::ZarrFormat;

pub(crate) type Store = FilesystemStore;
pub(crate) type ZArray = Array<Store>;

/// The element types the format uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Dtype {
    F32,
    U8,
    I64,
    Bool,
}

impl Dtype {
    fn v2_name(self) -> &'static str {
        match self {
            Dtype::F32 => "<f4",
            Dtype::U8 => "|u1",
            Dtype::I64 => "<i8",
            Dtype::Bool => "|b1",
        }
    }

    pub(crate) fn v3_name(self) -> &'static str {
        match self {
            Dtype::F32 => "float32",
            Dtype::U8 => "uint8",
            Dtype::I64 => "int64",
            Dtype::Bool => "bool",
        }
    }

    fn of(array: &ZArray) -> Option<Dtype> {
        let data_type = array.data_type();
        if data_type.is::<Float32DataType>() {
            Some(Dtype::F32)
        } else if data_type.is::<UInt8DataType>() {
            Some(Dtype::U8)
        } else if data_type.is::<Int64DataType>() {
            Some(Dtype::I64)
        } else if data_type.is::<BoolDataType>() {
            Some(Dtype::Bool)
        } else {
            None
        }
    }
}

/// Everything needed to create one array.
#[derive(Debug)]
pub(crate) struct ArraySpec<'a> {
    pub name: &'static str,
    pub dtype: Dtype,
    pub shape: Vec<u64>,
    pub chunks: Vec<u64>,
    pub fill: Value,
    pub dimension_names: &'a [&'a str],
}

/// Compression levels: zstd 3 is zstd's own default, a good speed/size point for floats.
const ZSTD_LEVEL: i64 = 3;
const BLOSC_LEVEL: i64 = 3;

fn metadata_v2(spec: &ArraySpec<'_>) -> Value {
    // numcodecs Blosc as DP3/ManiFlow write it (zstd inside blosc, byte shuffle); zarrs derives
    // the shuffle typesize from the dtype, as numcodecs does.
    json!({
        "zarr_format": 2,
        "shape": spec.shape,
        "chunks": spec.chunks,
        "dtype": spec.dtype.v2_name(),
        "compressor": {
            "id": "blosc",
            "cname": "zstd",
            "clevel": BLOSC_LEVEL,
            "shuffle": 1,
            "blocksize": 0,
        },
        "fill_value": spec.fill,
        "order": "C",
        "filters": null,
        "dimension_separator": ".",
    })
}

fn metadata_v3(spec: &ArraySpec<'_>) -> Value {
    json!({
        "zarr_format": 3,
        "node_type": "array",
        "shape": spec.shape,
        "data_type": spec.dtype.v3_name(),
        "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": spec.chunks}},
        "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
        "fill_value": spec.fill,
        "codecs": [
            {"name": "bytes", "configuration": {"endian": "little"}},
            {"name": "zstd", "configuration": {"level": ZSTD_LEVEL, "checksum": false}},
        ],
        "attributes": {},
        "dimension_names": spec.dimension_names,
    })
}

/// Creates (in memory; nothing is written until `store_metadata`/`store_chunk`) an array.
pub(crate) fn new_array(
    store: &Arc<Store>,
    format: ZarrFormat,
    spec: &ArraySpec<'_>,
) -> Result<ZArray, DataError> {
    let metadata = match format {
        ZarrFormat::V2 => serde_json::from_value::<ArrayMetadataV2>(metadata_v2(spec))
            .map(ArrayMetadata::V2)
            .map_err(|err| DataError::zarr(spec.name, err))?,
        ZarrFormat::V3 => serde_json::from_value::<ArrayMetadataV3>(metadata_v3(spec))
            .map(ArrayMetadata::V3)
            .map_err(|err| DataError::zarr(spec.name, err))?,
    };
    let mut array = Array::new_with_metadata(store.clone(), &node_path(spec.name), metadata)
        .map_err(|err| DataError::zarr(spec.name, err))?;
    // No `_zarrs` attribute with the library version: the bytes on disk depend on the data only.
    array.set_metadata_options(ArrayMetadataOptions::default().with_include_zarrs_metadata(false));
    Ok(array)
}

/// Writes the metadata of a group (`/`, `/data`, `/meta`).
pub(crate) fn store_group(
    store: &Arc<Store>,
    format: ZarrFormat,
    path: &str,
    attributes: Map<String, Value>,
) -> Result<(), DataError> {
    let metadata = match format {
        ZarrFormat::V2 => GroupMetadata::V2(GroupMetadataV2::new().with_attributes(attributes)),
        ZarrFormat::V3 => GroupMetadata::V3(GroupMetadataV3::new().with_attributes(attributes)),
    };
    let group = Group::new_with_metadata(store.clone(), path, metadata)
        .map_err(|err| DataError::zarr(path, err))?;
    group
        .store_metadata()
        .map_err(|err| DataError::zarr(path, err))
}

/// Opens the filesystem store at `path`, which must be a directory.
pub(crate) fn open_store(path: &Path) -> Result<Arc<Store>, DataError> {
    if !path.is_dir() {
        return Err(DataError::Io {
            path: path.to_path_buf(),
            problem: if path.exists() {
                "is not a directory".to_string()
            } else {
                "does not exist".to_string()
            },
            help: "pass the directory of a zarr episode store".to_string(),
        });
    }
    FilesystemStore::new(path)
        .map(Arc::new)
        .map_err(|err| DataError::Io {
            path: path.to_path_buf(),
            problem: err.to_string(),
            help: "the store path must be valid UTF-8".to_string(),
        })
}

/// Opens the root group: its format version and attributes.
pub(crate) fn open_root(
    store: &Arc<Store>,
    path: &Path,
) -> Result<(ZarrFormat, Map<String, Value>), DataError> {
    match Group::open(store.clone(), "/") {
        Ok(group) => {
            let format = match group.metadata() {
                GroupMetadata::V2(_) => ZarrFormat::V2,
                GroupMetadata::V3(_) => ZarrFormat::V3,
            };
            Ok((format, group.attributes().clone()))
        }
        Err(GroupCreateError::MissingMetadata) => Err(DataError::NotAStore {
            path: path.to_path_buf(),
            problem: "no `zarr.json` or `.zgroup` at its root".to_string(),
        }),
        Err(err) => Err(DataError::NotAStore {
            path: path.to_path_buf(),
            problem: err.to_string(),
        }),
    }
}

/// Opens `name`; `None` when the store has no such array.
pub(crate) fn open_array(store: &Arc<Store>, name: &str) -> Result<Option<ZArray>, DataError> {
    match Array::open(store.clone(), &node_path(name)) {
        Ok(array) => Ok(Some(array)),
        Err(ArrayCreateError::MissingMetadata) => Ok(None),
        Err(err) => Err(DataError::zarr(name, err)),
    }
}

/// Checks that `array` has one of the `accepted` dtypes and returns which.
pub(crate) fn check_dtype(
    array: &ZArray,
    name: &str,
    accepted: &[Dtype],
) -> Result<Dtype, DataError> {
    match Dtype::of(array) {
        Some(dtype) if accepted.contains(&dtype) => Ok(dtype),
        _ => Err(DataError::WrongDtype {
            array: name.to_string(),
            found: array.data_type().to_string(),
            expected: accepted
                .iter()
                .map(|dtype| dtype.v3_name())
                .collect::<Vec<_>>()
                .join(" or "),
        }),
    }
}

fn node_path(name: &str) -> String {
    format!("/{name}")
}
