//! Camera and robot geometry of the dual-arm cell: the calibration file (colour intrinsics of
//! the Intel RealSense D435i, `T_world_camera`, and `T_world_base` of each Franka Research 3
//! arm, each transform written easy_handeye style as translation `x, y, z` plus quaternion
//! `qx, qy, qz, qw`), validated when loaded, as nalgebra isometries, plus the deprojection
//! helpers that take a depth pixel to the world and to an arm's base frame.
//!
//! Conventions: the world frame has +z up and +y to the robot's left; the camera optical frame
//! has x right, y down, z forward; an FR3 reaches about 0.855 m from its shoulder point
//! (0, 0, 0.333) of its base frame.
//!
//! ```
//! let yaml = r#"
//! camera:
//!   intrinsics: {width: 640, height: 480, fx: 615.0, fy: 615.0, ppx: 320.0, ppy: 240.0}
//!   T_world_camera: {x: 0.45, y: 0.0, z: 0.9, qx: 0.70710678, qy: -0.70710678, qz: 0.0, qw: 0.0}
//! arms:
//!   left:  {T_world_base: {x: 0.0, y: 0.3, z: 0.0, qx: 0.0, qy: 0.0, qz: 0.0, qw: 1.0}}
//!   right: {T_world_base: {x: 0.0, y: -0.3, z: 0.0, qx: 0.0, qy: 0.0, qz: 0.0, qw: 1.0}}
//! "#;
//! let calibration = agdo_core::inputs::parse_calibration(yaml, "inline").unwrap();
//! let p = calibration.camera_to_world(nalgebra::Point3::new(0.0, 0.0, 0.9));
//! assert!((p.z - 0.0).abs() < 1e-6);
//! ```

use crate::{Arm, Intrinsics};
use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The FR3 shoulder point (centre of the reach sphere) in the arm's base frame, metres.
pub const FR3_SHOULDER_IN_BASE: [f64; 3] = [0.0, 0.0, 0.333];
/// How far an FR3 flange reaches from its shoulder point, metres.
pub const FR3_REACH: f64 = 0.855;
/// Largest tolerated deviation of a calibration quaternion's norm from 1.
const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// One value per arm of the cell.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct PerArm<T> {
    pub left: T,
    pub right: T,
}

impl<T> PerArm<T> {
    pub fn get(&self, arm: Arm) -> &T {
        match arm {
            Arm::Left => &self.left,
            Arm::Right => &self.right,
        }
    }
}

/// A rigid transform as easy_handeye writes it: translation in metres and a unit quaternion
/// in `x, y, z, w` order. `T_a_b` maps points of frame b into frame a.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TransformSpec {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub qx: f64,
    pub qy: f64,
    pub qz: f64,
    pub qw: f64,
}

/// The camera block of a calibration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CameraCalibrationSpec {
    /// Colour-stream intrinsics; depth is aligned to colour.
    pub intrinsics: Intrinsics,
    /// Pose of the camera optical frame in the world.
    #[serde(rename = "T_world_camera")]
    pub world_from_camera: TransformSpec,
}

/// One arm's block of a calibration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ArmCalibrationSpec {
    /// Pose of the arm's base frame (link0) in the world.
    #[serde(rename = "T_world_base")]
    pub world_from_base: TransformSpec,
}

/// A horizontal rail of the cell that things are hung on (`hang`, `clip` actions): its axis
/// runs along world x through `centre`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RailSpec {
    /// Centre of the rail's axis in the world (m).
    pub x: f64,
    pub y: f64,
    pub z: f64,
    /// Length along world x (m).
    pub length: f64,
    /// Radius of the bar (m).
    pub radius: f64,
}

/// A wall hook of the cell that cloth with a loop is hung on (`hang` of a bag by its strap, a
/// mask by an ear loop): a horizontal peg along world x, from its free tip at `x` towards
/// the wall `length` further on (+x, away from the arms), its tip turned up by `tip_rise`
/// so that a loop threaded on it stays on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct HookSpec {
    /// The peg's tip in the world (m).
    pub x: f64,
    pub y: f64,
    pub z: f64,
    /// From the tip to the wall along +x (m).
    pub length: f64,
    /// Radius of the peg (m).
    pub radius: f64,
    /// How far the tip turns up (m).
    pub tip_rise: f64,
}

/// What the cell holds besides the arms and the camera (optional block `cell:`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CellSpec {
    /// Height of the table surface in the world (m); 0 when absent.
    #[serde(default)]
    pub table_z: f64,
    /// Rails to hang things on.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rails: Vec<RailSpec>,
    /// Hooks to hang cloth on by a loop.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub hooks: Vec<HookSpec>,
}

