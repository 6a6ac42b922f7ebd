//! One scene of the simulated cell, as the physics world (`robots/world`) loads it: the
//! category's template at real size (or scaled where a full-size object exceeds the arms'
//! reach), triangulated into a cloth mesh, placed on the table with a seeded pose, size, look
//! and initial wrinkles, with cloth-like mass, thickness, friction and damping; the table and
//! cloth textures painted the way the synthetic views paint them (so the heuristic and learned
//! plugins see what they were made for); the camera, the arm bases, the grippers, the rail
//! and, for tissues, the box; the physics settings; and the keys of the command plane.

use super::cell::{CellLayout, object_to_world};
use super::mesh::{ClothMesh, MeshError, triangulate};
use crate::geometry::{HookSpec, RailSpec};
use crate::synth::render::{self, Look};
use crate::synth::templates::{self, ObjectTemplate, Role, Shape};
use crate::{Intrinsics, vocab::AGDDO15_CATEGORIES};
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Schema id of scene files.
pub const SCENE_SCHEMA: &str = "agdo.world-scene/1";
/// Files of a scene directory.
pub const SCENE_FILE: &str = "scene.json";
pub const CLOTH_TEXTURE_FILE: &str = "cloth.png";
pub const TABLE_TEXTURE_FILE: &str = "table.png";
pub const CALIBRATION_FILE: &str = "calibration.yaml";

/// Why a scene could not be built or written.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("unknown category `{0}`; known: {known}", known = AGDDO15_CATEGORIES.join(", "))]
    UnknownCategory(String),
    #[error(transparent)]
    Mesh(#[from] MeshError),
    #[error("scale {0} must lie in (0.2, 1]")]
    Scale(f64),
    #[error("writing {path}: {reason}")]
    Write { path: String, reason: String },
    #[error("scene {path}: {reason}")]
    Read { path: String, reason: String },
}

/// How a category's cloth is made.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClothMaterial {
    /// Grid spacing of the mesh (m).
    pub spacing: f64,
    /// Mass per area (kg/m^2): about 0.15 for a T-shirt, 0.4 for a towel.
    pub areal_density: f64,
    /// Thickness of one layer (m); the contact radius is half of it.
    pub thickness: f64,
    /// Sliding friction against the table, itself and the rail.
    pub friction: f64,
    /// Damping of the edge constraints.
    pub damping: f64,
    /// Friction of the cloth on the Franka Hand's fingertip pads: what a pinch holds per
    /// newton of squeeze and pad face.
    pub grip_friction: f64,
}

impl ClothMaterial {
    /// The material of a category's object.
    pub fn of(category: &str) -> Self {
        // Pad friction: terry cloth and knits grip best, denim and felt less, a silk tie and
        // paper tissue least (fabric on rubber-like pads: about 0.3 to 0.8).
        let m = |spacing, areal_density, thickness, grip_friction| Self {
            spacing,
            areal_density,
            thickness,
            friction: 0.8,
            damping: 0.01,
            grip_friction,
        };
        match category {
            "towel" => m(0.03, 0.40, 0.003, 0.8),
            "curtains" => m(0.035, 0.25, 0.002, 0.5),
            "pants" | "shorts" => m(0.03, 0.28, 0.0025, 0.5),
            "short_T-shirt" | "long_T-shirt" | "dress" | "cloth_sleeveless" => m(0.03, 0.16, 0.002, 0.6),
            "socks" => m(0.016, 0.30, 0.003, 0.7),
            "tie" => m(0.014, 0.25, 0.002, 0.3),
            "mask" => m(0.012, 0.20, 0.002, 0.5),
            "cloth_hat" => m(0.02, 0.30, 0.003, 0.6),
            "hat" => m(0.025, 0.35, 0.003, 0.5),
            "bag" => m(0.025, 0.40, 0.003, 0.5),
            "tissue" => m(0.012, 0.03, 0.001, 0.4),
            _ => m(0.03, 0.2, 0.002, 0.5),
        }
    }
}

/// What varies between scenes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneOptions {
    pub seed: u64,
    /// Draw size, pose, look and wrinkles from the seed; otherwise nominal size, no yaw, no
    /// wrinkles, and only the look from the seed.
    pub randomise: bool,
    /// Scale of the object; `None` is full size where it fits the arms' reach.
    pub scale: Option<f64>,
}

/// The command-plane keys the world uses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorldKeys {
    pub prefix: String,
    pub rig: String,
    /// Key of the camera frames (`agdo.rgbd/1`).
    pub camera: String,
}

