//! A value seen under another shape: no copy, the output is the input's memory.

use super::{Io, OpDef, PlanCx, Planned, RunCx, StateAccess, Storage, Window};
use crate::error::Error;
use crate::shape::{Layout, Shape};

/// One axis of a reshape's output.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dim {
    /// A fixed length.
    Fixed(usize),
    /// The length of axis `k` of the input.
    Input(usize),
    /// The batch of the first graph input (frames of a clip folded back into sequences).
    GraphBatch,
    /// The time axis of the first graph input.
    GraphTime,
    /// Whatever makes the element count agree (at most one per reshape).
    Rest,
}

/// Reinterprets a value as `dims` in `layout` (same element count and order).
#[derive(Clone, Debug)]
pub struct Reshape {
    /// Layout of the output.
    pub layout: Layout,
    /// Its axes.
    pub dims: Vec<Dim>,
}

impl Reshape {
    /// `[n, item...]`: the batch kept, the other axes fixed.
    pub fn keep_batch(layout: Layout, item: &[usize]) -> Reshape {
        let mut dims = vec![Dim::Input(0)];
        dims.extend(item.iter().map(|&d| Dim::Fixed(d)));
        Reshape { layout, dims }
    }
}

impl OpDef for Reshape {
    type Geom = ();

    fn kind(&self) -> &'static str {
        "reshape"
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<()>, Error> {
        let x = cx.input(0)?;
        let g = cx.graph_input;
        let mut dims = Vec::with_capacity(self.dims.len());
        let mut rest = None;
        for (i, d) in self.dims.iter().enumerate() {
            dims.push(match *d {
                Dim::Fixed(k) => k,
                Dim::Input(a) => {
                    *x.dims().get(a).ok_or_else(|| cx.bad_graph(format!("{x:?} has no axis {a}")))?
                }
                Dim::GraphBatch => g.n(),
                Dim::GraphTime => g.t(),
                Dim::Rest if rest.is_none() => {
                    rest = Some(i);
                    1
                }
                Dim::Rest => return Err(cx.bad_graph("two inferred axes")),
            });
        }
        if let Some(i) = rest {
            let known: usize = dims.iter().product();
            if known == 0 || x.numel() % known != 0 {
                return Err(cx.bad_graph(format!("cannot view {x:?} with axes {dims:?}")));
            }
            dims[i] = x.numel() / known;
        }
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

    fn value_refs(&mut self) -> Vec<&mut crate::graph::ValueId> {
        Vec::new()
    }

    fn window(&self) -> Option<Window> {
        None
    }

    fn run(&self, _: &(), _io: Io<'_>, _cx: &RunCx<'_>) -> Result<(), Error> {
        Ok(())
    }
}
