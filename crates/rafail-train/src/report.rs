//! `training-report/`: the loss curves as SVG, `report.json` (everything the run measured) and
//! a short `report.md` for people.

use std::fmt::Write as _;
use std::path::Path;

use plotters::prelude::*;
use rafail_labelers::LossCurve;

use firmware_like_runtime::tables::{CalibrationRule, Combine};

use crate::config::CalibrationMethod;
use crate::pipeline::{LevelReport, TrainingReport};

/// Writes the report into `dir` (created if missing).
pub fn write_report(dir: &Path, report: &TrainingReport) -> Result<(), String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    for curve in &report.curves {
        let path = dir.join(format!("loss_{}.svg", curve.name.replace(' ', "_")));
        plot_curve(&path, curve).map_err(|e| format!("{}: {e}", path.display()))?;
    }
    let json = serde_json::to_string_pretty(report).map_err(|e| e.to_string())?;
    let path = dir.join("report.json");
    std::fs::write(&path, json).map_err(|e| format!("{}: {e}", path.display()))?;
    let path = dir.join("report.md");
    std::fs::write(&path, markdown(report)).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(())
}

/// The anchors' table: which labeler scores became importance 0 and 1.
fn importance_levels(md: &mut String, levels: &LevelReport) {
    let _ = writeln!(
        md,
        "\n## Importance levels\n\nThe labeler's scores per relationship mapped to 0 at `low` and 1 at `high` \
         (medians of the demonstrations' minima and maxima); unranked relationships get {} at every frame.\n\n\
         | relationship | low | high | ranked |\n|---|---:|---:|---|",
        levels.unranked_level
    );
    for (name, level) in &levels.relationships {
        let _ = writeln!(
            md,
            "| {name} | {:.3} | {:.3} | {} |",
            level.low,
            level.high,
            if level.ranked { "yes" } else { "no" }
        );
    }
}

/// Mean of the first and last tenth of a series (how much a loss went down).
pub fn first_last(values: &[f32]) -> (f32, f32) {
    let n = (values.len() / 10).max(1).min(values.len());
    let mean = |xs: &[f32]| xs.iter().sum::<f32>() / xs.len().max(1) as f32;
    (mean(&values[..n]), mean(&values[values.len() - n..]))
}

