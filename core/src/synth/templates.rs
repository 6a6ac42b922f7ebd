//! Part templates of the 15 AGDDO15 object categories, laid flat: each category is a set of
//! parts (polygons, strokes, ellipses) in object coordinates (metres, x right, y down, centred
//! on the object) built from randomly sized parameters, together with its annotated
//! interaction points per affordance (sleeve ends, shoulders, hem, waist, leg ends, corners,
//! straps, brim, centre). The points follow the side convention of the organizing strategies:
//! `pick` lies on the right side of the object and `place` on the left.

use rand::RngExt;

/// What a part is coloured with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The object's fabric, with its pattern.
    Main,
    /// A trim of another colour (waistband, cuff, header, crown band).
    Accent,
    /// A white or paper-like part (a tissue sheet).
    White,
}

/// The outline of a part in object coordinates.
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    Polygon(Vec<[f64; 2]>),
    /// A polyline of the given width (loops, straps).
    Stroke {
        points: Vec<[f64; 2]>,
        width: f64,
    },
    Ellipse {
        centre: [f64; 2],
        rx: f64,
        ry: f64,
    },
}

impl Shape {
    /// Whether the point lies inside the part.
    pub fn contains(&self, p: [f64; 2]) -> bool {
        match self {
            Shape::Polygon(v) => {
                let mut inside = false;
                let mut j = v.len().wrapping_sub(1);
                for i in 0..v.len() {
                    let (a, b) = (v[i], v[j]);
                    if (a[1] > p[1]) != (b[1] > p[1]) && p[0] < (b[0] - a[0]) * (p[1] - a[1]) / (b[1] - a[1]) + a[0] {
                        inside = !inside;
                    }
                    j = i;
                }
                inside
            }
            Shape::Stroke { points, width } => {
                let r2 = (width / 2.0).powi(2);
                points.windows(2).any(|s| segment_distance2(p, s[0], s[1]) <= r2)
            }
            Shape::Ellipse { centre, rx, ry } => {
                ((p[0] - centre[0]) / rx).powi(2) + ((p[1] - centre[1]) / ry).powi(2) <= 1.0
            }
        }
    }

    /// Axis-aligned bounds `[min_x, min_y, max_x, max_y]`.
    pub fn bounds(&self) -> [f64; 4] {
        match self {
            Shape::Polygon(v) => bounds_of(v, 0.0),
            Shape::Stroke { points, width } => bounds_of(points, width / 2.0),
            Shape::Ellipse { centre, rx, ry } => [centre[0] - rx, centre[1] - ry, centre[0] + rx, centre[1] + ry],
        }
    }
}

fn bounds_of(v: &[[f64; 2]], pad: f64) -> [f64; 4] {
    let mut b = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for p in v {
        b = [b[0].min(p[0]), b[1].min(p[1]), b[2].max(p[0]), b[3].max(p[1])];
    }
    [b[0] - pad, b[1] - pad, b[2] + pad, b[3] + pad]
}

