//! Replicates: the same evaluation on several independently generated benchmarks (one per seed),
//! summarised per method by its overall balanced accuracy over the seeds: the per-seed values,
//! their mean with a 95% hierarchical bootstrap interval, sample standard deviation, range, how
//! often it was the best row, and the paired difference to the best baseline with its interval.
//! `rafail demo --seeds` writes this summary (`replicates.csv`, `replicates.md`).
//!
//! The bootstrap resamples both sources of variation: the seeds (benchmark, training and
//! calibration drawn anew) with replacement, then, within each drawn seed and task, that task's
//! rollouts with replacement; each resample's statistic is the mean over its drawn seeds of the
//! pooled ("Overall") balanced accuracy, as the point estimate is. Every row is scored on the
//! same resampled rollouts, so a difference between two rows is paired: the variation the rows
//! share (which rollouts happen to be hard) cancels. The generator is seeded: same evaluations,
//! same intervals, byte for byte.

use std::fmt::Write as _;

use crate::evaluate::{Coverage, TaskEval};
use crate::metrics::{
    Confusion, Count, Subsets, best_balanced_accuracy, clopper_pearson, overall, overall_subsets,
    show,
};
use crate::report::{OVERALL, coverage_verdict, pool_coverage};

/// `replicates.csv` header before the per-seed columns (`seed_<N>`, one per replicate) and
/// after them [`REPLICATES_TAIL`].
pub const REPLICATES_HEAD: &str = "method";
/// `replicates.csv` header after the per-seed columns.
pub const REPLICATES_TAIL: &str =
    "mean,ci_low,ci_high,std,min,max,best_on,reference,diff,diff_low,diff_high";

/// How the intervals are computed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bootstrap {
    /// Resamples.
    pub resamples: usize,
    /// Seed of the resampling generator (fixed: the output is deterministic).
    pub seed: u64,
    /// Coverage of the percentile intervals (0.95: the 2.5% and 97.5% percentiles).
    pub level: f64,
}

impl Default for Bootstrap {
    fn default() -> Self {
        Bootstrap {
            resamples: 2000,
            seed: 0x5eed_b007,
            level: 0.95,
        }
    }
}

/// A row's difference to the reference row (the best baseline by mean), paired per seed and
/// per resampled rollout.
#[derive(Clone, Debug, PartialEq)]
pub struct Difference {
    /// The reference row's name.
    pub reference: String,
    /// This row's minus the reference's overall balanced accuracy per seed (`None` where either
    /// has no number).
    pub per_seed: Vec<Option<f64>>,
    /// Mean of `per_seed` (NaN when none).
    pub mean: f64,
    /// Bootstrap percentile interval of the mean difference.
    pub interval: [f64; 2],
}

/// One method over the replicates.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplicateRow {
    /// Method (row) name.
    pub method: String,
    /// Overall balanced accuracy per replicate, in seed order (`None`: no Overall row there).
    pub accuracy: Vec<Option<f64>>,
    /// Mean over the replicates that have the row (NaN when none).
    pub mean: f64,
    /// Bootstrap percentile interval of the mean (over seeds and rollouts; NaN when undefined).
    pub interval: [f64; 2],
    /// Sample standard deviation (n - 1; NaN with fewer than two).
    pub std: f64,
    /// Smallest and largest.
    pub min: f64,
    /// See `min`.
    pub max: f64,
    /// Replicates on which this row had the highest overall balanced accuracy (ties count for
    /// every tied row).
    pub best_on: usize,
    /// The paired difference to the best baseline (`None` when no row is a baseline).
    pub difference: Option<Difference>,
}

/// A baseline is a row that is neither RAFAIL nor one of its ablations (the `RAFAIL (...)` rows
/// and the Scene ablation, which is RAFAIL on a whole-scene latent): the comparisons the paper's
/// Table I makes.
pub fn is_baseline(method: &str) -> bool {
    !method.starts_with("RAFAIL") && !method.starts_with("Scene")
}

