//! Dense convolution lowered to the f32 GEMM (`groups == 1`): im2col of a band of output rows
//! into a thread-local scratch buffer, then [`gemm::gemm`] with the weights as a packed
//! `[kh * kw * cin, cout]` matrix and the bias + activation epilogue fused (every
//! [`Activation`], SiLU included, at the GEMM variant's level).
//!
//! Row `(oy, ox)` of the im2col matrix holds the `kh * kw * cin` input values under the kernel
//! in `(ky, kx, ci)` order, zeros for taps in the padding; the weight matrix row
//! `(ky * kw + kx) * cin + ci` matches it (this is the reference's `[k, cout]` layout, kept in
//! `PackedConv`'s weights and packed once more into a [`gemm::PackedB`] for the GEMM kernel).
//!
//! Why it wins for larger `cin`: the direct kernels broadcast one input value per FMA pair and
//! keep only 4 pixels x 2 registers of accumulators, and the 3x3 MobileViT layers use 48..80
//! output channels, so part of each 32-channel block is masked off; the GEMM's 12 x 32 tile has
//! a better load/FMA ratio and the `n = 48` / `n = 80` tails use a 16-wide half panel. The copy
//! costs `kh * kw * cin` moves per output pixel against `kh * kw * cin * cout` FMAs, 10-20% of
//! the GEMM's time at MobileViT shapes, but as much as the GEMM itself at `cin = 3` (27 values
//! a pixel), where the direct kernels stay ahead. Indicative figures (Intel(R) Xeon(R)
//! Processor, model 167, best of 40 interleaved runs on a shared 2-core VM; MobileViT-XS 3x3
//! layers, pad 1, stride 1; direct kernel of the same ISA in brackets):
//!
//! | layer (h, cin -> cout) | `12x32_avx512`               | `6x16_avx2`    | `6x8_wide` (SSE2) |
//! |------------------------|------------------------------|----------------|-------------------|
//! | 32, 48 -> 48           | 315 us, 134 GFLOP/s (609)    | 460 us (530)   | 1380 us (2276)    |
//! | 16, 64 -> 64           | 127 us, 148 GFLOP/s (236)    | 199 us (270)   | 616 us (916)      |
//! | 8, 80 -> 80            | 50 us, 147 GFLOP/s (132)     | 77 us (132)    | 237 us (318)      |
//! | 32, 96 -> 48           | 640 us, 132 GFLOP/s (1268)   | 922 us (1085)  | 2780 us (4101)    |
//! | 16, 128 -> 64          | 258 us, 145 GFLOP/s (479)    | 396 us (557)   | 1231 us (1735)    |
//! | 8, 160 -> 80           | 103 us, 143 GFLOP/s (266)    | 154 us (269)   | 469 us (604)      |
//!
//! The GEMM alone on the same `m x k x n` takes 85-90% of these times (143-177 GFLOP/s).
//!
//! At horizontal stride 1 (every MobileViT 3x3 layer) no im2col matrix is built: the GEMM reads
//! the padded input rows in place, one call per kernel row (see `rows_in_place`), with the same
//! bits. Median of 15 runs of 5, same machine, 12x32 AVX-512 GEMM: 32, 128 -> 64 1052 -> 930 us;
//! 32, 64 -> 64 529 -> 457 us; 16, 160 -> 80 420 -> 396 us; 8, 192 -> 96 147 -> 138 us.
//!
//! # Determinism
//! The im2col row of an output pixel does not depend on the band it falls in, and the GEMM
//! computes each row of `C` with the same operations whatever `m` or row tile covers it, so
//! results are bit-identical for any split of the output rows. Each element is the GEMM's
//! multiply-add chain over `(ky, kx, ci)` in order; the padding terms add `0 * w`, which leaves a
//! finite, non-zero partial sum unchanged (with an infinite or NaN weight they add NaN where the
//! direct kernels skip the tap).
//!
//! # Allocation
//! Each thread keeps one scratch buffer, grown on first use to at least [`BAND_VALUES`] values
//! (more only when a single output row needs more) and reused afterwards, so steady-state calls
//! do not allocate.

use super::{ConvShape, ConvVariant, Kind, PackedConv};
use crate::f32::gemm::{self, Epilogue};
use crate::{Activation, Isa};
use std::cell::RefCell;
use std::ops::Range;

