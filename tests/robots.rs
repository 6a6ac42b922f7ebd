//! The FR3 command plane end to end over real in-process Zenoh peers on 127.0.0.1: the
//! planner's `RigClient` on one session drives the simulated rig (`SimRig`) on the other,
//! and the Python driver for real arms against `franky-sim`. Every test runs on a
//! multi-thread runtime under a timeout and waits on matching status, not on fixed sleeps.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use agdo_core::{Arm, Frame};
use agdo_robots::config::{self, LoopbackPair, Role};
use agdo_robots::plane::{Action, Dynamics, ForceAxis, ForceGuard, Lifecycle, Pose, Reference, error_flag};
use agdo_robots::sim::{Fault, SimOptions, SimRig};
use agdo_robots::{ClientError, ClientOptions, RigClient, RigKeys, SafetyEnvelope};
use std::future::Future;
use std::time::{Duration, Instant};

pub(crate) mod franky_sim;

const T: Duration = Duration::from_secs(5);

/// The robot tests run one at a time: each starts real-time simulated arms, and on a
/// two-core machine overlapping ones would starve each other's control loops.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Run an async test body on a multi-thread runtime with a hard timeout.
pub(crate) fn run<F: Future<Output = ()>>(limit: Duration, body: F) {
    let _serial = SERIAL.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    rt.block_on(async {
        tokio::time::timeout(limit, body).await.expect("test timed out");
    });
}

fn keys() -> RigKeys {
    RigKeys::new("agdo", "test-cell").unwrap()
}

fn fast_sim() -> SimOptions {
    SimOptions { speedup: 8.0, ..SimOptions::default() }
}

async fn rig(sim: SimOptions, client: ClientOptions) -> (LoopbackPair, SimRig, RigClient) {
    let pair = LoopbackPair::open().await.unwrap();
    let rig = SimRig::spawn(&pair.listener, keys(), sim).await.unwrap();
    let client = RigClient::connect(&pair.connector, keys(), client).await.unwrap();
    (pair, rig, client)
}

