//! Vectorised [`Requant::apply`](crate::quant::Requant::apply) for AVX-512 (16 lanes) and AVX2
//! (8 lanes), bit-identical to the scalar reference for both roundings and every shift in
//! `[-31, 30]` (the range [`crate::quant::requant::mbqm`] is defined on).
//!
//! Double rounding (§2.2): `SaturatingRoundingDoublingHighMul(a, M)` equals `(a · M + 2^30) >>
//! 31` (floor) for every product except `a == M == i32::MIN`, whose saturation is patched in per
//! lane; the 64-bit products come from `mul_epi32` on the even and odd lanes. The rounding shift
//! is gemmlowp's `(t >> e) + ((t & mask) > (mask >> 1) + (t < 0))`. Single rounding (§2.3):
//! `(x · M + 2^(total − 1)) >> total` in 64-bit lanes, clamped to int32 when a lane can leave
//! that range. Then `+ zp_out` (wrapping) and the activation clamp.
//!
//! Per-channel parameters are loaded per channel group from the [`Requant`] vectors, so no
//! table is allocated.

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::*;

#[cfg(target_arch = "x86_64")]
mod x86 {
    use crate::quant::{Requant, Rounding};
    use std::arch::x86_64::*;

    /// The per-tensor part of a requantisation.
    struct RqScalars {
        zp_out: i32,
        act_min: i32,
        act_max: i32,
        rounding: Rounding,
    }

    /// AVX-512 requantisation parameters of one group of 16 channels.
    #[derive(Clone, Copy)]
    pub(crate) struct Req512 {
        m: __m512i,
        m_odd: __m512i,
        left: __m512i,
        right: __m512i,
        rmask: __m512i,
        rhalf: __m512i,
        tot_e: __m512i,
        tot_o: __m512i,
        rnd_e: __m512i,
        rnd_o: __m512i,
        zp: __m512i,
        lo: __m512i,
        hi: __m512i,
        /// Some lane shifts left (double rounding).
        shl: bool,
        /// Lanes whose multiplier is `i32::MIN` (saturation case of the high multiply).
        sat: u16,
        /// Single rounding may leave int32 in some lane: clamp the 64-bit result.
        clamp64: bool,
        single: bool,
        /// The lanes allow [`Req512::apply_fast`] (see there).
        pub(crate) fast: bool,
        /// Double rounding whose clamp starts at or above `zp_out`: `apply_fast` skips the
        /// sign correction (see [`Fast512::sign_free`]).
        pos: bool,
        f_c_e: __m512i,
        f_c_o: __m512i,
        f_corr_e: __m512i,
        f_corr_o: __m512i,
        f_sh_e: __m512i,
        f_sh_o: __m512i,
        f_perm: __m512i,
    }

    impl Req512 {
        /// Parameters of channels `ch .. ch + 16` (lanes outside `mask` get multiplier 0).
        ///
        /// # Safety
        /// The CPU supports AVX-512F/BW; when `r` is per channel, `r.multiplier` and `r.shift`
        /// hold every channel `ch + l` for the lanes `l` set in `mask`.
        #[target_feature(enable = "avx512f,avx512bw")]
        #[inline]
        pub(crate) unsafe fn load(r: &Requant, ch: usize, mask: u16) -> Req512 {
            let (m, s) = if r.multiplier.len() == 1 {
                (_mm512_set1_epi32(r.multiplier[0]), _mm512_set1_epi32(r.shift[0]))
            } else {
                // SAFETY: lanes of `mask` are inside both vectors (caller).
                unsafe {
                    (
                        _mm512_maskz_loadu_epi32(mask, r.multiplier.as_ptr().add(ch)),
                        _mm512_maskz_loadu_epi32(mask, r.shift.as_ptr().add(ch)),
                    )
                }
            };
            Req512::new(m, s, r.zp_out, r.act_min, r.act_max, r.rounding)
        }

        /// Parameters that are never applied (placeholder for groups on a fast path).
        ///
        /// # Safety
        /// The CPU supports AVX-512F.
        #[target_feature(enable = "avx512f,avx512bw")]
        #[inline]
        pub(crate) unsafe fn unused() -> Req512 {
            let z = _mm512_setzero_si512();
            Req512 {
                m: z,
                m_odd: z,
                left: z,
                right: z,
                rmask: z,
                rhalf: z,
                tot_e: z,
                tot_o: z,
                rnd_e: z,
                rnd_o: z,
                zp: z,
                lo: z,
                hi: z,
                shl: false,
                sat: 0,
                clamp64: false,
                single: false,
                fast: false,
                pos: false,
                f_c_e: z,
                f_c_o: z,
                f_corr_e: z,
                f_corr_o: z,
                f_sh_e: z,
                f_sh_o: z,
                f_perm: z,
            }
        }

        /// One multiplier and shift for all lanes (`mbqm(x, m, shift, rounding) + zp`, clamped
        /// to `[lo, hi]`); `shift` in `[-31, 30]`.
        ///
        /// # Safety
        /// The CPU supports AVX-512F/BW.
        #[target_feature(enable = "avx512f,avx512bw")]
        #[inline]
        pub(crate) unsafe fn scalar(
            m: i32,
            shift: i32,
            zp: i32,
            lo: i32,
            hi: i32,
            rounding: Rounding,
        ) -> Req512 {
            Req512::new(_mm512_set1_epi32(m), _mm512_set1_epi32(shift), zp, lo, hi, rounding)
        }

