//! Fitting a category's geometry to a segmented object, for the heuristic plugin.
//!
//! The category's nominal part template (sleeves, shoulders, hem, collar, waist, legs,
//! corners, straps, brim, centre; `agdo_core::synth::templates`) is rasterised in its own
//! bounding box. The object's orientation is the in-plane angle (within +-20 degrees of
//! upright, as objects are laid out for organizing) at which the mask, rotated upright and
//! normalised to its bounding box, best overlaps the template (IoU); that IoU and the
//! agreement of the aspect ratios give the fit confidence. The template's interaction points
//! are mapped through the fitted box, and those near the outline (sleeve ends, hem, corners,
//! straps) are snapped to the observed contour, keeping their distance from the edge.

use super::segment::Segmentation;
use agdo_core::score::{FoldSpec, Reflection};
use agdo_core::synth::templates::{self, ObjectTemplate};

/// Side of the occupancy grid the fit is scored on.
const GRID: usize = 48;
/// Side of the finer grid used to find the template's outline near a point.
const FINE: usize = 128;
/// How far a point next to a fold's crease moves in from it, as a fraction of the flat
/// object's larger side.
const CREASE_INSET: f64 = 0.06;
/// How near (a fraction of the flat object's larger side) a point a fold lays down may come
/// to a point of the same affordance that the fold left in place before the two count as
/// one: the pair of corners a second fold takes then collapses into one.
const STACKED: f64 = 0.1;
/// Orientation search range (degrees either side of upright, as objects are laid out for
/// organizing), searched by the degree.
pub const MAX_ANGLE_DEG: i32 = 20;
/// Half side of the window (normalised units) in which a point's part is matched locally.
const LOCAL_WINDOW: f64 = 0.15;
/// Samples per side of that window.
const LOCAL_SAMPLES: usize = 24;
/// Largest local shift tried (normalised units), and the number of steps either side.
const MAX_SHIFT: f64 = 0.06;
const SHIFT_STEPS: i32 = 6;

