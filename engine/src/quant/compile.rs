//! Compiling an `int8` / `int16x8` file into an integer program over the float graph.
//!
//! The float graph (built from the same file, weights dequantized) gives the topology, shapes
//! and kernel families; this module reads the integer tensors of QUANTIZED.md by node name,
//! turns scales into fixed-point multipliers (QUANTIZATION.md §2.1) and packs the int8
//! weights for the integer kernels.

use super::{is_activation_tensor, QFormat};
use crate::error::{Error, TensorProblem};
use crate::graph::{ConvWeights, Graph, Op};
use crate::weight_file::{DType, RawTensor, WeightFile};
use stairnet_ops::quant::conv::PackedQConv;
use stairnet_ops::quant::dwconv::PackedQDw;
use stairnet_ops::quant::gemm::PackedQB;
use stairnet_ops::quant::i16::{PackedQB16, PackedQConv16, PackedQDw16};
use stairnet_ops::quant::requant::{activation_range, quantize_multiplier};
use stairnet_ops::quant::{AddParams, QuantParams, Requant, Rounding};
use stairnet_ops::Isa;
use std::collections::{BTreeSet, HashMap};

/// Integer weights of one layer, packed for its kernel family.
#[derive(Debug)]
pub enum QWeights {
    /// int8 activations, 1x1 convolution or linear layer.
    Gemm8(PackedQB),
    /// int8 activations, depthwise.
    Depthwise8(PackedQDw),
    /// int8 activations, dense convolution.
    Conv8(PackedQConv),
    /// int16 activations, 1x1 convolution or linear layer.
    Gemm16(PackedQB16),
    /// int16 activations, depthwise.
    Depthwise16(PackedQDw16),
    /// int16 activations, dense convolution.
    Conv16(PackedQConv16),
}

/// Integer biases: int32 for int8 activations, int64 for int16.
#[derive(Clone, Debug)]
pub enum QBias {
    /// `int8` format.
    I32(Vec<i32>),
    /// `int16x8` format.
    I64(Vec<i64>),
}

/// A layer of the integer program.
#[derive(Debug)]
pub struct QLayer {
    /// Packed weights.
    pub weights: QWeights,
    /// Bias (scale `s_in * s_w[c]`).
    pub bias: QBias,
    /// Zero point of the input value.
    pub zp_in: i32,
    /// Accumulator to output (the conv output before a residual add, if any).
    pub requant: Requant,
    /// The fused residual ADD (`a` = this layer's requantized output, `b` = the residual).
    pub add: Option<AddParams>,
    /// Number of int8 weights.
    pub weight_len: usize,
}

/// The integer op of one graph node.
#[derive(Debug)]
pub enum QOp {
    /// A convolution or linear layer.
    Layer(Box<QLayer>),
    /// Global average pooling (TFLite MEAN): input and output parameters.
    Mean {
        /// Input quantization.
        input: QuantParams,
        /// Output quantization.
        output: QuantParams,
    },
}

/// One node of the integer program (same index as the graph node).
#[derive(Debug)]
pub struct QNode {
    /// The op.
    pub op: QOp,
    /// Quantization of the node's output value.
    pub out: QuantParams,
}

/// An integer program: one [`QNode`] per graph node.
#[derive(Debug)]
pub struct QModel {
    /// `int8` or `int16x8`.
    pub format: QFormat,
    /// Requantisation rounding.
    pub rounding: Rounding,
    /// Quantization of the graph input.
    pub input: QuantParams,
    /// Nodes, in graph order.
    pub nodes: Vec<QNode>,
    /// Bytes of integer weights and biases.
    pub weight_bytes: usize,
}

impl QModel {
    /// Activation integer range of the format.
    pub fn range(&self) -> (i32, i32) {
        range_of(self.format)
    }

    /// Quantization of the graph output.
    pub fn output(&self) -> QuantParams {
        self.nodes.last().map_or(self.input, |n| n.out)
    }
}

fn range_of(f: QFormat) -> (i32, i32) {
    match f {
        QFormat::Int16x8 => (-32768, 32767),
        _ => (-128, 127),
    }
}

