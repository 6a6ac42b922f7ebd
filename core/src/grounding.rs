//! The grounding-plugin contract: given one frame and the verb-noun prompts asked of it, a
//! plugin answers one heatmap per prompt with a confidence. OS-AGDO, OOAL, the heuristic
//! baseline and the scripted replay all implement it; a registry maps names to constructors.

use crate::{Affordance, Frame, Heatmap};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Errors a plugin returns instead of panicking.
#[derive(Debug, thiserror::Error)]
pub enum GroundingError {
    #[error("plugin `{plugin}` does not know prompt `{prompt}`{}", suggestion.as_ref().map(|s| format!(" (did you mean `{s}`?)")).unwrap_or_default())]
    UnknownPrompt { plugin: String, prompt: String, suggestion: Option<String> },
    #[error("unknown plugin `{name}`; known plugins: {}", known.join(", "))]
    UnknownPlugin { name: String, known: Vec<String> },
    #[error("plugin `{plugin}` needs {what}")]
    MissingConfig { plugin: String, what: String },
    #[error("plugin `{plugin}`: weights {path}: {reason}")]
    Weights { plugin: String, path: PathBuf, reason: String },
    #[error("plugin `{plugin}`: bad frame: {reason}")]
    BadFrame { plugin: String, reason: String },
    #[error("plugin `{plugin}`: {reason}")]
    Backend { plugin: String, reason: String },
}

/// Numeric precision a learned model computes in.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    Fp32,
    Bf16,
}

impl Precision {
    pub fn name(self) -> &'static str {
        match self {
            Self::Fp32 => "fp32",
            Self::Bf16 => "bf16",
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "fp32" => Ok(Self::Fp32),
            "bf16" => Ok(Self::Bf16),
            other => Err(format!("unknown precision `{other}` (expected fp32 or bf16)")),
        }
    }
}

/// The precision asked for: `auto` lets the plugin pick what the hardware computes fastest
/// without emulation (bf16 only where the CPU has native bf16 matrix support).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PrecisionChoice {
    #[default]
    Auto,
    Fp32,
    Bf16,
}

impl PrecisionChoice {
    pub fn name(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Fp32 => "fp32",
            Self::Bf16 => "bf16",
        }
    }

    /// The precision asked for outright (`None` for `auto`).
    pub fn fixed(self) -> Option<Precision> {
        match self {
            Self::Auto => None,
            Self::Fp32 => Some(Precision::Fp32),
            Self::Bf16 => Some(Precision::Bf16),
        }
    }
}

impl From<Precision> for PrecisionChoice {
    fn from(p: Precision) -> Self {
        match p {
            Precision::Fp32 => Self::Fp32,
            Precision::Bf16 => Self::Bf16,
        }
    }
}

impl std::fmt::Display for PrecisionChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for PrecisionChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            other => other
                .parse::<Precision>()
                .map(Self::from)
                .map_err(|_| format!("unknown precision `{other}` (expected auto, fp32 or bf16)")),
        }
    }
}

/// Typed configuration handed to a plugin constructor.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PluginConfig {
    /// Weight file of a learned model (safetensors).
    pub weights: Option<PathBuf>,
    /// Script file of the scripted plugin.
    pub script: Option<PathBuf>,
    /// Precision asked of a learned model (`auto`: bf16 only on native bf16 hardware).
    pub precision: PrecisionChoice,
    /// Compute device, e.g. `cpu` or `cuda`.
    pub device: Option<String>,
    /// Turn off keypoint refinement (OEKFM) in OS-AGDO.
    pub no_oekfm: bool,
    /// The object category being organized, for plugins that use it.
    pub category: Option<String>,
    /// Extra plugin-specific settings.
    pub options: BTreeMap<String, String>,
}

/// One prompt's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Grounding {
    pub prompt: Affordance,
    pub heatmap: Heatmap,
    /// Confidence in [0, 1] that the prompt applies where the heatmap says.
    pub confidence: f32,
}

/// What the planner expects the object to look like when it asks for a grounding.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Expectation {
    /// The folds the run's steps have made so far, in order, on the flat object (the goal
    /// model's fold lines); empty for an object as laid out.
    pub folds: Vec<crate::score::FoldSpec>,
    /// The confidence the step needs to proceed: a plugin with a fallback (the heuristic's
    /// folded template) may keep to its first answer when that is confident enough.
    pub min_confidence: f32,
}

