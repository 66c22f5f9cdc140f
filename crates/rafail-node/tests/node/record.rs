//! MCAP recordings (`rafail_node::record`): written and read back bit for bit, hostile files
//! refused with a message that says what is wrong, and end to end: a node with a
//! `RecorderTap` records a replayed failing episode, the recording reads back in Rust and in
//! Foxglove's Python `mcap` library with the same counts, and replaying it into a fresh node
//! gives the same alarm.
//!
//! The Python half needs `$RAFAIL_PYTHON` (else `.venv/bin/python`, else `python3`) with
//! `mcap` (`bash scripts/setup-python.sh`); without it that half prints why and is skipped,
//! unless `RAFAIL_REQUIRE_PYTHON` is set (CI sets it).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use rafail::pickplace;
use rafail::runtime::observation::EePose;
use rafail::runtime::report::{
    Alarm, InputReport, RelationshipReport, Source, TickStatus, TickTiming,
};
use rafail_node::Hooks;
use rafail_node::config::{Mode, ZenohSettings};
use rafail_node::record::{self, RecordedFrame, Recorder, RecorderTap};
use rafail_node::replay::{self, Labels, ReplayConfig};
use rafail_node::tap::{AlarmRecord, FrameTap, TickRecord};
use rafail_node::wire::{Faults, Kind};
use serde_json::Value;

use crate::common::*;

/// A frame of `episode` with `seq`, the usual scene and `importance`.
fn frame(episode: Option<u32>, seq: u64, importance: Option<f32>) -> RecordedFrame {
    let o = observation(seq, importance);
    RecordedFrame::of(&FrameTap::of(&o, episode), 1_000 + seq)
}

/// Frames with every awkward value: NaN and infinite coordinates (a NaN with a payload among
/// them), subnormals, an unknown entity, no points, no labels, NaN labels, no episode.
fn awkward_frames() -> Vec<RecordedFrame> {
    let mut odd = frame(Some(3), 2, Some(0.1));
    odd.points[0].xyz = [f32::from_bits(0x7fc0_1234), f32::INFINITY, -0.0];
    odd.points[1].xyz = [f32::from_bits(1), f32::MIN_POSITIVE, f32::MAX];
    odd.points[2].entity = 77;
    odd.ee_pose = EePose {
        position: [f32::NAN, f32::NEG_INFINITY, 1.0e-40],
        orientation: [0.1, 0.2, 0.3, 0.9],
    };
    odd.gripper = f32::INFINITY;
    odd.progress = Some(f32::NAN);
    odd.importance = Some(vec![f32::NAN, 1.0 / 3.0, -0.0]);
    let mut empty = frame(None, 3, None);
    empty.points.clear();
    empty.progress = None;
    vec![frame(Some(3), 1, Some(0.9)), odd, empty]
}

fn tick_record(tick: u64, alarm: Option<Alarm>) -> TickRecord {
    let relationship = RelationshipReport {
        observed: true,
        score: 0.1,
        threshold: f32::from_bits(1),
        importance: 1.0 / 3.0,
        ratio: f32::INFINITY,
        fired: alarm.is_some(),
    };
    TickRecord {
        episode: Some(3),
        tick,
        seq: tick,
        status: TickStatus::Evaluated,
        progress: 0.7,
        progress_source: Source::Estimator,
        importance_source: Source::Mixed,
        relationships: vec![
            relationship,
            RelationshipReport {
                score: f32::NAN,
                ..relationship
            },
            RelationshipReport::default(),
        ],
        fired: alarm.map(|a| a.relationship),
        alarm,
        input: InputReport {
            points: 104,
            accepted: 100,
            progress_clamped: true,
            ..InputReport::default()
        },
        timing: TickTiming {
            release_ns: u64::MAX,
            start_ns: 5,
            end_ns: 6,
            missed: true,
            skipped: 2,
        },
        faults: Faults {
            received: 9,
            accepted: 8,
            ..Faults::default()
        },
    }
}

