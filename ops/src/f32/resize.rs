//! Bilinear resizing of NHWC maps, PyTorch `interpolate(mode="bilinear", align_corners=False,
//! antialias=False)` semantics (half-pixel centres, source index clamped at 0).

/// Source taps of one output coordinate: `(i0, i1, w0, w1)`.
fn taps(dst: usize, n_in: usize, n_out: usize) -> (usize, usize, f32, f32) {
    let scale = n_in as f32 / n_out as f32;
    let src = ((dst as f32 + 0.5) * scale - 0.5).max(0.0);
    let i0 = (src as usize).min(n_in - 1);
    let i1 = (i0 + 1).min(n_in - 1);
    let l1 = src - i0 as f32;
    (i0, i1, 1.0 - l1, l1)
}

/// Resizes `n` NHWC images `h x w x c` in `x` to `oh x ow` into `out` (a copy at the same size).
///
/// # Panics
/// If a dimension is 0 or a slice is too short (planner bugs).
#[allow(clippy::too_many_arguments)]
pub fn resize_bilinear(
    n: usize,
    h: usize,
    w: usize,
    c: usize,
    x: &[f32],
    oh: usize,
    ow: usize,
    out: &mut [f32],
) {
    assert!(h > 0 && w > 0 && oh > 0 && ow > 0, "resize_bilinear: empty map");
    assert!(x.len() >= n * h * w * c && out.len() >= n * oh * ow * c, "resize_bilinear: slice too short");
    if (oh, ow) == (h, w) {
        // Every output takes its own pixel with weight 1 (PyTorch copies too): MobileViT's
        // `resize_even` / `resize_back` on maps that are already even.
        out[..n * h * w * c].copy_from_slice(&x[..n * h * w * c]);
        return;
    }
    for b in 0..n {
        let img = &x[b * h * w * c..(b + 1) * h * w * c];
        let o = &mut out[b * oh * ow * c..(b + 1) * oh * ow * c];
        for oy in 0..oh {
            let (y0, y1, wy0, wy1) = taps(oy, h, oh);
            for ox in 0..ow {
                let (x0, x1, wx0, wx1) = taps(ox, w, ow);
                let p00 = &img[(y0 * w + x0) * c..][..c];
                let p01 = &img[(y0 * w + x1) * c..][..c];
                let p10 = &img[(y1 * w + x0) * c..][..c];
                let p11 = &img[(y1 * w + x1) * c..][..c];
                let dst = &mut o[(oy * ow + ox) * c..][..c];
                for ch in 0..c {
                    dst[ch] = wy0 * (wx0 * p00[ch] + wx1 * p01[ch]) + wy1 * (wx0 * p10[ch] + wx1 * p11[ch]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::resize_bilinear;

    #[test]
    fn same_size_is_identity_and_upsampling_interpolates() {
        let x = [1.0, 2.0, 3.0, 4.0];
        let mut out = [0.0; 4];
        resize_bilinear(1, 2, 2, 1, &x, 2, 2, &mut out);
        assert_eq!(out, x);
        // 1x2 -> 1x4: src = (d + 0.5) / 2 - 0.5 = -0.25 (clamped 0), 0.25, 0.75, 1.25 (i1 clamped).
        let mut out = [0.0; 4];
        resize_bilinear(1, 1, 2, 1, &[0.0, 4.0], 1, 4, &mut out);
        assert_eq!(out, [0.0, 1.0, 3.0, 4.0]);
    }
}