/// A category's template prepared for fitting: flat, or folded along the lines of the goal
/// model (`agdo_core::score`) as the planner expects the object after its steps.
pub struct CategoryModel {
    pub category: &'static str,
    /// The flat template.
    template: ObjectTemplate,
    /// The folds made on it, as reflections in template coordinates.
    folds: Vec<Reflection>,
    /// Interaction points, where the folds put them.
    points: Vec<(&'static str, [f64; 2])>,
    bounds: [f64; 4],
    grid: Vec<bool>,
    fine: Vec<bool>,
}

/// Whether the template, folded along `folds` in order, covers `p`: a point on the side a
/// fold keeps is covered when it was before the fold, or the point of the moving side the
/// fold laid there (its mirror image, or for a carry the point it was shifted from) was.
pub(super) fn folded_covers(t: &ObjectTemplate, folds: &[Reflection], p: [f64; 2]) -> bool {
    match folds.split_last() {
        None => t.part_at(p).is_some(),
        Some((r, before)) => {
            let src = r.source(p);
            r.side(p) <= 0.0
                && (folded_covers(t, before, p)
                    || ((r.shift.is_none() || r.side(src) > 0.0) && folded_covers(t, before, src)))
        }
    }
}

/// Where a template with flat bounds `flat` may lie once folded: a fold off the middle may
/// lay cloth beyond the flat bounds.
fn fold_region(flat: [f64; 4]) -> [f64; 4] {
    let (w, h) = (flat[2] - flat[0], flat[3] - flat[1]);
    [flat[0] - w / 2.0, flat[1] - h / 2.0, flat[2] + w / 2.0, flat[3] + h / 2.0]
}

/// The folds of a goal model on a template, in order, as reflections in template
/// coordinates; a carry shifts by the span the cloth covers on its moving side as the folds
/// before it left it. `None` when a fold names a line the template does not have.
pub(super) fn reflections(t: &ObjectTemplate, folds: &[FoldSpec]) -> Option<Vec<Reflection>> {
    let flat = t.bounds();
    let mut out = Vec::with_capacity(folds.len());
    for (i, f) in folds.iter().enumerate() {
        let r = f.reflection(i, flat, |name| t.fold_line(name), String::new).ok()?;
        let r = if f.carry {
            r.carrying(covered_points(|p| folded_covers(t, &out, p), fold_region(flat), FINE))
        } else {
            r
        };
        out.push(r);
    }
    Some(out)
}

/// Where the folds `reflections`, in order, put the interaction points `points`. A fold
/// that lays a point on (within `stacked` of) a point of the same affordance that stays, as
/// folding a towel top onto bottom lays its top right corner on its bottom right one, puts
/// the moving point on the crease instead, where it crossed the fold line: the folded cloth
/// has a corner there, the fold edge's, and a step taking two points of that affordance
/// (the right corners, to fold right onto left next) needs two points apart.
fn fold_points(
    points: &[(&'static str, [f64; 2])],
    reflections: &[Reflection],
    stacked: f64,
) -> Vec<(&'static str, [f64; 2])> {
    let mut out = points.to_vec();
    for r in reflections {
        let moved: Vec<bool> = out.iter().map(|(_, p)| r.side(*p) > 0.0).collect();
        let after: Vec<_> = out.iter().map(|&(a, p)| (a, r.apply(p))).collect();
        out = out
            .iter()
            .zip(&after)
            .enumerate()
            .map(|(i, (&(a, p), &(_, q)))| {
                let lands_on_one_that_stays = r.shift.is_none()
                    && moved[i]
                    && after
                        .iter()
                        .zip(&moved)
                        .any(|(&(b, o), m)| b == a && !m && (o[0] - q[0]).hypot(o[1] - q[1]) < stacked);
                if lands_on_one_that_stays {
                    let d = r.side(p);
                    (a, [p[0] - d * r.normal[0], p[1] - d * r.normal[1]])
                } else {
                    (a, q)
                }
            })
            .collect();
    }
    out
}

/// The centres of the cells of an n x n grid over `region` that `covers`.
fn covered_points(covers: impl Fn([f64; 2]) -> bool, region: [f64; 4], n: usize) -> Vec<[f64; 2]> {
    let (dx, dy) = ((region[2] - region[0]) / n as f64, (region[3] - region[1]) / n as f64);
    (0..n * n)
        .map(|k| [region[0] + ((k % n) as f64 + 0.5) * dx, region[1] + ((k / n) as f64 + 0.5) * dy])
        .filter(|&p| covers(p))
        .collect()
}

/// Occupancy of a shape over an n x n grid of bounds `b`, holes filled.
fn occupancy(covers: impl Fn([f64; 2]) -> bool, b: [f64; 4], n: usize) -> Vec<bool> {
    let mut occ = vec![false; n * n];
    for j in 0..n {
        for i in 0..n {
            let p = [
                b[0] + (i as f64 + 0.5) / n as f64 * (b[2] - b[0]),
                b[1] + (j as f64 + 0.5) / n as f64 * (b[3] - b[1]),
            ];
            occ[j * n + i] = covers(p);
        }
    }
    fill_holes(&mut occ, n);
    occ
}

/// Bounds of what a shape covers within `region`, sampled on an n x n grid.
fn covered_bounds(covers: impl Fn([f64; 2]) -> bool, region: [f64; 4], n: usize) -> Option<[f64; 4]> {
    let (dx, dy) = ((region[2] - region[0]) / n as f64, (region[3] - region[1]) / n as f64);
    let mut b: Option<[f64; 4]> = None;
    for j in 0..n {
        for i in 0..n {
            let p = [region[0] + (i as f64 + 0.5) * dx, region[1] + (j as f64 + 0.5) * dy];
            if covers(p) {
                let cell = [p[0] - dx / 2.0, p[1] - dy / 2.0, p[0] + dx / 2.0, p[1] + dy / 2.0];
                b =
                    Some(b.map_or(cell, |b| {
                        [b[0].min(cell[0]), b[1].min(cell[1]), b[2].max(cell[2]), b[3].max(cell[3])]
                    }));
            }
        }
    }
    b
}

/// Mark every empty cell not reachable from the border as occupied.
fn fill_holes(occ: &mut [bool], n: usize) {
    let mut outside = vec![false; n * n];
    let mut stack: Vec<usize> =
        (0..n * n).filter(|&k| (k % n == 0 || k % n == n - 1 || k / n == 0 || k / n == n - 1) && !occ[k]).collect();
    while let Some(k) = stack.pop() {
        if outside[k] || occ[k] {
            continue;
        }
        outside[k] = true;
        let (x, y) = (k % n, k / n);
        if x > 0 {
            stack.push(k - 1);
        }
        if x + 1 < n {
            stack.push(k + 1);
        }
        if y > 0 {
            stack.push(k - n);
        }
        if y + 1 < n {
            stack.push(k + n);
        }
    }
    for (o, out) in occ.iter_mut().zip(outside) {
        *o = !out;
    }
}

impl CategoryModel {
    /// The model of a category, `None` outside AGDDO15.
    pub fn new(category: &str) -> Option<Self> {
        let template = templates::nominal(category)?;
        let bounds = template.bounds();
        let grid = occupancy(|p| template.part_at(p).is_some(), bounds, GRID);
        let fine = occupancy(|p| template.part_at(p).is_some(), bounds, FINE);
        let points = template.points.clone();
        Some(Self { category: template.category, template, folds: Vec::new(), points, bounds, grid, fine })
    }

    /// The model of the object after `folds`, in order, on its flat template (fold lines as
    /// the goal model places them: on the flat bounds, or named by the template). `None` when
    /// a fold names a line the template does not have, or nothing is left.
    pub fn folded(&self, folds: &[FoldSpec]) -> Option<Self> {
        let t = &self.template;
        let flat = t.bounds();
        let (w, h) = (flat[2] - flat[0], flat[3] - flat[1]);
        let region = fold_region(flat);
        let reflections = reflections(t, folds)?;
        let covers = |p| folded_covers(t, &reflections, p);
        let bounds = covered_bounds(covers, region, 2 * FINE)?;
        // A point the folds leave on or next to a crease (a shoulder once the sleeve is in)
        // moves in from it, onto the layers: fingers closing on the crease itself close on
        // the outline's edge.
        let inset = CREASE_INSET * w.max(h);
        let points = fold_points(&t.points, &reflections, STACKED * w.max(h))
            .into_iter()
            .map(|(a, mut q)| {
                // A carry makes no crease.
                for r in reflections.iter().filter(|r| r.shift.is_none()) {
                    let d = r.side(q);
                    if d > -inset {
                        q = [q[0] - (inset + d) * r.normal[0], q[1] - (inset + d) * r.normal[1]];
                    }
                }
                (a, q)
            })
            .collect();
        Some(Self {
            category: self.category,
            template: t.clone(),
            grid: occupancy(covers, bounds, GRID),
            fine: occupancy(covers, bounds, FINE),
            folds: reflections,
            points,
            bounds,
        })
    }

    /// How many folds the model has made.
    pub fn fold_count(&self) -> usize {
        self.folds.len()
    }

    fn aspect(&self) -> f64 {
        (self.bounds[2] - self.bounds[0]) / (self.bounds[3] - self.bounds[1])
    }

    /// Template point in normalised box coordinates.
    fn normalised(&self, p: [f64; 2]) -> [f64; 2] {
        let b = self.bounds;
        [(p[0] - b[0]) / (b[2] - b[0]), (p[1] - b[1]) / (b[3] - b[1])]
    }

    /// Whether the template covers a point of its normalised box (holes filled).
    fn covers(&self, q: [f64; 2]) -> bool {
        let (i, j) = ((q[0] * FINE as f64).floor(), (q[1] * FINE as f64).floor());
        i >= 0.0 && j >= 0.0 && i < FINE as f64 && j < FINE as f64 && self.fine[j as usize * FINE + i as usize]
    }

    /// The affordances the category has points for.
    pub fn affordances(&self) -> Vec<&'static str> {
        let mut out: Vec<&'static str> = Vec::new();
        for (a, _) in &self.points {
            if !out.contains(a) {
                out.push(a);
            }
        }
        out
    }
}

/// The fitted pose of the object and how well the category explains it.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    pub category: &'static str,
    /// In-plane angle (radians) from upright.
    pub angle: f64,
    /// Centroid of the mask (pixels).
    pub centre: [f64; 2],
    /// Bounds of the upright object around the centroid `[x0, y0, x1, y1]` (pixels).
    pub bounds: [f64; 4],
    pub iou: f64,
    /// Observed over template aspect ratio.
    pub aspect_ratio: f64,
    /// In [0, 1]: IoU mapped from [0.5, 0.95] to [0, 1], times exp(-|ln aspect ratio|).
    pub confidence: f32,
}

impl Fit {
    fn to_image(&self, q: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.angle.sin_cos();
        [self.centre[0] + c * q[0] - s * q[1], self.centre[1] + s * q[0] + c * q[1]]
    }

