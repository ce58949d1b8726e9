//! The 3x3 path of the AVX-512 VNNI depthwise kernel (strides 1 and 2 in each direction, any
//! padding, any channel count).
//!
//! Channel groups of 16 are walked one at a time over all requested rows, so the group's
//! weights and requantisation constants stay in registers. A column vector holds, per
//! channel, the 4 bytes of 4 consecutive input rows (flipped to unsigned), built from 4 row
//! loads and one `vpermb`. With vertical stride 1 one pass computes two output rows from the
//! same column vectors: the upper row uses taps `(w0, w1, w2, 0)`, the lower `(0, w0, w1, w2)`
//! (the packed weights shifted by one byte), so one `vpdpbusd` adds 3 taps of a column to each
//! row. With vertical stride 2 a pass computes one row from 3-row columns. Horizontally the
//! pass slides: each new column is multiplied into the 3 (stride 1) or 2 (stride 2) output
//! pixels whose window holds it, so every column vector is built once. Columns and rows outside
//! the image hold the zero point (`zp_in + 128` after the flip), which the bias correction
//! `−(zp_in + 128) · Σ w` cancels.
//!
//! With vertical stride 2, runs of 64 full channels go to the blocks of [`k3w`] instead.
//!
//! Requantisation takes the offset form of [`Fast512`] when the group qualifies (the usual
//! case: normalised multipliers, right shifts up to 22): the IFMA form when the per-channel
//! accumulator bound `|bias| + 255 Σ|w|` is below 2^19, the plain form below 2^30, else the
//! general [`Req512`]. Four finished output vectors are narrowed together (`vpackssdw`,
//! `vpacksswb`, byte clamp, one `vpermd`) and stored as four 16-byte pieces.

use super::super::vreq::{transpose4, Fast512, Req512};
use super::super::PackedQDw;
use super::k3w;
use crate::f32::dwconv::DwShape;
use crate::quant::{Requant, Rounding};
use std::arch::x86_64::*;
use std::ops::Range;

const L: usize = 16;

/// Whether the 3x3 path handles `s`.
pub(super) fn handles(s: &DwShape) -> bool {
    s.h > 0 && s.w > 0 && s.kh == 3 && s.kw == 3 && (1..=2).contains(&s.sh) && (1..=2).contains(&s.sw)
}

/// Constants of one channel group.
struct Grp {
    /// Channels per pixel (the column stride in bytes).
    c: usize,
    mask: u16,
    idx: __m512i,
    flip: __m512i,
    zq: __m512i,
    bv: __m512i,
    /// Weights of kernel column `kx` for the upper (`[0]`) and lower (`[1]`) output row.
    wt: [[__m512i; 3]; 2],
    lo: __m512i,
    hi: __m512i,
    perm: __m512i,
    fast: Fast512,
    slow: Req512,
}

/// Row slot pointers of one pass (input rows at column 0, channel `ch`; a slot outside the
/// image points at a valid row and is overwritten with the zero point when `BORDER`).
struct Pass {
    rp: [*const i8; 4],
    /// Bytes of the slots outside the image.
    kz: u64,
}

/// Requantisation kinds (the `K` parameter): the plain or IFMA offset form of [`Fast512`] with
/// double or single rounding, or the general [`Req512`].
pub(super) const FAST_D: u8 = 0;
pub(super) const FAST_S: u8 = 1;
pub(super) const FAST_D52: u8 = 2;
pub(super) const FAST_S52: u8 = 3;
const SLOW: u8 = 4;

/// Requantises one vector: `mbqm + zp_out` per lane (the clamp follows in [`narrow`]).
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi,avx512ifma")]
#[inline]
fn requant<const K: u8>(g: &Grp, x: __m512i) -> __m512i {
    // SAFETY: the features are enabled here.
    unsafe {
        match K {
            FAST_D => g.fast.apply::<true>(x),
            FAST_S => g.fast.apply::<false>(x),
            FAST_D52 => g.fast.apply52::<true>(x),
            FAST_S52 => g.fast.apply52::<false>(x),
            _ => g.slow.apply(x),
        }
    }
}

