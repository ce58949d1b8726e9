//! AVX2 + FMA depthwise convolution: 8 channels per ymm, taps of one channel group held in
//! registers across an output row, `vmaskmov` loads/stores for the channel tail.
//!
//! Why it wins: per tap and 8 channels the interior loop issues one (masked) input load and one
//! FMA, with the weights already in registers. Indicative figures (Intel(R) Xeon(R) Processor,
//! model 167, best of 15 runs on a shared 2-core VM) are in the docs of `VARIANT`.

use super::{interior_x, DwShape, DwVariant, PackedDw};
use crate::{Activation, Isa};
use std::ops::Range;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

const L: usize = 8;
/// Largest compile-time tap count kept in registers.
const MAX_TAPS: usize = 25;

/// `f32_dwconv_c8_avx2`.
///
/// Indicative (Intel(R) Xeon(R) Processor, model 167, best of 15 runs, shared 2-core VM):
/// 29-33 GFLOP/s on 3x3 s1 layers that fit L2, 36 GFLOP/s on 5x5, 15-24 GFLOP/s on stride 2;
/// 2 pixels per block (9 weights + 2 accumulators + 4 columns fit the 16 ymm registers).
pub(super) const VARIANT: DwVariant = DwVariant { name: "f32_dwconv_c8_avx2", isa: Isa::Avx2, lanes: L, run };

/// # Safety
/// See [`super::DwFn`]; the CPU supports AVX2 and FMA.
#[allow(clippy::too_many_arguments)] // the DwFn signature
unsafe fn run(
    s: &DwShape,
    input: &[f32],
    w: &PackedDw,
    bias: &[f32],
    act: Activation,
    silu: bool,
    out: &mut [f32],
    rows: Range<usize>,
) {
    // SAFETY: forwarded preconditions; each arm's constants equal the shape's kh, kw, sw
    // (0 means "read it from the shape at run time"), FULL is true iff c is a multiple of 8.
    unsafe {
        match (s.kh, s.kw, s.sw, s.c.is_multiple_of(L)) {
            (3, 3, 1, true) => body::<3, 3, 1, true>(s, input, w, bias, act, silu, out, rows),
            (3, 3, 2, true) => body::<3, 3, 2, true>(s, input, w, bias, act, silu, out, rows),
            (5, 5, 1, true) => body::<5, 5, 1, true>(s, input, w, bias, act, silu, out, rows),
            (5, 5, 2, true) => body::<5, 5, 2, true>(s, input, w, bias, act, silu, out, rows),
            (3, 3, 1, false) => body::<3, 3, 1, false>(s, input, w, bias, act, silu, out, rows),
            (3, 3, 2, false) => body::<3, 3, 2, false>(s, input, w, bias, act, silu, out, rows),
            (5, 5, 1, false) => body::<5, 5, 1, false>(s, input, w, bias, act, silu, out, rows),
            (5, 5, 2, false) => body::<5, 5, 2, false>(s, input, w, bias, act, silu, out, rows),
            (_, _, _, true) => body::<0, 0, 0, true>(s, input, w, bias, act, silu, out, rows),
            (_, _, _, false) => body::<0, 0, 0, false>(s, input, w, bias, act, silu, out, rows),
        }
    }
}

/// Output pixels computed together on interior columns (independent FMA chains, shared loads).
const PX: usize = 2;
/// Room for the `(PX - 1) * SW + KW` input columns one block reads per kernel row.
const MAX_COLS: usize = 16;

/// Load of the channel lanes of one pixel: all eight when `FULL`, else the lanes of `mask`.
///
/// # Safety
/// `p` is valid for eight values when `FULL`, else for the lanes set in `mask`; the CPU
/// supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn ld<const FULL: bool>(mask: __m256i, p: *const f32) -> __m256 {
    // SAFETY: forwarded to the caller; masked-off lanes are not accessed.
    unsafe { crate::f32::ymm::load::<FULL>(p, mask) }
}

/// `min(hi, max(lo, acc + bias))` stored at `p`: all eight lanes when `FULL`, else the lanes
/// of `mask`.
///
/// # Safety
/// `p` is valid for writing eight values when `FULL`, else the lanes set in `mask`; the CPU
/// supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn finish<const FULL: bool>(
    p: *mut f32,
    mask: __m256i,
    acc: __m256,
    bias: __m256,
    lo: __m256,
    hi: __m256,
) {
    // max(lo, y) / min(hi, y) return y when y is NaN, as Activation::apply does.
    let y = _mm256_min_ps(hi, _mm256_max_ps(lo, _mm256_add_ps(acc, bias)));
    // SAFETY: forwarded to the caller; masked-off lanes are not accessed.
    unsafe { crate::f32::ymm::store::<FULL>(p, mask, y) }
}

/// SiLU in place on `n` pixels `stride` values apart from `p` (lanes of `mask`): one output row
/// of one channel group, just stored and still in L1. Kept out of line: inlined, its constants
/// crowd the registers of the pixel blocks (the GEMM tile spilled its accumulators that way).
///
/// # Safety
/// The `n` pixels are valid for reading and writing the lanes set in `mask`; the CPU supports
/// AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline(never)]
unsafe fn silu_pixels<const FULL: bool>(p: *mut f32, stride: usize, n: usize, mask: __m256i) {
    use crate::f32::ymm::{load, store};
    for j in 0..n {
        // SAFETY: forwarded to the caller; masked-off lanes are not accessed.
        unsafe {
            let q = p.add(j * stride);
            store::<FULL>(q, mask, crate::f32::silu::silu256(load::<FULL>(q, mask)));
        }
    }
}

