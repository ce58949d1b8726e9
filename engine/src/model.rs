//! Models: an immutable graph plus what a user needs to know about it.

use crate::error::Error;
use crate::graph::Graph;
use crate::image_input::Normalization;
use crate::plan::Plan;
use crate::quant::compile::QModel;
use crate::quant::QFormat;
use crate::session::{Session, SessionOptions};
use crate::shape::Shape;
use crate::weight_file::WeightFile;
use stairnet_ops::Isa;
use std::sync::Arc;

/// Facts about a model, from its architecture and weight file.
#[derive(Clone, Debug)]
pub struct ModelInfo {
    /// Architecture name (`mobilenetv2_100`).
    pub arch: String,
    /// Class names in output order.
    pub classes: Vec<String>,
    /// Default input `(height, width)`.
    pub default_input: (usize, usize),
    /// How images are normalised for this model.
    pub normalization: Normalization,
    /// Trainable parameters, counted as PyTorch does (`sum(p.numel())`).
    pub params: u64,
    /// Batch-norm running means and variances (Keras counts these too).
    pub bn_running_stats: u64,
    /// Bytes of the tensors used from the weight file, as stored.
    pub file_weight_bytes: u64,
    /// Batch-norm epsilon that was folded in.
    pub bn_eps: f64,
}

/// A built model: immutable, shareable across threads (`Arc<Model>`); run it through a
/// [`Session`].
#[derive(Clone, Debug)]
pub struct Model {
    graph: Graph,
    info: ModelInfo,
    isa: Isa,
    source_layers: Vec<crate::weights::FoldedLayer>,
    format: Option<QFormat>,
    quant: Option<Arc<QModel>>,
    stream: Option<Arc<crate::stream::StreamSpec>>,
}

/// One row of the per-layer table.
#[derive(Clone, Debug)]
pub struct LayerRow {
    /// Node name.
    pub name: String,
    /// Op kind (`pointwise`, `depthwise`, `conv`, `dense`, ...).
    pub kind: &'static str,
    /// Kernel `(kh, kw)` where it applies.
    pub kernel: Option<(usize, usize)>,
    /// Stride where it applies.
    pub stride: Option<(usize, usize)>,
    /// Input shape.
    pub input: Shape,
    /// Output shape.
    pub output: Shape,
    /// Weights and biases after batch-norm folding.
    pub params: u64,
    /// Multiply-accumulates at this input size.
    pub macs: u64,
    /// Whether a residual is added.
    pub residual: bool,
}

impl Model {
    /// Wraps a graph whose weights were packed for `isa`.
    pub fn new(graph: Graph, info: ModelInfo, isa: Isa) -> Model {
        Model { graph, info, isa, source_layers: Vec::new(), format: None, quant: None, stream: None }
    }

    /// Keeps the folded f32 layers (what `quantize` needs).
    pub fn with_source_layers(mut self, layers: Vec<crate::weights::FoldedLayer>) -> Model {
        self.source_layers = layers;
        self
    }

    /// Applies the quantized format of `file`: records it, compiles the integer program of
    /// `int8` / `int16x8` files, and swaps in the int8 weights of dynamic-range files.
    pub fn with_format(mut self, file: &WeightFile, format: Option<QFormat>) -> Result<Model, Error> {
        self.format = format;
        if let Some(f) = format.filter(|f| f.integer()) {
            let arch = self.info.arch.clone();
            self.quant =
                Some(Arc::new(crate::quant::compile::compile(&self.graph, file, f, self.isa, &arch)?));
        }
        if format == Some(QFormat::DynamicInt8) {
            let arch = self.info.arch.clone();
            crate::quant::hybrid::apply(&mut self.graph, file, self.isa, &arch)?;
        }
        Ok(self)
    }

    /// Adds how this (temporal) model streams frame by frame.
    pub fn with_stream(mut self, spec: crate::stream::StreamSpec) -> Model {
        self.stream = Some(Arc::new(spec));
        self
    }

    /// How this model streams, for temporal models.
    pub fn stream_spec(&self) -> Option<&Arc<crate::stream::StreamSpec>> {
        self.stream.as_ref()
    }

