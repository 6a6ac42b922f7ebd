//! The physics of one simulated FR3 with a Franka Hand: joint motions follow minimum-jerk
//! (quintic) profiles whose peak velocity, acceleration and jerk stay within the FR3 joint
//! limits scaled by the command's dynamics factors, segment by segment through waypoints; an
//! optional surface under the fingertips (the table, or in the simulated cell whatever the world
//! says lies under them) pushes back on them with a spring so force guards fire where the
//! fingertips land; the gripper moves at its commanded speed and stops on an object between its
//! fingers.

use crate::kinematics::{DDDQ_MAX, DDQ_MAX, DOF, DQ_MAX, Fr3Kinematics, Joints};
use crate::plane::{Dynamics, ForceAxis, ForceGuard, GripperState, Pose, RobotMode};

pub use agdo_core::world::scene::FINGERTIP_BELOW_TCP;

/// Maximum opening of the Franka Hand.
pub const GRIPPER_MAX_WIDTH: f64 = 0.08;
/// Spring constant of the simulated surface (N/m).
pub const SURFACE_STIFFNESS: f64 = 2000.0;
/// Control period of the FR3 (s).
pub const CONTROL_PERIOD: f64 = 0.001;

/// Duration (s) of a minimum-jerk move over `distance` with the given peak limits.
pub fn min_jerk_duration(distance: f64, v_max: f64, a_max: f64, j_max: f64) -> f64 {
    if distance <= 0.0 {
        return 0.0;
    }
    // Peaks of s(t) = d (10 u^3 - 15 u^4 + 6 u^5), u = t / T: v = 1.875 d / T,
    // a = 5.7735 d / T^2, j = 60 d / T^3.
    (1.875 * distance / v_max).max((5.7735 * distance / a_max).sqrt()).max((60.0 * distance / j_max).cbrt())
}

fn min_jerk(u: f64) -> (f64, f64) {
    let u = u.clamp(0.0, 1.0);
    let s = u * u * u * (10.0 + u * (-15.0 + 6.0 * u));
    let ds = 30.0 * u * u * (1.0 - u) * (1.0 - u);
    (s, ds)
}

/// One joint-space segment.
#[derive(Debug, Clone)]
struct Segment {
    from: Joints,
    to: Joints,
    duration: f64,
}

/// A motion in progress: segments through the goals, and where along them the arm is.
#[derive(Debug, Clone)]
pub struct Motion {
    segments: Vec<Segment>,
    index: usize,
    elapsed: f64,
    guards: Vec<ForceGuard>,
    total: f64,
    done_before: f64,
}

impl Motion {
    /// Plan a motion from `start` through `goals` with the command's dynamics factors.
    pub fn plan(start: Joints, goals: &[Joints], dynamics: &Dynamics, guards: &[ForceGuard]) -> Self {
        let mut segments = Vec::with_capacity(goals.len());
        let mut from = start;
        for goal in goals {
            let duration = (0..DOF)
                .map(|i| {
                    min_jerk_duration(
                        (goal[i] - from[i]).abs(),
                        DQ_MAX[i] * dynamics.velocity,
                        DDQ_MAX * dynamics.acceleration,
                        DDDQ_MAX * dynamics.jerk,
                    )
                })
                .fold(0.0, f64::max);
            segments.push(Segment { from, to: *goal, duration });
            from = *goal;
        }
        let total = segments.iter().map(|s| s.duration).sum();
        Self { segments, index: 0, elapsed: 0.0, guards: guards.to_vec(), total, done_before: 0.0 }
    }

    /// Total simulated duration in seconds.
    pub fn duration(&self) -> f64 {
        self.total
    }

    /// Fraction of the motion done, 0 to 1.
    pub fn progress(&self) -> f64 {
        if self.total <= 0.0 { 1.0 } else { ((self.done_before + self.elapsed) / self.total).min(1.0) }
    }

    /// Advance by `dt` simulated seconds; returns joints, joint velocities and whether done.
    fn advance(&mut self, dt: f64) -> (Joints, Joints, bool) {
        self.elapsed += dt;
        while let Some(seg) = self.segments.get(self.index) {
            if self.elapsed < seg.duration {
                let (s, ds) = min_jerk(self.elapsed / seg.duration);
                let q = std::array::from_fn(|i| seg.from[i] + s * (seg.to[i] - seg.from[i]));
                let dq = std::array::from_fn(|i| ds / seg.duration * (seg.to[i] - seg.from[i]));
                return (q, dq, false);
            }
            self.elapsed -= seg.duration;
            self.done_before += seg.duration;
            self.index += 1;
        }
        let last = self.segments.last().map(|s| s.to).unwrap_or([0.0; DOF]);
        (last, [0.0; DOF], true)
    }
}

