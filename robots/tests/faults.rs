//! The fault table, against the in-process simulated arms over real Zenoh peers on 127.0.0.1:
//! each fault is injected mid-motion (or mid-command) and must end in a safe stop or a
//! recovery, with no command executed twice. Every test repeats its fault
//! `AGDO_FAULT_TRIALS` times (default 3; the README's figures come from 20) and prints one
//! line `fault <name>: <n> trials, median <ms>, max <ms> (<what was timed>)`. The faults that
//! need whole processes (the planner killed, the grounding service dying, a full disk, the
//! franky-sim rig) are in the workspace's `tests/faults.rs`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use agdo_core::Arm;
use agdo_robots::config::{self, LoopbackPair, Role};
use agdo_robots::plane::{self, Action, Dynamics, Lifecycle, Pose, Reference, StatusEvent, error_flag};
use agdo_robots::sim::{Fault, SimOptions, SimRig};
use agdo_robots::{ClientError, ClientOptions, RigClient, RigKeys};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn trials() -> usize {
    std::env::var("AGDO_FAULT_TRIALS").ok().and_then(|v| v.parse().ok()).unwrap_or(3).max(1)
}

fn run<F: std::future::Future<Output = ()>>(limit: Duration, body: F) {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    rt.block_on(async { tokio::time::timeout(limit, body).await.expect("test timed out") });
}

/// Print the figures of one fault and return (median, max).
fn report(name: &str, what: &str, mut times: Vec<Duration>) -> (Duration, Duration) {
    times.sort();
    let median = times[times.len() / 2];
    let max = *times.last().unwrap();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    println!("fault {name}: {} trials, median {:.1} ms, max {:.1} ms ({what})", times.len(), ms(median), ms(max));
    (median, max)
}

fn keys() -> RigKeys {
    RigKeys::new("agdo", "fault-cell").unwrap()
}

fn move_to(p: [f64; 3], factor: f64) -> Action {
    Action::MoveCartesian {
        pose: Pose::top_down(p, 0.0),
        reference: Reference::Absolute,
        dynamics: Dynamics::uniform(factor),
        guards: vec![],
    }
}

/// Targets that alternate so that every trial moves.
fn target(trial: usize, arm: Arm) -> [f64; 3] {
    let y = if arm == Arm::Left { 0.2 } else { -0.2 };
    if trial.is_multiple_of(2) { [0.6, y, 0.12] } else { [0.4, y * 0.5, 0.3] }
}

async fn rig(speedup: f64, options: ClientOptions) -> (LoopbackPair, SimRig, RigClient) {
    let pair = LoopbackPair::open().await.unwrap();
    let rig = SimRig::spawn(&pair.listener, keys(), SimOptions { speedup, ..SimOptions::default() }).await.unwrap();
    let client = RigClient::connect(&pair.connector, keys(), options).await.unwrap();
    (pair, rig, client)
}

/// Wait for the terminal status of `id` on a plain subscriber; when it came.
async fn terminal(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    id: &plane::CommandId,
    limit: Duration,
) -> Option<(StatusEvent, Instant)> {
    let until = Instant::now() + limit;
    while Instant::now() < until {
        let Ok(Ok(sample)) = tokio::time::timeout(Duration::from_millis(100), sub.recv_async()).await else {
            continue;
        };
        let event: StatusEvent = plane::decode(sample.payload(), Some(sample.encoding())).unwrap();
        if &event.command_id == id && event.status.is_terminal() {
            return Some((event, Instant::now()));
        }
    }
    None
}

#[test]
fn driver_killed_mid_motion_fails_the_command_at_once() {
    run(Duration::from_secs(120), async {
        let mut times = Vec::new();
        for trial in 0..trials() {
            let options = ClientOptions { state_stale_after: Duration::from_secs(3), ..ClientOptions::default() };
            let (_pair, rig, client) = rig(1.0, options).await;
            let left = client.arm(Arm::Left);
            let ticket =
                left.send(left.command(move_to(target(trial, Arm::Left), 0.05), Duration::from_secs(10))).await;
            let ticket = ticket.unwrap();
            tokio::time::sleep(Duration::from_millis(200)).await;
            let killed = Instant::now();
            rig.inject(Arm::Left, Fault::Die);
            let err = left.outcome(&ticket).await.unwrap_err();
            times.push(killed.elapsed());
            assert!(matches!(err, ClientError::DriverLost { arm: Arm::Left, .. }), "{err}");
            assert_eq!(rig.executions(Arm::Left, &ticket.command.command_id), 1);
            // The other arm is untouched and still takes commands.
            client
                .execute(Arm::Right, Action::GripperMove { width: 0.06, speed: 0.1 }, Duration::from_secs(5))
                .await
                .unwrap();
            rig.shutdown().await;
        }
        let (_, max) = report("driver_killed", "kill to the planner's DriverLost", times);
        assert!(max < Duration::from_secs(1));
    });
}

