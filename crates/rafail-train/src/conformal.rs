//! Split conformal calibration (METHOD.md 2.F), under either rule of `detection.calibration`
//! ([`calibrate`]):
//!
//! - `relationship` (the paper's): per relationship, the finite-sample quantile of the
//!   calibration episodes' maximum gated score (with `detection.evidence_ticks > 1`, of its
//!   moving average); with a persistence of `m` ticks (`detection.persistence_ticks`), of
//!   their maximum over time of the running minimum of `m`
//!   consecutive gated scores. A relationship fires on an episode exactly when that statistic
//!   exceeds its threshold, so alpha bounds each relationship; the detector only by `R * alpha`.
//! - `detector`: one quantile `theta` of the episode statistic `S = max_k stat_k / c_k` (the same
//!   per-relationship statistic over a scale `c_k` fitted on training data only,
//!   [`training_scale`]), deployed as the thresholds `theta * c_k`. The detector fires on an
//!   episode exactly when `S > theta` (up to one float rounding at a tie), so alpha bounds the
//!   whole detector, and the runtime needs no other rule. With `detection.combine = "sum"` the
//!   episode statistic is `S = max_t sum_k e_k(t) / c_k` instead (the runtime's summed rule).

use firmware_like_runtime::decision::{Evidence, ProgressRegression, gated_statistic};
use firmware_like_runtime::tables::{CalibrationRule, Combine, Detection, GateMode};
use serde::Serialize;

use crate::replay::StepRecord;

/// The threshold for `n` calibration episode maxima `scores` at miscoverage `alpha`: the
/// `ceil((n + 1)(1 - alpha))`-th smallest score. With that threshold a new successful episode
/// (exchangeable with the calibration ones) alarms with probability at most `alpha`.
///
/// The quantile exists only when `ceil((n + 1)(1 - alpha)) <= n`, i.e. `alpha >= 1 / (n + 1)`.
/// Below that, [`Quantile::clamped`] says so and the largest score is used: the guarantee then
/// holds for the achieved `alpha = 1 / (n + 1)` only.
pub fn split_quantile(scores: &[f32], alpha: f32) -> Option<Quantile> {
    if scores.is_empty() || !(alpha > 0.0 && alpha < 1.0) || scores.iter().any(|s| s.is_nan()) {
        return None;
    }
    let n = scores.len();
    let mut sorted = scores.to_vec();
    sorted.sort_by(f32::total_cmp);
    let rank = quantile_rank(n, alpha);
    let clamped = rank > n;
    let threshold = sorted[rank.min(n) - 1];
    let achieved_alpha = if clamped {
        1.0 / (n as f32 + 1.0)
    } else {
        alpha
    };
    Some(Quantile {
        threshold,
        rank,
        clamped,
        achieved_alpha,
    })
}

/// `ceil((n + 1)(1 - alpha))`, computed so that exact products (alpha = 0.25, n = 3) do not
/// round up by one ulp.
pub fn quantile_rank(n: usize, alpha: f32) -> usize {
    let x = (n as f64 + 1.0) * (1.0 - f64::from(alpha));
    let nearest = x.round();
    if (x - nearest).abs() < 1e-9 {
        nearest as usize
    } else {
        x.ceil() as usize
    }
}

/// A split-CP threshold and how it was obtained.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quantile {
    /// The threshold.
    pub threshold: f32,
    /// `ceil((n + 1)(1 - alpha))` (1-based rank in the sorted scores).
    pub rank: usize,
    /// The rank exceeded `n`: the largest score was used.
    pub clamped: bool,
    /// The miscoverage the threshold guarantees.
    pub achieved_alpha: f32,
}

/// The maximum over time of the minimum of `ticks` consecutive `values`, skipping runs that
/// contain a NaN (a NaN score never fires); 0 when no run is left. `ticks = 1` is the maximum
/// over the non-NaN values. Negative values stay negative (the baselines' scores can be).
pub fn persistent_max(values: &[f32], ticks: usize) -> f32 {
    let best = values
        .windows(ticks.max(1))
        .filter(|w| !w.iter().any(|v| v.is_nan()))
        .map(|w| w.iter().copied().fold(f32::INFINITY, f32::min))
        .fold(f32::NEG_INFINITY, f32::max);
    if best.is_finite() { best } else { 0.0 }
}

/// How a relationship's per-tick statistics become the one its threshold is compared with
/// (`detection.persistence_ticks` and `detection.evidence_ticks`), how the relationships'
/// combine (`detection.combine`), and whether the detector also alarms on a progress
/// regression (`detection.progress_regression`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Temporal {
    /// Consecutive ticks the rule must hold (1: instantaneous).
    pub persistence_ticks: u16,
    /// Time constant of the moving average of the gated statistic, and of the progress the
    /// regression rule reads (1: none).
    pub evidence_ticks: u16,
    /// Whether the progress regression is part of the detector: a rule of its own beside the
    /// maximum over relationships, one more share of the sum under `Combine::Sum`.
    pub progress_regression: bool,
    /// Each relationship on its own, or their shares summed (detector calibration only).
    pub combine: Combine,
}

impl Temporal {
    /// The paper's rule: every tick on its own.
    pub const INSTANT: Temporal = Temporal {
        persistence_ticks: 1,
        evidence_ticks: 1,
        progress_regression: false,
        combine: Combine::Max,
    };

    /// The spec's (`detection.persistence_ticks`, `detection.evidence_ticks`).
    pub fn of(detection: &Detection) -> Temporal {
        Temporal {
            persistence_ticks: detection.persistence_ticks,
            evidence_ticks: detection.evidence_ticks,
            progress_regression: detection.progress_regression,
            combine: detection.combine,
        }
    }
}

/// What thresholds are calibrated for: the calibration rule, the decision rule whose false
/// alarms it bounds (`mode`, `theta_imp`, its `temporal` statistic) and the target `alpha`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Setting {
    /// Per relationship or for the whole detector (`detection.calibration`).
    pub rule: CalibrationRule,
    /// Gate or weight (`detection.gate_mode`).
    pub mode: GateMode,
    /// The gate's importance threshold (`detection.theta_imp`).
    pub theta_imp: f32,
    /// The temporal statistic and how the relationships combine.
    pub temporal: Temporal,
    /// The target false-alarm rate (`detection.alpha`).
    pub alpha: f32,
}

impl Setting {
    /// The spec's.
    pub fn of(detection: &Detection) -> Setting {
        Setting {
            rule: detection.calibration,
            mode: detection.gate_mode,
            theta_imp: detection.theta_imp,
            temporal: Temporal::of(detection),
            alpha: detection.alpha,
        }
    }
}

/// The per-relationship scales `c_k` of the detector-level calibration rule (the
/// per-relationship rule ignores them: [`Scales::NONE`]).
#[derive(Clone, Copy, Debug)]
pub struct Scales<'a> {
    /// Per calibration trace, the scales of the model that scored it.
    pub folds: &'a [Vec<f32>],
    /// The deployed model's scales (the thresholds are `theta * deployed[k]`).
    pub deployed: &'a [f32],
}

impl Scales<'_> {
    /// No scales (the per-relationship rule).
    pub const NONE: Scales<'static> = Scales {
        folds: &[],
        deployed: &[],
    };
}

