//! int8 x int8 -> int32 GEMM behind quantized pointwise convolutions and fully-connected layers
//! (TFLite rules, QUANTIZATION.md §2, §6, §9), with the requantisation (and optionally a fused
//! quantized residual ADD) or the float rescale of dynamic-range layers fused into the epilogue.
//!
//! `A` is row-major `m x k` int8 (an NHWC activation, pixels folded into `m`), `B` is the int8
//! weight matrix given as `[n, k]` (PyTorch `[cout, cin]`) and packed once into [`PackedQB`],
//! `C` is row-major `m x n`. For every element
//! `acc = Σ_k (a[i][k] - zp_in) * w[j][k] + bias[j]` in int32, then [`qgemm`] requantises it
//! exactly as [`Requant::apply`] does (and applies [`AddParams::apply`] with the residual when
//! an add is fused) and [`qgemm_f32`] rescales it to float.
//!
//! # Variants
//! Every kernel is listed in [`VARIANTS`]: the scalar reference first, then AVX2 (weights packed
//! as int16 pairs, each row block of `A` widened to int16 once, `vpmaddwd` on 6x16 tiles; see
//! the `avx2` module for why not `vpmaddubsw`), AVX-VNNI
//! (ymm `vpdpbusd`), AVX-512 VNNI (zmm `vpdpbusd`) and AMX-INT8 (`tdpbsud` tiles, with the
//! AVX-512 VNNI tiles for the rows past a multiple of 16 and for `k < 64`). [`PackedQB::pack`]
//! picks the last supported one under the cap except AMX (opt-in through
//! [`PackedQB::pack_variant`], see `AMX_BY_DEFAULT`): AVX-512 VNNI on Ice Lake, Sapphire
//! Rapids and Zen 4, AVX-VNNI on Alder Lake, AVX2 elsewhere.
//!
//! Indicative throughput, GMAC per CPU-second of the calling thread on the development VM
//! (Xeon family 6 model 167, 2 vCPUs shared with other jobs, so only rough; `vpdpbusd` peak
//! measured there ~420 GMAC/s), int8 output, per-channel double rounding:
//!
//! | m x k x n (+ residual add) | AMX | AVX-512 VNNI | AVX-VNNI | AVX2 | scalar |
//! |---|---|---|---|---|---|
//! | 12544 x 32 x 16 | 79 | 77 | 35 | 23 | |
//! | 12544 x 16 x 96 | 60 | 60 | 22 | 15 | ~2 |
//! | 3136 x 24 x 144 | 72 | 84 | 32 | 20 | 1.8 |
//! | 3136 x 144 x 24 + add | 65 | 63 | 42 | 28 | |
//! | 784 x 192 x 32 + add | 134 | 103 | 54 | 33 | |
//! | 196 x 576 x 96 + add | 289 | 188 | 64-108 | 46 | 2.2 |
//! | 49 x 960 x 160 + add | 337 | 211 | 128 | 50 | |
//! | 49 x 320 x 1280 | 561 | 259 | 140 | 50 | 2.4 |
//! | 1 x 1280 x 1000 | 73 | 84 | 42 | 19 | |
//!
//! The AVX2 column is the former 4x8 kernel. The 6x16 int16-pair kernel on AMD EPYC Zen 3
//! (family 25 model 1, 1 thread, min of 30): 27 GMAC/s at 12544 x 16 x 96, 35 at 3136 x 24 x
//! 144, 65 at 196 x 576 x 96 + add, 69 at 49 x 320 x 1280 (the 4x8 kernel there: 13, 17, 35,
//! 38).
//!
//! Short reductions (`k <= 32`, the 112x112 and 56x56 layers) are bound by the exact
//! requantisation (about 14 vector operations per 16 outputs), not by the multiplies.
//!
//! # The VNNI offset
//! `vpdpbusd` multiplies unsigned by signed bytes. The VNNI layouts store the weights flipped,
//! `u = w ^ 0x80 = w + 128` (once, at pack time), and keep the activations signed, so that `A`
//! feeds the broadcast operand directly (no per-broadcast XOR on the multiply ports). Then
//! `Σ_k a·u = Σ_k a·w + 128·Σ_k a`, and the driver subtracts `128 · rowsum_i` (row sums of `A`,
//! computed once per row block with `vpdpbusd` against a vector of ones) together with the
//! per-column term `bias[j] - zp_in · colsum[j]` (`colsum = Σ_k w[j][k]`, precomputed at pack):
//! `acc = acc_u - 128 · rowsum_i + bias[j] - zp_in · colsum[j]`. This is the transposed form of
//! flipping the activations (`acc_u + bias - (128 + zp_in) · colsum`): one row-sum pass per
//! block (~`1/n` of the multiply work) instead of one XOR per broadcast (up to 1/4 of it).
//!
//! # Exactness
//! All int32 arithmetic is wrapping (mod 2^32), in the reference and in every kernel, so the
//! different but algebraically equal sums agree bit for bit; for real layers nothing wraps
//! (|acc| <= 255 · 128 · K, 67 M at K = 2048; see the overflow test). The epilogues follow
//! [`Requant::apply`] (both roundings, shifts -31..=30, the `i32::MIN` saturation) and the float
//! formula of [`HybridEpilogue`] operation for operation, so results do not depend on the
//! variant, on `m`, or on how a caller splits the rows of `A`/`C` across threads.

