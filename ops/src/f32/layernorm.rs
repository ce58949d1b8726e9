//! Layer normalisation over the last axis.

/// `out[r, j] = (x[r, j] - mean_r) / sqrt(var_r + eps) * gamma[j] + beta[j]` for each of
/// `rows` rows of `c` values.
///
/// Mean and (biased) variance are accumulated in f64 with two passes, so rows of constant
/// values give exactly `beta` and rows of huge finite values (up to f32::MAX) do not overflow.
///
/// # Panics
/// If a slice is shorter than `rows * c` (or `c` for `gamma`/`beta`): planner bugs.
pub fn layer_norm(rows: usize, c: usize, x: &[f32], gamma: &[f32], beta: &[f32], eps: f32, out: &mut [f32]) {
    assert!(x.len() >= rows * c && out.len() >= rows * c, "layer_norm: slice too short");
    assert!(gamma.len() >= c && beta.len() >= c, "layer_norm: parameters too short");
    if c == 0 {
        return;
    }
    for (xr, or) in x[..rows * c].chunks_exact(c).zip(out[..rows * c].chunks_exact_mut(c)) {
        let mean = xr.iter().map(|&v| v as f64).sum::<f64>() / c as f64;
        let var = xr.iter().map(|&v| (v as f64 - mean) * (v as f64 - mean)).sum::<f64>() / c as f64;
        let inv = 1.0 / (var + eps as f64).sqrt();
        for j in 0..c {
            or[j] = (((xr[j] as f64 - mean) * inv) as f32) * gamma[j] + beta[j];
        }
    }
}

/// Lanes of the partial sums of the fast variants.
const LANES: usize = 8;

/// The fast body: the same two-pass f64 statistics, summed in 8 interleaved partial sums (so
/// the loops vectorise), then the normalisation in f32.
#[inline(always)]
#[allow(clippy::needless_range_loop)]
fn layer_norm_lanes(
    rows: usize,
    c: usize,
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
    out: &mut [f32],
) {
    for (xr, or) in x[..rows * c].chunks_exact(c).zip(out[..rows * c].chunks_exact_mut(c)) {
        let mut s = [0.0f64; LANES];
        let mut chunks = xr.chunks_exact(LANES);
        for ch in &mut chunks {
            for l in 0..LANES {
                s[l] += ch[l] as f64;
            }
        }
        let mut sum: f64 = s.iter().sum();
        sum += chunks.remainder().iter().map(|&v| v as f64).sum::<f64>();
        let mean = sum / c as f64;
        let mut q = [0.0f64; LANES];
        let mut chunks = xr.chunks_exact(LANES);
        for ch in &mut chunks {
            for l in 0..LANES {
                let d = ch[l] as f64 - mean;
                q[l] += d * d;
            }
        }
        let mut sq: f64 = q.iter().sum();
        sq += chunks.remainder().iter().map(|&v| (v as f64 - mean) * (v as f64 - mean)).sum::<f64>();
        let inv = (1.0 / (sq / c as f64 + eps as f64).sqrt()) as f32;
        let m = mean as f32;
        for j in 0..c {
            or[j] = (xr[j] - m) * inv * gamma[j] + beta[j];
        }
    }
}

