//! `agdo bench task`: a task benchmark for comparing grounding plugins on organizing itself,
//! not only on heatmap metrics. For every category and seed it organizes a randomised scene
//! (pose, size, look and initial wrinkles drawn from the seed) in the simulated cell, one
//! `agdo organize --world --randomise` process per run (`--jobs` at once), reads each run's
//! record, and writes `summary.json` (success per category, mean steps, failure reasons, mean
//! measures) and `summary.html` (one row per category, one column per measure).
//!
//! `--repeat N` runs every seed N times (the first under `runs/`, the others under
//! `repeat-K/`, with the same run names) and reports per category how many seeds gave the
//! same record every time, timings aside (`agdo_core::record::timeless`): every grounding,
//! grasp point, command, outcome and the score. Success figures count the first run only.
//!
//! `--ray ADDRESS` runs the same list of runs, with the same organize arguments
//! (`organize_args`), on a Ray cluster instead: `tools/ray_bench.py` connects to the cluster,
//! submits one task per run (one CPU, `--gpus-per-run` GPUs), each of which runs this binary
//! (the same path on every node, or `--ray-agdo`) into a node-local folder and returns its
//! files; the script writes a finished attempt's files where the local benchmark writes them,
//! so `read_run` reads them the same way, and reports JSON lines (started, finished, failed,
//! summary) that drive the progress bar. A run whose worker or node is lost is tried again
//! (`--max-retries`); one whose retries run out counts as failed. `summary.json` gets a `ray`
//! object: the address, the nodes with the runs each finished, the runs retried and the wall
//! time. Without `--ray` nothing of this runs.

use agdo_core::record;
use anyhow::{Context, Result, bail};
use clap::Args;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

mod ray;

#[derive(Args, Debug)]
pub struct TaskBenchArgs {
    /// Grounding plugin.
    #[arg(long, default_value = "heuristic")]
    pub plugin: String,
    /// Weights of a learned plugin.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// `all` or a comma-separated list of categories.
    #[arg(long, default_value = "all")]
    pub categories: String,
    /// Seeded runs per category (seeds K to K + N - 1, K from `--first-seed`).
    #[arg(long, default_value_t = 5)]
    pub seeds: u64,
    /// The first seed: check on a range never tuned on (e.g. `--first-seed 101`).
    #[arg(long, default_value_t = 1)]
    pub first_seed: u64,
    /// Runs at once, each in its own process with its own world.
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Folder for the runs and the summary.
    #[arg(long, default_value = "runs/bench-task")]
    pub out: PathBuf,
    /// Run every seed this many times and report how many agree (residual noise).
    #[arg(long, default_value_t = 1)]
    pub repeat: u32,
    /// Run on a Ray cluster: the head's address, HOST:PORT (`ray start --head --port`). Each
    /// node runs as many runs at once as it has CPUs (`--jobs` does not apply); every node
    /// needs this agdo binary at the same path and the project's virtualenv.
    #[arg(long, value_name = "ADDRESS")]
    pub ray: Option<String>,
    /// With `--ray`: this machine's address towards the cluster (`127.0.0.1` for a cluster on
    /// this machine that binds loopback only).
    #[arg(long, value_name = "IP", requires = "ray")]
    pub node_ip: Option<String>,
    /// With `--ray`: the agdo binary's path on the nodes (default: this binary's path).
    #[arg(long, value_name = "PATH", requires = "ray")]
    pub ray_agdo: Option<PathBuf>,
    /// With `--ray`: GPUs each run asks of its node.
    #[arg(long, default_value_t = 0.0, requires = "ray")]
    pub gpus_per_run: f64,
    /// With `--ray`: how often a run is tried again when its worker or node is lost.
    #[arg(long, default_value_t = 3, requires = "ray")]
    pub max_retries: u32,
}

/// The arguments of `agdo organize` for one run (all but `--out`), the same locally and on Ray.
fn organize_args(category: &str, seed: u64, plugin: &str, weights: Option<&Path>) -> Vec<std::ffi::OsString> {
    let mut args: Vec<std::ffi::OsString> =
        ["organize", "--world", "--randomise", "--category", category, "--plugin", plugin]
            .iter()
            .map(Into::into)
            .collect();
    args.extend(["--seed".into(), seed.to_string().into()]);
    // The in-process arms share the cores with the worlds of the other jobs: a state stream
    // that pauses under that load is no lost driver.
    args.extend(["--state-timeout-ms".into(), "2000".into()]);
    if let Some(w) = weights {
        args.extend(["--weights".into(), w.as_os_str().to_owned()]);
    }
    args
}

