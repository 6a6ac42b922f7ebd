//! The safety envelope every command must fit before it is sent (by the client) and before
//! it is executed (by every driver): a workspace box and a table floor for the TCP in the
//! arm's base frame, a maximum dynamics factor, gripper width, speed and force ranges, and
//! joint limits checked through the FR3 inverse kinematics. It is no substitute for the
//! Franka user stop, which stays the safety device of the cell.

use crate::kinematics::{Fr3Kinematics, IkError, JointViolation, Joints, RobotSystem, START_POSE};
use crate::plane::{Action, ArmState, Command, Dynamics, ForceGuard, Pose, Reference, now_ms, resolve_target};
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

/// Why a command was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    #[error("{what}: TCP {axis} = {value:.3} m is outside the workspace [{min:.3}, {max:.3}]")]
    OutsideWorkspace { what: String, axis: char, value: f64, min: f64, max: f64 },
    #[error("{what}: TCP z = {z:.3} m is below the table floor {floor:.3} m")]
    BelowTable { what: String, z: f64, floor: f64 },
    #[error("dynamics factor {value} must lie in (0, {max}]")]
    Dynamics { value: f64, max: f64 },
    #[error("gripper {what} {value} is outside [{min}, {max}]")]
    Gripper { what: &'static str, value: f64, min: f64, max: f64 },
    #[error("force guard {index}: threshold {value} N must lie in (0, {max}] N")]
    Guard { index: usize, value: f64, max: f64 },
    #[error("{what}: {violation}")]
    JointLimit { what: String, violation: JointViolation },
    #[error("{what}: {source}")]
    Unreachable { what: String, source: IkError },
    #[error("{what}: {reason}")]
    BadPose { what: String, reason: String },
    #[error("a waypoint motion needs 1 to {max} waypoints, got {got}")]
    Waypoints { got: usize, max: usize },
    #[error("deadline {deadline_ms} is not after the issue time {issued_at_ms} or has passed (now {now_ms})")]
    Deadline { issued_at_ms: u64, deadline_ms: u64, now_ms: u64 },
    #[error("a relative motion needs the arm's current state")]
    NeedsState,
}

/// Limits every command is checked against.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyEnvelope {
    /// Lower corner of the TCP workspace box in the arm base frame (m).
    pub workspace_min: [f64; 3],
    /// Upper corner of the TCP workspace box (m).
    pub workspace_max: [f64; 3],
    /// Lowest TCP z allowed: the table surface plus a clearance (m).
    pub table_floor_z: f64,
    /// Largest velocity, acceleration or jerk factor a motion may ask for.
    pub max_dynamics_factor: f64,
    /// Gripper opening range (m).
    pub gripper_width: [f64; 2],
    /// Gripper speed range (m/s).
    pub gripper_speed: [f64; 2],
    /// Grasp force range (N).
    pub gripper_force: [f64; 2],
    /// Largest force-guard threshold (N).
    pub max_guard_force: f64,
    /// Most waypoints in one motion.
    pub max_waypoints: usize,
    /// Which joint limit table the arms use.
    pub robot_system: RobotSystem,
}

impl Default for SafetyEnvelope {
    fn default() -> Self {
        Self {
            workspace_min: [0.15, -0.6, 0.0],
            workspace_max: [0.80, 0.6, 0.75],
            table_floor_z: 0.02,
            max_dynamics_factor: 0.5,
            gripper_width: [0.0, 0.08],
            gripper_speed: [0.005, 0.2],
            gripper_force: [1.0, 70.0],
            max_guard_force: 60.0,
            max_waypoints: 64,
            robot_system: RobotSystem::default(),
        }
    }
}

fn in_range(what: &'static str, value: f64, [min, max]: [f64; 2]) -> Result<(), Refusal> {
    if value.is_finite() && value >= min && value <= max {
        Ok(())
    } else {
        Err(Refusal::Gripper { what, value, min, max })
    }
}

impl SafetyEnvelope {
    /// The kinematics of the configured robot system.
    pub fn kinematics(&self) -> Fr3Kinematics {
        Fr3Kinematics::new(self.robot_system)
    }

    /// Check a command without knowing the arm's state: absolute targets fully (IK seeded at
    /// the start pose), relative ones are refused with [`Refusal::NeedsState`].
    pub fn check(&self, cmd: &Command) -> Result<(), Refusal> {
        self.check_at(cmd, None, now_ms()).map(|_| ())
    }

