//! Builds the root crate in a nested cargo (own target directory under CARGO_TARGET_TMPDIR) to
//! check what only a real build shows: a bad spec directory fails the build with the spec's
//! `file:line` messages, and a one-task build holds only that task's tables.
//!
//! Both tests share one nested target directory (the dependencies are compiled once), so they
//! take turns through `NESTED_BUILD`.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::Mutex;

static NESTED_BUILD: Mutex<()> = Mutex::new(());

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// `cargo check -p rafail --lib` with the given environment, in the nested target directory.
fn check_root_crate(env: &[(&str, &str)], extra: &[&str]) -> Output {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let target = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("nested-spec-build");
    let mut command = Command::new(cargo);
    command
        .current_dir(root())
        .args([
            "check",
            "-p",
            "rafail",
            "--lib",
            "--offline",
            "--target-dir",
        ])
        .arg(&target)
        .args(extra)
        .env_remove("RAFAIL_SPEC_DIR")
        .env_remove("RAFAIL_TASKS")
        .env_remove("CARGO_TARGET_DIR");
    for (key, value) in env {
        command.env(key, value);
    }
    command.output().expect("cargo runs")
}

#[test]
fn a_bad_spec_directory_fails_the_build_with_file_and_line() {
    let _turn = NESTED_BUILD
        .lock()
        .unwrap_or_else(|poison| poison.into_inner());
    let output = check_root_crate(&[("RAFAIL_SPEC_DIR", "tests/fixtures/bad-spec-dir")], &[]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "the build must fail:\n{stderr}");
    let expected =
        std::fs::read_to_string(root().join("tests/fixtures/bad-spec-dir/expected.stderr"))
            .unwrap();
    for line in expected.lines() {
        assert!(
            stderr
                .lines()
                .any(|printed| printed.starts_with("error: ") && printed.ends_with(line)),
            "missing build error:\n  {line}\nin:\n{stderr}"
        );
    }
}

#[test]
fn a_one_task_build_contains_only_that_task() {
    let _turn = NESTED_BUILD
        .lock()
        .unwrap_or_else(|poison| poison.into_inner());
    let output = check_root_crate(&[("RAFAIL_TASKS", "pickplace")], &["--message-format=json"]);
    assert!(
        output.status.success(),
        "one-task build failed:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    // The build script's OUT_DIR comes from cargo's own report of the run.
    let out_dir = String::from_utf8_lossy(&output.stdout)
        .lines()
        .filter_map(|line| serde_json::from_str::<serde_json::Value>(line).ok())
        .filter(|message| message["reason"] == "build-script-executed")
        .filter(|message| {
            message["package_id"]
                .as_str()
                .is_some_and(|id| id.starts_with("path+") && id.contains("#rafail@"))
        })
        .find_map(|message| message["out_dir"].as_str().map(PathBuf::from))
        .expect("cargo reports the rafail build script");
    let tables = std::fs::read_to_string(out_dir.join("tasks.rs")).unwrap();
    assert!(
        tables.contains("pub mod pickplace {"),
        "pickplace tables missing"
    );
    assert!(tables.contains(
        "pub static TASKS: [&crate::runtime::tables::TaskTable; 1] = [&pickplace::TASK];"
    ));
    assert!(tables.contains("pub const TASK_NAMES: [&str; 1] = [\"pickplace\"];"));
    for other in ["pouring", "uprighting"] {
        assert!(
            !tables.contains(other),
            "a pickplace-only build mentions `{other}`"
        );
    }
}
