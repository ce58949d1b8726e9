//! The vectorised activations of every ISA level, and the epilogue pass the kernels run on an
//! output block while it is in cache.
//!
//! Each ISA level has one implementation of each [`Activation`]: [`Activation::apply`] at
//! `Scalar`, the per-value functions `*_wide` at `Wide` (portable code on the polynomial `exp`
//! of [`crate::f32::silu`], which LLVM vectorises), and `apply256` / `apply512` at `Avx2` /
//! `Avx512`. SiLU is [`crate::f32::silu`]'s function of each level, unchanged. A fused epilogue
//! and [`apply_inplace_isa`] at the same level give the same bits, and a value gets the same
//! bits whichever lane or masked tail it is in.
//!
//! The clamps (`None`, `Relu`, `Relu6`) are `min(max(x, lo), hi)` at every level, and
//! `HardSwish`, `HardSigmoid`, `HardSigmoidTf` the same `f32` operations as the reference, so
//! every level gives the reference's bits for them. The others use `exp(x)` for `x` clamped to
//! `[-87, 88]`: `n = round(x log2 e)`, `r = x - n ln2` with a two-part `ln2`, the degree-5
//! minimax polynomial of [`crate::f32::silu`]'s `silu256` for `exp(r)` (about 1 ulp), times
//! `2^n` (exact):
//!
//! - `Sigmoid`: `1 / (1 + exp(-x))`; `x < -87` gives `1 / (1 + e^87)` ≈ `1.6e-38` instead of
//!   values below that.
//! - `Tanh`: `x + x³ P(x²)` for `|x| < 0.55` (Taylor series to `x^15`, truncation below `4e-8`
//!   relative), `sign(x) (1 - 2 / (exp(2|x|) + 1))` above.
//! - `Gelu`: `x Φ(x)` with `Φ(-|x|) = erfc(|x| / √2) / 2` from the Numerical Recipes
//!   Chebyshev fit `erfc(z) = t exp(-z² + P(t))`, `t = 1 / (1 + z/2)` (relative error below
//!   `1.2e-7`), `Φ(|x|) = 1 - Φ(-|x|)`; `x` is clamped below at `-14` (`|GELU| < 3e-38` there).
//! - `GeluTanh`: `x / (1 + exp(-2 √(2/π) (x + 0.044715 x³)))`, `x` clamped below at `-14`.
//!
//! Accuracy against [`Activation::apply`] on the sweep of `ops/tests/act.rs` (relative error in
//! units of `f32::EPSILON`, `x >= -3` / `x < -3`; absolute where the reference is below
//! `1e-30`), `Wide` and AVX2 measured (AVX-512 runs the same operations, SiLU excepted):
//!
//! | activation | `Wide` | AVX2 |
//! |---|---|---|
//! | clamps, hard-* | bit-identical | bit-identical |
//! | SiLU | 1.9 / 2.6 eps; `x < -88`: `x / (1 + e^88)` | 2.0 / 2.4 eps; `x < -88`: `-5.3e-37` |
//! | Sigmoid | 1.7 / 2.2 eps, `6.1e-39` | 1.6 / 1.8 eps, `6.1e-39` |
//! | Tanh | 1.0 / 0.5 eps | 1.0 / 0.5 eps |
//! | GELU | 9.5 / 121 eps, `1.1e-35` | 8.0 / 111 eps, `1.1e-35` |
//! | tanh GELU | 7.4 / 75 eps, `5.6e-36` | 6.0 / 89 eps, `7.1e-36` |
//!
//! The larger errors of the GELUs below `x = -3` (where `|GELU(x)| < 0.004`) come from the
//! rounding of `z²` (or of the sigmoid argument) before `exp`. The tolerances the tests assert
//! are in `ops/tests/common` (`act_tolerance`), about 1.3x these.

use crate::isa::Level;
use crate::{Activation, Isa};

/// `exp(x)` at the `Wide` level: [`crate::f32::silu`]'s polynomial (argument clamped to
/// `[-87, 88]`, NaN kept).
#[inline(always)]
fn exp_wide(x: f32) -> f32 {
    crate::f32::silu::exp_poly(x)
}

/// `Wide`-level sigmoid.
#[inline(always)]
pub(crate) fn sigmoid_wide(x: f32) -> f32 {
    1.0 / (1.0 + exp_wide(-x))
}

