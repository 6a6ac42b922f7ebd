//! `agdo bench goals`: whether the goals of the strategies mean something in the simulated
//! cell. For every category and seed it lays out the randomised scene that `bench task` would
//! organize and scores every plan's goal on two end states that must fail it:
//! - `untouched`: the cloth as laid out and settled, nobody touching it;
//! - `trivial`: one hand descends onto the cloth's middle (a guarded descent), closes, lifts
//!   10 cm and lets go at the same place (`agdo_world.probe`).
//!
//! A goal that either of them passes measures nothing. It prints a table per category and plan
//! (the thresholds, and each end state's values of the measures they name) and writes
//! `goals.json`; with `--check` it exits 1 when any goal is passed or a trivial grasp caught
//! nothing (then the trivial motion would be the untouched start again).

use agdo_core::score::{self, Goal};
use agdo_core::strategy::StrategySource;
use agdo_core::world::{CellLayout, SceneOptions, WorldKeys, scene};
use anyhow::{Context, Result, bail};
use clap::Args;
use serde_json::{Value, json};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Args, Debug)]
pub struct GoalsBenchArgs {
    /// `all` or a comma-separated list of categories.
    #[arg(long, default_value = "all")]
    pub categories: String,
    /// Seeds per category (1 to N), randomised as `bench task` lays them out.
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// Probes at once, each its own world process.
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Folder for the scenes and `goals.json`.
    #[arg(long, default_value = "runs/bench-goals")]
    pub out: PathBuf,
    /// Exit 1 when an untouched or trivially handled object passes a goal.
    #[arg(long)]
    pub check: bool,
}

/// Lift of the trivial motion (m).
pub const TRIVIAL_LIFT_M: f64 = 0.10;

/// The trivial motion on a scene: grasp the cloth's middle, lift, let go there.
fn trivial_ops(built: &scene::WorldScene) -> Value {
    let v = &built.cloth.vertices;
    let n = v.len().max(1) as f64;
    let c = [v.iter().map(|p| p[0]).sum::<f64>() / n, v.iter().map(|p| p[1]).sum::<f64>() / n];
    // The vertex nearest the centroid: a point on the cloth even for a ring or a pair.
    let mid = v
        .iter()
        .min_by(|a, b| (a[0] - c[0]).hypot(a[1] - c[1]).total_cmp(&(b[0] - c[0]).hypot(b[1] - c[1])))
        .map_or(c, |p| [p[0], p[1]]);
    let z0 = built.table_z + 0.15;
    let arm = if mid[1] >= 0.0 { "left" } else { "right" };
    json!([
        {"op": "hand", "arm": arm, "pos": [mid[0], mid[1], z0], "yaw": built.object.yaw, "width": 0.08},
        {"op": "descend", "arm": arm, "xy": mid},
        {"op": "catch", "arm": arm},
        {"op": "move", "arm": arm, "to": [mid[0], mid[1], built.table_z + TRIVIAL_LIFT_M + 0.008], "speed": 0.1},
        {"op": "open", "arm": arm},
    ])
}

struct Job {
    category: String,
    seed: u64,
}

fn probe_one(job: &Job, out: &std::path::Path) -> Result<Value> {
    let layout = CellLayout::default();
    let built = scene::build(
        &job.category,
        &layout,
        WorldKeys::new("agdo", "goals"),
        SceneOptions { seed: job.seed, randomise: true, scale: None },
    )?;
    let dir = out.join(format!("{}-{}", job.category, job.seed));
    built.write_dir(&dir)?;
    let strategy = StrategySource::Embedded.load(&job.category)?;
    let python = agdo_robots::world::python();
    let untouched = agdo_robots::world::probe(&dir, &json!([]), &python)
        .with_context(|| format!("{} seed {}: the untouched probe", job.category, job.seed))?;
    let trivial = agdo_robots::world::probe(&dir, &trivial_ops(&built.scene), &python)
        .with_context(|| format!("{} seed {}: the trivial probe", job.category, job.seed))?;
    let caught = trivial.catches.first().and_then(|c| c["vertices"].as_u64()).unwrap_or(0);
    let t = built.scene.placed_template();
    let mut plans = Vec::new();
    for plan in &strategy.plans {
        let Some(goal) = plan.goal.as_ref() else { continue };
        let s_untouched = score::score(goal, &t, &untouched.start_vertices, &untouched.end_vertices)?;
        // The trivial motion is scored against its own settled start, as a run is.
        let s_trivial = score::score(goal, &t, &trivial.start_vertices, &trivial.end_vertices)?;
        plans.push(json!({
            "plan": plan.id,
            "thresholds": thresholds(goal),
            "untouched": {"passed": s_untouched.success, "measures": s_untouched.measures, "failure": s_untouched.failure},
            "trivial": {"passed": s_trivial.success, "measures": s_trivial.measures, "failure": s_trivial.failure},
        }));
    }
    Ok(json!({
        "category": job.category, "seed": job.seed, "trivial_caught_vertices": caught,
        "trivial_catch": trivial.catches.first(), "plans": plans,
    }))
}

