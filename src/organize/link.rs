//! The planner's link to the arms: a tokio runtime, a Zenoh session and the rig client, and
//! for `--robot sim` an in-process simulated rig on a second loopback peer session. While the
//! link is open it holds a process-wide stop hook (`crate::stop`), so that a panic anywhere
//! stops both arms before the process ends.

use agdo_core::Arm;
use agdo_core::geometry::Calibration;
use agdo_robots::{Action, ClientOptions, Outcome, RigClient, RigKeys, SafetyEnvelope, SimOptions, SimRig};
use anyhow::{Context, Result};
use nalgebra::Point3;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// A connected rig.
pub struct RobotLink {
    // First, so that it is dropped before the runtime and the client.
    stop_hook: Option<crate::stop::Registration>,
    rt: tokio::runtime::Runtime,
    client: Option<Arc<RigClient>>,
    /// Set by the stop hook: nothing more is sent once the process is going down.
    halted: Arc<AtomicBool>,
    sim: Option<SimRig>,
    sessions: Vec<zenoh::Session>,
    pub description: String,
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().context("starting tokio")
}

impl RobotLink {
    /// Two simulated FR3s served in process over a loopback Zenoh peer pair.
    pub fn simulated(rig: &str, envelope: SafetyEnvelope, speedup: f64) -> Result<Self> {
        let rt = runtime()?;
        let keys = RigKeys::new("agdo", rig)?;
        let (client, sim, sessions) = rt.block_on(async {
            let pair = agdo_robots::LoopbackPair::open().await?;
            let options = SimOptions { speedup, envelope: envelope.clone(), ..Default::default() };
            let sim = SimRig::spawn(&pair.listener, keys.clone(), options).await?;
            let client_options = ClientOptions { envelope, ..Default::default() };
            let client = RigClient::connect(&pair.connector, keys, client_options).await?;
            anyhow::Ok((client, sim, vec![pair.listener, pair.connector]))
        })?;
        Ok(Self::new(rt, client, Some(sim), sessions, format!("simulated rig `{rig}` (in process, x{speedup} speed)")))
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
        Ok(Self::new(rt, client, None, vec![session], format!("rig `{rig}` over Zenoh")))
    }

    fn new(
        rt: tokio::runtime::Runtime,
        client: RigClient,
        sim: Option<SimRig>,
        sessions: Vec<zenoh::Session>,
        description: String,
    ) -> Self {
        let client = Arc::new(client);
        let halted = Arc::new(AtomicBool::new(false));
        let (weak, handle, latch) = (Arc::downgrade(&client), rt.handle().clone(), halted.clone());
        let hook = crate::stop::register(move || {
            latch.store(true, Ordering::SeqCst);
            let Some(client) = weak.upgrade() else { return };
            // Twice: the second catches a command that was already on its way.
            for pause in [Duration::ZERO, Duration::from_millis(200)] {
                std::thread::sleep(pause);
                if let Err(e) = handle.block_on(client.stop_all()) {
                    tracing::error!(error = %e, "stopping the arms on the way out failed");
                }
            }
        });
        Self { rt, client: Some(client), halted, stop_hook: Some(hook), sim, sessions, description }
    }

    fn client(&self) -> Result<&RigClient> {
        self.client.as_deref().context("robot link is closed")
    }

    /// Commands put on the wire so far.
    pub fn commands_sent(&self) -> u64 {
        self.client.as_deref().map(RigClient::commands_sent).unwrap_or(0)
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
        if self.halted.load(Ordering::SeqCst) {
            anyhow::bail!("the arms were stopped on the way out; nothing more is sent");
        }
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
        self.stop_hook = None;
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
