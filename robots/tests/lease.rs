//! One planner per rig: the rig lease over real Zenoh peers on 127.0.0.1. A second planner
//! that connects while another holds the rig is refused with the holder's name, its commands
//! are refused by the drivers (a stop excepted), and when the holder goes away the lease
//! frees within the deadman time. The free-up is timed over `AGDO_FAULT_TRIALS` trials
//! (default 3): `fault lease_freed: <n> trials, median <ms>, max <ms>`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use agdo_core::Arm;
use agdo_robots::config::{self, Role};
use agdo_robots::plane::{Action, Lifecycle};
use agdo_robots::sim::{SimOptions, SimRig};
use agdo_robots::{ClientError, ClientOptions, RigClient, RigKeys};
use std::time::{Duration, Instant};

fn keys() -> RigKeys {
    RigKeys::new("agdo", "lease-cell").unwrap()
}

fn named(name: &str) -> ClientOptions {
    ClientOptions {
        planner_name: Some(name.into()),
        lease_wait: Duration::from_millis(500),
        ..ClientOptions::default()
    }
}

async fn planner_session(port: u16) -> zenoh::Session {
    config::open(config::loopback_settings("lease-cell", None, Some(port)).to_zenoh(Role::Planner).unwrap())
        .await
        .unwrap()
}

#[test]
fn a_second_planner_is_refused_until_the_holder_goes() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    rt.block_on(async {
        tokio::time::timeout(Duration::from_secs(120), body()).await.expect("test timed out");
    });
}

async fn body() {
    let (driver, port) =
        config::open_on_free_port(|p| config::loopback_settings("lease-cell", Some(p), None), Role::Driver)
            .await
            .unwrap();
    let rig = SimRig::spawn(&driver, keys(), SimOptions { speedup: 8.0, ..SimOptions::default() }).await.unwrap();
    let trials = std::env::var("AGDO_FAULT_TRIALS").ok().and_then(|v| v.parse().ok()).unwrap_or(3usize).max(1);
    let mut freed = Vec::new();
    for trial in 0..trials {
        let (a, b) = (format!("planner-a{trial}"), format!("planner-b{trial}"));
        let holder_session = planner_session(port).await;
        let holder = RigClient::connect(&holder_session, keys(), named(&a)).await.unwrap();
        holder
            .execute(Arm::Left, Action::GripperMove { width: 0.05, speed: 0.1 }, Duration::from_secs(5))
            .await
            .unwrap();

        // A second planner: refused at connect, naming the holder.
        let second_session = planner_session(port).await;
        let refused = RigClient::connect(&second_session, keys(), named(&b)).await;
        match refused {
            Err(ClientError::RigHeld { holder: h, me, .. }) => {
                assert_eq!((h.as_str(), me.as_str()), (a.as_str(), b.as_str()))
            }
            Err(other) => panic!("expected the rig to be held by {a}, got {other}"),
            Ok(_) => panic!("a second planner took a held rig"),
        }
        let message = ClientError::RigHeld { rig: "lease-cell".into(), holder: a.clone(), me: b.clone() }.to_string();
        assert!(message.contains(&format!("held by planner `{a}`")), "{message}");

        // Its commands, sent anyway, are refused by the drivers; its stop is not.
        let intruder = RigClient::connect(
            &second_session,
            keys(),
            ClientOptions { lease_wait: Duration::from_secs(30), ..named(&b) },
        );
        let intruder = tokio::time::timeout(Duration::from_millis(700), intruder).await;
        assert!(intruder.is_err(), "the second planner waits for the lease");
        drop(intruder);
        let raw = RawPlanner::new(&second_session, &b).await;
        let err = raw.send(Action::GripperMove { width: 0.02, speed: 0.1 }).await;
        assert!(err.contains(&format!("held by planner `{a}`")), "{err}");
        assert_eq!(raw.send(Action::Stop).await, "accepted");
        let width = holder.arm(Arm::Left).state().unwrap().gripper.width;
        assert!((width - 0.05).abs() < 1e-9, "the second planner moved nothing: {width}");
        drop(raw);

        // The holder goes: the lease frees, and the second planner gets the rig.
        drop(holder);
        holder_session.close().await.unwrap();
        let gone = Instant::now();
        let second = loop {
            match RigClient::connect(&second_session, keys(), named(&b)).await {
                Ok(c) => break c,
                Err(ClientError::RigHeld { .. }) if gone.elapsed() < Duration::from_secs(10) => continue,
                Err(e) => panic!("the lease did not free: {e}"),
            }
        };
        freed.push(gone.elapsed());
        let outcome =
            second.execute(Arm::Left, Action::GripperMove { width: 0.06, speed: 0.1 }, Duration::from_secs(5)).await;
        assert_eq!(outcome.unwrap().event.status, Lifecycle::Succeeded);
        drop(second);
        second_session.close().await.unwrap();
    }
    freed.sort();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    let (median, max) = (freed[freed.len() / 2], *freed.last().unwrap());
    println!(
        "fault lease_freed: {} trials, median {:.1} ms, max {:.1} ms (holder gone to the next planner connected)",
        freed.len(),
        ms(median),
        ms(max)
    );
    assert!(max < Duration::from_secs(2), "the lease frees within the deadman time");
    rig.shutdown().await;
}

/// Commands from planner `name` straight onto the command keys, without a lease.
struct RawPlanner {
    querier: zenoh::query::Querier<'static>,
    name: String,
    n: std::sync::atomic::AtomicU64,
}

impl RawPlanner {
    async fn new(session: &zenoh::Session, name: &str) -> Self {
        let querier = session.declare_querier(keys().cmd(Arm::Left)).await.unwrap();
        Self { querier, name: name.into(), n: 0.into() }
    }

    /// `accepted`, or the reason of the refusal.
    async fn send(&self, action: Action) -> String {
        use agdo_robots::plane::{self, Command, CommandId, CommandReply};
        let n = self.n.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let now = plane::now_ms();
        let cmd = Command {
            command_id: CommandId::new(format!("raw-{}-{n}", self.name)).unwrap(),
            arm: Arm::Left,
            issued_at_ms: now,
            deadline_ms: now + 5000,
            action,
            planner: Some(self.name.clone()),
        };
        let replies =
            self.querier.get().payload(plane::encode(&cmd).unwrap()).encoding(plane::encoding_of::<Command>()).await;
        let reply = replies.unwrap().recv_async().await.unwrap().into_result().unwrap();
        let answer: CommandReply = plane::decode(reply.payload(), Some(reply.encoding())).unwrap();
        if answer.accepted { "accepted".into() } else { answer.reason.unwrap_or_default() }
    }
}
