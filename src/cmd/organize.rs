//! `agdo organize`: the operator's job end to end. Pick a category (asked on a terminal),
//! load its strategy, ground each step on the newest frame, plan the grasps, send the arm
//! commands (simulated arms in process, or real drivers over Zenoh), and write the run
//! directory: record, heatmaps, overlays, frames and an HTML report.

use super::strategies::{SourceArgs, load_category};
use crate::console::Console;
use crate::console::state::RunInfo;
use crate::organize::cell::SimCell;
use crate::organize::executor::{Confirmation, OrganizeExecutor};
use crate::organize::frames::{CameraFrames, DirFrames, RecordedFrames};
use crate::organize::link::RobotLink;
use crate::organize::report;
use agdo_core::geometry::Calibration;
use agdo_core::grasp::GraspParams;
use agdo_core::planner::{FrameSource, Planner, RunOutcome, RunSummary};
use agdo_core::record::RunRecorder;
use agdo_core::{Arm, GroundingPlugin, PluginConfig, PrecisionChoice};
use agdo_robots::SafetyEnvelope;
use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use nalgebra::Point3;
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
    /// Numeric precision: auto (bf16 where the CPU has native bf16 matrix support, AMX or
    /// AVX512_BF16, else fp32), fp32 or bf16.
    #[arg(long, default_value = "auto")]
    pub precision: PrecisionChoice,
    /// Plugin-specific setting `key=value` (e.g. `key=agdo/ground` and `connect=tcp/host:7447`
    /// for the `remote` plugin); repeatable.
    #[arg(long = "plugin-option", value_name = "KEY=VALUE", value_parser = parse_option)]
    pub plugin_options: Vec<(String, String)>,
    /// Frame directory (rgb.png, depth.png, intrinsics.json), re-read at every step.
    #[arg(long, conflicts_with_all = ["camera", "world"], required_unless_present_any = ["camera", "world"])]
    pub frame: Option<PathBuf>,
    /// Zenoh key of the camera node's RGB-D frames.
    #[arg(long, conflicts_with = "world")]
    pub camera: Option<String>,
    /// Organize in the simulated cell: a MuJoCo world whose cloth the arms act on and whose
    /// camera the frames come from (the calibration is the cell's own).
    #[arg(long)]
    pub world: bool,
    /// Move as in the simulated cell without one (park the arms out of the camera's view,
    /// take a frame after each step): what `agdo replay` of a cell run does.
    #[arg(long, hide = true)]
    pub cell_motions: bool,
    /// Seed of the simulated scene (size, pose, look, wrinkles with `--randomise`).
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Draw the simulated object's size, pose and initial wrinkles from the seed (otherwise
    /// nominal size, square to the camera, flat; the look still follows the seed).
    #[arg(long)]
    pub randomise: bool,
    /// Scale of the simulated object (default: full size where it fits the arms' reach).
    #[arg(long)]
    pub scale: Option<f64>,
    /// Calibration file (intrinsics, T_world_camera, T_world_base per arm); the simulated cell
    /// writes its own.
    #[arg(long, required_unless_present = "world")]
    pub calibration: Option<PathBuf>,
    /// Narrowest gripper width that counts as holding cloth after a grasp (m).
    #[arg(long, default_value_t = 0.0006)]
    pub grasp_min_width: f64,
    /// How long to wait for a frame taken after the last motion with the scene at rest (s).
    #[arg(long, default_value_t = 60.0)]
    pub settle_timeout: f64,
    /// How long an arm's state stream may pause before its command counts as lost (ms).
    #[arg(long, default_value_t = 300)]
    pub state_timeout_ms: u64,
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
    /// Speed of the simulated arms relative to real time (on the wall clock only).
    #[arg(long, default_value_t = 8.0)]
    pub sim_speedup: f64,
    /// The simulated cell's clock with the in-process arms: `lockstep` (one simulated clock
    /// drives the arms and the world; a seed repeats its run whatever the load) or `wall` (the
    /// arms run on the wall clock at `--sim-speedup` and the world catches up at its own pace).
    #[arg(long, value_enum, default_value = "lockstep")]
    pub clock: CellClock,
    #[command(flatten)]
    pub source: SourceArgs,
    #[command(flatten)]
    pub ui: crate::console::UiArgs,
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

