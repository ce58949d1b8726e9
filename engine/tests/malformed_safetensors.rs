//! Malformed-safetensors corpus (RELIABILITY.md §1, items 1–23 and 27, 32–34).
//!
//! Every file is generated in code. Each corpus case is its own `#[test]` and is also replayed
//! by `corpus_summary`, which prints one line of figures and asserts them. The loader under test
//! is `WeightFile::from_bytes_with` followed by a typed read of every tensor (`to_f32_finite`
//! for floats), as a model builder would do.

use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::{Duration, Instant};

use proptest::prelude::*;
use stairnet_engine::weight_file::{
    DType, Limits, RawTensor, WeightFile, WeightFileError as E, MAX_METADATA_ENTRIES,
};

type R = Result<WeightFile, E>;

// ---------------------------------------------------------------- file builders

/// A file to load, with the limits to load it under.
#[derive(Clone)]
struct Input {
    bytes: Vec<u8>,
    limits: Limits,
}

impl Input {
    fn limits(mut self, limits: Limits) -> Input {
        self.limits = limits;
        self
    }
}

/// Raw bytes, default limits.
fn raw(bytes: Vec<u8>) -> Input {
    Input { bytes, limits: Limits::default() }
}

/// A file with an arbitrary declared header length followed by `rest`.
fn with_len(header_len: u64, rest: &[u8]) -> Input {
    let mut bytes = header_len.to_le_bytes().to_vec();
    bytes.extend_from_slice(rest);
    raw(bytes)
}

/// Length prefix + header bytes + data.
fn file_bytes(header: &[u8], data: &[u8]) -> Vec<u8> {
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header);
    bytes.extend_from_slice(data);
    bytes
}

/// A file built from a header string and data bytes.
fn file(header: &str, data: &[u8]) -> Input {
    raw(file_bytes(header.as_bytes(), data))
}

