//! Evaluation of any grounding plugin on the test split of an AGDDO15-layout data set, as the
//! OS-AGDO (IROS 2025) and OOAL (CVPR 2024) evaluations do: for every test image and its one
//! ground-truth affordance, the plugin's map for that affordance is scored with KLD, SIM and
//! NSS ([`crate::metrics`]) and the scores are averaged over all images, per affordance and per
//! object category.
//!
//! A constant prediction has no location (the reference formulas divide by zero there): it is
//! scored as the uniform map (p = 1 / N, NSS 0) and counted, so a plugin that answers nothing
//! is not rewarded by leaving images out. A test image whose ground truth is empty or constant
//! is skipped with its reason. When a synthetic data set holds the view's RGB-D frame
//! directory (`frames/<category>/<name>/`), its depth and intrinsics are attached to the frame.

use crate::dataset::{Dataset, DatasetError, TestEntry, TestSample};
use crate::metrics::{self, Metrics, MetricsError};
use crate::synth::FRAMES_DIR;
use crate::{Frame, GroundingError, GroundingPlugin, Heatmap};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Why an evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Dataset(Box<DatasetError>),
    #[error("data set {root}: the test split is empty")]
    NoTestImages { root: String },
    #[error("grounding {image} ({affordance}): {source}")]
    Grounding {
        image: String,
        affordance: String,
        #[source]
        source: Box<GroundingError>,
    },
    #[error("grounding {image}: plugin `{plugin}` answered {got} maps for 1 prompt")]
    Answer { image: String, plugin: String, got: usize },
    #[error("no test image could be scored ({skipped} skipped)")]
    NothingScored { skipped: usize },
}

impl From<DatasetError> for EvalError {
    fn from(e: DatasetError) -> Self {
        Self::Dataset(Box::new(e))
    }
}

/// The score of one test image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleScore {
    pub affordance: String,
    pub category: String,
    pub name: String,
    pub image: PathBuf,
    pub kld: f64,
    pub sim: f64,
    pub nss: f64,
    /// The prediction was constant and was scored as the uniform map.
    pub constant_prediction: bool,
}

impl SampleScore {
    pub fn metrics(&self) -> Metrics {
        Metrics { kld: self.kld, sim: self.sim, nss: self.nss }
    }

    /// `affordance/category/name`, unique within a data set.
    pub fn key(&self) -> String {
        format!("{}/{}/{}", self.affordance, self.category, self.name)
    }
}

/// A test image that could not be scored, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Skipped {
    pub image: PathBuf,
    pub affordance: String,
    pub reason: String,
}

/// Mean metrics of a group of images.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GroupScore {
    pub count: usize,
    pub kld: f64,
    pub sim: f64,
    pub nss: f64,
}

impl GroupScore {
    fn of<'a>(scores: impl Iterator<Item = &'a SampleScore>) -> Option<Self> {
        let all: Vec<Metrics> = scores.map(SampleScore::metrics).collect();
        Metrics::mean(&all).map(|m| Self { count: all.len(), kld: m.kld, sim: m.sim, nss: m.nss })
    }

    pub fn metrics(&self) -> Metrics {
        Metrics { kld: self.kld, sim: self.sim, nss: self.nss }
    }
}

/// Every score of one plugin on one test split, with the means.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub plugin: String,
    pub weights_hash: Option<String>,
    pub data: PathBuf,
    /// Mean over every scored image.
    pub mean: GroupScore,
    pub per_affordance: BTreeMap<String, GroupScore>,
    pub per_object: BTreeMap<String, GroupScore>,
    /// Images whose prediction was constant (scored as uniform).
    pub constant_predictions: usize,
    pub samples: Vec<SampleScore>,
    pub skipped: Vec<Skipped>,
}

impl EvalReport {
    /// Aggregate per-image scores.
    pub fn from_scores(
        plugin: &str,
        weights_hash: Option<String>,
        data: PathBuf,
        samples: Vec<SampleScore>,
        skipped: Vec<Skipped>,
    ) -> Result<Self, EvalError> {
        let mean = GroupScore::of(samples.iter()).ok_or(EvalError::NothingScored { skipped: skipped.len() })?;
        let group = |key: fn(&SampleScore) -> &str| -> BTreeMap<String, GroupScore> {
            let mut names: Vec<&str> = samples.iter().map(key).collect();
            names.sort_unstable();
            names.dedup();
            names
                .into_iter()
                .filter_map(|n| GroupScore::of(samples.iter().filter(|s| key(s) == n)).map(|g| (n.to_owned(), g)))
                .collect()
        };
        let per_affordance = group(|s| s.affordance.as_str());
        let per_object = group(|s| s.category.as_str());
        let constant_predictions = samples.iter().filter(|s| s.constant_prediction).count();
        Ok(Self {
            plugin: plugin.to_owned(),
            weights_hash,
            data,
            mean,
            per_affordance,
            per_object,
            constant_predictions,
            samples,
            skipped,
        })
    }

