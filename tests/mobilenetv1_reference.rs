//! MobileNetV1 (timm `_gen_mobilenet_v1`) against the PyTorch references in
//! tests/fixtures/mnv1_* (made by tools/reference/make_mobilenetv1.py through
//! tools/reference/regen.sh): logits and intermediate activations within
//! 1e-4 * max|reference|, argmax equal, for every kernel ISA this CPU has; the published
//! parameter and MAC counts; and weight files that do not fit the architecture.

#[path = "common/weights.rs"]
mod common_weights;

use common_weights::{f32_bytes, serialize, values, Entry};
use stairnet::engine::weight_file::WeightFile;
use stairnet::engine::{Error, Model, SessionOptions, Tensor, TensorProblem};
use stairnet::models::{build, mobilenetv1, BuildOptions};
use stairnet::ops::Isa;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Stated tolerance: float32 within 1e-4 of max|reference| (DEVELOPERS.md).
const TOL: f32 = 1e-4;

/// (case directory, weight file directory): the 101x131 case reuses the 96x96 weights.
const CASES: &[(&str, &str)] = &[
    ("mnv1_timm_w025_96_f16", "mnv1_timm_w025_96_f16"),
    ("mnv1_timm_w025_101x131_b2", "mnv1_timm_w025_96_f16"),
    ("mnv1_timm_w0125_47x33_b3_c7_f32", "mnv1_timm_w0125_47x33_b3_c7_f32"),
];

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// The graph node whose output the reference tensor `act.*` holds.
fn node_for(act: &str) -> Option<String> {
    let rest = act.strip_prefix("act.")?;
    Some(match rest {
        "stem" => "conv_stem".into(),
        "pool" => "global_pool".into(),
        _ => {
            let i: usize = rest.strip_prefix("blocks.")?.parse().ok()?;
            let last = mobilenetv1::STAGES.get(i)?.0 - 1;
            format!("blocks.{i}.{last}.conv_pw")
        }
    })
}

fn rel_err(ours: &[f32], reference: &[f32]) -> f32 {
    assert_eq!(ours.len(), reference.len());
    let max_ref = reference.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let max_diff = ours.iter().zip(reference).fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(max_diff.is_finite(), "non-finite difference");
    max_diff / max_ref
}

fn argmax(row: &[f32]) -> usize {
    row.iter().enumerate().fold(0, |bi, (i, v)| if *v > row[bi] { i } else { bi })
}

/// Runs one case with kernels for `isa`; returns the worst relative error over all tensors.
fn check_case(case: &str, weights: &str, isa: Isa) -> f32 {
    let dir = fixtures();
    let file = WeightFile::read(&dir.join(weights).join("weights.safetensors")).unwrap();
    let model: Arc<Model> =
        Arc::new(build(None, &file, &BuildOptions { isa, record_layers: false }).unwrap());
    assert_eq!(model.info().arch, "mobilenetv1_025");
    let io = WeightFile::read(&dir.join(case).join("io.safetensors")).unwrap();
    let input = io.get("input").unwrap();
    let x = Tensor::new(input.shape.clone(), input.to_f32().unwrap()).unwrap();
    let acts: Vec<String> = io.names().filter(|n| n.starts_with("act.")).map(String::from).collect();
    let nodes: Vec<String> = acts.iter().map(|a| node_for(a).unwrap()).collect();
    let node_refs: Vec<&str> = nodes.iter().map(|s| s.as_str()).collect();
    let mut session = model.session(SessionOptions { threads: 2, ..Default::default() }).unwrap();
    let (y, taps) = session.run_capture(&x, &node_refs).unwrap();

    let expected = io.get("output").unwrap();
    assert_eq!(y.shape(), &expected.shape[..], "{case}: output shape");
    let expected = expected.to_f32().unwrap();
    let mut report = Vec::new();
    let mut worst = 0.0f32;
    for (name, tap) in acts.iter().zip(&taps) {
        let r = io.get(name).unwrap().to_f32().unwrap();
        let e = rel_err(tap.data(), &r);
        worst = worst.max(e);
        report.push(format!("{name} {e:.2e}"));
        assert!(e <= TOL, "{case} [{}]: {name} differs by {e:.3e} of max|reference|", isa.suffix());
    }
    let e = rel_err(y.data(), &expected);
    worst = worst.max(e);
    let k = model.num_classes();
    for (ours, reference) in y.data().chunks(k).zip(expected.chunks(k)) {
        assert_eq!(argmax(ours), argmax(reference), "{case}: argmax differs");
    }
    println!("{case} [{}]: output {e:.2e}; {}", isa.suffix(), report.join(", "));
    assert!(e <= TOL, "{case} [{}]: output differs by {e:.3e} of max|reference|", isa.suffix());
    worst
}

