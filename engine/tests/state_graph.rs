//! A graph with two named inputs, two named outputs, a state slot that persists across runs
//! and a reshape view: the engine structure the temporal models build on. Reference values
//! are computed here in f64 from the weights, not by the engine.

use stairnet_engine::graph::{Concat, Dense, Graph, Op, SlotShape};
use stairnet_engine::image_input::Normalization;
use stairnet_engine::op::{add::Add, reshape::Reshape, state};
use stairnet_engine::{Error, Layout, Model, ModelInfo, SessionOptions, Shape, Tensor};
use stairnet_ops::f32::gemm::PackedB;
use stairnet_ops::{Activation, Isa};
use std::sync::Arc;

const K: usize = 8;
const M: usize = 3;

fn weights() -> (Vec<f32>, Vec<f32>) {
    let w: Vec<f32> = (0..M * K).map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.125).collect();
    let b: Vec<f32> = (0..M).map(|i| i as f32 * 0.5 - 0.25).collect();
    (w, b)
}

/// `logits = dense(concat(a, b))`, `total = state + logits` (written back to the state),
/// exposed as `total` viewed `[n, 1, M]`.
fn model(isa: Isa) -> Arc<Model> {
    let (w, bias) = weights();
    let mut g = Graph::empty();
    let a = g.add_input("a", Layout::Nc, 4);
    let b = g.add_input("b", Layout::Nc, 4);
    let slot = g.add_state("acc", SlotShape::Batch { layout: Layout::Nc, item: vec![M] });
    let prev = g.push("acc.read", Op::StateRead(state::StateRead { slot }), vec![]);
    let cat = g.push("concat", Op::Concat(Concat), vec![a, b]);
    let dense = Dense {
        k: K,
        m: M,
        weights: PackedB::pack_nk(isa, M, K, &w),
        bias,
        act: Activation::None,
        hybrid: None,
    };
    let logits = g.push("fc", Op::Dense(dense), vec![cat]);
    let sum = g.push("sum", Op::Add(Add), vec![prev, logits]);
    let written = g.push("acc.write", Op::StateWrite(state::StateWrite { slot }), vec![sum]);
    let total = g.push("total", Op::Reshape(Reshape::keep_batch(Layout::Ntc, &[1, M])), vec![written]);
    g.add_output("logits", logits);
    g.add_output("total", total);
    let info = ModelInfo {
        arch: "test_state".into(),
        classes: (0..M).map(|i| format!("c{i}")).collect(),
        default_input: (1, 1),
        normalization: Normalization::ZeroOne,
        params: (M * K + M) as u64,
        bn_running_stats: 0,
        file_weight_bytes: 0,
        bn_eps: 0.0,
    };
    Arc::new(Model::new(g, info, isa))
}

fn reference(a: &[f32], b: &[f32], n: usize) -> Vec<f64> {
    let (w, bias) = weights();
    let mut out = vec![0.0f64; n * M];
    for i in 0..n {
        let x: Vec<f64> = a[i * 4..i * 4 + 4].iter().chain(&b[i * 4..i * 4 + 4]).map(|&v| v as f64).collect();
        for o in 0..M {
            out[i * M + o] = bias[o] as f64 + (0..K).map(|k| w[o * K + k] as f64 * x[k]).sum::<f64>();
        }
    }
    out
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.data().iter().map(|v| v.to_bits()).collect()
}

