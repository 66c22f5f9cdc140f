//! The node's input side, independent of zenoh: what happens to an observation or control
//! payload on the thread that received it (a zenoh callback), before the loop sees anything.
//!
//! An observation is decoded into the receiver's scratch storage (no allocation), then checked
//! in this order, each refusal counted in [`Faults`](crate::wire::Faults):
//!
//! 1. schema version, kind, task (spec hash), and that it parses (`wrong_version`,
//!    `malformed`, `truncated`, `other_task`);
//! 2. its episode: an episode older than the current one is refused (`old_episode`), one more
//!    than [`EPISODE_WINDOW`] ahead too (`episode_jumps`); a newer one within the window, or
//!    any episode when none is current, starts that episode (`episodes`);
//! 3. its sequence number within the episode: equal to the last accepted one is a `duplicate`,
//!    below it `out_of_order`, more than [`SEQ_WINDOW`] above it a `seq_jumps`;
//!
//! and then handed to the loop through the [`NewestSlot`] (`accepted`; `overwritten` when an
//! unread one is replaced). A control message `Start { episode }` starts that episode (a
//! start of the current episode is ignored: its first observations may have overtaken it),
//! `Reset` ends the current one. Either resets the sequence numbers.
//!
//! # No single message wedges an episode
//! Without the windows one forged observation with `seq = u64::MAX`, or one forged `Start {
//! episode: u32::MAX }`, would make every later real observation look stale for the rest of
//! the run. The windows refuse the far jumps, and the publisher the node lost track of wins it
//! back: [`RESYNC_RUN`] refused observations in a row that continue each other (one episode,
//! each `seq` above the last within the window) are taken as the real stream (`resyncs`): the
//! node moves to their episode and sequence and accepts the last of them. A real publisher
//! that restarted its numbering, or came back after a gap longer than the window, is followed
//! the same way. What the windows cannot stop is a forger that keeps sending: that is what
//! authenticated access ([`crate::config::Security`]) is for.

use std::sync::{Arc, Mutex, PoisonError};

use rafail::runtime::observation::Observation;

use crate::counters::{Counters, bump};
use crate::slot::{EpisodeChange, NewestSlot};
use crate::tap::{FrameTap, Taps};
use crate::wire::{self, Command, WireError};

/// Why an observation or control payload was not handed to the loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rejected {
    /// It did not decode, or is for another schema or task.
    Wire(WireError),
    /// Its `seq` equals the last accepted one.
    Duplicate,
    /// Its `seq` is below the last accepted one.
    OutOfOrder,
    /// It belongs to an episode older than the current one.
    OldEpisode,
    /// Its `seq` is more than [`SEQ_WINDOW`] past the last accepted one.
    SeqJump,
    /// Its episode is more than [`EPISODE_WINDOW`] past the current one.
    EpisodeJump,
}

impl core::fmt::Display for Rejected {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Rejected::Wire(e) => e.fmt(f),
            Rejected::Duplicate => f.write_str("duplicate sequence number"),
            Rejected::OutOfOrder => f.write_str("sequence number below the last accepted one"),
            Rejected::OldEpisode => f.write_str("observation of an older episode"),
            Rejected::SeqJump => write!(
                f,
                "sequence number more than {SEQ_WINDOW} past the last accepted one"
            ),
            Rejected::EpisodeJump => {
                write!(f, "episode more than {EPISODE_WINDOW} past the current one")
            }
        }
    }
}

/// How far past the last accepted `seq` an observation may jump (one minute at 10 Hz: dropped
/// observations leave gaps, a forged `u64::MAX` does not fit).
pub const SEQ_WINDOW: u64 = 600;
/// How many episodes past the current one an observation may start.
pub const EPISODE_WINDOW: u32 = 16;
/// Refused observations in a row, continuing each other, that resynchronise the node to them.
pub const RESYNC_RUN: u32 = 3;

#[derive(Debug)]
struct State<const N: usize, const R: usize> {
    scratch: Box<Observation<N, R>>,
    episode: Option<u32>,
    last_seq: Option<u64>,
    /// The run of refused observations that continue each other: episode, last seq, length.
    candidate: Option<(u32, u64, u32)>,
}

/// Why an observation's episode or sequence number does not fit the current state.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Misfit {
    OldEpisode,
    EpisodeJump,
    OutOfOrder,
    SeqJump,
}

/// Why [`Receiver::place`] did not place an observation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum PlaceError {
    /// The last accepted one again.
    Duplicate,
    /// It does not fit the current episode and sequence.
    Misfit(Misfit),
}

