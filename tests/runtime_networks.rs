//! `Detector::evaluate_with`: the engine's per-tick logic over external networks (the seam the
//! onnxruntime backend plugs into). A scripted backend checks the call order and arguments,
//! that its numbers are what the report decides on, and that a failed call ends the tick as
//! `InferenceFailed` with the latch kept and the next tick evaluated again.

#![cfg(rafail_task_pickplace)]

use rafail::pickplace as t;
use rafail::runtime::Slot;
use rafail::runtime::bundle::Bundle;
use rafail::runtime::layout::PAIR_FEATURES;
use rafail::runtime::networks::{InferenceError, Network, Networks};
use rafail::runtime::report::{Source, TickStatus};
use rafail::runtime::synthetic::{self, SceneSpec};
use rafail::runtime::tables::{Detection, TaskTable};

/// Returns `scores[k]` for relationship `k`; fails the call `fail_at` (0-based) if set.
#[derive(Default)]
struct Scripted {
    scores: [f32; t::RELATIONSHIPS],
    calls: Vec<String>,
    fail_at: Option<usize>,
}

impl Scripted {
    fn call(
        &mut self,
        what: String,
        network: Network,
        relationship: u8,
    ) -> Result<(), InferenceError> {
        let n = self.calls.len();
        self.calls.push(what);
        if self.fail_at == Some(n) {
            return Err(InferenceError {
                network,
                relationship,
            });
        }
        Ok(())
    }
}

impl Networks for Scripted {
    fn encode(
        &mut self,
        cloud: &[[f32; PAIR_FEATURES]],
        latent: &mut [f32],
    ) -> Result<(), InferenceError> {
        assert_eq!(cloud.len(), t::POINTS_PER_PAIR);
        assert_eq!(latent.len(), t::TASK.budget.latent_dim);
        // The pair cloud is the engine's: one-hot columns mark entity a and entity b.
        let a = cloud.iter().filter(|p| p[3] == 1.0).count();
        let b = cloud.iter().filter(|p| p[4] == 1.0).count();
        assert_eq!(a + b, cloud.len());
        latent.fill(0.5);
        self.call("encode".into(), Network::Encoder, 0)
    }

    fn score(
        &mut self,
        relationship: usize,
        latent: &[f32],
        progress: f32,
    ) -> Result<f32, InferenceError> {
        assert!(
            latent.iter().all(|&v| v == 0.5),
            "the latent encode wrote is passed on"
        );
        self.call(
            format!("score {relationship} at {progress}"),
            Network::Rnd,
            relationship as u8,
        )?;
        Ok(self.scores[relationship])
    }

    fn estimate(&mut self, features: &[f32], out: &mut [f32]) -> Result<(), InferenceError> {
        assert_eq!(
            features.len(),
            rafail::runtime::layout::aux_inputs(t::ENTITIES)
        );
        assert_eq!(out.len(), t::RELATIONSHIPS + 1);
        out.fill(0.75);
        self.call("estimate".into(), Network::Estimator, 0)
    }
}

fn slot(tick: u64) -> Slot {
    Slot {
        tick,
        release_ns: tick * t::PERIOD_NS,
    }
}

fn observation(seq: u64, policy_estimates: bool) -> Box<t::Observation> {
    let mut obs = Box::new(t::Observation::default());
    synthetic::fill(&mut obs, &t::TASK, &SceneSpec::full(&t::TASK), 3, seq, 0);
    if !policy_estimates {
        obs.importance = None;
        obs.progress = None;
    }
    obs
}

/// The compiled pickplace table deciding on each tick's own score (same hash, so its bundles
/// load): these tests script scores against thresholds tick by tick.
fn per_tick() -> &'static TaskTable {
    static TASK: std::sync::OnceLock<TaskTable> = std::sync::OnceLock::new();
    TASK.get_or_init(|| TaskTable {
        detection: Detection {
            evidence_ticks: 1,
            ..t::TASK.detection
        },
        ..t::TASK
    })
}

/// Evaluates the `persistence_ticks - 1` ticks (seq 1, 2, ...) after which the relationships
/// that `net` scores over their thresholds fire; checks that none fires before. Returns the
/// seq of the tick on which they fire.
fn hold_until_the_persistence(detector: &mut t::Detector, net: &mut Scripted) -> u64 {
    let before = u64::from(per_tick().detection.persistence_ticks) - 1;
    for seq in 1..=before {
        let report = detector.evaluate_with(Some(&observation(seq, true)), slot(seq - 1), net);
        assert!(report.relationships.iter().all(|r| !r.fired), "seq {seq}");
        assert_eq!(report.alarm, None);
    }
    net.calls.clear();
    before + 1
}

