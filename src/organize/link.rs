//! The planner's link to the arms: a tokio runtime, a Zenoh session and the rig client, and
//! for `--robot sim` an in-process simulated rig on a second loopback peer session. A
//! [`LinkHandle`] lets other threads (the operator's console) watch the arms and stop them
//! through the same path as the executor's stop; once stopped, the link sends no further
//! motion. While the link is open it holds a process-wide stop hook (`crate::stop`), so that
//! a panic anywhere stops both arms before the process ends.

use agdo_core::Arm;
use agdo_core::geometry::Calibration;
use agdo_robots::sim::lockstep::{FrameNote, Lockstep, LockstepError};
use agdo_robots::{ArmState, ClientOptions, Clock, Outcome, RigClient, RigKeys, SimOptions, SimRig};
use anyhow::{Context, Result, bail};
use nalgebra::Point3;
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, SystemTime};

/// A connected rig.
pub struct RobotLink {
    // First, so that it is dropped before the runtime and the client: runs the stop on a panic
    // or a closed pipe while the link is open.
    stop_hook: Option<crate::stop::Registration>,
    rt: tokio::runtime::Runtime,
    client: Option<Arc<RigClient>>,
    sim: Option<SimRig>,
    sessions: Vec<zenoh::Session>,
    listen_port: Option<u16>,
    /// Why the arms were stopped, once they were: no command is sent after that.
    halted: Arc<Mutex<Option<String>>>,
    pub description: String,
    /// The clock of the rig: the wall clock, or the simulated cell's one clock.
    clock: Clock,
    /// The simulated cell's clock driver, once its world runs (lockstep).
    lockstep: Option<LockstepHandle>,
}

/// The lockstep driver of a simulated cell, shared by the link (commands) and the frame source
/// (waits for a settled frame), on the link's runtime.
#[derive(Clone)]
pub struct LockstepHandle {
    driver: Arc<tokio::sync::Mutex<Lockstep>>,
    rt: tokio::runtime::Handle,
}

impl LockstepHandle {
    /// Tick until the world publishes a settled frame after `not_before_ms` (simulated time).
    pub fn run_until_frame(&self, not_before_ms: u64, limit: Duration) -> Result<FrameNote, LockstepError> {
        let driver = self.driver.clone();
        self.rt.block_on(async move { driver.lock().await.run_until_frame(not_before_ms, limit).await })
    }
}

/// What one arm looks like from the planner's side of the command plane.
#[derive(Debug, Clone)]
pub struct ArmView {
    pub arm: Arm,
    /// The newest state sample, if any came.
    pub state: Option<ArmState>,
    /// Age of that sample.
    pub state_age: Option<Duration>,
    /// Whether the driver's liveliness token is present.
    pub driver_alive: bool,
}

/// When a stop went out and how it ended.
#[derive(Debug, Clone)]
pub struct StopReport {
    /// When the stop commands were handed to the command plane.
    pub sent_at: SystemTime,
    /// When both drivers had answered.
    pub answered_at: SystemTime,
    /// The first failure of either arm, if any.
    pub error: Option<String>,
}

/// A cloneable handle on a link, usable from any thread or runtime while the link is open.
#[derive(Clone)]
pub struct LinkHandle {
    client: Weak<RigClient>,
    rt: tokio::runtime::Handle,
    halted: Arc<Mutex<Option<String>>>,
}

impl std::fmt::Debug for LinkHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LinkHandle").field("open", &(self.client.strong_count() > 0)).finish()
    }
}

impl LinkHandle {
    /// Stop both arms (the executor's stop path) and latch the link so that it sends no
    /// further command; the first reason given is kept.
    pub async fn stop(&self, reason: &str) -> Result<StopReport> {
        if let Ok(mut h) = self.halted.lock() {
            h.get_or_insert_with(|| reason.to_owned());
        }
        let client = self.client.upgrade().context("the robot link is closed")?;
        // The stop runs on the link's own runtime, whichever runtime awaits it.
        let task = self.rt.spawn(async move {
            let sent_at = SystemTime::now();
            let result = client.stop_all().await;
            (sent_at, SystemTime::now(), result.err().map(|e| e.to_string()))
        });
        let (sent_at, answered_at, error) = task.await.context("the stop task ended abnormally")?;
        if let Some(e) = &error {
            tracing::error!(error = %e, "stopping the arms failed");
        }
        Ok(StopReport { sent_at, answered_at, error })
    }