/// The summary of `runs`, each a seed and its evaluations (one per task); methods in the order
/// they first appear. The reference of the differences is the baseline ([`is_baseline`]) with
/// the highest mean (the first on a tie).
pub fn summarise(runs: &[(u64, Vec<TaskEval>)], bootstrap: &Bootstrap) -> Vec<ReplicateRow> {
    let overall_rows: Vec<_> = runs.iter().map(|(_, evals)| overall(evals)).collect();
    let methods = method_order(&overall_rows);
    let best: Vec<f64> = overall_rows
        .iter()
        .map(|rows| best_balanced_accuracy(rows))
        .collect();
    let accuracy: Vec<Vec<Option<f64>>> = methods
        .iter()
        .map(|method| {
            overall_rows
                .iter()
                .map(|rows| {
                    rows.iter()
                        .find(|(name, _)| name == method)
                        .map(|(_, m)| m.balanced_accuracy)
                        .filter(|a| !a.is_nan())
                })
                .collect()
        })
        .collect();
    let means: Vec<f64> = accuracy.iter().map(|a| mean(a.iter().flatten())).collect();
    let reference = methods
        .iter()
        .zip(&means)
        .enumerate()
        .filter(|(_, (name, m))| is_baseline(name) && !m.is_nan())
        .fold(
            None,
            |best: Option<(usize, f64)>, (i, (_, &m))| match best {
                Some((_, b)) if b >= m => best,
                _ => Some((i, m)),
            },
        )
        .map(|(i, _)| i);
    let samples = resample(runs, &methods, reference, bootstrap);

    methods
        .iter()
        .enumerate()
        .map(|(i, method)| {
            let present: Vec<f64> = accuracy[i].iter().flatten().copied().collect();
            let n = present.len() as f64;
            let std = if present.len() < 2 {
                f64::NAN
            } else {
                (present.iter().map(|a| (a - means[i]).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
            };
            let best_on = accuracy[i]
                .iter()
                .zip(&best)
                .filter(|(a, b)| a.is_some_and(|a| a == **b))
                .count();
            let difference = reference.map(|r| {
                let per_seed: Vec<Option<f64>> = accuracy[i]
                    .iter()
                    .zip(&accuracy[r])
                    .map(|(a, b)| Some((*a)? - (*b)?))
                    .collect();
                Difference {
                    reference: methods[r].clone(),
                    mean: mean(per_seed.iter().flatten()),
                    interval: percentile_interval(&samples.difference[i], bootstrap.level),
                    per_seed,
                }
            });
            ReplicateRow {
                method: method.clone(),
                accuracy: accuracy[i].clone(),
                mean: means[i],
                interval: percentile_interval(&samples.mean[i], bootstrap.level),
                std,
                min: present.iter().copied().fold(f64::NAN, f64::min),
                max: present.iter().copied().fold(f64::NAN, f64::max),
                best_on,
                difference,
            }
        })
        .collect()
}

/// Method names over the seeds' overall rows, in order of first appearance.
fn method_order(overall_rows: &[Vec<(String, crate::Metrics)>]) -> Vec<String> {
    let mut methods: Vec<String> = Vec::new();
    for rows in overall_rows {
        for (name, _) in rows {
            if !methods.contains(name) {
                methods.push(name.clone());
            }
        }
    }
    methods
}

fn mean<'a>(values: impl Iterator<Item = &'a f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { f64::NAN } else { sum / n as f64 }
}

/// The bootstrap statistics per method and resample: `mean[m][b]` and `difference[m][b]`
/// (to the reference; empty without one).
struct Samples {
    mean: Vec<Vec<f64>>,
    difference: Vec<Vec<f64>>,
}

/// Outcome class of one rollout under one method.
#[derive(Clone, Copy)]
enum Class {
    Tp,
    Fn,
    Fp,
    Tn,
}

impl Class {
    fn add(self, c: &mut Confusion) {
        match self {
            Class::Tp => c.tp += 1,
            Class::Fn => c.fn_ += 1,
            Class::Fp => c.fp += 1,
            Class::Tn => c.tn += 1,
        }
    }
}

/// Per seed, per task, per method (`methods` order): the class of every rollout, `None` where
/// the task has no such row (the seed then has no Overall number for it, as in `overall`).
type Classes = Vec<Vec<Vec<Option<Vec<Class>>>>>;

fn classes(runs: &[(u64, Vec<TaskEval>)], methods: &[String]) -> Classes {
    runs.iter()
        .map(|(_, evals)| {
            evals
                .iter()
                .map(|eval| {
                    methods
                        .iter()
                        .map(|name| {
                            let m = eval.methods.iter().find(|m| &m.name == name)?;
                            Some(
                                eval.episodes
                                    .iter()
                                    .zip(&m.verdicts)
                                    .map(|(t, v)| match (t.success, v.predicted_failure) {
                                        (false, true) => Class::Tp,
                                        (false, false) => Class::Fn,
                                        (true, true) => Class::Fp,
                                        (true, false) => Class::Tn,
                                    })
                                    .collect(),
                            )
                        })
                        .collect()
                })
                .collect()
        })
        .collect()
}

fn resample(
    runs: &[(u64, Vec<TaskEval>)],
    methods: &[String],
    reference: Option<usize>,
    bootstrap: &Bootstrap,
) -> Samples {
    let classes = classes(runs, methods);
    let m = methods.len();
    let mut samples = Samples {
        mean: vec![Vec::with_capacity(bootstrap.resamples); m],
        difference: vec![Vec::with_capacity(bootstrap.resamples); m],
    };
    if runs.is_empty() {
        return samples;
    }
    let mut rng = SplitMix64(bootstrap.seed);
    let mut confusion = vec![Confusion::default(); m];
    let mut sums = vec![(0.0f64, 0usize); m];
    let mut diffs = vec![(0.0f64, 0usize); m];
    for _ in 0..bootstrap.resamples {
        sums.fill((0.0, 0));
        diffs.fill((0.0, 0));
        for _ in 0..runs.len() {
            let seed = &classes[rng.below(runs.len())];
            confusion.fill(Confusion::default());
            let mut complete = vec![true; m];
            for task in seed {
                // One draw of the task's rollouts, shared by every row: the pairing.
                let n = task.iter().flatten().map(Vec::len).max().unwrap_or(0);
                let draws: Vec<usize> = (0..n).map(|_| rng.below(n)).collect();
                for (k, row) in task.iter().enumerate() {
                    match row {
                        Some(row) => draws.iter().for_each(|&e| row[e].add(&mut confusion[k])),
                        None => complete[k] = false,
                    }
                }
            }
            let accuracy: Vec<f64> = (0..m)
                .map(|k| {
                    if complete[k] {
                        confusion[k].balanced_accuracy()
                    } else {
                        f64::NAN
                    }
                })
                .collect();
            for k in 0..m {
                if !accuracy[k].is_nan() {
                    sums[k].0 += accuracy[k];
                    sums[k].1 += 1;
                }
                if let Some(r) = reference {
                    let d = accuracy[k] - accuracy[r];
                    if !d.is_nan() {
                        diffs[k].0 += d;
                        diffs[k].1 += 1;
                    }
                }
            }
        }
        let ratio = |(s, n): (f64, usize)| if n == 0 { f64::NAN } else { s / n as f64 };
        for k in 0..m {
            samples.mean[k].push(ratio(sums[k]));
            if reference.is_some() {
                samples.difference[k].push(ratio(diffs[k]));
            }
        }
    }
    samples
}

/// The `(1 - level) / 2` and `(1 + level) / 2` percentiles of the finite `values` (linear
/// interpolation between order statistics); NaN when none is finite.
pub fn percentile_interval(values: &[f64], level: f64) -> [f64; 2] {
    let mut finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    if finite.is_empty() {
        return [f64::NAN; 2];
    }
    finite.sort_by(f64::total_cmp);
    let at = |p: f64| {
        let x = p * (finite.len() - 1) as f64;
        let (lo, hi) = (x.floor() as usize, x.ceil() as usize);
        finite[lo] + (finite[hi] - finite[lo]) * (x - lo as f64)
    };
    [at((1.0 - level) / 2.0), at((1.0 + level) / 2.0)]
}

/// SplitMix64: a small, fixed, seedable generator (the intervals must not depend on a crate's
/// generator choice across versions).
struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (multiply-shift; the bias is below 2^-32 for these sizes).
    fn below(&mut self, n: usize) -> usize {
        ((u128::from(self.next()) * n as u128) >> 64) as usize
    }
}