    /// Samples sorted from the lowest KLD (best) to the highest (worst).
    pub fn ranked_by_kld(&self) -> Vec<&SampleScore> {
        let mut v: Vec<&SampleScore> = self.samples.iter().collect();
        v.sort_by(|a, b| a.kld.total_cmp(&b.kld));
        v
    }
}

/// Score one prediction against one grey ground truth; a constant prediction is scored as the
/// uniform map (second value `true`).
pub fn score(pred: &Heatmap, gt: &image::GrayImage) -> Result<(Metrics, bool), MetricsError> {
    match metrics::evaluate(pred, gt) {
        Err(MetricsError::ConstantPrediction) => {
            let g = metrics::prepare_ground_truth(gt)?;
            let sum: f64 = g.iter().sum();
            if sum <= 0.0 {
                return Err(MetricsError::EmptyGroundTruth);
            }
            let u = 1.0 / g.len() as f64;
            let kld =
                g.iter().map(|&v| v / sum).map(|g| g * (g / (u + metrics::KLD_EPS) + metrics::KLD_EPS).ln()).sum();
            let sim = g.iter().map(|&v| (v / sum).min(u)).sum();
            Ok((Metrics { kld, sim, nss: 0.0 }, true))
        }
        other => other.map(|m| (m, false)),
    }
}

/// The frame a plugin sees for a test entry: the test photo, plus the depth and intrinsics of
/// the view's frame directory when the data set has one of the same size. The id is the same
/// for every entry of one view, so per-frame caches are reused across its affordances.
pub fn frame_for(dataset: &Dataset, entry: &TestEntry, sample: &TestSample) -> Frame {
    let view = format!("{}/{}", entry.category.as_str(), entry.name);
    let id = view.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3));
    let mut frame = Frame::rgb_only(id, sample.rgb.clone());
    let dir = dataset.root.join(FRAMES_DIR).join(entry.category.as_str()).join(&entry.name);
    if dir.is_dir() {
        match Frame::load_dir(&dir, id, false) {
            Ok(f) if f.rgb.dimensions() == sample.rgb.dimensions() => {
                let depth_fits =
                    f.depth.as_ref().is_none_or(|d| (d.width, d.height) == (sample.rgb.width(), sample.rgb.height()));
                if depth_fits {
                    frame.depth = f.depth;
                    frame.intrinsics = f.intrinsics;
                }
            }
            Ok(_) => tracing::debug!(dir = %dir.display(), "frame directory has another size; colour only"),
            Err(e) => tracing::debug!(dir = %dir.display(), error = %e, "frame directory unreadable; colour only"),
        }
    }
    frame
}

/// Ask `plugin` for the map of the entry's affordance on `frame`.
pub fn ground_entry(plugin: &dyn GroundingPlugin, entry: &TestEntry, frame: &Frame) -> Result<Heatmap, EvalError> {
    let image = entry.image.display().to_string();
    let mut answer =
        plugin.ground(frame, std::slice::from_ref(&entry.affordance)).map_err(|source| EvalError::Grounding {
            image: image.clone(),
            affordance: entry.affordance.to_string(),
            source: Box::new(source),
        })?;
    if answer.len() != 1 {
        return Err(EvalError::Answer { image, plugin: plugin.name().to_owned(), got: answer.len() });
    }
    Ok(answer.remove(0).heatmap)
}

/// The score record of an entry, or why it was skipped.
pub fn score_entry(entry: &TestEntry, pred: &Heatmap, gt: &image::GrayImage) -> Result<SampleScore, Skipped> {
    match score(pred, gt) {
        Ok((m, constant_prediction)) => Ok(SampleScore {
            affordance: entry.affordance.to_string(),
            category: entry.category.to_string(),
            name: entry.name.clone(),
            image: entry.image.clone(),
            kld: m.kld,
            sim: m.sim,
            nss: m.nss,
            constant_prediction,
        }),
        Err(e) => {
            Err(Skipped { image: entry.image.clone(), affordance: entry.affordance.to_string(), reason: e.to_string() })
        }
    }
}

