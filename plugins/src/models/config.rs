//! Runtime architecture sizes of OS-AGDO (IROS 2025) and OOAL (CVPR 2024): the presets
//! `base()` (DINOv2 ViT-B/14 + CLIP ViT-B/16 text, the published models) and `tiny()` (the
//! same names with small widths, for tests), and [`ModelConfig::from_shapes`], which reads every
//! size from the tensor shapes of a weight file so that any variant with the upstream names
//! loads. Head counts and the DefoSEM group count cannot be seen in shapes: they come from the
//! file metadata (`dino_heads`, `text_heads`, `decoder_heads`, `sem_groups`), else width / 64
//! and 16 groups as in the published models.

use super::ModelError;
use std::collections::{BTreeMap, HashMap};

/// Side of the square network input.
pub const INPUT_SIZE: i64 = 224;

/// Which of the two published models.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ModelKind {
    /// OS-AGDO: CoCoOp prompts with Meta-Net, DefoSEM, OEKFM.
    OsAgdo,
    /// OOAL: CoOp prompts.
    Ooal,
}

impl ModelKind {
    /// Registry and metadata name (`os-agdo`, `ooal`).
    pub fn name(self) -> &'static str {
        match self {
            Self::OsAgdo => "os-agdo",
            Self::Ooal => "ooal",
        }
    }

    /// Parse a registry / metadata name.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "os-agdo" => Some(Self::OsAgdo),
            "ooal" => Some(Self::Ooal),
            _ => None,
        }
    }

    /// Context vectors of the published prompt learner (24 for CoCoOp, 8 for CoOp).
    pub fn default_n_ctx(self) -> i64 {
        match self {
            Self::OsAgdo => 24,
            Self::Ooal => 8,
        }
    }
}

/// Parts of OS-AGDO left out, for the paper's ablation: a model without DefoSEM grounds on the
/// merged features as they are, one without the Meta-Net uses the shared context vectors (CoOp
/// prompts), one without OEKFM takes the raw heatmaps, in training and at inference alike. Kept
/// in a weight file's metadata as `without` (a comma list, e.g. `defosem,oekfm`), so a trained
/// ablation grounds as it was trained wherever it is loaded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Ablation {
    pub defosem: bool,
    pub meta_net: bool,
    pub oekfm: bool,
}

impl Ablation {
    /// Metadata key of the parts left out.
    pub const METADATA_KEY: &'static str = "without";
    /// Part names, as `--without` and the metadata spell them.
    pub const PARTS: [&'static str; 3] = ["defosem", "meta-net", "oekfm"];

    /// Whether every part is there (the published model).
    pub fn is_full(self) -> bool {
        self == Self::default()
    }

    /// Names of the parts left out, in [`Self::PARTS`] order.
    pub fn names(self) -> Vec<&'static str> {
        let flags = [self.defosem, self.meta_net, self.oekfm];
        Self::PARTS.iter().zip(flags).filter(|(_, off)| *off).map(|(n, _)| *n).collect()
    }

    /// Leave out one more part by name.
    pub fn without(mut self, part: &str) -> Result<Self, ModelError> {
        match part.trim() {
            "defosem" => self.defosem = true,
            "meta-net" => self.meta_net = true,
            "oekfm" => self.oekfm = true,
            other => {
                return Err(ModelError::Config(format!(
                    "unknown part `{other}` to leave out (expected {})",
                    Self::PARTS.join(", ")
                )));
            }
        }
        Ok(self)
    }

    /// The parts either leaves out.
    pub fn union(self, other: Self) -> Self {
        Self {
            defosem: self.defosem || other.defosem,
            meta_net: self.meta_net || other.meta_net,
            oekfm: self.oekfm || other.oekfm,
        }
    }

    /// Parse a comma list of parts (empty: nothing left out).
    pub fn parse(text: &str) -> Result<Self, ModelError> {
        text.split(',').filter(|p| !p.trim().is_empty()).try_fold(Self::default(), |a, p| a.without(p))
    }

    /// The comma list [`Self::parse`] reads.
    pub fn to_list(self) -> String {
        self.names().join(",")
    }

    /// The parts left out as a name suffix, e.g. ` without DefoSEM and OEKFM` (empty when full).
    pub fn describe(self) -> String {
        let words: Vec<&str> = [(self.defosem, "DefoSEM"), (self.meta_net, "the Meta-Net"), (self.oekfm, "OEKFM")]
            .into_iter()
            .filter(|(off, _)| *off)
            .map(|(_, w)| w)
            .collect();
        match words.as_slice() {
            [] => String::new(),
            [one] => format!(" without {one}"),
            [init @ .., last] => format!(" without {} and {last}", init.join(", ")),
        }
    }
}

