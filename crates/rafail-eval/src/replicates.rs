//! Replicates: the same evaluation on several independently generated benchmarks (one per seed),
//! summarised per method by its overall balanced accuracy over the seeds (mean, sample standard
//! deviation, range) and how often it was the best row. A single benchmark of 60 rollouts per
//! task moves a task's FPR by 3-5 points per false alarm, so a ranking is only worth what it
//! keeps over replicates; `rafail demo --seeds` writes this summary.

use std::fmt::Write as _;

use crate::metrics::{Metrics, best_balanced_accuracy, show};

/// `replicates.csv` header before the per-seed columns (`seed_<N>`, one per replicate) and
/// after them [`REPLICATES_TAIL`].
pub const REPLICATES_HEAD: &str = "method";
/// `replicates.csv` header after the per-seed columns.
pub const REPLICATES_TAIL: &str = "mean,std,min,max,best_on";

/// One method over the replicates.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplicateRow {
    /// Method (row) name.
    pub method: String,
    /// Overall balanced accuracy per replicate, in seed order (`None`: no Overall row there).
    pub accuracy: Vec<Option<f64>>,
    /// Mean over the replicates that have the row (NaN when none).
    pub mean: f64,
    /// Sample standard deviation (n - 1; NaN with fewer than two).
    pub std: f64,
    /// Smallest and largest.
    pub min: f64,
    /// See `min`.
    pub max: f64,
    /// Replicates on which this row had the highest overall balanced accuracy (ties count for
    /// every tied row).
    pub best_on: usize,
}

