//! Multi-head self-attention over one token sequence, with a fused `qkv` input as timm's
//! `Attention` produces it.
//!
//! `qkv` is row-major `[n, 3d]`: columns `[0, d)` are q, `[d, 2d)` k, `[2d, 3d)` v; head `h`
//! owns columns `[h * hd, (h + 1) * hd)` of each, `hd = d / heads`. Output row `i` is
//! `concat_h softmax(q_i k^T * hd^-0.5) v` (`[n, d]`).
//!
//! Every variant computes the softmax online over blocks of 64 keys (running maximum and
//! sum), so no `n x n` matrix is stored and `exp` only ever sees non-positive arguments:
//! nothing can overflow. The fast variants first copy k (transposed) and v of each head into
//! zero-padded scratch ([`prepare`]) so that their inner loops run over fixed 16-lane chunks.

use crate::Isa;
use std::ops::Range;

/// Keys per block of the online softmax.
pub const KEY_BLOCK: usize = 64;
/// Largest head width supported.
pub const MAX_HEAD_DIM: usize = 256;
/// Queries per block of the fast kernel (each loaded key row serves this many queries).
const QUERY_BLOCK: usize = 4;
/// Lanes of the fixed-size inner loops.
const LANES: usize = 16;

/// Kernel names, indexed like [`Isa`] (`Scalar`, `Wide`, `Avx2`, `Avx512`).
pub const VARIANT_NAMES: [&str; 4] = [
    "f32_attention_q1k64_scalar",
    "f32_attention_q4k64_wide",
    "f32_attention_q4k64_avx2",
    "f32_attention_q4k64_avx512",
];

fn padded(n: usize, to: usize) -> usize {
    n.div_ceil(to) * to
}

/// Scratch floats [`prepare`] needs for one sequence.
pub fn scratch_len(n: usize, d: usize, heads: usize) -> usize {
    let hd = d / heads.max(1);
    heads * (hd * padded(n, KEY_BLOCK) + n * padded(hd, LANES))
}

