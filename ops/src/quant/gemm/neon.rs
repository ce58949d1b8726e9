//! aarch64 variants (4 int32 lanes per vector, panels of 8 columns), on the shared driver:
//! - `i8_gemm_8x8c8_i8mm`: `smmla` (`i8mm`), 2x8 by 8x2 int8 blocks, weights in
//!   [`Layout::I8mm`] (column pairs of K octets), two rows of `A` combined per block;
//! - `i8_gemm_8x8c4_dotprod`: `sdot` by element (`dotprod`), weights in [`Layout::Sdot`]
//!   (4 K bytes per column), one 16-byte load of `A` per row feeding 4 K quads;
//! - `i8_gemm_4x8c4_neon`: plain Advanced SIMD on the same layout: `smull` / `smull2` to int16
//!   products, `sadalp` pair sums into int32, one `addp` per vector after the K loop.
//!
//! Both operands stay signed (no VNNI-style offset: `sdot` and `smmla` multiply signed bytes),
//! so `acc = Σ a·w` and the epilogue adds `bias[j] − zp_in · colsum[j]` (wrapping). Row tiles
//! are always full height: rows past the block's end repeat its last row and are not stored.
//! The K tails (past the last whole 16 or 8 bytes) go through a zero-padded stack copy of the
//! row, so no load reads past `A`; the packed weights are zero there.
//!
//! # Requantisation
//! Vectorised and bit-exact with [`crate::quant::Requant::apply`]: `sqrdmulh` is gemmlowp's
//! `SaturatingRoundingDoublingHighMul` exactly (including the `i32::MIN²` saturation), and the
//! rounding right shift is `srshl` by `−e` after adding `−1` to negative values (gemmlowp's
//! NEON `RoundingDivideByPOT`, half away from zero); single rounding is `smull` to int64 and
//! `srshl` by `−(31 − shift)`, narrowed with saturation. The fused ADD reuses both.
//!
//! `sdot` and `smmla` go through `asm!` (their intrinsics are not stable Rust yet), inside
//! functions compiled with the feature enabled, so the assembler accepts them.
//!
//! No ARM hardware was available: correctness is checked under qemu (`-cpu max` and
//! `cortex-a72`), speed is not measured (see README "Building for ARM").
// Register tiles are indexed by row and vector together (acc[i][v], a[i], b[v]).
#![allow(clippy::needless_range_loop)]

use super::{HybridEpilogue, Impl, Layout, Out, PanelArgs, QAdd, QEpilogue, QGemmVariant, Simd};
use crate::isa::Feature;
use crate::quant::vreq_neon::{AddK, Mq};
use crate::{Activation, Isa};
use std::arch::aarch64::*;
use std::arch::asm;

/// NEON (with the `wide` baseline every aarch64 CPU has).
const NEON: Isa = Isa::Wide.with(Feature::Neon);

/// `i8_gemm_4x8c4_neon`: plain NEON, 4x8 tiles (CPUs without `dotprod`: Cortex-A53/A72).
pub(super) const VARIANT_NEON: QGemmVariant = QGemmVariant {
    name: "i8_gemm_4x8c4_neon",
    isa: NEON,
    mr: 4,
    nr: 8,
    extra: super::always,
    imp: Impl::Simd(&SIMD_NEON),
};

/// `i8_gemm_8x8c4_dotprod`: `sdot`, 8x8 tiles (Cortex-A55/A76 and later).
pub(super) const VARIANT_DOTPROD: QGemmVariant = QGemmVariant {
    name: "i8_gemm_8x8c4_dotprod",
    isa: NEON.with(Feature::Dotprod),
    mr: 8,
    nr: 8,
    extra: super::always,
    imp: Impl::Simd(&SIMD_DOTPROD),
};

/// `i8_gemm_8x8c8_i8mm`: `smmla`, 8x8 tiles of 2x2 blocks (Armv8.6: Cortex-A510/A710/X2,
/// Neoverse V1/N2 and later).
pub(super) const VARIANT_I8MM: QGemmVariant = QGemmVariant {
    name: "i8_gemm_8x8c8_i8mm",
    isa: NEON.with(Feature::I8mm),
    mr: 8,
    nr: 8,
    extra: super::always,
    imp: Impl::Simd(&SIMD_I8MM),
};

