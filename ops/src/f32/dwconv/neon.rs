//! aarch64 NEON depthwise convolution: 8 channels per group (two 4-lane vectors), compile-time
//! paths for 3x3 and 5x5 (any stride), a run-time-sized path for other kernels.
//!
//! Loop nest as the `wide` variant (row, channel group, output pixel), with the group's taps
//! loaded once per row into registers (3x3: 18 of the 32 vector registers) and the interior
//! pixels computed two at a time without bounds checks (four independent FMA chains); border
//! pixels take the same taps in the same order with a bounds check. Per element: the FMA chain
//! over the in-bounds taps in `(ky, kx)` order from zero, `+ bias`, the clamp, then a non-clamp
//! activation (the `Wide` level's) and the multiplier, so any row split gives the same bits. The
//! channel tail (fewer than 8 left) loads and stores through a stack copy.
//!
//! The epilogue is one small function, [`finish`]. Not measured on ARM hardware (none
//! available); correctness under qemu.

use super::{interior_x, DwShape, DwVariant, PackedDw};
use crate::isa::Feature;
use crate::{Activation, Isa};
use std::arch::aarch64::*;
use std::ops::Range;

const L: usize = 8;

/// `f32_dwconv_c8_neon`.
pub(super) const VARIANT: DwVariant =
    DwVariant { name: "f32_dwconv_c8_neon", isa: Isa::Wide.with(Feature::Neon), lanes: L, run };

/// # Safety
/// See [`super::DwFn`]; NEON is a baseline aarch64 feature.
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
    // SAFETY: forwarded preconditions; each arm's constants equal the shape's kh, kw.
    unsafe {
        match (s.kh, s.kw) {
            (3, 3) => body::<3, 3, 9>(s, input, w, bias, act, scale, out, rows),
            (5, 5) => body::<5, 5, 25>(s, input, w, bias, act, scale, out, rows),
            _ => body::<0, 0, 0>(s, input, w, bias, act, scale, out, rows),
        }
    }
}

/// Two vectors of 8 channels.
type V8 = [float32x4_t; 2];

/// Loads `n <= 8` values at `p` (zero past them).
///
/// # Safety
/// `p` has `n` readable values.
#[inline(always)]
unsafe fn load(p: *const f32, n: usize) -> V8 {
    // SAFETY: full vectors when 8 values are readable, else a stack copy of n.
    unsafe {
        if n == L {
            [vld1q_f32(p), vld1q_f32(p.add(4))]
        } else {
            let mut b = [0.0f32; L];
            std::ptr::copy_nonoverlapping(p, b.as_mut_ptr(), n);
            [vld1q_f32(b.as_ptr()), vld1q_f32(b.as_ptr().add(4))]
        }
    }
}

/// Stores the first `n <= 8` lanes of `y` at `p`.
///
/// # Safety
/// `p` has `n` writable values.
#[inline(always)]
unsafe fn store(p: *mut f32, n: usize, y: V8) {
    // SAFETY: full vectors when 8 values are writable, else through a stack copy.
    unsafe {
        if n == L {
            vst1q_f32(p, y[0]);
            vst1q_f32(p.add(4), y[1]);
        } else {
            let mut b = [0.0f32; L];
            vst1q_f32(b.as_mut_ptr(), y[0]);
            vst1q_f32(b.as_mut_ptr().add(4), y[1]);
            std::ptr::copy_nonoverlapping(b.as_ptr(), p, n);
        }
    }
}

/// `acc + bias`, the clamp stage `[lo, hi]` (compare-and-select keeps NaN, as
/// `Activation::apply`), then (with `post`) a non-clamp activation at the `Wide` level and the
/// per-channel multiplier `sv`.
#[inline(always)]
fn finish(
    acc: V8,
    bias: V8,
    lo: float32x4_t,
    hi: float32x4_t,
    post: Option<Activation>,
    sv: Option<V8>,
) -> V8 {
    // SAFETY: register-only NEON operations and loads/stores of a local array.
    unsafe {
        let mut y = [vaddq_f32(acc[0], bias[0]), vaddq_f32(acc[1], bias[1])];
        for (h, v) in y.iter_mut().enumerate() {
            *v = vbslq_f32(vcltq_f32(*v, lo), lo, *v);
            *v = vbslq_f32(vcgtq_f32(*v, hi), hi, *v);
            if let Some(act) = post {
                if !act.is_clamp() {
                    let mut a = [0.0f32; 4];
                    vst1q_f32(a.as_mut_ptr(), *v);
                    let a = a.map(|x| crate::f32::act::apply_wide(act, x));
                    *v = vld1q_f32(a.as_ptr());
                }
                if let Some(s) = sv {
                    *v = vmulq_f32(*v, s[h]);
                }
            }
        }
        y
    }
}

