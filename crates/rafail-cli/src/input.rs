//! Files the commands read are outside input: each is read with a size limit, so a wrong path
//! (`/dev/zero`, a store's chunk, a disk image) is refused with a message instead of reading
//! until memory runs out.

use std::io::Read;
use std::path::Path;

/// The most a model bundle or a policy file may have (the largest shipped bundle is a few MB).
pub const MAX_MODEL_BYTES: u64 = 256 << 20;
/// The most a TOML configuration (scenario, training or policy settings) may have.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;
/// The most a training report may have (it holds the calibration records).
pub const MAX_REPORT_BYTES: u64 = 256 << 20;

/// The bytes of `path`, refused beyond `max` bytes (`what` names the kind of file).
pub fn read_bounded(path: &Path, max: u64, what: &str) -> Result<Vec<u8>, String> {
    let file =
        std::fs::File::open(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
    let mut bytes = Vec::new();
    file.take(max + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
    if bytes.len() as u64 > max {
        return Err(format!(
            "{}: larger than {max} bytes, more than any {what}; is it the right file?",
            path.display()
        ));
    }
    Ok(bytes)
}

/// [`read_bounded`] of a UTF-8 text file.
pub fn read_text_bounded(path: &Path, max: u64, what: &str) -> Result<String, String> {
    String::from_utf8(read_bounded(path, max, what)?).map_err(|e| {
        format!(
            "{}: not UTF-8 text ({e}); is it the right file?",
            path.display()
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(unix)]
    #[test]
    fn an_endless_file_is_refused_with_its_limit() {
        let err = read_bounded(Path::new("/dev/zero"), 1000, "model bundle").unwrap_err();
        assert_eq!(
            err,
            "/dev/zero: larger than 1000 bytes, more than any model bundle; is it the right file?"
        );
        let err = read_text_bounded(Path::new("/absent/file"), 10, "configuration").unwrap_err();
        assert!(err.starts_with("/absent/file: cannot read: "), "{err}");
    }
}
