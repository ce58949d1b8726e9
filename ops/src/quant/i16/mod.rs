//! 16x8 kernels (QUANTIZATION.md §4): int16 activations (symmetric, zero point 0), int8
//! symmetric per-channel weights, int64 bias and accumulation, requantisation with the int64
//! `MultiplyByQuantizedMultiplier` ([`Requant::apply_i64`], §2.3).
//!
//! Ops: [`qgemm16`] (pointwise convolutions and fully connected layers, with a fused int16
//! ADD), [`qdwconv16`] (depthwise), [`qconv16`] (dense convolution: the 3-channel stem),
//! [`qmean16`] (global average pool, TFLite MEAN), [`quantize_i16`] / [`dequantize_i16`].
//!
//! # Output rule
//! Every conv-like kernel computes, for output element `(i, j)`,
//! `y = requant.apply_i64(acc + bias[j], j)` with `acc = Σ a · w` exact (int64), then, when a
//! [`QAdd16`] is given, `y = add.params.apply(y, residual[i * ld + j])` (TFLite's int16 ADD,
//! see [`add16_reference`]). `requant.zp_out`, the ADD zero points must be 0 and every clamp
//! range must lie inside `[-32768, 32767]` (asserted), so `y` is the stored int16.
//!
//! # Variants
//! [`GEMM_VARIANTS`] and [`DW_VARIANTS`] list the kernels (reference first); [`qconv16`] runs
//! the GEMM kernel its weights were packed for on gathered patches; [`CONVERT_VARIANTS`] lists
//! the quantize/dequantize kernels. All fast variants are bit-identical to the references:
//! integer sums are exact, so the order of the additions does not matter.
//!
//! # Exactness of the int32 partial sums
//! The SIMD GEMM multiplies int16 activation pairs by int8 weights widened to int16 with
//! `vpmaddwd` / `vpdpwssd`: each 32-bit lane gets `a0 · w0 + a1 · w1`, at most
//! `2 · 32768 · 127 = 8_323_072` in magnitude for weights in `[-127, 127]` (the TFLite range)
//! and at most `2^23` for any int8 (the only case above the first bound is
//! `a0 = a1 = -32768, w0 = w1 = -128`, all positive). Lanes accumulate in int32 over
//! [`PAIRS_PER_BLOCK`] pairs (`256 · 8_323_072 = 2_130_706_432 < 2^31`) or, when a weight is
//! `-128`, [`PAIRS_PER_BLOCK_ANY_I8`] pairs (`255 · 2^23 < 2^31`), and are then widened into
//! int64 accumulators, so no partial sum can overflow (unit test `block_bounds`, and the
//! K = 2048 all-extreme test of `tests/quant16.rs` against an i128 reference). The depthwise
//! kernels accumulate single products (`|x · w| <= 2^22`) over at most 511 taps in int32
//! (`511 · 2^22 < 2^31`); a larger kernel runs the reference.
//!
//! # Requantisation in SIMD
//! `mbqm_i64(x, M, shift)` is `(x · M' + 2^(t − 1)) >> t` with `M' = reduced_multiplier(M) <=
//! 0x7FFF` and `t = 15 − shift`. The SIMD epilogue evaluates it in int64 lanes, which is exact
//! whenever `|x| < 2^47` (then `|x · M'| < 2^62`), `M >= 0` and `shift ∈ [-31, 14]` (so `t ∈ [1,
//! 46]`). A call whose requant has any channel outside that range, and any vector of outputs
//! with an `|x| >= 2^47` lane, is finished with the scalar reference instead, so the results
//! are identical for every input. (Real layers have `|acc| <= K · 2^22 <= 2^33` and biases far
//! below 2^47.)

use crate::f32::conv::ConvShape;
use crate::f32::dwconv::DwShape;
use crate::quant::{AddParams, QuantParams, Requant};
use crate::Isa;
use std::ops::Range;

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
mod mean;
mod scalar;

pub use mean::{qmean16, Mean16Params, MeanRule};

/// int16 activation pairs accumulated in int32 before widening, for weights in `[-127, 127]`.
pub const PAIRS_PER_BLOCK: usize = 256;
/// The same when some weight is `-128` (outside the TFLite weight range, still exact).
pub const PAIRS_PER_BLOCK_ANY_I8: usize = 255;
/// Depthwise taps accumulated in int32 (`511 · 2^22 < 2^31`); larger kernels run the reference.
pub const DW_MAX_TAPS: usize = 511;

