//! MobileNetV2 + LSTM over 5 frames against PyTorch (tools/reference/make_temporal.py):
//! whole sequences, seq2one and seq2seq, from one state_dict. Tolerance 1e-4 of
//! max|reference| (f32 arithmetic; the weights are the exact stored values).

use stairnet::engine::weight_file::{write_atomic, DType, TensorToWrite, WeightFile};
use stairnet::engine::{Model, SessionOptions, Tensor};
use stairnet::models::temporal::{build_lstm, Backbone, Mode};
use stairnet::models::{build, BuildOptions};
use stairnet::ops::Isa;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

const TOL: f32 = 1e-4;
/// Cases: (directory, name of the last LSTM node, backbone).
const CASES: [(&str, &str, Backbone); 2] = [
    ("tmp_mnv2_w035_lstm_48x40_t5_b2", "lstm.l1", Backbone::MobileNetV2),
    ("tmp_mvit_xxs_lstm_64_t5", "lstm.l0", Backbone::MobileVit),
];

/// Tensors of the backbone fixture that a `num_classes=0` backbone does not have.
fn is_head(name: &str) -> bool {
    name.starts_with("classifier.") || name.starts_with("head.fc.")
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// The full state_dict as `save_file(model.state_dict())` writes it: the committed
/// backbone weights under `backbone.` (classifier dropped) plus the case's head.
fn joined_weights(case: &str, dir: &Path) -> WeightFile {
    let head = WeightFile::read(&fixtures().join(case).join("head.safetensors")).unwrap();
    let backbone_case = head.metadata().get("backbone").unwrap().clone();
    let bb = WeightFile::read(&fixtures().join(backbone_case).join("weights.safetensors")).unwrap();
    let names: Vec<String> =
        bb.tensors().iter().filter(|t| !is_head(&t.name)).map(|t| format!("backbone.{}", t.name)).collect();
    let mut list: Vec<TensorToWrite> = bb
        .tensors()
        .iter()
        .filter(|t| !is_head(&t.name))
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
    let path = dir.join(format!("{case}.safetensors"));
    write_atomic(&path, &list, &meta).unwrap();
    WeightFile::read(&path).unwrap()
}

fn rel_err(a: &[f32], r: &[f32]) -> f32 {
    assert_eq!(a.len(), r.len());
    let scale = r.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(f32::MIN_POSITIVE);
    a.iter().zip(r).fold(0.0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

#[test]
fn lstm_models_match_pytorch_for_whole_sequences() {
    for (case, last_lstm, backbone) in CASES {
        whole_sequences(case, last_lstm, backbone);
    }
}

fn whole_sequences(case: &str, last_lstm: &str, backbone: Backbone) {
    let tmp = std::env::temp_dir().join(format!("stairnet-temporal-{}-{case}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let file = joined_weights(case, &tmp);
    let io = WeightFile::read(&fixtures().join(case).join("io.safetensors")).unwrap();
    let input = io.get("input").unwrap();
    assert_eq!(input.shape.len(), 5, "[N, T, 3, H, W]");
    let x = Tensor::new(input.shape.clone(), input.to_f32().unwrap()).unwrap();
    // seq2one from metadata, through the generic builder.
    let m1: Arc<Model> = Arc::new(build(None, &file, &BuildOptions::default()).unwrap());
    assert_eq!(m1.info().arch, file.metadata()["arch"]);
    for (mode, key) in [(Mode::Seq2One, "output_seq2one"), (Mode::Seq2Seq, "output_seq2seq")] {
        let model = match mode {
            Mode::Seq2One => Arc::clone(&m1),
            Mode::Seq2Seq => {
                Arc::new(build_lstm(&file, &m1.info().arch, backbone, Some(mode), Isa::detect()).unwrap())
            }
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
        let (_, taps) = s.run_capture(&x, &["sequence", last_lstm]).unwrap();
        for (tap, name) in taps.iter().zip(["act.features", "act.lstm"]) {
            let r = io.get(name).unwrap();
            assert_eq!(tap.shape(), &r.shape[..], "{name}");
            let e = rel_err(tap.data(), &r.to_f32().unwrap());
            assert!(e <= TOL, "{name}: {e:.3e}");
        }
    }
    // Parameters as PyTorch counts them: backbone + both LSTM layers (two bias vectors each) + fc.
    let head = WeightFile::read(&fixtures().join(case).join("head.safetensors")).unwrap();
    let head_params: u64 = head.tensors().iter().map(|t| t.shape.iter().product::<usize>() as u64).sum();
    let bb_case = head.metadata()["backbone"].clone();
    let bb = WeightFile::read(&fixtures().join(bb_case).join("weights.safetensors")).unwrap();
    let bb_params: u64 = bb
        .tensors()
        .iter()
        .filter(|t| !is_head(&t.name) && !t.name.contains("running_") && !t.name.contains("num_batches"))
        .map(|t| t.shape.iter().product::<usize>() as u64)
        .sum();
    assert_eq!(m1.info().params, bb_params + head_params);
    std::fs::remove_dir_all(&tmp).ok();
}

#[test]
fn bad_temporal_inputs_and_weights_are_typed_errors() {
    let tmp = std::env::temp_dir().join(format!("stairnet-temporal-bad-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let file = joined_weights(CASES[0].0, &tmp);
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

/// Frame `t` of every sequence of a clip `[N, T, 3, H, W]`, as `[N, 3, H, W]`.
fn frame(clip: &Tensor, t: usize) -> Tensor {
    let s = clip.shape();
    let per = s[2] * s[3] * s[4];
    let mut v = Vec::with_capacity(s[0] * per);
    for b in 0..s[0] {
        let start = (b * s[1] + t) * per;
        v.extend_from_slice(&clip.data()[start..start + per]);
    }
    Tensor::new(vec![s[0], s[2], s[3], s[4]], v).unwrap()
}

/// The clip made of frames `ts` of `clip`, in that order.
fn clip_of(clip: &Tensor, ts: &[usize]) -> Tensor {
    let s = clip.shape();
    let per = s[2] * s[3] * s[4];
    let mut v = Vec::new();
    for b in 0..s[0] {
        for &t in ts {
            let start = (b * s[1] + t) * per;
            v.extend_from_slice(&clip.data()[start..start + per]);
        }
    }
    Tensor::new(vec![s[0], ts.len(), s[2], s[3], s[4]], v).unwrap()
}

/// Step `t` of `[N, T, C]`.
fn step(y: &[f32], n: usize, t_len: usize, c: usize, t: usize) -> Vec<f32> {
    (0..n).flat_map(|b| y[(b * t_len + t) * c..(b * t_len + t + 1) * c].to_vec()).collect()
}

#[test]
fn streams_match_pytorch_and_the_whole_sequence_runs() {
    for (case, _, backbone) in CASES {
        streams(case, backbone);
    }
}

fn streams(case: &str, backbone: Backbone) {
    let tmp = std::env::temp_dir().join(format!("stairnet-temporal-stream-{}-{case}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let file = joined_weights(case, &tmp);
    let io = WeightFile::read(&fixtures().join(case).join("io.safetensors")).unwrap();
    let input = io.get("input").unwrap();
    let x = Tensor::new(input.shape.clone(), input.to_f32().unwrap()).unwrap();
    let (n, t_len, classes) = (x.shape()[0], x.shape()[1], 4);
    let opts = SessionOptions { threads: 1, ..Default::default() };

    // seq2seq streams recurrently: after frame t, step t of the whole sequence.
    let arch = file.metadata()["arch"].clone();
    let seq = Arc::new(build_lstm(&file, &arch, backbone, Some(Mode::Seq2Seq), Isa::detect()).unwrap());
    let want = io.get("output_seq2seq").unwrap().to_f32().unwrap();
    let whole = seq.session(opts).unwrap().run(&x).unwrap();
    let mut st = seq.stream(opts).unwrap();
    for t in 0..t_len {
        let y = st.push(&frame(&x, t)).unwrap();
        assert_eq!(y.shape(), [n, classes]);
        let e = rel_err(y.data(), &step(&want, n, t_len, classes, t));
        assert!(e <= TOL, "seq2seq frame {t}: {e:.3e} of max|PyTorch|");
        let e = rel_err(y.data(), &step(whole.data(), n, t_len, classes, t));
        assert!(e <= 1e-5, "seq2seq frame {t}: {e:.3e} of the whole-sequence run");
    }
    assert_eq!(st.backbone_runs(), t_len as u64, "the backbone runs once per frame");

    // seq2one sees the last `window` (5) frames: PyTorch's prefix runs for the first five,
    // then the whole-sequence run of the window for later frames.
    let one = Arc::new(build(None, &file, &BuildOptions::default()).unwrap());
    let prefix = io.get("output_seq2one_prefix").unwrap().to_f32().unwrap();
    let mut st = one.stream(opts).unwrap();
    let mut first = None;
    let order: Vec<usize> = (0..t_len).chain(0..t_len).collect();
    for (i, &t) in order.iter().enumerate() {
        let y = st.push(&frame(&x, t)).unwrap();
        if i == 0 {
            first = Some(y.clone());
        }
        if i < t_len {
            let e = rel_err(y.data(), &step(&prefix, n, t_len, classes, i));
            assert!(e <= TOL, "seq2one frame {i}: {e:.3e} of max|PyTorch|");
        }
        if i == order.len() - 1 {
            // The window is frames 0..5 again: PyTorch's whole-sequence output.
            let e = rel_err(y.data(), &io.get("output_seq2one").unwrap().to_f32().unwrap());
            assert!(e <= TOL, "seq2one frame {i}: {e:.3e} of max|PyTorch|");
        }
        let ts: Vec<usize> = order[i.saturating_sub(4)..=i].to_vec();
        let w = one.session(opts).unwrap().run(&clip_of(&x, &ts)).unwrap();
        let e = rel_err(y.data(), w.data());
        assert!(e <= 1e-5, "seq2one frame {i}: {e:.3e} of the whole-sequence run over {ts:?}");
    }
    assert_eq!(st.backbone_runs(), order.len() as u64);
    // A wrong frame size mid-stream is an error that changes nothing.
    let small = Tensor::new(vec![n, 3, 40, 40], vec![0.0; n * 3 * 1600]).unwrap();
    assert!(matches!(st.push(&small), Err(stairnet::engine::Error::InputShape { .. })));
    assert_eq!(st.frames(), order.len() as u64);
    // reset(): the next output is a fresh stream's, bit for bit.
    st.reset();
    let again = st.push(&frame(&x, 0)).unwrap();
    assert_eq!(Some(again), first);
    std::fs::remove_dir_all(&tmp).ok();
}

#[test]
fn streams_on_one_shared_model_in_parallel_match_one_at_a_time() {
    let tmp = std::env::temp_dir().join(format!("stairnet-temporal-par-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let (case, _, _) = CASES[0];
    let file = joined_weights(case, &tmp);
    let io = WeightFile::read(&fixtures().join(case).join("io.safetensors")).unwrap();
    let input = io.get("input").unwrap();
    let x = Tensor::new(input.shape.clone(), input.to_f32().unwrap()).unwrap();
    let model = Arc::new(build(None, &file, &BuildOptions::default()).unwrap());
    let opts = SessionOptions { threads: 1, ..Default::default() };
    // Video v: the clip's frames in a rotated order.
    let video = |v: usize| -> Vec<Tensor> { (0..12).map(|i| frame(&x, (i + v) % 5)).collect() };
    let alone: Vec<Vec<Tensor>> = (0..3)
        .map(|v| {
            let mut st = model.stream(opts).unwrap();
            video(v).iter().map(|f| st.push(f).unwrap()).collect()
        })
        .collect();
    let together: Vec<Vec<Tensor>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..3)
            .map(|v| {
                let model = Arc::clone(&model);
                s.spawn(move || {
                    let mut st = model.stream(opts).unwrap();
                    video(v).iter().map(|f| st.push(f).unwrap()).collect::<Vec<_>>()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(alone, together);
    assert_ne!(alone[0], alone[1], "the videos differ");
    std::fs::remove_dir_all(&tmp).ok();
}
