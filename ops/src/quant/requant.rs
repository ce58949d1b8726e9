//! Fixed-point requantisation: `QuantizeMultiplier` and `MultiplyByQuantizedMultiplier` as
//! TFLite computes them (QUANTIZATION.md §2.1–2.3), plus float quantize/dequantize (§1).
//!
//! A real multiplier `m > 0` becomes `(M, shift)` with `M ∈ [2^30, 2^31)` and
//! `m ≈ M · 2^(shift − 31)`. Applying it to an int32 accumulator uses either TFLite's default
//! double rounding (gemmlowp's saturating rounding doubling high multiply, then a rounding
//! right shift; both round half away from zero) or the single rounding of
//! `TFLITE_SINGLE_ROUNDING` builds (one 64-bit product, round half up).

/// Which `MultiplyByQuantizedMultiplier` a model was quantized for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Rounding {
    /// Stock TFLite CPU builds: two roundings, both half away from zero (§2.2).
    #[default]
    Double,
    /// `TFLITE_SINGLE_ROUNDING` builds: one rounding, half up (§2.3).
    Single,
}

impl Rounding {
    /// The name stored in model metadata (`double` or `single`).
    pub fn name(self) -> &'static str {
        match self {
            Rounding::Double => "double",
            Rounding::Single => "single",
        }
    }

    /// Parses [`Rounding::name`].
    pub fn from_name(s: &str) -> Option<Rounding> {
        match s {
            "double" => Some(Rounding::Double),
            "single" => Some(Rounding::Single),
            _ => None,
        }
    }
}

/// Rounds half away from zero (C `round`), as TFLite's `TfLiteRound`.
#[inline]
pub fn round_half_away(x: f64) -> f64 {
    x.round()
}

/// `QuantizeMultiplier(m)` (§2.1): `(M, shift)` with `m ≈ M · 2^(shift − 31)`.
///
/// `m` must be finite and non-negative (scales are positive); `m == 0` gives `(0, 0)`.
/// With [`Rounding::Single`] the shift is capped at 30 as single-rounding builds do.
pub fn quantize_multiplier(m: f64, rounding: Rounding) -> (i32, i32) {
    if m == 0.0 || !m.is_finite() || m < 0.0 {
        return (0, 0);
    }
    let (q, mut shift) = frexp(m);
    let mut q_fixed = round_half_away(q * (1u64 << 31) as f64) as i64;
    debug_assert!(q_fixed <= 1i64 << 31);
    if q_fixed == 1i64 << 31 {
        q_fixed /= 2;
        shift += 1;
    }
    if shift < -31 {
        shift = 0;
        q_fixed = 0;
    }
    if rounding == Rounding::Single && shift > 30 {
        shift = 30;
        q_fixed = (1i64 << 31) - 1;
    }
    (q_fixed as i32, shift)
}

/// `frexp`: `m = q · 2^e` with `q ∈ [0.5, 1)` for finite positive `m`.
fn frexp(m: f64) -> (f64, i32) {
    let bits = m.to_bits();
    let exp = ((bits >> 52) & 0x7ff) as i32;
    if exp == 0 {
        // Subnormal: scale into the normal range first.
        let (q, e) = frexp(m * (1u64 << 54) as f64);
        return (q, e - 54);
    }
    let e = exp - 1022;
    let q = f64::from_bits((bits & !(0x7ffu64 << 52)) | (1022u64 << 52));
    (q, e)
}

/// gemmlowp `SaturatingRoundingDoublingHighMul(a, b)`: `a · b / 2^31` rounded to nearest
/// (a tie rounds toward +∞: the negative nudge is `1 − 2^30`, then C division truncates),
/// saturating the single overflow case `a == b == i32::MIN`.
#[inline]
pub fn saturating_rounding_doubling_high_mul(a: i32, b: i32) -> i32 {
    if a == i32::MIN && b == i32::MIN {
        return i32::MAX;
    }
    let p = a as i64 * b as i64;
    let nudge = if p >= 0 { 1i64 << 30 } else { 1 - (1i64 << 30) };
    // Rust's `/` truncates toward zero like C's.
    ((p + nudge) / (1i64 << 31)) as i32
}

/// gemmlowp `RoundingDivideByPOT(x, e)` for `0 ≤ e ≤ 31`: `x / 2^e` rounded half away from zero.
#[inline]
pub fn rounding_divide_by_pot(x: i32, e: i32) -> i32 {
    debug_assert!((0..=31).contains(&e));
    let mask = ((1i64 << e) - 1) as i32;
    let rem = x & mask;
    let threshold = (mask >> 1) + i32::from(x < 0);
    (x >> e) + i32::from(rem > threshold)
}