/// Where a run's folder lies under `--out`: `runs/<category>-<seed>` for the first run of a
/// seed, `repeat-K/<category>-<seed>` for repetition K (the run's name tags its command ids,
/// so repetitions keep it, in folders of their own). Its log is `<folder>.log` beside it.
fn run_folder(category: &str, seed: u64, repetition: u32) -> PathBuf {
    let parent = if repetition == 1 { "runs".to_owned() } else { format!("repeat-{repetition}") };
    Path::new(&parent).join(format!("{category}-{seed}"))
}

/// Columns of the grid picture: the runs of each category shown, before and after each.
const GRID_RUNS: usize = 3;

/// Each category's first runs before and after, a row per category: the run's first frame and
/// its last (the scene at rest after the last motion), with a green bar under a run that reached
/// its goal and a red one under a run that did not. `None` when no run kept frames.
fn grid(out: &Path, runs: &[RunOutcome]) -> Option<image::RgbImage> {
    use super::super::eval::{fit, side_by_side, stacked};
    const SIDE: u32 = 200;
    let frames = |dir: &Path| -> Option<(image::RgbImage, image::RgbImage)> {
        let mut ids: Vec<u64> = std::fs::read_dir(dir.join("frames"))
            .ok()?
            .filter_map(|e| e.ok()?.file_name().to_str()?.parse().ok())
            .collect();
        ids.sort_unstable();
        let load = |id: &u64| image::open(dir.join("frames").join(id.to_string()).join("rgb.png")).ok();
        Some((fit(&load(ids.first()?)?.to_rgb8(), SIDE), fit(&load(ids.last()?)?.to_rgb8(), SIDE)))
    };
    let mut rows = Vec::new();
    let mut categories: Vec<&str> = runs.iter().map(|r| r.category.as_str()).collect();
    categories.dedup();
    for c in categories {
        let mut panels = Vec::new();
        for r in runs.iter().filter(|r| r.category == c && r.repetition == 1).take(GRID_RUNS) {
            let Some((before, mut after)) = frames(&out.join(run_folder(&r.category, r.seed, 1))) else { continue };
            let colour = if r.success { image::Rgb([40, 170, 60]) } else { image::Rgb([200, 40, 40]) };
            let (w, h) = after.dimensions();
            for y in h.saturating_sub(8)..h {
                for x in 0..w {
                    after.put_pixel(x, y, colour);
                }
            }
            panels.extend([before, after]);
        }
        if !panels.is_empty() {
            rows.push(side_by_side(&panels));
        }
    }
    (!rows.is_empty()).then(|| stacked(&rows))
}

/// The outcome of one run, read back from its record.
#[derive(Debug, Clone)]
struct RunOutcome {
    category: String,
    seed: u64,
    success: bool,
    steps: usize,
    failure: Option<String>,
    measures: BTreeMap<String, f64>,
    seconds: f64,
    /// The world's own figures: simulated seconds, wall seconds in physics, frames rendered,
    /// wall seconds rendering.
    world: Option<[f64; 4]>,
    /// Robot time (s) from the record, where the clock gives it.
    robot_time_s: Option<f64>,
    /// Which run of the seed this is (1 for the first).
    repetition: u32,
    /// The record without its timings, to compare repetitions.
    timeless: Vec<Value>,
    /// The recoveries the run made, by kind.
    recoveries: BTreeMap<String, usize>,
}

