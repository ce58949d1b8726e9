//! `C = act(A · B + bias + residual)`: the matrix product behind pointwise convolutions
//! and dense layers.
//!
//! `A` is row-major `m x k` (an NHWC activation with `k` channels, batch and pixels folded
//! into `m`), `B` is a weight matrix packed once at load time into [`PackedB`], `C` is
//! row-major `m x n`. The epilogue is fused: bias, then residual, then the activation, then
//! the optional per-column multiplier (see [`Epilogue`]). Clamp activations are applied in
//! registers; the others (and the multiplier) by the activation of the variant's ISA level
//! ([`crate::f32::act`]) on each register tile just stored, while it is in L1.
//!
//! # Variants
//! Every kernel is listed in [`VARIANTS`]. The SIMD variants share one driver
//! (five-loop nest in the style of matrixmultiply / BLIS, without packing `A`):
//!
//! ```text
//! for jc in 0..n step NC            // B block of KC x NC stays in L1
//!   for pc in 0..k step KC          // K blocking; partial sums go through C
//!     for ic in 0..m step MR        // MR rows of A (MR x KC, ~24 KiB) stay in L1
//!       for jr in jc..jc+NC step NR // one register tile: MR x NR accumulators
//! ```
//!
//! `B` is packed in column panels of `NR` columns (row `p` of a panel is `NR` contiguous
//! values); the last panel is `NR / 2` wide when at most `NR / 2` columns remain (so
//! `n = 16` or `n = 144` do not waste half an AVX-512 panel) and zero-padded otherwise.
//!
//! # Determinism
//! Each output element is computed by the same sequence of operations (one fused or unfused
//! multiply-add chain over `k` in order, split at the same `KC` boundaries, then `+ bias`,
//! `+ residual`, clamp), whatever tile or edge path covers it. Results are therefore
//! bit-identical however the caller splits the rows of `A`/`C` into chunks.

use crate::isa::Level;
use crate::{Activation, Isa};
use std::marker::PhantomData;
use std::sync::atomic::{AtomicU64, Ordering};

pub mod avx2;
pub mod avx512;
#[cfg(target_arch = "aarch64")]
mod neon;
pub mod scalar;
pub mod wide;

/// Descriptor of one GEMM kernel variant: its name, the ISA it needs and its tile.
#[derive(Debug)]
pub struct GemmVariant {
    /// Kernel name as used in logs and bench ids, e.g. `f32_gemm_12x32_avx512`.
    pub name: &'static str,
    /// Instruction set the kernel needs.
    pub isa: Isa,
    /// Rows of the register tile.
    pub mr: usize,
    /// Columns of the register tile (= panel width of the packed B).
    pub nr: usize,
    /// K block length (partial sums are stored to C between blocks).
    pub kc: usize,
    /// f32 lanes of one SIMD register (1 for scalar).
    pub lanes: usize,
    /// Packs a row-major `k x n` matrix into this variant's layout.
    pack: fn(usize, usize, &[f32]) -> Vec<f32>,
    /// Minimum packed length for `(k, n)`.
    packed_len: fn(usize, usize) -> usize,
    /// The kernel; see [`gemm`] for the preconditions it relies on.
    run: GemmFn,
}

/// Signature of a variant's entry point: compute `region` of the product `call`.
///
/// # Safety
/// The caller guarantees what [`gemm`] checks for the whole product (slices long enough for
/// `call.m`, the strides and the shape of `b`; `call.c` valid for `call.m` rows of `call.ldc`
/// values); `b.data` at least `packed_len(b.k, b.n)` long in this variant's layout; the CPU
/// supports the variant's ISA; `region` lies inside the product, its first column on a panel
/// boundary and its last at a panel boundary or `n`; and no other thread accesses the
/// elements of `C` in `region` meanwhile.
type GemmFn = unsafe fn(&Call, Region);