/// Equal bit for bit (`Debug` prints every `f32` so that distinct values differ; NaN as NaN).
fn same<T: std::fmt::Debug>(a: &T, b: &T) -> bool {
    format!("{a:?}") == format!("{b:?}")
}

#[test]
fn a_recording_reads_back_bit_for_bit() {
    let dir = Scratch::new("record-round-trip");
    let path = dir.path("r.mcap");
    let frames = awkward_frames();
    let alarm = Alarm {
        tick: 2,
        seq: 2,
        relationship: 1,
        ratio: 1.5,
    };
    let ticks = [tick_record(1, None), tick_record(2, Some(alarm))];
    let alarms = [AlarmRecord {
        episode: Some(3),
        alarm,
        stamp_ns: 1234,
        relationship: "gripper-bowl".into(),
    }];
    let mut recorder = Recorder::create(&path, &pickplace::TASK).unwrap();
    for f in &frames {
        recorder.frame(&f.as_tap(), f.log_time_ns);
    }
    for (i, t) in ticks.iter().enumerate() {
        recorder.tick(t, 5_000 + i as u64);
    }
    recorder.alarm(&alarms[0], 5_001);
    let summary = recorder.finish().unwrap();
    let clouds = pickplace::ENTITIES as u64 + 1;
    assert_eq!(
        (
            summary.frames,
            summary.ticks,
            summary.alarms,
            summary.point_clouds
        ),
        (3, 2, 1, 3 * clouds)
    );
    // The second frame's pose is not finite: no pose message for it.
    assert_eq!(summary.poses, 2);
    assert_eq!(summary.messages, 3 + 2 + 1 + 3 * clouds + 2);
    assert_eq!(summary.bytes, std::fs::metadata(&path).unwrap().len());
    assert_eq!(summary.dropped, 0);

    let recording = record::read_recording(&path).unwrap();
    assert_eq!(recording.task, "pickplace");
    assert_eq!(recording.spec_hash, pickplace::SPEC_HASH);
    let names: Vec<&str> = pickplace::TASK
        .relationships
        .iter()
        .map(|r| r.name)
        .collect();
    assert_eq!(recording.relationships, names);
    assert_eq!(recording.entities.len(), pickplace::ENTITIES);
    assert_eq!(recording.frames.len(), 3);
    for (read, written) in recording.frames.iter().zip(&frames) {
        assert!(same(read, written), "{read:?}\n{written:?}");
    }
    // Points keep every bit, the NaN's payload too.
    assert_eq!(recording.frames[1].points[0].xyz[0].to_bits(), 0x7fc0_1234);
    assert_eq!(recording.frames[1].points[2].entity, 77);
    assert!(same(&recording.ticks, &ticks.to_vec()));
    assert_eq!(recording.alarms, alarms);
}

/// An MCAP file of `messages` (topic, data) with the `rafail.task` metadata of pickplace when
/// `metadata` says so.
fn handmade(path: &Path, metadata: bool, messages: &[(&str, &[u8])]) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut writer = mcap::WriteOptions::new()
        .compression(None)
        .create(file)
        .unwrap();
    if metadata {
        let names: Vec<&str> = pickplace::TASK
            .relationships
            .iter()
            .map(|r| r.name)
            .collect();
        writer
            .write_metadata(&mcap::records::Metadata {
                name: "rafail.task".into(),
                metadata: BTreeMap::from([
                    ("task".into(), "pickplace".into()),
                    ("spec_hash".into(), format!("{:016x}", pickplace::SPEC_HASH)),
                    ("entities".into(), "[]".into()),
                    (
                        "relationships".into(),
                        serde_json::to_string(&names).unwrap(),
                    ),
                ]),
            })
            .unwrap();
    }
    let schema = writer.add_schema("x", "jsonschema", b"{}").unwrap();
    for (i, (topic, data)) in messages.iter().enumerate() {
        let channel = writer
            .add_channel(schema, topic, "json", &BTreeMap::new())
            .unwrap();
        writer
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence: i as u32,
                    log_time: i as u64,
                    publish_time: i as u64,
                },
                data,
            )
            .unwrap();
    }
    writer.finish().unwrap();
}

