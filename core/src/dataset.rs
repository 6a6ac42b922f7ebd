//! The AGDDO15 one-shot data layout used by OS-AGDO (IROS 2025) and OOAL (CVPR 2024):
//! reader and writer.
//!
//! Training: `one-shot-seen/<object>.jpg` with `one-shot-seen/<object>.npy`, a 15 x H x W
//! array (0..255, one map per affordance in checkpoint channel order, zero where absent).
//! Many-shot training (optional, e.g. from the simulated cell): `many-shot-seen/<object>/<name>.jpg`
//! with `<name>.npy` of the same form.
//! Test: `Seen/testset/egocentric/<affordance>/<object>/<name>.jpg` with
//! `Seen/testset/GT/<affordance>/<object>/<name>.png` (8-bit grey, 0..255). Opening a data set
//! checks that every file has its partner; loading an entry checks the channel count and that
//! the maps have the image's size. Heatmaps come back scaled to [0, 1] (label / 255).

use crate::vocab::{AGDDO15_AFFORDANCES, nearest};
use crate::{Affordance, Category, Heatmap};
use std::path::{Path, PathBuf};

/// Folder of the one-shot training examples.
pub const ONE_SHOT_DIR: &str = "one-shot-seen";
/// Folder of the optional many-shot training examples, by object.
pub const MANY_SHOT_DIR: &str = "many-shot-seen";
/// Folder of the test images, by affordance and object.
pub const TEST_IMAGE_DIR: &str = "Seen/testset/egocentric";
/// Folder of the test ground truth, mirroring [`TEST_IMAGE_DIR`].
pub const TEST_GT_DIR: &str = "Seen/testset/GT";
/// Number of heatmap channels of a one-shot example.
pub const CHANNELS: usize = AGDDO15_AFFORDANCES.len();

/// Why a data set could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("data set {root}: {what} is missing")]
    MissingDir { root: String, what: String },
    #[error("{path}: has no partner {expected}")]
    MissingPair { path: String, expected: String },
    #[error("{path}: expected {expected} heatmap channels (one per AGDDO15 affordance), got shape {shape:?}")]
    Channels { path: String, expected: usize, shape: Vec<u64> },
    #[error("{path}: map is {map_w}x{map_h} but its image {image} is {image_w}x{image_h}")]
    SizeMismatch { path: String, map_w: u32, map_h: u32, image: String, image_w: u32, image_h: u32 },
    #[error("{path}: unknown affordance folder `{name}`{}", suggestion.as_ref().map(|s| format!(" (did you mean `{s}`?)")).unwrap_or_default())]
    UnknownAffordance { path: String, name: String, suggestion: Option<String> },
    #[error("{path}: bad name: {reason}")]
    BadName { path: String, reason: String },
    #[error("{path}: {reason}")]
    Read { path: String, reason: String },
    #[error("{path}: {reason}")]
    Write { path: String, reason: String },
}

fn show(p: &Path) -> String {
    p.display().to_string()
}

fn read_err(p: &Path, reason: impl ToString) -> DatasetError {
    DatasetError::Read { path: show(p), reason: reason.to_string() }
}

fn write_err(p: &Path, reason: impl ToString) -> DatasetError {
    DatasetError::Write { path: show(p), reason: reason.to_string() }
}

/// A one-shot (or many-shot) training example on disk.
#[derive(Debug, Clone, PartialEq)]
pub struct OneShotEntry {
    pub category: Category,
    pub image: PathBuf,
    pub heatmaps: PathBuf,
}

/// A loaded one-shot example: the photo and its 15 affordance maps in [0, 1].
#[derive(Debug, Clone)]
pub struct OneShotExample {
    pub category: Category,
    pub rgb: image::RgbImage,
    pub heatmaps: Vec<Heatmap>,
}

/// A test image with the ground truth of one affordance, on disk.
#[derive(Debug, Clone, PartialEq)]
pub struct TestEntry {
    pub affordance: Affordance,
    /// Channel of `affordance` in the AGDDO15 order.
    pub channel: usize,
    pub category: Category,
    /// File stem shared by the image and its ground truth.
    pub name: String,
    pub image: PathBuf,
    pub gt: PathBuf,
}

/// A loaded test sample; the ground truth stays the grey mask the metrics are defined on.
#[derive(Debug, Clone)]
pub struct TestSample {
    pub rgb: image::RgbImage,
    pub gt: image::GrayImage,
}

