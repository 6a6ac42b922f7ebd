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
