//! The wire schema: every message the node sends or receives, as postcard bytes behind a
//! two-byte header, and the decoder that writes observations into preallocated storage.
//!
//! # Framing
//! Every payload is `[SCHEMA_VERSION] [kind] [postcard body]`. The version byte comes first so
//! that a reader can refuse a message of another schema before looking at anything else; the
//! kind byte catches a message published on the wrong key. A body must be consumed exactly:
//! trailing bytes are malformed.
//!
//! # Postcard
//! postcard 1.x: unsigned integers (`u16`..`u64`) are LEB128 varints (7 bits per byte, low
//! group first, high bit set on all but the last byte), `u8` and `bool` one byte, `f32` four
//! bytes little-endian, `Option<T>` a byte `0` (none) or `1` followed by `T`, a sequence or a
//! string a varint length then its elements (UTF-8 bytes), a fixed array or a tuple its
//! elements without length, a struct its fields in order, an enum a varint variant index then
//! the variant's fields.
//!
//! # Messages (schema version 1)
//!
//! | kind | key | body (in order) |
//! |---|---|---|
//! | 1 observation | `.../obs` | `task_hash u64`, `episode u32`, `seq u64`, `stamp_ns u64`, `position [f32; 3]`, `orientation [f32; 4]` (xyzw), `gripper f32`, `progress Option<f32>`, `importance Option<seq f32>` (R values, spec order), `points seq (f32, f32, f32, u8)` (xyz in metres, entity index or 255 background) |
//! | 2 control | `.../control` | `task_hash u64`, `command`: enum, `0 Start { episode u32 }` or `1 Reset` |
//! | 3 report | `.../report` | `task_hash u64`, `episode Option<u32>`, `report TickReport<R>` (the runtime's report, see its docs), `faults` ([`Faults`], 21 fields) |
//! | 4 alarm | `.../alarm` | `task_hash u64`, `episode Option<u32>`, `alarm` (`tick u64`, `seq u64`, `relationship u8`, `ratio f32`), `stamp_ns u64` (of the observation that fired), `relationship` string (its name) |
//!
//! `task_hash` is the task's spec hash (`rafail tasks` prints it): an observation or control
//! for another task or another version of the spec is refused.
//!
//! Decoding an observation ([`decode_observation`]) writes into a caller's
//! [`Observation`] and never allocates; a payload that ends early is [`WireError::Truncated`]
//! (the points length announces more than the payload holds), anything else that does not
//! parse is [`WireError::Malformed`] with what was wrong. More points than the observation
//! holds are dropped (the first `N` kept, as `rafail run` does) and reported.

use serde::{Deserialize, Serialize};

use rafail::runtime::limits::{MAX_NAME_LEN, MAX_RELATIONSHIPS};
use rafail::runtime::observation::{EePose, Observation, ObservedPoint};
use rafail::runtime::report::{Alarm, TickReport};

/// The schema version byte that starts every payload.
pub const SCHEMA_VERSION: u8 = 1;

/// Bytes before the postcard body: version and kind.
pub const HEADER_LEN: usize = 2;

/// What a payload is (its second byte).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Kind {
    /// An observation, policy to node.
    Observation = 1,
    /// Episode start or reset, policy to node.
    Control = 2,
    /// A tick report, node to anyone.
    Report = 3,
    /// The episode's alarm, node to anyone.
    Alarm = 4,
}

/// Why a payload was refused. `Copy`, no allocation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WireError {
    /// The payload ended before the message did.
    Truncated,
    /// The first byte is not [`SCHEMA_VERSION`].
    WrongVersion {
        /// The version byte found.
        found: u8,
    },
    /// The second byte is not the kind expected on this key.
    WrongKind {
        /// The kind byte found.
        found: u8,
        /// The kind expected.
        expected: Kind,
    },
    /// The bytes do not parse; says what.
    Malformed(&'static str),
    /// The message is for another task (or another version of the task's spec).
    OtherTask {
        /// The spec hash in the message.
        found: u64,
    },
    /// The output buffer is too small (encoding only).
    BufferTooSmall,
}

