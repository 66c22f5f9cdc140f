//! How far the importance and progress the detector used are from the store's ground-truth
//! labels, per group of episodes: the fresh demonstrations (the distribution the estimator was
//! trained on) and the rollouts per rollout mode (shifted placements, distractors, failures).
//! A relationship the estimator gates out while the truth says it matters cannot fire, so the
//! share of such steps is counted apart from the plain agreement.
//!
//! Stores without labels (closed-loop policy rollouts, where nothing scripted decides the
//! phase) add nothing.

use rafail_train::replay::StepRecord;
use serde::{Deserialize, Serialize};

/// One relationship's comparison over a group's labelled steps.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RelationshipTally {
    /// Steps where the used importance and the truth are on the same side of `theta_imp`.
    pub agree: usize,
    /// Steps where the truth is above `theta_imp` (the relationship matters).
    pub important: usize,
    /// Of those, steps where the used importance is not (gated out although it matters).
    pub gated_out: usize,
    /// Steps where the used importance is above `theta_imp` and the truth is not.
    pub spurious: usize,
    /// Sum over the steps of `|used - truth|`.
    pub abs_error: f64,
}

/// The comparison over one group of episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LabelTally {
    /// What the episodes are (`fresh demonstrations`, `rollouts: <mode>`, `rollouts: all`).
    pub group: String,
    /// Episodes with labels added.
    pub episodes: usize,
    /// Labelled steps added.
    pub steps: usize,
    /// Sum over the steps of `|used progress - true progress|`.
    pub progress_abs_error: f64,
    /// Per relationship, spec order.
    pub relationships: Vec<RelationshipTally>,
}

impl LabelTally {
    /// An empty tally of `relationships` relationships.
    pub fn new(group: impl Into<String>, relationships: usize) -> Self {
        LabelTally {
            group: group.into(),
            episodes: 0,
            steps: 0,
            progress_abs_error: 0.0,
            relationships: vec![RelationshipTally::default(); relationships],
        }
    }

    /// Adds one episode: its replay `steps` against its true `progress` per frame and
    /// `importance` per frame and relationship, with the detector's `theta_imp`. Steps beyond
    /// the labels are not counted.
    pub fn add(&mut self, steps: &[StepRecord], progress: &[f32], importance: &[f32], theta: f32) {
        let r = self.relationships.len();
        let frames = steps
            .len()
            .min(progress.len())
            .min(importance.len() / r.max(1));
        if frames == 0 {
            return;
        }
        self.episodes += 1;
        self.steps += frames;
        for (f, step) in steps.iter().take(frames).enumerate() {
            self.progress_abs_error += f64::from((step.progress - progress[f]).abs());
            for (k, tally) in self.relationships.iter_mut().enumerate() {
                let used = step.importance.get(k).copied().unwrap_or(0.0);
                let truth = importance[f * r + k];
                let (used_open, true_open) = (used > theta, truth > theta);
                tally.agree += usize::from(used_open == true_open);
                tally.important += usize::from(true_open);
                tally.gated_out += usize::from(true_open && !used_open);
                tally.spurious += usize::from(used_open && !true_open);
                tally.abs_error += f64::from((used - truth).abs());
            }
        }
    }

    /// Adds another tally of the same relationships.
    pub fn merge(&mut self, other: &LabelTally) {
        self.episodes += other.episodes;
        self.steps += other.steps;
        self.progress_abs_error += other.progress_abs_error;
        for (a, b) in self.relationships.iter_mut().zip(&other.relationships) {
            a.agree += b.agree;
            a.important += b.important;
            a.gated_out += b.gated_out;
            a.spurious += b.spurious;
            a.abs_error += b.abs_error;
        }
    }

    /// Mean absolute progress error (NaN without steps).
    pub fn progress_mae(&self) -> f64 {
        mean(self.progress_abs_error, self.steps)
    }

    /// Relationship `k`'s share of steps on the truth's side of `theta_imp` (NaN without steps).
    pub fn agreement(&self, k: usize) -> f64 {
        crate::metrics::ratio(self.relationships[k].agree, self.steps)
    }

    /// Relationship `k`'s mean absolute importance error (NaN without steps).
    pub fn importance_mae(&self, k: usize) -> f64 {
        mean(self.relationships[k].abs_error, self.steps)
    }

    /// Relationship `k`'s share of the steps where it matters that the gate closed (NaN when
    /// it never matters).
    pub fn gated_out_rate(&self, k: usize) -> f64 {
        let t = &self.relationships[k];
        crate::metrics::ratio(t.gated_out, t.important)
    }
}