/// Descriptor of one 16x8 kernel variant (GEMM, depthwise, or quantize/dequantize).
#[derive(Debug)]
pub struct Q16Variant {
    /// Kernel name, e.g. `qs16_qc8w_gemm_8x32_avx512vnni`.
    pub name: &'static str,
    /// Instruction-set level the kernel needs.
    pub isa: Isa,
    /// Also needs AVX-512 VNNI (`vpdpwssd`).
    pub vnni: bool,
    /// Rows of the register tile (GEMM; 1 otherwise).
    pub mr: usize,
    /// Columns of a weight panel (GEMM), channels per group (depthwise) or lanes (convert);
    /// 1 for the references.
    pub nr: usize,
    kernel: Kernel,
}

/// A variant's entry points.
#[derive(Debug, Clone, Copy)]
enum Kernel {
    Gemm(GemmFn),
    Dw(DwFn),
    Convert(QuantFn, DequantFn),
}

/// GEMM entry point.
///
/// # Safety
/// The caller guarantees what [`qgemm16`] checks and that the CPU supports the variant.
type GemmFn = unsafe fn(&GemmCall, &mut [i16], usize);

/// Depthwise entry point.
///
/// # Safety
/// The caller guarantees what [`qdwconv16`] checks and that the CPU supports the variant.
type DwFn = unsafe fn(&DwCall, &mut [i16]);

/// Quantize entry point (`x.len() == out.len()`).
///
/// # Safety
/// The CPU supports the variant.
type QuantFn = unsafe fn(&[f32], QuantParams, &mut [i16]);

/// Dequantize entry point (`x.len() == out.len()`).
///
/// # Safety
/// The CPU supports the variant.
type DequantFn = unsafe fn(&[i16], QuantParams, &mut [f32]);

impl Q16Variant {
    /// True when this CPU can run the variant.
    pub fn is_supported(&self) -> bool {
        self.requires().is_supported()
    }

    /// The feature set the variant needs: its level, plus AVX-512 VNNI where `vnni`.
    pub fn requires(&self) -> Isa {
        if self.vnni {
            self.isa.with(crate::isa::Feature::Avx512Vnni)
        } else {
            self.isa
        }
    }
}

/// GEMM variants, reference first (tests and benches iterate this list). `pack` takes the
/// last supported entry within the ISA cap, so the order is also the preference: the
/// `vpdpwssd` variant was not faster than `vpmaddwd + vpaddd` in our measurements (see
/// [`Q16Variant`] docs of the AVX-512 variants), so the plain AVX-512 kernel comes last.
/// There is no `wide` variant: under an `Isa::Wide` cap the reference runs.
pub static GEMM_VARIANTS: &[Q16Variant] = &[
    scalar::GEMM,
    #[cfg(target_arch = "x86_64")]
    avx2::GEMM,
    #[cfg(target_arch = "x86_64")]
    avx512::GEMM_VNNI,
    #[cfg(target_arch = "x86_64")]
    avx512::GEMM,
];

/// Depthwise variants, reference first; preference order as for [`GEMM_VARIANTS`].
pub static DW_VARIANTS: &[Q16Variant] = &[
    scalar::DW,
    #[cfg(target_arch = "x86_64")]
    avx2::DW,
    #[cfg(target_arch = "x86_64")]
    avx512::DW_VNNI,
    #[cfg(target_arch = "x86_64")]
    avx512::DW,
];

/// Quantize/dequantize variants, reference first.
pub static CONVERT_VARIANTS: &[Q16Variant] = &[
    scalar::CONVERT,
    #[cfg(target_arch = "x86_64")]
    avx2::CONVERT,
    #[cfg(target_arch = "x86_64")]
    avx512::CONVERT,
];

/// The best supported variant of `list` whose ISA is at most `isa` (the last such entry).
fn best(list: &'static [Q16Variant], isa: Isa) -> &'static Q16Variant {
    list.iter().rev().find(|v| v.requires() <= isa && v.is_supported()).unwrap_or(&list[0])
}

/// Looks a variant up by name in all lists.
pub fn variant_by_name(name: &str) -> Option<&'static Q16Variant> {
    GEMM_VARIANTS.iter().chain(DW_VARIANTS).chain(CONVERT_VARIANTS).find(|v| v.name == name)
}

