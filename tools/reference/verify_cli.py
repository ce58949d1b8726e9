#!/usr/bin/env python3
"""Development-time check of the Rust CLI against PyTorch on fresh seeds and sizes.

Generates NEW "looks trained" MobileNetV2 weights (timm `mobilenetv2_*` and
torchvision `mobilenet_v2` layouts; seed from --seed or the clock), writes them
with the requested storage dtypes plus an input file (tensor `input`, f32 NCHW)
to a temporary directory, runs

    cargo run --release -q --bin stairnet -- \
        run [--arch A] --weights W --input X --output Y

reads tensor `output` (f32 [N, classes]) from Y and compares it with the
reference (float64 forward of exactly the stored weight values):
pass if max|ours - ref| / max|ref| <= 1e-4 and the argmax agrees.

Cases (per dtype): timm 224x224 batch 2, timm 160x160 batch 1, torchvision
224x224 batch 1, timm at a seed-derived odd, non-square size batch 2.
Nothing is written inside the repository.

Examples:
    verify_cli.py --dry-run                 # PyTorch half only: generate, print refs
    verify_cli.py --seed 42                 # full check, F32 and F16 weights
    verify_cli.py --dtypes F16 --no-arch    # rely on the file's "arch" metadata
    verify_cli.py --cli target/release/stairnet   # prebuilt binary instead of cargo run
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
import mobilenetv2 as mv  # noqa: E402

CLASSES4 = ["LG", "LG-IS", "IS", "IS-LG"]


def odd_size(seed: int) -> tuple[int, int]:
    g = common.generator(seed ^ 0x5EED)
    h = 2 * int(torch.randint(40, 128, (), generator=g)) + 1   # 81 .. 255, odd
    w = 2 * int(torch.randint(40, 128, (), generator=g)) + 1
    if h == w:
        w += 2
    return h, w


def plan(seed: int) -> tuple[list[dict], list[dict]]:
    oh, ow = odd_size(seed)
    weight_sets = [
        dict(id="timm", layout="timm", seed=seed, calib=[(224, 224), (160, 160), (oh, ow)]),
        dict(id="tv", layout="torchvision", seed=seed + 1, calib=[(224, 224)]),
    ]
    cases = [
        dict(name="timm_224_b2", weights="timm", n=2, hw=(224, 224), input_seed=seed + 10),
        dict(name="timm_160_b1", weights="timm", n=1, hw=(160, 160), input_seed=seed + 11),
        dict(name="tv_224_b1", weights="tv", n=1, hw=(224, 224), input_seed=seed + 12),
        dict(name=f"timm_{oh}x{ow}_b2", weights="timm", n=2, hw=(oh, ow), input_seed=seed + 13),
    ]
    return weight_sets, cases


def cli_command(args, arch: str | None, w: Path, x: Path, y: Path) -> list[str]:
    if args.cli:
        base = [str(Path(args.cli))]
    else:
        base = ["cargo", "run", "--release", "-q", "--bin", "stairnet", "--"]
    cmd = base + ["run"]
    if arch is not None:
        cmd += ["--arch", arch]
    return cmd + ["--weights", str(w), "--input", str(x), "--output", str(y)]


def read_output(path: Path) -> tuple[torch.Tensor | None, str]:
    if not path.exists():
        return None, "no output file written"
    try:
        t, _ = common.load_safetensors(path)
    except Exception as e:  # noqa: BLE001 - report whatever the file problem is
        return None, f"unreadable output: {e}"
    if "output" not in t:
        return None, f"no tensor 'output' (has {sorted(t)})"
    return t["output"], ""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=None, help="base seed (default: from the clock, printed)")
    ap.add_argument("--width", type=float, default=1.0, help="width multiplier (default 1.0)")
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
    weight_sets, cases = plan(seed)
    if args.only:
        cases = [c for c in cases if c["name"] in args.only]
        if not cases:
            ap.error("no case matches --only")
    tmp = Path(tempfile.mkdtemp(prefix="stairnet-verify-"))
    print(f"seed {seed} (rerun: {Path(__file__).name} --seed {seed}); width {args.width}; "
          f"dtypes {dtypes}; temp dir {tmp}")

    results = []
    try:
        gen = {}
        for ws in weight_sets:
            if not any(c["weights"] == ws["id"] for c in cases):
                continue
            print(f"[weights {ws['id']}] {ws['layout']} seed {ws['seed']} calibrated at {ws['calib']}")
            gen[ws["id"]] = mv.generate_timm_weights(args.width, len(classes), ws["seed"], ws["calib"], calib_n=4)
        for dt in dtypes:
            for ws in weight_sets:
                if ws["id"] not in gen:
                    continue
                stored, exact = common.round_state_dict(gen[ws["id"]], dt)
                file_sd = stored if ws["layout"] == "timm" else mv.rename_timm_to_tv(stored)
                wpath = tmp / f"{ws['id']}_{dt.lower()}.safetensors"
                common.save_safetensors(wpath, file_sd, mv.metadata(ws["layout"], args.width, classes))
                ws[f"path_{dt}"], ws[f"exact_{dt}"] = wpath, exact
            for case in cases:
                ws = next(w for w in weight_sets if w["id"] == case["weights"])
                n, (h, w) = case["n"], case["hw"]
                x = common.make_images(case["input_seed"], n, h, w)
                xpath = tmp / f"{case['name']}_input.safetensors"
                common.save_safetensors(xpath, {"input": x})
                m64 = mv.load_model(ws["layout"], args.width, len(classes), ws[f"exact_{dt}"]).double()
                ref = mv.forward(ws["layout"], m64, x.double())["output"]
                m32 = mv.load_model(ws["layout"], args.width, len(classes), ws[f"exact_{dt}"])
                t32 = mv.forward(ws["layout"], m32, x)["output"]
                _, torch_rel = common.rel_diff(t32, ref)
                arch = None if args.no_arch else mv.metadata(ws["layout"], args.width, classes)["arch"]
                ypath = tmp / f"{case['name']}_{dt.lower()}_output.safetensors"
                cmd = cli_command(args, arch, ws[f"path_{dt}"], xpath, ypath)
                label = f"{case['name']:<18} {dt:<5}"
                res = dict(case=case["name"], dtype=dt, layout=ws["layout"], input_shape=[n, 3, h, w],
                           ref_argmax=ref.argmax(1).tolist(), torch_f32_rel=torch_rel)
                if args.dry_run:
                    print(f"  {label} ref logits {[[round(v, 4) for v in r] for r in ref.tolist()]} "
                          f"argmax {res['ref_argmax']} (PyTorch f32 rel err {torch_rel:.2g})")
                    print(f"    would run: {shlex.join(cmd)}")
                    res["status"] = "dry-run"
                    results.append(res)
                    continue
                t0 = time.time()
                try:
                    p = subprocess.run(cmd, cwd=common.REPO_ROOT, capture_output=True, text=True,
                                       timeout=args.timeout)
                    rc, err = p.returncode, p.stderr
                except (OSError, subprocess.TimeoutExpired) as e:
                    rc, err = -1, str(e)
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
        args.json.write_text(json.dumps(dict(seed=seed, width=args.width, results=results), indent=2) + "\n")
    if args.dry_run:
        return 0
    n_fail = sum(r["status"] != "PASS" for r in results)
    print(f"{len(results) - n_fail}/{len(results)} passed (seed {seed})")
    return 1 if n_fail else 0


if __name__ == "__main__":
    sys.exit(main())
