//! `C = act(A · B + bias + residual)`: the matrix product behind pointwise convolutions
//! and dense layers.
//!
//! `A` is row-major `m x k` (an NHWC activation with `k` channels, batch and pixels folded
//! into `m`), `B` is a weight matrix packed once at load time into [`PackedB`], `C` is
//! row-major `m x n`. The epilogue is fused: bias, then residual, then activation.

use crate::{Activation, Isa};

pub mod scalar;

/// A `k x n` weight matrix packed for one kernel variant.
#[derive(Clone, Debug)]
pub struct PackedB {
    /// Reduction length.
    pub k: usize,
    /// Output columns.
    pub n: usize,
    /// The variant this buffer was packed for.
    pub isa: Isa,
    /// Packed values; the layout is private to the variant.
    pub data: Vec<f32>,
}

impl PackedB {
    /// Packs the row-major `k x n` matrix `b` (`b[kk * n + j]`) for the best variant of `isa`.
    ///
    /// # Panics
    /// If `b.len() != k * n` (a planner bug, never user input).
    pub fn pack(isa: Isa, k: usize, n: usize, b: &[f32]) -> PackedB {
        assert_eq!(b.len(), k * n, "PackedB::pack: b has the wrong length");
        let _ = isa;
        PackedB { k, n, isa: Isa::Scalar, data: scalar::pack(k, n, b) }
    }

    /// Packs from an `n x k` row-major matrix (PyTorch `[out, in]` layout), transposing.
    pub fn pack_nk(isa: Isa, n: usize, k: usize, w: &[f32]) -> PackedB {
        assert_eq!(w.len(), k * n, "PackedB::pack_nk: w has the wrong length");
        let mut b = vec![0.0f32; k * n];
        for j in 0..n {
            for kk in 0..k {
                b[kk * n + j] = w[j * k + kk];
            }
        }
        PackedB::pack(isa, k, n, &b)
    }
}

/// The fused epilogue of a GEMM: `c = act(acc + bias[j] + residual[i, j])`.
#[derive(Clone, Copy, Debug)]
pub struct Epilogue<'a> {
    /// Per-column bias of length `n`, or none.
    pub bias: Option<&'a [f32]>,
    /// Row-major `m x n` matrix added after the bias, with row stride `ldr`.
    pub residual: Option<(&'a [f32], usize)>,
    /// Activation applied last.
    pub act: Activation,
}

impl Epilogue<'_> {
    /// No bias, no residual, identity activation.
    pub const fn none() -> Epilogue<'static> {
        Epilogue { bias: None, residual: None, act: Activation::None }
    }
}

/// Computes `c[i*ldc + j] = act(sum_k a[i*lda + k] * B[k, j] + bias[j] + res[i*ldr + j])`
/// for `i < m`, `j < b.n`.
///
/// # Panics
/// If a slice is too short for `m`, the strides and `b`'s shape (planner bugs).
pub fn gemm(m: usize, a: &[f32], lda: usize, b: &PackedB, c: &mut [f32], ldc: usize, epi: &Epilogue) {
    check_args(m, a, lda, b, c, ldc, epi);
    scalar::gemm(m, a, lda, b, c, ldc, epi)
}

fn check_args(m: usize, a: &[f32], lda: usize, b: &PackedB, c: &[f32], ldc: usize, epi: &Epilogue) {
    if m == 0 || b.n == 0 {
        return;
    }
    assert!(lda >= b.k && a.len() >= (m - 1) * lda + b.k, "gemm: a too short");
    assert!(ldc >= b.n && c.len() >= (m - 1) * ldc + b.n, "gemm: c too short");
    if let Some(bias) = epi.bias {
        assert!(bias.len() >= b.n, "gemm: bias too short");
    }
    if let Some((r, ldr)) = epi.residual {
        assert!(ldr >= b.n && r.len() >= (m - 1) * ldr + b.n, "gemm: residual too short");
    }
}
