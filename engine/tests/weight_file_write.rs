//! `write_atomic` / `write_f32_atomic`: round trips, validation, and no partial files
//! (RELIABILITY.md §1 "nothing written", §2 item 48).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use proptest::prelude::*;
use stairnet_engine::weight_file::{
    write_atomic, write_f32_atomic, DType, TensorToWrite, WeightFile, WeightFileError as E,
};

/// A fresh, empty scratch directory (removed by [`Scratch::drop`]).
struct Scratch(PathBuf);

impl Scratch {
    fn new(tag: &str) -> Scratch {
        static N: AtomicUsize = AtomicUsize::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("stairnet-wfw-{}-{tag}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Scratch(dir)
    }

    fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }

    /// Names of the entries in the directory, sorted.
    fn entries(&self) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(&self.0)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn meta(pairs: &[(&str, &str)]) -> BTreeMap<String, String> {
    pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect()
}

/// Whether an error is the expected one.
type ErrCheck = fn(&E) -> bool;

fn assert_no_file(dir: &Scratch, path: &Path) {
    assert!(!path.exists(), "{} exists", path.display());
    assert!(dir.entries().iter().all(|e| !e.ends_with(".tmp")), "temp file left: {:?}", dir.entries());
}

#[test]
fn write_atomic_round_trips_all_dtypes_and_metadata() {
    let dir = Scratch::new("all");
    let path = dir.path("all.safetensors");
    let f64s: Vec<u8> = [0.5f64, -1.25].iter().flat_map(|v| v.to_le_bytes()).collect();
    let f32s: Vec<u8> = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0].iter().flat_map(|v| v.to_le_bytes()).collect();
    let f16s: Vec<u8> = [0x3C00u16, 0xC000].iter().flat_map(|v| v.to_le_bytes()).collect();
    let bf16s: Vec<u8> = 0x4049u16.to_le_bytes().to_vec();
    let i64s: Vec<u8> = (-7i64).to_le_bytes().to_vec();
    let i32s: Vec<u8> = [i32::MIN, i32::MAX].iter().flat_map(|v| v.to_le_bytes()).collect();
    let i16s: Vec<u8> = (-2i16).to_le_bytes().to_vec();
    let tensors = [
        TensorToWrite { name: "f64", dtype: DType::F64, shape: &[2], data: &f64s },
        TensorToWrite { name: "layer.0/w", dtype: DType::F32, shape: &[2, 3], data: &f32s },
        TensorToWrite { name: "f16", dtype: DType::F16, shape: &[2, 1], data: &f16s },
        TensorToWrite { name: "bf16", dtype: DType::BF16, shape: &[], data: &bf16s },
        TensorToWrite { name: "i64", dtype: DType::I64, shape: &[1], data: &i64s },
        TensorToWrite { name: "i32", dtype: DType::I32, shape: &[2], data: &i32s },
        TensorToWrite { name: "i16", dtype: DType::I16, shape: &[1], data: &i16s },
        TensorToWrite { name: "i8", dtype: DType::I8, shape: &[3], data: &[0x80, 0x7F, 0xFF] },
        TensorToWrite { name: "u8", dtype: DType::U8, shape: &[1], data: &[200] },
        TensorToWrite { name: "mask", dtype: DType::Bool, shape: &[2], data: &[1, 0] },
        TensorToWrite { name: "empty", dtype: DType::F32, shape: &[0, 4], data: &[] },
        TensorToWrite { name: "naïve \"quoted\" \\ name", dtype: DType::U8, shape: &[1], data: &[9] },
    ];
    let metadata = meta(&[("format", "pt"), ("note", "line\n\"two\"\t\u{1}"), ("é", "😀")]);
    write_atomic(&path, &tensors, &metadata).expect("write");
    assert_eq!(dir.entries(), ["all.safetensors"]);

    let bytes = std::fs::read(&path).unwrap();
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    assert_eq!((8 + header_len) % 8, 0, "data section is 8-aligned");
    assert!(bytes[8..8 + header_len].starts_with(b"{"));

    let wf = WeightFile::read(&path).expect("read back");
    assert_eq!(wf.metadata(), &metadata);
    assert_eq!(wf.names().collect::<Vec<_>>(), tensors.iter().map(|t| t.name).collect::<Vec<_>>());
    for t in &tensors {
        let r = wf.get(t.name).unwrap();
        assert_eq!((r.dtype, &r.shape[..], &r.data[..]), (t.dtype, t.shape, t.data), "{}", t.name);
    }
    assert_eq!(wf.get("f16").unwrap().to_f32().unwrap(), [1.0, -2.0]);
    assert_eq!(wf.get("i32").unwrap().to_i32().unwrap(), [i32::MIN, i32::MAX]);
    assert_eq!(wf.get("mask").unwrap().to_bool().unwrap(), [true, false]);

