//! Element-wise activations fused into kernel epilogues.
//!
//! [`Activation::apply`] is the scalar reference of each activation (and what the `Scalar`
//! kernels use); the vectorised forms of the other ISA levels live in [`crate::f32::act`].
//! Kernels apply an activation in two stages: the clamp stage [`Activation::bounds`] inline
//! (`min`/`max` in registers), then, for the activations that are not a clamp
//! ([`Activation::is_clamp`] false; their clamp stage is the identity), the vector function of
//! their ISA level on the output block while it is still in cache.
//!
//! # Accuracy of [`Activation::apply`]
//! Measured by `ops/tests/act.rs` (`reference_accuracy_against_f64`, which asserts these
//! bounds) against `f64` evaluations of the definitions over a dense sweep: `[-20, 20]` in
//! steps of `1e-3`, magnitudes from `1e-40` to `f32::MAX` log-spaced by 1.1, 64 consecutive
//! floats from each of `±0.55, ±3, ±9, ±14, ±87, ±88, ±88.7, ±89, ±104`, subnormals, zeros and
//! infinities. Error in ulp of the `f64` value rounded to `f32` where that is normal, absolute
//! below:
//!
//! | activation | computed as | max error on the sweep |
//! |---|---|---|
//! | `None`, `Relu`, `Relu6` | exact | 0 |
//! | `Silu` | `x / (1 + expf(-x))` in `f32` (unchanged) | 2 ulp for `x >= -88.72`; below, `expf` overflows and the result is `-0` (exact value above `-4e-37`) |
//! | `HardSwish` | PyTorch's `f32` formula | 2 ulp for `|x| <= f32::MAX / 6`; beyond, `x * 6` overflows to `±inf` (as in PyTorch) |
//! | `HardSigmoid`, `HardSigmoidTf` | PyTorch's / TF's `f32` formula | 1 ulp |
//! | `Sigmoid`, `Tanh`, `Gelu`, `GeluTanh` | in `f64` ([`erfc64`] for GELU), rounded once | 0 ulp measured (bound asserted: 1); subnormal results within `7.1e-46` |
//!
//! The SIMD levels' accuracy against this reference is in [`crate::f32::act`].

/// An activation applied to each output element after bias (and before any residual add).
///
/// All variants propagate NaN (a NaN input gives a NaN output).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Activation {
    /// Identity.
    None,
    /// `max(x, 0)`.
    Relu,
    /// `min(max(x, 0), 6)`.
    Relu6,
    /// SiLU (swish) `x * sigmoid(x) = x / (1 + exp(-x))`; `-inf` gives `-0`, `+inf` gives `+inf`.
    Silu,
    /// PyTorch `hardswish`: `x * min(max(x + 3, 0), 6) / 6`, evaluated in `f32` in exactly that
    /// order (so bit-identical to PyTorch's CPU kernel, `-inf` giving NaN as there).
    HardSwish,
    /// PyTorch `hardsigmoid`: `min(max(x + 3, 0), 6) / 6` in `f32`, in that order.
    HardSigmoid,
    /// The TensorFlow / MoViNet hard sigmoid: `relu6(x + 3) * 0.16667` in `f32` with that
    /// literal (TF-Models `tf_utils.hard_sigmoid`), which differs from [`Activation::HardSigmoid`]
    /// by up to `2e-5` (at `x >= 3`: `1.00002` instead of `1`).
    HardSigmoidTf,
    /// Logistic sigmoid `1 / (1 + exp(-x))`.
    Sigmoid,
    /// Hyperbolic tangent.
    Tanh,
    /// GELU, exact form (PyTorch's default `approximate='none'`): `x * Φ(x) = x / 2 *
    /// erfc(-x / √2)`; `-inf` gives `-0` (the limit; PyTorch's formula gives NaN there).
    Gelu,
    /// GELU, tanh form (PyTorch `approximate='tanh'`): `x / 2 * (1 + tanh(√(2/π) (x + 0.044715
    /// x³)))`, computed as the equal `x * sigmoid(2 √(2/π) (x + 0.044715 x³))`; `-inf` gives `-0`.
    GeluTanh,
}

impl Activation {
    /// Every activation, clamps first (tests and benches iterate this list).
    pub const ALL: [Activation; 11] = [
        Activation::None,
        Activation::Relu,
        Activation::Relu6,
        Activation::Silu,
        Activation::HardSwish,
        Activation::HardSigmoid,
        Activation::HardSigmoidTf,
        Activation::Sigmoid,
        Activation::Tanh,
        Activation::Gelu,
        Activation::GeluTanh,
    ];

