//! Every reader of outside input, in one place: each takes bytes or text and returns a typed
//! error (or a reason) instead of panicking, and every length it reads is checked against a
//! limit before anything is allocated. [`targets`] names one entry point per reader; the
//! cargo-fuzz targets under `fuzz/`, the property tests and the crash regressions of the
//! normal suite all call those same functions.

use crate::{DepthImage, Intrinsics};

pub use crate::dataset::{Dataset, decode_heatmap_stack};
pub use crate::record::{parse_jsonl as parse_run_record, read_jsonl as read_run_record};
pub use crate::strategy::parse as parse_strategy;
pub use crate::synth::{parse_annotations, read_annotations};
pub use crate::weights::{WeightIndex, index_safetensors};
pub use crate::{geometry::parse_calibration, grasp::parse_problem as parse_assign_problem};

/// Largest text file read as YAML or JSON (strategies, calibrations, problems, scripts,
/// annotations, intrinsics): 4 MiB, a thousand times the largest the project writes.
pub const MAX_TEXT_BYTES: usize = 4 << 20;
/// Largest image side decoded (pixels); a D435i colour stream is at most 1920 x 1080.
pub const MAX_IMAGE_SIDE: u32 = 8192;
/// Largest allocation an image decoder may make (bytes).
pub const MAX_IMAGE_ALLOC: u64 = 256 << 20;
/// Largest `.npy` file read (heatmaps, one-shot heatmap stacks).
pub const MAX_NPY_BYTES: usize = 512 << 20;
/// Largest `.npy` header read (NumPy writes about 128 bytes).
pub const MAX_NPY_HEADER: usize = 4096;

/// Refuse a text longer than [`MAX_TEXT_BYTES`], naming what it is.
pub fn check_text_len(what: &str, len: usize) -> Result<(), String> {
    if len > MAX_TEXT_BYTES {
        return Err(format!("{what} is {len} bytes, more than the {MAX_TEXT_BYTES} accepted"));
    }
    Ok(())
}

/// Decode any image the `image` crate reads, within [`MAX_IMAGE_SIDE`] and [`MAX_IMAGE_ALLOC`].
pub fn decode_image(bytes: &[u8]) -> Result<image::DynamicImage, String> {
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| format!("not a readable image: {e}"))?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_IMAGE_ALLOC);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| format!("not a readable image: {e}"))?;
    if img.width() == 0 || img.height() == 0 {
        return Err("image is empty".into());
    }
    Ok(img)
}

/// Decode a colour image (PNG or JPEG) to 8-bit RGB.
pub fn decode_rgb(bytes: &[u8]) -> Result<image::RgbImage, String> {
    Ok(decode_image(bytes)?.to_rgb8())
}

/// Decode a grey mask (8-bit, or converted to it) such as a ground-truth PNG.
pub fn decode_grey(bytes: &[u8]) -> Result<image::GrayImage, String> {
    Ok(decode_image(bytes)?.to_luma8())
}

/// Decode a 16-bit single-channel PNG depth image in millimetres (0 = no data) to metres.
pub fn decode_depth_mm(bytes: &[u8]) -> Result<DepthImage, String> {
    let img = decode_image(bytes).map_err(|e| e.replace("readable image", "readable depth image"))?;
    let img = match img {
        image::DynamicImage::ImageLuma16(i) => i,
        other => return Err(format!("depth must be 16-bit grey (millimetres), got {:?}", other.color())),
    };
    let (w, h) = img.dimensions();
    DepthImage::from_millimetres(w, h, img.as_raw()).ok_or_else(|| "depth buffer size mismatch".into())
}

/// Parse colour intrinsics JSON and check them.
pub fn parse_intrinsics(text: &str) -> Result<Intrinsics, String> {
    check_text_len("intrinsics", text.len())?;
    let i: Intrinsics = serde_json::from_str(text).map_err(|e| format!("bad intrinsics: {e}"))?;
    check_intrinsics(&i)?;
    Ok(i)
}

