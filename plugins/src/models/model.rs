//! A grounding model that owns its weights: the `VarStore` (names = upstream PyTorch names,
//! so an optimizer can take the trainable subset by prefix), the assembled network, the
//! affordance vocabulary and the precision. It loads a weight file (memory-mapped in fp32 on
//! the CPU, converted once tensor by tensor in bf16; never initialised first), creates a
//! randomly initialised model of any size (prompt buffers built from a random token embedding
//! and the real CLIP BPE tokens) and saves itself as safetensors with metadata.

use super::ModelError;
use super::config::{Ablation, ModelConfig, ModelKind};
use super::layers::Vars;
use super::network::GroundingNetwork;
use super::tokenizer::ClipTokenizer;
use super::weights::{self, FORMAT, WeightFile, WeightSource, WeightsHash};
use agdo_core::Precision;
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;
use tch::{Device, Kind, Tensor, nn};

/// Name prefixes of the parts trained by the released recipe (everything else is frozen:
/// DINOv2, the CLIP text transformer, DefoSEM and the Meta-Net).
pub const TRAINABLE_PREFIXES: [&str; 6] =
    ["embedder.", "prompt_learner.ctx", "seg_decoder.", "lln_", "merge_weight", "linear_cls."];

/// Rows of the CLIP token-embedding table (BPE vocabulary size).
pub const CLIP_VOCAB: i64 = 49408;

/// A model with its weights.
#[derive(Debug)]
pub struct GroundingModel {
    vs: nn::VarStore,
    network: GroundingNetwork,
    affordances: Vec<String>,
    precision: Precision,
    weights_hash: Option<Arc<WeightsHash>>,
    mapped: bool,
}

/// The tensor kind of a precision.
pub fn precision_kind(precision: Precision) -> Kind {
    match precision {
        Precision::Fp32 => Kind::Float,
        Precision::Bf16 => Kind::BFloat16,
    }
}

impl GroundingModel {
    /// Load a weight file onto `device` in `precision`.
    pub fn load(path: &Path, device: Device, precision: Precision) -> Result<Self, ModelError> {
        Self::load_without(path, device, precision, Ablation::default())
    }

    /// [`Self::load`], leaving out `without` on top of what the file already leaves out (e.g. to
    /// train an ablation from full pretrained weights: the left-out tensors are not read).
    #[tracing::instrument(skip_all, fields(path = %path.display(), without = %without.to_list()))]
    pub fn load_without(
        path: &Path,
        device: Device,
        precision: Precision,
        without: Ablation,
    ) -> Result<Self, ModelError> {
        let file = WeightFile::open(path)?;
        let kind = file.kind()?;
        let affordances = file.affordances()?;
        let mut cfg = ModelConfig::from_shapes(kind, &file.shapes(), file.metadata())?;
        cfg.without = cfg.without.union(without);
        cfg.validate()?;
        if cfg.n_affordances != affordances.len() as i64 {
            return Err(ModelError::Read {
                path: path.to_owned(),
                reason: format!(
                    "{} affordance names in the metadata for {} prompt rows",
                    affordances.len(),
                    cfg.n_affordances
                ),
            });
        }
        let vs = nn::VarStore::new(device);
        let source = WeightSource::new(&file, precision_kind(precision), device)?;
        let mapped = source.is_mapped();
        let network =
            GroundingNetwork::new(&Vars::root(&vs, Some(&source)), &cfg, &affordances, &ClipTokenizer::new(), false)?;
        source.finish()?;
        let weights_hash = Some(Arc::new(WeightsHash::new(path)));
        let model = Self { vs, network, affordances, precision, weights_hash, mapped };
        tracing::debug!(kind = kind.name(), tensors = model.vs.len(), mapped, "weights loaded");
        Ok(model)
    }

