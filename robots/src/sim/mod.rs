//! Simulated pair of FR3s serving the command plane, in process (`SimRig::spawn`) or as
//! `agdo sim-arms`. Each arm answers commands on its queryable with an immediate accept or
//! reject after the same checks a real driver makes (safety envelope and inverse kinematics,
//! robot mode, the rig lease and a live token of the commanding planner, one motion at a time,
//! idempotent command ids), moves
//! over minimum-jerk profiles within the scaled FR3 joint limits (`arm`), models the gripper,
//! publishes lifecycle events and the state stream, aborts motions whose deadline passed or
//! whose planner's own token vanished (`lease`), and takes injected faults for tests.
//!
//! With a simulated [`Clock`] the arms keep no time of their own: they move only when the
//! lockstep driver ticks them (`lockstep`), stamp their state and events with the simulated
//! time, judge deadlines by it, and hand a closing gripper's question to the driver, which asks
//! the world within the same tick.

pub mod arm;
pub mod lockstep;

use crate::clock::Clock;
use crate::kinematics::{Joints, START_POSE};
use crate::lease::LeaseWatch;
use crate::plane::{
    self, Action, ArmState, Command, CommandId, CommandReply, Lifecycle, PlaneError, RigKeys, RobotMode, StatusEvent,
    error_flag,
};
use crate::safety::SafetyEnvelope;
use agdo_core::Arm;
use arm::{GRIPPER_MAX_WIDTH, GripperEvent, GripperTask, Motion, MotionEvent, SimArm};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use zenoh::Session;
use zenoh::qos::CongestionControl;

/// Why the simulated rig could not start.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("declaring {what} on `{key}`: {reason}")]
    Declare { what: &'static str, key: String, reason: String },
    #[error("bad simulator options: {0}")]
    Options(String),
    #[error("the simulated {0} arm is gone")]
    Gone(Arm),
}

/// How the simulated rig behaves.
#[derive(Debug, Clone)]
pub struct SimOptions {
    /// Simulated seconds per wall-clock second (1 = real time; tests run faster).
    pub speedup: f64,
    /// State stream rate (Hz), 30 to 100 on real arms.
    pub state_rate_hz: f64,
    /// The envelope every command is checked against.
    pub envelope: SafetyEnvelope,
    /// Joints of both arms at start.
    pub start_q: Joints,
    /// Height of a flat surface below the TCPs that pushes back (for force guards).
    pub surface_z: Option<f64>,
    /// How long to ask for the planner token before refusing a motion without one.
    pub planner_check: Duration,
    /// Key prefix of a simulated cell's grasp queryables (`<prefix>/<rig>/world/grasp`): when
    /// set, a closing gripper asks the world what lies between its fingers (the arm's name is
    /// appended) and stops at the width the world answers, as a real hand stops on cloth.
    pub world_grasp: Option<String>,
    /// Without a world: the width of an object the fingers always stop on (a still scene has
    /// no cloth to catch; `None` closes on nothing).
    pub default_object_width: Option<f64>,
    /// The arms' time: the wall clock (they tick themselves at `state_rate_hz`), or a
    /// simulated clock, on which they move only when ticked ([`SimRig::tick`]).
    pub clock: Clock,
}

impl Default for SimOptions {
    fn default() -> Self {
        Self {
            speedup: 1.0,
            state_rate_hz: 50.0,
            envelope: SafetyEnvelope::default(),
            start_q: START_POSE,
            surface_z: None,
            planner_check: Duration::from_millis(300),
            world_grasp: None,
            default_object_width: None,
            clock: Clock::Wall,
        }
    }
}

/// A fault to inject into one simulated arm.
#[derive(Debug, Clone, PartialEq)]
pub enum Fault {
    /// Refuse the next command with this reason.
    RefuseNext(String),
    /// The next motion stops in a Cartesian reflex at this fraction of its duration.
    ReflexMidMotion(f64),
    /// Hold every reply this long before sending it.
    DelayReplies(Duration),
    /// Hold the next reply this long before sending it (later ones go at once).
    DelayNextReply(Duration),
    /// Execute the next command but lose its reply.
    DropNextReply,
    /// Send every reply of the next command twice.
    DuplicateNextReply,
    /// Publish the lifecycle events of the next command in reverse order, once it ends.
    ReorderNextStatus,
    /// Stop publishing state (the driver hangs but its token stays).
    FreezeState,
    /// Keep publishing state samples (the sequence number goes on) whose stamp stands still:
    /// a publisher alive in front of a control loop that hangs.
    StallStamps,
    /// Halt and vanish: token, queryable and streams are undeclared.
    Die,
}

