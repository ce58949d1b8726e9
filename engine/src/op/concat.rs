//! Channel concatenation of two values whose other axes agree (first input first).

use super::{Io, OpDef, PlanCx, Planned, RunCx};
use crate::error::Error;
use stairnet_ops::f32::patches;

/// `[.., ca]` and `[.., cb]` to `[.., ca + cb]`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Concat;

/// Geometry: `rows` positions, `ca` and `cb` channels.
#[derive(Clone, Copy, Debug)]
pub struct ConcatGeom {
    /// Positions.
    pub rows: usize,
    /// Channels of the first input.
    pub ca: usize,
    /// Channels of the second input.
    pub cb: usize,
}

impl OpDef for Concat {
    type Geom = ConcatGeom;

    fn kind(&self) -> &'static str {
        "concat"
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<ConcatGeom>, Error> {
        let (a, b) = (cx.input(0)?, cx.input(1)?);
        if a.layout() != b.layout() || a.with_c(0) != b.with_c(0) {
            return Err(cx.bad_graph(format!("cannot concatenate {a:?} and {b:?}")));
        }
        let geom = ConcatGeom { rows: a.rows(), ca: a.c(), cb: b.c() };
        Ok(Planned::plain(a.with_c(a.c() + b.c()), geom))
    }

    trivial_parts!();

    fn run(&self, g: &ConcatGeom, io: Io<'_>, _cx: &RunCx<'_>) -> Result<(), Error> {
        let b = io.second.ok_or_else(|| Error::internal("concat without its second input"))?;
        patches::concat_channels(g.rows, io.x, g.ca, b, g.cb, io.out);
        Ok(())
    }
}
