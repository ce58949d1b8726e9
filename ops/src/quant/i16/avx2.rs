//! AVX2 16x8 kernels: the AVX-512 design on 256-bit registers.
//!
//! GEMM: `4 x 16` tile (8 int32 accumulators), 16-column panels, `vpmaddwd` + `vpaddd`.
//! Depthwise: 8 channels per ymm. AVX2 has no 64-bit multiply, arithmetic shift, min/max or
//! 16-bit masked access, so the int64 epilogue builds them from `vpmuludq`/`vpmuldq`,
//! sign-flipped logical shifts and compare/blend, and partial vectors go through small stack
//! buffers.

use super::scalar::finish;
use super::{DwCall, GemmCall, Kernel, Q16Variant};
use crate::quant::{AddParams, QuantParams, Requant, Rounding};
use crate::Isa;
use std::arch::x86_64::*;

const NR: usize = 16;
const MR: usize = 4;

/// `qs16_qc8w_gemm_4x16_avx2`.
pub(super) const GEMM: Q16Variant = Q16Variant {
    name: "qs16_qc8w_gemm_4x16_avx2",
    isa: Isa::Avx2,
    vnni: false,
    mr: MR,
    nr: NR,
    kernel: Kernel::Gemm(gemm),
};

/// `qs16_qc8w_dwconv_c8_avx2`.
pub(super) const DW: Q16Variant = Q16Variant {
    name: "qs16_qc8w_dwconv_c8_avx2",
    isa: Isa::Avx2,
    vnni: false,
    mr: 1,
    nr: 8,
    kernel: Kernel::Dw(dw),
};

/// `qs16_convert_8x_avx2`.
pub(super) const CONVERT: Q16Variant = Q16Variant {
    name: "qs16_convert_8x_avx2",
    isa: Isa::Avx2,
    vnni: false,
    mr: 1,
    nr: 8,
    kernel: Kernel::Convert(quantize, dequantize),
};

// ---------------------------------------------------------------------------------------------
// 64-bit helpers AVX2 lacks

/// Arithmetic right shift of int64 lanes by per-lane counts in `[0, 63]`.
///
/// # Safety
/// The CPU supports AVX2 (inlined into AVX2 kernels).
#[inline(always)]
unsafe fn srav64(v: __m256i, cnt: __m256i) -> __m256i {
    let sign = _mm256_cmpgt_epi64(_mm256_setzero_si256(), v);
    _mm256_xor_si256(_mm256_srlv_epi64(_mm256_xor_si256(v, sign), cnt), sign)
}

/// Arithmetic right shift of int64 lanes by one count in `[0, 63]`.
///
/// # Safety
/// The CPU supports AVX2 (inlined into AVX2 kernels).
#[inline(always)]
unsafe fn sra64(v: __m256i, cnt: __m128i) -> __m256i {
    let sign = _mm256_cmpgt_epi64(_mm256_setzero_si256(), v);
    _mm256_xor_si256(_mm256_srl_epi64(_mm256_xor_si256(v, sign), cnt), sign)
}

/// `min(max(v, lo), hi)` on int64 lanes.
///
/// # Safety
/// The CPU supports AVX2 (inlined into AVX2 kernels).
#[inline(always)]
unsafe fn clamp64(v: __m256i, lo: __m256i, hi: __m256i) -> __m256i {
    let v = _mm256_blendv_epi8(v, lo, _mm256_cmpgt_epi64(lo, v));
    _mm256_blendv_epi8(v, hi, _mm256_cmpgt_epi64(v, hi))
}

// ---------------------------------------------------------------------------------------------
// Shared epilogue

/// Requantisation parameters of 8 channels as int64 lanes (channels `0..4`, `4..8`).
#[derive(Clone, Copy)]
struct Rq8 {
    mr: [__m256i; 2],
    tot: [__m256i; 2],
    lo: __m256i,
    hi: __m256i,
}

