//! Least privilege on the command plane: the role table of `config::AccessControl`, enforced
//! by the drivers' and the planner's sessions alike. Five peer sessions on 127.0.0.1 (the
//! drivers with the simulated rig, the planner, the camera node, the grounding service and a
//! viewer), named by Zenoh id or, with `--features tls`, by the common name of a certificate
//! of one CA. Every forbidden act is tried: with the access control on nothing of it reaches
//! the other side and the run goes on (or, for the deadman, stops safely); the same acts with
//! the access control off do reach it, so the test shows the policy is what stops them.
//!
//! | role      | may                                                            | forbidden act tried here                    |
//! |-----------|----------------------------------------------------------------|---------------------------------------------|
//! | planner   | declare `planner/alive/<name>`, query `arm/*/cmd`, subscribe    |                                             |
//! | drivers   | put `arm/*/state`, `arm/*/status`; token `arm/*/alive`; serve `arm/*/cmd` |                                  |
//! | camera    | put on the camera keys                                         | publish fake arm `state`                    |
//! | grounding | serve and answer on the grounding keys                         | query `arm/*/cmd`                           |
//! | viewer    | subscribe (anyone not named above)                             | query `cmd`; planner token under the holder's name; fake `state`; fake `status`; an arm's `alive` token; frames on the camera key; answer on the grounding key |
#![allow(clippy::unwrap_used, clippy::expect_used)]

use agdo_core::{Affordance, Arm, DepthImage, Frame, GroundingPlugin, Intrinsics};
use agdo_robots::camera::{FileFramePublisher, FrameSubscriber};
use agdo_robots::config::{self, AccessControl, Role, Settings, Subjects};
use agdo_robots::plane::{self, Action, ArmState, Dynamics, Lifecycle, Pose, Reference, StatusEvent};
use agdo_robots::remote::{GroundingServer, RemoteOptions, RemotePlugin};
use agdo_robots::sim::{Fault, SimOptions, SimRig};
use agdo_robots::{ClientError, ClientOptions, RigClient, RigKeys};
use std::time::{Duration, Instant};

const RIG: &str = "roles-cell";
const CAMERA_KEY: &str = "agdo/roles-cell/camera/rgbd";
const GROUNDING_KEY: &str = "agdo/roles-cell/grounding/svc";
const PLANNER: &str = "planner-1";
const ROLES: [&str; 5] = ["planner", "drivers", "camera", "grounding", "viewer"];

fn keys() -> RigKeys {
    RigKeys::new("agdo", RIG).unwrap()
}

/// How sessions prove who they are.
#[derive(Clone)]
enum Identity {
    /// A fixed Zenoh id per role.
    Zid,
    /// A certificate per role (common name = role) of one CA, over mutual TLS.
    #[cfg(feature = "tls")]
    Tls(std::sync::Arc<tls::Pki>),
}

fn zid(role: &str) -> String {
    let i = ROLES.iter().position(|r| *r == role).unwrap() + 1;
    format!("{i}{i}{i}{i}aaaabbbbcccc")
}

fn settings(identity: &Identity, role: &str, listen: Option<u16>, connect: &[u16], acl: bool) -> Settings {
    let mut s = config::loopback_settings(RIG, None, None);
    let scheme = match identity {
        Identity::Zid => "tcp",
        #[cfg(feature = "tls")]
        Identity::Tls(_) => "tls",
    };
    s.listen = listen.map(|p| format!("{scheme}/127.0.0.1:{p}")).into_iter().collect();
    s.connect = connect.iter().map(|p| format!("{scheme}/127.0.0.1:{p}")).collect();
    let subjects = |r: &str| match identity {
        Identity::Zid => Subjects { zids: vec![zid(r)], ..Default::default() },
        #[cfg(feature = "tls")]
        Identity::Tls(_) => Subjects { cert_common_names: vec![r.to_owned()], ..Default::default() },
    };
    match identity {
        Identity::Zid => s.zid = Some(zid(role)),
        #[cfg(feature = "tls")]
        Identity::Tls(pki) => s.tls = Some(pki.identity(role)),
    }
    if acl {
        s.access_control = Some(AccessControl {
            planner: subjects("planner"),
            drivers: subjects("drivers"),
            camera: subjects("camera"),
            grounding: subjects("grounding"),
            camera_keys: vec![CAMERA_KEY.into()],
            grounding_keys: vec![format!("{GROUNDING_KEY}/**")],
            routers: Default::default(),
        });
    }
    s
}

async fn open(identity: &Identity, role: &str, listen: Option<u16>, connect: &[u16], acl: bool) -> zenoh::Session {
    let side = if role == "drivers" { Role::Driver } else { Role::Planner };
    config::open(settings(identity, role, listen, connect, acl).to_zenoh(side).unwrap()).await.unwrap()
}

