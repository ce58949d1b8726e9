//! AVX-512 VNNI int8 convolution: 16 output channels per zmm, 4 reduction values per
//! `vpdpbusd`.
//!
//! Each output pixel's patch is gathered into a stack buffer as unsigned bytes (`x ^ 0x80 =
//! x + 128`; padded taps hold `zp_in + 128`); one kernel row (`kw · cin` contiguous bytes) is
//! one masked load, `xor` and masked store when its columns are inside the image. Then per
//! block of 16 output channels, every group of 4 patch bytes is broadcast against the block's
//! packed weights (`vpdpbusd`), up to 4 pixels sharing each weight load. The bias is corrected
//! by `−(zp_in + 128) · Σ w`. Requantisation parameters of up to 8 output blocks are prepared
//! once per call. The stem (`cin = 3`, 3x3, 27 values) is 7 `vpdpbusd` per 16 outputs.
//! Needs AVX-512 F/BW/VL, VNNI and VBMI (`vpermb` packs small patches in a register).
// Off x86-64 only the stubs of this file are reachable; its x86 helpers stay compiled.
#![cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]

use super::{scalar, PackedQConv, QConvVariant};
use crate::f32::conv::ConvShape;
use crate::quant::Requant;
use crate::Isa;
use std::ops::Range;

#[cfg(target_arch = "x86_64")]
use crate::quant::dwconv::vreq::Req512;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// `i8_conv_c16k4_avx512vnni`.
pub(super) const VARIANT: QConvVariant =
    QConvVariant { name: "i8_conv_c16k4_avx512vnni", isa: REQUIRES, lanes: L, kgroup: 4, run };

const L: usize = 16;
/// Stack patch buffer (bytes): `P` pixels of `ceil(K / 4) · 4` bytes each.
const PATCH: usize = 8192;
/// Pixels per weight load (the stack buffer holds `PATCH / K` patches of one row chunk).
const MAXP: usize = 4;
/// Output blocks whose requantisation is prepared once per call.
const CACHED: usize = 8;

/// AVX-512 with VNNI and VBMI.
const REQUIRES: Isa = Isa::Avx512.with(crate::isa::Feature::Avx512Vnni).with(crate::isa::Feature::Avx512Vbmi);

