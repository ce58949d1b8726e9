//! `stairnet quant-report`: the paper's table of compression formats, measured here.
//!
//! For each model and format: quantize in-process (calibration on seeded synthetic scenes),
//! then on held-out scenes (other seeds) measure top-1 agreement and logit SQNR against
//! float32, and batch-1 latency at 1 and 2 threads.

use crate::cli::{parse_isa, CliError};
use crate::files::{in_file, read_weights};
use crate::progress::Progress;
use stairnet_engine::image_input::Normalization;
use stairnet_engine::quant::calibrate::{calibrate, Method};
use stairnet_engine::quant::write::{quantized_tensors, write_quantized};
use stairnet_engine::quant::QFormat;
use stairnet_engine::weight_file::WeightFile;
use stairnet_engine::{Model, SessionOptions, Tensor};
use stairnet_models as models;
use stairnet_ops::quant::Rounding;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// Arguments of `stairnet quant-report`.
#[derive(clap::Args)]
pub struct ReportArgs {
    /// Calibration scenes per model.
    #[arg(long, default_value_t = 32)]
    calibration: usize,
    /// Held-out scenes per model (other seeds than calibration).
    #[arg(long, default_value_t = 100)]
    heldout: usize,
    /// Timed runs per latency figure (after 20 untimed ones).
    #[arg(long, default_value_t = 100)]
    runs: usize,
    /// Also write the Markdown table to this file.
    #[arg(long)]
    output: Option<PathBuf>,
    /// Keep the quantized files in this directory (default: a temporary one, removed).
    #[arg(long)]
    keep: Option<PathBuf>,
    /// Models and inputs from tools/reference/train_synthetic.py: `<arch>.safetensors`,
    /// `<arch>.calibration.safetensors` and `<arch>.heldout.safetensors` (tensor `input`) for
    /// mobilenetv2_100 and mobilenetv1_025. Default: the bundled random-init fixtures and
    /// seeded synthetic scenes.
    #[arg(long)]
    dataset: Option<PathBuf>,
}

/// Tensor `input` `[N, 3, H, W]` of a safetensors file, split into batch-1 tensors.
fn read_batches(path: &std::path::Path) -> Result<Vec<Tensor>, CliError> {
    let x = crate::cli::read_input(path)?;
    let s = x.shape().to_vec();
    let per = s[1] * s[2] * s[3];
    (0..s[0])
        .map(|i| Ok(Tensor::new(vec![1, s[1], s[2], s[3]], x.data()[i * per..(i + 1) * per].to_vec())?))
        .collect()
}

/// SplitMix64.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// A synthetic terrain scene `[3, h, w]` in 8-bit range: a floor, then (for about half the
/// seeds) stair treads receding with perspective, lighting gradients, clutter and noise.
pub fn scene(seed: u64, h: usize, w: usize) -> Vec<f32> {
    let mut r = Rng(seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ 0x0051_574E_4554);
    let base: [f32; 3] = [r.unit() * 200.0 + 30.0, r.unit() * 200.0 + 30.0, r.unit() * 200.0 + 30.0];
    let stairs = r.unit() < 0.5;
    let horizon = 0.2 + 0.5 * r.unit();
    let period = 0.04 + 0.1 * r.unit();
    let contrast = 20.0 + 80.0 * r.unit();
    let tilt = (r.unit() - 0.5) * 0.6;
    let light = (r.unit() - 0.5) * 120.0;
    let boxes: Vec<(f32, f32, f32, f32, f32)> = (0..(r.next() % 4))
        .map(|_| (r.unit(), r.unit(), 0.05 + 0.2 * r.unit(), 0.05 + 0.2 * r.unit(), r.unit() * 255.0))
        .collect();
    let mut img = vec![0.0f32; 3 * h * w];
    for y in 0..h {
        let fy = y as f32 / h as f32;
        for x in 0..w {
            let fx = x as f32 / w as f32;
            let mut v = light * (fy - 0.5);
            let yy = fy + tilt * (fx - 0.5);
            if stairs && yy > horizon {
                // Treads get closer together towards the horizon.
                let d = (yy - horizon) / (1.0 - horizon);
                let phase = (d.sqrt() / period).fract();
                v += if phase < 0.5 { contrast } else { -contrast * 0.5 };
            } else if yy <= horizon {
                v += 40.0;
            }
            for &(bx, by, bw, bh, bv) in &boxes {
                if (fx - bx).abs() < bw && (fy - by).abs() < bh {
                    v += bv - 128.0;
                }
            }
            let noise = (r.unit() - 0.5) * 24.0;
            for c in 0..3 {
                img[(c * h + y) * w + x] = (base[c] + v + noise).clamp(0.0, 255.0);
            }
        }
    }
    img
}