/// One product as its caller passed it, `C` as a raw pointer so that disjoint regions of it
/// can be computed at the same time (see [`GemmSplit`]).
struct Call<'a> {
    m: usize,
    a: &'a [f32],
    lda: usize,
    b: &'a PackedB,
    c: *mut f32,
    ldc: usize,
    epi: Epilogue<'a>,
    /// [`gemm_accumulate`]'s "start from the values in `C`".
    acc: bool,
}

/// The rows `r0..r1` and columns `j0..j1` of a product that one variant call computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Region {
    r0: usize,
    r1: usize,
    j0: usize,
    j1: usize,
}

impl GemmVariant {
    /// True when this CPU can run the variant.
    pub fn is_supported(&self) -> bool {
        self.isa.is_supported()
    }
}

/// All GEMM variants, reference first. Tests and benches iterate this list.
#[cfg(not(target_arch = "aarch64"))]
pub static VARIANTS: &[GemmVariant] =
    &[scalar::VARIANT, wide::VARIANT, avx2::VARIANT_6X16, avx512::VARIANT_8X32, avx512::VARIANT_12X32];

/// All GEMM variants, reference first. Tests and benches iterate this list (the x86 entries
/// stay listed, never supported here, so that their names are known everywhere).
#[cfg(target_arch = "aarch64")]
pub static VARIANTS: &[GemmVariant] = &[
    scalar::VARIANT,
    wide::VARIANT,
    avx2::VARIANT_6X16,
    avx512::VARIANT_8X32,
    avx512::VARIANT_12X32,
    neon::VARIANT,
];

/// The variant [`PackedB::pack`] picks for each ISA level (the fastest measured one); at the
/// `Wide` level, the NEON tile where the set has NEON (aarch64).
fn default_variant(isa: Isa) -> &'static GemmVariant {
    match isa.level() {
        #[cfg(target_arch = "aarch64")]
        Level::Wide if isa.has(crate::isa::Feature::Neon) => &VARIANTS[5],
        Level::Scalar => &VARIANTS[0],
        Level::Wide => &VARIANTS[1],
        Level::Avx2 => &VARIANTS[2],
        Level::Avx512 => &VARIANTS[4],
    }
}

/// Looks a variant up by its name.
pub fn variant_by_name(name: &str) -> Option<&'static GemmVariant> {
    VARIANTS.iter().find(|v| v.name == name)
}

/// A `k x n` weight matrix packed for one kernel variant.
#[derive(Debug)]
pub struct PackedB {
    /// Reduction length.
    pub(crate) k: usize,
    /// Output columns.
    pub(crate) n: usize,
    /// The ISA of the variant this buffer was packed for (informational: dispatch uses the
    /// variant recorded by the constructor, so this field cannot select a wrong layout).
    pub(crate) isa: Isa,
    /// Packed values; the layout is private to the variant (it starts `offset()` values in,
    /// at a 64-byte boundary, so that panel rows do not straddle cache lines).
    pub(crate) data: Vec<f32>,
    variant: &'static GemmVariant,
    off: usize,
}

impl Clone for PackedB {
    /// Clones into a freshly aligned buffer.
    fn clone(&self) -> PackedB {
        let (data, off) = aligned_copy(self.packed());
        PackedB { k: self.k, n: self.n, isa: self.isa, data, variant: self.variant, off }
    }
}

/// Copies `src` into a new vector whose element `off` is 64-byte aligned; returns `(vec, off)`.
fn aligned_copy(src: &[f32]) -> (Vec<f32>, usize) {
    let mut v: Vec<f32> = Vec::with_capacity(src.len() + 16);
    let misalign = (v.as_ptr() as usize / 4) % 16;
    let off = (16 - misalign) % 16;
    v.resize(off, 0.0);
    v.extend_from_slice(src);
    (v, off)
}

