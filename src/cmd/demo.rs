//! `agdo demo`: the main job on its embedded default. For each category it synthesises a
//! flat-laid object seen from above (RGB, aligned depth, intrinsics) and a matching
//! calibration, then runs `agdo organize` on it with the heuristic plugin and two simulated
//! FR3 arms over an in-process Zenoh session, and prints the summary and the report path.

use super::organize::{OrganizeArgs, RobotKind, organize, print_summary};
use super::strategies::SourceArgs;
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
    /// Folder for the frames and the run directories.
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// Seed of the synthetic scenes.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Grounding plugin.
    #[arg(long, default_value = "heuristic")]
    pub plugin: String,
    /// Plan everything, send nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Size of the scene relative to the synthesised one: the objects are full-size garments,
    /// and a pair of FR3s side by side reaches about 0.55 m of table front to back, so the
    /// demo organizes child-size ones (same picture, depth and camera height scaled).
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
        "# Synthetic cell of `agdo demo`: camera {height:.3} m above the table, looking down.\n\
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

pub fn run(args: DemoArgs) -> Result<ExitCode> {
    let console = args.ui.start()?;
    let mut rows = Vec::new();
    for (i, category) in args.categories.iter().enumerate() {
        let last = i + 1 == args.categories.len();
        let scene_dir = args.out.join(category);
        let (frame, calibration) = synth_scene(category, args.seed, args.scale, &scene_dir)?;
        let organize_args = OrganizeArgs {
            category: Some(category.clone()),
            plugin: args.plugin.clone(),
            weights: None,
            script: None,
            precision: agdo_core::Precision::Fp32,
            plugin_options: Vec::new(),
            frame: Some(frame),
            camera: None,
            calibration,
            robot: RobotKind::Sim,
            zenoh: None,
            confirm: false,
            dry_run: args.dry_run,
            out: Some(scene_dir.join("run")),
            sim_speedup: 8.0,
            source: SourceArgs { strategies: None },
            ui: crate::console::UiArgs { ui: args.ui.ui, ui_hold: if last { args.ui.ui_hold } else { 0.0 } },
        };
        let started = std::time::Instant::now();
        let result = organize(&organize_args, category, None, console.as_ref())?;
        print_summary(&result);
        rows.push((category.clone(), result, started.elapsed().as_secs_f64()));
    }
    println!("\n{:<16} {:<10} {:<8} {:>6} {:>9}  report", "category", "outcome", "plan", "steps", "seconds");
    let mut ok = true;
    for (c, r, secs) in &rows {
        let outcome = if r.summary.outcome == RunOutcome::Succeeded { "succeeded" } else { "failed" };
        ok &= r.summary.outcome == RunOutcome::Succeeded;
        let done = r.summary.steps.iter().filter(|s| s.outcome == "done").count();
        println!(
            "{:<16} {:<10} {:<8} {:>6} {:>9.1}  {}",
            c,
            outcome,
            r.summary.plan.as_deref().unwrap_or("-"),
            done,
            secs,
            r.report.display()
        );
    }
    Ok(if ok { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}