#[test]
fn every_fixture_case_is_listed() {
    let mut found = 0;
    for entry in std::fs::read_dir(fixtures()).unwrap() {
        let name = entry.unwrap().file_name().into_string().unwrap();
        if name.starts_with("mnv1_") {
            found += 1;
            assert!(CASES.iter().any(|(c, _)| *c == name), "fixture {name} is not checked by this test");
        }
    }
    assert_eq!(found, CASES.len(), "a listed case has no fixture directory");
}

#[test]
fn mobilenetv1_matches_pytorch_with_every_supported_isa() {
    let mut summary = Vec::new();
    let mut isas = vec![Isa::Scalar, Isa::Wide, Isa::Avx2, Isa::Avx512];
    // The CPU's whole set too: on aarch64 it selects the NEON kernels, which no level above does.
    if !isas.contains(&Isa::detect()) {
        isas.push(Isa::detect());
    }
    for isa in isas {
        if isa.is_supported() {
            for (case, weights) in CASES {
                let e = check_case(case, weights, isa);
                summary.push(format!("{case} [{}] worst {e:.2e}", isa.suffix()));
            }
        }
    }
    assert!(!summary.is_empty());
    println!("{}", summary.join("\n"));
}

#[test]
fn full_size_model_reports_the_published_counts() {
    let file = WeightFile::read(&fixtures().join("mnv1_timm_w025_96_f16/weights.safetensors")).unwrap();
    let model = build(None, &file, &BuildOptions::default()).unwrap();
    assert_eq!(model.info().params, 214_100);
    assert_eq!(model.info().params + model.info().bn_running_stats, 219_572);
    assert_eq!(model.info().default_input, (96, 96));
    assert_eq!(model.info().bn_eps, 1e-5);
    assert_eq!(model.info().classes, ["LG", "LG-IS", "IS", "IS-LG"]);
    assert_eq!(model.plan(1, 96, 96).unwrap().macs(), 7_490_176);
    assert_eq!(model.plan(1, 224, 224).unwrap().macs(), 40_775_296);
}

// ----------------------------------------------------------------------------- weight files

/// A valid synthetic timm MobileNetV1 state_dict (F32, with `num_batches_tracked`).
fn entries(multiplier: f64, classes: usize) -> Vec<Entry> {
    let mut out = Vec::new();
    let shapes = mobilenetv1::timm_state_dict_shapes_with_multiplier(multiplier, classes);
    for (i, (name, shape)) in shapes.into_iter().enumerate() {
        let n: usize = shape.iter().product();
        let mut v = values(n, 100 + i as u64);
        if name.ends_with("running_var") || name.ends_with(".weight") && shape.len() == 1 {
            v.iter_mut().for_each(|x| *x += 1.0);
        }
        let bn_prefix = name.strip_suffix("running_var").map(str::to_string);
        out.push((name, safetensors::Dtype::F32, shape, f32_bytes(&v)));
        if let Some(prefix) = bn_prefix {
            out.push((
                format!("{prefix}num_batches_tracked"),
                safetensors::Dtype::I64,
                vec![],
                7i64.to_le_bytes().to_vec(),
            ));
        }
    }
    out
}

const ARCH: (&str, &str) = ("arch", "mobilenetv1_025");

fn build_entries(entries: &[Entry], meta: &[(&str, &str)]) -> Result<Model, Error> {
    let file = WeightFile::from_bytes(&serialize(entries, meta))?;
    build(None, &file, &BuildOptions::default())
}

fn problems(r: Result<Model, Error>) -> Vec<TensorProblem> {
    match r {
        Err(e @ Error::WeightMismatch { .. }) => {
            let line = e.to_string();
            assert!(!line.contains('\n'), "error is not one line: {line}");
            assert!(line.contains("mobilenetv1_025"), "error does not name the architecture: {line}");
            let Error::WeightMismatch { problems, .. } = e else { unreachable!() };
            problems
        }
        Err(e) => panic!("expected WeightMismatch, got {e}"),
        Ok(_) => panic!("expected WeightMismatch, got a model"),
    }
}

fn f32_entry(name: &str, shape: &[usize], seed: u64) -> Entry {
    let n = shape.iter().product();
    (name.into(), safetensors::Dtype::F32, shape.to_vec(), f32_bytes(&values(n, seed)))
}

#[test]
fn synthetic_files_of_other_widths_and_heads_load() {
    let m = build_entries(&entries(0.25, 4), &[ARCH]).unwrap();
    assert_eq!((m.info().params, m.info().bn_running_stats), (214_100, 5_472));
    assert_eq!(m.plan(1, 96, 96).unwrap().macs(), 7_490_176);
    // ARCHITECTURES.md §1: α = 0.5 → 831,588 Keras-style total; 1.0 with 1000 classes →
    // 4,231,976 PyTorch params.
    let m = build_entries(&entries(0.5, 4), &[ARCH]).unwrap();
    assert_eq!(m.info().params + m.info().bn_running_stats, 831_588);
    let m = build_entries(&entries(1.0, 1000), &[ARCH]).unwrap();
    assert_eq!(m.info().params, 4_231_976);
    assert_eq!(m.info().classes.len(), 1000);
    assert_eq!(m.info().classes[999], "class999");
    let m = build_entries(&entries(0.25, 3), &[ARCH, ("classes", "a,b,c"), ("preprocess", "keras")]).unwrap();
    assert_eq!(m.info().classes, ["a", "b", "c"]);
    assert_eq!(m.info().normalization.name(), "keras");
}

