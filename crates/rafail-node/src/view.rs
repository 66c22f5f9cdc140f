//! The operator's live page (`rafail node --http ADDR`): one page, embedded in the binary, that
//! shows per relationship its score against its threshold over the last 30 s, its importance
//! and whether the gate lets it through, the progress, the episode, the alarm banner, the fault
//! counters, the deadline statistics and the latest pair clouds.
//!
//! # Where the data comes from
//! [`LiveView`] is a [`Tap`]: it is given accepted observations on zenoh's receiving threads
//! and published reports and alarms on the taps' thread, copies them into its own state
//! under a mutex held for a copy, and wakes the page's connections. The detector's loop never
//! sees it; a slow or absent browser costs the loop nothing (a connection that cannot keep up
//! is sent a fresh snapshot, and one that stops reading is closed after [`WRITE_TIMEOUT`]).
//!
//! # HTTP
//! A deliberately small HTTP/1.1 server on `std::net` (GET only; the request head bounded to
//! [`MAX_REQUEST_BYTES`] and [`READ_TIMEOUT`]; at most [`MAX_CONNECTIONS`] at once, the next one
//! answered 503): the page needs four routes and no request body, and a few hundred lines that
//! refuse everything else are easier to trust beside a robot than a framework. Routes:
//!
//! | path | what |
//! |---|---|
//! | `/` | the page (`web/index.html`) |
//! | `/app.js`, `/style.css` | its script and style (no library) |
//! | `/state` | the current state as one JSON document (what a new connection is sent first) |
//! | `/events` | Server-Sent Events: `snapshot` on connect; per tick `tick` (its history entry) and `latest` (the full report with faults and deadline statistics); `cloud` and `alarm` when they change |
//!
//! The page is read-only: nothing it can send commands the node. It is served without
//! authentication, so it binds to loopback unless told otherwise (the CLI warns on any other
//! address: anyone who reaches it sees the scene's points).

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use rafail::TaskTable;
use rafail::runtime::report::{Alarm, RelationshipReport, Source, TickStatus};
use rafail::runtime::tables::GateMode;
use serde::Serialize;
use serde_json::json;

use crate::tap::{AlarmRecord, FrameTap, Tap, TickRecord};

/// How much history the page is given.
pub const HISTORY: Duration = Duration::from_secs(30);
/// Points of the latest observation kept for the page (every k-th point beyond this).
pub const MAX_CLOUD_POINTS: usize = 2048;
/// Connections served at once (the page holds one; a test or a second operator more).
pub const MAX_CONNECTIONS: usize = 16;
/// Bytes of a request head (request line and headers) read at most.
pub const MAX_REQUEST_BYTES: usize = 8 * 1024;
/// How long a connection may take to send its request head.
pub const READ_TIMEOUT: Duration = Duration::from_secs(5);
/// How long a write may block before the connection is closed.
pub const WRITE_TIMEOUT: Duration = Duration::from_secs(2);
/// A comment line on an idle event stream, so proxies and browsers keep it open.
const KEEPALIVE: Duration = Duration::from_secs(15);

const INDEX_HTML: &str = include_str!("../web/index.html");
const APP_JS: &str = include_str!("../web/app.js");
const STYLE_CSS: &str = include_str!("../web/style.css");

/// Why the page could not be served.
#[derive(Debug)]
pub struct ViewError(pub String);

impl core::fmt::Display for ViewError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for ViewError {}

// ---------------------------------------------------------------------------------------------
// State.

/// One tick of the history, as the traces draw it.
#[derive(Clone, Debug, Serialize)]
struct TickEntry {
    /// Wall-clock time of publication, ms since the Unix epoch.
    t_ms: u64,
    episode: Option<u32>,
    tick: u64,
    seq: u64,
    status: TickStatus,
    progress: f32,
    progress_source: Source,
    importance_source: Source,
    relationships: Vec<RelationshipReport>,
    alarm: Option<Alarm>,
}

/// The newest tick in full: what the page's summary and tables show.
#[derive(Clone, Debug, Serialize)]
struct Latest {
    t_ms: u64,
    #[serde(flatten)]
    record: TickRecord,
}

/// The latest observation's points, flattened.
#[derive(Clone, Debug, Default, Serialize)]
struct Cloud {
    seq: u64,
    episode: Option<u32>,
    /// x, y, z per point.
    xyz: Vec<f32>,
    /// Entity index per point (255 background).
    entity: Vec<u8>,
    /// Points in the observation before thinning.
    total: usize,
}

