#!/usr/bin/env python3
"""Build an initial OS-AGDO / OOAL weight file from the pretrained DINOv2 and CLIP backbones.

DINOv2 ViT-B/14 (official release, `dinov2_vitb14`, its own names become `dino_model.*`) and the
CLIP ViT-B/16 text transformer (OpenAI release or an open_clip state dict: `transformer.*`,
`positional_embedding`, `ln_final.*`, `text_projection` become `aff_text_encoder.*`) are copied
into the reference model; `prompt_learner.token_prefix` / `token_suffix` are built from CLIP's
`token_embedding` and the CLIP BPE tokens of "X X ... X <affordance words>." as CoOp does; every
trained part keeps a fresh random initialisation. The result is ready for training.

    python tools/export_backbones.py --model os-agdo --dinov2 dinov2_vitb14_pretrain.pth \
        --clip ViT-B-16.pt --out init.safetensors
    python tools/export_backbones.py --model ooal --download --out init.safetensors  # needs internet
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference.models import (AGDDO15_AFFORDANCES, N_CTX, GroundingModel, Sizes,  # noqa: E402
                              fill_prompt_buffers, sizes_metadata)

CLIP_TEXT_KEYS = ("transformer.", "positional_embedding", "ln_final.", "text_projection")


def load_any(path: Path) -> dict:
    """A state dict from a .pth pickle, a TorchScript archive (OpenAI CLIP) or a safetensors file."""
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file
        return load_file(str(path))
    try:
        obj = torch.jit.load(str(path), map_location="cpu").state_dict()
    except RuntimeError:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("model_state_dict", "state_dict", "model"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    return {k.removeprefix("module."): v for k, v in obj.items() if torch.is_tensor(v)}


def download() -> tuple[dict, dict]:
    dino = torch.hub.load("facebookresearch/dinov2", "dinov2_vitb14").state_dict()
    import open_clip
    clip = open_clip.create_model("ViT-B-16", pretrained="openai").state_dict()
    return dino, clip


def count(state: dict, pattern: str) -> int:
    rx = re.compile(pattern)
    found = {int(m.group(1)) for k in state if (m := rx.match(k))}
    return max(found) + 1 if found else 0


def sizes_from(dino: dict, clip: dict, kind: str, affordances, args) -> Sizes:
    dino_dim = dino["cls_token"].shape[-1]
    width = clip["positional_embedding"].shape[-1]
    dim = clip["text_projection"].shape[-1]
    grid = int(round((dino["pos_embed"].shape[1] - 1) ** 0.5))
    return Sizes(
        dino_dim=dino_dim, dino_depth=count(dino, r"blocks\.(\d+)\."), dino_heads=args.dino_heads or dino_dim // 64,
        dino_mlp=dino["blocks.0.mlp.fc1.weight"].shape[0], patch=dino["patch_embed.proj.weight"].shape[-1],
        pos_grid=grid, dim=dim, text_width=width, text_layers=count(clip, r"transformer\.resblocks\.(\d+)\."),
        text_heads=args.text_heads or width // 64, text_mlp=clip["transformer.resblocks.0.mlp.c_fc.weight"].shape[0],
        context_length=clip["positional_embedding"].shape[0], vocab_size=clip["token_embedding.weight"].shape[0],
        decoder_heads=args.decoder_heads or max(dim // 64, 1), decoder_ffn=4 * dim, meta_hidden=max(dim // 16, 1),
        sem_hidden=max(dim // 2, 1), sem_groups=args.sem_groups, n_ctx=N_CTX[kind], affordances=list(affordances))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", choices=sorted(N_CTX), required=True)
    ap.add_argument("--dinov2", type=Path, help="official DINOv2 ViT-B/14 weights (state dict)")
    ap.add_argument("--clip", type=Path, help="CLIP ViT-B/16 weights (OpenAI archive or state dict)")
    ap.add_argument("--download", action="store_true", help="fetch both with torch.hub / open_clip")
    ap.add_argument("--affordances", help="comma-separated names in channel order (default AGDDO15)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dino-heads", type=int)
    ap.add_argument("--text-heads", type=int)
    ap.add_argument("--decoder-heads", type=int)
    ap.add_argument("--sem-groups", type=int, default=16)
    args = ap.parse_args(argv)
    if args.download:
        dino, clip = download()
    elif args.dinov2 and args.clip:
        dino, clip = load_any(args.dinov2), load_any(args.clip)
    else:
        ap.error("give --dinov2 and --clip, or --download")
    affordances = args.affordances.split(",") if args.affordances else AGDDO15_AFFORDANCES

    torch.manual_seed(args.seed)
    sizes = sizes_from(dino, clip, args.model, affordances, args)
    model = GroundingModel(args.model, sizes)
    with torch.no_grad():
        torch.nn.init.normal_(model.prompt_learner.ctx, std=0.02)
    target = model.state_dict()
    missing, misshaped = [], []

    def put(ours: str, theirs: dict, name: str):
        if name not in theirs:
            missing.append(name)
        elif tuple(theirs[name].shape) != tuple(target[ours].shape):
            misshaped.append(f"{name}: {tuple(theirs[name].shape)} for {tuple(target[ours].shape)}")
        else:
            target[ours] = theirs[name].float().contiguous()

    for ours in list(target):
        if ours.startswith("dino_model."):
            put(ours, dino, ours.removeprefix("dino_model."))
        elif ours.startswith("aff_text_encoder."):
            put(ours, clip, ours.removeprefix("aff_text_encoder."))
    if "token_embedding.weight" not in clip:
        missing.append("token_embedding.weight")
    if missing or misshaped:
        raise SystemExit("backbone weights do not fit: missing " + ", ".join(missing) + "; mis-shaped "
                         + ", ".join(misshaped))
    model.load_state_dict(target)
    fill_prompt_buffers(model.prompt_learner, clip["token_embedding.weight"].float(), affordances,
                        sizes.n_ctx, sizes.context_length)
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    meta = {"format": "agdo-grounding-1", "model": args.model, "affordances": json.dumps(affordances),
            "source": "backbones", **sizes_metadata(sizes)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(args.out), metadata=meta)
    print(f"wrote {args.out}: {args.model}, {len(state)} tensors, dino {sizes.dino_dim}x{sizes.dino_depth}, "
          f"text {sizes.text_width}x{sizes.text_layers}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