impl core::fmt::Display for WireError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            WireError::Truncated => f.write_str("payload truncated"),
            WireError::WrongVersion { found } => write!(
                f,
                "schema version {found}, this node speaks {SCHEMA_VERSION} — update the publisher or the node"
            ),
            WireError::WrongKind { found, expected } => write!(
                f,
                "message kind {found} where kind {} ({expected:?}) was expected — check the key expression",
                *expected as u8
            ),
            WireError::Malformed(what) => write!(f, "malformed payload: {what}"),
            WireError::OtherTask { found } => write!(
                f,
                "message for spec hash {found:#018x}, not this node's task — publish on the key of that task's node"
            ),
            WireError::BufferTooSmall => f.write_str("output buffer too small"),
        }
    }
}

impl std::error::Error for WireError {}

impl From<postcard::Error> for WireError {
    fn from(e: postcard::Error) -> Self {
        match e {
            postcard::Error::DeserializeUnexpectedEnd => WireError::Truncated,
            postcard::Error::SerializeBufferFull => WireError::BufferTooSmall,
            postcard::Error::DeserializeBadVarint => WireError::Malformed("bad varint"),
            postcard::Error::DeserializeBadBool => WireError::Malformed("bad bool"),
            postcard::Error::DeserializeBadUtf8 => WireError::Malformed("bad UTF-8"),
            postcard::Error::DeserializeBadOption => WireError::Malformed("bad option tag"),
            postcard::Error::DeserializeBadEnum => WireError::Malformed("bad enum variant"),
            _ => WireError::Malformed("does not parse"),
        }
    }
}

/// Checks the header of `payload` and returns the body.
pub fn body(payload: &[u8], expected: Kind) -> Result<&[u8], WireError> {
    match payload {
        [] => Err(WireError::Truncated),
        [version, ..] if *version != SCHEMA_VERSION => {
            Err(WireError::WrongVersion { found: *version })
        }
        [_] => Err(WireError::Truncated),
        [_, kind, body @ ..] if *kind == expected as u8 => Ok(body),
        [_, kind, ..] => Err(WireError::WrongKind {
            found: *kind,
            expected,
        }),
    }
}

/// Writes `[version, kind]` then `value`'s postcard encoding into `buf`; returns the length.
fn encode_with_header<T: Serialize>(
    kind: Kind,
    value: &T,
    buf: &mut [u8],
) -> Result<usize, WireError> {
    if buf.len() < HEADER_LEN {
        return Err(WireError::BufferTooSmall);
    }
    buf[0] = SCHEMA_VERSION;
    buf[1] = kind as u8;
    let n = postcard::to_slice(value, &mut buf[HEADER_LEN..])?.len();
    Ok(HEADER_LEN + n)
}

/// Decodes a postcard body that must be consumed exactly.
fn decode_exact<'a, T: Deserialize<'a>>(body: &'a [u8]) -> Result<T, WireError> {
    let (value, rest) = postcard::take_from_bytes(body)?;
    if rest.is_empty() {
        Ok(value)
    } else {
        Err(WireError::Malformed("trailing bytes"))
    }
}

// ---------------------------------------------------------------------------------------------
// Observations.

/// The observation body as serde sees it (encoding side; borrowed, no copies).
#[derive(Serialize)]
struct ObservationBody<'a> {
    task_hash: u64,
    episode: u32,
    seq: u64,
    stamp_ns: u64,
    position: [f32; 3],
    orientation: [f32; 4],
    gripper: f32,
    progress: Option<f32>,
    importance: Option<&'a [f32]>,
    points: &'a [ObservedPoint],
}

/// Bytes of one encoded point: three `f32` and the entity byte.
pub const POINT_LEN: usize = 13;

/// An upper bound on an encoded observation with `points` points and `r` relationships.
pub const fn observation_max_len(points: usize, r: usize) -> usize {
    HEADER_LEN + 10 + 5 + 10 + 10 + 7 * 4 + 4 + 5 + (1 + 5 + 4 * r) + 5 + POINT_LEN * points
}

