//! What the detector says every tick: per-relationship scores and decisions, the episode's
//! latched alarm, what was wrong with the input, and the tick's timing.
//!
//! Fixed size (`R` relationships), `Copy` parts, serde with postcard: [`TickReport::encode`]
//! writes into a caller's buffer of [`TickReport::MAX_ENCODED_LEN`] bytes without allocating.
//! Under a [`MockClock`](crate::clock::MockClock) every field is a function of the observations
//! alone, so a replay gives byte-identical encoded reports.

use serde::{Deserialize, Serialize};

/// What happened in a tick.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum TickStatus {
    /// No model is loaded: nothing was evaluated.
    #[default]
    NoModel,
    /// The observation was evaluated.
    Evaluated,
    /// No new observation this period (none given, or its `seq` was not above the last
    /// evaluated one): nothing was evaluated, the latched alarm is kept.
    Stale,
    /// An external network backend failed during the tick ([`crate::engine::Detector::evaluate_with`]):
    /// the tick's scores are incomplete and not decided on, the latched alarm is kept.
    InferenceFailed,
}

/// Where an importance or progress value came from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Source {
    /// Nothing was computed (stale tick, no model).
    #[default]
    None,
    /// The policy's auxiliary heads (possibly clamped into `[0, 1]`).
    Policy,
    /// The detector's auxiliary estimator (the policy gave none).
    Estimator,
    /// Importances only: the policy's, with the rejected (non-finite) entries from the
    /// estimator.
    Mixed,
}

/// One relationship in one tick.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RelationshipReport {
    /// Both entities had at least `min_points_per_entity` points; otherwise nothing below was
    /// computed (score and ratio 0) and the relationship could not fire.
    pub observed: bool,
    /// RND score: mean squared difference of target and predictor outputs.
    pub score: f32,
    /// The calibrated conformal threshold.
    pub threshold: f32,
    /// The importance used, in `[0, 1]`.
    pub importance: f32,
    /// Decision statistic over threshold (`score / threshold`, or `importance * score /
    /// threshold` in weight mode, averaged with `detection.evidence_ticks`); above 1 means over
    /// the threshold. Under `detection.combine = "sum"` the relationship that fired carries the
    /// tick's sum of every relationship's share instead (what crossed 1).
    pub ratio: f32,
    /// The relationship fired: its alarm condition (gate and threshold) held this tick and on
    /// the `persistence_ticks - 1` evaluated ticks before it. Under `detection.combine = "sum"`:
    /// the summed rule held so (`decision::fire_summed`) and this relationship had the largest
    /// share.
    pub fired: bool,
}

/// What was wrong with the input of a tick (all zero for a clean observation).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct InputReport {
    /// Points in the observation.
    pub points: u32,
    /// Points used: finite, of a task entity.
    pub accepted: u32,
    /// Points dropped for a NaN or infinite coordinate.
    pub non_finite: u32,
    /// Points dropped for an entity id beyond the task (and not background).
    pub unknown_entity: u32,
    /// Background points (entity 255), ignored.
    pub background: u32,
    /// Bit `e` set: entity `e` had fewer than `min_points_per_entity` points.
    pub unobserved_entities: u8,
    /// Relationships not evaluated because an entity was unobserved.
    pub unobserved_relationships: u8,
    /// Policy importances outside `[0, 1]`, clamped.
    pub importance_clamped: u8,
    /// Policy importances NaN or infinite, replaced by the estimator's.
    pub importance_rejected: u8,
    /// The policy progress was outside `[0, 1]`, clamped.
    pub progress_clamped: bool,
    /// The policy progress was NaN or infinite, replaced by the estimator's.
    pub progress_rejected: bool,
    /// The end-effector pose or gripper had a NaN or infinite value (0 used instead).
    pub state_rejected: bool,
}

/// The episode's alarm: the first tick on which any relationship fired. Latched until
/// [`Detector::reset`](crate::engine::Detector::reset).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Alarm {
    /// Tick index (scheduler slot) of the first firing.
    pub tick: u64,
    /// Observation sequence number of that tick.
    pub seq: u64,
    /// The relationship that fired (spec order); with several, the highest ratio (under
    /// `detection.combine = "sum"`, the largest share of the sum).
    pub relationship: u8,
    /// Its ratio (under `detection.combine = "sum"`, the summed ratio that crossed 1).
    pub ratio: f32,
}

/// Timing of one tick on the loop's clock.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TickTiming {
    /// The scheduled release time (`start + tick * period`, never drifting).
    pub release_ns: u64,
    /// When the evaluation started.
    pub start_ns: u64,
    /// When it ended.
    pub end_ns: u64,
    /// `end - release` exceeded the deadline.
    pub missed: bool,
    /// Release times that passed while this tick ran and were skipped (overrun policy).
    pub skipped: u32,
}

impl TickTiming {
    /// Release to end: what the deadline bounds.
    pub const fn response_ns(&self) -> u64 {
        self.end_ns.saturating_sub(self.release_ns)
    }

