//! AVX2 int8 convolution: 8 output channels per ymm, 2 reduction values per `vpmaddwd`.
//!
//! Each output pixel's patch is gathered into a stack buffer as int16 `x − zp_in` (padded
//! taps are 0); per block of 8 output channels every pair of patch values is broadcast
//! against the block's int16 weight pairs (`vpmaddwd`, exact: products of int8 and int9
//! values), up to 4 pixels sharing each weight load. Requantisation is vectorised
//! (`Req256`), prepared once per call for up to 8 blocks.
// Off x86-64 only the stubs of this file are reachable; its x86 helpers stay compiled.
#![cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]

use super::{scalar, PackedQConv, QConvVariant};
use crate::f32::conv::ConvShape;
use crate::quant::Requant;
use crate::Isa;
use std::ops::Range;

#[cfg(target_arch = "x86_64")]
use crate::quant::dwconv::vreq::Req256;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// `i8_conv_c8k2_avx2`.
pub(super) const VARIANT: QConvVariant =
    QConvVariant { name: "i8_conv_c8k2_avx2", isa: Isa::Avx2, lanes: L, kgroup: 2, run };

const L: usize = 8;
/// Stack patch buffer (int16 values): `P` pixels of `ceil(K / 2) · 2` values each.
const PATCH: usize = 4096;
/// Pixels per weight load (the stack buffer holds `PATCH / K` patches of one row chunk).
const MAXP: usize = 4;
/// Output blocks whose requantisation is prepared once per call.
const CACHED: usize = 8;

/// # Safety
/// See [`super::QConvFn`]; the CPU supports AVX2.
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
    let k2 = (s.kh * s.kw * s.cin).div_ceil(2) * 2;
    if k2 > PATCH {
        return scalar::qconv(s, input, zp, w, bias, rq, out, rows);
    }
    #[cfg(target_arch = "x86_64")]
    {
        let (nblk, nk) = (s.cout.div_ceil(L), k2 / 2);
        let padded = (s.w + s.pad.left + s.pad.right) * s.cin + ROW_SLACK;
        if nblk * nk * 16 <= WIDE_W && s.kh * padded <= ROWS_LEN && PATCH_P * k2 + ROW_SLACK <= PATCH {
            // SAFETY: forwarded preconditions; the widened weights, the padded rows and
            // PATCH_P patches fit their buffers (checked just above).
            return unsafe { body_rows(s, input, zp, w, bias, rq, out, rows) };
        }
        // SAFETY: forwarded preconditions; the patch fits the buffer.
        unsafe { body(s, input, zp, w, bias, rq, out, rows) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("AVX2 kernel on a non-x86 target");
}

/// Int16 values of the widened weights of [`body_rows`] (`nblk · nk` vectors of 16).
const WIDE_W: usize = 4096;
/// Int16 values of [`body_rows`]'s padded input rows (`kh` rows).
const ROWS_LEN: usize = 8192;
/// Values read and written past the end of a row segment by [`body_rows`]'s 16-value copies.
const ROW_SLACK: usize = 16;
/// Pixels whose patches [`body_rows`] gathers at a time.
const PATCH_P: usize = 48;
/// Output blocks (of 8 channels) per register tile of [`body_rows`].
const TB: usize = 4;
/// Pixels per register tile of [`body_rows`] (3 x 4 accumulators plus the broadcasts).
const TP: usize = 3;

/// Lane count, bias vector and requantisation of output block `blk`.
///
/// # Safety
/// As [`body`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn prep(s: &ConvShape, bias: &[i32], rq: &Requant, blk: usize) -> (usize, __m256i, Req256) {
    let co = blk * L;
    let n = (s.cout - co).min(L);
    let mut b = [0i32; L];
    b[..n].copy_from_slice(&bias[co..co + n]);
    // SAFETY: 8 values on the stack; the requant vectors hold cout channels (caller).
    unsafe { (n, _mm256_loadu_si256(b.as_ptr() as *const __m256i), Req256::load(rq, co, n)) }
}

