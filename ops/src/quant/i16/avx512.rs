//! AVX-512 (F, BW, DQ, VL) 16x8 kernels, with `vpdpwssd` twins for AVX-512 VNNI.
//!
//! GEMM: `8 x 32` register tile (16 int32 accumulators), B panels of 32 columns of int16
//! weight pairs, A pairs broadcast as one int32; `vpmaddwd` + `vpaddd` (or one `vpdpwssd`)
//! per 16 columns and pair. Partial sums are widened into an int64 tile buffer every
//! `PackedQB16::kb` pairs. Depthwise: 16 channels per zmm, one `vpmaddwd` per tap on the
//! sign-extended input against `[w, 0]` int32 weight lanes. Both share the int64
//! requantisation epilogue and the fused int16 ADD, vectorised exactly (see the parent
//! module docs for the ranges handled and the scalar fallback).

use super::scalar::finish;
use super::{DwCall, GemmCall, Kernel, Q16Variant};
use crate::quant::{AddParams, QuantParams, Requant, Rounding};
use crate::Isa;
use std::arch::x86_64::*;

const NR: usize = 32;
const MR: usize = 8;

/// `qs16_qc8w_gemm_8x32_avx512`: `vpmaddwd` + `vpaddd`, the default AVX-512 GEMM.
///
/// Indicative, in multiply-accumulates per second (Intel Xeon family 6 model 167 with AVX-512 VNNI, 2
/// shared cores, one short noisy run; relative figures only): 21 G at m=3136 k=24 n=144
/// (epilogue-bound), 55 G at m=196 k=576 n=96 with the fused ADD, 41 G at m=49 k=960 n=160,
/// 8.7 G at m=1 k=1280 n=1000 (weight-bandwidth-bound); 1.4-2.2x the AVX2 4x16 kernel and
/// 25-30x the reference on the large-K shapes.
pub(super) const GEMM: Q16Variant = Q16Variant {
    name: "qs16_qc8w_gemm_8x32_avx512",
    isa: Isa::Avx512,
    vnni: false,
    mr: MR,
    nr: NR,
    kernel: Kernel::Gemm(gemm_plain),
};

/// `qs16_qc8w_gemm_8x32_avx512vnni`: the same tile with `vpdpwssd` (one instruction per
/// multiply-accumulate instead of two).
///
/// Kept for comparison: in the same run it was within noise of the plain kernel (0.85-1.06x:
/// 17.8 G at k=24, 46 G at k=576, 44 G at k=960), so it is not the default.
pub(super) const GEMM_VNNI: Q16Variant = Q16Variant {
    name: "qs16_qc8w_gemm_8x32_avx512vnni",
    isa: Isa::Avx512,
    vnni: true,
    mr: MR,
    nr: NR,
    kernel: Kernel::Gemm(gemm_vnni),
};

/// `qs16_qc8w_dwconv_c16_avx512`, the default AVX-512 depthwise kernel.
///
/// Indicative (same machine and caveats as [`GEMM`]): 5.3 G MAC/s at 56x56x144 stride 1,
/// 6.9 G at 7x7x960; about 2x the AVX2 kernel and 20x the reference.
pub(super) const DW: Q16Variant = Q16Variant {
    name: "qs16_qc8w_dwconv_c16_avx512",
    isa: Isa::Avx512,
    vnni: false,
    mr: 1,
    nr: 16,
    kernel: Kernel::Dw(dw_plain),
};

/// `qs16_qc8w_dwconv_c16_avx512vnni`: `vpdpwssd` per tap; within noise of the plain kernel.
pub(super) const DW_VNNI: Q16Variant = Q16Variant {
    name: "qs16_qc8w_dwconv_c16_avx512vnni",
    isa: Isa::Avx512,
    vnni: true,
    mr: 1,
    nr: 16,
    kernel: Kernel::Dw(dw_vnni),
};

