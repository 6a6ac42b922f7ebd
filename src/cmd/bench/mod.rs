//! `agdo bench`: measurements that print numbers and write JSON. `ground` times the grounding
//! models (steps per precision and prompt count, matmul peak, load time, peak RSS, against
//! the PyTorch reference); `task` organizes randomised scenes in the closed-loop world and
//! scores every run.

pub mod goals;
pub mod ground;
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
    /// Score every plan's goal on untouched and trivially handled scenes: both must fail.
    Goals(goals::GoalsBenchArgs),
}

pub fn run(cmd: BenchCmd) -> Result<ExitCode> {
    match cmd {
        BenchCmd::Ground(a) => ground::run(*a),
        BenchCmd::Task(a) => task::run(*a),
        BenchCmd::Goals(a) => goals::run(a),
    }
}