/// Test entries in the order that keeps each view's affordances together (category, name,
/// affordance), so per-frame caches hit.
pub fn view_order(dataset: &Dataset) -> Vec<&TestEntry> {
    let mut v: Vec<&TestEntry> = dataset.test.iter().collect();
    v.sort_by(|a, b| (&a.category, &a.name, a.channel).cmp(&(&b.category, &b.name, b.channel)));
    v
}

/// Seed and frame of a world data set's image name (`<category>_s<seed>_f<frame>`, as
/// `agdo synth --world` names them).
pub fn world_seed_and_frame(name: &str) -> Option<(u64, u64)> {
    let (rest, frame) = name.rsplit_once("_f")?;
    let (_, seed) = rest.rsplit_once("_s")?;
    Some((seed.parse().ok()?, frame.parse().ok()?))
}

/// Test entries that show each category at `stages` stages of organizing, for a picture of a
/// plugin's maps as the cloth changes: of each category's first run (lowest seed) the frames
/// spread evenly from its first to its last, one entry per frame, with the affordance that
/// `preferred` names for that image (e.g. the prompt of the step that frame was grounded for)
/// where it has one, else the first in channel order. Names that are not world names count as
/// frames of one run, in name order. Sorted by category, then frame.
pub fn stage_picks<'a>(
    entries: &'a [TestEntry],
    stages: usize,
    preferred: &BTreeMap<String, String>,
) -> Vec<&'a TestEntry> {
    let mut by_category: BTreeMap<&str, Vec<&TestEntry>> = BTreeMap::new();
    for e in entries {
        by_category.entry(e.category.as_str()).or_default().push(e);
    }
    let mut picks = Vec::new();
    for list in by_category.values() {
        let key = |e: &TestEntry| world_seed_and_frame(&e.name).unwrap_or((0, 0));
        let Some(seed) = list.iter().map(|e| key(e).0).min() else { continue };
        let mut names: Vec<&str> = list.iter().filter(|e| key(e).0 == seed).map(|e| e.name.as_str()).collect();
        names.sort_by_key(|n| (world_seed_and_frame(n).map(|k| k.1), *n));
        names.dedup();
        let n = names.len();
        let mut chosen: Vec<&str> = match stages {
            0 => Vec::new(),
            1 => names.first().copied().into_iter().collect(),
            k => (0..k.min(n)).map(|i| names[i * (n - 1) / (k.min(n) - 1).max(1)]).collect(),
        };
        chosen.dedup();
        for name in chosen {
            let mut shown: Vec<&TestEntry> = list.iter().copied().filter(|e| e.name == name).collect();
            shown.sort_by_key(|e| e.channel);
            let wanted = preferred.get(name);
            let pick = shown.iter().find(|e| wanted.is_some_and(|w| e.affordance.as_str() == w)).or(shown.first());
            picks.extend(pick.copied());
        }
    }
    picks
}

/// What [`evaluate_plugin`] reports after each image.
pub struct EvalProgress<'a> {
    pub done: usize,
    pub total: usize,
    pub entry: &'a TestEntry,
    pub score: Option<&'a SampleScore>,
}