/// Copies, for each head, k transposed (`[hd][n padded to 64]`) and v (`[n][hd padded to
/// 16]`) into `scratch`, zero-padded.
///
/// # Panics
/// If `heads` does not divide `d` or a slice is too short (planner bugs).
pub fn prepare(n: usize, d: usize, heads: usize, qkv: &[f32], scratch: &mut [f32]) {
    assert!(heads > 0 && d.is_multiple_of(heads), "attention: d not a multiple of heads");
    assert!(qkv.len() >= n * 3 * d && scratch.len() >= scratch_len(n, d, heads), "prepare: slice too short");
    let hd = d / heads;
    let (np, hp) = (padded(n, KEY_BLOCK), padded(hd, LANES));
    let (kt, vp) = scratch.split_at_mut(heads * hd * np);
    kt.fill(0.0);
    vp[..heads * n * hp].fill(0.0);
    for j in 0..n {
        let row = &qkv[j * 3 * d..(j + 1) * 3 * d];
        for h in 0..heads {
            for t in 0..hd {
                kt[(h * hd + t) * np + j] = row[d + h * hd + t];
            }
            vp[(h * n + j) * hp..][..hd].copy_from_slice(&row[2 * d + h * hd..2 * d + (h + 1) * hd]);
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

/// Multiply-add as the variant compiles it: fused where the ISA has FMA.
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

#[cfg(target_arch = "x86_64")]
struct Fused;
#[cfg(target_arch = "x86_64")]
impl Madd for Fused {
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

/// The fast kernel body. Each query's arithmetic is independent of the other queries of its
/// block, so any split of `rows` gives bit-identical results.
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
    let hd = d / heads;
    let (np, hp) = (padded(n, KEY_BLOCK), padded(hd, LANES));
    let (kt, vp) = scratch.split_at(heads * hd * np);
    let scale = 1.0 / (hd as f32).sqrt();
    let mut q = [[0.0f32; MAX_HEAD_DIM]; QUERY_BLOCK];
    let mut acc = [[0.0f32; MAX_HEAD_DIM]; QUERY_BLOCK];
    let mut s;
    let mut m = [0.0f32; QUERY_BLOCK];
    let mut l = [0.0f32; QUERY_BLOCK];
    let mut i0 = rows.start;
    while i0 < rows.end {
        let qb = QUERY_BLOCK.min(rows.end - i0);
        for h in 0..heads {
            for b in 0..QUERY_BLOCK {
                // Rows past the end of the block repeat the last query; never written out.
                let src = &qkv[(i0 + b.min(qb - 1)) * 3 * d + h * hd..][..hd];
                for t in 0..hd {
                    q[b][t] = src[t] * scale;
                }
                acc[b] = [0.0; MAX_HEAD_DIM];
                m[b] = f32::NEG_INFINITY;
                l[b] = 0.0;
            }
            for j0 in (0..n).step_by(KEY_BLOCK) {
                let valid = KEY_BLOCK.min(n - j0);
                s = [[0.0; KEY_BLOCK]; QUERY_BLOCK];
                for t in 0..hd {
                    let krow: &[f32; KEY_BLOCK] = match kt[(h * hd + t) * np + j0..][..KEY_BLOCK].try_into() {
                        Ok(r) => r,
                        Err(_) => return,
                    };
                    for b in 0..QUERY_BLOCK {
                        let qt = q[b][t];
                        for jj in 0..KEY_BLOCK {
                            s[b][jj] = M::madd(qt, krow[jj], s[b][jj]);
                        }
                    }
                }
                for b in 0..QUERY_BLOCK {
                    // Padded keys take no weight.
                    for sv in s[b][valid..].iter_mut() {
                        *sv = f32::NEG_INFINITY;
                    }
                    let mut bm = f32::NEG_INFINITY;
                    for jj in 0..KEY_BLOCK {
                        bm = bm.max(s[b][jj]);
                    }
                    let new_m = m[b].max(bm);
                    let corr = if m[b] == f32::NEG_INFINITY { 0.0 } else { exp_nonpositive(m[b] - new_m) };
                    let mut sum = 0.0f32;
                    for jj in 0..KEY_BLOCK {
                        let p = if jj < valid { exp_nonpositive(s[b][jj] - new_m) } else { 0.0 };
                        s[b][jj] = p;
                        sum += p;
                    }
                    l[b] = l[b] * corr + sum;
                    for a in acc[b][..hp].iter_mut() {
                        *a *= corr;
                    }
                    m[b] = new_m;
                }
                for jj in 0..valid {
                    let v = &vp[(h * n + j0 + jj) * hp..][..hp];
                    for b in 0..QUERY_BLOCK {
                        let p = s[b][jj];
                        for (ac, vc) in acc[b][..hp].chunks_exact_mut(LANES).zip(v.chunks_exact(LANES)) {
                            for c in 0..LANES {
                                ac[c] = M::madd(p, vc[c], ac[c]);
                            }
                        }
                    }
                }
            }
            for b in 0..qb {
                let inv = 1.0 / l[b];
                let o = &mut out[(i0 - rows.start + b) * d + h * hd..][..hd];
                for t in 0..hd {
                    o[t] = acc[b][t] * inv;
                }
            }
        }
        i0 += qb;
    }
}

/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn attend_avx2(
    n: usize,
    d: usize,
    heads: usize,
    qkv: &[f32],
    sc: &[f32],
    out: &mut [f32],
    rows: Range<usize>,
) {
    attend_blocked::<Fused>(n, d, heads, qkv, sc, out, rows)
}

/// AVX-512 kernel: 4 queries x 64 keys of scores in 16 registers, vector polynomial `exp`,
/// v rows broadcast-multiplied into the 4 accumulators.
///
/// # Safety
/// The CPU must support AVX-512 F; `check` and the scratch length check of [`attend_isa`]
/// must have passed.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
unsafe fn attend_avx512(
    n: usize,
    d: usize,
    heads: usize,
    qkv: &[f32],
    sc: &[f32],
    out: &mut [f32],
    rows: Range<usize>,
) {
    use std::arch::x86_64::*;
    let hd = d / heads;
    let (np, hp) = (padded(n, KEY_BLOCK), padded(hd, LANES));
    let (kt, vp) = sc.split_at(heads * hd * np);
    let scale = 1.0 / (hd as f32).sqrt();
    let chunks = hp / LANES;
    let mut q = [[0.0f32; MAX_HEAD_DIM]; QUERY_BLOCK];
    let mut acc = [[_mm512_setzero_ps(); MAX_HEAD_DIM / LANES]; QUERY_BLOCK];
    let mut p = [[0.0f32; KEY_BLOCK]; QUERY_BLOCK];
    let mut m = [0.0f32; QUERY_BLOCK];
    let mut l = [0.0f32; QUERY_BLOCK];
    let exp = |x: __m512| -> __m512 {
        let x = _mm512_min_ps(_mm512_max_ps(x, _mm512_set1_ps(-87.0)), _mm512_setzero_ps());
        let magic = _mm512_set1_ps(12_582_912.0);
        let t = _mm512_fmadd_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E), magic);
        let nf = _mm512_sub_ps(t, magic);
        let ni = _mm512_sub_epi32(_mm512_castps_si512(t), _mm512_castps_si512(magic));
        let r = _mm512_fnmadd_ps(nf, _mm512_set1_ps(0.693_145_75), x);
        let r = _mm512_fnmadd_ps(nf, _mm512_set1_ps(1.428_606_8e-6), r);
        let mut y = _mm512_set1_ps(1.0 / 720.0);
        for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
            y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(c));
        }
        let two_n = _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_add_epi32(ni, _mm512_set1_epi32(127)), 23));
        _mm512_mul_ps(y, two_n)
    };
    let mut i0 = rows.start;
    while i0 < rows.end {
        let qb = QUERY_BLOCK.min(rows.end - i0);
        for h in 0..heads {
            for b in 0..QUERY_BLOCK {
                let src = &qkv[(i0 + b.min(qb - 1)) * 3 * d + h * hd..][..hd];
                for t in 0..hd {
                    q[b][t] = src[t] * scale;
                }
                acc[b] = [_mm512_setzero_ps(); MAX_HEAD_DIM / LANES];
                m[b] = f32::NEG_INFINITY;
                l[b] = 0.0;
            }
            for j0 in (0..n).step_by(KEY_BLOCK) {
                let valid = KEY_BLOCK.min(n - j0);
                let mut s = [[_mm512_setzero_ps(); 4]; QUERY_BLOCK];
                for t in 0..hd {
                    let krow = &kt[(h * hd + t) * np + j0..][..KEY_BLOCK];
                    // SAFETY: krow holds 64 floats (bounds-checked slice above).
                    let k = [0, 1, 2, 3].map(|c| _mm512_loadu_ps(krow.as_ptr().add(c * LANES)));
                    for b in 0..QUERY_BLOCK {
                        let qt = _mm512_set1_ps(q[b][t]);
                        for c in 0..4 {
                            s[b][c] = _mm512_fmadd_ps(qt, k[c], s[b][c]);
                        }
                    }
                }
                for b in 0..QUERY_BLOCK {
                    // Padded keys take no weight.
                    for c in 0..4 {
                        let first = c * LANES;
                        if first + LANES > valid {
                            let keep = if valid > first { (1u32 << (valid - first)) - 1 } else { 0 } as u16;
                            s[b][c] = _mm512_mask_mov_ps(_mm512_set1_ps(f32::NEG_INFINITY), keep, s[b][c]);
                        }
                    }
                    let bm = _mm512_reduce_max_ps(_mm512_max_ps(
                        _mm512_max_ps(s[b][0], s[b][1]),
                        _mm512_max_ps(s[b][2], s[b][3]),
                    ));
                    let new_m = m[b].max(bm);
                    let corr = if m[b] == f32::NEG_INFINITY { 0.0 } else { exp_nonpositive(m[b] - new_m) };
                    let nm = _mm512_set1_ps(new_m);
                    let mut sum = _mm512_setzero_ps();
                    for c in 0..4 {
                        let e = exp(_mm512_sub_ps(s[b][c], nm));
                        // exp(-inf - m) clamps to exp(-87); padded keys must be exactly 0.
                        let first = c * LANES;
                        let e = if first + LANES > valid {
                            let keep = if valid > first { (1u32 << (valid - first)) - 1 } else { 0 } as u16;
                            _mm512_maskz_mov_ps(keep, e)
                        } else {
                            e
                        };
                        sum = _mm512_add_ps(sum, e);
                        // SAFETY: p[b] holds 64 floats.
                        _mm512_storeu_ps(p[b].as_mut_ptr().add(first), e);
                    }
                    l[b] = l[b] * corr + _mm512_reduce_add_ps(sum);
                    let cv = _mm512_set1_ps(corr);
                    for c in 0..chunks {
                        acc[b][c] = _mm512_mul_ps(acc[b][c], cv);
                    }
                    m[b] = new_m;
                }
                // Lane chunk outer, keys inner: the 4 accumulators stay in registers.
                let vblock = &vp[(h * n + j0) * hp..(h * n + j0 + valid) * hp];
                for c in 0..chunks {
                    let (mut a0, mut a1, mut a2, mut a3) = (acc[0][c], acc[1][c], acc[2][c], acc[3][c]);
                    for jj in 0..valid {
                        // SAFETY: vblock holds `valid` rows of hp = chunks * 16 floats.
                        let vc = _mm512_loadu_ps(vblock.as_ptr().add(jj * hp + c * LANES));
                        a0 = _mm512_fmadd_ps(_mm512_set1_ps(p[0][jj]), vc, a0);
                        a1 = _mm512_fmadd_ps(_mm512_set1_ps(p[1][jj]), vc, a1);
                        a2 = _mm512_fmadd_ps(_mm512_set1_ps(p[2][jj]), vc, a2);
                        a3 = _mm512_fmadd_ps(_mm512_set1_ps(p[3][jj]), vc, a3);
                    }
                    (acc[0][c], acc[1][c], acc[2][c], acc[3][c]) = (a0, a1, a2, a3);
                }
            }
            for b in 0..qb {
                let mut row = [0.0f32; MAX_HEAD_DIM];
                for c in 0..chunks {
                    // SAFETY: row holds MAX_HEAD_DIM >= hp floats.
                    _mm512_storeu_ps(row.as_mut_ptr().add(c * LANES), acc[b][c]);
                }
                let inv = 1.0 / l[b];
                let o = &mut out[(i0 - rows.start + b) * d + h * hd..][..hd];
                for t in 0..hd {
                    o[t] = row[t] * inv;
                }
            }
        }
        i0 += qb;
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
    let isa = isa.min(Isa::detect());
    if isa > Isa::Scalar {
        assert!(scratch.len() >= scratch_len(n, d, heads), "attention: scratch too short");
    }
    match isa {
        Isa::Scalar => attend_reference(n, d, heads, qkv, out, rows),
        Isa::Wide => attend_blocked::<Unfused>(n, d, heads, qkv, scratch, out, rows),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Isa::detect() reported AVX2 and FMA (the capped level is at least Avx2).
        Isa::Avx2 => unsafe { attend_avx2(n, d, heads, qkv, scratch, out, rows) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Isa::detect() reported AVX-512 F with FMA (the capped level is Avx512).
        Isa::Avx512 => unsafe { attend_avx512(n, d, heads, qkv, scratch, out, rows) },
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
            ran.push(VARIANT_NAMES[isa as usize]);
            for &(n, d, heads) in &[
                (1, 8, 2),
                (3, 12, 1),
                (7, 16, 4),
                (64, 64, 4),
                (65, 80, 4),
                (257, 96, 4),
                (16, 240, 4),
                (5, 1024, 4),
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
        assert!(ran.contains(&VARIANT_NAMES[Isa::detect() as usize]), "the detected ISA's variant must run");
        println!("attention variants exercised: {ran:?}");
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