/// `qs16_convert_16x_avx512`: quantize / dequantize 16 values per step.
pub(super) const CONVERT: Q16Variant = Q16Variant {
    name: "qs16_convert_16x_avx512",
    isa: Isa::Avx512,
    vnni: false,
    mr: 1,
    nr: 16,
    kernel: Kernel::Convert(quantize, dequantize),
};

// ---------------------------------------------------------------------------------------------
// Shared epilogue

/// Mask of the first `n` (<= 16) lanes.
#[inline(always)]
fn mask16(n: usize) -> u16 {
    ((1u32 << n) - 1) as u16
}

/// Requantisation parameters of 16 channels as int64 lanes (channels `0..8`, `8..16`).
#[derive(Clone, Copy)]
struct Rq16 {
    mr: [__m512i; 2],
    tot: [__m512i; 2],
    lo: __m512i,
    hi: __m512i,
}

/// Parameters of channels `ch0 .. ch0 + 16` (lanes outside `mask` get harmless values).
///
/// # Safety
/// AVX-512 F/BW/DQ/VL; `rq` has 1 or at least `ch0 + popcount(mask)` channels and `mask` is a
/// prefix mask.
#[inline(always)]
unsafe fn rq_params(rq: &Requant, ch0: usize, mask: u16) -> Rq16 {
    let (m, s) = if rq.multiplier.len() == 1 {
        (_mm512_set1_epi32(rq.multiplier[0]), _mm512_set1_epi32(rq.shift[0]))
    } else {
        // SAFETY: lanes under `mask` are channels < rq.multiplier.len() (caller); masked lanes
        // are not read.
        unsafe {
            (
                _mm512_maskz_loadu_epi32(mask, rq.multiplier.as_ptr().add(ch0)),
                _mm512_maskz_loadu_epi32(mask, rq.shift.as_ptr().add(ch0)),
            )
        }
    };
    let lt = _mm512_cmplt_epi32_mask(m, _mm512_set1_epi32(0x7FFF_0000));
    let red = _mm512_mask_blend_epi32(
        lt,
        _mm512_set1_epi32(0x7FFF),
        _mm512_srai_epi32::<16>(_mm512_add_epi32(m, _mm512_set1_epi32(1 << 15))),
    );
    let tot = _mm512_sub_epi32(_mm512_set1_epi32(15), s);
    Rq16 {
        mr: [
            _mm512_cvtepi32_epi64(_mm512_castsi512_si256(red)),
            _mm512_cvtepi32_epi64(_mm512_extracti64x4_epi64::<1>(red)),
        ],
        tot: [
            _mm512_cvtepi32_epi64(_mm512_castsi512_si256(tot)),
            _mm512_cvtepi32_epi64(_mm512_extracti64x4_epi64::<1>(tot)),
        ],
        lo: _mm512_set1_epi64(rq.act_min as i64),
        hi: _mm512_set1_epi64(rq.act_max as i64),
    }
}

/// `clamp((x · M' + 2^(t − 1)) >> t)` on 8 int64 lanes (exact for `|x| < 2^47`, `t ∈ [1, 46]`).
///
/// # Safety
/// The CPU supports AVX-512 F/BW (inlined into AVX-512 kernels).
#[inline(always)]
unsafe fn rq8(x: __m512i, mr: __m512i, tot: __m512i, lo: __m512i, hi: __m512i) -> __m512i {
    let one = _mm512_set1_epi64(1);
    let p = _mm512_mullo_epi64(x, mr);
    let rnd = _mm512_sllv_epi64(one, _mm512_sub_epi64(tot, one));
    let r = _mm512_srav_epi64(_mm512_add_epi64(p, rnd), tot);
    _mm512_min_epi64(_mm512_max_epi64(r, lo), hi)
}

/// Lanes with `|x| >= 2^47` (outside the exact int64 evaluation).
///
/// # Safety
/// The CPU supports AVX-512 F/BW (inlined into AVX-512 kernels).
#[inline(always)]
unsafe fn out_of_range(x: __m512i) -> u8 {
    _mm512_cmpge_epu64_mask(_mm512_add_epi64(x, _mm512_set1_epi64(1 << 47)), _mm512_set1_epi64(1 << 48))
}

