//! Dense (or grouped) 2-D convolution, NHWC, for the layers that are neither pointwise
//! nor depthwise (the 3-channel stem, MobileViT's 3x3 convolutions).
//!
//! # Variants
//! All kernels are listed in [`VARIANTS`]. The direct SIMD variants vectorise over output channels in
//! blocks of `block` channels (two registers), with weights packed per block:
//! `data[((blk * kh * kw + t) * cin_g + ci) * block + l]` for output channel `blk * block + l`
//! (zero past `cout`). For one kernel row, taps `(kx, ci)` are contiguous in both the NHWC input
//! and the packed weights, so the inner loop is one run of `kw * cin` broadcast-FMAs. Interior
//! pixels go several at a time (sharing each weight load); border pixels one at a time with
//! per-tap checks. Grouped convolutions (`groups > 1`) run a plain loop over the same layout.
//!
//! The `f32_conv_im2col_*` variants ([`im2col`]) instead copy a band of output rows' input
//! windows into a scratch matrix and run the f32 GEMM on it; they keep the reference's layout
//! in `data` (for the grouped fallback) plus a [`PackedB`] of it.
//!
//! # Choice of kernel
//! [`PackedConv::pack`] picks the kernel from the ISA cap (capped by the CPU), the reduction
//! length `k = cin_g * kh * kw` and `cout` ([`choose`]):
//!
//! - `Scalar`: the reference.
//! - `Wide`: always im2col + GEMM.
//! - `Avx2`: im2col + GEMM when `k >= 128`, else the direct `4px16c_avx2`.
//! - `Avx512`: im2col + GEMM when `k >= 128`, or when `k >= 64`, `cout > 16` and `cout` is not a
//!   multiple of 32; else the direct `4px16c_avx2` when `cout <= 16`, `4px32c_avx512` otherwise.
//!
//! Why (best of 40 interleaved runs on the shared 2-core Xeon, 3x3 on 32x32 maps unless said):
//! the direct AVX-512 kernel runs ~115-140 GFLOP/s when `cout` fills its 32-channel blocks and
//! `k` is small (3-channel stems; at `cin = 8, cout = 32` im2col is 1.4x slower, its copy costing
//! as much as the GEMM), but ~55-90 GFLOP/s with a half-empty last block (`cout = 16, 48, 80`)
//! or many border pixels (8x8 maps); im2col + GEMM runs ~130-150 GFLOP/s from `k ~ 128` on
//! (MobileViT-XS `conv_kxk` / `conv_fusion`, `k = 432..1440`: 1.9-2.6x the direct kernel).
//! At `cout <= 16` the AVX2 kernel (one 16-channel block) beats the AVX-512 one by ~1.3x
//! (MobileViT stem, 3 -> 16). The AVX2 direct kernel is flat at ~80 GFLOP/s; AVX2 im2col reaches
//! ~90-95 from `k ~ 128` (1.7x at 8x8 maps). The `wide` direct kernel (one pixel at a time) loses
//! to im2col + the `wide` GEMM on every measured shape, stems included (1.2-1.6x).
//!
//! Grouped convolutions (`groups > 1`, known only at run time) take the plain grouped loop
//! with either layout.
//!
//! # Determinism
//! Every output element is `act((sum over in-bounds taps in (ky, kx, ci) order) + bias)` with
//! the same operations on every path, so any split of the output rows is bit-identical (the
//! im2col path also adds `0 * w` for padding taps, the same for every split; see [`im2col`]).

use crate::f32::gemm::PackedB;
use crate::isa::Level;
use crate::{Activation, Isa, Pad4};
use std::ops::Range;

pub mod avx2;
pub mod avx512;
pub mod im2col;
pub mod scalar;
pub mod wide;

/// How a variant computes the convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    /// Its own kernel over the blocked layout.
    Direct,
    /// im2col + GEMM ([`im2col`]).
    Im2col,
}

