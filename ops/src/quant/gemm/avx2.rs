//! AVX2 variants (8 int32 lanes): `i8_gemm_6x16c2_avx2` (AVX2 without VNNI) multiplies int16
//! pairs with `vpmaddwd`, and `i8_gemm_6x16c4_avxvnni` uses ymm `vpdpbusd` on flipped weights
//! like the AVX-512 VNNI variant. Both share the 8-lane requantisation below.
//!
//! # Why int16 pairs on plain AVX2
//! Without VNNI every exact int8 product goes through a 16-bit multiply: `vpmaddwd` (int16
//! pairs to int32, 16 MACs) or `vpmaddubsw` (u8 x s8 pairs to saturating int16, 32 MACs) whose
//! int16 sums then need a second `vpmaddwd` against ones to widen. `vpmaddubsw` is exact only
//! with the sign trick (`|a|` as u8 times `b` carrying `a`'s sign, pair sums <= 2 * 128 * 127)
//! and that costs a `vpsignb` per row and vector, so both routes need two multiply-port
//! instructions per 32 MACs (Zen 3 runs two per cycle) and the int16 route needs fewer other
//! operations: one `vpaddd` per `vpmaddwd`, and the activation operand is a single
//! `vpbroadcastd` load of an int16 pair, because the driver widens each row block of `A` to
//! int16 once (`widen_i16`, about `1 / n` of the multiply work). The weights are packed as
//! int16 pairs at load time (twice the bytes of int8). With the 6 x 16 register tile (12
//! accumulators, two weight vectors, one broadcast) the k loop is 2 loads + 6 broadcasts +
//! 12 `vpmaddwd` + 12 `vpaddd` per K pair; the requantisation runs on the accumulators in
//! registers (no round trip through memory), monomorphised on full / partial panels, the
//! rounding and the fused ADD so that nothing is decided per vector.

use super::{row_tile, AccBuf, HybridEpilogue, Layout, Out, PanelArgs, QEpilogue, QGemmVariant, Simd};
use crate::quant::{AddParams, Rounding};
use crate::Isa;
use std::arch::x86_64::*;

/// `i8_gemm_6x16c2_avx2`: AVX2 without VNNI; 6x16 and 6x8 tiles over int16 pairs.
pub(super) const VARIANT_AVX2: QGemmVariant = QGemmVariant {
    name: "i8_gemm_6x16c2_avx2",
    isa: Isa::Avx2,
    mr: 6,
    nr: 16,
    extra: super::always,
    imp: super::Impl::Simd(&SIMD_AVX2),
};

/// `i8_gemm_6x16c4_avxvnni`: AVX-VNNI (VEX ymm `vpdpbusd`), for CPUs with AVX-VNNI and
/// without AVX-512 VNNI; 6x16 and 12x8 tiles.
pub(super) const VARIANT_AVXVNNI: QGemmVariant = QGemmVariant {
    name: "i8_gemm_6x16c4_avxvnni",
    isa: Isa::Avx2.with(crate::isa::Feature::AvxVnni),
    mr: 6,
    nr: 16,
    extra: super::always,
    imp: super::Impl::Simd(&SIMD_AVXVNNI),
};

const SIMD_AVX2: Simd = Simd {
    layout: Layout::I16Pair,
    lanes: 8,
    max_nv: 2,
    panel: panel_pair,
    rowsums: no_rowsums,
    widen: Some(widen_i16),
    pad: 0,
};

const SIMD_AVXVNNI: Simd = Simd {
    layout: Layout::Vnni,
    lanes: 8,
    max_nv: 2,
    panel: panel_vnni,
    rowsums: rowsums_vnni,
    widen: None,
    pad: 0,
};

/// A register tile of this file: `rows x (nv * 8)` int32 sums, raw (before any correction),
/// written to `acc` (row stride `nv * 8`).
///
/// # Safety
/// `a` points at `rows` rows of `k` readable bytes, `lda` apart; `b` at a panel of `nv`
/// vectors in the variant's layout (`k.div_ceil(4)` quads); `acc` has room for the tile and is
/// 32-byte aligned; `rows` and `nv` are within the tile's limits; the CPU supports the variant.
type Tile =
    unsafe fn(rows: usize, nv: usize, a: *const i8, lda: usize, k: usize, b: *const u8, acc: *mut i32);

/// See [`super::PanelFn`]: the AVX-VNNI variant (12x8 and 6x16 tiles).
///
/// # Safety
/// As [`super::PanelFn`]; the CPU supports AVX2 and AVX-VNNI.
unsafe fn panel_vnni(p: &PanelArgs, out: &Out) {
    // SAFETY: forwarded preconditions; the CPU supports AVX2 and AVX-VNNI (caller).
    unsafe {
        match p.nv {
            1 => panel_nv::<1>(p, out, 12, tile_vnni),
            2 => panel_nv::<2>(p, out, 6, tile_vnni),
            _ => unreachable!("avxvnni panel of {} vectors", p.nv),
        }
    }
}

/// The row terms of the tile starting at block row `i0` (null when the layout has none).
fn row_terms(p: &PanelArgs, i0: usize) -> *const i32 {
    if p.rowterm.is_null() {
        p.rowterm
    } else {
        p.rowterm.wrapping_add(i0)
    }
}

/// One row block over a panel of `NV` vectors with row tiles of at most `mr` rows.
///
/// # Safety
/// See [`super::PanelFn`], with `p.nv == NV`; `tile` accepts `mr` rows and `NV` vectors and the
/// CPU supports it.
#[target_feature(enable = "avx2,fma")]
unsafe fn panel_nv<const NV: usize>(p: &PanelArgs, out: &Out, mr: usize, tile: Tile) {
    let tiles = p.rows.div_ceil(mr);
    // SAFETY: the driver's scratch buffer, used by nothing else during this call.
    let acc = unsafe { &mut *p.acc };
    // SAFETY: as in the AVX-512 panel: tiles cover the block's rows, accumulators fit AccBuf
    // (at most 12 x 16), epilogues stay in the block rows and the panel's columns.
    unsafe {
        match *out {
            Out::Q8 { c, ldc, ep } => {
                let cols = QCols::<NV>::new(p, ep);
                for t in 0..tiles {
                    let (i0, rows) = row_tile(p.rows, tiles, t);
                    tile(rows, NV, p.a.add(i0 * p.lda), p.lda, p.k, p.b, acc.0.as_mut_ptr());
                    cols.finish(acc, rows, row_terms(p, i0), p.i0 + i0, c, ldc);
                }
            }
            Out::F32 { c, ldc, ep } => {
                let cols = FCols::<NV>::new(p, ep);
                for t in 0..tiles {
                    let (i0, rows) = row_tile(p.rows, tiles, t);
                    tile(rows, NV, p.a.add(i0 * p.lda), p.lda, p.k, p.b, acc.0.as_mut_ptr());
                    cols.finish(acc, rows, row_terms(p, i0), p.i0 + i0, c, ldc);
                }
            }
        }
    }
}

