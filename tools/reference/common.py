"""Shared helpers for the stairnet PyTorch reference scripts.

Architecture-independent: determinism, dtype rounding, deterministic safetensors
writing, synthetic ImageNet-normalised inputs, "looks trained" batch-norm
statistics, activation statistics, tensor comparison and the fixture manifest.
Architecture scripts (make_mobilenetv2.py, later MobileViT, MobileNetV1,
MoViNet, LSTM heads) import this module; keep it free of model specifics.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import tempfile
import warnings
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

warnings.filterwarnings("ignore", message=".*CUDA.*")
warnings.filterwarnings("ignore", message=".*cuda.*")

REPO_ROOT = Path(__file__).resolve().parents[2]
FIXTURES = REPO_ROOT / "tests" / "fixtures"
MANIFEST = FIXTURES / "cases.json"

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# Stated tolerance for f32 engine checks against these references
# (applies to `output` and every `act.*` tensor separately).
TOLERANCE = {"metric": "max|ours - ref| / max|ref|", "f32": 1e-4}

STORAGE_DTYPES = {"F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16}


# --------------------------------------------------------------------------- environment
def check_versions(strict: bool) -> list[str]:
    """Compare installed packages with requirements.txt pins (local +cuXXX suffixes ignored).

    strict: raise SystemExit on a mismatch unless STAIRNET_REF_ALLOW_VERSION_MISMATCH=1.
    Returns the list of mismatch descriptions.
    """
    from importlib.metadata import PackageNotFoundError, version

    req = Path(__file__).resolve().parent / "requirements.txt"
    bad = []
    for line in req.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        name, want = line.split("==")
        try:
            have = version(name).split("+", 1)[0]
        except PackageNotFoundError:
            have = "missing"
        if have != want:
            bad.append(f"{name}: installed {have}, pinned {want}")
    if bad:
        msg = "package versions differ from tools/reference/requirements.txt:\n  " + "\n  ".join(bad)
        if strict and os.environ.get("STAIRNET_REF_ALLOW_VERSION_MISMATCH") != "1":
            raise SystemExit(msg + "\n(set STAIRNET_REF_ALLOW_VERSION_MISMATCH=1 to regenerate anyway; "
                             "the fixture bytes will probably change)")
        print("WARNING: " + msg, file=sys.stderr)
    return bad


# --------------------------------------------------------------------------- determinism
_DETERMINISM_DONE = False


def setup_determinism() -> None:
    """CPU only, one thread, deterministic kernels, float32 default dtype."""
    global _DETERMINISM_DONE
    if _DETERMINISM_DONE:
        return
    os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set / parallel work started
        pass
    torch.set_default_dtype(torch.float32)
    torch.backends.mkldnn.enabled = False  # plain ATen CPU kernels; no oneDNN heuristics
    _DETERMINISM_DONE = True


def generator(seed: int) -> torch.Generator:
    return torch.Generator(device="cpu").manual_seed(int(seed))


# --------------------------------------------------------------------------- dtype rounding
def round_state_dict(sd: dict, storage: str) -> tuple[dict, dict]:
    """Round every floating tensor to `storage` dtype.

    Returns (stored, exact): `stored` holds the tensors as they go into the file
    (floats in the storage dtype, integer tensors such as num_batches_tracked
    unchanged), `exact` holds the same values widened back to float32 — load
    `exact` into the model so the reference is computed from exactly the values
    the engine will read.
    """
    dt = STORAGE_DTYPES[storage]
    stored, exact = {}, {}
    for k, v in sd.items():
        v = v.detach().cpu().contiguous()
        if v.is_floating_point():
            s = v.to(torch.float32).to(dt).contiguous()
            stored[k] = s
            exact[k] = s.to(torch.float32)
        else:
            stored[k] = v.clone()
            exact[k] = v.clone()
    return stored, exact


def count_subnormal(stored: dict) -> int:
    """Number of subnormal (nonzero, below the smallest normal) float values."""
    n = 0
    for v in stored.values():
        if v.is_floating_point():
            tiny = torch.finfo(v.dtype).tiny
            a = v.float().abs()
            n += int(((a > 0) & (a < tiny)).sum())
    return n


# --------------------------------------------------------------------------- safetensors IO
def _canonical_header(raw: bytes) -> bytes:
    """Sort the keys of `__metadata__` in a safetensors header, same byte length.

    safetensors (Rust) serialises metadata from a HashMap, so its key order
    changes from process to process; tensor order and offsets are already
    deterministic. We keep everything else exactly as `save_file` wrote it.
    """
    n = int.from_bytes(raw[:8], "little")
    header = raw[8 : 8 + n]
    text = header.decode("utf-8")
    stripped = text.rstrip(" ")
    obj = json.loads(stripped)  # dicts keep the file's key order
    dump = lambda o: json.dumps(o, separators=(",", ":"), ensure_ascii=False)
    if dump(obj) != stripped:
        raise RuntimeError("unexpected safetensors header serialisation; refusing to rewrite")
    if "__metadata__" in obj:
        meta = obj["__metadata__"]
        obj = {"__metadata__": {k: meta[k] for k in sorted(meta)},
               **{k: v for k, v in obj.items() if k != "__metadata__"}}
    new = dump(obj).encode("utf-8")
    new = new + b" " * (n - len(new))
    if len(new) != n:
        raise RuntimeError("canonical header changed length")
    return raw[:8] + new + raw[8 + n :]


def save_safetensors(path: Path, tensors: dict, metadata: dict | None = None) -> None:
    """`safetensors.torch.save_file`, then canonical metadata order, atomically."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = None if metadata is None else {str(k): str(v) for k, v in metadata.items()}
    with tempfile.TemporaryDirectory(dir=path.parent) as td:
        tmp = Path(td) / "t.safetensors"
        save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp), metadata=meta)
        data = _canonical_header(tmp.read_bytes())
        tmp2 = Path(td) / "t2.safetensors"
        tmp2.write_bytes(data)
        os.replace(tmp2, path)


