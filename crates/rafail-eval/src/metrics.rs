//! The paper's metrics (METHOD.md section 4) as pure functions of per-execution outcomes:
//! confusion counts, TPR, FPR, balanced accuracy, detection delay and attribution agreement,
//! per task and pooled over tasks ("Overall"). Undefined values are NaN.
//!
//! Conventions: a failed execution is a positive (P), a successful one a negative (N); an
//! execution the method alarms on is predicted failed. The delay of a true positive is
//! `(first alarm step - annotated failure step) / max successful length` of its own task, so
//! pooling keeps each task's normalisation; negative means the alarm came early.
//!
//! Subsets ([`Subsets`], issue 17): false alarms on successful rollouts by what varied (rollout
//! mode `harmless`: the scene only; any other non-demonstration mode: a perturbation the
//! execution survived; no mode known: `unknown`), and detections per failure mode and per
//! annotated failing relationship. [`clopper_pearson`] gives the exact binomial interval of a
//! rate.

use serde::{Deserialize, Serialize};

use crate::evaluate::{EpisodeTruth, TaskEval};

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
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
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
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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

/// Alarms on a subset of executions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Count {
    /// Executions of the subset the method alarmed on.
    pub alarms: usize,
    /// Executions in the subset.
    pub episodes: usize,
}

impl Count {
    /// `alarms / episodes` (NaN when empty).
    pub fn rate(&self) -> f64 {
        ratio(self.alarms, self.episodes)
    }

    /// `alarms/episodes`, e.g. `3/22`.
    pub fn fraction(&self) -> String {
        format!("{}/{}", self.alarms, self.episodes)
    }

    fn add(&mut self, alarm: bool) {
        self.episodes += 1;
        self.alarms += usize::from(alarm);
    }

    pub(crate) fn merge(&mut self, other: Count) {
        self.episodes += other.episodes;
        self.alarms += other.alarms;
    }
}

/// The rollout mode of a scene-only variation (distractors, mild shifts).
pub const HARMLESS: &str = "harmless";
/// The rollout mode of demonstrations.
pub const DEMO: &str = "demo";
/// The group of executions whose store records no rollout mode (or no failing relationship).
pub const UNKNOWN: &str = "unknown";

/// What a successful execution's rollout mode says about it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SuccessClass {
    /// Mode `harmless`: only the scene varied.
    Harmless,
    /// Any other mode but `demo`: a perturbation (off-centre grasp, fast transport, ...) that
    /// the execution survived.
    Perturbed,
    /// Mode `demo`.
    Demo,
    /// No mode recorded (a store written by another tool).
    Unknown,
}

impl SuccessClass {
    /// The class of rollout mode `mode`.
    pub fn of(mode: Option<&str>) -> SuccessClass {
        match mode {
            None => SuccessClass::Unknown,
            Some(HARMLESS) => SuccessClass::Harmless,
            Some(DEMO) => SuccessClass::Demo,
            Some(_) => SuccessClass::Perturbed,
        }
    }
}

/// A method's alarms on the subsets of a set of executions.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Subsets {
    /// Successful executions of mode `harmless` (FPR on harmless successes).
    pub harmless: Count,
    /// Successful executions of the other non-demonstration modes (FPR on perturbed survivors).
    pub perturbed: Count,
    /// Successful executions of mode `demo`.
    pub demo: Count,
    /// Successful executions without a mode.
    pub unknown: Count,
    /// Failed executions per rollout mode (TPR per failure mode; [`UNKNOWN`] without one), by
    /// name with [`UNKNOWN`] last.
    pub by_mode: Vec<(String, Count)>,
    /// Failed executions per annotated failing relationship (TPR; [`UNKNOWN`] without one),
    /// ordered as `by_mode`.
    pub by_relationship: Vec<(String, Count)>,
}

