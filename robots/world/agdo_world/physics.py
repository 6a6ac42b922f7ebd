"""The cloth world: MuJoCo steps the scene's flex cloth on the table, the grippers follow the
arms' TCP poses and widths, a closing gripper holds the cloth that is really between its
finger pads, and the camera renders RGB and aligned depth from the same state.

Grippers are kinematic (mocap bodies). While a gripper holds nothing it jumps to the newest
pose the arm reported (it touches nothing: its geoms do not collide). While it holds cloth it
follows the path of the reported poses at no more than `carry_speed`, so an arm simulator that
runs faster than this world (the in-process arms run at several times real time; folds with
self-collision step slower than real time here) cannot tear the cloth: the world plays the
motion at a physical pace and reports itself busy until it has caught up.

The hand is a Franka Hand (`scene["gripper"]`, see `GripperScene` in agdo's
`core/src/world/scene.rs`): two fingers closing along the hand's y axis over an 80 mm stroke,
pads 17 mm wide across its x axis, the fingertips' lower edge `tip_below_tcp` (8 mm) below the
TCP and the pads' top `pad_top_above_tcp` (9 mm) above it. A closing gripper catches a cloth
vertex only when the cloth it stands for (half a mesh spacing around it) lies between the pads
across (within `pad_half_width`) and along (within the opening), and in height between the fingertips' lower edge, less the one layer the
fingertips press on and drag together as they close, and the pads' top. A hand that hovers
above the cloth closes on air; flat cloth on the table is caught only with the fingertips down
at the table (a guarded descent stops there), the pads closing across it. The fingertips meet
the table and the tissue box (they stop at its surface: the world clamps them there) and the
cloth: `surface_under` is the highest surface under either fingertip, which the lockstep cell
hands to its arms so that their force guards fire where the fingertips land. The fingers do not
push the cloth aside (kinematic fingers pressing into a flex make it diverge).

Cloth lying over a rail, while no hand holds it, is pinned there as long as static friction
would hold it on a real bar (the capstan ratio of `BAR_FRICTION` over a half turn between the
weights hanging on the two sides); MuJoCo's soft contacts alone let it creep off under any
imbalance. Cloth hanging on one side only, or too unevenly, slides off as MuJoCo moves it.

Each caught vertex is held by a `connect` constraint to the hand at the offset it had when
caught, as long as the grip's friction holds it: the fingers squeeze with the grasp's force
(at most the hand's 70 N continuous), shared by the caught vertices, and two pad faces hold
each with `grip_friction` (a property of the cloth's material) times its share. A vertex pulled
harder than that (the constraint's force, averaged over `SLIP_AVERAGE_S`) slips out and is let
go; the width the fingers stop at follows the layers still held, and when nothing is left the
fingers close on nothing. The width is the thickness of the layers caught (distinct heights of
the caught vertices). Opening the gripper releases them. A gripper that closes where there is
no cloth catches nothing and closes fully.

The world pauses physics when nothing holds the cloth and it has settled (its fastest vertex
slower than `settle_speed` for `settle_time`): nothing else can move it, since the grippers
do not collide. Settled means the 98th percentile of the vertex speeds stayed below
`settle_speed` for `settle_time` (below `HELD_SETTLE_FACTOR` times that while a hand holds
cloth: held cloth sways), or, for cloth nobody holds, that the 98th percentile of how far the
vertices moved over the last `REST_WINDOW_S` stayed below `settle_speed` times `settle_time`
(2 mm): a stack whose contacts chatter (vertex speeds of centimetres a second that never die
out, while the cloth stays where it is) is at rest to a camera, as it is to a real one, and
cloth that creeps or slides off a rail is not. Only the speed rule pauses physics: cloth at
rest by its displacement alone goes on moving as it would, and a slow slide that the window
did not see still happens."""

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
# A hand asked to close where the arm says it is waits until its mirror is this close to that
# pose (the arm's own jitter at rest is far below).
CAUGHT_UP_M = 0.002
# Cloth held by a hand sways and may never come to rest the way cloth on the table does; it
# counts as settled below this many times `settle_speed` (0.1 m/s: 3 mm in a 30 ms exposure).
HELD_SETTLE_FACTOR = 10.0
# Cloth nobody holds whose vertices moved less than `settle_speed * settle_time` over this
# long is at rest (simulated seconds).
REST_WINDOW_S = 1.0
# The pull on a held vertex is averaged over this long before it is compared with what the
# grip's friction holds: a real pinch slips over milliseconds, not on one solver step's spike.
SLIP_AVERAGE_S = 0.02
# Cloth on a rail is held there by static friction, which MuJoCo's soft contacts lack: under
# any imbalance they let draped cloth creep over the bar (a hat hung 36 to 64 slid off a
# 2.4 cm rail in half a second, one hung 47 to 53 within seconds, whatever the contact's
# friction, stiffness or impedance), where real cloth holds up to the capstan ratio. So while
# no hand holds the cloth, the cloth lying over a rail is pinned where it lies as long as the
# heavier of the two sides hanging from the bar weighs at most e^(BAR_FRICTION * pi) times the
# lighter (a half turn over the bar's top); past that, and for cloth hanging on one side only,
# the pins let go and the cloth slides as MuJoCo moves it. The coefficient is that of cotton
# on a painted or steel rail, below the cloth's contact friction in the world (0.8): a real
# rail holds no less.
BAR_FRICTION = 0.4
# The hand models the world knows.
HAND_MODELS = ("franka_hand",)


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
        self.force = 0.0  # grasp force of the catch (N)
        self.pull = None  # averaged pull on each held vertex (N)
        self.changed = False  # what it holds changed since last asked (a slip)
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

    def reached(self, tcp_base_pos) -> bool:
        """Whether the newest reported pose is within `CAUGHT_UP_M` of `tcp_base_pos` (the
        TCP in the arm's base frame, as the arm says it is now)."""
        if self.latest is None:
            return False
        return bool(np.linalg.norm(self.latest[0] - (self.base + np.asarray(tcp_base_pos, dtype=float))) <= CAUGHT_UP_M)

    def ready_to_close(self, tcp_base_pos=None) -> bool:
        """Still, and, if the arm said where it is, there: state samples may reach the world
        late, and a hand closed where the mirror lags would catch what the arm never reached."""
        return self.still() and (tcp_base_pos is None or self.reached(tcp_base_pos))