/// Encodes `observation` of episode `episode` for the task with spec hash `task_hash` into
/// `buf` (at least [`observation_max_len`] bytes); returns the length. No allocation.
pub fn encode_observation<const N: usize, const R: usize>(
    observation: &Observation<N, R>,
    task_hash: u64,
    episode: u32,
    buf: &mut [u8],
) -> Result<usize, WireError> {
    let body = ObservationBody {
        task_hash,
        episode,
        seq: observation.seq,
        stamp_ns: observation.stamp_ns,
        position: observation.ee_pose.position,
        orientation: observation.ee_pose.orientation,
        gripper: observation.gripper,
        progress: observation.progress,
        importance: observation.importance.as_ref().map(|i| i.as_slice()),
        points: &observation.points,
    };
    encode_with_header(Kind::Observation, &body, buf)
}

/// What [`decode_observation`] read besides the observation itself.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ObservationMeta {
    /// The spec hash in the message (already checked against the node's).
    pub task_hash: u64,
    /// The episode the observation belongs to.
    pub episode: u32,
    /// Points in the message beyond the observation's capacity, dropped.
    pub points_dropped: u32,
}

/// A cursor over postcard primitives (decoding without serde, straight into place).
struct Cursor<'a> {
    bytes: &'a [u8],
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], WireError> {
        if self.bytes.len() < n {
            return Err(WireError::Truncated);
        }
        let (head, tail) = self.bytes.split_at(n);
        self.bytes = tail;
        Ok(head)
    }

    fn u8(&mut self) -> Result<u8, WireError> {
        Ok(self.take(1)?[0])
    }

    fn varint(&mut self, max_bytes: u32, bits: u32) -> Result<u64, WireError> {
        let mut value = 0_u64;
        for i in 0..max_bytes {
            let byte = self.u8()?;
            let shift = 7 * i;
            let group = u64::from(byte & 0x7f);
            if shift >= 64 || (shift > 0 && group >> (64 - shift) != 0) {
                return Err(WireError::Malformed("bad varint"));
            }
            value |= group << shift;
            if byte & 0x80 == 0 {
                if bits < 64 && value >> bits != 0 {
                    return Err(WireError::Malformed("bad varint"));
                }
                return Ok(value);
            }
        }
        Err(WireError::Malformed("bad varint"))
    }

    fn u64(&mut self) -> Result<u64, WireError> {
        self.varint(10, 64)
    }

    fn u32(&mut self) -> Result<u32, WireError> {
        // The bound check in `varint` keeps the value within 32 bits.
        Ok(self.varint(5, 32)? as u32)
    }

    fn f32(&mut self) -> Result<f32, WireError> {
        let b = self.take(4)?;
        Ok(f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn option(&mut self) -> Result<bool, WireError> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            _ => Err(WireError::Malformed("bad option tag")),
        }
    }

    fn f32s<const K: usize>(&mut self) -> Result<[f32; K], WireError> {
        let mut out = [0.0; K];
        for v in &mut out {
            *v = self.f32()?;
        }
        Ok(out)
    }
}

/// Decodes an observation payload (header included) into `observation`, which is overwritten
/// (also when an error is returned: decode into scratch storage and commit on success). The
/// task's spec hash must be `task_hash`. No allocation.
pub fn decode_observation<const N: usize, const R: usize>(
    payload: &[u8],
    task_hash: u64,
    observation: &mut Observation<N, R>,
) -> Result<ObservationMeta, WireError> {
    let mut c = Cursor {
        bytes: body(payload, Kind::Observation)?,
    };
    let found = c.u64()?;
    if found != task_hash {
        return Err(WireError::OtherTask { found });
    }
    let episode = c.u32()?;
    let seq = c.u64()?;
    let stamp_ns = c.u64()?;
    observation.clear(seq, stamp_ns);
    observation.ee_pose = EePose {
        position: c.f32s::<3>()?,
        orientation: c.f32s::<4>()?,
    };
    observation.gripper = c.f32()?;
    observation.progress = if c.option()? { Some(c.f32()?) } else { None };
    observation.importance = if c.option()? {
        let len = c.u64()?;
        if len != R as u64 {
            return Err(WireError::Malformed(
                "importance does not have one value per relationship",
            ));
        }
        Some(c.f32s::<R>()?)
    } else {
        None
    };
    let len = c.u64()?;
    if len > (c.bytes.len() / POINT_LEN) as u64 {
        return Err(WireError::Truncated);
    }
    let len = len as usize;
    if c.bytes.len() != len * POINT_LEN {
        return Err(WireError::Malformed("trailing bytes"));
    }
    let kept = len.min(N);
    for _ in 0..kept {
        let xyz = c.f32s::<3>()?;
        let entity = c.u8()?;
        // Cannot fail: at most N points are pushed into a cleared observation.
        let _ = observation.push_point(xyz, entity);
    }
    Ok(ObservationMeta {
        task_hash,
        episode,
        points_dropped: u32::try_from(len - kept).unwrap_or(u32::MAX),
    })
}

