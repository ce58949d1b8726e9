//! AVX-512 VNNI and AMX-INT8 variants (they share the packed layout, the row sums and the
//! epilogues).
//!
//! VNNI: zmm `vpdpbusd` on weights flipped to unsigned (`w ^ 0x80`) against broadcast signed
//! activations; panels of up to 64 columns (four zmm), tiles of 6x64, 8x48, 12x32 and 12x16,
//! masked loads and stores for column edges. Why it wins: a 6x64 tile needs 6 broadcasts and 4
//! panel loads per 24 `vpdpbusd` (64 MACs each), so the two 512-bit VNNI ports, not the load
//! ports, are the limit, and 24 independent accumulators hide the 5-cycle latency. Narrower
//! panels (the last one of `n`) trade rows for columns so that every tile keeps 12-24
//! accumulators.
//!
//! The requantisation is vectorised exactly (see [`Mq::new`] for the one-add-one-shift form of
//! TFLite's double rounding); one mode per panel keeps the row loop straight-line, and the
//! int32 results are packed with saturating packs into one byte store per row. Measured on the
//! development VM (see the module table of `super`): replacing mask-register compares and
//! masked adds by a bitwise select cut the requantisation from ~11 to ~8 cycles per 16 outputs
//! in isolation.

use super::{row_tile, AccBuf, HybridEpilogue, Layout, Out, PanelArgs, QEpilogue, QGemmVariant, Simd};
use crate::quant::{AddParams, Rounding};
use crate::Isa;
use std::arch::x86_64::*;

/// `i8_gemm_6x64c4_avx512vnni`, the default on CPUs with AVX-512 VNNI.
pub(super) const VARIANT: QGemmVariant = QGemmVariant {
    name: "i8_gemm_6x64c4_avx512vnni",
    isa: Isa::Avx512.with(crate::isa::Feature::Avx512Vnni),
    mr: 6,
    nr: 64,
    extra: super::always,
    imp: super::Impl::Simd(&SIMD),
};

fn has_vnni() -> bool {
    Isa::detect().has(crate::isa::Feature::Avx512Vnni)
}

const SIMD: Simd = Simd { layout: Layout::Vnni, lanes: 16, max_nv: 4, panel, rowsums, widen: None, pad: 0 };

/// Rows of the register tile for a panel of `nv` vectors (index `nv - 1`): 12-24 accumulators.
const MR: [usize; 4] = [12, 12, 8, 6];

/// Mask of the first `cnt <= 16` lanes.
#[inline]
fn lane_mask(cnt: usize) -> __mmask16 {
    ((1u32 << cnt) - 1) as __mmask16
}

macro_rules! dispatch {
    ($rows:expr, $nv:expr, $args:tt, $( $nvv:literal => [$($r:literal),*] ),* ) => {
        match ($nv, $rows) {
            $( $( ($nvv, $r) => tile_rn::<$r, $nvv> $args, )* )*
            _ => unreachable!("avx512vnni tile {}x{}", $rows, $nv),
        }
    };
}

/// Initial accumulator values of a tile row: the column term of the panel's columns.
#[repr(C, align(64))]
struct Init([i32; 64]);

/// Dispatches to the monomorphised tile: `rows x (nv * 16)` int32 sums, each starting from
/// `init[column]`, written to `acc` (row stride `nv * 16`).
///
/// # Safety
/// `a` points at `rows` rows of `k` readable bytes, `lda` apart; `b` at a panel of `nv`
/// vectors (`k.div_ceil(4)` quads of `nv * 64` bytes); `acc` has room for the tile and is
/// 64-byte aligned; `rows <= MR[nv - 1]`; the CPU supports this file's features.
#[allow(clippy::too_many_arguments)] // the tile geometry plus its A, B, init and output pointers
unsafe fn tile(
    rows: usize,
    nv: usize,
    a: *const i8,
    lda: usize,
    k: usize,
    b: *const u8,
    init: &Init,
    acc: *mut i32,
) {
    // SAFETY: forwarded preconditions; each arm's R equals `rows`, NV equals `nv`.
    unsafe {
        dispatch!(rows, nv, (a, lda, k, b, init, acc),
            1 => [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12],
            2 => [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12],
            3 => [1, 2, 3, 4, 5, 6, 7, 8],
            4 => [1, 2, 3, 4, 5, 6])
    }
}

/// The 4 activation bytes of K quad `q` of one row as a little-endian int32; a partial last
/// quad (`k % 4` bytes) is read byte by byte and zero-filled, so no byte past `k` is read.
///
/// # Safety
/// `p` points at a row of `k` readable bytes; `4 * q < k`.
#[inline(always)]
unsafe fn quad(p: *const i8, q: usize, k: usize) -> i32 {
    // SAFETY: 4q + 4 <= k in the first branch; the loop reads only bytes 4q..k.
    unsafe {
        if 4 * q + 4 <= k {
            (p.add(4 * q) as *const i32).read_unaligned()
        } else {
            let mut v = 0u32;
            for t in 0..k - 4 * q {
                v |= (*p.add(4 * q + t) as u8 as u32) << (8 * t);
            }
            v as i32
        }
    }
}

/// The accumulation of an `R x (NV * 16)` tile, left in registers: a macro rather than a
/// function so that it is always inlined into [`tile_rn`] and [`fused`] (an out-of-line call
/// returns the 24 accumulators through memory). Expands to an unsafe block: the caller
/// guarantees what [`tile`] states for `a`, `lda`, `k`, `b` and `init`.
macro_rules! accumulate {
    ($r:ident, $nv:ident, $a:expr, $lda:expr, $k:expr, $b:expr, $init:expr) => {{
        let (a, lda, k, b, init): (*const i8, usize, usize, *const u8, &Init) = ($a, $lda, $k, $b, $init);
        let mut row0 = [_mm512_setzero_si512(); $nv];
        for (v, x) in row0.iter_mut().enumerate() {
            *x = _mm512_load_si512(init.0[16 * v..].as_ptr() as *const _);
        }
        let mut acc = [row0; $r];
        // SAFETY (whole block): A rows r < R hold k bytes at a + r * lda (read by `quad`, never
        // past k); the panel holds k.div_ceil(4) quads of NV * 64 bytes.
        #[allow(unused_unsafe)]
        unsafe {
            // Row 3j + r through base j + r * lda: few pointer registers, one index per K step
            // (the addressing the f32 AVX-512 kernel measured fastest).
            let mut ap = [a; 4];
            for (j, p) in ap.iter_mut().enumerate() {
                if 3 * j < $r {
                    *p = a.add(3 * j * lda);
                }
            }
            let kq = k.div_ceil(4);
            let mut step = |q: usize, full: bool| {
                let bq = b.add(q * $nv * 64);
                let mut bv = [_mm512_setzero_si512(); $nv];
                for (v, x) in bv.iter_mut().enumerate() {
                    *x = _mm512_loadu_si512(bq.add(v * 64) as *const _);
                }
                for (i, row) in acc.iter_mut().enumerate() {
                    let p = ap[i / 3].add((i % 3) * lda);
                    let w = if full { (p.add(4 * q) as *const i32).read_unaligned() } else { quad(p, q, k) };
                    let av = _mm512_set1_epi32(w);
                    for (v, x) in row.iter_mut().enumerate() {
                        *x = _mm512_dpbusd_epi32(*x, bv[v], av);
                    }
                }
            };
            for q in 0..k / 4 {
                step(q, true);
            }
            if !k.is_multiple_of(4) {
                step(kq - 1, false);
            }
        }
        acc
    }};
}

/// One `R x (NV * 16)` tile over the whole K.
///
/// # Safety
/// See [`tile`] with `rows = R`, `nv = NV`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
unsafe fn tile_rn<const R: usize, const NV: usize>(
    a: *const i8,
    lda: usize,
    k: usize,
    b: *const u8,
    init: &Init,
    out: *mut i32,
) {
    // SAFETY: forwarded (see tile).
    let acc = accumulate!(R, NV, a, lda, k, b, init);
    for (i, row) in acc.iter().enumerate() {
        for (v, x) in row.iter().enumerate() {
            // SAFETY: out has R * NV * 16 values, 64-byte aligned.
            unsafe { _mm512_store_si512(out.add((i * NV + v) * 16) as *mut _, *x) };
        }
    }
}

