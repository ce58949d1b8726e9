//! QUANTIZE / DEQUANTIZE of int8 tensors (QUANTIZATION.md §1) and TFLite's on-the-fly
//! symmetric quantization of hybrid kernels (§6, `SymmetricQuantizeFloats`).
//!
//! Each function has a plain scalar reference (`*_scalar`) and runs an AVX-512 loop when the
//! CPU has AVX-512 (the `*_isa` forms take an [`Isa`] cap, for tests and benches); the input
//! QUANTIZE (`quantize_nchw_to_nhwc_i8`) also has an AVX2 loop (f64 division, 8 lanes). Results
//! are bit-identical to the reference.

use crate::quant::requant::round_half_away;
use crate::quant::QuantParams;
use crate::Isa;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn use_avx512(isa: Isa) -> bool {
    isa >= Isa::Avx512 && Isa::Avx512.is_supported()
}

#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn use_avx2(isa: Isa) -> bool {
    isa >= Isa::Avx2 && Isa::Avx2.is_supported()
}

/// `out[i] = q.quantize(x[i], -128, 127)`: `clamp(round_half_away(x / scale) + zp, −128, 127)`
/// with the division in f64, NaN → `zp`.
///
/// # Panics
/// If `out.len() != x.len()`.
pub fn quantize_i8(x: &[f32], q: QuantParams, out: &mut [i8]) {
    quantize_i8_isa(Isa::detect(), x, q, out)
}

/// [`quantize_i8`] with the SIMD level capped at `isa`.
///
/// # Panics
/// If `out.len() != x.len()`.
pub fn quantize_i8_isa(isa: Isa, x: &[f32], q: QuantParams, out: &mut [i8]) {
    assert_eq!(x.len(), out.len(), "quantize_i8: length mismatch");
    #[cfg(target_arch = "x86_64")]
    if use_avx512(isa) {
        // SAFETY: AVX-512 is supported; the lengths agree.
        return unsafe { quantize_avx512(x, q, out) };
    }
    let _ = isa;
    quantize_i8_scalar(x, q, out)
}

/// Reference of [`quantize_i8`].
pub fn quantize_i8_scalar(x: &[f32], q: QuantParams, out: &mut [i8]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o = q.quantize(v, -128, 127) as i8;
    }
}

/// # Safety
/// The CPU supports AVX-512 F/BW/VL/DQ; `x.len() == out.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq")]
unsafe fn quantize_avx512(x: &[f32], q: QuantParams, out: &mut [i8]) {
    let k = Quant16::new(q);
    let n = x.len();
    let mut i = 0;
    while i < n {
        let m = if n - i >= 16 { 0xffff } else { ((1u32 << (n - i)) - 1) as u16 };
        // SAFETY: lanes of m are inside x and out.
        unsafe {
            let v = _mm512_maskz_loadu_ps(m, x.as_ptr().add(i));
            _mm_mask_storeu_epi8(out.as_mut_ptr().add(i), m, k.quantize(v));
        }
        i += 16;
    }
}

/// Constants of the AVX-512 QUANTIZE of 16 lanes.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Quant16 {
    scale: __m512d,
    lo_d: __m512d,
    hi_d: __m512d,
    /// `1 / scale` in f32, or `None` when it is not a normal number (then every vector takes
    /// the exact f64 path).
    inv: Option<__m512>,
    scale_f: __m512,
    lo: __m512,
    hi: __m512,
    zp: __m512i,
}

/// `|x / scale|` below which the f32 product is checked against a half-integer boundary;
/// beyond it (and below `−` it) the clamp decides, since `|lo|, |hi| <= 255`.
#[cfg(target_arch = "x86_64")]
const FAST_LIMIT: f32 = 300.0;
/// Distance from a half-integer within which the f32 product `x · (1/scale)` may round
/// differently from the f64 quotient: its relative error is below 2^-23, so below 300 its
/// absolute error is below 2^-14.7; 2^-13 leaves a margin.
#[cfg(target_arch = "x86_64")]
const FAST_MARGIN: f32 = 1.0 / 8192.0;