/// The calibration file (YAML) as written on disk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    pub camera: CameraCalibrationSpec,
    pub arms: PerArm<ArmCalibrationSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cell: Option<CellSpec>,
}

/// A validated calibration of the cell.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Colour intrinsics the depth image is aligned to.
    pub intrinsics: Intrinsics,
    /// Camera optical frame to world.
    pub world_from_camera: Isometry3<f64>,
    /// Each arm's base frame to world.
    pub world_from_base: PerArm<Isometry3<f64>>,
    /// Table height and fixtures (a default cell when the file has no `cell:` block).
    pub cell: CellSpec,
}

/// Why a calibration file was rejected; every variant names the file and the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    #[error("calibration {file}: cannot read: {reason}")]
    Io { file: String, reason: String },
    #[error("calibration {file}: at `{field}`: {reason}")]
    Parse { file: String, field: String, reason: String },
    #[error("calibration {file}: `{field}`: {reason}")]
    Invalid { file: String, field: String, reason: String },
}

impl Calibration {
    /// Height in the world of the higher of the two arm bases (m).
    pub fn highest_base_z(&self) -> f64 {
        self.world_from_base.left.translation.vector.z.max(self.world_from_base.right.translation.vector.z)
    }

    /// Read and validate a calibration YAML file.
    pub fn load(path: &Path) -> Result<Self, CalibrationError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| CalibrationError::Io { file: file.clone(), reason: e.to_string() })?;
        parse_calibration(&text, &file)
    }

    /// Validate the raw file form.
    pub fn from_file(spec: &CalibrationFile, file: &str) -> Result<Self, CalibrationError> {
        let invalid = |field: &str, reason: String| CalibrationError::Invalid {
            file: file.to_owned(),
            field: field.to_owned(),
            reason,
        };
        check_intrinsics(&spec.camera.intrinsics).map_err(|reason| invalid("camera.intrinsics", reason))?;
        let world_from_camera =
            isometry(&spec.camera.world_from_camera).map_err(|reason| invalid("camera.T_world_camera", reason))?;
        let left =
            isometry(&spec.arms.left.world_from_base).map_err(|reason| invalid("arms.left.T_world_base", reason))?;
        let right =
            isometry(&spec.arms.right.world_from_base).map_err(|reason| invalid("arms.right.T_world_base", reason))?;
        let optical_axis = world_from_camera.rotation * Vector3::z();
        if optical_axis.z >= 0.0 {
            return Err(invalid(
                "camera.T_world_camera",
                format!(
                    "the optical axis points to world ({:.3}, {:.3}, {:.3}), not down at the table; \
                     check the quaternion order (x, y, z, w)",
                    optical_axis.x, optical_axis.y, optical_axis.z
                ),
            ));
        }
        let (yl, yr) = (left.translation.vector.y, right.translation.vector.y);
        if yl <= yr {
            return Err(invalid(
                "arms",
                format!(
                    "the left arm base (y = {yl:.3} m) must lie to the left (+y) of the right arm base (y = {yr:.3} m)"
                ),
            ));
        }
        let cell = spec.cell.clone().unwrap_or_default();
        if !cell.table_z.is_finite() {
            return Err(invalid("cell.table_z", format!("must be finite, got {}", cell.table_z)));
        }
        for (i, r) in cell.rails.iter().enumerate() {
            let finite = [r.x, r.y, r.z, r.length, r.radius].iter().all(|v| v.is_finite());
            if !finite || r.length <= 0.0 || r.radius <= 0.0 || r.z <= cell.table_z {
                return Err(invalid(
                    &format!("cell.rails[{i}]"),
                    format!("needs a finite centre above the table and a positive length and radius, got {r:?}"),
                ));
            }
        }
        for (i, h) in cell.hooks.iter().enumerate() {
            let finite = [h.x, h.y, h.z, h.length, h.radius, h.tip_rise].iter().all(|v| v.is_finite());
            if !finite || h.length <= 0.0 || h.radius <= 0.0 || h.tip_rise < 0.0 || h.z <= cell.table_z {
                return Err(invalid(
                    &format!("cell.hooks[{i}]"),
                    format!(
                        "needs a finite tip above the table, a positive length and radius and a tip rise of at least 0, got {h:?}"
                    ),
                ));
            }
        }
        Ok(Self {
            intrinsics: spec.camera.intrinsics,
            world_from_camera,
            world_from_base: PerArm { left, right },
            cell,
        })
    }

    /// A point of the camera optical frame in the world.
    pub fn camera_to_world(&self, p: Point3<f64>) -> Point3<f64> {
        self.world_from_camera * p
    }

    /// A direction of the camera optical frame in the world.
    pub fn camera_dir_to_world(&self, d: Vector3<f64>) -> Vector3<f64> {
        self.world_from_camera.rotation * d
    }

    /// A world point in `arm`'s base frame.
    pub fn world_to_base(&self, arm: Arm, p: Point3<f64>) -> Point3<f64> {
        self.world_from_base.get(arm).inverse_transform_point(&p)
    }

    /// A world direction in `arm`'s base frame.
    pub fn world_dir_to_base(&self, arm: Arm, d: Vector3<f64>) -> Vector3<f64> {
        self.world_from_base.get(arm).inverse_transform_vector(&d)
    }

    /// The FR3 shoulder point of `arm` (the centre of its reach sphere) in the world.
    pub fn shoulder_in_world(&self, arm: Arm) -> Point3<f64> {
        let [x, y, z] = FR3_SHOULDER_IN_BASE;
        self.world_from_base.get(arm) * Point3::new(x, y, z)
    }

    /// Deproject pixel (u, v) of the colour image at depth `z` metres to the world.
    pub fn deproject_to_world(&self, intrinsics: &Intrinsics, u: f64, v: f64, z: f64) -> Point3<f64> {
        self.camera_to_world(deproject(intrinsics, u, v, z))
    }
}

