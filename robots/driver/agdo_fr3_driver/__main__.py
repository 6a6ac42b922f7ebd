"""`python -m agdo_fr3_driver --settings FILE --left HOST --right HOST`: drive the two FR3s of
one rig over the command plane until interrupted."""

from __future__ import annotations

import argparse
import logging
import signal
import threading

import zenoh

from . import settings as settings_mod
from .driver import RigDriver
from .plane import RigKeys
from .safety import Envelope


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--settings", required=True, help="JSON5 settings (robots/zenoh.example.json5)")
    p.add_argument("--left", required=True, help="FCI hostname of the left arm")
    p.add_argument("--right", required=True, help="FCI hostname of the right arm")
    p.add_argument("--state-rate", type=float, default=50.0, help="state stream rate in Hz (30 to 100)")
    p.add_argument("--no-realtime", action="store_true", help="allow a kernel without realtime (simulators only)")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    import franky

    cfg = settings_mod.load(args.settings)
    realtime = franky.RealtimeConfig.Ignore if args.no_realtime else franky.RealtimeConfig.Enforce
    arms = {
        arm: (franky.Robot(host, realtime_config=realtime), franky.Gripper(host))
        for arm, host in (("left", args.left), ("right", args.right))
    }
    session = zenoh.open(settings_mod.zenoh_config(cfg))
    rig = RigDriver(session, RigKeys(cfg["prefix"], cfg["rig"]), arms, franky, Envelope(cfg.get("safety")), args.state_rate)
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    rig.start()
    done.wait()
    rig.close()
    session.close()


if __name__ == "__main__":
    main()