/// # Safety
/// See [`super::QConvFn`]; `ceil(K / 2) · 2 <= PATCH`; the CPU supports AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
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
    let nk = k.div_ceil(2);
    let k2 = nk * 2;
    let chunk = PATCH / k2;
    let nblk = s.cout.div_ceil(L);
    let mut patch = [0i16; PATCH];
    // SAFETY (whole function): the weights of block b are nk vectors of 16 bytes at b * nk *
    // 16; patch reads stay inside p * k2 + k2 <= PATCH; outputs are pixels of the requested
    // rows, n channels of each block.
    unsafe {
        let mut cache = [(0usize, _mm256_setzero_si256(), None::<Req256>); CACHED];
        for (blk, c) in cache.iter_mut().enumerate().take(nblk.min(CACHED)) {
            let (n, b, r) = prep(s, bias, rq, blk);
            *c = (n, b, Some(r));
        }
        let op = out.as_mut_ptr();
        for (ri, oy) in rows.enumerate() {
            // Gather a whole chunk of pixels first: the dot loop then reads patch values long
            // after their narrow stores retired, with no store-forwarding stalls.
            for c0 in (0..s.ow).step_by(chunk) {
                let c1 = (c0 + chunk).min(s.ow);
                for p in 0..c1 - c0 {
                    super::gather(s, input, zp, oy, c0 + p, &mut patch[p * k2..p * k2 + k], |x| {
                        (x - zp) as i16
                    });
                }
                let mut ox = c0;
                while ox < c1 {
                    let np = (c1 - ox).min(MAXP);
                    let pp = patch.as_ptr().add((ox - c0) * k2);
                    let dst = op.add((ri * s.ow + ox) * s.cout);
                    for blk in 0..nblk {
                        let (n, bv, req) = match cache.get(blk) {
                            Some(&(n, b, Some(r))) => (n, b, r),
                            _ => prep(s, bias, rq, blk),
                        };
                        let wb = w.data.as_ptr().add(blk * nk * 16);
                        let d = dst.add(blk * L);
                        match np {
                            4 => finish(&dot::<4>(pp, k2, nk, wb, bv), d, s.cout, n, &req),
                            3 => finish(&dot::<3>(pp, k2, nk, wb, bv), d, s.cout, n, &req),
                            2 => finish(&dot::<2>(pp, k2, nk, wb, bv), d, s.cout, n, &req),
                            _ => finish(&dot::<1>(pp, k2, nk, wb, bv), d, s.cout, n, &req),
                        }
                    }
                    ox += np;
                }
            }
        }
    }
}