/// `next` follows `last` within the sequence window.
fn continues(last: u64, next: u64) -> bool {
    next > last && next - last <= SEQ_WINDOW
}

/// Decodes, checks and hands over payloads for a task with `N` observation points and `R`
/// relationships. Shared by the zenoh callbacks (`&self`; one payload at a time under a mutex
/// that only the receiving threads take).
#[derive(Debug)]
pub struct Receiver<const N: usize, const R: usize> {
    task_hash: u64,
    counters: Arc<Counters>,
    slot: Arc<NewestSlot<Observation<N, R>>>,
    state: Mutex<State<N, R>>,
    taps: Taps,
}

impl<const N: usize, const R: usize> Receiver<N, R> {
    /// A receiver for the task with spec hash `task_hash`, handing observations to `slot`.
    pub fn new(
        task_hash: u64,
        counters: Arc<Counters>,
        slot: Arc<NewestSlot<Observation<N, R>>>,
    ) -> Self {
        Receiver {
            task_hash,
            counters,
            slot,
            state: Mutex::new(State {
                scratch: Box::default(),
                episode: None,
                last_seq: None,
                candidate: None,
            }),
            taps: Taps::new(),
        }
    }

    /// Shows every accepted observation to `taps` (on the receiving thread, before the loop
    /// gets it).
    pub fn with_taps(mut self, taps: Taps) -> Self {
        self.taps = taps;
        self
    }

    fn count(&self, e: WireError) -> Rejected {
        let c = &self.counters;
        bump(match e {
            WireError::Truncated => &c.truncated,
            WireError::WrongVersion { .. } => &c.wrong_version,
            WireError::OtherTask { .. } => &c.other_task,
            WireError::WrongKind { .. } | WireError::Malformed(_) | WireError::BufferTooSmall => {
                &c.malformed
            }
        });
        Rejected::Wire(e)
    }

    fn start(&self, state: &mut State<N, R>, episode: u32) {
        state.episode = Some(episode);
        state.last_seq = None;
        state.candidate = None;
        bump(&self.counters.episodes);
        if self.slot.change_episode(EpisodeChange::Start(episode)) {
            bump(&self.counters.overwritten);
        }
    }

    /// Handles one observation payload; `Ok` when it was handed to the loop.
    pub fn on_observation(&self, payload: &[u8]) -> Result<(), Rejected> {
        bump(&self.counters.received);
        let mut guard = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        let state = &mut *guard;
        let meta = wire::decode_observation(payload, self.task_hash, &mut state.scratch)
            .map_err(|e| self.count(e))?;
        if meta.points_dropped > 0 {
            bump(&self.counters.points_dropped);
        }
        match self.place(state, meta.episode) {
            Ok(()) => {}
            Err(PlaceError::Duplicate) => {
                bump(&self.counters.duplicate);
                return Err(Rejected::Duplicate);
            }
            Err(PlaceError::Misfit(misfit)) => {
                self.refuse_or_resync(state, meta.episode, misfit)?;
            }
        }
        bump(&self.counters.accepted);
        if !self.taps.is_empty() {
            let frame = FrameTap::of(&state.scratch, state.episode);
            self.taps.iter().for_each(|t| t.frame(&frame));
        }
        if self.slot.put(&mut state.scratch) {
            bump(&self.counters.overwritten);
        }
        Ok(())
    }

    /// Fits an observation of `episode` (its `seq` in the scratch) into the state: starts its
    /// episode or advances the sequence, or says why it does not fit (the state unchanged).
    fn place(&self, state: &mut State<N, R>, episode: u32) -> Result<(), PlaceError> {
        let seq = state.scratch.seq;
        match state.episode {
            Some(current) if episode < current => {
                return Err(PlaceError::Misfit(Misfit::OldEpisode));
            }
            Some(current) if episode - current > EPISODE_WINDOW => {
                return Err(PlaceError::Misfit(Misfit::EpisodeJump));
            }
            Some(current) if episode == current => match state.last_seq {
                Some(last) if seq == last => return Err(PlaceError::Duplicate),
                Some(last) if seq < last => return Err(PlaceError::Misfit(Misfit::OutOfOrder)),
                Some(last) if !continues(last, seq) => {
                    return Err(PlaceError::Misfit(Misfit::SeqJump));
                }
                _ => {}
            },
            _ => self.start(state, episode),
        }
        state.last_seq = Some(seq);
        state.candidate = None;
        Ok(())
    }

