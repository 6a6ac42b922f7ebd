//! Affordance-grounding metrics KLD, SIM and NSS as defined by the evaluation of OS-AGDO
//! (IROS 2025) and OOAL (CVPR 2024) on AGDDO15.
//!
//! A predicted map is resized to 224x224 (bilinear, half-pixel centres as PyTorch's
//! `align_corners=False`) and min-max normalised to [0, 1] with eps 1e-10; the ground truth
//! is the grey mask divided by 255, then resized the same way. With eps 1e-12, p = pred /
//! sum(pred) and g = gt / sum(gt):
//! KLD = sum g ln(g / (p + eps) + eps), SIM = sum min(p, g), and NSS = the mean over the
//! fixation pixels ((gt - min) / (max - min) > 0.1) of (pred - mean) / std (population std).
//! Everything is computed in f64.

use crate::Heatmap;
use serde::{Deserialize, Serialize};

/// Side of the square grid the metrics are computed on.
pub const EVAL_SIZE: usize = 224;
/// Epsilon of the min-max normalisation of the prediction.
pub const NORMALISE_EPS: f64 = 1e-10;
/// Epsilon inside KLD.
pub const KLD_EPS: f64 = 1e-12;
/// Fixation threshold of NSS on the min-max normalised ground truth.
pub const NSS_FIXATION_THRESHOLD: f64 = 0.1;