// ---------------------------------------------------------------------------------------------
// GEMM

/// Int8 weights `[n, k]` packed for one GEMM variant.
///
/// The reference keeps the `[n, k]` int8 matrix. The SIMD variants hold int16 column panels of
/// `nr` columns: for pair `q = kk / 2`, panel `p` stores `w[p * nr + col][2q + e]` at
/// `((p * pairs + q) * nr + col) * 2 + e` (zero past `n` and `k`), so one panel row is the
/// `vpmaddwd` operand of `nr` columns.
#[derive(Clone, Debug)]
pub struct PackedQB16 {
    /// Reduction length.
    pub(crate) k: usize,
    /// Output columns.
    pub(crate) n: usize,
    /// Pairs accumulated in int32 before widening ([`PAIRS_PER_BLOCK`] or
    /// [`PAIRS_PER_BLOCK_ANY_I8`]).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    kb: usize,
    w8: Vec<i8>,
    w16: Vec<i16>,
    variant: &'static Q16Variant,
}

impl PackedQB16 {
    /// Packs PyTorch `[n, k]` weights (`w[j * k + kk]`) for the best GEMM variant of `isa`
    /// (a cap) that this CPU supports.
    ///
    /// # Panics
    /// If `w.len() != n * k`.
    pub fn pack(isa: Isa, n: usize, k: usize, w: &[i8]) -> PackedQB16 {
        PackedQB16::pack_variant(best(GEMM_VARIANTS, isa), n, k, w).expect("the best variant is supported")
    }

    /// Packs for one GEMM variant, or `None` when this CPU cannot run it or `v` is not a GEMM
    /// variant.
    ///
    /// # Panics
    /// If `w.len() != n * k`.
    pub fn pack_variant(v: &'static Q16Variant, n: usize, k: usize, w: &[i8]) -> Option<PackedQB16> {
        assert_eq!(w.len(), n * k, "PackedQB16::pack: wrong length");
        if !v.is_supported() || !matches!(v.kernel, Kernel::Gemm(_)) {
            return None;
        }
        let kb = if w.contains(&i8::MIN) { PAIRS_PER_BLOCK_ANY_I8 } else { PAIRS_PER_BLOCK };
        let (w8, w16) =
            if v.nr == 1 { (w.to_vec(), Vec::new()) } else { (Vec::new(), pack_panels(v.nr, n, k, w)) };
        Some(PackedQB16 { k, n, kb, w8, w16, variant: v })
    }

    /// Reduction length `k`.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Columns `n`.
    pub fn n(&self) -> usize {
        self.n
    }

    /// The variant whose layout this buffer holds.
    pub fn variant(&self) -> &'static Q16Variant {
        self.variant
    }
}

/// Panel layout of the SIMD variants (see [`PackedQB16`]).
fn pack_panels(nr: usize, n: usize, k: usize, w: &[i8]) -> Vec<i16> {
    let pairs = k.div_ceil(2);
    let panels = n.div_ceil(nr);
    let mut out = vec![0i16; panels * pairs * nr * 2];
    for j in 0..n {
        let (p, col) = (j / nr, j % nr);
        for kk in 0..k {
            out[((p * pairs + kk / 2) * nr + col) * 2 + kk % 2] = w[j * k + kk] as i16;
        }
    }
    out
}

/// Fused int16 ADD after the requantisation: `c = params.apply(y, residual[i * ld + j])`.
#[derive(Clone, Copy, Debug)]
pub struct QAdd16<'a> {
    /// The other addend, row-major with row stride `ld` (the same rows as `a` / `c`).
    pub residual: &'a [i16],
    /// Row stride of `residual`.
    pub ld: usize,
    /// ADD parameters: `AddParams::new(own_output, residual, output, 15, ..)`, i.e. input `a`
    /// is this layer's requantized output (its `conv_output_scale`), input `b` the residual;
    /// zero points 0.
    pub params: &'a AddParams,
}

