#!/usr/bin/env python3
"""Reference implementation, in NumPy, of the affordance-grounding metrics KLD, SIM and NSS
used to evaluate OS-AGDO (IROS 2025) and OOAL (CVPR 2024) on AGDDO15.

Usage: metrics_ref.py PRED.npy GT.png  ->  prints {"kld": .., "sim": .., "nss": ..}

The prediction (a 2-D float array of any size) is resized to 224x224 with bilinear
interpolation and half-pixel centres (PyTorch align_corners=False, no antialias) and min-max
normalised with eps 1e-10; the ground truth (8-bit grey PNG) is divided by 255 and resized the
same way. With eps 1e-12, p = pred / sum(pred), g = gt / sum(gt):
KLD = sum g * ln(g / (p + eps) + eps); SIM = sum min(p, g);
NSS = mean over pixels where (gt - min) / (max - min) > 0.1 of (pred - mean) / std.
The PNG is decoded here with zlib so that only NumPy is needed.
"""
import json
import struct
import sys
import zlib

import numpy as np

SIZE = 224


def read_grey_png(path):
    """Decode a non-interlaced 8-bit greyscale (or grey+alpha / RGB, first channel) PNG."""
    data = open(path, "rb").read()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path}: not a PNG")
    pos, idat, header = 8, b"", None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        pos += 12 + length
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        elif kind == b"IEND":
            break
    width, height, depth, colour, _, _, interlace = header
    channels = {0: 1, 2: 3, 4: 2, 6: 4}[colour]
    if depth != 8 or interlace != 0:
        raise ValueError(f"{path}: need 8-bit non-interlaced, got depth {depth} interlace {interlace}")
    raw = zlib.decompress(idat)
    stride = width * channels
    out = np.zeros((height, stride), dtype=np.uint8)
    prev = np.zeros(stride, dtype=np.int64)
    for y in range(height):
        row_start = y * (stride + 1)
        kind = raw[row_start]
        line = np.frombuffer(raw[row_start + 1:row_start + 1 + stride], dtype=np.uint8).astype(np.int64)
        cur = np.zeros(stride, dtype=np.int64)
        for x in range(stride):
            a = cur[x - channels] if x >= channels else 0
            b = prev[x]
            c = prev[x - channels] if x >= channels else 0
            if kind == 0:
                pred = 0
            elif kind == 1:
                pred = a
            elif kind == 2:
                pred = b
            elif kind == 3:
                pred = (a + b) // 2
            else:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
            cur[x] = (line[x] + pred) & 0xFF
        out[y] = cur
        prev = cur
    return out.reshape(height, width, channels)[:, :, 0]


def resize_bilinear(m, out_h, out_w):
    """Bilinear resize with half-pixel centres, source clamped to the image (align_corners=False)."""
    h, w = m.shape
    if (h, w) == (out_h, out_w):
        return m.copy()

    def axis(n_in, n_out):
        s = (np.arange(n_out, dtype=np.float64) + 0.5) * (n_in / n_out) - 0.5
        s = np.maximum(s, 0.0)
        i0 = np.minimum(np.floor(s).astype(np.int64), n_in - 1)
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, s - i0

    y0, y1, fy = axis(h, out_h)
    x0, x1, fx = axis(w, out_w)
    top = m[y0][:, x0] * (1 - fx) + m[y0][:, x1] * fx
    bottom = m[y1][:, x0] * (1 - fx) + m[y1][:, x1] * fx
    return top * (1 - fy)[:, None] + bottom * fy[:, None]


def metrics(pred, gt_u8):
    pred = resize_bilinear(pred.astype(np.float64), SIZE, SIZE)
    pred = (pred - pred.min()) / (pred.max() - pred.min() + 1e-10)
    gt = resize_bilinear(gt_u8.astype(np.float64) / 255.0, SIZE, SIZE)
    eps = 1e-12
    p = pred / pred.sum()
    g = gt / gt.sum()
    kld = float(np.sum(g * np.log(g / (p + eps) + eps)))
    sim = float(np.sum(np.minimum(p, g)))
    fix = (gt - gt.min()) / (gt.max() - gt.min()) > 0.1
    z = (pred - pred.mean()) / pred.std()
    nss = float(z[fix].mean())
    return {"kld": kld, "sim": sim, "nss": nss}


def main():
    if len(sys.argv) != 3:
        sys.exit("usage: metrics_ref.py PRED.npy GT.png")
    pred = np.load(sys.argv[1])
    if pred.ndim != 2:
        sys.exit(f"{sys.argv[1]}: expected a 2-D array, got shape {pred.shape}")
    print(json.dumps(metrics(pred, read_grey_png(sys.argv[2]))))


if __name__ == "__main__":
    main()
