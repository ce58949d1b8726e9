//! A named variant (`--arch mobilenetv2_050`, `mobilevit_s`) must match the weights' width:
//! the wrong name is an error naming the width found, not a model printed under that name.

use stairnet_engine::weight_file::WeightFile;
use stairnet_models::{build, BuildOptions};
use std::path::PathBuf;

fn fixture(case: &str) -> WeightFile {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/fixtures")
        .join(case)
        .join("weights.safetensors");
    WeightFile::read(&p).unwrap()
}

fn error(arch: &str, file: &WeightFile) -> String {
    match build(Some(arch), file, &BuildOptions::default()) {
        Ok(m) => panic!("{arch} accepted, built as {}", m.info().arch),
        Err(e) => e.to_string(),
    }
}

#[test]
fn mobilenetv2_width_names_must_match_the_weights() {
    let w100 = fixture("mnv2_timm_w100_224_f16");
    for wrong in ["mobilenetv2_035", "mobilenetv2_050", "mobilenetv2_075", "mobilenetv2_140"] {
        let e = error(wrong, &w100);
        assert!(e.contains("width 1.0") && e.contains("mobilenetv2_100"), "{wrong}: {e}");
    }
    assert_eq!(
        build(Some("mobilenetv2_100"), &w100, &BuildOptions::default()).unwrap().info().arch,
        "mobilenetv2_100"
    );
    let w035 = fixture("mnv2_timm_w035_64x48_b2_f32");
    let e = error("mobilenetv2_100", &w035);
    assert!(e.contains("width 0.35") && e.contains("mobilenetv2_035"), "{e}");
    // Quantized files keep the shapes, so the check holds for them too.
    let q = fixture("q_mnv2_w035_65x49_b2_int8");
    assert!(error("mobilenetv2_050", &q).contains("width 0.35"));
}

#[test]
fn mobilevit_size_names_must_match_the_weights() {
    let xxs = fixture("mvit_xxs_256_f16");
    let e = error("mobilevit_s", &xxs);
    assert!(e.contains("size XXS") && e.contains("mobilevit_xxs"), "{e}");
    let xs = fixture("mvit_xs_64_f16");
    assert!(error("mobilevit_xxs", &xs).contains("mobilevit_xs"));
    assert!(build(Some("mobilevit_xs"), &xs, &BuildOptions::default()).is_ok());
}

/// Widths that no name stands for still load (the family reads widths from the shapes).
#[test]
fn unnamed_widths_still_load() {
    let w0125 = fixture("mnv1_timm_w0125_47x33_b3_c7_f32");
    assert!(build(Some("mobilenetv1_025"), &w0125, &BuildOptions::default()).is_ok());
}