impl WorldKeys {
    pub fn new(prefix: &str, rig: &str) -> Self {
        Self { prefix: prefix.to_owned(), rig: rig.to_owned(), camera: format!("{prefix}/{rig}/camera/rgbd") }
    }
    /// Queryable of the world's state (cloth vertices, grippers, settled flag).
    pub fn state(&self) -> String {
        format!("{}/{}/world/state", self.prefix, self.rig)
    }
    /// Queryable that closes a gripper in the world and answers what it caught.
    pub fn grasp(&self, arm: crate::Arm) -> String {
        format!("{}/{}/world/grasp/{arm}", self.prefix, self.rig)
    }
    /// Queryable that advances a lockstep world to a simulated time (the simulated cell's
    /// one clock): the arms' poses and closing grippers in, what it caught and framed out.
    pub fn step(&self) -> String {
        format!("{}/{}/world/step", self.prefix, self.rig)
    }
    /// Liveliness token of the world.
    pub fn alive(&self) -> String {
        format!("{}/{}/world/alive", self.prefix, self.rig)
    }
}

/// The cloth of a scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClothScene {
    /// Rest shape, object coordinates (flat, real size after scaling).
    pub rest: Vec<[f64; 2]>,
    /// Initial vertex positions in the world (with the seeded wrinkles).
    pub vertices: Vec<[f64; 3]>,
    pub triangles: Vec<[u32; 3]>,
    pub texcoords: Vec<[f64; 2]>,
    pub texture: String,
    pub material: ClothMaterial,
    pub mass_kg: f64,
    /// Vertices held in place until the cloth is pulled `release_after_m` (a tissue in its box).
    pub tucked: Vec<u32>,
    pub release_after_m: f64,
}

/// Where the object lies and its named lines and points, in the world.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectPlacement {
    pub centre: [f64; 2],
    pub yaw: f64,
    pub scale: f64,
    /// Fold lines of the template (`vertical_centre`, `horizontal_centre`, ...), object
    /// coordinates.
    pub lines: BTreeMap<String, [[f64; 2]; 2]>,
    /// Bounds of the template, object coordinates.
    pub bounds: [f64; 4],
    /// Annotated interaction points, world x, y.
    pub points: Vec<(String, [f64; 2])>,
}

/// A rigid box on the table (the tissue box).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BoxFixture {
    pub centre: [f64; 3],
    pub half_size: [f64; 3],
    pub yaw: f64,
    pub rgba: [f64; 4],
}

/// The hand the world models: a Franka Hand, its fingers closing along the hand's y axis.
///
/// Geometry of the standard Franka Hand fingers (Franka's MJCF/URDF as franky-sim ships it:
/// fingertip pad boxes 17 mm wide, 17 mm high, the finger 8 mm thick; the TCP 103.4 mm from
/// the flange, 8 mm above the fingertips' lower edge), its 80 mm stroke and 70 N continuous
/// grasp force (140 N peak). A vertex is caught when it lies within `pad_half_width` across
/// the pads, within the opening along them, and in height between the fingertips' lower edge
/// (less one cloth layer, the layer the fingertips press on and drag together as they close)
/// and the pads' top; see `robots/world/agdo_world/physics.py`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GripperScene {
    /// The hand model; the world refuses one it does not know.
    pub model: String,
    /// Half extent of a fingertip pad across the hand's x axis (m).
    pub pad_half_width: f64,
    /// Half the thickness of a finger along the closing axis (m).
    pub finger_half_thickness: f64,
    /// How far the fingertips' lower edge lies below the TCP (m).
    pub tip_below_tcp: f64,
    /// How far the pads' top lies above the TCP (m).
    pub pad_top_above_tcp: f64,
    /// Full stroke (m).
    pub max_width: f64,
    /// Continuous grasp force the hand can hold (N).
    pub force_continuous_n: f64,
    /// Squeeze of a grasp whose command names none (N): what the planner commands.
    pub grasp_force_n: f64,
    /// Most cloth vertices one gripper holds.
    pub max_held: u32,
}

/// The name of the Franka Hand model.
pub const FRANKA_HAND: &str = "franka_hand";
/// The Franka Hand's fingertips' lower edge below its TCP (m).
pub const FINGERTIP_BELOW_TCP: f64 = 0.008;

impl GripperScene {
    /// The Franka Hand with its standard fingers.
    pub fn franka_hand() -> Self {
        Self {
            model: FRANKA_HAND.into(),
            pad_half_width: 0.0085,
            finger_half_thickness: 0.004,
            tip_below_tcp: FINGERTIP_BELOW_TCP,
            pad_top_above_tcp: 0.009,
            max_width: 0.08,
            force_continuous_n: 70.0,
            grasp_force_n: 20.0,
            max_held: 8,
        }
    }
}

/// How the camera's picture varies from scene to scene: auto exposure and white balance as
/// they settle differently, and the room's light (with shadows).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraLook {
    /// Gain on all channels (1 = nominal exposure).
    pub exposure: f64,
    /// Gains on red, green, blue (white balance).
    pub white_balance: [f64; 3],
    /// Where the key light stands, world frame; it points at the table centre and casts shadows.
    pub light_position: [f64; 3],
    /// Brightness of the key light (diffuse, 0 to 1).
    pub light_diffuse: f64,
}

