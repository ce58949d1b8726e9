//! `stairnet bench`: startup and batch-1 latency.

use crate::cli::{arch_help, build_model, check_threads, format_label, parse_isa, CliError, DEFAULT_THREADS};
use crate::files::read_weights;
use crate::progress::Progress;
use serde_json::json;
use stairnet_engine::quant::QFormat;
use stairnet_engine::{SessionOptions, Tensor};
use stairnet_models as models;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// Arguments of `stairnet bench`.
#[derive(clap::Args)]
pub struct BenchArgs {
    #[arg(long, help = format!("{} (random weights: mobilenetv2_100)", arch_help()))]
    arch: Option<String>,
    /// Weight file; default: seeded random weights.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Square input size (default: the model's).
    #[arg(long)]
    input_size: Option<usize>,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = DEFAULT_THREADS)]
    threads: usize,
    /// Expected precision: f32, f16, dynamic-int8, int16x8 or int8 (the weight file decides;
    /// a mismatch is an error).
    #[arg(long)]
    precision: Option<String>,
    /// Timed runs.
    #[arg(long, default_value_t = 100)]
    runs: usize,
    /// Untimed warm-up runs.
    #[arg(long, default_value_t = 10)]
    warmup: usize,
    /// Instruction-set cap (scalar, wide, avx2, avx512).
    #[arg(long)]
    isa: Option<String>,
    /// One JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Also print time per layer (median over the timed runs) and per op kind (on stderr;
    /// with --json, in the JSON object as `profile`).
    #[arg(long)]
    profile: bool,
    /// Run every layer on its own (no fused expand-depthwise-project blocks).
    #[arg(long)]
    no_fusion: bool,
    /// Most memory for activations (e.g. 512M, 8G; plain numbers are MiB). Default 4G.
    #[arg(long, value_parser = crate::cli::parse_memory)]
    max_memory: Option<u64>,
}

/// Peak resident memory of this process in bytes (Linux `VmHWM`), if known.
fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

