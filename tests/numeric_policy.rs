//! Numeric policy (RELIABILITY.md §3): denormals, NaN/Inf, softmax and layer-norm edge rows,
//! huge finite inputs, determinism.
//!
//! * Denormals: sessions run with FTZ/DAZ (`stairnet::ops::fpenv`); MXCSR is restored on the
//!   calling thread after every run; subnormal inputs and weights give results within fp32
//!   tolerance of the normal-range reference (subnormals replaced by 0), with flushing on and
//!   off. `denormal_latency_with_and_without_ftz` prints the latency figures (a measurement,
//!   never an assertion).
//! * Non-finite values: NaN/Inf inputs are `Error::NonFiniteInput` by default and computed
//!   with `NonFinitePolicy::Propagate`; NaN/Inf weights are a typed error at build time;
//!   huge finite inputs give finite logits or `Error::NonFiniteOutput`, never a class.
//!
//! Tests that run the engine hold `POLICY` because `fpenv::set_flush_denormals` is
//! process-wide and the latency test turns it off for a while.

#[path = "common/weights.rs"]
mod common_weights;

use common_weights::*;
use stairnet::engine::weight_file::WeightFile;
use stairnet::engine::{Error, Model, NonFinitePolicy, SessionOptions, Tensor, TensorProblem};
use stairnet::models::{build, BuildOptions};
use stairnet::ops::f32::layernorm::layer_norm;
use stairnet::ops::f32::softmax::softmax_inplace;
use stairnet::ops::fpenv;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

static POLICY: Mutex<()> = Mutex::new(());

fn policy_lock() -> MutexGuard<'static, ()> {
    POLICY.lock().unwrap_or_else(|p| p.into_inner())
}

/// MXCSR control bits (the sticky exception flags, bits 0-5, may legitimately change).
fn mxcsr_controls() -> Option<u32> {
    fpenv::mxcsr().map(|m| m & !0x3F)
}

fn model_from(entries: &[Entry]) -> Arc<Model> {
    let file = WeightFile::from_bytes(&serialize(entries, &[("arch", "mobilenetv2_100")])).unwrap();
    Arc::new(build(None, &file, &BuildOptions::default()).unwrap())
}

fn build_err(entries: &[Entry]) -> Error {
    let file = WeightFile::from_bytes(&serialize(entries, &[("arch", "mobilenetv2_100")])).unwrap();
    match build(None, &file, &BuildOptions::default()) {
        Ok(_) => panic!("model built from bad weights"),
        Err(e) => e,
    }
}

fn model() -> Arc<Model> {
    model_from(&mobilenetv2_entries())
}

fn input(n: usize, h: usize, w: usize, seed: u64, scale: f32) -> Tensor {
    Tensor::new(vec![n, 3, h, w], values(n * 3 * h * w, seed).iter().map(|v| v * scale).collect()).unwrap()
}

fn run(m: &Arc<Model>, threads: usize, policy: NonFinitePolicy, x: &Tensor) -> Result<Tensor, Error> {
    let mut s = m.session(SessionOptions { threads, non_finite: policy, ..Default::default() })?;
    s.run(x)
}

fn max_abs(v: &[f32]) -> f32 {
    v.iter().fold(0.0f32, |a, &x| a.max(x.abs()))
}

