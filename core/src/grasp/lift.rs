//! From heatmap pixels to grasps in an arm's base frame. A heatmap pixel (possibly at model
//! resolution) is scaled to the depth image by pixel centres; its depth is the median of the
//! valid depths (0 or NaN is missing) in a small window; pinhole deprojection with the colour
//! intrinsics and the calibration's `T_world_camera` give the world point. The grasp is
//! top-down, as garment-handling systems grasp: a few millimetres below the measured surface
//! but above the table, the fixed downward orientation turned by a yaw that closes the fingers
//! across the local garment edge (the heat's principal axis), with approach and retreat
//! waypoints straight above.

use crate::geometry::{Calibration, deproject, top_down_quaternion};
use crate::{Arm, DepthImage, Intrinsics};
use nalgebra::{Point3, Vector3};
use serde::Serialize;
use std::f64::consts::{FRAC_PI_2, PI};

/// The median of the valid depths in a window, and how many of them there were.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DepthSample {
    pub metres: f64,
    pub valid: usize,
    pub window: usize,
}

/// The depth-image pixel (u, v) at the centre of heatmap pixel (x, y).
pub fn heatmap_to_depth_pixel(x: usize, y: usize, heatmap: [usize; 2], depth: [u32; 2]) -> [f64; 2] {
    let sx = f64::from(depth[0]) / heatmap[0].max(1) as f64;
    let sy = f64::from(depth[1]) / heatmap[1].max(1) as f64;
    [(x as f64 + 0.5) * sx - 0.5, (y as f64 + 0.5) * sy - 0.5]
}

/// Median of the valid depths in the `(2 half + 1)^2` window centred on the pixel nearest to
/// (u, v); the reason when there is none.
pub fn robust_depth(depth: &DepthImage, u: f64, v: f64, half: u32) -> Result<DepthSample, String> {
    let (cu, cv) = (u.round(), v.round());
    if !(cu >= 0.0 && cv >= 0.0 && cu < f64::from(depth.width) && cv < f64::from(depth.height)) {
        return Err(format!("pixel ({u:.1}, {v:.1}) is outside the {}x{} depth image", depth.width, depth.height));
    }
    let (cu, cv, h) = (cu as i64, cv as i64, i64::from(half));
    let mut values = Vec::new();
    let mut window = 0;
    for y in (cv - h).max(0)..=(cv + h).min(i64::from(depth.height) - 1) {
        for x in (cu - h).max(0)..=(cu + h).min(i64::from(depth.width) - 1) {
            window += 1;
            if let Some(d) = depth.at(x as u32, y as u32) {
                values.push(f64::from(d));
            }
        }
    }
    if values.is_empty() {
        return Err(format!("no valid depth in the {0}x{0} window around depth pixel ({cu}, {cv})", 2 * half + 1));
    }
    values.sort_by(f64::total_cmp);
    let n = values.len();
    let metres = if n % 2 == 1 { values[n / 2] } else { (values[n / 2 - 1] + values[n / 2]) / 2.0 };
    Ok(DepthSample { metres, valid: n, window })
}

/// The horizontal world direction of the garment edge at pixel (u, v) and depth `z`, given
/// the heat's principal axis `axis` in heatmap pixels and the heatmap-to-depth scale.
pub fn edge_direction_world(
    calibration: &Calibration,
    intrinsics: &Intrinsics,
    [u, v]: [f64; 2],
    z: f64,
    axis: [f64; 2],
    scale: [f64; 2],
) -> Option<Vector3<f64>> {
    let step = 5.0;
    let a = deproject(intrinsics, u, v, z);
    let b = deproject(intrinsics, u + step * axis[0] * scale[0], v + step * axis[1] * scale[1], z);
    let mut d = calibration.camera_dir_to_world(b - a);
    d.z = 0.0;
    let norm = d.norm();
    (norm > 1e-9).then(|| d / norm)
}

/// A top-down TCP pose in an arm's base frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TopDownPose {
    /// TCP position, metres, base frame.
    pub position: [f64; 3],
    /// Turn about the base z axis of the start-pose orientation, radians in (-pi/2, pi/2];
    /// at 0 the fingers close along the base y axis.
    pub yaw: f64,
    /// The orientation as a quaternion `[x, y, z, w]`.
    pub orientation_xyzw: [f64; 4],
}

