//! Ground truth from the simulated cell. Each annotated interaction point of the category's
//! template (sleeve ends, shoulders, hem, waist, leg ends, corners, straps, brim, centre: what
//! the strategies' prompts name) is carried onto the cloth mesh as a point of one rest
//! triangle, its three vertex ids and barycentric weights, so it follows the cloth through
//! every fold the arms make. The points keep the templates' side convention (`pick` on the
//! object's right, `place` on its left).
//!
//! For a frame, a point counts only where the camera really sees it:
//! - no cloth lies between it and the camera: a ray from the camera to the point through the
//!   cloth's triangles as they are in that frame. A sleeve folded under the body lies one cloth
//!   thickness (2 to 4 mm) below the top layer, less than the D435's depth noise at 0.9 m, so
//!   the depth image alone cannot tell it;
//! - the rendered depth there is not nearer than the point by more than
//!   [`DEPTH_TOLERANCE_M`]: nothing else (an arm, a distractor) stands in front of it;
//! - it lies inside the image.
//!
//! Visible points are splatted the way the AGDDO15 annotations are (and `agdo synth` makes
//! them): a Gaussian of [`crate::synth::SIGMA_FRACTION`] times the object's larger extent in
//! the image, per-pixel maximum, peak 1.

use super::scene::WorldScene;
use crate::frame::DepthImage;
use crate::heatmap::Heatmap;
use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A point farther from the mesh than this many grid spacings has no cloth to follow.
pub const MAX_POINT_OFFSET_SPACINGS: f64 = 2.0;
/// A rendered depth nearer than the point by more than this means something stands in front.
pub const DEPTH_TOLERANCE_M: f64 = 0.02;

/// Why a scene's points could not be labelled or observed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LabelError {
    #[error(
        "{category}: the `{affordance}` point at ({x:.3}, {y:.3}) m (object coordinates) lies {distance:.3} m from \
         the cloth mesh, more than {max:.3} m: its part has no vertices"
    )]
    NoVertices { category: String, affordance: String, x: f64, y: f64, distance: f64, max: f64 },
    #[error("{category}: the scene's cloth mesh has no triangles")]
    NoTriangles { category: String },
    #[error("{category}: the frame's cloth has {got} vertices, the scene's mesh {expected}")]
    VertexCount { category: String, got: usize, expected: usize },
    #[error("{category}: the depth image is {width}x{height}, the camera's intrinsics {iw}x{ih}")]
    DepthSize { category: String, width: u32, height: u32, iw: u32, ih: u32 },
}

/// What a labelled point follows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "on", rename_all = "snake_case")]
pub enum Anchor {
    /// The cloth: the rest triangle it lies on (or nearest to) and its barycentric weights.
    Cloth { vertices: [u32; 3], weights: [f64; 3] },
    /// A rigid fixture (the tissue box's top), at this world point.
    Fixture { world: [f64; 3] },
}

/// An interaction point of the template carried on the cloth mesh (or the fixture it marks).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointLabel {
    pub affordance: String,
    /// Where the template annotates it, object coordinates (rest shape).
    pub rest: [f64; 2],
    pub anchor: Anchor,
}

impl PointLabel {
    /// Where the point is with the cloth's vertices at `positions`.
    pub fn position(&self, positions: &[[f64; 3]]) -> [f64; 3] {
        match &self.anchor {
            Anchor::Fixture { world } => *world,
            Anchor::Cloth { vertices, weights } => {
                let mut p = [0.0; 3];
                for (v, w) in vertices.iter().zip(weights) {
                    let q = positions[*v as usize];
                    for k in 0..3 {
                        p[k] += w * q[k];
                    }
                }
                p
            }
        }
    }
}

/// Why a point is not seen in a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Hidden {
    /// Cloth lies between it and the camera (a fold covers it).
    UnderCloth,
    /// The depth image shows something nearer (an arm, a distractor).
    BehindSomething,
    /// It projects outside the image.
    OutOfView,
}

