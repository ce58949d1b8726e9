//! LSTM over sequences (PyTorch `nn.LSTM` semantics, one layer): gate order i, f, g, o;
//! `c' = f*c + i*g`, `h' = o*tanh(c')`, with `i, f, o = σ(W_i· x + b_i· + W_h· h + b_h·)` and
//! `g = tanh(...)`.
//!
//! [`lstm_reference`] is the plain scalar definition. [`lstm`] is the fast form: the input
//! projection of every step of every sequence is one GEMM (`[n·t, I] x [I, 4H]`), and each
//! step adds the recurrent product `[n, H] x [H, 4H]` through the GEMM epilogue's residual
//! (the step's input projection), so only the gate non-linearities run per element.
//! Accuracy: the two agree within 1e-5 of max|h| (summation order of the dot products and
//! of the two biases differs).

use super::gemm::{gemm, Epilogue, PackedB};
use crate::Isa;

/// LSTM weights packed for [`lstm`].
#[derive(Clone, Debug)]
pub struct PackedLstm {
    input: usize,
    hidden: usize,
    /// `W_ih` as a `[I, 4H]` GEMM operand.
    w_ih: PackedB,
    /// `W_hh` as a `[H, 4H]` GEMM operand.
    w_hh: PackedB,
    /// `b_ih + b_hh`, `[4H]`.
    bias: Vec<f32>,
}

impl PackedLstm {
    /// Packs PyTorch-layout weights: `w_ih [4H, I]`, `w_hh [4H, H]`, biases `[4H]` (row
    /// blocks i, f, g, o). `None` when the lengths disagree.
    pub fn pack(
        isa: Isa,
        input: usize,
        hidden: usize,
        w_ih: &[f32],
        w_hh: &[f32],
        b_ih: &[f32],
        b_hh: &[f32],
    ) -> Option<PackedLstm> {
        let g = 4 * hidden;
        if hidden == 0 || input == 0 || w_ih.len() != g * input || w_hh.len() != g * hidden {
            return None;
        }
        if b_ih.len() != g || b_hh.len() != g {
            return None;
        }
        Some(PackedLstm {
            input,
            hidden,
            w_ih: PackedB::pack_nk(isa, g, input, w_ih),
            w_hh: PackedB::pack_nk(isa, g, hidden, w_hh),
            bias: b_ih.iter().zip(b_hh).map(|(a, b)| a + b).collect(),
        })
    }

    /// Input features `I`.
    pub fn input(&self) -> usize {
        self.input
    }

    /// Hidden size `H`.
    pub fn hidden(&self) -> usize {
        self.hidden
    }

    /// Bytes of the packed weights and bias.
    pub fn bytes(&self) -> usize {
        4 * (self.w_ih.data.len() + self.w_hh.data.len() + self.bias.len())
    }

    /// Floats of scratch [`lstm`] needs for `n` sequences of `t` steps.
    pub fn scratch_len(&self, n: usize, t: usize) -> usize {
        4 * self.hidden * (n * t + n)
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// One cell update from the pre-activations `z` (`[4H]`, blocks i, f, g, o).
fn cell(hidden: usize, z: &[f32], h: &mut [f32], c: &mut [f32]) {
    for j in 0..hidden {
        let i = sigmoid(z[j]);
        let f = sigmoid(z[hidden + j]);
        let g = z[2 * hidden + j].tanh();
        let o = sigmoid(z[3 * hidden + j]);
        c[j] = f * c[j] + i * g;
        h[j] = o * c[j].tanh();
    }
}

/// Runs `n` sequences of `t` steps of `x` (`[n, t, I]`) from the state `hc` (`[n, 2H]`: h
/// then c per sequence, updated to the state after the last step), writing every step's `h`
/// to `out` (`[n, t, H]`). `scratch` holds [`PackedLstm::scratch_len`] floats.
///
/// # Panics
/// If a slice is shorter than the shapes say.
pub fn lstm(
    p: &PackedLstm,
    n: usize,
    t: usize,
    x: &[f32],
    hc: &mut [f32],
    scratch: &mut [f32],
    out: &mut [f32],
) {
    let (ii, hh) = (p.input, p.hidden);
    let g = 4 * hh;
    let (proj, step) = scratch[..g * (n * t + n)].split_at_mut(g * n * t);
    // Input projection of every step at once, with both biases.
    let epi = Epilogue { bias: Some(&p.bias), ..Epilogue::none() };
    gemm(n * t, &x[..n * t * ii], ii, &p.w_ih, proj, g, &epi);
    for s in 0..t {
        // z[b] = proj[b, s] + h[b] · W_hhᵀ; h is read from `hc` (stride 2H).
        let res = &proj[s * g..];
        let epi = Epilogue { residual: Some((res, t * g)), ..Epilogue::none() };
        gemm(n, hc, 2 * hh, &p.w_hh, step, g, &epi);
        for b in 0..n {
            let (hb, cb) = hc[b * 2 * hh..(b + 1) * 2 * hh].split_at_mut(hh);
            cell(hh, &step[b * g..(b + 1) * g], hb, cb);
            out[(b * t + s) * hh..(b * t + s + 1) * hh].copy_from_slice(hb);
        }
    }
}

/// The scalar definition of [`lstm`] (same arguments; `w_ih`, `w_hh`, `b_ih`, `b_hh` in
/// PyTorch layout).
#[allow(clippy::too_many_arguments)]
pub fn lstm_reference(
    input: usize,
    hidden: usize,
    w_ih: &[f32],
    w_hh: &[f32],
    b_ih: &[f32],
    b_hh: &[f32],
    n: usize,
    t: usize,
    x: &[f32],
    hc: &mut [f32],
    out: &mut [f32],
) {
    let g = 4 * hidden;
    let mut z = vec![0.0f32; g];
    for b in 0..n {
        for s in 0..t {
            let xs = &x[(b * t + s) * input..(b * t + s + 1) * input];
            let (hb, cb) = hc[b * 2 * hidden..(b + 1) * 2 * hidden].split_at_mut(hidden);
            for (r, zr) in z.iter_mut().enumerate() {
                let wx: f32 = (0..input).map(|k| w_ih[r * input + k] * xs[k]).sum();
                let wh: f32 = (0..hidden).map(|k| w_hh[r * hidden + k] * hb[k]).sum();
                *zr = wx + b_ih[r] + wh + b_hh[r];
            }
            cell(hidden, &z, hb, cb);
            out[(b * t + s) * hidden..(b * t + s + 1) * hidden].copy_from_slice(hb);
        }
    }
}
