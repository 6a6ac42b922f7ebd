//! Tests of the heuristic plugin on synthetic views of flat-laid objects, against their
//! annotated interaction points.

use super::*;
use agdo_core::score::FoldSpec;
use agdo_core::synth::{SynthConfig, generate_empty_view, generate_view};

fn config() -> SynthConfig {
    SynthConfig { width: 320, height: 240, seed: 2025, ..Default::default() }
}

fn plugin(category: Option<&str>) -> HeuristicPlugin {
    HeuristicPlugin::from_config(&PluginConfig { category: category.map(str::to_owned), ..Default::default() }).unwrap()
}

/// Local maxima of at least half the map's maximum, at least `radius` pixels apart.
fn peaks(map: &Heatmap, radius: usize) -> Vec<[f64; 2]> {
    let (w, h) = (map.width(), map.height());
    let floor = 0.5 * map.max();
    let mut out = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let v = map.get(x, y);
            if v < floor || v <= 0.0 {
                continue;
            }
            let (x0, x1, y0, y1) =
                (x.saturating_sub(radius), (x + radius).min(w - 1), y.saturating_sub(radius), (y + radius).min(h - 1));
            let is_max = (y0..=y1).all(|yy| (x0..=x1).all(|xx| map.get(xx, yy) <= v));
            if is_max && out.iter().all(|p: &[f64; 2]| (p[0] - x as f64).hypot(p[1] - y as f64) > radius as f64) {
                out.push([x as f64, y as f64]);
            }
        }
    }
    out
}

fn nearest(p: [f64; 2], set: &[[f64; 2]]) -> f64 {
    set.iter().map(|q| (q[0] - p[0]).hypot(q[1] - p[1])).fold(f64::INFINITY, f64::min)
}

/// Tolerance in units of the ground-truth kernel width (4.5 % of the object's larger side):
/// two widths is where the ground truth falls to e^-2 = 14 % of its peak, i.e. the edge of
/// the annotated region; on a 0.5 m object that is 4.5 cm, inside a sleeve end or a corner.
const TOLERANCE_SIGMAS: f64 = 2.0;
/// Bound on the mean error, in kernel widths: the peaks sit on the points, not just near them.
const MEAN_SIGMAS: f64 = 0.5;

#[test]
fn heuristic_peaks_land_on_the_annotated_points() {
    let categories = agdo_core::vocab::AGDDO15_CATEGORIES;
    let mut worst: Vec<(f64, String)> = Vec::new();
    let (mut total, mut within) = (0usize, 0usize);
    for category in categories {
        let p = plugin(Some(category));
        for view in 1..=4 {
            let v = generate_view(category, view, &config()).unwrap();
            let prompts: Vec<Affordance> = v.annotations.points.keys().map(|a| Affordance::new(a).unwrap()).collect();
            let answers = p.ground(&v.frame, &prompts).unwrap();
            let sigma = v.annotations.sigma_px;
            for g in &answers {
                let truth = &v.annotations.points[g.prompt.as_str()];
                let found = peaks(&g.heatmap, sigma.round().max(2.0) as usize);
                let am = g.heatmap.argmax();
                // The strongest answer lies on an annotated point, and every annotated point
                // has a peak of its own.
                let mut errors = vec![nearest([am[0] as f64, am[1] as f64], truth)];
                errors.extend(truth.iter().map(|t| nearest(*t, &found)));
                for e in errors {
                    total += 1;
                    let in_sigmas = e / sigma;
                    if in_sigmas <= TOLERANCE_SIGMAS {
                        within += 1;
                    }
                    worst.push((in_sigmas, format!("{category}#{view}/{}", g.prompt)));
                }
                assert!(g.confidence > 0.3, "{category}#{view}/{}: confidence {}", g.prompt, g.confidence);
            }
        }
    }
    worst.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mean = worst.iter().map(|w| w.0).sum::<f64>() / worst.len() as f64;
    eprintln!(
        "heuristic landmark error: mean {mean:.2} sigma, {within}/{total} within {TOLERANCE_SIGMAS} sigma; worst {:?}",
        &worst[..5]
    );
    assert_eq!(within, total, "worst cases (error in sigmas): {:?}", &worst[..5.min(worst.len())]);
    assert!(mean <= MEAN_SIGMAS, "mean error {mean} sigma");
}

