//! `agdo bench`: measurements that print numbers and write JSON. `ground` times the grounding
//! models (steps per precision and prompt count, matmul peak, load time, peak RSS, against
//! the PyTorch reference); `task` organizes randomised scenes in the closed-loop world and
//! scores every run; `serve` loads a grounding pool with simulated planners (throughput,
//! latency, batch sizes, percentage of the matmul peak).

pub mod goals;
pub mod ground;
pub mod serve;
pub mod task;

use anyhow::Result;
use clap::Subcommand;
use std::process::ExitCode;

#[derive(Subcommand, Debug)]
pub enum BenchCmd {
    /// Time the grounding models: median and p90 step, GFLOP, percentage of the matmul peak.
    Ground(Box<ground::GroundBenchArgs>),
    /// Organize randomised scenes in the closed-loop world; success per category.
    Task(Box<task::TaskBenchArgs>),
    /// Load a grounding pool with simulated planners: throughput, latency, batches, % of peak.
    Serve(Box<serve::ServeBenchArgs>),
    /// Score every plan's goal on untouched and trivially handled scenes: both must fail.
    Goals(goals::GoalsBenchArgs),
}

/// The categories a `--categories` option names: `all`, or a comma-separated list of known ones.
fn categories(arg: &str) -> Result<Vec<String>> {
    use agdo_core::vocab::AGDDO15_CATEGORIES;
    let categories: Vec<String> = if arg == "all" {
        AGDDO15_CATEGORIES.iter().map(|c| (*c).to_owned()).collect()
    } else {
        arg.split(',').map(|c| c.trim().to_owned()).filter(|c| !c.is_empty()).collect()
    };
    if let Some(c) = categories.iter().find(|c| !AGDDO15_CATEGORIES.contains(&c.as_str())) {
        anyhow::bail!("unknown category `{c}`; known: {}", AGDDO15_CATEGORIES.join(", "));
    }
    if categories.is_empty() {
        anyhow::bail!("--categories names no category");
    }
    Ok(categories)
}

pub fn run(cmd: BenchCmd) -> Result<ExitCode> {
    match cmd {
        BenchCmd::Ground(a) => ground::run(*a),
        BenchCmd::Task(a) => task::run(*a),
        BenchCmd::Goals(a) => goals::run(a),
        BenchCmd::Serve(a) => serve::run(*a),
    }
}
