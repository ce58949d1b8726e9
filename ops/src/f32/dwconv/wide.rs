//! Portable depthwise convolution on `wide::f32x8`: 8 channels per vector, safe code.
//!
//! Same loop nest as the AVX variants (channel group outer, output pixel inner, taps of the group
//! kept in registers); the channel tail goes through an 8-value staging copy. On a default
//! x86-64 build `f32x8` is two SSE registers and `mul_add` is unfused. Why it exists: the
//! portable baseline, ~4-8x the scalar reference. Indicative (Intel(R) Xeon(R) Processor,
//! model 167, best of 15 runs on a shared 2-core VM, SSE2 build): see `VARIANT`.

use super::{interior_x, DwShape, DwVariant, PackedDw};
use crate::{Activation, Isa};
use std::ops::Range;
use wide::{f32x8, CmpGt, CmpLt};

const L: usize = 8;

/// `f32_dwconv_c8_wide`. Indicative: 5.5-7 GFLOP/s on MobileNetV2's depthwise layers.
pub(super) const VARIANT: DwVariant = DwVariant { name: "f32_dwconv_c8_wide", isa: Isa::Wide, lanes: L, run };

/// Safe; `unsafe` only to fit [`super::DwFn`].
///
/// # Safety
/// None beyond the slice lengths [`super::dwconv`] checks (all accesses are bounds-checked).
#[allow(clippy::too_many_arguments)] // the DwFn signature
unsafe fn run(
    s: &DwShape,
    input: &[f32],
    w: &PackedDw,
    bias: &[f32],
    act: Activation,
    scale: Option<&[f32]>,
    out: &mut [f32],
    rows: Range<usize>,
) {
    let (c, kh, kw, taps) = (s.c, s.kh, s.kw, s.kh * s.kw);
    let (ox_lo, ox_hi) = interior_x(s);
    let (lo, hi) = act.bounds();
    let (lo, hi) = (f32x8::splat(lo), f32x8::splat(hi));
    let post = crate::f32::act::Post::new(act, scale);
    let load = |src: &[f32], at: usize, n: usize| {
        if n == L {
            let v: [f32; L] = src[at..at + L].try_into().expect("8 values");
            return f32x8::new(v);
        }
        let mut v = [0.0f32; L];
        v[..n].copy_from_slice(&src[at..at + n]);
        f32x8::new(v)
    };
    let mut wv = vec![f32x8::ZERO; taps];
    for (ri, oy) in rows.enumerate() {
        let iy0 = (oy * s.sh) as isize - s.pad.top as isize;
        let row_inside = iy0 >= 0 && iy0 as usize + kh <= s.h;
        for g in 0..c.div_ceil(L) {
            let ch = g * L;
            let n = (c - ch).min(L);
            for (t, x) in wv.iter_mut().enumerate() {
                *x = load(&w.data, (g * taps + t) * L, L);
            }
            let bv = load(bias, ch, n);
            let sv = scale.map(|m| load(m, ch, n));
            for ox in 0..s.ow {
                let ix0 = (ox * s.sw) as isize - s.pad.left as isize;
                let mut acc = f32x8::ZERO;
                let inside = row_inside && ox >= ox_lo && ox < ox_hi;
                for ky in 0..kh {
                    let iy = iy0 + ky as isize;
                    if !inside && (iy < 0 || iy >= s.h as isize) {
                        continue;
                    }
                    for kx in 0..kw {
                        let ix = ix0 + kx as isize;
                        if !inside && (ix < 0 || ix >= s.w as isize) {
                            continue;
                        }
                        let x = load(input, (iy as usize * s.w + ix as usize) * c + ch, n);
                        acc = x.mul_add(wv[ky * kw + kx], acc);
                    }
                }
                let mut y = acc + bv;
                // Compare-and-blend keeps NaN (comparisons are false), as Activation::apply does.
                y = y.cmp_lt(lo).blend(lo, y);
                y = y.cmp_gt(hi).blend(hi, y);
                if let Some(p) = post {
                    y = crate::f32::act::post_wide8(p.act, sv, y);
                }
                let at = (ri * s.ow + ox) * c + ch;
                out[at..at + n].copy_from_slice(&y.to_array()[..n]);
            }
        }
    }
}