impl Subsets {
    fn add(&mut self, truth: &EpisodeTruth, alarm: bool) {
        if truth.success {
            match SuccessClass::of(truth.mode.as_deref()) {
                SuccessClass::Harmless => self.harmless.add(alarm),
                SuccessClass::Perturbed => self.perturbed.add(alarm),
                SuccessClass::Demo => self.demo.add(alarm),
                SuccessClass::Unknown => self.unknown.add(alarm),
            }
            return;
        }
        let one = Count {
            alarms: usize::from(alarm),
            episodes: 1,
        };
        let name = |n: Option<&str>| n.unwrap_or(UNKNOWN).to_string();
        merge_group(&mut self.by_mode, name(truth.mode.as_deref()), one);
        merge_group(
            &mut self.by_relationship,
            name(truth.failure_relationship.as_deref()),
            one,
        );
    }

    fn merge(&mut self, other: &Subsets) {
        self.harmless.merge(other.harmless);
        self.perturbed.merge(other.perturbed);
        self.demo.merge(other.demo);
        self.unknown.merge(other.unknown);
        for (name, count) in &other.by_mode {
            merge_group(&mut self.by_mode, name.clone(), *count);
        }
        for (name, count) in &other.by_relationship {
            merge_group(&mut self.by_relationship, name.clone(), *count);
        }
    }
}

/// Adds `group` to `groups`, kept sorted by name with [`UNKNOWN`] last.
fn merge_group(groups: &mut Vec<(String, Count)>, name: String, count: Count) {
    match groups.iter_mut().find(|(n, _)| *n == name) {
        Some((_, c)) => c.merge(count),
        None => {
            groups.push((name, count));
            groups.sort_by(|(a, _), (b, _)| (a == UNKNOWN, a).cmp(&(b == UNKNOWN, b)));
        }
    }
}

/// The subsets of method `method` (an index into `eval.methods`) on `eval`'s executions.
pub fn subsets(eval: &TaskEval, method: usize) -> Subsets {
    let mut out = Subsets::default();
    for (truth, verdict) in eval.episodes.iter().zip(&eval.methods[method].verdicts) {
        out.add(truth, verdict.predicted_failure);
    }
    out
}

/// Per method of `eval`, in its order: `(method name, subsets)`.
pub fn task_subsets(eval: &TaskEval) -> Vec<(String, Subsets)> {
    (0..eval.methods.len())
        .map(|m| (eval.methods[m].name.clone(), subsets(eval, m)))
        .collect()
}

/// "Overall" subsets: per method present in every task (as [`overall`]), the pooled counts.
pub fn overall_subsets(evals: &[TaskEval]) -> Vec<(String, Subsets)> {
    let mut out = Vec::new();
    'names: for name in method_names(evals) {
        let mut pooled = Subsets::default();
        for eval in evals {
            let Some(m) = eval.methods.iter().position(|m| m.name == name) else {
                continue 'names;
            };
            pooled.merge(&subsets(eval, m));
        }
        out.push((name, pooled));
    }
    out
}

/// The exact (Clopper-Pearson) two-sided interval of a binomial rate at `confidence` (0.95 for
/// 95%) for `k` events in `n` trials: the `(1 - confidence) / 2` and `(1 + confidence) / 2`
/// quantiles of Beta(k, n - k + 1) and Beta(k + 1, n - k), 0 and 1 at the ends. `None` when
/// `n = 0`, `k > n` or `confidence` is not in (0, 1).
pub fn clopper_pearson(k: usize, n: usize, confidence: f64) -> Option<(f64, f64)> {
    if n == 0 || k > n || !(confidence > 0.0 && confidence < 1.0) {
        return None;
    }
    let tail = (1.0 - confidence) / 2.0;
    let (k, n) = (k as f64, n as f64);
    let lower = if k == 0.0 {
        0.0
    } else {
        beta_quantile(tail, k, n - k + 1.0)
    };
    let upper = if k == n {
        1.0
    } else {
        beta_quantile(1.0 - tail, k + 1.0, n - k)
    };
    Some((lower, upper))
}

