//! MCAP recordings of a node, which [Foxglove](https://foxglove.dev) opens as they are, and
//! which `rafail replay --mcap` plays back into a node.
//!
//! This module owns the recording format: the writer ([`Recorder`], synchronous, for
//! `rafail run` and tests), the node's tap that feeds it from its own thread ([`RecorderTap`]),
//! and the reader ([`read_recording`]) that turns a file back into owned frames, reports and
//! alarms.
//!
//! A recording is an [MCAP](https://mcap.dev) file with uncompressed chunks, message indexes
//! and a summary (so Foxglove seeks in it), every message JSON (`json` message encoding,
//! `jsonschema` schemas):
//!
//! | topic | schema | what it carries |
//! | --- | --- | --- |
//! | `/rafail/observation` | `rafail.Observation` | each accepted observation, everything a replay needs (below) |
//! | `/rafail/points/<entity>` | `foxglove.PointCloud` | the observation's points of one task entity, one topic per entity (points of unknown entities are on `/rafail/observation` only) |
//! | `/rafail/points/background` | `foxglove.PointCloud` | its background points (entity 255; `/rafail/points/_background` if an entity is named `background`) |
//! | `/rafail/ee` | `foxglove.PoseInFrame` | the end-effector pose (not written when it has a non-finite value) |
//! | `/rafail/report` | `rafail.TickReport` | each published tick report: [`TickRecord`] as JSON |
//! | `/rafail/alarm` | `rafail.Alarm` | each published alarm: [`AlarmRecord`] as JSON |
//!
//! and one metadata record, `rafail.task`, written first: `task` (name), `spec_hash` (16 hex
//! digits, as `rafail tasks` prints it), `rate_hz`, `period_ns`, `entities` and
//! `relationships` (JSON arrays of names, spec order: a report's `relationships[i]` is
//! relationship `i`), `theta_imp`, `recording_version` ([`RECORDING_VERSION`]).
//!
//! Points are in the robot base frame: every point cloud and pose has `frame_id` `base`, and a
//! `timestamp` of its log time. Log times are the caller's: a node's tap uses the wall clock
//! (nanoseconds since the Unix epoch), `rafail run` the observation stamps.
//!
//! `rafail.Observation` fields: `episode` (integer or null), `seq`, `stamp_ns`, `ee_position`
//! `[x, y, z]`, `ee_orientation` `[x, y, z, w]`, `gripper`, `progress` (number or null),
//! `importance` (spec order, or null), `point_count`, `points_xyz` (base64 of the points'
//! `x, y, z` as little-endian `f32`, 12 bytes a point) and `points_entity` (base64 of one byte a
//! point: the entity index, 255 for background). Points keep every bit (NaN and unknown
//! entities included: the node accepted them and the detector saw them).
//!
//! Numbers: every `f32` is written as the `f64` of the same value (e.g. `0.1f32` as
//! `0.10000000149011612`), which any JSON reader parses back to exactly that `f32` (the shortest
//! `f32` form, `0.1`, reads back exactly only through a correctly rounded `f32` parser, which
//! serde_json's default is not: it parses an `f64` and rounds again); a non-finite one is
//! written as the string `"NaN"`, `"Infinity"` or `"-Infinity"` (the protobuf JSON convention;
//! a NaN's payload is not kept). Integers are exact; JavaScript readers (Foxglove) show the
//! ones above 2^53 (wall-clock nanoseconds) rounded.
//!
//! Reading is for files from anywhere: at most [`MAX_RECORDING_BYTES`], records of at most
//! 16 MiB, reports and alarms of at most 1 MiB, chunks uncompressed (what [`Recorder`]
//! writes; this build has no zstd or lz4); every message of the three `rafail.*` topics must
//! parse, and the error names its topic and index. Other topics are ignored.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Read};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, OnceLock, PoisonError};
use std::thread::JoinHandle;
use std::time::{SystemTime, UNIX_EPOCH};

use base64::Engine;
use base64::engine::general_purpose::STANDARD as BASE64;
use mcap::records::{MessageHeader, Metadata, Record};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use rafail::TaskTable;
use rafail::runtime::limits::BACKGROUND_ENTITY;
use rafail::runtime::observation::{EePose, ObservedPoint};
use rafail::runtime::report::{
    Alarm, InputReport, RelationshipReport, Source, TickStatus, TickTiming,
};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::tap::{AlarmRecord, FrameTap, Tap, TickRecord};
use crate::wire::Faults;

/// Topic of the observations.
pub const OBSERVATION_TOPIC: &str = "/rafail/observation";
/// Topic of the tick reports.
pub const REPORT_TOPIC: &str = "/rafail/report";
/// Topic of the alarms.
pub const ALARM_TOPIC: &str = "/rafail/alarm";
/// Topic of the end-effector pose.
pub const EE_TOPIC: &str = "/rafail/ee";
/// Prefix of the point cloud topics (`/rafail/points/<entity>`).
pub const POINTS_TOPIC_PREFIX: &str = "/rafail/points/";
/// Name of the metadata record that says which task a recording is of.
pub const TASK_METADATA: &str = "rafail.task";
/// Version of the recording format (the `recording_version` metadata entry).
pub const RECORDING_VERSION: u32 = 1;
/// The largest recording [`read_recording`] reads.
pub const MAX_RECORDING_BYTES: u64 = 4 << 30;
/// The frame of every point and pose: the robot base.
pub const FRAME_ID: &str = "base";

/// The largest record (a chunk included) the reader buffers.
const MAX_RECORD_BYTES: usize = 16 << 20;
/// The largest report or alarm message the reader parses (they are parsed into a JSON tree).
const MAX_REPORT_BYTES: usize = 1 << 20;
/// Bytes read from the file at a time.
const READ_BLOCK: usize = 1 << 20;
/// Messages the tap's queue holds before it drops.
const TAP_QUEUE: usize = 256;

/// A recording that could not be written or read; the message says how to fix it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RecordError(pub String);

impl core::fmt::Display for RecordError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for RecordError {}

impl From<RecordError> for crate::replay::ReplayError {
    fn from(e: RecordError) -> Self {
        crate::replay::ReplayError(e.0)
    }
}

/// What a recording holds (from [`Recorder::finish`] or [`RecorderTap::finish`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RecordingSummary {
    /// Observations recorded (on `/rafail/observation`).
    pub frames: u64,
    /// Point clouds (one per entity and the background, per frame).
    pub point_clouds: u64,
    /// End-effector poses.
    pub poses: u64,
    /// Tick reports.
    pub ticks: u64,
    /// Alarms.
    pub alarms: u64,
    /// MCAP messages in all.
    pub messages: u64,
    /// Size of the file.
    pub bytes: u64,
    /// Frames, reports and alarms the tap dropped because its writer was behind (its queue
    /// full); 0 for a [`Recorder`].
    pub dropped: u64,
}

/// One recorded observation: the owned form of [`FrameTap`], with its log time.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordedFrame {
    /// Its episode.
    pub episode: Option<u32>,
    /// Its sequence number.
    pub seq: u64,
    /// Its capture stamp (the publisher's clock).
    pub stamp_ns: u64,
    /// The end-effector pose.
    pub ee_pose: EePose,
    /// The gripper opening.
    pub gripper: f32,
    /// The policy's progress, if it sent one.
    pub progress: Option<f32>,
    /// The policy's importances (spec order), if it sent them.
    pub importance: Option<Vec<f32>>,
    /// The points (entity index, or 255 for background).
    pub points: Vec<ObservedPoint>,
    /// When it was recorded (the MCAP log time).
    pub log_time_ns: u64,
}

