//! `agdo bench task --ray ADDRESS`: the benchmark's runs as Ray tasks. `tools/ray_bench.py`
//! (run by the project's Python, `AGDO_PYTHON`) connects to the cluster, runs one task per run
//! and writes each finished run's files under `--out` as the local benchmark lays them out; it
//! reports on standard output, one JSON event a line, which this side turns into the progress
//! bar and the outcomes. The events are kept in `ray-events.jsonl` under `--out`, the driver's
//! own messages in `ray-driver.log`.

use super::{Job, RunOutcome, TaskBenchArgs, organize_args, read_run, round3, run_folder};
use anyhow::{Context, Result, bail};
use serde_json::{Value, json};
use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// How a run that Ray could not finish is reported (and classed).
pub(super) const FAILED_ON_RAY: &str = "ray task failed";

/// The script that drives the cluster, relative to the repository.
const SCRIPT: &str = "tools/ray_bench.py";

/// How long the driver may take to connect (it bounds its own connection at 30 s; Ray's import
/// comes first).
const CONNECT_TIMEOUT: Duration = Duration::from_secs(90);

/// `tools/ray_bench.py`: under the current folder, the repository this binary was built from,
/// or a folder above the binary.
fn script() -> Result<PathBuf> {
    let mut candidates = vec![Path::new(SCRIPT).to_owned(), Path::new(env!("CARGO_MANIFEST_DIR")).join(SCRIPT)];
    if let Ok(exe) = std::env::current_exe() {
        candidates.extend(exe.ancestors().skip(1).map(|d| d.join(SCRIPT)));
    }
    if let Some(found) = candidates.iter().find(|p| p.is_file()) {
        return Ok(found.clone());
    }
    bail!(
        "--ray needs {SCRIPT}, found in none of: {} (run from the agdo repository)",
        candidates.iter().take(3).map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
    )
}

/// The last lines of a log, for an error.
fn tail(path: &Path, lines: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let last: Vec<&str> = text.lines().rev().take(lines).collect();
    if last.is_empty() {
        return String::new();
    }
    format!("; {} ends:\n  {}", path.display(), last.into_iter().rev().collect::<Vec<_>>().join("\n  "))
}

