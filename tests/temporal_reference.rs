//! MobileNetV2 + LSTM over 5 frames against PyTorch (tools/reference/make_temporal.py):
//! whole sequences, seq2one and seq2seq, from one state_dict. Tolerance 1e-4 of
//! max|reference| (f32 arithmetic; the weights are the exact stored values).

use stairnet::engine::weight_file::{write_atomic, DType, TensorToWrite, WeightFile};
use stairnet::engine::{Model, SessionOptions, Tensor};
use stairnet::models::temporal::{build_mobilenetv2_lstm, Mode};
use stairnet::models::{build, BuildOptions};
use stairnet::ops::Isa;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

const TOL: f32 = 1e-4;
const CASE: &str = "tmp_mnv2_w035_lstm_48x40_t5_b2";

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// The full state_dict as `save_file(model.state_dict())` writes it: the committed
/// backbone weights under `backbone.` (classifier dropped) plus the case's head.
fn joined_weights(dir: &Path) -> WeightFile {
    let head = WeightFile::read(&fixtures().join(CASE).join("head.safetensors")).unwrap();
    let backbone_case = head.metadata().get("backbone").unwrap().clone();
    let bb = WeightFile::read(&fixtures().join(backbone_case).join("weights.safetensors")).unwrap();
    let names: Vec<String> = bb
        .tensors()
        .iter()
        .filter(|t| !t.name.starts_with("classifier."))
        .map(|t| format!("backbone.{}", t.name))
        .collect();
    let mut list: Vec<TensorToWrite> = bb
        .tensors()
        .iter()
        .filter(|t| !t.name.starts_with("classifier."))
        .zip(&names)
        .map(|(t, n)| TensorToWrite { name: n, dtype: t.dtype, shape: &t.shape, data: &t.data })
        .collect();
    list.extend(head.tensors().iter().map(|t| TensorToWrite {
        name: &t.name,
        dtype: t.dtype,
        shape: &t.shape,
        data: &t.data,
    }));
    assert!(list.iter().any(|t| t.dtype == DType::F16), "head stored as f16");
    let meta: BTreeMap<String, String> = head
        .metadata()
        .iter()
        .filter(|(k, _)| *k != "backbone")
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let path = dir.join("w.safetensors");
    write_atomic(&path, &list, &meta).unwrap();
    WeightFile::read(&path).unwrap()
}

fn rel_err(a: &[f32], r: &[f32]) -> f32 {
    assert_eq!(a.len(), r.len());
    let scale = r.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(f32::MIN_POSITIVE);
    a.iter().zip(r).fold(0.0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

#[test]
fn mobilenetv2_lstm_matches_pytorch_for_whole_sequences() {
    let tmp = std::env::temp_dir().join(format!("stairnet-temporal-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let file = joined_weights(&tmp);
    let io = WeightFile::read(&fixtures().join(CASE).join("io.safetensors")).unwrap();
    let input = io.get("input").unwrap();
    assert_eq!(input.shape.len(), 5, "[N, T, 3, H, W]");
    let x = Tensor::new(input.shape.clone(), input.to_f32().unwrap()).unwrap();
    // seq2one from metadata, through the generic builder.
    let m1: Arc<Model> = Arc::new(build(None, &file, &BuildOptions::default()).unwrap());
    assert_eq!(m1.info().arch, "mobilenetv2_100_lstm");
    for (mode, key) in [(Mode::Seq2One, "output_seq2one"), (Mode::Seq2Seq, "output_seq2seq")] {
        let model = match mode {
            Mode::Seq2One => Arc::clone(&m1),
            Mode::Seq2Seq => Arc::new(
                build_mobilenetv2_lstm(&file, "mobilenetv2_100_lstm", Some(mode), Isa::detect()).unwrap(),
            ),
        };
        let want = io.get(key).unwrap();
        let mut outs = Vec::new();
        for threads in [1, 2] {
            let mut s = model.session(SessionOptions { threads, ..Default::default() }).unwrap();
            let y = s.run(&x).unwrap();
            assert_eq!(y.shape(), &want.shape[..], "{key}");
            let e = rel_err(y.data(), &want.to_f32().unwrap());
            assert!(e <= TOL, "{key}, {threads} thread(s): {e:.3e} of max|reference|");
            println!("{key} {threads} thread(s): {e:.2e}");
            outs.push(y);
        }
        assert_eq!(outs[0], outs[1], "{key}: 1 vs 2 threads bit-identical");
        // Localise: the per-frame features and the LSTM outputs.
        let mut s = model.session(SessionOptions { threads: 1, ..Default::default() }).unwrap();
        let (_, taps) = s.run_capture(&x, &["sequence", "lstm.l1"]).unwrap();
        for (tap, name) in taps.iter().zip(["act.features", "act.lstm"]) {
            let r = io.get(name).unwrap();
            assert_eq!(tap.shape(), &r.shape[..], "{name}");
            let e = rel_err(tap.data(), &r.to_f32().unwrap());
            assert!(e <= TOL, "{name}: {e:.3e}");
        }
    }
    // Parameters as PyTorch counts them: backbone + both LSTM layers (two bias vectors each) + fc.
    let head = WeightFile::read(&fixtures().join(CASE).join("head.safetensors")).unwrap();
    let head_params: u64 = head.tensors().iter().map(|t| t.shape.iter().product::<usize>() as u64).sum();
    let bb = WeightFile::read(&fixtures().join("mnv2_timm_w035_64x48_b2_f32").join("weights.safetensors"))
        .unwrap();
    let bb_params: u64 = bb
        .tensors()
        .iter()
        .filter(|t| {
            !t.name.starts_with("classifier.")
                && !t.name.contains("running_")
                && !t.name.contains("num_batches")
        })
        .map(|t| t.shape.iter().product::<usize>() as u64)
        .sum();
    assert_eq!(m1.info().params, bb_params + head_params);
    std::fs::remove_dir_all(&tmp).ok();
}

#[test]
fn bad_temporal_inputs_and_weights_are_typed_errors() {
    let tmp = std::env::temp_dir().join(format!("stairnet-temporal-bad-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let file = joined_weights(&tmp);
    let model = Arc::new(build(None, &file, &BuildOptions::default()).unwrap());
    let mut s = model.session(SessionOptions { threads: 1, ..Default::default() }).unwrap();
    // An image where a clip is expected, T = 0, a wrong channel count.
    for shape in [vec![1, 3, 48, 40], vec![1, 0, 3, 48, 40], vec![1, 5, 4, 48, 40]] {
        let n: usize = shape.iter().product();
        let r = s.run(&Tensor::new(shape.clone(), vec![0.5; n]).unwrap());
        assert!(matches!(r, Err(stairnet::engine::Error::InputShape { .. })), "{shape:?}: {r:?}");
    }
    std::fs::remove_dir_all(&tmp).ok();
}
