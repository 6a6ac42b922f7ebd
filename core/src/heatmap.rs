//! Affordance heatmaps: a dense f32 map over the image with values in [0, 1], the common
//! currency between grounding plugins, the planner and the grasp assignment.

use serde::{Deserialize, Serialize};

/// Why a heatmap could not be built or read.
#[derive(Debug, thiserror::Error)]
pub enum HeatmapError {
    #[error("heatmap of {width}x{height} needs {expected} values, got {got}")]
    Size { width: usize, height: usize, expected: usize, got: usize },
    #[error("heatmap holds a non-finite value at ({x}, {y})")]
    NonFinite { x: usize, y: usize },
    #[error("reading heatmap {path}: {reason}")]
    Read { path: String, reason: String },
}

/// A dense row-major map of `height` rows by `width` columns.
#[derive(Debug, Clone, PartialEq)]
pub struct Heatmap {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

/// A compact description of a heatmap for run records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeatmapSummary {
    pub width: usize,
    pub height: usize,
    pub max: f64,
    pub mean: f64,
    /// Pixel (x, y) of the maximum (first in row-major order on ties).
    pub peak: [usize; 2],
    /// Fraction of pixels at or above half the maximum.
    pub coverage: f64,
}

impl Heatmap {
    /// The map turned a quarter turn counter-clockwise (undoes [`crate::Frame::rotated_cw`]):
    /// cell (x, y) goes to (y, W - 1 - x).
    pub fn rotated_ccw(&self) -> Self {
        let (w, h) = (self.width(), self.height());
        let mut data = vec![0.0; w * h];
        for y in 0..h {
            for x in 0..w {
                data[(w - 1 - x) * h + y] = self.get(x, y);
            }
        }
        Self::new(h, w, data).unwrap_or_else(|_| self.clone())
    }

    /// Build from row-major data, checking size and finiteness.
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Result<Self, HeatmapError> {
        let expected = width.saturating_mul(height);
        if data.len() != expected {
            return Err(HeatmapError::Size { width, height, expected, got: data.len() });
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(HeatmapError::NonFinite { x: i % width.max(1), y: i / width.max(1) });
        }
        Ok(Self { width, height, data })
    }

    /// An all-zero map.
    pub fn zeros(width: usize, height: usize) -> Self {
        Self { width, height, data: vec![0.0; width * height] }
    }