/// An AGDDO15-layout data set: its one-shot examples and its test entries, sorted.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub root: PathBuf,
    pub one_shot: Vec<OneShotEntry>,
    /// The many-shot examples, empty when the data set has no [`MANY_SHOT_DIR`].
    pub many_shot: Vec<OneShotEntry>,
    pub test: Vec<TestEntry>,
}

fn sorted_entries(dir: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| read_err(dir, e))? {
        out.push(e.map_err(|e| read_err(dir, e))?.path());
    }
    out.sort();
    Ok(out)
}

/// Refuse any entry under `dir` that resolves outside `root` (a symlink out of the data set);
/// symlinks that stay inside are followed as files but not walked into.
fn confine_tree(root: &Path, dir: &Path) -> Result<(), DatasetError> {
    for entry in std::fs::read_dir(dir).map_err(|e| read_err(dir, e))? {
        let entry = entry.map_err(|e| read_err(dir, e))?;
        let path = entry.path();
        let origin = crate::confine::Origin { what: "data set entry", origin: root };
        crate::confine::within(root, &path, origin).map_err(|e| read_err(&path, e))?;
        let kind = entry.file_type().map_err(|e| read_err(&path, e))?;
        if kind.is_dir() {
            confine_tree(root, &path)?;
        }
    }
    Ok(())
}

fn stem_and_ext(p: &Path) -> Option<(String, String)> {
    let stem = p.file_stem()?.to_str()?.to_owned();
    let ext = p.extension()?.to_str()?.to_ascii_lowercase();
    Some((stem, ext))
}

fn dir_name(p: &Path) -> Result<String, DatasetError> {
    p.file_name()
        .and_then(|n| n.to_str())
        .map(str::to_owned)
        .ok_or_else(|| DatasetError::BadName { path: show(p), reason: "not UTF-8".into() })
}

fn parse_category(path: &Path, name: &str) -> Result<Category, DatasetError> {
    Category::new(name).map_err(|e| DatasetError::BadName { path: show(path), reason: e.to_string() })
}

impl Dataset {
    /// Scan a data set root, pairing every image with its heatmaps or ground truth.
    #[tracing::instrument(skip_all, fields(root = %root.display()))]
    pub fn open(root: &Path) -> Result<Self, DatasetError> {
        let one_dir = root.join(ONE_SHOT_DIR);
        let img_dir = root.join(TEST_IMAGE_DIR);
        let gt_dir = root.join(TEST_GT_DIR);
        for (dir, what) in [(&one_dir, ONE_SHOT_DIR), (&img_dir, TEST_IMAGE_DIR), (&gt_dir, TEST_GT_DIR)] {
            if !dir.is_dir() {
                return Err(DatasetError::MissingDir { root: show(root), what: format!("folder {what}") });
            }
        }
        confine_tree(root, root)?;
        let one_shot = Self::scan_one_shot(&one_dir, None)?;
        let many_dir = root.join(MANY_SHOT_DIR);
        let mut many_shot = Vec::new();
        if many_dir.is_dir() {
            for obj_dir in sorted_entries(&many_dir)?.into_iter().filter(|p| p.is_dir()) {
                let category = parse_category(&obj_dir, &dir_name(&obj_dir)?)?;
                many_shot.extend(Self::scan_one_shot(&obj_dir, Some(&category))?);
            }
        }
        let test = Self::scan_test(&img_dir, &gt_dir)?;
        tracing::debug!(one_shot = one_shot.len(), many_shot = many_shot.len(), test = test.len(), "data set opened");
        Ok(Self { root: root.to_owned(), one_shot, many_shot, test })
    }

    /// The image and map pairs of a folder: named by their category (one-shot), or all of
    /// `category` (a many-shot object folder).
    fn scan_one_shot(dir: &Path, category: Option<&Category>) -> Result<Vec<OneShotEntry>, DatasetError> {
        let mut out = Vec::new();
        for p in sorted_entries(dir)? {
            let Some((stem, ext)) = stem_and_ext(&p) else { continue };
            match ext.as_str() {
                "jpg" => {
                    let npy = dir.join(format!("{stem}.npy"));
                    if !npy.is_file() {
                        return Err(DatasetError::MissingPair { path: show(&p), expected: show(&npy) });
                    }
                    let category = match category {
                        Some(c) => c.clone(),
                        None => parse_category(&p, &stem)?,
                    };
                    out.push(OneShotEntry { category, image: p, heatmaps: npy });
                }
                "npy" => {
                    let jpg = dir.join(format!("{stem}.jpg"));
                    if !jpg.is_file() {
                        return Err(DatasetError::MissingPair { path: show(&p), expected: show(&jpg) });
                    }
                }
                _ => {}
            }
        }
        Ok(out)
    }