/// A rigid object on the table that is not the one to organize (a mug, a box).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Distractor {
    /// `box` (half sizes x, y, z) or `cylinder` (radius, radius, half height).
    pub shape: DistractorShape,
    pub centre: [f64; 3],
    pub half_size: [f64; 3],
    pub yaw: f64,
    pub rgba: [f64; 4],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DistractorShape {
    Box,
    Cylinder,
}

/// Physics and camera settings of the world.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PhysicsScene {
    pub timestep: f64,
    pub iterations: u32,
    pub tolerance: f64,
    /// The cloth is settled when its fastest vertex is slower than this (m/s) ...
    pub settle_speed: f64,
    /// ... for this long (s).
    pub settle_time: f64,
    /// Fastest a gripper holding cloth moves in the world (m/s).
    pub carry_speed: f64,
    /// Frames published per second of wall time.
    pub camera_rate_hz: f64,
    /// The depth camera's noise model: RMS error `z^2 * subpixel / (f * baseline)` (Intel's
    /// D400 figure), with `f = 0.5 * depth_width / tan(depth_hfov / 2)` pixels: a D435 at
    /// 848 px, 87 degrees, 0.08 subpixel and 50 mm baseline gives 4.7 mm at 1.15 m.
    pub depth_subpixel: f64,
    pub depth_baseline_m: f64,
    pub depth_width_px: f64,
    pub depth_hfov_deg: f64,
    /// A depth pixel is missing where the surface is steeper than this to the view (degrees),
    /// and in the band beside a depth step that one imager cannot see.
    pub depth_max_slope_deg: f64,
}

impl PhysicsScene {
    /// RMS depth error at distance `z` (m) of the depth camera modelled.
    pub fn depth_rms(&self, z: f64) -> f64 {
        let f = 0.5 * self.depth_width_px / (0.5 * self.depth_hfov_deg.to_radians()).tan();
        z * z * self.depth_subpixel / (f * self.depth_baseline_m)
    }
}

impl Default for PhysicsScene {
    fn default() -> Self {
        Self {
            timestep: 0.003,
            iterations: 40,
            tolerance: 1e-5,
            settle_speed: 0.01,
            settle_time: 0.2,
            carry_speed: 0.3,
            camera_rate_hz: 4.0,
            depth_subpixel: 0.08,
            depth_baseline_m: 0.05,
            depth_width_px: 848.0,
            depth_hfov_deg: 87.0,
            depth_max_slope_deg: 75.0,
        }
    }
}

/// Everything the world needs to build and run one scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorldScene {
    pub schema: String,
    pub category: String,
    pub seed: u64,
    pub keys: WorldKeys,
    pub table_z: f64,
    pub table_centre: [f64; 2],
    pub table_size: [f64; 2],
    pub table_texture: String,
    pub cloth: ClothScene,
    pub object: ObjectPlacement,
    pub camera_position: [f64; 3],
    /// Optical frame orientation (x, y, z, w): x right, y down, z forward.
    pub camera_quaternion: [f64; 4],
    pub intrinsics: Intrinsics,
    pub left_base: [f64; 3],
    pub right_base: [f64; 3],
    pub gripper: GripperScene,
    pub rails: Vec<RailSpec>,
    pub hooks: Vec<HookSpec>,
    pub tissue_box: Option<BoxFixture>,
    /// Other things on the table (with `randomise`), away from the object.
    pub distractors: Vec<Distractor>,
    pub camera_look: CameraLook,
    pub physics: PhysicsScene,
}

impl WorldScene {
    /// The object's template as placed, for scoring.
    pub fn placed_template(&self) -> crate::score::PlacedTemplate<'_> {
        let box_top = self.tissue_box.map(|b| {
            let r = b.half_size[0].hypot(b.half_size[1]);
            (b.centre[2] + b.half_size[2], [b.centre[0] - r, b.centre[1] - r, b.centre[0] + r, b.centre[1] + r])
        });
        crate::score::PlacedTemplate {
            rest: &self.cloth.rest,
            triangles: &self.cloth.triangles,
            lines: &self.object.lines,
            bounds: self.object.bounds,
            centre: self.object.centre,
            yaw: self.object.yaw,
            table_z: self.table_z,
            box_top,
        }
    }
}

/// A built scene: its description and its textures.
pub struct BuiltScene {
    pub scene: WorldScene,
    pub mesh: ClothMesh,
    pub cloth_texture: image::RgbImage,
    pub table_texture: image::RgbImage,
    pub layout: CellLayout,
}

/// Whether a category's full-size object fits the reach of the cell's arm pair: the
/// front-to-back extent (image height) must stay within about 0.66 m.
pub fn full_size_fits(category: &str) -> bool {
    !matches!(category, "pants" | "dress")
}

/// Scale of a category's object when none is asked for: 1, or what brings the longest
/// objects within reach (about child size).
pub fn default_scale(category: &str) -> f64 {
    if full_size_fits(category) { 1.0 } else { 0.7 }
}

