//! AVX2 int8 depthwise convolution: 8 channels per ymm (int32 lanes), 2 kernel rows per
//! `vpmaddwd`.
//!
//! For each output row and channel group, the column vector of input column `ix` interleaves,
//! per channel, the int16 values of 2 consecutive kernel rows (`punpcklbw` of the two 8-byte
//! row loads, then `vpmovsxbw`); one `vpmaddwd` against the packed int16 weights of kernel
//! column `kx` adds those 2 taps for 8 channels (products of int8 values: no saturation). The
//! bias is corrected by `−zp_in · Σ w`, so padded rows and columns read `zp_in`. Output pixels
//! go in blocks sharing column vectors (4 at 3x3 stride 1, 2 otherwise); requantisation is
//! vectorised (`Req256`). Channel tails (fewer than 8 left) go through a small stack copy.
// Off x86-64 only the stubs of this file are reachable; its x86 helpers stay compiled.
#![cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]

use super::{PackedQDw, QDwVariant};
use crate::f32::dwconv::DwShape;
use crate::quant::Requant;
use crate::Isa;
use std::ops::Range;

#[cfg(target_arch = "x86_64")]
use super::vreq::Req256;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// `i8_dwconv_c8r2_avx2`.
pub(super) const VARIANT: QDwVariant =
    QDwVariant { name: "i8_dwconv_c8r2_avx2", isa: Isa::Avx2, lanes: L, rgroup: 2, run };

const L: usize = 8;
/// Largest kernel height handled (taller kernels run the reference loop).
const MAX_ROWS: usize = 32;
/// Room for the `(P − 1) · SW + KW` column vectors of one block.
const MAX_COLS: usize = 8;
/// Room for the fixed kernels' weight vectors (`KW · ceil(KH / 2)`).
const MAX_W: usize = 15;

/// # Safety
/// See [`super::QDwFn`]; the CPU supports AVX2.
#[allow(clippy::too_many_arguments)]
unsafe fn run(
    s: &DwShape,
    input: &[i8],
    zp: i32,
    w: &PackedQDw,
    bias: &[i32],
    rq: &Requant,
    out: &mut [i8],
    rows: Range<usize>,
) {
    #[cfg(target_arch = "x86_64")]
    {
        if s.kh > MAX_ROWS {
            return super::scalar::qdwconv(s, input, zp, w, bias, rq, out, rows);
        }
        // SAFETY: forwarded preconditions; each arm's constants equal the shape's kh, kw, sw
        // (0 = read them from the shape).
        unsafe {
            match (s.kh, s.kw, s.sw) {
                (3, 3, 1) if row_cols(s, 1) <= MAX_COLS3 => body3::<1>(s, input, zp, w, bias, rq, out, rows),
                (3, 3, 2) if row_cols(s, 2) <= MAX_COLS3 => body3::<2>(s, input, zp, w, bias, rq, out, rows),
                (3, 3, 1) => body::<3, 3, 1>(s, input, zp, w, bias, rq, out, rows),
                (3, 3, 2) => body::<3, 3, 2>(s, input, zp, w, bias, rq, out, rows),
                (5, 5, 1) => body::<5, 5, 1>(s, input, zp, w, bias, rq, out, rows),
                (5, 5, 2) => body::<5, 5, 2>(s, input, zp, w, bias, rq, out, rows),
                _ => body::<0, 0, 0>(s, input, zp, w, bias, rq, out, rows),
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (s, input, zp, w, bias, rq, out, rows);
        unreachable!("AVX2 kernel on a non-x86 target");
    }
}

/// Per kernel row slot a base pointer (input row at column 0, channel `ch`; or the zero-point
/// row) and column stride (`c`, or 0), the image width, left padding, output row pointer, the
/// channel count of this group, and constants.
#[cfg(target_arch = "x86_64")]
struct Args {
    rp: [*const i8; MAX_ROWS],
    cs: [usize; MAX_ROWS],
    w: isize,
    pad_left: isize,
    c: usize,
    dst: *mut i8,
    n: usize,
    zq: __m256i,
    bv: __m256i,
}

/// 8 bytes at `p` (only the first `n` read; the rest 0).
///
/// # Safety
/// `p` is valid for `n <= 8` bytes; the CPU supports AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn load8(p: *const i8, n: usize) -> __m128i {
    // SAFETY: forwarded to the caller; the partial path copies n bytes to the stack.
    unsafe {
        if n == L {
            _mm_loadl_epi64(p as *const __m128i)
        } else {
            let mut b = [0i8; 16];
            std::ptr::copy_nonoverlapping(p, b.as_mut_ptr(), n);
            _mm_loadu_si128(b.as_ptr() as *const __m128i)
        }
    }
}

/// The column vector of image column `ix` (inside the image) for kernel rows `2r .. 2r + n`.
///
/// # Safety
/// Rows `2r .. 2r + n` of `a` are valid for column `ix` and `a.n` channels; AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn column(a: &Args, r: usize, n: usize, ix: usize) -> __m256i {
    let j = 2 * r;
    // SAFETY: forwarded to the caller.
    unsafe {
        let x0 = load8(a.rp[j].add(ix * a.cs[j]), a.n);
        let x1 = if n > 1 { load8(a.rp[j + 1].add(ix * a.cs[j + 1]), a.n) } else { _mm_setzero_si128() };
        _mm256_cvtepi8_epi16(_mm_unpacklo_epi8(x0, x1))
    }
}

