//! 2-D convolution with folded batch norm, fused activation and optional residual: a GEMM
//! over pixels (1x1), a depthwise kernel, a direct convolution (the stem, grouped), or the
//! dynamic-range int8 GEMM. The kernel family is fixed when the weights are packed.

use super::{Io, OpDef, PlanCx, Planned, RunCx, StateAccess, Storage, Window};
use crate::error::Error;
use crate::session::parallel::{for_images, for_rows, gemm_row_align, split_columns, GEMM_ROW_ALIGN};
use crate::shape::{Layout, Shape};
use rayon::prelude::*;
use stairnet_ops::f32::conv::{ConvShape, PackedConv};
use stairnet_ops::f32::dwconv::{DwShape, PackedDw};
use stairnet_ops::f32::gemm::PackedB;
use stairnet_ops::f32::{act, conv, dwconv, gemm};
use stairnet_ops::pad::conv_out_len;
use stairnet_ops::{Activation, Isa, Pad4};
use std::sync::Arc;

/// How a convolution pads its input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PadSpec {
    /// Fixed amounts per side (PyTorch models: `k / 2` on every side).
    Explicit(Pad4),
    /// TF "SAME": resolved per input size when the plan is built (Keras models).
    TfSame,
}

impl PadSpec {
    /// The four amounts for an input of `h x w`.
    pub fn resolve(self, h: usize, w: usize, kh: usize, kw: usize, sh: usize, sw: usize) -> Pad4 {
        match self {
            PadSpec::Explicit(p) => p,
            PadSpec::TfSame => Pad4::tf_same(h, w, kh, kw, sh, sw),
        }
    }
}

/// The packed weights of a convolution, in the layout of the kernel family that runs it.
/// Shared (`Arc`) so graphs made from one set of weights (a clip graph and its per-frame
/// graph) hold them once.
#[derive(Clone, Debug)]
pub enum ConvWeights {
    /// 1x1, stride 1, no padding, one group: a GEMM over pixels.
    Pointwise(Arc<PackedB>),
    /// One filter per channel.
    Depthwise(Arc<PackedDw>),
    /// Anything else (the stem, grouped convs).
    General(Arc<PackedConv>),
    /// A 1x1 convolution with int8 weights run by the hybrid (dynamic-range) kernel.
    Hybrid(Box<HybridWeights>),
}

/// int8 weights of a dynamic-range layer (QUANTIZATION.md §6): the input is quantized on
/// the fly per image, the product accumulates in int32 and is rescaled in f32.
#[derive(Clone, Debug)]
pub struct HybridWeights {
    /// Packed `[n, k]` int8 weights (shared by clones of the graph).
    pub packed: std::sync::Arc<stairnet_ops::quant::gemm::PackedQB>,
    /// Weight scale per output channel.
    pub w_scale: Vec<f32>,
}

impl HybridWeights {
    /// Bytes in memory: int8 weights and f32 scales.
    pub fn bytes(&self) -> usize {
        self.packed.k() * self.packed.n() + 4 * self.w_scale.len()
    }
}

impl ConvWeights {
    /// Short name of the kernel family.
    pub fn family(&self) -> &'static str {
        match self {
            ConvWeights::Pointwise(_) => "pointwise",
            ConvWeights::Depthwise(_) => "depthwise",
            ConvWeights::General(_) => "conv",
            ConvWeights::Hybrid(_) => "pointwise_hybrid",
        }
    }

    /// Bytes the packed weights hold in memory (alignment padding not counted, so the figure
    /// is the same on every run).
    pub fn bytes(&self) -> usize {
        match self {
            ConvWeights::Pointwise(p) => p.bytes(),
            ConvWeights::Depthwise(p) => p.bytes(),
            ConvWeights::General(p) => p.bytes(),
            ConvWeights::Hybrid(h) => h.bytes(),
        }
    }
}

/// A 2-D convolution with folded batch norm, fused activation and optional residual input.
#[derive(Clone, Debug)]
pub struct Conv {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Kernel size `(kh, kw)`.
    pub kernel: (usize, usize),
    /// Stride `(sh, sw)`.
    pub stride: (usize, usize),
    /// Padding rule.
    pub pad: PadSpec,
    /// Groups.
    pub groups: usize,
    /// Packed weights.
    pub weights: ConvWeights,
    /// Bias per output channel (batch norm folded in).
    pub bias: Vec<f32>,
    /// Activation after bias and residual.
    pub act: Activation,
}