/// `MultiplyByQuantizedMultiplier(x, M, shift)` with double rounding (§2.2).
///
/// `shift ∈ [-31, 30]`. A positive shift multiplies by `2^shift` first, wrapping like the C++
/// code does when that overflows (TFLite never produces such an input: `x · 2^shift` stays in
/// range for accumulators of real layers).
#[inline]
pub fn mbqm_double(x: i32, m: i32, shift: i32) -> i32 {
    let left = shift.max(0);
    let right = (-shift).max(0);
    let x = x.wrapping_mul(1i32.wrapping_shl(left as u32));
    rounding_divide_by_pot(saturating_rounding_doubling_high_mul(x, m), right)
}

/// `MultiplyByQuantizedMultiplier(x, M, shift)` with single rounding (§2.3):
/// `(x · M + 2^(total − 1)) >> total` with `total = 31 − shift`, `shift ∈ [-31, 30]`.
#[inline]
pub fn mbqm_single(x: i32, m: i32, shift: i32) -> i32 {
    let total = 31 - shift;
    let r = (x as i64 * m as i64 + (1i64 << (total - 1))) >> total;
    r.clamp(i32::MIN as i64, i32::MAX as i64) as i32
}

/// Applies `(M, shift)` to an int32 accumulator with the given rounding.
#[inline]
pub fn mbqm(x: i32, m: i32, shift: i32, rounding: Rounding) -> i32 {
    match rounding {
        Rounding::Double => mbqm_double(x, m, shift),
        Rounding::Single => mbqm_single(x, m, shift),
    }
}

/// The reduced 16-bit multiplier of the int64 variant (§2.3, used by 16x8 kernels).
#[inline]
pub fn reduced_multiplier(m: i32) -> i32 {
    if m < 0x7FFF_0000 {
        (m + (1 << 15)) >> 16
    } else {
        0x7FFF
    }
}

/// `MultiplyByQuantizedMultiplier(int64 x, M, shift)` (§2.3): identical in both build modes.
/// `total = 15 − shift`, `r = (x · M' + 2^(total − 1)) >> total` with `M' =
/// reduced_multiplier(M)`, saturated to int32.
#[inline]
pub fn mbqm_i64(x: i64, m: i32, shift: i32) -> i32 {
    let mr = reduced_multiplier(m) as i64;
    let total = 15 - shift;
    let r = if total <= 0 {
        x.saturating_mul(mr).saturating_mul(1i64 << (-total).min(62))
    } else {
        let prod = (x as i128) * (mr as i128) + (1i128 << (total - 1));
        (prod >> total).clamp(i64::MIN as i128, i64::MAX as i128) as i64
    };
    r.clamp(i32::MIN as i64, i32::MAX as i64) as i32
}

/// Scale and zero point of one quantized tensor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QuantParams {
    /// Step between adjacent integer values (positive, finite).
    pub scale: f32,
    /// The integer that represents real 0.
    pub zero_point: i32,
}

impl QuantParams {
    /// Asymmetric int8 parameters for a range (§1): the range is extended to contain 0,
    /// `scale = (max − min) / 255`, `zp = round(−128 − min / scale)` clamped to [-128, 127].
    /// An empty range (all zeros) gets scale 1 (any scale represents it exactly).
    pub fn int8_from_range(min: f32, max: f32) -> QuantParams {
        let (min, max) = (min.min(0.0) as f64, max.max(0.0) as f64);
        let scale = (max - min) / 255.0;
        if !(scale > 0.0 && scale.is_finite()) {
            return QuantParams { scale: 1.0, zero_point: 0 };
        }
        let scale = scale as f32;
        let zp = round_half_away(-128.0 - min / scale as f64).clamp(-128.0, 127.0) as i32;
        QuantParams { scale, zero_point: zp }
    }

    /// Symmetric int16 parameters (§4): `scale = max|x| / 32767`, zero point 0.
    pub fn int16_from_range(min: f32, max: f32) -> QuantParams {
        let a = (min.abs().max(max.abs())) as f64 / 32767.0;
        if !(a > 0.0 && a.is_finite()) {
            return QuantParams { scale: 1.0, zero_point: 0 };
        }
        QuantParams { scale: a as f32, zero_point: 0 }
    }

    /// Symmetric int8 weight scale (§1): `max|w| / 127`; 1 for an all-zero channel.
    pub fn int8_weight_scale(w: &[f32]) -> f32 {
        let a = w.iter().fold(0.0f32, |a, &x| a.max(x.abs()));
        if a > 0.0 {
            (a as f64 / 127.0) as f32
        } else {
            1.0
        }
    }

