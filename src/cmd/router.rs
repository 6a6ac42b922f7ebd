//! `agdo router --config SITE`: the Zenoh router of a site of several cells. It listens where
//! the site file says and enforces every rig's role table on each session connected to it
//! (`agdo_robots::site`), so the planners, drivers, cameras and the grounding pool of all the
//! rigs meet through it with least privilege intact. Routes until Ctrl-C or `--run-for`.

use agdo_robots::config;
use agdo_robots::site::Site;
use anyhow::{Context, Result, bail};
use clap::Args;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Args)]
pub struct RouterArgs {
    /// The site file (JSON5, see robots/site.example.json5): endpoints, the router's id and
    /// the rigs' settings files.
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// Stop after this many seconds instead of waiting for Ctrl-C.
    #[arg(long, value_name = "SECONDS")]
    pub run_for: Option<f64>,
}

pub fn run(args: RouterArgs) -> Result<ExitCode> {
    if let Some(secs) = args.run_for
        && !(secs.is_finite() && secs > 0.0)
    {
        bail!("--run-for must be a positive number of seconds, got {secs}");
    }
    let site = Site::load(&args.config).with_context(|| format!("reading the site {}", args.config.display()))?;
    let zenoh_config = site.to_zenoh().context("building the router's Zenoh configuration")?;
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("starting tokio")?;
    runtime.block_on(async move {
        let session = config::open(zenoh_config).await.context("opening the router")?;
        println!(
            "routing for rigs {} on {} as {}",
            site.rig_names().join(", "),
            site.settings.listen.join(", "),
            session.zid()
        );
        let _ = std::io::stdout().flush();
        match args.run_for {
            Some(secs) => tokio::time::sleep(Duration::from_secs_f64(secs)).await,
            None => tokio::signal::ctrl_c().await.context("waiting for Ctrl-C")?,
        }
        session.close().await.map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
        Ok::<_, anyhow::Error>(())
    })?;
    Ok(ExitCode::SUCCESS)
}
