"""MobileNetV2 (timm `mobilenetv2_*` and torchvision `mobilenet_v2` layouts).

Model builders, the timm → torchvision alias table (ARCHITECTURES.md
Appendix A), forward passes that return the fixture activations, and the
seeded "looks trained" weight generator. Used by make_mobilenetv2.py and
verify_cli.py.
"""

from __future__ import annotations

import math
import re

import torch
import torch.nn as nn
import torch.nn.functional as F

import common

# timm name for each width multiplier (all share the topology of mobilenetv2_100;
# only channel counts differ — checked by check_topology()).
TIMM_NAMES = {0.35: "mobilenetv2_035", 0.5: "mobilenetv2_050", 0.75: "mobilenetv2_075",
              1.0: "mobilenetv2_100", 1.4: "mobilenetv2_140"}
STAGE_DEPTHS = [1, 2, 3, 4, 3, 3, 1]  # timm blocks.0 .. blocks.6
ACT_NAMES = ["act.stem"] + [f"act.blocks.{i}" for i in range(7)] + ["act.head", "act.pool"]

# "Looks trained" parameters (tuned; see tune notes in tools/reference/README.md).
DW_MEAN = 0.75             # depthwise kernels: N(c*s, s) with s = sqrt(2/9), i.e. low-pass-ish
                           # like trained dw kernels; zero-mean random 3x3 kernels cancel on smooth
                           # inputs, leave near-constant channels that BN then amplifies, and make
                           # even PyTorch's own f32 forward drift ~4e-5 (rel.) from float64.
BN_ACT_W = (0.8, 2.4)        # weight ~ U(lo, hi) for BNs followed by ReLU6
BN_ACT_B = (0.3, 0.6)        # bias ~ N(mean, std) for BNs followed by ReLU6
BN_LIN_W = (0.5, 1.5)        # BNs without activation (projections)
BN_LIN_B = (0.0, 0.2)
BN_MEAN_SIGMA = 0.2          # running_mean shift, in units of the true std
BN_LOGVAR_SIGMA = 0.25       # running_var *= exp(N(0, .))
LOGIT_STD = 3.0              # spread of logits across inputs
LOGIT_BIAS_STD = 1.0


def timm_name(width: float) -> str:
    try:
        return TIMM_NAMES[float(width)]
    except KeyError:
        raise SystemExit(f"no timm mobilenetv2 name for width {width}; known: {sorted(TIMM_NAMES)}")


def build_timm(width: float, num_classes: int) -> nn.Module:
    import timm

    m = timm.create_model(timm_name(width), pretrained=False, num_classes=num_classes)
    return m.eval()


def build_tv(width: float, num_classes: int) -> nn.Module:
    import torchvision

    m = torchvision.models.mobilenet_v2(weights=None, num_classes=num_classes, width_mult=float(width))
    return m.eval()


# --------------------------------------------------------------------------- alias table
def timm_to_tv(name: str) -> str:
    """Rename one timm mobilenetv2 state_dict key to torchvision (Appendix A rules)."""
    m = re.fullmatch(r"conv_stem\.weight", name)
    if m:
        return "features.0.0.weight"
    m = re.fullmatch(r"bn1\.(\w+)", name)
    if m:
        return f"features.0.1.{m[1]}"
    m = re.fullmatch(r"conv_head\.weight", name)
    if m:
        return "features.18.0.weight"
    m = re.fullmatch(r"bn2\.(\w+)", name)
    if m:
        return f"features.18.1.{m[1]}"
    m = re.fullmatch(r"classifier\.(weight|bias)", name)
    if m:
        return f"classifier.1.{m[1]}"
    m = re.fullmatch(r"blocks\.(\d+)\.(\d+)\.(\w+)\.(\w+)", name)
    if m:
        stage, idx, mod, leaf = int(m[1]), int(m[2]), m[3], m[4]
        feat = 1 + sum(STAGE_DEPTHS[:stage]) + idx
        if stage == 0:  # DepthwiseSeparableConv: dw, bn1, pw, bn2
            sub = {"conv_dw": "conv.0.0", "bn1": "conv.0.1", "conv_pw": "conv.1", "bn2": "conv.2"}[mod]
        else:  # InvertedResidual: pw (expand), bn1, dw, bn2, pwl (project), bn3
            sub = {"conv_pw": "conv.0.0", "bn1": "conv.0.1", "conv_dw": "conv.1.0", "bn2": "conv.1.1",
                   "conv_pwl": "conv.2", "bn3": "conv.3"}[mod]
        return f"features.{feat}.{sub}.{leaf}"
    raise KeyError(name)