// Off x86-64 and aarch64 only the scalar reference exists; the shared SIMD plumbing stays compiled.
#![cfg_attr(not(any(target_arch = "x86_64", target_arch = "aarch64")), allow(dead_code))]

use crate::quant::{AddParams, Requant};
use crate::{Activation, Isa};

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
#[cfg(target_arch = "aarch64")]
mod neon;
mod scalar;

/// Descriptor of one int8 GEMM kernel variant: its name, the ISA it needs and its tile.
#[derive(Debug)]
pub struct QGemmVariant {
    /// Kernel name as used in logs and bench ids, e.g. `i8_gemm_6x64c4_avx512vnni`.
    pub name: &'static str,
    /// Instruction-set level the kernel needs (VNNI variants also check their extension).
    pub isa: Isa,
    /// Rows of the (widest) register tile.
    pub mr: usize,
    /// Columns of the widest panel of the packed `B`.
    pub nr: usize,
    /// Extra CPU features beyond `isa` (VNNI), checked at run time.
    extra: fn() -> bool,
    imp: Impl,
}

/// How a variant computes.
#[derive(Debug)]
enum Impl {
    /// The scalar reference on a plain `[n, k]` copy of the weights.
    Scalar,
    /// The shared SIMD driver with these kernels.
    #[cfg_attr(not(any(target_arch = "x86_64", target_arch = "aarch64")), allow(dead_code))]
    Simd(&'static Simd),
}

impl QGemmVariant {
    /// True when this CPU can run the variant.
    pub fn is_supported(&self) -> bool {
        self.isa.is_supported() && (self.extra)()
    }
}

fn always() -> bool {
    true
}

const SCALAR: QGemmVariant = QGemmVariant {
    name: "i8_gemm_1x1_scalar",
    isa: Isa::Scalar,
    mr: 1,
    nr: 1,
    extra: always,
    imp: Impl::Scalar,
};

/// All int8 GEMM variants, the scalar reference first. Tests and benches iterate this list.
#[cfg(target_arch = "x86_64")]
pub static VARIANTS: &[QGemmVariant] =
    &[SCALAR, avx2::VARIANT_AVX2, avx2::VARIANT_AVXVNNI, avx512::VARIANT, avx512::VARIANT_AMX];

/// All int8 GEMM variants, the scalar reference first. Tests and benches iterate this list.
#[cfg(target_arch = "aarch64")]
pub static VARIANTS: &[QGemmVariant] =
    &[SCALAR, neon::VARIANT_NEON, neon::VARIANT_DOTPROD, neon::VARIANT_I8MM];

/// All int8 GEMM variants, the scalar reference first. Tests and benches iterate this list.
#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
pub static VARIANTS: &[QGemmVariant] = &[SCALAR];

/// Looks a variant up by its name.
pub fn variant_by_name(name: &str) -> Option<&'static QGemmVariant> {
    VARIANTS.iter().find(|v| v.name == name)
}

/// Whether [`PackedQB::pack`] may pick the AMX variant. Off: AMX is opt-in through
/// [`PackedQB::pack_variant`], because enabling it asks the kernel for a process-wide permission
/// (larger signal frames) that the engine should decide on; asking about its support (its
/// `is_supported`) is what requests it, so `pack` does not look at it at all.
const AMX_BY_DEFAULT: bool = false;

