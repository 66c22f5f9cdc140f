//! A node with `[security] mode = "tls"`: a CA and certificates made here (rcgen; no private
//! key is checked in), mutual TLS on loopback, the access-control list from `security.rs`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use rafail_node::config::{LoopSettings, Mode, NodeConfig, ZenohSettings};
use rafail_node::wire::Command;
use rafail_node::{Keys, Role, Security, SecurityMode};
use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair, KeyUsagePurpose};
use zenoh::Wait;

use crate::common::*;

/// A certificate authority that signs the test's identities.
struct Authority {
    issuer: Issuer<'static, KeyPair>,
    pem: String,
}

impl Authority {
    fn new(name: &str) -> Authority {
        let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params.distinguished_name.push(DnType::CommonName, name);
        params.key_usages = vec![
            KeyUsagePurpose::KeyCertSign,
            KeyUsagePurpose::DigitalSignature,
        ];
        let key = KeyPair::generate().unwrap();
        let pem = params.self_signed(&key).unwrap().pem();
        Authority {
            issuer: Issuer::new(params, key),
            pem,
        }
    }

    /// Writes the CA certificate into `dir`; returns its path.
    fn write(&self, dir: &Path) -> PathBuf {
        let path = dir.join("ca.pem");
        std::fs::write(&path, &self.pem).unwrap();
        path
    }

    /// A certificate for `common_name` (valid for the name `localhost`) and its key, written
    /// into `dir`.
    fn identity(&self, dir: &Path, common_name: &str) -> (PathBuf, PathBuf) {
        let mut params = CertificateParams::new(vec!["localhost".to_owned()]).unwrap();
        params
            .distinguished_name
            .push(DnType::CommonName, common_name);
        let key = KeyPair::generate().unwrap();
        let cert = params.signed_by(&key, &self.issuer).unwrap();
        let (cert_path, key_path) = (
            dir.join(format!("{common_name}.pem")),
            dir.join(format!("{common_name}.key")),
        );
        std::fs::write(&cert_path, cert.pem()).unwrap();
        std::fs::write(&key_path, key.serialize_pem()).unwrap();
        (cert_path, key_path)
    }
}

const ROBOT: &str = "security-tls";
const NODE: &str = "rafail-node";
const POLICY: &str = "ur10e-policy";
const MONITOR: &str = "operator-console";

/// The `[security]` of a process presenting `common_name`'s certificate.
fn tls(ca: &Path, dir: &Path, authority: &Authority, common_name: &str) -> Security {
    let (certificate, private_key) = authority.identity(dir, common_name);
    Security {
        mode: SecurityMode::Tls,
        ca: Some(ca.to_owned()),
        certificate: Some(certificate),
        private_key: Some(private_key),
        policy: vec![POLICY.to_owned()],
        monitors: vec![MONITOR.to_owned()],
        nodes: vec![NODE.to_owned()],
        ..Security::default()
    }
}

/// Loopback zenoh settings on `scheme/localhost:port`.
fn endpoint_settings(scheme: &str, listen: Option<u16>, connect: Option<u16>) -> ZenohSettings {
    let mut z = ZenohSettings::loopback(Mode::Peer, None, None);
    z.listen = listen
        .map(|p| format!("{scheme}/localhost:{p}"))
        .into_iter()
        .collect();
    z.connect = connect
        .map(|p| format!("{scheme}/localhost:{p}"))
        .into_iter()
        .collect();
    z
}

fn keys() -> Keys {
    Keys::new(ROBOT, "pickplace").unwrap()
}

/// A session as a policy or monitor with `security`, listening on `listen` (or a random
/// loopback port) and connecting to the `connect` ports.
fn client(security: &Security, listen: Option<u16>, connect: &[u16], wait: bool) -> Peer {
    let mut settings = endpoint_settings("tls", listen, None);
    settings.connect = connect
        .iter()
        .map(|p| format!("tls/localhost:{p}"))
        .collect();
    let config = settings
        .to_zenoh_secured(security, Role::Policy, &keys())
        .unwrap();
    Peer::from_config(config, ROBOT, wait)
}

fn peers(peer: &Peer) -> usize {
    peer.session.info().peers_zid().wait().count()
}

