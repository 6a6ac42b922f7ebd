//! Franka Research 3 kinematics: forward kinematics from the modified (Craig) DH table of the
//! FR3 plus the flange and the Franka Hand (mounted at -pi/4 about z, TCP 0.1034 m beyond the
//! flange), a damped-least-squares inverse kinematics that stays inside the joint position
//! limits (robot system 5.9 and later by default, the older table selectable), and a reach
//! check against the 0.855 m flange reach from the shoulder point.

use nalgebra::{Isometry3, Matrix6, Matrix6x1, SMatrix, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};

/// Number of joints of one FR3.
pub const DOF: usize = 7;
/// Joint positions or velocities of one arm, J1 first.
pub type Joints = [f64; DOF];

/// Modified DH parameters (a_{i-1}, d_i, alpha_{i-1}) of J1..J7.
const DH: [(f64, f64, f64); DOF] = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -FRAC_PI_2),
    (0.0, 0.316, FRAC_PI_2),
    (0.0825, 0.0, FRAC_PI_2),
    (-0.0825, 0.384, -FRAC_PI_2),
    (0.0, 0.0, FRAC_PI_2),
    (0.088, 0.0, FRAC_PI_2),
];
/// Flange offset along the last joint axis.
pub const FLANGE_D: f64 = 0.107;
/// Franka Hand TCP beyond the flange.
pub const HAND_TCP_D: f64 = 0.1034;
/// Franka Hand mounting rotation about the flange z axis.
pub const HAND_YAW: f64 = -FRAC_PI_4;
/// Iterations of one attempt of the inverse kinematics ...
const ITERATIONS: usize = 300;
/// ... and of following on the closest one, when it misses by less than this (m).
const POLISH_ITERATIONS: usize = 1000;
const POLISH_WITHIN: f64 = 0.002;
/// Flange reach from the shoulder point.
pub const REACH: f64 = 0.855;
/// Height of the shoulder point (J2 axis) above the base.
pub const SHOULDER_Z: f64 = 0.333;
/// The start pose of the FR3, hand pointing straight down.
pub const START_POSE: Joints = [0.0, -FRAC_PI_4, 0.0, -3.0 * FRAC_PI_4, 0.0, FRAC_PI_2, FRAC_PI_4];
/// Joint velocity limits in rad/s.
pub const DQ_MAX: Joints = [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26];
/// Joint acceleration limit in rad/s^2.
pub const DDQ_MAX: f64 = 10.0;
/// Joint jerk limit in rad/s^3.
pub const DDDQ_MAX: f64 = 5000.0;

/// Which joint position limit table applies (it changed with robot system 5.9).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum RobotSystem {
    /// Robot system 5.9 and later.
    #[default]
    #[serde(rename = "v5_9_or_later")]
    V5_9OrLater,
    /// Robot systems before 5.9.
    #[serde(rename = "before_5_9")]
    Before5_9,
}

/// Joint position limits of one arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    pub q_min: Joints,
    pub q_max: Joints,
}

impl JointLimits {
    /// The limit table of a robot system.
    pub fn for_system(system: RobotSystem) -> Self {
        match system {
            RobotSystem::V5_9OrLater => Self {
                q_max: [2.9007, 1.8361, 2.9007, -0.1169, 2.8763, 4.6216, 3.0508],
                q_min: [-2.9007, -1.8361, -2.9007, -3.0770, -2.8763, 0.4398, -3.0508],
            },
            RobotSystem::Before5_9 => Self {
                q_max: [2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159],
                q_min: [-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159],
            },
        }
    }

    /// The first joint outside its limits, if any.
    pub fn violation(&self, q: &Joints) -> Option<JointViolation> {
        (0..DOF).find(|&i| !(q[i] >= self.q_min[i] && q[i] <= self.q_max[i])).map(|i| JointViolation {
            joint: i + 1,
            value: q[i],
            min: self.q_min[i],
            max: self.q_max[i],
        })
    }

    fn clamp(&self, q: &mut Joints, margin: f64) {
        for (i, v) in q.iter_mut().enumerate() {
            *v = v.clamp(self.q_min[i] + margin, self.q_max[i] - margin);
        }
    }

    fn middle(&self) -> Joints {
        std::array::from_fn(|i| 0.5 * (self.q_min[i] + self.q_max[i]))
    }
}

/// A joint (1-based) outside its position limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointViolation {
    pub joint: usize,
    pub value: f64,
    pub min: f64,
    pub max: f64,
}