enum Control {
    Die,
    Object(Option<f64>),
    Shutdown,
    /// Lockstep: advance by this many simulated seconds and report.
    Tick(f64, tokio::sync::oneshot::Sender<TickReport>),
    /// Lockstep: what the world caught for a closing gripper.
    Caught(CommandId, Result<f64, String>),
    /// Lockstep: the height of what lies under the fingertips now (base frame, m).
    Surface(f64),
    /// Lockstep: cloth slipped from the grip; the width of what is still held (0: nothing).
    Held(f64),
}

/// What one arm did in a lockstep tick.
#[derive(Debug, Clone)]
pub struct TickReport {
    pub arm: Arm,
    /// A motion or gripper action still runs (or waits for the world).
    pub active: bool,
    /// The state published at the end of the tick.
    pub state: ArmState,
    /// A gripper that starts closing: its command, the opening it closes from and its grasp
    /// force, for the world to catch what lies between the fingers.
    pub catch: Option<CatchRequest>,
}

/// A closing gripper's request to the world.
#[derive(Debug, Clone, PartialEq)]
pub struct CatchRequest {
    pub id: CommandId,
    /// Width the fingers close from (m).
    pub opening: f64,
    /// Grasp force (N).
    pub force: f64,
}

/// Sends ticks to the arms of a rig (cloneable, for the lockstep driver).
#[derive(Clone)]
pub struct RigTicker {
    controls: Vec<(Arm, mpsc::UnboundedSender<Control>)>,
}

impl RigTicker {
    /// Advance both arms by `dt` simulated seconds; their reports, left first.
    pub async fn tick(&self, dt: f64) -> Result<Vec<TickReport>, SimError> {
        let mut waits = Vec::new();
        for (arm, tx) in &self.controls {
            let (reply, rx) = tokio::sync::oneshot::channel();
            tx.send(Control::Tick(dt, reply)).map_err(|_| SimError::Gone(*arm))?;
            waits.push((*arm, rx));
        }
        let mut reports = Vec::new();
        for (arm, rx) in waits {
            reports.push(rx.await.map_err(|_| SimError::Gone(arm))?);
        }
        Ok(reports)
    }

    /// Hand an arm what the world caught for its closing gripper.
    pub fn caught(&self, arm: Arm, id: CommandId, width: Result<f64, String>) {
        self.send(arm, Control::Caught(id, width));
    }

    /// Tell an arm how high the surface under its fingertips lies (base frame, m), so that
    /// its force guards fire where the fingertips land on the table or the cloth.
    pub fn surface(&self, arm: Arm, z: f64) {
        self.send(arm, Control::Surface(z));
    }

    /// Tell an arm that cloth slipped from its grip: the width of what it still holds.
    pub fn held(&self, arm: Arm, width: f64) {
        self.send(arm, Control::Held(width));
    }

    fn send(&self, arm: Arm, control: Control) {
        if let Some((_, tx)) = self.controls.iter().find(|(a, _)| *a == arm) {
            let _ = tx.send(control);
        }
    }
}

/// Faults waiting to strike, shared with the arm task so an injection takes effect at once.
#[derive(Debug, Default)]
struct FaultPlan {
    refuse_next: Option<String>,
    reflex_at: Option<f64>,
    reply_delay: Option<Duration>,
    next_reply_delay: Option<Duration>,
    drop_next_reply: bool,
    duplicate_next_reply: bool,
    reorder_next_status: bool,
    frozen: bool,
    stall_stamps: bool,
    stalled_stamp: Option<u64>,
}

type Faults = Arc<Mutex<FaultPlan>>;

type Executions = Arc<Mutex<HashMap<(Arm, CommandId), u32>>>;

/// A running simulated rig; dropping it leaves the arms running until `shutdown`.
pub struct SimRig {
    controls: Vec<(Arm, mpsc::UnboundedSender<Control>, Faults)>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    executions: Executions,
}

