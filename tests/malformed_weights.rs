//! Weight files that are valid safetensors but wrong for the architecture: each must give a
//! typed error naming the problem, on one line, and never a panic.

#[path = "common/weights.rs"]
mod common_weights;

use common_weights::*;
use stairnet::engine::weight_file::WeightFile;
use stairnet::engine::{Error, TensorProblem};
use stairnet::models::{build, BuildOptions};

fn build_bytes(bytes: &[u8], arch: Option<&str>) -> Result<stairnet::engine::Model, Error> {
    let file = WeightFile::from_bytes(bytes)?;
    build(arch, &file, &BuildOptions::default())
}

fn build_entries(entries: &[Entry], meta: &[(&str, &str)]) -> Result<stairnet::engine::Model, Error> {
    build_bytes(&serialize(entries, meta), None)
}

const ARCH: (&str, &str) = ("arch", "mobilenetv2_100");

fn problems(r: Result<stairnet::engine::Model, Error>) -> Vec<TensorProblem> {
    match r {
        Err(e @ Error::WeightMismatch { .. }) => {
            let line = e.to_string();
            assert!(!line.contains('\n'), "error is not one line: {line}");
            let Error::WeightMismatch { problems, .. } = e else { unreachable!() };
            problems
        }
        Err(e) => panic!("expected WeightMismatch, got {e}"),
        Ok(_) => panic!("expected WeightMismatch, got a model"),
    }
}

fn replace(entries: &mut [Entry], name: &str, f: impl FnOnce(&mut Entry)) {
    let e = entries.iter_mut().find(|e| e.0 == name).unwrap();
    f(e);
}

#[test]
fn valid_synthetic_file_builds_with_2_228_996_params() {
    let m = build_entries(&mobilenetv2_entries(), &[ARCH]).unwrap();
    assert_eq!(m.info().params, 2_228_996);
    assert_eq!(m.info().params + m.info().bn_running_stats, 2_263_108);
    assert_eq!(m.info().classes, ["LG", "LG-IS", "IS", "IS-LG"]);
    assert_eq!(m.plan(1, 224, 224).unwrap().macs(), 299_499_392);
}

#[test]
fn missing_tensor_is_named() {
    let mut e = mobilenetv2_entries();
    e.retain(|t| t.0 != "blocks.3.1.bn2.running_var");
    let p = problems(build_entries(&e, &[ARCH]));
    assert_eq!(p, [TensorProblem::Missing { tensor: "blocks.3.1.bn2.running_var".into() }]);
}

#[test]
fn every_problem_is_reported_at_once() {
    let mut e = mobilenetv2_entries();
    e.retain(|t| t.0 != "bn1.bias" && t.0 != "classifier.bias");
    e.push(("extra.weight".into(), safetensors::Dtype::F32, vec![2], f32_bytes(&[1.0, 2.0])));
    let p = problems(build_entries(&e, &[ARCH]));
    assert!(p.contains(&TensorProblem::Missing { tensor: "bn1.bias".into() }), "{p:?}");
    assert!(p.contains(&TensorProblem::Missing { tensor: "classifier.bias".into() }), "{p:?}");
    assert!(p.contains(&TensorProblem::Unexpected { tensor: "extra.weight".into() }), "{p:?}");
}

#[test]
fn unexpected_extra_tensor_is_reported() {
    let mut e = mobilenetv2_entries();
    e.push(("aux_head.weight".into(), safetensors::Dtype::F32, vec![4, 1280], f32_bytes(&values(5120, 9))));
    let p = problems(build_entries(&e, &[ARCH]));
    assert_eq!(p, [TensorProblem::Unexpected { tensor: "aux_head.weight".into() }]);
}

#[test]
fn transposed_conv_weight_is_a_shape_mismatch() {
    let mut e = mobilenetv2_entries();
    replace(&mut e, "conv_stem.weight", |t| t.2 = vec![3, 32, 3, 3]);
    let p = problems(build_entries(&e, &[ARCH]));
    assert!(
        matches!(&p[0], TensorProblem::Shape { tensor, found, .. } if tensor == "conv_stem.weight" && found == &[3, 32, 3, 3]),
        "{p:?}"
    );
}

#[test]
fn depthwise_weight_with_wrong_group_width_is_a_shape_mismatch() {
    let mut e = mobilenetv2_entries();
    replace(&mut e, "blocks.2.1.conv_dw.weight", |t| {
        t.2 = vec![96, 2, 3, 3];
    });
    let p = problems(build_entries(&e, &[ARCH]));
    assert!(
        p.iter().any(
            |q| matches!(q, TensorProblem::Shape { tensor, .. } if tensor == "blocks.2.1.conv_dw.weight")
        ),
        "{p:?}"
    );
}

#[test]
fn zero_size_tensor_is_a_shape_mismatch() {
    let mut e = mobilenetv2_entries();
    replace(&mut e, "classifier.weight", |t| {
        t.2 = vec![0, 1280];
        t.3 = Vec::new();
    });
    let p = problems(build_entries(&e, &[ARCH]));
    assert!(
        p.iter().any(|q| matches!(q, TensorProblem::Shape { tensor, .. } if tensor == "classifier.weight")),
        "{p:?}"
    );
}