/// `n` normalised scenes `[1, 3, h, w]` from seeds `seed0..`.
fn scenes(seed0: u64, n: usize, h: usize, w: usize, norm: Normalization) -> Result<Vec<Tensor>, CliError> {
    let (scale, offset) = norm.affine()?;
    (0..n)
        .map(|i| {
            let mut v = scene(seed0 + i as u64, h, w);
            for c in 0..3 {
                for p in &mut v[c * h * w..(c + 1) * h * w] {
                    *p = *p * scale[c] + offset[c];
                }
            }
            Ok(Tensor::new(vec![1, 3, h, w], v)?)
        })
        .collect()
}

fn logits(model: &Arc<Model>, xs: &[Tensor]) -> Result<Vec<Vec<f32>>, CliError> {
    let mut s = model.session(SessionOptions { threads: 1, ..Default::default() })?;
    xs.iter().map(|x| Ok(s.run(x)?.into_data())).collect()
}

fn argmax(v: &[f32]) -> usize {
    v.iter().enumerate().fold((0, f32::NEG_INFINITY), |a, (i, &x)| if x > a.1 { (i, x) } else { a }).0
}

fn latency(model: &Arc<Model>, x: &Tensor, threads: usize, runs: usize) -> Result<f64, CliError> {
    let mut s = model.session(SessionOptions { threads, ..Default::default() })?;
    let mut out = vec![0.0f32; model.num_classes()];
    // Warm-up: first-touch page faults of the arena, caches and the thread pool.
    for _ in 0..20 {
        s.run_into(x.shape(), x.data(), &mut out)?;
    }
    let mut t: Vec<f64> = (0..runs.max(1))
        .map(|_| {
            let t0 = Instant::now();
            s.run_into(x.shape(), x.data(), &mut out).map(|_| t0.elapsed().as_secs_f64() * 1e3)
        })
        .collect::<Result<_, _>>()?;
    t.sort_by(|a, b| a.total_cmp(b));
    Ok(t[t.len() / 2])
}

/// The bundled float weights of each reported model (compiled in: [`crate::bundled`]).
const FIXTURES: [(&str, &[u8]); 2] =
    [("mobilenetv2_100", crate::bundled::MNV2_WEIGHTS), ("mobilenetv1_025", crate::bundled::MNV1_WEIGHTS)];

/// Most scenes per set (they are held in memory: 0.6 MB each at 224x224).
const MAX_SCENES: usize = 1000;

