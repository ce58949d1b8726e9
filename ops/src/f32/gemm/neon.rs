//! aarch64 NEON GEMM: `8 x 8` register tile, 8-column panels (4-column last panel).
//!
//! Why this shape: aarch64 has 32 vector registers of 4 lanes. The tile keeps 16 accumulators
//! (8 rows x 2 vectors), loads 4 consecutive `A` values per row once (8 registers) and feeds
//! them to `fmla` by element (`vfmaq_laneq_f32`), so 4 K steps cost 8 `A` loads + 8 `B` loads
//! for 64 FMAs (the `wide` 6x8 tile: 6 broadcasts + 2 loads per 12 FMAs). 16 + 8 + 2 = 26
//! registers. K tails (`kc % 4`) broadcast one value per row. Each element is one FMA chain
//! over `k` in order, whatever tile covers it, so results do not depend on the row split.
//!
//! The epilogue (bias, residual, clamp, activation, multiplier) is [`epilogue`], one small
//! function. Non-clamp activations are the `Wide` level's (`f32::act::apply_wide`) per element:
//! the NEON variant is selected at the `Wide` level, so a fused epilogue and a separate
//! activation pass give the same bits.
//!
//! Not measured on ARM hardware (none available); correctness under qemu.
// Register tiles are indexed by row and vector together (acc[i][v], a[i], b[v]).
#![allow(clippy::needless_range_loop)]

use super::{drive, pack_panels, panels_len, Call, GemmVariant, Geom, Region, TileArgs};
use crate::isa::Feature;
use crate::Isa;
use std::arch::aarch64::*;

const NR: usize = 8;
const MR: usize = 8;
const KC: usize = 512;

/// `f32_gemm_8x8_neon`.
pub(super) const VARIANT: GemmVariant = GemmVariant {
    name: "f32_gemm_8x8_neon",
    isa: Isa::Wide.with(Feature::Neon),
    mr: MR,
    nr: NR,
    kc: KC,
    lanes: 4,
    pack: |k, n, b| pack_panels(k, n, b, NR, true),
    packed_len: |k, n| panels_len(k, n, NR, true),
    run: gemm_8x8,
};

/// # Safety
/// See [`super::GemmFn`].
unsafe fn gemm_8x8(call: &Call, region: Region) {
    let g = Geom { mr: MR, nr: NR, half: true, kc: KC };
    // SAFETY: forwarded preconditions; NEON is a baseline aarch64 feature.
    unsafe { drive(&g, tile, call, region) }
}

/// # Safety
/// See [`super::TileFn`]; `rows <= 8`, `w` is 8 or 4.
unsafe fn tile(rows: usize, w: usize, t: &TileArgs) {
    macro_rules! by_rows {
        ($nv:literal) => {
            match rows {
                8 => tile_m::<8, $nv>(t),
                7 => tile_m::<7, $nv>(t),
                6 => tile_m::<6, $nv>(t),
                5 => tile_m::<5, $nv>(t),
                4 => tile_m::<4, $nv>(t),
                3 => tile_m::<3, $nv>(t),
                2 => tile_m::<2, $nv>(t),
                1 => tile_m::<1, $nv>(t),
                _ => unreachable!("neon gemm tile of {rows} rows"),
            }
        };
    }
    // SAFETY: forwarded preconditions of TileFn; each arm's R equals `rows` and NV * 4 = w.
    unsafe {
        if w == NR {
            by_rows!(2)
        } else {
            by_rows!(1)
        }
    }
}

/// Reads `ncols` (at most `4 * NV`) values at `p`, zero past them, as `NV` vectors.
///
/// # Safety
/// `p` is valid for reading `ncols` values.
#[inline(always)]
unsafe fn load<const NV: usize>(p: *const f32, ncols: usize) -> [float32x4_t; NV] {
    // SAFETY: full vectors when all lanes are readable; otherwise a copy of ncols values.
    unsafe {
        if ncols >= 4 * NV {
            std::array::from_fn(|v| vld1q_f32(p.add(4 * v)))
        } else {
            let mut buf = [0.0f32; 8];
            std::ptr::copy_nonoverlapping(p, buf.as_mut_ptr(), ncols);
            std::array::from_fn(|v| vld1q_f32(buf.as_ptr().add(4 * v)))
        }
    }
}

/// Writes the first `ncols` (at most `4 * NV`) lanes of `x` to `p`.
///
/// # Safety
/// `p` is valid for writing `ncols` values.
#[inline(always)]
unsafe fn store<const NV: usize>(p: *mut f32, ncols: usize, x: &[float32x4_t; NV]) {
    // SAFETY: full vectors when all lanes are writable; otherwise a copy of ncols values.
    unsafe {
        if ncols >= 4 * NV {
            for (v, x) in x.iter().enumerate() {
                vst1q_f32(p.add(4 * v), *x);
            }
        } else {
            let mut buf = [0.0f32; 8];
            for (v, x) in x.iter().enumerate() {
                vst1q_f32(buf.as_mut_ptr().add(4 * v), *x);
            }
            std::ptr::copy_nonoverlapping(buf.as_ptr(), p, ncols);
        }
    }
}