/// Reads typed tensors of a quantized file, collecting problems.
struct Reader<'f> {
    file: &'f WeightFile,
    problems: Vec<TensorProblem>,
    used: BTreeSet<String>,
}

impl<'f> Reader<'f> {
    fn get(&mut self, name: &str, dtype: DType, shape: Option<&[usize]>) -> Option<&'f RawTensor> {
        let file = self.file;
        let Some(t) = file.get(name) else {
            self.problems.push(TensorProblem::Missing { tensor: name.to_string() });
            return None;
        };
        self.used.insert(name.to_string());
        if t.dtype != dtype {
            self.problems.push(TensorProblem::Dtype {
                tensor: name.to_string(),
                expected: dtype.name(),
                found: t.dtype,
            });
            return None;
        }
        if let Some(s) = shape {
            if t.shape != s {
                self.problems.push(TensorProblem::Shape {
                    tensor: name.to_string(),
                    expected: s.iter().map(|&d| Some(d)).collect(),
                    found: t.shape.clone(),
                });
                return None;
            }
        }
        Some(t)
    }

    fn params(&mut self, prefix: &str, format: QFormat) -> Option<QuantParams> {
        let (sname, zname) = if prefix == "input" {
            ("input.scale".to_string(), "input.zero_point".to_string())
        } else {
            (format!("{prefix}_scale"), format!("{prefix}_zero_point"))
        };
        let s = self.get(&sname, DType::F32, Some(&[1])).and_then(|t| t.to_f32().ok());
        let z = self.get(&zname, DType::I32, Some(&[1])).and_then(|t| t.to_i32().ok());
        let (s, z) = (s?[0], z?[0]);
        if !(s.is_finite() && s > 0.0) {
            self.problems.push(TensorProblem::Value {
                tensor: sname,
                index: 0,
                reason: format!("scale {s} is not positive and finite"),
            });
            return None;
        }
        let (lo, hi) = range_of(format);
        let zp_ok = if format == QFormat::Int16x8 { z == 0 } else { (lo..=hi).contains(&z) };
        if !zp_ok {
            let want = if format == QFormat::Int16x8 { "0 (symmetric int16)" } else { "in [-128, 127]" };
            self.problems.push(TensorProblem::Value {
                tensor: zname,
                index: 0,
                reason: format!("zero point {z} must be {want}"),
            });
            return None;
        }
        Some(QuantParams { scale: s, zero_point: z })
    }
}

/// The integer clamp of `act` for layer `name` ([`activation_range`]), or the error that the
/// integer kernels have no form of a non-clamp activation (SiLU, GELU, ...): refused when the
/// integer program is compiled rather than run as a wrong clamp.
fn integer_activation(
    name: &str,
    act: stairnet_ops::Activation,
    q: QuantParams,
    lo: i32,
    hi: i32,
    format: QFormat,
) -> Result<(i32, i32), Error> {
    activation_range(act, q, lo, hi).ok_or_else(|| Error::InvalidConfig {
        key: name.to_string(),
        reason: format!("activation {act:?} has no {} kernel (only None, ReLU and ReLU6 do)", format.name()),
    })
}

