//! `agdo bench serve`: a grounding pool under load. It starts `--replicas` replicas of a
//! learned model (`agdo_robots::remote::GroundingServer`, each on its own Zenoh session on
//! 127.0.0.1, batching up to `--batch` frames that arrive within `--wait-ms`), then
//! `--planners` simulated planners, each a `remote` plugin on a session of its own, sending
//! `--queries` new 640x480 frames each, back to back or at `--rate` queries a second. It
//! reports the throughput, the median and p99 latency a planner saw, the forward passes by
//! the number of frames they held, and the percentage of the matrix-product peak of the
//! precision (`bench ground`'s probes) the replicas reached while computing (`busy`) and
//! over the whole run (`wall`), as a table and as JSON. Lists (`--batch 1,2,4,8 --replicas
//! 1,2`) run every combination; the first row is always one planner alone on one replica
//! without batching, the single-frame latency the others are compared to (`p99/1fr`); the
//! throughput of each case is compared with the same planners on one replica without
//! batching (`x unbat.`).
//!
//! Every replica and planner shares this machine's cores: on one machine a second replica
//! only splits them (the libtorch threads are divided among the replicas); across machines
//! each brings its own.

use super::ground::measure;
use agdo_core::{Affordance, Frame, GroundingPlugin, PluginConfig, Precision, PrecisionChoice};
use agdo_plugins::learned::LearnedPlugin;
use agdo_plugins::models::config::ModelConfig;
use agdo_plugins::models::tokenizer::ClipTokenizer;
use agdo_plugins::models::weights::WeightFile;
use agdo_plugins::models::{ModelKind, flops};
use agdo_plugins::tch::{self, Kind};
use agdo_robots::config::free_loopback_port;
use agdo_robots::remote::{self, GroundingServer, RemoteOptions, RemotePlugin, ServeOptions};
use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant};

#[derive(Args, Debug)]
pub struct ServeBenchArgs {
    /// Simulated planners querying at once (comma-separated list: each is a case).
    #[arg(long, value_delimiter = ',', default_value = "8")]
    pub planners: Vec<usize>,
    /// Replicas in the pool (list).
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub replicas: Vec<usize>,
    /// Most frames in one forward pass (list).
    #[arg(long, value_delimiter = ',', default_value = "1,8")]
    pub batch: Vec<usize>,
    /// Longest the first query of a batch waits for more, in ms.
    #[arg(long, default_value_t = 10)]
    pub wait_ms: u64,
    /// Queries a second per planner, the planners out of step with one another (0: each
    /// planner asks again as soon as answered).
    #[arg(long, default_value_t = 0.0)]
    pub rate: f64,
    /// Timed queries per planner and case.
    #[arg(long, default_value_t = 6)]
    pub queries: usize,
    /// Prompts per query.
    #[arg(long, default_value_t = 1)]
    pub prompts: usize,
    /// Model: os-agdo or ooal.
    #[arg(long, default_value = "os-agdo")]
    pub model: String,
    /// Size of the random weights: base or tiny.
    #[arg(long, default_value = "base")]
    pub size: String,
    /// Serve this weight file instead of random weights.
    #[arg(long, conflicts_with = "size")]
    pub weights: Option<PathBuf>,
    /// Precision of the replicas: bf16, fp32 or auto.
    #[arg(long, default_value = "bf16")]
    pub precision: PrecisionChoice,
    /// Skip the OEKFM refinement (OS-AGDO).
    #[arg(long)]
    pub no_oekfm: bool,
    /// Write the results here as JSON.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

/// One case: planners, replicas, batch.
#[derive(Debug, Serialize)]
struct Case {
    planners: usize,
    replicas: usize,
    max_batch: usize,
    wait_ms: u64,
    queries: usize,
    wall_s: f64,
    throughput_qps: f64,
    latency_ms_median: f64,
    latency_ms_p99: f64,
    /// Forward passes by the number of frames they held, all replicas together.
    batches: BTreeMap<usize, u64>,
    mean_batch: f64,
    /// Queries each replica answered.
    per_replica: BTreeMap<String, u64>,
    /// GFLOP computed over the replicas' time in the plugin, as a percentage of the peak.
    percent_of_peak_busy: f64,
    /// GFLOP computed over the wall time of the case, as a percentage of the peak.
    percent_of_peak_wall: f64,
    /// Throughput over that of the same planners on one replica without batching (one
    /// planner alone where that case was not run).
    speedup: f64,
    /// p99 latency over the median latency of one planner alone.
    p99_over_single: f64,
}

/// The model alone on a batch of frames, in this process, without the pool around it.
#[derive(Debug, Serialize)]
struct Direct {
    frames: usize,
    ms_median: f64,
    ms_per_frame: f64,
    percent_of_peak: f64,
    stages_ms: agdo_plugins::models::StageTimes,
}

#[derive(Debug, Serialize)]
struct Report {
    cpu: String,
    model: String,
    precision: Precision,
    threads: i32,
    prompts: usize,
    gflop_per_frame: f64,
    peak_gflops: f64,
    peak_probe: String,
    rate_per_planner: f64,
    /// The model alone on each batch size (no transport, no planners).
    direct: Vec<Direct>,
    single: Case,
    cases: Vec<Case>,
}

/// The `p`-quantile (nearest rank) of `values`.
fn quantile(values: &[f64], p: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1]
}

