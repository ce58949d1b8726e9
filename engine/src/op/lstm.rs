//! An LSTM layer over sequences `[n, t, I]` to every step's hidden state `[n, t, H]`.
//! Its state (h and c after the last step, `[n, 2H]`) lives in a state slot when the graph
//! gives it one (streaming: each run continues from the last), else starts from zero.

use super::{Io, OpDef, PlanCx, Planned, RunCx, StateAccess, Storage, Window};
use crate::error::Error;
use crate::shape::{Layout, Shape};
use stairnet_ops::f32::lstm::{self, PackedLstm};

/// One LSTM layer (PyTorch `nn.LSTM` layer `k`, gate order i, f, g, o).
#[derive(Clone, Debug)]
pub struct Lstm {
    /// Packed weights (shared by the clip and streaming graphs).
    pub weights: std::sync::Arc<PackedLstm>,
    /// The state slot holding `[n, 2H]` (h then c) between runs; `None`: zero state each run.
    pub state: Option<usize>,
}

/// Geometry: `n` sequences of `t` steps.
#[derive(Clone, Copy, Debug)]
pub struct LstmGeom {
    /// Sequences.
    pub n: usize,
    /// Steps.
    pub t: usize,
}

impl OpDef for Lstm {
    type Geom = LstmGeom;

    fn kind(&self) -> &'static str {
        "lstm"
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<LstmGeom>, Error> {
        let x = cx.input(0)?;
        let (ii, hh) = (self.weights.input(), self.weights.hidden());
        if x.layout() != Layout::Ntc || x.c() != ii {
            return Err(cx.bad_graph(format!("an LSTM over {ii} features gets {x:?}")));
        }
        if let Some(s) = cx.state {
            if s != Shape::nc(x.n(), 2 * hh) {
                return Err(cx.bad_graph(format!(
                    "LSTM state slot is {s:?}, needs nc[{}, {}]",
                    x.n(),
                    2 * hh
                )));
            }
        }
        let (n, t) = (x.n(), x.t());
        // Gates scratch, then the zero state of a run without a slot.
        let scratch = self.weights.scratch_len(n, t) + if self.state.is_none() { 2 * n * hh } else { 0 };
        Ok(Planned {
            out: Shape::ntc(n, t, hh),
            geom: LstmGeom { n, t },
            macs: (n * t * 4 * hh * (ii + hh)) as u64,
            attn_macs: 0,
            scratch,
        })
    }

    fn storage(&self) -> Storage {
        Storage::Fresh
    }

    fn state(&self) -> Option<StateAccess> {
        self.state.map(|slot| StateAccess { slot, write: true })
    }

    fn params(&self) -> u64 {
        let (ii, hh) = (self.weights.input(), self.weights.hidden());
        // PyTorch counts both bias vectors.
        (4 * hh * (ii + hh) + 8 * hh) as u64
    }

    fn packed_bytes(&self) -> usize {
        self.weights.bytes()
    }

    fn value_refs(&mut self) -> Vec<&mut crate::graph::ValueId> {
        Vec::new()
    }

    fn window(&self) -> Option<Window> {
        None
    }

    fn run(&self, g: &LstmGeom, io: Io<'_>, _cx: &RunCx<'_>) -> Result<(), Error> {
        let Io { out, scratch, x, state, .. } = io;
        let need = self.weights.scratch_len(g.n, g.t);
        let (sc, rest) = scratch.split_at_mut(need);
        let hc = if self.state.is_some() {
            state
        } else {
            let hc = &mut rest[..2 * g.n * self.weights.hidden()];
            hc.fill(0.0);
            hc
        };
        lstm::lstm(&self.weights, g.n, g.t, x, hc, sc, out);
        Ok(())
    }
}
