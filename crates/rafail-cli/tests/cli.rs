//! The `rafail` binary: `tasks` lists the compiled tasks, `spec check` prints each bad-spec
//! fixture's expected error and exits non-zero, and accepts the shipped specs.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The shipped detector's row name (`RAFAIL (<gate_mode>)`, the compiled specs'), with `what`
/// added inside its parentheses unless empty.
fn detector_row(what: &str) -> String {
    let mode = rafail::pickplace::TASK.detection.gate_mode.as_str();
    let base = format!("RAFAIL ({mode})");
    if what.is_empty() {
        base
    } else {
        rafail_eval::evaluate::variant_name(&base, what)
    }
}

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

/// A fresh, empty scratch directory `name` under the target's temp dir.
fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Runs `rafail args` in `cwd` and asserts that it succeeded (stderr in the message).
fn rafail_ok(args: &[&str], cwd: &Path) -> Output {
    let output = rafail(args, cwd);
    assert!(
        output.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

/// The arguments that write a random pickplace bundle to `m.rafail`.
const RANDOM_PICKPLACE_MODEL: [&str; 6] = [
    "model",
    "random",
    "--task",
    "pickplace",
    "--out",
    "m.rafail",
];

/// `rafail model random --task pickplace --out m.rafail` in `dir`: a bundle for node tests.
fn random_pickplace_model(dir: &Path) {
    rafail_ok(&RANDOM_PICKPLACE_MODEL, dir);
}

/// Sends SIGTERM to `child` (a graceful stop).
#[cfg(unix)]
fn sigterm(child: &std::process::Child) {
    // SAFETY: kill(2) on our own child's pid with a valid signal number.
    let rc = unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
    assert_eq!(rc, 0, "kill(SIGTERM) failed");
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
    // Every task says which calibration rule its thresholds follow.
    let rules = stdout
        .lines()
        .filter(|l| {
            l.contains(", calibration relationship,") || l.contains(", calibration detector,")
        })
        .count();
    assert_eq!(rules, 3, "{stdout}");
    // And how the relationships' evidence combines into the alarm.
    let combined = stdout
        .lines()
        .filter(|l| {
            l.contains("relationships combined by max;")
                || l.contains("relationships combined by sum;")
        })
        .count();
    assert_eq!(combined, 3, "{stdout}");
    // The shipped specs add the progress drop to the sum (README row 42).
    let regression = stdout
        .matches("; the progress drop is one more share of the sum;")
        .count();
    assert_eq!(regression, 3, "{stdout}");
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
fn tasks_shows_the_work_and_memory_of_a_tick() {
    let output = rafail_ok(&["tasks", "--task", "pouring"], &workspace());
    let stdout = String::from_utf8(output.stdout).unwrap();
    let work = stdout
        .lines()
        .find(|l| l.trim_start().starts_with("work per tick"))
        .unwrap_or_else(|| panic!("no work line in:\n{stdout}"));
    assert!(
        work.contains("MFLOP per pair") && work.contains("in all"),
        "{work}"
    );
    assert!(stdout.contains("GFLOP/s sustained"), "{stdout}");
    assert!(stdout.contains("static memory: detector "), "{stdout}");
}

#[test]
fn bench_writes_a_timing_certificate() {
    let dir = scratch("bench-certificate");
    let output = rafail(
        &[
            "bench",
            "--task",
            "pickplace",
            "--level",
            "portable",
            "--ticks",
            "12",
            "--warmup",
            "2",
            "--out",
            "cert.json",
        ],
        &dir,
    );
    let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
    assert!(
        stdout.contains("p99.9") && stdout.contains("deadline 10 ms"),
        "{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let cert: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("cert.json")).unwrap()).unwrap();
    assert_eq!(cert["task"], "pickplace");
    assert_eq!(cert["level"], "portable");
    assert_eq!(cert["ticks"], 12);
    let ms = |key: &str| {
        cert[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} in {cert}"))
    };
    assert!(ms("p50_ms") > 0.0);
    assert!(ms("p50_ms") <= ms("p99_ms") && ms("p99_ms") <= ms("p999_ms"));
    assert!(ms("p999_ms") <= ms("max_ms"));
    assert!((ms("deadline_ms") - ms("max_ms") - ms("margin_ms")).abs() < 1e-9);
    // The verdict, the exit status and the count of late ticks agree.
    let meets = cert["verdict"] == "meets";
    assert_eq!(meets, ms("max_ms") <= ms("deadline_ms"), "{cert}");
    assert_eq!(meets, output.status.success(), "{cert}");
    assert_eq!(meets, cert["ticks_over_deadline"] == 0, "{cert}");
    assert!(
        cert["flop_per_tick"].as_u64().unwrap() > 100_000_000,
        "{cert}"
    );

    // On two threads (the relationships shared with a worker started before the first tick).
    let output = rafail(
        &[
            "bench",
            "--task",
            "pouring",
            "--threads",
            "2",
            "--ticks",
            "3",
            "--warmup",
            "1",
        ],
        &dir,
    );
    let cert: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("rafail-bench-pouring.json")).unwrap(),
    )
    .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&output.stderr)));
    assert_eq!(cert["threads"], 2);
    assert_eq!(
        cert["verdict"] == "meets",
        output.status.success(),
        "{cert}"
    );
}