#[cfg(target_arch = "x86_64")]
impl Quant16 {
    #[target_feature(enable = "avx512f")]
    fn new(q: QuantParams) -> Quant16 {
        let inv = 1.0f32 / q.scale;
        Quant16 {
            scale: _mm512_set1_pd(q.scale as f64),
            // Clamp bounds of the rounded quotient (integers; exact in f64 and f32).
            lo_d: _mm512_set1_pd((-128 - q.zero_point as i64) as f64),
            hi_d: _mm512_set1_pd((127 - q.zero_point as i64) as f64),
            // The fast path needs 2^-100 <= scale <= 2^100 (see `quantize`).
            inv: (inv.is_normal() && (1e-30..=1e30).contains(&q.scale)).then(|| _mm512_set1_ps(inv)),
            scale_f: _mm512_set1_ps(q.scale),
            lo: _mm512_set1_ps((-128 - q.zero_point) as f32),
            hi: _mm512_set1_ps((127 - q.zero_point) as f32),
            zp: _mm512_set1_epi32(q.zero_point),
        }
    }

    /// QUANTIZE of 16 lanes, bit-identical to [`QuantParams::quantize`] with the f64
    /// division, without dividing: `p = x · (1/scale)` in f32 rounds like the exact quotient
    /// wherever `p` is at least [`FAST_MARGIN`] from a half-integer `h`; nearer, the sign of
    /// `x − h · scale` (one FMA, exact in sign) tells on which side of `h` the quotient is.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq")]
    fn quantize(&self, v: __m512) -> __m128i {
        let Some(inv) = self.inv else { return self.quantize_exact(v) };
        let p = _mm512_mul_ps(v, inv);
        let t = _mm512_roundscale_ps::<{ _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC }>(p);
        // Exact: |t| <= |p| < 2|t| or t = 0. NaN and infinities give NaN (compares false).
        let frac = _mm512_abs_ps(_mm512_sub_ps(p, t));
        let near = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(
            _mm512_abs_ps(_mm512_sub_ps(frac, _mm512_set1_ps(0.5))),
            _mm512_set1_ps(FAST_MARGIN),
        ) & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(_mm512_abs_ps(p), _mm512_set1_ps(FAST_LIMIT));
        let sgn = _mm512_or_ps(_mm512_and_ps(p, _mm512_set1_ps(-0.0)), _mm512_set1_ps(1.0));
        let mut away = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(frac, _mm512_set1_ps(0.5));
        if near != 0 {
            // h = t ± 0.5 (exact); the quotient is at or beyond h (away from zero) exactly
            // when x − h·scale is zero or has p's sign. scale >= 2^-100 and |h| >= 0.5 keep
            // every nonzero difference normal, so the FMA cannot round it to zero.
            let h = _mm512_fmadd_ps(sgn, _mm512_set1_ps(0.5), t);
            let r = _mm512_fnmadd_ps(h, self.scale_f, v);
            let beyond = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(_mm512_mul_ps(r, sgn), _mm512_setzero_ps());
            away = (away & !near) | (beyond & near);
        }
        let t = _mm512_mask_add_ps(t, away, t, sgn);
        // NaN -> 0 (then + zp); infinities clamp.
        let ok = _mm512_cmp_ps_mask::<_CMP_ORD_Q>(p, p);
        let t = _mm512_maskz_mov_ps(ok, _mm512_min_ps(_mm512_max_ps(t, self.lo), self.hi));
        _mm512_cvtepi32_epi8(_mm512_add_epi32(_mm512_cvtps_epi32(t), self.zp))
    }