/// Row sums of up to `ROW_BLOCK` rows, 16 rows per transposing reduction. Short rows share a
/// vector: four rows of `k <= 16` (one per 128-bit lane) or two of `k <= 32` (one per half),
/// which skips the first reduction levels.
///
/// # Safety
/// See [`super::RowSumFn`].
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
unsafe fn rowsums(a: *const i8, lda: usize, k: usize, rows: usize, out: *mut i32) {
    let ones = _mm512_set1_epi8(1);
    let zero = _mm512_setzero_si512();
    let mut g = 0;
    // SAFETY: every load reads inside row r's k bytes (byte-masked), only for rows r < cnt of
    // the group; out has `rows` values and the store is masked to the valid ones.
    unsafe {
        while g < rows {
            let cnt = (rows - g).min(16);
            let row = |r: usize| a.add((g + r) * lda);
            let f = if k <= 16 {
                let mk = ((1u32 << k) - 1) as __mmask16;
                let ld =
                    |r: usize| if r < cnt { _mm_maskz_loadu_epi8(mk, row(r)) } else { _mm_setzero_si128() };
                let mut s = [zero; 4];
                for (j, x) in s.iter_mut().enumerate() {
                    let v = _mm512_castsi128_si512(ld(4 * j));
                    let v = _mm512_inserti32x4::<1>(v, ld(4 * j + 1));
                    let v = _mm512_inserti32x4::<2>(v, ld(4 * j + 2));
                    let v = _mm512_inserti32x4::<3>(v, ld(4 * j + 3));
                    *x = _mm512_dpbusd_epi32(zero, ones, v);
                }
                fold_34(&s)
            } else if k <= 32 {
                let mk = ((1u64 << k) - 1) as __mmask32;
                let ld = |r: usize| {
                    if r < cnt {
                        _mm256_maskz_loadu_epi8(mk, row(r))
                    } else {
                        _mm256_setzero_si256()
                    }
                };
                let mut t = [zero; 8];
                for (i, x) in t.iter_mut().enumerate() {
                    let v = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(ld(2 * i)), ld(2 * i + 1));
                    *x = _mm512_dpbusd_epi32(zero, ones, v);
                }
                fold_34(&fold_2(&t))
            } else {
                // Four rows at a time: four independent vpdpbusd chains instead of one.
                let mut v = [zero; 16];
                for r0 in (0..cnt).step_by(4) {
                    let n4 = (cnt - r0).min(4);
                    let mut s4 = [zero; 4];
                    let mut kk = 0;
                    while kk + 64 <= k {
                        for (i, x) in s4.iter_mut().enumerate().take(n4) {
                            let ld = _mm512_loadu_si512(row(r0 + i).add(kk) as *const _);
                            *x = _mm512_dpbusd_epi32(*x, ones, ld);
                        }
                        kk += 64;
                    }
                    if kk < k {
                        let mk: __mmask64 = (1u64 << (k - kk)) - 1;
                        for (i, x) in s4.iter_mut().enumerate().take(n4) {
                            let ld = _mm512_maskz_loadu_epi8(mk, row(r0 + i).add(kk));
                            *x = _mm512_dpbusd_epi32(*x, ones, ld);
                        }
                    }
                    v[r0..r0 + n4].copy_from_slice(&s4[..n4]);
                }
                fold_34(&fold_2(&fold_1(&v)))
            };
            _mm512_mask_storeu_epi32(out.add(g), lane_mask(cnt), f);
            g += cnt;
        }
    }
}

/// Reduction level 1 (16 rows of 16 partial sums): `t[i] = [x0+x2, x1+x3, y0+y2, y1+y3]` in
/// 128-bit lanes for rows `x = 2i`, `y = 2i + 1`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
fn fold_1(v: &[__m512i; 16]) -> [__m512i; 8] {
    let mut t = [_mm512_setzero_si512(); 8];
    for (i, x) in t.iter_mut().enumerate() {
        let (a, b) = (v[2 * i], v[2 * i + 1]);
        *x = _mm512_add_epi32(
            _mm512_shuffle_i32x4::<0b01_00_01_00>(a, b),
            _mm512_shuffle_i32x4::<0b11_10_11_10>(a, b),
        );
    }
    t
}

/// Reduction level 2: from rows owning two 128-bit lanes each (`2i` low, `2i + 1` high) to
/// `s[j]` whose 128-bit lane `L` holds 4 partial sums of row `4j + L`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
fn fold_2(t: &[__m512i; 8]) -> [__m512i; 4] {
    let mut s = [_mm512_setzero_si512(); 4];
    for (j, x) in s.iter_mut().enumerate() {
        let (a, b) = (t[2 * j], t[2 * j + 1]);
        *x = _mm512_add_epi32(
            _mm512_shuffle_i32x4::<0b10_00_10_00>(a, b),
            _mm512_shuffle_i32x4::<0b11_01_11_01>(a, b),
        );
    }
    s
}

/// Reduction levels 3 and 4: lane `r` of the result is the sum of row `r`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
fn fold_34(s: &[__m512i; 4]) -> __m512i {
    // Level 3: lane L of w0 = [row L, row 4 + L, row L, row 4 + L] partials (w1: rows 8.., 12..).
    let w0 = _mm512_add_epi32(_mm512_unpacklo_epi32(s[0], s[1]), _mm512_unpackhi_epi32(s[0], s[1]));
    let w1 = _mm512_add_epi32(_mm512_unpacklo_epi32(s[2], s[3]), _mm512_unpackhi_epi32(s[2], s[3]));
    // Level 4: element 4L + c is the sum of row 4c + L.
    let f = _mm512_add_epi32(_mm512_unpacklo_epi64(w0, w1), _mm512_unpackhi_epi64(w0, w1));
    let idx = _mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15);
    _mm512_permutexvar_epi32(idx, f)
}

/// See [`super::PanelFn`].
///
/// # Safety
/// As [`super::PanelFn`]; the CPU supports AVX-512 F/BW/VL/DQ and VNNI.
unsafe fn panel(p: &PanelArgs, out: &Out) {
    // SAFETY: forwarded preconditions; the CPU supports this file's features (caller).
    unsafe {
        match p.nv {
            1 => panel_nv::<1>(p, out),
            2 => panel_nv::<2>(p, out),
            3 => panel_nv::<3>(p, out),
            4 => panel_nv::<4>(p, out),
            _ => unreachable!("avx512vnni panel of {} vectors", p.nv),
        }
    }
}

/// One row block over a panel of `NV` vectors: column constants once, then each row tile's
/// accumulation and epilogue.
///
/// # Safety
/// See [`super::PanelFn`], with `p.nv == NV`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
unsafe fn panel_nv<const NV: usize>(p: &PanelArgs, out: &Out) {
    // SAFETY: forwarded; no AMX rows.
    unsafe {
        match *out {
            Out::Q8 { c, ldc, ep } => run_panel(p, &QCols::<NV>::new(p, ep), c, ldc, 0),
            Out::F32 { c, ldc, ep } => run_panel(p, &FCols::<NV>::new(p, ep), c, ldc, 0),
        }
    }
}

/// The epilogue of a panel, int8 or float.
trait Finish<const NV: usize> {
    /// Output element type.
    type T;
    /// The column terms the tiles start from.
    fn colterm(&self) -> &[__m512i; NV];
    /// Finishes `rows` rows of `acc` (row stride `NV * 16`) at global row `i0`.
    ///
    /// # Safety
    /// As [`QCols::finish`].
    unsafe fn finish(
        &self,
        acc: &AccBuf,
        rows: usize,
        rowterm: *const i32,
        i0: usize,
        c: *mut Self::T,
        ldc: usize,
    );
    /// Computes and finishes the `rows`-row tile at block row `i0` in one go when this epilogue
    /// can ([`try_fused`]); false when the caller must run [`tile`] and [`Finish::finish`].
    ///
    /// # Safety
    /// As [`fused`].
    unsafe fn fused_tile(
        &self,
        _rows: usize,
        _p: &PanelArgs,
        _i0: usize,
        _init: &Init,
        _c: *mut Self::T,
        _ldc: usize,
    ) -> bool {
        false
    }
}

