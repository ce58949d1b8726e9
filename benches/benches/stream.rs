//! Per-frame streaming latency of the temporal models against their backbone alone, in one
//! run: `mobilenetv2_100_lstm` (hidden 128, the ARCHITECTURES.md §6 default, window 5 and
//! recurrent) on the bundled MobileNetV2 1.0 weights at 224, beside `mobilenetv2_100` on the
//! same weights. The LSTM and fc weights are seeded values (speed does not depend on them).
//! Ids: `stream/<model>/<mode>/<threads>t`.

use criterion::{criterion_group, criterion_main, Criterion};
use stairnet::engine::weight_file::{write_atomic, DType, TensorToWrite, WeightFile};
use stairnet::engine::{Model, SessionOptions, Tensor};
use stairnet::models::temporal::{build_lstm, Backbone, Mode};
use stairnet::models::{build, BuildOptions};
use stairnet::ops::Isa;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

const HIDDEN: usize = 128;

fn seeded(len: usize, seed: u64, scale: f32) -> Vec<u8> {
    let mut s = seed;
    (0..len)
        .flat_map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((((s >> 40) as f32) / (1u64 << 24) as f32 - 0.5) * scale).to_le_bytes()
        })
        .collect()
}

/// The bundled MobileNetV2 weights under `backbone.` plus a seeded LSTM head.
fn temporal_file() -> (WeightFile, WeightFile) {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/fixtures/mnv2_timm_w100_224_f16/weights.safetensors");
    let bb = WeightFile::read(&p).unwrap();
    let f = bb.get("conv_head.weight").unwrap().shape[0];
    let g = 4 * HIDDEN;
    let head: Vec<(String, Vec<usize>, Vec<u8>)> = vec![
        ("lstm.weight_ih_l0".into(), vec![g, f], seeded(g * f, 1, 0.05)),
        ("lstm.weight_hh_l0".into(), vec![g, HIDDEN], seeded(g * HIDDEN, 2, 0.1)),
        ("lstm.bias_ih_l0".into(), vec![g], seeded(g, 3, 0.2)),
        ("lstm.bias_hh_l0".into(), vec![g], seeded(g, 4, 0.2)),
        ("fc.weight".into(), vec![4, HIDDEN], seeded(4 * HIDDEN, 5, 0.5)),
        ("fc.bias".into(), vec![4], seeded(4, 6, 0.1)),
    ];
    let names: Vec<String> = bb.tensors().iter().map(|t| format!("backbone.{}", t.name)).collect();
    let mut list: Vec<TensorToWrite> = bb
        .tensors()
        .iter()
        .zip(&names)
        .filter(|(t, _)| !t.name.starts_with("classifier."))
        .map(|(t, n)| TensorToWrite { name: n, dtype: t.dtype, shape: &t.shape, data: &t.data })
        .collect();
    list.extend(head.iter().map(|(n, s, d)| TensorToWrite { name: n, dtype: DType::F32, shape: s, data: d }));
    let dir = std::env::temp_dir().join(format!("stairnet-bench-stream-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("w.safetensors");
    let meta = BTreeMap::from([("arch".to_string(), "mobilenetv2_100_lstm".to_string())]);
    write_atomic(&path, &list, &meta).unwrap();
    let file = WeightFile::read(&path).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    (file, bb)
}

fn frame(size: usize) -> Tensor {
    let n = 3 * size * size;
    Tensor::new(vec![1, 3, size, size], (0..n).map(|i| ((i * 7919) % 255) as f32 / 127.5 - 1.0).collect())
        .unwrap()
}

fn streams(c: &mut Criterion) {
    let (file, bb) = temporal_file();
    let plain: Arc<Model> = Arc::new(build(Some("mobilenetv2_100"), &bb, &BuildOptions::default()).unwrap());
    let x = frame(224);
    let mut g = c.benchmark_group("stream");
    g.measurement_time(Duration::from_secs(4)).sample_size(40);
    for threads in [1, 2] {
        let opts = SessionOptions { threads, ..Default::default() };
        let mut s = plain.session(opts).unwrap();
        let mut out = vec![0.0f32; plain.num_classes()];
        s.run_into(x.shape(), x.data(), &mut out).unwrap();
        g.bench_function(format!("mobilenetv2_100/image/{threads}t"), |b| {
            b.iter(|| s.run_into(x.shape(), x.data(), &mut out).unwrap())
        });
        for (mode, name) in [(Mode::Seq2One, "window5"), (Mode::Seq2Seq, "recurrent")] {
            let m =
                build_lstm(&file, "mobilenetv2_100_lstm", Backbone::MobileNetV2, Some(mode), Isa::detect());
            let mut st = m.unwrap().stream(opts).unwrap();
            for _ in 0..6 {
                st.push(&x).unwrap();
            }
            g.bench_function(format!("mobilenetv2_100_lstm/{name}/{threads}t"), |b| {
                b.iter(|| st.push(&x).unwrap())
            });
        }
    }
    g.finish();
}

criterion_group!(benches, streams);
criterion_main!(benches);