fn round(v: f64, digits: i32) -> f64 {
    let f = 10f64.powi(digits);
    (v * f).round() / f
}

struct Setup {
    kind: ModelKind,
    weights: PathBuf,
    precision: Precision,
    prompts: Vec<Affordance>,
    gflop: f64,
    peak: f64,
    threads: i32,
}

pub fn run(args: ServeBenchArgs) -> Result<ExitCode> {
    let bad = |what: &str| anyhow!("{what} must name counts of at least 1");
    for (name, list) in [("--planners", &args.planners), ("--replicas", &args.replicas), ("--batch", &args.batch)] {
        if list.is_empty() || list.contains(&0) {
            return Err(bad(name));
        }
    }
    if args.queries == 0 || args.prompts == 0 {
        bail!("--queries and --prompts must be at least 1");
    }
    if !(args.rate >= 0.0 && args.rate.is_finite()) {
        bail!("--rate must be a number of queries a second, 0 or more");
    }
    let kind = super::ground::model_kind(&args.model)?;
    let work = tempfile::tempdir().context("creating a temporary folder")?;
    let weights = match &args.weights {
        Some(w) => w.clone(),
        None => super::ground::make_random_weights(kind, &args.size, None, work.path())?,
    };
    let file = WeightFile::open(&weights)?;
    let cfg = ModelConfig::from_shapes(file.kind()?, &file.shapes(), file.metadata())?;
    if cfg.kind != kind {
        bail!("{} holds a `{}` model, not `{}`", weights.display(), cfg.kind.name(), kind.name());
    }
    let vocabulary = file
        .affordances()?
        .iter()
        .map(|a| Affordance::new(a).with_context(|| format!("affordance `{a}` of {}", weights.display())))
        .collect::<Result<Vec<_>>>()?;
    if args.prompts > vocabulary.len() {
        bail!("--prompts {}: the model knows {} prompts", args.prompts, vocabulary.len());
    }
    let prompts = measure::case_prompts(&vocabulary, args.prompts);
    let tokenizer = ClipTokenizer::new();
    let eot = prompts
        .iter()
        .map(|a| Ok(tokenizer.eot_position(a.as_str(), cfg.n_ctx, cfg.text.context_length)?))
        .collect::<Result<Vec<i64>>>()?;
    let gflop = flops::step_flops(&cfg, &eot).total;
    let cpu = agdo_plugins::cpu::this_cpu();
    let precision = args.precision.fixed().unwrap_or(cpu.resolve(PrecisionChoice::Auto).precision);
    let threads = tch::get_num_threads();
    eprintln!("cpu: {}; {threads} libtorch threads", cpu.describe());
    let peak = measure::matmul_peak(if precision == Precision::Bf16 { Kind::BFloat16 } else { Kind::Float })?;
    eprintln!("{precision} matrix-product peak: {:.1} GFLOP/s ({})", peak.gflops, peak.probe);
    let setup = Setup { kind, weights, precision, prompts, gflop, peak: peak.gflops, threads };

    let mut direct = Vec::new();
    {
        let cfg = PluginConfig {
            weights: Some(setup.weights.clone()),
            precision: setup.precision.into(),
            no_oekfm: args.no_oekfm,
            ..Default::default()
        };
        let plugin = LearnedPlugin::from_config(setup.kind, &cfg).context("loading the model")?;
        let mut sizes: Vec<usize> = args.batch.clone();
        sizes.sort_unstable();
        sizes.dedup();
        for b in sizes {
            let mut times = Vec::new();
            let mut stages = Vec::new();
            for round in 0..4u64 {
                let frames: Vec<Frame> = (0..b as u64)
                    .map(|i| Frame::rgb_only(round * 100 + i, measure::frame_pixels(800_000 + round * 100 + i)))
                    .collect();
                let requests: Vec<_> =
                    frames.iter().map(|frame| agdo_core::BatchRequest { frame, prompts: &setup.prompts }).collect();
                let t = Instant::now();
                for r in plugin.ground_batch(&requests) {
                    r.context("grounding a batch")?;
                }
                // The first round warms the shapes up.
                if round > 0 {
                    times.push(t.elapsed().as_secs_f64() * 1e3);
                    stages.extend(plugin.last_stage_times());
                }
            }
            let ms = quantile(&times, 0.5);
            direct.push(Direct {
                frames: b,
                ms_median: round(ms, 1),
                ms_per_frame: round(ms / b as f64, 1),
                percent_of_peak: round(100.0 * b as f64 * gflop / (ms * 1e-3) / peak.gflops, 1),
                stages_ms: stages.last().copied().unwrap_or_default(),
            });
        }
    }
    let mut combos = Vec::new();
    for &r in &args.replicas {
        for &b in &args.batch {
            for &n in &args.planners {
                combos.push((n, r, b));
            }
        }
    }
    let bar = indicatif::ProgressBar::new(combos.len() as u64 + 1);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} cases, {msg} [{elapsed}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message("one planner alone");
    let mut single = run_case(&setup, &args, 1, 1, 1)?;
    single.speedup = 1.0;
    single.p99_over_single = round(single.latency_ms_p99 / single.latency_ms_median, 2);
    bar.inc(1);
    let mut cases = Vec::new();
    for (n, r, b) in combos {
        bar.set_message(format!("{n} planners, {r} replicas, batch {b}"));
        let mut case = run_case(&setup, &args, n, r, b)?;
        case.p99_over_single = round(case.latency_ms_p99 / single.latency_ms_median, 2);
        cases.push(case);
        bar.inc(1);
    }
    bar.finish_and_clear();
    // Against the same planners on one replica without batching (or one planner alone).
    let unbatched: BTreeMap<usize, f64> =
        cases.iter().filter(|c| c.replicas == 1 && c.max_batch == 1).map(|c| (c.planners, c.throughput_qps)).collect();
    for case in &mut cases {
        let base = unbatched.get(&case.planners).copied().unwrap_or(single.throughput_qps);
        case.speedup = round(case.throughput_qps / base.max(1e-9), 2);
    }
    let report = Report {
        cpu: cpu.describe(),
        model: kind.name().to_owned(),
        precision,
        threads,
        prompts: args.prompts,
        gflop_per_frame: round(gflop, 1),
        peak_gflops: round(peak.gflops, 1),
        peak_probe: peak.probe,
        rate_per_planner: args.rate,
        direct,
        single,
        cases,
    };
    print_report(&report);
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
        println!("json: {}", path.display());
    }
    Ok(ExitCode::SUCCESS)
}