impl PackedB {
    /// Packs the row-major `k x n` matrix `b` (`b[kk * n + j]`) for the best variant of `isa`
    /// that this CPU supports (`isa` is a cap: asking for more than the CPU has is not an error).
    ///
    /// # Panics
    /// If `b.len() != k * n` (a planner bug, never user input).
    pub fn pack(isa: Isa, k: usize, n: usize, b: &[f32]) -> PackedB {
        let isa = isa.intersect(Isa::detect());
        PackedB::pack_variant(default_variant(isa), k, n, b).expect("the default variant is supported")
    }

    /// Packs for one given variant, or `None` when this CPU cannot run it (tests, benches).
    ///
    /// # Panics
    /// If `b.len() != k * n`.
    pub fn pack_variant(v: &'static GemmVariant, k: usize, n: usize, b: &[f32]) -> Option<PackedB> {
        assert_eq!(b.len(), k * n, "PackedB::pack: b has the wrong length");
        if !v.is_supported() {
            return None;
        }
        let (data, off) = aligned_copy(&(v.pack)(k, n, b));
        Some(PackedB { k, n, isa: v.isa, data, variant: v, off })
    }

    /// Packs from an `n x k` row-major matrix (PyTorch `[out, in]` layout), transposing.
    pub fn pack_nk(isa: Isa, n: usize, k: usize, w: &[f32]) -> PackedB {
        assert_eq!(w.len(), k * n, "PackedB::pack_nk: w has the wrong length");
        PackedB::pack(isa, k, n, &transpose_nk(n, k, w))
    }

    /// Reduction length `k`.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Columns `n`.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Bytes of the packed panels (alignment padding not counted).
    pub fn bytes(&self) -> usize {
        4 * (self.data.len() - self.offset())
    }

    /// The variant whose layout this buffer holds and whose kernel [`gemm`] will run.
    pub fn variant(&self) -> &'static GemmVariant {
        self.variant
    }

    /// Index in `data` where the packed layout starts (leading values are alignment padding).
    pub fn offset(&self) -> usize {
        self.off
    }

    /// The packed layout, without the alignment padding.
    fn packed(&self) -> &[f32] {
        &self.data[self.off.min(self.data.len())..]
    }
}

/// `w` (`n x k`) to `k x n`.
fn transpose_nk(n: usize, k: usize, w: &[f32]) -> Vec<f32> {
    let mut b = vec![0.0f32; k * n];
    for j in 0..n {
        for kk in 0..k {
            b[kk * n + j] = w[j * k + kk];
        }
    }
    b
}

/// The fused epilogue of a GEMM: `c = act(acc + bias[j] + residual[i, j]) * scale[j]`.
///
/// The multiplier comes last because it is what squeeze-excitation does: it scales each
/// channel of a block's activated output (`x * se(x)` with `x = act(conv(..))`), so it cannot
/// be folded into the bias or the weights before the activation.
#[derive(Clone, Copy, Debug)]
pub struct Epilogue<'a> {
    /// Per-column bias of length `n`, or none.
    pub bias: Option<&'a [f32]>,
    /// Row-major `m x n` matrix added after the bias, with row stride `ldr`.
    pub residual: Option<(&'a [f32], usize)>,
    /// Activation applied after bias and residual: [`Activation::apply`] in the reference, the
    /// activation of the variant's ISA level in the others (the same bits as
    /// [`crate::f32::act::apply_inplace_isa`] at that level).
    pub act: Activation,
    /// Per-column multiplier of length `n` applied after the activation, or none.
    pub scale: Option<&'a [f32]>,
}

impl Epilogue<'_> {
    /// No bias, no residual, identity activation, no multiplier.
    pub const fn none() -> Epilogue<'static> {
        Epilogue { bias: None, residual: None, act: Activation::None, scale: None }
    }
}

