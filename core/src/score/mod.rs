//! Task scores of an organizing run, from the cloth's state at the start and at the end.
//!
//! A category's goal is data in its strategy file (`goal:` of the strategy or of a plan): the
//! ideal result as the flat template folded along named lines in the plan's order (the one
//! place a geometric fold model belongs), and thresholds on measures taken from the folding
//! benchmarks:
//! - `coverage`: footprint at the end over the footprint at the start, as DeformableRavens
//!   measures cloth coverage (a quarter fold ideally reaches 0.25);
//! - `iou`: intersection over union of the final top view with the ideal folded outline, as
//!   DeformableRavens scores goal masks, the result allowed to lie up to 2 cm off (the
//!   placement accuracy of a grasp);
//! - `iou_aligned`: the same, with the ideal moved onto the end state first (centroids
//!   matched, the best turn within +-45 degrees): the object's shape wherever it was laid, for
//!   goals that move it (picked up and laid down again, flat);
//! - `particle_distance`: mean distance of the cloth's vertices from their positions in the
//!   ideal fold (SoftGym's folding measure), metres;
//! - `layers_median`: median number of cloth layers over the final footprint (a fold stacks);
//! - `area_change`: relative change of the cloth's surface area (the cloth neither tore nor
//!   stretched);
//! - `height_max`: how high the cloth's highest point stands above the table, metres;
//! - `lifted`: fraction of the cloth more than 3 cm above the table (hung on the rail);
//! - `moved`: distance of the cloth's centroid from where it started, metres;
//! - `off_box`: fraction of the cloth no longer on its box (a tissue pulled out).
//!
//! A run succeeds when every threshold its goal names holds.

pub mod raster;

use crate::world::cell::object_to_world;
use raster::TopView;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Which side of a fold line moves onto the other, in the object's image terms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Moving {
    Right,
    Left,
    Top,
    Bottom,
    /// The side away from the object's centre (a sleeve onto the body).
    Outside,
}

/// A fold line: one of the template's named lines, or a line across the object's bounds at a
/// fraction of its width (`vertical_at`, 0 = left edge) or height (`horizontal_at`, 0 = top).
/// With `carry`, the moving side is not turned over but carried across the line and laid the
/// right way up onto the other side (a sock onto its pair): its extent across the line is
/// mirrored, its shape is not.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FoldSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub line: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vertical_at: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub horizontal_at: Option<f64>,
    pub moving: Moving,
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub carry: bool,
}

/// Thresholds a run must meet; each one named is checked.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Thresholds {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coverage_max: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coverage_min: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub iou_min: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub iou_aligned_min: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub particle_distance_max: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layers_median_min: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub area_change_max: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lifted_min: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub moved_min: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub off_box_min: Option<f64>,
}

/// The goal of a category or plan.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Goal {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    /// The ideal result: the flat template folded along these lines in order.
    #[serde(default)]
    pub ideal: Vec<FoldSpec>,
    pub success: Thresholds,
}

/// Why a goal cannot be evaluated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScoreError {
    #[error("fold {index}: the template has no line `{name}` (it has: {known})")]
    UnknownLine { index: usize, name: String, known: String },
    #[error("fold {index}: give exactly one of `line`, `vertical_at`, `horizontal_at`")]
    LineSpec { index: usize },
    #[error("the end state has {got} vertices, the scene {expected}")]
    VertexCount { got: usize, expected: usize },
    #[error("threshold `{0}` must be finite and not negative")]
    Threshold(&'static str),
}

impl Goal {
    /// Check the goal's shape (thresholds finite; each fold one line).
    pub fn validate(&self) -> Result<(), ScoreError> {
        for (i, f) in self.ideal.iter().enumerate() {
            let given = usize::from(f.line.is_some())
                + usize::from(f.vertical_at.is_some())
                + usize::from(f.horizontal_at.is_some());
            if given != 1 {
                return Err(ScoreError::LineSpec { index: i });
            }
        }
        for (name, v) in self.success.named() {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ScoreError::Threshold(name));
            }
        }
        Ok(())
    }
}