        #[target_feature(enable = "avx512f,avx512bw")]
        #[inline]
        fn new(
            m: __m512i,
            s: __m512i,
            zp_out: i32,
            act_min: i32,
            act_max: i32,
            rounding: Rounding,
        ) -> Req512 {
            let r = RqScalars { zp_out, act_min, act_max, rounding };
            let zero = _mm512_setzero_si512();
            let one = _mm512_set1_epi32(1);
            let left = _mm512_max_epi32(s, zero);
            let right = _mm512_max_epi32(_mm512_sub_epi32(zero, s), zero);
            let rmask = _mm512_sub_epi32(_mm512_sllv_epi32(one, right), one);
            let rhalf = _mm512_srai_epi32(rmask, 1);
            let tot = _mm512_sub_epi32(_mm512_set1_epi32(31), s);
            let tot_e = _mm512_and_si512(tot, _mm512_set1_epi64(0xffff_ffff));
            let tot_o = _mm512_srli_epi64(tot, 32);
            let one64 = _mm512_set1_epi64(1);
            let rnd_e = _mm512_sllv_epi64(one64, _mm512_sub_epi64(tot_e, one64));
            let rnd_o = _mm512_sllv_epi64(one64, _mm512_sub_epi64(tot_o, one64));
            let shl = _mm512_cmpgt_epi32_mask(left, zero) != 0;
            let sat = _mm512_cmpeq_epi32_mask(m, _mm512_set1_epi32(i32::MIN));
            let single = r.rounding == Rounding::Single;
            // Fast path constants (64-bit lanes, even and odd channels): the final shift, the
            // added constant (rounding terms and zp_out scaled by the shift) and the sign
            // correction of the second rounding.
            let zp64 = _mm512_set1_epi64(r.zp_out as i64);
            let (sh_e, sh_o, c_e, c_o, corr_e, corr_o, fast);
            if single {
                sh_e = tot_e;
                sh_o = tot_o;
                c_e = _mm512_add_epi64(rnd_e, _mm512_sllv_epi64(zp64, tot_e));
                c_o = _mm512_add_epi64(rnd_o, _mm512_sllv_epi64(zp64, tot_o));
                corr_e = zero;
                corr_o = zero;
                // total <= 52 keeps |zp_out| · 2^total + |x · M| inside int64.
                fast = !shl
                    && sat == 0
                    && r.zp_out.unsigned_abs() <= 256
                    && _mm512_cmpgt_epi32_mask(tot, _mm512_set1_epi32(52)) == 0;
            } else {
                let r_e = _mm512_and_si512(right, _mm512_set1_epi64(0xffff_ffff));
                let r_o = _mm512_srli_epi64(right, 32);
                let k31 = _mm512_set1_epi64(31);
                sh_e = _mm512_add_epi64(r_e, k31);
                sh_o = _mm512_add_epi64(r_o, k31);
                let h30 = _mm512_set1_epi64(1 << 30);
                let k30 = _mm512_set1_epi64(30);
                let pos_e = _mm512_cmpgt_epi64_mask(r_e, zero);
                let pos_o = _mm512_cmpgt_epi64_mask(r_o, zero);
                let half_e = _mm512_maskz_sllv_epi64(pos_e, one64, _mm512_add_epi64(r_e, k30));
                let half_o = _mm512_maskz_sllv_epi64(pos_o, one64, _mm512_add_epi64(r_o, k30));
                c_e = _mm512_add_epi64(_mm512_add_epi64(h30, half_e), _mm512_sllv_epi64(zp64, sh_e));
                c_o = _mm512_add_epi64(_mm512_add_epi64(h30, half_o), _mm512_sllv_epi64(zp64, sh_o));
                let b31 = _mm512_set1_epi64(1 << 31);
                corr_e = _mm512_maskz_mov_epi64(pos_e, b31);
                corr_o = _mm512_maskz_mov_epi64(pos_o, b31);
                // right <= 22 keeps |zp_out| · 2^(31 + right) + |x · M| + 2^(30 + right) + 2^30
                // inside int64.
                fast = !shl
                    && sat == 0
                    && r.zp_out.unsigned_abs() <= 256
                    && _mm512_cmpgt_epi32_mask(right, _mm512_set1_epi32(22)) == 0;
            }
            let mut perm = [0i32; 16];
            for (i, p) in perm.iter_mut().enumerate() {
                *p = if i % 2 == 0 { i as i32 } else { 16 + i as i32 - 1 };
            }
            // SAFETY: 16 values on the stack.
            let f_perm = unsafe { _mm512_loadu_si512(perm.as_ptr() as *const _) };
            Req512 {
                m,
                m_odd: _mm512_srli_epi64(m, 32),
                left,
                right,
                rmask,
                rhalf,
                tot_e,
                tot_o,
                rnd_e,
                rnd_o,
                zp: _mm512_set1_epi32(r.zp_out),
                lo: _mm512_set1_epi32(r.act_min),
                hi: _mm512_set1_epi32(r.act_max),
                shl,
                sat,
                clamp64: shl || sat != 0,
                single,
                fast,
                pos: !single && r.act_min >= r.zp_out,
                f_c_e: c_e,
                f_c_o: c_o,
                f_corr_e: corr_e,
                f_corr_o: corr_o,
                f_sh_e: sh_e,
                f_sh_o: sh_o,
                f_perm,
            }
        }