impl RecordedFrame {
    /// The owned copy of `frame`, recorded at `log_time_ns`.
    pub fn of(frame: &FrameTap<'_>, log_time_ns: u64) -> RecordedFrame {
        RecordedFrame {
            episode: frame.episode,
            seq: frame.seq,
            stamp_ns: frame.stamp_ns,
            ee_pose: frame.ee_pose,
            gripper: frame.gripper,
            progress: frame.progress,
            importance: frame.importance.map(<[f32]>::to_vec),
            points: frame.points.to_vec(),
            log_time_ns,
        }
    }

    /// The frame as a tap sees it.
    pub fn as_tap(&self) -> FrameTap<'_> {
        FrameTap {
            episode: self.episode,
            seq: self.seq,
            stamp_ns: self.stamp_ns,
            ee_pose: self.ee_pose,
            gripper: self.gripper,
            progress: self.progress,
            importance: self.importance.as_deref(),
            points: &self.points,
        }
    }
}

/// A recording read back ([`read_recording`]): the messages of the `rafail.*` topics in file
/// order.
#[derive(Clone, Debug, PartialEq)]
pub struct Recording {
    /// The task's name.
    pub task: String,
    /// The task's spec hash.
    pub spec_hash: u64,
    /// The task's entity names, spec order.
    pub entities: Vec<String>,
    /// The task's relationship names, spec order.
    pub relationships: Vec<String>,
    /// The observations.
    pub frames: Vec<RecordedFrame>,
    /// The tick reports.
    pub ticks: Vec<TickRecord>,
    /// The alarms.
    pub alarms: Vec<AlarmRecord>,
}

// ---------------------------------------------------------------------------------------------
// Numbers.

/// An `f32` in JSON: the `f64` of the same value (read back exactly by any parser whose error
/// is below half an `f32` ulp), or `"NaN"`, `"Infinity"`, `"-Infinity"`.
#[derive(Clone, Copy, Debug, PartialEq)]
struct JsonF32(f32);

fn non_finite_name(v: f64) -> &'static str {
    if v.is_nan() {
        "NaN"
    } else if v > 0.0 {
        "Infinity"
    } else {
        "-Infinity"
    }
}

fn non_finite_value(name: &str) -> Option<f64> {
    match name {
        "NaN" => Some(f64::NAN),
        "Infinity" => Some(f64::INFINITY),
        "-Infinity" => Some(f64::NEG_INFINITY),
        _ => None,
    }
}

impl Serialize for JsonF32 {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let v = f64::from(self.0);
        if v.is_finite() {
            s.serialize_f64(v)
        } else {
            s.serialize_str(non_finite_name(v))
        }
    }
}

impl<'de> Deserialize<'de> for JsonF32 {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = JsonF32;
            fn expecting(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str("a number, or \"NaN\", \"Infinity\" or \"-Infinity\"")
            }
            fn visit_f64<E>(self, v: f64) -> Result<JsonF32, E> {
                Ok(JsonF32(v as f32))
            }
            fn visit_u64<E>(self, v: u64) -> Result<JsonF32, E> {
                Ok(JsonF32(v as f32))
            }
            fn visit_i64<E>(self, v: i64) -> Result<JsonF32, E> {
                Ok(JsonF32(v as f32))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<JsonF32, E> {
                non_finite_value(v)
                    .map(|v| JsonF32(v as f32))
                    .ok_or_else(|| E::invalid_value(serde::de::Unexpected::Str(v), &self))
            }
        }
        d.deserialize_any(Visitor)
    }
}

/// Serde adapters that write every float of a foreign type (reports, alarms) as [`JsonF32`]
/// does, and read them back.
mod lenient {
    use serde::de::value::{MapAccessDeserializer, MapDeserializer, SeqDeserializer};
    use serde::de::{self, IntoDeserializer, Visitor};
    use serde::ser::{self, Serialize, Serializer};
    use serde_json::Value;

    use super::{non_finite_name, non_finite_value};

    /// A serializer that writes floats as `f64` and non-finite ones as strings.
    pub(super) struct Wide<S>(pub S);