class ClothWorld:
    """The scene's MuJoCo model and data, the grippers, and rendering."""

    def __init__(self, scene: dict, render: bool = True):
        self.scene = scene
        hand = scene["gripper"]
        if hand.get("model") not in HAND_MODELS:
            raise PhysicsError(f"scene of {scene['category']}: hand model {hand.get('model')!r} is unknown (known: {', '.join(HAND_MODELS)})")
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
        self._bar_setup(eq)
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
        # Where the vertices were at the start of the window the displacement rule measures
        # over (simulated time, positions), and whether the last full window was at rest.
        self.rest_from: tuple[float, np.ndarray] | None = None
        self.resting = False
        self.frozen = False
        self.sim_time = 0.0
        self.steps = 0
        self.wall_in_physics = 0.0
        self.tuck_origin = None
        self.start_vertices = None
        self.error: str | None = None
        self.slips: list[dict] = []  # every slip: arm, time, vertices slipped and still held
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
        """At rest to the camera: by the vertex speeds, or by how far the vertices moved."""
        return self.quiet or self.resting

    @property
    def quiet(self) -> bool:
        """At rest by the vertex speeds: nothing in the cloth moves, physics may pause."""
        return self.quiet_steps >= self.settle_steps

    def _unsettle(self):
        """Something moved the cloth (a grasp, a release): both rules start again."""
        self.quiet_steps = 0
        self.rest_from = None
        self.resting = False

    def _track_rest(self):
        """The displacement rule, once per `REST_WINDOW_S` of simulated time."""
        if self.holding():
            self.rest_from, self.resting = None, False
            return
        x = self.vertices()
        if self.rest_from is None:
            self.rest_from = (self.sim_time, x)
            return
        t0, x0 = self.rest_from
        window = self.sim_time - t0
        if window + 0.5 * self.dt < REST_WINDOW_S:
            return
        moved = np.linalg.norm(x - x0, axis=1)
        self.resting = float(np.percentile(moved, 98)) < self.settle_speed * self.settle_steps * self.dt
        self.rest_from = (self.sim_time, x)

    def holding(self) -> bool:
        return any(g.holding for g in self.grippers.values()) or bool(self.tucked and self.tuck_origin is not None)

    def arms_still(self) -> bool:
        return all(g.still() for g in self.grippers.values())

    def busy(self) -> bool:
        """Whether physics must run: something holds the cloth, it moves, or a held path is queued."""
        return self.holding() or not self.quiet or any(g.path and g.holding for g in self.grippers.values())

    # -- grippers ------------------------------------------------------------------------
    def _place_gripper(self, arm: str, pos, yaw: float, width: float):
        d = self.data
        hand, f0, f1 = self.mocap[arm]
        q = scene_mod.yaw_quat(yaw)
        d.mocap_pos[hand] = pos
        d.mocap_quat[hand] = q
        # Fingers close along the hand's y axis (turned by yaw in the table plane).
        axis = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        hand = self.scene["gripper"]
        half = max(width, 0.0) / 2 + hand["finger_half_thickness"]
        # The fingertips stop at the table (or the box) they press on.
        lift = max(0.0, self.floor_under(pos) - (pos[2] - hand["tip_below_tcp"]))
        up = np.array([0.0, 0.0, lift])
        d.mocap_pos[f0] = pos + axis * half + up
        d.mocap_pos[f1] = pos - axis * half + up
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

    def floor_under(self, p) -> float:
        """Height of the rigid surface under a point (world z): the tissue box's top over the
        box, else the table."""
        box = self.scene.get("tissue_box")
        if box:
            c, hs, yaw = box["centre"], box["half_size"], box["yaw"]
            dx, dy = p[0] - c[0], p[1] - c[1]
            u = dx * math.cos(yaw) + dy * math.sin(yaw)
            v = -dx * math.sin(yaw) + dy * math.cos(yaw)
            if abs(u) <= hs[0] and abs(v) <= hs[1]:
                return c[2] + hs[2]
        return self.scene["table_z"]

    def _frame(self, g: Gripper, verts):
        """Vertices in the hand's frame: across the pads (x), along the closing (y), height above the TCP."""
        rel = verts - g.pos
        cx, sy = math.cos(g.yaw), math.sin(g.yaw)
        return rel, rel[:, 0] * cx + rel[:, 1] * sy, -rel[:, 0] * sy + rel[:, 1] * cx

    def surface_under(self, arm: str) -> float | None:
        """The highest surface under either fingertip of `arm` (world z): the table or box, or
        the top of the cloth there (vertex tops within the fingertip's footprint, grown by half
        the mesh spacing). None until the arm has reported its pose."""
        g = self.grippers[arm]
        if g.pos is None:
            return None
        hand = self.scene["gripper"]
        mat = self.scene["cloth"]["material"]
        verts = self.vertices()
        _, ax, ay = self._frame(g, verts)
        grow = mat["spacing"] / 2
        half = g.width / 2 + hand["finger_half_thickness"]
        top = -math.inf
        for side in (-1.0, 1.0):
            centre = g.pos + side * half * np.array([-math.sin(g.yaw), math.cos(g.yaw), 0.0])
            top = max(top, self.floor_under(centre))
            under = (np.abs(ax) <= hand["pad_half_width"] + grow) & (np.abs(ay - side * half) <= hand["finger_half_thickness"] + grow)
            # Only cloth below the fingertips now (cloth above them is beside the fingers).
            under &= verts[:, 2] <= g.pos[2] - hand["tip_below_tcp"] + mat["thickness"]
            if under.any():
                top = max(top, float(verts[under, 2].max()) + mat["thickness"] / 2)
        return top

    def catch(self, arm: str, opening: float | None = None, force: float | None = None) -> dict:
        """Close `arm`'s gripper where it is now: hold the cloth between its pads (see the
        module's text), squeezed with `force` (N; the scene's grasp force if not given)."""
        g = self.grippers[arm]
        gs = self.scene["gripper"]
        if g.pos is None:
            return {"width": 0.0, "vertices": 0, "layers": 0, "reason": "the arm has not reported its pose"}
        self.release(arm)
        verts = self.vertices()
        rel, along_x, along_y = self._frame(g, verts)
        half_open = (opening if opening is not None else g.width) / 2
        thickness = self.scene["cloth"]["material"]["thickness"]
        # A hand commanded into the table stands on it: its fingertips at the table.
        tcp_z = max(g.pos[2], self.floor_under(g.pos) + gs["tip_below_tcp"])
        tip = tcp_z - gs["tip_below_tcp"]
        top = tcp_z + gs["pad_top_above_tcp"]
        # A vertex stands for the cloth within half a mesh spacing of it: the pads catch it
        # when they cover any of that cloth.
        cell = self.scene["cloth"]["material"]["spacing"] / 2
        between = (np.abs(along_x) <= gs["pad_half_width"] + cell) & (np.abs(along_y) <= half_open)
        inside = between & (verts[:, 2] >= tip - thickness) & (verts[:, 2] <= top)
        ids = np.nonzero(inside)[0]
        if ids.size == 0:
            answer = {"width": 0.0, "vertices": 0, "layers": 0}
            if between.any():
                gap = float(tip - thickness - verts[between, 2].max())
                answer["reason"] = (
                    f"the fingertips closed {1000 * gap:.1f} mm above the cloth between them" if gap > 0
                    else "the cloth between the fingers lay above the pads"
                )
            else:
                answer["reason"] = "no cloth between the fingers"
            return answer
        # The pads squeeze every layer between them: the slots are shared out layer by layer
        # (the vertices nearest the closing line of each layer first), so that a stack is
        # pinched whole and not only in the layer whose vertices happen to lie nearest.
        order = ids[np.argsort(np.abs(along_x[ids]) + 0.25 * np.abs(along_y[ids]))]
        chosen = [int(i) for i in self._by_layers(order, verts[order, 2], len(self.slots[arm]))]
        layers = self._layers(verts[chosen, 2])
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
        g.force = float(min(gs["force_continuous_n"], force if force is not None else gs["grasp_force_n"]))
        g.pull = np.zeros(len(chosen))
        g.caught_width = self._held_width(g)
        g.narrowest = g.width
        self.frozen = False
        self._unsettle()
        if self.tucked and self.tuck_origin is None:
            self.tuck_origin = g.pos.copy()
        return {"width": g.caught_width, "vertices": len(chosen), "layers": layers, "force": g.force}

    def _by_layers(self, order, zs, n: int) -> list:
        """Up to `n` of the vertices `order` (at heights `zs`, best first), taken in turn from
        each layer (heights a layer apart), each layer's in the order given."""
        layer = self._layer_of(zs)
        queues = [[int(v) for v, l in zip(order, layer) if l == k] for k in range(int(layer.max()) + 1)]
        chosen = []
        while len(chosen) < n and any(queues):
            for q in queues:
                if q and len(chosen) < n:
                    chosen.append(q.pop(0))
        return chosen

    def _layer_of(self, zs) -> np.ndarray:
        """The layer of each vertex at heights `zs`, from 0 at the bottom: a new layer starts
        wherever the sorted heights step by more than 0.6 of the cloth's thickness."""
        thickness = self.scene["cloth"]["material"]["thickness"]
        zs = np.asarray(zs)
        rank = np.argsort(zs, kind="stable")
        layer = np.empty(len(zs), dtype=int)
        layer[rank] = np.concatenate([[0], np.cumsum(np.diff(zs[rank]) > 0.6 * thickness)])
        return layer

    def _layers(self, zs) -> int:
        """Cloth layers among vertices at heights `zs`: distinct heights a layer apart."""
        return 1 + int(self._layer_of(zs).max(initial=0))

    def _held_width(self, g: Gripper) -> float:
        """Width of the layers a gripper holds (distinct heights of its held vertices)."""
        if not g.held:
            return 0.0
        layers = self._layers(self.data.xpos[self.vbody[g.held], 2])
        return min(layers * self.scene["cloth"]["material"]["thickness"], self.scene["gripper"]["max_width"])

    def grip_capacity(self, g: Gripper) -> float:
        """The pull (N) the grip's friction holds on each held vertex: two pad faces, each
        with the material's friction times the vertex's share of the squeeze."""
        mu = self.scene["cloth"]["material"]["grip_friction"]
        return 2.0 * mu * g.force / max(1, len(g.held))

    def _slip(self):
        """Let go of held vertices pulled harder than the grip's friction holds."""
        holders = [g for g in self.grippers.values() if g.held]
        if not holders:
            return
        d = self.data
        n = d.nefc
        rows = d.efc_type[:n] == mujoco.mjtConstraint.mjCNSTR_EQUALITY
        per_eq = np.bincount(d.efc_id[:n][rows], weights=d.efc_force[:n][rows] ** 2, minlength=self.model.neq)
        alpha = min(1.0, self.dt / SLIP_AVERAGE_S)
        for g in holders:
            slots = self.slots[g.arm][: len(g.held)]
            pull = np.sqrt(per_eq[slots])
            g.pull = (1 - alpha) * g.pull + alpha * pull
            cap = self.grip_capacity(g)
            slipping = g.pull > cap
            if not slipping.any():
                continue
            keep = [v for v, s in zip(g.held, slipping) if not s]
            log_pull = float(g.pull.max())
            self._rehold(g, keep)
            g.changed = True
            self.slips.append({"arm": g.arm, "t": round(self.sim_time, 4), "slipped": int(slipping.sum()),
                               "held": len(keep), "pull_n": round(log_pull, 3), "capacity_n": round(cap, 3)})

    def _bar_setup(self, eq):
        """The rails, the slots their static friction holds cloth vertices by, how near a
        rail's axis cloth lies on it, and the height below which no cloth reaches a rail."""
        self.rails = list(self.scene.get("rails", []))
        self.bar_slots = [eq(f"bar_hold_{k}") for k in range(scene_mod.BAR_SLOTS)] if self.rails else []
        self.bar_held: list[int] = []  # the vertices pinned, slot by slot
        mat = self.scene["cloth"]["material"]
        # The cloth on the bar: vertices within half a mesh spacing of its surface (where the
        # cloth's edges cross the bar as chords, the vertices stand off it).
        self.bar_touch = [r["radius"] + mat["thickness"] + mat["spacing"] / 2 for r in self.rails]
        self.bar_below = min((r["z"] - t for r, t in zip(self.rails, self.bar_touch)), default=math.inf)
        # Cloth lying on the table hangs from nothing.
        self.hanging_above = self.scene["table_z"] + 2 * mat["thickness"] + 0.005

    def _bar_hold(self):
        """Static friction on the rails (see `BAR_FRICTION`): while no hand holds the cloth,
        the cloth lying over a rail is pinned there as long as the weights hanging on its two
        sides keep within the capstan ratio; past it, the cloth slides as MuJoCo moves it."""
        if not self.bar_slots:
            return
        if any(g.held for g in self.grippers.values()):
            if self.bar_held:
                self._bar_pin([])
            return
        verts = self.data.xpos[self.vbody]
        # Nothing pinned and all of the cloth below the rails (as it lies on the table in every
        # step but a hang's): nothing to do.
        if not self.bar_held and verts[:, 2].max() < self.bar_below:
            return
        hanging = verts[:, 2] > self.hanging_above
        keep: list[int] = []
        for r, touch in zip(self.rails, self.bar_touch):
            dy, dz = verts[:, 1] - r["y"], verts[:, 2] - r["z"]
            between = np.abs(verts[:, 0] - r["x"]) <= r["length"] / 2
            on = between & (np.hypot(dy, dz) <= touch)
            if not on.any():
                continue
            near = hanging & (dz < 0) & (dy < -r["radius"])
            far = hanging & (dz < 0) & (dy > r["radius"])
            light, heavy = sorted((int(near.sum()), int(far.sum())))
            # Capstan: over the bar's top (a half turn) the heavier side is held while it
            # weighs at most e^(mu * pi) times the lighter (the flex's vertices weigh the
            # same, so counts are weights); cloth that hangs on one side only slides off.
            if heavy == 0 or heavy <= light * math.exp(BAR_FRICTION * math.pi):
                pinned = set(self.bar_held)
                ids = [int(v) for v in np.nonzero(on)[0]]
                # Cloth already pinned stays pinned where it is; what lies on the bar anew
                # joins it.
                keep.extend([v for v in ids if v in pinned] + [v for v in ids if v not in pinned])
        keep = keep[: len(self.bar_slots)]
        if keep != self.bar_held:
            self._bar_pin(keep)

    def _bar_pin(self, keep: list[int]):
        """Pin `keep` where they lie now, slot by slot (those pinned before stay where they
        were pinned)."""
        m, d = self.model, self.data
        before = {v: m.eq_data[slot, 0:3].copy() for v, slot in zip(self.bar_held, self.bar_slots)}
        for k, slot in enumerate(self.bar_slots):
            if k < len(keep):
                v = keep[k]
                if k < len(self.bar_held) and self.bar_held[k] == v and d.eq_active[slot]:
                    continue
                anchor = before[v] if v in before else d.xpos[self.vbody[v]].copy()
                m.eq_obj2id[slot] = self.vbody[v]
                m.eq_data[slot, :6] = 0.0
                m.eq_data[slot, 0:3] = anchor
                d.eq_active[slot] = 1
            else:
                d.eq_active[slot] = 0
        self.bar_held = list(keep)

    def _rehold(self, g: Gripper, keep: list[int]):
        """Hold only `keep` of a gripper's vertices, in its first slots, at their offsets now."""
        m, d = self.model, self.data
        hand_q = self._inverse(d.mocap_quat[self.mocap[g.arm][0]])
        pos = d.mocap_pos[self.mocap[g.arm][0]]
        for slot in self.slots[g.arm]:
            d.eq_active[slot] = 0
        for slot, v in zip(self.slots[g.arm], keep):
            local = np.zeros(3)
            mujoco.mju_rotVecQuat(local, d.xpos[self.vbody[v]] - pos, hand_q)
            m.eq_obj2id[slot] = self.vbody[v]
            m.eq_data[slot, :6] = 0.0
            m.eq_data[slot, 0:3] = local
            d.eq_active[slot] = 1
        g.held = keep
        g.pull = np.zeros(len(keep))
        g.caught_width = self._held_width(g)

    @staticmethod
    def _inverse(q):
        return np.array([q[0], -q[1], -q[2], -q[3]])

    def release(self, arm: str):
        g = self.grippers[arm]
        for slot in self.slots[arm]:
            self.data.eq_active[slot] = 0
        if g.held:
            self._unsettle()
            self.frozen = False
        g.held = []
        g.caught_width = 0.0
        g.pull = None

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
                self._slip()
                self._bar_hold()
                self.sim_time += self.dt
                self.steps += 1
                limit = self.settle_speed * (HELD_SETTLE_FACTOR if self.holding() else 1.0)
                if self.settling_speed() < limit:
                    self.quiet_steps += 1
                else:
                    self.quiet_steps = 0
            self._track_rest()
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
        self._unsettle()
        end = self.sim_time + max_time
        while self.sim_time < end and not self.error:
            self.step(10)
            if self.settled and not self.holding():
                return True
        return self.settled

    # -- camera --------------------------------------------------------------------------
    def render(self, rng=None):
        """RGB (uint8, H x W x 3) and depth in millimetres (uint16, 0 = no data), as a D435i
        gives them at this range (with `rng`; without it, the exact render): the scene's
        exposure and white balance on the colour, with sensor noise; depth with the D400 RMS
        error growing with the square of the distance (`depth_rms`), missing on surfaces
        steeper to the view than `depth_max_slope_deg` and in the band beside a depth step
        that the second imager cannot see, quantised to millimetres."""
        if self.renderer is None:
            raise PhysicsError("this world was built without a renderer")
        # Grippers may have moved while physics paused: bring the body poses up to date.
        mujoco.mj_kinematics(self.model, self.data)
        self.renderer.update_scene(self.data, camera="cam")
        rgb = self.renderer.render().copy()
        self.depth_renderer.update_scene(self.data, camera="cam")
        depth = self.depth_renderer.render().astype(np.float64)
        if rng is not None:
            look = self.scene["camera_look"]
            gain = look["exposure"] * np.asarray(look["white_balance"], dtype=np.float64)
            noise = rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(1.5)
            colour = rgb.astype(np.float32) * gain.astype(np.float32) + noise
            rgb = np.clip(np.rint(colour), 0, 255).astype(np.uint8)
            depth = self._depth_holes(depth)
            valid = depth > 0
            depth = np.where(valid, depth + rng.standard_normal(depth.shape) * self.depth_rms(depth), 0.0)
        mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
        return rgb, mm

    def depth_rms(self, z):
        """RMS depth error (m) at distance z (m): z^2 * subpixel / (f * baseline)."""
        ph = self.scene["physics"]
        f = 0.5 * ph["depth_width_px"] / math.tan(math.radians(ph["depth_hfov_deg"]) / 2)
        return z * z * ph["depth_subpixel"] / (f * ph["depth_baseline_m"])

    def _depth_holes(self, depth):
        """Depth with the pixels a stereo camera misses set to 0: surfaces steeper than the
        limit, and the occlusion band on the side of a step away from the second imager."""
        ph = self.scene["physics"]
        fx = self.scene["intrinsics"]["fx"]
        z = np.maximum(depth, 1e-6).astype(np.float32)
        # Metric slope: depth change per metre across the surface.
        gy, gx = np.gradient(z)
        slope = np.hypot(gx, gy) / (z / fx)
        holes = slope > math.tan(math.radians(ph["depth_max_slope_deg"]))
        # Occlusion band: beside a step from near to far, f * B * (1/z_near - 1/z_far) pixels
        # of the far surface (at the depth stream's focal length) lie hidden from one imager.
        f_depth = 0.5 * ph["depth_width_px"] / math.tan(math.radians(ph["depth_hfov_deg"]) / 2)
        scale = fx / f_depth
        step = z[:, :-1] - z[:, 1:]  # > 0: the right neighbour is nearer
        band = f_depth * ph["depth_baseline_m"] * np.abs(1.0 / z[:, 1:] - 1.0 / z[:, :-1]) * scale
        # The far surface left of a nearer one is what the right imager cannot see.
        rows, cols = np.nonzero((step > 0.01) & (band >= 0.5))
        for r, c in zip(rows, cols):
            n = int(round(band[r, c]))
            holes[r, max(0, c - n + 1): c + 1] = True
        return np.where(holes, 0.0, depth)
