//! Grasp candidates from an affordance heatmap: local maxima above a fraction of the map's
//! maximum, thinned by greedy non-maximum suppression (a minimum pixel distance, the top K),
//! each scored by the mean heat in a disc around it (the heat mass over the disc's area, in
//! [0, 1]) and labelled with its contact region (the 8-connected component of pixels above a
//! second fraction of the maximum). A step that needs two regions first takes the best peak of
//! each region, so that its candidates come from distinct regions. Each peak also carries the
//! principal axis of the heat around it, along which the garment edge runs.

use crate::Heatmap;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// How peaks are found.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PeakParams {
    /// Minimum distance between two candidates, heatmap pixels.
    pub nms_distance: f64,
    /// At most this many candidates.
    pub top_k: usize,
    /// Peaks below this fraction of the heatmap maximum are ignored.
    pub peak_threshold: f32,
    /// Pixels at or above this fraction of the maximum form the contact regions.
    pub region_threshold: f32,
    /// Radius of the disc whose mean heat is a candidate's score, heatmap pixels.
    pub score_radius: usize,
    /// Radius of the window for the principal axis, heatmap pixels.
    pub axis_radius: usize,
}

impl Default for PeakParams {
    fn default() -> Self {
        Self {
            nms_distance: 12.0,
            top_k: 6,
            peak_threshold: 0.3,
            region_threshold: 0.5,
            score_radius: 3,
            axis_radius: 6,
        }
    }
}

/// One candidate in heatmap pixels.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Peak {
    /// Pixel (x, y) of the heatmap.
    pub pixel: [usize; 2],
    /// Heat at the pixel.
    pub value: f32,
    /// Mean heat in the score disc, in [0, 1] for a map in [0, 1].
    pub score: f64,
    /// Contact region label (connected component); peaks outside every region get their own.
    pub region: u32,
    /// Unit vector (x, y) in pixels along which the heat is elongated, when it is (the ratio of
    /// the principal second moments is at least 1.5).
    pub axis: Option<[f64; 2]>,
}

/// Labels of the 8-connected components of pixels at or above `threshold`, in row-major scan
/// order (0 = none), and the number of components.
pub fn region_labels(heatmap: &Heatmap, threshold: f32) -> (Vec<u32>, u32) {
    let (w, h) = (heatmap.width(), heatmap.height());
    let data = heatmap.data();
    let mut labels = vec![0u32; w * h];
    let mut next = 0u32;
    let mut queue = VecDeque::new();
    for start in 0..w * h {
        if labels[start] != 0 || data[start] < threshold {
            continue;
        }
        next += 1;
        labels[start] = next;
        queue.push_back(start);
        while let Some(i) = queue.pop_front() {
            let (x, y) = ((i % w) as isize, (i / w) as isize);
            for dy in -1..=1isize {
                for dx in -1..=1isize {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if labels[j] == 0 && data[j] >= threshold {
                        labels[j] = next;
                        queue.push_back(j);
                    }
                }
            }
        }
    }
    (labels, next)
}

fn is_local_max(heatmap: &Heatmap, x: usize, y: usize) -> bool {
    let v = heatmap.get(x, y);
    for dy in -1..=1isize {
        for dx in -1..=1isize {
            let (nx, ny) = (x as isize + dx, y as isize + dy);
            if (dx, dy) != (0, 0) && nx >= 0 && ny >= 0 && heatmap.get(nx as usize, ny as usize) > v {
                return false;
            }
        }
    }
    true
}

/// Mean heat in the disc of `radius` around (x, y), over the pixels of the disc inside the map.
fn disc_mean(heatmap: &Heatmap, x: usize, y: usize, radius: usize) -> f64 {
    let r = radius as isize;
    let (mut sum, mut count) = (0.0f64, 0usize);
    for dy in -r..=r {
        for dx in -r..=r {
            let (nx, ny) = (x as isize + dx, y as isize + dy);
            if dx * dx + dy * dy <= r * r
                && nx >= 0
                && ny >= 0
                && nx < heatmap.width() as isize
                && ny < heatmap.height() as isize
            {
                sum += f64::from(heatmap.get(nx as usize, ny as usize));
                count += 1;
            }
        }
    }
    if count == 0 { 0.0 } else { sum / count as f64 }
}

/// The heat-weighted principal axis around (x, y), when the heat is elongated.
pub fn principal_axis(heatmap: &Heatmap, x: usize, y: usize, radius: usize) -> Option<[f64; 2]> {
    let r = radius as isize;
    let (mut w_sum, mut mx, mut my) = (0.0f64, 0.0f64, 0.0f64);
    let mut samples = Vec::new();
    for dy in -r..=r {
        for dx in -r..=r {
            let (nx, ny) = (x as isize + dx, y as isize + dy);
            if dx * dx + dy * dy > r * r || nx < 0 || ny < 0 {
                continue;
            }
            let v = f64::from(heatmap.get(nx as usize, ny as usize)).max(0.0);
            if v > 0.0 {
                samples.push((dx as f64, dy as f64, v));
                w_sum += v;
                mx += v * dx as f64;
                my += v * dy as f64;
            }
        }
    }
    if w_sum <= 0.0 {
        return None;
    }
    let (mx, my) = (mx / w_sum, my / w_sum);
    let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
    for (dx, dy, v) in samples {
        a += v * (dx - mx) * (dx - mx);
        b += v * (dx - mx) * (dy - my);
        c += v * (dy - my) * (dy - my);
    }
    let half_diff = (a - c) / 2.0;
    let root = (half_diff * half_diff + b * b).sqrt();
    let (major, minor) = ((a + c) / 2.0 + root, (a + c) / 2.0 - root);
    if major <= 0.0 || major < 1.5 * minor.max(0.0) {
        return None;
    }
    let angle = 0.5 * (2.0 * b).atan2(a - c);
    Some([angle.cos(), angle.sin()])
}

