"""The world node: `python -m agdo_world --scene DIR/scene.json --connect tcp/127.0.0.1:PORT`.

It mirrors both arms of the rig from the command plane's `state` topics (TCP pose in each
arm's base frame, gripper width, whether a command is active), steps the cloth, and publishes
camera frames on the scene's camera key in the `agdo.rgbd/1` format of the RealSense node
(`robots/camera/README.md`), each with its capture stamp and a `scene` block saying whether the
cloth had settled and the arms were still when it was taken, and where each cloth vertex was
(`cloth_vertices_dmm`, world frame, tenths of a millimetre: the ground truth's source). It
answers two queryables:

- `<prefix>/<rig>/world/grasp/<arm>` (`{"opening": m, "tcp_position": [x, y, z]}`, the TCP in
  the arm's base frame when it asked): close that gripper in the world once the world's
  mirror of the arm has reached that pose and is still, and answer what it caught
  (`{"width": m, "vertices": n, "layers": k}`): what a real hand's fingers would report,
  which the simulated arm's gripper takes as the width it stops at;
- `<prefix>/<rig>/world/state`: the cloth's vertices now and when first settled, and the
  world's flags (for scoring and tests).

With `--lockstep START_MS` the world keeps no clock of its own: it runs on the simulated cell's
one clock, which the planner's process drives with the in-process arms. Each query on
`<prefix>/<rig>/world/step` (`{"t_ms", "arms": {arm: {"position", "orientation", "width",
"moving"}}, "catch": {arm: opening}}`) brings it to that simulated time with the arms where
their controllers put them at that instant, closes the grippers asked for once they are still,
publishes a frame when one is due (4 Hz of simulated time while anything moves, on every change
of its flags, 1 Hz at rest), and answers `{"t_ms", "caught": {arm: ...}, "frame": {...} | null,
"error"}`. Frames are stamped with the simulated time, so what the cloth does and what the
camera shows depend on nothing but the scene, the seed and the commands, never on how fast the
machine is. The `state` topics of the arms are not read in lockstep.

A liveliness token `<prefix>/<rig>/world/alive` says it runs. It prints `ready` once the cloth
has settled and the first frame is out, and stops when standard input closes or on SIGTERM."""

from __future__ import annotations

import argparse
import collections
import json
import logging
import signal
import struct
import sys
import threading
import time

import numpy as np
import zenoh

from . import physics
from . import scene as scene_mod

log = logging.getLogger("agdo_world")
RGBD_SCHEMA = "agdo.rgbd/1"
STATE_SCHEMA = "fr3.state/1"
# How long a grasp query waits for the world's mirror of the arm to be ready to close.
CATCH_WAIT_S = 60.0


def encode_frame(rgb, depth_mm, intrinsics, seq, stamp_ms, scene_state) -> bytes:
    h, w = depth_mm.shape
    header = json.dumps({
        "schema": RGBD_SCHEMA, "seq": seq, "stamp_ms": stamp_ms, "width": w, "height": h,
        "intrinsics": intrinsics, "depth_unit_m": 0.001, "rgb_format": "rgb8", "depth_format": "z16le",
        "scene": scene_state,
    }).encode()
    return b"RGBD" + struct.pack("<I", len(header)) + header + rgb.tobytes() + depth_mm.astype("<u2").tobytes()


def now_ms() -> int:
    return int(time.time() * 1000)


