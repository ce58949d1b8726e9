//! Multi-head self-attention over one token sequence, with a fused `qkv` input as timm's
//! `Attention` produces it.
//!
//! `qkv` is row-major `[n, 3d]`: columns `[0, d)` are q, `[d, 2d)` k, `[2d, 3d)` v; head `h`
//! owns columns `[h * hd, (h + 1) * hd)` of each, `hd = d / heads`. The output row `i` is
//! `concat_h softmax(q_i k^T * hd^-0.5) v` (`[n, d]`).
//!
//! The softmax is computed online over blocks of keys (running maximum and sum), so no
//! `n x n` score matrix is stored and nothing can overflow: scores are shifted by their
//! running maximum before `exp`.

use std::ops::Range;

/// Keys per block of the online softmax (stack buffer size).
const KEY_BLOCK: usize = 64;
/// Largest head width supported by the stack accumulator.
pub const MAX_HEAD_DIM: usize = 256;

/// Writes `kt[c * n + j] = k[j, c]` (k transposed, all heads) for one sequence.
///
/// # Panics
/// If a slice is too short (planner bugs).
pub fn transpose_k(n: usize, d: usize, qkv: &[f32], kt: &mut [f32]) {
    assert!(qkv.len() >= n * 3 * d && kt.len() >= d * n, "transpose_k: slice too short");
    for j in 0..n {
        let k = &qkv[j * 3 * d + d..j * 3 * d + 2 * d];
        for (c, &v) in k.iter().enumerate() {
            kt[c * n + j] = v;
        }
    }
}

/// Computes output rows `rows` (into `out`, which holds exactly those rows, `d` values each)
/// of one sequence, reading k through `kt` from [`transpose_k`].
///
/// # Panics
/// If `d` is not a multiple of `heads`, the head width exceeds [`MAX_HEAD_DIM`], or a slice
/// is too short (planner bugs).
pub fn attend(n: usize, d: usize, heads: usize, qkv: &[f32], kt: &[f32], out: &mut [f32], rows: Range<usize>) {
    assert!(heads > 0 && d % heads == 0, "attend: d not a multiple of heads");
    let hd = d / heads;
    assert!(hd <= MAX_HEAD_DIM, "attend: head too wide");
    assert!(qkv.len() >= n * 3 * d && kt.len() >= d * n, "attend: input too short");
    assert!(rows.end <= n && out.len() >= rows.len() * d, "attend: out too short");
    let scale = 1.0 / (hd as f32).sqrt();
    let mut q = [0.0f32; MAX_HEAD_DIM];
    let mut acc = [0.0f32; MAX_HEAD_DIM];
    let mut s = [0.0f32; KEY_BLOCK];
    for (ri, i) in rows.enumerate() {
        for h in 0..heads {
            let q = &mut q[..hd];
            for (t, qv) in q.iter_mut().enumerate() {
                *qv = qkv[i * 3 * d + h * hd + t] * scale;
            }
            let acc = &mut acc[..hd];
            acc.fill(0.0);
            let mut m = f32::NEG_INFINITY;
            let mut l = 0.0f32;
            let mut j0 = 0;
            while j0 < n {
                let nb = KEY_BLOCK.min(n - j0);
                let s = &mut s[..nb];
                s.fill(0.0);
                for (t, &qt) in q.iter().enumerate() {
                    let krow = &kt[(h * hd + t) * n + j0..][..nb];
                    for (sv, &kv) in s.iter_mut().zip(krow) {
                        *sv += qt * kv;
                    }
                }
                let bm = s.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let new_m = m.max(bm);
                // Rescale what was accumulated under the old maximum.
                let corr = if m == f32::NEG_INFINITY { 0.0 } else { (m - new_m).exp() };
                l *= corr;
                for a in acc.iter_mut() {
                    *a *= corr;
                }
                for (jj, sv) in s.iter().enumerate() {
                    let p = (sv - new_m).exp();
                    l += p;
                    let v = &qkv[(j0 + jj) * 3 * d + 2 * d + h * hd..][..hd];
                    for (a, &vv) in acc.iter_mut().zip(v) {
                        *a += p * vv;
                    }
                }
                m = new_m;
                j0 += nb;
            }
            let inv = 1.0 / l;
            let o = &mut out[ri * d + h * hd..ri * d + (h + 1) * hd];
            for (ov, a) in o.iter_mut().zip(acc.iter()) {
                *ov = a * inv;
            }
        }
    }
}

/// Plain reference: scores, softmax and weighted sum written out, one query at a time.
pub fn attention_reference(n: usize, d: usize, heads: usize, qkv: &[f32]) -> Vec<f32> {
    let hd = d / heads;
    let scale = 1.0 / (hd as f32).sqrt();
    let mut out = vec![0.0f32; n * d];
    for h in 0..heads {
        for i in 0..n {
            let mut scores: Vec<f32> = (0..n)
                .map(|j| {
                    (0..hd).map(|t| qkv[i * 3 * d + h * hd + t] * scale * qkv[j * 3 * d + d + h * hd + t]).sum()
                })
                .collect();
            super::softmax::softmax_inplace(&mut scores);
            for t in 0..hd {
                out[i * d + h * hd + t] = (0..n).map(|j| scores[j] * qkv[j * 3 * d + 2 * d + h * hd + t]).sum();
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

    #[test]
    fn online_softmax_matches_the_reference() {
        for &(n, d, heads) in &[(1, 8, 2), (5, 16, 4), (64, 64, 4), (65, 80, 4), (200, 96, 4), (130, 24, 1)] {
            let qkv = values(n * 3 * d, (n * d) as u32);
            let mut kt = vec![0.0; d * n];
            transpose_k(n, d, &qkv, &mut kt);
            let mut out = vec![f32::NAN; n * d];
            attend(n, d, heads, &qkv, &kt, &mut out, 0..n);
            let r = attention_reference(n, d, heads, &qkv);
            let max_diff = out.iter().zip(&r).fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(max_diff < 1e-5, "n {n} d {d}: {max_diff}");
            // A row range computes the same rows.
            let mut part = vec![f32::NAN; 3 * d];
            attend(n, d, heads, &qkv, &kt, &mut part, n / 3..n / 3 + 3.min(n - n / 3));
            let len = 3.min(n - n / 3) * d;
            assert_eq!(&part[..len], &out[n / 3 * d..n / 3 * d + len]);
        }
    }

    #[test]
    fn huge_scores_do_not_overflow() {
        let (n, d) = (3, 4);
        let mut qkv = vec![0.0; n * 3 * d];
        for j in 0..n {
            for c in 0..d {
                qkv[j * 3 * d + c] = 1e3; // q
                qkv[j * 3 * d + d + c] = if j == 1 { 1e3 } else { -1e3 }; // k
                qkv[j * 3 * d + 2 * d + c] = j as f32; // v
            }
        }
        let mut kt = vec![0.0; d * n];
        transpose_k(n, d, &qkv, &mut kt);
        let mut out = vec![0.0; n * d];
        attend(n, d, 1, &qkv, &kt, &mut out, 0..n);
        assert!(out.iter().all(|&v| v == 1.0), "{out:?}");
    }
}
