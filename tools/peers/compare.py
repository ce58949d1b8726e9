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

Quantized precisions (--precision int8|dynamic-int8|f16|int16x8, --quant = int8): steps 2-3
make the float models, then quant_peers.py quantizes them (LiteRT: ai_edge_quantizer; ORT:
onnxruntime.quantization) with the calibration images (--calibration FILE, else 16 seeded
images saved in the work dir), stairnet's file comes from `stairnet quantize --arch A --weights W
--mode P [--calibration CAL] --output Q` (or --stairnet-weights Q; without either, the stairnet
column is skipped with the reason), every engine's accuracy vs its own float model and vs
PyTorch f32 is measured on held-out images, and the same interleaved timing runs; the section
goes between `peers:begin <arch>@<size>/<precision>` markers.

Usage (normally through run.sh, which also builds stairnet):
  compare.py --stairnet target/release/stairnet [--weights W] [--arch A] [--input-size S]
             [--threads 1,2] [--rounds 5] [--runs 100] [--warmup 10] [--engines stairnet,ort,litert]
             [--precision f32|int8|dynamic-int8|f16|int16x8] [--stairnet-weights Q]
             [--calibration CAL] [--eval-images E]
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
import quant_peers  # noqa: E402  (likewise)

# Weight file used when --weights is not given (fixtures of the repo), per arch.
DEFAULT_WEIGHTS = {
    "mobilenetv2_100": REPO / "tests" / "fixtures" / "mnv2_timm_w100_224_f16" / "weights.safetensors",
    "mobilenetv1_025": REPO / "tests" / "fixtures" / "mnv1_timm_w025_96_f16" / "weights.safetensors",
}
MAX_REL = 1e-4


def cpu_class() -> str:
    """The machine kind a BENCHMARKS.md section belongs to: "" on AVX-512 CPUs (the first
    sections' machine, so their keys stay as they were), "avx2" on AVX2 CPUs without AVX-512,
    "baseline" otherwise. Read from /proc/cpuinfo (the CPU, not an --isa cap)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "baseline"
    line = next((l for l in text.splitlines() if l.startswith("flags")), "")
    flags = set(line.split(":", 1)[-1].split())
    if "avx512f" in flags:
        return ""
    return "avx2" if {"avx2", "fma"} <= flags else "baseline"


def markers(arch: str, size: int, precision: str = "f32") -> tuple[str, str]:
    """One BENCHMARKS.md section per (arch, input size, precision, CPU class); f32 keys carry
    no precision suffix, AVX-512 machines no class suffix (see `cpu_class`)."""
    key = f"{arch}@{size}" + ("" if precision == "f32" else f"/{precision}")
    cls = cpu_class()
    key += f" [{cls}]" if cls else ""
    return (f"<!-- peers:begin {key} (written by tools/peers/compare.py; edit outside these markers) -->",
            f"<!-- peers:end {key} -->")
ENGINE_LABEL = {"stairnet": "stairnet", "ort": "ONNX Runtime (CPU EP)", "litert": "LiteRT (XNNPACK)",
                "ort_u8": "ONNX Runtime (CPU EP)"}
# Engines timed by default per precision (ort_u8: the U8S8 QDQ variant, int8 only).
DEFAULT_ENGINES = {"f32": "stairnet,ort,litert", "int8": "stairnet,litert,ort,ort_u8",
                   "dynamic-int8": "stairnet,litert,ort", "f16": "stairnet,litert,ort",
                   "int16x8": "stairnet,litert,ort"}
# Format tag next to the engine label in the quantized tables.
FORMAT_TAG = {
    "int8": {"stairnet": "int8 file", "litert": "full-int8 .tflite", "ort": "QDQ S8S8", "ort_u8": "QDQ U8S8"},
    "dynamic-int8": {"stairnet": "dynamic-int8 file", "litert": "dynamic-range .tflite", "ort": "quantize_dynamic"},
    "f16": {"stairnet": "f16 file", "litert": "fp16-weights .tflite", "ort": "float16 model"},
    "int16x8": {"stairnet": "int16x8 file", "litert": "16x8 .tflite", "ort": "QDQ A16W8"},
}
TARGET_RATIO = 0.80  # issue "Quantized inference": stairnet int8 <= 0.8x each peer's int8 model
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
        if inp["dtype"] != np.float32:
            raise SystemExit(f"{a.model}: input is {inp['dtype'].__name__}; the timed models take float32")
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
        cmd = [a.stairnet, "bench", "--arch", a.arch, "--weights", str(a.bench_weights),
               "--input-size", str(a.input_size),
               "--threads", str(t), "--runs", str(a.runs), "--warmup", str(a.warmup), "--json"]
    else:
        runtime = "ort" if engine.startswith("ort") else engine
        cmd = [sys.executable, str(Path(__file__).resolve()), "worker", "--engine", runtime, "--model",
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
    L += machine_lines(a, info, load, notes,
                       "float32 .tflite from litert-torch with NHWC input.")
    return "\n".join(L) + "\n"


def machine_lines(a, info: dict, load: dict, notes: list[str], litert_model: str, extra_versions: str = "") -> list[str]:
    """The `Machine:` block, peer settings, notes and the command line (shared by f32 and quantized)."""
    L = []
    fl = info["flags"]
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
             f"ai-edge-litert {v['ai-edge-litert']}; litert-torch {a.litert_torch_version}; numpy {v['numpy']}"
             + extra_versions)
    L.append(f"- Peer settings: ORT CPU EP, `ORT_ENABLE_ALL`, intra_op_num_threads=T, inter_op_num_threads=1, "
             f"`ORT_SEQUENTIAL`, default spinning; ONNX opset 18 (torch.onnx dynamo exporter), static "
             f"1x3x{a.input_size}x{a.input_size}. LiteRT: `ai_edge_litert.interpreter.Interpreter(num_threads=T)`, "
             f"default delegates (XNNPACK), " + litert_model)
    for n in notes:
        L.append(f"- Note: {n}")
    L.append("")
    L.append(f"Command: `{a.command_line}`")
    return L


# --------------------------------------------------------------------------- quantized precisions
def convert_tflite(a, out: Path, info: dict, notes: list[str]) -> tuple[bool, str]:
    """Float32 .tflite (NHWC IO) with litert-torch in a subprocess; (ok, reason-if-not)."""
    s = a.input_size
    p = subprocess.run([a.tflite_python, str(HERE / "to_tflite.py"), "--arch", a.arch, "--weights", str(a.weights),
                        "--input-size", str(s), "--out", str(out)], capture_output=True, text=True)
    if p.returncode != 0:
        return False, "litert-torch conversion failed: " + (p.stderr.strip().splitlines() or ["?"])[-1][:300]
    conv = json.loads(p.stdout.strip().splitlines()[-1])
    a.litert_torch_version = conv["versions"]["litert-torch"]
    if conv["versions"]["torch"] != info["versions"]["torch"]:
        notes.append(f"the .tflite was converted with torch {conv['versions']['torch']} "
                     f"(litert-torch's venv), the ONNX file with torch {info['versions']['torch']}")
    return True, ""


def stairnet_has_quantize(binary: str) -> bool:
    p = subprocess.run([binary, "quantize", "--help"], capture_output=True, text=True)
    return p.returncode == 0


def one_line(e: subprocess.CalledProcessError | Exception) -> str:
    err = getattr(e, "stderr", None) or str(e)
    return ((err.strip().splitlines() or ["?"])[-1])[:300]


def prepare_quant(a, model, work: Path, info: dict, notes: list[str], checks: dict) -> tuple[dict, dict, dict]:
    """Quantized peer files, the stairnet file, and every engine's accuracy on held-out images.

    Returns (paths for timing, formats {engine: description dict}, accuracy {engine: {...}})."""
    import numpy as np
    import torch

    s, prec = a.input_size, a.precision
    pre = quant_peers.preprocess_of(a.weights)
    a.cal_path, a.cal_desc = quant_peers.images_file(
        a.calibration, work / f"calibration_{a.arch}_{s}.safetensors", a.calibration_n, s, a.calibration_seed, pre,
        "calibration")
    a.eval_path, a.eval_desc = quant_peers.images_file(
        a.eval_images, work / f"eval_{a.arch}_{s}.safetensors", a.eval_n, s, a.eval_seed, pre, "held-out evaluation")
    calib = quant_peers.load_images(a.cal_path, s)
    xe = quant_peers.load_images(a.eval_path, s)
    if a.cal_path.resolve() == a.eval_path.resolve() or (calib.shape == xe.shape and np.array_equal(calib, xe)):
        notes.append("the evaluation images are the calibration images (not held out)")
    print(f"# calibration: {a.cal_path} ({calib.shape[0]} images); held-out: {a.eval_path} ({xe.shape[0]})",
          file=sys.stderr)
    with torch.no_grad():
        ref_eval = model(torch.from_numpy(xe)).numpy()
    x = peer_models.bench_input(s, s)
    with torch.no_grad():
        ref = model(torch.from_numpy(x)).numpy()

    def fmt(r):
        return f"{r:.1e}" + ("" if r <= MAX_REL else " (FAIL)")

    paths: dict[str, Path] = {}
    formats: dict[str, dict] = {}
    acc: dict[str, dict] = {}

    def drop(e: str, why: str):
        print(f"# {e} skipped: {why}", file=sys.stderr)
        notes.append(f"{ENGINE_LABEL[e]} {FORMAT_TAG[prec].get(e, '')} skipped: {why}")
        a.engine_list.remove(e)

    # ---- LiteRT: float .tflite (litert-torch) -> ai_edge_quantizer
    if "litert" in a.engine_list:
        f32 = work / f"{a.arch}_{s}.tflite"
        ok, why = convert_tflite(a, f32, info, notes)
        if ok:
            r = check_litert(f32, x, ref)
            checks["LiteRT float .tflite"] = fmt(r)
            if r > MAX_REL:
                ok, why = False, f"float .tflite differs from PyTorch: rel {r:.3g}"
        if ok:
            q = work / f"{a.arch}_{s}_{prec}.tflite"
            try:
                formats["litert"] = quant_peers.litert_quantize(f32, prec, calib, q)
                yq, yf = quant_peers.run_litert(q, xe), quant_peers.run_litert(f32, xe)
                acc["litert"] = {"own": quant_peers.agreement(yq, yf), "torch": quant_peers.agreement(yq, ref_eval),
                                 "own_label": "LiteRT float32 .tflite"}
                paths["litert"] = q
                print(f"# LiteRT {prec}: {formats['litert']['recipe']}, {q.stat().st_size} bytes, "
                      f"SQNR {acc['litert']['own']['sqnr_db']:.1f} dB vs its float", file=sys.stderr)
            except Exception as e:  # noqa: BLE001 -- any converter failure: report, never fake
                ok, why = False, f"ai_edge_quantizer {prec} failed: {e.__class__.__name__}: {one_line(e)}"
        if not ok:
            drop("litert", why)

    # ---- ONNX Runtime: float ONNX -> onnxruntime.quantization
    ort_engines = [e for e in a.engine_list if e.startswith("ort")]
    if ort_engines:
        f32 = work / f"{a.arch}_{s}.onnx"
        export_onnx(model, s, f32)
        r = check_ort(f32, x, ref)
        checks["ONNX Runtime float .onnx"] = fmt(r)
        if r > MAX_REL:
            raise SystemExit(f"ONNX Runtime output differs from PyTorch: rel {r:.3g} > {MAX_REL}")
        yf = quant_peers.run_ort(f32, xe)
        for e in ort_engines:
            if e == "ort_u8" and prec != "int8":
                drop(e, "the U8S8 variant exists for int8 only")
                continue
            q = work / f"{a.arch}_{s}_{prec}{'_u8s8' if e == 'ort_u8' else ''}.onnx"
            try:
                formats[e] = quant_peers.ort_quantize(f32, prec, calib, q, "u8" if e == "ort_u8" else "s8")
                yq = quant_peers.run_ort(q, xe)
                acc[e] = {"own": quant_peers.agreement(yq, yf), "torch": quant_peers.agreement(yq, ref_eval),
                          "own_label": "ORT float32 .onnx"}
                paths[e] = q
                print(f"# ORT {prec} ({e}): {formats[e]['recipe']}, SQNR {acc[e]['own']['sqnr_db']:.1f} dB "
                      f"vs its float", file=sys.stderr)
            except Exception as ex:  # noqa: BLE001
                drop(e, f"onnxruntime.quantization {prec} failed: {ex.__class__.__name__}: {one_line(ex)}")

    # ---- stairnet: the quantized file (given, or `stairnet quantize`)
    a.stairnet_q_desc = None
    if "stairnet" in a.engine_list:
        qfile = a.stairnet_weights
        if qfile is None:
            if not stairnet_has_quantize(a.stairnet):
                drop("stairnet", f"this stairnet binary ({a.stairnet}) has no `quantize` command; "
                                 f"pass a prebuilt file with --stairnet-weights Q")
            else:
                qfile = work / f"stairnet_{a.arch}_{s}_{prec}.safetensors"
                cmd = [a.stairnet, "quantize", "--arch", a.arch, "--weights", str(a.weights), "--mode", prec]
                if prec in quant_peers.STATIC:
                    cmd += ["--calibration", str(a.cal_path)]
                cmd += ["--output", str(qfile)]
                try:
                    sh(cmd)
                    a.stairnet_q_desc = "`" + " ".join(shlex.quote(str(c)) for c in cmd) + "`"
                except subprocess.CalledProcessError as e:
                    drop("stairnet", f"`stairnet quantize` failed: {one_line(e)}")
                    qfile = None
        else:
            a.stairnet_q_desc = f"given: `{qfile}`"
        if qfile is not None:
            meta = peer_models.read_metadata(qfile)
            fmt_q = meta.get("stairnet.format")
            if fmt_q != prec:
                raise SystemExit(f"{qfile}: stairnet.format is {fmt_q!r}, but --precision is {prec}")
            if meta.get("stairnet.arch") not in (None, a.arch):
                raise SystemExit(f"{qfile}: stairnet.arch is {meta['stairnet.arch']!r}, but the arch is {a.arch}")
            a.stairnet_q_meta = {k: v for k, v in meta.items() if k.startswith("stairnet.")}
            a.bench_weights = qfile
            try:  # can bench load it at all? (a failure here must not look like a timing)
                sh([a.stairnet, "bench", "--arch", a.arch, "--weights", str(qfile), "--input-size", str(s),
                    "--threads", "1", "--runs", "1", "--warmup", "0", "--json"])
            except subprocess.CalledProcessError as e:
                drop("stairnet", f"`stairnet bench --weights {qfile.name}` failed: {one_line(e)}")
            if "stairnet" in a.engine_list:
                formats["stairnet"] = {"file": str(qfile), "bytes": qfile.stat().st_size, "meta": a.stairnet_q_meta}
                try:
                    from safetensors.numpy import load_file

                    outs = {}
                    for tag, w in (("q", qfile), ("f", a.weights)):
                        o = work / f"stairnet_eval_{tag}.safetensors"
                        sh([a.stairnet, "run", "--arch", a.arch, "--weights", str(w), "--threads", "1",
                            "--input", str(a.eval_path), "--output", str(o)])
                        outs[tag] = load_file(str(o))["output"]
                    acc["stairnet"] = {"own": quant_peers.agreement(outs["q"], outs["f"]),
                                       "torch": quant_peers.agreement(outs["q"], ref_eval),
                                       "own_label": "stairnet f32 (`stairnet run` on the float weights)"}
                except (subprocess.CalledProcessError, KeyError, ValueError) as e:
                    notes.append(f"stairnet accuracy not measured: `stairnet run` on the held-out images failed: "
                                 f"{one_line(e)}")
    return paths, formats, acc


def _counts(d: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(d.items(), key=lambda kv: (-kv[1], kv[0]))) or "none"


def format_lines(a, formats: dict) -> list[str]:
    """One bullet per engine: how its model file was made and what its runtime runs."""
    L = []
    for e in a.engine_list:
        f = formats.get(e)
        if not f:
            continue
        head = f"- {ENGINE_LABEL[e]}, {FORMAT_TAG[a.precision][e]}: "
        if e == "stairnet":
            meta = ", ".join(f"{k.split('.', 1)[1]}={v}" for k, v in sorted(f["meta"].items())
                             if k != "stairnet.source")
            L.append(head + f"{a.stairnet_q_desc}; {f['bytes'] / 2**20:.2f} MiB; metadata {meta}.")
        elif e == "litert":
            L.append(head + f"{f['recipe']} on the litert-torch float .tflite"
                     + (f"; calibration {f['calibration']}" if f.get("calibration") else "")
                     + f"; {f['io']}; tensors {_counts(f['tensor_dtypes'])}; {f['bytes'] / 2**20:.2f} MiB; "
                       f"XNNPACK partitions {f['xnnpack_partitions']}, weight ops taken by XNNPACK "
                       f"{_counts(f['weight_ops_delegated'])}, left to the builtin kernels "
                       f"{_counts(f['weight_ops_not_delegated'])}.")
        else:
            L.append(head + f"{f['recipe']} on the float .onnx"
                     + (f"; calibration {f['calibration']}" if f.get("calibration") else "")
                     + f"; {f['bytes'] / 2**20:.2f} MiB; file ops {_counts(f['ops'])}; the graph ORT runs "
                       f"(ORT_ENABLE_ALL): {_counts(f['optimized_ops'])}.")
    return L


def markdown_quant(a, info: dict, summ: dict, checks: dict, notes: list[str], load: dict, wall_s: float,
                   formats: dict, acc: dict) -> str:
    prec = a.precision
    L = [f"### {a.arch}, {a.input_size}x{a.input_size}, batch 1, {prec} — {info['date_utc']}", ""]
    L.append(f"Float weights: `{a.weights_label}`; every engine's {prec} model is made from them. stairnet measured "
             f"at: **{a.commit}**. "
             + (f"Calibration images: {a.cal_desc}. " if prec in quant_peers.STATIC else "")
             + f"Held-out images for accuracy: {a.eval_desc}. {a.rounds} interleaved rounds x {a.runs} timed runs "
             f"(+{a.warmup} warm-up) per engine and thread count, one fresh process per engine per round, engine "
             f"order rotated each round (total {wall_s:.0f} s).")
    L.append("")
    target = prec == "int8"
    hdr = ("| threads | engine | median of round medians (ms) | best / worst round (ms) | fastest run (ms) "
           "| stairnet / engine (medians) | stairnet / engine (fastest runs) | startup (ms) | peak RSS (MiB) |")
    L.append(hdr + (f" target ≤ {TARGET_RATIO:.2f} (medians) |" if target else ""))
    L.append("|---:|---|---:|---:|---:|---:|---:|---:|---:|" + ("---|" if target else ""))
    for t in a.thread_list:
        base = summ.get(("stairnet", t))
        for e in a.engine_list:
            s = summ.get((e, t))
            if s is None:
                continue
            r = None if e == "stairnet" or not base else base["mom"] / s["mom"]
            ratio = "1.00" if e == "stairnet" else (f"{r:.2f}" if base else "— (no stairnet)")
            ratio_min = "1.00" if e == "stairnet" else (f"{base['min_ms'] / s['min_ms']:.2f}" if base else "—")
            rss = f"{s['peak_rss_mb']:.1f}"
            if s["rss_imports_mb"] is not None:
                rss += f" ({s['rss_imports_mb']:.0f} after imports)"
            label = f"{ENGINE_LABEL[e]}, {FORMAT_TAG[prec][e]}" + (f" [{s['isa']}]" if s["isa"] else "")
            row = (f"| {t} | {label} | {ms(s['mom'])} | {ms(s['best'])} / {ms(s['worst'])} | {ms(s['min_ms'])} "
                   f"| {ratio} | {ratio_min} | {s['startup_ms']:.1f} | {rss} |")
            if target:
                row += (" |" if r is None else f" {'met' if r <= TARGET_RATIO else 'not met'} |")
            L.append(row)
    L.append("")
    L.append("stairnet / engine < 1 means stairnet is faster (see the f32 section for how to read medians vs "
             "fastest runs on a loaded machine). Every model takes and returns float32; the quantize of the input "
             "and the dequantize of the logits are inside each timed run."
             + (f" Target (issue \"Quantized inference\"): stairnet int8 ≤ {TARGET_RATIO:.2f}x each peer's int8 "
                f"model at the same thread count, measured in the same run." if target else ""))
    L.append("")
    L.append(f"Accuracy on the held-out images (top-1 agreement; logit SQNR = 10·log10(Σref² / Σ(q − ref)²) over "
             f"all logits):")
    L.append("")
    L.append("| engine, format | own float model | top-1 vs own float | SQNR vs own float (dB) "
             "| top-1 vs PyTorch f32 | SQNR vs PyTorch f32 (dB) |")
    L.append("|---|---|---:|---:|---:|---:|")
    for e in a.engine_list:
        c = acc.get(e)
        if c is None:
            continue
        o, p = c["own"], c["torch"]
        L.append(f"| {ENGINE_LABEL[e]}, {FORMAT_TAG[prec][e]} | {c['own_label']} | {o['top1'] * 100:.1f} % "
                 f"({round(o['top1'] * o['n'])}/{o['n']}) | {o['sqnr_db']:.1f} | {p['top1'] * 100:.1f} % | "
                 f"{p['sqnr_db']:.1f} |")
    L.append("")
    L.append("Model files:")
    L.append("")
    L += format_lines(a, formats)
    L.append("")
    L.append("Round medians (ms), in round order:")
    L.append("")
    for t in a.thread_list:
        for e in a.engine_list:
            s = summ.get((e, t))
            if s:
                L.append(f"- T={t} {ENGINE_LABEL[e]}, {FORMAT_TAG[prec][e]}: " + ", ".join(ms(m) for m in s["medians"]))
    L.append("")
    if checks:
        L.append("Float models the peers were quantized from, on the `stairnet bench` input, max|engine − PyTorch "
                 f"f32| / max|PyTorch| (limit {MAX_REL:g}): " + ", ".join(f"{k} {v}" for k, v in checks.items())
                 + ".")
        L.append("")
    from importlib.metadata import PackageNotFoundError, version

    try:
        aeq = version("ai-edge-quantizer")
    except PackageNotFoundError:
        aeq = "not installed"
    L += machine_lines(a, info, load, notes, f"{prec} .tflite from ai_edge_quantizer (see Model files).",
                       f"; ai-edge-quantizer {aeq}")
    return "\n".join(L) + "\n"


BENCH_HEADER = """# Benchmarks

Peer comparison of the stairnet CLI (`stairnet bench`) against ONNX Runtime and LiteRT (XNNPACK)
on the same weights, produced by `tools/peers/run.sh` (see `tools/peers/README.md`). Numbers are
a snapshot of one commit on one machine; rerun the command to refresh them. Each section between
`peers:begin` / `peers:end` markers (one per model and input size) is rewritten by the script;
text outside the markers is kept.

"""


def write_benchmarks(path: Path, section: str, arch: str, size: int, precision: str = "f32") -> None:
    begin, end = markers(arch, size, precision)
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
    ap.add_argument("--engines", help="comma-separated (default per precision: f32 stairnet,ort,litert; int8 "
                    "stairnet,litert,ort,ort_u8; others stairnet,litert,ort)")
    ap.add_argument("--precision", default="f32", choices=quant_peers.PRECISIONS,
                    help="f32 (default), or a quantized format: every engine's model of that format is made "
                    "from --weights (see quant_peers.py) and timed")
    ap.add_argument("--quant", dest="precision", action="store_const", const="int8", help="same as --precision int8")
    ap.add_argument("--stairnet-weights", type=Path, help="prebuilt stairnet quantized file (default: made with "
                    "`stairnet quantize --arch A --weights W --mode P [--calibration CAL] --output Q`)")
    ap.add_argument("--calibration", type=Path, help="calibration images, safetensors tensor `input` [N,3,S,S] "
                    "normalised NCHW (default: --calibration-n seeded images, saved in the work dir)")
    ap.add_argument("--calibration-n", type=int, default=16)
    ap.add_argument("--calibration-seed", type=int, default=quant_peers.CALIBRATION_SEED)
    ap.add_argument("--eval-images", type=Path, help="held-out images for the accuracy table (same format; "
                    "default: --eval-n seeded images with another seed)")
    ap.add_argument("--eval-n", type=int, default=32)
    ap.add_argument("--eval-seed", type=int, default=quant_peers.EVAL_SEED)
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
    a.engine_list = [e for e in (a.engines or DEFAULT_ENGINES[a.precision]).split(",") if e]
    for e in a.engine_list:
        if e not in ENGINE_LABEL or (a.precision == "f32" and e == "ort_u8"):
            raise SystemExit(f"unknown engine {e}; known: {', '.join(ENGINE_LABEL)} (ort_u8: int8 only)")
    if a.precision == "f32" and a.stairnet_weights is not None:
        raise SystemExit("--stairnet-weights is for the quantized precisions; f32 uses --weights")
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
    a.bench_weights = a.weights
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

    a.litert_torch_version = "n/a"
    formats: dict = {}
    acc: dict = {}
    f32 = a.precision == "f32"
    if not f32:
        paths, formats, acc = prepare_quant(a, model, work, info, notes, checks)

    if f32 and "ort" in a.engine_list:
        paths["ort"] = work / f"{a.arch}_{s}.onnx"
        export_onnx(model, s, paths["ort"])
        r = check_ort(paths["ort"], x, ref)
        checks["ONNX Runtime"] = fmt(r)
        if r > MAX_REL:
            raise SystemExit(f"ONNX Runtime output differs from PyTorch: rel {r:.3g} > {MAX_REL}")
        print(f"# ONNX export ok, ORT vs torch rel {r:.2e}", file=sys.stderr)

    if f32 and "litert" in a.engine_list:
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

    if f32 and "stairnet" in a.engine_list:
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
    if f32:
        section = markdown(a, info, summ, checks, notes, load, wall)
    else:
        section = markdown_quant(a, info, summ, checks, notes, load, wall, formats, acc)
    (work / "results.json").write_text(json.dumps({"precision": a.precision, "results": results, "machine": info,
                                                    "load": load, "commit": a.commit, "checks": checks,
                                                    "formats": formats, "accuracy": acc,
                                                    "paths": {k: str(v) for k, v in paths.items()}},
                                                   indent=1, default=str))
    print(section)
    print(f"# raw results: {work / 'results.json'}", file=sys.stderr)
    if not a.no_write:
        write_benchmarks(a.benchmarks_md, section, a.arch, a.input_size, a.precision)
        print(f"# wrote {a.benchmarks_md}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