/// One tensor-info entry; `name` is inserted verbatim (so it may hold JSON escapes) and
/// `shape` / `offsets` are raw JSON (so they may be malformed).
fn t(name: &str, dtype: &str, shape: &str, offsets: &str) -> String {
    format!(r#""{name}":{{"dtype":"{dtype}","shape":{shape},"data_offsets":{offsets}}}"#)
}

/// A header object from entries.
fn obj(entries: &[String]) -> String {
    format!("{{{}}}", entries.join(","))
}

/// A file with the single tensor `w`.
fn one(dtype: &str, shape: &str, offsets: &str, data: &[u8]) -> Input {
    file(&obj(&[t("w", dtype, shape, offsets)]), data)
}

/// A file with one tensor `w` whose info object is `info` (raw JSON).
fn info(info: &str, data: &[u8]) -> Input {
    file(&format!(r#"{{"w":{info}}}"#), data)
}

fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// `n` zero-size F32 tensors, all at offset 0.
fn many_empty_tensors(n: usize) -> String {
    let entries: Vec<String> = (0..n).map(|i| t(&format!("t{i}"), "F32", "[0]", "[0,0]")).collect();
    obj(&entries)
}

/// A `__metadata__` object with `n` entries.
fn many_metadata_entries(n: usize) -> String {
    let entries: Vec<String> = (0..n).map(|i| format!(r#""k{i}":"""#)).collect();
    format!(r#"{{"__metadata__":{{{}}}}}"#, entries.join(","))
}

/// A valid header of exactly `len` bytes (space-padded) for one F32 [1] tensor.
fn padded_header(len: usize) -> String {
    let mut h = obj(&[t("w", "F32", "[1]", "[0,4]")]);
    while h.len() < len {
        h.push(' ');
    }
    h
}

/// A small valid file: metadata, an F32 [2,2], an I8 [3] and a BF16 [1] tensor.
fn valid_small() -> Vec<u8> {
    let header = obj(&[
        r#""__metadata__":{"format":"pt"}"#.to_string(),
        t("conv.weight", "F32", "[2,2]", "[0,16]"),
        t("q", "I8", "[3]", "[16,19]"),
        t("b", "BF16", "[1]", "[19,21]"),
    ]);
    let mut data = f32_bytes(&[1.0, -2.0, 0.5, 4.0]);
    data.extend_from_slice(&[1, 0xFF, 0x80]);
    data.extend_from_slice(&0x3F80u16.to_le_bytes());
    file_bytes(header.as_bytes(), &data)
}

// ---------------------------------------------------------------- loading and invariants

/// Reads a tensor the way a model builder would, so value checks run too.
fn touch(t: &RawTensor) -> Result<(), E> {
    match t.dtype {
        d if d.is_float() => t.to_f32_finite().map(drop),
        DType::I64 => t.to_i64().map(drop),
        DType::I32 => t.to_i32().map(drop),
        DType::I16 => t.to_i16().map(drop),
        DType::I8 => t.to_i8().map(drop),
        DType::U8 => t.to_u8().map(drop),
        _ => t.to_bool().map(drop),
    }
}

fn load(input: &Input) -> R {
    let wf = WeightFile::from_bytes_with(&input.bytes, &input.limits)?;
    for t in wf.tensors() {
        touch(t)?;
    }
    Ok(wf)
}

/// Properties every accepted file must have, including agreement with the `safetensors` crate.
fn check_invariants(bytes: &[u8], wf: &WeightFile, limits: &Limits) {
    let mut total = 0usize;
    let mut names = std::collections::HashSet::new();
    for t in wf.tensors() {
        assert!(!t.name.is_empty() && t.name.len() <= limits.max_name_len);
        assert!(!t.name.chars().any(char::is_control));
        assert!(names.insert(t.name.clone()), "duplicate {}", t.name);
        assert!(t.shape.len() <= limits.max_rank);
        let numel = t.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).expect("numel overflow");
        assert_eq!(t.data.len(), numel * t.dtype.size(), "{}", t.name);
        assert_eq!(t.numel(), numel);
        assert!(std::ptr::eq(wf.get(&t.name).expect("indexed"), t));
        total += t.data.len();
    }
    assert!(wf.len() <= limits.max_tensors);
    assert_eq!(wf.names().count(), wf.len());
    assert!(total + 8 <= bytes.len());
    // Differential check: the reference implementation must accept it and see the same thing.
    let st = safetensors::SafeTensors::deserialize(bytes).expect("safetensors rejects a file we accepted");
    assert_eq!(st.len(), wf.len());
    for t in wf.tensors() {
        let v = st.tensor(&t.name).expect("crate lacks a tensor");
        assert_eq!(format!("{:?}", v.dtype()), t.dtype.name());
        assert_eq!(v.shape(), &t.shape[..]);
        assert_eq!(v.data(), &t.data[..]);
    }
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).expect("crate metadata");
    let theirs: BTreeMap<String, String> = meta.metadata().clone().unwrap_or_default().into_iter().collect();
    assert_eq!(&theirs, wf.metadata());
}

// ---------------------------------------------------------------- the corpus

/// Declares corpus cases: each becomes a `#[test]` asserting the exact error variant, and all
/// are listed by `corpus_cases()` for the summary.
macro_rules! corpus {
    ($( $(#[doc = $doc:literal])* $name:ident: $input:expr => $pat:pat $(if $guard:expr)?, )*) => {
        $(
            $(#[doc = $doc])*
            #[test]
            fn $name() {
                let input: Input = $input;
                let result = load(&input);
                assert!(
                    matches!(&result, Err($pat) $(if $guard)?),
                    "{}: got {:?}",
                    stringify!($name),
                    result.as_ref().map(|w| w.len())
                );
                if let Err(e) = &result {
                    assert!(!e.to_string().contains('\n'), "multi-line message: {e}");
                }
            }
        )*

        /// Every corpus case: name, input, and the check for its expected typed error.
        fn corpus_cases() -> Vec<(&'static str, Input, fn(&R) -> bool)> {
            vec![$( (stringify!($name), $input, |r: &R| matches!(r, Err($pat) $(if $guard)?)) ),*]
        }
    };
}

const MIB: usize = 1 << 20;
/// 2^62 + 1: times 4 wraps to 4 in 64 bits.
const WRAP4: u64 = (1 << 62) + 1;

corpus! {
    // 1–2: too short for the length prefix.
    empty_file_is_header_too_small: raw(vec![]) => E::HeaderTooSmall { file_len: 0 },
    one_byte_file_is_header_too_small: raw(vec![b'{']) => E::HeaderTooSmall { file_len: 1 },
    seven_byte_file_is_header_too_small: raw(vec![2, 0, 0, 0, 0, 0, 0]) => E::HeaderTooSmall { file_len: 7 },

    // 3–5: header length.
    header_len_u64_max_is_header_too_large:
        with_len(u64::MAX, b"{}") => E::HeaderTooLarge { header_len: u64::MAX, .. },
    header_len_above_default_cap_is_header_too_large:
        with_len(16 * MIB as u64 + 1, b"{}") => E::HeaderTooLarge { limit, .. } if *limit == 16 * MIB as u64,
    header_above_custom_cap_in_valid_file_is_header_too_large:
        file(&padded_header(MIB + 1), &[0; 4]).limits(Limits { max_header_bytes: MIB, ..Limits::default() })
        => E::HeaderTooLarge { header_len, limit } if *header_len == MIB as u64 + 1 && *limit == MIB as u64,
    header_len_past_end_of_file_is_invalid_header_length:
        with_len(100, b"{}") => E::InvalidHeaderLength { header_len: 100, file_len: 10 },
    header_len_one_past_end_is_invalid_header_length:
        with_len(3, b"{}") => E::InvalidHeaderLength { header_len: 3, file_len: 10 },
    file_above_max_file_bytes_is_file_too_large:
        raw(valid_small()).limits(Limits { max_file_bytes: 32, ..Limits::default() })
        => E::FileTooLarge { limit: 32, .. },

    // 6: header length 0.
    header_len_zero_is_invalid_header: with_len(0, b"") => E::InvalidHeader { position: 0, .. },
    header_len_zero_with_data_is_invalid_header: with_len(0, b"{}{}") => E::InvalidHeader { position: 0, .. },

    // 7: not UTF-8.
    header_not_utf8_reports_byte_position:
        raw(file_bytes(b"{\"a\xFF\":{}}", b"")) => E::InvalidUtf8 { position: 3 },
    header_with_overlong_utf8_is_invalid_utf8:
        raw(file_bytes(b"{\"\xC0\x80\":{}}", b"")) => E::InvalidUtf8 { position: 2 },
    header_with_utf8_encoded_surrogate_is_invalid_utf8:
        raw(file_bytes(b"{\"\xED\xA0\x80\":{}}", b"")) => E::InvalidUtf8 { position: 2 },

    // 8: not JSON, or not an object.
    header_not_json_is_invalid_header: file("hello world", b"") => E::InvalidHeader { position: 0, .. },
    header_json_array_is_invalid_header: file("[1,2]", b"") => E::InvalidHeader { position: 0, .. },
    header_json_string_is_invalid_header: file("\"abc\"", b"") => E::InvalidHeader { position: 0, .. },
    header_json_number_is_invalid_header: file("42", b"") => E::InvalidHeader { .. },
    header_with_byte_order_mark_is_invalid_header: file("\u{feff}{}", b"") => E::InvalidHeader { position: 0, .. },
    unterminated_header_object_is_invalid_header:
        file(obj(&[t("w", "F32", "[1]", "[0,4]")]).trim_end_matches('}'), &[0; 4])
        => E::InvalidHeader { .. },
    trailing_comma_in_header_is_invalid_header:
        file(&format!("{{{},}}", t("w", "F32", "[1]", "[0,4]")), &[0; 4]) => E::InvalidHeader { .. },
    single_quoted_key_is_invalid_header: file("{'w':{}}", b"") => E::InvalidHeader { position: 1, .. },
    unterminated_string_is_invalid_header: file("{\"abc", b"") => E::InvalidHeader { position: 1, .. },
    raw_newline_in_name_is_invalid_header:
        file(&obj(&[t("a\nb", "F32", "[1]", "[0,4]")]), &[0; 4]) => E::InvalidHeader { position: 3, .. },
    invalid_escape_in_name_is_invalid_header:
        file(&obj(&[t(r"a\x", "F32", "[1]", "[0,4]")]), &[0; 4]) => E::InvalidHeader { .. },
    lone_high_surrogate_escape_is_invalid_header:
        file(&obj(&[t(r"\ud800", "F32", "[1]", "[0,4]")]), &[0; 4]) => E::InvalidHeader { .. },
    lone_low_surrogate_escape_is_invalid_header:
        file(&obj(&[t(r"\udc00x", "F32", "[1]", "[0,4]")]), &[0; 4]) => E::InvalidHeader { .. },
    truncated_unicode_escape_is_invalid_header:
        file(&obj(&[t(r"\u12", "F32", "[1]", "[0,4]")]), &[0; 4]) => E::InvalidHeader { .. },
    tensor_info_as_array_is_invalid_header: info("[1]", b"") => E::InvalidHeader { .. },
    tensor_info_null_is_invalid_header: info("null", b"") => E::InvalidHeader { .. },
    missing_colon_is_invalid_header: file(r#"{"w" {}}"#, b"") => E::InvalidHeader { .. },

    // 9: leading whitespace.
    header_starting_with_space_is_rejected:
        file(&format!(" {}", obj(&[t("w", "F32", "[1]", "[0,4]")])), &[0; 4]) => E::HeaderMustStartWithBrace,
    header_starting_with_newline_is_rejected: file("\n{}", b"") => E::HeaderMustStartWithBrace,

    // 10: trailing characters.
    header_padded_with_nul_is_trailing_characters:
        file(&format!("{}\0\0\0", obj(&[t("w", "F32", "[1]", "[0,4]")])), &[0; 4])
        => E::InvalidHeader { reason, .. } if reason.contains("trailing"),
    header_with_two_objects_is_trailing_characters:
        file("{}{}", b"") => E::InvalidHeader { position: 2, reason } if reason.contains("trailing"),

    // 11: dtypes.
    unknown_dtype_is_unsupported:
        one("F33", "[1]", "[0,4]", &[0; 4]) => E::UnsupportedDtype { tensor, dtype } if tensor == "w" && dtype == "F33",
    lowercase_dtype_is_unsupported:
        one("f32", "[1]", "[0,4]", &[0; 4]) => E::UnsupportedDtype { dtype, .. } if dtype == "f32",
    f8_e4m3_dtype_is_unsupported:
        one("F8_E4M3", "[1]", "[0,1]", &[0; 1]) => E::UnsupportedDtype { dtype, .. } if dtype == "F8_E4M3",
    c64_dtype_is_unsupported:
        one("C64", "[1]", "[0,8]", &[0; 8]) => E::UnsupportedDtype { dtype, .. } if dtype == "C64",
    u64_dtype_is_unsupported: one("U64", "[1]", "[0,8]", &[0; 8]) => E::UnsupportedDtype { .. },
    dtype_with_trailing_space_is_unsupported: one("F32 ", "[1]", "[0,4]", &[0; 4]) => E::UnsupportedDtype { .. },
    dtype_as_number_is_invalid_header:
        info(r#"{"dtype":32,"shape":[1],"data_offsets":[0,4]}"#, &[0; 4]) => E::InvalidHeader { .. },

    // 12: dimensions.
    negative_dim_is_invalid_header: one("F32", "[-1]", "[0,4]", &[0; 4]) => E::InvalidHeader { .. },
    fractional_dim_is_invalid_header: one("F32", "[1.5]", "[0,4]", &[0; 4]) => E::InvalidHeader { .. },
    integral_float_dim_is_invalid_header: one("F32", "[1.0]", "[0,4]", &[0; 4]) => E::InvalidHeader { .. },
    exponent_dim_is_invalid_header: one("F32", "[1e0]", "[0,4]", &[0; 4]) => E::InvalidHeader { .. },
    dim_as_string_is_invalid_header: one("F32", r#"["1"]"#, "[0,4]", &[0; 4]) => E::InvalidHeader { .. },
    dim_null_is_invalid_header: one("F32", "[null]", "[0,4]", &[0; 4]) => E::InvalidHeader { .. },
    dim_with_leading_zero_is_invalid_header: one("F32", "[01]", "[0,4]", &[0; 4]) => E::InvalidHeader { .. },
    dim_above_u64_max_is_invalid_header:
        one("F32", "[18446744073709551616]", "[0,4]", &[0; 4]) => E::InvalidHeader { .. },
    shape_not_an_array_is_invalid_header: one("F32", "1", "[0,4]", &[0; 4]) => E::InvalidHeader { .. },

    // 13: data_offsets arity and type; missing / unknown / repeated fields.
    data_offsets_empty_is_invalid_header: one("F32", "[1]", "[]", &[0; 4]) => E::InvalidHeader { .. },
    data_offsets_one_entry_is_invalid_header: one("F32", "[1]", "[4]", &[0; 4]) => E::InvalidHeader { .. },
    data_offsets_three_entries_is_invalid_header: one("F32", "[1]", "[0,4,8]", &[0; 4]) => E::InvalidHeader { .. },
    negative_data_offset_is_invalid_header: one("F32", "[1]", "[-4,0]", &[0; 4]) => E::InvalidHeader { .. },
    data_offsets_as_string_is_invalid_header: one("F32", "[1]", r#""0,4""#, &[0; 4]) => E::InvalidHeader { .. },
    missing_dtype_is_invalid_header:
        info(r#"{"shape":[1],"data_offsets":[0,4]}"#, &[0; 4])
        => E::InvalidHeader { reason, .. } if reason.contains("dtype"),
    missing_shape_is_invalid_header:
        info(r#"{"dtype":"F32","data_offsets":[0,4]}"#, &[0; 4])
        => E::InvalidHeader { reason, .. } if reason.contains("shape"),
    missing_data_offsets_is_invalid_header:
        info(r#"{"dtype":"F32","shape":[1]}"#, &[0; 4])
        => E::InvalidHeader { reason, .. } if reason.contains("data_offsets"),
    empty_tensor_info_is_invalid_header: info("{}", b"") => E::InvalidHeader { .. },
    unknown_tensor_field_is_invalid_header:
        info(r#"{"dtype":"F32","shape":[1],"data_offsets":[0,4],"scale":1}"#, &[0; 4])
        => E::InvalidHeader { reason, .. } if reason.contains("unknown field"),
    repeated_tensor_field_is_invalid_header:
        info(r#"{"dtype":"F32","dtype":"F32","shape":[1],"data_offsets":[0,4]}"#, &[0; 4])
        => E::InvalidHeader { reason, .. } if reason.contains("duplicate field"),

    // 14–16: offsets.
    end_before_begin_is_invalid_offset:
        one("F32", "[1]", "[4,0]", &[0; 4]) => E::InvalidOffset { tensor, .. } if tensor == "w",
    gap_between_tensors_is_invalid_offset:
        file(&obj(&[t("a", "F32", "[1]", "[0,4]"), t("b", "F32", "[1]", "[8,12]")]), &[0; 12])
        => E::InvalidOffset { tensor, .. } if tensor == "b",
    gap_before_first_tensor_is_invalid_offset:
        one("F32", "[1]", "[4,8]", &[0; 8]) => E::InvalidOffset { tensor, .. } if tensor == "w",
    overlapping_tensors_is_invalid_offset:
        file(&obj(&[t("a", "F32", "[2]", "[0,8]"), t("b", "F32", "[2]", "[4,12]")]), &[0; 12])
        => E::InvalidOffset { tensor, .. } if tensor == "b",
    tensors_aliasing_the_same_bytes_is_invalid_offset:
        file(&obj(&[t("a", "F32", "[2]", "[0,8]"), t("b", "F32", "[2]", "[0,8]")]), &[0; 8])
        => E::InvalidOffset { reason, .. } if reason.contains("aliases"),
    zero_size_tensor_inside_another_is_invalid_offset:
        file(&obj(&[t("a", "F32", "[2]", "[0,8]"), t("z", "F32", "[0]", "[4,4]")]), &[0; 8])
        => E::InvalidOffset { tensor, .. } if tensor == "z",
    offsets_near_u64_max_are_invalid_offset:
        one("F32", "[1]", "[18446744073709551611,18446744073709551615]", &[0; 4]) => E::InvalidOffset { .. },

    // 17: data section coverage.
    offsets_past_end_of_file_is_incomplete_buffer:
        one("F32", "[4]", "[0,16]", &[0; 8]) => E::MetadataIncompleteBuffer { expected_end: 16, data_len: 8 },
    trailing_bytes_after_last_tensor_is_incomplete_buffer:
        one("F32", "[2]", "[0,8]", &[0; 12]) => E::MetadataIncompleteBuffer { expected_end: 8, data_len: 12 },
    data_without_tensors_is_incomplete_buffer:
        file("{}", &[0; 4]) => E::MetadataIncompleteBuffer { expected_end: 0, data_len: 4 },

    // 18: overflow.
    element_count_overflowing_usize_is_validation_overflow:
        one("F32", "[4294967296,4294967296]", "[0,4]", &[0; 4]) => E::ValidationOverflow { tensor } if tensor == "w",
    byte_size_overflowing_usize_is_validation_overflow:
        one("F32", &format!("[{}]", 1u64 << 62), "[0,4]", &[0; 4]) => E::ValidationOverflow { .. },
    wrapped_element_count_matching_byte_length_is_validation_overflow:
        one("F32", &format!("[{WRAP4},4]"), "[0,16]", &[0; 16]) => E::ValidationOverflow { .. },
    wrapped_byte_size_matching_byte_length_is_validation_overflow:
        one("F32", &format!("[{WRAP4}]"), "[0,4]", &[0; 4]) => E::ValidationOverflow { .. },
    byte_size_above_isize_max_is_validation_overflow:
        one("F32", &format!("[{}]", 1u64 << 61), "[0,4]", &[0; 4]) => E::ValidationOverflow { .. },
    zero_dim_hiding_an_overflowing_shape_is_validation_overflow:
        one("F32", &format!("[0,{},{}]", 1u64 << 40, 1u64 << 40), "[0,0]", b"") => E::ValidationOverflow { .. },

    // 19: size mismatch.
    shape_size_mismatch_is_tensor_invalid_info:
        one("F32", "[3]", "[0,8]", &[0; 8])
        => E::TensorInvalidInfo { tensor, expected_bytes: 12, found_bytes: 8 } if tensor == "w",
    scalar_with_two_elements_is_tensor_invalid_info:
        one("F32", "[]", "[0,8]", &[0; 8]) => E::TensorInvalidInfo { expected_bytes: 4, found_bytes: 8, .. },

    // 20: duplicate keys.
    duplicate_tensor_with_identical_spec_is_rejected:
        file(&obj(&[t("w", "F32", "[1]", "[0,4]"), t("w", "F32", "[1]", "[0,4]")]), &[0; 4])
        => E::DuplicateTensor { tensor } if tensor == "w",
    duplicate_tensor_with_different_spec_is_rejected:
        file(&obj(&[t("w", "F32", "[1]", "[0,4]"), t("w", "F32", "[1]", "[4,8]")]), &[0; 8])
        => E::DuplicateTensor { tensor } if tensor == "w",
    duplicate_tensor_spelled_with_an_escape_is_rejected:
        file(&obj(&[t("w", "F32", "[1]", "[0,4]"), t(r"\u0077", "F32", "[1]", "[4,8]")]), &[0; 8])
        => E::DuplicateTensor { tensor } if tensor == "w",

    // 21: names.
    empty_tensor_name_is_rejected:
        file(&obj(&[t("", "F32", "[1]", "[0,4]")]), &[0; 4]) => E::InvalidTensorName { name, .. } if name.is_empty(),
    tensor_name_longer_than_cap_is_rejected:
        file(&obj(&[t(&"n".repeat(1025), "F32", "[1]", "[0,4]")]), &[0; 4])
        => E::InvalidTensorName { name, .. } if name.len() == 1025,
    tensor_name_with_escaped_nul_is_rejected:
        file(&obj(&[t(r"a\u0000b", "F32", "[1]", "[0,4]")]), &[0; 4]) => E::InvalidTensorName { .. },

    // 22: rank.
    rank_nine_is_rank_too_large:
        one("F32", "[1,1,1,1,1,1,1,1,1]", "[0,4]", &[0; 4]) => E::RankTooLarge { rank: 9, limit: 8, .. },
    rank_one_million_is_rank_too_large:
        one("F32", &format!("[{}1]", "1,".repeat(999_999)), "[0,4]", &[0; 4])
        => E::RankTooLarge { rank: 1_000_000, limit: 8, .. },

    // 23: tensor count.
    hundred_thousand_empty_tensors_is_too_many_tensors:
        file(&many_empty_tensors(100_000), b"") => E::TooManyTensors { count: 65_537, limit: 65_536 },

    // __metadata__ (string → string only).
    metadata_with_number_value_is_invalid_metadata:
        file(r#"{"__metadata__":{"epochs":3}}"#, b"") => E::InvalidMetadata { key, .. } if key == "epochs",
    metadata_with_object_value_is_invalid_metadata:
        file(r#"{"__metadata__":{"cfg":{"a":"b"}}}"#, b"") => E::InvalidMetadata { key, .. } if key == "cfg",
    metadata_as_array_is_invalid_metadata:
        file(r#"{"__metadata__":["a"]}"#, b"") => E::InvalidMetadata { key, .. } if key == "__metadata__",
    metadata_null_is_invalid_metadata:
        file(r#"{"__metadata__":null}"#, b"") => E::InvalidMetadata { key, .. } if key == "__metadata__",
    metadata_with_repeated_key_is_invalid_metadata:
        file(r#"{"__metadata__":{"k":"a","k":"a"}}"#, b"") => E::InvalidMetadata { key, .. } if key == "k",
    metadata_with_too_many_entries_is_invalid_metadata:
        file(&many_metadata_entries(MAX_METADATA_ENTRIES + 1), b"")
        => E::InvalidMetadata { key, reason } if key == "__metadata__" && reason.contains("more than"),
    metadata_object_twice_is_invalid_metadata:
        file(r#"{"__metadata__":{},"__metadata__":{}}"#, b"") => E::InvalidMetadata { .. },

    // BOOL bytes.
    bool_tensor_with_byte_two_is_invalid_bool:
        one("BOOL", "[3]", "[0,3]", &[1, 0, 2]) => E::InvalidBoolValue { index: 2, value: 2, .. },

    // 27: non-finite weights, found by the load-time scan.
    nan_f32_weight_is_non_finite:
        one("F32", "[3]", "[0,12]", &f32_bytes(&[1.0, f32::NAN, 2.0]))
        => E::NonFiniteWeight { tensor, index: 1, value } if tensor == "w" && value.is_nan(),
    positive_inf_f16_weight_is_non_finite:
        one("F16", "[2]", "[0,4]", &[0x00, 0x3C, 0x00, 0x7C])
        => E::NonFiniteWeight { index: 1, value, .. } if *value == f32::INFINITY,
    negative_inf_bf16_weight_is_non_finite:
        one("BF16", "[1]", "[0,2]", &[0x80, 0xFF]) => E::NonFiniteWeight { index: 0, value, .. } if *value == f32::NEG_INFINITY,
    f64_weight_overflowing_f32_is_non_finite:
        one("F64", "[1]", "[0,8]", &1e300f64.to_le_bytes()) => E::NonFiniteWeight { index: 0, .. },
}

// ---------------------------------------------------------------- loops and timing

#[test]
fn one_to_seven_byte_files_are_header_too_small() {
    for n in 1..=7u64 {
        let r = WeightFile::from_bytes(&vec![0u8; n as usize]);
        assert!(matches!(r, Err(E::HeaderTooSmall { file_len }) if file_len == n), "{n} bytes");
    }
}

/// Item 33: every proper prefix of a valid file is a typed error.
#[test]
fn every_truncation_of_a_valid_file_is_a_typed_error() {
    let bytes = valid_small();
    assert!(load(&raw(bytes.clone())).is_ok());
    for len in 0..bytes.len() {
        let r = WeightFile::from_bytes(&bytes[..len]);
        assert!(
            matches!(
                r,
                Err(E::HeaderTooSmall { .. }
                    | E::InvalidHeaderLength { .. }
                    | E::InvalidHeader { .. }
                    | E::MetadataIncompleteBuffer { .. })
            ),
            "prefix of {len} bytes: {r:?}"
        );
    }
}

/// Item 34: flipping any single bit of the length prefix or the header gives a typed error or
/// a file that satisfies every invariant (and that the `safetensors` crate reads identically).
#[test]
fn every_header_bit_flip_is_an_error_or_a_valid_load() {
    let bytes = valid_small();
    let header_end = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let (mut errors, mut accepted) = (0, 0);
    for byte in 0..header_end {
        for bit in 0..8 {
            let mut m = bytes.clone();
            m[byte] ^= 1 << bit;
            match load(&raw(m.clone())) {
                Ok(wf) => {
                    check_invariants(&m, &wf, &Limits::default());
                    accepted += 1;
                }
                Err(e) => {
                    assert!(!e.to_string().contains('\n'));
                    errors += 1;
                }
            }
        }
    }
    assert_eq!(errors + accepted, header_end * 8);
    assert!(errors > accepted, "{errors} errors, {accepted} accepted");
}

/// Item 23: the count cap is enforced while parsing, in well under 100 ms.
#[test]
fn hundred_thousand_empty_tensors_are_rejected_fast() {
    let bytes = file_bytes(many_empty_tensors(100_000).as_bytes(), b"");
    // Best of three, so a busy machine does not fail the test; each run must be a typed error.
    let mut best = Duration::MAX;
    for _ in 0..3 {
        let start = Instant::now();
        let r = WeightFile::from_bytes(&bytes);
        best = best.min(start.elapsed());
        assert!(matches!(r, Err(E::TooManyTensors { count: 65_537, limit: 65_536 })), "{r:?}");
    }
    // Timing is a benchmark figure, not a test: print it (RELIABILITY.md reports it) and only
    // guard against a pathological (quadratic or hanging) parse with a bound 50x the target.
    println!("100 000 empty tensors rejected in {best:?} (target < 100 ms)");
    assert!(best < Duration::from_secs(5), "took {best:?}");
    // The same file is valid once the cap allows it, so the error really is the count.
    let roomy = Limits { max_tensors: 100_000, ..Limits::default() };
    assert_eq!(WeightFile::from_bytes_with(&bytes, &roomy).map(|w| w.len()).ok(), Some(100_000));
    // A small cap stops parsing early.
    let tight = Limits { max_tensors: 10, ..Limits::default() };
    assert!(matches!(
        WeightFile::from_bytes_with(&bytes, &tight),
        Err(E::TooManyTensors { count: 11, limit: 10 })
    ));
}

// ---------------------------------------------------------------- accepted files

#[test]
fn valid_small_file_loads_with_expected_values() {
    let bytes = valid_small();
    let wf = load(&raw(bytes.clone())).expect("valid");
    check_invariants(&bytes, &wf, &Limits::default());
    assert_eq!(wf.len(), 3);
    assert!(!wf.is_empty());
    assert_eq!(wf.names().collect::<Vec<_>>(), ["conv.weight", "q", "b"]);
    assert_eq!(wf.metadata().get("format").map(String::as_str), Some("pt"));
    let w = wf.get("conv.weight").unwrap();
    assert_eq!((w.dtype, &w.shape[..], w.numel()), (DType::F32, &[2, 2][..], 4));
    assert_eq!(w.to_f32().unwrap(), [1.0, -2.0, 0.5, 4.0]);
    assert_eq!(wf.get("q").unwrap().to_i8().unwrap(), [1, -1, -128]);
    assert_eq!(wf.get("b").unwrap().to_f32().unwrap(), [1.0]);
    assert!(wf.get("missing").is_none());
    assert!(matches!(wf.require("missing"), Err(E::TensorNotFound { tensor }) if tensor == "missing"));
    assert_eq!(wf.subnormal_count(), 0);
}

#[test]
fn header_padded_with_spaces_and_inner_whitespace_is_accepted() {
    let header = "{\n  \"w\" : { \"dtype\" : \"F32\" ,\t\"shape\" : [ 1 , 2 ] ,\r\n \"data_offsets\" : [ 0 , 8 ] }\n}   ";
    let bytes = file_bytes(header.as_bytes(), &f32_bytes(&[3.0, 4.0]));
    let wf = load(&raw(bytes.clone())).expect("valid");
    check_invariants(&bytes, &wf, &Limits::default());
    assert_eq!(wf.get("w").unwrap().to_f32().unwrap(), [3.0, 4.0]);
}

#[test]
fn header_above_custom_cap_loads_under_default_cap() {
    let input = file(&padded_header(MIB + 1), &[0; 4]);
    assert_eq!(load(&input).map(|w| w.len()).ok(), Some(1));
}

#[test]
fn metadata_at_the_entry_cap_is_accepted() {
    let wf = load(&file(&many_metadata_entries(MAX_METADATA_ENTRIES), b"")).expect("valid");
    assert_eq!(wf.metadata().len(), MAX_METADATA_ENTRIES);
}

#[test]
fn empty_header_object_is_an_empty_file() {
    let wf = load(&file("{}", b"")).expect("valid");
    assert!(wf.is_empty());
    assert!(wf.metadata().is_empty());
}

#[test]
fn zero_size_and_scalar_tensors_load() {
    let header = obj(&[
        t("empty", "F32", "[0,3]", "[0,0]"),
        t("s", "F32", "[]", "[0,4]"),
        t("also_empty", "I8", "[5,0]", "[4,4]"),
    ]);
    let bytes = file_bytes(header.as_bytes(), &f32_bytes(&[7.5]));
    let wf = load(&raw(bytes.clone())).expect("valid");
    check_invariants(&bytes, &wf, &Limits::default());
    assert_eq!(wf.get("empty").unwrap().numel(), 0);
    assert_eq!(wf.get("empty").unwrap().to_f32().unwrap(), Vec::<f32>::new());
    assert_eq!(wf.get("s").unwrap().to_f32().unwrap(), [7.5]);
    assert!(matches!(
        wf.get("empty").unwrap().check_shape(&[3]),
        Err(E::ShapeMismatch { tensor, expected, found }) if tensor == "empty" && expected == [3] && found == [0, 3]
    ));
    assert!(wf.get("s").unwrap().check_shape(&[]).is_ok());
}

#[test]
fn tensors_are_in_offset_order_regardless_of_header_order() {
    let header = obj(&[t("second", "F32", "[1]", "[4,8]"), t("first", "F32", "[1]", "[0,4]")]);
    let wf = load(&file(&header, &f32_bytes(&[1.0, 2.0]))).expect("valid");
    assert_eq!(wf.names().collect::<Vec<_>>(), ["first", "second"]);
    assert_eq!(wf.get("second").unwrap().to_f32().unwrap(), [2.0]);
}

/// Item 32: data at every alignment, in particular header length ≡ 5 (mod 8).
#[test]
fn unaligned_f32_data_loads_correctly() {
    let values = [1.5f32, -0.25, 3.0e-3, f32::MAX, f32::MIN_POSITIVE, -7.0];
    let base = obj(&[t("w", "F32", "[2,3]", "[0,24]")]);
    for pad in 0..8 {
        let header = format!("{base}{}", " ".repeat(pad));
        let bytes = file_bytes(header.as_bytes(), &f32_bytes(&values));
        let wf = load(&raw(bytes.clone())).expect("valid");
        check_invariants(&bytes, &wf, &Limits::default());
        assert_eq!(wf.get("w").unwrap().to_f32().unwrap(), values, "header length {}", header.len());
    }
    let mut header = base.clone();
    while header.len() % 8 != 5 {
        header.push(' ');
    }
    let bytes = file_bytes(header.as_bytes(), &f32_bytes(&values));
    assert_eq!((8 + header.len()) % 8, 5, "data starts at an offset ≡ 5 (mod 8)");
    let w = WeightFile::from_bytes(&bytes).expect("valid");
    assert_eq!(w.get("w").unwrap().to_f32_finite().unwrap(), values);
}

#[test]
fn escaped_names_and_metadata_are_decoded() {
    let header = obj(&[
        r#""__metadata__":{"note":"line1\nline2 \"q\" \\ \/","caf\u00e9":"\ud83d\ude00"}"#.to_string(),
        t(r"blocks.0\/w\u00e9", "F32", "[1]", "[0,4]"),
    ]);
    let bytes = file_bytes(header.as_bytes(), &f32_bytes(&[1.0]));
    let wf = load(&raw(bytes.clone())).expect("valid");
    check_invariants(&bytes, &wf, &Limits::default());
    assert!(wf.get("blocks.0/wé").is_some());
    assert_eq!(wf.metadata()["note"], "line1\nline2 \"q\" \\ /");
    assert_eq!(wf.metadata()["café"], "\u{1F600}");
}

#[test]
fn f16_known_bit_patterns_convert_exactly() {
    let bits: [u16; 8] = [0x3C00, 0xC000, 0x7BFF, 0x0001, 0x0400, 0x8000, 0x3555, 0x7E00];
    let data: Vec<u8> = bits.iter().flat_map(|b| b.to_le_bytes()).collect();
    let wf = load(&one("F16", "[8]", "[0,16]", &data).limits(Limits::default())).err();
    assert!(matches!(wf, Some(E::NonFiniteWeight { index: 7, .. })), "the NaN is found by the scan");
    let w = WeightFile::from_bytes(&one("F16", "[8]", "[0,16]", &data).bytes).unwrap();
    let v = w.get("w").unwrap().to_f32().unwrap();
    assert_eq!(v[..5], [1.0, -2.0, 65504.0, 2f32.powi(-24), 2f32.powi(-14)]);
    assert!(v[5] == 0.0 && v[5].is_sign_negative());
    assert_eq!(v[6], 0.333_251_95);
    assert!(v[7].is_nan());
    assert_eq!(w.subnormal_count(), 1, "0x0001 is the only f16 subnormal");
}

#[test]
fn bf16_known_bit_patterns_convert_exactly() {
    let bits: [u16; 6] = [0x3F80, 0xC040, 0x7F7F, 0x4049, 0x0001, 0x0080];
    let data: Vec<u8> = bits.iter().flat_map(|b| b.to_le_bytes()).collect();
    let wf = load(&one("BF16", "[6]", "[0,12]", &data)).expect("valid");
    let v = wf.get("w").unwrap().to_f32_finite().unwrap();
    assert_eq!(
        v,
        [1.0, -3.0, f32::from_bits(0x7F7F_0000), 3.140625, f32::from_bits(1 << 16), f32::MIN_POSITIVE]
    );
    assert_eq!(wf.subnormal_count(), 1);
}

#[test]
fn f64_and_integer_views_read_little_endian() {
    let header = obj(&[
        t("d", "F64", "[2]", "[0,16]"),
        t("i64", "I64", "[1]", "[16,24]"),
        t("i32", "I32", "[1]", "[24,28]"),
        t("i16", "I16", "[1]", "[28,30]"),
        t("u8", "U8", "[2]", "[30,32]"),
        t("flags", "BOOL", "[2]", "[32,34]"),
    ]);
    let mut data = Vec::new();
    data.extend(0.1f64.to_le_bytes());
    data.extend((-2.5f64).to_le_bytes());
    data.extend((-5i64).to_le_bytes());
    data.extend(0x0102_0304i32.to_le_bytes());
    data.extend((-300i16).to_le_bytes());
    data.extend([0, 255, 1, 0]);
    let bytes = file_bytes(header.as_bytes(), &data);
    let wf = load(&raw(bytes.clone())).expect("valid");
    check_invariants(&bytes, &wf, &Limits::default());
    assert_eq!(wf.get("d").unwrap().to_f32().unwrap(), [0.1f32, -2.5]);
    assert_eq!(wf.get("i64").unwrap().to_i64().unwrap(), [-5]);
    assert_eq!(wf.get("i32").unwrap().to_i32().unwrap(), [0x0102_0304]);
    assert_eq!(wf.get("i16").unwrap().to_i16().unwrap(), [-300]);
    assert_eq!(wf.get("u8").unwrap().to_u8().unwrap(), [0, 255]);
    assert_eq!(wf.get("flags").unwrap().to_bool().unwrap(), [true, false]);
    let i32t = wf.get("i32").unwrap();
    assert!(matches!(
        i32t.to_f32(),
        Err(E::WrongDtype { tensor, expected, found: DType::I32 }) if tensor == "i32" && expected == "float"
    ));
    assert!(matches!(i32t.to_i8(), Err(E::WrongDtype { found: DType::I32, .. })));
    assert!(matches!(wf.get("d").unwrap().to_i64(), Err(E::WrongDtype { found: DType::F64, .. })));
    assert!(matches!(wf.get("flags").unwrap().to_f32_finite(), Err(E::WrongDtype { .. })));
}

#[test]
fn hand_built_tensor_with_wrong_length_is_tensor_invalid_info() {
    let t = RawTensor { name: "h".into(), dtype: DType::F32, shape: vec![2], data: vec![0; 7] };
    assert!(matches!(t.to_f32(), Err(E::TensorInvalidInfo { expected_bytes: 8, found_bytes: 7, .. })));
    let huge = RawTensor { name: "h".into(), dtype: DType::I8, shape: vec![usize::MAX, 2], data: vec![] };
    assert_eq!(huge.numel(), usize::MAX);
    assert!(matches!(huge.to_i8(), Err(E::TensorInvalidInfo { .. })));
}

/// Item 28: subnormals are accepted and counted.
#[test]
fn subnormal_weights_are_counted_not_rejected() {
    let values = [1e-40f32, -1e-41, 1.0, f32::MIN_POSITIVE, f32::from_bits(1)];
    let wf = load(&one("F32", "[5]", "[0,20]", &f32_bytes(&values))).expect("subnormals are valid");
    assert_eq!(wf.subnormal_count(), 3);
    assert_eq!(wf.get("w").unwrap().subnormal_count(), 3);
    assert_eq!(wf.get("w").unwrap().to_f32_finite().unwrap(), values);
}

#[test]
fn dtype_names_round_trip() {
    for d in DType::ALL {
        assert_eq!(DType::from_name(d.name()), Some(d));
        assert_eq!(d.to_string(), d.name());
        assert!(d.size() >= 1);
    }
    assert_eq!(DType::from_name("bool"), None);
    assert_eq!(DType::Bool.name(), "BOOL");
    assert_eq!((DType::BF16.size(), DType::F64.size()), (2, 8));
}

// ---------------------------------------------------------------- reading from disk

fn scratch_dir(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("stairnet-malformed-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn read_from_disk_matches_from_bytes_and_checks_size_first() {
    let dir = scratch_dir("read");
    let path = dir.join("small.safetensors");
    let bytes = valid_small();
    std::fs::write(&path, &bytes).unwrap();
    let a = WeightFile::read(&path).expect("valid");
    let b = WeightFile::from_bytes(&bytes).unwrap();
    assert_eq!(a.names().collect::<Vec<_>>(), b.names().collect::<Vec<_>>());
    for (x, y) in a.tensors().iter().zip(b.tensors()) {
        assert_eq!((&x.name, x.dtype, &x.shape, &x.data), (&y.name, y.dtype, &y.shape, &y.data));
    }
    let tiny = Limits { max_file_bytes: 16, ..Limits::default() };
    assert!(matches!(
        WeightFile::read_with(&path, &tiny),
        Err(E::FileTooLarge { file_len, limit: 16 }) if file_len == bytes.len() as u64
    ));
    // Truncated and over-long files on disk are typed errors too.
    std::fs::write(&path, &bytes[..bytes.len() - 1]).unwrap();
    assert!(matches!(WeightFile::read(&path), Err(E::MetadataIncompleteBuffer { .. })));
    std::fs::write(&path, [&bytes[..], b"x"].concat()).unwrap();
    assert!(matches!(WeightFile::read(&path), Err(E::MetadataIncompleteBuffer { .. })));
    std::fs::write(&path, &bytes[..5]).unwrap();
    assert!(matches!(WeightFile::read(&path), Err(E::HeaderTooSmall { file_len: 5 })));
    std::fs::write(&path, with_len(u64::MAX, b"{}").bytes).unwrap();
    assert!(matches!(WeightFile::read(&path), Err(E::HeaderTooLarge { .. })));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Item 35: the file is read into owned memory, so replacing or truncating it afterwards
/// cannot affect a loaded `WeightFile`.
#[test]
fn loaded_file_is_unaffected_by_later_changes_to_the_file() {
    let dir = scratch_dir("owned");
    let path = dir.join("w.safetensors");
    std::fs::write(&path, valid_small()).unwrap();
    let wf = WeightFile::read(&path).unwrap();
    std::fs::write(&path, b"garbage").unwrap();
    assert_eq!(wf.get("conv.weight").unwrap().to_f32().unwrap(), [1.0, -2.0, 0.5, 4.0]);
    std::fs::remove_file(&path).unwrap();
    assert_eq!(wf.get("q").unwrap().to_i8().unwrap(), [1, -1, -128]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn read_missing_file_or_directory_is_io_error() {
    let dir = scratch_dir("missing");
    let r = WeightFile::read(&dir.join("nope.safetensors"));
    assert!(
        matches!(&r, Err(E::Io { kind: std::io::ErrorKind::NotFound, path, .. }) if path.contains("nope"))
    );
    assert!(!r.unwrap_err().to_string().contains('\n'));
    assert!(matches!(WeightFile::read(&dir), Err(E::Io { .. })));
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------- summary and fuzzing

/// Runs `f` and reports whether it panicked.
fn no_panic<T>(f: impl FnOnce() -> T) -> Option<T> {
    catch_unwind(AssertUnwindSafe(f)).ok()
}

/// Replays the whole corpus, the truncation loop and the bit-flip loop; prints one line of
/// figures and asserts them (RELIABILITY §6).
#[test]
fn corpus_summary() {
    let (mut tried, mut typed, mut panics) = (0usize, 0usize, 0usize);
    let mut wrong = Vec::new();
    for (name, input, expected) in corpus_cases() {
        tried += 1;
        match no_panic(|| load(&input)) {
            None => panics += 1,
            Some(r) if expected(&r) => typed += 1,
            Some(r) => wrong.push(format!("{name}: {:?}", r.map(|w| w.len()))),
        }
    }
    let bytes = valid_small();
    let (mut cut, mut cut_typed) = (0usize, 0usize);
    for len in 0..bytes.len() {
        cut += 1;
        match no_panic(|| load(&raw(bytes[..len].to_vec()))) {
            None => panics += 1,
            Some(Err(_)) => cut_typed += 1,
            Some(Ok(_)) => wrong.push(format!("prefix {len} accepted")),
        }
    }
    let header_end = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let (mut flips, mut flip_errors, mut flip_ok) = (0usize, 0usize, 0usize);
    for bit in 0..header_end * 8 {
        let mut m = bytes.clone();
        m[bit / 8] ^= 1 << (bit % 8);
        flips += 1;
        match no_panic(|| load(&raw(m.clone()))) {
            None => panics += 1,
            Some(Err(_)) => flip_errors += 1,
            Some(Ok(wf)) => {
                check_invariants(&m, &wf, &Limits::default());
                flip_ok += 1;
            }
        }
    }
    println!(
        "safetensors corpus: {tried} tried, {typed} typed errors, {panics} panics; \
         truncations: {cut} tried, {cut_typed} typed errors; \
         header bit flips: {flips} tried, {flip_errors} typed errors, {flip_ok} accepted with invariants"
    );
    assert!(wrong.is_empty(), "unexpected results: {wrong:#?}");
    assert_eq!(panics, 0);
    assert_eq!(typed, tried);
    assert_eq!(cut_typed, cut);
    assert_eq!(flip_errors + flip_ok, flips);
    assert!(tried >= 35, "only {tried} corpus cases");
}

/// JSON-ish tokens for structured random headers.
const TOKENS: &[&str] = &[
    "{",
    "}",
    "[",
    "]",
    ":",
    ",",
    " ",
    "\"w\"",
    "\"v\"",
    "\"dtype\"",
    "\"shape\"",
    "\"data_offsets\"",
    "\"__metadata__\"",
    "\"F32\"",
    "\"F16\"",
    "\"BOOL\"",
    "\"I8\"",
    "0",
    "1",
    "4",
    "8",
    "-1",
    "1.5",
    "18446744073709551615",
    "\"\\u0000\"",
    "\"\\ud800\"",
    "null",
    "\"\"",
];

fn header_from_tokens(tokens: &[usize]) -> String {
    tokens.iter().map(|&i| TOKENS[i % TOKENS.len()]).collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..300)) {
        if let Ok(wf) = load(&raw(bytes.clone())) {
            check_invariants(&bytes, &wf, &Limits::default());
        }
    }

    #[test]
    fn random_token_headers_never_panic(
        tokens in prop::collection::vec(0usize..TOKENS.len(), 0..60),
        data in prop::collection::vec(any::<u8>(), 0..24),
    ) {
        let bytes = file_bytes(header_from_tokens(&tokens).as_bytes(), &data);
        if let Ok(wf) = load(&raw(bytes.clone())) {
            check_invariants(&bytes, &wf, &Limits::default());
        }
    }

    #[test]
    fn random_mutations_of_a_valid_file_never_panic(
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>(), 0u8..4), 1..8),
    ) {
        let mut bytes = valid_small();
        for (at, value, op) in edits {
            let i = at.index(bytes.len().max(1));
            match op {
                0 if i < bytes.len() => bytes[i] = value,
                1 => bytes.insert(i.min(bytes.len()), value),
                2 if i < bytes.len() => { bytes.remove(i); }
                _ => bytes.truncate(i),
            }
        }
        if let Ok(wf) = load(&raw(bytes.clone())) {
            check_invariants(&bytes, &wf, &Limits::default());
        }
    }
}