#[test]
fn an_empty_table_gives_zero_confidence() {
    let p = plugin(Some("towel"));
    let all: Vec<Affordance> = agddo15_affordances();
    for index in 0..4 {
        let frame = generate_empty_view(index, &config()).unwrap();
        for g in p.ground(&frame, &all).unwrap() {
            assert!(g.confidence < 0.05, "empty table {index}: {} confidence {}", g.prompt, g.confidence);
            assert!(g.heatmap.max() < 1e-6);
        }
    }
}

#[test]
fn confidence_is_higher_for_the_right_category() {
    let pick = [Affordance::new("pick").unwrap()];
    for (truth, wrong) in [("towel", "short_T-shirt"), ("pants", "towel"), ("short_T-shirt", "tie"), ("socks", "hat")] {
        let v = generate_view(truth, 1, &config()).unwrap();
        let right = plugin(Some(truth)).analyse(&v.frame).unwrap().fit.unwrap().confidence;
        let other = plugin(Some(wrong)).analyse(&v.frame).unwrap().fit.unwrap().confidence;
        assert!(right > other + 0.2, "{truth}: {right} as itself vs {other} as {wrong}");
        // Without a category the best fit is the true one.
        assert_eq!(plugin(None).analyse(&v.frame).unwrap().fit.unwrap().category, truth);
        let _ = plugin(Some(truth)).ground(&v.frame, &pick).unwrap();
    }
}

#[test]
fn pick_is_right_of_place() {
    for category in ["towel", "pants", "shorts", "curtains", "cloth_sleeveless", "socks"] {
        let v = generate_view(category, 3, &config()).unwrap();
        let prompts = [Affordance::new("pick").unwrap(), Affordance::new("place").unwrap()];
        let g = plugin(Some(category)).ground(&v.frame, &prompts).unwrap();
        let (pick, place) = (g[0].heatmap.argmax(), g[1].heatmap.argmax());
        assert!(pick[0] > place[0], "{category}: pick at {pick:?} is not right of place at {place:?}");
    }
}

#[test]
fn bad_configuration_and_prompts_are_errors() {
    let e = HeuristicPlugin::from_config(&PluginConfig { category: Some("tshirt".into()), ..Default::default() })
        .err()
        .unwrap();
    let text = e.to_string();
    assert!(text.contains("tshirt") && text.contains("short_T-shirt"), "{text}");
    let v = generate_view("towel", 1, &config()).unwrap();
    let e = plugin(Some("towel")).ground(&v.frame, &[Affordance::new("grasp_sleve").unwrap()]).unwrap_err();
    assert!(e.to_string().contains("did you mean `grasp_sleeve`"), "{e}");
    // A prompt of the vocabulary that the category has no part for: no map, no confidence.
    let g = plugin(Some("towel")).ground(&v.frame, &[Affordance::new("grasp_sleeve").unwrap()]).unwrap();
    assert_eq!(g[0].confidence, 0.0);
    assert_eq!(g[0].heatmap.max(), 0.0);
    // A tiny image is refused, not a panic.
    let tiny = Frame::rgb_only(0, image::RgbImage::new(8, 8));
    assert!(matches!(plugin(Some("towel")).ground(&tiny, &[]), Err(GroundingError::BadFrame { .. })));
}

#[test]
fn colour_only_frames_work_too() {
    let mut v = generate_view("short_T-shirt", 2, &config()).unwrap();
    v.frame.depth = None;
    let prompts = [Affordance::new("grasp_sleeve").unwrap()];
    let g = plugin(Some("short_T-shirt")).ground(&v.frame, &prompts).unwrap();
    let am = g[0].heatmap.argmax();
    let err = nearest([am[0] as f64, am[1] as f64], &v.annotations.points["grasp_sleeve"]);
    assert!(err <= TOLERANCE_SIGMAS * v.annotations.sigma_px, "{err} px");
}