/// How far from its nearer arm base (in the table plane) a top-down grasp may lie: the FR3's
/// 0.855 m reach from its shoulder, 0.333 m above the base, leaves about 0.79 m at table
/// height, less a margin for grasp refinement and the place targets near the edges.
pub const REACH_PLANAR_M: f64 = 0.76;

/// How far a randomised object of `category` may reach: its nominal object's farthest point
/// (at `scale`, square and centred), or `REACH_PLANAR_M` where that is farther.
pub fn reach_limit(category: &str, layout: &CellLayout, scale: f64) -> f64 {
    let Some(nominal) = templates::nominal(category) else { return REACH_PLANAR_M };
    let nominal = scaled(nominal, scale);
    let b = nominal.bounds();
    let cx = layout.object_centre[0].max(layout.near_edge + (b[3] - b[1]) / 2.0).min(layout.object_centre[0] + 0.1);
    farthest_reach(&nominal, layout, [cx, layout.object_centre[1]], 0.0).max(REACH_PLANAR_M)
}

/// The largest distance from any outline point of `t` (laid at `centre`, `yaw`) to the nearer
/// of the two arm bases, in the table plane.
fn farthest_reach(t: &ObjectTemplate, layout: &CellLayout, centre: [f64; 2], yaw: f64) -> f64 {
    let bases = [layout.left_base, layout.right_base];
    let mut far: f64 = 0.0;
    let mut visit = |p: [f64; 2]| {
        let w = object_to_world(p, centre, yaw);
        let d = bases.iter().map(|b| (w[0] - b[0]).hypot(w[1] - b[1])).fold(f64::INFINITY, f64::min);
        far = far.max(d);
    };
    for part in &t.parts {
        match &part.shape {
            Shape::Polygon(v) => v.iter().copied().for_each(&mut visit),
            Shape::Stroke { points, width } => {
                let h = width / 2.0;
                for p in points {
                    for d in [[-h, -h], [-h, h], [h, -h], [h, h]] {
                        visit([p[0] + d[0], p[1] + d[1]]);
                    }
                }
            }
            Shape::Ellipse { centre: c, rx, ry } => {
                for p in [[c[0] - rx, c[1]], [c[0] + rx, c[1]], [c[0], c[1] - ry], [c[0], c[1] + ry]] {
                    visit(p);
                }
            }
        }
    }
    far
}

fn scaled(mut t: ObjectTemplate, k: f64) -> ObjectTemplate {
    let s = |p: &mut [f64; 2]| {
        p[0] *= k;
        p[1] *= k;
    };
    for part in &mut t.parts {
        match &mut part.shape {
            Shape::Polygon(v) => v.iter_mut().for_each(s),
            Shape::Stroke { points, width } => {
                points.iter_mut().for_each(s);
                *width *= k;
            }
            Shape::Ellipse { centre, rx, ry } => {
                s(centre);
                *rx *= k;
                *ry *= k;
            }
        }
    }
    t.points.iter_mut().for_each(|(_, p)| s(p));
    t.lines.iter_mut().for_each(|(_, l)| l.iter_mut().for_each(s));
    t
}

/// The template the cloth is meshed from: thin strokes (mask loops) widened to what the grid
/// resolves, and for a tissue only the sheet (the box is a rigid fixture).
fn cloth_template(t: &ObjectTemplate, spacing: f64) -> ObjectTemplate {
    let mut c = t.clone();
    if t.category == "tissue" {
        c.parts.retain(|p| p.role == Role::White);
    }
    for part in &mut c.parts {
        if let Shape::Stroke { width, .. } = &mut part.shape {
            *width = width.max(1.6 * spacing);
        }
    }
    c
}

fn scene_rng(seed: u64, category: &str) -> rand_chacha::ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    for (i, b) in category.bytes().take(16).enumerate() {
        key[8 + i] = b;
    }
    key[24..].copy_from_slice(b"agdoworl");
    rand_chacha::ChaCha8Rng::from_seed(key)
}