impl<const NV: usize> Finish<NV> for QCols<'_, NV> {
    type T = i8;
    fn colterm(&self) -> &[__m512i; NV] {
        &self.colterm
    }
    /// # Safety
    /// As [`Finish::finish`].
    unsafe fn finish(
        &self,
        acc: &AccBuf,
        rows: usize,
        rowterm: *const i32,
        i0: usize,
        c: *mut i8,
        ldc: usize,
    ) {
        // SAFETY: forwarded; the CPU supports this file's features (callers are such code).
        unsafe { QCols::finish(self, acc, rows, rowterm, i0, c, ldc) }
    }
    /// # Safety
    /// As [`Finish::fused_tile`].
    unsafe fn fused_tile(
        &self,
        rows: usize,
        p: &PanelArgs,
        i0: usize,
        init: &Init,
        c: *mut i8,
        ldc: usize,
    ) -> bool {
        // SAFETY: forwarded.
        unsafe { try_fused(self, rows, p, i0, init, c, ldc) }
    }
}

impl<const NV: usize> Finish<NV> for FCols<'_, NV> {
    type T = f32;
    fn colterm(&self) -> &[__m512i; NV] {
        &self.colterm
    }
    /// # Safety
    /// As [`Finish::finish`].
    unsafe fn finish(
        &self,
        acc: &AccBuf,
        rows: usize,
        rowterm: *const i32,
        i0: usize,
        c: *mut f32,
        ldc: usize,
    ) {
        // SAFETY: as above.
        unsafe { FCols::finish(self, acc, rows, rowterm, i0, c, ldc) }
    }
}

/// Runs the first `amx_rows` rows of the block (a multiple of 16) through AMX tiles and the
/// rest through the VNNI register tiles, finishing each tile with `cols`.
///
/// # Safety
/// See [`super::PanelFn`], with `p.nv == NV`; `amx_rows <= p.rows`, and when it is not zero
/// the AMX tile state is configured by [`amx_config`] and the CPU supports AMX-INT8.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
unsafe fn run_panel<const NV: usize, F: Finish<NV>>(
    p: &PanelArgs,
    cols: &F,
    c: *mut F::T,
    ldc: usize,
    amx_rows: usize,
) {
    // SAFETY: the driver's scratch buffer, used by nothing else during this call.
    let acc = unsafe { &mut *p.acc };
    let init = init_of(cols.colterm());
    debug_assert!(!p.rowterm.is_null() && amx_rows.is_multiple_of(16) && amx_rows <= p.rows);
    // SAFETY: the row tiles cover rows 0..p.rows of the block (inside A); accumulators fit
    // AccBuf (16 x NV * 16 for AMX, MR * NV * 16 <= 384 otherwise); the epilogues stay inside
    // the block rows and the panel's ncols columns of the checked output (see PanelFn).
    unsafe {
        for r0 in (0..amx_rows).step_by(16) {
            amx_tile::<NV>(p, r0, &init, acc);
            cols.finish(acc, 16, p.rowterm.add(r0), p.i0 + r0, c, ldc);
        }
        let rest = p.rows - amx_rows;
        let tiles = rest.div_ceil(MR[NV - 1]);
        for t in 0..tiles {
            let (i0, rows) = row_tile(rest, tiles, t);
            let i0 = amx_rows + i0;
            if cols.fused_tile(rows, p, i0, &init, c, ldc) {
                continue;
            }
            tile(rows, NV, p.a.add(i0 * p.lda), p.lda, p.k, p.b, &init, acc.0.as_mut_ptr());
            cols.finish(acc, rows, p.rowterm.add(i0), p.i0 + i0, c, ldc);
        }
    }
}

/// The column terms of a panel as tile initialisers.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
fn init_of<const NV: usize>(colterm: &[__m512i; NV]) -> Init {
    let mut init = Init([0; 64]);
    for (v, x) in colterm.iter().enumerate() {
        // SAFETY: v < NV <= 4, so the 16 values at 16 v are inside the 64-value, 64-byte
        // aligned buffer.
        unsafe { _mm512_store_si512(init.0[16 * v..].as_mut_ptr() as *mut _, *x) };
    }
    init
}

/// How one vector of multipliers is applied.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// Double rounding as one 64-bit add and shift (see [`Mq::apply`]).
    Double,
    /// Double rounding step by step, for vectors with a multiplier of `i32::MIN` (only there
    /// does gemmlowp's SRDHM saturate).
    DoubleExact,
    /// Single rounding whose result always fits int32 (every shift negative).
    Single,
    /// Single rounding with the int32 saturation.
    SingleClamp,
}

/// `MultiplyByQuantizedMultiplier` constants for 16 lanes (per-lane `M` and shift). 64-bit
/// constants `*_e` / `*_o` belong to the even / odd int32 lanes.
#[derive(Clone, Copy)]
struct Mq {
    mode: Mode,
    /// Some lane has a positive shift (double rounding multiplies by `2^shift` first).
    shl: bool,
    /// `zp_out` is already added by the 64-bit constant.
    zp_folded: bool,
    lsh: __m512i,
    m: __m512i,
    m_odd: __m512i,
    k_e: __m512i,
    k_o: __m512i,
    /// `k - D` (the constant for a negative product).
    kn_e: __m512i,
    kn_o: __m512i,
    s_e: __m512i,
    s_o: __m512i,
    // DoubleExact only.
    rsh: __m512i,
    rmask: __m512i,
    rhalf: __m512i,
    sat: __mmask16,
}

impl Mq {
    /// Constants for multipliers `m` and shifts `shift` (each in `-31..=30`; lanes outside
    /// `valid` hold zeros) and output zero point `zp`, folding `zp` into the 64-bit constant
    /// when `fold` and the ranges allow it.
    ///
    /// Double rounding: with `p = (x << left) · M` (64-bit) and `e = max(-shift, 0)`,
    /// `RoundingDivideByPOT(SRDHM(x << left, M), e) = (p + 2^30 + c · 2^31) >> (31 + e)` where
    /// `c = 2^(e-1) - [p < 0]` for `e >= 1` and `c = 0` for `e = 0`: SRDHM is
    /// `t = floor((p + 2^30) / 2^31)` for both signs (gemmlowp's nudge-and-truncate),
    /// RoundingDivideByPOT is `floor((t + 2^(e-1) - [t < 0]) / 2^e)`, nested floors of integer
    /// divisions merge, and `[t < 0]` may be replaced by `[p < 0]`: they differ only where
    /// `t = 0`, and there both give 0. No 64-bit overflow: `|p| < 2^62` unless
    /// `x = M = i32::MIN` (the saturating case, left to [`Mode::DoubleExact`]).
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
    fn new(m: __m512i, shift: __m512i, rounding: Rounding, zp: i32, valid: __mmask16, fold: bool) -> Mq {
        let zero = _mm512_setzero_si512();
        let one = _mm512_set1_epi32(1);
        let lo32 = _mm512_set1_epi64(0xFFFF_FFFF);
        let one64 = _mm512_set1_epi64(1);
        let small_zp = fold && (-128..=128).contains(&zp);
        let zp64 = _mm512_set1_epi64(zp as i64);
        let rsh = _mm512_max_epi32(_mm512_sub_epi32(zero, shift), zero);
        let rmask = _mm512_sub_epi32(_mm512_sllv_epi32(one, rsh), one);
        let lsh = _mm512_and_si512(_mm512_max_epi32(shift, zero), _mm512_set1_epi32(31));
        let mut q = Mq {
            mode: Mode::Double,
            shl: _mm512_test_epi32_mask(lsh, lsh) != 0,
            zp_folded: false,
            lsh,
            m,
            m_odd: _mm512_srli_epi64::<32>(m),
            k_e: zero,
            k_o: zero,
            kn_e: zero,
            kn_o: zero,
            s_e: zero,
            s_o: zero,
            rsh,
            rmask,
            rhalf: _mm512_srli_epi32::<1>(rmask),
            sat: _mm512_cmpeq_epi32_mask(m, _mm512_set1_epi32(i32::MIN)),
        };
        if rounding == Rounding::Single {
            // (x · M + 2^(total - 1)) >> total, total = 31 - shift in 1..=62.
            let total = _mm512_sub_epi32(_mm512_set1_epi32(31), shift);
            q.s_e = _mm512_and_si512(total, lo32);
            q.s_o = _mm512_srli_epi64::<32>(total);
            q.k_e = _mm512_sllv_epi64(one64, _mm512_sub_epi64(q.s_e, one64));
            q.k_o = _mm512_sllv_epi64(one64, _mm512_sub_epi64(q.s_o, one64));
            // |x · M| < 2^62, so a negative shift (total >= 32) keeps the result in int32.
            let clamp = _mm512_mask_cmpge_epi32_mask(valid, shift, zero) != 0;
            q.mode = if clamp { Mode::SingleClamp } else { Mode::Single };
            // Adding zp · 2^total before the shift adds zp after it (no clamp in between).
            if !clamp && small_zp && _mm512_reduce_max_epi32(total) <= 55 {
                q.k_e = _mm512_add_epi64(q.k_e, _mm512_sllv_epi64(zp64, q.s_e));
                q.k_o = _mm512_add_epi64(q.k_o, _mm512_sllv_epi64(zp64, q.s_o));
                q.zp_folded = true;
            }
        } else if q.sat != 0 {
            q.mode = Mode::DoubleExact;
        } else {
            let s = _mm512_add_epi32(rsh, _mm512_set1_epi32(31));
            q.s_e = _mm512_and_si512(s, lo32);
            q.s_o = _mm512_srli_epi64::<32>(s);
            let c30 = _mm512_set1_epi64(1 << 30);
            let c31 = _mm512_set1_epi64(1 << 31);
            let (mut d_e, mut d_o) = (zero, zero);
            for (k, d, e) in [
                (&mut q.k_e, &mut d_e, _mm512_and_si512(rsh, lo32)),
                (&mut q.k_o, &mut d_o, _mm512_srli_epi64::<32>(rsh)),
            ] {
                let pos = _mm512_cmpgt_epi64_mask(e, _mm512_setzero_si512());
                *k = _mm512_add_epi64(c30, _mm512_maskz_sllv_epi64(pos, c30, e));
                *d = _mm512_maskz_mov_epi64(pos, c31);
            }
            // zp · 2^(31 + e) stays below 2^61 for e <= 23, so the sum cannot overflow.
            if small_zp && _mm512_reduce_max_epi32(rsh) <= 23 {
                q.k_e = _mm512_add_epi64(q.k_e, _mm512_sllv_epi64(zp64, q.s_e));
                q.k_o = _mm512_add_epi64(q.k_o, _mm512_sllv_epi64(zp64, q.s_o));
                q.zp_folded = true;
            }
            q.kn_e = _mm512_sub_epi64(q.k_e, d_e);
            q.kn_o = _mm512_sub_epi64(q.k_o, d_o);
        }
        q
    }

