//! Bad-spec fixtures: every `tests/ui/<case>.toml`, read and validated as `build.rs` does,
//! must fail with exactly the error text in `tests/ui/<case>.stderr` (one error per line, as
//! `build.rs` and `rafail spec check` print them). `RAFAIL_BLESS=1 cargo test -p rafail-spec --test ui` rewrites the `.stderr`
//! files after a deliberate message change; review the diff before committing.

use std::path::{Path, PathBuf};

fn ui_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/ui")
}

/// All errors, one per line, as `build.rs` prints them.
fn joined(errors: &[rafail_spec::SpecError]) -> String {
    errors
        .iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join("\n")
}

fn cases() -> Vec<PathBuf> {
    let mut cases: Vec<PathBuf> = std::fs::read_dir(ui_dir())
        .expect("tests/ui exists")
        .map(|entry| entry.expect("readable entry").path())
        .filter(|path| path.extension().is_some_and(|ext| ext == "toml"))
        .collect();
    cases.sort();
    cases
}

#[test]
fn every_bad_spec_fails_with_its_expected_text() {
    let bless = std::env::var_os("RAFAIL_BLESS").is_some();
    let cases = cases();
    assert!(cases.len() >= 30, "fixtures missing: found {}", cases.len());
    let mut mismatches = Vec::new();
    for case in &cases {
        let file = case.file_name().unwrap().to_string_lossy().into_owned();
        // Read as `build.rs` and `rafail spec check` read, so that unreadable files are cases too.
        let actual = match rafail_spec::read_spec(case, &file) {
            Err(error) => error.lines().iter().map(|e| format!("{e}\n")).collect(),
            Ok(contents) => match rafail_spec::parse_spec(&file, &contents) {
                Ok(_) => format!("(no error: {file} is valid)\n"),
                Err(errors) => errors.iter().map(|e| format!("{e}\n")).collect::<String>(),
            },
        };
        let expected_path = case.with_extension("stderr");
        if bless {
            std::fs::write(&expected_path, &actual).unwrap();
            continue;
        }
        let expected = std::fs::read_to_string(&expected_path)
            .unwrap_or_else(|_| panic!("{} has no {}", file, expected_path.display()));
        if actual != expected {
            mismatches.push(format!(
                "{file}\n  expected: {expected}  actual:   {actual}"
            ));
        }
    }
    assert!(
        mismatches.is_empty(),
        "fixtures whose errors changed:\n{}",
        mismatches.join("\n")
    );
}

#[test]
fn every_expected_text_has_its_fixture() {
    for entry in std::fs::read_dir(ui_dir()).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|ext| ext == "stderr") {
            assert!(
                path.with_extension("toml").exists(),
                "{} has no .toml fixture",
                path.display()
            );
        }
    }
}

#[test]
fn shipped_specs_are_valid() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../task-specs");
    let files = rafail_spec::spec_files(&dir, "task-specs").unwrap();
    let sources: Vec<(String, String)> = files
        .iter()
        .map(|f| (f.display().to_string(), std::fs::read_to_string(f).unwrap()))
        .collect();
    let specs =
        rafail_spec::parse_sources(&sources).unwrap_or_else(|errors| panic!("{}", joined(&errors)));
    let names: Vec<&str> = specs.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["pickplace", "pouring", "uprighting"]);
}

#[test]
fn the_schema_readme_example_is_valid() {
    let readme = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../task-specs/README.md"),
    )
    .unwrap();
    let example = readme
        .split("```toml\n")
        .nth(1)
        .and_then(|rest| rest.split("```").next())
        .expect("task-specs/README.md has a ```toml example");
    let spec = rafail_spec::parse_spec("README example", example)
        .unwrap_or_else(|errors| panic!("{}", joined(&errors)));
    assert_eq!(spec.relationships.len(), 1);
    assert_eq!(spec.budget.knn_k, rafail_spec::defaults::KNN_K);
}
