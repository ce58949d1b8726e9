//! Reference depthwise convolution: plain loops.

use super::{DwShape, DwVariant, PackedDw};
use crate::{Activation, Isa};
use std::ops::Range;

/// The reference: one channel at a time, `acc += x * w` (unfused) over taps in order.
pub(super) const VARIANT: DwVariant =
    DwVariant { name: "f32_dwconv_c1_scalar", isa: Isa::Scalar, lanes: 1, run: dwconv };

/// Reference: `act.apply(acc + bias) * scale[ch]`; see [`super::dwconv`].
#[allow(clippy::too_many_arguments)] // the DwFn signature
pub fn dwconv(
    s: &DwShape,
    input: &[f32],
    w: &PackedDw,
    bias: &[f32],
    act: Activation,
    scale: Option<&[f32]>,
    out: &mut [f32],
    rows: Range<usize>,
) {
    let c = s.c;
    for (ri, oy) in rows.enumerate() {
        for ox in 0..s.ow {
            for ch in 0..c {
                let mut acc = 0.0f32;
                for ky in 0..s.kh {
                    let iy = (oy * s.sh + ky) as isize - s.pad.top as isize;
                    if iy < 0 || iy >= s.h as isize {
                        continue;
                    }
                    for kx in 0..s.kw {
                        let ix = (ox * s.sw + kx) as isize - s.pad.left as isize;
                        if ix < 0 || ix >= s.w as isize {
                            continue;
                        }
                        let x = input[(iy as usize * s.w + ix as usize) * c + ch];
                        acc += x * w.data[(ky * s.kw + kx) * c + ch];
                    }
                }
                let y = act.apply(acc + bias[ch]);
                out[(ri * s.ow + ox) * c + ch] = match scale {
                    Some(m) => y * m[ch],
                    None => y,
                };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::*;
    use crate::{Activation, Isa, Pad4};

    #[test]
    fn box_filter_with_padding() {
        // 3x3 single-channel input 1..9, 3x3 ones filter, pad 1, stride 2 -> 2x2 output.
        let input: Vec<f32> = (1..=9).map(|v| v as f32).collect();
        let w = PackedDw::pack(Isa::Scalar, 1, 3, 3, &[1.0; 9]);
        let s = DwShape { h: 3, w: 3, c: 1, kh: 3, kw: 3, sh: 2, sw: 2, pad: Pad4::same(1), oh: 2, ow: 2 };
        let mut out = [0.0; 4];
        dwconv(&s, &input, &w, &[0.0], Activation::None, None, &mut out, 0..2);
        // top-left: 1+2+4+5; top-right: 2+3+5+6; bottom-left: 4+5+7+8; bottom-right: 5+6+8+9
        assert_eq!(out, [12.0, 16.0, 24.0, 28.0]);
    }

    #[test]
    fn two_channels_row_range_and_asymmetric_pad() {
        // 2x2 input, 2 channels; TF SAME stride 2 on even input pads (0, 1).
        let input = [1.0, 10.0, 2.0, 20.0, 3.0, 30.0, 4.0, 40.0];
        let mut wt = vec![0.0; 18];
        wt[4] = 1.0; // channel 0: centre tap only
        wt[9] = 1.0; // channel 1: top-left tap only
        let w = PackedDw::pack(Isa::Scalar, 2, 3, 3, &wt);
        let pad = Pad4 { top: 0, bottom: 1, left: 0, right: 1 };
        let s = DwShape { h: 2, w: 2, c: 2, kh: 3, kw: 3, sh: 2, sw: 2, pad, oh: 1, ow: 1 };
        let mut out = [0.0; 2];
        dwconv(&s, &input, &w, &[0.5, 0.0], Activation::Relu6, None, &mut out, 0..1);
        // ch0 centre = input(1,1) = 4 -> 4.5; ch1 top-left = input(0,0) = 10 -> clamp 6.
        assert_eq!(out, [4.5, 6.0]);
    }
}
