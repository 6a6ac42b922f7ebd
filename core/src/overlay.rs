//! Overlay pictures for people: a photo with a heatmap blended in a jet colour map, and
//! markers for heatmap peaks, grasp candidates and the grasp points chosen per arm.

use crate::Heatmap;
use image::{Rgb, RgbImage};

/// Shape of a marker.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MarkerShape {
    /// A plus sign, for chosen grasp points.
    Cross,
    /// An open circle, for candidates.
    Ring,
    /// A filled disc, for peaks.
    Dot,
}

/// A marker at a pixel of the photo.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Marker {
    pub pixel: [f64; 2],
    pub color: [u8; 3],
    pub shape: MarkerShape,
    /// Radius in pixels.
    pub size: u32,
}

/// Colours of the two arms in overlays (left blue, right red) and of candidates (white).
pub const LEFT_COLOR: [u8; 3] = [40, 110, 255];
pub const RIGHT_COLOR: [u8; 3] = [255, 50, 40];
pub const CANDIDATE_COLOR: [u8; 3] = [255, 255, 255];

/// The jet colour map: 0 is dark blue, 0.5 green, 1 dark red.
pub fn jet(v: f32) -> [u8; 3] {
    let v = if v.is_finite() { v.clamp(0.0, 1.0) } else { 0.0 };
    let channel = |x: f32| ((1.5 - (4.0 * v - x).abs()).clamp(0.0, 1.0) * 255.0).round() as u8;
    [channel(3.0), channel(2.0), channel(1.0)]
}

/// The photo with `heatmap` (resized to the photo, min-max normalised) blended in with
/// weight `alpha` scaled by the heat, so cold areas keep the photo.
pub fn heatmap_overlay(photo: &RgbImage, heatmap: &Heatmap, alpha: f32) -> RgbImage {
    let (w, h) = photo.dimensions();
    let heat = heatmap.resized(w as usize, h as usize).normalized(1e-8);
    let mut out = photo.clone();
    for (x, y, px) in out.enumerate_pixels_mut() {
        let v = heat.get(x as usize, y as usize);
        let c = jet(v);
        let a = alpha * (0.35 + 0.65 * v);
        for (value, colour) in px.0.iter_mut().zip(c) {
            *value = (f32::from(*value) * (1.0 - a) + f32::from(colour) * a).round() as u8;
        }
    }
    out
}

/// Draw a marker (clipped at the borders), with a dark outline so it shows on any colour.
pub fn draw_marker(img: &mut RgbImage, m: &Marker) {
    let (w, h) = img.dimensions();
    let r = m.size.max(1) as i64;
    let (cx, cy) = (m.pixel[0].round() as i64, m.pixel[1].round() as i64);
    let mut put = |x: i64, y: i64, c: [u8; 3]| {
        if x >= 0 && y >= 0 && (x as u32) < w && (y as u32) < h {
            img.put_pixel(x as u32, y as u32, Rgb(c));
        }
    };
    for pass in 0..2 {
        let (c, grow) = if pass == 0 { ([0, 0, 0], 1) } else { (m.color, 0) };
        for dy in -(r + grow)..=(r + grow) {
            for dx in -(r + grow)..=(r + grow) {
                let d2 = dx * dx + dy * dy;
                let on = match m.shape {
                    MarkerShape::Cross => (dx.abs() <= grow || dy.abs() <= grow) && d2 <= (r + grow) * (r + grow),
                    MarkerShape::Ring => {
                        let (lo, hi) = ((r - 1 - grow).max(0), r + grow);
                        d2 >= lo * lo && d2 <= hi * hi
                    }
                    MarkerShape::Dot => d2 <= (r + grow) * (r + grow),
                };
                if on {
                    put(cx + dx, cy + dy, c);
                }
            }
        }
    }
}

/// Encode an image as PNG bytes.
pub fn png_bytes(img: &RgbImage) -> Result<Vec<u8>, image::ImageError> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jet_runs_blue_to_red() {
        assert_eq!(jet(0.0), [0, 0, 128]);
        assert_eq!(jet(0.5), [128, 255, 128]);
        assert_eq!(jet(1.0), [128, 0, 0]);
    }

    #[test]
    fn overlay_heats_the_peak_and_marker_is_drawn() {
        let photo = RgbImage::from_pixel(32, 32, Rgb([100, 100, 100]));
        let mut heat = Heatmap::zeros(16, 16);
        heat.add_gaussian_max(4.0, 4.0, 1.5, 1.0);
        let mut out = heatmap_overlay(&photo, &heat, 0.6);
        let hot = out.get_pixel(9, 9).0;
        let cold = out.get_pixel(28, 28).0;
        assert!(hot[0] > cold[0], "peak is red-shifted: {hot:?} vs {cold:?}");
        draw_marker(&mut out, &Marker { pixel: [20.0, 20.0], color: RIGHT_COLOR, shape: MarkerShape::Cross, size: 3 });
        assert_eq!(out.get_pixel(20, 20).0, RIGHT_COLOR);
        assert_eq!(out.get_pixel(20, 23).0, RIGHT_COLOR);
    }
}
