//! The model graph: nodes over N-D values, with named inputs, outputs and state slots, and
//! weights already folded and packed. Ops live in [`crate::op`], one module each.

pub use crate::op::attention::Attention;
pub use crate::op::concat::Concat;
pub use crate::op::conv::{Conv, ConvWeights, HybridWeights, PadSpec};
pub use crate::op::dense::Dense;
pub use crate::op::fold::Fold2x2;
pub use crate::op::layer_norm::LayerNorm;
pub use crate::op::pool::GlobalAvgPool;
pub use crate::op::resize::{Resize, ResizeTo};
pub use crate::op::unfold::Unfold2x2;
pub use crate::op::Op;
use crate::shape::Layout;

/// Index of a value (an activation tensor) in a [`Graph`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ValueId(pub usize);

/// One node: an op, its inputs and its output value.
#[derive(Clone, Debug)]
pub struct Node {
    /// Name, from the weight names (`blocks.1.0.conv_dw`).
    pub name: String,
    /// The operation.
    pub op: Op,
    /// Input values.
    pub inputs: Vec<ValueId>,
    /// Output value.
    pub output: ValueId,
}

/// A named graph input.
#[derive(Clone, Debug)]
pub struct GraphInput {
    /// Name (`input`, `frames`).
    pub name: String,
    /// Its value.
    pub value: ValueId,
    /// Layout inside the engine; the API takes images and clips channels-first.
    pub layout: Layout,
    /// Channels (the last axis inside the engine).
    pub channels: usize,
}

/// The shape of a state slot, resolved when a plan is built.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum SlotShape {
    /// `[n, item...]` in `layout`, `n` being the batch of the first graph input.
    Batch {
        /// Layout.
        layout: Layout,
        /// Axes after the batch.
        item: Vec<usize>,
    },
    /// The shape of `value` with axis `axis` set to `len` (a stream buffer of the last
    /// `len` frames of a clip value).
    Like {
        /// The value (computed before the slot's first reader).
        value: ValueId,
        /// Axis to replace.
        axis: usize,
        /// Its length.
        len: usize,
    },
}

/// A value that outlives a run, owned by the session (zeros after `reset()`).
#[derive(Clone, Debug)]
pub struct StateSlot {
    /// Name (`lstm.h`, `blocks.0.buffer`).
    pub name: String,
    /// Shape rule.
    pub shape: SlotShape,
}

/// A model graph in topological order.
#[derive(Clone, Debug, Default)]
pub struct Graph {
    /// Nodes in execution order.
    pub nodes: Vec<Node>,
    /// Number of values.
    pub num_values: usize,
    /// Named inputs, in API order.
    pub inputs: Vec<GraphInput>,
    /// Named outputs, in API order (when none were declared, the last node's value is the
    /// single output `output`).
    outputs: Vec<(String, ValueId)>,
    /// State slots.
    pub states: Vec<StateSlot>,
    /// The value of the implicit single output: the last node pushed.
    last: ValueId,
}

impl Graph {
    /// The first input of a graph made by [`Graph::new`].
    pub const INPUT: ValueId = ValueId(0);

    /// A graph with one image input `input` of `input_channels` channels.
    pub fn new(input_channels: usize) -> Graph {
        let mut g = Graph::default();
        g.add_input("input", Layout::Nhwc, input_channels);
        g
    }

    /// A graph with no inputs yet.
    pub fn empty() -> Graph {
        Graph::default()
    }

    /// Declares an input and returns its value.
    pub fn add_input(&mut self, name: impl Into<String>, layout: Layout, channels: usize) -> ValueId {
        let value = ValueId(self.num_values);
        self.num_values += 1;
        self.inputs.push(GraphInput { name: name.into(), value, layout, channels });
        value
    }

    /// Declares value `v` an output named `name` (after this, only declared values are
    /// outputs).
    pub fn add_output(&mut self, name: impl Into<String>, v: ValueId) {
        self.outputs.push((name.into(), v));
    }

    /// Declares a state slot and returns its index (for [`crate::op::state`] ops).
    pub fn add_state(&mut self, name: impl Into<String>, shape: SlotShape) -> usize {
        self.states.push(StateSlot { name: name.into(), shape });
        self.states.len() - 1
    }

    /// The outputs: the declared ones, or the last node's value named `output`.
    pub fn outputs(&self) -> Vec<(&str, ValueId)> {
        if self.outputs.is_empty() {
            return vec![("output", self.last)];
        }
        self.outputs.iter().map(|(n, v)| (n.as_str(), *v)).collect()
    }

    /// The first output's value.
    pub fn output(&self) -> ValueId {
        self.outputs.first().map_or(self.last, |o| o.1)
    }

    /// Channels of the first input.
    pub fn input_channels(&self) -> usize {
        self.inputs.first().map_or(0, |i| i.channels)
    }

    /// The name of a value: an input's name, else its producing node's name.
    pub fn value_name(&self, v: ValueId) -> &str {
        if let Some(i) = self.inputs.iter().find(|i| i.value == v) {
            return &i.name;
        }
        self.nodes.iter().find(|n| n.output == v).map_or("?", |n| n.name.as_str())
    }

    /// Appends a node and returns its output value.
    pub fn push(&mut self, name: impl Into<String>, op: Op, inputs: Vec<ValueId>) -> ValueId {
        let output = ValueId(self.num_values);
        self.num_values += 1;
        self.nodes.push(Node { name: name.into(), op, inputs, output });
        self.last = output;
        output
    }
}

impl Graph {
    /// A graph of the nodes `nodes` of this one (in order), reading `input` (a value of
    /// this graph, which becomes the new graph's single input `name`) and giving `output`.
    /// Weights are shared, not copied. Fails if a node reads a value outside the range.
    pub fn extract(
        &self,
        nodes: std::ops::Range<usize>,
        input: (ValueId, &str, Layout, usize),
        output: ValueId,
    ) -> Result<Graph, crate::Error> {
        let mut g = Graph::empty();
        let mut map = std::collections::HashMap::new();
        map.insert(input.0, g.add_input(input.1, input.2, input.3));
        for node in self.nodes.get(nodes.clone()).unwrap_or(&[]) {
            let mut inputs = Vec::with_capacity(node.inputs.len());
            for v in &node.inputs {
                inputs.push(*map.get(v).ok_or_else(|| {
                    crate::Error::internal(format!("extract: {} reads a value outside the range", node.name))
                })?);
            }
            let mut op = node.op.clone();
            for r in op.value_refs() {
                *r = *map.get(r).ok_or_else(|| {
                    crate::Error::internal(format!(
                        "extract: {} refers to a value outside the range",
                        node.name
                    ))
                })?;
            }
            let out = g.push(node.name.clone(), op, inputs);
            map.insert(node.output, out);
        }
        let out =
            *map.get(&output).ok_or_else(|| crate::Error::internal("extract: output outside the range"))?;
        g.add_output("output", out);
        Ok(g)
    }

    /// The index of the node named `name`.
    pub fn node_index(&self, name: &str) -> Option<usize> {
        self.nodes.iter().position(|n| n.name == name)
    }
}
