//! Pooling.
//!
//! [`global_avg_pool`] sums each channel in pixel order in f32 and multiplies by `1 / hw`;
//! every variant in [`VARIANTS`] does exactly that per lane, so all variants give bit-identical
//! results (no FMA, no reassociation).

use crate::Isa;

pub mod avx2;
pub mod avx512;
pub mod scalar;
pub mod wide;

/// Descriptor of one pooling kernel variant.
#[derive(Debug)]
pub struct PoolVariant {
    /// Kernel name, e.g. `f32_gavgpool_c64_avx512`.
    pub name: &'static str,
    /// Instruction set the kernel needs.
    pub isa: Isa,
    /// Channels per step.
    pub lanes: usize,
    run: PoolFn,
}

/// Signature of a variant's entry point.
///
/// # Safety
/// `input.len() >= hw * c`, `out.len() >= c`, and the CPU supports the variant's ISA.
type PoolFn = unsafe fn(usize, usize, &[f32], &mut [f32]);

impl PoolVariant {
    /// True when this CPU can run the variant.
    pub fn is_supported(&self) -> bool {
        self.isa.is_supported()
    }
}

/// All global-average-pool variants, reference first.
pub static VARIANTS: &[PoolVariant] = &[scalar::VARIANT, wide::VARIANT, avx2::VARIANT, avx512::VARIANT];

/// The fastest variant within the cap `isa` that this CPU supports.
pub fn best(isa: Isa) -> &'static PoolVariant {
    let cap = isa.intersect(Isa::detect());
    VARIANTS.iter().rev().find(|v| v.isa <= cap).unwrap_or(&VARIANTS[0])
}

/// Global average pooling of one NHWC image: `out[ch] = mean over pixels of input[.., ch]`,
/// with the best variant under the cap `isa`.
///
/// Sums in f32 in pixel order, then multiplies by `1 / hw` (as PyTorch's CPU mean does for
/// contiguous reductions up to rounding).
///
/// # Panics
/// If `input.len() < hw * c` or `out.len() < c` (planner bugs).
pub fn global_avg_pool(isa: Isa, hw: usize, c: usize, input: &[f32], out: &mut [f32]) {
    global_avg_pool_variant(best(isa), hw, c, input, out).expect("best() is supported");
}

/// [`global_avg_pool`] with an explicit variant; `None` (nothing written) when this CPU cannot
/// run it.
///
/// # Panics
/// If `input.len() < hw * c` or `out.len() < c` (planner bugs).
pub fn global_avg_pool_variant(
    v: &PoolVariant,
    hw: usize,
    c: usize,
    input: &[f32],
    out: &mut [f32],
) -> Option<()> {
    assert!(input.len() >= hw * c && out.len() >= c, "global_avg_pool: slice too short");
    if !v.is_supported() {
        return None;
    }
    // SAFETY: lengths asserted above; the CPU supports v.isa (checked above).
    unsafe { (v.run)(hw, c, input, out) };
    Some(())
}
