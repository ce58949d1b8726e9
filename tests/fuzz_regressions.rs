//! Defects found by the fuzzers and Miri (RELIABILITY.md §1), kept as regression tests:
//! each input must now give a typed one-line error, never a panic or an abort.

#[path = "common/weights.rs"]
mod common_weights;

use stairnet::engine::image_input::{decode_image, ImageError, ImageLimits};
use stairnet::engine::weight_file::WeightFile;
use stairnet::engine::{Error, SessionOptions};
use stairnet::models::{build, BuildOptions};
use std::path::Path;
use std::sync::Arc;

#[test]
fn jpegs_that_panic_inside_zune_jpeg_are_decode_errors() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions/image_decode");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let bytes = std::fs::read(&path).unwrap();
        match decode_image(&bytes, &ImageLimits::default()) {
            Err(e @ ImageError::Decode { .. }) => assert!(!e.to_string().contains('\n'), "{e}"),
            other => panic!("{}: expected a decode error, got {other:?}", path.display()),
        }
        n += 1;
    }
    assert!(n >= 5, "{n} regression inputs");
}

#[test]
fn zero_size_input_with_a_huge_batch_is_a_shape_error_not_an_abort() {
    let bytes =
        common_weights::serialize(&common_weights::mobilenetv2_entries(), &[("arch", "mobilenetv2_100")]);
    let model =
        Arc::new(build(None, &WeightFile::from_bytes(&bytes).unwrap(), &BuildOptions::default()).unwrap());
    let mut s = model.session(SessionOptions::default()).unwrap();
    let x = stairnet::engine::Tensor::new(vec![1 << 40, 3, 0, 1], Vec::new()).unwrap();
    assert!(matches!(s.run(&x), Err(Error::InputShape { .. })));
}

#[test]
fn metadata_values_with_newlines_give_one_line_errors() {
    let entries = common_weights::mobilenetv2_entries();
    for meta in [
        [("arch", "mobilenetv2_100"), ("bn_eps", "1\n\te-3")],
        [("arch", "mobilenetv2_100"), ("preprocess", "imagenet\nkeras")],
        [("arch", "mobilenet\nv2"), ("bn_eps", "1e-5")],
    ] {
        let file = WeightFile::from_bytes(&common_weights::serialize(&entries, &meta)).unwrap();
        let err = build(None, &file, &BuildOptions::default()).err().unwrap();
        assert!(!err.to_string().contains('\n'), "{err}");
    }
}
