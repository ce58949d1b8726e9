#!/usr/bin/env python3
"""Generate the MobileViT (v1) reference fixtures in tests/fixtures/ (family `mobilevit`).

Models: timm `mobilevit_xxs` / `mobilevit_xs` / `mobilevit_s` (ByobNet; ARCHITECTURES.md §4,
Appendices C-E). Preprocessing `zero_one` (x/255, no mean/std): inputs in [0, 1].

Each case directory holds `io.safetensors` (`input` f32 NCHW, `output` f32 logits, selected
`act.*` f32 activations) and, when it is the home of a stored weight set,
`weights.safetensors` (the timm state_dict, floats in F16, `num_batches_tracked` kept).
The references are the float64 forward of exactly the stored weight values, rounded to f32.

Two weight generators:
  * "calibrated" (torch RNG; xxs and xs, stored as files): "looks trained" weights —
    calibrated + perturbed BN statistics, peaked attention, calibrated classifier;
  * "splitmix64" (mobilevit_s; NOT stored, 9.9 MB even in F16): a documented per-tensor
    SplitMix64 rule that the Rust tests reproduce bit for bit
    (tests/common_splitmix.rs); the exact rule, every tensor's checksum and a few values
    are written to tests/fixtures/mvit_s_64_gen/generator.txt and to cases.json.

Usage: make_mobilevit.py [--out DIR]   (normally run through tools/reference/regen.sh)
Also importable: verify_cli_mobilevit.py uses the builders, generators and forward.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

import common  # noqa: E402

FAMILY = "mobilevit"
BUDGET_BYTES = 11 * 1024 * 1024  # MobileViT share of the 25 MiB fixture budget

CLASSES4 = ["LG", "LG-IS", "IS", "IS-LG"]

# --------------------------------------------------------------------------- architecture spec
# ARCHITECTURES.md §4.1 (and timm mobilevit.py model_cfgs). IR stages: (out channels, blocks,
# first stride); MobileViT stages: (c, transformer dim d, depth L), each preceded by one IR
# block of stride 2. mid = in * br. 4 heads, patch 2x2, MLP ratio 2, SiLU, eps 1e-5.
SPEC = {
    "mobilevit_xxs": dict(stem=16, br=2, ir=[(16, 1, 1), (24, 3, 2)],
                          mvit=[(48, 64, 2), (64, 80, 4), (80, 96, 3)], final=320,
                          params4=952_308),
    "mobilevit_xs": dict(stem=16, br=4, ir=[(32, 1, 1), (48, 3, 2)],
                         mvit=[(64, 96, 2), (80, 120, 4), (96, 144, 3)], final=384,
                         params4=1_934_388),
    "mobilevit_s": dict(stem=16, br=4, ir=[(32, 1, 1), (64, 3, 2)],
                        mvit=[(96, 144, 2), (128, 192, 4), (160, 240, 3)], final=640,
                        params4=4_940_196),
}
NUM_HEADS = 4
BN_EPS = 1e-5
LN_EPS = 1e-5


def spec_state_dict(arch: str, num_classes: int, with_nbt: bool = True) -> list[tuple[str, list[int]]]:
    """The timm state_dict (names, shapes, order) derived from SPEC alone; checked against timm.

    tests/common_splitmix.rs builds the same list in Rust (without num_batches_tracked).
    """
    s = SPEC[arch]
    out: list[tuple[str, list[int]]] = []

    def cna(prefix: str, cout: int, cin: int, k: int):
        out.append((f"{prefix}.conv.weight", [cout, cin, k, k]))
        for leaf in ("weight", "bias", "running_mean", "running_var"):
            out.append((f"{prefix}.bn.{leaf}", [cout]))
        if with_nbt:
            out.append((f"{prefix}.bn.num_batches_tracked", []))

    def ir(prefix: str, cin: int, cout: int):
        mid = cin * s["br"]
        cna(f"{prefix}.conv1_1x1", mid, cin, 1)
        out.append((f"{prefix}.conv2_kxk.conv.weight", [mid, 1, 3, 3]))
        for leaf in ("weight", "bias", "running_mean", "running_var"):
            out.append((f"{prefix}.conv2_kxk.bn.{leaf}", [mid]))
        if with_nbt:
            out.append((f"{prefix}.conv2_kxk.bn.num_batches_tracked", []))
        cna(f"{prefix}.conv3_1x1", cout, mid, 1)

    cna("stem", s["stem"], 3, 3)
    c = s["stem"]
    for si, (cout, n, _stride) in enumerate(s["ir"]):
        for b in range(n):
            ir(f"stages.{si}.{b}", c, cout)
            c = cout
    for j, (cm, d, depth) in enumerate(s["mvit"]):
        si = 2 + j
        ir(f"stages.{si}.0", c, cm)
        c = cm
        p = f"stages.{si}.1"
        cna(f"{p}.conv_kxk", c, c, 3)
        out.append((f"{p}.conv_1x1.weight", [d, c, 1, 1]))
        for l in range(depth):
            t = f"{p}.transformer.{l}"
            out += [(f"{t}.norm1.weight", [d]), (f"{t}.norm1.bias", [d]),
                    (f"{t}.attn.qkv.weight", [3 * d, d]), (f"{t}.attn.qkv.bias", [3 * d]),
                    (f"{t}.attn.proj.weight", [d, d]), (f"{t}.attn.proj.bias", [d]),
                    (f"{t}.norm2.weight", [d]), (f"{t}.norm2.bias", [d]),
                    (f"{t}.mlp.fc1.weight", [2 * d, d]), (f"{t}.mlp.fc1.bias", [2 * d]),
                    (f"{t}.mlp.fc2.weight", [d, 2 * d]), (f"{t}.mlp.fc2.bias", [d])]
        out += [(f"{p}.norm.weight", [d]), (f"{p}.norm.bias", [d])]
        cna(f"{p}.conv_proj", c, d, 1)
        cna(f"{p}.conv_fusion", c, 2 * c, 3)
    cna("final_conv", s["final"], c, 1)
    out += [("head.fc.weight", [num_classes, s["final"]]), ("head.fc.bias", [num_classes])]
    return out


def build(arch: str, num_classes: int) -> nn.Module:
    import timm

    return timm.create_model(arch, pretrained=False, num_classes=num_classes).eval()


def check_topology(arch: str, num_classes: int) -> dict:
    """timm's model == SPEC: state_dict names/shapes/order, strides, skips, activations, eps,
    attention scale; returns facts for the manifest."""
    m = build(arch, num_classes)
    sd = m.state_dict()
    got = [(k, list(v.shape)) for k, v in sd.items()]
    assert got == spec_state_dict(arch, num_classes), f"{arch}: state_dict differs from SPEC"
    params = sum(p.numel() for p in m.parameters())
    assert params == SPEC[arch]["params4"] or num_classes != 4, (arch, params)
    # activations: every BatchNormAct2d has SiLU except the IR projections (conv3_1x1)
    for name, mod in m.named_modules():
        if isinstance(mod, nn.BatchNorm2d):
            act = type(getattr(mod, "act", nn.Identity())).__name__
            want = "Identity" if name.endswith("conv3_1x1.bn") else "SiLU"
            assert act == want, (name, act)
            assert mod.eps == BN_EPS, name
        if isinstance(mod, nn.LayerNorm):
            assert mod.eps == LN_EPS and mod.elementwise_affine, name
        if isinstance(mod, nn.Conv2d):
            assert mod.bias is None and mod.padding == (mod.kernel_size[0] // 2,) * 2, name
    skips = []
    for si, st in enumerate(m.stages):
        for bi, blk in enumerate(st):
            if hasattr(blk, "shortcut"):
                assert type(blk.act).__name__ == "Identity"  # no activation after the add
                if blk.shortcut is not None:
                    skips.append(f"stages.{si}.{bi}")
            else:
                assert blk.patch_size == (2, 2)
                for t in blk.transformer:
                    a = t.attn
                    assert a.num_heads == NUM_HEADS and abs(a.scale - a.head_dim ** -0.5) < 1e-15
                    assert type(t.mlp.act).__name__ == "SiLU"
                    assert type(t.ls1).__name__ == "Identity" and type(t.ls2).__name__ == "Identity"
                    assert type(a.q_norm).__name__ == "Identity" and type(a.norm).__name__ == "Identity"
    return {"params": params, "residual_blocks": skips}


# --------------------------------------------------------------------------- forward with activations
STAGE_ACTS = ["act.stem"] + [f"act.stages.{i}" for i in range(5)] + ["act.final_conv", "act.pool"]


@torch.no_grad()
def forward(m: nn.Module, x: torch.Tensor) -> dict:
    """All act.* tensors and `output`, in network order.

    act.stem / act.stages.i / act.final_conv: module outputs (NCHW); act.pool: [N, C];
    inside stage s's MobileViT block (forward hooks): conv_1x1 [N, d, H, W] (before any
    resize and the unfold), transformer.l and norm: tokens [N*4, tokens, d] (timm layout,
    sequence index = n*4 + (i*2 + j)), conv_proj [N, c, H, W] (after fold and resize back).
    """
    inner: dict[str, torch.Tensor] = {}
    hooks = []
    for si in (2, 3, 4):
        blk = m.stages[si][1]
        mods = [("conv_1x1", blk.conv_1x1)] + [(f"transformer.{l}", t) for l, t in enumerate(blk.transformer)]
        mods += [("norm", blk.norm), ("conv_proj", blk.conv_proj)]
        for name, mod in mods:
            key = f"act.stages.{si}.1.{name}"
            hooks.append(mod.register_forward_hook(lambda _m, _i, o, key=key: inner.__setitem__(key, o.clone())))
    try:
        acts = {}
        y = m.stem(x)
        acts["act.stem"] = y.clone()
        for i, st in enumerate(m.stages):
            y = st(y)
            acts[f"act.stages.{i}"] = y.clone()
            if i >= 2:
                p = f"act.stages.{i}.1."
                acts.update({k: v for k, v in inner.items() if k.startswith(p)})
        y = m.final_conv(y)
        acts["act.final_conv"] = y.clone()
        pooled = m.head.global_pool(y)
        acts["act.pool"] = pooled.clone()
        acts["output"] = m.head.fc(m.head.drop(pooled))
    finally:
        for h in hooks:
            h.remove()
    full = m(x)
    assert torch.equal(full, acts["output"]), "staged forward differs from model(x)"
    return {k: v.contiguous() for k, v in acts.items()}


class SiluProbe:
    """Forward hooks on every SiLU (conv BN-acts and transformer MLPs): fraction of negative
    outputs (pre-activation < 0) per act group, like the ReLU6 probe of MobileNetV2."""

    def __init__(self, model: nn.Module):
        self.counts: dict[str, list[int]] = {}
        self.handles = []
        for name, mod in model.named_modules():
            if isinstance(mod, nn.SiLU):
                self.handles.append(mod.register_forward_hook(self._hook(self.group(name))))

    @staticmethod
    def group(name: str) -> str:
        if name.startswith("stem"):
            return "act.stem"
        if name.startswith("final_conv"):
            return "act.final_conv"
        m = re.match(r"stages\.(\d+)\.", name)
        return f"act.stages.{m[1]}" if m else name

    def _hook(self, grp):
        def fn(_m, _inp, out):
            c = self.counts.setdefault(grp, [0, 0])
            c[0] += int((out < 0).sum())
            c[1] += out.numel()
        return fn

    def fractions(self) -> dict[str, float]:
        return {k: v[0] / v[1] for k, v in self.counts.items()}

    def close(self):
        for h in self.handles:
            h.remove()


@torch.no_grad()
def attention_stats(m: nn.Module, x: torch.Tensor) -> dict:
    """Per MobileViT block, first transformer layer: mean over (sequence, head, query) of the
    largest attention probability, and of the entropy relative to uniform (1 = uniform)."""
    res, hooks = {}, []
    for si in (2, 3, 4):
        attn = m.stages[si][1].transformer[0].attn

        def fn(mod, inp, _out, si=si):
            t = inp[0]
            b, n, d = t.shape
            qkv = mod.qkv(t).reshape(b, n, 3, mod.num_heads, mod.head_dim).permute(2, 0, 3, 1, 4)
            q, k = qkv[0], qkv[1]
            p = ((q * mod.scale) @ k.transpose(-2, -1)).softmax(-1)
            ent = -(p * p.clamp_min(1e-30).log()).sum(-1) / math.log(n) if n > 1 else torch.zeros(())
            res[f"stages.{si}"] = {"tokens": n, "mean_max_prob": round(float(p.max(-1).values.mean()), 4),
                                   "mean_rel_entropy": round(float(ent.mean()), 4)}
        hooks.append(attn.register_forward_hook(fn))
    try:
        m(x)
    finally:
        for h in hooks:
            h.remove()
    return res


@torch.no_grad()
def count_macs(m: nn.Module, n: int, h: int, w: int) -> dict:
    """MACs per image: every Conv2d/Linear multiply-accumulate, and the two attention matmuls
    (q k^T and attn v: 2 * tokens^2 * d per sequence, 4 sequences per image per layer)."""
    conv_lin, attn = [0], [0]
    hooks = []
    for mod in m.modules():
        if isinstance(mod, nn.Conv2d):
            k = mod.in_channels // mod.groups * mod.kernel_size[0] * mod.kernel_size[1]
            hooks.append(mod.register_forward_hook(lambda md, i, o, k=k: conv_lin.__setitem__(0, conv_lin[0] + o.numel() * k)))
        elif isinstance(mod, nn.Linear):
            hooks.append(mod.register_forward_hook(
                lambda md, i, o: conv_lin.__setitem__(0, conv_lin[0] + o.numel() * md.in_features)))
        elif type(mod).__name__ == "Attention":
            def fa(md, i, o):
                b, t, d = i[0].shape
                attn[0] += 2 * b * t * t * d
            hooks.append(mod.register_forward_hook(fa))
    try:
        m(torch.zeros(n, 3, h, w))
    finally:
        for hk in hooks:
            hk.remove()
    return {"conv_linear": conv_lin[0] // n, "attention": attn[0] // n, "total": (conv_lin[0] + attn[0]) // n}


# --------------------------------------------------------------------------- "looks trained" weights
DW_MEAN = 0.75             # depthwise kernels N(DW_MEAN*s, s), s = sqrt(2/9): low-pass, as trained
BN_ACT_W = (0.8, 2.0)      # BN weight ~ U(lo, hi) where SiLU follows
BN_ACT_B = (0.0, 0.5)      # BN bias ~ N(mean, std) where SiLU follows
BN_LIN_W = (0.5, 1.5)      # IR projections (conv3_1x1.bn, no activation)
BN_LIN_B = (0.0, 0.2)
BN_MEAN_SIGMA = 0.2        # running_mean += N(0, .) * std
BN_LOGVAR_SIGMA = 0.25     # running_var *= exp(N(0, .))
LN_W = (0.7, 1.3)          # LayerNorm weight ~ U, bias ~ N(0, LN_B_STD)
LN_B_STD = 0.1
LIN_GAIN = {"attn.qkv": 1.5,   # q.k logits std ~ gain^2 = 2.3: peaked attention
            "attn.proj": 1.0, "mlp.fc1": 1.0, "mlp.fc2": 1.5}
LIN_B_STD = 0.1            # transformer Linear biases ~ N(0, .)
CONV1X1_GAIN = 1.0         # conv_1x1 (c -> d, no BN): N(0, gain^2 / c)
LOGIT_STD = 3.0
LOGIT_BIAS_STD = 1.0


class _StopForward(Exception):
    pass


@torch.no_grad()
def calibrate_bn_sequential_(model: nn.Module, batches: list, g: torch.Generator, mean_sigma: float,
                             logvar_sigma: float) -> None:
    """BN running stats = the statistics of each BN's input in the *final eval-mode* network.

    BNs are visited in forward order; for each one, the network up to it runs in eval mode
    with the already-final upstream statistics, this BN alone in train mode (momentum=None,
    cumulative over `batches`; the forward stops right after it), then its statistics get the
    train/test shift: running_mean += N(0, mean_sigma) * std, running_var *= exp(N(0,
    logvar_sigma)). Unlike a single train-mode pass followed by a global perturbation
    (common.calibrate_bn_ + perturb_bn_stats_), the shifts do not compound through the depth:
    every BN sees the distribution it normalises, as in a trained network.
    """
    bns = [mod for mod in model.modules() if isinstance(mod, nn.modules.batchnorm._BatchNorm)]
    model.eval()

    def stop(_m, _i, _o):
        raise _StopForward

    for bn in bns:
        saved = bn.momentum
        bn.reset_running_stats()
        bn.momentum = None
        bn.train()
        h = bn.register_forward_hook(stop)
        try:
            for x in batches:
                try:
                    model(x)
                except _StopForward:
                    pass
                else:
                    raise RuntimeError("BN hook did not fire")
        finally:
            h.remove()
        bn.eval()
        bn.momentum = saved
        c = bn.num_features
        sd = bn.running_var.clamp_min(0).sqrt()
        bn.running_mean.add_(mean_sigma * torch.randn(c, generator=g) * sd)
        bn.running_var.mul_(torch.exp(logvar_sigma * torch.randn(c, generator=g)))


def generate_calibrated_weights(arch: str, num_classes: int, seed: int, calib_sizes, calib_n: int = 8,
                                verbose: bool = True) -> dict:
    """Seeded "looks trained" MobileViT weights (timm names, float32, not yet rounded).

    1. convs normal(0, sqrt(2/fan_out)) (timm init); depthwise mean DW_MEAN*s; conv_1x1 (no BN)
       normal(0, CONV1X1_GAIN/sqrt(c));
    2. BN affine U(BN_ACT_W) / N(BN_ACT_B) before SiLU, U(BN_LIN_W) / N(BN_LIN_B) for projections;
    3. LayerNorm weight U(LN_W), bias N(0, LN_B_STD); transformer Linear normal(0, gain/sqrt(fan_in)),
       bias N(0, LIN_B_STD);
    4. BN running stats = statistics of seeded calibration images (one batch per size in
       `calib_sizes`) as seen by each BN in the final eval-mode network, each then perturbed
       (calibrate_bn_sequential_); 5. classifier calibrated (logit spread LOGIT_STD).
    """
    common.setup_determinism()
    torch.manual_seed(seed)  # timm init uses the global RNG; everything is overwritten below
    m = build(arch, num_classes)
    g = common.generator(seed)
    with torch.no_grad():
        for name, mod in m.named_modules():
            if isinstance(mod, nn.Conv2d):
                if name.endswith(".conv_1x1"):
                    mod.weight.copy_(torch.randn(mod.weight.shape, generator=g)
                                     * (CONV1X1_GAIN / math.sqrt(mod.in_channels)))
                else:
                    common.kaiming_fan_out_(mod.weight, mod.groups, g)
                    if mod.groups > 1:
                        mod.weight.add_(DW_MEAN * math.sqrt(2.0 / (mod.weight.shape[2] * mod.weight.shape[3])))
            elif isinstance(mod, nn.BatchNorm2d):
                if isinstance(getattr(mod, "act", None), nn.SiLU):
                    common.set_bn_affine_(mod, g, *BN_ACT_W, *BN_ACT_B)
                else:
                    common.set_bn_affine_(mod, g, *BN_LIN_W, *BN_LIN_B)
            elif isinstance(mod, nn.LayerNorm):
                d = mod.normalized_shape[0]
                mod.weight.copy_(LN_W[0] + (LN_W[1] - LN_W[0]) * torch.rand(d, generator=g))
                mod.bias.copy_(LN_B_STD * torch.randn(d, generator=g))
            elif isinstance(mod, nn.Linear) and name != "head.fc":
                role = ".".join(name.split(".")[-2:])
                gain = LIN_GAIN[role]
                mod.weight.copy_(torch.randn(mod.weight.shape, generator=g) * (gain / math.sqrt(mod.in_features)))
                mod.bias.copy_(LIN_B_STD * torch.randn(mod.out_features, generator=g))
        m.head.fc.weight.copy_(torch.randn(m.head.fc.weight.shape, generator=g) * 0.01)
        m.head.fc.bias.zero_()
    xcs = [common.make_images_zero_one(seed + 7919 + i, calib_n, h, w) for i, (h, w) in enumerate(calib_sizes)]
    calibrate_bn_sequential_(m, xcs, g, BN_MEAN_SIGMA, BN_LOGVAR_SIGMA)
    with torch.no_grad():
        feats = torch.cat([m.head.global_pool(m.forward_features(xc)) for xc in xcs])
    info = common.calibrate_linear_head_(m.head.fc, feats, g, LOGIT_STD, LOGIT_BIAS_STD)
    if verbose:
        print(f"  head calibration: weight scale {info['scale']:.3g}, max common-mode |W.mean(f)| "
              f"{info['common_mode']:.3g}")
    return {k: v.detach().clone() for k, v in m.state_dict().items()}


# --------------------------------------------------------------------------- SplitMix64 weights
SPLITMIX_GOLDEN = 0x9E3779B97F4A7C15
SPLITMIX_M1 = 0xBF58476D1CE4E5B9
SPLITMIX_M2 = 0x94D049BB133111EB
# Weight gain per module role (module path suffix), for conv/linear weights only.
# Tuned so that, with the fixed (uncalibrated) BN statistics of the rule, activations stay
# O(1) through all 5 stages at 64x64 and 256x256 (stage-output std 0.8-2.6).
SPLITMIX_GAINS = [
    ("stem.conv", 2.0), ("conv1_1x1.conv", 1.2), ("conv2_kxk.conv", 1.5), ("conv3_1x1.conv", 1.0),
    ("conv_kxk.conv", 1.5), ("conv_1x1", 0.5), ("attn.qkv", 1.5), ("attn.proj", 1.0),
    ("mlp.fc1", 1.0), ("mlp.fc2", 1.6), ("conv_proj.conv", 1.0), ("conv_fusion.conv", 1.4),
    ("final_conv.conv", 1.6), ("head.fc", 2.0),
]
SPLITMIX_RULE = """\
SplitMix64 weight generator (bit-exact twin: tests/common_splitmix.rs)

