//! The error type of the weight-file reader and writer.

use std::fmt;

use super::DType;

/// Longest tensor name, key or dtype string echoed verbatim in an error message.
const SHOWN_CHARS: usize = 80;

/// Everything that can be wrong with a weight (or input-tensor) file.
///
/// `Display` is one line and names the tensor, byte offset or limit involved. Byte positions
/// in [`InvalidUtf8`](Self::InvalidUtf8) and [`InvalidHeader`](Self::InvalidHeader) count from
/// the first byte of the JSON header (file offset 8).
#[derive(Debug)]
#[non_exhaustive]
pub enum WeightFileError {
    /// An I/O operation on `path` failed.
    Io {
        /// The file or directory involved.
        path: String,
        /// The kind of the underlying `std::io::Error`.
        kind: std::io::ErrorKind,
        /// The text of the underlying error (and what was being done).
        message: String,
    },
    /// The file is shorter than the 8-byte header-length prefix.
    HeaderTooSmall {
        /// Length of the file in bytes.
        file_len: u64,
    },
    /// The declared header length exceeds [`Limits::max_header_bytes`](super::Limits).
    HeaderTooLarge {
        /// Declared (or, when writing, actual) header length.
        header_len: u64,
        /// The configured cap.
        limit: u64,
    },
    /// The declared header length runs past the end of the file.
    InvalidHeaderLength {
        /// Declared header length.
        header_len: u64,
        /// Length of the file in bytes.
        file_len: u64,
    },
    /// The file exceeds [`Limits::max_file_bytes`](super::Limits).
    FileTooLarge {
        /// Length of the file in bytes.
        file_len: u64,
        /// The configured cap.
        limit: u64,
    },
    /// The header is not valid UTF-8.
    InvalidUtf8 {
        /// Header byte offset of the first invalid byte.
        position: usize,
    },
    /// The header starts with whitespace instead of `{` (rejected in strict mode).
    HeaderMustStartWithBrace,
    /// The header is not valid JSON or does not have the safetensors structure.
    InvalidHeader {
        /// Header byte offset where the problem was found.
        position: usize,
        /// What is wrong.
        reason: String,
    },
    /// A tensor declares a dtype stairnet does not read.
    UnsupportedDtype {
        /// Tensor name.
        tensor: String,
        /// The declared dtype string.
        dtype: String,
    },
    /// A tensor's `data_offsets` are reversed, leave a gap, overlap or alias another tensor.
    InvalidOffset {
        /// Tensor name.
        tensor: String,
        /// What is wrong.
        reason: String,
    },
    /// The tensors do not exactly cover the data section (bytes missing or trailing).
    MetadataIncompleteBuffer {
        /// End of the last tensor, relative to the start of the data section.
        expected_end: u64,
        /// Actual length of the data section.
        data_len: u64,
    },
    /// A tensor's element count or byte size does not fit in the address space.
    ValidationOverflow {
        /// Tensor name.
        tensor: String,
    },
    /// A tensor's byte range length does not match its shape and dtype.
    TensorInvalidInfo {
        /// Tensor name.
        tensor: String,
        /// Bytes implied by shape × dtype size.
        expected_bytes: u64,
        /// Bytes given by `data_offsets` (or the data slice, when writing).
        found_bytes: u64,
    },
    /// The same tensor name appears twice.
    DuplicateTensor {
        /// Tensor name.
        tensor: String,
    },
    /// A tensor name is empty, too long, reserved or contains control characters.
    InvalidTensorName {
        /// The offending name.
        name: String,
        /// What is wrong.
        reason: String,
    },
    /// A tensor has more dimensions than [`Limits::max_rank`](super::Limits).
    RankTooLarge {
        /// Tensor name.
        tensor: String,
        /// Declared rank.
        rank: usize,
        /// The configured cap.
        limit: usize,
    },
    /// The file has more tensors than [`Limits::max_tensors`](super::Limits).
    ///
    /// Parsing stops as soon as the cap is exceeded, so `count` is `limit + 1`.
    TooManyTensors {
        /// Number of tensors seen when parsing stopped.
        count: usize,
        /// The configured cap.
        limit: usize,
    },
    /// `__metadata__` is not an object of string → string, a key repeats, or it has more than
    /// [`MAX_METADATA_ENTRIES`](super::MAX_METADATA_ENTRIES) entries.
    InvalidMetadata {
        /// The metadata key involved (`__metadata__` for the object itself).
        key: String,
        /// What is wrong.
        reason: String,
    },
    /// A `BOOL` tensor holds a byte other than 0 or 1.
    InvalidBoolValue {
        /// Tensor name.
        tensor: String,
        /// Element index.
        index: usize,
        /// The byte found.
        value: u8,
    },
    /// A tensor was read as a type its dtype cannot provide.
    WrongDtype {
        /// Tensor name.
        tensor: String,
        /// What the caller asked for (`"float"`, `"I8"`, ...).
        expected: String,
        /// The tensor's dtype.
        found: DType,
    },
    /// A float tensor holds NaN or ±Inf.
    NonFiniteWeight {
        /// Tensor name.
        tensor: String,
        /// Element index (row-major).
        index: usize,
        /// The value found (after conversion to f32).
        value: f32,
    },
    /// A tensor required by the caller is absent.
    TensorNotFound {
        /// Tensor name.
        tensor: String,
    },
    /// A tensor's shape is not what the caller expects.
    ShapeMismatch {
        /// Tensor name.
        tensor: String,
        /// Expected shape.
        expected: Vec<usize>,
        /// Actual shape.
        found: Vec<usize>,
    },
}