fn segment_distance2(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 { (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
    (p[0] - a[0] - t * dx).powi(2) + (p[1] - a[1] - t * dy).powi(2)
}

/// One part: its outline, its colouring and its height above the table (metres).
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    pub shape: Shape,
    pub role: Role,
    pub height_m: f64,
}

/// A category's object: parts in drawing order (later on top) and annotated points.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectTemplate {
    pub category: &'static str,
    pub parts: Vec<Part>,
    /// (affordance, point in object coordinates).
    pub points: Vec<(&'static str, [f64; 2])>,
    /// Named fold lines of the object beyond the centre lines every object has (see
    /// [`ObjectTemplate::fold_line`]), each as two points in object coordinates.
    pub lines: Vec<(&'static str, [[f64; 2]; 2])>,
}

impl ObjectTemplate {
    /// Bounds of all parts `[min_x, min_y, max_x, max_y]`.
    pub fn bounds(&self) -> [f64; 4] {
        self.parts
            .iter()
            .map(|p| p.shape.bounds())
            .fold([f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY], |a, b| {
                [a[0].min(b[0]), a[1].min(b[1]), a[2].max(b[2]), a[3].max(b[3])]
            })
    }

    /// Index of the topmost part covering `p`, if any.
    pub fn part_at(&self, p: [f64; 2]) -> Option<usize> {
        self.parts.iter().rposition(|part| part.shape.contains(p))
    }

    /// The affordances that have annotated points, without repeats, in first-seen order.
    pub fn affordances(&self) -> Vec<&'static str> {
        let mut out: Vec<&'static str> = Vec::new();
        for (a, _) in &self.points {
            if !out.contains(a) {
                out.push(a);
            }
        }
        out
    }

    /// A fold line by name: `vertical_centre` and `horizontal_centre` (through the centre of
    /// the bounds) for every object, plus the template's own lines (e.g. `left_side` and
    /// `right_side` of a top, where its sleeves fold onto the body).
    pub fn fold_line(&self, name: &str) -> Option<[[f64; 2]; 2]> {
        let b = self.bounds();
        let c = [0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3])];
        match name {
            "vertical_centre" => Some([[c[0], b[1]], [c[0], b[3]]]),
            "horizontal_centre" => Some([[b[0], c[1]], [b[2], c[1]]]),
            _ => self.lines.iter().find(|(n, _)| *n == name).map(|(_, l)| *l),
        }
    }
}

/// Draws template parameters: uniformly at random, or the middle of each range.
pub enum Sizer<'a, R: rand::Rng> {
    Random(&'a mut R),
    Nominal,
}

impl<R: rand::Rng> Sizer<'_, R> {
    fn pick(&mut self, lo: f64, hi: f64) -> f64 {
        match self {
            Sizer::Random(rng) => rng.random_range(lo..=hi),
            Sizer::Nominal => 0.5 * (lo + hi),
        }
    }
}

fn m(p: [f64; 2]) -> [f64; 2] {
    [-p[0], p[1]]
}

fn main_part(shape: Shape, height_m: f64) -> Part {
    Part { shape, role: Role::Main, height_m }
}

fn accent(shape: Shape, height_m: f64) -> Part {
    Part { shape, role: Role::Accent, height_m }
}

fn rect(x0: f64, y0: f64, x1: f64, y1: f64) -> Shape {
    Shape::Polygon(vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
}

/// Pairs of mirrored points (right first, then left).
fn pair(name: &'static str, right: [f64; 2]) -> [(&'static str, [f64; 2]); 2] {
    [(name, right), (name, m(right))]
}

/// Shirt-like tops: body, collar, sleeves at an angle (short or long), flared hem.
fn top_with_sleeves<R: rand::Rng>(
    s: &mut Sizer<'_, R>,
    category: &'static str,
    length: (f64, f64),
    sleeve_len: (f64, f64),
    sleeve_angle_deg: (f64, f64),
    flare: (f64, f64),
) -> ObjectTemplate {
    let w = s.pick(0.40, 0.50);
    let l = s.pick(length.0, length.1);
    let (hw, top, bot) = (w / 2.0, -l / 2.0, l / 2.0);
    let (nw, nd) = (s.pick(0.07, 0.09), s.pick(0.05, 0.08));
    let (sl, sw) = (s.pick(sleeve_len.0, sleeve_len.1), s.pick(0.12, 0.16));
    let a = s.pick(sleeve_angle_deg.0, sleeve_angle_deg.1).to_radians();
    let fl = s.pick(flare.0, flare.1);
    let (d, n) = ([a.cos(), a.sin()], [-a.sin(), a.cos()]);
    let sh = [hw, top + 0.03];
    let st = [sh[0] + sl * d[0], sh[1] + sl * d[1]];
    let sb = [st[0] + sw * n[0], st[1] + sw * n[1]];
    // The sleeve joins the body side below the shoulder; the body keeps its width there.
    let pit = [hw - 0.01, sh[1] + 1.2 * sw];
    let hem = [hw + fl, bot];
    let collar = [[-nw, top], [-nw * 0.5, top + nd * 0.8], [0.0, top + nd], [nw * 0.5, top + nd * 0.8], [nw, top]];
    let mut outline: Vec<[f64; 2]> = collar.to_vec();
    outline.extend([sh, st, sb, pit, hem, m(hem), m(pit), m(sb), m(st), m(sh)]);
    let sleeve_end = [st[0] + 0.5 * sw * n[0] - 0.025 * d[0], st[1] + 0.5 * sw * n[1] - 0.025 * d[1]];
    let mut points = Vec::new();
    points.extend(pair("grasp_sleeve", sleeve_end));
    points.extend(pair("grasp_shoulder", [0.5 * (nw + hw), top + 0.045]));
    points.extend(pair("put_center", [0.18 * w, top + 0.45 * l]));
    points.extend(pair("put_hem", [hw + fl - 0.07, bot - 0.04]));
    let collar_band = Shape::Stroke { points: collar.to_vec(), width: 0.02 };
    ObjectTemplate {
        category,
        parts: vec![main_part(Shape::Polygon(outline), s.pick(0.003, 0.005)), accent(collar_band, 0.006)],
        points,
        lines: vec![("right_side", [[hw, top], [hw, bot]]), ("left_side", [[-hw, top], [-hw, bot]])],
    }
}

