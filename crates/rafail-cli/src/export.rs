//! `rafail export`: a model bundle to ONNX models (encoder, one RND per relationship, estimator)
//! and their `manifest.json` (see `rafail_exporter`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use rafail::runtime::bundle::Bundle;

use crate::fail;

/// Arguments of `rafail export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// Model bundle to export (from `rafail train` or `rafail model random`).
    #[arg(long)]
    model: PathBuf,
    /// Output directory (created): encoder.onnx, rnd_<relationship>.onnx, aux.onnx,
    /// manifest.json.
    #[arg(long)]
    out: PathBuf,
    /// Replace an existing output directory's models.
    #[arg(long)]
    force: bool,
}

/// Runs `rafail export`.
pub fn run(args: &ExportArgs) -> ExitCode {
    match export(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => fail(&e),
    }
}

fn export(args: &ExportArgs) -> Result<(), String> {
    crate::output::refuse_existing(&args.out, args.force)?;
    crate::output::ensure_writable_dir(&args.out)?;
    let model = &args.model;
    let bytes = crate::input::read_bounded(model, crate::input::MAX_MODEL_BYTES, "model bundle")?;
    // Header, version and checksum: a damaged file is refused with the loader's message.
    let bundle = Bundle::from_bytes(&bytes).map_err(|e| format!("{}: {e}", model.display()))?;
    let task = rafail::task(&bundle.task).ok_or_else(|| {
        let names: Vec<&str> = rafail::TASKS.iter().map(|t| t.name).collect();
        format!(
            "{}: the bundle is for task `{}`, which is not compiled into this build (compiled: {}); build with its spec (RAFAIL_TASKS / RAFAIL_SPEC_DIR)",
            model.display(),
            bundle.task,
            names.join(", ")
        )
    })?;
    if bundle.spec_hash != task.spec_hash {
        return Err(format!(
            "{}: the bundle was trained for task `{}` with spec hash {:#018x}, this build compiled `{}` with spec hash {:#018x}; retrain for this spec, or build with the spec the bundle was trained on",
            model.display(),
            bundle.task,
            bundle.spec_hash,
            task.name,
            task.spec_hash
        ));
    }
    let exported =
        rafail_exporter::export(task, &bundle).map_err(|e| format!("{}: {e}", model.display()))?;
    let written = exported
        .write_dir(&args.out)
        .map_err(|e| format!("{}: cannot write: {e}", args.out.display()))?;
    for path in written {
        let size = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
        println!("wrote {} ({size} bytes)", path.display());
    }
    Ok(())
}
