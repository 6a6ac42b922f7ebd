//! Command round-trip over the FR3 command plane on loopback: two Zenoh peers on 127.0.0.1,
//! the simulated rig on one, the planner's `RigClient` on the other. Measures the immediate
//! accept (query to reply) and the full execute of an instant command (accept plus the
//! terminal status event), and prints median, p99 and max. `cargo bench -p agdo-robots --bench roundtrip [-- N]`.

use agdo_core::Arm;
use agdo_robots::config::LoopbackPair;
use agdo_robots::plane::Action;
use agdo_robots::sim::{SimOptions, SimRig};
use agdo_robots::{ClientOptions, RigClient, RigKeys};
use std::time::{Duration, Instant};

fn summary(name: &str, mut samples: Vec<Duration>) {
    samples.sort();
    let at = |q: f64| samples[((samples.len() as f64 - 1.0) * q).round() as usize];
    let us = |d: Duration| d.as_secs_f64() * 1e6;
    println!(
        "{name:<28} n={:<5} median {:>8.1} us   p99 {:>8.1} us   max {:>8.1} us",
        samples.len(),
        us(at(0.5)),
        us(at(0.99)),
        us(at(1.0))
    );
}

fn main() {
    let n: usize = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(1000);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    rt.block_on(async move {
        let pair = LoopbackPair::open().await.expect("loopback sessions");
        let keys = RigKeys::new("agdo", "bench").expect("keys");
        let rig = SimRig::spawn(&pair.listener, keys.clone(), SimOptions::default()).await.expect("simulated rig");
        let client = RigClient::connect(&pair.connector, keys, ClientOptions::default()).await.expect("client");
        let arm = client.arm(Arm::Left);
        for _ in 0..50 {
            arm.execute(Action::GripperStop, Duration::from_secs(2)).await.expect("warm-up");
        }
        let mut accept = Vec::with_capacity(n);
        let mut execute = Vec::with_capacity(n);
        for _ in 0..n {
            let cmd = arm.command(Action::GripperStop, Duration::from_secs(2));
            let t = Instant::now();
            let ticket = arm.send(cmd).await.expect("accepted");
            accept.push(t.elapsed());
            arm.outcome(&ticket).await.expect("succeeded");
            let t = Instant::now();
            arm.execute(Action::Stop, Duration::from_secs(2)).await.expect("stop");
            execute.push(t.elapsed());
        }
        println!("command round-trip on loopback (tcp/127.0.0.1, peer mode), {n} commands each:");
        summary("send -> accept reply", accept);
        summary("execute (accept + outcome)", execute);
        rig.shutdown().await;
    });
}
