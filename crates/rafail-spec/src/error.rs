//! Spec errors: every one names the file, the line, the field, what is wrong and how to fix it.
//!
//! The one-line [`Display`](std::fmt::Display) form is what `build.rs` prints after
//! `cargo::error=` and what `rafail spec check` prints, so both read the same.

use std::fmt;

/// One problem in one spec file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SpecError {
    /// The file as the user should read it (relative to the workspace root or as given).
    pub file: String,
    /// 1-based line of the offending key or value.
    pub line: usize,
    /// Dotted path of the field (`budget.knn_k`, `entities[1].name`), or `TOML syntax`.
    pub field: String,
    /// What is wrong.
    pub message: String,
    /// How to fix it.
    pub help: String,
}

impl fmt::Display for SpecError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}:{}: {}: {}; help: {}",
            self.file, self.line, self.field, self.message, self.help
        )
    }
}

impl std::error::Error for SpecError {}

/// A problem with a set of specs rather than with one field: an unreadable directory, an
/// unknown task in the selection.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum CompileError {
    /// Problems inside spec files.
    Spec(Vec<SpecError>),
    /// A file or directory could not be read.
    Io {
        /// The path as the user should read it.
        path: String,
        /// The operating system's message.
        message: String,
    },
    /// The spec directory holds no `*.toml` file.
    NoSpecs {
        /// The directory as the user should read it.
        dir: String,
    },
    /// The task selection names a task no spec defines.
    UnknownTask {
        /// Where the selection came from (`RAFAIL_TASKS`).
        source: String,
        /// The unknown name.
        name: String,
        /// The tasks the specs define.
        available: Vec<String>,
    },
}

impl CompileError {
    /// Every problem as one line each, in the form printed after `cargo::error=`.
    pub fn lines(&self) -> Vec<String> {
        match self {
            CompileError::Spec(errors) => errors.iter().map(ToString::to_string).collect(),
            other => vec![other.to_string()],
        }
    }
}

impl fmt::Display for CompileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CompileError::Spec(errors) => {
                for (i, error) in errors.iter().enumerate() {
                    if i > 0 {
                        writeln!(f)?;
                    }
                    write!(f, "{error}")?;
                }
                Ok(())
            }
            CompileError::Io { path, message } => write!(
                f,
                "{path}: cannot read: {message}; help: check the path (RAFAIL_SPEC_DIR selects the spec directory)"
            ),
            CompileError::NoSpecs { dir } => write!(
                f,
                "{dir}: no task spec (*.toml) found; help: add a spec (see task-specs/README.md) or point RAFAIL_SPEC_DIR at a directory that has them"
            ),
            CompileError::UnknownTask {
                source,
                name,
                available,
            } => write!(
                f,
                "{source}: no spec defines task `{name}`; help: choose from {} (comma-separated), or unset {source} to build every task",
                available.join(", ")
            ),
        }
    }
}

impl std::error::Error for CompileError {}

/// 1-based line number of byte offset `offset` in `input`.
pub(crate) fn line_of(input: &str, offset: usize) -> usize {
    line_of_bytes(input.as_bytes(), offset)
}

/// [`line_of`] for bytes that may not be UTF-8 (where a file stops being text).
pub(crate) fn line_of_bytes(bytes: &[u8], offset: usize) -> usize {
    let end = offset.min(bytes.len());
    1 + bytes[..end].iter().filter(|&&b| b == b'\n').count()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_are_one_based() {
        let input = "a = 1\nb = 2\n\nc = 3";
        assert_eq!(line_of(input, 0), 1);
        assert_eq!(line_of(input, 6), 2);
        assert_eq!(line_of(input, input.len() - 1), 4);
        assert_eq!(line_of(input, 10_000), 4);
    }

    #[test]
    fn display_is_one_line() {
        let error = SpecError {
            file: "task-specs/x.toml".into(),
            line: 3,
            field: "budget.knn_k".into(),
            message: "is 0".into(),
            help: "use 16".into(),
        };
        assert_eq!(
            error.to_string(),
            "task-specs/x.toml:3: budget.knn_k: is 0; help: use 16"
        );
    }
}
