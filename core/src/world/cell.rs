//! The simulated cell: a table, two FR3 arms side by side at its near edge facing +x, a
//! D435i-like camera looking straight down from above the table (image right is the robots'
//! right, image down is towards the robots), and a rail at the left edge of the table to hang
//! things on. The same numbers make the calibration file `agdo organize` reads, so the
//! planner sees the simulated cell exactly as it would see a real one.
//!
//! Placement: a pair of FR3s reaches a top-down grasp at table height up to about 0.78 m from
//! each base (`robots` kinematics). With the bases 0.4 m apart and the object centred 0.46 m in
//! front of them (its near edge no nearer than 0.22 m), garments up to about 0.75 m across and
//! 0.65 m front to back are organized at full size. Longer ones (pants, dresses) exceed that front-to-back reach at full size; their
//! scenes are scaled (see [`super::scene::full_size_fits`]).

use crate::geometry::{CellSpec, HookSpec, RailSpec};
use crate::{Intrinsics, geometry::Calibration};
use serde::{Deserialize, Serialize};

/// Where everything of the cell is, world frame (+z up, +y to the robots' left, metres).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellLayout {
    /// Height of the table surface.
    pub table_z: f64,
    /// Centre and extent (x, y) of the table top.
    pub table_centre: [f64; 2],
    pub table_size: [f64; 2],
    /// Base positions of the left and right arm (both face +x).
    pub left_base: [f64; 3],
    pub right_base: [f64; 3],
    /// Optical centre of the camera; it looks straight down.
    pub camera_position: [f64; 3],
    pub intrinsics: Intrinsics,
    /// Where objects are laid, on the table ...
    pub object_centre: [f64; 2],
    /// ... but no nearer to the arms' bases than this (world x of the object's near edge).
    pub near_edge: f64,
    /// Rails to hang things on, one at each side of the table, each within reach of its arm.
    pub rails: Vec<RailSpec>,
    /// Hooks to hang cloth on by a loop, one at each side, inside the rail and beyond its far
    /// end, within reach of its arm at the height they hang from.
    pub hooks: Vec<HookSpec>,
}

impl Default for CellLayout {
    fn default() -> Self {
        Self {
            table_z: 0.0,
            table_centre: [0.55, 0.0],
            table_size: [1.2, 1.6],
            left_base: [0.0, 0.2, 0.0],
            right_base: [0.0, -0.2, 0.0],
            camera_position: [0.46, 0.0, 1.15],
            intrinsics: Intrinsics { width: 640, height: 480, fx: 610.0, fy: 610.0, ppx: 320.0, ppy: 240.0 },
            object_centre: [0.46, 0.0],
            near_edge: 0.22,
            rails: vec![
                RailSpec { x: 0.25, y: 0.64, z: 0.26, length: 0.20, radius: 0.012 },
                RailSpec { x: 0.25, y: -0.64, z: 0.26, length: 0.20, radius: 0.012 },
            ],
            // A loop threaded 10 cm onto the peg hangs across it, beyond the rail's end; the
            // peg's wall is a rod from above, nothing on the table.
            hooks: [0.42, -0.42]
                .map(|y| HookSpec { x: 0.45, y, z: 0.46, length: 0.22, radius: 0.008, tip_rise: 0.03 })
                .to_vec(),
        }
    }
}

/// Quaternion (x, y, z, w) of the camera optical frame looking straight down with image right
/// along world -y and image down along world -x.
pub const CAMERA_QUATERNION: [f64; 4] = [std::f64::consts::FRAC_1_SQRT_2, -std::f64::consts::FRAC_1_SQRT_2, 0.0, 0.0];

impl CellLayout {
    /// Height of the camera above the table.
    pub fn camera_height(&self) -> f64 {
        self.camera_position[2] - self.table_z
    }

    /// The calibration file of this cell (YAML), as a hand-eye calibration would write it.
    pub fn calibration_yaml(&self) -> String {
        let i = &self.intrinsics;
        let [qx, qy, qz, qw] = CAMERA_QUATERNION;
        let [cx, cy, cz] = self.camera_position;
        let [lx, ly, lz] = self.left_base;
        let [rx, ry, rz] = self.right_base;
        let rails = yaml_list(
            "rails",
            self.rails
                .iter()
                .map(|r| format!("x: {}, y: {}, z: {}, length: {}, radius: {}", r.x, r.y, r.z, r.length, r.radius)),
        );
        let hooks = yaml_list(
            "hooks",
            self.hooks.iter().map(|h| {
                format!(
                    "x: {}, y: {}, z: {}, length: {}, radius: {}, tip_rise: {}",
                    h.x, h.y, h.z, h.length, h.radius, h.tip_rise
                )
            }),
        );
        format!(
            "# The simulated cell: camera {h:.3} m above the table looking down, FR3 bases {sep:.2} m apart.\n\
             camera:\n  intrinsics: {{width: {}, height: {}, fx: {}, fy: {}, ppx: {}, ppy: {}}}\n  \
             T_world_camera: {{x: {cx}, y: {cy}, z: {cz}, qx: {qx}, qy: {qy}, qz: {qz}, qw: {qw}}}\n\
             arms:\n  left:\n    T_world_base: {{x: {lx}, y: {ly}, z: {lz}, qx: 0.0, qy: 0.0, qz: 0.0, qw: 1.0}}\n  \
             right:\n    T_world_base: {{x: {rx}, y: {ry}, z: {rz}, qx: 0.0, qy: 0.0, qz: 0.0, qw: 1.0}}\n\
             cell:\n  table_z: {}\n{rails}{hooks}",
            i.width,
            i.height,
            i.fx,
            i.fy,
            i.ppx,
            i.ppy,
            self.table_z,
            h = self.camera_height(),
            sep = ly - ry,
        )
    }

