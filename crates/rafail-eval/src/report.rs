//! The evaluation report: `episodes.csv` (every verdict), `steps.csv` (the detector's per-step
//! scores of every rollout), `metrics.csv` (per task and method, plus `Overall`), `eval.json`
//! (everything but the traces), `report.md` in the paper's table
//! layout, and the plots (SVG and PNG); and [`recompute_from_episodes_csv`], which rebuilds the
//! balanced accuracies from `episodes.csv` alone so the two files can be checked against each
//! other.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::evaluate::TaskEval;
use crate::metrics::{self, Confusion, Metrics, show};
use crate::plots;

/// `episodes.csv` header.
pub const EPISODES_HEADER: &str = "episode,task,success,method,predicted_failure,first_alarm_step,failure_step,firing_relationship,annotated_relationship";
/// `steps.csv` header: one row per rollout step and relationship, as the detector saw it.
pub const STEPS_HEADER: &str =
    "task,episode,step,relationship,observed,progress,importance,score,threshold,fired";
/// `metrics.csv` header.
pub const METRICS_HEADER: &str =
    "task,method,tp,fp,tn,fn,tpr,fpr,balanced_accuracy,mean_delay,attribution_agreement";
/// The task name of the pooled rows.
pub const OVERALL: &str = "Overall";

/// Writes the report into `out` (created if missing); returns the files written.
pub fn write_report(out: &Path, evals: &[TaskEval]) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let mut written = Vec::new();
    let mut write = |name: &str, text: String| -> Result<(), String> {
        let path = out.join(name);
        std::fs::write(&path, text).map_err(|e| format!("{}: {e}", path.display()))?;
        written.push(path);
        Ok(())
    };
    write("episodes.csv", episodes_csv(evals))?;
    write("steps.csv", steps_csv(evals))?;
    let per_task: Vec<Vec<(String, Metrics)>> = evals.iter().map(metrics::task_metrics).collect();
    let overall = metrics::overall(evals);
    write("metrics.csv", metrics_csv(evals, &per_task, &overall))?;
    let json = serde_json::to_string_pretty(evals).map_err(|e| e.to_string())?;
    write("eval.json", json)?;

    // (caption, file stem): every plot is written as `<stem>.svg` and `<stem>.png`.
    let mut plot_files: Vec<(String, String)> = Vec::new();
    let plot_err = |e: Box<dyn std::error::Error>| e.to_string();
    for (eval, task_metrics) in evals.iter().zip(&per_task) {
        let delays: Vec<(String, Vec<f64>)> = task_metrics
            .iter()
            .map(|(m, x)| (m.clone(), x.delays.clone()))
            .collect();
        let stem = format!("delay_{}", eval.task);
        written.extend(plots::delays(&out.join(&stem), &eval.task, &delays).map_err(plot_err)?);
        plot_files.push((format!("{}: detection delay per method", eval.task), stem));
        for (i, trace) in chosen_traces(eval) {
            let truth = &eval.episodes[i];
            let stem = format!("traces_{}_ep{}", eval.task, truth.episode);
            written.extend(
                plots::trace(
                    &out.join(&stem),
                    &eval.task,
                    &eval.relationships,
                    trace,
                    truth,
                    &eval.methods[0].verdicts[i],
                )
                .map_err(plot_err)?,
            );
            let outcome = if truth.success {
                "successful"
            } else {
                "failed"
            };
            plot_files.push((
                format!(
                    "{}: scores of rollout {} ({outcome}) with the gate thresholds",
                    eval.task, truth.episode
                ),
                stem,
            ));
        }
        if !eval.alpha_sweep.is_empty() {
            let stem = format!("alpha_sweep_{}", eval.task);
            written.extend(
                plots::alpha_sweep(&out.join(&stem), &eval.task, &eval.alpha_sweep)
                    .map_err(plot_err)?,
            );
            plot_files.push((
                format!(
                    "{}: TPR/FPR of the detector rule with thresholds recalibrated at each alpha \
                     (alpha bounds each relationship's false alarms; an episode alarms when any \
                     relationship fires, so its FPR may exceed alpha)",
                    eval.task
                ),
                stem,
            ));
        }
    }
    let path = out.join("report.md");
    std::fs::write(&path, markdown(evals, &per_task, &overall, &plot_files))
        .map_err(|e| format!("{}: {e}", path.display()))?;
    written.push(path);
    Ok(written)
}