    /// A misfit either extends the run of refused observations that continue each other, and
    /// when the run reaches [`RESYNC_RUN`] the node follows it (`Ok`: accept this one), or it
    /// is refused and counted.
    fn refuse_or_resync(
        &self,
        state: &mut State<N, R>,
        episode: u32,
        misfit: Misfit,
    ) -> Result<(), Rejected> {
        let seq = state.scratch.seq;
        let run = match state.candidate {
            Some((e, last, run)) if e == episode && continues(last, seq) => run + 1,
            _ => 1,
        };
        if run >= RESYNC_RUN {
            if state.episode != Some(episode) {
                self.start(state, episode);
            }
            state.last_seq = Some(seq);
            state.candidate = None;
            bump(&self.counters.resyncs);
            return Ok(());
        }
        state.candidate = Some((episode, seq, run));
        let c = &self.counters;
        let (counter, rejected) = match misfit {
            Misfit::OldEpisode => (&c.old_episode, Rejected::OldEpisode),
            Misfit::EpisodeJump => (&c.episode_jumps, Rejected::EpisodeJump),
            Misfit::OutOfOrder => (&c.out_of_order, Rejected::OutOfOrder),
            Misfit::SeqJump => (&c.seq_jumps, Rejected::SeqJump),
        };
        bump(counter);
        Err(rejected)
    }
    /// Handles one control payload; `Ok` with the command when it was valid.
    pub fn on_control(&self, payload: &[u8]) -> Result<Command, Rejected> {
        let command = wire::decode_control(payload, self.task_hash).map_err(|e| self.count(e))?;
        bump(&self.counters.controls);
        let mut guard = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        let state = &mut *guard;
        match command {
            Command::Start { episode } if state.episode == Some(episode) => {}
            Command::Start { episode } => self.start(state, episode),
            Command::Reset => {
                state.episode = None;
                state.last_seq = None;
                state.candidate = None;
                if self.slot.change_episode(EpisodeChange::Reset) {
                    bump(&self.counters.overwritten);
                }
            }
        }
        Ok(command)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type Obs = Observation<8, 2>;

    fn payload(episode: u32, seq: u64) -> Vec<u8> {
        let mut o = Obs::new(seq, seq.wrapping_mul(10));
        o.push_point([0.0; 3], 0).unwrap();
        let mut buf = vec![0; wire::observation_max_len(8, 2)];
        let n = wire::encode_observation(&o, 42, episode, &mut buf).unwrap();
        buf.truncate(n);
        buf
    }

    fn receiver() -> (Receiver<8, 2>, Arc<NewestSlot<Obs>>, Arc<Counters>) {
        let counters = Arc::new(Counters::default());
        let slot = Arc::new(NewestSlot::new(Box::default()));
        (
            Receiver::new(42, counters.clone(), slot.clone()),
            slot,
            counters,
        )
    }

    #[test]
    fn sequence_and_episode_rules() {
        let (rx, slot, counters) = receiver();
        let mut front = Box::<Obs>::default();
        assert_eq!(rx.on_observation(&payload(3, 5)), Ok(()));
        let taken = slot.take(&mut front);
        assert_eq!(taken.change, Some(EpisodeChange::Start(3)));
        assert!(taken.fresh);
        assert_eq!(front.seq, 5);
        assert_eq!(rx.on_observation(&payload(3, 5)), Err(Rejected::Duplicate));
        assert_eq!(rx.on_observation(&payload(3, 4)), Err(Rejected::OutOfOrder));
        assert_eq!(rx.on_observation(&payload(2, 9)), Err(Rejected::OldEpisode));
        assert_eq!(rx.on_observation(&payload(3, 6)), Ok(()));
        // A newer episode starts itself; its sequence numbers start afresh.
        assert_eq!(rx.on_observation(&payload(4, 1)), Ok(()));
        // A start of the current episode is ignored, a reset clears it.
        let mut buf = [0u8; wire::CONTROL_MAX_LEN];
        let n = wire::encode_control(42, Command::Start { episode: 4 }, &mut buf).unwrap();
        rx.on_control(&buf[..n]).unwrap();
        assert_eq!(rx.on_observation(&payload(4, 1)), Err(Rejected::Duplicate));
        let n = wire::encode_control(42, Command::Reset, &mut buf).unwrap();
        rx.on_control(&buf[..n]).unwrap();
        assert_eq!(rx.on_observation(&payload(1, 1)), Ok(()));
        let f = counters.snapshot();
        assert_eq!(
            (
                f.received,
                f.accepted,
                f.duplicate,
                f.out_of_order,
                f.old_episode
            ),
            (8, 4, 2, 1, 1)
        );
        assert_eq!((f.episodes, f.controls), (3, 2));
        // seq 6 of episode 3 was discarded unread by episode 4's start, episode 4's seq 1 by
        // the reset.
        assert_eq!(f.overwritten, 2);
    }

    fn control(command: Command) -> Vec<u8> {
        let mut buf = [0u8; wire::CONTROL_MAX_LEN];
        let n = wire::encode_control(42, command, &mut buf).unwrap();
        buf[..n].to_vec()
    }

    #[test]
    fn no_single_message_wedges_an_episode() {
        let (rx, _slot, counters) = receiver();
        let obs = |episode, seq| rx.on_observation(&payload(episode, seq));
        assert_eq!(obs(3, 1), Ok(()));
        // A forged seq = u64::MAX is refused; the real stream goes on.
        assert_eq!(obs(3, u64::MAX), Err(Rejected::SeqJump));
        assert_eq!(obs(3, 2), Ok(()));
        // A forged start of the last episode there is: the real episode's observations look
        // old, until three in a row that continue each other take the node back.
        rx.on_control(&control(Command::Start { episode: u32::MAX }))
            .unwrap();
        assert_eq!(obs(3, 3), Err(Rejected::OldEpisode));
        assert_eq!(obs(3, 4), Err(Rejected::OldEpisode));
        assert_eq!(obs(3, 5), Ok(()));
        assert_eq!(obs(3, 6), Ok(()));
        // A forged seq inside the window is taken, and costs the real stream two ticks.
        assert_eq!(obs(3, 6 + SEQ_WINDOW), Ok(()));
        assert_eq!(obs(3, 7), Err(Rejected::OutOfOrder));
        assert_eq!(obs(3, 8), Err(Rejected::OutOfOrder));
        assert_eq!(obs(3, 9), Ok(()));
        // A far episode jump is refused.
        assert_eq!(obs(3 + EPISODE_WINDOW + 1, 0), Err(Rejected::EpisodeJump));
        assert_eq!(obs(3, 10), Ok(()));
        // Refused observations that do not continue each other never take over.
        assert_eq!(obs(2, 50), Err(Rejected::OldEpisode));
        assert_eq!(obs(2, 10), Err(Rejected::OldEpisode));
        assert_eq!(obs(2, 20), Err(Rejected::OldEpisode));
        assert_eq!(obs(3, 11), Ok(()));
        // A publisher that restarted its numbering is followed after three observations.
        assert_eq!(obs(0, 0), Err(Rejected::OldEpisode));
        assert_eq!(obs(0, 1), Err(Rejected::OldEpisode));
        assert_eq!(obs(0, 2), Ok(()));
        assert_eq!(obs(0, 3), Ok(()));
        let f = counters.snapshot();
        assert_eq!((f.seq_jumps, f.episode_jumps, f.resyncs), (1, 1, 3));
        assert_eq!((f.old_episode, f.out_of_order), (7, 2));
        // Every observation is accepted or refused exactly once.
        assert_eq!(f.received, 21);
        assert_eq!(
            f.accepted + f.old_episode + f.out_of_order + f.seq_jumps + f.episode_jumps,
            f.received
        );
        // Episode 3 (first observation), u32::MAX (the forged start), 3 again, 0.
        assert_eq!(f.episodes, 4);
    }

    #[test]
    fn wire_errors_are_counted_by_kind() {
        let (rx, _slot, counters) = receiver();
        let good = payload(0, 1);
        let mut bad = good.clone();
        bad[0] = 9;
        assert!(rx.on_observation(&bad).is_err());
        assert!(rx.on_observation(&good[..good.len() - 3]).is_err());
        // The progress option tag (after header, 4 one-byte varints, pose and gripper) is 7.
        let mut tag = good.clone();
        assert_eq!(tag[2 + 4 + 28 + 4], 0);
        tag[2 + 4 + 28 + 4] = 7;
        assert_eq!(
            rx.on_observation(&tag),
            Err(Rejected::Wire(WireError::Malformed("bad option tag")))
        );
        let mut other = vec![0; wire::observation_max_len(8, 2)];
        let n = wire::encode_observation(&Obs::new(1, 0), 43, 0, &mut other).unwrap();
        assert!(rx.on_observation(&other[..n]).is_err());
        assert!(rx.on_control(&[wire::SCHEMA_VERSION, 2]).is_err());
        let f = counters.snapshot();
        assert_eq!(
            (
                f.wrong_version,
                f.truncated,
                f.malformed,
                f.other_task,
                f.accepted
            ),
            (1, 2, 1, 1, 0)
        );
    }
}