    /// The validated calibration of this cell.
    pub fn calibration(&self) -> Result<Calibration, crate::geometry::CalibrationError> {
        crate::geometry::parse_calibration(&self.calibration_yaml(), "simulated cell")
    }

    /// The cell block of the calibration.
    pub fn cell_spec(&self) -> CellSpec {
        CellSpec { table_z: self.table_z, rails: self.rails.clone(), hooks: self.hooks.clone() }
    }

    /// World point of a pixel on the table plane (for placing things in view).
    pub fn table_point_of_pixel(&self, u: f64, v: f64) -> [f64; 2] {
        let i = &self.intrinsics;
        let h = self.camera_height();
        // Image right is world -y, image down is world -x.
        let (xr, yd) = ((u - i.ppx) * h / i.fx, (v - i.ppy) * h / i.fy);
        [self.camera_position[0] - yd, self.camera_position[1] - xr]
    }
}

/// A list of the `cell:` block in flow style, one item a line; nothing when it is empty.
fn yaml_list(name: &str, items: impl Iterator<Item = String>) -> String {
    let items: String = items.map(|i| format!("    - {{{i}}}\n")).collect();
    if items.is_empty() { String::new() } else { format!("  {name}:\n{items}") }
}

/// Object coordinates (x right, y down in the image at yaw 0) to a world table point, for an
/// object centred at `centre` and turned by `yaw` (radians, counter-clockwise seen from above).
pub fn object_to_world(p: [f64; 2], centre: [f64; 2], yaw: f64) -> [f64; 2] {
    // At yaw 0, object x (image right) is world -y and object y (image down) is world -x.
    let (wx, wy) = (-p[1], -p[0]);
    let (s, c) = yaw.sin_cos();
    [centre[0] + c * wx - s * wy, centre[1] + s * wx + c * wy]
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn the_calibration_matches_the_layout() {
        let cell = CellLayout::default();
        let cal = cell.calibration().unwrap();
        assert_eq!(cal.cell.table_z, 0.0);
        assert_eq!(cal.cell.rails.len(), 2);
        assert_eq!(cal.cell.hooks, cell.hooks, "the hooks go through the calibration file");
        assert_eq!(cal.cell.hooks.len(), 2);
        // The principal point looks at the table right below the camera.
        let p = cal.deproject_to_world(&cell.intrinsics, cell.intrinsics.ppx, cell.intrinsics.ppy, 1.15);
        assert!((p.x - 0.46).abs() < 1e-9 && p.y.abs() < 1e-9 && p.z.abs() < 1e-9);
        // Image right is the robots' right (-y), image down is towards the robots (-x).
        let right = cal.deproject_to_world(&cell.intrinsics, 420.0, 240.0, 1.15);
        let down = cal.deproject_to_world(&cell.intrinsics, 320.0, 340.0, 1.15);
        assert!(right.y < -0.1 && (right.x - 0.46).abs() < 1e-9);
        assert!(down.x < 0.46 - 0.1 && down.y.abs() < 1e-9);
        let q = cell.table_point_of_pixel(420.0, 340.0);
        assert!((q[0] - down.x).abs() < 1e-9 && (q[1] - right.y).abs() < 1e-9);
        let base = cal.world_from_base.left * Point3::origin();
        assert!((base.y - 0.2).abs() < 1e-12);
    }

    #[test]
    fn object_axes_follow_the_image() {
        // Object right (image right) is the robots' right; object down is towards the robots.
        let r = object_to_world([0.1, 0.0], [0.4, 0.0], 0.0);
        assert!((r[0] - 0.4).abs() < 1e-12 && (r[1] + 0.1).abs() < 1e-12);
        let d = object_to_world([0.0, 0.1], [0.4, 0.0], 0.0);
        assert!((d[0] - 0.3).abs() < 1e-12 && d[1].abs() < 1e-12);
        let turned = object_to_world([0.1, 0.0], [0.0, 0.0], std::f64::consts::FRAC_PI_2);
        assert!((turned[0] - 0.1).abs() < 1e-12 && turned[1].abs() < 1e-12);
    }
}
