//! Every convolution variant against the scalar reference: output-channel counts around the
//! blocks, the 3-channel stem, grouped convolutions, all padding edges and strides.

mod common;

use common::{assert_detection_matches_cpu, assert_ran_all_supported, close, tolerance, Rng};
use proptest::prelude::*;
use stairnet_ops::f32::conv::{conv2d, scalar, ConvShape, PackedConv, VARIANTS};
use stairnet_ops::pad::conv_out_len;
use stairnet_ops::{Activation, Isa, Pad4};

#[derive(Clone, Debug)]
struct Case {
    s: ConvShape,
    rows: (usize, usize),
    act: Activation,
    seed: u64,
}

fn check(c: &Case) -> Result<Vec<&'static str>, String> {
    let s = &c.s;
    let cin_g = s.cin / s.groups;
    let cout_g = s.cout / s.groups;
    let mut rng = Rng::new(c.seed);
    let input = rng.values(s.h * s.w * s.cin);
    let wt = rng.values(s.cout * cin_g * s.kh * s.kw);
    let bias = rng.values(s.cout);
    let rows = c.rows.0..c.rows.1;
    let len = rows.len() * s.ow * s.cout;
    let reference = PackedConv::pack(Isa::Scalar, s.cout, cin_g, s.kh, s.kw, &wt);
    let mut want = vec![f32::NAN; len];
    scalar::conv2d(s, &input, &reference, &bias, c.act, &mut want, rows.clone());
    let mut ran = Vec::new();
    for v in VARIANTS {
        let Some(pw) = PackedConv::pack_variant(v, s.cout, cin_g, s.kh, s.kw, &wt) else { continue };
        ran.push(v.name);
        let mut got = vec![f32::NAN; len + 5];
        conv2d(s, &input, &pw, &bias, c.act, &mut got, rows.clone());
        if got[len..].iter().any(|x| !x.is_nan()) {
            return Err(format!("{}: wrote past the requested rows in {c:?}", v.name));
        }
        for (ri, oy) in rows.clone().enumerate() {
            for ox in 0..s.ow {
                for co in 0..s.cout {
                    let g = co / cout_g;
                    let mut abs = bias[co].abs() as f64;
                    let mut terms = 0;
                    for ky in 0..s.kh {
                        for kx in 0..s.kw {
                            let iy = (oy * s.sh + ky) as isize - s.pad.top as isize;
                            let ix = (ox * s.sw + kx) as isize - s.pad.left as isize;
                            if iy < 0 || ix < 0 || iy as usize >= s.h || ix as usize >= s.w {
                                continue;
                            }
                            for ci in 0..cin_g {
                                let x = input[(iy as usize * s.w + ix as usize) * s.cin + g * cin_g + ci];
                                let wv = wt[((co * cin_g + ci) * s.kh + ky) * s.kw + kx];
                                abs += (x * wv).abs() as f64;
                                terms += 1;
                            }
                        }
                    }
                    let i = (ri * s.ow + ox) * s.cout + co;
                    let tol = tolerance(terms, abs);
                    if !close(got[i], want[i], tol) {
                        return Err(format!(
                            "{}: (oy {oy}, ox {ox}, co {co}) got {} want {} tol {tol} in {c:?}",
                            v.name, got[i], want[i]
                        ));
                    }
                }
            }
        }
        let mut chunked = vec![f32::NAN; len];
        let mut r0 = rows.start;
        while r0 < rows.end {
            let r1 = r0 + 1 + rng.below(rows.end - r0);
            let at = (r0 - rows.start) * s.ow * s.cout;
            conv2d(s, &input, &pw, &bias, c.act, &mut chunked[at..], r0..r1);
            r0 = r1;
        }
        if got[..len].iter().zip(&chunked).any(|(x, y)| x.to_bits() != y.to_bits()) {
            return Err(format!("{}: row chunking changed the result of {c:?}", v.name));
        }
    }
    Ok(ran)
}

