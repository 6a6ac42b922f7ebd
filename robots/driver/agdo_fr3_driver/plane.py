"""The FR3 command plane as the driver sees it (mirror of agdo-robots `plane`).

Keys per rig and arm: ``<prefix>/<rig>/arm/<arm>/{cmd,status,state,alive}`` and one token per
planner, ``<prefix>/<rig>/planner/alive/<name>`` (the rig lease and the deadman, see
``LeaseBook``). Payloads are JSON; the Zenoh encoding carries the schema id
(``application/json;fr3.cmd/1``). Poses are in the arm base frame, metres, quaternions xyzw;
times are Unix milliseconds.
"""

from __future__ import annotations

import math
import re
import time

CMD_SCHEMA = "fr3.cmd/1"
REPLY_SCHEMA = "fr3.reply/1"
STATUS_SCHEMA = "fr3.status/1"
STATE_SCHEMA = "fr3.state/1"

ARMS = ("left", "right")
ACTIONS = {
    "move_cartesian": {"pose", "reference", "dynamics", "guards"},
    "move_cartesian_waypoints": {"waypoints", "dynamics", "guards"},
    "move_joints": {"q", "dynamics", "guards"},
    "stop": set(),
    "recover_errors": set(),
    "gripper_homing": set(),
    "gripper_move": {"width", "speed"},
    "gripper_grasp": {"width", "speed", "force", "epsilon_inner", "epsilon_outer"},
    "gripper_stop": set(),
}
MOVES = {"move_cartesian", "move_cartesian_waypoints", "move_joints"}
TERMINAL = {"succeeded", "aborted", "canceled", "rejected"}
_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
_NAME = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
MAX_MESSAGE_BYTES = 64 << 10


class CommandError(ValueError):
    """A command that does not follow the schema."""


def now_ms() -> int:
    return int(time.time() * 1000)


def encoding(schema: str) -> str:
    return f"application/json;{schema}"


class RigKeys:
    def __init__(self, prefix: str, rig: str):
        for what, value, slash in (("key prefix", prefix, True), ("rig name", rig, False)):
            pattern = r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$" if slash else r"^[A-Za-z0-9_\-]+$"
            if not re.match(pattern, value) or len(value) > 64:
                raise ValueError(f"{what} `{value}` is invalid")
        self.prefix, self.rig = prefix, rig

    def arm(self, arm: str, leaf: str) -> str:
        return f"{self.prefix}/{self.rig}/arm/{arm}/{leaf}"

    def planner_alive(self, name: str) -> str:
        return f"{self.prefix}/{self.rig}/planner/alive/{name}"

    def planner_alive_all(self) -> str:
        return f"{self.prefix}/{self.rig}/planner/alive/*"

    def planner_of(self, key: str):
        """The planner name of a planner token key of this rig, or None."""
        head = f"{self.prefix}/{self.rig}/planner/alive/"
        name = key[len(head):] if key.startswith(head) else None
        return name if name is not None and _NAME.fullmatch(name) else None


class LeaseBook:
    """The planners present, oldest first, with their token counts (mirror of agdo-robots
    `lease::LeaseBook`): the oldest holds the rig lease; each planner's own token counts for
    the deadman of its motions."""

    def __init__(self):
        self.present: list[list] = []

    def apply(self, name: str, put: bool):
        for entry in self.present:
            if entry[0] == name:
                entry[1] += 1 if put else -1
                if entry[1] == 0:
                    self.present.remove(entry)
                return
        if put:
            self.present.append([name, 1])

    def holder(self):
        return self.present[0][0] if self.present else None

    def is_present(self, name) -> bool:
        return any(n == name for n, _ in self.present)

    def refusal(self, rig: str, planner):
        return lease_refusal(rig, self.holder(), planner)


def lease_refusal(rig: str, holder, planner):
    """Why a command from `planner` may not run while `holder` holds the rig (None: it may)."""
    if holder is None or planner == holder:
        return None
    if planner is None:
        return f"rig `{rig}` is held by planner `{holder}`; the command names no planner"
    return f"rig `{rig}` is held by planner `{holder}`; planner `{planner}` may not command it"


def _finite(values, what: str, n: int | None = None) -> list[float]:
    if not isinstance(values, list) or (n is not None and len(values) != n):
        raise CommandError(f"{what} must be a list of {n} numbers")
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise CommandError(f"{what} must hold finite numbers")
        out.append(float(v))
    return out


def check_pose(pose, what: str) -> dict:
    if not isinstance(pose, dict) or set(pose) != {"position", "orientation"}:
        raise CommandError(f"{what} must have exactly `position` and `orientation`")
    p = _finite(pose["position"], f"{what}.position", 3)
    q = _finite(pose["orientation"], f"{what}.orientation", 4)
    norm = math.sqrt(sum(c * c for c in q))
    if abs(norm - 1.0) > 1e-3:
        raise CommandError(f"{what}.orientation must be a unit quaternion [x, y, z, w]")
    return {"position": p, "orientation": [c / norm for c in q]}