/// Taylor coefficients of `(tanh(x) - x) / x³` in `x²`, highest first (`x^15` down to `x^3`).
const TANH_TAYLOR: [f32; 7] = [
    -929_569.0 / 638_512_875.0,
    21_844.0 / 6_081_075.0,
    -1_382.0 / 155_925.0,
    62.0 / 2_835.0,
    -17.0 / 315.0,
    2.0 / 15.0,
    -1.0 / 3.0,
];

/// Below this `|x|` tanh is the Taylor polynomial.
const TANH_SMALL: f32 = 0.55;

/// `Wide`-level tanh.
#[inline(always)]
pub(crate) fn tanh_wide(x: f32) -> f32 {
    let a = x.abs();
    let u = x * x;
    let mut q = TANH_TAYLOR[0];
    for c in &TANH_TAYLOR[1..] {
        q = q * u + *c;
    }
    // On |x|, the sign copied last (tanh is odd; -0 stays -0).
    let small = a + (a * u) * q;
    let big = 1.0 - 2.0 / (exp_wide(2.0 * a) + 1.0);
    // Keeps NaN (the comparison is false, and copysign of NaN is NaN).
    (if a < TANH_SMALL { small } else { big }).copysign(x)
}

/// Numerical Recipes `erfcc` coefficients of `P(t)`, highest first (`t^9` down to `t^0`), as
/// published (some digits beyond f32's).
#[allow(clippy::excessive_precision)]
const ERFC_NR: [f32; 10] = [
    0.170_872_77,
    -0.822_152_23,
    1.488_515_87,
    -1.135_203_98,
    0.278_868_07,
    -0.186_288_06,
    0.096_784_18,
    0.374_091_96,
    1.000_023_68,
    -1.265_512_23,
];

/// Lower clamp of the GELU inputs (see the module docs).
const GELU_LO: f32 = -14.0;

/// `Wide`-level exact GELU.
#[inline(always)]
pub(crate) fn gelu_wide(x: f32) -> f32 {
    let xl = if x < GELU_LO { GELU_LO } else { x };
    let z = xl.abs() * std::f32::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + 0.5 * z);
    let mut p = ERFC_NR[0];
    for c in &ERFC_NR[1..] {
        p = p * t + *c;
    }
    let h = 0.5 * (t * exp_wide(p - z * z));
    let phi = if xl >= 0.0 { 1.0 - h } else { h };
    xl * phi
}

/// `2 √(2/π)` and `2 √(2/π) 0.044715`, the tanh-GELU's sigmoid argument coefficients.
#[allow(clippy::excessive_precision)]
const GELU_TANH_A: f32 = 1.595_769_121_6;
const GELU_TANH_B: f32 = 0.071_354_82;

/// `Wide`-level tanh GELU.
#[inline(always)]
pub(crate) fn gelu_tanh_wide(x: f32) -> f32 {
    let xl = if x < GELU_LO { GELU_LO } else { x };
    let v = xl * (GELU_TANH_A + GELU_TANH_B * (xl * xl));
    xl / (1.0 + exp_wide(-v))
}

/// The `Wide` level of `act` on one value.
#[inline(always)]
pub(crate) fn apply_wide(act: Activation, x: f32) -> f32 {
    match act {
        Activation::Silu => crate::f32::silu::silu_wide(x),
        Activation::Sigmoid => sigmoid_wide(x),
        Activation::Tanh => tanh_wide(x),
        Activation::Gelu => gelu_wide(x),
        Activation::GeluTanh => gelu_tanh_wide(x),
        // Clamps and hard-* are plain f32 arithmetic: the reference is already portable.
        a => a.apply(x),
    }
}