#[derive(Clone, Debug, Serialize)]
struct AlarmEntry {
    /// Wall-clock time the node published it, ms since the Unix epoch.
    t_ms: u64,
    #[serde(flatten)]
    record: AlarmRecord,
}

/// Response times over every tick the view was given.
#[derive(Clone, Copy, Debug, Default, Serialize)]
struct DeadlineView {
    deadline_ns: u64,
    ticks: u64,
    missed: u64,
    worst_response_ns: u64,
    mean_response_ns: f64,
    worst_compute_ns: u64,
}

impl DeadlineView {
    fn add(&mut self, tick: &TickRecord) {
        let response = tick.timing.end_ns.saturating_sub(tick.timing.release_ns);
        let compute = tick.timing.end_ns.saturating_sub(tick.timing.start_ns);
        self.ticks += 1;
        self.missed += u64::from(tick.timing.missed);
        self.worst_response_ns = self.worst_response_ns.max(response);
        self.worst_compute_ns = self.worst_compute_ns.max(compute);
        self.mean_response_ns += (response as f64 - self.mean_response_ns) / self.ticks as f64;
    }
}

#[derive(Debug, Default)]
struct ViewState {
    task: Option<&'static TaskTable>,
    /// The last [`HISTORY`] of ticks, each with its index in the stream.
    ticks: VecDeque<(u64, TickEntry)>,
    /// Index of the next tick.
    next_tick: u64,
    latest: Option<Latest>,
    capacity: usize,
    cloud: Cloud,
    cloud_version: u64,
    alarm: Option<AlarmEntry>,
    alarm_version: u64,
    deadline: DeadlineView,
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

fn task_json(task: Option<&'static TaskTable>) -> serde_json::Value {
    let Some(task) = task else {
        return serde_json::Value::Null;
    };
    let gate = match task.detection.gate_mode {
        GateMode::Gate => "gate",
        GateMode::Weight => "weight",
        GateMode::None => "none",
    };
    json!({
        "name": task.name,
        "spec_hash": format!("{:#018x}", task.spec_hash),
        "rate_hz": task.rate_hz,
        "theta_imp": task.detection.theta_imp,
        "gate_mode": gate,
        "combine": task.detection.combine.as_str(),
        "entities": task.entities.iter().map(|e| e.name).collect::<Vec<_>>(),
        "relationships": task.relationships.iter()
            .map(|r| json!({"name": r.name, "a": r.a, "b": r.b}))
            .collect::<Vec<_>>(),
    })
}

impl ViewState {
    fn snapshot(&self) -> serde_json::Value {
        json!({
            "task": task_json(self.task),
            "history_s": HISTORY.as_secs(),
            "ticks": self.ticks.iter().map(|(_, t)| t).collect::<Vec<_>>(),
            "latest": self.latest,
            "cloud": self.cloud,
            "alarm": self.alarm,
            "deadline": self.deadline,
        })
    }

    fn push_tick(&mut self, record: &TickRecord) {
        // A new episode: the banner of the last one's alarm goes.
        if record.episode.is_some()
            && self
                .alarm
                .as_ref()
                .is_some_and(|a| a.record.episode != record.episode)
        {
            self.alarm = None;
            self.alarm_version += 1;
        }
        self.deadline.add(record);
        while self.ticks.len() >= self.capacity.max(1) {
            self.ticks.pop_front();
        }
        let t_ms = now_ms();
        let entry = TickEntry {
            t_ms,
            episode: record.episode,
            tick: record.tick,
            seq: record.seq,
            status: record.status,
            progress: record.progress,
            progress_source: record.progress_source,
            importance_source: record.importance_source,
            relationships: record.relationships.clone(),
            alarm: record.alarm,
        };
        self.ticks.push_back((self.next_tick, entry));
        self.latest = Some(Latest {
            t_ms,
            record: record.clone(),
        });
        self.next_tick += 1;
    }
}

// ---------------------------------------------------------------------------------------------
// The hub: the tap side.

#[derive(Debug, Default)]
struct Hub {
    state: Mutex<ViewState>,
    changed: Condvar,
    stop: AtomicBool,
    connections: AtomicUsize,
}

impl Hub {
    fn lock(&self) -> std::sync::MutexGuard<'_, ViewState> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

fn thinned(frame: &FrameTap<'_>) -> Cloud {
    let step = frame.points.len().div_ceil(MAX_CLOUD_POINTS).max(1);
    let kept = frame.points.iter().step_by(step);
    let mut cloud = Cloud {
        seq: frame.seq,
        episode: frame.episode,
        total: frame.points.len(),
        ..Cloud::default()
    };
    for p in kept {
        cloud.xyz.extend_from_slice(&p.xyz);
        cloud.entity.push(p.entity);
    }
    cloud
}

impl Tap for Hub {
    fn start(&self, task: &'static TaskTable) {
        let mut state = self.lock();
        state.task = Some(task);
        state.capacity = (HISTORY.as_secs_f64() * f64::from(task.rate_hz)).ceil() as usize;
        state.deadline.deadline_ns = task.budget.deadline_ns;
        drop(state);
        self.changed.notify_all();
    }

