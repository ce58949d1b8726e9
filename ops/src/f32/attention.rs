//! Multi-head self-attention over one token sequence, with a fused `qkv` input as timm's
//! `Attention` produces it.
//!
//! `qkv` is row-major `[n, 3d]`: columns `[0, d)` are q, `[d, 2d)` k, `[2d, 3d)` v; head `h`
//! owns columns `[h * hd, (h + 1) * hd)` of each, `hd = d / heads`. Output row `i` is
//! `concat_h softmax(q_i k^T * hd^-0.5) v` (`[n, d]`).
//!
//! Every variant computes the softmax over blocks of up to [`KEY_BLOCK`] keys, online across
//! blocks (running maximum and sum), so no `n x n` matrix is stored and `exp` only ever sees
//! non-positive arguments: nothing can overflow. The fast variants first copy k (transposed)
//! and v of each head into zero-padded scratch ([`prepare`]); they then take
//! [`QUERY_BLOCK`] queries at a time: the block's scores as a register-tiled product with the
//! transposed keys, one softmax pass, and probabilities times v as a second tiled product.

use crate::isa::Level;
use crate::Isa;
use std::ops::Range;

/// Keys per block of the online softmax (sequences up to this length take one block).
pub const KEY_BLOCK: usize = 512;
/// Largest head width supported.
pub const MAX_HEAD_DIM: usize = 256;
/// Queries per block of the fast kernels (each loaded key or value row serves this many).
pub const QUERY_BLOCK: usize = 8;
/// Lanes of the fixed-size inner loops.
const LANES: usize = 16;

/// Kernel names, indexed like [`Isa`] (`Scalar`, `Wide`, `Avx2`, `Avx512`).
pub const VARIANT_NAMES: [&str; 4] = [
    "f32_attention_q1k512_scalar",
    "f32_attention_q8k512_wide",
    "f32_attention_q8k512_avx2",
    "f32_attention_q8k512_avx512",
];

fn padded(n: usize, to: usize) -> usize {
    n.div_ceil(to) * to
}

/// Scratch floats [`prepare`] needs for one sequence.
pub fn scratch_len(n: usize, d: usize, heads: usize) -> usize {
    let hd = d / heads.max(1);
    heads * (hd * padded(n, LANES) + n * padded(hd, LANES))
}

/// Copies, for each head, k transposed (`[hd][n padded to 16]`) and v (`[n][hd padded to
/// 16]`) into `scratch`, zero-padded.
///
/// # Panics
/// If `heads` does not divide `d` or a slice is too short (planner bugs).
pub fn prepare(n: usize, d: usize, heads: usize, qkv: &[f32], scratch: &mut [f32]) {
    assert!(heads > 0 && d.is_multiple_of(heads), "attention: d not a multiple of heads");
    assert!(qkv.len() >= n * 3 * d && scratch.len() >= scratch_len(n, d, heads), "prepare: slice too short");
    let hd = d / heads;
    let (np, hp) = (padded(n, LANES), padded(hd, LANES));
    let (kt, vp) = scratch.split_at_mut(heads * hd * np);
    let vp = &mut vp[..heads * n * hp];
    // k transposed 16 keys at a time: 16 source rows stay in cache while every column's
    // 16 values are written contiguously (kt row `h * hd + t` is k column `h * hd + t`).
    for j0 in (0..np).step_by(LANES) {
        let nb = LANES.min(n - j0);
        let mut src: [&[f32]; LANES] = [&[]; LANES];
        for (jj, r) in src.iter_mut().enumerate().take(nb) {
            *r = &qkv[(j0 + jj) * 3 * d + d..][..d];
        }
        for (c, dst) in kt.chunks_exact_mut(np).enumerate() {
            let dst = &mut dst[j0..j0 + LANES];
            for (jj, x) in dst.iter_mut().enumerate() {
                *x = if jj < nb { src[jj][c] } else { 0.0 };
            }
        }
    }
    for j in 0..n {
        let v = &qkv[j * 3 * d + 2 * d..][..d];
        for h in 0..heads {
            let dst = &mut vp[(h * n + j) * hp..][..hp];
            dst[..hd].copy_from_slice(&v[h * hd..(h + 1) * hd]);
            dst[hd..].fill(0.0);
        }
    }
}

/// Reference: output rows `rows` (into `out`, exactly those rows) read straight from `qkv`,
/// one query at a time, libm `exp`.
///
/// # Panics
/// If `heads` does not divide `d`, the head is wider than [`MAX_HEAD_DIM`], or a slice is
/// too short (planner bugs).
pub fn attend_reference(n: usize, d: usize, heads: usize, qkv: &[f32], out: &mut [f32], rows: Range<usize>) {
    check(n, d, heads, qkv, out, &rows);
    let hd = d / heads;
    let scale = 1.0 / (hd as f32).sqrt();
    let mut acc = [0.0f32; MAX_HEAD_DIM];
    let mut s = [0.0f32; KEY_BLOCK];
    for (ri, i) in rows.enumerate() {
        for h in 0..heads {
            let q = &qkv[i * 3 * d + h * hd..][..hd];
            let acc = &mut acc[..hd];
            acc.fill(0.0);
            let (mut m, mut l) = (f32::NEG_INFINITY, 0.0f32);
            let mut j0 = 0;
            while j0 < n {
                let nb = KEY_BLOCK.min(n - j0);
                for (jj, sv) in s[..nb].iter_mut().enumerate() {
                    let k = &qkv[(j0 + jj) * 3 * d + d + h * hd..][..hd];
                    *sv = q.iter().zip(k).map(|(a, b)| a * scale * b).sum();
                }
                let new_m = s[..nb].iter().copied().fold(m, f32::max);
                let corr = if m == f32::NEG_INFINITY { 0.0 } else { (m - new_m).exp() };
                l *= corr;
                acc.iter_mut().for_each(|a| *a *= corr);
                for (jj, &sv) in s[..nb].iter().enumerate() {
                    let p = (sv - new_m).exp();
                    l += p;
                    let v = &qkv[(j0 + jj) * 3 * d + 2 * d + h * hd..][..hd];
                    acc.iter_mut().zip(v).for_each(|(a, &vv)| *a += p * vv);
                }
                m = new_m;
                j0 += nb;
            }
            for (o, a) in out[ri * d + h * hd..][..hd].iter_mut().zip(acc.iter()) {
                *o = a / l;
            }
        }
    }
}