pub fn run(a: &BenchArgs) -> Result<(), CliError> {
    if a.runs == 0 || a.runs > MAX_RUNS {
        return Err(CliError(format!("--runs {}: must be in 1..={MAX_RUNS}", a.runs)));
    }
    if a.warmup > MAX_RUNS {
        return Err(CliError(format!("--warmup {}: at most {MAX_RUNS}", a.warmup)));
    }
    check_threads(a.threads)?;
    let opts = parse_isa(a.isa.as_deref())?;
    if let Some(p) = &a.precision {
        if !PRECISIONS.contains(&p.as_str()) {
            return Err(CliError(format!("unknown --precision `{p}` ({})", PRECISIONS.join(", "))));
        }
    }
    let t0 = Instant::now();
    let file = match &a.weights {
        Some(p) => read_weights(p, "weights")?,
        None => crate::random::random_weights(a.arch.as_deref().unwrap_or("mobilenetv2_100"), 42)?,
    };
    let t_read = t0.elapsed();
    let t1 = Instant::now();
    let model = Arc::new(match &a.weights {
        Some(p) => build_model(a.arch.as_deref(), p, &file, &opts)?,
        None => models::build(a.arch.as_deref(), &file, &opts)?,
    });
    let precision = format_label(&model, &file);
    let source = file.metadata().get("stairnet.source").cloned();
    drop(file);
    if let Some(p) = &a.precision {
        if p != precision {
            return Err(precision_mismatch(p, precision, source.as_deref()));
        }
    }
    let (h, w) = a.input_size.map_or(model.info().default_input, |s| (s, s));
    let mut session = model.session(SessionOptions {
        threads: a.threads,
        no_fusion: a.no_fusion,
        max_memory: a.max_memory.unwrap_or(0),
        ..Default::default()
    })?;
    let macs = session.prepare(1, h, w)?.macs();
    let arena_bytes = session.arena_bytes();
    let t_build = t1.elapsed();

    // Deterministic non-trivial input.
    let n = 3 * h * w;
    let x = Tensor::new(vec![1, 3, h, w], (0..n).map(|i| ((i * 7919) % 255) as f32 / 127.5 - 1.0).collect())?;
    let mut out = vec![0.0f32; model.num_classes()];
    let mut progress = Progress::new("bench: warm-up", Some((a.warmup + a.runs) as u64));
    for _ in 0..a.warmup {
        session.run_into(x.shape(), x.data(), &mut out)?;
        progress.tick();
    }
    progress.set_label("bench: timed runs");
    let mut times = Vec::with_capacity(a.runs);
    for _ in 0..a.runs {
        let t = Instant::now();
        session.run_into(x.shape(), x.data(), &mut out)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        progress.tick();
    }
    drop(progress);
    times.sort_by(|p, q| p.total_cmp(q));
    let median = times[times.len() / 2];
    let min = times[0];
    let p90 = times[(times.len() * 9 / 10).min(times.len() - 1)];
    let mut profile_json = None;
    if a.profile {
        // Each format against the peak of the instructions its kernels use: FMA for float
        // formats, the AVX2 int16-pair multiply-add for the integer ones (on AVX2 machines).
        let peak = match precision {
            "f32" | "f16" => stairnet_ops::peak::f32_fma_gmacs(model.isa()).map(|p| (p, "FMA")),
            "int8" | "int16x8" => stairnet_ops::peak::i8_madd_gmacs(model.isa()).map(|p| (p, "vpmaddwd")),
            _ => None,
        };
        let table = profile(&mut session, &x, a.runs.min(50), peak)?;
        if a.json {
            profile_json = Some(table.to_json());
        } else {
            table.print();
        }
    }
    let rss = peak_rss();
    let gmacs = macs as f64 / (median * 1e-3) / 1e9;
    if a.json {
        crate::outln!(
            "{}",
            json!({"arch": model.info().arch, "threads": session.threads(), "precision": precision,
            "isa": model.isa().suffix(), "input_size": [h, w], "median_ms": median, "min_ms": min, "p90_ms": p90,
            "runs": a.runs, "warmup": a.warmup, "inferences_per_s": 1e3 / median, "macs": macs, "gmacs_per_s": gmacs,
            "startup_ms": (t_read + t_build).as_secs_f64() * 1e3, "read_ms": t_read.as_secs_f64() * 1e3,
            "build_ms": t_build.as_secs_f64() * 1e3, "arena_bytes": arena_bytes,
            "weight_bytes_packed": model.packed_weight_bytes(), "peak_rss_bytes": rss, "profile": profile_json})
        );
    } else {
        crate::outln!(
            "{} {}x{} batch 1, {} thread(s), {} kernels, {}",
            model.info().arch,
            h,
            w,
            session.threads(),
            model.isa().suffix(),
            precision
        );
        crate::outln!(
            "  startup   {:.2} ms (read {:.2} ms, build+pack+plan {:.2} ms)",
            (t_read + t_build).as_secs_f64() * 1e3,
            t_read.as_secs_f64() * 1e3,
            t_build.as_secs_f64() * 1e3
        );
        crate::outln!(
            "  latency   median {median:.3} ms, min {min:.3} ms, p90 {p90:.3} ms over {} runs",
            a.runs
        );
        crate::outln!("  rate      {:.1} inferences/s, {gmacs:.1} GMAC/s", 1e3 / median);
        crate::outln!(
            "  memory    arena {:.3} MB, packed weights {:.2} MB, peak RSS {}",
            arena_bytes as f64 / 1e6,
            model.packed_weight_bytes() as f64 / 1e6,
            rss.map_or("n/a".into(), |b| format!("{:.1} MB", b as f64 / 1e6))
        );
    }
    Ok(())
}

/// Most timed (and warm-up) runs: the times are kept in memory.
const MAX_RUNS: usize = 1_000_000;

/// What `--precision` takes.
const PRECISIONS: &[&str] = &["f32", "f16", "bf16", "dynamic-int8", "int16x8", "int8"];

/// The error for `--precision p` on weights stored as `found`, saying what to do.
fn precision_mismatch(p: &str, found: &str, source: Option<&str>) -> CliError {
    let quantized = |f: &str| QFormat::from_name(f).is_some_and(|q| q != QFormat::F16);
    if quantized(p) && !quantized(found) {
        return CliError(format!(
            "--precision {p}, but the weights are {found}: make {p} weights with `stairnet quantize --mode {p} --weights W --output Q` and bench those"
        ));
    }
    let from = source.map_or(String::new(), |s| format!(" (made from {s})"));
    CliError(format!(
        "--precision {p}, but the weights are {found}{from}: pass weights stored as {p}, or drop --precision"
    ))
}

/// A layer's median time.
struct LayerTime {
    name: String,
    kind: &'static str,
    median_ms: f64,
}

/// Per op kind: time, MACs.
struct KindTime {
    kind: &'static str,
    ms: f64,
    macs: u64,
}

/// The `--profile` figures.
struct ProfileTable {
    layers: Vec<LayerTime>,
    kinds: Vec<KindTime>,
    total_ms: f64,
    /// Peak of all threads in GMAC/s, the thread count and the instruction measured.
    peak: Option<(f64, usize, String)>,
}