fn frame(w: u32, h: u32) -> Frame {
    let rgb = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
    let depth = DepthImage::from_millimetres(w, h, &vec![500; (w * h) as usize]).unwrap();
    let intrinsics = Intrinsics { width: w, height: h, fx: 30.0, fy: 30.0, ppx: w as f64 / 2.0, ppy: h as f64 / 2.0 };
    Frame { id: 0, rgb, depth: Some(depth), intrinsics: Some(intrinsics) }
}

fn long_move(y: f64) -> Action {
    Action::MoveCartesian {
        pose: Pose::top_down([0.55, y, 0.2], 0.0),
        reference: Reference::Absolute,
        dynamics: Dynamics::uniform(0.05),
        guards: vec![],
    }
}

fn script(size: usize) -> agdo_core::scripted::ScriptedPlugin {
    let text =
        format!("size: [{size}, {size}]\nprompts:\n  grasp_sleeve:\n    - blobs: [{{ x: 2, y: 2, sigma: 2 }}]\n");
    agdo_core::scripted::ScriptedPlugin::from_text(&text, std::path::Path::new("inline"), std::path::Path::new("."))
        .unwrap()
}

/// Which forbidden acts reached their target.
#[derive(Debug, Default, PartialEq)]
struct Reached {
    viewer_command: bool,
    grounding_command: bool,
    viewer_state: bool,
    camera_state: bool,
    viewer_status: bool,
    viewer_alive_token: bool,
    viewer_frames: bool,
    viewer_grounding_answer: bool,
    viewer_planner_token_kept_the_arm_moving: bool,
}

impl Reached {
    fn all() -> Self {
        Self {
            viewer_command: true,
            grounding_command: true,
            viewer_state: true,
            camera_state: true,
            viewer_status: true,
            viewer_alive_token: true,
            viewer_frames: true,
            viewer_grounding_answer: true,
            viewer_planner_token_kept_the_arm_moving: true,
        }
    }
}

/// The planner's client: a stale state stream only after 2 s, so that a lost driver token
/// and a stream gone quiet tell apart.
fn options() -> ClientOptions {
    ClientOptions {
        planner_name: Some(PLANNER.into()),
        state_stale_after: Duration::from_secs(2),
        ..ClientOptions::default()
    }
}

/// Whether a query to `arm/left/cmd` from `session` is answered at all.
async fn command_answered(session: &zenoh::Session) -> bool {
    let cmd = plane::Command {
        command_id: plane::CommandId::new("forged-1").unwrap(),
        arm: Arm::Left,
        issued_at_ms: plane::now_ms(),
        deadline_ms: plane::now_ms() + 5000,
        action: Action::GripperMove { width: 0.01, speed: 0.1 },
        planner: Some(PLANNER.into()),
    };
    let replies = session
        .get(keys().cmd(Arm::Left))
        .payload(plane::encode(&cmd).unwrap())
        .encoding(plane::encoding_of::<plane::Command>())
        .timeout(Duration::from_millis(600))
        .await
        .unwrap();
    matches!(tokio::time::timeout(Duration::from_millis(800), replies.recv_async()).await, Ok(Ok(r)) if r.result().is_ok())
}

fn fake_state(seq: u64) -> zenoh::bytes::ZBytes {
    let state = ArmState {
        arm: Arm::Left,
        seq,
        stamp_ms: plane::now_ms(),
        mode: plane::RobotMode::Idle,
        q: [0.0; 7],
        dq: [0.0; 7],
        tcp: Pose::top_down([0.7, 0.5, 0.5], 0.0),
        gripper: plane::GripperState { width: 0.0, is_grasped: true },
        errors: vec![],
        active_command: None,
        lease_holder: Some(PLANNER.into()),
    };
    plane::encode(&state).unwrap()
}