/// One threshold of a goal: the measure it bounds, from which side, and the limit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bound {
    pub threshold: &'static str,
    pub measure: &'static str,
    /// The measure must stay at or below the limit (`_max`), else at or above it (`_min`).
    pub is_max: bool,
    pub limit: f64,
}

impl Thresholds {
    /// The thresholds the goal names, as bounds on measures.
    pub fn bounds(&self) -> Vec<Bound> {
        self.named()
            .into_iter()
            .map(|(threshold, limit)| {
                let (measure, side) = threshold.rsplit_once('_').unwrap_or((threshold, "min"));
                Bound { threshold, measure, is_max: side == "max", limit }
            })
            .collect()
    }

    fn named(&self) -> Vec<(&'static str, f64)> {
        [
            ("coverage_max", self.coverage_max),
            ("coverage_min", self.coverage_min),
            ("iou_min", self.iou_min),
            ("iou_aligned_min", self.iou_aligned_min),
            ("particle_distance_max", self.particle_distance_max),
            ("layers_median_min", self.layers_median_min),
            ("area_change_max", self.area_change_max),
            ("lifted_min", self.lifted_min),
            ("moved_min", self.moved_min),
            ("off_box_min", self.off_box_min),
        ]
        .into_iter()
        .filter_map(|(n, v)| v.map(|v| (n, v)))
        .collect()
    }
}

/// The object's template as placed in the scene, for the ideal fold.
#[derive(Debug, Clone, PartialEq)]
pub struct PlacedTemplate<'a> {
    /// Flat rest shape of the cloth, object coordinates.
    pub rest: &'a [[f64; 2]],
    pub triangles: &'a [[u32; 3]],
    /// Named fold lines, object coordinates.
    pub lines: &'a BTreeMap<String, [[f64; 2]; 2]>,
    /// Template bounds, object coordinates.
    pub bounds: [f64; 4],
    pub centre: [f64; 2],
    pub yaw: f64,
    pub table_z: f64,
    /// Top of the box the cloth starts on, and its footprint (min x, min y, max x, max y), if any.
    pub box_top: Option<(f64, [f64; 4])>,
}

/// One checked threshold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Check {
    pub threshold: String,
    pub limit: f64,
    pub value: f64,
    pub passed: bool,
}

/// The score of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Score {
    pub success: bool,
    pub measures: BTreeMap<String, f64>,
    pub checks: Vec<Check>,
    /// The first failed check, in words.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub failure: Option<String>,
}

/// One fold as a reflection: points on the moving side of the line go to their mirror image
/// (or, for a carry, are shifted across the line by `shift`, against the normal).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reflection {
    /// A point of the fold line.
    pub origin: [f64; 2],
    /// Unit normal of the line, pointing to the moving side.
    pub normal: [f64; 2],
    /// For a carry: how far the moving side is shifted across the line.
    pub shift: Option<f64>,
}

impl Reflection {
    /// How far `p` lies on the moving side (negative: on the side that stays).
    pub fn side(&self, p: [f64; 2]) -> f64 {
        self.normal[0] * (p[0] - self.origin[0]) + self.normal[1] * (p[1] - self.origin[1])
    }

    /// Mirror `p` across the line.
    pub fn mirror(&self, p: [f64; 2]) -> [f64; 2] {
        let s = self.side(p);
        [p[0] - 2.0 * s * self.normal[0], p[1] - 2.0 * s * self.normal[1]]
    }

    /// Where `p` lies after the fold: mirrored (or shifted across, for a carry) when on the
    /// moving side.
    pub fn apply(&self, p: [f64; 2]) -> [f64; 2] {
        match (self.side(p) > 0.0, self.shift) {
            (false, _) => p,
            (true, None) => self.mirror(p),
            (true, Some(d)) => [p[0] - d * self.normal[0], p[1] - d * self.normal[1]],
        }
    }