        /// [`Req512::apply`] when `self.fast` (no left shift, no `i32::MIN` multiplier, small
        /// right shift and zp_out): both roundings and `+ zp_out` in one 64-bit step per lane.
        ///
        /// Double rounding: with `A = x · M + 2^30`, `SRDHM = floor(A / 2^31)` and the rounding
        /// shift by `e >= 1` is `floor((t + 2^(e−1) − [t < 0]) / 2^e)`; nested floors merge, so
        /// the result is `floor((A + 2^(30+e) − [A < 0] · 2^31 + zp · 2^(31+e)) / 2^(31+e))`.
        /// Single rounding: `floor((x · M + 2^(total−1) + zp · 2^total) / 2^total)`. The low
        /// 32 bits equal the scalar's (wrapping) `mbqm + zp_out`; then the activation clamp.
        ///
        /// # Safety
        /// The CPU supports AVX-512F/BW.
        #[target_feature(enable = "avx512f,avx512bw")]
        #[inline]
        pub(crate) unsafe fn apply_fast(&self, x: __m512i) -> __m512i {
            let pe = _mm512_mul_epi32(x, self.m);
            let po = _mm512_mul_epi32(_mm512_srli_epi64(x, 32), self.m_odd);
            let (mut se, mut so) = (_mm512_add_epi64(pe, self.f_c_e), _mm512_add_epi64(po, self.f_c_o));
            if !self.single && !self.pos {
                let t = _mm512_set1_epi64(-(1 << 30));
                let ke = _mm512_cmplt_epi64_mask(pe, t);
                let ko = _mm512_cmplt_epi64_mask(po, t);
                se = _mm512_mask_sub_epi64(se, ke, se, self.f_corr_e);
                so = _mm512_mask_sub_epi64(so, ko, so, self.f_corr_o);
            }
            let re = _mm512_srav_epi64(se, self.f_sh_e);
            let ro = _mm512_srav_epi64(so, self.f_sh_o);
            let y = _mm512_permutex2var_epi32(re, self.f_perm, ro);
            _mm512_min_epi32(_mm512_max_epi32(y, self.lo), self.hi)
        }

        /// `Requant::apply(acc[l], ch + l)` for the 16 lanes.
        ///
        /// # Safety
        /// The CPU supports AVX-512F/BW.
        #[target_feature(enable = "avx512f,avx512bw")]
        #[inline]
        pub(crate) unsafe fn apply(&self, x: __m512i) -> __m512i {
            let t = if self.single { self.single(x) } else { self.double(x) };
            _mm512_min_epi32(_mm512_max_epi32(_mm512_add_epi32(t, self.zp), self.lo), self.hi)
        }

        #[target_feature(enable = "avx512f,avx512bw")]
        #[inline]
        fn double(&self, x: __m512i) -> __m512i {
            let x = if self.shl { _mm512_sllv_epi32(x, self.left) } else { x };
            let nudge = _mm512_set1_epi64(1 << 30);
            let ev = _mm512_add_epi64(_mm512_mul_epi32(x, self.m), nudge);
            let od = _mm512_add_epi64(_mm512_mul_epi32(_mm512_srli_epi64(x, 32), self.m_odd), nudge);
            let mut t = _mm512_mask_blend_epi32(0xaaaa, _mm512_srli_epi64(ev, 31), _mm512_slli_epi64(od, 1));
            if self.sat != 0 {
                let k = _mm512_mask_cmpeq_epi32_mask(self.sat, x, _mm512_set1_epi32(i32::MIN));
                t = _mm512_mask_mov_epi32(t, k, _mm512_set1_epi32(i32::MAX));
            }
            let q = _mm512_srav_epi32(t, self.right);
            let rem = _mm512_add_epi32(_mm512_and_si512(t, self.rmask), _mm512_srai_epi32(t, 31));
            let up = _mm512_cmpgt_epi32_mask(rem, self.rhalf);
            _mm512_mask_sub_epi32(q, up, q, _mm512_set1_epi32(-1))
        }

        #[target_feature(enable = "avx512f,avx512bw")]
        #[inline]
        fn single(&self, x: __m512i) -> __m512i {
            let ev = _mm512_add_epi64(_mm512_mul_epi32(x, self.m), self.rnd_e);
            let od = _mm512_add_epi64(_mm512_mul_epi32(_mm512_srli_epi64(x, 32), self.m_odd), self.rnd_o);
            let mut ev = _mm512_srav_epi64(ev, self.tot_e);
            let mut od = _mm512_srav_epi64(od, self.tot_o);
            if self.clamp64 {
                let (lo, hi) = (_mm512_set1_epi64(i32::MIN as i64), _mm512_set1_epi64(i32::MAX as i64));
                ev = _mm512_min_epi64(_mm512_max_epi64(ev, lo), hi);
                od = _mm512_min_epi64(_mm512_max_epi64(od, lo), hi);
            }
            _mm512_mask_blend_epi32(0xaaaa, ev, _mm512_slli_epi64(od, 32))
        }
    }

