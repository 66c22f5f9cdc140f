//! The alarm decision (METHOD.md 1.4-1.5): per relationship a gate, weight or no-gate rule
//! against its conformal threshold, optionally on the moving average of its gated statistic
//! ([`Evidence`]), the persistence that rule must show before the relationship fires, the
//! summed rule across relationships (`detection.combine = "sum"`, [`fire_summed`]), the
//! attribution of the tick's firing, and the episode latch.

use crate::report::{Alarm, RelationshipReport};
use crate::tables::{Combine, GateMode};

/// Whether relationship `k` fires, and its ratio (decision statistic over threshold).
///
/// - `Gate`: fires when `importance > theta_imp` and `score > threshold`; ratio
///   `score / threshold`.
/// - `Weight`: fires when `importance * score > threshold`; ratio
///   `importance * score / threshold`.
/// - `None`: fires when `score > threshold`; ratio `score / threshold`.
///
/// A NaN score never fires. Thresholds are positive (the bundle loader refuses others).
pub fn decide(
    mode: GateMode,
    theta_imp: f32,
    importance: f32,
    score: f32,
    threshold: f32,
) -> (bool, f32) {
    match mode {
        GateMode::Gate => (
            importance > theta_imp && score > threshold,
            score / threshold,
        ),
        GateMode::Weight => {
            let statistic = importance * score;
            (statistic > threshold, statistic / threshold)
        }
        GateMode::None => (score > threshold, score / threshold),
    }
}

/// The statistic relationship `k`'s rule compares with its threshold at one tick: the raw score
/// where the importance passes `theta_imp` and 0 under a closed gate (`Gate`), the product
/// `importance * score` (`Weight`), the raw score (`None`). [`decide`] fires exactly when it
/// exceeds the (positive) threshold; calibration takes its episode maximum.
pub fn gated_statistic(mode: GateMode, theta_imp: f32, importance: f32, score: f32) -> f32 {
    match mode {
        GateMode::Gate if importance > theta_imp => score,
        GateMode::Gate => 0.0,
        GateMode::Weight => importance * score,
        GateMode::None => score,
    }
}

/// The moving average of one relationship's [`gated_statistic`] over evaluated ticks
/// (`detection.evidence_ticks`, its time constant in ticks): with `n > 1` ticks the rule
/// compares `e(t) = e(t-1) + (g(t) - e(t-1)) / n` with the threshold instead of `g(t)`.
///
/// Why: a successful episode's per-tick scores are noisy and the conformal threshold is the
/// largest of a few episode maxima, so one noisy tick sets it; a failure changes the scene for
/// many ticks (a dropped object stays dropped). Averaging lowers the noise that sets the
/// threshold more than the sustained evidence of a failure, at a delay of about `n` ticks.
/// An unobserved relationship contributes 0 (its evidence decays); a NaN statistic (failed
/// score) decides nothing and leaves the average. Calibration runs the same recursion
/// (`rafail_train::conformal::episode_statistics`), so the conformal bound holds for it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Evidence {
    average: f32,
}

impl Evidence {
    /// Adds one evaluated tick's statistic; returns the statistic the rule compares (the
    /// statistic itself for `evidence_ticks <= 1`, NaN for a NaN statistic).
    pub fn update(&mut self, statistic: f32, evidence_ticks: u16) -> f32 {
        if statistic.is_nan() {
            return f32::NAN;
        }
        self.average = if evidence_ticks <= 1 {
            statistic
        } else {
            self.average + (statistic - self.average) / f32::from(evidence_ticks)
        };
        self.average
    }

    /// The current average.
    pub fn value(&self) -> f32 {
        self.average
    }
}

/// One relationship's rule settings (`detection.gate_mode`, `theta_imp`, `evidence_ticks`): how
/// its importance gates its score and how many ticks its evidence averages over.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RelationshipRule {
    /// How importance gates the score.
    pub mode: GateMode,
    /// The gate's importance level.
    pub theta_imp: f32,
    /// Time constant of the moving average of the gated statistic (1: each tick's own).
    pub evidence_ticks: u16,
}

