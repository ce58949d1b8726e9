//! Every int8 depthwise variant against the scalar reference, bit for bit: shapes drawn around
//! the channel groups, all padding edges, strides 1 and 2, 3x3 / 5x5 / odd kernels, random input
//! zero points, per-tensor and per-channel requantisation with multipliers above and below 1,
//! both roundings; plus the reference against the §2 formula on hand examples.

mod common;

use common::{assert_detection_matches_cpu, Rng};
use quant_common::{assert_ran_expected, bias_for, q8, requant, weight};

#[path = "quant_common/mod.rs"]
mod quant_common;
use proptest::prelude::*;
use stairnet_ops::f32::dwconv::DwShape;
use stairnet_ops::pad::conv_out_len;
use stairnet_ops::quant::dwconv::{qdwconv, scalar, PackedQDw, VARIANTS};
use stairnet_ops::quant::{Requant, Rounding};
use stairnet_ops::{Isa, Pad4};

#[derive(Clone, Debug)]
struct Case {
    s: DwShape,
    rows: (usize, usize),
    zp_in: i32,
    /// 0: per tensor, 1: per channel, 2: extreme (bias-only accumulators, any shift), 3: per
    /// channel above 1 with large accumulators.
    req_kind: u8,
    rounding: Rounding,
    seed: u64,
}

fn check(c: &Case) -> Result<Vec<&'static str>, String> {
    let s = &c.s;
    let mut rng = Rng::new(c.seed);
    let input: Vec<i8> = (0..s.h * s.w * s.c).map(|_| q8(&mut rng, c.zp_in)).collect();
    let wt: Vec<i8> = (0..s.c * s.kh * s.kw).map(|_| weight(&mut rng)).collect();
    let bias: Vec<i32> = (0..s.c).map(|_| bias_for(&mut rng, c.req_kind)).collect();
    let rq = requant(&mut rng, s.c, c.req_kind, c.rounding);
    compare(s, &input, c.zp_in, &wt, &bias, &rq, c.rows.0..c.rows.1, &mut rng)
        .map_err(|e| format!("{e} in {c:?}"))
}

/// Every supported variant against the reference on one problem, also split into random row
/// chunks; returns the variants that ran.
#[allow(clippy::too_many_arguments)]
fn compare(
    s: &DwShape,
    input: &[i8],
    zp_in: i32,
    wt: &[i8],
    bias: &[i32],
    rq: &Requant,
    rows: std::ops::Range<usize>,
    rng: &mut Rng,
) -> Result<Vec<&'static str>, String> {
    let len = rows.len() * s.ow * s.c;
    let reference = PackedQDw::pack(Isa::Scalar, s.c, s.kh, s.kw, wt);
    let mut want = vec![0i8; len];
    scalar::qdwconv(s, input, zp_in, &reference, bias, rq, &mut want, rows.clone());
    let mut ran = Vec::new();
    for v in VARIANTS {
        let Some(pw) = PackedQDw::pack_variant(v, s.c, s.kh, s.kw, wt) else { continue };
        ran.push(v.name);
        let mut got = vec![0x55i8; len + 7];
        qdwconv(s, input, zp_in, &pw, bias, rq, &mut got, rows.clone());
        if got[len..].iter().any(|&x| x != 0x55) {
            return Err(format!("{}: wrote past the requested rows", v.name));
        }
        if let Some(i) = (0..len).find(|&i| got[i] != want[i]) {
            let (pix, ch) = (i / s.c, i % s.c);
            return Err(format!(
                "{}: (row {}, ox {}, ch {ch}) got {} want {}",
                v.name,
                rows.start + pix / s.ow,
                pix % s.ow,
                got[i],
                want[i]
            ));
        }
        // Any split of the rows gives the same bytes.
        let mut chunked = vec![0i8; len];
        let mut r0 = rows.start;
        while r0 < rows.end {
            let r1 = r0 + 1 + rng.below(rows.end - r0);
            let at = (r0 - rows.start) * s.ow * s.c;
            qdwconv(s, input, zp_in, &pw, bias, rq, &mut chunked[at..], r0..r1);
            r0 = r1;
        }
        if got[..len] != chunked[..] {
            return Err(format!("{}: row chunking changed the result", v.name));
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
        Just(47),
        Just(64),
        Just(80),
        Just(97),
        1usize..70,
        Just(960)
    ]
}