#[test]
fn bench_calibrate_writes_a_machine_file_that_spec_check_judges_budgets_with() {
    let dir = scratch("bench-calibrate");
    let output = rafail_ok(
        &[
            "bench",
            "--calibrate",
            "--level",
            "portable",
            "--ticks",
            "6",
            "--warmup",
            "1",
            "--out",
            "machine.toml",
        ],
        &dir,
    );
    let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
    for task in ["pickplace", "pouring", "uprighting"] {
        assert!(
            stdout.contains(&format!("calibrate: {task}: p99.9 ")),
            "{stdout}"
        );
    }
    let text = std::fs::read_to_string(dir.join("machine.toml")).unwrap();
    let machine = rafail_spec::machine::parse("machine.toml", &text).unwrap();
    assert_eq!((machine.level.as_str(), machine.threads), ("portable", 1));
    assert!(machine.worst_case_flops > 1e8, "{text}");

    // The shipped specs against that machine: a verdict for every task either way. Against a
    // machine of a fixed 30 GFLOP/s (not derived from this run's speed, which a loaded debug
    // test run makes arbitrary): pouring's 397 MFLOP worst tick (13 ms) misses its 8 ms limit
    // at 128 points per entity and fits at fewer, so the error sits at its points_per_entity
    // line with a value that fits.
    let specs = workspace().join("task-specs");
    let spec_files: Vec<String> = ["pickplace", "pouring", "uprighting"]
        .iter()
        .map(|t| specs.join(format!("{t}.toml")).display().to_string())
        .collect();
    let mut args = vec!["spec", "check", "--machine", "machine.toml"];
    args.extend(spec_files.iter().map(String::as_str));
    let output = rafail(&args, &dir);
    let all = format!(
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    assert_eq!(
        all.matches("budget check: ").count()
            + all
                .matches("budget.points_per_entity: the predicted worst tick")
                .count(),
        3,
        "{all}"
    );
    let slow = text.replace(
        &format!("worst_case_flops = {:e}", machine.worst_case_flops),
        "worst_case_flops = 3e10",
    );
    assert_ne!(slow, text);
    std::fs::write(dir.join("slow.toml"), slow).unwrap();
    args[3] = "slow.toml";
    let output = rafail(&args, &dir);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    let pouring = &spec_files[1];
    let line = std::fs::read_to_string(pouring)
        .unwrap()
        .lines()
        .position(|l| l.starts_with("points_per_entity"))
        .unwrap()
        + 1;
    assert!(
        stderr.contains(&format!(
            "error: {pouring}:{line}: budget.points_per_entity: the predicted worst tick is "
        )),
        "{stderr}"
    );
    assert!(
        stderr.contains("help: lower budget.points_per_entity to at most "),
        "{stderr}"
    );
}

#[test]
fn bench_refuses_bad_options_with_a_reason() {
    let dir = scratch("bench-refusals");
    for (args, expected) in [
        (
            vec!["--task", "pickplace", "--ticks", "0"],
            "--ticks 0: must be 1 to 10000000",
        ),
        (
            vec!["--task", "stacking"],
            "task `stacking` is not compiled into this build",
        ),
        (
            vec!["--task", "pickplace", "--threads", "0"],
            "--threads 0: 0 threads: must be 1 to 64",
        ),
        (
            vec!["--task", "pickplace", "--model", "missing.rafail"],
            "missing.rafail: cannot read",
        ),
    ] {
        let output = rafail(&[&["bench"], args.as_slice()].concat(), &dir);
        assert_eq!(output.status.code(), Some(1), "{args:?}");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(stderr.contains(expected), "{args:?}: {stderr}");
    }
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

/// A quarter-resolution camera keeps the simulation tests fast.
const SMALL_SCENARIO: &str = "[camera]\nwidth = 80\nheight = 72\nfx = 63.0\nfy = 63.0\ncx = 40.0\ncy = 36.0\nrgb_width = 24\nrgb_height = 24\n";

fn tree_bytes(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                out.push((
                    path.strip_prefix(dir).unwrap().to_path_buf(),
                    std::fs::read(&path).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn sim_is_deterministic_and_its_stores_can_be_inspected() {
    let tmp = scratch("cli-sim");
    let scenario = tmp.join("small.toml");
    std::fs::write(&scenario, SMALL_SCENARIO).unwrap();
    let run = |out: &str| {
        let output = rafail(
            &[
                "sim",
                "--task",
                "pickplace",
                "--demos",
                "1",
                "--rollouts",
                "2",
                "--seed",
                "3",
                "--scenario",
                scenario.to_str().unwrap(),
                "--out",
                out,
            ],
            &tmp,
        );
        assert!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
        String::from_utf8(output.stdout).unwrap()
    };
    let stdout = run("a");
    assert!(stdout.contains("a/demos.zarr: 1 episodes"), "{stdout}");
    assert!(stdout.contains("a/rollouts.zarr: 2 episodes"), "{stdout}");
    run("b");
    let (a, b) = (tree_bytes(&tmp.join("a")), tree_bytes(&tmp.join("b")));
    assert!(!a.is_empty());
    assert!(a == b, "same seed, same bytes");

    // Existing stores are not replaced without --force; with it, only the stores are.
    let sim = |out: &str, rollouts: &str, force: bool| {
        let mut args = vec![
            "sim",
            "--task",
            "pickplace",
            "--demos",
            "1",
            "--rollouts",
            rollouts,
            "--seed",
            "3",
            "--scenario",
            scenario.to_str().unwrap(),
            "--out",
            out,
        ];
        if force {
            args.push("--force");
        }
        Command::new(env!("CARGO_BIN_EXE_rafail"))
            .args(args)
            .current_dir(&tmp)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let refused = sim("a", "2", false).wait_with_output().unwrap();
    assert!(!refused.status.success());
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(err.contains("demos.zarr exists; pass --force"), "{err}");
    std::fs::write(tmp.join("a").join("notes.txt"), "mine").unwrap();
    assert!(sim("a", "2", true).wait().unwrap().success());
    assert_eq!(
        std::fs::read(tmp.join("a").join("notes.txt")).unwrap(),
        b"mine"
    );
    let rollouts = tree_bytes(&tmp.join("a").join("rollouts.zarr"));
    // A writer killed mid-way leaves the complete stores as they were, and its half-written
    // store only under `.partial`.
    let mut long = sim("a", "400", true);
    let partial = tmp.join("a").join("rollouts.zarr.partial");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    while !partial.exists() && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    long.kill().unwrap();
    let _ = long.wait();
    assert!(partial.exists(), "the long run got to the rollouts");
    assert!(
        tree_bytes(&tmp.join("a").join("rollouts.zarr")) == rollouts,
        "the complete store is untouched"
    );

    let png = tmp.join("frame.png");
    let output = rafail(
        &[
            "data",
            "inspect",
            "a/demos.zarr",
            "--task",
            "pickplace",
            "--png",
            png.to_str().unwrap(),
            "--step",
            "5",
        ],
        &tmp,
    );
    let stdout = String::from_utf8(output.stdout).unwrap();
    assert!(
        output.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(
        stdout.contains("cylinder") && stdout.contains("episodes"),
        "{stdout}"
    );
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
}

#[test]
fn sim_prints_the_default_scenario_and_rejects_a_bad_one() {
    let output = rafail(&["sim", "--print-scenario"], &workspace());
    assert!(output.status.success());
    let stdout = String::from_utf8(output.stdout).unwrap();
    assert!(
        stdout.contains("[camera]")
            && stdout.contains("width = 320")
            && stdout.contains("[rollouts]"),
        "{stdout}"
    );

    let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("cli-bad-scenario");
    std::fs::create_dir_all(&tmp).unwrap();
    std::fs::write(tmp.join("bad.toml"), "[camera]\nwidht = 3\n").unwrap();
    let output = rafail(&["sim", "--scenario", "bad.toml", "--out", "x"], &tmp);
    assert!(!output.status.success());
    let stderr = String::from_utf8(output.stderr).unwrap();
    assert!(
        stderr.contains("bad.toml") && stderr.contains("widht"),
        "{stderr}"
    );
}

#[test]
fn run_replays_a_store_through_a_bundle_and_refuses_bad_bundles() {
    let tmp = scratch("cli-run");
    std::fs::write(tmp.join("small.toml"), SMALL_SCENARIO).unwrap();
    let ok = |args: &[&str]| rafail_ok(args, &tmp);
    ok(&[
        "sim",
        "--task",
        "pickplace",
        "--demos",
        "1",
        "--rollouts",
        "0",
        "--scenario",
        "small.toml",
        "--out",
        "store",
    ]);
    ok(&[
        "model",
        "random",
        "--task",
        "pickplace",
        "--seed",
        "4",
        "--out",
        "pp.rafail",
    ]);
    ok(&[
        "model",
        "random",
        "--task",
        "pouring",
        "--seed",
        "4",
        "--out",
        "po.rafail",
    ]);

    let jsonl = |labels: &str| {
        let output = ok(&[
            "run",
            "--model",
            "pp.rafail",
            "--data",
            "store/demos.zarr",
            "--format",
            "jsonl",
            "--labels",
            labels,
        ]);
        (
            String::from_utf8(output.stdout).unwrap(),
            String::from_utf8(output.stderr).unwrap(),
        )
    };
    let (first, verdict) = jsonl("estimator");
    let (second, _) = jsonl("estimator");
    assert_eq!(first, second, "replay is deterministic");
    let ticks: Vec<serde_json::Value> = first
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(ticks.len() > 50);
    assert!(ticks.iter().all(|t| t["report"]["status"] == "Evaluated"
        && t["report"]["relationships"].as_array().unwrap().len() == 3));
    assert!(verdict.starts_with("episode 0: "), "{verdict}");
    let (with_store_labels, _) = jsonl("store");
    assert!(with_store_labels.contains("\"importance_source\":\"Policy\""));

    let table = String::from_utf8(
        ok(&[
            "run",
            "--model",
            "pp.rafail",
            "--data",
            "store/demos.zarr",
            "--episode",
            "0",
        ])
        .stdout,
    )
    .unwrap();
    assert!(
        table.contains("gripper-cylinder") && table.contains("episode 0: "),
        "{table}"
    );

    // The timing certificate on the store's recorded frames, with the trained bundle.
    let output = rafail(
        &[
            "bench",
            "--task",
            "pickplace",
            "--model",
            "pp.rafail",
            "--data",
            "store/demos.zarr",
            "--ticks",
            "3",
            "--warmup",
            "0",
            "--out",
            "recorded.json",
        ],
        &tmp,
    );
    let cert: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.join("recorded.json")).unwrap())
            .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&output.stderr)));
    let source = cert["observations"].as_str().unwrap();
    assert!(source.contains("frames of store/demos.zarr"), "{source}");
    let wrong = rafail(
        &["bench", "--task", "pickplace", "--model", "po.rafail"],
        &tmp,
    );
    assert_eq!(wrong.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&wrong.stderr);
    assert!(
        stderr.contains("the bundle is for task `pouring`, not `pickplace`"),
        "{stderr}"
    );

    // A bundle of another task, a damaged bundle, a missing episode.
    let wrong = rafail(
        &["run", "--model", "po.rafail", "--data", "store/demos.zarr"],
        &tmp,
    );
    assert!(!wrong.status.success());
    assert!(
        String::from_utf8_lossy(&wrong.stderr).contains("pouring"),
        "{}",
        String::from_utf8_lossy(&wrong.stderr)
    );
    let mut bytes = std::fs::read(tmp.join("pp.rafail")).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0xff;
    std::fs::write(tmp.join("bad.rafail"), bytes).unwrap();
    let bad = rafail(
        &["run", "--model", "bad.rafail", "--data", "store/demos.zarr"],
        &tmp,
    );
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("bad.rafail"));
    let missing = rafail(
        &[
            "run",
            "--model",
            "pp.rafail",
            "--data",
            "store/demos.zarr",
            "--episode",
            "9",
        ],
        &tmp,
    );
    assert!(String::from_utf8_lossy(&missing.stderr).contains("episode 9 does not exist"));
}

#[test]
fn export_writes_the_onnx_models_and_run_on_onnxruntime_decides_as_native() {
    let tmp = scratch("cli-export");
    std::fs::write(tmp.join("small.toml"), SMALL_SCENARIO).unwrap();
    let run = |args: &[&str]| rafail(args, &tmp);
    let ok = |args: &[&str]| rafail_ok(args, &tmp);
    ok(&[
        "model",
        "random",
        "--task",
        "pickplace",
        "--seed",
        "6",
        "--out",
        "pp.rafail",
    ]);
    let out = ok(&["export", "--model", "pp.rafail", "--out", "onnx"]);
    let printed = String::from_utf8(out.stdout).unwrap();
    for file in [
        "encoder.onnx",
        "rnd_gripper-cylinder.onnx",
        "rnd_gripper-bowl.onnx",
        "rnd_cylinder-bowl.onnx",
        "aux.onnx",
        "manifest.json",
    ] {
        assert!(tmp.join("onnx").join(file).is_file(), "{file} missing");
        assert!(printed.contains(file), "{printed}");
    }
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(tmp.join("onnx/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["task"], "pickplace");
    assert_eq!(manifest["opset"], 17);

    // A damaged bundle is refused by export too.
    let mut bytes = std::fs::read(tmp.join("pp.rafail")).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(tmp.join("bad.rafail"), &bytes).unwrap();
    let refused = run(&["export", "--model", "bad.rafail", "--out", "bad"]);
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("checksum"));

    if !rafail_ort::library_available() {
        assert!(
            std::env::var_os("RAFAIL_REQUIRE_ORT").is_none(),
            "RAFAIL_REQUIRE_ORT is set but there is no onnxruntime library; run `{}`",
            rafail_ort::SETUP
        );
        return;
    }
    ok(&[
        "sim",
        "--task",
        "pickplace",
        "--demos",
        "1",
        "--rollouts",
        "0",
        "--scenario",
        "small.toml",
        "--out",
        "store",
    ]);
    let decisions = |backend: &str| {
        let out = ok(&[
            "run",
            "--model",
            "pp.rafail",
            "--data",
            "store/demos.zarr",
            "--format",
            "jsonl",
            "--backend",
            backend,
        ]);
        let ticks: Vec<(serde_json::Value, serde_json::Value)> = String::from_utf8(out.stdout)
            .unwrap()
            .lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                let fired: Vec<_> = v["report"]["relationships"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|r| r["fired"].clone())
                    .collect();
                (
                    serde_json::Value::Array(fired),
                    v["report"]["alarm"].clone(),
                )
            })
            .collect();
        (ticks, String::from_utf8(out.stderr).unwrap())
    };
    let (native, native_verdict) = decisions("native");
    let (onnx, onnx_verdict) = decisions("ort");
    assert!(native.len() > 50);
    assert_eq!(native, onnx, "per-tick decisions");
    assert_eq!(native_verdict, onnx_verdict);
}

