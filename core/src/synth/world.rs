//! A data set from the simulated cell (`agdo synth --world`): the frames that the steps of
//! seeded `agdo organize --world` runs were grounded on, at every stage of organizing, each
//! labelled with the ground truth of [`crate::world::labels`] (the template's interaction points
//! carried on the cloth, kept where the camera sees them, splatted with the AGDDO15 kernel).
//!
//! A run directory gives its scene (`scene/scene.json`), its record (`record.jsonl`: each `step`
//! event names its prompt and the frame it grounded on) and its kept frames (`frames/<id>/`
//! with `cloth.json`, the cloth's vertices when the frame was rendered). Frame `k` of the record
//! is the kept frame with the largest id not above `k`, as the replay reads it.
//!
//! Splits, written in the AGDDO15 layout of [`crate::dataset`]:
//! - one-shot (`one-shot-seen/<category>`): per category, the training frame that shows the
//!   most of the category's affordances (the first of those), all its maps;
//! - many-shot (`many-shot-seen/<category>/<name>`): every training frame, all its maps;
//! - test (`Seen/testset/...`): every frame of the test runs, one entry per affordance it shows.
//!
//! `world-frames.jsonl` at the root says per image its split, category, seed, run, steps,
//! prompts and frame, the kernel width, and every point with its pixel and why it is hidden.

use crate::dataset::{DatasetError, DatasetWriter};
use crate::frame::Frame;
use crate::heatmap::Heatmap;
use crate::vocab::AGDDO15_AFFORDANCES;
use crate::world::labels::{self, Hidden, LabelError, SeenPoint};
use crate::world::scene::{SCENE_FILE, read_scene};
use crate::{Affordance, Category};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// File of a kept frame holding the cloth's vertices when it was rendered.
pub const CLOTH_FILE: &str = "cloth.json";
/// File at the data set's root describing every image.
pub const FRAMES_INDEX_FILE: &str = "world-frames.jsonl";