    struct W<'a, T: ?Sized>(&'a T);

    impl<T: Serialize + ?Sized> Serialize for W<'_, T> {
        fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            self.0.serialize(Wide(s))
        }
    }

    macro_rules! forward {
        ($($name:ident($ty:ty)),* $(,)?) => {
            $(fn $name(self, v: $ty) -> Result<S::Ok, S::Error> {
                self.0.$name(v)
            })*
        };
    }

    impl<S: Serializer> Serializer for Wide<S> {
        type Ok = S::Ok;
        type Error = S::Error;
        type SerializeSeq = Wide<S::SerializeSeq>;
        type SerializeTuple = Wide<S::SerializeTuple>;
        type SerializeTupleStruct = Wide<S::SerializeTupleStruct>;
        type SerializeTupleVariant = Wide<S::SerializeTupleVariant>;
        type SerializeMap = Wide<S::SerializeMap>;
        type SerializeStruct = Wide<S::SerializeStruct>;
        type SerializeStructVariant = Wide<S::SerializeStructVariant>;

        forward!(
            serialize_bool(bool),
            serialize_i8(i8),
            serialize_i16(i16),
            serialize_i32(i32),
            serialize_i64(i64),
            serialize_i128(i128),
            serialize_u8(u8),
            serialize_u16(u16),
            serialize_u32(u32),
            serialize_u64(u64),
            serialize_u128(u128),
            serialize_char(char),
            serialize_str(&str),
            serialize_bytes(&[u8]),
            serialize_unit_struct(&'static str),
        );

        fn serialize_f32(self, v: f32) -> Result<S::Ok, S::Error> {
            self.serialize_f64(f64::from(v))
        }

        fn serialize_f64(self, v: f64) -> Result<S::Ok, S::Error> {
            if v.is_finite() {
                self.0.serialize_f64(v)
            } else {
                self.0.serialize_str(non_finite_name(v))
            }
        }

        fn serialize_none(self) -> Result<S::Ok, S::Error> {
            self.0.serialize_none()
        }

        fn serialize_some<T: Serialize + ?Sized>(self, v: &T) -> Result<S::Ok, S::Error> {
            self.0.serialize_some(&W(v))
        }

        fn serialize_unit(self) -> Result<S::Ok, S::Error> {
            self.0.serialize_unit()
        }

        fn serialize_unit_variant(
            self,
            name: &'static str,
            index: u32,
            variant: &'static str,
        ) -> Result<S::Ok, S::Error> {
            self.0.serialize_unit_variant(name, index, variant)
        }

        fn serialize_newtype_struct<T: Serialize + ?Sized>(
            self,
            name: &'static str,
            v: &T,
        ) -> Result<S::Ok, S::Error> {
            self.0.serialize_newtype_struct(name, &W(v))
        }

        fn serialize_newtype_variant<T: Serialize + ?Sized>(
            self,
            name: &'static str,
            index: u32,
            variant: &'static str,
            v: &T,
        ) -> Result<S::Ok, S::Error> {
            self.0
                .serialize_newtype_variant(name, index, variant, &W(v))
        }

        fn serialize_seq(self, len: Option<usize>) -> Result<Self::SerializeSeq, S::Error> {
            self.0.serialize_seq(len).map(Wide)
        }

        fn serialize_tuple(self, len: usize) -> Result<Self::SerializeTuple, S::Error> {
            self.0.serialize_tuple(len).map(Wide)
        }

        fn serialize_tuple_struct(
            self,
            name: &'static str,
            len: usize,
        ) -> Result<Self::SerializeTupleStruct, S::Error> {
            self.0.serialize_tuple_struct(name, len).map(Wide)
        }

        fn serialize_tuple_variant(
            self,
            name: &'static str,
            index: u32,
            variant: &'static str,
            len: usize,
        ) -> Result<Self::SerializeTupleVariant, S::Error> {
            self.0
                .serialize_tuple_variant(name, index, variant, len)
                .map(Wide)
        }

        fn serialize_map(self, len: Option<usize>) -> Result<Self::SerializeMap, S::Error> {
            self.0.serialize_map(len).map(Wide)
        }

        fn serialize_struct(
            self,
            name: &'static str,
            len: usize,
        ) -> Result<Self::SerializeStruct, S::Error> {
            self.0.serialize_struct(name, len).map(Wide)
        }

        fn serialize_struct_variant(
            self,
            name: &'static str,
            index: u32,
            variant: &'static str,
            len: usize,
        ) -> Result<Self::SerializeStructVariant, S::Error> {
            self.0
                .serialize_struct_variant(name, index, variant, len)
                .map(Wide)
        }

        fn is_human_readable(&self) -> bool {
            self.0.is_human_readable()
        }
    }

    macro_rules! compound {
        ($trait:ident, $method:ident) => {
            impl<S: ser::$trait> ser::$trait for Wide<S> {
                type Ok = S::Ok;
                type Error = S::Error;
                fn $method<T: Serialize + ?Sized>(&mut self, v: &T) -> Result<(), S::Error> {
                    self.0.$method(&W(v))
                }
                fn end(self) -> Result<S::Ok, S::Error> {
                    self.0.end()
                }
            }
        };
    }
    compound!(SerializeSeq, serialize_element);
    compound!(SerializeTuple, serialize_element);
    compound!(SerializeTupleStruct, serialize_field);
    compound!(SerializeTupleVariant, serialize_field);

    impl<S: ser::SerializeMap> ser::SerializeMap for Wide<S> {
        type Ok = S::Ok;
        type Error = S::Error;
        fn serialize_key<T: Serialize + ?Sized>(&mut self, k: &T) -> Result<(), S::Error> {
            self.0.serialize_key(&W(k))
        }
        fn serialize_value<T: Serialize + ?Sized>(&mut self, v: &T) -> Result<(), S::Error> {
            self.0.serialize_value(&W(v))
        }
        fn end(self) -> Result<S::Ok, S::Error> {
            self.0.end()
        }
    }

    macro_rules! compound_struct {
        ($trait:ident) => {
            impl<S: ser::$trait> ser::$trait for Wide<S> {
                type Ok = S::Ok;
                type Error = S::Error;
                fn serialize_field<T: Serialize + ?Sized>(
                    &mut self,
                    key: &'static str,
                    v: &T,
                ) -> Result<(), S::Error> {
                    self.0.serialize_field(key, &W(v))
                }
                fn end(self) -> Result<S::Ok, S::Error> {
                    self.0.end()
                }
            }
        };
    }
    compound_struct!(SerializeStruct);
    compound_struct!(SerializeStructVariant);

    /// A deserializer of a JSON tree that reads `"NaN"`, `"Infinity"`, `"-Infinity"` as floats.
    #[derive(Clone, Copy)]
    pub(super) struct Lenient<'a>(pub &'a Value);

    type Error = serde_json::Error;

    impl<'de> IntoDeserializer<'de, Error> for Lenient<'_> {
        type Deserializer = Self;
        fn into_deserializer(self) -> Self {
            self
        }
    }

    impl<'de> de::Deserializer<'de> for Lenient<'_> {
        type Error = Error;

        fn deserialize_any<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
            match self.0 {
                Value::Null => visitor.visit_unit(),
                Value::Bool(b) => visitor.visit_bool(*b),
                Value::Number(n) => {
                    if let Some(u) = n.as_u64() {
                        visitor.visit_u64(u)
                    } else if let Some(i) = n.as_i64() {
                        visitor.visit_i64(i)
                    } else {
                        visitor.visit_f64(n.as_f64().unwrap_or(f64::NAN))
                    }
                }
                Value::String(s) => visitor.visit_str(s),
                Value::Array(items) => {
                    let mut seq = SeqDeserializer::new(items.iter().map(Lenient));
                    let value = visitor.visit_seq(&mut seq)?;
                    seq.end()?;
                    Ok(value)
                }
                Value::Object(map) => {
                    let mut entries =
                        MapDeserializer::new(map.iter().map(|(k, v)| (k.as_str(), Lenient(v))));
                    let value = visitor.visit_map(&mut entries)?;
                    entries.end()?;
                    Ok(value)
                }
            }
        }

        fn deserialize_f32<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
            self.deserialize_f64(visitor)
        }

        fn deserialize_f64<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
            match self.0 {
                Value::String(s) => match non_finite_value(s) {
                    Some(v) => visitor.visit_f64(v),
                    None => visitor.visit_str(s),
                },
                Value::Number(n) => visitor.visit_f64(n.as_f64().unwrap_or(f64::NAN)),
                _ => self.deserialize_any(visitor),
            }
        }

        fn deserialize_option<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Error> {
            match self.0 {
                Value::Null => visitor.visit_none(),
                _ => visitor.visit_some(self),
            }
        }

        fn deserialize_newtype_struct<V: Visitor<'de>>(
            self,
            _name: &'static str,
            visitor: V,
        ) -> Result<V::Value, Error> {
            visitor.visit_newtype_struct(self)
        }

        fn deserialize_enum<V: Visitor<'de>>(
            self,
            _name: &'static str,
            _variants: &'static [&'static str],
            visitor: V,
        ) -> Result<V::Value, Error> {
            match self.0 {
                Value::String(s) => {
                    visitor.visit_enum(IntoDeserializer::<Error>::into_deserializer(s.as_str()))
                }
                Value::Object(map) if map.len() == 1 => {
                    visitor.visit_enum(MapAccessDeserializer::new(MapDeserializer::new(
                        map.iter().map(|(k, v)| (k.as_str(), Lenient(v))),
                    )))
                }
                _ => Err(de::Error::invalid_type(
                    de::Unexpected::Other("not an enum"),
                    &"a variant name or a one-entry object",
                )),
            }
        }

        serde::forward_to_deserialize_any! {
            bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 char str string bytes byte_buf unit
            unit_struct seq tuple tuple_struct map struct identifier ignored_any
        }
    }
}

/// `value` as JSON, floats as [`JsonF32`] writes them.
fn to_json<T: Serialize>(value: &T) -> Result<Vec<u8>, serde_json::Error> {
    let mut out = Vec::new();
    value.serialize(lenient::Wide(&mut serde_json::Serializer::new(&mut out)))?;
    Ok(out)
}

/// `value` as a JSON tree, floats as [`JsonF32`] writes them.
fn to_tree<T: Serialize>(value: &T) -> Result<Value, serde_json::Error> {
    value.serialize(lenient::Wide(serde_json::value::Serializer))
}

/// A value [`to_json`] wrote.
fn from_json<T: for<'de> Deserialize<'de>>(data: &[u8]) -> Result<T, serde_json::Error> {
    let tree: Value = serde_json::from_slice(data)?;
    T::deserialize(lenient::Lenient(&tree))
}

// ---------------------------------------------------------------------------------------------
// Messages.

/// `rafail.Observation`.
#[derive(Debug, Serialize, Deserialize)]
struct ObservationJson {
    episode: Option<u32>,
    seq: u64,
    stamp_ns: u64,
    ee_position: [JsonF32; 3],
    ee_orientation: [JsonF32; 4],
    gripper: JsonF32,
    progress: Option<JsonF32>,
    importance: Option<Vec<JsonF32>>,
    point_count: u64,
    points_xyz: String,
    points_entity: String,
}

fn wrap<const K: usize>(values: [f32; K]) -> [JsonF32; K] {
    values.map(JsonF32)
}

fn unwrap<const K: usize>(values: [JsonF32; K]) -> [f32; K] {
    values.map(|v| v.0)
}

