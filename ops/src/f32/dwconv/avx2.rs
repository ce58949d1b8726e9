//! AVX2 + FMA depthwise convolution: 8 channels per ymm, one channel group at a time over a
//! chunk of output rows, blocks of output pixels that stream each input column into every
//! accumulator that needs it.
//!
//! Why it wins: per block of `P` pixels and kernel row, the interior loop loads the row's `KW`
//! weights and `(P - 1) * SW + KW` input columns once each and issues `P * KW` FMAs on `P`
//! independent chains; the border blocks are the same code with a per-column bounds check.
//! Full channel groups use plain loads and stores (`vmaskmovps` stores are microcoded on AMD
//! Zen); only a partial last group is masked. Indicative figures are in the docs of `VARIANT`.
// Off x86-64 only the stubs of this file are reachable; its x86 helpers stay compiled.
#![cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]

#[cfg(target_arch = "x86_64")]
use super::interior_x;
use super::{DwShape, DwVariant, PackedDw};
use crate::{Activation, Isa};
use std::ops::Range;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

const L: usize = 8;

/// `f32_dwconv_c8_avx2`.
///
/// Indicative (AMD EPYC Zen 3, family 25 model 1, min of 300 short runs on a shared 2-core VM,
/// ReLU6, padding k/2, 64-byte-aligned data; us, before this design -> after): 112x112x32 s1
/// 181 -> 133, 112x112x96 s2 210 -> 174, 56x56x144 s1 201 -> 157, s2 70 -> 62, 28x28x192 s1
/// 76 -> 55, s2 28 -> 23, 14x14x576 s1 69 -> 45, 7x7x960 s1 45 -> 22, 12x12x144 s1 12.5 -> 6.5,
/// 8x8x576 s1 27 -> 15.6 (band-sized shapes, in L2: 1.7-2x). What mattered: walking two channel
/// groups per pass (whole 64-byte lines while in L1), streamed column blocks without the
/// per-tap border path, and full unrolling of the column loop (LLVM kept the weights on the
/// stack otherwise). Prefetching the next rows and four groups per pass did not help.
pub(super) const VARIANT: DwVariant = DwVariant { name: "f32_dwconv_c8_avx2", isa: Isa::Avx2, lanes: L, run };

/// # Safety
/// See [`super::DwFn`]; the CPU supports AVX2 and FMA.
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
    // SAFETY: forwarded preconditions; each arm's constants equal the shape's kh, kw, sw.
    unsafe {
        match (s.kh, s.kw, s.sw) {
            (3, 3, 1) => body::<3, 3, 1, P3S1>(s, input, w, bias, act, scale, out, rows),
            (3, 3, 2) => body::<3, 3, 2, P3S2>(s, input, w, bias, act, scale, out, rows),
            (5, 5, 1) => body::<5, 5, 1, P5>(s, input, w, bias, act, scale, out, rows),
            (5, 5, 2) => body::<5, 5, 2, P5>(s, input, w, bias, act, scale, out, rows),
            _ => generic(s, input, w, bias, act, scale, out, rows),
        }
    }
}

/// Pixels per block on 3x3 stride 1: `P3S1` accumulators + 3 weights + columns in 16 ymm.
const P3S1: usize = 8;
/// Pixels per block on 3x3 stride 2.
const P3S2: usize = 8;
/// Pixels per block on 5x5 (5 weights of a kernel row + 8 accumulators + columns).
const P5: usize = 8;
/// Bytes of input and output rows one chunk of output rows should touch: each channel group
/// walks the whole chunk, so the chunk stays in L2 (512 KiB on Zen 3) for the other groups.
const CHUNK_BYTES: usize = 256 << 10;

/// Load of the channel lanes of one pixel: all eight when `FULL`, else the lanes of `mask`.
///
/// # Safety
/// `p` is valid for eight values when `FULL`, else for the lanes set in `mask`; the CPU
/// supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn ld<const FULL: bool>(mask: __m256i, p: *const f32) -> __m256 {
    // SAFETY: forwarded to the caller; masked-off lanes are not accessed.
    unsafe { crate::f32::ymm::load::<FULL>(p, mask) }
}

