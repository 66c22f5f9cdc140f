//! The paper's metrics (METHOD.md section 4) as pure functions of per-execution outcomes:
//! confusion counts, TPR, FPR, balanced accuracy, detection delay and attribution agreement,
//! per task and pooled over tasks ("Overall"). Undefined values are NaN.
//!
//! Conventions: a failed execution is a positive (P), a successful one a negative (N); an
//! execution the method alarms on is predicted failed. The delay of a true positive is
//! `(first alarm step - annotated failure step) / max successful length` of its own task, so
//! pooling keeps each task's normalisation; negative means the alarm came early.

use serde::Serialize;

use crate::evaluate::TaskEval;

/// What one method said about one execution, with the execution's ground truth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Outcome<'a> {
    /// The execution succeeded (ground truth).
    pub success: bool,
    /// The method alarmed.
    pub predicted_failure: bool,
    /// Step of the method's first alarm.
    pub first_alarm_step: Option<usize>,
    /// Annotated failure step.
    pub failure_step: Option<usize>,
    /// Relationship the method attributed its alarm to (`None` for methods without one).
    pub firing_relationship: Option<&'a str>,
    /// Annotated failing relationship.
    pub annotated_relationship: Option<&'a str>,
    /// Longest successful execution of the execution's task, in steps (0: unknown).
    pub max_success_len: usize,
}

/// Confusion counts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Confusion {
    /// Failed executions with an alarm.
    pub tp: usize,
    /// Successful executions with an alarm.
    pub fp: usize,
    /// Successful executions without an alarm.
    pub tn: usize,
    /// Failed executions without an alarm.
    pub fn_: usize,
}

impl Confusion {
    /// Counts `(success, predicted_failure)` pairs.
    pub fn count(pairs: impl IntoIterator<Item = (bool, bool)>) -> Confusion {
        let mut c = Confusion::default();
        for (success, predicted_failure) in pairs {
            match (success, predicted_failure) {
                (false, true) => c.tp += 1,
                (false, false) => c.fn_ += 1,
                (true, true) => c.fp += 1,
                (true, false) => c.tn += 1,
            }
        }
        c
    }

    /// P, failed executions.
    pub fn positives(&self) -> usize {
        self.tp + self.fn_
    }

    /// N, successful executions.
    pub fn negatives(&self) -> usize {
        self.fp + self.tn
    }

    /// TP / P (NaN when P = 0).
    pub fn tpr(&self) -> f64 {
        ratio(self.tp, self.positives())
    }

    /// FP / N (NaN when N = 0).
    pub fn fpr(&self) -> f64 {
        ratio(self.fp, self.negatives())
    }

    /// (TPR + 1 - FPR) / 2 (NaN when P = 0 or N = 0).
    pub fn balanced_accuracy(&self) -> f64 {
        balanced_accuracy(self.tpr(), self.fpr())
    }
}

/// `num / den`, NaN when `den` is 0.
pub fn ratio(num: usize, den: usize) -> f64 {
    if den == 0 {
        f64::NAN
    } else {
        num as f64 / den as f64
    }
}

/// (TPR + 1 - FPR) / 2; NaN in, NaN out.
pub fn balanced_accuracy(tpr: f64, fpr: f64) -> f64 {
    (tpr + 1.0 - fpr) / 2.0
}

/// Normalised detection delay; `None` without an alarm, a failure step or a normaliser.
pub fn delay(
    first_alarm_step: Option<usize>,
    failure_step: Option<usize>,
    max_len: usize,
) -> Option<f64> {
    match (first_alarm_step, failure_step) {
        (Some(alarm), Some(failure)) if max_len > 0 => {
            Some((alarm as f64 - failure as f64) / max_len as f64)
        }
        _ => None,
    }
}

/// Everything section 4 reports for one method over a set of executions.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Metrics {
    /// Confusion counts.
    pub confusion: Confusion,
    /// TPR (NaN when P = 0).
    pub tpr: f64,
    /// FPR (NaN when N = 0).
    pub fpr: f64,
    /// Balanced accuracy.
    pub balanced_accuracy: f64,
    /// Delay of every true positive that has an annotated failure step.
    pub delays: Vec<f64>,
    /// Mean of `delays` (NaN when empty).
    pub mean_delay: f64,
    /// True positives with an annotated and an attributed relationship.
    pub attributed: usize,
    /// Those whose attributed relationship is the annotated one.
    pub attribution_agreed: usize,
    /// `attribution_agreed / attributed` (NaN when 0).
    pub attribution_agreement: f64,
}

