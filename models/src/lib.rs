//! stairnet architectures: graph builders that turn a weight file into a [`Model`].
#![warn(missing_docs)]

pub mod mobilenetv1;
pub mod mobilenetv2;
pub mod mobilevit;
pub mod temporal;

use stairnet_engine::quant::QFormat;
use stairnet_engine::weight_file::WeightFile;
use stairnet_engine::{Error, Model};
use stairnet_ops::Isa;
use std::path::Path;

/// Options for building a model.
#[derive(Clone, Copy, Debug)]
pub struct BuildOptions {
    /// Instruction set to pack weights for (capped at what the CPU supports).
    pub isa: Isa,
    /// Keep the folded f32 layers in [`Model::source_layers`] (what `quantize` needs).
    pub record_layers: bool,
}

impl Default for BuildOptions {
    fn default() -> Self {
        BuildOptions { isa: Isa::detect(), record_layers: false }
    }
}

/// Architectures this build knows, by the names `--arch` takes.
///
/// The timm `mobilenetv2_0xx` widths share one topology; widths are read from the weights.
pub const ARCHITECTURES: &[&str] = &[
    "mobilenetv2_100",
    "mobilenetv2_035",
    "mobilenetv2_050",
    "mobilenetv2_075",
    "mobilenetv2_140",
    "mobilenet_v2",
    "mobilenetv1_025",
    "mobilevit_xxs",
    "mobilevit_xs",
    "mobilevit_s",
    "mobilenetv2_100_lstm",
    "mobilevit_xxs_lstm",
];

/// The architecture to use: `arch` if given, else the file's `arch` metadata.
pub fn resolve_arch<'a>(arch: Option<&'a str>, file: &'a WeightFile) -> Result<&'a str, Error> {
    match arch {
        Some(a) => Ok(a),
        None => file
            .metadata()
            .get("arch")
            .or_else(|| file.metadata().get("stairnet.arch"))
            .map(|s| s.as_str())
            .ok_or(Error::MissingArch),
    }
}

/// Builds `arch` (or the file's `arch` metadata) from a weight file.
pub fn build(arch: Option<&str>, file: &WeightFile, opts: &BuildOptions) -> Result<Model, Error> {
    let name = resolve_arch(arch, file)?;
    let isa = opts.isa.intersect(Isa::detect());
    let format = QFormat::of_file(file)?;
    let known = ARCHITECTURES.contains(&name);
    if known && format.is_some() && !CONV_ARCHS.contains(&name) && format != Some(QFormat::F16) {
        return Err(Error::InvalidConfig {
            key: "stairnet.format".into(),
            reason: format!(
                "{name:?} has no {} kernels (integer formats cover MobileNetV1/V2)",
                format.map_or("", |f| f.name())
            ),
        });
    }
    check_variant(name, file)?;
    build_float(name, file, isa, opts)?.with_format(file, format)
}

/// Architectures whose layers are all convolutions, pooling and linear layers (the ones the
/// integer formats cover).
pub const CONV_ARCHS: &[&str] = &[
    "mobilenetv2_100",
    "mobilenetv2_035",
    "mobilenetv2_050",
    "mobilenetv2_075",
    "mobilenetv2_140",
    "mobilenet_v2",
    "mobilenetv1_025",
];

/// Named variants of one family: (name, output channels of `tensor`, what the name means).
struct Variants {
    tensor: &'static str,
    names: &'static [(&'static str, usize, &'static str)],
}

/// timm MobileNetV2 widths, told apart by the last block's projection (320 x width, rounded
/// as timm rounds channels).
const MOBILENETV2_WIDTHS: Variants = Variants {
    tensor: "blocks.6.0.conv_pwl.weight",
    names: &[
        ("mobilenetv2_035", 112, "width 0.35"),
        ("mobilenetv2_050", 160, "width 0.5"),
        ("mobilenetv2_075", 240, "width 0.75"),
        ("mobilenetv2_100", 320, "width 1.0"),
        ("mobilenetv2_140", 448, "width 1.4"),
    ],
};