/// `min(hi, max(lo, acc))` stored at `p` (`acc` already holds the bias): all eight lanes when
/// `FULL`, else the lanes of `mask`.
///
/// # Safety
/// `p` is valid for writing eight values when `FULL`, else the lanes set in `mask`; the CPU
/// supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn finish<const FULL: bool>(p: *mut f32, mask: __m256i, acc: __m256, lo: __m256, hi: __m256) {
    // max(lo, y) / min(hi, y) return y when y is NaN, as Activation::apply does.
    let y = _mm256_min_ps(hi, _mm256_max_ps(lo, acc));
    // SAFETY: forwarded to the caller; masked-off lanes are not accessed.
    unsafe { crate::f32::ymm::store::<FULL>(p, mask, y) }
}

/// The kernel body for a compile-time `KH x KW` kernel at horizontal stride `SW`, `P` pixels
/// per block: output rows in chunks that fit L2, and within a chunk one channel group at a time
/// over all its rows (the group's `KH` input rows stay in L1 from one output row to the next).
/// Full groups run [`group`] with plain loads and stores, a partial last group with masks.
///
/// # Safety
/// See [`super::DwFn`]; the CPU supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)] // the DwFn signature
unsafe fn body<const KH: usize, const KW: usize, const SW: usize, const P: usize>(
    s: &DwShape,
    input: &[f32],
    w: &PackedDw,
    bias: &[f32],
    act: Activation,
    scale: Option<&[f32]>,
    out: &mut [f32],
    rows: Range<usize>,
) {
    let c = s.c;
    let (ox_lo, ox_hi) = interior_x(s);
    let (lo, hi) = act.bounds();
    let post = crate::f32::act::Post::new(act, scale);
    let row_bytes = (s.sh * s.w + s.ow) * c * 4;
    let chunk = (CHUNK_BYTES / row_bytes.max(1)).max(1);
    let mut r0 = rows.start;
    while r0 < rows.end {
        let r1 = (r0 + chunk).min(rows.end);
        let mut ch = 0;
        while ch < c {
            let n = (c - ch).min(L);
            // Two full groups per pass when there are: both halves of each 64-byte line.
            let ng = if ch + 2 * L <= c { 2 } else { 1 };
            // SAFETY (pointers): the weights hold ceil(c / 8) * KH * KW * 8 values and the
            // bias c values (checked by the caller); group ch / 8 starts inside both. Output
            // row r0 is row r0 - rows.start of `out`.
            let g = unsafe {
                Group {
                    ip: input.as_ptr().add(ch),
                    gw: w.data.as_ptr().add(ch * KH * KW),
                    bp: bias.as_ptr().add(ch),
                    op: out.as_mut_ptr().add((r0 - rows.start) * s.ow * c + ch),
                    h: s.h,
                    w: s.w,
                    c,
                    ow: s.ow,
                    sh: s.sh,
                    top: s.pad.top,
                    left: s.pad.left,
                    ox_lo,
                    ox_hi,
                    mask: _mm256_cmpgt_epi32(
                        _mm256_set1_epi32(n as i32),
                        _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
                    ),
                    lo: _mm256_set1_ps(lo),
                    hi: _mm256_set1_ps(hi),
                    ng,
                    post: post.map(|p| p.act),
                    scale: post.map_or(std::ptr::null(), |p| p.scale_at(ch)),
                }
            };
            // SAFETY: forwarded preconditions; FULL only when the groups have eight channels.
            unsafe {
                if n == L {
                    group::<KH, KW, SW, P, true>(&g, r0..r1);
                } else {
                    group::<KH, KW, SW, P, false>(&g, r0..r1);
                }
            }
            ch += ng * L;
        }
        r0 = r1;
    }
}

/// One channel group of [`body`]: its first input value `ip` (pixel (0, 0)), packed weights
/// `gw`, bias `bp`, its first output value `op` (first row of the chunk), the image and output
/// geometry, the interior output columns `ox_lo..ox_hi`, the lane mask and clamp bounds.
#[cfg(target_arch = "x86_64")]
struct Group {
    ip: *const f32,
    gw: *const f32,
    bp: *const f32,
    op: *mut f32,
    h: usize,
    w: usize,
    c: usize,
    ow: usize,
    sh: usize,
    top: usize,
    left: usize,
    ox_lo: usize,
    ox_hi: usize,
    mask: __m256i,
    lo: __m256,
    hi: __m256,
    /// Groups walked together (1 or 2, the second `L` channels after the first): each block
    /// position computes both, so the second finds the input lines in L1.
    ng: usize,
    /// The activation of the pass after the store of each row
    /// ([`crate::f32::act::post_block256`]), if there is a pass.
    post: Option<Activation>,
    /// The multiplier of the group's first channel, or null.
    scale: *const f32,
}