/// Lane mask of the first `n` (<= 8) int32 lanes.
///
/// # Safety
/// The CPU supports AVX2 (inlined into AVX2 kernels).
#[inline(always)]
unsafe fn mask8(n: usize) -> __m256i {
    _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
}

/// Parameters of channels `ch0 .. ch0 + nv`.
///
/// # Safety
/// AVX2; `rq` has 1 or at least `ch0 + nv` channels.
#[inline(always)]
unsafe fn rq_params(rq: &Requant, ch0: usize, nv: usize) -> Rq8 {
    let (m, s) = if rq.multiplier.len() == 1 {
        (_mm256_set1_epi32(rq.multiplier[0]), _mm256_set1_epi32(rq.shift[0]))
    } else {
        let mk = mask8(nv);
        // SAFETY: lanes under mk are channels < rq.multiplier.len() (caller); the others are
        // not read.
        unsafe {
            (
                _mm256_maskload_epi32(rq.multiplier.as_ptr().add(ch0), mk),
                _mm256_maskload_epi32(rq.shift.as_ptr().add(ch0), mk),
            )
        }
    };
    let lt = _mm256_cmpgt_epi32(_mm256_set1_epi32(0x7FFF_0000), m);
    let red = _mm256_blendv_epi8(
        _mm256_set1_epi32(0x7FFF),
        _mm256_srai_epi32::<16>(_mm256_add_epi32(m, _mm256_set1_epi32(1 << 15))),
        lt,
    );
    let tot = _mm256_sub_epi32(_mm256_set1_epi32(15), s);
    Rq8 {
        mr: [
            _mm256_cvtepi32_epi64(_mm256_castsi256_si128(red)),
            _mm256_cvtepi32_epi64(_mm256_extracti128_si256::<1>(red)),
        ],
        tot: [
            _mm256_cvtepi32_epi64(_mm256_castsi256_si128(tot)),
            _mm256_cvtepi32_epi64(_mm256_extracti128_si256::<1>(tot)),
        ],
        lo: _mm256_set1_epi64x(rq.act_min as i64),
        hi: _mm256_set1_epi64x(rq.act_max as i64),
    }
}

/// `clamp((x · M' + 2^(t − 1)) >> t)` on 4 int64 lanes (exact for `|x| < 2^47`, `0 <= M' <
/// 2^15`, `t ∈ [1, 46]`).
///
/// # Safety
/// The CPU supports AVX2 (inlined into AVX2 kernels).
#[inline(always)]
unsafe fn rq4(x: __m256i, mr: __m256i, tot: __m256i, lo: __m256i, hi: __m256i) -> __m256i {
    let one = _mm256_set1_epi64x(1);
    // x · M' = lo32(x) · M' + (hi32(x) · M') << 32, wrapping to the exact product.
    let pl = _mm256_mul_epu32(x, mr);
    let ph = _mm256_mul_epi32(_mm256_srli_epi64::<32>(x), mr);
    let p = _mm256_add_epi64(pl, _mm256_slli_epi64::<32>(ph));
    let rnd = _mm256_sllv_epi64(one, _mm256_sub_epi64(tot, one));
    clamp64(srav64(_mm256_add_epi64(p, rnd), tot), lo, hi)
}

/// True when some lane has `|x| >= 2^47`.
///
/// # Safety
/// The CPU supports AVX2 (inlined into AVX2 kernels).
#[inline(always)]
unsafe fn out_of_range(x: __m256i) -> bool {
    let t = _mm256_srli_epi64::<48>(_mm256_add_epi64(x, _mm256_set1_epi64x(1 << 47)));
    _mm256_movemask_epi8(_mm256_cmpeq_epi64(t, _mm256_setzero_si256())) != -1
}