def rename_timm_to_tv(sd: dict) -> dict:
    return {timm_to_tv(k): v for k, v in sd.items()}


def check_topology(width: float, num_classes: int) -> None:
    """timm(width) and torchvision(width) state_dicts: same order, names per alias table, same shapes;
    and the same block structure (kinds, strides, skips) as mobilenetv2_100."""
    a = build_timm(width, num_classes).state_dict()
    b = build_tv(width, num_classes).state_dict()
    ka, kb = list(a), list(b)
    assert [timm_to_tv(k) for k in ka] == kb, "alias table does not reproduce torchvision key order"
    for k in ka:
        assert a[k].shape == b[timm_to_tv(k)].shape, (k, a[k].shape, b[timm_to_tv(k)].shape)
        assert a[k].dtype == b[timm_to_tv(k)].dtype, k

    def structure(m):
        out = []
        for st in m.blocks:
            for blk in st:
                dw = blk.conv_dw
                out.append((type(blk).__name__, dw.stride, dw.padding, dw.kernel_size, blk.has_skip))
        return out

    ref = structure(build_timm(1.0, num_classes))
    assert structure(build_timm(width, num_classes)) == ref, f"width {width} topology differs from 1.0"


# --------------------------------------------------------------------------- forward with activations
@torch.no_grad()
def forward_timm(m: nn.Module, x: torch.Tensor) -> dict:
    acts = {}
    y = m.bn1(m.conv_stem(x))
    acts["act.stem"] = y
    for i, stage in enumerate(m.blocks):
        y = stage(y)
        acts[f"act.blocks.{i}"] = y
    y = m.bn2(m.conv_head(y))
    acts["act.head"] = y
    y = m.global_pool(y)
    acts["act.pool"] = y
    acts["output"] = m.classifier(y)
    return acts


# torchvision features.* ranges that correspond to timm stem / blocks.i / head
TV_GROUPS = [("act.stem", 0, 1), ("act.blocks.0", 1, 2), ("act.blocks.1", 2, 4), ("act.blocks.2", 4, 7),
             ("act.blocks.3", 7, 11), ("act.blocks.4", 11, 14), ("act.blocks.5", 14, 17),
             ("act.blocks.6", 17, 18), ("act.head", 18, 19)]


@torch.no_grad()
def forward_tv(m: nn.Module, x: torch.Tensor) -> dict:
    acts = {}
    y = x
    for name, lo, hi in TV_GROUPS:
        for j in range(lo, hi):
            y = m.features[j](y)
        acts[name] = y
    y = torch.flatten(F.adaptive_avg_pool2d(y, (1, 1)), 1)
    acts["act.pool"] = y
    acts["output"] = m.classifier(y)
    return acts


def forward(layout: str, m: nn.Module, x: torch.Tensor) -> dict:
    acts = forward_timm(m, x) if layout == "timm" else forward_tv(m, x)
    full = m(x)
    assert torch.equal(full, acts["output"]), "staged forward differs from model(x)"
    return {k: v.contiguous() for k, v in acts.items()}


def relu_group_timm(name: str) -> str:
    """Map a timm ReLU6 module name to the act.* group it belongs to."""
    if name.startswith("bn1."):
        return "act.stem"
    if name.startswith("bn2."):
        return "act.head"
    m = re.match(r"blocks\.(\d+)\.", name)
    return f"act.blocks.{m[1]}" if m else name


