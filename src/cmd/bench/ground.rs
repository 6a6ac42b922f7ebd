//! `agdo bench ground`: how fast and how big the learned grounding models are on this machine.
//! It takes a weight file or makes random weights of the real names and shapes (`--size
//! base|tiny`), names the CPU and the instruction set libtorch dispatches to, measures the
//! matrix-product peak of each precision on it (the best of square products up to 2048^3 and
//! ViT-B layer shapes, see `measure::matmul_peak`), then loads each
//! precision in a child process of its own (load time, peak RSS by getrusage) and grounds
//! `--steps` steps per prompt count, each on a new 640x480 frame so that the visual pass runs
//! every time. It reports the median and p90 step, the per-stage medians, the GFLOP of the step
//! and the percentage of the peak reached (never above 100: where a model step runs faster
//! than every probe, the peak is that step's rate and the report says so). `--precision auto`
//! (the default) times the precision `auto` takes on this CPU. With `--reference`, the PyTorch reference of
//! `tools/reference/` runs the same weights and frames the way the released code does (fp32
//! eager, one forward giving every affordance) with the same thread count: the ratio to it and
//! the parity of the raw maps of the first frame (fp32 max abs difference, bf16 SIM) are added.

pub(super) mod measure;

use agdo_core::{Affordance, Heatmap, Precision, PrecisionChoice, metrics};
use agdo_plugins::models::config::ModelConfig;
use agdo_plugins::models::tokenizer::ClipTokenizer;
use agdo_plugins::models::weights::WeightFile;
use agdo_plugins::models::{GroundingModel, ModelKind, StageTimes, flops};
use agdo_plugins::tch::{self, Device, Kind};
use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use measure::{ChildPlan, ChildReport, median_p90};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};

#[derive(Args, Debug)]
pub struct GroundBenchArgs {
    /// Size of the random weights: base (DINOv2 ViT-B/14 + CLIP ViT-B/16 text) or tiny.
    #[arg(long, default_value = "base")]
    pub size: String,
    /// Model: os-agdo or ooal.
    #[arg(long, default_value = "os-agdo")]
    pub model: String,
    /// Time this weight file instead of random weights.
    #[arg(long, conflicts_with = "size")]
    pub weights: Option<PathBuf>,
    /// Keep the random weights in this file (else a temporary file, removed at the end).
    #[arg(long, value_name = "FILE")]
    pub keep_weights: Option<PathBuf>,
    /// Precisions to time, comma-separated: auto (what `--precision auto` takes on this
    /// CPU), fp32, bf16.
    #[arg(long, value_delimiter = ',', default_value = "auto")]
    pub precision: Vec<PrecisionChoice>,
    /// Prompt counts to time, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,15")]
    pub prompts: Vec<usize>,
    /// Timed steps per case.
    #[arg(long, default_value_t = 20)]
    pub steps: usize,
    /// Untimed steps before each case.
    #[arg(long, default_value_t = 3)]
    pub warmup: usize,
    /// libtorch threads (default: libtorch's choice, the physical cores).
    #[arg(long)]
    pub threads: Option<i32>,
    /// Also run the PyTorch reference on the same weights and frames.
    #[arg(long)]
    pub reference: bool,
    /// Skip the OEKFM refinement (OS-AGDO).
    #[arg(long)]
    pub no_oekfm: bool,
    /// What ORB looks at in OEKFM: photo or released.
    #[arg(long)]
    pub oekfm_input: Option<String>,
    /// Write the results here as JSON.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Internal: measure this precision in this process and print the report as JSON.
    #[arg(long, hide = true, requires = "weights")]
    pub child: Option<Precision>,
    /// Internal: the frames file of a child.
    #[arg(long, hide = true)]
    pub frames: Option<PathBuf>,
    /// Internal: where a child writes the raw maps of frame 0.
    #[arg(long, hide = true)]
    pub heatmaps_out: Option<PathBuf>,
}

/// One precision and prompt count.
#[derive(Debug, Serialize)]
struct Case {
    precision: Precision,
    prompts: usize,
    step_ms_median: f64,
    step_ms_p90: f64,
    gflop: f64,
    percent_of_peak: f64,
    ratio_to_reference: Option<f64>,
    stages_ms: StageTimes,
}