/// One point as a frame shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeenPoint {
    pub affordance: String,
    /// World position, metres.
    pub world: [f64; 3],
    /// Pixel (x, y) of the colour image.
    pub pixel: [f64; 2],
    /// `None` when the camera sees it.
    pub hidden: Option<Hidden>,
}

/// Object coordinates of a world table point: the inverse of [`super::cell::object_to_world`].
pub fn world_to_object(p: [f64; 2], centre: [f64; 2], yaw: f64) -> [f64; 2] {
    let (s, c) = yaw.sin_cos();
    let (dx, dy) = (p[0] - centre[0], p[1] - centre[1]);
    let (wx, wy) = (c * dx + s * dy, -s * dx + c * dy);
    [-wy, -wx]
}

/// Barycentric weights of the point of triangle `t` nearest to `p`, and its distance.
fn nearest_on_triangle(p: [f64; 2], t: [[f64; 2]; 3]) -> ([f64; 3], f64) {
    let [a, b, c] = t;
    let det = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1]);
    if det.abs() > 1e-15 {
        let l0 = ((b[1] - c[1]) * (p[0] - c[0]) + (c[0] - b[0]) * (p[1] - c[1])) / det;
        let l1 = ((c[1] - a[1]) * (p[0] - c[0]) + (a[0] - c[0]) * (p[1] - c[1])) / det;
        let l2 = 1.0 - l0 - l1;
        if l0 >= 0.0 && l1 >= 0.0 && l2 >= 0.0 {
            return ([l0, l1, l2], 0.0);
        }
    }
    // Outside: the nearest point of the nearest edge.
    let mut best = ([1.0, 0.0, 0.0], f64::INFINITY);
    for (i, j) in [(0, 1), (1, 2), (2, 0)] {
        let (u, v) = (t[i], t[j]);
        let d = [v[0] - u[0], v[1] - u[1]];
        let len2 = d[0] * d[0] + d[1] * d[1];
        let s = if len2 > 0.0 { (((p[0] - u[0]) * d[0] + (p[1] - u[1]) * d[1]) / len2).clamp(0.0, 1.0) } else { 0.0 };
        let q = [u[0] + s * d[0], u[1] + s * d[1]];
        let dist = (p[0] - q[0]).hypot(p[1] - q[1]);
        if dist < best.1 {
            let mut w = [0.0; 3];
            w[i] = 1.0 - s;
            w[j] = s;
            best = (w, dist);
        }
    }
    best
}

/// Carry every annotated point of the scene's object onto its cloth mesh.
pub fn label_points(scene: &WorldScene) -> Result<Vec<PointLabel>, LabelError> {
    let cloth = &scene.cloth;
    let category = || scene.category.clone();
    if cloth.triangles.is_empty() {
        return Err(LabelError::NoTriangles { category: category() });
    }
    let max = MAX_POINT_OFFSET_SPACINGS * cloth.material.spacing;
    let mut out = Vec::with_capacity(scene.object.points.len());
    for (affordance, world) in &scene.object.points {
        let p = world_to_object(*world, scene.object.centre, scene.object.yaw);
        let mut best: Option<([u32; 3], [f64; 3], f64)> = None;
        for t in &cloth.triangles {
            let corners = t.map(|i| cloth.rest[i as usize]);
            let (w, d) = nearest_on_triangle(p, corners);
            if best.as_ref().is_none_or(|b| d < b.2) {
                best = Some((*t, w, d));
            }
        }
        let Some((vertices, weights, distance)) = best else {
            return Err(LabelError::NoTriangles { category: category() });
        };
        if distance > max {
            // A point on the tissue box's top (where the sheet is put back) marks the box.
            if let Some(b) = scene.tissue_box.filter(|b| on_box(b, *world)) {
                let world = [world[0], world[1], b.centre[2] + b.half_size[2]];
                out.push(PointLabel { affordance: affordance.clone(), rest: p, anchor: Anchor::Fixture { world } });
                continue;
            }
            return Err(LabelError::NoVertices {
                category: category(),
                affordance: affordance.clone(),
                x: p[0],
                y: p[1],
                distance,
                max,
            });
        }
        out.push(PointLabel { affordance: affordance.clone(), rest: p, anchor: Anchor::Cloth { vertices, weights } });
    }
    Ok(out)
}

