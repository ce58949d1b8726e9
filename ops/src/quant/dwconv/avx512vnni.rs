//! AVX-512 VNNI int8 depthwise convolution: 16 channels per zmm, 4 kernel rows per `vpdpbusd`.
//!
//! A *column vector* of input column `ix` holds, per channel, the bytes of 4 consecutive input
//! rows flipped to unsigned (`x ^ 0x80 = x + 128`); one `vpdpbusd` against the packed weights
//! of kernel column `kx` adds those 4 taps for 16 channels. The bias is corrected by
//! `−(zp_in + 128) · Σ w`, which cancels both the +128 and the zero point, so padded rows and
//! columns simply read `zp_in`.
//!
//! 3x3 kernels at strides 1 and 2 (MobileNet's depthwise layers) take the path of `k3`: channel
//! groups walked over all rows with their constants in registers, two output rows per column
//! vector at vertical stride 1, sliding columns, 64-channel blocks transposed by unpacks at
//! vertical stride 2 (`k3w`), the offset-form requantisation `Fast512` (`super::vreq`) and four
//! outputs narrowed at once. Other kernels and strides run the general path below: per output
//! row and channel group, column vectors built by two `vinserti32x4` and one `vpermb`, output
//! pixels in blocks of 4 sharing them, requantisation by `Req512`.
//!
//! Needs AVX-512 F/BW/VL plus VNNI (`vpdpbusd`), VBMI (`vpermb`) and IFMA (`vpmadd52luq`).
// Off x86-64 only the stubs of this file are reachable; its x86 helpers stay compiled.
#![cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]

use super::{PackedQDw, QDwVariant};
use crate::f32::dwconv::DwShape;
use crate::quant::Requant;
use crate::Isa;
use std::ops::Range;

#[cfg(target_arch = "x86_64")]
use super::vreq::Req512;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// `i8_dwconv_c16r4_avx512vnni`.
pub(super) const VARIANT: QDwVariant =
    QDwVariant { name: "i8_dwconv_c16r4_avx512vnni", isa: REQUIRES, lanes: L, rgroup: 4, run };

#[cfg(target_arch = "x86_64")]
mod k3;
#[cfg(target_arch = "x86_64")]
mod k3w;

/// # Safety
/// See [`super::QDwFn`]; the CPU supports AVX-512 F/BW/VL, VNNI, VBMI and IFMA.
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
    if k3::handles(s) {
        // SAFETY: forwarded preconditions; k3 handles the shape.
        return unsafe { k3::run(s, input, zp, w, bias, rq, out, rows) };
    }
    // SAFETY: forwarded.
    unsafe { general(s, input, zp, w, bias, rq, out, rows) }
}

const L: usize = 16;
/// Largest kernel height handled in registers' row-pointer table (taller kernels run the
/// reference loop).
const MAX_ROWS: usize = 32;
/// Room for the `(P − 1) · SW + KW` column vectors of one block.
const MAX_COLS: usize = 16;
/// Room for the fixed kernels' weight vectors (`KW · ceil(KH / 4)`).
const MAX_W: usize = 10;

/// AVX-512 with VNNI, VBMI and IFMA.
const REQUIRES: Isa = Isa::Avx512
    .with(crate::isa::Feature::Avx512Vnni)
    .with(crate::isa::Feature::Avx512Vbmi)
    .with(crate::isa::Feature::Avx512Ifma);

/// The general path (any kernel and stride).
///
/// # Safety
/// See [`super::QDwFn`]; the CPU supports AVX-512 F/BW/VL, VNNI and VBMI.
#[allow(clippy::too_many_arguments)]
unsafe fn general(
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
                (5, 5, 1) => body::<5, 5, 1>(s, input, zp, w, bias, rq, out, rows),
                (5, 5, 2) => body::<5, 5, 2>(s, input, zp, w, bias, rq, out, rows),
                _ => body::<0, 0, 0>(s, input, zp, w, bias, rq, out, rows),
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (s, input, zp, w, bias, rq, out, rows);
        unreachable!("AVX-512 kernel on a non-x86 target");
    }
}

/// What a block needs besides the weights: per kernel row slot `j` a base pointer (input row
/// `iy0 + j` at column 0, channel `ch`; or the zero-point row) and a column stride (`c`, or 0
/// for the zero-point row), the image width, left padding, output row pointer, and constants.
#[cfg(target_arch = "x86_64")]
struct Args {
    rp: [*const i8; MAX_ROWS],
    cs: [usize; MAX_ROWS],
    w: isize,
    pad_left: isize,
    c: usize,
    dst: *mut i8,
    mask: u16,
    zq: __m512i,
    idx: __m512i,
    flip: __m512i,
    bv: __m512i,
}

