//! Reference int8 convolution: plain loops.

use super::{PackedQConv, QConvVariant};
use crate::f32::conv::ConvShape;
use crate::quant::Requant;
use crate::Isa;
use std::ops::Range;

/// The reference: one output channel at a time, `acc += (x − zp_in) · w` over the in-bounds
/// taps in `(ky, kx, ci)` order.
pub(super) const VARIANT: QConvVariant =
    QConvVariant { name: "i8_conv_c1_scalar", isa: Isa::Scalar, lanes: 1, kgroup: 1, run: qconv };

/// Reference; see [`super::qconv`] (which checks the arguments). Works on any variant's
/// packed layout.
#[allow(clippy::too_many_arguments)] // the TFLite op's inputs
pub fn qconv(
    s: &ConvShape,
    input: &[i8],
    zp_in: i32,
    w: &PackedQConv,
    bias: &[i32],
    requant: &Requant,
    out: &mut [i8],
    rows: Range<usize>,
) {
    let cin = s.cin;
    for (ri, oy) in rows.enumerate() {
        for ox in 0..s.ow {
            for co in 0..s.cout {
                let mut acc = bias[co];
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
                        let px = (iy as usize * s.w + ix as usize) * cin;
                        for ci in 0..cin {
                            let x = input[px + ci] as i32 - zp_in;
                            let wt = w.weight(co, (ky * s.kw + kx) * cin + ci) as i32;
                            acc = acc.wrapping_add(x.wrapping_mul(wt));
                        }
                    }
                }
                out[(ri * s.ow + ox) * s.cout + co] = requant.apply(acc, co) as i8;
            }
        }
    }
}
