"""Side-by-side picture of one camera frame of the simulated cell: the RGB image and its
depth (near = bright, no data = black), for the README.

    python tools/cell_frame.py RUN/frames/0 docs/cell-frame.jpg
"""

import sys

import numpy as np
from PIL import Image


def main(frame_dir: str, out: str) -> None:
    rgb = np.asarray(Image.open(f"{frame_dir}/rgb.png").convert("RGB"))
    depth = np.asarray(Image.open(f"{frame_dir}/depth.png")).astype(np.float64)
    valid = depth > 0
    lo, hi = np.percentile(depth[valid], [1, 99.5])
    # Near is bright; a 2 cm window around the table shows the noise.
    t = np.clip((hi - depth) / max(hi - lo, 1.0), 0.0, 1.0)
    grey = np.where(valid, 40 + 215 * t, 0).astype(np.uint8)
    holes = np.stack([np.where(valid, grey, 200), np.where(valid, grey, 0), np.where(valid, grey, 0)], axis=-1)
    Image.fromarray(np.concatenate([rgb, holes.astype(np.uint8)], axis=1)).save(out, quality=85)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