fn read_error(path: &Path) -> String {
    record::read_recording(path).unwrap_err().0
}

#[test]
fn hostile_recordings_are_refused_with_what_is_wrong() {
    let dir = Scratch::new("record-hostile");
    let path = dir.path("r.mcap");

    std::fs::write(&path, b"").unwrap();
    let err = read_error(&path);
    assert!(err.contains("the file is empty, not a recording"), "{err}");

    std::fs::write(&path, b"this is not an MCAP file at all").unwrap();
    let err = read_error(&path);
    assert!(err.contains("not an MCAP file"), "{err}");

    // A good recording cut short (a node killed before the recorder finished).
    let mut recorder = Recorder::create(&path, &pickplace::TASK).unwrap();
    for f in awkward_frames() {
        recorder.frame(&f.as_tap(), f.log_time_ns);
    }
    recorder.finish().unwrap();
    let whole = std::fs::read(&path).unwrap();
    std::fs::write(&path, &whole[..whole.len() * 2 / 3]).unwrap();
    let err = read_error(&path);
    assert!(err.contains("the recording was cut short"), "{err}");

    // An MCAP file of another tool.
    handmade(&path, false, &[("/camera/points", b"{}")]);
    let err = read_error(&path);
    assert!(
        err.contains("no `rafail.task` metadata record (the task's name and spec hash)"),
        "{err}"
    );

    let report = serde_json::to_vec(&serde_json::json!({ "tick": 1 })).unwrap();
    handmade(
        &path,
        true,
        &[("/other/topic", b"not json"), ("/rafail/report", &report)],
    );
    let err = read_error(&path);
    assert!(
        err.contains("message 0 on /rafail/report (channel 2) does not parse: missing field"),
        "{err}"
    );
    handmade(&path, true, &[("/rafail/observation", b"{\"seq\": ")]);
    let err = read_error(&path);
    assert!(
        err.contains("message 0 on /rafail/observation (channel 1) does not parse: EOF"),
        "{err}"
    );

    // More points announced than the data holds.
    let bad = serde_json::json!({
        "episode": 1, "seq": 1, "stamp_ns": 0, "ee_position": [0, 0, 0],
        "ee_orientation": [0, 0, 0, 1], "gripper": 0, "progress": null, "importance": null,
        "point_count": 2, "points_xyz": "AAAAAAAAAAAAAAAA", "points_entity": "AAA=",
    });
    handmade(
        &path,
        true,
        &[("/rafail/observation", &serde_json::to_vec(&bad).unwrap())],
    );
    let err = read_error(&path);
    assert!(
        err.contains("point_count 2 does not match points_xyz (12 bytes, 12 a point)"),
        "{err}"
    );

    // Too large to read (a sparse file: no disk used).
    let file = std::fs::File::create(&path).unwrap();
    if file.set_len(record::MAX_RECORDING_BYTES + 1).is_ok() {
        let err = read_error(&path);
        assert!(err.contains("more than the 4294967296 (4 GiB)"), "{err}");
    }
    drop(file);

    // A tap whose node never started.
    let tap = RecorderTap::create(&dir.path("never.mcap")).unwrap();
    let err = tap.finish().unwrap_err().0;
    assert!(err.contains("the node never started"), "{err}");
    let err = RecorderTap::create(&dir.path("no/such/folder/r.mcap"))
        .unwrap_err()
        .0;
    assert!(err.contains("cannot create the recording"), "{err}");
}

/// The interpreter with `mcap`, or `None` (after saying why) when there is none and Python is
/// not required.
fn python_with_mcap() -> Option<PathBuf> {
    crate::python::python_with(
        "import mcap.reader",
        "mcap",
        "crates/rafail-node/tests/python/requirements.txt",
        "the Python half of the recording test",
    )
}

