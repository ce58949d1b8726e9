//! Argument parsing and the subcommands.

use crate::files::{in_file, plural, read_image, read_weights, walk_images};
use crate::progress::Progress;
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

/// The command line.
#[derive(Parser)]
#[command(
    name = "stairnet",
    version,
    about = "StairNet inference engine: run, classify, inspect, benchmark",
    after_help = architectures_help()
)]
pub struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

/// Every architecture `--arch` takes, for `--help`.
pub fn architectures_help() -> String {
    format!("Architectures: {}.", models::ARCHITECTURES.join(", "))
}

/// The `--arch` help: every architecture, and where the default comes from.
pub fn arch_help() -> String {
    format!("Architecture: {}; default: the weights' `arch` metadata", models::ARCHITECTURES.join(", "))
}

/// Default of every command's `--threads`: all cores.
pub const DEFAULT_THREADS: usize = 0;

/// Largest `--threads` accepted (above it, a typo rather than a machine).
pub const MAX_THREADS: usize = 1024;

/// Refuses an absurd `--threads` and warns (one line on stderr) when it is above the cores.
pub fn check_threads(threads: usize) -> Result<(), CliError> {
    if threads > MAX_THREADS {
        return Err(CliError(format!("--threads {threads}: at most {MAX_THREADS} (0 = all cores)")));
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    if threads > cores {
        eprintln!(
            "stairnet: warning: --threads {threads} is more than the {} here; outputs are the same, runs are slower",
            plural(cores, "core", "cores")
        );
    }
    Ok(())
}

#[derive(clap::Args, Clone)]
pub struct ModelArgs {
    #[arg(long, help = arch_help())]
    pub arch: Option<String>,
    /// Weight file (safetensors, as `save_file(model.state_dict())` writes it).
    #[arg(long)]
    pub weights: PathBuf,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = DEFAULT_THREADS)]
    pub threads: usize,
    /// Instruction set cap for the kernels (scalar, wide, avx2, avx512); default: best available.
    #[arg(long)]
    pub isa: Option<String>,
    /// Most memory for activations and state, e.g. 512M, 8G (plain numbers are MiB); a larger
    /// input fails with a one-line error before anything is allocated. Default 4G.
    #[arg(long, value_parser = parse_memory)]
    pub max_memory: Option<u64>,
}

impl ModelArgs {
    /// Session options of this command line.
    pub fn session_options(&self) -> SessionOptions {
        SessionOptions {
            threads: self.threads,
            max_memory: self.max_memory.unwrap_or(0),
            ..Default::default()
        }
    }
}

/// `--max-memory`: a byte count with a K, M or G suffix (powers of 1024), plain numbers MiB.
pub fn parse_memory(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let (num, mult) = match t.as_bytes().last() {
        Some(b'K' | b'k') => (&t[..t.len() - 1], 1u64 << 10),
        Some(b'M' | b'm') => (&t[..t.len() - 1], 1 << 20),
        Some(b'G' | b'g') => (&t[..t.len() - 1], 1 << 30),
        _ => (t, 1 << 20),
    };
    num.trim()
        .parse::<u64>()
        .ok()
        .and_then(|v| v.checked_mul(mult))
        .filter(|&v| v > 0)
        .ok_or_else(|| format!("{s:?} is not a memory size (e.g. 512M, 8G)"))
}