/// What a run did to recover, by kind, from its record: a drag of the object towards the
/// arms, a missed grasp taken again on a new frame, a failed step grounded again, a place
/// grounded on the frame its grasp was grounded on (the held cloth hid the object), a plan
/// taken over by the next one from the state the abandoned one left.
fn recoveries(events: &[Value]) -> BTreeMap<String, usize> {
    let mut out: BTreeMap<String, usize> = BTreeMap::new();
    for e in events {
        let reason = e["reason"].as_str().unwrap_or("");
        let kind = match (e["event"].as_str(), e["outcome"].as_str()) {
            (Some("step_executed"), Some("reground")) if reason.starts_with("recovery:") => "dragged within reach",
            (Some("step_executed"), Some("infeasible")) if e["decision"] == "retry" => {
                if reason.contains("grasp missed") { "grasp retried" } else { "step grounded again" }
            }
            (Some("plan_abandoned"), _) => "plan taken over",
            (Some("misfold_undone"), _) if e["failed"].is_null() => "misfold undone",
            (Some("step"), _) if !e["before_grasp"].is_null() => "placed from the view before its grasp",
            _ => continue,
        };
        *out.entry(kind.to_owned()).or_default() += 1;
    }
    // The last plan abandoned hands over to nothing.
    if events
        .iter()
        .rev()
        .find(|e| e["event"] == "plan_abandoned" || e["event"] == "plan_started")
        .is_some_and(|e| e["event"] == "plan_abandoned")
        && let Some(n) = out.get_mut("plan taken over")
    {
        *n -= 1;
        if *n == 0 {
            out.remove("plan taken over");
        }
    }
    out
}

/// A short class of why a run did not reach its goal, for counting.
fn failure_class(reason: &str) -> String {
    let r = reason.to_lowercase();
    let class = if r.starts_with(ray::FAILED_ON_RAY) {
        ray::FAILED_ON_RAY
    } else if r.starts_with("misfold") {
        "misfold"
    } else if r.contains("grasp missed") {
        "grasp missed"
    } else if r.contains("confidence") {
        "low grounding confidence"
    } else if r.contains("would cross") {
        "arms would cross"
    } else if r.contains("joint solution") || r.contains("reach") || r.contains("workspace") {
        "out of the arms' reach"
    } else if r.contains("no frame") || r.contains("at rest") {
        "no settled frame"
    } else if r.contains("simulated cell") || r.contains("world") {
        "simulated cell failed"
    } else if r.contains("separation") || r.contains("apart") {
        "grippers too close"
    } else if r.contains("no longer holds") {
        "cloth dropped"
    } else if let Some(rest) = r.strip_prefix("goal: ") {
        return format!("goal: {}", rest.split_whitespace().next().unwrap_or("missed"));
    } else {
        "other"
    };
    class.to_owned()
}

fn read_run(dir: &Path, category: &str, seed: u64, seconds: f64) -> RunOutcome {
    let mut out = RunOutcome {
        category: category.to_owned(),
        seed,
        success: false,
        steps: 0,
        failure: None,
        measures: BTreeMap::new(),
        seconds,
        world: None,
        repetition: 1,
        timeless: Vec::new(),
        robot_time_s: None,
        recoveries: BTreeMap::new(),
    };
    let events = match record::read_jsonl(&dir.join("record.jsonl")) {
        Ok(e) => e,
        Err(e) => {
            out.failure = Some(format!("no run record: {e}"));
            return out;
        }
    };
    out.timeless = record::timeless(&events, dir);
    out.recoveries = recoveries(&events);
    out.robot_time_s =
        events.iter().rev().find(|e| e["event"] == "robot_time").and_then(|e| e["robot_time_s"].as_f64());
    out.steps = events.iter().filter(|e| e["event"] == "step_executed" && e["outcome"] == "done").count();
    let finished = events.iter().rev().find(|e| e["event"] == "run_finished");
    let scored = events.iter().rev().find(|e| e["event"] == "scored");
    if let Some(m) = scored.and_then(|s| s["measures"].as_object()) {
        out.measures = m.iter().filter_map(|(k, v)| v.as_f64().map(|v| (k.clone(), v))).collect();
    }
    if let Some(w) = events.iter().rev().find(|e| e["event"] == "world_stats") {
        let f = |k: &str| w[k].as_f64().unwrap_or(0.0);
        out.world = Some([f("sim_time_s"), f("physics_wall_s"), f("frames"), f("render_s")]);
    }
    let run_ok = finished.is_some_and(|f| f["outcome"] == "succeeded");
    out.success = run_ok && scored.is_some_and(|s| s["success"] == true);
    if !out.success {
        out.failure = Some(if !run_ok {
            finished.and_then(|f| f["reason"].as_str()).unwrap_or("the run did not finish").to_owned()
        } else {
            format!("goal: {}", scored.and_then(|s| s["failure"].as_str()).unwrap_or("not scored"))
        });
    }
    out
}