/// Requantises `acc` and stores the group's `a.n` bytes at `p`.
///
/// # Safety
/// `p` is valid for `a.n` bytes; AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn store(a: &Args, req: &Req256, p: *mut i8, acc: __m256i) {
    // SAFETY: forwarded to the caller.
    unsafe {
        let y = req.apply(acc);
        let h = _mm_packs_epi32(_mm256_castsi256_si128(y), _mm256_extracti128_si256::<1>(y));
        let b = _mm_packs_epi16(h, h);
        if a.n == L {
            _mm_storel_epi64(p as *mut __m128i, b);
        } else {
            let mut t = [0i8; 16];
            _mm_storeu_si128(t.as_mut_ptr() as *mut __m128i, b);
            std::ptr::copy_nonoverlapping(t.as_ptr(), p, a.n);
        }
    }
}

/// The kernel body, monomorphised for `KH x KW` taps at horizontal stride `SW` (`0` = generic).
///
/// # Safety
/// See [`super::QDwFn`]; `s.kh <= MAX_ROWS`; the CPU supports AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn body<const KH: usize, const KW: usize, const SW: usize>(
    s: &DwShape,
    input: &[i8],
    zp: i32,
    w: &PackedQDw,
    bias: &[i32],
    rq: &Requant,
    out: &mut [i8],
    rows: Range<usize>,
) {
    let fixed = KH != 0;
    let (kh, kw) = (s.kh, s.kw);
    let nr = kh.div_ceil(2);
    let c = s.c;
    let zrow = [zp as i8; L];
    let zq = _mm256_set1_epi16(zp as i16);
    let corr = _mm256_set1_epi32(zp);
    let (ip, wp, op) = (input.as_ptr(), w.data.as_ptr(), out.as_mut_ptr());
    for (ri, oy) in rows.enumerate() {
        let iy0 = (oy * s.sh) as isize - s.pad.top as isize;
        for ch in (0..c).step_by(L) {
            let n = (c - ch).min(L);
            // SAFETY (whole group): bias has c values (a partial group is copied), wsum has
            // ceil(c / 8) * 8; the requant vectors hold c channels when per channel; row
            // pointers are image rows inside 0..h (at channel ch) or the zero-point row
            // (stride 0), read for n channels; columns only inside 0..w; the weights of group
            // ch / 8 are kw * nr vectors of 16 bytes at ch * kw * nr * 2; outputs are pixels
            // of the requested rows, n channels.
            unsafe {
                let mut bb = [0i32; L];
                bb[..n].copy_from_slice(&bias[ch..ch + n]);
                let b = _mm256_loadu_si256(bb.as_ptr() as *const __m256i);
                let ws = _mm256_loadu_si256(w.wsum.as_ptr().add(ch) as *const __m256i);
                let bv = _mm256_sub_epi32(b, _mm256_mullo_epi32(ws, corr));
                let req = Req256::load(rq, ch, n);
                let mut rp = [zrow.as_ptr(); MAX_ROWS];
                let mut cs = [0usize; MAX_ROWS];
                for ky in 0..kh {
                    let iy = iy0 + ky as isize;
                    if iy >= 0 && iy < s.h as isize {
                        rp[ky] = ip.add(iy as usize * s.w * c + ch);
                        cs[ky] = c;
                    }
                }
                let a = Args {
                    rp,
                    cs,
                    w: s.w as isize,
                    pad_left: s.pad.left as isize,
                    c,
                    dst: op.add(ri * s.ow * c + ch),
                    n,
                    zq,
                    bv,
                };
                let gw = wp.add(ch * kw * nr * 2);
                if !fixed {
                    for ox in 0..s.ow {
                        pixel_generic(&a, &req, gw, s, ox);
                    }
                    continue;
                }
                let mut wv = [_mm256_setzero_si256(); MAX_W];
                for (t, x) in wv.iter_mut().enumerate().take(kw * nr) {
                    *x = _mm256_cvtepi8_epi16(_mm_loadu_si128(gw.add(t * 16) as *const __m128i));
                }
                let mut ox = 0;
                while ox < s.ow {
                    let left = s.ow - ox;
                    if KH == 3 && KW == 3 && SW == 1 && left >= 4 {
                        block::<4, KH, KW, SW>(&a, &req, &wv, ox);
                        ox += 4;
                    } else if left >= 2 {
                        block::<2, KH, KW, SW>(&a, &req, &wv, ox);
                        ox += 2;
                    } else {
                        block::<1, KH, KW, SW>(&a, &req, &wv, ox);
                        ox += 1;
                    }
                }
            }
        }
    }
}