    /// Start to end: the evaluation itself.
    pub const fn compute_ns(&self) -> u64 {
        self.end_ns.saturating_sub(self.start_ns)
    }
}

/// One tick's report for a task with `R` relationships.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TickReport<const R: usize> {
    /// Tick index (scheduler slot).
    pub tick: u64,
    /// Sequence number of the observation (the last evaluated one on a stale tick).
    pub seq: u64,
    /// What happened.
    pub status: TickStatus,
    /// Task progress used, in `[0, 1]` (with `detection.monotone_progress`, the episode's
    /// highest so far, which may be an earlier tick's).
    pub progress: f32,
    /// Where this tick's progress input came from (with `detection.monotone_progress` the value
    /// used may be held from an earlier tick).
    pub progress_source: Source,
    /// Where the importances came from.
    pub importance_source: Source,
    /// Per relationship, spec order.
    #[serde(with = "crate::serde_array")]
    pub relationships: [RelationshipReport; R],
    /// The relationship that fired this tick (highest ratio among those that fired).
    pub fired: Option<u8>,
    /// The episode's latched alarm, if any tick fired so far.
    pub alarm: Option<Alarm>,
    /// Input problems.
    pub input: InputReport,
    /// Timing (zero outside a [`Runner`](crate::schedule::Runner), except the release time).
    pub timing: TickTiming,
}

impl<const R: usize> Default for TickReport<R> {
    fn default() -> Self {
        TickReport {
            tick: 0,
            seq: 0,
            status: TickStatus::NoModel,
            progress: 0.0,
            progress_source: Source::None,
            importance_source: Source::None,
            relationships: [RelationshipReport::default(); R],
            fired: None,
            alarm: None,
            input: InputReport::default(),
            timing: TickTiming::default(),
        }
    }
}

impl<const R: usize> TickReport<R> {
    /// An upper bound on the postcard encoding of a report (varints at their longest).
    pub const MAX_ENCODED_LEN: usize = 10 + 10 + 1 + 4 + 1 + 1   // tick .. importance source
        + R * (1 + 4 + 4 + 4 + 4 + 1)                             // relationships
        + 2                                                       // fired
        + 1 + 10 + 10 + 1 + 4                                     // alarm
        + 5 * 5 + 4 + 3                                           // input
        + 3 * 10 + 1 + 5; // timing

    /// A report with every field at its longest encoding (largest varints, every option
    /// `Some`, every flag set): what the buffer-size tests of this crate and of the node's
    /// wire format encode. Not a report any tick produces.
    pub fn worst_case() -> Self {
        TickReport {
            tick: u64::MAX,
            seq: u64::MAX,
            status: TickStatus::InferenceFailed,
            progress: 1.0,
            progress_source: Source::Mixed,
            importance_source: Source::Mixed,
            relationships: [RelationshipReport {
                observed: true,
                score: f32::MAX,
                threshold: f32::MAX,
                importance: 1.0,
                ratio: f32::MAX,
                fired: true,
            }; R],
            fired: Some(u8::MAX),
            alarm: Some(Alarm {
                tick: u64::MAX,
                seq: u64::MAX,
                relationship: u8::MAX,
                ratio: f32::MAX,
            }),
            input: InputReport {
                points: u32::MAX,
                accepted: u32::MAX,
                non_finite: u32::MAX,
                unknown_entity: u32::MAX,
                background: u32::MAX,
                unobserved_entities: u8::MAX,
                unobserved_relationships: u8::MAX,
                importance_clamped: u8::MAX,
                importance_rejected: u8::MAX,
                progress_clamped: true,
                progress_rejected: true,
                state_rejected: true,
            },
            timing: TickTiming {
                release_ns: u64::MAX,
                start_ns: u64::MAX,
                end_ns: u64::MAX,
                missed: true,
                skipped: u32::MAX,
            },
        }
    }

    /// The report's postcard encoding, written to the front of `buf` (at least
    /// [`TickReport::MAX_ENCODED_LEN`] bytes guarantees success). No allocation.
    pub fn encode<'b>(&self, buf: &'b mut [u8]) -> Result<&'b mut [u8], postcard::Error> {
        postcard::to_slice(self, buf)
    }

    /// Decodes a report written by [`TickReport::encode`].
    pub fn decode(bytes: &[u8]) -> Result<Self, postcard::Error> {
        postcard::from_bytes(bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worst_case_report_fits_the_bound_and_round_trips() {
        let mut report = TickReport::<28>::worst_case();
        let mut buf = [0u8; TickReport::<28>::MAX_ENCODED_LEN];
        let len = report.encode(&mut buf).unwrap().len();
        assert!(len <= TickReport::<28>::MAX_ENCODED_LEN);
        assert_eq!(TickReport::<28>::decode(&buf[..len]).unwrap(), report);
        report.alarm = None;
        let len = report.encode(&mut buf).unwrap().len();
        assert_eq!(TickReport::<28>::decode(&buf[..len]).unwrap(), report);
    }
}