/// Whether a world table point lies on a box's top.
fn on_box(b: &super::scene::BoxFixture, p: [f64; 2]) -> bool {
    let (s, c) = b.yaw.sin_cos();
    let (dx, dy) = (p[0] - b.centre[0], p[1] - b.centre[1]);
    (c * dx + s * dy).abs() <= b.half_size[0] && (-s * dx + c * dy).abs() <= b.half_size[1]
}

/// The camera of a scene: its pose in the world and its intrinsics.
fn world_from_camera(scene: &WorldScene) -> Isometry3<f64> {
    let [x, y, z, w] = scene.camera_quaternion;
    let [cx, cy, cz] = scene.camera_position;
    Isometry3::from_parts(Translation3::new(cx, cy, cz), UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)))
}

/// Whether the segment from `origin` towards `target` crosses triangle `t` short of `target` by
/// more than `gap` metres (Möller–Trumbore).
fn blocks(origin: &Point3<f64>, target: &Point3<f64>, t: [Point3<f64>; 3], gap: f64) -> bool {
    let dir = target - origin;
    let length = dir.norm();
    if length <= gap {
        return false;
    }
    let d = dir / length;
    let e1 = t[1] - t[0];
    let e2 = t[2] - t[0];
    let h = d.cross(&e2);
    let a = e1.dot(&h);
    if a.abs() < 1e-12 {
        return false;
    }
    let f = 1.0 / a;
    let s = origin - t[0];
    let u = f * s.dot(&h);
    if !(0.0..=1.0).contains(&u) {
        return false;
    }
    let q = s.cross(&e1);
    let v = f * d.dot(&q);
    if v < 0.0 || u + v > 1.0 {
        return false;
    }
    let along = f * e2.dot(&q);
    along > 0.0 && along < length - gap
}

/// Depth of the nearest valid pixel around (x, y) within one pixel: the median of the 3x3 window.
fn depth_near(depth: &DepthImage, x: i64, y: i64) -> Option<f64> {
    let mut vals: Vec<f32> = Vec::with_capacity(9);
    for dy in -1..=1 {
        for dx in -1..=1 {
            let (u, v) = (x + dx, y + dy);
            if u < 0 || v < 0 || u >= i64::from(depth.width) || v >= i64::from(depth.height) {
                continue;
            }
            let z = depth.data[v as usize * depth.width as usize + u as usize];
            if z.is_finite() && z > 0.0 {
                vals.push(z);
            }
        }
    }
    if vals.is_empty() {
        return None;
    }
    vals.sort_by(f32::total_cmp);
    Some(f64::from(vals[vals.len() / 2]))
}