/// The supported variant [`PackedQB::pack`] picks under the cap `isa`: the last (fastest) entry
/// of [`VARIANTS`] whose level is at most `isa` and that this CPU runs (AVX-512 VNNI where
/// available; AMX only with [`AMX_BY_DEFAULT`]).
fn best_variant(isa: Isa) -> &'static QGemmVariant {
    let cap = isa.intersect(Isa::detect());
    VARIANTS
        .iter()
        .rev()
        .filter(|v| AMX_BY_DEFAULT || !v.name.ends_with("_amx"))
        .find(|v| v.isa <= cap && v.is_supported())
        .unwrap_or(&VARIANTS[0])
}

/// Int8 weights `[n, k]` packed once for one kernel variant, with their column sums.
#[derive(Debug)]
pub struct PackedQB {
    /// Reduction length (input channels).
    pub(crate) k: usize,
    /// Output columns (output channels).
    pub(crate) n: usize,
    /// The ISA level of the variant this buffer was packed for (informational: dispatch uses
    /// the recorded variant, so this field cannot select a wrong layout).
    pub(crate) isa: Isa,
    /// Packed bytes; the layout is private to the variant and starts at `off`, 64-byte aligned.
    data: Vec<u8>,
    off: usize,
    /// `Σ_k w[j][k]` for `j < n`, zero-padded to a multiple of 16 columns.
    col_sums: Vec<i32>,
    variant: &'static QGemmVariant,
}

impl Clone for PackedQB {
    /// Clones into a freshly aligned buffer.
    fn clone(&self) -> PackedQB {
        let (data, off) = aligned_copy(self.packed());
        PackedQB { data, off, col_sums: self.col_sums.clone(), ..*self }
    }
}

/// Copies `src` into a new vector whose element `off` is 64-byte aligned; returns `(vec, off)`.
fn aligned_copy(src: &[u8]) -> (Vec<u8>, usize) {
    let mut v: Vec<u8> = Vec::with_capacity(src.len() + 64);
    let off = (64 - v.as_ptr() as usize % 64) % 64;
    v.resize(off, 0);
    v.extend_from_slice(src);
    (v, off)
}

impl PackedQB {
    /// Packs the `[n, k]` row-major weights `w` (`w[j * k + kk]`) for the best variant of `isa`
    /// that this CPU supports (`isa` is a cap: asking for more than the CPU has is not an error).
    ///
    /// # Panics
    /// If `w.len() != n * k` (a planner bug, never user input).
    pub fn pack(isa: Isa, n: usize, k: usize, w: &[i8]) -> PackedQB {
        PackedQB::pack_variant(best_variant(isa), n, k, w).expect("the chosen variant is supported")
    }

    /// Packs for one given variant, or `None` when this CPU cannot run it (tests, benches).
    ///
    /// # Panics
    /// If `w.len() != n * k`.
    pub fn pack_variant(v: &'static QGemmVariant, n: usize, k: usize, w: &[i8]) -> Option<PackedQB> {
        assert_eq!(Some(w.len()), n.checked_mul(k), "PackedQB::pack: w has the wrong length");
        if !v.is_supported() {
            return None;
        }
        let packed = match v.imp {
            Impl::Scalar => w.iter().map(|&x| x as u8).collect(),
            Impl::Simd(s) => pack_simd(s, n, k, w),
        };
        let mut col_sums = vec![0i32; n.div_ceil(16) * 16];
        for (j, s) in col_sums.iter_mut().take(n).enumerate() {
            *s = w[j * k..(j + 1) * k].iter().fold(0i32, |acc, &x| acc.wrapping_add(x as i32));
        }
        let (data, off) = aligned_copy(&packed);
        Some(PackedQB { k, n, isa: v.isa, data, off, col_sums, variant: v })
    }

    /// Reduction length `k`.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Columns `n`.
    pub fn n(&self) -> usize {
        self.n
    }

    /// The instruction-set level these weights were packed for.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// The variant whose layout this buffer holds and whose kernel [`qgemm`] will run.
    pub fn variant(&self) -> &'static QGemmVariant {
        self.variant
    }

    /// `Σ_k w[j][k]` for each output column `j` (length `n`).
    pub fn col_sums(&self) -> &[i32] {
        &self.col_sums[..self.n]
    }

    /// The packed layout, without the alignment padding.
    fn packed(&self) -> &[u8] {
        &self.data[self.off.min(self.data.len())..]
    }
}