/// Requantizes 8 int64 lanes to 8 int32 lanes, or `None` when a lane is out of range.
///
/// # Safety
/// The CPU supports AVX2 (inlined into AVX2 kernels).
#[inline(always)]
unsafe fn requant8(x0: __m256i, x1: __m256i, p: &Rq8) -> Option<__m256i> {
    if out_of_range(x0) || out_of_range(x1) {
        return None;
    }
    let r0 = rq4(x0, p.mr[0], p.tot[0], p.lo, p.hi);
    let r1 = rq4(x1, p.mr[1], p.tot[1], p.lo, p.hi);
    let idx = _mm256_setr_epi32(0, 2, 4, 6, 0, 2, 4, 6);
    let a = _mm256_permutevar8x32_epi32(r0, idx);
    let b = _mm256_permutevar8x32_epi32(r1, idx);
    Some(_mm256_blend_epi32::<0xF0>(a, b))
}

/// `clamp((p + rnd) >> cnt, i32::MIN, i32::MAX)` on int64 lanes.
///
/// # Safety
/// The CPU supports AVX2 (inlined into AVX2 kernels).
#[inline(always)]
unsafe fn single_lanes(p: __m256i, rnd: __m256i, cnt: __m128i) -> __m256i {
    let lo = _mm256_set1_epi64x(i32::MIN as i64);
    let hi = _mm256_set1_epi64x(i32::MAX as i64);
    clamp64(sra64(_mm256_add_epi64(p, rnd), cnt), lo, hi)
}

/// `MultiplyByQuantizedMultiplier` (int32, uniform `m`, `shift ∈ [-31, 30]`) on 8 lanes,
/// bit-identical to [`crate::quant::requant::mbqm`].
///
/// # Safety
/// The CPU supports AVX2 (inlined into AVX2 kernels).
#[inline(always)]
unsafe fn mbqm8(x: __m256i, m: i32, shift: i32, rounding: Rounding) -> __m256i {
    let mv = _mm256_set1_epi32(m);
    match rounding {
        Rounding::Double => {
            let left = shift.max(0) & 31;
            let right = (-shift).max(0);
            let x = _mm256_sll_epi32(x, _mm_cvtsi32_si128(left));
            // SaturatingRoundingDoublingHighMul = floor((x · m + 2^30) / 2^31).
            let nudge = _mm256_set1_epi64x(1 << 30);
            let pe = _mm256_mul_epi32(x, mv);
            let po = _mm256_mul_epi32(_mm256_srli_epi64::<32>(x), mv);
            let te = _mm256_srli_epi64::<31>(_mm256_add_epi64(pe, nudge));
            let to = _mm256_slli_epi64::<32>(_mm256_srli_epi64::<31>(_mm256_add_epi64(po, nudge)));
            let mut t = _mm256_blend_epi32::<0xAA>(te, to);
            if m == i32::MIN {
                let sat = _mm256_cmpeq_epi32(x, _mm256_set1_epi32(i32::MIN));
                t = _mm256_blendv_epi8(t, _mm256_set1_epi32(i32::MAX), sat);
            }
            if right > 0 {
                let mask = ((1i64 << right) - 1) as i32;
                let rem = _mm256_and_si256(t, _mm256_set1_epi32(mask));
                let thr = _mm256_add_epi32(_mm256_set1_epi32(mask >> 1), _mm256_srli_epi32::<31>(t));
                let sh = _mm256_sra_epi32(t, _mm_cvtsi32_si128(right));
                // cmpgt gives -1 where rem > thr: subtracting it adds 1.
                t = _mm256_sub_epi32(sh, _mm256_cmpgt_epi32(rem, thr));
            }
            t
        }
        Rounding::Single => {
            let total = 31 - shift;
            let rnd = _mm256_set1_epi64x(1i64 << (total - 1));
            let cnt = _mm_cvtsi32_si128(total);
            let re = single_lanes(_mm256_mul_epi32(x, mv), rnd, cnt);
            let ro = single_lanes(_mm256_mul_epi32(_mm256_srli_epi64::<32>(x), mv), rnd, cnt);
            _mm256_blend_epi32::<0xAA>(re, _mm256_slli_epi64::<32>(ro))
        }
    }
}