/// One calibration episode's progress regression statistic: the largest drop of its averaged
/// progress below the running peak over its steps (the runtime's [`ProgressRegression`]).
pub fn progress_drop(steps: &[StepRecord], evidence_ticks: u16) -> f32 {
    progress_drops(steps, evidence_ticks)
        .into_iter()
        .fold(0.0, f32::max)
}

/// Relationship `k`'s compared statistic at every step of an episode into `values`: the moving
/// average ([`Evidence`], the runtime's recursion) of the [`gated_statistic`] (`gated`) or of
/// the raw score, 0 where the relationship is unobserved (it adds 0 to the average, which
/// decays, and cannot hold the rule there: the runtime's).
fn averaged_statistics(
    mode: GateMode,
    theta_imp: f32,
    evidence_ticks: u16,
    steps: &[StepRecord],
    k: usize,
    gated: bool,
    values: &mut Vec<f32>,
) {
    let mut evidence = Evidence::default();
    values.clear();
    values.extend(steps.iter().map(|s| {
        if s.observed[k] {
            let value = match gated {
                true => gated_statistic(mode, theta_imp, s.importance[k], s.score[k]),
                false => s.score[k],
            };
            evidence.update(value, evidence_ticks)
        } else {
            evidence.update(0.0, evidence_ticks);
            0.0
        }
    }));
}

/// One calibration episode's statistics for relationship `k`, `(gated, ungated)`: the
/// [`persistent_max`] over the episode's steps of the moving average ([`Evidence`], the
/// runtime's recursion) of the [`gated_statistic`] and of the raw score, where a step with the
/// relationship unobserved is 0 (it cannot fire there: the detector's streak restarts) and adds
/// 0 to the average (which decays). The ungated one is the fallback when nothing passed the gate.
pub fn episode_statistics(
    mode: GateMode,
    theta_imp: f32,
    temporal: Temporal,
    steps: &[StepRecord],
    k: usize,
) -> (f32, f32) {
    let m = usize::from(temporal.persistence_ticks);
    let ticks = temporal.evidence_ticks;
    // One buffer for both (calibration calls this per episode and relationship).
    let mut values = Vec::with_capacity(steps.len());
    averaged_statistics(mode, theta_imp, ticks, steps, k, true, &mut values);
    let gated = persistent_max(&values, m);
    averaged_statistics(mode, theta_imp, ticks, steps, k, false, &mut values);
    (gated, persistent_max(&values, m))
}

/// One relationship's threshold under the per-relationship rule.
#[derive(Clone, Debug, PartialEq)]
pub struct RelationshipQuantile {
    /// The split-CP quantile of [`RelationshipQuantile::statistics`] (before the positive floor
    /// the bundle's thresholds get).
    pub quantile: Quantile,
    /// No calibration step passed the gate: the quantile is of the ungated statistics.
    pub ungated_fallback: bool,
    /// The calibration episodes' statistics the quantile was taken of, gated or (fallback)
    /// ungated ([`episode_statistics`]).
    pub statistics: Vec<f32>,
}

/// Relationship `k`'s split-CP threshold from the calibration `traces` (the paper's rule). A
/// relationship whose importance never passed the gate on a calibration episode has no gated
/// evidence; its threshold falls back to the quantile of the ungated statistics (conservative:
/// they are at least the gated ones).
pub fn relationship_quantile(
    mode: GateMode,
    theta_imp: f32,
    temporal: Temporal,
    traces: &[Vec<StepRecord>],
    k: usize,
    alpha: f32,
) -> Result<RelationshipQuantile, String> {
    let (gated, ungated): (Vec<f32>, Vec<f32>) = traces
        .iter()
        .map(|steps| episode_statistics(mode, theta_imp, temporal, steps, k))
        .unzip();
    let quantile = |stats: &[f32]| {
        split_quantile(stats, alpha).ok_or_else(|| {
            format!(
                "relationship {k}: no calibration quantile at alpha {alpha} (no episodes, \
                 non-finite scores or alpha outside (0, 1))"
            )
        })
    };
    let q = quantile(&gated)?;
    Ok(if q.threshold > 0.0 {
        RelationshipQuantile {
            quantile: q,
            ungated_fallback: false,
            statistics: gated,
        }
    } else {
        RelationshipQuantile {
            quantile: quantile(&ungated)?,
            ungated_fallback: true,
            statistics: ungated,
        }
    })
}

/// The detector rule's episode statistics of one episode, `(gated, ungated)`: the maximum over
/// relationships of [`episode_statistics`] divided by the relationship's scale (with
/// `temporal.combine = Sum`, [`summed_statistics`]). Dividing after
/// the persistent maximum equals dividing every step first (division by a positive number is
/// monotone, also in floating point), so this is the persistent maximum over time of
/// `gated_k(t) / c_k`, maximised over `k`.
pub fn detector_statistics(
    mode: GateMode,
    theta_imp: f32,
    temporal: Temporal,
    steps: &[StepRecord],
    scales: &[f32],
) -> (f32, f32) {
    if temporal.combine == Combine::Sum {
        return summed_statistics(mode, theta_imp, temporal, steps, scales);
    }
    scales
        .iter()
        .enumerate()
        .map(|(k, &c)| {
            let (g, u) = episode_statistics(mode, theta_imp, temporal, steps, k);
            (g / c, u / c)
        })
        .fold((0.0, 0.0), |(g, u), (gk, uk)| (g.max(gk), u.max(uk)))
}

/// The summed rule's episode statistics, `(gated, ungated)`: the [`persistent_max`] over the
/// steps of `sum_k e_k(t) / c_k`, with `e_k(t)` relationship `k`'s averaged statistic (0 where
/// unobserved, and a NaN adds 0: the runtime's `decision::summed_share`). Over thresholds
/// `theta * c_k` the runtime's summed shares exceed 1 exactly when this exceeds `theta` (up to
/// float rounding within a few ulps of `theta`).
pub fn summed_statistics(
    mode: GateMode,
    theta_imp: f32,
    temporal: Temporal,
    steps: &[StepRecord],
    scales: &[f32],
) -> (f32, f32) {
    let m = usize::from(temporal.persistence_ticks);
    let gated = summed_series(mode, theta_imp, temporal, steps, scales, true);
    let ungated = summed_series(mode, theta_imp, temporal, steps, scales, false);
    (persistent_max(&gated, m), persistent_max(&ungated, m))
}

/// `sum_k e_k(t) / c_k` at every step ([`summed_statistics`] before the persistent maximum), of
/// the gated statistic or of the raw score.
fn summed_series(
    mode: GateMode,
    theta_imp: f32,
    temporal: Temporal,
    steps: &[StepRecord],
    scales: &[f32],
    gated: bool,
) -> Vec<f32> {
    let mut values = Vec::with_capacity(steps.len());
    let mut total = vec![0.0_f32; steps.len()];
    for (k, &c) in scales.iter().enumerate() {
        averaged_statistics(
            mode,
            theta_imp,
            temporal.evidence_ticks,
            steps,
            k,
            gated,
            &mut values,
        );
        for (t, v) in total.iter_mut().zip(&values) {
            if !v.is_nan() {
                *t += v / c;
            }
        }
    }
    total
}

/// The progress regression's drop at every step of an episode (the runtime's
/// [`ProgressRegression`]); its maximum is [`progress_drop`].
fn progress_drops(steps: &[StepRecord], evidence_ticks: u16) -> Vec<f32> {
    let mut regression = ProgressRegression::default();
    steps
        .iter()
        .map(|s| regression.update(s.own_progress(), evidence_ticks))
        .collect()
}

