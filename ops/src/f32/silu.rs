//! SiLU (swish): `x * sigmoid(x)`.
//!
//! Besides the in-place passes here, the GEMM, depthwise and convolution kernels apply the same
//! functions in their epilogues (through [`crate::f32::act`], for [`crate::Activation::Silu`]):
//! each ISA level has one SiLU ([`silu`] for `Scalar`, the polynomial [`silu_wide`] for `Wide`, the AVX2 and
//! AVX-512 vector functions below), so a fused epilogue and a separate pass give the same bits.

use crate::isa::Level;
use crate::Isa;

/// Replaces every `x` by `x / (1 + exp(-x))`. NaN propagates; `-inf` gives `-0`, `+inf` gives `+inf`.
pub fn silu_inplace(x: &mut [f32]) {
    for v in x.iter_mut() {
        *v = silu(*v);
    }
}

/// SiLU of one value.
#[inline]
pub fn silu(x: f32) -> f32 {
    if x == f32::INFINITY {
        return x;
    }
    if x == f32::NEG_INFINITY {
        return -0.0;
    }
    x / (1.0 + (-x).exp())
}

/// `exp(x)` with range reduction and a degree-6 polynomial (about 1 ulp), `x` clamped to
/// `[-87, 88]`; vectorisable.
#[inline(always)]
pub(crate) fn exp_poly(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const MAGIC: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + MAGIC) - MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    f32::from_bits(((n as i32 + 127) as u32) << 23) * p
}

/// The `Wide` level's SiLU: `x / (1 + exp(-x))` with the polynomial `exp`; NaN propagates (the
/// clamp keeps NaN), infinities give `+inf` and `-0`.
#[inline(always)]
pub fn silu_wide(x: f32) -> f32 {
    let y = x / (1.0 + exp_poly(-x));
    // exp(-x) is clamped, so x = -inf would give -inf / finite: map it to -0 as libm's
    // version does; +inf stays +inf.
    if x == f32::NEG_INFINITY {
        -0.0
    } else {
        y
    }
}

#[inline(always)]
fn silu_blocked(x: &mut [f32]) {
    for v in x.iter_mut() {
        *v = silu_wide(*v);
    }
}

/// AVX2 SiLU of 8 lanes (the `Avx2` level's SiLU): the `exp` of [`silu512`] in 8-lane AVX2
/// forms, then one correctly rounded division.
///
/// - `exp(-x)` for `x` clamped to `[-88, 87]`: `n = round(-x log2 e)` by adding the magic
///   number `1.5 * 2^23 + 127`, whose low mantissa bits then hold `n + 127`, so one shift by 23
///   gives `2^n`; `r = x + n ln2` with one rounded `ln2`; the degree-5 minimax polynomial of
///   [`silu512`] (about 1 ulp);
/// - `max(x, -88) / (1 + exp(-x))` with `vdivps`: on AMD Zen 3 the divider runs beside the FMA
///   pipes, which the `exp` keeps busy (`vrcpps` with two Newton-Raphson steps measured slower
///   there, and less accurate).
///
/// Against the libm reference [`silu`] on 36.7 million values in `[-100, 100]`
/// (`|y - silu(x)| <= k eps |silu(x)|`): `k = 2.93` for `x >= -20`, `k = 3.36` for `|silu(x)| >=
/// 1e-30`. Special values as [`silu512`]: `x < -88` and `-inf` give `-88 / (1 + e^88)`, about
/// `-5.3e-37` (the exact value lies in `(-5.3e-37, 0]`), `+inf` gives `+inf`, NaN stays NaN,
/// `-0` stays `-0`. AMD EPYC (Zen 3), in place over 114,688 values in L2, min of 200: 33 us,
/// against 57 us for the previous version (degree-6 polynomial, two-part `ln2`, a blend for
/// `-inf`).
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn silu256(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    const C1: f32 = -0.999_999_7;
    const C2: f32 = 0.499_991_5;
    const C3: f32 = -0.166_676_52;
    const C4: f32 = 0.041_897_822;
    const C5: f32 = -0.008_289_291;
    // max(lo, x) / min(hi, x) return x when x is NaN.
    let xl = _mm256_max_ps(_mm256_set1_ps(-88.0), x);
    let xc = _mm256_min_ps(_mm256_set1_ps(87.0), xl);
    // 1.5 * 2^23 + 127: the sum's mantissa ends in n + 127 (|n| <= 127).
    let magic = _mm256_set1_ps(12_583_039.0);
    let k = _mm256_fmadd_ps(xc, _mm256_set1_ps(-std::f32::consts::LOG2_E), magic);
    let n = _mm256_sub_ps(k, magic);
    let two_n = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_castps_si256(k), 23));
    let r = _mm256_fmadd_ps(n, _mm256_set1_ps(std::f32::consts::LN_2), xc);
    let mut p = _mm256_fmadd_ps(_mm256_set1_ps(C5), r, _mm256_set1_ps(C4));
    for c in [C3, C2, C1, 1.0] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
    }
    let d = _mm256_fmadd_ps(p, two_n, _mm256_set1_ps(1.0));
    _mm256_div_ps(xl, d)
}

