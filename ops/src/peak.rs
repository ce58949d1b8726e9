//! The measured multiply-accumulate peak of this CPU, so that profiles can say how close a
//! layer runs to it.
//!
//! A register-only loop of independent FMA chains (enough to cover the FMA latency on every
//! x86 core with two FMA pipes), timed on the calling thread; the best of several short
//! rounds, so a preempted round does not count. It measures what the core sustains at its
//! current clock, not a data-sheet figure.

use crate::isa::Level;
use crate::Isa;
use std::time::Instant;

/// FMA chains per round: 12 covers a 4-cycle latency on two pipes with room to spare.
const CHAINS: usize = 12;
/// Loop trips per timed round (each trip issues `CHAINS` FMAs).
const TRIPS: usize = 20_000;
/// Timed rounds; the fastest counts.
const ROUNDS: usize = 15;

/// f32 multiply-accumulates per second (in units of 10^9) that one thread sustains with the
/// FMA instructions of `isa` (capped at what the CPU supports), or `None` below `Avx2` (no
/// FMA kernels there to compare with).
// Off x86-64 every arm returns early (no FMA round for other targets yet).
#[cfg_attr(not(target_arch = "x86_64"), allow(unreachable_code))]
pub fn f32_fma_gmacs(isa: Isa) -> Option<f64> {
    let isa = isa.intersect(Isa::detect());
    let (lanes, round): (usize, fn() -> f32) = match isa.level() {
        Level::Scalar | Level::Wide => return None,
        #[cfg(target_arch = "x86_64")]
        // SAFETY (both arms): Isa::detect() reported the round's features.
        Level::Avx2 => (8, || unsafe { x86::round_avx2() }),
        #[cfg(target_arch = "x86_64")]
        Level::Avx512 => (16, || unsafe { x86::round_avx512() }),
        #[cfg(not(target_arch = "x86_64"))]
        _ => return None,
    };
    let mut best = f64::INFINITY;
    let mut sink = 0.0f32;
    for _ in 0..ROUNDS {
        let t = Instant::now();
        sink += round();
        best = best.min(t.elapsed().as_secs_f64());
    }
    std::hint::black_box(sink);
    Some((CHAINS * TRIPS * lanes) as f64 / best / 1e9)
}

/// True when the AVX2 int8 kernels (not VNNI ones) run under the cap `isa` on this CPU.
fn runs_avx2_int8(isa: Isa) -> bool {
    let c = isa.intersect(Isa::detect());
    c.level() == Level::Avx2 && !c.has(crate::isa::Feature::AvxVnni)
}

/// int8 multiply-accumulates per second (10^9) that one thread sustains with the instruction
/// pair of the AVX2 int8 kernels: `vpmaddwd` (16 int16 products summed in pairs) and `vpaddd`,
/// 16 MACs per pair. `Some` only when `isa` (capped at the CPU) is at the AVX2 level without
/// AVX-VNNI: other machines run VNNI kernels, against which this would not be the peak.
pub fn i8_madd_gmacs(isa: Isa) -> Option<f64> {
    if !runs_avx2_int8(isa) {
        return None;
    }
    #[cfg(target_arch = "x86_64")]
    {
        let mut best = f64::INFINITY;
        let mut sink = 0i32;
        for _ in 0..ROUNDS {
            let t = Instant::now();
            // SAFETY: Isa::detect() reported AVX2.
            sink = sink.wrapping_add(unsafe { x86::round_madd_avx2() });
            best = best.min(t.elapsed().as_secs_f64());
        }
        std::hint::black_box(sink);
        Some((CHAINS * TRIPS * 16) as f64 / best / 1e9)
    }
    #[cfg(not(target_arch = "x86_64"))]
    None
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{CHAINS, TRIPS};
    use std::arch::x86_64::*;

    /// One round of `TRIPS x CHAINS` 8-lane FMAs; returns a lane of the sum so nothing is
    /// optimised away.
    ///
    /// # Safety
    /// The CPU supports AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn round_avx2() -> f32 {
        let a = _mm256_set1_ps(std::hint::black_box(0.999_9));
        let b = _mm256_set1_ps(std::hint::black_box(1e-7));
        let mut acc = [_mm256_setzero_ps(); CHAINS];
        for (i, x) in acc.iter_mut().enumerate() {
            *x = _mm256_set1_ps(i as f32);
        }
        for _ in 0..TRIPS {
            for x in acc.iter_mut() {
                *x = _mm256_fmadd_ps(*x, a, b);
            }
        }
        let mut s = _mm256_setzero_ps();
        for x in acc {
            s = _mm256_add_ps(s, x);
        }
        _mm256_cvtss_f32(s)
    }

    /// One round of `TRIPS x CHAINS` `vpmaddwd` + `vpaddd` pairs; returns a lane of the sum.
    ///
    /// # Safety
    /// The CPU supports AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn round_madd_avx2() -> i32 {
        let b = _mm256_set1_epi16(std::hint::black_box(-2));
        let mut acc = [_mm256_setzero_si256(); CHAINS];
        for (i, x) in acc.iter_mut().enumerate() {
            *x = _mm256_set1_epi32(i as i32);
        }
        for _ in 0..TRIPS {
            for x in acc.iter_mut() {
                // The sum feeds the next product, so nothing is loop-invariant.
                *x = _mm256_add_epi32(*x, _mm256_madd_epi16(*x, b));
            }
        }
        let mut s = _mm256_setzero_si256();
        for x in acc {
            s = _mm256_add_epi32(s, x);
        }
        _mm256_cvtsi256_si32(s)
    }

    /// [`round_avx2`] with 16-lane AVX-512 FMAs.
    ///
    /// # Safety
    /// The CPU supports AVX-512 F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn round_avx512() -> f32 {
        let a = _mm512_set1_ps(std::hint::black_box(0.999_9));
        let b = _mm512_set1_ps(std::hint::black_box(1e-7));
        let mut acc = [_mm512_setzero_ps(); CHAINS];
        for (i, x) in acc.iter_mut().enumerate() {
            *x = _mm512_set1_ps(i as f32);
        }
        for _ in 0..TRIPS {
            for x in acc.iter_mut() {
                *x = _mm512_fmadd_ps(*x, a, b);
            }
        }
        let mut s = _mm512_setzero_ps();
        for x in acc {
            s = _mm512_add_ps(s, x);
        }
        _mm512_reduce_add_ps(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peak_is_positive_where_there_are_fma_kernels() {
        assert_eq!(f32_fma_gmacs(Isa::Scalar), None);
        if Isa::detect() >= Isa::Avx2 {
            let g = f32_fma_gmacs(Isa::detect()).expect("an FMA level");
            // Any FMA core runs an 8-lane FMA in well under 4 ns (best of 15 rounds, so a
            // loaded test machine still has a fair round), and none runs a thousand per ns.
            assert!(g > 2.0 && g < 8000.0, "{g}");
        }
        match i8_madd_gmacs(Isa::detect()) {
            Some(g) => assert!(runs_avx2_int8(Isa::detect()) && g > 4.0 && g < 16000.0, "{g}"),
            None => assert!(!runs_avx2_int8(Isa::detect())),
        }
    }
}