class WorldNode:
    def __init__(self, session, scene: dict, world: physics.ClothWorld, seed: int = 0, lockstep_start_ms=None):
        self.session, self.scene, self.world = session, scene, world
        self.lockstep_start_ms = lockstep_start_ms
        self.catches = {}  # lockstep: arm -> opening of a gripper waiting to close
        self.wake = threading.Event()
        keys = scene["keys"]
        self.prefix, self.rig = keys["prefix"], keys["rig"]
        self.samples = collections.deque()
        self.pending = collections.deque()  # (kind, arm, query)
        self.lock = threading.Lock()
        self.rng = np.random.default_rng(seed)
        self.seq = 0
        self.stop = threading.Event()
        base = f"{self.prefix}/{self.rig}"
        self.subs = [] if lockstep_start_ms is not None else [
            session.declare_subscriber(f"{base}/arm/{arm}/state", self._on_state(arm)) for arm in scene_mod.ARMS
        ]
        self.queryables = [
            session.declare_queryable(f"{base}/world/grasp/{arm}", self._on_query("grasp", arm)) for arm in scene_mod.ARMS
        ]
        self.queryables.append(session.declare_queryable(f"{base}/world/state", self._on_query("state", None)))
        if lockstep_start_ms is not None:
            self.queryables.append(session.declare_queryable(f"{base}/world/step", self._on_query("step", None)))
        # On the one clock every frame is one the planner waits for, and the cell stands still
        # until it has it: a frame dropped under congestion (what a put does by default) is
        # never sent again. There the publisher blocks instead; on the wall clock the camera
        # streams, and the next frame stands in for a dropped one.
        congestion = zenoh.CongestionControl.BLOCK if lockstep_start_ms is not None else zenoh.CongestionControl.DROP
        self.publisher = session.declare_publisher(
            keys["camera"], encoding=f"application/octet-stream;{RGBD_SCHEMA}", congestion_control=congestion
        )
        self.token = session.liveliness().declare_token(f"{base}/world/alive")
        self.last_frame = -1e9
        self.last_state = None
        self.frame_period = 1.0 / float(scene["physics"]["camera_rate_hz"])
        self.stats = {"frames": 0, "render_s": 0.0}

    def _on_state(self, arm):
        def on(sample):
            try:
                s = json.loads(sample.payload.to_bytes())
                # The arm moves while its joints do, faster than a still arm's jitter (a gripper
                # command in progress is not motion; the pose is checked too, see `Gripper`).
                moving = max(abs(v) for v in s["dq"]) > 0.005
                item = (arm, s["tcp"]["position"], s["tcp"]["orientation"], s["gripper"]["width"], moving)
            except (ValueError, KeyError, TypeError) as e:
                log.warning("unreadable %s state: %s", arm, e)
                return
            with self.lock:
                self.samples.append(item)
        return on

    def _on_query(self, kind, arm):
        def on(query):
            with self.lock:
                self.pending.append((kind, arm, query, time.monotonic()))
            self.wake.set()
        return on

    def scene_state(self) -> dict:
        w = self.world
        return {
            # Held cloth has settled too once it hangs still.
            "settled": bool(w.settled),
            "arms_still": bool(w.arms_still()),
            "max_speed_mps": round(w.max_speed(), 5),
            "sim_time_s": round(w.sim_time, 4),
            "holding": {arm: len(g.held) for arm, g in w.grippers.items()},
            "error": w.error,
        }

    def _reply(self, query, obj):
        query.reply(query.key_expr, json.dumps(obj), encoding="application/json")
        query.drop()

    def _resolve(self):
        with self.lock:
            pending = list(self.pending)
            self.pending.clear()
        keep = []
        for kind, arm, query, since in pending:
            w = self.world
            if w.error:
                query.reply_err(json.dumps({"error": w.error}))
                query.drop()
                continue
            if kind == "step":
                try:
                    self._reply(query, self._step(query))
                except (ValueError, KeyError, TypeError) as e:
                    log.warning("bad step query: %s", e)
                    query.reply_err(json.dumps({"error": f"bad step query: {e}"}))
                    query.drop()
                continue
            if kind == "state":
                self._reply(query, {
                    "vertices": w.vertices().round(6).tolist(),
                    "start_vertices": None if w.start_vertices is None else w.start_vertices.round(6).tolist(),
                    **self.scene_state(),
                    "steps": w.steps, "physics_wall_s": round(w.wall_in_physics, 3),
                    "frames": self.stats["frames"], "render_s": round(self.stats["render_s"], 3),
                    "slips": w.slips,
                })
                continue
            g = w.grippers[arm]
            payload = {}
            try:
                payload = json.loads(query.payload.to_bytes()) if query.payload is not None else {}
            except ValueError:
                pass
            if not isinstance(payload, dict):
                payload = {}
            # The arm's pose when it asked (in its base frame), if it said.
            at = payload.get("tcp_position")
            if not g.ready_to_close(at):
                if time.monotonic() - since < CATCH_WAIT_S:
                    keep.append((kind, arm, query, since))
                    continue
                if at is not None and not g.reached(at):
                    reason = f"the world did not see the {arm} arm reach {at} within {CATCH_WAIT_S:.0f} s"
                    log.warning("%s grasp: %s", arm, reason)
                    self._reply(query, {"width": 0.0, "vertices": 0, "layers": 0, "reason": reason})
                    continue
            answer = w.catch(arm, payload.get("opening"), payload.get("force"))
            log.info("%s grasp: %s", arm, answer)
            self._reply(query, answer)
        with self.lock:
            self.pending.extendleft(reversed(keep))

    def _step(self, query) -> dict:
        """Lockstep: advance to the asked simulated time and answer what happened there."""
        w = self.world
        p = json.loads(query.payload.to_bytes())
        t_ms = int(p["t_ms"])
        for arm, a in p.get("arms", {}).items():
            w.grippers[arm].report(a["position"], a["orientation"], float(a["width"]), bool(a["moving"]))
        for arm, req in p.get("catch", {}).items():
            if arm not in w.grippers:
                raise ValueError(f"no hand `{arm}` in this world (it has {', '.join(w.grippers)})")
            self.catches[arm] = req if isinstance(req, dict) else {"opening": req}
        w.advance_to((t_ms - self.lockstep_start_ms) / 1000.0)
        caught = {}
        for arm in sorted(self.catches):
            if w.error or w.grippers[arm].still():
                req = self.catches.pop(arm)
                caught[arm] = w.catch(arm, req.get("opening"), req.get("force"))
                log.info("%s grasp at t = %d ms: %s", arm, t_ms, caught[arm])
        # What lies under each hand's fingertips, and what slipped from a grip, in each arm's
        # base frame and width.
        surface, held = {}, {}
        for arm, g in w.grippers.items():
            z = w.surface_under(arm)
            if z is not None:
                surface[arm] = round(z - float(g.base[2]), 6)
            if g.changed:
                g.changed = False
                held[arm] = round(g.caught_width, 6)
                log.info("%s grip slipped at t = %d ms: %d vertices held", arm, t_ms, len(g.held))
        frame = self._maybe_frame(stamp=t_ms)
        return {"t_ms": t_ms, "caught": caught, "surface": surface, "held": held, "frame": frame, "error": w.error}

    def _maybe_frame(self, stamp=None):
        """A frame at the camera rate while anything moves, on every change of the scene's
        state, and once a second while it rests (on the world's clock); its header if one went out."""
        w = self.world
        state = (w.settled, w.arms_still(), w.error)
        since = w.now() - self.last_frame
        if state != self.last_state or since >= (self.frame_period if not (state[0] and state[1]) else 1.0):
            self.last_state = state
            return self.publish_frame(stamp)
        return None

    def publish_frame(self, stamp=None):
        t0 = time.perf_counter()
        stamp = now_ms() if stamp is None else stamp
        # The cloth as rendered, for ground truth (tenths of a millimetre keep the header of a
        # 1500-vertex cloth near 30 KiB).
        state = {**self.scene_state(), "cloth_vertices_dmm": np.round(self.world.vertices() * 1e4).astype(int).tolist()}
        rgb, depth = self.world.render(self.rng)
        self.stats["render_s"] += time.perf_counter() - t0
        self.stats["frames"] += 1
        self.seq += 1
        self.publisher.put(encode_frame(rgb, depth, self.scene["intrinsics"], self.seq, stamp, state))
        self.last_frame = self.world.now()
        return {
            "seq": self.seq,
            "stamp_ms": stamp,
            "settled": state["settled"],
            "arms_still": state["arms_still"],
            # What the settle rule reads: the 98th percentile of the vertex speeds.
            "settling_speed_mps": round(self.world.settling_speed(), 5),
        }

    def run(self):
        if self.lockstep_start_ms is not None:
            # Nothing moves but on a step query.
            while not self.stop.is_set():
                self.wake.wait(0.05)
                self.wake.clear()
                self._resolve()
            return
        w = self.world
        while not self.stop.is_set():
            with self.lock:
                samples = list(self.samples)
                self.samples.clear()
            for arm, pos, quat, width, moving in samples:
                w.grippers[arm].report(pos, quat, width, moving)
            self._resolve()
            w.step(10)
            self._maybe_frame()
            if w.frozen and not samples:
                time.sleep(0.005)

    def close(self):
        self.token.undeclare()
        for q in self.queryables:
            q.undeclare()
        for s in self.subs:
            s.undeclare()
        self.publisher.undeclare()


