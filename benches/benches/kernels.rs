//! Per-op kernel benches over MobileNetV2 1.0 / 224 layer shapes: every variant this CPU
//! supports side by side, ids `op/variant/shape`, throughput in multiply-accumulates
//! (criterion's "elem/s" is MAC/s; GFLOP/s = 2 x Gelem/s).

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use stairnet_ops::f32::attention;
use stairnet_ops::f32::conv::{self, ConvShape, PackedConv};
use stairnet_ops::f32::dwconv::{self, DwShape, PackedDw};
use stairnet_ops::f32::gemm::{self, Epilogue, PackedB};
use stairnet_ops::f32::pool;
use stairnet_ops::pad::conv_out_len;
use stairnet_ops::{Activation, Pad4};
use std::time::Duration;

/// Deterministic filler in [-1, 1).
fn values(len: usize, seed: u32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2_654_435_761).max(1);
    (0..len)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s >> 8) as f32 / (1u32 << 23) as f32 - 1.0
        })
        .collect()
}

/// `wide` compiles to the build's target features; say which width it got.
fn wide_label() -> &'static str {
    if cfg!(target_feature = "avx") {
        "f32x8-avx"
    } else if cfg!(target_feature = "sse2") {
        "f32x8-sse2x2"
    } else {
        "f32x8-portable"
    }
}

/// Bench id of a variant: its name, plus the width for `wide`.
fn label(name: &str, isa: stairnet_ops::Isa) -> String {
    if isa == stairnet_ops::Isa::Wide {
        format!("{name}[{}]", wide_label())
    } else {
        name.to_string()
    }
}

/// MobileNetV2 pointwise and dense shapes `(m, k, n)`.
const GEMM_SHAPES: &[(usize, usize, usize)] = &[
    (12544, 32, 16),
    (12544, 16, 96),
    (3136, 24, 144),
    (3136, 144, 24),
    (784, 32, 192),
    (196, 64, 384),
    (196, 384, 64),
    (196, 576, 96),
    (49, 160, 960),
    (49, 960, 160),
    (49, 320, 1280),
    (1, 1280, 4),
];

fn bench_gemm(c: &mut Criterion) {
    let mut g = c.benchmark_group("gemm");
    g.measurement_time(Duration::from_secs(1)).warm_up_time(Duration::from_millis(200)).sample_size(20);
    for &(m, k, n) in GEMM_SHAPES {
        let a = values(m * k, 1);
        let b = values(k * n, 2);
        let bias = values(n, 3);
        let mut out = vec![0.0f32; m * n];
        g.throughput(Throughput::Elements((m * k * n) as u64));
        for v in gemm::VARIANTS {
            let Some(pb) = PackedB::pack_variant(v, k, n, &b) else { continue };
            let epi = Epilogue { bias: Some(&bias), residual: None, act: Activation::Relu6, scale: None };
            let id = BenchmarkId::new(label(v.name, v.isa), format!("m{m}_k{k}_n{n}"));
            g.bench_function(id, |bch| bch.iter(|| gemm::gemm(m, black_box(&a), k, &pb, &mut out, n, &epi)));
        }
    }
    g.finish();
}

/// MobileNetV2 depthwise layers `(input h = w, channels, kernel, stride)`, plus one 5x5, two
/// square stand-ins for the few-row bands of the fused blocks (data in L2) and a MobileViT-XS
/// 3x3 layer.
const DW_SHAPES: &[(usize, usize, usize, usize)] = &[
    (112, 32, 3, 1),
    (112, 96, 3, 2),
    (56, 144, 3, 1),
    (56, 144, 3, 2),
    (28, 192, 3, 1),
    (28, 192, 3, 2),
    (14, 384, 3, 1),
    (14, 576, 3, 1),
    (14, 576, 3, 2),
    (7, 960, 3, 1),
    (28, 120, 5, 1),
    (12, 144, 3, 1),
    (8, 576, 3, 1),
    (32, 96, 3, 1),
];