    /// A randomly initialised model of `cfg` with every upstream name and shape (including the
    /// stored-but-unused tensors); `token_prefix` / `token_suffix` come from a random
    /// token-embedding table (std 0.02, as CLIP initialises it) and the real CLIP BPE tokens.
    pub fn random(cfg: &ModelConfig, affordances: &[String], device: Device, seed: i64) -> Result<Self, ModelError> {
        tch::manual_seed(seed);
        let tokenizer = ClipTokenizer::new();
        let vs = nn::VarStore::new(device);
        let network = GroundingNetwork::new(&Vars::root(&vs, None), cfg, affordances, &tokenizer, true)?;
        let token_embedding =
            Tensor::f_randn([CLIP_VOCAB, cfg.text.width], (Kind::Float, device))?.f_mul_scalar(0.02)?;
        network.prompt_learner.fill_from_token_embedding(&token_embedding, affordances, &tokenizer)?;
        let affordances = affordances.to_vec();
        Ok(Self { vs, network, affordances, precision: Precision::Fp32, weights_hash: None, mapped: false })
    }

    /// Save every tensor (f32) with metadata: format, model kind, affordances, head counts and
    /// the parts left out (`without`, only for an ablation).
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        let cfg = &self.network.config;
        let mut meta = HashMap::new();
        meta.insert("format".to_owned(), FORMAT.to_owned());
        meta.insert("model".to_owned(), cfg.kind.name().to_owned());
        meta.insert(
            "affordances".to_owned(),
            serde_json::to_string(&self.affordances).map_err(|e| ModelError::Config(e.to_string()))?,
        );
        meta.insert("dino_heads".to_owned(), cfg.dino.heads.to_string());
        meta.insert("text_heads".to_owned(), cfg.text.heads.to_string());
        meta.insert("decoder_heads".to_owned(), cfg.decoder_heads.to_string());
        if cfg.kind == ModelKind::OsAgdo {
            meta.insert("sem_groups".to_owned(), cfg.sem_groups.to_string());
        }
        if !cfg.without.is_full() {
            meta.insert(Ablation::METADATA_KEY.to_owned(), cfg.without.to_list());
        }
        weights::save_var_store(&self.vs, path, meta)
    }

    /// Switch every weight to fp32 or bf16.
    pub fn set_precision(&mut self, precision: Precision) {
        match precision {
            Precision::Fp32 => self.vs.float(),
            Precision::Bf16 => self.vs.bfloat16(),
        }
        self.precision = precision;
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    pub fn network(&self) -> &GroundingNetwork {
        &self.network
    }

    pub fn config(&self) -> &ModelConfig {
        &self.network.config
    }

    pub fn kind(&self) -> ModelKind {
        self.network.config.kind
    }

    /// Affordance names in channel order.
    pub fn affordances(&self) -> &[String] {
        &self.affordances
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Weight kind (Float or BFloat16).
    pub fn tensor_kind(&self) -> Kind {
        self.network.kind()
    }

    /// SHA-256 of the weight file this model was loaded from (computed on first use).
    pub fn weights_hash(&self) -> Option<&str> {
        self.weights_hash.as_ref().and_then(|h| h.get())
    }

    /// The lazily computed hash, to share with an adapter.
    pub fn weights_hash_handle(&self) -> Option<Arc<WeightsHash>> {
        self.weights_hash.clone()
    }

    /// Whether the weights are views into the memory-mapped weight file (fp32 on the CPU).
    pub fn is_mapped(&self) -> bool {
        self.mapped
    }

    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }

    pub fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.vs
    }

    /// Variables whose name starts with one of `prefixes`, sorted by name.
    pub fn variables_with_prefix(&self, prefixes: &[&str]) -> Vec<(String, Tensor)> {
        let mut vars: Vec<(String, Tensor)> =
            self.vs.variables().into_iter().filter(|(name, _)| prefixes.iter().any(|p| name.starts_with(p))).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars
    }

    /// Let gradients flow into the variables matching `prefixes` only (e.g.
    /// [`TRAINABLE_PREFIXES`]); the prompt buffers never take gradients.
    pub fn set_trainable(&self, prefixes: &[&str]) -> Result<(), ModelError> {
        for (name, var) in self.vs.variables() {
            let buffer =
                name.ends_with("token_prefix") || name.ends_with("token_suffix") || name.ends_with("mask_token");
            let train = !buffer && prefixes.iter().any(|p| name.starts_with(p));
            let _ = var.f_set_requires_grad(train)?;
        }
        Ok(())
    }
}