def zenoh_config(connect, listen) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("listen/endpoints", json.dumps(listen))
    return c


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", required=True, help="scene.json written by agdo")
    p.add_argument("--connect", action="append", default=[], help="zenoh endpoint to connect to")
    p.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on")
    p.add_argument("--seed", type=int, default=0, help="seed of the camera noise")
    p.add_argument("--lockstep", type=int, default=None, metavar="START_MS",
                   help="run on the cell's one clock from START_MS (simulated Unix ms), stepped by world/step queries")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr)
    try:
        scene = scene_mod.load(args.scene)
        world = physics.ClothWorld(scene)
    except (OSError, ValueError, KeyError, physics.PhysicsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    world.settle(4.0)
    world.start_vertices = world.vertices()
    log.info("laid out in %.2f s of simulated time (%.2f s)", world.sim_time, time.perf_counter() - t0)
    session = zenoh.open(zenoh_config(args.connect, args.listen))
    if args.lockstep is not None:
        world.start_clock()
    node = WorldNode(session, scene, world, args.seed, args.lockstep)
    node.publish_frame(args.lockstep)
    node.last_state = (world.settled, world.arms_still(), world.error)
    print("ready", flush=True)
    signal.signal(signal.SIGTERM, lambda *_: node.stop.set())
    threading.Thread(target=lambda: (sys.stdin.read(), node.stop.set()), daemon=True).start()
    try:
        node.run()
    finally:
        node.close()
        session.close()
    return 0
