//! Procedural flat-laid deformable objects of the 15 AGDDO15 categories, written in the AGDDO15
//! one-shot layout (see [`crate::dataset`]) so that the OS-AGDO (IROS 2025) and OOAL
//! (CVPR 2024) recipes can train and evaluate on them.
//!
//! Each view draws a category's part template with random sizes, yaw, colours, pattern and
//! fold wrinkles on a table, seen from above by a D435i-like colour camera (fx about 610 px at
//! 640x480). Ground-truth heatmaps are made the way the paper makes them: Gaussian kernels on
//! the annotated interaction points of the parts (per-pixel maximum, peak 1). Every view is
//! also written as a frame directory (`rgb.png`, `depth.png` aligned in millimetres,
//! `intrinsics.json`) with `annotations.json` (category and interaction points in pixels) and
//! `mask.png` (the object's pixels). A view depends only on the seed, its category and its
//! index, so a data set is reproducible.

pub mod render;
pub mod templates;
pub mod world;

use crate::dataset::{DatasetError, DatasetWriter};
use crate::vocab::{AGDDO15_AFFORDANCES, AGDDO15_CATEGORIES};
use crate::{Affordance, Category, Frame, Heatmap, Intrinsics};
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// File of a frame directory holding the view's annotations.
pub const ANNOTATIONS_FILE: &str = "annotations.json";
/// File of a frame directory holding the object mask (255 = object).
pub const MASK_FILE: &str = "mask.png";
/// Folder of the frame directories inside a synthetic data set.
pub const FRAMES_DIR: &str = "frames";
/// Ground-truth kernel width as a fraction of the object's larger extent in pixels.
pub const SIGMA_FRACTION: f64 = 0.045;

/// Why synthesis failed.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("unknown category `{name}`; known: {}", AGDDO15_CATEGORIES.join(", "))]
    UnknownCategory { name: String },
    #[error("image size {width}x{height} is outside 64x48 ..= 1280x960")]
    Size { width: u32, height: u32 },
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("writing {path}: {reason}")]
    Write { path: String, reason: String },
}

/// What to generate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthConfig {
    pub seed: u64,
    /// Held-out test views per category (the one-shot training view comes on top).
    pub per_category: usize,
    pub width: u32,
    pub height: u32,
    pub categories: Vec<String>,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            per_category: 4,
            width: 640,
            height: 480,
            categories: AGDDO15_CATEGORIES.iter().map(|c| (*c).to_owned()).collect(),
        }
    }
}

/// The annotations of one view, as written to `annotations.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Annotations {
    pub category: String,
    pub view: String,
    pub seed: u64,
    /// Interaction points per affordance, in pixels (x, y) of the colour image.
    pub points: BTreeMap<String, Vec<[f64; 2]>>,
    /// Standard deviation of the ground-truth kernels, pixels.
    pub sigma_px: f64,
    /// Object bounds in pixels `[min_x, min_y, max_x, max_y]`.
    pub object_bbox: [f64; 4],
    pub camera_height_m: f64,
    pub yaw_deg: f64,
}

/// One generated view.
pub struct SynthView {
    pub name: String,
    pub category: Category,
    pub frame: Frame,
    pub mask: image::GrayImage,
    /// One map per AGDDO15 affordance (channel order), zero where the category has none.
    pub heatmaps: Vec<Heatmap>,
    pub annotations: Annotations,
}

fn view_rng(seed: u64, category_index: usize, view: usize) -> rand_chacha::ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&(category_index as u64).to_le_bytes());
    key[16..24].copy_from_slice(&(view as u64).to_le_bytes());
    key[24..].copy_from_slice(b"agdosynt");
    rand_chacha::ChaCha8Rng::from_seed(key)
}

/// The name of view `index` of a category (`<category>_<index>`; index 0 is the one-shot view).
pub fn view_name(category: &str, index: usize) -> String {
    format!("{category}_{index:03}")
}