/// `sum / n`, NaN when `n` is 0.
fn mean(sum: f64, n: usize) -> f64 {
    if n == 0 { f64::NAN } else { sum / n as f64 }
}

/// The rollouts' tallies as groups: one per rollout mode (by name; `unknown` for a store without
/// modes), then `rollouts: all`; empty when no rollout had labels.
pub fn rollout_groups(per_episode: Vec<(Option<String>, LabelTally)>, r: usize) -> Vec<LabelTally> {
    let mut modes: std::collections::BTreeMap<String, LabelTally> = Default::default();
    let mut all = LabelTally::new("rollouts: all", r);
    for (mode, tally) in per_episode {
        let name = format!("rollouts: {}", mode.as_deref().unwrap_or("unknown"));
        modes
            .entry(name.clone())
            .or_insert_with(|| LabelTally::new(name, r))
            .merge(&tally);
        all.merge(&tally);
    }
    if all.episodes == 0 {
        return Vec::new();
    }
    let mut out: Vec<LabelTally> = modes.into_values().filter(|t| t.episodes > 0).collect();
    out.push(all);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(progress: f32, importance: &[f32]) -> StepRecord {
        StepRecord {
            tick_progress: None,
            progress,
            observed: vec![true; importance.len()],
            score: vec![0.0; importance.len()],
            importance: importance.to_vec(),
            fired: vec![false; importance.len()],
            alarm: None,
        }
    }

    #[test]
    fn agreement_gated_out_and_errors_count_each_side_of_theta() {
        // Two relationships, three steps; theta 0.5.
        let steps = [
            step(0.1, &[0.9, 0.2]),
            step(0.5, &[0.4, 0.6]),
            step(0.9, &[0.8, 0.1]),
        ];
        let progress = [0.0, 0.5, 1.0];
        let truth = [1.0, 0.0, 1.0, 0.0, 1.0, 0.0];
        let mut t = LabelTally::new("g", 2);
        t.add(&steps, &progress, &truth, 0.5);
        assert_eq!((t.episodes, t.steps), (1, 3));
        assert!((t.progress_mae() - 0.2 / 3.0).abs() < 1e-6);
        // Relationship 0 matters on every step; step 1 gated it out.
        assert_eq!(
            t.relationships[0],
            RelationshipTally {
                agree: 2,
                important: 3,
                gated_out: 1,
                spurious: 0,
                abs_error: t.relationships[0].abs_error,
            }
        );
        assert!((t.gated_out_rate(0) - 1.0 / 3.0).abs() < 1e-12);
        assert!((t.importance_mae(0) - (0.1 + 0.6 + 0.2) / 3.0).abs() < 1e-6);
        // Relationship 1 never matters; step 1 opened it.
        assert_eq!(t.relationships[1].spurious, 1);
        assert!(t.gated_out_rate(1).is_nan());
        assert!((t.agreement(1) - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn the_truth_itself_agrees_everywhere_and_missing_labels_add_nothing() {
        let truth = [0.0, 1.0, 1.0, 0.5];
        let steps = [step(0.2, &truth[..2]), step(0.4, &truth[2..])];
        let mut t = LabelTally::new("g", 2);
        t.add(&steps, &[0.2, 0.4], &truth, 0.5);
        assert_eq!(t.agreement(0), 1.0);
        assert_eq!(t.agreement(1), 1.0);
        assert_eq!(t.progress_mae(), 0.0);
        t.add(&steps, &[], &[], 0.5);
        assert_eq!((t.episodes, t.steps), (1, 2));
    }

    #[test]
    fn rollout_groups_are_per_mode_then_all() {
        let steps = [step(0.0, &[1.0])];
        let mut one = LabelTally::new("", 1);
        one.add(&steps, &[0.0], &[1.0], 0.5);
        let groups = rollout_groups(
            vec![
                (Some("shifted".into()), one.clone()),
                (None, one.clone()),
                (Some("shifted".into()), one.clone()),
            ],
            1,
        );
        let names: Vec<_> = groups
            .iter()
            .map(|g| (g.group.as_str(), g.episodes))
            .collect();
        assert_eq!(
            names,
            [
                ("rollouts: shifted", 2),
                ("rollouts: unknown", 1),
                ("rollouts: all", 3)
            ]
        );
        assert!(rollout_groups(vec![(None, LabelTally::new("", 1))], 1).is_empty());
    }
}