/// Requantizes 16 int64 lanes to 16 int32 lanes, or `None` when a lane is out of range.
///
/// # Safety
/// The CPU supports AVX-512 F/BW (inlined into AVX-512 kernels).
#[inline(always)]
unsafe fn requant16(x0: __m512i, x1: __m512i, p: &Rq16) -> Option<__m512i> {
    if out_of_range(x0) | out_of_range(x1) != 0 {
        return None;
    }
    let r0 = _mm512_cvtepi64_epi32(rq8(x0, p.mr[0], p.tot[0], p.lo, p.hi));
    let r1 = _mm512_cvtepi64_epi32(rq8(x1, p.mr[1], p.tot[1], p.lo, p.hi));
    Some(_mm512_inserti64x4::<1>(_mm512_castsi256_si512(r0), r1))
}

/// `MultiplyByQuantizedMultiplier` (int32, uniform `m`, `shift ∈ [-31, 30]`) on 16 lanes,
/// bit-identical to [`crate::quant::requant::mbqm`].
///
/// # Safety
/// The CPU supports AVX-512 F/BW (inlined into AVX-512 kernels).
#[inline(always)]
unsafe fn mbqm16(x: __m512i, m: i32, shift: i32, rounding: Rounding) -> __m512i {
    let mv = _mm512_set1_epi32(m);
    match rounding {
        Rounding::Double => {
            let left = shift.max(0) & 31;
            let right = (-shift).max(0);
            let x = _mm512_sll_epi32(x, _mm_cvtsi32_si128(left));
            // SaturatingRoundingDoublingHighMul = floor((x · m + 2^30) / 2^31) (the nudge and
            // C truncation of the reference amount to this), low 32 bits taken per lane.
            let nudge = _mm512_set1_epi64(1 << 30);
            let pe = _mm512_mul_epi32(x, mv);
            let po = _mm512_mul_epi32(_mm512_srli_epi64::<32>(x), mv);
            let te = _mm512_srli_epi64::<31>(_mm512_add_epi64(pe, nudge));
            let to = _mm512_slli_epi64::<32>(_mm512_srli_epi64::<31>(_mm512_add_epi64(po, nudge)));
            let mut t = _mm512_mask_blend_epi32(0xAAAA, te, to);
            if m == i32::MIN {
                let sat = _mm512_cmpeq_epi32_mask(x, _mm512_set1_epi32(i32::MIN));
                t = _mm512_mask_mov_epi32(t, sat, _mm512_set1_epi32(i32::MAX));
            }
            if right > 0 {
                // RoundingDivideByPOT: (t >> e) + (rem > (mask >> 1) + (t < 0)).
                let mask = ((1i64 << right) - 1) as i32;
                let rem = _mm512_and_si512(t, _mm512_set1_epi32(mask));
                let thr = _mm512_add_epi32(_mm512_set1_epi32(mask >> 1), _mm512_srli_epi32::<31>(t));
                let sh = _mm512_sra_epi32(t, _mm_cvtsi32_si128(right));
                let gt = _mm512_cmpgt_epi32_mask(rem, thr);
                t = _mm512_mask_add_epi32(sh, gt, sh, _mm512_set1_epi32(1));
            }
            t
        }
        Rounding::Single => {
            let total = 31 - shift;
            let rnd = _mm512_set1_epi64(1i64 << (total - 1));
            let cnt = _mm_cvtsi32_si128(total);
            let re = single_lanes(_mm512_mul_epi32(x, mv), rnd, cnt);
            let ro = single_lanes(_mm512_mul_epi32(_mm512_srli_epi64::<32>(x), mv), rnd, cnt);
            _mm512_mask_blend_epi32(0xAAAA, re, _mm512_slli_epi64::<32>(ro))
        }
    }
}

