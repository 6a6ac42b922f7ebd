//! Ray tests: `agdo bench task --ray` on a cluster of two nodes on this machine
//! (`tools/ray_local_cluster.py`, a head and one more node, one CPU each, all on 127.0.0.1).
//! The added node is removed while a run is on it: that run is tried again on the head and
//! counted once, the summary names it as retried, and every seed's outcome is the one a local
//! `bench task --jobs 2` gives (the cell is deterministic for a seed). Nothing that the cluster
//! or the benchmark starts listens on another address than loopback. An unreachable address
//! fails within seconds, naming it. Skipped, saying so, where the project's Python has no ray.

use crate::common::{python, repo, root, text};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// Why the Ray tests cannot run here, if they cannot.
fn no_ray() -> Option<String> {
    match Command::new(python()).args(["-c", "import ray"]).output() {
        Ok(o) if o.status.success() => None,
        Ok(o) => Some(format!("ray is not importable by {}: {}", python().display(), text(&o).1.trim())),
        Err(e) => Some(format!("no Python at {}: {e}", python().display())),
    }
}

/// Every process below `root` (its children, theirs, ...), from `/proc`.
fn descendants(root: u32) -> BTreeSet<u32> {
    let mut children: HashMap<u32, Vec<u32>> = HashMap::new();
    for entry in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Some(pid) = entry.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
        let Ok(stat) = std::fs::read_to_string(entry.path().join("stat")) else { continue };
        // `pid (comm) state ppid ...`; the command may hold spaces and parentheses.
        let Some(ppid) = stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().nth(1)) else { continue };
        if let Ok(ppid) = ppid.parse::<u32>() {
            children.entry(ppid).or_default().push(pid);
        }
    }
    let (mut out, mut todo) = (BTreeSet::new(), vec![root]);
    while let Some(p) = todo.pop() {
        for &c in children.get(&p).into_iter().flatten() {
            if out.insert(c) {
                todo.push(c);
            }
        }
    }
    out
}

/// TCP listeners as (local address, owning pids), from `ss -tlnpH`.
fn listeners() -> Vec<(String, Vec<u32>)> {
    let out = Command::new("ss").args(["-tlnpH"]).output().expect("run ss");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| {
            let cols: Vec<&str> = l.split_whitespace().collect();
            let local = cols.get(3)?.to_string();
            let pids = l
                .split("pid=")
                .skip(1)
                .filter_map(|s| s.split(|c: char| !c.is_ascii_digit()).next()?.parse().ok())
                .collect();
            Some((local, pids))
        })
        .collect()
}

/// Whether a listener's local address (`127.0.0.1:P`, `[::ffff:127.0.0.1]:P`, `[::1]:P`) is loopback.
fn loopback(local: &str) -> bool {
    let host = local.rsplit_once(':').map_or(local, |(h, _)| h).trim_start_matches('[').trim_end_matches(']');
    let host = host.strip_prefix("::ffff:").unwrap_or(host);
    host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// The local cluster; dropping it shuts it down and kills whatever of it is left.
struct LocalCluster {
    child: Child,
    stdin: Option<ChildStdin>,
    lines: mpsc::Receiver<String>,
    address: String,
    nodes: Vec<String>,
}

impl LocalCluster {
    fn start(nodes: usize, cpus: usize, log: &Path) -> Self {
        let mut child = Command::new(python())
            .arg(repo("tools/ray_local_cluster.py"))
            .args(["--nodes", &nodes.to_string(), "--cpus-per-node", &cpus.to_string()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(log).unwrap())
            .spawn()
            .expect("start tools/ray_local_cluster.py");
        let stdin = child.stdin.take();
        let stdout = child.stdout.take().unwrap();
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for l in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(l).is_err() {
                    break;
                }
            }
        });
        let mut cluster = Self { child, stdin, lines, address: String::new(), nodes: Vec::new() };
        let ready = cluster.next(Duration::from_secs(90));
        assert_eq!(ready["event"], "ready", "{ready}; its log:\n{}", std::fs::read_to_string(log).unwrap_or_default());
        cluster.address = ready["address"].as_str().unwrap().to_owned();
        cluster.nodes = ready["nodes"].as_array().unwrap().iter().map(|n| n.as_str().unwrap().to_owned()).collect();
        cluster
    }

    fn next(&self, timeout: Duration) -> Value {
        let line = self.lines.recv_timeout(timeout).expect("an answer from the local cluster");
        serde_json::from_str(&line).unwrap_or_else(|e| panic!("not JSON from the local cluster ({e}): {line}"))
    }

    /// Remove added node `k` (1-based) as a lost machine.
    fn remove(&mut self, k: usize) -> Value {
        writeln!(self.stdin.as_mut().unwrap(), "remove {k}").unwrap();
        self.stdin.as_mut().unwrap().flush().unwrap();
        self.next(Duration::from_secs(60))
    }
}