    /// QUANTIZE of 16 lanes with the f64 division, as the scalar reference.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq")]
    fn quantize_exact(&self, v: __m512) -> __m128i {
        let (half, sign, one) = (_mm512_set1_pd(0.5), _mm512_set1_pd(-0.0), _mm512_set1_pd(1.0));
        let mut r = [_mm256_setzero_si256(); 2];
        for (h, r) in r.iter_mut().enumerate() {
            let f = if h == 0 { _mm512_castps512_ps256(v) } else { _mm512_extractf32x8_ps::<1>(v) };
            let d = _mm512_div_pd(_mm512_cvtps_pd(f), self.scale);
            // round half away: truncate, then step away from zero when |frac| >= 0.5.
            let t = _mm512_roundscale_pd::<{ _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC }>(d);
            let frac = _mm512_abs_pd(_mm512_sub_pd(d, t));
            let away = _mm512_cmp_pd_mask::<_CMP_GE_OQ>(frac, half);
            let step = _mm512_or_pd(_mm512_and_pd(d, sign), one);
            let t = _mm512_mask_add_pd(t, away, t, step);
            // NaN -> 0 (then + zp); infinities clamp.
            let ok = _mm512_cmp_pd_mask::<_CMP_ORD_Q>(d, d);
            let t = _mm512_maskz_mov_pd(ok, _mm512_min_pd(_mm512_max_pd(t, self.lo_d), self.hi_d));
            *r = _mm512_cvtpd_epi32(t);
        }
        let y = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(r[0]), r[1]);
        _mm512_cvtepi32_epi8(_mm512_add_epi32(y, self.zp))
    }
}

/// QUANTIZE of an NCHW image into NHWC: `c` planes of `hw` values in `src`,
/// `out[p·c + ch] = q.quantize(src[ch·hw + p], −128, 127)` (as [`quantize_i8`]).
///
/// # Panics
/// If `src.len()` or `out.len()` is not `c · hw`.
pub fn quantize_nchw_to_nhwc_i8(src: &[f32], c: usize, hw: usize, q: QuantParams, out: &mut [i8]) {
    quantize_nchw_to_nhwc_i8_isa(Isa::detect(), src, c, hw, q, out)
}

/// [`quantize_nchw_to_nhwc_i8`] with the SIMD level capped at `isa`.
///
/// # Panics
/// If `src.len()` or `out.len()` is not `c · hw`.
pub fn quantize_nchw_to_nhwc_i8_isa(
    isa: Isa,
    src: &[f32],
    c: usize,
    hw: usize,
    q: QuantParams,
    out: &mut [i8],
) {
    assert!(src.len() == c * hw && out.len() == c * hw, "quantize_nchw_to_nhwc_i8: length mismatch");
    quantize_nchw_pixels_i8_isa(isa, src, c, hw, 0..hw, q, out)
}

