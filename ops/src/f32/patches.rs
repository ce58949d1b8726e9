//! MobileViT 2x2 patch unfolding and folding between NHWC maps and token sequences.
//!
//! For an NHWC map `[b, h, w, c]` with even `h` and `w` (`nh = h / 2`, `nw = w / 2`), the
//! tokens are `[b * 4, nh * nw, c]`: sequence `b * 4 + (i * 2 + j)` holds, at token
//! `a * nw + q`, the pixel `(2a + i, 2q + j)` (timm `MobileVitBlock`).

/// NHWC map to tokens.
///
/// # Panics
/// If `h` or `w` is odd or a slice is too short (planner bugs).
pub fn unfold_2x2(n: usize, h: usize, w: usize, c: usize, x: &[f32], tokens: &mut [f32]) {
    assert!(h.is_multiple_of(2) && w.is_multiple_of(2), "unfold_2x2: odd map");
    assert!(x.len() >= n * h * w * c && tokens.len() >= n * h * w * c, "unfold_2x2: slice too short");
    let (nh, nw) = (h / 2, w / 2);
    for b in 0..n {
        for y in 0..h {
            for xx in 0..w {
                let seq = b * 4 + (y % 2) * 2 + xx % 2;
                let tok = (y / 2) * nw + xx / 2;
                let src = ((b * h + y) * w + xx) * c;
                let dst = (seq * nh * nw + tok) * c;
                tokens[dst..dst + c].copy_from_slice(&x[src..src + c]);
            }
        }
    }
}

/// Tokens back to an NHWC map: the exact inverse of [`unfold_2x2`].
///
/// # Panics
/// As [`unfold_2x2`].
pub fn fold_2x2(n: usize, h: usize, w: usize, c: usize, tokens: &[f32], x: &mut [f32]) {
    assert!(h.is_multiple_of(2) && w.is_multiple_of(2), "fold_2x2: odd map");
    assert!(x.len() >= n * h * w * c && tokens.len() >= n * h * w * c, "fold_2x2: slice too short");
    let (nh, nw) = (h / 2, w / 2);
    for b in 0..n {
        for y in 0..h {
            for xx in 0..w {
                let seq = b * 4 + (y % 2) * 2 + xx % 2;
                let tok = (y / 2) * nw + xx / 2;
                let dst = ((b * h + y) * w + xx) * c;
                let src = (seq * nh * nw + tok) * c;
                x[dst..dst + c].copy_from_slice(&tokens[src..src + c]);
            }
        }
    }
}

/// Concatenates channels of two NHWC tensors with the same pixels: `out = [a | b]` per pixel.
///
/// # Panics
/// If a slice is too short (planner bugs).
pub fn concat_channels(pixels: usize, a: &[f32], ca: usize, b: &[f32], cb: usize, out: &mut [f32]) {
    assert!(a.len() >= pixels * ca && b.len() >= pixels * cb, "concat_channels: input too short");
    assert!(out.len() >= pixels * (ca + cb), "concat_channels: output too short");
    for p in 0..pixels {
        let o = &mut out[p * (ca + cb)..(p + 1) * (ca + cb)];
        o[..ca].copy_from_slice(&a[p * ca..(p + 1) * ca]);
        o[ca..].copy_from_slice(&b[p * cb..(p + 1) * cb]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unfold_matches_the_timm_index_rule_and_fold_inverts_it() {
        let (n, h, w, c) = (2, 4, 6, 3);
        let x: Vec<f32> = (0..n * h * w * c).map(|v| v as f32).collect();
        let mut t = vec![0.0; x.len()];
        unfold_2x2(n, h, w, c, &x, &mut t);
        let (nh, nw) = (h / 2, w / 2);
        // token (b=1, p = i*2+j with i=1, j=0, n = a*nw + q with a=1, q=2) = x[1, 3, 4, ch]
        let (b, i, j, a, q) = (1, 1, 0, 1, 2);
        for ch in 0..c {
            let tok = ((b * 4 + i * 2 + j) * nh * nw + a * nw + q) * c + ch;
            let pix = ((b * h + 2 * a + i) * w + 2 * q + j) * c + ch;
            assert_eq!(t[tok], x[pix]);
        }
        let mut back = vec![0.0; x.len()];
        fold_2x2(n, h, w, c, &t, &mut back);
        assert_eq!(back, x);
    }

    #[test]
    fn concat_puts_a_first() {
        let mut out = [0.0; 6];
        concat_channels(2, &[1.0, 2.0], 1, &[3.0, 4.0, 5.0, 6.0], 2, &mut out);
        assert_eq!(out, [1.0, 3.0, 4.0, 2.0, 5.0, 6.0]);
    }
}