/// A top view of a category's template after `folds` (the goal model's lines), drawn as
/// cloth on a table: 320 x 240, the object's larger side 180 px, depth 5 mm above the table.
/// Also returns the map from template coordinates to pixels.
fn folded_view(category: &str, folds: &[FoldSpec]) -> (Frame, impl Fn([f64; 2]) -> [f64; 2]) {
    let t = agdo_core::synth::templates::nominal(category).unwrap();
    let b = t.bounds();
    let rs = fit::reflections(&t, folds).unwrap();
    let (w, h) = (320u32, 240u32);
    let s = 180.0 / (b[2] - b[0]).max(b[3] - b[1]);
    let c = [0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3])];
    let to_px = move |p: [f64; 2]| [f64::from(w) / 2.0 + (p[0] - c[0]) * s, f64::from(h) / 2.0 + (p[1] - c[1]) * s];
    let mut rgb = image::RgbImage::from_pixel(w, h, image::Rgb([96, 104, 110]));
    let mut depth = vec![0.9f32; (w * h) as usize];
    for v in 0..h {
        for u in 0..w {
            let p = [c[0] + (f64::from(u) - f64::from(w) / 2.0) / s, c[1] + (f64::from(v) - f64::from(h) / 2.0) / s];
            if fit::folded_covers(&t, &rs, p) {
                rgb.put_pixel(u, v, image::Rgb([205, 70, 60]));
                depth[(v * w + u) as usize] = 0.895;
            }
        }
    }
    let intrinsics = agdo_core::Intrinsics { width: w, height: h, fx: 300.0, fy: 300.0, ppx: 160.0, ppy: 120.0 };
    let frame = Frame { id: 1, rgb, depth: agdo_core::DepthImage::new(w, h, depth), intrinsics: Some(intrinsics) };
    (frame, to_px)
}

fn fold(line: &str, moving: agdo_core::score::Moving) -> FoldSpec {
    FoldSpec { line: Some(line.into()), vertical_at: None, horizontal_at: None, moving, carry: false }
}

#[test]
fn a_shirt_with_its_sleeves_folded_in_grounds_its_shoulders_when_the_folds_are_expected() {
    use agdo_core::score::Moving;
    let folds = [fold("right_side", Moving::Outside), fold("left_side", Moving::Outside)];
    let (frame, to_px) = folded_view("long_T-shirt", &folds);
    let p = plugin(Some("long_T-shirt"));
    let prompt = [Affordance::new("grasp_shoulder").unwrap()];
    let flat = p.ground(&frame, &prompt).unwrap().remove(0);
    let expected = Expectation { folds: folds.to_vec(), min_confidence: 0.3 };
    let folded = p.ground_expecting(&frame, &prompt, &expected).unwrap().remove(0);
    assert!(flat.confidence < 0.4, "the flat template fits the folded shirt at {}", flat.confidence);
    assert!(folded.confidence > 0.7, "the folded template fits at {}", folded.confidence);
    // The shoulders (they stay where they were) are where the peaks are.
    let t = agdo_core::synth::templates::nominal("long_T-shirt").unwrap();
    let truth: Vec<[f64; 2]> =
        t.points.iter().filter(|(a, _)| *a == "grasp_shoulder").map(|(_, q)| to_px(*q)).collect();
    let sigma = SIGMA_FRACTION * 180.0;
    let found = peaks(&folded.heatmap, sigma.round() as usize);
    for q in &truth {
        let e = nearest(*q, &found);
        assert!(e <= TOLERANCE_SIGMAS * sigma, "shoulder {q:?}: nearest peak {e:.1} px away ({found:?})");
    }
    // The flat fit is kept when it is confident enough for the step.
    let lenient = Expectation { folds: folds.to_vec(), min_confidence: flat.confidence * 0.9 };
    let kept = p.ground_expecting(&frame, &prompt, &lenient).unwrap().remove(0);
    assert_eq!(kept.confidence, flat.confidence);
    // Expecting folds on a flat object changes nothing: the flat fit is the better one.
    let v = generate_view("long_T-shirt", 1, &config()).unwrap();
    let a = p.ground(&v.frame, &prompt).unwrap().remove(0);
    let b = p.ground_expecting(&v.frame, &prompt, &expected).unwrap().remove(0);
    assert_eq!(a.confidence, b.confidence);
    assert_eq!(a.heatmap.argmax(), b.heatmap.argmax());
}