/// TFLite int16 ADD ([`AddParams::apply`], zero points 0, `left_shift` 15) on 8 lanes.
///
/// # Safety
/// The CPU supports AVX2 (inlined into AVX2 kernels).
#[inline(always)]
unsafe fn add8(y: __m256i, r: __m256i, p: &AddParams) -> __m256i {
    let a = mbqm8(_mm256_slli_epi32::<15>(y), p.mul_a.0, p.mul_a.1, p.rounding);
    let b = mbqm8(_mm256_slli_epi32::<15>(r), p.mul_b.0, p.mul_b.1, p.rounding);
    let s = mbqm8(_mm256_add_epi32(a, b), p.mul_out.0, p.mul_out.1, p.rounding);
    _mm256_min_epi32(_mm256_max_epi32(s, _mm256_set1_epi32(p.act_min)), _mm256_set1_epi32(p.act_max))
}

/// Loads `nv` (<= 8) int16 values, zero past them.
///
/// # Safety
/// `p` valid for `nv` values.
#[inline(always)]
unsafe fn load8_i16(p: *const i16, nv: usize) -> __m128i {
    // SAFETY: p is valid for nv values (caller).
    unsafe {
        if nv == 8 {
            _mm_loadu_si128(p as *const _)
        } else {
            let mut t = [0i16; 8];
            std::ptr::copy_nonoverlapping(p, t.as_mut_ptr(), nv);
            _mm_loadu_si128(t.as_ptr() as *const _)
        }
    }
}

/// Finishes 8 outputs (`nv` valid) from int64 accumulators (bias added); see the AVX-512 twin.
///
/// # Safety
/// AVX2; `out` (and `res`) valid for `nv` values; `rqp` is `Some` only for a fast-range
/// requant; channels `ch0..ch0 + nv` exist.
#[inline(always)]
#[allow(clippy::too_many_arguments)] // one output vector's complete context
unsafe fn store8(
    x0: __m256i,
    x1: __m256i,
    rqp: Option<&Rq8>,
    rq: &Requant,
    ch0: usize,
    nv: usize,
    add: Option<(&AddParams, *const i16)>,
    out: *mut i16,
) {
    // SAFETY: requant8 only computes on registers; this kernel runs with AVX2 enabled.
    if let Some(y) = rqp.and_then(|p| unsafe { requant8(x0, x1, p) }) {
        let y = match add {
            // SAFETY: res is valid for nv values (caller).
            Some((p, res)) => add8(y, _mm256_cvtepi16_epi32(unsafe { load8_i16(res, nv) }), p),
            None => y,
        };
        let packed = _mm_packs_epi32(_mm256_castsi256_si128(y), _mm256_extracti128_si256::<1>(y));
        // SAFETY: out is valid for nv values (caller).
        unsafe {
            if nv == 8 {
                _mm_storeu_si128(out as *mut _, packed);
            } else {
                let mut t = [0i16; 8];
                _mm_storeu_si128(t.as_mut_ptr() as *mut _, packed);
                std::ptr::copy_nonoverlapping(t.as_ptr(), out, nv);
            }
        }
        return;
    }
    let mut xs = [0i64; 8];
    // SAFETY: xs holds 8 int64; out / res are valid for nv values (caller).
    unsafe {
        _mm256_storeu_si256(xs.as_mut_ptr() as *mut _, x0);
        _mm256_storeu_si256(xs.as_mut_ptr().add(4) as *mut _, x1);
        for (l, &x) in xs.iter().enumerate().take(nv) {
            let ad = add.map(|(p, res)| (p, *res.add(l)));
            *out.add(l) = finish(x, ch0 + l, rq, ad);
        }
    }
}