/// Fused quantized residual add applied after requantisation (TFLite CONV then ADD,
/// bit-identical): `y = params.apply(y, residual[i * ld + j])`.
#[derive(Clone, Copy, Debug)]
pub struct QAdd<'a> {
    /// The other ADD input, row-major with row stride `ld` (at least `m` rows of `n`).
    pub residual: &'a [i8],
    /// Row stride of `residual`.
    pub ld: usize,
    /// The ADD parameters; `params.zp_a` is the conv output's zero point (`requant.zp_out`)
    /// and `params.zp_b` the residual's.
    pub params: &'a AddParams,
}

/// Epilogue of the int8-output GEMM.
#[derive(Clone, Copy, Debug)]
pub struct QEpilogue<'a> {
    /// Int32 bias per output column (length at least `n`).
    pub bias: &'a [i32],
    /// Zero point of the input activation `A`.
    pub zp_in: i32,
    /// Requantisation to the int8 output (per channel or per tensor). Its clamp range must lie
    /// in `[-128, 127]` and its shifts in `-31..=30`.
    pub requant: &'a Requant,
    /// Fused residual ADD after requantisation, or none.
    pub add: Option<QAdd<'a>>,
}

/// Float epilogue for dynamic-range ("hybrid") layers:
/// `c[i][j] = act((acc as f32) * (a_scale * w_scale[j]) + bias[j] [+ residual[i * ld + j]])`
/// with `acc = Σ_k (a[i][k] - a_zp) * w[j][k]` (`a_zp = 0` for symmetric on-the-fly
/// quantization), evaluated in exactly that order (no fused multiply-add).
#[derive(Clone, Copy, Debug)]
pub struct HybridEpilogue<'a> {
    /// Scale of the quantized input.
    pub a_scale: f32,
    /// Zero point of the quantized input.
    pub a_zp: i32,
    /// Weight scale per output column (length at least `n`).
    pub w_scale: &'a [f32],
    /// Float bias per output column (length at least `n`).
    pub bias: &'a [f32],
    /// Float matrix added after the bias, with its row stride, or none.
    pub residual: Option<(&'a [f32], usize)>,
    /// Activation applied last ([`Activation::apply`] semantics); a clamp
    /// ([`Activation::is_clamp`]): callers apply the others afterwards
    /// ([`crate::f32::act::apply_inplace_isa`]).
    pub act: Activation,
}

/// Computes `C[i][j]` (int8) for rows `0..m`: `acc = Σ_k (a[i][k] - zp_in) * w[j][k] + bias[j]`,
/// `y = requant.apply(acc, j)`, then `y = params.apply(y, residual[i * ld + j])` when an add is
/// fused; `c[i * ldc + j] = y`.
///
/// Single-threaded; split rows across threads by passing disjoint row blocks of `a`, `c` and the
/// residual (the result does not depend on the split).
///
/// # Panics
/// If a slice is too short for `m`, the strides and `b`'s shape, or the requantisation or add
/// parameters are out of range (clamp bounds outside `[-128, 127]` or crossed, shifts outside
/// `-31..=30`, a left shift outside `0..=31`, a multiplier table shorter than `n`): planner bugs.
pub fn qgemm(m: usize, a: &[i8], lda: usize, b: &PackedQB, c: &mut [i8], ldc: usize, ep: &QEpilogue) {
    let (k, n) = (b.k, b.n);
    check_rows("a", a.len(), m, lda, k);
    check_rows("c", c.len(), m, ldc, n);
    assert!(ep.bias.len() >= n, "qgemm: bias too short");
    check_requant(ep.requant, n);
    if let Some(add) = &ep.add {
        check_rows("residual", add.residual.len(), m, add.ld, n);
        check_add(add.params);
    }
    if m == 0 || n == 0 {
        return;
    }
    let v = b.variant;
    match v.imp {
        Impl::Scalar => scalar::qgemm(m, a, lda, b, c, ldc, ep),
        Impl::Simd(s) => {
            check_simd(b, s);
            // SAFETY: the checks above proved that a, c, bias, the multiplier tables and the
            // residual cover m rows of the given strides and b's k x n shape, and that the
            // requantisation parameters are in the range the vector code handles; the CPU
            // supports the variant (check_simd) and b holds its layout (packed by pack_simd for
            // this variant: the constructor sets `variant` together with `data`).
            unsafe { drive(s, m, a.as_ptr(), lda, b, &Out::Q8 { c: c.as_mut_ptr(), ldc, ep }) }
        }
    }
}

