//! QUANTIZE / DEQUANTIZE, symmetric on-the-fly quantization, LUT ops, ADD, MUL, MEAN,
//! AVERAGE_POOL_2D and SOFTMAX (int8): every SIMD path against its scalar reference bit for
//! bit, the references against the QUANTIZATION.md formulas on hand examples, round trips,
//! saturation and the LUT functions against the float function within 1 LSB.

mod common;

use common::Rng;
use proptest::prelude::*;
use stairnet_ops::f32::dwconv::DwShape;
use stairnet_ops::quant::elementwise::{qadd, qadd_i16, qadd_isa, qmul, qmul_isa, qmul_rows, MulParams};
use stairnet_ops::quant::lut::Lut8;
use stairnet_ops::quant::pool::{qavgpool, qmean, MeanParams};
use stairnet_ops::quant::quantize::*;
use stairnet_ops::quant::softmax::qsoftmax;
use stairnet_ops::quant::{AddParams, QuantParams, Rounding};
use stairnet_ops::{Isa, Pad4};

/// Floats for QUANTIZE: exact half steps, zeros of both signs, NaN, infinities, huge values.
fn float(rng: &mut Rng, scale: f32) -> f32 {
    match rng.below(12) {
        0 => (rng.below(600) as f32 - 300.0 + 0.5) * scale,
        1 => -0.0,
        2 => 0.0,
        3 => f32::NAN,
        4 => f32::INFINITY,
        5 => f32::NEG_INFINITY,
        6 => rng.unit() * 1e30,
        7 => (rng.below(600) as f32 - 300.0) * scale,
        _ => rng.unit() * 300.0 * scale,
    }
}

fn params(rng: &mut Rng) -> QuantParams {
    QuantParams { scale: 2f32.powf(rng.unit() * 12.0 - 6.0), zero_point: rng.below(256) as i32 - 128 }
}

