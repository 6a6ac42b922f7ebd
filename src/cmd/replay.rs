//! `agdo replay RUN_DIR`: re-run a recorded run's frames through the planner, with the same
//! or another plugin, against simulated arms, and report where the decisions differ from the
//! recording (plan, step, decision, grasp pixels and points, command sequence, outcome).

use super::organize::{OrganizeArgs, RobotKind, organize, print_summary};
use super::strategies::SourceArgs;
use agdo_core::record;
use anyhow::{Context, Result, bail};
use clap::Args;
use serde_json::{Value, json};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Args, Clone, Debug)]
pub struct ReplayArgs {
    /// A run directory written by `agdo organize`.
    pub run_dir: PathBuf,
    /// Plugin to replay with (default: the recorded one).
    #[arg(long)]
    pub plugin: Option<String>,
    /// Weights of that plugin (default: the recorded ones).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Where the replay's own run directory goes (default: RUN_DIR/replay).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub source: SourceArgs,
}

fn round3(v: &Value) -> Value {
    match v {
        Value::Number(n) => n.as_f64().map(|f| json!((f * 1e3).round() / 1e3)).unwrap_or(v.clone()),
        Value::Array(a) => Value::Array(a.iter().map(round3).collect()),
        other => other.clone(),
    }
}

/// The decisions of a record, one line each, in order: what `agdo replay` compares.
pub fn decisions(events: &[Value]) -> Vec<String> {
    let mut out = Vec::new();
    for e in events {
        match e["event"].as_str().unwrap_or("") {
            "plan_started" | "plan_completed" => out.push(format!("{} {}", e["event"], e["plan"])),
            "plan_abandoned" => out.push(format!("plan_abandoned {} ({})", e["plan"], e["reason"])),
            "step" => out.push(format!(
                "step {} attempt {} frame {} -> {} (confidence {}, peak {})",
                e["step"],
                e["attempt"],
                e["frame"],
                e["decision"],
                round3(&e["confidence"]),
                e["heatmap"]["peak"]
            )),
            "step_executed" => {
                let d = &e["detail"];
                let grasps: Vec<String> = d["grasps"]
                    .as_object()
                    .map(|g| {
                        g.iter().map(|(arm, g)| format!("{arm}@{} {}", g["pixel"], round3(&g["point_world"]))).collect()
                    })
                    .unwrap_or_default();
                let commands: Vec<String> = d["commands"]
                    .as_array()
                    .map(|c| c.iter().map(|c| format!("{}:{}:{}", c["arm"], c["kind"], c["outcome"])).collect())
                    .unwrap_or_default();
                out.push(format!(
                    "executed {} -> {} [{}] [{}]",
                    e["step"],
                    e["outcome"],
                    grasps.join(", "),
                    commands.join(" ")
                ));
            }
            "run_finished" => out.push(format!("run_finished {} {}", e["outcome"], e["plan"])),
            _ => {}
        }
    }
    out
}

/// Differences between two decision lists, as readable lines.
pub fn differences(recorded: &[String], replayed: &[String]) -> Vec<String> {
    let mut out = Vec::new();
    for i in 0..recorded.len().max(replayed.len()) {
        match (recorded.get(i), replayed.get(i)) {
            (Some(a), Some(b)) if a == b => {}
            (Some(a), Some(b)) => out.push(format!("#{i}: recorded `{a}`\n      replayed `{b}`")),
            (Some(a), None) => out.push(format!("#{i}: recorded `{a}`, replay ended")),
            (None, Some(b)) => out.push(format!("#{i}: replay went on with `{b}`")),
            (None, None) => {}
        }
    }
    out
}

pub fn run(args: ReplayArgs) -> Result<ExitCode> {
    let record_path = args.run_dir.join("record.jsonl");
    let recorded = record::read_jsonl(&record_path)?;
    let config = recorded
        .iter()
        .find(|e| e["event"] == "run_config")
        .with_context(|| format!("{}: no run_config event; not a run of `agdo organize`", record_path.display()))?;
    let category = config["category"].as_str().context("run_config without a category")?.to_owned();
    let file_of = |v: &Value| v["file"].as_str().map(PathBuf::from);
    let plugin = args.plugin.clone().unwrap_or_else(|| config["plugin"].as_str().unwrap_or("heuristic").to_owned());
    let weights = args.weights.clone().or_else(|| file_of(&config["weights"]));
    let calibration = args.run_dir.join("calibration.yaml");
    if !calibration.exists() {
        bail!("{}: missing; the run directory is incomplete", calibration.display());
    }
    let out = args.out.clone().unwrap_or_else(|| args.run_dir.join("replay"));
    let organize_args = OrganizeArgs {
        category: Some(category.clone()),
        plugin,
        weights,
        script: file_of(&config["script"]),
        precision: agdo_core::Precision::Fp32,
        plugin_options: if args.plugin.is_some() {
            Vec::new()
        } else {
            serde_json::from_value(config["plugin_options"].clone()).unwrap_or_default()
        },
        frame: None,
        camera: None,
        world: false,
        seed: 0,
        randomise: false,
        scale: None,
        calibration: Some(calibration),
        grasp_min_width: 0.0006,
        settle_timeout: 60.0,
        state_timeout_ms: 300,
        robot: RobotKind::Sim,
        zenoh: None,
        confirm: false,
        dry_run: false,
        out: Some(out),
        sim_speedup: 8.0,
        ui: Default::default(),
        source: args.source.clone(),
    };
    let result = organize(&organize_args, &category, Some(&args.run_dir), None)?;
    print_summary(&result);
    let replayed = record::read_jsonl(&result.run_dir.join("record.jsonl"))?;
    let diff = differences(&decisions(&recorded), &decisions(&replayed));
    if diff.is_empty() {
        println!("replay: no differences from {} ({} decisions)", args.run_dir.display(), decisions(&recorded).len());
        Ok(ExitCode::SUCCESS)
    } else {
        println!("replay: {} differences from {}:", diff.len(), args.run_dir.display());
        for d in &diff {
            println!("  {d}");
        }
        Ok(ExitCode::FAILURE)
    }
}
