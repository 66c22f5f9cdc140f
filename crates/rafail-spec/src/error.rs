//! Spec errors: every one names the file, the line, the field, what is wrong and how to fix it.
//!
//! The one-line [`Display`](std::fmt::Display) form is what `build.rs` prints after
//! `cargo::error=` and what `rafail spec check` prints, so both read the same. Spec text is
//! hostile input: messages echo it through `echo` (escaped, shortened), and `Display` escapes
//! every part again, so no control character of a file reaches a terminal raw.

use std::borrow::Cow;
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
            escaped(&self.file),
            self.line,
            escaped(&self.field),
            escaped(&self.message),
            escaped(&self.help)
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
    /// A file holds more than the bytes read from one (it may be endless, like `/dev/zero`).
    TooLarge {
        /// The path as the user should read it.
        path: String,
        /// The most bytes read.
        limit: u64,
        /// What the file should have been.
        kind: FileKind,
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
                "{}: cannot read: {}; help: check the path (RAFAIL_SPEC_DIR selects the spec directory)",
                escaped(path),
                escaped(message)
            ),
            CompileError::TooLarge { path, limit, kind } => write!(
                f,
                "{}: cannot read: larger than {limit} bytes, the most read from {}; help: {}",
                escaped(path),
                kind.what(),
                kind.help()
            ),
            CompileError::NoSpecs { dir } => write!(
                f,
                "{}: no task spec (*.toml) found; help: add a spec (see task-specs/README.md) or point RAFAIL_SPEC_DIR at a directory that has them",
                escaped(dir)
            ),
            CompileError::UnknownTask {
                source,
                name,
                available,
            } => {
                let source = escaped(source);
                write!(
                    f,
                    "{source}: no spec defines task `{}`; help: choose from {} (comma-separated), or unset {source} to build every task",
                    echo(name),
                    escaped(&available.join(", "))
                )
            }
        }
    }
}

impl std::error::Error for CompileError {}

/// Which kind of file was refused, for the size-limit message.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FileKind {
    /// A task spec (`task-specs/*.toml`).
    Spec,
    /// A machine file from `rafail bench --calibrate`.
    Machine,
}

impl FileKind {
    fn what(self) -> &'static str {
        match self {
            FileKind::Spec => "a spec file",
            FileKind::Machine => "a machine file",
        }
    }

    fn help(self) -> &'static str {
        match self {
            FileKind::Spec => {
                "a task spec is a few kilobytes of TOML (see task-specs/README.md); check that the path names a spec, not a device, pipe or data file"
            }
            FileKind::Machine => {
                "a machine file from `rafail bench --calibrate` is a few hundred bytes; check the path, or write it again with `rafail bench --calibrate --out FILE`"
            }
        }
    }
}

/// 1-based line number of byte offset `offset` in `input`.
pub(crate) fn line_of(input: &str, offset: usize) -> usize {
    line_of_bytes(input.as_bytes(), offset)
}

/// [`line_of`] for bytes that may not be UTF-8 (where a file stops being text).
pub(crate) fn line_of_bytes(bytes: &[u8], offset: usize) -> usize {
    let end = offset.min(bytes.len());
    1 + bytes[..end].iter().filter(|&&b| b == b'\n').count()
}

/// Most characters of hostile text echoed in a message: every valid name (at most
/// `limits::MAX_NAME_LEN` bytes) and spelling shows whole, a megabyte of garbage does not.
pub(crate) const MAX_ECHO_CHARS: usize = 64;

/// `text` for a message: escaped like [`escaped`] and cut after [`MAX_ECHO_CHARS`] characters.
pub(crate) fn echo(text: &str) -> String {
    echo_at_most(text, MAX_ECHO_CHARS)
}

/// [`echo`] with another length limit (for messages of the TOML parser, which list fields).
pub(crate) fn echo_at_most(text: &str, max_chars: usize) -> String {
    match text.char_indices().nth(max_chars) {
        None => escaped(text).into_owned(),
        Some((cut, _)) => format!("{}... ({} bytes)", escaped(&text[..cut]), text.len()),
    }
}

/// `text` with every character a terminal could act on written as a Rust escape (`\u{1b}`):
/// control characters (ANSI sequences start with ESC) and the bidirectional overrides that
/// reorder what is shown. Everything else, quotes included, stays as written.
pub(crate) fn escaped(text: &str) -> Cow<'_, str> {
    if !text.chars().any(is_unsafe) {
        return Cow::Borrowed(text);
    }
    let mut out = String::with_capacity(text.len() + 8);
    for c in text.chars() {
        if is_unsafe(c) {
            out.extend(c.escape_debug());
        } else {
            out.push(c);
        }
    }
    Cow::Owned(out)
}

/// Control characters and the Unicode bidirectional formatting characters.
pub(crate) fn is_unsafe(c: char) -> bool {
    c.is_control()
        || matches!(c, '\u{61c}' | '\u{200e}' | '\u{200f}' | '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}')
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

    #[test]
    fn display_escapes_control_characters_in_every_part() {
        let hostile = "\u{1b}[2J\u{9b}\r\u{202e}\"ok\"";
        let error = SpecError {
            file: hostile.into(),
            line: 1,
            field: hostile.into(),
            message: hostile.into(),
            help: hostile.into(),
        };
        let shown = r#"\u{1b}[2J\u{9b}\r\u{202e}"ok""#;
        assert_eq!(
            error.to_string(),
            format!("{shown}:1: {shown}: {shown}; help: {shown}")
        );
        let unknown = CompileError::UnknownTask {
            source: "RAFAIL_TASKS".into(),
            name: hostile.into(),
            available: vec!["a\u{7}".into()],
        };
        assert!(!unknown.to_string().chars().any(is_unsafe), "{unknown}");
    }

    #[test]
    fn echo_cuts_long_text_at_a_character() {
        assert_eq!(echo("cup"), "cup");
        let long = "é".repeat(MAX_ECHO_CHARS + 1);
        assert_eq!(
            echo(&long),
            format!("{}... (130 bytes)", "é".repeat(MAX_ECHO_CHARS))
        );
    }
}
