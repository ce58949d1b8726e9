//! AVX2 loads and stores of eight f32 lanes, all of them or the lanes of a mask, the choice a
//! compile-time constant.
//!
//! Why not always `vmaskmovps`: its store form is microcoded on AMD Zen 2/3 (tens of cycles
//! per store), so kernels that stored every full vector through a mask ran store-bound there
//! (MobileNetV2's k = 16 expansion: 17 GMAC/s masked, 35 plain, AMD EPYC Zen 3). The flag is a
//! const generic rather than a run-time branch: a run-time `if` in a register tile's epilogue
//! made LLVM keep the accumulators in memory inside the k loop.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Eight values at `p` when `FULL`, else the lanes of `mask` (the others zero).
///
/// # Safety
/// `p` is valid for reading eight values when `FULL`, else the lanes set in `mask`; the CPU
/// supports AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) unsafe fn load<const FULL: bool>(p: *const f32, mask: __m256i) -> __m256 {
    // SAFETY: forwarded to the caller; masked-off lanes are not accessed.
    unsafe {
        if FULL {
            _mm256_loadu_ps(p)
        } else {
            _mm256_maskload_ps(p, mask)
        }
    }
}

/// Stores the eight lanes of `y` at `p` when `FULL`, else the lanes of `mask`.
///
/// # Safety
/// `p` is valid for writing eight values when `FULL`, else the lanes set in `mask`; the CPU
/// supports AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) unsafe fn store<const FULL: bool>(p: *mut f32, mask: __m256i, y: __m256) {
    // SAFETY: forwarded to the caller; masked-off lanes are not accessed.
    unsafe {
        if FULL {
            _mm256_storeu_ps(p, y)
        } else {
            _mm256_maskstore_ps(p, mask, y)
        }
    }
}
