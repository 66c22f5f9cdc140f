//! Node and replay settings: a TOML file (`rafail node --config node.toml`) that command-line
//! flags override, and its translation into a zenoh configuration.
//!
//! ```toml
//! robot = "ur10e"                  # key namespace: rafail/<robot>/<task>/...
//!
//! [zenoh]
//! mode = "peer"                    # "peer" (default) or "client" (through a router)
//! listen = ["tcp/0.0.0.0:7447"]    # endpoints to listen on (default: a random loopback port)
//! connect = []                     # endpoints to connect to (a router in client mode)
//! multicast_scouting = true        # find peers/routers by UDP multicast (default: off under
//!                                  # [security] mode "none", else zenoh's: on)
//! # config_file = "zenoh.json5"    # a complete zenoh configuration (relative to this file);
//! #                                # the fields above and [zenoh.set] override it
//! [zenoh.set]                      # any zenoh option by its path, e.g.
//! # "connect/retry" = { period_init_ms = 200, period_max_ms = 1000 }
//!
//! [loop]
//! # rate_hz = 10.0                 # default: the task's rate (10 Hz for the shipped tasks)
//! stale_after_ticks = 5            # ticks without input that count as a stale gap
//! # max_ticks = 600                # stop after this many ticks (default: run until killed)
//!
//! [security]                       # who may talk to the node (see `security`)
//! mode = "none"                    # "tls", "password" or "none" (a lab bench: loopback only)
//! ```
//!
//! Unknown fields are errors, so a typo does not silently fall back to a default.
//!
//! With `[security] mode = "none"` (the default) and no `listen` or `config_file`, the node
//! listens on `tcp/127.0.0.1:0` and multicast scouting is off unless set: an unauthenticated
//! detector is reachable from this machine only, unless told otherwise.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::keys::{self, Keys};
use crate::security::{self, Role, Security, SecurityMode, json_string};

/// The zenoh mode of the node's session.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// A peer: talks to other peers directly (and to routers).
    #[default]
    Peer,
    /// A client: talks to one router, reconnects when it comes back.
    Client,
}

impl Mode {
    /// The spelling in zenoh's configuration.
    pub const fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
        }
    }

    /// Parses `peer` or `client`.
    pub fn from_name(name: &str) -> Option<Mode> {
        match name {
            "peer" => Some(Mode::Peer),
            "client" => Some(Mode::Client),
            _ => None,
        }
    }
}

/// How to join the zenoh network.
#[derive(Clone, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohSettings {
    /// Peer or client (default: the config file's, else peer).
    #[serde(default)]
    pub mode: Option<Mode>,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    #[serde(default)]
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    #[serde(default)]
    pub connect: Vec<String>,
    /// UDP multicast scouting on or off (default: the config file's, else zenoh's: on).
    #[serde(default)]
    pub multicast_scouting: Option<bool>,
    /// A zenoh JSON5 configuration file to start from.
    #[serde(default)]
    pub config_file: Option<PathBuf>,
    /// Further zenoh options, by path (`"connect/retry" = { period_max_ms = 1000 }`; an
    /// option inside a section zenoh leaves unset, like `connect/retry`, is set as a whole).
    #[serde(default)]
    pub set: BTreeMap<String, toml::Value>,
}

/// The loop's rate and stale-input threshold.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoopSettings {
    /// Ticks per second (default: the task's rate). A faster rate is for accelerated tests.
    #[serde(default)]
    pub rate_hz: Option<f64>,
    /// Ticks in a row without a new observation that count as one stale gap.
    #[serde(default = "default_stale_after")]
    pub stale_after_ticks: u32,
    /// Stop after this many ticks (default: run until stopped).
    #[serde(default)]
    pub max_ticks: Option<u64>,
}

const fn default_stale_after() -> u32 {
    5
}

impl Default for LoopSettings {
    fn default() -> Self {
        LoopSettings {
            rate_hz: None,
            stale_after_ticks: default_stale_after(),
            max_ticks: None,
        }
    }
}

/// Everything `rafail node` is configured with (besides the model).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeConfig {
    /// The robot's name, the second chunk of every key.
    #[serde(default = "default_robot")]
    pub robot: String,
    /// The zenoh side.
    #[serde(default)]
    pub zenoh: ZenohSettings,
    /// The loop.
    #[serde(default, rename = "loop")]
    pub timing: LoopSettings,
    /// Who may talk to the node.
    #[serde(default)]
    pub security: Security,
}

/// The robot name when none is configured.
pub const DEFAULT_ROBOT: &str = "robot";

fn default_robot() -> String {
    DEFAULT_ROBOT.to_owned()
}

impl Default for NodeConfig {
    fn default() -> Self {
        NodeConfig {
            robot: default_robot(),
            zenoh: ZenohSettings::default(),
            timing: LoopSettings::default(),
            security: Security::default(),
        }
    }
}

