#!/usr/bin/env python3
"""Parity fixtures for the tch OS-AGDO / OOAL plugins, made with the PyTorch reference.

`models OUT`: for both models, a tiny random variant with the real parameter names is saved as an
upstream-style training checkpoint (`OUT/<kind>.pth`, to be converted by export_checkpoint.py), and
`OUT/expected.safetensors` holds the inputs (a 224x224 and a 320x240 image, fixed ORB-like
keypoints) and the reference heatmaps: raw, after OEKFM on the fixed keypoints, and raw on the
resized 320x240 image; its metadata holds the CLIP BPE tokens of a few prompt texts.

`backbones OUT`: a tiny random DINOv2 (official names, reference module) and a tiny open_clip CLIP
(the PyPI architecture) saved as `.pth`, plus `backbone_reference.safetensors` with the DINOv2
tensors and CLIP's token embedding, to check what export_backbones.py builds from them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference import models as ref  # noqa: E402

KEYPOINTS = [(3.2, 100.0), (4.0, 4.0), (112.7, 60.3), (50.0, 180.9), (219.0, 219.0), (219.9, 30.0),
             (120.5, 121.5), (124.0, 118.0), (200.0, 2.0), (80.3, 90.6), (160.0, 160.0), (30.0, 30.0)]
TOKEN_TEXTS = [ref.prompt_text(a) + "." for a in ref.AGDDO15_AFFORDANCES] + [
    "fold towel.", "unzip jacket pocket.", "Hang  the T-shirt!", "put_center"]


def image(h: int, w: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                            indexing="ij")
    base = torch.stack([127 + 100 * torch.sin(xx / 17), 127 + 100 * torch.cos(yy / 23),
                        127 + 80 * torch.sin((xx + yy) / 31)], dim=-1)
    noisy = base + 25 * torch.randn(h, w, 3, generator=g)
    return noisy.clamp(0, 255).round().to(torch.uint8)


def make_models(out: Path, seed: int) -> None:
    out.mkdir(parents=True, exist_ok=True)
    img = image(224, 224, seed)
    rect = image(240, 320, seed + 1)
    expected = {"image": img, "image_rect": rect, "keypoints": torch.tensor(KEYPOINTS, dtype=torch.float32)}
    meta = {}
    for i, kind in enumerate(("os-agdo", "ooal")):
        torch.manual_seed(seed + 10 + i)
        model = ref.build(kind, "tiny").eval()
        ref.randomize_(model, torch.Generator().manual_seed(seed + 20 + i))
        torch.save({"iter": 0, "model_state_dict": model.state_dict(), "optimizer_state_dict": {}},
                   out / f"{kind}.pth")
        meta[f"{kind}.heads"] = json.dumps(ref.sizes_metadata(model.sizes))
        with torch.no_grad():
            raw = model(ref.preprocess(img))[0]
            expected[f"{kind}.raw"] = raw.contiguous()
            if kind == "os-agdo":  # OEKFM belongs to OS-AGDO only
                expected[f"{kind}.oekfm"] = ref.oekfm(raw, KEYPOINTS).contiguous()
            expected[f"{kind}.rect_raw"] = model(ref.preprocess(rect))[0].contiguous()
        expected[f"{kind}.eot"] = model.eot.clone()
    tokens = {}
    from open_clip.tokenizer import SimpleTokenizer
    tk = SimpleTokenizer()
    for text in TOKEN_TEXTS:
        tokens[text] = tk.encode(text)
    meta["tokens"] = json.dumps(tokens)
    save_file(expected, str(out / "expected.safetensors"), metadata=meta)
    print(f"wrote fixtures for os-agdo and ooal to {out}")


def make_backbones(out: Path, seed: int) -> None:
    import open_clip
    from open_clip.model import CLIPTextCfg, CLIPVisionCfg

    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    s = ref.Sizes(**ref.SIZES_TINY)
    dino = ref.DinoVisionTransformer(s)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in dino.parameters():
            p.copy_(0.1 * torch.randn(p.shape, generator=g))
    dino_state = {k: v.contiguous() for k, v in dino.state_dict().items()}
    torch.save(dino_state, out / "dinov2.pth")
    clip = open_clip.CLIP(embed_dim=s.dim, vision_cfg=CLIPVisionCfg(layers=1, width=32, head_width=16,
                                                                     patch_size=16, image_size=32),
                          text_cfg=CLIPTextCfg(context_length=77, vocab_size=49408, width=s.text_width,
                                               heads=s.text_heads, layers=s.text_layers))
    with torch.no_grad():
        clip.token_embedding.weight.normal_(0, 0.5, generator=g)
    torch.save(clip.state_dict(), out / "clip.pt")
    reference = {f"dino_model.{k}": v for k, v in dino_state.items()}
    reference["token_embedding"] = clip.token_embedding.weight.detach().contiguous()
    save_file(reference, str(out / "backbone_reference.safetensors"))
    print(f"wrote tiny random backbones to {out}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=["models", "backbones"])
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    (make_models if args.what == "models" else make_backbones)(args.out, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