/// TFLite's int16 ADD for one element (general-scale path, `reference_ops::Add` for int16
/// with `pot_scale = false`, i.e. `AddElementwise` with `left_shift = 15`).
///
/// TFLite evaluates it in int32: `|q| <= 2^15` shifted left by 15 is at most `2^30`, each
/// input multiplier is at most 1/2, so the sum of the scaled inputs fits int32 (add.cc says
/// the same). It is therefore exactly [`AddParams::apply`], which this function calls; it
/// exists to name the rule the 16x8 kernels fuse.
#[inline]
pub fn add16_reference(params: &AddParams, a: i16, b: i16) -> i16 {
    params.apply(a as i32, b as i32) as i16
}

/// Everything a GEMM kernel needs besides `c`.
pub(crate) struct GemmCall<'a> {
    pub m: usize,
    pub a: &'a [i16],
    pub lda: usize,
    pub b: &'a PackedQB16,
    pub bias: &'a [i64],
    pub rq: &'a Requant,
    pub add: Option<&'a QAdd16<'a>>,
    /// Every channel of `rq` is in the SIMD epilogue's exact range (module docs).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub fast_rq: bool,
}

/// True when every channel of `rq` can be requantized by the SIMD epilogue (module docs).
fn requant_fast(rq: &Requant) -> bool {
    rq.multiplier.iter().all(|&m| m >= 0) && rq.shift.iter().all(|&s| (-31..15).contains(&s))
}

fn check_requant(rq: &Requant, n: usize, what: &str) {
    assert!(
        rq.multiplier.len() == rq.shift.len() && (rq.multiplier.len() == 1 || rq.multiplier.len() >= n),
        "{what}: requant has {} multipliers for {n} channels",
        rq.multiplier.len()
    );
    assert_eq!(rq.zp_out, 0, "{what}: int16 outputs have zero point 0");
    assert!(
        -32768 <= rq.act_min && rq.act_min <= rq.act_max && rq.act_max <= 32767,
        "{what}: activation range outside int16"
    );
}

fn check_add(add: &QAdd16, m: usize, n: usize) {
    let p = add.params;
    assert!(p.zp_a == 0 && p.zp_b == 0 && p.zp_out == 0, "qgemm16: int16 ADD zero points must be 0");
    assert_eq!(p.left_shift, 15, "qgemm16: int16 ADD uses left_shift 15");
    assert!(p.mul_a.1 <= 0 && p.mul_b.1 <= 0, "qgemm16: ADD input multipliers must be below one");
    assert!(
        [p.mul_a.1, p.mul_b.1, p.mul_out.1].iter().all(|s| (-31..=30).contains(s)),
        "qgemm16: ADD shifts outside [-31, 30]"
    );
    assert!(
        -32768 <= p.act_min && p.act_min <= p.act_max && p.act_max <= 32767,
        "qgemm16: ADD activation range outside int16"
    );
    if m > 0 && n > 0 {
        assert!(add.ld >= n && add.residual.len() >= (m - 1) * add.ld + n, "qgemm16: residual too short");
    }
}

/// `c[i * ldc + j] = requant.apply_i64(Σ_k a[i * lda + k] · w[j][k] + bias[j], j)` for
/// `i < m`, `j < b.n`, then the optional fused ADD (module docs); accumulation is exact int64.
///
/// Single-threaded; split the rows of `a`, `c` (and the residual) across threads freely (the
/// result does not depend on the split). Reads and writes only the addressed elements.
///
/// # Panics
/// On slices too short for `m`, the strides and `b`'s shape, a requant with neither 1 nor
/// `b.n` channels, a nonzero output zero point, clamp ranges outside int16, or ADD parameters
/// that are not int16 ADD parameters (planner bugs).
#[allow(clippy::too_many_arguments)] // the BLAS-style argument list plus the quantized epilogue
pub fn qgemm16(
    m: usize,
    a: &[i16],
    lda: usize,
    b: &PackedQB16,
    c: &mut [i16],
    ldc: usize,
    bias: &[i64],
    requant: &Requant,
    add: Option<QAdd16>,
) {
    check_requant(requant, b.n, "qgemm16");
    if let Some(ad) = &add {
        check_add(ad, m, b.n);
    }
    if m == 0 || b.n == 0 {
        return;
    }
    assert!(lda >= b.k && a.len() >= (m - 1) * lda + b.k, "qgemm16: a too short");
    assert!(ldc >= b.n && c.len() >= (m - 1) * ldc + b.n, "qgemm16: c too short");
    assert!(bias.len() >= b.n, "qgemm16: bias too short");
    let v = b.variant;
    assert!(v.is_supported(), "qgemm16: {} is not supported by this CPU", v.name);
    let pairs = b.k.div_ceil(2);
    let Kernel::Gemm(run) = v.kernel else { unreachable!("PackedQB16 holds a GEMM variant") };
    if v.nr == 1 {
        assert!(b.w8.len() >= b.n * b.k, "qgemm16: packed data too short");
    } else {
        assert!(b.w16.len() >= b.n.div_ceil(v.nr) * pairs * v.nr * 2, "qgemm16: packed data too short");
    }
    let call =
        GemmCall { m, a, lda, b, bias, rq: requant, add: add.as_ref(), fast_rq: requant_fast(requant) };
    // SAFETY: the asserts above establish every precondition of GemmFn: a, c, bias and the
    // residual cover m rows of their strides and b's shape, b holds v's layout at full length,
    // the requant and ADD parameters are in range, and the CPU supports v.
    unsafe { run(&call, c, ldc) }
}

