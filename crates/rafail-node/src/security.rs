//! Who may talk to the node: the `[security]` section of `node.toml`, turned into zenoh's
//! transport authentication and access-control rules.
//!
//! ```toml
//! [security]
//! mode = "tls"                     # "tls" (mutual TLS), "password" or "none" (a lab bench)
//! ca = "certs/ca.pem"              # tls: the CA that signs every certificate on this network
//! certificate = "certs/node.pem"   # tls: this process's certificate (PEM); its common name
//! private_key = "certs/node.key"   #      is its identity
//! # user = "rafail-node"           # password: this process's user name,
//! # password_file = "node.secret"  #   its password (the file's first line),
//! # accounts = "accounts.txt"      #   and the `user:password` lines it accepts
//! policy = ["ur10e-policy"]        # identities that may publish observations and control
//! monitors = ["operator-console"]  # identities that may subscribe to reports and alarms
//! nodes = ["rafail-node"]          # (a policy or monitor's file) who may publish reports/alarms
//! ```
//!
//! Identities are what the transport authenticated: certificate common names under `tls`, user
//! names under `password`, never the zenoh IDs a peer picks itself. With `tls` or `password` the
//! node's zenoh session runs an access-control list that denies everything by default and
//! allows exactly: `put` on `obs` and `control` from the `policy` identities; subscriptions to
//! `report` and `alarm` from the `policy` and `monitors` identities (and the node's matching
//! declarations and publications towards them). Anything else (an observation, a `Start` or a
//! `Reset` from a monitor or an unknown certificate, a forged report) is dropped by zenoh
//! before it reaches the node. Every authenticated peer is told that the node subscribes to
//! `obs` and `control`, so a forbidden publication is sent, dropped at the node's door and
//! counted there (`acl_denied` in every report, [`crate::denials`]). A policy or monitor process ([`Role::Policy`], `rafail replay`)
//! runs the mirror image: it takes reports and alarms only from the `nodes` identities, so a
//! forged alarm never reaches it. `password` authenticates but does not encrypt: on a network
//! others share, use `tls`.
//!
//! `none` is for a lab bench: no authentication, no access control. The node then listens on
//! loopback (`tcp/127.0.0.1:0`) and scouting by multicast is off unless the configuration says
//! otherwise, and `rafail node` warns at start-up.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::config::ConfigError;
use crate::keys::Keys;

/// How peers authenticate.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SecurityMode {
    /// No authentication and no access control (a lab bench).
    #[default]
    None,
    /// Mutual TLS: every peer presents a certificate signed by the configured CA; identities are
    /// certificate common names.
    Tls,
    /// zenoh user/password authentication (not encrypted); identities are user names.
    Password,
}

impl SecurityMode {
    /// The spelling in `node.toml`.
    pub const fn as_str(self) -> &'static str {
        match self {
            SecurityMode::None => "none",
            SecurityMode::Tls => "tls",
            SecurityMode::Password => "password",
        }
    }
}

/// Which side of the node's keys a process is on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// The detector node: takes observations and control, publishes reports and alarms.
    Node,
    /// A policy or monitor (`rafail replay`): publishes observations and control, takes
    /// reports and alarms.
    Policy,
}

/// The `[security]` section.
#[derive(Clone, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Security {
    /// How peers authenticate (default `none`).
    #[serde(default)]
    pub mode: SecurityMode,
    /// tls: the CA certificate (PEM) that signs every certificate of this network.
    #[serde(default)]
    pub ca: Option<PathBuf>,
    /// tls: this process's certificate (PEM, signed by `ca`).
    #[serde(default)]
    pub certificate: Option<PathBuf>,
    /// tls: this process's private key (PEM).
    #[serde(default)]
    pub private_key: Option<PathBuf>,
    /// password: this process's user name.
    #[serde(default)]
    pub user: Option<String>,
    /// password: a file whose first line is this process's password.
    #[serde(default)]
    pub password_file: Option<PathBuf>,
    /// password: a file of `user:password` lines, the accounts this process accepts.
    #[serde(default)]
    pub accounts: Option<PathBuf>,
    /// Identities that may publish observations and control (the node enforces it).
    #[serde(default)]
    pub policy: Vec<String>,
    /// Identities that may subscribe to reports and alarms (the node enforces it).
    #[serde(default)]
    pub monitors: Vec<String>,
    /// Identities that may publish reports and alarms (a policy or monitor enforces it).
    #[serde(default)]
    pub nodes: Vec<String>,
}

