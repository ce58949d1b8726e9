//! int8 kernels other than GEMM: every supported variant of each op on MobileNetV2 shapes
//! (ids `op/variant/shape`), so `cargo bench --bench quant_ops` reads as a comparison table.
//! The f32 depthwise and stem kernels of the same shapes are included as a baseline.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

use stairnet_ops::f32::conv::ConvShape;
use stairnet_ops::f32::dwconv::DwShape;
use stairnet_ops::pad::conv_out_len;
use stairnet_ops::quant::{conv, dwconv, elementwise, lut, pool, quantize};
use stairnet_ops::quant::{AddParams, QuantParams, Requant, Rounding};
use stairnet_ops::{Activation, Isa, Pad4};

/// Deterministic bytes.
fn bytes(n: usize, seed: u32) -> Vec<i8> {
    let mut x = seed.wrapping_mul(2_654_435_761) | 1;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            (x >> 8) as i8
        })
        .collect()
}

fn requant(c: usize) -> Requant {
    let real: Vec<f64> = (0..c).map(|i| 0.0005 + 0.00001 * (i % 17) as f64).collect();
    Requant::new(&real, -128, -128, 127, Rounding::Double)
}

fn dw_shape(h: usize, c: usize, stride: usize) -> DwShape {
    let pad = if stride == 2 { Pad4 { top: 0, bottom: 1, left: 0, right: 1 } } else { Pad4::same(1) };
    let oh = conv_out_len(h, 3, stride, pad.top, pad.bottom).unwrap();
    DwShape { h, w: h, c, kh: 3, kw: 3, sh: stride, sw: stride, pad, oh, ow: oh }
}

fn bench_dwconv(cr: &mut Criterion) {
    let mut g = cr.benchmark_group("i8_dwconv");
    for (h, c, stride) in [(112, 32, 1), (112, 96, 2), (56, 144, 1), (28, 192, 1), (14, 576, 1), (7, 960, 1)]
    {
        let s = dw_shape(h, c, stride);
        let input = bytes(h * h * c, 1);
        let wt: Vec<i8> = bytes(c * 9, 2).iter().map(|&x| x.max(-127)).collect();
        let bias: Vec<i32> = (0..c as i32).map(|i| i * 37 - 1000).collect();
        let rq = requant(c);
        let mut out = vec![0i8; s.oh * s.ow * c];
        let id = format!("{h}x{h}x{c}s{stride}");
        g.throughput(Throughput::Elements((s.oh * s.ow * c * 9) as u64));
        for v in dwconv::VARIANTS {
            let Some(pw) = dwconv::PackedQDw::pack_variant(v, c, 3, 3, &wt) else { continue };
            if v.isa == Isa::Scalar && h > 28 {
                continue;
            }
            g.bench_function(BenchmarkId::new(v.name, &id), |b| {
                b.iter(|| dwconv::qdwconv(&s, black_box(&input), -5, &pw, &bias, &rq, &mut out, 0..s.oh))
            });
        }
        let fin: Vec<f32> = input.iter().map(|&x| x as f32 * 0.02).collect();
        let fw: Vec<f32> = wt.iter().map(|&x| x as f32 * 0.01).collect();
        let fb = vec![0.1f32; c];
        let pw = stairnet_ops::f32::dwconv::PackedDw::pack(Isa::detect(), c, 3, 3, &fw);
        let mut fout = vec![0f32; s.oh * s.ow * c];
        g.bench_function(BenchmarkId::new(format!("f32 baseline {}", pw.variant().name), &id), |b| {
            b.iter(|| {
                stairnet_ops::f32::dwconv::dwconv(
                    &s,
                    black_box(&fin),
                    &pw,
                    &fb,
                    Activation::Relu6,
                    None,
                    &mut fout,
                    0..s.oh,
                )
            })
        });
    }
    g.finish();
}

