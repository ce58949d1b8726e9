//! AVX-512F depthwise convolution: 16 channels per zmm, taps of one channel group held in
//! registers across an output row, masked loads/stores for the channel tail.
//!
//! Why it wins: per tap and 16 channels the interior loop issues one (masked) input load and one
//! FMA, with the weights already in registers. Indicative figures (Intel(R) Xeon(R) Processor,
//! model 167, best of 15 runs on a shared 2-core VM) are in the docs of `VARIANT`.
// Off x86-64 only the stubs of this file are reachable; its x86 helpers stay compiled.
#![cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]

#[cfg(target_arch = "x86_64")]
use super::interior_x;
use super::{DwShape, DwVariant, PackedDw};
use crate::{Activation, Isa};
use std::ops::Range;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

const L: usize = 16;
/// Largest compile-time tap count kept in registers.
const MAX_TAPS: usize = 25;

/// `f32_dwconv_c16_avx512`.
///
/// Indicative (Intel(R) Xeon(R) Processor, model 167, best of 15 runs, shared 2-core VM):
/// 41-43 GFLOP/s on 3x3 s1 layers that fit L2 (28x28x192: 63 us, 14x14x576: 50 us), 57 GFLOP/s
/// on 5x5 s1, 19-30 GFLOP/s on 3x3 s2 and on 112x112 layers, which stream from L3/DRAM (4.8 MB
/// in for 112x112x96). 1.2-1.5x the AVX2 kernel, ~7x `wide`, ~40x scalar. Blocking 4 output
/// pixels on interior columns (independent FMA chains, shared column loads) took 14x14x384 from
/// 48 to 33 us. Then 8-pixel blocks on 3x3 stride 1 and 2- / 1-pixel unchecked blocks for the
/// interior leftovers (which went through the bounds-checked path before), best-of-25 medians
/// over 3 interleaved runs: 28x28x192 47 -> 57 GFLOP/s, 7x7x960 30 -> 36, 14x14x576 45 -> 49,
/// 56x56x144 43 -> 46; 112x112x32 unchanged at 46 (memory-bound: 1.6 MB in, 1.6 MB out).
/// 6-pixel blocks on 3x3 stride 2: 56x56x144 34 -> 37 GFLOP/s, 28x28x192 38 -> 40. Border
/// pixels unrolled with the weights in registers, and 3x3 walking two channel groups per pass
/// (4 pixels x 32 channels per block), 64-byte-aligned data, 2 rounds: 112x112x32 s1 190 ->
/// 110 us, 28x28x192 s1 34 -> 27 us, 112x112x96 s2 470 -> 330 us, 28x28x192 s2 14 -> 9.5 us;
/// 56x56x144 s1 is slower (155 -> 190 us, data beyond L2) but MobileNetV2 as a whole gains.
pub(super) const VARIANT: DwVariant =
    DwVariant { name: "f32_dwconv_c16_avx512", isa: Isa::Avx512, lanes: L, run };

/// # Safety
/// See [`super::DwFn`]; the CPU supports AVX-512F.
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
    // SAFETY: forwarded preconditions; each arm's constants equal the shape's kh, kw, sw
    // (0 means "read it from the shape at run time").
    unsafe {
        match (s.kh, s.kw, s.sw) {
            (3, 3, 1) => body::<3, 3, 1>(s, input, w, bias, act, scale, out, rows),
            (3, 3, 2) => body::<3, 3, 2>(s, input, w, bias, act, scale, out, rows),
            (5, 5, 1) => body::<5, 5, 1>(s, input, w, bias, act, scale, out, rows),
            (5, 5, 2) => body::<5, 5, 2>(s, input, w, bias, act, scale, out, rows),
            _ => body::<0, 0, 0>(s, input, w, bias, act, scale, out, rows),
        }
    }
}

/// Output pixels computed together on interior columns (independent FMA chains, shared loads).
const PX: usize = 4;
/// Room for the `(PX - 1) * SW + KW` input columns one block reads per kernel row.
const MAX_COLS: usize = 16;

/// Masked load of the channel lanes of one pixel.
///
/// # Safety
/// `p` is valid for the lanes set in `mask`; the CPU supports AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn ld(mask: u16, p: *const f32) -> __m512 {
    // SAFETY: forwarded to the caller; masked-off lanes are not accessed.
    unsafe { _mm512_maskz_loadu_ps(mask, p) }
}

