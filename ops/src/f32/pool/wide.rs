//! Portable global average pooling on `wide::f32x8`: 8 channels per vector, safe code.
//!
//! Why it exists: the portable baseline (the per-lane operations are the reference's, so the
//! result is bit-identical to it). Indicative: 7x7x1280 in 5.0 us on Intel(R) Xeon(R) Processor.

use super::PoolVariant;
use crate::Isa;
use wide::f32x8;

const L: usize = 8;

/// `f32_gavgpool_c8_wide`.
pub(super) const VARIANT: PoolVariant =
    PoolVariant { name: "f32_gavgpool_c8_wide", isa: Isa::Wide, lanes: L, run };

/// Safe; `unsafe` only to fit [`super::PoolFn`].
///
/// # Safety
/// None beyond the slice lengths the caller checks (all accesses are bounds-checked).
unsafe fn run(hw: usize, c: usize, input: &[f32], out: &mut [f32]) {
    let inv = 1.0 / hw as f32;
    let full = c / L * L;
    for ch in (0..full).step_by(L) {
        let mut acc = f32x8::ZERO;
        for px in 0..hw {
            let v: [f32; L] = input[px * c + ch..px * c + ch + L].try_into().expect("8 values");
            acc += f32x8::new(v);
        }
        out[ch..ch + L].copy_from_slice(&(acc * f32x8::splat(inv)).to_array());
    }
    for ch in full..c {
        let mut acc = 0.0f32;
        for px in 0..hw {
            acc += input[px * c + ch];
        }
        out[ch] = acc * inv;
    }
}