/// The longest identity accepted (certificate common names are at most 64 characters).
const MAX_IDENTITY: usize = 256;
/// The most identities of one kind.
const MAX_IDENTITIES: usize = 64;
/// The largest certificate, key or account file read.
const MAX_FILE: u64 = 1 << 20;

fn err(message: String) -> ConfigError {
    ConfigError(message)
}

impl Security {
    /// Resolves relative paths against `base` (the configuration file's directory).
    pub fn resolve_paths(&mut self, base: &Path) {
        for path in [
            &mut self.ca,
            &mut self.certificate,
            &mut self.private_key,
            &mut self.password_file,
            &mut self.accounts,
        ]
        .into_iter()
        .flatten()
        {
            if path.is_relative() {
                *path = base.join(&*path);
            }
        }
    }

    /// Whether peers authenticate.
    pub fn is_authenticated(&self) -> bool {
        self.mode != SecurityMode::None
    }

    /// Checks what serde cannot: the fields the mode needs (and no others), and the identities.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let tls_fields = [
            ("ca", self.ca.is_some()),
            ("certificate", self.certificate.is_some()),
            ("private_key", self.private_key.is_some()),
        ];
        let password_fields = [
            ("user", self.user.is_some()),
            ("password_file", self.password_file.is_some()),
        ];
        let mode = self.mode.as_str();
        let all: Vec<Field<'_>> = tls_fields.iter().chain(&password_fields).copied().collect();
        let (needed, foreign): (&[Field<'_>], &[Field<'_>]) = match self.mode {
            SecurityMode::None => (&[], &all),
            SecurityMode::Tls => (&tls_fields, &password_fields),
            SecurityMode::Password => (&password_fields, &tls_fields),
        };
        if let Some((field, _)) = needed.iter().find(|(_, set)| !set) {
            return Err(err(format!(
                "security.{field} is missing: mode = \"{mode}\" needs it"
            )));
        }
        if let Some((field, _)) = foreign.iter().find(|(_, set)| *set) {
            return Err(err(format!(
                "security.{field} is set but mode = \"{mode}\" does not use it — remove it or change the mode"
            )));
        }
        if self.mode != SecurityMode::Password && self.accounts.is_some() {
            return Err(err(format!(
                "security.accounts is set but mode = \"{mode}\" does not use it"
            )));
        }
        if let Some(user) = &self.user {
            check_identity("security.user", user)?;
        }
        for (field, list) in [
            ("policy", &self.policy),
            ("monitors", &self.monitors),
            ("nodes", &self.nodes),
        ] {
            if list.len() > MAX_IDENTITIES {
                return Err(err(format!(
                    "security.{field}: {} identities, at most {MAX_IDENTITIES}",
                    list.len()
                )));
            }
            for id in list {
                check_identity(&format!("security.{field}"), id)?;
            }
        }
        Ok(())
    }

    /// Checks that the role has someone to talk to (a node with no `policy` would refuse every
    /// observation; a policy with no `nodes` every report).
    pub fn validate_for(&self, role: Role) -> Result<(), ConfigError> {
        if !self.is_authenticated() {
            return Ok(());
        }
        let (field, list, what) = match role {
            Role::Node => ("policy", &self.policy, "publish observations and control"),
            Role::Policy => ("nodes", &self.nodes, "publish reports and alarms"),
        };
        if list.is_empty() {
            return Err(err(format!(
                "security.{field} is empty: name the identities that may {what} (certificate common names or user names)"
            )));
        }
        if role == Role::Node && self.mode == SecurityMode::Password && self.accounts.is_none() {
            return Err(err(
                "security.accounts is missing: a node in mode = \"password\" needs the `user:password` lines it accepts".to_owned(),
            ));
        }
        Ok(())
    }

    /// Checks the endpoints against the mode: `tls/` endpoints under `tls`, none of them
    /// otherwise (a `tcp/` endpoint under `tls` would be a door without a lock).
    pub fn check_endpoints<'a>(
        &self,
        endpoints: impl IntoIterator<Item = &'a String>,
    ) -> Result<(), ConfigError> {
        for endpoint in endpoints {
            check_endpoint_syntax(endpoint)?;
            let tls = endpoint.starts_with("tls/");
            match self.mode {
                SecurityMode::Tls if !tls => {
                    return Err(err(format!(
                        "endpoint `{endpoint}`: mode = \"tls\" accepts only tls/ endpoints (e.g. tls/0.0.0.0:7447)"
                    )));
                }
                SecurityMode::None | SecurityMode::Password if tls => {
                    return Err(err(format!(
                        "endpoint `{endpoint}`: a tls/ endpoint needs [security] mode = \"tls\" with ca, certificate and private_key"
                    )));
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// The zenoh options (path, JSON5 value) that enforce this section for `role` on `keys`.
    pub fn zenoh_options(
        &self,
        role: Role,
        keys: &Keys,
    ) -> Result<Vec<(String, String)>, ConfigError> {
        self.validate()?;
        self.validate_for(role)?;
        let mut options = Vec::new();
        let path = |p: &Option<PathBuf>, field: &str| -> Result<String, ConfigError> {
            let p = p.as_ref().expect("validated");
            readable(p, field)?;
            Ok(json_string(&p.display().to_string()))
        };
        match self.mode {
            SecurityMode::None => return Ok(options),
            SecurityMode::Tls => {
                let tls = "transport/link/tls";
                let ca = path(&self.ca, "ca")?;
                let cert = path(&self.certificate, "certificate")?;
                let key = path(&self.private_key, "private_key")?;
                options.push((format!("{tls}/root_ca_certificate"), ca));
                options.push((format!("{tls}/listen_certificate"), cert.clone()));
                options.push((format!("{tls}/listen_private_key"), key.clone()));
                options.push((format!("{tls}/connect_certificate"), cert));
                options.push((format!("{tls}/connect_private_key"), key));
                options.push((format!("{tls}/enable_mtls"), "true".to_owned()));
            }
            SecurityMode::Password => {
                let auth = "transport/auth/usrpwd";
                let file = self.password_file.as_ref().expect("validated");
                readable(file, "password_file")?;
                let text = std::fs::read_to_string(file)
                    .map_err(|e| err(format!("security.password_file {}: {e}", file.display())))?;
                let password = text.lines().next().unwrap_or("").trim();
                if password.is_empty() {
                    return Err(err(format!(
                        "security.password_file {}: the first line (the password) is empty",
                        file.display()
                    )));
                }
                let user = self.user.as_deref().expect("validated");
                options.push((format!("{auth}/user"), json_string(user)));
                options.push((format!("{auth}/password"), json_string(password)));
                if self.accounts.is_some() {
                    options.push((
                        format!("{auth}/dictionary_file"),
                        path(&self.accounts, "accounts")?,
                    ));
                }
            }
        }
        options.push(("access_control".to_owned(), self.acl(role, keys)));
        if role == Role::Node {
            // The node reads its own drop counters (`denials`); the list above denies every
            // remote query, the admin space's included.
            options.push(("adminspace/enabled".to_owned(), "true".to_owned()));
            options.push(("adminspace/permissions/read".to_owned(), "true".to_owned()));
            options.push((
                "adminspace/permissions/write".to_owned(),
                "false".to_owned(),
            ));
        }
        Ok(options)
    }

    /// The access-control list for `role` (zenoh 1.x `access_control`, JSON5).
    fn acl(&self, role: Role, keys: &Keys) -> String {
        let subject_field = match self.mode {
            SecurityMode::Password => "usernames",
            _ => "cert_common_names",
        };
        let input = [keys.obs.as_str(), keys.control.as_str()];
        let output = [keys.report.as_str(), keys.alarm.as_str()];
        // (id, flow, message, keys) — rules the node side and the policy side mirror.
        let (rules, grants): (Vec<Rule<'_>>, Vec<Grant<'_>>) = match role {
            Role::Node => (
                vec![
                    ("policy-publishes-input", "ingress", "put", &input),
                    (
                        "node-subscribes-input",
                        "egress",
                        "declare_subscriber",
                        &input,
                    ),
                    (
                        "peer-subscribes-output",
                        "ingress",
                        "declare_subscriber",
                        &output,
                    ),
                    ("node-publishes-output", "egress", "put", &output),
                ],
                vec![
                    (
                        "policy",
                        &self.policy,
                        vec![
                            "policy-publishes-input",
                            "node-subscribes-input",
                            "peer-subscribes-output",
                            "node-publishes-output",
                        ],
                    ),
                    (
                        "monitors",
                        &self.monitors,
                        vec!["peer-subscribes-output", "node-publishes-output"],
                    ),
                ],
            ),
            Role::Policy => (
                vec![
                    ("node-publishes-output", "ingress", "put", &output),
                    (
                        "peer-subscribes-output",
                        "egress",
                        "declare_subscriber",
                        &output,
                    ),
                    (
                        "node-subscribes-input",
                        "ingress",
                        "declare_subscriber",
                        &input,
                    ),
                    ("policy-publishes-input", "egress", "put", &input),
                ],
                vec![(
                    "nodes",
                    &self.nodes,
                    vec![
                        "node-publishes-output",
                        "peer-subscribes-output",
                        "node-subscribes-input",
                        "policy-publishes-input",
                    ],
                )],
            ),
        };
        let rules: Vec<String> = rules
            .iter()
            .map(|(id, flow, message, keys)| {
                format!(
                    "{{id:{},permission:\"allow\",flows:[\"{flow}\"],messages:[\"{message}\"],key_exprs:{}}}",
                    json_string(id),
                    json_list(keys.iter().copied())
                )
            })
            .collect();
        let grants: Vec<_> = grants
            .into_iter()
            .filter(|(_, ids, _)| !ids.is_empty())
            .collect();
        let mut subjects: Vec<String> = grants
            .iter()
            .map(|(id, ids, _)| {
                format!(
                    "{{id:{},{subject_field}:{}}}",
                    json_string(id),
                    json_list(ids.iter().map(String::as_str))
                )
            })
            .collect();
        let mut policies: Vec<String> = grants
            .iter()
            .map(|(id, _, rules)| {
                format!(
                    "{{id:{},rules:{},subjects:[{}]}}",
                    json_string(&format!("{id}-rights")),
                    json_list(rules.iter().copied()),
                    json_string(id)
                )
            })
            .collect();
        if role == Role::Node {
            // Every authenticated peer learns that the node subscribes to its input (a subject
            // without properties matches every link). Without that, zenoh would not even send a
            // forbidden publication; with it, the publication reaches the node's list, which
            // drops it and counts it (`Faults::acl_denied`).
            subjects.push("{id:\"linked-peers\"}".to_owned());
            policies.push(
                "{id:\"linked-peers-rights\",rules:[\"node-subscribes-input\"],subjects:[\"linked-peers\"]}"
                    .to_owned(),
            );
        }
        format!(
            "{{enabled:true,default_permission:\"deny\",rules:[{}],subjects:[{}],policies:[{}]}}",
            rules.join(","),
            subjects.join(","),
            policies.join(",")
        )
    }

    /// What will be enforced, in words (`rafail node --check-config`).
    pub fn describe(&self, role: Role, keys: &Keys) -> String {
        let mut out = String::new();
        let list = |ids: &[String]| {
            if ids.is_empty() {
                "nobody".to_owned()
            } else {
                ids.join(", ")
            }
        };
        match self.mode {
            SecurityMode::None => {
                out.push_str(
                    "security: none — no authentication and no access control: any process that reaches an endpoint can publish observations, start, reset or silence the node and forge alarms (a lab bench only)\n",
                );
                return out;
            }
            SecurityMode::Tls => out.push_str(&format!(
                "security: mutual TLS — peers must present a certificate signed by {}; this process presents {} (key {}); identities are certificate common names\n",
                shown(&self.ca),
                shown(&self.certificate),
                shown(&self.private_key)
            )),
            SecurityMode::Password => out.push_str(&format!(
                "security: user/password — this process is `{}`{}; identities are user names; traffic is not encrypted\n",
                self.user.as_deref().unwrap_or("?"),
                match &self.accounts {
                    Some(a) => format!(", accepting the accounts in {}", a.display()),
                    None => String::new(),
                }
            )),
        }
        out.push_str("access control: everything not listed below is denied\n");
        match role {
            Role::Node => {
                out.push_str(&format!(
                    "  publish on {} and {}: {} (anyone else's publication is dropped and counted in the reports' acl_denied)\n",
                    keys.obs,
                    keys.control,
                    list(&self.policy)
                ));
                let mut readers = self.policy.clone();
                readers.extend(self.monitors.iter().cloned());
                out.push_str(&format!(
                    "  subscribe to {} and {}: {}\n",
                    keys.report,
                    keys.alarm,
                    list(&readers)
                ));
            }
            Role::Policy => {
                out.push_str(&format!(
                    "  take reports and alarms ({} and {}) from: {}\n",
                    keys.report,
                    keys.alarm,
                    list(&self.nodes)
                ));
                out.push_str(&format!(
                    "  send observations and control ({} and {}) to: {}\n",
                    keys.obs,
                    keys.control,
                    list(&self.nodes)
                ));
            }
        }
        out
    }
}

/// One access-control rule: id, flow, message kind, key expressions.
type Rule<'a> = (&'a str, &'a str, &'a str, &'a [&'a str; 2]);
/// A subject of the access-control list: its id, identities and the rules it gets.
type Grant<'a> = (&'a str, &'a [String], Vec<&'a str>);
/// A field of the section and whether it is set.
type Field<'a> = (&'a str, bool);