/// The pixels `px` of [`quantize_nchw_to_nhwc_i8`] (for splitting an image across threads):
/// `out[(p − px.start)·c + ch] = q.quantize(src[ch·hw + p], −128, 127)` for `p` in `px`.
/// The result does not depend on how an image is cut into pixel ranges.
///
/// # Panics
/// If `src.len()` is not `c · hw`, `px` is not inside `0..hw` or `out.len()` is not
/// `c · px.len()`.
pub fn quantize_nchw_pixels_i8_isa(
    isa: Isa,
    src: &[f32],
    c: usize,
    hw: usize,
    px: std::ops::Range<usize>,
    q: QuantParams,
    out: &mut [i8],
) {
    assert!(
        src.len() == c * hw && px.start <= px.end && px.end <= hw && out.len() == c * px.len(),
        "quantize_nchw_pixels_i8: length mismatch"
    );
    if c == 0 || px.is_empty() {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if use_avx512(isa) {
        // SAFETY: AVX-512 is supported; planes of `hw` values from `px.start` hold `px.len()`
        // pixels inside src (checked above), out has `c · px.len()` bytes.
        unsafe { quantize_nchw_avx512(&src[px.start..], c, hw, px.len(), q, out) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if use_avx2(isa) {
        // SAFETY: AVX2 is supported; the lengths agree (as above).
        unsafe { quantize_nchw_avx2(&src[px.start..], c, hw, px.len(), q, out) };
        return;
    }
    let _ = isa;
    for ch in 0..c {
        for (i, p) in px.clone().enumerate() {
            out[i * c + ch] = q.quantize(src[ch * hw + p], -128, 127) as i8;
        }
    }
}

/// Reference of [`quantize_nchw_to_nhwc_i8`].
///
/// # Panics
/// If `src.len()` or `out.len()` is not `c · hw`.
pub fn quantize_nchw_to_nhwc_i8_scalar(src: &[f32], c: usize, hw: usize, q: QuantParams, out: &mut [i8]) {
    assert!(src.len() == c * hw && out.len() == c * hw, "quantize_nchw_to_nhwc_i8: length mismatch");
    for ch in 0..c {
        for p in 0..hw {
            out[p * c + ch] = q.quantize(src[ch * hw + p], -128, 127) as i8;
        }
    }
}

/// AVX2 QUANTIZE of 8 lanes exactly as the scalar reference: the f64 division, round half
/// away from zero (truncate, then step away where `|frac| >= 0.5`), NaN to 0, the clamp of the
/// rounded quotient to `[-128 - zp, 127 - zp]` (an integer, so the same as clamping after
/// adding `zp`), then `+ zp`. Returns the 8 int32 results.
///
/// # Safety
/// The CPU supports AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn quantize8_avx2(v: __m256, scale: __m256d, lo: __m256d, hi: __m256d, zp: __m256i) -> __m256i {
    let (half, sign, one) = (_mm256_set1_pd(0.5), _mm256_set1_pd(-0.0), _mm256_set1_pd(1.0));
    let mut r = [_mm_setzero_si128(); 2];
    for (h, r) in r.iter_mut().enumerate() {
        let f = if h == 0 { _mm256_castps256_ps128(v) } else { _mm256_extractf128_ps::<1>(v) };
        let d = _mm256_div_pd(_mm256_cvtps_pd(f), scale);
        let t = _mm256_round_pd::<{ _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC }>(d);
        let frac = _mm256_andnot_pd(sign, _mm256_sub_pd(d, t));
        let away = _mm256_cmp_pd::<_CMP_GE_OQ>(frac, half);
        let step = _mm256_and_pd(away, _mm256_or_pd(_mm256_and_pd(d, sign), one));
        let t = _mm256_add_pd(t, step);
        // NaN -> 0 (then + zp); infinities clamp.
        let t = _mm256_and_pd(t, _mm256_cmp_pd::<_CMP_ORD_Q>(d, d));
        *r = _mm256_cvtpd_epi32(_mm256_min_pd(_mm256_max_pd(t, lo), hi));
    }
    _mm256_add_epi32(_mm256_set_m128i(r[1], r[0]), zp)
}

/// 8 pixels at a time: each plane's 8 values are quantized in a register, packed to bytes and
/// written to their interleaved places; the last partial block goes through a stack copy.
/// Planes start `stride` values apart in `src`; `np_all` pixels of each are converted.
///
/// # Safety
/// The CPU supports AVX2; `src` holds `(c − 1) · stride + np_all` values (when `c > 0`) and
/// `out.len() == c · np_all`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn quantize_nchw_avx2(
    src: &[f32],
    c: usize,
    stride: usize,
    np_all: usize,
    q: QuantParams,
    out: &mut [i8],
) {
    let scale = _mm256_set1_pd(q.scale as f64);
    let lo = _mm256_set1_pd((-128 - q.zero_point as i64) as f64);
    let hi = _mm256_set1_pd((127 - q.zero_point as i64) as f64);
    let zp = _mm256_set1_epi32(q.zero_point);
    let mut p = 0;
    if c == 3 {
        // RGB: the three planes' 8 bytes are interleaved into 24 output bytes by two pairs of
        // byte shuffles (output byte t is pixel t / 3 of plane t % 3).
        let (m_rg, m_b) = rgb_shuffles();
        let bytes8 = |ptr: *const f32| {
            // SAFETY: the caller passes 8 readable values; AVX2 is supported.
            unsafe {
                let y = quantize8_avx2(_mm256_loadu_ps(ptr), scale, lo, hi, zp);
                let h = _mm_packs_epi32(_mm256_castsi256_si128(y), _mm256_extracti128_si256::<1>(y));
                _mm_packs_epi16(h, h)
            }
        };
        while p + 8 <= np_all {
            let (r, g, b) = (&src[p..p + 8], &src[stride + p..stride + p + 8], &src[2 * stride + p..][..8]);
            let dst = &mut out[3 * p..3 * p + 24];
            // SAFETY: r, g, b hold 8 values each; dst has 24 bytes (16 + 8 stored).
            unsafe {
                let rg = _mm_unpacklo_epi64(bytes8(r.as_ptr()), bytes8(g.as_ptr()));
                let bb = bytes8(b.as_ptr());
                let lo16 = _mm_or_si128(_mm_shuffle_epi8(rg, m_rg[0]), _mm_shuffle_epi8(bb, m_b[0]));
                let hi8 = _mm_or_si128(_mm_shuffle_epi8(rg, m_rg[1]), _mm_shuffle_epi8(bb, m_b[1]));
                _mm_storeu_si128(dst.as_mut_ptr().cast(), lo16);
                _mm_storel_epi64(dst.as_mut_ptr().add(16).cast(), hi8);
            }
            p += 8;
        }
    }
    while p < np_all {
        let np = (np_all - p).min(8);
        for ch in 0..c {
            let plane = &src[ch * stride + p..ch * stride + p + np];
            let mut buf = [0f32; 8];
            let ptr = if np == 8 {
                plane.as_ptr()
            } else {
                buf[..np].copy_from_slice(plane);
                buf.as_ptr()
            };
            // SAFETY: ptr has 8 values (a full block of the plane, or buf); tmp 16 bytes.
            let bytes = unsafe {
                let y = quantize8_avx2(_mm256_loadu_ps(ptr), scale, lo, hi, zp);
                let h = _mm_packs_epi32(_mm256_castsi256_si128(y), _mm256_extracti128_si256::<1>(y));
                let mut tmp = [0i8; 16];
                _mm_storeu_si128(tmp.as_mut_ptr().cast(), _mm_packs_epi16(h, h));
                tmp
            };
            for (j, &b) in bytes[..np].iter().enumerate() {
                out[(p + j) * c + ch] = b;
            }
        }
        p += np;
    }
}

/// `pshufb` masks interleaving 8 pixels of 3 planes: `[rg, b]` for output bytes `0..16` and
/// `16..24`, where `rg` holds plane 0's bytes then plane 1's and `b` plane 2's (0x80 = zero).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn rgb_shuffles() -> ([__m128i; 2], [__m128i; 2]) {
    let (mut rg, mut b) = ([[0x80u8; 16]; 2], [[0x80u8; 16]; 2]);
    for t in 0..24 {
        let (half, i) = (t / 16, t % 16);
        let (px, ch) = ((t / 3) as u8, t % 3);
        match ch {
            0 => rg[half][i] = px,
            1 => rg[half][i] = 8 + px,
            _ => b[half][i] = px,
        }
    }
    // SAFETY: each array has 16 bytes.
    let load = |m: &[u8; 16]| unsafe { _mm_loadu_si128(m.as_ptr().cast()) };
    ([load(&rg[0]), load(&rg[1])], [load(&b[0]), load(&b[1])])
}