/// Descriptor of one convolution kernel variant.
#[derive(Debug)]
pub struct ConvVariant {
    /// Kernel name, e.g. `f32_conv_4px32c_avx512`.
    pub name: &'static str,
    /// Instruction set the kernel needs.
    pub isa: Isa,
    /// Output channels per weight block (1 for the scalar layout).
    pub block: usize,
    kind: Kind,
    run: ConvFn,
}

/// Signature of a variant's entry point.
///
/// # Safety
/// The caller guarantees what [`conv2d`] checks (shape, slice lengths, weights packed by this
/// variant and matching the shape) and that the CPU supports the ISA.
type ConvFn = unsafe fn(&ConvShape, &[f32], &PackedConv, &[f32], Activation, &mut [f32], Range<usize>);

impl ConvVariant {
    /// True when this CPU can run the variant.
    pub fn is_supported(&self) -> bool {
        self.isa.is_supported()
    }

    /// True for the im2col + GEMM variants.
    pub fn is_im2col(&self) -> bool {
        self.kind == Kind::Im2col
    }

    fn packed_len(&self, cout: usize, per_out: usize) -> usize {
        cout.div_ceil(self.block) * self.block * per_out
    }
}

/// All convolution variants, reference first. Tests and benches iterate this list.
pub static VARIANTS: &[ConvVariant] = &[
    scalar::VARIANT,
    wide::VARIANT,
    avx2::VARIANT,
    avx512::VARIANT,
    im2col::VARIANT_WIDE,
    im2col::VARIANT_AVX2,
    im2col::VARIANT_AVX512,
];

/// The variant [`PackedConv::pack`] picks for `cout` output channels and `k = cin_g * kh * kw`
/// under `isa` (which the CPU must support); see "Choice of kernel" in the module docs.
pub fn choose(isa: Isa, cout: usize, k: usize) -> &'static ConvVariant {
    match isa.level() {
        Level::Scalar => &scalar::VARIANT,
        Level::Wide => &im2col::VARIANT_WIDE,
        Level::Avx2 if k >= 128 => &im2col::VARIANT_AVX2,
        Level::Avx2 => &avx2::VARIANT,
        Level::Avx512 if k >= 128 || (k >= 64 && !cout.is_multiple_of(32) && cout > 16) => {
            &im2col::VARIANT_AVX512
        }
        Level::Avx512 if cout <= 16 => &avx2::VARIANT,
        Level::Avx512 => &avx512::VARIANT,
    }
}

/// Geometry of one grouped convolution over one image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvShape {
    /// Input rows.
    pub h: usize,
    /// Input columns.
    pub w: usize,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Groups (`cin` and `cout` are multiples of it).
    pub groups: usize,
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

/// Convolution weights packed for one variant: `data[((ky * kw + kx) * cin_g + ci) * cout + co]`
/// (tap, input channel within the group, output channel) for the scalar reference and the
/// im2col variants (which also hold it packed for the GEMM), output channel blocks for the
/// direct SIMD variants (see the module docs).
#[derive(Clone, Debug)]
pub struct PackedConv {
    /// Output channels.
    pub(crate) cout: usize,
    /// Input channels per group.
    pub(crate) cin_g: usize,
    /// Kernel rows.
    pub(crate) kh: usize,
    /// Kernel columns.
    pub(crate) kw: usize,
    /// The ISA of the variant this buffer was packed for (informational: dispatch uses the
    /// variant recorded by the constructor).
    pub(crate) isa: Isa,
    /// Packed values. The im2col variants' `groups == 1` path runs from a second copy packed
    /// for the GEMM (private, about the same size again), built by the constructor, so changes
    /// to `data` after packing do not reach it.
    pub(crate) data: Vec<f32>,
    variant: &'static ConvVariant,
    /// `data` as a `[kh * kw * cin_g, cout]` GEMM operand (im2col variants only).
    gemm: Option<PackedB>,
    /// The same matrix cut into its `kh` kernel rows, `[kw * cin_g, cout]` each (im2col
    /// variants only), for the stride-1 path that reads the input rows in place.
    gemm_rows: Vec<PackedB>,
    /// The ISA level whose non-clamp activations [`conv2d`] applies after the direct kernels:
    /// the cap given to [`PackedConv::pack`] (capped by the CPU), which can be above the
    /// variant's (the AVX2 kernel serves `cout <= 16` under AVX-512), so that a convolution's
    /// SiLU has the bits of the other layers' (and of the pass the engine ran before).
    act_isa: Isa,
}