fn isas() -> Vec<Isa> {
    [Isa::Avx2, Isa::Avx512].into_iter().filter(|i| i.is_supported()).collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    /// The NCHW -> NHWC input QUANTIZE (f32 reciprocal product with an exact tie test)
    /// against the f64-division reference: exact and near half-integer quotients (scales
    /// that are powers of two or 2/255 with inputs on the matching grids, values one ulp
    /// either side), scales outside the fast path's range, NaN and infinities.
    #[test]
    fn quantize_nchw_matches_reference(c in 1usize..6, hw in 1usize..70, seed in any::<u64>()) {
        let mut rng = Rng::new(seed);
        let mut q = params(&mut rng);
        match rng.below(5) {
            0 => q.scale = 2.0 / 255.0,
            1 => q.scale = 2f32.powi(rng.below(20) as i32 - 10),
            2 => q.scale = if rng.below(2) == 0 { 1e-35 } else { 1e35 },
            _ => {}
        }
        let x: Vec<f32> = (0..c * hw)
            .map(|_| {
                let v = match rng.below(4) {
                    0 => rng.below(256) as f32 / 127.5 - 1.0,
                    1 => (rng.below(600) as f32 - 300.0 + 0.5) * q.scale,
                    _ => float(&mut rng, q.scale),
                };
                match rng.below(4) {
                    0 => f32::from_bits(v.to_bits().wrapping_add(1)),
                    1 => f32::from_bits(v.to_bits().wrapping_sub(1)),
                    _ => v,
                }
            })
            .collect();
        let mut want = vec![0i8; c * hw];
        quantize_nchw_to_nhwc_i8_scalar(&x, c, hw, q, &mut want);
        for ch in 0..c {
            for p in 0..hw {
                prop_assert_eq!(want[p * c + ch] as i32, q.quantize(x[ch * hw + p], -128, 127));
            }
        }
        for isa in isas() {
            let mut got = vec![0i8; c * hw];
            quantize_nchw_to_nhwc_i8_isa(isa, &x, c, hw, q, &mut got);
            prop_assert_eq!(&got, &want, "{:?} {:?}", isa, q);
        }
        // Any pixel range (as a thread's share of the image) gives the same bytes.
        let a = rng.below(hw + 1);
        let b = a + rng.below(hw - a + 1);
        for isa in [Isa::Scalar].into_iter().chain(isas()) {
            let mut got = vec![0i8; c * (b - a)];
            quantize_nchw_pixels_i8_isa(isa, &x, c, hw, a..b, q, &mut got);
            prop_assert_eq!(&got[..], &want[a * c..b * c], "{:?} {:?} {}..{}", isa, q, a, b);
        }
    }

    #[test]
    fn quantize_paths_match_reference(n in 0usize..100, seed in any::<u64>()) {
        let mut rng = Rng::new(seed);
        let q = params(&mut rng);
        let x: Vec<f32> = (0..n).map(|_| float(&mut rng, q.scale)).collect();
        let mut want = vec![0i8; n];
        quantize_i8_scalar(&x, q, &mut want);
        let xi: Vec<i8> = (0..n).map(|_| rng.next_u64() as i8).collect();
        let mut dwant = vec![0f32; n];
        dequantize_i8_scalar(&xi, q, &mut dwant);
        let mut swant = vec![0i8; n];
        let m = max_abs_scalar(&x);
        let limit = if rng.below(2) == 0 { m } else { rng.unit().abs() * 100.0 * q.scale };
        let s_want = symmetric_quantize_with_max_scalar(&x, limit, &mut swant);
        for isa in isas() {
            let mut got = vec![0i8; n];
            quantize_i8_isa(isa, &x, q, &mut got);
            prop_assert_eq!(&got, &want, "quantize {:?} {:?}", isa, q);
            let mut dgot = vec![0f32; n];
            dequantize_i8_isa(isa, &xi, q, &mut dgot);
            prop_assert!(dgot.iter().zip(&dwant).all(|(a, b)| a.to_bits() == b.to_bits()));
            prop_assert_eq!(max_abs_isa(isa, &x).to_bits(), m.to_bits());
            let mut sgot = vec![0i8; n];
            let s_got = symmetric_quantize_with_max_isa(isa, &x, limit, &mut sgot);
            prop_assert_eq!(s_got.to_bits(), s_want.to_bits());
            prop_assert_eq!(&sgot, &swant);
        }
        // The reference is QuantParams::quantize; in range, dequantize(quantize(x)) is within
        // half a step of x.
        for (&v, &qv) in x.iter().zip(&want) {
            prop_assert_eq!(qv as i32, q.quantize(v, -128, 127));
            let r = q.dequantize(qv as i32);
            let lo = q.dequantize(-128);
            let hi = q.dequantize(127);
            if v.is_finite() && v >= lo && v <= hi {
                prop_assert!((r - v).abs() <= q.scale * 0.5 * (1.0 + 1e-5) + v.abs() * 4.0 * f32::EPSILON, "{} -> {} -> {} {:?}", v, qv, r, q);
            }
        }
    }

    #[test]
    fn lut_paths_match_reference_and_float(n in 0usize..300, seed in any::<u64>()) {
        let mut rng = Rng::new(seed);
        let input = QuantParams { scale: 2f32.powf(rng.unit() * 4.0 - 5.0), zero_point: rng.below(256) as i32 - 128 };
        let out_q = QuantParams { scale: 2f32.powf(rng.unit() * 4.0 - 5.0), zero_point: rng.below(256) as i32 - 128 };
        let luts = [
            (Lut8::logistic(input), QuantParams { scale: 1.0 / 256.0, zero_point: -128 }, 0usize),
            (Lut8::tanh(input), QuantParams { scale: 1.0 / 128.0, zero_point: 0 }, 1),
            (Lut8::hard_swish(input, out_q), out_q, 2),
        ];
        let x: Vec<i8> = (0..n).map(|_| rng.next_u64() as i8).collect();
        for (lut, oq, kind) in &luts {
            let mut want = vec![0i8; n];
            lut.apply_isa(Isa::Scalar, &x, &mut want);
            prop_assert!(want.iter().zip(&x).all(|(w, &v)| *w == lut.table[v as u8 as usize]));
            for isa in isas() {
                let mut got = vec![0i8; n];
                lut.apply_isa(isa, &x, &mut got);
                prop_assert_eq!(&got, &want);
            }
            // Within 1 LSB of the float function wherever that is representable.
            for v in -128i32..=127 {
                let xf = input.dequantize(v);
                let f = match kind {
                    0 => 1.0 / (1.0 + (-xf as f64).exp()),
                    1 => (xf as f64).tanh(),
                    _ => xf as f64 * (xf as f64 + 3.0).clamp(0.0, 6.0) / 6.0,
                };
                let (lo, hi) = (oq.dequantize(-128) as f64, oq.dequantize(127) as f64);
                let got = oq.dequantize(lut.table[v as u8 as usize] as i32) as f64;
                let want = f.clamp(lo, hi);
                prop_assert!((got - want).abs() <= oq.scale as f64 * 1.0001, "kind {} v {} got {} want {}", kind, v, got, want);
            }
        }
    }

    #[test]
    fn add_mul_paths_match_reference(n in 0usize..100, seed in any::<u64>(), single in any::<bool>()) {
        let mut rng = Rng::new(seed);
        let rounding = if single { Rounding::Single } else { Rounding::Double };
        let (qa, qb, qo) = (params(&mut rng), params(&mut rng), params(&mut rng));
        let zo = qo.zero_point;
        let (lo, hi) = if rng.below(2) == 0 { (-128, 127) } else { (zo.max(-128), 127) };
        let a: Vec<i8> = (0..n).map(|_| rng.next_u64() as i8).collect();
        let b: Vec<i8> = (0..n).map(|_| rng.next_u64() as i8).collect();
        let ap = AddParams::new(qa, qb, qo, 20, lo, hi, rounding);
        let mut want = vec![0i8; n];
        qadd_isa(Isa::Scalar, &a, &b, &mut want, &ap);
        prop_assert!(want.iter().zip(a.iter().zip(&b)).all(|(w, (&x, &y))| *w as i32 == ap.apply(x as i32, y as i32)));
        let mp = MulParams::new(qa, qb, qo, lo, hi, rounding);
        let mut mwant = vec![0i8; n];
        qmul_isa(Isa::Scalar, &a, &b, &mut mwant, &mp);
        for isa in isas() {
            let mut got = vec![0i8; n];
            qadd_isa(isa, &a, &b, &mut got, &ap);
            prop_assert_eq!(&got, &want, "qadd {:?}", ap);
            qmul_isa(isa, &a, &b, &mut got, &mp);
            prop_assert_eq!(&got, &mwant, "qmul {:?}", mp);
        }
        // MUL by the formula of §3, with the multiplier as an exact real number.
        for ((&x, &y), &w) in a.iter().zip(&b).zip(&mwant) {
            let p = (x as i32 - qa.zero_point) * (y as i32 - qb.zero_point);
            let r = p as f64 * mp.mul.0 as f64 * 2f64.powi(mp.mul.1 - 31);
            if r.abs() > 1e9 {
                continue; // x · 2^shift leaves int32 (wraps, as in TFLite); no real layer does this
            }
            prop_assert!(((w as i32 - zo) as f64 - r.clamp((lo - zo) as f64, (hi - zo) as f64)).abs() <= 1.0);
        }
    }
}