    // The reference implementation reads the same file identically.
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("crate reads our file");
    assert_eq!(st.len(), tensors.len());
    for t in &tensors {
        let v = st.tensor(t.name).unwrap();
        assert_eq!(
            (format!("{:?}", v.dtype()), v.shape(), v.data()),
            (t.dtype.name().to_string(), t.shape, t.data)
        );
    }
}

#[test]
fn write_f32_atomic_round_trips() {
    let dir = Scratch::new("f32");
    let path = dir.path("w.safetensors");
    let a = [1.0f32, -0.0, f32::MIN_POSITIVE, 1e-42];
    let b = [42.0f32];
    write_f32_atomic(&path, &[("a", &[2, 2], &a), ("b", &[], &b)], &BTreeMap::new()).unwrap();
    let wf = WeightFile::read(&path).unwrap();
    assert!(wf.metadata().is_empty());
    let back = wf.get("a").unwrap().to_f32().unwrap();
    assert_eq!(
        back.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        a.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    assert_eq!(wf.get("b").unwrap().to_f32().unwrap(), b);
    assert_eq!(wf.subnormal_count(), 1);
}

#[test]
fn write_atomic_into_missing_directory_fails_and_creates_nothing() {
    let dir = Scratch::new("missing");
    let missing = dir.path("no/such/dir");
    let path = missing.join("w.safetensors");
    let r = write_f32_atomic(&path, &[("a", &[1], &[1.0])], &BTreeMap::new());
    assert!(matches!(&r, Err(E::Io { kind: std::io::ErrorKind::NotFound, .. })), "{r:?}");
    assert!(!missing.exists() && !path.exists());
    assert!(dir.entries().is_empty());
    // A regular file where the directory should be is also refused.
    std::fs::write(dir.path("plain"), b"x").unwrap();
    let r =
        write_f32_atomic(&dir.path("plain").join("w.safetensors"), &[("a", &[1], &[1.0])], &BTreeMap::new());
    assert!(matches!(r, Err(E::Io { .. })), "{r:?}");
    assert_eq!(dir.entries(), ["plain"]);
}

#[test]
fn write_atomic_validation_failure_leaves_no_file() {
    let dir = Scratch::new("invalid");
    let path = dir.path("w.safetensors");
    let ok = [0u8; 8];
    let cases: Vec<(Vec<TensorToWrite<'_>>, ErrCheck)> = vec![
        (
            vec![
                TensorToWrite { name: "a", dtype: DType::F32, shape: &[2], data: &ok },
                TensorToWrite { name: "b", dtype: DType::F32, shape: &[3], data: &ok },
            ],
            |e| matches!(e, E::TensorInvalidInfo { tensor, expected_bytes: 12, found_bytes: 8 } if tensor == "b"),
        ),
        (
            vec![
                TensorToWrite { name: "a", dtype: DType::F32, shape: &[2], data: &ok },
                TensorToWrite { name: "a", dtype: DType::F32, shape: &[2], data: &ok },
            ],
            |e| matches!(e, E::DuplicateTensor { tensor } if tensor == "a"),
        ),
        (vec![TensorToWrite { name: "", dtype: DType::U8, shape: &[8], data: &ok }], |e| {
            matches!(e, E::InvalidTensorName { .. })
        }),
        (vec![TensorToWrite { name: "__metadata__", dtype: DType::U8, shape: &[8], data: &ok }], |e| {
            matches!(e, E::InvalidTensorName { .. })
        }),
        (vec![TensorToWrite { name: "a\nb", dtype: DType::U8, shape: &[8], data: &ok }], |e| {
            matches!(e, E::InvalidTensorName { .. })
        }),
        (vec![TensorToWrite { name: "r", dtype: DType::U8, shape: &[1; 9], data: &ok[..1] }], |e| {
            matches!(e, E::RankTooLarge { rank: 9, .. })
        }),
        (vec![TensorToWrite { name: "o", dtype: DType::F32, shape: &[usize::MAX, 2], data: &ok }], |e| {
            matches!(e, E::ValidationOverflow { .. })
        }),
        (
            vec![TensorToWrite {
                name: "m",
                dtype: DType::Bool,
                shape: &[8],
                data: &[0, 1, 2, 0, 0, 0, 0, 0],
            }],
            |e| matches!(e, E::InvalidBoolValue { index: 2, value: 2, .. }),
        ),
    ];
    for (i, (tensors, expected)) in cases.iter().enumerate() {
        let r = write_atomic(&path, tensors, &BTreeMap::new());
        match r {
            Err(e) => assert!(expected(&e), "case {i}: {e}"),
            Ok(()) => panic!("case {i} was written"),
        }
        assert_no_file(&dir, &path);
    }
}

#[test]
fn write_atomic_rename_failure_removes_the_temp_file() {
    // The target is an existing directory: the temporary file is fully written, then the
    // rename fails; the temporary file must be removed and the directory left alone.
    let dir = Scratch::new("rename");
    let target = dir.path("taken");
    std::fs::create_dir(&target).unwrap();
    std::fs::write(target.join("keep"), b"k").unwrap();
    let r = write_f32_atomic(&target, &[("a", &[1], &[1.0])], &BTreeMap::new());
    assert!(matches!(r, Err(E::Io { .. })), "{r:?}");
    assert_eq!(dir.entries(), ["taken"]);
    assert_eq!(std::fs::read(target.join("keep")).unwrap(), b"k");
}

#[test]
fn write_atomic_failure_keeps_the_previous_file() {
    let dir = Scratch::new("keep");
    let path = dir.path("w.safetensors");
    write_f32_atomic(&path, &[("old", &[1], &[1.0])], &BTreeMap::new()).unwrap();
    let before = std::fs::read(&path).unwrap();
    let r = write_f32_atomic(&path, &[("new", &[2], &[1.0])], &BTreeMap::new());
    assert!(matches!(r, Err(E::TensorInvalidInfo { .. })), "{r:?}");
    assert_eq!(std::fs::read(&path).unwrap(), before);
    assert_eq!(dir.entries(), ["w.safetensors"]);
}

#[test]
fn write_atomic_replaces_an_existing_file_completely() {
    let dir = Scratch::new("replace");
    let path = dir.path("w.safetensors");
    let big: Vec<f32> = (0..1000).map(|i| i as f32).collect();
    write_f32_atomic(&path, &[("big", &[1000], &big)], &BTreeMap::new()).unwrap();
    write_f32_atomic(&path, &[("small", &[1], &[2.0])], &meta(&[("v", "2")])).unwrap();
    let wf = WeightFile::read(&path).unwrap();
    assert_eq!(wf.names().collect::<Vec<_>>(), ["small"]);
    assert_eq!(wf.metadata()["v"], "2");
    assert_eq!(dir.entries(), ["w.safetensors"]);
}

#[test]
fn write_atomic_with_no_tensors_writes_a_valid_empty_file() {
    let dir = Scratch::new("empty");
    let path = dir.path("e.safetensors");
    write_atomic(&path, &[], &BTreeMap::new()).unwrap();
    let wf = WeightFile::read(&path).unwrap();
    assert!(wf.is_empty());
    assert_eq!(std::fs::metadata(&path).unwrap().len() % 8, 0);
}

fn dtype_strategy() -> impl Strategy<Value = DType> {
    prop::sample::select(DType::ALL.to_vec())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// Random tensor sets survive write → read unchanged, and the crate agrees.
    #[test]
    fn random_tensor_sets_round_trip(
        specs in prop::collection::vec(
            (dtype_strategy(), prop::collection::vec(0usize..4, 0..4), "[a-z.]{1,6}", any::<u64>()),
            0..6,
        ),
        meta_pairs in prop::collection::btree_map("[ -~]{0,5}", "\\PC{0,5}", 0..3),
    ) {
        let dir = Scratch::new("prop");
        let path = dir.path("p.safetensors");
        let mut seen = std::collections::HashSet::new();
        let mut owned = Vec::new();
        for (i, (dtype, shape, name, seed)) in specs.into_iter().enumerate() {
            let name = format!("{name}{i}");
            if !seen.insert(name.clone()) { continue; }
            let numel: usize = shape.iter().product();
            let mut data: Vec<u8> = (0..numel * dtype.size())
                .map(|k| (seed.wrapping_mul(k as u64 + 1) >> 7) as u8)
                .collect();
            if dtype == DType::Bool {
                data.iter_mut().for_each(|b| *b &= 1);
            }
            owned.push((name, dtype, shape, data));
        }
        let tensors: Vec<TensorToWrite<'_>> = owned
            .iter()
            .map(|(name, dtype, shape, data)| TensorToWrite { name, dtype: *dtype, shape, data })
            .collect();
        write_atomic(&path, &tensors, &meta_pairs).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let wf = WeightFile::from_bytes(&bytes).unwrap();
        prop_assert_eq!(wf.metadata(), &meta_pairs);
        prop_assert_eq!(wf.len(), tensors.len());
        for t in &tensors {
            let r = wf.get(t.name).unwrap();
            prop_assert_eq!((r.dtype, &r.shape[..], &r.data[..]), (t.dtype, t.shape, t.data));
        }
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        prop_assert_eq!(st.len(), tensors.len());
    }
}