/// `min(hi, max(lo, acc))` (just `acc` unless `clamp`: without an activation the clamp is the
/// identity) stored to the lanes of `mask` at `p`; `acc` already holds the bias.
///
/// # Safety
/// `p` is valid for writing the lanes set in `mask`; the CPU supports AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn finish(p: *mut f32, mask: u16, acc: __m512, lo: __m512, hi: __m512, clamp: bool) {
    let mut y = acc;
    if clamp {
        // max(lo, y) / min(hi, y) return y when y is NaN, as Activation::apply does.
        y = _mm512_min_ps(hi, _mm512_max_ps(lo, y));
    }
    // SAFETY: forwarded to the caller; masked-off lanes are not accessed.
    unsafe { _mm512_mask_storeu_ps(p, mask, y) }
}

/// The kernel body, monomorphised for `KH x KW` taps at horizontal stride `SW`
/// (`0` = generic: taken from `s`, weights read from memory per tap).
///
/// Interior columns are computed `PX` pixels at a time; kernel rows outside the image are
/// skipped per row, kernel columns outside it per tap (border columns only). Every pixel is the
/// same FMA chain, from the bias over its in-bounds taps in `(ky, kx)` order, whichever path
/// computes it.
///
/// # Safety
/// See [`super::DwFn`]; the CPU supports AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)] // the DwFn signature
unsafe fn body<const KH: usize, const KW: usize, const SW: usize>(
    s: &DwShape,
    input: &[f32],
    w: &PackedDw,
    bias: &[f32],
    act: Activation,
    scale: Option<&[f32]>,
    out: &mut [f32],
    rows: Range<usize>,
) {
    let fixed = KH != 0;
    let (kh, kw, sw) = if fixed { (KH, KW, SW) } else { (s.kh, s.kw, s.sw) };
    let (c, taps) = (s.c, kh * kw);
    let (ox_lo, ox_hi) = interior_x(s);
    let (lo, hi) = act.bounds();
    // Not for the identity clamp stage (None and the non-clamp activations).
    let clamp = (lo, hi) != (f32::NEG_INFINITY, f32::INFINITY);
    let post = crate::f32::act::Post::new(act, scale);
    let (lo, hi) = (_mm512_set1_ps(lo), _mm512_set1_ps(hi));
    let (ip, wp, bp, op) = (input.as_ptr(), w.data.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
    // Channel groups outside the rows: the `kh` input rows of one group (`kh * w` lines) stay in
    // L1 from one output row to the next, and the weights are loaded once per group.
    // 3x3 walks two full channel groups per pass (two adjacent lines per pixel), which halves
    // the strided passes over the input rows.
    let mut ch0 = 0;
    if KH == 3 && KW == 3 {
        while ch0 + 2 * L <= c {
            // SAFETY: forwarded preconditions; channels ch0..ch0 + 32 are inside c.
            unsafe { pair::<KH, KW, SW>(s, input, w, bias, ch0, lo, hi, clamp, post, out, rows.clone()) };
            ch0 += 2 * L;
        }
    }
    for ch in (ch0..c).step_by(L) {
        let mask: u16 = ((1u32 << (c - ch).min(L)) - 1) as u16;
        // SAFETY: weights hold ceil(c / 16) * taps * 16 values (checked by the caller); bias
        // has c values and the mask limits lanes to ch..c.
        let (gw, bv) = unsafe { (wp.add(ch * taps), ld(mask, bp.add(ch))) };
        let mut wv = [_mm512_setzero_ps(); MAX_TAPS];
        if fixed {
            for (t, x) in wv.iter_mut().enumerate().take(taps) {
                // SAFETY: as above, tap t of the group is inside the packed weights.
                *x = unsafe { _mm512_loadu_ps(gw.add(t * L)) };
            }
        }
        for (ri, oy) in rows.clone().enumerate() {
            let iy0 = (oy * s.sh) as isize - s.pad.top as isize;
            // Kernel rows inside the image: ky0..ky1.
            let ky0 = (-iy0).clamp(0, kh as isize) as usize;
            let ky1 = (s.h as isize - iy0).clamp(ky0 as isize, kh as isize) as usize;
            // SAFETY (whole row): input rows are read only for ky in ky0..ky1 (inside the image)
            // and input columns only for ox in the interior range (all taps inside by
            // construction of interior_x) or after a per-tap check; outputs are pixels of the
            // requested rows, lanes limited by mask.
            unsafe {
                let mut ox = 0;
                while ox < s.ow {
                    let ix0 = (ox * sw) as isize - s.pad.left as isize;
                    if fixed && ox >= ox_lo {
                        let rp = ip.add(ix0 as usize * c + ch);
                        let dst = op.add((ri * s.ow + ox) * c + ch);
                        let rs = s.w * c;
                        let blk = BlockArgs { rp, iy0, ky0, ky1, rs, c, dst, mask, bv, lo, hi, clamp };
                        // Eight pixels (eight FMA chains) hide the FMA latency on 3x3 stride 1;
                        // wider taps or strides fall back to PX (register and column budget).
                        if KH == 3 && KW == 3 && SW == 1 && ox + 2 * PX <= ox_hi {
                            block::<KH, KW, SW, { 2 * PX }>(&blk, &wv);
                            ox += 2 * PX;
                            continue;
                        }
                        // Six pixels at 3x3 stride 2: 13 input columns, 6 chains.
                        if KH == 3 && KW == 3 && SW == 2 && ox + 6 <= ox_hi {
                            block::<KH, KW, SW, 6>(&blk, &wv);
                            ox += 6;
                            continue;
                        }
                        if ox + PX <= ox_hi {
                            block::<KH, KW, SW, PX>(&blk, &wv);
                            ox += PX;
                            continue;
                        }
                        // Interior leftovers: unchecked taps, two chains when possible.
                        if ox + 2 <= ox_hi {
                            block::<KH, KW, SW, 2>(&blk, &wv);
                            ox += 2;
                            continue;
                        }
                        if ox < ox_hi {
                            block::<KH, KW, SW, 1>(&blk, &wv);
                            ox += 1;
                            continue;
                        }
                    }
                    let dst = op.add((ri * s.ow + ox) * c + ch);
                    if fixed {
                        let e = EdgeArgs { ip: ip.add(ch), iy0, ix0, ky0, ky1, w: s.w, c, mask };
                        finish(dst, mask, edge::<KH, KW>(&e, bv, &wv), lo, hi, clamp);
                        ox += 1;
                        continue;
                    }
                    let mut acc = bv;
                    for ky in ky0..ky1 {
                        let iy = (iy0 + ky as isize) as usize;
                        for kx in 0..kw {
                            let ix = ix0 + kx as isize;
                            if ix < 0 || ix >= s.w as isize {
                                continue;
                            }
                            let x = ld(mask, ip.add((iy * s.w + ix as usize) * c + ch));
                            acc = _mm512_fmadd_ps(x, _mm512_loadu_ps(gw.add((ky * kw + kx) * L)), acc);
                        }
                    }
                    finish(dst, mask, acc, lo, hi, clamp);
                    ox += 1;
                }
                // One call per row and group (the call clobbers the weight registers).
                if let Some(p) = post {
                    let o = op.add(ri * s.ow * c + ch);
                    crate::f32::act::post_block512::<1>(p.act, p.scale_at(ch), o, c, s.ow, &[mask]);
                }
            }
        }
    }
}

/// What [`block`] needs: the input pixel at `(0, ix0)` of the block's first column (`rp`, rows
/// `rs` apart, the image row of kernel row `ky` is `iy0 + ky`), the valid kernel rows
/// `ky0..ky1`, the pixel stride `c`, the output pixel `dst`, the lane mask and epilogue values
/// (bias, clamp bounds and whether to clamp).
#[cfg(target_arch = "x86_64")]
struct BlockArgs {
    rp: *const f32,
    iy0: isize,
    ky0: usize,
    ky1: usize,
    rs: usize,
    c: usize,
    dst: *mut f32,
    mask: u16,
    bv: __m512,
    lo: __m512,
    hi: __m512,
    clamp: bool,
}

/// `P` interior output pixels of one channel group (all taps inside the row): `P` independent
/// FMA chains, each over the in-bounds kernel rows in `(ky, kx)` order, sharing column loads.
///
/// # Safety
/// Every input column `(P - 1) * SW + KW` of the block, in kernel rows `ky0..ky1`, and the `P`
/// output pixels are valid for the lanes of `mask`; the CPU supports AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn block<const KH: usize, const KW: usize, const SW: usize, const P: usize>(
    b: &BlockArgs,
    wv: &[__m512; MAX_TAPS],
) {
    let mut acc = [b.bv; P];
    // SAFETY: forwarded to the caller (rows ky0..ky1 are inside the image, columns inside the
    // row, masked lanes inside the channel count).
    unsafe {
        for ky in 0..KH {
            if ky < b.ky0 || ky >= b.ky1 {
                continue;
            }
            let rp = b.rp.add(((b.iy0 + ky as isize) as usize) * b.rs);
            let mut xs = [_mm512_setzero_ps(); MAX_COLS];
            for (q, x) in xs.iter_mut().enumerate().take((P - 1) * SW + KW) {
                *x = ld(b.mask, rp.add(q * b.c));
            }
            for kx in 0..KW {
                for (j, a) in acc.iter_mut().enumerate() {
                    *a = _mm512_fmadd_ps(xs[j * SW + kx], wv[ky * KW + kx], *a);
                }
            }
        }
        for (j, a) in acc.iter().enumerate() {
            finish(b.dst.add(j * b.c), b.mask, *a, b.lo, b.hi, b.clamp);
        }
    }
}

