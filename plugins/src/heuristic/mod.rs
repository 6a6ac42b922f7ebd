//! The `heuristic` grounding plugin: weight-free affordance grounding of a flat-laid object.
//!
//! It segments the object from the table (OpenCV: colour distance with Otsu, height above the
//! table plane from the aligned depth image, morphology, external contours), fits the
//! category's part geometry to the contour to find its orientation and parts (sleeves,
//! shoulders, hem, collar, waist, legs, corners, straps, brim, centre), and answers each
//! AGDDO15 verb-noun prompt with Gaussians on the matching landmarks (peak 1, width 4.5 % of
//! the object's size, the kernel the ground truth uses). As in the OEKFM of OS-AGDO (IROS
//! 2025), ORB keypoints found along the object's edges raise the map up to 20 % around them
//! (the map is then rescaled to peak 1). The confidence is how well the contour fits the
//! category. Where the planner expects the object folded (the folds its steps have made, on
//! the goal model's lines) and the flat template fits below the confidence the step needs, the
//! folded template is fitted too and the better fit grounds the step, so a step on folded cloth
//! finds its parts. Landmarks follow the strategies' side convention: `pick` on the right side of
//! the object, `place` on the left. Without a configured category, the best-fitting one is used.

pub mod fit;
pub mod segment;

use agdo_core::score::FoldSpec;
use agdo_core::vocab::{AGDDO15_CATEGORIES, agddo15_affordances};
use agdo_core::{Affordance, Expectation, Frame, Grounding, GroundingError, GroundingPlugin, Heatmap, PluginConfig};
use fit::{CategoryModel, Fit};

/// Registry name.
pub const NAME: &str = "heuristic";
/// Landmark kernel width as a fraction of the object's larger side.
pub const SIGMA_FRACTION: f64 = 0.045;
/// Most the edge keypoints raise the map.
pub const KEYPOINT_GAIN: f32 = 0.2;

/// What the plugin saw in one frame: the fit and the landmarks, or nothing.
#[derive(Debug, Clone)]
pub struct Analysis {
    pub fit: Option<Fit>,
    pub landmarks: Vec<(&'static str, [f64; 2])>,
    pub edge_keypoints: Vec<[f32; 2]>,
    /// Per-pixel maximum of the keypoint kernels (row-major, empty without keypoints).
    pub keypoint_map: Vec<f32>,
}

/// Per-pixel maximum with a Gaussian of peak 1, evaluated within 4 sigma.
fn add_kernel(data: &mut [f32], width: usize, height: usize, centre: [f32; 2], sigma: f32) {
    let r = 4.0 * sigma;
    let span = |c: f32, n: usize| {
        ((c - r).floor().max(0.0) as usize, ((c + r).ceil().max(0.0) as usize).min(n.saturating_sub(1)))
    };
    let ((x0, x1), (y0, y1)) = (span(centre[0], width), span(centre[1], height));
    let s2 = 2.0 * sigma * sigma;
    for y in y0..=y1 {
        for x in x0..=x1 {
            let d2 = (x as f32 - centre[0]).powi(2) + (y as f32 - centre[1]).powi(2);
            let cell = &mut data[y * width + x];
            *cell = cell.max((-d2 / s2).exp());
        }
    }
}

/// The best-fitting of `models` to the segmented object.
fn best_fit<'m>(
    seg: &segment::Segmentation,
    models: impl Iterator<Item = &'m CategoryModel>,
) -> Option<(&'m CategoryModel, Fit)> {
    models.map(|m| (m, fit::fit(seg, m))).max_by(|a, b| a.1.confidence.total_cmp(&b.1.confidence))
}

/// The heuristic plugin.
pub struct HeuristicPlugin {
    vocabulary: Vec<Affordance>,
    /// The configured category's model, or every category's for a best-fit choice.
    models: Vec<CategoryModel>,
}

impl HeuristicPlugin {
    /// Build from the configuration; `category` picks the object's geometry.
    pub fn from_config(cfg: &PluginConfig) -> Result<Self, GroundingError> {
        let models = match &cfg.category {
            Some(c) => vec![CategoryModel::new(c).ok_or_else(|| GroundingError::MissingConfig {
                plugin: NAME.into(),
                what: format!(
                        "a known object category (got `{c}`{}; known: {})",
                        agdo_core::vocab::nearest(c, AGDDO15_CATEGORIES)
                            .map(|s| format!(", did you mean `{s}`?"))
                            .unwrap_or_default(),
                        AGDDO15_CATEGORIES.join(", ")
                    ),
            })?],
            None => AGDDO15_CATEGORIES.iter().filter_map(|c| CategoryModel::new(c)).collect(),
        };
        Ok(Self { vocabulary: agddo15_affordances(), models })
    }

    fn backend(e: opencv::Error) -> GroundingError {
        GroundingError::Backend { plugin: NAME.into(), reason: format!("OpenCV: {e}") }
    }

    /// Segment, fit and locate the landmarks of one frame.
    pub fn analyse(&self, frame: &Frame) -> Result<Analysis, GroundingError> {
        self.analyse_expecting(frame, &[], 1.0)
    }