/// Per-layer medians over `runs` profiled runs, summed per op kind; `peak` is the measured
/// one-thread peak of the format's multiply-accumulate instruction and its name.
fn profile(
    session: &mut stairnet_engine::Session,
    x: &Tensor,
    runs: usize,
    peak: Option<(f64, &str)>,
) -> Result<ProfileTable, CliError> {
    let mut all: Vec<Vec<stairnet_engine::ProfileRow>> = Vec::new();
    for _ in 0..runs.max(1) {
        all.push(session.profile(x)?);
    }
    let mut by_kind: std::collections::BTreeMap<&'static str, (f64, u64)> = Default::default();
    let mut layers = Vec::new();
    let mut total_ms = 0.0;
    for i in 0..all[0].len() {
        let mut t: Vec<f64> = all.iter().map(|r| r[i].secs).collect();
        t.sort_by(|p, q| p.total_cmp(q));
        let med = t[t.len() / 2] * 1e3;
        total_ms += med;
        let e = by_kind.entry(all[0][i].kind).or_default();
        e.0 += med;
        e.1 += all[0][i].macs;
        layers.push(LayerTime { name: all[0][i].name.clone(), kind: all[0][i].kind, median_ms: med });
    }
    let kinds = by_kind.into_iter().map(|(kind, (ms, macs))| KindTime { kind, ms, macs }).collect();
    let threads = session.threads();
    let peak = peak.map(|(p, instr)| (p * threads as f64, threads, instr.to_string()));
    Ok(ProfileTable { layers, kinds, total_ms, peak })
}

/// GMAC/s of `macs` in `ms`.
fn gmacs(macs: u64, ms: f64) -> f64 {
    macs as f64 / (ms * 1e-3) / 1e9
}

impl ProfileTable {
    fn to_json(&self) -> serde_json::Value {
        let peak_all = self.peak.as_ref().map(|p| p.0);
        let share = |macs: u64, ms: f64| peak_all.filter(|_| macs > 0).map(|p| 100.0 * gmacs(macs, ms) / p);
        let macs_total: u64 = self.kinds.iter().map(|k| k.macs).sum();
        json!({
            "layers": self.layers.iter().map(|l| json!({"name": l.name, "kind": l.kind, "median_ms": l.median_ms})).collect::<Vec<_>>(),
            "kinds": self.kinds.iter().map(|k| json!({"kind": k.kind, "ms": k.ms, "share_percent": 100.0 * k.ms / self.total_ms,
                "macs": k.macs, "gmacs_per_s": (k.macs > 0).then(|| gmacs(k.macs, k.ms)), "peak_percent": share(k.macs, k.ms)})).collect::<Vec<_>>(),
            "sum_of_layer_medians_ms": self.total_ms,
            "macs": macs_total,
            "peak_gmacs_per_s": peak_all,
            "peak_instruction": self.peak.as_ref().map(|p| p.2.clone()),
        })
    }

    /// The tables on stderr (stdout keeps the summary).
    fn print(&self) {
        eprintln!("{:<28} {:<16} {:>10}", "layer", "kind", "median ms");
        for l in &self.layers {
            eprintln!("{:<28} {:<16} {:>10.4}", l.name, l.kind, l.median_ms);
        }
        let peak_all = self.peak.as_ref().map(|p| p.0);
        match &self.peak {
            Some((p, threads, instr)) => eprintln!(
                "{:<20} {:>10} {:>7} {:>9} {:>8} {:>7}   (peak {p:.1} GMAC/s = {threads} thread(s) x measured {instr} peak)",
                "kind", "ms", "%", "MMAC", "GMAC/s", "% peak"
            ),
            None => eprintln!("{:<20} {:>10} {:>7} {:>9} {:>8}", "kind", "ms", "%", "MMAC", "GMAC/s"),
        }
        let mut macs_total = 0u64;
        for k in &self.kinds {
            macs_total += k.macs;
            let (v, macs) = (k.ms, k.macs);
            let rate = gmacs(macs, v);
            let share = 100.0 * v / self.total_ms;
            let kind = k.kind;
            match peak_all {
                Some(p) if macs > 0 => eprintln!(
                    "{kind:<20} {v:>10.3} {share:>6.1}% {:>9.2} {rate:>8.1} {:>6.1}%",
                    macs as f64 / 1e6,
                    100.0 * rate / p
                ),
                _ if macs > 0 => {
                    eprintln!("{kind:<20} {v:>10.3} {share:>6.1}% {:>9.2} {rate:>8.1}", macs as f64 / 1e6)
                }
                _ => eprintln!("{kind:<20} {v:>10.3} {share:>6.1}%"),
            }
        }
        let total = self.total_ms;
        let rate = gmacs(macs_total, total);
        match peak_all {
            Some(p) => eprintln!(
                "{:<20} {total:>10.3} {:>7} {:>9.2} {rate:>8.1} {:>6.1}%",
                "sum of layer medians",
                "",
                macs_total as f64 / 1e6,
                100.0 * rate / p
            ),
            None => eprintln!(
                "{:<20} {total:>10.3} {:>7} {:>9.2} {rate:>8.1}",
                "sum of layer medians",
                "",
                macs_total as f64 / 1e6
            ),
        }
    }
}
