//! Argument parsing and the subcommands.

use crate::{bench, demo, quantize, report};
use clap::{Parser, Subcommand};
use serde_json::json;
use stairnet_engine::image_input::{self, ImageLimits, Normalization};
use stairnet_engine::weight_file::{self, DType, WeightFile};
use stairnet_engine::{Model, NonFinitePolicy, SessionOptions, Tensor};
use stairnet_models::{self as models, BuildOptions};
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A CLI failure: a one-line message.
#[derive(Debug)]
pub struct CliError(pub String);

impl fmt::Display for CliError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl From<stairnet_engine::Error> for CliError {
    fn from(e: stairnet_engine::Error) -> Self {
        CliError(e.to_string())
    }
}

impl From<weight_file::WeightFileError> for CliError {
    fn from(e: weight_file::WeightFileError) -> Self {
        CliError(e.to_string())
    }
}

impl From<image_input::ImageError> for CliError {
    fn from(e: image_input::ImageError) -> Self {
        CliError(e.to_string())
    }
}

#[derive(Parser)]
#[command(name = "stairnet", version, about = "StairNet inference engine: run, classify, inspect, benchmark")]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(clap::Args, Clone)]
pub struct ModelArgs {
    /// Architecture (mobilenetv2_100, mobilenet_v2); default: the weights' `arch` metadata.
    #[arg(long)]
    pub arch: Option<String>,
    /// Weight file (safetensors, as `save_file(model.state_dict())` writes it).
    #[arg(long)]
    pub weights: PathBuf,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Instruction set cap for the kernels (scalar, wide, avx2, avx512); default: best available.
    #[arg(long)]
    pub isa: Option<String>,
}