fn sleeveless<R: rand::Rng>(s: &mut Sizer<'_, R>) -> ObjectTemplate {
    let w = s.pick(0.36, 0.44);
    let l = s.pick(0.55, 0.68);
    let (hw, top, bot) = (w / 2.0, -l / 2.0, l / 2.0);
    let (nw, nd, sw, ah) = (s.pick(0.08, 0.10), s.pick(0.10, 0.14), s.pick(0.04, 0.06), s.pick(0.18, 0.23));
    let fl = s.pick(0.0, 0.03);
    let strap = [nw + sw, top];
    let hole = [nw + sw + 0.03, top + 0.6 * ah];
    let pit = [hw, top + ah];
    let hem = [hw + fl, bot];
    let mut outline =
        vec![[-nw, top], [-nw * 0.6, top + nd * 0.8], [0.0, top + nd], [nw * 0.6, top + nd * 0.8], [nw, top]];
    outline.extend([strap, hole, pit, hem, m(hem), m(pit), m(hole), m(strap)]);
    let mut points = Vec::new();
    points.extend(pair("grasp_shoulder", [nw + sw / 2.0, top + 0.025]));
    points.extend(pair("put_hem", [hw + fl - 0.07, bot - 0.04]));
    for p in [[hw - 0.05, top + ah + 0.05], [hw + fl - 0.05, bot - 0.05]] {
        points.push(("pick", p));
        points.push(("place", m(p)));
    }
    ObjectTemplate {
        category: "cloth_sleeveless",
        parts: vec![main_part(Shape::Polygon(outline), s.pick(0.003, 0.005))],
        points,
        lines: Vec::new(),
    }
}

