//! DINOv2 ViT (Oquab et al. 2023) as used by OS-AGDO and OOAL, prefix `dino_model.`: a
//! 14-pixel patch embedding, a class token, pre-norm blocks with LayerScale
//! (`x + ls1.gamma * attn(norm1(x))`, `x + ls2.gamma * mlp(norm2(x))`, LayerNorm eps 1e-6,
//! exact GELU) and a final norm. The position embedding was trained on a 37x37 grid (518 px);
//! for a 16x16 grid it is resampled bicubically with the scale factors (16 + 0.1) / 37 entering
//! the coordinate mapping (not an output size), as DINOv2's `interpolate_pos_encoding` does.
//! The grounding models read the last few blocks, each through the final norm.

use super::ModelError;
use super::config::DinoConfig;
use super::layers::{Conv2d, LayerNorm, Linear, TchResult, Vars};
use std::sync::Mutex;
use tch::nn::Init;
use tch::{Kind, Tensor};

/// Offset DINOv2 adds to the patch-grid size before computing the resampling scale.
pub const POS_EMBED_OFFSET: f64 = 0.1;
const LN_EPS: f64 = 1e-6;

#[derive(Debug)]
struct Attention {
    qkv: Linear,
    proj: Linear,
    heads: i64,
}

impl Attention {
    /// Fused scaled-dot-product attention (libtorch's flash kernel on the CPU): q, k and v
    /// are strided views of the qkv projection, the (N, N) scores are never stored, and the
    /// output comes back in (B, N, H, D) order, so merging the heads needs no copy.
    fn forward(&self, x: &Tensor) -> TchResult<Tensor> {
        let size = x.size();
        let (b, n, c) = (size[0], size[1], size[2]);
        let d = c / self.heads;
        let qkv = self.qkv.forward(x)?.f_reshape([b, n, 3, self.heads, d])?.f_permute([2, 0, 3, 1, 4])?;
        let (q, k, v) = (qkv.f_select(0, 0)?, qkv.f_select(0, 1)?, qkv.f_select(0, 2)?);
        let scale = (d as f64).powf(-0.5);
        let out = Tensor::f_scaled_dot_product_attention(&q, &k, &v, None::<Tensor>, 0.0, false, scale, false)?;
        self.proj.forward(&out.f_transpose(1, 2)?.f_reshape([b, n, c])?)
    }
}

#[derive(Debug)]
struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Tensor,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ls2: Tensor,
}

impl Block {
    fn new(vs: &Vars, cfg: &DinoConfig) -> TchResult<Self> {
        let attn = vs / "attn";
        let mlp = vs / "mlp";
        Ok(Self {
            norm1: LayerNorm::new(&(vs / "norm1"), cfg.dim, LN_EPS)?,
            attn: Attention {
                qkv: Linear::new(&(&attn / "qkv"), cfg.dim, 3 * cfg.dim)?,
                proj: Linear::new(&(&attn / "proj"), cfg.dim, cfg.dim)?,
                heads: cfg.heads,
            },
            ls1: (vs / "ls1").var("gamma", &[cfg.dim], Init::Const(1e-5))?,
            norm2: LayerNorm::new(&(vs / "norm2"), cfg.dim, LN_EPS)?,
            fc1: Linear::new(&(&mlp / "fc1"), cfg.dim, cfg.mlp)?,
            fc2: Linear::new(&(&mlp / "fc2"), cfg.mlp, cfg.dim)?,
            ls2: (vs / "ls2").var("gamma", &[cfg.dim], Init::Const(1e-5))?,
        })
    }

    /// `x + ls1 * attn(norm1(x))`, then `x + ls2 * mlp(norm2(x))`, each residual one fused
    /// multiply-add.
    fn forward(&self, x: &Tensor) -> TchResult<Tensor> {
        let x = x.f_addcmul(&self.attn.forward(&self.norm1.forward(x)?)?, &self.ls1)?;
        let h = self.fc2.forward(&self.fc1.forward(&self.norm2.forward(&x)?)?.f_gelu("none")?)?;
        x.f_addcmul(&h, &self.ls2)
    }
}

/// Patch-grid height, width and weight kind of a resampled position embedding.
type PosKey = (i64, i64, Kind);

/// Patch tokens (B, N, D) and class token (B, D) of one block after the final norm.
#[derive(Debug)]
pub struct BlockOutput {
    pub patches: Tensor,
    pub cls: Tensor,
}

/// The DINOv2 vision transformer.
#[derive(Debug)]
pub struct DinoV2 {
    patch_embed: Conv2d,
    cls_token: Tensor,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
    cfg: DinoConfig,
    /// Resampled position embeddings, computed once per input size and kind.
    pos_cache: Mutex<Vec<(PosKey, Tensor)>>,
}

