//! The node: a zenoh session, the input callbacks, the fixed-rate loop thread and the
//! publisher thread, and the handle that stops them.
//!
//! # Threads
//!
//! - **zenoh's threads** run the subscriber callbacks: [`Receiver`] decodes each observation
//!   into scratch storage, checks it and swaps it into the newest-wins [`NewestSlot`]. They
//!   allocate as zenoh pleases (a payload spread over several buffers is copied into one).
//! - **the loop thread** (`rafail-node-loop`) owns the detector. Each tick of the runtime's
//!   [`Runner`] (the task's period on the monotonic [`StdClock`], releases on a fixed grid,
//!   overruns skipped and counted) takes the newest observation out of the slot at release
//!   time, evaluates it (or reports the tick stale), encodes the report (and, once per episode,
//!   the alarm) with postcard into fixed buffers and copies them into the fixed-capacity
//!   [`Outbox`]. After start-up this thread does not allocate: the soak test counts.
//! - **the publisher thread** (`rafail-node-pub`) takes messages out of the outbox, hands them
//!   to zenoh (which allocates), calls the [`Hooks::on_publish`] hook, queues a copy for the
//!   taps, and polls the session's routers and peers to count disconnects and reconnects.
//! - **the taps' thread** (`rafail-node-taps`, only with [`Hooks::taps`]) decodes the published
//!   messages and hands them to the taps ([`crate::tap`]), so no tap delays a publication.
//!
//! A report the publisher has not sent when sixteen newer ones are waiting (1.6 s at 10 Hz) is
//! dropped (`reports_dropped`); alarms have their own queue, are sent first, with zenoh's blocking
//! congestion control and the highest data priority.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rafail::TaskTable;
use rafail::runtime::bundle::Bundle;
use rafail::runtime::clock::StdClock;
use rafail::runtime::engine::Detector;
use rafail::runtime::observation::Observation;
use rafail::runtime::report::{Alarm, TickReport, TickStatus, TickTiming};
use rafail::runtime::schedule::{DeadlineStats, Engine, Runner, Slot};
use zenoh::Wait;
use zenoh::pubsub::Publisher;
use zenoh::qos::{CongestionControl, Priority};

use crate::config::NodeConfig;
use crate::counters::{Counters, bump, raise};
use crate::denials;
use crate::input::Receiver;
use crate::keys::Keys;
use crate::security::Role;
use crate::slot::{EpisodeChange, NewestSlot};
use crate::tap::{TapFeed, Taps, TickRecord};
use crate::wire::{self, ALARM_CAPACITY, AlarmMessage, Faults, Kind, REPORT_CAPACITY};

/// Why the node did not start or stopped badly. The messages say how to fix it.
#[derive(Debug)]
pub enum NodeError {
    /// The model bundle was refused.
    Bundle(String),
    /// The bundle's task is not compiled into this build.
    UnknownTask(String),
    /// The configuration is unusable.
    Config(String),
    /// zenoh refused something (`what` failed).
    Zenoh {
        /// What the node was doing.
        what: &'static str,
        /// zenoh's message.
        message: String,
    },
    /// A node thread panicked or could not be spawned.
    Thread(String),
}

impl core::fmt::Display for NodeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            NodeError::Bundle(m) | NodeError::Config(m) | NodeError::Thread(m) => f.write_str(m),
            NodeError::UnknownTask(task) => write!(
                f,
                "the bundle is for task `{task}`, which is not compiled into this build (compiled: {}) — rebuild with that task or use a bundle of a compiled one",
                rafail::TASKS
                    .iter()
                    .map(|t| t.name)
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            NodeError::Zenoh { what, message } => write!(
                f,
                "zenoh: cannot {what}: {message} — check the endpoints (a client needs a reachable router at --connect; a port in --listen must be free)"
            ),
        }
    }
}

impl std::error::Error for NodeError {}

pub(crate) fn zenoh_error(what: &'static str) -> impl FnOnce(zenoh::Error) -> NodeError {
    move |e| NodeError::Zenoh {
        what,
        message: e.to_string(),
    }
}

