#!/usr/bin/env python3
"""An upstream-style training checkpoint of OS-AGDO (IROS 2025) or OOAL (CVPR 2024) with random weights.

The reference model of `tools/reference/models.py` at the published sizes (`--size base`: DINOv2
ViT-B/14 + CLIP ViT-B/16 text) or the test sizes (`tiny`), every parameter and buffer given a
non-trivial random value (`randomize_`: norm weights near 1, LayerScale near 0.3, fan-in scaled
matrices), saved as `{'iter', 'model_state_dict', 'optimizer_state_dict'}` the way the released
training code saves. Convert it with export_checkpoint.py like a published checkpoint; the
result has the real names and shapes, for benchmarks and full-size parity checks where the
published weights are not at hand.

    python tools/random_checkpoint.py runs/bench/os-agdo.pth --model os-agdo --size base
    python tools/export_checkpoint.py runs/bench/os-agdo.pth runs/bench/os-agdo.safetensors
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference import models as ref  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--model", choices=["os-agdo", "ooal"], default="os-agdo")
    ap.add_argument("--size", choices=["base", "tiny"], default="base")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    torch.manual_seed(args.seed)
    model = ref.build(args.model, args.size)
    ref.randomize_(model, torch.Generator().manual_seed(args.seed))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"iter": 0, "model_state_dict": model.state_dict(), "optimizer_state_dict": {}}, args.out)
    n = sum(t.numel() for t in model.state_dict().values())
    print(f"wrote {args.out}: random {args.model} {args.size}, {n / 1e6:.1f} M values")
    return 0


if __name__ == "__main__":
    sys.exit(main())