/// The convolution from padded int16 rows: per output row, the `kh` input rows it reads are
/// converted once to int16 `x − zp` with zeros for the padding (so every output pixel's
/// patch is `kh` contiguous copies, no per-tap bounds tests), and the weights are widened to
/// int16 once per call, so the tiles of `TP` pixels x `TB` blocks (12 accumulators) take
/// them as memory operands of `vpmaddwd` and share each activation broadcast across 4 blocks.
/// Bit-identical to [`body`]: the same exact int32 sums (padding contributes 0 either way,
/// pair slots past `K` meet zero weights) and the same requantisation.
///
/// # Safety
/// See [`super::QConvFn`]; the buffer limits checked by `run` hold; the CPU supports AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn body_rows(
    s: &ConvShape,
    input: &[i8],
    zp: i32,
    w: &PackedQConv,
    bias: &[i32],
    rq: &Requant,
    out: &mut [i8],
    rows: Range<usize>,
) {
    let (cin, kw) = (s.cin, s.kw);
    let row = kw * cin;
    let k = s.kh * row;
    let nk = k.div_ceil(2);
    let k2 = nk * 2;
    let nblk = s.cout.div_ceil(L);
    let pw = (s.w + s.pad.left + s.pad.right) * cin + ROW_SLACK;
    let mut wide = [0i16; WIDE_W];
    let mut rbuf = [0i16; ROWS_LEN];
    let mut patch = [0i16; PATCH];
    // SAFETY (whole function): the packed weights hold nblk * nk vectors of 16 bytes (checked by
    // qconv), widened into nblk * nk * 16 <= WIDE_W values; padded row ky spans pw values at
    // ky * pw, kh * pw <= ROWS_LEN, and a pixel's segment starts at ox * sw * cin with
    // (ow - 1) * sw + kw <= w + pad_l + pad_r (checked by qconv), so a 16-value copy reads
    // inside the row's slack; patches are k2 apart, PATCH_P * k2 + ROW_SLACK <= PATCH covers
    // the 16-value stores past each patch; outputs are pixels of the requested rows.
    unsafe {
        for i in 0..nblk * nk {
            let v = _mm256_cvtepi8_epi16(_mm_loadu_si128(w.data.as_ptr().add(16 * i) as *const __m128i));
            _mm256_storeu_si256(wide.as_mut_ptr().add(16 * i) as *mut __m256i, v);
        }
        let mut cache = [(0usize, _mm256_setzero_si256(), None::<Req256>); CACHED];
        for (blk, c) in cache.iter_mut().enumerate().take(nblk.min(CACHED)) {
            let (n, b, r) = prep(s, bias, rq, blk);
            *c = (n, b, Some(r));
        }
        let zpv = _mm256_set1_epi16(zp as i16);
        let op = out.as_mut_ptr();
        let rp = rbuf.as_mut_ptr();
        for (ri, oy) in rows.enumerate() {
            for ky in 0..s.kh {
                let dst = rp.add(ky * pw);
                std::ptr::write_bytes(dst, 0, pw);
                let iy = (oy * s.sh + ky) as isize - s.pad.top as isize;
                if iy < 0 || iy >= s.h as isize {
                    continue;
                }
                let src = input.as_ptr().add(iy as usize * s.w * cin);
                let d = dst.add(s.pad.left * cin);
                let n = s.w * cin;
                let mut i = 0;
                while i + 16 <= n {
                    let x = _mm256_cvtepi8_epi16(_mm_loadu_si128(src.add(i) as *const __m128i));
                    _mm256_storeu_si256(d.add(i) as *mut __m256i, _mm256_sub_epi16(x, zpv));
                    i += 16;
                }
                while i < n {
                    *d.add(i) = (*src.add(i) as i16) - zp as i16;
                    i += 1;
                }
            }
            for c0 in (0..s.ow).step_by(PATCH_P) {
                let c1 = (c0 + PATCH_P).min(s.ow);
                for p in 0..c1 - c0 {
                    let x0 = (c0 + p) * s.sw * cin;
                    let pd = patch.as_mut_ptr().add(p * k2);
                    for ky in 0..s.kh {
                        let sr = rp.add(ky * pw + x0);
                        let dr = pd.add(ky * row);
                        let mut o = 0;
                        while o < row {
                            let v = _mm256_loadu_si256(sr.add(o) as *const __m256i);
                            _mm256_storeu_si256(dr.add(o) as *mut __m256i, v);
                            o += 16;
                        }
                    }
                }
                let pp = patch.as_ptr();
                for b0 in (0..nblk).step_by(TB) {
                    let nb = (nblk - b0).min(TB);
                    let mut ox = c0;
                    while ox < c1 {
                        let np = (c1 - ox).min(TP);
                        let pa = pp.add((ox - c0) * k2);
                        let dst = op.add((ri * s.ow + ox) * s.cout);
                        match (np, nb) {
                            (3, 4) => tile_3x4(pa, k2, nk, &wide, b0, &cache, s, bias, rq, dst),
                            (2, 4) => tile_rows::<2, 4>(pa, k2, nk, &wide, b0, &cache, s, bias, rq, dst),
                            (1, 4) => tile_rows::<1, 4>(pa, k2, nk, &wide, b0, &cache, s, bias, rq, dst),
                            (3, 3) => tile_rows::<3, 3>(pa, k2, nk, &wide, b0, &cache, s, bias, rq, dst),
                            (2, 3) => tile_rows::<2, 3>(pa, k2, nk, &wide, b0, &cache, s, bias, rq, dst),
                            (1, 3) => tile_rows::<1, 3>(pa, k2, nk, &wide, b0, &cache, s, bias, rq, dst),
                            (3, 2) => tile_rows::<3, 2>(pa, k2, nk, &wide, b0, &cache, s, bias, rq, dst),
                            (2, 2) => tile_rows::<2, 2>(pa, k2, nk, &wide, b0, &cache, s, bias, rq, dst),
                            (1, 2) => tile_rows::<1, 2>(pa, k2, nk, &wide, b0, &cache, s, bias, rq, dst),
                            (3, _) => tile_rows::<3, 1>(pa, k2, nk, &wide, b0, &cache, s, bias, rq, dst),
                            (2, _) => tile_rows::<2, 1>(pa, k2, nk, &wide, b0, &cache, s, bias, rq, dst),
                            _ => tile_rows::<1, 1>(pa, k2, nk, &wide, b0, &cache, s, bias, rq, dst),
                        }
                        ox += np;
                    }
                }
            }
        }
    }
}

