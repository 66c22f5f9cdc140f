//! `rafail tasks` and `rafail spec check`.

use std::fmt::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use rafail::TaskTable;
use rafail::runtime::tables::Combine;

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
        let detector_bytes = rafail::with_task!(task.name, t => Some(core::mem::size_of::<t::Detector>()), _ => None);
        describe(&mut out, task, detector_bytes);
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

/// `bytes` in KiB or MiB.
fn bytes(n: u64) -> String {
    if n >= 1 << 20 {
        format!("{:.2} MiB", n as f64 / f64::from(1 << 20))
    } else {
        format!("{:.1} KiB", n as f64 / 1024.0)
    }
}

/// Operations in MFLOP.
fn mflop(n: u64) -> String {
    format!("{:.3} MFLOP", n as f64 / 1e6)
}

/// One task as readable text; `detector_bytes` is the size of its compiled detector (all its
/// weights and buffers) where known.
pub fn describe(out: &mut String, task: &TaskTable, detector_bytes: Option<usize>) {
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
         tick(s), alpha {}, calibration {}, relationships combined by {}; progress {}{}{}; \
         triplet progress tolerance {}",
        d.gate_mode.as_str(),
        d.theta_imp,
        d.evidence_ticks,
        d.persistence_ticks,
        d.alpha,
        d.calibration.as_str(),
        d.combine.as_str(),
        if d.monotone_progress {
            "the episode's running maximum"
        } else {
            "each tick's own"
        },
        match (d.progress_regression, d.combine) {
            (false, _) => "",
            (true, Combine::Sum) => "; the progress drop is one more share of the sum",
            (true, Combine::Max) => "; progress regression rule on",
        },
        if d.progress_regression && d.monotone_progress {
            " (the drop on each tick's own progress)"
        } else {
            ""
        },
        task.training.progress_tolerance
    );
    let cost = rafail::runtime::cost::TickCost::of(task);
    let _ = writeln!(
        out,
        "  work per tick (worst case: every relationship observed, estimator run): encoder {} per \
         pair, RND {} per relationship, estimator {}; {} in all",
        mflop(cost.encoder_per_pair),
        mflop(cost.rnd_per_relationship),
        mflop(cost.estimator),
        mflop(cost.worst_tick())
    );
    let _ = writeln!(
        out,
        "  bound: {:.1} GFLOP/s sustained on the detector's thread meets the {} ms deadline \
         (arithmetic only; `rafail bench` measures a machine)",
        cost.required_per_second(b.deadline_ns) / 1e9,
        ms(b.deadline_ns)
    );
    let weights = rafail::runtime::cost::weight_bytes(task);
    let _ = match detector_bytes {
        Some(size) => writeln!(
            out,
            "  static memory: detector {} (weights {}, the rest buffers and state), no heap",
            bytes(size as u64),
            bytes(weights)
        ),
        None => writeln!(out, "  static memory: weights {}", bytes(weights)),
    };
}

/// Validates spec files like the build does, and with a machine file their budgets as the build
/// does with `RAFAIL_MACHINE`. Exit status 1 when any has an error.
pub fn check_specs(files: &[PathBuf], machine: Option<&Path>) -> ExitCode {
    let mut sources = Vec::with_capacity(files.len());
    let mut failed = false;
    for file in files {
        let shown = file.display().to_string();
        // Bounded like the build's read; a non-UTF-8 byte is reported with its line.
        match rafail_spec::read_spec(file, &shown) {
            Ok(contents) => sources.push((shown, contents)),
            Err(error) => {
                for line in error.to_string().lines() {
                    eprintln!("error: {line}");
                }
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
            if let Some(machine) = machine {
                let shown = machine.display().to_string();
                match rafail_spec::machine::check_file(machine, &shown, &specs) {
                    Ok(summaries) => summaries.iter().for_each(|line| println!("ok: {line}")),
                    Err(error) => {
                        for line in error.lines() {
                            eprintln!("error: {line}");
                        }
                        failed = true;
                    }
                }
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A held progress beside the drop says which progress the drop reads.
    #[test]
    fn a_held_progress_beside_the_drop_is_described() {
        let line = |monotone_progress: bool| {
            let task = TaskTable {
                detection: rafail::runtime::tables::Detection {
                    monotone_progress,
                    ..rafail::uprighting::TASK.detection
                },
                ..rafail::uprighting::TASK
            };
            let mut out = String::new();
            describe(&mut out, &task, None);
            out.lines()
                .find(|l| l.trim_start().starts_with("detection:"))
                .unwrap()
                .to_string()
        };
        assert!(line(false).contains(
            "progress each tick's own; the progress drop is one more share of the sum; triplet"
        ));
        assert!(line(true).contains(
            "progress the episode's running maximum; the progress drop is one more share of the \
             sum (the drop on each tick's own progress); triplet"
        ));
    }
}
