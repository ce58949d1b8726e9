//! Session behaviour: no allocation in steady state, identical results for any thread count,
//! one model shared by several threads, input validation and the NaN policy.

#[path = "common/weights.rs"]
mod common_weights;

use common_weights::*;
use stairnet::engine::weight_file::WeightFile;
use stairnet::engine::{Error, Model, NonFinitePolicy, SessionOptions, Tensor};
use stairnet::models::{build, BuildOptions};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::Arc;

/// Counts allocations made by the current thread while `COUNTING` is set on it.
struct CountingAlloc;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<usize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = COUNTING.try_with(|c| {
            if c.get() {
                COUNT.with(|n| n.set(n.get() + 1));
            }
        });
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

fn model() -> Arc<Model> {
    let file =
        WeightFile::from_bytes(&serialize(&mobilenetv2_entries(), &[("arch", "mobilenetv2_100")])).unwrap();
    Arc::new(build(None, &file, &BuildOptions::default()).unwrap())
}

fn input(n: usize, h: usize, w: usize, seed: u64) -> Tensor {
    Tensor::new(vec![n, 3, h, w], values(n * 3 * h * w, seed).iter().map(|v| v * 4.0).collect()).unwrap()
}

#[test]
fn steady_state_run_into_does_not_allocate() {
    let m = model();
    for threads in [1, 2] {
        let mut s = m.session(SessionOptions { threads, ..Default::default() }).unwrap();
        let x = input(1, 96, 96, 1);
        let mut out = vec![0.0; 4];
        s.run_into(x.shape(), x.data(), &mut out).unwrap();
        s.run_into(x.shape(), x.data(), &mut out).unwrap();
        COUNT.with(|n| n.set(0));
        COUNTING.with(|c| c.set(true));
        // rayon's injector queue allocates one block per 63 entries into the pool (one entry
        // per run); 20 runs after a fresh pool stay inside its first block, while any
        // allocation per run or per layer would show up here as at least 20.
        let runs = 20;
        for _ in 0..runs {
            s.run_into(x.shape(), x.data(), &mut out).unwrap();
        }
        COUNTING.with(|c| c.set(false));
        let allocs = COUNT.with(|n| n.get());
        assert_eq!(allocs, 0, "{threads} thread(s): {allocs} allocations in {runs} steady-state runs");
    }
}

#[test]
fn outputs_are_bit_identical_for_every_thread_count() {
    let m = model();
    let x = input(2, 97, 131, 2);
    let reference = m.session(SessionOptions { threads: 1, ..Default::default() }).unwrap().run(&x).unwrap();
    for threads in [2, 3, 4, 7] {
        let y = m.session(SessionOptions { threads, ..Default::default() }).unwrap().run(&x).unwrap();
        let same = y.data().iter().zip(reference.data()).all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same, "{threads} threads differ: {:?} vs {:?}", y.data(), reference.data());
    }
}

#[test]
fn stolen_fused_bands_give_the_bits_of_unfused_layers() {
    // One thread with several segments works segment 0 from the front and steals every
    // band of the others from the back (no carried rows, bands crossing image boundaries):
    // the path a slow core's neighbour takes at several threads, made deterministic.
    let m = model();
    let x = input(2, 97, 131, 3);
    let unfused = SessionOptions { threads: 1, no_fusion: true, ..Default::default() };
    let reference = m.session(unfused).unwrap().run(&x).unwrap();
    for (threads, fused_segments) in [(1, 0), (1, 2), (1, 3), (1, 7), (2, 5), (3, 2)] {
        let opts = SessionOptions { threads, fused_segments, ..Default::default() };
        let y = m.session(opts).unwrap().run(&x).unwrap();
        let same = y.data().iter().zip(reference.data()).all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(
            same,
            "{threads} thread(s), {fused_segments} segments: {:?} vs {:?}",
            y.data(),
            reference.data()
        );
    }
}

#[test]
fn one_model_shared_by_four_threads_gives_single_thread_results() {
    let m = model();
    let inputs: Vec<Tensor> = (0..4).map(|i| input(1, 64, 64, 10 + i)).collect();
    let expected: Vec<Tensor> = inputs
        .iter()
        .map(|x| m.session(SessionOptions { threads: 1, ..Default::default() }).unwrap().run(x).unwrap())
        .collect();
    std::thread::scope(|scope| {
        let handles: Vec<_> = inputs
            .iter()
            .map(|x| {
                let m = Arc::clone(&m);
                scope.spawn(move || {
                    let mut s = m.session(SessionOptions { threads: 1, ..Default::default() }).unwrap();
                    (0..5).map(|_| s.run(x).unwrap()).collect::<Vec<_>>()
                })
            })
            .collect();
        for (h, e) in handles.into_iter().zip(&expected) {
            for y in h.join().unwrap() {
                assert_eq!(y.data(), e.data());
            }
        }
    });
}

#[test]
fn batch_items_are_independent_and_match_single_runs() {
    let m = model();
    let a = input(1, 64, 80, 20);
    let b = input(1, 64, 80, 21);
    let mut both = a.data().to_vec();
    both.extend_from_slice(b.data());
    let ab = Tensor::new(vec![2, 3, 64, 80], both).unwrap();
    let mut s = m.session(SessionOptions::default()).unwrap();
    let y = s.run(&ab).unwrap();
    let ya = s.run(&a).unwrap();
    let yb = s.run(&b).unwrap();
    assert_eq!(&y.data()[..4], ya.data());
    assert_eq!(&y.data()[4..], yb.data());
}