/// Output rows `rows` of one channel group: the interior columns of each row in unchecked
/// blocks of `P`, 4, 2 and 1 pixels, the border columns one pixel at a time, column-checked.
///
/// # Safety
/// The pointers of `g` are valid as [`Group`] describes for the rows `rows` (output row
/// `rows.start` at `g.op`); lanes outside `g.mask` are not accessed unless `FULL`; the CPU
/// supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline(never)]
unsafe fn group<const KH: usize, const KW: usize, const SW: usize, const P: usize, const FULL: bool>(
    g: &Group,
    rows: Range<usize>,
) {
    for (ri, oy) in rows.enumerate() {
        let iy0 = (oy * g.sh) as isize - g.top as isize;
        // Kernel rows inside the image: ky0..ky1.
        let ky0 = (-iy0).clamp(0, KH as isize) as usize;
        let ky1 = (g.h as isize - iy0).clamp(ky0 as isize, KH as isize) as usize;
        // SAFETY: row ri of the chunk is inside the output (caller).
        let orow = unsafe { g.op.add(ri * g.ow * g.c) };
        let mut ox = 0;
        // SAFETY: each block covers output pixels ox..ox + PP < ow of this row, reads only
        // kernel rows ky0..ky1 (inside the image) and, unless checked, only columns inside
        // the row (interior_x); checked blocks test every column.
        unsafe {
            while ox < g.ow {
                let b = Block {
                    iy0,
                    ky0,
                    ky1,
                    ix0: (ox * SW) as isize - g.left as isize,
                    dst: orow.add(ox * g.c),
                };
                // Border pixels one at a time with column checks; interior pixels in unchecked
                // blocks of P, 4, 2 or 1.
                if ox < g.ox_lo || ox >= g.ox_hi {
                    pair(g, |gi| block::<KH, KW, SW, 1, FULL, true>(g, &b, gi));
                    ox += 1;
                    continue;
                }
                let n = g.ox_hi - ox;
                let step = if n >= P {
                    pair(g, |gi| block::<KH, KW, SW, P, FULL, false>(g, &b, gi));
                    P
                } else if n >= 4 {
                    pair(g, |gi| block::<KH, KW, SW, 4, FULL, false>(g, &b, gi));
                    4
                } else if n >= 2 {
                    pair(g, |gi| block::<KH, KW, SW, 2, FULL, false>(g, &b, gi));
                    2
                } else {
                    pair(g, |gi| block::<KH, KW, SW, 1, FULL, false>(g, &b, gi));
                    1
                };
                ox += step;
            }
            // One call per row and group (the call clobbers the registers).
            if let Some(act) = g.post {
                for gi in 0..g.ng {
                    let sp = if g.scale.is_null() { g.scale } else { g.scale.add(gi * L) };
                    crate::f32::act::post_block256::<1, FULL>(
                        act,
                        sp,
                        orow.add(gi * L),
                        g.c,
                        g.ow,
                        &[g.mask],
                    );
                }
            }
        }
    }
}

/// Runs `f(gi)` for each group `gi` of the pass (`g.ng` of them).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn pair(g: &Group, mut f: impl FnMut(usize)) {
    f(0);
    if g.ng == 2 {
        f(1);
    }
}

/// One block of [`group`]: image row of kernel row 0 `iy0`, valid kernel rows `ky0..ky1`, image
/// column of the first pixel's tap 0 `ix0`, and the first output pixel `dst`.
#[cfg(target_arch = "x86_64")]
struct Block {
    iy0: isize,
    ky0: usize,
    ky1: usize,
    ix0: isize,
    dst: *mut f32,
}

