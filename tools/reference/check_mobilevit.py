#!/usr/bin/env python3
"""Independent check of the committed MobileViT fixtures, numpy only (no torch, no timm).

For every `mobilevit` case in <fixtures>/cases.json this script
  * parses the safetensors files with its own minimal reader and checks the manifest claims
    (sha256, F16 storage of every float tensor, int64 scalar num_batches_tracked, metadata);
  * for the generated case (no weight file) rebuilds the weights from the rule and the
    tensor list in generator.txt with its own SplitMix64 and checks every tensor's f16 bit
    checksum, exact sum and first values, and the total checksum;
  * runs its own float64 MobileViT forward written from ARCHITECTURES.md §4 (channel counts,
    block counts, widths and depths taken from the weight names and shapes; strides, 4 heads,
    2x2 patches, the unfold layout token (b, p=i*2+j, n=a*nw+c) = x[b, ch, 2a+i, 2c+j], the
    bilinear half-pixel resize for odd maps, eps from the metadata); and
  * compares `output` and every stored `act.*` with the stored references (<= 1e-6 relative).
It shares no code with make_mobilevit.py, so it catches generator bugs (wrong activation
tapped, token layout, file not holding what was used).

Usage: check_mobilevit.py [--fixtures DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import re
import sys
from pathlib import Path

import numpy as np

MAX_REL = 1e-6
HEADS = 4


def read_safetensors(path: Path) -> tuple[dict, dict, dict]:
    raw = path.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + n].decode("utf-8"))
    meta = header.pop("__metadata__", {}) or {}
    data = raw[8 + n :]
    tensors, dtypes, end_max = {}, {}, 0
    for name, spec in header.items():
        b, e = spec["data_offsets"]
        end_max = max(end_max, e)
        dt = spec["dtype"]
        kind = {"F32": "<f4", "F16": "<f2", "I64": "<i8"}[dt]
        a = np.frombuffer(data[b:e], kind)
        tensors[name] = (a.astype(np.float64) if dt != "I64" else a).reshape(spec["shape"])
        dtypes[name] = dt
    assert end_max == len(data), f"{path}: trailing or missing bytes"
    return tensors, dtypes, meta


# --------------------------------------------------------------------------- SplitMix64 weights
def splitmix_u(seed: int, n: int) -> np.ndarray:
    mask = (1 << 64) - 1
    # vectorised in uint64: state_k = seed + k * golden (mod 2^64), k = 1..n
    k = np.arange(1, n + 1, dtype=np.uint64)
    with np.errstate(over="ignore"):
        z = np.uint64(seed & mask) + k * np.uint64(0x9E3779B97F4A7C15)
        z ^= z >> np.uint64(30)
        z *= np.uint64(0xBF58476D1CE4E5B9)
        z ^= z >> np.uint64(27)
        z *= np.uint64(0x94D049BB133111EB)
        z ^= z >> np.uint64(31)
    return (z >> np.uint64(40)).astype(np.float64) * (1.0 / 16777216.0)


def regenerate(gen_path: Path) -> tuple[dict, int]:
    """Weights from generator.txt (its tensor list, kinds, gains, seeds), checked line by line."""
    weights, total_bits, offset, n_tensors = {}, 0, 0, 0
    mask = (1 << 64) - 1
    total = None
    for line in gen_path.read_text().splitlines():
        if not line.startswith("tensor "):
            if line.startswith("total "):
                total = dict(kv.split("=") for kv in line.split()[1:])
            continue
        _, idx, name, shape, kind, gain, fan_in, seed, bits, s, first = line.split()
        shape = [int(d) for d in shape.split(",")]
        n = int(np.prod(shape))
        u = splitmix_u(int(seed), n)
        if kind == "bn_running_mean":
            v = (u - 0.5) * 0.2
        elif kind in ("bn_running_var", "bn_weight"):
            v = 0.5 + u
        elif kind == "bn_bias":
            v = (u - 0.5) * 0.4
        elif kind == "ln_weight":
            v = 0.8 + 0.4 * u
        elif kind == "ln_bias":
            v = (u - 0.5) * 0.2
        elif kind == "linear_bias":
            v = (u - 0.5) * 0.1
        elif kind == "weight":
            assert int(fan_in) == int(np.prod(shape[1:])), name
            v = (2.0 * u - 1.0) * (float(gain) * math.sqrt(3.0 / int(fan_in)))
        else:
            raise ValueError(f"{name}: kind {kind}")
        h = v.astype(np.float32).astype(np.float16)
        hb = [int(b) for b in h.view(np.uint16)]
        local = sum((k + 1) * b for k, b in enumerate(hb)) & mask
        assert local == int(bits), f"{name}: bit checksum {local} != {bits}"
        total_bits = (total_bits + sum((offset + k + 1) * b for k, b in enumerate(hb))) & mask
        vals = h.astype(np.float64)
        assert math.fsum(vals.tolist()) == float(s), f"{name}: sum"
        assert [float(x) for x in vals[:4]] == [float(x) for x in first.split(",")], f"{name}: first values"
        assert int(idx) == n_tensors
        weights[name] = vals.reshape(shape)
        offset += n
        n_tensors += 1
    assert total is not None and int(total["tensors"]) == n_tensors and int(total["values"]) == offset
    assert int(total["bits"]) == total_bits, "total bit checksum"
    return weights, n_tensors


# --------------------------------------------------------------------------- float64 forward
def conv(x, w, stride, groups=1):
    """x [N,C,H,W], w [O, C/groups, k, k], symmetric padding k//2, no bias."""
    n, c, h, wd = x.shape
    o, cg, k, _ = w.shape
    p = k // 2
    xp = np.pad(x, ((0, 0), (0, 0), (p, p), (p, p)))
    ho, wo = (h + 2 * p - k) // stride + 1, (wd + 2 * p - k) // stride + 1
    if groups == 1:
        cols = np.empty((n, c, k, k, ho, wo))
        for i in range(k):
            for j in range(k):
                cols[:, :, i, j] = xp[:, :, i : i + stride * ho : stride, j : j + stride * wo : stride]
        return np.einsum("nckluv,ockl->nouv", cols, w, optimize=True)
    assert groups == c == o and cg == 1
    y = np.zeros((n, c, ho, wo))
    for i in range(k):
        for j in range(k):
            y += xp[:, :, i : i + stride * ho : stride, j : j + stride * wo : stride] * w[None, :, 0, i, j, None, None]
    return y