/// # Safety
/// See [`super::QConvFn`]; the CPU supports AVX-512 F/BW/VL, VNNI and VBMI.
#[allow(clippy::too_many_arguments)]
unsafe fn run(
    s: &ConvShape,
    input: &[i8],
    zp: i32,
    w: &PackedQConv,
    bias: &[i32],
    rq: &Requant,
    out: &mut [i8],
    rows: Range<usize>,
) {
    let k4 = (s.kh * s.kw * s.cin).div_ceil(4) * 4;
    if k4 > PATCH {
        return scalar::qconv(s, input, zp, w, bias, rq, out, rows);
    }
    #[cfg(target_arch = "x86_64")]
    // SAFETY: forwarded preconditions; the patch fits the buffer.
    unsafe {
        body(s, input, zp, w, bias, rq, out, rows)
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("AVX-512 kernel on a non-x86 target");
}

/// Gathers pixel `(oy, ox)`'s patch as unsigned bytes into `dst[..K]`. Interior pixels with
/// at most 4 kernel rows of at most 16 bytes (the stem: 3 rows of 9) are assembled in one
/// register (row loads, `vinserti32x4`, one `vpermb` that packs the rows, `xor`) and written
/// with one full 64-byte store, which later loads can forward from; `dst` then needs 64
/// writable bytes (bytes past `K` are don't-care: their weights are 0).
///
/// # Safety
/// `dst` holds `max(K, 64)` bytes when `pack` is given, else `K`; the CPU supports the
/// variant's features.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi")]
#[inline]
unsafe fn gather(
    s: &ConvShape,
    input: &[i8],
    zp: i32,
    oy: usize,
    ox: usize,
    dst: &mut [u8],
    pack: Option<__m512i>,
) {
    let (cin, kw) = (s.cin, s.kw);
    let row = kw * cin;
    let ix0 = (ox * s.sw) as isize - s.pad.left as isize;
    let iy0 = (oy * s.sh) as isize - s.pad.top as isize;
    let flip = _mm512_set1_epi8(-128);
    let inside = ix0 >= 0 && ix0 as usize + kw <= s.w && iy0 >= 0 && iy0 as usize + s.kh <= s.h;
    if let (Some(idx), true) = (pack, inside) {
        let m16 = ((1u32 << row) - 1) as u16;
        let base = (iy0 as usize * s.w + ix0 as usize) * cin;
        let rs = s.w * cin;
        // SAFETY: rows iy0 .. iy0 + kh and `row` bytes from column ix0 are inside the image;
        // dst holds 64 bytes (caller).
        unsafe {
            let p = input.as_ptr().add(base);
            let mut z = _mm512_zextsi128_si512(_mm_maskz_loadu_epi8(m16, p));
            if s.kh > 1 {
                z = _mm512_inserti32x4::<1>(z, _mm_maskz_loadu_epi8(m16, p.add(rs)));
            }
            if s.kh > 2 {
                z = _mm512_inserti32x4::<2>(z, _mm_maskz_loadu_epi8(m16, p.add(2 * rs)));
            }
            if s.kh > 3 {
                z = _mm512_inserti32x4::<3>(z, _mm_maskz_loadu_epi8(m16, p.add(3 * rs)));
            }
            let y = _mm512_xor_si512(_mm512_permutexvar_epi8(idx, z), flip);
            _mm512_storeu_si512(dst.as_mut_ptr() as *mut _, y);
        }
        return;
    }
    if ix0 < 0 || ix0 as usize + kw > s.w || row > 64 {
        return super::gather(s, input, zp, oy, ox, &mut dst[..s.kh * row], |x| (x as i8 as u8) ^ 0x80);
    }
    let pad = (zp as i8 as u8) ^ 0x80;
    let mask = if row == 64 { u64::MAX } else { (1u64 << row) - 1 };
    for ky in 0..s.kh {
        let d = &mut dst[ky * row..(ky + 1) * row];
        let iy = iy0 + ky as isize;
        if iy < 0 || iy >= s.h as isize {
            d.fill(pad);
            continue;
        }
        let src = &input[(iy as usize * s.w + ix0 as usize) * cin..][..row];
        // SAFETY: `row` bytes of src and d; masked-off lanes are not accessed.
        unsafe {
            let x = _mm512_maskz_loadu_epi8(mask, src.as_ptr());
            _mm512_mask_storeu_epi8(d.as_mut_ptr() as *mut i8, mask, _mm512_xor_si512(x, flip));
        }
    }
}

/// # Safety
/// See [`super::QConvFn`]; `ceil(K / 4) · 4 <= PATCH`; the CPU supports the variant.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi")]
#[allow(clippy::too_many_arguments)]
unsafe fn body(
    s: &ConvShape,
    input: &[i8],
    zp: i32,
    w: &PackedQConv,
    bias: &[i32],
    rq: &Requant,
    out: &mut [i8],
    rows: Range<usize>,
) {
    let k = s.kh * s.kw * s.cin;
    let nk = k.div_ceil(4);
    let k4 = nk * 4;
    let chunk = PATCH / k4;
    let nblk = s.cout.div_ceil(L);
    // 64 bytes of slack for the full-register store of the last patch of a chunk.
    let mut patch = [0u8; PATCH + 64];
    let row = s.kw * s.cin;
    let pack = if row <= 16 && s.kh <= 4 {
        let mut idx = [0u8; 64];
        for (i, x) in idx.iter_mut().enumerate().take(s.kh * row) {
            *x = (16 * (i / row) + i % row) as u8;
        }
        // SAFETY: 64 bytes.
        Some(unsafe { _mm512_loadu_si512(idx.as_ptr() as *const _) })
    } else {
        None
    };
    let corr = _mm512_set1_epi32(zp + 128);
    // SAFETY (whole function): bias, wsum and the requant vectors hold every channel of the
    // masked lanes (checked by the caller; wsum is padded to whole blocks); the weights of
    // block b are nk vectors of 64 bytes at b * nk * 64; patch reads stay inside p * k4 + k4
    // <= PATCH; outputs are pixels of the requested rows, lanes limited by the mask.
    unsafe {
        let mut cache = [(0u16, _mm512_setzero_si512(), None::<Req512>); CACHED];
        for (blk, c) in cache.iter_mut().enumerate().take(nblk.min(CACHED)) {
            let (m, b, r) = prep(s, w, bias, rq, corr, blk);
            *c = (m, b, Some(r));
        }
        let op = out.as_mut_ptr();
        for (ri, oy) in rows.enumerate() {
            // Gather a whole chunk of pixels first: the dot loop then reads patch bytes long
            // after their (masked, narrow) stores retired, with no store-forwarding stalls.
            for c0 in (0..s.ow).step_by(chunk) {
                let c1 = (c0 + chunk).min(s.ow);
                for p in 0..c1 - c0 {
                    gather(s, input, zp, oy, c0 + p, &mut patch[p * k4..p * k4 + k4.max(64)], pack);
                }
                let mut ox = c0;
                while ox < c1 {
                    let np = (c1 - ox).min(MAXP);
                    let pp = patch.as_ptr().add((ox - c0) * k4);
                    let dst = op.add((ri * s.ow + ox) * s.cout);
                    for blk in 0..nblk {
                        // By reference: a Req512 is 20 vectors, too big to copy per block.
                        let uncached;
                        let (mask, bv, req) = match cache.get(blk) {
                            Some((m, b, Some(r))) => (*m, *b, r),
                            _ => {
                                uncached = prep(s, w, bias, rq, corr, blk);
                                (uncached.0, uncached.1, &uncached.2)
                            }
                        };
                        let wb = w.data.as_ptr().add(blk * nk * 64);
                        let d = dst.add(blk * L);
                        match np {
                            4 => finish(&dot::<4>(pp, k4, nk, wb, bv), d, s.cout, mask, req),
                            3 => finish(&dot::<3>(pp, k4, nk, wb, bv), d, s.cout, mask, req),
                            2 => finish(&dot::<2>(pp, k4, nk, wb, bv), d, s.cout, mask, req),
                            _ => finish(&dot::<1>(pp, k4, nk, wb, bv), d, s.cout, mask, req),
                        }
                    }
                    ox += np;
                }
            }
        }
    }
}

/// Lane mask, corrected bias and requantisation of output block `blk`.
///
/// # Safety
/// As [`body`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi")]
#[inline]
unsafe fn prep(
    s: &ConvShape,
    w: &PackedQConv,
    bias: &[i32],
    rq: &Requant,
    corr: __m512i,
    blk: usize,
) -> (u16, __m512i, Req512) {
    let co = blk * L;
    let mask: u16 = ((1u32 << (s.cout - co).min(L)) - 1) as u16;
    // SAFETY: bias holds cout values (masked), wsum whole blocks, requant cout channels.
    unsafe {
        let b = _mm512_maskz_loadu_epi32(mask, bias.as_ptr().add(co));
        let ws = _mm512_loadu_si512(w.wsum.as_ptr().add(co) as *const _);
        (mask, _mm512_sub_epi32(b, _mm512_mullo_epi32(ws, corr)), Req512::load(rq, co, mask))
    }
}

/// The accumulators of `P` pixels (patches `k4` bytes apart from `patch`) for one output block.
///
/// # Safety
/// `patch` holds `P · k4` bytes, `wb` `nk` weight vectors; the CPU supports the variant.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi")]
#[inline]
unsafe fn dot<const P: usize>(
    patch: *const u8,
    k4: usize,
    nk: usize,
    wb: *const i8,
    bv: __m512i,
) -> [__m512i; P] {
    let mut acc = [bv; P];
    // SAFETY: forwarded to the caller.
    unsafe {
        for g in 0..nk {
            let wt = _mm512_loadu_si512(wb.add(g * 64) as *const _);
            for (p, a) in acc.iter_mut().enumerate() {
                let x = _mm512_set1_epi32((patch.add(p * k4 + 4 * g) as *const i32).read_unaligned());
                *a = _mm512_dpbusd_epi32(*a, x, wt);
            }
        }
    }
    acc
}

/// Requantises and stores `P` pixels of one output block (`cout` bytes apart from `dst`).
///
/// # Safety
/// The lanes of `mask` of the `P` pixels are valid; the CPU supports the variant.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi")]
#[inline]
unsafe fn finish<const P: usize>(acc: &[__m512i; P], dst: *mut i8, cout: usize, mask: u16, req: &Req512) {
    // SAFETY: forwarded to the caller; values are inside int8 after the clamp.
    unsafe {
        for (p, a) in acc.iter().enumerate() {
            let y = if req.fast { req.apply_fast(*a) } else { req.apply(*a) };
            _mm_mask_storeu_epi8(dst.add(p * cout), mask, _mm512_cvtepi32_epi8(y));
        }
    }
}
