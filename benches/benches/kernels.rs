//! Per-op kernel benches over MobileNetV2 1.0 / 224 layer shapes: every variant this CPU
//! supports side by side, ids `op/variant/shape`, throughput in multiply-accumulates
//! (criterion's "elem/s" is MAC/s; GFLOP/s = 2 x Gelem/s).

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use stairnet_ops::f32::gemm::{self, Epilogue, PackedB};
use stairnet_ops::Activation;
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
    g.measurement_time(Duration::from_secs(2)).warm_up_time(Duration::from_millis(300)).sample_size(20);
    for &(m, k, n) in GEMM_SHAPES {
        let a = values(m * k, 1);
        let b = values(k * n, 2);
        let bias = values(n, 3);
        let mut out = vec![0.0f32; m * n];
        g.throughput(Throughput::Elements((m * k * n) as u64));
        for v in gemm::VARIANTS {
            let Some(pb) = PackedB::pack_variant(v, k, n, &b) else { continue };
            let epi = Epilogue { bias: Some(&bias), residual: None, act: Activation::Relu6 };
            let id = BenchmarkId::new(label(v.name, v.isa), format!("m{m}_k{k}_n{n}"));
            g.bench_function(id, |bch| bch.iter(|| gemm::gemm(m, black_box(&a), k, &pb, &mut out, n, &epi)));
        }
    }
    g.finish();
}

criterion_group!(benches, bench_gemm);
criterion_main!(benches);
