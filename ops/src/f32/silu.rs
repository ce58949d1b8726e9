//! SiLU (swish): `x * sigmoid(x)`.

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
fn exp_poly(x: f32) -> f32 {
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

/// SiLU with the polynomial `exp`: `x / (1 + exp(-x))`; NaN propagates (the clamp keeps
/// NaN), infinities give `+inf` and `-0`.
#[inline(always)]
fn silu_poly(x: f32) -> f32 {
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
        *v = silu_poly(*v);
    }
}

/// AVX2 body: 8 lanes per step, polynomial `exp`, exact division.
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
        let v = _mm256_loadu_ps(c.as_ptr());
        let t = _mm256_min_ps(
            _mm256_max_ps(_mm256_sub_ps(_mm256_setzero_ps(), v), _mm256_set1_ps(-87.0)),
            _mm256_set1_ps(88.0),
        );
        let magic = _mm256_set1_ps(12_582_912.0);
        let k = _mm256_fmadd_ps(t, _mm256_set1_ps(std::f32::consts::LOG2_E), magic);
        let nf = _mm256_sub_ps(k, magic);
        let ni = _mm256_sub_epi32(_mm256_castps_si256(k), _mm256_castps_si256(magic));
        let r = _mm256_fnmadd_ps(nf, _mm256_set1_ps(0.693_145_75), t);
        let r = _mm256_fnmadd_ps(nf, _mm256_set1_ps(1.428_606_8e-6), r);
        let mut p = _mm256_set1_ps(1.0 / 720.0);
        for coef in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
            p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(coef));
        }
        let e = _mm256_mul_ps(
            p,
            _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(ni, _mm256_set1_epi32(127)), 23)),
        );
        let y = _mm256_div_ps(v, _mm256_add_ps(_mm256_set1_ps(1.0), e));
        // x = -inf: -inf / finite; SiLU(-inf) is -0.
        let neg_inf = _mm256_cmp_ps::<_CMP_EQ_OQ>(v, _mm256_set1_ps(f32::NEG_INFINITY));
        let y = _mm256_blendv_ps(y, _mm256_set1_ps(-0.0), neg_inf);
        _mm256_storeu_ps(c.as_mut_ptr(), y);
    }
    silu_blocked(chunks.into_remainder());
}

/// AVX-512 body: 16 lanes per step, polynomial `exp`, exact division.
///
/// # Safety
/// The CPU must support AVX-512 F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn silu_avx512(x: &mut [f32]) {
    use std::arch::x86_64::*;
    let mut chunks = x.chunks_exact_mut(16);
    for c in &mut chunks {
        // SAFETY: c holds exactly 16 floats.
        let v = _mm512_loadu_ps(c.as_ptr());
        let t = _mm512_min_ps(
            _mm512_max_ps(_mm512_sub_ps(_mm512_setzero_ps(), v), _mm512_set1_ps(-87.0)),
            _mm512_set1_ps(88.0),
        );
        let magic = _mm512_set1_ps(12_582_912.0);
        let k = _mm512_fmadd_ps(t, _mm512_set1_ps(std::f32::consts::LOG2_E), magic);
        let nf = _mm512_sub_ps(k, magic);
        let ni = _mm512_sub_epi32(_mm512_castps_si512(k), _mm512_castps_si512(magic));
        let r = _mm512_fnmadd_ps(nf, _mm512_set1_ps(0.693_145_75), t);
        let r = _mm512_fnmadd_ps(nf, _mm512_set1_ps(1.428_606_8e-6), r);
        let mut p = _mm512_set1_ps(1.0 / 720.0);
        for coef in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(coef));
        }
        let e = _mm512_mul_ps(
            p,
            _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_add_epi32(ni, _mm512_set1_epi32(127)), 23)),
        );
        let y = _mm512_div_ps(v, _mm512_add_ps(_mm512_set1_ps(1.0), e));
        let neg_inf = _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(v, _mm512_set1_ps(f32::NEG_INFINITY));
        let y = _mm512_mask_mov_ps(y, neg_inf, _mm512_set1_ps(-0.0));
        _mm512_storeu_ps(c.as_mut_ptr(), y);
    }
    silu_blocked(chunks.into_remainder());
}

/// [`silu_inplace`] with the variant for `isa` (capped at what the CPU supports); above
/// `Scalar` the polynomial `exp` is used (within a few ulp of the reference).
pub fn silu_inplace_isa(isa: Isa, x: &mut [f32]) {
    match isa.min(Isa::detect()) {
        Isa::Scalar => silu_inplace(x),
        Isa::Wide => silu_blocked(x),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Isa::detect() reported AVX2 and FMA.
        Isa::Avx2 => unsafe { silu_avx2(x) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Isa::detect() reported AVX-512 F with FMA.
        Isa::Avx512 => unsafe { silu_avx512(x) },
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
}