// ---------------------------------------------------------------------------------------------
// Control.

/// An episode command, policy to node.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Command {
    /// A new episode begins: the node clears its latch and sequence numbers. A start of the
    /// episode that is already current is ignored (its first observations may overtake it).
    Start {
        /// The episode's id (any `u32`; the node reports it back).
        episode: u32,
    },
    /// The current episode ends: latch and sequence numbers cleared, no current episode until
    /// the next start or observation.
    Reset,
}

#[derive(Serialize, Deserialize)]
struct ControlBody {
    task_hash: u64,
    command: Command,
}

/// Upper bound on an encoded control message.
pub const CONTROL_MAX_LEN: usize = HEADER_LEN + 10 + 1 + 5;

/// Encodes a control message into `buf` (at least [`CONTROL_MAX_LEN`]); returns the length.
pub fn encode_control(
    task_hash: u64,
    command: Command,
    buf: &mut [u8],
) -> Result<usize, WireError> {
    encode_with_header(Kind::Control, &ControlBody { task_hash, command }, buf)
}

/// Decodes a control payload for the task with spec hash `task_hash`.
pub fn decode_control(payload: &[u8], task_hash: u64) -> Result<Command, WireError> {
    let body: ControlBody = decode_exact(body(payload, Kind::Control)?)?;
    if body.task_hash != task_hash {
        return Err(WireError::OtherTask {
            found: body.task_hash,
        });
    }
    Ok(body.command)
}

// ---------------------------------------------------------------------------------------------
// Reports and alarms.

/// What went wrong on the node's input and output since it started: every fault the node
/// survives, counted. Cumulative except `stale_streak`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Faults {
    /// Observation payloads received.
    pub received: u64,
    /// Observations handed to the loop (all checks passed).
    pub accepted: u64,
    /// Payloads (observation or control) that ended early.
    pub truncated: u64,
    /// Payloads (observation or control) that did not parse otherwise.
    pub malformed: u64,
    /// Payloads of another schema version.
    pub wrong_version: u64,
    /// Observations or controls for another task (spec hash).
    pub other_task: u64,
    /// Observations whose `seq` equals the last accepted one (of the episode).
    pub duplicate: u64,
    /// Observations whose `seq` is below the last accepted one.
    pub out_of_order: u64,
    /// Observations of an episode older than the current one.
    pub old_episode: u64,
    /// Observations with more points than the task's capacity (the extra ones dropped).
    pub points_dropped: u64,
    /// Accepted observations replaced by a newer one before the loop took them (newest wins:
    /// input faster than the loop).
    pub overwritten: u64,
    /// Ticks of an episode without a new observation.
    pub stale_ticks: u64,
    /// Times the input went stale for `stale_after_ticks` ticks in a row (a publisher that
    /// stopped, a router that went away).
    pub stale_gaps: u64,
    /// Ticks without a new observation right now (0 when the last tick had one).
    pub stale_streak: u64,
    /// Control messages applied.
    pub controls: u64,
    /// Episodes started (by a control message or by an observation of a newer episode).
    pub episodes: u64,
    /// Reports the publisher thread had not sent yet when newer ones replaced them.
    pub reports_dropped: u64,
    /// Publications zenoh refused.
    pub publish_errors: u64,
    /// Times the node lost its last router or peer.
    pub disconnects: u64,
    /// Times it got one back after a loss.
    pub reconnects: u64,
    /// Ticks whose response time exceeded the deadline (the runtime's accounting).
    pub deadline_misses: u64,
    /// Observations whose `seq` was more than `input::SEQ_WINDOW` past the last accepted one
    /// (refused). Fields from here on were added after schema version 1 first shipped; they
    /// follow the older ones, so a reader of the older fields still decodes a report.
    pub seq_jumps: u64,
    /// Observations of an episode more than `input::EPISODE_WINDOW` past the current one
    /// (refused).
    pub episode_jumps: u64,
    /// Times the node followed a publisher it had lost track of (`input::RESYNC_RUN` refused
    /// observations in a row that continue each other).
    pub resyncs: u64,
    /// Publications on `obs` or `control` that zenoh's access-control list dropped because the
    /// sender's identity lacks the policy's right (read from zenoh's counters about once a
    /// second, see [`crate::denials`]; 0 without `[security]`).
    pub acl_denied: u64,
}

