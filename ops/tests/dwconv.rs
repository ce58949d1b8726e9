//! Every depthwise variant against the scalar reference, on shapes drawn around the channel
//! groups, all padding edges, both strides and row ranges that start mid-image.

mod common;

use common::{
    act_rounding, act_slope, act_tolerance, assert_detection_matches_cpu, assert_ran_all_supported, close,
    tolerance, Rng,
};
use proptest::prelude::*;
use stairnet_ops::f32::act::apply_inplace_isa;
use stairnet_ops::f32::dwconv::{dwconv, scalar, DwShape, PackedDw, VARIANTS};
use stairnet_ops::pad::conv_out_len;
use stairnet_ops::{Activation, Isa, Pad4};

#[derive(Clone, Debug)]
struct Case {
    s: DwShape,
    /// Requested output rows (`start..end` within `0..oh`).
    rows: (usize, usize),
    act: Activation,
    /// The per-channel multiplier.
    scale: bool,
    seed: u64,
}

fn check(c: &Case) -> Result<Vec<&'static str>, String> {
    let s = &c.s;
    let mut rng = Rng::new(c.seed);
    let input = rng.values(s.h * s.w * s.c);
    let wt = rng.values(s.c * s.kh * s.kw);
    let bias = rng.values(s.c);
    let mult = rng.values(s.c);
    let scale = c.scale.then_some(&mult[..]);
    let rows = c.rows.0..c.rows.1;
    let len = rows.len() * s.ow * s.c;
    let reference = PackedDw::pack(Isa::Scalar, s.c, s.kh, s.kw, &wt);
    let mut want = vec![f32::NAN; len];
    scalar::dwconv(s, &input, &reference, &bias, c.act, scale, &mut want, rows.clone());
    // The reference's activation inputs (for the activation's tolerance).
    let mut pre = vec![f32::NAN; len];
    scalar::dwconv(s, &input, &reference, &bias, Activation::None, None, &mut pre, rows.clone());
    let mut ran = Vec::new();
    for v in VARIANTS {
        let Some(pw) = PackedDw::pack_variant(v, s.c, s.kh, s.kw, &wt) else { continue };
        ran.push(v.name);
        let mut got = vec![f32::NAN; len + 7];
        dwconv(s, &input, &pw, &bias, c.act, scale, &mut got, rows.clone());
        if got[len..].iter().any(|x| !x.is_nan()) {
            return Err(format!("{}: wrote past the requested rows in {c:?}", v.name));
        }
        for (ri, oy) in rows.clone().enumerate() {
            for ox in 0..s.ow {
                for ch in 0..s.c {
                    // Sum of |x * w| over the in-bounds taps, plus |bias|.
                    let mut abs = bias[ch].abs() as f64;
                    let mut terms = 0;
                    for ky in 0..s.kh {
                        for kx in 0..s.kw {
                            let iy = (oy * s.sh + ky) as isize - s.pad.top as isize;
                            let ix = (ox * s.sw + kx) as isize - s.pad.left as isize;
                            if iy >= 0 && ix >= 0 && (iy as usize) < s.h && (ix as usize) < s.w {
                                let x = input[(iy as usize * s.w + ix as usize) * s.c + ch];
                                abs += (x * wt[ch * s.kh * s.kw + ky * s.kw + kx]).abs() as f64;
                                terms += 1;
                            }
                        }
                    }
                    let i = (ri * s.ow + ox) * s.c + ch;
                    // The sum's error through the activation's slope, plus the activation's own
                    // error (at the low end of the input's error bar), times the multiplier,
                    // plus its rounding.
                    let t = tolerance(terms, abs);
                    let at = act_tolerance(c.act, pre[i] - t as f32, c.act.apply(pre[i]))
                        + 2.0 * act_rounding(c.act, pre[i], c.act.apply(pre[i]));
                    let tol = if c.scale {
                        (act_slope(c.act) * t + at) * mult[ch].abs() as f64
                            + f32::EPSILON as f64 * want[i].abs() as f64
                    } else {
                        act_slope(c.act) * t + at
                    };
                    if !close(got[i], want[i], tol) {
                        return Err(format!(
                            "{}: (oy {oy}, ox {ox}, ch {ch}) got {} want {} tol {tol} in {c:?}",
                            v.name, got[i], want[i]
                        ));
                    }
                }
            }
        }
        // Any split of the rows must give the same bits as one call.
        let mut chunked = vec![f32::NAN; len];
        let mut r0 = rows.start;
        while r0 < rows.end {
            let r1 = r0 + 1 + rng.below(rows.end - r0);
            let at = (r0 - rows.start) * s.ow * s.c;
            dwconv(s, &input, &pw, &bias, c.act, scale, &mut chunked[at..], r0..r1);
            r0 = r1;
        }
        if got[..len].iter().zip(&chunked).any(|(x, y)| x.to_bits() != y.to_bits()) {
            return Err(format!("{}: row chunking changed the result of {c:?}", v.name));
        }
        // The fused activation and multiplier give the bits of the clamp stage fused, then a
        // separate activation pass at the variant's level, then the multiplication.
        if !c.act.is_clamp() || c.scale {
            let mut plain = vec![f32::NAN; len];
            dwconv(s, &input, &pw, &bias, c.act.clamp_stage(), None, &mut plain, rows.clone());
            if !c.act.is_clamp() {
                apply_inplace_isa(v.isa, c.act, &mut plain);
            }
            if c.scale {
                for px in plain.chunks_mut(s.c) {
                    px.iter_mut().zip(&mult).for_each(|(y, m)| *y *= m);
                }
            }
            if got[..len].iter().zip(&plain).any(|(x, y)| x.to_bits() != y.to_bits()) {
                return Err(format!(
                    "{}: the fused epilogue differs from the separate passes in {c:?}",
                    v.name
                ));
            }
        }
    }
    Ok(ran)
}