#[test]
fn a_towel_folded_in_half_is_fitted_as_folded_and_its_corners_found() {
    use agdo_core::score::Moving;
    let folds = [fold("vertical_centre", Moving::Right)];
    let (frame, _) = folded_view("towel", &folds);
    let p = plugin(Some("towel"));
    // The flat template fits the half at 0.5 (a towel of another aspect): a step asking 0.9 tries the folded one.
    let analysis = p.analyse_expecting(&frame, &folds, 0.9).unwrap();
    let fit = analysis.fit.unwrap();
    let flat = p.analyse(&frame).unwrap().fit.unwrap();
    assert!(fit.confidence > 0.7 && fit.confidence > flat.confidence + 0.2, "folded {fit:?}, flat {flat:?}");
    // The right half went onto the left: every landmark lies on the left half, where the
    // folded cloth is.
    let middle = f64::from(frame.rgb.width()) / 2.0 + 4.0;
    for (a, q) in &analysis.landmarks {
        assert!(q[0] <= middle, "{a} at {q:?} lies where the folded half is not");
    }
}

#[test]
fn a_fold_that_lays_a_corner_on_its_neighbour_grounds_the_fold_edge_corner_in_its_place() {
    use agdo_core::score::Moving;
    // Folded top onto bottom, a curtain's (or long pants') two right points lie on each other;
    // the next fold, right onto left, takes the fold edge's right corner and the bottom one.
    let folds = [fold("horizontal_centre", Moving::Top)];
    for category in ["curtains", "pants"] {
        let (frame, to_px) = folded_view(category, &folds);
        let t = agdo_core::synth::templates::nominal(category).unwrap();
        let b = t.bounds();
        let crease = to_px([0.0, 0.5 * (b[1] + b[3])])[1];
        let bottom = to_px([0.0, b[3]])[1];
        let p = plugin(Some(category));
        let analysis = p.analyse_expecting(&frame, &folds, 0.99).unwrap();
        assert!(analysis.fit.as_ref().unwrap().confidence > 0.6, "{category}: {:?}", analysis.fit);
        for affordance in ["pick", "place"] {
            let mut rows: Vec<f64> =
                analysis.landmarks.iter().filter(|(a, _)| *a == affordance).map(|(_, q)| q[1]).collect();
            rows.sort_by(f64::total_cmp);
            assert_eq!(rows.len(), 2, "{category} {affordance}: {rows:?}");
            let half = bottom - crease;
            // One just below the crease (moved in from it onto the layers), one near the bottom.
            assert!(
                rows[0] > crease && rows[0] < crease + 0.3 * half,
                "{category} {affordance}: {rows:?}, crease {crease}"
            );
            assert!(rows[1] > bottom - 0.3 * half, "{category} {affordance}: {rows:?}, bottom {bottom}");
        }
    }
    // The flat fold lays no point on another one: the towel's right corners go onto the left
    // ones, which are other points, and stay two.
    let (frame, _) = folded_view("towel", &[fold("vertical_centre", Moving::Right)]);
    let analysis = plugin(Some("towel")).analyse_expecting(&frame, &[fold("vertical_centre", Moving::Right)], 0.99);
    let picks: Vec<[f64; 2]> =
        analysis.unwrap().landmarks.iter().filter(|(a, _)| *a == "pick").map(|(_, q)| *q).collect();
    assert_eq!(picks.len(), 2);
    assert!((picks[0][1] - picks[1][1]).abs() > 60.0, "{picks:?}");
}

