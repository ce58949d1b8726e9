//! Running an integer program: the float plan's steps (unfused) over an int8 or int16 arena.

use super::compile::{QBias, QLayer, QModel, QNode, QOp, QWeights};
use crate::error::Error;
use crate::op::conv::ConvGeom;
use crate::op::Geom;
use crate::plan::{Plan, Step, StepKind};
use crate::session::parallel::{for_images, for_rows, gemm_row_align};
use crate::session::{split_io, Io};
use crate::shape::Shape;
use stairnet_ops::quant::{conv, dwconv, gemm, i16 as q16, pool, quantize};

/// Rows per integer GEMM chunk are a multiple of this: of every integer GEMM tile height
/// (6 for VNNI, 16 for AMX, 4, 6 and 8 for AVX2 and int16), so chunks end on whole tiles.
const QGEMM_ROW_ALIGN: usize = 48;

/// Values quantized per chunk when converting the input.
const CHUNK: usize = 768;

/// Quantizes NCHW f32 `src` of shape `s` into NHWC `dst` with `q`, through `conv_chunk`
/// (the vectorised quantizer of the element type): pixels are interleaved into a small f32
/// buffer, which is then quantized straight into its contiguous NHWC place.
fn quantize_input<T: Copy>(src: &[f32], s: Shape, dst: &mut [T], conv_chunk: impl Fn(&[f32], &mut [T])) {
    let hw = s.h() * s.w();
    let c = s.c().max(1);
    let px = (CHUNK / c).max(1);
    let mut buf = [0f32; CHUNK];
    for b in 0..s.n() {
        let img = &src[b * c * hw..(b + 1) * c * hw];
        let out = &mut dst[b * c * hw..(b + 1) * c * hw];
        let mut p0 = 0;
        while p0 < hw {
            let np = px.min(hw - p0);
            if np * c > CHUNK {
                // More channels than the buffer holds: one pixel at a time, in pieces.
                for ch in 0..c {
                    conv_chunk(&img[ch * hw + p0..ch * hw + p0 + 1], &mut out[p0 * c + ch..p0 * c + ch + 1]);
                }
                p0 += 1;
                continue;
            }
            for ch in 0..c {
                let plane = &img[ch * hw + p0..ch * hw + p0 + np];
                for (p, &v) in plane.iter().enumerate() {
                    buf[p * c + ch] = v;
                }
            }
            conv_chunk(&buf[..np * c], &mut out[p0 * c..(p0 + np) * c]);
            p0 += np;
        }
    }
}

/// Runs `q` on `plan` (an unfused plan of the model's graph): quantizes `input` (NCHW),
/// runs every step in the integer domain and dequantizes the output into `out`. With
/// `times`, pushes the seconds of the input quantization and of every step.
#[allow(clippy::too_many_arguments)]
pub(crate) fn execute(
    q: &QModel,
    plan: &Plan,
    arena8: &mut [i8],
    arena16: &mut [i16],
    input: &[f32],
    out: &mut [f32],
    pool: Option<&rayon::ThreadPool>,
    threads: usize,
    mut times: Option<&mut Vec<f64>>,
) -> Result<(), Error> {
    let (pin, pout) = (&plan.inputs[0], &plan.outputs[0]);
    let n_out = pout.shape.numel();
    let mut clock = std::time::Instant::now();
    let mut tick = |times: &mut Option<&mut Vec<f64>>| {
        if let Some(t) = times {
            t.push(clock.elapsed().as_secs_f64());
            clock = std::time::Instant::now();
        }
    };
    let oq = q.output();
    if q.format == super::QFormat::Int16x8 {
        let a = &mut arena16[..plan.arena_len];
        let iq = q.input;
        quantize_input(input, pin.shape, &mut a[pin.range.clone()], |x, o| q16::quantize_i16(x, iq, o));
        tick(&mut times);
        for step in &plan.steps {
            run_step16(node_of(q, step)?, step, a, pool, threads)?;
            tick(&mut times);
        }
        q16::dequantize_i16(&a[pout.range.start..pout.range.start + n_out], oq, &mut out[..n_out]);
    } else {
        let a = &mut arena8[..plan.arena_len];
        let iq = q.input;
        let s = pin.shape;
        let (img, hw, c, w) = (s.image_len(), s.h() * s.w(), s.c(), s.w());
        let dst = &mut a[pin.range.clone()];
        let isa = stairnet_ops::Isa::detect();
        // Split over image rows like the layers (each thread quantizes the rows it reads first).
        for_rows(pool, threads, 1, s.n() * s.h(), w * c, 1, dst, |rows, o| {
            for_images(rows, s.h(), |b, r, off| {
                let x = &input[b * img..(b + 1) * img];
                let o = &mut o[off * w * c..(off + r.len()) * w * c];
                quantize::quantize_nchw_pixels_i8_isa(isa, x, c, hw, r.start * w..r.end * w, iq, o);
            });
        });
        tick(&mut times);
        for step in &plan.steps {
            run_step8(q, node_of(q, step)?, step, a, pool, threads)?;
            tick(&mut times);
        }
        quantize::dequantize_i8(&a[pout.range.start..pout.range.start + n_out], oq, &mut out[..n_out]);
    }
    Ok(())
}