/// What the publisher thread tells the [`Hooks::on_publish`] hook about each message it sent.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Summary {
    /// Report or alarm.
    pub kind: Kind,
    /// The episode at that tick.
    pub episode: Option<u32>,
    /// The node's tick.
    pub tick: u64,
    /// The observation's sequence number (the last evaluated one on a stale tick).
    pub seq: u64,
    /// What the tick did.
    pub status: TickStatus,
    /// The latched alarm.
    pub alarm: Option<Alarm>,
    /// The name of the alarm's relationship (empty without an alarm).
    pub relationship: &'static str,
    /// Fault counters at the end of the tick.
    pub faults: Faults,
    /// The tick's timing.
    pub timing: TickTiming,
}

/// Called on the publisher thread after each publication, with the payload sent.
pub type PublishHook = Box<dyn FnMut(&Summary, &[u8]) + Send>;

/// Called on the loop thread after start-up, just before the first tick (`started`), and
/// after the last tick (`finished`): the allocation-counting tests switch their counter on and
/// off here.
#[derive(Clone, Copy, Debug)]
pub struct LoopProbe {
    /// Before the first tick.
    pub started: fn(),
    /// After the last tick.
    pub finished: fn(),
}

/// Optional observers of a running node.
#[derive(Default)]
pub struct Hooks {
    /// See [`PublishHook`].
    pub on_publish: Option<PublishHook>,
    /// See [`LoopProbe`].
    pub loop_probe: Option<LoopProbe>,
    /// Observers of the accepted observations, the reports and the alarms (the live page, the
    /// recorder): see [`crate::tap`].
    pub taps: Taps,
}

impl core::fmt::Debug for Hooks {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Hooks")
            .field("on_publish", &self.on_publish.is_some())
            .field("loop_probe", &self.loop_probe)
            .field("taps", &self.taps.len())
            .finish()
    }
}

/// How a node run ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NodeSummary {
    /// The task.
    pub task: &'static str,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks that evaluated an observation.
    pub evaluated: u64,
    /// The loop's response-time accounting.
    pub deadline: DeadlineStats,
    /// The fault counters at the end.
    pub faults: Faults,
    /// The episode at the end.
    pub episode: Option<u32>,
    /// The latched alarm at the end.
    pub alarm: Option<Alarm>,
    /// Published messages the taps missed: their queue was full, or a tap panicked with
    /// messages still queued (the messages were published; only the live page or the
    /// recording lacks them).
    pub tap_messages_dropped: u64,
}

/// The detector as the loop needs it: the runtime's [`Engine`] plus an episode reset.
/// Implemented for every instantiation of the runtime's [`Detector`].
pub trait EpisodeDetector<const N: usize, const R: usize>:
    Engine<Input = Observation<N, R>, Report = TickReport<R>> + Send + 'static
{
    /// Starts a new episode (clears the latch and the last sequence number).
    fn reset_episode(&mut self);
}

impl<
    const E: usize,
    const R: usize,
    const N: usize,
    const P: usize,
    const K: usize,
    const WMAX: usize,
    const CAT: usize,
    const S: usize,
    const L: usize,
    const ENC: usize,
    const RND: usize,
    const AUX: usize,
> EpisodeDetector<N, R> for Detector<E, R, N, P, K, WMAX, CAT, S, L, ENC, RND, AUX>
{
    fn reset_episode(&mut self) {
        self.reset();
    }
}

// ---------------------------------------------------------------------------------------------
// Outbox: loop thread -> publisher thread.

/// One message waiting in the outbox.
#[derive(Clone, Copy, Debug)]
struct Message {
    summary: Summary,
    len: usize,
    bytes: [u8; REPORT_CAPACITY],
}

/// A fixed ring of messages; pushing into a full ring evicts the oldest.
#[derive(Debug)]
struct Ring<const C: usize> {
    items: [Message; C],
    head: usize,
    len: usize,
}

impl<const C: usize> Ring<C> {
    fn new(empty: Message) -> Self {
        Ring {
            items: [empty; C],
            head: 0,
            len: 0,
        }
    }

    /// Appends; returns whether the oldest message was evicted.
    fn push(&mut self, summary: Summary, bytes: &[u8]) -> bool {
        let evicted = self.len == C;
        if evicted {
            self.head = (self.head + 1) % C;
            self.len -= 1;
        }
        let slot = &mut self.items[(self.head + self.len) % C];
        slot.summary = summary;
        slot.len = bytes.len();
        slot.bytes[..bytes.len()].copy_from_slice(bytes);
        self.len += 1;
        evicted
    }