    fn scan_test(img_dir: &Path, gt_dir: &Path) -> Result<Vec<TestEntry>, DatasetError> {
        let mut out = Vec::new();
        // Images first: each needs its ground truth.
        for aff_dir in sorted_entries(img_dir)?.into_iter().filter(|p| p.is_dir()) {
            let aff_name = dir_name(&aff_dir)?;
            let Some(channel) = AGDDO15_AFFORDANCES.iter().position(|a| *a == aff_name) else {
                return Err(DatasetError::UnknownAffordance {
                    path: show(&aff_dir),
                    suggestion: nearest(&aff_name, AGDDO15_AFFORDANCES).map(str::to_owned),
                    name: aff_name,
                });
            };
            let affordance = Affordance::new(&aff_name)
                .map_err(|e| DatasetError::BadName { path: show(&aff_dir), reason: e.to_string() })?;
            for obj_dir in sorted_entries(&aff_dir)?.into_iter().filter(|p| p.is_dir()) {
                let obj_name = dir_name(&obj_dir)?;
                let category = parse_category(&obj_dir, &obj_name)?;
                for p in sorted_entries(&obj_dir)? {
                    let Some((stem, ext)) = stem_and_ext(&p) else { continue };
                    if ext != "jpg" {
                        continue;
                    }
                    let gt = gt_dir.join(&aff_name).join(&obj_name).join(format!("{stem}.png"));
                    if !gt.is_file() {
                        return Err(DatasetError::MissingPair { path: show(&p), expected: show(&gt) });
                    }
                    out.push(TestEntry {
                        affordance: affordance.clone(),
                        channel,
                        category: category.clone(),
                        name: stem,
                        image: p,
                        gt,
                    });
                }
            }
        }
        // Then ground truth without an image.
        for aff_dir in sorted_entries(gt_dir)?.into_iter().filter(|p| p.is_dir()) {
            for obj_dir in sorted_entries(&aff_dir)?.into_iter().filter(|p| p.is_dir()) {
                for p in sorted_entries(&obj_dir)? {
                    let Some((stem, ext)) = stem_and_ext(&p) else { continue };
                    if ext != "png" {
                        continue;
                    }
                    let rel = obj_dir.strip_prefix(gt_dir).map_err(|e| read_err(&p, e))?;
                    let img = img_dir.join(rel).join(format!("{stem}.jpg"));
                    if !img.is_file() {
                        return Err(DatasetError::MissingPair { path: show(&p), expected: show(&img) });
                    }
                }
            }
        }
        Ok(out)
    }

    /// The test entries of one object category.
    pub fn test_of<'a>(&'a self, category: &'a str) -> impl Iterator<Item = &'a TestEntry> + 'a {
        self.test.iter().filter(move |t| t.category.as_str() == category)
    }
}

fn load_rgb(path: &Path) -> Result<image::RgbImage, DatasetError> {
    let bytes = std::fs::read(path).map_err(|e| read_err(path, e))?;
    crate::readers::decode_rgb(&bytes).map_err(|r| read_err(path, r))
}

impl OneShotEntry {
    /// Read the photo and its heatmaps, checking 15 channels of the photo's size.
    pub fn load(&self) -> Result<OneShotExample, DatasetError> {
        let rgb = load_rgb(&self.image)?;
        let bytes = std::fs::read(&self.heatmaps).map_err(|e| read_err(&self.heatmaps, e))?;
        let heatmaps = decode_heatmap_stack(&bytes).map_err(|e| match e {
            StackError::Channels(shape) => {
                DatasetError::Channels { path: show(&self.heatmaps), expected: CHANNELS, shape }
            }
            StackError::Other(reason) => read_err(&self.heatmaps, reason),
        })?;
        if let Some(first) = heatmaps.first()
            && (first.width() as u32, first.height() as u32) != rgb.dimensions()
        {
            return Err(DatasetError::SizeMismatch {
                path: show(&self.heatmaps),
                map_w: first.width() as u32,
                map_h: first.height() as u32,
                image: show(&self.image),
                image_w: rgb.width(),
                image_h: rgb.height(),
            });
        }
        Ok(OneShotExample { category: self.category.clone(), rgb, heatmaps })
    }
}