fn check(n: usize, d: usize, heads: usize, qkv: &[f32], out: &[f32], rows: &Range<usize>) {
    assert!(heads > 0 && d.is_multiple_of(heads), "attention: d not a multiple of heads");
    assert!(d / heads <= MAX_HEAD_DIM, "attention: head too wide");
    assert!(qkv.len() >= n * 3 * d, "attention: qkv too short");
    assert!(rows.end <= n && out.len() >= rows.len() * d, "attention: out too short");
}

/// `exp(x)` for `x <= 0` (`x` below -87 is taken as -87): range reduction to
/// `r in [-ln2/2, ln2/2]` and a degree-6 Taylor polynomial, within about 1 ulp of libm; only
/// float and integer lane operations, so loops over it vectorise.
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // 1.5 * 2^23: adding it rounds to an integer held in the low mantissa bits.
    const MAGIC: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 0.0);
    let t = x * LOG2E + MAGIC;
    let n = t - MAGIC;
    let ni = t.to_bits().wrapping_sub(MAGIC.to_bits());
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    f32::from_bits(ni.wrapping_add(127) << 23) * p
}

/// Multiply-add as the portable variant compiles it.
trait Madd {
    fn madd(a: f32, b: f32, c: f32) -> f32;
}

struct Unfused;
impl Madd for Unfused {
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

/// Per-block state of the fast kernels: `QUERY_BLOCK` scaled queries, their scores /
/// probabilities over one key block, and their output accumulators.
struct Block {
    q: [[f32; MAX_HEAD_DIM]; QUERY_BLOCK],
    s: [[f32; KEY_BLOCK]; QUERY_BLOCK],
    acc: [[f32; MAX_HEAD_DIM]; QUERY_BLOCK],
    m: [f32; QUERY_BLOCK],
    l: [f32; QUERY_BLOCK],
}

impl Block {
    #[inline(always)]
    fn new() -> Block {
        Block {
            q: [[0.0; MAX_HEAD_DIM]; QUERY_BLOCK],
            s: [[0.0; KEY_BLOCK]; QUERY_BLOCK],
            acc: [[0.0; MAX_HEAD_DIM]; QUERY_BLOCK],
            m: [0.0; QUERY_BLOCK],
            l: [0.0; QUERY_BLOCK],
        }
    }

    /// Loads the (scaled) queries `i0..i0 + qb` of head `h`, repeating the last one in the
    /// unused slots, and resets the softmax state and the first `hp` accumulator lanes.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn start(
        &mut self,
        qkv: &[f32],
        d: usize,
        hd: usize,
        hp: usize,
        h: usize,
        i0: usize,
        qb: usize,
        scale: f32,
    ) {
        for b in 0..QUERY_BLOCK {
            let src = &qkv[(i0 + b.min(qb - 1)) * 3 * d + h * hd..][..hd];
            for (q, &x) in self.q[b][..hd].iter_mut().zip(src) {
                *q = x * scale;
            }
            self.acc[b][..hp].fill(0.0);
            self.m[b] = f32::NEG_INFINITY;
            self.l[b] = 0.0;
        }
    }

    /// Writes the first `qb` normalised rows of head `h` into `out` (rows relative to `i0`).
    #[inline(always)]
    fn finish(&self, out: &mut [f32], d: usize, hd: usize, h: usize, row0: usize, qb: usize) {
        for b in 0..qb {
            let inv = 1.0 / self.l[b];
            let o = &mut out[(row0 + b) * d + h * hd..][..hd];
            for (o, &a) in o.iter_mut().zip(&self.acc[b][..hd]) {
                *o = a * inv;
            }
        }
    }
}