/// Positive, finite focal lengths, a finite principal point and a size within
/// [`MAX_IMAGE_SIDE`].
pub fn check_intrinsics(i: &Intrinsics) -> Result<(), String> {
    let finite = [i.fx, i.fy, i.ppx, i.ppy].iter().all(|v| v.is_finite());
    if !finite || i.fx <= 0.0 || i.fy <= 0.0 || i.width == 0 || i.height == 0 {
        return Err(format!("bad intrinsics: need positive focal lengths and size, got {i:?}"));
    }
    if i.width > MAX_IMAGE_SIDE || i.height > MAX_IMAGE_SIDE {
        return Err(format!("bad intrinsics: image size {}x{} above {MAX_IMAGE_SIDE} a side", i.width, i.height));
    }
    Ok(())
}

/// Open an `.npy` array after checking that the elements its header announces fit in the
/// bytes actually there (so the reader never allocates more than the file holds).
pub fn open_npy(bytes: &[u8]) -> Result<npyz::NpyFile<&[u8]>, String> {
    if bytes.len() > MAX_NPY_BYTES {
        return Err(format!("{} bytes, more than the {MAX_NPY_BYTES} accepted", bytes.len()));
    }
    // The header length field is read before anything else; the reader allocates that much.
    let (length_at, width) = match bytes.get(6) {
        Some(1) => (8, 2),
        Some(2 | 3) => (8, 4),
        _ => return Err("not an .npy array (magic or version)".into()),
    };
    let field = bytes.get(length_at..length_at + width).ok_or("truncated .npy header")?;
    let header_len = field.iter().rev().fold(0usize, |n, &b| (n << 8) | usize::from(b));
    if length_at + width + header_len > bytes.len() {
        return Err(format!("the header announces {header_len} bytes, the file has {}", bytes.len()));
    }
    // A plain array's header is one flat dict with one shape tuple. Anything nested is refused
    // before the header parser, whose backtracking grows exponentially with nesting.
    let header = &bytes[length_at + width..length_at + width + header_len];
    let count = |c: u8| header.iter().filter(|&&b| b == c).count();
    if header_len > MAX_NPY_HEADER || count(b'{') != 1 || count(b'}') != 1 || count(b'(') > 1 || count(b'[') > 0 {
        return Err("the header is not the flat dict of a plain array".into());
    }
    // The shape's product is checked here too: the reader multiplies it unchecked.
    if let Some(dims) = header_shape(header) {
        let dims = dims.ok_or("the header's shape is not a tuple of whole numbers")?;
        let fits = dims.iter().try_fold(1u64, |n, &d| n.checked_mul(d)).is_some_and(|n| n <= bytes.len() as u64);
        if !fits {
            return Err(format!("shape {dims:?} needs more data than the {} bytes of the file", bytes.len()));
        }
    }
    let npy = npyz::NpyFile::new(bytes).map_err(|e| e.to_string())?;
    let elements = npy.shape().iter().try_fold(1u64, |n, &d| n.checked_mul(d));
    let item = match npy.dtype() {
        npyz::DType::Plain(t) => t.num_bytes().unwrap_or(1) as u64,
        _ => 1,
    };
    match elements.and_then(|n| n.checked_mul(item)) {
        Some(need) if need <= bytes.len() as u64 => Ok(npy),
        _ => Err(format!("shape {:?} needs more data than the {} bytes of the file", npy.shape(), bytes.len())),
    }
}

/// The `shape` tuple of an `.npy` header: `None` without one, `Some(None)` when a dimension
/// is not a whole number that fits 64 bits.
fn header_shape(header: &[u8]) -> Option<Option<Vec<u64>>> {
    let text = std::str::from_utf8(header).ok()?;
    let at = text.find("shape")?;
    let open = at + text[at..].find('(')?;
    let close = open + text[open..].find(')')?;
    let dims = text[open + 1..close]
        .split(',')
        .map(str::trim)
        .filter(|d| !d.is_empty())
        .map(|d| d.parse::<u64>().ok())
        .collect::<Option<Vec<u64>>>();
    Some(dims)
}