#[test]
fn demo_seeds_summarises_the_replicates_from_their_own_reports() {
    let tmp = scratch("cli-demo-seeds");
    // --seed and --seeds are two answers to one question.
    let both = rafail(&["demo", "--seed", "3", "--seeds", "1,2"], &tmp);
    assert!(!both.status.success());
    assert!(
        String::from_utf8_lossy(&both.stderr).contains("cannot be used with"),
        "{}",
        String::from_utf8_lossy(&both.stderr)
    );
    // One pickplace task, quick, into `reps`: what every run of this test shares.
    let demo_args = |rollouts: &'static str, rest: &[&'static str]| -> Vec<&'static str> {
        let mut args = vec!["demo", "--quick", "--no-baselines", "--task", "pickplace"];
        args.extend(["--rollouts", rollouts, "--out", "reps"]);
        args.extend(rest);
        args
    };
    let out = rafail_ok(
        &demo_args("4", &["--seeds", "1,2,1", "--parallel-seeds", "2"]),
        &tmp,
    );
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(stdout.contains("replicates: "), "{stdout}");
    let csv = std::fs::read_to_string(tmp.join("reps/replicates.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some(
            "method,seed_1,seed_2,mean,ci_low,ci_high,std,min,max,best_on,reference,diff,\
             diff_low,diff_high"
        ),
        "the repeated seed runs once"
    );
    let rows: Vec<Vec<String>> = lines.map(rafail_eval::report::split_csv).collect();
    // The persistence ablation's name has a comma: quoted, and read back whole.
    assert!(
        rows.iter().any(|r| r[0] == detector_row("persistence 3")),
        "{csv}"
    );
    assert!(rows.iter().any(|r| r[0] == detector_row("")), "{csv}");
    // Every per-seed number is that seed's own Overall row in its metrics.csv.
    for (column, seed) in [(1, 1), (2, 2)] {
        let metrics = tmp.join(format!("reps/seed-{seed}/report/metrics.csv"));
        let written = rafail_eval::report::read_metrics_csv(&metrics).unwrap();
        for row in &rows {
            let (_, _, acc) = written
                .iter()
                .find(|(t, m, _)| t == "Overall" && *m == row[0])
                .unwrap_or_else(|| panic!("{} not in {}", row[0], metrics.display()));
            // A few quick rollouts can all succeed (or all fail): no balanced accuracy, n/a.
            match row[column].parse::<f64>() {
                Ok(replicate) => assert!((replicate - acc).abs() < 1e-6, "{row:?} vs {acc}"),
                Err(_) => assert!(row[column] == "n/a" && acc.is_nan(), "{row:?} vs {acc}"),
            }
        }
    }
    for row in &rows {
        if let (Ok(a), Ok(b)) = (row[1].parse::<f64>(), row[2].parse::<f64>()) {
            let mean: f64 = row[3].parse().unwrap();
            assert!((mean - (a + b) / 2.0).abs() < 1e-5, "{row:?}");
            // The bootstrap interval over seeds and rollouts brackets the mean.
            let (lo, hi): (f64, f64) = (row[4].parse().unwrap(), row[5].parse().unwrap());
            assert!(lo <= mean && mean <= hi, "{row:?}");
        }
        // Without baselines there is no reference row to differ from.
        assert_eq!(row[10..], ["", "n/a", "n/a", "n/a"], "{row:?}");
    }
    // Two seeds ran at once: each seed's tables printed whole, the summary in seed order, and
    // the pooled alarms and fresh-demonstration false alarms after the per-seed table.
    for seed in [1, 2] {
        assert_eq!(
            stdout.matches(&format!("== seed {seed}\n")).count(),
            1,
            "{stdout}"
        );
    }
    let md = std::fs::read_to_string(tmp.join("reps/replicates.md")).unwrap();
    assert!(md.contains("| Method | seed 1 | seed 2 |"), "{md}");
    assert!(
        md.contains("## Pooled over the seeds: alarms by kind of rollout"),
        "{md}"
    );
    assert!(md.contains("| pickplace | detector | bundle |"), "{md}");

    // An interrupted run resumed: seed 1 finished (kept, not run again), seed 2 did not (its
    // marker gone: run again from scratch). The tables equal the uninterrupted run's.
    std::fs::remove_file(tmp.join("reps/seed-2/finished.json")).unwrap();
    let resumed = rafail_ok(&demo_args("4", &["--seeds", "1,2", "--resume"]), &tmp);
    let stderr = String::from_utf8_lossy(&resumed.stderr).to_string();
    assert!(
        stderr.contains("== seed 1: finished earlier with these settings, kept"),
        "{stderr}"
    );
    assert!(!stderr.contains("== seed 2: finished earlier"), "{stderr}");
    assert!(tmp.join("reps/seed-2/finished.json").exists());
    let resumed_csv = std::fs::read_to_string(tmp.join("reps/replicates.csv")).unwrap();
    assert_eq!(
        resumed_csv, csv,
        "a resumed run's tables are an uninterrupted run's"
    );
    let resumed_md = std::fs::read_to_string(tmp.join("reps/replicates.md")).unwrap();
    assert_eq!(resumed_md, md, "and so are the pooled tables");
    // Other flags stop a resumed run before any work, and keep what was finished.
    let other = rafail(&demo_args("3", &["--seeds", "1,2", "--resume"]), &tmp);
    let stderr = String::from_utf8_lossy(&other.stderr).to_string();
    assert!(!other.status.success(), "{stderr}");
    assert!(
        stderr.contains("finished with other settings (`rollouts` differs)"),
        "{stderr}"
    );
    assert!(tmp.join("reps/seed-1/finished.json").exists());
    // --resume needs --seeds.
    let refused = rafail(&["demo", "--quick", "--resume", "--out", "reps"], &tmp);
    let stderr = String::from_utf8_lossy(&refused.stderr).to_string();
    assert!(
        !refused.status.success() && stderr.contains("--seeds"),
        "{stderr}"
    );
}