/// Computes `c[i*ldc + j] = act(sum_k a[i*lda + k] * B[k, j] + bias[j] + res[i*ldr + j]) *
/// scale[j]` for `i < m`, `j < b.n`, with the kernel `b` was packed for.
///
/// Single-threaded; split rows across threads by passing disjoint row blocks of `a`, `c`
/// and the residual (the result does not depend on the split). Rows of `a` may overlap
/// (`lda < k`: the 3x3 convolutions read their input rows as such a matrix).
///
/// # Panics
/// If a slice is too short for `m`, the strides and `b`'s shape (planner bugs), or if `b.data`
/// was shortened after packing.
pub fn gemm(m: usize, a: &[f32], lda: usize, b: &PackedB, c: &mut [f32], ldc: usize, epi: &Epilogue) {
    run_checked(m, a, lda, b, c, ldc, epi, false)
}

/// [`gemm`] continuing from the values in `c`: `c = act(c + A · B + bias + residual) * scale`. The multiply-add chain of each element goes on from `c` exactly as if the products
/// were appended to the previous call's `k` (no other rounding), so splitting a reduction into
/// consecutive calls, the epilogue on the last, gives the bits of one call.
///
/// # Panics
/// As [`gemm`].
pub fn gemm_accumulate(
    m: usize,
    a: &[f32],
    lda: usize,
    b: &PackedB,
    c: &mut [f32],
    ldc: usize,
    epi: &Epilogue,
) {
    run_checked(m, a, lda, b, c, ldc, epi, true)
}

#[allow(clippy::too_many_arguments)] // gemm's arguments plus the accumulate flag
fn run_checked(
    m: usize,
    a: &[f32],
    lda: usize,
    b: &PackedB,
    c: &mut [f32],
    ldc: usize,
    epi: &Epilogue,
    acc: bool,
) {
    check_call(m, a, lda, b, c, ldc, epi);
    let v = b.variant;
    let call = Call { m, a, lda, b, c: c.as_mut_ptr(), ldc, epi: *epi, acc };
    // SAFETY: check_call proved that a, c, bias and residual cover m rows of the given strides
    // and b's k x n shape, that the CPU supports v.isa and that b.data holds v's layout; the
    // region is the whole product, and `c` is borrowed mutably for the call.
    unsafe { (v.run)(&call, Region { r0: 0, r1: m, j0: 0, j1: b.n }) }
}

/// [`check_args`] plus the variant checks every entry point makes.
fn check_call(m: usize, a: &[f32], lda: usize, b: &PackedB, c: &[f32], ldc: usize, epi: &Epilogue) {
    check_args(m, a, lda, b, c, ldc, epi);
    let v = b.variant;
    // Cheap (a cached load): keeps the ISA guarantee local instead of trusting the constructor.
    assert!(v.is_supported(), "gemm: {} is not supported by this CPU", v.name);
    assert!(b.packed().len() >= (v.packed_len)(b.k, b.n), "gemm: packed data too short for {}", v.name);
}

/// A product cut into `parts` disjoint pieces of about equal work that threads compute
/// concurrently, [`GemmSplit::run`] once per part; the product is complete when every part has
/// run. Pieces follow `B`'s column panels (a thread streams only its share of the weights, the
/// point for few-row products such as a 7x7 layer's 49 rows against 1.6 MB of weights), and a
/// panel is shared by two parts row-wise where an even split falls inside it.
///
/// Every element is computed by the same operations as in [`gemm`], so the result has the same
/// bits for any number of parts.
pub struct GemmSplit<'a> {
    call: Call<'a>,
    parts: usize,
    /// Bit `p` is set once part `p` has been claimed (parts never run twice).
    claimed: AtomicU64,
    _c: PhantomData<&'a mut [f32]>,
}

// SAFETY: the shared state is read-only but for `claimed` (atomic) and `C`, which `run` writes
// only in the regions of a part it has claimed exclusively; parts' regions are disjoint.
unsafe impl Sync for GemmSplit<'_> {}

impl<'a> GemmSplit<'a> {
    /// Most parts a product can be cut into.
    pub const MAX_PARTS: usize = 64;