/// The I16Pair layout needs no row sums; never called.
///
/// # Safety
/// None needed (it only panics).
unsafe fn no_rowsums(_a: *const i8, _lda: usize, _k: usize, _rows: usize, _out: *mut i32) {
    unreachable!("row sums are only used by VNNI layouts")
}

/// The 4 activation bytes of K quad `q` of one row as a little-endian int32; a partial last
/// quad is read byte by byte and zero-filled, so no byte past `k` is read.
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

/// Dispatches the AVX-VNNI tile.
///
/// # Safety
/// See [`Tile`]; `(nv, rows)` is `(1, <= 12)` or `(2, <= 6)`; the CPU supports AVX-VNNI.
unsafe fn tile_vnni(rows: usize, nv: usize, a: *const i8, lda: usize, k: usize, b: *const u8, acc: *mut i32) {
    macro_rules! arms {
        ($( $nvv:literal => [$($r:literal),*] ),*) => {
            match (nv, rows) {
                $( $( ($nvv, $r) => tile_vnni_rn::<$r, $nvv>(a, lda, k, b, acc), )* )*
                _ => unreachable!("avxvnni tile {rows}x{nv}"),
            }
        };
    }
    // SAFETY: forwarded preconditions; each arm's R equals `rows`, NV equals `nv`.
    unsafe { arms!(1 => [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12], 2 => [1, 2, 3, 4, 5, 6]) }
}

/// One `R x (NV * 8)` AVX-VNNI tile over the whole K.
///
/// # Safety
/// See [`Tile`] with `rows = R`, `nv = NV`.
#[target_feature(enable = "avx2,fma,avxvnni")]
unsafe fn tile_vnni_rn<const R: usize, const NV: usize>(
    a: *const i8,
    lda: usize,
    k: usize,
    b: *const u8,
    out: *mut i32,
) {
    let mut acc = [[_mm256_setzero_si256(); NV]; R];
    // SAFETY (whole body): rows r < R hold k bytes at a + r * lda (never read past k); the panel
    // holds k.div_ceil(4) quads of NV * 32 bytes; `out` has R * NV * 8 values.
    unsafe {
        let mut ap = [a; 4];
        for (j, p) in ap.iter_mut().enumerate() {
            if 3 * j < R {
                *p = a.add(3 * j * lda);
            }
        }
        let mut step = |q: usize, full: bool| {
            let bq = b.add(q * NV * 32);
            let mut bv = [_mm256_setzero_si256(); NV];
            for (v, x) in bv.iter_mut().enumerate() {
                *x = _mm256_loadu_si256(bq.add(v * 32) as *const __m256i);
            }
            for (i, row) in acc.iter_mut().enumerate() {
                let p = ap[i / 3].add((i % 3) * lda);
                let w = if full { (p.add(4 * q) as *const i32).read_unaligned() } else { quad(p, q, k) };
                let av = _mm256_set1_epi32(w);
                for (v, x) in row.iter_mut().enumerate() {
                    *x = _mm256_dpbusd_avx_epi32(*x, bv[v], av);
                }
            }
        };
        for q in 0..k / 4 {
            step(q, true);
        }
        if !k.is_multiple_of(4) {
            step(k / 4, false);
        }
        for (i, row) in acc.iter().enumerate() {
            for (v, x) in row.iter().enumerate() {
                _mm256_store_si256(out.add((i * NV + v) * 8) as *mut __m256i, *x);
            }
        }
    }
}

/// Row sums with ymm / xmm `vpdpbusd` against ones, 8 rows per transposing reduction.
///
/// # Safety
/// See [`super::RowSumFn`]; the CPU supports AVX2 and AVX-VNNI.
#[target_feature(enable = "avx2,fma,avxvnni")]
unsafe fn rowsums_vnni(a: *const i8, lda: usize, k: usize, rows: usize, out: *mut i32) {
    let ones = _mm256_set1_epi8(1);
    let ones128 = _mm_set1_epi8(1);
    let mut g = 0;
    // SAFETY: every load reads inside row r's k bytes; `out` has `rows` values.
    unsafe {
        while g < rows {
            let cnt = (rows - g).min(8);
            let mut v = [_mm256_setzero_si256(); 8];
            let mut tail = [0i32; 8];
            for (r, x) in v.iter_mut().enumerate().take(cnt) {
                let p = a.add((g + r) * lda);
                let mut s = _mm256_setzero_si256();
                let mut kk = 0;
                while kk + 32 <= k {
                    s = _mm256_dpbusd_avx_epi32(s, ones, _mm256_loadu_si256(p.add(kk) as *const __m256i));
                    kk += 32;
                }
                let mut s128 = _mm_setzero_si128();
                if kk + 16 <= k {
                    s128 = _mm_dpbusd_avx_epi32(s128, ones128, _mm_loadu_si128(p.add(kk) as *const __m128i));
                    kk += 16;
                }
                if kk + 8 <= k {
                    s128 = _mm_dpbusd_avx_epi32(s128, ones128, _mm_loadl_epi64(p.add(kk) as *const __m128i));
                    kk += 8;
                }
                if kk + 4 <= k {
                    let w = (p.add(kk) as *const i32).read_unaligned();
                    s128 = _mm_dpbusd_avx_epi32(s128, ones128, _mm_cvtsi32_si128(w));
                    kk += 4;
                }
                for t in kk..k {
                    tail[r] = tail[r].wrapping_add(*p.add(t) as i32);
                }
                *x = _mm256_add_epi32(s, _mm256_zextsi128_si256(s128));
            }
            let h01 = _mm256_hadd_epi32(v[0], v[1]);
            let h23 = _mm256_hadd_epi32(v[2], v[3]);
            let h45 = _mm256_hadd_epi32(v[4], v[5]);
            let h67 = _mm256_hadd_epi32(v[6], v[7]);
            let lo = _mm256_hadd_epi32(h01, h23);
            let hi = _mm256_hadd_epi32(h45, h67);
            let sum = _mm256_add_epi32(
                _mm256_permute2x128_si256::<0x20>(lo, hi),
                _mm256_permute2x128_si256::<0x31>(lo, hi),
            );
            let sum = _mm256_add_epi32(sum, _mm256_loadu_si256(tail.as_ptr() as *const __m256i));
            let mut buf = [0i32; 8];
            _mm256_storeu_si256(buf.as_mut_ptr() as *mut __m256i, sum);
            std::ptr::copy_nonoverlapping(buf.as_ptr(), out.add(g), cnt);
            g += cnt;
        }
    }
}