/// Output rows `rows` of a 3x3 depthwise convolution (see [`super::run`]).
///
/// # Safety
/// See [`super::super::QDwFn`]; `handles(s)`; the CPU supports AVX-512 F/BW/VL, VNNI, VBMI,
/// IFMA.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi,avx512ifma")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn run(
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
    let mut idx = [0u8; 64];
    for (b, x) in idx.iter_mut().enumerate() {
        *x = (16 * (b & 3) + (b >> 2)) as u8;
    }
    let perm: [i32; 16] = [0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15];
    // SAFETY: 64 bytes each.
    let (idx, perm) = unsafe {
        (_mm512_loadu_si512(idx.as_ptr() as *const _), _mm512_loadu_si512(perm.as_ptr() as *const _))
    };
    let flip = _mm512_set1_epi8(-128);
    let zq = _mm512_set1_epi8((zp as i8) ^ -128);
    let corr = _mm512_set1_epi32(zp + 128);
    let lo = _mm512_set1_epi8(rq.act_min as i8);
    let hi = _mm512_set1_epi8(rq.act_max as i8);
    let k255 = _mm512_set1_epi32(255);
    // Sign-free double rounding runs the single-rounding form (see `Fast512::sign_free`).
    let double = rq.rounding == Rounding::Double && !Fast512::sign_free(rq);
    // What a group of 16 channels needs: the corrected bias, the upper-row weights, and
    // whether the accumulators are small enough for the IFMA form (|acc| < 2^19) or the plain
    // form (|acc| < 2^30) of the fast requantisation.
    // SAFETY: bias has c values, wsum and wabs ceil(c / 16) * 16; the mask limits lanes to
    // ch..c; the group's weights are 3 vectors of 64 bytes at ch * 12.
    let prep = |ch: usize, mask: u16| unsafe {
        let b = _mm512_maskz_loadu_epi32(mask, bias.as_ptr().add(ch));
        let ws = _mm512_loadu_si512(w.wsum.as_ptr().add(ch) as *const _);
        let wa = _mm512_loadu_si512(w.wabs.as_ptr().add(ch) as *const _);
        let bv = _mm512_sub_epi32(b, _mm512_mullo_epi32(ws, corr));
        // |acc| <= |bias| + 255 Σ|w| (unsigned: |i32::MIN| is 2^31).
        let bound = _mm512_add_epi32(_mm512_abs_epi32(b), _mm512_mullo_epi32(wa, k255));
        let below = |x: u32| _mm512_mask_cmpge_epu32_mask(mask, bound, _mm512_set1_epi32(x as i32)) == 0;
        let gw = w.data.as_ptr().add(ch * 12);
        let up = [0, 1, 2].map(|kx| _mm512_loadu_si512(gw.add(kx * 64) as *const _));
        (bv, up, below(Fast512::BOUND52), below(Fast512::BOUND), bound)
    };
    // SAFETY (both): the requant vectors hold c channels when per channel (checked by the
    // caller); the mask limits lanes to ch..c.
    let fast =
        |ch: usize, mask: u16, ifma: bool, bound: __m512i| unsafe { Fast512::new(rq, ch, mask, ifma, bound) };
    let with_off = |bv: __m512i, f: &Fast512| _mm512_add_epi32(bv, _mm512_set1_epi32(f.offset()));
    let mut ch = 0;
    while ch < c {
        // SAFETY: ch (+ 64 for a block) is inside the channels; pointers at channel ch.
        unsafe {
            let o = out.as_mut_ptr().add(ch);
            let ip = input.as_ptr().add(ch);
            if s.sh == 2 && ch + 64 <= c {
                let g4 = [0, 1, 2, 3].map(|k| prep(ch + 16 * k, 0xffff));
                // One form for the block: IFMA if every group allows it.
                let mut ifma = g4.iter().all(|g| g.2);
                let try4 = |ifma: bool| {
                    [0, 1, 2, 3]
                        .map(|k| if g4[k].3 { fast(ch + 16 * k, 0xffff, ifma, g4[k].4) } else { None })
                };
                let mut f4 = try4(ifma);
                if ifma && f4.iter().any(Option::is_none) {
                    // A multiplier above 1 needs the plain form.
                    ifma = false;
                    f4 = try4(false);
                }
                if let [Some(f0), Some(f1), Some(f2), Some(f3)] = f4 {
                    let f = [f0, f1, f2, f3];
                    let bv = transpose4([0, 1, 2, 3].map(|k| with_off(g4[k].0, &f[k])));
                    let wk = [0, 1, 2].map(|kx| transpose4([0, 1, 2, 3].map(|k| g4[k].1[kx])));
                    let blk = k3w::Blk {
                        c,
                        flip,
                        zpv: _mm512_set1_epi8(zp as i8),
                        zq,
                        bv,
                        wt: [0, 1, 2, 3].map(|j| [wk[0][j], wk[1][j], wk[2][j]]),
                        fast: Fast512::transpose4(&f),
                        lo,
                        hi,
                    };
                    match (double, ifma) {
                        (true, true) => k3w::block::<FAST_D52>(s, ip, &blk, o, rows.clone()),
                        (true, false) => k3w::block::<FAST_D>(s, ip, &blk, o, rows.clone()),
                        (false, true) => k3w::block::<FAST_S52>(s, ip, &blk, o, rows.clone()),
                        (false, false) => k3w::block::<FAST_S>(s, ip, &blk, o, rows.clone()),
                    }
                    ch += 64;
                    continue;
                }
            }
            let mask: u16 = ((1u32 << (c - ch).min(L)) - 1) as u16;
            let (bv, up, small52, small, bound) = prep(ch, mask);
            let wt = [up, up.map(|v| _mm512_slli_epi32(v, 8))];
            // The IFMA form when the accumulators allow it, else the plain form (which also
            // takes multipliers above 1).
            let f = if small52 { fast(ch, mask, true, bound) } else { None };
            match f.or_else(|| if small { fast(ch, mask, false, bound) } else { None }) {
                Some(f) => {
                    let bv = with_off(bv, &f);
                    let slow = Req512::unused();
                    let g = Grp { c, mask, idx, flip, zq, bv, wt, lo, hi, perm, fast: f, slow };
                    match (double, f.is_ifma()) {
                        (true, true) => group::<FAST_D52>(s, ip, &g, o, rows.clone()),
                        (true, false) => group::<FAST_D>(s, ip, &g, o, rows.clone()),
                        (false, true) => group::<FAST_S52>(s, ip, &g, o, rows.clone()),
                        (false, false) => group::<FAST_S>(s, ip, &g, o, rows.clone()),
                    }
                }
                None => {
                    let slow = Req512::load(rq, ch, mask);
                    let g =
                        Grp { c, mask, idx, flip, zq, bv, wt, lo, hi, perm, fast: Fast512::zeroed(), slow };
                    group::<SLOW>(s, ip, &g, o, rows.clone());
                }
            }
        }
        ch += L;
    }
}

