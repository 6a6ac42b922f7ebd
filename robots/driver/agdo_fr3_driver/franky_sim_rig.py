"""Two franky-sim FR3s (MuJoCo, real libfranka protocol on 127.x addresses) driven by the
driver node, for tests: `python -m agdo_fr3_driver.franky_sim_rig --rig NAME --listen
tcp/127.0.0.1:PORT`. Prints `ready` once both arms are served; stops on SIGTERM or when
standard input closes."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time

import zenoh

from . import settings as settings_mod
from .driver import RigDriver
from .kinematics import START_POSE
from .plane import RigKeys
from .safety import Envelope


def settle(seconds=2.0):
    """Let freshly spawned simulated arms sag into their start pose: a motion planned while an
    arm still falls does not end at its target. franky's state is only refreshed during
    motions, so this waits on the simulator's clock instead of on measured velocities."""
    time.sleep(seconds)


def add_table(sim, near_x: float, far_x: float, surface_z: float, thickness: float = 0.04):
    """The cell's table top in franky-sim's world, under both arms (their bases 1.6 m apart
    along y): a box whose top is the table surface in the arms' base frames, which the Franka
    Hand's finger and fingertip-pad collision geoms meet, so that a guarded descent stops there
    on contact as it would on the real table."""
    import xml.etree.ElementTree as ET

    if not far_x > near_x:
        raise ValueError(f"--table: far edge {far_x} must lie beyond the near edge {near_x}")
    ET.SubElement(
        sim.worldbody, "geom", name="table", type="box",
        size=f"{(far_x - near_x) / 2} 1.4 {thickness / 2}",
        pos=f"{(far_x + near_x) / 2} 0 {surface_z - thickness / 2}",
        rgba="0.55 0.45 0.35 1", friction="0.8 0.005 0.0001",
    )


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--rig", required=True)
    p.add_argument("--prefix", default="agdo")
    p.add_argument("--listen", required=True, help="zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--safety", default=None, help="safety envelope as JSON (fields of robots/zenoh.example.json5 `safety`)")
    p.add_argument(
        "--world-grasp", default=None,
        help="key prefix of a simulated cell's grasp queryables (e.g. agdo/fsim/world/grasp): grasps close on what its cloth puts between the fingers",
    )
    p.add_argument(
        "--table", default="0.05 1.2 0.0",
        help="the cell's table in the arms' base frames: near edge x, far edge x, surface z (m); the fingers collide with it",
    )
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    import franky
    import franky_sim
    from franky_sim.mujoco_simulator import MujocoSimulator

    cfg = settings_mod.check({"rig": args.rig, "prefix": args.prefix, "listen": [args.listen]}, "command line")
    with MujocoSimulator(enable_visualization=False) as sim:
        # Bases 1.6 m apart (left at +y): robots added at the same place would collide.
        robots = [sim.add_robot(initial_q=START_POSE, position=(0.0, y, 0.0)) for y in (0.8, -0.8)]
        add_table(sim, *(float(v) for v in args.table.split()))
        with franky_sim.SimulationServer(sim) as server:
            server.run_async()
            arms = {
                arm: (franky.Robot(r.hostname, realtime_config=franky.RealtimeConfig.Ignore), franky.Gripper(r.hostname))
                for arm, r in zip(("left", "right"), robots)
            }
            settle()
            session = zenoh.open(settings_mod.zenoh_config(cfg))
            envelope = Envelope(json.loads(args.safety) if args.safety else None)
            rig = RigDriver(session, RigKeys(cfg["prefix"], cfg["rig"]), arms, franky, envelope, state_rate_hz=30.0)
            for d in rig.drivers:
                d.world_grasp = args.world_grasp
            rig.start()
            print("ready", flush=True)
            stop = threading.Event()
            threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
            stop.wait()
            rig.close()
            session.close()


if __name__ == "__main__":
    main()