impl Conv {
    /// A convolution from PyTorch-layout weights `[cout, cin / groups, kh, kw]` (row-major in
    /// `w`), packed for the kernel family its geometry selects: pointwise (1x1, stride 1, no
    /// padding, one group) runs as a GEMM, depthwise (`groups == cin == cout`) as a
    /// depthwise kernel, anything else as a direct convolution.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        isa: Isa,
        w: &[f32],
        cout: usize,
        cin: usize,
        kernel: (usize, usize),
        stride: (usize, usize),
        pad: PadSpec,
        groups: usize,
        bias: Vec<f32>,
        act: Activation,
    ) -> Conv {
        let (kh, kw) = kernel;
        let no_pad = matches!(pad, PadSpec::Explicit(p) if p == Pad4::default());
        let weights = if kernel == (1, 1) && stride == (1, 1) && no_pad && groups == 1 {
            ConvWeights::Pointwise(Arc::new(PackedB::pack_nk(isa, cout, cin, w)))
        } else if groups == cin && groups == cout {
            ConvWeights::Depthwise(Arc::new(PackedDw::pack(isa, cout, kh, kw, w)))
        } else {
            ConvWeights::General(Arc::new(PackedConv::pack(isa, cout, cin / groups, kh, kw, w)))
        };
        Conv { cin, cout, kernel, stride, pad, groups, weights, bias, act }
    }

    /// The same convolution with SiLU as its activation (in place of `act`, which the models
    /// that call this leave at [`Activation::None`]).
    pub fn with_silu(mut self) -> Conv {
        self.act = Activation::Silu;
        self
    }

    /// A non-clamp activation over a finished output block (the hybrid GEMM applies clamps
    /// only; the f32 kernels apply every activation themselves).
    pub(crate) fn post(&self, isa: Isa, o: &mut [f32]) {
        if !self.act.is_clamp() {
            act::apply_inplace_isa(isa, self.act, o);
        }
    }
}

/// Geometry of a convolution at one input size.
#[derive(Clone, Copy, Debug)]
pub enum ConvGeom {
    /// A GEMM of `m` rows (all pixels of all images) for pointwise and hybrid weights.
    Gemm {
        /// Rows.
        m: usize,
        /// Images (the hybrid kernel quantizes each on its own).
        images: usize,
    },
    /// Depthwise geometry per image, and the image count.
    Depthwise(DwShape, usize),
    /// Direct convolution geometry per image, and the image count.
    Direct(ConvShape, usize),
}

impl OpDef for Conv {
    type Geom = ConvGeom;

    fn kind(&self) -> &'static str {
        self.weights.family()
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<ConvGeom>, Error> {
        let x = cx.input(0)?;
        if x.c() != self.cin {
            return Err(cx.bad_graph(format!("expects {} input channels, gets {}", self.cin, x.c())));
        }
        let pointwise = matches!(self.weights, ConvWeights::Pointwise(_) | ConvWeights::Hybrid(_));
        let (out, geom, scratch) = if pointwise {
            // Any layout: a GEMM over positions (pixels, frames x pixels, tokens).
            let out = x.with_c(self.cout);
            let scratch = match self.weights {
                // The input quantized to int8, four values per arena float.
                ConvWeights::Hybrid(_) => x.image_len().div_ceil(4),
                _ => 0,
            };
            (out, ConvGeom::Gemm { m: x.rows(), images: x.n() }, scratch)
        } else {
            if x.layout() != Layout::Nhwc {
                return Err(cx.bad_graph(format!(
                    "a {}x{} convolution needs an image, gets {x:?}",
                    self.kernel.0, self.kernel.1
                )));
            }
            let (kh, kw) = self.kernel;
            let (sh, sw) = self.stride;
            let pad = self.pad.resolve(x.h(), x.w(), kh, kw, sh, sw);
            let (Some(oh), Some(ow)) = (
                conv_out_len(x.h(), kh, sh, pad.top, pad.bottom),
                conv_out_len(x.w(), kw, sw, pad.left, pad.right),
            ) else {
                return Err(cx.bad_input(format!(
                    "layer {} gets a {}x{} map, smaller than its kernel",
                    cx.node,
                    x.h(),
                    x.w()
                )));
            };
            let out = Shape::nhwc(x.n(), oh, ow, self.cout);
            let (h, w, c) = (x.h(), x.w(), x.c());
            let geom = match self.weights {
                ConvWeights::Depthwise(_) => {
                    ConvGeom::Depthwise(DwShape { h, w, c, kh, kw, sh, sw, pad, oh, ow }, x.n())
                }
                _ => ConvGeom::Direct(
                    ConvShape {
                        h,
                        w,
                        cin: self.cin,
                        cout: self.cout,
                        groups: self.groups,
                        kh,
                        kw,
                        sh,
                        sw,
                        pad,
                        oh,
                        ow,
                    },
                    x.n(),
                ),
            };
            (out, geom, 0)
        };
        if let Some(r) = cx.inputs.get(1) {
            if *r != out {
                return Err(cx.bad_graph(format!("residual shape {r:?} differs from output {out:?}")));
            }
        }
        let macs = (out.numel() as u64) * (self.kernel.0 * self.kernel.1 * (self.cin / self.groups)) as u64;
        Ok(Planned { out, geom, macs, attn_macs: 0, scratch })
    }