/// The depthwise shape PyTorch's MobileNetV2 uses (`k / 2` padding on every side).
pub fn dw_shape(h: usize, c: usize, k: usize, stride: usize) -> DwShape {
    let pad = Pad4::same(k / 2);
    let oh = conv_out_len(h, k, stride, pad.top, pad.bottom).unwrap();
    DwShape { h, w: h, c, kh: k, kw: k, sh: stride, sw: stride, pad, oh, ow: oh }
}

fn bench_dwconv(c: &mut Criterion) {
    let mut g = c.benchmark_group("dwconv");
    g.measurement_time(Duration::from_secs(1)).warm_up_time(Duration::from_millis(200)).sample_size(20);
    for &(h, ch, k, stride) in DW_SHAPES {
        let s = dw_shape(h, ch, k, stride);
        let input = values(h * h * ch, 1);
        let w = values(ch * k * k, 2);
        let bias = values(ch, 3);
        let mut out = vec![0.0f32; s.oh * s.ow * ch];
        g.throughput(Throughput::Elements((s.oh * s.ow * ch * k * k) as u64));
        for v in dwconv::VARIANTS {
            let Some(pw) = PackedDw::pack_variant(v, ch, k, k, &w) else { continue };
            let id = BenchmarkId::new(label(v.name, v.isa), format!("h{h}_c{ch}_k{k}_s{stride}"));
            g.bench_function(id, |bch| {
                bch.iter(|| {
                    dwconv::dwconv(
                        &s,
                        black_box(&input),
                        &pw,
                        &bias,
                        Activation::Relu6,
                        None,
                        &mut out,
                        0..s.oh,
                    )
                })
            });
        }
    }
    g.finish();
}

/// Dense convolutions `(input h = w, cin, cout, stride)`, all 3x3 with padding 1: the
/// MobileNetV2 stem, the MobileViT-XS stem, and MobileViT-XS's `conv_kxk` (C -> C) and
/// `conv_fusion` (2C -> C) layers at 32x32, 16x16 and 8x8.
const CONV_SHAPES: &[(&str, usize, usize, usize, usize)] = &[
    ("mnv2_stem", 224, 3, 32, 2),
    ("mvit_stem", 256, 3, 16, 2),
    ("mvit_kxk", 32, 48, 48, 1),
    ("mvit_kxk", 16, 64, 64, 1),
    ("mvit_kxk", 8, 80, 80, 1),
    ("mvit_fusion", 32, 96, 48, 1),
    ("mvit_fusion", 16, 128, 64, 1),
    ("mvit_fusion", 8, 160, 80, 1),
];

fn bench_conv(c: &mut Criterion) {
    let mut g = c.benchmark_group("conv");
    g.measurement_time(Duration::from_secs(1)).warm_up_time(Duration::from_millis(200)).sample_size(20);
    for &(name, h, cin, cout, stride) in CONV_SHAPES {
        let pad = Pad4::same(1);
        let oh = conv_out_len(h, 3, stride, 1, 1).unwrap();
        let s = ConvShape {
            h,
            w: h,
            cin,
            cout,
            groups: 1,
            kh: 3,
            kw: 3,
            sh: stride,
            sw: stride,
            pad,
            oh,
            ow: oh,
        };
        let input = values(h * h * cin, 1);
        let w = values(cout * cin * 9, 2);
        let bias = values(cout, 3);
        let mut out = vec![0.0f32; oh * oh * cout];
        g.throughput(Throughput::Elements((oh * oh * cout * cin * 9) as u64));
        for v in conv::VARIANTS {
            let Some(pw) = PackedConv::pack_variant(v, cout, cin, 3, 3, &w) else { continue };
            let id =
                BenchmarkId::new(label(v.name, v.isa), format!("{name}_h{h}_cin{cin}_cout{cout}_s{stride}"));
            g.bench_function(id, |b| {
                b.iter(|| conv::conv2d(&s, black_box(&input), &pw, &bias, Activation::Relu6, &mut out, 0..oh))
            });
        }
    }
    g.finish();
}

