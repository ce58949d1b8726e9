#!/usr/bin/env python3
"""Development-time check of the Rust CLI on MobileViT against PyTorch, on fresh seeds and sizes.

Generates NEW weights for timm `mobilevit_xxs` / `mobilevit_xs` / `mobilevit_s` (4 classes;
seed from --seed or the clock, printed for reruns) with the requested storage dtypes
(metadata arch, classes, bn_eps, ln_eps, preprocess=zero_one), writes inputs (tensor `input`,
f32 NCHW in [0, 1], i.e. already preprocessed x/255) to a temporary directory, runs

    target/release/stairnet run --weights W --input X --output Y      [--arch A with --pass-arch]

(or `cargo run --release -q --bin stairnet --` when there is no release
binary, or --cli PATH), reads tensor `output` (f32 [N, 4]) from Y and compares it with the
reference = float64 forward of exactly the stored weight values:
pass if max|ours - ref| <= 1e-4 * max|ref| and the argmax of every item agrees.

Cases for every arch in --archs: 256x256 batch 1 (timm default size), 224x224 batch 2 (odd
7x7 stage-4 map: bilinear resize to 8x8 and back), 96x160 batch 1 (stage 4 is 3x5: both axes
odd); and for xxs also 96x128 batch 2 (stage 4 3x4: only H odd) and a seed-derived odd,
non-square size batch 2 (odd maps, hence resizes, at several stages). Weights: "calibrated"
("looks trained", as the committed fixtures; slower for s) or "splitmix" (the fixture rule of
mvit_s_64_gen with a fresh base seed; fast). Nothing is written inside the repository.

Examples:
    verify_cli_mobilevit.py --dry-run                     # PyTorch half only
    verify_cli_mobilevit.py --seed 42                     # full check, F32 and F16 weights
    verify_cli_mobilevit.py --archs xxs --dtypes F16 --only xxs_224_b2
    verify_cli_mobilevit.py --generator splitmix --archs s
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
import make_mobilevit as mv  # noqa: E402

CLASSES4 = mv.CLASSES4
ARCHS = {"xxs": "mobilevit_xxs", "xs": "mobilevit_xs", "s": "mobilevit_s"}


def odd_size(seed: int) -> tuple[int, int]:
    g = common.generator(seed ^ 0x5EED)
    h = 2 * int(torch.randint(40, 128, (), generator=g)) + 1   # 81 .. 255, odd
    w = 2 * int(torch.randint(40, 128, (), generator=g)) + 1
    if h == w:
        w += 2
    return h, w


def plan(seed: int, archs: list[str]) -> list[dict]:
    oh, ow = odd_size(seed)
    cases = []
    for j, a in enumerate(archs):
        base = seed + 100 * (j + 1)
        cases += [dict(name=f"{a}_256_b1", arch=a, n=1, hw=(256, 256), input_seed=base + 1),
                  dict(name=f"{a}_224_b2", arch=a, n=2, hw=(224, 224), input_seed=base + 2),
                  dict(name=f"{a}_96x160_b1", arch=a, n=1, hw=(96, 160), input_seed=base + 3)]
        if a == "xxs":
            cases += [dict(name="xxs_96x128_b2", arch=a, n=2, hw=(96, 128), input_seed=base + 4),
                      dict(name=f"xxs_{oh}x{ow}_b2", arch=a, n=2, hw=(oh, ow), input_seed=base + 5)]
    return cases


def cli_command(args, arch: str, w: Path, x: Path, y: Path) -> list[str]:
    if args.cli:
        base = [str(Path(args.cli))]
    elif (common.REPO_ROOT / "target" / "release" / "stairnet").exists():
        base = [str(common.REPO_ROOT / "target" / "release" / "stairnet")]
    else:
        base = ["cargo", "run", "--release", "-q", "--bin", "stairnet", "--"]
    cmd = base + ["run"]
    if args.pass_arch:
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


def make_weights(arch: str, seed: int, generator: str, sizes: list[tuple[int, int]]) -> dict:
    """float32 (calibrated) or already F16-exact (splitmix) timm state_dict."""
    if generator == "calibrated":
        return mv.generate_calibrated_weights(arch, len(CLASSES4), seed, sizes, calib_n=4, verbose=False)
    sd, _records = mv.generate_splitmix_weights(arch, len(CLASSES4), seed)
    return sd


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=None, help="base seed (default: from the clock, printed)")
    ap.add_argument("--archs", default="xxs,xs,s", help="comma list of xxs, xs, s (default all)")
    ap.add_argument("--dtypes", default="F32,F16", help="weight storage dtypes, comma list of F32,F16,BF16")
    ap.add_argument("--generator", choices=["calibrated", "splitmix"], default="calibrated",
                    help="weight generator (default calibrated; splitmix is faster)")
    ap.add_argument("--dry-run", action="store_true", help="generate files and references only; do not run the CLI")
    ap.add_argument("--pass-arch", action="store_true", help="pass --arch (default: the CLI reads metadata 'arch')")
    ap.add_argument("--cli", help="stairnet binary (default target/release/stairnet, else cargo run --release)")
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
    archs = [a.strip() for a in args.archs.split(",") if a.strip()]
    for a in archs:
        if a not in ARCHS:
            ap.error(f"unknown arch {a} (xxs, xs, s)")
    cases = plan(seed, archs)
    if args.only:
        cases = [c for c in cases if c["name"] in args.only]
        if not cases:
            ap.error("no case matches --only; cases: " + ", ".join(c["name"] for c in plan(seed, archs)))
    tmp = Path(tempfile.mkdtemp(prefix="stairnet-verify-mvit-"))
    print(f"seed {seed} (rerun: {Path(__file__).name} --seed {seed}); archs {archs}; dtypes {dtypes}; "
          f"generator {args.generator}; temp dir {tmp}")

    results = []
    try:
        weights = {}
        for j, a in enumerate(archs):
            mine = [c for c in cases if c["arch"] == a]
            if not mine:
                continue
            arch = ARCHS[a]
            wseed = seed + 7 * (j + 1)
            sizes = sorted({c["hw"] for c in mine})
            t0 = time.time()
            print(f"[weights {a}] {arch} {args.generator} seed {wseed}"
                  + (f", BN calibrated at {sizes}" if args.generator == "calibrated" else ""), end="", flush=True)
            sd = make_weights(arch, wseed, args.generator, sizes)
            print(f" ({time.time() - t0:.1f} s)")
            for dt in dtypes:
                stored, exact = common.round_state_dict(sd, dt)
                wpath = tmp / f"{a}_{dt.lower()}.safetensors"
                common.save_safetensors(wpath, stored, mv.metadata(arch, CLASSES4))
                weights[(a, dt)] = (wpath, exact)
        for case in cases:
            arch = ARCHS[case["arch"]]
            n, (h, w) = case["n"], case["hw"]
            x = common.make_images_zero_one(case["input_seed"], n, h, w)
            xpath = tmp / f"{case['name']}_input.safetensors"
            common.save_safetensors(xpath, {"input": x})
            for dt in dtypes:
                wpath, exact = weights[(case["arch"], dt)]
                ref = mv.forward(mv.load_model(arch, len(CLASSES4), exact).double(), x.double())["output"]
                t32 = mv.load_model(arch, len(CLASSES4), exact)(x).detach()
                _, torch_rel = common.rel_diff(t32, ref)
                ypath = tmp / f"{case['name']}_{dt.lower()}_output.safetensors"
                cmd = cli_command(args, arch, wpath, xpath, ypath)
                label = f"{case['name']:<18} {dt:<5}"
                res = dict(case=case["name"], arch=arch, dtype=dt, input_shape=[n, 3, h, w],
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
        args.json.write_text(json.dumps(dict(seed=seed, generator=args.generator, results=results), indent=2) + "\n")
    if args.dry_run:
        return 0
    n_fail = sum(r["status"] != "PASS" for r in results)
    print(f"{len(results) - n_fail}/{len(results)} passed (seed {seed})")
    return 1 if n_fail else 0


if __name__ == "__main__":
    sys.exit(main())
