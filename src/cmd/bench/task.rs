//! `agdo bench task`.

use anyhow::{Result, bail};
use clap::Args;
use std::process::ExitCode;

#[derive(Args, Debug)]
pub struct TaskBenchArgs {}

pub fn run(_args: TaskBenchArgs) -> Result<ExitCode> {
    bail!("agdo bench task is not built yet")
}