fn trousers<R: rand::Rng>(s: &mut Sizer<'_, R>, category: &'static str, short: bool) -> ObjectTemplate {
    let (hw, l, rise, lb, fl) = if short {
        (s.pick(0.24, 0.28), s.pick(0.42, 0.52), s.pick(0.25, 0.30), s.pick(0.20, 0.23), s.pick(0.02, 0.05))
    } else {
        (s.pick(0.19, 0.23), s.pick(0.85, 1.0), s.pick(0.28, 0.33), s.pick(0.15, 0.18), s.pick(0.0, 0.03))
    };
    let (top, bot) = (-l / 2.0, l / 2.0);
    let outer = [hw + fl, bot];
    let inner = [hw + fl - lb, bot];
    let outline = vec![[-hw, top], [hw, top], outer, inner, [0.0, top + rise], m(inner), m(outer)];
    let leg_centre = hw + fl - lb / 2.0;
    let mut points = Vec::new();
    points.extend(pair("grasp_pantswaist", [hw - 0.05, top + 0.03]));
    points.extend(pair("put_pantslegs", [leg_centre, bot - 0.04]));
    // A long leg is narrow: it is picked at its outer hem corner, 4 cm in, as a towel is.
    // Picked at the hem's middle, its outer half hung free as it was carried and landed
    // bunched under. A short leg is picked at the hem's middle: at its outer corner, wider and
    // farther out, the arms could not lay it down on the other leg.
    let hem = if short { leg_centre } else { hw + fl - 0.04 };
    // The half's other point, on the hips' side, becomes the fold edge's corner once the
    // waist is folded onto the legs. Taken 6 cm in, the cloth beyond the hand hung from it
    // as the half was carried over and was laid under it, and the folded half came 8 cm
    // short of covering the other: long pants take it 3 cm in. Shorts keep 6 cm, as tuned.
    let side = if short { hw - 0.06 } else { hw - 0.03 };
    for p in [[side, top + 0.1], [hem, bot - 0.05]] {
        points.push(("pick", p));
        points.push(("place", m(p)));
    }
    ObjectTemplate {
        category,
        parts: vec![
            main_part(Shape::Polygon(outline), s.pick(0.003, 0.006)),
            accent(rect(-hw, top, hw, top + 0.05), 0.007),
        ],
        points,
        lines: Vec::new(),
    }
}

/// Rectangular cloth (towel, curtains): right corners to pick, left corners to place.
fn sheet<R: rand::Rng>(s: &mut Sizer<'_, R>, category: &'static str, w: (f64, f64), h: (f64, f64)) -> ObjectTemplate {
    let (hw, hh) = (s.pick(w.0, w.1) / 2.0, s.pick(h.0, h.1) / 2.0);
    let inset = 0.04;
    let mut points = Vec::new();
    for y in [-hh + inset, hh - inset] {
        points.push(("pick", [hw - inset, y]));
        points.push(("place", [-hw + inset, y]));
    }
    let mut parts = vec![main_part(rect(-hw, -hh, hw, hh), s.pick(0.003, 0.006))];
    if category == "curtains" {
        parts.push(accent(rect(-hw, -hh, hw, -hh + 0.05), 0.007));
        points.extend(pair("pull", [hw - inset, hh - inset]));
        points.extend(pair("clip", [hw / 2.0, -hh + 0.025]));
    } else {
        parts.push(accent(rect(-hw, -hh, -hw + 0.04, hh), 0.006));
        parts.push(accent(rect(hw - 0.04, -hh, hw, hh), 0.006));
    }
    ObjectTemplate { category, parts, points, lines: Vec::new() }
}

fn tissue<R: rand::Rng>(s: &mut Sizer<'_, R>) -> ObjectTemplate {
    let (hw, hh) = (s.pick(0.18, 0.22) / 2.0, s.pick(0.09, 0.12) / 2.0);
    let tip = s.pick(0.05, 0.07);
    let sheet = vec![
        [-0.04, -hh + 0.02],
        [-0.025, -hh - tip * 0.75],
        [0.0, -hh - tip],
        [0.03, -hh - tip * 0.7],
        [0.04, -hh + 0.02],
    ];
    ObjectTemplate {
        category: "tissue",
        parts: vec![
            main_part(rect(-hw, -hh, hw, hh), s.pick(0.04, 0.06)),
            Part { shape: Shape::Polygon(sheet), role: Role::White, height_m: 0.05 },
        ],
        points: vec![("pull_out", [0.0, -hh - tip * 0.6]), ("place", [-hw * 0.5, 0.0])],
        lines: Vec::new(),
    }
}

