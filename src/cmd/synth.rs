//! `agdo synth`: write a procedural AGDDO15-layout data set of flat-laid deformable objects
//! (one-shot training view and held-out test views per category, each also as an RGB-D frame
//! directory with its annotated interaction points).

use agdo_core::synth::{SynthConfig, write_dataset};
use agdo_core::vocab::AGDDO15_CATEGORIES;
use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Args)]
pub struct SynthArgs {
    /// Output directory of the data set.
    #[arg(long)]
    pub out: PathBuf,
    /// Held-out test views per category (the one-shot view comes on top).
    #[arg(long, default_value_t = 4)]
    pub per_category: usize,
    /// Seed; the same seed writes the same data set.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Image width in pixels (intrinsics scale with it).
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    /// Image height in pixels.
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Only these categories (repeat or comma-separate); default all 15.
    #[arg(long, value_delimiter = ',')]
    pub category: Vec<String>,
}

pub fn run(args: SynthArgs) -> Result<ExitCode> {
    let categories = if args.category.is_empty() {
        AGDDO15_CATEGORIES.iter().map(|c| (*c).to_owned()).collect()
    } else {
        args.category.clone()
    };
    let config = SynthConfig {
        seed: args.seed,
        per_category: args.per_category,
        width: args.width,
        height: args.height,
        categories,
    };
    let total = (config.categories.len() * (config.per_category + 1)) as u64;
    let bar = indicatif::ProgressBar::new(total).with_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} views {msg} [{elapsed_precise}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let start = std::time::Instant::now();
    let summary = write_dataset(&args.out, &config, |view| {
        bar.set_message(view.name.clone());
        bar.inc(1);
    })
    .with_context(|| format!("writing the synthetic data set to {}", args.out.display()))?;
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    println!(
        "wrote {} one-shot views, {} test images and {} frame directories to {} in {:.1} s ({:.0} ms per view)",
        summary.one_shot,
        summary.test_images,
        summary.frames.len(),
        args.out.display(),
        secs,
        1000.0 * secs / summary.frames.len().max(1) as f64
    );
    Ok(ExitCode::SUCCESS)
}
