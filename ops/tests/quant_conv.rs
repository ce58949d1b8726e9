//! Every int8 dense-convolution variant against the scalar reference, bit for bit: the
//! 3-channel stem, odd channel counts around the output blocks, 1x1 / 3x3 / 5x5 / 7x7 and
//! rectangular kernels, strides 1-3, asymmetric padding, random input zero points, per-tensor
//! and per-channel requantisation, both roundings; plus hand examples of the §2 formula.

mod common;

#[path = "quant_common/mod.rs"]
mod quant_common;

use common::{assert_detection_matches_cpu, Rng};
use proptest::prelude::*;
use quant_common::{assert_ran_expected, bias_for, q8, requant, weight};
use stairnet_ops::f32::conv::ConvShape;
use stairnet_ops::pad::conv_out_len;
use stairnet_ops::quant::conv::{qconv, scalar, PackedQConv, VARIANTS};
use stairnet_ops::quant::{Requant, Rounding};
use stairnet_ops::{Isa, Pad4};

#[derive(Clone, Debug)]
struct Case {
    s: ConvShape,
    rows: (usize, usize),
    zp_in: i32,
    req_kind: u8,
    rounding: Rounding,
    seed: u64,
}

fn check(c: &Case) -> Result<Vec<&'static str>, String> {
    let s = &c.s;
    let mut rng = Rng::new(c.seed);
    let input: Vec<i8> = (0..s.h * s.w * s.cin).map(|_| q8(&mut rng, c.zp_in)).collect();
    let wt: Vec<i8> = (0..s.cout * s.cin * s.kh * s.kw).map(|_| weight(&mut rng)).collect();
    let bias: Vec<i32> = (0..s.cout).map(|_| bias_for(&mut rng, c.req_kind)).collect();
    let rq = requant(&mut rng, s.cout, c.req_kind, c.rounding);
    let rows = c.rows.0..c.rows.1;
    let len = rows.len() * s.ow * s.cout;
    let reference = PackedQConv::pack(Isa::Scalar, s.cout, s.cin, s.kh, s.kw, &wt);
    let mut want = vec![0i8; len];
    scalar::qconv(s, &input, c.zp_in, &reference, &bias, &rq, &mut want, rows.clone());
    let mut ran = Vec::new();
    for v in VARIANTS {
        let Some(pw) = PackedQConv::pack_variant(v, s.cout, s.cin, s.kh, s.kw, &wt) else { continue };
        ran.push(v.name);
        let mut got = vec![0x55i8; len + 7];
        qconv(s, &input, c.zp_in, &pw, &bias, &rq, &mut got, rows.clone());
        if got[len..].iter().any(|&x| x != 0x55) {
            return Err(format!("{}: wrote past the requested rows in {c:?}", v.name));
        }
        if let Some(i) = (0..len).find(|&i| got[i] != want[i]) {
            let (pix, co) = (i / s.cout, i % s.cout);
            return Err(format!(
                "{}: (row {}, ox {}, co {co}) got {} want {} in {c:?}",
                v.name,
                rows.start + pix / s.ow,
                pix % s.ow,
                got[i],
                want[i]
            ));
        }
        let mut chunked = vec![0i8; len];
        let mut r0 = rows.start;
        while r0 < rows.end {
            let r1 = r0 + 1 + rng.below(rows.end - r0);
            let at = (r0 - rows.start) * s.ow * s.cout;
            qconv(s, &input, c.zp_in, &pw, &bias, &rq, &mut chunked[at..], r0..r1);
            r0 = r1;
        }
        if got[..len] != chunked[..] {
            return Err(format!("{}: row chunking changed the result of {c:?}", v.name));
        }
    }
    Ok(ran)
}

fn kernel() -> impl Strategy<Value = (usize, usize)> {
    prop_oneof![4 => Just((3usize, 3usize)), 1 => Just((1, 1)), 2 => Just((5, 5)), 1 => Just((2, 3)), 1 => Just((7, 7)), 1 => Just((1, 4))]
}

fn rounding() -> impl Strategy<Value = Rounding> {
    prop_oneof![Just(Rounding::Double), Just(Rounding::Single)]
}