/// The portable fast kernel. Each query's arithmetic is independent of the other queries
/// of its block, so any split of `rows` gives bit-identical results.
#[inline(always)]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
fn attend_blocked<M: Madd>(
    n: usize,
    d: usize,
    heads: usize,
    qkv: &[f32],
    scratch: &[f32],
    out: &mut [f32],
    rows: Range<usize>,
) {
    const QH: usize = 4;
    let hd = d / heads;
    let (np, hp) = (padded(n, LANES), padded(hd, LANES));
    let (kt, vp) = scratch.split_at(heads * hd * np);
    let scale = 1.0 / (hd as f32).sqrt();
    let mut blk = Block::new();
    let mut i0 = rows.start;
    while i0 < rows.end {
        let qb = QUERY_BLOCK.min(rows.end - i0);
        for h in 0..heads {
            blk.start(qkv, d, hd, hp, h, i0, qb, scale);
            let kh = &kt[h * hd * np..(h + 1) * hd * np];
            for j0 in (0..n).step_by(KEY_BLOCK) {
                let valid = KEY_BLOCK.min(n - j0);
                let nv = valid.div_ceil(LANES);
                // Scores, 16 keys x 4 queries at a time.
                for v in 0..nv {
                    for g in 0..QUERY_BLOCK / QH {
                        let mut a = [[0.0f32; LANES]; QH];
                        for t in 0..hd {
                            let k: &[f32; LANES] = match kh[t * np + j0 + v * LANES..][..LANES].try_into() {
                                Ok(r) => r,
                                Err(_) => return,
                            };
                            for b in 0..QH {
                                let qt = blk.q[g * QH + b][t];
                                for c in 0..LANES {
                                    a[b][c] = M::madd(qt, k[c], a[b][c]);
                                }
                            }
                        }
                        for b in 0..QH {
                            blk.s[g * QH + b][v * LANES..][..LANES].copy_from_slice(&a[b]);
                        }
                    }
                }
                // Softmax over the block, lane-parallel maximum and sum.
                for b in 0..QUERY_BLOCK {
                    let s = &mut blk.s[b][..nv * LANES];
                    s[valid..].fill(f32::NEG_INFINITY);
                    let mut mx = [f32::NEG_INFINITY; LANES];
                    for ch in s.chunks_exact(LANES) {
                        for c in 0..LANES {
                            mx[c] = mx[c].max(ch[c]);
                        }
                    }
                    let new_m = mx.iter().copied().fold(blk.m[b], f32::max);
                    let corr =
                        if blk.m[b] == f32::NEG_INFINITY { 0.0 } else { exp_nonpositive(blk.m[b] - new_m) };
                    let mut sum = [0.0f32; LANES];
                    for (ci, ch) in s.chunks_exact_mut(LANES).enumerate() {
                        for c in 0..LANES {
                            // Padded keys take no weight.
                            let p = if ci * LANES + c < valid { exp_nonpositive(ch[c] - new_m) } else { 0.0 };
                            ch[c] = p;
                            sum[c] += p;
                        }
                    }
                    blk.l[b] = blk.l[b] * corr + sum.iter().sum::<f32>();
                    if corr != 1.0 {
                        for a in blk.acc[b][..hp].iter_mut() {
                            *a *= corr;
                        }
                    }
                    blk.m[b] = new_m;
                }
                // Probabilities times v, 16 lanes x 4 queries at a time.
                for c0 in (0..hp).step_by(LANES) {
                    for g in 0..QUERY_BLOCK / QH {
                        let mut a = [[0.0f32; LANES]; QH];
                        for b in 0..QH {
                            a[b].copy_from_slice(&blk.acc[g * QH + b][c0..c0 + LANES]);
                        }
                        for jj in 0..valid {
                            let v: &[f32; LANES] = match vp[(h * n + j0 + jj) * hp + c0..][..LANES].try_into()
                            {
                                Ok(r) => r,
                                Err(_) => return,
                            };
                            for b in 0..QH {
                                let p = blk.s[g * QH + b][jj];
                                for c in 0..LANES {
                                    a[b][c] = M::madd(p, v[c], a[b][c]);
                                }
                            }
                        }
                        for b in 0..QH {
                            blk.acc[g * QH + b][c0..c0 + LANES].copy_from_slice(&a[b]);
                        }
                    }
                }
            }
            blk.finish(out, d, hd, h, i0 - rows.start, qb);
        }
        i0 += qb;
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{padded, Block, KEY_BLOCK, LANES, QUERY_BLOCK};
    use std::arch::x86_64::*;
    use std::ops::Range;

    /// Vector `exp(x)` for `x <= 0`, the same steps as [`super::exp_nonpositive`].
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn exp512(x: __m512) -> __m512 {
        // The arguments are `s - max(s)` (never positive); the clamp only tames `-inf`.
        let x = _mm512_max_ps(x, _mm512_set1_ps(-87.0));
        let magic = _mm512_set1_ps(12_582_912.0);
        let t = _mm512_fmadd_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E), magic);
        let nf = _mm512_sub_ps(t, magic);
        let r = _mm512_fnmadd_ps(nf, _mm512_set1_ps(0.693_145_75), x);
        let r = _mm512_fnmadd_ps(nf, _mm512_set1_ps(1.428_606_8e-6), r);
        let mut y = _mm512_set1_ps(1.0 / 720.0);
        for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
            y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(c));
        }
        // y * 2^nf in one rounding, as the scalar version's exponent-bits multiply.
        _mm512_scalef_ps(y, nf)
    }

    /// Scores of the 8 queries of `blk` against keys `v0 * 16..(v0 + NV) * 16` of the block
    /// whose transposed keys start at `k` (row stride `np`), into `blk.s`.
    ///
    /// # Safety
    /// `k` must cover `hd` rows of stride `np` with `(v0 + NV) * 16` readable floats each;
    /// `(v0 + NV) * 16 <= KEY_BLOCK`; `hd <= MAX_HEAD_DIM`; the CPU supports AVX-512 F.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn qk_tile<const NV: usize>(blk: &mut Block, k: *const f32, np: usize, hd: usize, v0: usize) {
        let mut acc = [[_mm512_setzero_ps(); NV]; QUERY_BLOCK];
        // SAFETY: reads stay within the caller's bounds (see `# Safety`).
        unsafe {
            let mut kp = k.add(v0 * LANES);
            for t in 0..hd {
                let mut kv = [_mm512_setzero_ps(); NV];
                for (v, x) in kv.iter_mut().enumerate() {
                    *x = _mm512_loadu_ps(kp.add(v * LANES));
                }
                for (b, row) in acc.iter_mut().enumerate() {
                    let qv = _mm512_set1_ps(*blk.q.get_unchecked(b).get_unchecked(t));
                    for (v, x) in row.iter_mut().enumerate() {
                        *x = _mm512_fmadd_ps(qv, kv[v], *x);
                    }
                }
                // wrapping: after the last step the pointer may pass the end (never read).
                kp = kp.wrapping_add(np);
            }
            for (b, row) in acc.iter().enumerate() {
                for (v, x) in row.iter().enumerate() {
                    _mm512_storeu_ps(blk.s[b].as_mut_ptr().add((v0 + v) * LANES), *x);
                }
            }
        }
    }

    /// Accumulates `blk.s[..][..valid] x v` into lanes `c0 * 16..(c0 + NC) * 16` of
    /// `blk.acc`, `v` pointing at the block's first value row (row stride `hp`).
    ///
    /// # Safety
    /// `v` must cover `valid` rows of stride `hp >= (c0 + NC) * 16`; `valid <= KEY_BLOCK`;
    /// `(c0 + NC) * 16 <= MAX_HEAD_DIM`; the CPU supports AVX-512 F.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn pv_tile<const NC: usize>(blk: &mut Block, v: *const f32, hp: usize, valid: usize, c0: usize) {
        let mut acc = [[_mm512_setzero_ps(); NC]; QUERY_BLOCK];
        // SAFETY: accesses stay within the caller's bounds (see `# Safety`).
        unsafe {
            for (b, row) in acc.iter_mut().enumerate() {
                for (c, x) in row.iter_mut().enumerate() {
                    *x = _mm512_loadu_ps(blk.acc[b].as_ptr().add((c0 + c) * LANES));
                }
            }
            let mut vp = v.add(c0 * LANES);
            for jj in 0..valid {
                let mut vv = [_mm512_setzero_ps(); NC];
                for (c, x) in vv.iter_mut().enumerate() {
                    *x = _mm512_loadu_ps(vp.add(c * LANES));
                }
                for (b, row) in acc.iter_mut().enumerate() {
                    let pv = _mm512_set1_ps(*blk.s.get_unchecked(b).get_unchecked(jj));
                    for (c, x) in row.iter_mut().enumerate() {
                        *x = _mm512_fmadd_ps(pv, vv[c], *x);
                    }
                }
                // wrapping: after the last row the pointer may pass the end (never read).
                vp = vp.wrapping_add(hp);
            }
            for (b, row) in acc.iter().enumerate() {
                for (c, x) in row.iter().enumerate() {
                    _mm512_storeu_ps(blk.acc[b].as_mut_ptr().add((c0 + c) * LANES), *x);
                }
            }
        }
    }

    /// AVX-512 kernel: 8 queries at a time against a block of up to `KEY_BLOCK` keys,
    /// scores as an 8 x 48 register tile over the transposed keys, one softmax pass per
    /// block (vector polynomial `exp`), then probabilities times v as an 8 x 48 tile.
    ///
    /// # Safety
    /// The CPU must support AVX-512 F; `check` and the scratch length check of
    /// [`super::attend_isa`] must have passed.
    #[target_feature(enable = "avx512f,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn attend_avx512(
        n: usize,
        d: usize,
        heads: usize,
        qkv: &[f32],
        sc: &[f32],
        out: &mut [f32],
        rows: Range<usize>,
    ) {
        let hd = d / heads;
        let (np, hp) = (padded(n, LANES), padded(hd, LANES));
        let (kt, vp) = sc.split_at(heads * hd * np);
        let vp = &vp[..heads * n * hp];
        let scale = 1.0 / (hd as f32).sqrt();
        let chunks = hp / LANES;
        let mut blk = Block::new();
        let mut i0 = rows.start;
        while i0 < rows.end {
            let qb = QUERY_BLOCK.min(rows.end - i0);
            for h in 0..heads {
                blk.start(qkv, d, hd, hp, h, i0, qb, scale);
                for j0 in (0..n).step_by(KEY_BLOCK) {
                    let valid = KEY_BLOCK.min(n - j0);
                    let nv = valid.div_ceil(LANES);
                    let kp = kt[h * hd * np + j0..].as_ptr();
                    let mut v0 = 0;
                    // SAFETY: kt holds hd rows of np >= j0 + nv * 16 floats for head h, and
                    // nv * 16 <= KEY_BLOCK.
                    unsafe {
                        while v0 + 3 <= nv {
                            qk_tile::<3>(&mut blk, kp, np, hd, v0);
                            v0 += 3;
                        }
                        while v0 < nv {
                            qk_tile::<1>(&mut blk, kp, np, hd, v0);
                            v0 += 1;
                        }
                    }
                    let tail = (valid - (nv - 1) * LANES) as u32;
                    let tail_mask = ((1u32 << tail) - 1) as u16;
                    for b in 0..QUERY_BLOCK {
                        let s = blk.s[b].as_mut_ptr();
                        // SAFETY: s holds KEY_BLOCK >= nv * 16 floats.
                        unsafe {
                            let ninf = _mm512_set1_ps(f32::NEG_INFINITY);
                            let (mut m0, mut m1) = (ninf, ninf);
                            let mut v = 0;
                            while v + 2 < nv {
                                m0 = _mm512_max_ps(m0, _mm512_loadu_ps(s.add(v * LANES)));
                                m1 = _mm512_max_ps(m1, _mm512_loadu_ps(s.add((v + 1) * LANES)));
                                v += 2;
                            }
                            while v + 1 < nv {
                                m0 = _mm512_max_ps(m0, _mm512_loadu_ps(s.add(v * LANES)));
                                v += 1;
                            }
                            let last = _mm512_mask_loadu_ps(ninf, tail_mask, s.add(v * LANES));
                            m1 = _mm512_max_ps(m1, last);
                            let bm = _mm512_reduce_max_ps(_mm512_max_ps(m0, m1));
                            let old = blk.m[b];
                            let new_m = old.max(bm);
                            let corr = if old == f32::NEG_INFINITY {
                                0.0
                            } else {
                                super::exp_nonpositive(old - new_m)
                            };
                            let nm = _mm512_set1_ps(new_m);
                            let (mut s0, mut s1) = (_mm512_setzero_ps(), _mm512_setzero_ps());
                            let mut v = 0;
                            while v + 2 < nv {
                                let e0 = exp512(_mm512_sub_ps(_mm512_loadu_ps(s.add(v * LANES)), nm));
                                let e1 = exp512(_mm512_sub_ps(_mm512_loadu_ps(s.add((v + 1) * LANES)), nm));
                                _mm512_storeu_ps(s.add(v * LANES), e0);
                                _mm512_storeu_ps(s.add((v + 1) * LANES), e1);
                                s0 = _mm512_add_ps(s0, e0);
                                s1 = _mm512_add_ps(s1, e1);
                                v += 2;
                            }
                            while v + 1 < nv {
                                let e0 = exp512(_mm512_sub_ps(_mm512_loadu_ps(s.add(v * LANES)), nm));
                                _mm512_storeu_ps(s.add(v * LANES), e0);
                                s0 = _mm512_add_ps(s0, e0);
                                v += 1;
                            }
                            // Padded keys take no weight.
                            let e = _mm512_maskz_mov_ps(
                                tail_mask,
                                exp512(_mm512_sub_ps(_mm512_loadu_ps(s.add(v * LANES)), nm)),
                            );
                            _mm512_storeu_ps(s.add(v * LANES), e);
                            s1 = _mm512_add_ps(s1, e);
                            blk.l[b] = blk.l[b] * corr + _mm512_reduce_add_ps(_mm512_add_ps(s0, s1));
                            if j0 > 0 && corr != 1.0 {
                                let cv = _mm512_set1_ps(corr);
                                let a = blk.acc[b].as_mut_ptr();
                                for c in 0..chunks {
                                    _mm512_storeu_ps(
                                        a.add(c * LANES),
                                        _mm512_mul_ps(_mm512_loadu_ps(a.add(c * LANES)), cv),
                                    );
                                }
                            }
                            blk.m[b] = new_m;
                        }
                    }
                    let vb = vp[(h * n + j0) * hp..(h * n + j0 + valid) * hp].as_ptr();
                    let mut c0 = 0;
                    // SAFETY: vb covers `valid` rows of hp = chunks * 16 floats; hp <=
                    // MAX_HEAD_DIM (checked by `check`, MAX_HEAD_DIM a multiple of 16).
                    unsafe {
                        while c0 + 3 <= chunks {
                            pv_tile::<3>(&mut blk, vb, hp, valid, c0);
                            c0 += 3;
                        }
                        match chunks - c0 {
                            2 => pv_tile::<2>(&mut blk, vb, hp, valid, c0),
                            1 => pv_tile::<1>(&mut blk, vb, hp, valid, c0),
                            _ => {}
                        }
                    }
                }
                blk.finish(out, d, hd, h, i0 - rows.start, qb);
            }
            i0 += qb;
        }
    }
    /// Vector `exp(x)` for `x <= 0` (the arguments are `s - max(s)`; the clamp at -87 only
    /// tames `-inf`): `n = round(x log2 e)` by adding `1.5 * 2^23 + 127`, whose low mantissa
    /// bits then hold `n + 127` (one shift gives `2^n`), `r = x - n ln2` with one rounded
    /// `ln2`, and the degree-5 minimax polynomial of `silu256` for `exp(r)` (about 1 ulp;
    /// 11 vector operations against 15 for the degree-6 Taylor steps of
    /// [`super::exp_nonpositive`], whose results it matches within the attention tolerance).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn exp256(x: __m256) -> __m256 {
        const C1: f32 = 0.999_999_7;
        const C2: f32 = 0.499_991_5;
        const C3: f32 = 0.166_676_52;
        const C4: f32 = 0.041_897_822;
        const C5: f32 = 0.008_289_291;
        let x = _mm256_max_ps(x, _mm256_set1_ps(-87.0));
        let magic = _mm256_set1_ps(12_583_039.0);
        let k = _mm256_fmadd_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E), magic);
        let n = _mm256_sub_ps(k, magic);
        let two_n = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_castps_si256(k), 23));
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(std::f32::consts::LN_2), x);
        let mut p = _mm256_fmadd_ps(_mm256_set1_ps(C5), r, _mm256_set1_ps(C4));
        for c in [C3, C2, C1, 1.0] {
            p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
        }
        _mm256_mul_ps(p, two_n)
    }

    /// AVX2 scores of queries `g * 4..g * 4 + 4` against keys `v0 * 8..(v0 + NV) * 8`.
    ///
    /// # Safety
    /// As [`qk_tile`] with 8-float vectors and `g < 2`; the CPU supports AVX2 and FMA.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn qk_tile8<const NV: usize>(
        blk: &mut Block,
        k: *const f32,
        np: usize,
        hd: usize,
        v0: usize,
        g: usize,
    ) {
        let mut acc = [[_mm256_setzero_ps(); NV]; 4];
        // SAFETY: reads stay within the caller's bounds (see `# Safety`).
        unsafe {
            let mut kp = k.add(v0 * 8);
            for t in 0..hd {
                let mut kv = [_mm256_setzero_ps(); NV];
                for (v, x) in kv.iter_mut().enumerate() {
                    *x = _mm256_loadu_ps(kp.add(v * 8));
                }
                for (b, row) in acc.iter_mut().enumerate() {
                    let qv = _mm256_set1_ps(*blk.q.get_unchecked(g * 4 + b).get_unchecked(t));
                    for (v, x) in row.iter_mut().enumerate() {
                        *x = _mm256_fmadd_ps(qv, kv[v], *x);
                    }
                }
                // wrapping: after the last step the pointer may pass the end (never read).
                kp = kp.wrapping_add(np);
            }
            for (b, row) in acc.iter().enumerate() {
                for (v, x) in row.iter().enumerate() {
                    _mm256_storeu_ps(blk.s[g * 4 + b].as_mut_ptr().add((v0 + v) * 8), *x);
                }
            }
        }
    }

    /// AVX2 `p v` for queries `q0..q0 + Q`, lanes `c0 * 8..(c0 + NC) * 8`.
    ///
    /// # Safety
    /// As [`pv_tile`] with 8-float vectors and `q0 + Q <= QUERY_BLOCK`; the CPU supports AVX2
    /// and FMA.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn pv_tile8<const Q: usize, const NC: usize>(
        blk: &mut Block,
        v: *const f32,
        hp: usize,
        valid: usize,
        c0: usize,
        q0: usize,
    ) {
        let g4 = q0;
        let mut acc = [[_mm256_setzero_ps(); NC]; Q];
        // SAFETY: accesses stay within the caller's bounds (see `# Safety`).
        unsafe {
            for (b, row) in acc.iter_mut().enumerate() {
                for (c, x) in row.iter_mut().enumerate() {
                    *x = _mm256_loadu_ps(blk.acc[g4 + b].as_ptr().add((c0 + c) * 8));
                }
            }
            let mut vp = v.add(c0 * 8);
            for jj in 0..valid {
                let mut vv = [_mm256_setzero_ps(); NC];
                for (c, x) in vv.iter_mut().enumerate() {
                    *x = _mm256_loadu_ps(vp.add(c * 8));
                }
                for (b, row) in acc.iter_mut().enumerate() {
                    let pv = _mm256_set1_ps(*blk.s.get_unchecked(g4 + b).get_unchecked(jj));
                    for (c, x) in row.iter_mut().enumerate() {
                        *x = _mm256_fmadd_ps(pv, vv[c], *x);
                    }
                }
                // wrapping: after the last row the pointer may pass the end (never read).
                vp = vp.wrapping_add(hp);
            }
            for (b, row) in acc.iter().enumerate() {
                for (c, x) in row.iter().enumerate() {
                    _mm256_storeu_ps(blk.acc[g4 + b].as_mut_ptr().add((c0 + c) * 8), *x);
                }
            }
        }
    }

    /// AVX2 kernel: the AVX-512 kernel's blocking with 8-lane vectors, 4 x 24 register tiles
    /// for the scores and 4 x 24 for the probabilities times v.
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA; `check` and the scratch length check of
    /// [`super::attend_isa`] must have passed.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn attend_avx2(
        n: usize,
        d: usize,
        heads: usize,
        qkv: &[f32],
        sc: &[f32],
        out: &mut [f32],
        rows: Range<usize>,
    ) {
        // Lane masks: 8 x all-ones then 8 x zero; 8 floats from offset 8 - k keep k lanes.
        const KEEP: [i32; 16] = [-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0];
        let hd = d / heads;
        let (np, hp) = (padded(n, LANES), padded(hd, LANES));
        let (kt, vp) = sc.split_at(heads * hd * np);
        let vp = &vp[..heads * n * hp];
        let scale = 1.0 / (hd as f32).sqrt();
        // Only the vectors that hold head lanes: hd = 24 (MobileViT-XS) takes three 8-lane
        // chunks, not the four of the 16-padded scratch rows (whose last is all padding).
        let chunks = hd.div_ceil(8);
        let mut blk = Block::new();
        let mut i0 = rows.start;
        while i0 < rows.end {
            let qb = QUERY_BLOCK.min(rows.end - i0);
            for h in 0..heads {
                blk.start(qkv, d, hd, hp, h, i0, qb, scale);
                for j0 in (0..n).step_by(KEY_BLOCK) {
                    let valid = KEY_BLOCK.min(n - j0);
                    let nv = valid.div_ceil(8);
                    let kp = kt[h * hd * np + j0..].as_ptr();
                    // SAFETY: kt holds hd rows of np >= j0 + nv * 8 floats for head h, and
                    // nv * 8 <= KEY_BLOCK.
                    unsafe {
                        for g in 0..QUERY_BLOCK / 4 {
                            let mut v0 = 0;
                            while v0 + 2 <= nv {
                                qk_tile8::<2>(&mut blk, kp, np, hd, v0, g);
                                v0 += 2;
                            }
                            if nv > v0 {
                                qk_tile8::<1>(&mut blk, kp, np, hd, v0, g);
                            }
                        }
                    }
                    let tail = valid - (nv - 1) * 8;
                    // SAFETY: KEEP holds 16 values, 8 - tail + 8 <= 16.
                    let keep =
                        unsafe { _mm256_castsi256_ps(_mm256_loadu_si256(KEEP[8 - tail..].as_ptr().cast())) };
                    for b in 0..QUERY_BLOCK {
                        let s = blk.s[b].as_mut_ptr();
                        // SAFETY: s holds KEY_BLOCK >= nv * 8 floats.
                        unsafe {
                            let ninf = _mm256_set1_ps(f32::NEG_INFINITY);
                            let (mut m0, mut m1) = (ninf, ninf);
                            let mut v = 0;
                            while v + 2 < nv {
                                m0 = _mm256_max_ps(m0, _mm256_loadu_ps(s.add(v * 8)));
                                m1 = _mm256_max_ps(m1, _mm256_loadu_ps(s.add((v + 1) * 8)));
                                v += 2;
                            }
                            while v + 1 < nv {
                                m0 = _mm256_max_ps(m0, _mm256_loadu_ps(s.add(v * 8)));
                                v += 1;
                            }
                            let last = _mm256_blendv_ps(ninf, _mm256_loadu_ps(s.add(v * 8)), keep);
                            m1 = _mm256_max_ps(m1, last);
                            let mut mx = [0.0f32; 8];
                            _mm256_storeu_ps(mx.as_mut_ptr(), _mm256_max_ps(m0, m1));
                            let bm = mx.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                            let old = blk.m[b];
                            let new_m = old.max(bm);
                            let corr = if old == f32::NEG_INFINITY {
                                0.0
                            } else {
                                super::exp_nonpositive(old - new_m)
                            };
                            let nm = _mm256_set1_ps(new_m);
                            let (mut s0, mut s1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
                            let mut v = 0;
                            while v + 2 < nv {
                                let e0 = exp256(_mm256_sub_ps(_mm256_loadu_ps(s.add(v * 8)), nm));
                                let e1 = exp256(_mm256_sub_ps(_mm256_loadu_ps(s.add((v + 1) * 8)), nm));
                                _mm256_storeu_ps(s.add(v * 8), e0);
                                _mm256_storeu_ps(s.add((v + 1) * 8), e1);
                                s0 = _mm256_add_ps(s0, e0);
                                s1 = _mm256_add_ps(s1, e1);
                                v += 2;
                            }
                            while v + 1 < nv {
                                let e0 = exp256(_mm256_sub_ps(_mm256_loadu_ps(s.add(v * 8)), nm));
                                _mm256_storeu_ps(s.add(v * 8), e0);
                                s0 = _mm256_add_ps(s0, e0);
                                v += 1;
                            }
                            // Padded keys take no weight.
                            let e =
                                _mm256_and_ps(keep, exp256(_mm256_sub_ps(_mm256_loadu_ps(s.add(v * 8)), nm)));
                            _mm256_storeu_ps(s.add(v * 8), e);
                            s1 = _mm256_add_ps(s1, e);
                            let mut sm = [0.0f32; 8];
                            _mm256_storeu_ps(sm.as_mut_ptr(), _mm256_add_ps(s0, s1));
                            let total =
                                ((sm[0] + sm[4]) + (sm[1] + sm[5])) + ((sm[2] + sm[6]) + (sm[3] + sm[7]));
                            blk.l[b] = blk.l[b] * corr + total;
                            if j0 > 0 && corr != 1.0 {
                                let cv = _mm256_set1_ps(corr);
                                let a = blk.acc[b].as_mut_ptr();
                                for c in 0..chunks {
                                    _mm256_storeu_ps(
                                        a.add(c * 8),
                                        _mm256_mul_ps(_mm256_loadu_ps(a.add(c * 8)), cv),
                                    );
                                }
                            }
                            blk.m[b] = new_m;
                        }
                    }
                    let vb = vp[(h * n + j0) * hp..(h * n + j0 + valid) * hp].as_ptr();
                    // SAFETY: vb covers `valid` rows of hp = chunks * 8 floats; hp <=
                    // MAX_HEAD_DIM (checked by `check`, MAX_HEAD_DIM a multiple of 16).
                    unsafe {
                        for g in 0..QUERY_BLOCK / 4 {
                            let mut c0 = 0;
                            while c0 + 2 <= chunks {
                                pv_tile8::<4, 2>(&mut blk, vb, hp, valid, c0, g * 4);
                                c0 += 2;
                            }
                        }
                        // An odd last chunk for all 8 queries at once: 8 FMA chains (4 would
                        // leave the FMA pipes waiting on their latency).
                        if chunks % 2 == 1 {
                            pv_tile8::<8, 1>(&mut blk, vb, hp, valid, chunks - 1, 0);
                        }
                    }
                }
                blk.finish(out, d, hd, h, i0 - rows.start, qb);
            }
            i0 += qb;
        }
    }
}
/// Output rows `rows` of one sequence with the variant for `isa` (capped at what the CPU
/// supports). `scratch` must hold [`prepare`]'s result for this sequence (the scalar
/// reference ignores it). Fast variants use the polynomial `exp` and, on AVX2/AVX-512, FMA.
///
/// # Panics
/// As [`attend_reference`], or if `scratch` is shorter than [`scratch_len`].
#[allow(clippy::too_many_arguments)]
pub fn attend_isa(
    isa: Isa,
    n: usize,
    d: usize,
    heads: usize,
    qkv: &[f32],
    scratch: &[f32],
    out: &mut [f32],
    rows: Range<usize>,
) {
    check(n, d, heads, qkv, out, &rows);
    let isa = isa.intersect(Isa::detect());
    if isa > Isa::Scalar {
        assert!(scratch.len() >= scratch_len(n, d, heads), "attention: scratch too short");
    }
    match isa.level() {
        Level::Scalar => attend_reference(n, d, heads, qkv, out, rows),
        Level::Wide => attend_blocked::<Unfused>(n, d, heads, qkv, scratch, out, rows),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Isa::detect() reported AVX2 and FMA (the capped level is at least Avx2).
        Level::Avx2 => unsafe { x86::attend_avx2(n, d, heads, qkv, scratch, out, rows) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Isa::detect() reported AVX-512 F with FMA (the capped level is Avx512).
        Level::Avx512 => unsafe { x86::attend_avx512(n, d, heads, qkv, scratch, out, rows) },
        #[cfg(not(target_arch = "x86_64"))]
        _ => attend_blocked::<Unfused>(n, d, heads, qkv, scratch, out, rows),
    }
}

/// Naive reference with the full score matrix and [`super::softmax::softmax_inplace`], for
/// tests.
pub fn attention_naive(n: usize, d: usize, heads: usize, qkv: &[f32]) -> Vec<f32> {
    let hd = d / heads;
    let scale = 1.0 / (hd as f32).sqrt();
    let mut out = vec![0.0f32; n * d];
    for h in 0..heads {
        for i in 0..n {
            let mut scores: Vec<f32> = (0..n)
                .map(|j| {
                    (0..hd)
                        .map(|t| qkv[i * 3 * d + h * hd + t] * scale * qkv[j * 3 * d + d + h * hd + t])
                        .sum()
                })
                .collect();
            super::softmax::softmax_inplace(&mut scores);
            for t in 0..hd {
                out[i * d + h * hd + t] =
                    (0..n).map(|j| scores[j] * qkv[j * 3 * d + 2 * d + h * hd + t]).sum();
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (s >> 8) as f32 / (1u32 << 24) as f32 * 4.0 - 2.0
            })
            .collect()
    }

    fn run(isa: Isa, n: usize, d: usize, heads: usize, qkv: &[f32], rows: Range<usize>) -> Vec<f32> {
        let mut sc = vec![f32::NAN; scratch_len(n, d, heads)];
        prepare(n, d, heads, qkv, &mut sc);
        let mut out = vec![f32::NAN; rows.len() * d];
        attend_isa(isa, n, d, heads, qkv, &sc, &mut out, rows);
        out
    }

    #[test]
    fn every_supported_variant_matches_the_naive_reference() {
        let mut ran = Vec::new();
        for isa in [Isa::Scalar, Isa::Wide, Isa::Avx2, Isa::Avx512] {
            if !isa.is_supported() {
                continue;
            }
            ran.push(VARIANT_NAMES[isa.level() as usize]);
            for &(n, d, heads) in &[
                (1, 8, 2),
                (3, 12, 1),
                (7, 16, 4),
                (64, 64, 4),
                (65, 80, 4),
                (257, 96, 4),
                (16, 240, 4),
                (5, 1024, 4),
                (600, 24, 2),
                (1030, 8, 1),
            ] {
                let qkv = values(n * 3 * d, (n * 7 + d) as u32);
                let out = run(isa, n, d, heads, &qkv, 0..n);
                let r = attention_naive(n, d, heads, &qkv);
                let max_diff = out.iter().zip(&r).fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
                assert!(max_diff < 2e-5, "{isa:?} n {n} d {d}: {max_diff}");
                for split in [1, 2, 5] {
                    let split = split.min(n);
                    let mut a = run(isa, n, d, heads, &qkv, 0..split);
                    a.extend(run(isa, n, d, heads, &qkv, split..n));
                    assert!(
                        a.iter().zip(&out).all(|(x, y)| x.to_bits() == y.to_bits()),
                        "{isa:?} split {split}"
                    );
                }
            }
        }
        assert!(
            ran.contains(&VARIANT_NAMES[Isa::detect().level() as usize]),
            "the detected ISA's variant must run"
        );
        println!("attention variants exercised: {ran:?}");
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]
        /// Every supported fast variant against the scalar reference on random shapes (up to
        /// two softmax blocks, odd head widths) and row ranges, and bit-identical whatever the
        /// split of the rows. Tolerance: 3e-6 x max|v| (FMA, lane-parallel sums and the
        /// polynomial `exp` change the rounding, never the maths).
        #[test]
        fn fast_variants_match_the_reference(
            n in 1usize..700,
            hd in 1usize..70,
            heads in 1usize..5,
            seed in 0u32..1000,
            a in 0usize..700,
            b in 0usize..700,
            split in 0usize..700,
        ) {
            let d = hd * heads;
            let qkv = values(n * 3 * d, seed);
            let (lo, hi) = (a.min(b) % n, a.max(b) % n + 1);
            let (lo, hi) = (lo.min(hi - 1), hi);
            let mid = lo + split % (hi - lo + 1);
            let r = run(Isa::Scalar, n, d, heads, &qkv, lo..hi);
            for isa in [Isa::Wide, Isa::Avx2, Isa::Avx512] {
                if !isa.is_supported() {
                    continue;
                }
                let out = run(isa, n, d, heads, &qkv, lo..hi);
                let max_diff = out.iter().zip(&r).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
                proptest::prop_assert!(max_diff <= 3e-6 * 2.0, "{:?} n {} d {} h {}: {}", isa, n, d, heads, max_diff);
                let mut parts = run(isa, n, d, heads, &qkv, lo..mid);
                parts.extend(run(isa, n, d, heads, &qkv, mid..hi));
                proptest::prop_assert!(
                    parts.iter().zip(&out).all(|(x, y)| x.to_bits() == y.to_bits()),
                    "{:?} split at {}", isa, mid
                );
            }
        }
    }

    #[test]
    fn huge_scores_do_not_overflow() {
        let (n, d) = (3, 4);
        let mut qkv = vec![0.0; n * 3 * d];
        for j in 0..n {
            for c in 0..d {
                qkv[j * 3 * d + c] = 1e3;
                qkv[j * 3 * d + d + c] = if j == 1 { 1e3 } else { -1e3 };
                qkv[j * 3 * d + 2 * d + c] = j as f32;
            }
        }
        for isa in [Isa::Scalar, Isa::detect()] {
            let out = run(isa, n, d, 1, &qkv, 0..n);
            assert!(out.iter().all(|&v| v == 1.0), "{isa:?}: {out:?}");
        }
    }

    #[test]
    fn polynomial_exp_is_within_three_ulp_of_libm() {
        let mut x = -87.0f32;
        while x <= 0.0 {
            let (a, b) = (exp_nonpositive(x), x.exp());
            assert!((a - b).abs() <= 3.0 * f32::EPSILON * b, "x {x}: {a} vs {b}");
            x += 0.0137;
        }
        assert_eq!(exp_nonpositive(0.0), 1.0);
    }
}