/// `P` adjacent output pixels of one channel group: for each valid kernel row, its `KW` weights
/// and then each input column `q` of the block loaded once and multiplied into every pixel `j`
/// whose tap `q - j * SW` it is. Each pixel is the FMA chain from the bias over its in-bounds
/// taps in `(ky, kx)` order, then the clamp. With `CHECK`, columns outside the image row
/// are skipped (border blocks); without, all columns are inside.
///
/// # Safety
/// Kernel rows `b.ky0..b.ky1` are inside the image; without `CHECK` the block's
/// `(P - 1) * SW + KW` columns from `b.ix0` are inside the row; the `P` output pixels from
/// `b.dst` are valid for writing; lanes as in [`group`]; the CPU supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn block<
    const KH: usize,
    const KW: usize,
    const SW: usize,
    const P: usize,
    const FULL: bool,
    const CHECK: bool,
>(
    g: &Group,
    b: &Block,
    gi: usize,
) {
    // Group gi of the pass: its channels, weights, bias and outputs gi * L further on.
    let (ip, gw, bp, dst) = (
        g.ip.wrapping_add(gi * L),
        g.gw.wrapping_add(gi * KH * KW * L),
        g.bp.wrapping_add(gi * L),
        b.dst.wrapping_add(gi * L),
    );
    const { assert!((P - 1) * SW + KW <= 24, "cols! below covers 24 columns") };
    // SAFETY: the bias has the group's lanes (caller).
    let mut acc = [unsafe { ld::<FULL>(g.mask, bp) }; P];
    for ky in 0..KH {
        if ky < b.ky0 || ky >= b.ky1 {
            continue;
        }
        let mut wr = [_mm256_setzero_ps(); KW];
        for (kx, x) in wr.iter_mut().enumerate() {
            // SAFETY: tap ky * KW + kx of the group is inside the packed weights.
            *x = unsafe { _mm256_loadu_ps(gw.add((ky * KW + kx) * L)) };
        }
        let iy = (b.iy0 + ky as isize) as usize;
        // Pixel (iy, b.ix0): may lie left of the row (only read after the column check).
        let rp = ip.wrapping_offset((iy * g.w) as isize * g.c as isize + b.ix0 * g.c as isize);
        let cl = Col { rp, ix0: b.ix0, w: g.w, c: g.c, mask: g.mask };
        // One call per column (fully unrolled: LLVM would not unroll a loop of this size, and
        // then kept the weights on the stack); columns past the block's are no-ops.
        macro_rules! cols {
            ($($q:literal)*) => {
                // SAFETY: forwarded to the caller (row iy inside the image, columns checked or
                // interior).
                unsafe { $( col::<KW, SW, P, FULL, CHECK, $q>(&mut acc, &wr, &cl); )* }
            };
        }
        cols!(0 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17 18 19 20 21 22 23);
    }
    // SAFETY: the P output pixels are valid (caller).
    unsafe {
        for (j, a) in acc.iter().enumerate() {
            finish::<FULL>(dst.add(j * g.c), g.mask, *a, g.lo, g.hi);
        }
    }
}

/// One image row of a [`block`]'s kernel row: pixel `(iy, ix0)` at `rp` (may lie outside the
/// row, never read then), the row width `w`, the pixel stride `c` and the lane mask.
#[cfg(target_arch = "x86_64")]
struct Col {
    rp: *const f32,
    ix0: isize,
    w: usize,
    c: usize,
    mask: __m256i,
}

/// Column `Q` of a [`block`]'s kernel row (no-op past the block's `(P - 1) * SW + KW` columns,
/// or with `CHECK` outside the image row): loaded once and multiplied into every pixel `j` whose
/// tap `Q - j * SW` it is, which keeps each pixel's taps in `kx` order.
///
/// # Safety
/// Without `CHECK` column `Q` is inside the row; the row is inside the image; lanes as in
/// [`group`]; the CPU supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn col<
    const KW: usize,
    const SW: usize,
    const P: usize,
    const FULL: bool,
    const CHECK: bool,
    const Q: usize,