/// How the simulated cell keeps time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CellClock {
    Lockstep,
    Wall,
}

/// Ticks of the simulated cell's clock (the in-process arms' state rate, 100 Hz).
pub const LOCKSTEP_TICK_MS: u64 = 10;

/// Build the grounding plugin, standing in the heuristic one for a learned plugin whose
/// weights are absent; the second value says why it stood in.
pub fn make_plugin(
    name: &str,
    weights: Option<&Path>,
    script: Option<&Path>,
    precision: PrecisionChoice,
    category: &str,
    options: &[(String, String)],
) -> Result<(Box<dyn GroundingPlugin>, Option<String>)> {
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
    let plugin = crate::plugins::create(name, &cfg).with_context(|| format!("creating plugin `{name}`"))?;
    Ok((plugin, fallback))
}

/// What the console's header shows of an organize run.
fn run_info(args: &OrganizeArgs, category: &str, plugin: &str) -> RunInfo {
    let source = match (&args.frame, &args.camera) {
        (Some(dir), _) => format!("frame directory {}", dir.display()),
        (None, Some(key)) => format!("camera key {key}"),
        (None, None) => "recorded frames".to_owned(),
    };
    let robot = if args.dry_run { "dry run".to_owned() } else { format!("{:?}", args.robot).to_lowercase() };
    RunInfo {
        category: category.to_owned(),
        plugin: plugin.to_owned(),
        robot,
        source,
        confirm: args.confirm,
        dry_run: args.dry_run,
    }
}

fn file_ref(path: &Path) -> serde_json::Value {
    use sha2::Digest;
    let hash = std::fs::read(path).map(|b| format!("sha256:{:x}", sha2::Sha256::digest(&b))).ok();
    json!({"file": path.display().to_string(), "sha256": hash})
}

/// The safety envelope and grasp parameters of a cell: the table floor of the envelope sits
/// 1 cm below the table surface, in each arm's base frame, where a guarded descent to contact
/// may aim (the force guard stops it at the table).
pub fn cell_limits(calibration: &Calibration) -> (SafetyEnvelope, GraspParams) {
    // Regions of 16 heatmap pixels (at most 3 cm): a grasp or a placement may sit that far
    // from the peak, room the refinement uses to keep the grippers apart and in reach.
    // Two Franka Hands turned across the cloth fit 0.12 m apart.
    let mut params = GraspParams {
        table_z: calibration.cell.table_z,
        table_clearance: 0.004,
        region_radius_px: 16.0,
        min_separation: 0.12,
        ..GraspParams::default()
    };
    let base_z = calibration.highest_base_z();
    let envelope = SafetyEnvelope {
        table_floor_z: params.table_z - base_z - 0.011,
        workspace_min: [0.05, -0.75, params.table_z - base_z - 0.011],
        ..SafetyEnvelope::default()
    };
    // The assignment's workspace ends where the envelope lets the arms go forward (each base's
    // limit along its own x axis, in the world), so the solver keeps a grasp on a far edge
    // inside what the arms may do instead of picking a point the envelope then refuses.
    let forward = Arm::BOTH
        .iter()
        .map(|&a| (calibration.world_from_base.get(a) * Point3::new(envelope.workspace_max[0], 0.0, 0.0)).x)
        .fold(f64::INFINITY, f64::min);
    params.workspace.max[0] = params.workspace.max[0].min(forward);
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
    /// The score of the end state, for runs in the simulated cell.
    pub score: Option<agdo_core::score::Score>,
    /// Physics and rendering figures of the simulated cell.
    #[allow(dead_code)]
    pub world: Option<agdo_robots::world::WorldState>,
    /// Seconds from the first motion of a step to the last motion's end at the FR3's own
    /// speed (simulated time in the cell), where the clock gives it.
    pub robot_time_s: Option<f64>,
}

impl OrganizeArgs {
    /// What `agdo organize --world` takes when nothing else is given (the command line's own
    /// defaults), writing to `out`; callers set what differs.
    pub fn defaults(out: PathBuf) -> Result<Self> {
        #[derive(clap::Parser)]
        struct Line {
            #[command(flatten)]
            args: OrganizeArgs,
        }
        let mut args =
            <Line as clap::Parser>::try_parse_from(["organize", "--world"]).context("the organize defaults")?.args;
        args.out = Some(out);
        Ok(args)
    }
}