impl std::fmt::Display for JointViolation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "joint {} at {:.4} rad is outside [{:.4}, {:.4}]", self.joint, self.value, self.min, self.max)
    }
}

/// Why a target pose has no joint solution.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IkError {
    #[error("target is out of reach: flange {distance:.3} m from the shoulder, reach is {reach:.3} m")]
    OutOfReach { distance: f64, reach: f64 },
    #[error(
        "no joint solution within the limits: best attempt misses by {position_error:.4} m and {orientation_error:.4} rad"
    )]
    NoSolution { position_error: f64, orientation_error: f64 },
    #[error("target pose is not finite")]
    NotFinite,
}

/// Forward and inverse kinematics of one FR3 with a Franka Hand.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fr3Kinematics {
    pub limits: JointLimits,
    /// Position tolerance of the inverse kinematics in metres.
    pub position_tolerance: f64,
    /// Orientation tolerance of the inverse kinematics in radians.
    pub orientation_tolerance: f64,
}

impl Default for Fr3Kinematics {
    fn default() -> Self {
        Self::new(RobotSystem::default())
    }
}

fn dh_transform(a: f64, d: f64, alpha: f64, theta: f64) -> Isometry3<f64> {
    // Modified DH: Rx(alpha) Tx(a) Rz(theta) Tz(d).
    Isometry3::from_parts(Translation3::identity(), UnitQuaternion::from_axis_angle(&Vector3::x_axis(), alpha))
        * Isometry3::translation(a, 0.0, 0.0)
        * Isometry3::from_parts(Translation3::identity(), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), theta))
        * Isometry3::translation(0.0, 0.0, d)
}

fn hand_offset() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.0, 0.0, HAND_TCP_D),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), HAND_YAW),
    )
}

impl Fr3Kinematics {
    pub fn new(system: RobotSystem) -> Self {
        Self { limits: JointLimits::for_system(system), position_tolerance: 1e-4, orientation_tolerance: 1e-3 }
    }

    /// Frames of joints 1..7 (z = joint axis) followed by the flange, in the base frame.
    fn joint_frames(&self, q: &Joints) -> [Isometry3<f64>; DOF + 1] {
        let mut frames = [Isometry3::identity(); DOF + 1];
        let mut t = Isometry3::identity();
        for (i, &(a, d, alpha)) in DH.iter().enumerate() {
            t *= dh_transform(a, d, alpha, q[i]);
            frames[i] = t;
        }
        frames[DOF] = t * Isometry3::translation(0.0, 0.0, FLANGE_D);
        frames
    }

    /// Pose of the flange in the arm base frame.
    pub fn flange(&self, q: &Joints) -> Isometry3<f64> {
        self.joint_frames(q)[DOF]
    }

    /// Pose of the Franka Hand TCP in the arm base frame.
    pub fn forward(&self, q: &Joints) -> Isometry3<f64> {
        self.flange(q) * hand_offset()
    }

    /// Geometric Jacobian of the TCP (rows: linear velocity, angular velocity; base frame).
    pub fn jacobian(&self, q: &Joints) -> SMatrix<f64, 6, DOF> {
        let frames = self.joint_frames(q);
        let tcp = (frames[DOF] * hand_offset()).translation.vector;
        let mut jac = SMatrix::<f64, 6, DOF>::zeros();
        for (i, frame) in frames.iter().take(DOF).enumerate() {
            let z = frame.rotation * Vector3::z();
            let lin = z.cross(&(tcp - frame.translation.vector));
            jac.fixed_view_mut::<3, 1>(0, i).copy_from(&lin);
            jac.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
        }
        jac
    }

    /// Check that the flange of a TCP target lies within the reach sphere of the shoulder.
    pub fn check_reach(&self, target: &Isometry3<f64>) -> Result<(), IkError> {
        if !target.translation.vector.iter().chain(target.rotation.coords.iter()).all(|v| v.is_finite()) {
            return Err(IkError::NotFinite);
        }
        let flange = target * hand_offset().inverse();
        let distance = (flange.translation.vector - Vector3::new(0.0, 0.0, SHOULDER_Z)).norm();
        if distance > REACH {
            return Err(IkError::OutOfReach { distance, reach: REACH });
        }
        Ok(())
    }

