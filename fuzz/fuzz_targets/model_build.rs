//! The embedded valid MobileNetV2-0.35 weight file with fuzzed edits (metadata values, tensor
//! shapes, dtypes, names, removals, poked special values, transposed shapes, the `arch`
//! argument; see `stairnet_fuzz::Edit`) → `WeightFile::from_bytes` → `stairnet::models::build`.
//!
//! When the build succeeds, the model is planned and run at 1x3x32x32 with the default
//! non-finite policy; when it fails, the error must be typed and one line. Catches the
//! division-by-zero / bad-config class (TFLite) and shape reinterpretations.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::sync::{Arc, OnceLock};

use stairnet::engine::weight_file::WeightFile;
use stairnet::engine::{SessionOptions, Tensor};
use stairnet::models::{build, BuildOptions};
use stairnet_fuzz::{apply_edits, serialize, Edit};

fn base() -> &'static WeightFile {
    static B: OnceLock<WeightFile> = OnceLock::new();
    B.get_or_init(|| WeightFile::from_bytes(stairnet_fuzz::SMALL_MODEL).expect("fixture loads"))
}

fn one_line(e: &dyn std::fmt::Display) {
    let msg = e.to_string();
    assert!(!msg.is_empty() && !msg.contains('\n'), "{msg:?}");
}

fuzz_target!(|data: &[u8]| {
    let edits = Edit::decode(data);
    let (entries, meta, arch) = apply_edits(base(), &edits);
    let bytes = serialize(&entries, &meta);
    let file = match WeightFile::from_bytes(&bytes) {
        Ok(f) => f,
        Err(e) => return one_line(&e),
    };
    let model = match build(arch, &file, &BuildOptions::default()) {
        Ok(m) => Arc::new(m),
        Err(e) => return one_line(&e),
    };
    let classes = model.num_classes();
    assert!(classes > 0);
    assert_eq!(model.info().classes.len(), classes);
    if let Err(e) = model.layers(32, 32) {
        return one_line(&e);
    }
    let mut s = model.session(SessionOptions { threads: 1, ..Default::default() }).expect("session");
    let x = Tensor::new(vec![1, 3, 32, 32], vec![0.5; 3 * 32 * 32]).expect("tensor");
    match s.run(&x) {
        Ok(y) => {
            assert_eq!(y.shape(), &[1, classes]);
            assert!(y.data().iter().all(|v| v.is_finite()));
        }
        Err(e) => one_line(&e),
    }
});
