//! The rules every command follows for what it writes: nothing that exists is replaced without
//! `--force` (and `--force` replaces only what the command itself writes), and an output
//! location is checked for writability before the long work starts, not at the final write.
//! The writes themselves are complete or absent under their real names: bundles and ONNX
//! models through `runtime::files`, episode stores through `<name>.partial` directories.

use std::path::Path;

/// Refuses an existing `path` unless `force`.
pub fn refuse_existing(path: &Path, force: bool) -> Result<(), String> {
    if path.exists() && !force {
        return Err(format!(
            "{} exists; pass --force to replace it (or choose another output path)",
            path.display()
        ));
    }
    Ok(())
}

/// A new output file at `path`: refused if it exists without `force`, and its folder checked
/// for writability (both before any work).
pub fn check_new_file(path: &Path, force: bool) -> Result<(), String> {
    refuse_existing(path, force)?;
    ensure_writable_parent(path)
}

/// Creates `dir` if needed and checks that files can be created in it (a probe file, removed
/// again): an unwritable output fails in a second, not after hours of work.
pub fn ensure_writable_dir(dir: &Path) -> Result<(), String> {
    let dir = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    // `dir` or a directory above it is a file: say which, not "File exists (os error 17)".
    if let Some(file) = dir
        .ancestors()
        .find(|a| !a.as_os_str().is_empty() && a.exists() && !a.is_dir())
    {
        return Err(format!(
            "{}: {} exists and is not a directory; help: name a directory for the output (or \
             remove the file)",
            dir.display(),
            if file == dir {
                "it".to_string()
            } else {
                format!("`{}`", file.display())
            }
        ));
    }
    std::fs::create_dir_all(dir)
        .map_err(|e| format!("{}: cannot create the output directory: {e}", dir.display()))?;
    let probe = dir.join(format!(".rafail-write-probe-{}", std::process::id()));
    std::fs::File::create(&probe).map_err(|e| {
        format!(
            "{}: cannot write into the output directory: {e}",
            dir.display()
        )
    })?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// [`ensure_writable_dir`] for the directory a file `path` goes into.
pub fn ensure_writable_parent(path: &Path) -> Result<(), String> {
    ensure_writable_dir(path.parent().unwrap_or(Path::new(".")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_where_the_output_directory_goes_is_named_as_such() {
        let file = std::env::temp_dir().join(format!("rafail-output-file-{}", std::process::id()));
        std::fs::write(&file, "x").unwrap();
        let err = ensure_writable_dir(&file).unwrap_err();
        assert!(
            err.ends_with(
                ": it exists and is not a directory; help: name a directory for the output (or \
                 remove the file)"
            ),
            "{err}"
        );
        let err = ensure_writable_parent(&file.join("model.rfb")).unwrap_err();
        assert!(err.contains(": it exists and is not a directory"), "{err}");
        let err = ensure_writable_dir(&file.join("a/b")).unwrap_err();
        let expected = format!("`{}` exists and is not a directory", file.display());
        assert!(err.contains(&expected), "{err}");
        std::fs::remove_file(file).unwrap();
    }
}
