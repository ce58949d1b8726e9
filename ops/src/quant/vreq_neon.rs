//! Exact requantisation on NEON (aarch64), shared by the int8 kernels: [`Mq`] is
//! `MultiplyByQuantizedMultiplier` (both roundings) on 4 int32 lanes, [`AddK`] the quantized
//! ADD of [`AddParams::apply`], bit for bit.
//!
//! Double rounding: `sqrdmulh` is gemmlowp's `SaturatingRoundingDoublingHighMul` exactly
//! (`(2ab + 2^31) >> 32` equals its nudge-then-truncate form, and it saturates `i32::MIN²`);
//! `RoundingDivideByPOT(x, e)` (half away from zero) is `srshl` by `−e` (half up) after adding
//! `−1` to negative `x` when `e > 0` (saturating, which only `i32::MIN` reaches and where the
//! result is exact anyway). Single rounding: `smull` to int64, `srshl` by `−(31 − shift)` (the
//! rounding add happens at full precision), saturating narrow.

use crate::quant::{AddParams, Rounding};
use std::arch::aarch64::*;

/// `MultiplyByQuantizedMultiplier` on 4 lanes with per-lane constants.
#[derive(Clone, Copy)]
pub(crate) struct Mq {
    m: int32x4_t,
    /// Double rounding: the left shift `max(shift, 0)` and `−max(−shift, 0)`; single rounding:
    /// `−(31 − shift)` for the low and high lane pairs (in `lo`, `hi`).
    left: int32x4_t,
    right: int32x4_t,
    lo: int64x2_t,
    hi: int64x2_t,
    single: bool,
}

impl Mq {
    /// Constants for the 4 `(multiplier, shift)` pairs.
    pub(crate) fn new(ms: [(i32, i32); 4], rounding: Rounding) -> Mq {
        let m: [i32; 4] = ms.map(|(m, _)| m);
        let left: [i32; 4] = ms.map(|(_, s)| s.max(0));
        let right: [i32; 4] = ms.map(|(_, s)| -(-s).max(0));
        let total: [i64; 4] = ms.map(|(_, s)| -(31 - s as i64));
        // SAFETY: loads from local arrays of the right length; NEON is baseline.
        unsafe {
            Mq {
                m: vld1q_s32(m.as_ptr()),
                left: vld1q_s32(left.as_ptr()),
                right: vld1q_s32(right.as_ptr()),
                lo: vld1q_s64(total.as_ptr()),
                hi: vld1q_s64(total.as_ptr().add(2)),
                single: rounding == Rounding::Single,
            }
        }
    }

    /// `mbqm(x, m, shift, rounding)` lane by lane (see the module docs).
    #[inline(always)]
    pub(crate) fn apply(&self, x: int32x4_t) -> int32x4_t {
        // SAFETY: register-only NEON operations.
        unsafe {
            if self.single {
                let lo = vrshlq_s64(vmull_s32(vget_low_s32(x), vget_low_s32(self.m)), self.lo);
                let hi = vrshlq_s64(vmull_high_s32(x, self.m), self.hi);
                vcombine_s32(vqmovn_s64(lo), vqmovn_s64(hi))
            } else {
                let x = vqrdmulhq_s32(vshlq_s32(x, self.left), self.m);
                let fixup = vshrq_n_s32::<31>(vandq_s32(x, self.right));
                vrshlq_s32(vqaddq_s32(x, fixup), self.right)
            }
        }
    }
}

/// The fused ADD's constants ([`AddParams::apply`] on 4 lanes).
pub(crate) struct AddK {
    zp_a: int32x4_t,
    zp_b: int32x4_t,
    left: int32x4_t,
    a: Mq,
    b: Mq,
    out: Mq,
    zp_out: int32x4_t,
    lo: int32x4_t,
    hi: int32x4_t,
}

impl AddK {
    /// Constants of `p` (per tensor).
    pub(crate) fn new(p: &AddParams) -> AddK {
        // SAFETY: register-only NEON operations.
        unsafe {
            AddK {
                zp_a: vdupq_n_s32(p.zp_a),
                zp_b: vdupq_n_s32(p.zp_b),
                left: vdupq_n_s32(p.left_shift),
                a: Mq::new([p.mul_a; 4], p.rounding),
                b: Mq::new([p.mul_b; 4], p.rounding),
                out: Mq::new([p.mul_out; 4], p.rounding),
                zp_out: vdupq_n_s32(p.zp_out),
                lo: vdupq_n_s32(p.act_min),
                hi: vdupq_n_s32(p.act_max),
            }
        }
    }

    /// `p.apply(qa, qb)` lane by lane.
    #[inline(always)]
    pub(crate) fn apply(&self, qa: int32x4_t, qb: int32x4_t) -> int32x4_t {
        // SAFETY: register-only NEON operations.
        unsafe {
            let a = self.a.apply(vshlq_s32(vsubq_s32(qa, self.zp_a), self.left));
            let b = self.b.apply(vshlq_s32(vsubq_s32(qb, self.zp_b), self.left));
            let s = vaddq_s32(self.out.apply(vaddq_s32(a, b)), self.zp_out);
            vminq_s32(vmaxq_s32(s, self.lo), self.hi)
        }
    }
}
