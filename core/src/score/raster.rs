//! Top views of a cloth: its triangles projected on the table plane and rasterised on a fixed
//! grid, counting at each cell how many layers of cloth cover it. The footprint is the cells
//! with at least one layer; IoU compares two footprints, allowing a small shift.

/// A layer-count raster of the table plane.
#[derive(Debug, Clone, PartialEq)]
pub struct TopView {
    /// World x, y of the centre of cell (0, 0).
    pub origin: [f64; 2],
    pub cell: f64,
    pub width: usize,
    pub height: usize,
    /// Layers per cell, row-major (row = y).
    pub layers: Vec<u16>,
}

impl TopView {
    /// An empty raster covering `[min_x, min_y, max_x, max_y]` with square cells of `cell` m.
    pub fn new(bounds: [f64; 4], cell: f64) -> Self {
        let width = (((bounds[2] - bounds[0]) / cell).ceil().max(1.0) as usize).min(4000);
        let height = (((bounds[3] - bounds[1]) / cell).ceil().max(1.0) as usize).min(4000);
        Self {
            origin: [bounds[0] + cell / 2.0, bounds[1] + cell / 2.0],
            cell,
            width,
            height,
            layers: vec![0; width * height],
        }
    }

    /// Add one layer of every triangle (vertex x, y).
    pub fn add_triangles(&mut self, points: &[[f64; 2]], triangles: &[[u32; 3]]) {
        for t in triangles {
            let Some([a, b, c]) = t
                .iter()
                .map(|&i| points.get(i as usize).copied())
                .collect::<Option<Vec<_>>>()
                .and_then(|v| <[[f64; 2]; 3]>::try_from(v).ok())
            else {
                continue;
            };
            self.add_triangle(a, b, c);
        }
    }

    fn add_triangle(&mut self, a: [f64; 2], b: [f64; 2], c: [f64; 2]) {
        let det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]);
        if det.abs() < 1e-14 {
            return;
        }
        let to_cell = |x: f64, o: f64| ((x - o) / self.cell).round();
        let (x0, x1) = (a[0].min(b[0]).min(c[0]), a[0].max(b[0]).max(c[0]));
        let (y0, y1) = (a[1].min(b[1]).min(c[1]), a[1].max(b[1]).max(c[1]));
        let (i0, i1) = (to_cell(x0, self.origin[0]).max(0.0) as usize, to_cell(x1, self.origin[0]).max(0.0) as usize);
        let (j0, j1) = (to_cell(y0, self.origin[1]).max(0.0) as usize, to_cell(y1, self.origin[1]).max(0.0) as usize);
        for j in j0..=j1.min(self.height.saturating_sub(1)) {
            for i in i0..=i1.min(self.width.saturating_sub(1)) {
                let p = [self.origin[0] + i as f64 * self.cell, self.origin[1] + j as f64 * self.cell];
                let l1 = ((b[0] - p[0]) * (c[1] - p[1]) - (c[0] - p[0]) * (b[1] - p[1])) / det;
                let l2 = ((c[0] - p[0]) * (a[1] - p[1]) - (a[0] - p[0]) * (c[1] - p[1])) / det;
                let l3 = 1.0 - l1 - l2;
                if l1 >= 0.0 && l2 >= 0.0 && l3 >= 0.0 {
                    let cell = &mut self.layers[j * self.width + i];
                    *cell = cell.saturating_add(1);
                }
            }
        }
    }

    /// Area covered by at least one layer (m^2).
    pub fn footprint_area(&self) -> f64 {
        self.layers.iter().filter(|&&l| l > 0).count() as f64 * self.cell * self.cell
    }

    /// Layer counts of the covered cells, sorted.
    pub fn covered_layers(&self) -> Vec<u16> {
        let mut v: Vec<u16> = self.layers.iter().copied().filter(|&l| l > 0).collect();
        v.sort_unstable();
        v
    }

    /// Intersection over union of the footprints, the best over shifts of `self` by up to
    /// `max_shift` metres in x and y (same grid required).
    pub fn iou(&self, other: &TopView, max_shift: f64) -> f64 {
        if self.width != other.width || self.height != other.height {
            return 0.0;
        }
        let k = (max_shift / self.cell).round() as i64;
        let (w, h) = (self.width as i64, self.height as i64);
        let mut best: f64 = 0.0;
        let step = (k / 4).max(1);
        for dy in (-k..=k).step_by(step as usize) {
            for dx in (-k..=k).step_by(step as usize) {
                let (mut inter, mut union) = (0usize, 0usize);
                for j in 0..h {
                    for i in 0..w {
                        let a = other.layers[(j * w + i) as usize] > 0;
                        let (si, sj) = (i - dx, j - dy);
                        let b = si >= 0 && sj >= 0 && si < w && sj < h && self.layers[(sj * w + si) as usize] > 0;
                        inter += usize::from(a && b);
                        union += usize::from(a || b);
                    }
                }
                if union > 0 {
                    best = best.max(inter as f64 / union as f64);
                }
            }
        }
        best
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn square(x0: f64, y0: f64, s: f64) -> (Vec<[f64; 2]>, Vec<[u32; 3]>) {
        (vec![[x0, y0], [x0 + s, y0], [x0 + s, y0 + s], [x0, y0 + s]], vec![[0, 1, 2], [0, 2, 3]])
    }

    #[test]
    fn a_square_covers_its_area_with_one_layer() {
        let mut v = TopView::new([0.0, 0.0, 1.0, 1.0], 0.005);
        let (p, t) = square(0.2, 0.2, 0.4);
        v.add_triangles(&p, &t);
        assert!((v.footprint_area() - 0.16).abs() < 0.01, "{}", v.footprint_area());
        let layers = v.covered_layers();
        assert_eq!(layers[layers.len() / 2], 1);
        // Two stacked copies: two layers, same footprint.
        v.add_triangles(&p, &t);
        assert_eq!(v.covered_layers()[layers.len() / 2], 2);
    }

    #[test]
    fn iou_of_shifted_squares() {
        let mut a = TopView::new([0.0, 0.0, 1.0, 1.0], 0.005);
        let mut b = a.clone();
        let (p, t) = square(0.2, 0.2, 0.4);
        a.add_triangles(&p, &t);
        let (q, u) = square(0.3, 0.2, 0.4);
        b.add_triangles(&q, &u);
        let exact = a.iou(&b, 0.0);
        assert!((exact - 0.3 / 0.5).abs() < 0.03, "{exact}");
        // A 10 cm shift is found within a 10 cm search.
        assert!(a.iou(&b, 0.1) > 0.97);
    }
}
