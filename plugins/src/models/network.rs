//! The assembled grounding network of OS-AGDO (IROS 2025) or OOAL (CVPR 2024), split into
//! stages that can be run and timed apart:
//! `visual` (DINOv2, merge, and DefoSEM for OS-AGDO; once per frame), `text` (prompt learner
//! and CLIP text transformer for the requested affordance channels only, then `lln_norm_2`),
//! `decode` (the CLS-gated decoder) and `heatmaps` (the head, 224x224 raw maps). OEKFM is
//! applied on top by the caller (`oekfm::refine`). No stage turns gradients off, so the same
//! forward serves training.

use super::ModelError;
use super::clip_text::ClipText;
use super::config::{ModelConfig, ModelKind};
use super::decoder::{self, ClsGuidedDecoder};
use super::defosem::DefoSem;
use super::dinov2::DinoV2;
use super::layers::{LayerNorm, TchResult, Vars};
use super::merge::FeatureMerge;
use super::prompt::PromptLearner;
use super::tokenizer::ClipTokenizer;
use tch::{Kind, Tensor};

/// Output of the visual stage for a batch of images.
#[derive(Debug)]
pub struct VisualFeatures {
    /// Dense features (B, N, C): after DefoSEM for OS-AGDO (unless left out).
    pub dense: Tensor,
    /// CLS feature (B, C).
    pub cls: Tensor,
}

impl VisualFeatures {
    /// A copy sharing storage (cheap), e.g. for a per-frame cache.
    pub fn shallow_clone(&self) -> Self {
        Self { dense: self.dense.shallow_clone(), cls: self.cls.shallow_clone() }
    }
}

/// Wall time of each stage of one grounding step, in milliseconds (0 for a stage that did not
/// run, e.g. the visual stages on a cached frame).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageTimes {
    /// Photo to normalised 224x224 tensor.
    pub preprocess: f64,
    /// DINOv2 blocks and the final norms.
    pub backbone: f64,
    /// Feature merge, embedder and CLS projection.
    pub merge: f64,
    pub defosem: f64,
    /// ORB keypoints (OEKFM).
    pub orb: f64,
    /// Prompt learner and CLIP text transformer.
    pub text: f64,
    pub decoder: f64,
    /// Head: logits, sigmoid, 224x224 resize.
    pub head: f64,
    /// Keypoint map and refinement.
    pub oekfm: f64,
    /// Maps copied out as heatmaps.
    pub output: f64,
}

impl StageTimes {
    /// Sum of every stage.
    pub fn total(&self) -> f64 {
        self.preprocess
            + self.backbone
            + self.merge
            + self.defosem
            + self.orb
            + self.text
            + self.decoder
            + self.head
            + self.oekfm
            + self.output
    }

    /// Named stages in pipeline order.
    pub fn named(&self) -> [(&'static str, f64); 10] {
        [
            ("preprocess", self.preprocess),
            ("backbone", self.backbone),
            ("merge", self.merge),
            ("defosem", self.defosem),
            ("orb", self.orb),
            ("text", self.text),
            ("decoder", self.decoder),
            ("head", self.head),
            ("oekfm", self.oekfm),
            ("output", self.output),
        ]
    }
}

/// Milliseconds since `started`.
pub fn elapsed_ms(started: std::time::Instant) -> f64 {
    started.elapsed().as_secs_f64() * 1e3
}

/// Every block of one model, with the end-of-text position of each affordance channel.
#[derive(Debug)]
pub struct GroundingNetwork {
    pub config: ModelConfig,
    pub dino: DinoV2,
    pub merge: FeatureMerge,
    pub sem: Option<DefoSem>,
    pub prompt_learner: PromptLearner,
    pub text_encoder: ClipText,
    pub lln_norm_2: LayerNorm,
    pub decoder: ClsGuidedDecoder,
    /// End-of-text position per affordance channel, from the CLIP BPE tokens.
    pub eot: Vec<i64>,
}

impl GroundingNetwork {
    /// Create every variable under `root` with the upstream names; `affordances` (channel
    /// order) give the end-of-text positions. With `unused_tensors`, also the stored but
    /// unused upstream tensors (`mask_token`, decoder `self_attn` / `norm1`).
    pub fn new(
        root: &Vars,
        cfg: &ModelConfig,
        affordances: &[String],
        tokenizer: &ClipTokenizer,
        unused_tensors: bool,
    ) -> Result<Self, ModelError> {
        cfg.validate()?;
        if affordances.len() as i64 != cfg.n_affordances {
            return Err(ModelError::Config(format!(
                "{} affordance names for {} channels",
                affordances.len(),
                cfg.n_affordances
            )));
        }
        let eot = affordances
            .iter()
            .map(|a| tokenizer.eot_position(a, cfg.n_ctx, cfg.text.context_length))
            .collect::<Result<Vec<_>, _>>()?;
        let build = || -> TchResult<Self> {
            Ok(Self {
                config: cfg.clone(),
                dino: DinoV2::new(&(root / "dino_model"), &cfg.dino, unused_tensors)?,
                merge: FeatureMerge::new(root, cfg)?,
                sem: match cfg.kind {
                    ModelKind::OsAgdo if !cfg.without.defosem => Some(DefoSem::new(&(root / "sem"), cfg)?),
                    _ => None,
                },
                prompt_learner: PromptLearner::new(&(root / "prompt_learner"), cfg)?,
                text_encoder: ClipText::new(&(root / "aff_text_encoder"), &cfg.text)?,
                lln_norm_2: LayerNorm::new(&(root / "lln_norm_2"), cfg.dim, 1e-5)?,
                decoder: ClsGuidedDecoder::new(&(root / "seg_decoder" / "decoder"), cfg, unused_tensors)?,
                eot: Vec::new(),
            })
        };
        let mut net = build()?;
        net.eot = eot;
        Ok(net)
    }

