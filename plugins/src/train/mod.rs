//! One-shot training of OS-AGDO (IROS 2025) and OOAL (CVPR 2024) with the released recipe:
//! one example per object category (`one-shot-seen/`), 256 resize, 224 random crop and
//! horizontal flip (`augment`), binary cross-entropy between all K heatmaps (after OEKFM for
//! OS-AGDO) and label / 255, SGD with Nesterov momentum, weight decay and a cosine schedule
//! over all iterations (`optim`), batch 1, evaluation on the held-out test split every K
//! iterations keeping the best checkpoint by KLD, and resumable safetensors checkpoints
//! (`checkpoint`) that `agdo ground` loads as they are.
//!
//! Any recipe can leave parts of OS-AGDO out (`TrainOptions::without`: DefoSEM, the Meta-Net,
//! OEKFM), for the paper's ablation; the trained file keeps that in its metadata.
//!
//! Three recipes:
//! - `published` trains the upstream trainable set only (DefoSEM and the Meta-Net keep their
//!   initialisation, because their names miss the list) and feeds the ground truth to DefoSEM
//!   at train time, as the released code does (the augmented maps in [0, 1], the same
//!   label / 255 the loss compares with);
//! - `fixed` trains DefoSEM and the Meta-Net too and feeds DefoSEM zeros, as at test time;
//! - `scratch` is for random weights, where a frozen backbone has learned nothing to build on:
//!   every variable trains (backbones included), DefoSEM gets zeros, and the examples are the
//!   many-shot split (`many-shot-seen/`, e.g. from `agdo synth --world`), since one image per
//!   category cannot teach a backbone to see.

pub mod augment;
pub mod checkpoint;
pub mod optim;
mod trainer;

pub use trainer::{Batch, batch_loss, train, train_step, trainable_params};

use crate::models::model::TRAINABLE_PREFIXES;
use crate::models::{Ablation, ModelConfig, ModelError, ModelKind, OekfmInput, OrbParams};
use agdo_core::eval::{EvalError, EvalReport, GroupScore};
use std::path::PathBuf;

/// Iterations of the released code (the paper reports 10k).
pub const DEFAULT_ITERATIONS: u64 = 20_000;
/// Evaluation period of the released code.
pub const DEFAULT_EVAL_EVERY: u64 = 2_000;
/// Extra name prefixes the `fixed` recipe trains.
pub const FIXED_EXTRA_PREFIXES: [&str; 2] = ["sem.", "prompt_learner.meta_net."];
/// File names inside a run directory.
pub const LAST_CHECKPOINT: &str = "last.safetensors";
pub const BEST_CHECKPOINT: &str = "best.safetensors";
pub const LOG_FILE: &str = "train_log.jsonl";
/// Every iteration's loss (`iter,loss` lines, appended across resumed legs).
pub const LOSS_FILE: &str = "loss.csv";
/// The loss curve, redrawn at every evaluation.
pub const LOSS_CURVE: &str = "loss.svg";

/// Why training failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Dataset(#[from] agdo_core::dataset::DatasetError),
    #[error("evaluation: {0}")]
    Eval(#[from] EvalError),
    #[error("grounding plugin: {0}")]
    Plugin(#[from] agdo_core::GroundingError),
    #[error("checkpoint {path}: {reason}")]
    Checkpoint { path: PathBuf, reason: String },
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error("training options: {0}")]
    Options(String),
    #[error("iteration {iter}: the loss is not finite ({loss})")]
    NonFiniteLoss { iter: u64, loss: f64 },
}

impl From<tch::TchError> for TrainError {
    fn from(e: tch::TchError) -> Self {
        Self::Model(ModelError::Torch(e))
    }
}

/// Which variables train and what DefoSEM sees at train time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Recipe {
    /// The released code: upstream trainable set, ground truth fed to DefoSEM.
    #[default]
    Published,
    /// Also DefoSEM and the Meta-Net; DefoSEM gets zeros as at test time.
    Fixed,
    /// Everything, backbones included, on the many-shot split; DefoSEM gets zeros.
    Scratch,
}

impl Recipe {
    pub fn name(self) -> &'static str {
        match self {
            Self::Published => "published",
            Self::Fixed => "fixed",
            Self::Scratch => "scratch",
        }
    }

    /// Name prefixes of the variables that train.
    pub fn trainable_prefixes(self) -> Vec<&'static str> {
        match self {
            Self::Published => TRAINABLE_PREFIXES.to_vec(),
            Self::Fixed => TRAINABLE_PREFIXES.iter().chain(&FIXED_EXTRA_PREFIXES).copied().collect(),
            // Every name starts with the empty prefix.
            Self::Scratch => vec![""],
        }
    }

    /// Whether the examples are the many-shot split (else the one-shot split).
    pub fn many_shot(self) -> bool {
        self == Self::Scratch
    }

    /// Whether DefoSEM is fed the ground-truth maps during training.
    pub fn feeds_ground_truth(self) -> bool {
        self == Self::Published
    }
}