/// `demo --policy`: the rollouts are the learned policy's (its file and training report beside
/// the demonstrations, the store holding its heads), and the tables carry the rows that read
/// it.
#[test]
fn demo_policy_rolls_out_the_learned_policy_and_adds_its_rows() {
    let tmp = scratch("cli-demo-policy");
    let out = rafail(
        &[
            "demo",
            "--quick",
            "--policy",
            "--task",
            "pickplace",
            "--rollouts",
            "3",
            "--out",
            "demo",
        ],
        &tmp,
    );
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "{stdout}{stderr}");
    assert!(
        stderr.contains("pickplace: policy rollouts 3 episodes"),
        "{stderr}"
    );
    for row in [
        &detector_row(""),
        &detector_row("policy heads"),
        "RND (policy)",
        "ACE",
        "FIPER",
        "logpZO (mean)",
    ] {
        assert!(stdout.contains(row), "{row} missing:\n{stdout}");
    }
    let dir = tmp.join("demo/pickplace");
    for file in [
        "policy.rfp",
        "policy.report.json",
        "rollouts.zarr/zarr.json",
    ] {
        assert!(dir.join(file).is_file(), "{file} missing");
    }
    let inspect = rafail_ok(&["data", "inspect", "demo/pickplace/rollouts.zarr"], &tmp);
    let inspect = String::from_utf8_lossy(&inspect.stdout);
    assert!(inspect.contains("policy heads"), "{inspect}");
}

/// The Python interpreter for the repository's scripts: `$RAFAIL_PYTHON`, else the workspace's
/// `.venv/bin/python` when it exists, else `python3`.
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

/// `scripts/offline-rules.py --check` on the demo in `tmp/demo`: its replay of the shipped rule
/// from the records gives the training report's thresholds and every verdict of the detector;
/// with a spec whose averaging differs from the one the run was built with, the check fails and
/// says so. Without an interpreter it prints why and passes, unless `RAFAIL_REQUIRE_PYTHON` is
/// set (CI sets it).
fn offline_rules_replay_the_demo(tmp: &Path) {
    let script = workspace().join("scripts/offline-rules.py");
    let replay = |extra: &[&str]| {
        Command::new(python())
            .arg(&script)
            .arg("demo")
            .arg("--check")
            .args(extra)
            .current_dir(tmp)
            .output()
    };
    let out = match replay(&[]) {
        Ok(out) => out,
        Err(e) if std::env::var_os("RAFAIL_REQUIRE_PYTHON").is_none() => {
            eprintln!("skipping the offline-rules replay: no Python interpreter ({e})");
            return;
        }
        Err(e) => panic!(
            "RAFAIL_REQUIRE_PYTHON is set and {:?} does not run: {e}",
            python()
        ),
    };
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stdout}{stderr}");
    assert!(
        stdout.contains(
            "check: the shipped rule replays the detector's thresholds and all 4 verdicts"
        ),
        "{stdout}"
    );
    // The same records under a longer average than the spec's: not the detector's record.
    let spec = std::fs::read_to_string(workspace().join("task-specs/pickplace.toml")).unwrap();
    let ticks = rafail::pickplace::TASK.detection.evidence_ticks;
    let line = format!("evidence_ticks = {ticks}");
    assert!(spec.contains(&line), "{line} not in the pickplace spec");
    let other = spec.replace(&line, &format!("evidence_ticks = {}", ticks + 2));
    std::fs::create_dir_all(tmp.join("other-specs")).unwrap();
    std::fs::write(tmp.join("other-specs/pickplace.toml"), other).unwrap();
    let out = replay(&["--specs", "other-specs"]).unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("the replay is not the detector's record") && stderr.contains("theta "),
        "{stderr}"
    );
}

