//! Bytes → the CLI's input-tensor path (`stairnet run --input`): `WeightFile::from_bytes`,
//! tensor `input`, dtype F32, `Tensor::new`, then `Session::run_into` on the embedded
//! MobileNetV2-0.35 (7 classes), once with `NonFinitePolicy::Error` and once with `Propagate`.
//!
//! Invariants: every failure is a typed one-line error; with the `Error` policy an `Ok` run
//! has only finite outputs; a run that succeeds under `Error` gives the same bits under
//! `Propagate`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::sync::{Arc, Mutex, OnceLock};

use stairnet::engine::weight_file::{DType, WeightFile};
use stairnet::engine::{Error, Model, NonFinitePolicy, Session, SessionOptions, Tensor};
use stairnet::models::{build, BuildOptions};

/// Largest output buffer the harness allocates (the shape check of `run_into` rejects a
/// mismatched buffer, which is also exercised).
const MAX_OUT: usize = 1 << 20;

fn sessions() -> &'static Mutex<(Session, Session)> {
    static S: OnceLock<Mutex<(Session, Session)>> = OnceLock::new();
    S.get_or_init(|| {
        let file = WeightFile::from_bytes(stairnet_fuzz::SMALL_MODEL).expect("fixture loads");
        let model: Arc<Model> =
            Arc::new(build(None, &file, &BuildOptions::default()).expect("fixture builds"));
        let strict = model.session(SessionOptions {
            threads: 1,
            non_finite: NonFinitePolicy::Error,
            ..Default::default()
        });
        let lax = model.session(SessionOptions {
            threads: 1,
            non_finite: NonFinitePolicy::Propagate,
            ..Default::default()
        });
        Mutex::new((strict.expect("session"), lax.expect("session")))
    })
}

fn one_line(e: &dyn std::fmt::Display) {
    let msg = e.to_string();
    assert!(!msg.is_empty() && !msg.contains('\n'), "{msg:?}");
}

/// The CLI's `read_input`, minus the file system.
fn read_input(data: &[u8]) -> Option<Tensor> {
    let file = match WeightFile::from_bytes(data) {
        Ok(f) => f,
        Err(e) => {
            one_line(&e);
            return None;
        }
    };
    let t = file.get("input")?;
    if t.dtype != DType::F32 {
        return None;
    }
    let values = t.to_f32().expect("F32 tensor of an accepted file converts");
    match Tensor::new(t.shape.clone(), values) {
        Ok(x) => Some(x),
        Err(e) => {
            one_line(&e);
            None
        }
    }
}

fn run(s: &mut Session, x: &Tensor) -> (Result<(), Error>, Vec<f32>) {
    let classes = s.model().num_classes();
    let n = x.shape().first().copied().unwrap_or(0);
    let len = n.checked_mul(classes).filter(|&l| l <= MAX_OUT).unwrap_or(0);
    let mut out = vec![0.0f32; len];
    let r = s.run_into(x.shape(), x.data(), &mut out);
    (r, out)
}

fuzz_target!(|data: &[u8]| {
    let Some(x) = read_input(data) else { return };
    let mut guard = sessions().lock().unwrap_or_else(|p| p.into_inner());
    let (strict, lax) = &mut *guard;
    let (r1, out1) = run(strict, &x);
    let (r2, out2) = run(lax, &x);
    match &r1 {
        Ok(()) => {
            assert!(out1.iter().all(|v| v.is_finite()), "Error policy returned non-finite logits");
            assert!(r2.is_ok());
            let same = out1.iter().zip(&out2).all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "policies disagree on a finite run");
        }
        Err(e) => one_line(e),
    }
    if let Err(e) = &r2 {
        one_line(e);
        assert!(!matches!(e, Error::NonFiniteInput { .. } | Error::NonFiniteOutput { .. }));
    }
});