/// Computes `c[i * ldc + j] = act((acc as f32) * (a_scale * w_scale[j]) + bias[j] [+ residual])`
/// for rows `0..m` with `acc = Σ_k (a[i][k] - a_zp) * w[j][k]`; see [`HybridEpilogue`].
///
/// # Panics
/// If a slice is too short for `m`, the strides and `b`'s shape (planner bugs).
pub fn qgemm_f32(
    m: usize,
    a: &[i8],
    lda: usize,
    b: &PackedQB,
    c: &mut [f32],
    ldc: usize,
    ep: &HybridEpilogue,
) {
    let (k, n) = (b.k, b.n);
    check_rows("a", a.len(), m, lda, k);
    check_rows("c", c.len(), m, ldc, n);
    assert!(ep.w_scale.len() >= n, "qgemm_f32: w_scale too short");
    assert!(ep.bias.len() >= n, "qgemm_f32: bias too short");
    assert!(ep.act.is_clamp(), "qgemm_f32: {:?} is not a clamp activation", ep.act);
    if let Some((r, ld)) = ep.residual {
        check_rows("residual", r.len(), m, ld, n);
    }
    if m == 0 || n == 0 {
        return;
    }
    match b.variant.imp {
        Impl::Scalar => scalar::qgemm_f32(m, a, lda, b, c, ldc, ep),
        Impl::Simd(s) => {
            check_simd(b, s);
            // SAFETY: as in `qgemm`: slices checked for m rows of their strides and b's shape,
            // CPU support and packed length checked by check_simd.
            unsafe { drive(s, m, a.as_ptr(), lda, b, &Out::F32 { c: c.as_mut_ptr(), ldc, ep }) }
        }
    }
}

/// Asserts that a row-major buffer of `len` elements holds `m` rows of `cols` at stride `ld`.
fn check_rows(what: &str, len: usize, m: usize, ld: usize, cols: usize) {
    if m == 0 || cols == 0 {
        return;
    }
    assert!(ld >= cols, "qgemm: row stride of {what} below its width");
    let need = (m - 1).checked_mul(ld).and_then(|x| x.checked_add(cols));
    assert!(need.is_some_and(|need| len >= need), "qgemm: {what} too short");
}

fn check_shift(s: i32) {
    assert!((-31..=30).contains(&s), "qgemm: requantisation shift {s} outside -31..=30");
}

fn check_clamp(lo: i32, hi: i32) {
    assert!(-128 <= lo && lo <= hi && hi <= 127, "qgemm: clamp range [{lo}, {hi}] is not an int8 range");
}

fn check_requant(r: &Requant, n: usize) {
    let len = r.multiplier.len();
    assert!(len == r.shift.len() && (len == 1 || len >= n), "qgemm: requant tables do not match n");
    r.shift.iter().take(n.max(1)).for_each(|&s| check_shift(s));
    check_clamp(r.act_min, r.act_max);
}

fn check_add(p: &AddParams) {
    assert!((0..=31).contains(&p.left_shift), "qgemm: add left shift outside 0..=31");
    for (_, s) in [p.mul_a, p.mul_b, p.mul_out] {
        check_shift(s);
    }
    check_clamp(p.act_min, p.act_max);
}

fn check_simd(b: &PackedQB, s: &Simd) {
    // Cheap (cached loads): keeps the ISA guarantee local instead of trusting the constructor.
    assert!(b.variant.is_supported(), "qgemm: {} is not supported by this CPU", b.variant.name);
    assert!(b.packed().len() >= packed_len(s, b.n, b.k), "qgemm: packed data too short");
    assert!(b.col_sums.len() >= b.n.div_ceil(16) * 16, "qgemm: column sums too short");
}

// ---------------------------------------------------------------------------------------------
// Packed layouts and the shared driver of the SIMD variants.

