//! The planner's client of a dual-arm rig over the FR3 command plane. It declares its own
//! planner liveliness token (the drivers' deadman and the rig lease, see `lease`), waits until
//! both drivers name it the lease holder (or refuses, naming the planner that holds the rig),
//! checks every command against the safety
//! envelope before anything is sent, sends it on the arm's command queryable and reads the
//! immediate accept or reject (resending the same command id when no reply comes, which the
//! drivers execute once), then awaits the outcome from the status stream with a deadline. A
//! stale state stream or a vanished driver token fails the pending command with a typed error.
//! Staleness goes by the drivers' own stamps (a sample counts when its stamp moved on) and is
//! judged only on checks that ran on time, so a busy planner machine does not stop the arms
//! (see `Watchdog`). The subscribers' callbacks run on Zenoh's own threads, never on the
//! planner's.

use crate::plane::{
    self, Action, ArmState, Command, CommandId, CommandReply, Lifecycle, PlaneError, RigKeys, StatusEvent,
};
use crate::safety::{Refusal, SafetyEnvelope};
use agdo_core::Arm;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::watch;
use zenoh::Session;
use zenoh::query::ConsolidationMode;
use zenoh::sample::SampleKind;

/// Why a command did not end in success.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("{arm} arm: refused before sending: {0}", arm = .1)]
    Refused(Refusal, Arm),
    #[error("{arm} arm: command {id} rejected by the driver: {reason}")]
    Rejected { arm: Arm, id: CommandId, reason: String },
    #[error("{arm} arm: command {id} ended {status:?}: {reason} (errors: {errors:?})")]
    Ended { arm: Arm, id: CommandId, status: Lifecycle, reason: String, errors: Vec<String> },
    #[error("{arm} arm: no reply to command {id} after {attempts} attempts")]
    NoReply { arm: Arm, id: CommandId, attempts: u32 },
    #[error("{arm} arm: driver answered command {id} with an error: {reason}")]
    ReplyError { arm: Arm, id: CommandId, reason: String },
    #[error("{arm} arm: driver liveliness token vanished while command {id} was pending")]
    DriverLost { arm: Arm, id: CommandId },
    #[error("{arm} arm: state stream stale for {age_ms} ms while command {id} was pending")]
    StateStale { arm: Arm, id: CommandId, age_ms: u64 },
    #[error("{arm} arm: command {id} had no outcome by its deadline")]
    DeadlineExceeded { arm: Arm, id: CommandId },
    #[error("rig {rig}: {what} not ready within {timeout_ms} ms")]
    NotReady { rig: String, what: String, timeout_ms: u64 },
    #[error("rig {rig} is held by planner `{holder}` (this planner is `{me}`); one planner per rig")]
    RigHeld { rig: String, holder: String, me: String },
    #[error("zenoh {what}: {reason}")]
    Zenoh { what: String, reason: String },
    #[error(transparent)]
    Plane(#[from] PlaneError),
}

impl ClientError {
    /// The lifecycle status the driver reported, for commands that ended.
    pub fn status(&self) -> Option<Lifecycle> {
        match self {
            ClientError::Rejected { .. } => Some(Lifecycle::Rejected),
            ClientError::Ended { status, .. } => Some(*status),
            _ => None,
        }
    }
}

fn zerr(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> ClientError {
    let what = what.into();
    move |e| ClientError::Zenoh { what, reason: e.to_string() }
}

/// How the client waits and checks.
#[derive(Debug, Clone)]
pub struct ClientOptions {
    /// How long to wait for the immediate reply to one attempt.
    pub reply_timeout: Duration,
    /// How many times to resend a command (same id) whose reply did not come.
    pub retries: u32,
    /// State older than this fails a pending command.
    pub state_stale_after: Duration,
    /// How long `connect` waits for both drivers.
    pub connect_timeout: Duration,
    /// Time after a command's deadline to wait for the driver's own abort.
    pub deadline_grace: Duration,
    /// The envelope checked before sending.
    pub envelope: SafetyEnvelope,
    /// This planner's name in its token and commands (default: host, process id and session
    /// id, see [`default_planner_name`]).
    pub planner_name: Option<String>,
    /// How long `connect` waits for a lease held by another planner to free before refusing.
    pub lease_wait: Duration,
    /// The clock of issue times and deadlines: the wall clock, or a simulated cell's.
    pub clock: crate::Clock,
}

/// `<host>-<pid>-<first 8 hex digits of the session id>`, as a planner name.
pub fn default_planner_name(session: &Session) -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    let host: String =
        host.trim().chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' }).take(32).collect();
    let zid = session.zid().to_string();
    let host = if host.is_empty() { "planner".to_owned() } else { host };
    format!("{host}-{}-{}", std::process::id(), &zid[..zid.len().min(8)])
}

