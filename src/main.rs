//! `agdo`: the command-line front of the agdo planner. Each subcommand lives in `cmd/`;
//! raw arguments are parsed by clap there and validated into library types.

use clap::{Parser, Subcommand};
use std::process::ExitCode;

mod cmd;
mod console;
mod organize;
mod plugins;
mod stop;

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
    /// Organize one object: ground, plan grasps and move the arms, step by step.
    Organize(Box<cmd::organize::OrganizeArgs>),
    /// The main job: organize synthetic scenes of a few categories with simulated arms.
    Demo(cmd::demo::DemoArgs),
    /// Re-run a recorded organize run and report where the decisions differ.
    Replay(cmd::replay::ReplayArgs),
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
    /// Serve a simulated pair of FR3 arms on the Zenoh command plane.
    SimArms(cmd::sim_arms::SimArmsArgs),
    /// Serve a grounding plugin over Zenoh for planners on other machines (`remote` plugin).
    Serve(cmd::serve::ServeArgs),
    /// Route a site of several cells and a grounding pool, enforcing every rig's roles.
    Router(cmd::router::RouterArgs),
    /// Train OS-AGDO or OOAL on one-shot data (released recipe or `--recipe fixed`).
    Train(Box<cmd::train::TrainArgs>),
    /// Score a plugin on a data set's test split: KLD, SIM, NSS table, JSON and overlays.
    Eval(cmd::eval::EvalArgs),
    /// Run two plugins on the same test images: side-by-side pictures and a report.
    Compare(cmd::compare::CompareArgs),
    /// Several grounding plugins on the same test split: a metric table and their maps beside
    /// the ground truth at several stages of organizing.
    Grid(cmd::grid::GridArgs),
    /// Benchmarks: grounding speed and memory (`ground`), organizing success (`task`).
    #[command(subcommand)]
    Bench(cmd::bench::BenchCmd),
}

fn main() -> ExitCode {
    stop::install_panic_hook();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn,zenoh=error".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Strategies(c) => cmd::strategies::run(c),
        Command::Organize(a) => cmd::organize::run(*a),
        Command::Demo(a) => cmd::demo::run(a),
        Command::Replay(a) => cmd::replay::run(a),
        Command::Plan(a) => cmd::plan::run(a),
        Command::Synth(a) => cmd::synth::run(a),
        Command::Metrics(a) => cmd::metrics::run(a),
        Command::Ground(a) => cmd::ground::run(a),
        Command::Assign(a) => cmd::assign::run(a),
        Command::SimArms(a) => cmd::sim_arms::run(a),
        Command::Serve(a) => cmd::serve::run(a),
        Command::Router(a) => cmd::router::run(a),
        Command::Train(a) => cmd::train::run(*a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Compare(a) => cmd::compare::run(a),
        Command::Grid(a) => cmd::grid::run(a),
        Command::Bench(c) => cmd::bench::run(c),
    };
    stop::yield_to_panic();
    match result {
        Ok(code) => code,
        // Output into a pipe that closed (`agdo ... | head -1`): a quiet end, like SIGPIPE.
        Err(e) if stop::is_closed_pipe(&e) => {
            stop::run_hooks();
            ExitCode::from(stop::CLOSED_PIPE_STATUS as u8)
        }
        Err(e) => {
            use std::io::Write;
            let _ = writeln!(std::io::stderr(), "error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