/// [`decide`] on the moving average of the gated statistic ([`Evidence`]): `(fired, ratio)`
/// with ratio `average / threshold`. With `evidence_ticks <= 1` exactly [`decide`] (the
/// average would be the tick's own statistic; `evidence` is left alone).
pub fn decide_on_evidence(
    rule: RelationshipRule,
    importance: f32,
    score: f32,
    threshold: f32,
    evidence: &mut Evidence,
) -> (bool, f32) {
    let RelationshipRule {
        mode,
        theta_imp,
        evidence_ticks,
    } = rule;
    if evidence_ticks <= 1 {
        return decide(mode, theta_imp, importance, score, threshold);
    }
    let average = evidence.update(
        gated_statistic(mode, theta_imp, importance, score),
        evidence_ticks,
    );
    (average > threshold, average / threshold)
}

/// Relationship `k`'s share of the summed rule at one tick (`detection.combine = "sum"`): the
/// statistic its own rule compares ([`gated_statistic`], or its moving average with
/// `evidence_ticks > 1`) over its threshold, 0 for a NaN (a failed score decides nothing).
/// `ratio` is what [`decide_on_evidence`] returned for the tick; call it after that, once per
/// observed relationship. An unobserved relationship's share is 0.
pub fn summed_share(
    rule: RelationshipRule,
    importance: f32,
    score: f32,
    threshold: f32,
    ratio: f32,
) -> f32 {
    let share = if rule.evidence_ticks <= 1 {
        // `decide`'s ratio is the raw score's under a closed gate; the sum takes what the
        // rule compares.
        gated_statistic(rule.mode, rule.theta_imp, importance, score) / threshold
    } else {
        ratio
    };
    if share.is_nan() { 0.0 } else { share }
}

/// One observed relationship's tick under the detector's rule: what its own rule says and what
/// it adds to the summed rule.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RuleTick {
    /// Whether its own rule held on this tick (before persistence).
    pub held: bool,
    /// The ratio its report carries ([`decide_on_evidence`]'s).
    pub ratio: f32,
    /// Its share of the summed rule ([`summed_share`]); used only with `combine = "sum"`.
    pub share: f32,
}

/// [`decide_on_evidence`] then [`summed_share`] for one observed relationship: the one step
/// the runtime, the evaluation's replay and calibration's equivalence tests all take per
/// relationship and tick, so the three cannot drift apart. The share costs one division.
pub fn rule_tick(
    rule: RelationshipRule,
    importance: f32,
    score: f32,
    threshold: f32,
    evidence: &mut Evidence,
) -> RuleTick {
    let (held, ratio) = decide_on_evidence(rule, importance, score, threshold, evidence);
    let share = summed_share(rule, importance, score, threshold, ratio);
    RuleTick { held, ratio, share }
}

/// The summed rule on one tick (`detection.combine = "sum"`): the detector's rule holds when
/// the relationships' `shares` ([`summed_share`]) and the progress regression's
/// `regression_share` (the drop over its threshold, [`regression_share`]; 0 without
/// `detection.progress_regression`) add up to more than 1, i.e. when
/// `sum_k e_k / c_k + d / D > theta` for thresholds `theta * c_k` and `theta * D`; it fires once
/// it held on `persistence_ticks` consecutive ticks (`streak`, one for the detector). A firing
/// tick is attributed to the relationship with the largest share (the lowest index on a tie),
/// or, when the regression's share is larger than every relationship's, to the
/// [`most_important`] observed relationship (the stage the task fell back from); it gets
/// `fired` and the summed ratio; every other relationship's `fired` is cleared (their ratios
/// stay what their own rule reported, [`decide_on_evidence`]'s). Calibration takes the same sum
/// (`rafail_train::conformal::detector_statistics`).
pub fn fire_summed(
    relationships: &mut [RelationshipReport],
    shares: &[f32],
    regression_share: f32,
    streak: &mut Streak,
    persistence_ticks: u16,
) {
    let total: f32 = shares.iter().sum::<f32>() + regression_share;
    let mut largest: Option<(usize, f32)> = None;
    for (k, &share) in shares.iter().enumerate() {
        if share > 0.0 && largest.is_none_or(|(_, s)| share > s) {
            largest = Some((k, share));
        }
    }
    if regression_share > largest.map_or(0.0, |(_, s)| s) {
        largest = most_important(relationships).map(|k| (k, regression_share));
    }
    for rel in relationships.iter_mut() {
        rel.fired = false;
    }
    if streak.update(total > 1.0, persistence_ticks)
        && let Some((k, _)) = largest
    {
        relationships[k].fired = true;
        relationships[k].ratio = total;
    }
}