    fn storage(&self) -> Storage {
        Storage::Fresh
    }

    fn state(&self) -> Option<StateAccess> {
        None
    }

    fn params(&self) -> u64 {
        (self.cout * (self.cin / self.groups) * self.kernel.0 * self.kernel.1 + self.cout) as u64
    }

    fn packed_bytes(&self) -> usize {
        self.weights.bytes() + 4 * self.bias.len()
    }

    fn value_refs(&mut self) -> Vec<&mut crate::graph::ValueId> {
        Vec::new()
    }

    fn window(&self) -> Option<Window> {
        Some(Window { kernel: self.kernel, stride: self.stride })
    }

    fn run(&self, geom: &ConvGeom, io: Io<'_>, cx: &RunCx<'_>) -> Result<(), Error> {
        let Io { out, scratch, x, second: res, .. } = io;
        let (pool, threads) = (cx.pool, cx.threads);
        match (&self.weights, *geom) {
            (ConvWeights::Hybrid(h), ConvGeom::Gemm { m, images }) => {
                let per_image = m / images.max(1);
                let hy = super::dense::HybridCall {
                    h,
                    k: self.cin,
                    n: self.cout,
                    bias: &self.bias,
                    act: self.act,
                };
                hy.run(images, per_image, x, res, scratch, out, pool, threads);
                self.post(cx.isa, out);
            }
            (ConvWeights::Pointwise(b), ConvGeom::Gemm { m, .. }) => {
                let (k, nn) = (self.cin, self.cout);
                if let Some(p) = pool.filter(|_| split_columns(m, k, nn, threads)) {
                    let epi = gemm::Epilogue {
                        bias: Some(&self.bias),
                        residual: res.map(|r| (r, nn)),
                        act: self.act,
                        scale: None,
                    };
                    let job =
                        gemm::GemmSplit::new(threads, m, &x[..m * k], k, b, &mut out[..m * nn], nn, &epi);
                    p.install(|| (0..job.parts()).into_par_iter().for_each(|i| job.run(i)));
                    return Ok(());
                }
                let align = gemm_row_align(m, threads, GEMM_ROW_ALIGN);
                for_rows(pool, threads, 1, m, nn, align, out, |rows, o| {
                    let epi = gemm::Epilogue {
                        bias: Some(&self.bias),
                        residual: res.map(|r| (&r[rows.start * nn..rows.end * nn], nn)),
                        act: self.act,
                        scale: None,
                    };
                    gemm::gemm(rows.len(), &x[rows.start * k..rows.end * k], k, b, o, nn, &epi);
                });
            }
            (ConvWeights::Depthwise(wt), ConvGeom::Depthwise(s, images)) => {
                let row_len = s.ow * s.c;
                let img_len = s.h * s.w * s.c;
                for_rows(pool, threads, 2, images * s.oh, row_len, 1, out, |rows, o| {
                    for_images(rows, s.oh, |img, r, off| {
                        let input = &x[img * img_len..(img + 1) * img_len];
                        let o = &mut o[off * row_len..(off + r.len()) * row_len];
                        dwconv::dwconv(&s, input, wt, &self.bias, self.act, None, o, r);
                    });
                });
            }
            (ConvWeights::General(wt), ConvGeom::Direct(s, images)) => {
                let row_len = s.ow * s.cout;
                let img_len = s.h * s.w * s.cin;
                for_rows(pool, threads, 2, images * s.oh, row_len, 1, out, |rows, o| {
                    for_images(rows, s.oh, |img, r, off| {
                        let input = &x[img * img_len..(img + 1) * img_len];
                        let o = &mut o[off * row_len..(off + r.len()) * row_len];
                        conv::conv2d(&s, input, wt, &self.bias, self.act, o, r);
                    });
                });
            }
            (w, g) => return Err(Error::internal(format!("{} weights planned as {g:?}", w.family()))),
        }
        Ok(())
    }
}
