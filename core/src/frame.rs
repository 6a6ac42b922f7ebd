//! One RGB-D view: the colour image, the depth image aligned to it, and the colour
//! intrinsics (pinhole model of the Intel RealSense D435i colour stream).

use serde::{Deserialize, Serialize};

/// Pinhole intrinsics of the colour camera, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub ppx: f64,
    pub ppy: f64,
}

impl Intrinsics {
    /// Deproject pixel (u, v) at depth z (metres) into the camera optical frame
    /// (x right, y down, z forward): x = (u - ppx) z / fx, y = (v - ppy) z / fy.
    pub fn deproject(&self, u: f64, v: f64, z: f64) -> [f64; 3] {
        [(u - self.ppx) * z / self.fx, (v - self.ppy) * z / self.fy, z]
    }

    /// Project a point of the optical frame to pixel coordinates.
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        (p[2] > 0.0).then(|| [p[0] * self.fx / p[2] + self.ppx, p[1] * self.fy / p[2] + self.ppy])
    }

    /// Rescale to another image size (e.g. the colour stream resized for a model).
    pub fn scaled_to(&self, width: u32, height: u32) -> Self {
        let sx = f64::from(width) / f64::from(self.width);
        let sy = f64::from(height) / f64::from(self.height);
        Self { width, height, fx: self.fx * sx, fy: self.fy * sy, ppx: self.ppx * sx, ppy: self.ppy * sy }
    }
}

/// A depth image aligned to the colour image, in metres; 0 or NaN means no data.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl DepthImage {
    /// Build from metres, checking the buffer length.
    pub fn new(width: u32, height: u32, data: Vec<f32>) -> Option<Self> {
        (data.len() == width as usize * height as usize).then_some(Self { width, height, data })
    }

    /// Build from a 16-bit depth image in millimetres (D400 depth unit), 0 = no data.
    pub fn from_millimetres(width: u32, height: u32, mm: &[u16]) -> Option<Self> {
        Self::new(width, height, mm.iter().map(|&d| f32::from(d) / 1000.0).collect())
    }

    /// Depth in millimetres as a D400 writes it (0 where missing; clamped to 65.535 m).
    pub fn to_millimetres(&self) -> Vec<u16> {
        self.data
            .iter()
            .map(|&m| if m.is_finite() && m > 0.0 { (m * 1000.0).round().clamp(0.0, 65535.0) as u16 } else { 0 })
            .collect()
    }

    /// The depth as a 16-bit grey PNG in millimetres (the frame-directory and wire format).
    pub fn to_png_mm(&self) -> Result<Vec<u8>, image::ImageError> {
        let img =
            image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(self.width, self.height, self.to_millimetres())
                .ok_or_else(|| {
                    image::ImageError::Parameter(image::error::ParameterError::from_kind(
                        image::error::ParameterErrorKind::DimensionMismatch,
                    ))
                })?;
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png)?;
        Ok(out.into_inner())
    }

    /// Depth at a pixel in metres, `None` where missing or outside.
    pub fn at(&self, x: u32, y: u32) -> Option<f32> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let d = self.data[(y * self.width + x) as usize];
        (d.is_finite() && d > 0.0).then_some(d)
    }
}

/// One RGB-D view handed to the grounding plugins and the grasp planner.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Monotonic id of the frame within a run; plugins key per-frame caches on it.
    pub id: u64,
    pub rgb: image::RgbImage,
    pub depth: Option<DepthImage>,
    pub intrinsics: Option<Intrinsics>,
}

impl Frame {
    /// A colour-only frame (enough for grounding, not for lifting to 3D).
    pub fn rgb_only(id: u64, rgb: image::RgbImage) -> Self {
        Self { id, rgb, depth: None, intrinsics: None }
    }

    /// The view turned a quarter turn clockwise (what was at the top is at the right), with
    /// its depth and intrinsics turned alike: pixel (x, y) goes to (H - 1 - y, x).
    pub fn rotated_cw(&self) -> Self {
        let (w, h) = (self.rgb.width(), self.rgb.height());
        let rgb = image::imageops::rotate90(&self.rgb);
        let depth = self.depth.as_ref().map(|d| {
            let mut data = vec![0.0; d.data.len()];
            for y in 0..d.height {
                for x in 0..d.width {
                    let (nx, ny) = (d.height - 1 - y, x);
                    data[(ny * d.height + nx) as usize] = d.data[(y * d.width + x) as usize];
                }
            }
            DepthImage { width: d.height, height: d.width, data }
        });
        let intrinsics = self.intrinsics.map(|i| Intrinsics {
            width: i.height,
            height: i.width,
            fx: i.fy,
            fy: i.fx,
            ppx: f64::from(h) - 1.0 - i.ppy,
            ppy: i.ppx,
        });
        debug_assert_eq!(rgb.dimensions(), (h, w));
        Self { id: self.id, rgb, depth, intrinsics }
    }
}