impl SimRig {
    /// Serve both arms of `keys` on `session`.
    pub async fn spawn(session: &Session, keys: RigKeys, options: SimOptions) -> Result<Self, SimError> {
        if !(options.speedup > 0.0 && options.speedup.is_finite()) {
            return Err(SimError::Options(format!("speedup must be positive, got {}", options.speedup)));
        }
        if !(1.0..=1000.0).contains(&options.state_rate_hz) {
            return Err(SimError::Options(format!("state rate must be 1 to 1000 Hz, got {}", options.state_rate_hz)));
        }
        let executions: Executions = Arc::default();
        let planners = keys.planner_alive_all();
        let lease = Arc::new(LeaseWatch::declare(session, &keys).await.map_err(declare_err("the lease", &planners))?);
        let mut controls = Vec::new();
        let mut tasks = Vec::new();
        for arm in Arm::BOTH {
            let (tx, rx) = mpsc::unbounded_channel();
            let faults = Faults::default();
            let task =
                ArmTask::declare(session, &keys, arm, &options, executions.clone(), faults.clone(), lease.clone())
                    .await?;
            tasks.push(tokio::spawn(task.run(rx)));
            controls.push((arm, tx, faults));
        }
        tracing::info!(rig = keys.rig(), "simulated rig serving");
        Ok(Self { controls, tasks, executions })
    }

    fn send(&self, arm: Arm, control: Control) {
        if let Some((_, tx, _)) = self.controls.iter().find(|(a, _, _)| *a == arm) {
            // A closed channel means the arm already died; nothing left to control.
            let _ = tx.send(control);
        }
    }

    /// Inject a fault into one arm; it applies to the next command or motion step.
    pub fn inject(&self, arm: Arm, fault: Fault) {
        if fault == Fault::Die {
            self.send(arm, Control::Die);
            return;
        }
        let Some((_, _, faults)) = self.controls.iter().find(|(a, _, _)| *a == arm) else { return };
        if let Ok(mut plan) = faults.lock() {
            match fault {
                Fault::RefuseNext(reason) => plan.refuse_next = Some(reason),
                Fault::ReflexMidMotion(at) => plan.reflex_at = Some(at.clamp(0.0, 1.0)),
                Fault::DelayReplies(d) => plan.reply_delay = Some(d),
                Fault::DelayNextReply(d) => plan.next_reply_delay = Some(d),
                Fault::DropNextReply => plan.drop_next_reply = true,
                Fault::DuplicateNextReply => plan.duplicate_next_reply = true,
                Fault::ReorderNextStatus => plan.reorder_next_status = true,
                Fault::FreezeState => plan.frozen = true,
                Fault::StallStamps => plan.stall_stamps = true,
                Fault::Die => {}
            }
        }
    }

    /// A handle that ticks the arms (lockstep, with a simulated clock).
    pub fn ticker(&self) -> RigTicker {
        RigTicker { controls: self.controls.iter().map(|(a, tx, _)| (*a, tx.clone())).collect() }
    }

    /// Put an object of this width between the fingers of an arm (or take it away).
    pub fn place_object(&self, arm: Arm, width: Option<f64>) {
        self.send(arm, Control::Object(width));
    }

    /// How many times a command id was executed on an arm.
    pub fn executions(&self, arm: Arm, id: &CommandId) -> u32 {
        self.executions.lock().map(|m| m.get(&(arm, id.clone())).copied().unwrap_or(0)).unwrap_or(0)
    }

    /// Stop both arms and undeclare everything.
    pub async fn shutdown(self) {
        for arm in Arm::BOTH {
            self.send(arm, Control::Shutdown);
        }
        for task in self.tasks {
            let _ = task.await;
        }
    }
}

struct ArmTask {
    arm: Arm,
    session: Session,
    keys: RigKeys,
    options: SimOptions,
    sim: SimArm,
    queryable: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    status_pub: zenoh::pubsub::Publisher<'static>,
    state_pub: zenoh::pubsub::Publisher<'static>,
    lease: Arc<LeaseWatch>,
    lease_changes: tokio::sync::watch::Receiver<u64>,
    token: zenoh::liveliness::LivelinessToken,
    seen: HashMap<CommandId, StatusEvent>,
    executions: Executions,
    motion_cmd: Option<Command>,
    gripper_cmd: Option<Command>,
    seq: u64,
    faults: Faults,
    /// Answers of the world to a closing gripper: (command id, what the fingers caught).
    world_tx: mpsc::UnboundedSender<(CommandId, Result<f64, String>)>,
    world_rx: mpsc::UnboundedReceiver<(CommandId, Result<f64, String>)>,
    /// The grasp waiting for the world's answer, to start once it comes.
    awaiting_world: Option<GripperTask>,
    /// Lockstep: a closing gripper's question for the world, for the next tick's report.
    catch_request: Option<CatchRequest>,
    /// Held-back lifecycle events of a command under `Fault::ReorderNextStatus`.
    reordered: Option<(CommandId, Vec<StatusEvent>)>,
}

