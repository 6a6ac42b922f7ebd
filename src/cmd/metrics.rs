//! `agdo metrics`: KLD, SIM and NSS of one predicted heatmap against one ground-truth mask,
//! normalised as the OS-AGDO / OOAL evaluation does (see `agdo_core::metrics`).

use agdo_core::Heatmap;
use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Args)]
pub struct MetricsArgs {
    /// Predicted heatmap: a 2-D float32 or float64 `.npy` array of any size.
    #[arg(long)]
    pub pred: PathBuf,
    /// Ground truth: an 8-bit grey PNG (0..255).
    #[arg(long)]
    pub gt: PathBuf,
}

pub fn run(args: MetricsArgs) -> Result<ExitCode> {
    let pred = Heatmap::read_npy(&args.pred).context("reading the prediction")?;
    let bytes = std::fs::read(&args.gt).with_context(|| format!("reading ground truth {}", args.gt.display()))?;
    let gt = agdo_core::readers::decode_grey(&bytes)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("decoding ground truth {}", args.gt.display()))?;
    let m = agdo_core::metrics::evaluate(&pred, &gt)
        .with_context(|| format!("metrics of {} against {}", args.pred.display(), args.gt.display()))?;
    println!("{}", serde_json::json!({ "kld": m.kld, "sim": m.sim, "nss": m.nss }));
    Ok(ExitCode::SUCCESS)
}
