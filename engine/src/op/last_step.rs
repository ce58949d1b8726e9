//! The last step of each sequence: `[n, t, c]` to `[n, c]` (a sequence-to-one head).

use super::{Io, OpDef, PlanCx, Planned, RunCx};
use crate::error::Error;
use crate::shape::{Layout, Shape};

/// Keeps step `t - 1` of every sequence.
#[derive(Clone, Copy, Debug, Default)]
pub struct LastStep;

impl OpDef for LastStep {
    /// The input sequence.
    type Geom = Shape;

    fn kind(&self) -> &'static str {
        "last_step"
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<Shape>, Error> {
        let x = cx.input(0)?;
        if x.layout() != Layout::Ntc {
            return Err(cx.bad_graph(format!("takes the last step of a sequence, gets {x:?}")));
        }
        Ok(Planned::plain(Shape::nc(x.n(), x.c()), x))
    }

    trivial_parts!();

    fn run(&self, x: &Shape, io: Io<'_>, _cx: &RunCx<'_>) -> Result<(), Error> {
        let (t, c) = (x.t(), x.c());
        for b in 0..x.n() {
            let src = (b * t + t - 1) * c;
            io.out[b * c..(b + 1) * c].copy_from_slice(&io.x[src..src + c]);
        }
        Ok(())
    }
}