fn print_report(r: &Report) {
    println!(
        "{} {}, {} prompt(s) a query: {:.1} GFLOP a frame; {} peak {:.0} GFLOP/s ({}), {} threads; planners {}",
        r.model,
        r.precision,
        r.prompts,
        r.gflop_per_frame,
        r.precision,
        r.peak_gflops,
        r.peak_probe,
        r.threads,
        if r.rate_per_planner > 0.0 {
            format!("at {} queries/s each", r.rate_per_planner)
        } else {
            "back to back".into()
        }
    );
    println!("the model alone, one batch in this process:");
    println!(
        "{:>6} {:>9} {:>9} {:>7} {:>9} {:>7} {:>7}",
        "frames", "ms", "ms/frame", "% peak", "backbone", "text", "decoder"
    );
    for d in &r.direct {
        println!(
            "{:>6} {:>9.1} {:>9.1} {:>7.1} {:>9.1} {:>7.1} {:>7.1}",
            d.frames,
            d.ms_median,
            d.ms_per_frame,
            d.percent_of_peak,
            d.stages_ms.backbone,
            d.stages_ms.text,
            d.stages_ms.decoder
        );
    }
    println!("the pool, queried over Zenoh by simulated planners:");
    println!(
        "{:>8} {:>8} {:>5} {:>8} {:>7} {:>9} {:>8} {:>8} {:>9} {:>7} {:>7}  batches",
        "planners",
        "replicas",
        "batch",
        "queries",
        "q/s",
        "x unbat.",
        "p50 ms",
        "p99 ms",
        "p99/1fr",
        "% busy",
        "% wall"
    );
    for c in std::iter::once(&r.single).chain(&r.cases) {
        let batches: Vec<String> = c.batches.iter().map(|(b, n)| format!("{b}x{n}")).collect();
        println!(
            "{:>8} {:>8} {:>5} {:>8} {:>7.2} {:>9.2} {:>8.0} {:>8.0} {:>9.2} {:>7.1} {:>7.1}  {}",
            c.planners,
            c.replicas,
            c.max_batch,
            c.queries,
            c.throughput_qps,
            c.speedup,
            c.latency_ms_median,
            c.latency_ms_p99,
            c.p99_over_single,
            c.percent_of_peak_busy,
            c.percent_of_peak_wall,
            batches.join(" ")
        );
    }
}

