//! Conversions at the API edge: channels-first tensors to the engine's layouts and back.

use super::parallel::{for_images, for_rows};
use crate::shape::{Layout, Shape};
use std::ops::Range;

/// Index of the first NaN or infinity in `x`. Blocks of 64 are tested branch-free (the
/// compiler vectorises the OR of exponent tests); only a block that has one is searched.
pub(crate) fn first_non_finite(x: &[f32]) -> Option<usize> {
    const EXP: u32 = 0x7f80_0000;
    for (b, c) in x.chunks(64).enumerate() {
        let bad = c.iter().fold(0u32, |a, v| a | u32::from(v.to_bits() & EXP == EXP));
        if bad != 0 {
            return c.iter().position(|v| !v.is_finite()).map(|i| b * 64 + i);
        }
    }
    None
}

/// The images (or clip frames) of an engine shape, as a batch of `[h, w, c]` images.
pub(crate) fn as_images(s: Shape) -> Shape {
    match s.layout() {
        Layout::Nthwc => Shape::nhwc(s.n() * s.t(), s.h(), s.w(), s.c()),
        _ => s,
    }
}

/// The API-edge tensor `src` (channels-first for images and clips) into the engine layout
/// of `s`, in parallel over image rows.
pub(crate) fn to_engine(
    isa: stairnet_ops::Isa,
    src: &[f32],
    s: Shape,
    dst: &mut [f32],
    pool: Option<&rayon::ThreadPool>,
    threads: usize,
) {
    match s.layout() {
        Layout::Nhwc | Layout::Nthwc => {
            let im = as_images(s);
            for_rows(pool, threads, 1, im.n() * im.h(), im.w() * im.c(), 1, dst, |rows, o| {
                nchw_to_nhwc_rows(isa, src, im, rows, o)
            });
        }
        Layout::Ntc | Layout::Nc => dst[..s.numel()].copy_from_slice(&src[..s.numel()]),
    }
}

/// The engine value `src` of shape `s` into its API-edge form (channels-first images).
pub(crate) fn to_api(src: &[f32], s: Shape, dst: &mut [f32]) {
    match s.layout() {
        Layout::Nhwc | Layout::Nthwc => nhwc_to_nchw(src, as_images(s), dst),
        Layout::Ntc | Layout::Nc => dst[..s.numel()].copy_from_slice(&src[..s.numel()]),
    }
}

/// Image rows `rows` (image-major, `s.h` per image) of the NCHW `src` into `dst`, which holds
/// exactly those rows in NHWC.
pub(crate) fn nchw_to_nhwc_rows(
    isa: stairnet_ops::Isa,
    src: &[f32],
    s: Shape,
    rows: Range<usize>,
    dst: &mut [f32],
) {
    let (h, w, c) = (s.h(), s.w(), s.c());
    let hw = h * w;
    let row_len = w * c;
    for_images(rows, h, |b, r, off| {
        let img = &src[b * c * hw..(b + 1) * c * hw];
        let out = &mut dst[off * row_len..(off + r.len()) * row_len];
        let px = r.start * w..r.end * w;
        if c == 3 {
            // RGB: one pass writing whole pixels.
            let (red, rest) = img.split_at(hw);
            let (green, blue) = rest.split_at(hw);
            let (red, green, blue) = (&red[px.clone()], &green[px.clone()], &blue[px]);
            stairnet_ops::f32::layout::rgb_planes_to_pixels_isa(isa, red, green, blue, out);
            return;
        }
        for ch in 0..c {
            let plane = &img[ch * hw + px.start..ch * hw + px.end];
            for (p, &v) in plane.iter().enumerate() {
                out[p * c + ch] = v;
            }
        }
    });
}

fn nhwc_to_nchw(src: &[f32], s: Shape, dst: &mut [f32]) {
    let (hw, c) = (s.h() * s.w(), s.c());
    for b in 0..s.n() {
        for p in 0..hw {
            for ch in 0..c {
                dst[(b * c + ch) * hw + p] = src[(b * hw + p) * c + ch];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::first_non_finite;

    #[test]
    fn first_non_finite_finds_the_first_bad_value() {
        let mut x = vec![1.5f32; 300];
        assert_eq!(first_non_finite(&x), None);
        assert_eq!(first_non_finite(&[]), None);
        x[0] = f32::MAX;
        x[1] = -f32::MAX;
        x[2] = f32::MIN_POSITIVE / 4.0;
        assert_eq!(first_non_finite(&x), None);
        for (i, bad) in [(299, f32::NAN), (200, f32::NEG_INFINITY), (64, f32::INFINITY), (63, -f32::NAN)] {
            x[i] = bad;
            assert_eq!(first_non_finite(&x), Some(i));
        }
    }
}
