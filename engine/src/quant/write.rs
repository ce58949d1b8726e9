//! Writing a quantized file (QUANTIZED.md) from a float model's folded layers and
//! calibrated ranges.

use super::calibrate::Ranges;
use super::{QFormat, FORMAT_KEY};
use crate::error::Error;
use crate::graph::Graph;
use crate::model::Model;
use crate::weight_file::{write_atomic, DType, TensorToWrite};
use stairnet_ops::quant::requant::round_half_away;
use stairnet_ops::quant::{QuantParams, Rounding};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Layers with fewer weights than this stay float in `dynamic-int8` (the TFLite converter's
/// default threshold).
pub const DYNAMIC_MIN_ELEMENTS: usize = 1024;

/// One tensor to write, owning its bytes.
#[derive(Clone, Debug)]
pub struct OwnedTensor {
    /// Name.
    pub name: String,
    /// Element type.
    pub dtype: DType,
    /// Shape.
    pub shape: Vec<usize>,
    /// Little-endian bytes.
    pub data: Vec<u8>,
}

fn f32s(name: String, shape: Vec<usize>, v: &[f32]) -> OwnedTensor {
    OwnedTensor { name, dtype: DType::F32, shape, data: v.iter().flat_map(|x| x.to_le_bytes()).collect() }
}

fn f16s(name: String, shape: Vec<usize>, v: &[f32]) -> OwnedTensor {
    let data = v.iter().flat_map(|&x| half::f16::from_f32(x).to_bits().to_le_bytes()).collect();
    OwnedTensor { name, dtype: DType::F16, shape, data }
}

fn scalar_params(prefix: &str, q: QuantParams) -> [OwnedTensor; 2] {
    let (s, z) = if prefix == "input" {
        ("input.scale".to_string(), "input.zero_point".to_string())
    } else {
        (format!("{prefix}_scale"), format!("{prefix}_zero_point"))
    };
    [
        f32s(s, vec![1], &[q.scale]),
        OwnedTensor { name: z, dtype: DType::I32, shape: vec![1], data: q.zero_point.to_le_bytes().to_vec() },
    ]
}

/// Symmetric per-output-channel int8 weights (QUANTIZATION.md §1): `(q, scales)` with
/// `scale[c] = max|w[c]| / 127` and `q = round_half_away(w / scale[c])` in [-127, 127].
pub fn quantize_weights(w: &[f32], cout: usize) -> (Vec<i8>, Vec<f32>) {
    let per = w.len() / cout.max(1);
    let mut q = Vec::with_capacity(w.len());
    let mut scales = Vec::with_capacity(cout);
    for ch in w.chunks(per.max(1)).take(cout) {
        let s = QuantParams::int8_weight_scale(ch);
        scales.push(s);
        q.extend(ch.iter().map(|&x| round_half_away(x as f64 / s as f64).clamp(-127.0, 127.0) as i8));
    }
    (q, scales)
}

/// The tensors of a quantized file for `model` (built with its folded layers recorded) in
/// `format`; `ranges` is required for the integer formats.
///
/// # Errors
/// [`Error::InvalidConfig`] when the model kept no layers or ranges are missing.
pub fn quantized_tensors(
    model: &Model,
    format: QFormat,
    ranges: Option<&Ranges>,
) -> Result<Vec<OwnedTensor>, Error> {
    if model.source_layers().is_empty() {
        return Err(Error::InvalidConfig {
            key: "quantize".into(),
            reason: format!("{} kept no folded layers to quantize", model.info().arch),
        });
    }
    let graph: &Graph = model.graph();
    let mut params: HashMap<String, QuantParams> = HashMap::new();
    let mut out = Vec::new();
    let act = |lo: f32, hi: f32| match format {
        QFormat::Int16x8 => QuantParams::int16_from_range(lo, hi),
        _ => QuantParams::int8_from_range(lo, hi),
    };
    if format.integer() {
        let r = ranges.ok_or_else(|| Error::InvalidConfig {
            key: "calibration".into(),
            reason: format!("{} needs calibration ranges", format.name()),
        })?;
        let q = act(r.input.0, r.input.1);
        params.insert("input".into(), q);
        out.extend(scalar_params("input", q));
        for (i, node) in graph.nodes.iter().enumerate() {
            let (lo, hi) = r.nodes[i];
            let q = act(lo, hi);
            params.insert(node.name.clone(), q);
            out.extend(scalar_params(&format!("{}.output", node.name), q));
            if let Some(Some((lo, hi))) = r.conv_out.get(i) {
                out.extend(scalar_params(&format!("{}.conv_output", node.name), act(*lo, *hi)));
            }
        }
    }
    for l in model.source_layers() {
        let cout = l.shape[0];
        let quantize_this = match format {
            QFormat::F16 => false,
            QFormat::DynamicInt8 => l.weight.len() >= DYNAMIC_MIN_ELEMENTS,
            _ => true,
        };
        if format == QFormat::F16 {
            out.push(f16s(format!("{}.weight", l.name), l.shape.clone(), &l.weight));
            out.push(f16s(format!("{}.bias", l.name), vec![cout], &l.bias));
            continue;
        }
        if !quantize_this {
            out.push(f32s(format!("{}.weight", l.name), l.shape.clone(), &l.weight));
            out.push(f32s(format!("{}.bias", l.name), vec![cout], &l.bias));
            continue;
        }
        let (q, scales) = quantize_weights(&l.weight, cout);
        out.push(OwnedTensor {
            name: format!("{}.weight", l.name),
            dtype: DType::I8,
            shape: l.shape.clone(),
            data: q.iter().map(|&v| v as u8).collect(),
        });
        out.push(f32s(format!("{}.weight_scale", l.name), vec![cout], &scales));
        match format {
            QFormat::DynamicInt8 => out.push(f32s(format!("{}.bias", l.name), vec![cout], &l.bias)),
            QFormat::Int8 | QFormat::Int16x8 => {
                let s_in = params.get(&l.input).copied().ok_or_else(|| Error::InvalidConfig {
                    key: l.name.clone(),
                    reason: format!("no quantization for its input `{}`", l.input),
                })?;
                let qb: Vec<i64> = l
                    .bias
                    .iter()
                    .zip(&scales)
                    .map(|(&b, &s)| round_half_away(b as f64 / (s_in.scale as f64 * s as f64)) as i64)
                    .collect();
                let (dtype, data) = if format == QFormat::Int8 {
                    let v: Vec<u8> = qb
                        .iter()
                        .flat_map(|&b| (b.clamp(i32::MIN as i64, i32::MAX as i64) as i32).to_le_bytes())
                        .collect();
                    (DType::I32, v)
                } else {
                    (DType::I64, qb.iter().flat_map(|b| b.to_le_bytes()).collect())
                };
                out.push(OwnedTensor { name: format!("{}.bias", l.name), dtype, shape: vec![cout], data });
            }
            QFormat::F16 => {}
        }
    }
    Ok(out)
}

/// Writes `tensors` atomically to `path` with the metadata of QUANTIZED.md.
#[allow(clippy::too_many_arguments)] // each argument is one metadata fact
///
/// # Errors
/// [`Error::WeightFile`] on any I/O or validation error; nothing is left at `path` then.
pub fn write_quantized(
    path: &Path,
    tensors: &[OwnedTensor],
    format: QFormat,
    arch: &str,
    rounding: Rounding,
    ranges: Option<&Ranges>,
    method: &str,
    extra: &BTreeMap<String, String>,
) -> Result<(), Error> {
    let mut meta = extra.clone();
    meta.insert(FORMAT_KEY.into(), format.name().into());
    meta.insert("stairnet.format_version".into(), "1".into());
    meta.insert("arch".into(), arch.into());
    if format.integer() {
        meta.insert("stairnet.rounding".into(), rounding.name().into());
        meta.insert("stairnet.calibration".into(), method.into());
        if let Some(r) = ranges {
            meta.insert("stairnet.calibration_samples".into(), r.samples.to_string());
        }
    }
    let views: Vec<TensorToWrite<'_>> = tensors
        .iter()
        .map(|t| TensorToWrite { name: &t.name, dtype: t.dtype, shape: &t.shape, data: &t.data })
        .collect();
    write_atomic(path, &views, &meta).map_err(Error::WeightFile)
}