    /// `clamp(round_half_away(x / scale) + zp, lo, hi)` (TFLite QUANTIZE). NaN maps to `zp`.
    #[inline]
    pub fn quantize(&self, x: f32, lo: i32, hi: i32) -> i32 {
        let v = round_half_away(x as f64 / self.scale as f64);
        if v.is_nan() {
            return self.zero_point.clamp(lo, hi);
        }
        (v.clamp(-((1u64 << 40) as f64), (1u64 << 40) as f64) as i64 + self.zero_point as i64)
            .clamp(lo as i64, hi as i64) as i32
    }

    /// `scale · (q − zp)`.
    #[inline]
    pub fn dequantize(&self, q: i32) -> f32 {
        self.scale * (q - self.zero_point) as f32
    }
}

/// Requantisation of int32 accumulators to an integer output: per output channel (or one for
/// the whole tensor) multiplier and shift, then `+ zp_out`, then the activation clamp.
#[derive(Clone, Debug, PartialEq)]
pub struct Requant {
    /// `M` per channel (length 1 = per tensor).
    pub multiplier: Vec<i32>,
    /// `shift` per channel, same length as `multiplier`.
    pub shift: Vec<i32>,
    /// Output zero point.
    pub zp_out: i32,
    /// Lowest output value (the fused activation's lower clamp).
    pub act_min: i32,
    /// Highest output value.
    pub act_max: i32,
    /// Rounding variant.
    pub rounding: Rounding,
}

impl Requant {
    /// Builds the requantisation for real multipliers `m[c] = s_in · s_w[c] / s_out`.
    pub fn new(real: &[f64], zp_out: i32, act_min: i32, act_max: i32, rounding: Rounding) -> Requant {
        let (multiplier, shift) = real.iter().map(|&m| quantize_multiplier(m, rounding)).unzip();
        Requant { multiplier, shift, zp_out, act_min, act_max, rounding }
    }

    /// Multiplier and shift of channel `c` (channel 0 when per tensor).
    #[inline]
    pub fn channel(&self, c: usize) -> (i32, i32) {
        let i = if self.multiplier.len() == 1 { 0 } else { c };
        (self.multiplier[i], self.shift[i])
    }

    /// The scalar reference: output value for accumulator `acc` of channel `c`. The
    /// `+ zp_out` wraps as the SIMD kernels' 32-bit lanes do (reachable only with artificial
    /// multipliers, never with calibrated scales).
    #[inline]
    pub fn apply(&self, acc: i32, c: usize) -> i32 {
        let (m, s) = self.channel(c);
        mbqm(acc, m, s, self.rounding).wrapping_add(self.zp_out).clamp(self.act_min, self.act_max)
    }

    /// The scalar reference for int64 accumulators (16x8 kernels, §2.3 int64 variant).
    #[inline]
    pub fn apply_i64(&self, acc: i64, c: usize) -> i32 {
        let (m, s) = self.channel(c);
        mbqm_i64(acc, m, s).wrapping_add(self.zp_out).clamp(self.act_min, self.act_max)
    }
}

/// Parameters of a quantized ADD with independent input and output scales (§3, TFLite
/// `add.cc`): each input is shifted left by `left_shift` (20 for int8, 15 for int16), scaled
/// by a multiplier below one, summed, and requantized to the output.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AddParams {
    /// Zero point of input `a`.
    pub zp_a: i32,
    /// Zero point of input `b`.
    pub zp_b: i32,
    /// Output zero point.
    pub zp_out: i32,
    /// Left shift applied to both offset inputs.
    pub left_shift: i32,
    /// `(M, shift)` of `s_a / (2 max(s_a, s_b))`.
    pub mul_a: (i32, i32),
    /// `(M, shift)` of `s_b / (2 max(s_a, s_b))`.
    pub mul_b: (i32, i32),
    /// `(M, shift)` of `2 max(s_a, s_b) / (2^left_shift s_out)`.
    pub mul_out: (i32, i32),
    /// Lowest output value.
    pub act_min: i32,
    /// Highest output value.
    pub act_max: i32,
    /// Rounding variant.
    pub rounding: Rounding,
}

impl AddParams {
    /// Prepares `out = a + b` for the given parameters (TFLite's `PrepareGeneralSubOp` /
    /// add preparation): `left_shift` is 20 for int8 and 15 for int16.
    pub fn new(
        a: QuantParams,
        b: QuantParams,
        out: QuantParams,
        left_shift: i32,
        act_min: i32,
        act_max: i32,
        rounding: Rounding,
    ) -> AddParams {
        let twice_max = 2.0 * (a.scale as f64).max(b.scale as f64);
        let mul_a = quantize_multiplier(a.scale as f64 / twice_max, rounding);
        let mul_b = quantize_multiplier(b.scale as f64 / twice_max, rounding);
        let mul_out =
            quantize_multiplier(twice_max / ((1i64 << left_shift) as f64 * out.scale as f64), rounding);
        AddParams {
            zp_a: a.zero_point,
            zp_b: b.zero_point,
            zp_out: out.zero_point,
            left_shift,
            mul_a,
            mul_b,
            mul_out,
            act_min,
            act_max,
            rounding,
        }
    }