    fn pop(&mut self) -> Option<&Message> {
        if self.len == 0 {
            return None;
        }
        let i = self.head;
        self.head = (self.head + 1) % C;
        self.len -= 1;
        Some(&self.items[i])
    }
}

/// Reports the outbox holds: 1.6 s of a 10 Hz task, so that a publisher the scheduler or zenoh
/// holds up for a while (a shared edge machine, a reconnect) catches up without a gap in the
/// report stream; the soak (400 Hz on loaded CI cores) drops reports at 4.
const OUTBOX_REPORTS: usize = 16;
const OUTBOX_ALARMS: usize = 4;

#[derive(Debug)]
struct OutboxInner {
    reports: Ring<OUTBOX_REPORTS>,
    alarms: Ring<OUTBOX_ALARMS>,
    closed: bool,
}

/// The fixed-capacity queue from the loop to the publisher: a mutex (held for a copy of at
/// most [`REPORT_CAPACITY`] bytes) and a condition variable; neither allocates.
#[derive(Debug)]
pub(crate) struct Outbox {
    inner: Mutex<OutboxInner>,
    ready: Condvar,
}

// Returned by value once per message, never stored: boxing the summary would only add an
// allocation.
#[allow(clippy::large_enum_variant)]
enum Popped {
    Message(Summary),
    Empty,
    Closed,
}

impl Outbox {
    fn new() -> Self {
        let empty = Message {
            summary: Summary {
                kind: Kind::Report,
                episode: None,
                tick: 0,
                seq: 0,
                status: TickStatus::NoModel,
                alarm: None,
                relationship: "",
                faults: Faults::default(),
                timing: TickTiming::default(),
            },
            len: 0,
            bytes: [0; REPORT_CAPACITY],
        };
        Outbox {
            inner: Mutex::new(OutboxInner {
                reports: Ring::new(empty),
                alarms: Ring::new(empty),
                closed: false,
            }),
            ready: Condvar::new(),
        }
    }

    /// Queues a message; returns whether an older one was evicted.
    fn push(&self, summary: Summary, bytes: &[u8]) -> bool {
        let mut inner = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        let evicted = match summary.kind {
            Kind::Alarm => inner.alarms.push(summary, bytes),
            _ => inner.reports.push(summary, bytes),
        };
        drop(inner);
        self.ready.notify_one();
        evicted
    }

    fn close(&self) {
        self.inner
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .closed = true;
        self.ready.notify_one();
    }