/// A configuration that cannot be used; the message says where and how to fix it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ConfigError(pub String);

impl core::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for ConfigError {}

impl NodeConfig {
    /// Parses TOML text; `origin` names it in errors and relative paths are resolved against
    /// `base` (the file's directory).
    pub fn from_toml(text: &str, origin: &str, base: &Path) -> Result<NodeConfig, ConfigError> {
        let mut config: NodeConfig =
            toml::from_str(text).map_err(|e| ConfigError(format!("{origin}: {e}")))?;
        if let Some(file) = &mut config.zenoh.config_file
            && file.is_relative()
        {
            *file = base.join(&*file);
        }
        config.security.resolve_paths(base);
        config
            .validate()
            .map_err(|e| ConfigError(format!("{origin}: {e}")))?;
        Ok(config)
    }

    /// Reads and parses a TOML file.
    pub fn from_file(path: &Path) -> Result<NodeConfig, ConfigError> {
        let text = read_bounded(path).map_err(|e| {
            ConfigError(format!(
                "{}: cannot read: {e} — check the --config path",
                path.display()
            ))
        })?;
        let base = path.parent().unwrap_or(Path::new("."));
        NodeConfig::from_toml(&text, &path.display().to_string(), base)
    }

    /// Checks what serde cannot: the robot name and the loop values.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !keys::valid_robot(&self.robot) {
            return Err(ConfigError(format!(
                "robot `{}`: {}",
                self.robot,
                keys::BadRobotName
            )));
        }
        if let Some(rate) = self.timing.rate_hz
            && !(rate.is_finite() && (0.1..=10_000.0).contains(&rate))
        {
            return Err(ConfigError(format!(
                "loop.rate_hz = {rate}: must be from 0.1 to 10000 — leave it out to use the task's rate"
            )));
        }
        if self.timing.stale_after_ticks == 0 {
            return Err(ConfigError(
                "loop.stale_after_ticks = 0: must be at least 1".to_owned(),
            ));
        }
        self.security.validate()?;
        self.security
            .check_endpoints(self.zenoh.listen.iter().chain(&self.zenoh.connect))
    }
}

/// The most bytes read from a configuration file: a node or zenoh configuration is a few
/// kilobytes; `/dev/zero` or a data file passed by mistake must not be read until memory ends.
const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// `path`'s text, at most [`MAX_CONFIG_BYTES`].
fn read_bounded(path: &Path) -> Result<String, String> {
    use std::io::Read;
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let mut bytes = Vec::new();
    file.take(MAX_CONFIG_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| e.to_string())?;
    if bytes.len() as u64 > MAX_CONFIG_BYTES {
        return Err(format!(
            "larger than {MAX_CONFIG_BYTES} bytes, the most read from a configuration file (a \
             device, pipe or data file?)"
        ));
    }
    String::from_utf8(bytes).map_err(|e| {
        format!(
            "byte {} is not UTF-8; a configuration is UTF-8 text",
            e.utf8_error().valid_up_to()
        )
    })
}

/// A zenoh error as words: without the source locations zenoh appends (` at
/// /home/…/zenoh-config-1.10.2/src/lib.rs:1484.`, a build machine's path) and with serde's
/// `Message { msg: "…", location: Some(Location { line: L, column: C }) }` as `line L, column
/// C: …`.
fn zenoh_error_words(error: &str) -> String {
    let mut text = error.to_owned();
    // ` at <path>.rs:<line>.` anywhere (nested errors carry one each).
    while let Some(end) = text.find(".rs:").map(|i| i + 4) {
        let Some(start) = text[..end].rfind(" at ") else {
            break;
        };
        let digits = text[end..].bytes().take_while(u8::is_ascii_digit).count();
        let mut stop = end + digits;
        if text[stop..].starts_with('.') {
            stop += 1;
        }
        text.replace_range(start..stop, "");
    }
    if let (Some(open), Some(close)) = (text.find("Message { msg: \""), text.rfind('}')) {
        let inner = &text[open + "Message { msg: \"".len()..close];
        let (msg, location) = match inner.rfind("\", location: ") {
            Some(i) => (&inner[..i], &inner[i..]),
            None => (inner.trim_end_matches(['"', ' ']), ""),
        };
        let number = |key: &str| {
            let at = location.find(key)? + key.len();
            let digits: String = location[at..]
                .chars()
                .take_while(char::is_ascii_digit)
                .collect();
            (!digits.is_empty()).then_some(digits)
        };
        let place = match (number("line: "), number("column: ")) {
            (Some(line), Some(column)) => format!("line {line}, column {column}: "),
            _ => String::new(),
        };
        let msg = msg.replace("\\\"", "\"");
        text = format!("{}{place}{msg}", &text[..open]);
    }
    text.trim().to_owned()
}

