"""Scripted hands in the cloth world, without the command plane: `python -m agdo_world.probe
--scene DIR/scene.json --script SCRIPT.json --out OUT.json`.

It lays the cloth out and settles it as the world node does, then runs the script's
operations on the world's hands, world frame, and writes the cloth's vertices at the start and
the end, what each catch caught, every slip, and what each hand holds at the end. It measures
the cell itself: whether a goal fails on an untouched or trivially handled object, whether a
hovering hand catches cloth, whether a pinch slips.

Operations (a JSON list, run in order):
- `{"op": "settle", "max_s": 4}`: step until the cloth rests (at most `max_s` simulated s);
- `{"op": "hand", "arm": "left", "pos": [x, y, z], "yaw": 0, "width": 0.08}`: put the hand's
  TCP there, fingers open to `width` (free motion: the hand must hold nothing);
- `{"op": "descend", "arm": "left", "xy": [x, y], "yaw": 0, "width": 0.08, "force_n": 5,
  "stiffness": 2000}`: a guarded descent as the arms make it: the fingertips stop where they
  meet the surface under them (the table, the box or the cloth), pressed in by force over
  stiffness;
- `{"op": "catch", "arm": "left", "force": 20}`: close the fingers with that force;
- `{"op": "move", "arm": "left", "to": [x, y, z], "speed": 0.1, "yaw": 0}`: carry the hand
  there in a straight line at that speed (m/s), physics running, turning the wrist to `yaw`
  on the way (at most 1 rad/s; it keeps its yaw when none is given);
- `{"op": "open", "arm": "left"}`: open the fingers (let go) and step until the cloth rests;
- `{"op": "wait", "s": 1.0}`: run physics for that long."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from . import physics
from . import scene as scene_mod


def _run(world: physics.ClothWorld, ops: list) -> dict:
    catches = []
    for i, op in enumerate(ops):
        kind = op.get("op")
        arm = op.get("arm")
        if arm is not None and arm not in world.grippers:
            raise ValueError(f"operation {i} ({kind}): no hand `{arm}` (the world has {', '.join(world.grippers)})")
        g = world.grippers.get(arm)
        if kind == "settle":
            world.settle(float(op.get("max_s", 4.0)))
        elif kind == "hand":
            if g.holding:
                raise ValueError(f"operation {i} (hand): the {arm} hand holds cloth; carry it with `move`")
            world._place_gripper(arm, np.asarray(op["pos"], dtype=float), float(op.get("yaw", 0.0)), float(op.get("width", 0.08)))
        elif kind == "descend":
            if g.pos is None:
                raise ValueError(f"operation {i} (descend): put the {arm} hand somewhere first")
            x, y = op["xy"]
            yaw, width = float(op.get("yaw", g.yaw)), float(op.get("width", g.width))
            world._place_gripper(arm, np.array([x, y, g.pos[2]]), yaw, width)
            surface = world.surface_under(arm)
            press = float(op.get("force_n", 5.0)) / float(op.get("stiffness", 2000.0))
            z = surface + world.scene["gripper"]["tip_below_tcp"] - press
            world._place_gripper(arm, np.array([x, y, z]), yaw, width)
        elif kind == "catch":
            answer = world.catch(arm, None, op.get("force"))
            catches.append({"arm": arm, "tcp": [round(float(c), 5) for c in g.pos], **answer})
        elif kind == "move":
            target = np.asarray(op["to"], dtype=float)
            speed = float(op.get("speed", 0.1))
            if not g.holding:
                world._place_gripper(arm, target, g.yaw, g.width)
                continue
            start, yaw0 = g.pos.copy(), g.yaw
            yaw1 = float(op.get("yaw", yaw0))
            dist = float(np.linalg.norm(target - start))
            # The wrist turns at most 1 rad/s on the way.
            n = max(1, int(np.ceil(dist / (speed * world.dt))), int(np.ceil(abs(yaw1 - yaw0) / world.dt)))
            for k in range(1, n + 1):
                g.path.append((start + (target - start) * k / n, yaw0 + (yaw1 - yaw0) * k / n, g.width, True))
                world.step(1)
            while g.path and not world.error:
                world.step(1)
        elif kind == "open":
            world._place_gripper(arm, g.pos, g.yaw, 0.08)
            world.release(arm)
            world.settle(float(op.get("max_s", 4.0)))
        elif kind == "wait":
            end = world.sim_time + float(op["s"])
            while world.sim_time < end and not world.error:
                world.step(1)
                if world.frozen:
                    break
        else:
            raise ValueError(f"operation {i}: unknown op {kind!r}")
        if world.error:
            raise physics.PhysicsError(f"operation {i} ({kind}): {world.error}")
    return {"catches": catches}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", required=True)
    p.add_argument("--script", required=True, help="JSON list of operations")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    try:
        scene = scene_mod.load(args.scene)
        with open(args.script, encoding="utf-8") as f:
            ops = json.load(f)
        if not isinstance(ops, list):
            raise ValueError(f"{args.script}: the script must be a list of operations")
        world = physics.ClothWorld(scene, render=False)
        world.settle(4.0)
        world.start_vertices = world.vertices()
        result = _run(world, ops)
    except (OSError, ValueError, KeyError, TypeError, physics.PhysicsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    result.update({
        "start_vertices": world.start_vertices.round(6).tolist(),
        "end_vertices": world.vertices().round(6).tolist(),
        "slips": world.slips,
        "held": {arm: len(g.held) for arm, g in world.grippers.items()},
        "held_width": {arm: round(g.caught_width, 6) for arm, g in world.grippers.items()},
        "sim_time_s": round(world.sim_time, 4),
    })
    with open(args.out, "w", encoding="utf-8") as f:
        json.dump(result, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