/// `acc += x · w` on both halves.
#[inline(always)]
fn fma(acc: &mut V8, x: V8, w: V8) {
    // SAFETY: register-only NEON operations.
    unsafe {
        acc[0] = vfmaq_f32(acc[0], x[0], w[0]);
        acc[1] = vfmaq_f32(acc[1], x[1], w[1]);
    }
}

/// The loop nest; `KH x KW` taps at compile time (`TAPS = KH * KW`), or the shape's when `KH`
/// is 0.
///
/// # Safety
/// See [`super::DwFn`].
#[allow(clippy::too_many_arguments)] // the DwFn signature
unsafe fn body<const KH: usize, const KW: usize, const TAPS: usize>(
    s: &DwShape,
    input: &[f32],
    w: &PackedDw,
    bias: &[f32],
    act: Activation,
    scale: Option<&[f32]>,
    out: &mut [f32],
    rows: Range<usize>,
) {
    let (kh, kw) = if KH == 0 { (s.kh, s.kw) } else { (KH, KW) };
    let (c, taps) = (s.c, kh * kw);
    let (ox_lo, ox_hi) = interior_x(s);
    let (ip, wp, bp, op) = (input.as_ptr(), w.data.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
    // Weights of one group: in registers for the compile-time shapes, else on the heap.
    let mut heap: Vec<V8> = Vec::new();
    // SAFETY (whole body): input reads are at in-bounds pixels (interior pixels by interior_x
    // and the row check, border taps by their bounds checks) and cover channels ch..ch + n
    // (n = 8 or a stack copy of the tail); weight reads are inside the packed layout (whole
    // 8-channel groups, checked by dwconv); bias reads cover ch..ch + n <= c; output writes are
    // inside rows.len() * ow * c (checked by dwconv).
    unsafe {
        let zero = vdupq_n_f32(0.0);
        let (lo, hi) = act.bounds();
        let (lo, hi) = (vdupq_n_f32(lo), vdupq_n_f32(hi));
        let post = crate::f32::act::Post::new(act, scale).map(|p| p.act);
        let mut fixed = [[zero; 2]; TAPS];
        if KH == 0 {
            heap.resize(taps, [zero; 2]);
        }
        for (ri, oy) in rows.enumerate() {
            let iy0 = (oy * s.sh) as isize - s.pad.top as isize;
            let row_inside = iy0 >= 0 && iy0 as usize + kh <= s.h;
            for g in 0..c.div_ceil(L) {
                let ch = g * L;
                let n = (c - ch).min(L);
                let wv: &mut [V8] = if KH == 0 { &mut heap } else { &mut fixed };
                for (t, x) in wv.iter_mut().enumerate() {
                    *x = load(wp.add((g * taps + t) * L), L);
                }
                let wv: &[V8] = wv;
                let bv = load(bp.add(ch), n);
                let sv = scale.map(|m| load(m.as_ptr().add(ch), n));
                let px = |iy: usize, ix: usize| ip.add((iy * s.w + ix) * c + ch);
                let dst = |ox: usize| op.add((ri * s.ow + ox) * c + ch);
                let mut ox = 0;
                while ox < s.ow {
                    let ix0 = (ox * s.sw) as isize - s.pad.left as isize;
                    if row_inside && ox >= ox_lo && ox + 1 < ox_hi {
                        // Two interior pixels: all taps in bounds.
                        let (iy, ix) = (iy0 as usize, ix0 as usize);
                        let (mut a0, mut a1) = ([zero; 2], [zero; 2]);
                        for ky in 0..kh {
                            for kx in 0..kw {
                                let wt = wv[ky * kw + kx];
                                fma(&mut a0, load(px(iy + ky, ix + kx), n), wt);
                                fma(&mut a1, load(px(iy + ky, ix + s.sw + kx), n), wt);
                            }
                        }
                        store(dst(ox), n, finish(a0, bv, lo, hi, post, sv));
                        store(dst(ox + 1), n, finish(a1, bv, lo, hi, post, sv));
                        ox += 2;
                        continue;
                    }
                    let mut a = [zero; 2];
                    for ky in 0..kh {
                        let iy = iy0 + ky as isize;
                        if iy < 0 || iy >= s.h as isize {
                            continue;
                        }
                        for kx in 0..kw {
                            let ix = ix0 + kx as isize;
                            if ix < 0 || ix >= s.w as isize {
                                continue;
                            }
                            fma(&mut a, load(px(iy as usize, ix as usize), n), wv[ky * kw + kx]);
                        }
                    }
                    store(dst(ox), n, finish(a, bv, lo, hi, post, sv));
                    ox += 1;
                }
            }
        }
    }
}
