//! MobileViT v1 (Mehta & Rastegari 2022) XXS / XS / S as timm `mobilevit_*` saves it.
//!
//! The topology is fixed (stage block counts, strides, transformer depths 2/4/3, 4 heads,
//! 2x2 patches); channel widths, transformer widths and the class count are read from the
//! weight shapes, so the three variants share this builder. SiLU everywhere except the
//! projections; batch norm eps from metadata `bn_eps` (default 1e-5), layer norm eps from
//! `ln_eps` (default 1e-5). Maps of odd size before a MobileViT block (7x7 at a 224 input)
//! are resized bilinearly to the next even size and back, as timm does.

use stairnet_engine::graph::{
    Attention, Concat, Conv, Dense, Fold2x2, GlobalAvgPool, Graph, LayerNorm, Op, PadSpec, Resize, ResizeTo,
    Unfold2x2, ValueId,
};
use stairnet_engine::image_input::Normalization;
use stairnet_engine::weight_file::WeightFile;
use stairnet_engine::weights::WeightReader;
use stairnet_engine::{Error, Model, ModelInfo};
use stairnet_ops::f32::gemm::PackedB;
use stairnet_ops::{Activation, Isa, Pad4};

/// Heads of every attention layer.
pub const HEADS: usize = 4;
/// Transformer layers of the MobileViT blocks of stages 2, 3 and 4.
pub const DEPTHS: [usize; 3] = [2, 4, 3];
/// Inverted-residual blocks per stage (stages 2-4 add one MobileViT block after theirs).
pub const IR_BLOCKS: [usize; 5] = [1, 3, 1, 1, 1];

struct Builder<'f> {
    r: WeightReader<'f>,
    g: Graph,
    isa: Isa,
    x: ValueId,
    /// Channels of `x`; `None` after an unusable tensor (reading continues to report all).
    c: Option<usize>,
    ln_eps: f32,
}

/// How a convolution ends.
#[derive(Clone, Copy, PartialEq)]
enum End {
    Silu,
    Linear,
}

