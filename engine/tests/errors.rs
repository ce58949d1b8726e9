//! The engine error's stable codes and one-line messages.

use stairnet_engine::weight_file::WeightFileError;
use stairnet_engine::{Error, ErrorCode, TensorProblem};

fn every_variant() -> Vec<Error> {
    vec![
        Error::WeightFile(WeightFileError::HeaderTooSmall { file_len: 3 }),
        Error::WeightMismatch {
            arch: "mobilenetv2_100".into(),
            problems: vec![TensorProblem::Missing { tensor: "conv_stem.weight".into() }],
        },
        Error::UnknownArch { name: "resnet".into(), known: vec!["mobilenetv2_100"] },
        Error::MissingArch,
        Error::InvalidConfig { key: "threads".into(), reason: "too many threads".into() },
        Error::InputShape { expected: "[N, 3, H, W]".into(), found: vec![1, 2], reason: "rank 2".into() },
        Error::NonFiniteInput { index: 4, value: f32::NAN },
        Error::NonFiniteOutput { index: 1 },
        Error::MemoryLimit { what: "activation arena", needed: 59_213_440_064, limit: 4 << 30 },
        Error::UnknownName { kind: "input", name: "frames".into(), known: vec!["input".into()] },
        Error::internal("plan step 3 has no geometry"),
    ]
}

#[test]
fn codes_are_the_documented_numbers() {
    let codes: Vec<i32> = every_variant().iter().map(|e| e.code() as i32).collect();
    assert_eq!(codes, [3, 3, 2, 2, 2, 4, 4, 5, 6, 7, 99]);
    assert_eq!(ErrorCode::Internal as i32, 99);
}

#[test]
fn messages_are_one_line_and_name_the_problem() {
    for e in every_variant() {
        let msg = e.to_string();
        assert!(!msg.is_empty());
        assert!(!msg.contains('\n'), "{msg:?}");
    }
    let m =
        Error::MemoryLimit { what: "activation arena", needed: 59_213_440_064, limit: 4 << 30 }.to_string();
    assert!(m.contains("56471 MiB") && m.contains("4096 MiB") && m.contains("activation arena"), "{m}");
    let u = Error::UnknownName { kind: "state", name: "h".into(), known: vec!["c".into(), "buf".into()] };
    assert_eq!(u.to_string(), "no state named \"h\" (known: c, buf)");
    assert!(Error::internal("x").to_string().starts_with("internal error"));
}
