//! MobileNetV2 (Sandler et al. 2018) as timm `mobilenetv2_*` and torchvision `mobilenet_v2`
//! save it.
//!
//! The topology (block counts, strides, where residuals go) is fixed; channel widths and the
//! class count are read from the weight shapes, so any width multiplier and head size load.
//! Canonical names are timm's; torchvision names are mapped by [`torchvision_name`].
//! Padding is PyTorch's symmetric `k / 2`.

use stairnet_engine::graph::{Conv, Dense, GlobalAvgPool, Graph, Op, PadSpec, ValueId};
use stairnet_engine::image_input::Normalization;
use stairnet_engine::weight_file::WeightFile;
use stairnet_engine::weights::WeightReader;
use stairnet_engine::{Error, Model, ModelInfo};
use stairnet_ops::f32::gemm::PackedB;
use stairnet_ops::{Activation, Isa, Pad4};

/// The naming scheme of a MobileNetV2 weight file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// timm `mobilenetv2_100` (`conv_stem`, `blocks.i.j.conv_pw`, ...).
    Timm,
    /// torchvision `mobilenet_v2` (`features.k...`, `classifier.1`).
    Torchvision,
}

/// `(blocks, first stride)` of the seven stages; stage 0 is the depthwise-separable block.
pub const STAGES: [(usize, usize); 7] = [(1, 1), (2, 2), (3, 2), (4, 2), (3, 1), (3, 2), (1, 1)];

/// Maps a canonical (timm) tensor name to torchvision's name for the same tensor.
pub fn torchvision_name(canonical: &str) -> String {
    let parts: Vec<&str> = canonical.split('.').collect();
    let tail = |from: usize| parts[from..].join(".");
    match parts.as_slice() {
        ["conv_stem", ..] => format!("features.0.0.{}", tail(1)),
        ["bn1", ..] => format!("features.0.1.{}", tail(1)),
        ["conv_head", ..] => format!("features.18.0.{}", tail(1)),
        ["bn2", ..] => format!("features.18.1.{}", tail(1)),
        ["classifier", ..] => format!("classifier.1.{}", tail(1)),
        ["blocks", i, j, layer, ..] => {
            let (Ok(i), Ok(j)) = (i.parse::<usize>(), j.parse::<usize>()) else {
                return canonical.to_string();
            };
            if i >= STAGES.len() {
                return canonical.to_string();
            }
            let feature = 1 + STAGES[..i].iter().map(|s| s.0).sum::<usize>() + j;
            let sub = match (i, *layer) {
                (0, "conv_dw") => "conv.0.0",
                (0, "bn1") => "conv.0.1",
                (0, "conv_pw") => "conv.1",
                (0, "bn2") => "conv.2",
                (_, "conv_pw") => "conv.0.0",
                (_, "bn1") => "conv.0.1",
                (_, "conv_dw") => "conv.1.0",
                (_, "bn2") => "conv.1.1",
                (_, "conv_pwl") => "conv.2",
                (_, "bn3") => "conv.3",
                _ => return canonical.to_string(),
            };
            format!("features.{feature}.{sub}.{}", tail(4))
        }
        _ => canonical.to_string(),
    }
}

/// Builder state: the reader, the graph, the current value and its channel count.
pub(crate) struct Builder<'f> {
    pub(crate) r: WeightReader<'f>,
    pub(crate) g: Graph,
    pub(crate) isa: Isa,
    pub(crate) x: ValueId,
    /// Channels of `x`; `None` once a tensor that defines it was unusable (reading goes on
    /// so that every problem is reported).
    pub(crate) c: Option<usize>,
}

impl Builder<'_> {
    /// Conv `name` + batch norm `bn` with kernel `k`, stride `s`, `groups = dw ? c : 1`.
    #[allow(clippy::too_many_arguments)]
    fn conv_bn(
        &mut self,
        name: &str,
        bn: &str,
        k: usize,
        s: usize,
        depthwise: bool,
        act: Activation,
        residual: Option<ValueId>,
    ) {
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
                    act,
                );
                let mut inputs = vec![self.x];
                inputs.extend(residual);
                self.x = self.g.push(name, Op::Conv(conv), inputs);
                self.c = Some(cout);
            }
            _ => self.c = co,
        }
    }
}

/// Builds MobileNetV2 named `arch` from `file` in naming scheme `layout`, packing for `isa`.
pub fn build(file: &WeightFile, arch: &str, layout: Layout, isa: Isa, record: bool) -> Result<Model, Error> {
    let rename: fn(&str) -> String = match layout {
        Layout::Timm => |n| n.to_string(),
        Layout::Torchvision => torchvision_name,
    };
    let mut r = WeightReader::new(file, arch, rename)?;
    if record {
        r.record_layers();
    }
    let bn_eps = r.bn_eps();

    // RGB input.
    let mut b = Builder { r, g: Graph::new(3), isa, x: Graph::INPUT, c: Some(3) };
    let (pooled, features) = trunk(&mut b, file, &rename);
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
        default_input: (224, 224),
        normalization,
        params: usage.params,
        bn_running_stats: usage.bn_running_stats,
        file_weight_bytes: usage.file_bytes,
        bn_eps,
    };
    let model = Model::new(b.g, info, isa).with_source_layers(layers);
    Ok(model)
}