fn shown(path: &Option<PathBuf>) -> String {
    path.as_ref()
        .map_or_else(|| "?".to_owned(), |p| p.display().to_string())
}

/// `tcp/<host>:<port>` or `tls/<host>:<port>` (zenoh's own parser would answer a typo with a
/// raw JSON5 error).
fn check_endpoint_syntax(endpoint: &str) -> Result<(), ConfigError> {
    let fix = "write tcp/<host>:<port> or tls/<host>:<port>, e.g. tcp/127.0.0.1:7447";
    let shown = endpoint.escape_debug().take(120).collect::<String>();
    let Some((protocol, address)) = endpoint.split_once('/') else {
        return Err(err(format!("endpoint `{shown}`: not an endpoint; {fix}")));
    };
    if !matches!(protocol, "tcp" | "tls") {
        return Err(err(format!(
            "endpoint `{shown}`: protocol `{}` is not built in (tcp and tls are); {fix}",
            protocol.escape_debug()
        )));
    }
    // The address may carry zenoh's `#` or `?` options after the port.
    let address = address.split(['#', '?']).next().unwrap_or("");
    let port_ok = address
        .rsplit_once(':')
        .is_some_and(|(host, port)| !host.is_empty() && port.parse::<u16>().is_ok());
    if !port_ok {
        return Err(err(format!(
            "endpoint `{shown}`: the address needs a host and a port (0-65535); {fix}"
        )));
    }
    Ok(())
}

