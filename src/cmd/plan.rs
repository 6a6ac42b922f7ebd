//! `agdo plan`: walk one category's strategy with a grounding plugin on a still frame,
//! record every decision and print the summary. No arm moves.

use super::strategies::{SourceArgs, load_category};
use agdo_core::planner::{FrameSource, GroundOnly, Planner, RunOutcome, RunSummary, StaticFrames};
use agdo_core::record::RunRecorder;
use agdo_core::{Frame, PluginConfig};
use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Args)]
pub struct PlanArgs {
    /// Object category (see `agdo strategies list`).
    #[arg(long, default_value = "short_T-shirt")]
    pub category: String,
    /// Grounding plugin.
    #[arg(long, default_value = "scripted")]
    pub plugin: String,
    /// Script of the scripted plugin (default: the embedded demo script).
    #[arg(long)]
    pub script: Option<PathBuf>,
    /// Weights of a learned plugin.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Plugin-specific setting `key=value`; repeatable.
    #[arg(long = "plugin-option", value_name = "KEY=VALUE", value_parser = super::organize::parse_option)]
    pub plugin_options: Vec<(String, String)>,
    /// Colour image to ground on (default: a blank 224x224 view).
    #[arg(long)]
    pub image: Option<PathBuf>,
    /// Run directory for the record and heatmaps.
    #[arg(long, default_value = "runs/plan")]
    pub out: PathBuf,
    #[command(flatten)]
    pub source: SourceArgs,
}

pub fn run(args: PlanArgs) -> Result<ExitCode> {
    let strategy = load_category(&args.source.source(), &args.category)?;
    let cfg = PluginConfig {
        weights: args.weights.clone(),
        script: args.script.clone(),
        category: Some(args.category.clone()),
        options: args.plugin_options.iter().cloned().collect(),
        ..Default::default()
    };
    let plugin = crate::plugins::registry().create(&args.plugin, &cfg)?;
    let rgb = match &args.image {
        Some(p) => {
            let bytes = std::fs::read(p).with_context(|| format!("reading image {}", p.display()))?;
            agdo_core::readers::decode_rgb(&bytes)
                .map_err(anyhow::Error::msg)
                .with_context(|| format!("reading image {}", p.display()))?
        }
        None => image::RgbImage::from_pixel(224, 224, image::Rgb([200, 200, 200])),
    };
    let mut frames: Box<dyn FrameSource> = Box::new(StaticFrames::new(Frame::rgb_only(0, rgb)));
    std::fs::create_dir_all(args.out.join("heatmaps"))
        .with_context(|| format!("creating run directory {}", args.out.display()))?;
    let record_path = args.out.join("record.jsonl");
    let mut record = RunRecorder::to_file(&record_path)?;
    let mut planner = Planner::new(plugin.as_ref());
    planner.heatmap_dir = Some(args.out.join("heatmaps"));
    let summary = planner.run(&strategy, frames.as_mut(), &mut GroundOnly, &mut record)?;
    print_summary(&summary);
    println!("record: {}", record_path.display());
    Ok(if summary.outcome == RunOutcome::Succeeded { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}

/// The summary table of a run.
pub fn print_summary(s: &RunSummary) {
    println!("{} with plugin {}", s.category, s.plugin);
    println!("{:<6} {:<22} {:<16} {:<6} {:>6} {:<10} {:>9}", "plan", "step", "prompt", "arms", "conf", "outcome", "ms");
    for r in &s.steps {
        let conf = r.confidence.map(|c| format!("{c:.3}")).unwrap_or_else(|| "-".into());
        println!(
            "{:<6} {:<22} {:<16} {:<6} {:>6} {:<10} {:>9.1}",
            r.plan, r.step, r.prompt, r.arms, conf, r.outcome, r.millis
        );
    }
    match (&s.outcome, &s.plan, &s.reason) {
        (RunOutcome::Succeeded, Some(p), _) => println!("outcome: succeeded with plan {p}"),
        (_, _, Some(r)) => println!("outcome: failed: {r}"),
        _ => println!("outcome: failed"),
    }
}
