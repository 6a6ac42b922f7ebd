//! OEKFM, the ORB-enhanced keypoint fusion module of OS-AGDO (IROS 2025): ORB keypoints
//! (OpenCV, nfeatures 600 as in the released training code, scale factor 1.2, 8 levels) on the
//! grayscale 224x224 photo give a map M, the per-pixel maximum of 9x9 Gaussians (sigma 1,
//! peak 1) centred at (int x, int y) of each keypoint, skipping keypoints whose window leaves
//! the image, clipped to [0, 2]; M' = 1 + (M - min M) / (max M - min M + 1e-8) lies in [1, 2]
//! and the refined heatmap is clamp(M' * heat, 0, 1).
//!
//! What ORB looks at ([`OekfmInput`]): by default the photo itself (`photo`). The released
//! code ran it on the ImageNet-normalised network input times 255 cast to uint8, the values
//! truncated toward zero and wrapped modulo 256 as a C cast does (`released`, see
//! [`released_image`]), with its 600 features: that mode re-scores published checkpoints the
//! way their tables were made. Fixed keypoints can be given instead of ORB (parity tests,
//! replay).

use super::ModelError;
use opencv::core::{KeyPoint, Mat, Vec3b, Vector, no_array};
use opencv::features2d::{ORB, ORB_ScoreType};
use opencv::prelude::*;
use tch::{Kind, Tensor};

/// Side of the Gaussian window.
pub const KERNEL: usize = 9;
/// Standard deviation of the Gaussians in pixels.
pub const SIGMA: f64 = 1.0;

/// ORB detector settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrbParams {
    pub features: i32,
    pub scale_factor: f32,
    pub levels: i32,
}

impl Default for OrbParams {
    /// The released training code: 600 features (the paper's ablation found 400 best).
    fn default() -> Self {
        Self { features: 600, scale_factor: 1.2, levels: 8 }
    }
}

/// The picture ORB looks at in OEKFM.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum OekfmInput {
    /// The 224x224 photo.
    #[default]
    Photo,
    /// The normalised network input times 255 cast to uint8, as the released code did.
    Released,
}

impl OekfmInput {
    pub fn name(self) -> &'static str {
        match self {
            Self::Photo => "photo",
            Self::Released => "released",
        }
    }
}

impl std::str::FromStr for OekfmInput {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "photo" => Ok(Self::Photo),
            "released" => Ok(Self::Released),
            other => Err(format!("unknown OEKFM input `{other}` (expected photo or released)")),
        }
    }
}

impl std::fmt::Display for OekfmInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The 8-bit RGB picture the released code gave ORB: every value of the ImageNet-normalised
/// (1, 3, H, W) input times 255 in f32, truncated toward zero and wrapped modulo 256
/// (`(x * 255).astype(uint8)` on x86: -1.7 becomes 255, 300.2 becomes 44).
pub fn released_image(normalised: &Tensor) -> Result<image::RgbImage, ModelError> {
    let (h, w) = match normalised.size().as_slice() {
        [1, 3, h, w] => (*h, *w),
        other => return Err(ModelError::Input(format!("expected a (1, 3, H, W) input tensor, got {other:?}"))),
    };
    let hwc = normalised
        .f_to_kind(Kind::Float)?
        .f_squeeze_dim(0)?
        .f_permute([1, 2, 0])?
        .f_contiguous()?
        .f_to(tch::Device::Cpu)?;
    let n = (h * w * 3) as usize;
    let mut values = vec![0f32; n];
    hwc.f_copy_data(&mut values, n)?;
    // `as i32` truncates toward zero (the values stay far inside i32), `as u8` wraps.
    let bytes = values.iter().map(|&v| (v * 255.0) as i32 as u8).collect();
    image::RgbImage::from_raw(w as u32, h as u32, bytes)
        .ok_or_else(|| ModelError::Input("image buffer has the wrong size".into()))
}

/// ORB keypoint positions (x, y) on the grayscale version of an 8-bit RGB image.
pub fn orb_keypoints(rgb: &image::RgbImage, params: &OrbParams) -> Result<Vec<[f32; 2]>, ModelError> {
    let (w, h) = (rgb.width() as i32, rgb.height() as i32);
    let colour = Mat::new_rows_cols_with_bytes::<Vec3b>(h, w, rgb.as_raw())?;
    let mut grey = Mat::default();
    opencv::imgproc::cvt_color(&colour, &mut grey, opencv::imgproc::COLOR_RGB2GRAY, 0)?;
    let mut orb = ORB::create(
        params.features,
        params.scale_factor,
        params.levels,
        31,
        0,
        2,
        ORB_ScoreType::HARRIS_SCORE,
        31,
        20,
    )?;
    let mut keypoints: Vector<KeyPoint> = Vector::new();
    orb.detect(&grey, &mut keypoints, &no_array())?;
    Ok(keypoints.iter().map(|k| [k.pt().x, k.pt().y]).collect())
}

