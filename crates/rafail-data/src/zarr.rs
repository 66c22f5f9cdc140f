//! The zarr plumbing shared by the writer and the reader: array and group metadata for both
//! format versions, opening arrays with errors that name them, dtype checks, and the chunk
//! checks that keep hostile stores from costing unbounded memory or reading as zeros: the chunk
//! grid against the [`limits`](crate::limits), every chunk stored, and the decoded size a chunk
//! file's own zstd or Blosc header claims bounded before zarrs allocates it.
//!
//! Metadata is built as JSON and parsed into zarrs' typed metadata rather than through
//! `ArrayBuilder`, because the builder only makes v3 arrays and because writing the JSON out
//! keeps every byte of the metadata files under this crate's control (byte-determinism, and
//! the same codec settings Python `zarr` and DP3 tools read).

use std::fmt;
use std::ops::Range;
use std::path::Path;
use std::sync::Arc;

use serde_json::{Map, Value, json};
use zarrs::array::data_type::{BoolDataType, Float32DataType, Int64DataType, UInt8DataType};
use zarrs::array::{
    Array, ArrayCreateError, ArrayMetadata, ArrayMetadataOptions, ArrayMetadataV2, ArrayMetadataV3,
    ArraySubset, CodecOptions, Element,
};
use zarrs::filesystem::FilesystemStore;
use zarrs::group::{Group, GroupCreateError, GroupMetadata};
use zarrs::metadata::v2::GroupMetadataV2;
use zarrs::metadata::v3::GroupMetadataV3;
use zarrs::storage::ReadableStorageTraits;

use crate::error::DataError;
use crate::layout::ZarrFormat;
use crate::limits::{MAX_CHUNK_BYTES, MAX_CHUNKS_PER_ARRAY};