    /// True for the activations that are a clamp (`None`, `Relu`, `Relu6`): kernels apply them
    /// inline as `min(max(x, lo), hi)` with [`Activation::bounds`], and the integer kernels can
    /// apply them as a clamp of the quantized value. The others need the vector functions of
    /// [`crate::f32::act`] and have no integer form.
    pub fn is_clamp(self) -> bool {
        matches!(self, Activation::None | Activation::Relu | Activation::Relu6)
    }

    /// The clamp stage `(lo, hi)` of this activation: its bounds for a clamp, `(-inf, inf)`
    /// (the identity) for the others, which kernels apply after it (see [`Activation::is_clamp`]).
    pub fn bounds(self) -> (f32, f32) {
        match self {
            Activation::Relu => (0.0, f32::INFINITY),
            Activation::Relu6 => (0.0, 6.0),
            _ => (f32::NEG_INFINITY, f32::INFINITY),
        }
    }

    /// The clamp stage as an activation: `self` for a clamp, [`Activation::None`] for the
    /// others (for kernels that take clamps only, the rest applied after them).
    pub fn clamp_stage(self) -> Activation {
        if self.is_clamp() {
            self
        } else {
            Activation::None
        }
    }

    /// Applies the activation to one value (the scalar reference). NaN propagates. See the
    /// module docs for the accuracy.
    #[inline]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::None => x,
            // Written so that NaN stays NaN (f32::max would turn NaN into 0).
            Activation::Relu => {
                if x < 0.0 {
                    0.0
                } else {
                    x
                }
            }
            // f32::clamp keeps NaN and -0.0, like the comparisons above.
            Activation::Relu6 => x.clamp(0.0, 6.0),
            Activation::Silu => crate::f32::silu::silu(x),
            Activation::HardSwish => x * (x + 3.0).clamp(0.0, 6.0) / 6.0,
            Activation::HardSigmoid => (x + 3.0).clamp(0.0, 6.0) / 6.0,
            Activation::HardSigmoidTf => (x + 3.0).clamp(0.0, 6.0) * HARD_SIGMOID_TF,
            Activation::Sigmoid => (1.0 / (1.0 + (-(x as f64)).exp())) as f32,
            Activation::Tanh => (x as f64).tanh() as f32,
            Activation::Gelu => {
                if x == f32::NEG_INFINITY {
                    return -0.0;
                }
                let x = x as f64;
                (0.5 * x * erfc64(-x * std::f64::consts::FRAC_1_SQRT_2)) as f32
            }
            Activation::GeluTanh => {
                if x == f32::NEG_INFINITY {
                    return -0.0;
                }
                let x = x as f64;
                let u = GELU_TANH_K * (x + 0.044715 * x * x * x);
                (x / (1.0 + (-2.0 * u).exp())) as f32
            }
        }
    }
}

/// The literal of [`Activation::HardSigmoidTf`] (TF-Models writes `0.16667`, not `1 / 6`).
pub const HARD_SIGMOID_TF: f32 = 0.16667;

/// `√(2/π)`, the argument scale of [`Activation::GeluTanh`].
const GELU_TANH_K: f64 = 0.797_884_560_802_865_4;

/// `erfc(z)` in `f64`, relative error below `1e-13` for every `z` whose `erfc` is a normal
/// `f64` (tested against tabulated values): `1 - erf(z)` from the series `erf(z) = 2/√π
/// exp(-z²) Σ (2z²)^n z / (1·3···(2n+1))` (positive terms, no cancellation) for `|z| < 2.5`,
/// the continued fraction `erfc(z) = exp(-z²)/√π / (z + 1/2 / (z + 1 / (z + 3/2 / ...)))` above.
/// NaN propagates.
pub fn erfc64(z: f64) -> f64 {
    if z.is_nan() {
        return z;
    }
    if z < 0.0 {
        return 2.0 - erfc64(-z);
    }
    if z < 2.5 {
        return 1.0 - erf_series(z);
    }
    if z > 27.3 {
        // exp(-z^2) underflows f64.
        return 0.0;
    }
    let mut k = z;
    for n in (1..=80).rev() {
        k = z + (n as f64 * 0.5) / k;
    }
    (-z * z).exp() / (std::f64::consts::PI.sqrt() * k)
}