/// What `read_mcap.py` prints for `path`.
fn read_with_python(python: &Path, path: &Path) -> Value {
    let out = Command::new(python)
        .arg(crate::python::workspace().join("crates/rafail-node/tests/python/read_mcap.py"))
        .arg(path)
        .output()
        .expect("run read_mcap.py");
    assert!(
        out.status.success(),
        "read_mcap.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("read_mcap.py prints JSON")
}

#[test]
fn a_nodes_recording_reads_in_python_and_replays_to_the_same_alarm() {
    let dir = Scratch::new("record-node");
    let store = dir.path("episodes.zarr");
    write_store(&store, &[(5, Some(2))]);
    let path = dir.path("node.mcap");
    let tap = RecorderTap::create(&path).unwrap();
    let published = Arc::new([AtomicU64::new(0), AtomicU64::new(0)]);
    let counted = published.clone();
    let hooks = Hooks {
        taps: vec![tap.clone()],
        on_publish: Some(Box::new(move |summary, _| {
            let i = usize::from(summary.kind == Kind::Alarm);
            counted[i].fetch_add(1, Ordering::Relaxed);
        })),
        ..Hooks::default()
    };
    let port = free_port();
    let node = start_node(&peer_config("rec", port, Some(50.0)), hooks);
    let config = ReplayConfig {
        robot: "rec".to_owned(),
        zenoh: ZenohSettings::loopback(Mode::Peer, None, Some(port)),
        labels: Labels::Store,
        lockstep: true,
        wait_for_node: TIMEOUT,
        ..ReplayConfig::default()
    };
    let outcome = replay::replay(&store, 0, None, &config).unwrap();
    let alarm = outcome.alarm.clone().expect("the episode fails");
    assert_eq!(alarm.step, 2);
    let node_summary = node.stop().unwrap();
    let summary = tap.finish().unwrap();
    assert_eq!(summary.dropped, 0);

    // (a) In Rust: every accepted observation, every published report, the one alarm.
    let recording = record::read_recording(&path).unwrap();
    assert_eq!(recording.frames.len() as u64, node_summary.faults.accepted);
    assert_eq!(recording.frames.len(), 5);
    assert_eq!(
        recording.ticks.len() as u64,
        published[0].load(Ordering::Relaxed)
    );
    assert_eq!(
        (summary.frames, summary.ticks, summary.alarms),
        (5, recording.ticks.len() as u64, 1)
    );
    assert_eq!(recording.alarms.len(), 1);
    assert_eq!(recording.alarms[0].relationship, alarm.relationship);
    assert_eq!(recording.alarms[0].alarm.seq, alarm.alarm.seq);
    // The frames are what the replay sent: the store's labels, seq = step + 1.
    for (step, f) in recording.frames.iter().enumerate() {
        assert_eq!((f.episode, f.seq), (Some(0), step as u64 + 1));
        let imp = if step >= 2 { 0.9 } else { 0.0 };
        assert_eq!(f.importance.as_deref(), Some(&[imp; R][..]));
        assert_eq!(f.points.len(), 104);
    }

    // (b) In Foxglove's Python library: the same counts, a report it decodes.
    if let Some(python) = python_with_mcap() {
        let read = read_with_python(&python, &path);
        let counts = &read["counts"];
        let count = |topic: &str| counts[topic].as_u64().unwrap_or(0);
        assert_eq!(count("/rafail/observation"), 5, "{read}");
        assert_eq!(count("/rafail/report"), recording.ticks.len() as u64);
        assert_eq!(count("/rafail/alarm"), 1);
        for e in pickplace::TASK.entities {
            assert_eq!(count(&format!("/rafail/points/{}", e.name)), 5, "{read}");
        }
        assert_eq!(count("/rafail/points/background"), 5);
        assert_eq!(
            read["statistics"], read["counts"],
            "the summary's statistics"
        );
        assert_eq!(
            read["schemas"]["/rafail/points/background"],
            serde_json::json!(["foxglove.PointCloud", "jsonschema", "json"])
        );
        let task = &read["metadata"]["rafail.task"];
        assert_eq!(task["task"], "pickplace");
        assert_eq!(task["spec_hash"], format!("{:016x}", pickplace::SPEC_HASH));
        let report = &read["report"]["relationships"];
        let relationships = report.as_array().expect("a decoded report");
        assert_eq!(relationships.len(), pickplace::TASK.relationships.len());
        assert!(
            relationships
                .iter()
                .all(|r| r["score"].as_f64().is_some_and(f64::is_finite)),
            "{report}"
        );
        let cloud = &read["cloud"];
        assert_eq!(cloud["frame_id"], "base");
        assert_eq!(cloud["remainder"], 0);
        assert_eq!(cloud["fields"][2]["name"], "z");
        assert_eq!(cloud["fields"][2]["type"], 7, "FLOAT32");
        assert!(cloud["points"].as_u64().unwrap() > 0);
    }

    // (c) Replayed into a fresh node: the same alarm.
    let port = free_port();
    let node = start_node(&peer_config("rec2", port, Some(50.0)), Hooks::default());
    let again = replay::replay_recording(
        &path,
        None,
        &ReplayConfig {
            robot: "rec2".to_owned(),
            zenoh: ZenohSettings::loopback(Mode::Peer, None, Some(port)),
            labels: Labels::Estimator,
            ..config
        },
    )
    .unwrap();
    assert!(again.completed);
    assert_eq!((again.sent, again.episode_id, again.timeouts), (5, 0, 0));
    let replayed = again.alarm.expect("the recording fails too");
    assert_eq!(
        (replayed.step, &replayed.relationship),
        (alarm.step, &alarm.relationship)
    );
    node.stop().unwrap();

    // Another episode, another spec: clear errors, before any node is needed.
    let err = replay::replay_recording(&path, Some(9), &ReplayConfig::default())
        .unwrap_err()
        .0;
    assert!(
        err.contains("no observations of episode 9 (its episodes: 0)"),
        "{err}"
    );
}

#[test]
fn frames_of_any_size_fill_observations_with_their_own_labels() {
    let mut frames = awkward_frames();
    frames[0].episode = Some(3);
    frames[2].episode = Some(3);
    frames[2].points = frames[0].points[..7].to_vec();
    let recording = record::Recording {
        task: "pickplace".into(),
        spec_hash: pickplace::SPEC_HASH,
        entities: Vec::new(),
        relationships: Vec::new(),
        frames,
        ticks: Vec::new(),
        alarms: Vec::new(),
    };
    let episode = replay::EpisodeFrames::from_recording(&recording, None).unwrap();
    assert!(episode.carries_own_labels());
    assert_eq!((episode.steps(), episode.episode()), (3, Some(3)));
    assert_eq!(
        (0..3).map(|s| episode.points_at(s)).collect::<Vec<_>>(),
        [104, 104, 7]
    );
    let mut o = Box::<Obs>::default();
    // Labels as recorded, whatever `labels` says; seq and stamps numbered anew.
    episode.fill(1, 100, Labels::Estimator, &mut o);
    assert_eq!((o.seq, o.stamp_ns), (2, 100));
    assert!(o.progress.is_some_and(f32::is_nan));
    assert_eq!(o.importance.unwrap()[1], 1.0 / 3.0);
    assert_eq!(o.points[0].xyz[0].to_bits(), 0x7fc0_1234);
    assert_eq!(o.gripper, f32::INFINITY);
    episode.fill(2, 100, Labels::Store, &mut o);
    assert_eq!((o.points.len(), o.progress, o.importance), (7, None, None));
    // The first run of an episode only: a frame whose seq is not above the last ends it.
    let mut rerun = recording.clone();
    rerun.frames[2].seq = 1;
    let episode = replay::EpisodeFrames::from_recording(&rerun, Some(3)).unwrap();
    assert_eq!(episode.steps(), 2);
    let err = replay::EpisodeFrames::from_recording(&recording, Some(4))
        .unwrap_err()
        .0;
    assert!(
        err.contains("no observations of episode 4 (its episodes: 3)"),
        "{err}"
    );
}
