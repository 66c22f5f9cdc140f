//! The core builds without `std` and without `alloc`: the library is `#![no_std]`, nothing
//! outside the `std` feature (or a unit-test module) names `std`, nothing names `alloc`, and a
//! nested `cargo build --no-default-features` of the library succeeds (a `no_std` crate that
//! reached for `std` would not compile there).

use std::path::{Path, PathBuf};
use std::process::Command;

fn crate_dir() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            sources(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

#[test]
fn sources_name_std_only_behind_the_feature_and_never_alloc() {
    let lib = std::fs::read_to_string(crate_dir().join("src/lib.rs")).unwrap();
    assert!(
        lib.lines().any(|l| l.trim() == "#![no_std]"),
        "lib.rs is #![no_std]"
    );
    let mut files = Vec::new();
    sources(&crate_dir().join("src"), &mut files);
    assert!(files.len() > 10);
    for file in files {
        let text = std::fs::read_to_string(&file).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        for (n, line) in lines.iter().enumerate() {
            let code = line.split("//").next().unwrap();
            assert!(
                !code.contains("extern crate alloc") && !code.contains("alloc::"),
                "{}:{}: the core must not use alloc",
                file.display(),
                n + 1
            );
            if code.contains("extern crate std") {
                let gated = lines[n.saturating_sub(3)..n].iter().any(|l| {
                    let l = l.trim();
                    l == "#[cfg(feature = \"std\")]" || l == "#[cfg(test)]"
                });
                assert!(
                    gated,
                    "{}:{}: `extern crate std` outside the std feature",
                    file.display(),
                    n + 1
                );
            }
        }
    }
}

#[test]
fn the_library_builds_without_default_features() {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let target = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("no-std-build");
    let output = Command::new(cargo)
        .current_dir(crate_dir().parent().unwrap())
        .args([
            "build",
            "-p",
            "firmware-like-runtime",
            "--lib",
            "--no-default-features",
            "--offline",
            "--target-dir",
        ])
        .arg(&target)
        .env_remove("CARGO_TARGET_DIR")
        .output()
        .expect("cargo runs");
    assert!(
        output.status.success(),
        "no_std build failed:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
}