// ---------------------------------------------------------------------------------------------
// Depthwise

/// Depthwise int8 weights packed for one variant.
///
/// The reference keeps PyTorch order `w[ch * kh * kw + t]`. The SIMD variants store, for
/// channel group `g` of `nr` channels and tap `t`, one int32 per lane at `(g * taps + t) * nr
/// + l` holding the weight in its low 16 bits and 0 in the high 16 bits (zero past `c`): one
/// `vpmaddwd` with a sign-extended int16 input then yields the exact product per lane.
#[derive(Clone, Debug)]
pub struct PackedQDw16 {
    /// Channels.
    pub(crate) c: usize,
    /// Kernel rows.
    pub(crate) kh: usize,
    /// Kernel columns.
    pub(crate) kw: usize,
    w8: Vec<i8>,
    w32: Vec<i32>,
    variant: &'static Q16Variant,
}

impl PackedQDw16 {
    /// Packs PyTorch `[c, 1, kh, kw]` weights for the best depthwise variant of `isa` (a cap).
    ///
    /// # Panics
    /// If `w.len() != c * kh * kw`.
    pub fn pack(isa: Isa, c: usize, kh: usize, kw: usize, w: &[i8]) -> PackedQDw16 {
        PackedQDw16::pack_variant(best(DW_VARIANTS, isa), c, kh, kw, w)
            .expect("the best variant is supported")
    }

    /// Packs for one depthwise variant, or `None` when this CPU cannot run it or `v` is not a
    /// depthwise variant.
    ///
    /// # Panics
    /// If `w.len() != c * kh * kw`.
    pub fn pack_variant(
        v: &'static Q16Variant,
        c: usize,
        kh: usize,
        kw: usize,
        w: &[i8],
    ) -> Option<PackedQDw16> {
        assert_eq!(w.len(), c * kh * kw, "PackedQDw16::pack: wrong length");
        if !v.is_supported() || !matches!(v.kernel, Kernel::Dw(_)) {
            return None;
        }
        let taps = kh * kw;
        let mut w32 = Vec::new();
        if v.nr > 1 {
            let l = v.nr;
            w32 = vec![0i32; c.div_ceil(l) * taps * l];
            for ch in 0..c {
                for t in 0..taps {
                    w32[((ch / l) * taps + t) * l + ch % l] = (w[ch * taps + t] as i16 as u16) as i32;
                }
            }
        }
        Some(PackedQDw16 { c, kh, kw, w8: w.to_vec(), w32, variant: v })
    }

    /// The variant whose layout this buffer holds.
    pub fn variant(&self) -> &'static Q16Variant {
        self.variant
    }
}

/// Everything a depthwise kernel needs besides `out`.
pub(crate) struct DwCall<'a> {
    pub s: &'a DwShape,
    pub input: &'a [i16],
    pub w: &'a PackedQDw16,
    pub bias: &'a [i64],
    pub rq: &'a Requant,
    pub rows: Range<usize>,
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub fast_rq: bool,
}

