//! The learned prompts of the text side. OOAL uses CoOp (Zhou et al. 2022): shared context
//! vectors `prompt_learner.ctx` (8 x W) between the stored start-token embedding
//! (`token_prefix`) and the stored embeddings of the class words, full stop, end-of-text and
//! padding (`token_suffix`). OS-AGDO uses CoCoOp (Zhou et al. 2022): 24 context vectors shifted
//! per image by a Meta-Net (`meta_net.linear1` -> ReLU -> `meta_net.linear2`) of the image
//! feature. Only the affordances asked for are built, each independently of the others.

use super::ModelError;
use super::config::{ModelConfig, ModelKind};
use super::layers::{Linear, TchResult, Vars};
use super::tokenizer::ClipTokenizer;
use tch::nn::Init;
use tch::{Kind, Tensor};

/// CoOp or CoCoOp prompt learner.
#[derive(Debug)]
pub struct PromptLearner {
    pub ctx: Tensor,
    /// Meta-Net of CoCoOp (OS-AGDO); `None` for CoOp (OOAL, or OS-AGDO without its Meta-Net).
    meta_net: Option<(Linear, Linear)>,
    pub token_prefix: Tensor,
    pub token_suffix: Tensor,
    n_ctx: i64,
}

impl PromptLearner {
    /// Create the variables under `vs` (`prompt_learner`); the prefix and suffix are
    /// non-trainable buffers, as in the checkpoint.
    pub fn new(vs: &Vars, cfg: &ModelConfig) -> TchResult<Self> {
        let (k, w, n) = (cfg.n_affordances, cfg.text.width, cfg.n_ctx);
        let meta_net = match cfg.kind {
            ModelKind::OsAgdo if !cfg.without.meta_net => {
                let m = vs / "meta_net";
                Some((
                    Linear::new(&(&m / "linear1"), cfg.dim, cfg.meta_hidden)?,
                    Linear::new(&(&m / "linear2"), cfg.meta_hidden, w)?,
                ))
            }
            _ => None,
        };
        Ok(Self {
            ctx: vs.var("ctx", &[n, w], Init::Randn { mean: 0.0, stdev: 0.02 })?,
            meta_net,
            token_prefix: vs.buffer("token_prefix", &[k, 1, w])?,
            token_suffix: vs.buffer("token_suffix", &[k, cfg.text.context_length - 1 - n, w])?,
            n_ctx: n,
        })
    }

    /// Prompt embeddings (K, L, W) of the affordance channels `channels`; `image_feature` (C)
    /// is required by CoCoOp and ignored by CoOp.
    pub fn prompts(&self, channels: &[i64], image_feature: Option<&Tensor>) -> Result<Tensor, ModelError> {
        let ctx = match (&self.meta_net, image_feature) {
            (Some((linear1, linear2)), Some(feature)) => {
                let bias = linear2.forward(&linear1.forward(&feature.f_unsqueeze(0)?)?.f_relu()?)?;
                self.ctx.f_add(&bias)?
            }
            (Some(_), None) => return Err(ModelError::Input("CoCoOp prompts need the image feature".into())),
            (None, _) => self.ctx.shallow_clone(),
        };
        let k = channels.len() as i64;
        let index = Tensor::f_from_slice(channels)?.f_to(self.ctx.device())?;
        let prefix = self.token_prefix.f_index_select(0, &index)?;
        let suffix = self.token_suffix.f_index_select(0, &index)?;
        let ctx = ctx.f_unsqueeze(0)?.f_expand([k, self.n_ctx, ctx.size()[1]], false)?;
        let ctx = ctx.f_to_kind(prefix.kind())?;
        Ok(Tensor::f_cat(&[prefix, ctx, suffix], 1)?)
    }

    /// Fill `token_prefix` / `token_suffix` from a CLIP token-embedding table (V, W) and the
    /// BPE tokens of "X X ... X <words>." for each affordance, as CoOp builds them.
    pub fn fill_from_token_embedding(
        &self,
        token_embedding: &Tensor,
        affordances: &[String],
        tokenizer: &ClipTokenizer,
    ) -> Result<(), ModelError> {
        let size = self.token_suffix.size();
        let context_length = 1 + self.n_ctx + size[1];
        if affordances.len() as i64 != size[0] {
            return Err(ModelError::Config(format!(
                "{} affordance names for {} prompt rows",
                affordances.len(),
                size[0]
            )));
        }
        let mut rows = Vec::new();
        for a in affordances {
            rows.extend(tokenizer.prompt_row(a, self.n_ctx, context_length)?);
        }
        let ids = Tensor::f_from_slice(&rows)?.f_reshape([size[0], context_length])?.f_to(token_embedding.device())?;
        let emb =
            token_embedding.f_index_select(0, &ids.f_flatten(0, 1)?)?.f_reshape([size[0], context_length, size[2]])?;
        let _guard = tch::no_grad_guard();
        let kind = self.token_prefix.kind();
        self.token_prefix.shallow_clone().f_copy_(&emb.f_narrow(1, 0, 1)?.f_to_kind(kind)?)?;
        self.token_suffix.shallow_clone().f_copy_(&emb.f_narrow(1, 1 + self.n_ctx, size[1])?.f_to_kind(kind)?)?;
        Ok(())
    }

    /// Kind of the stored embeddings.
    pub fn kind(&self) -> Kind {
        self.token_prefix.kind()
    }
}