fn declare_err<'a>(what: &'static str, key: &'a str) -> impl FnOnce(zenoh::Error) -> SimError + 'a {
    move |e| SimError::Declare { what, key: key.to_string(), reason: e.to_string() }
}

impl ArmTask {
    async fn declare(
        session: &Session,
        keys: &RigKeys,
        arm: Arm,
        options: &SimOptions,
        executions: Executions,
        faults: Faults,
        lease: Arc<LeaseWatch>,
    ) -> Result<Self, SimError> {
        let (cmd, status, state, alive) = (keys.cmd(arm), keys.status(arm), keys.state(arm), keys.alive(arm));
        let queryable =
            session.declare_queryable(cmd.clone()).await.map_err(declare_err("the command queryable", &cmd))?;
        let status_pub = session
            .declare_publisher(status.clone())
            .encoding(plane::encoding_of::<StatusEvent>())
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(declare_err("the status publisher", &status))?;
        let state_pub = session
            .declare_publisher(state.clone())
            .encoding(plane::encoding_of::<ArmState>())
            .express(true)
            .await
            .map_err(declare_err("the state publisher", &state))?;
        let token =
            session.liveliness().declare_token(alive.clone()).await.map_err(declare_err("the driver token", &alive))?;
        let mut sim = SimArm::new(options.envelope.kinematics(), options.start_q);
        sim.surface_z = options.surface_z;
        sim.object_width = options.default_object_width;
        let (world_tx, world_rx) = mpsc::unbounded_channel();
        Ok(Self {
            arm,
            session: session.clone(),
            keys: keys.clone(),
            options: options.clone(),
            sim,
            queryable,
            status_pub,
            state_pub,
            lease_changes: lease.changes(),
            lease,
            token,
            seen: HashMap::new(),
            executions,
            motion_cmd: None,
            gripper_cmd: None,
            seq: 0,
            faults,
            world_tx,
            world_rx,
            awaiting_world: None,
            catch_request: None,
            reordered: None,
        })
    }

    fn now(&self) -> u64 {
        self.options.clock.now_ms()
    }

    async fn run(mut self, mut controls: mpsc::UnboundedReceiver<Control>) {
        let lockstep = self.options.clock.is_simulated();
        // On a simulated clock the arms move only when ticked; between ticks they repeat their
        // state ten times a second (unchanged, stamped with the clock's time) so that a
        // planner connecting sees them.
        let period = if lockstep {
            Duration::from_millis(100)
        } else {
            Duration::from_secs_f64(1.0 / self.options.state_rate_hz)
        };
        let mut ticker = tokio::time::interval(period);
        ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut last = Instant::now();
        loop {
            tokio::select! {
                query = self.queryable.recv_async() => match query {
                    Ok(query) => self.on_query(query).await,
                    Err(_) => break,
                },
                changed = self.lease_changes.changed() => match changed {
                    // A planner token came or went: the deadman looks at once.
                    Ok(()) => self.step(0.0).await,
                    Err(_) => break,
                },
                Some((id, caught)) = self.world_rx.recv() => self.on_world_answer(id, caught).await,
                control = controls.recv() => match control {
                    Some(Control::Die) => {
                        tracing::warn!(arm = %self.arm, "simulated driver dies");
                        break;
                    }
                    Some(Control::Object(width)) => self.sim.object_width = width,
                    Some(Control::Tick(dt, reply)) => {
                        self.step(dt).await;
                        let report = TickReport {
                            arm: self.arm,
                            active: self.motion_cmd.is_some() || self.gripper_cmd.is_some(),
                            state: self.state(),
                            catch: self.catch_request.take(),
                        };
                        let _ = reply.send(report);
                    }
                    Some(Control::Caught(id, caught)) => self.on_world_answer(id, caught).await,
                    Some(Control::Surface(z)) => self.sim.surface_z = Some(z),
                    Some(Control::Held(width)) => self.sim.cloth_slipped(width),
                    Some(Control::Shutdown) | None => break,
                },
                _ = ticker.tick() => {
                    if lockstep {
                        self.publish_state().await;
                    } else {
                        let now = Instant::now();
                        let dt = now.duration_since(last).as_secs_f64() * self.options.speedup;
                        last = now;
                        self.step(dt).await;
                    }
                }
            }
        }
        self.sim.halt();
        let _ = self.token.undeclare().await;
        let _ = self.queryable.undeclare().await;
    }

