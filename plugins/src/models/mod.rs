//! The learned grounding networks of OS-AGDO (IROS 2025, "One-Shot Affordance Grounding of
//! Deformable Objects in Egocentric Organizing Scenes") and OOAL (CVPR 2024, "One-Shot Open
//! Affordance Learning with Foundation Models") in tch, one file per block: DINOv2 ViT
//! (`dinov2`), the three-layer feature merge (`merge`), DefoSEM (`defosem`), the CLIP text
//! transformer (`clip_text`), the CoOp / CoCoOp prompt learners (`prompt`), the CLS-gated
//! decoder and heatmap head (`decoder`), OEKFM (`oekfm`), input preparation (`preprocess`),
//! the CLIP BPE tokens (`tokenizer`) and weight files (`weights`). `network` assembles them
//! into separable stages; `model` owns the `VarStore` the weights live in.
//!
//! Every block has `new(vs_path, cfg)` that creates its variables under the exact PyTorch
//! names, so a published checkpoint converted with `tools/export_checkpoint.py` loads as is.

pub mod clip_text;
pub mod config;
pub mod decoder;
pub mod defosem;
pub mod dinov2;
pub mod flops;
pub mod layers;
pub mod merge;
pub mod model;
pub mod network;
pub mod oekfm;
pub mod preprocess;
pub mod prompt;
pub mod tokenizer;
pub mod weights;

pub use config::{Ablation, DinoConfig, INPUT_SIZE, ModelConfig, ModelKind, TextConfig};
pub use model::GroundingModel;
pub use network::{GroundingNetwork, StageTimes, VisualFeatures};
pub use oekfm::{OekfmInput, OrbParams};

use std::path::PathBuf;

/// Why a model could not be built, loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{path}: {reason}")]
    Read { path: PathBuf, reason: String },
    #[error("{}", describe_mismatch(.missing, .misshaped))]
    WeightsMismatch { missing: Vec<String>, misshaped: Vec<String> },
    #[error("model configuration: {0}")]
    Config(String),
    #[error("prompt `{prompt}`: {reason}")]
    Prompt { prompt: String, reason: String },
    #[error("bad input: {0}")]
    Input(String),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
}

fn describe_mismatch(missing: &[String], misshaped: &[String]) -> String {
    let mut parts = Vec::new();
    if !missing.is_empty() {
        parts.push(format!("{} missing tensor(s): {}", missing.len(), missing.join(", ")));
    }
    if !misshaped.is_empty() {
        parts.push(format!("{} mis-shaped tensor(s): {}", misshaped.len(), misshaped.join(", ")));
    }
    format!("weights do not fit the model: {}", parts.join("; "))
}