/// A relationship's scale `c_k` for the detector rule: the `quantile`-th empirical quantile
/// (nearest rank: the `ceil(quantile * n)`-th smallest) of its RND scores on training frames,
/// NaNs left out, floored at `f32::MIN_POSITIVE` so that it can divide. `None` without a finite
/// score or for `quantile` outside `(0, 1]`. Only its independence of the calibration episodes
/// matters for the guarantee; the quantile decides how the relationships share the alarms.
pub fn training_scale(scores: &[f32], quantile: f32) -> Option<f32> {
    let mut finite: Vec<f32> = scores.iter().copied().filter(|s| s.is_finite()).collect();
    if finite.is_empty() || !(quantile > 0.0 && quantile <= 1.0) {
        return None;
    }
    finite.sort_by(f32::total_cmp);
    let rank = (f64::from(quantile) * finite.len() as f64).ceil() as usize;
    Some(finite[rank.clamp(1, finite.len()) - 1].max(f32::MIN_POSITIVE))
}

/// Thresholds of a calibration rule and how they were obtained ([`calibrate`]).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Calibrated {
    /// Per relationship, positive (the bundle's).
    pub thresholds: Vec<f32>,
    /// The miscoverage the thresholds guarantee (relationship rule: the worst relationship's).
    pub achieved_alpha: f32,
    /// 1-based rank of the quantile (detector rule), the largest over relationships
    /// (relationship rule).
    pub rank: usize,
    /// Too few episodes for alpha: the largest statistic was used (for some relationship).
    pub clamped: bool,
    /// Per relationship: nothing passed the gate, the ungated statistic was used (detector
    /// rule: the same for every relationship, the episode statistic's fallback).
    pub ungated_fallback: Vec<bool>,
    /// `theta`, the quantile of the episode statistics (detector rule only).
    pub detector_threshold: Option<f32>,
    /// The episode statistic `S` of each calibration episode that `theta` was taken of
    /// (detector rule; gated, or ungated on the fallback), else empty.
    pub episode_statistics: Vec<f32>,
    /// The progress regression's threshold (with `Temporal::progress_regression`): the
    /// split-CP quantile of the calibration episodes' [`progress_drop`]s, or under the summed
    /// rule `theta` times the largest of them (the drop's share is `drop / threshold`).
    pub progress_threshold: Option<f32>,
}

/// Per-relationship thresholds for the decision rule of `setting` under its calibration rule,
/// from the held-out records `traces` of the calibration episodes. `scales.folds[i]` = the
/// scales `c_k` of the model that scored `traces[i]` and `scales.deployed` = those of the
/// deployed model (both used by the detector rule only: the per-relationship rule ignores them,
/// and they may be [`Scales::NONE`]).
///
/// Detector rule: `theta` = the split-CP quantile of `S_i = max_k stat_k(i) / folds[i][k]`
/// (with `temporal.combine = Sum`, of [`summed_statistics`]),
/// thresholds `theta * deployed[k]`; when `theta` is 0 (nothing passed the gate) the
/// ungated statistic's quantile, as the per-relationship rule falls back per relationship.
///
/// With `temporal.progress_regression` under the summed rule the drop is one more share of the
/// sum (`calibrate_summed_regression`). Otherwise the detector alarms when either rule fires, so each gets
/// half of `alpha` (the union bound keeps the detector's false alarms within `alpha`): the
/// relationship thresholds as above at `alpha / 2`, the progress threshold the split-CP
/// quantile of the episodes' [`progress_drop`]s at `alpha / 2`; the achieved alpha is the sum.
pub fn calibrate(
    setting: Setting,
    traces: &[Vec<StepRecord>],
    scales: Scales<'_>,
) -> Result<Calibrated, String> {
    let Setting {
        rule,
        temporal,
        alpha,
        ..
    } = setting;
    let regression = temporal.progress_regression;
    if regression && temporal.combine == Combine::Sum && rule == CalibrationRule::Detector {
        return calibrate_summed_regression(setting, traces, scales);
    }
    let relationship_alpha = if regression { alpha / 2.0 } else { alpha };
    let mut calibrated = calibrate_relationships(
        Setting {
            alpha: relationship_alpha,
            ..setting
        },
        traces,
        scales,
    )?;
    if !regression {
        return Ok(calibrated);
    }
    let half = alpha / 2.0;
    let drops: Vec<f32> = traces
        .iter()
        .map(|steps| progress_drop(steps, temporal.evidence_ticks))
        .collect();
    let q = split_quantile(&drops, half).ok_or_else(|| {
        format!(
            "no progress regression quantile at alpha {half} (no episodes, non-finite progress \
             or alpha outside (0, 1))"
        )
    })?;
    calibrated.achieved_alpha = (calibrated.achieved_alpha + q.achieved_alpha).min(1.0);
    calibrated.clamped |= q.clamped;
    calibrated.progress_threshold = Some(q.threshold.max(f32::MIN_POSITIVE));
    Ok(calibrated)
}

/// [`calibrate`] for the summed rule with the progress regression (`combine = "sum"`,
/// `progress_regression`): the drop joins the sum as one more share, in units of the largest
/// drop the held-out demonstrations show, under one detector-level threshold at the full
/// `alpha`. Calibration episode `i`'s statistic is the [`persistent_max`] over its steps of
/// `sum_k e_k(t) / c_ik + d_i(t) / D_-i`, with `D_-i` the largest [`progress_drop`] of the other
/// calibration episodes (leave-one-out, so episode `i`'s own drop is measured against the
/// others'; with one episode its own); the deployed thresholds are `theta * c_k` and
/// `progress_threshold = theta * D`, `D` the largest over all of them. `D >= D_-i`: a new
/// episode's drop weighs at most what a calibration episode's did (conservative).
fn calibrate_summed_regression(
    setting: Setting,
    traces: &[Vec<StepRecord>],
    scales: Scales<'_>,
) -> Result<Calibrated, String> {
    let Setting {
        mode,
        theta_imp,
        temporal,
        alpha,
        ..
    } = setting;
    let r = relationship_count(traces)?;
    check_scales(r, traces.len(), scales)?;
    let drops: Vec<Vec<f32>> = traces
        .iter()
        .map(|steps| progress_drops(steps, temporal.evidence_ticks))
        .collect();
    let maxima: Vec<f32> = drops
        .iter()
        .map(|d| d.iter().copied().fold(0.0, f32::max))
        .collect();
    let largest = |skip: Option<usize>| {
        let others = maxima.iter().enumerate().filter(|&(j, _)| Some(j) != skip);
        others
            .fold(0.0_f32, |m, (_, &d)| m.max(d))
            .max(f32::MIN_POSITIVE)
    };
    let m = usize::from(temporal.persistence_ticks);
    let statistic = |i: usize, gated: bool| {
        let unit = if traces.len() > 1 {
            largest(Some(i))
        } else {
            largest(None)
        };
        let mut series = summed_series(
            mode,
            theta_imp,
            temporal,
            &traces[i],
            &scales.folds[i],
            gated,
        );
        for (t, d) in series.iter_mut().zip(&drops[i]) {
            *t += d / unit;
        }
        persistent_max(&series, m)
    };
    let gated: Vec<f32> = (0..traces.len()).map(|i| statistic(i, true)).collect();
    let ungated = || (0..traces.len()).map(|i| statistic(i, false)).collect();
    let mut calibrated = detector_calibrated(
        gated,
        ungated,
        scales.deployed,
        alpha,
        "non-finite scores or progress",
    )?;
    let theta = calibrated.detector_threshold.unwrap_or(0.0);
    calibrated.progress_threshold = Some((theta * largest(None)).max(f32::MIN_POSITIVE));
    Ok(calibrated)
}