/// The steps of a pass whose columns all lie inside the image: `lo .. hi` (step `ox` reads
/// columns `ox · sw − pad_left + 2 ..` up to `+ sw − 1`).
pub(super) fn interior(s: &DwShape, sw: usize) -> (usize, usize) {
    let (pl, sw, w) = (s.pad.left as isize, sw as isize, s.w as isize);
    let lo = if pl > 2 { (pl - 2 + sw - 1) / sw } else { 0 };
    // Largest first column of an interior step.
    let last = w - sw;
    let hi = if last + pl - 2 >= 0 { (last + pl - 2) / sw + 1 } else { 0 };
    (lo as usize, (hi as usize).min(s.ow))
}

/// One channel group over the requested rows: dispatches on the strides and a full group.
///
/// # Safety
/// As [`run`]; `ip` and `o` point at channel `ch` of the input and output.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi,avx512ifma")]
#[inline]
unsafe fn group<const K: u8>(s: &DwShape, ip: *const i8, g: &Grp, o: *mut i8, rows: Range<usize>) {
    // SAFETY: forwarded; the constants equal the shape's strides, FULL equals a full mask.
    unsafe {
        match (s.sh, s.sw, g.mask == 0xffff) {
            (1, 1, true) => rows_of::<2, 1, 1, true, K>(s, ip, g, o, rows),
            (1, 1, false) => rows_of::<2, 1, 1, false, K>(s, ip, g, o, rows),
            (2, 2, true) => rows_of::<1, 2, 2, true, K>(s, ip, g, o, rows),
            (2, 2, false) => rows_of::<1, 2, 2, false, K>(s, ip, g, o, rows),
            (1, 2, true) => rows_of::<2, 1, 2, true, K>(s, ip, g, o, rows),
            (1, 2, false) => rows_of::<2, 1, 2, false, K>(s, ip, g, o, rows),
            (2, 1, true) => rows_of::<1, 2, 1, true, K>(s, ip, g, o, rows),
            _ => rows_of::<1, 2, 1, false, K>(s, ip, g, o, rows),
        }
    }
}

