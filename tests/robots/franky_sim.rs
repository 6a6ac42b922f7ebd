//! The Python robot-PC driver (`robots/driver`) against `franky-sim`: two simulated FR3s
//! speaking the real libfranka protocol on 127.x addresses, driven over Zenoh by the Rust
//! `RigClient`; the simulated TCP must end where the command said. Also the driver's own
//! unit tests of its command mapping.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use super::run;
use agdo_core::Arm;
use agdo_robots::config;
use agdo_robots::plane::{Action, Dynamics, Pose, Reference};
use agdo_robots::{ClientOptions, RigClient, RigKeys};
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

fn python() -> String {
    std::env::var("AGDO_PYTHON").unwrap_or_else(|_| "/var/cache/agdo/venv/bin/python".into())
}

fn driver_dir() -> std::path::PathBuf {
    crate::common::repo("robots/driver")
}

/// The franky-sim rig process; closing its standard input stops it.
pub(crate) struct SimProcess(Child);

impl Drop for SimProcess {
    fn drop(&mut self) {
        drop(self.0.stdin.take());
        for _ in 0..50 {
            if matches!(self.0.try_wait(), Ok(Some(_))) {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

pub(crate) fn spawn_rig(rig: &str, port: u16) -> SimProcess {
    let mut child = Command::new(python())
        .args(["-m", "agdo_fr3_driver.franky_sim_rig", "--rig", rig, "--listen", &format!("tcp/127.0.0.1:{port}")])
        .env("PYTHONPATH", driver_dir())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start the franky-sim rig (python with franky-control, franky-sim, eclipse-zenoh)");
    let stdout = child.stdout.take().expect("stdout");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if line.trim() == "ready" {
                let _ = tx.send(());
            }
        }
    });
    let process = SimProcess(child);
    rx.recv_timeout(Duration::from_secs(90)).expect("the franky-sim rig printed `ready`");
    process
}

#[test]
fn python_driver_moves_two_franky_sim_arms_where_commanded() {
    run(Duration::from_secs(120), async move {
        let port = config::free_loopback_port().unwrap();
        let _rig = spawn_rig("fsim", port);
        let session =
            config::open(config::loopback_settings("fsim", None, Some(port)).to_zenoh(config::Role::Planner).unwrap())
                .await
                .unwrap();
        let keys = RigKeys::new("agdo", "fsim").unwrap();
        let options = ClientOptions {
            connect_timeout: Duration::from_secs(30),
            reply_timeout: Duration::from_secs(3),
            state_stale_after: Duration::from_secs(1),
            ..ClientOptions::default()
        };
        let client = RigClient::connect(&session, keys, options).await.unwrap();
        let timeout = Duration::from_secs(20);
        let moves = Arm::BOTH.map(|arm| {
            let client = &client;
            async move {
                let a = client.arm(arm);
                let start = a.state().unwrap().tcp;
                let side = if arm == Arm::Left { 1.0 } else { -1.0 };
                let target = Pose {
                    position: [start.position[0] - 0.05, start.position[1] + 0.05 * side, start.position[2] - 0.08],
                    orientation: start.orientation,
                };
                let action = Action::MoveCartesian {
                    pose: target,
                    reference: Reference::Absolute,
                    dynamics: Dynamics::uniform(0.2),
                    guards: vec![],
                };
                a.execute(action, timeout).await.unwrap();
                // The simulated arm tracks its trajectory through an impedance controller;
                // on a loaded machine it may trail the finished trajectory for a moment.
                let mut p = a.state().unwrap().tcp.position;
                let mut err = f64::INFINITY;
                for _ in 0..60 {
                    p = a.state().unwrap().tcp.position;
                    err = (0..3).map(|i| (p[i] - target.position[i]).powi(2)).sum::<f64>().sqrt();
                    if err < 0.003 {
                        break;
                    }
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                assert!(err < 0.005, "{arm}: TCP {p:?} should be at {:?} (off by {err:.4} m)", target.position);
                a.execute(Action::GripperMove { width: 0.05, speed: 0.1 }, timeout).await.unwrap();
                let mut width = f64::NAN;
                for _ in 0..40 {
                    width = a.state().unwrap().gripper.width;
                    if (width - 0.05).abs() < 0.003 {
                        break;
                    }
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                assert!((width - 0.05).abs() < 0.003, "{arm}: gripper at {width}");
                // Outside the driver's envelope: refused with the reason.
                let low =
                    Pose { position: [start.position[0], start.position[1], 0.0], orientation: start.orientation };
                let refused = Action::MoveCartesian {
                    pose: low,
                    reference: Reference::Absolute,
                    dynamics: Dynamics::uniform(0.2),
                    guards: vec![],
                };
                let err = a.check(&a.command(refused, timeout)).unwrap_err();
                assert!(err.to_string().contains("table"), "{err}");
            }
        });
        let [left, right] = moves;
        tokio::join!(left, right);
    });
}

#[test]
fn python_driver_unit_tests_pass() {
    let out = Command::new(python())
        .args(["-m", "unittest", "discover", "-s", "tests", "-t", "."])
        .current_dir(driver_dir())
        .output()
        .expect("run python");
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "driver unit tests failed:\n{text}");
    assert!(text.contains("OK"), "{text}");
}