impl Faults {
    /// Number of fields (all varints).
    pub const FIELDS: usize = 25;
    /// Upper bound on the encoding.
    pub const MAX_ENCODED_LEN: usize = Self::FIELDS * 10;
}

#[derive(Serialize)]
struct ReportBodyRef<'a, const R: usize> {
    task_hash: u64,
    episode: Option<u32>,
    report: &'a TickReport<R>,
    faults: &'a Faults,
}

/// A decoded report message.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReportMessage<const R: usize> {
    /// The task's spec hash.
    pub task_hash: u64,
    /// The current episode (none before the first or after a reset).
    pub episode: Option<u32>,
    /// The runtime's tick report (`tick` counts the node's ticks, `seq` is the observation's).
    pub report: TickReport<R>,
    /// The node's fault counters at the end of the tick.
    pub faults: Faults,
}

/// Capacity of a report buffer: enough for a task at the engine's limits.
pub const REPORT_CAPACITY: usize = HEADER_LEN
    + 10
    + 6
    + TickReport::<MAX_RELATIONSHIPS>::MAX_ENCODED_LEN
    + Faults::MAX_ENCODED_LEN;

/// Encodes a report message into `buf` (at least [`REPORT_CAPACITY`]); returns the length.
/// No allocation.
pub fn encode_report<const R: usize>(
    task_hash: u64,
    episode: Option<u32>,
    report: &TickReport<R>,
    faults: &Faults,
    buf: &mut [u8],
) -> Result<usize, WireError> {
    let body = ReportBodyRef {
        task_hash,
        episode,
        report,
        faults,
    };
    encode_with_header(Kind::Report, &body, buf)
}

/// Decodes a report payload of a task with `R` relationships.
pub fn decode_report<const R: usize>(payload: &[u8]) -> Result<ReportMessage<R>, WireError> {
    decode_exact(body(payload, Kind::Report)?)
}

/// A decoded alarm message (borrows the relationship name from the payload).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AlarmMessage<'a> {
    /// The task's spec hash.
    pub task_hash: u64,
    /// The episode that failed.
    pub episode: Option<u32>,
    /// The runtime's latched alarm (`tick` is the node's tick, `seq` the observation's).
    pub alarm: Alarm,
    /// Capture stamp of the observation that fired.
    pub stamp_ns: u64,
    /// Name of the relationship that fired.
    pub relationship: &'a str,
}

/// Capacity of an alarm buffer (relationship names are at most `2 MAX_NAME_LEN + 1` bytes).
pub const ALARM_CAPACITY: usize =
    HEADER_LEN + 10 + 6 + (10 + 10 + 1 + 4) + 10 + 5 + 2 * MAX_NAME_LEN + 1;

/// Encodes an alarm message into `buf` (at least [`ALARM_CAPACITY`]); returns the length.
pub fn encode_alarm(message: &AlarmMessage<'_>, buf: &mut [u8]) -> Result<usize, WireError> {
    encode_with_header(Kind::Alarm, message, buf)
}