/// The candidates of a heatmap for a step needing `regions` contact regions, best first.
pub fn find_peaks(heatmap: &Heatmap, params: &PeakParams, regions: u8) -> Vec<Peak> {
    let max = heatmap.max();
    if max <= 0.0 || params.top_k == 0 {
        return Vec::new();
    }
    let (labels, count) = region_labels(heatmap, params.region_threshold * max);
    let threshold = params.peak_threshold * max;
    let mut maxima: Vec<(usize, usize, f32)> = Vec::new();
    for y in 0..heatmap.height() {
        for x in 0..heatmap.width() {
            let v = heatmap.get(x, y);
            if v >= threshold && is_local_max(heatmap, x, y) {
                maxima.push((x, y, v));
            }
        }
    }
    // Highest first; ties in row-major order.
    maxima.sort_by(|a, b| b.2.total_cmp(&a.2).then(a.1.cmp(&b.1)).then(a.0.cmp(&b.0)));
    let region_of = |x: usize, y: usize, i: usize| match labels[y * heatmap.width() + x] {
        0 => count + 1 + i as u32,
        l => l,
    };
    let far_enough = |chosen: &[(usize, usize, f32, u32)], x: usize, y: usize| {
        chosen.iter().all(|&(cx, cy, _, _)| {
            let d2 = (cx as f64 - x as f64).powi(2) + (cy as f64 - y as f64).powi(2);
            d2 >= params.nms_distance * params.nms_distance
        })
    };
    let mut chosen: Vec<(usize, usize, f32, u32)> = Vec::new();
    if regions >= 2 {
        for (i, &(x, y, v)) in maxima.iter().enumerate() {
            let region = region_of(x, y, i);
            if chosen.len() < params.top_k && chosen.iter().all(|c| c.3 != region) && far_enough(&chosen, x, y) {
                chosen.push((x, y, v, region));
            }
        }
    }
    for (i, &(x, y, v)) in maxima.iter().enumerate() {
        if chosen.len() >= params.top_k {
            break;
        }
        if !chosen.iter().any(|c| (c.0, c.1) == (x, y)) && far_enough(&chosen, x, y) {
            chosen.push((x, y, v, region_of(x, y, i)));
        }
    }
    chosen.sort_by(|a, b| b.2.total_cmp(&a.2).then(a.1.cmp(&b.1)).then(a.0.cmp(&b.0)));
    chosen
        .into_iter()
        .map(|(x, y, value, region)| Peak {
            pixel: [x, y],
            value,
            score: disc_mean(heatmap, x, y, params.score_radius),
            region,
            axis: principal_axis(heatmap, x, y, params.axis_radius),
        })
        .collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn two_blobs_give_two_regions_and_nms_keeps_them_apart() {
        let mut h = Heatmap::zeros(64, 48);
        h.add_gaussian_max(16.0, 20.0, 3.0, 1.0);
        h.add_gaussian_max(48.0, 20.0, 3.0, 0.8);
        // A shoulder of the first blob that NMS must suppress.
        h.add_gaussian_max(19.0, 20.0, 1.0, 0.99);
        let peaks = find_peaks(&h, &PeakParams::default(), 2);
        assert_eq!(peaks.len(), 2, "{peaks:?}");
        assert_eq!(peaks[0].pixel, [16, 20]);
        assert_eq!(peaks[1].pixel, [48, 20]);
        assert_ne!(peaks[0].region, peaks[1].region);
        assert!(peaks[0].score > peaks[1].score && peaks[0].score <= 1.0);
    }

    #[test]
    fn two_regions_come_first_even_when_one_region_has_higher_peaks() {
        // One long ridge with two strong bumps, and a weaker separate blob.
        let mut h = Heatmap::from_fn(80, 40, |x, y| {
            (-((y as f32 - 10.0).powi(2)) / 8.0).exp() * if (10..70).contains(&x) { 0.9 } else { 0.0 }
        });
        h.add_gaussian_max(15.0, 10.0, 2.0, 1.0);
        h.add_gaussian_max(60.0, 10.0, 2.0, 0.98);
        h.add_gaussian_max(40.0, 32.0, 2.0, 0.6);
        let params = PeakParams { top_k: 2, ..PeakParams::default() };
        let one = find_peaks(&h, &params, 1);
        assert_eq!(one.iter().map(|p| p.pixel).collect::<Vec<_>>(), vec![[15, 10], [60, 10]]);
        let two = find_peaks(&h, &params, 2);
        assert_eq!(two.iter().map(|p| p.pixel).collect::<Vec<_>>(), vec![[15, 10], [40, 32]]);
        assert_ne!(two[0].region, two[1].region);
    }

    #[test]
    fn principal_axis_follows_an_elongated_blob() {
        let h = Heatmap::from_fn(40, 40, |x, y| {
            let (dx, dy) = (x as f32 - 20.0, y as f32 - 20.0);
            (-(dx * dx) / 50.0 - (dy * dy) / 4.0).exp()
        });
        let axis = principal_axis(&h, 20, 20, 6).unwrap();
        assert!(axis[0].abs() > 0.999, "{axis:?}");
        let round =
            Heatmap::from_fn(40, 40, |x, y| (-((x as f32 - 20.0).powi(2) + (y as f32 - 20.0).powi(2)) / 8.0).exp());
        assert_eq!(principal_axis(&round, 20, 20, 6), None);
    }

    #[test]
    fn an_empty_map_has_no_peaks() {
        assert!(find_peaks(&Heatmap::zeros(8, 8), &PeakParams::default(), 1).is_empty());
    }
}
