//! Methods (the rows of the paper's tables) and the offline decision rules behind RAFAIL's
//! ablations: a [`Rule`] (gate mode, importance threshold, averaging, persistence) applied to
//! recorded
//! per-step scores and importances with the runtime's own `decision::decide`,
//! `decision::Streak`, `decision::attribute` and `decision::Latch`, and the thresholds of a rule
//! under a calibration rule ([`calibrate`]: `rafail_train::conformal::calibrate`, the code
//! training runs, on the calibration episodes' held-out records).
//!
//! A [`MethodEval`] is only a name, its hyperparameters and one [`Verdict`] per execution, so
//! methods computed elsewhere (baselines with their own scores) are added as more rows.

use firmware_like_runtime::decision::{
    self, Evidence, Latch, ProgressRegression, RuleTick, Streak,
};
use firmware_like_runtime::report::RelationshipReport;
use firmware_like_runtime::tables::{CalibrationRule, Combine, GateMode, TaskTable};
pub use rafail_train::conformal::Scales;
use rafail_train::conformal::{self, Calibrated, Setting, Temporal};
use rafail_train::replay::StepRecord;
use serde::{Deserialize, Serialize};

/// What one method said about one execution.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Verdict {
    /// The method alarmed during the execution.
    pub predicted_failure: bool,
    /// Step of the first alarm.
    pub first_alarm_step: Option<usize>,
    /// Relationship (spec order) the first alarm is attributed to; `None` for methods that do
    /// not attribute.
    pub firing_relationship: Option<usize>,
}

impl Verdict {
    /// A latched alarm `(step, relationship)`, or none.
    pub fn from_alarm(alarm: Option<(usize, usize)>) -> Verdict {
        match alarm {
            Some((step, k)) => Verdict {
                predicted_failure: true,
                first_alarm_step: Some(step),
                firing_relationship: Some(k),
            },
            None => Verdict::default(),
        }
    }
}

/// One row of the tables: a method and its verdict on every execution of a task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MethodEval {
    /// Row name, e.g. `RAFAIL (gate)`.
    pub name: String,
    /// Hyperparameters shown in the report, `(name, value)`.
    pub hyperparameters: Vec<(String, String)>,
    /// One verdict per execution, in the order of [`TaskEval::episodes`](crate::TaskEval).
    pub verdicts: Vec<Verdict>,
}

/// A per-relationship decision rule (METHOD.md 1.4): `mode` with importance threshold
/// `theta_imp` (unused by `Weight` and `None`) on the moving average over `evidence_ticks` of the
/// gated statistic, held on `persistence_ticks` consecutive steps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rule {
    /// Gate, weight or no gate.
    pub mode: GateMode,
    /// Importance threshold of the gate.
    pub theta_imp: f32,
    /// Consecutive steps the rule must hold before the relationship fires (1: instantaneous).
    pub persistence_ticks: u16,
    /// Time constant of the moving average of the gated statistic (1: each step on its own).
    pub evidence_ticks: u16,
    /// The detector's `detection.monotone_progress` (the recorded scores were computed at the
    /// episode's running maximum of progress); reported, not applied: the scores are given.
    pub monotone_progress: bool,
    /// Whether the rule also alarms on a progress regression (`detection.progress_regression`;
    /// its threshold is calibrated with the relationship thresholds).
    pub progress_regression: bool,
    /// Each relationship on its own, or their shares of the thresholds summed
    /// (`detection.combine`; the sum needs detector-level calibration).
    pub combine: Combine,
}

impl Rule {
    /// The rule the task's detector runs (the spec's gate mode and `theta_imp`).
    pub fn detector(task: &TaskTable) -> Rule {
        Rule {
            mode: task.detection.gate_mode,
            theta_imp: task.detection.theta_imp,
            persistence_ticks: task.detection.persistence_ticks,
            evidence_ticks: task.detection.evidence_ticks,
            monotone_progress: task.detection.monotone_progress,
            progress_regression: task.detection.progress_regression,
            combine: task.detection.combine,
        }
    }

