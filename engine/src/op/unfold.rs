//! MobileViT 2x2 unfold: images `[b, h, w, c]` (even `h`, `w`) to sequences `[4b, hw/4, c]`.

use super::{Io, OpDef, PlanCx, Planned, RunCx};
use crate::error::Error;
use crate::shape::{Layout, Shape};
use stairnet_ops::f32::patches;

/// Each of the four positions of a 2x2 patch becomes a sequence of the map's patches.
#[derive(Clone, Copy, Debug, Default)]
pub struct Unfold2x2;

impl OpDef for Unfold2x2 {
    /// The input map.
    type Geom = Shape;

    fn kind(&self) -> &'static str {
        "unfold"
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<Shape>, Error> {
        let x = cx.input(0)?;
        if x.layout() != Layout::Nhwc {
            return Err(cx.bad_graph(format!("unfolds images, gets {x:?}")));
        }
        if x.h() % 2 != 0 || x.w() % 2 != 0 {
            return Err(cx.bad_input(format!(
                "layer {} needs an even map, gets {}x{}",
                cx.node,
                x.h(),
                x.w()
            )));
        }
        Ok(Planned::plain(Shape::ntc(x.n() * 4, x.h() * x.w() / 4, x.c()), x))
    }

    trivial_parts!();

    fn run(&self, x: &Shape, io: Io<'_>, _cx: &RunCx<'_>) -> Result<(), Error> {
        patches::unfold_2x2(x.n(), x.h(), x.w(), x.c(), io.x, io.out);
        Ok(())
    }
}