/// Layout of the packed `B` of a SIMD variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    /// Per panel of `w` columns and per K quad `q`: `w` groups of 4 bytes
    /// `u = w[j][4q + t] ^ 0x80` (`t = 0..4`), zero past `k` and past `n`. For `vpdpbusd`.
    Vnni,
    /// Per panel of `nv` 8-column vectors and per K pair `p` (`2 · k.div_ceil(4)` pairs, zero
    /// past `k` and past `n`): `nv` vectors of 8 int16 pairs; vector `v`, lane `c` holds
    /// `(w[j0 + 8v + c][2p], w[..][2p + 1])`. For `vpmaddwd` against a broadcast int16 pair of
    /// the activations, which the driver widens once per row block ([`Simd::widen`]).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    I16Pair,
    /// Per panel of `w` columns and per K quad `q`: `w` groups of 4 signed bytes
    /// `w[j][4q + t]` (`t = 0..4`), zero past `k` and past `n`. For aarch64 `sdot` (and the
    /// plain NEON `smull`/`sadalp` kernel, which reads the same layout).
    #[cfg_attr(not(target_arch = "aarch64"), allow(dead_code))]
    Sdot,
    /// Per panel of `w` columns and per K octet `o` (`k.div_ceil(8)` octets): `w / 2` column
    /// pairs of 16 bytes, `w[j][8o..8o + 8]` then `w[j + 1][8o..8o + 8]`, zero past `k` and
    /// past `n`. For aarch64 `smmla` (2x8 by 8x2 int8 blocks).
    #[cfg_attr(not(target_arch = "aarch64"), allow(dead_code))]
    I8mm,
}

/// The kernels and geometry of one SIMD variant.
#[derive(Debug)]
struct Simd {
    layout: Layout,
    /// int32 lanes (= columns) of one output vector.
    lanes: usize,
    /// Output vectors of the widest panel.
    max_nv: usize,
    /// Runs one row block over one panel: row tiles and epilogue.
    panel: PanelFn,
    /// Row sums of `A` (VNNI layouts only).
    rowsums: RowSumFn,
    /// Widens a row block of `A` to int16 for [`PanelArgs::a16`] (the `I16Pair` layout), or none.
    widen: Option<WidenFn>,
    /// Zero bytes after the last panel that the kernels may read (AMX loads whole 16-quad
    /// blocks of `B` even when fewer quads remain).
    pad: usize,
}

/// Largest accumulator tile (rows x columns) of any variant (AMX: 16 x 64).
const MAX_ACC: usize = 1024;
/// Most rows per block of the driver (row sums are computed per block).
const ROW_BLOCK: usize = 1536;

/// Rows per block for depth `k`: about 16 KiB of `A` (L1-resident while its panels run),
/// 192 to [`ROW_BLOCK`] rows, a multiple of 48 (every tile height divides it). Short-K
/// layers get long blocks, so each panel's epilogue constants are built less often.
fn row_block(k: usize) -> usize {
    (16384 / k.max(1)).clamp(192, ROW_BLOCK) / 48 * 48
}

/// One row block over one panel.
struct PanelArgs {
    /// First row of the block (`rows` rows of `k` bytes, `lda` apart); its global index `i0`.
    a: *const i8,
    lda: usize,
    k: usize,
    rows: usize,
    i0: usize,
    /// First column of the panel, its output vectors and its valid columns (`<= nv * lanes`).
    j0: usize,
    nv: usize,
    ncols: usize,
    /// The packed panel (`k.div_ceil(4)` quads).
    b: *const u8,
    /// The block's rows widened to int16, `4 * k.div_ceil(4)` apart (`I16Pair` layout), or null.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    a16: *const i16,
    /// `-128 * rowsum` for each row of the block (VNNI layouts), or null.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    rowterm: *const i32,
    /// `col_sums[j0..]` (zero-padded to a multiple of 16 columns).
    colsum: *const i32,
    /// Scratch for one register tile's accumulators (owned by the driver, not aliased).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    acc: *mut AccBuf,
}

/// Computes and stores one row block of one panel.
///
/// # Safety
/// The pointers of `p` are valid as documented on [`PanelArgs`]; `out` covers the `m x n`
/// output whose slices (and epilogue parameters) `qgemm` / `qgemm_f32` checked, and the block
/// and panel lie inside it; `b` holds the variant's layout; the CPU supports the variant.
type PanelFn = unsafe fn(p: &PanelArgs, out: &Out);