/// The summary of `runs`, each a seed and its overall rows (`metrics::overall`); methods in
/// the order they first appear.
pub fn summarise(runs: &[(u64, Vec<(String, Metrics)>)]) -> Vec<ReplicateRow> {
    let mut methods: Vec<&str> = Vec::new();
    for (_, rows) in runs {
        for (name, _) in rows {
            if !methods.contains(&name.as_str()) {
                methods.push(name);
            }
        }
    }
    let best: Vec<f64> = runs
        .iter()
        .map(|(_, rows)| best_balanced_accuracy(rows))
        .collect();
    methods
        .into_iter()
        .map(|method| {
            let accuracy: Vec<Option<f64>> = runs
                .iter()
                .map(|(_, rows)| {
                    rows.iter()
                        .find(|(name, _)| name == method)
                        .map(|(_, m)| m.balanced_accuracy)
                        .filter(|a| !a.is_nan())
                })
                .collect();
            let present: Vec<f64> = accuracy.iter().flatten().copied().collect();
            let n = present.len() as f64;
            let mean = if present.is_empty() {
                f64::NAN
            } else {
                present.iter().sum::<f64>() / n
            };
            let std = if present.len() < 2 {
                f64::NAN
            } else {
                (present.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
            };
            let min = present.iter().copied().fold(f64::NAN, f64::min);
            let max = present.iter().copied().fold(f64::NAN, f64::max);
            let best_on = accuracy
                .iter()
                .zip(&best)
                .filter(|(a, b)| a.is_some_and(|a| a == **b))
                .count();
            ReplicateRow {
                method: method.to_string(),
                accuracy,
                mean,
                std,
                min,
                max,
                best_on,
            }
        })
        .collect()
}

/// `replicates.csv`: one row per method, balanced accuracies as fractions.
pub fn csv(seeds: &[u64], rows: &[ReplicateRow]) -> String {
    let mut out = String::from(REPLICATES_HEAD);
    for seed in seeds {
        let _ = write!(out, ",seed_{seed}");
    }
    let _ = writeln!(out, ",{REPLICATES_TAIL}");
    for row in rows {
        out.push_str(&crate::report::field(&row.method));
        for a in &row.accuracy {
            let _ = write!(
                out,
                ",{}",
                a.map_or("n/a".to_string(), |a| format!("{a:.6}"))
            );
        }
        let _ = writeln!(
            out,
            ",{},{},{},{},{}",
            show(row.mean, 6),
            show(row.std, 6),
            show(row.min, 6),
            show(row.max, 6),
            row.best_on
        );
    }
    out
}

/// `replicates.md`: the same in percent, the best mean in bold.
pub fn markdown(seeds: &[u64], rows: &[ReplicateRow]) -> String {
    let pct = |v: f64| show(100.0 * v, 1);
    let best_mean = rows
        .iter()
        .map(|r| r.mean)
        .filter(|m| !m.is_nan())
        .fold(f64::NEG_INFINITY, f64::max);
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
    md.push_str("| Method |");
    for seed in seeds {
        let _ = write!(md, " seed {seed} |");
    }
    md.push_str(" mean | std | min | max | best on |\n|---|");
    for _ in seeds {
        md.push_str("---:|");
    }
    md.push_str("---:|---:|---:|---:|---:|\n");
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
        let _ = writeln!(
            md,
            " {mean} | {} | {} | {} | {} |",
            pct(row.std),
            pct(row.min),
            pct(row.max),
            row.best_on
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::Confusion;

    fn row(name: &str, balanced_accuracy: f64) -> (String, Metrics) {
        let metrics = Metrics {
            confusion: Confusion::default(),
            tpr: f64::NAN,
            fpr: f64::NAN,
            balanced_accuracy,
            delays: Vec::new(),
            mean_delay: f64::NAN,
            attributed: 0,
            attribution_agreed: 0,
            attribution_agreement: f64::NAN,
        };
        (name.to_string(), metrics)
    }

    #[test]
    fn summary_by_hand() {
        let runs = vec![
            (7, vec![row("A", 0.70), row("B", 0.60)]),
            (8, vec![row("A", 0.60), row("B", 0.65), row("C", 0.9)]),
            (9, vec![row("A", 0.80), row("B", f64::NAN)]),
        ];
        let rows = summarise(&runs);
        let names: Vec<&str> = rows.iter().map(|r| r.method.as_str()).collect();
        assert_eq!(names, ["A", "B", "C"]);
        let a = &rows[0];
        assert_eq!(a.accuracy, [Some(0.70), Some(0.60), Some(0.80)]);
        assert!((a.mean - 0.70).abs() < 1e-12);
        // Deviations -0.1, 0, +0.1 about 0.7: sqrt(0.02 / 2).
        assert!((a.std - 0.1).abs() < 1e-12, "{}", a.std);
        assert_eq!((a.min, a.max), (0.60, 0.80));
        // Best on seed 7 (0.70 > 0.60) and seed 9 (B has no number there); C wins seed 8.
        assert_eq!(a.best_on, 2);
        let b = &rows[1];
        assert_eq!(b.accuracy, [Some(0.60), Some(0.65), None]);
        assert!((b.mean - 0.625).abs() < 1e-12);
        assert_eq!(b.best_on, 0);
        let c = &rows[2];
        assert_eq!(c.accuracy, [None, Some(0.9), None]);
        assert!(c.std.is_nan());
        assert_eq!(c.best_on, 1);

        let seeds = [7, 8, 9];
        let text = csv(&seeds, &rows);
        let mut lines = text.lines();
        assert_eq!(
            lines.next(),
            Some("method,seed_7,seed_8,seed_9,mean,std,min,max,best_on")
        );
        assert_eq!(
            lines.next(),
            Some("A,0.700000,0.600000,0.800000,0.700000,0.100000,0.600000,0.800000,2")
        );
        assert_eq!(
            lines.nth(1),
            Some("C,n/a,0.900000,n/a,0.900000,n/a,0.900000,0.900000,1")
        );
        let md = markdown(&seeds, &rows);
        assert!(
            md.contains("| A | 70.0 | 60.0 | 80.0 | 70.0 | 10.0 | 60.0 | 80.0 | 2 |"),
            "{md}"
        );
        assert!(
            md.contains("| C | n/a | 90.0 | n/a | **90.0** | n/a | 90.0 | 90.0 | 1 |"),
            "{md}"
        );
    }
}
