#!/usr/bin/env python3
"""Convert a timm model holding a stairnet weight file to a float32 .tflite (litert-torch).

Runs in the LiteRT conversion venv ($STAIRNET_TFLITE_PY, see README.md): litert-torch
pins its own torch, so it cannot share the main peer venv. compare.py calls this as a
subprocess and then times the .tflite with ai-edge-litert (XNNPACK) from the main venv.

Input/output: NHWC input (`litert_torch.to_channel_last_io`), LiteRT's native layout, so
LiteRT is not charged for a layout transpose; float32 throughout (no quantization).

Usage: to_tflite.py --arch A --weights W --input-size S --out model.tflite
Prints one JSON object (versions, conversion time, max rel. error vs PyTorch).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import peer_models  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arch", required=True)
    ap.add_argument("--weights", type=Path, required=True)
    ap.add_argument("--input-size", type=int, required=True)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()

    import numpy as np
    import torch
    import litert_torch
    from importlib.metadata import version

    torch.set_num_threads(1)
    model = peer_models.build(a.arch, a.weights)
    s = a.input_size
    x_nchw = torch.from_numpy(peer_models.bench_input(s, s))
    with torch.no_grad():
        ref = model(x_nchw).numpy()
    nhwc = litert_torch.to_channel_last_io(model, args=[0]).eval()
    x_nhwc = x_nchw.permute(0, 2, 3, 1).contiguous()
    t0 = time.perf_counter()
    edge = litert_torch.convert(nhwc, (x_nhwc,))
    edge.export(str(a.out))
    conv_s = time.perf_counter() - t0
    out = edge(x_nhwc)  # runs the converted model with the bundled LiteRT interpreter
    out = np.asarray(out)
    rel = float(np.abs(out - ref).max() / np.abs(ref).max())
    print(json.dumps({"convert_s": conv_s, "rel_err_vs_torch": rel, "tflite_bytes": a.out.stat().st_size,
                      "versions": {p: version(p) for p in ("litert-torch", "torch", "ai-edge-litert", "timm")}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