/// What [`edge`] needs: the group's first channel at pixel `(0, 0)` (`ip`), the image row and
/// column of tap `(0, 0)` (`iy0`, `ix0`), the valid kernel rows `ky0..ky1`, the image width
/// `w`, the pixel stride `c` and the lane mask.
#[cfg(target_arch = "x86_64")]
struct EdgeArgs {
    ip: *const f32,
    iy0: isize,
    ix0: isize,
    ky0: usize,
    ky1: usize,
    w: usize,
    c: usize,
    mask: u16,
}

/// One border output pixel of a compile-time `KH x KW` kernel: `bias` plus the in-bounds taps
/// in `(ky, kx)` order (the chain [`block`] computes), with the weights in registers and the
/// column checks unrolled.
///
/// # Safety
/// Kernel rows `ky0..ky1` are inside the image; the taps read are checked against `w`; the CPU
/// supports AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn edge<const KH: usize, const KW: usize>(
    e: &EdgeArgs,
    bias: __m512,
    wv: &[__m512; MAX_TAPS],
) -> __m512 {
    let mut acc = bias;
    for ky in 0..KH {
        if ky < e.ky0 || ky >= e.ky1 {
            continue;
        }
        let iy = (e.iy0 + ky as isize) as usize;
        for kx in 0..KW {
            let ix = e.ix0 + kx as isize;
            if ix < 0 || ix >= e.w as isize {
                continue;
            }
            // SAFETY: row iy and column ix are inside the image (checked above), lanes limited
            // by the mask.
            let x = unsafe { ld(e.mask, e.ip.add((iy * e.w + ix as usize) * e.c)) };
            acc = _mm512_fmadd_ps(x, wv[ky * KW + kx], acc);
        }
    }
    acc
}