/// timm MobileViT sizes, told apart by the final 1x1 convolution.
const MOBILEVIT_SIZES: Variants = Variants {
    tensor: "final_conv.conv.weight",
    names: &[
        ("mobilevit_xxs", 320, "size XXS"),
        ("mobilevit_xs", 384, "size XS"),
        ("mobilevit_s", 640, "size S"),
    ],
};

/// Checks that a named variant (`mobilenetv2_050`, `mobilevit_xs`, ...) matches the width
/// of the weights when the weights are another named variant of the same family. Widths
/// that are no named variant load under any name of the family; a missing tensor is left to
/// the builder, which reports every problem at once.
fn check_variant(name: &str, file: &WeightFile) -> Result<(), Error> {
    let family =
        [&MOBILENETV2_WIDTHS, &MOBILEVIT_SIZES].into_iter().find(|v| v.names.iter().any(|n| n.0 == name));
    let Some(v) = family else { return Ok(()) };
    let Some(found) = file.get(v.tensor).and_then(|t| t.shape.first().copied()) else { return Ok(()) };
    let Some(&(_, want, meaning)) = v.names.iter().find(|n| n.0 == name) else { return Ok(()) };
    match v.names.iter().find(|n| n.1 == found) {
        Some(&(other, _, found_meaning)) if found != want => Err(Error::InvalidConfig {
            key: "arch".into(),
            reason: format!(
                "{name} is {meaning} ({want} channels in {}), but the weights are {found_meaning} \
                 ({found} channels): they are {other}",
                v.tensor
            ),
        }),
        _ => Ok(()),
    }
}

fn build_float(name: &str, file: &WeightFile, isa: Isa, opts: &BuildOptions) -> Result<Model, Error> {
    match name {
        "mobilenetv2_100" | "mobilenetv2_035" | "mobilenetv2_050" | "mobilenetv2_075" | "mobilenetv2_140" => {
            mobilenetv2::build(file, name, mobilenetv2::Layout::Timm, isa, opts.record_layers)
        }
        "mobilenet_v2" => {
            mobilenetv2::build(file, name, mobilenetv2::Layout::Torchvision, isa, opts.record_layers)
        }
        "mobilenetv1_025" => mobilenetv1::build(file, name, isa, opts.record_layers),
        "mobilevit_xxs" | "mobilevit_xs" | "mobilevit_s" => mobilevit::build(file, name, isa),
        "mobilenetv2_100_lstm" => {
            temporal::build_lstm(file, name, temporal::Backbone::MobileNetV2, None, isa)
        }
        "mobilevit_xxs_lstm" => temporal::build_lstm(file, name, temporal::Backbone::MobileVit, None, isa),
        _ => Err(Error::UnknownArch { name: name.to_string(), known: ARCHITECTURES.to_vec() }),
    }
}

/// Reads a weight file and builds the model.
pub fn load(arch: Option<&str>, path: &Path, opts: &BuildOptions) -> Result<Model, Error> {
    let file = WeightFile::read(path)?;
    build(arch, &file, opts)
}

/// Class names from metadata `classes` (comma-separated), or the StairNet names for 4
/// classes, or `class0..` otherwise.
pub fn class_names(file: &WeightFile, count: usize) -> Result<Vec<String>, Error> {
    if let Some(s) = file.metadata().get("classes") {
        let names: Vec<String> = s.split(',').map(|n| n.trim().to_string()).collect();
        if names.len() != count || names.iter().any(|n| n.is_empty()) {
            return Err(Error::InvalidConfig {
                key: "classes".into(),
                reason: format!("{} names for a {count}-class head", names.len()),
            });
        }
        return Ok(names);
    }
    if count == 4 {
        return Ok(["LG", "LG-IS", "IS", "IS-LG"].iter().map(|s| s.to_string()).collect());
    }
    Ok((0..count).map(|i| format!("class{i}")).collect())
}