/// Requantisation constants of output blocks, the first [`CACHED`] prepared once per call.
#[cfg(target_arch = "x86_64")]
type ReqCache = [(usize, __m256i, Option<Req256>); CACHED];

/// One register tile of [`body_rows`]: `P` pixels (patches `k2` values apart at `patch`) x
/// `B` output blocks from `b0`, requantised and stored at `dst` (pixel stride `s.cout`).
///
/// # Safety
/// `patch` holds `P · k2` values; `wide` holds the widened weights of blocks `b0..b0 + B`
/// (`nk` vectors of 16 each); `dst` has the `P` pixels' channels of these blocks; AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_rows<const P: usize, const B: usize>(
    patch: *const i16,
    k2: usize,
    nk: usize,
    wide: &[i16; WIDE_W],
    b0: usize,
    cache: &ReqCache,
    s: &ConvShape,
    bias: &[i32],
    rq: &Requant,
    dst: *mut i8,
) {
    // SAFETY: forwarded to the caller; block b's weights are at (b0 + b) * nk * 16.
    unsafe {
        let mut req = [None::<Req256>; B];
        let mut acc = [[_mm256_setzero_si256(); B]; P];
        let mut ns = [0usize; B];
        for b in 0..B {
            let (n, bv, r) = match cache.get(b0 + b) {
                Some(&(n, bv, Some(r))) => (n, bv, r),
                _ => prep(s, bias, rq, b0 + b),
            };
            ns[b] = n;
            req[b] = Some(r);
            for a in acc.iter_mut() {
                a[b] = bv;
            }
        }
        let wp = wide.as_ptr().add(b0 * nk * 16);
        for g in 0..nk {
            for (p, a) in acc.iter_mut().enumerate() {
                let x = _mm256_set1_epi32((patch.add(p * k2 + 2 * g) as *const i32).read_unaligned());
                for (b, ab) in a.iter_mut().enumerate() {
                    let wv = _mm256_loadu_si256(wp.add((b * nk + g) * 16) as *const __m256i);
                    *ab = _mm256_add_epi32(*ab, _mm256_madd_epi16(x, wv));
                }
            }
        }
        for b in 0..B {
            let Some(r) = req[b] else { continue };
            let col: [__m256i; P] = std::array::from_fn(|p| acc[p][b]);
            finish(&col, dst.add((b0 + b) * L), s.cout, ns[b], &r);
        }
    }
}

