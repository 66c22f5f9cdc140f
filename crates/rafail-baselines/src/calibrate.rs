//! Thresholds from held-out successful demonstrations, and the alarms they give.
//!
//! A score trace is one value per step, `NaN` where the method has no input (the scene had too
//! few points): such a step never alarms and is skipped by every statistic.
//!
//! - [`episode_threshold`]: split conformal prediction on the episode maxima, the same
//!   finite-sample quantile as RAFAIL's calibration (`rafail_train::conformal::split_quantile`).
//!   With a persistence of `m` ticks (the Scene ablation takes the task's
//!   `detection.persistence_ticks`, like RAFAIL's detector) an episode's statistic is its
//!   maximum over time of the minimum of `m` consecutive scored steps, and a step alarms when it
//!   and the `m - 1` steps before it are all over the threshold; `m = 1` is the plain maximum
//!   and the first step over the threshold. A step without a score breaks the run. The Scene
//!   ablation's trace is first averaged over the task's `detection.evidence_ticks`
//!   ([`average`], the runtime's `decision::Evidence`).
//! - [`Band`]: FAIL-Detect's time-varying CP band (METHOD.md 3) with the sign fixed in
//!   FAIL-Detect PR #8: the held-out traces are split into a first part `A` and the rest `B`;
//!   `mu(t)` and `s(t)` are the mean and the (population) standard deviation at step `t` over
//!   the traces of `A` that reach `t` (beyond the longest trace of `A`, its last values), `s`
//!   floored at `s_floor` times its mean over time; each trace of `B` gives
//!   `max_t (y(t) - mu(t)) / s(t)`; `h` is the split-CP quantile of those at `alpha`; a step
//!   alarms when `y(t) > mu(t) + h s(t)`.

use firmware_like_runtime::decision::{Evidence, Streak};
use rafail_train::conformal::{Quantile, persistent_max, quantile_rank, split_quantile};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

/// The split-CP threshold of the held-out traces' episode statistics (RAFAIL's
/// `persistent_max` with a persistence of `ticks`: the maximum over the scored steps for 1) at
/// `alpha`.
pub fn episode_threshold(heldout: &[Vec<f32>], alpha: f32, ticks: u16) -> Result<Quantile, String> {
    let maxima: Vec<f32> = heldout
        .iter()
        .map(|t| persistent_max(t, usize::from(ticks)))
        .collect();
    split_quantile(&maxima, alpha).ok_or_else(|| {
        format!(
            "no split-CP threshold from {} held-out episode maxima at alpha {alpha} (none, or \
             not finite)",
            maxima.len()
        )
    })
}

/// Replaces `trace` by the runtime's moving average of it with time constant `ticks`
/// (`decision::Evidence`; unchanged for `ticks <= 1`). A `NaN` step stays `NaN` and leaves the
/// average as it was.
pub fn average(trace: &mut [f32], ticks: u16) {
    if ticks <= 1 {
        return;
    }
    let mut evidence = Evidence::default();
    for value in trace {
        *value = evidence.update(*value, ticks);
    }
}

/// The first step whose score and the `ticks - 1` scores before it exceed `threshold` (the
/// runtime detector's `Streak`).
pub fn first_alarm(trace: &[f32], threshold: f32, ticks: u16) -> Option<usize> {
    let mut streak = Streak::default();
    trace
        .iter()
        .position(|&s| streak.update(s > threshold, ticks))
}

/// FAIL-Detect's time-varying CP band (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct Band {
    /// `mu(t)`.
    pub mu: Vec<f32>,
    /// `s(t)` (floored).
    pub s: Vec<f32>,
    /// The band width `h` and how it was obtained.
    pub h: Quantile,
    /// Positions (in the held-out list) of the traces of the first part.
    pub first: Vec<usize>,
    /// Positions of the rest.
    pub rest: Vec<usize>,
}

