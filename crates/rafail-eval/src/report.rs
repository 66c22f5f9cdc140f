//! The evaluation report: `episodes.csv` (every verdict, with the rollout's mode, perturbation
//! and distractors), `steps.csv` (the detector's per-step scores of every rollout),
//! `metrics.csv` (per task and method, plus `Overall`, with the subset rates), `subsets.csv`
//! (the same subsets one per row), `coverage.csv` (false alarms on fresh demonstrations per
//! calibration rule, when measured), `eval.json` (everything but the traces), `report.md` in the
//! paper's table layout, and the plots (SVG and PNG); and [`recompute_from_episodes_csv`], which
//! rebuilds the balanced accuracies from `episodes.csv` alone so the two files can be checked
//! against each other.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::evaluate::{COVERAGE_CONFIDENCE, Coverage, TaskEval};
use crate::metrics::{self, Confusion, Count, Metrics, Subsets, clopper_pearson, show};
use crate::plots;

/// `episodes.csv` header.
pub const EPISODES_HEADER: &str = "episode,task,success,method,predicted_failure,first_alarm_step,failure_step,firing_relationship,annotated_relationship,mode,perturbation,distractors";
/// The `episodes.csv` header before the rollout-mode columns (still read).
pub const EPISODES_HEADER_V1: &str = "episode,task,success,method,predicted_failure,first_alarm_step,failure_step,firing_relationship,annotated_relationship";
/// `steps.csv` header: one row per rollout step and relationship, as the detector saw it.
pub const STEPS_HEADER: &str =
    "task,episode,step,relationship,observed,progress,importance,score,threshold,fired";
/// `metrics.csv` header: the paper's metrics, then the subsets (`tpr_by_mode` and
/// `tpr_by_relationship` as `name=alarms/episodes` joined by `;`).
pub const METRICS_HEADER: &str = "task,method,tp,fp,tn,fn,tpr,fpr,balanced_accuracy,mean_delay,attribution_agreement,fpr_harmless,harmless_false_alarms,harmless_successes,fpr_perturbed,perturbed_false_alarms,perturbed_successes,unknown_mode_false_alarms,unknown_mode_successes,tpr_by_mode,tpr_by_relationship";
/// The `metrics.csv` header before the subset columns (still read).
pub const METRICS_HEADER_V1: &str =
    "task,method,tp,fp,tn,fn,tpr,fpr,balanced_accuracy,mean_delay,attribution_agreement";