/// All-ones in the first `cnt <= 8` int32 lanes.
#[target_feature(enable = "avx2,fma")]
fn lane_mask(cnt: usize) -> __m256i {
    _mm256_cmpgt_epi32(_mm256_set1_epi32(cnt as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
}

/// `MultiplyByQuantizedMultiplier` constants for 8 lanes; see the AVX-512 `Mq`.
#[derive(Clone, Copy)]
struct Mq {
    single: bool,
    m: __m256i,
    m_odd: __m256i,
    lsh: __m256i,
    rsh: __m256i,
    rmask: __m256i,
    rhalf: __m256i,
    /// All-ones where `M == i32::MIN`.
    sat: __m256i,
    tot_e: __m256i,
    tot_o: __m256i,
    rnd_e: __m256i,
    rnd_o: __m256i,
}

impl Mq {
    /// Constants for multipliers `m` and shifts `shift` (each in `-31..=30`).
    #[target_feature(enable = "avx2,fma")]
    fn new(m: __m256i, shift: __m256i, rounding: Rounding) -> Mq {
        let zero = _mm256_setzero_si256();
        let one = _mm256_set1_epi32(1);
        let rsh = _mm256_max_epi32(_mm256_sub_epi32(zero, shift), zero);
        let rmask = _mm256_sub_epi32(_mm256_sllv_epi32(one, rsh), one);
        let total = _mm256_sub_epi32(_mm256_set1_epi32(31), shift);
        let tot_e = _mm256_and_si256(total, _mm256_set1_epi64x(0xFFFF_FFFF));
        let tot_o = _mm256_srli_epi64::<32>(total);
        let one64 = _mm256_set1_epi64x(1);
        Mq {
            single: rounding == Rounding::Single,
            m,
            m_odd: _mm256_shuffle_epi32::<0xF5>(m),
            lsh: _mm256_and_si256(_mm256_max_epi32(shift, zero), _mm256_set1_epi32(31)),
            rsh,
            rmask,
            rhalf: _mm256_srli_epi32::<1>(rmask),
            sat: _mm256_cmpeq_epi32(m, _mm256_set1_epi32(i32::MIN)),
            tot_e,
            tot_o,
            rnd_e: _mm256_sllv_epi64(one64, _mm256_sub_epi64(tot_e, one64)),
            rnd_o: _mm256_sllv_epi64(one64, _mm256_sub_epi64(tot_o, one64)),
        }
    }

    #[target_feature(enable = "avx2,fma")]
    fn splat(ms: (i32, i32), rounding: Rounding) -> Mq {
        Mq::new(_mm256_set1_epi32(ms.0), _mm256_set1_epi32(ms.1), rounding)
    }

    /// `mbqm(x, M, shift)` per lane.
    #[target_feature(enable = "avx2,fma")]
    fn apply(&self, x: __m256i) -> __m256i {
        if self.single {
            let pe = _mm256_add_epi64(_mm256_mul_epi32(x, self.m), self.rnd_e);
            let re = clamp_i32(sra64(pe, self.tot_e));
            let po = _mm256_add_epi64(_mm256_mul_epi32(_mm256_srli_epi64::<32>(x), self.m_odd), self.rnd_o);
            let ro = clamp_i32(sra64(po, self.tot_o));
            _mm256_blend_epi32::<0b1010_1010>(re, _mm256_slli_epi64::<32>(ro))
        } else {
            let x = _mm256_sllv_epi32(x, self.lsh);
            let nudge = _mm256_set1_epi64x(1 << 30);
            let pe = _mm256_add_epi64(_mm256_mul_epi32(x, self.m), nudge);
            let po = _mm256_add_epi64(_mm256_mul_epi32(_mm256_srli_epi64::<32>(x), self.m_odd), nudge);
            let t =
                _mm256_blend_epi32::<0b1010_1010>(_mm256_srli_epi64::<31>(pe), _mm256_slli_epi64::<1>(po));
            let sat = _mm256_and_si256(self.sat, _mm256_cmpeq_epi32(x, _mm256_set1_epi32(i32::MIN)));
            let t = _mm256_blendv_epi8(t, _mm256_set1_epi32(i32::MAX), sat);
            let rem = _mm256_and_si256(t, self.rmask);
            let thr = _mm256_sub_epi32(self.rhalf, _mm256_srai_epi32::<31>(t));
            let r = _mm256_srav_epi32(t, self.rsh);
            // cmpgt is -1 where the remainder rounds up.
            _mm256_sub_epi32(r, _mm256_cmpgt_epi32(rem, thr))
        }
    }
}

/// Arithmetic right shift of 64-bit lanes by per-lane counts `0..=63`.
#[target_feature(enable = "avx2,fma")]
fn sra64(p: __m256i, t: __m256i) -> __m256i {
    let s = _mm256_cmpgt_epi64(_mm256_setzero_si256(), p);
    _mm256_xor_si256(_mm256_srlv_epi64(_mm256_xor_si256(p, s), t), s)
}

/// 64-bit lanes clamped to the int32 range.
#[target_feature(enable = "avx2,fma")]
fn clamp_i32(x: __m256i) -> __m256i {
    let lo = _mm256_set1_epi64x(i32::MIN as i64);
    let hi = _mm256_set1_epi64x(i32::MAX as i64);
    let x = _mm256_blendv_epi8(x, hi, _mm256_cmpgt_epi64(x, hi));
    _mm256_blendv_epi8(x, lo, _mm256_cmpgt_epi64(lo, x))
}

/// The fused ADD for 8 lanes.
struct AddK {
    zp_a: __m256i,
    zp_b: __m256i,
    zp_out: __m256i,
    lo: __m256i,
    hi: __m256i,
    ls: __m128i,
    qa: Mq,
    qb: Mq,
    qo: Mq,
}

impl AddK {
    #[target_feature(enable = "avx2,fma")]
    fn new(p: &AddParams) -> AddK {
        AddK {
            zp_a: _mm256_set1_epi32(p.zp_a),
            zp_b: _mm256_set1_epi32(p.zp_b),
            zp_out: _mm256_set1_epi32(p.zp_out),
            lo: _mm256_set1_epi32(p.act_min),
            hi: _mm256_set1_epi32(p.act_max),
            ls: _mm_cvtsi32_si128(p.left_shift),
            qa: Mq::splat(p.mul_a, p.rounding),
            qb: Mq::splat(p.mul_b, p.rounding),
            qo: Mq::splat(p.mul_out, p.rounding),
        }
    }

    #[target_feature(enable = "avx2,fma")]
    fn apply(&self, qa: __m256i, qb: __m256i) -> __m256i {
        let a = self.qa.apply(_mm256_sll_epi32(_mm256_sub_epi32(qa, self.zp_a), self.ls));
        let b = self.qb.apply(_mm256_sll_epi32(_mm256_sub_epi32(qb, self.zp_b), self.ls));
        let s = self.qo.apply(_mm256_add_epi32(a, b));
        _mm256_min_epi32(_mm256_max_epi32(_mm256_add_epi32(s, self.zp_out), self.lo), self.hi)
    }
}

/// `cols <= 8` int8 values from `p`, sign-extended to int32 lanes (zero past `cols`).
///
/// # Safety
/// `p` points at `cols` readable bytes.
#[target_feature(enable = "avx2,fma")]
unsafe fn load_i8(p: *const i8, cols: usize) -> __m256i {
    // SAFETY: reads exactly 8 bytes when cols == 8, else copies cols bytes.
    unsafe {
        let v = if cols == 8 {
            _mm_loadl_epi64(p as *const __m128i)
        } else {
            let mut tmp = [0i8; 16];
            std::ptr::copy_nonoverlapping(p, tmp.as_mut_ptr(), cols);
            _mm_loadu_si128(tmp.as_ptr() as *const __m128i)
        };
        _mm256_cvtepi8_epi32(v)
    }
}

/// Stores the low bytes of the first `cols <= 8` lanes of `y` (values in int8 range) to `p`.
///
/// # Safety
/// `p` points at `cols` writable bytes.
#[target_feature(enable = "avx2,fma")]
unsafe fn store_i8(p: *mut i8, cols: usize, y: __m256i) {
    let pick = _mm256_setr_epi8(
        0, 4, 8, 12, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, 0, 4, 8, 12, -1, -1, -1, -1, -1, -1, -1,
        -1, -1, -1, -1, -1,
    );
    let v =
        _mm256_permutevar8x32_epi32(_mm256_shuffle_epi8(y, pick), _mm256_setr_epi32(0, 4, 1, 1, 1, 1, 1, 1));
    let lo = _mm256_castsi256_si128(v);
    // SAFETY: writes exactly 8 bytes when cols == 8, else copies cols bytes.
    unsafe {
        if cols == 8 {
            _mm_storel_epi64(p as *mut __m128i, lo);
        } else {
            let mut tmp = [0i8; 16];
            _mm_storeu_si128(tmp.as_mut_ptr() as *mut __m128i, lo);
            std::ptr::copy_nonoverlapping(tmp.as_ptr(), p, cols);
        }
    }
}

/// The int8 epilogue's constants for the `NV` vectors of one panel.
struct QCols<'a, const NV: usize> {
    j0: usize,
    cols: [usize; NV],
    colterm: [__m256i; NV],
    mq: [Mq; NV],
    zp: __m256i,
    lo: __m256i,
    hi: __m256i,
    add: Option<(AddK, *const i8, usize)>,
    _ep: std::marker::PhantomData<&'a ()>,
}

impl<'a, const NV: usize> QCols<'a, NV> {
    /// # Safety
    /// `p` and `ep` as for [`super::PanelFn`].
    #[target_feature(enable = "avx2,fma")]
    unsafe fn new(p: &PanelArgs, ep: &'a QEpilogue) -> QCols<'a, NV> {
        let rq = ep.requant;
        let per_ch = rq.multiplier.len() > 1;
        let zp_in = _mm256_set1_epi32(ep.zp_in);
        let tensor = Mq::splat((rq.multiplier[0], rq.shift[0]), rq.rounding);
        let mut q = QCols {
            j0: p.j0,
            cols: [0; NV],
            colterm: [_mm256_setzero_si256(); NV],
            mq: [tensor; NV],
            zp: _mm256_set1_epi32(rq.zp_out),
            lo: _mm256_set1_epi32(rq.act_min),
            hi: _mm256_set1_epi32(rq.act_max),
            add: ep.add.map(|a| (AddK::new(a.params), a.residual.as_ptr(), a.ld)),
            _ep: std::marker::PhantomData,
        };
        // SAFETY: masked loads touch only columns < j0 + ncols <= n (bias, tables of length
        // >= n when per channel); colsum is zero-padded to whole 16-column groups.
        unsafe {
            for v in 0..NV {
                let cols = p.ncols.saturating_sub(8 * v).min(8);
                let mask = lane_mask(cols);
                let j = p.j0 + 8 * v;
                q.cols[v] = cols;
                let bias = _mm256_maskload_epi32(ep.bias.as_ptr().wrapping_add(j), mask);
                let cs = _mm256_loadu_si256(p.colsum.add(8 * v) as *const __m256i);
                q.colterm[v] = _mm256_sub_epi32(bias, _mm256_mullo_epi32(zp_in, cs));
                if per_ch {
                    q.mq[v] = Mq::new(
                        _mm256_maskload_epi32(rq.multiplier.as_ptr().wrapping_add(j), mask),
                        _mm256_maskload_epi32(rq.shift.as_ptr().wrapping_add(j), mask),
                        rq.rounding,
                    );
                }
            }
        }
        q
    }

    /// Requantises `rows` rows of `acc` (row stride `NV * 8`) and stores them at global row
    /// `i0`, columns `j0..j0 + ncols` of `c`.
    ///
    /// # Safety
    /// `rowterm` is null or has `rows` values; rows `i0..i0 + rows` and the panel's columns are
    /// inside `c` (stride `ldc`) and the residual.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn finish(
        &self,
        acc: &AccBuf,
        rows: usize,
        rowterm: *const i32,
        i0: usize,
        c: *mut i8,
        ldc: usize,
    ) {
        let has_rt = !rowterm.is_null();
        // SAFETY: acc holds rows x NV vectors; accesses to c and the residual cover only the
        // valid columns (`cols`) of rows inside the block.
        unsafe {
            for r in 0..rows {
                let row = i0 + r;
                for v in 0..NV {
                    if self.cols[v] == 0 {
                        continue;
                    }
                    let mut x = _mm256_load_si256(acc.0.as_ptr().add((r * NV + v) * 8) as *const __m256i);
                    x = _mm256_add_epi32(x, self.colterm[v]);
                    if has_rt {
                        x = _mm256_add_epi32(x, _mm256_set1_epi32(*rowterm.add(r)));
                    }
                    let q = _mm256_add_epi32(self.mq[v].apply(x), self.zp);
                    let mut y = _mm256_min_epi32(_mm256_max_epi32(q, self.lo), self.hi);
                    let j = self.j0 + 8 * v;
                    if let Some((k, res, ld)) = &self.add {
                        y = k.apply(y, load_i8(res.add(row * ld + j), self.cols[v]));
                    }
                    store_i8(c.add(row * ldc + j), self.cols[v], y);
                }
            }
        }
    }
}

/// The float epilogue's constants for the `NV` vectors of one panel.
struct FCols<'a, const NV: usize> {
    j0: usize,
    mask: [__m256i; NV],
    scale: [__m256; NV],
    bias: [__m256; NV],
    colterm: [__m256i; NV],
    lo: __m256,
    hi: __m256,
    residual: Option<(&'a [f32], usize)>,
}

impl<'a, const NV: usize> FCols<'a, NV> {
    /// # Safety
    /// `p` and `ep` as for [`super::PanelFn`].
    #[target_feature(enable = "avx2,fma")]
    unsafe fn new(p: &PanelArgs, ep: &'a HybridEpilogue) -> FCols<'a, NV> {
        let zp = _mm256_set1_epi32(ep.a_zp);
        let a_scale = _mm256_set1_ps(ep.a_scale);
        let mut f = FCols {
            j0: p.j0,
            mask: [_mm256_setzero_si256(); NV],
            scale: [_mm256_setzero_ps(); NV],
            bias: [_mm256_setzero_ps(); NV],
            colterm: [_mm256_setzero_si256(); NV],
            lo: _mm256_set1_ps(ep.act.bounds().0),
            hi: _mm256_set1_ps(ep.act.bounds().1),
            residual: ep.residual,
        };
        // SAFETY: masked loads touch only columns < j0 + ncols <= n of w_scale and bias;
        // colsum is zero-padded to whole 16-column groups.
        unsafe {
            for v in 0..NV {
                let mask = lane_mask(p.ncols.saturating_sub(8 * v).min(8));
                let j = p.j0 + 8 * v;
                f.mask[v] = mask;
                f.scale[v] =
                    _mm256_mul_ps(a_scale, _mm256_maskload_ps(ep.w_scale.as_ptr().wrapping_add(j), mask));
                f.bias[v] = _mm256_maskload_ps(ep.bias.as_ptr().wrapping_add(j), mask);
                let cs = _mm256_loadu_si256(p.colsum.add(8 * v) as *const __m256i);
                f.colterm[v] = _mm256_sub_epi32(_mm256_setzero_si256(), _mm256_mullo_epi32(zp, cs));
            }
        }
        f
    }

    /// Rescales `rows` rows of `acc` and stores them at global row `i0`.
    ///
    /// # Safety
    /// As [`QCols::finish`].
    #[target_feature(enable = "avx2,fma")]
    unsafe fn finish(
        &self,
        acc: &AccBuf,
        rows: usize,
        rowterm: *const i32,
        i0: usize,
        c: *mut f32,
        ldc: usize,
    ) {
        let has_rt = !rowterm.is_null();
        // SAFETY: as in QCols::finish; masked loads and stores touch only valid columns (a
        // vector with no valid column is fully masked).
        unsafe {
            for r in 0..rows {
                let row = i0 + r;
                for v in 0..NV {
                    let mut x = _mm256_load_si256(acc.0.as_ptr().add((r * NV + v) * 8) as *const __m256i);
                    x = _mm256_add_epi32(x, self.colterm[v]);
                    if has_rt {
                        x = _mm256_add_epi32(x, _mm256_set1_epi32(*rowterm.add(r)));
                    }
                    let mut y =
                        _mm256_add_ps(_mm256_mul_ps(_mm256_cvtepi32_ps(x), self.scale[v]), self.bias[v]);
                    let j = self.j0 + 8 * v;
                    if let Some((res, ld)) = self.residual {
                        y = _mm256_add_ps(
                            y,
                            _mm256_maskload_ps(res.as_ptr().wrapping_add(row * ld + j), self.mask[v]),
                        );
                    }
                    // max(lo, y) / min(hi, y) return y for NaN and for equal zeros.
                    y = _mm256_min_ps(self.hi, _mm256_max_ps(self.lo, y));
                    _mm256_maskstore_ps(c.wrapping_add(row * ldc + j), self.mask[v], y);
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// `i8_gemm_6x16c2_avx2`: int16 pairs, epilogue on the register tile.

/// See [`super::WidenFn`]: 16 (then 8) bytes per `vpmovsxbw`, the tail and the zero padding
/// to `4 * k.div_ceil(4)` element by element.
///
/// # Safety
/// As [`super::WidenFn`]; the CPU supports AVX2.
#[target_feature(enable = "avx2,fma")]
unsafe fn widen_i16(a: *const i8, lda: usize, k: usize, rows: usize, out: *mut i16) {
    let kp = 4 * k.div_ceil(4);
    // SAFETY: every read is inside row r's k bytes, every write inside its kp outputs.
    unsafe {
        for r in 0..rows {
            let (src, dst) = (a.add(r * lda), out.add(r * kp));
            let mut kk = 0;
            while kk + 16 <= k {
                let v = _mm_loadu_si128(src.add(kk) as *const __m128i);
                _mm256_storeu_si256(dst.add(kk) as *mut __m256i, _mm256_cvtepi8_epi16(v));
                kk += 16;
            }
            if kk + 8 <= k {
                let v = _mm_loadl_epi64(src.add(kk) as *const __m128i);
                _mm_storeu_si128(dst.add(kk) as *mut __m128i, _mm_cvtepi8_epi16(v));
                kk += 8;
            }
            for t in kk..k {
                *dst.add(t) = *src.add(t) as i16;
            }
            for t in k..kp {
                *dst.add(t) = 0;
            }
        }
    }
}

/// Where the rows of a register tile go once its K loop is done.
trait RowSink<const NV: usize> {
    /// Finishes block row `br` (row `r` of the tile) from its `NV` accumulators.
    ///
    /// # Safety
    /// `br` is a row of the sink's block and `r` a row of the current tile; the CPU supports
    /// AVX2.
    unsafe fn row(&self, br: usize, r: usize, acc: &[__m256i; NV]);

    /// Finishes block rows `br` and `br + 1` (tile rows `r`, `r + 1`); sinks whose row work is
    /// a long dependency chain interleave the two rows' chains.
    ///
    /// # Safety
    /// As [`RowSink::row`] for both rows.
    #[inline]
    unsafe fn rows2(&self, br: usize, r: usize, a0: &[__m256i; NV], a1: &[__m256i; NV]) {
        // SAFETY: forwarded to the caller.
        unsafe {
            self.row(br, r, a0);
            self.row(br + 1, r + 1, a1);
        }
    }

    /// Called after each tile of `rows` rows starting at block row `i0`.
    ///
    /// # Safety
    /// As [`RowSink::row`] for every row of the tile.
    unsafe fn tile_done(&self, _i0: usize, _rows: usize) {}
}

impl Mq {
    /// `mbqm(x, M, shift)` per lane with the rounding fixed at compile time. The double
    /// rounding's saturation (`x == M == i32::MIN`, the only product whose high half wraps to
    /// `i32::MIN`) is detected on the result: XOR with all-ones turns that `i32::MIN` into
    /// `i32::MAX`, and no other input gives `i32::MIN` there.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn apply_k<const SINGLE: bool>(&self, x: __m256i) -> __m256i {
        if SINGLE {
            let pe = _mm256_add_epi64(_mm256_mul_epi32(x, self.m), self.rnd_e);
            let re = clamp_i32(sra64(pe, self.tot_e));
            let po =
                _mm256_add_epi64(_mm256_mul_epi32(_mm256_shuffle_epi32::<0xF5>(x), self.m_odd), self.rnd_o);
            let ro = clamp_i32(sra64(po, self.tot_o));
            _mm256_blend_epi32::<0b1010_1010>(re, _mm256_slli_epi64::<32>(ro))
        } else {
            let x = _mm256_sllv_epi32(x, self.lsh);
            let nudge = _mm256_set1_epi64x(1 << 30);
            let pe = _mm256_add_epi64(_mm256_mul_epi32(x, self.m), nudge);
            let po = _mm256_add_epi64(_mm256_mul_epi32(_mm256_shuffle_epi32::<0xF5>(x), self.m_odd), nudge);
            let t =
                _mm256_blend_epi32::<0b1010_1010>(_mm256_srli_epi64::<31>(pe), _mm256_slli_epi64::<1>(po));
            let t = _mm256_xor_si256(t, _mm256_cmpeq_epi32(t, _mm256_set1_epi32(i32::MIN)));
            let rem = _mm256_and_si256(t, self.rmask);
            let thr = _mm256_sub_epi32(self.rhalf, _mm256_srai_epi32::<31>(t));
            let r = _mm256_srav_epi32(t, self.rsh);
            _mm256_sub_epi32(r, _mm256_cmpgt_epi32(rem, thr))
        }
    }
}

impl Mq {
    /// [`Mq::apply_k`] of two rows of `NV` vectors (vector `v` of both rows with `mq[v]`),
    /// written one operation across all `2 * NV` vectors at a time so that the out-of-order
    /// core sees the independent chains together. Same operations per vector, so the same
    /// results.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn apply_rows<const SINGLE: bool, const NV: usize>(
        mq: &[Mq; NV],
        x0: &[__m256i; NV],
        x1: &[__m256i; NV],
    ) -> [[__m256i; NV]; 2] {
        if SINGLE {
            return [
                std::array::from_fn(|v| mq[v].apply_k::<true>(x0[v])),
                std::array::from_fn(|v| mq[v].apply_k::<true>(x1[v])),
            ];
        }
        let xs = [*x0, *x1];
        let nudge = _mm256_set1_epi64x(1 << 30);
        let x: [[__m256i; NV]; 2] =
            std::array::from_fn(|i| std::array::from_fn(|v| _mm256_sllv_epi32(xs[i][v], mq[v].lsh)));
        let pe: [[__m256i; NV]; 2] = std::array::from_fn(|i| {
            std::array::from_fn(|v| _mm256_add_epi64(_mm256_mul_epi32(x[i][v], mq[v].m), nudge))
        });
        let po: [[__m256i; NV]; 2] = std::array::from_fn(|i| {
            std::array::from_fn(|v| {
                _mm256_add_epi64(_mm256_mul_epi32(_mm256_shuffle_epi32::<0xF5>(x[i][v]), mq[v].m_odd), nudge)
            })
        });
        let t: [[__m256i; NV]; 2] = std::array::from_fn(|i| {
            std::array::from_fn(|v| {
                _mm256_blend_epi32::<0b1010_1010>(
                    _mm256_srli_epi64::<31>(pe[i][v]),
                    _mm256_slli_epi64::<1>(po[i][v]),
                )
            })
        });
        let t: [[__m256i; NV]; 2] = std::array::from_fn(|i| {
            std::array::from_fn(|v| {
                _mm256_xor_si256(t[i][v], _mm256_cmpeq_epi32(t[i][v], _mm256_set1_epi32(i32::MIN)))
            })
        });
        std::array::from_fn(|i| {
            std::array::from_fn(|v| {
                let q = &mq[v];
                let rem = _mm256_and_si256(t[i][v], q.rmask);
                let thr = _mm256_sub_epi32(q.rhalf, _mm256_srai_epi32::<31>(t[i][v]));
                let r = _mm256_srav_epi32(t[i][v], q.rsh);
                _mm256_sub_epi32(r, _mm256_cmpgt_epi32(rem, thr))
            })
        })
    }
}

impl AddK {
    /// [`AddK::apply`] with the ADD's rounding fixed at compile time.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn apply_k<const SINGLE: bool>(&self, qa: __m256i, qb: __m256i) -> __m256i {
        let a = self.qa.apply_k::<SINGLE>(_mm256_sll_epi32(_mm256_sub_epi32(qa, self.zp_a), self.ls));
        let b = self.qb.apply_k::<SINGLE>(_mm256_sll_epi32(_mm256_sub_epi32(qb, self.zp_b), self.ls));
        let s = self.qo.apply_k::<SINGLE>(_mm256_add_epi32(a, b));
        _mm256_min_epi32(_mm256_max_epi32(_mm256_add_epi32(s, self.zp_out), self.lo), self.hi)
    }
}

/// Packs the int32 lanes of `NV <= 2` vectors (row order) into `8 * NV` int8 values (signed
/// saturation, so clamping before or after packing gives the same bytes) in the low bytes.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn pack_i8<const NV: usize>(y: &[__m256i; NV]) -> __m128i {
    let hi = if NV == 2 { y[1] } else { y[0] };
    // int16 [y0 0..4, hi 0..4 | y0 4..8, hi 4..8], then bytes with dwords d0, d1 | d4, d5.
    let w = _mm256_packs_epi32(y[0], hi);
    let b = _mm256_packs_epi16(w, w);
    _mm256_castsi256_si128(_mm256_permutevar8x32_epi32(b, _mm256_setr_epi32(0, 4, 1, 5, 0, 4, 1, 5)))
}

/// The int8 epilogue of one row block and panel: `ADD` is 0 (no fused add), 1 (add with
/// double rounding) or 2 (single); `FULL` when the panel has all `8 * NV` columns.
struct Q8Rows<const NV: usize, const FULL: bool, const SINGLE: bool, const ADD: u8> {
    /// Output at block row 0, panel column 0; row stride `ldc`.
    c: *mut i8,
    ldc: usize,
    /// Residual at block row 0, panel column 0; row stride `ld`.
    res: *const i8,
    ld: usize,
    ncols: usize,
    colterm: [__m256i; NV],
    mq: [Mq; NV],
    zp: __m256i,
    lo: __m256i,
    hi: __m256i,
    lo8: __m128i,
    hi8: __m128i,
    add: Option<AddK>,
}

impl<const NV: usize, const FULL: bool, const SINGLE: bool, const ADD: u8> Q8Rows<NV, FULL, SINGLE, ADD> {
    /// # Safety
    /// `p`, `c`, `ldc` and `ep` as for [`super::PanelFn`] with [`Out::Q8`].
    #[target_feature(enable = "avx2,fma")]
    unsafe fn new(p: &PanelArgs, c: *mut i8, ldc: usize, ep: &QEpilogue) -> Self {
        // SAFETY: QCols::new reads only the panel's valid columns (caller's preconditions).
        let cols = unsafe { QCols::<NV>::new(p, ep) };
        let lo8 = _mm_set1_epi8(ep.requant.act_min as i8);
        let hi8 = _mm_set1_epi8(ep.requant.act_max as i8);
        let (res, ld) = match ep.add {
            Some(a) => (a.residual.as_ptr().wrapping_add(p.i0 * a.ld + p.j0), a.ld),
            None => (std::ptr::null(), 0),
        };
        Q8Rows {
            c: c.wrapping_add(p.i0 * ldc + p.j0),
            ldc,
            res,
            ld,
            ncols: p.ncols,
            colterm: cols.colterm,
            mq: cols.mq,
            zp: cols.zp,
            lo: cols.lo,
            hi: cols.hi,
            lo8,
            hi8,
            add: cols.add.map(|(k, _, _)| k),
        }
    }
}

impl<const NV: usize, const FULL: bool, const SINGLE: bool, const ADD: u8> RowSink<NV>
    for Q8Rows<NV, FULL, SINGLE, ADD>
{
    /// # Safety
    /// As the `RowSink` method it implements; the CPU supports AVX2 and FMA.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn rows2(&self, br: usize, r: usize, a0: &[__m256i; NV], a1: &[__m256i; NV]) {
        // SAFETY: forwarded to the caller (both rows inside the block).
        unsafe {
            if ADD != 0 {
                self.row(br, r, a0);
                self.row(br + 1, r + 1, a1);
                return;
            }
            // The 2 * NV requantisations side by side, one operation across all of them at a
            // time, so that their dependency chains overlap.
            let x0: [__m256i; NV] = std::array::from_fn(|v| _mm256_add_epi32(a0[v], self.colterm[v]));
            let x1: [__m256i; NV] = std::array::from_fn(|v| _mm256_add_epi32(a1[v], self.colterm[v]));
            let y0 = Mq::apply_rows::<SINGLE, NV>(&self.mq, &x0, &x1);
            let mut b = [_mm_setzero_si128(); 2];
            for (i, yr) in y0.iter().enumerate() {
                let yz: [__m256i; NV] = std::array::from_fn(|v| _mm256_add_epi32(yr[v], self.zp));
                b[i] = _mm_min_epi8(_mm_max_epi8(pack_i8::<NV>(&yz), self.lo8), self.hi8);
            }
            for (i, bytes) in b.iter().enumerate() {
                let dst = self.c.add((br + i) * self.ldc);
                if FULL {
                    if NV == 2 {
                        _mm_storeu_si128(dst as *mut __m128i, *bytes);
                    } else {
                        _mm_storel_epi64(dst as *mut __m128i, *bytes);
                    }
                } else {
                    let mut tmp = [0i8; 16];
                    _mm_storeu_si128(tmp.as_mut_ptr() as *mut __m128i, *bytes);
                    std::ptr::copy_nonoverlapping(tmp.as_ptr(), dst, self.ncols);
                }
            }
        }
    }

    /// # Safety
    /// As the `RowSink` method it implements; the CPU supports AVX2 and FMA.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn row(&self, br: usize, _r: usize, acc: &[__m256i; NV]) {
        let mut y = [_mm256_setzero_si256(); NV];
        for v in 0..NV {
            let x = _mm256_add_epi32(acc[v], self.colterm[v]);
            y[v] = _mm256_add_epi32(self.mq[v].apply_k::<SINGLE>(x), self.zp);
        }
        // SAFETY: block row br is inside the output and the residual, and only the panel's
        // ncols valid columns are read or written (all 8 * NV when FULL).
        unsafe {
            let mut bytes = pack_i8::<NV>(&y);
            if ADD != 0 {
                let k = self.add.as_ref().unwrap_unchecked();
                let rp = self.res.add(br * self.ld);
                for (v, yv) in y.iter_mut().enumerate() {
                    let r = if FULL {
                        _mm256_cvtepi8_epi32(_mm_loadl_epi64(rp.add(8 * v) as *const __m128i))
                    } else {
                        load_i8(rp.add(8 * v), self.ncols.saturating_sub(8 * v).min(8))
                    };
                    let yc = _mm256_min_epi32(_mm256_max_epi32(*yv, self.lo), self.hi);
                    *yv = if ADD == 2 { k.apply_k::<true>(yc, r) } else { k.apply_k::<false>(yc, r) };
                }
                bytes = pack_i8::<NV>(&y);
            } else {
                bytes = _mm_min_epi8(_mm_max_epi8(bytes, self.lo8), self.hi8);
            }
            let dst = self.c.add(br * self.ldc);
            if FULL {
                if NV == 2 {
                    _mm_storeu_si128(dst as *mut __m128i, bytes);
                } else {
                    _mm_storel_epi64(dst as *mut __m128i, bytes);
                }
            } else {
                let mut tmp = [0i8; 16];
                _mm_storeu_si128(tmp.as_mut_ptr() as *mut __m128i, bytes);
                std::ptr::copy_nonoverlapping(tmp.as_ptr(), dst, self.ncols);
            }
        }
    }
}

/// The float path: raw tiles into the driver's scratch, finished by [`FCols::finish`].
struct RawRows<'a, const NV: usize> {
    acc: *mut AccBuf,
    cols: FCols<'a, NV>,
    /// Global row of block row 0.
    i0: usize,
    c: *mut f32,
    ldc: usize,
}