/// Compiles the integer program of `file` (format `format`, integer) over `graph`, packing
/// weights for `isa`.
///
/// # Errors
/// [`Error::WeightMismatch`] listing every missing, mis-typed or unusable tensor;
/// [`Error::InvalidConfig`] for an op without an integer kernel or a bad `stairnet.rounding`.
pub fn compile(
    graph: &Graph,
    file: &WeightFile,
    format: QFormat,
    isa: Isa,
    arch: &str,
) -> Result<QModel, Error> {
    let rounding = match file.metadata().get("stairnet.rounding") {
        None => Rounding::Double,
        Some(s) => Rounding::from_name(s.trim()).ok_or_else(|| Error::InvalidConfig {
            key: "stairnet.rounding".into(),
            reason: format!("unknown rounding {s:?} (double, single)"),
        })?,
    };
    let (lo, hi) = range_of(format);
    let mut r = Reader { file, problems: Vec::new(), used: BTreeSet::new() };
    let input = r.params("input", format);
    let mut value_params: HashMap<usize, QuantParams> = HashMap::new();
    if let Some(p) = input {
        value_params.insert(Graph::INPUT.0, p);
    }
    let mut nodes = Vec::with_capacity(graph.nodes.len());
    for node in &graph.nodes {
        let out = r.params(&format!("{}.output", node.name), format);
        let x = node.inputs.first().and_then(|v| value_params.get(&v.0).copied());
        let op = match &node.op {
            Op::Conv(c) if c.groups != 1 && !matches!(c.weights, ConvWeights::Depthwise(_)) => {
                return Err(Error::InvalidConfig {
                    key: node.name.clone(),
                    reason: format!(
                        "grouped convolution ({} groups) has no {} kernel",
                        c.groups,
                        format.name()
                    ),
                })
            }
            Op::Conv(c) => {
                let residual = node.inputs.get(1).map(|v| value_params.get(&v.0).copied());
                let conv_out = if residual.is_some() {
                    r.params(&format!("{}.conv_output", node.name), format)
                } else {
                    out
                };
                let shape = [c.cout, c.cin / c.groups, c.kernel.0, c.kernel.1];
                let family = match c.weights {
                    ConvWeights::Pointwise(_) | ConvWeights::Hybrid(_) => Family::Gemm,
                    ConvWeights::Depthwise(_) => Family::Depthwise,
                    ConvWeights::General(_) => Family::General,
                };
                let layer = read_layer(&mut r, &node.name, &shape, format, isa, family);
                match (layer, x, conv_out, out) {
                    (Some((w, scales, bias)), Some(x), Some(co), Some(out)) => {
                        let weight_len = shape.iter().product();
                        let (amin, amax) = integer_activation(&node.name, c.act, co, lo, hi, format)?;
                        let real: Vec<f64> =
                            scales.iter().map(|&s| x.scale as f64 * s as f64 / co.scale as f64).collect();
                        let requant = Requant::new(&real, co.zero_point, amin, amax, rounding);
                        let oname = format!("{}.output_scale", node.name);
                        if !check_shifts(&mut r, &oname, "the scale ratio", requant.shift.iter().copied()) {
                            return Err(Error::WeightMismatch {
                                arch: arch.to_string(),
                                problems: r.problems,
                            });
                        }
                        let add = match residual {
                            None => None,
                            Some(Some(res)) => {
                                let shift = if format == QFormat::Int16x8 { 15 } else { 20 };
                                let p = AddParams::new(co, res, out, shift, lo, hi, rounding);
                                let shifts = [p.mul_a.1, p.mul_b.1, p.mul_out.1];
                                if !check_shifts(&mut r, &oname, "the residual add", shifts) {
                                    return Err(Error::WeightMismatch {
                                        arch: arch.to_string(),
                                        problems: r.problems,
                                    });
                                }
                                Some(p)
                            }
                            Some(None) => None,
                        };
                        if residual.is_some() && add.is_none() {
                            None
                        } else {
                            Some(QOp::Layer(Box::new(QLayer {
                                weights: w,
                                bias,
                                zp_in: x.zero_point,
                                requant,
                                add,
                                weight_len,
                            })))
                        }
                    }
                    _ => None,
                }
            }
            Op::Dense(d) => {
                let shape = [d.m, d.k];
                let layer = read_layer(&mut r, &node.name, &shape, format, isa, Family::Gemm);
                match (layer, x, out) {
                    (Some((w, scales, bias)), Some(x), Some(out)) => {
                        let weight_len = d.m * d.k;
                        let (amin, amax) = integer_activation(&node.name, d.act, out, lo, hi, format)?;
                        let real: Vec<f64> =
                            scales.iter().map(|&s| x.scale as f64 * s as f64 / out.scale as f64).collect();
                        let requant = Requant::new(&real, out.zero_point, amin, amax, rounding);
                        let oname = format!("{}.output_scale", node.name);
                        if !check_shifts(&mut r, &oname, "the scale ratio", requant.shift.iter().copied()) {
                            return Err(Error::WeightMismatch {
                                arch: arch.to_string(),
                                problems: r.problems,
                            });
                        }
                        Some(QOp::Layer(Box::new(QLayer {
                            weights: w,
                            bias,
                            zp_in: x.zero_point,
                            requant,
                            add: None,
                            weight_len,
                        })))
                    }
                    _ => None,
                }
            }
            Op::GlobalAvgPool(_) => match (x, out) {
                (Some(input), Some(output)) => {
                    let (_, sh) = quantize_multiplier(input.scale as f64 / output.scale as f64, rounding);
                    let oname = format!("{}.output_scale", node.name);
                    if !check_shifts(&mut r, &oname, "the mean's scale ratio", [sh]) {
                        return Err(Error::WeightMismatch { arch: arch.to_string(), problems: r.problems });
                    }
                    Some(QOp::Mean { input, output })
                }
                _ => None,
            },
            // Every op without an integer kernel, by name: a new op must say here what the
            // integer formats do with it.
            other @ (Op::LayerNorm(_)
            | Op::Attention(_)
            | Op::Unfold2x2(_)
            | Op::Fold2x2(_)
            | Op::Resize(_)
            | Op::Concat(_)
            | Op::Add(_)
            | Op::Reshape(_)
            | Op::Lstm(_)
            | Op::LastStep(_)
            | Op::StateRead(_)
            | Op::StateWrite(_)) => {
                return Err(Error::InvalidConfig {
                    key: node.name.clone(),
                    reason: format!(
                        "{arch}: op `{}` has no {} kernel (integer formats cover convolutional models)",
                        other.kind(),
                        format.name()
                    ),
                })
            }
        };
        match (op, out) {
            (Some(op), Some(out)) => {
                value_params.insert(node.output.0, out);
                nodes.push(QNode { op, out });
            }
            _ => {
                // Keep checking the rest of the file; the error lists everything.
                if r.problems.is_empty() {
                    r.problems.push(TensorProblem::Value {
                        tensor: node.name.clone(),
                        index: 0,
                        reason: "the layer's input has no usable quantization parameters".into(),
                    });
                }
            }
        }
    }
    for name in file.names() {
        if is_activation_tensor(name) && !r.used.contains(name) {
            r.problems.push(TensorProblem::Unexpected { tensor: name.to_string() });
        }
    }
    if !r.problems.is_empty() {
        return Err(Error::WeightMismatch { arch: arch.to_string(), problems: r.problems });
    }
    let Some(input) = input else {
        return Err(Error::InvalidConfig { key: "input.scale".into(), reason: "missing".into() });
    };
    let weight_bytes = nodes
        .iter()
        .map(|n| match &n.op {
            QOp::Layer(l) => {
                l.weight_len
                    + match &l.bias {
                        QBias::I32(b) => 4 * b.len(),
                        QBias::I64(b) => 8 * b.len(),
                    }
            }
            QOp::Mean { .. } => 0,
        })
        .sum();
    Ok(QModel { format, rounding, input, nodes, weight_bytes })
}

