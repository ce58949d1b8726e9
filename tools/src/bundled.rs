//! The reference fixtures the default job and `quant-report` need, compiled into the binary
//! so that an installed `stairnet` runs without the source tree (5.6 MB in all).

/// Name of the fixture the default job runs.
pub const DEMO_CASE: &str = "mnv2_timm_w100_224_f16";

/// timm `mobilenetv2_100`, F16 weights (`tests/fixtures/mnv2_timm_w100_224_f16`).
pub const MNV2_WEIGHTS: &[u8] =
    include_bytes!("../../tests/fixtures/mnv2_timm_w100_224_f16/weights.safetensors");

/// Its input (`input`, 1x3x224x224) and PyTorch logits (`output`).
pub const MNV2_IO: &[u8] = include_bytes!("../../tests/fixtures/mnv2_timm_w100_224_f16/io.safetensors");

/// timm `mobilenetv1_025`, F16 weights (`tests/fixtures/mnv1_timm_w025_96_f16`).
pub const MNV1_WEIGHTS: &[u8] =
    include_bytes!("../../tests/fixtures/mnv1_timm_w025_96_f16/weights.safetensors");