/// Run `plugin` over the whole test split and aggregate the scores.
#[tracing::instrument(skip_all, fields(plugin = plugin.name(), root = %dataset.root.display()))]
pub fn evaluate_plugin(
    plugin: &dyn GroundingPlugin,
    dataset: &Dataset,
    mut progress: impl FnMut(&EvalProgress<'_>),
) -> Result<EvalReport, EvalError> {
    if dataset.test.is_empty() {
        return Err(EvalError::NoTestImages { root: dataset.root.display().to_string() });
    }
    let order = view_order(dataset);
    let (mut samples, mut skipped) = (Vec::new(), Vec::new());
    for (i, entry) in order.iter().enumerate() {
        let sample = entry.load()?;
        let frame = frame_for(dataset, entry, &sample);
        let pred = ground_entry(plugin, entry, &frame)?;
        match score_entry(entry, &pred, &sample.gt) {
            Ok(s) => samples.push(s),
            Err(s) => {
                tracing::warn!(image = %s.image.display(), reason = %s.reason, "test image skipped");
                skipped.push(s);
            }
        }
        let last = samples.last().filter(|s| s.image == entry.image);
        progress(&EvalProgress { done: i + 1, total: order.len(), entry, score: last });
    }
    EvalReport::from_scores(plugin.name(), plugin.weights_hash(), dataset.root.clone(), samples, skipped)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn blob(cx: f32, cy: f32) -> Heatmap {
        let mut m = Heatmap::zeros(32, 32);
        m.add_gaussian_max(cx, cy, 3.0, 1.0);
        m
    }

    fn entry(category: &str, name: &str, affordance: &str, channel: usize) -> TestEntry {
        TestEntry {
            affordance: crate::Affordance::new(affordance).unwrap(),
            channel,
            category: crate::Category::new(category).unwrap(),
            name: name.to_owned(),
            image: PathBuf::from(format!("{name}.jpg")),
            gt: PathBuf::from(format!("{name}.png")),
        }
    }

    #[test]
    fn stage_picks_spread_over_the_first_run_and_prefer_the_step_prompt() {
        assert_eq!(world_seed_and_frame("long_T-shirt_s1001_f12"), Some((1001, 12)));
        assert_eq!(world_seed_and_frame("view_3"), None);
        let mut entries = Vec::new();
        for f in 0..7 {
            entries.push(entry("towel", &format!("towel_s1001_f{f}"), "pick", 10));
            entries.push(entry("towel", &format!("towel_s1001_f{f}"), "place", 11));
            entries.push(entry("towel", &format!("towel_s1002_f{f}"), "pick", 10));
        }
        entries.push(entry("hat", "hat_s1001_f0", "grasp_hat", 2));
        let preferred: BTreeMap<String, String> = [("towel_s1001_f3".to_owned(), "place".to_owned())].into();
        let picks = stage_picks(&entries, 3, &preferred);
        let got: Vec<(&str, &str)> = picks.iter().map(|e| (e.name.as_str(), e.affordance.as_str())).collect();
        assert_eq!(
            got,
            [
                ("hat_s1001_f0", "grasp_hat"),
                ("towel_s1001_f0", "pick"),
                ("towel_s1001_f3", "place"),
                ("towel_s1001_f6", "pick")
            ]
        );
        assert!(stage_picks(&entries, 0, &preferred).is_empty());
        assert_eq!(stage_picks(&entries, 1, &preferred).len(), 2);
    }

    #[test]
    fn constant_prediction_scores_as_uniform() {
        let gt = crate::dataset::heatmap_to_grey(&blob(10.0, 12.0));
        let (m, constant) = score(&Heatmap::zeros(32, 32), &gt).unwrap();
        assert!(constant);
        let (good, constant) = score(&blob(10.0, 12.0), &gt).unwrap();
        assert!(!constant);
        assert!(m.kld > good.kld && m.sim < good.sim && m.nss == 0.0, "{m:?} vs {good:?}");
        // Uniform vs a flat-ish prediction: a barely varying map scores close to uniform.
        let flat = Heatmap::from_fn(32, 32, |x, _| 0.5 + 1e-3 * x as f32 / 32.0);
        let (f, _) = score(&flat, &gt).unwrap();
        assert!((f.kld - m.kld).abs() < 0.5, "{f:?} vs {m:?}");
    }

    #[test]
    fn groups_average_their_members() {
        let mk = |aff: &str, cat: &str, kld: f64| SampleScore {
            affordance: aff.into(),
            category: cat.into(),
            name: format!("{cat}_{kld}"),
            image: PathBuf::from("x.jpg"),
            kld,
            sim: kld / 10.0,
            nss: -kld,
            constant_prediction: false,
        };
        let samples = vec![mk("pick", "towel", 1.0), mk("pick", "bag", 3.0), mk("hang", "bag", 5.0)];
        let r = EvalReport::from_scores("p", None, PathBuf::new(), samples, Vec::new()).unwrap();
        assert_eq!(r.mean.count, 3);
        assert!((r.mean.kld - 3.0).abs() < 1e-12);
        assert!((r.per_affordance["pick"].kld - 2.0).abs() < 1e-12);
        assert!((r.per_object["bag"].kld - 4.0).abs() < 1e-12);
        assert_eq!(r.ranked_by_kld()[0].kld, 1.0);
        assert!(EvalReport::from_scores("p", None, PathBuf::new(), Vec::new(), Vec::new()).is_err());
    }
}