#[derive(Subcommand)]
pub enum Command {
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
        /// Machine-readable output: one JSON object with the classes in model order and, per
        /// image, probabilities and logits in that order.
        #[arg(long)]
        json: bool,
        /// Stop at the first image that cannot be classified (default: report it, go on,
        /// exit non-zero at the end).
        #[arg(long)]
        strict: bool,
        /// Images (PNG, JPEG, BMP, PNM; detected by content) or folders of them (walked
        /// recursively, in name order; other files skipped).
        #[arg(required = true)]
        images: Vec<PathBuf>,
    },
    /// Stream a temporal model frame by frame: the prediction after every frame. Either
    /// --input/--output (tensor `input` [N, T, 3, H, W] to `output` [N, T, classes]) or
    /// image files / one folder (name order), printed one line per frame.
    Stream {
        #[command(flatten)]
        model: ModelArgs,
        /// Input file holding tensor `input`, f32, [N, T, 3, H, W].
        #[arg(long, requires = "output", conflicts_with = "frames")]
        input: Option<PathBuf>,
        /// Output file; tensor `output`, f32, [N, T, classes] logits. Written atomically.
        #[arg(long, requires = "input")]
        output: Option<PathBuf>,
        /// Preprocessing of image frames (imagenet, keras, zero_one); default: the model's.
        #[arg(long)]
        preprocess: Option<String>,
        /// Square size image frames are resized to; default: the model's.
        #[arg(long)]
        input_size: Option<usize>,
        /// One JSON object per frame.
        #[arg(long)]
        json: bool,
        /// Image frames in order, or one folder (read in name order).
        frames: Vec<PathBuf>,
    },
    /// Describe a model: architecture, parameters, MACs, weight bytes, per-layer table.
    Info {
        #[arg(long, help = arch_help())]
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
        #[arg(long, default_value_t = DEFAULT_THREADS)]
        threads: usize,
    },
}

/// A usage error (unknown option, missing argument, bad number) as one line: clap's message
/// up to its usage block, joined.
pub fn usage_error(e: &clap::Error) -> String {
    let text = e.render().to_string();
    let parts: Vec<&str> = text
        .lines()
        .take_while(|l| !l.starts_with("Usage:"))
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    let msg = parts.join(" ");
    format!("{} (see --help)", msg.strip_prefix("error: ").unwrap_or(&msg))
}

/// Parses the command line: `Ok(None)` when clap printed help or the version.
pub fn parse() -> Result<Option<Cli>, String> {
    use clap::error::ErrorKind;
    match Cli::try_parse() {
        Ok(c) => Ok(Some(c)),
        Err(e) if matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion) => {
            e.exit();
        }
        Err(e) => Err(usage_error(&e)),
    }
}

/// Runs a parsed command line.
pub fn main(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        None => demo::run(DEFAULT_THREADS),
        Some(Command::Demo { threads }) => demo::run(threads),
        Some(Command::Run { model, input, output, allow_non_finite }) => {
            run(&model, &input, &output, allow_non_finite)
        }
        Some(Command::Classify { model, preprocess, input_size, json, strict, images }) => {
            classify(&model, preprocess.as_deref(), input_size, json, strict, &images)
        }
        Some(Command::Stream { model, input, output, preprocess, input_size, json, frames }) => stream(
            &model,
            input.as_deref().zip(output.as_deref()),
            preprocess.as_deref(),
            input_size,
            json,
            &frames,
        ),
        Some(Command::Info { arch, weights, input_size, json }) => {
            info(arch.as_deref(), &weights, input_size, json)
        }
        Some(Command::Bench(args)) => bench::run(&args),
        Some(Command::Quantize(args)) => quantize::run(&args),
        Some(Command::QuantReport(args)) => report::run(&args),
    }
}

/// Build options with `--isa` applied.
pub fn parse_isa(isa: Option<&str>) -> Result<BuildOptions, CliError> {
    let mut opts = BuildOptions::default();
    if let Some(s) = isa {
        opts.isa = stairnet_ops::Isa::from_suffix(s)
            .ok_or_else(|| CliError(format!("unknown --isa `{s}` (scalar, wide, avx2, avx512)")))?;
    }
    Ok(opts)
}

/// Builds `arch` from `weights`; errors name the weight file.
pub fn build_model(
    arch: Option<&str>,
    weights: &Path,
    file: &WeightFile,
    opts: &BuildOptions,
) -> Result<Model, CliError> {
    models::build(arch, file, opts).map_err(|e| in_file(weights, e))
}

/// Reads `--weights` and builds the model.
pub fn load_model(args: &ModelArgs) -> Result<Arc<Model>, CliError> {
    check_threads(args.threads)?;
    let opts = parse_isa(args.isa.as_deref())?;
    let file = read_weights(&args.weights, "weights")?;
    Ok(Arc::new(build_model(args.arch.as_deref(), &args.weights, &file, &opts)?))
}