fn node_of<'q>(q: &'q QModel, step: &Step) -> Result<&'q QNode, Error> {
    q.nodes
        .get(step.node)
        .ok_or_else(|| Error::internal(format!("integer program has no node {}", step.node)))
}

fn geom(step: &Step) -> Result<&Geom, Error> {
    match &step.kind {
        StepKind::Op(g) => Ok(g),
        StepKind::Fused(_) => Err(Error::internal("integer programs run unfused")),
    }
}

fn mismatch(node: &QNode, g: &Geom) -> Error {
    let op = match node.op {
        QOp::Layer(_) => "layer",
        QOp::Mean { .. } => "mean",
    };
    Error::internal(format!("integer {op} planned as {g:?}"))
}

fn bias32(l: &QLayer) -> &[i32] {
    match &l.bias {
        QBias::I32(b) => b,
        QBias::I64(_) => &[],
    }
}

fn bias64(l: &QLayer) -> &[i64] {
    match &l.bias {
        QBias::I64(b) => b,
        QBias::I32(_) => &[],
    }
}

fn run_step8(
    q: &QModel,
    node: &QNode,
    step: &Step,
    arena: &mut [i8],
    pool: Option<&rayon::ThreadPool>,
    threads: usize,
) -> Result<(), Error> {
    let Io { out, x, second: res, .. } = split_io(arena, &step.output, &step.scratch, &step.inputs);
    let g = geom(step)?;
    match (&node.op, g) {
        (
            QOp::Layer(l),
            Geom::Conv(ConvGeom::Gemm { m, .. }) | Geom::Dense(crate::op::dense::DenseGeom { rows: m }),
        ) => {
            let m = *m;
            let QWeights::Gemm8(b) = &l.weights else { return Err(mismatch(node, g)) };
            let (k, nn) = (b.k(), b.n());
            for_rows(pool, threads, 1, m, nn, gemm_row_align(m, threads, QGEMM_ROW_ALIGN), out, |rows, o| {
                let add = match (&l.add, res) {
                    (Some(p), Some(r)) => {
                        Some(gemm::QAdd { residual: &r[rows.start * nn..rows.end * nn], ld: nn, params: p })
                    }
                    _ => None,
                };
                let ep = gemm::QEpilogue { bias: bias32(l), zp_in: l.zp_in, requant: &l.requant, add };
                gemm::qgemm(rows.len(), &x[rows.start * k..rows.end * k], k, b, o, nn, &ep);
            });
        }
        (QOp::Layer(l), Geom::Conv(ConvGeom::Depthwise(s, images))) => {
            let QWeights::Depthwise8(w) = &l.weights else { return Err(mismatch(node, g)) };
            let row_len = s.ow * s.c;
            let img_len = s.h * s.w * s.c;
            for_rows(pool, threads, 2, images * s.oh, row_len, 1, out, |rows, o| {
                for_images(rows, s.oh, |img, r, off| {
                    let input = &x[img * img_len..(img + 1) * img_len];
                    let o = &mut o[off * row_len..(off + r.len()) * row_len];
                    dwconv::qdwconv(s, input, l.zp_in, w, bias32(l), &l.requant, o, r);
                });
            });
        }
        (QOp::Layer(l), Geom::Conv(ConvGeom::Direct(s, images))) => {
            let QWeights::Conv8(w) = &l.weights else { return Err(mismatch(node, g)) };
            let row_len = s.ow * s.cout;
            let img_len = s.h * s.w * s.cin;
            for_rows(pool, threads, 2, images * s.oh, row_len, 1, out, |rows, o| {
                for_images(rows, s.oh, |img, r, off| {
                    let input = &x[img * img_len..(img + 1) * img_len];
                    let o = &mut o[off * row_len..(off + r.len()) * row_len];
                    conv::qconv(s, input, l.zp_in, w, bias32(l), &l.requant, o, r);
                });
            });
        }
        (QOp::Mean { input, output }, Geom::GlobalAvgPool(pg)) => {
            let (hw, c) = (pg.hw, pg.c);
            let p = pool::MeanParams::new(*input, *output, hw, q.rounding);
            for b in 0..pg.images {
                let src = &x[b * hw * c..(b + 1) * hw * c];
                pool::qmean(hw, c, src, &mut out[b * c..(b + 1) * c], &p);
            }
        }
        (_, g) => return Err(mismatch(node, g)),
    }
    Ok(())
}

