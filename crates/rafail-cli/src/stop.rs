//! A graceful stop for `rafail node`: SIGINT (Ctrl-C) or SIGTERM (`systemctl stop`, `kill`) asks
//! the node to stop, so it closes its zenoh session and prints its summary and counters instead
//! of dying mid-tick. A second signal ends the process at once (the default action), for a node
//! that does not stop.

use std::sync::atomic::{AtomicBool, Ordering};

/// Set by the signal handler; read by the command's wait loop.
static REQUESTED: AtomicBool = AtomicBool::new(false);

#[cfg(unix)]
extern "C" fn on_signal(signal: libc::c_int) {
    REQUESTED.store(true, Ordering::SeqCst);
    // SAFETY: `signal` is async-signal-safe; restoring the default action makes the next such
    // signal end the process.
    unsafe {
        libc::signal(signal, libc::SIG_DFL);
    }
}

/// Installs the handler for SIGINT and SIGTERM (also where the shell started the process with
/// SIGINT ignored, as it does for background jobs).
pub fn install() {
    #[cfg(unix)]
    for signal in [libc::SIGINT, libc::SIGTERM] {
        let handler = on_signal as extern "C" fn(libc::c_int);
        // SAFETY: the handler only stores to an atomic and calls `signal`, both
        // async-signal-safe.
        unsafe {
            libc::signal(signal, handler as libc::sighandler_t);
        }
    }
}

/// Whether a stop was asked for.
pub fn requested() -> bool {
    REQUESTED.load(Ordering::SeqCst)
}