    /// A frame-by-frame stream (own sessions) on this temporal model.
    pub fn stream(&self, opts: SessionOptions) -> Result<crate::stream::Stream, Error> {
        let spec = self.stream.as_ref().ok_or_else(|| Error::InvalidConfig {
            key: "stream".into(),
            reason: format!("{} is not a temporal model", self.info.arch),
        })?;
        crate::stream::Stream::new(Arc::clone(spec), opts)
    }

    /// The graph with packed weights.
    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    /// Facts about the model.
    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    /// The instruction set the weights were packed for.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// The folded f32 layers, when the builder kept them (for quantization).
    pub fn source_layers(&self) -> &[crate::weights::FoldedLayer] {
        &self.source_layers
    }

    /// The quantized format of the weight file, `None` for a float state_dict.
    pub fn format(&self) -> Option<QFormat> {
        self.format
    }

    /// The integer program of an `int8` or `int16x8` file.
    pub fn quant(&self) -> Option<&Arc<QModel>> {
        self.quant.as_ref()
    }

    /// Number of output classes.
    pub fn num_classes(&self) -> usize {
        self.info.classes.len()
    }

    /// Names of the graph inputs, in the order [`Session::run_all`] takes them.
    pub fn input_names(&self) -> Vec<&str> {
        self.graph.inputs.iter().map(|i| i.name.as_str()).collect()
    }

    /// Names of the graph outputs, in the order [`Session::run_all`] returns them.
    pub fn output_names(&self) -> Vec<&str> {
        self.graph.outputs().into_iter().map(|o| o.0).collect()
    }

    /// Names of the state slots.
    pub fn state_names(&self) -> Vec<&str> {
        self.graph.states.iter().map(|s| s.name.as_str()).collect()
    }

    /// Builds the plan for `n` inputs of `h x w`: images, or clips of one frame (a temporal
    /// model's cost per frame), or sequences of one step.
    pub fn plan(&self, n: usize, h: usize, w: usize) -> Result<Plan, Error> {
        Plan::build(&self.graph, &self.input_shapes(n, 1, h, w), true)
    }

    /// Engine shapes of every graph input for a batch of `n`, `t` frames or steps, `h x w`.
    pub fn input_shapes(&self, n: usize, t: usize, h: usize, w: usize) -> Vec<Shape> {
        self.graph
            .inputs
            .iter()
            .map(|i| match i.layout {
                crate::shape::Layout::Nhwc => Shape::nhwc(n, h, w, i.channels),
                crate::shape::Layout::Nthwc => Shape::nthwc(n, t, h, w, i.channels),
                crate::shape::Layout::Ntc => Shape::ntc(n, t, i.channels),
                crate::shape::Layout::Nc => Shape::nc(n, i.channels),
            })
            .collect()
    }

    /// A new session (own buffers) on this model.
    pub fn session(self: &Arc<Self>, opts: SessionOptions) -> Result<Session, Error> {
        Session::new(Arc::clone(self), opts)
    }

    /// Bytes held by the weights in memory: the integer program's for `int8` / `int16x8`
    /// files, else the packed float (or dynamic-range int8) weights, biases and norms.
    pub fn packed_weight_bytes(&self) -> usize {
        match &self.quant {
            Some(q) => q.weight_bytes,
            None => self.graph.nodes.iter().map(|n| n.op.packed_bytes()).sum(),
        }
    }

    /// The per-layer table at batch 1 and input `h x w`.
    pub fn layers(&self, h: usize, w: usize) -> Result<Vec<LayerRow>, Error> {
        let plan = self.plan(1, h, w)?;
        Ok(plan
            .steps()
            .iter()
            .map(|s| {
                let node = &self.graph.nodes[s.node()];
                let win = node.op.window();
                LayerRow {
                    name: node.name.clone(),
                    kind: node.op.kind(),
                    kernel: win.map(|w| w.kernel),
                    stride: win.map(|w| w.stride),
                    input: s.in_shape(),
                    output: s.out_shape(),
                    params: node.op.params(),
                    macs: s.macs(),
                    residual: node.inputs.len() > 1 && matches!(node.op, crate::op::Op::Conv(_)),
                }
            })
            .collect())
    }
}
