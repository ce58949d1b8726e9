//! Depthwise 2-D convolution, NHWC: each channel convolved with its own `kh x kw` filter.

use crate::{Activation, Isa, Pad4};
use std::ops::Range;

pub mod scalar;

/// Geometry of one depthwise convolution over one image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DwShape {
    /// Input rows.
    pub h: usize,
    /// Input columns.
    pub w: usize,
    /// Channels (input = output).
    pub c: usize,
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

/// Depthwise weights packed tap-major: `data[(ky * kw + kx) * c + ch]`.
#[derive(Clone, Debug)]
pub struct PackedDw {
    /// Channels.
    pub c: usize,
    /// Kernel rows.
    pub kh: usize,
    /// Kernel columns.
    pub kw: usize,
    /// The variant this buffer was packed for.
    pub isa: Isa,
    /// Packed values.
    pub data: Vec<f32>,
}

impl PackedDw {
    /// Packs PyTorch `[c, 1, kh, kw]` weights (`w[(ch * kh + ky) * kw + kx]`).
    ///
    /// # Panics
    /// If `w.len() != c * kh * kw` (a planner bug).
    pub fn pack(isa: Isa, c: usize, kh: usize, kw: usize, w: &[f32]) -> PackedDw {
        assert_eq!(w.len(), c * kh * kw, "PackedDw::pack: wrong length");
        let _ = isa;
        let mut data = vec![0.0f32; c * kh * kw];
        for ch in 0..c {
            for t in 0..kh * kw {
                data[t * c + ch] = w[ch * kh * kw + t];
            }
        }
        PackedDw { c, kh, kw, isa: Isa::Scalar, data }
    }
}

/// Computes output rows `rows` of `act(dwconv(input) + bias)` into `out`.
///
/// `input` is one NHWC image `h x w x c`; `out` holds exactly the requested rows
/// (`rows.len() * ow * c` values).
///
/// # Panics
/// On inconsistent lengths (planner bugs).
pub fn dwconv(
    s: &DwShape,
    input: &[f32],
    w: &PackedDw,
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
    rows: Range<usize>,
) {
    assert!(input.len() >= s.h * s.w * s.c, "dwconv: input too short");
    assert!(w.c == s.c && w.kh == s.kh && w.kw == s.kw, "dwconv: weights do not match shape");
    assert!(bias.len() >= s.c, "dwconv: bias too short");
    assert!(rows.end <= s.oh && out.len() >= rows.len() * s.ow * s.c, "dwconv: out too short");
    scalar::dwconv(s, input, w, bias, act, out, rows)
}