/// AVX2 body: the two-pass f64 statistics with explicit vectors (8 values per step, widened
/// to two 4-lane f64 vectors; the last `c % 8` values added one by one after the vector
/// sums), then `(x - mean) * inv` times `gamma` plus `beta` (one FMA) in f32, the tail values
/// in scalar code with the same operations.
///
/// Why: AMD EPYC (Zen 3), min of 200: 1024 rows of 96 (MobileViT-XS stage 2 tokens) in 47 us,
/// where the auto-vectorised [`layer_norm_lanes`] took 87 us (layer median in a model run);
/// 256 x 120 in 15 us, 64 x 144 in 4.5 us.
///
/// # Safety
/// The CPU must support AVX2 and FMA; `x` and `out` hold `rows * c` values, `g` and `b` `c`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn layer_norm_avx2(rows: usize, c: usize, x: &[f32], g: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
    use std::arch::x86_64::*;
    let full = c / 8;
    let hsum = |v: __m256d| {
        let s = _mm_add_pd(_mm256_castpd256_pd128(v), _mm256_extractf128_pd::<1>(v));
        _mm_cvtsd_f64(_mm_add_sd(s, _mm_unpackhi_pd(s, s)))
    };
    for r in 0..rows {
        let (xr, or) = (&x[r * c..(r + 1) * c], &mut out[r * c..(r + 1) * c]);
        // SAFETY: the vector loops read and write whole 8-value steps below `full * 8 <= c` of
        // row r (xr, or hold c values) and of g and b (c values, checked by the caller).
        unsafe {
            let (xp, op) = (xr.as_ptr(), or.as_mut_ptr());
            let widen = |v: __m256| {
                (_mm256_cvtps_pd(_mm256_castps256_ps128(v)), _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(v)))
            };
            let (mut s0, mut s1) = (_mm256_setzero_pd(), _mm256_setzero_pd());
            for i in 0..full {
                let (lo, hi) = widen(_mm256_loadu_ps(xp.add(8 * i)));
                s0 = _mm256_add_pd(s0, lo);
                s1 = _mm256_add_pd(s1, hi);
            }
            let mut sum = hsum(_mm256_add_pd(s0, s1));
            for &v in &xr[8 * full..] {
                sum += v as f64;
            }
            let mean = sum / c as f64;
            let mv = _mm256_set1_pd(mean);
            let (mut q0, mut q1) = (_mm256_setzero_pd(), _mm256_setzero_pd());
            for i in 0..full {
                let (lo, hi) = widen(_mm256_loadu_ps(xp.add(8 * i)));
                let (d0, d1) = (_mm256_sub_pd(lo, mv), _mm256_sub_pd(hi, mv));
                q0 = _mm256_fmadd_pd(d0, d0, q0);
                q1 = _mm256_fmadd_pd(d1, d1, q1);
            }
            let mut sq = hsum(_mm256_add_pd(q0, q1));
            for &v in &xr[8 * full..] {
                let d = v as f64 - mean;
                sq += d * d;
            }
            let inv_s = (1.0 / (sq / c as f64 + eps as f64).sqrt()) as f32;
            let m_s = mean as f32;
            let (inv, m) = (_mm256_set1_ps(inv_s), _mm256_set1_ps(m_s));
            for i in 0..full {
                let v = _mm256_loadu_ps(xp.add(8 * i));
                let y = _mm256_fmadd_ps(
                    _mm256_mul_ps(_mm256_sub_ps(v, m), inv),
                    _mm256_loadu_ps(g.as_ptr().add(8 * i)),
                    _mm256_loadu_ps(b.as_ptr().add(8 * i)),
                );
                _mm256_storeu_ps(op.add(8 * i), y);
            }
            for j in 8 * full..c {
                or[j] = ((xr[j] - m_s) * inv_s).mul_add(g[j], b[j]);
            }
        }
    }
}

