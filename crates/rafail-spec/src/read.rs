//! Reading the files this crate parses, with a bound: spec files (for `build.rs` through
//! [`compile_dir`](crate::compile_dir) and for `rafail spec check` through [`read_spec`]) and
//! machine files. A path may name something endless (`/dev/zero`, a pipe) or huge, so no file
//! is read past its limit, and text that is not UTF-8 is a `file:line` error, not an I/O one.

use std::io::Read;
use std::path::Path;

use crate::error::{CompileError, FileKind, SpecError, line_of_bytes};

/// Largest spec file read: 1 MiB. The largest valid spec (eight entities with 256-byte prompts,
/// a 2048-byte description, 28 relationships, every budget field) is under 10 KiB, so this
/// leaves room for any amount of comments while bounding the memory and the parse time of one
/// file.
pub const MAX_SPEC_FILE_BYTES: u64 = 1024 * 1024;

/// Why a file could not be read as text.
#[derive(Debug)]
pub(crate) enum ReadError {
    /// The operating system's error.
    Io(std::io::Error),
    /// More than the limit: only the limit and one byte were read.
    TooLarge,
    /// Not UTF-8.
    NotUtf8(Utf8Position),
}

/// Where a file stops being UTF-8.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Utf8Position {
    /// 1-based line of the first invalid byte.
    pub line: usize,
    /// 1-based column, in bytes, of that byte.
    pub column: usize,
    /// The byte.
    pub byte: u8,
}

/// The text of `path`, reading at most `max_bytes` bytes (and one more to tell a file of
/// exactly `max_bytes` from a larger one).
pub(crate) fn read_text(path: &Path, max_bytes: u64) -> Result<String, ReadError> {
    let file = std::fs::File::open(path).map_err(ReadError::Io)?;
    let mut bytes = Vec::new();
    file.take(max_bytes.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(ReadError::Io)?;
    if bytes.len() as u64 > max_bytes {
        return Err(ReadError::TooLarge);
    }
    String::from_utf8(bytes).map_err(|e| {
        let bytes = e.as_bytes();
        let offset = e.utf8_error().valid_up_to();
        let line_start = bytes[..offset]
            .iter()
            .rposition(|&b| b == b'\n')
            .map_or(0, |newline| newline + 1);
        ReadError::NotUtf8(Utf8Position {
            line: line_of_bytes(bytes, offset),
            column: offset - line_start + 1,
            byte: bytes[offset],
        })
    })
}

/// The text of the spec file at `path` (shown as `shown` in messages), at most
/// [`MAX_SPEC_FILE_BYTES`]. Errors print like every other spec error (one line each from
/// [`CompileError::lines`]); a file that is not UTF-8 gets the line of its first invalid byte.
pub fn read_spec(path: &Path, shown: &str) -> Result<String, CompileError> {
    read_text(path, MAX_SPEC_FILE_BYTES).map_err(|error| match error {
        ReadError::Io(e) => CompileError::Io {
            path: shown.to_owned(),
            message: e.to_string(),
        },
        ReadError::TooLarge => CompileError::TooLarge {
            path: shown.to_owned(),
            limit: MAX_SPEC_FILE_BYTES,
            kind: FileKind::Spec,
        },
        ReadError::NotUtf8(at) => CompileError::Spec(vec![SpecError {
            file: shown.to_owned(),
            line: at.line,
            field: "encoding".into(),
            message: format!(
                "byte 0x{:02X} at column {} is not UTF-8; a spec is UTF-8 text, as TOML requires",
                at.byte, at.column
            ),
            help: "save the file as UTF-8 (for example `iconv -f latin1 -t utf-8`)".into(),
        }]),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utf8_position_is_line_and_byte_column() {
        let dir = std::env::temp_dir().join(format!("rafail-read-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("latin1.toml");
        std::fs::write(&file, b"a = 1\nb = \"caf\xe9\"\n").unwrap();
        match read_text(&file, 100) {
            Err(ReadError::NotUtf8(at)) => assert_eq!(
                at,
                Utf8Position {
                    line: 2,
                    column: 9,
                    byte: 0xe9
                }
            ),
            other => panic!("{other:?}"),
        }
        std::fs::write(&file, [b'#'; 100]).unwrap();
        assert!(read_text(&file, 100).is_ok(), "exactly the limit is read");
        assert!(matches!(read_text(&file, 99), Err(ReadError::TooLarge)));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
