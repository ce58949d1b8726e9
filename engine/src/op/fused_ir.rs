//! A fused inverted-residual block: expand (1x1, or a dense convolution such as the stem) →
//! depthwise → project (1x1), run band by band so the expanded and depthwise tensors never
//! leave a band of L2-sized scratch. The planner ([`crate::plan`]) decides where to fuse;
//! this module runs a fused step.

use super::conv::{Conv, ConvWeights};
use super::{Op, RunCx};
use crate::error::Error;
use crate::graph::Graph;
use crate::session::parallel::for_images;
use rayon::prelude::*;
use stairnet_ops::f32::conv::ConvShape;
use stairnet_ops::f32::dwconv::DwShape;
use stairnet_ops::f32::{conv, dwconv, gemm};
use std::ops::Range;

/// The geometry of a fused block at one input size.
#[derive(Clone, Copy, Debug)]
pub struct FusedIr {
    /// Node of the first convolution: a 1x1 expansion, or a dense convolution (the stem).
    pub expand: usize,
    /// Geometry of the first convolution when it is a dense convolution (`None`: 1x1).
    pub expand_conv: Option<ConvShape>,
    /// Node of the depthwise convolution.
    pub dw: usize,
    /// Node of the 1x1 projection.
    pub project: usize,
    /// The depthwise geometry over a whole image.
    pub dw_shape: DwShape,
    /// Images.
    pub images: usize,
    /// Input values per image.
    pub in_image_len: usize,
    /// Output rows per band.
    pub band: usize,
    /// Parallel segments (each with its own scratch and carried-over rows).
    pub segments: usize,
    /// Scratch floats per segment.
    pub per_segment: usize,
}

/// Rows at the end of each fused segment handed out one at a time when several threads share
/// a block: the 14x14 and 28x28 blocks have one band per segment, so without them a thread
/// that finished first had nothing to take (a single run lost about 135 us of 2.7 ms waiting
/// at block ends). With one row: MobileNetV2 at 2 threads, 3,600-3,000 runs per setting,
/// fastest tenth 2.602 -> 2.563 and 2.607 -> 2.593 ms, median 2.745 -> 2.723 and
/// 2.805 -> 2.767 ms; two rows gained less.
const FUSED_TAIL_ROWS: usize = 1;

fn conv_of(graph: &Graph, i: usize) -> Result<&Conv, Error> {
    match graph.nodes.get(i).map(|n| &n.op) {
        Some(Op::Conv(c)) => Ok(c),
        _ => Err(Error::internal(format!("fused block node {i} is not a convolution"))),
    }
}

