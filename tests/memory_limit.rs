//! Plans are checked against the session's memory limit before anything is allocated, and
//! `plan_memory` reports a plan's needs without allocating (what `stairnet info` uses).

use stairnet::engine::weight_file::WeightFile;
use stairnet::engine::{Error, Model, SessionOptions, DEFAULT_MAX_MEMORY};
use stairnet::models::{build, BuildOptions};
use std::path::Path;
use std::sync::Arc;

fn mobilenetv2() -> Arc<Model> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/mnv2_timm_w100_224_f16");
    let file = WeightFile::read(&dir.join("weights.safetensors")).unwrap();
    Arc::new(build(None, &file, &BuildOptions::default()).unwrap())
}

#[test]
fn a_huge_input_is_a_memory_limit_error_not_an_abort() {
    let m = mobilenetv2();
    let mut s = m.session(SessionOptions { threads: 1, ..Default::default() }).unwrap();
    // 20000x20000 needs about 59 GB of activations (issue #18: it aborted in the allocator).
    let needed = s.plan_memory(1, 20_000, 20_000).unwrap();
    assert!(needed > 50_000_000_000, "{needed}");
    assert_eq!(s.arena_bytes(), 0, "plan_memory allocates nothing");
    match s.prepare(1, 20_000, 20_000) {
        Err(Error::MemoryLimit { needed: n, limit, what }) => {
            assert_eq!((n, limit, what), (needed, DEFAULT_MAX_MEMORY, "activation arena"));
        }
        other => panic!("expected MemoryLimit, got {other:?}"),
    }
    assert_eq!(s.arena_bytes(), 0);
    // A small input still runs in the same session.
    s.prepare(1, 224, 224).unwrap();
    let small = s.arena_bytes() as u64;
    assert!(small > 0 && small < 64 << 20, "{small}");
    assert_eq!(s.plan_memory(1, 224, 224).unwrap(), small);
}

#[test]
fn a_lower_limit_is_honoured() {
    let m = mobilenetv2();
    let one = SessionOptions { threads: 1, ..Default::default() };
    let need = m.session(one).unwrap().plan_memory(1, 224, 224).unwrap();
    let tight = SessionOptions { threads: 1, max_memory: need - 1, ..Default::default() };
    assert!(matches!(m.session(tight).unwrap().prepare(1, 224, 224), Err(Error::MemoryLimit { .. })));
    let enough = SessionOptions { threads: 1, max_memory: need, ..Default::default() };
    assert!(m.session(enough).unwrap().prepare(1, 224, 224).is_ok());
}
