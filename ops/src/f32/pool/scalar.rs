//! Reference global average pooling: plain loops.

use super::PoolVariant;
use crate::Isa;

/// The reference.
pub(super) const VARIANT: PoolVariant =
    PoolVariant { name: "f32_gavgpool_c1_scalar", isa: Isa::Scalar, lanes: 1, run: global_avg_pool };

/// Reference; see [`super::global_avg_pool`].
///
/// # Panics
/// If `input.len() < hw * c` or `out.len() < c`.
pub fn global_avg_pool(hw: usize, c: usize, input: &[f32], out: &mut [f32]) {
    assert!(input.len() >= hw * c && out.len() >= c, "global_avg_pool: slice too short");
    let out = &mut out[..c];
    out.fill(0.0);
    for px in input[..hw * c].chunks_exact(c) {
        for (o, &x) in out.iter_mut().zip(px) {
            *o += x;
        }
    }
    let inv = 1.0 / hw as f32;
    for o in out.iter_mut() {
        *o *= inv;
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn mean_of_two_pixels() {
        let mut out = [0.0; 2];
        super::global_avg_pool(2, 2, &[1.0, 10.0, 3.0, 20.0], &mut out);
        assert_eq!(out, [2.0, 15.0]);
    }
}
