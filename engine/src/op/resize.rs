//! Bilinear resize of images (PyTorch `align_corners=False`, no antialiasing).

use super::{Io, OpDef, PlanCx, Planned, RunCx, StateAccess, Storage, Window};
use crate::error::Error;
use crate::graph::ValueId;
use crate::shape::{Layout, Shape};
use stairnet_ops::f32::resize;

/// Target size of a bilinear resize.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ResizeTo {
    /// Round height and width up to multiples of 2 (identity when already even).
    EvenCeil,
    /// The spatial size of another value.
    Like(ValueId),
}

/// Resizes `[n, h, w, c]` to the size its [`ResizeTo`] names.
#[derive(Clone, Copy, Debug)]
pub struct Resize(pub ResizeTo);

/// Geometry: the input and output maps.
#[derive(Clone, Copy, Debug)]
pub struct ResizeGeom {
    /// Input.
    pub from: Shape,
    /// Output.
    pub to: Shape,
}

impl OpDef for Resize {
    type Geom = ResizeGeom;

    fn kind(&self) -> &'static str {
        "resize"
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<ResizeGeom>, Error> {
        let x = cx.input(0)?;
        if x.layout() != Layout::Nhwc {
            return Err(cx.bad_graph(format!("resizes images, gets {x:?}")));
        }
        let (h, w) = match self.0 {
            ResizeTo::EvenCeil => (x.h().div_ceil(2) * 2, x.w().div_ceil(2) * 2),
            ResizeTo::Like(v) => {
                let l = cx.value(v)?;
                (l.h(), l.w())
            }
        };
        let to = Shape::nhwc(x.n(), h, w, x.c());
        Ok(Planned::plain(to, ResizeGeom { from: x, to }))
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
        match &mut self.0 {
            ResizeTo::Like(v) => vec![v],
            ResizeTo::EvenCeil => Vec::new(),
        }
    }

    fn window(&self) -> Option<Window> {
        None
    }

    fn run(&self, g: &ResizeGeom, io: Io<'_>, _cx: &RunCx<'_>) -> Result<(), Error> {
        let (x, o) = (g.from, g.to);
        resize::resize_bilinear(x.n(), x.h(), x.w(), x.c(), io.x, o.h(), o.w(), io.out);
        Ok(())
    }
}