def load_safetensors(path: Path) -> tuple[dict, dict]:
    from safetensors import safe_open

    out = {}
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
        for k in f.keys():
            out[k] = f.get_tensor(k)
    return out, meta


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# --------------------------------------------------------------------------- inputs
def make_images(seed: int, n: int, h: int, w: int) -> torch.Tensor:
    """Seeded synthetic RGB images, ImageNet-normalised, f32 NCHW.

    Each image: a smooth colour field (coarse random grid, bilinear upsampled)
    plus a few oriented stripe patterns with sharp-ish edges (stairs-like),
    plus per-pixel noise; clamped to [0, 1], quantised to 8 bit like a decoded
    image, then (x/255 - mean) / std.
    """
    g = generator(seed)
    imgs = []
    for _ in range(n):
        gh, gw = max(2, h // 24 + 2), max(2, w // 24 + 2)
        coarse = torch.rand(1, 3, gh, gw, generator=g)
        img = F.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=False)[0]
        yy = torch.arange(h, dtype=torch.float32).view(h, 1) / max(h, 1)
        xx = torch.arange(w, dtype=torch.float32).view(1, w) / max(w, 1)
        for _s in range(3):
            theta = float(torch.rand((), generator=g)) * math.pi
            freq = 2.0 + 10.0 * float(torch.rand((), generator=g))
            phase = float(torch.rand((), generator=g)) * 2 * math.pi
            amp = 0.25 * float(torch.rand((), generator=g))
            colour = torch.rand(3, 1, 1, generator=g) - 0.5
            wave = torch.sin(2 * math.pi * freq * (math.cos(theta) * xx + math.sin(theta) * yy) + phase)
            wave = torch.tanh(3.0 * wave)  # steep edges
            img = img + amp * colour * wave.unsqueeze(0) * 2
        img = img + 0.06 * (torch.rand(3, h, w, generator=g) - 0.5)
        img = img.clamp(0.0, 1.0)
        imgs.append(img)
    x = torch.stack(imgs)
    x = torch.round(x * 255.0) / 255.0
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return ((x - mean) / std).to(torch.float32).contiguous()