/// Pinhole deprojection into the camera optical frame (x = (u - ppx) z / fx, y = (v - ppy) z / fy).
pub fn deproject(intrinsics: &Intrinsics, u: f64, v: f64, z: f64) -> Point3<f64> {
    let [x, y, z] = intrinsics.deproject(u, v, z);
    Point3::new(x, y, z)
}

/// Parse and validate calibration YAML; `file` names it in errors.
pub fn parse_calibration(text: &str, file: &str) -> Result<Calibration, CalibrationError> {
    crate::readers::check_text_len("the calibration file", text.len())
        .map_err(|reason| CalibrationError::Io { file: file.to_owned(), reason })?;
    let de = serde_yaml::Deserializer::from_str(text);
    let spec: CalibrationFile = serde_path_to_error::deserialize(de).map_err(|e| CalibrationError::Parse {
        file: file.to_owned(),
        field: e.path().to_string(),
        reason: e.into_inner().to_string(),
    })?;
    Calibration::from_file(&spec, file)
}

/// Positive, finite focal lengths and a non-empty image.
fn check_intrinsics(i: &Intrinsics) -> Result<(), String> {
    crate::frame::check_intrinsics(i).map_err(|e| e.replace("bad intrinsics: ", ""))
}

/// An easy_handeye transform as an isometry, checking finiteness and the quaternion norm.
pub fn isometry(t: &TransformSpec) -> Result<Isometry3<f64>, String> {
    let translation = [t.x, t.y, t.z];
    if translation.iter().any(|v| !v.is_finite()) {
        return Err(format!("translation {translation:?} is not finite"));
    }
    let q = [t.qx, t.qy, t.qz, t.qw];
    if q.iter().any(|v| !v.is_finite()) {
        return Err(format!("quaternion {q:?} is not finite"));
    }
    let quaternion = Quaternion::new(t.qw, t.qx, t.qy, t.qz);
    let norm = quaternion.norm();
    if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(format!(
            "quaternion (qx, qy, qz, qw) = ({}, {}, {}, {}) has norm {norm:.4}; expected a unit quaternion",
            t.qx, t.qy, t.qz, t.qw
        ));
    }
    Ok(Isometry3::from_parts(Translation3::new(t.x, t.y, t.z), UnitQuaternion::from_quaternion(quaternion)))
}