    fn plan<T>(&self, f: impl FnOnce(&mut FaultPlan) -> T) -> Option<T> {
        self.faults.lock().ok().map(|mut plan| f(&mut plan))
    }

    async fn on_query(&mut self, query: zenoh::query::Query) {
        let parsed: Result<Command, PlaneError> = match query.payload() {
            Some(payload) => plane::decode(payload, query.encoding()),
            None => Err(PlaneError::BadPose("command query without payload")),
        };
        let reply = match parsed {
            Ok(cmd) => self.on_command(cmd).await,
            Err(e) => {
                tracing::warn!(arm = %self.arm, error = %e, "unreadable command");
                let _ = query.reply_err(e.to_string()).await;
                return;
            }
        };
        if self.plan(|p| std::mem::take(&mut p.drop_next_reply)).unwrap_or(false) {
            tracing::warn!(arm = %self.arm, id = %reply.command_id, "dropping the reply (injected fault)");
            return;
        }
        let payload = match plane::encode(&reply) {
            Ok(p) => p,
            Err(e) => {
                let _ = query.reply_err(e.to_string()).await;
                return;
            }
        };
        let key = query.key_expr().clone();
        let encoding = plane::encoding_of::<CommandReply>();
        if self.plan(|p| std::mem::take(&mut p.duplicate_next_reply)).unwrap_or(false) {
            tracing::warn!(arm = %self.arm, id = %reply.command_id, "sending the reply twice (injected fault)");
            let _ = query.reply(key.clone(), payload.clone()).encoding(encoding.clone()).await;
        }
        match self.plan(|p| p.next_reply_delay.take().or(p.reply_delay)).flatten() {
            Some(delay) => {
                tokio::spawn(async move {
                    tokio::time::sleep(delay).await;
                    let _ = query.reply(key, payload).encoding(encoding).await;
                });
            }
            None => {
                if let Err(e) = query.reply(key, payload).encoding(encoding).await {
                    tracing::warn!(arm = %self.arm, error = %e, "reply failed");
                }
            }
        }
    }

    fn state(&self) -> ArmState {
        ArmState {
            arm: self.arm,
            seq: self.seq,
            stamp_ms: self.now(),
            mode: self.sim.mode,
            q: self.sim.q,
            dq: self.sim.dq,
            tcp: self.sim.tcp(),
            gripper: self.sim.gripper_state(),
            errors: self.sim.errors.clone(),
            active_command: self.motion_cmd.as_ref().or(self.gripper_cmd.as_ref()).map(|c| c.command_id.clone()),
            lease_holder: self.lease.book().holder().map(str::to_owned),
        }
    }

    async fn publish(&mut self, id: &CommandId, status: Lifecycle, reason: Option<String>, guard: Option<usize>) {
        let event = StatusEvent {
            command_id: id.clone(),
            arm: self.arm,
            status,
            stamp_ms: self.now(),
            errors: self.sim.errors.clone(),
            reason,
            guard_triggered: guard,
        };
        tracing::debug!(arm = %self.arm, id = %id, ?status, "status");
        if let Some((held, events)) = self.reordered.as_mut().filter(|(held, _)| held == id) {
            // Injected fault: hold the events back and let them out newest first at the end.
            events.push(event.clone());
            self.seen.insert(id.clone(), event);
            if status.is_terminal() {
                tracing::warn!(arm = %self.arm, id = %held, "publishing the lifecycle in reverse (injected fault)");
                let events = std::mem::take(events);
                self.reordered = None;
                for e in events.iter().rev() {
                    if let Ok(payload) = plane::encode(e) {
                        let _ = self.status_pub.put(payload).await;
                    }
                }
            }
            return;
        }
        match plane::encode(&event) {
            Ok(payload) => {
                if let Err(e) = self.status_pub.put(payload).await {
                    tracing::warn!(arm = %self.arm, error = %e, "status publish failed");
                }
            }
            Err(e) => tracing::warn!(arm = %self.arm, error = %e, "status encode failed"),
        }
        self.seen.insert(id.clone(), event);
    }