/// Writes `Σ_k a[r][k]` (wrapping) to `out[r]` for `r < rows`.
///
/// # Safety
/// `a` points at `rows <= ROW_BLOCK` rows of `k` readable bytes, `lda` apart; `out` has `rows`
/// writable values; the CPU supports the variant.
type RowSumFn = unsafe fn(a: *const i8, lda: usize, k: usize, rows: usize, out: *mut i32);

/// Writes rows `r < rows` of `a` (`k` bytes each, `lda` apart) sign-extended to int16 at
/// `out + r * 4 * k.div_ceil(4)`, zero-filled from `k` to `4 * k.div_ceil(4)`.
///
/// # Safety
/// `a` points at `rows` rows of `k` readable bytes, `lda` apart; `out` has
/// `rows * 4 * k.div_ceil(4)` writable values; the CPU supports the variant.
type WidenFn = unsafe fn(a: *const i8, lda: usize, k: usize, rows: usize, out: *mut i16);

/// Int16 values of the stack buffer the driver widens a row block of `A` into (48 KiB); row
/// blocks of widening variants are cut to fit it (deeper `k` falls back to a heap buffer).
const WIDE_LEN: usize = 24576;

/// Where the driver's tiles go.
enum Out<'a> {
    Q8 { c: *mut i8, ldc: usize, ep: &'a QEpilogue<'a> },
    F32 { c: *mut f32, ldc: usize, ep: &'a HybridEpilogue<'a> },
}

/// The panels of an `n`-column matrix: `(first column, vectors)`; all panels but the last
/// have `max_nv` vectors.
fn panels(s: &Simd, n: usize) -> impl Iterator<Item = (usize, usize)> + '_ {
    let w = s.lanes * s.max_nv;
    (0..n).step_by(w).map(move |j0| (j0, s.max_nv.min((n - j0).div_ceil(s.lanes))))
}

/// Bytes of packed `B` per column: K quads (octets for [`Layout::I8mm`]) x bytes per quad.
fn col_bytes(s: &Simd, k: usize) -> usize {
    match s.layout {
        Layout::Vnni | Layout::Sdot => 4 * k.div_ceil(4),
        Layout::I16Pair => 8 * k.div_ceil(4),
        Layout::I8mm => 8 * k.div_ceil(8),
    }
}

/// Length of the packed layout: padded columns x bytes per column, plus the variant's padding.
fn packed_len(s: &Simd, n: usize, k: usize) -> usize {
    n.div_ceil(s.lanes) * s.lanes * col_bytes(s, k) + s.pad
}

fn pack_simd(s: &Simd, n: usize, k: usize, w: &[i8]) -> Vec<u8> {
    let kq = k.div_ceil(4);
    let mut out = vec![0u8; packed_len(s, n, k)];
    let get = |j: usize, kk: usize| if j < n && kk < k { w[j * k + kk] } else { 0 };
    for (j0, nv) in panels(s, n) {
        let pw = nv * s.lanes;
        let base = j0 * col_bytes(s, k);
        if s.layout == Layout::I8mm {
            for o in 0..k.div_ceil(8) {
                for c in 0..pw {
                    for t in 0..8 {
                        let at = base + o * pw * 8 + (c / 2) * 16 + (c % 2) * 8 + t;
                        out[at] = get(j0 + c, 8 * o + t) as u8;
                    }
                }
            }
            continue;
        }
        for q in 0..kq {
            match s.layout {
                Layout::Vnni => {
                    for c in 0..pw {
                        for t in 0..4 {
                            let kk = 4 * q + t;
                            // Past k the byte must be 0 (not 0x80): it meets whatever the kernel
                            // puts in the activation tail.
                            let u =
                                if j0 + c < n && kk < k { (w[(j0 + c) * k + kk] as u8) ^ 0x80 } else { 0 };
                            out[base + q * pw * 4 + c * 4 + t] = u;
                        }
                    }
                }
                Layout::Sdot => {
                    for c in 0..pw {
                        for t in 0..4 {
                            out[base + q * pw * 4 + c * 4 + t] = get(j0 + c, 4 * q + t) as u8;
                        }
                    }
                }
                Layout::I8mm => unreachable!("packed above"),
                Layout::I16Pair => {
                    for e in 0..2 {
                        for c in 0..pw {
                            let (v, l) = (c / 8, c % 8);
                            for t in 0..2 {
                                let x = get(j0 + c, 4 * q + 2 * e + t) as i16;
                                let at = base + q * pw * 8 + e * pw * 4 + v * 32 + l * 4 + t * 2;
                                out[at..at + 2].copy_from_slice(&x.to_le_bytes());
                            }
                        }
                    }
                }
            }
        }
    }
    out
}