#[test]
fn the_sides_of_an_object_laid_turned_are_found_at_its_turn() {
    // A 0.6 x 0.4 sheet seen 200 x 130 px, turned 10 degrees, its outline every pixel.
    let turn = 10f64.to_radians();
    let (c, s) = (turn.cos(), turn.sin());
    let corners = [[-100.0, -65.0], [100.0, -65.0], [100.0, 65.0], [-100.0, 65.0]];
    let mut outline = Vec::new();
    for k in 0..4 {
        let (a, b): ([f64; 2], [f64; 2]) = (corners[k], corners[(k + 1) % 4]);
        for i in 0..200 {
            let t = f64::from(i) / 200.0;
            let p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
            outline.push([(320.0 + c * p[0] - s * p[1]) as f32, (240.0 + s * p[0] + c * p[1]) as f32]);
        }
    }
    let seg = segment::Segmentation {
        width: 640,
        height: 480,
        mask: vec![0; 640 * 480],
        contours: vec![outline],
        area: 0.0,
        holes: vec![0; 640 * 480],
        used_depth: false,
    };
    let sides = segment::object_sides(&seg).unwrap().unwrap();
    // One side runs along the long edge and one along the short one, whatever their order.
    let along = |d: [f64; 2]| sides.iter().map(|s| (s[0] * d[0] + s[1] * d[1]).abs()).fold(0.0, f64::max);
    assert!(along([c, s]) > 0.9995 && along([-s, c]) > 0.9995, "{sides:?}");
    assert!((sides[0][0] * sides[1][0] + sides[0][1] * sides[1][1]).abs() < 1e-6, "{sides:?}");
    // Too few points: nothing.
    let bare = segment::Segmentation { contours: vec![vec![[0.0, 0.0], [1.0, 1.0]]], ..seg };
    assert!(segment::object_sides(&bare).unwrap().is_none());
}

#[test]
fn socks_carried_onto_their_pair_are_fitted_as_one_sock_and_their_toes_found_together() {
    use agdo_core::score::Moving;
    let carry = [FoldSpec { carry: true, ..fold("vertical_centre", Moving::Right) }];
    let (frame, to_px) = folded_view("socks", &carry);
    let p = plugin(Some("socks"));
    let prompt = [Affordance::new("roll").unwrap()];
    let expected = Expectation { folds: carry.to_vec(), min_confidence: 0.9 };
    let carried = p.ground_expecting(&frame, &prompt, &expected).unwrap().remove(0);
    // The same sock turned over (mirrored) is not what lies there.
    let turned = [fold("vertical_centre", Moving::Right)];
    let mirrored = p.ground_expecting(&frame, &prompt, &Expectation { folds: turned.to_vec(), min_confidence: 0.9 });
    let mirrored = mirrored.unwrap().remove(0);
    assert!(carried.confidence > 0.7, "the carried pair fits at {}", carried.confidence);
    assert!(
        carried.confidence > mirrored.confidence + 0.2,
        "carried {}, mirrored {}",
        carried.confidence,
        mirrored.confidence
    );
    // Both toes lie on the left sock's toe: one peak, there.
    let t = agdo_core::synth::templates::nominal("socks").unwrap();
    let left_toe = t
        .points
        .iter()
        .filter(|(a, _)| *a == "roll")
        .map(|(_, q)| *q)
        .fold([f64::INFINITY, 0.0], |a, q| if q[0] < a[0] { q } else { a });
    let sigma = SIGMA_FRACTION * 180.0;
    let found = peaks(&carried.heatmap, sigma.round() as usize);
    let e = nearest(to_px(left_toe), &found);
    assert!(e <= TOLERANCE_SIGMAS * sigma, "left toe {left_toe:?}: nearest peak {e:.1} px away ({found:?})");
}