/// The `p`-quantile of Beta(a, b) by bisection on [`regularized_beta`] (monotone in x), to
/// 1e-14.
fn beta_quantile(p: f64, a: f64, b: f64) -> f64 {
    let (mut lo, mut hi) = (0.0_f64, 1.0_f64);
    while hi - lo > 1e-14 {
        let mid = 0.5 * (lo + hi);
        if regularized_beta(mid, a, b) < p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// The regularized incomplete beta function `I_x(a, b)` (a, b > 0): the continued fraction
/// evaluated by the modified Lentz method on the side where it converges fast, the symmetry
/// `I_x(a, b) = 1 - I_{1-x}(b, a)` on the other (Numerical Recipes 6.4).
pub fn regularized_beta(x: f64, a: f64, b: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let front =
        (ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln()).exp();
    if x < (a + 1.0) / (a + b + 2.0) {
        front * beta_fraction(x, a, b) / a
    } else {
        1.0 - front * beta_fraction(1.0 - x, b, a) / b
    }
}

/// The continued fraction of the incomplete beta function (modified Lentz, relative 1e-15).
fn beta_fraction(x: f64, a: f64, b: f64) -> f64 {
    const TINY: f64 = 1e-300;
    let (qab, qap, qam) = (a + b, a + 1.0, a - 1.0);
    let mut c = 1.0;
    let mut d = 1.0 - qab * x / qap;
    if d.abs() < TINY {
        d = TINY;
    }
    d = 1.0 / d;
    let mut h = d;
    for m in 1..=10_000 {
        let m = f64::from(m);
        let m2 = 2.0 * m;
        for aa in [
            m * (b - m) * x / ((qam + m2) * (a + m2)),
            -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2)),
        ] {
            d = 1.0 + aa * d;
            if d.abs() < TINY {
                d = TINY;
            }
            c = 1.0 + aa / c;
            if c.abs() < TINY {
                c = TINY;
            }
            d = 1.0 / d;
            h *= d * c;
        }
        if (d * c - 1.0).abs() < 1e-15 {
            break;
        }
    }
    h
}

