//! AVX2 variants (8 int32 lanes): `i8_gemm_4x8c4_avx2` widens int8 to int16 and multiplies
//! with `vpmaddwd` (exact: a pair sum is at most 2 · 128 · 128; `vpmaddubsw` would saturate
//! int16), and `i8_gemm_6x16c4_avxvnni` uses ymm `vpdpbusd` on flipped weights like the
//! AVX-512 VNNI variant. Both share the 8-lane epilogues below.

use super::{row_tile, AccBuf, HybridEpilogue, Layout, Out, PanelArgs, QEpilogue, QGemmVariant, Simd};
use crate::quant::{AddParams, Rounding};
use crate::Isa;
use std::arch::x86_64::*;

/// `i8_gemm_4x8c4_avx2`: AVX2 without VNNI.
///
/// Per K quad and row: one 4-byte broadcast widened with `vpmovsxbw` (even int32 lanes see
/// `a0, a1`, odd lanes `a2, a3`; the panel holds the matching weight pairs), then two
/// `vpmaddwd` + `vpaddd` for 8 columns; lane pairs are added once at the end of K.
pub(super) const VARIANT_AVX2: QGemmVariant = QGemmVariant {
    name: "i8_gemm_4x8c4_avx2",
    isa: Isa::Avx2,
    mr: 4,
    nr: 8,
    extra: super::always,
    imp: super::Impl::Simd(&SIMD_AVX2),
};

/// `i8_gemm_6x16c4_avxvnni`: AVX-VNNI (VEX ymm `vpdpbusd`), for CPUs with AVX-VNNI and
/// without AVX-512 VNNI; 6x16 and 12x8 tiles.
pub(super) const VARIANT_AVXVNNI: QGemmVariant = QGemmVariant {
    name: "i8_gemm_6x16c4_avxvnni",
    isa: Isa::Avx2,
    mr: 6,
    nr: 16,
    extra: has_avxvnni,
    imp: super::Impl::Simd(&SIMD_AVXVNNI),
};

fn has_avxvnni() -> bool {
    std::is_x86_feature_detected!("avxvnni")
}

const SIMD_AVX2: Simd =
    Simd { layout: Layout::I16x8, lanes: 8, max_nv: 1, panel: panel_i16, rowsums: no_rowsums, pad: 0 };

const SIMD_AVXVNNI: Simd =
    Simd { layout: Layout::Vnni, lanes: 8, max_nv: 2, panel: panel_vnni, rowsums: rowsums_vnni, pad: 0 };

/// A register tile of this file: `rows x (nv * 8)` int32 sums, raw (before any correction),
/// written to `acc` (row stride `nv * 8`).
///
/// # Safety
/// `a` points at `rows` rows of `k` readable bytes, `lda` apart; `b` at a panel of `nv`
/// vectors in the variant's layout (`k.div_ceil(4)` quads); `acc` has room for the tile and is
/// 32-byte aligned; `rows` and `nv` are within the tile's limits; the CPU supports the variant.
type Tile =
    unsafe fn(rows: usize, nv: usize, a: *const i8, lda: usize, k: usize, b: *const u8, acc: *mut i32);

/// See [`super::PanelFn`]: the AVX2 int16 variant (one vector per panel, 4-row tiles).
///
/// # Safety
/// As [`super::PanelFn`]; the CPU supports AVX2.
unsafe fn panel_i16(p: &PanelArgs, out: &Out) {
    // SAFETY: forwarded preconditions; the CPU supports AVX2 (caller).
    unsafe { panel_nv::<1>(p, out, 4, tile_i16) }
}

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

/// The I16x8 layout needs no row sums; never called.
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

/// Dispatches the AVX2 int16 tile.
///
/// # Safety
/// See [`Tile`]; `nv == 1`, `rows <= 4`; the CPU supports AVX2.
unsafe fn tile_i16(rows: usize, nv: usize, a: *const i8, lda: usize, k: usize, b: *const u8, acc: *mut i32) {
    // SAFETY: forwarded preconditions; each arm's R equals `rows`.
    unsafe {
        match (nv, rows) {
            (1, 1) => tile_i16_r::<1>(a, lda, k, b, acc),
            (1, 2) => tile_i16_r::<2>(a, lda, k, b, acc),
            (1, 3) => tile_i16_r::<3>(a, lda, k, b, acc),
            (1, 4) => tile_i16_r::<4>(a, lda, k, b, acc),
            _ => unreachable!("avx2 tile {rows}x{nv}"),
        }
    }
}

/// One `R x 8` tile of the I16x8 layout over the whole K.
///
/// # Safety
/// See [`Tile`] with `rows = R`, `nv = 1`.
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_i16_r<const R: usize>(a: *const i8, lda: usize, k: usize, b: *const u8, out: *mut i32) {
    let mut acc = [[_mm256_setzero_si256(); 2]; R];
    // SAFETY (whole body): rows r < R hold k bytes at a + r * lda (never read past k); the panel
    // holds k.div_ceil(4) quads of 64 bytes; `out` has R * 8 values.
    unsafe {
        let mut step = |q: usize, full: bool| {
            let b0 = _mm256_loadu_si256(b.add(q * 64) as *const __m256i);
            let b1 = _mm256_loadu_si256(b.add(q * 64 + 32) as *const __m256i);
            for (i, row) in acc.iter_mut().enumerate() {
                let p = a.add(i * lda);
                let w = if full { (p.add(4 * q) as *const i32).read_unaligned() } else { quad(p, q, k) };
                let x = _mm256_cvtepi8_epi16(_mm_set1_epi32(w));
                row[0] = _mm256_add_epi32(row[0], _mm256_madd_epi16(x, b0));
                row[1] = _mm256_add_epi32(row[1], _mm256_madd_epi16(x, b1));
            }
        };
        for q in 0..k / 4 {
            step(q, true);
        }
        if !k.is_multiple_of(4) {
            step(k / 4, false);
        }
        for (i, row) in acc.iter().enumerate() {
            // [c0 c1 c4 c5 | c2 c3 c6 c7] -> [c0 .. c7].
            let h = _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_hadd_epi32(row[0], row[1]));
            _mm256_store_si256(out.add(i * 8) as *mut __m256i, h);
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
    // SAFETY (whole body): as in tile_i16_r, with quads of NV * 32 bytes and R * NV * 8 outputs.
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
            m_odd: _mm256_srli_epi64::<32>(m),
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
