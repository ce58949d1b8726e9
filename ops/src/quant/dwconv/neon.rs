//! aarch64 variant `i8_dwconv_c8_neon`: 8 channels per vector, one tap at a time.
//!
//! Per output pixel, the in-bounds tap window is computed once (padded taps are skipped, as in
//! the reference, so no zero-point correction is needed); per group of 8 channels and tap, the
//! input bytes are widened with the zero point subtracted (`ssubl`: `x − zp_in` in int16,
//! exact), the weights sign-extended (`sxtl`), and `smlal` / `smlal2` accumulate into two int32
//! vectors that start at the bias. Requantisation is [`Mq`] (bit-exact with
//! [`Requant::apply`]), clamped and narrowed to 8 bytes. A channel tail (fewer than 8 left)
//! loads through a zero-padded stack copy and stores only its channels.
//!
//! Pixel-outer, channel-inner: each output pixel's NHWC input window is read once per row of
//! the window, in order, and the weights (`kh · kw · c` bytes) stay in L1. Not measured on ARM
//! hardware (none available); correctness is checked under qemu.

use super::{PackedQDw, QDwVariant};
use crate::f32::dwconv::DwShape;
use crate::isa::Feature;
use crate::quant::vreq_neon::Mq;
use crate::quant::Requant;
use crate::Isa;
use std::arch::aarch64::*;
use std::ops::Range;

/// `i8_dwconv_c8_neon`: NEON, 8 channels per vector.
pub(super) const VARIANT: QDwVariant =
    QDwVariant { name: "i8_dwconv_c8_neon", isa: Isa::Wide.with(Feature::Neon), lanes: 8, rgroup: 1, run };

/// Per channel group: the bias and the requantisation of its low and high 4 channels.
struct Group {
    bias: [int32x4_t; 2],
    mq: [Mq; 2],
}

/// The `[lo, hi)` kernel taps along one axis whose input index `o · stride + t − pad` lies in
/// `[0, len)`.
fn taps(o: usize, stride: usize, pad: usize, k: usize, len: usize) -> (usize, usize) {
    let start = o * stride;
    let lo = pad.saturating_sub(start).min(k);
    let hi = (len + pad).saturating_sub(start).min(k);
    (lo, hi.max(lo))
}

/// See [`super::QDwFn`].
///
/// # Safety
/// The caller ([`super::qdwconv`]) checked the shape, slice lengths, parameter ranges and that
/// `w` holds this variant's layout; NEON is a baseline aarch64 feature.
#[allow(clippy::too_many_arguments)] // the QDwFn signature
unsafe fn run(
    s: &DwShape,
    input: &[i8],
    zp_in: i32,
    w: &PackedQDw,
    bias: &[i32],
    rq: &Requant,
    out: &mut [i8],
    rows: Range<usize>,
) {
    let c = s.c;
    let groups: Vec<Group> = (0..c.div_ceil(8))
        .map(|g| {
            let ch = |l: usize| (8 * g + l).min(c - 1);
            let b: [i32; 8] = std::array::from_fn(|l| if 8 * g + l < c { bias[8 * g + l] } else { 0 });
            // SAFETY: loads from a local array of 8 values.
            let bias = unsafe { [vld1q_s32(b.as_ptr()), vld1q_s32(b.as_ptr().add(4))] };
            let mq = std::array::from_fn(|h| {
                Mq::new(std::array::from_fn(|l| rq.channel(ch(4 * h + l))), rq.rounding)
            });
            Group { bias, mq }
        })
        .collect();
    let (ip, wp, op) = (input.as_ptr(), w.data.as_ptr(), out.as_mut_ptr());
    // SAFETY (whole loop nest): every input read is at an in-bounds pixel (iy < h, ix < w, by
    // `taps`) and covers channels ch0..ch0 + 8 <= c or goes through a stack copy of the c - ch0
    // remaining ones; weight reads are inside the packed layout (c rounded up to 8 channels,
    // checked by qdwconv); output writes are inside rows.len() * ow * c (checked by qdwconv).
    unsafe {
        let zp8 = vdup_n_s8(zp_in as i8);
        let zp_out = vdupq_n_s32(rq.zp_out);
        let (lo_q, hi_q) = (vdupq_n_s32(rq.act_min), vdupq_n_s32(rq.act_max));
        for (ri, oy) in rows.enumerate() {
            let (ky0, ky1) = taps(oy, s.sh, s.pad.top, s.kh, s.h);
            for ox in 0..s.ow {
                let (kx0, kx1) = taps(ox, s.sw, s.pad.left, s.kw, s.w);
                let o = op.add((ri * s.ow + ox) * c);
                for (g, grp) in groups.iter().enumerate() {
                    let ch0 = 8 * g;
                    let full = ch0 + 8 <= c;
                    let [mut lo, mut hi] = grp.bias;
                    for ky in ky0..ky1 {
                        let iy = oy * s.sh + ky - s.pad.top;
                        for kx in kx0..kx1 {
                            let ix = ox * s.sw + kx - s.pad.left;
                            let src = ip.add((iy * s.w + ix) * c + ch0);
                            let x = if full {
                                vld1_s8(src)
                            } else {
                                let mut buf = [0i8; 8];
                                std::ptr::copy_nonoverlapping(src, buf.as_mut_ptr(), c - ch0);
                                vld1_s8(buf.as_ptr())
                            };
                            let x16 = vsubl_s8(x, zp8);
                            let w16 = vmovl_s8(vld1_s8(wp.add(((g * s.kw + kx) * s.kh + ky) * 8)));
                            lo = vmlal_s16(lo, vget_low_s16(x16), vget_low_s16(w16));
                            hi = vmlal_high_s16(hi, x16, w16);
                        }
                    }
                    let ylo = vminq_s32(vmaxq_s32(vaddq_s32(grp.mq[0].apply(lo), zp_out), lo_q), hi_q);
                    let yhi = vminq_s32(vmaxq_s32(vaddq_s32(grp.mq[1].apply(hi), zp_out), lo_q), hi_q);
                    // Clamped to the int8 range, so the narrowing is exact.
                    let b = vmovn_s16(vcombine_s16(vmovn_s32(ylo), vmovn_s32(yhi)));
                    if full {
                        vst1_s8(o.add(ch0), b);
                    } else {
                        let mut buf = [0i8; 8];
                        vst1_s8(buf.as_mut_ptr(), b);
                        std::ptr::copy_nonoverlapping(buf.as_ptr(), o.add(ch0), c - ch0);
                    }
                }
            }
        }
    }
}