fn markdown(report: &TrainingReport) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# Training report: {}\n", report.task);
    let _ = writeln!(
        md,
        "Store `{}` (fingerprint `{:016x}`): training episodes {:?}, calibration episodes {:?}, {} preference pairs.\n",
        report.data,
        report.data_hash,
        report.training_episodes,
        report.calibration_episodes,
        report.preference_pairs
    );
    let _ = writeln!(md, "## Time per stage\n\n| stage | seconds |\n|---|---:|");
    for (stage, s) in &report.seconds {
        let _ = writeln!(md, "| {stage} | {s:.1} |");
    }
    let total: f64 = report.seconds.iter().map(|(_, s)| s).sum();
    let _ = writeln!(md, "| total | {total:.1} |\n");
    let _ = writeln!(
        md,
        "## Losses (mean of the first and last tenth of the steps)\n\n| model | first | last | curve |\n|---|---:|---:|---|"
    );
    for curve in &report.curves {
        let (first, last) = first_last(&curve.total);
        let _ = writeln!(
            md,
            "| {} | {first:.4} | {last:.4} | loss_{}.svg |",
            curve.name,
            curve.name.replace(' ', "_")
        );
    }
    if let Some(levels) = &report.importance_levels {
        importance_levels(&mut md, levels);
    }
    if let Some(q) = &report.quality {
        let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len().max(1) as f64;
        let _ = writeln!(md, "\n## Labels against ground truth\n");
        let _ = writeln!(
            md,
            "- progress labeler: Spearman mean {:.3}, min {:.3} over {} demonstrations",
            mean(&q.progress_spearman),
            q.progress_spearman
                .iter()
                .cloned()
                .fold(f64::INFINITY, f64::min),
            q.progress_spearman.len()
        );
        let _ = writeln!(
            md,
            "- importance labeler: same side of theta_imp as the truth {:?}",
            q.importance_accuracy
                .iter()
                .map(|a| format!("{:.1}%", 100.0 * a))
                .collect::<Vec<_>>()
        );
        let _ = writeln!(
            md,
            "- estimator on the calibration demonstrations (held out: each fold's estimator with cross-fitting): progress Spearman {:?}, importance side accuracy {:?}",
            q.estimator_progress_spearman
                .iter()
                .map(|s| format!("{s:.3}"))
                .collect::<Vec<_>>(),
            q.estimator_importance_accuracy
                .iter()
                .map(|a| format!("{:.1}%", 100.0 * a))
                .collect::<Vec<_>>()
        );
    }
    let _ = writeln!(
        md,
        "\n## Calibration ({}, {} rule, alpha {} target, {} achieved)\n\n{}\n",
        match report.calibration_method {
            CalibrationMethod::Split => "split conformal".to_string(),
            CalibrationMethod::CrossFit =>
                format!("cross-fitted conformal, {} folds", report.folds.len()),
        },
        report.calibration_rule.as_str(),
        report.alpha,
        report.achieved_alpha,
        match report.calibration_method {
            CalibrationMethod::Split => format!(
                "Held-out demonstrations {:?}, scored by the finished networks.",
                report.calibration_episodes
            ),
            CalibrationMethod::CrossFit => format!(
                "Folds {:?}: each fold scored by {} trained on the other folds{}; the deployed \
                 networks trained on all of them.",
                report.folds,
                if report.config.split.cross_fit_encoder {
                    "an encoder, RND scorers and an estimator"
                } else {
                    "RND scorers and an estimator"
                },
                if report.config.split.cross_fit_encoder {
                    ""
                } else {
                    " (the encoder trained on every demonstration)"
                }
            ),
        }
    );
    let _ = writeln!(md, "{}\n", guarantee(report));
    if let Some(theta) = report.detector_threshold {
        let _ = writeln!(
            md,
            "Detector threshold theta = {theta:.5} on the episode statistic S = {}; deployed \
             thresholds theta * c_k. Scales c_k (quantile {} of each scorer's RND scores on its \
             own training frames): deployed {:?}; per calibration episode (its fold's scorers) \
             {:?}.\n",
            match report.combine {
                Combine::Max => {
                    "max over relationships of the persistent maximum of gated score / c_k \
                     (detection.combine = max)"
                }
                Combine::Sum => {
                    "the persistent maximum over time of the sum over relationships of gated \
                     score / c_k (detection.combine = sum; the per-relationship maxima below \
                     did not set theta)"
                }
            },
            report.config.calibration.scale_quantile,
            report.scales,
            report.fold_scales
        );
    }
    if let Some(threshold) = report.progress_threshold {
        let text = if report.combine == Combine::Sum {
            format!(
                "Progress regression: the drop of the moving average of progress below the \
                 episode's peak adds `drop / {threshold:.4}` to the summed shares ({threshold:.4} \
                 = theta times the calibration episodes' largest drop; each calibration \
                 episode's drop was measured against the other episodes' largest).\n"
            )
        } else {
            format!(
                "Progress regression: the detector also alarms when its moving average of \
                 progress falls more than {threshold:.4} below the episode's peak (the quantile, \
                 at half of alpha, of the calibration episodes' largest drops; the relationship \
                 thresholds take the other half).\n"
            )
        };
        let _ = writeln!(md, "{text}");
    }
    let _ = writeln!(
        md,
        "| relationship | threshold | rank | episode maxima | note |\n|---|---:|---:|---|---|"
    );
    for c in &report.calibration {
        let note = match (c.clamped, c.ungated_fallback) {
            (true, true) => {
                "too few episodes for alpha: largest used; never gated in: ungated maxima"
            }
            (true, false) => "too few episodes for alpha: largest used",
            (false, true) => "never gated in: ungated maxima",
            (false, false) => "",
        };
        let _ = writeln!(
            md,
            "| {} | {:.5} | {} | {:?} | {note} |",
            c.name, c.threshold, c.rank, c.episode_maxima
        );
    }
    if let Some(v) = &report.untrained_encoder {
        let _ = writeln!(
            md,
            "\n## Untrained-encoder variant\n\nThe relationship encoder left at its seeded \
             initialisation; RND scorers (deployed and per fold) trained on its latents; the \
             same fold estimators; calibrated by the same rule. Thresholds {:?} (achieved alpha \
             {}), scales {:?}.",
            v.thresholds, v.achieved_alpha, v.scales
        );
    }
    let _ = writeln!(
        md,
        "\n## Configuration\n\n```toml\n{}```",
        report.config.to_toml()
    );
    md
}