    /// Larger side of the upright box, pixels.
    pub fn size(&self) -> f64 {
        (self.bounds[2] - self.bounds[0]).max(self.bounds[3] - self.bounds[1])
    }
}

fn upright(p: [f64; 2], c: [f64; 2], angle: f64) -> [f64; 2] {
    let (s, co) = angle.sin_cos();
    let (x, y) = (p[0] - c[0], p[1] - c[1]);
    [co * x + s * y, -s * x + co * y]
}

fn bounds_of(points: impl Iterator<Item = [f64; 2]>) -> [f64; 4] {
    points.fold([f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY], |b, q| {
        [b[0].min(q[0]), b[1].min(q[1]), b[2].max(q[0]), b[3].max(q[1])]
    })
}

/// Fit the category's template to the segmented object.
pub fn fit(seg: &Segmentation, model: &CategoryModel) -> Fit {
    let (w, h) = (seg.width, seg.height);
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
    for y in 0..h {
        for x in 0..w {
            if seg.mask[y * w + x] > 0 {
                sx += x as f64;
                sy += y as f64;
                n += 1.0;
            }
        }
    }
    let centre = if n > 0.0 { [sx / n, sy / n] } else { [w as f64 / 2.0, h as f64 / 2.0] };
    let contour: Vec<[f64; 2]> = seg.contours.iter().flatten().map(|p| [f64::from(p[0]), f64::from(p[1])]).collect();
    let in_mask = |p: [f64; 2]| {
        let (x, y) = (p[0].round(), p[1].round());
        x >= 0.0 && y >= 0.0 && (x as usize) < w && (y as usize) < h && seg.mask[y as usize * w + x as usize] > 0
    };
    let mut best: Option<(f64, Fit)> = None;
    for deg in -MAX_ANGLE_DEG..=MAX_ANGLE_DEG {
        let angle = f64::from(deg).to_radians();
        let b = bounds_of(contour.iter().map(|&p| upright(p, centre, angle)));
        let (bw, bh) = ((b[2] - b[0]).max(1.0), (b[3] - b[1]).max(1.0));
        // Sample the mask at the cell centres of the upright box (pixel-accurate for thin objects).
        let (sa, ca) = angle.sin_cos();
        let occ: Vec<bool> = (0..GRID * GRID)
            .map(|k| {
                let q = [
                    b[0] + ((k % GRID) as f64 + 0.5) / GRID as f64 * bw,
                    b[1] + ((k / GRID) as f64 + 0.5) / GRID as f64 * bh,
                ];
                in_mask([centre[0] + ca * q[0] - sa * q[1], centre[1] + sa * q[0] + ca * q[1]])
            })
            .collect();
        let inter = occ.iter().zip(&model.grid).filter(|(a, b)| **a && **b).count() as f64;
        let union = occ.iter().zip(&model.grid).filter(|(a, b)| **a || **b).count().max(1) as f64;
        let iou = inter / union;
        let score = iou - 0.002 * f64::from(deg.abs());
        let aspect_ratio = (bw / bh) / model.aspect();
        let confidence = (((iou - 0.5) / 0.45).clamp(0.0, 1.0) * (-aspect_ratio.ln().abs()).exp()) as f32;
        let candidate = Fit { category: model.category, angle, centre, bounds: b, iou, aspect_ratio, confidence };
        if best.as_ref().is_none_or(|(s, _)| score > *s) {
            best = Some((score, candidate));
        }
    }
    best.map(|(_, f)| f).unwrap_or(Fit {
        category: model.category,
        angle: 0.0,
        centre,
        bounds: [0.0; 4],
        iou: 0.0,
        aspect_ratio: 1.0,
        confidence: 0.0,
    })
}

/// The category's interaction points on the image (pixels), per affordance. Each template
/// point is mapped through the fitted box, then its part is matched locally: the shift (up
/// to [`MAX_SHIFT`]) at which the template's outline around the point agrees best with the
/// observed mask moves the point, so that a sleeve or leg of another length or angle than
/// the nominal one still gets its end annotated. Interior points, where every shift agrees
/// equally, stay where the box puts them.
pub fn landmarks(seg: &Segmentation, fit: &Fit, model: &CategoryModel) -> Vec<(&'static str, [f64; 2])> {
    let b = fit.bounds;
    let (bw, bh) = ((b[2] - b[0]).max(1.0), (b[3] - b[1]).max(1.0));
    let (w, h) = (seg.width, seg.height);
    let observed = |u: [f64; 2]| {
        let p = fit.to_image([b[0] + u[0] * bw, b[1] + u[1] * bh]);
        let (x, y) = (p[0].round(), p[1].round());
        x >= 0.0 && y >= 0.0 && (x as usize) < w && (y as usize) < h && seg.mask[y as usize * w + x as usize] > 0
    };
    let samples: Vec<[f64; 2]> = (0..LOCAL_SAMPLES * LOCAL_SAMPLES)
        .map(|k| {
            let step = 2.0 * LOCAL_WINDOW / LOCAL_SAMPLES as f64;
            [
                -LOCAL_WINDOW + ((k % LOCAL_SAMPLES) as f64 + 0.5) * step,
                -LOCAL_WINDOW + ((k / LOCAL_SAMPLES) as f64 + 0.5) * step,
            ]
        })
        .collect();
    model
        .points
        .iter()
        .map(|&(affordance, p)| {
            let t = model.normalised(p);
            let local: Vec<([f64; 2], bool)> = samples
                .iter()
                .map(|s| ([t[0] + s[0], t[1] + s[1]], model.covers([t[0] + s[0], t[1] + s[1]])))
                .collect();
            let mut best = (i64::MIN, 0.0, [0.0, 0.0]);
            for dj in -SHIFT_STEPS..=SHIFT_STEPS {
                for di in -SHIFT_STEPS..=SHIFT_STEPS {
                    let d = [
                        f64::from(di) * MAX_SHIFT / f64::from(SHIFT_STEPS),
                        f64::from(dj) * MAX_SHIFT / f64::from(SHIFT_STEPS),
                    ];
                    let agree =
                        local.iter().filter(|(q, inside)| observed([q[0] + d[0], q[1] + d[1]]) == *inside).count()
                            as i64;
                    let len = d[0].hypot(d[1]);
                    if agree > best.0 || (agree == best.0 && len < best.1) {
                        best = (agree, len, d);
                    }
                }
            }
            let u = [t[0] + best.2[0], t[1] + best.2[1]];
            (affordance, fit.to_image([b[0] + u[0] * bw, b[1] + u[1] * bh]))
        })
        .collect()
}