#[derive(Debug, Serialize)]
struct PrecisionLoad {
    load_ms: f64,
    peak_rss_mb: f64,
    first_step_ms: f64,
}

#[derive(Debug, Serialize)]
struct Parity {
    /// Largest absolute difference of any raw map value from the reference's.
    max_abs_diff: f64,
    /// SIM of each raw map against the reference's: the smallest and the mean.
    sim_min: f64,
    sim_mean: f64,
}

#[derive(Debug, Serialize)]
struct Report {
    size: String,
    model: String,
    weights: String,
    threads: i32,
    steps: usize,
    /// The largest load time and peak RSS over the precisions (each in `precisions`).
    load_ms: f64,
    peak_rss_mb: f64,
    precisions: BTreeMap<String, PrecisionLoad>,
    /// The CPU, the instruction set libtorch dispatches to, and whether bf16 is native.
    cpu: agdo_plugins::cpu::CpuInfo,
    /// What `--precision auto` takes on this CPU, and why.
    precision_auto: String,
    matmul_peak_gflops: BTreeMap<String, f64>,
    /// What each peak is: the probe product that reached it, or `model step` where a step of
    /// the model ran faster than every probe.
    peak_source: BTreeMap<String, String>,
    peak_probes: BTreeMap<String, Vec<(String, f64)>>,
    reference_ms_median: Option<f64>,
    reference_ms_p90: Option<f64>,
    reference_gflop: f64,
    parity: BTreeMap<String, Parity>,
    cases: Vec<Case>,
}

fn precision_name(p: Precision) -> &'static str {
    p.name()
}

pub(super) fn model_kind(name: &str) -> Result<ModelKind> {
    ModelKind::from_name(name).ok_or_else(|| anyhow!("--model `{name}`: expected os-agdo or ooal"))
}

