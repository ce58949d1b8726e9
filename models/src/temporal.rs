//! Temporal StairNet models: a per-frame backbone, then a sequence model over the frames'
//! features (ARCHITECTURES.md §6). `mobilenetv2_100_lstm`: timm MobileNetV2 (`num_classes=0`,
//! any width) under `backbone.`, PyTorch `nn.LSTM` layers `lstm.*_l{k}` (any count, hidden
//! size from the shapes), and `fc`. Metadata `mode`: `seq2one` (the last step's logits,
//! default) or `seq2seq` (logits for every frame).
//!
//! Input `[N, T, 3, H, W]` (frames oldest first). The frames are folded into the batch (a
//! view), run through the backbone as `N·T` images, and unfolded into `[N, T, features]`.

use stairnet_engine::graph::{Dense, Graph, Op, SlotShape};
use stairnet_engine::image_input::Normalization;
use stairnet_engine::op::last_step::LastStep;
use stairnet_engine::op::lstm::Lstm;
use stairnet_engine::op::reshape::{Dim, Reshape};
use stairnet_engine::weight_file::WeightFile;
use stairnet_engine::weights::WeightReader;
use stairnet_engine::{Error, Layout, Model, ModelInfo, StreamSpec, TensorProblem};
use stairnet_ops::f32::gemm::PackedB;
use stairnet_ops::f32::lstm::PackedLstm;
use stairnet_ops::{Activation, Isa};

/// What a temporal model outputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Logits of the last step, `[N, classes]`.
    Seq2One,
    /// Logits of every step, `[N, T, classes]`.
    Seq2Seq,
}

impl Mode {
    /// From metadata `mode` (default `seq2one`).
    pub fn from_file(file: &WeightFile) -> Result<Mode, Error> {
        match file.metadata().get("mode").map(|s| s.trim()) {
            None | Some("seq2one") => Ok(Mode::Seq2One),
            Some("seq2seq") => Ok(Mode::Seq2Seq),
            Some(other) => Err(Error::InvalidConfig {
                key: "mode".into(),
                reason: format!("unknown mode {other:?} (seq2one, seq2seq)"),
            }),
        }
    }
}

/// Tensor name of the backbone, head or LSTM for a canonical name.
fn file_name(canonical: &str) -> String {
    if canonical.starts_with("lstm.") || canonical.starts_with("fc.") {
        canonical.to_string()
    } else {
        format!("backbone.{canonical}")
    }
}

/// The per-frame backbone of a temporal model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backbone {
    /// timm MobileNetV2, any width (`mobilenetv2_100_lstm`).
    MobileNetV2,
    /// timm MobileViT XXS / XS / S (`mobilevit_xxs_lstm`).
    MobileVit,
}

/// Builds `mobilenetv2_100_lstm` (any backbone width) in `mode` (`None`: from metadata).
pub fn build_mobilenetv2_lstm(
    file: &WeightFile,
    arch: &str,
    mode: Option<Mode>,
    isa: Isa,
) -> Result<Model, Error> {
    build_lstm(file, arch, Backbone::MobileNetV2, mode, isa)
}

