//! SiLU (swish): `x * sigmoid(x)`.

/// Replaces every `x` by `x / (1 + exp(-x))`. NaN propagates; `-inf` gives `-0`, `+inf` gives `+inf`.
pub fn silu_inplace(x: &mut [f32]) {
    for v in x.iter_mut() {
        *v = silu(*v);
    }
}

/// SiLU of one value.
#[inline]
pub fn silu(x: f32) -> f32 {
    if x == f32::INFINITY {
        return x;
    }
    if x == f32::NEG_INFINITY {
        return -0.0;
    }
    x / (1.0 + (-x).exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn silu_values() {
        assert_eq!(silu(0.0), 0.0);
        assert!((silu(1.0) - 0.731_058_6).abs() < 1e-6);
        assert!((silu(-1.0) + 0.268_941_43).abs() < 1e-6);
        assert_eq!(silu(f32::INFINITY), f32::INFINITY);
        assert_eq!(silu(f32::NEG_INFINITY), 0.0);
        assert_eq!(silu(-200.0), 0.0);
        assert!(silu(f32::NAN).is_nan());
    }
}