fn act() -> impl Strategy<Value = Activation> {
    prop_oneof![Just(Activation::None), Just(Activation::Relu), Just(Activation::Relu6)]
}

fn case() -> impl Strategy<Value = Case> {
    let cout = prop_oneof![
        Just(1usize),
        Just(7),
        Just(8),
        Just(15),
        Just(16),
        Just(17),
        Just(31),
        Just(32),
        Just(33),
        1usize..50
    ];
    let cin = prop_oneof![Just(1usize), Just(2), Just(3), Just(3), Just(4), Just(5), Just(8), Just(17)];
    let kernel =
        prop_oneof![3 => Just((3usize, 3usize)), 1 => Just((1, 1)), 1 => Just((5, 5)), 1 => Just((2, 3))];
    let groups = prop_oneof![4 => Just(1usize), 1 => Just(2), 1 => Just(3)];
    (
        cout,
        cin,
        groups,
        kernel,
        1usize..15,
        1usize..15,
        1usize..3,
        1usize..3,
        (0usize..3, 0usize..3, 0usize..3, 0usize..3),
    )
        .prop_filter_map("shape", |(cout, cin, groups, (kh, kw), h, w, sh, sw, (t, b, l, r))| {
            let (cin, cout) = (cin * groups, cout * groups);
            let pad =
                Pad4 { top: t.min(kh - 1), bottom: b.min(kh - 1), left: l.min(kw - 1), right: r.min(kw - 1) };
            let oh = conv_out_len(h, kh, sh, pad.top, pad.bottom)?;
            let ow = conv_out_len(w, kw, sw, pad.left, pad.right)?;
            Some(ConvShape { h, w, cin, cout, groups, kh, kw, sh, sw, pad, oh, ow })
        })
        .prop_flat_map(|s| {
            let oh = s.oh;
            (Just(s), (0..oh).prop_flat_map(move |r0| (Just(r0), r0 + 1..=oh)), act(), any::<u64>())
        })
        .prop_map(|(s, rows, act, seed)| Case { s, rows, act, seed })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

    #[test]
    fn conv_variants_match_reference(c in case()) {
        let ran = check(&c).map_err(TestCaseError::fail)?;
        let want: Vec<&str> = VARIANTS.iter().filter(|v| v.is_supported()).map(|v| v.name).collect();
        prop_assert_eq!(ran, want);
    }
}

fn stem(h: usize, pad: Pad4) -> ConvShape {
    let oh = conv_out_len(h, 3, 2, pad.top, pad.bottom).unwrap();
    let ow = conv_out_len(h, 3, 2, pad.left, pad.right).unwrap();
    ConvShape { h, w: h, cin: 3, cout: 32, groups: 1, kh: 3, kw: 3, sh: 2, sw: 2, pad, oh, ow }
}

#[test]
fn conv_all_supported_variants_exercised() {
    assert_detection_matches_cpu();
    let c = Case { s: stem(17, Pad4::same(1)), rows: (2, 9), act: Activation::Relu6, seed: 9 };
    let ran = check(&c).unwrap();
    eprintln!("conv variants exercised on this host ({:?}): {ran:?}", Isa::detect());
    let all: Vec<_> = VARIANTS.iter().map(|v| (v.name, v.isa)).collect();
    assert_ran_all_supported(&ran, &all);
}

#[test]
fn conv_stem_shapes() {
    // PyTorch (pad 1) and TF SAME (pad 0 / 1) stems on even and odd inputs.
    for (h, pad) in
        [(32, Pad4::same(1)), (32, Pad4 { top: 0, bottom: 1, left: 0, right: 1 }), (33, Pad4::same(1))]
    {
        let s = stem(h, pad);
        check(&Case { s, rows: (0, s.oh), act: Activation::Relu6, seed: h as u64 }).unwrap();
    }
}