    /// Joint positions within the limits that put the TCP at `target`, starting from `seed`
    /// (usually the current joints) and, failing that, from a few fixed seeds, and last by
    /// following the closest attempt on (near a joint limit the last millimetre converges
    /// slowly). No seeds are scattered over the joint ranges: a solution on another branch
    /// than the arm's would pass a Cartesian motion the arm, moving continuously from where it
    /// stands, cannot make.
    pub fn inverse(&self, target: &Isometry3<f64>, seed: &Joints) -> Result<Joints, IkError> {
        self.check_reach(target)?;
        let mut best: Option<(Joints, f64, f64)> = None;
        let middle = self.limits.middle();
        let seeds =
            [*seed, START_POSE, middle, [0.5, -0.3, -0.5, -2.0, 0.3, 1.9, 0.4], [-0.5, 0.3, 0.5, -1.6, -0.3, 1.5, 1.2]];
        let within = |p: f64, r: f64| p <= self.position_tolerance && r <= self.orientation_tolerance;
        for start in seeds {
            let (q, pos_err, rot_err) = self.solve_from(target, start, ITERATIONS);
            if within(pos_err, rot_err) {
                return Ok(q);
            }
            if best.is_none_or(|(_, p, r)| pos_err + 0.1 * rot_err < p + 0.1 * r) {
                best = Some((q, pos_err, rot_err));
            }
        }
        // The closest attempt, when it is close, may only have converged slowly: follow it on.
        let (mut position_error, mut orientation_error) = (f64::INFINITY, f64::INFINITY);
        if let Some((q, p, r)) = best {
            (position_error, orientation_error) = (p, r);
            if p < POLISH_WITHIN {
                let (q, p, r) = self.solve_from(target, q, POLISH_ITERATIONS);
                if within(p, r) {
                    return Ok(q);
                }
                (position_error, orientation_error) = (p.min(position_error), r.min(orientation_error));
            }
        }
        Err(IkError::NoSolution { position_error, orientation_error })
    }

    fn pose_error(&self, target: &Isometry3<f64>, q: &Joints) -> Matrix6x1<f64> {
        let current = self.forward(q);
        let dp = target.translation.vector - current.translation.vector;
        let dr = (target.rotation * current.rotation.inverse()).scaled_axis();
        Matrix6x1::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
    }

