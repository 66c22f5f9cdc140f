//! A closed standard output (`rafail run ... | head -1`) ends a command quietly, as it ends any
//! Unix tool: by SIGPIPE's default action. The Rust runtime ignores SIGPIPE, so without this a
//! write to the closed pipe fails and `println!` panics (exit 101, "failed printing to stdout").
//!
//! `rafail node` and `rafail replay` keep the runtime's setting: they hold network sockets, and
//! a peer closing one must never kill a safety monitor.

/// Restores SIGPIPE's default action; called first thing in `main`, before any thread exists.
pub fn end_quietly_on_closed_stdout() {
    #[cfg(unix)]
    // SAFETY: `signal` only sets the disposition of one signal to its default; no handler of
    // ours runs, and no other thread exists yet.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}