def make_images_zero_one(seed: int, n: int, h: int, w: int) -> torch.Tensor:
    """The same images as `make_images(seed, n, h, w)`, scaled x/255 only ("zero_one").

    f32 NCHW in [0, 1], every value q/255 for an integer q in 0..255 (MobileViT's
    and MoViNet's preprocessing: no mean/std). The 8-bit codes are recovered from
    `make_images` by undoing the normalisation in float64 and rounding (checked
    to be within 1e-3 of an integer), so the pixels are exactly those of the
    ImageNet-normalised variant and `make_images` itself is unchanged.
    """
    x = make_images(seed, n, h, w).double()
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float64).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float64).view(1, 3, 1, 1)
    q = (x * std + mean) * 255.0
    codes = torch.round(q)
    if float((q - codes).abs().max()) > 1e-3 or float(codes.min()) < 0 or float(codes.max()) > 255:
        raise RuntimeError("make_images_zero_one: could not recover the 8-bit codes")
    return (codes.to(torch.float32) / 255.0).contiguous()


# --------------------------------------------------------------------------- init / BN
def kaiming_fan_out_(w: torch.Tensor, groups: int, g: torch.Generator, gain: float = 1.0) -> None:
    """normal(0, gain*sqrt(2/fan_out)), fan_out = out/groups * prod(kernel) (TF/timm init)."""
    out = w.shape[0]
    k = 1
    for d in w.shape[2:]:
        k *= d
    fan_out = max(1, out // groups * k)
    with torch.no_grad():
        w.copy_(torch.randn(w.shape, generator=g) * (gain * math.sqrt(2.0 / fan_out)))


def set_bn_affine_(bn: nn.BatchNorm2d, g: torch.Generator, w_lo: float, w_hi: float,
                   b_mean: float, b_std: float) -> None:
    c = bn.num_features
    with torch.no_grad():
        bn.weight.copy_(w_lo + (w_hi - w_lo) * torch.rand(c, generator=g))
        bn.bias.copy_(b_mean + b_std * torch.randn(c, generator=g))


@torch.no_grad()
def calibrate_bn_(model: nn.Module, batches: list) -> None:
    """Set every BatchNorm's running stats to the batch statistics of `batches`.

    Train-mode forwards with momentum=None (cumulative average over the
    batches): each BN normalises with the true statistics of its input, so
    downstream layers see the distribution they would see in a trained
    network, and the running stats record exactly those statistics.
    """
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None
    model.train()
    for x in batches:
        model(x)
    model.eval()
    for m, mom in zip(bns, saved):
        m.momentum = mom


@torch.no_grad()
def perturb_bn_stats_(model: nn.Module, g: torch.Generator, mean_sigma: float, logvar_sigma: float) -> None:
    """Train/test shift: mean += N(0, mean_sigma)*std, var *= exp(N(0, logvar_sigma))."""
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            c = m.num_features
            sd = m.running_var.clamp_min(0).sqrt()
            m.running_mean.add_(mean_sigma * torch.randn(c, generator=g) * sd)
            m.running_var.mul_(torch.exp(logvar_sigma * torch.randn(c, generator=g)))


@torch.no_grad()
def calibrate_linear_head_(lin: nn.Linear, feats: torch.Tensor, g: torch.Generator,
                           logit_std: float, bias_std: float) -> dict:
    """Random classifier whose logits vary O(logit_std) across inputs.

    W ~ N(0,1) scaled so the logits of the calibration features have std
    `logit_std` around their mean; bias = -W·mean(feats) + N(0, bias_std), i.e.
    the head responds to differences between images (as a trained head does)
    rather than to the large common-mode component of post-ReLU6 features.
    """
    nc, d = lin.weight.shape
    w = torch.randn(nc, d, generator=g)
    mu = feats.mean(0)
    z = (feats - mu) @ w.t()
    s = float(z.std()) if feats.shape[0] > 1 else 1.0
    w = w * (logit_std / max(s, 1e-12))
    b = -(w @ mu) + bias_std * torch.randn(nc, generator=g)
    lin.weight.copy_(w)
    lin.bias.copy_(b)
    return {"common_mode": float((w @ mu).abs().max()), "scale": logit_std / max(s, 1e-12)}


# --------------------------------------------------------------------------- statistics
class Relu6Probe:
    """Forward hooks on every ReLU6; counts zeros and saturated values per group."""

    def __init__(self, model: nn.Module, group_of):
        self.counts: dict[str, list[int]] = {}
        self.handles = []
        for name, m in model.named_modules():
            if isinstance(m, nn.ReLU6):
                grp = group_of(name)
                self.handles.append(m.register_forward_hook(self._hook(grp)))

    def _hook(self, grp):
        def fn(_m, _inp, out):
            c = self.counts.setdefault(grp, [0, 0, 0])
            c[0] += int((out == 0).sum())
            c[1] += int((out == 6).sum())
            c[2] += out.numel()
        return fn

    def fractions(self) -> dict[str, tuple[float, float]]:
        return {k: (v[0] / v[2], v[1] / v[2]) for k, v in self.counts.items()}

    def close(self):
        for h in self.handles:
            h.remove()


def tensor_stats(t: torch.Tensor) -> dict:
    t = t.detach().float()
    return {"shape": list(t.shape), "mean": float(t.mean()), "std": float(t.std()) if t.numel() > 1 else 0.0,
            "min": float(t.min()), "max": float(t.max()), "max_abs": float(t.abs().max())}


def rel_diff(a: torch.Tensor, ref: torch.Tensor) -> tuple[float, float]:
    """(max|a - ref|, max|a - ref| / max|ref|)."""
    d = float((a.double() - ref.double()).abs().max())
    m = float(ref.double().abs().max())
    return d, (d / m if m > 0 else d)


def print_stats_table(title: str, acts: dict, relu: dict | None = None) -> None:
    print(f"  {title}")
    print(f"    {'tensor':<14}{'shape':<22}{'mean':>9}{'std':>9}{'min':>9}{'max':>9}{'relu0%':>8}{'relu6%':>8}")
    for k, v in acts.items():
        s = tensor_stats(v)
        z = sat = ""
        if relu and k in relu:
            z, sat = f"{100 * relu[k][0]:.1f}", f"{100 * relu[k][1]:.2f}"
        print(f"    {k:<14}{str(s['shape']):<22}{s['mean']:>9.3f}{s['std']:>9.3f}{s['min']:>9.3f}{s['max']:>9.3f}{z:>8}{sat:>8}")


# --------------------------------------------------------------------------- manifest
def update_manifest(family: str, cases: list[dict], manifest: Path = MANIFEST) -> None:
    """Replace this family's entries in <fixtures>/cases.json, keep the others."""
    manifest = Path(manifest)
    data = {"format": 1, "tolerance": TOLERANCE, "cases": []}
    if manifest.exists():
        data = json.loads(manifest.read_text())
    others = [c for c in data.get("cases", []) if c.get("family") != family]
    data["format"] = 1
    data["tolerance"] = TOLERANCE
    data["cases"] = sorted(others + cases, key=lambda c: (c["family"], c["name"]))
    text = json.dumps(data, indent=2, sort_keys=True) + "\n"
    manifest.parent.mkdir(parents=True, exist_ok=True)
    tmp = manifest.with_suffix(".json.tmp")
    tmp.write_text(text)
    os.replace(tmp, manifest)


def dir_size(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())