impl<const NV: usize> RowSink<NV> for RawRows<'_, NV> {
    /// # Safety
    /// As the `RowSink` method it implements; the CPU supports AVX2 and FMA.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn row(&self, _br: usize, r: usize, acc: &[__m256i; NV]) {
        // SAFETY: tiles have at most 12 x 8 or 6 x 16 accumulators, inside AccBuf.
        unsafe {
            let out = (*self.acc).0.as_mut_ptr();
            for (v, x) in acc.iter().enumerate() {
                _mm256_store_si256(out.add((r * NV + v) * 8) as *mut __m256i, *x);
            }
        }
    }

    /// # Safety
    /// As the `RowSink` method it implements; the CPU supports AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile_done(&self, i0: usize, rows: usize) {
        // SAFETY: the tile's rows are inside the block (caller); AccBuf holds them.
        unsafe { self.cols.finish(&*self.acc, rows, std::ptr::null(), self.i0 + i0, self.c, self.ldc) }
    }
}

/// One `R x (NV * 8)` tile over all K pairs, then its rows into `sink`.
///
/// # Safety
/// `a16` holds the widened block (rows `i0..i0 + R` exist, `kp` apart, `2 * pairs <= kp`);
/// `b` the panel of `NV` vectors in the I16Pair layout with `pairs` pairs; `sink` as
/// [`RowSink::row`]; the CPU supports AVX2.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_pair<const R: usize, const NV: usize, S: RowSink<NV>>(
    a16: *const i16,
    kp: usize,
    pairs: usize,
    b: *const u8,
    i0: usize,
    sink: &S,
) {
    let mut acc = [[_mm256_setzero_si256(); NV]; R];
    // SAFETY: reads stay inside the rows' kp values and the panel's pairs * NV * 32 bytes.
    unsafe {
        let a = a16.add(i0 * kp);
        for p in 0..pairs {
            let bq = b.add(p * NV * 32);
            let mut bv = [_mm256_setzero_si256(); NV];
            for (v, x) in bv.iter_mut().enumerate() {
                *x = _mm256_loadu_si256(bq.add(v * 32) as *const __m256i);
            }
            for (r, row) in acc.iter_mut().enumerate() {
                let x = _mm256_set1_epi32((a.add(r * kp + 2 * p) as *const i32).read_unaligned());
                for (v, s) in row.iter_mut().enumerate() {
                    *s = _mm256_add_epi32(*s, _mm256_madd_epi16(x, bv[v]));
                }
            }
        }
        let mut r = 0;
        while r + 2 <= R {
            sink.rows2(i0 + r, r, &acc[r], &acc[r + 1]);
            r += 2;
        }
        if r < R {
            sink.row(i0 + r, r, &acc[r]);
        }
        sink.tile_done(i0, R);
    }
}

