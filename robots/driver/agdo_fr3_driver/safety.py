"""The safety envelope the driver enforces before any motion (mirror of agdo-robots `safety`):
workspace box and table floor for the TCP in the arm base frame, maximum dynamics factor,
gripper width/speed/force ranges, guard thresholds, and joint limits through the inverse
kinematics. The Franka user stop stays the safety device of the cell."""

from __future__ import annotations

import numpy as np

from . import kinematics
from .plane import now_ms

DEFAULTS = {
    "workspace_min": [0.15, -0.6, 0.0],
    "workspace_max": [0.80, 0.6, 0.75],
    "table_floor_z": 0.02,
    "max_dynamics_factor": 0.5,
    "gripper_width": [0.0, 0.08],
    "gripper_speed": [0.005, 0.2],
    "gripper_force": [1.0, 70.0],
    "max_guard_force": 60.0,
    "max_waypoints": 64,
    "robot_system": "v5_9_or_later",
}


class Refusal(ValueError):
    """A command outside the envelope; the message names the reason."""


def resolve(current: np.ndarray, target: np.ndarray, reference: str) -> np.ndarray:
    """Absolute target, or relative: translation added in the base frame, rotation about the TCP."""
    if reference == "absolute":
        return target
    out = np.eye(4)
    out[:3, 3] = current[:3, 3] + target[:3, 3]
    out[:3, :3] = current[:3, :3] @ target[:3, :3]
    return out


class Envelope:
    def __init__(self, settings: dict | None = None):
        cfg = dict(DEFAULTS)
        unknown = set(settings or {}) - set(DEFAULTS)
        if unknown:
            raise ValueError(f"safety: unknown fields {sorted(unknown)}")
        cfg.update(settings or {})
        if cfg["robot_system"] not in kinematics.LIMITS:
            raise ValueError(f"safety.robot_system must be one of {sorted(kinematics.LIMITS)}")
        self.cfg = cfg

    def _range(self, what, value, bounds):
        lo, hi = bounds
        if not (lo <= value <= hi):
            raise Refusal(f"gripper {what} {value} is outside [{lo}, {hi}]")

    def _box(self, what, tcp: np.ndarray):
        p = tcp[:3, 3]
        floor = self.cfg["table_floor_z"]
        if p[2] < floor:
            raise Refusal(f"{what}: TCP z = {p[2]:.3f} m is below the table floor {floor:.3f} m")
        for i, axis in enumerate("xyz"):
            lo, hi = self.cfg["workspace_min"][i], self.cfg["workspace_max"][i]
            if not (lo <= p[i] <= hi):
                raise Refusal(f"{what}: TCP {axis} = {p[i]:.3f} m is outside the workspace [{lo:.3f}, {hi:.3f}]")

    def _dynamics(self, action):
        top = self.cfg["max_dynamics_factor"]
        for v in action["dynamics"].values():
            if not (0 < v <= top):
                raise Refusal(f"dynamics factor {v} must lie in (0, {top}]")
        for i, g in enumerate(action["guards"]):
            if not (0 < g["above_n"] <= self.cfg["max_guard_force"]):
                raise Refusal(f"force guard {i}: threshold {g['above_n']} N must lie in (0, {self.cfg['max_guard_force']}] N")

    def check(self, cmd: dict, q_now, tcp_now: np.ndarray, now: int | None = None) -> list[np.ndarray]:
        """Refusal or the absolute TCP targets (4x4) of the motion, in order."""
        now = now_ms() if now is None else now
        a = cmd["action"]
        stop = a["type"] in ("stop", "gripper_stop")
        if cmd["deadline_ms"] <= cmd["issued_at_ms"] or (not stop and cmd["deadline_ms"] <= now):
            raise Refusal(f"deadline {cmd['deadline_ms']} is not after the issue time or has passed (now {now})")
        system = self.cfg["robot_system"]
        kind = a["type"]
        if kind in ("move_cartesian", "move_cartesian_waypoints"):
            self._dynamics(a)
            wps = [{"pose": a["pose"], "reference": a["reference"]}] if kind == "move_cartesian" else a["waypoints"]
            if not (1 <= len(wps) <= self.cfg["max_waypoints"]):
                raise Refusal(f"a waypoint motion needs 1 to {self.cfg['max_waypoints']} waypoints, got {len(wps)}")
            targets, current, seed = [], tcp_now, list(q_now)
            for i, wp in enumerate(wps):
                what = "target" if kind == "move_cartesian" else f"waypoint {i}"
                target = resolve(current, kinematics.pose_matrix(wp["pose"]), wp["reference"])
                self._box(what, target)
                try:
                    seed = kinematics.inverse(target, seed, system)
                except kinematics.IkError as e:
                    raise Refusal(f"{what}: {e}") from None
                targets.append(target)
                current = target
            return targets
        if kind == "move_joints":
            self._dynamics(a)
            lo, hi = kinematics.LIMITS[system]
            for i, v in enumerate(a["q"]):
                if not (lo[i] <= v <= hi[i]):
                    raise Refusal(f"joint target: joint {i + 1} at {v:.4f} rad is outside [{lo[i]:.4f}, {hi[i]:.4f}]")
            target = kinematics.forward(a["q"])
            self._box("joint target", target)
            return [target]
        if kind == "gripper_move":
            self._range("width", a["width"], self.cfg["gripper_width"])
            self._range("speed", a["speed"], self.cfg["gripper_speed"])
        if kind == "gripper_grasp":
            self._range("width", a["width"], self.cfg["gripper_width"])
            self._range("speed", a["speed"], self.cfg["gripper_speed"])
            self._range("force", a["force"], self.cfg["gripper_force"])
        return []