#[test]
fn demo_quick_writes_a_consistent_report_and_eval_refuses_calibration_data() {
    let tmp = scratch("cli-demo");
    let run = |args: &[&str]| rafail(args, &tmp);
    let out = run(&[
        "demo",
        "--quick",
        "--task",
        "pickplace",
        "--rollouts",
        "4",
        "--out",
        "demo",
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("Overall") && stdout.contains(&detector_row("")),
        "{stdout}"
    );
    // The Scene ablation and the baselines are rows of the same tables.
    for row in ["Scene", "RND (mean)", "PCA-kmeans (max)", "logpZO (mean)"] {
        assert!(stdout.contains(row), "{row} missing:\n{stdout}");
    }
    assert!(stdout.contains("report: "), "{stdout}");
    let report = tmp.join("demo/report");
    for file in ["episodes.csv", "metrics.csv", "report.md"] {
        assert!(report.join(file).is_file(), "{file} missing");
    }
    for file in [
        "model.rfb",
        "model.untrained-encoder.rfb",
        "fresh-demos.zarr/zarr.json",
        "onnx/encoder.onnx",
        "onnx/manifest.json",
        "training-report/report.json",
    ] {
        assert!(
            tmp.join("demo/pickplace").join(file).is_file(),
            "{file} missing"
        );
    }
    // metrics.csv agrees with the per-episode verdicts in episodes.csv.
    let recomputed =
        rafail_eval::recompute_from_episodes_csv(&report.join("episodes.csv")).unwrap();
    let written = rafail_eval::report::read_metrics_csv(&report.join("metrics.csv")).unwrap();
    assert!(!written.is_empty());
    for (task, method, acc) in &written {
        let (_, _, again) = recomputed
            .iter()
            .find(|(t, m, _)| t == task && m == method)
            .unwrap_or_else(|| panic!("{task}/{method} not in episodes.csv"));
        assert!(
            (acc.is_nan() && again.is_nan()) || (acc - again).abs() < 1e-12,
            "{task}/{method}: {acc} vs {again}"
        );
    }

    offline_rules_replay_the_demo(&tmp);

    // `rafail eval` on the rollouts writes a report; on the calibration demos it is refused.
    let ok = run(&[
        "eval",
        "--model",
        "demo/pickplace/model.rfb",
        "--data",
        "demo/pickplace/rollouts.zarr",
        "--out",
        "eval",
        "--fresh-demos",
        "demo/pickplace/fresh-demos.zarr",
        // The baselines' fit is the demo's (checked there); this run checks the RAFAIL rows.
        "--no-baselines",
    ]);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    // The ablations are recalibrated from the training report's held-out records: `rafail eval`
    // reading them from report.json gives the demo's RAFAIL rows for the task, digit for digit.
    let read = |path: &str| {
        std::fs::read_to_string(tmp.join(path)).unwrap_or_else(|e| panic!("{path}: {e}"))
    };
    let rows = |path: &str| -> Vec<Vec<String>> {
        read(path)
            .lines()
            .map(rafail_eval::report::split_csv)
            .filter(|r| r[0] == "pickplace" && r[1].starts_with("RAFAIL"))
            .collect()
    };
    let evaluated = rows("eval/metrics.csv");
    assert!(evaluated.len() >= 3, "{evaluated:?}");
    // The untrained-encoder variant was found beside the model, as the demo passed it.
    assert!(
        evaluated
            .iter()
            .any(|r| r[1] == detector_row("untrained encoder")),
        "{evaluated:?}"
    );
    assert_eq!(evaluated, rows("demo/report/metrics.csv"));
    // The fresh demonstrations' false alarms, per calibration rule, as the demo measured them.
    let coverage = read("demo/report/coverage.csv");
    for rule in ["relationship", "detector"] {
        assert!(
            coverage
                .lines()
                .map(rafail_eval::report::split_csv)
                .any(|r| r[0] == "pickplace" && r[1] == rule && r[5] == "2"),
            "{coverage}"
        );
    }
    assert_eq!(read("eval/coverage.csv"), coverage);
    let refused = run(&[
        "eval",
        "--model",
        "demo/pickplace/model.rfb",
        "--data",
        "demo/pickplace/demos.zarr",
        "--out",
        "refused",
    ]);
    assert!(!refused.status.success());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(stderr.contains("calibrated on this very store"), "{stderr}");
}

#[test]
fn node_check_config_prints_what_will_be_enforced_and_refuses_an_open_tls_door() {
    let dir = scratch("node-check-config");
    rafail_ok(
        &[
            "model",
            "random",
            "--task",
            "pickplace",
            "--seed",
            "1",
            "--out",
            "pp.rafail",
        ],
        &dir,
    );
    // The lab default: loopback only, no scouting, and the warning says so.
    let out = rafail_ok(&["node", "--model", "pp.rafail", "--check-config"], &dir);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("listen [\"tcp/127.0.0.1:0\"]"), "{text}");
    assert!(text.contains("multicast scouting false"), "{text}");
    assert!(text.contains("security: none"), "{text}");
    // Mutual TLS: the files must exist; then the rules are printed.
    for file in ["ca.pem", "node.pem", "node.key"] {
        std::fs::write(dir.join(file), "placeholder\n").unwrap();
    }
    let toml = "robot = \"ur10e\"\n[zenoh]\nlisten = [\"tls/0.0.0.0:7447\"]\n[security]\nmode = \"tls\"\nca = \"ca.pem\"\ncertificate = \"node.pem\"\nprivate_key = \"node.key\"\npolicy = [\"ur10e-policy\"]\nmonitors = [\"operator-console\"]\n";
    std::fs::write(dir.join("node.toml"), toml).unwrap();
    let out = rafail_ok(
        &[
            "node",
            "--model",
            "pp.rafail",
            "--config",
            "node.toml",
            "--check-config",
        ],
        &dir,
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("security: mutual TLS"), "{text}");
    assert!(
        text.contains(
            "publish on rafail/ur10e/pickplace/obs and rafail/ur10e/pickplace/control: ur10e-policy"
        ),
        "{text}"
    );
    // A tcp/ endpoint beside TLS would be a door without a lock.
    let out = rafail(
        &[
            "node",
            "--model",
            "pp.rafail",
            "--config",
            "node.toml",
            "--listen",
            "tcp/0.0.0.0:7447",
            "--check-config",
        ],
        &dir,
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("endpoint `tcp/0.0.0.0:7447`: mode = \"tls\" accepts only tls/ endpoints"),
        "{err}"
    );
}

#[test]
fn a_closed_stdout_ends_a_command_quietly() {
    use std::os::unix::process::ExitStatusExt;
    // The pipe's read end is closed before the command writes: as in `rafail tasks | head -0`.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let output = Command::new(env!("CARGO_BIN_EXE_rafail"))
        .arg("tasks")
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(
        output.status.signal(),
        Some(13),
        "ended by SIGPIPE, not an exit code: {:?} {stderr}",
        output.status
    );
}

#[test]
fn numeric_flags_have_upper_bounds() {
    let dir = scratch("numeric-bounds");
    for (args, expected) in [
        (
            &["sim", "--rollouts", "999999999999"][..],
            "999999999999 is not in 0..=10000",
        ),
        (
            &["sim", "--threads", "100000"][..],
            "100000 is not in 1..=256",
        ),
        (
            &["sim", "--demos", "-1"][..],
            "invalid value '-1' for '--demos <DEMOS>': -1 is not in 0..=10000",
        ),
        (
            &["sim", "--threads", "-2"][..],
            "invalid value '-2' for '--threads <THREADS>': -2 is not in 1..=256",
        ),
        (
            &["demo", "--rollouts", "999999999999"][..],
            "999999999999 is not in 0..=10000",
        ),
        (
            &["run", "--model", "m", "--data", "d", "--threads", "0"][..],
            "0 is not in 1..=256",
        ),
    ] {
        let out = rafail(args, &dir);
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(expected), "{args:?}: {err}");
        assert!(!dir.join("sim").exists(), "{args:?} wrote output");
    }
    let out = rafail(
        &["node", "--model", "absent.rafail", "--rate-hz", "1e-12"],
        &dir,
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("must be from 0.1 to 10000"), "{err}");
}

#[test]
fn outputs_are_not_replaced_without_force_and_unwritable_ones_fail_first() {
    let dir = scratch("outputs-force");
    let model = RANDOM_PICKPLACE_MODEL;
    rafail_ok(&model, &dir);
    let again = rafail(&model, &dir);
    assert!(!again.status.success());
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(err.contains("m.rafail exists; pass --force"), "{err}");
    rafail_ok(&[&model[..], &["--force", "--seed", "2"]].concat(), &dir);
    // No temporary file is left beside the bundle.
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["m.rafail"], "{names:?}");
    let export = ["export", "--model", "m.rafail", "--out", "onnx"];
    rafail_ok(&export, &dir);
    let again = rafail(&export, &dir);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("onnx exists; pass --force"));
    rafail_ok(&[&export[..], &["--force"]].concat(), &dir);
    // An output below a regular file cannot be created: the commands say so before working
    // (train for its report directory too, not after training).
    std::fs::write(dir.join("file"), "x").unwrap();
    for args in [
        &["train", "--data", "absent.zarr", "--out", "file/m.rafail"][..],
        &[
            "train",
            "--data",
            "absent.zarr",
            "--out",
            "t.rafail",
            "--report",
            "file",
        ][..],
        &[
            "sim",
            "--task",
            "pickplace",
            "--demos",
            "1",
            "--rollouts",
            "1",
            "--out",
            "file/sim",
        ][..],
        &[
            "eval",
            "--model",
            "m.rafail",
            "--data",
            "absent.zarr",
            "--out",
            "file/report",
        ][..],
    ] {
        let out = rafail(args, &dir);
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("exists and is not a directory; help: name a directory"),
            "{args:?}: {err}"
        );
    }
    assert!(!dir.join("t.rafail").exists());
}

#[test]
fn node_output_into_a_closed_pipe_is_dropped_not_a_panic() {
    let dir = scratch("node-closed-stdout");
    random_pickplace_model(&dir);
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let output = Command::new(env!("CARGO_BIN_EXE_rafail"))
        .args(["node", "--model", "m.rafail", "--check-config"])
        .current_dir(&dir)
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(output.status.success(), "{:?} {stderr}", output.status);
}

/// SIGTERM (and Ctrl-C) stop a running node gracefully: it closes its session and prints its
/// summary with the counters, exit status 0; it does not die mid-tick.
#[cfg(unix)]
#[test]
fn node_stops_gracefully_on_sigterm_with_its_summary() {
    let dir = scratch("node-sigterm");
    random_pickplace_model(&dir);
    let mut child = Command::new(env!("CARGO_BIN_EXE_rafail"))
        .args(["node", "--model", "m.rafail", "--robot", "sigterm-test"])
        .current_dir(&dir)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdout = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    // Wait until it runs (its "running until stopped" line), then ask it to stop.
    while !line.contains("running until stopped") {
        line.clear();
        assert!(
            std::io::BufRead::read_line(&mut stdout, &mut line).unwrap() > 0,
            "the node ended before running"
        );
    }
    sigterm(&child);
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut stdout, &mut rest).unwrap();
    let status = child.wait().unwrap();
    assert!(status.success(), "{status:?}: {rest}");
    assert!(rest.contains("stopped after"), "{rest}");
    assert!(rest.contains("received 0"), "{rest}");
}