    async fn planner_present(&self, planner: &str) -> bool {
        if self.lease.book().is_present(planner) {
            return true;
        }
        // The token may still be on its way; ask for it once.
        let key = self.keys.planner_alive(planner);
        let replies = self.session.liveliness().get(key).timeout(self.options.planner_check).await;
        if let Ok(replies) = replies
            && let Ok(reply) = tokio::time::timeout(self.options.planner_check, replies.recv_async()).await
        {
            return reply.is_ok_and(|r| r.result().is_ok());
        }
        false
    }

    async fn reject(&mut self, cmd: &Command, reason: String) -> CommandReply {
        tracing::info!(arm = %self.arm, id = %cmd.command_id, %reason, "command rejected");
        self.publish(&cmd.command_id, Lifecycle::Rejected, Some(reason.clone()), None).await;
        CommandReply {
            command_id: cmd.command_id.clone(),
            arm: self.arm,
            accepted: false,
            reason: Some(reason),
            duplicate: false,
            last_status: Some(Lifecycle::Rejected),
        }
    }

    fn accepted(&self, cmd: &Command) -> CommandReply {
        CommandReply {
            command_id: cmd.command_id.clone(),
            arm: self.arm,
            accepted: true,
            reason: None,
            duplicate: false,
            last_status: Some(Lifecycle::Accepted),
        }
    }