    /// The rule as `calibration` can calibrate it: the per-relationship rule gives no shared
    /// `theta` to sum against, so under it the relationships are taken each on its own.
    pub fn under(self, calibration: CalibrationRule) -> Rule {
        match calibration {
            CalibrationRule::Relationship => Rule {
                combine: Combine::Max,
                ..self
            },
            CalibrationRule::Detector => self,
        }
    }

    /// The temporal part of the rule, as calibration takes it.
    pub fn temporal(&self) -> Temporal {
        Temporal {
            persistence_ticks: self.persistence_ticks,
            evidence_ticks: self.evidence_ticks,
            progress_regression: self.progress_regression,
            combine: self.combine,
        }
    }

    /// One observed relationship's step with its running `evidence`, as the runtime decides
    /// it: whether its rule held, its ratio and its share of the summed rule.
    pub fn tick(
        &self,
        importance: f32,
        score: f32,
        threshold: f32,
        evidence: &mut Evidence,
    ) -> RuleTick {
        let rule = decision::RelationshipRule {
            mode: self.mode,
            theta_imp: self.theta_imp,
            evidence_ticks: self.evidence_ticks,
        };
        decision::rule_tick(rule, importance, score, threshold, evidence)
    }

    /// `(name, value)` pairs for the report.
    pub fn describe(&self) -> Vec<(String, String)> {
        let mut out = vec![("gate_mode".to_string(), self.mode.as_str().to_string())];
        if self.mode == GateMode::Gate {
            out.push(("theta_imp".to_string(), format!("{}", self.theta_imp)));
        }
        out.push((
            "evidence_ticks".to_string(),
            self.evidence_ticks.to_string(),
        ));
        out.push((
            "persistence_ticks".to_string(),
            self.persistence_ticks.to_string(),
        ));
        if self.combine == Combine::Sum {
            out.push((
                "combine".to_string(),
                "sum: alarm when the relationships' shares of their thresholds add up to more \
                 than 1 (detection.combine)"
                    .to_string(),
            ));
        }
        if self.monotone_progress {
            out.push((
                "progress".to_string(),
                "the episode's running maximum (detection.monotone_progress)".to_string(),
            ));
        }
        if self.progress_regression {
            out.push((
                "progress regression".to_string(),
                if self.combine == Combine::Sum {
                    format!(
                        "the {}-tick average of progress below its peak, over its threshold, \
                         added to the summed shares (detection.progress_regression)",
                        self.evidence_ticks
                    )
                } else {
                    format!(
                        "alarm when the {}-tick average of progress falls below its peak by \
                         more than its threshold (detection.progress_regression)",
                        self.evidence_ticks
                    )
                },
            ));
        }
        out
    }
}

/// The episode verdict of `rule` with `thresholds` on recorded `steps`, with the detector's
/// semantics: an unobserved relationship cannot fire, restarts its streak and decays its
/// average, a relationship
/// fires once the rule held on `persistence_ticks` consecutive steps, a step's alarm goes to
/// the fired relationship with the highest ratio (lowest index on a tie) and the first alarm
/// latches. With `rule.combine = Sum` the step's shares are summed instead
/// (`decision::fire_summed`, one streak for the detector). With `progress_threshold` (the
/// detector's `progress_regression`) a step whose
/// averaged progress fell further below the episode's peak also fires, on the most important
/// observed relationship (under the sum, the drop over the threshold is one more share), as
/// the runtime decides it.
pub fn latch(
    rule: Rule,
    thresholds: &[f32],
    progress_threshold: Option<f32>,
    steps: &[StepRecord],
) -> Verdict {
    let mut relationships = vec![RelationshipReport::default(); thresholds.len()];
    let mut streaks = vec![Streak::default(); thresholds.len()];
    let mut evidence = vec![Evidence::default(); thresholds.len()];
    let mut regression = ProgressRegression::default();
    let mut latch = Latch::default();
    let mut shares = vec![0.0_f32; thresholds.len()];
    let mut summed_streak = Streak::default();
    for (t, step) in steps.iter().enumerate() {
        shares.fill(0.0);
        for (k, rel) in relationships.iter_mut().enumerate() {
            *rel = RelationshipReport {
                observed: step.observed[k],
                score: step.score[k],
                threshold: thresholds[k],
                importance: step.importance[k],
                ..RelationshipReport::default()
            };
            let mut held = false;
            if rel.observed {
                let tick = rule.tick(rel.importance, rel.score, rel.threshold, &mut evidence[k]);
                (held, rel.ratio, shares[k]) = (tick.held, tick.ratio, tick.share);
            } else {
                evidence[k].update(0.0, rule.evidence_ticks);
            }
            rel.fired = streaks[k].update(held, rule.persistence_ticks);
        }
        let regression = progress_threshold.map(|threshold| {
            (
                regression.update(step.own_progress(), rule.evidence_ticks),
                threshold,
            )
        });
        decision::fire_detector(
            &mut relationships,
            &shares,
            rule.combine,
            regression,
            &mut summed_streak,
            rule.persistence_ticks,
        );
        let fired = decision::attribute(&relationships);
        if latch
            .update(t as u64, t as u64 + 1, fired, &relationships)
            .is_some()
        {
            break;
        }
    }
    Verdict::from_alarm(
        latch
            .alarm()
            .map(|a| (a.tick as usize, usize::from(a.relationship))),
    )
}

