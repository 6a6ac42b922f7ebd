//! Training-time augmentation of the released OS-AGDO (IROS 2025) / OOAL (CVPR 2024) recipe:
//! the one-shot photo and its 15 affordance maps are resized to 256x256 (bilinear,
//! antialiased, once per example), then every iteration takes the same random 224x224 crop
//! of both and flips both horizontally with probability 0.5. The photo is then normalised
//! with the ImageNet mean and std like at inference; the 8-bit crop is kept for ORB (OEKFM).
//!
//! Randomness is a SplitMix64 stream seeded from (run seed, iteration), and the example order
//! a per-epoch Fisher-Yates shuffle seeded from (run seed, epoch): iteration `i` of a run does
//! the same thing whether or not the run was resumed in between.

use crate::models::ModelError;
use crate::models::config::INPUT_SIZE;
use crate::models::preprocess::{normalize, to_rgb};
use agdo_core::Heatmap;
use tch::{Device, Kind, Tensor};

/// Side the photo and maps are resized to before cropping.
pub const RESIZE: i64 = 256;
/// Side of the random crop (the network input).
pub const CROP: i64 = INPUT_SIZE;
/// Probability of a horizontal flip.
pub const FLIP_PROBABILITY: f64 = 0.5;

/// SplitMix64 (Steele, Lea and Flood 2014): a small, well-mixed deterministic generator.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// A stream for one purpose (`stream`) at one step (`index`) of a run seeded `seed`.
    pub fn for_step(seed: u64, stream: u64, index: u64) -> Self {
        let mut s = Self(seed ^ 0x6a09_e667_f3bc_c908);
        let a = s.next_u64() ^ stream.wrapping_mul(0x9e37_79b9_7f4a_7c15);
        Self(a ^ index.wrapping_mul(0xbf58_476d_1ce4_e5b9))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform integer in 0..=max.
    pub fn up_to(&mut self, max: u64) -> u64 {
        self.next_u64() % (max + 1)
    }
}

const ORDER_STREAM: u64 = 1;
const CROP_STREAM: u64 = 2;

/// The example index trained at 1-based iteration `iter`: each epoch visits every example
/// once, in an order shuffled per epoch.
pub fn example_for_iteration(seed: u64, iter: u64, examples: usize) -> usize {
    let n = examples.max(1) as u64;
    let (epoch, position) = ((iter.max(1) - 1) / n, (iter.max(1) - 1) % n);
    let mut order: Vec<usize> = (0..examples.max(1)).collect();
    let mut rng = SplitMix64::for_step(seed, ORDER_STREAM, epoch);
    for i in (1..order.len()).rev() {
        let j = rng.up_to(i as u64) as usize;
        order.swap(i, j);
    }
    order[position as usize]
}

/// Where to crop and whether to flip at one iteration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CropFlip {
    pub x: i64,
    pub y: i64,
    pub flip: bool,
}

impl CropFlip {
    /// The crop and flip of 1-based iteration `iter`.
    pub fn for_iteration(seed: u64, iter: u64) -> Self {
        let mut rng = SplitMix64::for_step(seed, CROP_STREAM, iter);
        let span = (RESIZE - CROP) as u64;
        let x = rng.up_to(span) as i64;
        let y = rng.up_to(span) as i64;
        Self { x, y, flip: rng.next_f64() < FLIP_PROBABILITY }
    }
}

/// A one-shot example at 256x256, on the training device.
#[derive(Debug)]
pub struct PreparedExample {
    pub category: String,
    /// (1, 3, 256, 256) f32 in 0..255.
    pub pixels: Tensor,
    /// (1, K, 256, 256) f32 in [0, 1] (label / 255).
    pub labels: Tensor,
}

/// One augmented training input.
#[derive(Debug)]
pub struct Augmented {
    /// (1, 3, 224, 224) ImageNet-normalised.
    pub image: Tensor,
    /// The 8-bit 224x224 crop, for ORB.
    pub rgb: image::RgbImage,
    /// (1, K, 224, 224) in [0, 1].
    pub labels: Tensor,
}

fn resize_aa(x: &Tensor) -> Result<Tensor, ModelError> {
    Ok(x.f_internal_upsample_bilinear2d_aa([RESIZE, RESIZE], false, None, None)?)
}