/// How the weights are stored: the quantized format's name, else the dtype most float bytes
/// of the state_dict are stored in (`f32`, `f16`, `bf16`, `f64`).
pub fn format_label(model: &Model, file: &WeightFile) -> &'static str {
    if let Some(f) = model.format() {
        return f.name();
    }
    let mut bytes: BTreeMap<&'static str, usize> = BTreeMap::new();
    for t in file.names().filter_map(|n| file.get(n)) {
        let name = match t.dtype {
            DType::F64 => "f64",
            DType::F32 => "f32",
            DType::F16 => "f16",
            DType::BF16 => "bf16",
            _ => continue,
        };
        *bytes.entry(name).or_default() += t.data.len();
    }
    bytes.into_iter().max_by_key(|&(_, b)| b).map_or("f32", |(n, _)| n)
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
    let file = read_weights(path, "input")?;
    let t =
        file.get("input").ok_or_else(|| CliError(format!("{}: no tensor named `input`", path.display())))?;
    if t.dtype != DType::F32 {
        return Err(CliError(format!(
            "{}: tensor `input` has dtype {}, expected F32",
            path.display(),
            t.dtype.name()
        )));
    }
    let data = t.to_f32().map_err(|e| in_file(path, e))?;
    Tensor::new(t.shape.clone(), data).map_err(|e| in_file(path, e))
}

fn run(args: &ModelArgs, input: &Path, output: &Path, allow_non_finite: bool) -> Result<(), CliError> {
    check_output_path(output, &[input, &args.weights])?;
    let model = load_model(args)?;
    let x = read_input(input)?;
    let non_finite = if allow_non_finite { NonFinitePolicy::Propagate } else { NonFinitePolicy::Error };
    let mut session = model.session(SessionOptions { non_finite, ..args.session_options() })?;
    let y = session.run(&x).map_err(|e| in_file(input, e))?;
    let mut meta = BTreeMap::new();
    meta.insert("arch".to_string(), model.info().arch.clone());
    meta.insert("classes".to_string(), model.info().classes.join(","));
    weight_file::write_f32_atomic(output, &[("output", y.shape(), y.data())], &meta)
        .map_err(|e| in_file(output, e))?;
    Ok(())
}

/// The images of the `classify` arguments: files as given, folders walked recursively in
/// name order (non-images in folders skipped, with a count on stderr).
fn classify_inputs(args: &[PathBuf]) -> Result<Vec<PathBuf>, CliError> {
    let mut files = Vec::new();
    for a in args {
        if a.is_dir() {
            let (images, skipped) = walk_images(a)?;
            if images.is_empty() {
                return Err(CliError(format!(
                    "{}: no images in this folder ({} not PNG, JPEG, BMP or PNM by content)",
                    a.display(),
                    plural(skipped, "file", "files")
                )));
            }
            if skipped > 0 {
                eprintln!(
                    "stairnet: skipped {} in {} (not PNG, JPEG, BMP or PNM by content)",
                    plural(skipped, "file", "files"),
                    a.display()
                );
            }
            files.extend(images);
        } else {
            files.push(a.clone());
        }
    }
    Ok(files)
}

/// One classified image: probabilities and logits in model class order.
struct Classified {
    format: &'static str,
    best: usize,
    probs: Vec<f32>,
    logits: Vec<f32>,
}

fn classify_one(
    session: &mut stairnet_engine::Session,
    path: &Path,
    limits: &ImageLimits,
    (h, w): (usize, usize),
    norm: Normalization,
) -> Result<Classified, CliError> {
    let img = read_image(path, limits)?;
    let chw = image_input::preprocess(&img, h, w, norm).map_err(|e| in_file(path, e))?;
    let x = Tensor::new(vec![1, 3, h, w], chw).map_err(|e| in_file(path, e))?;
    let logits = session.run(&x).map_err(|e| in_file(path, e))?.into_data();
    let mut probs = logits.clone();
    stairnet_ops::f32::softmax::softmax_inplace(&mut probs);
    let (best, _) =
        probs
            .iter()
            .enumerate()
            .fold((0, f32::NEG_INFINITY), |acc, (i, &p)| if p > acc.1 { (i, p) } else { acc });
    Ok(Classified { format: img.format.name(), best, probs, logits })
}