/// 16 pixels at a time: each plane's 16 values are quantized into a register, then the
/// bytes are interleaved (one VBMI byte permute for 3 channels, a small stack copy otherwise).
///
/// Planes start `stride` values apart in `src`; `np_all` pixels of each are converted.
///
/// # Safety
/// The CPU supports AVX-512 F/BW/VL/DQ; `src` holds `(c − 1) · stride + np_all` values (when
/// `c > 0`) and `out.len() == c · np_all`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq")]
unsafe fn quantize_nchw_avx512(
    src: &[f32],
    c: usize,
    stride: usize,
    np_all: usize,
    q: QuantParams,
    out: &mut [i8],
) {
    let k = Quant16::new(q);
    if c == 1 {
        // SAFETY: same preconditions; the one plane's np_all values are inside src.
        return unsafe { quantize_avx512(&src[..np_all], q, out) };
    }
    if c == 3 && std::is_x86_feature_detected!("avx512vbmi") {
        // SAFETY: VBMI is present; same preconditions.
        return unsafe { quantize_nchw3_vbmi(src, stride, np_all, &k, out) };
    }
    let mut buf = [0i8; 16];
    let mut p = 0;
    while p < np_all {
        let np = (np_all - p).min(16);
        let m = ((1u32 << np) - 1) as u16;
        for ch in 0..c {
            // SAFETY: lanes of m are pixels p..p + np of plane ch, inside src; buf has 16 bytes.
            unsafe {
                let v = _mm512_maskz_loadu_ps(m, src.as_ptr().add(ch * stride + p));
                _mm_storeu_si128(buf.as_mut_ptr().cast(), k.quantize(v));
            }
            for (j, &b) in buf[..np].iter().enumerate() {
                out[(p + j) * c + ch] = b;
            }
        }
        p += np;
    }
}