    /// Where a point the fold laid at `p` (on the side that stays) came from.
    pub fn source(&self, p: [f64; 2]) -> [f64; 2] {
        match self.shift {
            None => self.mirror(p),
            Some(d) => [p[0] + d * self.normal[0], p[1] + d * self.normal[1]],
        }
    }

    /// The carry of the object whose points (before this fold) are `pts`: the moving side is
    /// shifted so that its far edge lands where its near edge's mirror is, and its near edge
    /// where its far edge's mirror is (the span it covers across the line, mirrored). Left as
    /// it is when nothing lies on the moving side.
    pub fn carrying(mut self, pts: impl IntoIterator<Item = [f64; 2]>) -> Self {
        let (near, far) = pts
            .into_iter()
            .map(|p| self.side(p))
            .filter(|&s| s > 0.0)
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), s| (a.min(s), b.max(s)));
        if near.is_finite() && far.is_finite() {
            self.shift = Some(near + far);
        }
        self
    }
}

impl FoldSpec {
    /// This fold as a reflection of an object with these bounds and named lines (fold
    /// `index` of its goal, for the error).
    pub fn reflection(
        &self,
        index: usize,
        bounds: [f64; 4],
        named: impl Fn(&str) -> Option<[[f64; 2]; 2]>,
        known: impl Fn() -> String,
    ) -> Result<Reflection, ScoreError> {
        let b = bounds;
        let centre = [0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3])];
        let [a, c] = match (&self.line, self.vertical_at, self.horizontal_at) {
            (Some(name), None, None) => {
                named(name).ok_or_else(|| ScoreError::UnknownLine { index, name: name.clone(), known: known() })?
            }
            (None, Some(u), None) => {
                let x = b[0] + u * (b[2] - b[0]);
                [[x, b[1]], [x, b[3]]]
            }
            (None, None, Some(v)) => {
                let y = b[1] + v * (b[3] - b[1]);
                [[b[0], y], [b[2], y]]
            }
            _ => return Err(ScoreError::LineSpec { index }),
        };
        let d = [c[0] - a[0], c[1] - a[1]];
        let len = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-12);
        let mut n = [-d[1] / len, d[0] / len];
        let flip = match self.moving {
            Moving::Right => n[0] < 0.0,
            Moving::Left => n[0] > 0.0,
            Moving::Top => n[1] > 0.0,
            Moving::Bottom => n[1] < 0.0,
            Moving::Outside => n[0] * (centre[0] - a[0]) + n[1] * (centre[1] - a[1]) > 0.0,
        };
        if flip {
            n = [-n[0], -n[1]];
        }
        Ok(Reflection { origin: a, normal: n, shift: None })
    }
}

/// The flat template folded along the goal's lines, object coordinates.
pub fn ideal_fold(goal: &Goal, t: &PlacedTemplate<'_>) -> Result<Vec<[f64; 2]>, ScoreError> {
    let mut pts = t.rest.to_vec();
    for (index, f) in goal.ideal.iter().enumerate() {
        let r = f.reflection(
            index,
            t.bounds,
            |name| t.lines.get(name).copied(),
            || t.lines.keys().cloned().collect::<Vec<_>>().join(", "),
        )?;
        let r = if f.carry { r.carrying(pts.iter().copied()) } else { r };
        for p in &mut pts {
            *p = r.apply(*p);
        }
    }
    Ok(pts)
}

fn xy(v: &[[f64; 3]]) -> Vec<[f64; 2]> {
    v.iter().map(|p| [p[0], p[1]]).collect()
}

