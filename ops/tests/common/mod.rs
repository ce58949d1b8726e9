//! Helpers shared by the kernel property tests: a seeded value generator, the f32 tolerance,
//! and the host-feature check that stops a detection bug from silently skipping variants.
#![allow(dead_code)]

use stairnet_ops::{Activation, Isa};

/// xorshift64*: deterministic values from a proptest-drawn seed, so that shrinking acts on the
/// shape and the seed rather than on megabytes of floats.
pub struct Rng(u64);

impl Rng {
    /// A generator for `seed` (0 is remapped).
    pub fn new(seed: u64) -> Rng {
        Rng(seed | 1)
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    /// Uniform in `[-1, 1)`.
    pub fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }

    /// One value of the test distribution: mostly small, some exact zeros, some large
    /// magnitudes (up to 1e3), some small integers (exact products).
    pub fn value(&mut self) -> f32 {
        match self.next_u64() % 16 {
            0 | 1 => 0.0,
            2 => self.unit() * 1000.0,
            3 => ((self.next_u64() % 9) as f32) - 4.0,
            _ => self.unit(),
        }
    }

    /// `len` values of the test distribution.
    pub fn values(&mut self, len: usize) -> Vec<f32> {
        (0..len).map(|_| self.value()).collect()
    }

    /// Uniform in `0..n`.
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

/// The f32 tolerance of a reduction of `terms` products whose absolute values sum to
/// `abs_sum` (bias and residual included): `(terms + 2) * EPSILON * abs_sum`, plus 1e-30 so
/// that exact zeros compare. Two evaluations of the same sum with different association or
/// FMA contraction each stay within `terms * EPSILON / 2 * abs_sum` of the exact value
/// (Higham, eq. 3.5), so this bound is the sum of both.
pub fn tolerance(terms: usize, abs_sum: f64) -> f64 {
    (terms as f64 + 2.0) * f32::EPSILON as f64 * abs_sum + 1e-30
}

/// Compares `got` with `want` element-wise (same NaN positions; infinities with equal sign).
pub fn close(got: f32, want: f32, tol: f64) -> bool {
    if want.is_nan() || got.is_nan() {
        return want.is_nan() && got.is_nan();
    }
    if want.is_infinite() || got.is_infinite() {
        return want == got;
    }
    ((got as f64) - (want as f64)).abs() <= tol
}

/// Asserts that the CPU-reported features and `Isa::detect()` agree, using the raw feature
/// macros rather than `Isa` itself: a detection bug would otherwise make every SIMD variant
/// "unsupported" and the property tests would pass having tested only the reference.
pub fn assert_detection_matches_cpu() {
    #[cfg(target_arch = "x86_64")]
    {
        let avx512 = std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512dq")
            && std::is_x86_feature_detected!("avx512vl")
            && std::is_x86_feature_detected!("fma");
        let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
        let expect = if avx512 {
            Isa::Avx512
        } else if avx2 {
            Isa::Avx2
        } else {
            Isa::Wide
        };
        assert_eq!(Isa::detect(), expect, "Isa::detect() disagrees with the CPU's feature flags");
    }
    #[cfg(target_arch = "aarch64")]
    {
        use stairnet_ops::isa::Feature;
        let raw = [
            (std::arch::is_aarch64_feature_detected!("neon"), Feature::Neon),
            (std::arch::is_aarch64_feature_detected!("dotprod"), Feature::Dotprod),
            (std::arch::is_aarch64_feature_detected!("i8mm"), Feature::I8mm),
        ];
        let d = Isa::detect();
        for (has, f) in raw {
            // dotprod and i8mm count only together with NEON (detection nests them).
            let want = has && (f == Feature::Neon || raw[0].0);
            assert_eq!(d.has(f), want, "Isa::detect() disagrees with the CPU about {}", f.name());
        }
        // CI runs the aarch64 tests under qemu with chosen CPUs: STAIRNET_EXPECT_ARM names the
        // features that CPU must show (`neon+dotprod+i8mm`, `neon`), so a qemu that ignores
        // QEMU_CPU fails here instead of silently testing fewer variants.
        if let Some(want) = std::env::var_os("STAIRNET_EXPECT_ARM") {
            let want = want.into_string().expect("STAIRNET_EXPECT_ARM is not UTF-8");
            let got: Vec<&str> = raw.iter().filter(|(_, f)| d.has(*f)).map(|(_, f)| f.name()).collect();
            assert_eq!(got.join("+"), want, "STAIRNET_EXPECT_ARM={want} but the CPU shows {got:?}");
        }
    }
    // CI of stairnet runs on AVX-512 machines: make "this host has AVX-512" an explicit
    // expectation there so a VM that hides it fails loudly instead of skipping.
    if std::env::var_os("STAIRNET_EXPECT_AVX512").is_some() {
        assert_eq!(Isa::detect(), Isa::Avx512, "STAIRNET_EXPECT_AVX512 is set but AVX-512 is not detected");
    }
}

/// Asserts that `ran` holds exactly the names of the variants this CPU supports.
pub fn assert_ran_all_supported(ran: &[&'static str], all: &[(&'static str, Isa)]) {
    let want: Vec<&str> = all.iter().filter(|(_, isa)| isa.is_supported()).map(|(n, _)| *n).collect();
    assert_eq!(ran, want.as_slice(), "variants run vs variants this CPU supports");
    for (name, isa) in all {
        if *isa <= Isa::detect() {
            assert!(ran.contains(name), "{name} is supported by this CPU but was not run");
        }
    }
}