/// Build the scene of `category` in `layout`.
pub fn build(
    category: &str,
    layout: &CellLayout,
    keys: WorldKeys,
    options: SceneOptions,
) -> Result<BuiltScene, SceneError> {
    if !AGDDO15_CATEGORIES.contains(&category) {
        return Err(SceneError::UnknownCategory(category.to_owned()));
    }
    let mut rng = scene_rng(options.seed, category);
    let template = if options.randomise {
        templates::build(category, &mut templates::Sizer::Random(&mut rng))
    } else {
        templates::nominal(category)
    }
    .ok_or_else(|| SceneError::UnknownCategory(category.to_owned()))?;
    let scale = options.scale.unwrap_or_else(|| default_scale(category));
    if !(scale > 0.2 && scale <= 1.0) {
        return Err(SceneError::Scale(scale));
    }
    let template = scaled(template, scale);
    let material = ClothMaterial::of(category);
    let b = template.bounds();
    let look = render::random_look(&mut rng, (b[2] - b[0]).max(b[3] - b[1]));
    let (yaw, offset) = if options.randomise {
        (rng.random_range(-12.0f64..12.0).to_radians(), [rng.random_range(-0.03..0.03), rng.random_range(-0.04..0.04)])
    } else {
        (0.0, [0.0, 0.0])
    };
    // Long objects lie farther out, so that their near end stays out of the arms' inner
    // dead zone (an FR3 cannot fold its elbow enough to reach top-down within about 0.27 m of
    // its base at table height).
    let place = |t: &ObjectTemplate, offset: [f64; 2]| {
        let b = t.bounds();
        let front_back = b[3] - b[1];
        let cx = layout.object_centre[0].max(layout.near_edge + front_back / 2.0).min(layout.object_centre[0] + 0.1);
        [cx + offset[0], layout.object_centre[1] + offset[1]]
    };
    let mut centre = place(&template, offset);
    let (mut template, mut yaw, mut shrink) = (template, yaw, 1.0);
    // A randomised object (unless a scale was asked for) reaches no farther from the arms than
    // the nominal one of its category, or than `REACH_PLANAR_M` where that is farther: one
    // that would is laid square and centred, then shrunk until it fits, as an operator lays a
    // garment within the arms' reach.
    let limit = reach_limit(category, layout, scale);
    if options.randomise && options.scale.is_none() && farthest_reach(&template, layout, centre, yaw) > limit {
        yaw = 0.0;
        centre = place(&template, [0.0, 0.0]);
        while farthest_reach(&template, layout, centre, yaw) > limit && shrink > 0.5 {
            shrink *= 0.97;
            template = scaled(template, 0.97);
            centre = place(&template, [0.0, 0.0]);
        }
        tracing::debug!(category, shrink, "object laid within the arms' reach");
    }
    let mesh = triangulate(&cloth_template(&template, material.spacing), material.spacing)?;
    let to_world = |p: [f64; 2]| object_to_world(p, centre, yaw);
    let radius = material.thickness / 2.0;
    // A tissue lies on its box; everything else on the table.
    let tissue_box = (category == "tissue").then(|| {
        let part = &template.parts[0];
        let pb = part.shape.bounds();
        let c = to_world([0.5 * (pb[0] + pb[2]), 0.5 * (pb[1] + pb[3])]);
        BoxFixture {
            centre: [c[0], c[1], layout.table_z + part.height_m / 2.0],
            // Object x is world -y and object y is world -x at yaw 0.
            half_size: [(pb[3] - pb[1]) / 2.0, (pb[2] - pb[0]) / 2.0, part.height_m / 2.0],
            yaw,
            rgba: [look.main[0] as f64 / 255.0, look.main[1] as f64 / 255.0, look.main[2] as f64 / 255.0, 1.0],
        }
    });
    let box_top = tissue_box.map(|bx| bx.centre[2] + bx.half_size[2]);
    let box_contains =
        |p: [f64; 2]| template.parts.first().is_some_and(|part| category == "tissue" && part.shape.contains(p));
    let wrinkles = if options.randomise { look.wrinkles.clone() } else { Vec::new() };
    let vertices: Vec<[f64; 3]> = mesh
        .vertices
        .iter()
        .map(|&p| {
            let w = to_world(p);
            let base = match box_top {
                Some(top) if box_contains(p) => top,
                _ => layout.table_z,
            };
            // A wrinkle is a ridge of cloth lifted along a line; it sags into folds when the
            // world settles the cloth.
            let lift: f64 = wrinkles
                .iter()
                .map(|&(c, n, amp, width)| {
                    let d = (p[0] - c[0]) * n[0] + (p[1] - c[1]) * n[1];
                    amp * 0.6 * (-d * d / (2.0 * width * width)).exp()
                })
                .sum();
            [w[0], w[1], base + radius + 0.0005 + lift]
        })
        .collect();
    let tucked: Vec<u32> = if category == "tissue" {
        // The sheet's end inside the box's slot: the part over the box, away from the tip.
        mesh.vertices
            .iter()
            .enumerate()
            .filter(|(_, p)| box_contains(**p) && p[1] > template.parts[0].shape.bounds()[1] + 0.01)
            .map(|(i, _)| i as u32)
            .collect()
    } else {
        Vec::new()
    };
    let cloth = ClothScene {
        rest: mesh.vertices.clone(),
        vertices,
        triangles: mesh.triangles.clone(),
        texcoords: mesh.texcoords.clone(),
        texture: CLOTH_TEXTURE_FILE.into(),
        material,
        mass_kg: mesh.area() * material.areal_density,
        tucked,
        release_after_m: 0.03,
    };
    let mut lines = BTreeMap::new();
    for name in ["vertical_centre", "horizontal_centre"].into_iter().chain(template.lines.iter().map(|(n, _)| *n)) {
        if let Some(line) = template.fold_line(name) {
            lines.insert(name.to_owned(), line);
        }
    }
    let placement = ObjectPlacement {
        centre,
        yaw,
        scale: scale * shrink,
        lines,
        bounds: template.bounds(),
        points: template.points.iter().map(|(a, p)| ((*a).to_owned(), to_world(*p))).collect(),
    };
    // The camera's look and the room's light vary with every seed; distractors only in
    // randomised scenes (drawn last, so that they change nothing else of the scene).
    let camera_look = random_camera_look(&mut rng, layout);
    let footprint: Vec<[f64; 2]> = cloth.vertices.iter().map(|v| [v[0], v[1]]).collect();
    let distractors = if options.randomise {
        place_distractors(&mut rng, layout, &footprint, tissue_box.as_ref())
    } else {
        Vec::new()
    };
    let cloth_texture = render::paint_texture(&template, &look, mesh.bounds, 700.0);
    let table_texture = render::paint_table(&look.table, layout.table_size, 400.0);
    let scene = WorldScene {
        schema: SCENE_SCHEMA.into(),
        category: category.to_owned(),
        seed: options.seed,
        keys,
        table_z: layout.table_z,
        table_centre: layout.table_centre,
        table_size: layout.table_size,
        table_texture: TABLE_TEXTURE_FILE.into(),
        cloth,
        object: placement,
        camera_position: layout.camera_position,
        camera_quaternion: super::cell::CAMERA_QUATERNION,
        intrinsics: layout.intrinsics,
        left_base: layout.left_base,
        right_base: layout.right_base,
        gripper: GripperScene::franka_hand(),
        rails: layout.rails.clone(),
        hooks: layout.hooks.clone(),
        tissue_box,
        distractors,
        camera_look,
        physics: PhysicsScene::default(),
    };
    Ok(BuiltScene { scene, mesh, cloth_texture, table_texture, layout: layout.clone() })
}