/// An identity: 1-256 printable characters, no spaces at either end.
fn check_identity(field: &str, id: &str) -> Result<(), ConfigError> {
    let printable = id.chars().all(|c| !c.is_control());
    if id.is_empty() || id.len() > MAX_IDENTITY || !printable || id.trim() != id {
        return Err(err(format!(
            "{field}: `{}` is not an identity (1-{MAX_IDENTITY} printable characters, no surrounding spaces)",
            id.escape_debug()
        )));
    }
    Ok(())
}

/// A file the transport will read: present, a regular file, at most [`MAX_FILE`] bytes.
fn readable(path: &Path, field: &str) -> Result<(), ConfigError> {
    let meta = std::fs::metadata(path).map_err(|e| {
        err(format!(
            "security.{field} {}: cannot read: {e}",
            path.display()
        ))
    })?;
    if !meta.is_file() || meta.len() > MAX_FILE {
        return Err(err(format!(
            "security.{field} {}: not a regular file of at most {MAX_FILE} bytes",
            path.display()
        )));
    }
    Ok(())
}

pub(crate) fn json_string(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if (c as u32) < 0x20 => out.push_str(&format!("\\u{:04x}", c as u32)),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

pub(crate) fn json_list<'a>(items: impl IntoIterator<Item = &'a str>) -> String {
    format!(
        "[{}]",
        items
            .into_iter()
            .map(json_string)
            .collect::<Vec<_>>()
            .join(",")
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{NodeConfig, ZenohSettings};

    /// A scratch directory with placeholder certificate, key, password and account files
    /// (zenoh reads them only when a session opens).
    fn files(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("rafail-security-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for file in ["ca.pem", "node.pem", "node.key", "accounts.txt"] {
            std::fs::write(dir.join(file), "placeholder\n").unwrap();
        }
        std::fs::write(dir.join("node.secret"), "s3cret\n").unwrap();
        dir
    }

    fn keys() -> Keys {
        Keys::new("ur10e", "pickplace").unwrap()
    }

    fn parse(text: &str, dir: &Path) -> Result<NodeConfig, ConfigError> {
        NodeConfig::from_toml(text, "node.toml", dir)
    }

    const TLS: &str = r#"
[zenoh]
listen = ["tls/0.0.0.0:7447"]
[security]
mode = "tls"
ca = "ca.pem"
certificate = "node.pem"
private_key = "node.key"
policy = ["ur10e-policy"]
monitors = ["operator-console"]
"#;

    #[test]
    fn a_tls_section_becomes_mutual_tls_and_a_deny_by_default_acl() {
        let dir = files("tls");
        let config = parse(TLS, &dir).unwrap();
        assert_eq!(
            config.security.ca.as_deref(),
            Some(dir.join("ca.pem").as_path())
        );
        let z = config
            .zenoh
            .to_zenoh_secured(&config.security, Role::Node, &keys())
            .unwrap();
        let get = |key: &str| z.get_json(key).unwrap();
        assert_eq!(get("transport/link/tls/enable_mtls"), "true");
        assert_eq!(get("access_control/enabled"), "true");
        assert_eq!(get("access_control/default_permission"), "\"deny\"");
        let acl = get("access_control");
        for needle in [
            "rafail/ur10e/pickplace/obs",
            "rafail/ur10e/pickplace/alarm",
            "ur10e-policy",
            "operator-console",
            "cert_common_names",
        ] {
            assert!(acl.contains(needle), "{needle} in {acl}");
        }
        // The node reads its drop counters from its own admin space, which nobody else may query.
        assert_eq!(get("adminspace/enabled"), "true");
        assert_eq!(get("adminspace/permissions/write"), "false");
        assert!(acl.contains("linked-peers-rights"), "{acl}");
        let text = config.security.describe(Role::Node, &keys());
        assert!(text.contains("publish on rafail/ur10e/pickplace/obs and rafail/ur10e/pickplace/control: ur10e-policy (anyone else"), "{text}");
        assert!(text.contains("ur10e-policy, operator-console"), "{text}");
        // The policy's side takes reports only from the node identities.
        let mut policy = config.security.clone();
        policy.nodes = vec!["rafail-node".to_owned()];
        let z = ZenohSettings::default()
            .to_zenoh_secured(&policy, Role::Policy, &keys())
            .unwrap();
        assert!(
            z.get_json("access_control")
                .unwrap()
                .contains("rafail-node")
        );
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn a_password_section_becomes_usrpwd_with_user_names() {
        let dir = files("password");
        let text = r#"
[security]
mode = "password"
user = "rafail-node"
password_file = "node.secret"
accounts = "accounts.txt"
policy = ["policy"]
"#;
        let config = parse(text, &dir).unwrap();
        let z = config
            .zenoh
            .to_zenoh_secured(&config.security, Role::Node, &keys())
            .unwrap();
        assert_eq!(
            z.get_json("transport/auth/usrpwd/user").unwrap(),
            "\"rafail-node\""
        );
        assert!(z.get_json("access_control").unwrap().contains("usernames"));
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn without_security_the_node_stays_on_this_machine() {
        let z = ZenohSettings::default()
            .to_zenoh_secured(&Security::default(), Role::Node, &keys())
            .unwrap();
        assert_eq!(
            z.get_json("listen/endpoints").unwrap(),
            "[\"tcp/127.0.0.1:0\"]"
        );
        assert_eq!(z.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(z.get_json("access_control/enabled").unwrap(), "false");
        // What the operator asks for wins.
        let open = ZenohSettings {
            listen: vec!["tcp/0.0.0.0:7447".to_owned()],
            multicast_scouting: Some(true),
            ..ZenohSettings::default()
        };
        let z = open
            .to_zenoh_secured(&Security::default(), Role::Node, &keys())
            .unwrap();
        assert_eq!(
            z.get_json("listen/endpoints").unwrap(),
            "[\"tcp/0.0.0.0:7447\"]"
        );
        assert_eq!(z.get_json("scouting/multicast/enabled").unwrap(), "true");
    }

    #[test]
    fn mistakes_in_the_security_section_are_reported_with_a_fix() {
        let dir = files("mistakes");
        let cases: &[(&str, &str)] = &[
            (
                "[security]\nmode = \"tls\"\ncertificate = \"node.pem\"\nprivate_key = \"node.key\"\npolicy = [\"p\"]",
                "security.ca is missing: mode = \"tls\" needs it",
            ),
            (
                "[security]\ncertificate = \"node.pem\"",
                "security.certificate is set but mode = \"none\" does not use it",
            ),
            (
                "[zenoh]\nlisten = [\"tcp/0.0.0.0:7447\"]\n[security]\nmode = \"tls\"\nca = \"ca.pem\"\ncertificate = \"node.pem\"\nprivate_key = \"node.key\"",
                "endpoint `tcp/0.0.0.0:7447`: mode = \"tls\" accepts only tls/ endpoints",
            ),
            (
                "[zenoh]\nconnect = [\"tls/10.0.0.2:7447\"]",
                "a tls/ endpoint needs [security] mode = \"tls\"",
            ),
            (
                "[security]\npolicy = [\" policy\"]",
                "security.policy: ` policy` is not an identity",
            ),
            (
                "[security]\nmode = \"kerberos\"",
                "unknown variant `kerberos`",
            ),
            (
                "[zenoh]\nlisten = [\"garbage\"]",
                "endpoint `garbage`: not an endpoint; write tcp/<host>:<port>",
            ),
            (
                "[zenoh]\nconnect = [\"udp/10.0.0.2:7447\"]",
                "protocol `udp` is not built in",
            ),
            (
                "[zenoh]\nlisten = [\"tcp/0.0.0.0\"]",
                "the address needs a host and a port",
            ),
            (
                "[security]\ncertificates = \"x\"",
                "unknown field `certificates`",
            ),
        ];
        for (text, expected) in cases {
            let e = parse(text, &dir).unwrap_err().0;
            assert!(e.contains(expected), "{text:?}: {e}");
        }
        // Checks that need the role or the files, made when the session is configured.
        let secured = |text: &str, role: Role| {
            let config = parse(text, &dir).unwrap();
            config
                .zenoh
                .to_zenoh_secured(&config.security, role, &keys())
                .unwrap_err()
                .0
        };
        let no_policy = TLS.replace("policy = [\"ur10e-policy\"]", "");
        assert!(secured(&no_policy, Role::Node).contains("security.policy is empty"));
        assert!(secured(TLS, Role::Policy).contains("security.nodes is empty"));
        let missing = TLS.replace("node.key", "absent.key");
        assert!(secured(&missing, Role::Node).contains("absent.key: cannot read"));
        let no_accounts = "[security]\nmode = \"password\"\nuser = \"n\"\npassword_file = \"node.secret\"\npolicy = [\"p\"]";
        assert!(secured(no_accounts, Role::Node).contains("security.accounts is missing"));
        std::fs::remove_dir_all(dir).unwrap();
    }
}