/// The metrics of `outcomes`.
pub fn metrics<'a>(outcomes: impl IntoIterator<Item = Outcome<'a>>) -> Metrics {
    let mut confusion = Confusion::default();
    let mut delays = Vec::new();
    let (mut attributed, mut agreed) = (0, 0);
    for o in outcomes {
        confusion = add(
            confusion,
            Confusion::count([(o.success, o.predicted_failure)]),
        );
        if o.success || !o.predicted_failure {
            continue;
        }
        if let Some(d) = delay(o.first_alarm_step, o.failure_step, o.max_success_len) {
            delays.push(d);
        }
        if let (Some(fired), Some(annotated)) = (o.firing_relationship, o.annotated_relationship) {
            attributed += 1;
            agreed += usize::from(fired == annotated);
        }
    }
    let mean_delay = if delays.is_empty() {
        f64::NAN
    } else {
        delays.iter().sum::<f64>() / delays.len() as f64
    };
    Metrics {
        confusion,
        tpr: confusion.tpr(),
        fpr: confusion.fpr(),
        balanced_accuracy: confusion.balanced_accuracy(),
        delays,
        mean_delay,
        attributed,
        attribution_agreed: agreed,
        attribution_agreement: ratio(agreed, attributed),
    }
}

fn add(a: Confusion, b: Confusion) -> Confusion {
    Confusion {
        tp: a.tp + b.tp,
        fp: a.fp + b.fp,
        tn: a.tn + b.tn,
        fn_: a.fn_ + b.fn_,
    }
}

/// The outcomes of method `method` (an index into `eval.methods`) on `eval`'s executions.
pub fn outcomes(eval: &TaskEval, method: usize) -> Vec<Outcome<'_>> {
    let m = &eval.methods[method];
    eval.episodes
        .iter()
        .zip(&m.verdicts)
        .map(|(truth, verdict)| Outcome {
            success: truth.success,
            predicted_failure: verdict.predicted_failure,
            first_alarm_step: verdict.first_alarm_step,
            failure_step: truth.failure_step,
            firing_relationship: verdict
                .firing_relationship
                .and_then(|k| eval.relationships.get(k))
                .map(String::as_str),
            annotated_relationship: truth.failure_relationship.as_deref(),
            max_success_len: eval.max_success_len,
        })
        .collect()
}

/// Per method of `eval`, in its order: `(method name, metrics)`.
pub fn task_metrics(eval: &TaskEval) -> Vec<(String, Metrics)> {
    (0..eval.methods.len())
        .map(|m| (eval.methods[m].name.clone(), metrics(outcomes(eval, m))))
        .collect()
}

/// The method names over `evals` in order of first appearance.
pub fn method_names(evals: &[TaskEval]) -> Vec<String> {
    let mut names: Vec<String> = Vec::new();
    for eval in evals {
        for m in &eval.methods {
            if !names.contains(&m.name) {
                names.push(m.name.clone());
            }
        }
    }
    names
}

/// "Overall": per method present in every task of `evals`, the metrics of the pooled
/// executions (each task's delays keep their own normalisation). Methods missing from some task
/// have no pooled row.
pub fn overall(evals: &[TaskEval]) -> Vec<(String, Metrics)> {
    let mut out = Vec::new();
    for name in method_names(evals) {
        let mut pooled = Vec::new();
        let mut everywhere = true;
        for eval in evals {
            match eval.methods.iter().position(|m| m.name == name) {
                Some(m) => pooled.extend(outcomes(eval, m)),
                None => everywhere = false,
            }
        }
        if everywhere {
            out.push((name, metrics(pooled)));
        }
    }
    out
}

/// The highest balanced accuracy among `rows` (NaN rows ignored; NaN when none has one): the
/// value the tables mark as best.
pub fn best_balanced_accuracy(rows: &[(String, Metrics)]) -> f64 {
    rows.iter()
        .map(|(_, m)| m.balanced_accuracy)
        .filter(|v| !v.is_nan())
        .fold(f64::NAN, f64::max)
}