/// The passes over the rows: `NR` output rows per pass (2 at vertical stride 1, else 1),
/// vertical stride `SH`, horizontal stride `SW`.
///
/// # Safety
/// As [`group`]; the constants match the shape and mask.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi,avx512ifma")]
#[inline]
unsafe fn rows_of<const NR: usize, const SH: usize, const SW: usize, const FULL: bool, const K: u8>(
    s: &DwShape,
    ip: *const i8,
    g: &Grp,
    o: *mut i8,
    rows: Range<usize>,
) {
    let slots = (NR - 1) * SH + 3;
    let row_bytes = s.w * s.c;
    let mut oy = rows.start;
    while oy < rows.end {
        let nrow = (rows.end - oy).min(NR);
        let iy0 = (oy * SH) as isize - s.pad.top as isize;
        let mut p = Pass { rp: [ip; 4], kz: 0 };
        for j in 0..slots {
            let iy = iy0 + j as isize;
            if iy >= 0 && iy < s.h as isize {
                // SAFETY: row iy is inside the image.
                p.rp[j] = unsafe { ip.add(iy as usize * row_bytes) };
            } else {
                p.kz |= 0x1111_1111_1111_1111u64 << j;
                // Any valid row (h > 0); its bytes are replaced by the zero point.
                let v = iy.clamp(0, s.h as isize - 1) as usize;
                // SAFETY: row v is inside the image.
                p.rp[j] = unsafe { ip.add(v * row_bytes) };
            }
        }
        // SAFETY: output row oy - rows.start (and the next when nrow == 2) of the slice.
        let dst = unsafe { o.add((oy - rows.start) * s.ow * s.c) };
        // SAFETY: forwarded; the pass's pointers are valid rows. A lone last row of a
        // two-row pass runs as a one-row pass (its slots 0..3 are the same rows).
        unsafe {
            match (p.kz != 0, NR == 2 && nrow == 1) {
                (true, false) => pass::<NR, SW, FULL, true, K>(s, g, &p, dst, nrow),
                (false, false) => pass::<NR, SW, FULL, false, K>(s, g, &p, dst, nrow),
                (true, true) => pass::<1, SW, FULL, true, K>(s, g, &p, dst, 1),
                (false, true) => pass::<1, SW, FULL, false, K>(s, g, &p, dst, 1),
            }
        }
        oy += NR;
    }
}

/// The column vector of image column `ix` (inside the image): slots `0..4` for `NR == 2`
/// output rows, else `0..3`.
///
/// # Safety
/// The pass's row pointers are valid for column `ix` and the lanes of `g.mask` (all if
/// `FULL`).
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi,avx512ifma")]
#[inline]
unsafe fn col<const NR: usize, const FULL: bool, const BORDER: bool>(
    g: &Grp,
    p: &Pass,
    ix: usize,
) -> __m512i {
    let off = ix * g.c;
    // SAFETY: forwarded to the caller.
    unsafe {
        let mut z = _mm512_zextsi128_si512(ld::<FULL>(g, p.rp[0].add(off)));
        z = _mm512_inserti32x4::<1>(z, ld::<FULL>(g, p.rp[1].add(off)));
        z = _mm512_inserti32x4::<2>(z, ld::<FULL>(g, p.rp[2].add(off)));
        if NR == 2 {
            z = _mm512_inserti32x4::<3>(z, ld::<FULL>(g, p.rp[3].add(off)));
        }
        let v = _mm512_xor_si512(_mm512_permutexvar_epi8(g.idx, z), g.flip);
        if BORDER {
            _mm512_mask_mov_epi8(v, p.kz, g.zq)
        } else {
            v
        }
    }
}

/// The group's 16 bytes at `q` (masked unless `FULL`).
///
/// # Safety
/// `q` is valid for 16 bytes (the lanes of `g.mask` unless `FULL`).
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi,avx512ifma")]
#[inline]
unsafe fn ld<const FULL: bool>(g: &Grp, q: *const i8) -> __m128i {
    // SAFETY: forwarded to the caller; masked-off lanes are not accessed.
    unsafe {
        if FULL {
            _mm_loadu_si128(q as *const __m128i)
        } else {
            _mm_maskz_loadu_epi8(g.mask, q)
        }
    }
}

