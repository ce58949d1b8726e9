//! The arenas' memory: alignment, and splitting one arena into a step's ranges.

use std::ops::Range;

/// Elements of slack an arena of `T` keeps so that [`aligned`] still leaves the plan's length.
pub(crate) fn slack<T>() -> usize {
    ARENA_ALIGN / std::mem::size_of::<T>()
}

/// Alignment in bytes of the arenas' first element: every plan offset is a multiple of 16
/// elements, so each f32 tensor starts on a cache line and 64-byte vector loads and stores do
/// not straddle two (misaligned, they cost about 0.4 ms of MobileNetV2's 4.7 ms).
const ARENA_ALIGN: usize = 64;

/// `buf` from its first [`ARENA_ALIGN`]-aligned element on (empty if it has none).
pub(crate) fn aligned<T>(buf: &mut [T]) -> &mut [T] {
    let skip = buf.as_ptr().align_offset(ARENA_ALIGN).min(buf.len());
    &mut buf[skip..]
}

/// Splits `arena` into the output and scratch ranges (mutable) and up to two input ranges
/// (shared). The planner guarantees that these ranges never overlap.
pub(crate) struct Io<'a, T> {
    pub(crate) out: &'a mut [T],
    pub(crate) scratch: &'a mut [T],
    pub(crate) x: &'a [T],
    pub(crate) second: Option<&'a [T]>,
}

pub(crate) fn split_io<'a, T>(
    arena: &'a mut [T],
    out: &Range<usize>,
    scratch: &Range<usize>,
    ins: &[Range<usize>],
) -> Io<'a, T> {
    let (left, rest) = arena.split_at_mut(out.start);
    let (o, right) = rest.split_at_mut(out.len());
    let mut shared: [(usize, &'a [T]); 3] = [(0, &[]), (0, &[]), (0, &[])];
    let mut count = 0;
    let mut sc: &'a mut [T] = &mut [];
    for (off, piece) in [(0usize, left), (out.end, right)] {
        if !scratch.is_empty() && scratch.start >= off && scratch.end <= off + piece.len() {
            let (a, rest) = piece.split_at_mut(scratch.start - off);
            let (s, b) = rest.split_at_mut(scratch.len());
            sc = s;
            shared[count] = (off, a);
            shared[count + 1] = (scratch.end, b);
            count += 2;
        } else {
            shared[count] = (off, piece);
            count += 1;
        }
    }
    let pick = |r: &Range<usize>| -> &'a [T] {
        for &(off, p) in &shared[..count] {
            if r.start >= off && r.end <= off + p.len() {
                return &p[r.start - off..r.end - off];
            }
        }
        &[]
    };
    let x = ins.first().map_or(&[][..], pick);
    let second = ins.get(1).map(pick);
    Io { out: o, scratch: sc, x, second }
}