impl std::str::FromStr for Ablation {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::parse(s).map_err(|e| e.to_string())
    }
}

/// DINOv2 ViT sizes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DinoConfig {
    pub dim: i64,
    pub depth: i64,
    pub heads: i64,
    pub mlp: i64,
    pub patch: i64,
    /// Side of the stored position-embedding grid (37 for a model trained at 518 px).
    pub pos_grid: i64,
}

/// CLIP text transformer sizes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TextConfig {
    pub width: i64,
    pub layers: i64,
    pub heads: i64,
    pub mlp: i64,
    pub context_length: i64,
    /// Output width of `text_projection`.
    pub embed_dim: i64,
}

/// Every size of one grounding model.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelConfig {
    pub kind: ModelKind,
    pub dino: DinoConfig,
    /// How many of the last DINOv2 blocks are merged (3).
    pub merge_layers: i64,
    /// Width of the dense features, text features and decoder (512).
    pub dim: i64,
    /// Output width of `embedder.fc1`.
    pub embed_hidden: i64,
    pub text: TextConfig,
    pub n_ctx: i64,
    /// Affordance channels (rows of `token_prefix`).
    pub n_affordances: i64,
    pub decoder_layers: i64,
    pub decoder_heads: i64,
    pub decoder_ffn: i64,
    /// Meta-Net hidden width (OS-AGDO).
    pub meta_hidden: i64,
    /// DefoSEM channel-attention hidden width (OS-AGDO).
    pub sem_hidden: i64,
    pub sem_groups: i64,
    /// Label channels of DefoSEM (OS-AGDO).
    pub sem_label_channels: i64,
    /// Parts of OS-AGDO left out (none in the published models).
    pub without: Ablation,
}

impl ModelConfig {
    /// The published sizes: DINOv2 ViT-B/14, CLIP ViT-B/16 text, 15 affordances.
    pub fn base(kind: ModelKind) -> Self {
        Self {
            kind,
            dino: DinoConfig { dim: 768, depth: 12, heads: 12, mlp: 3072, patch: 14, pos_grid: 37 },
            merge_layers: 3,
            dim: 512,
            embed_hidden: 512,
            text: TextConfig { width: 512, layers: 12, heads: 8, mlp: 2048, context_length: 77, embed_dim: 512 },
            n_ctx: kind.default_n_ctx(),
            n_affordances: 15,
            decoder_layers: 2,
            decoder_heads: 8,
            decoder_ffn: 2048,
            meta_hidden: 32,
            sem_hidden: 256,
            sem_groups: 16,
            sem_label_channels: 15,
            without: Ablation::default(),
        }
    }

    /// Small widths with every real name, for tests (seconds on a CPU); same as the
    /// reference's `SIZES_TINY`.
    pub fn tiny(kind: ModelKind) -> Self {
        Self {
            dino: DinoConfig { dim: 64, depth: 4, heads: 2, mlp: 128, patch: 14, pos_grid: 37 },
            dim: 32,
            embed_hidden: 32,
            text: TextConfig { width: 32, layers: 2, heads: 2, mlp: 64, context_length: 77, embed_dim: 32 },
            decoder_heads: 2,
            decoder_ffn: 64,
            meta_hidden: 8,
            sem_hidden: 16,
            ..Self::base(kind)
        }
    }

    /// Whether OEKFM refines the maps (OS-AGDO, unless left out), in training and grounding.
    pub fn uses_oekfm(&self) -> bool {
        self.kind == ModelKind::OsAgdo && !self.without.oekfm
    }

    /// Side of the patch grid for the 224x224 input.
    pub fn grid(&self) -> i64 {
        INPUT_SIZE / self.dino.patch
    }