/// Per category: (seeds whose repetitions all agree, seeds repeated, the first difference
/// of each seed that disagrees).
fn agreement(runs: &[RunOutcome]) -> BTreeMap<&str, (usize, usize, Vec<String>)> {
    let mut out: BTreeMap<&str, (usize, usize, Vec<String>)> = BTreeMap::new();
    for first in runs.iter().filter(|r| r.repetition == 1) {
        let others: Vec<&RunOutcome> =
            runs.iter().filter(|r| r.repetition > 1 && r.category == first.category && r.seed == first.seed).collect();
        if others.is_empty() {
            continue;
        }
        let entry = out.entry(first.category.as_str()).or_default();
        entry.1 += 1;
        let diff = others.iter().find_map(|o| {
            if first.timeless.is_empty() || o.timeless.is_empty() {
                return Some(format!("repetition {}: no record to compare", o.repetition));
            }
            record::first_difference(&first.timeless, &o.timeless).map(|d| format!("repetition {}: {d}", o.repetition))
        });
        match diff {
            None => entry.0 += 1,
            Some(d) => entry.2.push(format!("seed {}: {d}", first.seed)),
        }
    }
    out
}

fn summarize(args: &TaskBenchArgs, all_runs: &[RunOutcome]) -> Value {
    let agree = agreement(all_runs);
    let runs: Vec<RunOutcome> = all_runs.iter().filter(|r| r.repetition == 1).cloned().collect();
    let runs = runs.as_slice();
    let mut categories = serde_json::Map::new();
    let mut by_cat: BTreeMap<&str, Vec<&RunOutcome>> = BTreeMap::new();
    for r in runs {
        by_cat.entry(r.category.as_str()).or_default().push(r);
    }
    for (c, rs) in &by_cat {
        let n = rs.len().max(1) as f64;
        let mut failures: BTreeMap<String, usize> = BTreeMap::new();
        for r in rs.iter().filter(|r| !r.success) {
            *failures.entry(failure_class(r.failure.as_deref().unwrap_or("other"))).or_default() += 1;
        }
        let mut recovered: BTreeMap<&str, usize> = BTreeMap::new();
        for (k, n) in rs.iter().flat_map(|r| &r.recoveries) {
            *recovered.entry(k.as_str()).or_default() += n;
        }
        let mut means = serde_json::Map::new();
        for key in ["coverage", "iou", "particle_distance", "layers_median", "area_change", "lifted", "moved"] {
            let v: Vec<f64> = rs.iter().filter_map(|r| r.measures.get(key).copied()).collect();
            if !v.is_empty() {
                means.insert(key.into(), json!(round3(v.iter().sum::<f64>() / v.len() as f64)));
            }
        }
        categories.insert(
            (*c).to_owned(),
            json!({
                "runs": rs.len(),
                "succeeded": rs.iter().filter(|r| r.success).count(),
                "success_rate": round3(rs.iter().filter(|r| r.success).count() as f64 / n),
                "mean_steps": round3(rs.iter().map(|r| r.steps as f64).sum::<f64>() / n),
                "mean_seconds": round3(rs.iter().map(|r| r.seconds).sum::<f64>() / n),
                "mean_robot_time_s": mean_robot_time(rs),
                "failures": failures,
                "recoveries": recovered,
                "measures": means,
                "repeat_agreement": agree.get(c).map(|(same, n, diffs)| json!({"agree": same, "seeds": n, "differences": diffs})),
                "seeds": rs.iter().map(|r| json!({"seed": r.seed, "success": r.success, "failure": r.failure})).collect::<Vec<_>>(),
            }),
        );
    }
    let total = runs.len().max(1) as f64;
    // The world's speed over every run: simulated over wall time in physics, render per frame.
    let sum = |i: usize| runs.iter().filter_map(|r| r.world.map(|w| w[i])).sum::<f64>();
    let world = json!({
        "sim_s": round3(sum(0)),
        "physics_wall_s": round3(sum(1)),
        "real_time_factor": round3(sum(0) / sum(1).max(1e-9)),
        "frames": sum(2),
        "render_ms_per_frame": round3(1e3 * sum(3) / sum(2).max(1.0)),
        "mean_run_s": round3(runs.iter().map(|r| r.seconds).sum::<f64>() / total),
    });
    json!({
        "plugin": args.plugin,
        "weights": args.weights,
        "seeds": args.seeds,
        "first_seed": args.first_seed,
        "repeat": args.repeat,
        "runs": runs.len(),
        "success_rate": round3(runs.iter().filter(|r| r.success).count() as f64 / total),
        "world": world,
        "categories": categories,
    })
}