/// Runs `stairnet quant-report`.
pub fn run(a: &ReportArgs) -> Result<(), CliError> {
    for (name, v, max) in [
        ("calibration", a.calibration, MAX_SCENES),
        ("heldout", a.heldout, MAX_SCENES),
        ("runs", a.runs, 1_000_000),
    ] {
        if v == 0 || v > max {
            return Err(CliError(format!("--{name} {v}: must be in 1..={max}")));
        }
    }
    if let Some(p) = &a.output {
        crate::cli::check_output_path(p, &[])?;
    }
    if let Some(d) = a.dataset.as_ref().filter(|d| !d.is_dir()) {
        return Err(CliError(format!("--dataset {}: not a folder", d.display())));
    }
    let tmp = match &a.keep {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("stairnet-quant-report-{}", std::process::id())),
    };
    std::fs::create_dir_all(&tmp).map_err(|e| CliError(format!("{}: {e}", tmp.display())))?;
    let mut md = String::new();
    let mut counts = (0, 0);
    md.push_str("| model | format | weight bytes | top-1 agreement | logit SQNR (dB) | 1 thread (ms) | 2 threads (ms) | arena bytes |\n");
    md.push_str("|---|---|---:|---:|---:|---:|---:|---:|\n");
    let steps = FIXTURES.len() * (2 + QFormat::ALL.len());
    let mut progress = Progress::new("quant-report", Some(steps as u64));
    for (arch, fixture) in FIXTURES {
        progress.set_label(format!("quant-report: {arch}"));
        let file = match &a.dataset {
            Some(d) => read_weights(&d.join(format!("{arch}.safetensors")), "dataset")?,
            None => WeightFile::from_bytes(fixture)
                .map_err(|e| CliError(format!("bundled {arch} fixture: {e}")))?,
        };
        let mut opts = parse_isa(None)?;
        opts.record_layers = true;
        let float = Arc::new(models::build(Some(arch), &file, &opts)?);
        let (h, w) = float.info().default_input;
        let norm = float.info().normalization;
        let (cal, held) = match &a.dataset {
            Some(d) => (
                read_batches(&d.join(format!("{arch}.calibration.safetensors")))?,
                read_batches(&d.join(format!("{arch}.heldout.safetensors")))?,
            ),
            None => {
                (scenes(1_000_000, a.calibration, h, w, norm)?, scenes(2_000_000, a.heldout, h, w, norm)?)
            }
        };
        let Some((h, w)) = held.first().map(|x| (x.shape()[2], x.shape()[3])) else {
            return Err(CliError(format!("{arch}: no held-out inputs")));
        };
        counts = (cal.len(), held.len());
        let ranges = calibrate(&float, || cal.iter().cloned().map(Ok), Method::MinMax, 0)?;
        progress.tick();
        let reference = logits(&float, &held)?;
        let float_bytes: usize =
            float.source_layers().iter().map(|l| 4 * (l.weight.len() + l.bias.len())).sum();
        let mut rows: Vec<(String, usize, Arc<Model>)> = vec![("float32".into(), float_bytes, float.clone())];
        for format in QFormat::ALL {
            let tensors = quantized_tensors(&float, format, Some(&ranges))?;
            let q = tmp.join(format!("{arch}_{}.safetensors", format.name()));
            write_quantized(
                &q,
                &tensors,
                format,
                arch,
                Rounding::Double,
                Some(&ranges),
                "minmax",
                &BTreeMap::new(),
            )?;
            let bytes = tensors.iter().map(|t| t.data.len()).sum();
            let model =
                Arc::new(models::load(Some(arch), &q, &parse_isa(None)?).map_err(|e| in_file(&q, e))?);
            rows.push((format.name().into(), bytes, model));
        }
        for (name, bytes, model) in rows {
            let out = logits(&model, &held)?;
            let agree = out.iter().zip(&reference).filter(|(o, r)| argmax(o) == argmax(r)).count();
            let (mut sig, mut noise) = (0f64, 0f64);
            for (o, r) in out.iter().zip(&reference) {
                for (a, b) in o.iter().zip(r) {
                    sig += (*b as f64).powi(2);
                    noise += (*a as f64 - *b as f64).powi(2);
                }
            }
            let sqnr =
                if noise > 0.0 { format!("{:.1}", 10.0 * (sig / noise).log10()) } else { "exact".into() };
            let t1 = latency(&model, &held[0], 1, a.runs)?;
            let t2 = latency(&model, &held[0], 2, a.runs)?;
            let mut s = model.session(SessionOptions { threads: 1, ..Default::default() })?;
            s.prepare(1, h, w)?;
            progress.tick();
            md.push_str(&format!(
                "| {arch} {h}x{w} | {name} | {} | {}/{} ({:.1}%) | {sqnr} | {t1:.3} | {t2:.3} | {} |\n",
                crate::cli::group(bytes as u64),
                agree,
                out.len(),
                100.0 * agree as f64 / out.len() as f64,
                crate::cli::group(s.arena_bytes() as u64)
            ));
        }
    }
    drop(progress);
    if a.keep.is_none() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    let source = match &a.dataset {
        Some(d) => format!("models and inputs: {} (tools/reference/train_synthetic.py)", d.display()),
        None => "models: the bundled random-init fixtures; inputs: seeded synthetic scenes".into(),
    };
    md = format!("{source}; {} calibration and {} held-out inputs per model, min/max calibration, double rounding\n\n{md}", counts.0, counts.1);
    crate::outln!("{md}");
    if let Some(p) = &a.output {
        let tmp_out = p.with_extension("tmp");
        std::fs::write(&tmp_out, &md).map_err(|e| CliError(format!("{}: {e}", tmp_out.display())))?;
        std::fs::rename(&tmp_out, p).map_err(|e| CliError(format!("{}: {e}", p.display())))?;
    }
    Ok(())
}
