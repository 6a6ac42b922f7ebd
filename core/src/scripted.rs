//! The scripted grounding plugin: replays heatmaps from a script file instead of running a
//! model. Per prompt the script lists answers (Gaussian blobs or a `.npy` heatmap file, with
//! an optional confidence); the n-th grounding of a prompt takes the n-th answer and the last
//! one repeats. A prompt of the vocabulary without answers gets an empty map of confidence 0.
//!
//! ```yaml
//! size: [224, 224]            # width, height of every heatmap
//! prompts:
//!   grasp_sleeve:
//!     - confidence: 0.2        # first grounding: low, so the planner retries
//!       blobs: [{ x: 40, y: 60, sigma: 8 }]
//!     - blobs: [{ x: 40, y: 60, sigma: 8 }, { x: 184, y: 60, sigma: 8, peak: 0.9 }]
//!   put_center:
//!     - file: center.npy       # relative to the script's folder, and inside it
//! ```

use crate::grounding::{Grounding, GroundingError, GroundingPlugin, PluginConfig};
use crate::{Affordance, Frame, Heatmap};
use serde::Deserialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

const NAME: &str = "scripted";

/// Largest heatmap side a script may ask for.
pub const MAX_SIDE: usize = 2048;
/// Most heatmap pixels all answers of a script may hold together.
pub const MAX_PIXELS: usize = 16 << 20;
/// Most blob evaluations (blobs times pixels) a script may ask for.
pub const MAX_BLOB_PIXELS: usize = 64 << 20;