/// How far the activation of a SIMD level may be from [`Activation::apply`] at `x` (`want =
/// act.apply(x)`); `0.0` where it must give the reference's bits (the clamps and hard-*, which
/// are the same `f32` operations at every level). Measured by `ops/tests/act.rs` over its dense
/// sweep (AVX2 and `wide`; AVX-512 runs the same operations but SiLU's), these bounds are
/// about 1.3x the worst case seen:
///
/// - SiLU: 4 eps relative (the bound of `stairnet_ops::f32::silu`), `1e-35` absolute; at `x <
///   -88` the `Wide` SiLU gives `x / (1 + e^88)` (`|x| * 6.1e-39`, a pre-existing trait of
///   `silu_wide` kept for bit-identical outputs) and AVX2 / AVX-512 `-5.3e-37`;
/// - Sigmoid: 3 eps relative (measured 1.7), `1e-38` absolute (measured `6.1e-39` at `x < -87`);
/// - Tanh: 2 eps relative (measured 1.0);
/// - GELU: 12 eps relative for `x >= -3` (measured 9.5), 160 eps below (measured 121: the
///   rounding of `z²` in `exp(-z²)`, on values under `0.004`), `2e-35` absolute;
/// - tanh GELU: 10 eps for `x >= -3` (measured 7.4), 128 eps below (measured 89), `1e-35`
///   absolute.
pub fn act_tolerance(act: Activation, x: f32, want: f32) -> f64 {
    let eps = f32::EPSILON as f64;
    let r = want.abs() as f64;
    match act {
        Activation::Silu => {
            (4.0 * eps * r).max(1e-35).max(if x < -88.0 { x.abs() as f64 * 6.1e-39 } else { 0.0 })
        }
        Activation::Sigmoid => (3.0 * eps * r).max(1e-38),
        Activation::Tanh => 2.0 * eps * r,
        Activation::Gelu => (if x >= -3.0 { 12.0 } else { 160.0 } * eps * r).max(2e-35),
        Activation::GeluTanh => (if x >= -3.0 { 10.0 } else { 128.0 } * eps * r).max(1e-35),
        _ => 0.0,
    }
}

/// The largest slope `|act'(x)|` of an activation (how much it can magnify an error of its
/// input): 1.5 for hard-swish (at `x = 3`), 1.13 for the GELUs, 1.1 for SiLU.
pub fn act_slope(act: Activation) -> f64 {
    match act {
        Activation::HardSwish => 1.5,
        Activation::Gelu | Activation::GeluTanh => 1.13,
        Activation::Silu => 1.1,
        Activation::HardSigmoid | Activation::HardSigmoidTf => 0.17,
        Activation::Sigmoid => 0.25,
        _ => 1.0,
    }
}

/// A bound on how far [`Activation::apply`] itself is from the exact function at `x` (`want =
/// act.apply(x)`), from its roundings (see `stairnet_ops::act`): a kernel's output and the
/// reference's, computed from inputs a little apart, can each be that far from the exact
/// values, on top of the slope times the inputs' distance. Hard-sigmoid rounds `x + 3` (half
/// an ulp of `|x| + 3`, scaled by `1/6`), hard-swish also its product with `x`.
pub fn act_rounding(act: Activation, x: f32, want: f32) -> f64 {
    let eps = f32::EPSILON as f64;
    let (x, w) = (x.abs() as f64, want.abs() as f64);
    match act {
        Activation::None | Activation::Relu | Activation::Relu6 => 0.0,
        Activation::HardSigmoid | Activation::HardSigmoidTf => 0.5 * eps * (x + 3.0) * 0.17 + eps * w,
        Activation::HardSwish => 0.5 * eps * (x + 3.0) * x * 0.17 + 1.5 * eps * w,
        Activation::Silu => 2.0 * eps * w + 1e-38,
        _ => eps * w + 1e-38,
    }
}