/// The kernel body, monomorphised for `KH x KW` taps at horizontal stride `SW`
/// (`0` = generic: taken from `s`, weights read from memory per tap) and for `FULL`: `c` a
/// multiple of 8, so every channel group is accessed with plain loads and stores.
///
/// Interior columns are computed `PX` pixels at a time; kernel rows outside the image are
/// skipped per row, kernel columns outside it per tap (border columns only). Every pixel is the
/// same FMA chain over its in-bounds taps in `(ky, kx)` order, whichever path computes it.
///
/// # Safety
/// See [`super::DwFn`]; the CPU supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)] // the DwFn signature
unsafe fn body<const KH: usize, const KW: usize, const SW: usize, const FULL: bool>(
    s: &DwShape,
    input: &[f32],
    w: &PackedDw,
    bias: &[f32],
    act: Activation,
    silu: bool,
    out: &mut [f32],
    rows: Range<usize>,
) {
    let fixed = KH != 0;
    let (kh, kw, sw) = if fixed { (KH, KW, SW) } else { (s.kh, s.kw, s.sw) };
    let (c, taps) = (s.c, kh * kw);
    let (ox_lo, ox_hi) = interior_x(s);
    let (lo, hi) = act.bounds();
    let (lo, hi) = (_mm256_set1_ps(lo), _mm256_set1_ps(hi));
    let (ip, wp, bp, op) = (input.as_ptr(), w.data.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
    for (ri, oy) in rows.enumerate() {
        let iy0 = (oy * s.sh) as isize - s.pad.top as isize;
        // Kernel rows inside the image: ky0..ky1.
        let ky0 = (-iy0).clamp(0, kh as isize) as usize;
        let ky1 = (s.h as isize - iy0).clamp(ky0 as isize, kh as isize) as usize;
        for ch in (0..c).step_by(L) {
            let mask = _mm256_cmpgt_epi32(
                _mm256_set1_epi32((c - ch).min(L) as i32),
                _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
            );
            // SAFETY (whole group): weights hold ceil(c / 8) * taps * 8 values (checked by the
            // caller); bias has c values and the mask limits lanes to ch..c; input rows are
            // read only for ky in ky0..ky1 (inside the image) and input columns only for ox in
            // the interior range (all taps inside by construction of interior_x) or after a
            // per-tap check; outputs are pixels of the requested rows, lanes limited by mask.
            unsafe {
                let gw = wp.add(ch * taps);
                let mut wv = [_mm256_setzero_ps(); MAX_TAPS];
                if fixed {
                    for (t, x) in wv.iter_mut().enumerate().take(taps) {
                        *x = _mm256_loadu_ps(gw.add(t * L));
                    }
                }
                let bv = ld::<FULL>(mask, bp.add(ch));
                let mut ox = 0;
                while ox < s.ow {
                    let ix0 = (ox * sw) as isize - s.pad.left as isize;
                    if fixed && ox >= ox_lo && ox + PX <= ox_hi {
                        let mut acc = [_mm256_setzero_ps(); PX];
                        for ky in 0..KH {
                            if ky < ky0 || ky >= ky1 {
                                continue;
                            }
                            let rp = ip.add((((iy0 + ky as isize) as usize) * s.w + ix0 as usize) * c + ch);
                            let mut xs = [_mm256_setzero_ps(); MAX_COLS];
                            for (q, x) in xs.iter_mut().enumerate().take((PX - 1) * SW + KW) {
                                *x = ld::<FULL>(mask, rp.add(q * c));
                            }
                            for kx in 0..KW {
                                for (j, a) in acc.iter_mut().enumerate() {
                                    *a = _mm256_fmadd_ps(xs[j * SW + kx], wv[ky * KW + kx], *a);
                                }
                            }
                        }
                        for (j, a) in acc.iter().enumerate() {
                            finish::<FULL>(op.add((ri * s.ow + ox + j) * c + ch), mask, *a, bv, lo, hi);
                        }
                        ox += PX;
                        continue;
                    }
                    let mut acc = _mm256_setzero_ps();
                    for ky in ky0..ky1 {
                        let iy = (iy0 + ky as isize) as usize;
                        for kx in 0..kw {
                            let ix = ix0 + kx as isize;
                            if ix < 0 || ix >= s.w as isize {
                                continue;
                            }
                            let x = ld::<FULL>(mask, ip.add((iy * s.w + ix as usize) * c + ch));
                            let t = ky * kw + kx;
                            let wt = if fixed { wv[t] } else { _mm256_loadu_ps(gw.add(t * L)) };
                            acc = _mm256_fmadd_ps(x, wt, acc);
                        }
                    }
                    finish::<FULL>(op.add((ri * s.ow + ox) * c + ch), mask, acc, bv, lo, hi);
                    ox += 1;
                }
                // One call per row and group (the call clobbers the weight registers).
                if silu {
                    silu_pixels::<FULL>(op.add(ri * s.ow * c + ch), c, s.ow, mask);
                }
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)] // the DwFn signature
unsafe fn body<const KH: usize, const KW: usize, const SW: usize, const FULL: bool>(
    _: &DwShape,
    _: &[f32],
    _: &PackedDw,
    _: &[f32],
    _: Activation,
    _: bool,
    _: &mut [f32],
    _: Range<usize>,
) {
    unreachable!("AVX2 is never detected off x86-64")
}