    /// The next message (alarms first) copied into `out`, waiting at most `timeout`.
    fn pop(&self, out: &mut Vec<u8>, timeout: Duration) -> Popped {
        let mut inner = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        let deadline = Instant::now() + timeout;
        loop {
            let inner_ref = &mut *inner;
            if let Some(m) = inner_ref.alarms.pop().or_else(|| inner_ref.reports.pop()) {
                out.clear();
                out.extend_from_slice(&m.bytes[..m.len]);
                return Popped::Message(m.summary);
            }
            if inner.closed {
                return Popped::Closed;
            }
            let now = Instant::now();
            if now >= deadline {
                return Popped::Empty;
            }
            inner = self
                .ready
                .wait_timeout(inner, deadline - now)
                .unwrap_or_else(PoisonError::into_inner)
                .0;
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The loop.

/// The runtime [`Engine`] the loop ticks: takes the newest observation from the slot at
/// release time, applies episode changes, counts stale ticks, evaluates.
struct LoopEngine<D, const N: usize, const R: usize> {
    detector: Box<D>,
    slot: Arc<NewestSlot<Observation<N, R>>>,
    front: Box<Observation<N, R>>,
    counters: Arc<Counters>,
    episode: Option<u32>,
    episode_changed: bool,
    stale_after: u64,
    streak: u64,
}

impl<D: EpisodeDetector<N, R>, const N: usize, const R: usize> Engine for LoopEngine<D, N, R> {
    type Input = ();
    type Report = TickReport<R>;

    fn evaluate(&mut self, _: Option<&()>, slot: Slot) {
        let taken = self.slot.take(&mut self.front);
        self.episode_changed = false;
        if let Some(change) = taken.change {
            self.detector.reset_episode();
            self.episode = match change {
                EpisodeChange::Start(e) => Some(e),
                EpisodeChange::Reset => None,
            };
            self.episode_changed = true;
            self.streak = 0;
        }
        if taken.fresh {
            self.streak = 0;
        } else if self.episode.is_some() {
            bump(&self.counters.stale_ticks);
            self.streak += 1;
            if self.streak == self.stale_after {
                bump(&self.counters.stale_gaps);
            }
        }
        self.counters
            .stale_streak
            .store(self.streak, Ordering::Relaxed);
        let input = if taken.fresh {
            Some(&*self.front)
        } else {
            None
        };
        self.detector.evaluate(input, slot);
    }

    fn finish(&mut self, timing: TickTiming) -> &TickReport<R> {
        self.detector.finish(timing)
    }
}

/// What the loop thread needs.
struct LoopContext<D, const N: usize, const R: usize> {
    engine: LoopEngine<D, N, R>,
    task: &'static TaskTable,
    period_ns: u64,
    max_ticks: Option<u64>,
    stop: Arc<AtomicBool>,
    outbox: Arc<Outbox>,
    probe: Option<LoopProbe>,
}

/// Closes the outbox when dropped: at the loop's end, and when the loop unwinds, so that the
/// publisher thread (and with it the taps' thread) stops either way.
struct CloseOnDrop(Arc<Outbox>);

impl Drop for CloseOnDrop {
    fn drop(&mut self) {
        self.0.close();
    }
}

fn run_loop<D: EpisodeDetector<N, R>, const N: usize, const R: usize>(
    mut ctx: LoopContext<D, N, R>,
) -> NodeSummary {
    let task = ctx.task;
    let counters = ctx.engine.counters.clone();
    let deadline_ns = task.budget.deadline_ns.min(ctx.period_ns);
    let mut report_buf = [0_u8; REPORT_CAPACITY];
    let mut alarm_buf = [0_u8; ALARM_CAPACITY];
    let mut alarm_sent = false;
    let mut ticks = 0_u64;
    let mut evaluated = 0_u64;
    let mut last = TickReport::<R>::default();
    let mut runner = Runner::new(StdClock::new(), ctx.period_ns, deadline_ns);
    let closer = CloseOnDrop(ctx.outbox.clone());
    if let Some(probe) = ctx.probe {
        (probe.started)();
    }
    while !ctx.stop.load(Ordering::Acquire) && ctx.max_ticks.is_none_or(|max| ticks < max) {
        let report = *runner.tick(&mut ctx.engine, None);
        ticks += 1;
        evaluated += u64::from(report.status == TickStatus::Evaluated);
        counters
            .deadline_misses
            .store(runner.stats().misses, Ordering::Relaxed);
        if ctx.engine.episode_changed {
            alarm_sent = false;
        }
        let episode = ctx.engine.episode;
        let faults = counters.snapshot();
        let relationship = report
            .alarm
            .and_then(|a| task.relationships.get(usize::from(a.relationship)))
            .map_or("", |r| r.name);
        let mut summary = Summary {
            kind: Kind::Report,
            episode,
            tick: report.tick,
            seq: report.seq,
            status: report.status,
            alarm: report.alarm,
            relationship,
            faults,
            timing: report.timing,
        };
        // The encoders cannot fail: the buffers are sized for the engine's limits.
        if let Some(alarm) = report.alarm
            && !alarm_sent
        {
            let message = AlarmMessage {
                task_hash: task.spec_hash,
                episode,
                alarm,
                stamp_ns: if ctx.engine.front.seq == alarm.seq {
                    ctx.engine.front.stamp_ns
                } else {
                    0
                },
                relationship,
            };
            if let Ok(n) = wire::encode_alarm(&message, &mut alarm_buf) {
                summary.kind = Kind::Alarm;
                if ctx.outbox.push(summary, &alarm_buf[..n]) {
                    bump(&counters.reports_dropped);
                }
                summary.kind = Kind::Report;
            }
            alarm_sent = true;
        }
        if let Ok(n) =
            wire::encode_report(task.spec_hash, episode, &report, &faults, &mut report_buf)
            && ctx.outbox.push(summary, &report_buf[..n])
        {
            bump(&counters.reports_dropped);
        }
        last = report;
    }
    if let Some(probe) = ctx.probe {
        (probe.finished)();
    }
    drop(closer);
    NodeSummary {
        task: task.name,
        ticks,
        evaluated,
        deadline: *runner.stats(),
        faults: counters.snapshot(),
        episode: ctx.engine.episode,
        alarm: last.alarm,
        tap_messages_dropped: 0,
    }
}

// ---------------------------------------------------------------------------------------------
// The publisher thread.

struct PublisherContext {
    session: zenoh::Session,
    reports: Publisher<'static>,
    alarms: Publisher<'static>,
    outbox: Arc<Outbox>,
    counters: Arc<Counters>,
    hook: Option<PublishHook>,
    /// The taps' thread, when there are taps.
    taps: Option<TapFeed>,
    /// Whether an access-control list runs, whose drops the thread reads ([`denials`]).
    access_controlled: bool,
}

/// How often the publisher thread reads zenoh's access-control drop count.
const DENIALS_PERIOD: Duration = Duration::from_secs(1);

fn links(session: &zenoh::Session) -> usize {
    let info = session.info();
    info.routers_zid().wait().count() + info.peers_zid().wait().count()
}

/// The publisher thread; returns how many published messages the taps missed.
fn run_publisher(mut ctx: PublisherContext) -> u64 {
    let mut bytes = Vec::with_capacity(REPORT_CAPACITY);
    let mut connected = links(&ctx.session) > 0;
    let mut lost = false;
    let mut last_poll = Instant::now();
    let mut last_denials = Instant::now();
    loop {
        let popped = ctx.outbox.pop(&mut bytes, Duration::from_millis(50));
        if ctx.access_controlled && last_denials.elapsed() >= DENIALS_PERIOD {
            last_denials = Instant::now();
            if let Some(total) = denials::publications_denied(&ctx.session) {
                raise(&ctx.counters.acl_denied, total);
            }
        }
        if last_poll.elapsed() >= Duration::from_millis(100) {
            last_poll = Instant::now();
            let up = links(&ctx.session) > 0;
            if up && !connected && lost {
                bump(&ctx.counters.reconnects);
            }
            if !up && connected {
                bump(&ctx.counters.disconnects);
                lost = true;
            }
            connected = up;
        }
        let summary = match popped {
            Popped::Message(summary) => summary,
            Popped::Empty => continue,
            Popped::Closed => return ctx.taps.take().map_or(0, TapFeed::finish),
        };
        let publisher = match summary.kind {
            Kind::Alarm => &ctx.alarms,
            _ => &ctx.reports,
        };
        if publisher.put(bytes.as_slice()).wait().is_err() {
            bump(&ctx.counters.publish_errors);
        }
        if let Some(hook) = ctx.hook.as_mut() {
            hook(&summary, &bytes);
        }
        if let Some(feed) = ctx.taps.as_mut() {
            feed.offer(summary.kind, &bytes);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The handle.

/// A running node. Dropping it stops it (like [`Node::stop`], without the summary).
pub struct Node {
    task: &'static TaskTable,
    keys: Keys,
    period_ns: u64,
    stop: Arc<AtomicBool>,
    counters: Arc<Counters>,
    session: zenoh::Session,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    alarm_matching: Publisher<'static>,
    loop_thread: Option<JoinHandle<NodeSummary>>,
    publisher_thread: Option<JoinHandle<u64>>,
}

impl core::fmt::Debug for Node {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Node")
            .field("task", &self.task.name)
            .field("keys", &self.keys)
            .field("period_ns", &self.period_ns)
            .finish_non_exhaustive()
    }
}

impl Node {
    /// Starts a node for the model bundle `model` (the bundle's task must be compiled in):
    /// opens the zenoh session, subscribes to `.../obs` and `.../control`, starts the loop
    /// and publisher threads.
    pub fn start(model: &[u8], config: &NodeConfig, hooks: Hooks) -> Result<Node, NodeError> {
        config
            .validate()
            .map_err(|e| NodeError::Config(e.to_string()))?;
        let bundle = Bundle::from_bytes(model).map_err(|e| NodeError::Bundle(e.to_string()))?;
        let task = bundle.task.clone();
        drop(bundle);
        rafail::with_task!(task.as_str(), t => {
            let mut detector = t::Detector::boxed(&t::TASK)
                .map_err(|e| NodeError::Bundle(e.to_string()))?;
            detector.load(model).map_err(|e| NodeError::Bundle(e.to_string()))?;
            start_typed::<t::Detector, { t::OBSERVATION_POINTS }, { t::RELATIONSHIPS }>(
                detector, &t::TASK, config, hooks,
            )
        }, _ => Err(NodeError::UnknownTask(task)))
    }

    /// What a node with `model` and `config` would enforce, in words, after every check
    /// [`Node::start`] makes short of opening the session (the bundle, the configuration, the
    /// certificate and account files): `rafail node --check-config`.
    pub fn check_config(model: &[u8], config: &NodeConfig) -> Result<String, NodeError> {
        let bad = |e: crate::config::ConfigError| NodeError::Config(e.to_string());
        config.validate().map_err(bad)?;
        let bundle = Bundle::from_bytes(model).map_err(|e| NodeError::Bundle(e.to_string()))?;
        let task = rafail::task(&bundle.task)
            .ok_or_else(|| NodeError::UnknownTask(bundle.task.clone()))?;
        let keys =
            Keys::new(&config.robot, task.name).map_err(|e| NodeError::Config(e.to_string()))?;
        let zenoh = config
            .zenoh
            .to_zenoh_secured(&config.security, Role::Node, &keys)
            .map_err(bad)?;
        let get = |key: &str| {
            zenoh
                .get_json(key)
                .unwrap_or_else(|_| "(zenoh's default)".to_owned())
        };
        Ok(format!(
            "task {} (spec hash {:#018x}); keys {}, {}, {}, {}\nzenoh: mode {}, listen {}, connect {}, multicast scouting {}\n{}",
            task.name,
            task.spec_hash,
            keys.obs,
            keys.control,
            keys.report,
            keys.alarm,
            match get("mode").as_str() {
                "null" => "peer (zenoh's default)".to_owned(),
                mode => mode.to_owned(),
            },
            get("listen/endpoints"),
            get("connect/endpoints"),
            get("scouting/multicast/enabled"),
            config.security.describe(Role::Node, &keys)
        ))
    }

    /// The task.
    pub fn task(&self) -> &'static TaskTable {
        self.task
    }

    /// The key expressions.
    pub fn keys(&self) -> &Keys {
        &self.keys
    }

    /// The loop's period.
    pub fn period(&self) -> Duration {
        Duration::from_nanos(self.period_ns)
    }

    /// The fault counters now.
    pub fn faults(&self) -> Faults {
        self.counters.snapshot()
    }

    /// Whether any subscriber of `.../alarm` is known to the node's session (a monitor that
    /// just subscribed is not seen at once).
    pub fn alarm_has_subscribers(&self) -> bool {
        self.alarm_matching
            .matching_status()
            .wait()
            .is_ok_and(|s| s.matching())
    }

    /// Whether the loop has ended (after `max_ticks`).
    pub fn is_finished(&self) -> bool {
        self.loop_thread
            .as_ref()
            .is_none_or(JoinHandle::is_finished)
    }

    /// Waits until the loop ends by itself (`max_ticks`), then shuts down.
    pub fn wait(mut self) -> Result<NodeSummary, NodeError> {
        self.shutdown()
    }

    /// Stops the loop after its current tick, flushes the outbox, closes the session.
    pub fn stop(mut self) -> Result<NodeSummary, NodeError> {
        self.stop.store(true, Ordering::Release);
        self.shutdown()
    }

    fn shutdown(&mut self) -> Result<NodeSummary, NodeError> {
        let summary = match self.loop_thread.take() {
            Some(thread) => thread
                .join()
                .map_err(|_| NodeError::Thread("the node loop panicked".to_owned()))?,
            None => return Err(NodeError::Thread("the node was already stopped".to_owned())),
        };
        let tap_messages_dropped = match self.publisher_thread.take() {
            Some(thread) => thread
                .join()
                .map_err(|_| NodeError::Thread("the publisher thread panicked".to_owned()))?,
            None => 0,
        };
        for subscriber in self.subscribers.drain(..) {
            let _ = subscriber.undeclare().wait();
        }
        let _ = self.session.close().wait();
        Ok(NodeSummary {
            faults: self.counters.snapshot(),
            tap_messages_dropped,
            ..summary
        })
    }
}

impl Drop for Node {
    fn drop(&mut self) {
        if self.loop_thread.is_some() {
            self.stop.store(true, Ordering::Release);
            let _ = self.shutdown();
        }
    }
}

fn start_typed<D: EpisodeDetector<N, R>, const N: usize, const R: usize>(
    detector: Box<D>,
    task: &'static TaskTable,
    config: &NodeConfig,
    hooks: Hooks,
) -> Result<Node, NodeError> {
    let keys = Keys::new(&config.robot, task.name).map_err(|e| NodeError::Config(e.to_string()))?;
    let period_ns = match config.timing.rate_hz {
        Some(rate) => ((1e9 / rate).round() as u64).max(1),
        None => task.period_ns,
    };
    let zenoh_config = config
        .zenoh
        .to_zenoh_secured(&config.security, Role::Node, &keys)
        .map_err(|e| NodeError::Config(e.to_string()))?;
    let session = zenoh::open(zenoh_config)
        .wait()
        .map_err(zenoh_error("open the session"))?;
    let counters = Arc::new(Counters::default());
    let slot = Arc::new(NewestSlot::new(Box::<Observation<N, R>>::default()));
    for tap in &hooks.taps {
        tap.start(task);
    }
    let receiver = Arc::new(
        Receiver::new(task.spec_hash, counters.clone(), slot.clone()).with_taps(hooks.taps.clone()),
    );
    let mut subscribers = Vec::new();
    let rx = receiver.clone();
    subscribers.push(
        session
            .declare_subscriber(keys.obs.clone())
            .callback(move |sample| {
                let payload = sample.payload().to_bytes();
                let _ = rx.on_observation(&payload);
            })
            .wait()
            .map_err(zenoh_error("subscribe to the observations"))?,
    );
    let rx = receiver;
    subscribers.push(
        session
            .declare_subscriber(keys.control.clone())
            .callback(move |sample| {
                let payload = sample.payload().to_bytes();
                let _ = rx.on_control(&payload);
            })
            .wait()
            .map_err(zenoh_error("subscribe to the control key"))?,
    );
    let reports = session
        .declare_publisher(keys.report.clone())
        .congestion_control(CongestionControl::Drop)
        .priority(Priority::Data)
        .wait()
        .map_err(zenoh_error("declare the report publisher"))?;
    let alarms = session
        .declare_publisher(keys.alarm.clone())
        .congestion_control(CongestionControl::Block)
        .priority(Priority::DataHigh)
        .express(true)
        .wait()
        .map_err(zenoh_error("declare the alarm publisher"))?;
    let alarm_matching = session
        .declare_publisher(keys.alarm.clone())
        .wait()
        .map_err(zenoh_error("declare the alarm publisher"))?;
    let outbox = Arc::new(Outbox::new());
    let stop = Arc::new(AtomicBool::new(false));
    let publisher = PublisherContext {
        session: session.clone(),
        reports,
        alarms,
        outbox: outbox.clone(),
        counters: counters.clone(),
        hook: hooks.on_publish,
        taps: TapFeed::start(hooks.taps, TickRecord::from_payload::<R>)
            .map_err(|e| NodeError::Thread(format!("cannot start the taps' thread: {e}")))?,
        access_controlled: config.security.is_authenticated(),
    };
    let publisher_thread = std::thread::Builder::new()
        .name("rafail-node-pub".to_owned())
        .spawn(move || run_publisher(publisher))
        .map_err(|e| NodeError::Thread(format!("cannot start the publisher thread: {e}")))?;
    let context = LoopContext {
        engine: LoopEngine {
            detector,
            slot,
            front: Box::default(),
            counters: counters.clone(),
            episode: None,
            episode_changed: false,
            stale_after: u64::from(config.timing.stale_after_ticks),
            streak: 0,
        },
        task,
        period_ns,
        max_ticks: config.timing.max_ticks,
        stop: stop.clone(),
        outbox: outbox.clone(),
        probe: hooks.loop_probe,
    };
    let loop_thread = match std::thread::Builder::new()
        .name("rafail-node-loop".to_owned())
        .spawn(move || run_loop(context))
    {
        Ok(thread) => thread,
        Err(e) => {
            outbox.close();
            let _ = publisher_thread.join();
            return Err(NodeError::Thread(format!(
                "cannot start the loop thread: {e}"
            )));
        }
    };
    Ok(Node {
        task,
        keys,
        period_ns,
        stop,
        counters,
        session,
        subscribers,
        alarm_matching,
        loop_thread: Some(loop_thread),
        publisher_thread: Some(publisher_thread),
    })
}
