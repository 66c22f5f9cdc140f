//! Taps: the node's observers beside zenoh (the live page of [`crate::view`] and the MCAP
//! recorder of [`crate::record`]), and the task-independent values they are given.
//!
//! A tap sees each accepted observation on the thread that received it (a zenoh callback),
//! and each report and alarm after it was published, on the taps' own thread ([`TapFeed`]:
//! the publisher thread copies the message into a bounded queue and goes on, so a tap that
//! waits for a lock or a disk never delays a publication; a full queue drops the message for
//! the taps, counted in [`NodeSummary::tap_messages_dropped`](crate::NodeSummary)). Never
//! anything on the loop thread, which stays as it is (no allocation, no lock a tap could
//! hold). A tap must return quickly: it copies what it needs and hands it on (a slow browser
//! or disk costs the tap's own thread, not the node's). Reports the outbox dropped
//! (`reports_dropped`) are not tapped either.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::thread::JoinHandle;

use rafail::TaskTable;
use rafail::runtime::observation::{EePose, Observation, ObservedPoint};
use rafail::runtime::report::{
    Alarm, InputReport, RelationshipReport, Source, TickReport, TickStatus, TickTiming,
};
use serde::{Deserialize, Serialize};

use crate::wire::{self, Faults, Kind};

/// One accepted observation, borrowed from the receiver's storage.
#[derive(Clone, Copy, Debug)]
pub struct FrameTap<'a> {
    /// Its episode.
    pub episode: Option<u32>,
    /// Its sequence number.
    pub seq: u64,
    /// Its capture stamp (the publisher's clock).
    pub stamp_ns: u64,
    /// The end-effector pose.
    pub ee_pose: EePose,
    /// The gripper opening.
    pub gripper: f32,
    /// The policy's progress, if it sent one.
    pub progress: Option<f32>,
    /// The policy's importances (spec order), if it sent them.
    pub importance: Option<&'a [f32]>,
    /// The points (entity index, or 255 for background).
    pub points: &'a [ObservedPoint],
}

impl<'a> FrameTap<'a> {
    /// The tap of `observation` in `episode`.
    pub fn of<const N: usize, const R: usize>(
        observation: &'a Observation<N, R>,
        episode: Option<u32>,
    ) -> Self {
        FrameTap {
            episode,
            seq: observation.seq,
            stamp_ns: observation.stamp_ns,
            ee_pose: observation.ee_pose,
            gripper: observation.gripper,
            progress: observation.progress,
            importance: observation.importance.as_ref().map(|row| &row[..]),
            points: &observation.points,
        }
    }
}

/// One tick report with the node's fault counters, for any number of relationships.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TickRecord {
    /// The episode at that tick.
    pub episode: Option<u32>,
    /// The node's tick.
    pub tick: u64,
    /// The observation's sequence number (the last evaluated one on a stale tick).
    pub seq: u64,
    /// What the tick did.
    pub status: TickStatus,
    /// The progress used.
    pub progress: f32,
    /// Where it came from.
    pub progress_source: Source,
    /// Where the importances came from.
    pub importance_source: Source,
    /// Per relationship, spec order.
    pub relationships: Vec<RelationshipReport>,
    /// The relationship that fired this tick.
    pub fired: Option<u8>,
    /// The episode's latched alarm.
    pub alarm: Option<Alarm>,
    /// Input problems of the tick.
    pub input: InputReport,
    /// The tick's timing.
    pub timing: TickTiming,
    /// The node's fault counters at the end of the tick.
    pub faults: Faults,
}

impl TickRecord {
    /// The record of `report` in `episode`.
    pub fn new<const R: usize>(
        episode: Option<u32>,
        report: &TickReport<R>,
        faults: &Faults,
    ) -> Self {
        TickRecord {
            episode,
            tick: report.tick,
            seq: report.seq,
            status: report.status,
            progress: report.progress,
            progress_source: report.progress_source,
            importance_source: report.importance_source,
            relationships: report.relationships.to_vec(),
            fired: report.fired,
            alarm: report.alarm,
            input: report.input,
            timing: report.timing,
            faults: *faults,
        }
    }

