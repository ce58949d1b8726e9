//! AVX-512F GEMM: 32-column panels (two zmm), `MR x 32` register tile with A broadcast,
//! masked loads/stores for column edges, 16-column half panel for narrow tails.
//!
//! Why it wins: an `MR x 32` tile needs `MR` broadcasts and 2 panel loads per `2 * MR` FMAs,
//! so at `MR = 12` the two FMA ports, not the load ports, are the limit (24 of 32 zmm hold
//! accumulators). Measured on Intel(R) Xeon(R) Processor (family 6 model 167, 2 shared
//! cores, noisy): see the figures in the docs of `VARIANT_12X32` and `VARIANT_8X32`.
// Off x86-64 only the stubs of this file are reachable; its x86 helpers stay compiled.
#![cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]

use super::{drive, pack_panels, panels_len, Call, GemmVariant, Geom, Region, TileArgs};
use crate::Isa;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

const NR: usize = 32;
const KC: usize = 512;

/// `f32_gemm_12x32_avx512`, the default AVX-512 kernel.
///
/// 12 rows x 32 columns: 24 accumulators, 2 B registers, one broadcast register.
/// Indicative (Intel(R) Xeon(R) Processor, model 167, best of 15 runs on a shared 2-core VM,
/// AVX-512 FMA peak ~208 GFLOP/s): 169 GFLOP/s at m=196 k=576 n=96, 160 at m=49 k=320 n=1280,
/// 130 at m=3136 k=24 n=144, 104 at m=12544 k=32 n=16; 1.6x the AVX2 6x16 kernel, ~5x `wide`,
/// and 3-6% ahead of the 8x32 tile on every shape but m=12544 k=16 n=96. Aligning the packed
/// panels to 64 bytes was worth 5-10% (no cache-line-split loads).
///
/// Later changes, GFLOP/s as the median of 3 interleaved best-of-25 runs (`B` hot / `B` cold, the
/// latter cycling through 24 copies of the weights as in a model run):
/// - balanced row tiles and the panel-outer loop order for `m <= 256` (see `drive`), with the
///   row tiles of a panel prefetching the next panel: m=49 k=320 n=1280 155 -> 158 hot,
///   106 -> 141-147 cold; m=49 k=960 n=320 153 -> 158 hot, 113 -> 149 cold; m=49 k=160 n=960
///   126 -> 160 cold.
/// - A rows addressed as base + index (one pointer per row, hoisted; one index increment per K
///   step instead of a chain of row-address adds): +2-8% on most shapes, e.g. m=3136 k=24
///   n=144 124 -> 128 hot / 133 -> 143 cold, m=196 k=384 n=64 167 -> 175, m=448 k=16 n=96
///   122 -> 128.
pub(super) const VARIANT_12X32: GemmVariant = GemmVariant {
    name: "f32_gemm_12x32_avx512",
    isa: Isa::Avx512,
    mr: 12,
    nr: NR,
    kc: KC,
    lanes: 16,
    pack: pack32,
    packed_len: len32,
    run: gemm_12x32,
};

/// `f32_gemm_8x32_avx512`: the same kernel with an 8-row tile (16 accumulators).
///
/// Kept for comparison: fewer rows mean fewer wasted rows on `m = 49` or `m = 196` tails, but
/// a higher load/FMA ratio (10 loads per 16 FMAs instead of 14 per 24). Indicative, same
/// machine: 97-161 GFLOP/s on the MobileNetV2 shapes, within a few % of 12x32 and usually behind.
pub(super) const VARIANT_8X32: GemmVariant = GemmVariant {
    name: "f32_gemm_8x32_avx512",
    isa: Isa::Avx512,
    mr: 8,
    nr: NR,
    kc: KC,
    lanes: 16,
    pack: pack32,
    packed_len: len32,
    run: gemm_8x32,
};

fn pack32(k: usize, n: usize, b: &[f32]) -> Vec<f32> {
    pack_panels(k, n, b, NR, true)
}

fn len32(k: usize, n: usize) -> usize {
    panels_len(k, n, NR, true)
}

