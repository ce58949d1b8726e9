//! Element-wise int8 / int16 ADD and MUL (TFLite `ADD` and `MUL`, QUANTIZATION.md §3).
//!
//! ADD uses [`AddParams`] (independent scales: both inputs shifted left, rescaled, summed and
//! requantised); MUL uses [`MulParams`] (`m = s_a · s_b / s_out`). The int8 forms run an
//! AVX-512 loop with the vectorised requantisation when the CPU has AVX-512 (`*_isa` takes an
//! [`Isa`] cap for tests and benches), bit-identical to the scalar `apply`.

use crate::quant::requant::{mbqm, quantize_multiplier};
use crate::quant::{AddParams, QuantParams, Rounding};
use crate::Isa;

#[cfg(target_arch = "x86_64")]
use crate::quant::dwconv::vreq::Req512;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn shifts_ok(m: &[(i32, i32)]) -> bool {
    m.iter().all(|&(_, s)| (-31..=30).contains(&s))
}

/// `out[i] = p.apply(a[i], b[i])` for int8 tensors of the same shape.
///
/// # Panics
/// If the lengths differ or `p`'s activation range is not inside int8.
pub fn qadd(a: &[i8], b: &[i8], out: &mut [i8], p: &AddParams) {
    qadd_isa(Isa::detect(), a, b, out, p)
}

/// [`qadd`] with the SIMD level capped at `isa`.
///
/// # Panics
/// As [`qadd`].
pub fn qadd_isa(isa: Isa, a: &[i8], b: &[i8], out: &mut [i8], p: &AddParams) {
    assert!(a.len() == out.len() && b.len() == out.len(), "qadd: length mismatch");
    assert!(
        -128 <= p.act_min && p.act_min <= p.act_max && p.act_max <= 127,
        "qadd: activation range outside int8"
    );
    #[cfg(target_arch = "x86_64")]
    if isa >= Isa::Avx512
        && Isa::Avx512.is_supported()
        && shifts_ok(&[p.mul_a, p.mul_b, p.mul_out])
        && (0..=20).contains(&p.left_shift)
        && (-128..=127).contains(&p.zp_a)
        && (-128..=127).contains(&p.zp_b)
    {
        // SAFETY: AVX-512 is supported; lengths and parameter ranges were checked.
        return unsafe { qadd_avx512(a, b, out, p) };
    }
    let _ = isa;
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = p.apply(x as i32, y as i32) as i8;
    }
}

/// # Safety
/// The CPU supports AVX-512 F/BW/VL; lengths agree; shifts in `[-31, 30]`, `left_shift` in
/// `0..=20`, input zero points inside int8 (so the shifted inputs fit int32).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
unsafe fn qadd_avx512(a: &[i8], b: &[i8], out: &mut [i8], p: &AddParams) {
    // SAFETY: AVX-512 is supported (caller).
    let (ra, rb, ro) = unsafe {
        (
            Req512::scalar(p.mul_a.0, p.mul_a.1, 0, i32::MIN, i32::MAX, p.rounding),
            Req512::scalar(p.mul_b.0, p.mul_b.1, 0, i32::MIN, i32::MAX, p.rounding),
            Req512::scalar(p.mul_out.0, p.mul_out.1, p.zp_out, p.act_min, p.act_max, p.rounding),
        )
    };
    let fast = ra.fast && rb.fast && ro.fast;
    let (za, zb) = (_mm512_set1_epi32(p.zp_a), _mm512_set1_epi32(p.zp_b));
    let ls = _mm512_set1_epi32(p.left_shift);
    let n = out.len();
    let mut i = 0;
    while i < n {
        let m = if n - i >= 16 { 0xffff } else { ((1u32 << (n - i)) - 1) as u16 };
        // SAFETY: lanes of m are inside a, b and out.
        unsafe {
            let x = _mm512_cvtepi8_epi32(_mm_maskz_loadu_epi8(m, a.as_ptr().add(i)));
            let y = _mm512_cvtepi8_epi32(_mm_maskz_loadu_epi8(m, b.as_ptr().add(i)));
            let x = _mm512_sllv_epi32(_mm512_sub_epi32(x, za), ls);
            let y = _mm512_sllv_epi32(_mm512_sub_epi32(y, zb), ls);
            let q = if fast {
                ro.apply_fast(_mm512_add_epi32(ra.apply_fast(x), rb.apply_fast(y)))
            } else {
                ro.apply(_mm512_add_epi32(ra.apply(x), rb.apply(y)))
            };
            _mm_mask_storeu_epi8(out.as_mut_ptr().add(i), m, _mm512_cvtepi32_epi8(q));
        }
        i += 16;
    }
}

/// `out[i] = p.apply(a[i], b[i])` for int16 tensors (`left_shift` 15, zero points 0; scalar).
///
/// # Panics
/// If the lengths differ or `p`'s activation range is not inside int16.
pub fn qadd_i16(a: &[i16], b: &[i16], out: &mut [i16], p: &AddParams) {
    assert!(a.len() == out.len() && b.len() == out.len(), "qadd_i16: length mismatch");
    assert!(
        -32768 <= p.act_min && p.act_min <= p.act_max && p.act_max <= 32767,
        "qadd_i16: activation range outside int16"
    );
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = p.apply(x as i32, y as i32) as i16;
    }
}

/// Parameters of a quantized MUL (§3): `q = clamp(MBQM((qa − zp_a)(qb − zp_b), M, shift) +
/// zp_out, act_min, act_max)` with `(M, shift)` of `m = s_a · s_b / s_out` (in f64, as TFLite
/// `PrepareGeneralSubOp`-style MUL preparation computes it).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MulParams {
    /// Zero point of input `a`.
    pub zp_a: i32,
    /// Zero point of input `b`.
    pub zp_b: i32,
    /// Output zero point.
    pub zp_out: i32,
    /// `(M, shift)` of `s_a · s_b / s_out`.
    pub mul: (i32, i32),
    /// Lowest output value.
    pub act_min: i32,
    /// Highest output value.
    pub act_max: i32,
    /// Rounding variant.
    pub rounding: Rounding,
}

