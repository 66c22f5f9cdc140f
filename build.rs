//! Compiles `task-specs/` (or `$RAFAIL_SPEC_DIR`) into static tables in `$OUT_DIR/tasks.rs`;
//! with `RAFAIL_MACHINE=FILE` (a machine file from `rafail bench --calibrate`) also checks each
//! task's predicted worst tick against its deadline. All parsing and validation lives in the
//! `rafail-spec` crate; this script only calls it.

use std::path::{Path, PathBuf};

fn main() {
    println!("cargo::rerun-if-env-changed=RAFAIL_SPEC_DIR");
    println!("cargo::rerun-if-env-changed=RAFAIL_TASKS");
    println!("cargo::rerun-if-env-changed=RAFAIL_MACHINE");
    let root = PathBuf::from(
        std::env::var_os("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"),
    );
    let spec_dir = std::env::var_os("RAFAIL_SPEC_DIR")
        .map_or_else(|| root.join("task-specs"), |dir| root.join(dir));
    println!("cargo::rerun-if-changed={}", spec_dir.display());
    let selection = std::env::var("RAFAIL_TASKS").ok();

    let compiled =
        match rafail_spec::compile_dir(&spec_dir, &root, selection.as_deref(), "RAFAIL_TASKS") {
            Ok(compiled) => compiled,
            Err(error) => {
                for line in error.lines() {
                    println!("cargo::error={line}");
                }
                return;
            }
        };
    for file in &compiled.files {
        println!("cargo::rerun-if-changed={}", file.display());
    }
    if let Some(machine) = std::env::var_os("RAFAIL_MACHINE") {
        let shown = PathBuf::from(&machine);
        let path = root.join(&shown);
        println!("cargo::rerun-if-changed={}", path.display());
        match rafail_spec::machine::check_file(&path, &shown.display().to_string(), &compiled.specs)
        {
            Ok(summaries) => {
                for line in summaries {
                    println!("cargo::warning={line}");
                }
            }
            Err(error) => {
                for line in error.lines() {
                    println!("cargo::error={line}");
                }
                return;
            }
        }
    }
    let cfgs: Vec<String> = compiled
        .all_tasks
        .iter()
        .map(|name| rafail_spec::codegen::task_cfg(name))
        .collect();
    println!("cargo::rustc-check-cfg=cfg({})", cfgs.join(", "));
    for spec in &compiled.specs {
        println!(
            "cargo::rustc-cfg={}",
            rafail_spec::codegen::task_cfg(&spec.name)
        );
    }
    let out = Path::new(&std::env::var_os("OUT_DIR").expect("cargo sets OUT_DIR")).join("tasks.rs");
    std::fs::write(&out, compiled.source)
        .unwrap_or_else(|e| panic!("cannot write {}: {e}", out.display()));
}