/// The fused epilogue of one row: `+ bias`, `+ residual`, the clamp stage `[lo, hi]` (NaN
/// kept, as `Activation::apply`), then a non-clamp activation and the per-column multiplier.
#[inline(always)]
fn epilogue<const NV: usize>(
    mut y: [float32x4_t; NV],
    bias: Option<&[float32x4_t; NV]>,
    res: Option<[float32x4_t; NV]>,
    scale: Option<&[float32x4_t; NV]>,
    t: &TileArgs,
) -> [float32x4_t; NV] {
    // SAFETY: register-only NEON operations.
    unsafe {
        let (lo, hi) = (vdupq_n_f32(t.lo), vdupq_n_f32(t.hi));
        for v in 0..NV {
            let mut x = y[v];
            if let Some(b) = bias {
                x = vaddq_f32(x, b[v]);
            }
            if let Some(r) = res {
                x = vaddq_f32(x, r[v]);
            }
            // Compare-and-select keeps NaN (the comparisons are false).
            x = vbslq_f32(vcltq_f32(x, lo), lo, x);
            x = vbslq_f32(vcgtq_f32(x, hi), hi, x);
            if t.post {
                // The `Wide` level's activation (the bits of `apply_inplace_isa` there), then
                // the per-column multiplier.
                if !t.act.is_clamp() {
                    let mut a = [0.0f32; 4];
                    vst1q_f32(a.as_mut_ptr(), x);
                    let a = a.map(|v| crate::f32::act::apply_wide(t.act, v));
                    x = vld1q_f32(a.as_ptr());
                }
                if let Some(s) = scale {
                    x = vmulq_f32(x, s[v]);
                }
            }
            y[v] = x;
        }
        y
    }
}

/// One `R x 4 NV` tile.
///
/// # Safety
/// See [`super::TileFn`] with `rows = R`, `w = 4 * NV`.
#[inline(always)]
unsafe fn tile_m<const R: usize, const NV: usize>(t: &TileArgs) {
    let nc = t.ncols;
    // SAFETY (whole body): the caller guarantees A covers R rows x kc, B covers kc panel rows
    // of 4 * NV values, and C / bias / residual cover R rows x ncols; vector loads of A read
    // 4 values only while p + 4 <= kc.
    unsafe {
        let mut acc = [[vdupq_n_f32(0.0); NV]; R];
        if !t.first {
            for (i, x) in acc.iter_mut().enumerate() {
                *x = load::<NV>(t.c.add(i * t.ldc), nc);
            }
        }
        let w = 4 * NV;
        let mut p = 0;
        while p + 4 <= t.kc {
            let a: [float32x4_t; R] = std::array::from_fn(|i| vld1q_f32(t.a.add(i * t.lda + p)));
            macro_rules! step {
                ($l:literal) => {{
                    let bp = t.b.add((p + $l) * w);
                    let b: [float32x4_t; NV] = std::array::from_fn(|v| vld1q_f32(bp.add(4 * v)));
                    for i in 0..R {
                        for v in 0..NV {
                            acc[i][v] = vfmaq_laneq_f32::<$l>(acc[i][v], b[v], a[i]);
                        }
                    }
                }};
            }
            step!(0);
            step!(1);
            step!(2);
            step!(3);
            p += 4;
        }
        while p < t.kc {
            let bp = t.b.add(p * w);
            let b: [float32x4_t; NV] = std::array::from_fn(|v| vld1q_f32(bp.add(4 * v)));
            for i in 0..R {
                let a = vdupq_n_f32(*t.a.add(i * t.lda + p));
                for v in 0..NV {
                    acc[i][v] = vfmaq_f32(acc[i][v], b[v], a);
                }
            }
            p += 1;
        }
        if !t.last {
            for (i, x) in acc.iter().enumerate() {
                store::<NV>(t.c.add(i * t.ldc), nc, x);
            }
            return;
        }
        let bias = (!t.bias.is_null()).then(|| load::<NV>(t.bias, nc));
        let scale = (!t.scale.is_null()).then(|| load::<NV>(t.scale, nc));
        for (i, x) in acc.iter().enumerate() {
            let res = (!t.res.is_null()).then(|| load::<NV>(t.res.add(i * t.ldr), nc));
            let y = epilogue(*x, bias.as_ref(), res, scale.as_ref(), t);
            store::<NV>(t.c.add(i * t.ldc), nc, &y);
        }
    }
}