/// [`col`] for any column index (the zero-point vector outside the image).
///
/// # Safety
/// As [`col`] for columns inside `0..s.w`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi,avx512ifma")]
#[inline]
unsafe fn col_checked<const NR: usize, const FULL: bool, const BORDER: bool>(
    g: &Grp,
    p: &Pass,
    ix: isize,
    w: usize,
) -> __m512i {
    if ix >= 0 && (ix as usize) < w {
        // SAFETY: ix is inside the image.
        unsafe { col::<NR, FULL, BORDER>(g, p, ix as usize) }
    } else {
        g.zq
    }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi,avx512ifma")]
#[inline]
fn dp(a: __m512i, x: __m512i, w: __m512i) -> __m512i {
    _mm512_dpbusd_epi32(a, x, w)
}

/// One pass: `NR` output rows (only the first `nrow` stored) starting at `dst`.
///
/// # Safety
/// As [`rows_of`]; `p` holds the pass's rows; `dst` is output row 0 of the pass at channel
/// `ch` (row 1 follows `s.ow * s.c` bytes later when `nrow == 2`).
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi,avx512ifma")]
#[inline]
unsafe fn pass<const NR: usize, const SW: usize, const FULL: bool, const BORDER: bool, const K: u8>(
    s: &DwShape,
    g: &Grp,
    p: &Pass,
    dst: *mut i8,
    nrow: usize,
) {
    let (w, ow, c) = (s.w, s.ow, s.c);
    let pl = s.pad.left as isize;
    let row1 = ow * c;
    // Partial sums: pa = pixel ox (columns 0 and 1 added), pb = pixel ox + 1 (column 0; SW = 1).
    let mut pa = [g.bv; NR];
    let mut pb = [g.bv; NR];
    // SAFETY (whole pass): columns are read only inside 0..w (checked, or inside the interior
    // range); stores go to pixels 0..ow of the pass's stored rows.
    unsafe {
        let c0 = col_checked::<NR, FULL, BORDER>(g, p, -pl, w);
        let c1 = col_checked::<NR, FULL, BORDER>(g, p, 1 - pl, w);
        for r in 0..NR {
            pa[r] = dp(dp(pa[r], c0, g.wt[r][0]), c1, g.wt[r][1]);
            if SW == 1 {
                pb[r] = dp(pb[r], c1, g.wt[r][0]);
            }
        }
        // Step ox uses columns ox * SW - pl + 2 (.. + 3 at SW = 2).
        let first = |ox: usize| ox as isize * SW as isize - pl + 2;
        let (int_lo, int_hi) = interior(s, SW);
        // Pixels per flush: 4 output vectors.
        let per = 4 / NR;
        let mut ox = 0;
        // Three chunks at a time where possible: at stride 1 the partial sums rotate through
        // three registers per row, so the loop closes without register moves.
        if SW == 1 {
            while ox >= int_lo && ox + 3 * per <= int_hi {
                for _ in 0..3 {
                    chunk::<NR, SW, FULL, BORDER, false, K>(
                        g,
                        p,
                        &mut pa,
                        &mut pb,
                        first(ox),
                        w,
                        dst.add(ox * c),
                        row1,
                        nrow,
                        per,
                    );
                    ox += per;
                }
            }
        }
        while ox < ow {
            let n = (ow - ox).min(per);
            if n == per && ox >= int_lo && ox + per <= int_hi {
                chunk::<NR, SW, FULL, BORDER, false, K>(
                    g,
                    p,
                    &mut pa,
                    &mut pb,
                    first(ox),
                    w,
                    dst.add(ox * c),
                    row1,
                    nrow,
                    n,
                );
            } else {
                chunk::<NR, SW, FULL, BORDER, true, K>(
                    g,
                    p,
                    &mut pa,
                    &mut pb,
                    first(ox),
                    w,
                    dst.add(ox * c),
                    row1,
                    nrow,
                    n,
                );
            }
            ox += n;
        }
    }
}

/// `n` (up to `4 / NR`) steps from the one whose first new column is `ix`, narrowed together;
/// stores them for the first `nrow` rows at `d` (row 1 at `d + row1`).
///
/// # Safety
/// As [`pass`]; without `CHECK`, `n == 4 / NR` and the steps' columns are inside the image; `d`
/// is the output of the step's pixel.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi,avx512ifma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn chunk<
    const NR: usize,
    const SW: usize,
    const FULL: bool,
    const BORDER: bool,
    const CHECK: bool,
    const K: u8,
>(
    g: &Grp,
    p: &Pass,
    pa: &mut [__m512i; NR],
    pb: &mut [__m512i; NR],
    ix: isize,
    w: usize,
    d: *mut i8,
    row1: usize,
    nrow: usize,
    n: usize,
) {
    let mut v = [g.bv; 4];
    // SAFETY: forwarded to the caller.
    unsafe {
        for k in 0..4 / NR {
            if CHECK && k >= n {
                break;
            }
            step::<NR, SW, FULL, BORDER, CHECK>(g, p, pa, pb, ix + (k * SW) as isize, w, &mut v, k);
        }
        // Vectors past the last step (CHECK) are not stored: leave them unconverted.
        let mut q = v;
        for (j, x) in q.iter_mut().enumerate() {
            if !CHECK || j < n * NR {
                *x = requant::<K>(g, *x);
            }
        }
        let y = narrow(g, q);
        for k in 0..4 / NR {
            for r in 0..NR {
                if (CHECK && k >= n) || (NR == 2 && r >= nrow) {
                    continue;
                }
                store::<FULL>(g, y, k * NR + r, d.add(r * row1 + k * g.c));
            }
        }
    }
}

/// One horizontal step: adds the step's new column(s) (from `ix`) to the partial sums, writes
/// the finished pixel's `NR` vectors to `v[k * NR ..]`. `CHECK`: columns may lie outside the
/// image.
///
/// # Safety
/// As [`pass`]; without `CHECK`, the step's columns are inside the image.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi,avx512ifma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn step<const NR: usize, const SW: usize, const FULL: bool, const BORDER: bool, const CHECK: bool>(
    g: &Grp,
    p: &Pass,
    pa: &mut [__m512i; NR],
    pb: &mut [__m512i; NR],
    ix: isize,
    w: usize,
    v: &mut [__m512i; 4],
    k: usize,
) {
    // SAFETY: forwarded to the caller.
    unsafe {
        let a = if CHECK {
            col_checked::<NR, FULL, BORDER>(g, p, ix, w)
        } else {
            col::<NR, FULL, BORDER>(g, p, ix as usize)
        };
        if SW == 1 {
            for r in 0..NR {
                v[k * NR + r] = dp(pa[r], a, g.wt[r][2]);
                pa[r] = dp(pb[r], a, g.wt[r][1]);
                pb[r] = dp(g.bv, a, g.wt[r][0]);
            }
        } else {
            let b = if CHECK {
                col_checked::<NR, FULL, BORDER>(g, p, ix + 1, w)
            } else {
                col::<NR, FULL, BORDER>(g, p, ix as usize + 1)
            };
            for r in 0..NR {
                v[k * NR + r] = dp(pa[r], a, g.wt[r][2]);
                pa[r] = dp(dp(g.bv, a, g.wt[r][0]), b, g.wt[r][1]);
            }
        }
    }
}