/// Score the end state against the goal; `start` is the cloth once laid out and settled.
pub fn score(goal: &Goal, t: &PlacedTemplate<'_>, start: &[[f64; 3]], end: &[[f64; 3]]) -> Result<Score, ScoreError> {
    goal.validate()?;
    for v in [start, end] {
        if v.len() != t.rest.len() {
            return Err(ScoreError::VertexCount { got: v.len(), expected: t.rest.len() });
        }
    }
    let ideal_obj = ideal_fold(goal, t)?;
    let ideal: Vec<[f64; 2]> = ideal_obj.iter().map(|&p| object_to_world(p, t.centre, t.yaw)).collect();
    // One raster over everything, 5 mm cells.
    let all = start.iter().chain(end).map(|p| [p[0], p[1]]).chain(ideal.iter().copied());
    let mut bb = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for p in all {
        bb = [bb[0].min(p[0]), bb[1].min(p[1]), bb[2].max(p[0]), bb[3].max(p[1])];
    }
    let margin = 0.05;
    let bounds = [bb[0] - margin, bb[1] - margin, bb[2] + margin, bb[3] + margin];
    let view = |pts: &[[f64; 2]]| {
        let mut v = TopView::new(bounds, 0.005);
        v.add_triangles(pts, t.triangles);
        v
    };
    let (v_start, v_end, v_ideal) = (view(&xy(start)), view(&xy(end)), view(&ideal));
    let mut m = BTreeMap::new();
    let coverage = v_end.footprint_area() / v_start.footprint_area().max(1e-9);
    m.insert("coverage".to_owned(), coverage);
    m.insert("iou".to_owned(), v_end.iou(&v_ideal, 0.02));
    if goal.success.iou_aligned_min.is_some() {
        m.insert("iou_aligned".to_owned(), aligned_iou(&ideal, &xy(end), t.triangles, bounds));
    }
    let pd = end.iter().zip(&ideal).map(|(p, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt()).sum::<f64>()
        / end.len().max(1) as f64;
    m.insert("particle_distance".to_owned(), pd);
    let layers = v_end.covered_layers();
    m.insert("layers_median".to_owned(), layers.get(layers.len() / 2).copied().map(f64::from).unwrap_or(0.0));
    m.insert("layers_max".to_owned(), layers.last().copied().map(f64::from).unwrap_or(0.0));
    let area = |v: &[[f64; 3]]| crate::world::mesh::ClothMesh::area_3d_of(t.triangles, v);
    m.insert("area_change".to_owned(), (area(end) / area(start).max(1e-12) - 1.0).abs());
    m.insert("height_max".to_owned(), end.iter().map(|p| p[2] - t.table_z).fold(0.0, f64::max));
    let lifted = end.iter().filter(|p| p[2] > t.table_z + 0.03).count() as f64 / end.len().max(1) as f64;
    m.insert("lifted".to_owned(), lifted);
    let centroid = |v: &[[f64; 3]]| {
        let n = v.len().max(1) as f64;
        [v.iter().map(|p| p[0]).sum::<f64>() / n, v.iter().map(|p| p[1]).sum::<f64>() / n]
    };
    let (c0, c1) = (centroid(start), centroid(end));
    m.insert("moved".to_owned(), ((c1[0] - c0[0]).powi(2) + (c1[1] - c0[1]).powi(2)).sqrt());
    if let Some((top, fp)) = t.box_top {
        let on_box = end
            .iter()
            .filter(|p| p[2] > top - 0.005 && p[0] >= fp[0] && p[0] <= fp[2] && p[1] >= fp[1] && p[1] <= fp[3])
            .count();
        m.insert("off_box".to_owned(), 1.0 - on_box as f64 / end.len().max(1) as f64);
    }
    let bounds = goal.success.bounds();
    let checks: Vec<Check> = bounds
        .iter()
        .map(|b| {
            let value = m.get(b.measure).copied().unwrap_or(f64::NAN);
            let passed = if b.is_max { value <= b.limit } else { value >= b.limit };
            Check { threshold: b.threshold.to_owned(), limit: b.limit, value: round4(value), passed }
        })
        .collect();
    let failure = bounds.iter().zip(&checks).find(|(_, c)| !c.passed).map(|(b, c)| {
        format!(
            "{} {:.3} {} {:.3}",
            b.measure,
            c.value,
            if b.is_max { "above the maximum" } else { "below the minimum" },
            c.limit
        )
    });
    Ok(Score {
        success: failure.is_none(),
        measures: m.into_iter().map(|(k, v)| (k, round4(v))).collect(),
        checks,
        failure,
    })
}

/// IoU of the end state's top view with the ideal moved onto it: centroids matched, the best
/// turn about the centroid within +-45 degrees (5 degree steps), the result allowed 2 cm off.
fn aligned_iou(ideal: &[[f64; 2]], end: &[[f64; 2]], triangles: &[[u32; 3]], bounds: [f64; 4]) -> f64 {
    let centroid = |v: &[[f64; 2]]| {
        let n = v.len().max(1) as f64;
        [v.iter().map(|p| p[0]).sum::<f64>() / n, v.iter().map(|p| p[1]).sum::<f64>() / n]
    };
    let (ci, ce) = (centroid(ideal), centroid(end));
    // A raster wide enough for the ideal wherever it lands.
    let r = ideal.iter().map(|p| (p[0] - ci[0]).hypot(p[1] - ci[1])).fold(0.0, f64::max) + 0.05;
    let b = [bounds[0].min(ce[0] - r), bounds[1].min(ce[1] - r), bounds[2].max(ce[0] + r), bounds[3].max(ce[1] + r)];
    let mut v_end = TopView::new(b, 0.005);
    v_end.add_triangles(end, triangles);
    (-9..=9)
        .map(|k| {
            let a = f64::from(k) * 5f64.to_radians();
            let (c, s) = (a.cos(), a.sin());
            let moved: Vec<[f64; 2]> = ideal
                .iter()
                .map(|p| {
                    let d = [p[0] - ci[0], p[1] - ci[1]];
                    [ce[0] + c * d[0] - s * d[1], ce[1] + s * d[0] + c * d[1]]
                })
                .collect();
            let mut v = TopView::new(b, 0.005);
            v.add_triangles(&moved, triangles);
            v_end.iou(&v, 0.02)
        })
        .fold(0.0, f64::max)
}

fn round4(v: f64) -> f64 {
    (v * 1e4).round() / 1e4
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// A 0.4 x 0.3 sheet on a 2 cm grid, object coordinates centred on the origin.
    fn sheet() -> (Vec<[f64; 2]>, Vec<[u32; 3]>) {
        let (nx, ny) = (21, 16);
        let pts: Vec<[f64; 2]> =
            (0..ny).flat_map(|j| (0..nx).map(move |i| [-0.2 + 0.02 * i as f64, -0.15 + 0.02 * j as f64])).collect();
        let mut tris = Vec::new();
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                let a = (j * nx + i) as u32;
                tris.push([a, a + 1, a + nx as u32 + 1]);
                tris.push([a, a + nx as u32 + 1, a + nx as u32]);
            }
        }
        (pts, tris)
    }

    fn quarter_goal() -> Goal {
        serde_yaml::from_str(
            "ideal: [{line: vertical_centre, moving: right}, {line: horizontal_centre, moving: top}]\n\
             success: {coverage_max: 0.35, iou_min: 0.6, layers_median_min: 3}\n",
        )
        .unwrap()
    }

    fn lines() -> BTreeMap<String, [[f64; 2]; 2]> {
        BTreeMap::from([
            ("vertical_centre".to_owned(), [[0.0, -0.15], [0.0, 0.15]]),
            ("horizontal_centre".to_owned(), [[-0.2, 0.0], [0.2, 0.0]]),
        ])
    }

    fn placed<'a>(
        rest: &'a [[f64; 2]],
        tris: &'a [[u32; 3]],
        lines: &'a BTreeMap<String, [[f64; 2]; 2]>,
    ) -> PlacedTemplate<'a> {
        PlacedTemplate {
            rest,
            triangles: tris,
            lines,
            bounds: [-0.2, -0.15, 0.2, 0.15],
            centre: [0.4, 0.0],
            yaw: 0.0,
            table_z: 0.0,
            box_top: None,
        }
    }

    fn world(pts: &[[f64; 2]], z: f64) -> Vec<[f64; 3]> {
        pts.iter()
            .map(|&p| {
                let w = object_to_world(p, [0.4, 0.0], 0.0);
                [w[0], w[1], z]
            })
            .collect()
    }

    #[test]
    fn the_ideal_quarter_fold_succeeds_and_the_flat_sheet_fails() {
        let (rest, tris) = sheet();
        let lines = lines();
        let t = placed(&rest, &tris, &lines);
        let goal = quarter_goal();
        let start = world(&rest, 0.001);
        let folded = ideal_fold(&goal, &t).unwrap();
        assert!(folded.iter().all(|p| p[0] <= 1e-9 && p[1] >= -1e-9), "everything ends in the bottom-left quarter");
        let end = world(&folded, 0.004);
        let s = score(&goal, &t, &start, &end).unwrap();
        assert!(s.success, "{s:?}");
        assert!((s.measures["coverage"] - 0.25).abs() < 0.03, "{s:?}");
        assert!(s.measures["iou"] > 0.95 && s.measures["particle_distance"] < 1e-6);
        assert_eq!(s.measures["layers_median"], 4.0);
        let flat = score(&goal, &t, &start, &start).unwrap();
        assert!(!flat.success);
        assert_eq!(flat.failure.as_deref(), Some("coverage 1.000 above the maximum 0.350"));
    }

    #[test]
    fn a_half_fold_is_not_a_quarter_fold() {
        let (rest, tris) = sheet();
        let lines = lines();
        let t = placed(&rest, &tris, &lines);
        let half = Goal { ideal: quarter_goal().ideal[..1].to_vec(), ..Default::default() };
        let end = world(&ideal_fold(&half, &t).unwrap(), 0.003);
        let s = score(&quarter_goal(), &t, &world(&rest, 0.001), &end).unwrap();
        assert!(!s.success);
        assert!((s.measures["coverage"] - 0.5).abs() < 0.05);
        assert_eq!(s.measures["layers_median"], 2.0);
    }

    #[test]
    fn a_carry_lays_the_moving_side_across_the_right_way_up() {
        // Two strips of the grid (every 2 cm from -0.2): x in [-0.2, -0.06] and [0.06, 0.2].
        // The right one carried onto the left one lands on it point for point (shifted by
        // 0.06 + 0.2), where a fold would mirror it.
        let (rest, tris) = sheet();
        let lines = lines();
        let t = placed(&rest, &tris, &lines);
        let strips: Vec<[f64; 2]> = rest.iter().copied().filter(|p| p[0].abs() >= 0.05).collect();
        let goal: Goal =
            serde_yaml::from_str("ideal: [{line: vertical_centre, moving: right, carry: true}]\nsuccess: {}\n")
                .unwrap();
        let r = goal.ideal[0].reflection(0, t.bounds, |n| lines.get(n).copied(), String::new).unwrap();
        let carry = r.carrying(strips.iter().copied());
        assert!((carry.shift.unwrap() - 0.26).abs() < 1e-9, "{carry:?}");
        let close = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9;
        assert!(close(carry.apply([0.06, 0.1]), [-0.2, 0.1]));
        assert!(close(carry.apply([0.2, 0.1]), [-0.06, 0.1]));
        assert!(close(r.apply([0.06, 0.1]), [-0.06, 0.1]), "a fold mirrors");
        // Where a point of the staying side came from.
        assert!(close(carry.source([-0.2, 0.1]), [0.06, 0.1]));
        assert_eq!(carry.apply([-0.1, 0.0]), [-0.1, 0.0], "the staying side stays");
        // On the whole sheet the right half (x from 0.02 to 0.2) shifts by 0.22, unturned.
        let folded = ideal_fold(&goal, &t).unwrap();
        for (p, q) in rest.iter().zip(&folded) {
            let want = if p[0] > 0.0 { [p[0] - 0.22, p[1]] } else { *p };
            assert!(close(*q, want), "{p:?} went to {q:?}");
        }
    }

    #[test]
    fn bad_goals_are_refused_with_the_fold_named() {
        let (rest, tris) = sheet();
        let lines = lines();
        let t = placed(&rest, &tris, &lines);
        let g: Goal = serde_yaml::from_str("ideal: [{line: waist, moving: top}]\nsuccess: {}\n").unwrap();
        let e = ideal_fold(&g, &t).unwrap_err();
        assert!(e.to_string().contains("no line `waist`"), "{e}");
        let g: Goal = serde_yaml::from_str("ideal: [{moving: top}]\nsuccess: {}\n").unwrap();
        assert_eq!(g.validate(), Err(ScoreError::LineSpec { index: 0 }));
        assert!(serde_yaml::from_str::<Goal>("success: {coverage: 1}\n").is_err(), "unknown threshold key");
        let short = world(&rest[..10], 0.0);
        assert!(matches!(score(&quarter_goal(), &t, &short, &short), Err(ScoreError::VertexCount { .. })));
    }

    #[test]
    fn a_sheet_laid_down_elsewhere_in_shape_is_aligned_and_a_bunched_one_is_not() {
        let (rest, tris) = sheet();
        let lines = lines();
        let t = placed(&rest, &tris, &lines);
        let goal: Goal = serde_yaml::from_str("success: {moved_min: 0.08, iou_aligned_min: 0.8}\n").unwrap();
        let start = world(&rest, 0.001);
        // Carried 15 cm and turned by 20 degrees: in shape, moved.
        let (c, s) = (20f64.to_radians().cos(), 20f64.to_radians().sin());
        let moved: Vec<[f64; 3]> = start
            .iter()
            .map(|p| {
                let d = [p[0] - 0.4, p[1]];
                [0.4 + c * d[0] - s * d[1] + 0.15, s * d[0] + c * d[1], p[2]]
            })
            .collect();
        let sc = score(&goal, &t, &start, &moved).unwrap();
        assert!(sc.success, "{sc:?}");
        assert!(sc.measures["iou_aligned"] > 0.9 && sc.measures["iou"] < 0.5, "{sc:?}");
        // Carried as far but bunched to half its width: not in shape.
        let bunched: Vec<[f64; 3]> = start.iter().map(|p| [0.4 + 0.5 * (p[0] - 0.4) + 0.15, p[1], p[2]]).collect();
        let sc = score(&goal, &t, &start, &bunched).unwrap();
        assert!(!sc.success && sc.measures["iou_aligned"] < 0.6, "{sc:?}");
        // Untouched: in shape, not moved.
        let sc = score(&goal, &t, &start, &start).unwrap();
        assert_eq!(sc.failure.as_deref(), Some("moved 0.000 below the minimum 0.080"));
    }

    #[test]
    fn stretching_and_hanging_are_measured() {
        let (rest, tris) = sheet();
        let lines = lines();
        let t = placed(&rest, &tris, &lines);
        let start = world(&rest, 0.001);
        let stretched: Vec<[f64; 3]> = start.iter().map(|p| [0.4 + (p[0] - 0.4) * 1.2, p[1], p[2]]).collect();
        let g: Goal = serde_yaml::from_str("success: {area_change_max: 0.05}\n").unwrap();
        assert!(!score(&g, &t, &start, &stretched).unwrap().success);
        let hung: Vec<[f64; 3]> = start.iter().map(|p| [p[0], p[1], 0.2]).collect();
        let g: Goal = serde_yaml::from_str("success: {lifted_min: 0.6}\n").unwrap();
        assert!(score(&g, &t, &start, &hung).unwrap().success);
        assert!(!score(&g, &t, &start, &start).unwrap().success);
    }
}
