//! Building blocks of the grounding networks: linear, layer-norm, convolution and group-norm
//! layers whose weights live in a tch `VarStore` under the PyTorch names `weight` and `bias`,
//! and [`Vars`], through which every block gets its variables: taken from a weight file as
//! they are (see `weights::WeightSource`), or created with their random initialisation.
//! Every forward uses the fallible `f_*` libtorch calls, so a shape mismatch comes back as an
//! error instead of a panic. Random initialisation follows PyTorch's defaults (uniform
//! +-1/sqrt(fan_in) for linear and convolution layers, ones and zeros for norms).

use super::weights::WeightSource;
use tch::nn::{self, Init};
use tch::{TchError, Tensor};

/// Result of a libtorch call.
pub type TchResult<T> = Result<T, TchError>;

/// A place in the variable tree (`dino_model.blocks.3.attn`), and where its variables come
/// from: a weight file, or their initialisation.
#[derive(Clone)]
pub struct Vars<'a> {
    path: nn::Path<'a>,
    source: Option<&'a WeightSource<'a>>,
}

impl std::fmt::Debug for Vars<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Vars").field("path", &self.path.path("")).field("from_file", &self.source.is_some()).finish()
    }
}

impl<'a> Vars<'a> {
    /// The root of `vs`; variables come from `source` when given, else from their init.
    pub fn root(vs: &'a nn::VarStore, source: Option<&'a WeightSource<'a>>) -> Self {
        Self { path: vs.root(), source }
    }

    /// The sub-tree `name`.
    pub fn sub<T: ToString>(&self, name: T) -> Self {
        Self { path: self.path.sub(name), source: self.source }
    }

    /// A trainable variable: the stored tensor, or a new one initialised with `init`.
    pub fn var(&self, name: &str, dims: &[i64], init: Init) -> TchResult<Tensor> {
        match self.source {
            Some(source) => Ok(self.path.add(name, source.take(&self.path.path(name), dims)?, true)),
            None => self.path.f_var(name, dims, init),
        }
    }

    /// A stored buffer that never trains: the stored tensor, or zeros.
    pub fn buffer(&self, name: &str, dims: &[i64]) -> TchResult<Tensor> {
        match self.source {
            Some(source) => Ok(self.path.add(name, source.take(&self.path.path(name), dims)?, false)),
            None => self.path.f_zeros_no_train(name, dims),
        }
    }
}

impl<'a, T: ToString> std::ops::Div<T> for Vars<'a> {
    type Output = Vars<'a>;
    fn div(self, name: T) -> Vars<'a> {
        self.sub(name)
    }
}

impl<'a, T: ToString> std::ops::Div<T> for &Vars<'a> {
    type Output = Vars<'a>;
    fn div(self, name: T) -> Vars<'a> {
        self.sub(name)
    }
}

fn fan_in_uniform(fan_in: i64) -> Init {
    let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
    Init::Uniform { lo: -bound, up: bound }
}

/// `nn.Linear(in_dim, out_dim)` with bias.
#[derive(Debug)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Tensor,
}

impl Linear {
    pub fn new(vs: &Vars, in_dim: i64, out_dim: i64) -> TchResult<Self> {
        Ok(Self {
            weight: vs.var("weight", &[out_dim, in_dim], fan_in_uniform(in_dim))?,
            bias: vs.var("bias", &[out_dim], fan_in_uniform(in_dim))?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> TchResult<Tensor> {
        x.f_linear(&self.weight, Some(&self.bias))
    }
}

/// `nn.LayerNorm(dim, eps)` over the last axis.
#[derive(Debug)]
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    dim: i64,
    eps: f64,
}

impl LayerNorm {
    pub fn new(vs: &Vars, dim: i64, eps: f64) -> TchResult<Self> {
        Ok(Self {
            weight: vs.var("weight", &[dim], Init::Const(1.0))?,
            bias: vs.var("bias", &[dim], Init::Const(0.0))?,
            dim,
            eps,
        })
    }

    pub fn forward(&self, x: &Tensor) -> TchResult<Tensor> {
        x.f_layer_norm([self.dim], Some(&self.weight), Some(&self.bias), self.eps, false)
    }
}

/// `nn.Conv2d(in_ch, out_ch, kernel, stride, padding)` with bias.
#[derive(Debug)]
pub struct Conv2d {
    pub weight: Tensor,
    pub bias: Tensor,
    stride: i64,
    padding: i64,
}

impl Conv2d {
    pub fn new(vs: &Vars, in_ch: i64, out_ch: i64, kernel: i64, stride: i64, padding: i64) -> TchResult<Self> {
        let fan_in = in_ch * kernel * kernel;
        Ok(Self {
            weight: vs.var("weight", &[out_ch, in_ch, kernel, kernel], fan_in_uniform(fan_in))?,
            bias: vs.var("bias", &[out_ch], fan_in_uniform(fan_in))?,
            stride,
            padding,
        })
    }

    pub fn forward(&self, x: &Tensor) -> TchResult<Tensor> {
        x.f_conv2d(&self.weight, Some(&self.bias), [self.stride, self.stride], [self.padding, self.padding], [1, 1], 1)
    }
}

/// `nn.GroupNorm(groups, channels)` (eps 1e-5).
#[derive(Debug)]
pub struct GroupNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    groups: i64,
}

impl GroupNorm {
    pub fn new(vs: &Vars, groups: i64, channels: i64) -> TchResult<Self> {
        Ok(Self {
            weight: vs.var("weight", &[channels], Init::Const(1.0))?,
            bias: vs.var("bias", &[channels], Init::Const(0.0))?,
            groups,
        })
    }

    pub fn forward(&self, x: &Tensor) -> TchResult<Tensor> {
        x.f_group_norm(self.groups, Some(&self.weight), Some(&self.bias), 1e-5, false)
    }
}

/// Split (B, N, C) into heads: (B, H, N, C / H).
pub fn split_heads(x: &Tensor, heads: i64) -> TchResult<Tensor> {
    let size = x.size();
    let (b, n, c) = (size[0], size[1], size[2]);
    x.f_reshape([b, n, heads, c / heads])?.f_permute([0, 2, 1, 3])
}

/// Merge heads back: (B, H, N, D) -> (B, N, H * D).
pub fn merge_heads(x: &Tensor) -> TchResult<Tensor> {
    let size = x.size();
    let (b, h, n, d) = (size[0], size[1], size[2], size[3]);
    x.f_permute([0, 2, 1, 3])?.f_reshape([b, n, h * d])
}
