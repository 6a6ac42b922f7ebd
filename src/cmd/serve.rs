//! `agdo serve`: run a grounding plugin as a service over Zenoh (`agdo_robots::remote`), so a
//! GPU machine answers the grounding queries of a planner that runs next to the robot and
//! reaches it with the `remote` plugin. Serves until interrupted.
//!
//! Several `agdo serve` on one key make a pool: each is a replica with its own name
//! (`--replica`) and liveliness token, and the `remote` plugin spreads its queries over the
//! live ones. `--max-batch` and `--max-wait-ms` batch the frames that arrive together (from
//! several planners) into one forward pass.

use agdo_core::{
    Affordance, BatchRequest, Frame, Grounding, GroundingError, GroundingPlugin, PluginConfig, PrecisionChoice,
};
use agdo_robots::remote::{self, GroundingServer, ServeOptions, ServiceKeys};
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
    /// The command plane's settings file instead of the three above: the session then holds
    /// the grounding role of its access control (its `zid` or certificate names it).
    #[arg(long, value_name = "FILE", conflicts_with_all = ["zenoh_config", "listen", "connect"])]
    pub settings: Option<PathBuf>,
    /// This replica's name in the pool on KEY (default: its Zenoh session id).
    #[arg(long)]
    pub replica: Option<String>,
    /// Most frames grounded in one forward pass (1: one query at a time).
    #[arg(long, default_value_t = 1)]
    pub max_batch: usize,
    /// Longest the first query of a batch waits for more (ms); 0 batches only the queries
    /// already waiting.
    #[arg(long, default_value_t = 0)]
    pub max_wait_ms: u64,
    /// Fault injection: hold every forward pass this long (a slow replica, or one killed
    /// while a query is in flight, in the pool's tests).
    #[arg(long, hide = true, default_value_t = 0)]
    pub fault_delay_ms: u64,
}

/// A plugin whose every call first waits (`--fault-delay-ms`).
struct Delayed {
    inner: Box<dyn GroundingPlugin>,
    delay: Duration,
}

impl GroundingPlugin for Delayed {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn vocabulary(&self) -> &[Affordance] {
        self.inner.vocabulary()
    }
    fn ground(&self, frame: &Frame, prompts: &[Affordance]) -> Result<Vec<Grounding>, GroundingError> {
        std::thread::sleep(self.delay);
        self.inner.ground(frame, prompts)
    }
    fn ground_batch(&self, requests: &[BatchRequest<'_>]) -> Vec<Result<Vec<Grounding>, GroundingError>> {
        std::thread::sleep(self.delay);
        self.inner.ground_batch(requests)
    }
    fn weights_hash(&self) -> Option<String> {
        self.inner.weights_hash()
    }
    fn precision(&self) -> Option<(agdo_core::Precision, String)> {
        self.inner.precision()
    }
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
    let mut plugin = crate::plugins::create(&args.plugin, &cfg).context("building the served plugin")?;
    if args.fault_delay_ms > 0 {
        plugin = Box::new(Delayed { inner: plugin, delay: Duration::from_millis(args.fault_delay_ms) });
    }
    let (name, prompts, hash) = (plugin.name().to_owned(), plugin.vocabulary().len(), plugin.weights_hash());
    spinner.set_message("opening the zenoh session");
    let config = match &args.settings {
        Some(path) => agdo_robots::config::Settings::load(path)
            .and_then(|s| s.to_zenoh(agdo_robots::config::Role::Grounding))
            .with_context(|| format!("reading the settings {}", path.display()))?,
        None => remote::session_config(args.zenoh_config.as_deref(), &args.listen, &args.connect)?,
    };
    let session = remote::open_session(config)?;
    let options = ServeOptions {
        replica: args.replica.clone(),
        max_batch: args.max_batch,
        max_wait: Duration::from_millis(args.max_wait_ms),
    };
    if options.max_batch == 0 {
        bail!("--max-batch must be at least 1");
    }
    let server = GroundingServer::serve_with(&session, &keys.base, plugin, &options)
        .with_context(|| format!("serving `{name}` on `{}`", keys.base))?;
    spinner.suspend(|| {
        println!(
            "serving {name} ({prompts} prompts, weights {}) on {} and {} as replica {} (batches of up to {}, waiting up to {} ms)",
            hash.as_deref().unwrap_or("-"),
            keys.ground,
            keys.describe,
            server.replica().id,
            options.max_batch,
            args.max_wait_ms,
        );
        let _ = std::io::stdout().flush();
    });
    while server.is_running() {
        let stats = server.stats();
        let batches: u64 = stats.batches.values().sum();
        spinner.set_message(format!(
            "{} grounding queries answered in {batches} forward passes on {}",
            stats.served, keys.base
        ));
        std::thread::sleep(Duration::from_millis(250));
    }
    spinner.finish_and_clear();
    server.stop()?;
    bail!("the grounding worker on `{}` stopped", keys.base)
}