    /// Why the link was stopped, if it was.
    pub fn halted(&self) -> Option<String> {
        self.halted.lock().ok().and_then(|h| h.clone())
    }

    /// Both arms as the command plane shows them; `None` once the link is closed.
    pub fn arms(&self) -> Option<[ArmView; 2]> {
        let client = self.client.upgrade()?;
        let view = |arm: Arm| {
            let a = client.arm(arm);
            ArmView { arm, state: a.state(), state_age: a.state_age(), driver_alive: a.driver_alive() }
        };
        Some([view(Arm::Left), view(Arm::Right)])
    }
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().context("starting tokio")
}

impl RobotLink {
    /// Two simulated FR3s with the given options (e.g. a table surface and the world's grasp
    /// keys of a simulated cell).
    pub fn simulated_with(rig: &str, options: SimOptions) -> Result<Self> {
        let rt = runtime()?;
        let keys = RigKeys::new("agdo", rig)?;
        let (speedup, envelope, clock) = (options.speedup, options.envelope.clone(), options.clock.clone());
        let (client, sim, sessions, port) = rt.block_on(async {
            let pair = agdo_robots::LoopbackPair::open().await?;
            let sim = SimRig::spawn(&pair.listener, keys.clone(), options).await?;
            let mut client_options = ClientOptions { envelope, clock: clock.clone(), ..Default::default() };
            if clock.is_simulated() {
                // The arms stand still between ticks and the world may step slower than real
                // time: the in-process drivers' liveliness tokens, not wall-clock gaps in their
                // state stream, tell the planner they are gone; deadlines are simulated time.
                client_options.state_stale_after = Duration::from_secs(120);
                client_options.deadline_grace = Duration::from_secs(300);
            }
            let client = RigClient::connect(&pair.connector, keys, client_options).await?;
            anyhow::Ok((client, sim, vec![pair.listener, pair.connector], pair.port))
        })?;
        let description = if clock.is_simulated() {
            format!("simulated rig `{rig}` (in process, on the simulated cell's clock)")
        } else {
            format!("simulated rig `{rig}` (in process, x{speedup} speed)")
        };
        let mut link = Self::new(rt, client, Some(sim), sessions, Some(port), description);
        link.clock = clock;
        Ok(link)
    }

    /// The time on the rig's clock (Unix ms).
    pub fn now_ms(&self) -> u64 {
        self.clock.now_ms()
    }

    /// Drive the in-process arms and the world of `keys` in lockstep from now on (the world
    /// must run with `--lockstep`); ticks of `dt_ms` simulated milliseconds.
    pub fn start_lockstep(&mut self, keys: agdo_core::world::WorldKeys, dt_ms: u64) -> Result<LockstepHandle> {
        if !self.clock.is_simulated() {
            bail!("lockstep needs the in-process arms on a simulated clock");
        }
        let (Some(sim), Some(session)) = (&self.sim, self.sessions.first()) else {
            bail!("lockstep needs the in-process simulated arms");
        };
        let driver = Lockstep::new(session.clone(), keys, self.clock.clone(), sim.ticker(), dt_ms);
        let handle = LockstepHandle { driver: Arc::new(tokio::sync::Mutex::new(driver)), rt: self.rt.handle().clone() };
        self.lockstep = Some(handle.clone());
        Ok(handle)
    }

