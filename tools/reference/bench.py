#!/usr/bin/env python3
"""The PyTorch reference side of `agdo bench ground`: time the released way of grounding.

Loads an agdo weight file (safetensors with the upstream names, e.g. from export_checkpoint.py)
into the reference model of `models.py`, sizes read from the tensor shapes and the metadata,
and runs it the way the released code does: fp32 eager, one forward giving every affordance,
on each frame of a frames file ((F, H, W, 3) uint8, resized to 224x224 like the plugins do).
Frame 0 is the warm-up and parity frame: its raw maps are written to --heatmaps; frames 1.. are
timed after --warmup more untimed ones.

    python tools/reference/bench.py --weights W.safetensors --frames F.safetensors \
        --threads 2 --steps 20 --warmup 3 --json out.json --heatmaps raw.safetensors
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from reference import models as ref  # noqa: E402


def count_indexed(names, prefix: str, suffix: str) -> int:
    n = 0
    while f"{prefix}{n}{suffix}" in names:
        n += 1
    return n


def sizes_from_state(state: dict, meta: dict) -> tuple[str, ref.Sizes]:
    """The model kind and every size, from the tensor shapes and the head counts in the metadata."""
    kind = meta.get("model") or ("os-agdo" if any(k.startswith("sem.") for k in state) else "ooal")
    names = set(state)
    shape = lambda k: tuple(state[k].shape)  # noqa: E731
    dino_dim = shape("dino_model.cls_token")[-1]
    dim = shape("embedder.fc2.weight")[0]
    text_width = shape("aff_text_encoder.positional_embedding")[1]
    s = ref.Sizes(
        dino_dim=dino_dim,
        dino_depth=count_indexed(names, "dino_model.blocks.", ".norm1.weight"),
        dino_heads=int(meta.get("dino_heads", max(dino_dim // 64, 1))),
        dino_mlp=shape("dino_model.blocks.0.mlp.fc1.weight")[0],
        patch=shape("dino_model.patch_embed.proj.weight")[-1],
        pos_grid=int(round(math.sqrt(shape("dino_model.pos_embed")[1] - 1))),
        merge_layers=shape("merge_weight")[0],
        dim=dim,
        text_width=text_width,
        text_layers=count_indexed(names, "aff_text_encoder.transformer.resblocks.", ".ln_1.weight"),
        text_heads=int(meta.get("text_heads", max(text_width // 64, 1))),
        text_mlp=shape("aff_text_encoder.transformer.resblocks.0.mlp.c_fc.weight")[0],
        context_length=shape("aff_text_encoder.positional_embedding")[0],
        decoder_layers=count_indexed(names, "seg_decoder.decoder.layers.", ".norm2.weight"),
        decoder_heads=int(meta.get("decoder_heads", max(dim // 64, 1))),
        decoder_ffn=shape("seg_decoder.decoder.layers.0.linear1.weight")[0],
        n_ctx=shape("prompt_learner.ctx")[0],
    )
    if kind == "os-agdo":
        s.meta_hidden = shape("prompt_learner.meta_net.linear1.weight")[0]
        s.sem_hidden = shape("sem.channel_att.0.weight")[0]
        s.sem_groups = int(meta.get("sem_groups", 16))
    if "affordances" in meta:
        s.affordances = json.loads(meta["affordances"])
    return kind, s


def load(path: Path) -> ref.GroundingModel:
    """The reference model with the weights of an agdo weight file (stored-but-unused tensors included)."""
    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
        state = {k: f.get_tensor(k) for k in f.keys() if not k.startswith("train_state.")}
    kind, sizes = sizes_from_state(state, meta)
    model = ref.GroundingModel(kind, sizes)
    missing, unexpected = model.load_state_dict({k: v.float() for k, v in state.items()}, strict=False)
    if missing or unexpected:
        raise SystemExit(f"{path}: missing {missing}, unexpected {unexpected}")
    return model.eval()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=Path, required=True)
    ap.add_argument("--frames", type=Path, required=True)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--heatmaps", type=Path)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = load(args.weights)
    with safe_open(str(args.frames), "pt") as f:
        frames = f.get_tensor("frames")
    if frames.shape[0] < 2:
        raise SystemExit("need at least 2 frames")
    times = []
    with torch.no_grad():
        raw = model(ref.preprocess(frames[0]))[0]
        if args.heatmaps:
            save_file({"raw": raw.contiguous()}, str(args.heatmaps))
        for i in range(args.warmup + args.steps):
            frame = frames[1 + i % (frames.shape[0] - 1)]
            started = time.perf_counter()
            model(ref.preprocess(frame))
            if i >= args.warmup:
                times.append((time.perf_counter() - started) * 1e3)
    args.json.write_text(json.dumps({"threads": args.threads, "step_ms": times}) + "\n")
    times.sort()
    print(f"reference: {len(times)} steps, median {times[len(times) // 2]:.1f} ms on {args.threads} thread(s)",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