#[test]
fn a_tls_node_takes_input_only_from_the_policy_and_reports_only_to_its_monitors() {
    let dir = Scratch::new("security-tls");
    let authority = Authority::new("rafail test CA");
    let ca = authority.write(&dir.0);
    let port = free_port();
    let node_config = NodeConfig {
        robot: ROBOT.to_owned(),
        zenoh: endpoint_settings("tls", Some(port), None),
        timing: LoopSettings {
            rate_hz: Some(50.0),
            ..LoopSettings::default()
        },
        security: tls(&ca, &dir.0, &authority, NODE),
    };
    let node = start_node(&node_config, Default::default());

    // The policy: connects, is subscribed to, gets reports, and its observations count. It
    // listens on a port of its own too, which the intruder below connects to directly.
    let policy_port = free_port();
    let policy_security = tls(&ca, &dir.0, &authority, POLICY);
    let policy = client(&policy_security, Some(policy_port), &[port], true);
    policy.put(&blind(1, None), 0);
    assert!(policy.wait_evaluated(0, 1), "the policy's observation");
    policy.command(Command::Start { episode: 1 });
    assert!(eventually(TIMEOUT, || node.faults().controls == 1));

    // A monitor: authenticated, gets reports, but may not publish observations or control.
    let monitor = client(&tls(&ca, &dir.0, &authority, MONITOR), None, &[port], false);
    assert!(
        monitor.wait_for(TIMEOUT, |c| !c.reports.is_empty()),
        "the monitor gets reports"
    );
    // An intruder: a certificate of the network's CA with a common name the node does not
    // know. It connects, and gets nothing through in either direction.
    let intruder_security = tls(&ca, &dir.0, &authority, "intruder");
    let intruder = client(&intruder_security, None, &[port, policy_port], false);
    assert!(
        eventually(TIMEOUT, || peers(&intruder) >= 2),
        "the intruder links to the node and to the policy"
    );
    let before = node.faults();
    for (i, peer) in [&monitor, &intruder].into_iter().enumerate() {
        for seq in 0..5 {
            peer.put(&blind(100 + seq, None), 7 + i as u32);
        }
        peer.command(Command::Reset);
        peer.command(Command::Start { episode: 99 });
        // And a forged alarm: the policy's own rules take alarms from the node only.
        let keys = keys();
        peer.session
            .put(keys.alarm, b"forged alarm".as_slice())
            .wait()
            .unwrap();
    }
    // A session with a certificate of another CA, claiming the policy's name, and a session
    // without TLS: neither gets a link.
    let other_dir = dir.path("other");
    std::fs::create_dir_all(&other_dir).unwrap();
    let forger_authority = Authority::new("another CA");
    let forger_ca = forger_authority.write(&other_dir);
    let forger = client(
        &tls(&forger_ca, &other_dir, &forger_authority, POLICY),
        None,
        &[port],
        false,
    );
    let plain = Peer::from_config(
        endpoint_settings("tcp", None, Some(port))
            .to_zenoh()
            .unwrap(),
        ROBOT,
        false,
    );
    for seq in 0..5 {
        forger.put(&blind(200 + seq, None), 9);
        plain.put(&blind(300 + seq, None), 9);
    }
    forger.command(Command::Reset);
    plain.command(Command::Reset);

    // The policy's next observation is evaluated after all of that: nothing else arrived.
    policy.put(&blind(2, None), 1);
    assert!(policy.wait_evaluated(1, 2), "the policy still gets through");
    std::thread::sleep(Duration::from_millis(300));
    let after = node.faults();
    assert_eq!(
        (after.received, after.controls, after.episodes),
        (before.received + 1, before.controls, before.episodes),
        "only the policy's observation reached the node: {before:?} -> {after:?}"
    );
    // The monitor's and the intruder's 5 observations, Reset and Start each were sent, dropped
    // by the node's access-control list and counted there.
    assert!(
        eventually(TIMEOUT, || node.faults().acl_denied == 14),
        "denied publications counted: {:?}",
        node.faults()
    );
    assert_eq!(
        peers(&forger),
        0,
        "a certificate of another CA gets no link"
    );
    assert_eq!(peers(&plain), 0, "a session without TLS gets no link");
    let reports = |peer: &Peer| peer.wait_for(Duration::ZERO, |c| !c.reports.is_empty());
    assert!(!reports(&intruder), "the intruder got reports");
    assert!(!reports(&forger) && !reports(&plain));
    assert!(
        policy.wait_for(Duration::ZERO, |c| c.alarms.is_empty()),
        "a forged alarm reached the policy"
    );
    drop((policy, monitor, intruder, forger, plain));
    node.stop().unwrap();
}