/// AVX-512 body: the same two-pass f64 statistics with explicit vectors (16 values per step,
/// widened to two f64 vectors; masked last step), the normalisation `(x - mean) * inv` times
/// `gamma` plus `beta` (one FMA) in f32.
///
/// Why: on the shared 2-core Xeon (model 167), median of 15 runs of 20, 1024 rows of 96
/// (MobileViT-XS stage 2 tokens) take 33 us against 72 us for the auto-vectorised
/// [`layer_norm_lanes`]; 256 x 120 10.5 against 20.9 us, 64 x 144 2.9 against 5.8 us.
///
/// # Safety
/// The CPU must support AVX-512 F; `x` and `out` hold `rows * c` values, `g` and `b` `c`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn layer_norm_avx512(
    rows: usize,
    c: usize,
    x: &[f32],
    g: &[f32],
    b: &[f32],
    eps: f32,
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    let full = c / 16;
    let tail = c % 16;
    let tmask = ((1u32 << tail) - 1) as u16;
    for r in 0..rows {
        // SAFETY: row r spans x[r * c..(r + 1) * c] and out[r * c..(r + 1) * c] (caller); the
        // loops read whole 16-value steps below c and the masked tail's lanes below c; g and b
        // hold c values.
        unsafe {
            let xp = x.as_ptr().add(r * c);
            let op = out.as_mut_ptr().add(r * c);
            let widen = |v: __m512| {
                (
                    _mm512_cvtps_pd(_mm512_castps512_ps256(v)),
                    _mm512_cvtps_pd(_mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(v)))),
                )
            };
            let (mut s0, mut s1) = (_mm512_setzero_pd(), _mm512_setzero_pd());
            for i in 0..full {
                let (lo, hi) = widen(_mm512_loadu_ps(xp.add(16 * i)));
                s0 = _mm512_add_pd(s0, lo);
                s1 = _mm512_add_pd(s1, hi);
            }
            if tail > 0 {
                let (lo, hi) = widen(_mm512_maskz_loadu_ps(tmask, xp.add(16 * full)));
                s0 = _mm512_add_pd(s0, lo);
                s1 = _mm512_add_pd(s1, hi);
            }
            let mean = _mm512_reduce_add_pd(_mm512_add_pd(s0, s1)) / c as f64;
            let mv = _mm512_set1_pd(mean);
            let (mut q0, mut q1) = (_mm512_setzero_pd(), _mm512_setzero_pd());
            for i in 0..full {
                let (lo, hi) = widen(_mm512_loadu_ps(xp.add(16 * i)));
                let (d0, d1) = (_mm512_sub_pd(lo, mv), _mm512_sub_pd(hi, mv));
                q0 = _mm512_fmadd_pd(d0, d0, q0);
                q1 = _mm512_fmadd_pd(d1, d1, q1);
            }
            if tail > 0 {
                let (lo, hi) = widen(_mm512_maskz_loadu_ps(tmask, xp.add(16 * full)));
                // Masked-off lanes hold 0 - mean: leave them out.
                let (m0, m1) = ((tmask & 0xff) as u8, (tmask >> 8) as u8);
                let (d0, d1) = (_mm512_maskz_sub_pd(m0, lo, mv), _mm512_maskz_sub_pd(m1, hi, mv));
                q0 = _mm512_fmadd_pd(d0, d0, q0);
                q1 = _mm512_fmadd_pd(d1, d1, q1);
            }
            let var = _mm512_reduce_add_pd(_mm512_add_pd(q0, q1)) / c as f64;
            let inv = _mm512_set1_ps((1.0 / (var + eps as f64).sqrt()) as f32);
            let m = _mm512_set1_ps(mean as f32);
            let norm = |v: __m512, gv: __m512, bv: __m512| {
                _mm512_fmadd_ps(_mm512_mul_ps(_mm512_sub_ps(v, m), inv), gv, bv)
            };
            for i in 0..full {
                let y = norm(
                    _mm512_loadu_ps(xp.add(16 * i)),
                    _mm512_loadu_ps(g.as_ptr().add(16 * i)),
                    _mm512_loadu_ps(b.as_ptr().add(16 * i)),
                );
                _mm512_storeu_ps(op.add(16 * i), y);
            }
            if tail > 0 {
                let at = 16 * full;
                let y = norm(
                    _mm512_maskz_loadu_ps(tmask, xp.add(at)),
                    _mm512_maskz_loadu_ps(tmask, g.as_ptr().add(at)),
                    _mm512_maskz_loadu_ps(tmask, b.as_ptr().add(at)),
                );
                _mm512_mask_storeu_ps(op.add(at), tmask, y);
            }
        }
    }
}