fn bag<R: rand::Rng>(s: &mut Sizer<'_, R>) -> ObjectTemplate {
    let (w, h) = (s.pick(0.30, 0.40), s.pick(0.28, 0.36));
    let (sx, sh, swd) = (w * s.pick(0.22, 0.3), s.pick(0.12, 0.17), s.pick(0.03, 0.04));
    let top = -h / 2.0 + sh / 2.0;
    let strap = vec![
        [-sx, top + 0.02],
        [-sx, top - sh * 0.6],
        [-sx * 0.6, top - sh],
        [sx * 0.6, top - sh],
        [sx, top - sh * 0.6],
        [sx, top + 0.02],
    ];
    let body_centre_y = top + h / 2.0;
    ObjectTemplate {
        category: "bag",
        parts: vec![
            accent(Shape::Stroke { points: strap, width: swd }, 0.01),
            main_part(rect(-w / 2.0, top, w / 2.0, top + h), s.pick(0.02, 0.04)),
        ],
        points: vec![
            ("grasp_strap", [0.0, top - sh]),
            ("hang", [0.0, top - sh]),
            ("pick", [w * 0.25, body_centre_y]),
            ("place", [-w * 0.25, body_centre_y]),
        ],
        lines: Vec::new(),
    }
}

fn brimmed_hat<R: rand::Rng>(s: &mut Sizer<'_, R>) -> ObjectTemplate {
    let (rb, rc) = (s.pick(0.16, 0.20), s.pick(0.09, 0.11));
    let e = s.pick(0.9, 1.0);
    ObjectTemplate {
        category: "hat",
        parts: vec![
            main_part(Shape::Ellipse { centre: [0.0, 0.0], rx: rb, ry: rb * e }, 0.01),
            accent(Shape::Ellipse { centre: [0.0, 0.0], rx: rc * 1.06, ry: rc * 1.06 * e }, 0.05),
            main_part(Shape::Ellipse { centre: [0.0, 0.0], rx: rc, ry: rc * e }, s.pick(0.07, 0.10)),
        ],
        points: {
            let mut p = pair("grasp_hat", [0.5 * (rb + rc), 0.0]).to_vec();
            p.extend([("hang", [0.0, 0.0]), ("place", [0.0, 0.0])]);
            p
        },
        lines: Vec::new(),
    }
}

fn beanie<R: rand::Rng>(s: &mut Sizer<'_, R>) -> ObjectTemplate {
    let (hw, h, cuff) = (s.pick(0.20, 0.24) / 2.0, s.pick(0.22, 0.28), s.pick(0.06, 0.08));
    let (top, bot) = (-h / 2.0, h / 2.0);
    let mut outline = vec![[hw, bot], [-hw, bot], [-hw, top + hw]];
    for i in 1..8 {
        let t = std::f64::consts::PI * (1.0 - f64::from(i) / 8.0);
        outline.push([hw * t.cos(), top + hw - hw * t.sin()]);
    }
    outline.push([hw, top + hw]);
    // Folded in half by both arms: the right edge taken at the cuff's corner and where the
    // crown's curve begins, laid on the same points of the left edge.
    let inset = 0.03;
    let mut points = pair("grasp_hat", [hw * 0.5, bot - cuff / 2.0]).to_vec();
    for y in [bot - inset, top + hw] {
        points.extend([("pick", [hw - inset, y]), ("place", [-hw + inset, y])]);
    }
    ObjectTemplate {
        category: "cloth_hat",
        parts: vec![
            main_part(Shape::Polygon(outline), s.pick(0.005, 0.01)),
            accent(rect(-hw, bot - cuff, hw, bot), 0.012),
        ],
        points,
        lines: Vec::new(),
    }
}

fn mask<R: rand::Rng>(s: &mut Sizer<'_, R>) -> ObjectTemplate {
    let (hw, hh, reach) = (s.pick(0.17, 0.19) / 2.0, s.pick(0.09, 0.10) / 2.0, s.pick(0.05, 0.065));
    let lw = s.pick(0.006, 0.008);
    let loop_right: Vec<[f64; 2]> = (0..=10)
        .map(|i| {
            let t = -std::f64::consts::FRAC_PI_2 + std::f64::consts::PI * f64::from(i) / 10.0;
            [hw - 0.005 + reach * t.cos(), (hh - 0.012) * t.sin()]
        })
        .collect();
    let loop_left = loop_right.iter().map(|&p| m(p)).collect();
    let mut points = pair("grasp_strap", [hw - 0.005 + reach, 0.0]).to_vec();
    points.extend([("place", [0.0, 0.0]), ("hang", [0.0, -hh + 0.015])]);
    ObjectTemplate {
        category: "mask",
        parts: vec![
            accent(Shape::Stroke { points: loop_right, width: lw }, 0.003),
            accent(Shape::Stroke { points: loop_left, width: lw }, 0.003),
            main_part(rect(-hw, -hh, hw, hh), s.pick(0.008, 0.015)),
        ],
        points,
        lines: Vec::new(),
    }
}