/// AVX-512 SiLU of 16 lanes (the `Avx512` level's SiLU), 18 instructions and no division:
///
/// - `exp(-x)` for `x` clamped to `[-88, 87]`: `n = round(-x log2 e)` (magic-number rounding),
///   `r = x + n ln2` with one rounded `ln2` (`|r| <= ln2 / 2`; the constant's error adds up to
///   `|n| * 1.9e-9` to `r`, under 1.5 ulp of `exp` at `|n| = 127`), `exp(-r)` by the degree-5
///   minimax polynomial of XNNPACK's `p5` exp kernels (about 1 ulp), scaled by `2^n` with
///   `vscalefps`;
/// - `1 / d` with `d = 1 + exp(-x)`: `vrcp14ps` (relative error below `2^-14`) and one
///   Newton-Raphson step (error about `2^-28` plus rounding), times `max(x, -88)`.
///
/// The lower clamp serves both: `x = -inf` (and any `x < -88`) gives `-88 / (1 + e^88)`, about
/// `-5.3e-37` where the exact value lies in `(-5.3e-37, 0]`; `+inf` gives `+inf`, NaN stays NaN,
/// `-0` stays `-0`. Against the libm reference [`silu`] on 2^24 values in `[-100, 100]`
/// (`|y - silu(x)| <= k eps |silu(x)|`): `k = 2.6` for `x >= -20`, `k = 3.6` for `x >= -87`
/// (where `|silu(x)| < 1e-30`), below `6e-37` apart under that. Measured on the shared 2-core
/// Xeon (model 167), in place over 114,688 values in L2: 27 us against 36 us for the previous
/// version (degree-6 polynomial, two-part `ln2`, `vdivps`).
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f")]
pub(crate) fn silu512(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    // exp(-r) = 1 + r (C1 + r (C2 + r (C3 + r (C4 + r C5)))), minimax on |r| <= ln2 / 2:
    // -0x1.FFFFF6p-1, 0x1.FFFDC6p-2, -0x1.555A80p-3, 0x1.573A1Ap-5, -0x1.0F9F9Cp-7.
    const C1: f32 = -0.999_999_7;
    const C2: f32 = 0.499_991_5;
    const C3: f32 = -0.166_676_52;
    const C4: f32 = 0.041_897_822;
    const C5: f32 = -0.008_289_291;
    // max(lo, x) / min(hi, x) return x when x is NaN.
    let xl = _mm512_max_ps(_mm512_set1_ps(-88.0), x);
    let xc = _mm512_min_ps(_mm512_set1_ps(87.0), xl);
    // Adding 1.5 * 2^23 rounds to an integer (one rounding of the exact product).
    let magic = _mm512_set1_ps(12_582_912.0);
    let n = _mm512_sub_ps(_mm512_fmadd_ps(xc, _mm512_set1_ps(-std::f32::consts::LOG2_E), magic), magic);
    let r = _mm512_fmadd_ps(n, _mm512_set1_ps(std::f32::consts::LN_2), xc);
    let mut p = _mm512_fmadd_ps(_mm512_set1_ps(C5), r, _mm512_set1_ps(C4));
    for c in [C3, C2, C1, 1.0] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    let d = _mm512_add_ps(_mm512_scalef_ps(p, n), _mm512_set1_ps(1.0));
    let r0 = _mm512_rcp14_ps(d);
    let r1 = _mm512_fmadd_ps(r0, _mm512_fnmadd_ps(d, r0, _mm512_set1_ps(1.0)), r0);
    _mm512_mul_ps(xl, r1)
}

/// AVX2 pass: 8 lanes per step, the masked last step through the same function.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn silu_avx2(x: &mut [f32]) {
    use std::arch::x86_64::*;
    let mut chunks = x.chunks_exact_mut(8);
    for c in &mut chunks {
        // SAFETY: c holds exactly 8 floats.
        unsafe { _mm256_storeu_ps(c.as_mut_ptr(), silu256(_mm256_loadu_ps(c.as_ptr()))) };
    }
    let rest = chunks.into_remainder();
    if !rest.is_empty() {
        let mask = _mm256_cmpgt_epi32(
            _mm256_set1_epi32(rest.len() as i32),
            _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
        );
        // SAFETY: the mask enables exactly rest.len() lanes; vmaskmov does not touch the others.
        unsafe {
            let v = _mm256_maskload_ps(rest.as_ptr(), mask);
            _mm256_maskstore_ps(rest.as_mut_ptr(), mask, silu256(v));
        }
    }
}

