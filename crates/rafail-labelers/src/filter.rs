//! Comparison filtering for the progress labeler (paper section III-B): which equal- and
//! strict-progress comparisons a training phase uses, from the current model's predicted window
//! progress.
//!
//! - Equal comparisons are scored by inconsistency: the predicted progress difference `|delta|`
//!   plus the mean crossing magnitude with the other equal comparisons between the same two
//!   episodes (comparison `i` says `a@s_i = b@t_i`, `j` says `a@s_j = b@t_j`; they cross when
//!   `s_i < s_j` but `t_i > t_j`, by `min(|s_i - s_j|, |t_i - t_j|)` in episode-normalised
//!   time). The most consistent `keep_equal_fraction` is retained.
//! - Strict comparisons: a budget of `strict_ratio` per retained equal one. Up to
//!   `close_fraction` of it goes to the strict comparisons temporally closest to a retained
//!   equal window (a window in the same episode within `close_radius` of normalised time),
//!   closest first; the rest is sampled at random from the remaining strict comparisons.

use rafail_annotate::Preference;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Comparison filtering settings (`[progress.filter]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FilterConfig {
    /// Whether to filter at all; `false` trains on every comparison.
    pub enabled: bool,
    /// Fraction of the equal-progress comparisons kept (the most consistent ones).
    pub keep_equal_fraction: f32,
    /// Strict comparisons kept per retained equal one. Without any equal comparison every
    /// strict comparison is kept.
    pub strict_ratio: f32,
    /// Share of the strict budget given to comparisons close to retained equal windows (the
    /// rest is random, so the whole episode range stays covered).
    pub close_fraction: f32,
    /// "Close": a window within this distance, in episode-normalised time (0..1), of a
    /// retained equal window of the same episode.
    pub close_radius: f32,
}

impl Default for FilterConfig {
    fn default() -> Self {
        FilterConfig {
            enabled: true,
            keep_equal_fraction: 0.8,
            strict_ratio: 2.0,
            close_fraction: 0.5,
            close_radius: 0.05,
        }
    }
}

impl FilterConfig {
    /// Checks the ranges; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        let unit = |name: &str, v: f32| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(format!(
                    "progress.filter.{name} is {v}; expected a value in 0..=1"
                ))
            }
        };
        unit("keep_equal_fraction", self.keep_equal_fraction)?;
        unit("close_fraction", self.close_fraction)?;
        unit("close_radius", self.close_radius)?;
        if !(self.strict_ratio >= 0.0 && self.strict_ratio.is_finite()) {
            return Err(format!(
                "progress.filter.strict_ratio is {}; expected a finite value >= 0",
                self.strict_ratio
            ));
        }
        Ok(())
    }
}

/// The comparisons a training phase uses, as indices into the preference list.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Filtered {
    /// Retained equal-progress comparisons (`progress == 0`).
    pub equal: Vec<usize>,
    /// Retained strict comparisons (`progress != 0`).
    pub strict: Vec<usize>,
}

impl Filtered {
    /// Every comparison, unfiltered.
    pub fn all(prefs: &[Preference]) -> Self {
        let (equal, strict) = (0..prefs.len()).partition(|&i| prefs[i].progress == 0);
        Filtered { equal, strict }
    }

    /// Retained indices, equal then strict.
    pub fn indices(&self) -> Vec<usize> {
        self.equal.iter().chain(&self.strict).copied().collect()
    }
}

/// Filters `prefs` (all referenced episodes have `lengths[episode]` frames) given the current
/// predicted progress `predicted[i] = (p0, p1)` of each comparison's windows.
pub fn filter_comparisons(
    prefs: &[Preference],
    lengths: &[usize],
    predicted: &[(f32, f32)],
    config: &FilterConfig,
    rng: &mut ChaCha8Rng,
) -> Filtered {
    assert_eq!(
        prefs.len(),
        predicted.len(),
        "one prediction per comparison"
    );
    if !config.enabled {
        return Filtered::all(prefs);
    }
    let all = Filtered::all(prefs);
    // Normalised time of a window's centre.
    let time = |ep: u32, start: u32| {
        let len = lengths[ep as usize].max(1) as f32;
        (start as f32 + 0.5 * rafail_annotate::WINDOW_LEN as f32).min(len) / len
    };

    // Equal comparisons: inconsistency score, lowest kept.
    let mut scored: Vec<(f32, usize)> = all
        .equal
        .iter()
        .map(|&i| {
            let (p0, p1) = predicted[i];
            let (w0, w1) = (prefs[i].window0, prefs[i].window1);
            let mut crossing = 0.0;
            let mut others = 0usize;
            if w0.episode != w1.episode {
                let (xi, yi) = (time(w0.episode, w0.start), time(w1.episode, w1.start));
                for &j in &all.equal {
                    let (v0, v1) = (prefs[j].window0, prefs[j].window1);
                    // Orient j like i (episode a first); skip other episode pairs.
                    let (xj, yj) = if (v0.episode, v1.episode) == (w0.episode, w1.episode) {
                        (time(v0.episode, v0.start), time(v1.episode, v1.start))
                    } else if (v1.episode, v0.episode) == (w0.episode, w1.episode) {
                        (time(v1.episode, v1.start), time(v0.episode, v0.start))
                    } else {
                        continue;
                    };
                    if j == i {
                        continue;
                    }
                    others += 1;
                    if (xi - xj) * (yi - yj) < 0.0 {
                        crossing += (xi - xj).abs().min((yi - yj).abs());
                    }
                }
            }
            let conflict = if others > 0 {
                crossing / others as f32
            } else {
                0.0
            };
            ((p0 - p1).abs() + conflict, i)
        })
        .collect();
    scored.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let keep =
        ((config.keep_equal_fraction * scored.len() as f32).ceil() as usize).min(scored.len());
    let mut equal: Vec<usize> = scored[..keep].iter().map(|&(_, i)| i).collect();
    equal.sort_unstable();

    if equal.is_empty() {
        return Filtered {
            equal,
            strict: all.strict,
        };
    }
    let budget =
        ((config.strict_ratio * equal.len() as f32).round() as usize).min(all.strict.len());

    // Retained equal windows per episode, as normalised times.
    let mut anchors: Vec<Vec<f32>> = vec![Vec::new(); lengths.len()];
    for &i in &equal {
        for w in [prefs[i].window0, prefs[i].window1] {
            anchors[w.episode as usize].push(time(w.episode, w.start));
        }
    }
    let distance = |i: usize| {
        [prefs[i].window0, prefs[i].window1]
            .iter()
            .flat_map(|w| {
                let t = time(w.episode, w.start);
                anchors[w.episode as usize]
                    .iter()
                    .map(move |a| (a - t).abs())
            })
            .fold(f32::INFINITY, f32::min)
    };
    let mut close: Vec<(f32, usize)> = all
        .strict
        .iter()
        .map(|&i| (distance(i), i))
        .filter(|&(d, _)| d <= config.close_radius)
        .collect();
    close.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let n_close = ((config.close_fraction * budget as f32).round() as usize).min(close.len());
    let mut strict: Vec<usize> = close[..n_close].iter().map(|&(_, i)| i).collect();
    let mut rest: Vec<usize> = all
        .strict
        .iter()
        .copied()
        .filter(|i| !strict.contains(i))
        .collect();
    rest.shuffle(rng);
    strict.extend(rest.into_iter().take(budget - n_close));
    strict.sort_unstable();
    Filtered { equal, strict }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rafail_annotate::Window;
    use rand::SeedableRng;

    fn pref(e0: u32, s0: u32, e1: u32, s1: u32, progress: i8) -> Preference {
        Preference {
            window0: Window {
                episode: e0,
                start: s0,
            },
            window1: Window {
                episode: e1,
                start: s1,
            },
            importance: vec![],
            progress,
        }
    }

    #[test]
    fn crossing_equal_comparison_is_dropped_and_strict_budget_holds() {
        let lengths = [100, 100];
        let prefs = vec![
            pref(0, 10, 1, 12, 0),
            pref(0, 40, 1, 38, 0),
            pref(1, 62, 0, 60, 0),
            // Crosses all three (early in episode 0, late in episode 1).
            pref(0, 20, 1, 80, 0),
            pref(0, 11, 1, 30, 1),
            pref(0, 50, 1, 90, 1),
            pref(1, 70, 0, 0, -1),
            pref(0, 90, 0, 25, -1),
            pref(1, 39, 1, 96, 1),
            pref(0, 1, 1, 99, 1),
            pref(0, 3, 1, 97, 1),
        ];
        // Predictions from normalised time (an untrained model is close to it).
        let predicted: Vec<(f32, f32)> = prefs
            .iter()
            .map(|p| {
                (
                    p.window0.start as f32 / 100.0,
                    p.window1.start as f32 / 100.0,
                )
            })
            .collect();
        let config = FilterConfig {
            keep_equal_fraction: 0.75,
            strict_ratio: 1.0,
            close_fraction: 0.5,
            close_radius: 0.05,
            ..FilterConfig::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let f = filter_comparisons(&prefs, &lengths, &predicted, &config, &mut rng);
        assert_eq!(f.equal, vec![0, 1, 2]);
        assert_eq!(f.strict.len(), 3);
        // 4 (0@11 next to 0@10) and 8 (1@39 next to 1@38) are the close ones; budget 3 with
        // close share 0.5 rounds to 2 close, one random.
        assert!(
            f.strict.contains(&4) && f.strict.contains(&8),
            "{:?}",
            f.strict
        );

        let all = filter_comparisons(
            &prefs,
            &lengths,
            &predicted,
            &FilterConfig {
                enabled: false,
                ..config
            },
            &mut rng,
        );
        assert_eq!(all.equal.len() + all.strict.len(), prefs.len());
    }

    #[test]
    fn without_equal_comparisons_all_strict_are_kept() {
        let prefs = vec![pref(0, 1, 0, 30, 1), pref(0, 50, 0, 3, -1)];
        let predicted = vec![(0.0, 0.3), (0.5, 0.0)];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let f = filter_comparisons(
            &prefs,
            &[60],
            &predicted,
            &FilterConfig::default(),
            &mut rng,
        );
        assert_eq!(f.strict, vec![0, 1]);
        assert!(f.equal.is_empty());
    }
}
