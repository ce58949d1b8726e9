//! Helpers shared by the int8 kernel tests.
#![allow(dead_code)]

use crate::common::Rng;
use stairnet_ops::quant::{Requant, Rounding};
use stairnet_ops::Isa;

/// The CPU's own flags (not the variants' checks) for the extra features a variant name
/// implies: `vnni` kernels need AVX-512 VNNI and VBMI.
pub fn expected_supported(name: &str, isa: Isa) -> bool {
    if !isa.is_supported() {
        return false;
    }
    #[cfg(target_arch = "x86_64")]
    if name.contains("avx512vnni") {
        return std::is_x86_feature_detected!("avx512vnni") && std::is_x86_feature_detected!("avx512vbmi");
    }
    #[cfg(not(target_arch = "x86_64"))]
    if name.contains("vnni") {
        return false;
    }
    true
}

/// Asserts that `ran` holds exactly the variants of `all` this CPU's flags say it supports,
/// so a detection bug cannot silently skip a SIMD kernel.
pub fn assert_ran_expected(ran: &[&'static str], all: &[(&'static str, Isa)]) {
    let want: Vec<&str> =
        all.iter().filter(|(n, isa)| expected_supported(n, *isa)).map(|(n, _)| *n).collect();
    assert_eq!(ran, want.as_slice(), "variants run vs variants this CPU supports");
    if std::env::var_os("STAIRNET_EXPECT_AVX512").is_some() {
        assert!(
            ran.iter().any(|n| n.contains("avx512")),
            "STAIRNET_EXPECT_AVX512 is set but no AVX-512 kernel ran"
        );
    }
}

/// A random int8 value, with the extremes and the zero point over-represented.
pub fn q8(rng: &mut Rng, zp: i32) -> i8 {
    match rng.below(8) {
        0 => -128,
        1 => 127,
        2 => zp as i8,
        _ => rng.next_u64() as i8,
    }
}

/// A random int8 weight in [-127, 127], with the extremes and 0 over-represented.
pub fn weight(rng: &mut Rng) -> i8 {
    match rng.below(8) {
        0 => -127,
        1 => 127,
        2 => 0,
        _ => (rng.below(255) as i32 - 127) as i8,
    }
}

/// Random requantisation for `c` channels (`kind` 0: per tensor, 1: per channel, 2: extreme,
/// 3: per channel above 1): real multipliers from 2^-10.5 to 2^3 (kind 3: 2^-2 to 2^4; kind 2:
/// any multiplier and shift with zp_out 0), random zp_out and activation range.
pub fn requant(rng: &mut Rng, c: usize, kind: u8, rounding: Rounding) -> Requant {
    let n = if kind == 0 { 1 } else { c };
    if kind == 2 {
        let multiplier = (0..n)
            .map(|_| match rng.below(6) {
                0 => i32::MIN,
                1 => i32::MAX,
                2 => 1 << 30,
                _ => rng.next_u64() as i32,
            })
            .collect();
        let shift = (0..n).map(|_| rng.below(62) as i32 - 31).collect();
        return Requant { multiplier, shift, zp_out: 0, act_min: -128, act_max: 127, rounding };
    }
    // Kind 3: multipliers from 2^-2 to 2^4 (left shifts) for the large accumulators of
    // `bias_for` kind 3.
    let real: Vec<f64> = if kind == 3 {
        (0..n).map(|_| 2f64.powf(rng.unit() as f64 * 3.0 + 1.0)).collect()
    } else {
        (0..n).map(|_| 2f64.powf(rng.unit() as f64 * 13.5 - 10.5)).collect()
    };
    let zp_out = rng.below(256) as i32 - 128;
    let (lo, hi) = match rng.below(3) {
        0 => (-128, 127),
        1 => (zp_out, 127),
        _ => {
            let a = rng.below(256) as i32 - 128;
            let b = rng.below(256) as i32 - 128;
            (a.min(b), a.max(b))
        }
    };
    Requant::new(&real, zp_out, lo, hi, rounding)
}

/// A bias for requantisation kind `kind`: any int32 for the extreme kind 2, about ±2^25 to
/// ±2^30 for kind 3 (accumulators around the fast requantisation's bounds once shifted
/// left), else within ±2^16.
pub fn bias_for(rng: &mut Rng, kind: u8) -> i32 {
    match kind {
        2 => rng.next_u64() as i32,
        3 => {
            let v = (1i32 << (25 + rng.below(5))) + rng.below(1 << 24) as i32;
            if rng.below(2) == 0 {
                v
            } else {
                -v
            }
        }
        _ => rng.below(1 << 17) as i32 - (1 << 16),
    }
}