/// `replicates.csv`: one row per method, balanced accuracies and differences as fractions.
pub fn csv(seeds: &[u64], rows: &[ReplicateRow]) -> String {
    let mut out = String::from(REPLICATES_HEAD);
    for seed in seeds {
        let _ = write!(out, ",seed_{seed}");
    }
    let _ = writeln!(out, ",{REPLICATES_TAIL}");
    let f = |v: f64| show(v, 6);
    for row in rows {
        out.push_str(&crate::report::field(&row.method));
        for a in &row.accuracy {
            let _ = write!(out, ",{}", a.map_or("n/a".to_string(), f));
        }
        let _ = write!(
            out,
            ",{},{},{},{},{},{},{}",
            f(row.mean),
            f(row.interval[0]),
            f(row.interval[1]),
            f(row.std),
            f(row.min),
            f(row.max),
            row.best_on
        );
        let _ = match &row.difference {
            Some(d) => writeln!(
                out,
                ",{},{},{},{}",
                crate::report::field(&d.reference),
                f(d.mean),
                f(d.interval[0]),
                f(d.interval[1])
            ),
            None => writeln!(out, ",,n/a,n/a,n/a"),
        };
    }
    out
}

/// `replicates.md`: the same in percent (differences in points), the best mean in bold.
pub fn markdown(seeds: &[u64], rows: &[ReplicateRow], bootstrap: &Bootstrap) -> String {
    let pct = |v: f64| show(100.0 * v, 1);
    let interval = |[lo, hi]: [f64; 2]| format!("[{}, {}]", pct(lo), pct(hi));
    let best_mean = rows
        .iter()
        .map(|r| r.mean)
        .filter(|m| !m.is_nan())
        .fold(f64::NEG_INFINITY, f64::max);
    let reference = rows
        .iter()
        .find_map(|r| r.difference.as_ref().map(|d| d.reference.clone()));
    let level = show(100.0 * bootstrap.level, 0);
    let mut md = String::from("# Replicates: overall balanced accuracy (%) per seed\n\n");
    let _ = writeln!(
        md,
        "{} independently generated benchmarks (seeds {}), each trained, calibrated and \
         evaluated from scratch with the same settings. std is the sample standard deviation \
         over the seeds; best on = seeds on which the row had the highest overall balanced \
         accuracy.\n",
        seeds.len(),
        seeds
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(", ")
    );
    let _ = writeln!(
        md,
        "The {level}% interval is a hierarchical percentile bootstrap ({} resamples, fixed \
         generator seed {:#x}): the seeds are resampled with replacement, then each drawn \
         seed's rollouts within every task; a resample's value is the mean over its seeds of \
         the pooled balanced accuracy. {}\n",
        bootstrap.resamples,
        bootstrap.seed,
        match &reference {
            Some(r) => format!(
                "diff = the row's minus the best baseline's (`{r}`, by mean) balanced accuracy \
                 in points, paired: both rows scored on the same resampled rollouts of the \
                 same seeds (the reference's own diff is 0 by construction)."
            ),
            None => "No row is a baseline: no differences.".to_string(),
        }
    );
    md.push_str("| Method |");
    for seed in seeds {
        let _ = write!(md, " seed {seed} |");
    }
    let _ = writeln!(
        md,
        " mean | {level}% CI | std | min | max | best on | diff | diff {level}% CI |"
    );
    md.push_str("|---|");
    for _ in seeds {
        md.push_str("---:|");
    }
    md.push_str("---:|---:|---:|---:|---:|---:|---:|---:|\n");
    for row in rows {
        let _ = write!(md, "| {} |", row.method);
        for a in &row.accuracy {
            let _ = write!(md, " {} |", a.map_or("n/a".to_string(), pct));
        }
        let mean = if row.mean == best_mean {
            format!("**{}**", pct(row.mean))
        } else {
            pct(row.mean)
        };
        let (diff, diff_ci) = match &row.difference {
            Some(d) => (pct(d.mean), interval(d.interval)),
            None => ("n/a".to_string(), "n/a".to_string()),
        };
        let _ = writeln!(
            md,
            " {mean} | {} | {} | {} | {} | {} | {diff} | {diff_ci} |",
            interval(row.interval),
            pct(row.std),
            pct(row.min),
            pct(row.max),
            row.best_on
        );
    }
    md
}