impl Default for ClientOptions {
    fn default() -> Self {
        Self {
            reply_timeout: Duration::from_millis(1000),
            retries: 2,
            state_stale_after: Duration::from_millis(300),
            connect_timeout: Duration::from_secs(10),
            deadline_grace: Duration::from_millis(500),
            envelope: SafetyEnvelope::default(),
            planner_name: None,
            lease_wait: Duration::from_millis(1500),
            clock: crate::Clock::Wall,
        }
    }
}

/// A succeeded command.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    pub event: StatusEvent,
    /// From sending to the terminal event.
    pub elapsed: Duration,
}

/// An accepted command still running.
#[derive(Debug, Clone)]
pub struct Ticket {
    pub command: Command,
    pub reply: CommandReply,
    sent_at: Instant,
}

#[derive(Default)]
struct ArmShared {
    /// The newest state sample, and when the last sample whose driver stamp moved on came.
    state: Mutex<Option<(ArmState, Instant)>>,
    terminal: Mutex<HashMap<CommandId, StatusEvent>>,
}

/// The state stream's watchdog of a pending command. The stream is fresh while samples come
/// whose driver stamp moves on (a publisher repeating a hung control loop's stamp is not
/// fresh); it is judged stale when no such sample came for `limit`, on a check that itself
/// ran on time. A check that woke late (by more than half the limit) means this process was
/// not scheduled, and the samples may be waiting to be read: that check judges nothing,
/// unless the stream has been quiet for `STARVED_LIMIT_FACTOR` times the limit.
#[derive(Debug, Clone)]
struct Watchdog {
    limit: Duration,
    tick: Duration,
    last_check: Option<Instant>,
}

/// A quiet stream this many times the limit is stale even when every check was late.
const STARVED_LIMIT_FACTOR: u32 = 4;

impl Watchdog {
    fn new(limit: Duration) -> Self {
        Self { limit, tick: (limit / 4).max(Duration::from_millis(5)), last_check: None }
    }

    /// The age to report when the stream is stale at `now`, given the age of its freshness.
    fn stale(&mut self, now: Instant, age: Duration) -> Option<Duration> {
        let late = self.last_check.is_some_and(|t| now.saturating_duration_since(t) > self.tick + self.limit / 2);
        self.last_check = Some(now);
        let stale = age > self.limit && (!late || age > self.limit * STARVED_LIMIT_FACTOR);
        stale.then_some(age)
    }
}

/// A command id prefix unique to one client: `p`, the start of the session id and random
/// bits, so that a planner restarted with a fixed Zenoh id (or a second client on one
/// session) never reuses an id the drivers have seen, which they would answer as a
/// duplicate without acting on it.
fn unique_prefix(zid: &str) -> String {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0));
    format!("p{}{:010x}", &zid[..zid.len().min(5)], h.finish() & 0xff_ffff_ffff)
}

/// The client of one arm.
pub struct ArmClient {
    arm: Arm,
    rig: String,
    querier: zenoh::query::Querier<'static>,
    shared: Arc<ArmShared>,
    events: watch::Receiver<u64>,
    alive: watch::Receiver<bool>,
    options: ClientOptions,
    sent: Arc<AtomicU64>,
    next_id: Arc<AtomicU64>,
    id_prefix: String,
    planner: String,
    _status_sub: zenoh::pubsub::Subscriber<()>,
    _state_sub: zenoh::pubsub::Subscriber<()>,
    _alive_sub: zenoh::pubsub::Subscriber<()>,
}