/// A metric for people: "n/a" when undefined.
pub fn show(value: f64, decimals: usize) -> String {
    if value.is_nan() {
        "n/a".to_string()
    } else {
        format!("{value:.decimals$}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcome(success: bool, predicted_failure: bool) -> Outcome<'static> {
        Outcome {
            success,
            predicted_failure,
            first_alarm_step: predicted_failure.then_some(10),
            failure_step: None,
            firing_relationship: None,
            annotated_relationship: None,
            max_success_len: 100,
        }
    }

    #[test]
    fn counts_and_rates_by_hand() {
        // 5 failed (3 caught), 4 successful (1 false alarm).
        let mut xs = vec![outcome(false, true); 3];
        xs.extend(vec![outcome(false, false); 2]);
        xs.push(outcome(true, true));
        xs.extend(vec![outcome(true, false); 3]);
        let m = metrics(xs);
        assert_eq!(
            m.confusion,
            Confusion {
                tp: 3,
                fp: 1,
                tn: 3,
                fn_: 2
            }
        );
        assert_eq!(m.tpr, 0.6);
        assert_eq!(m.fpr, 0.25);
        // (0.6 + 1 - 0.25) / 2 = 0.675
        assert!((m.balanced_accuracy - 0.675).abs() < 1e-12);
    }

    #[test]
    fn undefined_rates_are_nan_and_shown_as_na() {
        // Only failed executions: FPR and balanced accuracy undefined.
        let m = metrics(vec![outcome(false, true), outcome(false, false)]);
        assert_eq!(m.tpr, 0.5);
        assert!(m.fpr.is_nan() && m.balanced_accuracy.is_nan());
        // Only successful ones: TPR undefined, FPR = 1/3.
        let m = metrics(vec![
            outcome(true, true),
            outcome(true, false),
            outcome(true, false),
        ]);
        assert!(m.tpr.is_nan() && m.balanced_accuracy.is_nan());
        assert!((m.fpr - 1.0 / 3.0).abs() < 1e-12);
        assert!(m.mean_delay.is_nan() && m.attribution_agreement.is_nan());
        let empty = metrics(Vec::new());
        assert_eq!(empty.confusion, Confusion::default());
        assert!(empty.tpr.is_nan() && empty.fpr.is_nan());
        assert_eq!(show(f64::NAN, 1), "n/a");
        assert_eq!(show(0.675, 3), "0.675");
    }

    #[test]
    fn delay_and_attribution_over_true_positives_only() {
        let tp = |alarm, failure, fired, annotated| Outcome {
            success: false,
            predicted_failure: true,
            first_alarm_step: Some(alarm),
            failure_step: failure,
            firing_relationship: fired,
            annotated_relationship: annotated,
            max_success_len: 50,
        };
        let xs = vec![
            tp(30, Some(20), Some("a-b"), Some("a-b")), // +10/50 = 0.2, agrees
            tp(10, Some(20), Some("a-c"), Some("a-b")), // -10/50 = -0.2, disagrees
            tp(40, None, Some("a-b"), None),            // no annotation: neither counted
            tp(25, Some(20), None, Some("a-b")),        // +0.1, no attribution (baseline)
            // A false positive with a "delay" and an agreeing relationship counts for neither.
            Outcome {
                success: true,
                ..tp(5, Some(1), Some("a-b"), Some("a-b"))
            },
        ];
        let m = metrics(xs);
        assert_eq!(m.confusion.tp, 4);
        assert_eq!(m.confusion.fp, 1);
        assert_eq!(m.delays.len(), 3);
        assert!((m.mean_delay - (0.2 - 0.2 + 0.1) / 3.0).abs() < 1e-12);
        assert_eq!((m.attributed, m.attribution_agreed), (2, 1));
        assert_eq!(m.attribution_agreement, 0.5);
    }

    #[test]
    fn overall_pools_executions_but_keeps_each_tasks_delay_normaliser() {
        let evals = crate::evaluate::synthetic::two_tasks();
        let a = task_metrics(&evals[0]);
        assert_eq!(
            a[0].1.confusion,
            Confusion {
                tp: 1,
                fp: 1,
                tn: 0,
                fn_: 1
            }
        );
        assert_eq!(
            a[1].1.confusion,
            Confusion {
                tp: 1,
                fp: 0,
                tn: 1,
                fn_: 1
            }
        );
        let overall = overall(&evals);
        // M2 exists only in task a: no pooled row.
        assert_eq!(overall.len(), 1);
        let (name, m) = &overall[0];
        assert_eq!(name, "M1");
        assert_eq!(
            m.confusion,
            Confusion {
                tp: 2,
                fp: 1,
                tn: 1,
                fn_: 1
            }
        );
        assert!((m.tpr - 2.0 / 3.0).abs() < 1e-12 && m.fpr == 0.5);
        assert!((m.balanced_accuracy - (2.0 / 3.0 + 0.5) / 2.0).abs() < 1e-12);
        // (4 - 2) / 10 in task a and (14 - 10) / 20 in task b: both 0.2 (a pooled normaliser of
        // 20 would give 0.15).
        assert_eq!(m.delays, vec![0.2, 0.2]);
        assert!((m.mean_delay - 0.2).abs() < 1e-12);
        // a-b agrees in task a, a-c against a-b in task b.
        assert_eq!((m.attributed, m.attribution_agreed), (2, 1));
    }

    #[test]
    fn delay_needs_an_alarm_a_failure_step_and_a_normaliser() {
        assert_eq!(delay(Some(12), Some(2), 40), Some(0.25));
        assert_eq!(delay(Some(2), Some(12), 40), Some(-0.25));
        assert_eq!(delay(None, Some(2), 40), None);
        assert_eq!(delay(Some(2), None, 40), None);
        assert_eq!(delay(Some(2), Some(1), 0), None);
    }
}