/// Row `k` of image column `ix`: the group's 16 bytes (masked unless `FULL`).
///
/// # Safety
/// Row slot `k` of `a` is valid for column `ix` and the lanes of `a.mask` (all 16 if `FULL`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi")]
#[inline]
unsafe fn row<const FULL: bool>(a: &Args, k: usize, ix: usize) -> __m128i {
    // SAFETY: forwarded to the caller; masked-off lanes are not accessed.
    unsafe {
        let p = a.rp[k].add(ix * a.cs[k]);
        if FULL {
            _mm_loadu_si128(p as *const __m128i)
        } else {
            _mm_maskz_loadu_epi8(a.mask, p)
        }
    }
}

/// The column vector of image column `ix` (inside the image) for kernel rows `4r .. 4r + n`.
///
/// # Safety
/// Rows `4r .. 4r + n` of `a` are valid for column `ix` and the lanes of `a.mask` (all 16 if
/// `FULL`); the CPU supports the variant's features.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi")]
#[inline]
unsafe fn column<const FULL: bool>(a: &Args, r: usize, n: usize, ix: usize) -> __m512i {
    let j = 4 * r;
    // SAFETY: forwarded to the caller.
    unsafe {
        let mut z = _mm512_zextsi128_si512(row::<FULL>(a, j, ix));
        if n > 1 {
            z = _mm512_inserti32x4::<1>(z, row::<FULL>(a, j + 1, ix));
        }
        if n > 2 {
            z = _mm512_inserti32x4::<2>(z, row::<FULL>(a, j + 2, ix));
        }
        if n > 3 {
            z = _mm512_inserti32x4::<3>(z, row::<FULL>(a, j + 3, ix));
        }
        _mm512_xor_si512(_mm512_permutexvar_epi8(a.idx, z), a.flip)
    }
}

/// Requantises `acc` and stores the group's lanes at `p`.
///
/// # Safety
/// `p` is valid for the lanes of `a.mask`; the CPU supports the variant's features.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi")]
#[inline]
unsafe fn store<const FAST: bool>(a: &Args, req: &Req512, p: *mut i8, acc: __m512i) {
    // SAFETY: forwarded to the caller; the values are inside int8 after the clamp.
    unsafe {
        let y = if FAST { req.apply_fast(acc) } else { req.apply(acc) };
        _mm_mask_storeu_epi8(p, a.mask, _mm512_cvtepi32_epi8(y));
    }
}