fn socks<R: rand::Rng>(s: &mut Sizer<'_, R>) -> ObjectTemplate {
    let (tw, leg, foot, gap) = (s.pick(0.08, 0.09), s.pick(0.18, 0.22), s.pick(0.12, 0.15), s.pick(0.02, 0.04));
    let total_w = 2.0 * (tw + foot) + gap;
    let top = -(leg + tw) / 2.0;
    let mut parts = Vec::new();
    let mut points = Vec::new();
    for (k, x0) in [(0, -total_w / 2.0), (1, -total_w / 2.0 + tw + foot + gap)] {
        let sock = vec![
            [x0, top],
            [x0 + tw, top],
            [x0 + tw, top + leg],
            [x0 + tw + foot - 0.03, top + leg],
            [x0 + tw + foot, top + leg + tw * 0.5],
            [x0 + tw + foot - 0.03, top + leg + tw],
            [x0, top + leg + tw],
        ];
        parts.push(main_part(Shape::Polygon(sock), s.pick(0.003, 0.005)));
        parts.push(accent(rect(x0, top, x0 + tw, top + 0.04), 0.006));
        let toe = [x0 + tw + foot - 0.03, top + leg + tw * 0.5];
        points.push(("roll", toe));
        // The right sock is carried by both arms, at its cuff and its heel, and laid on the
        // same points of the left one (held at one end, the other end dangles and lands
        // askew; held at the cuff and the toe, the heel sags and the leg lands diagonally).
        let prompt = if k == 1 { "pick" } else { "place" };
        points.extend([(prompt, [x0 + tw / 2.0, top + 0.03]), (prompt, [x0 + tw / 2.0, top + leg + tw / 2.0])]);
    }
    ObjectTemplate { category: "socks", parts, points, lines: Vec::new() }
}

fn tie<R: rand::Rng>(s: &mut Sizer<'_, R>) -> ObjectTemplate {
    let (l, nw, bw) = (s.pick(0.50, 0.60), s.pick(0.03, 0.035), s.pick(0.075, 0.09));
    let (top, bot, tip) = (-l / 2.0, l / 2.0, 0.045);
    let outline = vec![
        [0.0, top - 0.015],
        [nw / 2.0, top],
        [bw / 2.0, bot - tip],
        [0.0, bot],
        [-bw / 2.0, bot - tip],
        [-nw / 2.0, top],
    ];
    ObjectTemplate {
        category: "tie",
        parts: vec![main_part(Shape::Polygon(outline), s.pick(0.003, 0.005))],
        points: vec![("roll", [0.0, bot - 0.05]), ("pick", [0.0, 0.0]), ("hang", [0.0, 0.0])],
        lines: Vec::new(),
    }
}

