//! Input preparation of OS-AGDO and OOAL: an 8-bit RGB photo becomes a (1, 3, 224, 224)
//! tensor, resized bilinearly (antialiased, align_corners false, as torchvision's tensor
//! `Resize`) when it is not 224x224 already (a 224x224 image is not resampled), divided by
//! 255 and normalised with the ImageNet mean (0.485, 0.456, 0.406) and std
//! (0.229, 0.224, 0.225). The resized 8-bit photo is also what ORB (OEKFM) looks at.

use super::ModelError;
use super::config::INPUT_SIZE;
use tch::{Device, Kind, Tensor};

pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The photo at network size: the normalised tensor and the 8-bit RGB picture.
#[derive(Debug)]
pub struct PreparedImage {
    /// (1, 3, 224, 224) f32, ImageNet-normalised.
    pub tensor: Tensor,
    /// The 224x224 photo (the input itself when it already was 224x224).
    pub rgb: image::RgbImage,
}

/// (H, W, 3) u8 pixels -> (1, 3, H, W) f32 in 0..255.
fn pixels(rgb: &image::RgbImage, device: Device) -> Result<Tensor, ModelError> {
    let (w, h) = (i64::from(rgb.width()), i64::from(rgb.height()));
    if w == 0 || h == 0 {
        return Err(ModelError::Input("the image is empty".into()));
    }
    let t = Tensor::f_from_data_size(rgb.as_raw(), &[h, w, 3], Kind::Uint8)?;
    Ok(t.f_permute([2, 0, 1])?.f_unsqueeze(0)?.f_to_kind(Kind::Float)?.f_to(device)?)
}

/// Prepare a photo for the network on `device`.
pub fn prepare(rgb: &image::RgbImage, device: Device) -> Result<PreparedImage, ModelError> {
    let x = pixels(rgb, device)?;
    let (x, rgb) = if rgb.width() as i64 == INPUT_SIZE && rgb.height() as i64 == INPUT_SIZE {
        (x, rgb.clone())
    } else {
        let x = x.f_internal_upsample_bilinear2d_aa([INPUT_SIZE, INPUT_SIZE], false, None, None)?;
        let resized = to_rgb(&x)?;
        (x, resized)
    };
    let tensor = normalize(&x)?;
    Ok(PreparedImage { tensor, rgb })
}

/// A `[1, 3, H, W]` tensor of 0..255 pixel values as an 8-bit RGB image (rounded, clamped).
pub(crate) fn to_rgb(x: &Tensor) -> Result<image::RgbImage, ModelError> {
    let (h, w) = match x.size().as_slice() {
        [1, 3, h, w] => (*h, *w),
        other => return Err(ModelError::Input(format!("expected a [1, 3, H, W] pixel tensor, got {other:?}"))),
    };
    let bytes = x
        .f_round()?
        .f_clamp(0.0, 255.0)?
        .f_to_kind(Kind::Uint8)?
        .f_squeeze_dim(0)?
        .f_permute([1, 2, 0])?
        .f_contiguous()?
        .f_to(Device::Cpu)?;
    let n = (h * w * 3) as usize;
    let mut data = vec![0u8; n];
    bytes.f_copy_data(&mut data, n)?;
    image::RgbImage::from_raw(w as u32, h as u32, data)
        .ok_or_else(|| ModelError::Input("image buffer has the wrong size".into()))
}

/// ImageNet normalisation of a `[1, 3, H, W]` tensor of 0..255 pixel values.
pub(crate) fn normalize(x: &Tensor) -> Result<Tensor, ModelError> {
    let device = x.device();
    let mean = Tensor::f_from_slice(&IMAGENET_MEAN)?.f_reshape([1, 3, 1, 1])?.f_to(device)?;
    let std = Tensor::f_from_slice(&IMAGENET_STD)?.f_reshape([1, 3, 1, 1])?.f_to(device)?;
    Ok(x.f_div_scalar(255.0)?.f_sub(&mean)?.f_div(&std)?)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn normalises_and_keeps_224_inputs() {
        let img = image::RgbImage::from_pixel(224, 224, image::Rgb([255, 0, 128]));
        let p = prepare(&img, Device::Cpu).unwrap();
        assert_eq!(p.tensor.size(), vec![1, 3, 224, 224]);
        let r = p.tensor.double_value(&[0, 0, 5, 7]);
        assert!((r - (1.0 - 0.485) / 0.229).abs() < 1e-5);
        assert_eq!(p.rgb, img);
    }

    #[test]
    fn resizes_other_sizes() {
        let img = image::RgbImage::from_pixel(320, 240, image::Rgb([10, 20, 30]));
        let p = prepare(&img, Device::Cpu).unwrap();
        assert_eq!(p.tensor.size(), vec![1, 3, 224, 224]);
        assert_eq!(p.rgb.get_pixel(100, 100), &image::Rgb([10, 20, 30]));
    }
}
