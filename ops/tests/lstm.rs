//! The fast LSTM (one GEMM for the input projection, the recurrence through the GEMM
//! epilogue) against its scalar definition, for every ISA level the CPU has.

use proptest::prelude::*;
use stairnet_ops::f32::lstm::{lstm, lstm_reference, PackedLstm};
use stairnet_ops::Isa;

fn values(len: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (0..len)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0 * scale
        })
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn fast_lstm_matches_the_scalar_definition(
        input in 1usize..40, hidden in 1usize..37, n in 1usize..4, t in 1usize..7, seed in any::<u64>(),
    ) {
        let g = 4 * hidden;
        let w_ih = values(g * input, seed, 0.4);
        let w_hh = values(g * hidden, seed ^ 1, 0.4);
        let b_ih = values(g, seed ^ 2, 0.5);
        let b_hh = values(g, seed ^ 3, 0.5);
        let x = values(n * t * input, seed ^ 4, 2.0);
        let hc0 = values(n * 2 * hidden, seed ^ 5, 1.0);
        let mut hc_ref = hc0.clone();
        let mut out_ref = vec![0.0; n * t * hidden];
        lstm_reference(input, hidden, &w_ih, &w_hh, &b_ih, &b_hh, n, t, &x, &mut hc_ref, &mut out_ref);
        for isa in [Isa::Scalar, Isa::Wide, Isa::Avx2, Isa::Avx512] {
            let isa = isa.intersect(Isa::detect());
            let p = PackedLstm::pack(isa, input, hidden, &w_ih, &w_hh, &b_ih, &b_hh).unwrap();
            let mut hc = hc0.clone();
            let mut out = vec![f32::NAN; n * t * hidden];
            let mut scratch = vec![f32::NAN; p.scratch_len(n, t)];
            lstm(&p, n, t, &x, &mut hc, &mut scratch, &mut out);
            // h and c are bounded by 1 and by the step count: an absolute bound is the
            // relative one. Dot products of up to 40 terms summed in another order.
            for (a, b) in out.iter().zip(&out_ref).chain(hc.iter().zip(&hc_ref)) {
                prop_assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{isa:?}: {a} vs {b}");
            }
        }
    }
}

#[test]
fn pack_rejects_lengths_that_disagree() {
    let isa = Isa::detect();
    assert!(PackedLstm::pack(isa, 3, 2, &[0.0; 24], &[0.0; 16], &[0.0; 8], &[0.0; 8]).is_some());
    assert!(PackedLstm::pack(isa, 3, 2, &[0.0; 23], &[0.0; 16], &[0.0; 8], &[0.0; 8]).is_none());
    assert!(PackedLstm::pack(isa, 3, 2, &[0.0; 24], &[0.0; 16], &[0.0; 7], &[0.0; 8]).is_none());
    assert!(PackedLstm::pack(isa, 0, 2, &[], &[0.0; 16], &[0.0; 8], &[0.0; 8]).is_none());
}

#[test]
fn zero_state_and_zero_weights_give_the_gate_biases_effect() {
    // With W = 0: i = f = o = σ(b), g = tanh(b); from c = 0, c1 = σ(bi)·tanh(bg),
    // h1 = σ(bo)·tanh(c1). Independent of any kernel.
    let (bi, bf, bg, bo) = (0.3f32, -0.2f32, 0.7f32, 1.1f32);
    let b_ih = [bi, bf, bg, bo];
    let p = PackedLstm::pack(Isa::detect(), 2, 1, &[0.0; 8], &[0.0; 4], &b_ih, &[0.0; 4]).unwrap();
    let mut hc = [0.0f32; 2];
    let mut out = [0.0f32; 2];
    let mut sc = vec![0.0; p.scratch_len(1, 2)];
    lstm(&p, 1, 2, &[1.0, -1.0, 2.0, 3.0], &mut hc, &mut sc, &mut out);
    let s = |x: f64| 1.0 / (1.0 + (-x).exp());
    let c1 = s(bi as f64) * (bg as f64).tanh();
    let h1 = s(bo as f64) * c1.tanh();
    let c2 = s(bf as f64) * c1 + c1;
    let h2 = s(bo as f64) * c2.tanh();
    assert!((out[0] as f64 - h1).abs() < 1e-6 && (out[1] as f64 - h2).abs() < 1e-6, "{out:?} vs {h1} {h2}");
    assert!((hc[1] as f64 - c2).abs() < 1e-6);
}