#[test]
fn scalar_where_vector_needed_is_a_shape_mismatch() {
    let mut e = mobilenetv2_entries();
    replace(&mut e, "classifier.bias", |t| {
        t.2 = vec![];
        t.3 = f32_bytes(&[0.5]);
    });
    let p = problems(build_entries(&e, &[ARCH]));
    assert!(
        p.iter().any(|q| matches!(q, TensorProblem::Shape { tensor, .. } if tensor == "classifier.bias")),
        "{p:?}"
    );
}

#[test]
fn integer_weight_is_a_dtype_problem() {
    let mut e = mobilenetv2_entries();
    replace(&mut e, "conv_head.weight", |t| t.1 = safetensors::Dtype::I32);
    let p = problems(build_entries(&e, &[ARCH]));
    assert!(matches!(&p[..], [TensorProblem::Dtype { tensor, .. }] if tensor == "conv_head.weight"), "{p:?}");
}

#[test]
fn nan_weight_is_reported_with_its_index() {
    let mut e = mobilenetv2_entries();
    replace(&mut e, "blocks.1.0.conv_pw.weight", |t| t.3[40..44].copy_from_slice(&f32::NAN.to_le_bytes()));
    let p = problems(build_entries(&e, &[ARCH]));
    assert!(
        matches!(&p[..], [TensorProblem::Value { tensor, index: 10, .. }] if tensor == "blocks.1.0.conv_pw.weight"),
        "{p:?}"
    );
}

#[test]
fn infinite_weight_is_reported() {
    let mut e = mobilenetv2_entries();
    replace(&mut e, "bn2.weight", |t| t.3[0..4].copy_from_slice(&f32::NEG_INFINITY.to_le_bytes()));
    let p = problems(build_entries(&e, &[ARCH]));
    assert!(
        matches!(&p[..], [TensorProblem::Value { tensor, index: 0, .. }] if tensor == "bn2.weight"),
        "{p:?}"
    );
}

#[test]
fn negative_running_variance_is_reported() {
    let mut e = mobilenetv2_entries();
    replace(&mut e, "blocks.4.0.bn1.running_var", |t| t.3[8..12].copy_from_slice(&(-2.0f32).to_le_bytes()));
    let p = problems(build_entries(&e, &[ARCH]));
    assert!(
        matches!(&p[..], [TensorProblem::Value { tensor, index: 2, .. }] if tensor == "blocks.4.0.bn1.running_var"),
        "{p:?}"
    );
}

#[test]
fn bad_bn_eps_is_invalid_config() {
    for eps in ["0", "-1e-5", "abc", "NaN", "inf"] {
        let r = build_entries(&mobilenetv2_entries(), &[ARCH, ("bn_eps", eps)]);
        assert!(
            matches!(&r, Err(Error::InvalidConfig { key, .. }) if key == "bn_eps"),
            "eps {eps}: {:?}",
            r.err()
        );
    }
}

#[test]
fn class_names_must_match_the_head() {
    let r = build_entries(&mobilenetv2_entries(), &[ARCH, ("classes", "LG,IS")]);
    assert!(matches!(&r, Err(Error::InvalidConfig { key, .. }) if key == "classes"), "{:?}", r.err());
}

#[test]
fn unknown_preprocess_is_invalid_config() {
    let r = build_entries(&mobilenetv2_entries(), &[ARCH, ("preprocess", "sepia")]);
    assert!(matches!(&r, Err(Error::InvalidConfig { key, .. }) if key == "preprocess"), "{:?}", r.err());
}

#[test]
fn unknown_arch_is_named() {
    let r = build_entries(&mobilenetv2_entries(), &[("arch", "resnet50")]);
    assert!(matches!(&r, Err(Error::UnknownArch { name, .. }) if name == "resnet50"), "{:?}", r.err());
}

#[test]
fn no_arch_anywhere_is_missing_arch() {
    let r = build_entries(&mobilenetv2_entries(), &[]);
    assert!(matches!(r, Err(Error::MissingArch)), "{:?}", r.err());
}

#[test]
fn timm_file_loaded_as_torchvision_lists_every_name() {
    let r = build_bytes(&serialize(&mobilenetv2_entries(), &[]), Some("mobilenet_v2"));
    let p = problems(r);
    assert!(p
        .iter()
        .any(|q| matches!(q, TensorProblem::Missing { tensor } if tensor == "features.0.0.weight")));
    assert!(p
        .iter()
        .any(|q| matches!(q, TensorProblem::Unexpected { tensor } if tensor == "conv_stem.weight")));
}

#[test]
fn classifier_with_wrong_feature_width_is_a_shape_mismatch() {
    let mut e = mobilenetv2_entries();
    replace(&mut e, "classifier.weight", |t| {
        t.2 = vec![4, 1000];
        t.3 = f32_bytes(&values(4000, 3));
    });
    let p = problems(build_entries(&e, &[ARCH]));
    assert!(
        matches!(&p[..], [TensorProblem::Shape { tensor, .. }, ..] if tensor == "classifier.weight"),
        "{p:?}"
    );
}

#[test]
fn seven_class_head_is_read_from_the_shape() {
    let mut e = mobilenetv2_entries();
    replace(&mut e, "classifier.weight", |t| {
        t.2 = vec![7, 1280];
        t.3 = f32_bytes(&values(7 * 1280, 3));
    });
    replace(&mut e, "classifier.bias", |t| {
        t.2 = vec![7];
        t.3 = f32_bytes(&values(7, 4));
    });
    let m = build_entries(&e, &[ARCH]).unwrap();
    assert_eq!(m.num_classes(), 7);
    assert_eq!(m.info().classes[6], "class6");
}