fn random_camera_look(rng: &mut impl rand::Rng, layout: &CellLayout) -> CameraLook {
    let wb = [rng.random_range(0.92..1.08), 1.0, rng.random_range(0.92..1.08)];
    let azimuth: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let (r, h) = (rng.random_range(0.4..0.9), rng.random_range(1.8..2.4));
    let c = layout.table_centre;
    CameraLook {
        exposure: rng.random_range(0.85..1.15),
        white_balance: wb,
        light_position: [c[0] + r * azimuth.cos(), c[1] + r * azimuth.sin(), layout.table_z + h],
        light_diffuse: rng.random_range(0.45..0.65),
    }
}

/// Clear space between a distractor and the object's cloth, or the tissue box (m).
pub const DISTRACTOR_CLEARANCE: f64 = 0.08;
/// Distractors stand taller than a laid-out object rises (m), as mugs and boxes do.
pub const TALLER_THAN_CLOTH_M: f64 = 0.085;

/// One or two mugs or boxes on the table, inside the camera's view, at least
/// [`DISTRACTOR_CLEARANCE`] from the cloth, and out of the arms' way to the rails; fewer where
/// the object leaves no room. Taller than a laid-out object rises (9 to 12 cm).
fn place_distractors(
    rng: &mut impl rand::Rng,
    layout: &CellLayout,
    cloth: &[[f64; 2]],
    tissue_box: Option<&BoxFixture>,
) -> Vec<Distractor> {
    let want = rng.random_range(1..=2usize);
    let h = layout.camera_height();
    let i = &layout.intrinsics;
    // The view on the table, less a margin: image right is world -y, image down world -x.
    let half_y = (i.ppx.min(f64::from(i.width) - i.ppx) - 30.0) / i.fx * h;
    let half_x = (i.ppy.min(f64::from(i.height) - i.ppy) - 30.0) / i.fy * h;
    let (cx, cy) = (layout.camera_position[0], layout.camera_position[1]);
    let mut out: Vec<Distractor> = Vec::new();
    for _ in 0..200 {
        if out.len() == want {
            break;
        }
        let shape = if rng.random_bool(0.5) { DistractorShape::Box } else { DistractorShape::Cylinder };
        let r = rng.random_range(0.03..0.045);
        // 9 to 12 cm tall: above `TALLER_THAN_CLOTH_M` (the scene test checks it).
        let half_z = rng.random_range(0.045..0.06);
        let p =
            [rng.random_range(cx - half_x + r..cx + half_x - r), rng.random_range(cy - half_y + r..cy + half_y - r)];
        let reach = r * std::f64::consts::SQRT_2 + DISTRACTOR_CLEARANCE;
        let clear_of = |q: &[f64; 2]| (q[0] - p[0]).hypot(q[1] - p[1]) > reach;
        let rails_clear = layout.rails.iter().all(|rail| (rail.y - p[1]).abs() > 0.2);
        let box_clear = tissue_box.is_none_or(|b| {
            (b.centre[0] - p[0]).hypot(b.centre[1] - p[1]) > reach + b.half_size[0].hypot(b.half_size[1])
        });
        let apart = out.iter().all(|d| (d.centre[0] - p[0]).hypot(d.centre[1] - p[1]) > 2.0 * reach);
        if !(cloth.iter().all(clear_of) && rails_clear && box_clear && apart) {
            continue;
        }
        let grey: f64 = rng.random_range(0.2..0.9);
        let tint = [rng.random_range(-0.15..0.15), rng.random_range(-0.15..0.15), rng.random_range(-0.15..0.15)];
        out.push(Distractor {
            shape,
            centre: [p[0], p[1], layout.table_z + half_z],
            half_size: [r, r, half_z],
            yaw: rng.random_range(0.0..std::f64::consts::PI),
            rgba: [
                (grey + tint[0]).clamp(0.0, 1.0),
                (grey + tint[1]).clamp(0.0, 1.0),
                (grey + tint[2]).clamp(0.0, 1.0),
                1.0,
            ],
        });
    }
    out
}