/// Loads the int64 bias of channels `ch0 .. ch0 + nv` (zero past them) as two vectors.
///
/// # Safety
/// AVX2; `bias` has at least `ch0 + nv` values.
#[inline(always)]
unsafe fn load_bias(bias: &[i64], ch0: usize, nv: usize) -> (__m256i, __m256i) {
    let mut t = [0i64; 8];
    t[..nv].copy_from_slice(&bias[ch0..ch0 + nv]);
    // SAFETY: t holds 8 values.
    unsafe { (_mm256_loadu_si256(t.as_ptr() as *const _), _mm256_loadu_si256(t.as_ptr().add(4) as *const _)) }
}

// ---------------------------------------------------------------------------------------------
// GEMM

/// # Safety
/// See [`super::GemmFn`]; the CPU supports AVX2.
#[target_feature(enable = "avx2")]
unsafe fn gemm(call: &GemmCall, c: &mut [i16], ldc: usize) {
    let b = call.b;
    let (k, n) = (b.k, b.n);
    let pairs = k.div_ceil(2);
    let mut acc64 = [[0i64; NR]; MR];
    let cp = c.as_mut_ptr();
    for p in 0..n.div_ceil(NR) {
        let j0 = p * NR;
        let ncols = (n - j0).min(NR);
        // SAFETY: panel p lies inside w16 (checked by qgemm16); rows i0 .. i0 + rows of A exist
        // with k values each; C / residual cover the tile.
        unsafe {
            let bp = b.w16.as_ptr().add(p * pairs * NR * 2);
            let mut i0 = 0;
            while i0 < call.m {
                let rows = (call.m - i0).min(MR);
                let a = call.a.as_ptr().add(i0 * call.lda);
                match rows {
                    4 => tile::<4>(a, call.lda, k, bp, b.kb, &mut acc64),
                    3 => tile::<3>(a, call.lda, k, bp, b.kb, &mut acc64),
                    2 => tile::<2>(a, call.lda, k, bp, b.kb, &mut acc64),
                    _ => tile::<1>(a, call.lda, k, bp, b.kb, &mut acc64),
                }
                epilogue(call, &acc64, rows, i0, j0, ncols, cp, ldc);
                i0 += rows;
            }
        }
    }
}

/// `acc64[r][col] = Σ_k A[r][k] · B[k][col]` for `r < R` and the 16 columns of one panel.
///
/// # Safety
/// As the AVX-512 `tile`, with 32-value panel rows; AVX2 enabled by the caller.
#[inline(always)]
unsafe fn tile<const R: usize>(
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
        let mut acc = [[_mm256_setzero_si256(); 2]; R];
        // SAFETY (whole block): as in the AVX-512 tile.
        unsafe {
            for q in q0..q1.min(full) {
                let w0 = _mm256_loadu_si256(bp.add(q * 2 * NR) as *const _);
                let w1 = _mm256_loadu_si256(bp.add(q * 2 * NR + 16) as *const _);
                for (r, acc) in acc.iter_mut().enumerate() {
                    let av = _mm256_set1_epi32((a.add(r * lda + 2 * q) as *const i32).read_unaligned());
                    acc[0] = _mm256_add_epi32(acc[0], _mm256_madd_epi16(av, w0));
                    acc[1] = _mm256_add_epi32(acc[1], _mm256_madd_epi16(av, w1));
                }
            }
            if q1 > full {
                let w0 = _mm256_loadu_si256(bp.add(full * 2 * NR) as *const _);
                let w1 = _mm256_loadu_si256(bp.add(full * 2 * NR + 16) as *const _);
                for (r, acc) in acc.iter_mut().enumerate() {
                    let av = _mm256_set1_epi16(*a.add(r * lda + 2 * full));
                    acc[0] = _mm256_add_epi32(acc[0], _mm256_madd_epi16(av, w0));
                    acc[1] = _mm256_add_epi32(acc[1], _mm256_madd_epi16(av, w1));
                }
            }
            for (r, acc) in acc.iter().enumerate() {
                for (v, &x) in acc.iter().enumerate() {
                    let lo = _mm256_cvtepi32_epi64(_mm256_castsi256_si128(x));
                    let hi = _mm256_cvtepi32_epi64(_mm256_extracti128_si256::<1>(x));
                    let dst = acc64[r].as_mut_ptr().add(v * 8);
                    if q0 == 0 {
                        _mm256_storeu_si256(dst as *mut _, lo);
                        _mm256_storeu_si256(dst.add(4) as *mut _, hi);
                    } else {
                        let l0 = _mm256_loadu_si256(dst as *const _);
                        let h0 = _mm256_loadu_si256(dst.add(4) as *const _);
                        _mm256_storeu_si256(dst as *mut _, _mm256_add_epi64(l0, lo));
                        _mm256_storeu_si256(dst.add(4) as *mut _, _mm256_add_epi64(h0, hi));
                    }
                }
            }
        }
        q0 = q1;
    }
}