/// Generate view `index` of `category`.
#[tracing::instrument(skip(config), fields(seed = config.seed))]
pub fn generate_view(category: &str, index: usize, config: &SynthConfig) -> Result<SynthView, SynthError> {
    let (w, h) = (config.width, config.height);
    if !(64..=1280).contains(&w) || !(48..=960).contains(&h) {
        return Err(SynthError::Size { width: w, height: h });
    }
    let category_index = AGDDO15_CATEGORIES
        .iter()
        .position(|c| *c == category)
        .ok_or_else(|| SynthError::UnknownCategory { name: category.to_owned() })?;
    let mut rng = view_rng(config.seed, category_index, index);
    let template = templates::build(category, &mut templates::Sizer::Random(&mut rng))
        .ok_or_else(|| SynthError::UnknownCategory { name: category.to_owned() })?;

    // Camera: D435i-like colour intrinsics scaled to the image size, small tilt.
    let scale = f64::from(w) / 640.0;
    let fx = rng.random_range(605.0..617.0) * scale;
    let intrinsics = Intrinsics {
        width: w,
        height: h,
        fx,
        fy: fx * rng.random_range(0.998..1.002),
        ppx: f64::from(w) / 2.0 + rng.random_range(-8.0..8.0) * scale,
        ppy: f64::from(h) / 2.0 + rng.random_range(-8.0..8.0) * scale,
    };
    let tilt = render::tilt_matrix(rng.random_range(-0.05..0.05), rng.random_range(-0.05..0.05));
    let yaw: f64 = rng.random_range(-15.0f64..15.0).to_radians();
    // Extent of the yawed object, then a camera height that frames it.
    let b = template.bounds();
    let corners = [[b[0], b[1]], [b[2], b[1]], [b[2], b[3]], [b[0], b[3]]];
    let (c, s) = (yaw.cos(), yaw.sin());
    let ex = corners.iter().map(|p| c * p[0] - s * p[1]).fold(f64::NEG_INFINITY, f64::max)
        - corners.iter().map(|p| c * p[0] - s * p[1]).fold(f64::INFINITY, f64::min);
    let ey = corners.iter().map(|p| s * p[0] + c * p[1]).fold(f64::NEG_INFINITY, f64::max)
        - corners.iter().map(|p| s * p[0] + c * p[1]).fold(f64::INFINITY, f64::min);
    let frac = rng.random_range(0.5..0.7);
    let height_m =
        (ex * intrinsics.fx / (frac * f64::from(w))).max(ey * intrinsics.fy / (frac * f64::from(h))).max(0.45);
    let (view_w, view_h) = (f64::from(w) * height_m / intrinsics.fx, f64::from(h) * height_m / intrinsics.fy);
    let offset = [
        rng.random_range(-0.25..=0.25) * (view_w - ex).max(0.0) * 0.5,
        rng.random_range(-0.25..=0.25) * (view_h - ey).max(0.0) * 0.5,
    ];
    let scene = render::Scene { intrinsics, tilt, camera_height_m: height_m, yaw, offset };
    let look = render::random_look(&mut rng, ex.max(ey));
    let rendered = render::render(&template, &look, &scene, &mut rng);

    // Annotated points in pixels, and the ground-truth kernels.
    let to_px = |p: [f64; 2]| -> [f64; 2] {
        let height = template.part_at(p).map(|k| template.parts[k].height_m).unwrap_or(0.0);
        scene.project(scene.object_to_table(p), height).unwrap_or([f64::NAN, f64::NAN])
    };
    let px_corners: Vec<[f64; 2]> = corners.iter().map(|&p| to_px(p)).collect();
    let bbox = px_corners.iter().fold([f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY], |a, p| {
        [a[0].min(p[0]), a[1].min(p[1]), a[2].max(p[0]), a[3].max(p[1])]
    });
    let sigma_px = SIGMA_FRACTION * (bbox[2] - bbox[0]).max(bbox[3] - bbox[1]);
    let mut points: BTreeMap<String, Vec<[f64; 2]>> = BTreeMap::new();
    for (a, p) in &template.points {
        let q = to_px(*p);
        points.entry((*a).to_owned()).or_default().push([round3(q[0]), round3(q[1])]);
    }
    let heatmaps = AGDDO15_AFFORDANCES
        .iter()
        .map(|a| {
            let mut m = Heatmap::zeros(w as usize, h as usize);
            for p in points.get(*a).into_iter().flatten() {
                add_kernel(&mut m, p[0], p[1], sigma_px);
            }
            m
        })
        .collect();
    let name = view_name(category, index);
    let annotations = Annotations {
        category: category.to_owned(),
        view: name.clone(),
        seed: config.seed,
        points,
        sigma_px: round3(sigma_px),
        object_bbox: bbox.map(round3),
        camera_height_m: round3(height_m),
        yaw_deg: round3(yaw.to_degrees()),
    };
    let frame =
        Frame { id: index as u64, rgb: rendered.rgb, depth: Some(rendered.depth), intrinsics: Some(intrinsics) };
    Ok(SynthView {
        name,
        category: Category::new(category).map_err(|_| SynthError::UnknownCategory { name: category.to_owned() })?,
        frame,
        mask: rendered.mask,
        heatmaps,
        annotations,
    })
}

