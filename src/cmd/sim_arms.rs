//! `agdo sim-arms --rig NAME [--config FILE]`: serve a simulated pair of FR3 arms on the
//! Zenoh command plane (`<prefix>/<rig>/arm/<left|right>/...`) until Ctrl-C or `--run-for`.
//! Without a settings file it is a peer listening on `--listen` (127.0.0.1 by default) with
//! multicast scouting off; with one, the file's endpoints, TLS and access control apply.

use agdo_robots::config::{self, Role, Settings};
use agdo_robots::sim::{SimOptions, SimRig};
use anyhow::{Context, Result, bail};
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Args)]
pub struct SimArmsArgs {
    /// Rig name (one dual-arm cell); must match the settings file's `rig` when both are given.
    #[arg(long)]
    pub rig: String,
    /// Zenoh settings (JSON5, see robots/zenoh.example.json5).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Endpoint to listen on when no settings file is given.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    pub listen: String,
    /// Simulated seconds per wall-clock second.
    #[arg(long, default_value_t = 1.0)]
    pub speedup: f64,
    /// State stream rate in Hz.
    #[arg(long, default_value_t = 50.0)]
    pub state_rate: f64,
    /// Height of a flat surface (m, arm base frame) that force guards can feel.
    #[arg(long)]
    pub surface_z: Option<f64>,
    /// Stop after this many seconds instead of waiting for Ctrl-C.
    #[arg(long, value_name = "SECONDS")]
    pub run_for: Option<f64>,
    /// Width (m) the grippers stop at when they close on nothing else: the cloth of a still
    /// scene, which these arms cannot see (default: they close fully).
    #[arg(long, value_name = "METRES")]
    pub object_width: Option<f64>,
}

pub fn run(args: SimArmsArgs) -> Result<ExitCode> {
    let settings = match &args.config {
        Some(path) => {
            let s = Settings::load(path).with_context(|| format!("reading settings {}", path.display()))?;
            if s.rig != args.rig {
                bail!("--rig {} does not match rig `{}` of {}", args.rig, s.rig, path.display());
            }
            s
        }
        None => {
            let mut s = config::loopback_settings(&args.rig, None, None);
            s.listen = vec![args.listen.clone()];
            s
        }
    };
    if let Some(secs) = args.run_for
        && !(secs.is_finite() && secs > 0.0)
    {
        bail!("--run-for must be a positive number of seconds, got {secs}");
    }
    if let Some(w) = args.object_width
        && !(w.is_finite() && (0.0..=0.08).contains(&w))
    {
        bail!("--object-width must be 0 to 0.08 m (the hand's stroke), got {w}");
    }
    let keys = settings.keys().with_context(|| format!("rig `{}`", args.rig))?;
    let zenoh_config = settings.to_zenoh(Role::Driver).context("building the Zenoh configuration")?;
    let options = SimOptions {
        speedup: args.speedup,
        state_rate_hz: args.state_rate,
        envelope: settings.safety.clone(),
        surface_z: args.surface_z,
        default_object_width: args.object_width,
        ..SimOptions::default()
    };
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("starting tokio")?;
    runtime.block_on(async move {
        let session = config::open(zenoh_config).await.context("opening the Zenoh session")?;
        let rig = SimRig::spawn(&session, keys.clone(), options).await.context("starting the simulated arms")?;
        let spinner = indicatif::ProgressBar::new_spinner();
        spinner.enable_steady_tick(Duration::from_millis(200));
        spinner.set_message(format!(
            "serving simulated FR3s on {}/{}/arm/{{left,right}} ({}); Ctrl-C stops",
            keys.prefix(),
            keys.rig(),
            settings.listen.join(", ")
        ));
        match args.run_for {
            Some(secs) => tokio::time::sleep(Duration::from_secs_f64(secs)).await,
            None => tokio::signal::ctrl_c().await.context("waiting for Ctrl-C")?,
        }
        spinner.finish_with_message("stopping the simulated arms");
        rig.shutdown().await;
        session.close().await.map_err(|e| anyhow::anyhow!("closing the Zenoh session: {e}"))?;
        Ok::<_, anyhow::Error>(())
    })?;
    Ok(ExitCode::SUCCESS)
}