/// Builds a backbone + LSTM + fc model in `mode` (`None`: from metadata).
pub fn build_lstm(
    file: &WeightFile,
    arch: &str,
    backbone: Backbone,
    mode: Option<Mode>,
    isa: Isa,
) -> Result<Model, Error> {
    let mode = match mode {
        Some(m) => m,
        None => Mode::from_file(file)?,
    };
    let r = WeightReader::new(file, arch, file_name)?;
    let bn_eps = r.bn_eps();
    let mut g = Graph::empty();
    let clip = g.add_input("input", Layout::Nthwc, 3);
    let frames =
        Reshape { layout: Layout::Nhwc, dims: vec![Dim::Rest, Dim::Input(2), Dim::Input(3), Dim::Input(4)] };
    let frames = g.push("frames", Op::Reshape(frames), vec![clip]);
    let (mut r, mut g, pooled, features) = match backbone {
        Backbone::MobileNetV2 => crate::mobilenetv2::trunk_on(r, g, frames, isa, file, &file_name),
        Backbone::MobileVit => crate::mobilevit::trunk_on(r, g, frames, isa, file)?,
    };
    let seq = Reshape { layout: Layout::Ntc, dims: vec![Dim::GraphBatch, Dim::Rest, Dim::Input(1)] };
    let mut x = g.push("sequence", Op::Reshape(seq), vec![pooled]);
    let mut width = features;
    let mut layers = 0;
    while file.get(&format!("lstm.weight_ih_l{layers}")).is_some() {
        let k = layers;
        let hidden = file.get(&format!("lstm.weight_hh_l{k}")).and_then(|t| t.shape.get(1).copied());
        let g4 = hidden.map(|h| 4 * h);
        let w_ih = r.tensor(&format!("lstm.weight_ih_l{k}"), &[g4, width]);
        let w_hh = r.tensor(&format!("lstm.weight_hh_l{k}"), &[g4, hidden]);
        let b_ih = r.tensor(&format!("lstm.bias_ih_l{k}"), &[g4]);
        let b_hh = r.tensor(&format!("lstm.bias_hh_l{k}"), &[g4]);
        match (w_ih, w_hh, b_ih, b_hh, width, hidden) {
            (Some(wi), Some(wh), Some(bi), Some(bh), Some(i), Some(h)) => {
                let weights = PackedLstm::pack(isa, i, h, &wi.0, &wh.0, &bi.0, &bh.0)
                    .ok_or_else(|| Error::internal("LSTM lengths checked by the reader"))?;
                x = g.push(
                    format!("lstm.l{k}"),
                    Op::Lstm(Lstm { weights: std::sync::Arc::new(weights), state: None }),
                    vec![x],
                );
                width = Some(h);
            }
            _ => width = None,
        }
        layers += 1;
    }
    if layers == 0 {
        return Err(Error::WeightMismatch {
            arch: arch.to_string(),
            problems: vec![TensorProblem::Missing { tensor: "lstm.weight_ih_l0".into() }],
        });
    }
    let head_in = match mode {
        Mode::Seq2One => g.push("last_step", Op::LastStep(LastStep), vec![x]),
        Mode::Seq2Seq => x,
    };
    let head = r.linear("fc", width, "lstm");
    let usage = r.finish()?;
    let Some((w, shape, bias)) = head else {
        return Err(Error::InvalidConfig { key: "fc".into(), reason: "unusable head".into() });
    };
    let (m, k) = (shape[0], shape[1]);
    let dense =
        Dense { k, m, weights: PackedB::pack_nk(isa, m, k, &w), bias, act: Activation::None, hybrid: None };
    g.push("fc", Op::Dense(dense), vec![head_in]);
    let window = window_of(file)?;
    let info = ModelInfo {
        arch: arch.to_string(),
        classes: crate::class_names(file, m)?,
        default_input: match backbone {
            Backbone::MobileNetV2 => (224, 224),
            Backbone::MobileVit => (256, 256),
        },
        normalization: match file.metadata().get("preprocess") {
            None if backbone == Backbone::MobileVit => Normalization::ZeroOne,
            None => Normalization::IMAGENET,
            Some(s) => Normalization::from_name(s).ok_or_else(|| Error::InvalidConfig {
                key: "preprocess".into(),
                reason: format!("unknown preprocessing {s:?} (imagenet, keras, zero_one)"),
            })?,
        },
        params: usage.params,
        bn_running_stats: usage.bn_running_stats,
        file_weight_bytes: usage.file_bytes,
        bn_eps,
    };
    let spec = stream_spec(&g, &info, isa, mode, window, features)?;
    Ok(Model::new(g, info, isa).with_stream(spec))
}

/// Metadata `window`: frames a sequence-to-one stream sees (default 5, the paper's length).
fn window_of(file: &WeightFile) -> Result<usize, Error> {
    match file.metadata().get("window") {
        None => Ok(5),
        Some(s) => s.trim().parse::<usize>().ok().filter(|&w| (1..=4096).contains(&w)).ok_or_else(|| {
            Error::InvalidConfig {
                key: "window".into(),
                reason: format!("{s:?} is not a frame count in 1..=4096"),
            }
        }),
    }
}

/// The per-frame model and the head of a clip graph built above (weights shared).
fn stream_spec(
    clip: &Graph,
    info: &ModelInfo,
    isa: Isa,
    mode: Mode,
    window: usize,
    features: Option<usize>,
) -> Result<StreamSpec, Error> {
    let idx = |name: &str| clip.node_index(name).ok_or_else(|| Error::internal(format!("no node {name}")));
    let (frames, seq, pool) = (idx("frames")?, idx("sequence")?, idx("global_pool")?);
    let features = features.ok_or_else(|| Error::internal("features checked by the reader"))?;
    let frame_in = (clip.nodes[frames].output, "frame", Layout::Nhwc, 3);
    let frame = clip.extract(frames + 1..seq, frame_in, clip.nodes[pool].output)?;
    let seq_out = clip.nodes[seq].output;
    let last = clip.nodes.last().map(|n| n.output).ok_or_else(|| Error::internal("empty graph"))?;
    let (head, window) = match mode {
        Mode::Seq2One => (
            clip.extract(seq + 1..clip.nodes.len(), (seq_out, "features", Layout::Ntc, features), last)?,
            Some(window),
        ),
        Mode::Seq2Seq => {
            // One step per frame: each LSTM layer keeps h and c in a state slot.
            let mut g = Graph::empty();
            let mut x = g.add_input("features", Layout::Ntc, features);
            for node in &clip.nodes[seq + 1..] {
                let op = match &node.op {
                    Op::Lstm(l) => {
                        let h = l.weights.hidden();
                        let slot = g.add_state(
                            node.name.clone(),
                            SlotShape::Batch { layout: Layout::Nc, item: vec![2 * h] },
                        );
                        Op::Lstm(Lstm { weights: std::sync::Arc::clone(&l.weights), state: Some(slot) })
                    }
                    other => other.clone(),
                };
                x = g.push(node.name.clone(), op, vec![x]);
            }
            g.add_output("output", x);
            (g, None)
        }
    };
    let classes = info.classes.len();
    let frame = std::sync::Arc::new(Model::new(frame, info.clone(), isa));
    let head = std::sync::Arc::new(Model::new(head, info.clone(), isa));
    Ok(StreamSpec { frame, head, window, features, classes })
}