impl BuiltScene {
    /// Write `scene.json`, the textures and the cell's `calibration.yaml` into `dir`.
    pub fn write_dir(&self, dir: &Path) -> Result<(), SceneError> {
        let werr = |p: &Path, e: &dyn std::fmt::Display| SceneError::Write {
            path: p.display().to_string(),
            reason: e.to_string(),
        };
        std::fs::create_dir_all(dir).map_err(|e| werr(dir, &e))?;
        let scene = dir.join(SCENE_FILE);
        let text = serde_json::to_string(&self.scene).map_err(|e| werr(&scene, &e))?;
        std::fs::write(&scene, text).map_err(|e| werr(&scene, &e))?;
        let cloth = dir.join(CLOTH_TEXTURE_FILE);
        self.cloth_texture.save(&cloth).map_err(|e| werr(&cloth, &e))?;
        let table = dir.join(TABLE_TEXTURE_FILE);
        self.table_texture.save(&table).map_err(|e| werr(&table, &e))?;
        let cal = dir.join(CALIBRATION_FILE);
        std::fs::write(&cal, self.layout.calibration_yaml()).map_err(|e| werr(&cal, &e))
    }
}

/// Read a scene file back.
pub fn read_scene(path: &Path) -> Result<WorldScene, SceneError> {
    let rerr = |reason: String| SceneError::Read { path: path.display().to_string(), reason };
    let text = std::fs::read_to_string(path).map_err(|e| rerr(e.to_string()))?;
    let scene: WorldScene = serde_json::from_str(&text).map_err(|e| rerr(e.to_string()))?;
    if scene.schema != SCENE_SCHEMA {
        return Err(rerr(format!("schema `{}`, expected `{SCENE_SCHEMA}`", scene.schema)));
    }
    Ok(scene)
}