/// Rows of the one-vector tiles: with 12 (the register file's limit for accumulators plus one
/// weight vector) LLVM hoists the 12 broadcasts of a K pair ahead of the multiplies and spills
/// 9 accumulators, a load and a store per `vpmaddwd` (3136 x 144 x 24 + add: the 8-column
/// panel took 39% of the time for a third of the work); 6 rows need 13 registers.
const MR1: usize = 6;

/// Runs every tile of a row block over a one-vector panel (tiles of up to [`MR1`] rows).
///
/// # Safety
/// As [`tile_pair`] for the whole block (`p` a checked panel of the widening driver).
#[target_feature(enable = "avx2,fma")]
unsafe fn tiles_nv1<S: RowSink<1>>(p: &PanelArgs, sink: &S) {
    let (kp, pairs) = (4 * p.k.div_ceil(4), p.k.div_ceil(2));
    let tiles = p.rows.div_ceil(MR1);
    for t in 0..tiles {
        let (i0, rows) = row_tile(p.rows, tiles, t);
        macro_rules! arms {
            ($($r:literal),*) => {
                match rows {
                    // SAFETY: the tile's rows are inside the block (row_tile), R == rows.
                    $( $r => unsafe { tile_pair::<$r, 1, S>(p.a16, kp, pairs, p.b, i0, sink) }, )*
                    _ => unreachable!("avx2 tile of {rows} rows"),
                }
            };
        }
        arms!(1, 2, 3, 4, 5, 6)
    }
}

