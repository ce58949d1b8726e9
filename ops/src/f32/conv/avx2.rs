//! AVX2 + FMA direct convolution (`groups == 1`): 16 output channels (two ymm) per weight block,
//! 4 interior output pixels per step, input values broadcast.
//!
//! Why it wins on the 3-channel stem: per `(ky, kx, ci)` tap the 4-pixel step issues 2 weight
//! loads and 4 broadcasts for 8 FMAs (8 accumulators + 2 weights + 1 broadcast of 16 ymm) (an im2col + GEMM would first copy 27 values per pixel).
//! Indicative figures in the docs of `VARIANT`.

use super::{interior_x, ConvShape, ConvVariant, Kind, PackedConv};
use crate::{Activation, Isa};
use std::ops::Range;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// f32 lanes per register.
const L: usize = 8;
/// Registers per output-channel block.
const NV: usize = 2;
/// Output channels per weight block.
const BW: usize = L * NV;
/// Interior output pixels per step.
const PX: usize = 4;

/// `f32_conv_4px16c_avx2`.
///
/// Indicative (Intel(R) Xeon(R) Processor, model 167, best of 10 runs on a shared 2-core VM):
/// MobileNetV2 stem in 282 us, 77 GFLOP/s.
pub(super) const VARIANT: ConvVariant =
    ConvVariant { name: "f32_conv_4px16c_avx2", isa: Isa::Avx2, block: BW, kind: Kind::Direct, run };

/// Load of eight values (`FULL`) or the lanes of `mask`.
///
/// # Safety
/// `p` is valid for eight values when `FULL`, else the lanes set in `mask`; the CPU supports
/// AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn ld<const FULL: bool>(mask: __m256i, p: *const f32) -> __m256 {
    // SAFETY: forwarded to the caller; masked-off lanes are not accessed.
    unsafe { crate::f32::ymm::load::<FULL>(p, mask) }
}

/// `min(hi, max(lo, acc + bias))` stored to eight lanes (`FULL`) or the lanes of `mask` at `p`.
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

/// # Safety
/// See [`super::ConvFn`] (`groups == 1`); the CPU supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn run(
    s: &ConvShape,
    input: &[f32],
    w: &PackedConv,
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
    rows: Range<usize>,
) {
    // SAFETY: forwarded preconditions; FULL is true iff every output block is 16 channels.
    unsafe {
        if s.cout.is_multiple_of(BW) {
            body::<true>(s, input, w, bias, act, out, rows)
        } else {
            body::<false>(s, input, w, bias, act, out, rows)
        }
    }
}

/// [`run`] for `FULL`: `cout` a multiple of 16, every output block accessed without masks.
///
/// # Safety
/// As [`run`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn body<const FULL: bool>(
    s: &ConvShape,
    input: &[f32],
    w: &PackedConv,
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
    rows: Range<usize>,
) {
    let (cin, cout, kw) = (s.cin, s.cout, s.kw);
    // Taps of one kernel row, contiguous in input and weights: (kx, ci).
    let run_len = kw * cin;
    let per_blk = s.kh * run_len * BW;
    let (ox_lo, ox_hi) = interior_x(s);
    let (lo, hi) = act.bounds();
    let (lo, hi) = (_mm256_set1_ps(lo), _mm256_set1_ps(hi));
    let (ip, wp, bp, op) = (input.as_ptr(), w.data.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
    let px_step = s.sw * cin;
    for (ri, oy) in rows.enumerate() {
        let iy0 = (oy * s.sh) as isize - s.pad.top as isize;
        let ky0 = (-iy0).clamp(0, s.kh as isize) as usize;
        let ky1 = (s.h as isize - iy0).clamp(ky0 as isize, s.kh as isize) as usize;
        for co in (0..cout).step_by(BW) {
            let mut mask = [_mm256_setzero_si256(); NV];
            for (v, m) in mask.iter_mut().enumerate() {
                let n = (cout - co).saturating_sub(v * L).min(L) as i32;
                *m = _mm256_cmpgt_epi32(_mm256_set1_epi32(n), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
            }
            // SAFETY (whole block): weights hold ceil(cout / 16) blocks of kh * kw * cin * 16
            // values (checked by the caller); bias has cout values and the masks limit lanes to
            // co..cout; input rows are read for ky in ky0..ky1 (inside the image), input columns
            // for interior pixels (all taps inside, by interior_x) or after a per-tap check;
            // outputs are pixels of the requested rows, lanes limited by the masks.
            unsafe {
                let wb = wp.add(co / BW * per_blk);
                let mut bv = [_mm256_setzero_ps(); NV];
                for (v, b) in bv.iter_mut().enumerate() {
                    *b = ld::<FULL>(mask[v], bp.add(co + v * L));
                }
                let mut ox = 0;
                while ox < s.ow {
                    let ix0 = (ox * s.sw) as isize - s.pad.left as isize;
                    if ox >= ox_lo && ox + PX <= ox_hi {
                        let mut acc = [[_mm256_setzero_ps(); NV]; PX];
                        for ky in ky0..ky1 {
                            let xr = ip.add((((iy0 + ky as isize) as usize) * s.w + ix0 as usize) * cin);
                            let wr = wb.add(ky * run_len * BW);
                            for q in 0..run_len {
                                let w0 = _mm256_loadu_ps(wr.add(q * BW));
                                let w1 = _mm256_loadu_ps(wr.add(q * BW + L));
                                for (j, a) in acc.iter_mut().enumerate() {
                                    let x = _mm256_set1_ps(*xr.add(j * px_step + q));
                                    a[0] = _mm256_fmadd_ps(x, w0, a[0]);
                                    a[1] = _mm256_fmadd_ps(x, w1, a[1]);
                                }
                            }
                        }
                        for (j, a) in acc.iter().enumerate() {
                            let o = op.add((ri * s.ow + ox + j) * cout + co);
                            for v in 0..NV {
                                finish::<FULL>(o.add(v * L), mask[v], a[v], bv[v], lo, hi);
                            }
                        }
                        ox += PX;
                        continue;
                    }
                    let mut acc = [_mm256_setzero_ps(); NV];
                    for ky in ky0..ky1 {
                        let iy = (iy0 + ky as isize) as usize;
                        for kx in 0..kw {
                            let ix = ix0 + kx as isize;
                            if ix < 0 || ix >= s.w as isize {
                                continue;
                            }
                            let xr = ip.add((iy * s.w + ix as usize) * cin);
                            let wr = wb.add((ky * run_len + kx * cin) * BW);
                            for ci in 0..cin {
                                let x = _mm256_set1_ps(*xr.add(ci));
                                for (v, a) in acc.iter_mut().enumerate() {
                                    *a = _mm256_fmadd_ps(x, _mm256_loadu_ps(wr.add(ci * BW + v * L)), *a);
                                }
                            }
                        }
                    }
                    let o = op.add((ri * s.ow + ox) * cout + co);
                    for v in 0..NV {
                        finish::<FULL>(o.add(v * L), mask[v], acc[v], bv[v], lo, hi);
                    }
                    ox += 1;
                }
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn run(
    _: &ConvShape,
    _: &[f32],
    _: &PackedConv,
    _: &[f32],
    _: Activation,
    _: &mut [f32],
    _: Range<usize>,
) {
    unreachable!("AVX2 is never detected off x86-64")
}
