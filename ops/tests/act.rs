//! The activations: the scalar reference against `f64`, and every ISA level's vector form
//! against the reference.

mod common;

use common::{act_tolerance, assert_detection_matches_cpu};
use proptest::prelude::*;

use stairnet_ops::act::erfc64;
use stairnet_ops::f32::act::apply_inplace_isa;
use stairnet_ops::{Activation, Isa};

const LEVELS: [Isa; 4] = [Isa::Scalar, Isa::Wide, Isa::Avx2, Isa::Avx512];

/// The dense sweep: `[-20, 20]` in steps of about `1e-3`, ±(1e-40 .. f32::MAX) log-spaced,
/// the values around ±88 and ±3, subnormals, zeros and infinities.
fn sweep() -> Vec<f32> {
    let mut xs: Vec<f32> = (0..=40_000).map(|i| (i as f32 - 20_000.0) * 1e-3).collect();
    let mut m = 1e-40f32;
    while m < f32::MAX / 1.1 {
        xs.extend([m, -m]);
        m *= 1.1;
    }
    for c in [88.0f32, 87.0, 88.7, 89.0, 104.0, 3.0, 9.0, 14.0, 0.55] {
        let mut x = c;
        for _ in 0..64 {
            xs.extend([x, -x]);
            x = f32::from_bits(x.to_bits() + 1);
        }
    }
    xs.extend([0.0, -0.0, f32::MIN_POSITIVE, -f32::MIN_POSITIVE, 1e-45, -1e-45, 3e-39, -3e-39]);
    xs.extend([f32::MAX, f32::MIN, f32::INFINITY, f32::NEG_INFINITY]);
    xs
}

/// An `f64` evaluation of each activation's definition (independent of the reference's code
/// but for the erfc, which `erfc64_matches_tabulated_values` checks against tables).
fn oracle(act: Activation, x: f32) -> f64 {
    let x = x as f64;
    let relu6 = |v: f64| v.clamp(0.0, 6.0);
    match act {
        Activation::None => x,
        Activation::Relu => x.max(0.0),
        Activation::Relu6 => relu6(x),
        Activation::Silu => {
            if x == f64::NEG_INFINITY {
                0.0
            } else {
                x / (1.0 + (-x).exp())
            }
        }
        Activation::HardSwish => x * relu6(x + 3.0) / 6.0,
        Activation::HardSigmoid => relu6(x + 3.0) / 6.0,
        Activation::HardSigmoidTf => relu6(x + 3.0) * 0.16667f32 as f64,
        Activation::Sigmoid => logistic(x),
        Activation::Tanh => x.tanh(),
        Activation::Gelu => {
            if x == f64::NEG_INFINITY {
                0.0
            } else {
                x * 0.5 * erfc64(-x / std::f64::consts::SQRT_2)
            }
        }
        Activation::GeluTanh => {
            if x == f64::NEG_INFINITY {
                0.0
            } else {
                let u = (2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x.powi(3));
                // 0.5 (1 + tanh u) = logistic(2u), without the cancellation of 1 + tanh u.
                x * logistic(2.0 * u)
            }
        }
    }
}

/// `1 / (1 + e^-x)` without overflow or cancellation.
fn logistic(x: f64) -> f64 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// Distance in units in the last place between `got` and `want` rounded to f32 (0 when both
/// are NaN or equal, counting +0 and -0 as equal).
fn ulps(got: f32, want: f64) -> u64 {
    let w = want as f32;
    if got.is_nan() || w.is_nan() {
        return if got.is_nan() && w.is_nan() { 0 } else { u64::MAX };
    }
    let key = |v: f32| {
        let b = v.to_bits() as i64;
        if b < 0 {
            -(b & 0x7fff_ffff)
        } else {
            b
        }
    };
    let key = |v: f32| if v == 0.0 { 0 } else { key(v) };
    (key(got) - key(w)).unsigned_abs()
}

/// The stated accuracy of [`Activation::apply`] (see `stairnet_ops::act`): the most ulp from
/// the `f64` value where that is a normal f32, and the most absolute error below.
fn reference_bound(act: Activation) -> (u64, f64) {
    match act {
        Activation::None | Activation::Relu | Activation::Relu6 => (0, 0.0),
        // x / (1 + expf(-x)) in f32: two roundings on top of expf's.
        Activation::Silu => (3, 1e-45),
        Activation::HardSwish => (2, 1e-45),
        Activation::HardSigmoid | Activation::HardSigmoidTf => (1, 0.0),
        // f64, rounded once (the f64 error can move a near-tie by one ulp; the subnormal
        // results are within half the smallest subnormal).
        _ => (1, 7.1e-46),
    }
}

/// Where the reference leaves its stated accuracy on purpose: SiLU's `expf(-x)` overflows
/// below `x = -88.72` (giving `-0` where the exact value is above `-4e-37`), and hard-swish's
/// `x * 6` overflows past `|x| = f32::MAX / 6` (as in PyTorch).
fn outside_reference_range(act: Activation, x: f32) -> bool {
    match act {
        Activation::Silu => x < -88.72,
        Activation::HardSwish => x.abs() > f32::MAX / 6.0,
        _ => false,
    }
}