impl DinoV2 {
    /// Create the variables under `vs` (`dino_model`). With `unused_tensors`, also the stored
    /// but unused `mask_token`, so that a saved random model has every upstream name.
    pub fn new(vs: &Vars, cfg: &DinoConfig, unused_tensors: bool) -> TchResult<Self> {
        let blocks_vs = vs / "blocks";
        let blocks = (0..cfg.depth).map(|i| Block::new(&(&blocks_vs / i), cfg)).collect::<TchResult<Vec<_>>>()?;
        let tokens = 1 + cfg.pos_grid * cfg.pos_grid;
        let init = Init::Randn { mean: 0.0, stdev: 0.02 };
        let model = Self {
            patch_embed: Conv2d::new(&(vs / "patch_embed" / "proj"), 3, cfg.dim, cfg.patch, cfg.patch, 0)?,
            cls_token: vs.var("cls_token", &[1, 1, cfg.dim], init)?,
            pos_embed: vs.var("pos_embed", &[1, tokens, cfg.dim], init)?,
            blocks,
            norm: LayerNorm::new(&(vs / "norm"), cfg.dim, LN_EPS)?,
            cfg: cfg.clone(),
            pos_cache: Mutex::new(Vec::new()),
        };
        if unused_tensors {
            let _ = vs.buffer("mask_token", &[1, cfg.dim])?;
        }
        Ok(model)
    }

    /// Kind of the weights (Float or BFloat16).
    pub fn kind(&self) -> Kind {
        self.patch_embed.weight.kind()
    }

    /// Position embedding for a `gh` x `gw` patch grid: the class slot as stored, the grid
    /// resampled bicubically (align_corners false, no antialias) with scale factors
    /// (gw + 0.1) / M and (gh + 0.1) / M, computed in f32.
    pub fn position_embedding(&self, gh: i64, gw: i64) -> Result<Tensor, ModelError> {
        let kind = self.kind();
        if let Ok(cache) = self.pos_cache.lock()
            && let Some((_, t)) = cache.iter().find(|(key, _)| *key == (gh, gw, kind))
        {
            return Ok(t.shallow_clone());
        }
        let m = self.cfg.pos_grid;
        let dim = self.cfg.dim;
        let pos = self.pos_embed.f_to_kind(Kind::Float)?;
        let class_slot = pos.f_narrow(1, 0, 1)?;
        let grid = pos.f_narrow(1, 1, m * m)?.f_reshape([1, m, m, dim])?.f_permute([0, 3, 1, 2])?;
        // As DINOv2: scale_factor = (sx, sy) with sx from the width, sy from the height.
        let sx = (gw as f64 + POS_EMBED_OFFSET) / m as f64;
        let sy = (gh as f64 + POS_EMBED_OFFSET) / m as f64;
        let (out_h, out_w) = ((m as f64 * sx).floor() as i64, (m as f64 * sy).floor() as i64);
        if (out_h, out_w) != (gh, gw) {
            return Err(ModelError::Config(format!(
                "position grid {m}x{m} resamples to {out_h}x{out_w}, not the {gh}x{gw} patch grid"
            )));
        }
        let grid = grid.f_upsample_bicubic2d([out_h, out_w], false, Some(sx), Some(sy))?;
        let grid = grid.f_permute([0, 2, 3, 1])?.f_reshape([1, gh * gw, dim])?;
        let full = Tensor::f_cat(&[class_slot, grid], 1)?.f_to_kind(kind)?;
        if let Ok(mut cache) = self.pos_cache.lock() {
            cache.push(((gh, gw, kind), full.shallow_clone()));
        }
        Ok(full)
    }

    /// The patch embedding (a `patch` x `patch` convolution with the same stride) as one
    /// matrix product: the image cut into (B, gh * gw, 3 * patch * patch) rows in the
    /// convolution weight's (channel, row, column) order, times the flattened weight.
    fn patch_tokens(&self, image: &Tensor, gh: i64, gw: i64) -> TchResult<Tensor> {
        let (b, p, d) = (image.size()[0], self.cfg.patch, self.cfg.dim);
        let image = image.f_narrow(2, 0, gh * p)?.f_narrow(3, 0, gw * p)?;
        let rows =
            image.f_reshape([b, 3, gh, p, gw, p])?.f_permute([0, 2, 4, 1, 3, 5])?.f_reshape([b, gh * gw, 3 * p * p])?;
        rows.f_linear(&self.patch_embed.weight.f_reshape([d, 3 * p * p])?, Some(&self.patch_embed.bias))
    }

    /// Outputs of the last `n` blocks, each through the final norm, oldest first.
    pub fn last_blocks(&self, image: &Tensor, n: i64) -> Result<Vec<BlockOutput>, ModelError> {
        let size = image.size();
        if size.len() != 4 || size[1] != 3 {
            return Err(ModelError::Input(format!("DINOv2 expects (B, 3, H, W), got {size:?}")));
        }
        let (b, gh, gw) = (size[0], size[2] / self.cfg.patch, size[3] / self.cfg.patch);
        let tokens = self.patch_tokens(&image.f_to_kind(self.kind())?, gh, gw)?;
        let cls = self.cls_token.f_expand([b, 1, self.cfg.dim], false)?;
        let mut x = Tensor::f_cat(&[cls, tokens], 1)?.f_add(&self.position_embedding(gh, gw)?)?;
        let first = self.blocks.len() as i64 - n;
        let mut outs = Vec::new();
        for (i, block) in self.blocks.iter().enumerate() {
            x = block.forward(&x)?;
            if i as i64 >= first {
                let normed = self.norm.forward(&x)?;
                let patches = normed.f_narrow(1, 1, gh * gw)?;
                let cls = normed.f_select(1, 0)?;
                outs.push(BlockOutput { patches, cls });
            }
        }
        Ok(outs)
    }
}