#[derive(Subcommand)]
enum Command {
    /// Run a model on a safetensors input tensor `input` (f32 NCHW); write logits as `output`.
    Run {
        #[command(flatten)]
        model: ModelArgs,
        /// Input file holding tensor `input`, f32, [N, C, H, W].
        #[arg(long)]
        input: PathBuf,
        /// Output file; tensor `output`, f32, [N, classes]. Written atomically.
        #[arg(long)]
        output: PathBuf,
        /// Let NaN/Inf through instead of rejecting them.
        #[arg(long)]
        allow_non_finite: bool,
    },
    /// Classify images: centre crop, resize, normalise, print class probabilities.
    Classify {
        #[command(flatten)]
        model: ModelArgs,
        /// Preprocessing: imagenet (timm/torchvision), keras ([-1, 1]) or zero_one ([0, 1]);
        /// default: the weights' `preprocess` metadata, else imagenet.
        #[arg(long)]
        preprocess: Option<String>,
        /// Square input size; default: the model's.
        #[arg(long)]
        input_size: Option<usize>,
        /// Machine-readable output (one JSON object).
        #[arg(long)]
        json: bool,
        /// Images (PNG, JPEG, BMP, PNM; detected by content).
        #[arg(required = true)]
        images: Vec<PathBuf>,
    },
    /// Describe a model: architecture, parameters, MACs, weight bytes, per-layer table.
    Info {
        /// Architecture; default: the weights' `arch` metadata.
        #[arg(long)]
        arch: Option<String>,
        /// Weight file.
        #[arg(long)]
        weights: PathBuf,
        /// Square input size for shapes and MACs; default: the model's.
        #[arg(long)]
        input_size: Option<usize>,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
    /// Benchmark batch-1 latency (random weights unless --weights is given).
    Bench(bench::BenchArgs),
    /// Post-training quantization: f16, dynamic-int8, int16x8 or int8 (see QUANTIZED.md).
    Quantize(quantize::QuantizeArgs),
    /// The table of compression formats (bytes, top-1 agreement, SQNR, latency) for the bundled
    /// MobileNetV2 and MobileNetV1-0.25.
    QuantReport(report::ReportArgs),
    /// Run the bundled MobileNetV2 fixture and compare with the PyTorch reference.
    Demo {
        /// Worker threads (0 = all cores).
        #[arg(long, default_value_t = 0)]
        threads: usize,
    },
}

pub fn main() -> Result<(), CliError> {
    let cli = Cli::parse();
    match cli.command {
        None => demo::run(0),
        Some(Command::Demo { threads }) => demo::run(threads),
        Some(Command::Run { model, input, output, allow_non_finite }) => {
            run(&model, &input, &output, allow_non_finite)
        }
        Some(Command::Classify { model, preprocess, input_size, json, images }) => {
            classify(&model, preprocess.as_deref(), input_size, json, &images)
        }
        Some(Command::Info { arch, weights, input_size, json }) => {
            info(arch.as_deref(), &weights, input_size, json)
        }
        Some(Command::Bench(args)) => bench::run(&args),
        Some(Command::Quantize(args)) => quantize::run(&args),
        Some(Command::QuantReport(args)) => report::run(&args),
    }
}

pub fn parse_isa(isa: Option<&str>) -> Result<BuildOptions, CliError> {
    let mut opts = BuildOptions::default();
    if let Some(s) = isa {
        opts.isa = stairnet_ops::Isa::from_suffix(s)
            .ok_or_else(|| CliError(format!("unknown --isa `{s}` (scalar, wide, avx2, avx512)")))?;
    }
    Ok(opts)
}

pub fn load_model(args: &ModelArgs) -> Result<Arc<Model>, CliError> {
    let opts = parse_isa(args.isa.as_deref())?;
    let file = WeightFile::read(&args.weights)?;
    Ok(Arc::new(models::build(args.arch.as_deref(), &file, &opts)?))
}

/// Checks that `output` can be written (its directory exists, it is not the input) before
/// any compute.
pub fn check_output_path(output: &Path, inputs: &[&Path]) -> Result<(), CliError> {
    let dir = match output.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if !dir.is_dir() {
        return Err(CliError(format!("output directory {} does not exist", dir.display())));
    }
    if output.is_dir() {
        return Err(CliError(format!("output {} is a directory", output.display())));
    }
    let out_c = std::fs::canonicalize(output).ok();
    for i in inputs {
        let same = out_c.is_some() && std::fs::canonicalize(i).ok() == out_c;
        if same {
            return Err(CliError(format!("output {} is also an input", output.display())));
        }
    }
    Ok(())
}

/// Reads tensor `input` (F32, rank 4) from a safetensors file.
pub fn read_input(path: &Path) -> Result<Tensor, CliError> {
    let file = WeightFile::read(path)?;
    let t =
        file.get("input").ok_or_else(|| CliError(format!("{}: no tensor named `input`", path.display())))?;
    if t.dtype != DType::F32 {
        return Err(CliError(format!(
            "{}: tensor `input` has dtype {}, expected F32",
            path.display(),
            t.dtype.name()
        )));
    }
    Ok(Tensor::new(t.shape.clone(), t.to_f32()?)?)
}

fn run(args: &ModelArgs, input: &Path, output: &Path, allow_non_finite: bool) -> Result<(), CliError> {
    check_output_path(output, &[input, &args.weights])?;
    let model = load_model(args)?;
    let x = read_input(input)?;
    let non_finite = if allow_non_finite { NonFinitePolicy::Propagate } else { NonFinitePolicy::Error };
    let mut session =
        model.session(SessionOptions { threads: args.threads, non_finite, ..Default::default() })?;
    let y = session.run(&x)?;
    let mut meta = BTreeMap::new();
    meta.insert("arch".to_string(), model.info().arch.clone());
    meta.insert("classes".to_string(), model.info().classes.join(","));
    weight_file::write_f32_atomic(output, &[("output", y.shape(), y.data())], &meta)?;
    Ok(())
}

fn classify(
    args: &ModelArgs,
    preprocess: Option<&str>,
    input_size: Option<usize>,
    json: bool,
    images: &[PathBuf],
) -> Result<(), CliError> {
    let model = load_model(args)?;
    let norm = match preprocess {
        None => model.info().normalization,
        Some(s) => Normalization::from_name(s)
            .ok_or_else(|| CliError(format!("unknown --preprocess `{s}` (imagenet, keras, zero_one)")))?,
    };
    let (h, w) = input_size.map_or(model.info().default_input, |s| (s, s));
    let limits = ImageLimits::default();
    let mut session = model.session(SessionOptions { threads: args.threads, ..Default::default() })?;
    let mut results = Vec::new();
    for path in images {
        let img = image_input::read_image(path, &limits)?;
        let chw = image_input::preprocess(&img, h, w, norm)?;
        let x = Tensor::new(vec![1, 3, h, w], chw)?;
        let logits = session.run(&x)?;
        let mut probs = logits.data().to_vec();
        stairnet_ops::f32::softmax::softmax_inplace(&mut probs);
        let (best, _) =
            probs
                .iter()
                .enumerate()
                .fold((0, f32::NEG_INFINITY), |acc, (i, &p)| if p > acc.1 { (i, p) } else { acc });
        results.push((path.display().to_string(), img.format.name(), best, probs));
    }
    let classes = &model.info().classes;
    if json {
        let items: Vec<_> = results
            .iter()
            .map(|(p, fmt, best, probs)| {
                let pm: serde_json::Map<String, serde_json::Value> =
                    classes.iter().zip(probs).map(|(c, &v)| (c.clone(), json!(v))).collect();
                json!({"image": p, "format": fmt, "class": classes[*best], "index": best, "probabilities": pm})
            })
            .collect();
        crate::outln!(
            "{}",
            json!({"arch": model.info().arch, "preprocess": norm.name(), "input_size": [h, w], "results": items})
        );
    } else {
        for (p, _, best, probs) in &results {
            let parts: Vec<String> = classes.iter().zip(probs).map(|(c, v)| format!("{c}={v:.4}")).collect();
            crate::outln!("{p}: {} ({:.4})  {}", classes[*best], probs[*best], parts.join(" "));
        }
    }
    Ok(())
}

fn info(arch: Option<&str>, weights: &Path, input_size: Option<usize>, json: bool) -> Result<(), CliError> {
    let file = WeightFile::read(weights)?;
    let model = Arc::new(models::build(arch, &file, &BuildOptions::default())?);
    let i = &model.info();
    let (h, w) = input_size.map_or(i.default_input, |s| (s, s));
    let layers = model.layers(h, w)?;
    let macs: u64 = layers.iter().map(|l| l.macs).sum();
    let attn_macs = model.plan(1, h, w)?.attention_macs();
    let format = model.format().map_or("f32", |f| f.name());
    let file_bytes: u64 = file.names().filter_map(|n| file.get(n)).map(|t| t.data.len() as u64).sum();
    let mut session = model.session(SessionOptions { threads: 1, ..Default::default() })?;
    session.prepare(1, h, w)?;
    let arena = session.arena_bytes();
    let packed = model.quant().map_or(model.packed_weight_bytes(), |q| q.weight_bytes);
    if json {
        let rows: Vec<_> = layers
            .iter()
            .map(|l| {
                json!({"name": l.name, "kind": l.kind, "kernel": l.kernel, "stride": l.stride,
                "input": [l.input.h(), l.input.w(), l.input.c()], "output": [l.output.h(), l.output.w(), l.output.c()],
                "params": l.params, "macs": l.macs, "residual": l.residual})
            })
            .collect();
        crate::outln!(
            "{}",
            json!({"arch": i.arch, "classes": i.classes, "params": i.params,
            "params_with_bn_stats": i.params + i.bn_running_stats, "macs": macs, "attention_macs": attn_macs, "input_size": [h, w],
            "weight_bytes_file": file_bytes, "weight_bytes_packed": packed, "format": format, "arena_bytes": arena,
            "bn_eps": i.bn_eps, "preprocess": i.normalization.name(), "isa": model.isa().suffix(), "layers": rows})
        );
        return Ok(());
    }
    crate::outln!("architecture      {}", i.arch);
    crate::outln!("classes           {}", i.classes.join(", "));
    crate::outln!("parameters        {} (PyTorch count)", group(i.params));
    crate::outln!(
        "  with BN stats   {} (Keras count: + running mean/var)",
        group(i.params + i.bn_running_stats)
    );
    crate::outln!("MACs              {} at {h}x{w} (convolutions and linear layers)", group(macs));
    if attn_macs > 0 {
        crate::outln!("  attention       {} (q k^T and attention x v)", group(attn_macs));
    }
    crate::outln!("format            {format}");
    crate::outln!(
        "weight bytes      {} in file, {} packed in memory",
        group(file_bytes),
        group(packed as u64)
    );
    crate::outln!("activation arena  {} bytes at {h}x{w} batch 1", group(arena as u64));
    crate::outln!("batch-norm eps    {}", i.bn_eps);
    crate::outln!("preprocess        {}", i.normalization.name());
    crate::outln!("kernels           {}", model.isa().suffix());
    crate::outln!();
    crate::outln!(
        "{:<28} {:<16} {:>6} {:>6} {:>16} {:>16} {:>10} {:>14}",
        "layer",
        "kind",
        "kernel",
        "stride",
        "input HxWxC",
        "output HxWxC",
        "params",
        "MACs"
    );
    for l in &layers {
        let k = l.kernel.map_or("-".into(), |(a, b)| format!("{a}x{b}"));
        let s = l.stride.map_or("-".into(), |(a, _)| a.to_string());
        let kind = if l.residual { format!("{}+res", l.kind) } else { l.kind.to_string() };
        crate::outln!(
            "{:<28} {:<16} {:>6} {:>6} {:>16} {:>16} {:>10} {:>14}",
            l.name,
            kind,
            k,
            s,
            format!("{}x{}x{}", l.input.h(), l.input.w(), l.input.c()),
            format!("{}x{}x{}", l.output.h(), l.output.w(), l.output.c()),
            group(l.params),
            group(l.macs)
        );
    }
    Ok(())
}

/// 2228996 -> "2,228,996".
pub fn group(v: u64) -> String {
    let s = v.to_string();
    let mut out = String::new();
    for (i, ch) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(ch);
    }
    out
}
