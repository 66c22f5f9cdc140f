//! Files other tools and the robot load (bundles, ONNX models) are complete or absent: each is
//! written under a temporary name in its own directory and renamed into place once it is on
//! disk, so a writer killed mid-way leaves at most a stray temporary file, never a truncated
//! file under the real name. A rename within one directory replaces the old file atomically on
//! POSIX file systems.

use std::format;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The temporary name `path` is written under: `.<name>.tmp-<pid>` beside it.
pub fn temporary_path(path: &Path) -> PathBuf {
    let mut name = std::ffi::OsString::from(".");
    name.push(path.file_name().unwrap_or_default());
    name.push(format!(".tmp-{}", std::process::id()));
    path.with_file_name(name)
}

/// Writes `bytes` to `path` through [`temporary_path`] (flushed to disk before the rename); the
/// temporary file is removed when a step fails.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = temporary_path(path);
    let result = (|| {
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_appears_complete_or_not_at_all() {
        let dir = std::env::temp_dir().join(format!("rafail-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("model.rfb");
        std::fs::write(&path, b"old").unwrap();
        write_atomically(&path, b"new bytes").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new bytes");
        assert!(!temporary_path(&path).exists());
        // A failed write (the directory is gone) leaves nothing behind and says why.
        let missing = dir.join("absent").join("model.rfb");
        assert!(write_atomically(&missing, b"x").is_err());
        assert!(!missing.exists());
        std::fs::remove_dir_all(dir).unwrap();
    }
}