/// The 3-channel case of [`quantize_nchw_avx512`]: 48 interleaved bytes per 16 pixels.
///
/// # Safety
/// The CPU supports AVX-512 F/BW/VL/DQ and VBMI; `src` holds `2 · stride + np_all` values
/// (planes `stride` apart) and `out.len() == 3 · np_all`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vbmi")]
unsafe fn quantize_nchw3_vbmi(src: &[f32], stride: usize, np_all: usize, k: &Quant16, out: &mut [i8]) {
    // Output byte j of a block is pixel j / 3 of plane j % 3, which sits at byte
    // 16·(j % 3) + j / 3 of the register holding the three planes' bytes.
    let mut idx = [0u8; 64];
    for (j, v) in idx.iter_mut().enumerate().take(48) {
        *v = (16 * (j % 3) + j / 3) as u8;
    }
    // SAFETY: idx has 64 bytes.
    let idx = unsafe { _mm512_loadu_si512(idx.as_ptr().cast()) };
    let mut p = 0;
    while p < np_all {
        let np = (np_all - p).min(16);
        let m = ((1u32 << np) - 1) as u16;
        // SAFETY: lanes of m are pixels p..p + np of each plane, inside src; the store mask
        // covers bytes 3p..3(p + np) of out.
        unsafe {
            let a = k.quantize(_mm512_maskz_loadu_ps(m, src.as_ptr().add(p)));
            let b = k.quantize(_mm512_maskz_loadu_ps(m, src.as_ptr().add(stride + p)));
            let cc = k.quantize(_mm512_maskz_loadu_ps(m, src.as_ptr().add(2 * stride + p)));
            let z = _mm512_inserti32x4::<2>(_mm512_inserti32x4::<1>(_mm512_castsi128_si512(a), b), cc);
            let y = _mm512_permutexvar_epi8(idx, z);
            let sm: u64 = if np == 16 { (1u64 << 48) - 1 } else { (1u64 << (3 * np)) - 1 };
            _mm512_mask_storeu_epi8(out.as_mut_ptr().add(3 * p).cast(), sm, y);
        }
        p += np;
    }
}

/// `out[i] = q.dequantize(x[i])` = `scale · (x − zp)` in f32.
///
/// # Panics
/// If `out.len() != x.len()`.
pub fn dequantize_i8(x: &[i8], q: QuantParams, out: &mut [f32]) {
    dequantize_i8_isa(Isa::detect(), x, q, out)
}