/// Why a run could not be labelled or the data set written.
#[derive(Debug, thiserror::Error)]
pub enum WorldSynthError {
    #[error("{path}: {reason}")]
    Read { path: String, reason: String },
    #[error("{path}: {reason}")]
    Write { path: String, reason: String },
    #[error("run {run}: its record grounds no step on a kept frame of the simulated cell")]
    NoFrames { run: String },
    #[error(
        "{path}: no {CLOTH_FILE} beside the frame, so the cloth's vertices when it was rendered are unknown \
         (a run of the simulated cell from before frames carried them, or not a simulated run)"
    )]
    NoCloth { path: String },
    #[error("{split} split: {category} has no `{prompt}` point in its template, yet a step grounds it")]
    NoSuchPoint { split: &'static str, category: String, prompt: String },
    #[error("{split} split: `{prompt}` of {category} is hidden on every one of its {frames} frames")]
    HiddenEverywhere { split: &'static str, category: String, prompt: String, frames: usize },
    #[error("{split} split would be empty: {reason}")]
    EmptySplit { split: &'static str, reason: String },
    #[error(transparent)]
    Label(#[from] LabelError),
    #[error(transparent)]
    Dataset(#[from] DatasetError),
}

fn read_err(p: &Path, reason: impl ToString) -> WorldSynthError {
    WorldSynthError::Read { path: p.display().to_string(), reason: reason.to_string() }
}

/// One kept frame of a run, labelled.
#[derive(Debug, Clone)]
pub struct LabelledFrame {
    /// `<category>_s<seed>_f<frame>`: unique in a data set of distinct seeds per category.
    pub name: String,
    pub category: Category,
    pub seed: u64,
    pub run: String,
    /// The steps grounded on this frame and their prompts, in record order.
    pub steps: Vec<(String, String)>,
    pub frame: u64,
    pub rgb: image::RgbImage,
    pub sigma_px: f64,
    pub seen: Vec<SeenPoint>,
    /// A map per affordance with a visible point.
    pub maps: BTreeMap<String, Heatmap>,
}

impl LabelledFrame {
    /// The 15 maps in AGDDO15 channel order, zero where this frame shows none.
    pub fn channels(&self) -> Vec<Heatmap> {
        let (w, h) = (self.rgb.width() as usize, self.rgb.height() as usize);
        AGDDO15_AFFORDANCES.iter().map(|a| self.maps.get(*a).cloned().unwrap_or_else(|| Heatmap::zeros(w, h))).collect()
    }
}

/// What labelling needs of a run's record.
struct RunRecord {
    category: String,
    seed: u64,
    /// Every `step` event: (step, prompt, frame id).
    steps: Vec<(String, String, u64)>,
}

/// The `step` events of a record and the run's category and seed.
fn read_record(run_dir: &Path) -> Result<RunRecord, WorldSynthError> {
    let path = run_dir.join("record.jsonl");
    let text = std::fs::read_to_string(&path).map_err(|e| read_err(&path, e))?;
    let (mut category, mut seed, mut steps) = (None, None, Vec::new());
    for (n, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let e: serde_json::Value =
            serde_json::from_str(line).map_err(|e| read_err(&path, format!("line {}: {e}", n + 1)))?;
        match e["event"].as_str() {
            Some("run_config") => {
                category = e["category"].as_str().map(str::to_owned);
                seed = e["world"]["seed"].as_u64();
            }
            Some("step") => {
                if let (Some(s), Some(p), Some(f)) = (e["step"].as_str(), e["prompt"].as_str(), e["frame"].as_u64()) {
                    steps.push((s.to_owned(), p.to_owned(), f));
                }
            }
            _ => {}
        }
    }
    let category = category.ok_or_else(|| read_err(&path, "no run_config event naming the category"))?;
    let seed =
        seed.ok_or_else(|| read_err(&path, "the run_config event names no world seed (not a run of the cell)"))?;
    Ok(RunRecord { category, seed, steps })
}

/// Kept frame ids of a run, ascending.
fn kept_frames(run_dir: &Path) -> Result<Vec<u64>, WorldSynthError> {
    let dir = run_dir.join("frames");
    let mut ids: Vec<u64> = std::fs::read_dir(&dir)
        .map_err(|e| read_err(&dir, e))?
        .filter_map(|e| e.ok())
        .filter_map(|e| e.file_name().to_str().and_then(|n| n.parse().ok()))
        .collect();
    ids.sort_unstable();
    Ok(ids)
}

/// The content of [`CLOTH_FILE`].
#[derive(Serialize, Deserialize)]
struct Cloth<'a> {
    vertices: std::borrow::Cow<'a, [[f64; 3]]>,
}

/// Write the cloth's vertices (world frame, metres) beside a kept frame in `dir`.
pub fn write_cloth(dir: &Path, vertices: &[[f64; 3]]) -> std::io::Result<()> {
    let text = serde_json::to_string(&Cloth { vertices: vertices.into() }).map_err(std::io::Error::other)?;
    std::fs::write(dir.join(CLOTH_FILE), text)
}

fn read_cloth(dir: &Path) -> Result<Vec<[f64; 3]>, WorldSynthError> {
    let path = dir.join(CLOTH_FILE);
    if !path.is_file() {
        return Err(WorldSynthError::NoCloth { path: dir.display().to_string() });
    }
    let text = std::fs::read_to_string(&path).map_err(|e| read_err(&path, e))?;
    let cloth: Cloth = serde_json::from_str(&text).map_err(|e| read_err(&path, e))?;
    Ok(cloth.vertices.into_owned())
}

/// The prompt of the first step each image of a world data set was grounded for (image name ->
/// prompt), from its [`FRAMES_INDEX_FILE`]; empty for a data set without one.
pub fn step_prompts(root: &Path) -> Result<BTreeMap<String, String>, WorldSynthError> {
    let path = root.join(FRAMES_INDEX_FILE);
    let mut out = BTreeMap::new();
    if !path.is_file() {
        return Ok(out);
    }
    let text = std::fs::read_to_string(&path).map_err(|e| read_err(&path, e))?;
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let v: serde_json::Value =
            serde_json::from_str(line).map_err(|e| read_err(&path, format!("line {}: {e}", i + 1)))?;
        if let (Some(name), Some(prompt)) = (v["name"].as_str(), v["steps"][0]["prompt"].as_str()) {
            out.insert(name.to_owned(), prompt.to_owned());
        }
    }
    Ok(out)
}

/// Label every kept frame a step of the run grounded on.
#[tracing::instrument(skip_all, fields(run = %run_dir.display()))]
pub fn label_run(run_dir: &Path) -> Result<Vec<LabelledFrame>, WorldSynthError> {
    let run = run_dir.file_name().and_then(|n| n.to_str()).unwrap_or("run").to_owned();
    let RunRecord { category, seed, steps } = read_record(run_dir)?;
    let scene_path = run_dir.join("scene").join(SCENE_FILE);
    let scene = read_scene(&scene_path).map_err(|e| read_err(&scene_path, e))?;
    let points = labels::label_points(&scene)?;
    let kept = kept_frames(run_dir)?;
    let cat = Category::new(&category).map_err(|e| read_err(run_dir, e))?;
    // Steps by the kept frame they grounded on.
    let mut by_frame: BTreeMap<u64, Vec<(String, String)>> = BTreeMap::new();
    for (step, prompt, id) in steps {
        if let Some(k) = kept.iter().rev().find(|k| **k <= id) {
            by_frame.entry(*k).or_default().push((step, prompt));
        }
    }
    if by_frame.is_empty() {
        return Err(WorldSynthError::NoFrames { run });
    }
    let mut out = Vec::with_capacity(by_frame.len());
    for (id, steps) in by_frame {
        let dir = run_dir.join("frames").join(id.to_string());
        let frame = Frame::load_dir(&dir, id, true).map_err(|e| read_err(&dir, e))?;
        let cloth = read_cloth(&dir)?;
        let seen = labels::observe(&scene, &points, &cloth, frame.depth.as_ref())?;
        let sigma_px = labels::sigma_px(&scene, &cloth);
        let maps = labels::heatmaps(&scene, &seen, sigma_px);
        out.push(LabelledFrame {
            name: format!("{category}_s{seed}_f{id}"),
            category: cat.clone(),
            seed,
            run: run.clone(),
            steps,
            frame: id,
            rgb: frame.rgb,
            sigma_px,
            seen,
            maps,
        });
    }
    tracing::debug!(frames = out.len(), "run labelled");
    Ok(out)
}

/// What the world data set holds.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct WorldSynthSummary {
    pub one_shot: usize,
    pub many_shot: usize,
    pub test_images: usize,
    /// Per category: training frames, test frames, test images.
    pub per_category: BTreeMap<String, [usize; 3]>,
    /// How often a point was hidden, by reason, over every frame.
    pub hidden: BTreeMap<String, usize>,
}

/// Every prompt a split's steps ground in a category must show on at least one frame of that
/// category in the split (not necessarily the frame it was grounded on: a misfold may cover it
/// there, and that frame then has no ground truth for it).
fn check_prompts_seen(split: &'static str, frames: &[LabelledFrame]) -> Result<(), WorldSynthError> {
    let mut visible: BTreeMap<String, BTreeSet<&str>> = BTreeMap::new();
    let mut count: BTreeMap<String, usize> = BTreeMap::new();
    for f in frames {
        visible.entry(f.category.to_string()).or_default().extend(f.maps.keys().map(String::as_str));
        *count.entry(f.category.to_string()).or_default() += 1;
    }
    for f in frames {
        for (_, prompt) in &f.steps {
            let category = f.category.to_string();
            if !f.seen.iter().any(|p| &p.affordance == prompt) {
                return Err(WorldSynthError::NoSuchPoint { split, category, prompt: prompt.clone() });
            }
            if !visible.get(&category).is_some_and(|v| v.contains(prompt.as_str())) {
                let frames = count.get(&category).copied().unwrap_or(0);
                return Err(WorldSynthError::HiddenEverywhere { split, category, prompt: prompt.clone(), frames });
            }
        }
    }
    Ok(())
}

/// Write the data set under `root` from the labelled frames of the training and the test runs;
/// `on_image` is called with each frame's name once its images are written (every training
/// frame, then every test frame; the one-shot examples are copies of training frames).
pub fn write_world_dataset(
    root: &Path,
    train: &[LabelledFrame],
    test: &[LabelledFrame],
    mut on_image: impl FnMut(&str),
) -> Result<WorldSynthSummary, WorldSynthError> {
    for (split, frames) in [("train", train), ("test", test)] {
        if frames.is_empty() {
            return Err(WorldSynthError::EmptySplit { split, reason: "no labelled frame".into() });
        }
        if frames.iter().all(|f| f.maps.is_empty()) {
            return Err(WorldSynthError::EmptySplit { split, reason: "no frame shows any affordance".into() });
        }
    }
    let train_seeds: BTreeSet<(String, u64)> = train.iter().map(|f| (f.category.to_string(), f.seed)).collect();
    if let Some(f) = test.iter().find(|f| train_seeds.contains(&(f.category.to_string(), f.seed))) {
        return Err(WorldSynthError::EmptySplit {
            split: "test",
            reason: format!(
                "{} seed {} is also a training seed; the test split must come from other seeds",
                f.category, f.seed
            ),
        });
    }
    check_prompts_seen("train", train)?;
    check_prompts_seen("test", test)?;
    let writer = DatasetWriter::create(root)?;
    let mut summary = WorldSynthSummary::default();
    let index_path = root.join(FRAMES_INDEX_FILE);
    let mut index = String::new();
    let mut note = |split: &str, f: &LabelledFrame, summary: &mut WorldSynthSummary| {
        for p in &f.seen {
            if let Some(h) = p.hidden {
                let key = match h {
                    Hidden::UnderCloth => "under_cloth",
                    Hidden::BehindSomething => "behind_something",
                    Hidden::OutOfView => "out_of_view",
                };
                *summary.hidden.entry(key.into()).or_default() += 1;
            }
        }
        let line = serde_json::json!({
            "name": f.name, "split": split, "category": f.category.as_str(), "seed": f.seed, "run": f.run,
            "steps": f.steps.iter().map(|(s, p)| serde_json::json!({"step": s, "prompt": p})).collect::<Vec<_>>(),
            "frame": f.frame, "sigma_px": (f.sigma_px * 1000.0).round() / 1000.0, "points": f.seen,
        });
        index.push_str(&line.to_string());
        index.push('\n');
    };
    // One-shot: per category the training frame showing the most affordances, the first of those.
    let mut best: BTreeMap<String, &LabelledFrame> = BTreeMap::new();
    for f in train {
        let e = best.entry(f.category.to_string()).or_insert(f);
        if f.maps.len() > e.maps.len() {
            *e = f;
        }
    }
    for f in best.values() {
        writer.write_one_shot(&f.category, &f.rgb, &f.channels())?;
        summary.one_shot += 1;
    }
    for f in train {
        writer.write_many_shot(&f.category, &f.name, &f.rgb, &f.channels())?;
        summary.many_shot += 1;
        summary.per_category.entry(f.category.to_string()).or_default()[0] += 1;
        note("train", f, &mut summary);
        on_image(&f.name);
    }
    for f in test {
        let counts = summary.per_category.entry(f.category.to_string()).or_default();
        counts[1] += 1;
        for (a, map) in &f.maps {
            let aff = Affordance::new(a).map_err(|e| read_err(Path::new(&f.name), e))?;
            writer.write_test(&aff, &f.category, &f.name, &f.rgb, map)?;
            summary.test_images += 1;
            summary.per_category.entry(f.category.to_string()).or_default()[2] += 1;
        }
        note("test", f, &mut summary);
        on_image(&f.name);
    }
    std::fs::write(&index_path, index)
        .map_err(|e| WorldSynthError::Write { path: index_path.display().to_string(), reason: e.to_string() })?;
    Ok(summary)
}

/// The run directories directly under `dir` (those holding a `record.jsonl`), sorted.
pub fn run_dirs(dir: &Path) -> Result<Vec<PathBuf>, WorldSynthError> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| read_err(dir, e))?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.join("record.jsonl").is_file())
        .collect();
    out.sort();
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::dataset::Dataset;
    use crate::frame::DepthImage;

    /// A run directory of a towel lying flat (or with its right half folded over its left):
    /// its scene, a record grounding `prompts` on frame 0, and that frame with its cloth.
    fn towel_run(root: &Path, seed: u64, prompts: &[&str], folded: bool, with_cloth: bool) -> PathBuf {
        let built = crate::world::labels::laid_out::built("towel", seed);
        let run = root.join(format!("towel-{seed}"));
        built.write_dir(&run.join("scene")).unwrap();
        let s = &built.scene;
        let cloth = crate::world::labels::laid_out::cloth(s, folded);
        let mut record = vec![serde_json::json!({"event": "run_config", "category": "towel", "world": {"seed": seed}})];
        for (k, p) in prompts.iter().enumerate() {
            record.push(serde_json::json!({"event": "step", "step": format!("step_{k}"), "prompt": p, "frame": 0}));
        }
        let text: String = record.iter().map(|e| e.to_string() + "\n").collect();
        std::fs::write(run.join("record.jsonl"), text).unwrap();
        let i = s.intrinsics;
        let h = (s.camera_position[2] - s.table_z) as f32;
        let frame = Frame {
            id: 0,
            rgb: image::RgbImage::from_pixel(i.width, i.height, image::Rgb([120, 90, 60])),
            depth: DepthImage::new(i.width, i.height, vec![h; (i.width * i.height) as usize]),
            intrinsics: Some(i),
        };
        let dir = run.join("frames").join("0");
        frame.save_dir(&dir).unwrap();
        if with_cloth {
            write_cloth(&dir, &cloth).unwrap();
        }
        run
    }

    #[test]
    fn a_run_is_labelled_and_written_in_the_three_splits() {
        let tmp = tempfile::tempdir().unwrap();
        let train = label_run(&towel_run(tmp.path(), 1, &["pick", "place"], false, true)).unwrap();
        assert_eq!(train.len(), 1, "both steps grounded on one kept frame");
        assert_eq!(train[0].steps.len(), 2);
        assert!(train[0].maps.contains_key("pick") && train[0].maps.contains_key("place"));
        assert!(train[0].seen.iter().all(|p| p.hidden.is_none()));
        let test = label_run(&towel_run(tmp.path(), 2, &["pick"], true, true)).unwrap();
        // Folded right over left: the left half's points are under the cloth.
        assert!(test[0].seen.iter().any(|p| p.hidden == Some(Hidden::UnderCloth)), "{:?}", test[0].seen);
        let root = tmp.path().join("data");
        let mut names = Vec::new();
        let summary = write_world_dataset(&root, &train, &test, |n| names.push(n.to_owned())).unwrap();
        assert_eq!((summary.one_shot, summary.many_shot), (1, 1));
        assert_eq!(names, ["towel_s1_f0", "towel_s2_f0"]);
        assert_eq!(summary.test_images, test[0].maps.len());
        assert!(summary.hidden["under_cloth"] >= 1);
        let data = Dataset::open(&root).unwrap();
        assert_eq!(data.one_shot.len(), 1);
        assert_eq!(data.many_shot.len(), 1);
        assert_eq!(data.many_shot[0].category.as_str(), "towel");
        let example = data.many_shot[0].load().unwrap();
        let pick = AGDDO15_AFFORDANCES.iter().position(|a| *a == "pick").unwrap();
        let roll = AGDDO15_AFFORDANCES.iter().position(|a| *a == "roll").unwrap();
        assert!(example.heatmaps[pick].max() > 0.9);
        assert_eq!(example.heatmaps[roll].max(), 0.0);
        assert_eq!(data.test.len(), summary.test_images);
        let index = std::fs::read_to_string(root.join(FRAMES_INDEX_FILE)).unwrap();
        assert_eq!(index.lines().count(), 2);
        assert!(index.contains("\"split\":\"test\"") && index.contains("under_cloth"), "{index}");
    }

    #[test]
    fn bad_runs_and_splits_are_named() {
        let tmp = tempfile::tempdir().unwrap();
        let err = label_run(&towel_run(tmp.path(), 1, &["pick"], false, false)).unwrap_err();
        assert!(matches!(err, WorldSynthError::NoCloth { .. }) && err.to_string().contains("frames/0"), "{err}");
        let err = label_run(&towel_run(tmp.path(), 3, &[], false, true)).unwrap_err();
        assert!(err.to_string().contains("towel-3") && err.to_string().contains("no step"), "{err}");
        let a = label_run(&towel_run(tmp.path(), 4, &["pick"], false, true)).unwrap();
        let b = label_run(&towel_run(tmp.path(), 5, &["pick"], false, true)).unwrap();
        let root = tmp.path().join("data");
        let err = write_world_dataset(&root, &a, &[], |_| {}).unwrap_err();
        assert!(err.to_string().contains("test split would be empty"), "{err}");
        let err = write_world_dataset(&root, &a, &a, |_| {}).unwrap_err();
        assert!(err.to_string().contains("towel seed 4 is also a training seed"), "{err}");
        let sleeve = label_run(&towel_run(tmp.path(), 6, &["grasp_sleeve"], false, true)).unwrap();
        let err = write_world_dataset(&root, &sleeve, &b, |_| {}).unwrap_err();
        assert!(err.to_string().contains("towel has no `grasp_sleeve` point"), "{err}");
        // The towel's `place` points lie on its left half, under the right one folded over it.
        let folded = label_run(&towel_run(tmp.path(), 7, &["place"], true, true)).unwrap();
        let hidden: Vec<&SeenPoint> = folded[0].seen.iter().filter(|p| p.affordance == "place").collect();
        assert!(!hidden.is_empty() && hidden.iter().all(|p| p.hidden == Some(Hidden::UnderCloth)), "{hidden:?}");
        let err = write_world_dataset(&root, &a, &folded, |_| {}).unwrap_err();
        assert!(err.to_string().contains("`place` of towel is hidden on every one of its 1 frames"), "{err}");
    }
}