/// Per method (as [`overall_subsets`]: present on every task of every seed), its subsets pooled
/// over all the seeds' rollouts.
pub fn pooled_subsets(runs: &[(u64, Vec<TaskEval>)]) -> Vec<(String, Subsets)> {
    let all: Vec<TaskEval> = runs.iter().flat_map(|(_, evals)| evals.clone()).collect();
    overall_subsets(&all)
}

/// Fresh-demonstration false alarms per calibration rule pooled over the seeds: per task (its
/// demonstrations of every seed), then Overall (all of them; the claimed bound weighted by
/// demonstrations). Only rules measured on every seed of a task.
pub fn pooled_coverage(runs: &[(u64, Vec<TaskEval>)]) -> Vec<(String, Vec<Coverage>)> {
    let mut tasks: Vec<&str> = Vec::new();
    for (_, evals) in runs {
        for e in evals {
            if !tasks.contains(&e.task.as_str()) {
                tasks.push(&e.task);
            }
        }
    }
    let pool = |evals: &[&TaskEval]| -> Vec<Coverage> {
        let Some(first) = evals.first() else {
            return Vec::new();
        };
        first
            .coverage
            .iter()
            .filter_map(|c| {
                let rows: Option<Vec<&Coverage>> = evals
                    .iter()
                    .map(|e| e.coverage.iter().find(|d| d.rule == c.rule))
                    .collect();
                rows.map(|rows| pool_coverage(&c.rule, &rows))
            })
            .collect()
    };
    let mut out: Vec<(String, Vec<Coverage>)> = tasks
        .iter()
        .map(|task| {
            let evals: Vec<&TaskEval> = runs
                .iter()
                .flat_map(|(_, evals)| evals.iter().filter(|e| e.task == *task))
                .collect();
            (task.to_string(), pool(&evals))
        })
        .filter(|(_, rows)| !rows.is_empty())
        .collect();
    let all: Vec<&TaskEval> = runs.iter().flat_map(|(_, evals)| evals.iter()).collect();
    let overall = pool(&all);
    if !overall.is_empty() {
        out.push((OVERALL.to_string(), overall));
    }
    out
}

