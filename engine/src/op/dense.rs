//! Fully connected layer over vectors `[n, k]` (or images of `k` values in all), or over each
//! step of a sequence `[n, t, k]`; and the dynamic-range int8 GEMM that 1x1 convolutions
//! share with it.

use super::conv::HybridWeights;
use super::{Io, OpDef, PlanCx, Planned, RunCx, StateAccess, Storage, Window};
use crate::error::Error;
use crate::session::parallel::{for_rows, gemm_row_align};
use crate::shape::{Layout, Shape};
use stairnet_ops::f32::gemm::{self, PackedB};
use stairnet_ops::Activation;

/// A fully connected layer `[n, k] -> [n, m]`.
#[derive(Clone, Debug)]
pub struct Dense {
    /// Input features.
    pub k: usize,
    /// Output features.
    pub m: usize,
    /// Packed weights.
    pub weights: PackedB,
    /// Bias.
    pub bias: Vec<f32>,
    /// Activation.
    pub act: Activation,
    /// int8 weights for the hybrid kernel (dynamic-range files); used instead of `weights`.
    pub hybrid: Option<Box<HybridWeights>>,
}

/// Geometry: `rows` independent input vectors.
#[derive(Clone, Copy, Debug)]
pub struct DenseGeom {
    /// Rows (batch items, or batch items x time steps).
    pub rows: usize,
}

impl OpDef for Dense {
    type Geom = DenseGeom;

    fn kind(&self) -> &'static str {
        "dense"
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<DenseGeom>, Error> {
        let x = cx.input(0)?;
        let (rows, out) = match x.layout() {
            Layout::Ntc => (x.rows(), Shape::ntc(x.n(), x.t(), self.m)),
            Layout::Nc | Layout::Nhwc | Layout::Nthwc => (x.n(), Shape::nc(x.n(), self.m)),
        };
        let features = x.numel() / rows.max(1);
        if features != self.k {
            return Err(cx.bad_graph(format!("expects {} features, gets {features}", self.k)));
        }
        let scratch = if self.hybrid.is_some() { self.k.div_ceil(4) } else { 0 };
        Ok(Planned {
            out,
            geom: DenseGeom { rows },
            macs: (rows * self.k * self.m) as u64,
            attn_macs: 0,
            scratch,
        })
    }

    fn storage(&self) -> Storage {
        Storage::Fresh
    }

    fn state(&self) -> Option<StateAccess> {
        None
    }

    fn params(&self) -> u64 {
        (self.k * self.m + self.m) as u64
    }

    fn packed_bytes(&self) -> usize {
        4 * self.bias.len() + self.hybrid.as_ref().map_or(self.weights.bytes(), |h| h.bytes())
    }

    fn value_refs(&mut self) -> Vec<&mut crate::graph::ValueId> {
        Vec::new()
    }

    fn window(&self) -> Option<Window> {
        None
    }

    fn run(&self, g: &DenseGeom, io: Io<'_>, cx: &RunCx<'_>) -> Result<(), Error> {
        let Io { out, scratch, x, .. } = io;
        let m = g.rows;
        if let Some(h) = &self.hybrid {
            let hy = HybridCall { h, k: self.k, n: self.m, bias: &self.bias, act: self.act };
            hy.run(m, 1, x, None, scratch, out, cx.pool, cx.threads);
            return Ok(());
        }
        let epi = gemm::Epilogue { bias: Some(&self.bias), residual: None, act: self.act, scale: None };
        gemm::gemm(m, &x[..m * self.k], self.k, &self.weights, &mut out[..m * self.m], self.m, &epi);
        Ok(())
    }
}

/// A dynamic-range 1x1 convolution or linear layer (QUANTIZATION.md §6).
pub(crate) struct HybridCall<'a> {
    pub(crate) h: &'a HybridWeights,
    pub(crate) k: usize,
    pub(crate) n: usize,
    pub(crate) bias: &'a [f32],
    pub(crate) act: Activation,
}

impl HybridCall<'_> {
    /// Over `images` images of `rows` rows of `k` values: each image is quantized
    /// symmetrically on the fly into `scratch`, then multiplied by the int8 weights with the
    /// f32 epilogue.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn run(
        &self,
        images: usize,
        rows: usize,
        x: &[f32],
        res: Option<&[f32]>,
        scratch: &mut [f32],
        out: &mut [f32],
        pool: Option<&rayon::ThreadPool>,
        threads: usize,
    ) {
        use stairnet_ops::quant::{gemm as qgemm, quantize};
        let (k, n) = (self.k, self.n);
        let q: &mut [i8] = &mut bytemuck::cast_slice_mut::<f32, i8>(scratch)[..rows * k];
        for img in 0..images {
            let xi = &x[img * rows * k..(img + 1) * rows * k];
            let a_scale = quantize::symmetric_quantize_with_max(xi, quantize::max_abs(xi), q);
            let qi: &[i8] = q;
            let oi = &mut out[img * rows * n..(img + 1) * rows * n];
            let ri = res.map(|r| &r[img * rows * n..(img + 1) * rows * n]);
            // 48: a multiple of every integer GEMM tile height (VNNI 6, AMX 16).
            for_rows(pool, threads, 1, rows, n, gemm_row_align(rows, threads, 48), oi, |r, o| {
                let ep = qgemm::HybridEpilogue {
                    a_scale,
                    a_zp: 0,
                    w_scale: &self.h.w_scale,
                    bias: self.bias,
                    residual: ri.map(|res| (&res[r.start * n..r.end * n], n)),
                    act: self.act.clamp_stage(),
                };
                qgemm::qgemm_f32(r.len(), &qi[r.start * k..r.end * k], k, &self.h.packed, o, n, &ep);
            });
        }
    }
}
