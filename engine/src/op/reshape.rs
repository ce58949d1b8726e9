//! A value seen under another shape: no copy, the output is the input's memory.

use super::{Io, OpDef, PlanCx, Planned, RunCx, StateAccess, Storage, Window};
use crate::error::Error;
use crate::shape::{Layout, Shape};

/// Reinterprets `[n, ...]` as `[n, item...]` in `layout` (same element count and order).
#[derive(Clone, Debug)]
pub struct Reshape {
    /// Layout of the output.
    pub layout: Layout,
    /// Axes after the batch.
    pub item: Vec<usize>,
}

impl OpDef for Reshape {
    type Geom = ();

    fn kind(&self) -> &'static str {
        "reshape"
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<()>, Error> {
        let x = cx.input(0)?;
        let mut dims = vec![x.n()];
        dims.extend_from_slice(&self.item);
        let out = Shape::from_dims(self.layout, &dims)
            .ok_or_else(|| cx.bad_graph(format!("{} axes for a {} value", dims.len(), self.layout.name())))?;
        if out.checked_numel() != Some(x.numel()) {
            return Err(cx.bad_graph(format!("cannot view {x:?} as {out:?}")));
        }
        Ok(Planned::plain(out, ()))
    }

    fn storage(&self) -> Storage {
        Storage::ViewOfInput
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

    fn window(&self) -> Option<Window> {
        None
    }

    fn run(&self, _: &(), _io: Io<'_>, _cx: &RunCx<'_>) -> Result<(), Error> {
        Ok(())
    }
}