/// A rate with its 95% Clopper-Pearson interval, in percent: `12.5% [4.1, 28.0] (3/24)`.
fn rate_with_interval(c: Count) -> String {
    match clopper_pearson(c.alarms, c.episodes, 0.95) {
        Some((lo, hi)) => format!(
            "{}% [{}, {}] ({})",
            show(100.0 * c.rate(), 1),
            show(100.0 * lo, 1),
            show(100.0 * hi, 1),
            c.fraction()
        ),
        None => format!("n/a ({})", c.fraction()),
    }
}

/// `replicates.md`'s second part: every row's alarms pooled over the seeds (TPR, FPR, FPR on
/// harmless successes and on perturbed survivors, with exact intervals) and the
/// fresh-demonstration false-alarm rate of each calibration rule.
pub fn pooled_markdown(runs: &[(u64, Vec<TaskEval>)]) -> String {
    let mut md = String::from("\n## Pooled over the seeds: alarms by kind of rollout\n\n");
    md.push_str(
        "Counts summed over every seed's rollouts of every task; intervals are 95% \
         Clopper-Pearson (exact binomial) on the pooled counts, which treat the rollouts as \
         independent (they ignore the seed-to-seed variation the bootstrap above includes). \
         Harmless successes: only the scene varied (distractors, mild shifts); perturbed \
         survivors: an induced error that the execution survived.\n\n",
    );
    md.push_str(
        "| Method | TPR | FPR | FPR harmless successes | FPR perturbed survivors |\n\
         |---|---:|---:|---:|---:|\n",
    );
    for (method, sub) in pooled_subsets(runs) {
        let mut failures = Count::default();
        sub.by_mode.iter().for_each(|(_, c)| failures.merge(*c));
        let mut successes = Count::default();
        [sub.harmless, sub.perturbed, sub.demo, sub.unknown]
            .into_iter()
            .for_each(|c| successes.merge(c));
        let _ = writeln!(
            md,
            "| {method} | {} | {} | {} | {} |",
            rate_with_interval(failures),
            rate_with_interval(successes),
            rate_with_interval(sub.harmless),
            rate_with_interval(sub.perturbed),
        );
    }
    let coverage = pooled_coverage(runs);
    md.push_str("\n## Pooled over the seeds: false alarms on fresh demonstrations\n\n");
    if coverage.is_empty() {
        md.push_str("Not measured: the runs had no fresh demonstrations.\n");
        return md;
    }
    md.push_str(
        "Fresh demonstrations are never trained or calibrated on; a false alarm is one the \
         detector alarmed on. The detector rule claims at most its achieved alpha, the \
         relationship rule only the union bound R x alpha. Interval: 95% Clopper-Pearson.\n\n\
         | task | rule | thresholds | false alarms | 95% interval | claimed bound | what it shows |\n\
         |---|---|---|---:|---|---:|---|\n",
    );
    for (task, rows) in &coverage {
        for c in rows {
            let _ = writeln!(
                md,
                "| {task} | {} | {} | {}/{} = {}% | [{}%, {}%] | {}% | {} |",
                c.rule,
                if c.deployed { "bundle" } else { "recalibrated" },
                c.false_alarms,
                c.demos,
                show(100.0 * c.rate, 1),
                show(100.0 * c.interval[0], 1),
                show(100.0 * c.interval[1], 1),
                show(100.0 * c.claimed_bound, 1),
                coverage_verdict(c)
            );
        }
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluate::synthetic;

    /// Alarm of a row on one rollout: `Some((step, relationship))` or none.
    type Alarm = Option<(usize, usize)>;

    /// A task of `n` rollouts (every third one fails) and rows that each get a rollout right
    /// unless `wrong(row, episode)`.
    fn task(name: &str, n: usize, rows: &[&str], wrong: &dyn Fn(usize, usize) -> bool) -> TaskEval {
        let truths: Vec<(bool, Option<usize>, Option<&str>)> = (0..n)
            .map(|e| {
                let success = e % 3 != 0;
                (
                    success,
                    (!success).then_some(4),
                    (!success).then_some("a-b"),
                )
            })
            .collect();
        let rows: Vec<(&str, Vec<Alarm>)> = rows
            .iter()
            .enumerate()
            .map(|(r, name)| {
                let alarms = truths
                    .iter()
                    .enumerate()
                    .map(|(e, (success, _, _))| (*success == wrong(r, e)).then_some((5, 0)))
                    .collect();
                (*name, alarms)
            })
            .collect();
        synthetic::task(name, 10, &truths, &rows)
    }

    /// Row errors from a hash of (seed, row, episode): about `rate[row]` of the rollouts wrong.
    fn errors(seed: u64, rate: [f64; 3]) -> impl Fn(usize, usize) -> bool {
        move |r, e| {
            let mut g = SplitMix64(seed * 1_000_003 + (r as u64) * 7919 + e as u64);
            ((g.next() >> 11) as f64) < rate[r] * (1u64 << 53) as f64
        }
    }

    const ROWS: [&str; 3] = ["RAFAIL (gate)", "logpZO (mean)", "RND (max)"];

    fn runs(seeds: &[u64], n: usize) -> Vec<(u64, Vec<TaskEval>)> {
        seeds
            .iter()
            .map(|&s| {
                let wrong = errors(s, [0.2, 0.3, 0.4]);
                (
                    s,
                    vec![
                        task("a", n, &ROWS, &wrong),
                        task("b", n, &ROWS, &|r, e| wrong(r, e + 10_000)),
                    ],
                )
            })
            .collect()
    }

    #[test]
    fn intervals_contain_the_mean_shrink_with_more_rollouts_and_are_deterministic() {
        let bootstrap = Bootstrap::default();
        let few = summarise(&runs(&[7, 8, 9], 30), &bootstrap);
        let many = summarise(&runs(&[7, 8, 9], 300), &bootstrap);
        for rows in [&few, &many] {
            for row in rows.iter() {
                let [lo, hi] = row.interval;
                assert!(lo < row.mean && row.mean < hi, "{row:?}");
            }
        }
        for (f, m) in few.iter().zip(&many) {
            let width = |r: &ReplicateRow| r.interval[1] - r.interval[0];
            // Ten times the rollouts: the episode part of the width shrinks by about sqrt(10).
            assert!(width(m) < 0.6 * width(f), "{} vs {}", width(m), width(f));
        }
        assert_eq!(few, summarise(&runs(&[7, 8, 9], 30), &bootstrap));
        let other = Bootstrap {
            seed: 1,
            ..bootstrap
        };
        assert_ne!(few, summarise(&runs(&[7, 8, 9], 30), &other));
    }

    #[test]
    fn the_reference_is_the_best_baseline_and_its_paired_difference_is_exactly_zero() {
        let rows = summarise(&runs(&[7, 8, 9], 60), &Bootstrap::default());
        // logpZO (about 30% wrong) beats RND (40%); RAFAIL is no baseline.
        for row in &rows {
            let d = row.difference.as_ref().unwrap();
            assert_eq!(d.reference, "logpZO (mean)");
        }
        let reference = &rows[1];
        let d = reference.difference.as_ref().unwrap();
        assert_eq!(d.mean, 0.0);
        assert_eq!(d.interval, [0.0, 0.0]);
        assert!(d.per_seed.iter().all(|v| *v == Some(0.0)));
        // The gate (about 20% wrong) is ahead: per seed, in the mean, and the paired interval
        // (narrower than the gap of the two unpaired intervals would suggest) excludes 0.
        let gate = &rows[0];
        let d = gate.difference.as_ref().unwrap();
        assert!((d.mean - (gate.mean - reference.mean)).abs() < 1e-12);
        assert!(d.interval[0] > 0.0 && d.interval[0] < d.mean && d.mean < d.interval[1]);
        let unpaired =
            (gate.interval[1] - gate.interval[0]) + (reference.interval[1] - reference.interval[0]);
        assert!(d.interval[1] - d.interval[0] < unpaired);
    }

    #[test]
    fn no_baseline_no_difference_and_a_missing_row_is_na() {
        let mut runs = runs(&[7, 8], 12);
        for (_, evals) in &mut runs {
            for eval in evals.iter_mut() {
                eval.methods.retain(|m| m.name.starts_with("RAFAIL"));
            }
        }
        // A row on seed 8 only, and on one of its two tasks: no Overall number anywhere.
        let partial = crate::MethodEval {
            name: "Scene".to_string(),
            ..runs[1].1[0].methods[0].clone()
        };
        runs[1].1[0].methods.push(partial);
        let rows = summarise(&runs, &Bootstrap::default());
        assert_eq!(rows.len(), 1, "{rows:?}");
        assert!(rows[0].difference.is_none());
        let text = csv(&[7, 8], &rows);
        assert!(
            text.lines().nth(1).unwrap().ends_with(",,n/a,n/a,n/a"),
            "{text}"
        );
        assert!(markdown(&[7, 8], &rows, &Bootstrap::default()).contains("No row is a baseline"));
    }

    #[test]
    fn per_seed_values_and_tables_by_hand() {
        // Seed 7: A catches the failure and is silent on both successes (1.0), B alarms on
        // everything (0.5). Seed 8: A misses the failure (0.5), B as before.
        let truths = [
            (false, Some(2), Some("a-b")),
            (true, None, None),
            (true, None, None),
        ];
        let seed = |a: Vec<Alarm>| {
            vec![synthetic::task(
                "a",
                10,
                &truths,
                &[("RAFAIL (gate)", a), ("B", vec![Some((1, 0)); 3])],
            )]
        };
        let runs = vec![
            (7, seed(vec![Some((3, 0)), None, None])),
            (8, seed(vec![None, None, None])),
        ];
        let rows = summarise(&runs, &Bootstrap::default());
        let a = &rows[0];
        assert_eq!(a.accuracy, [Some(1.0), Some(0.5)]);
        assert_eq!((a.mean, a.min, a.max, a.best_on), (0.75, 0.5, 1.0, 2));
        // Deviations +-0.25 about 0.75: sqrt(0.125 / 1).
        assert!((a.std - 0.125f64.sqrt()).abs() < 1e-12);
        let d = a.difference.as_ref().unwrap();
        assert_eq!(d.reference, "B");
        assert_eq!(d.per_seed, [Some(0.5), Some(0.0)]);
        assert_eq!(d.mean, 0.25);
        // B is 0.5 on every resample with a failure and a success drawn.
        let b = &rows[1];
        assert_eq!((b.mean, b.best_on), (0.5, 1));
        assert_eq!(b.interval, [0.5, 0.5]);

        let text = csv(&[7, 8], &rows);
        let mut lines = text.lines();
        assert_eq!(
            lines.next(),
            Some(
                "method,seed_7,seed_8,mean,ci_low,ci_high,std,min,max,best_on,reference,diff,\
                 diff_low,diff_high"
            )
        );
        let gate = lines.next().unwrap();
        assert!(
            gate.starts_with("RAFAIL (gate),1.000000,0.500000,0.750000,"),
            "{gate}"
        );
        assert!(gate.contains(",2,B,0.250000,"), "{gate}");
        let md = markdown(&[7, 8], &rows, &Bootstrap::default());
        assert!(
            md.contains("| RAFAIL (gate) | 100.0 | 50.0 | **75.0** | ["),
            "{md}"
        );
        assert!(
            md.contains("| B | 50.0 | 50.0 | 50.0 | [50.0, 50.0] |"),
            "{md}"
        );
        assert!(md.contains("| 0.0 | [0.0, 0.0] |"), "{md}");
        assert!(md.contains("(`B`, by mean)"), "{md}");
    }

    #[test]
    fn percentiles_interpolate_and_skip_nan() {
        let v = [3.0, f64::NAN, 1.0, 2.0, 0.0, 4.0];
        assert_eq!(percentile_interval(&v, 0.5), [1.0, 3.0]);
        let [lo, hi] = percentile_interval(&v, 0.95);
        assert!(
            (lo - 0.1).abs() < 1e-12 && (hi - 3.9).abs() < 1e-12,
            "{lo} {hi}"
        );
        assert!(percentile_interval(&[f64::NAN], 0.95)[0].is_nan());
    }
    #[test]
    fn pooled_tables_sum_every_seed_and_task_and_pool_coverage_per_task_then_overall() {
        let mut runs = runs(&[7, 8], 30);
        for (seed, evals) in &mut runs {
            let seed = *seed as usize;
            for eval in evals.iter_mut() {
                for (e, truth) in eval.episodes.iter_mut().enumerate() {
                    if truth.success {
                        let mode = if e % 2 == 0 {
                            "harmless"
                        } else {
                            "fast_transport"
                        };
                        truth.mode = Some(mode.to_string());
                    }
                }
                let false_alarms = seed - 4; // 3 on seed 7, 4 on seed 8
                eval.coverage = vec![Coverage {
                    rule: "detector".to_string(),
                    method: "RAFAIL (gate)".to_string(),
                    deployed: true,
                    false_alarms,
                    demos: 30,
                    rate: false_alarms as f64 / 30.0,
                    interval: [0.0, 1.0],
                    target_alpha: 0.1,
                    achieved_alpha: 1.0 / 13.0,
                    claimed_bound: 1.0 / 13.0,
                    bound: "alpha".to_string(),
                }];
            }
        }
        let pooled = pooled_subsets(&runs);
        assert_eq!(pooled.len(), ROWS.len());
        let gate = &pooled[0].1;
        // 20 successes per task (every third rollout fails), half of them harmless.
        assert_eq!((gate.harmless.episodes, gate.perturbed.episodes), (40, 40));
        let alarms: usize = runs
            .iter()
            .flat_map(|(_, evals)| evals)
            .map(|e| crate::metrics::subsets(e, 0).harmless.alarms)
            .sum();
        assert_eq!(gate.harmless.alarms, alarms);

        let coverage = pooled_coverage(&runs);
        let tasks: Vec<&str> = coverage.iter().map(|(t, _)| t.as_str()).collect();
        assert_eq!(tasks, ["a", "b", OVERALL]);
        assert_eq!(
            (coverage[0].1[0].false_alarms, coverage[0].1[0].demos),
            (7, 60)
        );
        assert_eq!(
            (coverage[2].1[0].false_alarms, coverage[2].1[0].demos),
            (14, 120)
        );
        let md = pooled_markdown(&runs);
        assert!(
            md.contains("| a | detector | bundle | 7/60 = 11.7% |"),
            "{md}"
        );
        assert!(md.contains(&format!("({alarms}/40)")), "{md}");
        // A rule missing on one seed is not pooled: no coverage section rows.
        runs[1].1.iter_mut().for_each(|e| e.coverage.clear());
        assert!(pooled_coverage(&runs).is_empty());
        assert!(pooled_markdown(&runs).contains("Not measured"));
    }
}
