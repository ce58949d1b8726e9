#!/usr/bin/env python3
"""stairnet vs ONNX Runtime vs LiteRT (XNNPACK): same weights, same input, interleaved rounds.

What it does, in order:
  1. loads the weight file (default: the F16 MobileNetV2 fixture) into timm `--arch`,
     computes the PyTorch f32 logits on the `stairnet bench` input;
  2. exports ONNX (opset 18, static 1x3xSxS), checks ONNX Runtime against PyTorch;
  3. converts to a float32 .tflite with litert-torch (to_tflite.py, NHWC IO), checks
     LiteRT against PyTorch (skipped with the reason when conversion fails);
  4. checks `stairnet run` against PyTorch on the same input;
  5. times, for each round and each thread count, one fresh process per engine
     (`stairnet bench --json`, and a Python worker for ORT / LiteRT), rotating the engine
     order every round so machine noise hits all engines alike;
  6. prints a Markdown table and writes it between the markers in BENCHMARKS.md.

Relative error metric everywhere: max|engine - torch| / max|torch| (must be <= 1e-4).

Usage (normally through run.sh, which also builds stairnet):
  compare.py --stairnet target/release/stairnet [--weights W] [--arch A] [--input-size S]
             [--threads 1,2] [--rounds 5] [--runs 100] [--warmup 10] [--engines stairnet,ort,litert]
             [--benchmarks-md BENCHMARKS.md | --no-write] [--commit DESC]
Internal: compare.py worker --engine ort|litert --model P --threads T --runs R --warmup W --input-size S
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import re
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))
os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import peer_models  # noqa: E402  (numpy/torch imported lazily inside)

# Weight file used when --weights is not given (fixtures of the repo), per arch.
DEFAULT_WEIGHTS = {
    "mobilenetv2_100": REPO / "tests" / "fixtures" / "mnv2_timm_w100_224_f16" / "weights.safetensors",
    "mobilenetv1_025": REPO / "tests" / "fixtures" / "mnv1_timm_w025_96_f16" / "weights.safetensors",
}
MAX_REL = 1e-4


def markers(arch: str, size: int) -> tuple[str, str]:
    """One BENCHMARKS.md section per (arch, input size)."""
    key = f"{arch}@{size}"
    return (f"<!-- peers:begin {key} (written by tools/peers/compare.py; edit outside these markers) -->",
            f"<!-- peers:end {key} -->")
ENGINE_LABEL = {"stairnet": "stairnet", "ort": "ONNX Runtime (CPU EP)", "litert": "LiteRT (XNNPACK)"}
CPU_FLAGS = ["avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512vl", "avx512_vnni", "avx_vnni",
             "avx512_bf16", "avx512_fp16", "amx_tile", "amx_bf16", "amx_int8"]


# --------------------------------------------------------------------------- timing worker
def peak_rss_bytes() -> int | None:
    """VmHWM of this process, as `stairnet bench` reports it. (Not getrusage's ru_maxrss: Linux
    carries that across execve, so a worker spawned by the torch-laden parent would report the
    parent's peak.)"""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def worker(a) -> int:
    """Time one engine in this (torch-free) process; print one JSON object."""
    import numpy as np

    s = a.input_size
    x = peer_models.bench_input(s, s)
    rss_imports = None
    if a.engine == "ort":
        import onnxruntime as ort

        rss_imports = peak_rss_bytes()
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.intra_op_num_threads = a.threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        t0 = time.perf_counter()
        sess = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
        startup = time.perf_counter() - t0
        feed = {sess.get_inputs()[0].name: x}

        def step():
            return sess.run(None, feed)[0]
    elif a.engine == "litert":
        from ai_edge_litert.interpreter import Interpreter

        rss_imports = peak_rss_bytes()
        t0 = time.perf_counter()
        it = Interpreter(model_path=a.model, num_threads=a.threads)
        it.allocate_tensors()
        startup = time.perf_counter() - t0
        inp, outp = it.get_input_details()[0], it.get_output_details()[0]
        if list(inp["shape"]) == [1, s, s, 3]:
            x = np.ascontiguousarray(x.transpose(0, 2, 3, 1))
        idx_in, idx_out = inp["index"], outp["index"]

        def step():
            it.set_tensor(idx_in, x)
            it.invoke()
            return it.get_tensor(idx_out)
    else:
        raise SystemExit(f"unknown engine {a.engine}")
    for _ in range(a.warmup):
        y = step()
    times = []
    for _ in range(a.runs):
        t = time.perf_counter()
        y = step()
        times.append((time.perf_counter() - t) * 1e3)
    times.sort()
    print(json.dumps({"engine": a.engine, "threads": a.threads, "median_ms": times[len(times) // 2],
                      "min_ms": times[0], "p90_ms": times[min(len(times) * 9 // 10, len(times) - 1)],
                      "runs": a.runs, "startup_ms": startup * 1e3, "peak_rss_bytes": peak_rss_bytes(),
                      "rss_after_imports_bytes": rss_imports, "out_checksum": float(np.asarray(y).sum())}))
    return 0


# --------------------------------------------------------------------------- helpers
def sh(cmd: list[str], **kw) -> str:
    return subprocess.run(cmd, check=True, capture_output=True, text=True, **kw).stdout


def try_sh(cmd: list[str]) -> str:
    try:
        return sh(cmd).strip()
    except (OSError, subprocess.CalledProcessError) as e:
        return f"n/a ({e.__class__.__name__})"


def rel_err(y, ref) -> float:
    import numpy as np

    y, ref = np.asarray(y, dtype=np.float64), np.asarray(ref, dtype=np.float64)
    if y.shape != ref.shape:
        return float("inf")
    return float(np.abs(y - ref).max() / np.abs(ref).max())


def loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def busy_processes(exclude_pid: int) -> str:
    """The few most CPU-hungry other processes right now (name and %CPU over their lifetime)."""
    try:
        out = sh(["ps", "-eo", "pid,pcpu,comm", "--sort=-pcpu", "--no-headers"]).splitlines()
    except (OSError, subprocess.CalledProcessError):
        return "n/a"
    items = []
    for line in out:
        pid, pcpu, comm = line.split(None, 2)
        if int(pid) != exclude_pid and float(pcpu) >= 5.0:
            items.append(f"{comm} {pcpu}%")
    return ", ".join(items[:6]) or "none above 5%"


def machine_info() -> dict:
    lscpu = try_sh(["lscpu"])
    field = lambda k: next((l.split(":", 1)[1].strip() for l in lscpu.splitlines() if l.startswith(k + ":")), "?")
    flags = set(field("Flags").split())
    from importlib.metadata import PackageNotFoundError, version

    def ver(p):
        try:
            return version(p)
        except PackageNotFoundError:
            return "not installed"

    return {
        "cpu": field("Model name"),
        "cpus": field("CPU(s)"),
        "cores_per_socket": field("Core(s) per socket"),
        "threads_per_core": field("Thread(s) per core"),
        "sockets": field("Socket(s)"),
        "flags": {f: f in flags for f in CPU_FLAGS},
        "kernel": platform.release(),
        "rustc": try_sh(["rustc", "-V"]),
        "python": platform.python_version(),
        "versions": {p: ver(p) for p in ("torch", "timm", "onnx", "onnxscript", "onnxruntime", "ai-edge-litert",
                                         "litert-torch", "numpy")},
        "date_utc": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    }


# --------------------------------------------------------------------------- preparation
def export_onnx(model, s: int, out: Path) -> None:
    import onnx
    import torch

    x = torch.from_numpy(peer_models.bench_input(s, s))
    tmp = out.with_suffix(".tmp.onnx")
    torch.onnx.export(model, (x,), str(tmp), opset_version=18, dynamo=True,
                      input_names=["input"], output_names=["logits"])
    m = onnx.load(str(tmp))  # pulls in the external .data file
    onnx.save(m, str(out))  # one self-contained file (weights < 2 GB)
    for p in tmp.parent.glob(tmp.name + "*"):
        p.unlink()
    dims = [d.dim_value for d in onnx.load(str(out)).graph.input[0].type.tensor_type.shape.dim]
    assert dims == [1, 3, s, s], f"ONNX input is not static 1x3x{s}x{s}: {dims}"


def check_ort(path: Path, x, ref) -> float:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    return rel_err(sess.run(None, {sess.get_inputs()[0].name: x})[0], ref)


def check_litert(path: Path, x, ref) -> float:
    from ai_edge_litert.interpreter import Interpreter

    it = Interpreter(model_path=str(path), num_threads=1)
    it.allocate_tensors()
    inp = it.get_input_details()[0]
    if list(inp["shape"]) != list(x.shape):
        x = x.transpose(0, 2, 3, 1).copy()
    it.set_tensor(inp["index"], x)
    it.invoke()
    return rel_err(it.get_tensor(it.get_output_details()[0]["index"]), ref)


def check_stairnet(binary: str, arch: str, weights: Path, x, ref, work: Path) -> float:
    from safetensors.numpy import load_file, save_file

    save_file({"input": x}, str(work / "input.safetensors"))
    sh([binary, "run", "--arch", arch, "--weights", str(weights), "--threads", "1",
        "--input", str(work / "input.safetensors"), "--output", str(work / "stairnet_out.safetensors")])
    return rel_err(load_file(str(work / "stairnet_out.safetensors"))["output"], ref)


# --------------------------------------------------------------------------- timing
def time_once(engine: str, t: int, a, paths: dict) -> dict:
    if engine == "stairnet":
        cmd = [a.stairnet, "bench", "--arch", a.arch, "--weights", str(a.weights), "--input-size", str(a.input_size),
               "--threads", str(t), "--runs", str(a.runs), "--warmup", str(a.warmup), "--json"]
    else:
        cmd = [sys.executable, str(Path(__file__).resolve()), "worker", "--engine", engine, "--model",
               str(paths[engine]), "--threads", str(t), "--runs", str(a.runs), "--warmup", str(a.warmup),
               "--input-size", str(a.input_size)]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{engine} T={t} failed ({p.returncode}): {p.stderr.strip()[-800:]}")
    r = json.loads(p.stdout.strip().splitlines()[-1])
    if engine == "litert":
        r["xnnpack"] = "XNNPACK" in p.stderr
    return r


def summarize(results: list[dict], engines: list[str], threads: list[int]) -> dict:
    summ = {}
    for t in threads:
        for e in engines:
            rs = [r for r in results if r["engine"] == e and r["threads"] == t]
            if not rs:
                continue
            meds = [r["median_ms"] for r in rs]
            summ[(e, t)] = {
                "mom": statistics.median(meds), "best": min(meds), "worst": max(meds), "medians": meds,
                "min_ms": min(r["min_ms"] for r in rs),
                "startup_ms": statistics.median(r["startup_ms"] for r in rs),
                "peak_rss_mb": (statistics.median(r["peak_rss_bytes"] for r in rs) / 2**20
                                if rs[0].get("peak_rss_bytes") else float("nan")),
                "rss_imports_mb": (statistics.median(r["rss_after_imports_bytes"] for r in rs) / 2**20
                                   if rs[0].get("rss_after_imports_bytes") else None),
                "isa": rs[0].get("isa"),
                "reported_threads": sorted({r.get("reported_threads") for r in rs}, key=str),
                "xnnpack": rs[0].get("xnnpack"),
            }
    return summ


def ms(v: float) -> str:
    """Milliseconds with 3 significant digits for sub-10 ms figures, 2 decimals otherwise."""
    return f"{v:.3f}" if v < 1 else f"{v:.2f}"


def markdown(a, info: dict, summ: dict, checks: dict, notes: list[str], load: dict, wall_s: float) -> str:
    L = []
    fl = info["flags"]
    L.append(f"### {a.arch}, {a.input_size}x{a.input_size}, batch 1, f32 — {info['date_utc']}")
    L.append("")
    L.append(f"Weights: `{a.weights_label}`. stairnet measured at: **{a.commit}**. "
             f"{a.rounds} interleaved rounds x {a.runs} timed runs (+{a.warmup} warm-up) per engine and "
             f"thread count, one fresh process per engine per round, engine order rotated each round "
             f"(total {wall_s:.0f} s).")
    L.append("")
    L.append("| threads | engine | median of round medians (ms) | best / worst round (ms) | fastest run (ms) "
             "| stairnet / engine (medians) | stairnet / engine (fastest runs) | startup (ms) | peak RSS (MiB) |")
    L.append("|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    for t in a.thread_list:
        base = summ.get(("stairnet", t))
        for e in a.engine_list:
            s = summ.get((e, t))
            if s is None:
                continue
            ratio = "1.00" if e == "stairnet" else (f"{base['mom'] / s['mom']:.2f}" if base else "—")
            ratio_min = "1.00" if e == "stairnet" else (f"{base['min_ms'] / s['min_ms']:.2f}" if base else "—")
            rss = f"{s['peak_rss_mb']:.1f}"
            if s["rss_imports_mb"] is not None:
                rss += f" ({s['rss_imports_mb']:.0f} after imports)"
            label = ENGINE_LABEL[e] + (f" [{s['isa']}]" if s["isa"] else "")
            L.append(f"| {t} | {label} | {ms(s['mom'])} | {ms(s['best'])} / {ms(s['worst'])} | {ms(s['min_ms'])} "
                     f"| {ratio} | {ratio_min} | {s['startup_ms']:.1f} | {rss} |")
    L.append("")
    L.append("stairnet / engine < 1 means stairnet is faster. The medians ratio is the headline on a quiet "
             "machine; on a loaded one the fastest-run ratio (each engine's single best of all its runs) is the "
             "better estimate of uncontended speed, and the per-round medians below show how much load moved. "
             "Startup: stairnet = read + convert + pack + plan "
             "(`startup_ms` of `stairnet bench`); ORT = `InferenceSession()` on the .onnx file; LiteRT = "
             "`Interpreter()` + `allocate_tensors()` on the .tflite file (XNNPACK packs the weights there). "
             "Peak RSS: whole process; the Python peers' figure includes the interpreter, numpy and the "
             "runtime's libraries (the RSS after those imports is in brackets). The peers' times include the Python "
             "call (roughly 10–20 µs per run), which matters only for sub-millisecond models.")
    L.append("")
    L.append("Round medians (ms), in round order:")
    L.append("")
    for t in a.thread_list:
        for e in a.engine_list:
            s = summ.get((e, t))
            if s:
                L.append(f"- T={t} {ENGINE_LABEL[e]}: " + ", ".join(ms(m) for m in s["medians"]))
    L.append("")
    L.append("Output check on the `stairnet bench` input, max|engine − PyTorch f32| / max|PyTorch| "
             f"(limit {MAX_REL:g}): " + ", ".join(f"{k} {v}" for k, v in checks.items()) + ".")
    L.append("")
    L.append("Machine:")
    L.append("")
    L.append(f"- CPU: {info['cpu']}; {info['cpus']} logical CPUs ({info['sockets']} socket x "
             f"{info['cores_per_socket']} cores x {info['threads_per_core']} threads); kernel {info['kernel']}")
    L.append("- ISA flags: " + ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in fl.items()))
    L.append(f"- Load average (1/5/15 min): {load['before']} before, {load['after']} after. "
             f"Other busy processes at start: {load['busy']}.")
    v = info["versions"]
    L.append(f"- Versions: {info['rustc']}; Python {info['python']}; torch {v['torch']}; timm {v['timm']}; "
             f"onnx {v['onnx']}; onnxscript {v['onnxscript']}; onnxruntime {v['onnxruntime']}; "
             f"ai-edge-litert {v['ai-edge-litert']}; litert-torch {a.litert_torch_version}; numpy {v['numpy']}")
    L.append(f"- Peer settings: ORT CPU EP, `ORT_ENABLE_ALL`, intra_op_num_threads=T, inter_op_num_threads=1, "
             f"`ORT_SEQUENTIAL`, default spinning; ONNX opset 18 (torch.onnx dynamo exporter), static "
             f"1x3x{a.input_size}x{a.input_size}. LiteRT: `ai_edge_litert.interpreter.Interpreter(num_threads=T)`, "
             f"default delegates (XNNPACK), float32 .tflite from litert-torch with NHWC input.")
    for n in notes:
        L.append(f"- Note: {n}")
    L.append("")
    L.append(f"Command: `{a.command_line}`")
    return "\n".join(L) + "\n"


BENCH_HEADER = """# Benchmarks

Peer comparison of the stairnet CLI (`stairnet bench`) against ONNX Runtime and LiteRT (XNNPACK)
on the same weights, produced by `tools/peers/run.sh` (see `tools/peers/README.md`). Numbers are
a snapshot of one commit on one machine; rerun the command to refresh them. Each section between
`peers:begin` / `peers:end` markers (one per model and input size) is rewritten by the script;
text outside the markers is kept.

"""


def write_benchmarks(path: Path, section: str, arch: str, size: int) -> None:
    begin, end = markers(arch, size)
    block = f"{begin}\n{section}{end}\n"
    if path.exists():
        text = path.read_text()
        if begin in text and end in text:
            pre, rest = text.split(begin, 1)
            post = rest.split(end, 1)[1].lstrip("\n")
            text = pre + block + ("\n" + post if post else "")
        else:
            text = text.rstrip("\n") + "\n\n" + block
    else:
        text = BENCH_HEADER + block
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# --------------------------------------------------------------------------- main
def main(argv: list[str]) -> int:
    if argv[:1] == ["worker"]:
        ap = argparse.ArgumentParser(prog="compare.py worker")
        ap.add_argument("--engine", required=True, choices=["ort", "litert"])
        ap.add_argument("--model", required=True)
        ap.add_argument("--threads", type=int, required=True)
        ap.add_argument("--runs", type=int, required=True)
        ap.add_argument("--warmup", type=int, required=True)
        ap.add_argument("--input-size", type=int, required=True)
        return worker(ap.parse_args(argv[1:]))

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stairnet", default=str(REPO / "target" / "release" / "stairnet"), help="stairnet binary")
    ap.add_argument("--weights", type=Path, help="timm state_dict safetensors (default: the F16 MobileNetV2 "
                    "fixture for mobilenetv2_100; seeded timm-init weights for other archs)")
    ap.add_argument("--arch", help="timm architecture (default: the weights' `arch` metadata, else mobilenetv2_100)")
    ap.add_argument("--input-size", type=int, help="square input size (default: 224; 96 for mobilenetv1_025, "
                    "256 for mobilevit_*)")
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts (default 1,2)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--runs", type=int, default=100, help="timed runs per engine per round")
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--engines", default="stairnet,ort,litert")
    ap.add_argument("--work-dir", type=Path, help="where the .onnx/.tflite/results go (default: a new temp dir)")
    ap.add_argument("--tflite-python", default=os.environ.get("STAIRNET_TFLITE_PY", sys.executable),
                    help="interpreter with litert-torch for to_tflite.py (default: $STAIRNET_TFLITE_PY, else this one)")
    ap.add_argument("--benchmarks-md", type=Path, default=REPO / "BENCHMARKS.md")
    ap.add_argument("--no-write", action="store_true", help="print only; leave BENCHMARKS.md alone")
    ap.add_argument("--commit", default=None, help="what stairnet source was measured (run.sh passes it)")
    a = ap.parse_args(argv)
    a.command_line = os.environ.get("STAIRNET_PEER_CMDLINE") or " ".join(
        shlex.quote(x) for x in ["tools/peers/compare.py", *argv])
    a.thread_list = [int(t) for t in a.threads.split(",")]
    a.engine_list = [e for e in a.engines.split(",") if e]
    for e in a.engine_list:
        if e not in ENGINE_LABEL:
            raise SystemExit(f"unknown engine {e}; known: {', '.join(ENGINE_LABEL)}")
    work = a.work_dir or Path(tempfile.mkdtemp(prefix="stairnet-peers-"))
    work.mkdir(parents=True, exist_ok=True)
    load = {"before": loadavg(), "busy": busy_processes(os.getpid())}
    t_start = time.perf_counter()
    notes: list[str] = []

    # ---- weights / arch / size
    if a.weights is None and (a.arch or "mobilenetv2_100") in DEFAULT_WEIGHTS:
        a.weights = DEFAULT_WEIGHTS[a.arch or "mobilenetv2_100"]
        if not a.weights.exists():
            raise SystemExit(f"{a.weights} missing; pass --weights")
    if a.weights is not None:
        meta_arch = peer_models.read_metadata(a.weights).get("arch")
        if a.arch is None:
            a.arch = meta_arch or "mobilenetv2_100"
        elif meta_arch and meta_arch != a.arch:
            print(f"warning: --arch {a.arch} but the weights say arch={meta_arch}", file=sys.stderr)
        try:
            a.weights_label = str(a.weights.resolve().relative_to(REPO))
        except ValueError:
            a.weights_label = str(a.weights)
    else:
        a.weights = peer_models.random_weights_file(a.arch, work / f"{a.arch}_random.safetensors")
        a.weights_label = f"seeded timm init of {a.arch} (F32, 4 classes), written to the work dir"
    a.input_size = a.input_size or peer_models.default_input_size(a.arch)
    a.commit = a.commit or "unknown (binary given directly)"
    s = a.input_size
    info = machine_info()
    print(f"# {a.arch} {s}x{s}, weights {a.weights_label}; work dir {work}", file=sys.stderr)
    print(f"# load average before: {load['before']}; busy: {load['busy']}", file=sys.stderr)

    # ---- reference
    import numpy as np
    import torch

    torch.set_num_threads(1)
    model = peer_models.build(a.arch, a.weights)
    x = peer_models.bench_input(s, s)
    with torch.no_grad():
        ref = model(torch.from_numpy(x)).numpy()
    checks: dict[str, str] = {}
    paths: dict[str, Path] = {}

    def fmt(r):
        return f"{r:.1e}" + ("" if r <= MAX_REL else " (FAIL)")

    if "ort" in a.engine_list:
        paths["ort"] = work / f"{a.arch}_{s}.onnx"
        export_onnx(model, s, paths["ort"])
        r = check_ort(paths["ort"], x, ref)
        checks["ONNX Runtime"] = fmt(r)
        if r > MAX_REL:
            raise SystemExit(f"ONNX Runtime output differs from PyTorch: rel {r:.3g} > {MAX_REL}")
        print(f"# ONNX export ok, ORT vs torch rel {r:.2e}", file=sys.stderr)

    a.litert_torch_version = "n/a"
    if "litert" in a.engine_list:
        paths["litert"] = work / f"{a.arch}_{s}.tflite"
        p = subprocess.run([a.tflite_python, str(HERE / "to_tflite.py"), "--arch", a.arch, "--weights", str(a.weights),
                            "--input-size", str(s), "--out", str(paths["litert"])], capture_output=True, text=True)
        ok = p.returncode == 0
        if ok:
            conv = json.loads(p.stdout.strip().splitlines()[-1])
            a.litert_torch_version = conv["versions"]["litert-torch"]
            if conv["versions"]["torch"] != info["versions"]["torch"]:
                notes.append(f"the .tflite was converted with torch {conv['versions']['torch']} "
                             f"(litert-torch's venv), the ONNX file with torch {info['versions']['torch']}")
            try:
                r = check_litert(paths["litert"], x, ref)
            except ImportError as e:
                ok, why = False, f"ai-edge-litert not importable here: {e}"
            else:
                checks["LiteRT"] = fmt(r)
                if r > MAX_REL:
                    ok, why = False, f"LiteRT output differs from PyTorch: rel {r:.3g}"
                print(f"# .tflite ok ({conv['convert_s']:.0f} s to convert), LiteRT vs torch rel {r:.2e}",
                      file=sys.stderr)
        else:
            why = "litert-torch conversion failed: " + (p.stderr.strip().splitlines() or ["?"])[-1][:300]
        if not ok:
            print(f"# LiteRT skipped: {why}", file=sys.stderr)
            notes.append(f"LiteRT skipped: {why}")
            a.engine_list.remove("litert")

    if "stairnet" in a.engine_list:
        try:
            r = check_stairnet(a.stairnet, a.arch, a.weights, x, ref, work)
            checks["stairnet"] = fmt(r)
            print(f"# stairnet run vs torch rel {r:.2e}", file=sys.stderr)
        except subprocess.CalledProcessError as e:
            why = (e.stderr or "").strip().splitlines()[-1:] or ["?"]
            print(f"# stairnet cannot run {a.arch}: {why[0]}", file=sys.stderr)
            notes.append(f"stairnet skipped: `stairnet run` failed: {why[0][:300]}")
            a.engine_list.remove("stairnet")
    del model

    # ---- interleaved timing
    results = []
    n = len(a.engine_list)
    for rnd in range(a.rounds):
        for ti, t in enumerate(a.thread_list):
            k = (rnd + ti) % n if n else 0
            for e in a.engine_list[k:] + a.engine_list[:k]:
                r = time_once(e, t, a, paths)
                r["reported_threads"] = r.get("threads")
                r["engine"], r["round"], r["threads"] = e, rnd, t
                results.append(r)
                print(f"round {rnd + 1}/{a.rounds} T={t} {e:<8} median {r['median_ms']:8.3f} ms  "
                      f"min {r['min_ms']:8.3f}  startup {r['startup_ms']:7.1f} ms", file=sys.stderr)
    wall = time.perf_counter() - t_start
    load["after"] = loadavg()
    summ = summarize(results, a.engine_list, a.thread_list)
    for (e, t), s_ in summ.items():
        if s_["reported_threads"] != [t]:
            notes.append(f"{e} asked for {t} thread(s) reported {s_['reported_threads']}")
    if any(s_.get("xnnpack") is False for (e, _), s_ in summ.items() if e == "litert"):
        notes.append("LiteRT did not report creating the XNNPACK delegate")
    section = markdown(a, info, summ, checks, notes, load, wall)
    (work / "results.json").write_text(json.dumps({"results": results, "machine": info, "load": load,
                                                    "commit": a.commit, "checks": checks}, indent=1))
    print(section)
    print(f"# raw results: {work / 'results.json'}", file=sys.stderr)
    if not a.no_write:
        write_benchmarks(a.benchmarks_md, section, a.arch, a.input_size)
        print(f"# wrote {a.benchmarks_md}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