    /// Offset-form AVX-512 requantisation of 16 channels for accumulators kept with an offset,
    /// `acc' = acc + OFF` (the caller adds [`Fast512::offset`] to its bias): `OFF = 2^31` (the
    /// sign bit flipped) when the caller knows `|acc| < 2^30`, or, in the IFMA form, `OFF =
    /// 2^19` when it knows `|acc| < 2^19`. Applies when every lane has `M ∈ [2^30, 2^31)` and
    /// `shift ∈ [−22, 0]`.
    ///
    /// With `e = −shift`: `acc'` read as unsigned is exactly `acc + OFF`, so `Q = acc' · 2M + K`
    /// (64-bit, `K = B − 2M · OFF`) equals `2 acc M + B`; the product is one `vpmuludq` per
    /// half, or in the IFMA form one `vpmadd52luq` that also adds `K` (`acc' < 2^20` and `2M <
    /// 2^32` keep it inside 52 bits). Double rounding takes `B = 2^31 + H · 2^32` with `H =
    /// 2^(e−1) − 1 + zp · 2^e` (`zp` for `e = 0`): the high half of `Q` is `t + H` with `t =
    /// floor((acc M + 2^30) / 2^31)`, the saturating rounding doubling high multiply (no
    /// saturation for `M ≠ i32::MIN`). Adding `[acc ≥ 0]` (bit 31, or 19, of `acc'`) for `e ≥ 1`
    /// gives `t + 2^(e−1) − [t < 0] + zp · 2^e`, whose arithmetic shift by `e` is gemmlowp's
    /// rounding divide plus `zp_out`: `[acc ≥ 0] = [t ≥ 0]` except at `acc = −1` with `M =
    /// 2^30`, where `t = 0` is no tie and both give the same quotient. Single rounding takes
    /// `B = 2^(31+e) + zp · 2^(32+e)`: the high half shifted by `e` is `floor((acc M +
    /// 2^(30+e)) / 2^(31+e)) + zp`. The bounds keep every intermediate inside int32. The
    /// activation clamp is left to the caller (after narrowing, which saturates monotonically).
    #[derive(Clone, Copy)]
    pub(crate) struct Fast512 {
        /// `2M` per lane (only the even lanes, zero-extended, in the IFMA form).
        m2: __m512i,
        m2_odd: __m512i,
        k_e: __m512i,
        k_o: __m512i,
        cnt: __m512i,
        sh: __m512i,
        hi_idx: __m512i,
        ifma: bool,
        /// Left shifts (multipliers above 1, plain form only): `acc' << left` then the sign
        /// bit flipped back, per lane (`lsh`, `lfix`), when `shl`.
        lsh: __m512i,
        lfix: __m512i,
        shl: bool,
    }

    impl Fast512 {
        /// The accumulator offset of the plain form.
        const OFF: i32 = i32::MIN;
        /// The accumulator offset of the IFMA form.
        const OFF52: i32 = 1 << 19;
        /// Largest `|acc|` bound (exclusive) each form accepts.
        pub(crate) const BOUND: u32 = 1 << 30;
        /// See [`Fast512::BOUND`].
        pub(crate) const BOUND52: u32 = 1 << 19;

        /// True when double rounding may skip its sign term: the clamp starts at or above
        /// `zp_out` (ReLU, ReLU6), and a negative accumulator gives `t <= 0`, so a result of at
        /// most `zp_out` with either constant, which the clamp lifts to `act_min`. Callers then
        /// apply the form without the `[acc ≥ 0]` term (`apply::<false>`, `apply52::<false>`).
        pub(crate) fn sign_free(r: &Requant) -> bool {
            r.rounding == Rounding::Double && r.act_min >= r.zp_out
        }

        /// True for the IFMA form.
        pub(crate) fn is_ifma(&self) -> bool {
            self.ifma
        }

        /// What the caller adds (wrapping) to its bias.
        pub(crate) fn offset(&self) -> i32 {
            if self.ifma {
                Self::OFF52
            } else {
                Self::OFF
            }
        }