#[test]
fn missing_tensor_is_named() {
    let mut e = entries(0.25, 4);
    e.retain(|t| t.0 != "blocks.3.4.conv_pw.weight");
    let p = problems(build_entries(&e, &[ARCH]));
    assert_eq!(p, [TensorProblem::Missing { tensor: "blocks.3.4.conv_pw.weight".into() }]);
}

#[test]
fn pointwise_weight_with_the_wrong_input_width_is_a_shape_mismatch() {
    // blocks.2.0 takes the 32 channels of blocks.1; a file claiming 16 cannot be wired.
    let mut e = entries(0.25, 4);
    let t = e.iter_mut().find(|t| t.0 == "blocks.2.0.conv_pw.weight").unwrap();
    *t = f32_entry("blocks.2.0.conv_pw.weight", &[64, 16, 1, 1], 5);
    let p = problems(build_entries(&e, &[ARCH]));
    assert_eq!(
        p,
        [TensorProblem::Shape {
            tensor: "blocks.2.0.conv_pw.weight".into(),
            expected: vec![None, Some(32), Some(1), Some(1)],
            found: vec![64, 16, 1, 1],
        }]
    );
}

#[test]
fn dense_kernel_where_a_depthwise_one_belongs_is_a_shape_mismatch() {
    let mut e = entries(0.25, 4);
    let t = e.iter_mut().find(|t| t.0 == "blocks.1.1.conv_dw.weight").unwrap();
    *t = f32_entry("blocks.1.1.conv_dw.weight", &[32, 32, 3, 3], 6);
    let p = problems(build_entries(&e, &[ARCH]));
    assert_eq!(
        p,
        [TensorProblem::Shape {
            tensor: "blocks.1.1.conv_dw.weight".into(),
            expected: vec![Some(32), Some(1), Some(3), Some(3)],
            found: vec![32, 32, 3, 3],
        }]
    );
}

#[test]
fn head_conv_of_the_100h_variant_is_unexpected() {
    // timm `mobilenetv1_100h` adds conv_head + bn2 before the pool; this builder has no head
    // conv, so the tensors must be reported, not silently skipped.
    let mut e = entries(0.25, 4);
    e.push(f32_entry("conv_head.weight", &[1024, 256, 1, 1], 7));
    for (i, s) in ["weight", "bias", "running_mean", "running_var"].iter().enumerate() {
        e.push(f32_entry(&format!("bn2.{s}"), &[1024], 8 + i as u64));
    }
    let mut p = problems(build_entries(&e, &[ARCH]));
    p.sort_by_key(|q| q.to_string());
    let expected: Vec<TensorProblem> =
        ["bn2.bias", "bn2.running_mean", "bn2.running_var", "bn2.weight", "conv_head.weight"]
            .iter()
            .map(|t| TensorProblem::Unexpected { tensor: t.to_string() })
            .collect();
    assert_eq!(p, expected);
}

#[test]
fn an_extra_block_is_unexpected() {
    // A depth multiplier > 1 would add blocks; the topology is fixed at 13 blocks.
    let mut e = entries(0.25, 4);
    e.push(f32_entry("blocks.3.6.conv_dw.weight", &[128, 1, 3, 3], 12));
    let p = problems(build_entries(&e, &[ARCH]));
    assert_eq!(p, [TensorProblem::Unexpected { tensor: "blocks.3.6.conv_dw.weight".into() }]);
}

#[test]
fn a_mobilenetv2_file_is_not_a_mobilenetv1() {
    let file = WeightFile::read(&fixtures().join("mnv2_timm_w035_64x48_b2_f32/weights.safetensors")).unwrap();
    let p = problems(build(Some("mobilenetv1_025"), &file, &BuildOptions::default()));
    let has = |f: &dyn Fn(&TensorProblem) -> bool| p.iter().any(f);
    assert!(
        has(&|q| matches!(q, TensorProblem::Unexpected { tensor } if tensor == "conv_head.weight")),
        "{p:?}"
    );
    assert!(
        has(&|q| matches!(q, TensorProblem::Unexpected { tensor } if tensor == "blocks.1.0.conv_pwl.weight")),
        "{p:?}"
    );
    assert!(
        has(&|q| matches!(q, TensorProblem::Missing { tensor } if tensor == "blocks.3.4.conv_dw.weight")),
        "{p:?}"
    );
    assert!(has(&|q| matches!(q, TensorProblem::Shape { .. })), "{p:?}");
}
