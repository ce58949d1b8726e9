//! AVX2 + FMA GEMM: 16-column panels (two ymm), `6 x 16` register tile with A broadcast,
//! plain loads/stores on full tiles and `vmaskmov` only on column edges (see `f32::ymm`), 8-column half panel for narrow tails.
//!
//! Why it wins: 12 accumulators + 2 B registers + 1 broadcast use 15 of the 16 ymm registers;
//! 6 broadcasts and 2 loads feed 12 FMAs. Indicative on Intel(R) Xeon(R) Processor (model 167,
//! best of 15 runs on a shared 2-core VM): 74-106 GFLOP/s on MobileNetV2 pointwise shapes
//! (105 at m=196 k=576 n=96), ~3.5x `wide` and ~40x the scalar reference.

use super::{drive, pack_panels, panels_len, Call, GemmVariant, Geom, Region, TileArgs};
#[cfg(target_arch = "x86_64")]
use crate::f32::ymm::{load, store};
use crate::Isa;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

const NR: usize = 16;
const KC: usize = 512;

/// `f32_gemm_6x16_avx2`.
pub(super) const VARIANT_6X16: GemmVariant = GemmVariant {
    name: "f32_gemm_6x16_avx2",
    isa: Isa::Avx2,
    mr: 6,
    nr: NR,
    kc: KC,
    lanes: 8,
    pack: |k, n, b| pack_panels(k, n, b, NR, true),
    packed_len: |k, n| panels_len(k, n, NR, true),
    run: gemm_6x16,
};

/// # Safety
/// See [`super::GemmFn`]; the CPU supports AVX2 and FMA.
unsafe fn gemm_6x16(call: &Call, region: Region) {
    let g = Geom { mr: 6, nr: NR, half: true, kc: KC };
    // SAFETY: forwarded preconditions; `tile` is this file's AVX2 tile, supported per caller.
    unsafe { drive(&g, tile, call, region) }
}

/// Dispatches `rows x w` to the monomorphised tile.
///
/// # Safety
/// See [`super::TileFn`]; `rows <= 6`, `w` is 8 or 16, the CPU supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
unsafe fn tile(rows: usize, w: usize, t: &TileArgs) {
    // SAFETY: forwarded preconditions of TileFn; each arm's MR equals `rows`, NV * 8 equals w.
    unsafe {
        match (w, rows) {
            (16, 6) => tile_mxn::<6, 2>(t),
            (16, 5) => tile_mxn::<5, 2>(t),
            (16, 4) => tile_mxn::<4, 2>(t),
            (16, 3) => tile_mxn::<3, 2>(t),
            (16, 2) => tile_mxn::<2, 2>(t),
            (16, 1) => tile_mxn::<1, 2>(t),
            (8, 6) => tile_mxn::<6, 1>(t),
            (8, 5) => tile_mxn::<5, 1>(t),
            (8, 4) => tile_mxn::<4, 1>(t),
            (8, 3) => tile_mxn::<3, 1>(t),
            (8, 2) => tile_mxn::<2, 1>(t),
            (8, 1) => tile_mxn::<1, 1>(t),
            _ => unreachable!("avx2 gemm tile {rows}x{w}"),
        }
    }
}

/// # Safety
/// Never callable: AVX2 is never detected off x86-64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn tile(_rows: usize, _w: usize, _t: &TileArgs) {
    unreachable!("AVX2 is never detected off x86-64")
}

/// `vmaskmov` mask of the valid lanes of vector `v` when `ncols` columns are valid.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn lane_mask(ncols: usize, v: usize) -> __m256i {
    let cnt = ncols.saturating_sub(v * 8).min(8) as i32;
    _mm256_cmpgt_epi32(_mm256_set1_epi32(cnt), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
}

