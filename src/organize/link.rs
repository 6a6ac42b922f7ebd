//! The planner's link to the arms: a tokio runtime, a Zenoh session and the rig client, and
//! for `--robot sim` an in-process simulated rig on a second loopback peer session.

use agdo_core::Arm;
use agdo_core::geometry::Calibration;
use agdo_robots::{Action, ClientOptions, Outcome, RigClient, RigKeys, SafetyEnvelope, SimOptions, SimRig};
use anyhow::{Context, Result};
use nalgebra::Point3;
use std::time::Duration;

/// A connected rig.
pub struct RobotLink {
    rt: tokio::runtime::Runtime,
    client: Option<RigClient>,
    sim: Option<SimRig>,
    sessions: Vec<zenoh::Session>,
    listen_port: Option<u16>,
    pub description: String,
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().context("starting tokio")
}

impl RobotLink {
    /// Two simulated FR3s served in process over a loopback Zenoh peer pair.
    pub fn simulated(rig: &str, envelope: SafetyEnvelope, speedup: f64) -> Result<Self> {
        Self::simulated_with(rig, SimOptions { speedup, envelope, ..Default::default() })
    }

    /// Two simulated FR3s with the given options (e.g. a table surface and the world's grasp
    /// keys of a simulated cell).
    pub fn simulated_with(rig: &str, options: SimOptions) -> Result<Self> {
        let rt = runtime()?;
        let keys = RigKeys::new("agdo", rig)?;
        let (speedup, envelope) = (options.speedup, options.envelope.clone());
        let (client, sim, sessions, port) = rt.block_on(async {
            let pair = agdo_robots::LoopbackPair::open().await?;
            let sim = SimRig::spawn(&pair.listener, keys.clone(), options).await?;
            let client_options = ClientOptions { envelope, ..Default::default() };
            let client = RigClient::connect(&pair.connector, keys, client_options).await?;
            anyhow::Ok((client, sim, vec![pair.listener, pair.connector], pair.port))
        })?;
        Ok(Self {
            rt,
            client: Some(client),
            sim: Some(sim),
            sessions,
            listen_port: Some(port),
            description: format!("simulated rig `{rig}` (in process, x{speedup} speed)"),
        })
    }

    /// The loopback port the simulated rig's session listens on (a world connects there).
    pub fn listen_port(&self) -> Option<u16> {
        self.listen_port
    }

    /// The session the simulated rig serves on, or the planner's session on a real rig.
    pub fn session(&self) -> Option<&zenoh::Session> {
        self.sessions.first()
    }

    /// Run a future on the link's runtime.
    pub fn block_on<F: std::future::Future>(&self, f: F) -> F::Output {
        self.rt.block_on(f)
    }

    /// The yaw of an arm's top-down TCP in its base frame, from its state stream.
    pub fn tcp_yaw(&self, arm: Arm) -> Option<f64> {
        let q = self.client.as_ref()?.arm(arm).state()?.tcp.orientation;
        // The hand's x axis in the table plane.
        let (x, y, z, w) = (q[0], q[1], q[2], q[3]);
        Some((2.0 * (x * y + z * w)).atan2(1.0 - 2.0 * (y * y + z * z)))
    }

    /// An arm's gripper as its state stream last reported it.
    pub fn gripper(&self, arm: Arm) -> Option<agdo_robots::plane::GripperState> {
        self.client.as_ref()?.arm(arm).state().map(|s| s.gripper)
    }

    /// Execute prepared commands (their ids and actions as recorded), one per arm at the same
    /// time; each result in order. Issue time and deadline are set now.
    pub fn execute_commands(
        &self,
        commands: Vec<agdo_robots::Command>,
        timeout: Duration,
    ) -> Result<Vec<(Arm, Result<Outcome, agdo_robots::ClientError>)>> {
        let client = self.client()?;
        Ok(self.rt.block_on(async {
            let futures = commands.into_iter().map(|mut cmd| async move {
                let now = agdo_robots::plane::now_ms();
                cmd.issued_at_ms = now;
                cmd.deadline_ms = now + timeout.as_millis() as u64;
                (cmd.arm, client.arm(cmd.arm).execute_command(cmd).await)
            });
            futures::future::join_all(futures).await
        }))
    }

    /// Real drivers reached through the Zenoh settings file.
    pub fn zenoh(settings: &agdo_robots::Settings, envelope: SafetyEnvelope) -> Result<Self> {
        let rt = runtime()?;
        let keys = settings.keys()?;
        let rig = keys.rig().to_owned();
        let config = settings.to_zenoh(agdo_robots::Role::Planner)?;
        let (client, session) = rt.block_on(async {
            let session = agdo_robots::config::open(config).await?;
            let client = RigClient::connect(&session, keys, ClientOptions { envelope, ..Default::default() }).await?;
            anyhow::Ok((client, session))
        })?;
        Ok(Self {
            rt,
            client: Some(client),
            sim: None,
            sessions: vec![session],
            listen_port: None,
            description: format!("rig `{rig}` over Zenoh"),
        })
    }

    fn client(&self) -> Result<&RigClient> {
        self.client.as_ref().context("robot link is closed")
    }

    /// Commands put on the wire so far.
    pub fn commands_sent(&self) -> u64 {
        self.client.as_ref().map(RigClient::commands_sent).unwrap_or(0)
    }

    /// The arm's TCP in the world frame, from its state stream.
    pub fn tcp_world(&self, arm: Arm, calibration: &Calibration) -> Option<[f64; 3]> {
        let state = self.client.as_ref()?.arm(arm).state()?;
        let p = calibration.world_from_base.get(arm) * Point3::from(state.tcp.position);
        Some([p.x, p.y, p.z])
    }

    /// Execute one action per listed arm at the same time; each result in order.
    pub fn execute_parallel(
        &self,
        actions: Vec<(Arm, Action)>,
        timeout: Duration,
    ) -> Result<Vec<(Arm, Result<Outcome, agdo_robots::ClientError>)>> {
        let client = self.client()?;
        Ok(self.rt.block_on(async {
            let futures = actions
                .into_iter()
                .map(|(arm, action)| async move { (arm, client.execute(arm, action, timeout).await) });
            futures::future::join_all(futures).await
        }))
    }

    /// Stop both arms; errors are logged, not returned (this runs on the failure path).
    pub fn stop_all(&self) {
        if let Ok(client) = self.client()
            && let Err(e) = self.rt.block_on(client.stop_all())
        {
            tracing::error!(error = %e, "stopping the arms failed");
        }
    }

    /// Close the client, the simulated rig and the sessions.
    pub fn close(mut self) {
        let client = self.client.take();
        let sim = self.sim.take();
        let sessions = std::mem::take(&mut self.sessions);
        self.rt.block_on(async move {
            drop(client);
            if let Some(sim) = sim {
                sim.shutdown().await;
            }
            for s in sessions {
                let _ = s.close().await;
            }
        });
    }
}
