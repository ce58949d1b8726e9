//! Quantized files (QUANTIZED.md) against the independent integer reference of
//! tools/reference/make_quantized.py (numpy, TFLite rules of QUANTIZATION.md):
//! `int8` and `int16x8` logits bit-exact for every kernel ISA and thread count,
//! `dynamic-int8` within float rounding of the final rescale; our own quantizer against the
//! reference quantizer on the same calibration set; and malformed quantized files.

use stairnet::engine::quant::calibrate::{calibrate, Method};
use stairnet::engine::quant::write::quantized_tensors;
use stairnet::engine::quant::QFormat;
use stairnet::engine::weight_file::{DType, WeightFile};
use stairnet::engine::{Error, Model, SessionOptions, Tensor};
use stairnet::models::{build, BuildOptions};
use stairnet::ops::Isa;
use std::path::{Path, PathBuf};
use std::sync::Arc;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// The levels this CPU supports, and its whole feature set (NEON, dotprod, i8mm on aarch64;
/// the VNNI extensions on x86), whose int8 kernels the levels alone would not select.
fn isas() -> Vec<Isa> {
    let mut isas: Vec<Isa> =
        [Isa::Scalar, Isa::Avx2, Isa::Avx512].into_iter().filter(|i| i.is_supported()).collect();
    if !isas.contains(&Isa::detect()) {
        isas.push(Isa::detect());
    }
    isas
}

fn load(case: &str, isa: Isa) -> (Arc<Model>, WeightFile) {
    let dir = fixtures().join(case);
    let file = WeightFile::read(&dir.join("weights.safetensors")).unwrap();
    let model = Arc::new(build(None, &file, &BuildOptions { isa, record_layers: false }).unwrap());
    let io = WeightFile::read(&dir.join("io.safetensors")).unwrap();
    (model, io)
}

fn input(io: &WeightFile) -> Tensor {
    let t = io.get("input").unwrap();
    Tensor::new(t.shape.clone(), t.to_f32().unwrap()).unwrap()
}

/// Integer logits back from dequantized f32 logits: `round(y / scale) + zp`.
fn requantize(y: &[f32], scale: f32, zp: i32) -> Vec<i64> {
    y.iter().map(|&v| (v as f64 / scale as f64).round() as i64 + zp as i64).collect()
}

fn reference_q(io: &WeightFile) -> Vec<i64> {
    let t = io.get("output_q").unwrap();
    match t.dtype {
        DType::I8 => t.to_i8().unwrap().into_iter().map(i64::from).collect(),
        DType::I16 => t.to_i16().unwrap().into_iter().map(i64::from).collect(),
        DType::I32 => t.to_i32().unwrap().into_iter().map(i64::from).collect(),
        d => panic!("output_q has dtype {}", d.name()),
    }
}

/// Integer cases: the dequantized logits equal the reference's bit for bit, for every ISA
/// and 1 and 2 threads.
fn check_integer(case: &str, format: QFormat) {
    for isa in isas() {
        let (model, io) = load(case, isa);
        assert_eq!(model.format(), Some(format), "{case}");
        let q = model.quant().expect("integer program");
        let x = input(&io);
        let expected = io.get("output").unwrap().to_f32().unwrap();
        let expected_q = reference_q(&io);
        for threads in [1, 2] {
            let mut s = model.session(SessionOptions { threads, ..Default::default() }).unwrap();
            let y = s.run(&x).unwrap();
            let out = q.output();
            let ours_q = requantize(y.data(), out.scale, out.zero_point);
            assert_eq!(ours_q, expected_q, "{case} {isa:?} {threads} thread(s): integer logits");
            assert_eq!(y.data(), &expected[..], "{case} {isa:?} {threads} thread(s): dequantized logits");
        }
    }
}

#[test]
fn int8_mobilenetv1_is_bit_exact() {
    check_integer("q_mnv1_w025_96_int8", QFormat::Int8);
}

#[test]
fn int8_mobilenetv2_with_residuals_is_bit_exact() {
    check_integer("q_mnv2_w035_65x49_b2_int8", QFormat::Int8);
}

#[test]
fn int16x8_mobilenetv1_is_bit_exact() {
    check_integer("q_mnv1_w025_96_int16x8", QFormat::Int16x8);
}

/// Dynamic range: f32 outputs. Quantizing each input on the fly is discontinuous: a 1-ulp
/// difference in a float layer (the reference computes them in f64, we in f32) can move an
/// input across a rounding boundary, which the reference measured at up to 4.9 % of
/// max|output|. Tolerance: 0.1 of max|reference| and the same argmax.
#[test]
fn dynamic_int8_mobilenetv1_matches_the_hybrid_reference() {
    for isa in isas() {
        let (model, io) = load("q_mnv1_w025_96_dynamic", isa);
        assert_eq!(model.format(), Some(QFormat::DynamicInt8));
        let x = input(&io);
        let expected = io.get("output").unwrap().to_f32().unwrap();
        let mut s = model.session(SessionOptions { threads: 2, ..Default::default() }).unwrap();
        let y = s.run(&x).unwrap();
        let max_ref = expected.iter().fold(0f32, |m, v| m.max(v.abs()));
        let diff = y.data().iter().zip(&expected).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(diff <= 0.1 * max_ref, "{isa:?}: {diff} vs max {max_ref}");
        let argmax = |v: &[f32]| v.iter().enumerate().fold(0, |b, (i, x)| if *x > v[b] { i } else { b });
        assert_eq!(argmax(y.data()), argmax(&expected), "{isa:?}: top-1");
    }
}