/// A view of the bare table (no object), with the same camera model, texture and depth noise:
/// what a grounding plugin sees when nothing has been laid out.
pub fn generate_empty_view(index: usize, config: &SynthConfig) -> Result<Frame, SynthError> {
    let (w, h) = (config.width, config.height);
    if !(64..=1280).contains(&w) || !(48..=960).contains(&h) {
        return Err(SynthError::Size { width: w, height: h });
    }
    let mut rng = view_rng(config.seed, AGDDO15_CATEGORIES.len(), index);
    let scale = f64::from(w) / 640.0;
    let fx = rng.random_range(605.0..617.0) * scale;
    let intrinsics = Intrinsics {
        width: w,
        height: h,
        fx,
        fy: fx,
        ppx: f64::from(w) / 2.0 + rng.random_range(-8.0..8.0) * scale,
        ppy: f64::from(h) / 2.0 + rng.random_range(-8.0..8.0) * scale,
    };
    let tilt = render::tilt_matrix(rng.random_range(-0.05..0.05), rng.random_range(-0.05..0.05));
    let scene =
        render::Scene { intrinsics, tilt, camera_height_m: rng.random_range(0.5..1.2), yaw: 0.0, offset: [0.0, 0.0] };
    let look = render::random_look(&mut rng, 0.5);
    let empty = templates::ObjectTemplate { category: "", parts: Vec::new(), points: Vec::new(), lines: Vec::new() };
    let rendered = render::render(&empty, &look, &scene, &mut rng);
    Ok(Frame { id: index as u64, rgb: rendered.rgb, depth: Some(rendered.depth), intrinsics: Some(intrinsics) })
}

fn round3(v: f64) -> f64 {
    (v * 1000.0).round() / 1000.0
}

/// Per-pixel maximum with a Gaussian of peak 1 at (cx, cy) (pixel centres at integer
/// coordinates), evaluated within 4 sigma.
fn add_kernel(m: &mut Heatmap, cx: f64, cy: f64, sigma: f64) {
    let (w, h) = (m.width(), m.height());
    let r = 4.0 * sigma;
    let (x0, x1) = (((cx - r).floor().max(0.0)) as usize, ((cx + r).ceil().max(0.0) as usize).min(w.saturating_sub(1)));
    let (y0, y1) = (((cy - r).floor().max(0.0)) as usize, ((cy + r).ceil().max(0.0) as usize).min(h.saturating_sub(1)));
    let mut data = m.data().to_vec();
    for y in y0..=y1 {
        for x in x0..=x1 {
            let d2 = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
            let v = (-d2 / (2.0 * sigma * sigma)).exp() as f32;
            let cell = &mut data[y * w + x];
            *cell = cell.max(v);
        }
    }
    if let Ok(next) = Heatmap::new(w, h, data) {
        *m = next;
    }
}

/// Write one view as a frame directory (frame files, `annotations.json`, `mask.png`).
pub fn write_frame_dir(view: &SynthView, dir: &Path) -> Result<(), SynthError> {
    let werr = |p: &Path, e: &dyn std::fmt::Display| SynthError::Write {
        path: p.display().to_string(),
        reason: e.to_string(),
    };
    view.frame.save_dir(dir).map_err(|e| werr(dir, &e))?;
    let ann = dir.join(ANNOTATIONS_FILE);
    let text = serde_json::to_string_pretty(&view.annotations).map_err(|e| werr(&ann, &e))?;
    std::fs::write(&ann, text + "\n").map_err(|e| werr(&ann, &e))?;
    let mask = dir.join(MASK_FILE);
    view.mask.save(&mask).map_err(|e| werr(&mask, &e))
}

/// What a synthesis run wrote.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthSummary {
    pub config: SynthConfig,
    pub one_shot: usize,
    pub test_images: usize,
    /// Frame directories, relative to the data set root.
    pub frames: Vec<PathBuf>,
}

