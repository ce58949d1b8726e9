//! `stairnet quantize`: post-training quantization into the formats of QUANTIZED.md.

use crate::cli::{arch_help, build_model, check_threads, parse_isa, CliError, DEFAULT_THREADS};
use crate::files::{in_file, plural, read_weights, walk_images};
use crate::progress::Progress;
use clap::Args;
use stairnet_engine::image_input::{self, ImageError, ImageLimits};
use stairnet_engine::quant::calibrate::{calibrate, Method};
use stairnet_engine::quant::write::{quantized_tensors, write_quantized, OwnedTensor};
use stairnet_engine::quant::QFormat;
use stairnet_engine::weight_file::{DType, WeightFile};
use stairnet_engine::{Error, Model, Tensor, DEFAULT_MAX_MEMORY};
use stairnet_models as models;
use stairnet_ops::quant::Rounding;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Arguments of `stairnet quantize`.
#[derive(Args, Clone)]
pub struct QuantizeArgs {
    #[arg(long, help = arch_help())]
    pub arch: Option<String>,
    /// Float weight file (a PyTorch state_dict).
    #[arg(long)]
    pub weights: PathBuf,
    /// Format: f16, dynamic-int8, int16x8 or int8.
    #[arg(long)]
    pub mode: String,
    /// Representative inputs: a folder of images (walked recursively, in name order; other
    /// files skipped), or a safetensors file with tensor `input` [N, 3, H, W] (F32 or F16,
    /// normalised as `stairnet run` reads it). Needed by int8 and int16x8.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Output file (written atomically).
    #[arg(long)]
    pub output: PathBuf,
    /// Clip activation ranges at this two-sided percentile (e.g. 99.99) instead of min/max.
    #[arg(long)]
    pub percentile: Option<f64>,
    /// Requantisation rounding recorded for the integer kernels: double (stock TFLite) or single.
    #[arg(long, default_value = "double")]
    pub rounding: String,
    /// Square size images are resized to; default: the model's input size.
    #[arg(long)]
    pub input_size: Option<usize>,
    /// Worker threads for calibration (0 = all cores).
    #[arg(long, default_value_t = DEFAULT_THREADS)]
    pub threads: usize,
}

/// Calibration batches, produced again for every pass.
enum Source {
    /// One tensor `[N, 3, H, W]`, fed one image at a time.
    Tensor(Tensor),
    /// Image files, preprocessed to `h x w`.
    Images(Vec<PathBuf>, usize, usize),
}

fn read_calibration(path: &Path, model: &Model, size: Option<usize>) -> Result<Source, CliError> {
    if path.is_dir() {
        let (files, skipped) = walk_images(path)?;
        if files.is_empty() {
            return Err(CliError(format!(
                "--calibration {}: no images in this folder ({} not PNG, JPEG, BMP or PNM by content)",
                path.display(),
                plural(skipped, "file", "files")
            )));
        }
        if skipped > 0 {
            eprintln!(
                "stairnet quantize: skipped {} in {} (not PNG, JPEG, BMP or PNM by content)",
                plural(skipped, "file", "files"),
                path.display()
            );
        }
        let (h, w) = size.map_or(model.info().default_input, |s| (s, s));
        return Ok(Source::Images(files, h, w));
    }
    let file = read_weights(path, "calibration")?;
    let t =
        file.get("input").ok_or_else(|| CliError(format!("{}: no tensor named `input`", path.display())))?;
    if !matches!(t.dtype, DType::F32 | DType::F16) || t.shape.len() != 4 {
        return Err(CliError(format!(
            "{}: tensor `input` must be F32 or F16 [N, C, H, W], found {} {:?}",
            path.display(),
            t.dtype.name(),
            t.shape
        )));
    }
    let data = t.to_f32().map_err(|e| in_file(path, e))?;
    Tensor::new(t.shape.clone(), data).map(Source::Tensor).map_err(|e| in_file(path, e))
}

impl Source {
    /// Height and width of the inputs.
    fn size(&self) -> (usize, usize) {
        match self {
            Source::Tensor(t) => (t.shape()[2], t.shape()[3]),
            Source::Images(_, h, w) => (*h, *w),
        }
    }

    /// Number of calibration inputs.
    fn len(&self) -> usize {
        match self {
            Source::Tensor(t) => t.shape()[0],
            Source::Images(files, ..) => files.len(),
        }
    }

    fn batches(&self, model: &Model) -> Box<dyn Iterator<Item = Result<Tensor, Error>> + '_> {
        let norm = model.info().normalization;
        match self {
            Source::Tensor(t) => {
                let s = t.shape().to_vec();
                let per = s[1] * s[2] * s[3];
                Box::new((0..s[0]).map(move |i| {
                    Tensor::new(vec![1, s[1], s[2], s[3]], t.data()[i * per..(i + 1) * per].to_vec())
                }))
            }
            Source::Images(files, h, w) => {
                let limits = ImageLimits::default();
                Box::new(files.iter().enumerate().map(move |(index, p)| {
                    let in_file = |e: ImageError| {
                        Error::Image(ImageError::InFile {
                            index,
                            path: p.display().to_string(),
                            source: Box::new(e),
                        })
                    };
                    let img = image_input::read_image(p, &limits).map_err(in_file)?;
                    let chw = image_input::preprocess(&img, *h, *w, norm).map_err(in_file)?;
                    Tensor::new(vec![1, 3, *h, *w], chw)
                }))
            }
        }
    }
}