/// `erf(z)` for `0 <= z < 2.5` by the positive series of [`erfc64`].
fn erf_series(z: f64) -> f64 {
    let two_z2 = 2.0 * z * z;
    let (mut term, mut sum) = (z, z);
    let mut n = 0.0;
    while term > 1e-17 * sum {
        n += 1.0;
        term *= two_z2 / (2.0 * n + 1.0);
        sum += term;
    }
    std::f64::consts::FRAC_2_SQRT_PI * (-z * z).exp() * sum
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relu6_clamps_and_propagates_nan() {
        assert_eq!(Activation::Relu6.apply(-1.0), 0.0);
        assert_eq!(Activation::Relu6.apply(3.5), 3.5);
        assert_eq!(Activation::Relu6.apply(7.0), 6.0);
        assert!(Activation::Relu6.apply(f32::NAN).is_nan());
        assert!(Activation::Relu.apply(f32::NAN).is_nan());
        assert_eq!(Activation::Relu.apply(f32::INFINITY), f32::INFINITY);
    }

    #[test]
    fn every_activation_propagates_nan() {
        for a in Activation::ALL {
            assert!(a.apply(f32::NAN).is_nan(), "{a:?}");
        }
    }

    #[test]
    fn only_clamps_have_bounds() {
        for a in Activation::ALL {
            let clamp = matches!(a, Activation::None | Activation::Relu | Activation::Relu6);
            assert_eq!(a.is_clamp(), clamp, "{a:?}");
            if clamp {
                assert_eq!(a.clamp_stage(), a);
            } else {
                assert_eq!(a.bounds(), (f32::NEG_INFINITY, f32::INFINITY), "{a:?}");
                assert_eq!(a.clamp_stage(), Activation::None);
            }
        }
    }

    #[test]
    fn erfc64_matches_tabulated_values() {
        // erf / erfc to 16 digits (Abramowitz & Stegun table 7.1; erfc(10) from DLMF 7.12).
        let table = [
            (0.5, 0.479_500_122_186_953_5),
            (1.0, 0.157_299_207_050_285_13),
            (2.0, 4.677_734_981_047_266e-3),
            (2.5, 4.069_520_174_449_59e-4),
            (3.0, 2.209_049_699_858_544e-5),
            (4.0, 1.541_725_790_028_002e-8),
            (5.0, 1.537_459_794_428_035e-12),
            (10.0, 2.088_487_583_762_545e-45),
            (-1.0, 1.842_700_792_949_715),
        ];
        for (z, want) in table {
            let got = erfc64(z);
            assert!(((got - want) / want).abs() < 1e-13, "erfc({z}) = {got:e}, want {want:e}");
        }
        assert_eq!(erfc64(0.0), 1.0);
        assert_eq!(erfc64(f64::INFINITY), 0.0);
        assert_eq!(erfc64(f64::NEG_INFINITY), 2.0);
    }

    #[test]
    fn special_values() {
        use Activation::*;
        assert_eq!(Silu.apply(f32::NEG_INFINITY), 0.0);
        assert_eq!(Gelu.apply(f32::NEG_INFINITY), 0.0);
        assert_eq!(Gelu.apply(f32::INFINITY), f32::INFINITY);
        assert_eq!(GeluTanh.apply(f32::INFINITY), f32::INFINITY);
        assert_eq!(GeluTanh.apply(f32::NEG_INFINITY), 0.0);
        assert_eq!(Sigmoid.apply(f32::NEG_INFINITY), 0.0);
        assert_eq!(Sigmoid.apply(f32::INFINITY), 1.0);
        assert_eq!(Tanh.apply(f32::NEG_INFINITY), -1.0);
        assert_eq!(HardSigmoid.apply(10.0), 1.0);
        assert_eq!(HardSigmoidTf.apply(10.0), 6.0 * 0.16667);
        assert_eq!(HardSwish.apply(-4.0), -0.0);
        assert_eq!(HardSwish.apply(1.0), 1.0 * 4.0 / 6.0);
        assert!(HardSwish.apply(f32::NEG_INFINITY).is_nan());
        assert!((Gelu.apply(1.0) - 0.841_344_7).abs() < 1e-7);
        assert!((GeluTanh.apply(1.0) - 0.841_192).abs() < 1e-6);
    }
}
