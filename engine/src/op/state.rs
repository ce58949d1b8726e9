//! State slots: values that outlive a run (recurrent state, stream buffers). The session owns
//! their memory, outside the activation arena; [`Session::reset`](crate::Session::reset)
//! zeroes it. A run reads a slot's value from the previous run and writes the next one.

use super::{Io, OpDef, PlanCx, Planned, RunCx, StateAccess, Storage, Window};
use crate::error::Error;
use crate::shape::Shape;

/// Copies slot `slot` into a fresh value (its shape is the slot's).
#[derive(Clone, Copy, Debug)]
pub struct StateRead {
    /// Slot index.
    pub slot: usize,
}

/// Copies its input into slot `slot` for the next run; its output is a view of the input.
#[derive(Clone, Copy, Debug)]
pub struct StateWrite {
    /// Slot index.
    pub slot: usize,
}

fn slot_shape(cx: &PlanCx<'_>) -> Result<Shape, Error> {
    cx.state.ok_or_else(|| Error::internal(format!("{}: state slot shape not resolved", cx.node)))
}

impl OpDef for StateRead {
    /// Elements.
    type Geom = usize;

    fn kind(&self) -> &'static str {
        "state_read"
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<usize>, Error> {
        let s = slot_shape(cx)?;
        Ok(Planned::plain(s, s.numel()))
    }

    fn storage(&self) -> Storage {
        Storage::Fresh
    }

    fn state(&self) -> Option<StateAccess> {
        Some(StateAccess { slot: self.slot, write: false })
    }

    fn params(&self) -> u64 {
        0
    }

    fn packed_bytes(&self) -> usize {
        0
    }

    fn value_refs(&mut self) -> Vec<&mut crate::graph::ValueId> {
        Vec::new()
    }

    fn window(&self) -> Option<Window> {
        None
    }

    fn run(&self, n: &usize, io: Io<'_>, _cx: &RunCx<'_>) -> Result<(), Error> {
        io.out[..*n].copy_from_slice(&io.state[..*n]);
        Ok(())
    }
}

impl OpDef for StateWrite {
    /// Elements.
    type Geom = usize;

    fn kind(&self) -> &'static str {
        "state_write"
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<usize>, Error> {
        let (x, s) = (cx.input(0)?, slot_shape(cx)?);
        if x != s {
            return Err(cx.bad_graph(format!("writes {x:?} into a state slot of {s:?}")));
        }
        Ok(Planned::plain(x, x.numel()))
    }

    fn storage(&self) -> Storage {
        Storage::ViewOfInput
    }

    fn state(&self) -> Option<StateAccess> {
        Some(StateAccess { slot: self.slot, write: true })
    }

    fn params(&self) -> u64 {
        0
    }

    fn packed_bytes(&self) -> usize {
        0
    }

    fn value_refs(&mut self) -> Vec<&mut crate::graph::ValueId> {
        Vec::new()
    }

    fn window(&self) -> Option<Window> {
        None
    }

    fn run(&self, n: &usize, io: Io<'_>, _cx: &RunCx<'_>) -> Result<(), Error> {
        // A view: `out` is the input's memory.
        io.state[..*n].copy_from_slice(&io.out[..*n]);
        Ok(())
    }
}