>(
    acc: &mut [__m256; P],
    wr: &[__m256; KW],
    cl: &Col,
) {
    if Q >= (P - 1) * SW + KW {
        return;
    }
    if CHECK {
        let ix = cl.ix0 + Q as isize;
        if ix < 0 || ix >= cl.w as isize {
            return;
        }
    }
    // SAFETY: column ix0 + Q of the row is inside the image (checked, or interior: caller).
    let x = unsafe { ld::<FULL>(cl.mask, cl.rp.wrapping_add(Q * cl.c)) };
    for (j, a) in acc.iter_mut().enumerate() {
        if Q >= j * SW && Q - j * SW < KW {
            *a = _mm256_fmadd_ps(x, wr[Q - j * SW], *a);
        }
    }
}

/// Any other kernel size or stride: one pixel at a time, weights read from memory per tap, the
/// same chain (from the bias over the in-bounds taps in `(ky, kx)` order).
///
/// # Safety
/// See [`super::DwFn`]; the CPU supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)] // the DwFn signature
unsafe fn generic(
    s: &DwShape,
    input: &[f32],
    w: &PackedDw,
    bias: &[f32],
    act: Activation,
    scale: Option<&[f32]>,
    out: &mut [f32],
    rows: Range<usize>,
) {
    let (c, kh, kw) = (s.c, s.kh, s.kw);
    let (lo, hi) = act.bounds();
    let (lo, hi) = (_mm256_set1_ps(lo), _mm256_set1_ps(hi));
    let post = crate::f32::act::Post::new(act, scale);
    let (ip, wp, bp, op) = (input.as_ptr(), w.data.as_ptr(), bias.as_ptr(), out.as_mut_ptr());
    for (ri, oy) in rows.enumerate() {
        let iy0 = (oy * s.sh) as isize - s.pad.top as isize;
        let ky0 = (-iy0).clamp(0, kh as isize) as usize;
        let ky1 = (s.h as isize - iy0).clamp(ky0 as isize, kh as isize) as usize;
        for ch in (0..c).step_by(L) {
            let mask = _mm256_cmpgt_epi32(
                _mm256_set1_epi32((c - ch).min(L) as i32),
                _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
            );
            // SAFETY: weights hold ceil(c / 8) * kh * kw * 8 values and bias c values (checked
            // by the caller), the mask limits lanes to ch..c; input rows are read only for ky in
            // ky0..ky1 and columns after a per-tap check; outputs are pixels of the requested
            // rows. Masked accesses only: this path is rare (not in the models).
            unsafe {
                let gw = wp.add(ch * kh * kw);
                let bv = ld::<false>(mask, bp.add(ch));
                for ox in 0..s.ow {
                    let ix0 = (ox * s.sw) as isize - s.pad.left as isize;
                    let mut acc = bv;
                    for ky in ky0..ky1 {
                        let iy = (iy0 + ky as isize) as usize;
                        for kx in 0..kw {
                            let ix = ix0 + kx as isize;
                            if ix < 0 || ix >= s.w as isize {
                                continue;
                            }
                            let x = ld::<false>(mask, ip.add((iy * s.w + ix as usize) * c + ch));
                            let wt = _mm256_loadu_ps(gw.add((ky * kw + kx) * L));
                            acc = _mm256_fmadd_ps(x, wt, acc);
                        }
                    }
                    finish::<false>(op.add((ri * s.ow + ox) * c + ch), mask, acc, lo, hi);
                }
                if let Some(p) = post {
                    let o = op.add(ri * s.ow * c + ch);
                    crate::f32::act::post_block256::<1, false>(p.act, p.scale_at(ch), o, c, s.ow, &[mask]);
                }
            }
        }
    }
}

/// # Safety
/// Never callable: AVX2 is never detected off x86-64.
#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)] // the DwFn signature
unsafe fn body<const KH: usize, const KW: usize, const SW: usize, const P: usize>(
    _: &DwShape,
    _: &[f32],
    _: &PackedDw,
    _: &[f32],
    _: Activation,
    _: Option<&[f32]>,
    _: &mut [f32],
    _: Range<usize>,
) {
    unreachable!("AVX2 is never detected off x86-64")
}

/// # Safety
/// Never callable: AVX2 is never detected off x86-64.
#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)] // the DwFn signature
unsafe fn generic(
    _: &DwShape,
    _: &[f32],
    _: &PackedDw,
    _: &[f32],
    _: Activation,
    _: Option<&[f32]>,
    _: &mut [f32],
    _: Range<usize>,
) {
    unreachable!("AVX2 is never detected off x86-64")
}