/// `rafail policy train` on a small demonstration store with a tiny configuration: a policy
/// file `rafail policy info` reads, a JSON report with the losses, no overwrite without
/// `--force`, and a damaged file refused with the reason.
#[test]
fn policy_train_writes_a_policy_and_its_report() {
    let tmp = scratch("cli-policy");
    let scenario = tmp.join("small.toml");
    std::fs::write(&scenario, SMALL_SCENARIO).unwrap();
    let scenario = scenario.to_str().unwrap();
    rafail_ok(
        &[
            "sim",
            "--task",
            "pickplace",
            "--demos",
            "2",
            "--rollouts",
            "0",
            "--seed",
            "5",
            "--scenario",
            scenario,
            "--out",
            "data",
        ],
        &tmp,
    );
    std::fs::write(
        tmp.join("tiny.toml"),
        "points = 32\nhorizon = 4\nexecute = 2\npoint_widths = [16]\nstate_widths = [8]\nembedding = 16\nvelocity_widths = [32]\nbatch = 8\n",
    )
    .unwrap();
    let train = |force: bool| {
        let mut args = vec![
            "policy",
            "train",
            "--data",
            "data/demos.zarr",
            "--out",
            "p.rfp",
            "--config",
            "tiny.toml",
            "--steps",
            "50",
        ];
        if force {
            args.push("--force");
        }
        rafail(&args, &tmp)
    };
    let out = train(false);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("on 2 demonstrations"), "{stdout}");
    assert!(stdout.contains("open-loop chunk RMSE"), "{stdout}");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(tmp.join("p.report.json")).unwrap()).unwrap();
    assert_eq!(report["steps"], 50);
    assert_eq!(report["task"], "pickplace");
    assert!(report["flow_loss"][1].as_f64().unwrap().is_finite());
    let info = rafail_ok(&["policy", "info", "p.rfp"], &tmp);
    let info = String::from_utf8_lossy(&info.stdout);
    assert!(
        info.contains(
            "pickplace policy, 3 relationships; 32 points in the TCP's frame, no absolute position"
        ),
        "{info}"
    );

    let again = train(false);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("pass --force"));
    assert!(train(true).status.success());

    // Closed-loop rollouts of the policy: a store of its own failures, the same bytes for the
    // same seed.
    let rollouts = |out: &str| {
        let output = rafail_ok(
            &[
                "sim",
                "--policy",
                "p.rfp",
                "--rollouts",
                "3",
                "--max-steps",
                "12",
                "--scenario",
                scenario,
                "--seed",
                "4",
                "--out",
                out,
            ],
            &tmp,
        );
        String::from_utf8_lossy(&output.stdout).into_owned()
    };
    let first = rollouts("closed-a");
    assert!(
        first.contains("rollouts.zarr (policy p.rfp): 3 episodes, 36 frames"),
        "{first}"
    );
    rollouts("closed-b");
    let (a, b) = (
        tree_bytes(&tmp.join("closed-a")),
        tree_bytes(&tmp.join("closed-b")),
    );
    assert!(
        !a.is_empty() && a == b,
        "same policy and seed, same rollouts"
    );
    let inspect = rafail_ok(&["data", "inspect", "closed-a/rollouts.zarr"], &tmp);
    let inspect = String::from_utf8_lossy(&inspect.stdout);
    assert!(inspect.contains("episodes       3: "), "{inspect}");
    assert!(inspect.contains("policy heads"), "{inspect}");

    // The detector reads the policy's own heads with --labels policy; a store without them
    // is refused with what it lacks, and the policy's store has no ground truth.
    rafail_ok(
        &[
            "model",
            "random",
            "--task",
            "pickplace",
            "--seed",
            "4",
            "--out",
            "pp.rafail",
        ],
        &tmp,
    );
    let run = |data: &str, labels: &str| {
        rafail(
            &[
                "run",
                "--model",
                "pp.rafail",
                "--data",
                data,
                "--format",
                "jsonl",
                "--labels",
                labels,
            ],
            &tmp,
        )
    };
    let with_heads = run("closed-a/rollouts.zarr", "policy");
    assert!(
        with_heads.status.success(),
        "{}",
        String::from_utf8_lossy(&with_heads.stderr)
    );
    let ticks = String::from_utf8_lossy(&with_heads.stdout);
    assert_eq!(ticks.lines().count(), 36);
    assert!(
        ticks.contains("\"importance_source\":\"Policy\""),
        "{ticks}"
    );
    for (data, labels, expected) in [
        (
            "data/demos.zarr",
            "policy",
            "--labels policy needs data/policy_progress",
        ),
        (
            "closed-a/rollouts.zarr",
            "store",
            "--labels store needs data/progress",
        ),
    ] {
        let refused = run(data, labels);
        assert_eq!(refused.status.code(), Some(1));
        let stderr = String::from_utf8_lossy(&refused.stderr);
        assert!(stderr.contains(expected), "{stderr}");
    }
    let wrong = rafail(
        &[
            "sim", "--policy", "p.rfp", "--task", "pouring", "--out", "x",
        ],
        &tmp,
    );
    assert!(String::from_utf8_lossy(&wrong.stderr).contains("a policy for task `pickplace`"));

    let mut bytes = std::fs::read(tmp.join("p.rfp")).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 1;
    std::fs::write(tmp.join("bad.rfp"), bytes).unwrap();
    let bad = rafail(&["policy", "info", "bad.rfp"], &tmp);
    assert_eq!(bad.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("bad.rfp: checksum mismatch"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
}

/// `rafail eval --policy`: on the closed-loop rollouts of a tiny policy, the rows that read it
/// (the OOD baselines on its embedding, ACE, FIPER, the detector fed by its heads) with
/// well-formed metrics; every other row byte for byte what `eval` without `--policy` writes;
/// a damaged policy file and one without the training report's folds refused before the work.
#[test]
fn eval_with_a_policy_adds_the_rows_that_read_it() {
    let tmp = scratch("cli-eval-policy");
    std::fs::write(tmp.join("small.toml"), SMALL_SCENARIO).unwrap();
    rafail_ok(
        &[
            "sim",
            "--task",
            "pickplace",
            "--demos",
            "4",
            "--rollouts",
            "0",
            "--seed",
            "5",
            "--scenario",
            "small.toml",
            "--out",
            "data",
        ],
        &tmp,
    );
    // Every stage of training, briefly: two folds of two demonstrations.
    std::fs::write(
        tmp.join("train.toml"),
        "[split]\nfolds = 2\n[annotation]\npairs = 40\n[importance]\nsteps = 4\n[progress]\nsteps = 4\n[rnd]\nsteps = 20\n[estimator]\nsteps = 20\n",
    )
    .unwrap();
    rafail_ok(
        &[
            "train",
            "--data",
            "data/demos.zarr",
            "--out",
            "m.rfb",
            "--config",
            "train.toml",
        ],
        &tmp,
    );
    std::fs::write(
        tmp.join("tiny.toml"),
        "points = 32\nhorizon = 4\nexecute = 2\npoint_widths = [16]\nstate_widths = [8]\nembedding = 16\nvelocity_widths = [32]\nbatch = 8\nact_samples = 8\n",
    )
    .unwrap();
    rafail_ok(
        &[
            "policy",
            "train",
            "--data",
            "data/demos.zarr",
            "--out",
            "p.rfp",
            "--config",
            "tiny.toml",
            "--steps",
            "20",
        ],
        &tmp,
    );
    rafail_ok(
        &[
            "sim",
            "--policy",
            "p.rfp",
            "--rollouts",
            "3",
            "--max-steps",
            "12",
            "--scenario",
            "small.toml",
            "--seed",
            "4",
            "--out",
            "closed",
        ],
        &tmp,
    );
    let eval = |out: &str, extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--model",
            "m.rfb",
            "--data",
            "closed/rollouts.zarr",
            "--out",
            out,
            "--no-baselines",
        ];
        args.extend_from_slice(extra);
        rafail(&args, &tmp)
    };
    let with = eval("with", &["--policy", "p.rfp"]);
    assert!(
        with.status.success(),
        "{}",
        String::from_utf8_lossy(&with.stderr)
    );
    let without = eval("without", &[]);
    assert!(without.status.success());
    let read = |path: &str| std::fs::read_to_string(tmp.join(path)).unwrap();
    let heads_row = detector_row("policy heads");
    let policy_rows: [&str; 9] = [
        &heads_row,
        "RND (policy)",
        "PCA-kmeans (policy)",
        "logpZO (policy)",
        "logpZO (policy) + CP band",
        "logpO (policy)",
        "logpO (policy) + CP band",
        "ACE",
        "FIPER",
    ];
    let rows = |path: &str| -> Vec<Vec<String>> {
        read(path)
            .lines()
            .skip(1)
            .map(rafail_eval::report::split_csv)
            .filter(|r| r[0] == "pickplace")
            .collect()
    };
    let with_rows = rows("with/metrics.csv");
    for name in policy_rows {
        let row = with_rows
            .iter()
            .find(|r| r[1] == name)
            .unwrap_or_else(|| panic!("{name} missing: {with_rows:?}"));
        // TP, FP, TN, FN count the 3 rollouts; TPR and FPR are rates, `n/a` where no rollout
        // of the kind exists.
        let counts: Vec<usize> = row[2..6].iter().map(|v| v.parse().unwrap()).collect();
        assert_eq!(counts.iter().sum::<usize>(), 3, "{name}: {row:?}");
        let (failures, successes) = (counts[0] + counts[3], counts[1] + counts[2]);
        for (rate, kind) in row[6..8].iter().zip([failures, successes]) {
            if kind == 0 {
                assert_eq!(rate, "n/a", "{name}: {row:?}");
            } else {
                let rate: f64 = rate.parse().unwrap_or_else(|_| panic!("{name}: {row:?}"));
                assert!((0.0..=1.0).contains(&rate), "{name}: {row:?}");
            }
        }
    }
    // Without --policy, the same rows as before it existed, byte for byte.
    let others: Vec<Vec<String>> = with_rows
        .into_iter()
        .filter(|r| !policy_rows.contains(&r[1].as_str()))
        .collect();
    assert_eq!(others, rows("without/metrics.csv"));
    // The detector fed by the policy's heads says what `rafail run --labels policy` says.
    let run = rafail_ok(
        &[
            "run",
            "--model",
            "m.rfb",
            "--data",
            "closed/rollouts.zarr",
            "--labels",
            "policy",
        ],
        &tmp,
    );
    let run = String::from_utf8_lossy(&run.stdout).into_owned();
    let episodes = read("with/episodes.csv");
    let heads: Vec<Vec<String>> = episodes
        .lines()
        .map(rafail_eval::report::split_csv)
        .filter(|r| r[3] == heads_row)
        .collect();
    assert_eq!(heads.len(), 3, "{episodes}");
    for row in &heads {
        let said = format!("episode {}: ", row[0]);
        let verdict = run
            .lines()
            .find_map(|l| l.strip_prefix(&said))
            .unwrap_or_else(|| panic!("{said} not in {run}"));
        if row[5].is_empty() {
            assert_eq!(verdict, "no alarm", "{row:?}");
        } else {
            assert!(
                verdict.starts_with(&format!("FAILURE at step {} ", row[5])),
                "{row:?}: {verdict}"
            );
        }
    }
    let report = read("with/report.md");
    for text in ["FIPER", "in-sample", "policy heads"] {
        assert!(report.contains(text), "{text} not in report.md");
    }

    let mut bytes = std::fs::read(tmp.join("p.rfp")).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 1;
    std::fs::write(tmp.join("bad.rfp"), bytes).unwrap();
    std::fs::write(
        tmp.join("old.json"),
        r#"{"calibration_episodes":[0,1],"alpha":0.1,"data":"data/demos.zarr"}"#,
    )
    .unwrap();
    for (extra, expected) in [
        (&["--policy", "bad.rfp"][..], "bad.rfp: checksum mismatch"),
        (
            &["--policy", "p.rfp", "--training-report", "old.json"][..],
            "the policy rows are calibrated on the training report's demonstrations and folds",
        ),
    ] {
        let refused = eval("refused", extra);
        assert_eq!(refused.status.code(), Some(1));
        let stderr = String::from_utf8_lossy(&refused.stderr);
        assert!(stderr.contains(expected), "{stderr}");
    }
    assert!(
        !tmp.join("refused/metrics.csv").exists(),
        "refused before the work"
    );
}