/// The kernel body, monomorphised for `KH x KW` taps at horizontal stride `SW` (`0` = generic:
/// taken from `s`, one pixel at a time, weights read from memory).
///
/// # Safety
/// See [`super::QDwFn`]; `s.kh <= MAX_ROWS`; the CPU supports the variant's features.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi")]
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
    let nr = kh.div_ceil(4);
    let c = s.c;
    let zrow = [zp as i8; L];
    let mut idx = [0u8; 64];
    for (b, x) in idx.iter_mut().enumerate() {
        *x = (16 * (b & 3) + (b >> 2)) as u8;
    }
    // SAFETY: 64 bytes.
    let idx = unsafe { _mm512_loadu_si512(idx.as_ptr() as *const _) };
    let flip = _mm512_set1_epi8(-128);
    let zq = _mm512_set1_epi8((zp as i8) ^ -128);
    let corr = _mm512_set1_epi32(zp + 128);
    let (ip, wp, op) = (input.as_ptr(), w.data.as_ptr(), out.as_mut_ptr());
    for (ri, oy) in rows.enumerate() {
        let iy0 = (oy * s.sh) as isize - s.pad.top as isize;
        for ch in (0..c).step_by(L) {
            let mask: u16 = ((1u32 << (c - ch).min(L)) - 1) as u16;
            // SAFETY (whole group): bias has c values and wsum ceil(c / 16) * 16, the mask
            // limits lanes to ch..c; the requant vectors hold c channels when per channel
            // (checked by the caller); row pointers are image rows inside 0..h (at channel ch)
            // or the zero-point row (stride 0); columns are read only when inside 0..w; the
            // weights of group ch / 16 are kw * nr vectors of 64 bytes at ch * kw * nr * 4;
            // output pixels are those of the requested rows.
            unsafe {
                let b = _mm512_maskz_loadu_epi32(mask, bias.as_ptr().add(ch));
                let ws = _mm512_loadu_si512(w.wsum.as_ptr().add(ch) as *const _);
                let bv = _mm512_sub_epi32(b, _mm512_mullo_epi32(ws, corr));
                let req = Req512::load(rq, ch, mask);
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
                    mask,
                    zq,
                    idx,
                    flip,
                    bv,
                };
                let gw = wp.add(ch * kw * nr * 4);
                if !fixed {
                    for ox in 0..s.ow {
                        pixel_generic(&a, &req, gw, s, ox);
                    }
                    continue;
                }
                let mut wv = [_mm512_setzero_si512(); MAX_W];
                for (t, x) in wv.iter_mut().enumerate().take(kw * nr) {
                    *x = _mm512_loadu_si512(gw.add(t * 64) as *const _);
                }
                let mut ox = 0;
                while ox < s.ow {
                    let left = s.ow - ox;
                    if left >= 4 {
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

/// `P` output pixels from `ox` of one channel group: dispatches on whether all the block's
/// columns are inside the image, the group is full, and the fast requantisation applies.
///
/// # Safety
/// As [`body`] (the pixels `ox .. ox + P` are inside the output row).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi")]
#[inline]
unsafe fn block<const P: usize, const KH: usize, const KW: usize, const SW: usize>(
    a: &Args,
    req: &Req512,
    wv: &[__m512i; MAX_W],
    ox: usize,
) {
    let ix0 = (ox * SW) as isize - a.pad_left;
    let inside = ix0 >= 0 && ix0 + ((P - 1) * SW + KW) as isize <= a.w;
    // SAFETY: forwarded; `inside` and `a.mask == 0xffff` are the flags' preconditions.
    let acc = unsafe {
        match (inside, a.mask == 0xffff) {
            (true, true) => dot::<P, KH, KW, SW, true, true>(a, wv, ix0),
            (true, false) => dot::<P, KH, KW, SW, true, false>(a, wv, ix0),
            (false, true) => dot::<P, KH, KW, SW, false, true>(a, wv, ix0),
            (false, false) => dot::<P, KH, KW, SW, false, false>(a, wv, ix0),
        }
    };
    // SAFETY: output pixels ox .. ox + P of the row (caller).
    unsafe {
        if req.fast {
            for (p, y) in acc.iter().enumerate() {
                store::<true>(a, req, a.dst.add((ox + p) * a.c), *y);
            }
        } else {
            for (p, y) in acc.iter().enumerate() {
                store::<false>(a, req, a.dst.add((ox + p) * a.c), *y);
            }
        }
    }
}

/// The `P` accumulators of the pixels whose first column is `ix0`: the `(P − 1) · SW + KW`
/// column vectors of each row group are built once and shared by the `P` chains. `INSIDE`:
/// every column is inside the image (no checks); `FULL`: all 16 lanes are channels.
///
/// # Safety
/// As [`body`]; the flags hold.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi")]
#[inline]
unsafe fn dot<
    const P: usize,
    const KH: usize,
    const KW: usize,
    const SW: usize,
    const INSIDE: bool,
    const FULL: bool,
>(
    a: &Args,
    wv: &[__m512i; MAX_W],
    ix0: isize,
) -> [__m512i; P] {
    let nr = KH.div_ceil(4);
    let ncol = (P - 1) * SW + KW;
    let mut acc = [a.bv; P];
    // SAFETY: forwarded to the caller; columns are read only inside the image.
    unsafe {
        for r in 0..nr {
            let n = (KH - 4 * r).min(4);
            let mut q = [a.zq; MAX_COLS];
            for (col, x) in q.iter_mut().enumerate().take(ncol) {
                let ix = ix0 + col as isize;
                if INSIDE || (ix >= 0 && ix < a.w) {
                    *x = column::<FULL>(a, r, n, ix as usize);
                }
            }
            for kx in 0..KW {
                let wt = wv[kx * nr + r];
                for (p, y) in acc.iter_mut().enumerate() {
                    *y = _mm512_dpbusd_epi32(*y, q[p * SW + kx], wt);
                }
            }
        }
    }
    acc
}

/// One output pixel for any kernel size and stride (weights read from memory).
///
/// # Safety
/// As [`body`] (`ox < s.ow`; `gw` is the channel group's packed weights).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi")]
#[inline]
unsafe fn pixel_generic(a: &Args, req: &Req512, gw: *const i8, s: &DwShape, ox: usize) {
    let nr = s.kh.div_ceil(4);
    let ix0 = (ox * s.sw) as isize - a.pad_left;
    let mut acc = a.bv;
    // SAFETY: forwarded to the caller; columns are read only inside the image; weight vector
    // (kx, r) is at (kx * nr + r) * 64 inside the group's kw * nr vectors.
    unsafe {
        for kx in 0..s.kw {
            let ix = ix0 + kx as isize;
            for r in 0..nr {
                let q = if ix >= 0 && ix < a.w {
                    column::<false>(a, r, (s.kh - 4 * r).min(4), ix as usize)
                } else {
                    a.zq
                };
                let wt = _mm512_loadu_si512(gw.add((kx * nr + r) * 64) as *const _);
                acc = _mm512_dpbusd_epi32(acc, q, wt);
            }
        }
        store::<false>(a, req, a.dst.add(ox * a.c), acc);
    }
}
