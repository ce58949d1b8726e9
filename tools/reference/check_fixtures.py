#!/usr/bin/env python3
"""Independent check of the committed MobileNetV2 fixtures, numpy only (no torch).

For every `mobilenetv2` case in <fixtures>/cases.json this script
  * parses the safetensors files with its own minimal reader (8-byte length,
    JSON header, raw little-endian F32/F16/BF16/I64 data), as the engine will;
  * checks the manifest claims: sha256, storage dtype of every float tensor,
    int64 scalar num_batches_tracked, metadata keys;
  * maps torchvision names to timm names with its own rules (Appendix A);
  * runs its own float64 MobileNetV2 forward that takes every channel count
    from the weight shapes, strides and padding from ARCHITECTURES.md §2,
    BN eps from the metadata; and
  * compares `output` and every stored `act.*` with the stored references.
It shares no code with the generator, so it catches generator bugs (wrong
activation tapped, bad rename, file not holding what was used).

Usage: check_fixtures.py [--fixtures DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
from pathlib import Path

import numpy as np

STAGE_STRIDES = [1, 2, 2, 2, 1, 2, 1]  # first block of timm blocks.i; the others stride 1
MAX_REL = 1e-6  # f64 forward vs references that are f64 results rounded to f32


def read_safetensors(path: Path) -> tuple[dict, dict, dict]:
    raw = path.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + n].decode("utf-8"))
    meta = header.pop("__metadata__", {}) or {}
    data = raw[8 + n :]
    tensors, dtypes = {}, {}
    end_max = 0
    for name, spec in header.items():
        b, e = spec["data_offsets"]
        end_max = max(end_max, e)
        buf = data[b:e]
        dt, shape = spec["dtype"], spec["shape"]
        if dt == "F32":
            a = np.frombuffer(buf, "<f4").astype(np.float64)
        elif dt == "F16":
            a = np.frombuffer(buf, "<f2").astype(np.float64)
        elif dt == "BF16":
            a = (np.frombuffer(buf, "<u2").astype(np.uint32) << 16).view("<f4").astype(np.float64)
        elif dt == "I64":
            a = np.frombuffer(buf, "<i8")
        else:
            raise ValueError(f"{path}: {name}: unexpected dtype {dt}")
        tensors[name] = a.reshape(shape)
        dtypes[name] = dt
    assert end_max == len(data), f"{path}: trailing or missing bytes"
    return tensors, dtypes, meta


def tv_to_timm(name: str) -> str:
    """torchvision mobilenet_v2 name → timm mobilenetv2 name (own rules, Appendix A)."""
    depths = [1, 2, 3, 4, 3, 3, 1]
    starts = np.cumsum([1] + depths[:-1])  # features index of each stage's first block
    m = re.fullmatch(r"features\.0\.0\.weight", name)
    if m:
        return "conv_stem.weight"
    m = re.fullmatch(r"features\.0\.1\.(\w+)", name)
    if m:
        return f"bn1.{m[1]}"
    m = re.fullmatch(r"features\.18\.0\.weight", name)
    if m:
        return "conv_head.weight"
    m = re.fullmatch(r"features\.18\.1\.(\w+)", name)
    if m:
        return f"bn2.{m[1]}"
    m = re.fullmatch(r"classifier\.1\.(weight|bias)", name)
    if m:
        return f"classifier.{m[1]}"
    m = re.fullmatch(r"features\.(\d+)\.conv\.([\d.]+)\.(\w+)", name)
    f, sub, leaf = int(m[1]), m[2], m[3]
    stage = int(np.searchsorted(starts, f, side="right") - 1)
    idx = f - starts[stage]
    if stage == 0:
        mod = {"0.0": "conv_dw", "0.1": "bn1", "1": "conv_pw", "2": "bn2"}[sub]
    else:
        mod = {"0.0": "conv_pw", "0.1": "bn1", "1.0": "conv_dw", "1.1": "bn2", "2": "conv_pwl", "3": "bn3"}[sub]
    return f"blocks.{stage}.{idx}.{mod}.{leaf}"


def conv(x, w, stride, groups):
    """PyTorch-convention conv2d, symmetric padding k//2, no bias; x [N,C,H,W] f64."""
    n, c, h, wd = x.shape
    o, cg, kh, kw = w.shape
    ph, pw = kh // 2, kw // 2
    ho = (h + 2 * ph - kh) // stride + 1
    wo = (wd + 2 * pw - kw) // stride + 1
    xp = np.pad(x, ((0, 0), (0, 0), (ph, ph), (pw, pw)))
    taps = lambda ky, kx: xp[:, :, ky : ky + stride * (ho - 1) + 1 : stride, kx : kx + stride * (wo - 1) + 1 : stride]
    if groups == 1:
        cols = np.stack([taps(ky, kx) for ky in range(kh) for kx in range(kw)], axis=2)  # N,C,K,Ho,Wo
        cols = cols.reshape(n, c * kh * kw, ho * wo)
        return (w.reshape(o, -1) @ cols).reshape(n, o, ho, wo)
    assert groups == c == o and cg == 1, "only depthwise grouped convs in MobileNetV2"
    out = np.zeros((n, c, ho, wo))
    for ky in range(kh):
        for kx in range(kw):
            out += w[:, 0, ky, kx].reshape(1, c, 1, 1) * taps(ky, kx)
    return out