/// Decodes an alarm payload.
pub fn decode_alarm(payload: &[u8]) -> Result<AlarmMessage<'_>, WireError> {
    decode_exact(body(payload, Kind::Alarm)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    type Obs = Observation<4, 2>;

    fn sample() -> Obs {
        let mut o = Obs::new(7, 123_456_789);
        o.push_point([0.1, -0.2, 0.3], 0).unwrap();
        o.push_point([1.0, 2.0, 3.0], 1).unwrap();
        o.push_point([f32::NAN, 0.0, 0.0], 255).unwrap();
        o.ee_pose.position = [0.4, 0.5, 0.6];
        o.gripper = 0.75;
        o.importance = Some([0.2, 0.9]);
        o.progress = Some(0.33);
        o
    }

    #[test]
    fn observations_round_trip_and_match_postcard() {
        let o = sample();
        let mut buf = [0u8; observation_max_len(4, 2)];
        let n = encode_observation(&o, 0xabc, 3, &mut buf).unwrap();
        let mut out = Obs::default();
        let meta = decode_observation(&buf[..n], 0xabc, &mut out).unwrap();
        assert_eq!(meta.episode, 3);
        assert_eq!(meta.points_dropped, 0);
        assert_eq!(out.seq, 7);
        assert_eq!(out.points.len(), 3);
        assert_eq!(out.points[1], o.points[1]);
        assert!(out.points[2].xyz[0].is_nan());
        assert_eq!(out.importance, o.importance);
        assert_eq!(out.progress, o.progress);
        assert_eq!(out.ee_pose, o.ee_pose);
        // The same bytes as postcard's own serializer of an owned mirror of the schema.
        #[derive(Serialize)]
        struct Mirror {
            task_hash: u64,
            episode: u32,
            seq: u64,
            stamp_ns: u64,
            position: [f32; 3],
            orientation: [f32; 4],
            gripper: f32,
            progress: Option<f32>,
            importance: Option<std::vec::Vec<f32>>,
            points: std::vec::Vec<(f32, f32, f32, u8)>,
        }
        let mirror = Mirror {
            task_hash: 0xabc,
            episode: 3,
            seq: 7,
            stamp_ns: 123_456_789,
            position: o.ee_pose.position,
            orientation: o.ee_pose.orientation,
            gripper: 0.75,
            progress: Some(0.33),
            importance: Some(vec![0.2, 0.9]),
            points: o
                .points
                .iter()
                .map(|p| (p.xyz[0], p.xyz[1], p.xyz[2], p.entity))
                .collect(),
        };
        let mut expected = vec![SCHEMA_VERSION, Kind::Observation as u8];
        expected.extend(postcard::to_allocvec(&mirror).unwrap());
        assert_eq!(&buf[..n], &expected[..]);
    }

    #[test]
    fn every_truncation_is_an_error_and_extra_points_are_dropped() {
        let o = sample();
        let mut buf = [0u8; observation_max_len(4, 2)];
        let n = encode_observation(&o, 1, 0, &mut buf).unwrap();
        let mut out = Obs::default();
        for cut in 0..n {
            let err = decode_observation(&buf[..cut], 1, &mut out).unwrap_err();
            assert_eq!(err, WireError::Truncated, "cut at {cut}");
        }
        let mut longer = buf[..n].to_vec();
        longer.push(0);
        assert_eq!(
            decode_observation(&longer, 1, &mut out),
            Err(WireError::Malformed("trailing bytes"))
        );
        // A capacity-2 observation keeps the first two of three points.
        let mut small = Observation::<2, 2>::default();
        let meta = decode_observation(&buf[..n], 1, &mut small).unwrap();
        assert_eq!((small.points.len(), meta.points_dropped), (2, 1));
        assert_eq!(small.points[1], o.points[1]);
        // Importance of the wrong length.
        let mut other = Observation::<4, 3>::default();
        assert!(matches!(
            decode_observation(&buf[..n], 1, &mut other),
            Err(WireError::Malformed(_))
        ));
    }

    #[test]
    fn headers_and_tasks_are_checked() {
        let o = sample();
        let mut buf = [0u8; observation_max_len(4, 2)];
        let n = encode_observation(&o, 5, 0, &mut buf).unwrap();
        let mut out = Obs::default();
        assert_eq!(
            decode_observation(&buf[..n], 6, &mut out),
            Err(WireError::OtherTask { found: 5 })
        );
        buf[0] = 2;
        assert_eq!(
            decode_observation(&buf[..n], 5, &mut out),
            Err(WireError::WrongVersion { found: 2 })
        );
        buf[0] = SCHEMA_VERSION;
        buf[1] = Kind::Report as u8;
        assert!(matches!(
            decode_observation(&buf[..n], 5, &mut out),
            Err(WireError::WrongKind { found: 3, .. })
        ));
        assert_eq!(
            decode_observation(&[], 5, &mut out),
            Err(WireError::Truncated)
        );
    }

    #[test]
    fn varints_are_bounded() {
        let mut c = Cursor {
            bytes: &[0xff, 0xff, 0xff, 0xff, 0x1f],
        };
        assert!(c.u32().is_err());
        let mut c = Cursor {
            bytes: &[0xff, 0xff, 0xff, 0xff, 0x0f],
        };
        assert_eq!(c.u32().unwrap(), u32::MAX);
        let max = postcard::to_allocvec(&u64::MAX).unwrap();
        assert_eq!(Cursor { bytes: &max }.u64().unwrap(), u64::MAX);
        let mut over = max.clone();
        *over.last_mut().unwrap() = 0x02;
        assert!(Cursor { bytes: &over }.u64().is_err());
    }

    #[test]
    fn the_largest_report_fits_its_buffer() {
        let report = TickReport::<MAX_RELATIONSHIPS>::worst_case();
        let max = u64::MAX;
        let faults = Faults {
            received: max,
            accepted: max,
            truncated: max,
            malformed: max,
            wrong_version: max,
            other_task: max,
            duplicate: max,
            out_of_order: max,
            old_episode: max,
            points_dropped: max,
            overwritten: max,
            stale_ticks: max,
            stale_gaps: max,
            stale_streak: max,
            controls: max,
            episodes: max,
            reports_dropped: max,
            publish_errors: max,
            disconnects: max,
            reconnects: max,
            deadline_misses: max,
            seq_jumps: max,
            episode_jumps: max,
            resyncs: max,
            acl_denied: max,
        };
        let mut buf = [0u8; REPORT_CAPACITY];
        let n = encode_report(u64::MAX, Some(u32::MAX), &report, &faults, &mut buf).unwrap();
        let decoded = decode_report::<MAX_RELATIONSHIPS>(&buf[..n]).unwrap();
        assert_eq!((decoded.report, decoded.faults), (report, faults));
        // Faults::FIELDS is the number of fields: all at u64::MAX take 10 bytes each.
        assert_eq!(
            postcard::to_allocvec(&faults).unwrap().len(),
            Faults::MAX_ENCODED_LEN
        );
    }

    #[test]
    fn control_report_and_alarm_round_trip() {
        let mut buf = [0u8; REPORT_CAPACITY];
        for command in [Command::Start { episode: 9 }, Command::Reset] {
            let n = encode_control(77, command, &mut buf).unwrap();
            assert!(n <= CONTROL_MAX_LEN);
            assert_eq!(decode_control(&buf[..n], 77), Ok(command));
            assert_eq!(
                decode_control(&buf[..n], 78),
                Err(WireError::OtherTask { found: 77 })
            );
        }
        let report = TickReport::<3> {
            tick: 4,
            seq: 5,
            ..TickReport::default()
        };
        let faults = Faults {
            overwritten: 3,
            ..Faults::default()
        };
        let n = encode_report(77, Some(2), &report, &faults, &mut buf).unwrap();
        let decoded = decode_report::<3>(&buf[..n]).unwrap();
        assert_eq!(decoded.report, report);
        assert_eq!(decoded.faults, faults);
        assert_eq!(decoded.episode, Some(2));
        let alarm = AlarmMessage {
            task_hash: 77,
            episode: Some(2),
            alarm: Alarm {
                tick: 10,
                seq: 11,
                relationship: 2,
                ratio: 1.5,
            },
            stamp_ns: 99,
            relationship: "cylinder-bowl",
        };
        let mut abuf = [0u8; ALARM_CAPACITY];
        let n = encode_alarm(&alarm, &mut abuf).unwrap();
        assert_eq!(decode_alarm(&abuf[..n]).unwrap(), alarm);
        // The longest relationship name fits.
        let long = "a".repeat(2 * MAX_NAME_LEN + 1);
        let worst = AlarmMessage {
            task_hash: u64::MAX,
            episode: Some(u32::MAX),
            alarm: Alarm {
                tick: u64::MAX,
                seq: u64::MAX,
                relationship: 255,
                ratio: 1.0,
            },
            stamp_ns: u64::MAX,
            relationship: &long,
        };
        assert!(encode_alarm(&worst, &mut abuf).is_ok());
    }
}
