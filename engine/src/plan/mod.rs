//! Execution plans: shapes, kernel geometry and arena offsets for one set of input shapes.
//!
//! A plan is built once per input shape. Every activation gets a fixed range of one arena,
//! assigned by liveness (a value's range is reused once its last reader ran; a view shares
//! its input's range), so a steady-state run allocates nothing. State slots get ranges of a
//! separate buffer that the session keeps between runs.

mod arena;
mod fuse;

pub(crate) use arena::ALIGN;
pub use fuse::fusion_candidates;

use crate::error::Error;
use crate::graph::{Graph, SlotShape};
use crate::op::fused_ir::FusedIr;
use crate::op::{Geom, PlanCx, Storage};
use crate::shape::Shape;
use arena::Arena;
use std::ops::Range;

/// What one step runs.
#[derive(Clone, Copy, Debug)]
pub enum StepKind {
    /// A node's op with its geometry.
    Op(Geom),
    /// Three nodes fused band by band.
    Fused(FusedIr),
}

/// One step of a plan.
#[derive(Clone, Debug)]
pub struct Step {
    /// Index of the node in the graph (the last node, for a fused step).
    pub(crate) node: usize,
    pub(crate) kind: StepKind,
    /// Arena ranges of the inputs, in the node's input order.
    pub(crate) inputs: Vec<Range<usize>>,
    pub(crate) output: Range<usize>,
    pub(crate) in_shape: Shape,
    pub(crate) out_shape: Shape,
    pub(crate) macs: u64,
    pub(crate) attn_macs: u64,
    /// Arena range of scratch space used only during this step.
    pub(crate) scratch: Range<usize>,
    /// Range of the state buffer this step reads or writes.
    pub(crate) state: Range<usize>,
}

impl Step {
    /// Index of the graph node (the projection, for a fused block).
    pub fn node(&self) -> usize {
        self.node
    }

    /// Whether this step is a fused block.
    pub fn is_fused(&self) -> bool {
        matches!(self.kind, StepKind::Fused(_))
    }

    /// Shape of the first input.
    pub fn in_shape(&self) -> Shape {
        self.in_shape
    }

    /// Shape of the output.
    pub fn out_shape(&self) -> Shape {
        self.out_shape
    }

    /// Multiply-accumulates of convolutions and linear layers.
    pub fn macs(&self) -> u64 {
        self.macs
    }

    /// Multiply-accumulates of attention matrix products.
    pub fn attn_macs(&self) -> u64 {
        self.attn_macs
    }
}

/// A graph input or output in the arena.
#[derive(Clone, Debug)]
pub(crate) struct Port {
    pub(crate) range: Range<usize>,
    pub(crate) shape: Shape,
}

/// A plan for one set of input shapes.
#[derive(Clone, Debug)]
pub struct Plan {
    pub(crate) inputs: Vec<Port>,
    pub(crate) outputs: Vec<Port>,
    pub(crate) steps: Vec<Step>,
    pub(crate) arena_len: usize,
    /// Range of every state slot in the state buffer.
    pub(crate) states: Vec<Range<usize>>,
    pub(crate) state_shapes: Vec<Shape>,
    pub(crate) state_len: usize,
}

impl Plan {
    /// Builds the plan of a single-image-input `graph` for an input `n x h x w`.
    pub fn new(graph: &Graph, n: usize, h: usize, w: usize) -> Result<Plan, Error> {
        Plan::build(graph, &[Shape::nhwc(n, h, w, graph.input_channels())], true)
    }

    /// Like [`Plan::new`] without keeping the inputs of fusable blocks live for
    /// [`Plan::fused`] (a smaller arena, for plans that are never fused).
    pub fn unfusable(graph: &Graph, n: usize, h: usize, w: usize) -> Result<Plan, Error> {
        Plan::build(graph, &[Shape::nhwc(n, h, w, graph.input_channels())], false)
    }