/// The look of a scene is drawn from its seed; exposed so a test can check the textures.
pub fn look_of(category: &str, seed: u64, randomise: bool) -> Option<Look> {
    let mut rng = scene_rng(seed, category);
    let t = if randomise {
        templates::build(category, &mut templates::Sizer::Random(&mut rng))?
    } else {
        templates::nominal(category)?
    };
    let b = t.bounds();
    Some(render::random_look(&mut rng, (b[2] - b[0]).max(b[3] - b[1])))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn keys() -> WorldKeys {
        WorldKeys::new("agdo", "sim")
    }

    #[test]
    fn every_category_builds_a_scene_inside_the_view() {
        let layout = CellLayout::default();
        for c in AGDDO15_CATEGORIES {
            let built = build(c, &layout, keys(), SceneOptions { seed: 3, randomise: true, scale: None }).unwrap();
            let s = &built.scene;
            assert_eq!(s.cloth.vertices.len(), s.cloth.rest.len());
            assert!(s.cloth.vertices.len() >= 20, "{c}: {} vertices", s.cloth.vertices.len());
            assert!(s.cloth.mass_kg > 0.0 && s.cloth.mass_kg < 1.0, "{c}: {} kg", s.cloth.mass_kg);
            let cam = &layout;
            for v in &s.cloth.vertices {
                // Inside the image: project with the downward camera.
                let (dx, dy) = (v[0] - cam.camera_position[0], v[1] - cam.camera_position[1]);
                let h = cam.camera_position[2] - v[2];
                let (u, w) =
                    (cam.intrinsics.ppx - dy * cam.intrinsics.fx / h, cam.intrinsics.ppy - dx * cam.intrinsics.fy / h);
                assert!(
                    (0.0..640.0).contains(&u) && (0.0..480.0).contains(&w),
                    "{c}: vertex {v:?} at pixel ({u}, {w})"
                );
            }
            assert_eq!(c == "tissue", s.tissue_box.is_some());
            assert_eq!(c == "tissue", !s.cloth.tucked.is_empty(), "{c}");
            assert!(s.object.lines.contains_key("vertical_centre"));
        }
    }

    #[test]
    fn randomised_scenes_have_distractors_clear_of_the_cloth_and_every_scene_a_seeded_look() {
        let layout = CellLayout::default();
        let mut placed = 0;
        for c in AGDDO15_CATEGORIES {
            for seed in 1..=3 {
                let s = build(c, &layout, keys(), SceneOptions { seed, randomise: true, scale: None }).unwrap().scene;
                assert!(s.distractors.len() <= 2);
                placed += s.distractors.len();
                for d in &s.distractors {
                    let r = d.half_size[0] * std::f64::consts::SQRT_2;
                    let nearest = s
                        .cloth
                        .vertices
                        .iter()
                        .map(|v| (v[0] - d.centre[0]).hypot(v[1] - d.centre[1]))
                        .fold(f64::INFINITY, f64::min);
                    assert!(
                        nearest > r + DISTRACTOR_CLEARANCE,
                        "{c} seed {seed}: a distractor {nearest:.3} m from the cloth"
                    );
                    assert!(2.0 * d.half_size[2] > crate::world::scene::TALLER_THAN_CLOTH_M, "{c}: {d:?}");
                }
                assert!((0.85..=1.15).contains(&s.camera_look.exposure));
                let flat =
                    build(c, &layout, keys(), SceneOptions { seed, randomise: false, scale: None }).unwrap().scene;
                assert!(flat.distractors.is_empty(), "{c}: distractors only with randomise");
            }
        }
        assert!(placed >= 20, "distractors fit beside most objects: {placed} in 45 scenes");
        // The D435 at the table: 4.7 mm RMS, growing with the square of the distance.
        let ph = PhysicsScene::default();
        assert!((ph.depth_rms(1.15) - 0.0047).abs() < 0.0002, "{}", ph.depth_rms(1.15));
        assert!((ph.depth_rms(2.3) / ph.depth_rms(1.15) - 4.0).abs() < 1e-9);
    }

    #[test]
    fn scenes_follow_their_seed() {
        let layout = CellLayout::default();
        let a = build("towel", &layout, keys(), SceneOptions { seed: 1, randomise: true, scale: None }).unwrap();
        let b = build("towel", &layout, keys(), SceneOptions { seed: 1, randomise: true, scale: None }).unwrap();
        let c = build("towel", &layout, keys(), SceneOptions { seed: 2, randomise: true, scale: None }).unwrap();
        assert_eq!(a.scene, b.scene);
        assert_ne!(a.scene.cloth.vertices, c.scene.cloth.vertices);
        let flat = build("towel", &layout, keys(), SceneOptions { seed: 1, randomise: false, scale: None }).unwrap();
        assert!(flat.scene.cloth.vertices.iter().all(|v| (v[2] - flat.scene.cloth.vertices[0][2]).abs() < 1e-12));
        assert_eq!(flat.scene.object.yaw, 0.0);
    }

    #[test]
    fn every_randomised_object_lies_within_the_arms_reach() {
        let layout = CellLayout::default();
        for c in AGDDO15_CATEGORIES {
            for seed in 1..=8 {
                let built = build(c, &layout, keys(), SceneOptions { seed, randomise: true, scale: None }).unwrap();
                let o = &built.scene.object;
                let far = built
                    .scene
                    .cloth
                    .vertices
                    .iter()
                    .map(|v| {
                        [layout.left_base, layout.right_base]
                            .iter()
                            .map(|b| (v[0] - b[0]).hypot(v[1] - b[1]))
                            .fold(f64::INFINITY, f64::min)
                    })
                    .fold(0.0, f64::max);
                let limit = reach_limit(c, &layout, default_scale(c));
                assert!(far <= limit + 0.02, "{c} seed {seed}: a vertex {far:.3} m from its arm, scale {}", o.scale);
            }
        }
    }

    #[test]
    fn long_garments_are_scaled_to_fit_and_others_are_full_size() {
        let layout = CellLayout::default();
        let pants = build("pants", &layout, keys(), SceneOptions { seed: 1, randomise: false, scale: None }).unwrap();
        assert_eq!(pants.scene.object.scale, 0.7);
        let shirt =
            build("short_T-shirt", &layout, keys(), SceneOptions { seed: 1, randomise: false, scale: None }).unwrap();
        assert_eq!(shirt.scene.object.scale, 1.0);
        assert!(build("towel", &layout, keys(), SceneOptions { seed: 1, randomise: false, scale: Some(1.5) }).is_err());
    }

    #[test]
    fn a_scene_round_trips_through_its_directory() {
        let dir = tempfile::tempdir().unwrap();
        let built =
            build("towel", &CellLayout::default(), keys(), SceneOptions { seed: 4, randomise: true, scale: None })
                .unwrap();
        built.write_dir(dir.path()).unwrap();
        let back = read_scene(&dir.path().join(SCENE_FILE)).unwrap();
        assert_eq!(back, built.scene);
        crate::geometry::Calibration::load(&dir.path().join(CALIBRATION_FILE)).unwrap();
        assert!(image::open(dir.path().join(CLOTH_TEXTURE_FILE)).is_ok());
    }
}