fn channels() -> impl Strategy<Value = usize> {
    prop_oneof![
        Just(1usize),
        Just(7),
        Just(8),
        Just(9),
        Just(15),
        Just(16),
        Just(17),
        Just(31),
        Just(32),
        Just(33),
        Just(37),
        1usize..50,
        Just(960)
    ]
}

fn kernel() -> impl Strategy<Value = (usize, usize)> {
    prop_oneof![4 => Just((3usize, 3usize)), 2 => Just((5, 5)), 1 => Just((1, 1)), 1 => Just((3, 1)), 1 => Just((2, 4)), 1 => Just((7, 7))]
}

fn case() -> impl Strategy<Value = Case> {
    (
        channels(),
        1usize..14,
        1usize..14,
        kernel(),
        1usize..3,
        1usize..3,
        (0usize..4, 0usize..4, 0usize..4, 0usize..4),
    )
        .prop_filter_map(
            "padded input smaller than the kernel",
            |(c, h, w, (kh, kw), sh, sw, (t, b, l, r))| {
                let pad = Pad4 {
                    top: t.min(kh - 1),
                    bottom: b.min(kh - 1),
                    left: l.min(kw - 1),
                    right: r.min(kw - 1),
                };
                let oh = conv_out_len(h, kh, sh, pad.top, pad.bottom)?;
                let ow = conv_out_len(w, kw, sw, pad.left, pad.right)?;
                // 960 channels only on small images, to keep the scalar reference quick.
                if c == 960 && h * w > 49 {
                    return None;
                }
                Some(DwShape { h, w, c, kh, kw, sh, sw, pad, oh, ow })
            },
        )
        .prop_flat_map(|s| {
            let oh = s.oh;
            (
                Just(s),
                (0..oh).prop_flat_map(move |r0| (Just(r0), r0 + 1..=oh)),
                act(),
                any::<bool>(),
                any::<u64>(),
            )
        })
        .prop_map(|(s, rows, act, scale, seed)| Case { s, rows, act, scale, seed })
}

fn act() -> impl Strategy<Value = Activation> {
    prop_oneof![
        3 => prop_oneof![Just(Activation::None), Just(Activation::Relu), Just(Activation::Relu6)],
        3 => (0..Activation::ALL.len()).prop_map(|i| Activation::ALL[i]),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 160, ..ProptestConfig::default() })]

    #[test]
    fn dwconv_variants_match_reference(c in case()) {
        let ran = check(&c).map_err(TestCaseError::fail)?;
        check_avx2_fma_chain(&c).map_err(TestCaseError::fail)?;
        let want: Vec<&str> = VARIANTS.iter().filter(|v| v.is_supported()).map(|v| v.name).collect();
        prop_assert_eq!(ran, want);
    }
}

fn shape(h: usize, w: usize, c: usize, k: usize, stride: usize, pad: Pad4) -> DwShape {
    let oh = conv_out_len(h, k, stride, pad.top, pad.bottom).unwrap();
    let ow = conv_out_len(w, k, stride, pad.left, pad.right).unwrap();
    DwShape { h, w, c, kh: k, kw: k, sh: stride, sw: stride, pad, oh, ow }
}

#[test]
fn dwconv_all_supported_variants_exercised() {
    assert_detection_matches_cpu();
    let c = Case {
        s: shape(9, 7, 17, 3, 2, Pad4::same(1)),
        rows: (1, 5),
        act: Activation::Relu6,
        scale: false,
        seed: 5,
    };
    let ran = check(&c).unwrap();
    for act in Activation::ALL {
        check(&Case { act, ..c.clone() }).unwrap();
    }
    check(&Case { act: Activation::Gelu, scale: true, ..c.clone() }).unwrap();
    eprintln!("dwconv variants exercised on this host ({:?}): {ran:?}", Isa::detect());
    let all: Vec<_> = VARIANTS.iter().map(|v| (v.name, v.isa)).collect();
    assert_ran_all_supported(&ran, &all);
}