impl ArmClient {
    async fn declare(
        session: &Session,
        keys: &RigKeys,
        arm: Arm,
        options: &ClientOptions,
        sent: Arc<AtomicU64>,
        next_id: Arc<AtomicU64>,
        planner: String,
    ) -> Result<Self, ClientError> {
        let shared = Arc::new(ArmShared::default());
        let (events_tx, events) = watch::channel(0u64);
        let (alive_tx, alive) = watch::channel(false);
        let status_shared = shared.clone();
        let status_sub = session
            .declare_subscriber(keys.status(arm))
            .callback(move |sample| match plane::decode::<StatusEvent>(sample.payload(), Some(sample.encoding())) {
                Ok(event) => {
                    if event.status.is_terminal()
                        && let Ok(mut map) = status_shared.terminal.lock()
                    {
                        map.insert(event.command_id.clone(), event);
                    }
                    events_tx.send_modify(|n| *n += 1);
                }
                Err(e) => tracing::warn!(error = %e, "unreadable status event"),
            })
            .await
            .map_err(zerr(format!("status subscriber of the {arm} arm")))?;
        let state_shared = shared.clone();
        let state_sub = session
            .declare_subscriber(keys.state(arm))
            .callback(move |sample| match plane::decode::<ArmState>(sample.payload(), Some(sample.encoding())) {
                Ok(state) => {
                    if let Ok(mut slot) = state_shared.state.lock() {
                        match slot.as_mut() {
                            // A restarted driver counts from 0 again.
                            None => *slot = Some((state, Instant::now())),
                            Some((old, _)) if state.seq == 0 => *old = state,
                            Some((old, fresh_at)) if state.seq > old.seq => {
                                if state.stamp_ms > old.stamp_ms {
                                    *fresh_at = Instant::now();
                                }
                                *old = state;
                            }
                            Some(_) => {}
                        }
                    }
                }
                Err(e) => tracing::warn!(error = %e, "unreadable arm state"),
            })
            .await
            .map_err(zerr(format!("state subscriber of the {arm} arm")))?;
        let alive_sub = session
            .liveliness()
            .declare_subscriber(keys.alive(arm))
            .history(true)
            .callback(move |sample| {
                let _ = alive_tx.send(sample.kind() == SampleKind::Put);
            })
            .await
            .map_err(zerr(format!("driver liveliness subscriber of the {arm} arm")))?;
        let querier = session
            .declare_querier(keys.cmd(arm))
            .timeout(options.reply_timeout)
            .consolidation(ConsolidationMode::None)
            .await
            .map_err(zerr(format!("command querier of the {arm} arm")))?;
        let zid = session.zid().to_string();
        Ok(Self {
            arm,
            rig: keys.rig().to_string(),
            querier,
            shared,
            events,
            alive,
            options: options.clone(),
            sent,
            next_id,
            id_prefix: unique_prefix(&zid),
            planner,
            _status_sub: status_sub,
            _state_sub: state_sub,
            _alive_sub: alive_sub,
        })
    }

    async fn wait_ready(&mut self, until: Instant) -> Result<(), ClientError> {
        let not_ready = |what: &str| ClientError::NotReady {
            rig: self.rig.clone(),
            what: format!("{} of the {} arm", what, self.arm),
            timeout_ms: self.options.connect_timeout.as_millis() as u64,
        };
        let listener = self.querier.matching_listener().await.map_err(zerr("matching listener"))?;
        let matching = self.querier.matching_status().await.map_err(zerr("matching status"))?.matching();
        if !matching {
            loop {
                match tokio::time::timeout_at(until.into(), listener.recv_async()).await {
                    Ok(Ok(status)) if status.matching() => break,
                    Ok(Ok(_)) => continue,
                    _ => return Err(not_ready("command queryable")),
                }
            }
        }
        let deadline = tokio::time::Instant::from(until);
        if tokio::time::timeout_at(deadline, self.alive.wait_for(|a| *a)).await.is_err() {
            return Err(not_ready("driver liveliness token"));
        }
        // The state stream, naming this planner as the lease holder; another holder still
        // there after `lease_wait` means the rig is taken.
        let mut held_since: Option<Instant> = None;
        loop {
            match self.state().map(|s| s.lease_holder) {
                Some(Some(holder)) if holder == self.planner => return Ok(()),
                Some(Some(holder)) => {
                    let since = *held_since.get_or_insert_with(Instant::now);
                    if since.elapsed() >= self.options.lease_wait {
                        return Err(ClientError::RigHeld { rig: self.rig.clone(), holder, me: self.planner.clone() });
                    }
                }
                _ => held_since = None,
            }
            if tokio::time::timeout_at(deadline, tokio::time::sleep(Duration::from_millis(10))).await.is_err() {
                return Err(match self.state().map(|s| s.lease_holder) {
                    Some(Some(holder)) => {
                        ClientError::RigHeld { rig: self.rig.clone(), holder, me: self.planner.clone() }
                    }
                    Some(None) => not_ready("rig lease"),
                    None => not_ready("state stream"),
                });
            }
        }
    }