/// The detector's own latched alarm in a replay (the last step's latch).
pub fn detector_verdict(steps: &[StepRecord]) -> Verdict {
    Verdict::from_alarm(
        steps
            .last()
            .and_then(|s| s.alarm)
            .map(|(tick, k)| (tick as usize, usize::from(k))),
    )
}

/// Per-relationship thresholds of `rule` under `calibration` from the calibration episodes'
/// held-out records `traces` at `alpha` (`rafail_train::conformal::calibrate`). The detector
/// rule needs `scales`; the relationship rule ignores them.
pub fn calibrate(
    calibration: CalibrationRule,
    rule: Rule,
    traces: &[Vec<StepRecord>],
    scales: Option<Scales<'_>>,
    alpha: f32,
) -> Result<Calibrated, String> {
    let scales = match (calibration, scales) {
        (_, Some(s)) => s,
        (CalibrationRule::Relationship, None) => Scales::NONE,
        (CalibrationRule::Detector, None) => {
            return Err(
                "detector-level calibration needs the scales c_k of the models that \
                        scored the calibration episodes (the training report's `scales` and \
                        `fold_scales`)"
                    .to_string(),
            );
        }
    };
    let setting = Setting {
        rule: calibration,
        mode: rule.mode,
        theta_imp: rule.theta_imp,
        temporal: rule.temporal(),
        alpha,
    };
    conformal::calibrate(setting, traces, scales)
}

/// `(name, value)` pairs for the report of thresholds calibrated under `rule` at `alpha`.
pub fn describe_calibration(
    c: &Calibrated,
    rule: CalibrationRule,
    alpha: f32,
) -> Vec<(String, String)> {
    let mut out = vec![
        ("calibration rule".to_string(), rule.as_str().to_string()),
        ("thresholds".to_string(), float_list(&c.thresholds)),
        (
            "alpha".to_string(),
            format!("{alpha} target, {} achieved", c.achieved_alpha),
        ),
    ];
    if let Some(theta) = c.detector_threshold {
        out.push((
            "theta (detector level, on e_k / c_k)".to_string(),
            format!("{theta:.4e}"),
        ));
    }
    if c.clamped {
        out.push((
            "clamped (too few episodes for alpha)".to_string(),
            format!(
                "rank {} exceeds the episodes: the largest statistic",
                c.rank
            ),
        ));
    }
    let fallback: Vec<usize> = c
        .ungated_fallback
        .iter()
        .enumerate()
        .filter(|(_, f)| **f)
        .map(|(k, _)| k)
        .collect();
    if !fallback.is_empty() {
        out.push((
            "ungated fallback (never gated in)".to_string(),
            format!("relationships {fallback:?}"),
        ));
    }
    out
}