/// Bias, requantisation, ADD and stores of one tile.
///
/// # Safety
/// C (and the residual) cover the tile; AVX2 enabled.
#[inline(always)]
#[allow(clippy::too_many_arguments)] // the tile's position plus the call
unsafe fn epilogue(
    call: &GemmCall,
    acc64: &[[i64; NR]; MR],
    rows: usize,
    i0: usize,
    j0: usize,
    ncols: usize,
    c: *mut i16,
    ldc: usize,
) {
    for v in 0..NR / 8 {
        let c0 = v * 8;
        if c0 >= ncols {
            break;
        }
        let nv = (ncols - c0).min(8);
        let col = j0 + c0;
        // SAFETY (whole block): columns col .. col + nv exist in bias, requant, C and residual.
        unsafe {
            let rqp = if call.fast_rq { Some(rq_params(call.rq, col, nv)) } else { None };
            let (b0, b1) = load_bias(call.bias, col, nv);
            for (r, acc) in acc64.iter().enumerate().take(rows) {
                let i = i0 + r;
                let x0 = _mm256_add_epi64(_mm256_loadu_si256(acc.as_ptr().add(c0) as *const _), b0);
                let x1 = _mm256_add_epi64(_mm256_loadu_si256(acc.as_ptr().add(c0 + 4) as *const _), b1);
                let add = call.add.map(|ad| (ad.params, ad.residual.as_ptr().add(i * ad.ld + col)));
                store8(x0, x1, rqp.as_ref(), call.rq, col, nv, add, c.add(i * ldc + col));
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Depthwise

/// # Safety
/// See [`super::DwFn`]; the CPU supports AVX2.
#[target_feature(enable = "avx2")]
unsafe fn dw(call: &DwCall, out: &mut [i16]) {
    let s = call.s;
    let c = s.c;
    let taps = s.kh * s.kw;
    let inp = call.input.as_ptr();
    let op = out.as_mut_ptr();
    for (ri, oy) in call.rows.clone().enumerate() {
        let ky0 = s.pad.top.saturating_sub(oy * s.sh);
        let ky1 = (s.h + s.pad.top).saturating_sub(oy * s.sh).min(s.kh);
        for g in 0..c.div_ceil(8) {
            let ch0 = g * 8;
            let nv = (c - ch0).min(8);
            // SAFETY (whole block): as in the AVX-512 kernel, with 8-channel groups.
            unsafe {
                let rqp = if call.fast_rq { Some(rq_params(call.rq, ch0, nv)) } else { None };
                let (b0, b1) = load_bias(call.bias, ch0, nv);
                let wg = call.w.w32.as_ptr().add(g * taps * 8);
                for ox in 0..s.ow {
                    let kx0 = s.pad.left.saturating_sub(ox * s.sw);
                    let kx1 = (s.w + s.pad.left).saturating_sub(ox * s.sw).min(s.kw);
                    let mut acc = _mm256_setzero_si256();
                    for ky in ky0..ky1 {
                        let iy = oy * s.sh + ky - s.pad.top;
                        for kx in kx0..kx1 {
                            let ix = ox * s.sw + kx - s.pad.left;
                            let xp = inp.add((iy * s.w + ix) * c + ch0);
                            let x = _mm256_cvtepi16_epi32(load8_i16(xp, nv));
                            let wv = _mm256_loadu_si256(wg.add((ky * s.kw + kx) * 8) as *const _);
                            acc = _mm256_add_epi32(acc, _mm256_madd_epi16(x, wv));
                        }
                    }
                    let x0 = _mm256_add_epi64(_mm256_cvtepi32_epi64(_mm256_castsi256_si128(acc)), b0);
                    let x1 = _mm256_add_epi64(_mm256_cvtepi32_epi64(_mm256_extracti128_si256::<1>(acc)), b1);
                    let o = op.add((ri * s.ow + ox) * c + ch0);
                    store8(x0, x1, rqp.as_ref(), call.rq, ch0, nv, None, o);
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Quantize / dequantize

/// [`QuantParams::quantize`] to int16 of 4 floats (see the AVX-512 twin).
///
/// # Safety
/// The CPU supports AVX2 (inlined into AVX2 kernels).
#[inline(always)]
unsafe fn quantize4(v: __m128, scale: __m256d, zp: __m256d, zp_nan: __m256d) -> __m128i {
    let d = _mm256_div_pd(_mm256_cvtps_pd(v), scale);
    let h = _mm256_or_pd(_mm256_and_pd(d, _mm256_set1_pd(-0.0)), _mm256_set1_pd(0.499_999_999_999_999_94));
    let r = _mm256_round_pd::<{ _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC }>(_mm256_add_pd(d, h));
    let nan = _mm256_cmp_pd::<_CMP_UNORD_Q>(d, d);
    let r = _mm256_blendv_pd(_mm256_add_pd(r, zp), zp_nan, nan);
    _mm256_cvttpd_epi32(_mm256_min_pd(_mm256_max_pd(r, _mm256_set1_pd(-32768.0)), _mm256_set1_pd(32767.0)))
}

/// # Safety
/// `x.len() == out.len()`; the CPU supports AVX2.
#[target_feature(enable = "avx2")]
unsafe fn quantize(x: &[f32], q: QuantParams, out: &mut [i16]) {
    let n = x.len();
    let scale = _mm256_set1_pd(q.scale as f64);
    let zp = _mm256_set1_pd(q.zero_point as f64);
    let zp_nan = _mm256_set1_pd(q.zero_point.clamp(-32768, 32767) as f64);
    let mut i = 0;
    while i + 8 <= n {
        // SAFETY: elements i .. i + 8 exist in x and out.
        unsafe {
            let v = _mm256_loadu_ps(x.as_ptr().add(i));
            let a = quantize4(_mm256_castps256_ps128(v), scale, zp, zp_nan);
            let b = quantize4(_mm256_extractf128_ps::<1>(v), scale, zp, zp_nan);
            _mm_storeu_si128(out.as_mut_ptr().add(i) as *mut _, _mm_packs_epi32(a, b));
        }
        i += 8;
    }
    super::scalar::quantize(&x[i..], q, &mut out[i..]);
}

/// # Safety
/// `x.len() == out.len()`; the CPU supports AVX2.
#[target_feature(enable = "avx2")]
unsafe fn dequantize(x: &[i16], q: QuantParams, out: &mut [f32]) {
    let n = x.len();
    let scale = _mm256_set1_ps(q.scale);
    let zp = _mm256_set1_epi32(q.zero_point);
    let mut i = 0;
    while i + 8 <= n {
        // SAFETY: elements i .. i + 8 exist in x and out.
        unsafe {
            let v = _mm256_cvtepi16_epi32(_mm_loadu_si128(x.as_ptr().add(i) as *const _));
            let f = _mm256_mul_ps(scale, _mm256_cvtepi32_ps(_mm256_sub_epi32(v, zp)));
            _mm256_storeu_ps(out.as_mut_ptr().add(i), f);
        }
        i += 8;
    }
    super::scalar::dequantize(&x[i..], q, &mut out[i..]);
}