    /// Constants for one per-tensor `(M, shift)` (no zero point).
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
    fn splat(ms: (i32, i32), rounding: Rounding) -> Mq {
        Mq::new(_mm512_set1_epi32(ms.0), _mm512_set1_epi32(ms.1), rounding, 0, 0xFFFF, false)
    }

    /// `mbqm(x, M, shift)` per lane as `requant::mbqm_double` / `mbqm_single`, plus `zp` when
    /// `zp_folded`, in this vector's own mode.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
    fn apply(&self, x: __m512i) -> __m512i {
        match self.mode {
            Mode::Double => self.apply_as::<DOUBLE>(x),
            Mode::Single => self.apply_as::<SINGLE>(x),
            Mode::SingleClamp => self.apply_as::<SINGLE_CLAMP>(x),
            Mode::DoubleExact => self.apply_as::<DOUBLE_EXACT>(x),
        }
    }

    /// [`Mq::apply`] in mode `MODE` (one of [`DOUBLE`], [`SINGLE`], [`SINGLE_CLAMP`],
    /// [`DOUBLE_EXACT`], [`DOUBLE_POS`]): valid for this vector when `MODE` is its own mode, or
    /// `SINGLE_CLAMP` for a single-rounding vector, or `DOUBLE_EXACT` for an unfolded
    /// double-rounding one, or `DOUBLE_POS` for a `Double` one whose results are clamped from
    /// `zp_out` up.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
    fn apply_as<const MODE: u8>(&self, x: __m512i) -> __m512i {
        // Even int32 lanes of the 64-bit lanes `e` and `o` (o holds the odd input lanes).
        let idx = _mm512_setr_epi32(0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30);
        match MODE {
            DOUBLE | DOUBLE_POS => {
                let x = if self.shl { _mm512_sllv_epi32(x, self.lsh) } else { x };
                let pe = _mm512_mul_epi32(x, self.m);
                let po = _mm512_mul_epi32(_mm512_shuffle_epi32::<0xF5>(x), self.m_odd);
                let (ke, ko) = if MODE == DOUBLE_POS {
                    (self.k_e, self.k_o)
                } else {
                    // K or K - D by the sign of p, selected bitwise (0xCA: a ? b : c); vector
                    // ops only, as mask-register compares and masked adds cost twice as much.
                    (
                        _mm512_ternarylogic_epi64::<0xCA>(_mm512_srai_epi64::<63>(pe), self.kn_e, self.k_e),
                        _mm512_ternarylogic_epi64::<0xCA>(_mm512_srai_epi64::<63>(po), self.kn_o, self.k_o),
                    )
                };
                let qe = _mm512_srav_epi64(_mm512_add_epi64(pe, ke), self.s_e);
                let qo = _mm512_srav_epi64(_mm512_add_epi64(po, ko), self.s_o);
                _mm512_permutex2var_epi32(qe, idx, qo)
            }
            SINGLE | SINGLE_CLAMP => {
                let pe = _mm512_add_epi64(_mm512_mul_epi32(x, self.m), self.k_e);
                let po =
                    _mm512_add_epi64(_mm512_mul_epi32(_mm512_shuffle_epi32::<0xF5>(x), self.m_odd), self.k_o);
                let mut re = _mm512_srav_epi64(pe, self.s_e);
                let mut ro = _mm512_srav_epi64(po, self.s_o);
                if MODE == SINGLE_CLAMP {
                    let lo = _mm512_set1_epi64(i32::MIN as i64);
                    let hi = _mm512_set1_epi64(i32::MAX as i64);
                    re = _mm512_min_epi64(_mm512_max_epi64(re, lo), hi);
                    ro = _mm512_min_epi64(_mm512_max_epi64(ro, lo), hi);
                }
                _mm512_permutex2var_epi32(re, idx, ro)
            }
            _ => {
                let x = _mm512_sllv_epi32(x, self.lsh);
                let nudge = _mm512_set1_epi64(1 << 30);
                let pe = _mm512_add_epi64(_mm512_mul_epi32(x, self.m), nudge);
                let po = _mm512_add_epi64(_mm512_mul_epi32(_mm512_srli_epi64::<32>(x), self.m_odd), nudge);
                let t =
                    _mm512_mask_blend_epi32(0xAAAA, _mm512_srli_epi64::<31>(pe), _mm512_slli_epi64::<1>(po));
                let sat = _mm512_mask_cmpeq_epi32_mask(self.sat, x, _mm512_set1_epi32(i32::MIN));
                let t = _mm512_mask_mov_epi32(t, sat, _mm512_set1_epi32(i32::MAX));
                // RoundingDivideByPOT(t, right): (t >> e) + (rem > (mask >> 1) + (t < 0)).
                let rem = _mm512_and_si512(t, self.rmask);
                let thr = _mm512_sub_epi32(self.rhalf, _mm512_srai_epi32::<31>(t));
                let r = _mm512_srav_epi32(t, self.rsh);
                _mm512_mask_add_epi32(r, _mm512_cmpgt_epi32_mask(rem, thr), r, _mm512_set1_epi32(1))
            }
        }
    }
}

/// Modes of [`Mq::apply_as`].
const DOUBLE: u8 = 0;
const SINGLE: u8 = 1;
const SINGLE_CLAMP: u8 = 2;
const DOUBLE_EXACT: u8 = 3;
/// [`DOUBLE`] with the constant of a non-negative product for every lane, for panels whose
/// output clamp starts at or above `zp_out` (ReLU, ReLU6): a negative `x` gives a result of
/// at most 0 with either constant (`M > 0`, so `t <= 0`, and the rounding of `t <= 0` stays
/// `<= 0`), and the clamp maps every result `<= 0` to `act_min`. Saves the sign selection.
const DOUBLE_POS: u8 = 4;