fn bench_pool(c: &mut Criterion) {
    let mut g = c.benchmark_group("global_avg_pool");
    g.measurement_time(Duration::from_secs(1)).warm_up_time(Duration::from_millis(200)).sample_size(20);
    let input = values(49 * 1280, 1);
    let mut out = vec![0.0f32; 1280];
    g.throughput(Throughput::Elements(49 * 1280));
    for v in pool::VARIANTS {
        if !v.is_supported() {
            continue;
        }
        let id = BenchmarkId::new(label(v.name, v.isa), "hw49_c1280");
        g.bench_function(id, |b| {
            b.iter(|| pool::global_avg_pool_variant(v, 49, 1280, black_box(&input), &mut out))
        });
    }
    g.finish();
}

/// The input interleave (3 planes of 224x224 to NHWC pixels), reference and AVX-512.
fn bench_layout(c: &mut Criterion) {
    use stairnet_ops::f32::layout;
    let mut g = c.benchmark_group("rgb_planes_to_pixels");
    g.measurement_time(Duration::from_secs(1)).warm_up_time(Duration::from_millis(200)).sample_size(20);
    let hw = 224 * 224;
    let planes = values(3 * hw, 3);
    let (r, rest) = planes.split_at(hw);
    let (gr, b) = rest.split_at(hw);
    let mut out = vec![0.0f32; 3 * hw];
    g.throughput(Throughput::Elements(3 * hw as u64));
    g.bench_function(BenchmarkId::new("f32_rgb_scalar", "224x224"), |bn| {
        bn.iter(|| layout::rgb_planes_to_pixels(black_box(r), gr, b, &mut out))
    });
    if stairnet_ops::Isa::Avx512.is_supported() {
        g.bench_function(BenchmarkId::new("f32_rgb_permute_avx512", "224x224"), |bn| {
            bn.iter(|| {
                layout::rgb_planes_to_pixels_isa(stairnet_ops::Isa::Avx512, black_box(r), gr, b, &mut out)
            })
        });
    }
    g.finish();
}

/// MobileViT-XS attention shapes `(n, d, heads)` (256x256 input: stages 3, 4, 5).
const ATTENTION_SHAPES: &[(usize, usize, usize)] = &[(256, 96, 4), (64, 120, 4), (16, 144, 4)];

fn bench_attention(c: &mut Criterion) {
    let mut g = c.benchmark_group("attention");
    g.measurement_time(Duration::from_secs(1)).warm_up_time(Duration::from_millis(200)).sample_size(20);
    for &(n, d, heads) in ATTENTION_SHAPES {
        let qkv = values(n * 3 * d, 1);
        let mut sc = vec![0.0f32; attention::scratch_len(n, d, heads)];
        let mut out = vec![0.0f32; n * d];
        // q k^T and p v, including the per-sequence `prepare`.
        g.throughput(Throughput::Elements((2 * n * n * d) as u64));
        for isa in [
            stairnet_ops::Isa::Scalar,
            stairnet_ops::Isa::Wide,
            stairnet_ops::Isa::Avx2,
            stairnet_ops::Isa::Avx512,
        ] {
            if !isa.is_supported() {
                continue;
            }
            let id = BenchmarkId::new(
                label(attention::VARIANT_NAMES[isa.level() as usize], isa),
                format!("n{n}_d{d}_h{heads}"),
            );
            g.bench_function(id, |b| {
                b.iter(|| {
                    attention::prepare(n, d, heads, black_box(&qkv), &mut sc);
                    attention::attend_isa(isa, n, d, heads, &qkv, &sc, &mut out, 0..n)
                })
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench_gemm, bench_dwconv, bench_conv, bench_pool, bench_layout, bench_attention);
criterion_main!(benches);