    /// The lockstep driver, when the cell runs on one clock.
    pub fn lockstep(&self) -> Option<&LockstepHandle> {
        self.lockstep.as_ref()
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

    /// An arm's state as its stream last reported it.
    pub fn arm_state(&self, arm: Arm) -> Option<agdo_robots::plane::ArmState> {
        self.client.as_ref()?.arm(arm).state()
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
        if let Some(why) = self.halted.lock().ok().and_then(|h| h.clone()) {
            bail!("the arms were stopped ({why}); no further command is sent");
        }
        let now = self.clock.now_ms();
        let commands: Vec<agdo_robots::Command> = commands
            .into_iter()
            .map(|mut cmd| {
                cmd.issued_at_ms = now;
                cmd.deadline_ms = now + timeout.as_millis() as u64;
                cmd
            })
            .collect();
        let Some(lockstep) = &self.lockstep else {
            return Ok(self.rt.block_on(async {
                let futures = commands
                    .into_iter()
                    .map(|cmd| async move { (cmd.arm, client.arm(cmd.arm).execute_command(cmd).await) });
                futures::future::join_all(futures).await
            }));
        };
        // On the cell's one clock: the commands are accepted while time stands still, then the
        // clock ticks until no arm runs a command, then their outcomes are read.
        let driver = lockstep.driver.clone();
        self.rt.block_on(async {
            let mut accepted = Vec::new();
            let mut results: Vec<Option<(Arm, Result<Outcome, agdo_robots::ClientError>)>> = Vec::new();
            for cmd in commands {
                let arm = cmd.arm;
                match client.arm(arm).send(cmd).await {
                    Ok(ticket) => {
                        accepted.push((results.len(), ticket));
                        results.push(None);
                    }
                    Err(e) => results.push(Some((arm, Err(e)))),
                }
            }
            if !accepted.is_empty() {
                let ran = driver.lock().await.run_while_active(timeout * 2).await;
                if let Err(e) = ran {
                    // Time cannot move on: stop the arms (a stop needs no tick) and say why.
                    tracing::error!(error = %e, "the simulated cell's clock stopped");
                    let _ = client.stop_all().await;
                    bail!("{e}");
                }
            }
            for (i, ticket) in accepted {
                let arm = ticket.command.arm;
                results[i] = Some((arm, client.arm(arm).outcome(&ticket).await));
            }
            Ok(results.into_iter().flatten().collect())
        })
    }

    /// Real drivers reached through the Zenoh settings file, with client options (e.g. how
    /// long a state stream may pause).
    pub fn zenoh_with(settings: &agdo_robots::Settings, options: ClientOptions) -> Result<Self> {
        let rt = runtime()?;
        let keys = settings.keys()?;
        let rig = keys.rig().to_owned();
        let config = settings.to_zenoh(agdo_robots::Role::Planner)?;
        let (client, session) = rt.block_on(async {
            let session = agdo_robots::config::open(config).await?;
            let client = RigClient::connect(&session, keys, options).await?;
            anyhow::Ok((client, session))
        })?;
        Ok(Self::new(rt, client, None, vec![session], None, format!("rig `{rig}` over Zenoh")))
    }

    fn new(
        rt: tokio::runtime::Runtime,
        client: RigClient,
        sim: Option<SimRig>,
        sessions: Vec<zenoh::Session>,
        listen_port: Option<u16>,
        description: String,
    ) -> Self {
        let client = Arc::new(client);
        let halted: Arc<Mutex<Option<String>>> = Arc::default();
        let (weak, handle, latch) = (Arc::downgrade(&client), rt.handle().clone(), halted.clone());
        let hook = crate::stop::register(move || {
            if let Ok(mut h) = latch.lock() {
                h.get_or_insert_with(|| "the process is ending abnormally".to_owned());
            }
            let Some(client) = weak.upgrade() else { return };
            // Twice: the second catches a command that was already on its way.
            for pause in [Duration::ZERO, Duration::from_millis(200)] {
                std::thread::sleep(pause);
                if let Err(e) = handle.block_on(client.stop_all()) {
                    tracing::error!(error = %e, "stopping the arms on the way out failed");
                }
            }
        });
        Self {
            rt,
            client: Some(client),
            sim,
            sessions,
            listen_port,
            halted,
            stop_hook: Some(hook),
            description,
            clock: Clock::Wall,
            lockstep: None,
        }
    }

    fn client(&self) -> Result<&RigClient> {
        self.client.as_deref().context("robot link is closed")
    }

    /// A handle for other threads: arm states and the stop.
    pub fn handle(&self) -> LinkHandle {
        LinkHandle {
            client: self.client.as_ref().map(Arc::downgrade).unwrap_or_default(),
            rt: self.rt.handle().clone(),
            halted: self.halted.clone(),
        }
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

    /// Stop both arms; errors are logged, not returned (this runs on the failure path).
    pub fn stop_all(&self) {
        if self.client.is_some()
            && let Err(e) = self.rt.block_on(self.handle().stop("the run stopped"))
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