/// [`layer_norm`] with the variant for `isa` (capped at what the CPU supports): the same f64
/// statistics summed in another order, the normalisation in f32 (within a few ulp).
///
/// # Panics
/// As [`layer_norm`].
#[allow(clippy::too_many_arguments)]
pub fn layer_norm_isa(
    isa: crate::Isa,
    rows: usize,
    c: usize,
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
    out: &mut [f32],
) {
    use crate::{isa::Level, Isa};
    assert!(x.len() >= rows * c && out.len() >= rows * c, "layer_norm: slice too short");
    assert!(gamma.len() >= c && beta.len() >= c, "layer_norm: parameters too short");
    if c == 0 {
        return;
    }
    match isa.intersect(Isa::detect()).level() {
        Level::Scalar => layer_norm(rows, c, x, gamma, beta, eps, out),
        Level::Wide => layer_norm_lanes(rows, c, x, gamma, beta, eps, out),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Isa::detect() reported AVX2 and FMA.
        Level::Avx2 => unsafe { layer_norm_avx2(rows, c, x, gamma, beta, eps, out) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Isa::detect() reported AVX-512 F with FMA.
        Level::Avx512 => unsafe { layer_norm_avx512(rows, c, x, gamma, beta, eps, out) },
        #[cfg(not(target_arch = "x86_64"))]
        _ => layer_norm_lanes(rows, c, x, gamma, beta, eps, out),
    }
}

#[cfg(test)]
mod tests {
    use super::{layer_norm, layer_norm_isa};

    #[test]
    fn normalises_a_row() {
        let mut out = [0.0; 4];
        layer_norm(1, 4, &[1.0, 2.0, 3.0, 4.0], &[1.0; 4], &[0.0; 4], 0.0, &mut out);
        // mean 2.5, var 1.25
        let s = 1.25f32.sqrt();
        for (o, x) in out.iter().zip([1.0f32, 2.0, 3.0, 4.0]) {
            assert!((o - (x - 2.5) / s).abs() < 1e-6);
        }
    }

    #[test]
    fn constant_and_huge_rows_are_stable() {
        let mut out = [9.0; 3];
        layer_norm(1, 3, &[7.0; 3], &[2.0; 3], &[0.5; 3], 1e-5, &mut out);
        assert_eq!(out, [0.5; 3]);
        let mut out = [0.0; 2];
        layer_norm(1, 2, &[3e38, -3e38], &[1.0; 2], &[0.0; 2], 1e-5, &mut out);
        assert!((out[0] - 1.0).abs() < 1e-6 && (out[1] + 1.0).abs() < 1e-6, "{out:?}");
    }

    #[test]
    fn fast_variants_match_the_reference() {
        use crate::Isa;
        let mut ran = 0;
        for isa in [Isa::Scalar, Isa::Wide, Isa::Avx2, Isa::Avx512] {
            if !isa.is_supported() {
                continue;
            }
            ran += 1;
            for &(rows, c) in &[(1, 1), (3, 7), (5, 8), (4, 9), (16, 64), (7, 96), (2, 240), (1, 1023)] {
                let x: Vec<f32> =
                    (0..rows * c).map(|i| ((i * 7919 % 1000) as f32 - 500.0) * 0.013 + 3.0).collect();
                let g: Vec<f32> = (0..c).map(|j| 0.5 + j as f32 * 0.01).collect();
                let b: Vec<f32> = (0..c).map(|j| j as f32 * -0.003).collect();
                let mut r = vec![f32::NAN; rows * c];
                let mut o = vec![f32::NAN; rows * c];
                layer_norm(rows, c, &x, &g, &b, 1e-5, &mut r);
                layer_norm_isa(isa, rows, c, &x, &g, &b, 1e-5, &mut o);
                for (a, e) in o.iter().zip(&r) {
                    assert!(
                        (a - e).abs() <= 8.0 * f32::EPSILON * e.abs().max(1.0),
                        "{isa:?} {rows}x{c}: {a} vs {e}"
                    );
                }
            }
        }
        assert!(ran >= 2);
    }

    #[test]
    fn fast_variants_keep_constant_and_huge_rows_stable() {
        use crate::Isa;
        for isa in [Isa::Wide, Isa::Avx2, Isa::Avx512] {
            if !isa.is_supported() {
                continue;
            }
            for c in [3, 16, 17, 96, 120] {
                let mut out = vec![9.0; c];
                layer_norm_isa(isa, 1, c, &vec![7.0; c], &vec![2.0; c], &vec![0.5; c], 1e-5, &mut out);
                assert!(out.iter().all(|&v| v == 0.5), "{isa:?} c={c}: {out:?}");
                if c % 2 == 1 {
                    // The fast variants subtract the mean in f32: |x - mean| must stay finite.
                    continue;
                }
                let x: Vec<f32> = (0..c).map(|j| if j % 2 == 0 { 3e38 } else { -3e38 }).collect();
                layer_norm_isa(isa, 1, c, &x, &vec![1.0; c], &vec![0.0; c], 1e-5, &mut out);
                assert!(out.iter().all(|v| v.is_finite() && v.abs() < 1.1), "{isa:?} c={c}: {out:?}");
            }
        }
    }
}
