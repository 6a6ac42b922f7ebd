//! The trained feature merge shared by OS-AGDO and OOAL: the last three DINOv2 blocks (after
//! the final norm) are projected by `lln_linear.{i}` + `lln_norm.{i}` and mixed with
//! softmax(`merge_weight`); the mix goes through `embedder` (`norm` -> `fc1` -> GELU -> `fc2`)
//! and `lln_norm_1` to the dense features (B, 256, 512); the class token of the last block
//! through `linear_cls` gives the CLS feature that gates the decoder.

use super::ModelError;
use super::config::ModelConfig;
use super::dinov2::BlockOutput;
use super::layers::{LayerNorm, Linear, TchResult, Vars};
use tch::nn::Init;
use tch::{Kind, Tensor};

const LN_EPS: f64 = 1e-5;

/// Merge of the last blocks into dense and CLS features.
#[derive(Debug)]
pub struct FeatureMerge {
    lln_linear: Vec<Linear>,
    lln_norm: Vec<LayerNorm>,
    merge_weight: Tensor,
    embedder_norm: LayerNorm,
    embedder_fc1: Linear,
    embedder_fc2: Linear,
    lln_norm_1: LayerNorm,
    linear_cls: Linear,
}

impl FeatureMerge {
    /// Create the variables at the model root (`lln_linear`, `lln_norm`, `merge_weight`,
    /// `embedder`, `lln_norm_1`, `linear_cls`).
    pub fn new(root: &Vars, cfg: &ModelConfig) -> TchResult<Self> {
        let d = cfg.dino.dim;
        let (lin, norm) = (root / "lln_linear", root / "lln_norm");
        let emb = root / "embedder";
        Ok(Self {
            lln_linear: (0..cfg.merge_layers).map(|i| Linear::new(&(&lin / i), d, d)).collect::<TchResult<_>>()?,
            lln_norm: (0..cfg.merge_layers)
                .map(|i| LayerNorm::new(&(&norm / i), d, LN_EPS))
                .collect::<TchResult<_>>()?,
            merge_weight: root.var("merge_weight", &[cfg.merge_layers], Init::Const(1.0 / cfg.merge_layers as f64))?,
            embedder_norm: LayerNorm::new(&(&emb / "norm"), d, LN_EPS)?,
            embedder_fc1: Linear::new(&(&emb / "fc1"), d, cfg.embed_hidden)?,
            embedder_fc2: Linear::new(&(&emb / "fc2"), cfg.embed_hidden, cfg.dim)?,
            lln_norm_1: LayerNorm::new(&(root / "lln_norm_1"), cfg.dim, LN_EPS)?,
            linear_cls: Linear::new(&(root / "linear_cls"), d, cfg.dim)?,
        })
    }

    /// Block outputs (oldest first) -> dense (B, N, C) and CLS (B, C).
    pub fn forward(&self, blocks: &[BlockOutput]) -> Result<(Tensor, Tensor), ModelError> {
        if blocks.len() != self.lln_linear.len() {
            return Err(ModelError::Input(format!(
                "merge expects {} block outputs, got {}",
                self.lln_linear.len(),
                blocks.len()
            )));
        }
        let w = self.merge_weight.f_softmax(0, None::<Kind>)?;
        let mut dense: Option<Tensor> = None;
        for (i, block) in blocks.iter().enumerate() {
            let term = self.lln_norm[i]
                .forward(&self.lln_linear[i].forward(&block.patches)?)?
                .f_mul(&w.f_select(0, i as i64)?)?;
            dense = Some(match dense {
                Some(acc) => acc.f_add(&term)?,
                None => term,
            });
        }
        let dense = dense.ok_or_else(|| ModelError::Input("no block outputs to merge".into()))?;
        let hidden = self.embedder_fc1.forward(&self.embedder_norm.forward(&dense)?)?.f_gelu("none")?;
        let dense = self.lln_norm_1.forward(&self.embedder_fc2.forward(&hidden)?)?;
        let last = blocks.last().ok_or_else(|| ModelError::Input("no block outputs to merge".into()))?;
        let cls = self.linear_cls.forward(&last.cls)?;
        Ok((dense, cls))
    }
}