def parse_command(msg) -> dict:
    """Validate a decoded command dict (same rules as the Rust side, unknown fields refused)."""
    if not isinstance(msg, dict):
        raise CommandError("command must be a JSON object")
    fields = {"command_id", "arm", "issued_at_ms", "deadline_ms", "action"}
    if not fields <= set(msg) <= fields | {"planner"}:
        raise CommandError(f"command fields must be {sorted(fields)} and optionally `planner`, got {sorted(msg)}")
    planner = msg.get("planner")
    if planner is not None and (not isinstance(planner, str) or not _NAME.fullmatch(planner)):
        raise CommandError("planner must be 1 to 64 letters, digits, `_` or `-`")
    if not isinstance(msg["command_id"], str) or not _ID.fullmatch(msg["command_id"]):
        raise CommandError("command_id must be 1 to 64 letters, digits, `_`, `-` or `.`")
    if msg["arm"] not in ARMS:
        raise CommandError("arm must be left or right")
    for t in ("issued_at_ms", "deadline_ms"):
        if isinstance(msg[t], bool) or not isinstance(msg[t], int) or msg[t] < 0:
            raise CommandError(f"{t} must be a non-negative integer")
    action = msg["action"]
    if not isinstance(action, dict) or action.get("type") not in ACTIONS:
        raise CommandError(f"action.type must be one of {sorted(ACTIONS)}")
    kind = action["type"]
    extra = set(action) - {"type"} - ACTIONS[kind]
    if extra:
        raise CommandError(f"{kind}: unknown fields {sorted(extra)}")
    a = dict(action)
    if kind in MOVES:
        d = a.get("dynamics", {"velocity": 0.2, "acceleration": 0.2, "jerk": 0.2})
        if not isinstance(d, dict) or set(d) != {"velocity", "acceleration", "jerk"}:
            raise CommandError("dynamics must have velocity, acceleration and jerk")
        a["dynamics"] = dict(zip(("velocity", "acceleration", "jerk"), _finite([d["velocity"], d["acceleration"], d["jerk"]], "dynamics")))
        guards = a.get("guards", [])
        if not isinstance(guards, list):
            raise CommandError("guards must be a list")
        for i, g in enumerate(guards):
            if not isinstance(g, dict) or set(g) != {"axis", "above_n"} or g["axis"] not in ("x", "y", "z", "norm"):
                raise CommandError(f"guard {i} must be {{axis: x|y|z|norm, above_n}}")
            _finite([g["above_n"]], f"guard {i}.above_n")
        a["guards"] = guards
    if kind == "move_cartesian":
        a["pose"] = check_pose(a.get("pose"), "pose")
        a["reference"] = a.get("reference", "absolute")
    elif kind == "move_cartesian_waypoints":
        wps = a.get("waypoints")
        if not isinstance(wps, list):
            raise CommandError("waypoints must be a list")
        checked = []
        for i, wp in enumerate(wps):
            if not isinstance(wp, dict) or not set(wp) <= {"pose", "reference"} or "pose" not in wp:
                raise CommandError(f"waypoint {i} must be {{pose, reference}}")
            checked.append({"pose": check_pose(wp["pose"], f"waypoint {i}"), "reference": wp.get("reference", "absolute")})
        a["waypoints"] = checked
    elif kind == "move_joints":
        a["q"] = _finite(a.get("q"), "q", 7)
    elif kind in ("gripper_move", "gripper_grasp"):
        for f in ("width", "speed") + (("force",) if kind == "gripper_grasp" else ()):
            if f not in a:
                raise CommandError(f"{kind} needs `{f}`")
            _finite([a[f]], f)
        if kind == "gripper_grasp":
            a.setdefault("epsilon_inner", 0.005)
            a.setdefault("epsilon_outer", 0.005)
    for wp in a.get("waypoints", []) + ([a] if kind == "move_cartesian" else []):
        if wp["reference"] not in ("absolute", "relative"):
            raise CommandError("reference must be absolute or relative")
    out = dict(msg)
    out["action"] = a
    return out


def status_event(command_id, arm, status, errors=(), reason=None, guard=None) -> dict:
    return {
        "command_id": command_id,
        "arm": arm,
        "status": status,
        "stamp_ms": now_ms(),
        "errors": list(errors),
        "reason": reason,
        "guard_triggered": guard,
    }


def reply(command_id, arm, accepted, reason=None, duplicate=False, last_status=None) -> dict:
    return {
        "command_id": command_id,
        "arm": arm,
        "accepted": accepted,
        "reason": reason,
        "duplicate": duplicate,
        "last_status": last_status,
    }