/// The fused ADD (`AddParams::apply`) for 16 lanes.
struct AddK {
    zp_a: __m512i,
    zp_b: __m512i,
    zp_out: __m512i,
    lo: __m512i,
    hi: __m512i,
    ls: __m128i,
    qa: Mq,
    qb: Mq,
    qo: Mq,
    /// The `ADD_*` mode all three multipliers can run in.
    mode: u8,
}

/// Add modes of [`QCols::rows`]: no fused add, or the add's multipliers all in [`DOUBLE`] or
/// all in [`SINGLE_CLAMP`], or each in its own mode (chosen per call).
const ADD_NONE: u8 = 254;
const ADD_DYNAMIC: u8 = 255;

impl AddK {
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
    fn new(p: &AddParams) -> AddK {
        AddK {
            zp_a: _mm512_set1_epi32(p.zp_a),
            zp_b: _mm512_set1_epi32(p.zp_b),
            zp_out: _mm512_set1_epi32(p.zp_out),
            lo: _mm512_set1_epi32(p.act_min),
            hi: _mm512_set1_epi32(p.act_max),
            ls: _mm_cvtsi32_si128(p.left_shift),
            qa: Mq::splat(p.mul_a, p.rounding),
            qb: Mq::splat(p.mul_b, p.rounding),
            qo: Mq::splat(p.mul_out, p.rounding),
            mode: ADD_DYNAMIC,
        }
        .with_mode()
    }

    /// Sets `mode`: every single-rounding multiplier can run as [`SINGLE_CLAMP`], double
    /// rounding ones as [`DOUBLE`] unless one needs the exact path.
    fn with_mode(mut self) -> AddK {
        let q = [self.qa.mode, self.qb.mode, self.qo.mode];
        self.mode = if q.iter().all(|&m| m == Mode::Double) {
            DOUBLE
        } else if q.iter().all(|&m| matches!(m, Mode::Single | Mode::SingleClamp)) {
            SINGLE_CLAMP
        } else {
            ADD_DYNAMIC
        };
        self
    }

    /// [`AddK::apply`] with all three multipliers in mode `AM` (or each in its own for
    /// [`ADD_DYNAMIC`]).
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
    fn apply_as<const AM: u8>(&self, qa: __m512i, qb: __m512i) -> __m512i {
        if AM == ADD_DYNAMIC {
            return self.apply(qa, qb);
        }
        let a = self.qa.apply_as::<AM>(_mm512_sll_epi32(_mm512_sub_epi32(qa, self.zp_a), self.ls));
        let b = self.qb.apply_as::<AM>(_mm512_sll_epi32(_mm512_sub_epi32(qb, self.zp_b), self.ls));
        let s = self.qo.apply_as::<AM>(_mm512_add_epi32(a, b));
        _mm512_min_epi32(_mm512_max_epi32(_mm512_add_epi32(s, self.zp_out), self.lo), self.hi)
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
    fn apply(&self, qa: __m512i, qb: __m512i) -> __m512i {
        let a = self.qa.apply(_mm512_sll_epi32(_mm512_sub_epi32(qa, self.zp_a), self.ls));
        let b = self.qb.apply(_mm512_sll_epi32(_mm512_sub_epi32(qb, self.zp_b), self.ls));
        let s = self.qo.apply(_mm512_add_epi32(a, b));
        _mm512_min_epi32(_mm512_max_epi32(_mm512_add_epi32(s, self.zp_out), self.lo), self.hi)
    }
}

/// Mask of the valid lanes of vector `v` of a panel with `ncols` valid columns.
#[inline]
fn vec_mask(ncols: usize, v: usize) -> __mmask16 {
    lane_mask(ncols.saturating_sub(16 * v).min(16))
}

/// The int8 epilogue's constants for the `NV` vectors of one panel.
struct QCols<'a, const NV: usize> {
    j0: usize,
    mask: [__mmask16; NV],
    store: __mmask64,
    /// All `NV * 16` columns are valid (unmasked stores).
    full: bool,
    colterm: [__m512i; NV],
    mq: [Mq; NV],
    /// The mode all vectors of the panel run in, and whether all fold `zp_out`.
    mode: u8,
    fold: bool,
    zp: __m512i,
    lo: __m512i,
    hi: __m512i,
    lo8: __m512i,
    hi8: __m512i,
    /// The clamp is narrower than int8 (applied to the packed bytes).
    clamp8: bool,
    add: Option<(AddK, *const i8, usize)>,
    _ep: std::marker::PhantomData<&'a ()>,
}