/// What the gripper is doing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GripperTask {
    Move { target: f64, speed: f64 },
    Grasp { target: f64, speed: f64, epsilon_inner: f64, epsilon_outer: f64 },
}

/// How a step of the simulation ended for the arm's motion.
#[derive(Debug, Clone, PartialEq)]
pub enum MotionEvent {
    Running,
    Finished,
    /// Force guard `index` fired.
    Guard(usize),
}

/// How a step ended for the gripper.
#[derive(Debug, Clone, PartialEq)]
pub enum GripperEvent {
    Running,
    Finished,
    /// A grasp closed outside its tolerance band, at this width.
    GraspMissed(f64),
}

/// One simulated arm.
#[derive(Debug, Clone)]
pub struct SimArm {
    pub kinematics: Fr3Kinematics,
    pub q: Joints,
    pub dq: Joints,
    pub mode: RobotMode,
    pub errors: Vec<String>,
    pub gripper_width: f64,
    pub is_grasped: bool,
    /// Width of an object between the fingers, if any (m).
    pub object_width: Option<f64>,
    /// Height of the surface under the fingertips that pushes back (m, base frame); the
    /// fingertips' lower edge lies [`FINGERTIP_BELOW_TCP`] below the TCP.
    pub surface_z: Option<f64>,
    pub motion: Option<Motion>,
    pub gripper: Option<GripperTask>,
}

impl SimArm {
    pub fn new(kinematics: Fr3Kinematics, q: Joints) -> Self {
        Self {
            kinematics,
            q,
            dq: [0.0; DOF],
            mode: RobotMode::Idle,
            errors: Vec::new(),
            gripper_width: GRIPPER_MAX_WIDTH,
            is_grasped: false,
            object_width: None,
            surface_z: None,
            motion: None,
            gripper: None,
        }
    }

    pub fn tcp(&self) -> Pose {
        Pose::from_isometry(&self.kinematics.forward(&self.q))
    }

    /// External force on the TCP in the base frame (N): the surface spring, if the fingertips
    /// press on it.
    pub fn external_force(&self) -> [f64; 3] {
        let z = self.kinematics.forward(&self.q).translation.vector.z - FINGERTIP_BELOW_TCP;
        match self.surface_z {
            Some(s) if z < s => [0.0, 0.0, SURFACE_STIFFNESS * (s - z)],
            _ => [0.0; 3],
        }
    }

    pub fn gripper_state(&self) -> GripperState {
        GripperState { width: self.gripper_width, is_grasped: self.is_grasped }
    }

    /// Halt the arm where it is.
    pub fn halt(&mut self) {
        self.motion = None;
        self.dq = [0.0; DOF];
        if self.mode == RobotMode::Move {
            self.mode = RobotMode::Idle;
        }
    }

    /// Enter reflex mode with an error flag, halting the motion.
    pub fn reflex(&mut self, flag: &str) {
        self.halt();
        self.mode = RobotMode::Reflex;
        if !self.errors.iter().any(|e| e == flag) {
            self.errors.push(flag.to_string());
        }
    }

    /// Clear errors (automatic error recovery).
    pub fn recover(&mut self) {
        self.errors.clear();
        self.mode = RobotMode::Idle;
    }

    /// Advance the arm motion by `dt` simulated seconds, in 1 ms control steps (the FR3
    /// control rate) so that guards fire where a real reaction would.
    pub fn step_motion(&mut self, dt: f64) -> MotionEvent {
        let steps = (dt / CONTROL_PERIOD).ceil().max(1.0) as usize;
        for _ in 0..steps {
            match self.control_step(dt / steps as f64) {
                MotionEvent::Running => {}
                ended => return ended,
            }
        }
        MotionEvent::Running
    }

    fn control_step(&mut self, dt: f64) -> MotionEvent {
        let Some(motion) = self.motion.as_mut() else { return MotionEvent::Running };
        let (q, dq, done) = motion.advance(dt);
        let guards = motion.guards.clone();
        self.q = q;
        self.dq = dq;
        let force = self.external_force();
        for (i, guard) in guards.iter().enumerate() {
            let value = match guard.axis {
                ForceAxis::X => force[0].abs(),
                ForceAxis::Y => force[1].abs(),
                ForceAxis::Z => force[2].abs(),
                ForceAxis::Norm => (force[0] * force[0] + force[1] * force[1] + force[2] * force[2]).sqrt(),
            };
            if value > guard.above_n {
                self.halt();
                return MotionEvent::Guard(i);
            }
        }
        if done {
            self.halt();
            return MotionEvent::Finished;
        }
        MotionEvent::Running
    }