/// `stairnet quantize`'s library path on the reference's own calibration set reproduces the
/// reference quantizer: identical int8 weights and weight scales, activation scales within
/// 1e-4 relative (we calibrate with the f32 engine, the reference in f64), zero points and
/// biases within 1.
#[test]
fn our_quantizer_matches_the_reference_quantizer() {
    let dir = fixtures();
    let float = WeightFile::read(&dir.join("mnv1_timm_w025_96_f16/weights.safetensors")).unwrap();
    let model =
        Arc::new(build(None, &float, &BuildOptions { isa: Isa::detect(), record_layers: true }).unwrap());
    let cal = WeightFile::read(&dir.join("q_mnv1_w025_96_int8/calibration.safetensors")).unwrap();
    let t = cal.get("input").unwrap();
    let all = t.to_f32().unwrap();
    let per = t.shape[1] * t.shape[2] * t.shape[3];
    let shape = t.shape.clone();
    let batches = || {
        (0..shape[0])
            .map(|i| Tensor::new(vec![1, shape[1], shape[2], shape[3]], all[i * per..(i + 1) * per].to_vec()))
    };
    let ranges = calibrate(&model, batches, Method::MinMax, 1).unwrap();
    let ours = quantized_tensors(&model, QFormat::Int8, Some(&ranges)).unwrap();
    let reference = WeightFile::read(&dir.join("q_mnv1_w025_96_int8/weights.safetensors")).unwrap();
    let mut checked = 0;
    for t in &ours {
        let r = reference.get(&t.name).unwrap_or_else(|| panic!("reference lacks {}", t.name));
        assert_eq!((t.dtype, &t.shape), (r.dtype, &r.shape), "{}", t.name);
        if t.name.ends_with(".weight") || t.name.ends_with(".weight_scale") {
            assert_eq!(t.data, r.data, "{}", t.name);
        } else if t.name.ends_with("_scale") || t.name == "input.scale" {
            let a = f32::from_le_bytes(t.data[..4].try_into().unwrap());
            let b = r.to_f32().unwrap()[0];
            assert!((a - b).abs() <= 1e-4 * b, "{}: {a} vs {b}", t.name);
        } else if t.dtype == DType::I32 {
            let a: Vec<i32> =
                t.data.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().unwrap())).collect();
            let b = r.to_i32().unwrap();
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() <= 1, "{}: {x} vs {y}", t.name);
            }
        }
        checked += 1;
    }
    assert_eq!(checked, reference.names().count(), "every reference tensor has a counterpart");
}

/// Damaged quantized files give typed errors naming the tensor.
#[test]
fn malformed_quantized_files_are_typed_errors() {
    let dir = fixtures().join("q_mnv1_w025_96_int8");
    let good = WeightFile::read(&dir.join("weights.safetensors")).unwrap();
    let tmp = std::env::temp_dir().join(format!("stairnet-quant-bad-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    type Edit = fn(&str, &mut Vec<u8>, &mut Vec<usize>, &mut DType) -> bool;
    let cases: Vec<(&str, &str, Edit)> = vec![
        ("missing scale", "conv_stem.weight_scale", |n, _, _, _| n != "conv_stem.weight_scale"),
        ("zero scale", "input.scale", |n, d, _, _| {
            if n == "input.scale" {
                d.copy_from_slice(&0f32.to_le_bytes());
            }
            true
        }),
        ("zero point out of range", "input.zero_point", |n, d, _, _| {
            if n == "input.zero_point" {
                d.copy_from_slice(&300i32.to_le_bytes());
            }
            true
        }),
        ("weight -128", "blocks.0.0.conv_pw.weight", |n, d, _, _| {
            if n == "blocks.0.0.conv_pw.weight" {
                d[0] = 0x80;
            }
            true
        }),
        ("bias dtype", "conv_stem.bias", |n, d, _, t| {
            if n == "conv_stem.bias" {
                *t = DType::F32;
                let _ = d;
            }
            true
        }),
    ];
    for (what, tensor, edit) in cases {
        let mut names = Vec::new();
        let mut datas = Vec::new();
        for name in good.names() {
            let t = good.get(name).unwrap();
            let (mut data, mut shape, mut dtype) = (t.data.clone(), t.shape.clone(), t.dtype);
            if edit(name, &mut data, &mut shape, &mut dtype) {
                names.push((name.to_string(), dtype, shape));
                datas.push(data);
            }
        }
        let views: Vec<_> = names
            .iter()
            .zip(&datas)
            .map(|((n, d, s), data)| stairnet::engine::weight_file::TensorToWrite {
                name: n,
                dtype: *d,
                shape: s,
                data,
            })
            .collect();
        let path = tmp.join("bad.safetensors");
        stairnet::engine::weight_file::write_atomic(&path, &views, good.metadata()).unwrap();
        let file = WeightFile::read(&path).unwrap();
        let err = build(None, &file, &BuildOptions::default()).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, Error::WeightMismatch { .. }), "{what}: {msg}");
        assert!(msg.contains(tensor), "{what}: {msg}");
        assert!(!msg.contains('\n'), "{what}: one line");
    }
    let _ = std::fs::remove_dir_all(&tmp);
}