#[test]
fn quantize_saturates_and_rounds_half_away() {
    let q = QuantParams { scale: 0.5, zero_point: -10 };
    let x = [0.25, -0.25, 0.75, -0.75, 1e9, -1e9, f32::NAN, 68.5, -59.0];
    for isa in [Isa::Scalar, Isa::detect()] {
        let mut out = [0i8; 9];
        quantize_i8_isa(isa, &x, q, &mut out);
        // ±0.5 steps round away from zero: 1 - 10, -1 - 10; ±1.5 -> ±2; saturation; NaN -> zp;
        // 137 - 10 = 127 exactly; -118 - 10 = -128.
        assert_eq!(out, [-9, -11, -8, -12, 127, -128, -10, 127, -128]);
    }
}

#[test]
fn symmetric_quantize_matches_tflite() {
    let x = [0.0f32, 1.0, -2.0, 0.5, 4.0];
    let mut out = [0i8; 5];
    let s = symmetric_quantize_with_max(&x, 4.0, &mut out);
    assert_eq!(s, 4.0 / 127.0);
    // x · 127/4: 31.75 -> 32, -63.5 -> -64, 15.875 -> 16, 127.
    assert_eq!(out, [0, 32, -64, 16, 127]);
    let s = symmetric_quantize_with_max(&[0.0; 5], 0.0, &mut out);
    assert_eq!((s, out), (1.0, [0; 5]));
    assert_eq!(max_abs(&[1.0, -3.0, f32::NAN, 2.0]), 3.0);
    assert_eq!(max_abs(&[]), 0.0);
}

#[test]
fn add_and_mul_hand_examples() {
    let q = QuantParams { scale: 0.1, zero_point: 0 };
    let ap = AddParams::new(q, q, q, 20, -128, 127, Rounding::Double);
    let mut out = [0i8; 4];
    qadd(&[10, 100, -100, 5], &[20, 100, -100, -5], &mut out, &ap);
    assert_eq!(out, [30, 127, -128, 0]);
    let q16 = QuantParams { scale: 0.001, zero_point: 0 };
    let ap16 = AddParams::new(q16, q16, q16, 15, -32768, 32767, Rounding::Double);
    let mut o16 = [0i16; 3];
    qadd_i16(&[1000, 30000, -30000], &[-1, 30000, -30000], &mut o16, &ap16);
    assert_eq!(o16, [999, 32767, -32768]);
    // MUL: 0.5 · 0.5 real with s = 0.1 in, 0.01 out: (5 · 5) · 0.1 · 0.1 / 0.01 = 25.
    let mp = MulParams::new(q, q, QuantParams { scale: 0.01, zero_point: -3 }, -128, 127, Rounding::Double);
    qmul(&[5, -5, 127, 0], &[5, 5, 127, 9], &mut out, &mp);
    assert_eq!(out, [22, -28, 127, -3]);
    let mut rows = [0i8; 4];
    qmul_rows(2, 2, &[5, -5, 127, 0], &[5, 5], &mut rows, &mp);
    assert_eq!(rows, [22, -28, 127, -3]);
}