/// The detector's rule on one tick, after every relationship's own ([`rule_tick`]): under
/// `Combine::Sum` the summed rule ([`fire_summed`], the progress regression one more share);
/// under `Combine::Max` each relationship fired on its own and the progress regression is a
/// rule of its own ([`fire_regression`]). `regression` is the tick's `(drop, threshold)` with
/// `detection.progress_regression`, `None` without it. The runtime and the evaluation's replay
/// both take this step, so they decide alike.
pub fn fire_detector(
    relationships: &mut [RelationshipReport],
    shares: &[f32],
    combine: Combine,
    regression: Option<(f32, f32)>,
    summed_streak: &mut Streak,
    persistence_ticks: u16,
) {
    match (combine, regression) {
        (Combine::Sum, _) => fire_summed(
            relationships,
            shares,
            regression.map_or(0.0, |(drop, threshold)| regression_share(drop, threshold)),
            summed_streak,
            persistence_ticks,
        ),
        (Combine::Max, Some((drop, threshold))) => fire_regression(relationships, drop, threshold),
        (Combine::Max, None) => {}
    }
}

/// The progress regression's share of the summed rule (`detection.combine = "sum"` with
/// `detection.progress_regression`): the `drop` below the episode's peak over its `threshold`
/// (`theta * D`, D the largest drop of the held-out demonstrations), 0 for a NaN.
pub fn regression_share(drop: f32, threshold: f32) -> f32 {
    let share = drop / threshold;
    if share.is_nan() { 0.0 } else { share }
}

/// How far the task's progress has fallen back in the episode (`detection.progress_regression`):
/// the moving average of progress (the [`Evidence`] recursion with `evidence_ticks`) below its
/// running maximum over the episode's evaluated ticks.
///
/// Why: progress never goes back in a successful execution (the labels are monotone by
/// construction, METHOD.md 2.C), while a fallen cup or a dropped object sends the scene back to
/// an earlier stage, where the relationship scores find it normal. The estimator's progress is
/// noisy from tick to tick; averaging it first keeps one noisy tick from reading as a regression.
/// Calibration runs the same recursion on the held-out demonstrations
/// (`rafail_train::conformal::progress_drop`) and sets the threshold at their largest drops.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ProgressRegression {
    average: Evidence,
    peak: Option<f32>,
}

impl ProgressRegression {
    /// Adds one evaluated tick's progress; returns the drop below the episode's peak (0 while
    /// progress rises; NaN progress changes nothing and returns the current drop).
    pub fn update(&mut self, progress: f32, evidence_ticks: u16) -> f32 {
        if progress.is_nan() {
            return self.drop();
        }
        let average = if self.peak.is_none() {
            // The first tick starts the average at its own value, not at 0.
            self.average = Evidence { average: progress };
            progress
        } else {
            self.average.update(progress, evidence_ticks)
        };
        self.peak = Some(self.peak.map_or(average, |p| p.max(average)));
        self.drop()
    }

    /// The current drop below the peak.
    pub fn drop(&self) -> f32 {
        self.peak.map_or(0.0, |p| p - self.average.value())
    }
}

/// The relationship a progress regression is attributed to: the observed one with the highest
/// importance (the lowest index on a tie), `None` when none is observed.
pub fn most_important(relationships: &[RelationshipReport]) -> Option<usize> {
    let mut best: Option<(usize, f32)> = None;
    for (k, rel) in relationships.iter().enumerate() {
        if rel.observed && best.is_none_or(|(_, imp)| rel.importance > imp) {
            best = Some((k, rel.importance));
        }
    }
    best.map(|(k, _)| k)
}

/// Fires the progress regression rule on a tick whose `drop` exceeds `threshold`: the
/// [`most_important`] observed relationship fires, its ratio at least `drop / threshold`.
/// Nothing when no relationship is observed.
pub fn fire_regression(relationships: &mut [RelationshipReport], drop: f32, threshold: f32) {
    if drop <= threshold {
        return;
    }
    if let Some(k) = most_important(relationships) {
        let rel = &mut relationships[k];
        rel.fired = true;
        rel.ratio = rel.ratio.max(drop / threshold);
    }
}