/// Why the metrics of a map pair are undefined.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricsError {
    #[error("{what} map is empty")]
    Empty { what: &'static str },
    #[error("{what} map holds {got} values but is declared {width}x{height}")]
    Size { what: &'static str, width: usize, height: usize, got: usize },
    #[error("{what} map holds a non-finite value at index {index}")]
    NonFinite { what: &'static str, index: usize },
    #[error("ground truth is all zero: no affordance region to compare with")]
    EmptyGroundTruth,
    #[error("ground truth is constant: NSS has no fixation pixels")]
    ConstantGroundTruth,
    #[error("prediction is constant: after min-max normalisation it sums to zero")]
    ConstantPrediction,
}

/// The three metrics of one prediction against one ground truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Kullback-Leibler divergence of the ground truth from the prediction (lower is better).
    pub kld: f64,
    /// Similarity, the histogram intersection (higher is better, at most 1).
    pub sim: f64,
    /// Normalised scanpath saliency (higher is better).
    pub nss: f64,
}

impl Metrics {
    /// Mean over a set of images (`None` for an empty set).
    pub fn mean(all: &[Metrics]) -> Option<Metrics> {
        if all.is_empty() {
            return None;
        }
        let n = all.len() as f64;
        Some(Metrics {
            kld: all.iter().map(|m| m.kld).sum::<f64>() / n,
            sim: all.iter().map(|m| m.sim).sum::<f64>() / n,
            nss: all.iter().map(|m| m.nss).sum::<f64>() / n,
        })
    }
}

fn check(what: &'static str, data: &[f64], width: usize, height: usize) -> Result<(), MetricsError> {
    if width == 0 || height == 0 {
        return Err(MetricsError::Empty { what });
    }
    if data.len() != width * height {
        return Err(MetricsError::Size { what, width, height, got: data.len() });
    }
    if let Some(index) = data.iter().position(|v| !v.is_finite()) {
        return Err(MetricsError::NonFinite { what, index });
    }
    Ok(())
}

/// Bilinear resize of a row-major map with half-pixel centres (PyTorch `align_corners=False`,
/// no antialias): source coordinate = (dst + 0.5) * in / out - 0.5, clamped at 0 below and at
/// the last pixel above.
pub fn resize_bilinear(src: &[f64], width: usize, height: usize, out_w: usize, out_h: usize) -> Vec<f64> {
    if width == out_w && height == out_h {
        return src.to_vec();
    }
    let axis = |n_in: usize, n_out: usize| -> Vec<(usize, usize, f64)> {
        let scale = n_in as f64 / n_out as f64;
        (0..n_out)
            .map(|i| {
                let s = ((i as f64 + 0.5) * scale - 0.5).max(0.0);
                let i0 = (s.floor() as usize).min(n_in - 1);
                let i1 = (i0 + 1).min(n_in - 1);
                (i0, i1, s - i0 as f64)
            })
            .collect()
    };
    let xs = axis(width, out_w);
    let ys = axis(height, out_h);
    let mut out = Vec::with_capacity(out_w * out_h);
    for &(y0, y1, fy) in &ys {
        for &(x0, x1, fx) in &xs {
            let top = src[y0 * width + x0] * (1.0 - fx) + src[y0 * width + x1] * fx;
            let bottom = src[y1 * width + x0] * (1.0 - fx) + src[y1 * width + x1] * fx;
            out.push(top * (1.0 - fy) + bottom * fy);
        }
    }
    out
}

/// The prediction as the evaluation sees it: resized to 224x224, min-max normalised (eps 1e-10).
pub fn prepare_prediction(data: &[f64], width: usize, height: usize) -> Result<Vec<f64>, MetricsError> {
    check("prediction", data, width, height)?;
    let mut m = resize_bilinear(data, width, height, EVAL_SIZE, EVAL_SIZE);
    let lo = m.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = m.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    for v in &mut m {
        *v = (*v - lo) / (hi - lo + NORMALISE_EPS);
    }
    Ok(m)
}

/// The ground truth as the evaluation sees it: grey values / 255, resized to 224x224.
pub fn prepare_ground_truth(mask: &image::GrayImage) -> Result<Vec<f64>, MetricsError> {
    let (w, h) = (mask.width() as usize, mask.height() as usize);
    let data: Vec<f64> = mask.as_raw().iter().map(|&v| f64::from(v) / 255.0).collect();
    check("ground truth", &data, w, h)?;
    Ok(resize_bilinear(&data, w, h, EVAL_SIZE, EVAL_SIZE))
}

fn as_distribution(m: &[f64]) -> Option<Vec<f64>> {
    let sum: f64 = m.iter().sum();
    (sum > 0.0).then(|| m.iter().map(|v| v / sum).collect())
}

/// KLD, SIM and NSS of two maps already prepared on the same grid
/// ([`prepare_prediction`], [`prepare_ground_truth`]).
pub fn evaluate_prepared(pred: &[f64], gt: &[f64]) -> Result<Metrics, MetricsError> {
    if pred.is_empty() {
        return Err(MetricsError::Empty { what: "prediction" });
    }
    if gt.len() != pred.len() {
        return Err(MetricsError::Size { what: "ground truth", width: pred.len(), height: 1, got: gt.len() });
    }
    let g = as_distribution(gt).ok_or(MetricsError::EmptyGroundTruth)?;
    let p = as_distribution(pred).ok_or(MetricsError::ConstantPrediction)?;
    let kld = g.iter().zip(&p).map(|(&g, &p)| g * (g / (p + KLD_EPS) + KLD_EPS).ln()).sum();
    let sim = g.iter().zip(&p).map(|(&g, &p)| g.min(p)).sum();

    let n = pred.len() as f64;
    let mean = pred.iter().sum::<f64>() / n;
    let std = (pred.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    if std <= 0.0 {
        return Err(MetricsError::ConstantPrediction);
    }
    let g_lo = gt.iter().copied().fold(f64::INFINITY, f64::min);
    let g_hi = gt.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if g_hi <= g_lo {
        return Err(MetricsError::ConstantGroundTruth);
    }
    let (mut total, mut count) = (0.0, 0usize);
    for (&v, &t) in pred.iter().zip(gt) {
        if (t - g_lo) / (g_hi - g_lo) > NSS_FIXATION_THRESHOLD {
            total += (v - mean) / std;
            count += 1;
        }
    }
    let nss = total / count.max(1) as f64;
    Ok(Metrics { kld, sim, nss })
}

/// The metrics of one predicted heatmap (any size) against a grey ground-truth mask (0..255).
pub fn evaluate(pred: &Heatmap, gt_mask: &image::GrayImage) -> Result<Metrics, MetricsError> {
    let data: Vec<f64> = pred.data().iter().map(|&v| f64::from(v)).collect();
    let p = prepare_prediction(&data, pred.width(), pred.height())?;
    let g = prepare_ground_truth(gt_mask)?;
    evaluate_prepared(&p, &g)
}

/// The metrics of a predicted heatmap against a ground-truth heatmap in [0, 1] (as the data
/// set loader returns them): the ground truth is quantised to 0..255 like a stored mask.
pub fn evaluate_heatmaps(pred: &Heatmap, gt: &Heatmap) -> Result<Metrics, MetricsError> {
    let mask = crate::dataset::heatmap_to_grey(gt);
    evaluate(pred, &mask)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn blob(w: usize, h: usize, cx: f32, cy: f32, sigma: f32) -> Heatmap {
        let mut m = Heatmap::zeros(w, h);
        m.add_gaussian_max(cx, cy, sigma, 1.0);
        m
    }

    #[test]
    fn perfect_prediction_scores_best() {
        let gt = blob(224, 224, 100.0, 80.0, 12.0);
        let mask = crate::dataset::heatmap_to_grey(&gt);
        let good = evaluate(&gt, &mask).unwrap();
        let bad = evaluate(&blob(224, 224, 30.0, 190.0, 12.0), &mask).unwrap();
        assert!(good.kld < 0.05, "{good:?}");
        assert!(good.sim > 0.95, "{good:?}");
        assert!(bad.kld > good.kld + 1.0 && bad.sim < good.sim && bad.nss < good.nss, "{bad:?} vs {good:?}");
    }

    #[test]
    fn hand_computed_values_on_a_tiny_grid() {
        // Both maps on the prepared grid already: p = [0.5, 0.5, 0, 0], g = [1, 0, 0, 0].
        let pred = [1.0, 1.0, 0.0, 0.0];
        let gt = [1.0, 0.0, 0.0, 0.0];
        let m = evaluate_prepared(&pred, &gt).unwrap();
        let want_kld = (1.0 / (0.5 + KLD_EPS) + KLD_EPS).ln();
        assert!((m.kld - want_kld).abs() < 1e-12);
        assert!((m.sim - 0.5).abs() < 1e-12);
        // mean 0.5, std 0.5: the one fixation pixel scores (1 - 0.5) / 0.5 = 1.
        assert!((m.nss - 1.0).abs() < 1e-12);
    }

    #[test]
    fn undefined_cases_are_errors() {
        let mask = image::GrayImage::new(8, 8);
        assert_eq!(evaluate(&blob(8, 8, 4.0, 4.0, 2.0), &mask), Err(MetricsError::EmptyGroundTruth));
        let gt = crate::dataset::heatmap_to_grey(&blob(8, 8, 4.0, 4.0, 2.0));
        assert_eq!(evaluate(&Heatmap::zeros(8, 8), &gt), Err(MetricsError::ConstantPrediction));
        let full = image::GrayImage::from_pixel(8, 8, image::Luma([255]));
        assert_eq!(evaluate(&blob(8, 8, 4.0, 4.0, 2.0), &full), Err(MetricsError::ConstantGroundTruth));
        assert!(matches!(prepare_prediction(&[0.0; 3], 2, 2), Err(MetricsError::Size { got: 3, .. })));
        assert!(matches!(prepare_prediction(&[f64::NAN; 4], 2, 2), Err(MetricsError::NonFinite { index: 0, .. })));
    }

    #[test]
    fn resize_is_half_pixel_bilinear() {
        assert_eq!(resize_bilinear(&[0.0, 1.0], 2, 1, 4, 1), vec![0.0, 0.25, 0.75, 1.0]);
        assert_eq!(resize_bilinear(&[0.0, 1.0, 2.0, 3.0], 4, 1, 2, 1), vec![0.5, 2.5]);
    }
}
