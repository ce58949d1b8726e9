//! Numerically stable softmax.

/// Replaces `x` by `softmax(x)`, subtracting the maximum first so that it cannot overflow.
///
/// A row containing NaN becomes all NaN; a row whose maximum is `+inf` gives `1/count` on the
/// infinite entries and 0 elsewhere; a row of all `-inf` becomes uniform.
pub fn softmax_inplace(x: &mut [f32]) {
    if x.is_empty() {
        return;
    }
    if x.iter().any(|v| v.is_nan()) {
        x.fill(f32::NAN);
        return;
    }
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if max.is_infinite() {
        let n_max = x.iter().filter(|&&v| v == max).count() as f32;
        for v in x.iter_mut() {
            *v = if *v == max { 1.0 / n_max } else { 0.0 };
        }
        return;
    }
    let mut sum = 0.0f32;
    for v in x.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    let inv = 1.0 / sum;
    for v in x.iter_mut() {
        *v *= inv;
    }
}

#[cfg(test)]
mod tests {
    use super::softmax_inplace;

    #[test]
    fn stable_for_huge_and_infinite_inputs() {
        let mut a = [1000.0, 0.0];
        softmax_inplace(&mut a);
        assert_eq!(a, [1.0, 0.0]);
        let mut b = [-1000.0, -1000.0];
        softmax_inplace(&mut b);
        assert_eq!(b, [0.5, 0.5]);
        let mut c = [f32::INFINITY, 0.0];
        softmax_inplace(&mut c);
        assert_eq!(c, [1.0, 0.0]);
        let mut d = [f32::NEG_INFINITY; 4];
        softmax_inplace(&mut d);
        assert_eq!(d, [0.25; 4]);
        let mut e = [1.0, f32::NAN];
        softmax_inplace(&mut e);
        assert!(e.iter().all(|v| v.is_nan()));
    }

    #[test]
    fn matches_hand_computed() {
        let mut a = [0.0, 2.0_f32.ln()];
        softmax_inplace(&mut a);
        assert!((a[0] - 1.0 / 3.0).abs() < 1e-7 && (a[1] - 2.0 / 3.0).abs() < 1e-7);
    }
}