/// Records a problem when a requantisation multiplier is outside what the kernels take
/// (shift in [-31, 30], as TFLite's QuantizeMultiplier guarantees for usable scales).
fn check_shifts(r: &mut Reader<'_>, tensor: &str, what: &str, shifts: impl IntoIterator<Item = i32>) -> bool {
    if let Some(s) = shifts.into_iter().find(|s| !(-31..=30).contains(s)) {
        r.problems.push(TensorProblem::Value {
            tensor: tensor.to_string(),
            index: 0,
            reason: format!("{what} gives a multiplier shift of {s}, outside [-31, 30]"),
        });
        return false;
    }
    true
}

/// Reduction length from which the AMX int8 tiles beat AVX-512 VNNI (kernel benches 1.3-2.1x
/// at k >= 144; in MobileNetV2 also at k = 64 and 96, e.g. 196x64x384 25 -> 16 us and
/// 196x96x576 49 -> 31 us; below 64 the layers are bound by the requantisation).
const AMX_MIN_K: usize = 64;

/// int8 GEMM weights: AMX tiles for long reductions where the CPU has them (and the cap
/// allows AVX-512), the default variant otherwise.
fn pack_gemm8(isa: Isa, n: usize, k: usize, w: &[i8]) -> PackedQB {
    let amx = (k >= AMX_MIN_K && isa >= Isa::Avx512)
        .then(|| stairnet_ops::quant::gemm::variant_by_name("i8_gemm_16x64c4_amx"))
        .flatten()
        .and_then(|v| PackedQB::pack_variant(v, n, k, w));
    amx.unwrap_or_else(|| PackedQB::pack(isa, n, k, w))
}