/// Where each labelled point is in a frame whose cloth vertices are `positions` (world,
/// metres), and whether the camera sees it; `depth` is the frame's rendered depth (without it
/// only the cloth can hide a point).
pub fn observe(
    scene: &WorldScene,
    labels: &[PointLabel],
    positions: &[[f64; 3]],
    depth: Option<&DepthImage>,
) -> Result<Vec<SeenPoint>, LabelError> {
    let cloth = &scene.cloth;
    if positions.len() != cloth.rest.len() {
        return Err(LabelError::VertexCount {
            category: scene.category.clone(),
            got: positions.len(),
            expected: cloth.rest.len(),
        });
    }
    let i = scene.intrinsics;
    if let Some(d) = depth
        && (d.width, d.height) != (i.width, i.height)
    {
        return Err(LabelError::DepthSize {
            category: scene.category.clone(),
            width: d.width,
            height: d.height,
            iw: i.width,
            ih: i.height,
        });
    }
    let camera = world_from_camera(scene);
    let eye = Point3::from(camera.translation.vector);
    let tri: Vec<[Point3<f64>; 3]> =
        cloth.triangles.iter().map(|t| t.map(|k| Point3::from(Vector3::from(positions[k as usize])))).collect();
    // A layer lying on the point is one thickness away; half of it is beyond any wrinkle of the
    // point's own layer between neighbouring vertices.
    let gap = 0.5 * cloth.material.thickness;
    let mut out = Vec::with_capacity(labels.len());
    for label in labels {
        let world = label.position(positions);
        let p = Point3::from(Vector3::from(world));
        let in_camera = camera.inverse_transform_point(&p);
        let pixel = i.project([in_camera.x, in_camera.y, in_camera.z]).unwrap_or([f64::NAN, f64::NAN]);
        let in_view = pixel.iter().all(|v| v.is_finite())
            && (0.0..f64::from(i.width)).contains(&pixel[0])
            && (0.0..f64::from(i.height)).contains(&pixel[1]);
        let hidden = if !in_view {
            Some(Hidden::OutOfView)
        } else if tri.iter().any(|t| blocks(&eye, &p, *t, gap)) {
            Some(Hidden::UnderCloth)
        } else if depth
            .and_then(|d| depth_near(d, pixel[0].floor() as i64, pixel[1].floor() as i64))
            .is_some_and(|z| z < in_camera.z - DEPTH_TOLERANCE_M)
        {
            Some(Hidden::BehindSomething)
        } else {
            None
        };
        out.push(SeenPoint { affordance: label.affordance.clone(), world, pixel, hidden });
    }
    Ok(out)
}

/// The ground-truth kernel's width for a frame: [`crate::synth::SIGMA_FRACTION`] of the larger
/// extent of the cloth in the image, pixels.
pub fn sigma_px(scene: &WorldScene, positions: &[[f64; 3]]) -> f64 {
    let camera = world_from_camera(scene);
    let i = scene.intrinsics;
    let mut b = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for v in positions {
        let c = camera.inverse_transform_point(&Point3::from(Vector3::from(*v)));
        if let Some([x, y]) = i.project([c.x, c.y, c.z]) {
            b = [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)];
        }
    }
    let extent = (b[2] - b[0]).max(b[3] - b[1]);
    if extent.is_finite() { crate::synth::SIGMA_FRACTION * extent } else { 0.0 }
}

/// One map per affordance with at least one visible point (per-pixel maximum of unit-peak
/// Gaussians of `sigma` pixels), at the image size of the scene's camera.
pub fn heatmaps(scene: &WorldScene, seen: &[SeenPoint], sigma: f64) -> BTreeMap<String, Heatmap> {
    let (w, h) = (scene.intrinsics.width as usize, scene.intrinsics.height as usize);
    let mut maps: BTreeMap<String, Heatmap> = BTreeMap::new();
    for p in seen.iter().filter(|p| p.hidden.is_none()) {
        maps.entry(p.affordance.clone()).or_insert_with(|| Heatmap::zeros(w, h)).add_gaussian_max(
            p.pixel[0] as f32,
            p.pixel[1] as f32,
            sigma as f32,
            1.0,
        );
    }
    maps
}

/// Cloth laid out for tests: a randomised scene of `category`, and its cloth flat at its rest
/// shape, or with its right half (object x > 0) folded over its left, mirrored about x = 0,
/// one layer up.
#[cfg(test)]
pub(crate) mod laid_out {
    use crate::world::cell::object_to_world;
    use crate::world::{CellLayout, SceneOptions, WorldKeys, WorldScene, scene};

