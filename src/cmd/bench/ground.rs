//! `agdo bench ground`.

use anyhow::{Result, bail};
use clap::Args;
use std::process::ExitCode;

#[derive(Args, Debug)]
pub struct GroundBenchArgs {}

pub fn run(_args: GroundBenchArgs) -> Result<ExitCode> {
    bail!("agdo bench ground is not built yet")
}