    /// The scalar reference for one element.
    #[inline]
    pub fn apply(&self, qa: i32, qb: i32) -> i32 {
        let a = (qa - self.zp_a) << self.left_shift;
        let b = (qb - self.zp_b) << self.left_shift;
        let a = mbqm(a, self.mul_a.0, self.mul_a.1, self.rounding);
        let b = mbqm(b, self.mul_b.0, self.mul_b.1, self.rounding);
        let s = mbqm(a.wrapping_add(b), self.mul_out.0, self.mul_out.1, self.rounding);
        s.wrapping_add(self.zp_out).clamp(self.act_min, self.act_max)
    }
}

/// Activation clamp bounds in the quantized domain (§2.4) for an output with `q`, over the
/// integer range `[lo, hi]`: ReLU clamps below at `zp`, ReLU6 also above at `zp + round(6 /
/// scale)`. `None` for the activations that are not a clamp ([`crate::Activation::is_clamp`]):
/// the integer kernels have no form of them.
pub fn activation_range(act: crate::Activation, q: QuantParams, lo: i32, hi: i32) -> Option<(i32, i32)> {
    let six = q.zero_point as i64 + round_half_away(6.0 / q.scale as f64) as i64;
    match act {
        crate::Activation::None => Some((lo, hi)),
        crate::Activation::Relu => Some((q.zero_point.max(lo), hi)),
        crate::Activation::Relu6 => Some((q.zero_point.max(lo), six.clamp(lo as i64, hi as i64) as i32)),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantize_multiplier_examples() {
        // 0.5 = 2^30 · 2^(0 − 31)
        assert_eq!(quantize_multiplier(0.5, Rounding::Double), (1 << 30, 0));
        assert_eq!(quantize_multiplier(1.0, Rounding::Double), (1 << 30, 1));
        assert_eq!(quantize_multiplier(0.0, Rounding::Double), (0, 0));
        // A value whose rounded mantissa reaches 2^31 moves to the next exponent.
        let (m, s) = quantize_multiplier(1.0 - 1e-12, Rounding::Double);
        assert_eq!((m, s), (1 << 30, 1));
        assert_eq!(quantize_multiplier(1e-12, Rounding::Double), (0, 0));
        assert_eq!(quantize_multiplier(2f64.powi(40), Rounding::Single), (i32::MAX, 30));
    }

    #[test]
    fn rounding_examples() {
        assert_eq!(rounding_divide_by_pot(5, 1), 3);
        assert_eq!(rounding_divide_by_pot(-5, 1), -3);
        assert_eq!(rounding_divide_by_pot(-4, 1), -2);
        assert_eq!(saturating_rounding_doubling_high_mul(i32::MIN, i32::MIN), i32::MAX);
        // SRDHM alone rounds a tie toward +inf: 5 * 0.5 = 2.5 -> 3, -5 * 0.5 = -2.5 -> -2.
        let (m, s) = quantize_multiplier(0.5, Rounding::Double);
        assert_eq!(mbqm_double(5, m, s), 3);
        assert_eq!(mbqm_double(-5, m, s), -2);
        // With a right shift the final rounding is half away: ±10 * 0.25 = ±2.5 -> ±3.
        let (m, s) = quantize_multiplier(0.25, Rounding::Double);
        assert_eq!(s, -1);
        assert_eq!(mbqm_double(10, m, s), 3);
        assert_eq!(mbqm_double(-10, m, s), -3);
        // Single rounding is half up: -2.5 -> -2.
        assert_eq!(mbqm_single(-10, m, s), -2);
        assert_eq!(mbqm_single(10, m, s), 3);
    }

    #[test]
    fn int8_range_params() {
        let q = QuantParams::int8_from_range(0.0, 6.0);
        assert_eq!(q.zero_point, -128);
        assert!((q.scale - 6.0 / 255.0).abs() < 1e-9);
        let q = QuantParams::int8_from_range(-1.0, 1.0);
        assert_eq!(q.quantize(0.0, -128, 127), q.zero_point);
        assert_eq!(q.quantize(1e9, -128, 127), 127);
        assert_eq!(q.quantize(-1e9, -128, 127), -128);
        assert_eq!(q.quantize(f32::NAN, -128, 127), q.zero_point);
    }
}