/// How the yaw was chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum YawSource {
    /// Fingers close across the heat's principal axis.
    PrincipalAxis,
    /// The heat is round: yaw 0.
    Default,
}

/// One arm's grasp, ready to become motion commands.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ArmGrasp {
    /// Index into the plan's candidate records.
    pub candidate: usize,
    /// The grasp point, world frame.
    pub point_world: [f64; 3],
    /// The grasp pose, base frame of the arm.
    pub pose: TopDownPose,
    /// Waypoint above the grasp to come down from, base frame.
    pub approach: [f64; 3],
    /// Waypoint above the grasp to lift the cloth to, base frame.
    pub retreat: [f64; 3],
    pub yaw_source: YawSource,
}

/// Wrap an angle to (-pi/2, pi/2] (the gripper is symmetric under a half turn).
pub fn wrap_half_turn(a: f64) -> f64 {
    let mut a = a.rem_euclid(PI);
    if a > FRAC_PI_2 {
        a -= PI;
    }
    if a <= -FRAC_PI_2 { a + PI } else { a }
}

fn round6(v: f64) -> f64 {
    (v * 1e6).round() / 1e6
}

fn array(p: Point3<f64>) -> [f64; 3] {
    [round6(p.x), round6(p.y), round6(p.z)]
}

/// The top-down grasp of `arm` at world point `point`, fingers closing across `edge` (a
/// horizontal world direction) when given; waypoints `approach` and `retreat` metres above.
pub fn top_down_grasp(
    calibration: &Calibration,
    arm: Arm,
    candidate: usize,
    point: Point3<f64>,
    edge: Option<Vector3<f64>>,
    approach: f64,
    retreat: f64,
) -> ArmGrasp {
    let (yaw, yaw_source) = match edge {
        Some(e) => {
            // Close across the edge: the horizontal normal of the edge, in the base frame.
            let closing = calibration.world_dir_to_base(arm, Vector3::new(-e.y, e.x, 0.0));
            (wrap_half_turn(closing.y.atan2(closing.x) - FRAC_PI_2), YawSource::PrincipalAxis)
        }
        None => (0.0, YawSource::Default),
    };
    let up = Vector3::z();
    let orientation = top_down_quaternion(yaw).map(round6);
    ArmGrasp {
        candidate,
        point_world: array(point),
        pose: TopDownPose {
            position: array(calibration.world_to_base(arm, point)),
            yaw: round6(yaw),
            orientation_xyzw: orientation,
        },
        approach: array(calibration.world_to_base(arm, point + up * approach)),
        retreat: array(calibration.world_to_base(arm, point + up * retreat)),
        yaw_source,
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn median_of_valid_depths_ignores_holes_and_nan() {
        let mut data = vec![0.0f32; 25];
        data[6] = 0.80;
        data[7] = 0.90;
        data[8] = f32::NAN;
        data[12] = 0.82;
        data[13] = 5.0; // a flying pixel the median rejects
        let d = DepthImage::new(5, 5, data).unwrap();
        let s = robust_depth(&d, 2.2, 1.8, 1).unwrap();
        assert_eq!((s.valid, s.window), (4, 9));
        assert!((s.metres - (0.82 + 0.90) / 2.0).abs() < 1e-6);
        let empty = DepthImage::new(5, 5, vec![0.0; 25]).unwrap();
        let why = robust_depth(&empty, 2.0, 2.0, 1).unwrap_err();
        assert_eq!(why, "no valid depth in the 3x3 window around depth pixel (2, 2)");
        assert!(robust_depth(&d, 9.0, 1.0, 1).unwrap_err().contains("outside the 5x5 depth image"));
    }

    #[test]
    fn heatmap_pixels_scale_by_centres() {
        assert_eq!(heatmap_to_depth_pixel(0, 0, [224, 224], [640, 480]), [640.0 / 448.0 - 0.5, 480.0 / 448.0 - 0.5]);
        assert_eq!(heatmap_to_depth_pixel(3, 2, [640, 480], [640, 480]), [3.0, 2.0]);
    }

    #[test]
    fn half_turn_wrap() {
        assert!((wrap_half_turn(-FRAC_PI_2) - FRAC_PI_2).abs() < 1e-12);
        assert!((wrap_half_turn(PI) - 0.0).abs() < 1e-12);
        assert!((wrap_half_turn(0.75 * PI) + 0.25 * PI).abs() < 1e-12);
    }
}
