//! `agdo serve`: run a grounding plugin as a service over Zenoh (`agdo_robots::remote`), so a
//! GPU machine answers the grounding queries of a planner that runs next to the robot and
//! reaches it with the `remote` plugin. Serves until interrupted.

use agdo_core::{PluginConfig, PrecisionChoice};
use agdo_robots::remote::{self, GroundingServer, ServiceKeys};
use anyhow::{Context, Result, bail};
use clap::Args;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Args)]
pub struct ServeArgs {
    /// Grounding plugin to serve (os-agdo, ooal, heuristic, scripted, ...).
    #[arg(long)]
    pub plugin: String,
    /// Weight file of a learned plugin (safetensors).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Script of the scripted plugin.
    #[arg(long)]
    pub script: Option<PathBuf>,
    /// Service key: queries arrive on KEY/ground, the description on KEY/describe.
    #[arg(long)]
    pub key: String,
    /// Compute device: cpu, cuda or cuda:N.
    #[arg(long)]
    pub device: Option<String>,
    /// Numeric precision: auto (bf16 where the CPU has native bf16 matrix support, AMX or
    /// AVX512_BF16, else fp32), fp32 or bf16.
    #[arg(long, default_value = "auto")]
    pub precision: PrecisionChoice,
    /// Skip the OEKFM keypoint refinement (OS-AGDO).
    #[arg(long)]
    pub no_oekfm: bool,
    /// Object category, for plugins that use it.
    #[arg(long)]
    pub category: Option<String>,
    /// Zenoh configuration file (JSON5, Zenoh's own format).
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Endpoint to listen on, e.g. tcp/0.0.0.0:7447; repeat for several (turns multicast
    /// scouting off).
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Endpoint to connect to (a router or the planner); repeat for several.
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
}

pub fn run(args: ServeArgs) -> Result<ExitCode> {
    let keys = ServiceKeys::new(&args.key)?;
    if args.plugin == remote::NAME {
        bail!("serving the `{}` plugin would only relay another server; serve the model itself", remote::NAME);
    }
    let cfg = PluginConfig {
        weights: args.weights.clone(),
        script: args.script.clone(),
        precision: args.precision,
        device: args.device.clone(),
        no_oekfm: args.no_oekfm,
        category: args.category.clone(),
        ..Default::default()
    };
    let spinner = indicatif::ProgressBar::new_spinner();
    spinner.enable_steady_tick(Duration::from_millis(120));
    spinner.set_message(format!("loading {}", args.plugin));
    let plugin = crate::plugins::create(&args.plugin, &cfg).context("building the served plugin")?;
    let (name, prompts, hash) = (plugin.name().to_owned(), plugin.vocabulary().len(), plugin.weights_hash());
    spinner.set_message("opening the zenoh session");
    let config = remote::session_config(args.zenoh_config.as_deref(), &args.listen, &args.connect)?;
    let session = remote::open_session(config)?;
    let server = GroundingServer::serve(&session, &keys.base, plugin)
        .with_context(|| format!("serving `{name}` on `{}`", keys.base))?;
    spinner.suspend(|| {
        println!(
            "serving {name} ({prompts} prompts, weights {}) on {} and {}",
            hash.as_deref().unwrap_or("-"),
            keys.ground,
            keys.describe
        );
        let _ = std::io::stdout().flush();
    });
    while server.is_running() {
        spinner.set_message(format!("{} grounding queries answered on {}", server.served(), keys.base));
        std::thread::sleep(Duration::from_millis(250));
    }
    spinner.finish_and_clear();
    server.stop()?;
    bail!("the grounding worker on `{}` stopped", keys.base)
}