    /// Read every size from the tensor shapes of a weight file (plus head counts from metadata).
    pub fn from_shapes(
        kind: ModelKind,
        shapes: &BTreeMap<String, Vec<i64>>,
        metadata: &HashMap<String, String>,
    ) -> Result<Self, ModelError> {
        let mut reader = ShapeReader { shapes, missing: Vec::new(), misshaped: Vec::new() };
        let cls = reader.dims("dino_model.cls_token", 3);
        let dino_dim = cls[2];
        let patch = reader.dims("dino_model.patch_embed.proj.weight", 4)[3];
        let pos_tokens = reader.dims("dino_model.pos_embed", 3)[1];
        let pos_grid = ((pos_tokens - 1).max(0) as f64).sqrt().round() as i64;
        let dino_depth = count_indexed(shapes, "dino_model.blocks.", ".norm1.weight");
        let dino_mlp = reader.dims("dino_model.blocks.0.mlp.fc1.weight", 2)[0];
        let merge_layers = reader.dims("merge_weight", 1)[0];
        let embed_hidden = reader.dims("embedder.fc1.weight", 2)[0];
        let dim = reader.dims("embedder.fc2.weight", 2)[0];
        let pos = reader.dims("aff_text_encoder.positional_embedding", 2);
        let text_layers = count_indexed(shapes, "aff_text_encoder.transformer.resblocks.", ".ln_1.weight");
        let text_mlp = reader.dims("aff_text_encoder.transformer.resblocks.0.mlp.c_fc.weight", 2)[0];
        let embed_dim = reader.dims("aff_text_encoder.text_projection", 2)[1];
        let n_ctx = reader.dims("prompt_learner.ctx", 2)[0];
        let n_affordances = reader.dims("prompt_learner.token_prefix", 3)[0];
        let decoder_layers = count_indexed(shapes, "seg_decoder.decoder.layers.", ".norm2.weight");
        let decoder_ffn = reader.dims("seg_decoder.decoder.layers.0.linear1.weight", 2)[0];
        let without = match metadata.get(Ablation::METADATA_KEY) {
            Some(list) => Ablation::parse(list)
                .map_err(|e| ModelError::Config(format!("metadata `{}` = `{list}`: {e}", Ablation::METADATA_KEY)))?,
            None => Ablation::default(),
        };
        let (mut meta_hidden, mut sem_hidden, mut sem_label_channels) = (0, 0, 0);
        if kind == ModelKind::OsAgdo {
            if !without.meta_net {
                meta_hidden = reader.dims("prompt_learner.meta_net.linear1.weight", 2)[0];
            }
            if !without.defosem {
                sem_hidden = reader.dims("sem.channel_att.0.weight", 4)[0];
                sem_label_channels = reader.dims("sem.label_processor.1.weight", 4)[1];
            }
        }
        if !reader.missing.is_empty() || !reader.misshaped.is_empty() {
            return Err(ModelError::WeightsMismatch { missing: reader.missing, misshaped: reader.misshaped });
        }
        let head_count = |key: &str, width: i64| -> Result<i64, ModelError> {
            match metadata.get(key) {
                Some(v) => {
                    v.parse::<i64>().map_err(|_| ModelError::Config(format!("metadata `{key}` = `{v}` is not a count")))
                }
                None => Ok((width / 64).max(1)),
            }
        };
        let cfg = Self {
            kind,
            dino: DinoConfig {
                dim: dino_dim,
                depth: dino_depth,
                heads: head_count("dino_heads", dino_dim)?,
                mlp: dino_mlp,
                patch,
                pos_grid,
            },
            merge_layers,
            dim,
            embed_hidden,
            text: TextConfig {
                width: pos[1],
                layers: text_layers,
                heads: head_count("text_heads", pos[1])?,
                mlp: text_mlp,
                context_length: pos[0],
                embed_dim,
            },
            n_ctx,
            n_affordances,
            decoder_layers,
            decoder_heads: head_count("decoder_heads", dim)?,
            decoder_ffn,
            meta_hidden,
            sem_hidden,
            sem_groups: match metadata.get("sem_groups") {
                Some(v) => v
                    .parse()
                    .map_err(|_| ModelError::Config(format!("metadata `sem_groups` = `{v}` is not a count")))?,
                None => 16,
            },
            sem_label_channels,
            without,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Check the sizes fit together (divisible head widths, enough blocks, context room).
    pub fn validate(&self) -> Result<(), ModelError> {
        let mut problems = Vec::new();
        let mut need = |ok: bool, what: String| {
            if !ok {
                problems.push(what);
            }
        };
        need(
            self.dino.heads > 0 && self.dino.dim % self.dino.heads == 0,
            format!("DINOv2 width {} is not divisible by {} heads", self.dino.dim, self.dino.heads),
        );
        need(
            self.text.heads > 0 && self.text.width % self.text.heads == 0,
            format!("text width {} is not divisible by {} heads", self.text.width, self.text.heads),
        );
        need(
            self.decoder_heads > 0 && self.dim % self.decoder_heads == 0,
            format!("decoder width {} is not divisible by {} heads", self.dim, self.decoder_heads),
        );
        need(
            self.merge_layers >= 1 && self.merge_layers <= self.dino.depth,
            format!("{} merged blocks of a {}-block DINOv2", self.merge_layers, self.dino.depth),
        );
        need(
            self.dino.patch > 0 && INPUT_SIZE % self.dino.patch == 0,
            format!("patch size {} does not tile {INPUT_SIZE}", self.dino.patch),
        );
        need(self.dino.pos_grid > 0, "empty position-embedding grid".into());
        need(
            self.text.embed_dim == self.dim,
            format!("text projection width {} differs from the decoder width {}", self.text.embed_dim, self.dim),
        );
        need(
            self.n_ctx >= 0 && self.n_ctx + 2 < self.text.context_length,
            format!("{} context vectors leave no room in {} tokens", self.n_ctx, self.text.context_length),
        );
        need(self.n_affordances > 0, "no affordance channels".into());
        need(self.decoder_layers > 0, "no decoder layers".into());
        need(
            self.kind == ModelKind::OsAgdo || self.without.is_full(),
            format!("OOAL has no {} to leave out", self.without.names().join(", ")),
        );
        if self.kind == ModelKind::OsAgdo && !self.without.defosem {
            need(
                self.sem_groups > 0 && self.dim % self.sem_groups == 0,
                format!("DefoSEM width {} is not divisible by {} groups", self.dim, self.sem_groups),
            );
        }
        if problems.is_empty() { Ok(()) } else { Err(ModelError::Config(problems.join("; "))) }
    }
}

/// Reads tensor shapes and remembers which were missing or had the wrong rank.
struct ShapeReader<'a> {
    shapes: &'a BTreeMap<String, Vec<i64>>,
    missing: Vec<String>,
    misshaped: Vec<String>,
}

impl ShapeReader<'_> {
    fn dims(&mut self, name: &str, rank: usize) -> Vec<i64> {
        match self.shapes.get(name) {
            Some(s) if s.len() == rank => s.clone(),
            Some(s) => {
                self.misshaped.push(format!("{name}: stored {s:?}, expected rank {rank}"));
                vec![0; rank]
            }
            None => {
                self.missing.push(name.to_owned());
                vec![0; rank]
            }
        }
    }
}

