//! Rendering of one synthetic view: a pinhole camera (D435i-like colour intrinsics) above a
//! table plane with a small random tilt, the object's parts coloured with a pattern and shaded
//! by fold wrinkles, the table's texture, and the aligned depth image in metres (table plane,
//! cloth thickness plus wrinkle ridges above it, sensor noise and a few dropouts).

use super::templates::{ObjectTemplate, Role};
use crate::{DepthImage, Intrinsics};
use rand::RngExt;

/// Where the camera and the object are: camera tilt, height, and the object's pose on the table.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub intrinsics: Intrinsics,
    /// Rows of the rotation from table to camera axes (table x right, y down, z up).
    pub tilt: [[f64; 3]; 3],
    /// Height of the camera's optical centre above the table along its axis (metres).
    pub camera_height_m: f64,
    /// Object yaw on the table (radians) and centre in table coordinates (metres).
    pub yaw: f64,
    pub offset: [f64; 2],
}

impl Scene {
    /// Table coordinates of a point at height `h` above the table → pixel.
    pub fn project(&self, table: [f64; 2], h: f64) -> Option<[f64; 2]> {
        let q = [table[0], table[1], -h];
        let r = &self.tilt;
        let p = [
            r[0][0] * q[0] + r[0][1] * q[1] + r[0][2] * q[2],
            r[1][0] * q[0] + r[1][1] * q[1] + r[1][2] * q[2],
            r[2][0] * q[0] + r[2][1] * q[1] + r[2][2] * q[2] + self.camera_height_m,
        ];
        self.intrinsics.project(p)
    }

    /// Object coordinates → table coordinates.
    pub fn object_to_table(&self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.yaw.sin_cos();
        [c * p[0] - s * p[1] + self.offset[0], s * p[0] + c * p[1] + self.offset[1]]
    }

    /// Table coordinates → object coordinates.
    pub fn table_to_object(&self, t: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.yaw.sin_cos();
        let (x, y) = (t[0] - self.offset[0], t[1] - self.offset[1]);
        [c * x + s * y, -s * x + c * y]
    }

    /// Intersect the ray of pixel centre (u, v) with the plane at height `h`: the table point
    /// and the depth along the optical axis.
    fn ray(&self, u: f64, v: f64, h: f64) -> ([f64; 2], f64) {
        let i = &self.intrinsics;
        let d = [(u - i.ppx) / i.fx, (v - i.ppy) / i.fy, 1.0];
        let r = &self.tilt;
        // Table-frame direction and camera centre: R^T d, R^T (0 - c) with c = (0, 0, H).
        let dt = [
            r[0][0] * d[0] + r[1][0] * d[1] + r[2][0] * d[2],
            r[0][1] * d[0] + r[1][1] * d[1] + r[2][1] * d[2],
            r[0][2] * d[0] + r[1][2] * d[1] + r[2][2] * d[2],
        ];
        let ct = [-r[2][0] * self.camera_height_m, -r[2][1] * self.camera_height_m, -r[2][2] * self.camera_height_m];
        let s = (-h - ct[2]) / dt[2];
        ([ct[0] + s * dt[0], ct[1] + s * dt[1]], s)
    }
}

/// A small rotation about the camera's x and y axes.
pub fn tilt_matrix(ax: f64, ay: f64) -> [[f64; 3]; 3] {
    let (sx, cx) = ax.sin_cos();
    let (sy, cy) = ay.sin_cos();
    // Rx * Ry
    [[cy, 0.0, sy], [sx * sy, cx, -sx * cy], [-cx * sy, sx, cx * cy]]
}