    /// Build by evaluating `f(x, y)` at every pixel.
    pub fn from_fn(width: usize, height: usize, mut f: impl FnMut(usize, usize) -> f32) -> Self {
        let mut data = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                data.push(f(x, y));
            }
        }
        Self { width, height, data }
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// Row-major values.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// Value at (x, y); panics never: outside pixels read as 0.
    pub fn get(&self, x: usize, y: usize) -> f32 {
        if x < self.width && y < self.height { self.data[y * self.width + x] } else { 0.0 }
    }

    pub fn max(&self) -> f32 {
        self.data.iter().copied().fold(f32::NEG_INFINITY, f32::max).max(0.0)
    }

    pub fn min(&self) -> f32 {
        self.data.iter().copied().fold(f32::INFINITY, f32::min)
    }

    pub fn mean(&self) -> f32 {
        if self.data.is_empty() {
            return 0.0;
        }
        (self.data.iter().map(|&v| f64::from(v)).sum::<f64>() / self.data.len() as f64) as f32
    }

    /// Pixel (x, y) of the maximum value, first in row-major order on ties.
    pub fn argmax(&self) -> [usize; 2] {
        let mut best = 0;
        for (i, &v) in self.data.iter().enumerate() {
            if v > self.data[best] {
                best = i;
            }
        }
        [best % self.width.max(1), best / self.width.max(1)]
    }

    /// Sum of the values inside the disc of `radius` pixels around (cx, cy).
    pub fn mass_around(&self, cx: usize, cy: usize, radius: usize) -> f32 {
        let r = radius as isize;
        let mut sum = 0.0f64;
        for dy in -r..=r {
            for dx in -r..=r {
                if dx * dx + dy * dy > r * r {
                    continue;
                }
                let (x, y) = (cx as isize + dx, cy as isize + dy);
                if x >= 0 && y >= 0 {
                    sum += f64::from(self.get(x as usize, y as usize));
                }
            }
        }
        sum as f32
    }

    /// Add a Gaussian blob (peak `peak`, std-dev `sigma` pixels) and keep the per-pixel maximum.
    pub fn add_gaussian_max(&mut self, cx: f32, cy: f32, sigma: f32, peak: f32) {
        let s2 = 2.0 * sigma * sigma;
        for y in 0..self.height {
            for x in 0..self.width {
                let d2 = (x as f32 - cx).powi(2) + (y as f32 - cy).powi(2);
                let v = peak * (-d2 / s2).exp();
                let cell = &mut self.data[y * self.width + x];
                *cell = cell.max(v);
            }
        }
    }

    /// Min-max normalised copy in [0, 1] (`(v - min) / (max - min + eps)`).
    pub fn normalized(&self, eps: f32) -> Self {
        let (lo, hi) = (self.min(), self.data.iter().copied().fold(f32::NEG_INFINITY, f32::max));
        let data = self.data.iter().map(|&v| (v - lo) / (hi - lo + eps)).collect();
        Self { width: self.width, height: self.height, data }
    }

    /// Bilinear resize with half-pixel centres (PyTorch `align_corners=False`).
    pub fn resized(&self, width: usize, height: usize) -> Self {
        if width == self.width && height == self.height {
            return self.clone();
        }
        let sx = self.width as f32 / width as f32;
        let sy = self.height as f32 / height as f32;
        let sample = |src: f32, scale_limit: usize| -> (usize, usize, f32) {
            let s = src.max(0.0);
            let i0 = (s.floor() as usize).min(scale_limit - 1);
            let i1 = (i0 + 1).min(scale_limit - 1);
            (i0, i1, s - i0 as f32)
        };
        Self::from_fn(width, height, |x, y| {
            let (x0, x1, fx) = sample((x as f32 + 0.5) * sx - 0.5, self.width);
            let (y0, y1, fy) = sample((y as f32 + 0.5) * sy - 0.5, self.height);
            let top = self.get(x0, y0) * (1.0 - fx) + self.get(x1, y0) * fx;
            let bottom = self.get(x0, y1) * (1.0 - fx) + self.get(x1, y1) * fx;
            top * (1.0 - fy) + bottom * fy
        })
    }

    /// Summary for records.
    pub fn summary(&self) -> HeatmapSummary {
        let max = self.max();
        let half = max * 0.5;
        let covered = self.data.iter().filter(|&&v| max > 0.0 && v >= half).count();
        HeatmapSummary {
            width: self.width,
            height: self.height,
            max: round6(max),
            mean: round6(self.mean()),
            peak: self.argmax(),
            coverage: round6(covered as f32 / self.data.len().max(1) as f32),
        }
    }

    /// Read a 2-D float32 or float64 `.npy` file (shape `(height, width)`).
    pub fn read_npy(path: &std::path::Path) -> Result<Self, HeatmapError> {
        let err = |reason: String| HeatmapError::Read { path: path.display().to_string(), reason };
        let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
        Self::from_npy_bytes(&bytes).map_err(err)
    }

    /// Decode a 2-D float32 or float64 `.npy` array (shape `(height, width)`).
    pub fn from_npy_bytes(bytes: &[u8]) -> Result<Self, String> {
        let npy = crate::readers::open_npy(bytes)?;
        let shape = npy.shape().to_vec();
        let [h, w] = shape[..] else {
            return Err(format!("expected a 2-D array, got shape {shape:?}"));
        };
        if npy.order() != npyz::Order::C && h > 1 && w > 1 {
            return Err("Fortran-ordered arrays are not supported; save with C order".into());
        }
        let data: Vec<f32> = match npy.dtype() {
            npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Float && t.size_field() == 4 => {
                npy.into_vec::<f32>().map_err(|e| e.to_string())?
            }
            npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Float && t.size_field() == 8 => {
                npy.into_vec::<f64>().map_err(|e| e.to_string())?.into_iter().map(|v| v as f32).collect()
            }
            other => return Err(format!("expected float32 or float64, got {}", other.descr())),
        };
        let (w, h) = (usize::try_from(w).map_err(|e| e.to_string())?, usize::try_from(h).map_err(|e| e.to_string())?);
        Self::new(w, h, data).map_err(|e| e.to_string())
    }

    /// Write as a 2-D float32 `.npy` file (shape `(height, width)`).
    pub fn write_npy(&self, path: &std::path::Path) -> std::io::Result<()> {
        use npyz::WriterBuilder;
        let mut file = std::io::BufWriter::new(std::fs::File::create(path)?);
        let mut writer = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&[self.height as u64, self.width as u64])
            .writer(&mut file)
            .begin_nd()?;
        writer.extend(self.data.iter().copied())?;
        writer.finish()
    }
}

/// Round to 6 decimals for records (stable, readable JSON).
pub fn round6(v: f32) -> f64 {
    (f64::from(v) * 1e6).round() / 1e6
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_wrong_length_and_nan() {
        assert!(matches!(Heatmap::new(2, 2, vec![0.0; 3]), Err(HeatmapError::Size { expected: 4, .. })));
        assert!(matches!(
            Heatmap::new(2, 2, vec![0.0, 0.0, f32::NAN, 0.0]),
            Err(HeatmapError::NonFinite { x: 0, y: 1 })
        ));
    }

    #[test]
    fn gaussian_peak_and_summary() {
        let mut h = Heatmap::zeros(32, 16);
        h.add_gaussian_max(20.0, 5.0, 2.0, 0.8);
        assert_eq!(h.argmax(), [20, 5]);
        assert!((h.max() - 0.8).abs() < 1e-6);
        let s = h.summary();
        assert_eq!(s.peak, [20, 5]);
        assert!(s.coverage > 0.0 && s.coverage < 0.1);
    }

    #[test]
    fn resize_matches_align_corners_false() {
        // 2x1 -> 4x1 with align_corners=False gives [a, .75a+.25b, .25a+.75b, b].
        let h = Heatmap::new(2, 1, vec![0.0, 1.0]).unwrap();
        let r = h.resized(4, 1);
        assert_eq!(r.data(), &[0.0, 0.25, 0.75, 1.0]);
    }

    #[test]
    fn npy_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("h.npy");
        let h = Heatmap::from_fn(3, 2, |x, y| (x + 10 * y) as f32);
        h.write_npy(&p).unwrap();
        assert_eq!(Heatmap::read_npy(&p).unwrap(), h);
    }
}