Tensors: the timm mobilevit_s(num_classes=C) state_dict in its order, WITHOUT the
num_batches_tracked entries (i = 0, 1, 2, ... counts only the floating-point tensors;
279 of them for mobilevit_s). Tensor i uses its own stream, seeded with
state = (base_seed + i) mod 2^64, and consumes one output per element in row-major
(C-contiguous) order:
    state = state + 0x9E3779B97F4A7C15                   (mod 2^64)
    z = state
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9            (mod 2^64)
    z = (z ^ (z >> 27)) * 0x94D049BB133111EB            (mod 2^64)
    z = z ^ (z >> 31)
    u = (z >> 40) / 2^24                                 (exact, in [0, 1))
Value v, computed in IEEE float64 exactly as written (no fused multiply-add):
    *.running_mean                      (u - 0.5) * 0.2
    *.running_var                       0.5 + u
    *.bn.weight                         0.5 + u
    *.bn.bias                           (u - 0.5) * 0.4
    LayerNorm (module norm1/norm2/norm) weight: 0.8 + 0.4 * u     bias: (u - 0.5) * 0.2
    Linear bias (qkv, proj, fc1, fc2, head.fc)   (u - 0.5) * 0.1
    conv / linear weight                (2 * u - 1) * (gain * sqrt(3 / fan_in))
        fan_in = product of shape[1:] (conv: in/groups * kh * kw; linear: in)
        gain by the module path suffix:
