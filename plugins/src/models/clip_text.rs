//! The CLIP ViT-B/16 text transformer (Radford et al. 2021), prefix `aff_text_encoder.`, fed
//! with prompt embeddings as in CoOp's `TextEncoder`: add `positional_embedding`, pre-norm
//! residual blocks with causal multi-head attention (`attn.in_proj_weight`, `out_proj`) and a
//! QuickGELU MLP (`mlp.c_fc`, `mlp.c_proj`), LayerNorm eps 1e-5, `ln_final`, the token at the
//! end-of-text position, times `text_projection`.
//!
//! Because the mask is causal, tokens after the end-of-text position never reach it: the
//! sequence is cut after the last end-of-text position asked for, which gives the same
//! features with a fraction of the work.

use super::ModelError;
use super::config::TextConfig;
use super::layers::{LayerNorm, Linear, TchResult, merge_heads, split_heads};
use tch::nn::{self, Init};
use tch::{Kind, Tensor};

const LN_EPS: f64 = 1e-5;

#[derive(Debug)]
struct ResidualBlock {
    ln_1: LayerNorm,
    in_proj_weight: Tensor,
    in_proj_bias: Tensor,
    out_proj: Linear,
    ln_2: LayerNorm,
    c_fc: Linear,
    c_proj: Linear,
    heads: i64,
}

impl ResidualBlock {
    fn new(vs: &nn::Path, cfg: &TextConfig) -> TchResult<Self> {
        let attn = vs / "attn";
        let bound = 1.0 / (cfg.width as f64).sqrt();
        let mlp = vs / "mlp";
        Ok(Self {
            ln_1: LayerNorm::new(&(vs / "ln_1"), cfg.width, LN_EPS)?,
            in_proj_weight: attn.f_var(
                "in_proj_weight",
                &[3 * cfg.width, cfg.width],
                Init::Uniform { lo: -bound, up: bound },
            )?,
            in_proj_bias: attn.f_var("in_proj_bias", &[3 * cfg.width], Init::Const(0.0))?,
            out_proj: Linear::new(&(&attn / "out_proj"), cfg.width, cfg.width)?,
            ln_2: LayerNorm::new(&(vs / "ln_2"), cfg.width, LN_EPS)?,
            c_fc: Linear::new(&(&mlp / "c_fc"), cfg.width, cfg.mlp)?,
            c_proj: Linear::new(&(&mlp / "c_proj"), cfg.mlp, cfg.width)?,
            heads: cfg.heads,
        })
    }

    fn attention(&self, x: &Tensor, mask: &Tensor) -> TchResult<Tensor> {
        let qkv = x.f_linear(&self.in_proj_weight, Some(&self.in_proj_bias))?.f_chunk(3, -1)?;
        let [q, k, v] = &qkv[..] else {
            return Err(tch::TchError::Shape(format!("in_proj output split into {} parts", qkv.len())));
        };
        let d = x.size()[2] / self.heads;
        let q = split_heads(q, self.heads)?.f_mul_scalar((d as f64).powf(-0.5))?;
        let k = split_heads(k, self.heads)?;
        let v = split_heads(v, self.heads)?;
        let scores = q.f_matmul(&k.f_transpose(-2, -1)?)?.f_add(mask)?;
        let out = scores.f_softmax(-1, None::<Kind>)?.f_matmul(&v)?;
        self.out_proj.forward(&merge_heads(&out)?)
    }

    fn forward(&self, x: &Tensor, mask: &Tensor) -> TchResult<Tensor> {
        let x = x.f_add(&self.attention(&self.ln_1.forward(x)?, mask)?)?;
        let h = self.c_fc.forward(&self.ln_2.forward(&x)?)?;
        let h = h.f_mul(&h.f_mul_scalar(1.702)?.f_sigmoid()?)?;
        x.f_add(&self.c_proj.forward(&h)?)
    }
}

/// The CLIP text transformer over prompt embeddings.
#[derive(Debug)]
pub struct ClipText {
    blocks: Vec<ResidualBlock>,
    positional_embedding: Tensor,
    ln_final: LayerNorm,
    text_projection: Tensor,
    cfg: TextConfig,
}

impl ClipText {
    pub fn new(vs: &nn::Path, cfg: &TextConfig) -> TchResult<Self> {
        let res = vs / "transformer" / "resblocks";
        let blocks = (0..cfg.layers).map(|i| ResidualBlock::new(&(&res / i), cfg)).collect::<TchResult<Vec<_>>>()?;
        let proj_std = (cfg.width as f64).powf(-0.5);
        Ok(Self {
            blocks,
            positional_embedding: vs.f_var(
                "positional_embedding",
                &[cfg.context_length, cfg.width],
                Init::Randn { mean: 0.0, stdev: 0.01 },
            )?,
            ln_final: LayerNorm::new(&(vs / "ln_final"), cfg.width, LN_EPS)?,
            text_projection: vs.f_var(
                "text_projection",
                &[cfg.width, cfg.embed_dim],
                Init::Randn { mean: 0.0, stdev: proj_std },
            )?,
            cfg: cfg.clone(),
        })
    }

    /// Prompt embeddings (K, L, W) and each prompt's end-of-text position -> (K, E).
    pub fn forward(&self, prompts: &Tensor, eot: &[i64]) -> Result<Tensor, ModelError> {
        let size = prompts.size();
        if size.len() != 3 || size[0] != eot.len() as i64 || size[2] != self.cfg.width {
            return Err(ModelError::Input(format!(
                "text transformer expects ({}, L, {}) prompts, got {size:?}",
                eot.len(),
                self.cfg.width
            )));
        }
        let Some(&last) = eot.iter().max() else {
            return Ok(Tensor::f_zeros([0, self.cfg.embed_dim], (prompts.kind(), prompts.device()))?);
        };
        if last >= size[1] || eot.iter().any(|&e| e < 0) {
            return Err(ModelError::Input(format!("end-of-text position {last} outside {} tokens", size[1])));
        }
        let len = last + 1;
        let x = prompts.f_narrow(1, 0, len)?.f_add(&self.positional_embedding.f_narrow(0, 0, len)?)?;
        let mask = Tensor::f_full([len, len], f64::NEG_INFINITY, (x.kind(), x.device()))?.f_triu(1)?;
        let mut x = x;
        for block in &self.blocks {
            x = block.forward(&x, &mask)?;
        }
        let x = self.ln_final.forward(&x)?;
        let pooled = eot
            .iter()
            .enumerate()
            .map(|(k, &e)| x.f_select(0, k as i64)?.f_select(0, e))
            .collect::<TchResult<Vec<_>>>()?;
        Ok(Tensor::f_stack(&pooled, 0)?.f_matmul(&self.text_projection)?)
    }
}
