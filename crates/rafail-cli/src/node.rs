//! `rafail node` (the detector as a zenoh node beside the policy: observations in, tick reports
//! and alarms out) and `rafail replay` (a stored episode published as live observations, to try
//! a node end to end on one machine). Thin over the `rafail-node` crate.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use rafail_node::config::{Mode, NodeConfig};
use rafail_node::record::RecorderTap;
use rafail_node::replay::{FaultPlan, Labels, ReplayConfig};
use rafail_node::wire::{Faults, Kind};
use rafail_node::{Hooks, LiveView, Node, NodeError, Summary};

use crate::fail;

/// `println!` that never panics: node and replay keep SIGPIPE ignored (they hold sockets), so
/// a closed standard output (`rafail node ... | head -1`) is an error to drop, not a panic.
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout(), $($arg)*);
    }};
}

/// `print!` that never panics (see `say!`).
macro_rules! say_raw {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = write!(std::io::stdout(), $($arg)*);
    }};
}

/// How to join the zenoh network (flags override the `--config` file).
#[derive(Debug, clap::Args)]
pub struct ZenohArgs {
    /// Robot name: the keys are rafail/<robot>/<task>/{obs,control,report,alarm}.
    #[arg(long)]
    pub robot: Option<String>,
    /// zenoh mode: `peer` (default) or `client` (through a router).
    #[arg(long, value_parser = ["peer", "client"])]
    pub mode: Option<String>,
    /// Endpoint to listen on, e.g. tcp/0.0.0.0:7447 or tls/0.0.0.0:7447 (repeatable; default:
    /// a random loopback port).
    #[arg(long)]
    pub listen: Vec<String>,
    /// Endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; a router in client mode).
    #[arg(long)]
    pub connect: Vec<String>,
    /// UDP multicast scouting `on` or `off` (default: off under `[security] mode = "none"`,
    /// else zenoh's, on).
    #[arg(long, value_parser = ["on", "off"])]
    pub multicast_scouting: Option<String>,
    /// A zenoh JSON5 configuration file to start from (the flags above override it).
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
}

impl ZenohArgs {
    /// Applies the flags on top of `config`.
    fn apply(&self, config: &mut NodeConfig) {
        if let Some(robot) = &self.robot {
            config.robot.clone_from(robot);
        }
        let z = &mut config.zenoh;
        if let Some(mode) = self.mode.as_deref().and_then(Mode::from_name) {
            z.mode = Some(mode);
        }
        if !self.listen.is_empty() {
            z.listen.clone_from(&self.listen);
        }
        if !self.connect.is_empty() {
            z.connect.clone_from(&self.connect);
        }
        if let Some(on) = &self.multicast_scouting {
            z.multicast_scouting = Some(on == "on");
        }
        if let Some(file) = &self.zenoh_config {
            z.config_file = Some(file.clone());
        }
    }
}

fn load_config(path: Option<&Path>) -> Result<NodeConfig, String> {
    match path {
        Some(path) => NodeConfig::from_file(path).map_err(|e| e.to_string()),
        None => Ok(NodeConfig::default()),
    }
}

/// Options of `rafail node`.
#[derive(Debug, clap::Args)]
pub struct NodeArgs {
    /// Model bundle; its task must be compiled into this build.
    #[arg(long)]
    pub model: PathBuf,
    /// Node configuration (TOML: robot, [zenoh], [loop]); the flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// Loop rate in Hz (default: the task's; faster only for accelerated tests; 0.1 to 10000).
    #[arg(long, allow_negative_numbers = true)]
    pub rate_hz: Option<f64>,
    /// Ticks without a new observation that count as one stale gap.
    #[arg(long, allow_negative_numbers = true)]
    pub stale_after_ticks: Option<u32>,
    /// Stop after this many ticks (default: run until killed).
    #[arg(long)]
    pub max_ticks: Option<u64>,
    /// Print one line per tick report.
    #[arg(long)]
    pub verbose: bool,
    /// Check the model and configuration (certificates and account files included), print
    /// what the node would enforce (endpoints, authentication, who may publish and subscribe)
    /// and exit without opening a session.
    #[arg(long)]
    pub check_config: bool,
    /// Serve the operator's live page on this address (e.g. 127.0.0.1:8080; off by default):
    /// scores against thresholds, importance and gate, progress, the alarm, faults, deadline
    /// statistics and the latest pair clouds, updated every tick. Read-only, unauthenticated:
    /// keep it on loopback or behind an authenticating proxy.
    #[arg(long, value_name = "ADDR")]
    pub http: Option<std::net::SocketAddr>,
    /// Record every accepted observation (points per entity), tick report and alarm to this
    /// MCAP file, which Foxglove opens (`rafail replay --mcap` plays it back).
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<PathBuf>,
    /// Replace an existing --record file.
    #[arg(long)]
    pub force: bool,
}