def relu_group_tv(name: str) -> str:
    m = re.match(r"features\.(\d+)\.", name)
    f = int(m[1])
    for grp, lo, hi in TV_GROUPS:
        if lo <= f < hi:
            return grp
    return name


# --------------------------------------------------------------------------- weights
def generate_timm_weights(width: float, num_classes: int, seed: int, calib_sizes=((224, 224),),
                          calib_n: int = 8, verbose: bool = True) -> dict:
    """Seeded MobileNetV2 weights in timm layout (float32 state_dict, not yet rounded).

    1. conv weights: normal(0, s), s = sqrt(2/fan_out) (timm/TF init), own generator;
       depthwise kernels get mean DW_MEAN*s;
    2. BN affine: weight ~ U(BN_ACT_W), bias ~ N(BN_ACT_B) where ReLU6 follows,
       U(BN_LIN_W) / N(BN_LIN_B) for projections;
    3. BN running stats = statistics of seeded calibration batches, one per size
       in `calib_sizes` (so layers are normalised like a trained net), then
       perturbed (BN_MEAN_SIGMA, BN_LOGVAR_SIGMA);
    4. classifier calibrated so logits spread ~LOGIT_STD across inputs.
    """
    common.setup_determinism()
    torch.manual_seed(seed)  # library init uses the global RNG; everything is overwritten below
    m = build_timm(width, num_classes)
    g = common.generator(seed)
    for name, mod in m.named_modules():
        if isinstance(mod, nn.Conv2d):
            common.kaiming_fan_out_(mod.weight, mod.groups, g)
            if mod.groups > 1:
                with torch.no_grad():
                    mod.weight.add_(DW_MEAN * math.sqrt(2.0 / (mod.weight.shape[2] * mod.weight.shape[3])))
        elif isinstance(mod, nn.BatchNorm2d):
            act = getattr(mod, "act", None)
            if isinstance(act, nn.ReLU6):
                common.set_bn_affine_(mod, g, *BN_ACT_W, *BN_ACT_B)
            else:
                common.set_bn_affine_(mod, g, *BN_LIN_W, *BN_LIN_B)
    with torch.no_grad():
        m.classifier.weight.copy_(torch.randn(m.classifier.weight.shape, generator=g) * 0.01)
        m.classifier.bias.zero_()
    xcs = [common.make_images(seed + 7919 + i, calib_n, h, w) for i, (h, w) in enumerate(calib_sizes)]
    common.calibrate_bn_(m, xcs)
    common.perturb_bn_stats_(m, g, BN_MEAN_SIGMA, BN_LOGVAR_SIGMA)
    feats = torch.cat([forward_timm(m, xc)["act.pool"] for xc in xcs])
    info = common.calibrate_linear_head_(m.classifier, feats, g, LOGIT_STD, LOGIT_BIAS_STD)
    if verbose:
        print(f"  head calibration: weight scale {info['scale']:.3g}, max common-mode |W.mean(f)| "
              f"{info['common_mode']:.3g}")
    return {k: v.detach().clone() for k, v in m.state_dict().items()}


def load_model(layout: str, width: float, num_classes: int, exact_timm_sd: dict) -> nn.Module:
    """Model of `layout` holding the given (timm-named, already rounded) weights."""
    if layout == "timm":
        m = build_timm(width, num_classes)
        m.load_state_dict(exact_timm_sd, strict=True)
    else:
        m = build_tv(width, num_classes)
        m.load_state_dict(rename_timm_to_tv(exact_timm_sd), strict=True)
    return m.eval()


def metadata(layout: str, width: float, classes: list[str]) -> dict:
    return {"arch": timm_name(width) if layout == "timm" else "mobilenet_v2",
            "width_mult": repr(float(width)),
            "classes": ",".join(classes),
            "bn_eps": "1e-05",
            "preprocess": "imagenet"}