/// One frame and its prompts in a batch handed to [`GroundingPlugin::ground_batch`].
#[derive(Debug, Clone, Copy)]
pub struct BatchRequest<'a> {
    pub frame: &'a Frame,
    pub prompts: &'a [Affordance],
}

/// A swappable grounding model. Object-safe; speaks only core types.
pub trait GroundingPlugin: Send + Sync {
    /// Registry name, e.g. `os-agdo`.
    fn name(&self) -> &str;

    /// The prompts this plugin can answer (heatmap channel order for learned models).
    fn vocabulary(&self) -> &[Affordance];

    /// Ground every prompt on `frame`; the answer has one entry per prompt, in order.
    fn ground(&self, frame: &Frame, prompts: &[Affordance]) -> Result<Vec<Grounding>, GroundingError>;

    /// Ground every prompt on `frame`, knowing what the planner expects the object to look
    /// like now (the folds its steps have made). A plugin that grounds from the image alone,
    /// as the learned ones do, ignores the expectation.
    fn ground_expecting(
        &self,
        frame: &Frame,
        prompts: &[Affordance],
        expected: &Expectation,
    ) -> Result<Vec<Grounding>, GroundingError> {
        let _ = expected;
        self.ground(frame, prompts)
    }

    /// Ground several frames at once, each with its own prompts; one answer per request, in
    /// order, each as [`Self::ground`] would give it. A learned model runs the batch in one
    /// forward pass (what a grounding service serving several cells does); the default
    /// grounds the requests one after another.
    fn ground_batch(&self, requests: &[BatchRequest<'_>]) -> Vec<Result<Vec<Grounding>, GroundingError>> {
        requests.iter().map(|r| self.ground(r.frame, r.prompts)).collect()
    }

    /// A stable hash of the weights or script behind the answers, for provenance.
    fn weights_hash(&self) -> Option<String> {
        None
    }

    /// The precision a learned model computes in and why it was chosen, for the run record
    /// (`None` for plugins without one).
    fn precision(&self) -> Option<(Precision, String)> {
        None
    }

    /// Check that every prompt is in the vocabulary, naming the nearest known one.
    fn check_prompts(&self, prompts: &[Affordance]) -> Result<(), GroundingError> {
        let vocab = self.vocabulary();
        for p in prompts {
            if !vocab.contains(p) {
                return Err(GroundingError::UnknownPrompt {
                    plugin: self.name().to_owned(),
                    prompt: p.to_string(),
                    suggestion: crate::vocab::nearest(p.as_str(), vocab.iter().map(|a| a.as_str())).map(str::to_owned),
                });
            }
        }
        Ok(())
    }
}

/// A constructor of a plugin from its typed configuration.
pub type PluginConstructor =
    Box<dyn Fn(&PluginConfig) -> Result<Box<dyn GroundingPlugin>, GroundingError> + Send + Sync>;

/// Maps plugin names to constructors; the CLI picks a plugin by name.
#[derive(Default)]
pub struct PluginRegistry {
    constructors: BTreeMap<String, PluginConstructor>,
}

impl PluginRegistry {
    pub fn new() -> Self {
        Self::default()
    }

    /// A registry holding the plugins that live in core (`scripted`).
    pub fn with_core_plugins() -> Self {
        let mut r = Self::new();
        r.register("scripted", |cfg| {
            Ok(Box::new(crate::scripted::ScriptedPlugin::from_config(cfg)?) as Box<dyn GroundingPlugin>)
        });
        r
    }

    /// Register (or replace) a constructor.
    pub fn register(
        &mut self,
        name: &str,
        ctor: impl Fn(&PluginConfig) -> Result<Box<dyn GroundingPlugin>, GroundingError> + Send + Sync + 'static,
    ) {
        self.constructors.insert(name.to_owned(), Box::new(ctor));
    }

    /// Registered names, sorted.
    pub fn names(&self) -> Vec<String> {
        self.constructors.keys().cloned().collect()
    }

    /// Build the named plugin.
    pub fn create(&self, name: &str, config: &PluginConfig) -> Result<Box<dyn GroundingPlugin>, GroundingError> {
        let ctor = self
            .constructors
            .get(name)
            .ok_or_else(|| GroundingError::UnknownPlugin { name: name.to_owned(), known: self.names() })?;
        ctor(config)
    }
}