/// A reply lost to `fault` before every trial: the client resends under the same id once, and
/// the command executes once.
fn resent_once(name: &str, options: ClientOptions, fault: Fault) {
    run(Duration::from_secs(120), async {
        let (_pair, rig, client) = rig(8.0, options).await;
        let left = client.arm(Arm::Left);
        let mut times = Vec::new();
        for trial in 0..trials() {
            rig.inject(Arm::Left, fault.clone());
            let command = left.command(move_to(target(trial, Arm::Left), 0.3), Duration::from_secs(10));
            let id = command.command_id.clone();
            let sent = client.commands_sent();
            let started = Instant::now();
            let ticket = left.send(command).await.unwrap();
            times.push(started.elapsed());
            left.outcome(&ticket).await.unwrap();
            assert_eq!(client.commands_sent() - sent, 2, "one resend with the same id");
            assert_eq!(rig.executions(Arm::Left, &id), 1, "executed once");
        }
        report(name, "send to accepted, through one resend", times);
        rig.shutdown().await;
    });
}

#[test]
fn dropped_reply_is_retried_and_executes_once() {
    resent_once("reply_dropped", ClientOptions::default(), Fault::DropNextReply);
}

/// A reply later than the query may last (a driver slowed by a busy machine): Zenoh ends the
/// query with its own `Timeout` error, and the client asks again under the same id.
#[test]
fn reply_later_than_the_query_lasts_is_asked_again_and_executes_once() {
    let options = ClientOptions { reply_timeout: Duration::from_millis(400), ..ClientOptions::default() };
    resent_once("reply_timed_out", options, Fault::DelayNextReply(Duration::from_millis(900)));
}

#[test]
fn reply_delayed_past_the_deadline_ends_in_the_drivers_abort() {
    run(Duration::from_secs(120), async {
        let options = ClientOptions { reply_timeout: Duration::from_millis(1500), ..ClientOptions::default() };
        let (pair, rig, client) = rig(1.0, options).await;
        let status = pair.connector.declare_subscriber(keys().status(Arm::Right)).await.unwrap();
        let right = client.arm(Arm::Right);
        let mut times = Vec::new();
        for trial in 0..trials() {
            rig.inject(Arm::Right, Fault::DelayReplies(Duration::from_millis(900)));
            // A slow motion whose deadline (600 ms) passes before its reply (900 ms) arrives.
            let command = right.command(move_to(target(trial, Arm::Right), 0.05), Duration::from_millis(600));
            let deadline = command.deadline_ms;
            let id = command.command_id.clone();
            let result = right.execute_command(command).await;
            let err = result.unwrap_err();
            assert!(
                matches!(&err, ClientError::Ended { status: Lifecycle::Aborted, reason, .. } if reason.contains("deadline")),
                "{err}"
            );
            let (event, _) = terminal(&status, &id, Duration::from_secs(1)).await.expect("the abort is published");
            assert_eq!(event.status, Lifecycle::Aborted);
            times.push(Duration::from_millis(event.stamp_ms.saturating_sub(deadline)));
            assert_eq!(rig.executions(Arm::Right, &id), 1);
            rig.inject(Arm::Right, Fault::DelayReplies(Duration::ZERO));
            // The arm halted where it was and takes the next command.
            right.execute(Action::GripperMove { width: 0.07, speed: 0.1 }, Duration::from_secs(5)).await.unwrap();
        }
        report("reply_late", "deadline to the driver's abort", times);
        rig.shutdown().await;
    });
}

#[test]
fn duplicated_and_reordered_answers_change_nothing() {
    run(Duration::from_secs(120), async {
        let (_pair, rig, client) = rig(8.0, ClientOptions::default()).await;
        let left = client.arm(Arm::Left);
        let (mut dup, mut reordered) = (Vec::new(), Vec::new());
        for trial in 0..trials() {
            rig.inject(Arm::Left, Fault::DuplicateNextReply);
            let command = left.command(move_to(target(trial, Arm::Left), 0.3), Duration::from_secs(10));
            let id = command.command_id.clone();
            let started = Instant::now();
            let outcome = left.execute_command(command).await.unwrap();
            dup.push(started.elapsed());
            assert_eq!(outcome.event.status, Lifecycle::Succeeded);
            assert_eq!(rig.executions(Arm::Left, &id), 1);

            rig.inject(Arm::Left, Fault::ReorderNextStatus);
            let command = left.command(move_to(target(trial + 1, Arm::Left), 0.3), Duration::from_secs(10));
            let id = command.command_id.clone();
            let started = Instant::now();
            let outcome = left.execute_command(command).await.unwrap();
            reordered.push(started.elapsed());
            assert_eq!(outcome.event.status, Lifecycle::Succeeded);
            assert_eq!(rig.executions(Arm::Left, &id), 1);
            // The late `accepted` and `executing` of that command confuse nothing after it.
            left.execute(
                Action::GripperMove { width: 0.05 + 0.01 * (trial % 2) as f64, speed: 0.1 },
                Duration::from_secs(5),
            )
            .await
            .unwrap();
        }
        report("reply_duplicated", "whole motion, succeeded once", dup);
        report("status_reordered", "whole motion, succeeded once", reordered);
        rig.shutdown().await;
    });
}

