//! `rafail tasks` and `rafail spec check`.

use std::fmt::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use rafail::TaskTable;

/// Prints every compiled task (or the one named `only`).
pub fn list(only: Option<&str>) -> ExitCode {
    let tasks: Vec<&TaskTable> = match only {
        None => rafail::TASKS.to_vec(),
        Some(name) => match rafail::task(name) {
            Some(task) => vec![task],
            None => {
                let names: Vec<&str> = rafail::TASKS.iter().map(|t| t.name).collect();
                return crate::fail(&format!(
                    "task `{name}` is not compiled into this build (compiled: {}); rebuild with RAFAIL_TASKS unset or naming it",
                    names.join(", ")
                ));
            }
        },
    };
    let mut out = String::new();
    for (i, task) in tasks.iter().enumerate() {
        if i > 0 {
            out.push('\n');
        }
        describe(&mut out, task);
    }
    print!("{out}");
    ExitCode::SUCCESS
}

fn widths(widths: &[usize]) -> String {
    widths
        .iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join("/")
}

fn ms(ns: u64) -> String {
    format!("{}", ns as f64 / 1e6)
}

/// One task as readable text.
pub fn describe(out: &mut String, task: &TaskTable) {
    let b = &task.budget;
    let d = &task.detection;
    let _ = writeln!(out, "{}  (spec hash {:016x})", task.name, task.spec_hash);
    let _ = writeln!(out, "  {}", task.description);
    let _ = writeln!(
        out,
        "  rate {} Hz (period {} ms), deadline {} ms per tick",
        task.rate_hz,
        ms(task.period_ns),
        ms(b.deadline_ns)
    );
    let _ = writeln!(out, "  entities:");
    let name_width = task
        .entities
        .iter()
        .map(|e| e.name.len())
        .max()
        .unwrap_or(0);
    for (i, e) in task.entities.iter().enumerate() {
        let _ = writeln!(
            out,
            "    {i}  {:name_width$}  {:14}  \"{}\"",
            e.name,
            e.kind.as_str(),
            e.prompt
        );
    }
    let _ = writeln!(out, "  relationships:");
    let rel_width = task
        .relationships
        .iter()
        .map(|r| r.name.len())
        .max()
        .unwrap_or(0);
    for (i, r) in task.relationships.iter().enumerate() {
        let _ = writeln!(
            out,
            "    {i}  {:rel_width$}  (entities {}, {})",
            r.name, r.a, r.b
        );
    }
    let _ = writeln!(
        out,
        "  budget: {} points/entity ({} per pair, observed from {}), {} points/observation",
        b.points_per_entity,
        b.points_per_pair(),
        b.min_points_per_entity,
        b.observation_points
    );
    let _ = writeln!(
        out,
        "          encoder k={} widths {} shared {} latent {}; RND {} -> {}, FiLM {}; aux {}",
        b.knn_k,
        widths(b.encoder_widths),
        b.shared_width,
        b.latent_dim,
        widths(b.rnd_widths),
        b.rnd_output_dim,
        b.film_width,
        widths(b.aux_widths)
    );
    let _ = writeln!(
        out,
        "  detection: {} (theta_imp {}) averaged over {} tick(s), fires after {} consecutive \
         tick(s), alpha {}, calibration {}; triplet progress tolerance {}",
        d.gate_mode.as_str(),
        d.theta_imp,
        d.evidence_ticks,
        d.persistence_ticks,
        d.alpha,
        d.calibration.as_str(),
        task.training.progress_tolerance
    );
}

/// Validates spec files like the build does. Exit status 1 when any has an error.
pub fn check_specs(files: &[PathBuf]) -> ExitCode {
    let mut sources = Vec::with_capacity(files.len());
    let mut failed = false;
    for file in files {
        let shown = file.display().to_string();
        match std::fs::read_to_string(file) {
            Ok(contents) => sources.push((shown, contents)),
            Err(e) => {
                eprintln!("{shown}: cannot read: {e}; help: check the path");
                failed = true;
            }
        }
    }
    match rafail_spec::parse_sources(&sources) {
        Ok(specs) => {
            for spec in &specs {
                println!(
                    "ok: {}: task `{}`, {} entities, {} relationships, spec hash {:016x}",
                    spec.file,
                    spec.name,
                    spec.entities.len(),
                    spec.relationships.len(),
                    spec.spec_hash()
                );
            }
        }
        Err(errors) => {
            for error in &errors {
                eprintln!("error: {error}");
            }
            eprintln!(
                "{} error{} in {} file{}",
                errors.len(),
                if errors.len() == 1 { "" } else { "s" },
                sources.len(),
                if sources.len() == 1 { "" } else { "s" }
            );
            failed = true;
        }
    }
    if failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    }
}
