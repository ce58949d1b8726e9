//! Inverse of [`Unfold2x2`](super::unfold::Unfold2x2): sequences back to the map of `like`.

use super::{Io, OpDef, PlanCx, Planned, RunCx, StateAccess, Storage, Window};
use crate::error::Error;
use crate::graph::ValueId;
use crate::shape::{Layout, Shape};
use stairnet_ops::f32::patches;

/// Folds `[4b, hw/4, c]` into `[b, h, w, c]`, the map size being that of value `like`.
#[derive(Clone, Copy, Debug)]
pub struct Fold2x2 {
    /// A value with the target `[b, h, w, _]`.
    pub like: ValueId,
}

impl OpDef for Fold2x2 {
    /// The output map.
    type Geom = Shape;

    fn kind(&self) -> &'static str {
        "fold"
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<Shape>, Error> {
        let x = cx.input(0)?;
        let l = cx.value(self.like)?;
        let ok = x.layout() == Layout::Ntc && l.layout() == Layout::Nhwc;
        if !ok || x.n() != 4 * l.n() || x.t() * 4 != l.h() * l.w() || l.h() % 2 != 0 || l.w() % 2 != 0 {
            return Err(cx.bad_graph(format!("tokens {x:?} do not fold into {l:?}")));
        }
        let out = Shape::nhwc(l.n(), l.h(), l.w(), x.c());
        Ok(Planned::plain(out, out))
    }

    fn storage(&self) -> Storage {
        Storage::Fresh
    }

    fn state(&self) -> Option<StateAccess> {
        None
    }

    fn params(&self) -> u64 {
        0
    }

    fn packed_bytes(&self) -> usize {
        0
    }

    fn value_refs(&mut self) -> Vec<&mut ValueId> {
        vec![&mut self.like]
    }

    fn window(&self) -> Option<Window> {
        None
    }

    fn run(&self, o: &Shape, io: Io<'_>, _cx: &RunCx<'_>) -> Result<(), Error> {
        patches::fold_2x2(o.n(), o.h(), o.w(), o.c(), io.x, io.out);
        Ok(())
    }
}
