"""Reference modules of OS-AGDO (IROS 2025) and OOAL (CVPR 2024), with the upstream parameter names.

Every module keeps the state-dict names of the published checkpoints
(`dino_model.blocks.11.attn.qkv.weight`, `aff_text_encoder.transformer.resblocks.0.attn.in_proj_weight`,
`prompt_learner.token_suffix`, `seg_decoder.decoder.layers.1.multihead_attn.q.weight`,
`sem.label_processor.1.weight`, ...). Sizes are parameters, so small random variants with the same
names can be built for parity fixtures; `SIZES_BASE` holds the real ViT-B/14 + CLIP B/16 sizes.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field, asdict

import torch
import torch.nn as nn
import torch.nn.functional as F

AGDDO15_AFFORDANCES = [
    "clip", "grasp_hat", "grasp_pantswaist", "grasp_shoulder", "grasp_sleeve", "grasp_strap", "hang",
    "pick", "place", "pull", "pull_out", "put_center", "put_hem", "put_pantslegs", "roll",
]
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
INPUT_SIZE = 224
POS_EMBED_OFFSET = 0.1
DEFOSEM_CHANNEL_OFFSET = 0.6
DEFOSEM_SPATIAL_OFFSET = 0.4
DEFOSEM_LABEL_RESIZE = 64
OEKFM_KERNEL = 9
OEKFM_SIGMA = 1.0


@dataclass
class Sizes:
    """Architecture sizes; `SIZES_BASE` is the published model, `SIZES_TINY` the test variant."""

    dino_dim: int = 768
    dino_depth: int = 12
    dino_heads: int = 12
    dino_mlp: int = 3072
    patch: int = 14
    pos_grid: int = 37
    merge_layers: int = 3
    dim: int = 512
    text_width: int = 512
    text_layers: int = 12
    text_heads: int = 8
    text_mlp: int = 2048
    context_length: int = 77
    vocab_size: int = 49408
    decoder_layers: int = 2
    decoder_heads: int = 8
    decoder_ffn: int = 2048
    meta_hidden: int = 32
    sem_hidden: int = 256
    sem_groups: int = 16
    n_ctx: int = 24
    affordances: list = field(default_factory=lambda: list(AGDDO15_AFFORDANCES))


SIZES_BASE = dict(dino_dim=768, dino_depth=12, dino_heads=12, dino_mlp=3072, dim=512, text_width=512,
                  text_layers=12, text_heads=8, text_mlp=2048, decoder_heads=8, decoder_ffn=2048,
                  meta_hidden=32, sem_hidden=256, sem_groups=16)
SIZES_TINY = dict(dino_dim=64, dino_depth=4, dino_heads=2, dino_mlp=128, dim=32, text_width=32,
                  text_layers=2, text_heads=2, text_mlp=64, decoder_heads=2, decoder_ffn=64,
                  meta_hidden=8, sem_hidden=16, sem_groups=16)
N_CTX = {"os-agdo": 24, "ooal": 8}


# ----------------------------------------------------------------------------- DINOv2 ViT


class PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, x):
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.num_heads = heads
        self.scale = (dim // heads) ** -0.5
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0] * self.scale, qkv[1], qkv[2]
        attn = (q @ k.transpose(-2, -1)).softmax(dim=-1)
        return self.proj((attn @ v).transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int, out: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, out or dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(1e-5 * torch.ones(dim))

    def forward(self, x):
        return x * self.gamma


class DinoBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mlp: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = DinoAttention(dim, heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, mlp)
        self.ls2 = LayerScale(dim)

    def forward(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoVisionTransformer(nn.Module):
    def __init__(self, s: Sizes):
        super().__init__()
        self.patch = s.patch
        self.patch_embed = PatchEmbed(s.patch, s.dino_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, s.dino_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + s.pos_grid * s.pos_grid, s.dino_dim))
        self.mask_token = nn.Parameter(torch.zeros(1, s.dino_dim))
        self.blocks = nn.ModuleList([DinoBlock(s.dino_dim, s.dino_heads, s.dino_mlp) for _ in range(s.dino_depth)])
        self.norm = nn.LayerNorm(s.dino_dim, eps=1e-6)

    def interpolate_pos_encoding(self, h0: int, w0: int):
        """Bicubic resampling of the 37x37 grid with scale factors (n + 0.1) / 37 (not an output size)."""
        pos = self.pos_embed.float()
        dim = pos.shape[-1]
        m = int(math.sqrt(pos.shape[1] - 1))
        sx = float(w0 + POS_EMBED_OFFSET) / m
        sy = float(h0 + POS_EMBED_OFFSET) / m
        grid = pos[:, 1:].reshape(1, m, m, dim).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, scale_factor=(sx, sy), mode="bicubic", align_corners=False, antialias=False)
        assert grid.shape[-2:] == (h0, w0), grid.shape
        grid = grid.permute(0, 2, 3, 1).reshape(1, -1, dim)
        return torch.cat([pos[:, :1], grid], dim=1).to(self.pos_embed.dtype)

    def last_blocks(self, x, n: int):
        """Outputs of the last `n` blocks after the final norm: list of (patch tokens, class token)."""
        b, _, h, w = x.shape
        t = self.patch_embed(x)
        t = torch.cat([self.cls_token.expand(b, -1, -1), t], dim=1)
        t = t + self.interpolate_pos_encoding(h // self.patch, w // self.patch)
        outs = []
        for i, blk in enumerate(self.blocks):
            t = blk(t)
            if i >= len(self.blocks) - n:
                o = self.norm(t)
                outs.append((o[:, 1:], o[:, 0]))
        return outs


# ----------------------------------------------------------------------------- CLIP text


class QuickGELU(nn.Module):
    def forward(self, x):
        return x * torch.sigmoid(1.702 * x)


class ResidualAttentionBlock(nn.Module):
    def __init__(self, width: int, heads: int, mlp: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(width, heads)
        self.ln_1 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(OrderedDict([("c_fc", nn.Linear(width, mlp)), ("gelu", QuickGELU()),
                                              ("c_proj", nn.Linear(mlp, width))]))
        self.ln_2 = nn.LayerNorm(width)

    def forward(self, x, mask):
        x = x + self.attn(self.ln_1(x), self.ln_1(x), self.ln_1(x), need_weights=False, attn_mask=mask)[0]
        return x + self.mlp(self.ln_2(x))


class Transformer(nn.Module):
    def __init__(self, width: int, layers: int, heads: int, mlp: int):
        super().__init__()
        self.resblocks = nn.ModuleList([ResidualAttentionBlock(width, heads, mlp) for _ in range(layers)])

    def forward(self, x, mask):
        for blk in self.resblocks:
            x = blk(x, mask)
        return x


class TextEncoder(nn.Module):
    """The CLIP text transformer fed with prompt embeddings (CoOp's TextEncoder)."""

    def __init__(self, s: Sizes):
        super().__init__()
        self.transformer = Transformer(s.text_width, s.text_layers, s.text_heads, s.text_mlp)
        self.positional_embedding = nn.Parameter(torch.zeros(s.context_length, s.text_width))
        self.ln_final = nn.LayerNorm(s.text_width)
        self.text_projection = nn.Parameter(torch.zeros(s.text_width, s.dim))
        mask = torch.full((s.context_length, s.context_length), float("-inf")).triu(1)
        self.register_buffer("attn_mask", mask, persistent=False)

    def forward(self, prompts, eot):
        x = (prompts + self.positional_embedding).permute(1, 0, 2)
        x = self.transformer(x, self.attn_mask).permute(1, 0, 2)
        x = self.ln_final(x)
        return x[torch.arange(x.shape[0]), eot] @ self.text_projection


# ----------------------------------------------------------------------------- prompt learners


def tokenize(texts, context_length: int = 77):
    """CLIP BPE tokens (start, words, end, zero padding), from the vocabulary open_clip ships."""
    from open_clip.tokenizer import tokenize as clip_tokenize

    return clip_tokenize(texts, context_length=context_length)


def prompt_text(affordance: str) -> str:
    return affordance.replace("_", " ")


def prompt_tokens(affordances, n_ctx: int, context_length: int = 77):
    """CoOp prompts "X X ... X <words>." as token ids (K, L) and their end-of-text positions."""
    prefix = " ".join(["X"] * n_ctx)
    tokens = tokenize([f"{prefix} {prompt_text(a)}." for a in affordances], context_length)
    return tokens, tokens.argmax(dim=-1)


class CoOpPromptLearner(nn.Module):
    """OOAL: shared context vectors between the start token and the class words."""

    def __init__(self, s: Sizes):
        super().__init__()
        k, w, n = len(s.affordances), s.text_width, s.n_ctx
        self.ctx = nn.Parameter(torch.zeros(n, w))
        self.register_buffer("token_prefix", torch.zeros(k, 1, w))
        self.register_buffer("token_suffix", torch.zeros(k, s.context_length - 1 - n, w))

    def forward(self):
        k = self.token_prefix.shape[0]
        return torch.cat([self.token_prefix, self.ctx.unsqueeze(0).expand(k, -1, -1), self.token_suffix], dim=1)


class CoCoOpPromptLearner(nn.Module):
    """OS-AGDO: context vectors shifted per image by the Meta-Net."""

    def __init__(self, s: Sizes):
        super().__init__()
        k, w, n = len(s.affordances), s.text_width, s.n_ctx
        self.ctx = nn.Parameter(torch.zeros(n, w))
        self.meta_net = nn.Sequential(OrderedDict([("linear1", nn.Linear(s.dim, s.meta_hidden)),
                                                   ("relu", nn.ReLU(inplace=True)),
                                                   ("linear2", nn.Linear(s.meta_hidden, w))]))
        self.register_buffer("token_prefix", torch.zeros(k, 1, w))
        self.register_buffer("token_suffix", torch.zeros(k, s.context_length - 1 - n, w))

    def forward(self, im_feature):
        """im_feature (C,) -> prompts (K, L, W) for one image."""
        ctx = self.ctx + self.meta_net(im_feature.unsqueeze(0))
        k = self.token_prefix.shape[0]
        return torch.cat([self.token_prefix, ctx.expand(k, -1, -1), self.token_suffix], dim=1)


def fill_prompt_buffers(learner, token_embedding, affordances, n_ctx, context_length=77):
    """token_prefix / token_suffix from a CLIP token embedding table, as CoOp builds them."""
    tokens, _ = prompt_tokens(affordances, n_ctx, context_length)
    with torch.no_grad():
        emb = token_embedding[tokens]
        learner.token_prefix.copy_(emb[:, :1])
        learner.token_suffix.copy_(emb[:, 1 + n_ctx:])


# ----------------------------------------------------------------------------- DefoSEM, decoder


class DefoSEM(nn.Module):
    def __init__(self, s: Sizes):
        super().__init__()
        k, c = len(s.affordances), s.dim
        self.grid = INPUT_SIZE // s.patch
        self.label_processor = nn.Sequential(nn.AdaptiveAvgPool2d(self.grid), nn.Conv2d(k, c, 3, padding=1),
                                             nn.GroupNorm(s.sem_groups, c), nn.ReLU(inplace=True))
        self.channel_att = nn.Sequential(nn.Conv2d(2 * c, s.sem_hidden, 1), nn.ReLU(inplace=True),
                                         nn.Conv2d(s.sem_hidden, c, 1), nn.Sigmoid())
        self.spatial_att = nn.Sequential(nn.Conv2d(c, 1, 1), nn.Sigmoid())

    def forward(self, dense, label):
        b, n, c = dense.shape
        x = dense.transpose(1, 2).reshape(b, c, self.grid, self.grid)
        lab = F.interpolate(label, size=(DEFOSEM_LABEL_RESIZE, DEFOSEM_LABEL_RESIZE), mode="bilinear",
                            align_corners=False)
        lab = self.label_processor(lab)
        wc = self.channel_att(torch.cat([x, lab], dim=1))
        ws = self.spatial_att(x)
        out = x * (DEFOSEM_CHANNEL_OFFSET + wc) * (DEFOSEM_SPATIAL_OFFSET + ws)
        return out.reshape(b, c, n).transpose(1, 2)


class ClsGuidedAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.scale = (dim // heads) ** -0.5
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, query, memory, cls):
        b, k, c = query.shape
        n, h, d = memory.shape[1], self.heads, c // self.heads
        q = self.q(query).reshape(b, k, h, d).permute(0, 2, 1, 3)
        key = self.k(memory).reshape(b, n, h, d).permute(0, 2, 1, 3)
        v = self.v(memory).reshape(b, n, h, d).permute(0, 2, 1, 3)
        attn = ((q @ key.transpose(-2, -1)) * self.scale).softmax(dim=-1)
        cls_h = cls.reshape(b, 1, h, d).permute(0, 2, 1, 3)
        gate = ((cls_h @ key.transpose(-2, -1)) * self.scale).mean(dim=1, keepdim=True).sigmoid()
        attn = gate * attn
        return self.proj((attn @ v).transpose(1, 2).reshape(b, k, c))


class DecoderLayer(nn.Module):
    def __init__(self, dim: int, heads: int, ffn: int):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads)  # stored, never used
        self.norm1 = nn.LayerNorm(dim)  # stored, never used
        self.multihead_attn = ClsGuidedAttention(dim, heads)
        self.linear1 = nn.Linear(dim, ffn)
        self.linear2 = nn.Linear(ffn, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.norm3 = nn.LayerNorm(dim)

    def forward(self, tgt, memory, cls):
        tgt = self.norm2(tgt + self.multihead_attn(tgt, memory, cls))
        return self.norm3(tgt + self.linear2(F.relu(self.linear1(tgt))))


class TransformerDecoder(nn.Module):
    def __init__(self, s: Sizes):
        super().__init__()
        self.layers = nn.ModuleList([DecoderLayer(s.dim, s.decoder_heads, s.decoder_ffn)
                                     for _ in range(s.decoder_layers)])

    def forward(self, tgt, memory, cls):
        for layer in self.layers:
            tgt = layer(tgt, memory, cls)
        return tgt


class SegDecoder(nn.Module):
    def __init__(self, s: Sizes):
        super().__init__()
        self.decoder = TransformerDecoder(s)


class Embedder(nn.Module):
    def __init__(self, dino_dim: int, dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(dino_dim)
        self.fc1 = nn.Linear(dino_dim, dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(dim, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(self.norm(x))))


# ----------------------------------------------------------------------------- whole models


class GroundingModel(nn.Module):
    """OS-AGDO (`kind="os-agdo"`) or OOAL (`kind="ooal"`) with the upstream state-dict names."""

    def __init__(self, kind: str, s: Sizes):
        super().__init__()
        assert kind in N_CTX, kind
        self.kind, self.sizes = kind, s
        self.dino_model = DinoVisionTransformer(s)
        self.lln_linear = nn.ModuleList([nn.Linear(s.dino_dim, s.dino_dim) for _ in range(s.merge_layers)])
        self.lln_norm = nn.ModuleList([nn.LayerNorm(s.dino_dim) for _ in range(s.merge_layers)])
        self.merge_weight = nn.Parameter(torch.ones(s.merge_layers) / s.merge_layers)
        self.embedder = Embedder(s.dino_dim, s.dim)
        self.lln_norm_1 = nn.LayerNorm(s.dim)
        self.linear_cls = nn.Linear(s.dino_dim, s.dim)
        self.aff_text_encoder = TextEncoder(s)
        self.lln_norm_2 = nn.LayerNorm(s.dim)
        self.seg_decoder = SegDecoder(s)
        if kind == "os-agdo":
            self.prompt_learner = CoCoOpPromptLearner(s)
            self.sem = DefoSEM(s)
        else:
            self.prompt_learner = CoOpPromptLearner(s)
        _, eot = prompt_tokens(s.affordances, s.n_ctx, s.context_length)
        self.register_buffer("eot", eot, persistent=False)

    def visual(self, image, label=None):
        """Normalised image (B,3,H,W) -> dense (B,N,C) and cls (B,C)."""
        outs = self.dino_model.last_blocks(image, self.sizes.merge_layers)
        w = self.merge_weight.softmax(dim=0)
        dense = sum(w[i] * self.lln_norm[i](self.lln_linear[i](p)) for i, (p, _) in enumerate(outs))
        dense = self.lln_norm_1(self.embedder(dense))
        cls = self.linear_cls(outs[-1][1])
        if self.kind == "os-agdo":
            if label is None:
                b = image.shape[0]
                label = image.new_zeros(b, len(self.sizes.affordances), INPUT_SIZE, INPUT_SIZE)
            dense = self.sem(dense, label)
        return dense, cls

    def text(self, dense):
        if self.kind == "os-agdo":
            feats = [self.aff_text_encoder(self.prompt_learner(dense[b].mean(dim=0)), self.eot)
                     for b in range(dense.shape[0])]
            return self.lln_norm_2(torch.stack(feats))
        feats = self.aff_text_encoder(self.prompt_learner(), self.eot)
        return self.lln_norm_2(feats).unsqueeze(0).expand(dense.shape[0], -1, -1)

    def forward(self, image, label=None):
        """Raw heatmaps (B, K, 224, 224) in (0, 1)."""
        dense, cls = self.visual(image, label)
        out = self.seg_decoder.decoder(self.text(dense), dense, cls)
        logits = out @ dense.transpose(1, 2) * dense.shape[-1] ** -0.5
        g = int(math.sqrt(dense.shape[1]))
        heat = logits.sigmoid().reshape(out.shape[0], out.shape[1], g, g)
        return F.interpolate(heat, size=(INPUT_SIZE, INPUT_SIZE), mode="bilinear", align_corners=False)


def preprocess(rgb_uint8):
    """(H, W, 3) uint8 tensor -> (1, 3, 224, 224) ImageNet-normalised; a 224x224 input is not resampled."""
    x = rgb_uint8.permute(2, 0, 1).unsqueeze(0).float()
    if x.shape[-2:] != (INPUT_SIZE, INPUT_SIZE):
        x = F.interpolate(x, size=(INPUT_SIZE, INPUT_SIZE), mode="bilinear", align_corners=False, antialias=True)
    x = x / 255.0
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (x - mean) / std


def oekfm_map(keypoints, height: int, width: int):
    """Per-pixel maximum of 9x9 sigma-1 Gaussians at (int x, int y), rescaled to [1, 2]."""
    r = OEKFM_KERNEL // 2
    ax = torch.linspace(-r, r, OEKFM_KERNEL, dtype=torch.float64)
    kernel = torch.exp(-(ax[None, :] ** 2 + ax[:, None] ** 2) / (2 * OEKFM_SIGMA ** 2)).float()
    m = torch.zeros(height, width)
    for x, y in keypoints:
        cx, cy = int(x), int(y)
        if cx - r < 0 or cy - r < 0 or cx + r >= width or cy + r >= height:
            continue
        win = m[cy - r:cy + r + 1, cx - r:cx + r + 1]
        m[cy - r:cy + r + 1, cx - r:cx + r + 1] = torch.maximum(win, kernel)
    m = m.clamp(0, 2)
    return 1 + (m - m.min()) / (m.max() - m.min() + 1e-8)


def oekfm(heat, keypoints):
    """P = clamp(M' * heat, 0, 1) on every channel."""
    return (oekfm_map(keypoints, heat.shape[-2], heat.shape[-1]) * heat).clamp(0, 1)


def randomize_(model: GroundingModel, generator: torch.Generator):
    """Give every parameter and buffer a non-trivial random value (norm weights near 1)."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            leaf = name.rsplit(".", 1)[-1]
            if leaf == "weight" and p.dim() == 1:
                p.copy_(1 + 0.2 * torch.randn(p.shape, generator=generator))
            elif leaf in ("bias", "in_proj_bias"):
                p.copy_(0.1 * torch.randn(p.shape, generator=generator))
            elif leaf == "gamma":
                p.copy_(0.3 + 0.1 * torch.randn(p.shape, generator=generator))
            elif p.dim() >= 2 and leaf.endswith("weight"):
                fan_in = p[0].numel()
                p.copy_(torch.randn(p.shape, generator=generator) / math.sqrt(fan_in))
            else:
                p.copy_(0.5 * torch.randn(p.shape, generator=generator))
        s = model.sizes
        token_embedding = 0.5 * torch.randn(s.vocab_size, s.text_width, generator=generator)
        fill_prompt_buffers(model.prompt_learner, token_embedding, s.affordances, s.n_ctx, s.context_length)
    return token_embedding


def build(kind: str, preset: str = "tiny", affordances=None) -> GroundingModel:
    sizes = dict(SIZES_TINY if preset == "tiny" else SIZES_BASE)
    s = Sizes(**sizes, n_ctx=N_CTX[kind])
    if affordances is not None:
        s.affordances = list(affordances)
    return GroundingModel(kind, s)


def sizes_metadata(s: Sizes) -> dict:
    """The head counts and group count, which tensor shapes cannot tell."""
    return {"dino_heads": str(s.dino_heads), "text_heads": str(s.text_heads),
            "decoder_heads": str(s.decoder_heads), "sem_groups": str(s.sem_groups)}


__all__ = [n for n in dir() if not n.startswith("_")] + ["asdict"]