#[test]
fn two_inputs_two_outputs_and_a_state_slot_that_persists_until_reset() {
    let n = 2;
    let a = Tensor::new(vec![n, 4], vec![0.5, -1.0, 2.0, 0.25, 1.5, 0.0, -0.75, 3.0]).unwrap();
    let b = Tensor::new(vec![n, 4], vec![1.0, 2.0, -3.0, 0.5, -2.0, 1.0, 0.125, -1.5]).unwrap();
    let want = reference(a.data(), b.data(), n);
    let mut runs_by_threads = Vec::new();
    for threads in [1, 2] {
        let m = model(Isa::detect());
        assert_eq!(m.input_names(), ["a", "b"]);
        assert_eq!(m.output_names(), ["logits", "total"]);
        assert_eq!(m.state_names(), ["acc"]);
        let mut s = m.session(SessionOptions { threads, ..Default::default() }).unwrap();
        let mut runs = Vec::new();
        for run in 1..=3 {
            let outs = s.run_named(&[("b", &b), ("a", &a)]).unwrap();
            assert_eq!(outs[0].0, "logits");
            assert_eq!(outs[1].0, "total");
            let (logits, total) = (&outs[0].1, &outs[1].1);
            assert_eq!(logits.shape(), [n, M]);
            assert_eq!(total.shape(), [n, 1, M]);
            let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for (o, r) in logits.data().iter().zip(&want) {
                assert!((*o as f64 - r).abs() <= 1e-6 * scale, "logit {o} vs {r}");
            }
            // The state accumulates exactly the f32 logits: total after run k is the
            // f32 sum of k copies.
            let mut acc = vec![0.0f32; n * M];
            for _ in 0..run {
                for (x, l) in acc.iter_mut().zip(logits.data()) {
                    *x += *l;
                }
            }
            assert_eq!(total.data(), &acc[..], "run {run}, {threads} thread(s)");
            assert_eq!(s.state("acc").unwrap().data(), &acc[..]);
            runs.push((bits(logits), bits(total)));
        }
        // reset() starts over: the next total is the logits alone.
        s.reset();
        assert!(s.state("acc").unwrap().data().iter().all(|&v| v == 0.0));
        let outs = s.run_all(&[&a, &b]).unwrap();
        assert_eq!(outs[1].data(), outs[0].data());
        runs_by_threads.push(runs);
        // Unknown names are typed errors naming what exists.
        let e = s.run_named(&[("frames", &a)]).unwrap_err();
        assert!(matches!(&e, Error::UnknownName { kind: "input", .. }), "{e}");
        assert!(e.to_string().contains("known: a, b"), "{e}");
        assert!(matches!(s.state("h"), Err(Error::UnknownName { kind: "state", .. })));
        // A missing input and a wrong layout are input errors, not panics.
        assert!(s.run_named(&[("a", &a)]).is_err());
        let bad = Tensor::new(vec![n, 4, 1], vec![0.0; n * 4]).unwrap();
        assert!(matches!(s.run_all(&[&a, &bad]), Err(Error::InputShape { .. })));
    }
    assert_eq!(runs_by_threads[0], runs_by_threads[1], "1 vs 2 threads");
}

#[test]
fn a_new_batch_size_gets_its_own_plan_and_fresh_state() {
    let m = model(Isa::detect());
    let mut s = m.session(SessionOptions { threads: 1, ..Default::default() }).unwrap();
    let one = |v: f32| Tensor::new(vec![1, 4], vec![v; 4]).unwrap();
    let two = |v: f32| Tensor::new(vec![2, 4], vec![v; 8]).unwrap();
    let first = s.run_all(&[&one(1.0), &one(2.0)]).unwrap();
    let second = s.run_all(&[&one(1.0), &one(2.0)]).unwrap();
    assert_ne!(first[1].data(), second[1].data(), "state carried over");
    // Batch 2: the state slot has another shape, so it starts from zero.
    let b2 = s.run_all(&[&two(1.0), &two(2.0)]).unwrap();
    assert_eq!(b2[1].data(), b2[0].data());
    assert_eq!(s.state("acc").unwrap().shape(), [2, M]);
}

#[test]
fn the_memory_limit_is_checked_before_allocating() {
    let m = model(Isa::detect());
    let mut s = m.session(SessionOptions { threads: 1, max_memory: 1024, ..Default::default() }).unwrap();
    let big = Tensor::new(vec![64, 4], vec![0.5; 256]).unwrap();
    match s.run_all(&[&big, &big]) {
        Err(Error::MemoryLimit { needed, limit: 1024, .. }) => assert!(needed > 1024),
        other => panic!("expected a memory-limit error, got {other:?}"),
    }
    assert_eq!(s.arena_bytes(), 0, "nothing was planned in");
    let small = Tensor::new(vec![1, 4], vec![0.5; 4]).unwrap();
    assert!(s.run_all(&[&small, &small]).is_ok());
}

#[test]
fn an_image_shape_for_a_vector_graph_is_an_input_error() {
    let m = model(Isa::detect());
    let mut s = m.session(SessionOptions { threads: 1, ..Default::default() }).unwrap();
    let e = s.prepare_shapes(&[Shape::nhwc(1, 8, 8, 4), Shape::nc(1, 4)]).unwrap_err();
    assert!(matches!(e, Error::InputShape { .. }), "{e}");
    assert_eq!(s.arena_bytes(), 0);
}
