//! The f32 executor: one prepared step at a time over the arena and the state buffer.

use super::buffers::{split_io, Io as Parts};
use crate::error::Error;
use crate::graph::Graph;
use crate::op::{fused_ir, Io, RunCx};
use crate::plan::{Step, StepKind};

/// Runs `step` of a plan of `graph`.
pub(crate) fn run_step(
    graph: &Graph,
    step: &Step,
    arena: &mut [f32],
    state: &mut [f32],
    cx: &RunCx<'_>,
) -> Result<(), Error> {
    let Parts { out, scratch, x, second } = split_io(arena, &step.output, &step.scratch, &step.inputs);
    match &step.kind {
        StepKind::Op(g) => {
            let node = graph
                .nodes
                .get(step.node)
                .ok_or_else(|| Error::internal(format!("plan step for missing node {}", step.node)))?;
            let state = state
                .get_mut(step.state.clone())
                .ok_or_else(|| Error::internal(format!("{}: state range outside the buffer", node.name)))?;
            node.op.run(g, Io { out, scratch, x, second, state }, cx)
        }
        StepKind::Fused(f) => fused_ir::run(graph, f, x, second, out, scratch, cx),
    }
}