impl Builder<'_> {
    /// `{p}.conv.weight` + `{p}.bn` (timm `ConvNormAct`), k x k, stride s.
    fn conv_bn(&mut self, p: &str, k: usize, s: usize, depthwise: bool, end: End, residual: Option<ValueId>) {
        let cin = self.c;
        let expected =
            if depthwise { [cin, Some(1), Some(k), Some(k)] } else { [None, cin, Some(k), Some(k)] };
        let wname = format!("{p}.conv.weight");
        let w = self.r.tensor(&wname, &expected);
        let claimed = self.r.shape_of(&wname).filter(|s| s.len() == 4).map(|s| s[0]);
        let co = w.as_ref().map(|(_, s)| s[0]).or(if depthwise { cin } else { claimed });
        let bn = self.r.batch_norm(&format!("{p}.bn"), co);
        self.c = co;
        let (Some((mut w, shape)), Some(bn), Some(cin)) = (w, bn, cin) else { return };
        let cout = shape[0];
        let bias = bn.fold_into(&mut w, None);
        let groups = if depthwise { cin } else { 1 };
        let pad = PadSpec::Explicit(Pad4::same(k / 2));
        let mut conv =
            Conv::new(self.isa, &w, cout, cin, (k, k), (s, s), pad, groups, bias, Activation::None);
        if end == End::Silu {
            conv = conv.with_silu();
        }
        let mut inputs = vec![self.x];
        inputs.extend(residual);
        self.x = self.g.push(p, Op::Conv(conv), inputs);
    }

    /// A 1x1 convolution or Linear layer `{name}.weight` (`[out, in]` or `[out, in, 1, 1]`)
    /// with optional `{name}.bias`, over pixels or tokens.
    fn linear(&mut self, name: &str, conv_layout: bool, bias: bool, end: End, residual: Option<ValueId>) {
        let cin = self.c;
        let wname = format!("{name}.weight");
        let w = if conv_layout {
            self.r.tensor(&wname, &[None, cin, Some(1), Some(1)])
        } else {
            self.r.tensor(&wname, &[None, cin])
        };
        let co = w.as_ref().map(|(_, s)| s[0]).or(self.r.shape_of(&wname).and_then(|s| s.first().copied()));
        let b = if bias {
            self.r.tensor(&format!("{name}.bias"), &[co]).map(|t| t.0)
        } else {
            co.map(|c| vec![0.0; c])
        };
        self.c = co;
        let (Some((w, shape)), Some(b), Some(cin)) = (w, b, cin) else { return };
        let pad = PadSpec::Explicit(Pad4::default());
        let mut conv = Conv::new(self.isa, &w, shape[0], cin, (1, 1), (1, 1), pad, 1, b, Activation::None);
        if end == End::Silu {
            conv = conv.with_silu();
        }
        let mut inputs = vec![self.x];
        inputs.extend(residual);
        self.x = self.g.push(name, Op::Conv(conv), inputs);
    }

    fn layer_norm(&mut self, name: &str) {
        let c = self.c;
        let gamma = self.r.tensor(&format!("{name}.weight"), &[c]);
        let beta = self.r.tensor(&format!("{name}.bias"), &[c]);
        let (Some((gamma, _)), Some((beta, _))) = (gamma, beta) else { return };
        self.x = self.g.push(name, Op::LayerNorm(LayerNorm { gamma, beta, eps: self.ln_eps }), vec![self.x]);
    }

    fn push(&mut self, name: &str, op: Op, inputs: Vec<ValueId>) {
        if self.r.ok() {
            self.x = self.g.push(name, op, inputs);
        }
    }

    /// One inverted-residual block `p` (`conv1_1x1` → `conv2_kxk` → `conv3_1x1`).
    fn ir_block(&mut self, p: &str, stride: usize) {
        let (block_in, cin) = (self.x, self.c);
        self.conv_bn(&format!("{p}.conv1_1x1"), 1, 1, false, End::Silu, None);
        self.conv_bn(&format!("{p}.conv2_kxk"), 3, stride, true, End::Silu, None);
        let cout = self.r.shape_of(&format!("{p}.conv3_1x1.conv.weight")).and_then(|s| s.first().copied());
        let residual = (stride == 1 && cin.is_some() && cout == cin).then_some(block_in);
        self.conv_bn(&format!("{p}.conv3_1x1"), 1, 1, false, End::Linear, residual);
    }

    /// One MobileViT block `p` with `depth` transformer layers.
    fn mobilevit_block(&mut self, p: &str, depth: usize) {
        let (block_in, c_in) = (self.x, self.c);
        self.conv_bn(&format!("{p}.conv_kxk"), 3, 1, false, End::Silu, None);
        self.linear(&format!("{p}.conv_1x1"), true, false, End::Linear, None);
        let map = self.x;
        self.push(&format!("{p}.resize_even"), Op::Resize(Resize(ResizeTo::EvenCeil)), vec![map]);
        let even = self.x;
        self.push(&format!("{p}.unfold"), Op::Unfold2x2(Unfold2x2), vec![even]);
        for l in 0..depth {
            let t = format!("{p}.transformer.{l}");
            let t0 = self.x;
            self.layer_norm(&format!("{t}.norm1"));
            let d = self.c;
            self.linear(&format!("{t}.attn.qkv"), false, true, End::Linear, None);
            self.push(&format!("{t}.attn"), Op::Attention(Attention { heads: HEADS }), vec![self.x]);
            self.c = d;
            self.linear(&format!("{t}.attn.proj"), false, true, End::Linear, Some(t0));
            let t1 = self.x;
            self.layer_norm(&format!("{t}.norm2"));
            self.linear(&format!("{t}.mlp.fc1"), false, true, End::Silu, None);
            // The layer's output carries the layer's name, so references can be compared.
            let fc2 = format!("{t}.mlp.fc2");
            self.linear(&fc2, false, true, End::Linear, Some(t1));
            if self.r.ok() {
                if let Some(node) = self.g.nodes.last_mut() {
                    node.name = t.clone();
                }
            }
        }
        self.layer_norm(&format!("{p}.norm"));
        self.push(&format!("{p}.fold"), Op::Fold2x2(Fold2x2 { like: even }), vec![self.x]);
        self.push(&format!("{p}.resize_back"), Op::Resize(Resize(ResizeTo::Like(map))), vec![self.x]);
        self.conv_bn(&format!("{p}.conv_proj"), 1, 1, false, End::Silu, None);
        let proj_c = self.c;
        self.push(&format!("{p}.concat"), Op::Concat(Concat), vec![block_in, self.x]);
        self.c = c_in.zip(proj_c).map(|(a, b)| a + b);
        self.conv_bn(&format!("{p}.conv_fusion"), 3, 1, false, End::Silu, None);
    }
}