impl<'a, const NV: usize> QCols<'a, NV> {
    /// # Safety
    /// `p` and `ep` as for [`super::PanelFn`] (columns `j0..j0 + ncols` are inside bias, the
    /// multiplier tables and the residual).
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
    unsafe fn new(p: &PanelArgs, ep: &'a QEpilogue) -> QCols<'a, NV> {
        let rq = ep.requant;
        let per_ch = rq.multiplier.len() > 1;
        let zp_in = _mm512_set1_epi32(ep.zp_in);
        let mut mask = [0; NV];
        let mut colterm = [_mm512_setzero_si512(); NV];
        let mut mq = [Mq::splat((0, 0), rq.rounding); NV];
        let build = |v: usize, fold: bool| {
            let mk = vec_mask(p.ncols, v);
            let j = p.j0 + 16 * v;
            let (m, s) = if per_ch {
                // SAFETY: masked loads touch only columns < j0 + ncols <= n of the tables
                // (length >= n when per channel).
                unsafe {
                    (
                        _mm512_maskz_loadu_epi32(mk, rq.multiplier.as_ptr().wrapping_add(j)),
                        _mm512_maskz_loadu_epi32(mk, rq.shift.as_ptr().wrapping_add(j)),
                    )
                }
            } else {
                (_mm512_set1_epi32(rq.multiplier[0]), _mm512_set1_epi32(rq.shift[0]))
            };
            Mq::new(m, s, rq.rounding, rq.zp_out, mk, fold)
        };
        // SAFETY: masked loads touch only columns < j0 + ncols <= n of bias; colsum is
        // zero-padded to whole vectors.
        unsafe {
            for v in 0..NV {
                let mk = vec_mask(p.ncols, v);
                mask[v] = mk;
                let bias = _mm512_maskz_loadu_epi32(mk, ep.bias.as_ptr().wrapping_add(p.j0 + 16 * v));
                let cs = _mm512_loadu_si512(p.colsum.add(16 * v) as *const _);
                colterm[v] = _mm512_sub_epi32(bias, _mm512_mullo_epi32(zp_in, cs));
                mq[v] = build(v, true);
            }
        }
        // One mode for the whole panel (so that the row loop is straight-line code).
        let exact = mq.iter().any(|q| q.mode == Mode::DoubleExact);
        let clamp = mq.iter().any(|q| q.mode == Mode::SingleClamp);
        let fold = mq.iter().all(|q| q.zp_folded) && !exact && !clamp;
        if !fold && mq.iter().any(|q| q.zp_folded) {
            for (v, q) in mq.iter_mut().enumerate() {
                *q = build(v, false);
            }
        }
        let mode = match rq.rounding {
            Rounding::Single if clamp => SINGLE_CLAMP,
            Rounding::Single => SINGLE,
            Rounding::Double if exact => DOUBLE_EXACT,
            Rounding::Double if rq.act_min >= rq.zp_out => DOUBLE_POS,
            Rounding::Double => DOUBLE,
        };
        let store = if p.ncols >= 64 { !0 } else { (1u64 << p.ncols) - 1 };
        QCols {
            j0: p.j0,
            mask,
            store,
            full: p.ncols == 16 * NV,
            colterm,
            mq,
            mode,
            fold,
            zp: _mm512_set1_epi32(rq.zp_out),
            lo: _mm512_set1_epi32(rq.act_min),
            hi: _mm512_set1_epi32(rq.act_max),
            // act_min / act_max are in [-128, 127] (checked by qgemm).
            lo8: _mm512_set1_epi8(rq.act_min as i8),
            hi8: _mm512_set1_epi8(rq.act_max as i8),
            clamp8: rq.act_min > -128 || rq.act_max < 127,
            add: ep.add.map(|a| (AddK::new(a.params), a.residual.as_ptr(), a.ld)),
            _ep: std::marker::PhantomData,
        }
    }

    /// Requantises `rows` rows of `acc` (row stride `NV * 16`) and stores them at global row
    /// `i0`, columns `j0..j0 + ncols` of `c`.
    ///
    /// # Safety
    /// `rowterm` has `rows` values; rows `i0..i0 + rows` and the panel's columns are inside
    /// `c` (stride `ldc`) and the residual.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
    unsafe fn finish(
        &self,
        acc: &AccBuf,
        rows: usize,
        rowterm: *const i32,
        i0: usize,
        c: *mut i8,
        ldc: usize,
    ) {
        let args = (acc, rows, rowterm, i0, c, ldc);
        // SAFETY: forwarded; each instantiation's mode and fold match the panel's.
        unsafe {
            let am = self.add.as_ref().map_or(ADD_NONE, |(k, _, _)| k.mode);
            match (self.mode, self.fold, am) {
                (DOUBLE, true, ADD_NONE) => self.rows::<DOUBLE, true, ADD_NONE>(args),
                (DOUBLE, false, ADD_NONE) => self.rows::<DOUBLE, false, ADD_NONE>(args),
                (DOUBLE_POS, true, ADD_NONE) => self.rows::<DOUBLE_POS, true, ADD_NONE>(args),
                (DOUBLE_POS, false, ADD_NONE) => self.rows::<DOUBLE_POS, false, ADD_NONE>(args),
                (SINGLE, true, ADD_NONE) => self.rows::<SINGLE, true, ADD_NONE>(args),
                (SINGLE, false, ADD_NONE) => self.rows::<SINGLE, false, ADD_NONE>(args),
                (SINGLE_CLAMP, _, ADD_NONE) => self.rows::<SINGLE_CLAMP, false, ADD_NONE>(args),
                (DOUBLE_EXACT, _, ADD_NONE) => self.rows::<DOUBLE_EXACT, false, ADD_NONE>(args),
                // Residual layers: the common pairings with the add in the same rounding.
                (DOUBLE, true, DOUBLE) => self.rows::<DOUBLE, true, DOUBLE>(args),
                (DOUBLE, false, DOUBLE) => self.rows::<DOUBLE, false, DOUBLE>(args),
                (DOUBLE_POS, true, DOUBLE) => self.rows::<DOUBLE_POS, true, DOUBLE>(args),
                (DOUBLE_POS, false, DOUBLE) => self.rows::<DOUBLE_POS, false, DOUBLE>(args),
                (SINGLE, true, SINGLE_CLAMP) => self.rows::<SINGLE, true, SINGLE_CLAMP>(args),
                (SINGLE, false, SINGLE_CLAMP) => self.rows::<SINGLE, false, SINGLE_CLAMP>(args),
                (SINGLE_CLAMP, _, SINGLE_CLAMP) => self.rows::<SINGLE_CLAMP, false, SINGLE_CLAMP>(args),
                // Anything else with an add: the add picks its modes per call.
                (DOUBLE | DOUBLE_POS, true, _) => self.rows::<DOUBLE, true, ADD_DYNAMIC>(args),
                (DOUBLE | DOUBLE_POS, false, _) => self.rows::<DOUBLE, false, ADD_DYNAMIC>(args),
                (SINGLE, true, _) => self.rows::<SINGLE, true, ADD_DYNAMIC>(args),
                (SINGLE, false, _) => self.rows::<SINGLE, false, ADD_DYNAMIC>(args),
                (SINGLE_CLAMP, _, _) => self.rows::<SINGLE_CLAMP, false, ADD_DYNAMIC>(args),
                (_, _, _) => self.rows::<DOUBLE_EXACT, false, ADD_DYNAMIC>(args),
            }
        }
    }

    /// [`QCols::finish`] for one mode, zero-point folding and add mode (`ADD`: [`ADD_NONE`] or
    /// the mode of [`AddK::apply_as`]).
    ///
    /// # Safety
    /// As [`QCols::finish`]; `MODE`, `FOLD` and `ADD` are the panel's.
    #[allow(clippy::needless_range_loop)] // v indexes y, mq and mask together
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
    unsafe fn rows<const MODE: u8, const FOLD: bool, const ADD: u8>(
        &self,
        (acc, rows, rowterm, i0, c, ldc): (&AccBuf, usize, *const i32, usize, *mut i8, usize),
    ) {
        // SAFETY: acc holds rows x NV vectors; every access to c and the residual is masked to
        // the panel's valid columns of rows inside the block.
        unsafe {
            for r in 0..rows {
                let rt = _mm512_set1_epi32(*rowterm.add(r));
                let row = i0 + r;
                let mut y = [_mm512_setzero_si512(); 4];
                for v in 0..NV {
                    // The tile started from the column term; add the row term.
                    let a = _mm512_load_si512(acc.0.as_ptr().add((r * NV + v) * 16) as *const _);
                    let q = self.mq[v].apply_as::<MODE>(_mm512_add_epi32(a, rt));
                    y[v] = if FOLD { q } else { _mm512_add_epi32(q, self.zp) };
                }
                if ADD != ADD_NONE {
                    let Some((k, res, ld)) = &self.add else { unreachable!() };
                    for v in 0..NV {
                        let rp = res.add(row * ld + self.j0 + 16 * v);
                        let rv = _mm512_cvtepi8_epi32(_mm_maskz_loadu_epi8(self.mask[v], rp));
                        let yc = _mm512_min_epi32(_mm512_max_epi32(y[v], self.lo), self.hi);
                        y[v] = k.apply_as::<ADD>(yc, rv);
                    }
                }
                self.store_row(y, c.add(row * ldc + self.j0), ADD == ADD_NONE && self.clamp8);
            }
        }
    }

    /// Packs the `NV` int32 vectors of one output row to int8 (saturating; then the narrow
    /// clamp when `clamp`) and stores the panel's valid columns at `cp`.
    ///
    /// # Safety
    /// `cp` points at the row's first panel column, with `ncols` writable bytes.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
    unsafe fn store_row(&self, y: [__m512i; 4], cp: *mut i8, clamp: bool) {
        // SAFETY: every store is masked to (or exactly) the panel's ncols valid bytes.
        unsafe {
            if NV == 1 {
                // Saturating int32 -> int8 of one vector.
                let mut b = _mm512_cvtsepi32_epi8(y[0]);
                if clamp {
                    b = _mm_min_epi8(
                        _mm_max_epi8(b, _mm512_castsi512_si128(self.lo8)),
                        _mm512_castsi512_si128(self.hi8),
                    );
                }
                if self.full {
                    _mm_storeu_si128(cp as *mut __m128i, b);
                } else {
                    _mm_mask_storeu_epi8(cp, self.store as __mmask16, b);
                }
                return;
            }
            // Saturating packs: int32 -> int16 -> int8, then dwords back in column order.
            let perm = _mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15);
            let p01 = _mm512_packs_epi32(y[0], y[1]);
            let p23 = if NV > 2 { _mm512_packs_epi32(y[2], y[3]) } else { p01 };
            let mut b = _mm512_permutexvar_epi32(perm, _mm512_packs_epi16(p01, p23));
            if clamp {
                b = _mm512_min_epi8(_mm512_max_epi8(b, self.lo8), self.hi8);
            }
            if NV == 2 {
                let b = _mm512_castsi512_si256(b);
                if self.full {
                    _mm256_storeu_si256(cp as *mut __m256i, b);
                } else {
                    _mm256_mask_storeu_epi8(cp, self.store as __mmask32, b);
                }
            } else if self.full && NV == 4 {
                _mm512_storeu_si512(cp as *mut _, b);
            } else {
                _mm512_mask_storeu_epi8(cp, self.store, b);
            }
        }
    }
}