/// A replica: its session, server and endpoint.
struct Replica {
    server: GroundingServer,
    endpoint: String,
    _session: zenoh::Session,
}

fn start_replica(setup: &Setup, args: &ServeBenchArgs, key: &str, index: usize, max_batch: usize) -> Result<Replica> {
    let cfg = PluginConfig {
        weights: Some(setup.weights.clone()),
        precision: setup.precision.into(),
        no_oekfm: args.no_oekfm,
        ..Default::default()
    };
    let plugin = LearnedPlugin::from_config(setup.kind, &cfg).context("loading the served model")?;
    // Warm up the shapes the replica will see (oneDNN prepares each shape on first use).
    let warm: Vec<Frame> =
        (0..max_batch as u64).map(|i| Frame::rgb_only(i, measure::frame_pixels(900_000 + i))).collect();
    let requests: Vec<_> =
        warm.iter().map(|frame| agdo_core::BatchRequest { frame, prompts: &setup.prompts }).collect();
    for _ in 0..2 {
        for r in plugin.ground_batch(&requests) {
            r.context("warming up the replica")?;
        }
        plugin.ground(&warm[0], &setup.prompts).context("warming up the replica")?;
    }
    let port = free_loopback_port()?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let session = remote::open_session(remote::session_config(None, std::slice::from_ref(&endpoint), &[])?)?;
    let options =
        ServeOptions { replica: Some(format!("r{index}")), max_batch, max_wait: Duration::from_millis(args.wait_ms) };
    let server = GroundingServer::serve_with(&session, key, Box::new(plugin), &options)?;
    Ok(Replica { server, endpoint, _session: session })
}

