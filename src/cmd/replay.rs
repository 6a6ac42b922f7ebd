//! `agdo replay RUN_DIR`: re-run a recorded run's frames through the planner, with the same
//! or another plugin, against simulated arms, and report where the decisions differ from the
//! recording (plan, step, decision, grasp pixels and points, command sequence, outcome).
//!
//! A run directory may come from elsewhere, so every file name inside it is confined to it
//! (`agdo_core::confine`): the record, the calibration, the frame folders and every heatmap
//! and overlay the record names must resolve inside the run directory, or the replay is
//! refused naming the file. Weights and scripts the record names are never opened from the
//! record: pass them with `--weights` / `--script` (their hashes are compared with the record).

use super::organize::{OrganizeArgs, organize, print_summary};
use super::strategies::SourceArgs;
use agdo_core::confine::{self, Origin};
use agdo_core::record;
use anyhow::{Context, Result, bail};
use clap::Args;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Args, Clone, Debug)]
pub struct ReplayArgs {
    /// A run directory written by `agdo organize`.
    pub run_dir: PathBuf,
    /// Plugin to replay with (default: the recorded one).
    #[arg(long)]
    pub plugin: Option<String>,
    /// Weights of that plugin; needed when the recorded run used weights.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Script of the scripted plugin; needed when the recorded run used one.
    #[arg(long)]
    pub script: Option<PathBuf>,
    /// Where the replay's own run directory goes (default: RUN_DIR/replay).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub source: SourceArgs,
}

/// The decisions of a record, one line each, in order: what `agdo replay` compares.
pub fn decisions(events: &[Value]) -> Vec<String> {
    record::decisions(events)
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

/// A file of the run directory, refused when it resolves outside it.
fn inside(run_dir: &Path, name: &str, what: &str) -> Result<PathBuf> {
    Ok(confine::resolve(run_dir, name, Origin { what, origin: run_dir })?)
}

/// Every heatmap file and overlay the record names must stay inside the run directory.
fn check_recorded_files(run_dir: &Path, record_path: &Path, events: &[Value]) -> Result<()> {
    for f in record::recorded_files(events) {
        let dir = run_dir.join(f.folder());
        confine::resolve(&dir, &f.name, Origin { what: f.what, origin: record_path })
            .with_context(|| format!("event {} of the record", f.event))?;
    }
    Ok(())
}

/// Every frame folder and file under `frames/` must stay inside the run directory.
fn check_frames(run_dir: &Path) -> Result<()> {
    let frames = inside(run_dir, "frames", "frames folder")?;
    let Ok(entries) = std::fs::read_dir(&frames) else { return Ok(()) };
    for entry in entries.flatten() {
        let origin = Origin { what: "frame", origin: &frames };
        confine::within(run_dir, &entry.path(), origin)?;
        for file in std::fs::read_dir(entry.path()).into_iter().flatten().flatten() {
            confine::within(run_dir, &file.path(), origin)?;
        }
    }
    Ok(())
}

/// The file given on the command line for what the record names under `field`; the
/// record's own path is never followed. A hash that differs from the recorded one is noted.
fn given_file(
    config: &Value,
    field: &str,
    given: Option<&PathBuf>,
    flag: &str,
    needed: bool,
) -> Result<Option<PathBuf>> {
    let recorded = &config[field];
    let Some(file) = recorded["file"].as_str() else { return Ok(given.cloned()) };
    let Some(given) = given else {
        if needed {
            bail!(
                "the run used {field} `{file}`; replay does not open files named by a record, \
                 pass {flag} FILE (its sha256 is compared with the record's)"
            );
        }
        return Ok(None);
    };
    use sha2::Digest;
    let hash = std::fs::read(given).map(|b| format!("sha256:{:x}", sha2::Sha256::digest(&b))).ok();
    if let (Some(h), Some(r)) = (hash.as_deref(), recorded["sha256"].as_str())
        && h != r
    {
        eprintln!("note: {} differs from the recorded {field} ({r}); decisions may differ", given.display());
    }
    Ok(Some(given.clone()))
}

pub fn run(args: ReplayArgs) -> Result<ExitCode> {
    let record_path = inside(&args.run_dir, "record.jsonl", "run record")?;
    let recorded = record::read_jsonl(&record_path)?;
    check_recorded_files(&args.run_dir, &record_path, &recorded)?;
    check_frames(&args.run_dir)?;
    let config = recorded
        .iter()
        .find(|e| e["event"] == "run_config")
        .with_context(|| format!("{}: no run_config event; not a run of `agdo organize`", record_path.display()))?;
    let category = config["category"].as_str().context("run_config without a category")?.to_owned();
    let plugin = args.plugin.clone().unwrap_or_else(|| config["plugin"].as_str().unwrap_or("heuristic").to_owned());
    let learned = matches!(plugin.as_str(), "os-agdo" | "ooal");
    let weights = given_file(config, "weights", args.weights.as_ref(), "--weights", learned)?;
    let script = given_file(config, "script", args.script.as_ref(), "--script", plugin == "scripted")?;
    let calibration = inside(&args.run_dir, "calibration.yaml", "calibration")?;
    if !calibration.exists() {
        bail!("{}: missing; the run directory is incomplete", calibration.display());
    }
    let out = args.out.clone().unwrap_or_else(|| args.run_dir.join("replay"));
    let organize_args = OrganizeArgs {
        category: Some(category.clone()),
        plugin,
        weights,
        script,
        plugin_options: if args.plugin.is_some() {
            Vec::new()
        } else {
            serde_json::from_value(config["plugin_options"].clone()).unwrap_or_default()
        },
        world: false,
        // A run of the simulated cell parked its arms and took a frame after each step.
        cell_motions: config["world"].is_object(),
        seed: 0,
        calibration: Some(calibration),
        source: args.source.clone(),
        ..OrganizeArgs::defaults(out)?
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