/// Calibration keeps every layer's output of one input at a time: refuses sizes whose
/// outputs would exceed the sessions' memory limit, before anything is allocated.
fn check_calibration_memory(model: &Model, (h, w): (usize, usize)) -> Result<(), CliError> {
    let bytes = model.layers(h, w)?.iter().fold(4 * 3 * (h as u64).saturating_mul(w as u64), |b, l| {
        b.saturating_add(4 * l.output.numel() as u64)
    });
    if bytes > DEFAULT_MAX_MEMORY {
        return Err(CliError(format!(
            "calibration at {h}x{w} would hold {} MiB of layer outputs, over the memory limit of {} MiB (use a smaller --input-size)",
            bytes.div_ceil(1 << 20),
            DEFAULT_MAX_MEMORY >> 20
        )));
    }
    Ok(())
}

/// Every tensor of `file` with float tensors converted to F16 (others unchanged).
fn f16_state_dict(file: &WeightFile) -> Result<Vec<OwnedTensor>, CliError> {
    file.names()
        .filter_map(|n| file.get(n))
        .map(|t| {
            Ok(if t.dtype.is_float() {
                let v = t.to_f32()?;
                OwnedTensor {
                    name: t.name.clone(),
                    dtype: DType::F16,
                    shape: t.shape.clone(),
                    data: v.iter().flat_map(|&x| half::f16::from_f32(x).to_bits().to_le_bytes()).collect(),
                }
            } else {
                OwnedTensor {
                    name: t.name.clone(),
                    dtype: t.dtype,
                    shape: t.shape.clone(),
                    data: t.data.clone(),
                }
            })
        })
        .collect()
}

/// Runs `stairnet quantize`.
pub fn run(a: &QuantizeArgs) -> Result<(), CliError> {
    let format = QFormat::from_name(&a.mode)
        .ok_or_else(|| CliError(format!("unknown --mode `{}` (f16, dynamic-int8, int16x8, int8)", a.mode)))?;
    let rounding = Rounding::from_name(&a.rounding)
        .ok_or_else(|| CliError(format!("unknown --rounding `{}` (double, single)", a.rounding)))?;
    let method = match a.percentile {
        None => Method::MinMax,
        Some(p) if p > 50.0 && p <= 100.0 => Method::Percentile(p),
        Some(p) => return Err(CliError(format!("--percentile {p:?} must be in (50, 100]"))),
    };
    let mut inputs: Vec<&Path> = vec![&a.weights];
    if let Some(c) = &a.calibration {
        inputs.push(c);
    }
    crate::cli::check_output_path(&a.output, &inputs)?;
    check_threads(a.threads)?;
    let mut opts = parse_isa(None)?;
    opts.record_layers = true;
    let file = read_weights(&a.weights, "weights")?;
    if QFormat::of_file(&file).map_err(|e| in_file(&a.weights, e))?.is_some() {
        return Err(CliError(format!(
            "{} is already quantized; quantize the float weights",
            a.weights.display()
        )));
    }
    let model = Arc::new(build_model(a.arch.as_deref(), &a.weights, &file, &opts)?);
    let arch = model.info().arch.clone();
    if !models::CONV_ARCHS.contains(&arch.as_str()) && format != QFormat::F16 {
        return Err(CliError(format!("{arch}: {} covers MobileNetV1/V2 only", format.name())));
    }
    let ranges = if format.integer() {
        let cal = a
            .calibration
            .as_ref()
            .ok_or_else(|| CliError(format!("--mode {} needs --calibration", format.name())))?;
        let src = read_calibration(cal, &model, a.input_size)?;
        check_calibration_memory(&model, src.size())?;
        // Calibration runs over the inputs once per pass; the progress line counts inputs.
        let progress = std::cell::RefCell::new(Progress::new("calibrating", None));
        let passes = std::cell::Cell::new(0usize);
        let batches = || {
            passes.set(passes.get() + 1);
            progress.borrow_mut().set_label(format!(
                "calibrating (pass {}, {} inputs)",
                passes.get(),
                src.len()
            ));
            src.batches(&model).inspect(|_| progress.borrow_mut().tick())
        };
        let ranges = calibrate(&model, batches, method, a.threads).map_err(|e| in_file(cal, e))?;
        drop(progress);
        Some(ranges)
    } else {
        None
    };
    let tensors = if format == QFormat::F16 && model.source_layers().is_empty() {
        // Architectures with layer norms and attention (MobileViT) keep their state_dict
        // names: every float tensor is stored as F16.
        f16_state_dict(&file)?
    } else {
        quantized_tensors(&model, format, ranges.as_ref())?
    };
    let mut extra = BTreeMap::new();
    extra.insert("stairnet.source".to_string(), a.weights.display().to_string());
    let unfolded = model.source_layers().is_empty();
    for (key, v) in file.metadata() {
        // A folded file has no batch norm left, so only the keys that still apply travel.
        if unfolded || key == "classes" || key == "preprocess" {
            extra.insert(key.clone(), v.clone());
        }
    }
    write_quantized(&a.output, &tensors, format, &arch, rounding, ranges.as_ref(), &method.name(), &extra)
        .map_err(|e| in_file(&a.output, e))?;
    let bytes: usize = tensors.iter().map(|t| t.data.len()).sum();
    eprintln!(
        "stairnet quantize: {arch} -> {} ({}, {} tensor bytes{})",
        a.output.display(),
        format.name(),
        crate::cli::group(bytes as u64),
        ranges.as_ref().map_or(String::new(), |r| format!(
            ", {}, {}",
            plural(r.samples, "calibration input", "calibration inputs"),
            method.name()
        ))
    );
    Ok(())
}
