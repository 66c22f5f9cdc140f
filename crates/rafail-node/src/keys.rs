//! Key expressions: everything the node publishes or subscribes to lives under
//! `rafail/<robot>/<task>/`, so several robots and tasks share one zenoh network.
//!
//! | key | direction | message |
//! |---|---|---|
//! | `rafail/<robot>/<task>/obs` | policy -> node | observation (kind 1) |
//! | `rafail/<robot>/<task>/control` | policy -> node | episode start / reset (kind 2) |
//! | `rafail/<robot>/<task>/report` | node -> anyone | tick report, every period (kind 3) |
//! | `rafail/<robot>/<task>/alarm` | node -> anyone | the episode's alarm, once per episode (kind 4) |
//!
//! A monitor of every robot subscribes to `rafail/*/*/alarm`.

/// The first chunk of every key.
pub const PREFIX: &str = "rafail";

/// The four keys of one robot and task.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Keys {
    /// Observations in.
    pub obs: String,
    /// Episode control in.
    pub control: String,
    /// Tick reports out.
    pub report: String,
    /// Alarms out.
    pub alarm: String,
}

/// A robot name that cannot be a key chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BadRobotName;

impl core::fmt::Display for BadRobotName {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(
            "robot name must be 1 to 64 characters of a-z, A-Z, 0-9, `_`, `-` or `.` — it is one chunk of the key `rafail/<robot>/<task>/...`",
        )
    }
}

impl std::error::Error for BadRobotName {}

/// Whether `name` is a valid robot name (one key chunk, no wildcards or separators).
pub fn valid_robot(name: &str) -> bool {
    (1..=64).contains(&name.len())
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'))
}

impl Keys {
    /// The keys of `robot` running `task` (task names are identifiers already).
    pub fn new(robot: &str, task: &str) -> Result<Keys, BadRobotName> {
        if !valid_robot(robot) {
            return Err(BadRobotName);
        }
        let base = format!("{PREFIX}/{robot}/{task}");
        Ok(Keys {
            obs: format!("{base}/obs"),
            control: format!("{base}/control"),
            report: format!("{base}/report"),
            alarm: format!("{base}/alarm"),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_namespaced_and_robot_names_checked() {
        let keys = Keys::new("ur10e-1", "pickplace").unwrap();
        assert_eq!(keys.obs, "rafail/ur10e-1/pickplace/obs");
        assert_eq!(keys.alarm, "rafail/ur10e-1/pickplace/alarm");
        for bad in ["", "a/b", "*", "a b", "x$", &"r".repeat(65)] {
            assert_eq!(Keys::new(bad, "pickplace"), Err(BadRobotName), "{bad}");
        }
    }
}
