//! Dense (or grouped) 2-D convolution, NHWC, for the layers that are neither pointwise
//! nor depthwise (the 3-channel stem, MobileViT's 3x3 convolutions).

use crate::{Activation, Isa, Pad4};
use std::ops::Range;

pub mod scalar;

/// Geometry of one grouped convolution over one image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvShape {
    /// Input rows.
    pub h: usize,
    /// Input columns.
    pub w: usize,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Groups (`cin` and `cout` are multiples of it).
    pub groups: usize,
    /// Kernel rows.
    pub kh: usize,
    /// Kernel columns.
    pub kw: usize,
    /// Vertical stride.
    pub sh: usize,
    /// Horizontal stride.
    pub sw: usize,
    /// Zero padding.
    pub pad: Pad4,
    /// Output rows.
    pub oh: usize,
    /// Output columns.
    pub ow: usize,
}

/// Convolution weights packed as `data[((ky * kw + kx) * cin_g + ci) * cout + co]`
/// (tap, input channel within the group, output channel).
#[derive(Clone, Debug)]
pub struct PackedConv {
    /// Output channels.
    pub cout: usize,
    /// Input channels per group.
    pub cin_g: usize,
    /// Kernel rows.
    pub kh: usize,
    /// Kernel columns.
    pub kw: usize,
    /// The variant this buffer was packed for.
    pub isa: Isa,
    /// Packed values.
    pub data: Vec<f32>,
}

impl PackedConv {
    /// Packs PyTorch `[cout, cin_g, kh, kw]` weights.
    ///
    /// # Panics
    /// If `w.len() != cout * cin_g * kh * kw` (a planner bug).
    pub fn pack(isa: Isa, cout: usize, cin_g: usize, kh: usize, kw: usize, w: &[f32]) -> PackedConv {
        assert_eq!(w.len(), cout * cin_g * kh * kw, "PackedConv::pack: wrong length");
        let _ = isa;
        let mut data = vec![0.0f32; w.len()];
        for co in 0..cout {
            for ci in 0..cin_g {
                for t in 0..kh * kw {
                    data[(t * cin_g + ci) * cout + co] = w[(co * cin_g + ci) * kh * kw + t];
                }
            }
        }
        PackedConv { cout, cin_g, kh, kw, isa: Isa::Scalar, data }
    }
}

/// Computes output rows `rows` of `act(conv(input) + bias)` into `out`
/// (`rows.len() * ow * cout` values); `input` is one NHWC image.
///
/// # Panics
/// On inconsistent lengths (planner bugs).
pub fn conv2d(
    s: &ConvShape,
    input: &[f32],
    w: &PackedConv,
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
    rows: Range<usize>,
) {
    assert!(
        s.groups > 0 && s.cin.is_multiple_of(s.groups) && s.cout.is_multiple_of(s.groups),
        "conv2d: bad groups"
    );
    assert!(input.len() >= s.h * s.w * s.cin, "conv2d: input too short");
    assert!(
        w.cout == s.cout && w.cin_g == s.cin / s.groups && w.kh == s.kh && w.kw == s.kw,
        "conv2d: weights do not match shape"
    );
    assert!(bias.len() >= s.cout, "conv2d: bias too short");
    assert!(rows.end <= s.oh && out.len() >= rows.len() * s.ow * s.cout, "conv2d: out too short");
    scalar::conv2d(s, input, w, bias, act, out, rows)
}