/// Build the template of a category, or `None` for a category outside AGDDO15.
pub fn build<R: rand::Rng>(category: &str, s: &mut Sizer<'_, R>) -> Option<ObjectTemplate> {
    let t = match category {
        "short_T-shirt" => top_with_sleeves(s, "short_T-shirt", (0.55, 0.68), (0.12, 0.18), (25.0, 35.0), (0.0, 0.02)),
        "long_T-shirt" => top_with_sleeves(s, "long_T-shirt", (0.58, 0.70), (0.42, 0.52), (58.0, 66.0), (0.0, 0.02)),
        "dress" => top_with_sleeves(s, "dress", (0.80, 0.95), (0.08, 0.12), (22.0, 30.0), (0.08, 0.14)),
        "cloth_sleeveless" => sleeveless(s),
        "pants" => trousers(s, "pants", false),
        "shorts" => trousers(s, "shorts", true),
        "towel" => sheet(s, "towel", (0.50, 0.70), (0.32, 0.48)),
        "curtains" => sheet(s, "curtains", (0.60, 0.80), (0.50, 0.68)),
        "tissue" => tissue(s),
        "bag" => bag(s),
        "hat" => brimmed_hat(s),
        "cloth_hat" => beanie(s),
        "mask" => mask(s),
        "socks" => socks(s),
        "tie" => tie(s),
        _ => return None,
    };
    Some(recentred(t))
}

/// The template of a category with every parameter at the middle of its range.
pub fn nominal(category: &str) -> Option<ObjectTemplate> {
    build::<rand_chacha::ChaCha8Rng>(category, &mut Sizer::Nominal)
}

/// Shift so that the bounds are centred on the origin.
fn recentred(mut t: ObjectTemplate) -> ObjectTemplate {
    let b = t.bounds();
    let c = [0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3])];
    let shift = |p: &mut [f64; 2]| {
        p[0] -= c[0];
        p[1] -= c[1];
    };
    for part in &mut t.parts {
        match &mut part.shape {
            Shape::Polygon(v) | Shape::Stroke { points: v, .. } => v.iter_mut().for_each(shift),
            Shape::Ellipse { centre, .. } => shift(centre),
        }
    }
    t.points.iter_mut().for_each(|(_, p)| shift(p));
    t.lines.iter_mut().for_each(|(_, l)| l.iter_mut().for_each(shift));
    t
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::vocab::{AGDDO15_AFFORDANCES, AGDDO15_CATEGORIES};

    #[test]
    fn every_category_has_points_on_the_object_with_known_affordances() {
        for c in AGDDO15_CATEGORIES {
            let t = nominal(c).unwrap();
            assert!(!t.points.is_empty(), "{c}");
            for (a, p) in &t.points {
                assert!(AGDDO15_AFFORDANCES.contains(a), "{c}: {a}");
                let b = t.bounds();
                assert!(
                    p[0] >= b[0] && p[0] <= b[2] && p[1] >= b[1] && p[1] <= b[3],
                    "{c}: {a} at {p:?} outside {b:?}"
                );
            }
            // Points that are grasped lie on the cloth.
            for (a, p) in t.points.iter().filter(|(a, _)| a.starts_with("grasp") || *a == "pick") {
                assert!(t.part_at(*p).is_some(), "{c}: {a} at {p:?} is off the object");
            }
        }
    }

    #[test]
    fn a_long_trouser_leg_is_picked_near_its_outer_hem_corner_on_the_cloth() {
        let t = nominal("pants").unwrap();
        let b = t.bounds();
        // The pick nearest the hem (largest y): within 5 cm of the outer side, at the hem, and
        // on the leg.
        let hem = t.points.iter().filter(|(a, _)| *a == "pick").map(|(_, p)| *p).max_by(|p, q| p[1].total_cmp(&q[1]));
        let hem = hem.unwrap();
        assert!(b[2] - hem[0] <= 0.05, "the hem's pick at {hem:?} is {:.3} m in from the outer side", b[2] - hem[0]);
        assert!(b[3] - hem[1] <= 0.055, "{hem:?}");
        assert!(t.part_at(hem).is_some(), "{hem:?} is off the leg");
    }

    #[test]
    fn pick_right_place_left() {
        for c in AGDDO15_CATEGORIES {
            let t = nominal(c).unwrap();
            let mean_x = |name: &str| {
                let xs: Vec<f64> = t.points.iter().filter(|(a, _)| *a == name).map(|(_, p)| p[0]).collect();
                (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
            };
            if let (Some(pick), Some(place)) = (mean_x("pick"), mean_x("place")) {
                assert!(pick > place, "{c}: pick at x {pick} is not right of place at {place}");
            }
        }
    }
}
