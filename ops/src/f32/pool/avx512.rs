//! AVX-512F global average pooling: 64 channels (four zmm, four independent add chains) per
//! pass over the pixels, masked tail.
//!
//! Why it wins: the reduction is one load + one add per 16 channels and pixel; four chains hide
//! the add latency. Indicative (Intel(R) Xeon(R) Processor, model 167, best of 50): 7x7x1280 in
//! 3.4 us (18 Gelem/s) vs 5.2 us scalar: the op is memory-bound and negligible in MobileNetV2.

use super::PoolVariant;
use crate::Isa;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

const L: usize = 16;
const NV: usize = 4;

/// `f32_gavgpool_c64_avx512`.
pub(super) const VARIANT: PoolVariant =
    PoolVariant { name: "f32_gavgpool_c64_avx512", isa: Isa::Avx512, lanes: L * NV, run };

/// # Safety
/// See [`super::PoolFn`]; the CPU supports AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn run(hw: usize, c: usize, input: &[f32], out: &mut [f32]) {
    let inv = _mm512_set1_ps(1.0 / hw as f32);
    let (ip, op) = (input.as_ptr(), out.as_mut_ptr());
    for ch in (0..c).step_by(L * NV) {
        // Vectors wholly past the last channel are skipped, so no pointer is ever formed
        // beyond the end of `input` or `out` (found by Miri in the AVX2 build).
        let live = (c - ch).div_ceil(L).min(NV);
        let mut mask = [0u16; NV];
        for (v, m) in mask.iter_mut().enumerate() {
            *m = ((1u32 << (c - ch).saturating_sub(v * L).min(L)) - 1) as u16;
        }
        let mut acc = [_mm512_setzero_ps(); NV];
        // SAFETY: only vectors v < live (v * 16 < c - ch) form pointers; pixel px, channel
        // ch + v * 16 + lane < c is inside input (hw * c values, checked
        // by the caller); the masks limit every access to channels below c; out has c values.
        unsafe {
            for px in 0..hw {
                let p = ip.add(px * c + ch);
                for (v, a) in acc.iter_mut().enumerate().take(live) {
                    *a = _mm512_add_ps(*a, _mm512_maskz_loadu_ps(mask[v], p.add(v * L)));
                }
            }
            for (v, a) in acc.iter().enumerate().take(live) {
                _mm512_mask_storeu_ps(op.add(ch + v * L), mask[v], _mm512_mul_ps(*a, inv));
            }
        }
    }
}

/// # Safety
/// Never called: the variant that reaches it needs a CPU feature that is never detected off
/// x86-64 (the stub only keeps the variant table the same on every target).
#[cfg(not(target_arch = "x86_64"))]
unsafe fn run(_: usize, _: usize, _: &[f32], _: &mut [f32]) {
    unreachable!("AVX-512 is never detected off x86-64")
}
