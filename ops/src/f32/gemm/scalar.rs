//! Reference GEMM: plain loops over a row-major `k x n` B.

use super::{Call, Epilogue, GemmVariant, PackedB, Region};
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

/// Reference `C = act(A · B + bias + residual) * scale`; see [`super::gemm`].
pub fn gemm(m: usize, a: &[f32], lda: usize, b: &PackedB, c: &mut [f32], ldc: usize, epi: &Epilogue) {
    reference(m, a, lda, b, c, ldc, epi, false)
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
    reference(m, a, lda, b, c, ldc, epi, true)
}

#[allow(clippy::too_many_arguments)] // gemm's arguments plus the accumulate flag
fn reference(
    m: usize,
    a: &[f32],
    lda: usize,
    b: &PackedB,
    c: &mut [f32],
    ldc: usize,
    epi: &Epilogue,
    from_c: bool,
) {
    if m == 0 || b.n == 0 {
        return;
    }
    // Plain indexing keeps an out-of-range shape a panic rather than a wild write.
    assert!(c.len() >= (m - 1) * ldc + b.n && ldc >= b.n, "scalar gemm: c too short");
    let call = Call { m, a, lda, b, c: c.as_mut_ptr(), ldc, epi: *epi, acc: from_c };
    // SAFETY: `c` holds every (i, j) of the m x n product (asserted above) and is borrowed
    // mutably for the call; `run` reads a, b, bias and residual through bounds-checked slices.
    unsafe { run(&call, Region { r0: 0, r1: m, j0: 0, j1: b.n }) }
}

/// One output element: the chain over `k` in order from `prev`, then the epilogue.
fn element(prev: f32, a_row: &[f32], b: &PackedB, j: usize, epi: &Epilogue, res: Option<f32>) -> f32 {
    let (k, n) = (b.k, b.n);
    let mut acc = prev;
    for (kk, &x) in a_row.iter().enumerate().take(k) {
        acc += x * b.data[b.offset() + kk * n + j];
    }
    if let Some(bias) = epi.bias {
        acc += bias[j];
    }
    if let Some(r) = res {
        acc += r;
    }
    let y = epi.act.apply(acc);
    match epi.scale {
        Some(s) => y * s[j],
        None => y,
    }
}

/// The variant's entry point: [`element`] over `region`.
///
/// # Safety
/// See [`super::GemmFn`].
unsafe fn run(call: &Call, region: Region) {
    let Call { a, lda, b, c, ldc, ref epi, acc, .. } = *call;
    let k = b.k;
    for i in region.r0..region.r1 {
        for j in region.j0..region.j1.min(b.n) {
            // SAFETY: (i, j) lies inside the product and `region` (caller), so `c` holds it and
            // no other thread touches it.
            unsafe {
                let p = c.add(i * ldc + j);
                let prev = if acc { *p } else { 0.0 };
                *p = element(
                    prev,
                    &a[i * lda..i * lda + k],
                    b,
                    j,
                    epi,
                    epi.residual.map(|(r, ld)| r[i * ld + j]),
                );
            }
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
            Epilogue { bias: Some(&bias), residual: Some((&res, 2)), act: Activation::Relu6, scale: None };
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