impl PackedConv {
    /// Packs PyTorch `[cout, cin_g, kh, kw]` weights for the kernel [`choose`] picks under
    /// `isa` (a cap: asking for more than the CPU has is not an error); see "Choice of kernel"
    /// in the module docs.
    ///
    /// # Panics
    /// If `w.len() != cout * cin_g * kh * kw` (a planner bug).
    pub fn pack(isa: Isa, cout: usize, cin_g: usize, kh: usize, kw: usize, w: &[f32]) -> PackedConv {
        let isa = isa.intersect(Isa::detect());
        let mut p = PackedConv::pack_variant(choose(isa, cout, cin_g * kh * kw), cout, cin_g, kh, kw, w)
            .expect("the default variant is supported");
        p.act_isa = isa;
        p
    }

    /// Packs for one given variant, or `None` when this CPU cannot run it (tests, benches).
    ///
    /// # Panics
    /// If `w.len() != cout * cin_g * kh * kw`.
    pub fn pack_variant(
        v: &'static ConvVariant,
        cout: usize,
        cin_g: usize,
        kh: usize,
        kw: usize,
        w: &[f32],
    ) -> Option<PackedConv> {
        assert_eq!(w.len(), cout * cin_g * kh * kw, "PackedConv::pack: wrong length");
        if !v.is_supported() {
            return None;
        }
        let per_out = cin_g * kh * kw;
        let mut data = vec![0.0f32; v.packed_len(cout, per_out)];
        for co in 0..cout {
            for ci in 0..cin_g {
                for t in 0..kh * kw {
                    data[weight_index(v.block, cout, cin_g, kh * kw, co, t, ci)] =
                        w[(co * cin_g + ci) * kh * kw + t];
                }
            }
        }
        let gemm = v.is_im2col().then(|| PackedB::pack(v.isa, per_out, cout, &data));
        let row = kw * cin_g * cout;
        let gemm_rows = if v.is_im2col() {
            (0..kh)
                .map(|ky| PackedB::pack(v.isa, kw * cin_g, cout, &data[ky * row..(ky + 1) * row]))
                .collect()
        } else {
            Vec::new()
        };
        Some(PackedConv {
            cout,
            cin_g,
            kh,
            kw,
            isa: v.isa,
            data,
            variant: v,
            gemm,
            gemm_rows,
            act_isa: v.isa,
        })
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
    pub fn variant(&self) -> &'static ConvVariant {
        self.variant
    }
}

/// Index of weight `(co, tap t, ci)` in the layout of a variant with output block `block`.
fn weight_index(
    block: usize,
    cout: usize,
    cin_g: usize,
    taps: usize,
    co: usize,
    t: usize,
    ci: usize,
) -> usize {
    if block == 1 {
        (t * cin_g + ci) * cout + co
    } else {
        (((co / block) * taps + t) * cin_g + ci) * block + co % block
    }
}