/// One case: `replicas` replicas batching up to `max_batch`, `planners` planners.
fn run_case(setup: &Setup, args: &ServeBenchArgs, planners: usize, replicas: usize, max_batch: usize) -> Result<Case> {
    // The cores are split among the replicas of this machine.
    tch::set_num_threads((setup.threads / replicas as i32).max(1));
    let key = format!("agdo/bench/serve/p{planners}r{replicas}b{max_batch}");
    let pool = (0..replicas).map(|i| start_replica(setup, args, &key, i, max_batch)).collect::<Result<Vec<_>>>()?;
    let endpoints: Vec<String> = pool.iter().map(|r| r.endpoint.clone()).collect();
    let want: Vec<String> = pool.iter().map(|r| r.server.replica().id.clone()).collect();
    let clients = (0..planners)
        .map(|_| -> Result<(RemotePlugin, zenoh::Session)> {
            let session = remote::open_session(remote::session_config(None, &[], &endpoints)?)?;
            let options = RemoteOptions {
                key: key.clone(),
                timeout: Duration::from_secs(120),
                connect_timeout: Duration::from_secs(10),
            };
            let client = RemotePlugin::connect(&session, &options)?;
            let deadline = Instant::now() + Duration::from_secs(10);
            while client.replicas() != want {
                if Instant::now() > deadline {
                    bail!("a planner sees the replicas {:?}, not {want:?}", client.replicas());
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            Ok((client, session))
        })
        .collect::<Result<Vec<_>>>()?;
    let barrier = Arc::new(Barrier::new(planners + 1));
    let period = (args.rate > 0.0).then(|| Duration::from_secs_f64(1.0 / args.rate));
    let (latencies, wall) = std::thread::scope(|scope| -> Result<(Vec<f64>, f64)> {
        let handles: Vec<_> = clients
            .iter()
            .enumerate()
            .map(|(p, (client, _))| {
                let barrier = barrier.clone();
                let frames: Vec<Frame> = (0..args.queries as u64)
                    .map(|q| {
                        let id = (p as u64 + 1) * 10_000 + q;
                        Frame::rgb_only(id, measure::frame_pixels(id))
                    })
                    .collect();
                scope.spawn(move || -> Result<Vec<f64>> {
                    barrier.wait();
                    let start = Instant::now();
                    let mut latencies = Vec::with_capacity(frames.len());
                    for (q, frame) in frames.iter().enumerate() {
                        if let Some(period) = period {
                            // Cells are not in step: planner p keeps its own phase.
                            let due = start + period.mul_f64(q as f64 + p as f64 / planners as f64);
                            std::thread::sleep(due.saturating_duration_since(Instant::now()));
                        }
                        let t = Instant::now();
                        client.ground(frame, &setup.prompts).with_context(|| format!("planner {p}, query {q}"))?;
                        latencies.push(t.elapsed().as_secs_f64() * 1e3);
                    }
                    Ok(latencies)
                })
            })
            .collect();
        barrier.wait();
        let started = Instant::now();
        let mut all = Vec::new();
        for h in handles {
            all.extend(h.join().map_err(|_| anyhow!("a planner thread panicked"))??);
        }
        Ok((all, started.elapsed().as_secs_f64()))
    })?;
    let mut batches: BTreeMap<usize, u64> = BTreeMap::new();
    let mut per_replica = BTreeMap::new();
    let mut busy_s = 0.0;
    let mut frames = 0u64;
    for r in &pool {
        let stats = r.server.stats();
        // The warm-up ran before serving; every pass counted here is a timed query's.
        for (b, n) in &stats.batches {
            *batches.entry(*b).or_default() += n;
            frames += *b as u64 * n;
        }
        per_replica.insert(r.server.replica().id.clone(), stats.served);
        busy_s += stats.busy.as_secs_f64();
    }
    drop(clients);
    for r in pool {
        r.server.stop()?;
    }
    tch::set_num_threads(setup.threads);
    let passes: u64 = batches.values().sum();
    let total_gflop = frames as f64 * setup.gflop;
    // Replicas on one machine compute side by side: their busy time is shared wall time.
    let busy_wall = busy_s / replicas as f64;
    Ok(Case {
        planners,
        replicas,
        max_batch,
        wait_ms: args.wait_ms,
        queries: latencies.len(),
        wall_s: round(wall, 3),
        throughput_qps: round(latencies.len() as f64 / wall, 3),
        latency_ms_median: round(quantile(&latencies, 0.5), 1),
        latency_ms_p99: round(quantile(&latencies, 0.99), 1),
        batches,
        mean_batch: round(frames as f64 / passes.max(1) as f64, 2),
        per_replica,
        percent_of_peak_busy: round(100.0 * total_gflop / busy_wall.max(1e-9) / setup.peak, 1),
        percent_of_peak_wall: round(100.0 * total_gflop / wall.max(1e-9) / setup.peak, 1),
        speedup: 0.0,
        p99_over_single: 0.0,
    })
}