    async fn on_command(&mut self, cmd: Command) -> CommandReply {
        if let Some(last) = self.seen.get(&cmd.command_id).cloned() {
            tracing::info!(arm = %self.arm, id = %cmd.command_id, "repeated command id, not executed again");
            // A stop is never ignored: a repeated one still halts what runs now.
            if cmd.action.is_stop() {
                self.halt_for(&cmd).await;
            }
            if last.status.is_terminal()
                && let Ok(payload) = plane::encode(&last)
            {
                let _ = self.status_pub.put(payload).await;
            }
            return CommandReply {
                command_id: cmd.command_id,
                arm: self.arm,
                accepted: last.status != Lifecycle::Rejected,
                reason: last.reason.clone(),
                duplicate: true,
                last_status: Some(last.status),
            };
        }
        if cmd.arm != self.arm {
            return self.reject(&cmd, format!("command for the {} arm sent to the {} arm", cmd.arm, self.arm)).await;
        }
        if let Some(reason) = self.plan(|p| p.refuse_next.take()).flatten() {
            return self.reject(&cmd, reason).await;
        }
        // Stops are always taken; anything else only from the lease holder.
        if !cmd.action.is_stop()
            && let Some(reason) = self.lease.book().refusal(self.keys.rig(), cmd.planner.as_deref())
        {
            return self.reject(&cmd, reason).await;
        }
        match &cmd.action {
            Action::Stop | Action::GripperStop => {
                self.halt_for(&cmd).await;
                return self.finish_now(&cmd).await;
            }
            Action::RecoverErrors => {
                if self.motion_cmd.is_some() {
                    return self.reject(&cmd, "cannot recover errors while moving".into()).await;
                }
                self.sim.recover();
                return self.finish_now(&cmd).await;
            }
            _ => {}
        }
        if cmd.action.moves_arm() {
            if self.sim.mode == RobotMode::Reflex {
                let errors = self.sim.errors.join(", ");
                return self.reject(&cmd, format!("arm is in reflex ({errors}); send recover_errors first")).await;
            }
            if let Some(active) = &self.motion_cmd {
                let reason = format!("arm is busy with {}; send stop first", active.command_id);
                return self.reject(&cmd, reason).await;
            }
            let present = match cmd.planner.as_deref() {
                Some(p) => self.planner_present(p).await,
                None => false,
            };
            if !present {
                return self.reject(&cmd, "no planner liveliness token; motions are refused".into()).await;
            }
        } else if let Some(active) = &self.gripper_cmd {
            let reason = format!("gripper is busy with {}; send gripper_stop first", active.command_id);
            return self.reject(&cmd, reason).await;
        }
        let goals = match self.options.envelope.check_at(&cmd, Some(&self.state()), self.now()) {
            Ok(goals) => goals,
            Err(refusal) => return self.reject(&cmd, refusal.to_string()).await,
        };
        if let Ok(mut m) = self.executions.lock() {
            *m.entry((self.arm, cmd.command_id.clone())).or_default() += 1;
        }
        let reply = self.accepted(&cmd);
        if self.plan(|p| std::mem::take(&mut p.reorder_next_status)).unwrap_or(false) {
            self.reordered = Some((cmd.command_id.clone(), Vec::new()));
        }
        self.publish(&cmd.command_id, Lifecycle::Accepted, None, None).await;
        match &cmd.action {
            Action::MoveCartesian { dynamics, guards, .. }
            | Action::MoveCartesianWaypoints { dynamics, guards, .. }
            | Action::MoveJoints { dynamics, guards, .. } => {
                self.sim.motion = Some(Motion::plan(self.sim.q, &goals, dynamics, guards));
                self.sim.mode = RobotMode::Move;
                self.motion_cmd = Some(cmd.clone());
            }
            Action::GripperHoming => {
                self.sim.gripper = Some(GripperTask::Move { target: GRIPPER_MAX_WIDTH, speed: 0.1 });
                self.gripper_cmd = Some(cmd.clone());
            }
            Action::GripperMove { width, speed } => {
                if self.options.world_grasp.is_some() && *width > self.sim.gripper_width {
                    // Opening lets go of the cloth; the world releases it when it sees the fingers part.
                    self.sim.object_width = None;
                }
                self.sim.gripper = Some(GripperTask::Move { target: *width, speed: *speed });
                self.gripper_cmd = Some(cmd.clone());
            }
            Action::GripperGrasp { width, speed, force, epsilon_inner, epsilon_outer } => {
                let task = GripperTask::Grasp {
                    target: *width,
                    speed: *speed,
                    epsilon_inner: *epsilon_inner,
                    epsilon_outer: *epsilon_outer,
                };
                match &self.options.world_grasp {
                    Some(_) if self.options.clock.is_simulated() => {
                        // The lockstep driver asks the world within the next tick.
                        self.catch_request = Some(CatchRequest {
                            id: cmd.command_id.clone(),
                            opening: self.sim.gripper_width,
                            force: *force,
                        });
                        self.awaiting_world = Some(task);
                    }
                    Some(prefix) => {
                        // The fingers stop on what the world says lies between them.
                        let key = format!("{prefix}/{}", self.arm);
                        let (session, tx, id, opening, force) = (
                            self.session.clone(),
                            self.world_tx.clone(),
                            cmd.command_id.clone(),
                            self.sim.gripper_width,
                            *force,
                        );
                        tokio::spawn(async move {
                            let answer =
                                crate::world::query_grasp(&session, &key, opening, force, Duration::from_secs(120))
                                    .await
                                    .map(|c| c.width)
                                    .map_err(|e| e.to_string());
                            let _ = tx.send((id, answer));
                        });
                        self.awaiting_world = Some(task);
                    }
                    None => self.sim.gripper = Some(task),
                }
                self.gripper_cmd = Some(cmd.clone());
            }
            Action::Stop | Action::GripperStop | Action::RecoverErrors => {}
        }
        self.publish(&cmd.command_id, Lifecycle::Executing, None, None).await;
        reply
    }

    /// The world answered a closing gripper: start closing onto what it caught, or abort.
    async fn on_world_answer(&mut self, id: CommandId, caught: Result<f64, String>) {
        let Some(task) = self.awaiting_world.take() else { return };
        if self.gripper_cmd.as_ref().map(|c| &c.command_id) != Some(&id) {
            return;
        }
        match caught {
            Ok(width) => {
                self.sim.object_width = (width > 0.0).then_some(width);
                self.sim.gripper = Some(task);
            }
            Err(reason) => {
                self.gripper_cmd = None;
                let reason = format!("the simulated cell did not say what the gripper holds: {reason}");
                self.publish(&id, Lifecycle::Aborted, Some(reason), None).await;
            }
        }
    }

