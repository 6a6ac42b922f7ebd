#!/usr/bin/env python3
"""Convert a published OS-AGDO (IROS 2025) or OOAL (CVPR 2024) training checkpoint to safetensors.

The upstream training code saves `{'iter', 'model_state_dict', 'optimizer_state_dict'}` with
torch.save. This keeps `model_state_dict` under its own names (a `module.` prefix from
DataParallel is dropped) and writes a safetensors file whose metadata holds the model kind, the
affordance list (JSON, checkpoint channel order) and the head / group counts that tensor shapes
cannot tell. The plugins of `agdo` load the result directly.

    python tools/export_checkpoint.py best.pth os_agdo.safetensors [--model os-agdo|ooal]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference.models import AGDDO15_AFFORDANCES  # noqa: E402


def load_state_dict(path: Path) -> dict:
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # older pickles with non-tensor objects in the optimizer state
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    state = ckpt.get("model_state_dict", ckpt) if isinstance(ckpt, dict) else None
    if not isinstance(state, dict):
        raise SystemExit(f"{path}: expected a dict holding `model_state_dict`")
    out = {}
    for name, value in state.items():
        if torch.is_tensor(value):
            out[name.removeprefix("module.")] = value.detach().contiguous()
    if not out:
        raise SystemExit(f"{path}: the state dict holds no tensors")
    return out


def detect_kind(state: dict) -> str:
    if any(k.startswith("sem.") for k in state) or "prompt_learner.meta_net.linear1.weight" in state:
        return "os-agdo"
    return "ooal"


def metadata(state: dict, kind: str, affordances, heads: dict) -> dict:
    k = state["prompt_learner.token_prefix"].shape[0] if "prompt_learner.token_prefix" in state else None
    if k is not None and k != len(affordances):
        raise SystemExit(f"the checkpoint grounds {k} affordances but {len(affordances)} names were given")
    dino_dim = state["dino_model.cls_token"].shape[-1] if "dino_model.cls_token" in state else 768
    text_width = state["aff_text_encoder.positional_embedding"].shape[-1] \
        if "aff_text_encoder.positional_embedding" in state else 512
    dim = state["lln_norm_1.weight"].shape[0] if "lln_norm_1.weight" in state else 512
    meta = {
        "format": "agdo-grounding-1",
        "model": kind,
        "affordances": json.dumps(list(affordances)),
        "dino_heads": str(heads.get("dino_heads") or max(dino_dim // 64, 1)),
        "text_heads": str(heads.get("text_heads") or max(text_width // 64, 1)),
        "decoder_heads": str(heads.get("decoder_heads") or max(dim // 64, 1)),
    }
    if kind == "os-agdo":
        meta["sem_groups"] = str(heads.get("sem_groups") or 16)
    return meta


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--model", choices=["os-agdo", "ooal"], help="model kind (default: detected)")
    ap.add_argument("--affordances", help="comma-separated names in channel order (default AGDDO15)")
    for name in ("dino-heads", "text-heads", "decoder-heads", "sem-groups"):
        ap.add_argument(f"--{name}", type=int)
    args = ap.parse_args(argv)
    state = load_state_dict(args.checkpoint)
    kind = args.model or detect_kind(state)
    affordances = args.affordances.split(",") if args.affordances else AGDDO15_AFFORDANCES
    heads = {"dino_heads": args.dino_heads, "text_heads": args.text_heads,
             "decoder_heads": args.decoder_heads, "sem_groups": args.sem_groups}
    meta = metadata(state, kind, affordances, heads)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(args.out), metadata=meta)
    print(f"wrote {args.out}: {kind}, {len(state)} tensors, {len(affordances)} affordances")
    return 0


if __name__ == "__main__":
    sys.exit(main())