    /// The product of [`gemm`] cut into `parts` pieces (clamped to `1..=MAX_PARTS`).
    ///
    /// # Panics
    /// As [`gemm`].
    #[allow(clippy::too_many_arguments)] // gemm's arguments plus the part count
    pub fn new(
        parts: usize,
        m: usize,
        a: &'a [f32],
        lda: usize,
        b: &'a PackedB,
        c: &'a mut [f32],
        ldc: usize,
        epi: &Epilogue<'a>,
    ) -> GemmSplit<'a> {
        check_call(m, a, lda, b, c, ldc, epi);
        GemmSplit {
            call: Call { m, a, lda, b, c: c.as_mut_ptr(), ldc, epi: *epi, acc: false },
            parts: parts.clamp(1, Self::MAX_PARTS),
            claimed: AtomicU64::new(0),
            _c: PhantomData,
        }
    }

    /// Number of parts.
    pub fn parts(&self) -> usize {
        self.parts
    }

    /// Computes part `part`.
    ///
    /// # Panics
    /// If `part >= self.parts()` or part `part` has already run.
    pub fn run(&self, part: usize) {
        assert!(part < self.parts, "GemmSplit::run: part {part} of {}", self.parts);
        let bit = 1u64 << part;
        let before = self.claimed.fetch_or(bit, Ordering::AcqRel);
        assert!(before & bit == 0, "GemmSplit::run: part {part} ran twice");
        let (call, v) = (&self.call, self.call.b.variant);
        split_regions(call.m, call.b.n, v.nr, v.nr > 1, self.parts, part, |r| {
            // SAFETY: `new` checked the product as `gemm` does; `r` lies inside it on panel
            // boundaries (split_regions), and this part, claimed exclusively above, is the only
            // writer of its regions, which no other part's overlap.
            unsafe { (v.run)(call, r) }
        });
    }
}

/// Calls `f` with the regions of part `part` of `parts`: the `m x n` product's work, counted
/// as panel width x rows in panel order, cut into equal shares; a share's rows inside one panel
/// are a contiguous range, and consecutive whole panels are merged into one region. Adjacent
/// parts round the same boundary, so the parts tile the product exactly.
fn split_regions(
    m: usize,
    n: usize,
    nr: usize,
    half: bool,
    parts: usize,
    part: usize,
    mut f: impl FnMut(Region),
) {
    if m == 0 || n == 0 {
        return;
    }
    let width = |j0: usize| if nr > 1 { panel_width(n, j0, nr, half) } else { 1 };
    let mut total = 0usize;
    let mut j = 0;
    while j < n {
        total += width(j) * m;
        j += width(j);
    }
    let (lo, hi) = (total * part / parts, total * (part + 1) / parts);
    let mut pending: Option<Region> = None;
    let (mut j0, mut pos) = (0usize, 0usize);
    while j0 < n && pos < hi {
        let w = width(j0);
        let j1 = (j0 + w).min(n);
        let end = pos + w * m;
        if lo < end {
            // Row boundaries rounded to the nearest row, the same way for both neighbours.
            let row = |x: usize| ((x.clamp(pos, end) - pos) + w / 2) / w;
            let (r0, r1) = (row(lo), row(hi));
            if r0 < r1 {
                let r = Region { r0, r1, j0, j1 };
                match pending {
                    Some(p) if p.r0 == 0 && p.r1 == m && r0 == 0 && r1 == m && p.j1 == j0 => {
                        pending = Some(Region { j1, ..p });
                    }
                    _ => {
                        if let Some(p) = pending.replace(r) {
                            f(p);
                        }
                    }
                }
            }
        }
        pos = end;
        j0 = j1;
    }
    if let Some(p) = pending {
        f(p);
    }
}

