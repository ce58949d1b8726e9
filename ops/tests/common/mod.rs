//! Helpers shared by the kernel property tests: a seeded value generator, the f32 tolerance,
//! and the host-feature check that stops a detection bug from silently skipping variants.
#![allow(dead_code)]

use stairnet_ops::Isa;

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