fn case() -> impl Strategy<Value = Case> {
    (
        prop_oneof![3 => Just(3usize), 1 => Just(1), 1 => Just(2), 1 => Just(4), 1 => Just(16), 2 => 1usize..40],
        prop_oneof![Just(1usize), Just(7), Just(8), Just(16), Just(17), Just(32), Just(33), 1usize..50],
        1usize..12,
        1usize..14,
        kernel(),
        1usize..4,
        1usize..4,
        (0usize..5, 0usize..5, 0usize..5, 0usize..5),
    )
        .prop_filter_map(
            "padded input smaller than the kernel",
            |(cin, cout, h, w, (kh, kw), sh, sw, (t, b, l, r))| {
                let pad = Pad4 { top: t.min(kh - 1), bottom: b.min(kh - 1), left: l.min(kw - 1), right: r.min(kw - 1) };
                let oh = conv_out_len(h, kh, sh, pad.top, pad.bottom)?;
                let ow = conv_out_len(w, kw, sw, pad.left, pad.right)?;
                Some(ConvShape { h, w, cin, cout, groups: 1, kh, kw, sh, sw, pad, oh, ow })
            },
        )
        .prop_flat_map(|s| {
            let oh = s.oh;
            (
                Just(s),
                (0..oh).prop_flat_map(move |r0| (Just(r0), r0 + 1..=oh)),
                -128i32..128,
                prop_oneof![2 => Just(0u8), 3 => Just(1u8), 1 => Just(2u8), 1 => Just(3u8)],
                rounding(),
                any::<u64>(),
            )
        })
        .prop_map(|(s, rows, zp_in, req_kind, rounding, seed)| Case { s, rows, zp_in, req_kind, rounding, seed })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 250, ..ProptestConfig::default() })]

    #[test]
    fn qconv_variants_match_reference(c in case()) {
        let ran = check(&c).map_err(TestCaseError::fail)?;
        let want: Vec<&str> = VARIANTS.iter().filter(|v| v.is_supported()).map(|v| v.name).collect();
        prop_assert_eq!(ran, want);
    }
}

fn shape(h: usize, cin: usize, cout: usize, k: usize, stride: usize, pad: Pad4) -> ConvShape {
    let oh = conv_out_len(h, k, stride, pad.top, pad.bottom).unwrap();
    let ow = conv_out_len(h, k, stride, pad.left, pad.right).unwrap();
    ConvShape { h, w: h, cin, cout, groups: 1, kh: k, kw: k, sh: stride, sw: stride, pad, oh, ow }
}

#[test]
fn qconv_all_supported_variants_exercised() {
    assert_detection_matches_cpu();
    let c = Case {
        s: shape(9, 3, 17, 3, 2, Pad4::same(1)),
        rows: (1, 5),
        zp_in: 7,
        req_kind: 1,
        rounding: Rounding::Double,
        seed: 3,
    };
    let ran = check(&c).unwrap();
    eprintln!("qconv variants exercised on this host ({:?}): {ran:?}", Isa::detect());
    let all: Vec<_> = VARIANTS.iter().map(|v| (v.name, v.isa)).collect();
    assert_ran_expected(&ran, &all);
}

#[test]
fn qconv_stem_like_shapes() {
    let tf = Pad4 { top: 0, bottom: 1, left: 0, right: 1 };
    for (i, s) in [
        shape(32, 3, 32, 3, 2, tf),
        shape(33, 3, 32, 3, 2, Pad4::same(1)),
        shape(16, 3, 16, 3, 1, Pad4::same(1)),
        shape(12, 24, 40, 3, 1, Pad4::same(1)),
        shape(3, 920, 3, 3, 1, Pad4::same(1)),
    ]
    .into_iter()
    .enumerate()
    {
        for rounding in [Rounding::Double, Rounding::Single] {
            for req_kind in 0..4 {
                let c = Case {
                    s,
                    rows: (0, s.oh),
                    zp_in: -128 + 61 * i as i32,
                    req_kind,
                    rounding,
                    seed: i as u64,
                };
                check(&c).unwrap();
            }
        }
    }
}

/// The reference against §2 by hand: a 2x2x2 input, two output channels of a 2x2 kernel with
/// stride 1 and no padding (one output pixel), zp_in −1, per-channel multipliers 0.25 and 2.
#[test]
fn qconv_reference_hand_example() {
    // NHWC: pixel (0,0) = [1, 2], (0,1) = [3, 4], (1,0) = [5, 6], (1,1) = [7, 8].
    let input = [1i8, 2, 3, 4, 5, 6, 7, 8];
    // [cout, cin, kh, kw]: channel 0 = all ones; channel 1 = +1 on input channel 0, −1 on 1.
    let mut wt = [1i8; 16];
    for v in &mut wt[12..16] {
        *v = -1;
    }
    let w = PackedQConv::pack(Isa::Scalar, 2, 2, 2, 2, &wt);
    let s = shape(2, 2, 2, 2, 1, Pad4::default());
    let rq = Requant::new(&[0.25, 2.0], 10, -128, 127, Rounding::Double);
    let mut out = [0i8; 2];
    qconv(&s, &input, -1, &w, &[2, -3], &rq, &mut out, 0..1);
    // ch 0: 2 + Σ (x + 1) = 2 + 36 + 8 = 46; 46 · 0.25 = 11.5 → 12 (half away); + 10 = 22.
    // ch 1: −3 + (1+3+5+7 + 4) − (2+4+6+8 + 4) = −3 − 4 = −7; · 2 = −14; + 10 = −4.
    assert_eq!(out, [22, -4]);
}