    #[allow(clippy::unwrap_used)]
    pub(crate) fn built(category: &str, seed: u64) -> scene::BuiltScene {
        scene::build(
            category,
            &CellLayout::default(),
            WorldKeys::new("agdo", "sim"),
            SceneOptions { seed, randomise: true, scale: None },
        )
        .unwrap()
    }

    pub(crate) fn cloth(s: &WorldScene, folded: bool) -> Vec<[f64; 3]> {
        let t = s.cloth.material.thickness;
        s.cloth
            .rest
            .iter()
            .map(|p| {
                let (q, z) = if folded && p[0] > 0.0 { ([-p[0], p[1]], 1.5 * t) } else { (*p, 0.5 * t) };
                let w = object_to_world(q, s.object.centre, s.object.yaw);
                [w[0], w[1], s.table_z + z]
            })
            .collect()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::laid_out::built;
    use super::*;
    use crate::vocab::AGDDO15_CATEGORIES;

    /// The cloth lying flat at its rest shape, placed as the scene places it.
    fn flat(s: &WorldScene) -> Vec<[f64; 3]> {
        super::laid_out::cloth(s, false)
    }

    #[test]
    fn object_and_world_coordinates_invert_each_other() {
        for yaw in [-2.0, -0.3, 0.0, 0.7, 3.0] {
            let c = [0.45, -0.05];
            let p = [0.12, -0.31];
            let w = super::super::cell::object_to_world(p, c, yaw);
            let back = world_to_object(w, c, yaw);
            assert!((back[0] - p[0]).abs() < 1e-12 && (back[1] - p[1]).abs() < 1e-12, "{yaw}: {back:?}");
        }
    }

    #[test]
    fn every_category_carries_its_points_onto_the_mesh() {
        for c in AGDDO15_CATEGORIES {
            let b = built(c, 2);
            let labels = label_points(&b.scene).unwrap();
            assert_eq!(labels.len(), b.scene.object.points.len(), "{c}");
            for (l, (a, world)) in labels.iter().zip(&b.scene.object.points) {
                assert_eq!(&l.affordance, a);
                match &l.anchor {
                    Anchor::Cloth { weights, .. } => {
                        assert!((weights.iter().sum::<f64>() - 1.0).abs() < 1e-9, "{c}/{a}: {weights:?}");
                        assert!(weights.iter().all(|w| (-1e-12..=1.0 + 1e-12).contains(w)), "{c}/{a}: {weights:?}");
                    }
                    // Only the tissue's `place`, on its box.
                    Anchor::Fixture { world } => {
                        assert_eq!((c, a.as_str()), ("tissue", "place"));
                        assert!(world[2] > b.scene.table_z + 0.03, "{world:?}");
                    }
                }
                // On the flat rest shape the carried point lies where the template put it.
                let p = l.position(&flat(&b.scene));
                let off = (p[0] - world[0]).hypot(p[1] - world[1]);
                assert!(off <= MAX_POINT_OFFSET_SPACINGS * b.scene.cloth.material.spacing, "{c}/{a}: {off} m off");
            }
        }
    }

    #[test]
    fn a_flat_towel_shows_every_point_and_the_maps_peak_on_them() {
        let b = built("towel", 1);
        let s = &b.scene;
        let labels = label_points(s).unwrap();
        let positions = flat(s);
        let seen = observe(s, &labels, &positions, None).unwrap();
        assert!(seen.iter().all(|p| p.hidden.is_none()), "{seen:?}");
        let sigma = sigma_px(s, &positions);
        assert!(sigma > 5.0 && sigma < 40.0, "{sigma}");
        let maps = heatmaps(s, &seen, sigma);
        for p in &seen {
            let m = &maps[&p.affordance];
            let (x, y) = (p.pixel[0].round() as usize, p.pixel[1].round() as usize);
            assert!(m.get(x, y) > 0.9, "{}: {} at its pixel", p.affordance, m.get(x, y));
        }
        // Only the towel's affordances get a map.
        let names: Vec<&String> = maps.keys().collect();
        let mut expected: Vec<String> = s.object.points.iter().map(|(a, _)| a.clone()).collect();
        expected.sort();
        expected.dedup();
        assert_eq!(names, expected.iter().collect::<Vec<_>>());
    }

    #[test]
    fn a_half_folded_over_the_other_hides_the_points_beneath_and_carries_the_folded_ones() {
        let b = built("towel", 1);
        let s = &b.scene;
        let labels = label_points(s).unwrap();
        // The right half (object x > 0) folded over the left, mirrored about x = 0, one layer up.
        let positions = super::laid_out::cloth(s, true);
        let seen = observe(s, &labels, &positions, None).unwrap();
        for (p, l) in seen.iter().zip(&labels) {
            // Points well inside the left half lie under the folded right half; points of the
            // right half are on top, now over the left.
            if l.rest[0] < -0.03 {
                assert_eq!(p.hidden, Some(Hidden::UnderCloth), "{}: {:?}", p.affordance, l.rest);
            }
            if l.rest[0] > 0.03 {
                assert_eq!(p.hidden, None, "{}: {:?}", p.affordance, l.rest);
                let mirrored =
                    super::super::cell::object_to_world([-l.rest[0], l.rest[1]], s.object.centre, s.object.yaw);
                assert!((p.world[0] - mirrored[0]).hypot(p.world[1] - mirrored[1]) < 0.03, "{p:?}");
            }
        }
        assert!(seen.iter().any(|p| p.hidden == Some(Hidden::UnderCloth)));
    }

    #[test]
    fn something_nearer_in_the_depth_image_hides_a_point_and_bad_frames_are_refused() {
        let b = built("towel", 1);
        let s = &b.scene;
        let labels = label_points(s).unwrap();
        let positions = flat(s);
        let i = s.intrinsics;
        let camera_height = s.camera_position[2] - s.table_z;
        // The table and cloth as seen, and a box 10 cm tall over the first point.
        let first = observe(s, &labels, &positions, None).unwrap()[0].pixel;
        let data = (0..i.width * i.height)
            .map(|k| {
                let (x, y) = (f64::from(k % i.width), f64::from(k / i.width));
                let near = (x - first[0]).abs() < 6.0 && (y - first[1]).abs() < 6.0;
                (camera_height - if near { 0.1 } else { 0.0 }) as f32
            })
            .collect();
        let depth = DepthImage::new(i.width, i.height, data).unwrap();
        let seen = observe(s, &labels, &positions, Some(&depth)).unwrap();
        assert_eq!(seen[0].hidden, Some(Hidden::BehindSomething));
        let apart = |p: &SeenPoint| (p.pixel[0] - first[0]).abs().max((p.pixel[1] - first[1]).abs()) > 8.0;
        assert!(seen.iter().filter(|p| apart(p)).all(|p| p.hidden.is_none()), "{seen:?}");
        let err = observe(s, &labels, &positions[1..], None).unwrap_err();
        assert!(err.to_string().contains("towel") && err.to_string().contains("vertices"), "{err}");
        let small = DepthImage::new(4, 3, vec![1.0; 12]).unwrap();
        let err = observe(s, &labels, &positions, Some(&small)).unwrap_err();
        assert!(matches!(err, LabelError::DepthSize { .. }), "{err}");
    }

    #[test]
    fn a_point_off_the_cloth_is_named_with_its_category() {
        let mut b = built("short_T-shirt", 1);
        let s = &mut b.scene;
        let far = super::super::cell::object_to_world([2.0, 0.0], s.object.centre, s.object.yaw);
        s.object.points.push(("grasp_sleeve".into(), far));
        let err = label_points(s).unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("short_T-shirt") && text.contains("grasp_sleeve") && text.contains("no vertices"),
            "{text}"
        );
    }
}