    /// Check a command against the arm's current state (relative targets are resolved from
    /// its TCP, IK is seeded at its joints). Returns the joint goals of the motion, one per
    /// target, so a driver can execute exactly what was checked.
    pub fn check_with_state(&self, cmd: &Command, state: &ArmState) -> Result<Vec<Joints>, Refusal> {
        self.check_at(cmd, Some(state), now_ms())
    }

    /// The check with an explicit clock (Unix ms).
    pub fn check_at(&self, cmd: &Command, state: Option<&ArmState>, now: u64) -> Result<Vec<Joints>, Refusal> {
        if cmd.deadline_ms <= cmd.issued_at_ms || (!cmd.action.is_stop() && cmd.deadline_ms <= now) {
            return Err(Refusal::Deadline {
                issued_at_ms: cmd.issued_at_ms,
                deadline_ms: cmd.deadline_ms,
                now_ms: now,
            });
        }
        let (mut tcp, mut seed) = match state {
            Some(s) => (Some(pose(&s.tcp, "current TCP")?), s.q),
            None => (None, START_POSE),
        };
        match &cmd.action {
            Action::MoveCartesian { pose: target, reference, dynamics, guards } => {
                self.check_dynamics(dynamics, guards)?;
                let goal = self.check_target("target", target, *reference, tcp.as_ref(), &seed)?;
                Ok(vec![goal])
            }
            Action::MoveCartesianWaypoints { waypoints, dynamics, guards } => {
                self.check_dynamics(dynamics, guards)?;
                if waypoints.is_empty() || waypoints.len() > self.max_waypoints {
                    return Err(Refusal::Waypoints { got: waypoints.len(), max: self.max_waypoints });
                }
                let mut goals = Vec::with_capacity(waypoints.len());
                for (i, wp) in waypoints.iter().enumerate() {
                    let what = format!("waypoint {i}");
                    let goal = self.check_target(&what, &wp.pose, wp.reference, tcp.as_ref(), &seed)?;
                    // Later relative waypoints are relative to the previous one.
                    tcp = Some(self.kinematics().forward(&goal));
                    seed = goal;
                    goals.push(goal);
                }
                Ok(goals)
            }
            Action::MoveJoints { q, dynamics, guards } => {
                self.check_dynamics(dynamics, guards)?;
                let what = "joint target".to_string();
                if let Some(violation) = self.kinematics().limits.violation(q) {
                    return Err(Refusal::JointLimit { what, violation });
                }
                self.check_box(&what, &self.kinematics().forward(q))?;
                Ok(vec![*q])
            }
            Action::GripperMove { width, speed } => {
                in_range("width", *width, self.gripper_width)?;
                in_range("speed", *speed, self.gripper_speed)?;
                Ok(vec![])
            }
            Action::GripperGrasp { width, speed, force, epsilon_inner, epsilon_outer } => {
                in_range("width", *width, self.gripper_width)?;
                in_range("speed", *speed, self.gripper_speed)?;
                in_range("force", *force, self.gripper_force)?;
                in_range("epsilon_inner", *epsilon_inner, [0.0, self.gripper_width[1]])?;
                in_range("epsilon_outer", *epsilon_outer, [0.0, self.gripper_width[1]])?;
                Ok(vec![])
            }
            Action::Stop | Action::RecoverErrors | Action::GripperHoming | Action::GripperStop => Ok(vec![]),
        }
    }

    fn check_dynamics(&self, dynamics: &Dynamics, guards: &[ForceGuard]) -> Result<(), Refusal> {
        for value in [dynamics.velocity, dynamics.acceleration, dynamics.jerk] {
            if !(value.is_finite() && value > 0.0 && value <= self.max_dynamics_factor) {
                return Err(Refusal::Dynamics { value, max: self.max_dynamics_factor });
            }
        }
        for (index, guard) in guards.iter().enumerate() {
            if !(guard.above_n.is_finite() && guard.above_n > 0.0 && guard.above_n <= self.max_guard_force) {
                return Err(Refusal::Guard { index, value: guard.above_n, max: self.max_guard_force });
            }
        }
        Ok(())
    }

    fn check_target(
        &self,
        what: &str,
        target: &Pose,
        reference: Reference,
        tcp: Option<&Isometry3<f64>>,
        seed: &Joints,
    ) -> Result<Joints, Refusal> {
        let target = pose(target, what)?;
        let absolute = match (reference, tcp) {
            (Reference::Absolute, _) => target,
            (Reference::Relative, Some(current)) => resolve_target(current, &target, reference),
            (Reference::Relative, None) => return Err(Refusal::NeedsState),
        };
        self.check_box(what, &absolute)?;
        self.kinematics()
            .inverse(&absolute, seed)
            .map_err(|source| Refusal::Unreachable { what: what.to_string(), source })
    }