#[test]
fn reference_accuracy_against_f64() {
    let xs = sweep();
    for act in Activation::ALL {
        let (mut worst, mut tiny) = ((0u64, 0.0f32), (0.0f64, 0.0f32));
        for &x in &xs {
            let (g, o) = (act.apply(x), oracle(act, x));
            if outside_reference_range(act, x) {
                continue;
            }
            if o.abs() >= f32::MIN_POSITIVE as f64 || o.is_nan() || o == 0.0 || o.is_infinite() {
                let u = ulps(g, o);
                if u > worst.0 {
                    worst = (u, x);
                }
            } else {
                let e = (g as f64 - o).abs();
                if e > tiny.0 {
                    tiny = (e, x);
                }
            }
        }
        eprintln!(
            "{act:?}: max {} ulp (at x = {:e}); below the normal range max abs error {:e} (at x = {:e})",
            worst.0, worst.1, tiny.0, tiny.1
        );
        let (ulp, abs) = reference_bound(act);
        assert!(worst.0 <= ulp, "{act:?}: {} ulp at x = {:e}", worst.0, worst.1);
        assert!(tiny.0 <= abs, "{act:?}: abs error {:e} at x = {:e}", tiny.0, tiny.1);
    }
    // The excluded ranges behave as documented.
    assert_eq!(Activation::Silu.apply(-89.0).to_bits(), (-0.0f32).to_bits());
    assert_eq!(Activation::HardSwish.apply(f32::MAX), f32::INFINITY);
}

/// Checks one level's outputs `got` for inputs `xs` against the reference; returns the largest
/// `error / tolerance` seen (0 when every value has the reference's bits).
fn check_level(isa: Isa, act: Activation, xs: &[f32], got: &[f32]) -> Result<f64, String> {
    let mut worst = 0.0f64;
    for (&x, &g) in xs.iter().zip(got) {
        let r = act.apply(x);
        let tol = if isa == Isa::Scalar { 0.0 } else { act_tolerance(act, x, r) };
        let ok = if r.is_nan() || g.is_nan() {
            r.is_nan() && g.is_nan()
        } else if r.is_infinite() || g.is_infinite() || tol == 0.0 {
            g.to_bits() == r.to_bits()
        } else {
            let e = (g as f64 - r as f64).abs();
            worst = worst.max(e / tol);
            e <= tol
        };
        if !ok {
            return Err(format!("{isa:?} {act:?}({x:e}) = {g:e}, reference {r:e}, tolerance {tol:e}"));
        }
    }
    Ok(worst)
}

#[test]
fn every_level_matches_the_reference_on_the_sweep() {
    assert_detection_matches_cpu();
    let xs = sweep();
    let mut ran = 0;
    for isa in LEVELS {
        if !isa.is_supported() {
            continue;
        }
        ran += 1;
        for act in Activation::ALL {
            let mut got = xs.clone();
            apply_inplace_isa(isa, act, &mut got);
            let worst = check_level(isa, act, &xs, &got).unwrap();
            eprintln!("{isa:?} {act:?}: worst error {:.2} of the tolerance", worst);
        }
    }
    // Scalar and Wide run everywhere, AVX2 on every x86-64 host this project runs on.
    assert!(ran >= 2);
}

/// A few values of each kind the kernels meet: small, moderate, large, special.
fn value() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => -4.0f32..4.0,
        2 => -30.0f32..30.0,
        1 => -120.0f32..120.0,
        1 => prop_oneof![
            Just(f32::NAN),
            Just(f32::INFINITY),
            Just(f32::NEG_INFINITY),
            Just(0.0f32),
            Just(-0.0f32),
            Just(-3.0f32),
            Just(3.0f32),
            Just(1e-40f32),
            Just(-1e30f32),
            Just(1e30f32)
        ],
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// Every level on random slices (every length, so every masked tail), against the
    /// reference; and a value's bits do not depend on where it sits in the slice.
    #[test]
    fn levels_match_reference_and_are_position_independent(
        xs in proptest::collection::vec(value(), 0..70),
        start in 0usize..20,
        act_i in 0usize..Activation::ALL.len(),
    ) {
        let act = Activation::ALL[act_i];
        for isa in LEVELS {
            if !isa.is_supported() {
                continue;
            }
            let mut got = xs.clone();
            apply_inplace_isa(isa, act, &mut got);
            check_level(isa, act, &xs, &got).map_err(TestCaseError::fail)?;
            let start = start.min(xs.len());
            let mut part = xs[start..].to_vec();
            apply_inplace_isa(isa, act, &mut part);
            for (j, p) in part.iter().enumerate() {
                prop_assert_eq!(p.to_bits(), got[start + j].to_bits(), "{:?} {:?} at {}", isa, act, start + j);
            }
        }
    }
}

#[test]
fn silu_level_is_the_silu_module() {
    // The SiLU of each level is `stairnet_ops::f32::silu`'s, bit for bit.
    let xs = sweep();
    for isa in LEVELS {
        if !isa.is_supported() {
            continue;
        }
        let mut a = xs.clone();
        apply_inplace_isa(isa, Activation::Silu, &mut a);
        let mut b = xs.clone();
        stairnet_ops::f32::silu::silu_inplace_isa(isa, &mut b);
        assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "{isa:?}");
    }
}
