//! Whole-model latency, batch 1, on the bundled reference weights: MobileNetV2 at 224
//! (fused blocks and layer by layer, 1 and 2 threads), MobileNetV1-0.25 at 96, and
//! MobileViT-XXS at 256 and 224. Ids: `model/<arch>/<size>/<threads>t[/unfused]`.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use stairnet::engine::weight_file::WeightFile;
use stairnet::engine::{Model, SessionOptions, Tensor};
use stairnet::models::{build, BuildOptions};
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

fn load(case: &str) -> Arc<Model> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/fixtures")
        .join(case)
        .join("weights.safetensors");
    let file = WeightFile::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    Arc::new(build(None, &file, &BuildOptions::default()).unwrap_or_else(|e| panic!("{case}: {e}")))
}

fn input(size: usize) -> Tensor {
    let n = 3 * size * size;
    Tensor::new(vec![1, 3, size, size], (0..n).map(|i| ((i * 7919) % 255) as f32 / 127.5 - 1.0).collect())
        .unwrap()
}

fn bench_model(c: &mut Criterion, case: &str, size: usize, variants: &[(usize, bool)]) {
    let model = load(case);
    let arch = model.info().arch.clone();
    let macs = model.plan(1, size, size).unwrap();
    let total = macs.macs() + macs.attention_macs();
    let mut g = c.benchmark_group(format!("model/{arch}"));
    g.throughput(Throughput::Elements(total));
    g.measurement_time(Duration::from_secs(3)).sample_size(30);
    let x = input(size);
    for &(threads, no_fusion) in variants {
        let mut s = model.session(SessionOptions { threads, no_fusion, ..Default::default() }).unwrap();
        let mut out = vec![0.0f32; model.num_classes()];
        s.run_into(x.shape(), x.data(), &mut out).unwrap();
        let id = format!("{size}/{threads}t{}", if no_fusion { "/unfused" } else { "" });
        g.bench_function(id, |b| b.iter(|| s.run_into(x.shape(), x.data(), &mut out).unwrap()));
    }
    g.finish();
}

fn models(c: &mut Criterion) {
    bench_model(c, "mnv2_timm_w100_224_f16", 224, &[(1, false), (1, true), (2, false), (2, true)]);
    bench_model(c, "mnv1_timm_w025_96_f16", 96, &[(1, false), (1, true), (2, false)]);
    bench_model(c, "mvit_xxs_256_f16", 256, &[(1, false), (2, false)]);
    bench_model(c, "mvit_xxs_256_f16", 224, &[(1, false)]);
    bench_model(c, "mvit_xs_64_f16", 256, &[(1, false), (2, false)]);
}

criterion_group!(benches, models);
criterion_main!(benches);