/// A TOML value as JSON5 text (zenoh options are set as JSON5).
fn to_json5(value: &toml::Value) -> Result<String, ConfigError> {
    Ok(match value {
        toml::Value::String(s) => json_string(s),
        toml::Value::Integer(i) => i.to_string(),
        toml::Value::Float(f) if f.is_finite() => f.to_string(),
        toml::Value::Float(f) => {
            return Err(ConfigError(format!(
                "zenoh.set: {f} is not a number zenoh accepts"
            )));
        }
        toml::Value::Boolean(b) => b.to_string(),
        toml::Value::Datetime(d) => json_string(&d.to_string()),
        toml::Value::Array(items) => {
            let items: Result<Vec<String>, ConfigError> = items.iter().map(to_json5).collect();
            format!("[{}]", items?.join(","))
        }
        toml::Value::Table(table) => {
            let fields: Result<Vec<String>, ConfigError> = table
                .iter()
                .map(|(k, v)| Ok(format!("{}:{}", json_string(k), to_json5(v)?)))
                .collect();
            format!("{{{}}}", fields?.join(","))
        }
    })
}

fn json_list(items: &[String]) -> String {
    security::json_list(items.iter().map(String::as_str))
}

impl ZenohSettings {
    /// The zenoh configuration: the config file (or zenoh's defaults), then `mode`, `listen`,
    /// `connect`, `multicast_scouting` and `set` on top.
    pub fn to_zenoh(&self) -> Result<zenoh::Config, ConfigError> {
        let mut config = match &self.config_file {
            Some(path) => {
                // Bounded first: zenoh reads the whole file, /dev/zero until memory ends.
                read_bounded(path).map_err(|e| {
                    ConfigError(format!(
                        "{}: cannot read: {e} — check the --zenoh-config path",
                        path.display()
                    ))
                })?;
                zenoh::Config::from_file(path).map_err(|e| {
                    ConfigError(format!(
                        "{}: not a usable zenoh configuration: {}",
                        path.display(),
                        zenoh_error_words(&e.to_string())
                    ))
                })?
            }
            None => zenoh::Config::default(),
        };
        let mut set = |key: &str, value: String| {
            config.insert_json5(key, &value).map_err(|e| {
                ConfigError(format!(
                    "zenoh option `{key}` = {value}: {} — see zenoh's DEFAULT_CONFIG.json5 for the option's path and type",
                    zenoh_error_words(&e.to_string())
                ))
            })
        };
        if let Some(mode) = self.mode {
            set("mode", json_string(mode.as_str()))?;
        }
        if !self.listen.is_empty() {
            set("listen/endpoints", json_list(&self.listen))?;
        }
        if !self.connect.is_empty() {
            set("connect/endpoints", json_list(&self.connect))?;
        }
        if let Some(on) = self.multicast_scouting {
            set("scouting/multicast/enabled", on.to_string())?;
        }
        for (key, value) in &self.set {
            set(key, to_json5(value)?)?;
        }
        Ok(config)
    }

