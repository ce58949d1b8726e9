//! Element-wise arithmetic on whole slices (plain loops the compiler vectorises).

/// `out[i] = a[i] + b[i]` over the shortest of the three.
pub fn add(a: &[f32], b: &[f32], out: &mut [f32]) {
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = x + y;
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn add_sums_and_propagates_nan() {
        let mut o = [0.0f32; 3];
        super::add(&[1.0, -2.5, f32::NAN], &[0.5, 2.5, 1.0], &mut o);
        assert_eq!(o[..2], [1.5, 0.0]);
        assert!(o[2].is_nan());
    }
}