impl Band {
    /// The band from `heldout` with the parts `first` and `rest` (positions in `heldout`).
    pub fn fit(
        heldout: &[Vec<f32>],
        first: &[usize],
        rest: &[usize],
        alpha: f32,
        s_floor: f32,
    ) -> Result<Band, String> {
        if first.is_empty() || rest.is_empty() {
            return Err(format!(
                "the CP band needs held-out traces in both parts ({} and {})",
                first.len(),
                rest.len()
            ));
        }
        let len = first.iter().map(|&i| heldout[i].len()).max().unwrap_or(0);
        let mut mu = Vec::with_capacity(len);
        let mut s = Vec::with_capacity(len);
        for t in 0..len {
            let values: Vec<f64> = first
                .iter()
                .filter_map(|&i| heldout[i].get(t))
                .filter(|v| !v.is_nan())
                .map(|&v| f64::from(v))
                .collect();
            if values.is_empty() {
                // Nothing scored at this step: carry the previous values (0 at the start).
                mu.push(mu.last().copied().unwrap_or(0.0));
                s.push(s.last().copied().unwrap_or(0.0));
                continue;
            }
            let n = values.len() as f64;
            let m = values.iter().sum::<f64>() / n;
            let var = values.iter().map(|v| (v - m).powi(2)).sum::<f64>() / n;
            mu.push(m as f32);
            s.push(var.sqrt() as f32);
        }
        let mean_s = if s.is_empty() {
            0.0
        } else {
            s.iter().sum::<f32>() / s.len() as f32
        };
        let floor = (s_floor * mean_s).max(1e-12);
        s.iter_mut().for_each(|v| *v = v.max(floor));
        let mut band = Band {
            mu,
            s,
            h: Quantile {
                threshold: 0.0,
                rank: 0,
                clamped: false,
                achieved_alpha: alpha,
            },
            first: first.to_vec(),
            rest: rest.to_vec(),
        };
        let scores: Vec<f32> = rest
            .iter()
            .map(|&i| {
                let m = heldout[i]
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| !v.is_nan())
                    .map(|(t, &y)| (y - band.mu_at(t)) / band.s_at(t))
                    .fold(f32::NEG_INFINITY, f32::max);
                if m.is_finite() { m } else { 0.0 }
            })
            .collect();
        band.h = split_quantile(&scores, alpha)
            .ok_or_else(|| format!("no CP band quantile from {} band scores", scores.len()))?;
        Ok(band)
    }

    fn mu_at(&self, t: usize) -> f32 {
        self.mu.get(t).or(self.mu.last()).copied().unwrap_or(0.0)
    }

    fn s_at(&self, t: usize) -> f32 {
        self.s.get(t).or(self.s.last()).copied().unwrap_or(1.0)
    }

    /// `mu(t) + h s(t)`.
    pub fn threshold(&self, t: usize) -> f32 {
        self.mu_at(t) + self.h.threshold * self.s_at(t)
    }

    /// The first step above the band.
    pub fn first_alarm(&self, trace: &[f32]) -> Option<usize> {
        trace
            .iter()
            .enumerate()
            .position(|(t, &y)| y > self.threshold(t))
    }
}

/// The fewest band scores whose split-CP quantile reaches `alpha` (`ceil((m + 1)(1 - alpha))
/// <= m`, i.e. `m >= 1 / alpha - 1`): 9 at alpha 0.1. `None` for an alpha outside (0, 1).
pub fn rest_reaching(alpha: f32) -> Option<usize> {
    if !(alpha > 0.0 && alpha < 1.0) {
        return None;
    }
    (1..).find(|&m| quantile_rank(m, alpha) <= m)
}