/// The rollouts drawn as traces: the first failed and the first successful one.
fn chosen_traces(eval: &TaskEval) -> Vec<(usize, &crate::evaluate::EpisodeTrace)> {
    let mut out = Vec::new();
    for success in [false, true] {
        if let Some(i) = eval.episodes.iter().position(|t| t.success == success)
            && let Some(trace) = eval.traces.get(i)
        {
            out.push((i, trace));
        }
    }
    out
}

/// A CSV field, quoted when it has to be.
pub(crate) fn field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn opt<T: ToString>(v: Option<T>) -> String {
    v.map(|v| v.to_string()).unwrap_or_default()
}

/// A metric value in a CSV: full precision (round-trips), `n/a` when undefined.
fn csv_value(v: f64) -> String {
    if v.is_nan() {
        "n/a".to_string()
    } else {
        format!("{v}")
    }
}

fn episodes_csv(evals: &[TaskEval]) -> String {
    let mut csv = format!("{EPISODES_HEADER}\n");
    for eval in evals {
        for m in &eval.methods {
            for (truth, v) in eval.episodes.iter().zip(&m.verdicts) {
                let fired = v
                    .firing_relationship
                    .and_then(|k| eval.relationships.get(k))
                    .map(String::as_str);
                let _ = writeln!(
                    csv,
                    "{},{},{},{},{},{},{},{},{}",
                    truth.episode,
                    field(&eval.task),
                    truth.success,
                    field(&m.name),
                    v.predicted_failure,
                    opt(v.first_alarm_step),
                    opt(truth.failure_step),
                    field(fired.unwrap_or("")),
                    field(truth.failure_relationship.as_deref().unwrap_or("")),
                );
            }
        }
    }
    csv
}

/// The detector's per-step records (scores, importances and the deployed thresholds), so rules
/// can be studied offline without replaying the rollouts.
fn steps_csv(evals: &[TaskEval]) -> String {
    let mut csv = format!("{STEPS_HEADER}\n");
    for eval in evals {
        for trace in &eval.traces {
            for (step, (points, progress)) in trace.steps.iter().zip(&trace.progress).enumerate() {
                for (point, relationship) in points.iter().zip(&eval.relationships) {
                    let _ = writeln!(
                        csv,
                        "{},{},{step},{},{},{progress},{},{},{},{}",
                        field(&eval.task),
                        trace.episode,
                        field(relationship),
                        point.observed,
                        point.importance,
                        point.score,
                        point.threshold,
                        point.fired,
                    );
                }
            }
        }
    }
    csv
}

fn metrics_csv(
    evals: &[TaskEval],
    per_task: &[Vec<(String, Metrics)>],
    overall: &[(String, Metrics)],
) -> String {
    let mut csv = format!("{METRICS_HEADER}\n");
    let rows = evals
        .iter()
        .zip(per_task)
        .flat_map(|(eval, ms)| ms.iter().map(move |m| (eval.task.as_str(), m)))
        .chain(overall.iter().map(|m| (OVERALL, m)));
    for (task, (method, m)) in rows {
        let c = m.confusion;
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{},{},{}",
            field(task),
            field(method),
            c.tp,
            c.fp,
            c.tn,
            c.fn_,
            csv_value(m.tpr),
            csv_value(m.fpr),
            csv_value(m.balanced_accuracy),
            csv_value(m.mean_delay),
            csv_value(m.attribution_agreement),
        );
    }
    csv
}