impl PreparedExample {
    /// Resize a photo and its maps (same size as the photo) to 256x256 on `device`.
    pub fn new(
        category: &str,
        rgb: &image::RgbImage,
        heatmaps: &[Heatmap],
        device: Device,
    ) -> Result<Self, ModelError> {
        let (w, h) = (i64::from(rgb.width()), i64::from(rgb.height()));
        if w == 0 || h == 0 || heatmaps.is_empty() {
            return Err(ModelError::Input(format!("one-shot example `{category}` is empty")));
        }
        if let Some(m) = heatmaps.iter().find(|m| (m.width() as i64, m.height() as i64) != (w, h)) {
            return Err(ModelError::Input(format!(
                "one-shot example `{category}`: a map is {}x{} but the photo is {w}x{h}",
                m.width(),
                m.height()
            )));
        }
        let pixels = Tensor::f_from_data_size(rgb.as_raw(), &[h, w, 3], Kind::Uint8)?
            .f_permute([2, 0, 1])?
            .f_unsqueeze(0)?
            .f_to_kind(Kind::Float)?
            .f_to(device)?;
        let flat: Vec<f32> = heatmaps.iter().flat_map(|m| m.data().iter().copied()).collect();
        let labels = Tensor::f_from_slice(&flat)?.f_reshape([1, heatmaps.len() as i64, h, w])?.f_to(device)?;
        Ok(Self {
            category: category.to_owned(),
            pixels: resize_aa(&pixels)?.f_clamp(0.0, 255.0)?,
            labels: resize_aa(&labels)?.f_clamp(0.0, 1.0)?,
        })
    }

    /// Crop (and flip) the photo and the maps.
    pub fn augment(&self, cf: CropFlip) -> Result<Augmented, ModelError> {
        let crop = |t: &Tensor| -> Result<Tensor, ModelError> {
            let c = t.f_narrow(2, cf.y, CROP)?.f_narrow(3, cf.x, CROP)?;
            Ok(if cf.flip { c.f_flip([3])? } else { c })
        };
        let pixels = crop(&self.pixels)?;
        let labels = crop(&self.labels)?.f_contiguous()?;
        let rgb = to_rgb(&pixels)?;
        let image = normalize(&pixels)?;
        Ok(Augmented { image, rgb, labels })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn every_epoch_visits_every_example_once() {
        for epoch in 0..4u64 {
            let mut seen: Vec<usize> = (1..=15).map(|i| example_for_iteration(9, epoch * 15 + i, 15)).collect();
            seen.sort_unstable();
            assert_eq!(seen, (0..15).collect::<Vec<_>>());
        }
        let first: Vec<usize> = (1..=15).map(|i| example_for_iteration(9, i, 15)).collect();
        let second: Vec<usize> = (16..=30).map(|i| example_for_iteration(9, i, 15)).collect();
        assert_ne!(first, second, "epochs are shuffled differently");
    }

    #[test]
    fn crops_stay_inside_and_flip_about_half_the_time() {
        let all: Vec<CropFlip> = (1..=2000).map(|i| CropFlip::for_iteration(3, i)).collect();
        assert!(all.iter().all(|c| (0..=RESIZE - CROP).contains(&c.x) && (0..=RESIZE - CROP).contains(&c.y)));
        let flips = all.iter().filter(|c| c.flip).count();
        assert!((850..1150).contains(&flips), "{flips} flips in 2000");
        assert!(all.iter().any(|c| c.x == 0) && all.iter().any(|c| c.x == RESIZE - CROP));
        assert_eq!(CropFlip::for_iteration(3, 17), all[16]);
    }

    #[test]
    fn photo_and_maps_get_the_same_crop_and_flip() {
        // A photo whose red channel is the column index and a map that is hot in one corner.
        let rgb = image::RgbImage::from_fn(256, 256, |x, _| image::Rgb([x as u8, 0, 0]));
        let mut map = Heatmap::zeros(256, 256);
        map.add_gaussian_max(20.0, 30.0, 2.0, 1.0);
        let maps = vec![map.clone(), Heatmap::zeros(256, 256)];
        let ex = PreparedExample::new("towel", &rgb, &maps, Device::Cpu).unwrap();
        let a = ex.augment(CropFlip { x: 10, y: 12, flip: true }).unwrap();
        assert_eq!(a.image.size(), vec![1, 3, 224, 224]);
        assert_eq!(a.labels.size(), vec![1, 2, 224, 224]);
        // Flipped: the left column of the crop is source column 10 + 223.
        assert_eq!(a.rgb.get_pixel(0, 0).0[0], 233);
        assert_eq!(a.rgb.get_pixel(223, 0).0[0], 10);
        // The map's peak (20, 30) lands at x = 223 - (20 - 10), y = 30 - 12.
        let peak = a.labels.get(0).get(0).argmax(None, false).int64_value(&[]);
        assert_eq!((peak % 224, peak / 224), (213, 18));
    }
}