    /// This planner's name, as its commands carry it.
    pub fn planner(&self) -> &str {
        &self.planner
    }

    pub fn arm(&self) -> Arm {
        self.arm
    }

    /// The newest state sample.
    pub fn state(&self) -> Option<ArmState> {
        self.shared.state.lock().ok().and_then(|s| s.as_ref().map(|(state, _)| state.clone()))
    }

    /// Time since the last state sample whose driver stamp moved on came.
    pub fn state_age(&self) -> Option<Duration> {
        self.shared.state.lock().ok().and_then(|s| s.as_ref().map(|(_, at)| at.elapsed()))
    }

    /// Whether the driver's liveliness token is present.
    pub fn driver_alive(&self) -> bool {
        *self.alive.borrow()
    }

    /// A fresh command id.
    pub fn new_id(&self) -> CommandId {
        let n = self.next_id.fetch_add(1, Ordering::Relaxed);
        CommandId::generated(&self.id_prefix, self.arm, n)
    }

    /// A command to this arm that must finish within `timeout`.
    pub fn command(&self, action: Action, timeout: Duration) -> Command {
        let now = self.options.clock.now_ms();
        Command {
            command_id: self.new_id(),
            arm: self.arm,
            issued_at_ms: now,
            deadline_ms: now + timeout.as_millis() as u64,
            action,
            planner: Some(self.planner.clone()),
        }
    }

    /// Check a command against the envelope (with the current state when there is one).
    pub fn check(&self, command: &Command) -> Result<(), ClientError> {
        let envelope = &self.options.envelope;
        let now = self.options.clock.now_ms();
        match self.state() {
            Some(state) => envelope.check_at(command, Some(&state), now).map(|_| ()),
            None => envelope.check_at(command, None, now).map(|_| ()),
        }
        .map_err(|r| ClientError::Refused(r, self.arm))
    }

    /// Send a command and return the driver's acceptance; a reply lost on the way is retried
    /// with the same id.
    #[tracing::instrument(skip(self, command), fields(arm = %self.arm, id = %command.command_id, action = command.action.name()))]
    pub async fn send(&self, mut command: Command) -> Result<Ticket, ClientError> {
        // Whatever goes out through this client comes from this planner, the lease holder.
        command.planner.get_or_insert_with(|| self.planner.clone());
        if command.arm != self.arm {
            return Err(ClientError::Rejected {
                arm: self.arm,
                id: command.command_id.clone(),
                reason: format!("command addressed to the {} arm", command.arm),
            });
        }
        self.check(&command)?;
        let payload = plane::encode(&command)?;
        let sent_at = Instant::now();
        let attempts = self.options.retries + 1;
        for attempt in 1..=attempts {
            self.sent.fetch_add(1, Ordering::Relaxed);
            let replies = self
                .querier
                .get()
                .payload(payload.clone())
                .encoding(plane::encoding_of::<Command>())
                .await
                .map_err(zerr("command query"))?;
            let reply = tokio::time::timeout(self.options.reply_timeout, replies.recv_async()).await;
            let Ok(Ok(reply)) = reply else {
                tracing::warn!(attempt, "no reply to the command");
                if attempt < attempts {
                    // A query closed without replies returns at once; space out the retries.
                    tokio::time::sleep(self.options.reply_timeout / 10).await;
                }
                continue;
            };
            let sample = match reply.into_result() {
                Ok(sample) => sample,
                // The driver took longer than the query may last (a busy machine): no answer yet,
                // so ask again under the same id, which the driver recognises and answers once.
                Err(e) if plane::is_zenoh_timeout(&e) => {
                    tracing::warn!(attempt, "the command query timed out");
                    continue;
                }
                Err(e) => {
                    return Err(ClientError::ReplyError {
                        arm: self.arm,
                        id: command.command_id.clone(),
                        reason: e.payload().try_to_string().map(|s| s.to_string()).unwrap_or_default(),
                    });
                }
            };
            let answer: CommandReply = plane::decode(sample.payload(), Some(sample.encoding()))?;
            if !answer.accepted {
                return Err(ClientError::Rejected {
                    arm: self.arm,
                    id: command.command_id.clone(),
                    reason: answer.reason.unwrap_or_default(),
                });
            }
            return Ok(Ticket { command, reply: answer, sent_at });
        }
        Err(ClientError::NoReply { arm: self.arm, id: command.command_id.clone(), attempts })
    }

