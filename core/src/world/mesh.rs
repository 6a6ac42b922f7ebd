//! Cloth meshes from part templates: the flat object of a category
//! ([`crate::synth::templates`]) triangulated on a square grid of a given spacing, cells whose
//! centre lies on the object kept as two triangles each, and boundary vertices that fall off
//! the object pulled onto its outline, so the mesh covers the template's area closely. The
//! rest shape is flat at real size, in object coordinates (metres, x right, y down as the
//! camera sees it at yaw 0). Texture coordinates map the object's bounds onto `[0, 1]^2`.

use crate::synth::templates::ObjectTemplate;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// Most vertices a cloth may have: the world steps every vertex as a body.
pub const MAX_VERTICES: usize = 1500;

/// Why a template could not be meshed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MeshError {
    #[error("grid spacing {0} m must lie in [0.005, 0.1]")]
    Spacing(f64),
    #[error("template of `{category}` covers no grid cell at spacing {spacing} m")]
    Empty { category: String, spacing: f64 },
    #[error("template of `{category}` needs {vertices} vertices at spacing {spacing} m (at most {max})")]
    TooFine { category: String, spacing: f64, vertices: usize, max: usize },
}

/// A triangulated flat cloth in object coordinates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClothMesh {
    pub vertices: Vec<[f64; 2]>,
    pub triangles: Vec<[u32; 3]>,
    /// Per vertex, in `[0, 1]^2`: `(x - min_x) / width`, `(y - min_y) / height` of `bounds`.
    pub texcoords: Vec<[f64; 2]>,
    /// Object bounds the texture covers `[min_x, min_y, max_x, max_y]`.
    pub bounds: [f64; 4],
    pub spacing: f64,
}

fn triangle_area(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    0.5 * ((b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]))
}

impl ClothMesh {
    /// Total area of the triangles, square metres.
    pub fn area(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| self.vertices[i as usize]);
                triangle_area(a, b, c).abs()
            })
            .sum()
    }

    /// Area of a deformed copy (3-D vertex positions in the same order), square metres.
    pub fn area_3d(&self, positions: &[[f64; 3]]) -> f64 {
        Self::area_3d_of(&self.triangles, positions)
    }

    /// Surface area of `triangles` over 3-D `positions`, square metres.
    pub fn area_3d_of(triangles: &[[u32; 3]], positions: &[[f64; 3]]) -> f64 {
        triangles
            .iter()
            .filter_map(|t| {
                let [a, b, c] = [t[0], t[1], t[2]].map(|i| positions.get(i as usize).copied());
                let (a, b, c) = (a?, b?, c?);
                let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
                let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
                let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
                Some(0.5 * (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt())
            })
            .sum()
    }
}

/// Triangulate `template` on a grid of `spacing` metres.
pub fn triangulate(template: &ObjectTemplate, spacing: f64) -> Result<ClothMesh, MeshError> {
    if !(0.005..=0.1).contains(&spacing) {
        return Err(MeshError::Spacing(spacing));
    }
    let inside = |p: [f64; 2]| template.part_at(p).is_some();
    let b = template.bounds();
    // Nodes on the bounds, the spacing stretched a little to divide them evenly, so straight
    // edges of the object fall on grid lines.
    let (nx, ny) =
        (((b[2] - b[0]) / spacing).round().max(1.0) as i64, ((b[3] - b[1]) / spacing).round().max(1.0) as i64);
    let (hx, hy) = ((b[2] - b[0]) / nx as f64, (b[3] - b[1]) / ny as f64);
    let node = |i: i64, j: i64| [b[0] + i as f64 * hx, b[1] + j as f64 * hy];
    let cells: Vec<(i64, i64)> = (0..ny)
        .flat_map(|j| (0..nx).map(move |i| (i, j)))
        .filter(|&(i, j)| {
            let c = node(i, j);
            inside([c[0] + 0.5 * hx, c[1] + 0.5 * hy])
        })
        .collect();
    if cells.is_empty() {
        return Err(MeshError::Empty { category: template.category.to_owned(), spacing });
    }
    let mut index: HashMap<(i64, i64), u32> = HashMap::new();
    let mut vertices: Vec<[f64; 2]> = Vec::new();
    // Centres of the kept cells around each node, to pull outside nodes onto the outline.
    let mut around: Vec<Vec<[f64; 2]>> = Vec::new();
    let mut triangles = Vec::with_capacity(cells.len() * 2);
    for &(i, j) in &cells {
        let corner = node(i, j);
        let centre = [corner[0] + 0.5 * hx, corner[1] + 0.5 * hy];
        let mut ids = [0u32; 4];
        for (k, key) in [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)].into_iter().enumerate() {
            let id = *index.entry(key).or_insert_with(|| {
                vertices.push(node(key.0, key.1));
                around.push(Vec::new());
                (vertices.len() - 1) as u32
            });
            around[id as usize].push(centre);
            ids[k] = id;
        }
        // Split along the diagonal that alternates, so the mesh has no preferred direction.
        if (i + j) % 2 == 0 {
            triangles.push([ids[0], ids[1], ids[2]]);
            triangles.push([ids[0], ids[2], ids[3]]);
        } else {
            triangles.push([ids[0], ids[1], ids[3]]);
            triangles.push([ids[1], ids[2], ids[3]]);
        }
    }
    if vertices.len() > MAX_VERTICES {
        return Err(MeshError::TooFine {
            category: template.category.to_owned(),
            spacing,
            vertices: vertices.len(),
            max: MAX_VERTICES,
        });
    }
    let bisect = |mut inn: [f64; 2], mut out: [f64; 2]| {
        for _ in 0..24 {
            let mid = [0.5 * (out[0] + inn[0]), 0.5 * (out[1] + inn[1])];
            if inside(mid) { inn = mid } else { out = mid }
        }
        inn
    };
    for (v, centres) in vertices.iter_mut().zip(&around) {
        let n = centres.len() as f64;
        let centroid = [centres.iter().map(|c| c[0]).sum::<f64>() / n, centres.iter().map(|c| c[1]).sum::<f64>() / n];
        if !inside(*v) {
            // Pull a node off the object onto its outline, towards the centre of its cells.
            if inside(centroid) {
                *v = bisect(centroid, *v);
            }
        } else if centres.len() < 4 {
            // A boundary node on the object: push it out to the outline, at most 0.7 cells.
            let d = [v[0] - centroid[0], v[1] - centroid[1]];
            let len = (d[0] * d[0] + d[1] * d[1]).sqrt();
            if len > 1e-12 {
                let reach = 0.7 * hx.min(hy);
                let far = [v[0] + d[0] / len * reach, v[1] + d[1] / len * reach];
                if !inside(far) {
                    *v = bisect(*v, far);
                }
            }
        }
    }
    // Snapping can flatten a triangle; drop those that lost most of their area.
    let min_area = 0.05 * hx * hy;
    triangles.retain(|t| {
        let [a, b, c] = t.map(|i| vertices[i as usize]);
        triangle_area(a, b, c).abs() > min_area
    });
    let (used, triangles) = compact(vertices.len(), triangles);
    let vertices: Vec<[f64; 2]> = used.iter().map(|&i| vertices[i]).collect();
    let (w, h) = ((b[2] - b[0]).max(1e-9), (b[3] - b[1]).max(1e-9));
    let texcoords = vertices.iter().map(|v| [(v[0] - b[0]) / w, (v[1] - b[1]) / h]).collect();
    Ok(ClothMesh { vertices, triangles, texcoords, bounds: b, spacing })
}

