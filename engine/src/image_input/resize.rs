//! Separable triangle-filter resize in `f32`, exactly specified.
//!
//! For one axis, input length `n_in`, output length `n_out`:
//!
//! ```text
//! scale   = n_in / n_out                      (f64)
//! fscale  = max(scale, 1)                     (filter stretched only when downscaling)
//! support = 1 * fscale                        (triangle filter has support 1)
//! for each output index i:
//!     center = (i + 0.5) * scale
//!     lo = max(floor(center - support + 0.5), 0)
//!     hi = min(floor(center + support + 0.5), n_in)          (exclusive)
//!     w_j = max(0, 1 - |(j - center + 0.5) / fscale|)       for j in lo..hi
//!     weights = w / sum(w)                                   (normalised; taps outside the
//!                                                             image are simply not present)
//! ```
//!
//! This is PIL's `ImagingResample` bilinear coefficient computation and PyTorch's
//! `_upsample_bilinear2d_aa` (`F.interpolate(mode="bilinear", align_corners=False,
//! antialias=True)`). When upscaling or at identity size (`scale <= 1`) it reduces to plain
//! bilinear interpolation with `align_corners=False` and border clamping, i.e. also
//! `antialias=False`: e.g. 2 → 4 gives rows `[1]`, `[0.75, 0.25]`, `[0.25, 0.75]`, `[1]`, and
//! identity size gives the single weight 1 (exact copy). When downscaling it averages over the
//! footprint (4 → 2 gives `[3/7, 3/7, 1/7]` and `[1/7, 3/7, 3/7]`), where `antialias=False`
//! would give `[0.5, 0.5]`.
//!
//! The coefficients are computed in `f64` and stored as `f32`; the image is filtered
//! horizontally first (into an `f32` buffer), then vertically, accumulating in `f32` in
//! increasing tap order. Values stay in the 8-bit range [0, 255] (no rounding between passes);
//! normalisation happens afterwards.

use super::ImageError;

/// A rectangle of the source image, in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Crop {
    /// Left column.
    pub x0: usize,
    /// Top row.
    pub y0: usize,
    /// Width in pixels (> 0).
    pub width: usize,
    /// Height in pixels (> 0).
    pub height: usize,
}

/// Filter taps for one output index: first input index and normalised weights.
#[derive(Clone, Debug, PartialEq)]
pub struct Taps {
    /// First input index the weights apply to.
    pub start: usize,
    /// Normalised weights (sum 1 up to rounding) for inputs `start..start + weights.len()`.
    pub weights: Vec<f32>,
}

/// The coefficients described in the module documentation, one [`Taps`] per output index.
/// Fails if either length is 0.
pub fn triangle_taps(n_in: usize, n_out: usize) -> Result<Vec<Taps>, ImageError> {
    if n_in == 0 || n_out == 0 {
        return Err(ImageError::InvalidSize {
            reason: format!("resize {n_in} -> {n_out}: lengths must be > 0"),
        });
    }
    let scale = n_in as f64 / n_out as f64;
    let fscale = scale.max(1.0);
    let support = fscale;
    let mut taps = Vec::with_capacity(n_out);
    for i in 0..n_out {
        let center = (i as f64 + 0.5) * scale;
        let lo = (center - support + 0.5).floor().max(0.0) as usize;
        let hi = ((center + support + 0.5).floor() as usize).min(n_in);
        // The centre lies in [0, n_in), so at least one tap is in range and has weight > 0.
        let lo = lo.min(n_in - 1);
        let hi = hi.max(lo + 1);
        let mut w: Vec<f64> = (lo..hi)
            .map(|j| {
                let x = (j as f64 - center + 0.5) / fscale;
                (1.0 - x.abs()).max(0.0)
            })
            .collect();
        let sum: f64 = w.iter().sum();
        if sum > 0.0 {
            for v in &mut w {
                *v /= sum;
            }
        } else {
            // Unreachable for valid lengths; keep a defined result anyway (nearest sample).
            w.iter_mut().for_each(|v| *v = 0.0);
            w[0] = 1.0;
        }
        // Trim zero-weight taps at both ends so the inner loops do no useless work.
        let first = w.iter().position(|&v| v != 0.0).unwrap_or(0);
        let last = w.iter().rposition(|&v| v != 0.0).unwrap_or(0);
        taps.push(Taps { start: lo + first, weights: w[first..=last].iter().map(|&v| v as f32).collect() });
    }
    Ok(taps)
}