fn bench_stem(cr: &mut Criterion) {
    let mut g = cr.benchmark_group("i8_conv");
    let pad = Pad4 { top: 0, bottom: 1, left: 0, right: 1 };
    let s = ConvShape {
        h: 224,
        w: 224,
        cin: 3,
        cout: 32,
        groups: 1,
        kh: 3,
        kw: 3,
        sh: 2,
        sw: 2,
        pad,
        oh: 112,
        ow: 112,
    };
    let input = bytes(224 * 224 * 3, 3);
    let wt: Vec<i8> = bytes(32 * 27, 4).iter().map(|&x| x.max(-127)).collect();
    let bias: Vec<i32> = (0..32).map(|i| i * 51 - 700).collect();
    let rq = requant(32);
    let mut out = vec![0i8; 112 * 112 * 32];
    g.throughput(Throughput::Elements((112 * 112 * 32 * 27) as u64));
    for v in conv::VARIANTS {
        let Some(pw) = conv::PackedQConv::pack_variant(v, 32, 3, 3, 3, &wt) else { continue };
        g.bench_function(BenchmarkId::new(v.name, "stem224x224x3s2"), |b| {
            b.iter(|| conv::qconv(&s, black_box(&input), 3, &pw, &bias, &rq, &mut out, 0..112))
        });
    }
    let fin: Vec<f32> = input.iter().map(|&x| x as f32 * 0.02).collect();
    let fw: Vec<f32> = wt.iter().map(|&x| x as f32 * 0.01).collect();
    let pw = stairnet_ops::f32::conv::PackedConv::pack(Isa::detect(), 32, 3, 3, 3, &fw);
    let mut fout = vec![0f32; 112 * 112 * 32];
    let fb = vec![0.1f32; 32];
    g.bench_function(
        BenchmarkId::new(format!("f32 baseline {}", pw.variant().name), "stem224x224x3s2"),
        |b| {
            b.iter(|| {
                stairnet_ops::f32::conv::conv2d(
                    &s,
                    black_box(&fin),
                    &pw,
                    &fb,
                    Activation::Relu6,
                    &mut fout,
                    0..112,
                )
            })
        },
    );
    g.finish();
}

/// Element-wise ops on MobileNetV2 sizes, reference (`scalar`) against the host's best path.
fn bench_elementwise(cr: &mut Criterion) {
    let mut g = cr.benchmark_group("i8_elementwise");
    let n = 56 * 56 * 24;
    let a = bytes(n, 5);
    let b = bytes(n, 6);
    let mut out = vec![0i8; n];
    let qa = QuantParams { scale: 0.05, zero_point: -3 };
    let qb = QuantParams { scale: 0.07, zero_point: 4 };
    let qo = QuantParams { scale: 0.09, zero_point: -1 };
    let ap = AddParams::new(qa, qb, qo, 20, -128, 127, Rounding::Double);
    let fx: Vec<f32> = a.iter().map(|&x| x as f32 * 0.013).collect();
    let lutv = lut::Lut8::hard_swish(qa, qo);
    g.throughput(Throughput::Elements(n as u64));
    for isa in [Isa::Scalar, Isa::detect()] {
        let id = format!("56x56x24/{}", isa.suffix());
        g.bench_function(BenchmarkId::new("qadd", &id), |bch| {
            bch.iter(|| elementwise::qadd_isa(isa, black_box(&a), &b, &mut out, &ap))
        });
        g.bench_function(BenchmarkId::new("lut_hard_swish", &id), |bch| {
            bch.iter(|| lutv.apply_isa(isa, black_box(&a), &mut out))
        });
        g.bench_function(BenchmarkId::new("quantize_i8", &id), |bch| {
            bch.iter(|| quantize::quantize_i8_isa(isa, black_box(&fx), qa, &mut out))
        });
    }
    // The model input: NCHW 3x224x224 f32 into NHWC int8, values on a 1/127.5 grid whose
    // quotients are often exact half-integers (the tie-breaking case).
    let img: Vec<f32> = (0..3 * 224 * 224).map(|i| ((i * 7919) % 255) as f32 / 127.5 - 1.0).collect();
    let qi = QuantParams { scale: 2.0 / 255.0, zero_point: -1 };
    let mut qimg = vec![0i8; img.len()];
    for isa in [Isa::Scalar, Isa::detect()] {
        let id = format!("3x224x224/{}", isa.suffix());
        g.throughput(Throughput::Elements(img.len() as u64));
        g.bench_function(BenchmarkId::new("quantize_nchw_to_nhwc_i8", &id), |bch| {
            bch.iter(|| {
                quantize::quantize_nchw_to_nhwc_i8_isa(isa, black_box(&img), 3, 224 * 224, qi, &mut qimg)
            })
        });
    }
    let mp = pool::MeanParams::new(qa, qo, 49, Rounding::Double);
    let x = bytes(49 * 1280, 7);
    let mut o = vec![0i8; 1280];
    g.bench_function(BenchmarkId::new("qmean", "7x7x1280"), |bch| {
        bch.iter(|| pool::qmean(49, 1280, black_box(&x), &mut o, &mp))
    });
    g.finish();
}

criterion_group!(group, bench_dwconv, bench_stem, bench_elementwise);
criterion_main!(group);
