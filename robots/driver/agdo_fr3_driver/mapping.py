"""Commands of the plane onto franky: motions with their relative dynamics factors, force
guards as reactions that switch to a stop motion, and the gripper calls. `franky` is passed
in (the real module, or a stand-in in unit tests) so the mapping is testable on its own."""

from __future__ import annotations

import numpy as np

from . import kinematics


def dynamics_factor(franky, dynamics: dict):
    return franky.RelativeDynamicsFactor(dynamics["velocity"], dynamics["acceleration"], dynamics["jerk"])


def affine(franky, matrix: np.ndarray):
    pose = kinematics.matrix_pose(matrix)
    return franky.Affine(pose["position"], pose["orientation"])


def guard_condition(franky, guard: dict):
    m, t = franky.Measure, float(guard["above_n"])
    axis = guard["axis"]
    if axis == "norm":
        return m.FORCE_X * m.FORCE_X + m.FORCE_Y * m.FORCE_Y + m.FORCE_Z * m.FORCE_Z > t * t
    measure = {"x": m.FORCE_X, "y": m.FORCE_Y, "z": m.FORCE_Z}[axis]
    return (measure > t) | (measure < -t)


def motion(franky, cmd: dict, targets: list, fired: list):
    """The franky motion of an arm command; guard `i` appends `i` to `fired` when it stops it."""
    a = cmd["action"]
    factor = dynamics_factor(franky, a["dynamics"])
    if a["type"] == "move_cartesian":
        m = franky.CartesianMotion(affine(franky, targets[0]), franky.ReferenceType.Absolute, factor)
        stop, reaction = franky.CartesianStopMotion, franky.CartesianPoseReaction
    elif a["type"] == "move_cartesian_waypoints":
        waypoints = [franky.CartesianWaypoint(affine(franky, t), franky.ReferenceType.Absolute) for t in targets]
        m = franky.CartesianWaypointMotion(waypoints, relative_dynamics_factor=factor)
        stop, reaction = franky.CartesianStopMotion, franky.CartesianPoseReaction
    elif a["type"] == "move_joints":
        m = franky.JointMotion(franky.JointState(np.array(a["q"])), franky.ReferenceType.Absolute, factor)
        stop, reaction = franky.JointStopMotion, franky.JointPositionReaction
    else:
        raise ValueError(f"{a['type']} is not an arm motion")
    for i, guard in enumerate(a["guards"]):
        r = reaction(guard_condition(franky, guard), stop())
        r.register_callback(lambda _state, _rel, _abs, i=i: fired.append(i))
        m.add_reaction(r)
    return m


def gripper_call(gripper, action: dict):
    """Start the gripper action; returns a future with `wait(timeout)` and `get()` -> bool."""
    kind = action["type"]
    if kind == "gripper_homing":
        return gripper.homing_async()
    if kind == "gripper_move":
        return gripper.move_async(action["width"], action["speed"])
    if kind == "gripper_grasp":
        return gripper.grasp_async(
            action["width"], action["speed"], action["force"], action["epsilon_inner"], action["epsilon_outer"]
        )
    if kind == "gripper_stop":
        return gripper.stop_async()
    raise ValueError(f"{kind} is not a gripper action")


def error_flags(errors) -> list[str]:
    """Names of the active error flags of a franky `Errors` object."""
    return sorted(n for n in dir(errors) if not n.startswith("_") and getattr(errors, n, False) is True)


MODES = {
    "Other": "other",
    "Idle": "idle",
    "Move": "move",
    "Guiding": "guiding",
    "Reflex": "reflex",
    "UserStopped": "user_stopped",
    "AutomaticErrorRecovery": "automatic_error_recovery",
}


def robot_mode(mode) -> str:
    return MODES.get(getattr(mode, "name", str(mode)), "other")
