"""Build a timm model holding the weights of a stairnet safetensors file.

Shared by compare.py (ONNX export, PyTorch reference) and to_tflite.py (LiteRT
conversion, run from a second venv), so both peers get exactly the same
weights as `stairnet bench --weights`. Imports torch/timm lazily: the timing
workers in compare.py import this module's siblings only, never torch.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

# Architectures that timm does not register under the name stairnet uses.
# name -> (timm generator function path, positional args)
# (As tools/reference/make_mobilenetv1.py builds them: variant name = arch, pretrained=False.)
EXTRA_ARCHS = {
    # MobileNetV1 with channel multiplier 0.25 (the StairNet "MobileNetV1 0.25" at 96x96).
    "mobilenetv1_025": ("timm.models.efficientnet._gen_mobilenet_v1", ("mobilenetv1_025", 0.25)),
    "mobilenetv1_050": ("timm.models.efficientnet._gen_mobilenet_v1", ("mobilenetv1_050", 0.50)),
    "mobilenetv1_075": ("timm.models.efficientnet._gen_mobilenet_v1", ("mobilenetv1_075", 0.75)),
}

# Square input size used when --input-size is not given.
DEFAULT_INPUT = {"mobilenetv1_025": 96, "mobilevit_xxs": 256, "mobilevit_xs": 256, "mobilevit_s": 256}


def default_input_size(arch: str) -> int:
    return DEFAULT_INPUT.get(arch, 224)


def read_metadata(path: Path) -> dict:
    """The `__metadata__` of a safetensors file (empty dict if none), without loading tensors."""
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
    return header.get("__metadata__") or {}


def create(arch: str, num_classes: int | None = None):
    """A timm model in eval mode, random init (torch's global RNG)."""
    import importlib

    import timm

    kw = {} if num_classes is None else {"num_classes": int(num_classes)}
    if arch in EXTRA_ARCHS:
        fn_path, args = EXTRA_ARCHS[arch]
        mod, fn = fn_path.rsplit(".", 1)
        import logging

        log = logging.getLogger("timm")  # "No pretrained configuration specified" for unregistered names
        level = log.level
        log.setLevel(logging.ERROR)
        try:
            m = getattr(importlib.import_module(mod), fn)(*args, pretrained=False, **kw)
        finally:
            log.setLevel(level)
    else:
        m = timm.create_model(arch, pretrained=False, **kw)
    return m.eval()


def classifier_key(model) -> str:
    """State-dict prefix of the classifier layer (e.g. `classifier`, `head.fc`)."""
    key = (getattr(model, "default_cfg", None) or {}).get("classifier")
    if key:
        return key
    head = model.get_classifier()  # unregistered variants have no pretrained cfg: find the module
    return next(name for name, mod in model.named_modules() if mod is head)


def load_weights(path: Path):
    """float32 state dict from a safetensors file (F16/BF16 widened exactly)."""
    from safetensors.torch import load_file

    sd = load_file(str(path))
    import torch

    return {k: (v.to(torch.float32) if v.is_floating_point() else v) for k, v in sd.items()}


def build(arch: str, weights: Path):
    """timm `arch` with the weights of `weights` (strict load; classes from the classifier shape)."""
    sd = load_weights(weights)
    probe = create(arch)
    key = classifier_key(probe) + ".weight"
    if key not in sd:
        raise SystemExit(f"{weights}: no `{key}` tensor; is this a timm {arch} state_dict?")
    m = create(arch, num_classes=sd[key].shape[0])
    missing, unexpected = m.load_state_dict(sd, strict=False)
    if missing or unexpected:
        raise SystemExit(f"{weights}: does not match timm {arch}: missing {missing[:5]}..., "
                         f"unexpected {unexpected[:5]}...")
    return m.eval()


def random_weights_file(arch: str, out: Path, num_classes: int = 4, seed: int = 0) -> Path:
    """Write a seeded timm-init state dict of `arch` (F32) for archs without a weight file."""
    import torch
    from safetensors.torch import save_file

    torch.manual_seed(seed)
    m = create(arch, num_classes=num_classes)
    sd = {k: v.detach().contiguous() for k, v in m.state_dict().items()}
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(sd, str(out), metadata={"arch": arch, "classes": ",".join(f"c{i}" for i in range(num_classes)),
                                      "bn_eps": "1e-05", "preprocess": "imagenet"})
    return out


def bench_input(h: int, w: int):
    """The same deterministic NCHW input `stairnet bench` feeds (x[i] = ((i*7919) % 255)/127.5 - 1)."""
    import numpy as np

    i = np.arange(3 * h * w, dtype=np.int64)
    return (((i * 7919) % 255).astype(np.float32) / np.float32(127.5) - np.float32(1.0)).reshape(1, 3, h, w)
