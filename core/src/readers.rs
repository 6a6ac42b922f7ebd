//! Every reader of outside input, in one place: each takes bytes or text and returns a typed
//! error (or a reason) instead of panicking. The hardening pass fuzzes these entry points.

use crate::{DepthImage, Intrinsics};

pub use crate::dataset::{Dataset, decode_heatmap_stack};
pub use crate::strategy::parse as parse_strategy;
pub use crate::synth::{parse_annotations, read_annotations};
pub use crate::{geometry::parse_calibration, grasp::parse_problem as parse_assign_problem};

/// Decode a colour image (PNG or JPEG) to 8-bit RGB.
pub fn decode_rgb(bytes: &[u8]) -> Result<image::RgbImage, String> {
    let img = image::load_from_memory(bytes).map_err(|e| format!("not a readable image: {e}"))?;
    if img.width() == 0 || img.height() == 0 {
        return Err("image is empty".into());
    }
    Ok(img.to_rgb8())
}

/// Decode a 16-bit single-channel PNG depth image in millimetres (0 = no data) to metres.
pub fn decode_depth_mm(bytes: &[u8]) -> Result<DepthImage, String> {
    let img = image::load_from_memory(bytes).map_err(|e| format!("not a readable depth image: {e}"))?;
    let img = match img {
        image::DynamicImage::ImageLuma16(i) => i,
        other => return Err(format!("depth must be 16-bit grey (millimetres), got {:?}", other.color())),
    };
    let (w, h) = img.dimensions();
    DepthImage::from_millimetres(w, h, img.as_raw()).ok_or_else(|| "depth buffer size mismatch".into())
}

/// Parse colour intrinsics JSON and check them.
pub fn parse_intrinsics(text: &str) -> Result<Intrinsics, String> {
    let i: Intrinsics = serde_json::from_str(text).map_err(|e| format!("bad intrinsics: {e}"))?;
    let finite = [i.fx, i.fy, i.ppx, i.ppy].iter().all(|v| v.is_finite());
    if !finite || i.fx <= 0.0 || i.fy <= 0.0 || i.width == 0 || i.height == 0 {
        return Err(format!("bad intrinsics: need positive focal lengths and size, got {i:?}"));
    }
    Ok(i)
}