fn kernel() -> impl Strategy<Value = (usize, usize)> {
    prop_oneof![4 => Just((3usize, 3usize)), 2 => Just((5, 5)), 1 => Just((1, 1)), 1 => Just((3, 1)), 1 => Just((2, 4)), 1 => Just((7, 7)), 1 => Just((9, 2))]
}

fn rounding() -> impl Strategy<Value = Rounding> {
    prop_oneof![Just(Rounding::Double), Just(Rounding::Single)]
}

fn case() -> impl Strategy<Value = Case> {
    (
        channels(),
        1usize..14,
        1usize..21,
        kernel(),
        1usize..3,
        1usize..3,
        (0usize..5, 0usize..5, 0usize..5, 0usize..5),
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
                -128i32..128,
                prop_oneof![2 => Just(0u8), 3 => Just(1u8), 1 => Just(2u8), 1 => Just(3u8)],
                rounding(),
                any::<u64>(),
            )
        })
        .prop_map(|(s, rows, zp_in, req_kind, rounding, seed)| Case {
            s,
            rows,
            zp_in,
            req_kind,
            rounding,
            seed,
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    #[test]
    fn qdwconv_variants_match_reference(c in case()) {
        let ran = check(&c).map_err(TestCaseError::fail)?;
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
fn qdwconv_all_supported_variants_exercised() {
    assert_detection_matches_cpu();
    let c = Case {
        s: shape(9, 7, 17, 3, 2, Pad4::same(1)),
        rows: (1, 5),
        zp_in: -3,
        req_kind: 1,
        rounding: Rounding::Double,
        seed: 5,
    };
    let ran = check(&c).unwrap();
    eprintln!("qdwconv variants exercised on this host ({:?}): {ran:?}", Isa::detect());
    let all: Vec<_> = VARIANTS.iter().map(|v| (v.name, v.isa)).collect();
    assert_ran_expected(&ran, &all);
}

#[test]
fn qdwconv_mobilenet_like_shapes() {
    let tf = Pad4 { top: 0, bottom: 1, left: 0, right: 1 };
    for (i, (h, c, k, stride, pad)) in [
        (28, 32, 3, 1, Pad4::same(1)),
        (28, 96, 3, 2, Pad4::same(1)),
        (14, 144, 3, 2, tf),
        (7, 960, 3, 1, Pad4::same(1)),
        (1, 960, 3, 1, Pad4::same(1)),
        (15, 40, 5, 2, Pad4::same(2)),
        (15, 40, 5, 1, Pad4 { top: 1, bottom: 3, left: 2, right: 0 }),
    ]
    .into_iter()
    .enumerate()
    {
        let s = shape(h, h, c, k, stride, pad);
        for rounding in [Rounding::Double, Rounding::Single] {
            for req_kind in 0..4 {
                let c = Case {
                    s,
                    rows: (s.oh / 3, s.oh),
                    zp_in: -128 + 37 * i as i32,
                    req_kind,
                    rounding,
                    seed: h as u64,
                };
                check(&c).unwrap();
            }
        }
    }
}

/// The reference against §2 computed by hand: 3x3 input, one channel, 3x3 ones filter, pad 1,
/// stride 2, zp_in 3, bias 1, multiplier 0.5 (M = 2^30, shift 0), zp_out −1.
#[test]
fn qdwconv_reference_hand_example() {
    let input: Vec<i8> = (1..=9).collect();
    let w = PackedQDw::pack(Isa::Scalar, 1, 3, 3, &[1; 9]);
    let s = DwShape { h: 3, w: 3, c: 1, kh: 3, kw: 3, sh: 2, sw: 2, pad: Pad4::same(1), oh: 2, ow: 2 };
    let rq = Requant::new(&[0.5], -1, -128, 127, Rounding::Double);
    assert_eq!((rq.multiplier[0], rq.shift[0]), (1 << 30, 0));
    let mut out = [0i8; 4];
    qdwconv(&s, &input, 3, &w, &[1], &rq, &mut out, 0..2);
    // acc = 1 + Σ (x − 3) over the 4 valid taps: top-left 1 + (1+2+4+5 − 12) = 1,
    // top-right 1 + (2+3+5+6 − 12) = 5, bottom-left 1 + (4+5+7+8 − 12) = 13,
    // bottom-right 1 + (5+6+8+9 − 12) = 17; · 0.5 rounds 0.5 → 1, 2.5 → 3, 6.5 → 7, 8.5 → 9
    // (SaturatingRoundingDoublingHighMul rounds ties up), then − 1.
    assert_eq!(out, [0, 2, 6, 8]);
    // Single rounding also rounds half up here; a ReLU-style clamp at 3 applies after zp_out.
    let rq = Requant::new(&[0.5], -1, 3, 127, Rounding::Single);
    qdwconv(&s, &input, 3, &w, &[1], &rq, &mut out, 0..2);
    assert_eq!(out, [3, 3, 6, 8]);
}

/// Per-channel requantisation with a multiplier above 1 (positive shift) and saturation at
/// both ends of int8.
#[test]
fn qdwconv_reference_saturates_and_scales_up() {
    let input = [100i8, -100, 5, 127];
    let w = PackedQDw::pack(Isa::Scalar, 4, 1, 1, &[127, 127, 1, -127]);
    let s = DwShape { h: 1, w: 1, c: 4, kh: 1, kw: 1, sh: 1, sw: 1, pad: Pad4::default(), oh: 1, ow: 1 };
    let rq = Requant::new(&[0.01, 0.01, 3.0, 1e-6], 0, -128, 127, Rounding::Double);
    assert_eq!(rq.shift[2], 2);
    let mut out = [0i8; 4];
    qdwconv(&s, &input, 0, &w, &[0; 4], &rq, &mut out, 0..1);
    // 12700·0.01 = 127; −12700·0.01 = −127; 5·3 = 15; −16129·1e-6 ≈ −0.016 → 0.
    assert_eq!(out, [127, -127, 15, 0]);
    let rq = Requant::new(&[0.02, 0.02, 30.0, 1e-6], 0, -128, 127, Rounding::Double);
    qdwconv(&s, &input, 0, &w, &[0; 4], &rq, &mut out, 0..1);
    assert_eq!(out, [127, -128, 127, 0]);
}

/// The requantisation edges of the fast AVX-512 path, per channel: multipliers 2^30 (whose
/// high multiply is negative from −2 down), 2^30 + 1 and 2^31 − 1, shifts 0, −1, −2, −22 (the
/// last fast one), −23 and +1 (general path), zp_out at both ends, both roundings; small
/// accumulators with exact ties, and biases around the accumulator bound 2^30 the fast path
/// checks (2^30 for the plain form, 2^19 for the IFMA form), with inputs at the zero point's
/// extremes. The second parameter set has only fast shifts over 80 channels, so the
/// 64-channel blocks of the stride-2 path see the same edges.
#[test]
fn qdwconv_requant_edges() {
    let mults = [1 << 30, (1 << 30) + 1, i32::MAX, 1_500_000_000];
    let mixed = [0, -1, -2, -3, -22, -23, 1, -7];
    let fast = [0, -1, -2, -3, -22, -5, -1, -7, -12, -21];
    let mut rng = Rng::new(99);
    for shifts in [&mixed[..], &fast[..]] {
        let c = mults.len() * shifts.len() * if shifts.len() == 10 { 2 } else { 1 };
        for (case, (h, w, stride)) in
            [(5usize, 9usize, 1usize), (6, 7, 2), (3, 1, 1), (1, 5, 2), (7, 6, 2)].into_iter().enumerate()
        {
            let s = shape(h, w, c, 3, stride, Pad4::same(1));
            for rounding in [Rounding::Double, Rounding::Single] {
                for (zp_out, zp_in) in [(-128, 0), (127, -128), (0, 127), (5, -3)] {
                    let multiplier: Vec<i32> = (0..c).map(|i| mults[i % mults.len()]).collect();
                    let shift: Vec<i32> = (0..c).map(|i| shifts[(i / mults.len()) % shifts.len()]).collect();
                    let rq = Requant { multiplier, shift, zp_out, act_min: -128, act_max: 127, rounding };
                    for bias_kind in 0..6 {
                        // Inputs near the zero point and small weights make small accumulators of
                        // both signs (many exact ties at small shifts); the last kind takes the
                        // inputs to the ends of int8 (accumulators near the bias ± 255 Σ|w|).
                        let input: Vec<i8> = (0..s.h * s.w * c)
                            .map(|_| match bias_kind {
                                4 | 5 => [-128, 127][rng.below(2)],
                                _ => (zp_in + rng.below(5) as i32 - 2).clamp(-128, 127) as i8,
                            })
                            .collect();
                        let wt: Vec<i8> = (0..c * 9).map(|_| rng.below(5) as i8 - 2).collect();
                        let bias: Vec<i32> = (0..c)
                            .map(|i| {
                                let wabs: i32 = wt[i * 9..i * 9 + 9].iter().map(|&x| (x as i32).abs()).sum();
                                let edge = (1 << 30) - 255 * wabs;
                                let edge52 = (1 << 19) - 255 * wabs;
                                match bias_kind {
                                    0 => rng.below(9) as i32 - 4,
                                    // Just inside the fast bound for the first 64 channels, on it after.
                                    1 if i < 64 => [edge - 1, -edge + 1][i % 2],
                                    1 => [edge, -edge][i % 2],
                                    2 => [i32::MAX, i32::MIN, 1 << 30, -(1 << 30)][i % 4],
                                    5 => [edge - 1, -edge + 1][i % 2],
                                    // Inside the IFMA bound for the 64-channel block (or every other
                                    // group), past it elsewhere.
                                    _ if (c == 80 && i < 64) || (c != 80 && i / 16 % 2 == 0) => {
                                        [edge52 - 1, -edge52 + 1][i % 2]
                                    }
                                    _ => [edge52, -edge52, 3 << 18, -(3 << 18)][i % 4],
                                }
                            })
                            .collect();
                        compare(&s, &input, zp_in, &wt, &bias, &rq, 0..s.oh, &mut rng).unwrap_or_else(|e| {
                            panic!(
                                "c {c} case {case} {rounding:?} zp_out {zp_out} zp_in {zp_in} bias kind \
                                 {bias_kind}: {e}"
                            )
                        });
                    }
                }
            }
        }
    }
}

/// The double rounding's only saturating product, `acc == M == i32::MIN` (a multiplier no
/// calibrated scale gives, but the requantisation accepts), next to `M = i32::MIN` with other
/// accumulators and ordinary channels: inputs at the zero point make `acc` the bias exactly,
/// so biases `i32::MIN`, `i32::MIN + 1`, `i32::MAX` and small ones reach the multiply.
#[test]
fn qdwconv_saturating_multiplier() {
    let mut rng = Rng::new(7);
    for (c, stride) in [(41usize, 1usize), (40, 2), (24, 1)] {
        let s = shape(6, 7, c, 3, stride, Pad4::same(1));
        for rounding in [Rounding::Double, Rounding::Single] {
            for zp_in in [-128, 0, 9] {
                let multiplier: Vec<i32> =
                    (0..c).map(|i| [i32::MIN, 1 << 30, i32::MIN, i32::MAX][i % 4]).collect();
                // Shifts vary across the channels whose bias is i32::MIN (every fifth): a right shift
                // makes the saturated i32::MAX and a wrapped i32::MIN give different bytes.
                let shift: Vec<i32> = (0..c).map(|i| [-1, 0, -5, -31, 30, 3][i / 5 % 6]).collect();
                let rq = Requant { multiplier, shift, zp_out: 3, act_min: -128, act_max: 127, rounding };
                let input = vec![zp_in as i8; s.h * s.w * c];
                let wt: Vec<i8> = (0..c * 9).map(|_| rng.below(255) as i8).map(|w| w.max(-127)).collect();
                let bias: Vec<i32> =
                    (0..c).map(|i| [i32::MIN, i32::MIN + 1, i32::MAX, -5, 0][i % 5]).collect();
                compare(&s, &input, zp_in, &wt, &bias, &rq, 0..s.oh, &mut rng)
                    .unwrap_or_else(|e| panic!("c {c} stride {stride} {rounding:?} zp_in {zp_in}: {e}"));
            }
        }
    }
}
