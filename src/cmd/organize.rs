//! `agdo organize`: the operator's job end to end. Pick a category (asked on a terminal),
//! load its strategy, ground each step on the newest frame, plan the grasps, send the arm
//! commands (simulated arms in process, or real drivers over Zenoh), and write the run
//! directory: record, heatmaps, overlays, frames and an HTML report.

use super::strategies::{SourceArgs, load_category};
use crate::organize::executor::{Confirmation, OrganizeExecutor};
use crate::organize::frames::{CameraFrames, DirFrames, RecordedFrames};
use crate::organize::link::RobotLink;
use crate::organize::report;
use agdo_core::geometry::Calibration;
use agdo_core::grasp::GraspParams;
use agdo_core::planner::{FrameSource, Planner, RunOutcome, RunSummary};
use agdo_core::record::RunRecorder;
use agdo_core::{GroundingPlugin, PluginConfig, Precision};
use agdo_robots::SafetyEnvelope;
use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use serde_json::json;
use std::io::{BufRead, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum RobotKind {
    /// Two simulated FR3s in this process, over a loopback Zenoh session.
    Sim,
    /// Real drivers (or `agdo sim-arms`) reached with the `--zenoh` settings.
    Zenoh,
}

#[derive(Args, Clone, Debug)]
pub struct OrganizeArgs {
    /// Object category; asked on a terminal when absent.
    #[arg(long)]
    pub category: Option<String>,
    /// Grounding plugin (`heuristic`, `os-agdo`, `ooal`, `remote`, `scripted`).
    #[arg(long, default_value = "heuristic")]
    pub plugin: String,
    /// Weights of a learned plugin; without them the heuristic plugin stands in.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Script of the scripted plugin.
    #[arg(long)]
    pub script: Option<PathBuf>,
    #[arg(long, default_value = "fp32")]
    pub precision: Precision,
    /// Plugin-specific setting `key=value` (e.g. `key=agdo/ground` and `connect=tcp/host:7447`
    /// for the `remote` plugin); repeatable.
    #[arg(long = "plugin-option", value_name = "KEY=VALUE", value_parser = parse_option)]
    pub plugin_options: Vec<(String, String)>,
    /// Frame directory (rgb.png, depth.png, intrinsics.json), re-read at every step.
    #[arg(long, conflicts_with = "camera", required_unless_present = "camera")]
    pub frame: Option<PathBuf>,
    /// Zenoh key of the camera node's RGB-D frames.
    #[arg(long)]
    pub camera: Option<String>,
    /// Calibration file (intrinsics, T_world_camera, T_world_base per arm).
    #[arg(long)]
    pub calibration: PathBuf,
    #[arg(long, value_enum, default_value = "sim")]
    pub robot: RobotKind,
    /// Zenoh settings file (endpoints, mode, TLS, access control) for `--robot zenoh` and `--camera`.
    #[arg(long)]
    pub zenoh: Option<PathBuf>,
    /// Pause before each step's motion: approve, re-ground, skip or abort.
    #[arg(long)]
    pub confirm: bool,
    /// Plan everything, send nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Run directory (default: runs/<category>-<unix time>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Speed of the simulated arms relative to real time.
    #[arg(long, default_value_t = 8.0)]
    pub sim_speedup: f64,
    #[command(flatten)]
    pub source: SourceArgs,
}

/// Parse `key=value`.
pub fn parse_option(s: &str) -> Result<(String, String), String> {
    s.split_once('=')
        .map(|(k, v)| (k.trim().to_owned(), v.trim().to_owned()))
        .filter(|(k, _)| !k.is_empty())
        .ok_or_else(|| format!("expected KEY=VALUE, got `{s}`"))
}

/// Ask for a category on the terminal, or refuse with the list when there is none.
fn choose_category(known: &[String]) -> Result<String> {
    if !std::io::stdin().is_terminal() {
        bail!("no --category given and no terminal to ask on; choose one of: {}", known.join(", "));
    }
    println!("Object categories:");
    for (i, c) in known.iter().enumerate() {
        println!("  {:>2}. {c}", i + 1);
    }
    print!("Which one (number or name)? ");
    std::io::stdout().flush()?;
    let mut line = String::new();
    std::io::stdin().lock().read_line(&mut line)?;
    let answer = line.trim();
    if let Ok(n) = answer.parse::<usize>()
        && (1..=known.len()).contains(&n)
    {
        return Ok(known[n - 1].clone());
    }
    Ok(answer.to_owned())
}

fn ask_confirmation(step: &str, overlay: &Path, summary: &str) -> Confirmation {
    println!("\n{summary}\n  overlay: {}", overlay.display());
    loop {
        print!("step {step}: [a]pprove, [r]e-ground, [s]kip, a[b]ort? ");
        let _ = std::io::stdout().flush();
        let mut line = String::new();
        if std::io::stdin().lock().read_line(&mut line).unwrap_or(0) == 0 {
            return Confirmation::Abort;
        }
        match line.trim() {
            "a" | "approve" => return Confirmation::Approve,
            "r" | "re-ground" | "reground" => return Confirmation::Reground,
            "s" | "skip" => return Confirmation::Skip,
            "b" | "abort" => return Confirmation::Abort,
            _ => println!("please answer a, r, s or b"),
        }
    }
}

/// Build the grounding plugin, standing in the heuristic one for a learned plugin whose
/// weights are absent; the second value says why it stood in.
pub fn make_plugin(
    name: &str,
    weights: Option<&Path>,
    script: Option<&Path>,
    precision: Precision,
    category: &str,
    options: &[(String, String)],
) -> Result<(Box<dyn GroundingPlugin>, Option<String>)> {
    let registry = crate::plugins::registry();
    let learned = matches!(name, "os-agdo" | "ooal");
    let missing = match weights {
        None => Some("no --weights given".to_owned()),
        Some(w) if !w.exists() => Some(format!("weights {} not found", w.display())),
        Some(_) => None,
    };
    let (name, fallback) = match (learned, missing) {
        (true, Some(why)) => {
            let note = format!("plugin `{name}`: {why}; using the heuristic plugin instead");
            tracing::warn!("{note}");
            eprintln!("warning: {note}");
            ("heuristic", Some(note))
        }
        _ => (name, None),
    };
    let cfg = PluginConfig {
        weights: weights.map(Path::to_path_buf),
        script: script.map(Path::to_path_buf),
        precision,
        category: Some(category.to_owned()),
        options: options.iter().cloned().collect(),
        ..Default::default()
    };
    let plugin = registry.create(name, &cfg).with_context(|| format!("creating plugin `{name}`"))?;
    Ok((plugin, fallback))
}

fn file_ref(path: &Path) -> serde_json::Value {
    use sha2::Digest;
    let hash = std::fs::read(path).map(|b| format!("sha256:{:x}", sha2::Sha256::digest(&b))).ok();
    json!({"file": path.display().to_string(), "sha256": hash})
}

/// The safety envelope and grasp parameters of a cell: the table floor of the envelope sits
/// just below the lowest grasp the planner may choose, in each arm's base frame.
pub fn cell_limits(calibration: &Calibration) -> (SafetyEnvelope, GraspParams) {
    // Regions of 10 heatmap pixels (at most 3 cm): a grasp or a placement may sit that far
    // from the peak, room the refinement uses to keep the grippers apart and in reach.
    // Two Franka Hands turned across the cloth fit 0.12 m apart.
    let params =
        GraspParams { table_clearance: 0.004, region_radius_px: 10.0, min_separation: 0.12, ..GraspParams::default() };
    let base_z = calibration
        .world_from_base
        .left
        .translation
        .vector
        .z
        .max(calibration.world_from_base.right.translation.vector.z);
    let envelope = SafetyEnvelope { table_floor_z: params.table_z - base_z + 0.003, ..SafetyEnvelope::default() };
    (envelope, params)
}

/// Fault injection for the hardening tests: with `AGDO_FAULT_PANIC_AFTER_MS=N`, a thread
/// panics N ms into the run, so the tests can check that a panic stops the arms first.
fn inject_panic_fault() {
    let Some(ms) = std::env::var("AGDO_FAULT_PANIC_AFTER_MS").ok().and_then(|v| v.parse::<u64>().ok()) else {
        return;
    };
    tracing::warn!(ms, "a panic is injected (AGDO_FAULT_PANIC_AFTER_MS)");
    std::thread::spawn(move || {
        std::thread::sleep(std::time::Duration::from_millis(ms));
        panic!("injected fault (AGDO_FAULT_PANIC_AFTER_MS={ms})");
    });
}

/// What a finished organize run left.
pub struct RunResult {
    pub summary: RunSummary,
    pub run_dir: PathBuf,
    pub report: PathBuf,
    pub commands_sent: u64,
    pub commands_planned: u64,
}

/// Run `agdo organize` with parsed arguments; the category must already be chosen. With
/// `recorded`, frames come from that run directory instead (`agdo replay`).
pub fn organize(args: &OrganizeArgs, category: &str, recorded: Option<&Path>) -> Result<RunResult> {
    let source = args.source.source();
    let strategy = load_category(&source, category)?;
    let calibration = Calibration::load(&args.calibration)?;
    let run_dir = args.out.clone().unwrap_or_else(|| {
        let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        PathBuf::from(format!("runs/{category}-{t}"))
    });
    crate::stop::set_run_dir(&run_dir);
    let mut frames: Box<dyn FrameSource> = match (&args.frame, &args.camera) {
        _ if recorded.is_some() => Box::new(
            RecordedFrames::open(recorded.unwrap_or(Path::new(".")), Some(run_dir.clone()))
                .context("reading the recorded frames")?,
        ),
        (Some(dir), _) => Box::new(DirFrames::open(dir.clone(), Some(run_dir.clone()))?),
        (None, Some(key)) => Box::new(CameraFrames::open(key, args.zenoh.as_deref(), Some(run_dir.clone()))?),
        (None, None) => bail!("give --frame DIR or --camera KEY"),
    };
    if args.confirm && !std::io::stdin().is_terminal() {
        bail!("--confirm needs a terminal to ask on");
    }
    let (plugin, fallback) = make_plugin(
        &args.plugin,
        args.weights.as_deref(),
        args.script.as_deref(),
        args.precision,
        category,
        &args.plugin_options,
    )?;
    strategy.check_vocabulary(plugin.name(), plugin.vocabulary())?;
    std::fs::create_dir_all(run_dir.join("heatmaps")).with_context(|| format!("creating {}", run_dir.display()))?;
    std::fs::copy(&args.calibration, run_dir.join("calibration.yaml")).context("copying the calibration")?;
    let (mut envelope, mut params) = cell_limits(&calibration);
    let settings = match (args.robot, &args.zenoh) {
        (RobotKind::Zenoh, Some(path)) => Some(agdo_robots::Settings::load(path)?),
        (RobotKind::Zenoh, None) => bail!("--robot zenoh needs --zenoh SETTINGS"),
        _ => None,
    };
    if let Some(s) = &settings {
        // The drivers enforce the envelope of the settings file: plan within it.
        envelope = s.safety.clone();
        let base_z = calibration.world_from_base.left.translation.vector.z;
        params.table_clearance = params.table_clearance.max(envelope.table_floor_z + base_z - params.table_z + 0.001);
    }
    let link = if args.dry_run {
        None
    } else {
        Some(match args.robot {
            RobotKind::Sim => RobotLink::simulated("sim", envelope.clone(), args.sim_speedup)?,
            RobotKind::Zenoh => RobotLink::zenoh(settings.as_ref().context("zenoh settings")?, envelope.clone())?,
        })
    };
    let mut record = RunRecorder::to_file(&run_dir.join("record.jsonl"))?;
    record.emit(
        "run_config",
        json!({"category": category, "plugin": plugin.name(), "requested_plugin": args.plugin,
               "fallback": fallback, "weights": args.weights.as_ref().map(|w| file_ref(w)),
               "script": args.script.as_ref().map(|w| file_ref(w)), "plugin_options": args.plugin_options, "frame": args.frame, "camera": args.camera,
               "calibration": file_ref(&args.calibration), "dry_run": args.dry_run,
               "robot": format!("{:?}", args.robot).to_lowercase(), "grasp_params": params}),
    )?;
    let tag = run_dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("run")
        .replace(|c: char| !c.is_ascii_alphanumeric() && c != '-', "_");
    let mut executor = OrganizeExecutor::new(
        &calibration,
        file_ref(&args.calibration),
        params,
        envelope,
        link.as_ref(),
        run_dir.clone(),
        tag,
    );
    if args.confirm {
        executor.confirm = Some(Box::new(ask_confirmation));
    }
    let mut planner = Planner::new(plugin.as_ref());
    planner.heatmap_dir = Some(run_dir.join("heatmaps"));
    inject_panic_fault();
    let summary = match planner.run(&strategy, frames.as_mut(), &mut executor, &mut record) {
        Ok(summary) => summary,
        Err(e) => {
            // The record or a heatmap could not be written (a full disk, say): the run cannot
            // go on unrecorded, so both arms stop before the error is reported.
            let stopped = match &link {
                Some(link) => {
                    tracing::error!(error = %e, "run aborted; stopping both arms");
                    link.stop_all();
                    "; both arms stopped"
                }
                None => "",
            };
            bail!("run {} aborted{stopped}: {e}", run_dir.display());
        }
    };
    let commands_planned = executor.commands_planned;
    drop(executor);
    let commands_sent = link.as_ref().map(RobotLink::commands_sent).unwrap_or(0);
    if let Some(link) = link {
        link.close();
    }
    let report = report::write(&run_dir, record.events()).context("writing the report")?;
    Ok(RunResult { summary, run_dir, report, commands_sent, commands_planned })
}

/// The summary table of an organize run.
pub fn print_summary(r: &RunResult) {
    let s = &r.summary;
    println!("\n{} with plugin {}", s.category, s.plugin);
    println!(
        "{:<20} {:<16} {:<11} {:<34} {:<10} {:>8}",
        "step", "prompt", "arms", "grasp points (world, m)", "outcome", "ms"
    );
    for step in &s.steps {
        let grasps = step.detail.get("grasps").and_then(|g| g.as_object());
        let arms = grasps.map(|g| g.keys().cloned().collect::<Vec<_>>().join("+")).unwrap_or_else(|| step.arms.clone());
        let points = grasps
            .map(|g| {
                g.values()
                    .filter_map(|v| v["point_world"].as_array())
                    .map(|p| {
                        let c: Vec<String> = p.iter().filter_map(|x| x.as_f64()).map(|x| format!("{x:.3}")).collect();
                        format!("({})", c.join(","))
                    })
                    .collect::<Vec<_>>()
                    .join(" ")
            })
            .unwrap_or_default();
        println!(
            "{:<20} {:<16} {:<11} {:<34} {:<10} {:>8.0}",
            step.step, step.prompt, arms, points, step.outcome, step.millis
        );
    }
    match (&s.outcome, &s.plan, &s.reason) {
        (RunOutcome::Succeeded, Some(p), _) => println!("outcome: succeeded with plan {p}"),
        (_, _, Some(reason)) => println!("outcome: failed: {reason}"),
        _ => println!("outcome: failed"),
    }
    println!("commands: {} planned, {} sent", r.commands_planned, r.commands_sent);
    println!("report: {}", r.report.display());
}

pub fn run(args: OrganizeArgs) -> Result<ExitCode> {
    // An unknown category is refused before anything else is read.
    let known = args.source.source().categories()?;
    let category = match &args.category {
        Some(c) => c.clone(),
        None => choose_category(&known)?,
    };
    if !known.contains(&category) {
        bail!("unknown category `{category}`; known categories: {}", known.join(", "));
    }
    let result = organize(&args, &category, None)?;
    print_summary(&result);
    Ok(if result.summary.outcome == RunOutcome::Succeeded { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}