/// Consecutive evaluated ticks on which one relationship's rule ([`decide`]) held, or (one for
/// the detector, `detection.combine = "sum"`) the summed rule ([`fire_summed`]).
///
/// A relationship fires once its rule held on `persistence_ticks` consecutive evaluated ticks
/// (`detection.persistence_ticks`; 1 is the paper's instantaneous rule). A tick on which the
/// rule did not hold (under the threshold, under a closed gate without averaging, entity
/// unobserved) resets the streak; stale ticks and failed inference decide nothing and leave it. The calibration
/// applies the same rule to the demonstrations (`rafail_train::conformal::persistent_max`), so
/// the conformal false-alarm bound holds for it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Streak {
    ticks: u16,
}

impl Streak {
    /// Records one evaluated tick's rule outcome; returns whether the relationship fires.
    pub fn update(&mut self, rule_held: bool, persistence_ticks: u16) -> bool {
        self.ticks = if rule_held {
            self.ticks.saturating_add(1)
        } else {
            0
        };
        rule_held && self.ticks >= persistence_ticks
    }

    /// Consecutive ticks the rule has held.
    pub fn ticks(&self) -> u16 {
        self.ticks
    }
}

/// The relationship the tick's alarm is attributed to: the highest ratio among those that
/// fired, the lowest index on a tie.
pub fn attribute(relationships: &[RelationshipReport]) -> Option<u8> {
    let mut best: Option<(usize, f32)> = None;
    for (k, rel) in relationships.iter().enumerate() {
        if rel.fired && best.is_none_or(|(_, ratio)| rel.ratio > ratio) {
            best = Some((k, rel.ratio));
        }
    }
    best.map(|(k, _)| k as u8)
}

/// The episode's alarm: set by the first tick that fires, kept until [`Latch::reset`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Latch {
    alarm: Option<Alarm>,
}

impl Latch {
    /// Records a tick; returns the (possibly just set) alarm.
    pub fn update(
        &mut self,
        tick: u64,
        seq: u64,
        fired: Option<u8>,
        relationships: &[RelationshipReport],
    ) -> Option<Alarm> {
        if let (None, Some(k)) = (self.alarm, fired) {
            self.alarm = Some(Alarm {
                tick,
                seq,
                relationship: k,
                ratio: relationships[usize::from(k)].ratio,
            });
        }
        self.alarm
    }

    /// The latched alarm.
    pub fn alarm(&self) -> Option<Alarm> {
        self.alarm
    }