/// `max|a - b| / max|b|`.
fn rel_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let d = a.iter().zip(b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
    d / max_abs(b).max(f32::MIN_POSITIVE)
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// A subnormal `f32` varying with `i` (magnitudes 1.4e-45 .. 1.1e-38, both signs).
fn subnormal(i: usize) -> f32 {
    let mantissa = (((i as u32).wrapping_mul(2_654_435_761)) >> 9) | 1;
    let v = f32::from_bits(mantissa & 0x007F_FFFF);
    if i.is_multiple_of(2) {
        v
    } else {
        -v
    }
}

/// Entries with every `stride`-th element of every conv / classifier weight replaced by
/// `fill(i)` (batch-norm tensors untouched).
fn with_weights_replaced(stride: usize, fill: impl Fn(usize) -> f32) -> Vec<Entry> {
    let mut entries = mobilenetv2_entries();
    for (name, _, shape, data) in entries.iter_mut() {
        let is_weight = name.ends_with(".weight") && shape.len() >= 2;
        if !is_weight {
            continue;
        }
        let mut v: Vec<f32> =
            data.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
        for (i, x) in v.iter_mut().enumerate().step_by(stride) {
            *x = fill(i);
        }
        *data = f32_bytes(&v);
    }
    entries
}

/// Sets element `index` of tensor `name` (F32) to `value`.
fn poke(entries: &mut [Entry], name: &str, index: usize, value: f32) {
    let e = entries.iter_mut().find(|e| e.0 == name).unwrap_or_else(|| panic!("no tensor {name}"));
    e.3[index * 4..index * 4 + 4].copy_from_slice(&value.to_le_bytes());
}

// ------------------------------------------------------------------------------- denormals

#[test]
fn mxcsr_is_restored_on_the_calling_thread_after_runs() {
    let _p = policy_lock();
    let m = model();
    let x = input(1, 64, 64, 3, 4.0);
    let before = mxcsr_controls();
    for threads in [1, 2] {
        let mut s = m.session(SessionOptions { threads, ..Default::default() }).unwrap();
        s.run(&x).unwrap();
        assert_eq!(mxcsr_controls(), before, "threads={threads}: MXCSR not restored after run");
        let mut out = vec![0.0; 4];
        s.run_into(x.shape(), x.data(), &mut out).unwrap();
        assert_eq!(mxcsr_controls(), before, "threads={threads}: MXCSR not restored after run_into");
        s.run_capture(&x, &["conv_stem"]).unwrap();
        assert_eq!(mxcsr_controls(), before, "threads={threads}: MXCSR not restored after run_capture");
        s.profile(&x).unwrap();
        assert_eq!(mxcsr_controls(), before, "threads={threads}: MXCSR not restored after profile");
        // A failing run restores it too.
        let bad = Tensor::new(vec![1, 3, 2, 2], vec![f32::NAN; 12]).unwrap();
        assert!(s.run(&bad).is_err());
        assert_eq!(mxcsr_controls(), before);
    }
    if fpenv::SUPPORTED {
        assert!(!fpenv::denormals_flushed_on_this_thread(), "test thread starts with IEEE denormals");
    }
}

#[test]
fn denormal_input_gives_the_zero_input_result() {
    let _p = policy_lock();
    let m = model();
    let (n, h, w) = (1, 64, 64);
    let tiny = Tensor::new(vec![n, 3, h, w], (0..n * 3 * h * w).map(subnormal).collect()).unwrap();
    let zero = Tensor::zeros(vec![n, 3, h, w]);
    for threads in [1, 2] {
        let reference = run(&m, threads, NonFinitePolicy::Error, &zero).unwrap();
        let flushed = run(&m, threads, NonFinitePolicy::Error, &tiny).unwrap();
        let e = rel_err(flushed.data(), reference.data());
        println!("denormal input, threads={threads}, FTZ on: rel err {e:e} vs zero input");
        assert!(e <= 1e-5, "{e}");
        if fpenv::SUPPORTED {
            // DAZ reads every input as 0, on the calling thread and on the pool workers alike.
            assert_eq!(bits(flushed.data()), bits(reference.data()), "threads={threads}");
        }
        fpenv::set_flush_denormals(false);
        let ieee = run(&m, threads, NonFinitePolicy::Error, &tiny);
        fpenv::set_flush_denormals(true);
        let e = rel_err(ieee.unwrap().data(), reference.data());
        println!("denormal input, threads={threads}, FTZ off: rel err {e:e} vs zero input");
        assert!(e <= 1e-5, "{e}");
    }
}

/// The F32 MobileNetV2-0.35 reference fixture (PyTorch-initialised weights) as entries,
/// plus its input tensor.
fn fixture() -> (Vec<Entry>, Tensor) {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/mnv2_timm_w035_64x48_b2_f32");
    let wf = WeightFile::read(std::path::Path::new(&format!("{dir}/weights.safetensors"))).unwrap();
    let entries = wf
        .tensors()
        .iter()
        .map(|t| {
            let dtype = match t.dtype.name() {
                "F32" => safetensors::Dtype::F32,
                "I64" => safetensors::Dtype::I64,
                other => panic!("fixture dtype {other}"),
            };
            (t.name.clone(), dtype, t.shape.clone(), t.data.clone())
        })
        .collect();
    let io = WeightFile::read(std::path::Path::new(&format!("{dir}/io.safetensors"))).unwrap();
    let x = io.require("input").unwrap();
    (entries, Tensor::new(x.shape.clone(), x.to_f32().unwrap()).unwrap())
}

/// `entries` with every `stride`-th element of every conv / classifier weight set to `fill(i)`.
fn replace_weights(mut entries: Vec<Entry>, stride: usize, fill: impl Fn(usize) -> f32) -> Vec<Entry> {
    for (name, _, shape, data) in entries.iter_mut() {
        if !(name.ends_with(".weight") && shape.len() >= 2) {
            continue;
        }
        let mut v: Vec<f32> =
            data.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
        for (i, x) in v.iter_mut().enumerate().step_by(stride) {
            *x = fill(i);
        }
        *data = f32_bytes(&v);
    }
    entries
}

fn fixture_model(entries: &[Entry]) -> Arc<Model> {
    let file = WeightFile::from_bytes(&serialize(entries, &[("arch", "mobilenetv2_035")])).unwrap();
    Arc::new(build(None, &file, &BuildOptions::default()).unwrap())
}

/// Subnormal weights vs the same weights set to 0, on the PyTorch-initialised fixture (the
/// synthetic uniform-weight network of `common/weights.rs` is chaotic: it amplifies a 1-ulp
/// difference by about 2x per block, which would measure the network, not the policy).
/// Batch norm folding can lift a subnormal weight just above 1.18e-38, where FTZ no longer
/// applies; such a weight perturbs a sum by about 1e-37, i.e. by a rounding tie at most.
/// Tolerance: the fixture's, `max|ours - ref| <= 1e-4 * max|ref|`.
#[test]
fn denormal_weights_give_the_zeroed_weight_result() {
    let _p = policy_lock();
    let (entries, x) = fixture();
    let denormal = fixture_model(&replace_weights(entries.clone(), 4, subnormal));
    let zeroed = fixture_model(&replace_weights(entries, 4, |_| 0.0));
    let reference = run(&zeroed, 1, NonFinitePolicy::Error, &x).unwrap();
    for (ftz, threads) in [(true, 1), (true, 2), (false, 1)] {
        fpenv::set_flush_denormals(ftz);
        let y = run(&denormal, threads, NonFinitePolicy::Error, &x);
        fpenv::set_flush_denormals(true);
        let e = rel_err(y.unwrap().data(), reference.data());
        println!("25% subnormal weights, threads={threads}, FTZ {ftz}: rel err {e:e} vs zeroed weights");
        assert!(e <= 1e-4, "FTZ {ftz}, threads {threads}: {e}");
    }
}

#[test]
fn subnormal_weights_are_counted_at_load() {
    let entries = with_weights_replaced(4, subnormal);
    let file = WeightFile::from_bytes(&serialize(&entries, &[("arch", "mobilenetv2_100")])).unwrap();
    let expected: usize = entries
        .iter()
        .filter(|e| e.0.ends_with(".weight") && e.2.len() >= 2)
        .map(|e| (e.3.len() / 4).div_ceil(4))
        .sum();
    assert_eq!(file.subnormal_count(), expected);
}

/// Latency figures for RELIABILITY.md: p50 / p99 / max of `runs` batch-1 224x224 runs of
/// MobileNetV2-1.0 on one thread, with the flush policy on and off, for normal data,
/// denormal-filled input, and denormal input plus 25% subnormal weights. Printed only:
/// timings are benchmarks, not assertions. `STAIRNET_FTZ_RUNS` sets the run count (default 15).
#[test]
fn denormal_latency_with_and_without_ftz() {
    let _p = policy_lock();
    let runs: usize = std::env::var("STAIRNET_FTZ_RUNS").ok().and_then(|s| s.parse().ok()).unwrap_or(15);
    let normal = model();
    let denormal = model_from(&with_weights_replaced(4, subnormal));
    let (h, w) = (224, 224);
    let x = input(1, h, w, 5, 4.0);
    let tiny = Tensor::new(vec![1, 3, h, w], (0..3 * h * w).map(subnormal).collect()).unwrap();
    let cases: [(&str, &Arc<Model>, &Tensor); 3] = [
        ("normal weights, normal input", &normal, &x),
        ("normal weights, denormal input", &normal, &tiny),
        ("25% subnormal weights, denormal input", &denormal, &tiny),
    ];
    println!("FTZ latency (MobileNetV2-1.0, 1x3x{h}x{w}, 1 thread, {runs} runs, isa {:?}):", normal.isa());
    for (name, m, input) in cases {
        for ftz in [true, false] {
            fpenv::set_flush_denormals(ftz);
            let mut s = m.session(SessionOptions { threads: 1, ..Default::default() }).unwrap();
            let mut out = vec![0.0; 4];
            s.run_into(input.shape(), input.data(), &mut out).unwrap();
            let mut t: Vec<f64> = (0..runs)
                .map(|_| {
                    let t0 = Instant::now();
                    s.run_into(input.shape(), input.data(), &mut out).unwrap();
                    t0.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            t.sort_by(f64::total_cmp);
            let pct = |p: f64| t[((t.len() - 1) as f64 * p).round() as usize];
            println!(
                "  {name:<40} FTZ {:<3}: p50 {:8.2} ms  p99 {:8.2} ms  max {:8.2} ms",
                if ftz { "on" } else { "off" },
                pct(0.5),
                pct(0.99),
                t[t.len() - 1]
            );
        }
    }
    fpenv::set_flush_denormals(true);
}

// ------------------------------------------------------------------------- NaN / Inf inputs

#[test]
fn nan_and_inf_inputs_are_rejected_by_default_and_propagated_on_request() {
    let _p = policy_lock();
    let m = model();
    for (index, bad) in [(0, f32::NAN), (777, f32::INFINITY), (3 * 32 * 32 - 1, f32::NEG_INFINITY)] {
        let mut x = input(1, 32, 32, 1, 1.0);
        x.data_mut()[index] = bad;
        match run(&m, 1, NonFinitePolicy::Error, &x) {
            Err(Error::NonFiniteInput { index: i, value }) => {
                assert_eq!(i, index);
                assert_eq!(value.to_bits(), bad.to_bits());
            }
            other => panic!("{bad}: expected NonFiniteInput, got {other:?}"),
        }
        let y = run(&m, 1, NonFinitePolicy::Propagate, &x).expect("Propagate computes");
        assert_eq!(y.shape(), &[1, 4]);
    }
    // A whole NaN image under Propagate: the run completes; whatever comes out is returned.
    let x = Tensor::new(vec![1, 3, 32, 32], vec![f32::NAN; 3 * 32 * 32]).unwrap();
    assert!(run(&m, 2, NonFinitePolicy::Propagate, &x).is_ok());
    assert!(matches!(run(&m, 2, NonFinitePolicy::Error, &x), Err(Error::NonFiniteInput { index: 0, .. })));
}

// ------------------------------------------------------------------------ NaN / Inf weights

#[test]
fn nan_and_inf_weights_are_typed_errors_at_build() {
    for (name, index, value) in [
        ("conv_stem.weight", 5, f32::NAN),
        ("blocks.3.1.conv_dw.weight", 0, f32::INFINITY),
        ("classifier.bias", 3, f32::NEG_INFINITY),
        ("bn1.running_var", 2, f32::NAN),
        ("blocks.6.0.bn3.running_mean", 7, f32::INFINITY),
    ] {
        let mut entries = mobilenetv2_entries();
        poke(&mut entries, name, index, value);
        let e = build_err(&entries);
        let Error::WeightMismatch { problems, .. } = &e else { panic!("{name}: {e}") };
        assert!(
            problems
                .iter()
                .any(|p| matches!(p, TensorProblem::Value { tensor, index: i, .. } if tensor == name && *i == index)),
            "{name}: {problems:?}"
        );
        let msg = e.to_string();
        assert!(msg.contains(name) && !msg.contains('\n'), "{msg}");
    }
}

#[test]
fn inf_in_f16_and_nan_in_bf16_weights_are_typed_errors_at_build() {
    for (dtype, bits) in [(safetensors::Dtype::F16, 0x7C00u16), (safetensors::Dtype::BF16, 0x7FC0u16)] {
        let mut entries = mobilenetv2_entries();
        let e = entries.iter_mut().find(|e| e.0 == "conv_head.weight").unwrap();
        let mut data: Vec<u8> =
            e.3.chunks_exact(4)
                .flat_map(|c| {
                    let v = f32::from_le_bytes(c.try_into().unwrap());
                    let h = if dtype == safetensors::Dtype::F16 {
                        half::f16::from_f32(v).to_bits()
                    } else {
                        half::bf16::from_f32(v).to_bits()
                    };
                    h.to_le_bytes()
                })
                .collect();
        data[20..22].copy_from_slice(&bits.to_le_bytes());
        e.1 = dtype;
        e.3 = data;
        let err = build_err(&entries);
        assert!(
            matches!(&err, Error::WeightMismatch { problems, .. } if problems.iter().any(|p| matches!(p,
                TensorProblem::Value { tensor, index: 10, .. } if tensor == "conv_head.weight"))),
            "{dtype:?}: {err}"
        );
    }
}

// -------------------------------------------------------------------------------- softmax

fn softmax(v: &[f32]) -> Vec<f32> {
    let mut x = v.to_vec();
    softmax_inplace(&mut x);
    x
}

#[test]
fn softmax_edge_rows() {
    assert_eq!(softmax(&[1000.0, 0.0]), [1.0, 0.0]);
    assert_eq!(softmax(&[0.0, 1000.0]), [0.0, 1.0]);
    assert_eq!(softmax(&[-1000.0, -1000.0]), [0.5, 0.5]);
    assert_eq!(softmax(&[f32::INFINITY, 0.0]), [1.0, 0.0]);
    assert_eq!(softmax(&[f32::INFINITY, f32::INFINITY, 0.0, f32::NEG_INFINITY]), [0.5, 0.5, 0.0, 0.0]);
    assert_eq!(softmax(&[f32::NEG_INFINITY, 0.0]), [0.0, 1.0]);
    assert_eq!(softmax(&[f32::NEG_INFINITY; 4]), [0.25; 4]);
    assert_eq!(softmax(&[f32::MAX, -f32::MAX]), [1.0, 0.0]);
    assert_eq!(softmax(&[f32::MAX, f32::MAX]), [0.5, 0.5]);
    assert_eq!(softmax(&[7.0]), [1.0]);
    assert!(softmax(&[]).is_empty());
    for c in [-1e30f32, -3.0, 0.0, 42.0, 1e30] {
        for n in [1usize, 3, 4, 1000] {
            let p = softmax(&vec![c; n]);
            let expected = 1.0 / n as f32;
            assert!(p.iter().all(|&v| (v - expected).abs() <= expected * 1e-6), "constant {c} x {n}: {p:?}");
        }
    }
    for row in [vec![1.0, f32::NAN], vec![f32::NAN; 3], vec![f32::INFINITY, f32::NAN, 0.0]] {
        assert!(softmax(&row).iter().all(|v| v.is_nan()), "{row:?}");
    }
    // Rows of finite values always sum to 1 and stay in [0, 1].
    let row: Vec<f32> = (0..1280).map(|i| ((i * 7919) % 2001) as f32 - 1000.0).collect();
    let p = softmax(&row);
    assert!(p.iter().all(|&v| (0.0..=1.0).contains(&v)));
    assert!((p.iter().map(|&v| v as f64).sum::<f64>() - 1.0).abs() < 1e-5);
}

// ----------------------------------------------------------------------------- layer norm

#[test]
fn layer_norm_edge_rows() {
    let c = 8;
    let gamma: Vec<f32> = (0..c).map(|j| 0.5 + j as f32).collect();
    let beta: Vec<f32> = (0..c).map(|j| j as f32 - 3.0).collect();
    let mut out = vec![f32::NAN; c];
    // A constant row gives exactly beta, for any constant and eps.
    for v in [0.0f32, 1e-30, -7.5, 1e4, 3e38] {
        for eps in [1e-5f32, 1e-12] {
            layer_norm(1, c, &vec![v; c], &gamma, &beta, eps, &mut out);
            assert_eq!(out, beta, "constant {v}, eps {eps}");
        }
    }
    // ±1e4 and ±f32::MAX alternating: finite, ±gamma + beta.
    for big in [1e4f32, f32::MAX] {
        let x: Vec<f32> = (0..c).map(|j| if j.is_multiple_of(2) { big } else { -big }).collect();
        layer_norm(1, c, &x, &gamma, &beta, 1e-5, &mut out);
        for j in 0..c {
            let sign = if j.is_multiple_of(2) { 1.0 } else { -1.0 };
            assert!((out[j] - (sign * gamma[j] + beta[j])).abs() < 1e-3, "{big}: {out:?}");
        }
    }
    // A NaN in the row makes the row NaN (no silent repair).
    let mut x = vec![1.0f32; c];
    x[3] = f32::NAN;
    layer_norm(1, c, &x, &gamma, &beta, 1e-5, &mut out);
    assert!(out.iter().all(|v| v.is_nan()));
}

#[test]
fn layer_norm_eps_zero_negative_or_nan_is_rejected_at_load() {
    for eps in ["0", "0.0", "-1e-5", "nan", "inf", "", "abc"] {
        let file =
            WeightFile::from_bytes(&serialize(&[], &[("arch", "mobilevit_xxs"), ("ln_eps", eps)])).unwrap();
        match build(None, &file, &BuildOptions::default()) {
            Err(Error::InvalidConfig { key, .. }) => assert_eq!(key, "ln_eps", "{eps:?}"),
            other => panic!("ln_eps {eps:?}: {:?}", other.map(|m| m.info().arch.clone())),
        }
    }
}

#[test]
fn bn_eps_zero_negative_or_nan_is_rejected_at_load() {
    for eps in ["0", "-1e-5", "nan", "inf", "-inf", "", "1e-400"] {
        let file = WeightFile::from_bytes(&serialize(
            &mobilenetv2_entries(),
            &[("arch", "mobilenetv2_100"), ("bn_eps", eps)],
        ))
        .unwrap();
        match build(None, &file, &BuildOptions::default()) {
            Err(Error::InvalidConfig { key, .. }) => assert_eq!(key, "bn_eps", "{eps:?}"),
            other => panic!("bn_eps {eps:?}: {:?}", other.map(|m| m.info().arch.clone())),
        }
    }
}

// --------------------------------------------------------------- huge finite inputs, argmax

/// What `stairnet classify` reports: a class index only from finite logits.
fn classify(m: &Arc<Model>, policy: NonFinitePolicy, x: &Tensor) -> Result<Option<usize>, Error> {
    let y = run(m, 1, policy, x)?;
    if y.data().iter().any(|v| !v.is_finite()) {
        return Ok(None);
    }
    let mut p = y.into_data();
    softmax_inplace(&mut p);
    Ok(p.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map(|(i, _)| i))
}

#[test]
fn huge_finite_inputs_give_finite_logits_or_non_finite_output() {
    let _p = policy_lock();
    let m = model();
    let n = 3 * 48 * 48;
    let cases: Vec<(&str, Vec<f32>)> = vec![
        ("all 1e30", vec![1e30; n]),
        ("all -1e30", vec![-1e30; n]),
        ("alternating ±1e30", (0..n).map(|i| if i.is_multiple_of(2) { 1e30 } else { -1e30 }).collect()),
        (
            "alternating ±f32::MAX",
            (0..n).map(|i| if i.is_multiple_of(3) { f32::MAX } else { -f32::MAX }).collect(),
        ),
        ("one 3e38 in noise", {
            let mut v = values(n, 4);
            v[1234] = 3e38;
            v
        }),
    ];
    for (name, data) in cases {
        let x = Tensor::new(vec![1, 3, 48, 48], data).unwrap();
        match run(&m, 1, NonFinitePolicy::Error, &x) {
            Ok(y) => {
                assert!(y.data().iter().all(|v| v.is_finite()), "{name}: Ok with non-finite logits");
                println!("{name}: finite logits, max |logit| {:e}", max_abs(y.data()));
            }
            Err(Error::NonFiniteOutput { index }) => println!("{name}: NonFiniteOutput at {index}"),
            Err(e) => panic!("{name}: unexpected {e}"),
        }
        // The classify path never turns NaN into a class.
        match classify(&m, NonFinitePolicy::Error, &x) {
            Ok(Some(c)) => assert!(c < 4),
            Ok(None) => panic!("{name}: Error policy returned non-finite logits"),
            Err(e) => assert!(matches!(e, Error::NonFiniteOutput { .. }), "{name}: {e}"),
        }
        let lax = classify(&m, NonFinitePolicy::Propagate, &x).expect("Propagate computes");
        assert!(lax.is_none_or(|c| c < 4));
    }
}

// ---------------------------------------------------------------------------- determinism

#[test]
fn same_input_twice_is_bit_identical_across_sessions_and_thread_counts() {
    let _p = policy_lock();
    let m = model();
    let x = input(2, 80, 72, 11, 4.0);
    let mut s1 = m.session(SessionOptions { threads: 1, ..Default::default() }).unwrap();
    let a = s1.run(&x).unwrap();
    let b = s1.run(&x).unwrap();
    assert_eq!(bits(a.data()), bits(b.data()), "same session, twice");
    let c = run(&m, 1, NonFinitePolicy::Error, &x).unwrap();
    assert_eq!(bits(a.data()), bits(c.data()), "fresh session");
    let d = run(&m, 2, NonFinitePolicy::Error, &x).unwrap();
    assert_eq!(bits(a.data()), bits(d.data()), "2 threads");
    // Another model built from the same bytes.
    let e = run(&model(), 1, NonFinitePolicy::Error, &x).unwrap();
    assert_eq!(bits(a.data()), bits(e.data()), "rebuilt model");
}
