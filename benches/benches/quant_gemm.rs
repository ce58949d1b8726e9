//! int8 GEMM (`stairnet_ops::quant::gemm`) over MobileNetV2 int8 pointwise / dense shapes: every
//! variant this CPU supports side by side, ids `qgemm/variant/shape` (int8 output, per-channel
//! requantisation) and `qgemm_f32/variant/shape` (hybrid float epilogue); throughput in
//! multiply-accumulates (criterion's "elem/s" is MAC/s).

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use stairnet_ops::quant::gemm::{self, HybridEpilogue, PackedQB, QAdd, QEpilogue};
use stairnet_ops::quant::{AddParams, QuantParams, Requant, Rounding};
use stairnet_ops::Activation;
use std::time::Duration;

/// Deterministic int8 filler.
fn bytes(len: usize, seed: u32) -> Vec<i8> {
    let mut s = seed.wrapping_mul(2_654_435_761).max(1);
    (0..len)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s >> 24) as i8
        })
        .collect()
}

/// MobileNetV2 int8 shapes `(m, k, n, residual add)`: expansions, projections (with the block's
/// residual add where MobileNetV2 has one), the last 1x1 and the classifier.
const SHAPES: &[(usize, usize, usize, bool)] = &[
    (12544, 32, 16, false),
    (12544, 16, 96, false),
    (3136, 24, 144, false),
    (3136, 144, 24, true),
    (784, 32, 192, false),
    (784, 192, 32, true),
    (196, 384, 64, true),
    (196, 576, 96, true),
    (49, 960, 160, true),
    (49, 160, 960, false),
    (49, 320, 1280, false),
    (1, 1280, 1000, false),
];

fn bench_qgemm(c: &mut Criterion) {
    let mut g = c.benchmark_group("qgemm");
    g.measurement_time(Duration::from_secs(1)).warm_up_time(Duration::from_millis(200)).sample_size(20);
    for &(m, k, n, add) in SHAPES {
        let a = bytes(m * k, 1);
        let w: Vec<i8> = bytes(n * k, 2).into_iter().map(|x| x.max(-127)).collect();
        let bias: Vec<i32> = bytes(n, 3).into_iter().map(|x| x as i32 * 100).collect();
        let real: Vec<f64> = (0..n).map(|j| 1e-3 * (1.0 + (j % 7) as f64 / 7.0)).collect();
        // Expansions end in ReLU6, whose int8 output has zp = -128 (range [0, 6]);
        // projections are linear.
        let zp_out = if n > k { -128 } else { -3 };
        let requant = Requant::new(&real, zp_out, -128, 127, Rounding::Double);
        let q = |zp| QuantParams { scale: 0.05, zero_point: zp };
        let params = AddParams::new(
            q(-3),
            q(5),
            QuantParams { scale: 0.07, zero_point: 1 },
            20,
            -128,
            127,
            Rounding::Double,
        );
        let res = bytes(m * n, 4);
        let mut out = vec![0i8; m * n];
        g.throughput(Throughput::Elements((m * k * n) as u64));
        for v in gemm::VARIANTS {
            let Some(pb) = PackedQB::pack_variant(v, n, k, &w) else { continue };
            let ep = QEpilogue {
                bias: &bias,
                zp_in: -7,
                requant: &requant,
                add: add.then_some(QAdd { residual: &res, ld: n, params: &params }),
            };
            let suffix = if add { "_add" } else { "" };
            let id = BenchmarkId::new(v.name, format!("m{m}_k{k}_n{n}{suffix}"));
            g.bench_function(id, |b| b.iter(|| gemm::qgemm(m, black_box(&a), k, &pb, &mut out, n, &ep)));
        }
    }
    g.finish();
}

fn bench_qgemm_f32(c: &mut Criterion) {
    let mut g = c.benchmark_group("qgemm_f32");
    g.measurement_time(Duration::from_secs(1)).warm_up_time(Duration::from_millis(200)).sample_size(20);
    for &(m, k, n) in &[(3136, 24, 144), (196, 384, 64), (49, 320, 1280), (1, 1280, 1000)] {
        let a = bytes(m * k, 1);
        let w = bytes(n * k, 2);
        let w_scale = vec![0.01f32; n];
        let bias = vec![0.5f32; n];
        let mut out = vec![0.0f32; m * n];
        g.throughput(Throughput::Elements((m * k * n) as u64));
        for v in gemm::VARIANTS {
            let Some(pb) = PackedQB::pack_variant(v, n, k, &w) else { continue };
            let ep = HybridEpilogue {
                a_scale: 0.02,
                a_zp: 0,
                w_scale: &w_scale,
                bias: &bias,
                residual: None,
                act: Activation::Relu6,
            };
            let id = BenchmarkId::new(v.name, format!("m{m}_k{k}_n{n}"));
            g.bench_function(id, |b| b.iter(|| gemm::qgemm_f32(m, black_box(&a), k, &pb, &mut out, n, &ep)));
        }
    }
    g.finish();
}

criterion_group!(group, bench_qgemm, bench_qgemm_f32);
criterion_main!(group);