/// Runs a fused block: each of `f.segments` contiguous parts of the output rows is computed
/// band by band, expanded rows carried over between bands, so every expanded value of a
/// segment is computed once.
pub(crate) fn run(
    graph: &Graph,
    f: &FusedIr,
    x: &[f32],
    res: Option<&[f32]>,
    out: &mut [f32],
    scratch: &mut [f32],
    cx: &RunCx<'_>,
) -> Result<(), Error> {
    let (ex, dw, pr) = (conv_of(graph, f.expand)?, conv_of(graph, f.dw)?, conv_of(graph, f.project)?);
    let (ConvWeights::Depthwise(w2), ConvWeights::Pointwise(b3)) = (&dw.weights, &pr.weights) else {
        return Err(Error::internal("fused block without depthwise and pointwise weights"));
    };
    match (&ex.weights, f.expand_conv) {
        (ConvWeights::Pointwise(_), None) | (ConvWeights::General(_), Some(_)) => {}
        _ => return Err(Error::internal("fused block expansion does not match its geometry")),
    }
    let s = f.dw_shape;
    let (cin, e, cout) = (ex.cin, ex.cout, pr.cout);
    let rows_total = f.images * s.oh;
    let row_len = s.ow * cout;
    // Output rows oy0..oy1 of image `img` into `o` (exactly those rows). `carry` is the image
    // and the input rows [ha, hb) whose expanded values `ebuf` holds; a band that starts
    // inside them (the next band of the same run) reuses the overlap.
    let band = |img: usize,
                oy0: usize,
                oy1: usize,
                o: &mut [f32],
                carry: &mut (usize, usize, usize),
                sc: &mut [f32]| {
        let (ebuf, dbuf) = sc.split_at_mut(((f.band - 1) * s.sh + s.kh) * s.w * e);
        let x_img = &x[img * f.in_image_len..(img + 1) * f.in_image_len];
        let a = (oy0 * s.sh).saturating_sub(s.pad.top);
        let b = ((oy1 - 1) * s.sh + s.kh).saturating_sub(s.pad.top).min(s.h);
        let (cimg, ha, hb) = *carry;
        let first_new = if cimg == img && a >= ha && a < hb {
            ebuf.copy_within((a - ha) * s.w * e..(hb - ha) * s.w * e, 0);
            hb
        } else {
            a
        };
        if b > first_new {
            let dst = &mut ebuf[(first_new - a) * s.w * e..(b - a) * s.w * e];
            match (&ex.weights, f.expand_conv) {
                (ConvWeights::General(wc), Some(cs)) => {
                    conv::conv2d(&cs, x_img, wc, &ex.bias, ex.act, dst, first_new..b);
                }
                (ConvWeights::Pointwise(b1), _) => {
                    let epi =
                        gemm::Epilogue { bias: Some(&ex.bias), residual: None, act: ex.act, scale: None };
                    let src = &x_img[first_new * s.w * cin..b * s.w * cin];
                    gemm::gemm((b - first_new) * s.w, src, cin, b1, dst, e, &epi);
                }
                // Checked above.
                _ => {}
            }
        }
        *carry = (img, a, b);
        let band_rows = oy1 - oy0;
        let top = (a + s.pad.top) - oy0 * s.sh;
        let bottom = ((band_rows - 1) * s.sh + s.kh).saturating_sub(b - a + top);
        let bs = dwconv::DwShape {
            h: b - a,
            pad: stairnet_ops::Pad4 { top, bottom, ..s.pad },
            oh: band_rows,
            ..s
        };
        let d = &mut dbuf[..band_rows * s.ow * e];
        let src = &ebuf[..(b - a) * s.w * e];
        dwconv::dwconv(&bs, src, w2, &dw.bias, dw.act, None, d, 0..band_rows);
        let res_img = res.map(|rr| &rr[img * s.oh * row_len..(img + 1) * s.oh * row_len]);
        let epi = gemm::Epilogue {
            bias: Some(&pr.bias),
            residual: res_img.map(|rr| (&rr[oy0 * row_len..oy1 * row_len], cout)),
            act: pr.act,
            scale: None,
        };
        gemm::gemm(band_rows * s.ow, d, e, b3, o, cout, &epi);
    };
    // A claimed band of global rows (it may span two images) through `band`.
    let claimed = |rows: Range<usize>, o: &mut [f32], carry: &mut (usize, usize, usize), sc: &mut [f32]| {
        for_images(rows, s.oh, |img, r, off| {
            band(img, r.start, r.end, &mut o[off * row_len..(off + r.len()) * row_len], carry, sc)
        });
    };
    let tail = if f.segments > 1 { FUSED_TAIL_ROWS } else { 0 };
    let bands = stairnet_ops::bands::Bands::with_tail(out, rows_total, row_len, f.segments, f.band, tail);
    // Each segment's owner works it from the front (expanded rows carry over between its
    // bands), then takes the other segments' remaining bands from the back, so a thread
    // that runs slow (a busy core) is relieved at the cost of a halo per stolen band.
    let work = |seg: usize, sc: &mut [f32]| {
        let mut carry = (usize::MAX, 0, 0);
        while let Some((r, o)) = bands.take_front(seg) {
            claimed(r, o, &mut carry, sc);
        }
        for other in (1..bands.segments()).map(|i| (seg + i) % bands.segments()) {
            while let Some((r, o)) = bands.take_back(other) {
                claimed(r, o, &mut carry, sc);
            }
        }
    };
    match cx.pool {
        Some(p) if bands.segments() > 1 => p.install(|| {
            scratch[..f.per_segment * bands.segments()]
                .par_chunks_mut(f.per_segment)
                .enumerate()
                .for_each(|(seg, sc)| work(seg, sc))
        }),
        _ => work(0, &mut scratch[..f.per_segment]),
    }
    Ok(())
}