/// Formats a file-provided string for a one-line message: quoted, escaped, shortened.
pub(crate) struct Shown<'a>(pub &'a str);

impl fmt::Display for Shown<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let total = self.0.chars().count();
        if total <= SHOWN_CHARS {
            write!(f, "{:?}", self.0)
        } else {
            let head: String = self.0.chars().take(SHOWN_CHARS).collect();
            write!(f, "{head:?}… ({} bytes)", self.0.len())
        }
    }
}

impl fmt::Display for WeightFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use WeightFileError as E;
        match self {
            E::Io { path, kind, message } if path.is_empty() => write!(f, "I/O error: {message} ({kind:?})"),
            E::Io { path, kind, message } => write!(f, "I/O error on {}: {message} ({kind:?})", Shown(path)),
            E::HeaderTooSmall { file_len } => {
                write!(f, "file is {file_len} bytes, shorter than the 8-byte safetensors header length")
            }
            E::HeaderTooLarge { header_len, limit } => {
                write!(f, "header length {header_len} bytes exceeds the limit of {limit} bytes")
            }
            E::InvalidHeaderLength { header_len, file_len } => {
                write!(f, "header length {header_len} bytes runs past the end of the {file_len}-byte file")
            }
            E::FileTooLarge { file_len, limit } => {
                write!(f, "file is {file_len} bytes, above the limit of {limit} bytes")
            }
            E::InvalidUtf8 { position } => {
                write!(f, "header is not UTF-8: invalid byte at header offset {position}")
            }
            E::HeaderMustStartWithBrace => write!(f, "header must start with '{{' (no leading whitespace)"),
            E::InvalidHeader { position, reason } => {
                write!(f, "invalid header at header offset {position}: {reason}")
            }
            E::UnsupportedDtype { tensor, dtype } => {
                write!(f, "tensor {}: unsupported dtype {}", Shown(tensor), Shown(dtype))
            }
            E::InvalidOffset { tensor, reason } => {
                write!(f, "tensor {}: invalid data_offsets: {reason}", Shown(tensor))
            }
            E::MetadataIncompleteBuffer { expected_end, data_len } => {
                write!(f, "tensors end at data byte {expected_end} but the data section is {data_len} bytes")
            }
            E::ValidationOverflow { tensor } => {
                write!(f, "tensor {}: shape too large (element count or byte size overflows)", Shown(tensor))
            }
            E::TensorInvalidInfo { tensor, expected_bytes, found_bytes } => write!(
                f,
                "tensor {}: shape and dtype need {expected_bytes} bytes but {found_bytes} are given",
                Shown(tensor)
            ),
            E::DuplicateTensor { tensor } => write!(f, "tensor {} appears more than once", Shown(tensor)),
            E::InvalidTensorName { name, reason } => {
                write!(f, "invalid tensor name {}: {reason}", Shown(name))
            }
            E::RankTooLarge { tensor, rank, limit } => {
                write!(f, "tensor {}: rank {rank} exceeds the limit of {limit}", Shown(tensor))
            }
            E::TooManyTensors { count, limit } => {
                write!(f, "too many tensors: {count} seen, the limit is {limit}")
            }
            E::InvalidMetadata { key, reason } => {
                write!(f, "invalid __metadata__ entry {}: {reason}", Shown(key))
            }
            E::InvalidBoolValue { tensor, index, value } => {
                write!(f, "tensor {}: BOOL element {index} is {value}, not 0 or 1", Shown(tensor))
            }
            E::WrongDtype { tensor, expected, found } => {
                write!(f, "tensor {}: expected dtype {expected}, found {}", Shown(tensor), found.name())
            }
            E::NonFiniteWeight { tensor, index, value } => {
                write!(f, "tensor {}: element {index} is {value}, weights must be finite", Shown(tensor))
            }
            E::TensorNotFound { tensor } => write!(f, "tensor {} not found", Shown(tensor)),
            E::ShapeMismatch { tensor, expected, found } => {
                write!(f, "tensor {}: expected shape {expected:?}, found {found:?}", Shown(tensor))
            }
        }
    }
}

impl std::error::Error for WeightFileError {}

impl WeightFileError {
    /// Builds an [`Io`](Self::Io) error from `err`, naming `path` and the operation `doing`.
    pub fn io(path: &std::path::Path, doing: &str, err: &std::io::Error) -> WeightFileError {
        WeightFileError::Io {
            path: path.display().to_string(),
            kind: err.kind(),
            message: format!("{doing}: {err}"),
        }
    }

    /// Shorthand for an [`InvalidHeader`](Self::InvalidHeader) error.
    pub(crate) fn header(position: usize, reason: impl Into<String>) -> WeightFileError {
        WeightFileError::InvalidHeader { position, reason: reason.into() }
    }
}