impl std::str::FromStr for Recipe {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "published" => Ok(Self::Published),
            "fixed" => Ok(Self::Fixed),
            "scratch" => Ok(Self::Scratch),
            other => Err(format!("unknown recipe `{other}` (expected published, fixed or scratch)")),
        }
    }
}

/// Where the starting weights come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Init {
    /// A weight file (e.g. from `tools/export_backbones.py`).
    Weights(PathBuf),
    /// Random weights of a named size (`tiny` or `base`).
    Random(ModelConfig),
    /// Continue a checkpoint of an earlier run.
    Resume(PathBuf),
}

impl Init {
    /// Parse `--init`: `random:tiny`, `random:base` or a weight file.
    pub fn parse(kind: ModelKind, text: &str) -> Result<Self, String> {
        match text.strip_prefix("random:") {
            Some("tiny") => Ok(Self::Random(ModelConfig::tiny(kind))),
            Some("base") => Ok(Self::Random(ModelConfig::base(kind))),
            Some(other) => {
                Err(format!("unknown model size `{other}` in `{text}` (expected random:tiny or random:base)"))
            }
            None => Ok(Self::Weights(PathBuf::from(text))),
        }
    }
}

/// Everything a run needs.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub kind: ModelKind,
    pub init: Init,
    /// Data set root in the AGDDO15 layout.
    pub data: PathBuf,
    /// Run directory (checkpoints, log).
    pub out: PathBuf,
    /// Total iterations (`None`: the checkpoint's when resuming, else [`DEFAULT_ITERATIONS`]).
    pub iterations: Option<u64>,
    /// Evaluate every this many iterations (0: only at the end).
    pub eval_every: u64,
    /// Pause after this iteration (a checkpoint is written and evaluated; resume later).
    pub stop_at: Option<u64>,
    /// `None` when resuming takes the checkpoint's recipe.
    pub recipe: Option<Recipe>,
    /// `None` when resuming takes the checkpoint's seed; else 0.
    pub seed: Option<u64>,
    pub device: tch::Device,
    /// Evaluate the starting weights before the first iteration (not when resuming).
    pub eval_at_start: bool,
    pub orb: OrbParams,
    /// What ORB looks at in OEKFM, in training and in the evaluations.
    pub oekfm_input: OekfmInput,
    /// Parts of OS-AGDO to leave out (the paper's ablation); `None` when resuming takes the
    /// checkpoint's, else none.
    pub without: Option<Ablation>,
}

impl TrainOptions {
    /// Options with the recipe's defaults.
    pub fn new(kind: ModelKind, init: Init, data: PathBuf, out: PathBuf) -> Self {
        Self {
            kind,
            init,
            data,
            out,
            iterations: None,
            eval_every: DEFAULT_EVAL_EVERY,
            stop_at: None,
            recipe: None,
            seed: None,
            device: tch::Device::Cpu,
            eval_at_start: true,
            orb: OrbParams::default(),
            oekfm_input: OekfmInput::Photo,
            without: None,
        }
    }
}

/// What the training loop reports as it goes.
#[derive(Debug)]
pub enum TrainEvent<'a> {
    /// The run starts (or resumes) after iteration `start` of `total`.
    Started { start: u64, total: u64, trainable: usize, parameters: i64, examples: usize },
    /// One iteration done.
    Step { iter: u64, total: u64, loss: f64, lr: f64 },
    /// An evaluation starts at iteration `iter`.
    Evaluating { iter: u64, images: usize },
    /// An evaluation finished; `best` when it improved the best KLD.
    Evaluated { iter: u64, report: &'a EvalReport, best: bool },
}

/// One evaluation of a run.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EvalPoint {
    pub iter: u64,
    pub lr: f64,
    /// Mean training loss since the previous evaluation.
    pub train_loss: Option<f64>,
    pub mean: GroupScore,
    pub best: bool,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    pub run_dir: PathBuf,
    pub start: u64,
    pub total: u64,
    /// The loss of every iteration run now, in order.
    pub losses: Vec<f64>,
    pub evaluations: Vec<EvalPoint>,
    /// Best KLD and its iteration (over this and earlier legs of the run).
    pub best: Option<(f64, u64)>,
    pub last_checkpoint: PathBuf,
    pub best_checkpoint: Option<PathBuf>,
}