/// # Safety
/// See [`super::GemmFn`]; the CPU supports AVX-512F.
unsafe fn gemm_12x32(call: &Call, region: Region) {
    let g = Geom { mr: 12, nr: NR, half: true, kc: KC };
    // SAFETY: forwarded preconditions; `tile` is this file's AVX-512 tile, supported per caller.
    unsafe { drive(&g, tile, call, region) }
}

/// # Safety
/// See [`super::GemmFn`]; the CPU supports AVX-512F.
unsafe fn gemm_8x32(call: &Call, region: Region) {
    let g = Geom { mr: 8, nr: NR, half: true, kc: KC };
    // SAFETY: forwarded preconditions; `tile` is this file's AVX-512 tile, supported per caller.
    unsafe { drive(&g, tile, call, region) }
}

/// Dispatches `rows x w` to the monomorphised tile.
///
/// # Safety
/// See [`super::TileFn`]; `rows <= 12`, `w` is 16 or 32, the CPU supports AVX-512F.
#[cfg(target_arch = "x86_64")]
unsafe fn tile(rows: usize, w: usize, t: &TileArgs) {
    // SAFETY: forwarded preconditions of TileFn; each arm's MR equals `rows`, NV * 16 equals w.
    unsafe {
        match (w, rows) {
            (32, 12) => tile_mxn::<12, 2>(t),
            (32, 11) => tile_mxn::<11, 2>(t),
            (32, 10) => tile_mxn::<10, 2>(t),
            (32, 9) => tile_mxn::<9, 2>(t),
            (32, 8) => tile_mxn::<8, 2>(t),
            (32, 7) => tile_mxn::<7, 2>(t),
            (32, 6) => tile_mxn::<6, 2>(t),
            (32, 5) => tile_mxn::<5, 2>(t),
            (32, 4) => tile_mxn::<4, 2>(t),
            (32, 3) => tile_mxn::<3, 2>(t),
            (32, 2) => tile_mxn::<2, 2>(t),
            (32, 1) => tile_mxn::<1, 2>(t),
            (16, 12) => tile_mxn::<12, 1>(t),
            (16, 11) => tile_mxn::<11, 1>(t),
            (16, 10) => tile_mxn::<10, 1>(t),
            (16, 9) => tile_mxn::<9, 1>(t),
            (16, 8) => tile_mxn::<8, 1>(t),
            (16, 7) => tile_mxn::<7, 1>(t),
            (16, 6) => tile_mxn::<6, 1>(t),
            (16, 5) => tile_mxn::<5, 1>(t),
            (16, 4) => tile_mxn::<4, 1>(t),
            (16, 3) => tile_mxn::<3, 1>(t),
            (16, 2) => tile_mxn::<2, 1>(t),
            (16, 1) => tile_mxn::<1, 1>(t),
            _ => unreachable!("avx512 gemm tile {rows}x{w}"),
        }
    }
}

/// # Safety
/// Never called: the variant that reaches it needs a CPU feature that is never detected off
/// x86-64 (the stub only keeps the variant table the same on every target).
#[cfg(not(target_arch = "x86_64"))]
unsafe fn tile(_rows: usize, _w: usize, _t: &TileArgs) {
    unreachable!("AVX-512 is never detected off x86-64")
}

/// Mask of the valid lanes of vector `v` when `ncols` columns are valid.
#[inline]
fn lane_mask(ncols: usize, v: usize) -> u16 {
    let cnt = ncols.saturating_sub(v * 16).min(16);
    ((1u32 << cnt) - 1) as u16
}

