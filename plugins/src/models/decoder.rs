//! The CLS-guided decoder and heatmap head shared by OS-AGDO and OOAL, prefix
//! `seg_decoder.decoder.layers.{i}`. Text features are the queries, the dense features the
//! memory; in each layer the cross-attention map A = softmax(q k^T / sqrt(d)) is multiplied
//! (no renormalisation) by the CLS gate g = sigmoid(mean over heads of cls_h k_h^T / sqrt(d)),
//! where cls_h is the CLS feature split into heads; then `multihead_attn.proj`,
//! `norm2(tgt + out)`, `norm3(tgt + linear2(relu(linear1(tgt))))`. `self_attn.*` and `norm1.*`
//! are stored but never used. Each query is independent of the others, so asking for one
//! affordance gives exactly the map the full pass gives for it.
//!
//! Head: logits = out @ dense^T / sqrt(C), sigmoid, (16, 16) grid, bilinear resize to
//! 224x224 (align_corners false): the raw heatmap, values in (0, 1).

use super::ModelError;
use super::config::{INPUT_SIZE, ModelConfig};
use super::layers::{LayerNorm, Linear, TchResult, Vars, merge_heads, split_heads};
use tch::nn::Init;
use tch::{Kind, Tensor};

const LN_EPS: f64 = 1e-5;

#[derive(Debug)]
struct ClsGuidedAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    proj: Linear,
    heads: i64,
}

impl ClsGuidedAttention {
    fn forward(&self, query: &Tensor, memory: &Tensor, cls: &Tensor) -> TchResult<Tensor> {
        let c = query.size()[2];
        let scale = ((c / self.heads) as f64).powf(-0.5);
        let q = split_heads(&self.q.forward(query)?, self.heads)?;
        let k = split_heads(&self.k.forward(memory)?, self.heads)?;
        let v = split_heads(&self.v.forward(memory)?, self.heads)?;
        let kt = k.f_transpose(-2, -1)?;
        let attn = q.f_matmul(&kt)?.f_mul_scalar(scale)?.f_softmax(-1, None::<Kind>)?;
        let cls_h = split_heads(&cls.f_unsqueeze(1)?, self.heads)?;
        let gate =
            cls_h.f_matmul(&kt)?.f_mul_scalar(scale)?.f_mean_dim([1i64].as_slice(), true, None::<Kind>)?.f_sigmoid()?;
        let out = gate.f_mul(&attn)?.f_matmul(&v)?;
        self.proj.forward(&merge_heads(&out)?)
    }
}

#[derive(Debug)]
struct DecoderLayer {
    attn: ClsGuidedAttention,
    linear1: Linear,
    linear2: Linear,
    norm2: LayerNorm,
    norm3: LayerNorm,
}

impl DecoderLayer {
    fn new(vs: &Vars, cfg: &ModelConfig, unused_tensors: bool) -> TchResult<Self> {
        let c = cfg.dim;
        let a = vs / "multihead_attn";
        if unused_tensors {
            let sa = vs / "self_attn";
            let _ = sa.var("in_proj_weight", &[3 * c, c], Init::Randn { mean: 0.0, stdev: 0.02 })?;
            let _ = sa.var("in_proj_bias", &[3 * c], Init::Const(0.0))?;
            Linear::new(&(&sa / "out_proj"), c, c)?;
            LayerNorm::new(&(vs / "norm1"), c, LN_EPS)?;
        }
        Ok(Self {
            attn: ClsGuidedAttention {
                q: Linear::new(&(&a / "q"), c, c)?,
                k: Linear::new(&(&a / "k"), c, c)?,
                v: Linear::new(&(&a / "v"), c, c)?,
                proj: Linear::new(&(&a / "proj"), c, c)?,
                heads: cfg.decoder_heads,
            },
            linear1: Linear::new(&(vs / "linear1"), c, cfg.decoder_ffn)?,
            linear2: Linear::new(&(vs / "linear2"), cfg.decoder_ffn, c)?,
            norm2: LayerNorm::new(&(vs / "norm2"), c, LN_EPS)?,
            norm3: LayerNorm::new(&(vs / "norm3"), c, LN_EPS)?,
        })
    }

    fn forward(&self, tgt: &Tensor, memory: &Tensor, cls: &Tensor) -> TchResult<Tensor> {
        let tgt = self.norm2.forward(&tgt.f_add(&self.attn.forward(tgt, memory, cls)?)?)?;
        let ffn = self.linear2.forward(&self.linear1.forward(&tgt)?.f_relu()?)?;
        self.norm3.forward(&tgt.f_add(&ffn)?)
    }
}

/// The decoder (`seg_decoder.decoder`).
#[derive(Debug)]
pub struct ClsGuidedDecoder {
    layers: Vec<DecoderLayer>,
    dim: i64,
}

impl ClsGuidedDecoder {
    /// Create the variables under `vs` (`seg_decoder/decoder`). With `unused_tensors`, also the
    /// stored but unused `self_attn` and `norm1` of each layer.
    pub fn new(vs: &Vars, cfg: &ModelConfig, unused_tensors: bool) -> TchResult<Self> {
        let layers_vs = vs / "layers";
        let layers = (0..cfg.decoder_layers)
            .map(|i| DecoderLayer::new(&(&layers_vs / i), cfg, unused_tensors))
            .collect::<TchResult<_>>()?;
        Ok(Self { layers, dim: cfg.dim })
    }

    /// Queries (B, K, C), memory (B, N, C), CLS (B, C) -> (B, K, C).
    pub fn forward(&self, queries: &Tensor, memory: &Tensor, cls: &Tensor) -> Result<Tensor, ModelError> {
        let (q, m, c) = (queries.size(), memory.size(), cls.size());
        if q.len() != 3
            || m.len() != 3
            || c.len() != 2
            || q[2] != self.dim
            || m[2] != self.dim
            || c[1] != self.dim
            || q[0] != m[0]
            || c[0] != m[0]
        {
            return Err(ModelError::Input(format!(
                "decoder expects queries (B, K, {d}), memory (B, N, {d}), cls (B, {d}); got {q:?}, {m:?}, {c:?}",
                d = self.dim
            )));
        }
        let mut tgt = queries.f_to_kind(memory.kind())?;
        for layer in &self.layers {
            tgt = layer.forward(&tgt, memory, cls)?;
        }
        Ok(tgt)
    }
}

/// Raw heatmaps (B, K, 224, 224) in f32 from decoder outputs (B, K, C) and dense (B, N, C).
pub fn heatmaps(decoded: &Tensor, dense: &Tensor) -> Result<Tensor, ModelError> {
    let (d, m) = (decoded.size(), dense.size());
    let grid = (m[1] as f64).sqrt().round() as i64;
    if grid * grid != m[1] {
        return Err(ModelError::Input(format!("{} dense tokens do not form a square grid", m[1])));
    }
    let logits = decoded.f_matmul(&dense.f_transpose(1, 2)?)?.f_mul_scalar((m[2] as f64).powf(-0.5))?;
    let heat = logits.f_sigmoid()?.f_to_kind(Kind::Float)?.f_reshape([d[0], d[1], grid, grid])?;
    Ok(heat.f_upsample_bilinear2d([INPUT_SIZE, INPUT_SIZE], false, None, None)?)
}