    /// Builds the plan for inputs of `shapes` (engine layouts, in graph input order).
    /// `fusable`: keep the inputs of fusable blocks live for [`Plan::fused`].
    pub fn build(graph: &Graph, shapes_in: &[Shape], fusable: bool) -> Result<Plan, Error> {
        if shapes_in.len() != graph.inputs.len() {
            return Err(Error::InputShape {
                expected: format!("{} input tensor(s)", graph.inputs.len()),
                found: vec![shapes_in.len()],
                reason: "wrong number of inputs".into(),
            });
        }
        let first = *shapes_in.first().ok_or_else(|| Error::internal("graph has no input"))?;
        let bad_input = |s: Shape, reason: &str| Error::InputShape {
            expected: "an input large enough for every layer".into(),
            found: s.api_dims(),
            reason: reason.into(),
        };
        for (gi, s) in graph.inputs.iter().zip(shapes_in) {
            if s.layout() != gi.layout || s.c() != gi.channels {
                return Err(Error::InputShape {
                    expected: format!(
                        "input {}: {} with {} channels",
                        gi.name,
                        gi.layout.api_axes(),
                        gi.channels
                    ),
                    found: s.api_dims(),
                    reason: format!("a {} value", s.layout().name()),
                });
            }
            if s.dims().contains(&0) {
                return Err(bad_input(*s, "every axis must be at least 1"));
            }
        }
        let nv = graph.num_values;
        // Views share the memory of their input: liveness is tracked per root value.
        let mut root: Vec<usize> = (0..nv).collect();
        for node in &graph.nodes {
            if node.op.storage() == Storage::ViewOfInput {
                let src = node.inputs.first().map_or(node.output.0, |v| root[v.0]);
                root[node.output.0] = src;
            }
        }
        // Last reader of every root value, so its range can be reused afterwards.
        let mut last_use = vec![0usize; nv];
        for (i, node) in graph.nodes.iter().enumerate() {
            for v in &node.inputs {
                last_use[root[v.0]] = last_use[root[v.0]].max(i);
            }
            last_use[root[node.output.0]] = last_use[root[node.output.0]].max(i);
        }
        for (_, v) in graph.outputs() {
            last_use[root[v.0]] = usize::MAX;
        }
        // A block that may be fused reads its input until its projection has written the
        // output, so the input must stay live that long.
        for i in fusion_candidates(graph).into_iter().filter(|_| fusable) {
            let x = root[graph.nodes[i].inputs[0].0];
            last_use[x] = last_use[x].max(i + 2);
        }

        let mut arena = Arena::default();
        let mut shapes: Vec<Option<Shape>> = vec![None; nv];
        let mut ranges: Vec<Option<Range<usize>>> = vec![None; nv];
        let numel = |s: Shape| -> Result<usize, Error> {
            s.checked_numel()
                .filter(|&v| v <= isize::MAX as usize / 8)
                .ok_or_else(|| bad_input(first, "activation size overflows"))
        };
        let mut inputs = Vec::with_capacity(graph.inputs.len());
        for (gi, s) in graph.inputs.iter().zip(shapes_in) {
            let r = arena.alloc(numel(*s)?);
            shapes[gi.value.0] = Some(*s);
            ranges[gi.value.0] = Some(r.clone());
            inputs.push(Port { range: r, shape: *s });
        }
        // State slots: resolved at their first use, laid out in their own buffer.
        let mut state_shapes: Vec<Option<Shape>> = vec![None; graph.states.len()];
        let mut states = vec![0..0; graph.states.len()];
        let mut state_len = 0usize;

        let mut steps = Vec::with_capacity(graph.nodes.len());
        for (i, node) in graph.nodes.iter().enumerate() {
            let mut in_shapes = Vec::with_capacity(node.inputs.len());
            let mut in_ranges = Vec::with_capacity(node.inputs.len());
            for v in &node.inputs {
                match (shapes.get(v.0).copied().flatten(), ranges.get(v.0).cloned().flatten()) {
                    (Some(s), Some(r)) => {
                        in_shapes.push(s);
                        in_ranges.push(r);
                    }
                    _ => {
                        return Err(Error::internal(format!(
                            "{}: reads value {} before it is written",
                            node.name, v.0
                        )))
                    }
                }
            }
            let access = node.op.state();
            let state = match access {
                Some(a) => {
                    let slot = graph
                        .states
                        .get(a.slot)
                        .ok_or_else(|| Error::internal(format!("{}: no state slot {}", node.name, a.slot)))?;
                    if state_shapes[a.slot].is_none() {
                        let s = match &slot.shape {
                            SlotShape::Batch { layout, item } => {
                                let mut dims = vec![first.n()];
                                dims.extend_from_slice(item);
                                Shape::from_dims(*layout, &dims).ok_or_else(|| {
                                    Error::internal(format!("state {}: {} axes", slot.name, dims.len()))
                                })?
                            }
                            SlotShape::Like { value, axis, len } => {
                                let v = shapes.get(value.0).copied().flatten().ok_or_else(|| {
                                    Error::internal(format!(
                                        "state {}: value {} not computed",
                                        slot.name, value.0
                                    ))
                                })?;
                                let mut dims = v.dims().to_vec();
                                *dims.get_mut(*axis).ok_or_else(|| {
                                    Error::internal(format!("state {}: no axis {axis}", slot.name))
                                })? = *len;
                                Shape::from_dims(v.layout(), &dims)
                                    .ok_or_else(|| Error::internal("state rank"))?
                            }
                        };
                        let n = numel(s)?.div_ceil(ALIGN) * ALIGN;
                        states[a.slot] = state_len..state_len + n;
                        state_len = state_len
                            .checked_add(n)
                            .ok_or_else(|| bad_input(first, "state size overflows"))?;
                        state_shapes[a.slot] = Some(s);
                    }
                    states[a.slot].clone()
                }
                None => 0..0,
            };
            let cx = PlanCx {
                node: &node.name,
                inputs: &in_shapes,
                shapes: &shapes,
                state: access.and_then(|a| state_shapes[a.slot]),
                graph_input: first,
            };
            let planned = node.op.plan(&cx)?;
            let out = planned.out;
            let output = match node.op.storage() {
                Storage::Fresh => arena.alloc(numel(out)?),
                Storage::ViewOfInput => {
                    let r =
                        in_ranges.first().cloned().ok_or_else(|| Error::internal("view without input"))?;
                    if numel(out)? > r.len() {
                        return Err(Error::internal(format!("{}: view larger than its input", node.name)));
                    }
                    r
                }
            };
            shapes[node.output.0] = Some(out);
            ranges[node.output.0] = Some(output.clone());
            let scratch = if planned.scratch > 0 { arena.alloc(planned.scratch) } else { 0..0 };
            if !scratch.is_empty() {
                arena.release(scratch.clone());
            }
            // Release inputs whose last reader is this node (after allocating the output,
            // so that an output never aliases its own inputs).
            let mut released: Vec<usize> = Vec::new();
            for v in &node.inputs {
                let r0 = root[v.0];
                if last_use[r0] == i && !released.contains(&r0) {
                    released.push(r0);
                    if let Some(r) = ranges[r0].clone() {
                        arena.release(r);
                    }
                }
            }
            steps.push(Step {
                node: i,
                kind: StepKind::Op(planned.geom),
                inputs: in_ranges,
                output,
                in_shape: in_shapes.first().copied().unwrap_or(out),
                out_shape: out,
                macs: planned.macs,
                attn_macs: planned.attn_macs,
                scratch,
                state,
            });
        }
        let mut outputs = Vec::new();
        for (name, v) in graph.outputs() {
            match (shapes.get(v.0).copied().flatten(), ranges.get(v.0).cloned().flatten()) {
                (Some(shape), Some(range)) => outputs.push(Port { range, shape }),
                _ => return Err(Error::internal(format!("output {name} is never written"))),
            }
        }
        let state_shapes = state_shapes
            .into_iter()
            .zip(&graph.states)
            .map(|(s, slot)| s.ok_or_else(|| Error::internal(format!("state {} is never used", slot.name))))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Plan { inputs, outputs, steps, arena_len: arena.len, states, state_shapes, state_len })
    }

    /// The steps in execution order.
    pub fn steps(&self) -> &[Step] {
        &self.steps
    }

    /// Arena length in elements.
    pub fn arena_len(&self) -> usize {
        self.arena_len
    }

    /// State buffer length in elements.
    pub fn state_len(&self) -> usize {
        self.state_len
    }

    /// Shape of the first input.
    pub fn input_shape(&self) -> Shape {
        self.inputs[0].shape
    }

    /// Shapes of the inputs, in graph order.
    pub fn input_shapes(&self) -> Vec<Shape> {
        self.inputs.iter().map(|p| p.shape).collect()
    }

    /// Shape of the first output.
    pub fn output_shape(&self) -> Shape {
        self.outputs[0].shape
    }

    /// Shapes of the outputs, in graph order.
    pub fn output_shapes(&self) -> Vec<Shape> {
        self.outputs.iter().map(|p| p.shape).collect()
    }

    /// Shapes of the state slots.
    pub fn state_shapes(&self) -> &[Shape] {
        &self.state_shapes
    }

    /// Multiply-accumulates of convolutions and linear layers in one run.
    pub fn macs(&self) -> u64 {
        self.steps.iter().map(|s| s.macs).sum()
    }

    /// Multiply-accumulates of attention matrix products in one run.
    pub fn attention_macs(&self) -> u64 {
        self.steps.iter().map(|s| s.attn_macs).sum()
    }
}