    /// Await the outcome of an accepted command until its deadline (plus a grace period).
    #[tracing::instrument(skip(self, ticket), fields(arm = %self.arm, id = %ticket.command.command_id))]
    pub async fn outcome(&self, ticket: &Ticket) -> Result<Outcome, ClientError> {
        let id = &ticket.command.command_id;
        let remaining = Duration::from_millis(ticket.command.deadline_ms.saturating_sub(self.options.clock.now_ms()));
        let until = Instant::now() + remaining + self.options.deadline_grace;
        let mut events = self.events.clone();
        let mut alive = self.alive.clone();
        let mut watchdog = Watchdog::new(self.options.state_stale_after);
        let tick = watchdog.tick;
        loop {
            events.borrow_and_update();
            let done = self.shared.terminal.lock().ok().and_then(|m| m.get(id).cloned());
            if let Some(event) = done {
                if event.status == Lifecycle::Succeeded {
                    return Ok(Outcome { event, elapsed: ticket.sent_at.elapsed() });
                }
                return Err(ClientError::Ended {
                    arm: self.arm,
                    id: id.clone(),
                    status: event.status,
                    reason: event.reason.unwrap_or_default(),
                    errors: event.errors,
                });
            }
            if !*alive.borrow_and_update() {
                return Err(ClientError::DriverLost { arm: self.arm, id: id.clone() });
            }
            let age = self.state_age().unwrap_or(Duration::MAX);
            if let Some(age) = watchdog.stale(Instant::now(), age) {
                let age_ms = age.as_millis().min(u128::from(u64::MAX)) as u64;
                return Err(ClientError::StateStale { arm: self.arm, id: id.clone(), age_ms });
            }
            if Instant::now() >= until {
                return Err(ClientError::DeadlineExceeded { arm: self.arm, id: id.clone() });
            }
            tokio::select! {
                _ = events.changed() => {}
                _ = alive.changed() => {}
                _ = tokio::time::sleep(tick) => {}
            }
        }
    }

    /// Send and await: the command's outcome within `timeout`.
    pub async fn execute(&self, action: Action, timeout: Duration) -> Result<Outcome, ClientError> {
        let command = self.command(action, timeout);
        self.execute_command(command).await
    }

    /// Send and await a prepared command (e.g. a retry with the same id).
    pub async fn execute_command(&self, command: Command) -> Result<Outcome, ClientError> {
        let ticket = self.send(command).await?;
        self.outcome(&ticket).await
    }
}

/// The planner's client of one rig: both arms and the planner token.
pub struct RigClient {
    keys: RigKeys,
    left: ArmClient,
    right: ArmClient,
    sent: Arc<AtomicU64>,
    _token: zenoh::liveliness::LivelinessToken,
}

