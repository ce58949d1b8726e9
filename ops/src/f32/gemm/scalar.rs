//! Reference GEMM: plain loops over a row-major `k x n` B.

use super::{Epilogue, GemmVariant, PackedB};
use crate::Isa;

/// The reference: one element at a time, `acc += a * b` (unfused) over `k` in order.
pub(super) const VARIANT: GemmVariant = GemmVariant {
    name: "f32_gemm_1x1_scalar",
    isa: Isa::Scalar,
    mr: 1,
    nr: 1,
    kc: usize::MAX,
    lanes: 1,
    pack,
    packed_len: |k, n| k * n,
    run,
};

/// Scalar packing is the identity: row-major `k x n`.
pub fn pack(k: usize, n: usize, b: &[f32]) -> Vec<f32> {
    b[..k * n].to_vec()
}

/// Reference `C = act(A · B + bias + residual)` (then SiLU); see [`super::gemm`].
pub fn gemm(m: usize, a: &[f32], lda: usize, b: &PackedB, c: &mut [f32], ldc: usize, epi: &Epilogue) {
    run(m, a, lda, b, c, ldc, epi, false)
}

/// Reference of [`super::gemm_accumulate`]: the chain starts from `C`.
pub fn gemm_accumulate(
    m: usize,
    a: &[f32],
    lda: usize,
    b: &PackedB,
    c: &mut [f32],
    ldc: usize,
    epi: &Epilogue,
) {
    run(m, a, lda, b, c, ldc, epi, true)
}

#[allow(clippy::too_many_arguments)] // the GemmFn signature
fn run(
    m: usize,
    a: &[f32],
    lda: usize,
    b: &PackedB,
    c: &mut [f32],
    ldc: usize,
    epi: &Epilogue,
    from_c: bool,
) {
    let (k, n) = (b.k, b.n);
    for i in 0..m {
        for j in 0..n {
            let mut acc = if from_c { c[i * ldc + j] } else { 0.0f32 };
            for kk in 0..k {
                acc += a[i * lda + kk] * b.data[b.offset() + kk * n + j];
            }
            if let Some(bias) = epi.bias {
                acc += bias[j];
            }
            if let Some((r, ldr)) = epi.residual {
                acc += r[i * ldr + j];
            }
            let y = epi.act.apply(acc);
            c[i * ldc + j] = if epi.silu { crate::f32::silu::silu(y) } else { y };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::*;

    #[test]
    fn two_by_two_with_bias_residual_relu6() {
        // A = [[1, 2], [3, 4]], B = [[1, -1], [2, 1]] -> AB = [[5, 1], [11, 1]]
        let a = [1.0, 2.0, 3.0, 4.0];
        let b = PackedB::pack(Isa::Scalar, 2, 2, &[1.0, -1.0, 2.0, 1.0]);
        let bias = [0.5, -3.0];
        let res = [0.0, 0.0, -7.0, 1.0];
        let mut c = [0.0; 4];
        let epi =
            Epilogue { bias: Some(&bias), residual: Some((&res, 2)), act: Activation::Relu6, silu: false };
        gemm(2, &a, 2, &b, &mut c, 2, &epi);
        assert_eq!(c, [5.5, 0.0, 4.5, 0.0]);
    }

    #[test]
    fn pack_nk_transposes() {
        // W (n=2, k=3) = [[1,2,3],[4,5,6]]; x = [1, 1, 1] -> [6, 15]
        let b = PackedB::pack_nk(Isa::Scalar, 2, 3, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let mut c = [0.0; 2];
        gemm(1, &[1.0, 1.0, 1.0], 3, &b, &mut c, 2, &Epilogue::none());
        assert_eq!(c, [6.0, 15.0]);
    }
}