/// Runs the product with an explicit variant on a buffer packed for it.
///
/// # Errors
/// [`VariantMismatch`] when `b` was packed for another variant.
#[allow(clippy::too_many_arguments)] // the BLAS-style argument list of `gemm` plus the variant
pub fn gemm_variant(
    v: &'static GemmVariant,
    m: usize,
    a: &[f32],
    lda: usize,
    b: &PackedB,
    c: &mut [f32],
    ldc: usize,
    epi: &Epilogue,
) -> Result<(), VariantMismatch> {
    if v.name != b.variant.name {
        return Err(VariantMismatch { expected: v.name, found: b.variant.name });
    }
    gemm(m, a, lda, b, c, ldc, epi);
    Ok(())
}

/// A packed buffer was handed to a kernel whose layout it does not have.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct VariantMismatch {
    /// The kernel that was asked for.
    pub expected: &'static str,
    /// The kernel the buffer was packed for.
    pub found: &'static str,
}

impl std::fmt::Display for VariantMismatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "weights packed for {} cannot run on {}", self.found, self.expected)
    }
}

impl std::error::Error for VariantMismatch {}

fn check_args(m: usize, a: &[f32], lda: usize, b: &PackedB, c: &[f32], ldc: usize, epi: &Epilogue) {
    if m == 0 || b.n == 0 {
        return;
    }
    assert!(a.len() >= (m - 1) * lda + b.k, "gemm: a too short");
    assert!(ldc >= b.n && c.len() >= (m - 1) * ldc + b.n, "gemm: c too short");
    if let Some(bias) = epi.bias {
        assert!(bias.len() >= b.n, "gemm: bias too short");
    }
    if let Some((r, ldr)) = epi.residual {
        assert!(ldr >= b.n && r.len() >= (m - 1) * ldr + b.n, "gemm: residual too short");
    }
    if let Some(s) = epi.scale {
        assert!(s.len() >= b.n, "gemm: scale too short");
    }
}

// ---------------------------------------------------------------------------------------------
// Shared panel layout and driver of the SIMD variants.

/// Width of the panel that starts at column `j0` of an `n`-column matrix.
fn panel_width(n: usize, j0: usize, nr: usize, half: bool) -> usize {
    let rem = n - j0;
    if rem >= nr {
        nr
    } else if half && rem <= nr / 2 {
        nr / 2
    } else {
        nr
    }
}

/// Packed length of the panel layout: `k * (sum of panel widths)`.
fn panels_len(k: usize, n: usize, nr: usize, half: bool) -> usize {
    if n == 0 {
        return 0;
    }
    let last = (n - 1) / nr * nr;
    k * (last + panel_width(n, last, nr, half))
}

/// Packs row-major `k x n` into column panels: the panel at column `j0` of width `w` starts
/// at `k * j0`, and holds `B[p, j0 + jj]` at `k * j0 + p * w + jj` (zero past column `n`).
fn pack_panels(k: usize, n: usize, b: &[f32], nr: usize, half: bool) -> Vec<f32> {
    let mut out = vec![0.0f32; panels_len(k, n, nr, half)];
    let mut j0 = 0;
    while j0 < n {
        let w = panel_width(n, j0, nr, half);
        let cols = w.min(n - j0);
        for p in 0..k {
            let dst = k * j0 + p * w;
            out[dst..dst + cols].copy_from_slice(&b[p * n + j0..p * n + j0 + cols]);
        }
        j0 += w;
    }
    out
}

