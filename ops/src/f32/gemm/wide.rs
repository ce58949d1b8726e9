//! Portable GEMM on `wide::f32x8`: 8-column panels, `6 x 8` register tile.
//!
//! `wide` compiles to the build's target features: on a default x86-64 build an `f32x8` is two
//! SSE registers and `mul_add` is an unfused multiply then add (so this variant rounds like the
//! scalar reference, per element). Why it exists: the baseline for CPUs without AVX2 and for
//! other architectures; 12 accumulators fit the 16 SSE registers. Indicative on Intel(R) Xeon(R)
//! Processor (model 167, best of 15 runs on a shared 2-core VM, SSE2 build): 18-32 GFLOP/s on
//! MobileNetV2 pointwise shapes, ~10x the scalar reference (~2-3 GFLOP/s).

use super::{drive, pack_panels, panels_len, Call, GemmVariant, Geom, Region, TileArgs};
use crate::Isa;
use wide::{f32x8, CmpGt, CmpLt};

const NR: usize = 8;
const KC: usize = 512;

/// `f32_gemm_6x8_wide`.
pub(super) const VARIANT: GemmVariant = GemmVariant {
    name: "f32_gemm_6x8_wide",
    isa: Isa::Wide,
    mr: 6,
    nr: NR,
    kc: KC,
    lanes: 8,
    pack: |k, n, b| pack_panels(k, n, b, NR, false),
    packed_len: |k, n| panels_len(k, n, NR, false),
    run: gemm_6x8,
};

/// # Safety
/// See [`super::GemmFn`].
unsafe fn gemm_6x8(call: &Call, region: Region) {
    let g = Geom { mr: 6, nr: NR, half: false, kc: KC };
    // SAFETY: forwarded preconditions; `tile` needs no CPU feature beyond the build's.
    unsafe { drive(&g, tile, call, region) }
}

/// # Safety
/// See [`super::TileFn`]; `rows <= 6`, `w == 8`.
unsafe fn tile(rows: usize, _w: usize, t: &TileArgs) {
    // SAFETY: forwarded preconditions of TileFn; each arm's MR equals `rows`.
    unsafe {
        match rows {
            6 => tile_m::<6>(t),
            5 => tile_m::<5>(t),
            4 => tile_m::<4>(t),
            3 => tile_m::<3>(t),
            2 => tile_m::<2>(t),
            1 => tile_m::<1>(t),
            _ => unreachable!("wide gemm tile {rows}x8"),
        }
    }
}

/// Reads `ncols <= 8` values at `p`, zero past them.
///
/// # Safety
/// `p` is valid for reading `ncols` values.
#[inline(always)]
unsafe fn load(p: *const f32, ncols: usize) -> f32x8 {
    let mut v = [0.0f32; 8];
    // SAFETY: the caller guarantees ncols readable values at p; v has room for 8 >= ncols.
    unsafe { std::ptr::copy_nonoverlapping(p, v.as_mut_ptr(), ncols) };
    f32x8::new(v)
}

/// Writes the first `ncols <= 8` lanes of `x` to `p`.
///
/// # Safety
/// `p` is valid for writing `ncols` values.
#[inline(always)]
unsafe fn store(p: *mut f32, ncols: usize, x: f32x8) {
    let v = x.to_array();
    // SAFETY: the caller guarantees ncols writable values at p.
    unsafe { std::ptr::copy_nonoverlapping(v.as_ptr(), p, ncols) };
}

/// One `MR x 8` tile.
///
/// # Safety
/// See [`super::TileFn`] with `rows = MR`, `w = 8`.
unsafe fn tile_m<const MR: usize>(t: &TileArgs) {
    let nc = t.ncols;
    let mut acc = [f32x8::ZERO; MR];
    // SAFETY (whole body): the caller guarantees A covers MR rows x kc, B covers kc panel rows
    // of 8 values, and C / bias / residual cover MR rows x ncols.
    unsafe {
        if !t.first {
            for (i, x) in acc.iter_mut().enumerate() {
                *x = load(t.c.add(i * t.ldc), nc);
            }
        }
        let mut bp = t.b;
        let mut ap = t.a;
        for _ in 0..t.kc {
            let bv = f32x8::new(std::ptr::read_unaligned(bp as *const [f32; 8]));
            for (i, x) in acc.iter_mut().enumerate() {
                *x = f32x8::splat(*ap.add(i * t.lda)).mul_add(bv, *x);
            }
            bp = bp.add(NR);
            ap = ap.add(1);
        }
        if !t.last {
            for (i, x) in acc.iter().enumerate() {
                store(t.c.add(i * t.ldc), nc, *x);
            }
            return;
        }
        let lo = f32x8::splat(t.lo);
        let hi = f32x8::splat(t.hi);
        let bias = if t.bias.is_null() { f32x8::ZERO } else { load(t.bias, nc) };
        let scale = if t.scale.is_null() { None } else { Some(load(t.scale, nc)) };
        for (i, &x) in acc.iter().enumerate() {
            let mut y = x;
            if !t.bias.is_null() {
                y += bias;
            }
            if !t.res.is_null() {
                y += load(t.res.add(i * t.ldr), nc);
            }
            // Compare-and-blend keeps NaN (comparisons are false), as Activation::apply does.
            y = y.cmp_lt(lo).blend(lo, y);
            y = y.cmp_gt(hi).blend(hi, y);
            if t.post {
                y = crate::f32::act::post_wide8(t.act, scale, y);
            }
            store(t.c.add(i * t.ldc), nc, y);
        }
    }
}