/// Plain-loop grouped convolution over any variant's layout (the SIMD variants' path for
/// `groups > 1`): the reference's loop with the layout's weight index.
fn grouped(
    s: &ConvShape,
    input: &[f32],
    w: &PackedConv,
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
    rows: Range<usize>,
) {
    let cin_g = s.cin / s.groups;
    let cout_g = s.cout / s.groups;
    let block = w.variant.block;
    for (ri, oy) in rows.enumerate() {
        for ox in 0..s.ow {
            for co in 0..s.cout {
                let g = co / cout_g;
                let mut acc = 0.0f32;
                for ky in 0..s.kh {
                    let iy = (oy * s.sh + ky) as isize - s.pad.top as isize;
                    if iy < 0 || iy >= s.h as isize {
                        continue;
                    }
                    for kx in 0..s.kw {
                        let ix = (ox * s.sw + kx) as isize - s.pad.left as isize;
                        if ix < 0 || ix >= s.w as isize {
                            continue;
                        }
                        let px = (iy as usize * s.w + ix as usize) * s.cin + g * cin_g;
                        let t = ky * s.kw + kx;
                        for ci in 0..cin_g {
                            let wi = weight_index(block, s.cout, cin_g, s.kh * s.kw, co, t, ci);
                            acc += input[px + ci] * w.data[wi];
                        }
                    }
                }
                out[(ri * s.ow + ox) * s.cout + co] = act.apply(acc + bias[co]);
            }
        }
    }
}

/// Output pixels `ox` whose taps are all inside the row: `[lo, hi)`.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn interior_x(s: &ConvShape) -> (usize, usize) {
    let lo = s.pad.left.div_ceil(s.sw).min(s.ow);
    let hi = if s.w + s.pad.left >= s.kw { ((s.w + s.pad.left - s.kw) / s.sw + 1).min(s.ow) } else { 0 };
    (lo, hi.max(lo))
}

/// Computes output rows `rows` of `act(conv(input) + bias)` into `out`
/// (`rows.len() * ow * cout` values); `input` is one NHWC image.
///
/// Clamp activations are applied in the kernels' registers. The others are fused into the
/// GEMM epilogue on the im2col path (ungrouped), and otherwise applied by
/// [`crate::f32::act::apply_inplace_isa`] at the level the weights were packed under, on the
/// rows this call computed, right after the kernel.
///
/// # Panics
/// On inconsistent lengths (planner bugs).
pub fn conv2d(
    s: &ConvShape,
    input: &[f32],
    w: &PackedConv,
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
    rows: Range<usize>,
) {
    assert!(
        s.groups > 0 && s.cin.is_multiple_of(s.groups) && s.cout.is_multiple_of(s.groups),
        "conv2d: bad groups"
    );
    assert!(input.len() >= s.h * s.w * s.cin, "conv2d: input too short");
    assert!(
        w.cout == s.cout && w.cin_g == s.cin / s.groups && w.kh == s.kh && w.kw == s.kw,
        "conv2d: weights do not match shape"
    );
    assert!(bias.len() >= s.cout, "conv2d: bias too short");
    assert!(rows.end <= s.oh && out.len() >= rows.len() * s.ow * s.cout, "conv2d: out too short");
    assert!(s.sh > 0 && s.sw > 0, "conv2d: zero stride");
    let v = w.variant;
    assert!(v.is_supported(), "conv2d: {} is not supported by this CPU", v.name);
    assert!(w.data.len() >= v.packed_len(w.cout, w.cin_g * w.kh * w.kw), "conv2d: packed data too short");
    assert!(
        !v.is_im2col() || w.gemm.as_ref().is_some_and(|b| b.k == w.cin_g * w.kh * w.kw && b.n == w.cout),
        "conv2d: im2col weights without their GEMM matrix"
    );
    let fused = act.is_clamp() || (v.is_im2col() && s.groups == 1);
    let kernel_act = if fused { act } else { Activation::None };
    let n = rows.len() * s.ow * s.cout;
    if s.groups > 1 {
        grouped(s, input, w, bias, kernel_act, out, rows);
    } else {
        // SAFETY: the asserts above establish every precondition of ConvFn (groups == 1 here):
        // shape and slices agree, the weights have v's layout and length, the CPU supports v.isa.
        unsafe { (v.run)(s, input, w, bias, kernel_act, out, rows) }
    }
    if !fused {
        crate::f32::act::apply_inplace_isa(w.act_isa, act, &mut out[..n]);
    }
}
