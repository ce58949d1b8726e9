//! AVX-512F direct convolution (`groups == 1`): 32 output channels (two zmm) per weight block,
//! 4 interior output pixels per step, input values broadcast.
//!
//! Why it wins on the 3-channel stem: per `(ky, kx, ci)` tap the 4-pixel step issues 2 weight
//! loads and 4 broadcasts for 8 FMAs (an im2col + GEMM would first copy 27 values per pixel).
//! Indicative figures in the docs of `VARIANT`.
// Off x86-64 only the stubs of this file are reachable; its x86 helpers stay compiled.
#![cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]

#[cfg(target_arch = "x86_64")]
use super::interior_x;
use super::{ConvShape, ConvVariant, Kind, PackedConv};
use crate::{Activation, Isa};
use std::ops::Range;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// f32 lanes per register.
const L: usize = 16;
/// Registers per output-channel block.
const NV: usize = 2;
/// Output channels per weight block.
const BW: usize = L * NV;
/// Interior output pixels per step.
const PX: usize = 4;

/// `f32_conv_4px32c_avx512`.
///
/// Indicative (Intel(R) Xeon(R) Processor, model 167, best of 10 runs on a shared 2-core VM):
/// MobileNetV2 stem 224x224x3 -> 112x112x32 in 188 us, 115 GFLOP/s; 1.5x the AVX2 kernel,
/// 9x `wide`, ~95x the scalar reference.
pub(super) const VARIANT: ConvVariant =
    ConvVariant { name: "f32_conv_4px32c_avx512", isa: Isa::Avx512, block: BW, kind: Kind::Direct, run };

/// Masked load of up to 16 values.
///
/// # Safety
/// `p` is valid for the lanes set in `mask`; the CPU supports AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn ld(mask: u16, p: *const f32) -> __m512 {
    // SAFETY: forwarded to the caller; masked-off lanes are not accessed.
    unsafe { _mm512_maskz_loadu_ps(mask, p) }
}

/// `min(hi, max(lo, acc + bias))` stored to the lanes of `mask` at `p`.
///
/// # Safety
/// `p` is valid for writing the lanes set in `mask`; the CPU supports AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn finish(p: *mut f32, mask: u16, acc: __m512, bias: __m512, lo: __m512, hi: __m512) {
    // max(lo, y) / min(hi, y) return y when y is NaN, as Activation::apply does.
    let y = _mm512_min_ps(hi, _mm512_max_ps(lo, _mm512_add_ps(acc, bias)));
    // SAFETY: forwarded to the caller; masked-off lanes are not accessed.
    unsafe { _mm512_mask_storeu_ps(p, mask, y) }
}

/// # Safety
/// See [`super::ConvFn`] (`groups == 1`); the CPU supports AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn run(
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
    let (lo, hi) = (_mm512_set1_ps(lo), _mm512_set1_ps(hi));
    let (ip, wp, bp, op) = (input.as_ptr(), w.data.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
    let px_step = s.sw * cin;
    for (ri, oy) in rows.enumerate() {
        let iy0 = (oy * s.sh) as isize - s.pad.top as isize;
        let ky0 = (-iy0).clamp(0, s.kh as isize) as usize;
        let ky1 = (s.h as isize - iy0).clamp(ky0 as isize, s.kh as isize) as usize;
        for co in (0..cout).step_by(BW) {
            let mut mask = [0u16; NV];
            for (v, m) in mask.iter_mut().enumerate() {
                *m = ((1u32 << (cout - co).saturating_sub(v * L).min(L)) - 1) as u16;
            }
            // SAFETY (whole block): weights hold ceil(cout / 32) blocks of kh * kw * cin * 32
            // values (checked by the caller); bias has cout values and the masks limit lanes to
            // co..cout; input rows are read for ky in ky0..ky1 (inside the image), input columns
            // for interior pixels (all taps inside, by interior_x) or after a per-tap check;
            // outputs are pixels of the requested rows, lanes limited by the masks.
            unsafe {
                let wb = wp.add(co / BW * per_blk);
                let mut bv = [_mm512_setzero_ps(); NV];
                for (v, b) in bv.iter_mut().enumerate() {
                    *b = ld(mask[v], bp.add(co + v * L));
                }
                let mut ox = 0;
                while ox < s.ow {
                    let ix0 = (ox * s.sw) as isize - s.pad.left as isize;
                    if ox >= ox_lo && ox + PX <= ox_hi {
                        let mut acc = [[_mm512_setzero_ps(); NV]; PX];
                        for ky in ky0..ky1 {
                            let xr = ip.add((((iy0 + ky as isize) as usize) * s.w + ix0 as usize) * cin);
                            let wr = wb.add(ky * run_len * BW);
                            for q in 0..run_len {
                                let w0 = _mm512_loadu_ps(wr.add(q * BW));
                                let w1 = _mm512_loadu_ps(wr.add(q * BW + L));
                                for (j, a) in acc.iter_mut().enumerate() {
                                    let x = _mm512_set1_ps(*xr.add(j * px_step + q));
                                    a[0] = _mm512_fmadd_ps(x, w0, a[0]);
                                    a[1] = _mm512_fmadd_ps(x, w1, a[1]);
                                }
                            }
                        }
                        for (j, a) in acc.iter().enumerate() {
                            let o = op.add((ri * s.ow + ox + j) * cout + co);
                            for v in 0..NV {
                                finish(o.add(v * L), mask[v], a[v], bv[v], lo, hi);
                            }
                        }
                        ox += PX;
                        continue;
                    }
                    let mut acc = [_mm512_setzero_ps(); NV];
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
                                let x = _mm512_set1_ps(*xr.add(ci));
                                for (v, a) in acc.iter_mut().enumerate() {
                                    *a = _mm512_fmadd_ps(x, _mm512_loadu_ps(wr.add(ci * BW + v * L)), *a);
                                }
                            }
                        }
                    }
                    let o = op.add((ri * s.ow + ox) * cout + co);
                    for v in 0..NV {
                        finish(o.add(v * L), mask[v], acc[v], bv[v], lo, hi);
                    }
                    ox += 1;
                }
            }
        }
    }
}

/// # Safety
/// Never called: the variant that reaches it needs a CPU feature that is never detected off
/// x86-64 (the stub only keeps the variant table the same on every target).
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
    unreachable!("AVX-512 is never detected off x86-64")
}