        /// The parameters of channels `ch .. ch + 16` (lanes of `mask`) in the plain or the IFMA
        /// form, or `None` when a lane's multiplier or shift is outside the fast range.
        ///
        /// A positive shift (a multiplier above 1) is taken by the plain form when the lane's
        /// accumulator bound `bound` (unsigned, `|acc| <= bound`) keeps `acc << shift` below
        /// 2^30: the accumulator is shifted first (`mbqm` shifts `x` left before the high
        /// multiply, and for single rounding `(x·M + 2^(30−s)) >> (31−s)` equals
        /// `((x << s)·M + 2^30) >> 31`), then both roundings run with `e = 0`. The offset
        /// `2^31` shifts out and is put back by flipping the sign bit.
        ///
        /// # Safety
        /// The CPU supports AVX-512F/BW; when `r` is per channel, `r.multiplier` and `r.shift`
        /// hold every channel `ch + l` for the lanes `l` set in `mask`.
        #[target_feature(enable = "avx512f,avx512bw")]
        #[inline]
        pub(crate) unsafe fn new(
            r: &Requant,
            ch: usize,
            mask: u16,
            ifma: bool,
            bound: __m512i,
        ) -> Option<Fast512> {
            let (m, s) = if r.multiplier.len() == 1 {
                (_mm512_set1_epi32(r.multiplier[0]), _mm512_set1_epi32(r.shift[0]))
            } else {
                // SAFETY: lanes of `mask` are inside both vectors (caller).
                unsafe {
                    (
                        _mm512_maskz_loadu_epi32(mask, r.multiplier.as_ptr().add(ch)),
                        _mm512_maskz_loadu_epi32(mask, r.shift.as_ptr().add(ch)),
                    )
                }
            };
            let zero = _mm512_setzero_si512();
            let m30 = _mm512_set1_epi32(1 << 30);
            let left = _mm512_maskz_max_epi32(mask, s, zero);
            let left_lanes = _mm512_mask_cmpgt_epi32_mask(mask, s, zero);
            // Lanes shifting left: plain form, |acc| << left < 2^30 (left <= 30).
            let too_big = _mm512_mask_cmpge_epu32_mask(left_lanes, bound, _mm512_srlv_epi32(m30, left));
            let bad = _mm512_mask_cmplt_epi32_mask(mask, m, m30)
                | if ifma { left_lanes } else { too_big }
                | _mm512_mask_cmplt_epi32_mask(mask, s, _mm512_set1_epi32(-22));
            if bad != 0 {
                return None;
            }
            let e = _mm512_max_epi32(_mm512_sub_epi32(zero, s), zero);
            let one = _mm512_set1_epi32(1);
            let m2 = _mm512_slli_epi32(m, 1);
            let zp = _mm512_set1_epi32(r.zp_out);
            let zp_e = _mm512_sllv_epi32(zp, e);
            let e_pos = _mm512_cmpgt_epi32_mask(e, zero);
            // (low dword, high dword) of B per lane.
            let (b_lo, b_hi, cnt) = if r.rounding == Rounding::Double {
                // Sign-free (see `sign_free`): H = 2^(e−1) + zp · 2^e, applied without the
                // `[acc ≥ 0]` term (the caller runs the single-rounding form of `apply`).
                let half = _mm512_maskz_sllv_epi32(e_pos, one, _mm512_sub_epi32(e, one));
                let half_m1 =
                    if Self::sign_free(r) { half } else { _mm512_maskz_sub_epi32(e_pos, half, one) };
                let bit = _mm512_set1_epi32(if ifma { 19 } else { 31 });
                let cnt = _mm512_mask_blend_epi32(e_pos, _mm512_set1_epi32(32), bit);
                (_mm512_set1_epi32(i32::MIN), _mm512_add_epi32(half_m1, zp_e), cnt)
            } else {
                let half = _mm512_maskz_sllv_epi32(e_pos, one, _mm512_sub_epi32(e, one));
                let lo = _mm512_maskz_mov_epi32(!e_pos, _mm512_set1_epi32(i32::MIN));
                (lo, _mm512_add_epi32(half, zp_e), _mm512_set1_epi32(32))
            };
            let lo32 = _mm512_set1_epi64(0xffff_ffff);
            let b_e = _mm512_or_si512(_mm512_slli_epi64(b_hi, 32), _mm512_and_si512(b_lo, lo32));
            let b_o = _mm512_or_si512(_mm512_andnot_si512(lo32, b_hi), _mm512_srli_epi64(b_lo, 32));
            // 2M · OFF per lane: M · 2^32, or M · 2^20.
            let (m_e, m_o) = (_mm512_and_si512(m, lo32), _mm512_srli_epi64(m, 32));
            let (p_e, p_o) = if ifma {
                (_mm512_slli_epi64(m_e, 20), _mm512_slli_epi64(m_o, 20))
            } else {
                (_mm512_slli_epi64(m_e, 32), _mm512_slli_epi64(m_o, 32))
            };
            let mut idx = [0i32; 16];
            for (i, x) in idx.iter_mut().enumerate() {
                *x = if i % 2 == 0 { i as i32 + 1 } else { 16 + i as i32 };
            }
            // SAFETY: 16 values on the stack.
            let hi_idx = unsafe { _mm512_loadu_si512(idx.as_ptr() as *const _) };
            Some(Fast512 {
                m2: if ifma { _mm512_and_si512(m2, lo32) } else { m2 },
                m2_odd: _mm512_srli_epi64(m2, 32),
                k_e: _mm512_sub_epi64(b_e, p_e),
                k_o: _mm512_sub_epi64(b_o, p_o),
                cnt,
                sh: e,
                hi_idx,
                ifma,
                lsh: left,
                lfix: _mm512_maskz_mov_epi32(left_lanes, _mm512_set1_epi32(i32::MIN)),
                shl: left_lanes != 0,
            })
        }