/// Builds MobileViT named `arch` (`mobilevit_xxs`, `mobilevit_xs`, `mobilevit_s`) from `file`.
pub fn build(file: &WeightFile, arch: &str, isa: Isa) -> Result<Model, Error> {
    let r = WeightReader::new(file, arch, |n: &str| n.to_string())?;
    let bn_eps = r.bn_eps();
    let (mut r, mut g, pooled, features) = trunk_on(r, Graph::new(3), Graph::INPUT, isa, file)?;
    let w = r.tensor("head.fc.weight", &[None, features]);
    let classes =
        w.as_ref().map(|(_, s)| s[0]).or(r.shape_of("head.fc.weight").and_then(|s| s.first().copied()));
    let bias = r.tensor("head.fc.bias", &[classes]);
    let usage = r.finish()?;
    let (Some((w, shape)), Some((bias, _))) = (w, bias) else {
        return Err(Error::InvalidConfig { key: "head.fc".into(), reason: "unusable head".into() });
    };
    let (m, k) = (shape[0], shape[1]);
    let dense =
        Dense { k, m, weights: PackedB::pack_nk(isa, m, k, &w), bias, act: Activation::None, hybrid: None };
    g.push("head.fc", Op::Dense(dense), vec![pooled]);

    let classes = crate::class_names(file, m)?;
    let normalization = match file.metadata().get("preprocess") {
        None => Normalization::ZeroOne,
        Some(s) => Normalization::from_name(s).ok_or_else(|| Error::InvalidConfig {
            key: "preprocess".into(),
            reason: format!("unknown preprocessing {s:?} (imagenet, keras, zero_one)"),
        })?,
    };
    let info = ModelInfo {
        arch: arch.to_string(),
        classes,
        default_input: (256, 256),
        normalization,
        params: usage.params,
        bn_running_stats: usage.bn_running_stats,
        file_weight_bytes: usage.file_bytes,
        bn_eps,
    };
    Ok(Model::new(g, info, isa))
}

/// Layer-norm epsilon from metadata `ln_eps` (default 1e-5).
fn ln_eps(file: &WeightFile) -> Result<f32, Error> {
    match file.metadata().get("ln_eps") {
        None => Ok(1e-5),
        Some(s) => match s.trim().parse::<f32>() {
            Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
            _ => Err(Error::InvalidConfig {
                key: "ln_eps".into(),
                reason: format!("{s:?} is not a positive finite number"),
            }),
        },
    }
}

/// Emits the MobileViT trunk on image value `x` of `g` (stem to `final_conv`, then global
/// pooling) reading canonical names through `r`. Returns the reader, the graph, the pooled
/// value (`[n, features]`) and the feature count (`None` if unusable).
pub(crate) fn trunk_on<'f>(
    r: WeightReader<'f>,
    g: Graph,
    x: ValueId,
    isa: Isa,
    file: &WeightFile,
) -> Result<(WeightReader<'f>, Graph, ValueId, Option<usize>), Error> {
    let ln_eps = ln_eps(file)?;
    let mut b = Builder { r, g, isa, x, c: Some(3), ln_eps };
    b.conv_bn("stem", 3, 2, false, End::Silu, None);
    for (s, &blocks) in IR_BLOCKS.iter().enumerate() {
        for j in 0..blocks {
            let stride = if j == 0 && s > 0 { 2 } else { 1 };
            b.ir_block(&format!("stages.{s}.{j}"), stride);
        }
        if s >= 2 {
            b.mobilevit_block(&format!("stages.{s}.1"), DEPTHS[s - 2]);
        }
    }
    b.conv_bn("final_conv", 1, 1, false, End::Silu, None);
    let features = b.c;
    let pooled = b.g.push("global_pool", Op::GlobalAvgPool(GlobalAvgPool), vec![b.x]);
    Ok((b.r, b.g, pooled, features))
}
