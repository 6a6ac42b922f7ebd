#!/usr/bin/env python3
"""A PyTorch reference trainer of OS-AGDO (IROS 2025) / OOAL (CVPR 2024), for train-step parity.

Written from the training recipe of the released code (docs: upstream-reference.md): binary
cross-entropy between all K heatmaps after OEKFM (OS-AGDO) and label / 255; SGD with lr 0.01,
momentum 0.9, Nesterov, weight decay 5e-4; cosine annealing over all iterations, stepped once
per iteration; batch 1; trainable: embedder, prompt_learner.ctx, seg_decoder, lln_*,
merge_weight, linear_cls, the rest frozen. Recipe `published` feeds the ground-truth maps to
DefoSEM as the released code does; `fixed` also trains DefoSEM and the Meta-Net and feeds zeros.

`make OUT`: a tiny random model with the real names, converted to OUT/<kind>.safetensors by
export_checkpoint.py, one fixed batch (a 224x224 photo, the label maps of one affordance from a
mask, fixed OEKFM keypoints; no augmentation), and --steps steps of each recipe from the same
weights on that batch. OUT/expected.safetensors holds the inputs, each step's loss
(`<recipe>.loss`) and every trainable tensor after the last step (`<recipe>.<name>`).

    python tools/reference/train_step.py make OUT --model os-agdo --steps 3
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import save_file

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
from reference import models as ref  # noqa: E402

LEARNING_RATE = 0.01
MOMENTUM = 0.9
WEIGHT_DECAY = 5e-4
TRAINABLE = ("embedder.", "prompt_learner.ctx", "seg_decoder.", "lln_", "merge_weight", "linear_cls.")
FIXED_EXTRA = ("sem.", "prompt_learner.meta_net.")
KEYPOINTS = [(30.2, 40.0), (112.7, 60.3), (50.0, 180.9), (120.5, 121.5), (124.0, 118.0), (80.3, 90.6),
             (160.0, 160.0), (200.0, 30.0), (4.0, 4.0), (219.9, 219.9)]
AFFORDANCE = "grasp_sleeve"


def trainable(recipe: str):
    return TRAINABLE + (FIXED_EXTRA if recipe == "fixed" else ())


def photo(seed: int) -> torch.Tensor:
    """A 224x224 uint8 photo: colour bands and noise."""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(224.0), torch.arange(224.0), indexing="ij")
    base = torch.stack([127 + 100 * torch.sin(xx / 17), 127 + 100 * torch.cos(yy / 23),
                        127 + 80 * torch.sin((xx + yy) / 31)], dim=-1)
    return (base + 25 * torch.randn(224, 224, 3, generator=g)).clamp(0, 255).round().to(torch.uint8)


def labels(affordances, affordance: str) -> torch.Tensor:
    """(1, K, 224, 224) label / 255: a soft elliptic mask on one affordance channel, zeros elsewhere."""
    yy, xx = torch.meshgrid(torch.arange(224.0), torch.arange(224.0), indexing="ij")
    mask = torch.exp(-(((xx - 90) / 30) ** 2 + ((yy - 130) / 18) ** 2))
    mask = (mask * 255).round() / 255  # an 8-bit mask, as the released data holds
    out = torch.zeros(1, len(affordances), 224, 224)
    out[0, affordances.index(affordance)] = mask
    return out


def train(model, image, label, recipe: str, steps: int):
    """`steps` SGD steps on one batch; returns the losses and the trainable tensors after them."""
    names = trainable(recipe)
    params = []
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith(names))
        if p.requires_grad:
            params.append(p)
    opt = torch.optim.SGD(params, lr=LEARNING_RATE, momentum=MOMENTUM, nesterov=True, weight_decay=WEIGHT_DECAY)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps)
    losses = []
    for _ in range(steps):
        opt.zero_grad()
        heat = model(image, label if recipe == "published" else None)
        pred = ref.oekfm(heat, KEYPOINTS) if model.kind == "os-agdo" else heat
        loss = F.binary_cross_entropy(pred, label)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    after = {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad}
    return losses, after


def make(out: Path, kind: str, steps: int, seed: int) -> None:
    sys.path.insert(0, str(HERE.parent))
    import export_checkpoint

    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    model = ref.build(kind, "tiny")
    ref.randomize_(model, torch.Generator().manual_seed(seed))
    pth = out / f"{kind}.pth"
    torch.save({"iter": 0, "model_state_dict": model.state_dict(), "optimizer_state_dict": {}}, pth)
    heads = ref.sizes_metadata(model.sizes)
    export_checkpoint.main([str(pth), str(out / f"{kind}.safetensors"), "--dino-heads", heads["dino_heads"],
                            "--text-heads", heads["text_heads"], "--decoder-heads", heads["decoder_heads"]])
    state = {k: v.clone() for k, v in model.state_dict().items()}
    img = photo(seed)
    image = ref.preprocess(img)
    label = labels(model.sizes.affordances, AFFORDANCE)
    expected = {"image": image.contiguous(), "labels": label.contiguous(),
                "keypoints": torch.tensor(KEYPOINTS, dtype=torch.float32)}
    recipes = ("published", "fixed") if kind == "os-agdo" else ("published",)
    for recipe in recipes:
        model.load_state_dict(state)
        model.train()
        losses, after = train(model, image, label, recipe, steps)
        expected[f"{recipe}.loss"] = torch.tensor(losses, dtype=torch.float64)
        for name, t in after.items():
            expected[f"{recipe}.{name}"] = t.contiguous()
        print(f"{kind} {recipe}: losses {', '.join(f'{x:.6f}' for x in losses)}; {len(after)} trainable tensors")
    meta = {"steps": str(steps), "affordance": AFFORDANCE, "recipes": json.dumps(list(recipes))}
    save_file(expected, str(out / "expected.safetensors"), metadata=meta)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=["make"])
    ap.add_argument("out", type=Path)
    ap.add_argument("--model", choices=["os-agdo", "ooal"], default="os-agdo")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    make(args.out, args.model, args.steps, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
