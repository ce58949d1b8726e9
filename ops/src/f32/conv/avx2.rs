//! AVX2 + FMA direct convolution (`groups == 1`): 16 output channels (two ymm) per weight block,
//! 4 interior output pixels per step, input values broadcast; a last block of at most 8
//! channels takes one ymm and 8 pixels per step, so it keeps 8 FMA chains without computing a
//! dead vector; interior columns left over take steps of 4, 2 or 1 pixels.
//!
//! Why it wins on the 3-channel stem: per `(ky, kx, ci)` tap the 4-pixel step issues 2 weight
//! loads and 4 broadcasts for 8 FMAs (8 accumulators + 2 weights + 1 broadcast of 16 ymm) (an im2col + GEMM would first copy 27 values per pixel).
//! Indicative figures in the docs of `VARIANT`.

#[cfg(target_arch = "x86_64")]
use super::interior_x;
use super::{ConvShape, ConvVariant, Kind, PackedConv};
use crate::{Activation, Isa};
use std::ops::Range;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// f32 lanes per register.
const L: usize = 8;
/// Output channels per weight block (two registers).
const BW: usize = 2 * L;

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
    let (full, tail) = (s.cout / BW, s.cout % BW);
    // SAFETY: forwarded preconditions; each call's FULL and NVB match its blocks: blocks below
    // `full` hold 16 channels, the tail block `tail` (8 exactly: one full vector).
    unsafe {
        if full > 0 {
            body::<true, 2, 4>(s, input, w, bias, act, out, rows.clone(), 0..full);
        }
        let last = full..full + 1;
        match tail {
            0 => {}
            8 => body::<true, 1, 8>(s, input, w, bias, act, out, rows, last),
            1..=7 => body::<false, 1, 8>(s, input, w, bias, act, out, rows, last),
            _ => body::<false, 2, 4>(s, input, w, bias, act, out, rows, last),
        }
    }
}

/// [`run`] for the 16-channel weight blocks `blocks`, of which the first `NVB` vectors hold
/// output channels, `PXB` interior pixels per step; `FULL`: those vectors hold 8 channels each
/// (plain loads and stores), else lanes past `cout` are masked.
///
/// # Safety
/// As [`run`]; `blocks` lie below `cout.div_ceil(16)`, and every vector past the first `NVB` of
/// each block is past `cout`; with `FULL`, each of the first `NVB` vectors is wholly below
/// `cout`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)] // run's arguments plus the blocks
unsafe fn body<const FULL: bool, const NVB: usize, const PXB: usize>(
    s: &ConvShape,
    input: &[f32],
    w: &PackedConv,
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
    rows: Range<usize>,
    blocks: Range<usize>,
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
        for blk in blocks.clone() {
            let co = blk * BW;
            let mut mask = [_mm256_setzero_si256(); NVB];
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
                let wb = wp.add(blk * per_blk);
                let mut bv = [_mm256_setzero_ps(); NVB];
                for (v, b) in bv.iter_mut().enumerate() {
                    *b = ld::<FULL>(mask[v], bp.add(co + v * L));
                }
                let mut ox = 0;
                while ox < s.ow {
                    let ix0 = (ox * s.sw) as isize - s.pad.left as isize;
                    if ox >= ox_lo && ox < ox_hi {
                        // The widest step that fits: PXB, then halves (the one-pixel edge path
                        // below is a single FMA chain per vector, latency-bound).
                        let left = ox_hi - ox;
                        let p = if left >= PXB {
                            PXB
                        } else if left >= 4 {
                            4
                        } else if left >= 2 {
                            2
                        } else {
                            1
                        };
                        let o = op.add((ri * s.ow + ox) * cout + co);
                        let xr = ip.add(ix0 as usize * cin);
                        let a = Px {
                            s,
                            xr,
                            wb,
                            o,
                            iy0,
                            ky: ky0..ky1,
                            run_len,
                            px_step,
                            mask: &mask,
                            bv: &bv,
                            lo,
                            hi,
                        };
                        match p {
                            1 => px_block::<FULL, NVB, 1>(&a),
                            2 => px_block::<FULL, NVB, 2>(&a),
                            4 => px_block::<FULL, NVB, 4>(&a),
                            _ => px_block::<FULL, NVB, PXB>(&a),
                        }
                        ox += p;
                        continue;
                    }
                    let mut acc = [_mm256_setzero_ps(); NVB];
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
                    for v in 0..NVB {
                        finish::<FULL>(o.add(v * L), mask[v], acc[v], bv[v], lo, hi);
                    }
                    ox += 1;
                }
            }
        }
    }
}

/// One interior step's operands (all pointers already offset to the step's first pixel).
#[cfg(target_arch = "x86_64")]
struct Px<'a, const NVB: usize> {
    s: &'a ConvShape,
    /// Input at column `ix0` of row 0 (rows are added per kernel row).
    xr: *const f32,
    /// The weight block.
    wb: *const f32,
    /// Output of the step's first pixel, channel `co`.
    o: *mut f32,
    iy0: isize,
    ky: Range<usize>,
    run_len: usize,
    px_step: usize,
    mask: &'a [__m256i; NVB],
    bv: &'a [__m256; NVB],
    lo: __m256,
    hi: __m256,
}

/// `P` interior output pixels of one weight block: every tap inside the image.
///
/// # Safety
/// As [`body`], for `P` pixels starting at an interior column with `P` interior columns left;
/// the CPU supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn px_block<const FULL: bool, const NVB: usize, const P: usize>(a: &Px<'_, NVB>) {
    let (s, cin) = (a.s, a.s.cin);
    let mut acc = [[_mm256_setzero_ps(); NVB]; P];
    // SAFETY: forwarded to the caller: rows ky are inside the image, the P pixels' taps are
    // interior columns, the weight block holds kh * run_len * 16 values, outputs are P pixels.
    unsafe {
        for ky in a.ky.clone() {
            let xr = a.xr.add(((a.iy0 + ky as isize) as usize) * s.w * cin);
            let wr = a.wb.add(ky * a.run_len * BW);
            for q in 0..a.run_len {
                let mut wv = [_mm256_setzero_ps(); NVB];
                for (v, x) in wv.iter_mut().enumerate() {
                    *x = _mm256_loadu_ps(wr.add(q * BW + v * L));
                }
                for (j, acc_j) in acc.iter_mut().enumerate() {
                    let x = _mm256_set1_ps(*xr.add(j * a.px_step + q));
                    for (v, av) in acc_j.iter_mut().enumerate() {
                        *av = _mm256_fmadd_ps(x, wv[v], *av);
                    }
                }
            }
        }
        for (j, acc_j) in acc.iter().enumerate() {
            let o = a.o.add(j * s.cout);
            for (v, &y) in acc_j.iter().enumerate() {
                finish::<FULL>(o.add(v * L), a.mask[v], y, a.bv[v], a.lo, a.hi);
            }
        }
    }
}

/// # Safety
/// Never callable: AVX2 is never detected off x86-64.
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