/// [`body`] for the two full channel groups `ch..ch + 32` of a compile-time 3x3 kernel: interior pixels four at a time for both groups ([`block_pair`]), leftovers and
/// borders per group with [`block`] and [`edge`]; the same chains as [`body`].
///
/// # Safety
/// See [`super::DwFn`]; `ch + 32 <= s.c`; `KH * KW <= MAX_TAPS`; the CPU supports AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)] // body's arguments plus the channel and epilogue values
unsafe fn pair<const KH: usize, const KW: usize, const SW: usize>(
    s: &DwShape,
    input: &[f32],
    w: &PackedDw,
    bias: &[f32],
    ch: usize,
    lo: __m512,
    hi: __m512,
    clamp: bool,
    post: Option<crate::f32::act::Post>,
    out: &mut [f32],
    rows: Range<usize>,
) {
    let (c, taps, mask) = (s.c, KH * KW, u16::MAX);
    let (ox_lo, ox_hi) = interior_x(s);
    let (ip, wp, bp, op) = (input.as_ptr(), w.data.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
    let mut wa = [_mm512_setzero_ps(); MAX_TAPS];
    let mut wb = [_mm512_setzero_ps(); MAX_TAPS];
    // SAFETY: groups ch / 16 and ch / 16 + 1 are whole and inside the packed weights and bias.
    let (bva, bvb) = unsafe {
        for t in 0..taps {
            wa[t] = _mm512_loadu_ps(wp.add(ch * taps + t * L));
            wb[t] = _mm512_loadu_ps(wp.add((ch + L) * taps + t * L));
        }
        (_mm512_loadu_ps(bp.add(ch)), _mm512_loadu_ps(bp.add(ch + L)))
    };
    for (ri, oy) in rows.enumerate() {
        let iy0 = (oy * s.sh) as isize - s.pad.top as isize;
        let ky0 = (-iy0).clamp(0, KH as isize) as usize;
        let ky1 = (s.h as isize - iy0).clamp(ky0 as isize, KH as isize) as usize;
        // SAFETY (whole row): as in `body`, for the 32 channels ch..ch + 32.
        unsafe {
            let mut ox = 0;
            while ox < s.ow {
                let ix0 = (ox * SW) as isize - s.pad.left as isize;
                let dst = op.add((ri * s.ow + ox) * c + ch);
                if ox >= ox_lo && ox < ox_hi {
                    let rp = ip.add(ix0 as usize * c + ch);
                    let rs = s.w * c;
                    let a = BlockArgs { rp, iy0, ky0, ky1, rs, c, dst, mask, bv: bva, lo, hi, clamp };
                    let b = BlockArgs { rp: rp.add(L), dst: dst.add(L), bv: bvb, ..a };
                    if ox + PX <= ox_hi {
                        block_pair::<KH, KW, SW, PX>(&a, &b, &wa, &wb);
                        ox += PX;
                    } else if ox + 2 <= ox_hi {
                        block::<KH, KW, SW, 2>(&a, &wa);
                        block::<KH, KW, SW, 2>(&b, &wb);
                        ox += 2;
                    } else {
                        block::<KH, KW, SW, 1>(&a, &wa);
                        block::<KH, KW, SW, 1>(&b, &wb);
                        ox += 1;
                    }
                    continue;
                }
                let e = EdgeArgs { ip: ip.add(ch), iy0, ix0, ky0, ky1, w: s.w, c, mask };
                finish(dst, mask, edge::<KH, KW>(&e, bva, &wa), lo, hi, clamp);
                let e = EdgeArgs { ip: ip.add(ch + L), ..e };
                finish(dst.add(L), mask, edge::<KH, KW>(&e, bvb, &wb), lo, hi, clamp);
                ox += 1;
            }
            if let Some(p) = post {
                let o = op.add(ri * s.ow * c + ch);
                crate::f32::act::post_block512::<1>(p.act, p.scale_at(ch), o, c, s.ow, &[mask]);
                crate::f32::act::post_block512::<1>(p.act, p.scale_at(ch + L), o.add(L), c, s.ow, &[mask]);
            }
        }
    }
}

/// [`block`] for two channel groups at once (`a` and `b`, the same pixels `L` channels apart):
/// each column of both groups loaded once, the same chains as two [`block`] calls.
///
/// # Safety
/// As [`block`], for both `a` and `b`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn block_pair<const KH: usize, const KW: usize, const SW: usize, const P: usize>(
    a: &BlockArgs,
    b: &BlockArgs,
    wa: &[__m512; MAX_TAPS],
    wb: &[__m512; MAX_TAPS],
) {
    let mut acc_a = [a.bv; P];
    let mut acc_b = [b.bv; P];
    // SAFETY: forwarded to the caller.
    unsafe {
        for ky in 0..KH {
            if ky < a.ky0 || ky >= a.ky1 {
                continue;
            }
            let off = ((a.iy0 + ky as isize) as usize) * a.rs;
            let (ra, rb) = (a.rp.add(off), b.rp.add(off));
            for q in 0..(P - 1) * SW + KW {
                let xa = ld(a.mask, ra.add(q * a.c));
                let xb = ld(b.mask, rb.add(q * b.c));
                // Column q is tap kx = q - j * SW of pixel j: taps of each pixel in kx order.
                for j in 0..P {
                    if q >= j * SW && q - j * SW < KW {
                        let t = ky * KW + q - j * SW;
                        acc_a[j] = _mm512_fmadd_ps(xa, wa[t], acc_a[j]);
                        acc_b[j] = _mm512_fmadd_ps(xb, wb[t], acc_b[j]);
                    }
                }
            }
        }
        for j in 0..P {
            finish(a.dst.add(j * a.c), a.mask, acc_a[j], a.lo, a.hi, a.clamp);
            finish(b.dst.add(j * b.c), b.mask, acc_b[j], b.lo, b.hi, b.clamp);
        }
    }
}

/// # Safety
/// Never called: the variant that reaches it needs a CPU feature that is never detected off
/// x86-64 (the stub only keeps the variant table the same on every target).
#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)] // the DwFn signature
unsafe fn body<const KH: usize, const KW: usize, const SW: usize>(
    _: &DwShape,
    _: &[f32],
    _: &PackedDw,
    _: &[f32],
    _: Activation,
    _: Option<&[f32]>,
    _: &mut [f32],
    _: Range<usize>,
) {
    unreachable!("AVX-512 is never detected off x86-64")
}
