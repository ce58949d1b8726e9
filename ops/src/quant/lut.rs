//! 256-entry lookup-table ops for int8 (TFLite LOGISTIC / TANH int8 and our HARD_SWISH choice,
//! QUANTIZATION.md §3): `table[v] = quantize(f(dequantize(v)))` as TFLite's `LUTPopulate`
//! computes it in f32: `dq = s_in · (v − zp_in)`, `r = round_half_away(f(dq) · (1 / s_out))`,
//! `q = clamp(int(r + zp_out), −128, 127)`.

use crate::quant::QuantParams;
use crate::Isa;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// A 256-entry int8 → int8 table, indexed by the input byte (`v as u8`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Lut8 {
    /// `table[v as u8 as usize]` is the output for input `v`.
    pub table: [i8; 256],
}

impl Lut8 {
    /// The table of `f` between the given input and output quantizations.
    pub fn new(f: impl Fn(f32) -> f32, input: QuantParams, output: QuantParams) -> Lut8 {
        let inverse_scale = 1.0f32 / output.scale;
        let mut table = [0i8; 256];
        for v in -128i32..=127 {
            let dq = input.scale * (v - input.zero_point) as f32;
            let r = (f(dq) * inverse_scale).round();
            // `as` saturates (NaN -> 0) where C's cast would be undefined.
            let q = (r + output.zero_point as f32) as i32;
            table[v as i8 as u8 as usize] = q.clamp(-128, 127) as i8;
        }
        Lut8 { table }
    }

    /// HARD_SWISH `x · relu6(x + 3) / 6` (the choice of §3: a LUT, within 1 LSB of TFLite's
    /// fixed-point kernel).
    pub fn hard_swish(input: QuantParams, output: QuantParams) -> Lut8 {
        Lut8::new(|x| x * (x + 3.0).clamp(0.0, 6.0) / 6.0, input, output)
    }

    /// LOGISTIC `1 / (1 + e^−x)`, output scale 1/256, zero point −128 (fixed by TFLite).
    pub fn logistic(input: QuantParams) -> Lut8 {
        Lut8::new(|x| 1.0 / (1.0 + (-x).exp()), input, QuantParams { scale: 1.0 / 256.0, zero_point: -128 })
    }

    /// TANH, output scale 1/128, zero point 0 (fixed by TFLite).
    pub fn tanh(input: QuantParams) -> Lut8 {
        Lut8::new(f32::tanh, input, QuantParams { scale: 1.0 / 128.0, zero_point: 0 })
    }

    /// `out[i] = table[x[i]]`: AVX-512 VBMI `vpermi2b` over the table in four registers when
    /// the CPU has it, else a scalar loop.
    ///
    /// # Panics
    /// If `out.len() != x.len()`.
    pub fn apply(&self, x: &[i8], out: &mut [i8]) {
        self.apply_isa(Isa::detect(), x, out)
    }

    /// [`Lut8::apply`] with the SIMD level capped at `isa` (tests, benches).
    ///
    /// # Panics
    /// If `out.len() != x.len()`.
    pub fn apply_isa(&self, isa: Isa, x: &[i8], out: &mut [i8]) {
        assert_eq!(x.len(), out.len(), "Lut8::apply: length mismatch");
        #[cfg(target_arch = "x86_64")]
        if isa.intersect(Isa::detect()) >= Isa::Avx512.with(crate::isa::Feature::Avx512Vbmi) {
            // SAFETY: AVX-512 BW and VBMI are supported; the lengths agree.
            return unsafe { self.apply_vbmi(x, out) };
        }
        let _ = isa;
        for (o, &v) in out.iter_mut().zip(x) {
            *o = self.table[v as u8 as usize];
        }
    }

    /// # Safety
    /// The CPU supports AVX-512 F/BW and VBMI; `x.len() == out.len()`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512vbmi")]
    unsafe fn apply_vbmi(&self, x: &[i8], out: &mut [i8]) {
        let tp = self.table.as_ptr();
        // SAFETY: the table holds 256 bytes.
        let t = unsafe {
            [
                _mm512_loadu_si512(tp as *const _),
                _mm512_loadu_si512(tp.add(64) as *const _),
                _mm512_loadu_si512(tp.add(128) as *const _),
                _mm512_loadu_si512(tp.add(192) as *const _),
            ]
        };
        let n = x.len();
        let mut i = 0;
        while i < n {
            let m = if n - i >= 64 { u64::MAX } else { (1u64 << (n - i)) - 1 };
            // SAFETY: lanes of m are inside x and out.
            unsafe {
                let v = _mm512_maskz_loadu_epi8(m, x.as_ptr().add(i));
                // Index bits 0..6 pick one of 128 entries of a register pair; bit 7 picks the pair.
                let lo = _mm512_permutex2var_epi8(t[0], v, t[1]);
                let hi = _mm512_permutex2var_epi8(t[2], v, t[3]);
                let y = _mm512_mask_blend_epi8(_mm512_movepi8_mask(v), lo, hi);
                _mm512_mask_storeu_epi8(out.as_mut_ptr().add(i), m, y);
            }
            i += 64;
        }
    }
}
