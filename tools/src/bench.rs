//! `stairnet bench`: startup and batch-1 latency.

use crate::cli::{parse_isa, CliError};
use serde_json::json;
use stairnet_engine::weight_file::WeightFile;
use stairnet_engine::{SessionOptions, Tensor};
use stairnet_models as models;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// Arguments of `stairnet bench`.
#[derive(clap::Args)]
pub struct BenchArgs {
    /// Architecture (default: the weights' `arch` metadata, else mobilenetv2_100).
    #[arg(long)]
    arch: Option<String>,
    /// Weight file; default: seeded random weights.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Square input size (default: the model's).
    #[arg(long)]
    input_size: Option<usize>,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 1)]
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
    /// Also print time per layer (median over the timed runs) and per op kind.
    #[arg(long)]
    profile: bool,
    /// Run every layer on its own (no fused expand-depthwise-project blocks).
    #[arg(long)]
    no_fusion: bool,
}

/// Peak resident memory of this process in bytes (Linux `VmHWM`), if known.
fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

pub fn run(a: &BenchArgs) -> Result<(), CliError> {
    if a.runs == 0 {
        return Err(CliError("--runs must be at least 1".into()));
    }
    let opts = parse_isa(a.isa.as_deref())?;
    let t0 = Instant::now();
    let file = match &a.weights {
        Some(p) => WeightFile::read(p)?,
        None => crate::random::random_weights(a.arch.as_deref().unwrap_or("mobilenetv2_100"), 42)?,
    };
    let t_read = t0.elapsed();
    let t1 = Instant::now();
    let model = Arc::new(models::build(a.arch.as_deref(), &file, &opts)?);
    drop(file);
    let precision = model.format().map_or("f32", |f| f.name());
    if let Some(p) = &a.precision {
        if p != precision {
            return Err(CliError(format!(
                "--precision {p}, but the weights are {precision} (make them with `stairnet quantize --mode {p}`)"
            )));
        }
    }
    let (h, w) = a.input_size.map_or(model.info().default_input, |s| (s, s));
    let mut session =
        model.session(SessionOptions { threads: a.threads, no_fusion: a.no_fusion, ..Default::default() })?;
    let macs = session.prepare(1, h, w)?.macs();
    let arena_bytes = session.arena_bytes();
    let t_build = t1.elapsed();

    // Deterministic non-trivial input.
    let n = 3 * h * w;
    let x = Tensor::new(vec![1, 3, h, w], (0..n).map(|i| ((i * 7919) % 255) as f32 / 127.5 - 1.0).collect())?;
    let mut out = vec![0.0f32; model.num_classes()];
    for _ in 0..a.warmup {
        session.run_into(x.shape(), x.data(), &mut out)?;
    }
    let mut times = Vec::with_capacity(a.runs);
    for _ in 0..a.runs {
        let t = Instant::now();
        session.run_into(x.shape(), x.data(), &mut out)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(|p, q| p.total_cmp(q));
    let median = times[times.len() / 2];
    let min = times[0];
    let p90 = times[(times.len() * 9 / 10).min(times.len() - 1)];
    if a.profile {
        // Each format against the peak of the instructions its kernels use: FMA for float
        // formats, the AVX2 int16-pair multiply-add for the integer ones (on AVX2 machines).
        let peak = match precision {
            "f32" | "f16" => stairnet_ops::peak::f32_fma_gmacs(model.isa()).map(|p| (p, "FMA")),
            "int8" | "int16x8" => stairnet_ops::peak::i8_madd_gmacs(model.isa()).map(|p| (p, "vpmaddwd")),
            _ => None,
        };
        print_profile(&mut session, &x, a.runs.min(50), peak)?;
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
            "weight_bytes_packed": model.packed_weight_bytes(), "peak_rss_bytes": rss})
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

/// Per-layer medians and, per op kind, time, share, MACs, GMAC/s and the share of `peak`:
/// the measured one-thread peak of the format's multiply-accumulate instruction and its name
/// (`threads` cores' worth).
fn print_profile(
    session: &mut stairnet_engine::Session,
    x: &Tensor,
    runs: usize,
    peak: Option<(f64, &str)>,
) -> Result<(), CliError> {
    let mut all: Vec<Vec<stairnet_engine::ProfileRow>> = Vec::new();
    for _ in 0..runs.max(1) {
        all.push(session.profile(x)?);
    }
    let steps = all[0].len();
    let mut by_kind: std::collections::BTreeMap<&str, (f64, u64)> = Default::default();
    let mut total = 0.0;
    eprintln!("{:<28} {:<16} {:>10}", "layer", "kind", "median ms");
    for i in 0..steps {
        let mut t: Vec<f64> = all.iter().map(|r| r[i].secs).collect();
        t.sort_by(|p, q| p.total_cmp(q));
        let med = t[t.len() / 2] * 1e3;
        total += med;
        let e = by_kind.entry(all[0][i].kind).or_default();
        e.0 += med;
        e.1 += all[0][i].macs;
        eprintln!("{:<28} {:<16} {:>10.4}", all[0][i].name, all[0][i].kind, med);
    }
    let peak_all = peak.map(|(p, _)| p * session.threads() as f64);
    match (peak_all, peak) {
        (Some(p), Some((_, instr))) => eprintln!(
            "{:<20} {:>10} {:>7} {:>9} {:>8} {:>7}   (peak {p:.1} GMAC/s = {} thread(s) x measured {instr} peak)",
            "kind",
            "ms",
            "%",
            "MMAC",
            "GMAC/s",
            "% peak",
            session.threads()
        ),
        _ => eprintln!("{:<20} {:>10} {:>7} {:>9} {:>8}", "kind", "ms", "%", "MMAC", "GMAC/s"),
    }
    let mut macs_total = 0u64;
    for (k, (v, macs)) in by_kind {
        macs_total += macs;
        let rate = macs as f64 / (v * 1e-3) / 1e9;
        let share = 100.0 * v / total;
        match peak_all {
            Some(p) if macs > 0 => eprintln!(
                "{k:<20} {v:>10.3} {share:>6.1}% {:>9.2} {rate:>8.1} {:>6.1}%",
                macs as f64 / 1e6,
                100.0 * rate / p
            ),
            _ if macs > 0 => {
                eprintln!("{k:<20} {v:>10.3} {share:>6.1}% {:>9.2} {rate:>8.1}", macs as f64 / 1e6)
            }
            _ => eprintln!("{k:<20} {v:>10.3} {share:>6.1}%"),
        }
    }
    let rate = macs_total as f64 / (total * 1e-3) / 1e9;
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
    Ok(())
}
