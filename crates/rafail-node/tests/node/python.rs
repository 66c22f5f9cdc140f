//! The Python alarm monitor (`examples/zenoh/alarms.py`, eclipse-zenoh from PyPI) against a
//! node: it subscribes, the node's latch trips, the script prints the alarm and exits.
//!
//! The interpreter is `$RAFAIL_PYTHON`, else the workspace's `.venv/bin/python` when it exists,
//! else `python3`; it needs `pip install -r examples/zenoh/requirements.txt` (done by
//! `bash scripts/setup.sh`). Without it the test prints why and passes, unless
//! `RAFAIL_REQUIRE_PYTHON` is set (CI sets it), then it fails.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use rafail::pickplace;
use rafail_node::config::{Mode, ZenohSettings};

use crate::common::*;

pub(crate) fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn python() -> PathBuf {
    if let Some(python) = std::env::var_os("RAFAIL_PYTHON") {
        return PathBuf::from(python);
    }
    let venv = workspace().join(".venv/bin/python");
    if venv.exists() {
        venv
    } else {
        PathBuf::from("python3")
    }
}

/// The interpreter, or `None` (after saying why) when it cannot run `probe` (an import of
/// `package`, installed from `requirements`) and Python is not required; `test` names the
/// test that skips.
pub(crate) fn python_with(
    probe: &str,
    package: &str,
    requirements: &str,
    test: &str,
) -> Option<PathBuf> {
    let python = python();
    let why = match Command::new(&python).args(["-c", probe]).output() {
        Ok(out) if out.status.success() => return Some(python),
        Ok(out) => format!(
            "`{}` cannot import {package}: {}",
            python.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        ),
        Err(err) => format!("cannot run `{}`: {err}", python.display()),
    };
    let install = format!(
        "install with `bash scripts/setup-python.sh` (or `.venv/bin/pip install -r \
         {requirements}`) or set RAFAIL_PYTHON"
    );
    assert!(
        std::env::var_os("RAFAIL_REQUIRE_PYTHON").is_none(),
        "RAFAIL_REQUIRE_PYTHON is set but {why}; {install}"
    );
    // Straight to stderr, not through `eprintln!`, which the test harness captures: the skip
    // must show in the output of a plain `cargo test`.
    let _ = writeln!(std::io::stderr(), "skipping {test}: {why}; {install}");
    None
}

fn python_with_zenoh() -> Option<PathBuf> {
    python_with(
        "import zenoh; zenoh.Config()",
        "zenoh (eclipse-zenoh)",
        "examples/zenoh/requirements.txt",
        "the Python alarm monitor test",
    )
}

#[test]
fn the_python_alarm_monitor_prints_the_nodes_alarm() {
    let Some(python) = python_with_zenoh() else {
        return;
    };
    let port = free_port();
    let node = start_node(
        &peer_config("py-robot", port, Some(50.0)),
        Default::default(),
    );
    let mut child = Command::new(&python)
        .arg(workspace().join("examples/zenoh/alarms.py"))
        .args(["--mode", "peer", "--no-multicast-scouting"])
        .args(["--connect", &format!("tcp/127.0.0.1:{port}")])
        .args(["--count", "1", "--timeout", "60"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start alarms.py");
    let (lines_tx, lines) = mpsc::channel();
    let stdout = child.stdout.take().unwrap();
    let reader = std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = lines_tx.send(line);
        }
    });
    let Ok(first) = lines.recv_timeout(TIMEOUT) else {
        let _ = child.kill();
        let out = child.wait_with_output().unwrap();
        panic!(
            "alarms.py did not start: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    assert_eq!(first, "listening on rafail/*/*/alarm");
    // The script's subscription reaches the node's session, then the latch trips.
    assert!(
        eventually(TIMEOUT, || node.alarm_has_subscribers()),
        "the node never saw the script's subscription"
    );
    let peer = Peer::new(
        &ZenohSettings::loopback(Mode::Peer, None, Some(port)),
        "py-robot",
    );
    peer.command(rafail_node::wire::Command::Start { episode: 5 });
    for seq in 1..=persistence() {
        peer.put(&observation(seq, Some(0.9)), 5);
        assert!(peer.wait_evaluated(5, seq));
    }
    let alarm = peer.last().report.alarm.expect("the latch tripped");
    let name = pickplace::TASK.relationships[usize::from(alarm.relationship)].name;

    let line = lines
        .recv_timeout(Duration::from_secs(60))
        .expect("alarms.py printed the alarm");
    let status = child.wait().unwrap();
    let _ = reader.join();
    let expected = format!(
        "ALARM robot=py-robot task=pickplace episode=5 relationship={name} ratio={:.3} seq={} tick={}",
        alarm.ratio, alarm.seq, alarm.tick
    );
    assert!(line.starts_with(&expected), "{line}\nexpected: {expected}");
    // The stamp of the observation that tripped the latch (`scene` stamps seq * 1000 ns).
    let stamp = format!(" stamp_ns={}", alarm.seq * 1_000);
    assert!(line.contains(&stamp), "{line}");
    assert!(status.success(), "alarms.py exited with {status}");
    node.stop().unwrap();
}