const SIMD_NEON: Simd = Simd {
    layout: Layout::Sdot,
    lanes: 4,
    max_nv: 2,
    panel: panel_neon,
    rowsums: no_rowsums,
    widen: None,
    pad: 0,
};
const SIMD_DOTPROD: Simd = Simd {
    layout: Layout::Sdot,
    lanes: 4,
    max_nv: 2,
    panel: panel_dot,
    rowsums: no_rowsums,
    widen: None,
    pad: 0,
};
const SIMD_I8MM: Simd = Simd {
    layout: Layout::I8mm,
    lanes: 4,
    max_nv: 2,
    panel: panel_mmla,
    rowsums: no_rowsums,
    widen: None,
    pad: 0,
};

/// Most rows of a register tile.
const MR: usize = 8;
/// Columns of the widest panel.
const NR: usize = 8;

/// Raw `Σ a·w` of one tile: `MR` rows of `NR` columns.
type Tile = [[i32; NR]; MR];

/// The driver asks for row sums only for the offset (VNNI) layout, which no variant here uses.
///
/// # Safety
/// Never called (see above); the signature is the driver's.
unsafe fn no_rowsums(_: *const i8, _: usize, _: usize, _: usize, _: *mut i32) {
    unreachable!("row sums are only used by the VNNI layout");
}

/// Row pointers of a tile starting at row `r` of the block: rows past `p.rows` repeat the
/// block's last row (computed, never stored).
fn row_ptrs(p: &PanelArgs, r: usize) -> [*const i8; MR] {
    std::array::from_fn(|i| p.a.wrapping_add((r + i).min(p.rows - 1) * p.lda))
}

/// Copies `len <= N` bytes from `src` into a zeroed `N`-byte buffer.
///
/// # Safety
/// `src` has `len` readable bytes.
#[inline(always)]
unsafe fn padded<const N: usize>(src: *const i8, len: usize) -> [i8; N] {
    let mut buf = [0i8; N];
    // SAFETY: the caller guarantees `len` readable bytes; `len <= N` (asserted in debug).
    debug_assert!(len <= N);
    unsafe { std::ptr::copy_nonoverlapping(src, buf.as_mut_ptr(), len) };
    buf
}

// ---------------------------------------------------------------------------------------------
// Plain NEON: smull + sadalp.

/// One K quad of one row against `NV` weight vectors: `a4` holds the row's 4 bytes in lane
/// `L` (of 4); `acc[v]` keeps pair sums `[c0 k01, c0 k23, c1 k01, c1 k23]` (low) and the same
/// for columns 2, 3 (high).
///
/// # Safety
/// NEON must be available (a baseline aarch64 feature); the body is register-only.
#[inline(always)]
unsafe fn mac_neon<const L: i32, const NV: usize>(
    acc: &mut [[int32x4_t; 2]; NV],
    b: &[int8x16_t; NV],
    a: int8x16_t,
) {
    // SAFETY (whole body): register-only NEON operations; NEON is a baseline aarch64 feature.
    unsafe {
        let dup = vreinterpretq_s8_s32(vdupq_laneq_s32::<L>(vreinterpretq_s32_s8(a)));
        for v in 0..NV {
            let lo = vmull_s8(vget_low_s8(b[v]), vget_low_s8(dup));
            let hi = vmull_high_s8(b[v], dup);
            acc[v][0] = vpadalq_s16(acc[v][0], lo);
            acc[v][1] = vpadalq_s16(acc[v][1], hi);
        }
    }
}

/// Loads the `NV` weight vectors of K quad `q` of a panel `4 * NV` columns wide.
///
/// # Safety
/// `b` points at a panel of [`Layout::Sdot`] with more than `q` quads.
#[inline(always)]
unsafe fn load_b<const NV: usize>(b: *const i8, q: usize) -> [int8x16_t; NV] {
    // SAFETY: quad q of the panel spans 16 * NV bytes from b + 16 * NV * q (caller).
    std::array::from_fn(|v| unsafe { vld1q_s8(b.add(16 * NV * q + 16 * v)) })
}