/// The kernel family of a layer.
#[derive(Clone, Copy)]
enum Family {
    Gemm,
    Depthwise,
    General,
}

/// The packed integer weights, per-channel weight scales and integer bias of layer `name`.
fn read_layer(
    r: &mut Reader<'_>,
    name: &str,
    shape: &[usize],
    format: QFormat,
    isa: Isa,
    family: Family,
) -> Option<(QWeights, Vec<f32>, QBias)> {
    let cout = shape[0];
    let wname = format!("{name}.weight");
    let w = r.get(&wname, DType::I8, Some(shape)).and_then(|t| t.to_i8().ok());
    let sname = format!("{name}.weight_scale");
    let scales = match r.file.get(&sname).map(|t| t.shape.clone()) {
        Some(s) if s == [1] => r.get(&sname, DType::F32, Some(&[1])),
        _ => r.get(&sname, DType::F32, Some(&[cout])),
    }
    .and_then(|t| t.to_f32().ok());
    let bname = format!("{name}.bias");
    let bias = if format == QFormat::Int16x8 {
        r.get(&bname, DType::I64, Some(&[cout])).and_then(|t| t.to_i64().ok()).map(QBias::I64)
    } else {
        r.get(&bname, DType::I32, Some(&[cout])).and_then(|t| t.to_i32().ok()).map(QBias::I32)
    };
    let (w, scales, bias) = (w?, scales?, bias?);
    if let Some(index) = scales.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
        r.problems.push(TensorProblem::Value {
            tensor: sname,
            index,
            reason: format!("weight scale {} is not positive and finite", scales[index]),
        });
        return None;
    }
    let scales: Vec<f32> = (0..cout).map(|c| if scales.len() == 1 { scales[0] } else { scales[c] }).collect();
    let (kh, kw) = (shape.get(2).copied().unwrap_or(1), shape.get(3).copied().unwrap_or(1));
    let cin_g = shape[1];
    let int16 = format == QFormat::Int16x8;
    let weights = match (family, int16) {
        (Family::Gemm, false) => QWeights::Gemm8(pack_gemm8(isa, cout, cin_g, &w)),
        (Family::Gemm, true) => QWeights::Gemm16(PackedQB16::pack(isa, cout, cin_g, &w)),
        (Family::Depthwise, false) => QWeights::Depthwise8(PackedQDw::pack(isa, cout, kh, kw, &w)),
        (Family::Depthwise, true) => QWeights::Depthwise16(PackedQDw16::pack(isa, cout, kh, kw, &w)),
        (Family::General, false) => QWeights::Conv8(PackedQConv::pack(isa, cout, cin_g, kh, kw, &w)),
        (Family::General, true) => QWeights::Conv16(PackedQConv16::pack(isa, cout, cin_g, kh, kw, &w)),
    };
    Some((weights, scales, bias))
}

#[cfg(test)]
mod tests {
    use super::*;
    use stairnet_ops::Activation;

    #[test]
    fn non_clamp_activations_are_refused_with_the_layer_name() {
        let q = QuantParams { scale: 0.05, zero_point: -10 };
        assert_eq!(
            integer_activation("l", Activation::Relu6, q, -128, 127, QFormat::Int8).unwrap(),
            (-10, 110)
        );
        for act in Activation::ALL.into_iter().filter(|a| !a.is_clamp()) {
            match integer_activation("stem.conv", act, q, -128, 127, QFormat::Int8) {
                Err(Error::InvalidConfig { key, reason }) => {
                    assert_eq!(key, "stem.conv");
                    assert!(reason.contains(&format!("{act:?}")), "{reason}");
                }
                other => panic!("{act:?}: {other:?}"),
            }
        }
    }
}