/// Everything one register tile needs. Pointers are at the tile's origin.
struct TileArgs {
    /// K steps of this block.
    kc: usize,
    /// `A[i0, p0]`, rows `lda` apart.
    a: *const f32,
    lda: usize,
    /// Panel row `p0`, rows `w` apart (w = panel width).
    b: *const f32,
    /// `C[i0, j0]`, rows `ldc` apart.
    c: *mut f32,
    ldc: usize,
    /// Valid columns of this panel (`<= w`).
    ncols: usize,
    /// First K block of a fresh product: start from zero instead of loading C.
    first: bool,
    /// Last K block: apply the epilogue instead of storing raw partial sums.
    last: bool,
    /// `bias[j0]` or null.
    bias: *const f32,
    /// `residual[i0, j0]` or null, rows `ldr` apart.
    res: *const f32,
    ldr: usize,
    /// Clamp stage of the activation ([`Activation::bounds`]).
    lo: f32,
    hi: f32,
    /// The activation, applied after the clamp stage when it is not a clamp.
    act: Activation,
    /// `scale[j0]` or null: the per-column multiplier, applied last.
    scale: *const f32,
    /// True when the tile needs the pass after its store: a non-clamp `act` or a `scale`.
    post: bool,
    /// Software prefetch: `pf_lines` cache lines (16 values apart) from `pf`, one per K step
    /// (kernels may ignore it). Only a hint: the lines need not be valid memory.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pf: *const f32,
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pf_lines: usize,
}

/// One register tile of `rows <= mr` rows over a panel of `w` columns.
///
/// # Safety
/// The pointers of `t` cover `rows` rows of `t.kc` (A), `t.kc` panel rows of `w` (B) and
/// `t.ncols` columns (C, bias, residual); the CPU supports the tile's ISA.
type TileFn = unsafe fn(rows: usize, w: usize, t: &TileArgs);

/// Geometry of a SIMD variant for [`drive`].
struct Geom {
    mr: usize,
    nr: usize,
    half: bool,
    kc: usize,
}

/// Rows of the row tile `t` when `m` rows are cut into `tiles = m.div_ceil(mr)` tiles of
/// balanced height (the first `m % tiles` tiles are one row taller): `(first row, rows)`.
///
/// Balancing instead of `mr, mr, ..., rest` avoids a 1-to-4-row tail tile, which is bound by the
/// FMA latency of its few accumulators (m = 49 at MR = 12: 10+10+10+10+9 instead of 4x12+1).
/// The tile height never changes an element's arithmetic, so results stay split-independent.
#[inline]
fn row_tile(m: usize, tiles: usize, t: usize) -> (usize, usize) {
    let (base, extra) = (m / tiles, m % tiles);
    (t * base + t.min(extra), base + usize::from(t < extra))
}

/// At most this many rows of `A` use the panel-outer loop order (see [`drive`]).
const SMALL_M: usize = 256;

/// Values of the `KC x NC` block of `B` kept in L1 while the row tiles stream by (`m > SMALL_M`;
/// each row tile's `A` rows come from L2 once per block). 8K (32 KiB) against the previous 128K
/// (L2-sized), GMAC/s as the median of 15 runs: m=1024 k=96 n=288 79 -> 84, k=96 n=192
/// 85 -> 88, k=192 n=96 86.5 -> 89; 4K and 16K were no better.
const NC_VALUES: usize = 8 * 1024;

