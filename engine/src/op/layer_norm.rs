//! Layer normalisation over the channel axis of any value (tokens, pixels, time steps).

use super::{Io, OpDef, PlanCx, Planned, RunCx, StateAccess, Storage, Window};
use crate::error::Error;
use crate::session::parallel::for_rows;
use stairnet_ops::f32::layernorm;

/// Layer normalisation of each row of `c` values.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    /// Scale, one per channel.
    pub gamma: Vec<f32>,
    /// Shift, one per channel.
    pub beta: Vec<f32>,
    /// Epsilon added to the variance.
    pub eps: f32,
}

/// Geometry: `rows` rows of `c` values.
#[derive(Clone, Copy, Debug)]
pub struct RowsGeom {
    /// Rows.
    pub rows: usize,
    /// Values per row.
    pub c: usize,
}

impl OpDef for LayerNorm {
    type Geom = RowsGeom;

    fn kind(&self) -> &'static str {
        "layer_norm"
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<RowsGeom>, Error> {
        let x = cx.input(0)?;
        if self.gamma.len() != x.c() || self.beta.len() != x.c() {
            return Err(cx.bad_graph(format!("normalises {} channels, gets {}", self.gamma.len(), x.c())));
        }
        Ok(Planned::plain(x, RowsGeom { rows: x.rows(), c: x.c() }))
    }

    fn storage(&self) -> Storage {
        Storage::Fresh
    }

    fn state(&self) -> Option<StateAccess> {
        None
    }

    fn params(&self) -> u64 {
        (self.gamma.len() + self.beta.len()) as u64
    }

    fn packed_bytes(&self) -> usize {
        4 * (self.gamma.len() + self.beta.len())
    }

    fn value_refs(&mut self) -> Vec<&mut crate::graph::ValueId> {
        Vec::new()
    }

    fn window(&self) -> Option<Window> {
        None
    }

    fn run(&self, g: &RowsGeom, io: Io<'_>, cx: &RunCx<'_>) -> Result<(), Error> {
        let (c, x) = (g.c, io.x);
        for_rows(cx.pool, cx.threads, 2, g.rows, c, 1, io.out, |r, o| {
            let xr = &x[r.start * c..r.end * c];
            layernorm::layer_norm_isa(cx.isa, r.len(), c, xr, &self.gamma, &self.beta, self.eps, o);
        });
        Ok(())
    }
}