    /// [`ZenohSettings::to_zenoh`] with `security` enforced for `role` on `keys`: the
    /// transport's authentication and the access-control list, or for `mode = "none"` the lab
    /// defaults (loopback listening, no multicast scouting, where nothing else is set).
    pub fn to_zenoh_secured(
        &self,
        security: &Security,
        role: Role,
        keys: &Keys,
    ) -> Result<zenoh::Config, ConfigError> {
        // `zenoh_options` below validates the section itself.
        security.check_endpoints(self.listen.iter().chain(&self.connect))?;
        let mut config = self.to_zenoh()?;
        let mut set = |key: &str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|e| ConfigError(format!("zenoh option `{key}` from [security]: {e}")))
        };
        let defaults = self.config_file.is_none();
        if defaults && self.listen.is_empty() && self.mode != Some(Mode::Client) {
            let scheme = if security.mode == SecurityMode::Tls {
                "tls"
            } else {
                "tcp"
            };
            set(
                "listen/endpoints",
                json_list(&[format!("{scheme}/127.0.0.1:0")]),
            )?;
        }
        if defaults && self.multicast_scouting.is_none() && !security.is_authenticated() {
            set("scouting/multicast/enabled", "false".to_owned())?;
        }
        for (key, value) in security.zenoh_options(role, keys)? {
            set(&key, value)?;
        }
        Ok(config)
    }

    /// Loopback-only settings for tests and one-machine trials: `mode`, listening on or
    /// connecting to `tcp/127.0.0.1:<port>`, multicast scouting off, quick reconnects.
    pub fn loopback(mode: Mode, listen: Option<u16>, connect: Option<u16>) -> ZenohSettings {
        let endpoint = |port: u16| format!("tcp/127.0.0.1:{port}");
        let mut retry = toml::Table::new();
        retry.insert("period_init_ms".to_owned(), toml::Value::Integer(100));
        retry.insert("period_max_ms".to_owned(), toml::Value::Integer(200));
        let mut set = BTreeMap::new();
        set.insert("connect/retry".to_owned(), toml::Value::Table(retry));
        ZenohSettings {
            mode: Some(mode),
            listen: listen.map(endpoint).into_iter().collect(),
            connect: connect.map(endpoint).into_iter().collect(),
            multicast_scouting: Some(false),
            config_file: None,
            set,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_file_parses_and_becomes_a_zenoh_config() {
        let text = r#"
robot = "ur10e"
[zenoh]
mode = "client"
connect = ["tcp/127.0.0.1:7447"]
multicast_scouting = false
[zenoh.set]
"connect/retry" = { period_init_ms = 250, period_max_ms = 500 }
"metadata" = { name = "rafail \"node\"", tags = ["a", 1, true] }
[loop]
rate_hz = 20.0
stale_after_ticks = 3
"#;
        let config = NodeConfig::from_toml(text, "node.toml", Path::new(".")).unwrap();
        assert_eq!(config.robot, "ur10e");
        assert_eq!(config.zenoh.mode, Some(Mode::Client));
        assert_eq!(config.timing.rate_hz, Some(20.0));
        let z = config.zenoh.to_zenoh().unwrap();
        assert_eq!(z.get_json("mode").unwrap(), "\"client\"");
        assert_eq!(z.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(
            z.get_json("connect/endpoints").unwrap(),
            "[\"tcp/127.0.0.1:7447\"]"
        );
        assert!(
            z.get_json("metadata")
                .unwrap()
                .contains("rafail \\\"node\\\"")
        );
        assert!(z.get_json("connect/retry").unwrap().contains("250"));
    }

    #[test]
    fn zenoh_configuration_errors_are_words_without_paths_or_debug_output() {
        let dir = std::env::temp_dir().join(format!("rafail-zenoh-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let settings = |file: &str, text: &str| {
            let path = dir.join(file);
            std::fs::write(&path, text).unwrap();
            ZenohSettings {
                config_file: Some(path),
                ..ZenohSettings::default()
            }
        };
        for (file, text, expected) in [
            (
                "mode.json5",
                r#"{"mode": 5}"#,
                "line 1, column 10: invalid type: integer `5`, expected either 'router', \
                 'peer' or 'client'",
            ),
            ("syntax.json5", "{ bad json5 ", "1:1"),
            (
                "endpoint.json5",
                r#"{"listen": {"endpoints": ["garbage"]}}"#,
                "Endpoints must be of the form <protocol>/<address>[?<metadata>][#<config>]: \
                 garbage",
            ),
        ] {
            let err = settings(file, text).to_zenoh().unwrap_err().0;
            assert!(err.contains(expected), "{file}: {err}");
            for debris in [".rs:", "Message {", "Location {", "Some("] {
                assert!(!err.contains(debris), "{file}: `{debris}` in {err}");
            }
        }
        let zero = ZenohSettings {
            config_file: Some("/dev/zero".into()),
            ..ZenohSettings::default()
        };
        let err = zero.to_zenoh().unwrap_err().0;
        assert!(err.contains("larger than 1048576 bytes"), "{err}");
        let err = NodeConfig::from_file(Path::new("/dev/zero")).unwrap_err().0;
        assert!(err.contains("larger than 1048576 bytes"), "{err}");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn mistakes_are_reported_with_a_fix() {
        let err = NodeConfig::from_toml("robots = \"x\"", "node.toml", Path::new("."))
            .unwrap_err()
            .0;
        assert!(
            err.starts_with("node.toml:") && err.contains("robots"),
            "{err}"
        );
        let err = NodeConfig::from_toml("robot = \"a/b\"", "n.toml", Path::new("."))
            .unwrap_err()
            .0;
        assert!(err.contains("robot `a/b`"), "{err}");
        let err = NodeConfig::from_toml("[loop]\nrate_hz = -1.0", "n.toml", Path::new("."))
            .unwrap_err()
            .0;
        assert!(err.contains("loop.rate_hz"), "{err}");
        let err = NodeConfig::from_toml("[zenoh]\nmode = \"router\"", "n.toml", Path::new("."))
            .unwrap_err()
            .0;
        assert!(err.contains("router"), "{err}");
        let mut bad = ZenohSettings::default();
        bad.set
            .insert("no/such/option".to_owned(), toml::Value::Integer(1));
        let err = bad.to_zenoh().unwrap_err().0;
        assert!(err.contains("no/such/option"), "{err}");
    }
}
