//! A zenoh router on loopback, for trying a node in client mode on one machine without
//! `zenohd` (`scripts/fault-run.sh` kills and restarts it):
//! `cargo run --release -p rafail-node --example router -- PORT`. It routes until it is killed.

use std::time::Duration;

use rafail_node::config::{Mode, ZenohSettings};
use zenoh::Wait;

fn main() {
    let port: u16 = match std::env::args().nth(1).map(|a| a.parse()) {
        Some(Ok(port)) => port,
        _ => {
            eprintln!("usage: router PORT (a loopback TCP port to listen on)");
            std::process::exit(2);
        }
    };
    let settings = ZenohSettings {
        mode: None,
        ..ZenohSettings::loopback(Mode::Peer, Some(port), None)
    };
    let mut config = match settings.to_zenoh() {
        Ok(config) => config,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    if let Err(e) = config.insert_json5("mode", "\"router\"") {
        eprintln!("error: router mode: {e}");
        std::process::exit(1);
    }
    // A port closed a moment ago by a killed router may still be held: retry for a while.
    let mut session = None;
    for _ in 0..100 {
        match zenoh::open(config.clone()).wait() {
            Ok(s) => {
                session = Some(s);
                break;
            }
            Err(_) => std::thread::sleep(Duration::from_millis(100)),
        }
    }
    let Some(_session) = session else {
        eprintln!("error: cannot listen on tcp/127.0.0.1:{port}");
        std::process::exit(1);
    };
    println!("router on tcp/127.0.0.1:{port}");
    loop {
        std::thread::park();
    }
}