/// `clamp((p + rnd) >> cnt, i32::MIN, i32::MAX)` on int64 lanes.
///
/// # Safety
/// The CPU supports AVX-512 F/BW (inlined into AVX-512 kernels).
#[inline(always)]
unsafe fn single_lanes(p: __m512i, rnd: __m512i, cnt: __m128i) -> __m512i {
    let lo = _mm512_set1_epi64(i32::MIN as i64);
    let hi = _mm512_set1_epi64(i32::MAX as i64);
    _mm512_min_epi64(_mm512_max_epi64(_mm512_sra_epi64(_mm512_add_epi64(p, rnd), cnt), lo), hi)
}

/// TFLite int16 ADD ([`AddParams::apply`], zero points 0, `left_shift` 15) on 16 lanes.
///
/// # Safety
/// The CPU supports AVX-512 F/BW (inlined into AVX-512 kernels).
#[inline(always)]
unsafe fn add16(y: __m512i, r: __m512i, p: &AddParams) -> __m512i {
    let a = mbqm16(_mm512_slli_epi32::<15>(y), p.mul_a.0, p.mul_a.1, p.rounding);
    let b = mbqm16(_mm512_slli_epi32::<15>(r), p.mul_b.0, p.mul_b.1, p.rounding);
    let s = mbqm16(_mm512_add_epi32(a, b), p.mul_out.0, p.mul_out.1, p.rounding);
    _mm512_min_epi32(_mm512_max_epi32(s, _mm512_set1_epi32(p.act_min)), _mm512_set1_epi32(p.act_max))
}

