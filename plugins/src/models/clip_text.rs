//! The CLIP ViT-B/16 text transformer (Radford et al. 2021), prefix `aff_text_encoder.`, fed
//! with prompt embeddings as in CoOp's `TextEncoder`: add `positional_embedding`, pre-norm
//! residual blocks with causal multi-head attention (`attn.in_proj_weight`, `out_proj`; one
//! fused scaled-dot-product call with the causal mask built in) and a
//! QuickGELU MLP (`mlp.c_fc`, `mlp.c_proj`), LayerNorm eps 1e-5, `ln_final`, the token at the
//! end-of-text position, times `text_projection`.
//!
//! Because the mask is causal, tokens after the end-of-text position never reach it: the
//! sequence is cut after the last end-of-text position asked for, which gives the same
//! features with a fraction of the work.

use super::ModelError;
use super::config::TextConfig;
use super::layers::{LayerNorm, Linear, TchResult, Vars};
use tch::Tensor;
use tch::nn::Init;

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
    fn new(vs: &Vars, cfg: &TextConfig) -> TchResult<Self> {
        let attn = vs / "attn";
        let bound = 1.0 / (cfg.width as f64).sqrt();
        let mlp = vs / "mlp";
        Ok(Self {
            ln_1: LayerNorm::new(&(vs / "ln_1"), cfg.width, LN_EPS)?,
            in_proj_weight: attn.var(
                "in_proj_weight",
                &[3 * cfg.width, cfg.width],
                Init::Uniform { lo: -bound, up: bound },
            )?,
            in_proj_bias: attn.var("in_proj_bias", &[3 * cfg.width], Init::Const(0.0))?,
            out_proj: Linear::new(&(&attn / "out_proj"), cfg.width, cfg.width)?,
            ln_2: LayerNorm::new(&(vs / "ln_2"), cfg.width, LN_EPS)?,
            c_fc: Linear::new(&(&mlp / "c_fc"), cfg.width, cfg.mlp)?,
            c_proj: Linear::new(&(&mlp / "c_proj"), cfg.mlp, cfg.width)?,
            heads: cfg.heads,
        })
    }

    /// Causal multi-head attention as one fused scaled-dot-product call.
    fn attention(&self, x: &Tensor) -> TchResult<Tensor> {
        let size = x.size();
        let (k, l, w) = (size[0], size[1], size[2]);
        let d = w / self.heads;
        let qkv = x
            .f_linear(&self.in_proj_weight, Some(&self.in_proj_bias))?
            .f_reshape([k, l, 3, self.heads, d])?
            .f_permute([2, 0, 3, 1, 4])?;
        let (q, key, v) = (qkv.f_select(0, 0)?, qkv.f_select(0, 1)?, qkv.f_select(0, 2)?);
        let scale = (d as f64).powf(-0.5);
        let out = Tensor::f_scaled_dot_product_attention(&q, &key, &v, None::<Tensor>, 0.0, true, scale, false)?;
        self.out_proj.forward(&out.f_transpose(1, 2)?.f_reshape([k, l, w])?)
    }

    fn forward(&self, x: &Tensor) -> TchResult<Tensor> {
        let x = x.f_add(&self.attention(&self.ln_1.forward(x)?)?)?;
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
    pub fn new(vs: &Vars, cfg: &TextConfig) -> TchResult<Self> {
        let res = vs / "transformer" / "resblocks";
        let blocks = (0..cfg.layers).map(|i| ResidualBlock::new(&(&res / i), cfg)).collect::<TchResult<Vec<_>>>()?;
        let proj_std = (cfg.width as f64).powf(-0.5);
        Ok(Self {
            blocks,
            positional_embedding: vs.var(
                "positional_embedding",
                &[cfg.context_length, cfg.width],
                Init::Randn { mean: 0.0, stdev: 0.01 },
            )?,
            ln_final: LayerNorm::new(&(vs / "ln_final"), cfg.width, LN_EPS)?,
            text_projection: vs.var(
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
        let mut x = x;
        for block in &self.blocks {
            x = block.forward(&x)?;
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