        /// `mbqm(acc, M, shift) + zp_out` per lane (not clamped) from `x = acc'` (double
        /// rounding when `DOUBLE`, else single; must match the [`Requant`] given to `new`), in
        /// the plain form.
        ///
        /// # Safety
        /// The CPU supports AVX-512F/BW.
        #[target_feature(enable = "avx512f,avx512bw")]
        #[inline]
        pub(crate) unsafe fn apply<const DOUBLE: bool>(&self, x: __m512i) -> __m512i {
            let x = if self.shl { _mm512_xor_si512(_mm512_sllv_epi32(x, self.lsh), self.lfix) } else { x };
            let q_e = _mm512_add_epi64(_mm512_mul_epu32(x, self.m2), self.k_e);
            let q_o = _mm512_add_epi64(_mm512_mul_epu32(_mm512_srli_epi64(x, 32), self.m2_odd), self.k_o);
            let mut h = _mm512_permutex2var_epi32(q_e, self.hi_idx, q_o);
            if DOUBLE {
                h = _mm512_add_epi32(h, _mm512_srlv_epi32(x, self.cnt));
            }
            _mm512_srav_epi32(h, self.sh)
        }

        /// [`Fast512::apply`] in the IFMA form.
        ///
        /// # Safety
        /// The CPU supports AVX-512F/BW and IFMA.
        #[target_feature(enable = "avx512f,avx512bw,avx512ifma")]
        #[inline]
        pub(crate) unsafe fn apply52<const DOUBLE: bool>(&self, x: __m512i) -> __m512i {
            let lo32 = _mm512_set1_epi64(0xffff_ffff);
            let q_e = _mm512_madd52lo_epu64(self.k_e, _mm512_and_si512(x, lo32), self.m2);
            let q_o = _mm512_madd52lo_epu64(self.k_o, _mm512_srli_epi64(x, 32), self.m2_odd);
            let mut h = _mm512_permutex2var_epi32(q_e, self.hi_idx, q_o);
            if DOUBLE {
                h = _mm512_add_epi32(h, _mm512_srlv_epi32(x, self.cnt));
            }
            _mm512_srav_epi32(h, self.sh)
        }

        /// The parameters of 4 groups (of one form) with their 128-bit lanes transposed: lane
        /// `k` of result `j` is lane `j` of group `k` (matching accumulators transposed the
        /// same way).
        #[target_feature(enable = "avx512f,avx512bw")]
        #[inline]
        pub(crate) fn transpose4(f: &[Fast512; 4]) -> [Fast512; 4] {
            let m2 = transpose4(f.each(|x| x.m2));
            let m2_odd = transpose4(f.each(|x| x.m2_odd));
            let k_e = transpose4(f.each(|x| x.k_e));
            let k_o = transpose4(f.each(|x| x.k_o));
            let cnt = transpose4(f.each(|x| x.cnt));
            let sh = transpose4(f.each(|x| x.sh));
            let lsh = transpose4(f.each(|x| x.lsh));
            let lfix = transpose4(f.each(|x| x.lfix));
            let (hi_idx, ifma) = (f[0].hi_idx, f[0].ifma);
            let shl = f.iter().any(|x| x.shl);
            [0, 1, 2, 3].map(|j| Fast512 {
                m2: m2[j],
                m2_odd: m2_odd[j],
                k_e: k_e[j],
                k_o: k_o[j],
                cnt: cnt[j],
                sh: sh[j],
                hi_idx,
                ifma,
                lsh: lsh[j],
                lfix: lfix[j],
                shl,
            })
        }

        /// Parameters that are never applied (placeholder for groups on the general path).
        ///
        /// # Safety
        /// The CPU supports AVX-512F.
        #[target_feature(enable = "avx512f,avx512bw")]
        #[inline]
        pub(crate) unsafe fn zeroed() -> Fast512 {
            let z = _mm512_setzero_si512();
            Fast512 {
                m2: z,
                m2_odd: z,
                k_e: z,
                k_o: z,
                cnt: z,
                sh: z,
                hi_idx: z,
                ifma: false,
                lsh: z,
                lfix: z,
                shl: false,
            }
        }
    }

    /// One field of each of 4 parameter sets.
    trait Each {
        fn each(&self, f: impl Fn(&Fast512) -> __m512i) -> [__m512i; 4];
    }

    impl Each for [Fast512; 4] {
        #[inline]
        fn each(&self, f: impl Fn(&Fast512) -> __m512i) -> [__m512i; 4] {
            [f(&self[0]), f(&self[1]), f(&self[2]), f(&self[3])]
        }
    }