/// The driver of the live-page test (`tests/browser/check_page.js`, playwright-core from npm
/// driving Debian's Chromium), or `None` (the test skips) when `bash scripts/setup-browser.sh`
/// has not installed them; with `RAFAIL_REQUIRE_BROWSER` set (CI sets it) that fails instead.
fn page_driver() -> Option<PathBuf> {
    let dir = workspace().join("crates/rafail-cli/tests/browser");
    let chromium = std::env::var_os("RAFAIL_CHROMIUM")
        .map_or_else(|| PathBuf::from("/usr/bin/chromium"), PathBuf::from);
    let node = Command::new("node").arg("--version").output();
    let missing = [
        (!chromium.exists()).then_some("Chromium (/usr/bin/chromium or $RAFAIL_CHROMIUM)"),
        (!dir.join("node_modules/playwright-core").exists()).then_some("playwright-core"),
        (!node.is_ok_and(|o| o.status.success())).then_some("Node.js"),
    ];
    let missing: Vec<&str> = missing.into_iter().flatten().collect();
    if missing.is_empty() {
        return Some(dir.join("check_page.js"));
    }
    let why = format!(
        "{} not installed; install with `bash scripts/setup-browser.sh`",
        missing.join(", ")
    );
    assert!(
        std::env::var_os("RAFAIL_REQUIRE_BROWSER").is_none(),
        "RAFAIL_REQUIRE_BROWSER is set but {why}"
    );
    eprintln!("skipped: {why}");
    None
}

/// `rafail` with `args` started in `dir`, its stdout piped (and read line by line through the
/// reader returned), its stderr discarded.
fn spawn_rafail(
    args: &[&str],
    dir: &Path,
) -> (
    std::process::Child,
    std::io::BufReader<std::process::ChildStdout>,
) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_rafail"))
        .args(args)
        .current_dir(dir)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let out = std::io::BufReader::new(child.stdout.take().unwrap());
    (child, out)
}

/// A loopback zenoh endpoint on a port that was free a moment ago.
fn free_endpoint() -> String {
    let free = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    format!("tcp/127.0.0.1:{}", free.local_addr().unwrap().port())
}

/// Runs `rafail replay` with `args` and checks that it printed `rafail run`'s `verdict` (the
/// failure line without its episode number); `what` names the verdict in the message.
fn replay_gives_the_verdict(dir: &Path, args: &[&str], verdict: &str, what: &str) {
    let replay = rafail_ok(args, dir);
    let out = String::from_utf8_lossy(&replay.stdout).into_owned();
    assert!(
        out.contains(&verdict.replace("episode 0: ", "")),
        "{what} is rafail run's: {verdict}\n{out}"
    );
}

/// Reads lines of `reader` until one contains `marker`; returns that line.
fn line_with(reader: &mut impl std::io::BufRead, marker: &str, what: &str) -> String {
    let mut line = String::new();
    loop {
        line.clear();
        assert!(
            reader.read_line(&mut line).unwrap() > 0,
            "{what} ended before printing `{marker}`"
        );
        if line.contains(marker) {
            return line.trim_end().to_owned();
        }
    }
}