    /// Cloth slipped from the grip and `width` is what is still held: fingers closed on cloth
    /// squeeze on to it (to 0, not grasped, when nothing is left), as a Franka Hand's grasp
    /// keeps its force.
    pub fn cloth_slipped(&mut self, width: f64) {
        self.object_width = (width > 0.0).then_some(width);
        if self.gripper.is_none() && self.gripper_width > width {
            self.gripper_width = width.max(0.0);
            if width <= 0.0 {
                self.is_grasped = false;
            }
        }
    }

    /// Advance the gripper by `dt` simulated seconds.
    pub fn step_gripper(&mut self, dt: f64) -> GripperEvent {
        let Some(task) = self.gripper else { return GripperEvent::Running };
        let (target, speed) = match task {
            GripperTask::Move { target, speed } | GripperTask::Grasp { target, speed, .. } => (target, speed),
        };
        // Closing stops on the object between the fingers.
        let stop_at = match self.object_width {
            Some(w) if target < w && self.gripper_width >= w => w,
            _ => target,
        };
        let delta = stop_at - self.gripper_width;
        let step = speed * dt;
        if delta.abs() > step {
            self.gripper_width += step * delta.signum();
            if delta > 0.0 {
                self.is_grasped = false;
            }
            return GripperEvent::Running;
        }
        self.gripper_width = stop_at;
        self.gripper = None;
        match task {
            GripperTask::Move { .. } => {
                self.is_grasped = false;
                GripperEvent::Finished
            }
            GripperTask::Grasp { target, epsilon_inner, epsilon_outer, .. } => {
                let inside = target - epsilon_inner < stop_at && stop_at < target + epsilon_outer;
                self.is_grasped = inside;
                if inside { GripperEvent::Finished } else { GripperEvent::GraspMissed(stop_at) }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::START_POSE;

    #[test]
    fn min_jerk_respects_scaled_limits() {
        let d = 1.0;
        let t = min_jerk_duration(d, 2.62 * 0.2, 10.0 * 0.2, 5000.0 * 0.2);
        assert!(1.875 * d / t <= 2.62 * 0.2 + 1e-9);
        assert!(5.7735 * d / (t * t) <= 2.0 + 1e-9);
        // Slower factor, longer motion.
        assert!(min_jerk_duration(d, 2.62 * 0.1, 1.0, 500.0) > t);
    }

    #[test]
    fn motion_reaches_goal_and_stops() {
        let mut arm = SimArm::new(Fr3Kinematics::default(), START_POSE);
        let mut goal = START_POSE;
        goal[0] += 0.5;
        arm.motion = Some(Motion::plan(START_POSE, &[goal], &Dynamics::uniform(0.5), &[]));
        let duration = arm.motion.as_ref().unwrap().duration();
        assert!(duration > 0.3 && duration < 3.0, "duration {duration}");
        let mut t = 0.0;
        let mut peak = 0.0_f64;
        while arm.step_motion(0.01) == MotionEvent::Running {
            peak = peak.max(arm.dq[0].abs());
            t += 0.01;
            assert!(t < duration + 0.1);
        }
        assert!((arm.q[0] - goal[0]).abs() < 1e-12);
        assert!(peak <= DQ_MAX[0] * 0.5 + 1e-6, "peak velocity {peak}");
    }

    #[test]
    fn grasp_stops_on_object_and_checks_tolerance() {
        let mut arm = SimArm::new(Fr3Kinematics::default(), START_POSE);
        arm.object_width = Some(0.03);
        arm.gripper = Some(GripperTask::Grasp { target: 0.03, speed: 0.1, epsilon_inner: 0.005, epsilon_outer: 0.005 });
        while arm.step_gripper(0.01) == GripperEvent::Running {}
        assert!(arm.is_grasped && (arm.gripper_width - 0.03).abs() < 1e-12);
        arm.object_width = None;
        arm.gripper = Some(GripperTask::Grasp { target: 0.03, speed: 0.1, epsilon_inner: 0.005, epsilon_outer: 0.005 });
        let mut last = GripperEvent::Running;
        while last == GripperEvent::Running {
            last = arm.step_gripper(0.01);
        }
        assert_eq!(last, GripperEvent::Finished, "already at the target width");
        arm.gripper = Some(GripperTask::Grasp { target: 0.0, speed: 0.1, epsilon_inner: 0.005, epsilon_outer: 0.005 });
        arm.object_width = Some(0.02);
        arm.gripper_width = 0.08;
        let mut last = GripperEvent::Running;
        while last == GripperEvent::Running {
            last = arm.step_gripper(0.01);
        }
        assert!(matches!(last, GripperEvent::GraspMissed(w) if (w - 0.02).abs() < 1e-12));
        assert!(!arm.is_grasped);
    }
}
