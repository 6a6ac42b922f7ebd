//! The command plane over mutual TLS on 127.0.0.1 with the access control matching the
//! planner by certificate common name: the planner's commands execute, a peer holding a
//! certificate of the same CA under another name cannot take the rig (its token does not
//! reach the drivers, so the lease stays with the planner), and a peer without a certificate
//! of that CA does not get in at all. The full role table is `roles.rs`. Built only with
//! `--features tls`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use agdo_core::Arm;
use agdo_robots::config::{self, AccessControl, Role, Settings, Subjects, TlsSettings};
use agdo_robots::plane::Action;
use agdo_robots::sim::{SimOptions, SimRig};
use agdo_robots::{ClientError, ClientOptions, RigClient, RigKeys};
use rcgen::{BasicConstraints, Certificate, CertificateParams, DnType, IsCa, KeyPair};
use std::path::Path;
use std::time::Duration;

const T: Duration = Duration::from_secs(5);

struct Ca {
    cert: Certificate,
    key: KeyPair,
}

fn authority(name: &str) -> Ca {
    let key = KeyPair::generate().unwrap();
    let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params.distinguished_name.push(DnType::CommonName, name);
    let cert = params.self_signed(&key).unwrap();
    Ca { cert, key }
}

/// A certificate for `common_name`, valid for 127.0.0.1, with its CA, written as PEM files.
fn identity(dir: &Path, ca: &Ca, common_name: &str) -> TlsSettings {
    let key = KeyPair::generate().unwrap();
    let mut params = CertificateParams::new(vec!["127.0.0.1".to_string(), "localhost".to_string()]).unwrap();
    params.distinguished_name.push(DnType::CommonName, common_name);
    let cert = params.signed_by(&key, &ca.cert, &ca.key).unwrap();
    let write = |name: &str, text: String| {
        let path = dir.join(format!("{common_name}-{name}.pem"));
        std::fs::write(&path, text).unwrap();
        path
    };
    TlsSettings {
        root_ca_certificate: write("ca", ca.cert.pem()),
        certificate: write("cert", cert.pem()),
        private_key: write("key", key.serialize_pem()),
        mutual: true,
        verify_name_on_connect: true,
    }
}

fn settings(listen: Option<u16>, connect: Option<u16>, tls: TlsSettings) -> Settings {
    let mut settings = config::loopback_settings("tls-cell", None, None);
    settings.listen = listen.map(|p| format!("tls/127.0.0.1:{p}")).into_iter().collect();
    settings.connect = connect.map(|p| format!("tls/127.0.0.1:{p}")).into_iter().collect();
    settings.tls = Some(tls);
    settings
}

#[test]
fn only_the_planner_certificate_may_command_over_mutual_tls() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    rt.block_on(async {
        tokio::time::timeout(Duration::from_secs(30), body()).await.expect("test timed out");
    });
}

async fn body() {
    let dir = tempfile::tempdir().unwrap();
    let ca = authority("agdo test cell CA");
    let driver_tls = identity(dir.path(), &ca, "driver");
    let driver = |port| {
        let mut s = settings(Some(port), None, driver_tls.clone());
        let planner = Subjects { cert_common_names: vec!["planner".into()], ..Default::default() };
        s.access_control = Some(AccessControl { planner, ..Default::default() });
        s
    };
    let (driver_session, port) = config::open_on_free_port(driver, Role::Driver).await.unwrap();
    let keys = RigKeys::new("agdo", "tls-cell").unwrap();
    let rig = SimRig::spawn(&driver_session, keys.clone(), SimOptions { speedup: 8.0, ..SimOptions::default() })
        .await
        .unwrap();

    let planner = settings(None, Some(port), identity(dir.path(), &ca, "planner"));
    let planner_session = config::open(planner.to_zenoh(Role::Planner).unwrap()).await.unwrap();
    let client = RigClient::connect(&planner_session, keys.clone(), ClientOptions::default()).await.unwrap();
    client.execute(Arm::Left, Action::GripperMove { width: 0.05, speed: 0.1 }, T).await.unwrap();

    // Same CA, another name: its planner token never reaches the drivers, so the rig stays
    // with the planner and the intruder is refused, naming it.
    let quick = ClientOptions { reply_timeout: Duration::from_millis(300), retries: 0, ..ClientOptions::default() };
    let intruder = settings(None, Some(port), identity(dir.path(), &ca, "intruder"));
    let intruder_session = config::open(intruder.to_zenoh(Role::Planner).unwrap()).await.unwrap();
    match RigClient::connect(&intruder_session, keys.clone(), quick.clone()).await {
        Err(ClientError::RigHeld { holder, .. }) => assert_eq!(holder, client.planner()),
        Err(other) => panic!("expected the rig to be held by the planner, got {other}"),
        Ok(_) => panic!("a session with another certificate name took the rig"),
    }

    // A certificate of another CA: the driver refuses the handshake, nothing reaches the rig.
    let mut stranger_tls = identity(dir.path(), &authority("some other CA"), "planner");
    stranger_tls.root_ca_certificate = driver_tls.root_ca_certificate.clone();
    let stranger = settings(None, Some(port), stranger_tls);
    if let Ok(stranger_session) = config::open(stranger.to_zenoh(Role::Planner).unwrap()).await {
        let stranger_options = ClientOptions { connect_timeout: Duration::from_millis(800), ..quick };
        match RigClient::connect(&stranger_session, keys.clone(), stranger_options).await {
            Err(ClientError::NotReady { .. }) => {}
            Err(other) => panic!("expected the drivers to stay out of sight, got {other}"),
            Ok(_) => panic!("a peer with a certificate of another CA reached the drivers"),
        }
    }

    let width = client.arm(Arm::Left).state().unwrap().gripper.width;
    assert!((width - 0.05).abs() < 1e-9, "only the planner's command moved the gripper: {width}");
    rig.shutdown().await;
}
