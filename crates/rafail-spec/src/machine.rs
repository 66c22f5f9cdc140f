//! Machine files and the build's budget check.
//!
//! `rafail bench --calibrate --out machine.toml` times every compiled task's worst-case tick on
//! one machine and writes the detector's worst-case throughput there: operations per second
//! (as [`TickCost`] counts them, what `rafail tasks` prints) at the slowest task's p99.9 tick
//! time. With `RAFAIL_MACHINE=machine.toml` the build predicts each selected task's worst tick
//! as its operations over that throughput and fails a task whose prediction exceeds
//! `budget.deadline_ms * (1 - budget.deadline_margin)`, with a `file:line` error at the budget
//! field to lower and the largest `points_per_entity` that would fit. Off unless the variable
//! is set.
//!
//! The file format (unknown keys are refused, like in specs):
//!
//! ```toml
//! [machine]
//! cpu = "AMD EPYC"            # informative
//! level = "avx2"              # the kernels' instruction-set level it was measured at
//! threads = 1                 # threads per tick it was measured with
//! worst_case_flops = 4.5e10   # operations per second at the p99.9 tick time (> 0)
//!
//! [[calibrated]]              # one per task measured (informative)
//! task = "pouring"
//! p999_ms = 9.6
//! flops = 4.5e10
//! ```

use std::path::Path;

use firmware_like_runtime::cost::{CostShape, TickCost};
use serde::Deserialize;
use toml::Spanned;

use crate::error::{CompileError, FileKind, SpecError, line_of};
use crate::model::TaskSpec;
use crate::parse::serde_error;
use crate::read::{ReadError, read_text};

/// Largest machine file read (a few hundred bytes in practice).
pub const MAX_MACHINE_FILE_BYTES: u64 = 64 * 1024;
/// Highest throughput accepted (a file claiming more is not a measurement of one machine).
const MAX_FLOPS: f64 = 1e15;

/// A parsed machine file.
#[derive(Clone, Debug, PartialEq)]
pub struct Machine {
    /// The file as shown in messages.
    pub file: String,
    /// CPU model, as recorded.
    pub cpu: String,
    /// Instruction-set level of the measurement.
    pub level: String,
    /// Threads per tick of the measurement.
    pub threads: usize,
    /// Operations per second at the p99.9 tick time.
    pub worst_case_flops: f64,
}

/// One task's predicted worst tick on a machine.
#[derive(Clone, Debug, PartialEq)]
pub struct Prediction {
    /// Task name.
    pub task: String,
    /// Predicted worst tick in nanoseconds.
    pub worst_tick_ns: f64,
    /// The deadline less the margin, in nanoseconds.
    pub limit_ns: f64,
}