/// Computes output rows `rows` of the depthwise convolution into `out` (`rows.len() * ow * c`
/// values, NHWC): `out = requant.apply_i64(Σ_taps x · w + bias[ch], ch)`; padded taps
/// contribute 0 (the int16 zero point).
///
/// # Panics
/// On inconsistent lengths or parameters (planner bugs; see [`qgemm16`]).
pub fn qdwconv16(
    s: &DwShape,
    input: &[i16],
    w: &PackedQDw16,
    bias: &[i64],
    requant: &Requant,
    out: &mut [i16],
    rows: Range<usize>,
) {
    check_requant(requant, s.c, "qdwconv16");
    assert!(input.len() >= s.h * s.w * s.c, "qdwconv16: input too short");
    assert!(w.c == s.c && w.kh == s.kh && w.kw == s.kw, "qdwconv16: weights do not match shape");
    assert!(bias.len() >= s.c, "qdwconv16: bias too short");
    assert!(rows.start <= rows.end, "qdwconv16: reversed rows");
    assert!(rows.end <= s.oh && out.len() >= rows.len() * s.ow * s.c, "qdwconv16: out too short");
    assert!(s.sh > 0 && s.sw > 0, "qdwconv16: zero stride");
    let v = w.variant;
    assert!(v.is_supported(), "qdwconv16: {} is not supported by this CPU", v.name);
    let taps = s.kh * s.kw;
    assert!(w.w8.len() >= s.c * taps, "qdwconv16: packed data too short");
    if v.nr > 1 {
        assert!(w.w32.len() >= s.c.div_ceil(v.nr) * taps * v.nr, "qdwconv16: packed data too short");
    }
    let Kernel::Dw(run) = v.kernel else { unreachable!("PackedQDw16 holds a depthwise variant") };
    let call = DwCall { s, input, w, bias, rq: requant, rows, fast_rq: requant_fast(requant) };
    if v.nr > 1 && taps > DW_MAX_TAPS {
        return scalar::dwconv(&call, out);
    }
    // SAFETY: the asserts above establish every precondition of DwFn (lengths, layout,
    // parameters, taps within the int32 bound) and the CPU supports v.
    unsafe { run(&call, out) }
}

// ---------------------------------------------------------------------------------------------
// Dense convolution

/// Dense convolution weights: the GEMM packing of the `[cout, kh * kw * cin_g]` matrix whose
/// reduction index is `(ky * kw + kx) * cin_g + ci` (the order of an NHWC patch).
#[derive(Clone, Debug)]
pub struct PackedQConv16 {
    /// Output channels.
    pub(crate) cout: usize,
    /// Input channels per group.
    pub(crate) cin_g: usize,
    /// Kernel rows.
    pub(crate) kh: usize,
    /// Kernel columns.
    pub(crate) kw: usize,
    gemm: PackedQB16,
}

impl PackedQConv16 {
    /// Packs PyTorch `[cout, cin_g, kh, kw]` weights for the best GEMM variant of `isa`.
    ///
    /// # Panics
    /// If `w.len() != cout * cin_g * kh * kw`.
    pub fn pack(isa: Isa, cout: usize, cin_g: usize, kh: usize, kw: usize, w: &[i8]) -> PackedQConv16 {
        PackedQConv16::pack_variant(best(GEMM_VARIANTS, isa), cout, cin_g, kh, kw, w)
            .expect("the best variant is supported")
    }

    /// Packs for one GEMM variant, or `None` when this CPU cannot run it.
    ///
    /// # Panics
    /// If `w.len() != cout * cin_g * kh * kw`.
    pub fn pack_variant(
        v: &'static Q16Variant,
        cout: usize,
        cin_g: usize,
        kh: usize,
        kw: usize,
        w: &[i8],
    ) -> Option<PackedQConv16> {
        assert_eq!(w.len(), cout * cin_g * kh * kw, "PackedQConv16::pack: wrong length");
        let taps = kh * kw;
        let k = taps * cin_g;
        let mut m = vec![0i8; cout * k];
        for co in 0..cout {
            for ci in 0..cin_g {
                for t in 0..taps {
                    m[co * k + t * cin_g + ci] = w[(co * cin_g + ci) * taps + t];
                }
            }
        }
        let gemm = PackedQB16::pack_variant(v, cout, k, &m)?;
        Some(PackedQConv16 { cout, cin_g, kh, kw, gemm })
    }