/// One `MR x (NV * 16)` tile.
///
/// # Safety
/// See [`super::TileFn`] with `rows = MR`, `w = NV * 16`; the CPU supports AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tile_mxn<const MR: usize, const NV: usize>(t: &TileArgs) {
    let mut mask = [0u16; NV];
    for (v, mk) in mask.iter_mut().enumerate() {
        *mk = lane_mask(t.ncols, v);
    }
    let mut acc = [[_mm512_setzero_ps(); NV]; MR];
    // SAFETY (whole body): the caller guarantees A covers MR rows x kc, B covers kc panel rows
    // of NV * 16 values, and C / bias / residual cover MR rows x ncols; masked accesses touch
    // only the first ncols columns.
    unsafe {
        if !t.first {
            for (i, row) in acc.iter_mut().enumerate() {
                for (v, x) in row.iter_mut().enumerate() {
                    *x = _mm512_maskz_loadu_ps(mask[v], t.c.add(i * t.ldc + v * 16));
                }
            }
        }
        let mut bp = t.b;
        // A rows through one base pointer per three rows (row 3j + r at base j + r * lda).
        // Written this way, LLVM keeps every row address in a register and steps one shared
        // index per K step, instead of recomputing the rows with a chain of additions that
        // compete with the FMAs for ports (+2-8%, see VARIANT_12X32).
        let mut ap = [t.a; 4];
        for (j, p) in ap.iter_mut().enumerate() {
            if 3 * j < MR {
                *p = t.a.add(3 * j * t.lda);
            }
        }
        // One K step: NV panel loads, MR broadcasts, MR * NV FMAs.
        let mut step = |bp: &mut *const f32, ap: &mut [*const f32; 4]| {
            let mut bv = [_mm512_setzero_ps(); NV];
            for (v, x) in bv.iter_mut().enumerate() {
                *x = _mm512_loadu_ps(bp.add(v * 16));
            }
            for (i, row) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*ap[i / 3].add((i % 3) * t.lda));
                for (v, x) in row.iter_mut().enumerate() {
                    *x = _mm512_fmadd_ps(av, bv[v], *x);
                }
            }
            *bp = bp.add(NV * 16);
            for p in ap.iter_mut().take(MR.div_ceil(3)) {
                *p = p.add(1);
            }
        };
        // The first pf_lines steps also prefetch one line each (a separate loop, so that the
        // common no-prefetch loop carries no extra branch).
        let pf_lines = t.pf_lines.min(t.kc);
        let mut pf = t.pf;
        for _ in 0..pf_lines {
            _mm_prefetch::<_MM_HINT_T0>(pf as *const i8);
            pf = pf.wrapping_add(16);
            step(&mut bp, &mut ap);
        }
        for _ in pf_lines..t.kc {
            step(&mut bp, &mut ap);
        }
        if !t.last {
            for (i, row) in acc.iter().enumerate() {
                for (v, x) in row.iter().enumerate() {
                    _mm512_mask_storeu_ps(t.c.add(i * t.ldc + v * 16), mask[v], *x);
                }
            }
            return;
        }
        let lo = _mm512_set1_ps(t.lo);
        let hi = _mm512_set1_ps(t.hi);
        // Without an activation the clamp is the identity (NaN and signed zeros included):
        // skipping it saves two instructions per output vector (~9% at k = 16).
        let clamp = t.lo != f32::NEG_INFINITY || t.hi != f32::INFINITY;
        let mut bias = [_mm512_setzero_ps(); NV];
        if !t.bias.is_null() {
            for (v, x) in bias.iter_mut().enumerate() {
                *x = _mm512_maskz_loadu_ps(mask[v], t.bias.add(v * 16));
            }
        }
        for (i, row) in acc.iter().enumerate() {
            for (v, &x) in row.iter().enumerate() {
                let mut y = x;
                if !t.bias.is_null() {
                    y = _mm512_add_ps(y, bias[v]);
                }
                if !t.res.is_null() {
                    y = _mm512_add_ps(y, _mm512_maskz_loadu_ps(mask[v], t.res.add(i * t.ldr + v * 16)));
                }
                // max(lo, y) / min(hi, y) return y when y is NaN, as Activation::apply does.
                if clamp {
                    y = _mm512_min_ps(hi, _mm512_max_ps(lo, y));
                }
                _mm512_mask_storeu_ps(t.c.add(i * t.ldc + v * 16), mask[v], y);
            }
        }
        if t.post {
            crate::f32::act::post_block512::<NV>(t.act, t.scale, t.c, t.ldc, MR, &mask);
        }
    }
}