/// Clamps and narrows four int32 vectors to int8: lane `j` (16 bytes) of the result holds
/// vector `j`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi,avx512ifma")]
#[inline]
fn narrow(g: &Grp, v: [__m512i; 4]) -> __m512i {
    let a = _mm512_packs_epi32(v[0], v[1]);
    let b = _mm512_packs_epi32(v[2], v[3]);
    let y = _mm512_packs_epi16(a, b);
    let y = _mm512_min_epi8(_mm512_max_epi8(y, g.lo), g.hi);
    _mm512_permutexvar_epi32(g.perm, y)
}

/// Stores lane `j` of `y` at `d` (the group's lanes).
///
/// # Safety
/// `d` is valid for 16 bytes (the lanes of `g.mask` unless `FULL`).
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx512vbmi,avx512ifma")]
#[inline]
unsafe fn store<const FULL: bool>(g: &Grp, y: __m512i, j: usize, d: *mut i8) {
    let x = match j {
        0 => _mm512_castsi512_si128(y),
        1 => _mm512_extracti32x4_epi32::<1>(y),
        2 => _mm512_extracti32x4_epi32::<2>(y),
        _ => _mm512_extracti32x4_epi32::<3>(y),
    };
    // SAFETY: forwarded to the caller.
    unsafe {
        if FULL {
            _mm_storeu_si128(d as *mut __m128i, x);
        } else {
            _mm_mask_storeu_epi8(d, g.mask, x);
        }
    }
}