/// The first state sample that satisfies `pred` (state arrives at 50 Hz).
async fn settle(arm: &agdo_robots::ArmClient, pred: impl Fn(&agdo_robots::ArmState) -> bool) -> agdo_robots::ArmState {
    for _ in 0..300 {
        if let Some(state) = arm.state().filter(|s| pred(s)) {
            return state;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    panic!("{} arm: state never settled: {:?}", arm.arm(), arm.state());
}

fn move_to(p: [f64; 3], factor: f64) -> Action {
    Action::MoveCartesian {
        pose: Pose::top_down(p, 0.0),
        reference: Reference::Absolute,
        dynamics: Dynamics::uniform(factor),
        guards: vec![],
    }
}

fn side(arm: Arm) -> f64 {
    match arm {
        Arm::Left => 1.0,
        Arm::Right => -1.0,
    }
}

async fn pick_and_place(client: &RigClient, arm: Arm) {
    let a = client.arm(arm);
    let y = 0.15 * side(arm);
    a.execute(Action::GripperHoming, T).await.unwrap();
    a.execute(move_to([0.45, y, 0.15], 0.4), T).await.unwrap();
    let descent = Action::MoveCartesian {
        pose: Pose::translation([0.0, 0.0, -0.12]),
        reference: Reference::Relative,
        dynamics: Dynamics::uniform(0.1),
        guards: vec![ForceGuard { axis: ForceAxis::Z, above_n: 5.0 }],
    };
    let touched = a.execute(descent, T).await.unwrap();
    assert_eq!(touched.event.guard_triggered, Some(0), "the descent stops on the surface");
    // The fingertips, 8 mm below the TCP, stopped on the surface (pressed in by at most the
    // guard's force over the surface's stiffness).
    let tip = a.state().unwrap().tcp.position[2] - agdo_robots::sim::arm::FINGERTIP_BELOW_TCP;
    assert!(tip > 0.045 && tip < 0.05, "{arm}: fingertips stopped at z = {tip}");
    let grasp =
        Action::GripperGrasp { width: 0.03, speed: 0.1, force: 20.0, epsilon_inner: 0.005, epsilon_outer: 0.005 };
    a.execute(grasp, T).await.unwrap();
    assert!(a.state().unwrap().gripper.is_grasped, "{arm}: object held");
    let lift = Action::MoveCartesian {
        pose: Pose::translation([0.0, 0.0, 0.1]),
        reference: Reference::Relative,
        dynamics: Dynamics::uniform(0.3),
        guards: vec![],
    };
    a.execute(lift, T).await.unwrap();
    let place = [0.55, 0.3 * side(arm), 0.12];
    let waypoints = Action::MoveCartesianWaypoints {
        waypoints: vec![
            agdo_robots::plane::Waypoint {
                pose: Pose::top_down([0.5, 0.25 * side(arm), 0.2], 0.3),
                reference: Reference::Absolute,
            },
            agdo_robots::plane::Waypoint { pose: Pose::top_down(place, 0.3), reference: Reference::Absolute },
        ],
        dynamics: Dynamics::uniform(0.4),
        guards: vec![],
    };
    a.execute(waypoints, T).await.unwrap();
    let state = a.state().unwrap();
    let p = state.tcp.position;
    let err = ((p[0] - place[0]).powi(2) + (p[1] - place[1]).powi(2) + (p[2] - place[2]).powi(2)).sqrt();
    assert!(err < 1e-3, "{arm}: TCP {p:?} should be at {place:?}");
    a.execute(Action::GripperMove { width: 0.08, speed: 0.1 }, T).await.unwrap();
    let state = a.state().unwrap();
    assert!(!state.gripper.is_grasped && (state.gripper.width - 0.08).abs() < 1e-9, "{arm}: released");
}

#[test]
fn pick_and_place_on_both_arms_succeeds() {
    run(Duration::from_secs(30), async {
        let sim = SimOptions { surface_z: Some(0.05), ..fast_sim() };
        let (_pair, rig, client) = rig(sim, ClientOptions::default()).await;
        rig.place_object(Arm::Left, Some(0.03));
        rig.place_object(Arm::Right, Some(0.03));
        tokio::join!(pick_and_place(&client, Arm::Left), pick_and_place(&client, Arm::Right));
        assert!(client.commands_sent() >= 14);
        rig.shutdown().await;
    });
}

#[test]
fn refused_commands_end_rejected_with_the_reason() {
    run(Duration::from_secs(20), async {
        let loose = SafetyEnvelope { workspace_max: [0.9, 0.9, 0.9], ..SafetyEnvelope::default() };
        let (_pair, rig, client) = rig(fast_sim(), ClientOptions { envelope: loose, ..ClientOptions::default() }).await;
        let left = client.arm(Arm::Left);

        // Outside the client's envelope: refused before anything is sent.
        let before = client.commands_sent();
        let err = left.execute(move_to([0.45, 0.0, 0.0], 0.2), T).await.unwrap_err();
        assert!(matches!(err, ClientError::Refused(agdo_robots::Refusal::BelowTable { .. }, Arm::Left)), "{err}");
        assert_eq!(client.commands_sent(), before, "a refused command never leaves the planner");

        // Inside the client's looser box but outside the driver's: the driver refuses it.
        let err = left.execute(move_to([0.3, 0.0, 0.8], 0.2), T).await.unwrap_err();
        assert_eq!(err.status(), Some(Lifecycle::Rejected), "{err}");
        assert!(err.to_string().contains("workspace"), "{err}");

        // An injected refusal.
        rig.inject(Arm::Left, Fault::RefuseNext("brakes engaged".into()));
        let started = Instant::now();
        let err = left.execute(move_to([0.45, 0.1, 0.2], 0.2), T).await.unwrap_err();
        assert!(matches!(&err, ClientError::Rejected { reason, .. } if reason == "brakes engaged"), "{err}");
        assert!(started.elapsed() < T);
        // The arm still works afterwards.
        left.execute(move_to([0.45, 0.1, 0.2], 0.3), T).await.unwrap();
        rig.shutdown().await;
    });
}

#[test]
fn reflex_error_aborts_with_the_flag_until_recovered() {
    run(Duration::from_secs(20), async {
        let (_pair, rig, client) = rig(fast_sim(), ClientOptions::default()).await;
        let right = client.arm(Arm::Right);
        rig.inject(Arm::Right, Fault::ReflexMidMotion(0.5));
        let started = Instant::now();
        let err = right.execute(move_to([0.5, -0.2, 0.15], 0.3), T).await.unwrap_err();
        assert!(started.elapsed() < T);
        match &err {
            ClientError::Ended { status, errors, .. } => {
                assert_eq!(*status, Lifecycle::Aborted);
                assert!(errors.iter().any(|e| e == error_flag::CARTESIAN_REFLEX), "{errors:?}");
            }
            other => panic!("expected an aborted motion, got {other}"),
        }
        let err = right.execute(move_to([0.5, -0.2, 0.15], 0.3), T).await.unwrap_err();
        assert!(err.to_string().contains("reflex"), "{err}");
        right.execute(Action::RecoverErrors, T).await.unwrap();
        let state = settle(right, |s| s.errors.is_empty()).await;
        assert_eq!(state.mode, agdo_robots::plane::RobotMode::Idle);
        right.execute(move_to([0.5, -0.2, 0.15], 0.3), T).await.unwrap();
        rig.shutdown().await;
    });
}

#[test]
fn lost_driver_fails_the_pending_command() {
    run(Duration::from_secs(20), async {
        // A long state timeout so that only the vanished token can end the command.
        let options = ClientOptions { state_stale_after: Duration::from_secs(3), ..ClientOptions::default() };
        let (_pair, rig, client) = rig(SimOptions { speedup: 1.0, ..SimOptions::default() }, options).await;
        let left = client.arm(Arm::Left);
        let ticket = left.send(left.command(move_to([0.6, 0.3, 0.1], 0.05), Duration::from_secs(10))).await.unwrap();
        let started = Instant::now();
        rig.inject(Arm::Left, Fault::Die);
        let err = left.outcome(&ticket).await.unwrap_err();
        assert!(matches!(err, ClientError::DriverLost { arm: Arm::Left, .. }), "{err}");
        assert!(started.elapsed() < Duration::from_secs(2), "noticed after {:?}", started.elapsed());
        assert!(!left.driver_alive());
        rig.shutdown().await;
    });
}

#[test]
fn stale_state_stream_fails_the_pending_command() {
    run(Duration::from_secs(20), async {
        let (_pair, rig, client) =
            rig(SimOptions { speedup: 1.0, ..SimOptions::default() }, ClientOptions::default()).await;
        let right = client.arm(Arm::Right);
        let ticket = right.send(right.command(move_to([0.6, -0.3, 0.1], 0.05), Duration::from_secs(10))).await.unwrap();
        let started = Instant::now();
        rig.inject(Arm::Right, Fault::FreezeState);
        let err = right.outcome(&ticket).await.unwrap_err();
        assert!(matches!(err, ClientError::StateStale { arm: Arm::Right, age_ms, .. } if age_ms >= 300), "{err}");
        assert!(started.elapsed() < Duration::from_secs(2), "noticed after {:?}", started.elapsed());
        assert!(right.driver_alive(), "the token stays; only the stream went quiet");
        rig.shutdown().await;
    });
}

/// A driver whose state publisher goes on while its control loop hangs: samples keep coming
/// with the sequence counting up, the stamp standing still. Judged by the driver's stamp, the
/// stream is stale.
#[test]
fn a_state_stream_whose_stamps_stand_still_is_stale() {
    run(Duration::from_secs(20), async {
        let (_pair, rig, client) =
            rig(SimOptions { speedup: 1.0, ..SimOptions::default() }, ClientOptions::default()).await;
        let right = client.arm(Arm::Right);
        let ticket = right.send(right.command(move_to([0.6, -0.3, 0.1], 0.05), Duration::from_secs(10))).await.unwrap();
        let seq_before = right.state().unwrap().seq;
        let started = Instant::now();
        rig.inject(Arm::Right, Fault::StallStamps);
        let err = right.outcome(&ticket).await.unwrap_err();
        assert!(matches!(err, ClientError::StateStale { arm: Arm::Right, age_ms, .. } if age_ms >= 300), "{err}");
        assert!(started.elapsed() < Duration::from_secs(2), "noticed after {:?}", started.elapsed());
        assert!(right.state().unwrap().seq > seq_before + 10, "samples kept coming");
        rig.shutdown().await;
    });
}

#[test]
fn retried_command_id_executes_once() {
    run(Duration::from_secs(20), async {
        let (_pair, rig, client) = rig(fast_sim(), ClientOptions::default()).await;
        let left = client.arm(Arm::Left);
        rig.inject(Arm::Left, Fault::DropNextReply);
        let command = left.command(move_to([0.45, 0.2, 0.25], 0.3), T);
        let id = command.command_id.clone();
        let before = client.commands_sent();
        let outcome = left.execute_command(command.clone()).await.unwrap();
        assert_eq!(outcome.event.status, Lifecycle::Succeeded);
        assert_eq!(client.commands_sent() - before, 2, "the lost reply was retried once");
        assert_eq!(rig.executions(Arm::Left, &id), 1);
        // Resending the finished command: answered as a duplicate, not executed again.
        let ticket = left.send(command).await.unwrap();
        assert!(ticket.reply.duplicate);
        assert_eq!(ticket.reply.last_status, Some(Lifecycle::Succeeded));
        left.outcome(&ticket).await.unwrap();
        assert_eq!(rig.executions(Arm::Left, &id), 1);
        rig.shutdown().await;
    });
}

#[test]
fn delayed_replies_still_succeed_and_missing_planner_halts_the_arm() {
    run(Duration::from_secs(20), async {
        let pair = LoopbackPair::open().await.unwrap();
        let rig =
            SimRig::spawn(&pair.listener, keys(), SimOptions { speedup: 1.0, ..SimOptions::default() }).await.unwrap();
        let client = RigClient::connect(&pair.connector, keys(), ClientOptions::default()).await.unwrap();
        rig.inject(Arm::Right, Fault::DelayReplies(Duration::from_millis(150)));
        let outcome = client.execute(Arm::Right, Action::GripperMove { width: 0.07, speed: 0.2 }, T).await.unwrap();
        assert!(outcome.elapsed >= Duration::from_millis(150), "{:?}", outcome.elapsed);

        // Watch the left arm's status with a plain subscriber, then let the planner vanish.
        let status = pair.connector.declare_subscriber(keys().status(Arm::Left)).await.unwrap();
        let left = client.arm(Arm::Left);
        let ticket = left.send(left.command(move_to([0.6, 0.3, 0.1], 0.05), Duration::from_secs(10))).await.unwrap();
        drop(client);
        let started = Instant::now();
        loop {
            let sample = status.recv_async().await.unwrap();
            let event: agdo_robots::StatusEvent =
                agdo_robots::plane::decode(sample.payload(), Some(sample.encoding())).unwrap();
            if event.command_id == ticket.command.command_id && event.status.is_terminal() {
                assert_eq!(event.status, Lifecycle::Aborted);
                assert!(event.reason.unwrap_or_default().contains("planner"));
                break;
            }
        }
        assert!(started.elapsed() < Duration::from_secs(2));
        rig.shutdown().await;
    });
}

#[test]
fn camera_frames_from_a_directory_arrive_as_core_frames() {
    run(Duration::from_secs(20), async {
        let dir = tempfile::tempdir().unwrap();
        let rgb = image::RgbImage::from_fn(32, 24, |x, y| image::Rgb([x as u8 * 8, y as u8 * 10, 99]));
        let mm: Vec<u16> = (0..32 * 24).map(|i| if i % 7 == 0 { 0 } else { 400 + i as u16 }).collect();
        let depth = agdo_core::DepthImage::from_millimetres(32, 24, &mm).unwrap();
        let intrinsics = agdo_core::Intrinsics { width: 32, height: 24, fx: 30.5, fy: 30.7, ppx: 16.2, ppy: 11.9 };
        let frame = Frame { id: 0, rgb, depth: Some(depth), intrinsics: Some(intrinsics) };
        frame.save_dir(dir.path()).unwrap();

        let pair = LoopbackPair::open().await.unwrap();
        let key = "agdo/test-cell/camera/rgbd";
        let subscriber = agdo_robots::camera::FrameSubscriber::declare(&pair.connector, key).await.unwrap();
        let publisher =
            agdo_robots::camera::FileFramePublisher::spawn(&pair.listener, key, dir.path(), 20.0).await.unwrap();
        let got = subscriber.latest_frame(Duration::from_secs(5)).await.unwrap();
        assert_eq!(got.rgb, frame.rgb);
        assert_eq!(got.intrinsics, frame.intrinsics);
        assert_eq!(got.depth, frame.depth);
        publisher.stop().await;
        let silent = agdo_robots::camera::FrameSubscriber::declare(&pair.connector, "agdo/none/camera").await.unwrap();
        assert!(silent.latest_frame(Duration::from_millis(200)).await.is_err());
    });
}

#[test]
fn sim_arms_subcommand_serves_the_plane() {
    run(Duration::from_secs(40), async {
        let port = config::free_loopback_port().unwrap();
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_agdo"))
            .args(["sim-arms", "--rig", "cli-cell", "--listen", &format!("tcp/127.0.0.1:{port}")])
            .args(["--speedup", "5", "--run-for", "20"])
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let session =
            config::open(config::loopback_settings("cli-cell", None, Some(port)).to_zenoh(Role::Planner).unwrap())
                .await
                .unwrap();
        let keys = RigKeys::new("agdo", "cli-cell").unwrap();
        let client = RigClient::connect(&session, keys, ClientOptions::default()).await.unwrap();
        client.execute(Arm::Right, move_to([0.4, -0.1, 0.3], 0.3), T).await.unwrap();
        let p = client.arm(Arm::Right).state().unwrap().tcp.position;
        assert!((p[0] - 0.4).abs() < 1e-3 && (p[1] + 0.1).abs() < 1e-3 && (p[2] - 0.3).abs() < 1e-3, "{p:?}");
        client.stop_all().await.unwrap();
        child.kill().unwrap();
        child.wait().unwrap();
        let bad = std::process::Command::new(env!("CARGO_BIN_EXE_agdo"))
            .args(["sim-arms", "--rig", "bad rig", "--run-for", "1"])
            .output()
            .unwrap();
        assert!(!bad.status.success());
        assert!(String::from_utf8_lossy(&bad.stderr).contains("rig name"), "{}", String::from_utf8_lossy(&bad.stderr));
    });
}

#[test]
fn camera_node_encoder_matches_the_rust_decoder() {
    let script = "import sys, numpy as np\n\
sys.path.insert(0, 'robots/camera')\n\
from realsense_node import encode\n\
rgb = np.arange(4 * 3 * 3, dtype=np.uint8).reshape(3, 4, 3)\n\
depth = np.array([[0, 500, 1000, 1500], [1, 2, 3, 4], [5, 6, 7, 65535]], dtype=np.uint16)\n\
intr = {'width': 4, 'height': 3, 'fx': 600.0, 'fy': 601.0, 'ppx': 2.0, 'ppy': 1.5}\n\
sys.stdout.buffer.write(encode(rgb, depth, intr, 7, 0.001))\n";
    let python = std::env::var("AGDO_PYTHON").unwrap_or_else(|_| "/var/cache/agdo/venv/bin/python".into());
    let out = std::process::Command::new(python)
        .args(["-c", script])
        .current_dir(crate::common::root())
        .output()
        .expect("run python");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (header, frame) = agdo_robots::camera::decode_frame(&out.stdout, 1).unwrap();
    assert_eq!(header.seq, 7);
    assert_eq!(frame.rgb.get_pixel(1, 0).0, [3, 4, 5]);
    let depth = frame.depth.unwrap();
    assert_eq!(depth.at(1, 0), Some(0.5));
    assert_eq!(depth.at(0, 0), None);
    assert_eq!(frame.intrinsics.unwrap().fy, 601.0);
}