/// A register tile with the int8 epilogue applied straight to its accumulators (no round trip
/// through the scratch buffer): `R` rows at block row `i0`, mode `MODE`, no fused add.
///
/// # Safety
/// As [`tile`] for rows `i0..i0 + R` of the block and [`QCols::finish`] for the output;
/// `MODE` and `FOLD` are the panel's and the panel has no add.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
unsafe fn fused<const R: usize, const NV: usize, const MODE: u8, const FOLD: bool>(
    cols: &QCols<NV>,
    p: &PanelArgs,
    i0: usize,
    init: &Init,
    c: *mut i8,
    ldc: usize,
) {
    // SAFETY: forwarded (see above).
    unsafe {
        let acc = accumulate!(R, NV, p.a.add(i0 * p.lda), p.lda, p.k, p.b, init);
        for (r, row) in acc.iter().enumerate() {
            let rt = _mm512_set1_epi32(*p.rowterm.add(i0 + r));
            let mut y = [_mm512_setzero_si512(); 4];
            for (yv, (x, q)) in y.iter_mut().zip(row.iter().zip(&cols.mq)) {
                let t = q.apply_as::<MODE>(_mm512_add_epi32(*x, rt));
                *yv = if FOLD { t } else { _mm512_add_epi32(t, cols.zp) };
            }
            cols.store_row(y, c.add((p.i0 + i0 + r) * ldc + cols.j0), cols.clamp8);
        }
    }
}

/// Runs the row tile at block row `i0` through [`fused`] when it has a full or one-short height
/// and the panel a fast mode and no add; returns false (nothing done) otherwise.
///
/// # Safety
/// As [`fused`], except that `R`, `MODE` and `FOLD` are chosen here.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
unsafe fn try_fused<const NV: usize>(
    cols: &QCols<NV>,
    rows: usize,
    p: &PanelArgs,
    i0: usize,
    init: &Init,
    c: *mut i8,
    ldc: usize,
) -> bool {
    if cols.add.is_some() {
        return false;
    }
    macro_rules! go {
        ($nv:literal, $r:literal) => {{
            // SAFETY: NV == $nv in this arm, so QCols<NV> and QCols<$nv> are the same type.
            let q = unsafe { &*(cols as *const QCols<NV> as *const QCols<$nv>) };
            // SAFETY: forwarded; the mode and fold of each arm are the panel's.
            unsafe {
                match (q.mode, q.fold) {
                    (DOUBLE, true) => fused::<$r, $nv, DOUBLE, true>(q, p, i0, init, c, ldc),
                    (DOUBLE, false) => fused::<$r, $nv, DOUBLE, false>(q, p, i0, init, c, ldc),
                    (DOUBLE_POS, true) => fused::<$r, $nv, DOUBLE_POS, true>(q, p, i0, init, c, ldc),
                    (DOUBLE_POS, false) => fused::<$r, $nv, DOUBLE_POS, false>(q, p, i0, init, c, ldc),
                    (SINGLE, true) => fused::<$r, $nv, SINGLE, true>(q, p, i0, init, c, ldc),
                    (SINGLE, false) => fused::<$r, $nv, SINGLE, false>(q, p, i0, init, c, ldc),
                    _ => return false,
                }
            }
            true
        }};
    }
    match (NV, rows) {
        (1, 12) => go!(1, 12),
        (1, 11) => go!(1, 11),
        (2, 12) => go!(2, 12),
        (2, 11) => go!(2, 11),
        (3, 8) => go!(3, 8),
        (3, 7) => go!(3, 7),
        (4, 6) => go!(4, 6),
        (4, 5) => go!(4, 5),
        _ => false,
    }
}

/// The float epilogue's constants for the `NV` vectors of one panel.
struct FCols<'a, const NV: usize> {
    j0: usize,
    mask: [__mmask16; NV],
    scale: [__m512; NV],
    bias: [__m512; NV],
    colterm: [__m512i; NV],
    lo: __m512,
    hi: __m512,
    residual: Option<(&'a [f32], usize)>,
}