/// Finishes 16 outputs (`nv` valid) from int64 accumulators `x0, x1` (bias added): requantize,
/// optional ADD with `res`, store to `out`. Falls back to the scalar rule when needed.
///
/// # Safety
/// AVX-512 F/BW/DQ/VL; `out` (and `res`) valid for `nv` int16 values; `rqp` is `Some` only
/// when the call's requant is in the fast range; channels `ch0..ch0 + nv` exist.
#[inline(always)]
#[allow(clippy::too_many_arguments)] // one output vector's complete context
unsafe fn store16(
    x0: __m512i,
    x1: __m512i,
    rqp: Option<&Rq16>,
    rq: &Requant,
    ch0: usize,
    nv: usize,
    add: Option<(&AddParams, *const i16)>,
    out: *mut i16,
) {
    let mask = mask16(nv);
    // SAFETY: requant16 only computes on registers; this kernel runs with AVX-512 F/BW enabled.
    if let Some(y) = rqp.and_then(|p| unsafe { requant16(x0, x1, p) }) {
        let y = match add {
            // SAFETY: res is valid for nv values (caller); masked lanes are not read.
            Some((p, res)) => {
                add16(y, _mm512_cvtepi16_epi32(unsafe { _mm256_maskz_loadu_epi16(mask, res) }), p)
            }
            None => y,
        };
        // SAFETY: out is valid for nv values (caller); masked lanes are not written.
        unsafe { _mm256_mask_storeu_epi16(out, mask, _mm512_cvtepi32_epi16(y)) };
        return;
    }
    let mut xs = [0i64; 16];
    // SAFETY: xs holds 16 int64; out / res are valid for nv values (caller).
    unsafe {
        _mm512_storeu_si512(xs.as_mut_ptr() as *mut _, x0);
        _mm512_storeu_si512(xs.as_mut_ptr().add(8) as *mut _, x1);
        for (l, &x) in xs.iter().enumerate().take(nv) {
            let ad = add.map(|(p, res)| (p, *res.add(l)));
            *out.add(l) = finish(x, ch0 + l, rq, ad);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// GEMM

/// # Safety
/// See [`super::GemmFn`]; the CPU supports AVX-512 F/BW/DQ/VL.
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl")]
unsafe fn gemm_plain(call: &GemmCall, c: &mut [i16], ldc: usize) {
    // SAFETY: forwarded preconditions.
    unsafe { gemm_drive::<false>(call, c, ldc) }
}

/// # Safety
/// See [`super::GemmFn`]; the CPU supports AVX-512 F/BW/DQ/VL and VNNI.
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx512vnni")]
unsafe fn gemm_vnni(call: &GemmCall, c: &mut [i16], ldc: usize) {
    // SAFETY: forwarded preconditions.
    unsafe { gemm_drive::<true>(call, c, ldc) }
}

/// `acc + a · b` on int16 pairs into int32 lanes.
///
/// # Safety
/// The CPU supports AVX-512 F/BW, and AVX-512 VNNI when `VNNI` (inlined into such kernels).
#[inline(always)]
unsafe fn dot<const VNNI: bool>(acc: __m512i, a: __m512i, b: __m512i) -> __m512i {
    if VNNI {
        _mm512_dpwssd_epi32(acc, a, b)
    } else {
        _mm512_add_epi32(acc, _mm512_madd_epi16(a, b))
    }
}

/// Panel-outer, row-tile-inner driver (the 32-column panel stays in L1/L2 while the rows of A
/// stream past it).
///
/// # Safety
/// See [`super::GemmFn`]; the enclosing function enables the needed features.
#[inline(always)]
unsafe fn gemm_drive<const VNNI: bool>(call: &GemmCall, c: &mut [i16], ldc: usize) {
    let b = call.b;
    let (k, n) = (b.k, b.n);
    let pairs = k.div_ceil(2);
    let mut acc64 = [[0i64; NR]; MR];
    let cp = c.as_mut_ptr();
    for p in 0..n.div_ceil(NR) {
        let j0 = p * NR;
        let ncols = (n - j0).min(NR);
        // SAFETY: panel p starts at p * pairs * NR * 2 < w16.len() (checked by qgemm16).
        let bp = unsafe { b.w16.as_ptr().add(p * pairs * NR * 2) };
        let mut i0 = 0;
        while i0 < call.m {
            let rows = (call.m - i0).min(MR);
            // SAFETY: rows i0 .. i0 + rows of A exist with k values each (qgemm16 checks).
            unsafe {
                let a = call.a.as_ptr().add(i0 * call.lda);
                let (lda, kb) = (call.lda, b.kb);
                match rows {
                    8 => tile::<8, VNNI>(a, lda, k, bp, kb, &mut acc64),
                    7 => tile::<7, VNNI>(a, lda, k, bp, kb, &mut acc64),
                    6 => tile::<6, VNNI>(a, lda, k, bp, kb, &mut acc64),
                    5 => tile::<5, VNNI>(a, lda, k, bp, kb, &mut acc64),
                    4 => tile::<4, VNNI>(a, lda, k, bp, kb, &mut acc64),
                    3 => tile::<3, VNNI>(a, lda, k, bp, kb, &mut acc64),
                    2 => tile::<2, VNNI>(a, lda, k, bp, kb, &mut acc64),
                    _ => tile::<1, VNNI>(a, lda, k, bp, kb, &mut acc64),
                }
                gemm_epilogue(call, &acc64, rows, i0, j0, ncols, cp, ldc);
            }
            i0 += rows;
        }
    }
}

/// `acc64[r][col] = Σ_k A[r][k] · B[k][col]` for `r < R`, the 32 columns of one panel.
///
/// # Safety
/// `a` covers `R` rows of `k` values `lda` apart; `bp` covers `ceil(k / 2)` panel rows of
/// 64 int16; AVX-512 F/BW (and VNNI when `VNNI`) are enabled by the caller.
#[inline(always)]
unsafe fn tile<const R: usize, const VNNI: bool>(
    a: *const i16,
    lda: usize,
    k: usize,
    bp: *const i16,
    kb: usize,
    acc64: &mut [[i64; NR]; MR],
) {
    let full = k / 2;
    let pairs = k.div_ceil(2);
    if pairs == 0 {
        for row in acc64.iter_mut().take(R) {
            *row = [0; NR];
        }
        return;
    }
    let mut q0 = 0;
    while q0 < pairs {
        let q1 = (q0 + kb).min(pairs);
        let mut acc = [[_mm512_setzero_si512(); 2]; R];
        // SAFETY (whole block): pair q < full reads A[r][2q..2q + 2] (inside the row) and panel
        // row q; the odd tail reads A[r][k - 1] and panel row `full` (< pairs).
        unsafe {
            for q in q0..q1.min(full) {
                let w0 = _mm512_loadu_si512(bp.add(q * 2 * NR) as *const _);
                let w1 = _mm512_loadu_si512(bp.add(q * 2 * NR + NR) as *const _);
                for (r, acc) in acc.iter_mut().enumerate() {
                    let av = _mm512_set1_epi32((a.add(r * lda + 2 * q) as *const i32).read_unaligned());
                    acc[0] = dot::<VNNI>(acc[0], av, w0);
                    acc[1] = dot::<VNNI>(acc[1], av, w1);
                }
            }
            if q1 > full {
                // Odd k: the pair (a, a) meets the weights (w, 0).
                let w0 = _mm512_loadu_si512(bp.add(full * 2 * NR) as *const _);
                let w1 = _mm512_loadu_si512(bp.add(full * 2 * NR + NR) as *const _);
                for (r, acc) in acc.iter_mut().enumerate() {
                    let av = _mm512_set1_epi16(*a.add(r * lda + 2 * full));
                    acc[0] = dot::<VNNI>(acc[0], av, w0);
                    acc[1] = dot::<VNNI>(acc[1], av, w1);
                }
            }
            for (r, acc) in acc.iter().enumerate() {
                for (v, &x) in acc.iter().enumerate() {
                    let lo = _mm512_cvtepi32_epi64(_mm512_castsi512_si256(x));
                    let hi = _mm512_cvtepi32_epi64(_mm512_extracti64x4_epi64::<1>(x));
                    let dst = acc64[r].as_mut_ptr().add(v * 16);
                    if q0 == 0 {
                        _mm512_storeu_si512(dst as *mut _, lo);
                        _mm512_storeu_si512(dst.add(8) as *mut _, hi);
                    } else {
                        let l0 = _mm512_loadu_si512(dst as *const _);
                        let h0 = _mm512_loadu_si512(dst.add(8) as *const _);
                        _mm512_storeu_si512(dst as *mut _, _mm512_add_epi64(l0, lo));
                        _mm512_storeu_si512(dst.add(8) as *mut _, _mm512_add_epi64(h0, hi));
                    }
                }
            }
        }
        q0 = q1;
    }
}

/// Bias, requantisation, ADD and stores of one `rows x ncols` tile.
///
/// # Safety
/// C (and the residual) cover rows `i0 .. i0 + rows`, columns `j0 .. j0 + ncols`; AVX-512
/// F/BW/DQ/VL enabled.
#[inline(always)]
#[allow(clippy::too_many_arguments)] // the tile's position plus the call
unsafe fn gemm_epilogue(
    call: &GemmCall,
    acc64: &[[i64; NR]; MR],
    rows: usize,
    i0: usize,
    j0: usize,
    ncols: usize,
    c: *mut i16,
    ldc: usize,
) {
    for v in 0..NR / 16 {
        let c0 = v * 16;
        if c0 >= ncols {
            break;
        }
        let nv = (ncols - c0).min(16);
        let col = j0 + c0;
        let mask = mask16(nv);
        // SAFETY (whole block): columns col .. col + nv exist in bias, requant, C and the
        // residual (caller); masked lanes are not touched.
        unsafe {
            let rqp = if call.fast_rq { Some(rq_params(call.rq, col, mask)) } else { None };
            let b0 = _mm512_maskz_loadu_epi64(mask as u8, call.bias.as_ptr().add(col));
            let b1 = _mm512_maskz_loadu_epi64((mask >> 8) as u8, call.bias.as_ptr().add(col + 8));
            for (r, acc) in acc64.iter().enumerate().take(rows) {
                let i = i0 + r;
                let x0 = _mm512_add_epi64(_mm512_loadu_si512(acc.as_ptr().add(c0) as *const _), b0);
                let x1 = _mm512_add_epi64(_mm512_loadu_si512(acc.as_ptr().add(c0 + 8) as *const _), b1);
                let add = call.add.map(|ad| (ad.params, ad.residual.as_ptr().add(i * ad.ld + col)));
                store16(x0, x1, rqp.as_ref(), call.rq, col, nv, add, c.add(i * ldc + col));
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Depthwise

/// # Safety
/// See [`super::DwFn`]; the CPU supports AVX-512 F/BW/DQ/VL.
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl")]
unsafe fn dw_plain(call: &DwCall, out: &mut [i16]) {
    // SAFETY: forwarded preconditions.
    unsafe { dw_drive::<false>(call, out) }
}

/// # Safety
/// See [`super::DwFn`]; the CPU supports AVX-512 F/BW/DQ/VL and VNNI.
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx512vnni")]
unsafe fn dw_vnni(call: &DwCall, out: &mut [i16]) {
    // SAFETY: forwarded preconditions.
    unsafe { dw_drive::<true>(call, out) }
}

/// Row-outer, channel-group, pixel-inner loop; taps outside the image are skipped.
///
/// # Safety
/// See [`super::DwFn`] (taps <= DW_MAX_TAPS); the enclosing function enables the features.
#[inline(always)]
unsafe fn dw_drive<const VNNI: bool>(call: &DwCall, out: &mut [i16]) {
    let s = call.s;
    let c = s.c;
    let taps = s.kh * s.kw;
    let inp = call.input.as_ptr();
    let op = out.as_mut_ptr();
    for (ri, oy) in call.rows.clone().enumerate() {
        let ky0 = s.pad.top.saturating_sub(oy * s.sh);
        let ky1 = (s.h + s.pad.top).saturating_sub(oy * s.sh).min(s.kh);
        for g in 0..c.div_ceil(16) {
            let ch0 = g * 16;
            let nv = (c - ch0).min(16);
            let mask = mask16(nv);
            // SAFETY (whole block): channels ch0 .. ch0 + nv exist in bias, requant, the
            // weights (group g holds taps * 16 values), the input pixels addressed (in-bounds
            // taps only) and the output rows requested; masked lanes are not touched.
            unsafe {
                let rqp = if call.fast_rq { Some(rq_params(call.rq, ch0, mask)) } else { None };
                let b0 = _mm512_maskz_loadu_epi64(mask as u8, call.bias.as_ptr().add(ch0));
                let b1 = _mm512_maskz_loadu_epi64((mask >> 8) as u8, call.bias.as_ptr().add(ch0 + 8));
                let wg = call.w.w32.as_ptr().add(g * taps * 16);
                for ox in 0..s.ow {
                    let kx0 = s.pad.left.saturating_sub(ox * s.sw);
                    let kx1 = (s.w + s.pad.left).saturating_sub(ox * s.sw).min(s.kw);
                    let mut acc = _mm512_setzero_si512();
                    for ky in ky0..ky1 {
                        let iy = oy * s.sh + ky - s.pad.top;
                        for kx in kx0..kx1 {
                            let ix = ox * s.sw + kx - s.pad.left;
                            let xp = inp.add((iy * s.w + ix) * c + ch0);
                            let x = if nv == 16 {
                                _mm512_cvtepi16_epi32(_mm256_loadu_si256(xp as *const _))
                            } else {
                                _mm512_cvtepi16_epi32(_mm256_maskz_loadu_epi16(mask, xp))
                            };
                            let wv = _mm512_loadu_si512(wg.add((ky * s.kw + kx) * 16) as *const _);
                            acc = dot::<VNNI>(acc, x, wv);
                        }
                    }
                    let x0 = _mm512_add_epi64(_mm512_cvtepi32_epi64(_mm512_castsi512_si256(acc)), b0);
                    let x1 = _mm512_add_epi64(_mm512_cvtepi32_epi64(_mm512_extracti64x4_epi64::<1>(acc)), b1);
                    let o = op.add((ri * s.ow + ox) * c + ch0);
                    store16(x0, x1, rqp.as_ref(), call.rq, ch0, nv, None, o);
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Quantize / dequantize

/// Broadcast parameters of [`quantize`].
struct QuantV {
    scale: __m512d,
    zp: __m512d,
    zp_nan: __m512d,
}

/// [`QuantParams::quantize`] to int16 of 8 floats: `x / scale` in f64, half-away rounding,
/// `+ zp`, clamp, NaN to the (clamped) zero point.
///
/// # Safety
/// The CPU supports AVX-512 F/BW (inlined into AVX-512 kernels).
#[inline(always)]
unsafe fn quantize8(v: __m256, p: &QuantV) -> __m256i {
    let d = _mm512_div_pd(_mm512_cvtps_pd(v), p.scale);
    // The largest double below 0.5: trunc(d + copysign(this, d)) is round-half-away for every
    // double (adding 0.5 itself would round 0.49999999999999994 up).
    let h = _mm512_or_pd(_mm512_and_pd(d, _mm512_set1_pd(-0.0)), _mm512_set1_pd(0.499_999_999_999_999_94));
    let r = _mm512_roundscale_pd::<{ _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC }>(_mm512_add_pd(d, h));
    let nan = _mm512_cmp_pd_mask::<_CMP_UNORD_Q>(d, d);
    let r = _mm512_mask_blend_pd(nan, _mm512_add_pd(r, p.zp), p.zp_nan);
    _mm512_cvttpd_epi32(_mm512_min_pd(_mm512_max_pd(r, _mm512_set1_pd(-32768.0)), _mm512_set1_pd(32767.0)))
}

/// # Safety
/// `x.len() == out.len()`; the CPU supports AVX-512 F/BW/DQ/VL.
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl")]
unsafe fn quantize(x: &[f32], q: QuantParams, out: &mut [i16]) {
    let n = x.len();
    let p = QuantV {
        scale: _mm512_set1_pd(q.scale as f64),
        zp: _mm512_set1_pd(q.zero_point as f64),
        zp_nan: _mm512_set1_pd(q.zero_point.clamp(-32768, 32767) as f64),
    };
    let mut i = 0;
    while i < n {
        let nv = (n - i).min(16);
        let mask = mask16(nv);
        // SAFETY: elements i .. i + nv exist in x and out; masked lanes are not touched.
        unsafe {
            let v = _mm512_maskz_loadu_ps(mask, x.as_ptr().add(i));
            let a = quantize8(_mm512_castps512_ps256(v), &p);
            let b = quantize8(_mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(v))), &p);
            let y = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(a), b);
            _mm256_mask_storeu_epi16(out.as_mut_ptr().add(i), mask, _mm512_cvtepi32_epi16(y));
        }
        i += nv;
    }
}

/// # Safety
/// `x.len() == out.len()`; the CPU supports AVX-512 F/BW/DQ/VL.
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl")]
unsafe fn dequantize(x: &[i16], q: QuantParams, out: &mut [f32]) {
    let n = x.len();
    let scale = _mm512_set1_ps(q.scale);
    let zp = _mm512_set1_epi32(q.zero_point);
    let mut i = 0;
    while i < n {
        let nv = (n - i).min(16);
        let mask = mask16(nv);
        // SAFETY: elements i .. i + nv exist in x and out; masked lanes are not touched.
        unsafe {
            let v = _mm512_cvtepi16_epi32(_mm256_maskz_loadu_epi16(mask, x.as_ptr().add(i)));
            let f = _mm512_mul_ps(scale, _mm512_cvtepi32_ps(_mm512_sub_epi32(v, zp)));
            _mm512_mask_storeu_ps(out.as_mut_ptr().add(i), mask, f);
        }
        i += nv;
    }
}