fn run_step16(
    node: &QNode,
    step: &Step,
    arena: &mut [i16],
    pool: Option<&rayon::ThreadPool>,
    threads: usize,
) -> Result<(), Error> {
    let Io { out, x, second: res, .. } = split_io(arena, &step.output, &step.scratch, &step.inputs);
    let g = geom(step)?;
    match (&node.op, g) {
        (
            QOp::Layer(l),
            Geom::Conv(ConvGeom::Gemm { m, .. }) | Geom::Dense(crate::op::dense::DenseGeom { rows: m }),
        ) => {
            let m = *m;
            let QWeights::Gemm16(b) = &l.weights else { return Err(mismatch(node, g)) };
            let (k, nn) = (b.k(), b.n());
            for_rows(pool, threads, 1, m, nn, gemm_row_align(m, threads, QGEMM_ROW_ALIGN), out, |rows, o| {
                let add = match (&l.add, res) {
                    (Some(p), Some(r)) => {
                        Some(q16::QAdd16 { residual: &r[rows.start * nn..rows.end * nn], ld: nn, params: p })
                    }
                    _ => None,
                };
                q16::qgemm16(
                    rows.len(),
                    &x[rows.start * k..rows.end * k],
                    k,
                    b,
                    o,
                    nn,
                    bias64(l),
                    &l.requant,
                    add,
                );
            });
        }
        (QOp::Layer(l), Geom::Conv(ConvGeom::Depthwise(s, images))) => {
            let QWeights::Depthwise16(w) = &l.weights else { return Err(mismatch(node, g)) };
            let row_len = s.ow * s.c;
            let img_len = s.h * s.w * s.c;
            for_rows(pool, threads, 2, images * s.oh, row_len, 1, out, |rows, o| {
                for_images(rows, s.oh, |img, r, off| {
                    let input = &x[img * img_len..(img + 1) * img_len];
                    let o = &mut o[off * row_len..(off + r.len()) * row_len];
                    q16::qdwconv16(s, input, w, bias64(l), &l.requant, o, r);
                });
            });
        }
        (QOp::Layer(l), Geom::Conv(ConvGeom::Direct(s, images))) => {
            let QWeights::Conv16(w) = &l.weights else { return Err(mismatch(node, g)) };
            let row_len = s.ow * s.cout;
            let img_len = s.h * s.w * s.cin;
            for_rows(pool, threads, 2, images * s.oh, row_len, 1, out, |rows, o| {
                for_images(rows, s.oh, |img, r, off| {
                    let input = &x[img * img_len..(img + 1) * img_len];
                    let o = &mut o[off * row_len..(off + r.len()) * row_len];
                    q16::qconv16(s, input, w, bias64(l), &l.requant, o, r);
                });
            });
        }
        (QOp::Mean { input, output }, Geom::GlobalAvgPool(pg)) => {
            let (hw, c) = (pg.hw, pg.c);
            let p = q16::Mean16Params::new(*input, *output, hw);
            for b in 0..pg.images {
                let src = &x[b * hw * c..(b + 1) * hw * c];
                q16::qmean16(hw, c, src, &mut out[b * c..(b + 1) * c], &p);
            }
        }
        (_, g) => return Err(mismatch(node, g)),
    }
    Ok(())
}
