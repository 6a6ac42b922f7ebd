//! `agdo assign --problem FILE.json`: solve one step's bimanual grasp assignment (the
//! assignment linear program and the refinement cone program, both with Clarabel) and print
//! the answer as JSON: `status` (`solved`, `infeasible` or `solver_failed`), `assignment`
//! (per arm: `candidate`, `point`, `shift`), `cost`, `violations` (`constraint`, `arm`,
//! `amount`, `message`), Clarabel's statuses under `solver` and phase times under `timings_ms`.

use agdo_core::grasp::{self, AssignStatus};
use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Args)]
#[command(after_help = "Exit status: 0 when solved, 2 when infeasible or the solver failed, 1 on bad input.")]
pub struct AssignArgs {
    /// Problem file (JSON; format: schemas/assign-problem.schema.json or `--schema`).
    #[arg(long, value_name = "FILE.json", required_unless_present = "schema")]
    pub problem: Option<PathBuf>,
    /// Print the JSON schema of the problem format and exit.
    #[arg(long, conflicts_with = "problem")]
    pub schema: bool,
    /// One line of JSON instead of pretty-printed.
    #[arg(long)]
    pub compact: bool,
}

pub fn run(args: AssignArgs) -> Result<ExitCode> {
    let Some(path) = args.problem.filter(|_| !args.schema) else {
        print!("{}", grasp::json_schema());
        return Ok(ExitCode::SUCCESS);
    };
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading problem {}", path.display()))?;
    let problem = grasp::parse_problem(&text).with_context(|| format!("problem {}", path.display()))?;
    let answer = grasp::solve(&problem).with_context(|| format!("problem {}", path.display()))?;
    let json = if args.compact { serde_json::to_string(&answer)? } else { serde_json::to_string_pretty(&answer)? };
    println!("{json}");
    Ok(match answer.status {
        AssignStatus::Solved => ExitCode::SUCCESS,
        AssignStatus::Infeasible | AssignStatus::SolverFailed => ExitCode::from(2),
    })
}