fn classify(
    args: &ModelArgs,
    preprocess: Option<&str>,
    input_size: Option<usize>,
    json: bool,
    strict: bool,
    images: &[PathBuf],
) -> Result<(), CliError> {
    let model = load_model(args)?;
    let norm = match preprocess {
        None => model.info().normalization,
        Some(s) => Normalization::from_name(s)
            .ok_or_else(|| CliError(format!("unknown --preprocess `{s}` (imagenet, keras, zero_one)")))?,
    };
    let (h, w) = input_size.map_or(model.info().default_input, |s| (s, s));
    let files = classify_inputs(images)?;
    let limits = ImageLimits::default();
    let mut session = model.session(args.session_options())?;
    session.prepare(1, h, w)?;
    let classes = &model.info().classes;
    let mut results = Vec::new();
    let mut failed = 0usize;
    let mut progress = Progress::new("classifying", Some(files.len() as u64));
    for path in &files {
        match classify_one(&mut session, path, &limits, (h, w), norm) {
            Ok(c) => {
                if json {
                    results.push(json!({"image": path.display().to_string(), "format": c.format,
                        "class": classes[c.best], "index": c.best, "probabilities": c.probs, "logits": c.logits}));
                } else {
                    let parts: Vec<String> =
                        classes.iter().zip(&c.probs).map(|(c, v)| format!("{c}={v:.4}")).collect();
                    progress.clear();
                    crate::outln!(
                        "{}: {} ({:.4})  {}",
                        path.display(),
                        classes[c.best],
                        c.probs[c.best],
                        parts.join(" ")
                    );
                }
            }
            // One image given: its error is the command's error (one line).
            Err(e) if strict || files.len() == 1 => return Err(e),
            Err(e) => {
                failed += 1;
                progress.clear();
                eprintln!("stairnet: error: {e}");
                if json {
                    results.push(json!({"image": path.display().to_string(), "error": e.0}));
                }
            }
        }
        progress.tick();
    }
    drop(progress);
    if json {
        crate::outln!(
            "{}",
            json!({"arch": model.info().arch, "preprocess": norm.name(), "input_size": [h, w],
            "classes": classes, "results": results})
        );
    }
    if failed > 0 {
        return Err(CliError(format!(
            "{} of {} could not be classified",
            failed,
            plural(files.len(), "image", "images")
        )));
    }
    Ok(())
}

/// Frame `t` of every sequence of `[N, T, C, H, W]`, as `[N, C, H, W]`.
fn clip_frame(x: &Tensor, t: usize) -> Result<Tensor, CliError> {
    let s = x.shape();
    let per = s[2] * s[3] * s[4];
    let mut v = Vec::with_capacity(s[0] * per);
    for b in 0..s[0] {
        let start = (b * s[1] + t) * per;
        v.extend_from_slice(&x.data()[start..start + per]);
    }
    Ok(Tensor::new(vec![s[0], s[2], s[3], s[4]], v)?)
}

