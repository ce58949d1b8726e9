//! Temporal StairNet models: a per-frame backbone, then a sequence model over the frames'
//! features (ARCHITECTURES.md §6). `mobilenetv2_100_lstm`: timm MobileNetV2 (`num_classes=0`,
//! any width) under `backbone.`, PyTorch `nn.LSTM` layers `lstm.*_l{k}` (any count, hidden
//! size from the shapes), and `fc`. Metadata `mode`: `seq2one` (the last step's logits,
//! default) or `seq2seq` (logits for every frame).
//!
//! Input `[N, T, 3, H, W]` (frames oldest first). The frames are folded into the batch (a
//! view), run through the backbone as `N·T` images, and unfolded into `[N, T, features]`.

use crate::mobilenetv2::{trunk, Builder};
use stairnet_engine::graph::{Dense, Graph, Op};
use stairnet_engine::image_input::Normalization;
use stairnet_engine::op::last_step::LastStep;
use stairnet_engine::op::lstm::Lstm;
use stairnet_engine::op::reshape::{Dim, Reshape};
use stairnet_engine::weight_file::WeightFile;
use stairnet_engine::weights::WeightReader;
use stairnet_engine::{Error, Layout, Model, ModelInfo, TensorProblem};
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

/// Builds `mobilenetv2_100_lstm` (any backbone width) in `mode` (`None`: from metadata).
pub fn build_mobilenetv2_lstm(
    file: &WeightFile,
    arch: &str,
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
    let mut b = Builder { r, g, isa, x: frames, c: Some(3) };
    let (pooled, features) = trunk(&mut b, file, &file_name);
    let seq = Reshape { layout: Layout::Ntc, dims: vec![Dim::GraphBatch, Dim::Rest, Dim::Input(1)] };
    let mut x = b.g.push("sequence", Op::Reshape(seq), vec![pooled]);
    let mut width = features;
    let mut layers = 0;
    while file.get(&format!("lstm.weight_ih_l{layers}")).is_some() {
        let k = layers;
        let hidden = file.get(&format!("lstm.weight_hh_l{k}")).and_then(|t| t.shape.get(1).copied());
        let g4 = hidden.map(|h| 4 * h);
        let w_ih = b.r.tensor(&format!("lstm.weight_ih_l{k}"), &[g4, width]);
        let w_hh = b.r.tensor(&format!("lstm.weight_hh_l{k}"), &[g4, hidden]);
        let b_ih = b.r.tensor(&format!("lstm.bias_ih_l{k}"), &[g4]);
        let b_hh = b.r.tensor(&format!("lstm.bias_hh_l{k}"), &[g4]);
        match (w_ih, w_hh, b_ih, b_hh, width, hidden) {
            (Some(wi), Some(wh), Some(bi), Some(bh), Some(i), Some(h)) => {
                let weights = PackedLstm::pack(isa, i, h, &wi.0, &wh.0, &bi.0, &bh.0)
                    .ok_or_else(|| Error::internal("LSTM lengths checked by the reader"))?;
                x = b.g.push(format!("lstm.l{k}"), Op::Lstm(Lstm { weights, state: None }), vec![x]);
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
        Mode::Seq2One => b.g.push("last_step", Op::LastStep(LastStep), vec![x]),
        Mode::Seq2Seq => x,
    };
    let head = b.r.linear("fc", width, "lstm");
    let usage = b.r.finish()?;
    let Some((w, shape, bias)) = head else {
        return Err(Error::InvalidConfig { key: "fc".into(), reason: "unusable head".into() });
    };
    let (m, k) = (shape[0], shape[1]);
    let dense =
        Dense { k, m, weights: PackedB::pack_nk(isa, m, k, &w), bias, act: Activation::None, hybrid: None };
    b.g.push("fc", Op::Dense(dense), vec![head_in]);
    let info = ModelInfo {
        arch: arch.to_string(),
        classes: crate::class_names(file, m)?,
        default_input: (224, 224),
        normalization: Normalization::IMAGENET,
        params: usage.params,
        bn_running_stats: usage.bn_running_stats,
        file_weight_bytes: usage.file_bytes,
        bn_eps,
    };
    Ok(Model::new(b.g, info, isa))
}