#[test]
fn dwconv_mobilenet_like_shapes() {
    let tf = Pad4 { top: 0, bottom: 1, left: 0, right: 1 };
    for (h, c, k, stride, pad) in [
        (28, 32, 3, 1, Pad4::same(1)),
        (28, 96, 3, 2, Pad4::same(1)),
        (14, 144, 3, 2, tf),
        (7, 960, 3, 1, Pad4::same(1)),
        (1, 960, 3, 1, Pad4::same(1)),
        (15, 40, 5, 2, Pad4::same(2)),
        (15, 40, 5, 1, Pad4 { top: 1, bottom: 3, left: 2, right: 0 }),
        // MobileViT-XS bands: 64 and 192 channels, stride 1 and 2.
        (14, 64, 3, 1, Pad4 { top: 0, bottom: 0, left: 1, right: 1 }),
        (17, 192, 3, 2, Pad4::same(1)),
    ] {
        let s = shape(h, h, c, k, stride, pad);
        let c = Case { s, rows: (s.oh / 3, s.oh), act: Activation::Relu6, scale: false, seed: h as u64 };
        check(&c).unwrap();
        check_avx2_fma_chain(&c).unwrap();
        check(&Case { act: Activation::Silu, ..c.clone() }).unwrap();
        check(&Case { act: Activation::HardSwish, scale: true, ..c }).unwrap();
    }
}

/// The AVX2 variant's documented chain, in scalar f32: from the bias, `acc = fma(x, w, acc)`
/// over the in-bounds taps in `(ky, kx)` order, then `act(acc)`; the variant must give these
/// bits exactly (a non-clamp activation as the AVX2 pass on them), whichever block, border or channel-pair path computes a pixel.
fn check_avx2_fma_chain(c: &Case) -> Result<(), String> {
    let Some(v) = VARIANTS.iter().find(|v| v.name == "f32_dwconv_c8_avx2") else { return Ok(()) };
    let s = &c.s;
    let mut rng = Rng::new(c.seed);
    let input = rng.values(s.h * s.w * s.c);
    let wt = rng.values(s.c * s.kh * s.kw);
    let bias = rng.values(s.c);
    let Some(pw) = PackedDw::pack_variant(v, s.c, s.kh, s.kw, &wt) else { return Ok(()) };
    let rows = c.rows.0..c.rows.1;
    let mut got = vec![f32::NAN; rows.len() * s.ow * s.c];
    dwconv(s, &input, &pw, &bias, c.act, None, &mut got, rows.clone());
    for (ri, oy) in rows.enumerate() {
        for ox in 0..s.ow {
            for ch in 0..s.c {
                let mut acc = bias[ch];
                for ky in 0..s.kh {
                    for kx in 0..s.kw {
                        let iy = (oy * s.sh + ky) as isize - s.pad.top as isize;
                        let ix = (ox * s.sw + kx) as isize - s.pad.left as isize;
                        if iy >= 0 && ix >= 0 && (iy as usize) < s.h && (ix as usize) < s.w {
                            let x = input[(iy as usize * s.w + ix as usize) * s.c + ch];
                            acc = x.mul_add(wt[(ch * s.kh + ky) * s.kw + kx], acc);
                        }
                    }
                }
                // The clamp stage in the chain; any other activation as the level's pass.
                let mut want = [c.act.clamp_stage().apply(acc)];
                if !c.act.is_clamp() {
                    apply_inplace_isa(v.isa, c.act, &mut want);
                }
                let want = want[0];
                let g = got[(ri * s.ow + ox) * s.c + ch];
                if g.to_bits() != want.to_bits() {
                    return Err(format!("avx2 (oy {oy}, ox {ox}, ch {ch}): got {g} want {want} in {c:?}"));
                }
            }
        }
    }
    Ok(())
}

#[test]
fn dwconv_width_sweep() {
    // Every width 1..=20 (interior runs of every length: 8-, 4-, 2- and 1-pixel blocks and the
    // border pixels), channel counts with and without a partial group and with an odd number
    // of full groups (channel pairs plus a single group), both strides, 3x3 and 5x5, PyTorch and
    // TF padding, SiLU.
    let mut seed = 1;
    for w in 1..=20 {
        for c in [8, 12, 16, 24, 33, 40] {
            for (k, stride) in [(3, 1), (3, 2), (5, 1), (5, 2)] {
                for tf in [false, true] {
                    let pad = if tf {
                        let p = |n: usize| (((n - 1) / stride * stride + k).saturating_sub(n)).min(k - 1);
                        Pad4 {
                            top: p(5) / 2,
                            bottom: p(5) - p(5) / 2,
                            left: p(w) / 2,
                            right: p(w) - p(w) / 2,
                        }
                    } else {
                        Pad4::same(k / 2)
                    };
                    let (Some(oh), Some(ow)) = (
                        conv_out_len(5, k, stride, pad.top, pad.bottom),
                        conv_out_len(w, k, stride, pad.left, pad.right),
                    ) else {
                        continue;
                    };
                    let s = DwShape { h: 5, w, c, kh: k, kw: k, sh: stride, sw: stride, pad, oh, ow };
                    seed += 1;
                    let scale = seed % 5 == 0;
                    let act = Activation::ALL[seed as usize % Activation::ALL.len()];
                    let case = Case { s, rows: (0, oh), act, scale, seed };
                    check(&case).unwrap();
                    check_avx2_fma_chain(&case).unwrap();
                }
            }
        }
    }
}