impl ObservationJson {
    fn of(frame: &FrameTap<'_>, xyz: &mut Vec<u8>, entity: &mut Vec<u8>) -> ObservationJson {
        xyz.clear();
        entity.clear();
        for p in frame.points {
            for c in p.xyz {
                xyz.extend_from_slice(&c.to_le_bytes());
            }
            entity.push(p.entity);
        }
        ObservationJson {
            episode: frame.episode,
            seq: frame.seq,
            stamp_ns: frame.stamp_ns,
            ee_position: wrap(frame.ee_pose.position),
            ee_orientation: wrap(frame.ee_pose.orientation),
            gripper: JsonF32(frame.gripper),
            progress: frame.progress.map(JsonF32),
            importance: frame
                .importance
                .map(|row| row.iter().copied().map(JsonF32).collect()),
            point_count: frame.points.len() as u64,
            points_xyz: BASE64.encode(xyz),
            points_entity: BASE64.encode(entity),
        }
    }

    /// The frame, or what is wrong with it.
    fn into_frame(self, log_time_ns: u64) -> Result<RecordedFrame, String> {
        let xyz = BASE64
            .decode(&self.points_xyz)
            .map_err(|e| format!("points_xyz is not base64: {e}"))?;
        let entity = BASE64
            .decode(&self.points_entity)
            .map_err(|e| format!("points_entity is not base64: {e}"))?;
        let count = usize::try_from(self.point_count).unwrap_or(usize::MAX);
        if xyz.len() != count.saturating_mul(12) || entity.len() != count {
            return Err(format!(
                "point_count {} does not match points_xyz ({} bytes, 12 a point) and points_entity ({} bytes, 1 a point)",
                self.point_count,
                xyz.len(),
                entity.len()
            ));
        }
        let f = |b: &[u8]| f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        let points = xyz
            .chunks_exact(12)
            .zip(&entity)
            .map(|(c, &entity)| ObservedPoint {
                xyz: [f(&c[0..4]), f(&c[4..8]), f(&c[8..12])],
                entity,
            })
            .collect();
        Ok(RecordedFrame {
            episode: self.episode,
            seq: self.seq,
            stamp_ns: self.stamp_ns,
            ee_pose: EePose {
                position: unwrap(self.ee_position),
                orientation: unwrap(self.ee_orientation),
            },
            gripper: self.gripper.0,
            progress: self.progress.map(|p| p.0),
            importance: self
                .importance
                .map(|row| row.into_iter().map(|v| v.0).collect()),
            points,
            log_time_ns,
        })
    }
}

