//! Multi-head self-attention over fused `qkv` sequences `[s, n, 3d]` to `[s, n, d]`.

use super::{Io, OpDef, PlanCx, Planned, RunCx};
use crate::error::Error;
use crate::session::parallel::{for_images, for_rows};
use crate::shape::{Layout, Shape};
use stairnet_ops::f32::attention;

/// Softmax attention with `heads` heads (`d` a multiple of `heads`).
#[derive(Clone, Copy, Debug)]
pub struct Attention {
    /// Heads.
    pub heads: usize,
}

/// Geometry: `seqs` sequences of `n` tokens of width `d`.
#[derive(Clone, Copy, Debug)]
pub struct AttentionGeom {
    /// Sequences.
    pub seqs: usize,
    /// Tokens per sequence.
    pub n: usize,
    /// Model width (`qkv` has `3d` channels).
    pub d: usize,
    /// Heads.
    pub heads: usize,
}

impl OpDef for Attention {
    type Geom = AttentionGeom;

    fn kind(&self) -> &'static str {
        "attention"
    }

    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<AttentionGeom>, Error> {
        let x = cx.input(0)?;
        if x.layout() != Layout::Ntc {
            return Err(cx.bad_graph(format!("attends over sequences, gets {x:?}")));
        }
        let heads = self.heads;
        let d = x.c() / 3;
        let hd = d.checked_div(heads).unwrap_or(0);
        if !x.c().is_multiple_of(3) || hd == 0 || !d.is_multiple_of(heads) || hd > attention::MAX_HEAD_DIM {
            return Err(cx.bad_graph(format!("{} qkv channels do not split into {heads} heads", x.c())));
        }
        let n = x.t();
        Ok(Planned {
            out: Shape::ntc(x.n(), n, d),
            geom: AttentionGeom { seqs: x.n(), n, d, heads },
            macs: 0,
            attn_macs: 2 * (x.n() * n * n * d) as u64,
            scratch: attention::scratch_len(n, d, heads) * x.n(),
        })
    }

    trivial_parts!();

    fn run(&self, g: &AttentionGeom, io: Io<'_>, cx: &RunCx<'_>) -> Result<(), Error> {
        let AttentionGeom { seqs, n, d, heads } = *g;
        let Io { out, scratch, x, .. } = io;
        let (pool, threads) = (cx.pool, cx.threads);
        // k (transposed) and v copied once per sequence, then query rows in parallel.
        let per_seq = attention::scratch_len(n, d, heads);
        for_rows(pool, threads, 2, seqs, per_seq, 1, scratch, |r, sc| {
            for (i, seq) in r.enumerate() {
                let qkv = &x[seq * n * 3 * d..(seq + 1) * n * 3 * d];
                attention::prepare(n, d, heads, qkv, &mut sc[i * per_seq..(i + 1) * per_seq]);
            }
        });
        let sc: &[f32] = scratch;
        for_rows(pool, threads, 2, seqs * n, d, 1, out, |rows, o| {
            for_images(rows, n, |seq, r, off| {
                let o = &mut o[off * d..(off + r.len()) * d];
                let qkv = &x[seq * n * 3 * d..(seq + 1) * n * 3 * d];
                let sc = &sc[seq * per_seq..(seq + 1) * per_seq];
                attention::attend_isa(cx.isa, n, d, heads, qkv, sc, o, r);
            });
        });
        Ok(())
    }
}
