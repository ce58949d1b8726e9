#!/usr/bin/env python3
"""Generate the MobileNetV2 reference fixtures in tests/fixtures/.

Each case directory holds `io.safetensors` (`input` f32 NCHW, `output` f32
logits, selected `act.*` f32 NCHW activations) and, unless it reuses another
case's weights, `weights.safetensors` (PyTorch state_dict names, F16/F32/BF16).
The references are computed from the *stored* weight values widened to f32,
so an engine that reads the file exactly must match to f32 accuracy.

Usage: make_mobilenetv2.py [--out DIR] [--only CASE ...]
(normally run through tools/reference/regen.sh).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402

import common  # noqa: E402
import mobilenetv2 as mv  # noqa: E402

FAMILY = "mobilenetv2"
BUDGET_BYTES = 10 * 1024 * 1024  # MobileNetV2 share of the 25 MiB fixture budget

CLASSES4 = ["LG", "LG-IS", "IS", "IS-LG"]
CLASSES7 = [f"class{i}" for i in range(7)]  # synthetic names: only the count matters

ALL_ACTS = list(mv.ACT_NAMES)

# Weight sets: generated once each, stored in the directory of `home` case.
WEIGHTS = {
    "w100_f16": dict(layout="timm", width=1.0, classes=CLASSES4, storage="F16", seed=1001,
                     calib_sizes=[(224, 224), (97, 131)], home="mnv2_timm_w100_224_f16"),
    "tv035_f16": dict(layout="torchvision", width=0.35, classes=CLASSES4, storage="F16", seed=1002,
                      calib_sizes=[(80, 80)], home="mnv2_tv_w035_80_f16"),
    "w035_f32": dict(layout="timm", width=0.35, classes=CLASSES4, storage="F32", seed=1003,
                     calib_sizes=[(64, 48)], home="mnv2_timm_w035_64x48_b2_f32"),
    "w035_bf16_c7": dict(layout="timm", width=0.35, classes=CLASSES7, storage="BF16", seed=1004,
                         calib_sizes=[(33, 47)], home="mnv2_timm_w035_33x47_b3_c7_bf16"),
}

CASES = [
    dict(name="mnv2_timm_w100_224_f16", weights="w100_f16", n=1, hw=(224, 224), input_seed=2001,
         acts=["act.blocks.6", "act.pool"],
         covers="required (a): timm mobilenetv2_100, full size 224x224, batch 1, F16 weights "
                "(the production layout and size)"),
    dict(name="mnv2_timm_w100_97x131_b2", weights="w100_f16", n=2, hw=(97, 131), input_seed=2002,
         acts=["act.blocks.2", "act.blocks.3", "act.blocks.6", "act.pool"],
         covers="required (b): same weights as mnv2_timm_w100_224_f16 at a non-square odd size "
                "97x131 (H x W), batch 2: odd stride-2 padding, batching, global pool over 4x5"),
    dict(name="mnv2_tv_w035_80_f16", weights="tv035_f16", n=1, hw=(80, 80), input_seed=2003,
         acts=ALL_ACTS,
         covers="required (c): torchvision mobilenet_v2 state_dict names (features.*, classifier.1.*), "
                "width 0.35, 80x80 (odd 5x5 map into the stage-5 stride-2 conv), F16"),
    dict(name="mnv2_timm_w035_64x48_b2_f32", weights="w035_f32", n=2, hw=(64, 48), input_seed=2006,
         acts=ALL_ACTS,
         covers="required (d): F32-stored weights (timm mobilenetv2_035), non-square 64x48 "
                "(final map 2x2), batch 2"),
    dict(name="mnv2_timm_w035_33x47_b3_c7_bf16", weights="w035_bf16_c7", n=3, hw=(33, 47), input_seed=2005,
         acts=ALL_ACTS,
         covers="required (e) and (f): BF16-stored weights and a 7-class head (class count must be "
                "read from classifier.weight), odd tiny input 33x47 (final map 2x2), batch 3"),
]


def r4(x: float) -> float:
    return float(f"{x:.4g}")


def weights_path(out: Path, wid: str) -> Path:
    return out / WEIGHTS[wid]["home"] / "weights.safetensors"


def other_layout(layout: str) -> str:
    return "torchvision" if layout == "timm" else "timm"


def make_weights(out: Path, wid: str) -> dict:
    spec = WEIGHTS[wid]
    print(f"[weights {wid}] {spec['layout']} width {spec['width']} classes {len(spec['classes'])} "
          f"{spec['storage']} seed {spec['seed']}")
    sd = mv.generate_timm_weights(spec["width"], len(spec["classes"]), spec["seed"], spec["calib_sizes"])
    stored, exact = common.round_state_dict(sd, spec["storage"])
    file_sd = stored if spec["layout"] == "timm" else mv.rename_timm_to_tv(stored)
    meta = mv.metadata(spec["layout"], spec["width"], spec["classes"])
    path = weights_path(out, wid)
    common.save_safetensors(path, file_sd, meta)

    # Read the file back: same names/order/dtypes/values as the model's state_dict.
    back, back_meta = common.load_safetensors(path)
    ref_model = mv.load_model(spec["layout"], spec["width"], len(spec["classes"]), exact)
    ref_keys = list(ref_model.state_dict())
    assert set(back) == set(ref_keys), "file tensor names differ from the state_dict"
    for k, v in file_sd.items():
        assert back[k].dtype == v.dtype and torch.equal(back[k], v), k
    assert back_meta == meta, (back_meta, meta)
    nbt = [k for k in back if k.endswith("num_batches_tracked")]
    assert all(back[k].dtype == torch.int64 and back[k].shape == () for k in nbt)
    n_float = sum(v.numel() for v in back.values() if v.is_floating_point())
    info = dict(
        file=str(path.relative_to(out)), storage=spec["storage"], tensors=len(back),
        float_values=n_float, num_batches_tracked_tensors=len(nbt),
        subnormal_values=common.count_subnormal(back), bytes=path.stat().st_size,
        sha256=common.sha256(path), metadata=meta, seed=spec["seed"],
        calib_sizes=[list(s) for s in spec["calib_sizes"]],
    )
    print(f"  wrote {info['file']}: {len(back)} tensors ({len(nbt)} num_batches_tracked), "
          f"{info['bytes']} bytes, {info['subnormal_values']} subnormal values")
    return dict(spec=spec, exact=exact, info=info, file_tensors=back)


def run_case(out: Path, case: dict, w: dict) -> dict:
    spec = w["spec"]
    layout, width, nc = spec["layout"], spec["width"], len(spec["classes"])
    n, (h, wd) = case["n"], case["hw"]
    print(f"[case {case['name']}] {layout} width {width} input {n}x3x{h}x{wd}")
    x = common.make_images(case["input_seed"], n, h, wd)

    # PyTorch f32 forward of the model built from the file's tensors (widened to f32).
    file_f32 = {k: (v.float() if v.is_floating_point() else v) for k, v in w["file_tensors"].items()}
    model = mv.build_timm(width, nc) if layout == "timm" else mv.build_tv(width, nc)
    model.load_state_dict(file_f32, strict=True)
    model.eval()
    probe = common.Relu6Probe(model, mv.relu_group_timm if layout == "timm" else mv.relu_group_tv)
    acts32 = mv.forward(layout, model, x)
    relu = probe.fractions()
    probe.close()

    # Same values through the generator's own in-memory f32 copy: must be bit-identical.
    acts_mem = mv.forward(layout, mv.load_model(layout, width, nc, w["exact"]), x)
    assert all(torch.equal(acts_mem[k], acts32[k]) for k in acts32), "file round trip changed the result"

    # Sanity: the other library's model with the renamed weights (Appendix A aliases).
    other = mv.load_model(other_layout(layout), width, nc, w["exact"])
    acts_other = mv.forward(other_layout(layout), other, x)
    cross = {k: common.rel_diff(acts_other[k], acts32[k]) for k in acts32}
    worst = max(v[0] for v in cross.values())
    print(f"  timm vs torchvision, f32, same weights: max abs diff over all tensors {worst:.3g}; "
          f"output {cross['output'][0]:.3g}")
    assert max(v[1] for v in cross.values()) <= 1e-5, cross

    # The stored reference: float64 forward of exactly the stored values, rounded to f32.
    # (PyTorch's own f32 forward is reported against it as the f32 floor.)
    model64 = mv.load_model(layout, width, nc, w["exact"]).double()
    acts64 = mv.forward(layout, model64, x.double())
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
        "layout": layout,
        "width_mult": width,
        "num_classes": nc,
        "classes": spec["classes"],
        "input_shape": [n, 3, h, wd],
        "input_seed": case["input_seed"],
        "input": "synthetic 8-bit RGB (smooth colour field + stripes + noise), (x/255-mean)/std with "
                 "ImageNet mean/std, f32 NCHW",
        "weights": w["info"]["file"],
        "weights_shared": w["spec"]["home"] != case["name"],
        "weight_dtype": spec["storage"],
        "weight_seed": spec["seed"],
        "io": str(io_path.relative_to(out)),
        "io_sha256": common.sha256(io_path),
        "io_tensors": sorted(io),
        "tolerance": {"metric": common.TOLERANCE["metric"], "f32": common.TOLERANCE["f32"],
                      "applies_to": sorted(k for k in io if k != "input")},
        "argmax": am,
        "timm_vs_torchvision_max_abs_diff": {k: r4(v[0]) for k, v in cross.items()},
        "reference": "float64 forward of the stored weight values, rounded to f32",
        "pytorch_f32_rel_err": {k: r4(v[1]) for k, v in f32err.items()},
        "activation_stats": stats,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=common.FIXTURES, help="fixtures directory (default tests/fixtures)")
    args = ap.parse_args()
    common.check_versions(strict=True)
    common.setup_determinism()
    out = args.out.resolve()
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, out {out}")

    for width in sorted({spec["width"] for spec in WEIGHTS.values()} | {1.0}):
        mv.check_topology(width, 4)
    mv.check_topology(0.35, 7)
    print("topology check: timm/torchvision key order, alias table and shapes agree; "
          "widths share the 1.0 block structure")

    weights = {wid: make_weights(out, wid) for wid in WEIGHTS}
    entries = [run_case(out, c, weights[c["weights"]]) for c in CASES]
    by_file = {w["info"]["file"]: w["info"] for w in weights.values()}
    for e in entries:
        info = by_file[e["weights"]]
        e.update(weights_sha256=info["sha256"], weights_bytes=info["bytes"],
                 weights_subnormal_values=info["subnormal_values"], weights_metadata=info["metadata"])
    common.update_manifest(FAMILY, entries, out / "cases.json")

    dirs = {c["name"] for c in CASES}
    total = sum(common.dir_size(out / d) for d in dirs)
    for d in sorted(dirs):
        own = any(spec["home"] == d for spec in WEIGHTS.values())
        expected = {"io.safetensors"} | ({"weights.safetensors"} if own else set())
        found = {p.name for p in (out / d).iterdir()}
        if found != expected:
            print(f"WARNING: {d} holds unexpected files {sorted(found - expected)}")
    print(f"MobileNetV2 fixtures: {total} bytes ({total / 2**20:.2f} MiB) of {BUDGET_BYTES / 2**20:.0f} MiB budget")
    assert total <= BUDGET_BYTES, "over the MobileNetV2 fixture budget"
    return 0


if __name__ == "__main__":
    sys.exit(main())