/// `Wide`-level epilogue pass on a contiguous run of one row: `x[j] = act(x[j]) * scale[j]`
/// (no multiply without `scale`).
///
/// # Panics
/// If `scale` is shorter than `x`.
#[inline]
pub(crate) fn post_run_wide(act: Activation, scale: Option<&[f32]>, x: &mut [f32]) {
    if !act.is_clamp() {
        match act {
            Activation::Silu => x.iter_mut().for_each(|v| *v = crate::f32::silu::silu_wide(*v)),
            Activation::Sigmoid => x.iter_mut().for_each(|v| *v = sigmoid_wide(*v)),
            Activation::Tanh => x.iter_mut().for_each(|v| *v = tanh_wide(*v)),
            Activation::Gelu => x.iter_mut().for_each(|v| *v = gelu_wide(*v)),
            Activation::GeluTanh => x.iter_mut().for_each(|v| *v = gelu_tanh_wide(*v)),
            a => x.iter_mut().for_each(|v| *v = a.apply(*v)),
        }
    }
    if let Some(s) = scale {
        let s = &s[..x.len()];
        for (v, &m) in x.iter_mut().zip(s) {
            *v *= m;
        }
    }
}

/// The `Wide` level of `act` (and the multiplier) on one `f32x8` of the depthwise kernel.
#[inline]
pub(crate) fn post_wide8(act: Activation, scale: Option<wide::f32x8>, y: wide::f32x8) -> wide::f32x8 {
    let mut y = if act.is_clamp() { y } else { wide::f32x8::new(y.to_array().map(|v| apply_wide(act, v))) };
    if let Some(s) = scale {
        y *= s;
    }
    y
}

/// Replaces every `x` by `act.apply(x)` (the reference).
pub fn apply_inplace(act: Activation, x: &mut [f32]) {
    for v in x.iter_mut() {
        *v = act.apply(*v);
    }
}

