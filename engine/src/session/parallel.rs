//! Splitting work over the session's threads.

use rayon::prelude::*;
use std::ops::Range;

/// Runs `f` inside `pool` while the other workers spin, taking jobs as they appear, so each
/// layer's chunks are picked up at once instead of after a wake-up. The spinners stop when `f`
/// returns or panics (a panic is then propagated, not turned into a hang).
pub(crate) fn install_spinning<F: FnOnce() + Send>(pool: &rayon::ThreadPool, threads: usize, f: F) {
    use std::sync::atomic::{AtomicBool, Ordering};
    struct Done<'a>(&'a AtomicBool);
    impl Drop for Done<'_> {
        fn drop(&mut self) {
            self.0.store(true, Ordering::Release);
        }
    }
    pool.install(|| {
        let done = AtomicBool::new(false);
        rayon::join(
            || {
                let _done = Done(&done);
                f()
            },
            || spin_workers(threads.saturating_sub(1), &done),
        );
    })
}

/// Keeps `k` pool workers busy running whatever jobs appear until `done` is set. Built from
/// `rayon::join` (stack jobs, no allocation); a spinner that no worker stole runs last on
/// the caller and returns at once, so this cannot deadlock.
pub(crate) fn spin_workers(k: usize, done: &std::sync::atomic::AtomicBool) {
    use std::sync::atomic::Ordering;
    let spin = || {
        while !done.load(Ordering::Acquire) {
            match rayon::yield_now() {
                Some(rayon::Yield::Executed) => {}
                _ => std::hint::spin_loop(),
            }
        }
    };
    match k {
        0 => {}
        1 => spin(),
        _ => {
            rayon::join(spin, || spin_workers(k - 1, done));
        }
    }
}

/// Rows per GEMM chunk are a multiple of this (a multiple of every GEMM variant's tile
/// height: 6, 8, 12), so chunks do not end in partial tiles.
pub(crate) const GEMM_ROW_ALIGN: usize = 24;

/// Row alignment of a GEMM of `m` rows split over `threads`: `align` (whole tiles), or 1
/// when whole `align`-row chunks would leave the threads unbalanced (a 7x7 layer's 49 rows
/// would split 48 + 1); the kernels balance the tiles of any chunk.
pub(crate) fn gemm_row_align(m: usize, threads: usize, align: usize) -> usize {
    if m >= 16 * align * threads.max(1) {
        align
    } else {
        1
    }
}

/// True when a GEMM of `m` rows, reduction `k` and `n` columns on `threads` threads is better
/// cut along its columns ([`gemm::GemmSplit`]) than along its rows: few rows (each row chunk
/// would stream all of `B`, the larger operand when `m` is below `2n`), and not an expansion
/// (`n >= 2k`). An expansion feeds a depthwise layer that splits over rows; cut over columns,
/// half of every thread's depthwise input would come from the other core's cache (MobileNetV2's
/// 7x7 depthwise layers took 14-16 us at 2 threads after column-split expansions, 10-14 us
/// after row-split ones, against 10-13 us on one thread).
pub(crate) fn split_columns(m: usize, k: usize, n: usize, threads: usize) -> bool {
    threads > 1 && m < 16 * GEMM_ROW_ALIGN * threads && m <= 2 * n && n < 2 * k
}

/// Calls `f(rows, out_chunk)` over disjoint chunks of `rows` rows of `row_len` values,
/// in parallel when a pool exists: about `per_thread` chunks per thread (one when there are
/// fewer than `8 · per_thread` rows per thread), each a multiple of `align` rows.
#[allow(clippy::too_many_arguments)]
pub(crate) fn for_rows<T: Send, F>(
    pool: Option<&rayon::ThreadPool>,
    threads: usize,
    per_thread: usize,
    rows: usize,
    row_len: usize,
    align: usize,
    out: &mut [T],
    f: F,
) where
    F: Fn(Range<usize>, &mut [T]) + Sync,
{
    let out = &mut out[..rows * row_len];
    match pool {
        Some(pool) if rows > align => {
            // Few rows: one chunk per thread (14 rows in 4 chunks of 4 would split 8 + 6).
            let per_thread = if rows < 8 * threads * per_thread { 1 } else { per_thread };
            let tasks = threads * per_thread;
            let chunk = rows.div_ceil(tasks).div_ceil(align) * align;
            // Inside `pool.install` (see `execute`), so this runs on the pool's workers.
            pool.install(|| {
                out.par_chunks_mut(chunk * row_len).enumerate().for_each(|(i, o)| {
                    let start = i * chunk;
                    f(start..start + o.len() / row_len, o)
                })
            });
        }
        _ => f(0..rows, out),
    }
}

/// Splits a range of global output rows (image-major, `oh` rows per image) into
/// per-image segments: `f(image, rows within image, offset of the segment in the chunk)`.
pub(crate) fn for_images(rows: Range<usize>, oh: usize, mut f: impl FnMut(usize, Range<usize>, usize)) {
    let mut r = rows.start;
    while r < rows.end {
        let img = r / oh;
        let end = ((img + 1) * oh).min(rows.end);
        f(img, (r - img * oh)..(end - img * oh), r - rows.start);
        r = end;
    }
}