def bn(x, t, prefix, eps):
    g, b, m, v = (t[f"{prefix}.{k}"].reshape(1, -1, 1, 1) for k in ("weight", "bias", "running_mean", "running_var"))
    return (x - m) / np.sqrt(v + eps) * g + b


relu6 = lambda x: np.clip(x, 0.0, 6.0)


def forward(t: dict, x: np.ndarray, eps: float) -> dict:
    acts = {}
    y = relu6(bn(conv(x, t["conv_stem.weight"], 2, 1), t, "bn1", eps))
    acts["act.stem"] = y
    stage = 0
    while f"blocks.{stage}.0.conv_dw.weight" in t:
        j = 0
        while f"blocks.{stage}.{j}.conv_dw.weight" in t:
            p = f"blocks.{stage}.{j}"
            s = STAGE_STRIDES[stage] if j == 0 else 1
            inp = y
            if f"{p}.conv_pwl.weight" in t:  # inverted residual
                h = relu6(bn(conv(inp, t[f"{p}.conv_pw.weight"], 1, 1), t, f"{p}.bn1", eps))
                dw = t[f"{p}.conv_dw.weight"]
                h = relu6(bn(conv(h, dw, s, dw.shape[0]), t, f"{p}.bn2", eps))
                h = bn(conv(h, t[f"{p}.conv_pwl.weight"], 1, 1), t, f"{p}.bn3", eps)
            else:  # depthwise separable (blocks.0.0)
                dw = t[f"{p}.conv_dw.weight"]
                h = relu6(bn(conv(inp, dw, s, dw.shape[0]), t, f"{p}.bn1", eps))
                h = bn(conv(h, t[f"{p}.conv_pw.weight"], 1, 1), t, f"{p}.bn2", eps)
            y = h + inp if (s == 1 and inp.shape[1] == h.shape[1]) else h
            j += 1
        acts[f"act.blocks.{stage}"] = y
        stage += 1
    assert stage == 7, f"found {stage} stages"
    y = relu6(bn(conv(y, t["conv_head.weight"], 1, 1), t, "bn2", eps))
    acts["act.head"] = y
    y = y.mean(axis=(2, 3))
    acts["act.pool"] = y
    acts["output"] = y @ t["classifier.weight"].T + t["classifier.bias"]
    return acts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fixtures", type=Path, default=Path(__file__).resolve().parents[2] / "tests" / "fixtures")
    args = ap.parse_args()
    root = args.fixtures
    cases = [c for c in json.loads((root / "cases.json").read_text())["cases"] if c["family"] == "mobilenetv2"]
    assert cases, "no mobilenetv2 cases"
    failures = 0
    for c in cases:
        wpath, iopath = root / c["weights"], root / c["io"]
        assert hashlib.sha256(wpath.read_bytes()).hexdigest() == c["weights_sha256"], f"{wpath}: sha256"
        assert hashlib.sha256(iopath.read_bytes()).hexdigest() == c["io_sha256"], f"{iopath}: sha256"
        t, dts, meta = read_safetensors(wpath)
        for k in ("arch", "classes", "bn_eps", "preprocess"):
            assert k in meta, f"{wpath}: metadata {k} missing"
        assert meta == c["weights_metadata"], f"{wpath}: metadata differs from manifest"
        for k, dt in dts.items():
            if k.endswith("num_batches_tracked"):
                assert dt == "I64" and t[k].shape == (), k
            else:
                assert dt == c["weight_dtype"], f"{k}: {dt} != {c['weight_dtype']}"
        if any(k.startswith("features.") for k in t):
            assert c["layout"] == "torchvision" and meta["arch"] == "mobilenet_v2"
            t = {tv_to_timm(k): v for k, v in t.items()}
        else:
            assert c["layout"] == "timm" and meta["arch"].startswith("mobilenetv2_")
        assert t["classifier.weight"].shape[0] == c["num_classes"] == len(meta["classes"].split(","))
        io, iodt, _ = read_safetensors(iopath)
        assert all(v == "F32" for v in iodt.values())
        x = io["input"]
        assert list(x.shape) == c["input_shape"]
        acts = forward(t, x, float(meta["bn_eps"]))
        worst = 0.0
        for k, ref in io.items():
            if k == "input":
                continue
            assert acts[k].shape == ref.shape, (k, acts[k].shape, ref.shape)
            rel = float(np.abs(acts[k] - ref).max() / np.abs(ref).max())
            worst = max(worst, rel)
            if rel > MAX_REL:
                print(f"  FAIL {c['name']} {k}: rel {rel:.3g}")
                failures += 1
        am = acts["output"].argmax(1).tolist()
        assert am == c["argmax"], (am, c["argmax"])
        print(f"{c['name']:<34} {c['weight_dtype']:<5} {str(c['input_shape']):<18} "
              f"{len(io) - 1} tensors, max rel vs numpy f64 {worst:.2g}, argmax {am}")
    print("check_fixtures: all MobileNetV2 fixtures consistent" if not failures else f"{failures} FAILURES")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
