"""The cloth world: MuJoCo steps the scene's flex cloth on the table, the grippers follow the
arms' TCP poses and widths, a closing gripper holds the cloth that is really between its
finger pads, and the camera renders RGB and aligned depth from the same state.

Grippers are kinematic (mocap bodies). While a gripper holds nothing it jumps to the newest
pose the arm reported (it touches nothing: its geoms do not collide). While it holds cloth it
follows the path of the reported poses at no more than `carry_speed`, so an arm simulator that
runs faster than this world (the in-process arms run at several times real time; folds with
self-collision step slower than real time here) cannot tear the cloth: the world plays the
motion at a physical pace and reports itself busy until it has caught up.

A closing gripper catches the cloth vertices inside the volume swept by its pads: within
`pad_half_width` of the hand's x axis, between the open fingers along its y axis, and within
`pad_half_height` of the TCP height. Each caught vertex is held by a `connect` constraint to
the hand at the offset it had when caught; the width the fingers stop at is the thickness of
the layers caught (distinct heights of the caught vertices). Opening the gripper releases
them. A gripper that closes where there is no cloth catches nothing and closes fully.

The world pauses physics when nothing holds the cloth and it has settled (its fastest vertex
slower than `settle_speed` for `settle_time`): nothing else can move it, since the grippers
do not collide. Settled means the 98th percentile of the vertex speeds stayed below
`settle_speed` for `settle_time` (below `HELD_SETTLE_FACTOR` times that while a hand holds
cloth: held cloth sways)."""

from __future__ import annotations

import collections
import math
import time

import mujoco
import numpy as np

from . import scene as scene_mod

ARMS = scene_mod.ARMS
# An arm whose reported pose has not changed for this long (on the world's clock: wall time,
# or simulated time in lockstep) is still.
STILL_AFTER_S = 0.3
# Cloth held by a hand sways and may never come to rest the way cloth on the table does; it
# counts as settled below this many times `settle_speed` (0.1 m/s: 3 mm in a 30 ms exposure).
HELD_SETTLE_FACTOR = 10.0


class PhysicsError(RuntimeError):
    """The simulation diverged or could not be built."""


def _yaw_of(q_xyzw) -> float:
    """Yaw of a top-down TCP orientation: the hand's x axis in the table plane."""
    x, y, z, w = q_xyzw
    # First column of the rotation matrix.
    r00 = 1 - 2 * (y * y + z * z)
    r10 = 2 * (x * y + z * w)
    return math.atan2(r10, r00)


class Gripper:
    """One mirrored Franka Hand."""

    def __init__(self, arm: str, base, clock=time.monotonic):
        self.arm = arm
        self.clock = clock
        self.base = np.asarray(base, dtype=float)
        self.pos = None  # world position of the TCP as simulated
        self.yaw = 0.0
        self.width = 0.08
        self.path = collections.deque()  # (world position, yaw, width) to follow
        self.latest = None  # newest reported (position, yaw, width, moving)
        self.held: list[int] = []  # cloth vertex ids
        self.caught_width = 0.0
        self.narrowest = 0.08  # narrowest reported width since the catch
        self.last_change = 0.0  # when the reported pose last changed
        self.last_sample = 0.0

    @property
    def holding(self) -> bool:
        return bool(self.held)

    def report(self, tcp_base_pos, tcp_quat, width, moving: bool):
        p = self.base + np.asarray(tcp_base_pos, dtype=float)
        now = self.clock()
        # Moving while the reported pose changes: some arm states report joint velocities only
        # during motions, so the pose is the sure sign.
        if self.latest is not None and (
            np.linalg.norm(p - self.latest[0]) > 2e-4 or abs(_yaw_of(tcp_quat) - self.latest[1]) > 1e-3
        ):
            self.last_change = now
        moving = moving or now - self.last_change < STILL_AFTER_S
        sample = (p, _yaw_of(tcp_quat), float(width), moving)
        self.latest = sample
        self.last_sample = now
        if self.pos is None:
            self.pos, self.yaw, self.width = p.copy(), sample[1], sample[2]
            return
        self.path.append(sample)

    def caught_up(self) -> bool:
        return not self.path

    def still(self) -> bool:
        if not self.caught_up():
            return False
        if self.latest is None:
            return True
        return self.clock() - self.last_change >= STILL_AFTER_S