#[test]
fn reflex_mid_motion_aborts_until_recovered() {
    run(Duration::from_secs(120), async {
        let (pair, rig, client) = rig(4.0, ClientOptions::default()).await;
        let status = pair.connector.declare_subscriber(keys().status(Arm::Right)).await.unwrap();
        let right = client.arm(Arm::Right);
        let (mut abort, mut recover) = (Vec::new(), Vec::new());
        for trial in 0..trials() {
            rig.inject(Arm::Right, Fault::ReflexMidMotion(0.5));
            let command = right.command(move_to(target(trial, Arm::Right), 0.3), Duration::from_secs(10));
            let id = command.command_id.clone();
            let err = right.execute_command(command).await.unwrap_err();
            let seen = plane::now_ms();
            let ClientError::Ended { status: ended, errors, .. } = &err else { panic!("expected an abort, got {err}") };
            assert_eq!(*ended, Lifecycle::Aborted);
            assert!(errors.iter().any(|e| e == error_flag::CARTESIAN_REFLEX), "{errors:?}");
            // From the reflex (the abort's own stamp, made as the arm halted) to the planner's error.
            let (event, _) = terminal(&status, &id, Duration::from_secs(1)).await.expect("the abort is published");
            abort.push(Duration::from_millis(seen.saturating_sub(event.stamp_ms)));
            assert_eq!(rig.executions(Arm::Right, &id), 1);
            let refused = right.execute(move_to(target(trial + 1, Arm::Right), 0.3), Duration::from_secs(5)).await;
            assert!(refused.unwrap_err().to_string().contains("reflex"));
            let started = Instant::now();
            right.execute(Action::RecoverErrors, Duration::from_secs(5)).await.unwrap();
            right.execute(move_to(target(trial + 1, Arm::Right), 0.3), Duration::from_secs(10)).await.unwrap();
            recover.push(started.elapsed());
        }
        report("reflex", "reflex event to the planner's error", abort);
        report("reflex_recovered", "recover_errors and the next motion", recover);
        rig.shutdown().await;
    });
}

/// A TCP relay that can be cut (everything read is dropped, new links are held open and
/// unanswered) and healed (links from before the cut are closed, new ones relayed).
struct Partition {
    port: u16,
    cut: Arc<AtomicBool>,
    epoch: Arc<AtomicU64>,
}

/// Copy `from` to `to` while the epoch is `born`, dropping what is read while cut.
async fn pump(
    mut from: tokio::net::tcp::OwnedReadHalf,
    mut to: tokio::net::tcp::OwnedWriteHalf,
    cut: Arc<AtomicBool>,
    epoch: Arc<AtomicU64>,
    born: u64,
) {
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = tokio::select! {
            r = from.read(&mut buf) => match r {
                Ok(0) | Err(_) => break,
                Ok(n) => n,
            },
            _ = tokio::time::sleep(Duration::from_millis(20)) => 0,
        };
        if epoch.load(Ordering::SeqCst) != born {
            break;
        }
        if n == 0 || cut.load(Ordering::SeqCst) {
            continue;
        }
        if to.write_all(&buf[..n]).await.is_err() {
            break;
        }
    }
}