/// The loop nest shared by the SIMD variants; see the module docs.
///
/// When `m <= SMALL_M` (the 7x7 and 14x14 layers), the panel loop is outside the row-tile
/// loop instead: each `KC`-row slice of a `B` panel is fetched once and reused by all row tiles
/// while it is in L1, and `A` (at most `SMALL_M x KC`, 512 KiB) stays in L2. With the row-tile
/// loop outside, the first row tile streams the whole (cold, in a model run) `B` block at full
/// FMA speed and stalls on memory, which costs most at `m = 49` (5 row tiles).
///
/// Only `region` of the product is computed (the driver of [`GemmSplit`]'s parts as well).
///
/// # Safety
/// The preconditions of [`GemmFn`] for a variant with geometry `g` and tile `tile`.
unsafe fn drive(g: &Geom, tile: TileFn, call: &Call, region: Region) {
    let Call { a, lda, b, c, ldc, ref epi, acc, .. } = *call;
    let (k, n) = (b.k, b.n);
    let Region { r0, r1, j0: jb, j1: je } = region;
    let m = r1.saturating_sub(r0);
    let je = je.min(n);
    if m == 0 || jb >= je {
        return;
    }
    let (lo, hi) = epi.act.bounds();
    let nblocks = k.div_ceil(g.kc).max(1);
    let tiles = m.div_ceil(g.mr);
    let (ap, bp, cp) = (a.as_ptr(), b.packed().as_ptr(), c);
    let ldr = r_ld(epi);
    // One register tile at rows i0..i0 + rows (of the whole product), panel j0 (width w),
    // K block blk.
    let run = |i0: usize, rows: usize, j0: usize, w: usize, blk: usize, pf: (*const f32, usize)| {
        let p0 = blk * g.kc;
        let kc = g.kc.min(k - p0.min(k));
        // SAFETY: i0 + rows <= r1 <= m and p0 + kc <= k keep A inside `a` (check_args); the
        // panel at j0 holds k rows of w values from k * j0 (packed_len checked by the caller);
        // C, bias, scale and residual are addressed at (i0, j0) for ncols = min(w, n - j0) columns,
        // inside the slices check_args validated and inside `region`. The tile function's ISA
        // is supported (caller).
        unsafe {
            let t = TileArgs {
                kc,
                a: ap.add(i0 * lda + p0),
                lda,
                b: bp.add(k * j0 + p0 * w),
                c: cp.add(i0 * ldc + j0),
                ldc,
                ncols: w.min(n - j0),
                first: blk == 0 && !acc,
                last: blk + 1 == nblocks,
                bias: epi.bias.map_or(std::ptr::null(), |s| s.as_ptr().add(j0)),
                res: epi.residual.map_or(std::ptr::null(), |(r, _)| r.as_ptr().add(i0 * ldr + j0)),
                ldr,
                lo,
                hi,
                act: epi.act,
                scale: epi.scale.map_or(std::ptr::null(), |s| s.as_ptr().add(j0)),
                post: !epi.act.is_clamp() || epi.scale.is_some(),
                pf: pf.0,
                pf_lines: pf.1,
            };
            tile(rows, w, &t);
        }
    };
    if m <= SMALL_M {
        for blk in 0..nblocks {
            let mut j0 = jb;
            while j0 < je {
                let w = panel_width(n, j0, g.nr, g.half);
                // The row tiles of this panel prefetch the K block of the next panel, `kc` lines
                // each (a `kc x w` slice is `kc * w / 16` lines).
                let p0 = blk * g.kc;
                let kc = g.kc.min(k - p0.min(k));
                let j1 = j0 + w;
                let (next, next_lines) = if j1 < je {
                    let w1 = panel_width(n, j1, g.nr, g.half);
                    (bp.wrapping_add(k * j1 + p0 * w1), kc * w1 / 16)
                } else {
                    (bp, 0)
                };
                for t in 0..tiles {
                    let (i0, rows) = row_tile(m, tiles, t);
                    let first = (t * kc).min(next_lines);
                    let pf = (next.wrapping_add(first * 16), (next_lines - first).min(kc));
                    run(r0 + i0, rows, j0, w, blk, pf);
                }
                j0 = j1;
            }
        }
        return;
    }
    // Keep a KC x NC block of B in L1 while all of M streams by.
    let nc = ((NC_VALUES / k.clamp(1, g.kc)) / g.nr).max(1) * g.nr;
    let mut jc = jb;
    while jc < je {
        let jc_end = (jc + nc).min(je);
        for blk in 0..nblocks {
            for t in 0..tiles {
                let (i0, rows) = row_tile(m, tiles, t);
                let mut j0 = jc;
                while j0 < jc_end {
                    let w = panel_width(n, j0, g.nr, g.half);
                    run(r0 + i0, rows, j0, w, blk, (bp, 0));
                    j0 += w;
                }
            }
        }
        jc = jc_end;
    }
}

fn r_ld(epi: &Epilogue) -> usize {
    epi.residual.map_or(0, |(_, ld)| ld)
}