/// The goal's thresholds as `measure >= x` / `measure <= x`, by measure.
fn thresholds(goal: &Goal) -> Vec<(String, String, f64)> {
    let mut out: Vec<(String, String, f64)> = goal
        .success
        .bounds()
        .into_iter()
        .map(|b| (b.measure.to_owned(), if b.is_max { "<=" } else { ">=" }.to_owned(), b.limit))
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

fn cell(result: &Value, thresholds: &[(String, String, f64)]) -> String {
    let m = &result["measures"];
    let values: Vec<String> = thresholds
        .iter()
        .map(|(name, _, _)| m[name].as_f64().map_or_else(|| format!("{name} ?"), |v| format!("{name} {v:.2}")))
        .collect();
    format!("{}{}", if result["passed"].as_bool() == Some(true) { "PASSES " } else { "" }, values.join(", "))
}

pub fn run(args: GoalsBenchArgs) -> Result<ExitCode> {
    let categories = super::categories(&args.categories)?;
    if args.seeds == 0 || args.jobs == 0 {
        bail!("--seeds and --jobs must be at least 1");
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let jobs: Vec<Job> =
        categories.iter().flat_map(|c| (1..=args.seeds).map(move |seed| Job { category: c.clone(), seed })).collect();
    let bar = indicatif::ProgressBar::new(jobs.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} scenes probed, {msg} [{elapsed}, about {eta} left]",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..args.jobs.min(jobs.len()) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(job) = jobs.get(i) else { break };
                    bar.set_message(format!("{} seed {}", job.category, job.seed));
                    let r = probe_one(job, &args.out);
                    bar.inc(1);
                    if let Ok(mut v) = results.lock() {
                        v.push((i, r));
                    }
                }
            });
        }
    });
    bar.finish_and_clear();
    let mut results = results.into_inner().map_err(|_| anyhow::anyhow!("a probe thread panicked"))?;
    results.sort_by_key(|(i, _)| *i);
    let mut rows = Vec::new();
    for (i, r) in results {
        let job = &jobs[i];
        rows.push(r.with_context(|| format!("{} seed {}", job.category, job.seed))?);
    }
    let mut failures = Vec::new();
    println!("{:<17} {:>4}  {:<16} {:<44} {:<44} trivial", "category", "seed", "plan", "thresholds", "untouched");
    for row in &rows {
        let (category, seed) = (row["category"].as_str().unwrap_or("?"), row["seed"].as_u64().unwrap_or(0));
        if row["trivial_caught_vertices"].as_u64() == Some(0) {
            failures.push(format!("{category} seed {seed}: the trivial grasp caught nothing"));
        }
        for p in row["plans"].as_array().into_iter().flatten() {
            let th: Vec<(String, String, f64)> = serde_json::from_value(p["thresholds"].clone()).unwrap_or_default();
            let shown: Vec<String> = th.iter().map(|(m, op, l)| format!("{m} {op} {l}")).collect();
            println!(
                "{category:<17} {seed:>4}  {:<16} {:<44} {:<44} {}",
                p["plan"].as_str().unwrap_or("?"),
                shown.join(", "),
                cell(&p["untouched"], &th),
                cell(&p["trivial"], &th)
            );
            for kind in ["untouched", "trivial"] {
                if p[kind]["passed"].as_bool() == Some(true) {
                    failures.push(format!("{category} seed {seed}: the {kind} object passes plan `{}`", p["plan"]));
                }
            }
        }
    }
    let path = args.out.join("goals.json");
    let doc = json!({"trivial_lift_m": TRIVIAL_LIFT_M, "scenes": rows, "passed_by_nothing_done": failures});
    std::fs::write(&path, serde_json::to_string_pretty(&doc)?)
        .with_context(|| format!("writing {}", path.display()))?;
    println!(
        "{} scenes, {} goals passed by an untouched or trivially handled object; wrote {}",
        rows.len(),
        failures.len(),
        path.display()
    );
    for f in &failures {
        println!("  {f}");
    }
    Ok(if args.check && !failures.is_empty() { ExitCode::from(1) } else { ExitCode::SUCCESS })
}