pub fn run(args: GroundBenchArgs) -> Result<ExitCode> {
    if let Some(t) = args.threads {
        if t < 1 {
            bail!("--threads must be at least 1");
        }
        tch::set_num_threads(t);
    }
    let kind = model_kind(&args.model)?;
    if let Some(precision) = args.child {
        let (Some(weights), Some(frames)) = (&args.weights, &args.frames) else {
            bail!("a benchmark child needs --weights and --frames");
        };
        let plan = ChildPlan {
            kind,
            weights,
            precision,
            frames,
            prompts: &args.prompts,
            steps: args.steps,
            warmup: args.warmup,
            no_oekfm: args.no_oekfm,
            oekfm_input: args.oekfm_input.as_deref(),
            heatmaps_out: args.heatmaps_out.as_deref(),
        };
        let report = measure::run_child(&plan)?;
        println!("{}", serde_json::to_string(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    if args.steps == 0 || args.prompts.is_empty() || args.precision.is_empty() {
        bail!("--steps, --prompts and --precision must not be empty");
    }
    let threads = tch::get_num_threads();
    let work = tempfile::tempdir().context("creating a temporary folder")?;
    let weights = match &args.weights {
        Some(w) => w.clone(),
        None => make_random_weights(kind, &args.size, args.keep_weights.as_deref(), work.path())?,
    };
    let file = WeightFile::open(&weights)?;
    let cfg = ModelConfig::from_shapes(file.kind()?, &file.shapes(), file.metadata())?;
    if cfg.kind != kind {
        bail!("{} holds a `{}` model, not `{}`", weights.display(), cfg.kind.name(), kind.name());
    }
    let tokenizer = ClipTokenizer::new();
    let vocabulary = file
        .affordances()?
        .iter()
        .map(|a| Affordance::new(a).with_context(|| format!("affordance `{a}` of {}", weights.display())))
        .collect::<Result<Vec<_>>>()?;
    let eot_of = |prompts: &[Affordance]| -> Result<Vec<i64>> {
        prompts.iter().map(|a| Ok(tokenizer.eot_position(a.as_str(), cfg.n_ctx, cfg.text.context_length)?)).collect()
    };
    let frames = work.path().join("frames.safetensors");
    measure::write_frames(&frames, args.warmup + args.steps + 1)?;

    let cpu = agdo_plugins::cpu::this_cpu().clone();
    let auto = cpu.resolve(PrecisionChoice::Auto);
    eprintln!("cpu: {}", cpu.describe());
    let mut precisions_timed: Vec<Precision> = Vec::new();
    for choice in &args.precision {
        let p = choice.fixed().unwrap_or(auto.precision);
        if !precisions_timed.contains(&p) {
            precisions_timed.push(p);
        }
    }
    let mut peaks = BTreeMap::new();
    let mut peak_source = BTreeMap::new();
    let mut peak_probes = BTreeMap::new();
    for (name, k) in [("fp32", Kind::Float), ("bf16", Kind::BFloat16)] {
        let peak = measure::matmul_peak(k)?;
        eprintln!("{name} matrix-product peak on {threads} thread(s): {:.1} GFLOP/s ({})", peak.gflops, peak.probe);
        peaks.insert(name.to_owned(), peak.gflops);
        peak_source.insert(name.to_owned(), peak.probe);
        peak_probes.insert(name.to_owned(), peak.probes);
    }

    let mut children = Vec::new();
    for &precision in &precisions_timed {
        eprintln!("timing {} {} ...", kind.name(), precision_name(precision));
        let parity_out =
            args.reference.then(|| work.path().join(format!("raw_{}.safetensors", precision_name(precision))));
        children.push((spawn_child(&args, &weights, &frames, precision, threads, parity_out.as_deref())?, parity_out));
    }
    let reference = if args.reference {
        eprintln!("timing the PyTorch reference ...");
        Some(run_reference(&weights, &frames, threads, &args, &work.path().join("reference")))
    } else {
        None
    };
    let reference = reference.transpose()?;

    let mut cases: Vec<Case> = Vec::new();
    let mut precisions = BTreeMap::new();
    let mut parity = BTreeMap::new();
    for (child, parity_out) in &children {
        let name = precision_name(child.precision);
        precisions.insert(
            name.to_owned(),
            PrecisionLoad {
                load_ms: child.load_ms,
                peak_rss_mb: child.peak_rss_mb,
                first_step_ms: child.first_step_ms,
            },
        );
        for c in &child.cases {
            let (median, p90) = median_p90(&c.step_ms);
            let gflop = flops::step_flops(&cfg, &eot_of(&measure::case_prompts(&vocabulary, c.prompts))?).total;
            cases.push(Case {
                precision: child.precision,
                prompts: c.prompts,
                step_ms_median: median,
                step_ms_p90: p90,
                gflop,
                // The rate for now (GFLOP/s); a percentage of the peak once every case is in.
                percent_of_peak: gflop / (median * 1e-3),
                ratio_to_reference: reference.as_ref().map(|r| median / r.median),
                stages_ms: c.stages_ms,
            });
        }
        if let (Some(r), Some(path)) = (&reference, parity_out) {
            parity.insert(name.to_owned(), compare_maps(&measure::read_raw(path)?, &r.maps)?);
        }
    }
    // A step faster than every probe is the peak of its precision.
    for c in &cases {
        let name = precision_name(c.precision);
        if let Some(peak) = peaks.get_mut(name)
            && c.percent_of_peak > *peak
        {
            eprintln!(
                "note: the {name} model step ({} prompts) ran at {:.1} GFLOP/s, faster than every probe ({:.1}); \
                 it is the {name} peak",
                c.prompts, c.percent_of_peak, *peak
            );
            *peak = c.percent_of_peak;
            peak_source.insert(name.to_owned(), format!("model step, {} prompts", c.prompts));
        }
    }
    for c in &mut cases {
        c.percent_of_peak = 100.0 * c.percent_of_peak / peaks[precision_name(c.precision)];
    }
    let report = Report {
        size: if args.weights.is_some() { "file".into() } else { args.size.clone() },
        model: kind.name().to_owned(),
        weights: weights.display().to_string(),
        threads,
        steps: args.steps,
        load_ms: children.iter().map(|(c, _)| c.load_ms).fold(0.0, f64::max),
        peak_rss_mb: children.iter().map(|(c, _)| c.peak_rss_mb).fold(0.0, f64::max),
        precisions,
        precision_auto: format!("{} ({})", auto.precision, auto.reason),
        cpu,
        matmul_peak_gflops: peaks,
        peak_source,
        peak_probes,
        reference_ms_median: reference.as_ref().map(|r| r.median),
        reference_ms_p90: reference.as_ref().map(|r| r.p90),
        reference_gflop: flops::released_flops(&cfg).total,
        parity,
        cases,
    };
    print_report(&report);
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(ExitCode::SUCCESS)
}

/// Random weights of the named size, saved where they are kept or in `work`.
pub(super) fn make_random_weights(kind: ModelKind, size: &str, keep: Option<&Path>, work: &Path) -> Result<PathBuf> {
    let cfg = match size {
        "base" => ModelConfig::base(kind),
        "tiny" => ModelConfig::tiny(kind),
        other => bail!("--size `{other}`: expected base or tiny"),
    };
    let path = keep.map_or_else(|| work.join("random.safetensors"), Path::to_owned);
    let started = std::time::Instant::now();
    let names: Vec<String> = agdo_core::vocab::AGDDO15_AFFORDANCES.iter().map(|s| (*s).to_owned()).collect();
    GroundingModel::random(&cfg, &names, Device::Cpu, 0)?.save(&path)?;
    let mb = std::fs::metadata(&path).map(|m| m.len() as f64 / 1e6).unwrap_or(0.0);
    eprintln!("random {size} weights: {} ({mb:.0} MB) in {:.1} s", path.display(), started.elapsed().as_secs_f64());
    Ok(path)
}

/// Run one precision in a child process of this binary and read its report.
fn spawn_child(
    args: &GroundBenchArgs,
    weights: &Path,
    frames: &Path,
    precision: Precision,
    threads: i32,
    heatmaps_out: Option<&Path>,
) -> Result<ChildReport> {
    let exe = std::env::current_exe().context("locating the agdo binary")?;
    let list = |v: &[usize]| v.iter().map(usize::to_string).collect::<Vec<_>>().join(",");
    let mut cmd = Command::new(exe);
    cmd.args(["bench", "ground", "--model", &args.model, "--child", precision_name(precision)])
        .arg("--weights")
        .arg(weights)
        .arg("--frames")
        .arg(frames)
        .args(["--prompts", &list(&args.prompts), "--steps", &args.steps.to_string()])
        .args(["--warmup", &args.warmup.to_string(), "--threads", &threads.to_string()])
        .stderr(Stdio::inherit());
    if args.no_oekfm {
        cmd.arg("--no-oekfm");
    }
    if let Some(mode) = &args.oekfm_input {
        cmd.args(["--oekfm-input", mode]);
    }
    if let Some(path) = heatmaps_out {
        cmd.arg("--heatmaps-out").arg(path);
    }
    let out = cmd.output().context("running a benchmark child")?;
    if !out.status.success() {
        bail!("the {} benchmark child failed ({})", precision_name(precision), out.status);
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().unwrap_or_default();
    serde_json::from_str(line).with_context(|| format!("reading the child's report `{line}`"))
}

struct Reference {
    median: f64,
    p90: f64,
    maps: Vec<Heatmap>,
}

#[derive(serde::Deserialize)]
struct ReferenceJson {
    step_ms: Vec<f64>,
}

/// The PyTorch reference on the same weights and frames, in a subprocess.
fn run_reference(weights: &Path, frames: &Path, threads: i32, args: &GroundBenchArgs, out: &Path) -> Result<Reference> {
    let python =
        std::env::var_os("AGDO_PYTHON").map_or_else(|| PathBuf::from("/var/cache/agdo/venv/bin/python"), PathBuf::from);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/reference/bench.py");
    let (json, maps) = (out.with_extension("json"), out.with_extension("safetensors"));
    let status = Command::new(&python)
        .arg(&script)
        .arg("--weights")
        .arg(weights)
        .arg("--frames")
        .arg(frames)
        .args(["--threads", &threads.to_string(), "--steps", &args.steps.to_string()])
        .args(["--warmup", &args.warmup.to_string()])
        .arg("--json")
        .arg(&json)
        .arg("--heatmaps")
        .arg(&maps)
        .stdout(Stdio::inherit())
        .stderr(Stdio::inherit())
        .status()
        .with_context(|| format!("running {} {}", python.display(), script.display()))?;
    if !status.success() {
        bail!("the PyTorch reference failed ({status})");
    }
    let text = std::fs::read_to_string(&json).with_context(|| format!("reading {}", json.display()))?;
    let parsed: ReferenceJson = serde_json::from_str(&text)?;
    let (median, p90) = median_p90(&parsed.step_ms);
    Ok(Reference { median, p90, maps: measure::read_raw(&maps)? })
}

fn compare_maps(ours: &[Heatmap], reference: &[Heatmap]) -> Result<Parity> {
    if ours.len() != reference.len() {
        bail!("{} maps against {} of the reference", ours.len(), reference.len());
    }
    let mut max_abs_diff = 0.0f64;
    let mut sims = Vec::new();
    for (a, b) in ours.iter().zip(reference) {
        for (x, y) in a.data().iter().zip(b.data()) {
            max_abs_diff = max_abs_diff.max(f64::from((x - y).abs()));
        }
        // Both maps min-max normalised as predictions are, then SIM of their distributions.
        let prep = |h: &Heatmap| {
            let d: Vec<f64> = h.data().iter().map(|&v| f64::from(v)).collect();
            metrics::prepare_prediction(&d, h.width(), h.height())
        };
        sims.push(metrics::evaluate_prepared(&prep(a)?, &prep(b)?)?.sim);
    }
    let sim_min = sims.iter().copied().fold(f64::INFINITY, f64::min);
    let sim_mean = sims.iter().sum::<f64>() / sims.len().max(1) as f64;
    Ok(Parity { max_abs_diff, sim_min, sim_mean })
}

fn print_report(r: &Report) {
    println!("{} {} ({}), {} thread(s), {} steps per case", r.model, r.size, r.weights, r.threads, r.steps);
    println!("cpu: {}", r.cpu.describe());
    println!("precision auto: {}", r.precision_auto);
    for (name, gflops) in &r.matmul_peak_gflops {
        let source = r.peak_source.get(name).map(String::as_str).unwrap_or("-");
        println!("{name} peak: {gflops:.1} GFLOP/s ({source})");
    }
    for (name, p) in &r.precisions {
        println!(
            "{name}: load {:.0} ms, first step {:.0} ms, peak RSS {:.0} MB",
            p.load_ms, p.first_step_ms, p.peak_rss_mb
        );
    }
    if let Some(m) = r.reference_ms_median {
        println!("reference (fp32 eager, all affordances, {:.1} GFLOP): median {m:.1} ms", r.reference_gflop);
    }
    println!(
        "{:<6} {:>7} {:>9} {:>9} {:>7} {:>8} {:>9}",
        "", "prompts", "median ms", "p90 ms", "GFLOP", "% peak", "x ref"
    );
    for c in &r.cases {
        let ratio = c.ratio_to_reference.map_or_else(|| "-".to_owned(), |x| format!("{x:.3}"));
        println!(
            "{:<6} {:>7} {:>9.1} {:>9.1} {:>7.1} {:>8.1} {:>9}",
            precision_name(c.precision),
            c.prompts,
            c.step_ms_median,
            c.step_ms_p90,
            c.gflop,
            c.percent_of_peak,
            ratio
        );
    }
    println!("stage medians (ms):");
    for c in &r.cases {
        let stages: Vec<String> =
            c.stages_ms.named().iter().filter(|(_, v)| *v > 0.0).map(|(n, v)| format!("{n} {v:.1}")).collect();
        println!("  {} x{}: {}", precision_name(c.precision), c.prompts, stages.join(", "));
    }
    for (name, p) in &r.parity {
        println!(
            "parity {name} vs reference (raw maps of frame 0): max abs diff {:.2e}, SIM min {:.5}, mean {:.5}",
            p.max_abs_diff, p.sim_min, p.sim_mean
        );
    }
}