/// `subsets.csv` header: one subset of one row per line; `rate` is `fpr` (successful rollouts:
/// `subset` harmless, perturbed, demo or unknown) or `tpr` (failed rollouts: `subset`
/// failure_mode or failing_relationship, `group` its name).
pub const SUBSETS_HEADER: &str = "task,method,rate,subset,group,alarms,episodes,value";
/// `coverage.csv` header: false alarms on fresh demonstrations per calibration rule.
pub const COVERAGE_HEADER: &str = "task,rule,method,deployed_thresholds,false_alarms,demos,rate,ci_low,ci_high,target_alpha,achieved_alpha,claimed_bound,bound";
/// `labels.csv` header: per task, group of episodes and relationship, the importance the
/// detector used against the ground truth (`gate_agreement`: same side of `theta_imp`;
/// `gated_out`: steps the truth calls important whose gate was closed) and the group's
/// progress error.
pub const LABELS_HEADER: &str = "task,group,relationship,episodes,steps,gate_agreement,important_steps,gated_out,gated_out_rate,spurious,importance_mae,progress_mae";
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
    let subsets: Vec<Vec<(String, Subsets)>> = evals.iter().map(metrics::task_subsets).collect();
    let overall_subsets = metrics::overall_subsets(evals);
    let subset_groups = subset_groups(evals, &subsets, &overall_subsets);
    write(
        "metrics.csv",
        metrics_csv(evals, &per_task, &overall, &subset_groups),
    )?;
    write("subsets.csv", subsets_csv(&subset_groups))?;
    let coverage = coverage_groups(evals);
    if !coverage.is_empty() {
        write("coverage.csv", coverage_csv(&coverage))?;
    }
    if evals.iter().any(|e| !e.label_errors.is_empty()) {
        write("labels.csv", labels_csv(evals))?;
    }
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
                    "{}: scores of rollout {} ({outcome}) with the detector's thresholds",
                    eval.task, truth.episode
                ),
                stem,
            ));
        }
        if !eval.alpha_sweep.is_empty() {
            let stem = format!("alpha_sweep_{}", eval.task);
            let detector_level = eval.calibration_rule == "detector";
            let bound = if detector_level {
                "FPR = alpha (detector-level bound)"
            } else {
                "FPR = alpha (per-relationship bound)"
            };
            written.extend(
                plots::alpha_sweep(&out.join(&stem), &eval.task, &eval.alpha_sweep, bound)
                    .map_err(plot_err)?,
            );
            let claim = if detector_level {
                "detector-level calibration: alpha bounds the detector's false alarms on \
                 demonstrations exchangeable with the calibration ones; the rollouts' successes \
                 include perturbed executions, which it does not cover"
            } else {
                "per-relationship calibration: alpha bounds each relationship's false alarms; \
                 an episode alarms when any relationship fires, so its FPR may exceed alpha"
            };
            plot_files.push((
                format!(
                    "{}: TPR/FPR of the detector rule with thresholds recalibrated at each alpha \
                     ({claim})",
                    eval.task
                ),
                stem,
            ));
        }
    }
    let path = out.join("report.md");
    let tables = Tables {
        per_task: &per_task,
        overall: &overall,
        subsets: &subset_groups,
        coverage: &coverage,
    };
    std::fs::write(&path, markdown(evals, &tables, &plot_files))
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
                    "{},{},{},{},{},{},{},{},{},{},{},{}",
                    truth.episode,
                    field(&eval.task),
                    truth.success,
                    field(&m.name),
                    v.predicted_failure,
                    opt(v.first_alarm_step),
                    opt(truth.failure_step),
                    field(fired.unwrap_or("")),
                    field(truth.failure_relationship.as_deref().unwrap_or("")),
                    field(truth.mode.as_deref().unwrap_or("")),
                    opt(truth.perturbation),
                    opt(truth.distractors),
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

/// Per column group (each task, then Overall): `(task, per method its subsets)`.
type SubsetGroup<'a> = (&'a str, &'a [(String, Subsets)]);

fn subset_groups<'a>(
    evals: &'a [TaskEval],
    per_task: &'a [Vec<(String, Subsets)>],
    overall: &'a [(String, Subsets)],
) -> Vec<SubsetGroup<'a>> {
    let mut out: Vec<SubsetGroup<'a>> = evals
        .iter()
        .zip(per_task)
        .map(|(e, s)| (e.task.as_str(), s.as_slice()))
        .collect();
    out.push((OVERALL, overall));
    out
}

fn find_subsets<'a>(
    groups: &'a [SubsetGroup<'_>],
    task: &str,
    method: &str,
) -> Option<&'a Subsets> {
    groups
        .iter()
        .find(|(t, _)| *t == task)
        .and_then(|(_, rows)| rows.iter().find(|(m, _)| m == method))
        .map(|(_, s)| s)
}

/// `name=alarms/episodes` joined by `;`.
fn group_list(groups: &[(String, Count)]) -> String {
    let items: Vec<String> = groups
        .iter()
        .map(|(name, c)| format!("{name}={}", c.fraction()))
        .collect();
    items.join(";")
}

fn metrics_csv(
    evals: &[TaskEval],
    per_task: &[Vec<(String, Metrics)>],
    overall: &[(String, Metrics)],
    subsets: &[SubsetGroup<'_>],
) -> String {
    let mut csv = format!("{METRICS_HEADER}\n");
    let rows = evals
        .iter()
        .zip(per_task)
        .flat_map(|(eval, ms)| ms.iter().map(move |m| (eval.task.as_str(), m)))
        .chain(overall.iter().map(|m| (OVERALL, m)));
    for (task, (method, m)) in rows {
        let c = m.confusion;
        let sub = find_subsets(subsets, task, method)
            .cloned()
            .unwrap_or_default();
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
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
            csv_value(sub.harmless.rate()),
            sub.harmless.alarms,
            sub.harmless.episodes,
            csv_value(sub.perturbed.rate()),
            sub.perturbed.alarms,
            sub.perturbed.episodes,
            sub.unknown.alarms,
            sub.unknown.episodes,
            field(&group_list(&sub.by_mode)),
            field(&group_list(&sub.by_relationship)),
        );
    }
    csv
}

