//! Global average pooling: images `[n, h, w, c]` to vectors `[n, c]`.

use super::{Io, OpDef, PlanCx, Planned, RunCx};
use crate::error::Error;
use crate::shape::{Layout, Shape};
use stairnet_ops::f32::pool;

/// Mean over the pixels of each image.
#[derive(Clone, Copy, Debug, Default)]
pub struct GlobalAvgPool;

/// Geometry: `images` images of `hw` pixels of `c` channels.
#[derive(Clone, Copy, Debug)]
pub struct PoolGeom {
    /// Images.
    pub images: usize,
    /// Pixels per image.
    pub hw: usize,
    /// Channels.
    pub c: usize,
}

impl OpDef for GlobalAvgPool {
    type Geom = PoolGeom;

    fn kind(&self) -> &'static str {
        "global_avg_pool"
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<PoolGeom>, Error> {
        let x = cx.input(0)?;
        if x.layout() != Layout::Nhwc {
            return Err(cx.bad_graph(format!("pools images, gets {x:?}")));
        }
        let geom = PoolGeom { images: x.n(), hw: x.h() * x.w(), c: x.c() };
        Ok(Planned::plain(Shape::nc(x.n(), x.c()), geom))
    }

    trivial_parts!();

    fn run(&self, g: &PoolGeom, io: Io<'_>, cx: &RunCx<'_>) -> Result<(), Error> {
        let PoolGeom { images, hw, c } = *g;
        for b in 0..images {
            pool::global_avg_pool(
                cx.isa,
                hw,
                c,
                &io.x[b * hw * c..(b + 1) * hw * c],
                &mut io.out[b * c..(b + 1) * c],
            );
        }
        Ok(())
    }
}