GAINS
Stored value = f16(f32(v)): v rounded to float32 (round to nearest, ties to even), then to
float16 (round to nearest, ties to even; subnormals kept), widened back exactly. The
reference uses exactly these values (float64 forward, rounded to f32 at the end).

Checks below, per tensor: bits = sum over elements k (0-based, in order) of
(k + 1) * (f16 bit pattern of element k)  mod 2^64;  sum = sum of the stored values
(exact: every value is a multiple of 2^-24 and the partial sums need < 53 bits, so any
summation order in float64 gives this number); first = the first 4 stored values.
The `total` line: the same bit checksum over all tensors concatenated in order (k global),
the tensor count and the value count.
"""


def splitmix_unit(seed: int, n: int) -> np.ndarray:
    """u_1..u_n of one SplitMix64 stream started at `seed` (float64, exact k/2^24)."""
    k = np.arange(1, n + 1, dtype=np.uint64)
    u64 = np.uint64
    with np.errstate(over="ignore"):
        z = u64(seed % 2**64) + k * u64(SPLITMIX_GOLDEN)
        z = (z ^ (z >> u64(30))) * u64(SPLITMIX_M1)
        z = (z ^ (z >> u64(27))) * u64(SPLITMIX_M2)
        z = z ^ (z >> u64(31))
    return (z >> u64(40)).astype(np.float64) / float(1 << 24)


def splitmix_scalar(seed: int, n: int) -> list[int]:
    """Reference scalar SplitMix64 (pure Python ints), raw 64-bit outputs."""
    mask = (1 << 64) - 1
    s, out = seed % 2**64, []
    for _ in range(n):
        s = (s + SPLITMIX_GOLDEN) & mask
        z = s
        z = ((z ^ (z >> 30)) * SPLITMIX_M1) & mask
        z = ((z ^ (z >> 27)) * SPLITMIX_M2) & mask
        out.append(z ^ (z >> 31))
    return out


def splitmix_kind(name: str) -> tuple[str, float | None]:
    """(kind, gain) of a float tensor under the SplitMix rule."""
    mod, leaf = name.rsplit(".", 1)
    last = mod.split(".")[-1]
    if leaf == "running_mean":
        return "bn_running_mean", None
    if leaf == "running_var":
        return "bn_running_var", None
    if last == "bn":
        return ("bn_weight" if leaf == "weight" else "bn_bias"), None
    if last in ("norm1", "norm2", "norm"):
        return ("ln_weight" if leaf == "weight" else "ln_bias"), None
    if leaf == "bias":
        return "linear_bias", None
    if leaf == "weight":
        hits = [g for r, g in SPLITMIX_GAINS if mod == r or mod.endswith("." + r)]
        assert len(hits) == 1, (name, hits)
        return "weight", hits[0]
    raise KeyError(name)


def splitmix_values(name: str, shape: list[int], seed: int) -> np.ndarray:
    """float64 v of the rule (before rounding)."""
    n = int(np.prod(shape)) if shape else 1
    u = splitmix_unit(seed, n)
    kind, gain = splitmix_kind(name)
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
    else:
        fan_in = int(np.prod(shape[1:]))
        v = (2.0 * u - 1.0) * (gain * math.sqrt(3.0 / fan_in))
    return v.reshape(shape)


def generate_splitmix_weights(arch: str, num_classes: int, base_seed: int) -> tuple[dict, list[dict]]:
    """(state_dict with F16 tensors + num_batches_tracked, per-tensor check records)."""
    model_sd = build(arch, num_classes).state_dict()
    sd, records = {}, []
    i = 0
    offset = 0
    total = np.uint64(0)
    for name, t in model_sd.items():
        if not t.is_floating_point():
            sd[name] = torch.zeros((), dtype=torch.int64)  # num_batches_tracked (not generated)
            continue
        shape = list(t.shape)
        seed = (base_seed + i) % 2**64
        v64 = splitmix_values(name, shape, seed)
        h = v64.astype(np.float32).astype(np.float16)
        # torch's rounding path gives the same bits
        th = torch.from_numpy(np.ascontiguousarray(v64)).to(torch.float32).to(torch.float16)
        assert np.array_equal(th.numpy().view(np.uint16), h.view(np.uint16)), name
        bits = h.reshape(-1).view(np.uint16).astype(np.uint64)
        n = bits.size
        with np.errstate(over="ignore"):
            local = np.sum(np.arange(1, n + 1, dtype=np.uint64) * bits, dtype=np.uint64)
            total = total + np.sum(np.arange(offset + 1, offset + n + 1, dtype=np.uint64) * bits, dtype=np.uint64)
        vals = h.reshape(-1).astype(np.float64)
        s = math.fsum(vals.tolist())
        assert s == float(np.cumsum(vals)[-1]), f"{name}: sequential sum is not exact"
        kind, gain = splitmix_kind(name)
        records.append(dict(index=i, name=name, shape=shape, kind=kind, gain=gain,
                            fan_in=int(np.prod(shape[1:])) if kind == "weight" else None,
                            seed=seed, bits=int(local), sum=s, first=[float(x) for x in vals[:4]],
                            max_abs=float(np.abs(vals).max())))
        sd[name] = torch.from_numpy(h.copy())
        i += 1
        offset += n
    # scalar cross-check of the vectorised stream on the first values of a few tensors
    for r in records[:3] + records[-3:]:
        raw = splitmix_scalar(r["seed"], 4)
        u_ref = [(z >> 40) / float(1 << 24) for z in raw]
        assert np.array_equal(splitmix_unit(r["seed"], 4), np.array(u_ref)), r["name"]
    return sd, records + [dict(total=True, tensors=i, values=offset, bits=int(total))]


def splitmix_text(arch: str, num_classes: int, base_seed: int, records: list[dict]) -> str:
    gains = "\n".join(f"            {r:<18} {g}" for r, g in SPLITMIX_GAINS)
    lines = ["# " + ln if ln else "#" for ln in SPLITMIX_RULE.replace("GAINS", gains).splitlines()]
    lines += ["#", "# Machine-readable lines (read by tests/splitmix_generator.rs):",
              "#   tensor <i> <name> <shape d0,d1,..> <kind> <gain|-> <fan_in|-> <seed> <bits> <sum> <first 4 values>",
              f"arch {arch}", f"classes {num_classes}", f"base_seed {base_seed}"]
    for r in records:
        if r.get("total"):
            lines.append(f"total tensors={r['tensors']} values={r['values']} bits={r['bits']}")
            continue
        lines.append(" ".join([
            "tensor", str(r["index"]), r["name"], ",".join(map(str, r["shape"])), r["kind"],
            "-" if r["gain"] is None else repr(r["gain"]), "-" if r["fan_in"] is None else str(r["fan_in"]),
            str(r["seed"]), str(r["bits"]), repr(r["sum"]), ",".join(repr(x) for x in r["first"])]))
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- cases
SPLITMIX_SEED = 5005

WEIGHTS = {
    "xxs_f16": dict(arch="mobilevit_xxs", classes=CLASSES4, storage="F16", generator="calibrated", seed=3001,
                    calib_sizes=[(256, 256), (224, 224)], home="mvit_xxs_256_f16"),
    "xs_f16": dict(arch="mobilevit_xs", classes=CLASSES4, storage="F16", generator="calibrated", seed=3012,
                   calib_sizes=[(64, 64)], calib_n=16, home="mvit_xs_64_f16"),
    "s_gen": dict(arch="mobilevit_s", classes=CLASSES4, storage="F16", generator="splitmix64",
                  seed=SPLITMIX_SEED, home=None, generator_file="mvit_s_64_gen/generator.txt"),
}


def _inner(si: int, *names: str) -> list[str]:
    return [f"act.stages.{si}.1.{n}" for n in names]


CASES = [
    dict(name="mvit_xxs_256_f16", weights="xxs_f16", n=1, hw=(256, 256), input_seed=4001,
         acts=[f"act.stages.{i}" for i in range(1, 5)] + ["act.final_conv", "act.pool"]
         + _inner(2, "conv_1x1", "transformer.0", "norm", "conv_proj"),
         covers="(1) timm mobilevit_xxs, full size 256x256 (stage maps 128,128,64,32,16,8), batch 1, "
                "F16 weights; the MobileViT block of stage 2 opened up (conv_1x1 before unfold, tokens "
                "after transformer layer 0 and after the final LayerNorm, conv_proj after fold). "
                "act.stem/act.stages.0 (2 MB at 128x128) are left out; mvit_xs_64_f16 has them"),
    dict(name="mvit_xxs_224_b2", weights="xxs_f16", n=2, hw=(224, 224), input_seed=4005,
         acts=["act.stages.4", "act.pool"]
         + _inner(4, "conv_1x1", "transformer.0", "norm", "conv_proj"),
         covers="(2) same weights as mvit_xxs_256_f16 at 224x224, batch 2: the odd 7x7 stage-4 map is "
                "resized bilinearly (align_corners=False) to 8x8 before the unfold and back to 7x7 after "
                "the fold (conv_1x1 is the 7x7 map before the resize; transformer.0/norm are the 4x16 "
                "tokens of the 8x8 map; conv_proj is after the resize back)"),
    dict(name="mvit_xs_64_f16", weights="xs_f16", n=2, hw=(64, 64), input_seed=4003,
         acts=STAGE_ACTS + [a for si in (2, 3, 4) for a in _inner(si, "conv_1x1", "transformer.0", "norm", "conv_proj")],
         covers="(3) timm mobilevit_xs at 64x64 (stage maps 32,32,16,8,4,2), batch 2, F16 weights; every "
                "stage output and every MobileViT block opened up"),
    dict(name="mvit_s_64_gen", weights="s_gen", n=2, hw=(64, 64), input_seed=4004,
         acts=[f"act.stages.{i}" for i in range(1, 5)] + ["act.final_conv", "act.pool"]
         + _inner(3, "transformer.0") + _inner(4, "norm"),
         covers="(4) timm mobilevit_s at 64x64, batch 2, weights NOT stored: generated by the SplitMix64 "
                "rule in generator.txt (bit-exact twin tests/common_splitmix.rs, F16-rounded values)"),
]


def r4(x: float) -> float:
    return float(f"{x:.4g}")


def metadata(arch: str, classes: list[str]) -> dict:
    return {"arch": arch, "classes": ",".join(classes), "bn_eps": "1e-05", "ln_eps": "1e-05",
            "preprocess": "zero_one"}


def load_model(arch: str, num_classes: int, sd: dict) -> nn.Module:
    m = build(arch, num_classes)
    m.load_state_dict({k: (v.float() if v.is_floating_point() else v) for k, v in sd.items()}, strict=True)
    return m.eval()


def make_weights(out: Path, wid: str) -> dict:
    spec = WEIGHTS[wid]
    arch, nc = spec["arch"], len(spec["classes"])
    print(f"[weights {wid}] {arch} classes {nc} {spec['storage']} {spec['generator']} seed {spec['seed']}")
    meta = metadata(arch, spec["classes"])
    info = dict(storage=spec["storage"], metadata=meta, seed=spec["seed"], generator=spec["generator"])
    if spec["generator"] == "calibrated":
        sd = generate_calibrated_weights(arch, nc, spec["seed"], spec["calib_sizes"], calib_n=spec.get("calib_n", 8))
        stored, exact = common.round_state_dict(sd, spec["storage"])
        path = out / spec["home"] / "weights.safetensors"
        common.save_safetensors(path, stored, meta)
        back, back_meta = common.load_safetensors(path)
        assert set(back) == set(stored)
        for k, v in stored.items():
            assert back[k].dtype == v.dtype and torch.equal(back[k], v), k
        assert back_meta == meta, (back_meta, meta)
        nbt = [k for k in back if k.endswith("num_batches_tracked")]
        info.update(file=str(path.relative_to(out)), tensors=len(back), num_batches_tracked_tensors=len(nbt),
                    float_values=sum(v.numel() for v in back.values() if v.is_floating_point()),
                    subnormal_values=common.count_subnormal(back), bytes=path.stat().st_size,
                    sha256=common.sha256(path), calib_sizes=[list(s) for s in spec["calib_sizes"]],
                    calib_images_per_size=spec.get("calib_n", 8))
        print(f"  wrote {info['file']}: {len(back)} tensors ({len(nbt)} num_batches_tracked), "
              f"{info['bytes']} bytes, {info['subnormal_values']} subnormal values")
        file_tensors = back
    else:
        stored, records = generate_splitmix_weights(arch, nc, spec["seed"])
        text = splitmix_text(arch, nc, spec["seed"], records)
        gpath = out / spec["generator_file"]
        gpath.parent.mkdir(parents=True, exist_ok=True)
        tmp = gpath.with_suffix(".tmp")
        tmp.write_text(text)
        tmp.replace(gpath)
        tot = records[-1]
        info.update(file=None, generator_file=spec["generator_file"], generator_sha256=common.sha256(gpath),
                    tensors=tot["tensors"], float_values=tot["values"], bits=tot["bits"],
                    subnormal_values=common.count_subnormal(stored), records=records[:-1])
        print(f"  wrote {spec['generator_file']}: {tot['tensors']} tensors, {tot['values']} values, "
              f"total bits checksum {tot['bits']}, {info['subnormal_values']} subnormal values")
        file_tensors = stored
    exact = {k: (v.float() if v.is_floating_point() else v) for k, v in file_tensors.items()}
    return dict(spec=spec, info=info, exact=exact)


def run_case(out: Path, case: dict, w: dict) -> dict:
    spec = w["spec"]
    arch, nc = spec["arch"], len(spec["classes"])
    n, (h, wd) = case["n"], case["hw"]
    print(f"[case {case['name']}] {arch} input {n}x3x{h}x{wd}")
    x = common.make_images_zero_one(case["input_seed"], n, h, wd)

    model = load_model(arch, nc, w["exact"])
    probe = SiluProbe(model)
    acts32 = forward(model, x)
    silu_neg = probe.fractions()
    probe.close()
    att = attention_stats(model, x)

    model64 = load_model(arch, nc, w["exact"]).double()
    acts64 = forward(model64, x.double())
    acts = {k: v.float().contiguous() for k, v in acts64.items()}
    f32err = {k: common.rel_diff(acts32[k], acts64[k]) for k in acts}
    worst = max(v[1] for v in f32err.values())
    print(f"  PyTorch f32 vs float64 reference: worst max abs diff / max|ref| {worst:.2g} "
          f"({max(f32err, key=lambda k: f32err[k][1])})")
    assert worst < 0.25 * common.TOLERANCE["f32"], "f32 floor too close to tolerance"
    assert torch.equal(acts32["output"].argmax(1), acts["output"].argmax(1))

    for k, v in acts.items():
        assert torch.isfinite(v).all(), k
    shown = {k: v for k, v in acts.items() if k in case["acts"] or k in STAGE_ACTS or k == "output"}
    print(f"  {'tensor':<34}{'shape':<20}{'mean':>9}{'std':>9}{'min':>9}{'max':>9}{'silu<0%':>9}")
    for k, v in shown.items():
        s = common.tensor_stats(v)
        neg = f"{100 * silu_neg[k]:.1f}" if k in silu_neg else ""
        print(f"  {k:<34}{str(s['shape']):<20}{s['mean']:>9.3f}{s['std']:>9.3f}{s['min']:>9.3f}{s['max']:>9.3f}{neg:>9}")
    print(f"  attention (layer 0): {att}")
    logits = acts["output"]
    am = logits.argmax(1).tolist()
    print(f"  logits max|.| {float(logits.abs().max()):.3f}  argmax {am}")
    if spec["generator"] == "calibrated":
        assert 1.0 <= float(logits.abs().max()) <= 30.0, "logits out of the intended O(1-10) range"
        if n >= 2:
            assert len(set(am)) > 1, "argmax identical across the batch: choose another input seed"

    io = {"input": x, "output": logits}
    for k in case["acts"]:
        io[k] = acts[k]
    io_path = out / case["name"] / "io.safetensors"
    io_meta = {"case": case["name"]}
    if w["info"]["file"]:
        io_meta["weights"] = w["info"]["file"]
    else:
        io_meta["weights_generator"] = w["info"]["generator_file"]
    common.save_safetensors(io_path, io, io_meta)
    back, _ = common.load_safetensors(io_path)
    for k, v in io.items():
        assert back[k].dtype == torch.float32 and torch.equal(back[k], v), k
    print(f"  wrote {io_path.relative_to(out)}: {len(io)} tensors ({io_path.stat().st_size} bytes)")

    stats = {}
    for k, v in acts.items():
        if not (k in io or k in STAGE_ACTS):
            continue
        s = common.tensor_stats(v)
        e = {"shape": s["shape"], "mean": r4(s["mean"]), "std": r4(s["std"]), "min": r4(s["min"]),
             "max": r4(s["max"]), "in_file": k in io}
        if k in silu_neg:
            e["silu_negative_frac"] = r4(silu_neg[k])
        stats[k] = e
    entry = {
        "family": FAMILY,
        "name": case["name"],
        "covers": case["covers"],
        "arch": arch,
        "layout": "timm",
        "num_classes": nc,
        "classes": spec["classes"],
        "params": SPEC[arch]["params4"] if nc == 4 else None,
        "macs_per_image": count_macs(load_model(arch, nc, w["exact"]), 1, h, wd),
        "input_shape": [n, 3, h, wd],
        "input_seed": case["input_seed"],
        "input": "synthetic 8-bit RGB (smooth colour field + stripes + noise; common.make_images_zero_one), "
                 "x/255 in [0, 1] (preprocess zero_one), f32 NCHW",
        "weights": w["info"]["file"],
        "weights_shared": spec["home"] is not None and spec["home"] != case["name"],
        "weight_dtype": spec["storage"],
        "weight_seed": spec["seed"],
        "weight_generator": spec["generator"],
        "io": str(io_path.relative_to(out)),
        "io_sha256": common.sha256(io_path),
        "io_tensors": sorted(io),
        "tolerance": {"metric": common.TOLERANCE["metric"], "f32": common.TOLERANCE["f32"],
                      "applies_to": sorted(k for k in io if k != "input")},
        "argmax": am,
        "reference": "float64 forward of the stored weight values, rounded to f32",
        "pytorch_f32_rel_err": {k: r4(v[1]) for k, v in f32err.items() if k in io},
        "attention_layer0": att,
        "activation_stats": stats,
    }
    return entry


def splitmix_manifest(info: dict) -> dict:
    recs = info["records"]
    pick = {}
    for r in recs:  # the first tensor of every kind, plus the largest tensor and the head
        pick.setdefault(r["kind"], r)
    pick["largest"] = max(recs, key=lambda r: int(np.prod(r["shape"])))
    pick["head.fc.weight"] = next(r for r in recs if r["name"] == "head.fc.weight")
    return {
        "rule": SPLITMIX_RULE.replace("GAINS", ", ".join(f"{r}: {g}" for r, g in SPLITMIX_GAINS)),
        "gains": {r: g for r, g in SPLITMIX_GAINS},
        "base_seed": info["seed"],
        "file": info["generator_file"],
        "file_sha256": info["generator_sha256"],
        "tensors": info["tensors"],
        "values": info["float_values"],
        "num_batches_tracked": "omitted (not generated; an engine ignores them)",
        "bits_checksum_all": str(info["bits"]),
        "subnormal_values": info["subnormal_values"],
        "rust": "tests/common_splitmix.rs: mobilevit_s_weights(classes, seed); checked by tests/splitmix_generator.rs",
        "checks": {k: {"name": r["name"], "shape": r["shape"], "seed": r["seed"], "bits": str(r["bits"]),
                       "sum": r["sum"], "first": r["first"]} for k, r in pick.items()},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=common.FIXTURES, help="fixtures directory (default tests/fixtures)")
    args = ap.parse_args()
    common.check_versions(strict=True)
    common.setup_determinism()
    out = args.out.resolve()
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, out {out}")

    facts = {}
    for arch in SPEC:
        facts[arch] = check_topology(arch, 4)
        m = build(arch, 4)
        facts[arch]["macs_256"] = count_macs(m, 1, 256, 256)
        facts[arch]["macs_224"] = count_macs(m, 1, 224, 224)
        print(f"topology {arch}: state_dict == SPEC, params {facts[arch]['params']}, residual blocks "
              f"{facts[arch]['residual_blocks']}, MACs 256 {facts[arch]['macs_256']}, 224 {facts[arch]['macs_224']}")

    weights = {wid: make_weights(out, wid) for wid in WEIGHTS}
    entries = [run_case(out, c, weights[c["weights"]]) for c in CASES]
    for e, c in zip(entries, CASES):
        info = weights[c["weights"]]["info"]
        e["arch_facts"] = {"params": facts[e["arch"]]["params"], "residual_blocks": facts[e["arch"]]["residual_blocks"],
                           "macs_256": facts[e["arch"]]["macs_256"], "macs_224": facts[e["arch"]]["macs_224"]}
        e["weights_metadata"] = info["metadata"]
        e["weights_subnormal_values"] = info["subnormal_values"]
        if info["file"]:
            e.update(weights_sha256=info["sha256"], weights_bytes=info["bytes"])
        else:
            e["weights_generated"] = splitmix_manifest(info)
    common.update_manifest(FAMILY, entries, out / "cases.json")

    dirs = {c["name"] for c in CASES}
    total = sum(common.dir_size(out / d) for d in dirs)
    for d in sorted(dirs):
        expected = {"io.safetensors"}
        expected |= {"weights.safetensors"} if any(s["home"] == d for s in WEIGHTS.values()) else set()
        expected |= {"generator.txt"} if any(s.get("generator_file", "").startswith(d + "/") for s in WEIGHTS.values()) else set()
        found = {p.name for p in (out / d).iterdir()}
        if found != expected:
            print(f"WARNING: {d} holds unexpected files {sorted(found ^ expected)}")
        print(f"  {d}: " + ", ".join(f"{p.name} {p.stat().st_size}" for p in sorted((out / d).iterdir())))
    print(f"MobileViT fixtures: {total} bytes ({total / 2**20:.2f} MiB) of {BUDGET_BYTES / 2**20:.0f} MiB budget")
    assert total <= BUDGET_BYTES, "over the MobileViT fixture budget"
    return 0


if __name__ == "__main__":
    sys.exit(main())
