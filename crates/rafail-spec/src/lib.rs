//! Task specs for RAFAIL: parsing, validation and planning of the static tables.
//!
//! A task spec (`task-specs/<task>.toml`, schema in `task-specs/README.md`) declares a task's
//! entities, relationships, fixed budget and detection settings. This crate
//!
//! - reads a spec file with a size bound ([`read_spec`]);
//! - parses and validates one spec ([`parse_spec`]), reporting every violated rule as a
//!   [`SpecError`] with file, line, field and a fix;
//! - checks a set of specs and applies a task selection ([`compile_dir`], [`select`]);
//! - computes the stable spec hash ([`hash`]) that ties a trained model to its spec;
//! - renders the tables as Rust source ([`codegen`]) for the root crate's `build.rs`.
//!
//! It is a normal std library so that all of this is unit-tested; `build.rs` only calls it.

pub mod codegen;
pub mod compile;
pub mod error;
pub mod hash;
pub mod machine;
pub mod model;
mod parse;
mod read;

pub use compile::{Compiled, compile_dir, parse_sources, select, spec_files};
pub use error::{CompileError, FileKind, SpecError};
pub use model::{
    BudgetLines, BudgetSpec, DetectionSpec, EntitySpec, RelationshipSpec, TaskSpec, TrainingSpec,
    defaults,
};
pub use parse::parse_spec;
pub use read::{MAX_SPEC_FILE_BYTES, read_spec};