/// Fault counters worth a line when they grow.
fn problems(f: &Faults) -> [(&'static str, u64); 16] {
    [
        ("truncated", f.truncated),
        ("malformed", f.malformed),
        ("wrong_version", f.wrong_version),
        ("other_task", f.other_task),
        ("duplicate", f.duplicate),
        ("out_of_order", f.out_of_order),
        ("old_episode", f.old_episode),
        ("seq_jumps", f.seq_jumps),
        ("episode_jumps", f.episode_jumps),
        ("resyncs", f.resyncs),
        ("acl_denied", f.acl_denied),
        ("points_dropped", f.points_dropped),
        ("stale_gaps", f.stale_gaps),
        ("disconnects", f.disconnects),
        ("reconnects", f.reconnects),
        ("reports_dropped", f.reports_dropped),
    ]
}

fn faults_line(f: &Faults) -> String {
    let mut parts = vec![
        format!("received {}", f.received),
        format!("accepted {}", f.accepted),
        format!("overwritten {}", f.overwritten),
        format!("stale ticks {}", f.stale_ticks),
        format!("episodes {}", f.episodes),
        format!("deadline misses {}", f.deadline_misses),
    ];
    parts.extend(
        problems(f)
            .iter()
            .filter(|(_, n)| *n > 0)
            .map(|(name, n)| format!("{name} {n}")),
    );
    parts.join(", ")
}

/// The publisher-thread hook of `rafail node`: episode starts, alarms, growing fault
/// counters, and with `verbose` every report.
fn printer(verbose: bool, console: ConsoleLine) -> impl FnMut(&Summary, &[u8]) + Send {
    let mut episode = None;
    let mut seen = Faults::default();
    move |s: &Summary, _payload: &[u8]| {
        // Shadows the module's `say!`: the publisher thread must never block on stdout.
        macro_rules! say {
            ($($arg:tt)*) => { console.send(format!($($arg)*)) };
        }
        if s.episode != episode {
            match s.episode {
                Some(e) => say!("episode {e}: started"),
                None => say!("episode reset"),
            }
            episode = s.episode;
        }
        match s.kind {
            Kind::Alarm => {
                if let Some(a) = s.alarm {
                    say!(
                        "episode {}: FAILURE at seq {} (relationship {}, score/threshold {:.2}; node tick {})",
                        s.episode.map_or("-".to_owned(), |e| e.to_string()),
                        a.seq,
                        s.relationship,
                        a.ratio,
                        a.tick
                    );
                }
            }
            _ => {
                let before = problems(&seen);
                let grown: Vec<String> = problems(&s.faults)
                    .iter()
                    .zip(before)
                    .filter(|(now, before)| now.1 > before.1)
                    .map(|(now, _)| format!("{} {}", now.0, now.1))
                    .collect();
                if !grown.is_empty() {
                    say!("faults: {}", grown.join(", "));
                }
                seen = s.faults;
                if verbose {
                    say!(
                        "tick {} episode {} seq {} {:?}{} ({} us)",
                        s.tick,
                        s.episode.map_or("-".to_owned(), |e| e.to_string()),
                        s.seq,
                        s.status,
                        s.alarm.map_or(String::new(), |a| format!(
                            " alarm seq {} {}",
                            a.seq, s.relationship
                        )),
                        s.timing.compute_ns() / 1_000
                    );
                }
            }
        }
    }
}

/// Lines queued for the node's stdout thread. The printer runs on the node's publisher thread:
/// a terminal or pipe that nobody reads would block it there, and with it the publication of
/// reports and alarms; queued, a full queue drops the line instead (counted, and said once the
/// output moves again).
#[derive(Clone)]
struct ConsoleLine {
    queue: std::sync::mpsc::SyncSender<String>,
    dropped: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl ConsoleLine {
    fn send(&self, line: String) {
        if self.queue.try_send(line).is_err() {
            self.dropped
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
    }
}

/// Lines the stdout thread may hold before dropping them.
const CONSOLE_LINES: usize = 1024;

/// Starts the thread that writes queued lines to stdout; it ends when every sender is gone.
fn console() -> (ConsoleLine, std::thread::JoinHandle<()>) {
    let (queue, lines) = std::sync::mpsc::sync_channel::<String>(CONSOLE_LINES);
    let dropped = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let counted = dropped.clone();
    let writer = std::thread::spawn(move || {
        let mut said = 0;
        for line in lines {
            let now = counted.load(std::sync::atomic::Ordering::Relaxed);
            if now > said {
                say!("({} lines dropped: the output was not read)", now - said);
                said = now;
            }
            say!("{line}");
        }
    });
    (ConsoleLine { queue, dropped }, writer)
}

/// Runs `rafail node`.
pub fn run_node(args: &NodeArgs) -> ExitCode {
    let mut config = match load_config(args.config.as_deref()) {
        Ok(config) => config,
        Err(e) => return fail(&e),
    };
    args.zenoh.apply(&mut config);
    if args.rate_hz.is_some() {
        config.timing.rate_hz = args.rate_hz;
    }
    if let Some(n) = args.stale_after_ticks {
        config.timing.stale_after_ticks = n;
    }
    if args.max_ticks.is_some() {
        config.timing.max_ticks = args.max_ticks;
    }
    if let Err(e) = config.validate() {
        return fail(&e.to_string());
    }
    let model = match crate::input::read_bounded(
        &args.model,
        crate::input::MAX_MODEL_BYTES,
        "model bundle",
    ) {
        Ok(bytes) => bytes,
        Err(e) => return fail(&e),
    };
    if args.check_config {
        return match Node::check_config(&model, &config) {
            Ok(text) => {
                say_raw!("{text}");
                ExitCode::SUCCESS
            }
            Err(e @ (NodeError::Bundle(_) | NodeError::UnknownTask(_))) => {
                fail(&format!("{}: {e}", args.model.display()))
            }
            Err(e) => fail(&e.to_string()),
        };
    }
    if !config.security.is_authenticated() {
        eprintln!(
            "warning: [security] mode = \"none\": no authentication — any process that reaches this node's endpoints can publish observations, start, reset or silence it and forge alarms; use mode = \"tls\" beside a robot (README: Securing the node)"
        );
    }
    let (console_line, console_writer) = console();
    let mut hooks = Hooks {
        on_publish: Some(Box::new(printer(args.verbose, console_line))),
        ..Hooks::default()
    };
    let view = match args.http.map(serve_page).transpose() {
        Ok(view) => view,
        Err(e) => return fail(&e),
    };
    hooks.taps.extend(view.as_ref().map(LiveView::tap));
    let recorder = match args
        .record
        .as_deref()
        .map(|p| start_recording(p, args.force))
        .transpose()
    {
        Ok(recorder) => recorder,
        Err(e) => return fail(&e),
    };
    hooks.taps.extend(
        recorder
            .iter()
            .map(|r| r.clone() as std::sync::Arc<dyn rafail_node::tap::Tap>),
    );
    let node = match Node::start(&model, &config, hooks) {
        Ok(node) => node,
        Err(e @ (NodeError::Bundle(_) | NodeError::UnknownTask(_))) => {
            return fail(&format!("{}: {e}", args.model.display()));
        }
        Err(e) => return fail(&e.to_string()),
    };
    let task = node.task();
    let keys = node.keys();
    say!(
        "rafail node: task {} (spec hash {:#018x}) at {:.1} Hz; observations on {}, control on {}, reports on {}, alarms on {}",
        task.name,
        task.spec_hash,
        1e9 / node.period().as_nanos() as f64,
        keys.obs,
        keys.control,
        keys.report,
        keys.alarm
    );
    crate::stop::install();
    if config.timing.max_ticks.is_none() {
        say!("running until stopped (Ctrl-C or SIGTERM)");
    }
    while !node.is_finished() && !crate::stop::requested() {
        std::thread::sleep(Duration::from_millis(100));
    }
    let stopped = node.stop();
    // The publisher thread (and its printer) is gone: the queued lines come out first.
    let _ = console_writer.join();
    if let Some(recorder) = &recorder {
        match recorder.finish() {
            Ok(s) => say!(
                "recorded {} observations, {} reports and {} alarm(s) to {} ({:.1} MB{})",
                s.frames,
                s.ticks,
                s.alarms,
                recorder.path().display(),
                s.bytes as f64 / 1e6,
                clause_if_any(s.dropped, "messages dropped: the disk could not keep up")
            ),
            Err(e) => return fail(&e.to_string()),
        }
    }
    match stopped {
        Ok(summary) => {
            say!(
                "stopped after {} ticks ({} evaluated, worst response {:.1} ms); {}{}",
                summary.ticks,
                summary.evaluated,
                summary.deadline.worst_response_ns as f64 / 1e6,
                faults_line(&summary.faults),
                clause_if_any(
                    summary.tap_messages_dropped,
                    "published messages missed by the live page and recorder (their queue was full or a tap failed)"
                )
            );
            ExitCode::SUCCESS
        }
        Err(e) => fail(&e.to_string()),
    }
}

/// `"; {count} {what}"` when `count` is not zero, else nothing: a clause for a closing line.
fn clause_if_any(count: u64, what: &str) -> String {
    if count > 0 {
        format!("; {count} {what}")
    } else {
        String::new()
    }
}

/// Starts the live page on `addr`, warning when anyone off this machine could open it.
fn serve_page(addr: std::net::SocketAddr) -> Result<LiveView, String> {
    let view = LiveView::serve(addr).map_err(|e| e.to_string())?;
    if !addr.ip().is_loopback() {
        eprintln!(
            "warning: --http {addr} is not a loopback address: the live page has no authentication, and anyone who reaches it sees the task's state and point clouds (README: The operator's view)"
        );
    }
    say!("live page on http://{}/", view.local_addr());
    Ok(view)
}

/// Creates the `--record` file (refusing to replace one without `--force`).
fn start_recording(path: &Path, force: bool) -> Result<std::sync::Arc<RecorderTap>, String> {
    crate::output::check_new_file(path, force)?;
    RecorderTap::create(path).map_err(|e| e.to_string())
}

/// Options of `rafail replay`.
#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// Episode store (zarr) to replay from.
    #[arg(long, required_unless_present = "mcap", conflicts_with = "mcap")]
    pub data: Option<PathBuf>,
    /// A recording (`rafail node --record`, `rafail run --record`) to replay instead: each
    /// observation as the node received it, its own importance and progress included.
    #[arg(long, value_name = "FILE.mcap")]
    pub mcap: Option<PathBuf>,
    /// The episode to replay: the store's episode index (default 0), or the recorded episode
    /// id with --mcap (default: the first recorded).
    #[arg(long)]
    pub episode: Option<usize>,
    /// Task of the store (default: the store's `task` attribute).
    #[arg(long)]
    pub task: Option<String>,
    /// Configuration (TOML) to take the robot, [zenoh] and [security] settings from (the flags
    /// override it); under `tls` its certificate is the replay's own (a policy identity), its
    /// `nodes` the identities whose reports and alarms it takes.
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// Importance and progress: `estimator` (none sent; the node's estimator), `store` (the
    /// store's ground truth) or `policy` (the learned policy's heads recorded by `rafail sim
    /// --policy`), as `rafail run --labels`.
    #[arg(long, default_value = "estimator", value_parser = ["estimator", "store", "policy"])]
    pub labels: String,
    /// Observations per second (default: the task's rate).
    #[arg(long, allow_negative_numbers = true)]
    pub rate_hz: Option<f64>,
    /// Episode id sent to the node (default: the store's episode index).
    #[arg(long)]
    pub episode_id: Option<u32>,
    /// Wait for the node's report of each observation before sending the next (none is ever
    /// overwritten; for comparing with `rafail run` on a busy machine).
    #[arg(long)]
    pub lockstep: bool,
    /// Seconds to wait for the node to subscribe and to acknowledge.
    #[arg(long, default_value_t = 10.0)]
    pub wait_s: f64,
    /// Faults to inject into the observations, to try a node under a bad link:
    /// `drop=P,duplicate=P,reorder=P,truncate=P,corrupt=P` (any subset, probabilities per
    /// observation; the last observation is always sent intact).
    #[arg(long)]
    pub faults: Option<String>,
    /// Seed of the fault draws (the same seed, the same faults).
    #[arg(long, default_value_t = 0)]
    pub faults_seed: u64,
}

/// Runs `rafail replay`.
pub fn run_replay(args: &ReplayArgs) -> ExitCode {
    let mut node_config = match load_config(args.config.as_deref()) {
        Ok(config) => config,
        Err(e) => return fail(&e),
    };
    // The replay connects to the node: a --listen from the node's own file is not its own.
    if args.config.is_some() && args.zenoh.listen.is_empty() {
        node_config.zenoh.listen.clear();
    }
    args.zenoh.apply(&mut node_config);
    if !(args.wait_s.is_finite() && args.wait_s > 0.0) {
        return fail(&format!("--wait-s {}: must be above 0", args.wait_s));
    }
    let faults = match args
        .faults
        .as_deref()
        .map(|f| FaultPlan::parse(f, args.faults_seed))
    {
        Some(Ok(plan)) => Some(plan),
        Some(Err(e)) => return fail(&e.to_string()),
        None => None,
    };
    let config = ReplayConfig {
        faults,
        robot: node_config.robot,
        zenoh: node_config.zenoh,
        security: node_config.security,
        rate_hz: args.rate_hz,
        labels: Labels::from_name(&args.labels).unwrap_or_default(),
        episode_id: args.episode_id,
        lockstep: args.lockstep,
        wait_for_node: Duration::from_secs_f64(args.wait_s),
    };
    let (source, replayed) = match (&args.data, &args.mcap) {
        (Some(data), _) => (
            data,
            rafail_node::replay::replay(
                data,
                args.episode.unwrap_or(0),
                args.task.as_deref(),
                &config,
            ),
        ),
        (None, Some(mcap)) => {
            let episode = match args.episode.map(u32::try_from).transpose() {
                Ok(episode) => episode,
                Err(_) => return fail("--episode: a recorded episode id is at most 4294967295"),
            };
            (
                mcap,
                rafail_node::replay::replay_recording(mcap, episode, &config),
            )
        }
        (None, None) => return fail("give --data STORE or --mcap FILE"),
    };
    let outcome = match replayed {
        Ok(outcome) => outcome,
        Err(e) => return fail(&e.to_string()),
    };
    say!(
        "replayed episode {} of {} ({} steps, task {}) as node episode {}",
        outcome.store_episode,
        source.display(),
        outcome.steps,
        outcome.task,
        outcome.episode_id
    );
    if let Some(f) = &outcome.node_faults {
        say!("node: {}", faults_line(f));
    }
    if config.faults.is_some() {
        let i = outcome.injected;
        say!(
            "injected: {} dropped, {} duplicated, {} reordered, {} truncated, {} corrupted",
            i.dropped,
            i.duplicated,
            i.reordered,
            i.truncated,
            i.corrupted
        );
    }
    if outcome.timeouts > 0 {
        say!(
            "warning: {} acknowledgement(s) from the node timed out",
            outcome.timeouts
        );
    }
    if !outcome.completed {
        return fail(&format!(
            "the node did not report the episode's last observation within {} s — is it overloaded, or another node on the same keys?",
            args.wait_s
        ));
    }
    say!("episode {}: {}", outcome.store_episode, outcome.verdict());
    ExitCode::SUCCESS
}
