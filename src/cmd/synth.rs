//! `agdo synth`: write a procedural AGDDO15-layout data set of flat-laid deformable objects
//! (one-shot training view and held-out test views per category, each also as an RGB-D frame
//! directory with its annotated interaction points).
//!
//! `agdo synth --world`: a data set from the simulated cell instead. It organizes seeded,
//! randomised scenes of every category with `agdo bench task` (training seeds under
//! `<out>/runs/train`, test seeds, and so looks never trained on, under `<out>/runs/test`),
//! then labels the frame before each step of every run (`agdo_core::synth::world`): the
//! one-shot, many-shot and test splits, `world-frames.jsonl` and `synth-world.json`.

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
    /// Label frames of organizing runs in the simulated cell instead of drawing flat views.
    #[arg(long)]
    pub world: bool,
    /// With `--world`: training runs per category, seeds `--first-seed` on.
    #[arg(long, default_value_t = 3, requires = "world")]
    pub train_seeds: u64,
    /// With `--world`: the first training seed.
    #[arg(long, default_value_t = 1, requires = "world")]
    pub first_seed: u64,
    /// With `--world`: test runs per category, seeds `--test-first-seed` on.
    #[arg(long, default_value_t = 2, requires = "world")]
    pub test_seeds: u64,
    /// With `--world`: the first test seed (its range must not meet the training seeds').
    #[arg(long, default_value_t = 1001, requires = "world")]
    pub test_first_seed: u64,
    /// With `--world`: organizing runs at once.
    #[arg(long, default_value_t = 1, requires = "world")]
    pub jobs: usize,
    /// With `--world`: the plugin whose groundings drive the runs.
    #[arg(long, default_value = "heuristic", requires = "world")]
    pub plugin: String,
    /// With `--world`: label the runs already under `<out>/runs` instead of running them again.
    #[arg(long, requires = "world")]
    pub reuse_runs: bool,
}

pub fn run(args: SynthArgs) -> Result<ExitCode> {
    let categories: Vec<String> = if args.category.is_empty() {
        AGDDO15_CATEGORIES.iter().map(|c| (*c).to_owned()).collect()
    } else {
        args.category.clone()
    };
    if args.world {
        return run_world(&args, categories);
    }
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

/// Organize the runs of one split with `agdo bench task` into `<out>/runs/<split>`.
fn organize_split(args: &SynthArgs, categories: &[String], split: &str, first: u64, seeds: u64) -> Result<PathBuf> {
    let out = args.out.join("runs").join(split);
    if args.reuse_runs && out.join("runs").is_dir() {
        return Ok(out.join("runs"));
    }
    println!("organizing the {split} runs: seeds {first} to {} of {}", first + seeds - 1, categories.join(", "));
    super::bench::task::run(super::bench::task::TaskBenchArgs {
        plugin: args.plugin.clone(),
        weights: None,
        categories: categories.join(","),
        seeds,
        first_seed: first,
        jobs: args.jobs,
        out: out.clone(),
        repeat: 1,
        ray: None,
        node_ip: None,
        ray_agdo: None,
        gpus_per_run: 0.0,
        max_retries: 0,
    })
    .with_context(|| format!("organizing the {split} runs"))?;
    Ok(out.join("runs"))
}

/// Label every run of a folder, with a progress bar.
fn label_runs(dir: &std::path::Path, split: &str) -> Result<Vec<agdo_core::synth::world::LabelledFrame>> {
    use agdo_core::synth::world::{label_run, run_dirs};
    let runs = run_dirs(dir).with_context(|| format!("listing the {split} runs"))?;
    let bar = indicatif::ProgressBar::new(runs.len() as u64).with_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} runs labelled {msg} [{elapsed_precise}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut frames = Vec::new();
    for run in runs {
        bar.set_message(format!("({split})"));
        frames.extend(label_run(&run).with_context(|| format!("labelling the {split} run {}", run.display()))?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(frames)
}

fn run_world(args: &SynthArgs, categories: Vec<String>) -> Result<ExitCode> {
    if let Some(c) = categories.iter().find(|c| !AGDDO15_CATEGORIES.contains(&c.as_str())) {
        anyhow::bail!("unknown category `{c}`; known: {}", AGDDO15_CATEGORIES.join(", "));
    }
    if args.train_seeds == 0 || args.test_seeds == 0 || args.jobs == 0 || args.first_seed == 0 {
        anyhow::bail!("--train-seeds, --test-seeds, --first-seed and --jobs must be at least 1");
    }
    let train_end = args.first_seed.saturating_add(args.train_seeds);
    let test_end = args.test_first_seed.saturating_add(args.test_seeds);
    if args.test_first_seed < train_end && args.first_seed < test_end {
        anyhow::bail!(
            "the test seeds {}..{} meet the training seeds {}..{}: a test split must come from scenes never trained on",
            args.test_first_seed,
            test_end - 1,
            args.first_seed,
            train_end - 1
        );
    }
    let start = std::time::Instant::now();
    let train_dir = organize_split(args, &categories, "train", args.first_seed, args.train_seeds)?;
    let test_dir = organize_split(args, &categories, "test", args.test_first_seed, args.test_seeds)?;
    let organized_s = start.elapsed().as_secs_f64();
    let train = label_runs(&train_dir, "train")?;
    let test = label_runs(&test_dir, "test")?;
    let bar = indicatif::ProgressBar::new((train.len() + test.len()) as u64).with_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames written {msg} [{elapsed_precise}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let summary = agdo_core::synth::world::write_world_dataset(&args.out, &train, &test, |name| {
        bar.set_message(name.to_owned());
        bar.inc(1);
    })
    .with_context(|| format!("writing the world data set to {}", args.out.display()))?;
    bar.finish_and_clear();
    let manifest = args.out.join("synth-world.json");
    let text = serde_json::to_string_pretty(&serde_json::json!({
        "categories": categories, "plugin": args.plugin,
        "train_seeds": [args.first_seed, train_end - 1], "test_seeds": [args.test_first_seed, test_end - 1],
        "summary": summary, "organize_s": (organized_s * 10.0).round() / 10.0,
    }))?;
    std::fs::write(&manifest, text + "\n").with_context(|| format!("writing {}", manifest.display()))?;
    println!("{:<18} {:>12} {:>11} {:>11}", "category", "train frames", "test frames", "test images");
    for (c, [tr, te, ti]) in &summary.per_category {
        println!("{c:<18} {tr:>12} {te:>11} {ti:>11}");
    }
    println!(
        "wrote {} one-shot, {} many-shot and {} test images to {} in {:.1} s (points hidden: {})",
        summary.one_shot,
        summary.many_shot,
        summary.test_images,
        args.out.display(),
        start.elapsed().as_secs_f64(),
        summary.hidden.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
    );
    Ok(ExitCode::SUCCESS)
}