/// What the thresholds guarantee, exactly (METHOD.md 2.F), for the report's rule and method.
pub fn guarantee(report: &TrainingReport) -> String {
    let n = report.calibration_episodes.len();
    let r = report.calibration.len();
    let a = report.achieved_alpha;
    let bound = match report.calibration_rule {
        CalibrationRule::Relationship => format!(
            "**What alpha bounds (relationship rule).** Each relationship's threshold is the \
             ceil((n+1)(1-alpha))-th smallest of its n = {n} calibration statistics, so on a new \
             demonstration exchangeable with the calibration ones each relationship alone fires \
             with probability at most {a:.4}. The detector alarms when any of the {r} \
             relationships fires: its own false-alarm rate is bounded only by R * alpha = \
             {:.4} (union bound).",
            (r as f32 * a).min(1.0)
        ),
        CalibrationRule::Detector => format!(
            "**What alpha bounds (detector rule).** One threshold theta, the \
             ceil((n+1)(1-alpha))-th smallest of the n = {n} calibration episodes' statistics S, \
             deployed as theta * c_k per relationship (the detector fires exactly when S > theta): \
             P(false alarm on a new demonstration exchangeable with the calibration ones) <= \
             {a:.4}, marginally (over the calibration draw and the new demonstration), per \
             episode, for the whole detector, provided the scorers and the scales c_k did not \
             see those episodes."
        ),
    };
    let who = match report.calibration_method {
        CalibrationMethod::Split => {
            "With `split` that holds for the deployed model itself: its encoder, scorers and \
             estimator (and the detector rule's scales) were fitted on the training split only."
                .to_string()
        }
        CalibrationMethod::CrossFit => format!(
            "With cross-fitting that holds for each fold's model on its held-out fold (its RND \
             scorers{} were fitted on the other folds{}). The deployed model, \
             retrained on every demonstration and given thresholds from the folds' statistics, \
             carries no finite-sample guarantee: `rafail eval` measures its false-alarm rate on \
             fresh demonstrations.",
            match report.calibration_rule {
                CalibrationRule::Relationship => " and estimator",
                CalibrationRule::Detector => ", estimator and scales",
            },
            if report.config.split.cross_fit_encoder {
                ", and so was its encoder"
            } else {
                "; the shared encoder saw every demonstration, so even this holds only as far as \
                 the encoder's latents do not depend on the held-out fold"
            }
        ),
    };
    format!(
        "{bound} {who} The labelers, trained on preferences over every demonstration, are \
         taken as fixed."
    )
}

/// Registers the embedded Noto Sans as plotters' `sans-serif` (once per process): plotters lays
/// out text with ab_glyph and finds no font otherwise. Every plot of the project calls it.
pub fn register_plot_fonts() -> Result<(), String> {
    static REGISTERED: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            plotters::style::register_font(
                "sans-serif",
                plotters::style::FontStyle::Normal,
                ttf_noto_sans::REGULAR,
            )
            .map_err(|_| "the embedded Noto Sans font did not parse".to_string())
        })
        .clone()
}

fn plot_curve(path: &Path, curve: &LossCurve) -> Result<(), Box<dyn std::error::Error>> {
    register_plot_fonts()?;
    let root = SVGBackend::new(path, (720, 420)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut series: Vec<(String, &[f32])> = vec![("total".to_string(), &curve.total)];
    for (name, values) in &curve.components {
        series.push((name.clone(), values));
    }
    let steps = curve.total.len().max(2);
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for (_, values) in &series {
        for &v in values.iter().filter(|v| v.is_finite()) {
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    if !(lo.is_finite() && hi.is_finite()) {
        lo = 0.0;
        hi = 1.0;
    }
    if hi - lo < 1e-6 {
        hi = lo + 1e-6;
    }
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("{} loss", curve.name), ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(0..steps, lo..hi)?;
    chart
        .configure_mesh()
        .x_desc("step")
        .y_desc("loss")
        .draw()?;
    let palette = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK];
    for (i, (name, values)) in series.iter().enumerate() {
        let colour = palette[i % palette.len()];
        // Smooth with a moving average so the trend is visible through minibatch noise.
        let window = (values.len() / 50).max(1);
        let smoothed: Vec<(usize, f32)> = (0..values.len())
            .map(|s| {
                let from = s.saturating_sub(window - 1);
                let slice = &values[from..=s];
                (s, slice.iter().sum::<f32>() / slice.len() as f32)
            })
            .collect();
        chart
            .draw_series(LineSeries::new(smoothed, colour.stroke_width(2)))?
            .label(name.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], colour));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}