    /// The GEMM variant that runs this convolution.
    pub fn variant(&self) -> &'static Q16Variant {
        self.gemm.variant
    }

    /// Weight `(co, tap t, ci)` as packed (the `[cout, K]` matrix of the reference layout).
    pub(crate) fn weight(&self, co: usize, t: usize, ci: usize) -> i8 {
        let k = self.kh * self.kw * self.cin_g;
        if self.gemm.variant.nr == 1 {
            self.gemm.w8[co * k + t * self.cin_g + ci]
        } else {
            let kk = t * self.cin_g + ci;
            let nr = self.gemm.variant.nr;
            let pairs = k.div_ceil(2);
            self.gemm.w16[(((co / nr) * pairs + kk / 2) * nr + co % nr) * 2 + kk % 2] as i8
        }
    }
}

/// Patch buffer length of the fast convolution path (int16 values on the stack).
const PATCH: usize = 8192;

/// Computes output rows `rows` of the dense (or grouped) convolution into `out`
/// (`rows.len() * ow * cout`, NHWC): `out = requant.apply_i64(Σ x · w + bias[co], co)`, padded
/// taps contributing 0.
///
/// With `groups == 1`, `kh * kw * cin <= 8192` and a SIMD variant, it gathers the patches of
/// up to `8192 / K` output pixels into a stack buffer and runs the GEMM kernel on them;
/// otherwise it runs the plain reference loop.
///
/// # Panics
/// On inconsistent lengths or parameters (planner bugs).
pub fn qconv16(
    s: &ConvShape,
    input: &[i16],
    w: &PackedQConv16,
    bias: &[i64],
    requant: &Requant,
    out: &mut [i16],
    rows: Range<usize>,
) {
    check_requant(requant, s.cout, "qconv16");
    assert!(
        s.groups > 0 && s.cin.is_multiple_of(s.groups) && s.cout.is_multiple_of(s.groups),
        "qconv16: bad groups"
    );
    assert!(input.len() >= s.h * s.w * s.cin, "qconv16: input too short");
    assert!(
        w.cout == s.cout && w.cin_g == s.cin / s.groups && w.kh == s.kh && w.kw == s.kw,
        "qconv16: weights do not match shape"
    );
    assert!(bias.len() >= s.cout, "qconv16: bias too short");
    assert!(rows.start <= rows.end, "qconv16: reversed rows");
    assert!(rows.end <= s.oh && out.len() >= rows.len() * s.ow * s.cout, "qconv16: out too short");
    assert!(s.sh > 0 && s.sw > 0, "qconv16: zero stride");
    let k = s.kh * s.kw * s.cin;
    if s.groups > 1 || w.gemm.variant.nr == 1 || k > PATCH || k == 0 || s.cout == 0 {
        return scalar::conv(s, input, w, bias, requant, out, rows);
    }
    let chunk = (PATCH / k).min(s.ow.max(1));
    let mut patch = [0i16; PATCH];
    for (ri, oy) in rows.enumerate() {
        let mut ox0 = 0;
        while ox0 < s.ow {
            let np = chunk.min(s.ow - ox0);
            for p in 0..np {
                gather_patch(s, input, oy, ox0 + p, &mut patch[p * k..(p + 1) * k]);
            }
            let at = (ri * s.ow + ox0) * s.cout;
            qgemm16(np, &patch[..np * k], k, &w.gemm, &mut out[at..], s.cout, bias, requant, None);
            ox0 += np;
        }
    }
}