/// `kind (n), ...` of a map of counts.
fn counts(v: &Value) -> String {
    v.as_object()
        .map(|f| f.iter().map(|(k, n)| format!("{k} ({n})")).collect::<Vec<_>>().join(", "))
        .unwrap_or_default()
}

/// Mean robot time of the runs that give one.
fn mean_robot_time(runs: &[&RunOutcome]) -> Option<f64> {
    let t: Vec<f64> = runs.iter().filter_map(|r| r.robot_time_s).collect();
    (!t.is_empty()).then(|| round3(t.iter().sum::<f64>() / t.len() as f64))
}

fn round3(v: f64) -> f64 {
    (v * 1000.0).round() / 1000.0
}

fn html(summary: &Value) -> String {
    use std::fmt::Write;
    let esc = |s: &str| html_escape::encode_text(s).into_owned();
    let mut rows = String::new();
    let cols = ["coverage", "iou", "particle_distance", "layers_median", "area_change", "lifted", "moved"];
    if let Some(cats) = summary["categories"].as_object() {
        for (c, v) in cats {
            let failures = counts(&v["failures"]);
            let _ = write!(
                rows,
                "<tr><td>{}</td><td>{}/{}</td><td>{:.0} %</td><td>{}</td>",
                esc(c),
                v["succeeded"],
                v["runs"],
                v["success_rate"].as_f64().unwrap_or(0.0) * 100.0,
                v["mean_steps"]
            );
            for k in cols {
                let _ = write!(
                    rows,
                    "<td>{}</td>",
                    v["measures"][k].as_f64().map(|x| format!("{x:.3}")).unwrap_or("-".into())
                );
            }
            let recoveries = counts(&v["recoveries"]);
            let _ = write!(rows, "<td>{}</td><td>{}</td></tr>", esc(&failures), esc(&recoveries));
        }
    }
    format!(
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>agdo task benchmark</title>\
         <style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:.2em .6em}}</style>\
         </head><body><h1>Task benchmark: plugin {}</h1><p>{} runs, success rate {:.0} %</p>\
         <table><tr><th>category</th><th>succeeded</th><th>rate</th><th>mean steps</th>{}<th>failures</th><th>recoveries</th></tr>{rows}</table></body></html>\n",
        esc(summary["plugin"].as_str().unwrap_or("")),
        summary["runs"],
        summary["success_rate"].as_f64().unwrap_or(0.0) * 100.0,
        cols.iter().map(|c| format!("<th>{c}</th>")).collect::<String>(),
    )
}

/// One run of the benchmark: (category, seed, repetition).
type Job = (String, u64, u32);

/// The runs, `--jobs` at once, each an `agdo organize` process on this machine.
fn run_local(args: &TaskBenchArgs, jobs: Vec<Job>, bar: &indicatif::ProgressBar) -> Result<Vec<RunOutcome>> {
    let exe = std::env::current_exe().context("finding the agdo binary")?;
    let queue = std::sync::Mutex::new(jobs.into_iter());
    let results = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|scope| {
        for _ in 0..args.jobs {
            scope.spawn(|| {
                while let Some((category, seed, repetition)) = queue.lock().ok().and_then(|mut q| q.next()) {
                    let dir = args.out.join(run_folder(&category, seed, repetition));
                    if let Some(folder) = dir.parent() {
                        let _ = std::fs::create_dir_all(folder);
                    }
                    let _ = std::fs::remove_dir_all(&dir);
                    let started = std::time::Instant::now();
                    let mut cmd = std::process::Command::new(&exe);
                    cmd.args(organize_args(&category, seed, &args.plugin, args.weights.as_deref()))
                        .arg("--out")
                        .arg(&dir)
                        .stdin(std::process::Stdio::null());
                    let log = std::fs::File::create(dir.with_file_name(format!("{category}-{seed}.log")));
                    let status = match log {
                        Ok(f) => {
                            let err =
                                f.try_clone().map(std::process::Stdio::from).unwrap_or(std::process::Stdio::null());
                            cmd.stdout(f).stderr(err).status()
                        }
                        Err(e) => Err(e),
                    };
                    let mut outcome = read_run(&dir, &category, seed, started.elapsed().as_secs_f64());
                    outcome.repetition = repetition;
                    if let Err(e) = status {
                        outcome.failure = Some(format!("could not run agdo organize: {e}"));
                    }
                    bar.set_message(format!(
                        "{category} seed {seed}: {}",
                        if outcome.success { "goal reached" } else { "missed" }
                    ));
                    bar.inc(1);
                    if let Ok(mut r) = results.lock() {
                        r.push(outcome);
                    }
                }
            });
        }
    });
    Ok(results.into_inner().unwrap_or_default())
}