/// Tensor names and shapes of timm `mobilenetv2_100` with `classes` outputs, in state_dict
/// order (batch-norm `num_batches_tracked` omitted). Used to make random weights for benches.
pub fn timm_state_dict_shapes(classes: usize) -> Vec<(String, Vec<usize>)> {
    let mut v: Vec<(String, Vec<usize>)> = Vec::new();
    let bn = |v: &mut Vec<(String, Vec<usize>)>, p: &str, c: usize| {
        for s in ["weight", "bias", "running_mean", "running_var"] {
            v.push((format!("{p}.{s}"), vec![c]));
        }
    };
    v.push(("conv_stem.weight".into(), vec![32, 3, 3, 3]));
    bn(&mut v, "bn1", 32);
    let widths = [16, 24, 32, 64, 96, 160, 320];
    let mut c = 32;
    for (i, &(count, _)) in STAGES.iter().enumerate() {
        for j in 0..count {
            let p = format!("blocks.{i}.{j}");
            let out = widths[i];
            if i == 0 {
                v.push((format!("{p}.conv_dw.weight"), vec![c, 1, 3, 3]));
                bn(&mut v, &format!("{p}.bn1"), c);
                v.push((format!("{p}.conv_pw.weight"), vec![out, c, 1, 1]));
                bn(&mut v, &format!("{p}.bn2"), out);
            } else {
                let e = 6 * c;
                v.push((format!("{p}.conv_pw.weight"), vec![e, c, 1, 1]));
                bn(&mut v, &format!("{p}.bn1"), e);
                v.push((format!("{p}.conv_dw.weight"), vec![e, 1, 3, 3]));
                bn(&mut v, &format!("{p}.bn2"), e);
                v.push((format!("{p}.conv_pwl.weight"), vec![out, e, 1, 1]));
                bn(&mut v, &format!("{p}.bn3"), out);
            }
            c = out;
        }
    }
    v.push(("conv_head.weight".into(), vec![1280, c, 1, 1]));
    bn(&mut v, "bn2", 1280);
    v.push(("classifier.weight".into(), vec![classes, 1280]));
    v.push(("classifier.bias".into(), vec![classes]));
    v
}

/// Emits the MobileNetV2 trunk on `b.x` (an image value): stem, the seven stages,
/// `conv_head`, global pooling. Tensor names are canonical (timm) through `rename`. Returns
/// the pooled value (`[n, features]`) and the feature count (`None` if unusable).
pub(crate) fn trunk(
    b: &mut Builder<'_>,
    file: &WeightFile,
    rename: &dyn Fn(&str) -> String,
) -> (ValueId, Option<usize>) {
    b.conv_bn("conv_stem", "bn1", 3, 2, false, Activation::Relu6, None);

    for (i, &(count, stride)) in STAGES.iter().enumerate() {
        for j in 0..count {
            let p = format!("blocks.{i}.{j}");
            let s = if j == 0 { stride } else { 1 };
            let (block_in, cin) = (b.x, b.c);
            if i == 0 {
                b.conv_bn(&format!("{p}.conv_dw"), &format!("{p}.bn1"), 3, s, true, Activation::Relu6, None);
                b.conv_bn(&format!("{p}.conv_pw"), &format!("{p}.bn2"), 1, 1, false, Activation::None, None);
            } else {
                b.conv_bn(&format!("{p}.conv_pw"), &format!("{p}.bn1"), 1, 1, false, Activation::Relu6, None);
                b.conv_bn(&format!("{p}.conv_dw"), &format!("{p}.bn2"), 3, s, true, Activation::Relu6, None);
                // The residual rule needs the projection's width before building it.
                let cout =
                    file.get(&rename(&format!("{p}.conv_pwl.weight"))).and_then(|t| t.shape.first().copied());
                let residual = (s == 1 && cin.is_some() && cout == cin).then_some(block_in);
                b.conv_bn(
                    &format!("{p}.conv_pwl"),
                    &format!("{p}.bn3"),
                    1,
                    1,
                    false,
                    Activation::None,
                    residual,
                );
            }
        }
    }
    b.conv_bn("conv_head", "bn2", 1, 1, false, Activation::Relu6, None);
    let features = b.c;
    let pooled = b.g.push("global_pool", Op::GlobalAvgPool(GlobalAvgPool), vec![b.x]);
    (pooled, features)
}

/// [`trunk`] on image value `x` of `g`, with a fresh builder: returns the reader, the graph,
/// the pooled value and the feature count.
pub(crate) fn trunk_on<'f>(
    r: WeightReader<'f>,
    g: Graph,
    x: ValueId,
    isa: Isa,
    file: &WeightFile,
    rename: &dyn Fn(&str) -> String,
) -> (WeightReader<'f>, Graph, ValueId, Option<usize>) {
    let mut b = Builder { r, g, isa, x, c: Some(3) };
    let (pooled, features) = trunk(&mut b, file, rename);
    (b.r, b.g, pooled, features)
}

#[cfg(test)]
mod tests {
    use super::torchvision_name;

    #[test]
    fn torchvision_alias_table_matches_appendix_a() {
        let cases = [
            ("conv_stem.weight", "features.0.0.weight"),
            ("bn1.running_var", "features.0.1.running_var"),
            ("blocks.0.0.conv_dw.weight", "features.1.conv.0.0.weight"),
            ("blocks.0.0.bn1.bias", "features.1.conv.0.1.bias"),
            ("blocks.0.0.conv_pw.weight", "features.1.conv.1.weight"),
            ("blocks.0.0.bn2.weight", "features.1.conv.2.weight"),
            ("blocks.1.0.conv_pw.weight", "features.2.conv.0.0.weight"),
            ("blocks.1.1.bn3.running_mean", "features.3.conv.3.running_mean"),
            ("blocks.3.3.conv_dw.weight", "features.10.conv.1.0.weight"),
            ("blocks.6.0.conv_pwl.weight", "features.17.conv.2.weight"),
            ("conv_head.weight", "features.18.0.weight"),
            ("bn2.bias", "features.18.1.bias"),
            ("classifier.weight", "classifier.1.weight"),
        ];
        for (timm, tv) in cases {
            assert_eq!(torchvision_name(timm), tv, "{timm}");
        }
    }
}