    fn check_box(&self, what: &str, tcp: &Isometry3<f64>) -> Result<(), Refusal> {
        let p = tcp.translation.vector;
        if p.z < self.table_floor_z {
            return Err(Refusal::BelowTable { what: what.to_string(), z: p.z, floor: self.table_floor_z });
        }
        for (i, axis) in ['x', 'y', 'z'].into_iter().enumerate() {
            let (min, max) = (self.workspace_min[i], self.workspace_max[i]);
            if !(p[i] >= min && p[i] <= max) {
                return Err(Refusal::OutsideWorkspace { what: what.to_string(), axis, value: p[i], min, max });
            }
        }
        Ok(())
    }
}

fn pose(p: &Pose, what: &str) -> Result<Isometry3<f64>, Refusal> {
    p.to_isometry().map_err(|e| Refusal::BadPose { what: what.to_string(), reason: e.to_string() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plane::CommandId;
    use agdo_core::Arm;

    fn cmd(action: Action) -> Command {
        let now = now_ms();
        Command {
            command_id: CommandId::new("c1").unwrap(),
            arm: Arm::Left,
            issued_at_ms: now,
            deadline_ms: now + 5000,
            action,
            planner: None,
        }
    }

    fn move_to(p: [f64; 3]) -> Action {
        Action::MoveCartesian {
            pose: Pose::top_down(p, 0.0),
            reference: Reference::Absolute,
            dynamics: Dynamics::uniform(0.2),
            guards: vec![],
        }
    }

    #[test]
    fn reachable_target_inside_the_box_passes() {
        let env = SafetyEnvelope::default();
        env.check(&cmd(move_to([0.45, 0.1, 0.15]))).expect("inside the envelope");
    }

    #[test]
    fn refusals_name_the_reason() {
        let env = SafetyEnvelope::default();
        assert!(matches!(env.check(&cmd(move_to([0.45, 0.0, 0.005]))), Err(Refusal::BelowTable { .. })));
        assert!(matches!(env.check(&cmd(move_to([0.45, 0.9, 0.2]))), Err(Refusal::OutsideWorkspace { axis: 'y', .. })));
        let fast = Action::MoveCartesian {
            pose: Pose::top_down([0.4, 0.0, 0.3], 0.0),
            reference: Reference::Absolute,
            dynamics: Dynamics::uniform(0.9),
            guards: vec![],
        };
        assert!(matches!(env.check(&cmd(fast)), Err(Refusal::Dynamics { .. })));
        let wide = Action::GripperMove { width: 0.12, speed: 0.1 };
        assert!(matches!(env.check(&cmd(wide)), Err(Refusal::Gripper { what: "width", .. })));
        let hard =
            Action::GripperGrasp { width: 0.01, speed: 0.1, force: 200.0, epsilon_inner: 0.005, epsilon_outer: 0.005 };
        assert!(matches!(env.check(&cmd(hard)), Err(Refusal::Gripper { what: "force", .. })));
        let joints = Action::MoveJoints {
            q: [3.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0],
            dynamics: Dynamics::uniform(0.2),
            guards: vec![],
        };
        assert!(matches!(env.check(&cmd(joints)), Err(Refusal::JointLimit { .. })));
        let rel = Action::MoveCartesian {
            pose: Pose::translation([0.0, 0.0, -0.05]),
            reference: Reference::Relative,
            dynamics: Dynamics::uniform(0.2),
            guards: vec![],
        };
        assert_eq!(env.check(&cmd(rel)), Err(Refusal::NeedsState));
        let mut late = cmd(move_to([0.45, 0.1, 0.15]));
        late.deadline_ms = late.issued_at_ms;
        assert!(matches!(env.check(&late), Err(Refusal::Deadline { .. })));
    }

    #[test]
    fn a_box_larger_than_the_reach_still_refuses_unreachable_targets() {
        let env = SafetyEnvelope { workspace_min: [-2.0; 3], workspace_max: [2.0; 3], ..SafetyEnvelope::default() };
        let err = env.check(&cmd(move_to([1.3, 0.0, 0.3]))).unwrap_err();
        assert!(matches!(err, Refusal::Unreachable { source: IkError::OutOfReach { .. }, .. }), "{err}");
    }
}