/// The NHWC patch of output pixel `(oy, ox)`: `dst[(ky * kw + kx) * cin + ci]`, 0 outside.
fn gather_patch(s: &ConvShape, input: &[i16], oy: usize, ox: usize, dst: &mut [i16]) {
    for ky in 0..s.kh {
        let iy = (oy * s.sh + ky) as isize - s.pad.top as isize;
        for kx in 0..s.kw {
            let ix = (ox * s.sw + kx) as isize - s.pad.left as isize;
            let d = &mut dst[(ky * s.kw + kx) * s.cin..(ky * s.kw + kx + 1) * s.cin];
            if iy < 0 || ix < 0 || iy as usize >= s.h || ix as usize >= s.w {
                d.fill(0);
            } else {
                let at = (iy as usize * s.w + ix as usize) * s.cin;
                d.copy_from_slice(&input[at..at + s.cin]);
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Quantize / dequantize

/// `out[i] = q.quantize(x[i], -32768, 32767)` (TFLite QUANTIZE to int16: half-away rounding of
/// `x / scale` in f64, NaN to the zero point), with the best supported variant.
///
/// # Panics
/// If the lengths differ.
pub fn quantize_i16(x: &[f32], q: QuantParams, out: &mut [i16]) {
    quantize_i16_variant(best(CONVERT_VARIANTS, Isa::detect()), x, q, out)
}

/// `out[i] = q.dequantize(x[i])` (`scale · (x − zp)` in f32), with the best supported variant.
///
/// # Panics
/// If the lengths differ.
pub fn dequantize_i16(x: &[i16], q: QuantParams, out: &mut [f32]) {
    dequantize_i16_variant(best(CONVERT_VARIANTS, Isa::detect()), x, q, out)
}

/// [`quantize_i16`] with an explicit variant from [`CONVERT_VARIANTS`].
///
/// # Panics
/// If the lengths differ, or `v` is not a supported convert variant.
pub fn quantize_i16_variant(v: &'static Q16Variant, x: &[f32], q: QuantParams, out: &mut [i16]) {
    assert_eq!(x.len(), out.len(), "quantize_i16: length mismatch");
    let Kernel::Convert(run, _) = v.kernel else {
        panic!("quantize_i16: {} is not a convert kernel", v.name)
    };
    assert!(v.is_supported(), "quantize_i16: {} is not supported by this CPU", v.name);
    // SAFETY: equal lengths (asserted) and the CPU supports v (asserted).
    unsafe { run(x, q, out) }
}

/// [`dequantize_i16`] with an explicit variant from [`CONVERT_VARIANTS`].
///
/// # Panics
/// If the lengths differ, or `v` is not a supported convert variant.
pub fn dequantize_i16_variant(v: &'static Q16Variant, x: &[i16], q: QuantParams, out: &mut [f32]) {
    assert_eq!(x.len(), out.len(), "dequantize_i16: length mismatch");
    let Kernel::Convert(_, run) = v.kernel else {
        panic!("dequantize_i16: {} is not a convert kernel", v.name)
    };
    assert!(v.is_supported(), "dequantize_i16: {} is not supported by this CPU", v.name);
    // SAFETY: equal lengths (asserted) and the CPU supports v (asserted).
    unsafe { run(x, q, out) }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The int32 partial sums of one block cannot overflow (module docs).
    #[test]
    fn block_bounds() {
        let pair_tflite = 2 * 32768i64 * 127;
        let pair_any = 2 * 32768i64 * 128;
        assert!(PAIRS_PER_BLOCK as i64 * pair_tflite <= i32::MAX as i64);
        assert!((PAIRS_PER_BLOCK as i64 + 1) * pair_any > i32::MAX as i64);
        assert!(PAIRS_PER_BLOCK_ANY_I8 as i64 * pair_any <= i32::MAX as i64);
        // Every pair sum lies in [-2 * 32767 * 128 - ..., 2^23]: check the extremes exactly.
        let mut lo = i64::MAX;
        let mut hi = i64::MIN;
        for a in [-32768i64, 32767] {
            for w in [-128i64, 127] {
                lo = lo.min(2 * a * w);
                hi = hi.max(2 * a * w);
            }
        }
        assert_eq!(hi, 1 << 23);
        assert!(lo * PAIRS_PER_BLOCK_ANY_I8 as i64 >= i32::MIN as i64);
        assert!(DW_MAX_TAPS as i64 * (1 << 22) <= i32::MAX as i64);
        assert!((DW_MAX_TAPS as i64 + 1) * (1 << 22) > i32::MAX as i64);
    }

    #[test]
    fn packs_pick_supported_variants() {
        let w = vec![1i8; 6];
        for isa in [Isa::Scalar, Isa::Wide, Isa::Avx2, Isa::Avx512] {
            assert!(PackedQB16::pack(isa, 2, 3, &w).variant().is_supported());
            assert!(PackedQDw16::pack(isa, 2, 1, 3, &w).variant().is_supported());
        }
        assert_eq!(PackedQB16::pack(Isa::Scalar, 2, 3, &w).variant().name, GEMM_VARIANTS[0].name);
        assert!(PackedQB16::pack_variant(&DW_VARIANTS[0], 2, 3, &w).is_none());
    }
}
