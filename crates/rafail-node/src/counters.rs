//! The fault counters shared by the node's threads: relaxed atomics that any thread bumps and
//! the loop reads into every report ([`Counters::snapshot`]) without locking or allocating.

use std::sync::atomic::{AtomicU64, Ordering};

use crate::wire::Faults;

/// One atomic per [`Faults`] field.
#[derive(Debug, Default)]
pub struct Counters {
    /// See [`Faults::received`].
    pub received: AtomicU64,
    /// See [`Faults::accepted`].
    pub accepted: AtomicU64,
    /// See [`Faults::truncated`].
    pub truncated: AtomicU64,
    /// See [`Faults::malformed`].
    pub malformed: AtomicU64,
    /// See [`Faults::wrong_version`].
    pub wrong_version: AtomicU64,
    /// See [`Faults::other_task`].
    pub other_task: AtomicU64,
    /// See [`Faults::duplicate`].
    pub duplicate: AtomicU64,
    /// See [`Faults::out_of_order`].
    pub out_of_order: AtomicU64,
    /// See [`Faults::old_episode`].
    pub old_episode: AtomicU64,
    /// See [`Faults::points_dropped`].
    pub points_dropped: AtomicU64,
    /// See [`Faults::overwritten`].
    pub overwritten: AtomicU64,
    /// See [`Faults::stale_ticks`].
    pub stale_ticks: AtomicU64,
    /// See [`Faults::stale_gaps`].
    pub stale_gaps: AtomicU64,
    /// See [`Faults::stale_streak`].
    pub stale_streak: AtomicU64,
    /// See [`Faults::controls`].
    pub controls: AtomicU64,
    /// See [`Faults::episodes`].
    pub episodes: AtomicU64,
    /// See [`Faults::reports_dropped`].
    pub reports_dropped: AtomicU64,
    /// See [`Faults::publish_errors`].
    pub publish_errors: AtomicU64,
    /// See [`Faults::disconnects`].
    pub disconnects: AtomicU64,
    /// See [`Faults::reconnects`].
    pub reconnects: AtomicU64,
    /// See [`Faults::deadline_misses`].
    pub deadline_misses: AtomicU64,
    /// See [`Faults::seq_jumps`].
    pub seq_jumps: AtomicU64,
    /// See [`Faults::episode_jumps`].
    pub episode_jumps: AtomicU64,
    /// See [`Faults::resyncs`].
    pub resyncs: AtomicU64,
    /// See [`Faults::acl_denied`].
    pub acl_denied: AtomicU64,
}

/// Adds one to `counter`.
pub fn bump(counter: &AtomicU64) {
    counter.fetch_add(1, Ordering::Relaxed);
}

/// Raises `counter` to `total` when that is more (a count read from elsewhere never goes back).
pub fn raise(counter: &AtomicU64, total: u64) {
    counter.fetch_max(total, Ordering::Relaxed);
}

impl Counters {
    /// The counters now (each field read on its own: a snapshot taken while another thread
    /// counts may mix a field from before and one from after its update).
    pub fn snapshot(&self) -> Faults {
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        Faults {
            received: get(&self.received),
            accepted: get(&self.accepted),
            truncated: get(&self.truncated),
            malformed: get(&self.malformed),
            wrong_version: get(&self.wrong_version),
            other_task: get(&self.other_task),
            duplicate: get(&self.duplicate),
            out_of_order: get(&self.out_of_order),
            old_episode: get(&self.old_episode),
            points_dropped: get(&self.points_dropped),
            overwritten: get(&self.overwritten),
            stale_ticks: get(&self.stale_ticks),
            stale_gaps: get(&self.stale_gaps),
            stale_streak: get(&self.stale_streak),
            controls: get(&self.controls),
            episodes: get(&self.episodes),
            reports_dropped: get(&self.reports_dropped),
            publish_errors: get(&self.publish_errors),
            disconnects: get(&self.disconnects),
            reconnects: get(&self.reconnects),
            deadline_misses: get(&self.deadline_misses),
            seq_jumps: get(&self.seq_jumps),
            episode_jumps: get(&self.episode_jumps),
            resyncs: get(&self.resyncs),
            acl_denied: get(&self.acl_denied),
        }
    }
}