/// Drop vertices no triangle uses; returns the kept old indices and the renumbered triangles.
fn compact(n: usize, triangles: Vec<[u32; 3]>) -> (Vec<usize>, Vec<[u32; 3]>) {
    let mut new_index = vec![u32::MAX; n];
    let mut used = Vec::new();
    let triangles = triangles
        .into_iter()
        .map(|t| {
            t.map(|i| {
                let slot = &mut new_index[i as usize];
                if *slot == u32::MAX {
                    *slot = used.len() as u32;
                    used.push(i as usize);
                }
                *slot
            })
        })
        .collect();
    (used, triangles)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::synth::templates;

    #[test]
    fn towel_mesh_covers_its_rectangle() {
        let t = templates::nominal("towel").unwrap();
        let b = t.bounds();
        let area = (b[2] - b[0]) * (b[3] - b[1]);
        let mesh = triangulate(&t, 0.03).unwrap();
        assert!((mesh.area() - area).abs() / area < 0.02, "mesh {} vs {area}", mesh.area());
        assert!(mesh.vertices.iter().all(|v| v[0] >= b[0] - 1e-9 && v[0] <= b[2] + 1e-9));
        assert!(mesh.texcoords.iter().flatten().all(|c| (0.0..=1.0).contains(c)));
    }

    #[test]
    fn every_category_meshes_close_to_its_area() {
        for c in crate::vocab::AGDDO15_CATEGORIES {
            let t = templates::nominal(c).unwrap();
            let mesh = triangulate(&t, 0.02).unwrap();
            // Area of the template by sampling a fine grid.
            let b = t.bounds();
            let step = 0.002;
            let mut count = 0usize;
            let mut y = b[1] + step / 2.0;
            while y < b[3] {
                let mut x = b[0] + step / 2.0;
                while x < b[2] {
                    count += usize::from(t.part_at([x, y]).is_some());
                    x += step;
                }
                y += step;
            }
            let truth = count as f64 * step * step;
            let rel = (mesh.area() - truth) / truth;
            assert!(rel.abs() < 0.2, "{c}: mesh area {:.4} vs template {truth:.4}", mesh.area());
            assert!(mesh.vertices.len() < MAX_VERTICES, "{c}");
        }
    }

    #[test]
    fn a_bad_spacing_is_refused() {
        let t = templates::nominal("towel").unwrap();
        assert_eq!(triangulate(&t, 0.0), Err(MeshError::Spacing(0.0)));
        assert!(matches!(triangulate(&t, 0.006), Err(MeshError::TooFine { .. })));
    }

    #[test]
    fn deformed_area_of_the_rest_shape_is_the_flat_area() {
        let t = templates::nominal("short_T-shirt").unwrap();
        let mesh = triangulate(&t, 0.03).unwrap();
        let lifted: Vec<[f64; 3]> = mesh.vertices.iter().map(|v| [v[0], v[1], 0.01]).collect();
        assert!((mesh.area_3d(&lifted) - mesh.area()).abs() < 1e-9);
    }
}
