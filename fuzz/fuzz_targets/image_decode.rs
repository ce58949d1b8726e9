//! Bytes → `image_input::decode_image` with the default (device) limits → `preprocess` to a
//! 32x32 ImageNet-normalised CHW tensor.
//!
//! Invariants: a decoded image has non-zero dimensions within the limits and exactly
//! `3 * w * h` RGB bytes; preprocessing it gives 3072 finite values; every failure is a typed
//! one-line error.
#![no_main]

use libfuzzer_sys::fuzz_target;
use stairnet::engine::image_input::{decode_image, preprocess, ImageLimits, Normalization};

fuzz_target!(|data: &[u8]| {
    let limits = ImageLimits::default();
    match decode_image(data, &limits) {
        Ok(img) => {
            assert!(img.width > 0 && img.height > 0);
            assert!(img.width <= limits.max_width && img.height <= limits.max_height);
            assert_eq!(img.rgb.len(), 3 * img.width as usize * img.height as usize);
            let t = preprocess(&img, 32, 32, Normalization::IMAGENET).expect("a decoded image preprocesses");
            assert_eq!(t.len(), 3 * 32 * 32);
            assert!(t.iter().all(|v| v.is_finite()));
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(!msg.is_empty() && !msg.contains('\n'), "{msg:?}");
        }
    }
});