/// Number of consecutive indices `i` for which `{prefix}{i}{suffix}` is stored.
fn count_indexed(shapes: &BTreeMap<String, Vec<i64>>, prefix: &str, suffix: &str) -> i64 {
    let mut n = 0;
    while shapes.contains_key(&format!("{prefix}{n}{suffix}")) {
        n += 1;
    }
    n
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_consistent() {
        for kind in [ModelKind::OsAgdo, ModelKind::Ooal] {
            ModelConfig::base(kind).validate().unwrap();
            ModelConfig::tiny(kind).validate().unwrap();
        }
        assert_eq!(ModelConfig::base(ModelKind::OsAgdo).grid(), 16);
        assert_eq!(ModelConfig::base(ModelKind::Ooal).n_ctx, 8);
    }

    #[test]
    fn bad_heads_are_reported() {
        let mut cfg = ModelConfig::tiny(ModelKind::Ooal);
        cfg.text.heads = 3;
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("text width 32 is not divisible by 3 heads"), "{err}");
    }

    #[test]
    fn ablations_parse_name_and_refuse_what_they_cannot_be() {
        let a = Ablation::parse("oekfm, defosem").unwrap();
        assert_eq!(a, Ablation { defosem: true, meta_net: false, oekfm: true });
        assert_eq!(a.to_list(), "defosem,oekfm");
        assert_eq!(Ablation::parse(&a.to_list()).unwrap(), a);
        assert_eq!(a.describe(), " without DefoSEM and OEKFM");
        assert_eq!(Ablation::parse("").unwrap(), Ablation::default());
        assert_eq!(Ablation::default().describe(), "");
        let err = Ablation::parse("defosem,oekfmm").unwrap_err().to_string();
        assert!(err.contains("unknown part `oekfmm`"), "{err}");
        let mut cfg = ModelConfig::tiny(ModelKind::Ooal);
        cfg.without.meta_net = true;
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("OOAL has no meta-net to leave out"), "{err}");
    }
}