impl TestEntry {
    /// Read the photo and its grey ground truth, checking they have the same size.
    pub fn load(&self) -> Result<TestSample, DatasetError> {
        let rgb = load_rgb(&self.image)?;
        let bytes = std::fs::read(&self.gt).map_err(|e| read_err(&self.gt, e))?;
        let gt = crate::readers::decode_grey(&bytes).map_err(|e| read_err(&self.gt, e))?;
        if gt.dimensions() != rgb.dimensions() {
            return Err(DatasetError::SizeMismatch {
                path: show(&self.gt),
                map_w: gt.width(),
                map_h: gt.height(),
                image: show(&self.image),
                image_w: rgb.width(),
                image_h: rgb.height(),
            });
        }
        Ok(TestSample { rgb, gt })
    }
}

/// Why a heatmap stack could not be decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StackError {
    #[error("expected {CHANNELS} heatmap channels, got shape {0:?}")]
    Channels(Vec<u64>),
    #[error("{0}")]
    Other(String),
}

/// Decode a one-shot `.npy` stack (15 x H x W; uint8, float32 or float64 in 0..255) into 15
/// heatmaps scaled to [0, 1].
pub fn decode_heatmap_stack(bytes: &[u8]) -> Result<Vec<Heatmap>, StackError> {
    let other = |e: &dyn std::fmt::Display| StackError::Other(format!("not a readable .npy array: {e}"));
    let npy = crate::readers::open_npy(bytes).map_err(|e| other(&e))?;
    let shape = npy.shape().to_vec();
    let [c, h, w] = shape[..] else { return Err(StackError::Channels(shape)) };
    if c as usize != CHANNELS {
        return Err(StackError::Channels(shape));
    }
    if h == 0 || w == 0 {
        return Err(StackError::Other(format!("empty maps, shape {shape:?}")));
    }
    if npy.order() != npyz::Order::C {
        return Err(StackError::Other("Fortran-ordered arrays are not supported; save with C order".into()));
    }
    let values: Vec<f32> = match npy.dtype() {
        npyz::DType::Plain(t) => match (t.type_char(), t.size_field()) {
            (npyz::TypeChar::Uint, 1) => {
                npy.into_vec::<u8>().map_err(|e| other(&e))?.into_iter().map(f32::from).collect()
            }
            (npyz::TypeChar::Float, 4) => npy.into_vec::<f32>().map_err(|e| other(&e))?,
            (npyz::TypeChar::Float, 8) => {
                npy.into_vec::<f64>().map_err(|e| other(&e))?.into_iter().map(|v| v as f32).collect()
            }
            _ => return Err(StackError::Other(format!("expected uint8, float32 or float64, got {t}"))),
        },
        d => return Err(StackError::Other(format!("expected a plain numeric array, got {}", d.descr()))),
    };
    let (w, h) = (w as usize, h as usize);
    values
        .chunks(w * h)
        .map(|ch| Heatmap::new(w, h, ch.iter().map(|v| v / 255.0).collect()))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| StackError::Other(e.to_string()))
}

/// A [0, 1] heatmap as an 8-bit grey mask (round(v * 255), clamped).
pub fn heatmap_to_grey(map: &Heatmap) -> image::GrayImage {
    let data = map.data().iter().map(|&v| (v * 255.0).round().clamp(0.0, 255.0) as u8).collect();
    image::GrayImage::from_raw(map.width() as u32, map.height() as u32, data)
        .unwrap_or_else(|| image::GrayImage::new(map.width() as u32, map.height() as u32))
}

/// Writes a data set in the AGDDO15 layout.
pub struct DatasetWriter {
    root: PathBuf,
}

fn save_jpeg(rgb: &image::RgbImage, path: &Path) -> Result<(), DatasetError> {
    let file = std::fs::File::create(path).map_err(|e| write_err(path, e))?;
    let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(std::io::BufWriter::new(file), 95);
    enc.encode_image(rgb).map_err(|e| write_err(path, e))
}