/// `ln Gamma(x)` for x > 0 (Lanczos, g = 7, 9 terms; relative error about 1e-15).
fn ln_gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection: Gamma(x) Gamma(1 - x) = pi / sin(pi x).
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let t = x + G + 0.5;
    let series = C[1..]
        .iter()
        .enumerate()
        .fold(C[0], |acc, (i, c)| acc + c / (x + i as f64 + 1.0));
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + series.ln()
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

    #[test]
    fn subsets_count_each_rollout_once_with_its_counts() {
        let evals = crate::evaluate::synthetic::two_tasks_with_modes();
        let count = |alarms, episodes| Count { alarms, episodes };
        let groups = |xs: &[(&str, usize, usize)]| -> Vec<(String, Count)> {
            xs.iter()
                .map(|&(n, a, e)| (n.to_string(), count(a, e)))
                .collect()
        };
        // Task a, M1: alarms on the early_release failure and the harmless success.
        let a = task_subsets(&evals[0]);
        assert_eq!(a[0].0, "M1");
        assert_eq!(
            a[0].1,
            Subsets {
                harmless: count(1, 1),
                by_mode: groups(&[("early_release", 1, 1), ("tipping", 0, 1)]),
                by_relationship: groups(&[("a-b", 1, 1), ("a-c", 0, 1)]),
                ..Subsets::default()
            }
        );
        // M2 caught only the tipping failure.
        assert_eq!(
            a[1].1.by_mode,
            groups(&[("early_release", 0, 1), ("tipping", 1, 1)])
        );
        assert_eq!(a[1].1.harmless, count(0, 1));
        // Task b's failure has no mode: `unknown`; its success is a perturbed survivor.
        let b = task_subsets(&evals[1]);
        assert_eq!(b[0].1.perturbed, count(0, 1));
        assert_eq!(b[0].1.by_mode, groups(&[("unknown", 1, 1)]));
        // Overall pools M1 only (M2 is missing from b); `unknown` sorts last.
        let overall = overall_subsets(&evals);
        assert_eq!(overall.len(), 1);
        let (name, o) = &overall[0];
        assert_eq!(name, "M1");
        assert_eq!(
            (o.harmless, o.perturbed, o.unknown),
            (count(1, 1), count(0, 1), count(0, 0))
        );
        assert_eq!(
            o.by_mode,
            groups(&[
                ("early_release", 1, 1),
                ("tipping", 0, 1),
                ("unknown", 1, 1)
            ])
        );
        assert_eq!(o.by_relationship, groups(&[("a-b", 2, 2), ("a-c", 0, 1)]));
        // The subsets partition the executions the paper's FPR and TPR count.
        assert!(
            overall_subsets_match(&evals),
            "subset counts do not add up to the confusion counts"
        );
        assert_eq!(count(3, 22).fraction(), "3/22");
        // A success without a mode is `unknown`, never harmless.
        assert_eq!(SuccessClass::of(None), SuccessClass::Unknown);
        assert_eq!(SuccessClass::of(Some("demo")), SuccessClass::Demo);
        assert_eq!(
            SuccessClass::of(Some("off_centre_grasp")),
            SuccessClass::Perturbed
        );
    }

    fn overall_subsets_match(evals: &[TaskEval]) -> bool {
        overall(evals)
            .iter()
            .zip(overall_subsets(evals))
            .all(|((_, m), (_, s))| {
                let successes = [s.harmless, s.perturbed, s.demo, s.unknown];
                let fp: usize = successes.iter().map(|c| c.alarms).sum();
                let n: usize = successes.iter().map(|c| c.episodes).sum();
                let tp: usize = s.by_mode.iter().map(|(_, c)| c.alarms).sum();
                let p: usize = s.by_mode.iter().map(|(_, c)| c.episodes).sum();
                (fp, n, tp, p)
                    == (
                        m.confusion.fp,
                        m.confusion.negatives(),
                        m.confusion.tp,
                        m.confusion.positives(),
                    )
            })
    }

    #[test]
    fn clopper_pearson_matches_the_exact_binomial_interval() {
        // Reference values from bisection on the binomial tail sums (independent of the beta
        // function): P(X >= k | lower) = 0.025 and P(X <= k | upper) = 0.025.
        let cases = [
            ((0, 30), (0.0, 0.115_703_308_222)),
            ((3, 30), (0.021_117_137_030, 0.265_288_450_474)),
            ((1, 10), (0.002_528_578_544, 0.445_016_117_028)),
            ((5, 10), (0.187_086_028_447, 0.812_913_971_553)),
            ((10, 10), (0.691_502_892_181, 1.0)),
            ((12, 60), (0.107_841_122_524, 0.323_300_423_801)),
            ((0, 1), (0.0, 0.975)),
        ];
        for ((k, n), (lo, hi)) in cases {
            let (a, b) = clopper_pearson(k, n, 0.95).unwrap();
            assert!(
                (a - lo).abs() < 1e-9 && (b - hi).abs() < 1e-9,
                "{k}/{n}: [{a}, {b}]"
            );
        }
        // Symmetric in successes and failures.
        let (a, b) = clopper_pearson(7, 19, 0.9).unwrap();
        let (c, d) = clopper_pearson(12, 19, 0.9).unwrap();
        assert!((a - (1.0 - d)).abs() < 1e-12 && (b - (1.0 - c)).abs() < 1e-12);
        assert!(clopper_pearson(0, 0, 0.95).is_none());
        assert!(clopper_pearson(3, 2, 0.95).is_none());
        assert!(clopper_pearson(1, 2, 1.0).is_none());
        // I_x(a, b) at known points: I_x(1, 1) = x, I_0.5(a, a) = 0.5, I_x(2, 1) = x^2.
        assert!((regularized_beta(0.3, 1.0, 1.0) - 0.3).abs() < 1e-14);
        assert!((regularized_beta(0.5, 7.5, 7.5) - 0.5).abs() < 1e-13);
        assert!((regularized_beta(0.6, 2.0, 1.0) - 0.36).abs() < 1e-14);
    }
}
