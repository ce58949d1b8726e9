#!/usr/bin/env python3
"""Development-time check of the Rust CLI's quantized inference against qref.py.

Quantizes fresh models with make_quantized's functions (QUANTIZED.md v1) into a temporary
directory, then for each case runs

    target/release/stairnet run --weights Q --input X --output Y

and compares tensor `output` of Y (f32 [N, classes]) with qref's:
  int8, int16x8   bit-exact dequantized logits expected; mismatches are reported in LSB of
                  the classifier output scale (and `output_q` is compared too when the CLI
                  writes it);
  dynamic-int8    max|ours - ref| / max|ref| <= 0.1 and the same argmax (see README:
                  on-the-fly input quantization makes the end-to-end result discontinuous).

Models: MobileNetV2-1.0 from tests/fixtures/mnv2_timm_w100_224_f16/weights.safetensors
(calibrated on 4 fresh 224x224 images) and MobileNetV1-0.25 with NEW "looks trained" weights
(make_mobilenetv1.generate_weights, seed from --seed or the clock; 8 fresh 96x96 calibration
images). Held-out inputs use other seeds. `--fixtures` also runs the committed q_* cases.
Nothing is written inside the repository.

Examples:
    verify_cli_quant.py --dry-run                 # Python half only: quantize, run qref, print
    verify_cli_quant.py --seed 42                 # full check with target/release/stairnet
    verify_cli_quant.py --formats int8 --fixtures --cli path/to/stairnet
    verify_cli_quant.py --rounding single         # files marked stairnet.rounding=single
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import common  # noqa: E402
import make_mobilenetv1 as mv1  # noqa: E402
import make_quantized as mq  # noqa: E402
import qref  # noqa: E402
from verify_cli import odd_size  # noqa: E402

CLASSES4 = ["LG", "LG-IS", "IS", "IS-LG"]
MNV2_SOURCE = "mnv2_timm_w100_224_f16/weights.safetensors"
FORMAT_TAG = {"int8": "int8", "int16x8": "int16x8", "dynamic-int8": "dyn"}


def plan(seed: int) -> tuple[list[dict], list[dict]]:
    oh, ow = odd_size(seed)
    models = [
        dict(id="mnv2_100", calib=dict(seed=seed + 1, n=4, hw=(224, 224))),
        dict(id="mnv1_025", weight_seed=seed, calib=dict(seed=seed + 3, n=8, hw=(96, 96))),
    ]
    cases = []
    for fmt in mq.FORMATS:
        tag = FORMAT_TAG[fmt]
        b = 1 if fmt == "dynamic-int8" else 2  # per-image on-the-fly scales: keep batch 1 unambiguous
        cases += [
            dict(name=f"mnv2_100_224_b{b}_{tag}", model="mnv2_100", fmt=fmt, n=b, hw=(224, 224), input_seed=seed + 10),
            dict(name=f"mnv2_100_{oh}x{ow}_b1_{tag}", model="mnv2_100", fmt=fmt, n=1, hw=(oh, ow),
                 input_seed=seed + 11),
            dict(name=f"mnv1_025_96_b{b}_{tag}", model="mnv1_025", fmt=fmt, n=b, hw=(96, 96), input_seed=seed + 12),
            dict(name=f"mnv1_025_{oh}x{ow}_b1_{tag}", model="mnv1_025", fmt=fmt, n=1, hw=(oh, ow),
                 input_seed=seed + 13),
        ]
    return models, cases


def make_model(spec: dict, verbose: bool = True) -> dict:
    if spec["id"] == "mnv2_100":
        src = mq.load_source(common.FIXTURES / MNV2_SOURCE)
        src["source"] = f"tests/fixtures/{MNV2_SOURCE}"
    else:
        sd = mv1.generate_weights(0.25, len(CLASSES4), spec["weight_seed"], [spec["calib"]["hw"]], verbose=verbose)
        meta = mv1.metadata(0.25, CLASSES4)
        src = mq.prepare_float("mnv1", 0.25, len(CLASSES4), sd, meta,
                               source=f"verify_cli_quant generated mobilenetv1_025 seed {spec['weight_seed']}",
                               sha="-")
    c = spec["calib"]
    x_cal = common.make_images(c["seed"], c["n"], *c["hw"]).to(torch.float16).float().numpy()
    src["ranges"] = mq.calibrate(src, x_cal)
    src["calib_n"] = c["n"]
    return src


def cli_command(args, w: Path, x: Path, y: Path) -> list[str]:
    if args.cargo:
        base = ["cargo", "run", "--release", "-q", "--bin", "stairnet", "--"]
    else:
        base = [str(args.cli)]
    return base + ["run", "--weights", str(w), "--input", str(x), "--output", str(y)]


def read_outputs(path: Path) -> tuple[dict | None, str]:
    if not path.exists():
        return None, "no output file written"
    try:
        t, _ = qref.read_safetensors(path)
    except Exception as e:  # noqa: BLE001 - report whatever the file problem is
        return None, f"unreadable output: {e}"
    if "output" not in t:
        return None, f"no tensor 'output' (has {sorted(t)})"
    return t, ""


def compare(fmt: str, got: dict, ref: dict, out_scale: float | None) -> dict:
    """Result fields and PASS/FAIL for one case."""
    y, r = got["output"], ref["output"]
    if y.dtype != np.float32 or y.shape != r.shape:
        return dict(status="FAIL", reason=f"output {y.dtype} {list(y.shape)}, expected float32 {list(r.shape)}")
    if not np.isfinite(y).all():
        return dict(status="FAIL", reason="non-finite output")
    am, ram = y.argmax(1).tolist(), r.argmax(1).tolist()
    res = dict(argmax=am, ref_argmax=ram)
    if fmt == "dynamic-int8":
        rel = float(np.abs(y.astype(np.float64) - r).max() / np.abs(r).max())
        res.update(rel=rel, status="PASS" if rel <= mq.DYNAMIC_TOL and am == ram else "FAIL")
        return res
    same = y.view(np.uint32) == r.view(np.uint32)
    lsb = np.abs(y.astype(np.float64) - r.astype(np.float64)) / out_scale
    res.update(mismatches=int((~same).sum()), of=int(same.size), max_lsb=float(lsb.max()))
    ok = bool(same.all())
    if "output_q" in got:
        q = got["output_q"].astype(np.int64)
        if q.shape != ref["output_q"].shape:
            ok = False
            res["output_q"] = f"shape {list(q.shape)}"
        else:
            dq = np.abs(q - ref["output_q"].astype(np.int64))
            res["output_q_mismatches"] = int((dq > 0).sum())
            res["output_q_max_lsb"] = int(dq.max())
            ok = ok and not dq.any()
    res["status"] = "PASS" if ok else "FAIL"
    return res


def describe(res: dict) -> str:
    if "reason" in res:
        return res["reason"]
    if "rel" in res:
        return f"rel {res['rel']:.3g} (tol {mq.DYNAMIC_TOL:g})  argmax {res['argmax']} vs {res['ref_argmax']}"
    s = f"{res['mismatches']}/{res['of']} logits differ, max {res['max_lsb']:.3g} LSB"
    if "output_q_mismatches" in res:
        s += f"; output_q {res['output_q_mismatches']} differ (max {res['output_q_max_lsb']} LSB)"
    return s + f"  argmax {res['argmax']} vs {res['ref_argmax']}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=None, help="base seed (default: from the clock, printed)")
    ap.add_argument("--formats", default="int8,int16x8,dynamic-int8", help="comma list of formats")
    ap.add_argument("--rounding", choices=["double", "single"], default="double")
    ap.add_argument("--dry-run", action="store_true", help="quantize and run qref only; do not run the CLI")
    ap.add_argument("--cli", type=Path, default=common.REPO_ROOT / "target" / "release" / "stairnet",
                    help="stairnet binary (default target/release/stairnet)")
    ap.add_argument("--cargo", action="store_true", help="use `cargo run --release` instead of --cli")
    ap.add_argument("--fixtures", action="store_true", help="also run the committed tests/fixtures/q_* cases")
    ap.add_argument("--only", action="append", help="run only the named case(s)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary directory")
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per CLI run")
    ap.add_argument("--json", type=Path, help="also write the results as JSON here")
    args = ap.parse_args()

    common.check_versions(strict=False)
    common.setup_determinism()
    qref.selftest()
    seed = args.seed if args.seed is not None else int(time.time()) % 1_000_000_000
    formats = [f.strip() for f in args.formats.split(",") if f.strip()]
    for f in formats:
        if f not in mq.FORMATS:
            ap.error(f"unknown format {f} (known: {', '.join(mq.FORMATS)})")
    if not args.dry_run and not args.cargo and not args.cli.exists():
        print(f"verify_cli_quant: no CLI at {args.cli} (build it with `cargo build --release`, pass --cli, "
              "or use --cargo / --dry-run)", file=sys.stderr)
        return 2
    models, cases = plan(seed)
    cases = [c for c in cases if c["fmt"] in formats]
    if args.only:
        cases = [c for c in cases if c["name"] in args.only]
    tmp = Path(tempfile.mkdtemp(prefix="stairnet-verify-quant-"))
    print(f"seed {seed} (rerun: {Path(__file__).name} --seed {seed}); formats {formats}; rounding "
          f"{args.rounding}; temp dir {tmp}")

    jobs = []  # (label, fmt, weights path, input array, reference dict, classifier output scale)
    results = []
    try:
        built = {}
        for spec in models:
            if not any(c["model"] == spec["id"] for c in cases):
                continue
            t0 = time.time()
            print(f"[model {spec['id']}] calibrating on {spec['calib']}")
            built[spec["id"]] = make_model(spec)
            print(f"  {len(built[spec['id']]['ranges'])} ranges, {time.time() - t0:.1f} s")
        qfiles = {}
        for case in cases:
            src = built[case["model"]]
            key = (case["model"], case["fmt"])
            if key not in qfiles:
                t, meta = mq.quantize(src, case["fmt"], src["ranges"] if case["fmt"] != "dynamic-int8" else None,
                                      rounding=args.rounding, samples=src["calib_n"])
                wpath = tmp / f"{case['model']}_{FORMAT_TAG[case['fmt']]}.safetensors"
                qfiles[key] = (wpath, mq.save_qfile(wpath, t, meta))
            wpath, qm = qfiles[key]
            x = mq.images(case["input_seed"], case["n"], case["hw"])
            t0 = time.time()
            ref = qref.run(qm, x)
            yf = mq.float_logits(src, x)
            scale = None if case["fmt"] == "dynamic-int8" else qm.act("classifier").scale
            print(f"  {case['name']:<30} qref {time.time() - t0:.1f} s; argmax {ref['output'].argmax(1).tolist()} "
                  f"(float {yf.argmax(1).tolist()}), SQNR vs float {mq.sqnr_db(ref['output'], yf):.1f} dB")
            jobs.append((case["name"], case["fmt"], wpath, x, ref, scale))
        if args.fixtures:
            manifest = json.loads((common.FIXTURES / "cases.json").read_text())
            for c in manifest["cases"]:
                if c["family"] != mq.FAMILY or c["format"] not in formats:
                    continue
                if args.only and c["name"] not in args.only and f"fixture:{c['name']}" not in args.only:
                    continue
                io, _ = qref.read_safetensors(common.FIXTURES / c["io"])
                wpath = common.FIXTURES / c["weights"]
                qm = qref.load_qfile(wpath)
                ref = {"output": io["output"]}
                if "output_q" in io:
                    ref["output_q"] = io["output_q"]
                again = qref.run(qm, io["input"])
                assert np.array_equal(again["output"], io["output"]), f"{c['name']}: qref no longer reproduces io"
                scale = None if c["format"] == "dynamic-int8" else qm.act("classifier").scale
                jobs.append((f"fixture:{c['name']}", c["format"], wpath, io["input"], ref, scale))

        for label, fmt, wpath, x, ref, scale in jobs:
            xpath = tmp / f"{label.replace(':', '_')}_input.safetensors"
            common.save_safetensors(xpath, {"input": torch.from_numpy(np.ascontiguousarray(x))})
            ypath = tmp / f"{label.replace(':', '_')}_output.safetensors"
            cmd = cli_command(args, wpath, xpath, ypath)
            res = dict(case=label, format=fmt, input_shape=list(x.shape))
            if args.dry_run:
                print(f"  {label:<38} would run: {shlex.join(cmd)}")
                res["status"] = "dry-run"
                results.append(res)
                continue
            t0 = time.time()
            try:
                p = subprocess.run(cmd, cwd=common.REPO_ROOT, capture_output=True, text=True, timeout=args.timeout)
                rc, err = p.returncode, p.stderr
            except (OSError, subprocess.TimeoutExpired) as e:
                rc, err = -1, str(e)
            res["seconds"] = round(time.time() - t0, 2)
            got, why = read_outputs(ypath) if rc == 0 else (None, f"exit status {rc}")
            if got is None:
                res.update(status="FAIL", reason=why)
                print(f"  {label:<38} FAIL: {why}\n    command: {shlex.join(cmd)}")
                if err.strip():
                    print("    stderr: " + err.strip().replace("\n", "\n            ")[:4000])
            else:
                res.update(compare(fmt, got, ref, scale))
                print(f"  {label:<38} {res['status']}  {describe(res)}  {res['seconds']} s")
            results.append(res)
    finally:
        if args.keep or args.dry_run:
            print(f"files kept in {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)

    if args.json:
        args.json.write_text(json.dumps(dict(seed=seed, rounding=args.rounding, results=results), indent=2) + "\n")
    if args.dry_run:
        return 0
    n_fail = sum(r["status"] != "PASS" for r in results)
    print(f"{len(results) - n_fail}/{len(results)} passed (seed {seed})")
    return 1 if n_fail else 0


if __name__ == "__main__":
    sys.exit(main())