pub fn run(args: TaskBenchArgs) -> Result<ExitCode> {
    let categories = super::categories(&args.categories)?;
    if args.seeds == 0 || args.jobs == 0 || args.repeat == 0 || args.first_seed == 0 {
        bail!("--seeds, --first-seed, --jobs and --repeat must be at least 1");
    }
    if !(args.gpus_per_run.is_finite() && args.gpus_per_run >= 0.0) {
        bail!("--gpus-per-run must be 0 or more");
    }
    let (first, end) = (args.first_seed, args.first_seed.saturating_add(args.seeds));
    let runs_dir = args.out.join("runs");
    std::fs::create_dir_all(&runs_dir).with_context(|| format!("creating {}", runs_dir.display()))?;
    let jobs: Vec<Job> = (1..=args.repeat)
        .flat_map(|k| categories.iter().flat_map(move |c| (first..end).map(move |s| (c.clone(), s, k))))
        .collect();
    let bar = indicatif::ProgressBar::new(jobs.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} runs, {msg} [{elapsed}, about {eta} left]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let result = match &args.ray {
        Some(address) => ray::run(&args, address, jobs, &bar).map(|(runs, ray)| (runs, Some(ray))),
        None => run_local(&args, jobs, &bar).map(|runs| (runs, None)),
    };
    bar.finish_and_clear();
    let (mut runs, ray) = result?;
    runs.sort_by(|a, b| (a.category.as_str(), a.seed, a.repetition).cmp(&(b.category.as_str(), b.seed, b.repetition)));
    let mut summary = summarize(&args, &runs);
    if let (Some(ray), Some(obj)) = (&ray, summary.as_object_mut()) {
        obj.insert("ray".into(), ray.clone());
    }
    let json_path = args.out.join("summary.json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&summary)? + "\n")
        .with_context(|| format!("writing {}", json_path.display()))?;
    let html_path = args.out.join("summary.html");
    std::fs::write(&html_path, html(&summary)).with_context(|| format!("writing {}", html_path.display()))?;
    let grid_path = args.out.join("grid.jpg");
    if let Some(grid) = grid(&args.out, &runs) {
        grid.save(&grid_path).with_context(|| format!("writing {}", grid_path.display()))?;
    }
    println!(
        "{:<18} {:>5} {:>9} {:>7} {:>6} {:>8} {:>7}  failures",
        "category", "runs", "succeeded", "steps", "cov", "robot s", "agree"
    );
    if let Some(cats) = summary["categories"].as_object() {
        for (c, v) in cats {
            let agree = &v["repeat_agreement"];
            println!(
                "{:<18} {:>5} {:>9} {:>7} {:>6} {:>8} {:>7}  {}",
                c,
                v["runs"],
                v["succeeded"],
                v["mean_steps"],
                v["measures"]["coverage"].as_f64().map(|x| format!("{x:.2}")).unwrap_or("-".into()),
                v["mean_robot_time_s"].as_f64().map(|x| format!("{x:.1}")).unwrap_or("-".into()),
                if agree.is_null() { "-".to_owned() } else { format!("{}/{}", agree["agree"], agree["seeds"]) },
                counts(&v["failures"]),
            );
            let recovered = counts(&v["recoveries"]);
            if !recovered.is_empty() {
                println!("{:<18} recovered: {recovered}", "");
            }
        }
    }
    println!(
        "success rate {:.0} % over {} runs",
        summary["success_rate"].as_f64().unwrap_or(0.0) * 100.0,
        summary["runs"]
    );
    if let Some(ray) = &ray {
        println!("{}", ray::report_line(ray));
    }
    if args.repeat > 1 {
        let (same, n) = agreement(&runs).values().fold((0, 0), |(a, b), (s, k, _)| (a + s, b + k));
        println!("repeated {} times: {same} of {n} seeds gave the same record every time (timings aside)", args.repeat);
    }
    let w = &summary["world"];
    println!(
        "world: {:.0} s simulated in {:.0} s of physics ({:.2}x real time), {} frames at {:.0} ms each; {:.0} s a run",
        w["sim_s"].as_f64().unwrap_or(0.0),
        w["physics_wall_s"].as_f64().unwrap_or(0.0),
        w["real_time_factor"].as_f64().unwrap_or(0.0),
        w["frames"],
        w["render_ms_per_frame"].as_f64().unwrap_or(0.0),
        w["mean_run_s"].as_f64().unwrap_or(0.0)
    );
    println!("summary: {} and {}", json_path.display(), html_path.display());
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failures_are_classed_by_their_cause() {
        assert_eq!(failure_class("step `pick`: infeasible: grasp missed: left arm closed at 0.0000 m"), "grasp missed");
        assert_eq!(failure_class("plan a: step `x`: confidence 0.2 below 0.3"), "low grounding confidence");
        assert_eq!(failure_class("goal: coverage 0.500 above the maximum 0.400"), "goal: coverage");
        let again =
            "misfold: after plan `a` the object covers 0.9 of its footprint at the start, above 0.4, after 1 undone";
        assert_eq!(failure_class(again), "misfold");
        assert_eq!(failure_class("misfold: after plan `a` ...; laying it flat: grasp missed"), "misfold");
        assert_eq!(failure_class("ray task failed: NodeDiedError: the node was lost"), "ray task failed");
    }

    #[test]
    fn every_run_gets_the_same_organize_arguments_and_folder() {
        let args = organize_args("tie", 3, "heuristic", Some(Path::new("w.safetensors")));
        let expected = [
            "organize",
            "--world",
            "--randomise",
            "--category",
            "tie",
            "--plugin",
            "heuristic",
            "--seed",
            "3",
            "--state-timeout-ms",
            "2000",
            "--weights",
            "w.safetensors",
        ];
        assert_eq!(args, expected.map(std::ffi::OsString::from));
        assert_eq!(run_folder("tie", 3, 1), Path::new("runs/tie-3"));
        assert_eq!(run_folder("tie", 3, 2), Path::new("repeat-2/tie-3"));
    }

    #[test]
    fn recoveries_are_counted_by_kind_from_the_record() {
        let events: Vec<Value> = [
            json!({"event": "plan_started", "plan": "a"}),
            json!({"event": "misfold_undone", "plan": "a", "reason": "misfold: x"}),
            json!({"event": "plan_started", "plan": "a", "after": "misfold_undone"}),
            json!({"event": "misfold_undone", "plan": "a", "reason": "misfold: x", "failed": "no object"}),
            json!({"event": "step_executed", "outcome": "infeasible", "decision": "retry", "reason": "grasp missed: x"}),
            json!({"event": "step_executed", "outcome": "reground", "reason": "recovery: dragged it 0.06 m"}),
            json!({"event": "step_executed", "outcome": "reground", "reason": "operator asked to re-ground"}),
            json!({"event": "step_executed", "outcome": "infeasible", "decision": "abandon_plan", "reason": "Infeasible"}),
            json!({"event": "plan_abandoned", "plan": "a"}),
            json!({"event": "plan_started", "plan": "b"}),
            json!({"event": "step", "step": "pick", "decision": "proceed"}),
            json!({"event": "step", "step": "place", "decision": "proceed", "before_grasp": {"frame": 4, "confidence": 0.1}}),
            json!({"event": "plan_abandoned", "plan": "b"}),
        ]
        .into();
        let r = recoveries(&events);
        assert_eq!(r.get("grasp retried"), Some(&1));
        assert_eq!(r.get("dragged within reach"), Some(&1));
        assert_eq!(r.get("plan taken over"), Some(&1), "the last abandoned plan hands over to none: {r:?}");
        assert_eq!(r.get("placed from the view before its grasp"), Some(&1));
        assert_eq!(r.get("misfold undone"), Some(&1), "an undo that failed lays nothing flat: {r:?}");
        assert_eq!(r.len(), 5, "{r:?}");
    }
}