impl Drop for LocalCluster {
    fn drop(&mut self) {
        let tree = descendants(self.child.id());
        if let Some(mut stdin) = self.stdin.take() {
            let _ = writeln!(stdin, "quit");
        }
        let deadline = Instant::now() + Duration::from_secs(20);
        while Instant::now() < deadline && matches!(self.child.try_wait(), Ok(None)) {
            std::thread::sleep(Duration::from_millis(200));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
        // What the cluster started and left behind (a raylet, a worker): by pid, only those
        // still alive.
        for pid in tree {
            if Path::new(&format!("/proc/{pid}")).exists() {
                let _ = Command::new("kill").args(["-KILL", &pid.to_string()]).status();
            }
        }
    }
}

/// A child killed if the test ends first.
struct Killed(Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let tree = descendants(self.0.id());
        let _ = self.0.kill();
        let _ = self.0.wait();
        for pid in tree {
            if Path::new(&format!("/proc/{pid}")).exists() {
                let _ = Command::new("kill").args(["-KILL", &pid.to_string()]).status();
            }
        }
    }
}

/// The JSON events `bench task --ray` has written so far.
fn events(out: &Path) -> Vec<Value> {
    std::fs::read_to_string(out.join("ray-events.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

fn summary(out: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap()
}

/// Per seed of a category: (success, failure given), and the category's failures by class and
/// mean steps.
fn outcomes(s: &Value, category: &str) -> (BTreeMap<u64, (bool, bool)>, Value, Value) {
    let c = &s["categories"][category];
    let seeds = c["seeds"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r["seed"].as_u64().unwrap(), (r["success"].as_bool().unwrap(), !r["failure"].is_null())))
        .collect();
    (seeds, c["failures"].clone(), c["mean_steps"].clone())
}

#[test]
fn bench_task_on_ray_survives_a_lost_node_and_matches_the_local_run() {
    if let Some(why) = no_ray() {
        println!("skipped: {why}");
        return;
    }
    let t0 = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let (ray_out, local_out) = (dir.path().join("ray"), dir.path().join("local"));
    let mut cluster = LocalCluster::start(1, 1, &dir.path().join("cluster.log"));
    println!("cluster up at {} in {:.1} s", cluster.address, t0.elapsed().as_secs_f64());

    let t1 = Instant::now();
    let bench = Command::new(env!("CARGO_BIN_EXE_agdo"))
        .args(["bench", "task", "--ray", &cluster.address, "--node-ip", "127.0.0.1"])
        .args(["--categories", "tie", "--seeds", "3", "--out"])
        .arg(&ray_out)
        .current_dir(root())
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(dir.path().join("ray.out")).unwrap())
        .stderr(std::fs::File::create(dir.path().join("ray.err")).unwrap())
        .spawn()
        .expect("start agdo bench task --ray");
    let mut bench = Killed(bench);

    // Once a run has started on the added node and its organize process is going, that node goes.
    let added = cluster.nodes[0].clone();
    let deadline = Instant::now() + Duration::from_secs(90);
    let lost_run = loop {
        if let Some(e) = events(&ray_out).iter().find(|e| e["event"] == "started" && e["node"] == added.as_str()) {
            break e["run"].as_str().unwrap().to_owned();
        }
        assert!(Instant::now() < deadline, "no run started on the added node: {:?}", events(&ray_out));
        assert!(
            matches!(bench.0.try_wait(), Ok(None)),
            "the benchmark ended early: {:?}",
            std::fs::read_to_string(dir.path().join("ray.err"))
        );
        std::thread::sleep(Duration::from_millis(300));
    };
    std::thread::sleep(Duration::from_secs(3));
    // Everything the cluster and the benchmark run listens on loopback only, the runs' own
    // worlds and the driver included.
    let ours: BTreeSet<u32> = descendants(cluster.child.id())
        .into_iter()
        .chain(descendants(bench.0.id()))
        .chain([cluster.child.id(), bench.0.id()])
        .collect();
    let mine: Vec<(String, Vec<u32>)> =
        listeners().into_iter().filter(|(_, pids)| pids.iter().any(|p| ours.contains(p))).collect();
    assert!(mine.len() >= 4, "the cluster's listeners were not found: {mine:?}");
    let outside: Vec<&(String, Vec<u32>)> = mine.iter().filter(|(local, _)| !loopback(local)).collect();
    assert!(outside.is_empty(), "listening beyond loopback: {outside:?}");
    let removed = cluster.remove(1);
    assert_eq!(removed["event"], "removed", "{removed}");
    println!("removed the added node {:.1} s into the run of {lost_run}", t1.elapsed().as_secs_f64());

    // A liveness bound, not a speed target: the runs left share the head's one CPU, one after
    // another, and a busy machine takes a minute or more for each (five on 2 cores with a
    // benchmark beside the suite). So the bound is on progress: the driver must log an event
    // (a run started, finished or retried) at least every 10 minutes.
    let (mut seen, mut last) = (0, Instant::now());
    let status = loop {
        if let Some(s) = bench.0.try_wait().unwrap() {
            break s;
        }
        let now = events(&ray_out);
        if now.len() > seen {
            (seen, last) = (now.len(), Instant::now());
        }
        assert!(last.elapsed() < Duration::from_secs(600), "agdo bench task --ray made no progress in 600 s: {now:?}");
        std::thread::sleep(Duration::from_millis(300));
    };
    let ray_s = t1.elapsed().as_secs_f64();
    let stdout = std::fs::read_to_string(dir.path().join("ray.out")).unwrap_or_default();
    let stderr = std::fs::read_to_string(dir.path().join("ray.err")).unwrap_or_default();
    assert!(
        status.success(),
        "agdo bench task --ray failed:\n{stdout}\n{stderr}\n{}",
        std::fs::read_to_string(ray_out.join("ray-driver.log")).unwrap_or_default()
    );
    println!("{stdout}ray run: {ray_s:.1} s");
    let address = cluster.address.clone();
    drop(cluster);

    let s = summary(&ray_out);
    // Every seed once, though one was started twice.
    let seeds: Vec<u64> =
        s["categories"]["tie"]["seeds"].as_array().unwrap().iter().map(|r| r["seed"].as_u64().unwrap()).collect();
    assert_eq!(seeds, vec![1, 2, 3], "{s}");
    assert_eq!(s["runs"], 3);
    for seed in 1..=3 {
        assert!(ray_out.join(format!("runs/tie-{seed}/record.jsonl")).is_file(), "no record of seed {seed}");
        assert!(ray_out.join(format!("runs/tie-{seed}.log")).is_file(), "no log of seed {seed}");
    }
    let ray = &s["ray"];
    assert_eq!(ray["address"], address.as_str());
    let retried: Vec<&str> = ray["retried"].as_array().unwrap().iter().filter_map(Value::as_str).collect();
    assert!(retried.contains(&lost_run.as_str()), "{lost_run} is not listed as retried: {ray}");
    let nodes = ray["nodes"].as_array().unwrap();
    assert_eq!(nodes.len(), 2, "{ray}");
    assert_eq!(nodes.iter().map(|n| n["runs"].as_u64().unwrap()).sum::<u64>(), 3, "{ray}");
    assert_eq!(ray["failed"], 0, "{ray}");
    assert!(stdout.contains("ray: 2 nodes at") && stdout.contains(&format!("retried: {lost_run}")), "{stdout}");
    let finished = events(&ray_out).iter().filter(|e| e["event"] == "finished").count();
    assert_eq!(finished, 3, "each run finished once: {:?}", events(&ray_out));

    // The same seeds on this machine, two at a time.
    let t2 = Instant::now();
    let local = Command::new(env!("CARGO_BIN_EXE_agdo"))
        .args(["bench", "task", "--categories", "tie", "--seeds", "3", "--jobs", "2", "--out"])
        .arg(&local_out)
        .current_dir(root())
        .output()
        .unwrap();
    assert!(local.status.success(), "local agdo bench task failed: {:?}", text(&local));
    println!("local run: {:.1} s; the test: {:.1} s", t2.elapsed().as_secs_f64(), t0.elapsed().as_secs_f64());
    let l = summary(&local_out);
    assert!(l.get("ray").is_none(), "a local summary has no ray object");
    assert_eq!(outcomes(&s, "tie"), outcomes(&l, "tie"), "\nray: {}\nlocal: {}", s["categories"], l["categories"]);
}

#[test]
fn bench_task_on_an_unreachable_ray_address_fails_quickly_naming_it() {
    if let Some(why) = no_ray() {
        println!("skipped: {why}");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let started = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_agdo"))
        .args(["bench", "task", "--ray", "127.0.0.1:1", "--categories", "tie", "--seeds", "1", "--out"])
        .arg(dir.path())
        .current_dir(root())
        .output()
        .unwrap();
    let (stdout, stderr) = text(&out);
    assert!(!out.status.success(), "{stdout}");
    assert!(stderr.contains("127.0.0.1:1"), "the error names the address: {stderr}");
    assert!(started.elapsed() < Duration::from_secs(30), "took {:?}", started.elapsed());
    assert!(!dir.path().join("summary.json").exists());
}