impl MulParams {
    /// Prepares `out = a · b`.
    pub fn new(
        a: QuantParams,
        b: QuantParams,
        out: QuantParams,
        act_min: i32,
        act_max: i32,
        rounding: Rounding,
    ) -> MulParams {
        let m = a.scale as f64 * b.scale as f64 / out.scale as f64;
        MulParams {
            zp_a: a.zero_point,
            zp_b: b.zero_point,
            zp_out: out.zero_point,
            mul: quantize_multiplier(m, rounding),
            act_min,
            act_max,
            rounding,
        }
    }

    /// The scalar reference for one element (`+ zp_out` wraps, as the C++ does in practice, for
    /// multipliers so large that `MBQM` nears the int32 limits; no real layer gets there).
    #[inline]
    pub fn apply(&self, qa: i32, qb: i32) -> i32 {
        let p = (qa - self.zp_a) * (qb - self.zp_b);
        mbqm(p, self.mul.0, self.mul.1, self.rounding)
            .wrapping_add(self.zp_out)
            .clamp(self.act_min, self.act_max)
    }
}

/// `out[i] = p.apply(a[i], b[i])` for int8 tensors of the same shape.
///
/// # Panics
/// If the lengths differ or `p`'s activation range is not inside int8.
pub fn qmul(a: &[i8], b: &[i8], out: &mut [i8], p: &MulParams) {
    qmul_isa(Isa::detect(), a, b, out, p)
}

/// [`qmul`] with the SIMD level capped at `isa`.
///
/// # Panics
/// As [`qmul`].
pub fn qmul_isa(isa: Isa, a: &[i8], b: &[i8], out: &mut [i8], p: &MulParams) {
    assert!(a.len() == out.len() && b.len() == out.len(), "qmul: length mismatch");
    qmul_rows_isa(isa, 1, out.len(), a, b, out, p, false)
}

/// SE gating: `x` is `rows` rows of `c` values (one image `[hw, c]`), `gate` holds `c`
/// values; `out[r · c + j] = p.apply(x[r · c + j], gate[j])`.
///
/// # Panics
/// If the lengths do not match or `p`'s activation range is not inside int8.
pub fn qmul_rows(rows: usize, c: usize, x: &[i8], gate: &[i8], out: &mut [i8], p: &MulParams) {
    assert!(x.len() == rows * c && out.len() == rows * c && gate.len() == c, "qmul_rows: length mismatch");
    qmul_rows_isa(Isa::detect(), rows, c, x, gate, out, p, true)
}

#[allow(clippy::too_many_arguments)]
fn qmul_rows_isa(
    isa: Isa,
    rows: usize,
    c: usize,
    x: &[i8],
    g: &[i8],
    out: &mut [i8],
    p: &MulParams,
    _broadcast: bool,
) {
    assert!(
        -128 <= p.act_min && p.act_min <= p.act_max && p.act_max <= 127,
        "qmul: activation range outside int8"
    );
    #[cfg(target_arch = "x86_64")]
    if isa >= Isa::Avx512
        && Isa::Avx512.is_supported()
        && shifts_ok(&[p.mul])
        && (-128..=127).contains(&p.zp_a)
        && (-128..=127).contains(&p.zp_b)
    {
        for r in 0..rows {
            let gr = if _broadcast { g } else { &g[r * c..(r + 1) * c] };
            // SAFETY: AVX-512 is supported; each slice has c values; parameters checked.
            unsafe { qmul_avx512(&x[r * c..(r + 1) * c], gr, &mut out[r * c..(r + 1) * c], p) };
        }
        return;
    }
    let _ = isa;
    for r in 0..rows {
        for j in 0..c {
            let gv = if _broadcast { g[j] } else { g[r * c + j] };
            out[r * c + j] = p.apply(x[r * c + j] as i32, gv as i32) as i8;
        }
    }
}

/// # Safety
/// The CPU supports AVX-512 F/BW/VL; equal lengths; shift in `[-31, 30]`; zero points in int8.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
unsafe fn qmul_avx512(a: &[i8], b: &[i8], out: &mut [i8], p: &MulParams) {
    // SAFETY: AVX-512 is supported (caller).
    let r = unsafe { Req512::scalar(p.mul.0, p.mul.1, p.zp_out, p.act_min, p.act_max, p.rounding) };
    let (za, zb) = (_mm512_set1_epi32(p.zp_a), _mm512_set1_epi32(p.zp_b));
    let n = out.len();
    let mut i = 0;
    while i < n {
        let m = if n - i >= 16 { 0xffff } else { ((1u32 << (n - i)) - 1) as u16 };
        // SAFETY: lanes of m are inside a, b and out.
        unsafe {
            let x = _mm512_sub_epi32(_mm512_cvtepi8_epi32(_mm_maskz_loadu_epi8(m, a.as_ptr().add(i))), za);
            let y = _mm512_sub_epi32(_mm512_cvtepi8_epi32(_mm_maskz_loadu_epi8(m, b.as_ptr().add(i))), zb);
            let prod = _mm512_mullo_epi32(x, y);
            let q = if r.fast { r.apply_fast(prod) } else { r.apply(prod) };
            _mm_mask_storeu_epi8(out.as_mut_ptr().add(i), m, _mm512_cvtepi32_epi8(q));
        }
        i += 16;
    }
}
