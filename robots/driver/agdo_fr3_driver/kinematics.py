"""FR3 kinematics in numpy, the same model as agdo-robots `kinematics`: modified DH table,
flange d = 0.107 m, Franka Hand at -pi/4 about z with its TCP 0.1034 m beyond the flange;
damped-least-squares inverse kinematics inside the joint limits (system >= 5.9 by default)."""

from __future__ import annotations

import math

import numpy as np

DH = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
]
FLANGE_D = 0.107
HAND_TCP_D = 0.1034
HAND_YAW = -math.pi / 4
REACH = 0.855
SHOULDER_Z = 0.333
START_POSE = [0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4]
LIMITS = {
    "v5_9_or_later": (
        [-2.9007, -1.8361, -2.9007, -3.0770, -2.8763, 0.4398, -3.0508],
        [2.9007, 1.8361, 2.9007, -0.1169, 2.8763, 4.6216, 3.0508],
    ),
    "before_5_9": (
        [-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159],
        [2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159],
    ),
}


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _t(x, y, z):
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


HAND = _t(0, 0, HAND_TCP_D) @ _rz(HAND_YAW)


def joint_frames(q):
    frames, t = [], np.eye(4)
    for (a, d, alpha), qi in zip(DH, q):
        t = t @ _rx(alpha) @ _t(a, 0, 0) @ _rz(qi) @ _t(0, 0, d)
        frames.append(t)
    frames.append(t @ _t(0, 0, FLANGE_D))
    return frames


def forward(q) -> np.ndarray:
    """4x4 pose of the hand TCP in the arm base frame."""
    return joint_frames(q)[-1] @ HAND


def jacobian(q) -> np.ndarray:
    frames = joint_frames(q)
    tcp = (frames[-1] @ HAND)[:3, 3]
    jac = np.zeros((6, 7))
    for i in range(7):
        z = frames[i][:3, 2]
        jac[:3, i] = np.cross(z, tcp - frames[i][:3, 3])
        jac[3:, i] = z
    return jac


def quat_to_matrix(xyzw) -> np.ndarray:
    x, y, z, w = xyzw
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(r) -> list[float]:
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    return [x, y, z, w]


def pose_matrix(pose: dict) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(pose["orientation"])
    m[:3, 3] = pose["position"]
    return m


def matrix_pose(m) -> dict:
    return {"position": [float(v) for v in m[:3, 3]], "orientation": [float(v) for v in matrix_to_quat(m[:3, :3])]}


def _rotation_error(target, current) -> np.ndarray:
    r = target @ current.T
    angle = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1) / 2)))
    if angle < 1e-9:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    n = np.linalg.norm(axis)
    if n < 1e-9:  # angle near pi: pick the axis from the symmetric part
        axis = np.sqrt(np.maximum(np.diag(r) + 1, 0) / 2)
        return axis * angle
    return axis / n * angle


class IkError(ValueError):
    pass


ITERATIONS = 300
POLISH_ITERATIONS = 1000
POLISH_WITHIN = 0.002
FIXED_SEEDS = ([0.5, -0.3, -0.5, -2.0, 0.3, 1.9, 0.4], [-0.5, 0.3, 0.5, -1.6, -0.3, 1.5, 1.2])


def _solve_from(target, start, q_min, q_max, middle, iterations, pos_tol, rot_tol):
    q = np.clip(np.array(start, dtype=float), q_min + 1e-4, q_max - 1e-4)
    for _ in range(iterations + 1):
        cur = forward(q)
        err = np.concatenate([target[:3, 3] - cur[:3, 3], _rotation_error(target[:3, :3], cur[:3, :3])])
        pe, re_ = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
        if (pe <= pos_tol and re_ <= rot_tol) or _ == iterations:
            break
        closeness = min(pe + 0.1 * re_, 0.05) / 0.05
        lam = 0.05 * max(closeness, 0.02)
        jac = jacobian(q)
        pinv = jac.T @ np.linalg.inv(jac @ jac.T + lam * lam * np.eye(6))
        step = pinv @ err + (np.eye(7) - pinv @ jac) @ (0.02 * closeness * (middle - q))
        largest = np.max(np.abs(step))
        if largest > 0.3:
            step *= 0.3 / largest
        q = np.clip(q + step, q_min + 1e-4, q_max - 1e-4)
    return q, pe, re_


def inverse(target: np.ndarray, seed, system: str = "v5_9_or_later", pos_tol=1e-4, rot_tol=1e-3):
    """Joints within the limits reaching `target` (4x4), or IkError naming why not. Tries the
    seed and fixed seeds, then follows the closest attempt on (as agdo-robots does, so that
    both sides agree on what is reachable)."""
    q_min, q_max = (np.array(v) for v in LIMITS[system])
    flange = target @ np.linalg.inv(HAND)
    distance = float(np.linalg.norm(flange[:3, 3] - np.array([0, 0, SHOULDER_Z])))
    if distance > REACH:
        raise IkError(f"target is out of reach: flange {distance:.3f} m from the shoulder, reach is {REACH} m")
    middle = (q_min + q_max) / 2

    best = None
    for start in (seed, START_POSE, middle, *FIXED_SEEDS):
        q, pe, re_ = _solve_from(target, start, q_min, q_max, middle, ITERATIONS, pos_tol, rot_tol)
        if pe <= pos_tol and re_ <= rot_tol:
            return q.tolist()
        if best is None or pe + 0.1 * re_ < best[1] + 0.1 * best[2]:
            best = (q, pe, re_)
    _, pe_best, re_best = best
    if pe_best < POLISH_WITHIN:
        q, pe, re_ = _solve_from(target, best[0], q_min, q_max, middle, POLISH_ITERATIONS, pos_tol, rot_tol)
        if pe <= pos_tol and re_ <= rot_tol:
            return q.tolist()
        pe_best, re_best = min(pe, pe_best), min(re_, re_best)
    raise IkError(f"no joint solution within the limits: best attempt misses by {pe_best:.4f} m and {re_best:.4f} rad")
