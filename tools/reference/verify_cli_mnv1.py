#!/usr/bin/env python3
"""Development-time check of the Rust CLI against PyTorch for MobileNetV1 (mobilenetv1_025).

The MobileNetV1 counterpart of verify_cli.py (whose CLI plumbing it reuses): generates
NEW "looks trained" weights for timm `_gen_mobilenet_v1(variant, --width, num_classes)`
(seed from --seed or the clock; make_mobilenetv1.generate_weights), writes them with the
requested storage dtypes plus input files (tensor `input`, f32 NCHW) to a temporary
directory, runs

    stairnet run [--arch mobilenetv1_025] --weights W --input X --output Y

and compares tensor `output` with the reference (float64 forward of exactly the stored
values): pass if max|ours - ref| / max|ref| <= 1e-4 and the argmax agrees. It also runs
`stairnet info --json` on each weight file and checks params, params + BN stats and MACs
at 96x96 against timm (for width 0.25 and 4 classes: 214,100 / 219,572 / 7,490,176).

Cases (per dtype): 96x96 batch 2, 224x224 batch 1, 128x160 batch 2, and a seed-derived
odd non-square size batch 2. Nothing is written inside the repository.

Examples:
    verify_cli_mnv1.py --dry-run
    verify_cli_mnv1.py --seed 42 --cli target/release/stairnet
    verify_cli_mnv1.py --dtypes F16,BF16 --no-arch --width 0.5 --classes 7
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

import torch  # noqa: E402

import common  # noqa: E402
import make_mobilenetv1 as mv1  # noqa: E402
from verify_cli import cli_command, odd_size, read_output  # noqa: E402

CLASSES4 = ["LG", "LG-IS", "IS", "IS-LG"]


def plan(seed: int) -> tuple[list[tuple[int, int]], list[dict]]:
    oh, ow = odd_size(seed)
    cases = [
        dict(name="96_b2", n=2, hw=(96, 96), input_seed=seed + 10),
        dict(name="224_b1", n=1, hw=(224, 224), input_seed=seed + 11),
        dict(name="128x160_b2", n=2, hw=(128, 160), input_seed=seed + 12),
        dict(name=f"{oh}x{ow}_b2", n=2, hw=(oh, ow), input_seed=seed + 13),
    ]
    calib = [(96, 96), (224, 224), (oh, ow)]
    return calib, cases


def run(cmd: list[str], timeout: float) -> tuple[int, str, str]:
    try:
        p = subprocess.run(cmd, cwd=common.REPO_ROOT, capture_output=True, text=True, timeout=timeout)
        return p.returncode, p.stdout, p.stderr
    except (OSError, subprocess.TimeoutExpired) as e:
        return -1, "", str(e)


def check_info(args, wpath: Path, width: float, nc: int) -> dict:
    """`stairnet info --json` vs timm's parameter/BN-stat counts and hooked MACs at 96x96."""
    counts = mv1.check_topology(width, nc)
    want = dict(params=counts["params"], params_with_bn_stats=counts["params"] + counts["bn_running_stats"],
                macs=mv1.macs(width, nc, 96, 96), input_size=[96, 96], preprocess="imagenet")
    run_cmd = cli_command(args, None, wpath, wpath, wpath)  # [...binary or cargo..., "run", 6 args]
    cmd = run_cmd[:-7] + ["info", "--weights", str(wpath), "--json"]
    if args.dry_run:
        print(f"  info: timm {want}\n    would run: {shlex.join(cmd)}")
        return dict(status="dry-run", want=want)
    rc, out, err = run(cmd, args.timeout)
    if rc != 0:
        print(f"  info FAIL: exit {rc}: {err.strip()[:2000]}")
        return dict(status="FAIL", reason=f"exit {rc}")
    got = json.loads(out)
    got = {k: got.get(k) for k in want}
    ok = got == want
    print(f"  info {'PASS' if ok else 'FAIL'}: params {got['params']:,}, with BN stats "
          f"{got['params_with_bn_stats']:,}, MACs {got['macs']:,} at {got['input_size']}, preprocess "
          f"{got['preprocess']} (timm: {want['params']:,} / {want['params_with_bn_stats']:,} / {want['macs']:,})")
    return dict(status="PASS" if ok else "FAIL", got=got, want=want)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=None, help="base seed (default: from the clock, printed)")
    ap.add_argument("--width", type=float, default=0.25, help="channel multiplier (default 0.25)")
    ap.add_argument("--classes", type=int, default=4, help="number of classes (default 4)")
    ap.add_argument("--dtypes", default="F32,F16", help="weight storage dtypes, comma list of F32,F16,BF16")
    ap.add_argument("--dry-run", action="store_true", help="generate files and references only; do not run the CLI")
    ap.add_argument("--no-arch", action="store_true", help="omit --arch (the CLI must read metadata 'arch')")
    ap.add_argument("--cli", help="path of a prebuilt stairnet binary (default: cargo run --release)")
    ap.add_argument("--only", action="append", help="run only the named case(s)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary directory")
    ap.add_argument("--tol", type=float, default=common.TOLERANCE["f32"], help="relative tolerance (default 1e-4)")
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per CLI run (includes a first build)")
    ap.add_argument("--json", type=Path, help="also write the results as JSON here")
    args = ap.parse_args()

    common.check_versions(strict=False)
    common.setup_determinism()
    seed = args.seed if args.seed is not None else int(time.time()) % 1_000_000_000
    dtypes = [d.strip().upper() for d in args.dtypes.split(",") if d.strip()]
    for d in dtypes:
        if d not in common.STORAGE_DTYPES:
            ap.error(f"unknown dtype {d}")
    classes = CLASSES4 if args.classes == 4 else [f"class{i}" for i in range(args.classes)]
    nc = len(classes)
    calib, cases = plan(seed)
    if args.only:
        cases = [c for c in cases if c["name"] in args.only]
        if not cases:
            ap.error("no case matches --only")
    tmp = Path(tempfile.mkdtemp(prefix="stairnet-verify-mnv1-"))
    print(f"seed {seed} (rerun: {Path(__file__).name} --seed {seed}); width {args.width}; classes {nc}; "
          f"dtypes {dtypes}; temp dir {tmp}")

    results, infos = [], []
    try:
        print(f"[weights] timm _gen_mobilenet_v1 width {args.width} seed {seed} calibrated at {calib}")
        sd = mv1.generate_weights(args.width, nc, seed, calib, calib_n=4)
        meta = mv1.metadata(args.width, classes)
        for dt in dtypes:
            stored, exact = common.round_state_dict(sd, dt)
            wpath = tmp / f"mnv1_{dt.lower()}.safetensors"
            common.save_safetensors(wpath, stored, meta)
            print(f"[{dt}] {wpath.name} ({wpath.stat().st_size} bytes)")
            infos.append(dict(dtype=dt, **check_info(args, wpath, args.width, nc)))
            m64 = mv1.load_model(args.width, nc, exact).double()
            m32 = mv1.load_model(args.width, nc, exact)
            for case in cases:
                n, (h, w) = case["n"], case["hw"]
                x = common.make_images(case["input_seed"], n, h, w)
                xpath = tmp / f"{case['name']}_input.safetensors"
                common.save_safetensors(xpath, {"input": x})
                ref = mv1.forward(m64, x.double())["output"]
                _, torch_rel = common.rel_diff(mv1.forward(m32, x)["output"], ref)
                arch = None if args.no_arch else meta["arch"]
                ypath = tmp / f"{case['name']}_{dt.lower()}_output.safetensors"
                cmd = cli_command(args, arch, wpath, xpath, ypath)
                label = f"{case['name']:<14} {dt:<5}"
                res = dict(case=case["name"], dtype=dt, input_shape=[n, 3, h, w],
                           ref_argmax=ref.argmax(1).tolist(), torch_f32_rel=torch_rel)
                if args.dry_run:
                    print(f"  {label} ref logits {[[round(v, 4) for v in r] for r in ref.tolist()]} "
                          f"argmax {res['ref_argmax']} (PyTorch f32 rel err {torch_rel:.2g})")
                    print(f"    would run: {shlex.join(cmd)}")
                    res["status"] = "dry-run"
                    results.append(res)
                    continue
                t0 = time.time()
                rc, _out, err = run(cmd, args.timeout)
                res["seconds"] = round(time.time() - t0, 2)
                out, why = read_output(ypath) if rc == 0 else (None, f"exit status {rc}")
                if out is None:
                    res.update(status="FAIL", reason=why)
                    print(f"  {label} FAIL: {why}\n    command: {shlex.join(cmd)}")
                    if err.strip():
                        print("    stderr: " + err.strip().replace("\n", "\n            ")[:4000])
                elif out.dtype != torch.float32 or list(out.shape) != list(ref.shape):
                    res.update(status="FAIL", reason=f"output {out.dtype} {list(out.shape)}, expected "
                                                     f"float32 {list(ref.shape)}")
                    print(f"  {label} FAIL: {res['reason']}")
                else:
                    finite = bool(torch.isfinite(out).all())
                    absd, rel = common.rel_diff(out, ref) if finite else (float("inf"), float("inf"))
                    am = out.argmax(1).tolist() if finite else None
                    ok = finite and rel <= args.tol and am == res["ref_argmax"]
                    res.update(status="PASS" if ok else "FAIL", max_abs=absd, rel=rel, argmax=am)
                    print(f"  {label} {'PASS' if ok else 'FAIL'}  max abs {absd:.3g}  rel {rel:.3g} "
                          f"(tol {args.tol:g}; PyTorch f32 {torch_rel:.2g})  argmax {am} vs ref "
                          f"{res['ref_argmax']}  {res['seconds']} s")
                results.append(res)
    finally:
        if args.keep or args.dry_run:
            print(f"files kept in {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)

    if args.json:
        args.json.write_text(json.dumps(dict(seed=seed, width=args.width, classes=nc, info=infos,
                                             results=results), indent=2) + "\n")
    if args.dry_run:
        return 0
    n_fail = sum(r["status"] != "PASS" for r in results + infos)
    print(f"{len(results) - sum(r['status'] != 'PASS' for r in results)}/{len(results)} runs and "
          f"{len(infos) - sum(r['status'] != 'PASS' for r in infos)}/{len(infos)} info checks passed (seed {seed})")
    return 1 if n_fail else 0


if __name__ == "__main__":
    sys.exit(main())