/// `P` output pixels from `ox` of one channel group, sharing column vectors.
///
/// # Safety
/// As [`body`] (the pixels `ox .. ox + P` are inside the output row).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn block<const P: usize, const KH: usize, const KW: usize, const SW: usize>(
    a: &Args,
    req: &Req256,
    wv: &[__m256i; MAX_W],
    ox: usize,
) {
    let nr = KH.div_ceil(2);
    let ncol = (P - 1) * SW + KW;
    let ix0 = (ox * SW) as isize - a.pad_left;
    let mut acc = [a.bv; P];
    // SAFETY: forwarded to the caller; columns are read only inside the image.
    unsafe {
        for r in 0..nr {
            let n = (KH - 2 * r).min(2);
            let mut q = [a.zq; MAX_COLS];
            for (col, x) in q.iter_mut().enumerate().take(ncol) {
                let ix = ix0 + col as isize;
                if ix >= 0 && ix < a.w {
                    *x = column(a, r, n, ix as usize);
                }
            }
            for kx in 0..KW {
                let wt = wv[kx * nr + r];
                for (p, y) in acc.iter_mut().enumerate() {
                    *y = _mm256_add_epi32(*y, _mm256_madd_epi16(q[p * SW + kx], wt));
                }
            }
        }
        for (p, y) in acc.iter().enumerate() {
            store(a, req, a.dst.add((ox + p) * a.c), *y);
        }
    }
}

/// One output pixel for any kernel size and stride (weights read from memory).
///
/// # Safety
/// As [`body`] (`ox < s.ow`; `gw` is the channel group's packed weights).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn pixel_generic(a: &Args, req: &Req256, gw: *const i8, s: &DwShape, ox: usize) {
    let nr = s.kh.div_ceil(2);
    let ix0 = (ox * s.sw) as isize - a.pad_left;
    let mut acc = a.bv;
    // SAFETY: forwarded to the caller; columns are read only inside the image; weight vector
    // (kx, r) is at (kx * nr + r) * 16 inside the group's kw * nr vectors.
    unsafe {
        for kx in 0..s.kw {
            let ix = ix0 + kx as isize;
            for r in 0..nr {
                let q =
                    if ix >= 0 && ix < a.w { column(a, r, (s.kh - 2 * r).min(2), ix as usize) } else { a.zq };
                let wt = _mm256_cvtepi8_epi16(_mm_loadu_si128(gw.add((kx * nr + r) * 16) as *const __m128i));
                acc = _mm256_add_epi32(acc, _mm256_madd_epi16(q, wt));
            }
        }
        store(a, req, a.dst.add(ox * a.c), acc);
    }
}

// ---------------------------------------------------------------------------------------------
// 3x3 kernels: the column vectors of a whole output row, then branch-free pixels.

/// Most column vectors of one output row of the 3x3 path (`(ow − 1) · SW + 3`); wider rows
/// take the blocked [`body`].
#[cfg(target_arch = "x86_64")]
const MAX_COLS3: usize = 232;

/// Input columns (padding included) that one output row of a 3x3 kernel at stride `sw` reads.
#[cfg(target_arch = "x86_64")]
fn row_cols(s: &DwShape, sw: usize) -> usize {
    s.ow.saturating_sub(1) * sw + 3
}

