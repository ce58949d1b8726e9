//! Reference int8 depthwise convolution: plain loops.

use super::{PackedQDw, QDwVariant};
use crate::f32::dwconv::DwShape;
use crate::quant::Requant;
use crate::Isa;
use std::ops::Range;

/// The reference: one channel at a time, `acc += (x − zp_in) · w` over the in-bounds taps.
pub(super) const VARIANT: QDwVariant =
    QDwVariant { name: "i8_dwconv_c1_scalar", isa: Isa::Scalar, lanes: 1, rgroup: 1, run: qdwconv };

/// Reference; see [`super::qdwconv`] (which checks the arguments; this function indexes
/// slices and panics on the same inconsistencies). Works on any variant's packed layout.
#[allow(clippy::too_many_arguments)] // the TFLite op's inputs
pub fn qdwconv(
    s: &DwShape,
    input: &[i8],
    zp_in: i32,
    w: &PackedQDw,
    bias: &[i32],
    requant: &Requant,
    out: &mut [i8],
    rows: Range<usize>,
) {
    let c = s.c;
    for (ri, oy) in rows.enumerate() {
        for ox in 0..s.ow {
            for ch in 0..c {
                let mut acc = bias[ch];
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
                        let x = input[(iy as usize * s.w + ix as usize) * c + ch] as i32 - zp_in;
                        acc = acc.wrapping_add(x.wrapping_mul(w.weight(ch, ky, kx) as i32));
                    }
                }
                out[(ri * s.ow + ox) * c + ch] = requant.apply(acc, ch) as i8;
            }
        }
    }
}