/// The fixed top-down TCP orientation turned by `yaw` about the base z axis, as `[x, y, z, w]`.
/// At yaw 0 it is the FR3 start pose orientation `[1, 0, 0, 0]` (a half turn about x), whose
/// fingers close along the base y axis.
pub fn top_down_quaternion(yaw: f64) -> [f64; 4] {
    let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    let c = q.coords;
    [c.x, c.y, c.z, c.w]
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
camera:
  intrinsics: {width: 640, height: 480, fx: 615.0, fy: 615.0, ppx: 320.0, ppy: 240.0}
  T_world_camera: {x: 0.45, y: 0.0, z: 0.9, qx: 0.7071067811865476, qy: -0.7071067811865476, qz: 0.0, qw: 0.0}
arms:
  left:  {T_world_base: {x: 0.0, y: 0.3, z: 0.0, qx: 0.0, qy: 0.0, qz: 0.0, qw: 1.0}}
  right: {T_world_base: {x: 0.0, y: -0.3, z: 0.0, qx: 0.0, qy: 0.0, qz: 0.0, qw: 1.0}}
"#;

    fn invalid_field(text: &str) -> (String, String) {
        match parse_calibration(text, "cell.yaml") {
            Err(CalibrationError::Invalid { field, reason, .. }) => (field, reason),
            other => panic!("expected an invalid-field error, got {other:?}"),
        }
    }

    #[test]
    fn camera_looking_down_maps_image_axes_to_the_table() {
        let c = parse_calibration(GOOD, "cell.yaml").unwrap();
        // Principal point at 0.9 m lies on the table under the camera.
        let p = c.deproject_to_world(&c.intrinsics, 320.0, 240.0, 0.9);
        assert!((p - Point3::new(0.45, 0.0, 0.0)).norm() < 1e-9);
        // Image right is the robot's right (-y), image down is towards the robot (-x).
        let right = c.deproject_to_world(&c.intrinsics, 320.0 + 615.0, 240.0, 0.9);
        assert!((right - Point3::new(0.45, -0.9, 0.0)).norm() < 1e-9);
        let down = c.deproject_to_world(&c.intrinsics, 320.0, 240.0 + 615.0, 0.9);
        assert!((down - Point3::new(-0.45, 0.0, 0.0)).norm() < 1e-9);
        let s = c.shoulder_in_world(Arm::Left);
        assert!((s - Point3::new(0.0, 0.3, 0.333)).norm() < 1e-12);
        let b = c.world_to_base(Arm::Right, Point3::new(0.5, -0.3, 0.1));
        assert!((b - Point3::new(0.5, 0.0, 0.1)).norm() < 1e-12);
    }

    #[test]
    fn rejects_a_non_unit_quaternion() {
        let (field, reason) = invalid_field(&GOOD.replace("qw: 1.0}}\n  right", "qw: 0.5}}\n  right"));
        assert_eq!(field, "arms.left.T_world_base");
        assert!(reason.contains("norm 0.5000"), "{reason}");
    }

    #[test]
    fn rejects_non_finite_translation() {
        let (field, reason) = invalid_field(&GOOD.replace("x: 0.45", "x: .nan"));
        assert_eq!(field, "camera.T_world_camera");
        assert!(reason.contains("not finite"), "{reason}");
    }

    #[test]
    fn rejects_a_camera_looking_up() {
        // Identity rotation: the optical axis points up (+z).
        let text = GOOD
            .replace("qx: 0.7071067811865476, qy: -0.7071067811865476, qz: 0.0, qw: 0.0", "qx: 0, qy: 0, qz: 0, qw: 1");
        let (field, reason) = invalid_field(&text);
        assert_eq!(field, "camera.T_world_camera");
        assert!(reason.contains("not down at the table"), "{reason}");
    }

    #[test]
    fn rejects_swapped_arms() {
        let text = GOOD.replace("y: 0.3,", "y: TMP,").replace("y: -0.3,", "y: 0.3,").replace("y: TMP,", "y: -0.3,");
        let (field, reason) = invalid_field(&text);
        assert_eq!(field, "arms");
        assert!(reason.contains("left arm base (y = -0.300 m)"), "{reason}");
    }

    #[test]
    fn rejects_bad_intrinsics() {
        let (field, reason) = invalid_field(&GOOD.replace("fx: 615.0", "fx: -615.0"));
        assert_eq!(field, "camera.intrinsics");
        assert!(reason.contains("positive focal"), "{reason}");
    }

    #[test]
    fn names_the_path_of_unknown_and_missing_fields() {
        match parse_calibration(&GOOD.replace("qw: 1.0}}\n  right", "qw: 1.0, qv: 0}}\n  right"), "cell.yaml") {
            Err(CalibrationError::Parse { field, reason, .. }) => {
                assert_eq!(field, "arms.left.T_world_base.qv");
                assert!(reason.contains("unknown field `qv`"), "{reason}");
            }
            other => panic!("{other:?}"),
        }
        let no_right = GOOD.lines().filter(|l| !l.contains("right:")).collect::<Vec<_>>().join("\n");
        let err = parse_calibration(&no_right, "cell.yaml").unwrap_err().to_string();
        assert!(err.contains("cell.yaml") && err.contains("missing field `right`"), "{err}");
    }

    #[test]
    fn top_down_orientation_at_yaw_zero_is_the_start_pose() {
        let q = top_down_quaternion(0.0);
        assert!((q[0].abs() - 1.0).abs() < 1e-12 && q[1].abs() < 1e-12 && q[2].abs() < 1e-12 && q[3].abs() < 1e-12);
        // Turned a quarter about z, the fingers (hand y axis) close along base -x / +x.
        let [x, y, z, w] = top_down_quaternion(std::f64::consts::FRAC_PI_2);
        let r = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z));
        let fingers = r * Vector3::y();
        assert!(fingers.y.abs() < 1e-12 && (fingers.x.abs() - 1.0).abs() < 1e-12);
        assert!(((r * Vector3::z()).z + 1.0).abs() < 1e-12, "tool axis points down");
    }
}