    fn solve_from(&self, target: &Isometry3<f64>, start: Joints, iterations: usize) -> (Joints, f64, f64) {
        const LAMBDA: f64 = 0.05;
        const MAX_STEP: f64 = 0.3;
        const NULLSPACE_GAIN: f64 = 0.02;
        let middle = self.limits.middle();
        let mut q = start;
        self.limits.clamp(&mut q, 1e-4);
        let mut err = self.pose_error(target, &q);
        for _ in 0..iterations {
            let pos_err = err.fixed_rows::<3>(0).norm();
            let rot_err = err.fixed_rows::<3>(3).norm();
            if pos_err <= self.position_tolerance && rot_err <= self.orientation_tolerance {
                break;
            }
            // Damping and the pull towards mid-range fade as the target comes close, so the
            // last steps converge like Gauss-Newton.
            let closeness = (pos_err + 0.1 * rot_err).min(0.05) / 0.05;
            let lambda = LAMBDA * closeness.max(0.02);
            let jac = self.jacobian(&q);
            let jjt = jac * jac.transpose() + Matrix6::identity() * (lambda * lambda);
            let Some(inv) = jjt.try_inverse() else { break };
            let pinv = jac.transpose() * inv;
            let task = pinv * err;
            let null = SMatrix::<f64, DOF, DOF>::identity() - pinv * jac;
            let bias = SMatrix::<f64, DOF, 1>::from_fn(|i, _| NULLSPACE_GAIN * closeness * (middle[i] - q[i]));
            let mut step = task + null * bias;
            let largest = step.amax();
            if largest > MAX_STEP {
                step *= MAX_STEP / largest;
            }
            for i in 0..DOF {
                q[i] += step[i];
            }
            self.limits.clamp(&mut q, 1e-4);
            err = self.pose_error(target, &q);
        }
        (q, err.fixed_rows::<3>(0).norm(), err.fixed_rows::<3>(3).norm())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The next number of a fixed pseudo-random sequence, uniform in [0, 1).
    fn lcg(state: &mut u64) -> f64 {
        *state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        (*state >> 11) as f64 / (1u64 << 53) as f64
    }

    /// The position a fraction `u` (0 to 1) of the way through joint `i`'s range.
    fn at(limits: &JointLimits, i: usize, u: f64) -> f64 {
        limits.q_min[i] + u * (limits.q_max[i] - limits.q_min[i])
    }

    #[test]
    fn start_pose_points_down_above_the_table() {
        let kin = Fr3Kinematics::default();
        let tcp = kin.forward(&START_POSE);
        let p = tcp.translation.vector;
        assert!((p.x - 0.307).abs() < 2e-3, "x = {}", p.x);
        assert!(p.y.abs() < 1e-6, "y = {}", p.y);
        assert!((p.z - 0.487).abs() < 2e-3, "z = {}", p.z);
        let down = tcp.rotation * Vector3::z();
        assert!((down - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-6, "tool z = {down:?}");
        // Quaternion xyzw [1, 0, 0, 0] (up to sign): rotation of pi about x.
        let q = tcp.rotation.coords;
        assert!((q.x.abs() - 1.0).abs() < 1e-6 && q.w.abs() < 1e-6, "quaternion {q:?}");
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let kin = Fr3Kinematics::default();
        let q = [0.1, -0.5, 0.2, -2.0, 0.3, 1.7, 0.5];
        let jac = kin.jacobian(&q);
        let h = 1e-6;
        for j in 0..DOF {
            let mut qp = q;
            qp[j] += h;
            let dp = (kin.forward(&qp).translation.vector - kin.forward(&q).translation.vector) / h;
            for r in 0..3 {
                assert!((dp[r] - jac[(r, j)]).abs() < 1e-4, "J[{r},{j}] {} vs {}", jac[(r, j)], dp[r]);
            }
        }
    }

    #[test]
    fn inverse_round_trips_forward() {
        let kin = Fr3Kinematics::default();
        let configs = [[0.3, -0.2, -0.4, -2.2, 0.2, 2.1, 0.9], [-0.6, 0.4, 0.3, -1.5, -0.5, 1.6, -0.2], START_POSE];
        for q in configs {
            let target = kin.forward(&q);
            let sol = kin.inverse(&target, &START_POSE).expect("reachable target");
            assert!(kin.limits.violation(&sol).is_none(), "solution outside limits: {sol:?}");
            let got = kin.forward(&sol);
            assert!((got.translation.vector - target.translation.vector).norm() < 2e-4);
            assert!(got.rotation.angle_to(&target.rotation) < 2e-3);
        }
    }

    /// A pose the arm can take is found from joints near it (where a chain of waypoints starts
    /// each one), the edges of the workspace and the joint limits included: near a limit the
    /// last millimetre converges slowly, and the closest attempt is followed on.
    #[test]
    fn reachable_poses_are_found_from_nearby_joints() {
        let kin = Fr3Kinematics::default();
        let mut state = 17;
        let (mut tried, mut missed) = (0, Vec::new());
        while tried < 300 {
            let q: Joints = std::array::from_fn(|i| at(&kin.limits, i, 0.05 + 0.9 * lcg(&mut state)));
            let target = kin.forward(&q);
            let p = target.translation.vector;
            // Hand pointing down within 30 degrees, over the table in front of the arm.
            let down = (target.rotation * Vector3::z()).dot(&-Vector3::z());
            if down < 0.87 || p.z < 0.0 || p.x < 0.15 {
                continue;
            }
            tried += 1;
            let start: Joints = std::array::from_fn(|i| q[i] + 0.6 * (lcg(&mut state) - 0.5));
            if let Err(e) = kin.inverse(&target, &start) {
                missed.push(format!("{p:?} from {start:?}: {e}"));
            }
        }
        assert!(missed.is_empty(), "{} of {tried} missed:\n{}", missed.len(), missed.join("\n"));
    }

    #[test]
    fn out_of_reach_targets_are_rejected() {
        let kin = Fr3Kinematics::default();
        let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let far = Isometry3::from_parts(Translation3::new(1.2, 0.0, 0.3), down);
        assert!(matches!(kin.inverse(&far, &START_POSE), Err(IkError::OutOfReach { .. })));
        // Inside the sphere but behind the limits: straight below the base, pointing up.
        let under = Isometry3::from_parts(Translation3::new(0.0, 0.0, -0.3), UnitQuaternion::identity());
        assert!(kin.inverse(&under, &START_POSE).is_err());
    }

    #[test]
    fn older_table_is_selectable_and_tighter() {
        let new = JointLimits::for_system(RobotSystem::V5_9OrLater);
        let old = JointLimits::for_system(RobotSystem::Before5_9);
        let q = [2.8, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0];
        assert!(new.violation(&q).is_none());
        assert_eq!(old.violation(&q).map(|v| v.joint), Some(1));
    }
}
