//! `agdo`: the command-line front of the agdo planner. Each subcommand lives in `cmd/`;
//! raw arguments are parsed by clap there and validated into library types.

use clap::{Parser, Subcommand};
use std::process::ExitCode;

mod cmd;
mod plugins;

#[derive(Parser)]
#[command(name = "agdo", version, about = "Organize deformable objects with two robot arms from one RGB-D view")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List, show, check and draw organizing strategies.
    #[command(subcommand)]
    Strategies(cmd::strategies::StrategiesCmd),
    /// Walk a category's strategy with a grounding plugin and record every decision.
    Plan(cmd::plan::PlanArgs),
    /// Write a procedural AGDDO15-layout data set with RGB-D frames and annotations.
    Synth(cmd::synth::SynthArgs),
    /// KLD, SIM and NSS of one predicted heatmap (.npy) against a ground-truth mask (.png).
    Metrics(cmd::metrics::MetricsArgs),
    /// Ground affordance prompts on one photo with a plugin; write raw heatmaps and overlays.
    Ground(cmd::ground::GroundArgs),
    /// Assign arms to grasp candidates of one step (Clarabel) and print the answer as JSON.
    Assign(cmd::assign::AssignArgs),
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Strategies(c) => cmd::strategies::run(c),
        Command::Plan(a) => cmd::plan::run(a),
        Command::Synth(a) => cmd::synth::run(a),
        Command::Metrics(a) => cmd::metrics::run(a),
        Command::Ground(a) => cmd::ground::run(a),
        Command::Assign(a) => cmd::assign::run(a),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
