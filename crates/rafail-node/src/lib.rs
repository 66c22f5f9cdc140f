//! The RAFAIL deployment node: the detector as its own process beside the policy, exchanging
//! messages over [zenoh](https://zenoh.io) (the transport of ROS 2's `rmw_zenoh`, and a plain
//! pub/sub that Python clients use).
//!
//! The policy publishes an observation per control period on `rafail/<robot>/<task>/obs`; the
//! node evaluates the newest one every period in the runtime's fixed-rate, no-allocation loop
//! and publishes a tick report on `.../report` and, when the episode's latch trips, one alarm on
//! `.../alarm`. `.../control` starts and resets episodes. Every payload is postcard behind a
//! schema version byte and a kind byte ([`wire`] documents each field).
//!
//! Modules, each owning one part:
//!
//! - [`wire`]: the schema, the encoders and the allocation-free observation decoder.
//! - [`keys`]: the key expressions.
//! - [`config`]: the node's TOML configuration, flag overrides, the zenoh configuration.
//! - [`security`]: who may talk to the node: authentication and access control.
//! - [`slot`]: the newest-wins triple buffer between the zenoh threads and the loop.
//! - [`input`]: what happens to a payload on the receiving thread (decode, checks, counts).
//! - [`counters`]: the fault counters every report carries ([`wire::Faults`]).
//! - [`denials`]: the count of messages the access-control list dropped, read from zenoh.
//! - [`node`]: the session, the loop, publisher and taps' threads, the [`Node`] handle.
//! - [`record`]: MCAP recordings of a node (Foxglove opens them; `rafail replay --mcap`).
//! - [`replay`]: the replay publisher behind `rafail replay`.
//! - [`tap`]: the node's observers beside zenoh (live page, recorder) and what they are given.
//! - [`view`]: the operator's live page (`rafail node --http`).
//!
//! ```no_run
//! use rafail_node::{Hooks, Node, NodeConfig};
//! let model = std::fs::read("model.rfb").unwrap();
//! let node = Node::start(&model, &NodeConfig::default(), Hooks::default()).unwrap();
//! // ... the policy publishes on node.keys().obs ...
//! let summary = node.stop().unwrap();
//! println!("{} ticks, {} observations", summary.ticks, summary.faults.accepted);
//! ```

pub mod config;
pub mod counters;
pub mod denials;
pub mod input;
pub mod keys;
pub mod node;
pub mod record;
pub mod replay;
pub mod security;
pub mod slot;
pub mod tap;
pub mod view;
pub mod wire;

pub use config::{LoopSettings, Mode, NodeConfig, ZenohSettings};
pub use keys::Keys;
pub use node::{Hooks, LoopProbe, Node, NodeError, NodeSummary, Summary};
pub use replay::{Labels, ReplayConfig, ReplayOutcome, replay};
pub use security::{Role, Security, SecurityMode};
pub use view::LiveView;
pub use wire::{Faults, SCHEMA_VERSION};