/// Rows of the row tile `t` when `m` rows are cut into `tiles` tiles of balanced height (the
/// first `m % tiles` tiles are one row taller): `(first row, rows)`.
#[inline]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn row_tile(m: usize, tiles: usize, t: usize) -> (usize, usize) {
    let (base, extra) = (m / tiles, m % tiles);
    (t * base + t.min(extra), base + usize::from(t < extra))
}

/// 64-byte aligned accumulator buffer of one register tile.
#[repr(C, align(64))]
struct AccBuf([i32; MAX_ACC]);

/// The loop nest shared by the SIMD variants; see the module docs.
///
/// # Safety
/// `a` covers `m` rows of `b.k` bytes at stride `lda`; `out` covers `m` rows of `b.n` values
/// (and its epilogue's slices were checked by `qgemm`/`qgemm_f32`); `b` holds `s`'s layout and
/// the CPU supports the variant.
unsafe fn drive(s: &Simd, m: usize, a: *const i8, lda: usize, b: &PackedQB, out: &Out) {
    let (k, n) = (b.k, b.n);
    let kq = k.div_ceil(4);
    let bp = b.packed().as_ptr();
    let mut rowterm = [0i32; ROW_BLOCK];
    let mut acc = AccBuf([0; MAX_ACC]);
    let flip = s.layout == Layout::Vnni;
    // Widening variants: blocks of at most WIDE_LEN int16 values (at least one row).
    let kp = 4 * kq;
    let block = match s.widen {
        // A multiple of 6 (the widest tile height) where the buffer allows one.
        Some(_) => row_block(k).min(match WIDE_LEN / kp.max(1) {
            cap @ 0..=5 => cap.max(1),
            cap => cap / 6 * 6,
        }),
        None => row_block(k),
    };
    let mut wide_stack = std::mem::MaybeUninit::<[i16; WIDE_LEN]>::uninit();
    let mut wide_heap = Vec::new();
    let wide: *mut i16 = if s.widen.is_some() && block * kp > WIDE_LEN {
        wide_heap.resize(block * kp, 0i16);
        wide_heap.as_mut_ptr()
    } else {
        wide_stack.as_mut_ptr().cast()
    };
    let mut r0 = 0;
    while r0 < m {
        let rows = block.min(m - r0);
        // SAFETY: rows r0..r0 + rows are inside A (caller).
        let ab = unsafe { a.add(r0 * lda) };
        if flip {
            // SAFETY: see above; rows <= ROW_BLOCK values fit rowterm.
            unsafe { (s.rowsums)(ab, lda, k, rows, rowterm.as_mut_ptr()) };
            for x in rowterm.iter_mut().take(rows) {
                *x = x.wrapping_mul(-128);
            }
        }
        if let Some(widen) = s.widen {
            // SAFETY: the block's rows are inside A; `wide` holds block * kp >= rows * kp
            // values (the stack buffer when that fits WIDE_LEN, else the heap one).
            unsafe { widen(ab, lda, k, rows, wide) };
        }
        for (j0, nv) in panels(s, n) {
            let p = PanelArgs {
                a: ab,
                lda,
                k,
                rows,
                i0: r0,
                j0,
                nv,
                ncols: (nv * s.lanes).min(n - j0),
                // The panel at j0 starts j0 * col_bytes into the packed data, whose length
                // packed_len covers every panel (checked by check_simd).
                b: bp.wrapping_add(j0 * col_bytes(s, k)),
                a16: if s.widen.is_some() { wide } else { std::ptr::null() },
                rowterm: if flip { rowterm.as_ptr() } else { std::ptr::null() },
                colsum: b.col_sums[j0..].as_ptr(),
                acc: &mut acc,
            };
            // SAFETY: the block and panel lie inside the checked A, B and output; see PanelFn.
            unsafe { (s.panel)(&p, out) };
        }
        r0 += rows;
    }
}