#[test]
fn wrong_input_shapes_are_typed_errors() {
    let m = model();
    let mut s = m.session(SessionOptions::default()).unwrap();
    let cases: Vec<(Vec<usize>, usize)> = vec![
        (vec![1, 3, 224], 3 * 224),               // rank 3
        (vec![1, 1, 3, 224, 224], 3 * 224 * 224), // rank 5
        (vec![1, 4, 32, 32], 4 * 32 * 32),        // channels
        (vec![1, 3, 32, 32], 100),                // length
        (vec![0, 3, 32, 32], 0),                  // empty batch
        (vec![1, 3, 0, 32], 0),                   // empty image
    ];
    for (shape, len) in cases {
        let mut out = vec![0.0; 4 * shape[0].max(1)];
        let r = s.run_into(&shape, &vec![0.5; len], &mut out);
        assert!(matches!(r, Err(Error::InputShape { .. })), "{shape:?}: {r:?}");
    }
}

#[test]
fn non_finite_input_is_rejected_or_propagated_by_policy() {
    let m = model();
    let mut x = input(1, 32, 32, 3);
    x.data_mut()[100] = f32::NAN;
    let mut strict = m.session(SessionOptions::default()).unwrap();
    assert!(matches!(strict.run(&x), Err(Error::NonFiniteInput { index: 100, .. })));
    x.data_mut()[100] = f32::INFINITY;
    assert!(matches!(strict.run(&x), Err(Error::NonFiniteInput { index: 100, .. })));
    x.data_mut()[100] = f32::NAN;
    let mut lax =
        m.session(SessionOptions { non_finite: NonFinitePolicy::Propagate, ..Default::default() }).unwrap();
    let y = lax.run(&x).unwrap();
    assert!(y.data().iter().any(|v| v.is_nan()), "NaN must propagate: {:?}", y.data());
}

#[test]
fn same_input_twice_is_bit_identical_and_plans_are_reused_across_sizes() {
    let m = model();
    let mut s = m.session(SessionOptions::default()).unwrap();
    let a = input(1, 64, 64, 5);
    let b = input(2, 96, 72, 6);
    let ya = s.run(&a).unwrap();
    let _ = s.run(&b).unwrap();
    let ya2 = s.run(&a).unwrap();
    assert_eq!(ya.data(), ya2.data());
}

#[test]
fn fused_blocks_give_the_same_bits_as_layer_by_layer() {
    let m = model();
    for (threads, (n, h, w)) in
        [(1, (1, 224, 224)), (2, (1, 224, 224)), (2, (2, 97, 131)), (3, (1, 64, 200)), (1, (3, 33, 47))]
    {
        let x = input(n, h, w, (h * w) as u64);
        let fused = m.session(SessionOptions { threads, ..Default::default() }).unwrap().run(&x).unwrap();
        let plain = m
            .session(SessionOptions { threads, no_fusion: true, ..Default::default() })
            .unwrap()
            .run(&x)
            .unwrap();
        let same = fused.data().iter().zip(plain.data()).all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same, "{threads} threads, {n}x{h}x{w}: {:?} vs {:?}", fused.data(), plain.data());
    }
    // The fused plan really fuses (so this test compares two different paths).
    let mut s = m.session(SessionOptions { threads: 1, ..Default::default() }).unwrap();
    let plan = s.prepare(1, 224, 224).unwrap();
    let fused = plan.steps().iter().filter(|st| st.is_fused()).count();
    assert_eq!(fused, 17, "MobileNetV2: the stem with block 0, and 16 expand-depthwise-project blocks");
}

/// Integer (`int8`, `int16x8`) and dynamic-range sessions allocate nothing in steady state
/// either, and give bit-identical outputs for 1, 2 and 3 threads.
#[test]
fn quantized_sessions_do_not_allocate_and_ignore_thread_count() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    for case in ["q_mnv2_w035_65x49_b2_int8", "q_mnv1_w025_96_int16x8", "q_mnv1_w025_96_dynamic"] {
        let file = WeightFile::read(&dir.join(case).join("weights.safetensors")).unwrap();
        let m = Arc::new(build(None, &file, &BuildOptions::default()).unwrap());
        let x = input(1, 64, 48, 3);
        let mut first: Option<Vec<f32>> = None;
        for threads in [1, 2, 3] {
            let mut s = m.session(SessionOptions { threads, ..Default::default() }).unwrap();
            let mut out = vec![0.0; m.num_classes()];
            s.run_into(x.shape(), x.data(), &mut out).unwrap();
            s.run_into(x.shape(), x.data(), &mut out).unwrap();
            COUNT.with(|n| n.set(0));
            COUNTING.with(|c| c.set(true));
            for _ in 0..20 {
                s.run_into(x.shape(), x.data(), &mut out).unwrap();
            }
            COUNTING.with(|c| c.set(false));
            let allocs = COUNT.with(|n| n.get());
            assert_eq!(allocs, 0, "{case}, {threads} thread(s): {allocs} allocations in 20 runs");
            match &first {
                None => first = Some(out),
                Some(f) => assert_eq!(&out, f, "{case}: {threads} threads differ from 1"),
            }
        }
    }
}