    /// Kind of the weights (Float or BFloat16).
    pub fn kind(&self) -> Kind {
        self.dino.kind()
    }

    /// Visual stage: normalised images (B, 3, 224, 224) -> dense and CLS features. `label`
    /// (B, K, 224, 224) feeds DefoSEM (zeros when `None`, as at inference).
    pub fn visual(&self, image: &Tensor, label: Option<&Tensor>) -> Result<VisualFeatures, ModelError> {
        self.visual_timed(image, label, &mut StageTimes::default())
    }

    /// [`Self::visual`], recording the backbone, merge and DefoSEM times in `times`.
    pub fn visual_timed(
        &self,
        image: &Tensor,
        label: Option<&Tensor>,
        times: &mut StageTimes,
    ) -> Result<VisualFeatures, ModelError> {
        let started = std::time::Instant::now();
        let blocks = self.dino.last_blocks(image, self.config.merge_layers)?;
        times.backbone = elapsed_ms(started);
        let started = std::time::Instant::now();
        let (dense, cls) = self.merge.forward(&blocks)?;
        times.merge = elapsed_ms(started);
        let started = std::time::Instant::now();
        let dense = match &self.sem {
            Some(sem) => sem.forward(&dense, label)?,
            None => dense,
        };
        times.defosem = elapsed_ms(started);
        Ok(VisualFeatures { dense, cls })
    }

    fn check_channels(&self, channels: &[i64]) -> Result<(), ModelError> {
        match channels.iter().find(|&&c| c < 0 || c >= self.config.n_affordances) {
            Some(c) => {
                Err(ModelError::Input(format!("affordance channel {c} outside 0..{}", self.config.n_affordances)))
            }
            None => Ok(()),
        }
    }

    /// Text stage for affordance `channels`: (B, K, C) text features. OS-AGDO's prompts depend
    /// on the image (Meta-Net of the mean DefoSEM feature); OOAL's do not (B rows repeat).
    pub fn text(&self, channels: &[i64], visual: &VisualFeatures) -> Result<Tensor, ModelError> {
        self.check_channels(channels)?;
        let eot: Vec<i64> = channels.iter().map(|&c| self.eot[c as usize]).collect();
        let b = visual.dense.size()[0];
        match self.config.kind {
            ModelKind::OsAgdo => {
                // Each image's prompts, then one pass of the text transformer over all of them
                // (B * K sequences), so a batch of frames costs one forward on the text side.
                let mut prompts = Vec::with_capacity(b as usize);
                for i in 0..b {
                    let feature = visual.dense.f_select(0, i)?.f_mean_dim([0i64].as_slice(), false, None::<Kind>)?;
                    prompts.push(self.prompt_learner.prompts(channels, Some(&feature))?);
                }
                let all_eot: Vec<i64> = (0..b).flat_map(|_| eot.iter().copied()).collect();
                let encoded = self.text_encoder.forward(&Tensor::f_cat(&prompts, 0)?, &all_eot)?;
                let k = channels.len() as i64;
                Ok(self.lln_norm_2.forward(&encoded)?.f_reshape([b, k, self.config.dim])?)
            }
            ModelKind::Ooal => {
                let features = self.text_features(channels)?;
                let k = features.size()[0];
                Ok(features.f_unsqueeze(0)?.f_expand([b, k, self.config.dim], false)?)
            }
        }
    }

    /// OOAL text features (K, C) of `channels`, independent of the image.
    pub fn text_features(&self, channels: &[i64]) -> Result<Tensor, ModelError> {
        self.check_channels(channels)?;
        if self.config.kind != ModelKind::Ooal {
            return Err(ModelError::Config("OS-AGDO text features depend on the image".into()));
        }
        let eot: Vec<i64> = channels.iter().map(|&c| self.eot[c as usize]).collect();
        let prompts = self.prompt_learner.prompts(channels, None)?;
        self.lln_norm_2.forward(&self.text_encoder.forward(&prompts, &eot)?).map_err(Into::into)
    }

    /// Decoder stage: text features (B, K, C) -> decoded queries (B, K, C).
    pub fn decode(&self, text: &Tensor, visual: &VisualFeatures) -> Result<Tensor, ModelError> {
        self.decoder.forward(text, &visual.dense, &visual.cls)
    }

    /// Head: decoded queries -> raw heatmaps (B, K, 224, 224), f32 in (0, 1).
    pub fn heatmaps(&self, decoded: &Tensor, visual: &VisualFeatures) -> Result<Tensor, ModelError> {
        decoder::heatmaps(decoded, &visual.dense)
    }

    /// Every stage: images (B, 3, 224, 224) -> raw heatmaps of `channels`.
    pub fn forward(&self, image: &Tensor, channels: &[i64], label: Option<&Tensor>) -> Result<Tensor, ModelError> {
        let visual = self.visual(image, label)?;
        let text = self.text(channels, &visual)?;
        let decoded = self.decode(&text, &visual)?;
        self.heatmaps(&decoded, &visual)
    }
}