/// `rafail node --http`: a real browser (headless Chromium) opens the live page before a
/// failing episode is replayed into the node and sees the alarm banner name the relationship
/// `rafail run` reports for that episode, with the score and threshold traces drawn; a second
/// browser that connects after the alarm gets the same state. The screenshot is kept in
/// `target/test-artefacts/live-page.png`.
#[test]
fn live_page_in_a_browser_names_the_relationship_that_rafail_run_reports() {
    let Some(driver) = page_driver() else {
        return;
    };
    let dir = scratch("live-page");
    std::fs::write(dir.join("small.toml"), SMALL_SCENARIO).unwrap();
    rafail_ok(
        &[
            "sim",
            "--task",
            "pickplace",
            "--demos",
            "1",
            "--rollouts",
            "0",
            "--scenario",
            "small.toml",
            "--out",
            "store",
        ],
        &dir,
    );
    // Tiny thresholds: a relationship fires once the store's importance passes the gate.
    let mut bundle = rafail::runtime::bundle::Bundle::random(&rafail::pickplace::TASK, 4);
    bundle.thresholds.iter_mut().for_each(|t| *t = 1e-12);
    std::fs::write(dir.join("m.rafail"), bundle.to_bytes()).unwrap();
    let episode = [
        "--data",
        "store/demos.zarr",
        "--episode",
        "0",
        "--labels",
        "store",
    ];
    let run = rafail_ok(
        &[
            &["run", "--model", "m.rafail", "--record", "run.mcap"][..],
            &episode,
        ]
        .concat(),
        &dir,
    );
    let run_out = String::from_utf8_lossy(&run.stdout).into_owned();
    let verdict = line_with(&mut run_out.as_bytes(), "FAILURE at step", "rafail run");
    let relationship = verdict
        .split("(relationship ")
        .nth(1)
        .and_then(|r| r.split(',').next())
        .expect("a relationship in the verdict")
        .to_owned();

    let listen = free_endpoint();
    let zenoh = ["--robot", "live-page", "--multicast-scouting", "off"];
    let (mut node, mut node_out) = spawn_rafail(
        &[
            &[
                "node",
                "--model",
                "m.rafail",
                "--http",
                "127.0.0.1:0",
                "--listen",
                &listen,
                "--record",
                "node.mcap",
            ][..],
            &zenoh,
        ]
        .concat(),
        &dir,
    );
    let page = line_with(&mut node_out, "live page on ", "rafail node");
    let url = page.split("live page on ").nth(1).unwrap().to_owned();
    line_with(&mut node_out, "running until stopped", "rafail node");
    // Keep reading the node's lines (its printer drops those a full pipe cannot take).
    let node_lines = std::thread::spawn(move || {
        let mut rest = String::new();
        std::io::Read::read_to_string(&mut node_out, &mut rest).map(|_| rest)
    });

    let shot = dir.join("live-page.png");
    let mut browser = Command::new("node")
        .arg(&driver)
        .arg(&url)
        .arg(&shot)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut browser_out = std::io::BufReader::new(browser.stdout.take().unwrap());
    line_with(&mut browser_out, "ready", "the page driver");
    replay_gives_the_verdict(
        &dir,
        &[
            &["replay", "--lockstep", "--connect", &listen][..],
            &episode,
            &zenoh,
        ]
        .concat(),
        &verdict,
        "the node's verdict",
    );
    let mut stdin = browser.stdin.take().unwrap();
    std::io::Write::write_all(&mut stdin, b"done\n").unwrap();
    drop(stdin);
    let seen = line_with(&mut browser_out, "{", "the page driver");
    assert!(browser.wait().unwrap().success(), "the page driver failed");
    sigterm(&node);
    assert!(node.wait().unwrap().success());
    let node_lines = node_lines.join().unwrap().unwrap();
    assert!(node_lines.contains("stopped after"), "{node_lines}");
    assert!(
        node_lines.contains("1 alarm(s) to node.mcap"),
        "{node_lines}"
    );
    // Both recordings hold the episode and the alarm `rafail run` reported.
    for file in ["run.mcap", "node.mcap"] {
        let recording = rafail_node::record::read_recording(&dir.join(file)).unwrap();
        assert_eq!(recording.frames.len(), 100, "{file}: one frame per step");
        assert_eq!(recording.alarms.len(), 1, "{file}");
        assert_eq!(recording.alarms[0].relationship, relationship, "{file}");
    }
    // The node's recording, replayed into a fresh node, gives the same verdict.
    let again = free_endpoint();
    let (mut fresh, mut fresh_out) = spawn_rafail(
        &[
            &["node", "--model", "m.rafail", "--listen", &again][..],
            &zenoh,
        ]
        .concat(),
        &dir,
    );
    line_with(&mut fresh_out, "running until stopped", "the fresh node");
    replay_gives_the_verdict(
        &dir,
        &[
            &[
                "replay",
                "--mcap",
                "node.mcap",
                "--lockstep",
                "--connect",
                &again,
            ][..],
            &zenoh,
        ]
        .concat(),
        &verdict,
        "the recording's verdict",
    );
    sigterm(&fresh);
    assert!(fresh.wait().unwrap().success());

    let seen: serde_json::Value = serde_json::from_str(&seen).unwrap();
    assert_eq!(seen["errors"], serde_json::json!([]), "no script errors");
    for (which, page) in [("live", &seen["live"]), ("late", &seen["late"])] {
        assert_eq!(
            page["relationship"],
            relationship.as_str(),
            "{which}: {page}"
        );
        let banner = page["banner"].as_str().unwrap();
        assert!(
            banner.starts_with(&format!("ALARM: {relationship} fired at ")),
            "{which}: {banner}"
        );
        assert_eq!(
            page["fired_cards"],
            serde_json::json!([relationship]),
            "{which}"
        );
        let traces = page["traces"].as_array().unwrap();
        assert_eq!(
            traces.len(),
            rafail::pickplace::TASK.relationships.len(),
            "{which}"
        );
        // Live at the alarm, a few ticks of the episode; late, all of it.
        let least = if which == "live" { 2 } else { 20 };
        assert!(
            traces.iter().any(|n| n.as_u64().unwrap() >= least),
            "{which}: traces drawn: {traces:?}"
        );
        assert_eq!(
            page["traces"], page["thresholds"],
            "{which}: a threshold beside every score"
        );
        assert!(
            page["scene_points"].as_u64().unwrap() > 50,
            "{which}: the scene's points"
        );
        assert!(
            page["task"].as_str().unwrap().starts_with("pickplace"),
            "{which}"
        );
        assert_eq!(page["deadline_rows"], 7, "{which}");
        assert_eq!(
            page["faults_rows"].as_u64().unwrap() as usize,
            rafail_node::wire::Faults::FIELDS,
            "{which}"
        );
    }
    let png = std::fs::read(&shot).unwrap();
    assert!(png.starts_with(b"\x89PNG"), "a PNG screenshot");
    let artefacts = workspace().join("target/test-artefacts");
    std::fs::create_dir_all(&artefacts).unwrap();
    std::fs::write(artefacts.join("live-page.png"), png).unwrap();
}

/// `rafail node` whose standard output nobody reads for a while (a full pipe): its printer
/// drops lines, counted, instead of blocking the publisher thread, which keeps publishing every
/// report (none dropped) until the node stops.
#[test]
fn a_node_whose_output_is_not_read_keeps_publishing() {
    let dir = scratch("node-unread-output");
    random_pickplace_model(&dir);
    let mut child = Command::new(env!("CARGO_BIN_EXE_rafail"))
        .args([
            "node",
            "--model",
            "m.rafail",
            "--robot",
            "unread",
            "--rate-hz",
            "400",
            "--max-ticks",
            "6000",
            "--verbose",
        ])
        .current_dir(&dir)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // A line per tick (about 39 bytes): 6000 are 3300 more than a 64 KiB pipe and the node's
    // 1024-line console queue hold (lines drop from about 6.8 s on; read at 12 s, the node
    // stops at 15 s). At 400 Hz the publisher's sixteen queued reports are 40 ms of slack,
    // which a loaded machine's scheduler does not take away (at 1000 Hz, 16 ms, it did once
    // with four busy processes on two cores: 6 reports dropped).
    std::thread::sleep(std::time::Duration::from_secs(12));
    let mut out = String::new();
    std::io::Read::read_to_string(&mut child.stdout.take().unwrap(), &mut out).unwrap();
    assert!(child.wait().unwrap().success());
    let last = out.lines().last().unwrap_or_default();
    assert!(last.starts_with("stopped after 6000 ticks"), "{last}");
    assert!(!last.contains("reports_dropped"), "{last}");
    assert!(
        out.contains(" lines dropped: the output was not read)"),
        "{last}"
    );
}
