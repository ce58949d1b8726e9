//! MobileNetV1 (Howard et al. 2017) as timm's `efficientnet._gen_mobilenet_v1` saves it
//! (`mobilenetv1_100`, `mobilenetv1_125`, and any other `channel_multiplier`, e.g. the 0.25
//! width of the StairNet smart-glasses model).
//!
//! Topology: a 3x3 stride-2 stem conv, then 13 depthwise-separable blocks in five stages
//! (ARCHITECTURES.md §3; timm arch def `dsa_r1_k3_s1_c64`, `dsa_r2_k3_s2_c128`,
//! `dsa_r2_k3_s2_c256`, `dsa_r6_k3_s2_c512`, `dsa_r2_k3_s2_c1024`), global average pooling and
//! a linear classifier. timm's `dsa` block is a depthwise 3x3 conv + BN + ReLU6 followed by a
//! pointwise 1x1 conv + BN + ReLU6 with **no** residual (`noskip`), and the generator's
//! activation is ReLU6 (`resolve_act_layer(kwargs, 'relu6')`). There is no head conv
//! (`num_features = 0` unless `head_conv`, which the registered `mobilenetv1_100h` variant uses
//! and this builder does not support). Padding is PyTorch's symmetric `k / 2`.
//!
//! Channel widths and the class count are read from the weight shapes, so every width
//! multiplier and head size loads.

use stairnet_engine::graph::{Conv, Dense, GlobalAvgPool, Graph, Op, PadSpec, ValueId};
use stairnet_engine::image_input::Normalization;
use stairnet_engine::weight_file::WeightFile;
use stairnet_engine::weights::WeightReader;
use stairnet_engine::{Error, Model, ModelInfo};
use stairnet_ops::f32::gemm::PackedB;
use stairnet_ops::{Activation, Isa, Pad4};

/// `(blocks, first stride)` of the five stages (timm `blocks.0` .. `blocks.4`); every other
/// block of a stage has stride 1.
pub const STAGES: [(usize, usize); 5] = [(1, 1), (2, 2), (2, 2), (6, 2), (2, 2)];

/// Output channels of each stage at width multiplier 1.0 (the stem has 32).
pub const WIDTHS_100: [usize; 5] = [64, 128, 256, 512, 1024];

/// Default input size of the StairNet smart-glasses model (ARCHITECTURES.md §0.4).
pub const DEFAULT_INPUT: (usize, usize) = (96, 96);

/// timm's `round_channels(c * multiplier)` (divisor 8, at least 8, never below 90 % of
/// `c * multiplier`).
pub fn round_channels(c: usize, multiplier: f64) -> usize {
    let v = c as f64 * multiplier;
    let divisor = 8.0;
    let mut r = ((v + divisor / 2.0) / divisor).floor() * divisor;
    r = r.max(divisor);
    if r < 0.9 * v {
        r += divisor;
    }
    r as usize
}

/// Builder state: the reader, the graph, the current value and its channel count.
struct Builder<'f> {
    r: WeightReader<'f>,
    g: Graph,
    isa: Isa,
    x: ValueId,
    /// Channels of `x`; `None` once a tensor that defines it was unusable (reading goes on
    /// so that every problem is reported).
    c: Option<usize>,
}

impl Builder<'_> {
    /// Conv `name` + batch norm `bn` + ReLU6 with a `k x k` kernel and stride `s`; depthwise
    /// (`groups = channels`) or dense.
    fn conv_bn_relu6(&mut self, name: &str, bn: &str, k: usize, s: usize, depthwise: bool) {
        let cin = self.c;
        let expected =
            if depthwise { [cin, Some(1), Some(k), Some(k)] } else { [None, cin, Some(k), Some(k)] };
        let input = self.g.value_name(self.x).to_string();
        let dw_c = if depthwise { cin } else { None };
        let (layer, co) = self.r.conv_bn(name, bn, &expected, dw_c, &input);
        match (layer, cin) {
            (Some((w, shape, bias)), Some(cin)) => {
                let cout = shape[0];
                let groups = if depthwise { cin } else { 1 };
                let conv = Conv::new(
                    self.isa,
                    &w,
                    cout,
                    cin,
                    (k, k),
                    (s, s),
                    PadSpec::Explicit(Pad4::same(k / 2)),
                    groups,
                    bias,
                    Activation::Relu6,
                );
                self.x = self.g.push(name, Op::Conv(conv), vec![self.x]);
                self.c = Some(cout);
            }
            _ => self.c = co,
        }
    }
}