/// The detector rule's thresholds from the calibration episodes' statistics: `theta` = the
/// split-CP quantile of `gated`, or of `ungated()` when that is 0 (nothing passed the gate);
/// thresholds `theta * deployed_scales[k]`. `non_finite` names what may have been non-finite in
/// the error. No progress threshold.
fn detector_calibrated(
    gated: Vec<f32>,
    ungated: impl FnOnce() -> Vec<f32>,
    deployed_scales: &[f32],
    alpha: f32,
    non_finite: &str,
) -> Result<Calibrated, String> {
    let quantile = |stats: &[f32]| {
        split_quantile(stats, alpha).ok_or_else(|| {
            format!(
                "no detector-level calibration quantile at alpha {alpha} (no episodes, \
                 {non_finite} or alpha outside (0, 1))"
            )
        })
    };
    let q = quantile(&gated)?;
    let (q, fallback, statistics) = if q.threshold > 0.0 {
        (q, false, gated)
    } else {
        let ungated = ungated();
        (quantile(&ungated)?, true, ungated)
    };
    Ok(Calibrated {
        thresholds: deployed_scales
            .iter()
            .map(|&c| (q.threshold * c).max(f32::MIN_POSITIVE))
            .collect(),
        achieved_alpha: alpha.max(q.achieved_alpha),
        rank: q.rank,
        clamped: q.clamped,
        ungated_fallback: vec![fallback; deployed_scales.len()],
        detector_threshold: Some(q.threshold),
        episode_statistics: statistics,
        progress_threshold: None,
    })
}

/// [`calibrate`]'s relationship thresholds.
fn calibrate_relationships(
    setting: Setting,
    traces: &[Vec<StepRecord>],
    scales: Scales<'_>,
) -> Result<Calibrated, String> {
    let Setting {
        rule,
        mode,
        theta_imp,
        temporal,
        alpha,
    } = setting;
    let r = relationship_count(traces)?;
    match rule {
        CalibrationRule::Relationship if temporal.combine == Combine::Sum => Err(
            "the summed rule (detection.combine = \"sum\") needs detector-level calibration: \
             per-relationship thresholds share no scale to sum on"
                .to_string(),
        ),
        CalibrationRule::Relationship => {
            let per_k = (0..r)
                .map(|k| relationship_quantile(mode, theta_imp, temporal, traces, k, alpha))
                .collect::<Result<Vec<_>, _>>()?;
            Ok(Calibrated {
                thresholds: per_k
                    .iter()
                    .map(|q| q.quantile.threshold.max(f32::MIN_POSITIVE))
                    .collect(),
                achieved_alpha: per_k
                    .iter()
                    .fold(alpha, |a, q| a.max(q.quantile.achieved_alpha)),
                rank: per_k.iter().map(|q| q.quantile.rank).max().unwrap_or(0),
                clamped: per_k.iter().any(|q| q.quantile.clamped),
                ungated_fallback: per_k.iter().map(|q| q.ungated_fallback).collect(),
                detector_threshold: None,
                episode_statistics: Vec::new(),
                progress_threshold: None,
            })
        }
        CalibrationRule::Detector => {
            check_scales(r, traces.len(), scales)?;
            let (gated, ungated): (Vec<f32>, Vec<f32>) = traces
                .iter()
                .zip(scales.folds)
                .map(|(steps, scales)| {
                    detector_statistics(mode, theta_imp, temporal, steps, scales)
                })
                .unzip();
            detector_calibrated(
                gated,
                || ungated,
                scales.deployed,
                alpha,
                "non-finite scores",
            )
        }
    }
}

/// The relationships of the calibration traces (every step must have as many).
fn relationship_count(traces: &[Vec<StepRecord>]) -> Result<usize, String> {
    let r = traces
        .iter()
        .flatten()
        .next()
        .map(|s| s.score.len())
        .ok_or("no calibration steps: calibration needs at least one held-out episode")?;
    for (i, trace) in traces.iter().enumerate() {
        for (t, s) in trace.iter().enumerate() {
            if s.score.len() != r || s.importance.len() != r || s.observed.len() != r {
                return Err(format!(
                    "calibration trace {i}, step {t}: {} scores, {} importances, {} observed \
                     flags where the first step has {r} relationships",
                    s.score.len(),
                    s.importance.len(),
                    s.observed.len()
                ));
            }
        }
    }
    Ok(r)
}

