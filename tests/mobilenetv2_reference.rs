//! MobileNetV2 against the PyTorch references in tests/fixtures (made by
//! tools/reference/regen.sh): logits and intermediate activations within
//! 1e-4 * max|reference|, argmax equal, for every kernel ISA this CPU has.

use stairnet::engine::weight_file::WeightFile;
use stairnet::engine::{Model, SessionOptions, Tensor};
use stairnet::models::{build, mobilenetv2::STAGES, BuildOptions};
use stairnet::ops::Isa;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Stated tolerance: float32 within 1e-4 of max|reference| (DEVELOPERS.md).
const TOL: f32 = 1e-4;

/// (case directory, weight file directory): the 97x131 case reuses the 224 weights.
const CASES: &[(&str, &str)] = &[
    ("mnv2_timm_w100_224_f16", "mnv2_timm_w100_224_f16"),
    ("mnv2_timm_w100_97x131_b2", "mnv2_timm_w100_224_f16"),
    ("mnv2_tv_w035_80_f16", "mnv2_tv_w035_80_f16"),
    ("mnv2_timm_w035_64x48_b2_f32", "mnv2_timm_w035_64x48_b2_f32"),
    ("mnv2_timm_w035_33x47_b3_c7_bf16", "mnv2_timm_w035_33x47_b3_c7_bf16"),
];

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// The graph node whose output the reference tensor `act.*` holds.
fn node_for(act: &str) -> Option<String> {
    let rest = act.strip_prefix("act.")?;
    Some(match rest {
        "stem" => "conv_stem".into(),
        "head" => "conv_head".into(),
        "pool" => "global_pool".into(),
        _ => {
            let i: usize = rest.strip_prefix("blocks.")?.parse().ok()?;
            let last = STAGES[i].0 - 1;
            if i == 0 {
                "blocks.0.0.conv_pw".into()
            } else {
                format!("blocks.{i}.{last}.conv_pwl")
            }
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

fn check_case(case: &str, weights: &str, isa: Isa) {
    let dir = fixtures();
    let file = WeightFile::read(&dir.join(weights).join("weights.safetensors")).unwrap();
    let model: Arc<Model> =
        Arc::new(build(None, &file, &BuildOptions { isa, record_layers: false }).unwrap());
    let io = WeightFile::read(&dir.join(case).join("io.safetensors")).unwrap();
    let input = io.get("input").unwrap();
    let x = Tensor::new(input.shape.clone(), input.to_f32().unwrap()).unwrap();
    let acts: Vec<String> = io.names().filter(|n| n.starts_with("act.")).map(String::from).collect();
    let nodes: Vec<String> = acts.iter().map(|a| node_for(a).unwrap()).collect();
    let node_refs: Vec<&str> = nodes.iter().map(|s| s.as_str()).collect();
    let mut session = model.session(SessionOptions { threads: 2, ..Default::default() }).unwrap();
    let (y, taps) = session.run_capture(&x, &node_refs).unwrap();
    // The production path (fused blocks, arena reuse) gives the same bits as the layer-by-layer
    // capture run.
    let y_run = session.run(&x).unwrap();
    assert!(
        y_run.data().iter().zip(y.data()).all(|(a, b)| a.to_bits() == b.to_bits()),
        "{case}: fused run differs from the layer-by-layer run"
    );

    let expected = io.get("output").unwrap();
    assert_eq!(y.shape(), &expected.shape[..], "{case}: output shape");
    let expected = expected.to_f32().unwrap();
    let mut report = Vec::new();
    for (name, tap) in acts.iter().zip(&taps) {
        let r = io.get(name).unwrap().to_f32().unwrap();
        let e = rel_err(tap.data(), &r);
        report.push(format!("{name} {e:.2e}"));
        assert!(e <= TOL, "{case} [{}]: {name} differs by {e:.3e} of max|reference|", isa.suffix());
    }
    let e = rel_err(y.data(), &expected);
    let k = model.num_classes();
    for (ours, reference) in y.data().chunks(k).zip(expected.chunks(k)) {
        assert_eq!(argmax(ours), argmax(reference), "{case}: argmax differs");
    }
    println!("{case} [{}]: output {e:.2e}; {}", isa.suffix(), report.join(", "));
    assert!(e <= TOL, "{case} [{}]: output differs by {e:.3e} of max|reference|", isa.suffix());
}

#[test]
fn every_fixture_case_is_listed() {
    for entry in std::fs::read_dir(fixtures()).unwrap() {
        let name = entry.unwrap().file_name().into_string().unwrap();
        if name.starts_with("mnv2_") {
            assert!(CASES.iter().any(|(c, _)| *c == name), "fixture {name} is not checked by this test");
        }
    }
}

#[test]
fn mobilenetv2_matches_pytorch_with_the_best_kernels() {
    for (case, weights) in CASES {
        check_case(case, weights, Isa::detect());
    }
}

#[test]
fn mobilenetv2_matches_pytorch_with_every_supported_isa() {
    for isa in [Isa::Scalar, Isa::Wide, Isa::Avx2, Isa::Avx512] {
        if isa.is_supported() {
            for (case, weights) in &CASES[2..] {
                check_case(case, weights, isa);
            }
        }
    }
}

#[test]
fn full_size_model_reports_the_published_counts() {
    let file = WeightFile::read(&fixtures().join("mnv2_timm_w100_224_f16/weights.safetensors")).unwrap();
    let model = build(None, &file, &BuildOptions::default()).unwrap();
    assert_eq!(model.info().params, 2_228_996);
    assert_eq!(model.info().params + model.info().bn_running_stats, 2_263_108);
    assert_eq!(model.plan(1, 224, 224).unwrap().macs(), 299_499_392);
}