    /// Clears the alarm (between episodes).
    pub fn reset(&mut self) {
        self.alarm = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rule with the shipped gate level 0.5.
    fn rule(mode: GateMode, evidence_ticks: u16) -> RelationshipRule {
        RelationshipRule {
            mode,
            theta_imp: 0.5,
            evidence_ticks,
        }
    }

    #[test]
    fn progress_regression_is_the_averaged_drop_below_the_peak() {
        let mut r = ProgressRegression::default();
        assert_eq!(r.drop(), 0.0);
        // Rising progress: no drop; the average starts at the first value.
        assert_eq!(r.update(0.2, 1), 0.0);
        assert_eq!(r.update(0.6, 1), 0.0);
        // Each tick on its own: the drop is the fall from the peak.
        assert!((r.update(0.1, 1) - 0.5).abs() < 1e-6);
        assert!(
            (r.update(f32::NAN, 1) - 0.5).abs() < 1e-6,
            "NaN changes nothing"
        );
        // Averaged over 4 ticks, one low tick moves the average a quarter of the way.
        let mut a = ProgressRegression::default();
        a.update(0.8, 4);
        assert!((a.update(0.0, 4) - 0.2).abs() < 1e-6);
        assert!(
            (a.update(0.8, 4) - 0.15).abs() < 1e-6,
            "0.6 + 0.2 / 4 = 0.65"
        );
    }

    #[test]
    fn a_regression_goes_to_the_most_important_observed_relationship() {
        let rel = |observed: bool, importance: f32| RelationshipReport {
            observed,
            importance,
            ..RelationshipReport::default()
        };
        assert_eq!(
            most_important(&[rel(true, 0.2), rel(false, 0.9), rel(true, 0.7)]),
            Some(2)
        );
        assert_eq!(most_important(&[rel(true, 0.5), rel(true, 0.5)]), Some(0));
        assert_eq!(most_important(&[rel(false, 0.5)]), None);
    }

    #[test]
    fn modes_follow_method_1_4() {
        // Gate: both conditions.
        assert_eq!(decide(GateMode::Gate, 0.5, 0.6, 2.0, 1.0), (true, 2.0));
        assert!(!decide(GateMode::Gate, 0.5, 0.5, 2.0, 1.0).0);
        assert!(!decide(GateMode::Gate, 0.5, 0.9, 1.0, 1.0).0);
        // Weight: the product.
        assert_eq!(decide(GateMode::Weight, 0.5, 0.25, 2.0, 0.4), (true, 1.25));
        assert!(!decide(GateMode::Weight, 0.5, 0.9, 1.0, 1.0).0);
        // None: importance ignored.
        assert!(decide(GateMode::None, 0.5, 0.0, 1.5, 1.0).0);
        assert!(!decide(GateMode::None, 0.5, 1.0, f32::NAN, 1.0).0);
    }

    #[test]
    fn evidence_averages_with_its_time_constant_and_one_tick_is_the_instant_rule() {
        let mut e = Evidence::default();
        assert_eq!(e.update(4.0, 4), 1.0);
        assert_eq!(e.update(0.0, 4), 0.75);
        // NaN decides nothing and keeps the average.
        assert!(e.update(f32::NAN, 4).is_nan());
        assert_eq!(e.value(), 0.75);
        assert_eq!(e.update(2.0, 1), 2.0);
        // One tick: exactly `decide`, ratio included, for every mode.
        for mode in [GateMode::Gate, GateMode::Weight, GateMode::None] {
            for (imp, score) in [(0.2, 3.0), (0.7, 3.0), (0.9, 0.5)] {
                let mut e = Evidence::default();
                assert_eq!(
                    decide_on_evidence(rule(mode, 1), imp, score, 1.0, &mut e),
                    decide(mode, 0.5, imp, score, 1.0)
                );
            }
        }
        // Two ticks over a closed gate: the average decays.
        let mut e = Evidence::default();
        let d =
            |e: &mut Evidence, imp| decide_on_evidence(rule(GateMode::Gate, 2), imp, 4.0, 1.5, e);
        assert_eq!(d(&mut e, 0.9), (true, 2.0 / 1.5));
        assert_eq!(d(&mut e, 0.1), (false, 1.0 / 1.5));
    }

    #[test]
    fn the_summed_rule_fires_on_shares_over_one_and_names_the_largest() {
        let rel = |observed| RelationshipReport {
            observed,
            ..RelationshipReport::default()
        };
        // Two relationships each under their threshold, together over it.
        let mut tick = [rel(true), rel(true), rel(false)];
        let mut streak = Streak::default();
        fire_summed(&mut tick, &[0.4, 0.7, 0.0], 0.0, &mut streak, 1);
        assert!(!tick[0].fired && tick[1].fired && !tick[2].fired);
        assert!((tick[1].ratio - 1.1).abs() < 1e-6);
        assert_eq!(attribute(&tick), Some(1));
        // Under 1 in all: nothing fires, the streak restarts.
        fire_summed(&mut tick, &[0.4, 0.5, 0.0], 0.0, &mut streak, 1);
        assert_eq!(attribute(&tick), None);
        assert_eq!(streak.ticks(), 0);
        // With persistence the sum must hold on consecutive ticks.
        let mut streak = Streak::default();
        let fired = [1.2_f32, 1.5, 1.3].map(|share| {
            fire_summed(&mut tick, &[share, 0.0, 0.0], 0.0, &mut streak, 2);
            attribute(&tick)
        });
        assert_eq!(fired, [None, Some(0), Some(0)]);
        // A tie goes to the lowest index.
        fire_summed(&mut tick, &[0.6, 0.6, 0.0], 0.0, &mut streak, 1);
        assert_eq!(attribute(&tick), Some(0));
    }

    #[test]
    fn the_progress_regression_adds_its_share_and_names_the_most_important_relationship() {
        let rel = |observed, importance| RelationshipReport {
            observed,
            importance,
            ..RelationshipReport::default()
        };
        let mut tick = [rel(true, 0.3), rel(true, 0.9), rel(false, 1.0)];
        let mut streak = Streak::default();
        // The relationships alone stay under 1; the fall back in progress adds the rest.
        fire_summed(&mut tick, &[0.4, 0.1, 0.0], 0.3, &mut streak, 1);
        assert_eq!(attribute(&tick), None);
        fire_summed(&mut tick, &[0.4, 0.1, 0.0], 0.6, &mut streak, 1);
        // The regression's share is the largest: the most important observed relationship
        // (not the unobserved one of importance 1) gets the alarm and the summed ratio.
        assert_eq!(attribute(&tick), Some(1));
        assert!((tick[1].ratio - 1.1).abs() < 1e-6);
        // A relationship with a larger share than the regression's keeps the alarm.
        fire_summed(&mut tick, &[0.7, 0.1, 0.0], 0.6, &mut streak, 1);
        assert_eq!(attribute(&tick), Some(0));
        // With nothing observed the sum cannot name a relationship and fires nothing.
        let mut unobserved = [rel(false, 0.5); 3];
        fire_summed(&mut unobserved, &[0.0; 3], 2.0, &mut streak, 1);
        assert_eq!(attribute(&unobserved), None);
        assert_eq!(regression_share(f32::NAN, 0.1), 0.0);
        assert!((regression_share(0.05, 0.1) - 0.5).abs() < 1e-6);
    }

    #[test]
    fn a_share_is_what_the_rule_compares_and_nan_adds_nothing() {
        // Per tick: a closed gate contributes nothing although `decide`'s ratio is 2.
        let (_, ratio) = decide(GateMode::Gate, 0.5, 0.2, 2.0, 1.0);
        assert_eq!(ratio, 2.0);
        assert_eq!(
            summed_share(rule(GateMode::Gate, 1), 0.2, 2.0, 1.0, ratio),
            0.0
        );
        assert_eq!(
            summed_share(rule(GateMode::Weight, 1), 0.25, 2.0, 1.0, 0.5),
            0.5
        );
        // Averaged: the average over the threshold, as `decide_on_evidence` returned it.
        assert_eq!(
            summed_share(rule(GateMode::Gate, 4), 0.9, 2.0, 1.0, 0.75),
            0.75
        );
        assert_eq!(
            summed_share(rule(GateMode::None, 4), 0.9, f32::NAN, 1.0, f32::NAN),
            0.0
        );
    }

    #[test]
    fn a_streak_fires_after_the_persistence_and_resets_on_a_miss() {
        let mut streak = Streak::default();
        let fired: [bool; 7] =
            [true, true, false, true, true, true, true].map(|held| streak.update(held, 3));
        assert_eq!(fired, [false, false, false, false, false, true, true]);
        assert_eq!(streak.ticks(), 4);
        // One tick is the instantaneous rule.
        let mut streak = Streak::default();
        assert_eq!(
            [true, false, true].map(|h| streak.update(h, 1)),
            [true, false, true]
        );
        // Saturates instead of wrapping.
        let mut streak = Streak { ticks: u16::MAX };
        assert!(streak.update(true, 2));
        assert_eq!(streak.ticks(), u16::MAX);
    }

    #[test]
    fn attribution_takes_the_highest_ratio_and_the_latch_keeps_the_first() {
        let rel = |fired, ratio| RelationshipReport {
            observed: true,
            fired,
            ratio,
            ..RelationshipReport::default()
        };
        let tick = [
            rel(true, 1.5),
            rel(false, 9.0),
            rel(true, 2.5),
            rel(true, 2.5),
        ];
        assert_eq!(attribute(&tick), Some(2));
        assert_eq!(attribute(&[rel(false, 3.0)]), None);
        let mut latch = Latch::default();
        assert_eq!(latch.update(1, 10, None, &tick), None);
        let alarm = latch.update(2, 11, Some(2), &tick).unwrap();
        assert_eq!(
            (alarm.tick, alarm.seq, alarm.relationship, alarm.ratio),
            (2, 11, 2, 2.5)
        );
        assert_eq!(latch.update(3, 12, Some(0), &tick), Some(alarm));
        latch.reset();
        assert_eq!(latch.alarm(), None);
    }
}