/// The runs on the cluster at `address`: their outcomes and the `ray` object of the summary.
pub(super) fn run(
    args: &TaskBenchArgs,
    address: &str,
    jobs: Vec<Job>,
    bar: &indicatif::ProgressBar,
) -> Result<(Vec<RunOutcome>, Value)> {
    let script = script()?;
    let python = agdo_robots::world::python();
    let agdo = match &args.ray_agdo {
        Some(p) => p.clone(),
        None => std::env::current_exe().context("finding the agdo binary")?,
    };
    let out = std::path::absolute(&args.out).with_context(|| format!("resolving {}", args.out.display()))?;
    // Paths reach other machines: absolute, and text.
    let weights = args.weights.as_deref().map(std::path::absolute).transpose().context("resolving --weights")?;
    let text = |p: &Path, what: &str| {
        p.to_str().map(str::to_owned).with_context(|| format!("{what} {} is not valid UTF-8", p.display()))
    };
    let mut by_name: BTreeMap<String, Job> = BTreeMap::new();
    let mut runs = Vec::new();
    for job in jobs {
        let (category, seed, repetition) = &job;
        let folder = run_folder(category, *seed, *repetition);
        // A run Ray does not finish must not be read from an earlier benchmark's files.
        let dir = out.join(&folder);
        let _ = std::fs::remove_dir_all(&dir);
        let _ = std::fs::remove_file(dir.with_file_name(format!("{category}-{seed}.log")));
        let organize = organize_args(category, *seed, &args.plugin, weights.as_deref())
            .iter()
            .map(|a| text(Path::new(a), "argument"))
            .collect::<Result<Vec<_>>>()?;
        let name = run_name(&folder);
        runs.push(json!({"run": name, "dir": text(&folder, "folder")?, "args": organize}));
        by_name.insert(name, job);
    }
    // The world's Python on the nodes: as it is set here, else each node's default.
    let env: serde_json::Map<String, Value> = ["AGDO_PYTHON", "AGDO_CACHE"]
        .iter()
        .filter_map(|k| std::env::var(k).ok().map(|v| ((*k).to_owned(), Value::String(v))))
        .collect();
    let input = serde_json::to_vec(&json!({"runs": runs, "env": env}))?;

    let driver_log = out.join("ray-driver.log");
    let log = std::fs::File::create(&driver_log).with_context(|| format!("creating {}", driver_log.display()))?;
    let events_path = out.join("ray-events.jsonl");
    let mut events_file =
        std::fs::File::create(&events_path).with_context(|| format!("creating {}", events_path.display()))?;
    let mut cmd = Command::new(&python);
    cmd.arg(&script)
        .args(["--address", address])
        .arg("--agdo")
        .arg(&agdo)
        .arg("--out")
        .arg(&out)
        .args(["--gpus-per-run", &args.gpus_per_run.to_string()])
        .args(["--max-retries", &args.max_retries.to_string()])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(log);
    if let Some(ip) = &args.node_ip {
        cmd.args(["--node-ip", ip]);
    }
    let started = Instant::now();
    let mut child = cmd.spawn().with_context(|| {
        format!(
            "starting {} {}: set AGDO_PYTHON to a Python with ray and mujoco (tools/setup.sh makes one)",
            python.display(),
            script.display()
        )
    })?;
    let driver = Driver(&mut child);
    if let Some(mut stdin) = driver.0.stdin.take() {
        // The driver reads the whole list before it connects; a driver that already ended
        // says why on its standard output.
        let _ = stdin.write_all(&input);
    }
    let (tx, rx) = mpsc::channel::<String>();
    if let Some(stdout) = driver.0.stdout.take() {
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
    }

    let mut outcomes: Vec<RunOutcome> = Vec::new();
    let mut connected = false;
    let mut fatal: Option<String> = None;
    let mut summary: Option<Value> = None;
    let mut retried: BTreeSet<String> = BTreeSet::new();
    let (mut finished, mut failed) = (0usize, 0usize);
    let status_line = |finished: usize, failed: usize, retried: usize, last: &str| {
        bar.set_message(format!("{finished} finished, {failed} failed, {retried} retried on {address}; {last}"));
    };
    status_line(0, 0, 0, "connecting");
    loop {
        let line = if connected {
            match rx.recv() {
                Ok(l) => l,
                Err(_) => break,
            }
        } else {
            match rx.recv_timeout(CONNECT_TIMEOUT.saturating_sub(started.elapsed())) {
                Ok(l) => l,
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
                Err(mpsc::RecvTimeoutError::Timeout) => bail!(
                    "no answer from the Ray cluster at {address} within {} s{}",
                    CONNECT_TIMEOUT.as_secs(),
                    tail(&driver_log, 6)
                ),
            }
        };
        let _ = writeln!(events_file, "{line}");
        let Ok(e) = serde_json::from_str::<Value>(&line) else { continue };
        let run = e["run"].as_str().unwrap_or_default();
        match e["event"].as_str().unwrap_or_default() {
            "connected" => {
                connected = true;
                let n = e["nodes"].as_array().map_or(0, Vec::len);
                status_line(finished, failed, retried.len(), &format!("connected, {n} nodes"));
            }
            "started" => {
                if e["attempt"].as_u64().is_some_and(|a| a > 1) {
                    retried.insert(run.to_owned());
                }
                let how = if e["attempt"].as_u64().is_some_and(|a| a > 1) { "again" } else { "started" };
                status_line(finished, failed, retried.len(), &format!("{run} {how} on {}", node_label(&e)));
            }
            "finished" | "failed" => {
                let Some((category, seed, repetition)) = by_name.remove(run) else { continue };
                let dir = out.join(run_folder(&category, seed, repetition));
                let seconds = e["seconds"].as_f64().unwrap_or(0.0);
                let mut outcome = read_run(&dir, &category, seed, seconds);
                outcome.repetition = repetition;
                if e["event"] == "failed" {
                    failed += 1;
                    outcome.success = false;
                    outcome.failure =
                        Some(format!("{FAILED_ON_RAY}: {}", e["error"].as_str().unwrap_or("no reason given")));
                } else {
                    finished += 1;
                }
                if e["attempts"].as_u64().is_some_and(|a| a > 1) {
                    retried.insert(run.to_owned());
                }
                let how = if e["event"] == "failed" {
                    "failed".to_owned()
                } else if outcome.success {
                    "goal reached".to_owned()
                } else {
                    "missed".to_owned()
                };
                status_line(finished, failed, retried.len(), &format!("{run}: {how}"));
                bar.inc(1);
                outcomes.push(outcome);
            }
            "summary" => summary = Some(e),
            "error" => fatal = Some(e["error"].as_str().unwrap_or("unknown error").to_owned()),
            _ => {}
        }
    }
    let status = driver.0.wait().context("waiting for the Ray driver")?;
    if let Some(error) = fatal {
        bail!("{error}{}", tail(&driver_log, 4));
    }
    let Some(summary) = summary else {
        bail!("the Ray driver ended ({status}) before the benchmark finished{}", tail(&driver_log, 8));
    };
    // Every run has an outcome; one the driver never reported is a failure.
    for (run, (category, seed, repetition)) in by_name {
        let mut outcome = read_run(&out.join(run_folder(&category, seed, repetition)), &category, seed, 0.0);
        outcome.repetition = repetition;
        outcome.success = false;
        outcome.failure = Some(format!("{FAILED_ON_RAY}: no result for {run}"));
        outcomes.push(outcome);
    }
    for r in summary["retried"].as_array().into_iter().flatten().filter_map(Value::as_str) {
        retried.insert(r.to_owned());
    }
    let nodes: Vec<Value> = summary["nodes"]
        .as_array()
        .into_iter()
        .flatten()
        .map(
            |n| json!({"node_id": n["node_id"], "hostname": n["hostname"], "runs": n["runs"], "started": n["started"]}),
        )
        .collect();
    let ray = json!({
        "address": address,
        "nodes": nodes,
        "retried": retried,
        "failed": failed,
        "wall_s": round3(started.elapsed().as_secs_f64()),
    });
    Ok((outcomes, ray))
}