#[test]
fn mean_follows_reference_integer_ops() {
    let q = QuantParams { scale: 0.1, zero_point: 2 };
    let p = MeanParams::new(q, q, 4, Rounding::Double);
    let mut out = [0i8; 2];
    // Two channels of 4 positions: Σ (x − 2) = 10 and −10; (10 + 2) / 4 = 3, (−10 − 2) / 4 = −3;
    // then + zp 2.
    qmean(4, 2, &[3, 1, 4, 0, 5, -1, 6, -2], &mut out, &p);
    assert_eq!(out, [5, -1]);
    // Different output scale: M of 0.1 / 0.05 = 2 first, then the division.
    let p = MeanParams::new(q, QuantParams { scale: 0.05, zero_point: -128 }, 4, Rounding::Double);
    qmean(4, 2, &[3, 1, 4, 0, 5, -1, 6, -2], &mut out, &p);
    assert_eq!(out, [-123, -128]);
    // A wide random case against the direct definition.
    let mut rng = Rng::new(9);
    let (hw, c) = (49, 1280);
    let x: Vec<i8> = (0..hw * c).map(|_| rng.next_u64() as i8).collect();
    let p = MeanParams::new(q, QuantParams { scale: 0.07, zero_point: -5 }, hw, Rounding::Single);
    let mut out = vec![0i8; c];
    qmean(hw, c, &x, &mut out, &p);
    for ch in 0..c {
        let sum: i32 = (0..hw).map(|i| x[i * c + ch] as i32 - 2).sum();
        assert_eq!(out[ch], p.finish(sum));
    }
}

#[test]
fn avgpool_counts_only_valid_taps() {
    // 3x3 single channel 1..9 (and a negated copy), 3x3 window, pad 1, stride 2.
    let mut input = vec![];
    for v in 1..=9i8 {
        input.extend_from_slice(&[v, -v]);
    }
    let s = DwShape { h: 3, w: 3, c: 2, kh: 3, kw: 3, sh: 2, sw: 2, pad: Pad4::same(1), oh: 2, ow: 2 };
    let mut out = [0i8; 8];
    qavgpool(&s, &input, &mut out, -128, 127);
    // top-left taps 1,2,4,5: (12 + 2) / 4 = 3; top-right 2,3,5,6: 16/4 = 4; bottom-left
    // 4,5,7,8: 24/4 = 6; bottom-right 5,6,8,9: 28/4 = 7; negated: half away (−3.5 → −4 etc.).
    assert_eq!(out, [3, -3, 4, -4, 6, -6, 7, -7]);
    let s = DwShape { h: 1, w: 2, c: 1, kh: 1, kw: 2, sh: 1, sw: 1, pad: Pad4::default(), oh: 1, ow: 1 };
    let mut o = [0i8; 1];
    qavgpool(&s, &[-2, -1], &mut o, -128, 127);
    assert_eq!(o, [-2]); // −1.5 rounds away from zero
    qavgpool(&s, &[2, 1], &mut o, -128, 1);
    assert_eq!(o, [1]); // 1.5 -> 2, clamped to act_max 1
}

#[test]
fn softmax_follows_the_optimized_kernel() {
    // Equal logits: each probability 1/4 -> 64 - 128.
    let mut out = [0i8; 8];
    qsoftmax(2, 4, &[5, 5, 5, 5, -128, -128, -128, 127], 0.1, 1.0, &mut out);
    assert_eq!(&out[..4], &[-64; 4]);
    // One dominant logit (255 steps of 0.1 above): ~1 -> 127 after the clamp, others -128.
    assert_eq!(&out[4..], &[-128, -128, -128, 127]);
    // Argmax preserved and probabilities within 1 LSB of float softmax.
    let mut rng = Rng::new(4);
    let x: Vec<i8> = (0..1000).map(|_| rng.next_u64() as i8).collect();
    let mut o = vec![0i8; 1000];
    qsoftmax(1, 1000, &x, 0.05, 1.0, &mut o);
    let m = x.iter().map(|&v| v as f64).fold(f64::MIN, f64::max);
    let e: Vec<f64> = x.iter().map(|&v| ((v as f64 - m) * 0.05).exp()).collect();
    let sum: f64 = e.iter().sum();
    for (i, &q) in o.iter().enumerate() {
        let want = (e[i] / sum * 256.0 - 128.0).clamp(-128.0, 127.0);
        assert!((q as f64 - want).abs() <= 1.0, "{i}: {q} vs {want}");
    }
    // Monotone: the largest logits get the largest output.
    let (xm, om) = (*x.iter().max().unwrap(), *o.iter().max().unwrap());
    assert!(x.iter().zip(&o).all(|(&a, &b)| a != xm || b == om));
}