    /// The same, where the planner expects the object folded along `folds`: when the flat
    /// template fits below `enough` (the step's confidence), the folded template is fitted
    /// too and the better fit is taken (a fold that did not happen leaves the flat one better).
    #[tracing::instrument(skip_all, fields(frame = frame.id, folds = folds.len()))]
    pub fn analyse_expecting(
        &self,
        frame: &Frame,
        folds: &[FoldSpec],
        enough: f32,
    ) -> Result<Analysis, GroundingError> {
        let (w, h) = frame.rgb.dimensions();
        if w < 16 || h < 16 {
            return Err(GroundingError::BadFrame {
                plugin: NAME.into(),
                reason: format!("image of {w}x{h} is too small"),
            });
        }
        let Some(seg) = segment::segment(frame).map_err(Self::backend)? else {
            tracing::debug!("no object stands out from the table");
            return Ok(Analysis {
                fit: None,
                landmarks: Vec::new(),
                edge_keypoints: Vec::new(),
                keypoint_map: Vec::new(),
            });
        };
        let flat = best_fit(&seg, self.models.iter())
            .ok_or_else(|| GroundingError::Backend { plugin: NAME.into(), reason: "no category model".into() })?;
        let folded: Vec<CategoryModel> = if folds.is_empty() || flat.1.confidence >= enough {
            Vec::new()
        } else {
            self.models.iter().filter_map(|m| m.folded(folds)).collect()
        };
        let (model, fit) = match best_fit(&seg, folded.iter()) {
            Some(f) if f.1.confidence > flat.1.confidence => f,
            _ => flat,
        };
        let landmarks = fit::landmarks(&seg, &fit, model);
        let band = (0.03 * fit.size()).max(3.0) as f32;
        let edge_keypoints = segment::edge_keypoints(frame, &seg, band).map_err(Self::backend)?;
        tracing::debug!(
            category = fit.category,
            folds = model.fold_count(),
            iou = fit.iou,
            confidence = fit.confidence,
            angle_deg = fit.angle.to_degrees(),
            used_depth = seg.used_depth,
            keypoints = edge_keypoints.len(),
            "object fitted"
        );
        let (w, h) = (w as usize, h as usize);
        let mut keypoint_map = if edge_keypoints.is_empty() { Vec::new() } else { vec![0.0; w * h] };
        let key_sigma = (SIGMA_FRACTION * fit.size() / 3.0).max(1.0) as f32;
        for k in &edge_keypoints {
            add_kernel(&mut keypoint_map, w, h, *k, key_sigma);
        }
        Ok(Analysis { fit: Some(fit), landmarks, edge_keypoints, keypoint_map })
    }

    /// The heatmap of one affordance from an analysis.
    pub fn heatmap(analysis: &Analysis, affordance: &str, width: usize, height: usize) -> Heatmap {
        let Some(fit) = &analysis.fit else { return Heatmap::zeros(width, height) };
        let sigma = (SIGMA_FRACTION * fit.size()).max(1.0) as f32;
        let mut data = vec![0.0f32; width * height];
        for (_, p) in analysis.landmarks.iter().filter(|(a, _)| *a == affordance) {
            add_kernel(&mut data, width, height, [p[0] as f32, p[1] as f32], sigma);
        }
        if analysis.keypoint_map.len() == data.len() {
            for (v, k) in data.iter_mut().zip(&analysis.keypoint_map) {
                *v *= 1.0 + KEYPOINT_GAIN * k;
            }
        }
        let top = data.iter().copied().fold(0.0, f32::max);
        if top > 0.0 {
            data.iter_mut().for_each(|v| *v /= top);
        }
        Heatmap::new(width, height, data).unwrap_or_else(|_| Heatmap::zeros(width, height))
    }
}

impl GroundingPlugin for HeuristicPlugin {
    fn name(&self) -> &str {
        NAME
    }

    fn vocabulary(&self) -> &[Affordance] {
        &self.vocabulary
    }

    fn ground(&self, frame: &Frame, prompts: &[Affordance]) -> Result<Vec<Grounding>, GroundingError> {
        self.ground_expecting(frame, prompts, &Expectation { folds: Vec::new(), min_confidence: 1.0 })
    }

    fn ground_expecting(
        &self,
        frame: &Frame,
        prompts: &[Affordance],
        expected: &Expectation,
    ) -> Result<Vec<Grounding>, GroundingError> {
        self.check_prompts(prompts)?;
        let analysis = self.analyse_expecting(frame, &expected.folds, expected.min_confidence)?;
        let (w, h) = (frame.rgb.width() as usize, frame.rgb.height() as usize);
        Ok(prompts
            .iter()
            .map(|p| {
                let heatmap = Self::heatmap(&analysis, p.as_str(), w, h);
                let has = analysis.landmarks.iter().any(|(a, _)| *a == p.as_str());
                let confidence = match (&analysis.fit, has) {
                    (Some(f), true) => f.confidence,
                    _ => 0.0,
                };
                Grounding { prompt: p.clone(), heatmap, confidence }
            })
            .collect())
    }

    fn weights_hash(&self) -> Option<String> {
        Some(format!("heuristic-v1:{}", self.models.iter().map(|m| m.category).collect::<Vec<_>>().join("+")))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests;