/// The embedded demo script: plausible answers for all 15 AGDDO15 prompts on a 224x224 view.
pub const DEMO_SCRIPT: &str = include_str!("../assets/demo-script.yaml");

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct ScriptFile {
    size: [usize; 2],
    #[serde(default)]
    vocabulary: Option<Vec<Affordance>>,
    prompts: BTreeMap<Affordance, Vec<AnswerSpec>>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct AnswerSpec {
    #[serde(default)]
    confidence: Option<f32>,
    #[serde(default)]
    blobs: Vec<Blob>,
    #[serde(default)]
    file: Option<PathBuf>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct Blob {
    x: f32,
    y: f32,
    #[serde(default = "default_sigma")]
    sigma: f32,
    #[serde(default = "default_peak")]
    peak: f32,
}

fn default_sigma() -> f32 {
    8.0
}
fn default_peak() -> f32 {
    1.0
}

/// Replays scripted heatmaps.
pub struct ScriptedPlugin {
    vocabulary: Vec<Affordance>,
    answers: HashMap<Affordance, Vec<(Heatmap, f32)>>,
    size: [usize; 2],
    calls: Mutex<HashMap<Affordance, usize>>,
    hash: String,
}

impl ScriptedPlugin {
    /// Build from the `script` path of a config, or the embedded demo script when none.
    pub fn from_config(cfg: &PluginConfig) -> Result<Self, GroundingError> {
        match &cfg.script {
            Some(path) => Self::from_file(path),
            None => Self::from_text(DEMO_SCRIPT, Path::new("<embedded demo script>"), Path::new(".")),
        }
    }

    /// Load a script file; heatmap files are relative to its folder.
    pub fn from_file(path: &Path) -> Result<Self, GroundingError> {
        let text = std::fs::read_to_string(path).map_err(|e| bad(path, &e.to_string()))?;
        Self::from_text(&text, path, path.parent().unwrap_or(Path::new(".")))
    }

    /// Parse script text; `source` names it in errors, `dir` resolves heatmap files.
    pub fn from_text(text: &str, source: &Path, dir: &Path) -> Result<Self, GroundingError> {
        crate::readers::check_text_len("the script", text.len()).map_err(|e| bad(source, &e))?;
        let script: ScriptFile = serde_yaml::from_str(text).map_err(|e| bad(source, &e.to_string()))?;
        let [w, h] = script.size;
        if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
            return Err(bad(source, &format!("size must be 1 to {MAX_SIDE} a side, got {w}x{h}")));
        }
        let answers_total: usize = script.prompts.values().map(Vec::len).sum();
        let blobs_total: usize = script.prompts.values().flatten().map(|a| a.blobs.len()).sum();
        if answers_total.saturating_mul(w * h) > MAX_PIXELS || blobs_total.saturating_mul(w * h) > MAX_BLOB_PIXELS {
            return Err(bad(
                source,
                &format!("{answers_total} answers with {blobs_total} blobs of {w}x{h} exceed the script limits"),
            ));
        }
        let vocabulary = script.vocabulary.unwrap_or_else(crate::vocab::agddo15_affordances);
        let mut answers = HashMap::new();
        for (prompt, specs) in script.prompts {
            if !vocabulary.contains(&prompt) {
                return Err(bad(source, &format!("prompt `{prompt}` is not in the script's vocabulary")));
            }
            let mut list = Vec::new();
            for (i, spec) in specs.into_iter().enumerate() {
                let at = |m: &str| bad(source, &format!("prompt `{prompt}` answer {i}: {m}"));
                let heat = match &spec.file {
                    Some(f) => {
                        let name = f.to_string_lossy();
                        let origin = crate::confine::Origin { what: "heatmap file", origin: source };
                        let path = crate::confine::resolve(dir, &name, origin).map_err(|e| at(&e.to_string()))?;
                        let map = Heatmap::read_npy(&path).map_err(|e| at(&e.to_string()))?;
                        if map.width() != w || map.height() != h {
                            return Err(at(&format!(
                                "heatmap is {}x{}, script size is {w}x{h}",
                                map.width(),
                                map.height()
                            )));
                        }
                        map
                    }
                    None => {
                        let mut map = Heatmap::zeros(w, h);
                        for b in &spec.blobs {
                            let finite = b.x.is_finite() && b.y.is_finite() && b.sigma.is_finite();
                            if !finite || b.sigma <= 0.0 || !(0.0..=1.0).contains(&b.peak) {
                                return Err(at("blob x, y must be finite, sigma > 0 and peak in [0, 1]"));
                            }
                            map.add_gaussian_max(b.x, b.y, b.sigma, b.peak);
                        }
                        map
                    }
                };
                let conf = spec.confidence.unwrap_or_else(|| heat.max());
                if !(0.0..=1.0).contains(&conf) {
                    return Err(at("confidence must be in [0, 1]"));
                }
                list.push((heat, conf));
            }
            if list.is_empty() {
                return Err(bad(source, &format!("prompt `{prompt}` has no answers")));
            }
            answers.insert(prompt, list);
        }
        use sha2::Digest;
        let hash = format!("sha256:{:x}", sha2::Sha256::digest(text.as_bytes()));
        Ok(Self { vocabulary, answers, size: [w, h], calls: Mutex::new(HashMap::new()), hash })
    }
}

fn bad(source: &Path, reason: &str) -> GroundingError {
    GroundingError::Weights { plugin: NAME.into(), path: source.to_owned(), reason: reason.to_owned() }
}

impl GroundingPlugin for ScriptedPlugin {
    fn name(&self) -> &str {
        NAME
    }

    fn vocabulary(&self) -> &[Affordance] {
        &self.vocabulary
    }

    fn weights_hash(&self) -> Option<String> {
        Some(self.hash.clone())
    }

    fn ground(&self, _frame: &Frame, prompts: &[Affordance]) -> Result<Vec<Grounding>, GroundingError> {
        self.check_prompts(prompts)?;
        let mut calls = self
            .calls
            .lock()
            .map_err(|_| GroundingError::Backend { plugin: NAME.into(), reason: "call counter poisoned".into() })?;
        Ok(prompts
            .iter()
            .map(|p| {
                let n = calls.entry(p.clone()).or_insert(0);
                let (heatmap, confidence) = match self.answers.get(p) {
                    Some(list) => list[(*n).min(list.len() - 1)].clone(),
                    None => (Heatmap::zeros(self.size[0], self.size[1]), 0.0),
                };
                *n += 1;
                Grounding { prompt: p.clone(), heatmap, confidence }
            })
            .collect())
    }
}