/// Replaces every `x` by the activation of `isa`'s level (capped at what the CPU supports):
/// the bits a fused kernel epilogue of that level gives. For SiLU the same bits as
/// [`crate::f32::silu::silu_inplace_isa`].
pub fn apply_inplace_isa(isa: Isa, act: Activation, x: &mut [f32]) {
    match isa.intersect(Isa::detect()).level() {
        Level::Scalar => apply_inplace(act, x),
        // The clamps are exact: the reference's bits at every level.
        Level::Wide if act.is_clamp() => apply_inplace(act, x),
        Level::Wide => post_run_wide(act, None, x),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Isa::detect() reported AVX2 and FMA.
        Level::Avx2 => unsafe { x86::inplace_avx2(act, x) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Isa::detect() reported AVX-512 F.
        Level::Avx512 => unsafe { x86::inplace_avx512(act, x) },
        #[cfg(not(target_arch = "x86_64"))]
        _ if act.is_clamp() => apply_inplace(act, x),
        #[cfg(not(target_arch = "x86_64"))]
        _ => post_run_wide(act, None, x),
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::{post_block256, post_block512};

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{ERFC_NR, GELU_LO, GELU_TANH_A, GELU_TANH_B, TANH_SMALL, TANH_TAYLOR};
    use crate::f32::silu::{silu256, silu512};
    use crate::f32::ymm::{load, store};
    use crate::Activation;
    use std::arch::x86_64::*;

    /// `exp(r)` on `|r| <= ln2 / 2`: the minimax polynomial of `silu256` with `r` for `-r`.
    const EXP_P: [f32; 5] = [0.008_289_291, 0.041_897_822, 0.166_676_52, 0.499_991_5, 0.999_999_7];
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;

    /// AVX2 `exp(x)`, `x` clamped to `[-87, 88]` (NaN kept); see the module docs.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn exp256(x: __m256) -> __m256 {
        // max(lo, x) / min(hi, x) return x when x is NaN.
        let xc = _mm256_min_ps(_mm256_set1_ps(88.0), _mm256_max_ps(_mm256_set1_ps(-87.0), x));
        // 1.5 * 2^23 + 127: the sum's mantissa ends in n + 127 (-126 <= n <= 127).
        let magic = _mm256_set1_ps(12_583_039.0);
        let k = _mm256_fmadd_ps(xc, _mm256_set1_ps(std::f32::consts::LOG2_E), magic);
        let n = _mm256_sub_ps(k, magic);
        let two_n = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_castps_si256(k), 23));
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_HI), xc);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_LO), r);
        let mut p = _mm256_set1_ps(EXP_P[0]);
        for c in &EXP_P[1..] {
            p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(*c));
        }
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.0));
        _mm256_mul_ps(p, two_n)
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn sigmoid256(x: __m256) -> __m256 {
        let one = _mm256_set1_ps(1.0);
        let e = exp256(_mm256_xor_ps(x, _mm256_set1_ps(-0.0)));
        _mm256_div_ps(one, _mm256_add_ps(one, e))
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn tanh256(x: __m256) -> __m256 {
        let sign = _mm256_set1_ps(-0.0);
        let a = _mm256_andnot_ps(sign, x);
        let u = _mm256_mul_ps(x, x);
        let mut q = _mm256_set1_ps(TANH_TAYLOR[0]);
        for c in &TANH_TAYLOR[1..] {
            q = _mm256_fmadd_ps(q, u, _mm256_set1_ps(*c));
        }
        // On |x|, the sign copied last (tanh is odd; -0 stays -0).
        let small = _mm256_fmadd_ps(_mm256_mul_ps(a, u), q, a);
        let one = _mm256_set1_ps(1.0);
        let e = exp256(_mm256_add_ps(a, a));
        let big = _mm256_sub_ps(one, _mm256_div_ps(_mm256_set1_ps(2.0), _mm256_add_ps(e, one)));
        // NaN compares false: the exp branch, which keeps NaN.
        let is_small = _mm256_cmp_ps::<_CMP_LT_OQ>(a, _mm256_set1_ps(TANH_SMALL));
        _mm256_or_ps(_mm256_blendv_ps(big, small, is_small), _mm256_and_ps(sign, x))
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn gelu256(x: __m256) -> __m256 {
        let xl = _mm256_max_ps(_mm256_set1_ps(GELU_LO), x);
        let z = _mm256_mul_ps(
            _mm256_andnot_ps(_mm256_set1_ps(-0.0), xl),
            _mm256_set1_ps(std::f32::consts::FRAC_1_SQRT_2),
        );
        let one = _mm256_set1_ps(1.0);
        let t = _mm256_div_ps(one, _mm256_fmadd_ps(_mm256_set1_ps(0.5), z, one));
        let mut p = _mm256_set1_ps(ERFC_NR[0]);
        for c in &ERFC_NR[1..] {
            p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(*c));
        }
        let h = _mm256_mul_ps(_mm256_set1_ps(0.5), _mm256_mul_ps(t, exp256(_mm256_fnmadd_ps(z, z, p))));
        let pos = _mm256_cmp_ps::<_CMP_GE_OQ>(xl, _mm256_setzero_ps());
        _mm256_mul_ps(xl, _mm256_blendv_ps(h, _mm256_sub_ps(one, h), pos))
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn gelu_tanh256(x: __m256) -> __m256 {
        let xl = _mm256_max_ps(_mm256_set1_ps(GELU_LO), x);
        let v = _mm256_mul_ps(
            xl,
            _mm256_fmadd_ps(_mm256_set1_ps(GELU_TANH_B), _mm256_mul_ps(xl, xl), _mm256_set1_ps(GELU_TANH_A)),
        );
        let e = exp256(_mm256_xor_ps(v, _mm256_set1_ps(-0.0)));
        _mm256_div_ps(xl, _mm256_add_ps(_mm256_set1_ps(1.0), e))
    }

    /// `min(6, max(0, x + 3))`, NaN kept.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn relu6_plus3_256(x: __m256) -> __m256 {
        let y = _mm256_add_ps(x, _mm256_set1_ps(3.0));
        _mm256_min_ps(_mm256_set1_ps(6.0), _mm256_max_ps(_mm256_setzero_ps(), y))
    }

    /// The `Avx2` level of `act` on 8 lanes.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn apply256(act: Activation, x: __m256) -> __m256 {
        match act {
            Activation::None => x,
            // max(lo, x) / min(hi, x) return x when x is NaN, as Activation::apply does.
            Activation::Relu => _mm256_max_ps(_mm256_setzero_ps(), x),
            Activation::Relu6 => _mm256_min_ps(_mm256_set1_ps(6.0), _mm256_max_ps(_mm256_setzero_ps(), x)),
            Activation::Silu => silu256(x),
            Activation::HardSwish => _mm256_div_ps(_mm256_mul_ps(x, relu6_plus3_256(x)), _mm256_set1_ps(6.0)),
            Activation::HardSigmoid => _mm256_div_ps(relu6_plus3_256(x), _mm256_set1_ps(6.0)),
            Activation::HardSigmoidTf => {
                _mm256_mul_ps(relu6_plus3_256(x), _mm256_set1_ps(crate::act::HARD_SIGMOID_TF))
            }
            Activation::Sigmoid => sigmoid256(x),
            Activation::Tanh => tanh256(x),
            Activation::Gelu => gelu256(x),
            Activation::GeluTanh => gelu_tanh256(x),
        }
    }

    /// The epilogue pass of the AVX2 kernels on a block just stored and still in L1: for the
    /// `rows` rows `ldc` values apart from `c` and the `NV` vectors of 8 columns of each (lanes
    /// of `mask[v]`), `y = act(y)` unless `act` is a clamp (applied inline by the kernel), then
    /// `y *= scale[v * 8 + lane]` when `scale` is not null. SiLU without a multiplier is the
    /// loop of the kernels before this pass existed (the same bits). Out of line: inlined, its
    /// constants crowd the registers of the kernel (the GEMM tile spilled its accumulators).
    ///
    /// # Safety
    /// `c` is valid for `rows` rows of `ldc` values, read and written on the lanes of `mask`
    /// (all 8 when `FULL`); `scale`, when not null, is readable on those lanes at `v * 8`; the
    /// CPU supports AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    #[inline(never)]
    pub(crate) unsafe fn post_block256<const NV: usize, const FULL: bool>(
        act: Activation,
        scale: *const f32,
        c: *mut f32,
        ldc: usize,
        rows: usize,
        mask: &[__m256i; NV],
    ) {
        // SAFETY (whole body): forwarded to the caller; masked-off lanes are not accessed.
        unsafe {
            if scale.is_null() {
                if act == Activation::Silu {
                    for i in 0..rows {
                        for (v, &mk) in mask.iter().enumerate() {
                            let p = c.add(i * ldc + v * 8);
                            store::<FULL>(p, mk, silu256(load::<FULL>(p, mk)));
                        }
                    }
                } else if !act.is_clamp() {
                    for i in 0..rows {
                        for (v, &mk) in mask.iter().enumerate() {
                            let p = c.add(i * ldc + v * 8);
                            store::<FULL>(p, mk, apply256(act, load::<FULL>(p, mk)));
                        }
                    }
                }
                return;
            }
            let mut sv = [_mm256_setzero_ps(); NV];
            for (v, x) in sv.iter_mut().enumerate() {
                *x = load::<FULL>(scale.add(v * 8), mask[v]);
            }
            let act = if act.is_clamp() { Activation::None } else { act };
            for i in 0..rows {
                for (v, &mk) in mask.iter().enumerate() {
                    let p = c.add(i * ldc + v * 8);
                    store::<FULL>(p, mk, _mm256_mul_ps(apply256(act, load::<FULL>(p, mk)), sv[v]));
                }
            }
        }
    }

    /// AVX2 in-place pass: 8 lanes per step, the masked last step through the same function.
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn inplace_avx2(act: Activation, x: &mut [f32]) {
        let mut chunks = x.chunks_exact_mut(8);
        for c in &mut chunks {
            // SAFETY: c holds exactly 8 floats.
            unsafe { _mm256_storeu_ps(c.as_mut_ptr(), apply256(act, _mm256_loadu_ps(c.as_ptr()))) };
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
                _mm256_maskstore_ps(rest.as_mut_ptr(), mask, apply256(act, v));
            }
        }
    }

    /// AVX-512 `exp(x)`: [`exp256`]'s operations in 16 lanes (`2^n` by `vscalefps`).
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn exp512(x: __m512) -> __m512 {
        let xc = _mm512_min_ps(_mm512_set1_ps(88.0), _mm512_max_ps(_mm512_set1_ps(-87.0), x));
        let magic = _mm512_set1_ps(12_582_912.0);
        let n = _mm512_sub_ps(_mm512_fmadd_ps(xc, _mm512_set1_ps(std::f32::consts::LOG2_E), magic), magic);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_HI), xc);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_LO), r);
        let mut p = _mm512_set1_ps(EXP_P[0]);
        for c in &EXP_P[1..] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(*c));
        }
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0));
        _mm512_scalef_ps(p, n)
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn neg512(x: __m512) -> __m512 {
        _mm512_castsi512_ps(_mm512_xor_si512(_mm512_castps_si512(x), _mm512_set1_epi32(i32::MIN)))
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn abs512(x: __m512) -> __m512 {
        _mm512_castsi512_ps(_mm512_and_si512(_mm512_castps_si512(x), _mm512_set1_epi32(i32::MAX)))
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn sigmoid512(x: __m512) -> __m512 {
        let one = _mm512_set1_ps(1.0);
        _mm512_div_ps(one, _mm512_add_ps(one, exp512(neg512(x))))
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn tanh512(x: __m512) -> __m512 {
        let a = abs512(x);
        let u = _mm512_mul_ps(x, x);
        let mut q = _mm512_set1_ps(TANH_TAYLOR[0]);
        for c in &TANH_TAYLOR[1..] {
            q = _mm512_fmadd_ps(q, u, _mm512_set1_ps(*c));
        }
        let small = _mm512_fmadd_ps(_mm512_mul_ps(a, u), q, a);
        let one = _mm512_set1_ps(1.0);
        let e = exp512(_mm512_add_ps(a, a));
        let big = _mm512_sub_ps(one, _mm512_div_ps(_mm512_set1_ps(2.0), _mm512_add_ps(e, one)));
        let is_small = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(a, _mm512_set1_ps(TANH_SMALL));
        let y = _mm512_castps_si512(_mm512_mask_blend_ps(is_small, big, small));
        let sign = _mm512_and_si512(_mm512_castps_si512(x), _mm512_set1_epi32(i32::MIN));
        _mm512_castsi512_ps(_mm512_or_si512(y, sign))
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn gelu512(x: __m512) -> __m512 {
        let xl = _mm512_max_ps(_mm512_set1_ps(GELU_LO), x);
        let z = _mm512_mul_ps(abs512(xl), _mm512_set1_ps(std::f32::consts::FRAC_1_SQRT_2));
        let one = _mm512_set1_ps(1.0);
        let t = _mm512_div_ps(one, _mm512_fmadd_ps(_mm512_set1_ps(0.5), z, one));
        let mut p = _mm512_set1_ps(ERFC_NR[0]);
        for c in &ERFC_NR[1..] {
            p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(*c));
        }
        let h = _mm512_mul_ps(_mm512_set1_ps(0.5), _mm512_mul_ps(t, exp512(_mm512_fnmadd_ps(z, z, p))));
        let pos = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(xl, _mm512_setzero_ps());
        _mm512_mul_ps(xl, _mm512_mask_blend_ps(pos, h, _mm512_sub_ps(one, h)))
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn gelu_tanh512(x: __m512) -> __m512 {
        let xl = _mm512_max_ps(_mm512_set1_ps(GELU_LO), x);
        let v = _mm512_mul_ps(
            xl,
            _mm512_fmadd_ps(_mm512_set1_ps(GELU_TANH_B), _mm512_mul_ps(xl, xl), _mm512_set1_ps(GELU_TANH_A)),
        );
        _mm512_div_ps(xl, _mm512_add_ps(_mm512_set1_ps(1.0), exp512(neg512(v))))
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn relu6_plus3_512(x: __m512) -> __m512 {
        let y = _mm512_add_ps(x, _mm512_set1_ps(3.0));
        _mm512_min_ps(_mm512_set1_ps(6.0), _mm512_max_ps(_mm512_setzero_ps(), y))
    }

    /// The `Avx512` level of `act` on 16 lanes.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn apply512(act: Activation, x: __m512) -> __m512 {
        match act {
            Activation::None => x,
            Activation::Relu => _mm512_max_ps(_mm512_setzero_ps(), x),
            Activation::Relu6 => _mm512_min_ps(_mm512_set1_ps(6.0), _mm512_max_ps(_mm512_setzero_ps(), x)),
            Activation::Silu => silu512(x),
            Activation::HardSwish => _mm512_div_ps(_mm512_mul_ps(x, relu6_plus3_512(x)), _mm512_set1_ps(6.0)),
            Activation::HardSigmoid => _mm512_div_ps(relu6_plus3_512(x), _mm512_set1_ps(6.0)),
            Activation::HardSigmoidTf => {
                _mm512_mul_ps(relu6_plus3_512(x), _mm512_set1_ps(crate::act::HARD_SIGMOID_TF))
            }
            Activation::Sigmoid => sigmoid512(x),
            Activation::Tanh => tanh512(x),
            Activation::Gelu => gelu512(x),
            Activation::GeluTanh => gelu_tanh512(x),
        }
    }

    /// [`post_block256`] for the AVX-512 kernels (16 lanes per vector, `u16` lane masks).
    ///
    /// # Safety
    /// `c` is valid for `rows` rows of `ldc` values, read and written on the lanes of `mask`;
    /// `scale`, when not null, is readable on those lanes at `v * 16`; the CPU supports
    /// AVX-512F.
    #[target_feature(enable = "avx512f")]
    #[inline(never)]
    pub(crate) unsafe fn post_block512<const NV: usize>(
        act: Activation,
        scale: *const f32,
        c: *mut f32,
        ldc: usize,
        rows: usize,
        mask: &[u16; NV],
    ) {
        // SAFETY (whole body): forwarded to the caller; masked-off lanes are not accessed.
        unsafe {
            if scale.is_null() {
                if act == Activation::Silu {
                    for i in 0..rows {
                        for (v, &mk) in mask.iter().enumerate() {
                            let p = c.add(i * ldc + v * 16);
                            _mm512_mask_storeu_ps(p, mk, silu512(_mm512_maskz_loadu_ps(mk, p)));
                        }
                    }
                } else if !act.is_clamp() {
                    for i in 0..rows {
                        for (v, &mk) in mask.iter().enumerate() {
                            let p = c.add(i * ldc + v * 16);
                            _mm512_mask_storeu_ps(p, mk, apply512(act, _mm512_maskz_loadu_ps(mk, p)));
                        }
                    }
                }
                return;
            }
            let mut sv = [_mm512_setzero_ps(); NV];
            for (v, x) in sv.iter_mut().enumerate() {
                *x = _mm512_maskz_loadu_ps(mask[v], scale.add(v * 16));
            }
            let act = if act.is_clamp() { Activation::None } else { act };
            for i in 0..rows {
                for (v, &mk) in mask.iter().enumerate() {
                    let p = c.add(i * ldc + v * 16);
                    let y = apply512(act, _mm512_maskz_loadu_ps(mk, p));
                    _mm512_mask_storeu_ps(p, mk, _mm512_mul_ps(y, sv[v]));
                }
            }
        }
    }

    /// AVX-512 in-place pass: 16 lanes per step, the masked last step through the same function.
    ///
    /// # Safety
    /// The CPU must support AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn inplace_avx512(act: Activation, x: &mut [f32]) {
        let mut chunks = x.chunks_exact_mut(16);
        for c in &mut chunks {
            // SAFETY: c holds exactly 16 floats.
            unsafe { _mm512_storeu_ps(c.as_mut_ptr(), apply512(act, _mm512_loadu_ps(c.as_ptr()))) };
        }
        let rest = chunks.into_remainder();
        if !rest.is_empty() {
            let mask = ((1u32 << rest.len()) - 1) as u16;
            // SAFETY: the mask enables exactly rest.len() lanes; masked-off lanes are not accessed.
            unsafe {
                let v = _mm512_maskz_loadu_ps(mask, rest.as_ptr());
                _mm512_mask_storeu_ps(rest.as_mut_ptr(), mask, apply512(act, v));
            }
        }
    }
}

/// The pass a kernel runs after its inline clamp stage, when there is one: the non-clamp
/// activation (`act` is then applied whole; a clamp `act` was applied inline) and the
/// per-channel multiplier.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Post<'a> {
    /// The epilogue's activation.
    pub(crate) act: Activation,
    /// The multiplier, indexed by channel.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))] // read by the x86 kernels
    pub(crate) scale: Option<&'a [f32]>,
}

impl<'a> Post<'a> {
    /// The pass of an epilogue with `act` and `scale`, or `None` when the inline clamp is all.
    pub(crate) fn new(act: Activation, scale: Option<&'a [f32]>) -> Option<Post<'a>> {
        (!act.is_clamp() || scale.is_some()).then_some(Post { act, scale })
    }

    /// `scale[at..]` as a pointer, null without a multiplier.
    ///
    /// # Panics
    /// If `at` is past the multiplier's end.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))] // used by the x86 kernels
    pub(crate) fn scale_at(&self, at: usize) -> *const f32 {
        self.scale.map_or(std::ptr::null(), |s| s[at..].as_ptr())
    }
}