fn subsets_csv(groups: &[SubsetGroup<'_>]) -> String {
    let mut csv = format!("{SUBSETS_HEADER}\n");
    for (task, rows) in groups {
        for (method, sub) in rows.iter() {
            let mut line = |rate: &str, subset: &str, group: &str, c: Count| {
                let _ = writeln!(
                    csv,
                    "{},{},{rate},{subset},{},{},{},{}",
                    field(task),
                    field(method),
                    field(group),
                    c.alarms,
                    c.episodes,
                    csv_value(c.rate())
                );
            };
            line("fpr", "harmless", "", sub.harmless);
            line("fpr", "perturbed", "", sub.perturbed);
            for (name, c) in [("demo", sub.demo), ("unknown", sub.unknown)] {
                if c.episodes > 0 {
                    line("fpr", name, "", c);
                }
            }
            for (name, c) in &sub.by_mode {
                line("tpr", "failure_mode", name, *c);
            }
            for (name, c) in &sub.by_relationship {
                line("tpr", "failing_relationship", name, *c);
            }
        }
    }
    csv
}

/// Per task with coverage, then Overall (per calibration rule measured on every task, the
/// pooled demonstrations): `(task, rows)`.
pub fn coverage_groups(evals: &[TaskEval]) -> Vec<(String, Vec<Coverage>)> {
    let mut out: Vec<(String, Vec<Coverage>)> = evals
        .iter()
        .filter(|e| !e.coverage.is_empty())
        .map(|e| (e.task.clone(), e.coverage.clone()))
        .collect();
    if out.is_empty() || out.len() < evals.len() {
        return out;
    }
    // The rules in the first task's order (the bundle's first).
    let mut pooled = Vec::new();
    for rule in evals[0].coverage.iter().map(|c| c.rule.as_str()) {
        let rows: Option<Vec<&Coverage>> = evals
            .iter()
            .map(|e| e.coverage.iter().find(|c| c.rule == rule))
            .collect();
        if let Some(rows) = rows {
            pooled.push(pool_coverage(rule, &rows));
        }
    }
    out.push((OVERALL.to_string(), pooled));
    out
}

/// The pooled coverage of one rule over tasks: counts summed, the claimed bound the
/// demonstration-weighted mean of the tasks' bounds (the bound on the pooled rate's expectation).
pub(crate) fn pool_coverage(rule: &str, rows: &[&Coverage]) -> Coverage {
    let false_alarms = rows.iter().map(|c| c.false_alarms).sum();
    let demos: usize = rows.iter().map(|c| c.demos).sum();
    let weighted = rows
        .iter()
        .map(|c| c.claimed_bound * c.demos as f64)
        .sum::<f64>()
        / demos.max(1) as f64;
    let same = |f: fn(&Coverage) -> String| {
        let first = f(rows[0]);
        if rows.iter().all(|c| f(c) == first) {
            first
        } else {
            "per task".to_string()
        }
    };
    Coverage {
        rule: rule.to_string(),
        method: same(|c| c.method.clone()),
        deployed: rows.iter().all(|c| c.deployed),
        false_alarms,
        demos,
        rate: metrics::ratio(false_alarms, demos),
        interval: clopper_pearson(false_alarms, demos, COVERAGE_CONFIDENCE)
            .map_or([f64::NAN; 2], |(lo, hi)| [lo, hi]),
        target_alpha: rows.iter().map(|c| c.target_alpha).fold(0.0, f32::max),
        achieved_alpha: rows.iter().map(|c| c.achieved_alpha).fold(0.0, f32::max),
        claimed_bound: weighted,
        bound: "the tasks' bounds weighted by their fresh demonstrations".to_string(),
    }
}

fn coverage_csv(groups: &[(String, Vec<Coverage>)]) -> String {
    let mut csv = format!("{COVERAGE_HEADER}\n");
    for (task, rows) in groups {
        for c in rows {
            let _ = writeln!(
                csv,
                "{},{},{},{},{},{},{},{},{},{},{},{},{}",
                field(task),
                c.rule,
                field(&c.method),
                c.deployed,
                c.false_alarms,
                c.demos,
                csv_value(c.rate),
                csv_value(c.interval[0]),
                csv_value(c.interval[1]),
                c.target_alpha,
                c.achieved_alpha,
                csv_value(c.claimed_bound),
                field(&c.bound),
            );
        }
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
    let fields = match lines.next() {
        Some(EPISODES_HEADER) => 12,
        Some(EPISODES_HEADER_V1) => 9,
        _ => return Err(format!("{at}: the header is not `{EPISODES_HEADER}`")),
    };
    let mut tasks: Vec<String> = Vec::new();
    let mut keys: Vec<(String, String)> = Vec::new();
    let mut counts: HashMap<(String, String), Vec<(bool, bool)>> = HashMap::new();
    for (n, line) in lines.enumerate().filter(|(_, l)| !l.is_empty()) {
        let cells = split_csv(line);
        let bad = |what: &str| format!("{at}:{}: {what}", n + 2);
        if cells.len() != fields {
            return Err(bad(&format!("{} fields, expected {fields}", cells.len())));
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
    let fields = match lines.next() {
        Some(METRICS_HEADER) => 21,
        Some(METRICS_HEADER_V1) => 11,
        _ => return Err(format!("{at}: the header is not `{METRICS_HEADER}`")),
    };
    lines
        .enumerate()
        .filter(|(_, l)| !l.is_empty())
        .map(|(n, line)| {
            let cells = split_csv(line);
            if cells.len() != fields {
                return Err(format!(
                    "{at}:{}: {} fields, expected {fields}",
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

/// What the markdown tables are made of.
struct Tables<'a> {
    per_task: &'a [Vec<(String, Metrics)>],
    overall: &'a [(String, Metrics)],
    subsets: &'a [SubsetGroup<'a>],
    coverage: &'a [(String, Vec<Coverage>)],
}

fn markdown(evals: &[TaskEval], tables: &Tables<'_>, plot_files: &[(String, String)]) -> String {
    let (per_task, overall) = (tables.per_task, tables.overall);
    let mut md = String::new();
    let methods = metrics::method_names(evals);
    let groups = groups(evals, per_task, overall);
    let _ = writeln!(md, "# Evaluation report\n");
    let _ = writeln!(
        md,
        "Every rollout was replayed through the runtime detector (native engine, logical 10 Hz \
         clock, importance and progress from the bundle's auxiliary estimator). Thresholds come \
         from successful demonstrations only; the rollouts never trained or calibrated \
         anything. The first row (`RAFAIL (gate)` or `RAFAIL (weight)`, after the spec's \
         `detection.gate_mode`) is the detector's own latched alarm; the ablations are \
         recomputed offline from the same recorded scores and importances with the runtime's \
         decision rule and latch, each with thresholds calibrated for its own statistic. The \
         detector's rule includes the spec's `detection.persistence_ticks` (a relationship \
         fires once its rule held on that many consecutive ticks, 1 being the paper's \
         instantaneous rule; thresholds calibrated on each demonstration's maximum over time of \
         the running minimum of that many gated scores); the `RAFAIL (<mode>, persistence N)` row \
         is the detector's rule with the other persistence (1 when the spec sets more, else 3), \
         the other RAFAIL ablations and Scene keep the detector's persistence. It also includes \
         the spec's `detection.evidence_ticks` (the moving average of the gated score over that \
         many ticks is what meets the threshold, 1 being each tick's own score, and \
         calibration averages the demonstrations' records the same way); the \
         `RAFAIL (<mode>, per-tick score)` row is the detector's rule without it \
         (`RAFAIL (<mode>, averaged over 5 ticks)` with it when the spec sets none), and the \
         baselines use their published rules (first step over the threshold, or the CP \
         band). The detector's thresholds follow its spec's `detection.calibration` rule \
         (`relationship`: one threshold per relationship; `detector`: one detector-level \
         threshold); the `RAFAIL (<mode>, <rule> calibration)` row is the detector's rule with \
         thresholds recalibrated under the other rule from the same held-out records, and the \
         ablations calibrate under the detector's rule. With the spec's `detection.combine = \
         \"sum\"` the detector alarms when the relationships' shares of their thresholds add up \
         to more than 1 (one detector-level threshold on that sum); the \
         `RAFAIL (<mode>, max over relationships)` row takes each relationship on its own \
         (`..., summed evidence)` the other way round), and the relationship-calibration row, \
         which has no shared threshold to sum against, too. `RAFAIL (<mode>, untrained \
         encoder)` is \
         the same pipeline with the relationship encoder left at its seeded initialisation \
         (RND, estimator and calibration trained as usual), replayed through its own bundle \
         with its own thresholds.\n"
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

    subsets_markdown(&mut md, evals, &methods, tables.subsets);
    coverage_markdown(&mut md, tables.coverage);
    labels_markdown(&mut md, evals);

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

/// A subset rate for people: `12.5% (3/24)`, `n/a (0/0)`.
pub(crate) fn rate_cell(c: Count) -> String {
    let rate = pct(c.rate());
    let rate = if c.episodes == 0 {
        rate
    } else {
        format!("{rate}%")
    };
    format!("{rate} ({})", c.fraction())
}

/// The rollouts per mode and outcome, the FPR per success subset, and the TPR per failure mode
/// and per failing relationship.
fn subsets_markdown(
    md: &mut String,
    evals: &[TaskEval],
    methods: &[String],
    groups: &[SubsetGroup<'_>],
) {
    let _ = writeln!(
        md,
        "\n## Subsets of the rollouts\n\nWhat varied in each rollout is its rollout mode \
         (`meta/rollout_mode`). Successful rollouts of mode `harmless` varied the scene only \
         (distractors, mild shifts): an alarm on them is the false alarm the paper is about. \
         Successful rollouts of the other perturbing modes (off-centre grasp, fast transport, \
         out-of-region placement, ...) survived an induced error: an alarm on them may be a \
         real relationship anomaly that physics happened to survive. Rollouts without a recorded \
         mode (a store written by another tool) form the `unknown` subset. Each cell is the \
         rate with its counts (alarms/rollouts); the Overall row of the tables above keeps the \
         paper's definition (every successful rollout).\n"
    );
    let _ = writeln!(
        md,
        "| task | mode | successful | failed |\n|---|---|---:|---:|"
    );
    for eval in evals {
        let mut modes: Vec<(String, usize, usize)> = Vec::new();
        for t in &eval.episodes {
            let name = t
                .mode
                .clone()
                .unwrap_or_else(|| metrics::UNKNOWN.to_string());
            let i = match modes.iter().position(|(m, _, _)| *m == name) {
                Some(i) => i,
                None => {
                    modes.push((name, 0, 0));
                    modes.len() - 1
                }
            };
            if t.success {
                modes[i].1 += 1;
            } else {
                modes[i].2 += 1;
            }
        }
        modes.sort_by(|a, b| a.0.cmp(&b.0));
        for (mode, ok, failed) in modes {
            let _ = writeln!(md, "| {} | {mode} | {ok} | {failed} |", eval.task);
        }
    }
    let any = |f: fn(&Subsets) -> Count| {
        groups
            .iter()
            .any(|(_, rows)| rows.iter().any(|(_, s)| f(s).episodes > 0))
    };
    let mut columns: Vec<SuccessColumn> =
        vec![("harmless", |s| s.harmless), ("perturbed", |s| s.perturbed)];
    if any(|s| s.demo) {
        columns.push(("demo", |s| s.demo));
    }
    if any(|s| s.unknown) {
        columns.push(("unknown", |s| s.unknown));
    }
    let _ = writeln!(
        md,
        "\n### FPR on successful rollouts by subset\n\nharmless = mode `harmless`; perturbed = \
         the other modes except `demo` (perturbed survivors){}.\n",
        if columns.len() > 2 {
            "; demo and unknown (no mode recorded) are shown where present"
        } else {
            ""
        }
    );
    let mut header = "| Method |".to_string();
    let mut rule = "|---|".to_string();
    for (task, _) in groups {
        for (name, _) in &columns {
            let _ = write!(header, " {task} FPR {name} |");
            rule.push_str("---:|");
        }
    }
    let _ = writeln!(md, "{header}\n{rule}");
    for method in methods {
        let mut row = format!("| {method} |");
        for (_, rows) in groups {
            let sub = rows.iter().find(|(m, _)| m == method).map(|(_, s)| s);
            for (_, f) in &columns {
                match sub {
                    Some(s) => {
                        let _ = write!(row, " {} |", rate_cell(f(s)));
                    }
                    None => row.push_str(" n/a |"),
                }
            }
        }
        let _ = writeln!(md, "{row}");
    }
    tpr_tables(md, "failure mode", groups, |s| &s.by_mode);
    tpr_tables(md, "failing relationship", groups, |s| &s.by_relationship);
}

/// A subset column of the FPR table: its name and its count.
type SuccessColumn = (&'static str, fn(&Subsets) -> Count);

/// Per column group, the TPR of every row on each group `pick` gives (failure modes or failing
/// relationships).
fn tpr_tables(
    md: &mut String,
    what: &str,
    groups: &[SubsetGroup<'_>],
    pick: fn(&Subsets) -> &[(String, Count)],
) {
    for (task, rows) in groups {
        let mut names: Vec<&str> = Vec::new();
        for (name, _) in rows.iter().flat_map(|(_, s)| pick(s)) {
            if !names.contains(&name.as_str()) {
                names.push(name);
            }
        }
        if names.is_empty() {
            continue;
        }
        let _ = writeln!(
            md,
            "\n### TPR per {what}: {task}\n\n| Method | {} |\n|---|{}",
            names.join(" | "),
            "---:|".repeat(names.len())
        );
        for (method, s) in rows.iter() {
            let cells: Vec<String> = names
                .iter()
                .map(|n| {
                    let c = pick(s).iter().find(|(g, _)| g == n).map(|(_, c)| *c);
                    rate_cell(c.unwrap_or_default())
                })
                .collect();
            let _ = writeln!(md, "| {method} | {} |", cells.join(" | "));
        }
    }
}

/// What a fresh-demonstration false-alarm rate says about the bound its rule claims.
pub(crate) fn coverage_verdict(c: &Coverage) -> String {
    let bound = pct(c.claimed_bound);
    if c.demos == 0 {
        "no fresh demonstrations".to_string()
    } else if c.interval[0] > c.claimed_bound {
        format!(
            "**above the claimed bound**: the whole 95% interval lies above {bound}%, the claim \
             does not hold on these demonstrations"
        )
    } else if c.rate > c.claimed_bound {
        format!(
            "above the claimed bound {bound}%, but the 95% interval reaches below it: not \
             distinguishable from the bound with {} demonstrations",
            c.demos
        )
    } else if c.interval[1] > c.claimed_bound {
        format!(
            "at or under the claimed bound {bound}% (the 95% interval still reaches above it \
             with {} demonstrations)",
            c.demos
        )
    } else {
        format!("under the claimed bound {bound}%, the whole 95% interval below it")
    }
}

fn labels_csv(evals: &[TaskEval]) -> String {
    let mut csv = format!("{LABELS_HEADER}\n");
    for eval in evals {
        for g in &eval.label_errors {
            for (k, (name, t)) in eval.relationships.iter().zip(&g.relationships).enumerate() {
                let _ = writeln!(
                    csv,
                    "{},{},{},{},{},{},{},{},{},{},{},{}",
                    field(&eval.task),
                    field(&g.group),
                    field(name),
                    g.episodes,
                    g.steps,
                    csv_value(g.agreement(k)),
                    t.important,
                    t.gated_out,
                    csv_value(g.gated_out_rate(k)),
                    t.spurious,
                    csv_value(g.importance_mae(k)),
                    csv_value(g.progress_mae()),
                );
            }
        }
    }
    csv
}

fn labels_markdown(md: &mut String, evals: &[TaskEval]) {
    if evals.iter().all(|e| e.label_errors.is_empty()) {
        return;
    }
    let _ = writeln!(
        md,
        "\n## Importance and progress against the ground truth\n"
    );
    let _ = writeln!(
        md,
        "The importance and progress the detector used (the bundle's estimator) against the \
         stores' ground-truth labels, step by step. Per relationship: the share of steps on the \
         truth's side of theta_imp, then how many of the steps the truth calls important had \
         the gate closed (under the gate rule a failure there cannot fire; the weight and \
         ungated rules do not close gates), and the mean absolute importance error. Fresh \
         demonstrations are the distribution the estimator was trained on; the rollout groups \
         are what it was not shown.\n"
    );
    for eval in evals.iter().filter(|e| !e.label_errors.is_empty()) {
        let _ = writeln!(md, "**{}**\n", eval.task);
        let mut head = "| group | episodes | steps | progress MAE |".to_string();
        let mut rule = "|---|---:|---:|---:|".to_string();
        for name in &eval.relationships {
            let _ = write!(head, " {name}: agree, gated out, MAE |");
            rule.push_str("---|");
        }
        let _ = writeln!(md, "{head}\n{rule}");
        for g in &eval.label_errors {
            let mut row = format!(
                "| {} | {} | {} | {} |",
                g.group,
                g.episodes,
                g.steps,
                show(g.progress_mae(), 3)
            );
            for (k, t) in g.relationships.iter().enumerate() {
                let _ = write!(
                    row,
                    " {}%, {}/{}, {} |",
                    pct(g.agreement(k)),
                    t.gated_out,
                    t.important,
                    show(g.importance_mae(k), 3)
                );
            }
            let _ = writeln!(md, "{row}");
        }
        let _ = writeln!(md);
    }
}

fn coverage_markdown(md: &mut String, groups: &[(String, Vec<Coverage>)]) {
    let _ = writeln!(md, "\n## False alarms on fresh demonstrations\n");
    if groups.is_empty() {
        let _ = writeln!(
            md,
            "Not measured: no fresh demonstrations were given (`rafail sim --fresh-demos`), so \
             whether the calibration's claim holds for the deployed detector is unknown."
        );
        return;
    }
    let _ = writeln!(
        md,
        "Fresh demonstrations come from the demonstration distribution and were never used for \
         training or calibration. Each was replayed through the bundle; a false alarm is a \
         demonstration the detector alarmed on. This checks the conformal claim directly: the \
         thresholds were computed from cross-fitted fold scores (or a split) and are applied to \
         the deployed models, which no finite-sample statement covers. The detector rule \
         claims its false-alarm rate is at most alpha; the relationship rule bounds each \
         relationship by alpha, so the detector only by the union bound R x alpha. Interval: \
         95% Clopper-Pearson (exact binomial). Overall pools the demonstrations; its bound is the \
         tasks' bounds weighted by their demonstrations.\n"
    );
    let _ = writeln!(
        md,
        "| task | rule | thresholds of | false alarms | rate | 95% interval | target alpha | \
         achieved alpha | claimed bound | what it shows |\n|---|---|---|---:|---:|---|---:|---:|---|---|"
    );
    for (task, rows) in groups {
        for c in rows {
            let _ = writeln!(
                md,
                "| {task} | {} | {}{} | {}/{} | {}% | [{}%, {}%] | {} | {} | {}% ({}) | {} |",
                c.rule,
                c.method,
                if c.deployed {
                    " (bundle)"
                } else {
                    " (recalibrated)"
                },
                c.false_alarms,
                c.demos,
                pct(c.rate),
                pct(c.interval[0]),
                pct(c.interval[1]),
                c.target_alpha,
                c.achieved_alpha,
                pct(c.claimed_bound),
                c.bound,
                coverage_verdict(c),
            );
        }
    }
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
    fn subsets_and_coverage_reach_every_file() {
        let mut evals = synthetic::two_tasks_with_modes();
        let coverage = |task_rate: usize, demos| Coverage {
            rule: "detector".to_string(),
            method: "M1".to_string(),
            deployed: true,
            false_alarms: task_rate,
            demos,
            rate: metrics::ratio(task_rate, demos),
            interval: clopper_pearson(task_rate, demos, 0.95)
                .map(|(a, b)| [a, b])
                .unwrap(),
            target_alpha: 0.1,
            achieved_alpha: 0.1,
            claimed_bound: 0.1,
            bound: "alpha".to_string(),
        };
        evals[0].coverage = vec![coverage(0, 30)];
        evals[1].coverage = vec![coverage(12, 30)];
        let out = std::env::temp_dir().join(format!("rafail-eval-subsets-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        write_report(&out, &evals).unwrap();
        let read = |name: &str| std::fs::read_to_string(out.join(name)).unwrap();

        let episodes = read("episodes.csv");
        let rows: Vec<Vec<String>> = episodes.lines().map(split_csv).collect();
        assert_eq!(rows[0].len(), 12);
        assert_eq!(rows[1][9..], ["early_release", "0.5", "2"]);
        // Task b's first rollout has no mode: empty cells.
        let b0 = rows.iter().find(|r| r[1] == "b" && r[0] == "0").unwrap();
        assert_eq!(b0[9..], ["", "", ""]);
        assert_eq!(
            recompute_from_episodes_csv(&out.join("episodes.csv"))
                .unwrap()
                .len(),
            4
        );
        // The pre-mode layout is still read.
        let v1: Vec<String> = std::iter::once(EPISODES_HEADER_V1.to_string())
            .chain(rows[1..].iter().map(|r| r[..9].join(",")))
            .collect();
        let old = out.join("episodes-v1.csv");
        std::fs::write(&old, v1.join("\n")).unwrap();
        assert_eq!(
            recompute_from_episodes_csv(&old).unwrap(),
            recompute_from_episodes_csv(&out.join("episodes.csv")).unwrap()
        );

        let metrics = read("metrics.csv");
        let m1a = metrics
            .lines()
            .map(split_csv)
            .find(|r| r[0] == "a" && r[1] == "M1")
            .unwrap();
        assert_eq!(m1a.len(), 21);
        // fpr_harmless 1/1, no perturbed survivors, no unknown successes.
        assert_eq!(m1a[11..19], ["1", "1", "1", "n/a", "0", "0", "0", "0"]);
        assert_eq!(m1a[19], "early_release=1/1;tipping=0/1");
        assert_eq!(m1a[20], "a-b=1/1;a-c=0/1");
        let overall = metrics
            .lines()
            .map(split_csv)
            .find(|r| r[0] == OVERALL)
            .unwrap();
        assert_eq!(overall[19], "early_release=1/1;tipping=0/1;unknown=1/1");
        assert_eq!(read_metrics_csv(&out.join("metrics.csv")).unwrap().len(), 4);

        let subsets = read("subsets.csv");
        assert_eq!(subsets.lines().next(), Some(SUBSETS_HEADER));
        assert!(
            subsets.contains("\nb,M1,fpr,perturbed,,0,1,0\n"),
            "{subsets}"
        );
        assert!(
            subsets.contains("\nb,M1,tpr,failure_mode,unknown,1,1,1\n"),
            "{subsets}"
        );
        assert!(subsets.contains("\nOverall,M1,tpr,failing_relationship,a-b,2,2,1\n"));

        let coverage_csv = read("coverage.csv");
        let rows: Vec<Vec<String>> = coverage_csv.lines().map(split_csv).collect();
        assert_eq!(rows[0].join(","), COVERAGE_HEADER);
        // Overall pools 12/60.
        let pooled = rows.iter().find(|r| r[0] == OVERALL).unwrap();
        assert_eq!(pooled[4..6], ["12", "60"]);
        let lo: f64 = pooled[7].parse().unwrap();
        assert!((lo - 0.107_841_122_524).abs() < 1e-9, "{lo}");

        let md = read("report.md");
        assert!(md.contains("| M1 | 100.0% (1/1) | n/a (0/0) |"), "{md}");
        assert!(md.contains("### TPR per failure mode: Overall"), "{md}");
        assert!(
            md.contains("| M1 | 100.0% (1/1) | 0.0% (0/1) | 100.0% (1/1) |"),
            "{md}"
        );
        // 0/30 is under alpha = 0.1 with an interval reaching above it; 12/30 lies above it.
        assert!(md.contains("at or under the claimed bound 10.0%"), "{md}");
        assert!(
            md.contains("| b | detector | M1 (bundle) | 12/30 | 40.0% |"),
            "{md}"
        );
        assert!(md.contains("**above the claimed bound**"), "{md}");
        let _ = std::fs::remove_dir_all(&out);
    }

    #[test]
    fn csv_fields_round_trip() {
        let cells = ["a", "b,c", "say \"hi\"", "", "RAFAIL (theta_imp = 0)"];
        let line: Vec<String> = cells.iter().map(|c| field(c)).collect();
        assert_eq!(split_csv(&line.join(",")), cells);
    }
}
