//! Object-from-table segmentation for the heuristic plugin, with OpenCV: colour distance to
//! the table (median Lab colour of the image border, Otsu threshold), height above the table
//! plane where an aligned depth image exists (plane fitted to the border in inverse depth,
//! which is linear in the pixel for a plane), morphological clean-up (closed wider where what
//! stands out is a lattice of pieces: a pattern half the table's colour), external contours filled,
//! and ORB keypoints (as OS-AGDO's OEKFM uses them) kept where they lie along the contour.

use agdo_core::Frame;
use opencv::core::{self, Mat, Point, Scalar, Size, Vector};
use opencv::prelude::*;
use opencv::{features2d, imgproc};

/// Minimum colour distance (Lab units, L weighted by one half) that counts as "not table".
pub const MIN_COLOUR_DISTANCE: f64 = 15.0;
/// Minimum height above the table plane that counts as cloth (metres).
pub const MIN_HEIGHT_M: f64 = 0.0025;
/// Highest a laid-out object rises above the table (metres; a tissue on its box stands up to
/// about 6 cm): what stands higher is no part of it (a robot hand over the table, cloth lifted
/// in the fingers).
pub const MAX_HEIGHT_M: f64 = 0.08;
/// A component smaller than this fraction of the image is noise, not an object.
pub const MIN_OBJECT_FRACTION: f64 = 0.005;
/// Components smaller than this fraction of the largest one are dropped (a pair of socks
/// keeps both socks, a speck is dropped).
pub const MIN_COMPONENT_RATIO: f64 = 0.15;
/// How far around what stands higher than an object rises (a mug, a box, an arm) the colour
/// is not trusted either (pixels): its sides, its shadow on the table and the depth camera's
/// occlusion band beside it.
pub const ABOVE_MARGIN_PX: i32 = 20;
/// The share of what stands out from the table that its largest piece must hold for the
/// pieces to be taken as they are (a pair of socks: each about a half); below it, they are
/// closed at a wider scale (a pattern whose second colour matches the table's).
pub const MIN_PIECE_SHARE: f64 = 0.4;
/// ORB settings: the paper's best keypoint count, scale factor 1.2, 8 levels.
pub const ORB_FEATURES: i32 = 400;

/// The segmented object.
#[derive(Debug, Clone)]
pub struct Segmentation {
    pub width: usize,
    pub height: usize,
    /// Row-major, 1 = object.
    pub mask: Vec<u8>,
    /// Outer contours of the kept components, pixel coordinates.
    pub contours: Vec<Vec<[f32; 2]>>,
    pub area: f64,
    /// Row-major, 1 = a hole of the object: table seen through it inside its outer contour
    /// (between a bag's strap and its body, inside a mask's ear loop).
    pub holes: Vec<u8>,
    /// Whether depth took part.
    pub used_depth: bool,
}

fn border_indices(w: usize, h: usize) -> Vec<usize> {
    let band_x = (w / 25).max(2);
    let band_y = (h / 25).max(2);
    let mut out = Vec::new();
    for y in 0..h {
        for x in 0..w {
            if x < band_x || x >= w - band_x || y < band_y || y >= h - band_y {
                out.push(y * w + x);
            }
        }
    }
    out
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn percentile(mut v: Vec<f64>, q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q) as usize]
}