    /// The record of a report payload of a task with `R` relationships (`None` when it does
    /// not decode).
    pub fn from_payload<const R: usize>(payload: &[u8]) -> Option<Self> {
        let message = wire::decode_report::<R>(payload).ok()?;
        Some(TickRecord::new(
            message.episode,
            &message.report,
            &message.faults,
        ))
    }
}

/// The episode's alarm as the node published it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AlarmRecord {
    /// The episode that failed.
    pub episode: Option<u32>,
    /// The runtime's latched alarm.
    pub alarm: Alarm,
    /// Capture stamp of the observation that fired.
    pub stamp_ns: u64,
    /// The relationship's name.
    pub relationship: String,
}

impl AlarmRecord {
    /// The record of an alarm payload (`None` when it does not decode).
    pub fn from_payload(payload: &[u8]) -> Option<Self> {
        let message = wire::decode_alarm(payload).ok()?;
        Some(AlarmRecord {
            episode: message.episode,
            alarm: message.alarm,
            stamp_ns: message.stamp_ns,
            relationship: message.relationship.to_owned(),
        })
    }
}

/// An observer of a running node. Every method has an empty default.
pub trait Tap: Send + Sync + core::fmt::Debug {
    /// Once, when the node knows its task (before any other call).
    fn start(&self, _task: &'static TaskTable) {}
    /// Each accepted observation (on a zenoh thread).
    fn frame(&self, _frame: &FrameTap<'_>) {}
    /// Each published report (on the taps' thread).
    fn tick(&self, _tick: &TickRecord) {}
    /// Each published alarm (on the taps' thread, before the report of its tick).
    fn alarm(&self, _alarm: &AlarmRecord) {}
}

/// The taps of a node.
pub type Taps = Vec<Arc<dyn Tap>>;

/// Published messages waiting for the taps: about 6 s of reports at 10 Hz.
const FEED_QUEUE: usize = 64;

/// A published message, copied for the taps.
type FedMessage = (Kind, Vec<u8>);

/// The taps' thread (`rafail-node-taps`) and the bounded queue the publisher feeds it through.
/// Dropping it (also when the publisher thread unwinds) closes the queue and waits for the
/// thread, so the taps never outlive the node.
#[derive(Debug)]
pub(crate) struct TapFeed {
    sender: Option<SyncSender<FedMessage>>,
    /// Messages the queue refused (full, or the thread gone).
    refused: u64,
    /// Messages queued.
    queued: u64,
    /// Messages the thread handed to every tap.
    delivered: Arc<AtomicU64>,
    worker: Option<JoinHandle<()>>,
}

impl TapFeed {
    /// Starts the thread that decodes published messages (reports with `decode_report`) and
    /// hands them to `taps`; `None` when there are no taps.
    pub(crate) fn start(
        taps: Taps,
        decode_report: fn(&[u8]) -> Option<TickRecord>,
    ) -> std::io::Result<Option<Self>> {
        if taps.is_empty() {
            return Ok(None);
        }
        let (sender, receiver) = std::sync::mpsc::sync_channel(FEED_QUEUE);
        let delivered = Arc::new(AtomicU64::new(0));
        let counted = delivered.clone();
        let worker = std::thread::Builder::new()
            .name("rafail-node-taps".to_owned())
            .spawn(move || feed_taps(&taps, decode_report, &receiver, &counted))?;
        Ok(Some(TapFeed {
            sender: Some(sender),
            refused: 0,
            queued: 0,
            delivered,
            worker: Some(worker),
        }))
    }

    /// Queues a copy of a published message; never waits (a full queue refuses it, counted).
    pub(crate) fn offer(&mut self, kind: Kind, payload: &[u8]) {
        let Some(sender) = &self.sender else { return };
        match sender.try_send((kind, payload.to_vec())) {
            Ok(()) => self.queued += 1,
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => self.refused += 1,
        }
    }

    /// Lets the taps take what is queued, waits for their thread, and says how many published
    /// messages they missed: those the queue refused, and those queued but never delivered
    /// (a tap that panicked loses what was still queued).
    pub(crate) fn finish(mut self) -> u64 {
        self.close();
        self.refused + self.queued - self.delivered.load(Ordering::Acquire).min(self.queued)
    }

    fn close(&mut self) {
        self.sender = None;
        if let Some(worker) = self.worker.take() {
            // A panicking tap has already lost its messages; they are counted as missed.
            let _ = worker.join();
        }
    }
}

impl Drop for TapFeed {
    fn drop(&mut self) {
        self.close();
    }
}

/// The taps' thread: every queued message, decoded, to every tap, until the feed closes.
fn feed_taps(
    taps: &Taps,
    decode_report: fn(&[u8]) -> Option<TickRecord>,
    messages: &Receiver<FedMessage>,
    delivered: &AtomicU64,
) {
    for (kind, payload) in messages {
        match kind {
            Kind::Alarm => {
                if let Some(alarm) = AlarmRecord::from_payload(&payload) {
                    taps.iter().for_each(|t| t.alarm(&alarm));
                }
            }
            _ => {
                if let Some(tick) = decode_report(&payload) {
                    taps.iter().for_each(|t| t.tick(&tick));
                }
            }
        }
        delivered.fetch_add(1, Ordering::Release);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    /// Counts ticks; panics on the `panic_at`-th one (1-based, 0 never).
    #[derive(Debug, Default)]
    struct Counting {
        ticks: AtomicUsize,
        panic_at: usize,
    }

    impl Tap for Counting {
        fn tick(&self, _tick: &TickRecord) {
            let n = self.ticks.fetch_add(1, Ordering::SeqCst) + 1;
            std::thread::sleep(std::time::Duration::from_millis(1));
            assert!(n != self.panic_at, "a tap that panics");
        }
    }

    fn any_report(_payload: &[u8]) -> Option<TickRecord> {
        Some(TickRecord::new(
            None,
            &TickReport::<1>::default(),
            &Faults::default(),
        ))
    }

    fn start_feed(tap: &Arc<Counting>) -> TapFeed {
        let taps: Taps = vec![tap.clone()];
        TapFeed::start(taps, any_report).unwrap().unwrap()
    }

    #[test]
    fn every_queued_message_reaches_the_taps_before_finish_returns() {
        let tap = Arc::new(Counting::default());
        let mut feed = start_feed(&tap);
        for _ in 0..20 {
            feed.offer(Kind::Report, b"r");
        }
        assert_eq!(feed.finish(), 0);
        assert_eq!(tap.ticks.load(Ordering::SeqCst), 20);
        assert!(TapFeed::start(Taps::new(), any_report).unwrap().is_none());
    }

    #[test]
    fn a_full_queue_and_a_panicking_tap_count_what_the_taps_missed() {
        // Far more than the queue holds, faster than the 1 ms tap: some are refused.
        let tap = Arc::new(Counting::default());
        let mut feed = start_feed(&tap);
        let offered = 10 * FEED_QUEUE;
        for _ in 0..offered {
            feed.offer(Kind::Report, b"r");
        }
        let missed = feed.finish() as usize;
        assert!(missed > 0);
        assert_eq!(tap.ticks.load(Ordering::SeqCst) + missed, offered);

        // The third message panics the tap: it and everything after it are missed.
        let tap = Arc::new(Counting {
            panic_at: 3,
            ..Counting::default()
        });
        let mut feed = start_feed(&tap);
        for _ in 0..10 {
            feed.offer(Kind::Report, b"r");
        }
        assert_eq!(feed.finish(), 8);
    }

    #[test]
    fn dropping_the_feed_stops_its_thread() {
        let tap = Arc::new(Counting::default());
        let mut feed = start_feed(&tap);
        feed.offer(Kind::Report, b"r");
        drop(feed);
        assert_eq!(
            Arc::strong_count(&tap),
            1,
            "the taps' thread let go of the tap"
        );
    }
}