/// [`dequantize_i8`] with the SIMD level capped at `isa`.
///
/// # Panics
/// If `out.len() != x.len()`.
pub fn dequantize_i8_isa(isa: Isa, x: &[i8], q: QuantParams, out: &mut [f32]) {
    assert_eq!(x.len(), out.len(), "dequantize_i8: length mismatch");
    #[cfg(target_arch = "x86_64")]
    if use_avx512(isa) {
        // SAFETY: AVX-512 is supported; the lengths agree.
        return unsafe { dequantize_avx512(x, q, out) };
    }
    let _ = isa;
    dequantize_i8_scalar(x, q, out)
}

/// Reference of [`dequantize_i8`].
pub fn dequantize_i8_scalar(x: &[i8], q: QuantParams, out: &mut [f32]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o = q.dequantize(v as i32);
    }
}

/// # Safety
/// The CPU supports AVX-512 F/BW/VL; `x.len() == out.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
unsafe fn dequantize_avx512(x: &[i8], q: QuantParams, out: &mut [f32]) {
    let scale = _mm512_set1_ps(q.scale);
    let zp = _mm512_set1_epi32(q.zero_point);
    let n = x.len();
    let mut i = 0;
    while i < n {
        let m = if n - i >= 16 { 0xffff } else { ((1u32 << (n - i)) - 1) as u16 };
        // SAFETY: lanes of m are inside x and out.
        unsafe {
            let v = _mm512_cvtepi8_epi32(_mm_maskz_loadu_epi8(m, x.as_ptr().add(i)));
            // (q − zp) is a small integer: its f32 conversion is exact, as in the scalar code.
            let f = _mm512_cvtepi32_ps(_mm512_sub_epi32(v, zp));
            _mm512_mask_storeu_ps(out.as_mut_ptr().add(i), m, _mm512_mul_ps(scale, f));
        }
        i += 16;
    }
}

/// The largest `|x[i]|`, ignoring NaN (as `std::max_element` with `<` does not propagate it);
/// 0 for an empty or all-NaN slice; +∞ if any element is infinite.
pub fn max_abs(x: &[f32]) -> f32 {
    max_abs_isa(Isa::detect(), x)
}

/// [`max_abs`] with the SIMD level capped at `isa`.
pub fn max_abs_isa(isa: Isa, x: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if use_avx512(isa) {
        // SAFETY: AVX-512 is supported.
        return unsafe { max_abs_avx512(x) };
    }
    let _ = isa;
    max_abs_scalar(x)
}

/// Reference of [`max_abs`].
pub fn max_abs_scalar(x: &[f32]) -> f32 {
    x.iter().fold(0.0f32, |m, &v| if v.abs() > m { v.abs() } else { m })
}

/// # Safety
/// The CPU supports AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn max_abs_avx512(x: &[f32]) -> f32 {
    let mut acc = [_mm512_setzero_ps(); 4];
    let chunks = x.chunks_exact(64);
    let rest = chunks.remainder();
    for c in chunks {
        for (j, a) in acc.iter_mut().enumerate() {
            // SAFETY: 16 values of the chunk. vmaxps returns its second operand when either is
            // NaN, so a NaN lane keeps the running maximum.
            *a = _mm512_max_ps(_mm512_abs_ps(unsafe { _mm512_loadu_ps(c.as_ptr().add(16 * j)) }), *a);
        }
    }
    let m = _mm512_max_ps(_mm512_max_ps(acc[0], acc[1]), _mm512_max_ps(acc[2], acc[3]));
    // Lanes hold no NaN (all start at 0): the reduction order does not matter.
    _mm512_reduce_max_ps(m).max(max_abs_scalar(rest))
}