/// Pixels whose colour is further from the table's (median Lab of the border) than the larger
/// of the Otsu threshold, the border's 99th percentile plus a margin, and [`MIN_COLOUR_DISTANCE`].
fn colour_foreground(frame: &Frame, border: &[usize]) -> opencv::Result<Vec<u8>> {
    let (w, h) = (frame.rgb.width() as i32, frame.rgb.height() as i32);
    let rgb = Mat::new_rows_cols_with_data(h, w * 3, frame.rgb.as_raw())?;
    let rgb = rgb.reshape(3, h)?;
    let mut lab = Mat::default();
    imgproc::cvt_color_def(&rgb, &mut lab, imgproc::COLOR_RGB2Lab)?;
    let lab = lab.data_bytes()?.to_vec();
    let channel = |k: usize| median(border.iter().map(|&i| f64::from(lab[3 * i + k])).collect());
    let table = [channel(0), channel(1), channel(2)];
    let dist: Vec<f64> = lab
        .chunks_exact(3)
        .map(|p| {
            let d = [f64::from(p[0]) - table[0], f64::from(p[1]) - table[1], f64::from(p[2]) - table[2]];
            (0.25 * d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
        })
        .collect();
    let border_p99 = percentile(border.iter().map(|&i| dist[i]).collect(), 0.99);
    let dist_u8: Vec<u8> = dist.iter().map(|d| d.round().clamp(0.0, 255.0) as u8).collect();
    let src = Mat::new_rows_cols_with_data(h, w, &dist_u8)?;
    let mut bin = Mat::default();
    let otsu = imgproc::threshold(&src, &mut bin, 0.0, 255.0, imgproc::THRESH_BINARY | imgproc::THRESH_OTSU)?;
    let t = otsu.max(border_p99 + 4.0).max(MIN_COLOUR_DISTANCE);
    Ok(dist.iter().map(|&d| u8::from(d > t)).collect())
}

/// Pixels higher than [`MIN_HEIGHT_M`] above the table plane fitted to the border, or than
/// three standard deviations of the depth noise there (measured on the border, robustly) where
/// that is more: a D435 at a metre is noisier than a thin cloth is thick.
fn depth_foreground(frame: &Frame, border: &[usize]) -> Option<Vec<u8>> {
    let depth = frame.depth.as_ref()?;
    let w = depth.width as usize;
    // Fit 1/z = a u + b v + c on the border, twice, dropping outliers the second time.
    let fit = |keep: &dyn Fn(usize, f64) -> bool| -> Option<[f64; 3]> {
        let mut ata = [[0.0f64; 3]; 3];
        let mut atb = [0.0f64; 3];
        let mut n = 0usize;
        for &i in border {
            let z = f64::from(depth.data[i]);
            if !(z.is_finite() && z > 0.0 && keep(i, z)) {
                continue;
            }
            let row = [(i % w) as f64, (i / w) as f64, 1.0];
            for r in 0..3 {
                for c in 0..3 {
                    ata[r][c] += row[r] * row[c];
                }
                atb[r] += row[r] / z;
            }
            n += 1;
        }
        if n < 20 {
            return None;
        }
        solve3(ata, atb)
    };
    let first = fit(&|_, _| true)?;
    let plane_z = |p: &[f64; 3], i: usize| 1.0 / (p[0] * (i % w) as f64 + p[1] * (i / w) as f64 + p[2]);
    let resid: Vec<f64> = border
        .iter()
        .filter(|&&i| depth.data[i] > 0.0)
        .map(|&i| (f64::from(depth.data[i]) - plane_z(&first, i)).abs())
        .collect();
    let cut = 3.0 * median(resid).max(0.0005) * 1.4826;
    let plane = fit(&|i, z| (z - plane_z(&first, i)).abs() <= cut)?;
    let min_height = MIN_HEIGHT_M.max(cut);
    Some(
        (0..depth.data.len())
            .map(|i| {
                let z = f64::from(depth.data[i]);
                let height = plane_z(&plane, i) - z;
                if !(z.is_finite() && z > 0.0) {
                    DepthClass::Unknown as u8
                } else if height > MAX_HEIGHT_M {
                    DepthClass::Above as u8
                } else if height > min_height {
                    DepthClass::Object as u8
                } else {
                    DepthClass::Table as u8
                }
            })
            .collect(),
    )
}

/// What the depth says of a pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
enum DepthClass {
    Table = 0,
    Object = 1,
    Unknown = 2,
    /// Higher over the table than a laid-out object rises.
    Above = 3,
}

fn solve3(a: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let det = |m: [[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(a);
    if d.abs() < 1e-12 {
        return None;
    }
    let mut out = [0.0; 3];
    for (k, o) in out.iter_mut().enumerate() {
        let mut m = a;
        for r in 0..3 {
            m[r][k] = b[r];
        }
        *o = det(m) / d;
    }
    Some(out)
}

/// Segment the object; `None` when nothing object-sized stands out from the table.
pub fn segment(frame: &Frame) -> opencv::Result<Option<Segmentation>> {
    let scales: &[i32] = if frame.rgb.width() >= 480 { &[7, 15, 27] } else { &[5, 11, 19] };
    segment_closing(frame, scales)
}

/// [`segment`] with the closing's scales (pixels, smallest first) given.
pub fn segment_closing(frame: &Frame, scales: &[i32]) -> opencv::Result<Option<Segmentation>> {
    let (w, h) = (frame.rgb.width() as usize, frame.rgb.height() as usize);
    let border = border_indices(w, h);
    let mut fg = colour_foreground(frame, &border)?;
    let depth_fg = frame
        .depth
        .as_ref()
        .filter(|d| (d.width as usize, d.height as usize) == (w, h))
        .and_then(|_| depth_foreground(frame, &border));
    let used_depth = depth_fg.is_some();
    if let Some(d) = depth_fg {
        let above: Vec<u8> = d.iter().map(|&b| if b == DepthClass::Above as u8 { 255 } else { 0 }).collect();
        let above = Mat::new_rows_cols_with_data(h as i32, w as i32, &above)?;
        let k = 2 * ABOVE_MARGIN_PX + 1;
        let disc = imgproc::get_structuring_element_def(imgproc::MORPH_ELLIPSE, Size::new(k, k))?;
        let mut near_above = Mat::default();
        imgproc::dilate_def(&above, &mut near_above, &disc)?;
        let near_above = near_above.data_bytes()?;
        fg.iter_mut().zip(d).zip(near_above).for_each(|((a, b), &near)| match b {
            _ if near > 0 => *a = 0,
            b if b == DepthClass::Object as u8 => *a = 1,
            _ => {}
        });
    }
    let fg: Vec<u8> = fg.into_iter().map(|v| v * 255).collect();
    let src = Mat::new_rows_cols_with_data(h as i32, w as i32, &fg)?;
    let small = imgproc::get_structuring_element_def(imgproc::MORPH_ELLIPSE, Size::new(3, 3))?;
    let mut opened = Mat::default();
    imgproc::morphology_ex_def(&src, &mut opened, imgproc::MORPH_OPEN, &small)?;
    // Closed at the smallest scale that leaves one piece holding a good share of what stands
    // out: a patterned cloth whose second colour is close to the table's stands out as a
    // lattice of squares, stripes or dots, which a wider closing joins into the cloth.
    let (mut contours, mut areas): (Vector<Vector<Point>>, Vec<f64>) = (Vector::new(), Vec::new());
    let mut closed = Mat::default();
    for &k in scales {
        let big = imgproc::get_structuring_element_def(imgproc::MORPH_ELLIPSE, Size::new(k, k))?;
        closed = Mat::default();
        imgproc::morphology_ex_def(&opened, &mut closed, imgproc::MORPH_CLOSE, &big)?;
        contours = Vector::new();
        imgproc::find_contours_def(&closed, &mut contours, imgproc::RETR_EXTERNAL, imgproc::CHAIN_APPROX_NONE)?;
        areas = contours.iter().map(|c| imgproc::contour_area(&c, false)).collect::<opencv::Result<_>>()?;
        let (largest, total) = (areas.iter().copied().fold(0.0, f64::max), areas.iter().sum::<f64>());
        if largest >= MIN_PIECE_SHARE * total {
            break;
        }
    }
    let largest = areas.iter().copied().fold(0.0, f64::max);
    if largest < MIN_OBJECT_FRACTION * (w * h) as f64 {
        return Ok(None);
    }
    let mut kept: Vector<Vector<Point>> = Vector::new();
    for (c, &a) in contours.iter().zip(&areas) {
        if a >= MIN_COMPONENT_RATIO * largest {
            kept.push(c);
        }
    }
    let mut filled = Mat::zeros(h as i32, w as i32, core::CV_8UC1)?.to_mat()?;
    imgproc::draw_contours(
        &mut filled,
        &kept,
        -1,
        Scalar::all(1.0),
        imgproc::FILLED,
        imgproc::LINE_8,
        &core::no_array(),
        i32::MAX,
        Point::new(0, 0),
    )?;
    let mask = filled.data_bytes()?.to_vec();
    let holes = mask.iter().zip(closed.data_bytes()?).map(|(&m, &c)| u8::from(m != 0 && c == 0)).collect();
    let area = mask.iter().map(|&v| f64::from(v)).sum();
    let contours = kept.iter().map(|c| c.iter().map(|p| [p.x as f32, p.y as f32]).collect()).collect();
    Ok(Some(Segmentation { width: w, height: h, mask, contours, area, holes, used_depth }))
}

/// The 4-connected pieces of a segmentation's mask, each as its pixel indices (row-major),
/// from OpenCV's connected components.
pub fn pieces(seg: &Segmentation) -> opencv::Result<Vec<Vec<usize>>> {
    let src = Mat::new_rows_cols_with_data(seg.height as i32, seg.width as i32, &seg.mask)?;
    let mut labels = Mat::default();
    let n = imgproc::connected_components(&src, &mut labels, 4, core::CV_32S)?;
    let mut out = vec![Vec::new(); n.max(1) as usize - 1];
    for (i, &label) in labels.data_typed::<i32>()?.iter().enumerate() {
        if label > 0 {
            out[label as usize - 1].push(i);
        }
    }
    Ok(out)
}

/// The sides of the object's smallest enclosing rotated rectangle (OpenCV `minAreaRect` over
/// its outer contours), as two unit image directions at right angles: an object laid turned
/// on the table has its sides, and is folded across them, at that turn. `None` for fewer than
/// three contour points.
pub fn object_sides(seg: &Segmentation) -> opencv::Result<Option<[[f64; 2]; 2]>> {
    let pts: Vector<core::Point2f> = seg.contours.iter().flatten().map(|p| core::Point2f::new(p[0], p[1])).collect();
    if pts.len() < 3 {
        return Ok(None);
    }
    let a = f64::from(imgproc::min_area_rect(&pts)?.angle).to_radians();
    Ok(Some([[a.cos(), a.sin()], [-a.sin(), a.cos()]]))
}

/// ORB keypoints of the grey photo that lie within `band` pixels of the object's contour.
pub fn edge_keypoints(frame: &Frame, seg: &Segmentation, band: f32) -> opencv::Result<Vec<[f32; 2]>> {
    let grey = image::imageops::grayscale(&frame.rgb);
    let (w, h) = (grey.width() as i32, grey.height() as i32);
    let src = Mat::new_rows_cols_with_data(h, w, grey.as_raw())?;
    let mut orb =
        features2d::ORB::create(ORB_FEATURES, 1.2, 8, 31, 0, 2, features2d::ORB_ScoreType::HARRIS_SCORE, 31, 20)?;
    let mut keypoints: Vector<core::KeyPoint> = Vector::new();
    orb.detect(&src, &mut keypoints, &core::no_array())?;
    let band2 = band * band;
    let step = (seg.contours.iter().map(Vec::len).sum::<usize>() / 2000).max(1);
    let near_edge = |p: [f32; 2]| {
        seg.contours
            .iter()
            .flat_map(|c| c.iter().step_by(step))
            .any(|q| (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) <= band2)
    };
    Ok(keypoints.iter().map(|k| [k.pt().x, k.pt().y]).filter(|&p| near_edge(p)).collect())
}
