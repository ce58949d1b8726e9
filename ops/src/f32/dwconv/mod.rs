//! Depthwise 2-D convolution, NHWC: each channel convolved with its own `kh x kw` filter.
//!
//! # Variants
//! All kernels are listed in [`VARIANTS`]. The SIMD variants vectorise over channels (8 or 16
//! per register), with weights packed per channel group and zero-padded to whole groups:
//! `data[(g * kh * kw + t) * lanes + l]` holds tap `t` of channel `g * lanes + l`. They keep a
//! group's taps in registers while walking an output row, use unchecked taps for interior
//! pixels and bounds-checked taps on the border, have compile-time paths for 3x3 and 5x5 at
//! stride 1 and 2, and a generic path for any other `kh x kw` and stride.
//!
//! # Determinism
//! Every output element is `act((sum over in-bounds taps in (ky, kx) order) + bias) * scale`
//! (see [`dwconv`]); the AVX-512 and AVX2 variants start their FMA chains from the bias
//! instead (`act(bias + taps in (ky, kx) order)`, one add fewer per output), so they match the
//! unfused reference within its rounding bound, not bit for bit. Each variant does the same
//! operations whether the pixel is on the border or inside, so any split of the output rows
//! gives bit-identical results.

use crate::isa::Level;
use crate::{Activation, Isa, Pad4};
use std::ops::Range;

pub mod avx2;
pub mod avx512;
#[cfg(target_arch = "aarch64")]
mod neon;
pub mod scalar;
pub mod wide;

/// Descriptor of one depthwise kernel variant.
#[derive(Debug)]
pub struct DwVariant {
    /// Kernel name, e.g. `f32_dwconv_c16_avx512`.
    pub name: &'static str,
    /// Instruction set the kernel needs.
    pub isa: Isa,
    /// Channels per register (the channel group of the packed weights).
    pub lanes: usize,
    run: DwFn,
}

/// Signature of a variant's entry point.
///
/// # Safety
/// The caller guarantees what [`dwconv`] checks (shape, slice lengths, weights packed by this
/// variant with `w.c`, `w.kh`, `w.kw` matching the shape) and that the CPU supports the ISA.
type DwFn =
    unsafe fn(&DwShape, &[f32], &PackedDw, &[f32], Activation, Option<&[f32]>, &mut [f32], Range<usize>);

impl DwVariant {
    /// True when this CPU can run the variant.
    pub fn is_supported(&self) -> bool {
        self.isa.is_supported()
    }

    /// Packed length for `c` channels and `taps` taps.
    fn packed_len(&self, c: usize, taps: usize) -> usize {
        c.div_ceil(self.lanes) * self.lanes * taps
    }
}

/// All depthwise variants, reference first. Tests and benches iterate this list.
#[cfg(not(target_arch = "aarch64"))]
pub static VARIANTS: &[DwVariant] = &[scalar::VARIANT, wide::VARIANT, avx2::VARIANT, avx512::VARIANT];

/// All depthwise variants, reference first. Tests and benches iterate this list (the x86
/// entries stay listed, never supported here).
#[cfg(target_arch = "aarch64")]
pub static VARIANTS: &[DwVariant] =
    &[scalar::VARIANT, wide::VARIANT, avx2::VARIANT, avx512::VARIANT, neon::VARIANT];

/// The variant [`PackedDw::pack`] picks: by level, and at the `Wide` level the NEON kernel
/// where the set has NEON (aarch64).
fn default_variant(isa: Isa) -> &'static DwVariant {
    match isa.level() {
        #[cfg(target_arch = "aarch64")]
        Level::Wide if isa.has(crate::isa::Feature::Neon) => &VARIANTS[4],
        Level::Scalar => &VARIANTS[0],
        Level::Wide => &VARIANTS[1],
        Level::Avx2 => &VARIANTS[2],
        Level::Avx512 => &VARIANTS[3],
    }
}

/// Geometry of one depthwise convolution over one image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DwShape {
    /// Input rows.
    pub h: usize,
    /// Input columns.
    pub w: usize,
    /// Channels (input = output).
    pub c: usize,
    /// Kernel rows.
    pub kh: usize,
    /// Kernel columns.
    pub kw: usize,
    /// Vertical stride.
    pub sh: usize,
    /// Horizontal stride.
    pub sw: usize,
    /// Zero padding.
    pub pad: Pad4,
    /// Output rows.
    pub oh: usize,
    /// Output columns.
    pub ow: usize,
}

/// Depthwise weights packed for one variant: tap-major `data[(ky * kw + kx) * c + ch]` for the
/// scalar reference, channel-group-major (see the module docs) for the SIMD variants.
#[derive(Clone, Debug)]
pub struct PackedDw {
    /// Channels.
    pub(crate) c: usize,
    /// Kernel rows.
    pub(crate) kh: usize,
    /// Kernel columns.
    pub(crate) kw: usize,
    /// The ISA of the variant this buffer was packed for (informational: dispatch uses the
    /// variant recorded by the constructor).
    pub(crate) isa: Isa,
    /// Packed values.
    pub(crate) data: Vec<f32>,
    variant: &'static DwVariant,
}

impl PackedDw {
    /// Packs PyTorch `[c, 1, kh, kw]` weights (`w[(ch * kh + ky) * kw + kx]`) for the best
    /// variant of `isa` this CPU supports (`isa` is a cap).
    ///
    /// # Panics
    /// If `w.len() != c * kh * kw` (a planner bug).
    pub fn pack(isa: Isa, c: usize, kh: usize, kw: usize, w: &[f32]) -> PackedDw {
        let isa = isa.intersect(Isa::detect());
        PackedDw::pack_variant(default_variant(isa), c, kh, kw, w).expect("the default variant is supported")
    }

