//! Element-wise sum of two values of one shape.

use super::{Io, OpDef, PlanCx, Planned, RunCx};
use crate::error::Error;
use stairnet_ops::f32::eltwise;

/// `a + b`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Add;

impl OpDef for Add {
    /// Elements.
    type Geom = usize;

    fn kind(&self) -> &'static str {
        "add"
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<usize>, Error> {
        let (a, b) = (cx.input(0)?, cx.input(1)?);
        if a != b {
            return Err(cx.bad_graph(format!("cannot add {a:?} and {b:?}")));
        }
        Ok(Planned::plain(a, a.numel()))
    }

    trivial_parts!();

    fn run(&self, n: &usize, io: Io<'_>, _cx: &RunCx<'_>) -> Result<(), Error> {
        let b = io.second.ok_or_else(|| Error::internal("add without its second input"))?;
        eltwise::add(&io.x[..*n], &b[..*n], &mut io.out[..*n]);
        Ok(())
    }
}