/// Resizes the `crop` of an interleaved RGB8 image (`src_width` pixels per row) to
/// `out_h x out_w` and returns planar CHW `f32` values in [0, 255].
pub fn resize_rgb8_crop_to_chw(
    rgb: &[u8],
    src_width: usize,
    crop: Crop,
    out_h: usize,
    out_w: usize,
) -> Result<Vec<f32>, ImageError> {
    let bad = |why: &str| ImageError::InvalidSize {
        reason: format!(
            "crop {}x{} at ({}, {}) of a {src_width}-wide RGB8 buffer of {} bytes: {why}",
            crop.width,
            crop.height,
            crop.x0,
            crop.y0,
            rgb.len()
        ),
    };
    if crop.width == 0 || crop.height == 0 {
        return Err(bad("empty crop"));
    }
    let x_end = crop.x0.checked_add(crop.width).ok_or_else(|| bad("overflow"))?;
    let y_end = crop.y0.checked_add(crop.height).ok_or_else(|| bad("overflow"))?;
    let row_bytes = src_width.checked_mul(3).ok_or_else(|| bad("overflow"))?;
    let needed = y_end.checked_mul(row_bytes).ok_or_else(|| bad("overflow"))?;
    if x_end > src_width || needed > rgb.len() {
        return Err(bad("crop outside the image"));
    }
    let htaps = triangle_taps(crop.width, out_w)?;
    let vtaps = triangle_taps(crop.height, out_h)?;

    // Horizontal pass: crop.height rows x out_w pixels x 3 channels, interleaved.
    let mut tmp = vec![0.0f32; crop.height * out_w * 3];
    for (r, tmp_row) in tmp.chunks_exact_mut(out_w * 3).enumerate() {
        let row_start = (crop.y0 + r) * row_bytes + crop.x0 * 3;
        let row = &rgb[row_start..row_start + crop.width * 3];
        for (t, out_px) in htaps.iter().zip(tmp_row.chunks_exact_mut(3)) {
            let mut acc = [0.0f32; 3];
            for (k, &w) in t.weights.iter().enumerate() {
                let p = (t.start + k) * 3;
                acc[0] += w * f32::from(row[p]);
                acc[1] += w * f32::from(row[p + 1]);
                acc[2] += w * f32::from(row[p + 2]);
            }
            out_px.copy_from_slice(&acc);
        }
    }

    // Vertical pass into planar CHW.
    let plane = out_h * out_w;
    let mut out = vec![0.0f32; 3 * plane];
    let tmp_row = out_w * 3;
    for (oy, t) in vtaps.iter().enumerate() {
        for ox in 0..out_w {
            let mut acc = [0.0f32; 3];
            for (k, &w) in t.weights.iter().enumerate() {
                let p = (t.start + k) * tmp_row + ox * 3;
                acc[0] += w * tmp[p];
                acc[1] += w * tmp[p + 1];
                acc[2] += w * tmp[p + 2];
            }
            for (c, &v) in acc.iter().enumerate() {
                out[c * plane + oy * out_w + ox] = v;
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn weights(n_in: usize, n_out: usize) -> Vec<(usize, Vec<f32>)> {
        triangle_taps(n_in, n_out).unwrap_or_default().into_iter().map(|t| (t.start, t.weights)).collect()
    }

    #[test]
    fn identity_is_single_unit_weight() {
        for n in 1..20 {
            let w = weights(n, n);
            for (i, (s, ws)) in w.iter().enumerate() {
                assert_eq!((*s, ws.as_slice()), (i, &[1.0f32][..]));
            }
        }
    }

    #[test]
    fn upscale_2_to_4_is_bilinear_align_corners_false() {
        assert_eq!(
            weights(2, 4),
            vec![(0, vec![1.0]), (0, vec![0.75, 0.25]), (0, vec![0.25, 0.75]), (1, vec![1.0])]
        );
    }

    #[test]
    fn downscale_4_to_2_is_antialiased() {
        let w = weights(4, 2);
        assert_eq!(w[0].0, 0);
        assert_eq!(w[1].0, 1);
        let a = [3.0 / 7.0, 3.0 / 7.0, 1.0 / 7.0];
        let b = [1.0 / 7.0, 3.0 / 7.0, 3.0 / 7.0];
        for (got, want) in w[0].1.iter().zip(a) {
            assert!((got - want as f32).abs() < 1e-7);
        }
        for (got, want) in w[1].1.iter().zip(b) {
            assert!((got - want as f32).abs() < 1e-7);
        }
    }

    #[test]
    fn three_to_one_weights_are_2_3_2_sevenths() {
        // center 1.5, fscale 3: raw weights 1 - |j + 0.5 - 1.5| / 3 = 2/3, 1, 2/3.
        let w = weights(3, 1);
        assert_eq!(w[0].0, 0);
        let want = [2.0 / 7.0, 3.0 / 7.0, 2.0 / 7.0];
        assert_eq!(w[0].1.len(), 3);
        for (got, want) in w[0].1.iter().zip(want) {
            assert!((got - want as f32).abs() < 1e-7);
        }
    }

    #[test]
    fn zero_lengths_are_errors() {
        assert!(triangle_taps(0, 3).is_err());
        assert!(triangle_taps(3, 0).is_err());
    }
}