impl DatasetWriter {
    /// Create the layout's folders under `root`.
    pub fn create(root: &Path) -> Result<Self, DatasetError> {
        for d in [ONE_SHOT_DIR, TEST_IMAGE_DIR, TEST_GT_DIR] {
            let p = root.join(d);
            std::fs::create_dir_all(&p).map_err(|e| write_err(&p, e))?;
        }
        Ok(Self { root: root.to_owned() })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Write the one-shot example of a category: the photo and its 15 maps ([0, 1], stored
    /// as uint8 0..255).
    pub fn write_one_shot(
        &self,
        category: &Category,
        rgb: &image::RgbImage,
        heatmaps: &[Heatmap],
    ) -> Result<(), DatasetError> {
        write_example(&self.root.join(ONE_SHOT_DIR), category.as_str(), rgb, heatmaps)
    }

    /// Write one many-shot example of a category, `many-shot-seen/<category>/<name>`.
    pub fn write_many_shot(
        &self,
        category: &Category,
        name: &str,
        rgb: &image::RgbImage,
        heatmaps: &[Heatmap],
    ) -> Result<(), DatasetError> {
        let dir = self.root.join(MANY_SHOT_DIR).join(category.as_str());
        std::fs::create_dir_all(&dir).map_err(|e| write_err(&dir, e))?;
        write_example(&dir, name, rgb, heatmaps)
    }

    /// Write one test image with the ground truth of one affordance.
    pub fn write_test(
        &self,
        affordance: &Affordance,
        category: &Category,
        name: &str,
        rgb: &image::RgbImage,
        gt: &Heatmap,
    ) -> Result<(), DatasetError> {
        let rel = Path::new(affordance.as_str()).join(category.as_str());
        let img_dir = self.root.join(TEST_IMAGE_DIR).join(&rel);
        let gt_dir = self.root.join(TEST_GT_DIR).join(&rel);
        let jpg = img_dir.join(format!("{name}.jpg"));
        let png = gt_dir.join(format!("{name}.png"));
        check_map_size(gt, &png, rgb, &jpg)?;
        for d in [&img_dir, &gt_dir] {
            std::fs::create_dir_all(d).map_err(|e| write_err(d, e))?;
        }
        save_jpeg(rgb, &jpg)?;
        heatmap_to_grey(gt).save(&png).map_err(|e| write_err(&png, e))
    }
}

/// A map to be written at `map_path` must have the size of its image at `image_path`.
fn check_map_size(
    map: &Heatmap,
    map_path: &Path,
    rgb: &image::RgbImage,
    image_path: &Path,
) -> Result<(), DatasetError> {
    if (map.width() as u32, map.height() as u32) == rgb.dimensions() {
        return Ok(());
    }
    Err(DatasetError::SizeMismatch {
        path: show(map_path),
        map_w: map.width() as u32,
        map_h: map.height() as u32,
        image: show(image_path),
        image_w: rgb.width(),
        image_h: rgb.height(),
    })
}

/// Write a training example `<dir>/<name>.jpg` with its 15 maps `<dir>/<name>.npy` ([0, 1],
/// stored as uint8 0..255).
fn write_example(dir: &Path, name: &str, rgb: &image::RgbImage, heatmaps: &[Heatmap]) -> Result<(), DatasetError> {
    let npy = dir.join(format!("{name}.npy"));
    if heatmaps.len() != CHANNELS {
        return Err(DatasetError::Channels {
            path: show(&npy),
            expected: CHANNELS,
            shape: vec![heatmaps.len() as u64],
        });
    }
    let jpg = dir.join(format!("{name}.jpg"));
    for m in heatmaps {
        check_map_size(m, &npy, rgb, &jpg)?;
    }
    save_jpeg(rgb, &jpg)?;
    write_u8_stack(&npy, heatmaps).map_err(|e| write_err(&npy, e))
}

fn write_u8_stack(path: &Path, maps: &[Heatmap]) -> std::io::Result<()> {
    use npyz::WriterBuilder;
    let (w, h) = maps.first().map(|m| (m.width(), m.height())).unwrap_or((0, 0));
    let mut file = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut writer = npyz::WriteOptions::<u8>::new()
        .default_dtype()
        .shape(&[maps.len() as u64, h as u64, w as u64])
        .writer(&mut file)
        .begin_nd()?;
    for m in maps {
        writer.extend(m.data().iter().map(|&v| (v * 255.0).round().clamp(0.0, 255.0) as u8))?;
    }
    writer.finish()
}