/// [`tile_rows`] for 3 pixels x 4 blocks with the 12 accumulators as separate values, so that
/// they stay in registers (LLVM split the array form into one loop per accumulator).
///
/// # Safety
/// As [`tile_rows`] with `P = 3`, `B = 4`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_3x4(
    patch: *const i16,
    k2: usize,
    nk: usize,
    wide: &[i16; WIDE_W],
    b0: usize,
    cache: &ReqCache,
    s: &ConvShape,
    bias: &[i32],
    rq: &Requant,
    dst: *mut i8,
) {
    // SAFETY: forwarded to the caller; block b's weights are at (b0 + b) * nk * 16.
    unsafe {
        let get = |b: usize| match cache.get(b0 + b) {
            Some(&(n, bv, Some(r))) => (n, bv, r),
            _ => prep(s, bias, rq, b0 + b),
        };
        let q = [get(0), get(1), get(2), get(3)];
        let (mut a00, mut a01, mut a02, mut a03) = (q[0].1, q[1].1, q[2].1, q[3].1);
        let (mut a10, mut a11, mut a12, mut a13) = (a00, a01, a02, a03);
        let (mut a20, mut a21, mut a22, mut a23) = (a00, a01, a02, a03);
        let wp = wide.as_ptr().add(b0 * nk * 16);
        let (p0, p1, p2) = (patch, patch.add(k2), patch.add(2 * k2));
        let bc = |p: *const i16, g: usize| _mm256_set1_epi32((p.add(2 * g) as *const i32).read_unaligned());
        let wl = |b: usize, g: usize| _mm256_loadu_si256(wp.add((b * nk + g) * 16) as *const __m256i);
        for g in 0..nk {
            let (w0, w1, w2, w3) = (wl(0, g), wl(1, g), wl(2, g), wl(3, g));
            let x = bc(p0, g);
            a00 = _mm256_add_epi32(a00, _mm256_madd_epi16(x, w0));
            a01 = _mm256_add_epi32(a01, _mm256_madd_epi16(x, w1));
            a02 = _mm256_add_epi32(a02, _mm256_madd_epi16(x, w2));
            a03 = _mm256_add_epi32(a03, _mm256_madd_epi16(x, w3));
            let x = bc(p1, g);
            a10 = _mm256_add_epi32(a10, _mm256_madd_epi16(x, w0));
            a11 = _mm256_add_epi32(a11, _mm256_madd_epi16(x, w1));
            a12 = _mm256_add_epi32(a12, _mm256_madd_epi16(x, w2));
            a13 = _mm256_add_epi32(a13, _mm256_madd_epi16(x, w3));
            let x = bc(p2, g);
            a20 = _mm256_add_epi32(a20, _mm256_madd_epi16(x, w0));
            a21 = _mm256_add_epi32(a21, _mm256_madd_epi16(x, w1));
            a22 = _mm256_add_epi32(a22, _mm256_madd_epi16(x, w2));
            a23 = _mm256_add_epi32(a23, _mm256_madd_epi16(x, w3));
        }
        let cols = [[a00, a10, a20], [a01, a11, a21], [a02, a12, a22], [a03, a13, a23]];
        for (b, col) in cols.iter().enumerate() {
            finish(col, dst.add((b0 + b) * L), s.cout, q[b].0, &q[b].2);
        }
    }
}

/// The accumulators of `P` pixels (patches `k2` values apart) for one output block.
///
/// # Safety
/// `patch` holds `P · k2` values, `wb` `nk` weight vectors of 16 bytes; AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn dot<const P: usize>(
    patch: *const i16,
    k2: usize,
    nk: usize,
    wb: *const i8,
    bv: __m256i,
) -> [__m256i; P] {
    let mut acc = [bv; P];
    // SAFETY: forwarded to the caller.
    unsafe {
        for g in 0..nk {
            let wt = _mm256_cvtepi8_epi16(_mm_loadu_si128(wb.add(g * 16) as *const __m128i));
            for (p, a) in acc.iter_mut().enumerate() {
                let x = _mm256_set1_epi32((patch.add(p * k2 + 2 * g) as *const i32).read_unaligned());
                *a = _mm256_add_epi32(*a, _mm256_madd_epi16(x, wt));
            }
        }
    }
    acc
}

/// Requantises and stores `P` pixels of one output block (`n` channels, `cout` apart).
///
/// # Safety
/// `n` bytes of each of the `P` pixels are valid; AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn finish<const P: usize>(acc: &[__m256i; P], dst: *mut i8, cout: usize, n: usize, req: &Req256) {
    // SAFETY: forwarded to the caller; values are inside int8 after the clamp.
    unsafe {
        for (p, a) in acc.iter().enumerate() {
            let y = req.apply(*a);
            let h = _mm_packs_epi32(_mm256_castsi256_si128(y), _mm256_extracti128_si256::<1>(y));
            let b = _mm_packs_epi16(h, h);
            let d = dst.add(p * cout);
            if n == L {
                _mm_storel_epi64(d as *mut __m128i, b);
            } else {
                let mut t = [0i8; 16];
                _mm_storeu_si128(t.as_mut_ptr() as *mut __m128i, b);
                std::ptr::copy_nonoverlapping(t.as_ptr(), d, n);
            }
        }
    }
}