/// A run's name in the events and the summary: `<category>-<seed>` for the first run of a
/// seed, `repeat-K/<category>-<seed>` for a repetition.
fn run_name(folder: &Path) -> String {
    let name = folder.to_string_lossy().into_owned();
    name.strip_prefix("runs/").map(str::to_owned).unwrap_or(name)
}

/// `node 0123abcd (host)` of an event.
fn node_label(e: &Value) -> String {
    let id = e["node"].as_str().or(e["node_id"].as_str()).unwrap_or("?");
    let short = id.get(..8).unwrap_or(id);
    match e["hostname"].as_str().filter(|h| !h.is_empty()) {
        Some(h) => format!("node {short} ({h})"),
        None => format!("node {short}"),
    }
}

/// The report's line for the `ray` object of the summary.
pub(super) fn report_line(ray: &Value) -> String {
    let nodes = ray["nodes"].as_array().map(Vec::as_slice).unwrap_or_default();
    let per_node: Vec<String> = nodes
        .iter()
        .map(|n| {
            let (runs, started) = (n["runs"].as_u64().unwrap_or(0), n["started"].as_u64().unwrap_or(0));
            let extra = if started > runs { format!(" of {started} started") } else { String::new() };
            format!("{} {runs}{extra}", node_label(n))
        })
        .collect();
    let retried: Vec<&str> = ray["retried"].as_array().into_iter().flatten().filter_map(Value::as_str).collect();
    format!(
        "ray: {} node{} at {} in {:.0} s, runs finished per node: {}; retried: {}{}",
        nodes.len(),
        if nodes.len() == 1 { "" } else { "s" },
        ray["address"].as_str().unwrap_or(""),
        ray["wall_s"].as_f64().unwrap_or(0.0),
        if per_node.is_empty() { "none".to_owned() } else { per_node.join(", ") },
        if retried.is_empty() { "none".to_owned() } else { retried.join(", ") },
        match ray["failed"].as_u64() {
            Some(n) if n > 0 => format!("; {n} failed on the cluster"),
            _ => String::new(),
        }
    )
}

/// The driver process; it is killed if this side gives up first (an error, a panic).
struct Driver<'a>(&'a mut std::process::Child);

impl Drop for Driver<'_> {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_names_follow_the_folders() {
        assert_eq!(run_name(&run_folder("tie", 3, 1)), "tie-3");
        assert_eq!(run_name(&run_folder("tie", 3, 2)), "repeat-2/tie-3");
    }

    #[test]
    fn the_report_line_names_nodes_retries_and_failures() {
        let ray = json!({
            "address": "10.0.0.5:6379",
            "nodes": [
                {"node_id": "0123456789abcdef", "hostname": "a", "runs": 3, "started": 3},
                {"node_id": "fedcba9876543210", "hostname": "b", "runs": 0, "started": 1},
            ],
            "retried": ["tie-2"],
            "failed": 1,
            "wall_s": 61.2,
        });
        assert_eq!(
            report_line(&ray),
            "ray: 2 nodes at 10.0.0.5:6379 in 61 s, runs finished per node: node 01234567 (a) 3, \
             node fedcba98 (b) 0 of 1 started; retried: tie-2; 1 failed on the cluster"
        );
    }
}