/// One output row and channel group of the 3x3 path.
#[cfg(target_arch = "x86_64")]
struct Row3 {
    /// Input rows `iy0 .. iy0 + 3` at channel `ch` (or the zero-point row), column strides.
    rp: [*const i8; 3],
    cs: [usize; 3],
    /// Image width and left padding.
    w: isize,
    pad_left: isize,
    /// Channel stride of the output and the output row at channel `ch`.
    c: usize,
    dst: *mut i8,
    ow: usize,
    /// Channels of this group (8 unless the last group is partial).
    n: usize,
    /// `(zp, zp)` int16 pairs: a padded column.
    zq: __m256i,
    /// Corrected bias.
    bv: __m256i,
    /// Weights of kernel column `kx`: rows 0 and 1 as int16 pairs, then row 2 paired with 0.
    w01: [__m256i; 3],
    w2: [__m256i; 3],
}

/// The 3x3 depthwise body: per output row and group of 8 channels, every column vector of the
/// row is built once into a stack buffer (rows 0 and 1 interleaved as int16 pairs, row 2
/// paired with zero; `(zp, zp)` for padded columns), then each output pixel is 6 `vpmaddwd`
/// with memory operands, the requantisation and one 8-byte store, with no bounds test.
///
/// # Safety
/// See [`super::QDwFn`]; `s.kh == s.kw == 3`, `s.sw == SW`, `row_cols(s, SW) <= MAX_COLS3`;
/// the CPU supports AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn body3<const SW: usize>(
    s: &DwShape,
    input: &[i8],
    zp: i32,
    w: &PackedQDw,
    bias: &[i32],
    rq: &Requant,
    out: &mut [i8],
    rows: Range<usize>,
) {
    let c = s.c;
    let zrow = [zp as i8; L];
    let corr = _mm256_set1_epi32(zp);
    let single = rq.rounding == crate::quant::Rounding::Single;
    let mut cols = [_mm256_setzero_si256(); 2 * MAX_COLS3];
    let (ip, wp, op) = (input.as_ptr(), w.data.as_ptr(), out.as_mut_ptr());
    for (ri, oy) in rows.enumerate() {
        let iy0 = (oy * s.sh) as isize - s.pad.top as isize;
        for ch in (0..c).step_by(L) {
            let n = (c - ch).min(L);
            // SAFETY (whole group): as in `body` (bias copied for a partial group, wsum padded
            // to whole groups, requant tables per channel, rows inside 0..h or the zero-point
            // row read for n channels, group weights kw * nr = 6 vectors of 16 bytes at
            // ch * 3 * 2 * 2, outputs inside the requested rows).
            unsafe {
                let mut bb = [0i32; L];
                bb[..n].copy_from_slice(&bias[ch..ch + n]);
                let b = _mm256_loadu_si256(bb.as_ptr() as *const __m256i);
                let ws = _mm256_loadu_si256(w.wsum.as_ptr().add(ch) as *const __m256i);
                let req = Req256::load(rq, ch, n);
                let mut rp = [zrow.as_ptr(); 3];
                let mut cs = [0usize; 3];
                for ky in 0..3 {
                    let iy = iy0 + ky as isize;
                    if iy >= 0 && iy < s.h as isize {
                        rp[ky] = ip.add(iy as usize * s.w * c + ch);
                        cs[ky] = c;
                    }
                }
                let gw = wp.add(ch * 3 * 2 * 2);
                let wv = |t: usize| _mm256_cvtepi8_epi16(_mm_loadu_si128(gw.add(t * 16) as *const __m128i));
                let a = Row3 {
                    rp,
                    cs,
                    w: s.w as isize,
                    pad_left: s.pad.left as isize,
                    c,
                    dst: op.add(ri * s.ow * c + ch),
                    ow: s.ow,
                    n,
                    zq: _mm256_set1_epi16(zp as i16),
                    bv: _mm256_sub_epi32(b, _mm256_mullo_epi32(ws, corr)),
                    w01: [wv(0), wv(2), wv(4)],
                    w2: [wv(1), wv(3), wv(5)],
                };
                build_cols3(&a, row_cols(s, SW), cols.as_mut_ptr());
                match (single, n == L) {
                    (false, true) => row3::<SW, false, true>(&a, &req, cols.as_ptr()),
                    (false, false) => row3::<SW, false, false>(&a, &req, cols.as_ptr()),
                    (true, true) => row3::<SW, true, true>(&a, &req, cols.as_ptr()),
                    (true, false) => row3::<SW, true, false>(&a, &req, cols.as_ptr()),
                }
            }
        }
    }
}