impl Partition {
    async fn start(target: u16) -> Self {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let port = listener.local_addr().unwrap().port();
        let (cut, epoch) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicU64::new(0)));
        let (c, e) = (cut.clone(), epoch.clone());
        tokio::spawn(async move {
            while let Ok((inbound, _)) = listener.accept().await {
                let (cut, epoch) = (c.clone(), e.clone());
                tokio::spawn(async move {
                    let born = epoch.load(Ordering::SeqCst);
                    if cut.load(Ordering::SeqCst) {
                        // Unreachable: hold the link open until the cut heals, then drop it.
                        while epoch.load(Ordering::SeqCst) == born {
                            tokio::time::sleep(Duration::from_millis(20)).await;
                        }
                        return;
                    }
                    let Ok(outbound) = tokio::net::TcpStream::connect(("127.0.0.1", target)).await else { return };
                    let (ar, aw) = inbound.into_split();
                    let (br, bw) = outbound.into_split();
                    let up = pump(ar, bw, cut.clone(), epoch.clone(), born);
                    let down = pump(br, aw, cut, epoch, born);
                    tokio::join!(up, down);
                });
            }
        });
        Self { port, cut, epoch }
    }

    fn cut(&self) {
        self.cut.store(true, Ordering::SeqCst);
    }

    fn heal(&self) {
        self.cut.store(false, Ordering::SeqCst);
        self.epoch.fetch_add(1, Ordering::SeqCst);
    }
}

#[test]
fn partition_of_two_seconds_stops_the_arm_then_heals() {
    run(Duration::from_secs(240), async {
        const LEASE_MS: u64 = 1000;
        let lease = |mut s: config::Settings| {
            s.lease_ms = LEASE_MS;
            s
        };
        let (driver, port) =
            config::open_on_free_port(|p| lease(config::loopback_settings("fault-cell", Some(p), None)), Role::Driver)
                .await
                .unwrap();
        let rig = SimRig::spawn(&driver, keys(), SimOptions { speedup: 1.0, ..SimOptions::default() }).await.unwrap();
        // Watches the drivers directly, past the partition.
        let observer =
            config::open(config::loopback_settings("fault-cell", None, Some(port)).to_zenoh(Role::Planner).unwrap())
                .await
                .unwrap();
        let status = observer.declare_subscriber(keys().status(Arm::Left)).await.unwrap();
        let relay = Partition::start(port).await;
        let planner = config::open(
            lease(config::loopback_settings("fault-cell", None, Some(relay.port))).to_zenoh(Role::Planner).unwrap(),
        )
        .await
        .unwrap();
        let client = RigClient::connect(&planner, keys(), ClientOptions::default()).await.unwrap();
        let left = client.arm(Arm::Left);
        let (mut halted, mut noticed, mut healed) = (Vec::new(), Vec::new(), Vec::new());
        for trial in 0..trials() {
            // A slow motion (seconds) to the farther of two corners, so that the cut lands in it.
            let p = left.state().unwrap().tcp.position;
            let corners = [[0.68, 0.35, 0.1], [0.3, -0.2, 0.45]];
            let d = |c: [f64; 3]| (0..3).map(|i| (c[i] - p[i]).powi(2)).sum::<f64>();
            let far = if d(corners[0]) > d(corners[1]) { corners[0] } else { corners[1] };
            let ticket = left.send(left.command(move_to(far, 0.03), Duration::from_secs(30))).await.unwrap();
            tokio::time::sleep(Duration::from_millis(300)).await;
            let cut = Instant::now();
            relay.cut();
            let err = left.outcome(&ticket).await.unwrap_err();
            noticed.push(cut.elapsed());
            assert!(matches!(err, ClientError::StateStale { .. } | ClientError::DriverLost { .. }), "{err}");
            let (event, at) =
                terminal(&status, &ticket.command.command_id, Duration::from_secs(3)).await.expect("halted");
            assert_eq!(event.status, Lifecycle::Aborted, "{event:?}");
            assert!(event.reason.unwrap_or_default().contains("planner"));
            halted.push(at - cut);
            tokio::time::sleep(Duration::from_millis(2000).saturating_sub(cut.elapsed())).await;
            relay.heal();
            let heal = Instant::now();
            // Back in business: the first command that succeeds after the heal.
            loop {
                let gripper = Action::GripperMove { width: 0.05 + 0.01 * (trial % 2) as f64, speed: 0.1 };
                match left.execute(gripper, Duration::from_secs(2)).await {
                    Ok(_) => break,
                    Err(_) if heal.elapsed() < Duration::from_secs(15) => {
                        tokio::time::sleep(Duration::from_millis(100)).await
                    }
                    Err(e) => panic!("no recovery 15 s after the heal: {e}"),
                }
            }
            healed.push(heal.elapsed());
            assert_eq!(rig.executions(Arm::Left, &ticket.command.command_id), 1);
        }
        report("partition_planner", "cut to the planner's failed command", noticed);
        let (_, max) = report("partition_driver", "cut to the drivers' halt", halted);
        report("partition_healed", "heal to the next command that succeeds", healed);
        assert!(max < Duration::from_millis(2 * LEASE_MS + 500), "the drivers halt within the lease");
        rig.shutdown().await;
    });
}