    /// Cancel the motion (`stop`) or the gripper action (`gripper_stop`) that runs now.
    async fn halt_for(&mut self, cmd: &Command) {
        let active = if cmd.action == Action::Stop {
            self.sim.halt();
            self.motion_cmd.take()
        } else {
            self.sim.gripper = None;
            self.awaiting_world = None;
            self.catch_request = None;
            self.gripper_cmd.take()
        };
        if let Some(active) = active {
            let reason = format!("stopped by {}", cmd.command_id);
            self.publish(&active.command_id, Lifecycle::Canceled, Some(reason), None).await;
        }
    }

    async fn finish_now(&mut self, cmd: &Command) -> CommandReply {
        if let Ok(mut m) = self.executions.lock() {
            *m.entry((self.arm, cmd.command_id.clone())).or_default() += 1;
        }
        self.publish(&cmd.command_id, Lifecycle::Accepted, None, None).await;
        self.publish(&cmd.command_id, Lifecycle::Succeeded, None, None).await;
        let mut reply = self.accepted(cmd);
        reply.last_status = Some(Lifecycle::Succeeded);
        reply
    }

    /// One sample of the state stream (none while a fault freezes it).
    async fn publish_state(&mut self) {
        if self.plan(|p| p.frozen).unwrap_or(false) {
            return;
        }
        self.seq += 1;
        let mut state = self.state();
        if let Some(stamp) =
            self.plan(|p| p.stall_stamps.then(|| *p.stalled_stamp.get_or_insert(state.stamp_ms))).flatten()
        {
            state.stamp_ms = stamp;
        }
        match plane::encode(&state) {
            Ok(payload) => {
                let _ = self.state_pub.put(payload).await;
            }
            Err(e) => tracing::warn!(arm = %self.arm, error = %e, "state encode failed"),
        }
    }

    async fn step(&mut self, dt: f64) {
        let now = self.now();
        // Terminal events go out after the state sample that shows their end.
        let mut ended: Vec<(CommandId, Lifecycle, Option<String>, Option<usize>)> = Vec::new();
        if let Some(cmd) = self.motion_cmd.clone() {
            let progress = self.sim.motion.as_ref().map(|m| m.progress()).unwrap_or(1.0);
            let reflex = self.plan(|p| p.reflex_at.is_some_and(|at| progress >= at)).unwrap_or(false);
            let end = if reflex {
                self.plan(|p| p.reflex_at = None);
                self.sim.reflex(error_flag::CARTESIAN_REFLEX);
                Some((Lifecycle::Aborted, Some("cartesian reflex during the motion".to_string()), None))
            } else if now > cmd.deadline_ms {
                self.sim.halt();
                Some((Lifecycle::Aborted, Some("deadline passed".to_string()), None))
            } else if !cmd.planner.as_deref().is_some_and(|p| self.lease.book().is_present(p)) {
                self.sim.halt();
                Some((Lifecycle::Aborted, Some("planner liveliness token vanished; arm halted".to_string()), None))
            } else {
                match self.sim.step_motion(dt) {
                    MotionEvent::Running => None,
                    MotionEvent::Finished => Some((Lifecycle::Succeeded, None, None)),
                    MotionEvent::Guard(i) => {
                        Some((Lifecycle::Succeeded, Some(format!("force guard {i} fired")), Some(i)))
                    }
                }
            };
            if let Some((status, reason, guard)) = end {
                self.motion_cmd = None;
                ended.push((cmd.command_id, status, reason, guard));
            }
        }
        if let Some(cmd) = self.gripper_cmd.clone() {
            let end = if now > cmd.deadline_ms {
                self.sim.gripper = None;
                Some((Lifecycle::Aborted, Some("deadline passed".to_string())))
            } else {
                match self.sim.step_gripper(dt) {
                    GripperEvent::Running => None,
                    GripperEvent::Finished => Some((Lifecycle::Succeeded, None)),
                    GripperEvent::GraspMissed(w) => {
                        Some((Lifecycle::Aborted, Some(format!("grasp closed at {w:.4} m, outside the tolerance"))))
                    }
                }
            };
            if let Some((status, reason)) = end {
                self.gripper_cmd = None;
                ended.push((cmd.command_id, status, reason, None));
            }
        }
        self.publish_state().await;
        for (id, status, reason, guard) in ended {
            self.publish(&id, status, reason, guard).await;
        }
    }
}