/// The detector rule's scales: one set per calibration trace and the deployed set, each with
/// `r` finite positive values.
fn check_scales(r: usize, episodes: usize, scales: Scales<'_>) -> Result<(), String> {
    let Scales {
        folds: fold_scales,
        deployed: deployed_scales,
    } = scales;
    if fold_scales.len() != episodes {
        return Err(format!(
            "detector calibration needs the scales of the model behind each of the {episodes} \
             calibration traces; got {} sets (a training report written before \
             detection.calibration existed has none: retrain)",
            fold_scales.len()
        ));
    }
    let sets = fold_scales
        .iter()
        .enumerate()
        .map(|(i, s)| {
            (
                format!("fold scales of calibration trace {i}"),
                s.as_slice(),
            )
        })
        .chain([("deployed scales".to_string(), deployed_scales)]);
    for (name, scales) in sets {
        if scales.len() != r {
            return Err(format!(
                "{name}: {} values for {r} relationships",
                scales.len()
            ));
        }
        if let Some(bad) = scales.iter().find(|c| !(c.is_finite() && **c > 0.0)) {
            return Err(format!(
                "{name}: scale {bad} is not a finite positive number"
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use firmware_like_runtime::decision::{
        RelationshipRule, Streak, attribute, fire_detector, rule_tick,
    };
    use firmware_like_runtime::report::RelationshipReport;

    use super::*;

    /// A setting of the tests' rules (theta_imp 0.5).
    fn setting(rule: CalibrationRule, mode: GateMode, temporal: Temporal, alpha: f32) -> Setting {
        Setting {
            rule,
            mode,
            theta_imp: 0.5,
            temporal,
            alpha,
        }
    }

    /// A 64-bit LCG: deterministic draws without a dependency on the rand crate's streams.
    struct Lcg(u64);

    impl Lcg {
        /// Uniform in [0, 1).
        fn uniform(&mut self) -> f32 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 40) as f32 / (1u64 << 24) as f32
        }

        /// Exponential with mean `scale`.
        fn exponential(&mut self, scale: f32) -> f32 {
            -scale * (1.0 - self.uniform()).ln()
        }
    }

    /// Fills `steps` with one simulated demonstration: per relationship exponential scores of
    /// mean `scales[k]`, importance uniform (so the gate at 0.5 closes on about half the steps)
    /// and 10% of the steps unobserved.
    fn simulate(rng: &mut Lcg, scales: &[f32], steps: &mut [StepRecord]) {
        for s in steps {
            for (k, &scale) in scales.iter().enumerate() {
                s.observed[k] = rng.uniform() > 0.1;
                s.score[k] = if s.observed[k] {
                    rng.exponential(scale)
                } else {
                    0.0
                };
                s.importance[k] = rng.uniform();
            }
        }
    }

    fn blank(r: usize, steps: usize) -> Vec<StepRecord> {
        vec![
            StepRecord {
                tick_progress: None,
                progress: 0.0,
                observed: vec![false; r],
                score: vec![0.0; r],
                importance: vec![0.0; r],
                fired: vec![false; r],
                alarm: None,
            };
            steps
        ]
    }

    /// The runtime's verdict on an episode with `thresholds`: its decision rule, persistence
    /// streaks and attribution tick by tick, as `Detector::evaluate` runs them. The first alarm
    /// as (step, relationship).
    fn runtime_alarm(
        mode: GateMode,
        temporal: Temporal,
        steps: &[StepRecord],
        thresholds: &[f32],
        progress_threshold: Option<f32>,
    ) -> Option<(usize, usize)> {
        // Arrays, not vectors: the coverage test runs this 40,000 times.
        const MAX: usize = 8;
        let r = thresholds.len();
        let (persistence, ticks) = (temporal.persistence_ticks, temporal.evidence_ticks);
        let mut streaks = [Streak::default(); MAX];
        let mut evidence = [Evidence::default(); MAX];
        let mut tick = [RelationshipReport::default(); MAX];
        let mut summed_streak = Streak::default();
        let mut regression = ProgressRegression::default();
        for (t, s) in steps.iter().enumerate() {
            let mut shares = [0.0_f32; MAX];
            for k in 0..r {
                let rel = &mut tick[k];
                *rel = RelationshipReport::default();
                if s.observed[k] {
                    let rule = RelationshipRule {
                        mode,
                        theta_imp: 0.5,
                        evidence_ticks: ticks,
                    };
                    let tick = rule_tick(
                        rule,
                        s.importance[k],
                        s.score[k],
                        thresholds[k],
                        &mut evidence[k],
                    );
                    rel.observed = true;
                    rel.importance = s.importance[k];
                    rel.fired = streaks[k].update(tick.held, persistence);
                    rel.ratio = tick.ratio;
                    shares[k] = tick.share;
                } else {
                    evidence[k].update(0.0, ticks);
                    streaks[k].update(false, persistence);
                }
            }
            let drop =
                progress_threshold.map(|th| (regression.update(s.own_progress(), ticks), th));
            fire_detector(
                &mut tick[..r],
                &shares[..r],
                temporal.combine,
                drop,
                &mut summed_streak,
                persistence,
            );
            if let Some(k) = attribute(&tick[..r]) {
                return Some((t, usize::from(k)));
            }
        }
        None
    }

    /// Exchangeable calibration/test draws: `n` calibration demonstrations and one test
    /// demonstration from the same distribution, relationships whose scores differ in scale by
    /// four orders of magnitude. Per draw, each rule calibrates on the `n` and the runtime's
    /// rule runs the test demonstration. Returns the false-alarm rates (detector rule,
    /// relationship rule, detector rule with scales leaked from the calibration episodes).
    fn false_alarm_rates(scales: &[f32], n: usize, draws: usize, alpha: f32) -> [f64; 3] {
        let (r, steps) = (scales.len(), 4);
        let mut rng = Lcg(0x5eed ^ r as u64);
        // The "trained" scales: a quantile of training frames' scores, drawn once, independent
        // of every calibration draw (as the scorers' training frames are).
        let c: Vec<f32> = scales
            .iter()
            .map(|&scale| {
                let frames: Vec<f32> = (0..500).map(|_| rng.exponential(scale)).collect();
                training_scale(&frames, 0.95).unwrap()
            })
            .collect();
        let fold_scales = vec![c.clone(); n];
        let mut traces: Vec<Vec<StepRecord>> = (0..=n).map(|_| blank(r, steps)).collect();
        let (mut alarms, mut leak_draws) = ([0usize; 3], 0usize);
        for draw in 0..draws {
            for trace in &mut traces {
                simulate(&mut rng, scales, trace);
            }
            let (calibration, test) = traces.split_at(n);
            let rule = |rule, fold: &[Vec<f32>], deployed: &[f32]| {
                calibrate(
                    setting(rule, GateMode::Gate, Temporal::INSTANT, alpha),
                    calibration,
                    Scales {
                        folds: fold,
                        deployed,
                    },
                )
                .unwrap()
                .thresholds
            };
            let alarm = |thresholds: &[f32]| {
                usize::from(
                    runtime_alarm(
                        GateMode::Gate,
                        Temporal::INSTANT,
                        &test[0],
                        thresholds,
                        None,
                    )
                    .is_some(),
                )
            };
            alarms[0] += alarm(&rule(CalibrationRule::Detector, &fold_scales, &c));
            alarms[1] += alarm(&rule(CalibrationRule::Relationship, &[], &[]));
            // The negative control, on every tenth draw (its effect is large): scales leaked
            // from the calibration episodes, each its relationship's largest statistic.
            if draw % 10 == 0 {
                let leaked: Vec<f32> = (0..r)
                    .map(|k| {
                        calibration
                            .iter()
                            .map(|t| {
                                episode_statistics(GateMode::Gate, 0.5, Temporal::INSTANT, t, k).0
                            })
                            .fold(f32::MIN_POSITIVE, f32::max)
                    })
                    .collect();
                let fold = vec![leaked.clone(); n];
                alarms[2] += alarm(&rule(CalibrationRule::Detector, &fold, &leaked));
                leak_draws += 1;
            }
        }
        [
            alarms[0] as f64 / draws as f64,
            alarms[1] as f64 / draws as f64,
            alarms[2] as f64 / leak_draws as f64,
        ]
    }

    #[test]
    fn detector_rule_bounds_the_detector_and_the_relationship_rule_does_not() {
        // n = 12 (the paper's demonstrations, cross-fitted), alpha = 0.1: rank 12 of 12, so a
        // continuous statistic alarms on a new exchangeable episode with probability
        // 1/13 = 0.077 under the detector rule, and each relationship alone does under the
        // relationship rule: 1 - (12/13)^R for the union of R independent relationships
        // (0.213 for 3, 0.381 for 6).
        // 10,000 draws per R (20,000 in all), in well under a second.
        let (n, draws, alpha) = (12, 10_000, 0.1_f32);
        // Binomial tolerance: 4 standard deviations of a rate alpha over `draws` (0.012).
        let tolerance = 4.0 * (f64::from(alpha) * (1.0 - f64::from(alpha)) / draws as f64).sqrt();
        let limit = f64::from(alpha) + tolerance;
        for scales in [
            &[0.01_f32, 1.0, 30.0][..],
            &[0.002, 0.05, 1.0, 4.0, 25.0, 0.3][..],
        ] {
            let [detector, relationship, leaked] = false_alarm_rates(scales, n, draws, alpha);
            println!(
                "R = {}: detector rule {detector:.4}, relationship rule {relationship:.4}, \
                 leaked scales {leaked:.4} (limit {limit:.4})",
                scales.len()
            );
            assert!(detector <= limit, "detector rule: {detector} > {limit}");
            // Not conservative either: within the tolerance of 1/13.
            assert!((detector - 1.0 / 13.0).abs() <= tolerance, "{detector}");
            assert!(
                relationship > limit,
                "relationship rule union: {relationship}"
            );
            // Scales fitted on the calibration episodes make S the union again.
            assert!(leaked > limit, "leaked scales: {leaked}");
        }
    }

    #[test]
    fn detector_thresholds_fire_exactly_when_the_normalised_score_exceeds_theta() {
        // The claim that lets the runtime stay as it is: with thresholds theta * c_k the
        // runtime alarms exactly when some relationship's normalised gated score
        // g_k s_k / c_k exceeds theta (with the same persistence), at the same step, and
        // attributes the alarm to the largest normalised score.
        let mut rng = Lcg(77);
        let scales = [0.02_f32, 3.0, 0.5, 40.0];
        let (r, n) = (scales.len(), 9);
        let c: Vec<f32> = scales.iter().map(|&s| 1.3 * s).collect();
        let mut checked = [0usize; 2];
        let temporals = [
            Temporal::INSTANT,
            temporal(3, 1),
            temporal(1, 4),
            temporal(2, 3),
        ];
        for mode in [GateMode::Gate, GateMode::Weight] {
            for temporal in temporals {
                let mut traces: Vec<Vec<StepRecord>> = (0..n).map(|_| blank(r, 12)).collect();
                for trace in &mut traces {
                    simulate(&mut rng, &scales, trace);
                }
                let cal = calibrate(
                    setting(CalibrationRule::Detector, mode, temporal, 0.2),
                    &traces,
                    Scales {
                        folds: &vec![c.clone(); n],
                        deployed: &c,
                    },
                )
                .unwrap();
                let theta = cal.detector_threshold.unwrap();
                for (k, (&t, &ck)) in cal.thresholds.iter().zip(&c).enumerate() {
                    assert_eq!(t, theta * ck, "relationship {k}");
                }
                let mut test = blank(r, 12);
                for _ in 0..300 {
                    simulate(&mut rng, &scales, &mut test);
                    let runtime = runtime_alarm(mode, temporal, &test, &cal.thresholds, None);
                    // Per relationship, the averaged gated statistic over c_k, step by step (0
                    // where unobserved: no firing there, the average decays).
                    let normalised: Vec<Vec<f32>> = (0..r)
                        .map(|k| {
                            let mut e = Evidence::default();
                            test.iter()
                                .map(|s| {
                                    if s.observed[k] {
                                        let g =
                                            gated_statistic(mode, 0.5, s.importance[k], s.score[k]);
                                        e.update(g, temporal.evidence_ticks) / c[k]
                                    } else {
                                        e.update(0.0, temporal.evidence_ticks);
                                        0.0
                                    }
                                })
                                .collect()
                        })
                        .collect();
                    let m = usize::from(temporal.persistence_ticks);
                    // First step that ends a run of `m` normalised statistics over theta.
                    let first = (0..test.len()).find_map(|t| {
                        let over = |k: usize| {
                            t + 1 >= m && normalised[k][t + 1 - m..=t].iter().all(|&v| v > theta)
                        };
                        let fired: Vec<usize> = (0..r).filter(|&k| over(k)).collect();
                        let best = fired.into_iter().max_by(|&a, &b| {
                            normalised[a][t]
                                .total_cmp(&normalised[b][t])
                                .then(b.cmp(&a))
                        })?;
                        Some((t, best))
                    });
                    assert_eq!(runtime, first, "{mode:?} {temporal:?}");
                    let (stat, _) = detector_statistics(mode, 0.5, temporal, &test, &c);
                    assert_eq!(runtime.is_some(), stat > theta);
                    checked[usize::from(runtime.is_some())] += 1;
                }
            }
        }
        // Both outcomes occurred often enough for the comparison to mean something.
        assert!(checked.iter().all(|&c| c > 100), "{checked:?}");
    }

    #[test]
    fn summed_thresholds_fire_exactly_when_the_summed_statistic_exceeds_theta() {
        // The summed rule's claim: with thresholds theta * c_k the runtime's shares add up to
        // more than 1 (with the persistence) exactly when sum_k e_k / c_k does exceed theta,
        // so the quantile of that statistic on exchangeable successes bounds the detector.
        let mut rng = Lcg(91);
        let scales = [0.02_f32, 3.0, 0.5, 40.0];
        let (r, n) = (scales.len(), 12);
        let c: Vec<f32> = scales.iter().map(|&s| 1.3 * s).collect();
        let (mut checked, mut alarms, mut tests) = ([0usize; 2], 0usize, 0usize);
        for mode in [GateMode::Gate, GateMode::Weight, GateMode::None] {
            for base in [
                Temporal::INSTANT,
                temporal(3, 1),
                temporal(1, 4),
                temporal(2, 3),
            ] {
                let temporal = Temporal {
                    combine: Combine::Sum,
                    ..base
                };
                let mut traces: Vec<Vec<StepRecord>> = (0..n).map(|_| blank(r, 12)).collect();
                let mut test = blank(r, 12);
                for _ in 0..40 {
                    for trace in &mut traces {
                        simulate(&mut rng, &scales, trace);
                    }
                    let cal = calibrate(
                        setting(CalibrationRule::Detector, mode, temporal, 0.1),
                        &traces,
                        Scales {
                            folds: &vec![c.clone(); n],
                            deployed: &c,
                        },
                    )
                    .unwrap();
                    let theta = cal.detector_threshold.unwrap();
                    for _ in 0..10 {
                        simulate(&mut rng, &scales, &mut test);
                        let runtime = runtime_alarm(mode, temporal, &test, &cal.thresholds, None);
                        let (stat, _) = detector_statistics(mode, 0.5, temporal, &test, &c);
                        assert_eq!(runtime.is_some(), stat > theta, "{mode:?} {temporal:?}");
                        checked[usize::from(runtime.is_some())] += 1;
                        alarms += usize::from(runtime.is_some());
                        tests += 1;
                    }
                }
            }
        }
        assert!(checked.iter().all(|&c| c > 100), "{checked:?}");
        // Exchangeable successes: rank 12 of 12 at alpha 0.1, so 1/13 = 0.077 in expectation;
        // 4,800 tests, 4 binomial standard deviations (0.016) of slack.
        let rate = alarms as f64 / tests as f64;
        assert!(rate <= 0.1 + 0.016, "summed rule false alarms {rate}");
        // The per-relationship rule cannot sum.
        let traces: Vec<Vec<StepRecord>> = (0..n).map(|_| blank(r, 12)).collect();
        let sum = Temporal {
            combine: Combine::Sum,
            ..Temporal::INSTANT
        };
        let err = calibrate(
            setting(CalibrationRule::Relationship, GateMode::Gate, sum, 0.1),
            &traces,
            Scales::NONE,
        )
        .unwrap_err();
        assert!(err.contains("detector-level calibration"), "{err}");
    }

    /// A progress path for `steps`: rising by up to 0.1 a step, falling back by up to 0.15 on
    /// one step in five, within [0, 1].
    fn wander(rng: &mut Lcg, steps: &mut [StepRecord]) {
        let mut progress = 0.0_f32;
        for s in steps {
            progress += 0.1 * rng.uniform();
            if rng.uniform() < 0.2 {
                progress -= 0.15 * rng.uniform();
            }
            progress = progress.clamp(0.0, 1.0);
            s.progress = progress;
        }
    }

    #[test]
    fn summed_regression_fires_exactly_when_the_sum_with_the_drop_exceeds_theta() {
        // The summed rule with the progress regression: thresholds theta * c_k and
        // theta * D (D the calibration episodes' largest drop) make the runtime's shares add up
        // to more than 1 exactly when sum_k e_k / c_k + d / D exceeds theta; the leave-one-out
        // unit of the calibration episodes keeps the detector's false alarms within alpha.
        let mut rng = Lcg(57);
        let scales = [0.5_f32, 2.0, 8.0];
        let (r, n, len) = (scales.len(), 12, 16);
        let c: Vec<f32> = scales.iter().map(|&s| 1.3 * s).collect();
        let (mut checked, mut alarms, mut tests) = ([0usize; 2], 0usize, 0usize);
        for mode in [GateMode::Gate, GateMode::Weight] {
            for base in [Temporal::INSTANT, temporal(1, 4), temporal(2, 3)] {
                let temporal = Temporal {
                    combine: Combine::Sum,
                    progress_regression: true,
                    ..base
                };
                let mut traces: Vec<Vec<StepRecord>> = (0..n).map(|_| blank(r, len)).collect();
                let mut test = blank(r, len);
                for _ in 0..40 {
                    for trace in &mut traces {
                        simulate(&mut rng, &scales, trace);
                        wander(&mut rng, trace);
                    }
                    let cal = calibrate(
                        setting(CalibrationRule::Detector, mode, temporal, 0.1),
                        &traces,
                        Scales {
                            folds: &vec![c.clone(); n],
                            deployed: &c,
                        },
                    )
                    .unwrap();
                    let theta = cal.detector_threshold.unwrap();
                    let unit = traces
                        .iter()
                        .map(|t| progress_drop(t, temporal.evidence_ticks))
                        .fold(0.0, f32::max);
                    let progress_threshold = cal.progress_threshold.unwrap();
                    assert!((progress_threshold - theta * unit).abs() <= 1e-6 * progress_threshold);
                    for _ in 0..10 {
                        simulate(&mut rng, &scales, &mut test);
                        wander(&mut rng, &mut test);
                        let runtime = runtime_alarm(
                            mode,
                            temporal,
                            &test,
                            &cal.thresholds,
                            cal.progress_threshold,
                        );
                        let mut series = summed_series(mode, 0.5, temporal, &test, &c, true);
                        let drops = progress_drops(&test, temporal.evidence_ticks);
                        for (t, d) in series.iter_mut().zip(drops) {
                            *t += d / unit;
                        }
                        let stat = persistent_max(&series, usize::from(temporal.persistence_ticks));
                        alarms += usize::from(runtime.is_some());
                        tests += 1;
                        // Float rounding decides within a few ulps of theta.
                        if (stat - theta).abs() > 1e-5 * theta {
                            assert_eq!(runtime.is_some(), stat > theta, "{mode:?} {temporal:?}");
                            checked[usize::from(runtime.is_some())] += 1;
                        }
                    }
                }
            }
        }
        assert!(checked.iter().all(|&c| c > 100), "{checked:?}");
        // Exchangeable successes, rank 12 of 12: at most 1/13 = 0.077 in expectation; 2,400
        // tests, 4 binomial standard deviations (0.022) of slack.
        let rate = alarms as f64 / tests as f64;
        assert!(rate <= 0.1 + 0.022, "summed regression false alarms {rate}");
    }

    #[test]
    fn detector_rule_falls_back_to_ungated_and_refuses_missing_scales() {
        let mut rng = Lcg(3);
        let scales = [1.0_f32, 2.0];
        let mut traces: Vec<Vec<StepRecord>> = (0..5).map(|_| blank(2, 6)).collect();
        for trace in &mut traces {
            simulate(&mut rng, &scales, trace);
            trace.iter_mut().for_each(|s| s.importance.fill(0.1)); // never gated in
        }
        let c = vec![vec![1.0, 4.0]; 5];
        let detector = setting(
            CalibrationRule::Detector,
            GateMode::Gate,
            Temporal::INSTANT,
            0.1,
        );
        let scales = Scales {
            folds: &c,
            deployed: &[2.0, 8.0],
        };
        let cal = calibrate(detector, &traces, scales).unwrap();
        assert_eq!(cal.ungated_fallback, vec![true, true]);
        let ungated: Vec<f32> = traces
            .iter()
            .map(|t| detector_statistics(GateMode::Gate, 0.5, Temporal::INSTANT, t, &c[0]).1)
            .collect();
        let theta = ungated.iter().copied().fold(0.0, f32::max); // rank 6 > 5: the largest
        assert_eq!(cal.detector_threshold, Some(theta));
        assert_eq!(cal.episode_statistics, ungated);
        assert_eq!(cal.thresholds, vec![2.0 * theta, 8.0 * theta]);
        assert!(cal.clamped && cal.rank == 6 && cal.achieved_alpha == 1.0 / 6.0);
        let err = |fold: &[Vec<f32>], deployed: &[f32]| {
            calibrate(
                detector,
                &traces,
                Scales {
                    folds: fold,
                    deployed,
                },
            )
            .unwrap_err()
        };
        assert!(err(&[], &[1.0, 1.0]).contains("retrain"));
        assert!(err(&c, &[1.0]).contains("deployed scales: 1 values for 2"));
        assert!(err(&c, &[1.0, 0.0]).contains("not a finite positive"));
        // The relationship rule needs no scales and falls back per relationship.
        let cal = calibrate(
            setting(
                CalibrationRule::Relationship,
                GateMode::Gate,
                Temporal::INSTANT,
                0.1,
            ),
            &traces,
            Scales::NONE,
        )
        .unwrap();
        assert_eq!(cal.ungated_fallback, vec![true, true]);
        assert_eq!(
            (cal.detector_threshold, cal.episode_statistics.len()),
            (None, 0)
        );
    }

    #[test]
    fn training_scale_is_the_nearest_rank_quantile() {
        let scores: Vec<f32> = (1..=20).map(|i| i as f32).collect();
        assert_eq!(training_scale(&scores, 0.95), Some(19.0)); // ceil(19.0) = 19th
        assert_eq!(training_scale(&scores, 0.5), Some(10.0));
        assert_eq!(training_scale(&scores, 1.0), Some(20.0));
        assert_eq!(training_scale(&[f32::NAN, 2.0, 1.0], 1.0), Some(2.0));
        assert_eq!(training_scale(&[0.0], 0.5), Some(f32::MIN_POSITIVE));
        assert_eq!(training_scale(&[f32::NAN], 0.5), None);
        assert_eq!(training_scale(&scores, 0.0), None);
    }

    #[test]
    fn persistent_max_is_the_best_window_minimum() {
        let v = [0.1, 0.9, 0.8, 0.2, 0.7, 0.6, 0.5, f32::NAN, 3.0];
        assert_eq!(persistent_max(&v, 1), 3.0);
        assert_eq!(persistent_max(&v, 2), 0.8); // (0.9, 0.8)
        assert_eq!(persistent_max(&v, 3), 0.5); // (0.7, 0.6, 0.5)
        assert_eq!(persistent_max(&v, 4), 0.2); // (0.8, 0.2, 0.7, 0.6)
        assert_eq!(persistent_max(&v[..2], 3), 0.0);
        // Brute force: the statistic exceeds t exactly when some m consecutive values all do.
        let mut state = 99_u64;
        for _ in 0..200 {
            let values: Vec<f32> = (0..12)
                .map(|_| {
                    state = state
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    (state >> 40) as f32 / (1u64 << 24) as f32
                })
                .collect();
            for m in 1..5 {
                let stat = persistent_max(&values, m);
                for t in [0.2_f32, 0.5, 0.8] {
                    let run = values.windows(m).any(|w| w.iter().all(|&x| x > t));
                    assert_eq!(stat > t, run, "m {m} t {t} {values:?}");
                }
            }
        }
    }

    fn temporal(persistence_ticks: u16, evidence_ticks: u16) -> Temporal {
        Temporal {
            persistence_ticks,
            evidence_ticks,
            progress_regression: false,
            combine: Combine::Max,
        }
    }

    /// The progress statistic is the runtime's averaged drop below the peak; with the rule on,
    /// each rule is calibrated at half of alpha and the achieved alphas add up.
    #[test]
    fn progress_regression_takes_half_of_alpha_on_the_episodes_largest_drops() {
        let with_progress = |values: &[f32]| -> Vec<StepRecord> {
            let mut steps = blank(1, values.len());
            for (s, &p) in steps.iter_mut().zip(values) {
                s.progress = p;
                s.observed[0] = true;
                s.score[0] = 1.0;
                s.importance[0] = 0.9;
            }
            steps
        };
        // Each tick on its own: peak 0.6, then 0.2: drop 0.4; with a 2-tick average it runs
        // 0.2, 0.4 (the peak), 0.3 (drop 0.1), 0.45.
        let dip = with_progress(&[0.2, 0.6, 0.2, 0.6]);
        assert!((progress_drop(&dip, 1) - 0.4).abs() < 1e-6);
        assert!((progress_drop(&dip, 2) - 0.1).abs() < 1e-6);
        assert_eq!(progress_drop(&with_progress(&[0.1, 0.5, 0.9]), 1), 0.0);
        // Under monotone_progress the records hold the running maximum and the step's own
        // progress beside it: the drop is the own progress's.
        let mut held = dip.clone();
        for s in &mut held[2..] {
            (s.tick_progress, s.progress) = (Some(s.progress), 0.6);
        }
        assert!((progress_drop(&held, 1) - 0.4).abs() < 1e-6);

        // 19 episodes, drops 0.01..0.19: at alpha 0.2 each rule gets 0.1, rank
        // ceil(20 * 0.9) = 18.
        let traces: Vec<Vec<StepRecord>> = (1..=19)
            .map(|i| with_progress(&[0.5, 0.5 - i as f32 / 100.0]))
            .collect();
        let on = Temporal {
            progress_regression: true,
            ..Temporal::INSTANT
        };
        let c = calibrate(
            setting(CalibrationRule::Relationship, GateMode::Gate, on, 0.2),
            &traces,
            Scales::NONE,
        )
        .unwrap();
        assert!((c.progress_threshold.unwrap() - 0.18).abs() < 1e-6, "{c:?}");
        assert!((c.achieved_alpha - 0.2).abs() < 1e-6);
        let off = calibrate(
            setting(
                CalibrationRule::Relationship,
                GateMode::Gate,
                Temporal::INSTANT,
                0.2,
            ),
            &traces,
            Scales::NONE,
        )
        .unwrap();
        assert_eq!(off.progress_threshold, None);
        assert!((off.achieved_alpha - 0.2).abs() < 1e-6);
    }

    #[test]
    fn unobserved_steps_break_the_persistence_and_decay_the_average() {
        let step = |observed: bool, score: f32, importance: f32| StepRecord {
            tick_progress: None,
            progress: 0.0,
            observed: vec![observed],
            score: vec![score],
            importance: vec![importance],
            fired: vec![false],
            alarm: None,
        };
        let steps = [
            step(true, 2.0, 0.9),
            step(false, 9.0, 0.9),
            step(true, 3.0, 0.9),
            step(true, 4.0, 0.2),
            step(true, 5.0, 0.9),
        ];
        assert_eq!(
            episode_statistics(GateMode::Gate, 0.5, Temporal::INSTANT, &steps, 0),
            (5.0, 5.0)
        );
        // Pairs: (2, -), (-, 3), (3, gate closed), (gate closed, 5).
        assert_eq!(
            episode_statistics(GateMode::Gate, 0.5, temporal(2, 1), &steps, 0),
            (0.0, 4.0)
        );
        assert_eq!(
            episode_statistics(GateMode::Weight, 0.5, temporal(2, 1), &steps, 0),
            (0.8, 4.0)
        );
        // Averages with time constant 2, gated: 1, (0.5, unobserved: 0), 1.75, 0.875, 2.9375;
        // ungated: 1, (0.5: 0), 1.75, 2.875, 3.9375.
        assert_eq!(
            episode_statistics(GateMode::Gate, 0.5, temporal(1, 2), &steps, 0),
            (2.9375, 3.9375)
        );
        // With a persistence of 2 the unobserved step breaks the windows of the average too.
        assert_eq!(
            episode_statistics(GateMode::Gate, 0.5, temporal(2, 2), &steps, 0),
            (0.875, 2.875)
        );
    }

    #[test]
    fn rank_is_the_finite_sample_formula() {
        // ceil((n+1)(1-alpha)) by hand.
        assert_eq!(quantile_rank(9, 0.1), 9); // 10 * 0.9 = 9
        assert_eq!(quantile_rank(12, 0.1), 12); // 13 * 0.9 = 11.7
        assert_eq!(quantile_rank(3, 0.25), 3); // 4 * 0.75 = 3
        assert_eq!(quantile_rank(3, 0.1), 4); // 3.6 -> 4 > n
        assert_eq!(quantile_rank(19, 0.05), 19); // 20 * 0.95 = 19
        assert_eq!(quantile_rank(100, 0.1), 91); // 90.9 -> 91
    }

    #[test]
    fn quantile_picks_the_ranked_score() {
        let scores = [0.5, 0.1, 0.9, 0.3, 0.7, 0.2, 0.8, 0.4, 0.6];
        let q = split_quantile(&scores, 0.2).unwrap(); // ceil(10 * 0.8) = 8th smallest
        assert_eq!((q.threshold, q.rank, q.clamped), (0.8, 8, false));
        assert_eq!(q.achieved_alpha, 0.2);
        let q = split_quantile(&scores, 0.1).unwrap(); // 9th smallest = max
        assert_eq!((q.threshold, q.rank, q.clamped), (0.9, 9, false));
    }

    #[test]
    fn too_few_episodes_clamp_and_say_so() {
        let q = split_quantile(&[0.3, 0.1, 0.2], 0.1).unwrap();
        assert_eq!((q.threshold, q.rank, q.clamped), (0.3, 4, true));
        assert_eq!(q.achieved_alpha, 0.25);
        assert!(split_quantile(&[], 0.1).is_none());
        assert!(split_quantile(&[f32::NAN], 0.1).is_none());
        assert!(split_quantile(&[1.0], 0.0).is_none());
    }

    #[test]
    fn coverage_holds_empirically() {
        // Exchangeable scores: the (n+1)-th draw exceeds the threshold at most alpha of the time.
        let mut state = 12345_u64;
        let mut uniform = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 40) as f32 / (1u64 << 24) as f32
        };
        let (n, alpha, trials) = (19, 0.1, 4000);
        let mut exceed = 0;
        for _ in 0..trials {
            let cal: Vec<f32> = (0..n).map(|_| uniform()).collect();
            let q = split_quantile(&cal, alpha).unwrap();
            if uniform() > q.threshold {
                exceed += 1;
            }
        }
        let rate = exceed as f32 / trials as f32;
        // Exact rate for continuous scores: 1 - rank/(n+1) = 1 - 18/20 = 0.1.
        assert!((rate - 0.1).abs() < 0.02, "miscoverage {rate}");
    }
}