/// The 4x(4 NV) tile of the plain NEON kernel.
///
/// # Safety
/// `a` rows have `k` readable bytes; `b` is a [`Layout::Sdot`] panel of `4 * NV` columns and
/// `k.div_ceil(4)` quads.
unsafe fn tile_neon<const NV: usize>(a: &[*const i8; MR], k: usize, b: *const i8, out: &mut Tile) {
    const R: usize = 4;
    // SAFETY (whole body): loads stay inside the rows (whole 16-byte chunks below k, the tail
    // through a stack copy) and inside the panel's quads (caller); the rest is registers.
    unsafe {
        let mut acc = [[[vdupq_n_s32(0); 2]; NV]; R];
        let chunks = k / 16;
        for c in 0..chunks {
            let av: [int8x16_t; R] = std::array::from_fn(|i| vld1q_s8(a[i].add(16 * c)));
            let q = 4 * c;
            let b0 = load_b::<NV>(b, q);
            let b1 = load_b::<NV>(b, q + 1);
            let b2 = load_b::<NV>(b, q + 2);
            let b3 = load_b::<NV>(b, q + 3);
            for i in 0..R {
                mac_neon::<0, NV>(&mut acc[i], &b0, av[i]);
                mac_neon::<1, NV>(&mut acc[i], &b1, av[i]);
                mac_neon::<2, NV>(&mut acc[i], &b2, av[i]);
                mac_neon::<3, NV>(&mut acc[i], &b3, av[i]);
            }
        }
        let rest = k - 16 * chunks;
        if rest > 0 {
            let av: [int8x16_t; R] =
                std::array::from_fn(|i| vld1q_s8(padded::<16>(a[i].add(16 * chunks), rest).as_ptr()));
            let q = 4 * chunks;
            let quads = rest.div_ceil(4);
            for i in 0..R {
                mac_neon::<0, NV>(&mut acc[i], &load_b::<NV>(b, q), av[i]);
                if quads > 1 {
                    mac_neon::<1, NV>(&mut acc[i], &load_b::<NV>(b, q + 1), av[i]);
                }
                if quads > 2 {
                    mac_neon::<2, NV>(&mut acc[i], &load_b::<NV>(b, q + 2), av[i]);
                }
                if quads > 3 {
                    mac_neon::<3, NV>(&mut acc[i], &load_b::<NV>(b, q + 3), av[i]);
                }
            }
        }
        for i in 0..R {
            for v in 0..NV {
                vst1q_s32(out[i].as_mut_ptr().add(4 * v), vpaddq_s32(acc[i][v][0], acc[i][v][1]));
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// dotprod: sdot by element.

/// `acc += Σ_t b[4c + t] · a[4L + t]` per lane `c` (`sdot acc.4s, b.16b, a.4b[L]`).
macro_rules! sdot_lane {
    ($acc:expr, $b:expr, $a:expr, $l:literal) => {
        asm!(
            concat!("sdot {0:v}.4s, {1:v}.16b, {2:v}.4b[", $l, "]"),
            inout(vreg) $acc,
            in(vreg) $b,
            in(vreg) $a,
            options(pure, nomem, nostack, preserves_flags)
        )
    };
}

/// The 8x(4 NV) tile of the `sdot` kernel.
///
/// # Safety
/// As [`tile_neon`]; the CPU has `dotprod`.
#[target_feature(enable = "dotprod")]
unsafe fn tile_dot<const NV: usize>(a: &[*const i8; MR], k: usize, b: *const i8, out: &mut Tile) {
    // SAFETY (whole body): as in tile_neon; `sdot` needs dotprod (the caller's guarantee).
    unsafe {
        let mut acc = [[vdupq_n_s32(0); NV]; MR];
        let chunks = k / 16;
        let quads = k.div_ceil(4);
        let mut c = 0;
        while c * 16 < k {
            let av: [int8x16_t; MR] = if c < chunks {
                std::array::from_fn(|i| vld1q_s8(a[i].add(16 * c)))
            } else {
                std::array::from_fn(|i| vld1q_s8(padded::<16>(a[i].add(16 * c), k - 16 * c).as_ptr()))
            };
            let q = 4 * c;
            let bv = load_b::<NV>(b, q);
            for i in 0..MR {
                for v in 0..NV {
                    sdot_lane!(acc[i][v], bv[v], av[i], "0");
                }
            }
            if q + 1 < quads {
                let bv = load_b::<NV>(b, q + 1);
                for i in 0..MR {
                    for v in 0..NV {
                        sdot_lane!(acc[i][v], bv[v], av[i], "1");
                    }
                }
            }
            if q + 2 < quads {
                let bv = load_b::<NV>(b, q + 2);
                for i in 0..MR {
                    for v in 0..NV {
                        sdot_lane!(acc[i][v], bv[v], av[i], "2");
                    }
                }
            }
            if q + 3 < quads {
                let bv = load_b::<NV>(b, q + 3);
                for i in 0..MR {
                    for v in 0..NV {
                        sdot_lane!(acc[i][v], bv[v], av[i], "3");
                    }
                }
            }
            c += 1;
        }
        for i in 0..MR {
            for v in 0..NV {
                vst1q_s32(out[i].as_mut_ptr().add(4 * v), acc[i][v]);
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// i8mm: smmla on 2x8 blocks.

/// `acc (2x2, row-major) += a (2x8) · b (2x8)ᵀ` (`smmla acc.4s, a.16b, b.16b`).
macro_rules! smmla {
    ($acc:expr, $a:expr, $b:expr) => {
        asm!(
            "smmla {0:v}.4s, {1:v}.16b, {2:v}.16b",
            inout(vreg) $acc,
            in(vreg) $a,
            in(vreg) $b,
            options(pure, nomem, nostack, preserves_flags)
        )
    };
}

/// The 8x(4 NV) tile of the `smmla` kernel: 4 row pairs x `2 NV` column pairs of 2x2 blocks.
///
/// # Safety
/// `a` rows have `k` readable bytes; `b` is a [`Layout::I8mm`] panel of `4 * NV` columns and
/// `k.div_ceil(8)` octets; the CPU has `i8mm`.
#[target_feature(enable = "i8mm")]
unsafe fn tile_mmla<const NV: usize>(a: &[*const i8; MR], k: usize, b: *const i8, out: &mut Tile) {
    // SAFETY (whole body): loads of A stay inside the rows (whole octets below k, the tail
    // through a stack copy), loads of B inside the panel's octets (caller); `smmla` needs i8mm
    // (the caller's guarantee).
    unsafe {
        let mut acc = [[[vdupq_n_s32(0); 2]; NV]; MR / 2];
        let octets = k.div_ceil(8);
        let full = k / 8;
        for o in 0..octets {
            let av: [int8x16_t; MR / 2] = if o < full {
                std::array::from_fn(|i| {
                    vcombine_s8(vld1_s8(a[2 * i].add(8 * o)), vld1_s8(a[2 * i + 1].add(8 * o)))
                })
            } else {
                let rest = k - 8 * o;
                std::array::from_fn(|i| {
                    let lo = padded::<8>(a[2 * i].add(8 * o), rest);
                    let hi = padded::<8>(a[2 * i + 1].add(8 * o), rest);
                    vcombine_s8(vld1_s8(lo.as_ptr()), vld1_s8(hi.as_ptr()))
                })
            };
            let bo = b.add(o * 32 * NV);
            let bv: [[int8x16_t; 2]; NV] =
                std::array::from_fn(|v| [vld1q_s8(bo.add(32 * v)), vld1q_s8(bo.add(32 * v + 16))]);
            for i in 0..MR / 2 {
                for v in 0..NV {
                    smmla!(acc[i][v][0], av[i], bv[v][0]);
                    smmla!(acc[i][v][1], av[i], bv[v][1]);
                }
            }
        }
        // Block (i, pair) holds [r0 c0, r0 c1, r1 c0, r1 c1]: zip the 64-bit halves into rows.
        for i in 0..MR / 2 {
            for v in 0..NV {
                let (x, y) = (vreinterpretq_s64_s32(acc[i][v][0]), vreinterpretq_s64_s32(acc[i][v][1]));
                vst1q_s32(out[2 * i].as_mut_ptr().add(4 * v), vreinterpretq_s32_s64(vzip1q_s64(x, y)));
                vst1q_s32(out[2 * i + 1].as_mut_ptr().add(4 * v), vreinterpretq_s32_s64(vzip2q_s64(x, y)));
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Panels: tiles then the epilogue.

/// Computes the raw tile at row `r` of the block into `t`.
type TileFn = unsafe fn(&PanelArgs, usize, &mut Tile);

/// # Safety
/// See [`super::PanelFn`].
unsafe fn panel_neon(p: &PanelArgs, out: &Out) {
    // SAFETY: the driver's panel contract (super::PanelFn) covers the tile's reads; NEON is
    // baseline.
    let tile: TileFn = match p.nv {
        1 => |p, r, t| unsafe { tile_neon::<1>(&row_ptrs(p, r), p.k, p.b.cast(), t) },
        _ => |p, r, t| unsafe { tile_neon::<2>(&row_ptrs(p, r), p.k, p.b.cast(), t) },
    };
    // SAFETY: as above.
    unsafe { run_panel(p, out, 4, tile) }
}

/// # Safety
/// See [`super::PanelFn`]; the CPU has `dotprod` (the variant's `isa`, checked by `qgemm`).
unsafe fn panel_dot(p: &PanelArgs, out: &Out) {
    // SAFETY: the driver's panel contract covers the reads; the variant requires dotprod and
    // qgemm checked that the CPU supports it.
    let tile: TileFn = match p.nv {
        1 => |p, r, t| unsafe { tile_dot::<1>(&row_ptrs(p, r), p.k, p.b.cast(), t) },
        _ => |p, r, t| unsafe { tile_dot::<2>(&row_ptrs(p, r), p.k, p.b.cast(), t) },
    };
    // SAFETY: as above.
    unsafe { run_panel(p, out, MR, tile) }
}

/// # Safety
/// See [`super::PanelFn`]; the CPU has `i8mm` (the variant's `isa`, checked by `qgemm`).
unsafe fn panel_mmla(p: &PanelArgs, out: &Out) {
    // SAFETY: the driver's panel contract covers the reads; the variant requires i8mm and
    // qgemm checked that the CPU supports it.
    let tile: TileFn = match p.nv {
        1 => |p, r, t| unsafe { tile_mmla::<1>(&row_ptrs(p, r), p.k, p.b.cast(), t) },
        _ => |p, r, t| unsafe { tile_mmla::<2>(&row_ptrs(p, r), p.k, p.b.cast(), t) },
    };
    // SAFETY: as above.
    unsafe { run_panel(p, out, MR, tile) }
}

/// Runs the tiles of height `mr` down the block and finishes each.
///
/// # Safety
/// See [`super::PanelFn`]; `tile` is safe to call on this panel.
unsafe fn run_panel(p: &PanelArgs, out: &Out, mr: usize, tile: TileFn) {
    let mut t: Tile = [[0; NR]; MR];
    match *out {
        Out::Q8 { c, ldc, ep } => {
            let cols = QCols::new(p, ep);
            let mut r = 0;
            while r < p.rows {
                let h = mr.min(p.rows - r);
                // SAFETY: tile reads inside the panel (caller); the rows r..r + h are inside the
                // block and the output (driver contract).
                unsafe {
                    tile(p, r, &mut t);
                    for i in 0..h {
                        let row = p.i0 + r + i;
                        cols.row(&t[i], c.add(row * ldc + p.j0), row);
                    }
                }
                r += h;
            }
        }
        Out::F32 { c, ldc, ep } => {
            let cols = FCols::new(p, ep);
            let mut r = 0;
            while r < p.rows {
                let h = mr.min(p.rows - r);
                // SAFETY: as above.
                unsafe {
                    tile(p, r, &mut t);
                    for i in 0..h {
                        let row = p.i0 + r + i;
                        cols.row(&t[i], c.add(row * ldc + p.j0), row);
                    }
                }
                r += h;
            }
        }
    }
}

/// Per-panel constants of the int8 epilogue.
struct QCols<'a> {
    nv: usize,
    ncols: usize,
    /// `bias[j] − zp_in · colsum[j]` (wrapping), per vector.
    colterm: [int32x4_t; 2],
    mq: [Mq; 2],
    zp_out: int32x4_t,
    lo: int32x4_t,
    hi: int32x4_t,
    add: Option<(AddK, &'a QAdd<'a>)>,
    j0: usize,
}

impl<'a> QCols<'a> {
    fn new(p: &PanelArgs, ep: &'a QEpilogue<'a>) -> QCols<'a> {
        let r = ep.requant;
        let col = |j: usize| j.min(p.ncols - 1);
        let mut ct = [0i32; NR];
        for (c, x) in ct.iter_mut().enumerate().take(p.ncols) {
            // SAFETY: colsum has the panel's columns (zero-padded to 16, driver contract).
            let cs = unsafe { *p.colsum.add(c) };
            *x = ep.bias[p.j0 + c].wrapping_sub(ep.zp_in.wrapping_mul(cs));
        }
        let mq = std::array::from_fn(|v| {
            Mq::new(std::array::from_fn(|l| r.channel(p.j0 + col(4 * v + l))), r.rounding)
        });
        // SAFETY: loads from a local array; register-only NEON operations.
        unsafe {
            QCols {
                nv: p.nv,
                ncols: p.ncols,
                colterm: [vld1q_s32(ct.as_ptr()), vld1q_s32(ct.as_ptr().add(4))],
                mq,
                zp_out: vdupq_n_s32(r.zp_out),
                lo: vdupq_n_s32(r.act_min),
                hi: vdupq_n_s32(r.act_max),
                add: ep.add.as_ref().map(|a| (AddK::new(a.params), a)),
                j0: p.j0,
            }
        }
    }

    /// Requantises one tile row and stores its `ncols` values at `c` (output row `row`).
    ///
    /// # Safety
    /// `c` has `ncols` writable values; the residual (if any) covers row `row`, columns
    /// `j0..j0 + ncols`.
    #[inline(always)]
    unsafe fn row(&self, acc: &[i32; NR], c: *mut i8, row: usize) {
        // SAFETY (whole body): loads from the tile row and local buffers; the residual read and
        // the store cover ncols values (caller).
        unsafe {
            let res = match &self.add {
                Some((_, a)) => padded::<NR>(a.residual.as_ptr().add(row * a.ld + self.j0), self.ncols),
                None => [0; NR],
            };
            let res16 = vmovl_s8(vld1_s8(res.as_ptr()));
            let mut y = [vdupq_n_s32(0); 2];
            for (v, y) in y.iter_mut().enumerate().take(self.nv) {
                let x = vaddq_s32(vld1q_s32(acc.as_ptr().add(4 * v)), self.colterm[v]);
                let mut q = vaddq_s32(self.mq[v].apply(x), self.zp_out);
                q = vminq_s32(vmaxq_s32(q, self.lo), self.hi);
                if let Some((k, _)) = &self.add {
                    let qb = if v == 0 { vmovl_s16(vget_low_s16(res16)) } else { vmovl_high_s16(res16) };
                    q = k.apply(q, qb);
                }
                *y = q;
            }
            // Every value is in [-128, 127] (clamped), so the narrowing is exact.
            let b = vmovn_s16(vcombine_s16(vmovn_s32(y[0]), vmovn_s32(y[1])));
            if self.ncols == NR {
                vst1_s8(c, b);
            } else {
                let mut buf = [0i8; NR];
                vst1_s8(buf.as_mut_ptr(), b);
                std::ptr::copy_nonoverlapping(buf.as_ptr(), c, self.ncols);
            }
        }
    }
}

/// Per-panel constants of the float (dynamic-range) epilogue.
struct FCols<'a> {
    nv: usize,
    ncols: usize,
    /// `−a_zp · colsum[j]` (wrapping), per vector.
    colterm: [int32x4_t; 2],
    scale: [float32x4_t; 2],
    bias: [float32x4_t; 2],
    act: Activation,
    residual: Option<(&'a [f32], usize)>,
    j0: usize,
}

impl<'a> FCols<'a> {
    fn new(p: &PanelArgs, ep: &'a HybridEpilogue<'a>) -> FCols<'a> {
        let (mut ct, mut sc, mut bs) = ([0i32; NR], [0f32; NR], [0f32; NR]);
        for c in 0..p.ncols {
            // SAFETY: colsum has the panel's columns (driver contract).
            let cs = unsafe { *p.colsum.add(c) };
            ct[c] = ep.a_zp.wrapping_mul(cs).wrapping_neg();
            sc[c] = ep.a_scale * ep.w_scale[p.j0 + c];
            bs[c] = ep.bias[p.j0 + c];
        }
        // SAFETY: loads from local arrays of NR values.
        unsafe {
            FCols {
                nv: p.nv,
                ncols: p.ncols,
                colterm: [vld1q_s32(ct.as_ptr()), vld1q_s32(ct.as_ptr().add(4))],
                scale: [vld1q_f32(sc.as_ptr()), vld1q_f32(sc.as_ptr().add(4))],
                bias: [vld1q_f32(bs.as_ptr()), vld1q_f32(bs.as_ptr().add(4))],
                act: ep.act,
                residual: ep.residual,
                j0: p.j0,
            }
        }
    }

    /// Rescales one tile row and stores its `ncols` values at `c` (output row `row`).
    ///
    /// # Safety
    /// `c` has `ncols` writable values; the residual (if any) covers row `row`, columns
    /// `j0..j0 + ncols`.
    #[inline(always)]
    unsafe fn row(&self, acc: &[i32; NR], c: *mut f32, row: usize) {
        // SAFETY (whole body): loads from the tile row and local buffers; the residual read and
        // the store cover ncols values (caller).
        unsafe {
            let res = match self.residual {
                Some((r, ld)) => padded_f32(r.as_ptr().add(row * ld + self.j0), self.ncols),
                None => [0.0; NR],
            };
            let mut y = [0f32; NR];
            for v in 0..self.nv {
                let x = vaddq_s32(vld1q_s32(acc.as_ptr().add(4 * v)), self.colterm[v]);
                // Multiply then add, separately rounded, as the reference (no fused multiply-add).
                let mut f = vaddq_f32(vmulq_f32(vcvtq_f32_s32(x), self.scale[v]), self.bias[v]);
                if self.residual.is_some() {
                    f = vaddq_f32(f, vld1q_f32(res.as_ptr().add(4 * v)));
                }
                vst1q_f32(y.as_mut_ptr().add(4 * v), act(f, self.act));
            }
            std::ptr::copy_nonoverlapping(y.as_ptr(), c, self.ncols);
        }
    }
}

/// [`Activation::apply`] on 4 lanes for the clamp activations (the only ones `qgemm_f32`
/// accepts), with its NaN and `−0.0` behaviour (selects, not `fmax`, which would turn `−0.0`
/// into `+0.0`).
#[inline(always)]
fn act(x: float32x4_t, a: Activation) -> float32x4_t {
    let (lo, hi) = a.bounds();
    // SAFETY: register-only NEON operations.
    unsafe {
        let (lo, hi) = (vdupq_n_f32(lo), vdupq_n_f32(hi));
        let x = vbslq_f32(vcltq_f32(x, lo), lo, x);
        vbslq_f32(vcgtq_f32(x, hi), hi, x)
    }
}

/// Copies `len <= NR` floats from `src` into a zeroed buffer.
///
/// # Safety
/// `src` has `len` readable values.
#[inline(always)]
unsafe fn padded_f32(src: *const f32, len: usize) -> [f32; NR] {
    let mut buf = [0f32; NR];
    debug_assert!(len <= NR);
    // SAFETY: the caller guarantees `len` readable values; `len <= NR`.
    unsafe { std::ptr::copy_nonoverlapping(src, buf.as_mut_ptr(), len) };
    buf
}