/// The parts of `n` held-out traces: a seeded shuffle, then the first `k` positions (sorted) and
/// the rest (sorted), with `k = clamp(round(first_part * n), 2, n - 1)`; with `reach_alpha`, `k`
/// is lowered (not below 2) until the rest has [`rest_reaching`]`(alpha)` traces, so that the
/// band's quantile reaches `alpha` when `n` allows it.
pub fn band_parts(
    n: usize,
    first_part: f32,
    alpha: f32,
    reach_alpha: bool,
    seed: u64,
) -> Option<(Vec<usize>, Vec<usize>)> {
    if n < 3 {
        return None;
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed ^ 0xba0d));
    let mut k = ((first_part * n as f32).round() as usize).clamp(2, n - 1);
    if reach_alpha && let Some(rest) = rest_reaching(alpha) {
        k = k.min(n.saturating_sub(rest)).max(2);
    }
    let (mut a, mut b) = (order[..k].to_vec(), order[k..].to_vec());
    a.sort_unstable();
    b.sort_unstable();
    Some((a, b))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_threshold_is_the_ranked_maximum_and_nan_steps_are_skipped() {
        let traces = vec![
            vec![0.1, f32::NAN, 0.3],
            vec![0.5, 0.2],
            vec![f32::NAN, f32::NAN],
        ];
        assert_eq!(persistent_max(&traces[0], 1), 0.3);
        assert_eq!(persistent_max(&traces[2], 1), 0.0);
        // n = 3, alpha = 0.25: rank ceil(4 * 0.75) = 3, the largest maximum.
        let q = episode_threshold(&traces, 0.25, 1).unwrap();
        assert_eq!((q.threshold, q.rank, q.clamped), (0.5, 3, false));
        assert_eq!(first_alarm(&[0.1, f32::NAN, 0.6, 0.7], 0.5, 1), Some(2));
        assert_eq!(first_alarm(&[0.5, f32::NAN], 0.5, 1), None);
    }

    #[test]
    fn persistence_needs_consecutive_scored_steps_over_the_threshold() {
        let trace = [-1.0, 0.6, 0.7, f32::NAN, 0.9, 0.8, 0.95, 0.2];
        assert_eq!(first_alarm(&trace, 0.5, 2), Some(2));
        // The NaN step breaks the run: 0.9, 0.8, 0.95 is the first run of three.
        assert_eq!(first_alarm(&trace, 0.5, 3), Some(6));
        assert_eq!(first_alarm(&trace, 0.5, 4), None);
        assert_eq!(persistent_max(&trace, 2), 0.8);
        assert_eq!(persistent_max(&trace, 3), 0.8);
        assert_eq!(persistent_max(&trace, 4), 0.2);
        // Negative scores stay negative; no run of two scored steps gives 0.
        assert_eq!(persistent_max(&[-3.0, -2.0, f32::NAN, -1.0], 2), -3.0);
        assert_eq!(persistent_max(&[-3.0, f32::NAN, -1.0], 2), 0.0);
        // The statistic exceeds the threshold exactly when the rule alarms.
        for ticks in 1..5 {
            for t in [0.1_f32, 0.5, 0.85] {
                assert_eq!(
                    persistent_max(&trace, usize::from(ticks)) > t,
                    first_alarm(&trace, t, ticks).is_some(),
                    "ticks {ticks} threshold {t}"
                );
            }
        }
    }

    #[test]
    fn the_average_is_the_runtime_recursion_and_skips_nan_steps() {
        let mut trace = [4.0, f32::NAN, 0.0, 2.0];
        average(&mut trace, 1);
        assert!(trace[1].is_nan() && trace[3] == 2.0);
        average(&mut trace, 4);
        assert_eq!(trace[0], 1.0);
        assert!(trace[1].is_nan());
        assert_eq!(&trace[2..], &[0.75, 1.0625]);
    }

    #[test]
    fn band_parts_split_and_cover() {
        // FAIL-Detect's 30/70 split of 12: 4 and 8.
        let (a, b) = band_parts(12, 0.3, 0.1, false, 7).unwrap();
        assert_eq!((a.len(), b.len()), (4, 8));
        let mut all = [a.clone(), b].concat();
        all.sort_unstable();
        assert_eq!(all, (0..12).collect::<Vec<_>>());
        assert_eq!(band_parts(4, 0.3, 0.1, false, 7).unwrap().0.len(), 2);
        assert!(band_parts(2, 0.3, 0.1, false, 7).is_none());
    }

    #[test]
    fn band_parts_leave_enough_traces_to_reach_alpha() {
        assert_eq!(rest_reaching(0.1), Some(9));
        assert_eq!(rest_reaching(0.25), Some(3));
        assert_eq!(rest_reaching(0.2), Some(4));
        assert_eq!(rest_reaching(0.0), None);
        // 12 at alpha 0.1: 3 and 9; the band quantile is then not clamped and reaches 0.1
        // (8 left by the 30% split reach only 1/9).
        let (a, b) = band_parts(12, 0.3, 0.1, true, 7).unwrap();
        assert_eq!((a.len(), b.len()), (3, 9));
        let scores: Vec<f32> = (0..b.len()).map(|i| i as f32).collect();
        let q = split_quantile(&scores, 0.1).unwrap();
        assert!(!q.clamped && q.achieved_alpha == 0.1, "{q:?}");
        let short = split_quantile(&scores[..8], 0.1).unwrap();
        assert!(short.clamped && (short.achieved_alpha - 1.0 / 9.0).abs() < 1e-7);
        // Too few to reach it: the first part keeps its 2 traces, the rest what is left.
        let (a, b) = band_parts(6, 0.3, 0.1, true, 7).unwrap();
        assert_eq!((a.len(), b.len()), (2, 4));
        // A large n keeps FAIL-Detect's share.
        let (a, b) = band_parts(40, 0.3, 0.1, true, 7).unwrap();
        assert_eq!((a.len(), b.len()), (12, 28));
    }
}
