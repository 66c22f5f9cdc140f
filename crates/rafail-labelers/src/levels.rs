//! Where a relationship's importance sits in `[0, 1]`: the labeler's scores anchored on the
//! demonstrations it labelled.
//!
//! The preference losses fix each relationship's order (which window is more important) and
//! nothing else: a score curve shifted or squeezed inside `[0, 1]` has the same strict and tie
//! losses, so whether a phase lands above or below `theta_imp` is left to the initialisation.
//! Every successful demonstration passes through all of a task's phases, so each one spans a
//! relationship's least and most important moments: its lowest and highest score are the two
//! ends of the scale. [`ImportanceLevels::fit`] takes the median over the demonstrations of those
//! per-demonstration extremes (from three demonstrations on, one mislabelled demonstration does
//! not move them) and
//! [`ImportanceLevels::apply`] maps them to 0 and 1.
//!
//! A relationship whose scores barely move (their median range is at most `min_range`) was
//! never ranked above itself by the annotations: its importance does not change during the task,
//! and the preferences cannot say whether it always or never matters. It gets the configured
//! `unranked_level` at every frame (0 by default: the gate stays closed for it, so a relationship
//! the annotator never singled out raises no alarm).

use serde::Serialize;

/// One relationship's anchors.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct RelationshipLevel {
    /// The labeler score mapped to importance 0 (median of the demonstrations' minima).
    pub low: f32,
    /// The labeler score mapped to importance 1 (median of the demonstrations' maxima).
    pub high: f32,
    /// Whether the scores move by more than `min_range`; `false`: the constant level is used.
    pub ranked: bool,
}

/// Per relationship anchors fitted on labelled demonstrations (module docs).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ImportanceLevels {
    /// Anchors by relationship, in the task's relationship order.
    pub relationships: Vec<RelationshipLevel>,
    /// Importance given to every frame of an unranked relationship.
    pub unranked_level: f32,
}

impl ImportanceLevels {
    /// Fits the anchors on `demos`, each a `[frame][relationship]` row-major score array of
    /// `relationships` columns; demonstrations without frames are skipped. With no frames at all
    /// every relationship is unranked.
    pub fn fit(
        demos: &[&[f32]],
        relationships: usize,
        min_range: f32,
        unranked_level: f32,
    ) -> ImportanceLevels {
        debug_assert!(
            relationships == 0 || demos.iter().all(|s| s.len() % relationships == 0),
            "score arrays of whole rows of {relationships} relationships"
        );
        let levels = (0..relationships)
            .map(|k| {
                let (mut lows, mut highs): (Vec<f32>, Vec<f32>) = demos
                    .iter()
                    .filter(|scores| scores.len() >= relationships)
                    .map(|scores| extremes(scores, relationships, k))
                    .unzip();
                let (low, high) = (median(&mut lows), median(&mut highs));
                RelationshipLevel {
                    low,
                    high,
                    ranked: high - low > min_range,
                }
            })
            .collect();
        ImportanceLevels {
            relationships: levels,
            unranked_level,
        }
    }

    /// Maps `scores` (`[frame][relationship]`, row-major) onto the anchored scale in place:
    /// `(score - low) / (high - low)` clamped to `[0, 1]`, the constant level when unranked.
    pub fn apply(&self, scores: &mut [f32]) {
        let r = self.relationships.len();
        if r == 0 {
            return;
        }
        debug_assert_eq!(scores.len() % r, 0, "whole rows of {r} relationships");
        for row in scores.chunks_exact_mut(r) {
            for (v, level) in row.iter_mut().zip(&self.relationships) {
                *v = if level.ranked {
                    ((*v - level.low) / (level.high - level.low)).clamp(0.0, 1.0)
                } else {
                    self.unranked_level
                };
            }
        }
    }
}

/// The smallest and largest score of relationship `k` in one demonstration's `[frame][r]` rows.
fn extremes(scores: &[f32], r: usize, k: usize) -> (f32, f32) {
    scores
        .chunks_exact(r)
        .map(|row| row[k])
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        })
}

/// Median of `values` (mean of the middle two for an even count); NaN when empty.
fn median(values: &mut [f32]) -> f32 {
    if values.is_empty() {
        return f32::NAN;
    }
    values.sort_by(f32::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranked_scores_span_zero_to_one_and_clamp_outside() {
        // Two relationships, three demos: the first moves 0.4..0.6, the second is flat.
        let a = [0.4, 0.7, 0.6, 0.71, 0.5, 0.7];
        let b = [0.42, 0.7, 0.58, 0.7];
        let c = [0.38, 0.69, 0.62, 0.7];
        let levels = ImportanceLevels::fit(&[&a, &b, &c], 2, 0.1, 0.0);
        let first = levels.relationships[0];
        assert!((first.low - 0.4).abs() < 1e-6 && (first.high - 0.6).abs() < 1e-6);
        assert!(first.ranked);
        assert!(!levels.relationships[1].ranked);
        let mut scores = vec![0.4, 0.7, 0.5, 0.7, 0.65, 0.7, 0.3, 0.7];
        levels.apply(&mut scores);
        let first_column: Vec<f32> = scores.iter().step_by(2).copied().collect();
        for (got, want) in first_column.iter().zip([0.0, 0.5, 1.0, 0.0]) {
            assert!((got - want).abs() < 1e-5, "{first_column:?}");
        }
        assert!(scores.iter().skip(1).step_by(2).all(|&v| v == 0.0));
    }

    #[test]
    fn one_mislabelled_demonstration_does_not_move_the_anchors() {
        let good = [0.2, 0.8];
        let odd = [0.0, 1.0];
        let levels = ImportanceLevels::fit(&[&good, &good, &odd], 1, 0.1, 0.0);
        assert_eq!(levels.relationships[0].low, 0.2);
        assert_eq!(levels.relationships[0].high, 0.8);
    }

    #[test]
    fn no_frames_leaves_every_relationship_at_the_unranked_level() {
        let levels = ImportanceLevels::fit(&[&[]], 2, 0.1, 1.0);
        assert!(levels.relationships.iter().all(|l| !l.ranked));
        let mut scores = vec![0.3, 0.9];
        levels.apply(&mut scores);
        assert_eq!(scores, vec![1.0, 1.0]);
    }
}