/// The multiplier M' in [1, 2] (row-major, `height` x `width`) for the given keypoints.
pub fn keypoint_map(keypoints: &[[f32; 2]], width: usize, height: usize) -> Vec<f32> {
    let r = (KERNEL / 2) as i64;
    let kernel: Vec<f32> = (0..KERNEL * KERNEL)
        .map(|i| {
            let (dy, dx) = ((i / KERNEL) as f64 - r as f64, (i % KERNEL) as f64 - r as f64);
            (-(dx * dx + dy * dy) / (2.0 * SIGMA * SIGMA)).exp() as f32
        })
        .collect();
    let mut m = vec![0.0f32; width * height];
    for &[x, y] in keypoints {
        if !x.is_finite() || !y.is_finite() {
            continue;
        }
        let (cx, cy) = (x.trunc() as i64, y.trunc() as i64);
        if cx - r < 0 || cy - r < 0 || cx + r >= width as i64 || cy + r >= height as i64 {
            continue;
        }
        for ky in 0..KERNEL {
            for kx in 0..KERNEL {
                let (px, py) = ((cx - r) as usize + kx, (cy - r) as usize + ky);
                let cell = &mut m[py * width + px];
                *cell = cell.max(kernel[ky * KERNEL + kx]);
            }
        }
    }
    for v in &mut m {
        *v = v.clamp(0.0, 2.0);
    }
    let lo = m.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = m.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    m.iter().map(|&v| 1.0 + (v - lo) / (hi - lo + 1e-8)).collect()
}

/// Refine heatmaps (B, K, H, W) with the keypoint multiplier: clamp(M' * heat, 0, 1).
pub fn refine(heat: &Tensor, keypoints: &[[f32; 2]]) -> Result<Tensor, ModelError> {
    let size = heat.size();
    let [.., h, w] = size[..] else {
        return Err(ModelError::Input(format!("OEKFM expects (..., H, W) heatmaps, got {size:?}")));
    };
    let map = keypoint_map(keypoints, w as usize, h as usize);
    let map = Tensor::f_from_slice(&map)?.f_reshape([h, w])?.f_to(heat.device())?;
    Ok(heat.f_to_kind(Kind::Float)?.f_mul(&map)?.f_clamp(0.0, 1.0)?)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn map_peaks_at_keypoints_and_skips_edges() {
        let m = keypoint_map(&[[10.7, 20.2], [2.0, 2.0]], 32, 32);
        assert!((m[20 * 32 + 10] - 2.0).abs() < 1e-6);
        assert!((m[2 * 32 + 2] - 1.0).abs() < 1e-6, "edge keypoint must be skipped");
        assert!(m.iter().all(|&v| (1.0..=2.0).contains(&v)));
        let none = keypoint_map(&[], 8, 8);
        assert!(none.iter().all(|&v| v == 1.0));
    }

    #[test]
    fn released_image_truncates_and_wraps_like_a_c_cast() {
        let values = [-1.7f32 / 255.0, 300.2 / 255.0, 0.5 / 255.0, 2.0];
        let t = Tensor::from_slice(&[values, values, values].concat()).reshape([1, 3, 1, 4]);
        let img = released_image(&t).unwrap();
        let reds: Vec<u8> = (0..4).map(|x| img.get_pixel(x, 0).0[0]).collect();
        assert_eq!(reds, vec![255, 44, 0, 254]);
    }

    #[test]
    fn orb_finds_corners_of_a_checkerboard() {
        let img = image::RgbImage::from_fn(224, 224, |x, y| {
            if ((x / 28) + (y / 28)) % 2 == 0 { image::Rgb([230, 230, 230]) } else { image::Rgb([20, 20, 20]) }
        });
        let kps = orb_keypoints(&img, &OrbParams::default()).unwrap();
        assert!(!kps.is_empty());
        assert!(kps.iter().all(|k| k[0] >= 0.0 && k[0] < 224.0 && k[1] >= 0.0 && k[1] < 224.0));
    }
}
