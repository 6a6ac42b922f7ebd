//! DefoSEM, the deformable-object semantic enhancement module of OS-AGDO (IROS 2025), prefix
//! `sem.`. The dense features viewed as (B, C, 16, 16) (token t = row * 16 + col) are
//! re-weighted by a channel attention over [features, label features] and a spatial attention:
//! out = x * (0.6 + W_c) * (0.4 + W_s). The paper prints 0.5 and 0.5; the published
//! checkpoints were trained with 0.6 and 0.4. The label input (B, 15, 224, 224) is resized
//! bilinearly to 64x64, average-pooled to the grid and passed through `label_processor.1`
//! (3x3 conv), `label_processor.2` (GroupNorm 16) and ReLU; at inference it is all zeros.

use super::ModelError;
use super::config::ModelConfig;
use super::layers::{Conv2d, GroupNorm, TchResult, Vars};
use tch::Tensor;

/// Constant added to the channel attention (0.5 in the paper, 0.6 in the checkpoints).
pub const CHANNEL_OFFSET: f64 = 0.6;
/// Constant added to the spatial attention (0.5 in the paper, 0.4 in the checkpoints).
pub const SPATIAL_OFFSET: f64 = 0.4;
/// Side the label maps are resized to before pooling.
pub const LABEL_RESIZE: i64 = 64;

/// The DefoSEM block.
#[derive(Debug)]
pub struct DefoSem {
    label_conv: Conv2d,
    label_norm: GroupNorm,
    channel_reduce: Conv2d,
    channel_expand: Conv2d,
    spatial: Conv2d,
    grid: i64,
    label_channels: i64,
}

impl DefoSem {
    pub fn new(vs: &Vars, cfg: &ModelConfig) -> TchResult<Self> {
        let lp = vs / "label_processor";
        let ca = vs / "channel_att";
        Ok(Self {
            label_conv: Conv2d::new(&(&lp / 1), cfg.sem_label_channels, cfg.dim, 3, 1, 1)?,
            label_norm: GroupNorm::new(&(&lp / 2), cfg.sem_groups, cfg.dim)?,
            channel_reduce: Conv2d::new(&(&ca / 0), 2 * cfg.dim, cfg.sem_hidden, 1, 1, 0)?,
            channel_expand: Conv2d::new(&(&ca / 2), cfg.sem_hidden, cfg.dim, 1, 1, 0)?,
            spatial: Conv2d::new(&(vs / "spatial_att" / 0), cfg.dim, 1, 1, 1, 0)?,
            grid: cfg.grid(),
            label_channels: cfg.sem_label_channels,
        })
    }

    /// Dense features (B, N, C) and an optional label (B, K, H, W) -> enhanced (B, N, C).
    /// Without a label, zeros are used as at inference.
    pub fn forward(&self, dense: &Tensor, label: Option<&Tensor>) -> Result<Tensor, ModelError> {
        let size = dense.size();
        let (b, n, c) = (size[0], size[1], size[2]);
        if n != self.grid * self.grid {
            return Err(ModelError::Input(format!("DefoSEM expects {} tokens, got {n}", self.grid * self.grid)));
        }
        let x = dense.f_transpose(1, 2)?.f_reshape([b, c, self.grid, self.grid])?;
        // Resizing and pooling zeros gives zeros: without a label the pooled grid is built as is.
        let l = match label {
            Some(label) => label
                .f_to_kind(x.kind())?
                .f_upsample_bilinear2d([LABEL_RESIZE, LABEL_RESIZE], false, None, None)?
                .f_adaptive_avg_pool2d([self.grid, self.grid])?,
            None => Tensor::f_zeros([b, self.label_channels, self.grid, self.grid], (x.kind(), x.device()))?,
        };
        let l = self.label_norm.forward(&self.label_conv.forward(&l)?)?.f_relu()?;
        let wc = self
            .channel_expand
            .forward(&self.channel_reduce.forward(&Tensor::f_cat(&[&x, &l], 1)?)?.f_relu()?)?
            .f_sigmoid()?;
        let ws = self.spatial.forward(&x)?.f_sigmoid()?;
        let out = x.f_mul(&wc.f_add_scalar(CHANNEL_OFFSET)?)?.f_mul(&ws.f_add_scalar(SPATIAL_OFFSET)?)?;
        Ok(out.f_reshape([b, c, n])?.f_transpose(1, 2)?)
    }
}