    fn frame(&self, frame: &FrameTap<'_>) {
        let cloud = thinned(frame);
        let mut state = self.lock();
        state.cloud = cloud;
        state.cloud_version += 1;
        drop(state);
        self.changed.notify_all();
    }

    fn tick(&self, tick: &TickRecord) {
        self.lock().push_tick(tick);
        self.changed.notify_all();
    }

    fn alarm(&self, alarm: &AlarmRecord) {
        let mut state = self.lock();
        state.alarm = Some(AlarmEntry {
            t_ms: now_ms(),
            record: alarm.clone(),
        });
        state.alarm_version += 1;
        drop(state);
        self.changed.notify_all();
    }
}

// ---------------------------------------------------------------------------------------------
// The server.

/// The live page: its listening socket, its threads, and the tap that feeds it.
#[derive(Debug)]
pub struct LiveView {
    hub: Arc<Hub>,
    addr: SocketAddr,
    acceptor: Option<JoinHandle<()>>,
}

impl LiveView {
    /// Binds `addr` and starts serving (the page shows "waiting for the node" until the node
    /// starts and hands it its task).
    pub fn serve(addr: SocketAddr) -> Result<LiveView, ViewError> {
        let listener = TcpListener::bind(addr).map_err(|e| {
            ViewError(format!(
                "--http {addr}: cannot listen: {e} — pick a free port, or 127.0.0.1:0 for any"
            ))
        })?;
        let addr = listener
            .local_addr()
            .map_err(|e| ViewError(format!("--http {addr}: {e}")))?;
        listener
            .set_nonblocking(true)
            .map_err(|e| ViewError(format!("--http {addr}: {e}")))?;
        let hub = Arc::new(Hub::default());
        let accepting = hub.clone();
        let acceptor = std::thread::Builder::new()
            .name("rafail-view".to_owned())
            .spawn(move || accept_loop(&listener, &accepting))
            .map_err(|e| ViewError(format!("cannot start the page's thread: {e}")))?;
        Ok(LiveView {
            hub,
            addr,
            acceptor: Some(acceptor),
        })
    }

    /// The address it listens on (the port chosen when bound to port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// The tap to give the node ([`crate::Hooks::taps`]).
    pub fn tap(&self) -> Arc<dyn Tap> {
        self.hub.clone()
    }

    /// Connections open now.
    pub fn connections(&self) -> usize {
        self.hub.connections.load(Ordering::Relaxed)
    }