async fn run_table(identity: Identity, acl: bool) -> Reached {
    let mut reached = Reached::default();
    let (d, p) = (config::free_loopback_port().unwrap(), config::free_loopback_port().unwrap());
    let drivers = open(&identity, "drivers", Some(d), &[], acl).await;
    let rig = SimRig::spawn(&drivers, keys(), SimOptions { speedup: 2.0, ..SimOptions::default() }).await.unwrap();
    let planner = open(&identity, "planner", Some(p), &[d], acl).await;
    let camera = open(&identity, "camera", None, &[p], acl).await;
    let grounding = open(&identity, "grounding", None, &[p, d], acl).await;
    let viewer = open(&identity, "viewer", None, &[d, p], acl).await;
    let client = RigClient::connect(&planner, keys(), options()).await.unwrap();
    let left = client.arm(Arm::Left);
    let t = Duration::from_secs(10);
    left.execute(Action::GripperMove { width: 0.05, speed: 0.1 }, t).await.unwrap();

    // Commands from a viewer and from the grounding service.
    reached.viewer_command = command_answered(&viewer).await;
    reached.grounding_command = command_answered(&grounding).await;

    // Fake state from the viewer and the camera node.
    let before = left.state().unwrap().seq;
    viewer.put(keys().state(Arm::Left), fake_state(1 << 40)).encoding(plane::encoding_of::<ArmState>()).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let seq = left.state().unwrap().seq;
    assert!(seq > before, "the real state stream goes on");
    reached.viewer_state = seq >= 1 << 40;
    camera.put(keys().state(Arm::Left), fake_state(1 << 41)).encoding(plane::encoding_of::<ArmState>()).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    reached.camera_state = left.state().unwrap().seq >= 1 << 41;
    // A forged state with a huge seq would hide the real ones after it: connect afresh.
    drop(client);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let client = RigClient::connect(&planner, keys(), options()).await.unwrap();
    let left = client.arm(Arm::Left);

    // A forged `aborted` for a pending motion.
    let ticket = left.send(left.command(long_move(0.25), t)).await.unwrap();
    let forged = StatusEvent {
        command_id: ticket.command.command_id.clone(),
        arm: Arm::Left,
        status: Lifecycle::Aborted,
        stamp_ms: plane::now_ms(),
        errors: vec![],
        reason: Some("forged".into()),
        guard_triggered: None,
    };
    tokio::time::sleep(Duration::from_millis(100)).await;
    viewer
        .put(keys().status(Arm::Left), plane::encode(&forged).unwrap())
        .encoding(plane::encoding_of::<StatusEvent>())
        .await
        .unwrap();
    match left.outcome(&ticket).await {
        Ok(outcome) => assert_eq!(outcome.event.status, Lifecycle::Succeeded),
        Err(ClientError::Ended { reason, .. }) if reason == "forged" => {
            // Believed: the planner would go on while the arm still moves. Stop it here.
            reached.viewer_status = true;
            left.execute(Action::Stop, t).await.unwrap();
        }
        Err(other) => panic!("the motion should have ended by itself: {other}"),
    }

    // A driver token for the right arm from the viewer, then the right driver dies mid-motion:
    // only with the forged token still seen does the planner miss the loss (and wait for the
    // state stream to go stale instead).
    let token = viewer.liveliness().declare_token(keys().alive(Arm::Right)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let right = client.arm(Arm::Right);
    let ticket = right.send(right.command(long_move(-0.25), t)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    rig.inject(Arm::Right, Fault::Die);
    match right.outcome(&ticket).await.unwrap_err() {
        ClientError::DriverLost { .. } => {}
        ClientError::StateStale { .. } => reached.viewer_alive_token = true,
        other => panic!("expected the driver's loss, got {other}"),
    }
    drop(token);

    // Frames on the camera key: the camera node's and the viewer's.
    let dir = tempfile::tempdir().unwrap();
    frame(32, 24).save_dir(dir.path()).unwrap();
    let publisher = FileFramePublisher::spawn(&camera, CAMERA_KEY, dir.path(), 20.0).await.unwrap();
    let subscriber = FrameSubscriber::declare(&planner, CAMERA_KEY).await.unwrap();
    let fake = agdo_robots::camera::encode_frame(&frame(16, 12), 1, 1).unwrap();
    let mut got_real = false;
    for _ in 0..20 {
        viewer.put(CAMERA_KEY, fake.clone()).encoding(agdo_robots::camera::encoding()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
        if let Ok(f) = subscriber.latest_frame(Duration::from_secs(3)).await {
            match f.rgb.dimensions() {
                (16, 12) => reached.viewer_frames = true,
                _ => got_real = true,
            }
        }
    }
    assert!(got_real, "the camera node's frames arrive");
    publisher.stop().await;

    // A grounding service on its key, and a forged one from the viewer on the same key.
    let (planner2, grounding2, viewer2) = (planner.clone(), grounding.clone(), viewer.clone());
    let forged_served = tokio::task::spawn_blocking(move || {
        let real = GroundingServer::serve(&grounding2, GROUNDING_KEY, Box::new(script(16))).unwrap();
        // The same model as the real one: a pool client leaves out a replica that serves
        // another, so only the access control may keep this one out.
        let forged = GroundingServer::serve(&viewer2, GROUNDING_KEY, Box::new(script(16))).unwrap();
        std::thread::sleep(Duration::from_millis(300));
        let remote = RemotePlugin::connect(
            &planner2,
            &RemoteOptions {
                key: GROUNDING_KEY.into(),
                timeout: Duration::from_secs(3),
                connect_timeout: Duration::from_secs(3),
            },
        )
        .unwrap();
        let prompt = [Affordance::new("grasp_sleeve").unwrap()];
        for _ in 0..3 {
            remote.ground(&frame(16, 16), &prompt).unwrap();
        }
        assert!(real.served() >= 1, "the grounding service answers");
        forged.served()
    })
    .await
    .unwrap();
    reached.viewer_grounding_answer = forged_served > 0;

    // The deadman: a viewer declares the holder's own token name, then the planner goes
    // away mid-motion. Only the planner's own token counts, so the arm must stop.
    let status = viewer.declare_subscriber(keys().status(Arm::Left)).await.unwrap();
    let forged_token = viewer.liveliness().declare_token(keys().planner_alive(PLANNER)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let ticket = left.send(left.command(long_move(-0.05), Duration::from_secs(20))).await.unwrap();
    let id = ticket.command.command_id.clone();
    drop(client);
    planner.close().await.unwrap();
    let gone = Instant::now();
    let mut stopped = false;
    while gone.elapsed() < Duration::from_millis(1500) {
        let Ok(Ok(sample)) = tokio::time::timeout(Duration::from_millis(200), status.recv_async()).await else {
            continue;
        };
        let event: StatusEvent = plane::decode(sample.payload(), Some(sample.encoding())).unwrap();
        if event.command_id == id && event.status.is_terminal() {
            assert_eq!(event.status, Lifecycle::Aborted, "{event:?}");
            stopped = true;
            break;
        }
    }
    reached.viewer_planner_token_kept_the_arm_moving = !stopped;
    if acl {
        assert!(stopped, "the arm stops within 1.5 s of the planner's end");
    }
    drop(forged_token);
    rig.shutdown().await;
    for s in [camera, grounding, viewer, drivers] {
        let _ = s.close().await;
    }
    reached
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap()
}

fn check(identity: Identity) {
    let rt = runtime();
    let guarded = rt.block_on(async {
        tokio::time::timeout(Duration::from_secs(60), run_table(identity.clone(), true)).await.expect("timed out")
    });
    assert_eq!(guarded, Reached::default(), "with access control, no forbidden act reaches its target");
    let open = rt.block_on(async {
        tokio::time::timeout(Duration::from_secs(60), run_table(identity, false)).await.expect("timed out")
    });
    assert_eq!(open, Reached::all(), "without access control, every forbidden act reaches its target");
}

#[test]
fn each_role_only_does_its_own_acts_by_zid() {
    check(Identity::Zid);
}

#[cfg(feature = "tls")]
#[test]
fn each_role_only_does_its_own_acts_by_certificate() {
    check(Identity::Tls(std::sync::Arc::new(tls::Pki::new())));
}

#[cfg(feature = "tls")]
mod tls {
    use agdo_robots::config::TlsSettings;
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, KeyPair};

    /// One CA and a folder of role certificates made on demand.
    pub struct Pki {
        dir: tempfile::TempDir,
        ca: rcgen::Certificate,
        key: KeyPair,
    }

    impl Pki {
        pub fn new() -> Self {
            let key = KeyPair::generate().unwrap();
            let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
            params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
            params.distinguished_name.push(DnType::CommonName, "agdo roles test CA");
            let ca = params.self_signed(&key).unwrap();
            Self { dir: tempfile::tempdir().unwrap(), ca, key }
        }

        /// A certificate whose common name is `role`, valid for 127.0.0.1.
        pub fn identity(&self, role: &str) -> TlsSettings {
            let ca_path = self.dir.path().join("ca.pem");
            let cert_path = self.dir.path().join(format!("{role}.pem"));
            let key_path = self.dir.path().join(format!("{role}.key"));
            if !cert_path.exists() {
                let key = KeyPair::generate().unwrap();
                let mut params = CertificateParams::new(vec!["127.0.0.1".into(), "localhost".into()]).unwrap();
                params.distinguished_name.push(DnType::CommonName, role);
                let cert = params.signed_by(&key, &self.ca, &self.key).unwrap();
                std::fs::write(&ca_path, self.ca.pem()).unwrap();
                std::fs::write(&cert_path, cert.pem()).unwrap();
                std::fs::write(&key_path, key.serialize_pem()).unwrap();
            }
            TlsSettings {
                root_ca_certificate: ca_path,
                certificate: cert_path,
                private_key: key_path,
                mutual: true,
                verify_name_on_connect: true,
            }
        }
    }
}
