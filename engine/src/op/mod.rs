//! Graph ops, one module each. An op owns its shape inference and accounting
//! ([`OpDef::plan`], [`OpDef::params`], [`OpDef::packed_bytes`]), its plan-time geometry
//! (`OpDef::Geom`: kernel shapes and variants chosen once per input size) and its execution
//! ([`OpDef::run`]). [`Op`] and [`Geom`] are generated from the list at the bottom of this
//! file, so a new op is a module plus one line there; a module that leaves out a piece of the
//! trait does not compile.

/// The `OpDef` methods of an op with no weights, no state, no value references and a fresh
/// output (element-wise and data-movement ops), written once.
macro_rules! trivial_parts {
    () => {
        fn storage(&self) -> super::Storage {
            super::Storage::Fresh
        }

        fn state(&self) -> Option<super::StateAccess> {
            None
        }

        fn params(&self) -> u64 {
            0
        }

        fn packed_bytes(&self) -> usize {
            0
        }

        fn window(&self) -> Option<super::Window> {
            None
        }

        fn value_refs(&mut self) -> Vec<&mut crate::graph::ValueId> {
            Vec::new()
        }
    };
}

pub mod add;
pub mod attention;
pub mod concat;
pub mod conv;
pub mod dense;
pub mod fold;
pub mod fused_ir;
pub mod last_step;
pub mod layer_norm;
pub mod lstm;
pub mod pool;
pub mod reshape;
pub mod resize;
pub mod state;
pub mod unfold;

use crate::error::Error;
use crate::shape::Shape;
use stairnet_ops::Isa;

/// What the planner knows when it asks an op for its output: the shapes of its inputs and of
/// every value computed so far, and the shape of the state slot it uses.
pub struct PlanCx<'a> {
    /// The node's name (for errors).
    pub node: &'a str,
    /// Shapes of the node's inputs, in order.
    pub inputs: &'a [Shape],
    /// Shapes of all values computed so far (`None`: not yet), by [`ValueId`](crate::graph::ValueId).
    pub shapes: &'a [Option<Shape>],
    /// The resolved shape of the state slot of [`OpDef::state`], if any.
    pub state: Option<Shape>,
    /// The shape of the first graph input (for error messages about the input).
    pub graph_input: Shape,
}

impl PlanCx<'_> {
    /// Input `i`'s shape, or an internal error when the graph gave fewer inputs.
    pub fn input(&self, i: usize) -> Result<Shape, Error> {
        self.inputs
            .get(i)
            .copied()
            .ok_or_else(|| Error::internal(format!("{}: input {i} missing", self.node)))
    }

    /// The shape of another value this op refers to (a resize or fold target).
    pub fn value(&self, v: crate::graph::ValueId) -> Result<Shape, Error> {
        self.shapes.get(v.0).copied().flatten().ok_or_else(|| {
            Error::internal(format!("{}: refers to value {} before it is computed", self.node, v.0))
        })
    }

    /// An input-shape error: the graph input is too small or odd for this layer.
    pub fn bad_input(&self, reason: impl Into<String>) -> Error {
        // Channels-first for images, as the API takes them.
        let found = self.graph_input.api_dims();
        Error::InputShape {
            expected: "an input large enough for every layer".into(),
            found,
            reason: reason.into(),
        }
    }

    /// A graph-construction error at this node (weights and wiring disagree).
    pub fn bad_graph(&self, reason: impl Into<String>) -> Error {
        Error::InvalidConfig { key: self.node.to_string(), reason: reason.into() }
    }
}

/// An op's answer to the planner.
#[derive(Clone, Copy, Debug)]
pub struct Planned<G> {
    /// Output shape.
    pub out: Shape,
    /// Geometry the executor uses.
    pub geom: G,
    /// Multiply-accumulates of convolutions and linear layers.
    pub macs: u64,
    /// Multiply-accumulates of attention matrix products (counted apart).
    pub attn_macs: u64,
    /// Floats of scratch space needed only during the step.
    pub scratch: usize,
}

impl<G> Planned<G> {
    /// An output with no MACs and no scratch.
    pub fn plain(out: Shape, geom: G) -> Planned<G> {
        Planned { out, geom, macs: 0, attn_macs: 0, scratch: 0 }
    }

    fn map<H>(self, f: impl FnOnce(G) -> H) -> Planned<H> {
        Planned {
            out: self.out,
            geom: f(self.geom),
            macs: self.macs,
            attn_macs: self.attn_macs,
            scratch: self.scratch,
        }
    }
}

/// Where an op's output lives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Storage {
    /// A fresh range of the arena.
    Fresh,
    /// The memory of input 0, reinterpreted (a view: no copy).
    ViewOfInput,
}

/// The state slot an op reads or writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StateAccess {
    /// Slot index in [`Graph::states`](crate::graph::Graph).
    pub slot: usize,
    /// Writes the slot (else reads it).
    pub write: bool,
}

/// Kernel window of a convolution-like op, for tables.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    /// `(kh, kw)`.
    pub kernel: (usize, usize),
    /// `(sh, sw)`.
    pub stride: (usize, usize),
}

/// The memory one step sees: its output and scratch (mutable), up to two inputs, and the
/// state slot it uses. A view op's `out` is its input's memory and `x` is empty.
pub struct Io<'a> {
    /// Output range.
    pub out: &'a mut [f32],
    /// Scratch range.
    pub scratch: &'a mut [f32],
    /// First input.
    pub x: &'a [f32],
    /// Second input (residual, concat or add operand).
    pub second: Option<&'a [f32]>,
    /// The state slot of [`OpDef::state`] (empty if none).
    pub state: &'a mut [f32],
}