/// Writes the `ncols` column vector pairs of one output row (image columns `−pad_left ..`)
/// to `cols`: `cols[2j]` rows 0 and 1, `cols[2j + 1]` row 2 and zero.
///
/// # Safety
/// `a`'s row pointers are valid for `a.n` channels of every image column; `cols` has room for
/// `2 · ncols` vectors; AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn build_cols3(a: &Row3, ncols: usize, cols: *mut __m256i) {
    let z = _mm_setzero_si128();
    // SAFETY: columns are read only inside the image (0 <= ix < w); cols has 2 * ncols slots.
    unsafe {
        for j in 0..ncols {
            let ix = j as isize - a.pad_left;
            let (p01, p2) = if ix >= 0 && ix < a.w {
                let ix = ix as usize;
                let x0 = load8(a.rp[0].add(ix * a.cs[0]), a.n);
                let x1 = load8(a.rp[1].add(ix * a.cs[1]), a.n);
                let x2 = load8(a.rp[2].add(ix * a.cs[2]), a.n);
                (
                    _mm256_cvtepi8_epi16(_mm_unpacklo_epi8(x0, x1)),
                    _mm256_cvtepi8_epi16(_mm_unpacklo_epi8(x2, z)),
                )
            } else {
                (a.zq, a.zq)
            };
            _mm256_store_si256(cols.add(2 * j), p01);
            _mm256_store_si256(cols.add(2 * j + 1), p2);
        }
    }
}

/// The pixels of one output row and channel group from its column vectors.
///
/// # Safety
/// `cols` holds the row's column vectors (`build_cols3`); `a.dst` is valid for `a.ow` pixels
/// of `a.n` channels at stride `a.c`; `FULL == (a.n == 8)`; AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn row3<const SW: usize, const SINGLE: bool, const FULL: bool>(
    a: &Row3,
    req: &Req256,
    cols: *const __m256i,
) {
    // SAFETY: pixel ox reads column vectors 2 (ox SW + kx) (+ 1), kx < 3, inside the row's
    // ncols = (ow − 1) SW + 3; its store covers a.n bytes of pixel ox.
    unsafe {
        let mut ox = 0;
        while ox + PX3 <= a.ow {
            pixels3::<PX3, SW, SINGLE, FULL>(a, req, cols, ox);
            ox += PX3;
        }
        while ox < a.ow {
            pixels3::<1, SW, SINGLE, FULL>(a, req, cols, ox);
            ox += 1;
        }
    }
}

/// Output pixels per step of [`row3`]. One pixel's multiply-adds and requantisation are a
/// dependency chain of about 30 cycles and 40 vector operations; written one pixel after
/// another, the vector scheduler held little more than one chain and the row ran at about
/// 22 cycles per pixel. Four pixels side by side give it four independent chains.
#[cfg(target_arch = "x86_64")]
const PX3: usize = 4;

/// `P` pixels from `ox` of [`row3`], their chains interleaved.
///
/// # Safety
/// As [`row3`], with pixels `ox .. ox + P` inside the row.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn pixels3<const P: usize, const SW: usize, const SINGLE: bool, const FULL: bool>(
    a: &Row3,
    req: &Req256,
    cols: *const __m256i,
    ox: usize,
) {
    // SAFETY: forwarded to the caller.
    unsafe {
        let mut acc = [a.bv; P];
        for kx in 0..3 {
            for (p, y) in acc.iter_mut().enumerate() {
                let q = cols.add(2 * (ox + p) * SW + 2 * kx);
                *y = _mm256_add_epi32(*y, _mm256_madd_epi16(*q, a.w01[kx]));
                *y = _mm256_add_epi32(*y, _mm256_madd_epi16(*q.add(1), a.w2[kx]));
            }
        }
        let y: [__m256i; P] = std::array::from_fn(|p| req.apply_k::<SINGLE>(acc[p]));
        for (p, y) in y.iter().enumerate() {
            let h = _mm_packs_epi32(_mm256_castsi256_si128(*y), _mm256_extracti128_si256::<1>(*y));
            let bytes = _mm_packs_epi16(h, h);
            let d = a.dst.add((ox + p) * a.c);
            if FULL {
                _mm_storel_epi64(d as *mut __m128i, bytes);
            } else {
                let mut t = [0i8; 16];
                _mm_storeu_si128(t.as_mut_ptr() as *mut __m128i, bytes);
                std::ptr::copy_nonoverlapping(t.as_ptr(), d, a.n);
            }
        }
    }
}