def bn(x, t, prefix, eps):
    s = t[f"{prefix}.weight"] / np.sqrt(t[f"{prefix}.running_var"] + eps)
    b = t[f"{prefix}.bias"] - t[f"{prefix}.running_mean"] * s
    return x * s[None, :, None, None] + b[None, :, None, None]


def silu(x):
    return x / (1.0 + np.exp(-x))


def layernorm(x, t, prefix, eps):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * t[f"{prefix}.weight"] + t[f"{prefix}.bias"]


def linear(x, t, prefix):
    return x @ t[f"{prefix}.weight"].T + t[f"{prefix}.bias"]


def resize_bilinear(x, oh, ow):
    """Bilinear, align_corners=False (half-pixel centres), source index clamped at 0."""
    def axis(n_in, n_out):
        src = (np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5
        src = np.maximum(src, 0.0)
        i0 = np.minimum(np.floor(src).astype(int), n_in - 1)
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, src - i0
    h0, h1, lh = axis(x.shape[2], oh)
    w0, w1, lw = axis(x.shape[3], ow)
    top = x[:, :, h0][:, :, :, w0] * (1 - lw) + x[:, :, h0][:, :, :, w1] * lw
    bot = x[:, :, h1][:, :, :, w0] * (1 - lw) + x[:, :, h1][:, :, :, w1] * lw
    return top * (1 - lh)[None, None, :, None] + bot * lh[None, None, :, None]


def unfold(x):
    """[B, d, H, W] (H, W even) -> [B*4, N, d], sequence b*4 + (i*2+j), token a*nw + c."""
    b, d, h, w = x.shape
    nh, nw = h // 2, w // 2
    t = x.reshape(b, d, nh, 2, nw, 2)            # [b, d, a, i, c, j]
    t = t.transpose(0, 3, 5, 2, 4, 1)            # [b, i, j, a, c, d]
    return t.reshape(b * 4, nh * nw, d)


def fold(t, b, h, w):
    d = t.shape[-1]
    nh, nw = h // 2, w // 2
    x = t.reshape(b, 2, 2, nh, nw, d).transpose(0, 5, 3, 1, 4, 2)   # [b, d, a, i, c, j]
    return x.reshape(b, d, h, w)


def attention(x, t, prefix):
    s, n, d = x.shape
    hd = d // HEADS
    qkv = linear(x, t, f"{prefix}.qkv")
    q, k, v = qkv[..., :d], qkv[..., d : 2 * d], qkv[..., 2 * d :]
    out = np.empty_like(x)
    for hh in range(HEADS):
        sl = slice(hh * hd, (hh + 1) * hd)
        a = q[..., sl] @ k[..., sl].transpose(0, 2, 1) * hd ** -0.5
        a = np.exp(a - a.max(-1, keepdims=True))
        a /= a.sum(-1, keepdims=True)
        out[..., sl] = a @ v[..., sl]
    return linear(out, t, f"{prefix}.proj")


def cna(x, t, prefix, stride, eps, act=True, groups=1):
    y = bn(conv(x, t[f"{prefix}.conv.weight"], stride, groups), t, f"{prefix}.bn", eps)
    return silu(y) if act else y


def ir_block(x, t, p, stride, eps):
    mid = t[f"{p}.conv1_1x1.conv.weight"].shape[0]
    y = cna(x, t, f"{p}.conv1_1x1", 1, eps)
    y = cna(y, t, f"{p}.conv2_kxk", stride, eps, groups=mid)
    y = cna(y, t, f"{p}.conv3_1x1", 1, eps, act=False)
    if stride == 1 and y.shape[1] == x.shape[1]:
        y = y + x
    return y


def mvit_block(x, t, p, bn_eps, ln_eps, acts):
    b, c, h, w = x.shape
    y = cna(x, t, f"{p}.conv_kxk", 1, bn_eps)
    y = conv(y, t[f"{p}.conv_1x1.weight"], 1)
    acts[f"act.{p}.conv_1x1"] = y
    nh, nw = math.ceil(h / 2) * 2, math.ceil(w / 2) * 2
    if (nh, nw) != (h, w):
        y = resize_bilinear(y, nh, nw)
    tok = unfold(y)
    depth = len({m[1] for k in t for m in [re.match(rf"{re.escape(p)}\.transformer\.(\d+)\.", k)] if m})
    for l in range(depth):
        q = f"{p}.transformer.{l}"
        tok = tok + attention(layernorm(tok, t, f"{q}.norm1", ln_eps), t, f"{q}.attn")
        hid = silu(linear(layernorm(tok, t, f"{q}.norm2", ln_eps), t, f"{q}.mlp.fc1"))
        tok = tok + linear(hid, t, f"{q}.mlp.fc2")
        acts[f"act.{p}.transformer.{l}"] = tok
    tok = layernorm(tok, t, f"{p}.norm", ln_eps)
    acts[f"act.{p}.norm"] = tok
    y = fold(tok, b, nh, nw)
    if (nh, nw) != (h, w):
        y = resize_bilinear(y, h, w)
    y = cna(y, t, f"{p}.conv_proj", 1, bn_eps)
    acts[f"act.{p}.conv_proj"] = y
    return cna(np.concatenate([x, y], axis=1), t, f"{p}.conv_fusion", 1, bn_eps)


def forward(t, x, bn_eps, ln_eps):
    acts = {}
    y = cna(x, t, "stem", 2, bn_eps)
    acts["act.stem"] = y
    for s in range(5):
        blocks = sorted({int(m[1]) for k in t for m in [re.match(rf"stages\.{s}\.(\d+)\.", k)] if m})
        for bi in blocks:
            p = f"stages.{s}.{bi}"
            if f"{p}.conv_1x1.weight" in t:
                y = mvit_block(y, t, p, bn_eps, ln_eps, acts)
            else:
                y = ir_block(y, t, p, 2 if (bi == 0 and s > 0) else 1, bn_eps)
        acts[f"act.stages.{s}"] = y
    y = cna(y, t, "final_conv", 1, bn_eps)
    acts["act.final_conv"] = y
    pooled = y.mean(axis=(2, 3))
    acts["act.pool"] = pooled
    acts["output"] = linear(pooled, t, "head.fc")
    return acts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fixtures", type=Path, default=Path(__file__).resolve().parents[2] / "tests" / "fixtures")
    args = ap.parse_args()
    root = args.fixtures
    cases = [c for c in json.loads((root / "cases.json").read_text())["cases"] if c["family"] == "mobilevit"]
    if not cases:
        print("check_mobilevit: no mobilevit cases")
        return 0
    worst_all = 0.0
    for c in cases:
        sha = lambda p: hashlib.sha256(p.read_bytes()).hexdigest()  # noqa: E731
        io_path = root / c["io"]
        assert sha(io_path) == c["io_sha256"], f"{c['name']}: io sha256"
        io, io_dt, io_meta = read_safetensors(io_path)
        assert set(io_dt.values()) == {"F32"} and sorted(io) == sorted(c["io_tensors"]), c["name"]
        assert io_meta.get("case") == c["name"]
        meta = c["weights_metadata"]
        if c["weights"]:
            wpath = root / c["weights"]
            assert sha(wpath) == c["weights_sha256"], f"{c['name']}: weights sha256"
            t, dt, wmeta = read_safetensors(wpath)
            assert wmeta == meta, (wmeta, meta)
            for k, d in dt.items():
                if k.endswith("num_batches_tracked"):
                    assert d == "I64" and t[k].shape == (), k
                else:
                    assert d == c["weight_dtype"], (k, d)
            assert io_meta.get("weights") == c["weights"]
            src = f"{c['weight_dtype']} file"
        else:
            gen = c["weights_generated"]
            gpath = root / gen["file"]
            assert sha(gpath) == gen["file_sha256"], f"{c['name']}: generator.txt sha256"
            t, n = regenerate(gpath)
            assert n == gen["tensors"] and io_meta.get("weights_generator") == gen["file"]
            src = f"SplitMix64 rule ({n} tensors regenerated, checksums ok)"
        assert meta["preprocess"] == "zero_one" and meta["arch"] == c["arch"]
        x = io["input"]
        assert x.min() >= 0.0 and x.max() <= 1.0 and np.allclose(x * 255, np.round(x * 255), atol=1e-4)
        acts = forward(t, x, float(meta["bn_eps"]), float(meta["ln_eps"]))
        worst = 0.0
        for k in io:
            if k == "input":
                continue
            ref = io[k]
            assert acts[k].shape == ref.shape, (c["name"], k, acts[k].shape, ref.shape)
            rel = float(np.abs(acts[k] - ref).max() / np.abs(ref).max())
            assert rel <= MAX_REL, f"{c['name']}: {k}: numpy f64 vs reference rel {rel:.3g}"
            worst = max(worst, rel)
        am = acts["output"].argmax(1).tolist()
        assert am == c["argmax"], (c["name"], am, c["argmax"])
        worst_all = max(worst_all, worst)
        print(f"{c['name']:<20} {c['arch']:<14} {str(list(x.shape)):<18} {len(io) - 1:>2} tensors, max rel vs "
              f"numpy f64 {worst:.2g}, argmax {am}; weights: {src}")
    print(f"check_mobilevit: all MobileViT fixtures consistent (worst {worst_all:.2g} <= {MAX_REL:g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