#[test]
fn a_patterned_towel_half_the_tables_colour_is_segmented_whole() {
    // 640 x 480, a 300 x 200 px towel whose pattern's second colour is the table's own: what
    // stands out by colour is a lattice of 14 px squares 10 px apart.
    let (w, h) = (640u32, 480u32);
    let table = image::Rgb([200, 150, 140]);
    let mut rgb = image::RgbImage::from_pixel(w, h, table);
    let (x0, y0, tw, th) = (170u32, 140u32, 300u32, 200u32);
    for v in y0..y0 + th {
        for u in x0..x0 + tw {
            if (u - x0) % 24 < 14 && (v - y0) % 24 < 14 {
                rgb.put_pixel(u, v, image::Rgb([60, 110, 40]));
            }
        }
    }
    let frame = Frame { id: 1, rgb, depth: None, intrinsics: None };
    let seg = segment::segment(&frame).unwrap().unwrap();
    let area = f64::from(tw * th);
    assert!((seg.area - area).abs() < 0.1 * area, "segmented {} px of a {area} px towel", seg.area);
    assert_eq!(seg.contours.len(), 1, "one piece");
    // Closed at the finest scale only, the squares stay apart: none is object-sized.
    assert!(segment::segment_closing(&frame, &[7]).unwrap().is_none());
    // A pair of separate solid socks 20 px apart stays a pair: each piece holds half.
    let mut rgb = image::RgbImage::from_pixel(w, h, table);
    for (a, b) in [(200u32, 300u32), (320, 420)] {
        for v in 150..350 {
            for u in a..b {
                rgb.put_pixel(u, v, image::Rgb([60, 110, 40]));
            }
        }
    }
    let seg = segment::segment(&Frame { id: 2, rgb, depth: None, intrinsics: None }).unwrap().unwrap();
    assert_eq!(seg.contours.len(), 2, "two socks");
}

#[test]
fn the_table_seen_through_a_bags_strap_is_a_hole_of_the_object() {
    // A bag: a body 200 x 140 px and a strap 16 px wide above it, a loop round a 60 x 40 px
    // window of table.
    let (w, h) = (640u32, 480u32);
    let table = image::Rgb([200, 150, 140]);
    let cloth = image::Rgb([90, 30, 100]);
    let mut rgb = image::RgbImage::from_pixel(w, h, table);
    let inside = |u: u32, v: u32, (a, b, c, d): (u32, u32, u32, u32)| u >= a && u < b && v >= c && v < d;
    let (body, strap, window) = ((220, 420, 240, 380), (274, 366, 184, 240), (290, 350, 200, 240));
    for v in 0..h {
        for u in 0..w {
            if inside(u, v, body) || (inside(u, v, strap) && !inside(u, v, window)) {
                rgb.put_pixel(u, v, cloth);
            }
        }
    }
    let seg = segment::segment(&Frame { id: 1, rgb, depth: None, intrinsics: None }).unwrap().unwrap();
    let at = |u: usize, v: usize| seg.holes[v * seg.width + u];
    assert_eq!(at(320, 220), 1, "the window under the strap");
    assert_eq!(at(320, 300), 0, "the body");
    assert_eq!(at(100, 100), 0, "the table outside the bag");
    let hole: usize = seg.holes.iter().map(|&v| usize::from(v)).sum();
    assert!((1800..=2600).contains(&hole), "a 60 x 40 px window, {hole} px");
    // The mask is filled: the window counts as the object's area.
    assert_eq!(seg.mask[220 * seg.width + 320], 1);
}

#[test]
fn pieces_are_the_connected_parts_of_a_mask() {
    let mask = vec![1, 1, 0, 1, 0, 0, 0, 1, 1, 0, 0, 0];
    let seg = segment::Segmentation {
        width: 4,
        height: 3,
        holes: vec![0; mask.len()],
        mask,
        contours: Vec::new(),
        area: 6.0,
        used_depth: false,
    };
    let p = segment::pieces(&seg).unwrap();
    assert_eq!(p.iter().map(Vec::len).collect::<Vec<_>>(), [2, 2, 1], "{p:?}");
}