/// TFLite `SymmetricQuantizeFloats` with a given range (`PortableSymmetricQuantizeFloats`):
/// for `max_abs == 0` every `out[i] = 0` and the returned scale is **1** (TFLite's choice, not
/// 0); otherwise `s = max_abs / 127` and `out[i] = clamp(round_half_away(x[i] · (127 /
/// max_abs)), −127, 127)` with both quotients and the product in f32. Returns `s`.
/// (TFLite casts the rounded float to int32 before clamping; here NaN gives 0 and values
/// beyond the int range clamp, where C would be undefined.)
///
/// # Panics
/// If `out.len() != x.len()`.
pub fn symmetric_quantize_with_max(x: &[f32], max_abs: f32, out: &mut [i8]) -> f32 {
    symmetric_quantize_with_max_isa(Isa::detect(), x, max_abs, out)
}

/// [`symmetric_quantize_with_max`] with the SIMD level capped at `isa`.
///
/// # Panics
/// If `out.len() != x.len()`.
pub fn symmetric_quantize_with_max_isa(isa: Isa, x: &[f32], max_abs: f32, out: &mut [i8]) -> f32 {
    assert_eq!(x.len(), out.len(), "symmetric_quantize_with_max: length mismatch");
    if max_abs == 0.0 {
        out.fill(0);
        return 1.0;
    }
    let inv = 127.0f32 / max_abs;
    #[cfg(target_arch = "x86_64")]
    if use_avx512(isa) {
        // SAFETY: AVX-512 is supported; the lengths agree.
        unsafe { symmetric_avx512(x, inv, out) };
        return max_abs / 127.0;
    }
    let _ = isa;
    symmetric_scalar(x, inv, out);
    max_abs / 127.0
}

/// Reference of [`symmetric_quantize_with_max`]'s loop.
fn symmetric_scalar(x: &[f32], inv: f32, out: &mut [i8]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o = (round_half_away((v * inv) as f64) as f32 as i32).clamp(-127, 127) as i8;
    }
}

/// The scalar reference of [`symmetric_quantize_with_max`] (for tests).
///
/// # Panics
/// If `out.len() != x.len()`.
pub fn symmetric_quantize_with_max_scalar(x: &[f32], max_abs: f32, out: &mut [i8]) -> f32 {
    symmetric_quantize_with_max_isa(Isa::Scalar, x, max_abs, out)
}

/// # Safety
/// The CPU supports AVX-512 F/BW/VL; `x.len() == out.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
unsafe fn symmetric_avx512(x: &[f32], inv: f32, out: &mut [i8]) {
    let inv = _mm512_set1_ps(inv);
    let (lo, hi) = (_mm512_set1_ps(-127.0), _mm512_set1_ps(127.0));
    let half = _mm512_set1_ps(0.5);
    let sign = _mm512_set1_ps(-0.0);
    let one = _mm512_set1_ps(1.0);
    let n = x.len();
    let mut i = 0;
    while i < n {
        let m = if n - i >= 16 { 0xffff } else { ((1u32 << (n - i)) - 1) as u16 };
        // SAFETY: lanes of m are inside x and out.
        unsafe {
            let p = _mm512_mul_ps(_mm512_maskz_loadu_ps(m, x.as_ptr().add(i)), inv);
            let t = _mm512_roundscale_ps::<{ _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC }>(p);
            let frac = _mm512_abs_ps(_mm512_sub_ps(p, t));
            let away = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(frac, half);
            let t = _mm512_mask_add_ps(t, away, t, _mm512_or_ps(_mm512_and_ps(p, sign), one));
            let ok = _mm512_cmp_ps_mask::<_CMP_ORD_Q>(p, p);
            let t = _mm512_maskz_mov_ps(ok, _mm512_min_ps(_mm512_max_ps(t, lo), hi));
            _mm_mask_storeu_epi8(out.as_mut_ptr().add(i), m, _mm512_cvtepi32_epi8(_mm512_cvtps_epi32(t)));
        }
        i += 16;
    }
}