    /// Packs for one given variant, or `None` when this CPU cannot run it (tests, benches).
    ///
    /// # Panics
    /// If `w.len() != c * kh * kw`.
    pub fn pack_variant(
        v: &'static DwVariant,
        c: usize,
        kh: usize,
        kw: usize,
        w: &[f32],
    ) -> Option<PackedDw> {
        assert_eq!(w.len(), c * kh * kw, "PackedDw::pack: wrong length");
        if !v.is_supported() {
            return None;
        }
        let taps = kh * kw;
        let mut data = vec![0.0f32; v.packed_len(c, taps)];
        let l = v.lanes;
        for ch in 0..c {
            for t in 0..taps {
                // lanes == 1 gives the scalar layout t * c + ch.
                let (g, lane) = (ch / l, ch % l);
                let idx = if l == 1 { t * c + ch } else { (g * taps + t) * l + lane };
                data[idx] = w[ch * taps + t];
            }
        }
        Some(PackedDw { c, kh, kw, isa: v.isa, data, variant: v })
    }

    /// Bytes of the packed filters.
    pub fn bytes(&self) -> usize {
        4 * self.data.len()
    }

    /// The instruction-set level these weights were packed for.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// The variant whose layout this buffer holds.
    pub fn variant(&self) -> &'static DwVariant {
        self.variant
    }
}

/// Computes output rows `rows` of `act(dwconv(input) + bias) * scale[ch]` into `out`.
///
/// `input` is one NHWC image `h x w x c`; `out` holds exactly the requested rows
/// (`rows.len() * ow * c` values). Clamp activations are applied in registers before the store;
/// the others, and the optional per-channel multiplier `scale` (`c` values, applied last, as
/// squeeze-excitation scales a block's activated output), by the activation of the variant's
/// ISA level on each output row of a channel group just stored (in L1): [`Activation::apply`]
/// in the reference, the same bits as [`crate::f32::act::apply_inplace_isa`] at that level in
/// the others.
///
/// # Panics
/// On inconsistent lengths (planner bugs).
#[allow(clippy::too_many_arguments)] // the shape, the data, the epilogue and the rows
pub fn dwconv(
    s: &DwShape,
    input: &[f32],
    w: &PackedDw,
    bias: &[f32],
    act: Activation,
    scale: Option<&[f32]>,
    out: &mut [f32],
    rows: Range<usize>,
) {
    assert!(input.len() >= s.h * s.w * s.c, "dwconv: input too short");
    assert!(w.c == s.c && w.kh == s.kh && w.kw == s.kw, "dwconv: weights do not match shape");
    assert!(bias.len() >= s.c, "dwconv: bias too short");
    assert!(scale.is_none_or(|m| m.len() >= s.c), "dwconv: scale too short");
    assert!(rows.end <= s.oh && out.len() >= rows.len() * s.ow * s.c, "dwconv: out too short");
    assert!(s.sh > 0 && s.sw > 0, "dwconv: zero stride");
    // The output size must not read past the padded input (a planner bug otherwise).
    assert!(
        s.oh == 0 || (s.oh - 1) * s.sh + s.kh <= s.h + s.pad.top + s.pad.bottom,
        "dwconv: oh too large for h, pad and stride"
    );
    assert!(
        s.ow == 0 || (s.ow - 1) * s.sw + s.kw <= s.w + s.pad.left + s.pad.right,
        "dwconv: ow too large for w, pad and stride"
    );
    let v = w.variant;
    assert!(v.is_supported(), "dwconv: {} is not supported by this CPU", v.name);
    assert!(w.data.len() >= v.packed_len(w.c, w.kh * w.kw), "dwconv: packed data too short");
    // SAFETY: the asserts above establish every precondition of DwFn: shape and slices agree,
    // the weights have v's layout and length, and the CPU supports v.isa.
    unsafe { (v.run)(s, input, w, bias, act, scale, out, rows) }
}

/// Computes the same as [`dwconv`] with an explicit variant.
///
/// # Errors
/// [`crate::f32::gemm::VariantMismatch`] when `w` was packed for another variant.
#[allow(clippy::too_many_arguments)] // dwconv's arguments plus the variant
pub fn dwconv_variant(
    v: &'static DwVariant,
    s: &DwShape,
    input: &[f32],
    w: &PackedDw,
    bias: &[f32],
    act: Activation,
    scale: Option<&[f32]>,
    out: &mut [f32],
    rows: Range<usize>,
) -> Result<(), crate::f32::gemm::VariantMismatch> {
    if v.name != w.variant.name {
        return Err(crate::f32::gemm::VariantMismatch { expected: v.name, found: w.variant.name });
    }
    dwconv(s, input, w, bias, act, scale, out, rows);
    Ok(())
}

/// Output pixels `ox` whose taps are all inside the row: `[lo, hi)`.
fn interior_x(s: &DwShape) -> (usize, usize) {
    let lo = s.pad.left.div_ceil(s.sw).min(s.ow);
    let hi = if s.w + s.pad.left >= s.kw { ((s.w + s.pad.left - s.kw) / s.sw + 1).min(s.ow) } else { 0 };
    (lo, hi.max(lo))
}