/// Any zarr storage the format is read from or written to: a directory ([`FilesystemStore`])
/// or memory ([`zarrs::storage::store::MemoryStore`], `EpisodeStore::open_in_memory`).
pub(crate) type Store = dyn zarrs::storage::ReadableWritableListableStorageTraits;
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

    fn size(self) -> u64 {
        match self {
            Dtype::F32 => 4,
            Dtype::U8 | Dtype::Bool => 1,
            Dtype::I64 => 8,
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
/// zstd's content checksum (4 bytes per chunk) makes a flipped bit a read error instead of
/// silently different data; zstd verifies it whenever a frame has one, so stores written
/// without it (before issue 20, zarr-python's default) still read.
const ZSTD_CHECKSUM: bool = true;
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
            {"name": "zstd", "configuration": {"level": ZSTD_LEVEL, "checksum": ZSTD_CHECKSUM}},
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

/// Encodes and writes chunk `indices` of `array`, also when it equals the fill value: zarrs (like
/// zarr-python 3) leaves such chunks out by default, and the reader refuses missing chunks
/// (they are what an incomplete copy looks like).
pub(crate) fn store_chunk<T: Element>(
    array: &ZArray,
    name: &str,
    indices: &[u64],
    data: &[T],
) -> Result<(), DataError> {
    let options = CodecOptions::default().with_store_empty_chunks(true);
    array
        .store_chunk_opt(indices, data, &options)
        .map_err(|err| DataError::zarr(name, err))
}

/// Whether `array`'s fill value is `expected` (native-endian bytes of its data type).
pub(crate) fn fill_value_is(array: &ZArray, expected: &[u8]) -> bool {
    array.fill_value().as_ne_bytes() == expected
}

/// Whether `array`'s fill value is a NaN (of `float32`; any NaN payload).
pub(crate) fn fill_value_is_nan(array: &ZArray) -> bool {
    <[u8; 4]>::try_from(array.fill_value().as_ne_bytes())
        .is_ok_and(|b| f32::from_ne_bytes(b).is_nan())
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
        .map(|store| Arc::new(store) as Arc<Store>)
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

/// Checks the chunk grid of `array` (opened, dtype checked) before anything of it is read: at most
/// [`MAX_CHUNKS_PER_ARRAY`] chunks of at most [`MAX_CHUNK_BYTES`] each, every one stored unless
/// `may_miss` (the missing ones then read as the fill value). A file-system lookup per chunk, no
/// chunk read; stops at the first missing chunk, so an array declaring far more chunks than the
/// store holds costs one lookup per chunk it really has.
pub(crate) fn check_chunk_grid(
    array: &ZArray,
    name: &str,
    may_miss: bool,
) -> Result<(), DataError> {
    let grid = array.chunk_grid_shape().to_vec();
    let count = grid.iter().try_fold(1u64, |n, &d| n.checked_mul(d));
    if count.is_none_or(|count| count > MAX_CHUNKS_PER_ARRAY) {
        return Err(DataError::Limit {
            array: name.to_string(),
            what: format!("the number of chunks (chunk grid {grid:?})"),
            value: count.unwrap_or(u64::MAX),
            limit: MAX_CHUNKS_PER_ARRAY,
            constant: "MAX_CHUNKS_PER_ARRAY",
            help: "rechunk the array with larger chunks, e.g. 128 frames per chunk".to_string(),
        });
    }
    check_chunks(
        array,
        name,
        &ArraySubset::new_with_shape(grid),
        false,
        may_miss,
    )
}

/// Checks the chunks holding `subset` before zarrs decodes them: each is stored (a missing one
/// would read as fill values) and, for zstd and Blosc chunks, the decoded size its header
/// claims (which zarrs allocates up front) is at most [`MAX_CHUNK_BYTES`]. Reads each chunk file
/// once more than zarrs does; the second read comes from the page cache.
pub(crate) fn check_chunks_of(
    array: &ZArray,
    name: &str,
    subset: &[Range<u64>],
    may_miss: bool,
) -> Result<(), DataError> {
    match array.chunks_in_array_subset(&subset.to_vec()) {
        Ok(Some(chunks)) => check_chunks(array, name, &chunks, true, may_miss),
        // Unknown for irregular chunk grids: every chunk was looked up when the store opened.
        Ok(None) => Ok(()),
        Err(err) => Err(DataError::zarr(name, err)),
    }
}

fn check_chunks(
    array: &ZArray,
    name: &str,
    chunks: &ArraySubset,
    read_headers: bool,
    may_miss: bool,
) -> Result<(), DataError> {
    let element = Dtype::of(array).map_or(8, Dtype::size);
    let header = if read_headers {
        header_codec(array.metadata())
    } else {
        None
    };
    let storage = array.storage();
    for indices in &chunks.indices() {
        let indices: &[u64] = &indices;
        let shape = array
            .chunk_shape(indices)
            .map_err(|err| DataError::zarr(name, err))?;
        let bytes = shape
            .iter()
            .try_fold(element, |n, d| n.checked_mul(d.get()))
            .unwrap_or(u64::MAX);
        if bytes > MAX_CHUNK_BYTES {
            return Err(DataError::Limit {
                array: name.to_string(),
                what: format!(
                    "the decoded size in bytes of chunk {indices:?} (chunk shape {shape:?})"
                ),
                value: bytes,
                limit: MAX_CHUNK_BYTES,
                constant: "MAX_CHUNK_BYTES",
                help: "rechunk the array with smaller chunks, e.g. 128 frames per chunk"
                    .to_string(),
            });
        }
        let key = array.chunk_key(indices);
        // `Some(None)`: stored, not read (existence is a lookup); `Some(Some(bytes))`: read.
        let stored = match header {
            None => storage.size_key(&key).map(|size| size.map(|_| None)),
            Some(_) => storage.get(&key).map(|bytes| bytes.map(Some)),
        }
        .map_err(|err| DataError::zarr(name, err))?;
        match (stored, header) {
            (None, _) if may_miss => {}
            (None, _) => return Err(missing_chunk(array, name, indices, &key.to_string())),
            (Some(Some(encoded)), Some(codec)) => {
                check_declared_size(codec, &encoded).map_err(|problem| DataError::Zarr {
                    array: name.to_string(),
                    problem: format!("chunk {indices:?} (`{key}`): {problem}"),
                })?;
            }
            (Some(_), _) => {}
        }
    }
    Ok(())
}

/// The error of a failed read of `subset`, naming the chunk that does not decode (a damaged
/// file fails its zstd checksum, say): each chunk of the subset is decoded alone until one
/// fails. `err` as it is when none fails alone.
pub(crate) fn name_failing_chunk(
    array: &ZArray,
    name: &str,
    subset: &[Range<u64>],
    err: impl fmt::Display,
) -> DataError {
    let failing = match array.chunks_in_array_subset(&subset.to_vec()) {
        Ok(Some(chunks)) => chunks.indices().into_iter().find_map(|indices| {
            let indices: &[u64] = &indices;
            array
                .retrieve_chunk::<zarrs::array::ArrayBytes<'static>>(indices)
                .err()
                .map(|e| (indices.to_vec(), e))
        }),
        _ => None,
    };
    match failing {
        Some((indices, chunk_err)) => DataError::Zarr {
            array: name.to_string(),
            problem: format!(
                "chunk {indices:?} (`{}`) does not decode: {chunk_err} (a damaged file; copy \
                 or write the store again)",
                array.chunk_key(&indices)
            ),
        },
        None => DataError::zarr(name, err),
    }
}

fn missing_chunk(array: &ZArray, name: &str, indices: &[u64], key: &str) -> DataError {
    let covers = array.chunk_subset_bounded(indices).map_or_else(
        |_| "?".to_string(),
        |subset| {
            let ranges: Vec<String> = subset
                .to_ranges()
                .iter()
                .map(|r| format!("{}..{}", r.start, r.end))
                .collect();
            format!("[{}]", ranges.join(", "))
        },
    );
    DataError::MissingChunk {
        array: name.to_string(),
        chunk: indices.to_vec(),
        covers,
        key: key.to_string(),
    }
}

/// The compressors whose chunk headers declare the decoded size that zarrs allocates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum HeaderCodec {
    Zstd,
    Blosc,
}

/// The codec whose header a chunk file starts with, when the chain is a plain `bytes` codec
/// followed by zstd or Blosc alone (this crate's writer, zarr-python's defaults, DP3/ManiFlow).
/// Other chains (gzip, checksums after the compressor, sharding) are decoded by zarrs unchecked.
fn header_codec(metadata: &ArrayMetadata) -> Option<HeaderCodec> {
    let of_name = |name: &str| match name {
        "zstd" | "numcodecs.zstd" => Some(HeaderCodec::Zstd),
        "blosc" | "numcodecs.blosc" => Some(HeaderCodec::Blosc),
        _ => None,
    };
    match metadata {
        ArrayMetadata::V3(metadata) => {
            let after_bytes = metadata
                .codecs
                .iter()
                .position(|codec| codec.name() == "bytes")
                .map(|i| &metadata.codecs[i + 1..])?;
            match after_bytes {
                [codec] => of_name(codec.name()),
                _ => None,
            }
        }
        ArrayMetadata::V2(metadata) => {
            if metadata.filters.as_ref().is_some_and(|f| !f.is_empty()) {
                return None;
            }
            of_name(metadata.compressor.as_ref()?.id())
        }
    }
}

/// Checks that the decoded size `encoded`'s header declares is at most [`MAX_CHUNK_BYTES`];
/// the error says what is wrong with the chunk.
fn check_declared_size(codec: HeaderCodec, encoded: &[u8]) -> Result<(), String> {
    let declared = match codec {
        HeaderCodec::Zstd => zstd_decoded_bound(encoded)?,
        // Blosc 1 header: version, versionlz, flags, typesize, then nbytes (u32 LE).
        HeaderCodec::Blosc => match encoded.get(4..8) {
            Some(nbytes) => u64::from(u32::from_le_bytes([
                nbytes[0], nbytes[1], nbytes[2], nbytes[3],
            ])),
            None => return Err("is too short for a Blosc header (16 bytes)".to_string()),
        },
    };
    if declared > MAX_CHUNK_BYTES {
        return Err(format!(
            "its header declares {declared} decoded bytes, above the reader's limit of \
             {MAX_CHUNK_BYTES} (rafail_data::limits::MAX_CHUNK_BYTES): the chunk is corrupt or \
             was written with chunks too large; rewrite the store"
        ));
    }
    Ok(())
}

/// The most bytes zstd's decoder may allocate for `data`, computed as `ZSTD_decompressBound`
/// does (which zarrs uses as its output capacity): per frame the declared content size, or,
/// without one, its number of blocks times the largest block. Walks the frames' headers and
/// block headers only (RFC 8878); an error for data that is no zstd stream.
fn zstd_decoded_bound(data: &[u8]) -> Result<u64, String> {
    const MAGIC: u32 = 0xFD2F_B528;
    const BLOCK_SIZE_MAX: u64 = 128 << 10;
    let corrupt =
        |at: usize, what: &str| format!("is not a valid zstd stream ({what} at byte {at})");
    let u32_at = |at: usize| -> Option<u32> {
        data.get(at..at + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    };
    let mut bound = 0u64;
    let mut at = 0usize;
    while at < data.len() {
        let magic = u32_at(at).ok_or_else(|| corrupt(at, "truncated frame magic"))?;
        if magic & 0xFFFF_FFF0 == 0x184D_2A50 {
            // A skippable frame: its size, then that many bytes of user data.
            let size = u32_at(at + 4).ok_or_else(|| corrupt(at, "truncated skippable frame"))?;
            at = at
                .checked_add(8 + size as usize)
                .ok_or_else(|| corrupt(at, "oversized skippable frame"))?;
            continue;
        }
        if magic != MAGIC {
            return Err(corrupt(at, "no frame magic"));
        }
        let descriptor = *data
            .get(at + 4)
            .ok_or_else(|| corrupt(at, "truncated frame header"))?;
        let fcs_flag = descriptor >> 6;
        let single_segment = descriptor & 0x20 != 0;
        let checksum = descriptor & 0x04 != 0;
        let dictionary_bytes = [0usize, 1, 2, 4][usize::from(descriptor & 0x03)];
        let fcs_bytes = match fcs_flag {
            0 => usize::from(single_segment),
            1 => 2,
            2 => 4,
            _ => 8,
        };
        let mut cursor = at + 5;
        let mut window = 0u64;
        if !single_segment {
            let byte = *data
                .get(cursor)
                .ok_or_else(|| corrupt(cursor, "truncated window"))?;
            let base = 1u64 << (10 + (byte >> 3));
            window = base + (base / 8) * u64::from(byte & 0x07);
            cursor += 1;
        }
        cursor += dictionary_bytes;
        let content_size = if fcs_bytes == 0 {
            None
        } else {
            let field = data
                .get(cursor..cursor + fcs_bytes)
                .ok_or_else(|| corrupt(cursor, "truncated content size"))?;
            let mut value = [0u8; 8];
            value[..fcs_bytes].copy_from_slice(field);
            let value = u64::from_le_bytes(value);
            // The two-byte field stores the size minus 256.
            Some(if fcs_bytes == 2 { value + 256 } else { value })
        };
        cursor += fcs_bytes;
        if single_segment {
            window = content_size.unwrap_or(0);
        }
        let block_max = window.min(BLOCK_SIZE_MAX);
        let mut blocks = 0u64;
        loop {
            let header = data
                .get(cursor..cursor + 3)
                .ok_or_else(|| corrupt(cursor, "truncated block header"))?;
            let header =
                u32::from(header[0]) | u32::from(header[1]) << 8 | u32::from(header[2]) << 16;
            let last = header & 1 != 0;
            let size = (header >> 3) as usize;
            cursor += 3 + match (header >> 1) & 0x03 {
                0 | 2 => size, // raw or compressed: that many bytes follow
                1 => 1,        // RLE: one byte, repeated
                _ => return Err(corrupt(cursor, "reserved block type")),
            };
            blocks += 1;
            if last {
                break;
            }
        }
        if checksum {
            cursor += 4;
        }
        if cursor > data.len() {
            return Err(corrupt(data.len(), "truncated frame"));
        }
        let frame_bound = content_size.unwrap_or(blocks.saturating_mul(block_max));
        bound = bound.saturating_add(frame_bound);
        at = cursor;
    }
    Ok(bound)
}

fn node_path(name: &str) -> String {
    format!("/{name}")
}

#[cfg(test)]
mod tests {
    use super::*;

    const MAGIC: [u8; 4] = [0x28, 0xb5, 0x2f, 0xfd];

    /// A last raw block holding `data`.
    fn raw_block(data: &[u8], last: bool) -> Vec<u8> {
        let header = (data.len() as u32) << 3 | u32::from(last);
        let mut block = header.to_le_bytes()[..3].to_vec();
        block.extend_from_slice(data);
        block
    }

    #[test]
    fn zstd_bounds_are_the_declared_sizes_or_blocks_times_the_block_size() {
        // Single segment, 1-byte content size 5, checksum: bound 5.
        let mut frame = MAGIC.to_vec();
        frame.extend([0x24, 5]);
        frame.extend(raw_block(b"hello", true));
        frame.extend([0; 4]);
        assert_eq!(zstd_decoded_bound(&frame), Ok(5));
        // 2-byte content size: stored minus 256.
        let mut two = MAGIC.to_vec();
        two.extend([0x60, 0x10, 0x00]);
        two.extend(raw_block(b"", true));
        assert_eq!(zstd_decoded_bound(&two), Ok(256 + 16));
        // No content size, window 1 KiB (byte 0), two blocks: 2 x 1 KiB.
        let mut unknown = MAGIC.to_vec();
        unknown.extend([0x00, 0x00]);
        unknown.extend(raw_block(b"ab", false));
        unknown.extend(raw_block(b"c", true));
        assert_eq!(zstd_decoded_bound(&unknown), Ok(2 * 1024));
        // A skippable frame contributes nothing; frames add up.
        let mut both = vec![0x50, 0x2a, 0x4d, 0x18, 3, 0, 0, 0, 1, 2, 3];
        both.extend(&frame);
        both.extend(&unknown);
        assert_eq!(zstd_decoded_bound(&both), Ok(5 + 2048));
    }

    #[test]
    fn zstd_streams_that_end_early_or_are_not_zstd_are_errors() {
        let mut frame = MAGIC.to_vec();
        frame.extend([0x24, 5]);
        frame.extend(raw_block(b"hello", true));
        frame.extend([0; 4]);
        for cut in [3, 5, 6, 8, frame.len() - 1] {
            let err = zstd_decoded_bound(&frame[..cut]).expect_err("truncated");
            assert!(
                err.starts_with("is not a valid zstd stream"),
                "{cut}: {err}"
            );
        }
        assert!(zstd_decoded_bound(b"PK\x03\x04 zip").is_err());
        let mut reserved = MAGIC.to_vec();
        reserved.extend([0x20, 0, 0x07, 0, 0]); // block type 3
        assert!(zstd_decoded_bound(&reserved).is_err());
    }

    #[test]
    fn declared_sizes_above_the_chunk_limit_are_refused() {
        let mut huge = MAGIC.to_vec();
        huge.extend([0xe0]);
        huge.extend((MAX_CHUNK_BYTES + 1).to_le_bytes());
        huge.extend(raw_block(b"", true));
        let err = check_declared_size(HeaderCodec::Zstd, &huge).expect_err("huge");
        assert!(
            err.starts_with("its header declares 268435457 decoded bytes"),
            "{err}"
        );
        let mut blosc = [0u8; 16];
        blosc[4..8].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(check_declared_size(HeaderCodec::Blosc, &blosc).is_err());
        blosc[4..8].copy_from_slice(&1024u32.to_le_bytes());
        assert_eq!(check_declared_size(HeaderCodec::Blosc, &blosc), Ok(()));
        assert!(check_declared_size(HeaderCodec::Blosc, &blosc[..6]).is_err());
    }
}