/// Splits one CSV line (quoted fields with doubled quotes).
pub fn split_csv(line: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut cell = String::new();
    let mut quoted = false;
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match (c, quoted) {
            ('"', true) if chars.peek() == Some(&'"') => {
                chars.next();
                cell.push('"');
            }
            ('"', _) => quoted = !quoted,
            (',', false) => out.push(std::mem::take(&mut cell)),
            (c, _) => cell.push(c),
        }
    }
    out.push(cell);
    out
}

/// Rebuilds `(task, method, balanced accuracy)` for every row of `metrics.csv`, in its order
/// (tasks, then `Overall` for methods present in every task), from `episodes.csv` alone.
pub fn recompute_from_episodes_csv(path: &Path) -> Result<Vec<(String, String, f64)>, String> {
    let at = path.display();
    let text = std::fs::read_to_string(path).map_err(|e| format!("{at}: {e}"))?;
    let mut lines = text.lines();
    if lines.next() != Some(EPISODES_HEADER) {
        return Err(format!("{at}: the header is not `{EPISODES_HEADER}`"));
    }
    let mut tasks: Vec<String> = Vec::new();
    let mut keys: Vec<(String, String)> = Vec::new();
    let mut counts: HashMap<(String, String), Vec<(bool, bool)>> = HashMap::new();
    for (n, line) in lines.enumerate().filter(|(_, l)| !l.is_empty()) {
        let cells = split_csv(line);
        let bad = |what: &str| format!("{at}:{}: {what}", n + 2);
        if cells.len() != 9 {
            return Err(bad(&format!("{} fields, expected 9", cells.len())));
        }
        let flag = |s: &str| match s {
            "true" => Ok(true),
            "false" => Ok(false),
            _ => Err(bad(&format!("`{s}` is not true or false"))),
        };
        let (success, predicted) = (flag(&cells[2])?, flag(&cells[4])?);
        let key = (cells[1].clone(), cells[3].clone());
        if !tasks.contains(&key.0) {
            tasks.push(key.0.clone());
        }
        if !counts.contains_key(&key) {
            keys.push(key.clone());
        }
        counts.entry(key).or_default().push((success, predicted));
    }
    let mut out: Vec<(String, String, f64)> = keys
        .iter()
        .map(|k| {
            let c = Confusion::count(counts[k].iter().copied());
            (k.0.clone(), k.1.clone(), c.balanced_accuracy())
        })
        .collect();
    let mut methods: Vec<&String> = Vec::new();
    for (_, m) in &keys {
        if !methods.contains(&m) {
            methods.push(m);
        }
    }
    for method in methods {
        let per_task: Option<Vec<&Vec<(bool, bool)>>> = tasks
            .iter()
            .map(|t| counts.get(&(t.clone(), method.clone())))
            .collect();
        if let Some(per_task) = per_task {
            let c = Confusion::count(per_task.into_iter().flatten().copied());
            out.push((OVERALL.to_string(), method.clone(), c.balanced_accuracy()));
        }
    }
    Ok(out)
}

/// Reads `metrics.csv` as `(task, method, balanced accuracy)` (NaN for `n/a`).
pub fn read_metrics_csv(path: &Path) -> Result<Vec<(String, String, f64)>, String> {
    let at = path.display();
    let text = std::fs::read_to_string(path).map_err(|e| format!("{at}: {e}"))?;
    let mut lines = text.lines();
    if lines.next() != Some(METRICS_HEADER) {
        return Err(format!("{at}: the header is not `{METRICS_HEADER}`"));
    }
    lines
        .enumerate()
        .filter(|(_, l)| !l.is_empty())
        .map(|(n, line)| {
            let cells = split_csv(line);
            if cells.len() != 11 {
                return Err(format!(
                    "{at}:{}: {} fields, expected 11",
                    n + 2,
                    cells.len()
                ));
            }
            let value = match cells[8].as_str() {
                "n/a" => f64::NAN,
                s => s
                    .parse()
                    .map_err(|e| format!("{at}:{}: balanced_accuracy `{s}`: {e}", n + 2))?,
            };
            Ok((cells[0].clone(), cells[1].clone(), value))
        })
        .collect()
}

