//! `agdo train`: one-shot training of OS-AGDO (IROS 2025) or OOAL (CVPR 2024) on an
//! AGDDO15-layout data set with the released recipe (or `--recipe fixed`), from a weight file,
//! from random weights of a named size, or resumed from a checkpoint. Shows a progress bar
//! with the loss and learning rate, evaluates on the held-out split every `--eval-every`
//! iterations and keeps `best.safetensors` by KLD; checkpoints load in `agdo ground`.

use agdo_plugins::learned::parse_device;
use agdo_plugins::models::{Ablation, ModelKind, OekfmInput, OrbParams};
use agdo_plugins::train::{self, Init, Recipe, TrainEvent, TrainOptions};
use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Args)]
pub struct TrainArgs {
    /// Model to train: os-agdo or ooal.
    #[arg(long)]
    pub plugin: String,
    /// Starting weights: a weight file (tools/export_backbones.py) or random:tiny / random:base.
    #[arg(long, required_unless_present = "resume")]
    pub init: Option<String>,
    /// Data set root in the AGDDO15 layout (e.g. from `agdo synth`).
    #[arg(long)]
    pub data: PathBuf,
    /// Run directory for checkpoints and the log.
    #[arg(long)]
    pub out: PathBuf,
    /// Total iterations (default 20000, or the checkpoint's when resuming).
    #[arg(long)]
    pub iters: Option<u64>,
    /// Evaluate on the test split every this many iterations (0: only at the end).
    #[arg(long, default_value_t = train::DEFAULT_EVAL_EVERY)]
    pub eval_every: u64,
    /// Pause after this iteration (checkpoint written; continue with --resume).
    #[arg(long)]
    pub stop_at: Option<u64>,
    /// published (the released code), fixed (also DefoSEM and Meta-Net; no ground truth fed),
    /// or scratch (for random weights: every variable, backbones included, on the many-shot
    /// split of `agdo synth --world`).
    #[arg(long)]
    pub recipe: Option<Recipe>,
    /// Continue from a checkpoint of an earlier run (its recipe and seed are kept).
    #[arg(long, value_name = "CKPT", conflicts_with = "init")]
    pub resume: Option<PathBuf>,
    /// Seed of the random initialisation, example order and augmentation (default 0).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Compute device: cpu, cuda or cuda:N.
    #[arg(long)]
    pub device: Option<String>,
    /// ORB keypoint budget of OEKFM (600 as in the released training code).
    #[arg(long, default_value_t = OrbParams::default().features)]
    pub orb_features: i32,
    /// What ORB looks at in OEKFM: photo, or released (the normalised input times 255 cast
    /// to uint8, as the released code did).
    #[arg(long, default_value = "photo")]
    pub oekfm_input: OekfmInput,
    /// Skip the evaluation of the starting weights.
    #[arg(long)]
    pub no_initial_eval: bool,
    /// OS-AGDO parts to leave out, for the paper's ablation: a comma list of defosem,
    /// meta-net and oekfm (in training and wherever the result is loaded).
    #[arg(long, value_name = "PARTS")]
    pub without: Option<Ablation>,
}

pub fn run(args: TrainArgs) -> Result<ExitCode> {
    let kind = ModelKind::from_name(&args.plugin)
        .ok_or_else(|| anyhow!("--plugin `{}`: only os-agdo and ooal can be trained", args.plugin))?;
    let init = match (&args.resume, &args.init) {
        (Some(ckpt), _) => Init::Resume(ckpt.clone()),
        (None, Some(text)) => Init::parse(kind, text).map_err(|e| anyhow!("--init: {e}"))?,
        (None, None) => bail!("pass --init WEIGHTS|random:tiny|random:base or --resume CKPT"),
    };
    let mut opts = TrainOptions::new(kind, init, args.data.clone(), args.out.clone());
    opts.iterations = args.iters;
    opts.eval_every = args.eval_every;
    opts.stop_at = args.stop_at;
    opts.recipe = args.recipe;
    opts.seed = args.seed;
    opts.device = parse_device(args.device.as_deref()).map_err(|e| anyhow!("--device: {e}"))?;
    opts.eval_at_start = !args.no_initial_eval;
    opts.orb.features = args.orb_features;
    opts.oekfm_input = args.oekfm_input;
    opts.without = args.without;

    let bar = indicatif::ProgressBar::new(0).with_style(
        indicatif::ProgressStyle::with_template("{bar:36} {pos}/{len} it {msg} [{elapsed_precise} < {eta}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let started = std::time::Instant::now();
    let summary = train::train(&opts, |event| match event {
        TrainEvent::Started { start, total, trainable, parameters, examples } => {
            bar.set_length(total);
            bar.set_position(start);
            bar.reset_eta();
            bar.suspend(|| {
                println!(
                    "{}{} from iteration {start} of {total}: {trainable} trainable tensors ({parameters} values), {examples} training examples",
                    kind.name(),
                    args.without.unwrap_or_default().describe()
                )
            });
        }
        TrainEvent::Step { iter, loss, lr, .. } => {
            bar.set_position(iter);
            bar.set_message(format!("loss {loss:.4} lr {lr:.2e}"));
        }
        TrainEvent::Evaluating { iter, images } => bar.set_message(format!("evaluating iteration {iter} on {images} images")),
        TrainEvent::Evaluated { iter, report, best } => bar.suspend(|| {
            println!(
                "iteration {iter:>6}: KLD {:.4}  SIM {:.4}  NSS {:.4}{}",
                report.mean.kld,
                report.mean.sim,
                report.mean.nss,
                if best { "  (best)" } else { "" }
            )
        }),
    })
    .with_context(|| format!("training {} on {}", kind.name(), args.data.display()))?;
    bar.finish_and_clear();

    let secs = started.elapsed().as_secs_f64();
    let n = summary.losses.len();
    let window = (n / 10).max(1).min(n.max(1));
    let mean = |s: &[f64]| if s.is_empty() { f64::NAN } else { s.iter().sum::<f64>() / s.len() as f64 };
    println!(
        "trained iterations {}..{} of {} in {secs:.1} s ({:.0} ms per iteration)",
        summary.start + 1,
        summary.start + n as u64,
        summary.total,
        1e3 * secs / n.max(1) as f64
    );
    if n > 0 {
        println!(
            "loss: first {window} iterations {:.4}, last {window} {:.4}",
            mean(&summary.losses[..window]),
            mean(&summary.losses[n - window..])
        );
    }
    if let Some(first) = summary.evaluations.iter().find(|e| e.iter == 0) {
        println!("starting weights: KLD {:.4} SIM {:.4} NSS {:.4}", first.mean.kld, first.mean.sim, first.mean.nss);
    }
    if let Some((kld, iter)) = summary.best {
        println!("best: KLD {kld:.4} at iteration {iter}");
    }
    println!("last checkpoint: {}", summary.last_checkpoint.display());
    if let Some(best) = &summary.best_checkpoint {
        println!("best checkpoint: {}", best.display());
    }
    Ok(ExitCode::SUCCESS)
}