class ClothWorld:
    """The scene's MuJoCo model and data, the grippers, and rendering."""

    def __init__(self, scene: dict, render: bool = True):
        self.scene = scene
        # The world's clock: wall time while it runs free beside arms that keep their own,
        # simulated time (`clock_time`, advanced by `advance_to`) in lockstep.
        self.clock_time = 0.0
        self.lockstep = False
        try:
            self.model = mujoco.MjModel.from_xml_string(scene_mod.build_xml(scene))
        except Exception as e:  # noqa: BLE001 - MuJoCo raises ValueError or its own errors
            raise PhysicsError(f"building the MuJoCo model of {scene['category']}: {e}") from e
        self.data = mujoco.MjData(self.model)
        m = self.model
        body = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)  # noqa: E731
        self.n = len(scene["cloth"]["vertices"])
        self.vbody = np.array([body(f"{scene_mod.CLOTH}_{i}") for i in range(self.n)])
        if (self.vbody < 0).any():
            raise PhysicsError("cloth vertex bodies missing from the compiled model")
        # Each vertex body has three slide joints: its dofs.
        dofs = []
        for b in self.vbody:
            start, count = m.body_dofadr[b], m.body_dofnum[b]
            dofs.extend(range(start, start + count))
        self.vdofs = np.array(dofs, dtype=int)
        self.mocap = {}
        for arm in ARMS:
            self.mocap[arm] = [m.body_mocapid[body(f"{arm}_hand")]] + [m.body_mocapid[body(f"{arm}_finger_{k}")] for k in range(2)]
        eq = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, name)  # noqa: E731
        held = int(scene["gripper"]["max_held"])
        self.slots = {arm: [eq(f"{arm}_hold_{k}") for k in range(held)] for arm in ARMS}
        self.tuck_slots = [eq(f"tuck_{k}") for k in range(len(scene["cloth"]["tucked"]))]
        self.tucked = list(scene["cloth"]["tucked"])
        self.grippers = {arm: Gripper(arm, scene[f"{arm}_base"], self.now) for arm in ARMS}
        for arm in ARMS:
            # Out of the way until the arm reports where it is.
            self._place_gripper(arm, self.grippers[arm].base + np.array([0.3, 0.0, 0.5]), 0.0, 0.08)
        ph = scene["physics"]
        self.dt = m.opt.timestep
        self.settle_speed = ph["settle_speed"]
        self.settle_steps = max(1, int(round(ph["settle_time"] / self.dt)))
        self.carry_speed = ph["carry_speed"]
        self.quiet_steps = 0
        self.frozen = False
        self.sim_time = 0.0
        self.steps = 0
        self.wall_in_physics = 0.0
        self.tuck_origin = None
        self.start_vertices = None
        self.error: str | None = None
        self.renderer = None
        self.depth_renderer = None
        if render:
            intr = scene["intrinsics"]
            self.renderer = mujoco.Renderer(m, intr["height"], intr["width"])
            self.depth_renderer = mujoco.Renderer(m, intr["height"], intr["width"])
            self.depth_renderer.enable_depth_rendering()
        mujoco.mj_forward(m, self.data)

    def now(self) -> float:
        """The world's clock in seconds: simulated in lockstep, else wall (monotonic)."""
        return self.clock_time if self.lockstep else time.monotonic()

    def start_clock(self):
        """Lockstep from now on: the world's clock is simulated time from 0, moved only by
        `advance_to`."""
        self.lockstep = True
        self.clock_time = 0.0

    def advance_to(self, t: float):
        """Lockstep: bring the world to simulated time `t` (s from the clock's start), one
        physics step at a time (none while the cloth rests untouched); the grippers follow
        what was reported."""
        while self.clock_time + self.dt <= t + 1e-9 and not self.error:
            self.clock_time += self.dt
            self.step(1)
        # Whatever is left of the interval (less than a step) carries over to the next call.

    # -- state ---------------------------------------------------------------------------
    def vertices(self) -> np.ndarray:
        return self.data.xpos[self.vbody].copy()

    def max_speed(self) -> float:
        """Speed of the fastest vertex (m/s)."""
        v = self.data.qvel[self.vdofs]
        return float(np.abs(v).max()) if v.size else 0.0

    def settling_speed(self) -> float:
        """The 98th percentile of vertex speeds (m/s): the cloth as a whole, not one vertex
        that chatters against a layer or the table."""
        v = self.data.qvel[self.vdofs]
        if not v.size:
            return 0.0
        n = v.size // 3
        speeds = np.linalg.norm(v[: 3 * n].reshape(n, 3), axis=1)
        return float(np.percentile(speeds, 98))

    @property
    def settled(self) -> bool:
        return self.quiet_steps >= self.settle_steps

    def holding(self) -> bool:
        return any(g.holding for g in self.grippers.values()) or bool(self.tucked and self.tuck_origin is not None)

    def arms_still(self) -> bool:
        return all(g.still() for g in self.grippers.values())

    def busy(self) -> bool:
        """Whether physics must run: something holds the cloth, it moves, or a held path is queued."""
        return self.holding() or not self.settled or any(g.path and g.holding for g in self.grippers.values())

    # -- grippers ------------------------------------------------------------------------
    def _place_gripper(self, arm: str, pos, yaw: float, width: float):
        d = self.data
        hand, f0, f1 = self.mocap[arm]
        q = scene_mod.yaw_quat(yaw)
        d.mocap_pos[hand] = pos
        d.mocap_quat[hand] = q
        # Fingers close along the hand's y axis (turned by yaw in the table plane).
        axis = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        half = max(width, 0.0) / 2 + 0.004
        d.mocap_pos[f0] = pos + axis * half
        d.mocap_pos[f1] = pos - axis * half
        d.mocap_quat[f0] = q
        d.mocap_quat[f1] = q
        g = self.grippers[arm]
        g.pos, g.yaw, g.width = np.asarray(pos, dtype=float).copy(), yaw, width

    def _advance_gripper(self, g: Gripper, dt: float):
        """Move one gripper along its reported path for `dt` seconds of simulated time."""
        if not g.path:
            return
        if not g.holding:
            # Nothing held: jump to the newest report, opening or closing events included.
            p, yaw, width, _ = g.path[-1]
            g.path.clear()
            self._place_gripper(g.arm, p, yaw, width)
            return
        budget = self.carry_speed * dt
        pos, yaw, width = g.pos.copy(), g.yaw, g.width
        while g.path and budget > 0:
            p, y, wdt, _ = g.path[0]
            # The fingers close onto the cloth after the catch; once they open again by more
            # than 5 mm they let go: release here, the rest of the path is free motion.
            g.narrowest = min(g.narrowest, wdt)
            width = wdt
            if wdt > g.narrowest + 0.005:
                g.path.popleft()
                self._place_gripper(g.arm, pos, yaw, wdt)
                self.release(g.arm)
                return
            step = p - pos
            dist = float(np.linalg.norm(step))
            if dist <= budget:
                pos, yaw = p, y
                budget -= dist
                g.path.popleft()
            else:
                frac = budget / dist
                pos = pos + step * frac
                yaw = yaw + (y - yaw) * frac
                budget = 0
        self._place_gripper(g.arm, pos, yaw, width)

    def catch(self, arm: str, opening: float | None = None) -> dict:
        """Close `arm`'s gripper where it is now: hold the cloth between its pads."""
        g = self.grippers[arm]
        gs = self.scene["gripper"]
        if g.pos is None:
            return {"width": 0.0, "vertices": 0, "layers": 0, "reason": "the arm has not reported its pose"}
        self.release(arm)
        verts = self.vertices()
        rel = verts - g.pos
        cx, sy = math.cos(g.yaw), math.sin(g.yaw)
        along_x = rel[:, 0] * cx + rel[:, 1] * sy
        along_y = -rel[:, 0] * sy + rel[:, 1] * cx
        half_open = (opening if opening is not None else g.width) / 2
        inside = (
            (np.abs(along_x) <= gs["pad_half_width"])
            & (np.abs(along_y) <= half_open)
            & (np.abs(rel[:, 2]) <= gs["pad_half_height"])
        )
        ids = np.nonzero(inside)[0]
        if ids.size == 0:
            return {"width": 0.0, "vertices": 0, "layers": 0}
        # The vertices nearest the closing line are pinched first.
        order = ids[np.argsort(np.abs(along_x[ids]) + 0.25 * np.abs(along_y[ids]))]
        chosen = [int(i) for i in order[: len(self.slots[arm])]]
        thickness = self.scene["cloth"]["material"]["thickness"]
        zs = np.sort(verts[chosen, 2])
        layers = 1 + int(np.sum(np.diff(zs) > 0.6 * thickness))
        m, d = self.model, self.data
        for slot, v in zip(self.slots[arm], chosen):
            m.eq_obj2id[slot] = self.vbody[v]
            # Anchor in the hand's frame at the vertex's offset (and zero on the vertex), so
            # the constraint holds the cloth where it was caught instead of dragging it.
            local = np.zeros(3)
            mujoco.mju_rotVecQuat(local, rel[v], self._inverse(d.mocap_quat[self.mocap[arm][0]]))
            m.eq_data[slot, :6] = 0.0
            m.eq_data[slot, 0:3] = local
            d.eq_active[slot] = 1
        g.held = chosen
        g.caught_width = min(layers * thickness, gs["max_width"])
        g.narrowest = g.width
        self.frozen = False
        self.quiet_steps = 0
        if self.tucked and self.tuck_origin is None:
            self.tuck_origin = g.pos.copy()
        return {"width": g.caught_width, "vertices": len(chosen), "layers": layers}

    @staticmethod
    def _inverse(q):
        return np.array([q[0], -q[1], -q[2], -q[3]])

    def release(self, arm: str):
        g = self.grippers[arm]
        for slot in self.slots[arm]:
            self.data.eq_active[slot] = 0
        if g.held:
            self.quiet_steps = 0
            self.frozen = False
        g.held = []
        g.caught_width = 0.0

    # -- stepping ------------------------------------------------------------------------
    def step(self, n: int = 10):
        """Advance the world by up to n physics steps (none while frozen)."""
        if self.error:
            return
        for g in self.grippers.values():
            if g.path and not g.holding:
                self._advance_gripper(g, self.dt)
        if not self.busy():
            self.frozen = True
            return
        self.frozen = False
        t0 = time.perf_counter()
        m, d = self.model, self.data
        try:
            for _ in range(n):
                for g in self.grippers.values():
                    self._advance_gripper(g, self.dt)
                self._untuck()
                mujoco.mj_step(m, d)
                self.sim_time += self.dt
                self.steps += 1
                limit = self.settle_speed * (HELD_SETTLE_FACTOR if self.holding() else 1.0)
                if self.settling_speed() < limit:
                    self.quiet_steps += 1
                else:
                    self.quiet_steps = 0
        except mujoco.FatalError as e:
            self.error = f"physics failed at t = {self.sim_time:.3f} s: {e}"
            return
        finally:
            self.wall_in_physics += time.perf_counter() - t0
        v = d.qvel[self.vdofs]
        if not np.all(np.isfinite(v)) or (v.size and np.abs(v).max() > 50.0):
            self.error = f"the cloth diverged at t = {self.sim_time:.3f} s (vertex speed {np.abs(v).max():.1f} m/s)"

    def _untuck(self):
        """A tissue's tucked end slides out of the box once the sheet is pulled far enough."""
        if not self.tucked or self.tuck_origin is None:
            return
        holder = next((g for g in self.grippers.values() if g.holding), None)
        if holder is None:
            return
        if np.linalg.norm(holder.pos - self.tuck_origin) >= self.scene["cloth"]["release_after_m"]:
            for slot in self.tuck_slots:
                self.data.eq_active[slot] = 0
            self.tucked = []

    def settle(self, max_time: float = 3.0) -> bool:
        """Step until the cloth has settled (at most `max_time` simulated seconds)."""
        self.quiet_steps = 0
        end = self.sim_time + max_time
        while self.sim_time < end and not self.error:
            self.step(10)
            if self.settled and not self.holding():
                return True
        return self.settled

    # -- camera --------------------------------------------------------------------------
    def render(self, rng=None):
        """RGB (uint8, H x W x 3) and depth in millimetres (uint16, 0 = no data)."""
        if self.renderer is None:
            raise PhysicsError("this world was built without a renderer")
        # Grippers may have moved while physics paused: bring the body poses up to date.
        mujoco.mj_kinematics(self.model, self.data)
        self.renderer.update_scene(self.data, camera="cam")
        rgb = self.renderer.render().copy()
        self.depth_renderer.update_scene(self.data, camera="cam")
        depth = self.depth_renderer.render().astype(np.float64)
        if rng is not None:
            noise = self.scene["physics"]["depth_noise"]
            depth = depth + rng.normal(0.0, noise, depth.shape)
            rgb = np.clip(rgb.astype(np.int16) + rng.integers(-3, 4, rgb.shape), 0, 255).astype(np.uint8)
        mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
        return rgb, mm