/// Run `agdo organize` with parsed arguments; the category must already be chosen. With
/// `recorded`, frames come from that run directory instead (`agdo replay`); with `console`,
/// the run is shown live there (and its confirm gate and stop button act on it).
pub fn organize(
    args: &OrganizeArgs,
    category: &str,
    recorded: Option<&Path>,
    console: Option<&Console>,
) -> Result<RunResult> {
    let source = args.source.source();
    let strategy = load_category(&source, category)?;
    let run_dir = args.out.clone().unwrap_or_else(|| {
        let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        PathBuf::from(format!("runs/{category}-{t}"))
    });
    if args.world && args.dry_run {
        bail!("--world needs arms to act on the cloth; a dry run plans on a still frame (use --frame)");
    }
    if args.world && recorded.is_some() {
        bail!("a replay runs on the recorded frames, not in the simulated cell");
    }
    std::fs::create_dir_all(run_dir.join("heatmaps")).with_context(|| format!("creating {}", run_dir.display()))?;
    // The simulated cell writes its scene and calibration before anything else.
    let scene = if args.world {
        let options = agdo_core::world::SceneOptions { seed: args.seed, randomise: args.randomise, scale: args.scale };
        // The world answers on the rig's keys: the in-process rig's, or the settings file's.
        let keys = match (&args.zenoh, args.robot) {
            (Some(path), RobotKind::Zenoh) => agdo_robots::Settings::load(path)?.keys()?,
            _ => agdo_robots::RigKeys::new("agdo", crate::organize::cell::RIG)?,
        };
        Some(SimCell::write_scene(category, options, &run_dir, keys.prefix(), keys.rig())?)
    } else {
        None
    };
    crate::stop::set_run_dir(&run_dir);
    let calibration_path = match (&scene, &args.calibration) {
        (Some((_, dir)), _) => dir.join(agdo_core::world::scene::CALIBRATION_FILE),
        (None, Some(p)) => p.clone(),
        (None, None) => bail!("give --calibration FILE (or --world for the simulated cell)"),
    };
    let calibration = Calibration::load(&calibration_path)?;
    if args.confirm && console.is_none() && !std::io::stdin().is_terminal() {
        bail!("--confirm needs a terminal (or --ui) to ask on");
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
    std::fs::copy(&calibration_path, run_dir.join("calibration.yaml")).context("copying the calibration")?;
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
    // The world listens on a port of its own when the arms are elsewhere (a driver rig).
    let world_port = match (&scene, args.robot) {
        (Some(_), RobotKind::Zenoh) => Some(agdo_robots::config::free_loopback_port()?),
        _ => None,
    };
    // In the simulated cell with the in-process arms, one simulated clock drives arms and world.
    let lockstep = scene.is_some() && args.robot == RobotKind::Sim && args.clock == CellClock::Lockstep;
    let mut link = if args.dry_run {
        None
    } else {
        Some(match args.robot {
            RobotKind::Sim => {
                let table_in_base = calibration.cell.table_z - calibration.world_from_base.left.translation.vector.z;
                let options = agdo_robots::SimOptions {
                    speedup: args.sim_speedup,
                    envelope: envelope.clone(),
                    surface_z: Some(table_in_base),
                    state_rate_hz: if scene.is_some() { 100.0 } else { 50.0 },
                    world_grasp: scene
                        .as_ref()
                        .map(|(b, _)| format!("{}/{}/world/grasp", b.scene.keys.prefix, b.scene.keys.rig)),
                    // A still scene has no cloth to catch: the fingers stop on 2 mm, a cloth's thickness.
                    default_object_width: scene.is_none().then_some(0.002),
                    clock: if lockstep {
                        agdo_robots::Clock::simulated(agdo_robots::clock::SIM_START_MS)
                    } else {
                        agdo_robots::Clock::Wall
                    },
                    ..Default::default()
                };
                RobotLink::simulated_with(crate::organize::cell::RIG, options)?
            }
            RobotKind::Zenoh => {
                let mut s = settings.clone().context("zenoh settings")?;
                if let Some(port) = world_port {
                    s.connect.push(format!("tcp/127.0.0.1:{port}"));
                }
                let options = agdo_robots::ClientOptions {
                    envelope: envelope.clone(),
                    state_stale_after: std::time::Duration::from_millis(args.state_timeout_ms.max(50)),
                    ..Default::default()
                };
                RobotLink::zenoh_with(&s, options)?
            }
        })
    };
    let mut cell = match (scene, &mut link) {
        (Some((built, dir)), Some(link)) => {
            let (connect, listen) = match (world_port, link.listen_port(), &settings) {
                (Some(port), _, Some(s)) => (s.connect.clone(), vec![format!("tcp/127.0.0.1:{port}")]),
                (_, Some(port), _) => (vec![format!("tcp/127.0.0.1:{port}")], Vec::new()),
                _ => bail!("the simulated cell needs the rig's endpoints"),
            };
            let start = lockstep.then(|| link.now_ms());
            let mut cell = SimCell::start(built, dir, connect, listen, args.seed, start)?;
            if lockstep {
                link.start_lockstep(cell.keys.clone(), LOCKSTEP_TICK_MS)?;
            }
            cell.show_progress(link, category);
            Some(cell)
        }
        _ => None,
    };
    let link = link;
    let mut frames: Box<dyn FrameSource> = match (&args.frame, &args.camera, &cell, &link) {
        _ if recorded.is_some() => Box::new(
            RecordedFrames::open(recorded.unwrap_or(Path::new(".")), Some(run_dir.clone()))
                .context("reading the recorded frames")?,
        ),
        (_, _, Some(cell), Some(link)) => {
            let session = link.session().context("the simulated rig has no session")?;
            let camera = CameraFrames::on_session(session, &cell.keys.camera, Some(run_dir.clone()))?;
            match link.lockstep() {
                Some(clock) => Box::new(crate::organize::frames::LockstepFrames::new(camera, clock.clone())),
                None => Box::new(camera),
            }
        }
        (Some(dir), _, _, _) => Box::new(DirFrames::open(dir.clone(), Some(run_dir.clone()))?),
        // Real drivers and a camera on the same settings: one session (a fixed zid names one
        // session, and a router refuses a second with the same id).
        (None, Some(key), _, Some(link)) if matches!(args.robot, RobotKind::Zenoh) => {
            let session = link.session().context("the rig link has no session")?;
            Box::new(CameraFrames::on_session(session, key, Some(run_dir.clone()))?)
        }
        (None, Some(key), _, _) => Box::new(CameraFrames::open(key, args.zenoh.as_deref(), Some(run_dir.clone()))?),
        _ => bail!("give --frame DIR, --camera KEY or --world"),
    };
    let mut record = RunRecorder::to_file(&run_dir.join("record.jsonl"))?;
    if let Some(c) = console {
        let info = run_info(args, category, plugin.name());
        c.attach(info, &strategy.plans, &run_dir, &mut record, link.as_ref().map(RobotLink::handle));
    }
    record.emit(
        "run_config",
        json!({"category": category, "plugin": plugin.name(), "requested_plugin": args.plugin,
               "fallback": fallback, "weights": args.weights.as_ref().map(|w| file_ref(w)),
               "precision": plugin.precision().map(|(p, why)| json!({"asked": args.precision, "used": p, "why": why})),
               "script": args.script.as_ref().map(|w| file_ref(w)), "plugin_options": args.plugin_options, "frame": args.frame, "camera": args.camera,
               "world": cell.as_ref().map(|c| json!({"scene": c.scene_dir, "seed": args.seed, "randomise": args.randomise,
                   "scale": c.built.scene.object.scale, "vertices": c.built.scene.cloth.vertices.len()})),
               "calibration": file_ref(&calibration_path), "dry_run": args.dry_run,
               "robot": format!("{:?}", args.robot).to_lowercase(), "grasp_params": params,
               "clock": if lockstep { "lockstep" } else { "wall" },
               "grasp_min_width_m": args.grasp_min_width}),
    )?;
    let tag = run_dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("run")
        .replace(|c: char| !c.is_ascii_alphanumeric() && c != '-', "_");
    let tag: String = tag.chars().take(20).collect();
    let mut executor = OrganizeExecutor::new(
        &calibration,
        file_ref(&calibration_path),
        params,
        envelope,
        link.as_ref(),
        run_dir.clone(),
        tag,
    );
    executor.motion.grasp_min_width = args.grasp_min_width;
    let cell_motions = cell.is_some() || args.cell_motions;
    if cell_motions {
        executor.motion.park = Some(crate::organize::motions::default_park());
    }
    if args.confirm {
        executor.confirm = Some(match console {
            Some(c) => c.confirm_gate(std::io::stdin().is_terminal()),
            None => Box::new(ask_confirmation),
        });
    }
    if cell_motions {
        let parked = executor.prepare().context("moving the arms out of the camera's view")?;
        record.emit("arms_parked", json!({"detail": parked}))?;
    }
    let mut planner = Planner::new(plugin.as_ref());
    planner.heatmap_dir = Some(run_dir.join("heatmaps"));
    planner.frame_timeout = Some(std::time::Duration::from_secs_f64(args.settle_timeout.max(1.0)));
    planner.after_frames = cell_motions;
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
    // Robot time means seconds of a real FR3 pair only on a clock that runs at the arms' real
    // pace: the simulated cell's one clock, or a real (or driver) rig's wall clock.
    let robot_time_s = executor.robot_time_s().filter(|_| lockstep || args.robot == RobotKind::Zenoh);
    if let Some(t) = robot_time_s {
        record.emit(
            "robot_time",
            json!({"robot_time_s": t, "per_hour": 3600.0 / t.max(1e-3), "clock": if lockstep { "simulated" } else { "wall" }}),
        )?;
    }
    drop(executor);
    let (mut score, mut world) = (None, None);
    if let (Some(c), Some(link)) = (cell.as_mut(), link.as_ref()) {
        match c.state(link) {
            Ok(state) => {
                let goal = summary
                    .plan
                    .as_ref()
                    .and_then(|p| strategy.plans.iter().find(|x| &x.id == p))
                    .and_then(|p| p.goal.clone())
                    .or_else(|| strategy.plans.first().and_then(|p| p.goal.clone()));
                match goal {
                    Some(goal) => {
                        let mut s = c.score(&goal, &state)?;
                        if summary.outcome != RunOutcome::Succeeded {
                            s.success = false;
                            s.failure = Some(format!("the run failed: {}", summary.reason.clone().unwrap_or_default()));
                        }
                        let mut fields = serde_json::to_value(&s)?;
                        fields["plan"] = json!(summary.plan);
                        fields["goal"] = json!(goal.description);
                        record.emit("scored", fields)?;
                        score = Some(s);
                    }
                    None => record.emit("scored", json!({"success": false, "failure": "the strategy has no goal"}))?,
                }
                record.emit(
                    "world_stats",
                    json!({"sim_time_s": state.sim_time_s, "steps": state.steps, "physics_wall_s": state.physics_wall_s,
                           "frames": state.frames, "render_s": state.render_s, "slips": state.slips}),
                )?;
                world = Some(state);
            }
            Err(e) => record.emit("scored", json!({"success": false, "failure": format!("{e:#}")}))?,
        }
    }
    let report = report::write(&run_dir, record.events()).context("writing the report")?;
    if let Some(c) = console {
        c.finish(&report);
        c.hold(args.ui.ui_hold, &mut record);
    }
    let commands_sent = link.as_ref().map(RobotLink::commands_sent).unwrap_or(0);
    drop(frames);
    if let Some(c) = cell {
        c.stop();
    }
    if let Some(link) = link {
        link.close();
    }
    Ok(RunResult { summary, run_dir, report, commands_sent, commands_planned, score, world, robot_time_s })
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
    if let Some(t) = r.robot_time_s {
        println!("robot time: {t:.1} s from the first motion to the last ({:.0} runs an hour)", 3600.0 / t.max(1e-3));
    }
    if let Some(score) = &r.score {
        let m = |k: &str| score.measures.get(k).copied().unwrap_or(f64::NAN);
        println!(
            "score: {} (coverage {:.2}, IoU {:.2}, layers {:.0}, area change {:.3}){}",
            if score.success { "goal reached" } else { "goal not reached" },
            m("coverage"),
            m("iou"),
            m("layers_median"),
            m("area_change"),
            score.failure.as_ref().map(|f| format!(": {f}")).unwrap_or_default()
        );
    }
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
    let console = args.ui.start()?;
    let result = organize(&args, &category, None, console.as_ref())?;
    print_summary(&result);
    Ok(if result.summary.outcome == RunOutcome::Succeeded { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}