/// AVX-512 pass: 16 lanes per step, the masked last step through the same function.
///
/// # Safety
/// The CPU must support AVX-512 F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn silu_avx512(x: &mut [f32]) {
    use std::arch::x86_64::*;
    let mut chunks = x.chunks_exact_mut(16);
    for c in &mut chunks {
        // SAFETY: c holds exactly 16 floats.
        unsafe { _mm512_storeu_ps(c.as_mut_ptr(), silu512(_mm512_loadu_ps(c.as_ptr()))) };
    }
    let rest = chunks.into_remainder();
    if !rest.is_empty() {
        let mask = ((1u32 << rest.len()) - 1) as u16;
        // SAFETY: the mask enables exactly rest.len() lanes; masked-off lanes are not accessed.
        unsafe {
            let v = _mm512_maskz_loadu_ps(mask, rest.as_ptr());
            _mm512_mask_storeu_ps(rest.as_mut_ptr(), mask, silu512(v));
        }
    }
}

/// [`silu_inplace`] with the SiLU of `isa` (capped at what the CPU supports); above `Scalar`
/// the polynomial `exp` is used (within 4 ulp of the reference; at `Avx2` and `Avx512`,
/// `x < -88` and `-inf` give about `-5.3e-37` instead of values in `(-5.3e-37, 0]`, see
/// `silu512`).
pub fn silu_inplace_isa(isa: Isa, x: &mut [f32]) {
    match isa.intersect(Isa::detect()).level() {
        Level::Scalar => silu_inplace(x),
        Level::Wide => silu_blocked(x),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Isa::detect() reported AVX2 and FMA.
        Level::Avx2 => unsafe { silu_avx2(x) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Isa::detect() reported AVX-512 F with FMA.
        Level::Avx512 => unsafe { silu_avx512(x) },
        #[cfg(not(target_arch = "x86_64"))]
        _ => silu_blocked(x),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn silu_values() {
        assert_eq!(silu(0.0), 0.0);
        assert!((silu(1.0) - 0.731_058_6).abs() < 1e-6);
        assert!((silu(-1.0) + 0.268_941_43).abs() < 1e-6);
        assert_eq!(silu(f32::INFINITY), f32::INFINITY);
        assert_eq!(silu(f32::NEG_INFINITY), 0.0);
        assert_eq!(silu(-200.0), 0.0);
        assert!(silu(f32::NAN).is_nan());
    }

    #[test]
    fn fast_variants_match_the_reference() {
        let mut xs: Vec<f32> = (0..20_001).map(|i| (i as f32 - 10_000.0) * 0.0123).collect();
        xs.extend([f32::INFINITY, f32::NEG_INFINITY, f32::NAN, 0.0, -0.0, 1e-30, -1e-30, 100.0, -100.0]);
        let mut ran = 0;
        for isa in [Isa::Scalar, Isa::Wide, Isa::Avx2, Isa::Avx512] {
            if !isa.is_supported() {
                continue;
            }
            ran += 1;
            let mut got = xs.clone();
            silu_inplace_isa(isa, &mut got);
            for (&x, &g) in xs.iter().zip(&got) {
                let r = silu(x);
                if r.is_nan() {
                    assert!(g.is_nan(), "{isa:?} silu({x})");
                } else if r.is_infinite() {
                    assert_eq!(g, r, "{isa:?} silu({x})");
                } else {
                    // Relative, plus an absolute floor for the far tail (x < -88: exp clamped).
                    let tol = (4.0 * f32::EPSILON * r.abs()).max(1e-35);
                    assert!((g - r).abs() <= tol, "{isa:?} silu({x}) = {g}, reference {r}");
                }
            }
        }
        assert!(ran >= 2);
    }

    #[test]
    fn masked_tails_give_the_bits_of_whole_vectors() {
        // A value gets the same bits wherever it sits in the slice (fused epilogues see other
        // column splits than a separate pass).
        let xs: Vec<f32> = (0..40).map(|i| (i as f32 - 20.0) * 0.77).collect();
        for isa in [Isa::Wide, Isa::Avx2, Isa::Avx512] {
            if !isa.is_supported() {
                continue;
            }
            let mut whole = xs.clone();
            silu_inplace_isa(isa, &mut whole);
            for len in 1..xs.len() {
                for start in [0, 1, 5] {
                    let mut part = xs[start..(start + len).min(xs.len())].to_vec();
                    silu_inplace_isa(isa, &mut part);
                    for (j, g) in part.iter().enumerate() {
                        assert_eq!(g.to_bits(), whole[start + j].to_bits(), "{isa:?} len {len}");
                    }
                }
            }
        }
    }
}
