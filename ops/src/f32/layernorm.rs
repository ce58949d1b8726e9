//! Layer normalisation over the last axis.

/// `out[r, j] = (x[r, j] - mean_r) / sqrt(var_r + eps) * gamma[j] + beta[j]` for each of
/// `rows` rows of `c` values.
///
/// Mean and (biased) variance are accumulated in f64 with two passes, so rows of constant
/// values give exactly `beta` and rows of huge finite values (up to f32::MAX) do not overflow.
///
/// # Panics
/// If a slice is shorter than `rows * c` (or `c` for `gamma`/`beta`): planner bugs.
pub fn layer_norm(rows: usize, c: usize, x: &[f32], gamma: &[f32], beta: &[f32], eps: f32, out: &mut [f32]) {
    assert!(x.len() >= rows * c && out.len() >= rows * c, "layer_norm: slice too short");
    assert!(gamma.len() >= c && beta.len() >= c, "layer_norm: parameters too short");
    if c == 0 {
        return;
    }
    for (xr, or) in x[..rows * c].chunks_exact(c).zip(out[..rows * c].chunks_exact_mut(c)) {
        let mean = xr.iter().map(|&v| v as f64).sum::<f64>() / c as f64;
        let var = xr.iter().map(|&v| (v as f64 - mean) * (v as f64 - mean)).sum::<f64>() / c as f64;
        let inv = 1.0 / (var + eps as f64).sqrt();
        for j in 0..c {
            or[j] = (((xr[j] as f64 - mean) * inv) as f32) * gamma[j] + beta[j];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::layer_norm;

    #[test]
    fn normalises_a_row() {
        let mut out = [0.0; 4];
        layer_norm(1, 4, &[1.0, 2.0, 3.0, 4.0], &[1.0; 4], &[0.0; 4], 0.0, &mut out);
        // mean 2.5, var 1.25
        let s = 1.25f32.sqrt();
        for (o, x) in out.iter().zip([1.0f32, 2.0, 3.0, 4.0]) {
            assert!((o - (x - 2.5) / s).abs() < 1e-6);
        }
    }

    #[test]
    fn constant_and_huge_rows_are_stable() {
        let mut out = [9.0; 3];
        layer_norm(1, 3, &[7.0; 3], &[2.0; 3], &[0.5; 3], 1e-5, &mut out);
        assert_eq!(out, [0.5; 3]);
        let mut out = [0.0; 2];
        layer_norm(1, 2, &[3e38, -3e38], &[1.0; 2], &[0.0; 2], 1e-5, &mut out);
        assert!((out[0] - 1.0).abs() < 1e-6 && (out[1] + 1.0).abs() < 1e-6, "{out:?}");
    }
}