/// Generate a data set under `out`: the AGDDO15 layout plus `frames/<category>/<view>/` for
/// every view and `synth.json` describing the run. `on_view` is called after each view.
pub fn write_dataset(
    out: &Path,
    config: &SynthConfig,
    mut on_view: impl FnMut(&SynthView),
) -> Result<SynthSummary, SynthError> {
    for c in &config.categories {
        if !AGDDO15_CATEGORIES.contains(&c.as_str()) {
            return Err(SynthError::UnknownCategory { name: c.clone() });
        }
    }
    let writer = DatasetWriter::create(out)?;
    let mut summary = SynthSummary { config: config.clone(), one_shot: 0, test_images: 0, frames: Vec::new() };
    for category in &config.categories {
        for index in 0..=config.per_category {
            let view = generate_view(category, index, config)?;
            if index == 0 {
                writer.write_one_shot(&view.category, &view.frame.rgb, &view.heatmaps)?;
                summary.one_shot += 1;
            } else {
                for a in view.annotations.points.keys() {
                    let ch = AGDDO15_AFFORDANCES.iter().position(|x| x == a).unwrap_or(0);
                    let aff =
                        Affordance::new(a).map_err(|e| SynthError::Write { path: a.clone(), reason: e.to_string() })?;
                    writer.write_test(&aff, &view.category, &view.name, &view.frame.rgb, &view.heatmaps[ch])?;
                    summary.test_images += 1;
                }
            }
            let rel = Path::new(FRAMES_DIR).join(category).join(&view.name);
            write_frame_dir(&view, &out.join(&rel))?;
            summary.frames.push(rel);
            on_view(&view);
        }
    }
    let manifest = out.join("synth.json");
    let text = serde_json::to_string_pretty(&summary)
        .map_err(|e| SynthError::Write { path: manifest.display().to_string(), reason: e.to_string() })?;
    std::fs::write(&manifest, text + "\n")
        .map_err(|e| SynthError::Write { path: manifest.display().to_string(), reason: e.to_string() })?;
    Ok(summary)
}

/// Parse and check `annotations.json`: a known category, known affordances, finite points.
pub fn parse_annotations(text: &str) -> Result<Annotations, String> {
    crate::readers::check_text_len("annotations", text.len())?;
    let de = &mut serde_json::Deserializer::from_str(text);
    let a: Annotations = serde_path_to_error::deserialize(de).map_err(|e| format!("bad annotations: {e}"))?;
    if !AGDDO15_CATEGORIES.contains(&a.category.as_str()) {
        return Err(format!("bad annotations: unknown category `{}`", a.category));
    }
    for (aff, pts) in &a.points {
        if !AGDDO15_AFFORDANCES.contains(&aff.as_str()) {
            return Err(format!("bad annotations: unknown affordance `{aff}`"));
        }
        if pts.iter().flatten().any(|v| !v.is_finite()) {
            return Err(format!("bad annotations: non-finite point of `{aff}`"));
        }
    }
    if !(a.sigma_px.is_finite() && a.sigma_px > 0.0) {
        return Err(format!("bad annotations: sigma_px must be positive, got {}", a.sigma_px));
    }
    Ok(a)
}

/// Read `annotations.json` from a frame directory.
pub fn read_annotations(dir: &Path) -> Result<Annotations, String> {
    let path = dir.join(ANNOTATIONS_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    parse_annotations(&text).map_err(|e| format!("{}: {e}", path.display()))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn small() -> SynthConfig {
        SynthConfig { width: 320, height: 240, ..Default::default() }
    }

    #[test]
    fn views_are_deterministic_and_differ_by_seed() {
        let a = generate_view("towel", 1, &small()).unwrap();
        let b = generate_view("towel", 1, &small()).unwrap();
        assert_eq!(a.frame.rgb, b.frame.rgb);
        assert_eq!(a.frame.depth, b.frame.depth);
        assert_eq!(a.annotations, b.annotations);
        let c = generate_view("towel", 1, &SynthConfig { seed: 7, ..small() }).unwrap();
        assert_ne!(a.frame.rgb, c.frame.rgb);
    }

    #[test]
    fn cloth_lies_a_few_mm_to_cm_above_the_table() {
        let v = generate_view("short_T-shirt", 2, &small()).unwrap();
        let depth = v.frame.depth.as_ref().unwrap();
        let (mut on, mut off) = (Vec::new(), Vec::new());
        for (i, &d) in depth.data.iter().enumerate() {
            if d > 0.0 {
                if v.mask.as_raw()[i] > 0 { on.push(d) } else { off.push(d) }
            }
        }
        let median = |v: &mut Vec<f32>| {
            v.sort_by(f32::total_cmp);
            v[v.len() / 2]
        };
        let (on, off) = (median(&mut on), median(&mut off));
        let lift_mm = (off - on) * 1000.0;
        assert!((2.0..30.0).contains(&lift_mm), "cloth {lift_mm} mm above the table");
        assert!((0.45..2.5).contains(&off), "table at {off} m");
    }

    #[test]
    fn points_lie_on_the_mask_and_peak_the_heatmaps() {
        for c in AGDDO15_CATEGORIES {
            let v = generate_view(c, 1, &small()).unwrap();
            for (a, pts) in &v.annotations.points {
                let ch = AGDDO15_AFFORDANCES.iter().position(|x| x == a).unwrap();
                for p in pts {
                    let (x, y) = (p[0].round() as u32, p[1].round() as u32);
                    assert!(x < 320 && y < 240, "{c}/{a}: {p:?} outside the image");
                    assert!(v.heatmaps[ch].get(x as usize, y as usize) > 0.9, "{c}/{a}");
                }
            }
        }
    }
}