/// Why a frame could not be read.
#[derive(Debug, thiserror::Error)]
pub enum FrameReadError {
    #[error("frame {path}: {reason}")]
    Bad { path: String, reason: String },
    #[error("frame {dir}: no depth image (expected {file}); grasping needs an aligned depth image")]
    MissingDepth { dir: String, file: &'static str },
    #[error("frame {dir}: no intrinsics (expected {file})")]
    MissingIntrinsics { dir: String, file: &'static str },
}

/// File names of a frame directory.
pub const RGB_FILE: &str = "rgb.png";
pub const DEPTH_FILE: &str = "depth.png";
pub const INTRINSICS_FILE: &str = "intrinsics.json";

impl Frame {
    /// Read a frame directory: `rgb.png` (or `rgb.jpg`, 8-bit colour), `depth.png` (16-bit
    /// grey, millimetres, 0 = no data, aligned to the colour image) and `intrinsics.json`
    /// (`{"width", "height", "fx", "fy", "ppx", "ppy"}` of the colour camera). With
    /// `require_depth`, a missing depth image or intrinsics is an error.
    pub fn load_dir(dir: &std::path::Path, id: u64, require_depth: bool) -> Result<Self, FrameReadError> {
        let show = |p: &std::path::Path| p.display().to_string();
        let rgb_path = [RGB_FILE, "rgb.jpg"].iter().map(|f| dir.join(f)).find(|p| p.exists()).ok_or_else(|| {
            FrameReadError::Bad { path: show(dir), reason: format!("no colour image ({RGB_FILE} or rgb.jpg)") }
        })?;
        let bytes = std::fs::read(&rgb_path)
            .map_err(|e| FrameReadError::Bad { path: show(&rgb_path), reason: e.to_string() })?;
        let rgb = crate::readers::decode_rgb(&bytes)
            .map_err(|reason| FrameReadError::Bad { path: show(&rgb_path), reason })?;
        let depth_path = dir.join(DEPTH_FILE);
        let depth = if depth_path.exists() {
            let bytes = std::fs::read(&depth_path)
                .map_err(|e| FrameReadError::Bad { path: show(&depth_path), reason: e.to_string() })?;
            let d =
                decode_depth_mm(&bytes).map_err(|reason| FrameReadError::Bad { path: show(&depth_path), reason })?;
            if (d.width, d.height) != rgb.dimensions() {
                return Err(FrameReadError::Bad {
                    path: show(&depth_path),
                    reason: format!(
                        "depth is {}x{} but colour is {}x{}; align depth to colour first",
                        d.width,
                        d.height,
                        rgb.width(),
                        rgb.height()
                    ),
                });
            }
            Some(d)
        } else if require_depth {
            return Err(FrameReadError::MissingDepth { dir: show(dir), file: DEPTH_FILE });
        } else {
            None
        };
        let intr_path = dir.join(INTRINSICS_FILE);
        let intrinsics = if intr_path.exists() {
            let text = std::fs::read_to_string(&intr_path)
                .map_err(|e| FrameReadError::Bad { path: show(&intr_path), reason: e.to_string() })?;
            Some(parse_intrinsics(&text).map_err(|reason| FrameReadError::Bad { path: show(&intr_path), reason })?)
        } else if require_depth {
            return Err(FrameReadError::MissingIntrinsics { dir: show(dir), file: INTRINSICS_FILE });
        } else {
            None
        };
        Ok(Self { id, rgb, depth, intrinsics })
    }

    /// Write this frame as a frame directory (see [`Frame::load_dir`]).
    pub fn save_dir(&self, dir: &std::path::Path) -> std::io::Result<()> {
        let to_io = |e: image::ImageError| std::io::Error::other(e.to_string());
        std::fs::create_dir_all(dir)?;
        self.rgb.save(dir.join(RGB_FILE)).map_err(to_io)?;
        if let Some(d) = &self.depth {
            std::fs::write(dir.join(DEPTH_FILE), d.to_png_mm().map_err(to_io)?)?;
        }
        if let Some(i) = &self.intrinsics {
            let text = serde_json::to_string_pretty(i).map_err(std::io::Error::other)?;
            std::fs::write(dir.join(INTRINSICS_FILE), text + "\n")?;
        }
        Ok(())
    }
}

/// Decode a 16-bit single-channel PNG depth image in millimetres (0 = no data) to metres.
pub fn decode_depth_mm(bytes: &[u8]) -> Result<DepthImage, String> {
    let img = crate::readers::decode_image(bytes).map_err(|e| e.replace("readable image", "readable depth image"))?;
    let img = match img {
        image::DynamicImage::ImageLuma16(i) => i,
        other => return Err(format!("depth must be 16-bit grey (millimetres), got {:?}", other.color())),
    };
    let (w, h) = img.dimensions();
    DepthImage::from_millimetres(w, h, img.as_raw()).ok_or_else(|| "depth buffer size mismatch".into())
}

/// Parse colour intrinsics JSON and check them.
pub fn parse_intrinsics(text: &str) -> Result<Intrinsics, String> {
    crate::readers::check_text_len("intrinsics", text.len())?;
    let i: Intrinsics = serde_json::from_str(text).map_err(|e| format!("bad intrinsics: {e}"))?;
    check_intrinsics(&i)?;
    Ok(i)
}

/// Positive, finite focal lengths, a finite principal point and a size within
/// [`crate::readers::MAX_IMAGE_SIDE`].
pub fn check_intrinsics(i: &Intrinsics) -> Result<(), String> {
    let finite = [i.fx, i.fy, i.ppx, i.ppy].iter().all(|v| v.is_finite());
    if !finite || i.fx <= 0.0 || i.fy <= 0.0 || i.width == 0 || i.height == 0 {
        return Err(format!("bad intrinsics: need positive focal lengths and size, got {i:?}"));
    }
    if i.width > crate::readers::MAX_IMAGE_SIDE || i.height > crate::readers::MAX_IMAGE_SIDE {
        return Err(format!(
            "bad intrinsics: image size {}x{} above {} a side",
            i.width,
            i.height,
            crate::readers::MAX_IMAGE_SIDE
        ));
    }
    Ok(())
}
