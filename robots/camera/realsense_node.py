"""Camera node for the Intel RealSense D435i: publishes depth-aligned RGB-D frames with the
colour intrinsics on a Zenoh key in the `agdo.rgbd/1` format (see README.md next to this
file). Needs `pyrealsense2`, `numpy` and `eclipse-zenoh`."""

from __future__ import annotations

import argparse
import json
import struct
import time

import numpy as np

SCHEMA = "agdo.rgbd/1"


def encode(rgb: np.ndarray, depth: np.ndarray, intrinsics: dict, seq: int, depth_unit_m: float) -> bytes:
    """One message: `RGBD`, u32 LE header length, JSON header, RGB8 rows, u16 LE depth rows."""
    h, w = depth.shape
    if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8 or depth.dtype != np.uint16:
        raise ValueError(f"need aligned uint8 RGB {h}x{w}x3 and uint16 depth {h}x{w}")
    header = json.dumps({
        "schema": SCHEMA, "seq": seq, "stamp_ms": int(time.time() * 1000), "width": w, "height": h,
        "intrinsics": intrinsics, "depth_unit_m": depth_unit_m, "rgb_format": "rgb8", "depth_format": "z16le",
    }).encode()
    return b"RGBD" + struct.pack("<I", len(header)) + header + rgb.tobytes() + depth.astype("<u2").tobytes()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--key", required=True, help="Zenoh key, e.g. agdo/cell-1/camera/rgbd")
    p.add_argument("--connect", action="append", default=[], help="endpoint of the planner or router")
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fps", type=int, default=15)
    args = p.parse_args(argv)
    import pyrealsense2 as rs
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    session = zenoh.open(conf)
    publisher = session.declare_publisher(args.key, encoding=f"application/octet-stream;{SCHEMA}")

    pipeline, config = rs.pipeline(), rs.config()
    config.enable_stream(rs.stream.color, args.width, args.height, rs.format.rgb8, args.fps)
    config.enable_stream(rs.stream.depth, args.width, args.height, rs.format.z16, args.fps)
    profile = pipeline.start(config)
    depth_unit = profile.get_device().first_depth_sensor().get_depth_scale()
    align = rs.align(rs.stream.color)
    seq = 0
    try:
        while True:
            frames = align.process(pipeline.wait_for_frames())
            color, depth = frames.get_color_frame(), frames.get_depth_frame()
            if not color or not depth:
                continue
            i = color.profile.as_video_stream_profile().intrinsics
            intr = {"width": i.width, "height": i.height, "fx": i.fx, "fy": i.fy, "ppx": i.ppx, "ppy": i.ppy}
            seq += 1
            publisher.put(encode(np.asanyarray(color.get_data()), np.asanyarray(depth.get_data()), intr, seq, depth_unit))
    finally:
        pipeline.stop()
        session.close()


if __name__ == "__main__":
    main()
