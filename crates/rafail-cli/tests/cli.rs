//! The `rafail` binary: `tasks` lists the compiled tasks, `spec check` prints each bad-spec
//! fixture's expected error and exits non-zero, and accepts the shipped specs.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn rafail(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rafail"))
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("the rafail binary runs")
}

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

#[test]
fn tasks_lists_the_three_compiled_tasks() {
    let output = rafail(&["tasks"], &workspace());
    assert!(output.status.success());
    let stdout = String::from_utf8(output.stdout).unwrap();
    for header in [
        "pickplace  (spec hash ",
        "pouring  (spec hash ",
        "uprighting  (spec hash ",
    ] {
        assert!(
            stdout.lines().any(|l| l.starts_with(header)),
            "no `{header}` line in:\n{stdout}"
        );
    }
    for relationship in [
        "gripper-cylinder",
        "cylinder-bowl",
        "ball-bowl",
        "cup-table",
    ] {
        assert!(stdout.contains(relationship), "{relationship} missing");
    }
    assert!(stdout.contains("encoder k=16 widths 64/64/128 shared 256 latent 64"));
}

#[test]
fn tasks_for_one_task_and_an_unknown_task() {
    let output = rafail(&["tasks", "--task", "pouring"], &workspace());
    assert!(output.status.success());
    let stdout = String::from_utf8(output.stdout).unwrap();
    assert!(stdout.starts_with("pouring  (spec hash "));
    assert!(!stdout.contains("uprighting"));

    let output = rafail(&["tasks", "--task", "stacking"], &workspace());
    assert!(!output.status.success());
    let stderr = String::from_utf8(output.stderr).unwrap();
    assert!(
        stderr.contains("task `stacking` is not compiled into this build"),
        "{stderr}"
    );
}

#[test]
fn spec_check_prints_each_fixtures_expected_error() {
    let ui = workspace().join("crates/rafail-spec/tests/ui");
    let mut checked = 0;
    for entry in std::fs::read_dir(&ui).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|ext| ext != "toml") {
            continue;
        }
        let file = path.file_name().unwrap().to_str().unwrap();
        let output = rafail(&["spec", "check", file], &ui);
        assert_eq!(output.status.code(), Some(1), "{file} must fail");
        let stderr = String::from_utf8(output.stderr).unwrap();
        let expected = std::fs::read_to_string(path.with_extension("stderr")).unwrap();
        for line in expected.lines() {
            assert!(
                stderr
                    .lines()
                    .any(|printed| printed == format!("error: {line}")),
                "{file}: expected\n  error: {line}\ngot:\n{stderr}"
            );
        }
        checked += 1;
    }
    assert!(checked >= 30, "only {checked} fixtures");
}

#[test]
fn spec_check_accepts_the_shipped_specs() {
    let output = rafail(
        &[
            "spec",
            "check",
            "task-specs/pickplace.toml",
            "task-specs/pouring.toml",
            "task-specs/uprighting.toml",
        ],
        &workspace(),
    );
    let stdout = String::from_utf8(output.stdout).unwrap();
    assert!(
        output.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert_eq!(stdout.lines().filter(|l| l.starts_with("ok: ")).count(), 3);
}

#[test]
fn spec_check_reports_a_task_defined_twice_and_a_missing_file() {
    let output = rafail(
        &[
            "spec",
            "check",
            "task-specs/pickplace.toml",
            "task-specs/pickplace.toml",
            "task-specs/missing.toml",
        ],
        &workspace(),
    );
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8(output.stderr).unwrap();
    assert!(
        stderr.contains("task `pickplace` is already defined in task-specs/pickplace.toml:"),
        "{stderr}"
    );
    assert!(
        stderr.contains("task-specs/missing.toml: cannot read:"),
        "{stderr}"
    );
}