#[test]
fn external_networks_compute_what_the_engine_decides_on() {
    let mut detector = t::Detector::boxed(per_tick()).unwrap();
    let mut bundle = Bundle::random(per_tick(), 2);
    bundle.thresholds = vec![1.0; t::RELATIONSHIPS];
    detector.load_bundle(&bundle).unwrap();

    // Policy estimates given: encode + score per relationship, in spec order; scores below the
    // thresholds except relationship 1, which fires and latches the alarm.
    let mut scores = [0.5; t::RELATIONSHIPS];
    scores[1] = 3.0;
    let mut net = Scripted {
        scores,
        ..Scripted::default()
    };
    let seq = hold_until_the_persistence(&mut detector, &mut net);
    let report = *detector.evaluate_with(Some(&observation(seq, true)), slot(seq - 1), &mut net);
    assert_eq!(report.status, TickStatus::Evaluated);
    let expected: Vec<String> = (0..t::RELATIONSHIPS)
        .flat_map(|k| ["encode".to_string(), format!("score {k} at 0.5")])
        .collect();
    assert_eq!(net.calls, expected);
    for (k, rel) in report.relationships.iter().enumerate() {
        assert_eq!(rel.score, net.scores[k]);
        assert_eq!(rel.fired, k == 1, "{k}: {rel:?}");
    }
    assert_eq!(report.fired, Some(1));
    let alarm = report.alarm.expect("latched");
    assert_eq!(alarm.relationship, 1);

    // No policy estimates: the estimator is called first, and its outputs are used.
    let mut net = Scripted::default();
    let report = *detector.evaluate_with(Some(&observation(seq + 1, false)), slot(seq), &mut net);
    assert_eq!(net.calls[0], "estimate");
    assert_eq!(net.calls[2], "score 0 at 0.75");
    assert_eq!(report.importance_source, Source::Estimator);
    assert_eq!(report.progress, 0.75);
    assert!(report.relationships.iter().all(|r| r.importance == 0.75));
    assert_eq!(report.alarm, Some(alarm), "the latch holds");
}

#[test]
fn a_failed_call_ends_the_tick_without_a_decision_and_the_next_tick_recovers() {
    let mut detector = t::Detector::boxed(per_tick()).unwrap();
    let mut bundle = Bundle::random(per_tick(), 2);
    bundle.thresholds = vec![1.0; t::RELATIONSHIPS];
    detector.load_bundle(&bundle).unwrap();

    // Relationship 0 fires and latches once its persistence is reached.
    let mut scores = [0.0; t::RELATIONSHIPS];
    scores[0] = 5.0;
    let mut net = Scripted {
        scores,
        ..Scripted::default()
    };
    let fired_at = hold_until_the_persistence(&mut detector, &mut net);
    let alarm = detector
        .evaluate_with(
            Some(&observation(fired_at, true)),
            slot(fired_at - 1),
            &mut net,
        )
        .alarm
        .expect("latched");

    // The encoder's first call fails, then the second relationship's score (call 3: encode 0,
    // score 0, encode 1, score 1).
    for fail_at in [0, 3] {
        let mut net = Scripted {
            fail_at: Some(fail_at),
            scores: [9.0; t::RELATIONSHIPS],
            ..Scripted::default()
        };
        let seq = fired_at + 1 + fail_at as u64;
        let report = *detector.evaluate_with(Some(&observation(seq, true)), slot(seq), &mut net);
        assert_eq!(report.status, TickStatus::InferenceFailed);
        assert_eq!(net.calls.len(), fail_at + 1, "no call after the failure");
        assert!(report.relationships.iter().all(|r| !r.fired));
        assert_eq!(report.fired, None);
        assert_eq!(report.alarm, Some(alarm), "the latch is kept");
    }

    // The next tick evaluates normally; the native path still works on the same detector.
    let mut net = Scripted::default();
    let seq = fired_at + 10;
    let report = *detector.evaluate_with(Some(&observation(seq, true)), slot(seq), &mut net);
    assert_eq!(report.status, TickStatus::Evaluated);
    let report = *detector.evaluate(Some(&observation(seq + 1, true)), slot(seq + 1));
    assert_eq!(report.status, TickStatus::Evaluated);
    // Failed ticks consumed their observations: counted as evaluated.
    assert_eq!(detector.episode_stats().evaluated, fired_at + 4);
}
