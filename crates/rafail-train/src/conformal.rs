//! Split conformal calibration (METHOD.md 2.F): per relationship, the finite-sample quantile of
//! the calibration episodes' maximum gated score; with a persistence of `m` ticks
//! (`detection.persistence_ticks`), of their maximum over time of the running minimum of `m`
//! consecutive gated scores: a relationship fires on an episode exactly when that statistic
//! exceeds its threshold, so the alpha bound covers the rule the detector runs.

use firmware_like_runtime::tables::GateMode;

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

/// The score an episode step contributes to calibration under `gate` (METHOD.md 1.4): the raw
/// score where the importance passes `theta_imp` (gate; `theta_imp = 0` is no gate), the product
/// `importance * score` (weight).
pub fn gated_score(mode: GateMode, theta_imp: f32, importance: f32, score: f32) -> f32 {
    match mode {
        GateMode::Gate if importance > theta_imp => score,
        GateMode::Gate => 0.0,
        GateMode::Weight => importance * score,
        GateMode::None => score,
    }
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

/// One calibration episode's statistics for relationship `k`, `(gated, ungated)`: the
/// [`persistent_max`] over the episode's steps of the [`gated_score`] and of the raw score,
/// where a step with the relationship unobserved contributes 0 (the detector's streak restarts
/// there). The ungated one is the fallback when nothing passed the gate.
pub fn episode_statistics(
    mode: GateMode,
    theta_imp: f32,
    persistence_ticks: u16,
    steps: &[StepRecord],
    k: usize,
) -> (f32, f32) {
    let (gated, ungated): (Vec<f32>, Vec<f32>) = steps
        .iter()
        .map(|s| {
            if s.observed[k] {
                (
                    gated_score(mode, theta_imp, s.importance[k], s.score[k]),
                    s.score[k],
                )
            } else {
                (0.0, 0.0)
            }
        })
        .unzip();
    let m = usize::from(persistence_ticks);
    (persistent_max(&gated, m), persistent_max(&ungated, m))
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn unobserved_steps_break_the_persistence() {
        let step = |observed: bool, score: f32, importance: f32| StepRecord {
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
            episode_statistics(GateMode::Gate, 0.5, 1, &steps, 0),
            (5.0, 5.0)
        );
        // Pairs: (2, -), (-, 3), (3, gate closed), (gate closed, 5).
        assert_eq!(
            episode_statistics(GateMode::Gate, 0.5, 2, &steps, 0),
            (0.0, 4.0)
        );
        assert_eq!(
            episode_statistics(GateMode::Weight, 0.5, 2, &steps, 0),
            (0.8, 4.0)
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