/// One `MR x (NV * 8)` tile.
///
/// # Safety
/// See [`super::TileFn`] with `rows = MR`, `w = NV * 8`; the CPU supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_mxn<const MR: usize, const NV: usize>(t: &TileArgs) {
    // Plain loads and stores on full tiles: `vmaskmovps` stores are microcoded on AMD Zen.
    // Chosen once per tile as a constant (a run-time flag in the epilogue made LLVM keep the
    // accumulators in memory inside the k loop).
    // SAFETY: forwarded preconditions; FULL holds exactly when every column of the tile is valid.
    unsafe {
        if t.ncols >= NV * 8 {
            tile_body::<MR, NV, true>(t)
        } else {
            tile_body::<MR, NV, false>(t)
        }
    }
}

/// [`tile_mxn`] with `FULL`: all `NV * 8` columns valid (no masked accesses).
///
/// # Safety
/// As [`tile_mxn`], and `t.ncols >= NV * 8` when `FULL`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_body<const MR: usize, const NV: usize, const FULL: bool>(t: &TileArgs) {
    let mut mask = [_mm256_setzero_si256(); NV];
    for (v, mk) in mask.iter_mut().enumerate() {
        *mk = lane_mask(t.ncols, v);
    }
    let mut acc = [[_mm256_setzero_ps(); NV]; MR];
    // SAFETY (whole body): the caller guarantees A covers MR rows x kc, B covers kc panel rows
    // of NV * 8 values, and C / bias / residual cover MR rows x ncols; masked accesses touch
    // only the first ncols columns (vmaskmov does not fault on masked-off lanes).
    unsafe {
        if !t.first {
            for (i, row) in acc.iter_mut().enumerate() {
                for (v, x) in row.iter_mut().enumerate() {
                    *x = load::<FULL>(t.c.add(i * t.ldc + v * 8), mask[v]);
                }
            }
        }
        let mut bp = t.b;
        let mut ap = t.a;
        for _ in 0..t.kc {
            let mut bv = [_mm256_setzero_ps(); NV];
            for (v, x) in bv.iter_mut().enumerate() {
                *x = _mm256_loadu_ps(bp.add(v * 8));
            }
            for (i, row) in acc.iter_mut().enumerate() {
                let av = _mm256_broadcast_ss(&*ap.add(i * t.lda));
                for (v, x) in row.iter_mut().enumerate() {
                    *x = _mm256_fmadd_ps(av, bv[v], *x);
                }
            }
            bp = bp.add(NV * 8);
            ap = ap.add(1);
        }
        if !t.last {
            for (i, row) in acc.iter().enumerate() {
                for (v, x) in row.iter().enumerate() {
                    store::<FULL>(t.c.add(i * t.ldc + v * 8), mask[v], *x);
                }
            }
            return;
        }
        let lo = _mm256_set1_ps(t.lo);
        let hi = _mm256_set1_ps(t.hi);
        // Without an activation the clamp is the identity (NaN and signed zeros included).
        let clamp = t.lo != f32::NEG_INFINITY || t.hi != f32::INFINITY;
        let mut bias = [_mm256_setzero_ps(); NV];
        if !t.bias.is_null() {
            for (v, x) in bias.iter_mut().enumerate() {
                *x = load::<FULL>(t.bias.add(v * 8), mask[v]);
            }
        }
        for (i, row) in acc.iter().enumerate() {
            for (v, &x) in row.iter().enumerate() {
                let mut y = x;
                if !t.bias.is_null() {
                    y = _mm256_add_ps(y, bias[v]);
                }
                if !t.res.is_null() {
                    y = _mm256_add_ps(y, load::<FULL>(t.res.add(i * t.ldr + v * 8), mask[v]));
                }
                // max(lo, y) / min(hi, y) return y when y is NaN, as Activation::apply does.
                if clamp {
                    y = _mm256_min_ps(hi, _mm256_max_ps(lo, y));
                }
                store::<FULL>(t.c.add(i * t.ldc + v * 8), mask[v], y);
            }
        }
        if t.post {
            crate::f32::act::post_block256::<NV, FULL>(t.act, t.scale, t.c, t.ldc, MR, &mask);
        }
    }
}
