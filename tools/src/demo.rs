//! `stairnet demo` (also the default with no subcommand): the bundled MobileNetV2 fixture,
//! run and compared with the PyTorch reference. The fixture is compiled into the binary
//! ([`crate::bundled`]), so an installed `stairnet` needs no source tree.

use crate::bundled::{DEMO_CASE, MNV2_IO, MNV2_WEIGHTS};
use crate::cli::CliError;
use stairnet_engine::weight_file::WeightFile;
use stairnet_engine::{SessionOptions, Tensor};
use stairnet_models::{self as models, BuildOptions};
use std::sync::Arc;
use std::time::Instant;

/// Runs the demo with `threads` workers (0 = all cores).
pub fn run(threads: usize) -> Result<(), CliError> {
    crate::cli::check_threads(threads)?;
    let bundled = |e: &dyn std::fmt::Display| CliError(format!("bundled fixture {DEMO_CASE}: {e}"));
    let t0 = Instant::now();
    let file = WeightFile::from_bytes(MNV2_WEIGHTS).map_err(|e| bundled(&e))?;
    let model = Arc::new(models::build(None, &file, &BuildOptions::default())?);
    let startup = t0.elapsed();
    let reference = WeightFile::from_bytes(MNV2_IO).map_err(|e| bundled(&e))?;
    let tensor = |name: &str| {
        let t = reference.get(name).ok_or_else(|| bundled(&format!("no tensor `{name}`")))?;
        Ok::<_, CliError>((t.shape.clone(), t.to_f32().map_err(|e| bundled(&e))?))
    };
    let (shape, data) = tensor("input")?;
    let x = Tensor::new(shape, data)?;
    let (_, expected) = tensor("output")?;
    let mut session = model.session(SessionOptions { threads, ..Default::default() })?;
    let y: Tensor = session.run(&x)?;
    let t1 = Instant::now();
    let runs = 20;
    for _ in 0..runs {
        session.run(&x)?;
    }
    let per_run = t1.elapsed().as_secs_f64() * 1e3 / runs as f64;
    let max_ref = expected.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let max_diff = y.data().iter().zip(&expected).fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
    crate::outln!("stairnet demo: {} on the bundled {DEMO_CASE} fixture", model.info().arch);
    crate::outln!(
        "  input {:?}, {} thread(s), {} kernels, startup {:.1} ms",
        x.shape(),
        session.threads(),
        model.isa().suffix(),
        startup.as_secs_f64() * 1e3
    );
    for (b, row) in y.data().chunks(model.num_classes()).enumerate() {
        let best = row.iter().enumerate().fold(0, |bi, (i, v)| if *v > row[bi] { i } else { bi });
        crate::outln!("  image {b}: logits {row:?} -> {}", model.info().classes[best]);
    }
    crate::outln!("  PyTorch reference  {expected:?}");
    let rel = max_diff / max_ref.max(f32::MIN_POSITIVE);
    crate::outln!("  max |ours - reference| = {max_diff:.3e} ({rel:.3e} of max|reference|; tolerance 1e-4)");
    crate::outln!("  mean latency {per_run:.2} ms over {runs} runs");
    if rel > 1e-4 {
        return Err(CliError(format!(
            "demo output differs from the reference by {rel:.3e} of max|reference|"
        )));
    }
    Ok(())
}