impl<'a, const NV: usize> FCols<'a, NV> {
    /// # Safety
    /// `p` and `ep` as for [`super::PanelFn`].
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
    unsafe fn new(p: &PanelArgs, ep: &'a HybridEpilogue) -> FCols<'a, NV> {
        let zp = _mm512_set1_epi32(ep.a_zp);
        let a_scale = _mm512_set1_ps(ep.a_scale);
        let mut f = FCols {
            j0: p.j0,
            mask: [0; NV],
            scale: [_mm512_setzero_ps(); NV],
            bias: [_mm512_setzero_ps(); NV],
            colterm: [_mm512_setzero_si512(); NV],
            lo: _mm512_set1_ps(ep.act.bounds().0),
            hi: _mm512_set1_ps(ep.act.bounds().1),
            residual: ep.residual,
        };
        // SAFETY: masked loads touch only columns < j0 + ncols <= n of w_scale and bias
        // (length >= n); colsum is zero-padded to whole vectors.
        unsafe {
            for v in 0..NV {
                let mk = vec_mask(p.ncols, v);
                let j = p.j0 + 16 * v;
                f.mask[v] = mk;
                f.scale[v] =
                    _mm512_mul_ps(a_scale, _mm512_maskz_loadu_ps(mk, ep.w_scale.as_ptr().wrapping_add(j)));
                f.bias[v] = _mm512_maskz_loadu_ps(mk, ep.bias.as_ptr().wrapping_add(j));
                let cs = _mm512_loadu_si512(p.colsum.add(16 * v) as *const _);
                f.colterm[v] = _mm512_sub_epi32(_mm512_setzero_si512(), _mm512_mullo_epi32(zp, cs));
            }
        }
        f
    }

    /// Rescales `rows` rows of `acc` and stores them at global row `i0`.
    ///
    /// # Safety
    /// As [`QCols::finish`].
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
    unsafe fn finish(
        &self,
        acc: &AccBuf,
        rows: usize,
        rowterm: *const i32,
        i0: usize,
        c: *mut f32,
        ldc: usize,
    ) {
        // SAFETY: as in QCols::finish.
        unsafe {
            for r in 0..rows {
                let rt = _mm512_set1_epi32(*rowterm.add(r));
                let row = i0 + r;
                for v in 0..NV {
                    let a = _mm512_load_si512(acc.0.as_ptr().add((r * NV + v) * 16) as *const _);
                    let x = _mm512_add_epi32(a, rt);
                    let mut y =
                        _mm512_add_ps(_mm512_mul_ps(_mm512_cvtepi32_ps(x), self.scale[v]), self.bias[v]);
                    let j = self.j0 + 16 * v;
                    if let Some((res, ld)) = self.residual {
                        y = _mm512_add_ps(
                            y,
                            _mm512_maskz_loadu_ps(self.mask[v], res.as_ptr().add(row * ld + j)),
                        );
                    }
                    // max(lo, y) / min(hi, y) return y for NaN and for equal zeros, as
                    // Activation::apply does.
                    y = _mm512_min_ps(self.hi, _mm512_max_ps(self.lo, y));
                    _mm512_mask_storeu_ps(c.add(row * ldc + j), self.mask[v], y);
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// AMX-INT8.

/// `i8_gemm_16x64c4_amx`: AMX-INT8 `tdpbsud` (signed `A` x unsigned flipped `B`, the same
/// packed layout, row sums and epilogues as the AVX-512 VNNI variant) on 16-row x 16-column
/// tiles over 64-byte K blocks; rows past the last multiple of 16, and whole blocks when
/// `k < AMX_MIN_K`, use the VNNI register tiles.
///
/// Why it wins on long reductions: one `tdpbsud` is 16 x 16 x 64 MACs (16 `vpdpbusd`), so the
/// accumulation almost vanishes and the (exact, vectorised) requantisation is what remains:
/// 1.3-2.1x the VNNI variant at `k >= 144` on the development VM (e.g. 49 x 320 x 1280: ~590
/// vs ~270 GMAC/s), equal below `k = 64`. Needs the Linux
/// `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)` permission, requested once (process
/// wide) by its [`QGemmVariant::is_supported`]; each panel call configures the tiles and
/// releases them before returning, so no tile state outlives a call. Opt-in: see
/// `AMX_BY_DEFAULT` in the parent module.
pub(super) const VARIANT_AMX: QGemmVariant = QGemmVariant {
    name: "i8_gemm_16x64c4_amx",
    isa: Isa::Avx512,
    mr: 16,
    nr: 64,
    extra: amx_ready,
    imp: super::Impl::Simd(&SIMD_AMX),
};

/// The last AMX block of `B` may read up to 16 quads of 256 bytes past the panels.
const SIMD_AMX: Simd = Simd {
    layout: Layout::Vnni,
    lanes: 16,
    max_nv: 4,
    panel: panel_amx,
    rowsums,
    widen: None,
    pad: 16 * 256,
};

/// Below this reduction length the VNNI tiles are used (a 64-byte AMX block would be mostly
/// padding).
const AMX_MIN_K: usize = 64;

/// AVX-512 VNNI, AMX-TILE and AMX-INT8 are present and the kernel granted the tile state.
fn amx_ready() -> bool {
    static READY: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *READY.get_or_init(|| has_vnni() && cpu_has_amx_int8() && request_amx())
}

/// CPUID leaf 7: AMX-TILE (EDX bit 24) and AMX-INT8 (EDX bit 25).
fn cpu_has_amx_int8() -> bool {
    #[allow(unused_unsafe)] // __cpuid_count is an unsafe fn on older toolchains
    // SAFETY: CPUID exists on every x86-64 CPU; leaf 7 sub-leaf 0 is defined on all of them
    // (reserved leaves read as zero).
    let r = unsafe { __cpuid_count(7, 0) };
    (r.edx >> 24) & 3 == 3
}

/// Asks Linux for permission to use the AMX tile data state (`arch_prctl(ARCH_REQ_XCOMP_PERM,
/// XFEATURE_XTILEDATA)`); true when granted.
#[cfg(target_os = "linux")]
fn request_amx() -> bool {
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: this system call only records, for this process, that it may use the AMX tile
    // state (the kernel then enlarges the signal frames it saves); it reads and writes no
    // memory of ours. `syscall` clobbers rcx and r11, declared below.
    unsafe {
        std::arch::asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack),
        );
    }
    ret == 0
}

#[cfg(not(target_os = "linux"))]
fn request_amx() -> bool {
    false
}

/// The tile configuration: palette 1, all eight tiles 16 rows x 64 bytes.
#[repr(C, align(64))]
struct TileCfg([u8; 64]);

/// Configures the tiles on creation and releases them (`tilerelease`) on drop.
struct TileGuard;

impl TileGuard {
    /// # Safety
    /// The CPU supports AMX-TILE and the process has the tile-data permission.
    unsafe fn new() -> TileGuard {
        let mut cfg = TileCfg([0; 64]);
        cfg.0[0] = 1;
        for t in 0..8 {
            cfg.0[16 + 2 * t] = 64;
            cfg.0[48 + t] = 16;
        }
        // SAFETY: cfg is a valid 64-byte palette-1 configuration (caller: AMX available).
        unsafe { std::arch::asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly)) };
        TileGuard
    }
}

impl Drop for TileGuard {
    fn drop(&mut self) {
        // SAFETY: tiles were configured by new (so AMX is available); tilerelease only returns
        // the tile state to its initial state.
        unsafe { std::arch::asm!("tilerelease", options(nostack, nomem)) };
    }
}

/// See [`super::PanelFn`].
///
/// # Safety
/// As [`super::PanelFn`]; the CPU supports AVX-512 VNNI and AMX-INT8 and the tile permission
/// is granted.
unsafe fn panel_amx(p: &PanelArgs, out: &Out) {
    // SAFETY: forwarded preconditions; the CPU supports AVX-512 VNNI and AMX-INT8 and the
    // permission was granted (the variant's is_supported, checked by qgemm).
    unsafe {
        match p.nv {
            1 => panel_amx_nv::<1>(p, out),
            2 => panel_amx_nv::<2>(p, out),
            3 => panel_amx_nv::<3>(p, out),
            4 => panel_amx_nv::<4>(p, out),
            _ => unreachable!("amx panel of {} vectors", p.nv),
        }
    }
}

/// [`panel_nv`] with the rows up to the last multiple of 16 on AMX.
///
/// # Safety
/// See [`panel_amx`].
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
unsafe fn panel_amx_nv<const NV: usize>(p: &PanelArgs, out: &Out) {
    let amx_rows = if p.k >= AMX_MIN_K { p.rows / 16 * 16 } else { 0 };
    // SAFETY: AMX is available (caller) and configured by the guard for the AMX rows.
    unsafe {
        let _tiles = (amx_rows > 0).then(|| TileGuard::new());
        match *out {
            Out::Q8 { c, ldc, ep } => run_panel(p, &QCols::<NV>::new(p, ep), c, ldc, amx_rows),
            Out::F32 { c, ldc, ep } => run_panel(p, &FCols::<NV>::new(p, ep), c, ldc, amx_rows),
        }
    }
}

/// `tileloadd tmm{T}, [base + stride * row]` for the 16 rows.
macro_rules! tileload {
    ($t:literal, $base:expr, $stride:expr) => {
        std::arch::asm!(
            concat!("tileloadd tmm", $t, ", [{b} + {s} * 1]"),
            b = in(reg) $base,
            s = in(reg) $stride,
            options(nostack, readonly)
        )
    };
}

/// `tdpbsud tmm{C}, tmm0, tmm{B}`.
macro_rules! tdp {
    ($c:literal, $b:literal) => {
        std::arch::asm!(concat!("tdpbsud tmm", $c, ", tmm0, tmm", $b), options(nostack, nomem))
    };
}

/// `tilestored [base + stride * row], tmm{T}`.
macro_rules! tilestore {
    ($t:literal, $base:expr, $stride:expr) => {
        std::arch::asm!(
            concat!("tilestored [{b} + {s} * 1], tmm", $t),
            b = in(reg) $base,
            s = in(reg) $stride,
            options(nostack)
        )
    };
}

/// One 16 x (NV * 16) AMX tile over the whole K: tmm0 holds 16 rows x 64 bytes of `A`,
/// tmm1..=tmm3 the 16 quads x 16 columns of `B` of one vector, tmm4.. the accumulators
/// (started from the column term by a stride-0 load of `init`).
///
/// # Safety
/// Rows `r0..r0 + 16` of the block are inside `A`; the panel with `s.pad` bytes after the
/// packed data is readable for `k.div_ceil(64) * 16` quads; tiles are configured
/// ([`TileGuard`]) and AMX-INT8 is available.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vnni")]
unsafe fn amx_tile<const NV: usize>(p: &PanelArgs, r0: usize, init: &Init, acc: &mut AccBuf) {
    let bstride = NV * 64;
    let cstride = NV * 64;
    // SAFETY (whole body): A rows r0.. r0 + 16 hold k bytes at stride lda; whole 64-byte
    // blocks of them are read directly, the tail block is copied into a zero-padded buffer
    // byte-masked; B blocks of 16 quads lie inside the panel or, for the tail block, inside the
    // panel plus the following panels or the AMX padding (their products meet zero
    // activations); acc holds 16 rows of NV * 16 values.
    unsafe {
        let a = p.a.add(r0 * p.lda);
        let ip = init.0.as_ptr();
        macro_rules! each_v {
            ($body:ident) => {
                $body!(4, 1, 0);
                if NV > 1 {
                    $body!(5, 2, 1);
                }
                if NV > 2 {
                    $body!(6, 3, 2);
                }
                if NV > 3 {
                    $body!(7, 1, 3);
                }
            };
        }
        macro_rules! load_c {
            ($c:literal, $b:literal, $v:literal) => {
                tileload!($c, ip.add(16 * $v), 0usize)
            };
        }
        each_v!(load_c);
        let blocks = p.k / 64;
        let block = |a_blk: *const i8, a_stride: usize, q0: usize| {
            tileload!(0, a_blk, a_stride);
            let bq = p.b.add(q0 * bstride);
            macro_rules! mac {
                ($c:literal, $b:literal, $v:literal) => {{
                    tileload!($b, bq.add(64 * $v), bstride);
                    tdp!($c, $b);
                }};
            }
            each_v!(mac);
        };
        for kb in 0..blocks {
            block(a.add(64 * kb), p.lda, 16 * kb);
        }
        let tail = p.k % 64;
        if tail != 0 {
            let mut buf = [_mm512_setzero_si512(); 16];
            let mk: __mmask64 = (1u64 << tail) - 1;
            for (r, x) in buf.iter_mut().enumerate() {
                *x = _mm512_maskz_loadu_epi8(mk, a.add(r * p.lda + 64 * blocks));
            }
            block(buf.as_ptr() as *const i8, 64, 16 * blocks);
        }
        let cp = acc.0.as_mut_ptr();
        macro_rules! store_c {
            ($c:literal, $b:literal, $v:literal) => {
                tilestore!($c, cp.add(16 * $v), cstride)
            };
        }
        each_v!(store_c);
    }
}