/// A float list for the report, `[1.234e-3, ...]`.
pub fn float_list(values: &[f32]) -> String {
    let items: Vec<String> = values.iter().map(|v| format!("{v:.4e}")).collect();
    format!("[{}]", items.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(observed: &[bool], score: &[f32], importance: &[f32]) -> StepRecord {
        StepRecord {
            tick_progress: None,
            progress: 0.0,
            observed: observed.to_vec(),
            score: score.to_vec(),
            importance: importance.to_vec(),
            fired: vec![false; score.len()],
            alarm: None,
        }
    }

    const GATE: Rule = Rule {
        mode: GateMode::Gate,
        theta_imp: 0.5,
        persistence_ticks: 1,
        evidence_ticks: 1,
        monotone_progress: false,
        progress_regression: false,
        combine: Combine::Max,
    };

    #[test]
    fn summed_latch_fires_on_shares_that_add_up_and_names_the_largest() {
        let th = [1.0, 2.0, 1.0];
        let steps = vec![
            // Shares 0.6 + 0.5 = 1.1, but the gate closes relationship 1: 0.6, no alarm.
            step(&[true, true, true], &[0.6, 1.0, 0.0], &[0.9, 0.2, 0.9]),
            // Unobserved relationship 2 adds nothing, whatever its stored score.
            step(&[true, false, false], &[0.6, 0.0, 9.0], &[0.9, 0.9, 0.9]),
            // 0.6 + 0.7 = 1.3 > 1: attributed to relationship 1 (the larger share).
            step(&[true, true, true], &[0.6, 1.4, 0.0], &[0.9, 0.9, 0.9]),
        ];
        let sum = Rule {
            combine: Combine::Sum,
            ..GATE
        };
        assert_eq!(
            latch(sum, &th, None, &steps),
            Verdict::from_alarm(Some((2, 1)))
        );
        // Each on its own, no relationship is over its threshold.
        assert_eq!(latch(GATE, &th, None, &steps), Verdict::default());
        // The per-relationship calibration has nothing to sum against.
        assert_eq!(sum.under(CalibrationRule::Relationship), GATE);
        assert_eq!(sum.under(CalibrationRule::Detector), sum);
    }

    /// A progress regression fires on the most important observed relationship, as the
    /// runtime's; without its threshold the same steps never alarm.
    #[test]
    fn latch_fires_a_progress_regression_on_the_most_important_relationship() {
        let th = [10.0, 10.0];
        let steps: Vec<StepRecord> = [0.3, 0.7, 0.6, 0.35]
            .iter()
            .map(|&p| StepRecord {
                progress: p,
                ..step(&[true, true], &[1.0, 1.0], &[0.6, 0.8])
            })
            .collect();
        let v = latch(GATE, &th, Some(0.3), &steps);
        assert_eq!(
            v,
            Verdict::from_alarm(Some((3, 1))),
            "drop 0.35 > 0.3 at step 3"
        );
        assert_eq!(latch(GATE, &th, None, &steps), Verdict::default());
        assert_eq!(latch(GATE, &th, Some(0.4), &steps), Verdict::default());
    }

    #[test]
    fn latch_keeps_the_first_step_and_the_highest_ratio() {
        let th = [1.0, 2.0];
        let steps = vec![
            // Over threshold but not important: no alarm.
            step(&[true, true], &[3.0, 0.0], &[0.4, 0.9]),
            // Unobserved relationships never fire, whatever the stored score.
            step(&[false, true], &[9.0, 1.0], &[0.9, 0.9]),
            // Both fire; ratios 1.5 and 2.0: relationship 1.
            step(&[true, true], &[1.5, 4.0], &[0.9, 0.9]),
            // Later firing of relationship 0 does not replace the latched alarm.
            step(&[true, true], &[9.0, 0.0], &[0.9, 0.9]),
        ];
        let v = latch(GATE, &th, None, &steps);
        assert_eq!(
            v,
            Verdict {
                predicted_failure: true,
                first_alarm_step: Some(2),
                firing_relationship: Some(1)
            }
        );
        // Equal ratios go to the lower index.
        let tie = vec![step(&[true, true], &[2.0, 4.0], &[0.9, 0.9])];
        assert_eq!(latch(GATE, &th, None, &tie).firing_relationship, Some(0));
        // Weight: 0.4 * 3.0 = 1.2 > 1.0 fires at step 0.
        let weight = Rule {
            mode: GateMode::Weight,
            ..GATE
        };
        assert_eq!(latch(weight, &th, None, &steps).first_alarm_step, Some(0));
        // theta_imp = 0: importance 0.4 passes.
        let open = Rule {
            theta_imp: 0.0,
            ..GATE
        };
        assert_eq!(
            latch(open, &th, None, &steps),
            Verdict::from_alarm(Some((0, 0)))
        );
        assert_eq!(latch(GATE, &th, None, &steps[..2]), Verdict::default());
    }

    #[test]
    fn persistence_needs_consecutive_firing_steps() {
        let th = [1.0, 1.0];
        let steps = vec![
            step(&[true, true], &[2.0, 2.0], &[0.9, 0.9]),
            // Relationship 1 unobserved: its streak restarts.
            step(&[true, false], &[2.0, 2.0], &[0.9, 0.9]),
            step(&[true, true], &[0.5, 2.0], &[0.9, 0.9]),
            step(&[true, true], &[2.0, 2.0], &[0.9, 0.9]),
            step(&[true, true], &[2.0, 3.0], &[0.9, 0.9]),
        ];
        let rule = |persistence_ticks| Rule {
            persistence_ticks,
            ..GATE
        };
        assert_eq!(
            latch(rule(1), &th, None, &steps),
            Verdict::from_alarm(Some((0, 0)))
        );
        assert_eq!(
            latch(rule(2), &th, None, &steps),
            Verdict::from_alarm(Some((1, 0)))
        );
        // Relationship 0 breaks at step 2; relationship 1 holds on steps 2-4.
        assert_eq!(
            latch(rule(3), &th, None, &steps),
            Verdict::from_alarm(Some((4, 1)))
        );
        assert_eq!(latch(rule(4), &th, None, &steps), Verdict::default());
        // The calibration statistic agrees: relationship 1's best 3-window minimum is 2.0.
        let stat =
            |k| conformal::episode_statistics(GateMode::Gate, 0.5, rule(3).temporal(), &steps, k).0;
        assert_eq!((stat(0), stat(1)), (0.5, 2.0));
    }

    #[test]
    fn calibrate_is_trainings_rule_for_either_calibration() {
        // Relationship 0 gated maxima 0.1..0.4; relationship 1 never important.
        let demos: Vec<Vec<StepRecord>> = (1..=4)
            .map(|i| {
                let s = i as f32 / 10.0;
                vec![
                    step(&[true, true], &[s, 5.0 * s], &[0.9, 0.1]),
                    step(&[true, false], &[s / 2.0, 100.0], &[0.9, 0.9]),
                ]
            })
            .collect();
        // n = 4, alpha = 0.4: rank ceil(5 * 0.6) = 3; relationship 1 falls back to its raw
        // maxima (the unobserved step's 100.0 is not a calibration score).
        let c = calibrate(CalibrationRule::Relationship, GATE, &demos, None, 0.4).unwrap();
        assert_eq!(c.thresholds, vec![0.3, 1.5]);
        assert_eq!(c.ungated_fallback, vec![false, true]);
        let (folds, deployed) = (vec![vec![1.0, 1.0]; 4], [2.0, 4.0]);
        let scales = Scales {
            folds: &folds,
            deployed: &deployed,
        };
        let setting = Setting {
            rule: CalibrationRule::Detector,
            mode: GATE.mode,
            theta_imp: GATE.theta_imp,
            temporal: GATE.temporal(),
            alpha: 0.4,
        };
        let direct = conformal::calibrate(setting, &demos, scales).unwrap();
        let c = calibrate(CalibrationRule::Detector, GATE, &demos, Some(scales), 0.4).unwrap();
        assert_eq!(c, direct);
        // theta = the 3rd of S = (0.1, 0.2, 0.3, 0.4), deployed as theta * c_k.
        assert_eq!(c.detector_threshold, Some(0.3));
        assert_eq!(c.thresholds, vec![0.6, 1.2]);
        let described = describe_calibration(&c, CalibrationRule::Detector, 0.4);
        assert!(described.contains(&("calibration rule".to_string(), "detector".to_string())));
        let err = calibrate(CalibrationRule::Detector, GATE, &demos, None, 0.4).unwrap_err();
        assert!(err.contains("scales"), "{err}");
    }
}