/// `{sec, nsec}` of a log time.
fn time_json(ns: u64) -> Value {
    json!({ "sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000 })
}

/// `foxglove.PointCloud` of packed `x, y, z` `f32` points.
fn point_cloud_json(log_time_ns: u64, packed: &[u8]) -> Value {
    json!({
        "timestamp": time_json(log_time_ns),
        "frame_id": FRAME_ID,
        "pose": {
            "position": { "x": 0.0, "y": 0.0, "z": 0.0 },
            "orientation": { "x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0 },
        },
        "point_stride": 12,
        "fields": [
            { "name": "x", "offset": 0, "type": FLOAT32 },
            { "name": "y", "offset": 4, "type": FLOAT32 },
            { "name": "z", "offset": 8, "type": FLOAT32 },
        ],
        "data": BASE64.encode(packed),
    })
}

/// `foxglove.NumericType` `FLOAT32`.
const FLOAT32: u32 = 7;

// ---------------------------------------------------------------------------------------------
// Schemas.

fn vector3_schema(description: &str) -> Value {
    json!({
        "type": "object",
        "description": description,
        "properties": {
            "x": { "type": "number" },
            "y": { "type": "number" },
            "z": { "type": "number" },
        },
    })
}

fn pose_schema(description: &str) -> Value {
    json!({
        "type": "object",
        "description": description,
        "properties": {
            "position": vector3_schema("position in metres"),
            "orientation": {
                "type": "object",
                "description": "unit quaternion",
                "properties": {
                    "x": { "type": "number" },
                    "y": { "type": "number" },
                    "z": { "type": "number" },
                    "w": { "type": "number" },
                },
            },
        },
    })
}

fn time_schema() -> Value {
    json!({
        "type": "object",
        "title": "time",
        "description": "the message's log time",
        "properties": {
            "sec": { "type": "integer", "minimum": 0 },
            "nsec": { "type": "integer", "minimum": 0, "maximum": 999_999_999 },
        },
    })
}

/// The `foxglove.PointCloud` schema (its documented fields).
fn point_cloud_schema() -> Value {
    json!({
        "title": "foxglove.PointCloud",
        "description": "Points of one entity (or the background), in the robot base frame",
        "type": "object",
        "properties": {
            "timestamp": time_schema(),
            "frame_id": { "type": "string", "description": "frame of reference" },
            "pose": pose_schema("origin of the cloud in its frame"),
            "point_stride": { "type": "integer", "minimum": 0, "description": "bytes a point" },
            "fields": {
                "type": "array",
                "description": "fields of a point in data",
                "items": {
                    "title": "foxglove.PackedElementField",
                    "type": "object",
                    "properties": {
                        "name": { "type": "string" },
                        "offset": { "type": "integer", "minimum": 0 },
                        "type": {
                            "title": "foxglove.NumericType",
                            "description": "0 unknown, 1 uint8, 2 int8, 3 uint16, 4 int16, 5 uint32, 6 int32, 7 float32, 8 float64",
                            "type": "integer",
                        },
                    },
                },
            },
            "data": {
                "type": "string",
                "contentEncoding": "base64",
                "description": "the points, packed as fields says (little-endian)",
            },
        },
    })
}

/// The `foxglove.PoseInFrame` schema.
fn pose_in_frame_schema() -> Value {
    json!({
        "title": "foxglove.PoseInFrame",
        "description": "The end effector's pose in the robot base frame",
        "type": "object",
        "properties": {
            "timestamp": time_schema(),
            "frame_id": { "type": "string" },
            "pose": pose_schema("the end effector's pose"),
        },
    })
}

fn observation_schema(task: &TaskTable) -> Value {
    let number = |description: &str| json!({ "type": "number", "description": description });
    let array = |n: usize, description: &str| json!({ "type": "array", "minItems": n, "maxItems": n, "items": { "type": "number" }, "description": description });
    let entities: Vec<String> = task
        .entities
        .iter()
        .enumerate()
        .map(|(i, e)| format!("{i} {}", e.name))
        .collect();
    json!({
        "title": "rafail.Observation",
        "description": format!(
            "An observation the node accepted (task {}). Floats are f64 numbers of f32 values; non-finite ones the strings NaN, Infinity, -Infinity.",
            task.name
        ),
        "type": "object",
        "properties": {
            "episode": { "type": "integer", "description": "the episode (null: none started)" },
            "seq": { "type": "integer", "description": "the policy's sequence number" },
            "stamp_ns": { "type": "integer", "description": "capture stamp, the policy's clock" },
            "ee_position": array(3, "end effector x, y, z in metres, base frame"),
            "ee_orientation": array(4, "end effector quaternion x, y, z, w"),
            "gripper": number("gripper opening, 0 open to 1 closed"),
            "progress": number("the policy's progress (null: none sent)"),
            "importance": {
                "type": "array",
                "items": { "type": "number" },
                "description": format!(
                    "the policy's importances, spec order: {} (null: none sent)",
                    relationship_names(task).join(", ")
                ),
            },
            "point_count": { "type": "integer", "description": "points in the observation" },
            "points_xyz": {
                "type": "string",
                "contentEncoding": "base64",
                "description": "x, y, z of each point, little-endian f32, 12 bytes a point",
            },
            "points_entity": {
                "type": "string",
                "contentEncoding": "base64",
                "description": format!(
                    "entity index of each point, 1 byte: {}; 255 background",
                    entities.join(", ")
                ),
            },
        },
    })
}

/// The JSON schema of a sample value (every option `Some`): objects, arrays of the first
/// item, integers, numbers, strings, booleans; the top-level fields named in `nullable` say
/// in their description that they may be null.
fn schema_of(value: &Value, nullable: &[&str]) -> Value {
    match value {
        Value::Null => json!({ "type": "null" }),
        Value::Bool(_) => json!({ "type": "boolean" }),
        Value::Number(n) if n.is_f64() => json!({ "type": "number" }),
        Value::Number(_) => json!({ "type": "integer" }),
        Value::String(_) => json!({ "type": "string" }),
        Value::Array(items) => json!({
            "type": "array",
            "items": items.first().map_or(json!({ "type": "number" }), |v| schema_of(v, &[])),
        }),
        Value::Object(map) => {
            let properties: serde_json::Map<String, Value> = map
                .iter()
                .map(|(k, v)| {
                    let mut schema = schema_of(v, &[]);
                    if nullable.contains(&k.as_str())
                        && let Value::Object(s) = &mut schema
                    {
                        s.insert("description".into(), json!("null when absent"));
                    }
                    (k.clone(), schema)
                })
                .collect();
            json!({ "type": "object", "properties": properties })
        }
    }
}

fn relationship_names(task: &TaskTable) -> Vec<&'static str> {
    task.relationships.iter().map(|r| r.name).collect()
}

fn sample_alarm() -> Alarm {
    Alarm {
        tick: 1,
        seq: 1,
        relationship: 0,
        ratio: 0.5,
    }
}

fn report_schema(task: &TaskTable) -> Result<Value, serde_json::Error> {
    let sample = TickRecord {
        episode: Some(0),
        tick: 0,
        seq: 0,
        status: TickStatus::Evaluated,
        progress: 0.5,
        progress_source: Source::Policy,
        importance_source: Source::Policy,
        relationships: vec![
            RelationshipReport {
                score: 0.5,
                threshold: 0.5,
                importance: 0.5,
                ratio: 0.5,
                ..RelationshipReport::default()
            };
            task.relationships.len().max(1)
        ],
        fired: Some(0),
        alarm: Some(sample_alarm()),
        input: InputReport::default(),
        timing: TickTiming::default(),
        faults: Faults::default(),
    };
    let mut schema = schema_of(&to_tree(&sample)?, &["episode", "fired", "alarm"]);
    if let Value::Object(s) = &mut schema {
        s.insert("title".into(), json!("rafail.TickReport"));
        s.insert(
            "description".into(),
            json!(format!(
                "A tick report of task {} with the node's fault counters. relationships[i] is relationship i: {}. status: NoModel, Evaluated, Stale, InferenceFailed; sources: None, Policy, Estimator, Mixed. Floats are f64 numbers of f32 values; non-finite ones the strings NaN, Infinity, -Infinity.",
                task.name,
                relationship_names(task)
                    .iter()
                    .enumerate()
                    .map(|(i, n)| format!("{i} {n}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )),
        );
    }
    Ok(schema)
}

fn alarm_schema(task: &TaskTable) -> Result<Value, serde_json::Error> {
    let sample = AlarmRecord {
        episode: Some(0),
        alarm: sample_alarm(),
        stamp_ns: 0,
        relationship: String::new(),
    };
    let mut schema = schema_of(&to_tree(&sample)?, &["episode"]);
    if let Value::Object(s) = &mut schema {
        s.insert("title".into(), json!("rafail.Alarm"));
        s.insert(
            "description".into(),
            json!(format!(
                "The episode's alarm (task {}): alarm.relationship indexes {}; stamp_ns is the capture stamp of the observation that fired.",
                task.name,
                relationship_names(task).join(", ")
            )),
        );
    }
    Ok(schema)
}

// ---------------------------------------------------------------------------------------------
// The writer.

/// One channel the recorder writes.
#[derive(Clone, Copy, Debug)]
struct Out {
    id: u16,
    sequence: u32,
}

/// Writes a recording ([module docs](self)). Synchronous, on a `BufWriter<File>`; the first
/// write error is kept, every later message skipped, and [`Recorder::finish`] returns it.
pub struct Recorder {
    writer: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    task: &'static TaskTable,
    observation: Out,
    report: Out,
    alarm: Out,
    ee: Out,
    /// Per entity, then the background.
    points: Vec<Out>,
    summary: RecordingSummary,
    failed: Option<RecordError>,
    xyz: Vec<u8>,
    entity: Vec<u8>,
    /// Packed points per entity, then the background.
    buckets: Vec<Vec<u8>>,
}

impl core::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Recorder")
            .field("path", &self.path)
            .field("task", &self.task.name)
            .field("summary", &self.summary)
            .field("failed", &self.failed)
            .finish_non_exhaustive()
    }
}

fn create_file(path: &Path) -> Result<File, RecordError> {
    File::create(path).map_err(|e| {
        RecordError(format!(
            "{}: cannot create the recording: {e} — is its folder there and writable?",
            path.display()
        ))
    })
}

/// The background's topic: `background`, unless an entity has that name.
fn background_topic(task: &TaskTable) -> String {
    if task.entities.iter().any(|e| e.name == "background") {
        format!("{POINTS_TOPIC_PREFIX}_background")
    } else {
        format!("{POINTS_TOPIC_PREFIX}background")
    }
}

impl Recorder {
    /// Creates (or truncates) the recording at `path` for `task` and writes its header,
    /// schemas, channels and `rafail.task` metadata.
    pub fn create(path: &Path, task: &'static TaskTable) -> Result<Recorder, RecordError> {
        Recorder::from_file(path, create_file(path)?, task)
    }

    fn from_file(
        path: &Path,
        file: File,
        task: &'static TaskTable,
    ) -> Result<Recorder, RecordError> {
        let fail = |e: &dyn core::fmt::Display| {
            RecordError(format!(
                "{}: cannot write the recording: {e} — is the disk full?",
                path.display()
            ))
        };
        let options = mcap::WriteOptions::new().compression(None).library(format!(
            "rafail-node {} ({})",
            env!("CARGO_PKG_VERSION"),
            mcap::LIBRARY_IDENTIFIER
        ));
        let mut writer = options.create(BufWriter::new(file)).map_err(|e| fail(&e))?;
        let mut schema = |name: &str, schema: &Value| -> Result<u16, RecordError> {
            let text = serde_json::to_vec(schema).map_err(|e| fail(&e))?;
            writer
                .add_schema(name, "jsonschema", &text)
                .map_err(|e| fail(&e))
        };
        let observation_schema = schema("rafail.Observation", &observation_schema(task))?;
        let report_schema = schema(
            "rafail.TickReport",
            &report_schema(task).map_err(|e| fail(&e))?,
        )?;
        let alarm_schema = schema("rafail.Alarm", &alarm_schema(task).map_err(|e| fail(&e))?)?;
        let cloud_schema = schema("foxglove.PointCloud", &point_cloud_schema())?;
        let pose_schema = schema("foxglove.PoseInFrame", &pose_in_frame_schema())?;
        let none = BTreeMap::new();
        let mut channel = |schema: u16, topic: &str| -> Result<Out, RecordError> {
            let id = writer
                .add_channel(schema, topic, "json", &none)
                .map_err(|e| fail(&e))?;
            Ok(Out { id, sequence: 0 })
        };
        let observation = channel(observation_schema, OBSERVATION_TOPIC)?;
        let mut points = Vec::with_capacity(task.entities.len() + 1);
        for e in task.entities {
            points.push(channel(
                cloud_schema,
                &format!("{POINTS_TOPIC_PREFIX}{}", e.name),
            )?);
        }
        points.push(channel(cloud_schema, &background_topic(task))?);
        let ee = channel(pose_schema, EE_TOPIC)?;
        let report = channel(report_schema, REPORT_TOPIC)?;
        let alarm = channel(alarm_schema, ALARM_TOPIC)?;
        let names = |names: Vec<&str>| serde_json::to_string(&names).unwrap_or_default();
        let metadata = BTreeMap::from([
            ("task".to_owned(), task.name.to_owned()),
            ("spec_hash".to_owned(), format!("{:016x}", task.spec_hash)),
            ("rate_hz".to_owned(), task.rate_hz.to_string()),
            ("period_ns".to_owned(), task.period_ns.to_string()),
            (
                "entities".to_owned(),
                names(task.entities.iter().map(|e| e.name).collect()),
            ),
            ("relationships".to_owned(), names(relationship_names(task))),
            ("theta_imp".to_owned(), task.detection.theta_imp.to_string()),
            (
                "recording_version".to_owned(),
                RECORDING_VERSION.to_string(),
            ),
        ]);
        writer
            .write_metadata(&Metadata {
                name: TASK_METADATA.to_owned(),
                metadata,
            })
            .map_err(|e| fail(&e))?;
        Ok(Recorder {
            writer,
            path: path.to_owned(),
            task,
            observation,
            report,
            alarm,
            ee,
            buckets: vec![Vec::new(); points.len()],
            points,
            summary: RecordingSummary::default(),
            failed: None,
            xyz: Vec::new(),
            entity: Vec::new(),
        })
    }

    /// The task recorded.
    pub fn task(&self) -> &'static TaskTable {
        self.task
    }

    /// What was written so far.
    pub fn summary(&self) -> RecordingSummary {
        self.summary
    }

    fn put(
        writer: &mut mcap::Writer<BufWriter<File>>,
        out: &mut Out,
        log_time_ns: u64,
        data: &[u8],
    ) -> Result<(), String> {
        let header = MessageHeader {
            channel_id: out.id,
            sequence: out.sequence,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        out.sequence = out.sequence.wrapping_add(1);
        writer
            .write_to_known_channel(&header, data)
            .map_err(|e| e.to_string())
    }

    /// Keeps the first error.
    fn keep(&mut self, result: Result<(), String>) {
        if let Err(e) = result
            && self.failed.is_none()
        {
            self.failed = Some(RecordError(format!(
                "{}: cannot write the recording: {e} — is the disk full?",
                self.path.display()
            )));
        }
    }

    /// Records an accepted observation: on `/rafail/observation`, its points on
    /// `/rafail/points/*`, its pose on `/rafail/ee`.
    pub fn frame(&mut self, frame: &FrameTap<'_>, log_time_ns: u64) {
        if self.failed.is_none() {
            let result = self.write_frame(frame, log_time_ns);
            self.keep(result);
        }
    }

    fn write_frame(&mut self, frame: &FrameTap<'_>, log_time_ns: u64) -> Result<(), String> {
        let message = ObservationJson::of(frame, &mut self.xyz, &mut self.entity);
        let data = serde_json::to_vec(&message).map_err(|e| e.to_string())?;
        Self::put(&mut self.writer, &mut self.observation, log_time_ns, &data)?;
        self.summary.frames += 1;
        self.summary.messages += 1;

        for bucket in &mut self.buckets {
            bucket.clear();
        }
        let entities = self.task.entities.len();
        for p in frame.points {
            let slot = match p.entity {
                BACKGROUND_ENTITY => entities,
                e if usize::from(e) < entities => usize::from(e),
                _ => continue,
            };
            for c in p.xyz {
                self.buckets[slot].extend_from_slice(&c.to_le_bytes());
            }
        }
        for (out, bucket) in self.points.iter_mut().zip(&self.buckets) {
            let data = serde_json::to_vec(&point_cloud_json(log_time_ns, bucket))
                .map_err(|e| e.to_string())?;
            Self::put(&mut self.writer, out, log_time_ns, &data)?;
            self.summary.point_clouds += 1;
            self.summary.messages += 1;
        }

        let pose = frame.ee_pose;
        if pose
            .position
            .iter()
            .chain(&pose.orientation)
            .all(|v| v.is_finite())
        {
            let [x, y, z] = pose.position.map(f64::from);
            let [qx, qy, qz, qw] = pose.orientation.map(f64::from);
            let message = json!({
                "timestamp": time_json(log_time_ns),
                "frame_id": FRAME_ID,
                "pose": {
                    "position": { "x": x, "y": y, "z": z },
                    "orientation": { "x": qx, "y": qy, "z": qz, "w": qw },
                },
            });
            let data = serde_json::to_vec(&message).map_err(|e| e.to_string())?;
            Self::put(&mut self.writer, &mut self.ee, log_time_ns, &data)?;
            self.summary.poses += 1;
            self.summary.messages += 1;
        }
        Ok(())
    }

    /// Records a tick report on `/rafail/report`.
    pub fn tick(&mut self, tick: &TickRecord, log_time_ns: u64) {
        if self.failed.is_none() {
            let result = to_json(tick)
                .map_err(|e| e.to_string())
                .and_then(|data| Self::put(&mut self.writer, &mut self.report, log_time_ns, &data));
            if result.is_ok() {
                self.summary.ticks += 1;
                self.summary.messages += 1;
            }
            self.keep(result);
        }
    }

    /// Records an alarm on `/rafail/alarm`.
    pub fn alarm(&mut self, alarm: &AlarmRecord, log_time_ns: u64) {
        if self.failed.is_none() {
            let result = to_json(alarm)
                .map_err(|e| e.to_string())
                .and_then(|data| Self::put(&mut self.writer, &mut self.alarm, log_time_ns, &data));
            if result.is_ok() {
                self.summary.alarms += 1;
                self.summary.messages += 1;
            }
            self.keep(result);
        }
    }

    /// Writes the summary and closes the file; the first error of any write, if one failed
    /// (the file is closed all the same, readable up to the last complete chunk).
    pub fn finish(mut self) -> Result<RecordingSummary, RecordError> {
        let fail = |e: &dyn core::fmt::Display| {
            RecordError(format!(
                "{}: cannot finish the recording: {e} — is the disk full?",
                self.path.display()
            ))
        };
        let finished = self.writer.finish().map_err(|e| fail(&e));
        if let Some(e) = self.failed.take() {
            return Err(e);
        }
        finished?;
        let file = self
            .writer
            .into_inner()
            .into_inner()
            .map_err(|e| fail(e.error()))?;
        self.summary.bytes = file.metadata().map_err(|e| fail(&e))?.len();
        Ok(self.summary)
    }
}

// ---------------------------------------------------------------------------------------------
// The node's tap.

/// What the tap hands its writer thread.
enum Item {
    Frame(Box<RecordedFrame>),
    Tick(u64, Box<TickRecord>),
    Alarm(u64, Box<AlarmRecord>),
    Finish,
}

/// A [`Tap`] that records a node: the node's threads copy each frame, report and alarm into a
/// bounded queue (256 messages; when it is full the message is dropped and counted, the node
/// never waits), and a thread of its own (`rafail-node-rec`) writes them with a [`Recorder`].
/// Log times are the wall clock (nanoseconds since the Unix epoch) when the tap was called.
///
/// [`RecorderTap::create`] creates the file at once, so that a bad path fails before the node
/// starts; [`Tap::start`] (the node's start) writes the header for the node's task and starts
/// the thread; [`RecorderTap::finish`] (after the node stopped) closes the file. A tap whose
/// node never started returns an error from `finish` and leaves the file empty. A tap records
/// one node: a second `start` is ignored.
pub struct RecorderTap {
    path: PathBuf,
    /// The file, until the node starts.
    file: Mutex<Option<File>>,
    sender: OnceLock<SyncSender<Item>>,
    worker: Mutex<Option<JoinHandle<Result<RecordingSummary, RecordError>>>>,
    /// Why the writer could not start.
    start_error: Mutex<Option<RecordError>>,
    dropped: AtomicU64,
}

impl core::fmt::Debug for RecorderTap {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("RecorderTap")
            .field("path", &self.path)
            .field("started", &self.sender.get().is_some())
            .field("dropped", &self.dropped.load(Ordering::Relaxed))
            .finish_non_exhaustive()
    }
}

/// Nanoseconds since the Unix epoch (0 before it).
fn wall_clock_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl RecorderTap {
    /// A tap recording to `path`, created (or truncated) now.
    pub fn create(path: &Path) -> Result<Arc<RecorderTap>, RecordError> {
        let file = create_file(path)?;
        Ok(Arc::new(RecorderTap {
            path: path.to_owned(),
            file: Mutex::new(Some(file)),
            sender: OnceLock::new(),
            worker: Mutex::new(None),
            start_error: Mutex::new(None),
            dropped: AtomicU64::new(0),
        }))
    }

    /// The recording's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Messages dropped so far (the writer was behind).
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    fn send(&self, item: impl FnOnce() -> Item) {
        if let Some(sender) = self.sender.get()
            && let Err(TrySendError::Full(_)) = sender.try_send(item())
        {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Writes what is queued, closes the file and returns what it holds. Call it once the node
    /// stopped (what the node's threads tap after it is not recorded).
    pub fn finish(&self) -> Result<RecordingSummary, RecordError> {
        if let Some(e) = lock(&self.start_error).take() {
            return Err(e);
        }
        let Some(sender) = self.sender.get() else {
            return Err(RecordError(format!(
                "{}: the node never started, so nothing was recorded (the file is empty)",
                self.path.display()
            )));
        };
        let Some(worker) = lock(&self.worker).take() else {
            return Err(RecordError(format!(
                "{}: the recording was already finished",
                self.path.display()
            )));
        };
        // Blocks while the queue is full: the writer is draining it.
        let _ = sender.send(Item::Finish);
        let mut summary = worker.join().map_err(|_| {
            RecordError(format!(
                "{}: the recorder's thread panicked; the file may be incomplete",
                self.path.display()
            ))
        })??;
        summary.dropped = self.dropped();
        Ok(summary)
    }
}

fn write_items(
    mut recorder: Recorder,
    items: Receiver<Item>,
) -> Result<RecordingSummary, RecordError> {
    while let Ok(item) = items.recv() {
        match item {
            Item::Frame(frame) => recorder.frame(&frame.as_tap(), frame.log_time_ns),
            Item::Tick(at, tick) => recorder.tick(&tick, at),
            Item::Alarm(at, alarm) => recorder.alarm(&alarm, at),
            Item::Finish => break,
        }
    }
    recorder.finish()
}

impl Tap for RecorderTap {
    fn start(&self, task: &'static TaskTable) {
        let Some(file) = lock(&self.file).take() else {
            return;
        };
        let recorder = match Recorder::from_file(&self.path, file, task) {
            Ok(recorder) => recorder,
            Err(e) => {
                *lock(&self.start_error) = Some(e);
                return;
            }
        };
        let (sender, receiver) = std::sync::mpsc::sync_channel(TAP_QUEUE);
        let spawned = std::thread::Builder::new()
            .name("rafail-node-rec".into())
            .spawn(move || write_items(recorder, receiver));
        match spawned {
            Ok(worker) => {
                *lock(&self.worker) = Some(worker);
                let _ = self.sender.set(sender);
            }
            Err(e) => {
                *lock(&self.start_error) = Some(RecordError(format!(
                    "{}: cannot start the recorder's thread: {e}",
                    self.path.display()
                )));
            }
        }
    }

    fn frame(&self, frame: &FrameTap<'_>) {
        self.send(|| Item::Frame(Box::new(RecordedFrame::of(frame, wall_clock_ns()))));
    }

    fn tick(&self, tick: &TickRecord) {
        self.send(|| Item::Tick(wall_clock_ns(), Box::new(tick.clone())));
    }

    fn alarm(&self, alarm: &AlarmRecord) {
        self.send(|| Item::Alarm(wall_clock_ns(), Box::new(alarm.clone())));
    }
}

// ---------------------------------------------------------------------------------------------
// The reader.

/// Which of the recording's topics a channel is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Observation,
    Report,
    Alarm,
    Other,
}

#[derive(Debug)]
struct ChannelState {
    topic: String,
    kind: Kind,
    /// Messages read so far.
    count: u64,
}

#[derive(Debug, Default)]
struct ReadState {
    channels: HashMap<u16, ChannelState>,
    task: Option<BTreeMap<String, String>>,
    frames: Vec<RecordedFrame>,
    ticks: Vec<TickRecord>,
    alarms: Vec<AlarmRecord>,
}

impl ReadState {
    fn take(&mut self, shown: &str, record: Record<'_>) -> Result<(), RecordError> {
        match record {
            Record::Channel(channel) => {
                let kind = match channel.topic.as_str() {
                    OBSERVATION_TOPIC => Kind::Observation,
                    REPORT_TOPIC => Kind::Report,
                    ALARM_TOPIC => Kind::Alarm,
                    _ => Kind::Other,
                };
                if kind != Kind::Other && channel.message_encoding != "json" {
                    return Err(RecordError(format!(
                        "{shown}: channel {} ({}) has message encoding `{}`, not json: not a rafail recording",
                        channel.id,
                        channel.topic.escape_debug(),
                        channel.message_encoding.escape_debug()
                    )));
                }
                match self.channels.get(&channel.id) {
                    Some(known) if known.topic != channel.topic => {
                        return Err(RecordError(format!(
                            "{shown}: channel {} is declared twice, as {} and as {}",
                            channel.id,
                            known.topic.escape_debug(),
                            channel.topic.escape_debug()
                        )));
                    }
                    Some(_) => {}
                    None => {
                        self.channels.insert(
                            channel.id,
                            ChannelState {
                                topic: channel.topic,
                                kind,
                                count: 0,
                            },
                        );
                    }
                }
            }
            Record::Message { header, data } => {
                let Some(channel) = self.channels.get_mut(&header.channel_id) else {
                    return Err(RecordError(format!(
                        "{shown}: a message refers to channel {}, which no channel record declares",
                        header.channel_id
                    )));
                };
                let index = channel.count;
                channel.count += 1;
                let bad = |why: String| {
                    RecordError(format!(
                        "{shown}: message {index} on {} (channel {}) does not parse: {why}",
                        channel.topic, header.channel_id
                    ))
                };
                let too_large = || {
                    bad(format!(
                        "{} bytes, more than the {MAX_REPORT_BYTES} a report or an alarm may have",
                        data.len()
                    ))
                };
                match channel.kind {
                    Kind::Observation => {
                        let message: ObservationJson =
                            serde_json::from_slice(&data).map_err(|e| bad(e.to_string()))?;
                        let frame = message.into_frame(header.log_time).map_err(bad)?;
                        self.frames.push(frame);
                    }
                    Kind::Report if data.len() > MAX_REPORT_BYTES => return Err(too_large()),
                    Kind::Report => {
                        self.ticks
                            .push(from_json(&data).map_err(|e| bad(e.to_string()))?);
                    }
                    Kind::Alarm if data.len() > MAX_REPORT_BYTES => return Err(too_large()),
                    Kind::Alarm => {
                        self.alarms
                            .push(from_json(&data).map_err(|e| bad(e.to_string()))?);
                    }
                    Kind::Other => {}
                }
            }
            // The first one counts.
            Record::Metadata(metadata) if metadata.name == TASK_METADATA && self.task.is_none() => {
                self.task = Some(metadata.metadata);
            }
            _ => {}
        }
        Ok(())
    }

    fn finish(self, shown: &str) -> Result<Recording, RecordError> {
        let Some(task) = self.task else {
            return Err(RecordError(format!(
                "{shown}: no `{TASK_METADATA}` metadata record (the task's name and spec hash): not a recording of a rafail node, or one another tool rewrote without its metadata"
            )));
        };
        let entry = |key: &str| {
            task.get(key).ok_or_else(|| {
                RecordError(format!(
                    "{shown}: the `{TASK_METADATA}` metadata has no `{key}` entry"
                ))
            })
        };
        let names = |key: &str| -> Result<Vec<String>, RecordError> {
            serde_json::from_str(entry(key)?).map_err(|e| {
                RecordError(format!(
                    "{shown}: the `{TASK_METADATA}` metadata's `{key}` is not a JSON array of names: {e}"
                ))
            })
        };
        let hash = entry("spec_hash")?;
        let spec_hash = u64::from_str_radix(hash, 16).map_err(|_| {
            RecordError(format!(
                "{shown}: the `{TASK_METADATA}` metadata's spec_hash `{}` is not 16 hex digits",
                hash.escape_debug()
            ))
        })?;
        if let Some(version) = task.get("recording_version")
            && version
                .parse::<u32>()
                .map_or(true, |v| v > RECORDING_VERSION)
        {
            return Err(RecordError(format!(
                "{shown}: recording format version {} — this build reads version {RECORDING_VERSION}; read it with the rafail that wrote it",
                version.escape_debug()
            )));
        }
        let relationships = names("relationships")?;
        let r = relationships.len();
        for (i, frame) in self.frames.iter().enumerate() {
            if let Some(row) = &frame.importance
                && row.len() != r
            {
                return Err(RecordError(format!(
                    "{shown}: message {i} on {OBSERVATION_TOPIC} has {} importances, the task {r} relationships",
                    row.len()
                )));
            }
        }
        for (i, tick) in self.ticks.iter().enumerate() {
            if tick.relationships.len() != r {
                return Err(RecordError(format!(
                    "{shown}: message {i} on {REPORT_TOPIC} reports {} relationships, the task has {r}",
                    tick.relationships.len()
                )));
            }
        }
        Ok(Recording {
            task: entry("task")?.clone(),
            spec_hash,
            entities: names("entities")?,
            relationships,
            frames: self.frames,
            ticks: self.ticks,
            alarms: self.alarms,
        })
    }
}

/// What a reader error means for a recording.
fn read_error(shown: &str, e: mcap::McapError) -> RecordError {
    use mcap::McapError as E;
    let why = match &e {
        E::BadMagic => "not an MCAP file (it does not start and end with MCAP's magic bytes)".to_owned(),
        E::UnexpectedEof | E::UnexpectedEoc => "it ends in the middle of a record: the recording was cut short (a node killed before the recorder finished); `mcap recover` of the mcap CLI rescues its complete chunks".to_owned(),
        E::UnsupportedCompression(name) => format!(
            "its chunks are compressed with {}, and this build reads uncompressed recordings only (as rafail writes them): rewrite it uncompressed with the mcap CLI",
            name.escape_debug()
        ),
        E::RecordTooLarge { .. } | E::ChunkTooLarge(_) => format!(
            "a record is larger than the {MAX_RECORD_BYTES} bytes a recording's records may have ({e})"
        ),
        _ => format!("not a readable MCAP file: {e}"),
    };
    RecordError(format!("{shown}: {why}"))
}

/// Reads the recording at `path` (the [module docs](self) say what is refused).
pub fn read_recording(path: &Path) -> Result<Recording, RecordError> {
    let shown = path.display().to_string();
    let file = File::open(path)
        .map_err(|e| RecordError(format!("{shown}: cannot open the recording: {e}")))?;
    let len = file
        .metadata()
        .map_err(|e| RecordError(format!("{shown}: cannot read the recording: {e}")))?
        .len();
    if len == 0 {
        return Err(RecordError(format!(
            "{shown}: the file is empty, not a recording (a recorder whose node never started leaves it so)"
        )));
    }
    if len > MAX_RECORDING_BYTES {
        return Err(RecordError(format!(
            "{shown}: {len} bytes, more than the {MAX_RECORDING_BYTES} (4 GiB) a recording may have — cut it into parts with the mcap CLI (`mcap filter` by time)"
        )));
    }
    let mut input = file.take(MAX_RECORDING_BYTES);
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_record_length_limit(MAX_RECORD_BYTES)
            .with_validate_chunk_crcs(true),
    );
    let mut state = ReadState::default();
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| read_error(&shown, e))? {
            LinearReadEvent::ReadRequest(need) => {
                let buf = reader.insert(need.clamp(1, READ_BLOCK));
                let n = loop {
                    match input.read(buf) {
                        Ok(n) => break n,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                        Err(e) => {
                            return Err(RecordError(format!(
                                "{shown}: cannot read the recording: {e}"
                            )));
                        }
                    }
                };
                reader.notify_read(n);
            }
            LinearReadEvent::Record { opcode, data } => {
                let record = mcap::parse_record(opcode, data).map_err(|e| read_error(&shown, e))?;
                state.take(&shown, record)?;
            }
        }
    }
    state.finish(&shown)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floats_round_trip_bit_exactly_through_json() {
        let mut draws = rafail::runtime::prng::SplitMix64::new(7);
        let specials = [
            0.0_f32,
            -0.0,
            0.1,
            1.0 / 3.0,
            f32::MIN_POSITIVE,
            f32::MIN_POSITIVE / 3.0,
            f32::from_bits(1),
            f32::MAX,
            f32::MIN,
            f32::EPSILON,
            16_777_217.0,
        ];
        let random = (0..200_000).map(|_| f32::from_bits(draws.next_u64() as u32));
        for v in specials.into_iter().chain(random) {
            let text = serde_json::to_string(&JsonF32(v)).unwrap();
            let back: JsonF32 = serde_json::from_str(&text).unwrap();
            if v.is_nan() {
                assert!(back.0.is_nan(), "{text}");
            } else {
                assert_eq!(back.0.to_bits(), v.to_bits(), "{v:e} as {text}");
            }
            let tree = to_tree(&v).unwrap();
            let again: f32 = f32::deserialize(lenient::Lenient(&tree)).unwrap();
            assert!(again.to_bits() == v.to_bits() || (v.is_nan() && again.is_nan()));
        }
        assert_eq!(
            serde_json::to_string(&JsonF32(f32::NAN)).unwrap(),
            "\"NaN\""
        );
        assert_eq!(
            serde_json::to_string(&JsonF32(f32::NEG_INFINITY)).unwrap(),
            "\"-Infinity\""
        );
    }

    #[test]
    fn the_schemas_have_a_type_everywhere() {
        fn check(schema: &Value, at: &str) {
            let Value::Object(s) = schema else {
                panic!("{at}: not an object");
            };
            assert!(
                s.get("type").is_some_and(Value::is_string),
                "{at}: no single type"
            );
            if let Some(Value::Object(properties)) = s.get("properties") {
                for (k, v) in properties {
                    check(v, &format!("{at}.{k}"));
                }
            }
            if let Some(items) = s.get("items") {
                check(items, &format!("{at}[]"));
            }
        }
        let task = &rafail::pickplace::TASK;
        check(&report_schema(task).unwrap(), "report");
        check(&alarm_schema(task).unwrap(), "alarm");
        check(&observation_schema(task), "observation");
        check(&point_cloud_schema(), "cloud");
        check(&pose_in_frame_schema(), "pose");
        let report = report_schema(task).unwrap().to_string();
        for r in task.relationships {
            assert!(report.contains(r.name), "{report}");
        }
    }
}