/// Target size of one band's im2col matrix, in f32 values (256 KiB, so the band stays in L2
/// between being written and being read by the GEMM): a band is
/// `max(1, BAND_VALUES / (ow * kh * kw * cin))` output rows. (Measured: 8K to 128K values
/// perform alike at the MobileViT shapes; the whole image at once is up to 15% slower.)
pub const BAND_VALUES: usize = 64 * 1024;

/// `f32_conv_im2col_6x8_wide`: im2col + the `wide` 6x8 GEMM.
pub(super) const VARIANT_WIDE: ConvVariant =
    ConvVariant { name: "f32_conv_im2col_6x8_wide", isa: Isa::Wide, block: 1, kind: Kind::Im2col, run };

/// `f32_conv_im2col_6x16_avx2`: im2col + the AVX2 6x16 GEMM.
pub(super) const VARIANT_AVX2: ConvVariant =
    ConvVariant { name: "f32_conv_im2col_6x16_avx2", isa: Isa::Avx2, block: 1, kind: Kind::Im2col, run };

/// `f32_conv_im2col_12x32_avx512`: im2col + the AVX-512 12x32 GEMM.
pub(super) const VARIANT_AVX512: ConvVariant =
    ConvVariant { name: "f32_conv_im2col_12x32_avx512", isa: Isa::Avx512, block: 1, kind: Kind::Im2col, run };