fn pct(v: f64) -> String {
    show(100.0 * v, 1)
}

/// The column groups of the tables: each task, then Overall.
fn groups<'a>(
    evals: &'a [TaskEval],
    per_task: &'a [Vec<(String, Metrics)>],
    overall: &'a [(String, Metrics)],
) -> Vec<(&'a str, &'a [(String, Metrics)])> {
    let mut out: Vec<(&str, &[(String, Metrics)])> = evals
        .iter()
        .zip(per_task)
        .map(|(e, m)| (e.task.as_str(), m.as_slice()))
        .collect();
    out.push((OVERALL, overall));
    out
}

fn lookup<'a>(rows: &'a [(String, Metrics)], method: &str) -> Option<&'a Metrics> {
    rows.iter().find(|(m, _)| m == method).map(|(_, x)| x)
}

fn markdown(
    evals: &[TaskEval],
    per_task: &[Vec<(String, Metrics)>],
    overall: &[(String, Metrics)],
    plot_files: &[(String, String)],
) -> String {
    let mut md = String::new();
    let methods = metrics::method_names(evals);
    let groups = groups(evals, per_task, overall);
    let _ = writeln!(md, "# Evaluation report\n");
    let _ = writeln!(
        md,
        "Every rollout was replayed through the runtime detector (native engine, logical 10 Hz \
         clock, importance and progress from the bundle's auxiliary estimator). Thresholds come \
         from successful demonstrations only; the rollouts never trained or calibrated \
         anything. `RAFAIL (gate)` is the detector's own latched alarm; the ablations are \
         recomputed offline from the same recorded scores and importances with the runtime's \
         decision rule and latch, each with thresholds calibrated for its own statistic. The \
         detector's rule includes the spec's `detection.persistence_ticks` (a relationship \
         fires once its rule held on that many consecutive ticks, 1 being the paper's \
         instantaneous rule; thresholds calibrated on each demonstration's maximum over time of \
         the running minimum of that many gated scores); the `RAFAIL (gate, persistence N)` row \
         is the detector's rule with the other persistence (1 when the spec sets more, else 3), \
         the other RAFAIL ablations and Scene keep the detector's persistence, and the \
         baselines use their published rules (first step over the threshold, or the CP \
         band).\n"
    );

    let _ = writeln!(
        md,
        "## Episodes\n\n| task | rollouts | failed (P) | successful (N) | longest successful \
         (steps) | calibration demonstrations |\n|---|---:|---:|---:|---|---:|"
    );
    let (mut total, mut p, mut n) = (0, 0, 0);
    for eval in evals {
        let failed = eval.episodes.iter().filter(|t| !t.success).count();
        let ok = eval.episodes.len() - failed;
        (total, p, n) = (total + eval.episodes.len(), p + failed, n + ok);
        let _ = writeln!(
            md,
            "| {} | {} | {failed} | {ok} | {} ({}) | {} |",
            eval.task,
            eval.episodes.len(),
            eval.max_success_len,
            eval.max_success_len_from,
            eval.calibration_episodes
        );
    }
    let _ = writeln!(md, "| {OVERALL} | {total} | {p} | {n} | per task | |\n");

    let _ = writeln!(
        md,
        "## Failure detection (Table I layout)\n\nAcc. = balanced accuracy = (TPR + 1 - FPR) / \
         2; values in %; the best balanced accuracy of each column in **bold**; n/a = \
         undefined (no failed or no successful execution). Overall pools the executions of all \
         tasks.\n"
    );
    let mut header = "| Method |".to_string();
    let mut rule = "|---|".to_string();
    for (name, _) in &groups {
        let _ = write!(header, " {name} Acc. | {name} TPR | {name} FPR |");
        rule.push_str("---:|---:|---:|");
    }
    let _ = writeln!(md, "{header}\n{rule}");
    let best: Vec<f64> = groups
        .iter()
        .map(|(_, rows)| metrics::best_balanced_accuracy(rows))
        .collect();
    for method in &methods {
        let mut row = format!("| {method} |");
        for ((_, rows), best) in groups.iter().zip(&best) {
            match lookup(rows, method) {
                Some(m) => {
                    let acc = pct(m.balanced_accuracy);
                    let acc = if m.balanced_accuracy == *best {
                        format!("**{acc}**")
                    } else {
                        acc
                    };
                    let _ = write!(row, " {acc} | {} | {} |", pct(m.tpr), pct(m.fpr));
                }
                None => row.push_str(" n/a | n/a | n/a |"),
            }
        }
        let _ = writeln!(md, "{row}");
    }
    let _ = writeln!(md);
    let mut beaten = false;
    for (name, rows) in &groups {
        let Some((reference, base)) = rows.first() else {
            continue;
        };
        for (method, m) in rows.iter().skip(1) {
            if m.balanced_accuracy > base.balanced_accuracy {
                beaten = true;
                let _ = writeln!(
                    md,
                    "- On {name}, {method} has a higher balanced accuracy than {reference} \
                     ({}% vs {}%).",
                    pct(m.balanced_accuracy),
                    pct(base.balanced_accuracy)
                );
            }
        }
    }
    if !beaten {
        let _ = writeln!(
            md,
            "- No other method has a higher balanced accuracy than the detector's rule on any \
             task."
        );
    }

    let _ = writeln!(
        md,
        "\n## Detection delay and attribution (Table II layout)\n\nDelay = (first alarm step - \
         annotated failure step) / longest successful execution of the task, mean over true \
         positives with an annotated failure step (negative = before the annotated failure). \
         Attribution = share (%) of true positives with an annotated failing relationship whose \
         alarm names it.\n"
    );
    let mut header = "| Method |".to_string();
    let mut rule = "|---|".to_string();
    for (name, _) in &groups {
        let _ = write!(header, " {name} delay | {name} attribution |");
        rule.push_str("---:|---:|");
    }
    let _ = writeln!(md, "{header}\n{rule}");
    for method in &methods {
        let mut row = format!("| {method} |");
        for (_, rows) in &groups {
            match lookup(rows, method) {
                Some(m) => {
                    let _ = write!(
                        row,
                        " {} (n={}) | {} (n={}) |",
                        show(m.mean_delay, 3),
                        m.delays.len(),
                        pct(m.attribution_agreement),
                        m.attributed
                    );
                }
                None => row.push_str(" n/a | n/a |"),
            }
        }
        let _ = writeln!(md, "{row}");
    }

    let _ = writeln!(md, "\n## Checks\n");
    for eval in evals {
        if eval.gate_recomputation_mismatches.is_empty() {
            let _ = writeln!(
                md,
                "- {}: recomputing the detector's rule offline from the recorded scores gives \
                 its latched alarm on all {} rollouts.",
                eval.task,
                eval.episodes.len()
            );
        } else {
            let _ = writeln!(
                md,
                "- {}: **the offline recomputation of the detector's rule disagrees with its \
                 latched alarm** on rollouts {:?}.",
                eval.task, eval.gate_recomputation_mismatches
            );
        }
        if let Some(d) = eval.gate_threshold_deviation {
            let _ = writeln!(
                md,
                "- {}: the detector rule's thresholds recomputed from the calibration \
                 demonstrations at the bundle's alpha differ from the bundle's by at most {:.3e} \
                 (relative).",
                eval.task, d
            );
        }
        for note in &eval.notes {
            let _ = writeln!(md, "- {}: {note}", eval.task);
        }
    }
    if methods.iter().any(|m| lookup(overall, m).is_none()) {
        let _ = writeln!(
            md,
            "- Methods missing from some task have no Overall row (n/a)."
        );
    }

    let _ = writeln!(md, "\n## Hyperparameters\n");
    for eval in evals {
        let _ = writeln!(md, "### {}\n", eval.task);
        for m in &eval.methods {
            let items: Vec<String> = m
                .hyperparameters
                .iter()
                .map(|(k, v)| format!("{k} = {v}"))
                .collect();
            let _ = writeln!(md, "- **{}**: {}", m.name, items.join("; "));
        }
        let _ = writeln!(md);
    }

    let _ = writeln!(
        md,
        "## Plots\n\nEach plot is written as SVG (shown here) and as PNG beside it.\n"
    );
    for (caption, stem) in plot_files {
        let _ = writeln!(
            md,
            "- {caption}: [{stem}.svg]({stem}.svg), [{stem}.png]({stem}.png)\n\n  \
             ![{caption}]({stem}.svg)"
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluate::synthetic;

    #[test]
    fn metrics_csv_agrees_with_episodes_csv_and_the_table_marks_the_best() {
        let evals = synthetic::two_tasks();
        let out = std::env::temp_dir().join(format!("rafail-eval-report-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let written = write_report(&out, &evals).unwrap();
        assert!(written.contains(&out.join("delay_b.svg")));
        assert!(written.contains(&out.join("delay_b.png")));
        let from_metrics = read_metrics_csv(&out.join("metrics.csv")).unwrap();
        let recomputed = recompute_from_episodes_csv(&out.join("episodes.csv")).unwrap();
        let keys: Vec<(&str, &str)> = from_metrics
            .iter()
            .map(|(t, m, _)| (t.as_str(), m.as_str()))
            .collect();
        // M2 is missing from task b: no Overall row for it.
        assert_eq!(
            keys,
            [("a", "M1"), ("a", "M2"), ("b", "M1"), (OVERALL, "M1")]
        );
        for (x, y) in from_metrics.iter().zip(&recomputed) {
            assert_eq!((&x.0, &x.1), (&y.0, &y.1));
            assert!((x.2 - y.2).abs() < 1e-12, "{x:?} vs {y:?}");
        }
        // a: M1 (0.5 + 1 - 1) / 2, M2 (0.5 + 1 - 0) / 2; b: M1 1; Overall M1 (2/3 + 0.5) / 2.
        let ba: Vec<f64> = from_metrics.iter().map(|x| x.2).collect();
        for (got, want) in ba.iter().zip([0.25, 0.75, 1.0, (2.0 / 3.0 + 0.5) / 2.0]) {
            assert!((got - want).abs() < 1e-12, "{ba:?}");
        }
        let md = std::fs::read_to_string(out.join("report.md")).unwrap();
        assert!(
            md.contains("| M1 | 25.0 | 50.0 | 100.0 | **100.0** | 100.0 | 0.0 | **58.3** |"),
            "{md}"
        );
        assert!(
            md.contains("| M2 | **75.0** | 50.0 | 0.0 | n/a | n/a | n/a | n/a | n/a | n/a |"),
            "{md}"
        );
        assert!(md.contains("On a, M2 has a higher balanced accuracy than M1 (75.0% vs 25.0%)."));
        assert!(!md.contains("On b,"));
        assert!(md.contains("no Overall row"));
        let _ = std::fs::remove_dir_all(&out);
    }

    #[test]
    fn csv_fields_round_trip() {
        let cells = ["a", "b,c", "say \"hi\"", "", "RAFAIL (theta_imp = 0)"];
        let line: Vec<String> = cells.iter().map(|c| field(c)).collect();
        assert_eq!(split_csv(&line.join(",")), cells);
    }
}