fn stream(
    args: &ModelArgs,
    files: Option<(&Path, &Path)>,
    preprocess: Option<&str>,
    input_size: Option<usize>,
    json: bool,
    frames: &[PathBuf],
) -> Result<(), CliError> {
    if let Some((input, output)) = files {
        check_output_path(output, &[input, &args.weights])?;
    } else if frames.is_empty() {
        return Err(CliError("stream: give --input and --output, or image frames (see --help)".into()));
    }
    let model = load_model(args)?;
    let mut st = model.stream(args.session_options())?;
    let classes = &model.info().classes;
    let k = classes.len();
    if let Some((input, output)) = files {
        let x = read_input(input)?;
        let s = x.shape().to_vec();
        if s.len() != 5 || s[1] == 0 {
            return Err(CliError(format!(
                "{}: tensor `input` has shape {s:?}, expected [N, T, 3, H, W] with T >= 1",
                input.display()
            )));
        }
        let mut out = vec![0.0f32; s[0] * s[1] * k];
        let mut progress = Progress::new("streaming", Some(s[1] as u64));
        for t in 0..s[1] {
            let y = st.push(&clip_frame(&x, t)?).map_err(|e| in_file(input, e))?;
            for b in 0..s[0] {
                out[(b * s[1] + t) * k..(b * s[1] + t + 1) * k]
                    .copy_from_slice(&y.data()[b * k..(b + 1) * k]);
            }
            progress.tick();
        }
        drop(progress);
        let mut meta = BTreeMap::new();
        meta.insert("arch".to_string(), model.info().arch.clone());
        meta.insert("classes".to_string(), classes.join(","));
        weight_file::write_f32_atomic(output, &[("output", &[s[0], s[1], k], &out)], &meta)
            .map_err(|e| in_file(output, e))?;
        return Ok(());
    }
    let norm = match preprocess {
        None => model.info().normalization,
        Some(p) => Normalization::from_name(p)
            .ok_or_else(|| CliError(format!("unknown --preprocess `{p}` (imagenet, keras, zero_one)")))?,
    };
    let (h, w) = input_size.map_or(model.info().default_input, |v| (v, v));
    let files = classify_inputs(frames)?;
    let limits = ImageLimits::default();
    for (i, path) in files.iter().enumerate() {
        let img = read_image(path, &limits)?;
        let chw = image_input::preprocess(&img, h, w, norm).map_err(|e| in_file(path, e))?;
        let x = Tensor::new(vec![1, 3, h, w], chw).map_err(|e| in_file(path, e))?;
        let logits = st.push(&x).map_err(|e| in_file(path, e))?.into_data();
        let mut probs = logits.clone();
        stairnet_ops::f32::softmax::softmax_inplace(&mut probs);
        let best = probs.iter().enumerate().fold(0, |b, (j, &p)| if p > probs[b] { j } else { b });
        if json {
            crate::outln!(
                "{}",
                json!({"frame": i, "image": path.display().to_string(), "class": classes[best], "index": best,
                "probabilities": probs, "logits": logits})
            );
        } else {
            let parts: Vec<String> = classes.iter().zip(&probs).map(|(c, v)| format!("{c}={v:.4}")).collect();
            crate::outln!(
                "{i:>5} {}: {} ({:.4})  {}",
                path.display(),
                classes[best],
                probs[best],
                parts.join(" ")
            );
        }
    }
    Ok(())
}

fn info(arch: Option<&str>, weights: &Path, input_size: Option<usize>, json: bool) -> Result<(), CliError> {
    let file = read_weights(weights, "weights")?;
    let model = Arc::new(build_model(arch, weights, &file, &BuildOptions::default())?);
    let i = &model.info();
    let (h, w) = input_size.map_or(i.default_input, |s| (s, s));
    let layers = model.layers(h, w)?;
    let macs: u64 = layers.iter().map(|l| l.macs).sum();
    let attn_macs = model.plan(1, h, w)?.attention_macs();
    let format = format_label(&model, &file);
    let file_bytes: u64 = file.names().filter_map(|n| file.get(n)).map(|t| t.data.len() as u64).sum();
    // The plan's sizes alone: nothing is allocated, so any size can be described.
    let arena = model.session(SessionOptions { threads: 1, ..Default::default() })?.plan_memory(1, h, w)?;
    let stream_state = model.stream_spec().map(|s| s.state_bytes(1)).transpose()?;
    let window = model.stream_spec().map(|s| s.window);
    let packed = model.packed_weight_bytes();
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
            "bn_eps": i.bn_eps, "preprocess": i.normalization.name(), "isa": model.isa().suffix(),
            "stream_state_bytes": stream_state, "stream_window": window.flatten(), "layers": rows})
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
    let per = if stream_state.is_some() { " per frame" } else { "" };
    crate::outln!("MACs              {}{per} at {h}x{w} (convolutions and linear layers)", group(macs));
    if attn_macs > 0 {
        crate::outln!("  attention       {} (q k^T and attention x v)", group(attn_macs));
    }
    crate::outln!("format            {format}");
    crate::outln!(
        "weight bytes      {} in file, {} packed in memory",
        group(file_bytes),
        group(packed as u64)
    );
    crate::outln!("activation arena  {} bytes at {h}x{w} batch 1", group(arena));
    if let Some(b) = stream_state {
        let how = match window.flatten() {
            Some(w) => format!("the features of the last {w} frames"),
            None => "the LSTM state".to_string(),
        };
        crate::outln!("stream state      {} bytes per stream ({how})", group(b));
    }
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