    /// Transposes the 128-bit lanes of 4 vectors: lane `k` of result `j` is lane `j` of `v[k]`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(crate) fn transpose4(v: [__m512i; 4]) -> [__m512i; 4] {
        let a = _mm512_shuffle_i64x2::<0x44>(v[0], v[1]);
        let b = _mm512_shuffle_i64x2::<0xee>(v[0], v[1]);
        let c = _mm512_shuffle_i64x2::<0x44>(v[2], v[3]);
        let d = _mm512_shuffle_i64x2::<0xee>(v[2], v[3]);
        [
            _mm512_shuffle_i64x2::<0x88>(a, c),
            _mm512_shuffle_i64x2::<0xdd>(a, c),
            _mm512_shuffle_i64x2::<0x88>(b, d),
            _mm512_shuffle_i64x2::<0xdd>(b, d),
        ]
    }

    /// AVX2 requantisation parameters of one group of 8 channels.
    #[derive(Clone, Copy)]
    pub(crate) struct Req256 {
        m: __m256i,
        m_odd: __m256i,
        left: __m256i,
        right: __m256i,
        rmask: __m256i,
        rhalf: __m256i,
        tot_e: __m256i,
        tot_o: __m256i,
        rnd_e: __m256i,
        rnd_o: __m256i,
        sat: __m256i,
        zp: __m256i,
        lo: __m256i,
        hi: __m256i,
        shl: bool,
        any_sat: bool,
        clamp64: bool,
        single: bool,
    }

    impl Req256 {
        /// Parameters of channels `ch .. ch + n` (`n <= 8`; other lanes get multiplier 0).
        ///
        /// # Safety
        /// The CPU supports AVX2; when `r` is per channel it holds channels `ch .. ch + n`.
        #[target_feature(enable = "avx2")]
        #[inline]
        pub(crate) unsafe fn load(r: &Requant, ch: usize, n: usize) -> Req256 {
            let (m, s) = if r.multiplier.len() == 1 {
                (_mm256_set1_epi32(r.multiplier[0]), _mm256_set1_epi32(r.shift[0]))
            } else if n == 8 {
                // SAFETY: 8 channels from ch are inside both vectors (caller).
                unsafe {
                    (
                        _mm256_loadu_si256(r.multiplier.as_ptr().add(ch) as *const __m256i),
                        _mm256_loadu_si256(r.shift.as_ptr().add(ch) as *const __m256i),
                    )
                }
            } else {
                let (mut mb, mut sb) = ([0i32; 8], [0i32; 8]);
                mb[..n].copy_from_slice(&r.multiplier[ch..ch + n]);
                sb[..n].copy_from_slice(&r.shift[ch..ch + n]);
                // SAFETY: 8 values on the stack.
                unsafe {
                    (
                        _mm256_loadu_si256(mb.as_ptr() as *const __m256i),
                        _mm256_loadu_si256(sb.as_ptr() as *const __m256i),
                    )
                }
            };
            let zero = _mm256_setzero_si256();
            let one = _mm256_set1_epi32(1);
            let left = _mm256_max_epi32(s, zero);
            let right = _mm256_max_epi32(_mm256_sub_epi32(zero, s), zero);
            let rmask = _mm256_sub_epi32(_mm256_sllv_epi32(one, right), one);
            let rhalf = _mm256_srai_epi32(rmask, 1);
            let tot = _mm256_sub_epi32(_mm256_set1_epi32(31), s);
            let tot_e = _mm256_and_si256(tot, _mm256_set1_epi64x(0xffff_ffff));
            let tot_o = _mm256_srli_epi64(tot, 32);
            let one64 = _mm256_set1_epi64x(1);
            let rnd_e = _mm256_sllv_epi64(one64, _mm256_sub_epi64(tot_e, one64));
            let rnd_o = _mm256_sllv_epi64(one64, _mm256_sub_epi64(tot_o, one64));
            let shl = _mm256_movemask_epi8(_mm256_cmpgt_epi32(left, zero)) != 0;
            let sat = _mm256_cmpeq_epi32(m, _mm256_set1_epi32(i32::MIN));
            let any_sat = _mm256_movemask_epi8(sat) != 0;
            Req256 {
                m,
                m_odd: _mm256_shuffle_epi32::<0xF5>(m),
                left,
                right,
                rmask,
                rhalf,
                tot_e,
                tot_o,
                rnd_e,
                rnd_o,
                sat,
                zp: _mm256_set1_epi32(r.zp_out),
                lo: _mm256_set1_epi32(r.act_min),
                hi: _mm256_set1_epi32(r.act_max),
                shl,
                any_sat,
                clamp64: shl || any_sat,
                single: r.rounding == Rounding::Single,
            }
        }

        /// `Requant::apply(acc[l], ch + l)` for the 8 lanes.
        ///
        /// # Safety
        /// The CPU supports AVX2.
        #[target_feature(enable = "avx2")]
        #[inline]
        pub(crate) unsafe fn apply(&self, x: __m256i) -> __m256i {
            let t = if self.single { self.single(x) } else { self.double(x) };
            _mm256_min_epi32(_mm256_max_epi32(_mm256_add_epi32(t, self.zp), self.lo), self.hi)
        }

        /// [`Req256::apply`] with the rounding fixed at compile time and no run-time flag
        /// tested: the left shift is always applied (a shift by 0 is the identity), and the
        /// double rounding's saturation (`x == M == i32::MIN`, the only product whose rounded
        /// high half wraps to `i32::MIN`) is fixed on the result by XOR with all-ones.
        ///
        /// # Safety
        /// The CPU supports AVX2.
        #[target_feature(enable = "avx2")]
        #[inline]
        pub(crate) unsafe fn apply_k<const SINGLE: bool>(&self, x: __m256i) -> __m256i {
            let t = if SINGLE {
                let ev = _mm256_add_epi64(_mm256_mul_epi32(x, self.m), self.rnd_e);
                let od = _mm256_add_epi64(
                    _mm256_mul_epi32(_mm256_shuffle_epi32::<0xF5>(x), self.m_odd),
                    self.rnd_o,
                );
                let ev = clamp_i32_64(srav64(ev, self.tot_e));
                let od = clamp_i32_64(srav64(od, self.tot_o));
                _mm256_blend_epi32(ev, _mm256_slli_epi64(od, 32), 0xaa)
            } else {
                let x = _mm256_sllv_epi32(x, self.left);
                let nudge = _mm256_set1_epi64x(1 << 30);
                let ev = _mm256_add_epi64(_mm256_mul_epi32(x, self.m), nudge);
                let od =
                    _mm256_add_epi64(_mm256_mul_epi32(_mm256_shuffle_epi32::<0xF5>(x), self.m_odd), nudge);
                let t = _mm256_blend_epi32(_mm256_srli_epi64(ev, 31), _mm256_slli_epi64(od, 1), 0xaa);
                let t = _mm256_xor_si256(t, _mm256_cmpeq_epi32(t, _mm256_set1_epi32(i32::MIN)));
                let q = _mm256_srav_epi32(t, self.right);
                let rem = _mm256_add_epi32(_mm256_and_si256(t, self.rmask), _mm256_srai_epi32(t, 31));
                _mm256_sub_epi32(q, _mm256_cmpgt_epi32(rem, self.rhalf))
            };
            _mm256_min_epi32(_mm256_max_epi32(_mm256_add_epi32(t, self.zp), self.lo), self.hi)
        }

        #[target_feature(enable = "avx2")]
        #[inline]
        fn double(&self, x: __m256i) -> __m256i {
            let x = if self.shl { _mm256_sllv_epi32(x, self.left) } else { x };
            let nudge = _mm256_set1_epi64x(1 << 30);
            let ev = _mm256_add_epi64(_mm256_mul_epi32(x, self.m), nudge);
            let od = _mm256_add_epi64(_mm256_mul_epi32(_mm256_shuffle_epi32::<0xF5>(x), self.m_odd), nudge);
            // Bits 31..62 of each product: the low dword after a logical shift right by 31, the
            // high dword after a shift left by 1.
            let mut t = _mm256_blend_epi32(_mm256_srli_epi64(ev, 31), _mm256_slli_epi64(od, 1), 0xaa);
            if self.any_sat {
                let k = _mm256_and_si256(self.sat, _mm256_cmpeq_epi32(x, _mm256_set1_epi32(i32::MIN)));
                t = _mm256_blendv_epi8(t, _mm256_set1_epi32(i32::MAX), k);
            }
            let q = _mm256_srav_epi32(t, self.right);
            let rem = _mm256_add_epi32(_mm256_and_si256(t, self.rmask), _mm256_srai_epi32(t, 31));
            let up = _mm256_cmpgt_epi32(rem, self.rhalf);
            // up is -1 where the result rounds away: subtracting it adds one.
            _mm256_sub_epi32(q, up)
        }

        #[target_feature(enable = "avx2")]
        #[inline]
        fn single(&self, x: __m256i) -> __m256i {
            let ev = _mm256_add_epi64(_mm256_mul_epi32(x, self.m), self.rnd_e);
            let od = _mm256_add_epi64(_mm256_mul_epi32(_mm256_srli_epi64(x, 32), self.m_odd), self.rnd_o);
            let mut ev = srav64(ev, self.tot_e);
            let mut od = srav64(od, self.tot_o);
            if self.clamp64 {
                ev = clamp_i32_64(ev);
                od = clamp_i32_64(od);
            }
            _mm256_blend_epi32(ev, _mm256_slli_epi64(od, 32), 0xaa)
        }
    }

    /// Arithmetic right shift of 64-bit lanes by per-lane counts in `0..64` (AVX2 has only the
    /// logical one): `sra(v, n) = srl(v ^ s, n) ^ s` with `s` the sign mask.
    #[target_feature(enable = "avx2")]
    #[inline]
    fn srav64(v: __m256i, n: __m256i) -> __m256i {
        let s = _mm256_cmpgt_epi64(_mm256_setzero_si256(), v);
        _mm256_xor_si256(_mm256_srlv_epi64(_mm256_xor_si256(v, s), n), s)
    }

    /// Clamps 64-bit lanes to `[i32::MIN, i32::MAX]`.
    #[target_feature(enable = "avx2")]
    #[inline]
    fn clamp_i32_64(v: __m256i) -> __m256i {
        let (lo, hi) = (_mm256_set1_epi64x(i32::MIN as i64), _mm256_set1_epi64x(i32::MAX as i64));
        let v = _mm256_blendv_epi8(v, hi, _mm256_cmpgt_epi64(v, hi));
        _mm256_blendv_epi8(v, lo, _mm256_cmpgt_epi64(lo, v))
    }
}