    /// Closes every connection and stops listening.
    pub fn shutdown(&mut self) {
        self.hub.stop.store(true, Ordering::Release);
        self.hub.changed.notify_all();
        if let Some(acceptor) = self.acceptor.take() {
            let _ = acceptor.join();
        }
    }
}

impl Drop for LiveView {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn accept_loop(listener: &TcpListener, hub: &Arc<Hub>) {
    let mut workers: Vec<JoinHandle<()>> = Vec::new();
    while !hub.stop.load(Ordering::Acquire) {
        workers.retain(|w| !w.is_finished());
        match listener.accept() {
            Ok((stream, _)) => {
                if let Some(worker) = spawn_connection(stream, hub) {
                    workers.push(worker);
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
    }
    for worker in workers {
        let _ = worker.join();
    }
}

/// Counts a connection for as long as it lives.
struct ConnectionGuard(Arc<Hub>);

impl Drop for ConnectionGuard {
    fn drop(&mut self) {
        self.0.connections.fetch_sub(1, Ordering::AcqRel);
    }
}

fn spawn_connection(mut stream: TcpStream, hub: &Arc<Hub>) -> Option<JoinHandle<()>> {
    let open = hub.connections.fetch_add(1, Ordering::AcqRel);
    let guard = ConnectionGuard(hub.clone());
    if open >= MAX_CONNECTIONS {
        let _ = stream.set_write_timeout(Some(WRITE_TIMEOUT));
        let _ = respond(
            &mut stream,
            "503 Service Unavailable",
            "text/plain",
            b"too many connections\n",
        );
        close_gracefully(stream);
        return None;
    }
    std::thread::Builder::new()
        .name("rafail-view-conn".to_owned())
        .spawn(move || {
            let _guard = guard;
            let _ = serve_connection(stream, &_guard.0);
        })
        .ok()
}

/// A parsed request line.
#[derive(Debug, PartialEq, Eq)]
pub struct Request {
    /// The method (`GET`, ...).
    pub method: String,
    /// The path, without the query string.
    pub path: String,
}

/// Why a request head was refused, with the status to answer.
#[derive(Debug, PartialEq, Eq)]
pub struct BadRequest {
    /// The HTTP status line's code and reason.
    pub status: &'static str,
    /// What was wrong.
    pub reason: &'static str,
}

fn bad(status: &'static str, reason: &'static str) -> BadRequest {
    BadRequest { status, reason }
}

/// Reads a request head (request line and headers, up to the blank line) of at most
/// [`MAX_REQUEST_BYTES`] and parses its request line.
pub fn read_request(reader: &mut impl BufRead) -> Result<Request, BadRequest> {
    let mut head = Vec::with_capacity(512);
    loop {
        let before = head.len();
        let limit = (MAX_REQUEST_BYTES + 1 - before) as u64;
        let n = reader
            .by_ref()
            .take(limit)
            .read_until(b'\n', &mut head)
            .map_err(|_| {
                bad(
                    "408 Request Timeout",
                    "the request head did not arrive in time",
                )
            })?;
        if head.len() > MAX_REQUEST_BYTES {
            return Err(bad(
                "431 Request Header Fields Too Large",
                "request head too large",
            ));
        }
        if n == 0 {
            return Err(bad(
                "400 Bad Request",
                "the connection closed inside the request head",
            ));
        }
        let line = &head[before..];
        if line == b"\r\n" || line == b"\n" {
            break;
        }
    }
    parse_request_line(&head)
}

fn parse_request_line(head: &[u8]) -> Result<Request, BadRequest> {
    let end = head.iter().position(|&b| b == b'\n').unwrap_or(head.len());
    let line = std::str::from_utf8(&head[..end])
        .map_err(|_| bad("400 Bad Request", "the request line is not UTF-8"))?
        .trim_end_matches('\r');
    let mut parts = line.split(' ');
    let (Some(method), Some(target), Some(version), None) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return Err(bad(
            "400 Bad Request",
            "the request line is not `METHOD PATH VERSION`",
        ));
    };
    if method.is_empty() || method.len() > 16 || !method.bytes().all(|b| b.is_ascii_uppercase()) {
        return Err(bad("400 Bad Request", "the method is not a token"));
    }
    if !version.starts_with("HTTP/1.") {
        return Err(bad(
            "505 HTTP Version Not Supported",
            "only HTTP/1.x is spoken",
        ));
    }
    let path = target.split(['?', '#']).next().unwrap_or("");
    if !path.starts_with('/') {
        return Err(bad("400 Bad Request", "the path must start with /"));
    }
    Ok(Request {
        method: method.to_owned(),
        path: path.to_owned(),
    })
}

/// Closes a connection whose request may not have been read to its end: without reading what
/// is left, the kernel would reset the connection and the client could lose the response.
/// Bounded: at most 64 KiB within 200 ms.
fn close_gracefully(mut stream: TcpStream) {
    let _ = stream.shutdown(std::net::Shutdown::Write);
    let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
    let _ = std::io::copy(&mut (&mut stream).take(64 * 1024), &mut std::io::sink());
}

fn respond(
    stream: &mut TcpStream,
    status: &str,
    content_type: &str,
    body: &[u8],
) -> std::io::Result<()> {
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\n{}Connection: close\r\n\r\n",
        body.len(),
        SECURITY_HEADERS
    );
    stream.write_all(head.as_bytes())?;
    stream.write_all(body)?;
    stream.flush()
}

/// Sent with every response: no caching, no sniffing, no framing, scripts from this origin only.
const SECURITY_HEADERS: &str = "Cache-Control: no-store\r\nX-Content-Type-Options: nosniff\r\nX-Frame-Options: DENY\r\nContent-Security-Policy: default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; connect-src 'self'\r\n";

fn serve_connection(mut stream: TcpStream, hub: &Arc<Hub>) -> std::io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(READ_TIMEOUT))?;
    stream.set_write_timeout(Some(WRITE_TIMEOUT))?;
    let request = {
        let mut reader = BufReader::with_capacity(1024, &mut stream);
        read_request(&mut reader)
    };
    let request = match request {
        Ok(request) => request,
        Err(e) => {
            let body = format!("{}\n", e.reason);
            respond(
                &mut stream,
                e.status,
                "text/plain; charset=utf-8",
                body.as_bytes(),
            )?;
            close_gracefully(stream);
            return Ok(());
        }
    };
    if request.method != "GET" {
        let refusal = b"the page is read-only: GET only\n";
        respond(&mut stream, "405 Method Not Allowed", "text/plain", refusal)?;
        close_gracefully(stream);
        return Ok(());
    }
    match request.path.as_str() {
        "/" | "/index.html" => respond(
            &mut stream,
            "200 OK",
            "text/html; charset=utf-8",
            INDEX_HTML.as_bytes(),
        ),
        "/app.js" => respond(
            &mut stream,
            "200 OK",
            "text/javascript; charset=utf-8",
            APP_JS.as_bytes(),
        ),
        "/style.css" => respond(
            &mut stream,
            "200 OK",
            "text/css; charset=utf-8",
            STYLE_CSS.as_bytes(),
        ),
        "/state" => {
            let body = hub.lock().snapshot().to_string();
            respond(&mut stream, "200 OK", "application/json", body.as_bytes())
        }
        "/events" => stream_events(stream, hub),
        "/favicon.ico" => respond(&mut stream, "204 No Content", "image/x-icon", b""),
        _ => respond(&mut stream, "404 Not Found", "text/plain", b"not found\n"),
    }
}

/// Where a connection's event stream stands.
#[derive(Debug, PartialEq, Eq)]
struct Cursor {
    next_tick: u64,
    cloud_version: u64,
    alarm_version: u64,
}

impl Cursor {
    /// A stream that has been sent everything in `state`.
    fn at(state: &ViewState) -> Self {
        Cursor {
            next_tick: state.next_tick,
            cloud_version: state.cloud_version,
            alarm_version: state.alarm_version,
        }
    }
}

fn event(out: &mut Vec<u8>, name: &str, data: &serde_json::Value) {
    out.extend_from_slice(b"event: ");
    out.extend_from_slice(name.as_bytes());
    out.extend_from_slice(b"\ndata: ");
    // serde_json escapes newlines inside strings: one data line.
    out.extend_from_slice(data.to_string().as_bytes());
    out.extend_from_slice(b"\n\n");
}

/// What changed since `cursor`, as events, moving the cursor on.
fn pending(state: &ViewState, cursor: &mut Cursor, out: &mut Vec<u8>) {
    let oldest = state.ticks.front().map_or(state.next_tick, |(i, _)| *i);
    if cursor.next_tick < oldest {
        // Fell behind the history: start again from a snapshot.
        event(out, "snapshot", &state.snapshot());
    } else {
        for (_, tick) in state.ticks.iter().filter(|(i, _)| *i >= cursor.next_tick) {
            event(out, "tick", &json!({"tick": tick}));
        }
        if cursor.next_tick != state.next_tick {
            let data = json!({"latest": state.latest, "deadline": state.deadline});
            event(out, "latest", &data);
        }
        if cursor.cloud_version != state.cloud_version {
            event(out, "cloud", &json!(state.cloud));
        }
        if cursor.alarm_version != state.alarm_version {
            event(out, "alarm", &json!(state.alarm));
        }
    }
    *cursor = Cursor::at(state);
}

fn stream_events(mut stream: TcpStream, hub: &Arc<Hub>) -> std::io::Result<()> {
    let head = format!(
        "HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\n{SECURITY_HEADERS}Connection: keep-alive\r\n\r\n"
    );
    stream.write_all(head.as_bytes())?;
    let mut out = Vec::new();
    let mut cursor = {
        let state = hub.lock();
        event(&mut out, "snapshot", &state.snapshot());
        Cursor::at(&state)
    };
    let mut last_write = Instant::now();
    loop {
        if !out.is_empty() {
            stream.write_all(&out)?;
            stream.flush()?;
            out.clear();
            last_write = Instant::now();
        } else if last_write.elapsed() >= KEEPALIVE {
            stream.write_all(b": keepalive\n\n")?;
            last_write = Instant::now();
        }
        if hub.stop.load(Ordering::Acquire) {
            return Ok(());
        }
        let state = hub.lock();
        let state = if cursor == Cursor::at(&state) {
            hub.changed
                .wait_timeout(state, Duration::from_millis(500))
                .unwrap_or_else(PoisonError::into_inner)
                .0
        } else {
            state
        };
        pending(&state, &mut cursor, &mut out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn send(addr: SocketAddr, request: &[u8]) -> String {
        let mut stream = TcpStream::connect(addr).unwrap();
        stream.write_all(request).unwrap();
        let mut response = String::new();
        stream.read_to_string(&mut response).unwrap();
        response
    }

    fn tick(tick: u64, episode: Option<u32>) -> TickRecord {
        let report = rafail::runtime::report::TickReport::<3> {
            tick,
            seq: tick,
            ..Default::default()
        };
        TickRecord::new(episode, &report, &crate::wire::Faults::default())
    }

    fn read_until(stream: &mut TcpStream, marker: &str) -> String {
        let mut seen = Vec::new();
        let mut buf = [0_u8; 4096];
        while !String::from_utf8_lossy(&seen).contains(marker) {
            let n = stream.read(&mut buf).unwrap();
            assert!(
                n > 0,
                "closed before `{marker}`: {}",
                String::from_utf8_lossy(&seen)
            );
            seen.extend_from_slice(&buf[..n]);
        }
        String::from_utf8_lossy(&seen).into_owned()
    }

    #[test]
    fn the_server_answers_each_route_and_refuses_the_rest() {
        let view = LiveView::serve("127.0.0.1:0".parse().unwrap()).unwrap();
        let addr = view.local_addr();
        let tap = view.tap();
        tap.start(&rafail::pickplace::TASK);
        tap.tick(&tick(0, Some(3)));
        let page = send(addr, b"GET / HTTP/1.1\r\n\r\n");
        assert!(page.starts_with("HTTP/1.1 200 OK\r\n"), "{page}");
        assert!(page.contains("Content-Security-Policy: default-src 'self'"));
        assert!(page.contains("<script src=\"/app.js\""));
        assert!(send(addr, b"GET /app.js HTTP/1.1\r\n\r\n").contains("text/javascript"));
        let state = send(addr, b"GET /state?x HTTP/1.1\r\n\r\n");
        let body: serde_json::Value =
            serde_json::from_str(state.split_once("\r\n\r\n").unwrap().1).unwrap();
        assert_eq!(body["task"]["name"], "pickplace");
        assert_eq!(body["task"]["relationships"][2]["name"], "cylinder-bowl");
        assert_eq!(body["ticks"][0]["episode"], 3);
        assert_eq!(body["latest"]["faults"]["received"], 0);
        let refused = |request: &[u8], status: &str| {
            let response = send(addr, request);
            assert!(
                response.starts_with(&format!("HTTP/1.1 {status}\r\n")),
                "{response}"
            );
        };
        refused(
            b"POST /state HTTP/1.1\r\nContent-Length: 0\r\n\r\n",
            "405 Method Not Allowed",
        );
        refused(b"GET /../etc/passwd HTTP/1.1\r\n\r\n", "404 Not Found");
        refused(b"GET / HTTP/2.0\r\n\r\n", "505 HTTP Version Not Supported");
        refused(b"BREW / HTTP/1.1\r\n\r\n", "405 Method Not Allowed");
        let mut huge = b"GET / HTTP/1.1\r\nX: ".to_vec();
        huge.extend(std::iter::repeat_n(b'a', 2 * MAX_REQUEST_BYTES));
        refused(&huge, "431 Request Header Fields Too Large");
    }

    #[test]
    fn an_event_stream_starts_with_the_state_and_follows_every_tick() {
        let view = LiveView::serve("127.0.0.1:0".parse().unwrap()).unwrap();
        let tap = view.tap();
        tap.start(&rafail::pickplace::TASK);
        tap.tick(&tick(0, Some(1)));
        let mut early = TcpStream::connect(view.local_addr()).unwrap();
        early.write_all(b"GET /events HTTP/1.1\r\n\r\n").unwrap();
        let head = read_until(&mut early, "event: snapshot");
        assert!(head.contains("Content-Type: text/event-stream"), "{head}");
        tap.tick(&tick(1, Some(1)));
        let alarm = AlarmRecord {
            episode: Some(1),
            alarm: Alarm {
                tick: 1,
                seq: 1,
                relationship: 1,
                ratio: 2.0,
            },
            stamp_ns: 0,
            relationship: "gripper-bowl".into(),
        };
        tap.alarm(&alarm);
        let events = read_until(&mut early, "event: alarm");
        assert!(
            events.contains("event: tick\ndata: {\"tick\":{"),
            "{events}"
        );
        assert!(
            events.contains("\"relationship\":\"gripper-bowl\""),
            "{events}"
        );
        // A browser that connects now is sent both ticks and the alarm in its snapshot.
        let mut late = TcpStream::connect(view.local_addr()).unwrap();
        late.write_all(b"GET /events HTTP/1.1\r\n\r\n").unwrap();
        // The head ends in CRLF CRLF; the snapshot is the first event ending in LF LF.
        let snapshot = read_until(&mut late, "\n\n");
        assert!(
            snapshot.contains("\"relationship\":\"gripper-bowl\""),
            "{snapshot}"
        );
        assert!(snapshot.contains("\"tick\":1"), "{snapshot}");
        // A new episode clears the banner.
        tap.tick(&tick(2, Some(2)));
        let cleared = read_until(&mut late, "event: alarm\ndata: null");
        assert!(cleared.contains("event: latest"), "{cleared}");
    }

    #[test]
    fn connections_beyond_the_limit_are_answered_503() {
        let view = LiveView::serve("127.0.0.1:0".parse().unwrap()).unwrap();
        let addr = view.local_addr();
        let held: Vec<TcpStream> = (0..MAX_CONNECTIONS)
            .map(|_| {
                let mut s = TcpStream::connect(addr).unwrap();
                s.write_all(b"GET /events HTTP/1.1\r\n\r\n").unwrap();
                read_until(&mut s, "event: snapshot");
                s
            })
            .collect();
        assert_eq!(view.connections(), MAX_CONNECTIONS);
        let response = send(addr, b"GET / HTTP/1.1\r\n\r\n");
        assert!(
            response.starts_with("HTTP/1.1 503 Service Unavailable"),
            "{response}"
        );
        drop(held);
    }

    fn parse(text: &str) -> Result<Request, BadRequest> {
        read_request(&mut BufReader::new(text.as_bytes()))
    }

    #[test]
    fn request_heads_are_parsed_or_refused_with_a_status() {
        assert_eq!(
            parse("GET /state?x=1 HTTP/1.1\r\nHost: a\r\n\r\n"),
            Ok(Request {
                method: "GET".into(),
                path: "/state".into()
            })
        );
        let refused = |text: &str| parse(text).unwrap_err();
        assert_eq!(
            refused("GET / HTTP/2\r\n\r\n").status,
            "505 HTTP Version Not Supported"
        );
        assert_eq!(
            refused("GET /\r\n\r\n").reason,
            "the request line is not `METHOD PATH VERSION`"
        );
        assert_eq!(
            refused("GET x HTTP/1.1\r\n\r\n").reason,
            "the path must start with /"
        );
        assert_eq!(
            refused("GET / HTTP/1.1\r\nHost: a\r\n").reason,
            "the connection closed inside the request head"
        );
        let huge = format!(
            "GET / HTTP/1.1\r\nX: {}\r\n\r\n",
            "a".repeat(MAX_REQUEST_BYTES)
        );
        assert_eq!(refused(&huge).status, "431 Request Header Fields Too Large");
        let endless = "a".repeat(3 * MAX_REQUEST_BYTES);
        assert_eq!(
            refused(&endless).status,
            "431 Request Header Fields Too Large"
        );
        assert_eq!(
            refused("\u{0}\u{ff} / HTTP/1.1\r\n\r\n").reason,
            "the method is not a token"
        );
        let not_utf8 = b"GET /\xff HTTP/1.1\r\n\r\n";
        let refused_bytes = read_request(&mut BufReader::new(&not_utf8[..])).unwrap_err();
        assert_eq!(refused_bytes.reason, "the request line is not UTF-8");
    }
}