impl Prediction {
    /// One line for the build's output.
    pub fn summary(&self, machine: &Machine) -> String {
        format!(
            "budget check: {} predicted worst tick {:.2} ms, limit {:.2} ms (deadline less margin) on {} ({}, {} thread{}; {})",
            self.task,
            self.worst_tick_ns / 1e6,
            self.limit_ns / 1e6,
            machine.cpu,
            machine.level,
            machine.threads,
            if machine.threads == 1 { "" } else { "s" },
            machine.file
        )
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    machine: Spanned<RawMachine>,
    // Read so that a malformed entry is refused; informative otherwise.
    #[serde(default)]
    #[allow(dead_code)]
    calibrated: Vec<RawCalibrated>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMachine {
    cpu: Spanned<String>,
    level: Spanned<String>,
    threads: Spanned<usize>,
    worst_case_flops: Spanned<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)]
struct RawCalibrated {
    task: String,
    p999_ms: f64,
    flops: f64,
}

/// Reads and parses the machine file at `path` (shown as `shown`), at most
/// [`MAX_MACHINE_FILE_BYTES`].
pub fn read(path: &Path, shown: &str) -> Result<Machine, CompileError> {
    let io = |message: String| CompileError::Io {
        path: shown.to_owned(),
        message,
    };
    let text = read_text(path, MAX_MACHINE_FILE_BYTES).map_err(|error| match error {
        ReadError::Io(e) => io(e.to_string()),
        ReadError::TooLarge => CompileError::TooLarge {
            path: shown.to_owned(),
            limit: MAX_MACHINE_FILE_BYTES,
            kind: FileKind::Machine,
        },
        ReadError::NotUtf8(at) => CompileError::Spec(vec![SpecError {
            file: shown.to_owned(),
            line: at.line,
            field: "machine file".into(),
            message: "is not UTF-8 text".into(),
            help: "write it again with `rafail bench --calibrate --out FILE`".into(),
        }]),
    })?;
    parse(shown, &text).map_err(|e| CompileError::Spec(vec![e]))
}

/// Parses a machine file's text.
pub fn parse(file: &str, input: &str) -> Result<Machine, SpecError> {
    let raw: RawFile = toml::from_str(input).map_err(|error| serde_error(file, input, &error))?;
    let m = raw.machine.into_inner();
    let error =
        |span: std::ops::Range<usize>, field: &str, message: String, help: &str| SpecError {
            file: file.to_owned(),
            line: line_of(input, span.start),
            field: format!("machine.{field}"),
            message,
            help: help.into(),
        };
    let flops = *m.worst_case_flops.get_ref();
    if !(flops.is_finite() && flops > 0.0 && flops <= MAX_FLOPS) {
        return Err(error(
            m.worst_case_flops.span(),
            "worst_case_flops",
            format!(
                "is {flops}; it must be a positive measured throughput of at most {MAX_FLOPS:e} operations per second"
            ),
            "measure it with `rafail bench --calibrate --out FILE`",
        ));
    }
    let threads = *m.threads.get_ref();
    if !(1..=firmware_like_runtime::limits::MAX_RELATIONSHIPS).contains(&threads) {
        return Err(error(
            m.threads.span(),
            "threads",
            format!(
                "is {threads}; threads per tick lie in 1..={}",
                firmware_like_runtime::limits::MAX_RELATIONSHIPS
            ),
            "measure it with `rafail bench --calibrate --threads N --out FILE`",
        ));
    }
    let level = m.level.get_ref();
    if !["portable", "avx2", "avx512"].contains(&level.as_str()) {
        return Err(error(
            m.level.span(),
            "level",
            format!("is {level:?}; levels are \"portable\", \"avx2\" and \"avx512\""),
            "measure it with `rafail bench --calibrate --level L --out FILE`",
        ));
    }
    let cpu = m.cpu.get_ref();
    if cpu.len() > 200 || cpu.chars().any(char::is_control) {
        return Err(error(
            m.cpu.span(),
            "cpu",
            "is longer than 200 characters or holds control characters".into(),
            "write the CPU model as plain text",
        ));
    }
    Ok(Machine {
        file: file.to_owned(),
        cpu: cpu.clone(),
        level: level.clone(),
        threads,
        worst_case_flops: flops,
    })
}

/// The worst tick of `spec` (every relationship observed, the estimator run), predicted at
/// `flops` operations per second, with `points_per_entity` points per entity.
fn predicted_ns(spec: &TaskSpec, points_per_entity: usize, flops: f64) -> f64 {
    let b = &spec.budget;
    let shape = CostShape {
        points_per_entity,
        knn_k: b.knn_k,
        encoder_widths: &b.encoder_widths,
        shared_width: b.shared_width,
        latent_dim: b.latent_dim,
        rnd_widths: &b.rnd_widths,
        rnd_output_dim: b.rnd_output_dim,
        film_width: b.film_width,
        aux_widths: &b.aux_widths,
        entities: spec.entities.len(),
        relationships: spec.relationships.len(),
    };
    TickCost::of_shape(&shape).worst_tick() as f64 / flops * 1e9
}

/// Every spec's predicted worst tick on `machine`, or one error per spec whose prediction
/// exceeds its deadline less its margin.
pub fn check(specs: &[TaskSpec], machine: &Machine) -> Result<Vec<Prediction>, Vec<SpecError>> {
    let mut predictions = Vec::new();
    let mut errors = Vec::new();
    for spec in specs {
        let b = &spec.budget;
        let flops = machine.worst_case_flops;
        let limit_ns = b.deadline_ns() as f64 * (1.0 - b.deadline_margin);
        let worst_tick_ns = predicted_ns(spec, b.points_per_entity, flops);
        if worst_tick_ns <= limit_ns {
            predictions.push(Prediction {
                task: spec.name.clone(),
                worst_tick_ns,
                limit_ns,
            });
            continue;
        }
        // The kNN grows with the square of the points: the field that buys the most time.
        let fitting = (b.min_points_per_entity.max(1)..b.points_per_entity)
            .rev()
            .find(|&p| predicted_ns(spec, p, flops) <= limit_ns);
        let help = match fitting {
            Some(p) => format!(
                "lower budget.points_per_entity to at most {p} (predicted {:.2} ms), or raise budget.deadline_ms, lower budget.deadline_margin, or build for a faster machine",
                predicted_ns(spec, p, flops) / 1e6
            ),
            None => format!(
                "even budget.points_per_entity = {} does not fit: lower budget.encoder_widths or the number of relationships, or raise budget.deadline_ms",
                b.min_points_per_entity.max(1)
            ),
        };
        errors.push(SpecError {
            file: spec.file.clone(),
            line: b
                .lines
                .points_per_entity
                .or(b.lines.deadline_ms)
                .unwrap_or(spec.name_line),
            field: "budget.points_per_entity".into(),
            message: format!(
                "the predicted worst tick is {:.2} ms on {} ({}, {} thread{}; {} at {:.1} GFLOP/s), over the {} ms deadline less its {:.0}% margin ({:.2} ms)",
                worst_tick_ns / 1e6,
                machine.cpu,
                machine.level,
                machine.threads,
                if machine.threads == 1 { "" } else { "s" },
                machine.file,
                flops / 1e9,
                b.deadline_ms,
                100.0 * b.deadline_margin,
                limit_ns / 1e6
            ),
            help,
        });
    }
    if errors.is_empty() {
        Ok(predictions)
    } else {
        Err(errors)
    }
}

/// The budget check of the build: reads the machine file `path` (shown as `shown`) and checks
/// `specs` against it; the lines to print as warnings, or the errors.
pub fn check_file(
    path: &Path,
    shown: &str,
    specs: &[TaskSpec],
) -> Result<Vec<String>, CompileError> {
    let machine = read(path, shown)?;
    let predictions = check(specs, &machine).map_err(CompileError::Spec)?;
    Ok(predictions.iter().map(|p| p.summary(&machine)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::parse_spec;

    const MACHINE: &str =
        "[machine]\ncpu = \"Test CPU\"\nlevel = \"avx2\"\nthreads = 1\nworst_case_flops = 4.0e10\n";

    fn spec(points: usize, deadline_ms: f64) -> TaskSpec {
        let text = format!(
            "[task]\nname = \"t\"\ndescription = \"d\"\nrate_hz = 10.0\n\n[[entities]]\nname = \"a\"\nprompt = \"a\"\nkind = \"robot_part\"\n\n[[entities]]\nname = \"b\"\nprompt = \"b\"\nkind = \"movable_object\"\n\n[budget]\npoints_per_entity = {points}\ndeadline_ms = {deadline_ms}\n"
        );
        parse_spec("t.toml", &text).unwrap()
    }

    #[test]
    fn a_fitting_budget_passes_with_its_prediction() {
        let machine = parse("m.toml", MACHINE).unwrap();
        let spec = spec(128, 10.0);
        let predictions = check(std::slice::from_ref(&spec), &machine).unwrap();
        let ops = TickCost::of_shape(&CostShape {
            points_per_entity: 128,
            knn_k: spec.budget.knn_k,
            encoder_widths: &spec.budget.encoder_widths,
            shared_width: spec.budget.shared_width,
            latent_dim: spec.budget.latent_dim,
            rnd_widths: &spec.budget.rnd_widths,
            rnd_output_dim: spec.budget.rnd_output_dim,
            film_width: spec.budget.film_width,
            aux_widths: &spec.budget.aux_widths,
            entities: 2,
            relationships: 1,
        })
        .worst_tick() as f64;
        assert!((predictions[0].worst_tick_ns - ops / 4.0e10 * 1e9).abs() < 1.0);
        assert_eq!(predictions[0].limit_ns, 8e6);
    }

    #[test]
    fn an_over_budget_spec_fails_at_its_points_line_with_a_fitting_value() {
        // One relationship of 512 points per entity: about 0.4 GFLOP, 10 ms at 40 GFLOP/s.
        let machine = parse("m.toml", MACHINE).unwrap();
        let errors = check(&[spec(512, 10.0)], &machine).unwrap_err();
        assert_eq!(errors.len(), 1);
        let text = errors[0].to_string();
        assert!(
            text.starts_with("t.toml:17: budget.points_per_entity: the predicted worst tick is "),
            "{text}"
        );
        assert!(
            text.contains("over the 10 ms deadline less its 20% margin (8.00 ms)"),
            "{text}"
        );
        assert!(
            text.contains("help: lower budget.points_per_entity to at most "),
            "{text}"
        );
        // The suggested value does fit, one more does not.
        let suggested: usize = text
            .split("at most ")
            .nth(1)
            .unwrap()
            .split(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap();
        assert!(check(&[spec(suggested, 10.0)], &machine).is_ok());
        assert!(check(&[spec(suggested + 1, 10.0)], &machine).is_err());
    }

    #[test]
    fn bad_machine_files_are_refused_with_their_line() {
        let cases = [
            (
                MACHINE.replace("4.0e10", "0.0"),
                "m.toml:5: machine.worst_case_flops: is 0; it must be a positive measured throughput",
            ),
            (
                MACHINE.replace("4.0e10", "nan"),
                "m.toml:5: machine.worst_case_flops: is NaN",
            ),
            (
                MACHINE.replace("threads = 1", "threads = 0"),
                "m.toml:4: machine.threads: is 0",
            ),
            (
                MACHINE.replace("\"avx2\"", "\"neon\""),
                "m.toml:3: machine.level: is \"neon\"",
            ),
            (format!("{MACHINE}speed = 1\n"), "m.toml:6: "),
            (MACHINE.replace("cpu = \"Test CPU\"\n", ""), "m.toml:1: "),
        ];
        for (text, want) in cases {
            let got = parse("m.toml", &text).unwrap_err().to_string();
            assert!(
                got.starts_with(want),
                "{got:?} does not start with {want:?}"
            );
        }
    }

    #[test]
    fn an_oversized_or_binary_file_is_refused_without_reading_it_all() {
        let dir = std::env::temp_dir().join(format!("rafail-machine-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let big = dir.join("big.toml");
        std::fs::write(&big, vec![b'#'; MAX_MACHINE_FILE_BYTES as usize + 10]).unwrap();
        let err = read(&big, "big.toml").unwrap_err().to_string();
        assert!(err.contains("larger than 65536 bytes"), "{err}");
        let binary = dir.join("bin.toml");
        std::fs::write(&binary, b"[machine]\n\xff\xfe").unwrap();
        let err = read(&binary, "bin.toml").unwrap_err();
        assert_eq!(err.lines(), vec!["bin.toml:2: machine file: is not UTF-8 text; help: write it again with `rafail bench --calibrate --out FILE`".to_string()]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn margin_is_checked_and_not_part_of_the_hash() {
        let base = spec(128, 10.0);
        let text = |margin: &str| {
            format!(
                "[task]\nname = \"t\"\ndescription = \"d\"\nrate_hz = 10.0\n\n[[entities]]\nname = \"a\"\nprompt = \"a\"\nkind = \"robot_part\"\n\n[[entities]]\nname = \"b\"\nprompt = \"b\"\nkind = \"movable_object\"\n\n[budget]\npoints_per_entity = 128\ndeadline_ms = 10.0\ndeadline_margin = {margin}\n"
            )
        };
        let with = parse_spec("t.toml", &text("0.5")).unwrap();
        assert_eq!(with.budget.deadline_margin, 0.5);
        assert_eq!(with.spec_hash(), base.spec_hash());
        let err = parse_spec("t.toml", &text("1.0")).unwrap_err();
        assert!(
            err[0]
                .to_string()
                .starts_with("t.toml:19: budget.deadline_margin: is 1; "),
            "{}",
            err[0]
        );
    }
}