/// One entry point per reader, taking raw bytes and ignoring the answer: what the fuzz
/// targets, the property tests and the crash regressions call. Each must return, never panic.
pub mod targets {
    use std::path::Path;

    /// A reader entry point.
    pub type Target = fn(&[u8]);

    /// Every reader of this crate, by fuzz target name.
    pub const TARGETS: &[(&str, Target)] = &[
        ("strategy", strategy),
        ("calibration", calibration),
        ("intrinsics", intrinsics),
        ("frame_rgb", frame_rgb),
        ("frame_depth", frame_depth),
        ("safetensors", safetensors),
        ("assign_problem", assign_problem),
        ("run_record", run_record),
        ("scripted", scripted),
        ("dataset", dataset),
    ];

    fn text(data: &[u8]) -> Option<&str> {
        std::str::from_utf8(data).ok()
    }

    /// Strategy YAML through validation.
    pub fn strategy(data: &[u8]) {
        if let Some(t) = text(data) {
            let _ = super::parse_strategy(t, Path::new("fuzz.yaml"));
        }
    }

    /// Calibration YAML through validation.
    pub fn calibration(data: &[u8]) {
        if let Some(t) = text(data) {
            let _ = super::parse_calibration(t, "fuzz.yaml");
        }
    }

    /// Intrinsics JSON.
    pub fn intrinsics(data: &[u8]) {
        if let Some(t) = text(data) {
            let _ = super::parse_intrinsics(t);
        }
    }

    /// Colour frame images (PNG or JPEG), and grey masks.
    pub fn frame_rgb(data: &[u8]) {
        let _ = super::decode_rgb(data);
        let _ = super::decode_grey(data);
    }

    /// 16-bit depth PNGs.
    pub fn frame_depth(data: &[u8]) {
        let _ = super::decode_depth_mm(data);
    }

    /// Safetensors header and metadata, up to where tensors would be created.
    pub fn safetensors(data: &[u8]) {
        if let Ok(index) = super::index_safetensors(data) {
            let _ = index.affordances();
            for name in index.tensors.keys() {
                let _ = index.tensor_bytes(data, name);
            }
        }
    }

    /// The `agdo assign` problem JSON, solved when it parses.
    pub fn assign_problem(data: &[u8]) {
        if let Some(t) = text(data)
            && let Ok(problem) = super::parse_assign_problem(t)
        {
            let _ = crate::grasp::solve(&problem);
        }
    }

    /// A run record as `agdo replay` reads it: events, decisions and the files it names.
    pub fn run_record(data: &[u8]) {
        if let Some(t) = text(data)
            && let Ok(events) = super::parse_run_record(t, Path::new("record.jsonl"))
        {
            let _ = crate::record::decisions(&events);
            let _ = crate::record::recorded_files(&events);
        }
    }

    /// The scripted plugin's script, grounded once per prompt when it loads.
    pub fn scripted(data: &[u8]) {
        use crate::GroundingPlugin;
        let Some(t) = text(data) else { return };
        let empty = std::env::temp_dir().join("agdo-fuzz-scripted-empty");
        if let Ok(plugin) = crate::scripted::ScriptedPlugin::from_text(t, Path::new("fuzz.yaml"), &empty) {
            let frame = crate::Frame::rgb_only(0, image::RgbImage::new(2, 2));
            let prompts = plugin.vocabulary().to_vec();
            let _ = plugin.ground(&frame, &prompts);
        }
    }

    /// Data set files: one-shot heatmap stacks, heatmap `.npy` files and annotations.
    pub fn dataset(data: &[u8]) {
        let _ = super::decode_heatmap_stack(data);
        let _ = crate::Heatmap::from_npy_bytes(data);
        if let Some(t) = text(data) {
            let _ = super::parse_annotations(t);
        }
    }
}