/// Runs every tile of a row block over a two-vector panel (tiles of up to 6 rows).
///
/// # Safety
/// As [`tiles_nv1`].
#[target_feature(enable = "avx2,fma")]
unsafe fn tiles_nv2<S: RowSink<2>>(p: &PanelArgs, sink: &S) {
    let (kp, pairs) = (4 * p.k.div_ceil(4), p.k.div_ceil(2));
    let tiles = p.rows.div_ceil(6);
    for t in 0..tiles {
        let (i0, rows) = row_tile(p.rows, tiles, t);
        macro_rules! arms {
            ($($r:literal),*) => {
                match rows {
                    // SAFETY: the tile's rows are inside the block (row_tile), R == rows.
                    $( $r => unsafe { tile_pair::<$r, 2, S>(p.a16, kp, pairs, p.b, i0, sink) }, )*
                    _ => unreachable!("avx2 tile of {rows} rows"),
                }
            };
        }
        arms!(1, 2, 3, 4, 5, 6)
    }
}

macro_rules! panel_pair_fn {
    ($name:ident, $nv:literal, $tiles:ident) => {
        /// One row block over a panel of this many vectors: the epilogue is chosen once
        /// (full or partial panel, rounding, fused add) and monomorphised into the tiles.
        ///
        /// # Safety
        /// As [`super::PanelFn`] for the AVX2 variant, with `p.nv` vectors.
        #[target_feature(enable = "avx2,fma")]
        unsafe fn $name(p: &PanelArgs, out: &Out) {
            // SAFETY: the caller's preconditions are those of every sink and tile below.
            unsafe {
                match *out {
                    Out::Q8 { c, ldc, ep } => {
                        let full = p.ncols == 8 * $nv;
                        let single = ep.requant.rounding == Rounding::Single;
                        let add = ep.add.map_or(0u8, |a| 1 + u8::from(a.params.rounding == Rounding::Single));
                        macro_rules! go {
                            ($f:literal, $s:literal, $a:literal) => {
                                $tiles(p, &Q8Rows::<$nv, $f, $s, $a>::new(p, c, ldc, ep))
                            };
                        }
                        match (full, single, add) {
                            (true, false, 0) => go!(true, false, 0),
                            (true, false, 1) => go!(true, false, 1),
                            (true, false, _) => go!(true, false, 2),
                            (true, true, 0) => go!(true, true, 0),
                            (true, true, 1) => go!(true, true, 1),
                            (true, true, _) => go!(true, true, 2),
                            (false, false, 0) => go!(false, false, 0),
                            (false, false, 1) => go!(false, false, 1),
                            (false, false, _) => go!(false, false, 2),
                            (false, true, 0) => go!(false, true, 0),
                            (false, true, 1) => go!(false, true, 1),
                            (false, true, _) => go!(false, true, 2),
                        }
                    }
                    Out::F32 { c, ldc, ep } => {
                        let sink = RawRows::<$nv> { acc: p.acc, cols: FCols::new(p, ep), i0: p.i0, c, ldc };
                        $tiles(p, &sink)
                    }
                }
            }
        }
    };
}

panel_pair_fn!(panel_pair_nv1, 1, tiles_nv1);
panel_pair_fn!(panel_pair_nv2, 2, tiles_nv2);

/// See [`super::PanelFn`]: the AVX2 int16-pair variant (6x8 and 6x16 tiles).
///
/// # Safety
/// As [`super::PanelFn`]; the CPU supports AVX2; `p.a16` is the widened block.
unsafe fn panel_pair(p: &PanelArgs, out: &Out) {
    // SAFETY: forwarded preconditions.
    unsafe {
        match p.nv {
            1 => panel_pair_nv1(p, out),
            2 => panel_pair_nv2(p, out),
            _ => unreachable!("avx2 panel of {} vectors", p.nv),
        }
    }
}