/// How a step runs: instruction set, thread pool.
#[derive(Clone, Copy)]
pub struct RunCx<'a> {
    /// Kernels the model was packed for (and capped at).
    pub isa: Isa,
    /// The session's pool (`None`: run inline).
    pub pool: Option<&'a rayon::ThreadPool>,
    /// Threads of the pool.
    pub threads: usize,
}

/// One op of the graph. See the module docs.
pub trait OpDef {
    /// Geometry resolved at plan time.
    type Geom: Clone + Copy + std::fmt::Debug + Send + Sync;
    /// Short name for tables and logs (`pointwise`, `attention`, ...).
    fn kind(&self) -> &'static str;
    /// Output shape, geometry, MACs and scratch for the input shapes of `cx`.
    fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<Self::Geom>, Error>;
    /// Whether the output is fresh memory or a view of input 0.
    fn storage(&self) -> Storage;
    /// The state slot this op reads or writes.
    fn state(&self) -> Option<StateAccess>;
    /// Weights and biases after batch-norm folding.
    fn params(&self) -> u64;
    /// Bytes the packed weights hold in memory.
    fn packed_bytes(&self) -> usize;
    /// Kernel window, for convolution-like ops.
    fn window(&self) -> Option<Window>;
    /// The values this op refers to besides its inputs (a resize or fold target), so a
    /// graph transformation can renumber them.
    fn value_refs(&mut self) -> Vec<&mut crate::graph::ValueId>;
    /// Runs the step. Errors only on a broken invariant ([`Error::Internal`]).
    fn run(&self, geom: &Self::Geom, io: Io<'_>, cx: &RunCx<'_>) -> Result<(), Error>;
}

/// Generates [`Op`], [`Geom`] and their dispatch from the list of ops.
macro_rules! op_list {
    ($($(#[$doc:meta])* $variant:ident($ty:ty)),* $(,)?) => {
        /// An operation of the graph.
        #[derive(Clone, Debug)]
        pub enum Op {
            $($(#[$doc])* $variant($ty),)*
        }

        /// Plan-time geometry of an [`Op`] (same variant).
        #[derive(Clone, Copy, Debug)]
        pub enum Geom {
            $(#[allow(missing_docs)] $variant(<$ty as OpDef>::Geom),)*
        }

        impl Op {
            /// Short name for tables and logs.
            pub fn kind(&self) -> &'static str {
                match self { $(Op::$variant(o) => o.kind(),)* }
            }

            /// See [`OpDef::plan`].
            pub fn plan(&self, cx: &PlanCx<'_>) -> Result<Planned<Geom>, Error> {
                match self { $(Op::$variant(o) => o.plan(cx).map(|p| p.map(Geom::$variant)),)* }
            }

            /// See [`OpDef::storage`].
            pub fn storage(&self) -> Storage {
                match self { $(Op::$variant(o) => o.storage(),)* }
            }

            /// See [`OpDef::state`].
            pub fn state(&self) -> Option<StateAccess> {
                match self { $(Op::$variant(o) => o.state(),)* }
            }

            /// See [`OpDef::params`].
            pub fn params(&self) -> u64 {
                match self { $(Op::$variant(o) => o.params(),)* }
            }

            /// See [`OpDef::packed_bytes`].
            pub fn packed_bytes(&self) -> usize {
                match self { $(Op::$variant(o) => o.packed_bytes(),)* }
            }

            /// See [`OpDef::value_refs`].
            pub fn value_refs(&mut self) -> Vec<&mut crate::graph::ValueId> {
                match self { $(Op::$variant(o) => o.value_refs(),)* }
            }

            /// See [`OpDef::window`].
            pub fn window(&self) -> Option<Window> {
                match self { $(Op::$variant(o) => o.window(),)* }
            }

            /// Runs with `geom`, which must come from this op's [`Op::plan`].
            pub fn run(&self, geom: &Geom, io: Io<'_>, cx: &RunCx<'_>) -> Result<(), Error> {
                match (self, geom) {
                    $((Op::$variant(o), Geom::$variant(g)) => o.run(g, io, cx),)*
                    (op, g) => Err(Error::internal(format!("{} step planned as {g:?}", op.kind()))),
                }
            }
        }
    };
}

op_list! {
    /// Convolution with folded batch norm; inputs `[x]` or `[x, residual]`.
    Conv(conv::Conv),
    /// Fully connected layer.
    Dense(dense::Dense),
    /// Global average pooling `[n, h, w, c]` to `[n, c]`.
    GlobalAvgPool(pool::GlobalAvgPool),
    /// Layer normalisation over the channel axis.
    LayerNorm(layer_norm::LayerNorm),
    /// Multi-head self-attention over fused `qkv` tokens.
    Attention(attention::Attention),
    /// MobileViT 2x2 unfold of a map into tokens.
    Unfold2x2(unfold::Unfold2x2),
    /// Inverse of [`Op::Unfold2x2`].
    Fold2x2(fold::Fold2x2),
    /// Bilinear resize.
    Resize(resize::Resize),
    /// Channel concatenation of two values.
    Concat(concat::Concat),
    /// Element-wise sum of two values of one shape.
    Add(add::Add),
    /// A view of a value under another shape (no copy).
    Reshape(reshape::Reshape),
    /// An LSTM layer over sequences.
    Lstm(lstm::Lstm),
    /// The last step of each sequence.
    LastStep(last_step::LastStep),
    /// Reads a state slot (its value from the previous run, zeros after a reset).
    StateRead(state::StateRead),
    /// Writes a state slot for the next run; its output is a view of its input.
    StateWrite(state::StateWrite),
}