/// How the cloth looks.
#[derive(Debug, Clone, PartialEq)]
pub struct Look {
    pub main: [f32; 3],
    pub second: [f32; 3],
    pub accent: [f32; 3],
    pub pattern: Pattern,
    pub table: Table,
    /// Fold ridges in object coordinates: (point on the line, unit normal, height m, width m).
    pub wrinkles: Vec<([f64; 2], [f64; 2], f64, f64)>,
    /// Direction of the light in the table plane.
    pub light: [f64; 2],
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pattern {
    Solid,
    /// Stripes across the unit direction, with the period in metres.
    Stripes {
        dir: [f64; 2],
        period: f64,
    },
    Checks {
        period: f64,
    },
    Dots {
        period: f64,
        radius: f64,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Table {
    pub colour: [f32; 3],
    /// Wood-like grain strength (0 = plain).
    pub grain: f32,
    pub grain_period: f64,
}

fn random_colour<R: rand::Rng>(rng: &mut R) -> [f32; 3] {
    // HSV with moderate saturation and value, to RGB.
    let h: f32 = rng.random_range(0.0..360.0);
    let s: f32 = rng.random_range(0.25..0.9);
    let v: f32 = rng.random_range(0.35..0.95);
    let c = v * s;
    let x = c * (1.0 - ((h / 60.0) % 2.0 - 1.0).abs());
    let (r, g, b) = match (h / 60.0) as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [(r + m) * 255.0, (g + m) * 255.0, (b + m) * 255.0]
}

fn distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Minimum RGB distance between the cloth's main colour and the table.
pub const MIN_CONTRAST: f32 = 90.0;

/// Draw a random look: table, colours with enough contrast to the table, pattern, wrinkles.
pub fn random_look<R: rand::Rng>(rng: &mut R, object_size_m: f64) -> Look {
    const TABLES: [[f32; 3]; 6] = [
        [186.0, 146.0, 104.0],
        [120.0, 84.0, 56.0],
        [222.0, 222.0, 216.0],
        [128.0, 130.0, 136.0],
        [64.0, 108.0, 82.0],
        [200.0, 190.0, 170.0],
    ];
    let base = TABLES[rng.random_range(0..TABLES.len())];
    let jitter: [f32; 3] = std::array::from_fn(|_| rng.random_range(-12.0..12.0));
    let table_colour = std::array::from_fn(|k| (base[k] + jitter[k]).clamp(0.0, 255.0));
    let grain = if rng.random_bool(0.5) { rng.random_range(4.0..14.0) } else { 0.0 };
    let table = Table { colour: table_colour, grain, grain_period: rng.random_range(0.01..0.03) };
    let mut main = random_colour(rng);
    for _ in 0..50 {
        if distance(main, table_colour) >= MIN_CONTRAST {
            break;
        }
        main = random_colour(rng);
    }
    if distance(main, table_colour) < MIN_CONTRAST {
        main = std::array::from_fn(|k| 255.0 - table_colour[k]);
    }
    let mix = |a: [f32; 3], b: [f32; 3], t: f32| -> [f32; 3] { std::array::from_fn(|k| a[k] * (1.0 - t) + b[k] * t) };
    let other = random_colour(rng);
    let second = mix(main, other, rng.random_range(0.25..0.45));
    let accent = mix(main, random_colour(rng), rng.random_range(0.3..0.6));
    let pattern = match rng.random_range(0..4) {
        0 => Pattern::Solid,
        1 => {
            let a: f64 = rng.random_range(0.0..std::f64::consts::PI);
            Pattern::Stripes { dir: [a.cos(), a.sin()], period: rng.random_range(0.015..0.04) }
        }
        2 => Pattern::Checks { period: rng.random_range(0.02..0.05) },
        _ => {
            let period = rng.random_range(0.02..0.04);
            Pattern::Dots { period, radius: period * rng.random_range(0.15..0.3) }
        }
    };
    let n_wrinkles = rng.random_range(2..=5);
    let wrinkles = (0..n_wrinkles)
        .map(|_| {
            let half = object_size_m / 2.0;
            let p = [rng.random_range(-half..half) * 0.7, rng.random_range(-half..half) * 0.7];
            let a: f64 = rng.random_range(0.0..std::f64::consts::PI);
            (p, [a.cos(), a.sin()], rng.random_range(0.003..0.012), rng.random_range(0.008..0.02))
        })
        .collect();
    let la: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    Look { main, second, accent, pattern, table, wrinkles, light: [la.cos(), la.sin()] }
}

fn pattern_weight(pattern: Pattern, p: [f64; 2]) -> f32 {
    match pattern {
        Pattern::Solid => 0.0,
        Pattern::Stripes { dir, period } => {
            let t = (p[0] * dir[0] + p[1] * dir[1]) / period;
            if t.rem_euclid(1.0) < 0.5 { 1.0 } else { 0.0 }
        }
        Pattern::Checks { period } => {
            let (i, j) = ((p[0] / period).floor() as i64, (p[1] / period).floor() as i64);
            if (i + j).rem_euclid(2) == 0 { 1.0 } else { 0.0 }
        }
        Pattern::Dots { period, radius } => {
            let (dx, dy) = ((p[0] / period).rem_euclid(1.0) - 0.5, (p[1] / period).rem_euclid(1.0) - 0.5);
            if (dx * dx + dy * dy).sqrt() * period < radius { 1.0 } else { 0.0 }
        }
    }
}

/// Wrinkle height (m) and its gradient in object coordinates.
fn wrinkle(look: &Look, p: [f64; 2]) -> (f64, [f64; 2]) {
    let (mut h, mut g) = (0.0, [0.0, 0.0]);
    for &(c, n, amp, width) in &look.wrinkles {
        let d = (p[0] - c[0]) * n[0] + (p[1] - c[1]) * n[1];
        let e = (-d * d / (2.0 * width * width)).exp();
        h += amp * e;
        let dh = -amp * d / (width * width) * e;
        g = [g[0] + dh * n[0], g[1] + dh * n[1]];
    }
    (h, g)
}

/// Colour of a part's fabric at object point `p`, before shading.
pub fn fabric_colour(look: &Look, role: Role, p: [f64; 2]) -> [f32; 3] {
    match role {
        Role::Main => {
            let t = pattern_weight(look.pattern, p);
            std::array::from_fn(|c| look.main[c] * (1.0 - t) + look.second[c] * t)
        }
        Role::Accent => look.accent,
        Role::White => [236.0, 236.0, 230.0],
    }
}

/// Colour of the table at table point `p` (its wood-like grain included).
pub fn table_colour(table: &Table, p: [f64; 2]) -> [f32; 3] {
    let grain = table.grain * ((p[1] / table.grain_period + 3.0 * (p[0] * 7.0).sin()).sin() as f32);
    table.colour.map(|c| c + grain)
}

fn to_rgb(c: [f32; 3]) -> image::Rgb<u8> {
    image::Rgb(c.map(|v| v.round().clamp(0.0, 255.0) as u8))
}

/// The object's fabric painted flat over `bounds` (object coordinates `[min_x, min_y, max_x,
/// max_y]`) at `px_per_m`, row 0 at `min_y`: a texture for a simulated cloth whose texture
/// coordinates map those bounds onto the unit square. Pixels off the object take the colour
/// of the nearest part below them in drawing order, or the main fabric.
pub fn paint_texture(template: &ObjectTemplate, look: &Look, bounds: [f64; 4], px_per_m: f64) -> image::RgbImage {
    let w = (((bounds[2] - bounds[0]) * px_per_m).ceil() as u32).clamp(8, 2048);
    let h = (((bounds[3] - bounds[1]) * px_per_m).ceil() as u32).clamp(8, 2048);
    image::RgbImage::from_fn(w, h, |u, v| {
        let p = [
            bounds[0] + (f64::from(u) + 0.5) / f64::from(w) * (bounds[2] - bounds[0]),
            bounds[1] + (f64::from(v) + 0.5) / f64::from(h) * (bounds[3] - bounds[1]),
        ];
        let role = template.part_at(p).map(|k| template.parts[k].role).unwrap_or(Role::Main);
        to_rgb(fabric_colour(look, role, p))
    })
}

/// The table painted over `size_m` (x, y extents in table coordinates centred on the origin)
/// at `px_per_m`.
pub fn paint_table(table: &Table, size_m: [f64; 2], px_per_m: f64) -> image::RgbImage {
    let w = ((size_m[0] * px_per_m).ceil() as u32).clamp(8, 4096);
    let h = ((size_m[1] * px_per_m).ceil() as u32).clamp(8, 4096);
    image::RgbImage::from_fn(w, h, |u, v| {
        let p = [
            (f64::from(u) + 0.5) / f64::from(w) * size_m[0] - size_m[0] / 2.0,
            (f64::from(v) + 0.5) / f64::from(h) * size_m[1] - size_m[1] / 2.0,
        ];
        to_rgb(table_colour(table, p))
    })
}

/// The rendered view: colour, depth (metres), object mask.
pub struct Rendered {
    pub rgb: image::RgbImage,
    pub depth: DepthImage,
    pub mask: image::GrayImage,
}

/// Depth noise standard deviation (metres) and the fraction of pixels without depth.
pub const DEPTH_NOISE_M: f64 = 0.001;
pub const DEPTH_DROPOUT: f64 = 0.002;

/// Render the object of `template` with `look` into the view of `scene`.
pub fn render<R: rand::Rng>(template: &ObjectTemplate, look: &Look, scene: &Scene, rng: &mut R) -> Rendered {
    let (w, h) = (scene.intrinsics.width, scene.intrinsics.height);
    let mut rgb = image::RgbImage::new(w, h);
    let mut mask = image::GrayImage::new(w, h);
    let mut depth = Vec::with_capacity(w as usize * h as usize);
    let b = template.bounds();
    let (ys, yc) = scene.yaw.sin_cos();
    // Wrinkle gradients are in object axes; the light is in table axes.
    let light_obj = [yc * look.light[0] + ys * look.light[1], -ys * look.light[0] + yc * look.light[1]];
    for v in 0..h {
        for u in 0..w {
            let (table_pt, table_depth) = scene.ray(f64::from(u) + 0.5, f64::from(v) + 0.5, 0.0);
            let obj = scene.table_to_object(table_pt);
            let inside_bounds = obj[0] >= b[0] && obj[0] <= b[2] && obj[1] >= b[1] && obj[1] <= b[3];
            let part = if inside_bounds { template.part_at(obj) } else { None };
            let noise: f32 = rng.random_range(-4.0..4.0);
            let (colour, z) = match part {
                Some(k) => {
                    let part = &template.parts[k];
                    let base = fabric_colour(look, part.role, obj);
                    let (hw, grad) = wrinkle(look, obj);
                    let shade = (1.0 + 0.6 * (grad[0] * light_obj[0] + grad[1] * light_obj[1])).clamp(0.6, 1.4) as f32;
                    mask.put_pixel(u, v, image::Luma([255]));
                    let (_, z) = scene.ray(f64::from(u) + 0.5, f64::from(v) + 0.5, part.height_m + hw);
                    (base.map(|c| c * shade), z)
                }
                None => (table_colour(&look.table, table_pt), table_depth),
            };
            rgb.put_pixel(u, v, image::Rgb(colour.map(|c| (c + noise).round().clamp(0.0, 255.0) as u8)));
            let dropout = rng.random_bool(DEPTH_DROPOUT);
            let n: f64 = gaussian(rng) * DEPTH_NOISE_M;
            depth.push(if dropout { 0.0 } else { (z + n) as f32 });
        }
    }
    let depth = DepthImage { width: w, height: h, data: depth };
    Rendered { rgb, depth, mask }
}

/// A standard normal sample (Box-Muller).
fn gaussian<R: rand::Rng>(rng: &mut R) -> f64 {
    let u1: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}
