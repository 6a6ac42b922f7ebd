//! `agdo demo`: the main job on its embedded default. For each category it organizes the
//! object in the simulated cell: a MuJoCo world where the cloth lies on the table, two
//! simulated FR3 arms in process over a loopback Zenoh session whose grippers the world
//! mirrors, the camera frames the world renders after every step, and the heuristic plugin.
//! Each run is scored against its strategy's goal; the summary table and the HTML reports show
//! the frames before and after each step and the score. `--still` runs the earlier still-frame
//! demo (a synthetic picture that does not change), and `--dry-run` plans on it and sends
//! nothing.

use super::organize::{OrganizeArgs, organize, print_summary};
use agdo_core::planner::RunOutcome;
use agdo_core::synth::{SynthConfig, generate_view, write_frame_dir};
use anyhow::{Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Args, Clone, Debug)]
pub struct DemoArgs {
    /// Categories to organize, one run each.
    #[arg(long, value_delimiter = ',', default_value = "short_T-shirt,towel,shorts")]
    pub categories: Vec<String>,
    /// Folder for the scenes and the run directories.
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// Seed of the scenes (the look of the cloth and the table).
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Grounding plugin.
    #[arg(long, default_value = "heuristic")]
    pub plugin: String,
    /// Weights of a learned plugin.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Ground every step on one still synthetic picture instead of the simulated cell.
    #[arg(long)]
    pub still: bool,
    /// The simulated cell's clock: lockstep (one simulated clock, a seed repeats its run) or
    /// wall (the arms on the wall clock at 8x, the world at its own pace).
    #[arg(long, value_enum, default_value = "lockstep")]
    pub clock: super::organize::CellClock,
    /// Plan everything on the still picture, send nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Scale of the still picture's scene (the still demo's garments are full size; a pair of
    /// FR3s side by side reaches about 0.55 m of table front to back there).
    #[arg(long, default_value_t = 0.6)]
    pub scale: f64,
    /// The operator's console, one page across the demo's runs (`--ui-hold` after the last).
    #[command(flatten)]
    pub ui: crate::console::UiArgs,
}

/// A calibration for a camera `height` metres above the table, looking straight down at
/// world (0.5, 0), image right towards the robot's right; arm bases 0.6 m apart.
pub fn demo_calibration(intrinsics: &agdo_core::Intrinsics, height: f64) -> String {
    format!(
        "# Synthetic cell of `agdo demo --still`: camera {height:.3} m above the table, looking down.\n\
         camera:\n  intrinsics: {{width: {}, height: {}, fx: {}, fy: {}, ppx: {}, ppy: {}}}\n  \
         T_world_camera: {{x: 0.5, y: 0.0, z: {height}, qx: 0.7071067811865476, qy: -0.7071067811865476, qz: 0.0, qw: 0.0}}\n\
         arms:\n  left:\n    T_world_base: {{x: 0.0, y: 0.3, z: 0.0, qx: 0.0, qy: 0.0, qz: 0.0, qw: 1.0}}\n  \
         right:\n    T_world_base: {{x: 0.0, y: -0.3, z: 0.0, qx: 0.0, qy: 0.0, qz: 0.0, qw: 1.0}}\n",
        intrinsics.width, intrinsics.height, intrinsics.fx, intrinsics.fy, intrinsics.ppx, intrinsics.ppy
    )
}

/// Synthesise a frame directory and its calibration for one category under `dir`, the scene
/// scaled by `scale` (a pinhole image is the same for a world scaled about the camera).
pub fn synth_scene(category: &str, seed: u64, scale: f64, dir: &Path) -> Result<(PathBuf, PathBuf)> {
    anyhow::ensure!(scale > 0.0 && scale.is_finite(), "--scale must be positive, got {scale}");
    let config = SynthConfig { seed, per_category: 1, categories: vec![category.to_owned()], ..Default::default() };
    let mut view = generate_view(category, 1, &config).with_context(|| format!("synthesising a {category}"))?;
    if let Some(depth) = view.frame.depth.as_mut() {
        depth.data.iter_mut().for_each(|d| *d *= scale as f32);
    }
    view.annotations.camera_height_m *= scale;
    let frame_dir = dir.join("frame");
    write_frame_dir(&view, &frame_dir)?;
    let intrinsics = view.frame.intrinsics.context("synthetic frame without intrinsics")?;
    let calibration = dir.join("calibration.yaml");
    std::fs::write(&calibration, demo_calibration(&intrinsics, view.annotations.camera_height_m))?;
    Ok((frame_dir, calibration))
}

/// The organize arguments of one demo run.
pub fn demo_run_args(
    category: &str,
    plugin: &str,
    weights: Option<PathBuf>,
    out: PathBuf,
    seed: u64,
) -> Result<OrganizeArgs> {
    Ok(OrganizeArgs {
        category: Some(category.to_owned()),
        plugin: plugin.to_owned(),
        weights,
        seed,
        ..OrganizeArgs::defaults(out)?
    })
}

pub fn run(args: DemoArgs) -> Result<ExitCode> {
    let console = args.ui.start()?;
    let mut rows = Vec::new();
    for (i, category) in args.categories.iter().enumerate() {
        let last = i + 1 == args.categories.len();
        let scene_dir = args.out.join(category);
        let mut organize_args =
            demo_run_args(category, &args.plugin, args.weights.clone(), scene_dir.join("run"), args.seed)?;
        organize_args.clock = args.clock;
        organize_args.ui = crate::console::UiArgs { ui: args.ui.ui, ui_hold: if last { args.ui.ui_hold } else { 0.0 } };
        if args.still || args.dry_run {
            let (frame, calibration) = synth_scene(category, args.seed, args.scale, &scene_dir)?;
            organize_args.world = false;
            organize_args.frame = Some(frame);
            organize_args.calibration = Some(calibration);
            organize_args.dry_run = args.dry_run;
        }
        let started = std::time::Instant::now();
        let result = organize(&organize_args, category, None, console.as_ref())?;
        print_summary(&result);
        rows.push((category.clone(), result, started.elapsed().as_secs_f64()));
    }
    println!(
        "\n{:<16} {:<10} {:<18} {:>6} {:<40} {:>8} {:>8}  report",
        "category", "outcome", "plan", "steps", "score", "robot s", "wall s"
    );
    let mut ok = true;
    for (c, r, secs) in &rows {
        let outcome = if r.summary.outcome == RunOutcome::Succeeded { "succeeded" } else { "failed" };
        // A run is reached only when scored so; a still run organizes nothing and is not scored.
        let reached = r.score.as_ref().is_some_and(|s| s.success);
        ok &= r.summary.outcome == RunOutcome::Succeeded && (reached || args.still || args.dry_run);
        let done = r.summary.steps.iter().filter(|s| s.outcome == "done").count();
        let score = match &r.score {
            Some(s) => {
                let m = |k: &str| s.measures.get(k).copied().unwrap_or(f64::NAN);
                format!(
                    "{} cov {:.2} IoU {:.2} layers {:.0}",
                    if s.success { "goal reached" } else { "goal missed" },
                    m("coverage"),
                    m("iou"),
                    m("layers_median")
                )
            }
            None => "not scored".to_owned(),
        };
        let robot = r.robot_time_s.map(|t| format!("{t:.1}")).unwrap_or_else(|| "-".into());
        println!(
            "{:<16} {:<10} {:<18} {:>6} {:<40} {:>8} {:>8.1}  {}",
            c,
            outcome,
            r.summary.plan.as_deref().unwrap_or("-"),
            done,
            score,
            robot,
            secs,
            r.report.display()
        );
    }
    Ok(if ok { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}