thread_local! {
    /// This thread's im2col scratch (see the module docs).
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on a scratch slice of `need` values: the thread-local buffer, or a fresh one when
/// that is unavailable (thread teardown).
fn with_scratch<R>(need: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    let mut f = Some(f);
    let done = SCRATCH.try_with(|cell| {
        let mut buf = cell.try_borrow_mut().ok()?;
        if buf.len() < need {
            // Grow once to the whole budget, so that later layers with other shapes fit.
            buf.resize(need.max(BAND_VALUES), 0.0);
        }
        let f = f.take()?;
        Some(f(&mut buf[..need]))
    });
    match (done, f) {
        (Ok(Some(r)), _) => r,
        (_, Some(f)) => f(&mut vec![0.0; need]),
        (_, None) => unreachable!("the scratch closure ran but returned nothing"),
    }
}

/// Writes the im2col rows of output row `oy` (`ow` rows of `kh * kw * cin` values) to `dst`.
fn fill_row(s: &ConvShape, input: &[f32], oy: usize, dst: &mut [f32]) {
    let (cin, kw) = (s.cin, s.kw);
    let run = kw * cin;
    let k = s.kh * run;
    let row_len = s.w * cin;
    for (ox, d) in dst.chunks_exact_mut(k).take(s.ow).enumerate() {
        let ix0 = (ox * s.sw) as isize - s.pad.left as isize;
        let inside = ix0 >= 0 && ix0 as usize + kw <= s.w;
        for (ky, dr) in d.chunks_exact_mut(run).enumerate() {
            let iy = (oy * s.sh + ky) as isize - s.pad.top as isize;
            if iy < 0 || iy as usize >= s.h {
                dr.fill(0.0);
                continue;
            }
            let row = &input[iy as usize * row_len..(iy as usize + 1) * row_len];
            if inside {
                // All kx taps inside: one contiguous run of the NHWC row.
                let x0 = ix0 as usize * cin;
                dr.copy_from_slice(&row[x0..x0 + run]);
                continue;
            }
            for (kx, dd) in dr.chunks_exact_mut(cin).enumerate() {
                let ix = ix0 + kx as isize;
                if ix < 0 || ix as usize >= s.w {
                    dd.fill(0.0);
                } else {
                    let x0 = ix as usize * cin;
                    dd.copy_from_slice(&row[x0..x0 + cin]);
                }
            }
        }
    }
}

/// Stride-1 path: no im2col matrix. At horizontal stride 1 the window of output pixel `ox` in
/// kernel row `ky` is `kw * cin` consecutive values of the (zero-padded) input row, starting
/// `cin` values after the window of `ox - 1`: the rows of a matrix with `lda = cin`, read in
/// place. Each output row is `kh` GEMM calls (one per kernel row, with that row's `kw * cin`
/// rows of the weights), the later ones continuing each element's multiply-add chain from `C`
/// ([`gemm::gemm_accumulate`], the epilogue on the last), so every element is the same chain
/// over `(ky, kx, ci)` as with the im2col matrix, padding terms `0 * w` included: the same
/// bits. Only the band's input rows are copied, once, with their padding columns (instead of
/// `kh * kw` copies of every value).
fn rows_in_place(
    s: &ConvShape,
    input: &[f32],
    w: &PackedConv,
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
    rows: Range<usize>,
) {
    let cin = s.cin;
    let wp = s.pad.left + s.w + s.pad.right;
    let row_vals = wp * cin;
    let out_row = s.ow * s.cout;
    // Output rows per band: their input rows (band - 1) * sh + kh fill about BAND_VALUES.
    let band = (BAND_VALUES / row_vals.max(1)).saturating_sub(s.kh).div_ceil(s.sh).clamp(1, rows.len());
    let in_rows = (band - 1) * s.sh + s.kh;
    with_scratch(in_rows * row_vals, |buf| {
        let mut oy0 = rows.start;
        while oy0 < rows.end {
            let oy1 = (oy0 + band).min(rows.end);
            let n_in = (oy1 - oy0 - 1) * s.sh + s.kh;
            for (r, dst) in buf[..n_in * row_vals].chunks_exact_mut(row_vals).enumerate() {
                let iy = (oy0 * s.sh + r) as isize - s.pad.top as isize;
                if iy < 0 || iy as usize >= s.h {
                    dst.fill(0.0);
                    continue;
                }
                let src = &input[iy as usize * s.w * cin..(iy as usize + 1) * s.w * cin];
                let (left, rest) = dst.split_at_mut(s.pad.left * cin);
                let (mid, right) = rest.split_at_mut(s.w * cin);
                left.fill(0.0);
                mid.copy_from_slice(src);
                right.fill(0.0);
            }
            for oy in oy0..oy1 {
                let at = (oy - rows.start) * out_row;
                let o = &mut out[at..at + out_row];
                for (ky, bk) in w.gemm_rows.iter().enumerate() {
                    let start = ((oy - oy0) * s.sh + ky) * row_vals;
                    let a = &buf[start..start + (s.ow - 1) * cin + s.kw * cin];
                    if ky + 1 < s.kh {
                        let epi = Epilogue::none();
                        if ky == 0 {
                            gemm::gemm(s.ow, a, cin, bk, o, s.cout, &epi);
                        } else {
                            gemm::gemm_accumulate(s.ow, a, cin, bk, o, s.cout, &epi);
                        }
                    } else {
                        let epi = Epilogue { bias: Some(&bias[..s.cout]), residual: None, act, scale: None };
                        if ky == 0 {
                            gemm::gemm(s.ow, a, cin, bk, o, s.cout, &epi);
                        } else {
                            gemm::gemm_accumulate(s.ow, a, cin, bk, o, s.cout, &epi);
                        }
                    }
                }
            }
            oy0 = oy1;
        }
    });
}

/// Safe; `unsafe` only to fit [`super::ConvFn`]. The GEMM kernel is the one `w`'s matrix was
/// packed for (of the variant's ISA).
///
/// # Safety
/// None beyond what [`super::conv2d`] checks (all accesses are bounds-checked; the GEMM checks
/// its own arguments).
unsafe fn run(
    s: &ConvShape,
    input: &[f32],
    w: &PackedConv,
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
    rows: Range<usize>,
) {
    let b = w.gemm.as_ref().expect("im2col variants always pack a GEMM matrix");
    let k = s.kh * s.kw * s.cin;
    if rows.is_empty() || s.ow == 0 || s.cout == 0 {
        return;
    }
    if s.sw == 1 && w.gemm_rows.len() == s.kh {
        rows_in_place(s, input, w, bias, act, out, rows);
        return;
    }
    let band = (BAND_VALUES / (s.ow * k).max(1)).clamp(1, rows.len());
    let epi = Epilogue { bias: Some(&bias[..s.cout]), residual: None, act, scale: None };
    let out_row = s.ow * s.cout;
    with_scratch(band * s.ow * k, |buf| {
        let mut oy0 = rows.start;
        while oy0 < rows.end {
            let oy1 = (oy0 + band).min(rows.end);
            for (i, oy) in (oy0..oy1).enumerate() {
                fill_row(s, input, oy, &mut buf[i * s.ow * k..(i + 1) * s.ow * k]);
            }
            let m = (oy1 - oy0) * s.ow;
            let at = (oy0 - rows.start) * out_row;
            gemm::gemm(m, &buf[..m * k], k, b, &mut out[at..at + m * s.cout], s.cout, &epi);
            oy0 = oy1;
        }
    });
}