/// Builds MobileNetV1 named `arch` from a timm-layout `file`, packing for `isa`.
///
/// Every tensor is checked (names, shapes, dtypes, finite values, non-negative variances);
/// all problems, including tensors the file holds but the architecture does not use, are
/// reported together as one [`Error::WeightMismatch`]. Metadata `bn_eps` (default `1e-5`),
/// `classes` and `preprocess` (default `imagenet`) are honoured as for MobileNetV2.
pub fn build(file: &WeightFile, arch: &str, isa: Isa, record: bool) -> Result<Model, Error> {
    let mut r = WeightReader::new(file, arch, |n: &str| n.to_string())?;
    if record {
        r.record_layers();
    }
    let bn_eps = r.bn_eps();

    // RGB input.
    let mut b = Builder { r, g: Graph::new(3), isa, x: Graph::INPUT, c: Some(3) };
    b.conv_bn_relu6("conv_stem", "bn1", 3, 2, false);
    for (i, &(count, stride)) in STAGES.iter().enumerate() {
        for j in 0..count {
            let p = format!("blocks.{i}.{j}");
            let s = if j == 0 { stride } else { 1 };
            b.conv_bn_relu6(&format!("{p}.conv_dw"), &format!("{p}.bn1"), 3, s, true);
            b.conv_bn_relu6(&format!("{p}.conv_pw"), &format!("{p}.bn2"), 1, 1, false);
        }
    }
    let features = b.c;
    let pooled = b.g.push("global_pool", Op::GlobalAvgPool(GlobalAvgPool), vec![b.x]);
    let head = b.r.linear("classifier", features, "global_pool");
    let (usage, layers) = b.r.finish_with_layers()?;
    let Some((w, shape, bias)) = head else {
        // finish() reports every unusable tensor; reaching here means it found none.
        return Err(Error::InvalidConfig { key: "classifier".into(), reason: "unusable head".into() });
    };
    let (m, k) = (shape[0], shape[1]);
    let dense =
        Dense { k, m, weights: PackedB::pack_nk(isa, m, k, &w), bias, act: Activation::None, hybrid: None };
    b.g.push("classifier", Op::Dense(dense), vec![pooled]);

    let classes = crate::class_names(file, m)?;
    let normalization = match file.metadata().get("preprocess") {
        None => Normalization::IMAGENET,
        Some(s) => Normalization::from_name(s).ok_or_else(|| Error::InvalidConfig {
            key: "preprocess".into(),
            reason: format!("unknown preprocessing {s:?} (imagenet, keras, zero_one)"),
        })?,
    };
    let info = ModelInfo {
        arch: arch.to_string(),
        classes,
        default_input: DEFAULT_INPUT,
        normalization,
        params: usage.params,
        bn_running_stats: usage.bn_running_stats,
        file_weight_bytes: usage.file_bytes,
        bn_eps,
    };
    let model = Model::new(b.g, info, isa).with_source_layers(layers);
    Ok(model)
}

/// Tensor names and shapes of timm `_gen_mobilenet_v1(variant, multiplier, num_classes =
/// classes)`, in state_dict order (batch-norm `num_batches_tracked` omitted). Used to make
/// random weights for benches and tests.
pub fn timm_state_dict_shapes_with_multiplier(multiplier: f64, classes: usize) -> Vec<(String, Vec<usize>)> {
    let mut v: Vec<(String, Vec<usize>)> = Vec::new();
    let bn = |v: &mut Vec<(String, Vec<usize>)>, p: &str, c: usize| {
        for s in ["weight", "bias", "running_mean", "running_var"] {
            v.push((format!("{p}.{s}"), vec![c]));
        }
    };
    let mut c = round_channels(32, multiplier);
    v.push(("conv_stem.weight".into(), vec![c, 3, 3, 3]));
    bn(&mut v, "bn1", c);
    for (i, &(count, _)) in STAGES.iter().enumerate() {
        let out = round_channels(WIDTHS_100[i], multiplier);
        for j in 0..count {
            let p = format!("blocks.{i}.{j}");
            v.push((format!("{p}.conv_dw.weight"), vec![c, 1, 3, 3]));
            bn(&mut v, &format!("{p}.bn1"), c);
            v.push((format!("{p}.conv_pw.weight"), vec![out, c, 1, 1]));
            bn(&mut v, &format!("{p}.bn2"), out);
            c = out;
        }
    }
    v.push(("classifier.weight".into(), vec![classes, c]));
    v.push(("classifier.bias".into(), vec![classes]));
    v
}

/// Tensor names and shapes of the width-0.25 model (`mobilenetv1_025`, ARCHITECTURES.md
/// Appendix B) with `classes` outputs, in state_dict order (`num_batches_tracked` omitted).
pub fn timm_state_dict_shapes(classes: usize) -> Vec<(String, Vec<usize>)> {
    timm_state_dict_shapes_with_multiplier(0.25, classes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_channels_matches_timm() {
        // timm round_channels(c, multiplier) for the widths the generator asks for.
        assert_eq!(round_channels(32, 0.25), 8);
        assert_eq!(round_channels(64, 0.25), 16);
        assert_eq!(round_channels(1024, 0.25), 256);
        assert_eq!(round_channels(32, 1.25), 40);
        assert_eq!(round_channels(64, 1.25), 80);
        assert_eq!(round_channels(1024, 1.25), 1280);
        assert_eq!(round_channels(32, 0.5), 16);
        assert_eq!(round_channels(32, 0.1), 8);
    }

    #[test]
    fn appendix_b_shapes() {
        let v = timm_state_dict_shapes(4);
        // 1 stem + 13 x 2 convs, 27 BNs x 4, classifier weight + bias.
        assert_eq!(v.len(), 27 + 27 * 4 + 2);
        let get = |n: &str| v.iter().find(|(k, _)| k == n).map(|(_, s)| s.clone());
        assert_eq!(get("conv_stem.weight"), Some(vec![8, 3, 3, 3]));
        assert_eq!(get("blocks.0.0.conv_pw.weight"), Some(vec![16, 8, 1, 1]));
        assert_eq!(get("blocks.1.1.conv_dw.weight"), Some(vec![32, 1, 3, 3]));
        assert_eq!(get("blocks.3.5.bn2.running_var"), Some(vec![128]));
        assert_eq!(get("blocks.4.0.conv_pw.weight"), Some(vec![256, 128, 1, 1]));
        assert_eq!(get("classifier.weight"), Some(vec![4, 256]));
        let params: usize = v
            .iter()
            .filter(|(k, _)| !k.ends_with("running_mean") && !k.ends_with("running_var"))
            .map(|(_, s)| s.iter().product::<usize>())
            .sum();
        assert_eq!(params, 214_100);
    }
}