impl RigClient {
    /// Declare the planner token and the per-arm plumbing, then wait (up to the connect
    /// timeout) until both drivers are matched, alive and streaming state.
    #[tracing::instrument(skip(session, options), fields(rig = keys.rig()))]
    pub async fn connect(session: &Session, keys: RigKeys, options: ClientOptions) -> Result<Self, ClientError> {
        let name = options.planner_name.clone().unwrap_or_else(|| default_planner_name(session));
        plane::check_planner_name(&name)?;
        let token = session
            .liveliness()
            .declare_token(keys.planner_alive(&name))
            .await
            .map_err(zerr("planner liveliness token"))?;
        let sent = Arc::new(AtomicU64::new(0));
        let next_id = Arc::new(AtomicU64::new(1));
        let (s, n) = (sent.clone(), next_id.clone());
        let mut left = ArmClient::declare(session, &keys, Arm::Left, &options, s, n, name.clone()).await?;
        let mut right = ArmClient::declare(session, &keys, Arm::Right, &options, sent.clone(), next_id, name).await?;
        let until = Instant::now() + options.connect_timeout;
        left.wait_ready(until).await?;
        right.wait_ready(until).await?;
        Ok(Self { keys, left, right, sent, _token: token })
    }

    pub fn keys(&self) -> &RigKeys {
        &self.keys
    }

    /// This planner's name (its token `<prefix>/<rig>/planner/alive/<name>`).
    pub fn planner(&self) -> &str {
        self.left.planner()
    }

    pub fn arm(&self, arm: Arm) -> &ArmClient {
        match arm {
            Arm::Left => &self.left,
            Arm::Right => &self.right,
        }
    }

    /// Commands put on the wire so far (each attempt counts).
    pub fn commands_sent(&self) -> u64 {
        self.sent.load(Ordering::Relaxed)
    }

    /// Send and await a command on one arm.
    pub async fn execute(&self, arm: Arm, action: Action, timeout: Duration) -> Result<Outcome, ClientError> {
        self.arm(arm).execute(action, timeout).await
    }

    /// Stop both arms at once; every arm is tried, the first failure is returned.
    pub async fn stop_all(&self) -> Result<(), ClientError> {
        let timeout = Duration::from_secs(2);
        let (l, r) = tokio::join!(self.left.execute(Action::Stop, timeout), self.right.execute(Action::Stop, timeout));
        l.and(r).map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_quiet_stream_is_stale_on_a_check_that_ran_on_time() {
        let limit = Duration::from_millis(300);
        let mut dog = Watchdog::new(limit);
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        assert_eq!(dog.stale(at(0), Duration::from_millis(10)), None);
        assert_eq!(dog.stale(at(75), Duration::from_millis(85)), None);
        // Checks every tick (75 ms): the stream quiet past 300 ms is stale at the next one.
        let mut t = 75;
        let mut age = 85;
        let caught = loop {
            t += 75;
            age += 75;
            if let Some(a) = dog.stale(at(t), Duration::from_millis(age)) {
                break a;
            }
        };
        assert!(caught > limit && caught <= limit + Duration::from_millis(75), "{caught:?}");
    }

    #[test]
    fn a_late_check_defers_the_judgement_to_the_next_timely_one() {
        let limit = Duration::from_millis(300);
        let mut dog = Watchdog::new(limit);
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        assert_eq!(dog.stale(at(0), Duration::from_millis(5)), None);
        // The process was not scheduled for 600 ms: the samples of that time are unread.
        assert_eq!(dog.stale(at(600), Duration::from_millis(605)), None);
        // On time again, and the samples came in: fresh.
        assert_eq!(dog.stale(at(675), Duration::from_millis(3)), None);
        // On time and still nothing: stale.
        assert_eq!(dog.stale(at(750), Duration::from_millis(750)), Some(Duration::from_millis(750)));
    }

    #[test]
    fn a_stream_quiet_for_four_limits_is_stale_even_when_every_check_is_late() {
        let limit = Duration::from_millis(300);
        let mut dog = Watchdog::new(limit);
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        assert_eq!(dog.stale(at(0), Duration::from_millis(5)), None);
        assert_eq!(dog.stale(at(700), Duration::from_millis(705)), None);
        assert_eq!(dog.stale(at(1400), Duration::from_millis(1405)), Some(Duration::from_millis(1405)));
    }
}
