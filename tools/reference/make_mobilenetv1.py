#!/usr/bin/env python3
"""Generate the MobileNetV1 reference fixtures (tests/fixtures/mnv1_*).

Model: timm `efficientnet._gen_mobilenet_v1(variant, channel_multiplier, num_classes=nc)`
(ARCHITECTURES.md §3 and Appendix B): stem conv 3x3/2 + BN + ReLU6, 13
depthwise-separable `dsa` blocks (dw 3x3 + BN + ReLU6 → pw 1x1 + BN + ReLU6, no
residuals), global average pool, Linear. timm registers only widths 1.0 / 1.25;
the generator takes any multiplier (0.25 is the StairNet smart-glasses model).

Each case directory holds `io.safetensors` (`input` f32 NCHW, `output` f32
logits, selected `act.*` f32 activations) and, unless it reuses another case's
weights, `weights.safetensors` (timm state_dict names, F16 or F32). The
references are the float64 forward of exactly the stored values, rounded to f32.
After writing, an own numpy-only forward (reading the files with the parser of
check_fixtures.py, sharing no code with the torch path) re-checks every file.

Usage: make_mobilenetv1.py [--out DIR]   (normally run through tools/reference/regen.sh)

Also imported by verify_cli_mnv1.py for the model builder and weight generator.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

import common  # noqa: E402

FAMILY = "mobilenetv1"
BUDGET_BYTES = 2_000_000  # MobileNetV1 share of the 25 MiB fixture budget (2 MB)
ENGINE_ARCH = "mobilenetv1_025"  # the engine's name for this topology (widths come from shapes)

CLASSES4 = ["LG", "LG-IS", "IS", "IS-LG"]
CLASSES7 = [f"class{i}" for i in range(7)]

# timm arch def: (repeats, first stride, channels at width 1.0) per stage; stem 32.
STAGES = [(1, 1, 64), (2, 2, 128), (2, 2, 256), (6, 2, 512), (2, 2, 1024)]
STEM = 32
ACT_NAMES = ["act.stem"] + [f"act.blocks.{i}" for i in range(len(STAGES))] + ["act.pool"]

# "Looks trained" parameters: as for MobileNetV2 (tools/reference/README.md); every BN here
# is followed by ReLU6, so all use the ReLU6 affine ranges.
DW_MEAN = 0.75            # depthwise kernels N(DW_MEAN*s, s), s = sqrt(2/9): low-pass-ish
BN_ACT_W = (0.8, 2.4)     # BN weight ~ U(lo, hi)
BN_ACT_B = (0.3, 0.6)     # BN bias ~ N(mean, std)
BN_MEAN_SIGMA = 0.2       # running_mean shift, in units of the true std
BN_LOGVAR_SIGMA = 0.25    # running_var *= exp(N(0, .))
LOGIT_STD = 3.0
LOGIT_BIAS_STD = 1.0



def variant(width: float) -> str:
    return f"mobilenetv1_{round(width * 100):03d}"


def build_timm(width: float, num_classes: int) -> nn.Module:
    from timm.models.efficientnet import _gen_mobilenet_v1

    log = logging.getLogger("timm.models._builder")
    level = log.level
    log.setLevel(logging.ERROR)  # "No pretrained configuration specified" for unregistered widths
    try:
        m = _gen_mobilenet_v1(variant(width), channel_multiplier=float(width), num_classes=num_classes)
    finally:
        log.setLevel(level)
    return m.eval()


def round_channels(c: int, multiplier: float) -> int:
    """timm make_divisible(c * multiplier, 8), restated."""
    v = c * multiplier
    r = max(8, int(v + 4) // 8 * 8)
    return r + 8 if r < 0.9 * v else r


def expected_state_dict(width: float, num_classes: int) -> list[tuple[str, list[int]]]:
    """Names/shapes from ARCHITECTURES.md §3 / Appendix B rules (num_batches_tracked included)."""
    out = []

    def bn(p, c):
        out.extend([(f"{p}.weight", [c]), (f"{p}.bias", [c]), (f"{p}.running_mean", [c]),
                    (f"{p}.running_var", [c]), (f"{p}.num_batches_tracked", [])])

    c = round_channels(STEM, width)
    out.append(("conv_stem.weight", [c, 3, 3, 3]))
    bn("bn1", c)
    for i, (reps, _s, ch) in enumerate(STAGES):
        o = round_channels(ch, width)
        for j in range(reps):
            p = f"blocks.{i}.{j}"
            out.append((f"{p}.conv_dw.weight", [c, 1, 3, 3]))
            bn(f"{p}.bn1", c)
            out.append((f"{p}.conv_pw.weight", [o, c, 1, 1]))
            bn(f"{p}.bn2", o)
            c = o
    out += [("classifier.weight", [num_classes, c]), ("classifier.bias", [num_classes])]
    return out


def check_topology(width: float, num_classes: int) -> dict:
    """The installed timm builds what ARCHITECTURES.md §3 says: state_dict names/order/shapes,
    block kinds, strides, padding 1, no skips, ReLU6 after every BN, no head conv."""
    from timm.layers import BatchNormAct2d
    from timm.models._efficientnet_blocks import DepthwiseSeparableConv

    m = build_timm(width, num_classes)
    got = [(k, list(v.shape)) for k, v in m.state_dict().items()]
    assert got == expected_state_dict(width, num_classes), "state_dict differs from Appendix B rules"
    assert isinstance(m.conv_head, nn.Identity) and isinstance(m.bn2, nn.Identity), "unexpected head conv"
    assert m.conv_stem.stride == (2, 2) and m.conv_stem.padding == (1, 1)
    blocks = []
    for i, st in enumerate(m.blocks):
        assert len(st) == STAGES[i][0]
        for j, blk in enumerate(st):
            assert type(blk) is DepthwiseSeparableConv, type(blk)
            s = STAGES[i][1] if j == 0 else 1
            assert blk.conv_dw.stride == (s, s) and blk.conv_dw.padding == (1, 1), (i, j)
            assert blk.conv_dw.groups == blk.conv_dw.in_channels == blk.conv_dw.out_channels
            assert blk.conv_pw.kernel_size == (1, 1) and blk.conv_pw.padding == (0, 0)
            assert not blk.has_skip and blk.has_pw_act, (i, j)
            assert isinstance(blk.se, nn.Identity) and isinstance(blk.aa, nn.Identity)
            blocks.append((i, j, s))
    bns = [mod for mod in m.modules() if isinstance(mod, nn.BatchNorm2d)]
    assert all(isinstance(b, BatchNormAct2d) and isinstance(b.act, nn.ReLU6) for b in bns), "activation not ReLU6"
    assert all(b.eps == 1e-5 for b in bns)
    params = sum(p.numel() for p in m.parameters())
    stats = sum(b.running_mean.numel() + b.running_var.numel() for b in bns)
    return dict(params=params, bn_running_stats=stats, blocks=len(blocks))


@torch.no_grad()
def macs(width: float, num_classes: int, h: int, w: int) -> int:
    """Conv + Linear multiply-accumulates (forward hooks), batch 1."""
    m = build_timm(width, num_classes)
    total = [0]

    def hook(mod, _inp, out):
        if isinstance(mod, nn.Conv2d):
            total[0] += out.numel() * (mod.in_channels // mod.groups) * mod.kernel_size[0] * mod.kernel_size[1]
        else:
            total[0] += out.numel() * mod.in_features

    hs = [mod.register_forward_hook(hook) for mod in m.modules() if isinstance(mod, (nn.Conv2d, nn.Linear))]
    m(torch.zeros(1, 3, h, w))
    for hd in hs:
        hd.remove()
    return total[0]


# --------------------------------------------------------------------------- forward
@torch.no_grad()
def forward(m: nn.Module, x: torch.Tensor) -> dict:
    acts = {}
    y = m.bn1(m.conv_stem(x))
    acts["act.stem"] = y
    for i, stage in enumerate(m.blocks):
        y = stage(y)
        acts[f"act.blocks.{i}"] = y
    y = m.bn2(m.conv_head(y))  # Identity (no head conv)
    y = m.global_pool(y)
    acts["act.pool"] = y
    acts["output"] = m.classifier(y)
    assert torch.equal(m(x), acts["output"]), "staged forward differs from model(x)"
    return {k: v.contiguous() for k, v in acts.items()}


def relu_group(name: str) -> str:
    if name.startswith("bn1."):
        return "act.stem"
    mm = re.match(r"blocks\.(\d+)\.", name)
    return f"act.blocks.{mm[1]}" if mm else name


# --------------------------------------------------------------------------- weights
def generate_weights(width: float, num_classes: int, seed: int, calib_sizes, calib_n: int = 8,
                     verbose: bool = True) -> dict:
    """Seeded "looks trained" MobileNetV1 weights (float32 timm state_dict, not yet rounded):
    conv N(0, sqrt(2/fan_out)) with depthwise mean DW_MEAN*s; BN affine U(BN_ACT_W) / N(BN_ACT_B);
    running stats = statistics of seeded calibration images, then perturbed; classifier
    calibrated so logits spread ~LOGIT_STD across images."""
    common.setup_determinism()
    torch.manual_seed(seed)
    m = build_timm(width, num_classes)
    g = common.generator(seed)
    for _name, mod in m.named_modules():
        if isinstance(mod, nn.Conv2d):
            common.kaiming_fan_out_(mod.weight, mod.groups, g)
            if mod.groups > 1:
                with torch.no_grad():
                    mod.weight.add_(DW_MEAN * math.sqrt(2.0 / (mod.weight.shape[2] * mod.weight.shape[3])))
        elif isinstance(mod, nn.BatchNorm2d):
            common.set_bn_affine_(mod, g, *BN_ACT_W, *BN_ACT_B)
    with torch.no_grad():
        m.classifier.weight.copy_(torch.randn(m.classifier.weight.shape, generator=g) * 0.01)
        m.classifier.bias.zero_()
    xcs = [common.make_images(seed + 7919 + i, calib_n, h, w) for i, (h, w) in enumerate(calib_sizes)]
    common.calibrate_bn_(m, xcs)
    common.perturb_bn_stats_(m, g, BN_MEAN_SIGMA, BN_LOGVAR_SIGMA)
    feats = torch.cat([forward(m, xc)["act.pool"] for xc in xcs])
    info = common.calibrate_linear_head_(m.classifier, feats, g, LOGIT_STD, LOGIT_BIAS_STD)
    if verbose:
        print(f"  head calibration: weight scale {info['scale']:.3g}, max common-mode |W.mean(f)| "
              f"{info['common_mode']:.3g}")
    return {k: v.detach().clone() for k, v in m.state_dict().items()}


def load_model(width: float, num_classes: int, exact_sd: dict) -> nn.Module:
    m = build_timm(width, num_classes)
    m.load_state_dict(exact_sd, strict=True)
    return m.eval()


def metadata(width: float, classes: list[str]) -> dict:
    return {"arch": ENGINE_ARCH, "width_mult": repr(float(width)), "classes": ",".join(classes),
            "bn_eps": "1e-05", "preprocess": "imagenet"}


# --------------------------------------------------------------------------- cases
WEIGHTS = {
    "w025_f16": dict(width=0.25, classes=CLASSES4, storage="F16", seed=3001,
                     calib_sizes=[(96, 96), (101, 131)], home="mnv1_timm_w025_96_f16"),
    "w0125_f32_c7": dict(width=0.125, classes=CLASSES7, storage="F32", seed=3002,
                         calib_sizes=[(47, 33)], home="mnv1_timm_w0125_47x33_b3_c7_f32"),
}

CASES = [
    dict(name="mnv1_timm_w025_96_f16", weights="w025_f16", n=1, hw=(96, 96), input_seed=4001,
         acts=list(ACT_NAMES),
         covers="the StairNet smart-glasses model: width 0.25 at its 96x96 input (all maps even: "
                "96→48→24→12→6→3), batch 1, F16 weights, every stage output"),
    dict(name="mnv1_timm_w025_101x131_b2", weights="w025_f16", n=2, hw=(101, 131), input_seed=4002,
         acts=["act.blocks.3", "act.blocks.4", "act.pool"],
         covers="same weights as mnv1_timm_w025_96_f16 at an odd non-square size 101x131 (H x W), "
                "batch 2: odd stride-2 inputs (101→51→26→13→7→4 by 131→66→33→17→9→5), batching"),
    dict(name="mnv1_timm_w0125_47x33_b3_c7_f32", weights="w0125_f32_c7", n=3, hw=(47, 33), input_seed=4003,
         acts=list(ACT_NAMES),
         covers="another multiplier (0.125: widths 8/8/16/32/64/128, read from the shapes), F32 "
                "storage, 7-class head, tiny odd input 47x33 (final map 2x2), batch 3"),
]


def r4(x: float) -> float:
    return float(f"{x:.4g}")


def make_weights(out: Path, wid: str) -> dict:
    spec = WEIGHTS[wid]
    nc = len(spec["classes"])
    print(f"[weights {wid}] timm mobilenetv1 width {spec['width']} classes {nc} {spec['storage']} "
          f"seed {spec['seed']}")
    sd = generate_weights(spec["width"], nc, spec["seed"], spec["calib_sizes"])
    stored, exact = common.round_state_dict(sd, spec["storage"])
    meta = metadata(spec["width"], spec["classes"])
    path = out / spec["home"] / "weights.safetensors"
    common.save_safetensors(path, stored, meta)

    back, back_meta = common.load_safetensors(path)
    assert set(back) == set(load_model(spec["width"], nc, exact).state_dict())
    for k, v in stored.items():
        assert back[k].dtype == v.dtype and torch.equal(back[k], v), k
    assert back_meta == meta, (back_meta, meta)
    nbt = [k for k in back if k.endswith("num_batches_tracked")]
    assert all(back[k].dtype == torch.int64 and back[k].shape == () for k in nbt)
    info = dict(file=str(path.relative_to(out)), storage=spec["storage"], tensors=len(back),
                num_batches_tracked_tensors=len(nbt), subnormal_values=common.count_subnormal(back),
                bytes=path.stat().st_size, sha256=common.sha256(path), metadata=meta, seed=spec["seed"],
                calib_sizes=[list(s) for s in spec["calib_sizes"]])
    print(f"  wrote {info['file']}: {len(back)} tensors ({len(nbt)} num_batches_tracked), "
          f"{info['bytes']} bytes, {info['subnormal_values']} subnormal values")
    return dict(spec=spec, exact=exact, info=info, file_tensors=back)


def run_case(out: Path, case: dict, w: dict) -> dict:
    spec = w["spec"]
    width, nc = spec["width"], len(spec["classes"])
    n, (h, wd) = case["n"], case["hw"]
    print(f"[case {case['name']}] width {width} input {n}x3x{h}x{wd}")
    x = common.make_images(case["input_seed"], n, h, wd)

    file_f32 = {k: (v.float() if v.is_floating_point() else v) for k, v in w["file_tensors"].items()}
    model = build_timm(width, nc)
    model.load_state_dict(file_f32, strict=True)
    model.eval()
    probe = common.Relu6Probe(model, relu_group)
    acts32 = forward(model, x)
    relu = probe.fractions()
    probe.close()
    acts_mem = forward(load_model(width, nc, w["exact"]), x)
    assert all(torch.equal(acts_mem[k], acts32[k]) for k in acts32), "file round trip changed the result"

    model64 = load_model(width, nc, w["exact"]).double()
    acts64 = forward(model64, x.double())
    acts = {k: v.float().contiguous() for k, v in acts64.items()}
    f32err = {k: common.rel_diff(acts32[k], acts64[k]) for k in acts}
    print("  PyTorch f32 vs float64 reference, max abs diff / max|ref|: "
          + ", ".join(f"{k.replace('act.', '')} {v[1]:.2g}" for k, v in f32err.items()))
    assert max(v[1] for v in f32err.values()) < 0.25 * common.TOLERANCE["f32"], "f32 floor too close to tolerance"
    assert torch.equal(acts32["output"].argmax(1), acts["output"].argmax(1))

    common.print_stats_table("activations (reference)", acts, relu)
    logits = acts["output"]
    am = logits.argmax(1).tolist()
    print(f"  logits max|.| {float(logits.abs().max()):.3f}  argmax {am}")
    assert torch.isfinite(logits).all()
    assert 1.0 <= float(logits.abs().max()) <= 30.0, "logits out of the intended O(1-10) range"
    if n >= 2:
        assert len(set(am)) > 1, "argmax identical across the batch: choose another input seed"
    for k, (z, sat) in relu.items():
        assert 0.2 <= z <= 0.75, f"{k}: {100 * z:.1f} % of ReLU6 outputs are 0"
        assert sat <= 0.1, f"{k}: {100 * sat:.1f} % of ReLU6 outputs saturate"

    io = {"input": x, "output": logits}
    for k in case["acts"]:
        io[k] = acts[k]
    io_path = out / case["name"] / "io.safetensors"
    common.save_safetensors(io_path, io, {"case": case["name"], "weights": w["info"]["file"]})
    back, _ = common.load_safetensors(io_path)
    for k, v in io.items():
        assert back[k].dtype == torch.float32 and torch.equal(back[k], v), k
    print(f"  wrote {io_path.relative_to(out)}: {sorted(io)} ({io_path.stat().st_size} bytes)")

    stats = {}
    for k, v in acts.items():
        s = common.tensor_stats(v)
        e = {"shape": s["shape"], "mean": r4(s["mean"]), "std": r4(s["std"]), "min": r4(s["min"]),
             "max": r4(s["max"]), "in_file": k in io}
        if k in relu:
            e["relu6_zero_frac"] = r4(relu[k][0])
            e["relu6_saturated_frac"] = r4(relu[k][1])
        stats[k] = e
    return {
        "family": FAMILY,
        "name": case["name"],
        "covers": case["covers"],
        "arch": w["info"]["metadata"]["arch"],
        "timm_generator": f"efficientnet._gen_mobilenet_v1('{variant(width)}', channel_multiplier={width}, "
                          f"num_classes={nc})",
        "layout": "timm",
        "width_mult": width,
        "num_classes": nc,
        "classes": spec["classes"],
        "input_shape": [n, 3, h, wd],
        "input_seed": case["input_seed"],
        "input": "synthetic 8-bit RGB (smooth colour field + stripes + noise), (x/255-mean)/std with "
                 "ImageNet mean/std, f32 NCHW",
        "weights": w["info"]["file"],
        "weights_shared": spec["home"] != case["name"],
        "weight_dtype": spec["storage"],
        "weight_seed": spec["seed"],
        "io": str(io_path.relative_to(out)),
        "io_sha256": common.sha256(io_path),
        "io_tensors": sorted(io),
        "tolerance": {"metric": common.TOLERANCE["metric"], "f32": common.TOLERANCE["f32"],
                      "applies_to": sorted(k for k in io if k != "input")},
        "argmax": am,
        "reference": "float64 forward of the stored weight values, rounded to f32",
        "pytorch_f32_rel_err": {k: r4(v[1]) for k, v in f32err.items()},
        "activation_stats": stats,
    }


# --------------------------------------------------------------------------- numpy re-check
def numpy_forward(t: dict, x: np.ndarray, eps: float) -> dict:
    """Own float64 MobileNetV1 forward: strides from ARCHITECTURES.md §3, channels from shapes."""
    import check_fixtures as cf  # numpy-only conv / BN / safetensors reader, no torch

    acts = {}
    y = cf.relu6(cf.bn(cf.conv(x, t["conv_stem.weight"], 2, 1), t, "bn1", eps))
    acts["act.stem"] = y
    strides = [1, 2, 2, 2, 2]
    stage = 0
    while f"blocks.{stage}.0.conv_dw.weight" in t:
        j = 0
        while f"blocks.{stage}.{j}.conv_dw.weight" in t:
            p = f"blocks.{stage}.{j}"
            dw = t[f"{p}.conv_dw.weight"]
            y = cf.relu6(cf.bn(cf.conv(y, dw, strides[stage] if j == 0 else 1, dw.shape[0]), t, f"{p}.bn1", eps))
            y = cf.relu6(cf.bn(cf.conv(y, t[f"{p}.conv_pw.weight"], 1, 1), t, f"{p}.bn2", eps))
            j += 1
        acts[f"act.blocks.{stage}"] = y
        stage += 1
    assert stage == 5, f"found {stage} stages"
    y = y.mean(axis=(2, 3))
    acts["act.pool"] = y
    acts["output"] = y @ t["classifier.weight"].T + t["classifier.bias"]
    return acts


def numpy_check(root: Path, max_rel: float = 1e-6) -> None:
    import check_fixtures as cf

    cases = [c for c in json.loads((root / "cases.json").read_text())["cases"] if c["family"] == FAMILY]
    assert len(cases) == len(CASES), "manifest does not hold every MobileNetV1 case"
    for c in cases:
        wpath, iopath = root / c["weights"], root / c["io"]
        assert hashlib.sha256(wpath.read_bytes()).hexdigest() == c["weights_sha256"], wpath
        assert hashlib.sha256(iopath.read_bytes()).hexdigest() == c["io_sha256"], iopath
        t, dts, meta = cf.read_safetensors(wpath)
        assert meta == c["weights_metadata"]
        for k, dt in dts.items():
            assert dt == ("I64" if k.endswith("num_batches_tracked") else c["weight_dtype"]), (k, dt)
        io, iodt, _ = cf.read_safetensors(iopath)
        assert all(v == "F32" for v in iodt.values())
        acts = numpy_forward(t, io["input"], float(meta["bn_eps"]))
        worst = 0.0
        for k, ref in io.items():
            if k == "input":
                continue
            assert acts[k].shape == ref.shape, (k, acts[k].shape, ref.shape)
            worst = max(worst, float(np.abs(acts[k] - ref).max() / np.abs(ref).max()))
        assert worst <= max_rel, f"{c['name']}: numpy f64 differs from the reference by {worst:.3g}"
        assert acts["output"].argmax(1).tolist() == c["argmax"]
        print(f"  numpy re-check {c['name']:<34} {len(io) - 1} tensors, max rel {worst:.2g}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=common.FIXTURES, help="fixtures directory (default tests/fixtures)")
    args = ap.parse_args()
    common.check_versions(strict=True)
    common.setup_determinism()
    out = args.out.resolve()
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, out {out}")

    counts = check_topology(0.25, 4)
    assert counts["params"] == 214_100 and counts["bn_running_stats"] == 5_472, counts
    assert macs(0.25, 4, 96, 96) == 7_490_176 and macs(0.25, 4, 224, 224) == 40_775_296
    for width, nc in {(spec["width"], len(spec["classes"])) for spec in WEIGHTS.values()} | {(1.0, 1000)}:
        check_topology(width, nc)
    print("topology check: timm _gen_mobilenet_v1 matches ARCHITECTURES.md §3 / Appendix B "
          "(0.25: 214,100 params + 5,472 BN stats; 7,490,176 MACs at 96x96)")

    weights = {wid: make_weights(out, wid) for wid in WEIGHTS}
    entries = [run_case(out, c, weights[c["weights"]]) for c in CASES]
    by_file = {w["info"]["file"]: w["info"] for w in weights.values()}
    for e in entries:
        info = by_file[e["weights"]]
        e.update(weights_sha256=info["sha256"], weights_bytes=info["bytes"],
                 weights_subnormal_values=info["subnormal_values"], weights_metadata=info["metadata"])
    common.update_manifest(FAMILY, entries, out / "cases.json")
    numpy_check(out)

    dirs = {c["name"] for c in CASES}
    total = sum(common.dir_size(out / d) for d in dirs)
    for d in sorted(dirs):
        own = any(spec["home"] == d for spec in WEIGHTS.values())
        expected = {"io.safetensors"} | ({"weights.safetensors"} if own else set())
        found = {p.name for p in (out / d).iterdir()}
        if found != expected:
            print(f"WARNING: {d} holds unexpected files {sorted(found - expected)}")
    print(f"MobileNetV1 fixtures: {total} bytes ({total / 2**20:.2f} MiB) of the {BUDGET_BYTES} byte budget")
    assert total <= BUDGET_BYTES, "over the MobileNetV1 fixture budget"
    return 0


if __name__ == "__main__":
    sys.exit(main())
