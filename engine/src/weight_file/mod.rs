//! Strict safetensors reading and atomic writing.
//!
//! [`WeightFile`] reads a whole safetensors file into owned memory (no mmap, so a file
//! replaced or truncated after loading cannot affect it) and validates it completely before
//! returning anything. Besides what the `safetensors` crate checks, it rejects:
//!
//! * files, headers, tensor counts, ranks and names above the caps in [`Limits`]
//!   (checked before allocating, and the tensor count while parsing);
//! * headers that start with whitespace, end with anything but JSON whitespace (e.g. NUL
//!   padding), are not UTF-8, or repeat a key (tensor, metadata or field — even with an
//!   identical value);
//! * tensor-info objects with unknown or missing fields, numbers that are negative,
//!   fractional, exponent-form or above `u64::MAX`, and `data_offsets` without exactly 2 entries;
//! * empty tensor names, names with control characters, and `__metadata__` values that are
//!   not an object of string → string;
//! * dtypes outside [`DType`];
//! * shapes whose byte size (with zero dimensions counted as 1) exceeds `isize::MAX`;
//! * byte ranges that are reversed, mismatch the shape, leave gaps, overlap, alias, run past
//!   the data or leave trailing bytes;
//! * BOOL tensors holding bytes other than 0 and 1.
//!
//! Tensor data is copied out with `from_le_bytes`, so any alignment of the data section works.
//! NaN/Inf are detected by [`RawTensor::to_f32_finite`]; subnormals are only counted.
//! [`write_atomic`] writes files through a temporary file and a rename.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::io::Read;
use std::path::Path;

mod error;
mod header;
mod tensor;
mod write;

pub use error::WeightFileError;
pub use tensor::RawTensor;
pub use write::{write_atomic, write_f32_atomic, TensorToWrite};

use header::{parse_header, Layout};

/// Element types a safetensors file may declare that stairnet understands.
///
/// Any other dtype string (`F8_*`, `C64`, `U16`, `U32`, `U64`, lowercase spellings, …) is
/// rejected with [`WeightFileError::UnsupportedDtype`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    /// IEEE binary64.
    F64,
    /// IEEE binary32.
    F32,
    /// IEEE binary16.
    F16,
    /// bfloat16.
    BF16,
    /// Signed 64-bit integer.
    I64,
    /// Signed 32-bit integer.
    I32,
    /// Signed 16-bit integer.
    I16,
    /// Signed 8-bit integer.
    I8,
    /// Unsigned 8-bit integer.
    U8,
    /// Boolean stored as one byte, 0 or 1 (`BOOL` in the file).
    Bool,
}

impl DType {
    /// Every supported dtype.
    pub const ALL: [DType; 10] = [
        DType::F64,
        DType::F32,
        DType::F16,
        DType::BF16,
        DType::I64,
        DType::I32,
        DType::I16,
        DType::I8,
        DType::U8,
        DType::Bool,
    ];

    /// Size of one element in bytes.
    pub fn size(self) -> usize {
        match self {
            DType::F64 | DType::I64 => 8,
            DType::F32 | DType::I32 => 4,
            DType::F16 | DType::BF16 | DType::I16 => 2,
            DType::I8 | DType::U8 | DType::Bool => 1,
        }
    }

    /// The dtype's spelling in safetensors headers (`"F32"`, `"BF16"`, `"BOOL"`, …).
    pub fn name(self) -> &'static str {
        match self {
            DType::F64 => "F64",
            DType::F32 => "F32",
            DType::F16 => "F16",
            DType::BF16 => "BF16",
            DType::I64 => "I64",
            DType::I32 => "I32",
            DType::I16 => "I16",
            DType::I8 => "I8",
            DType::U8 => "U8",
            DType::Bool => "BOOL",
        }
    }

    /// Parses a header dtype string (case-sensitive, exact); `None` if unsupported.
    pub fn from_name(name: &str) -> Option<DType> {
        DType::ALL.into_iter().find(|d| d.name() == name)
    }

    /// Whether [`RawTensor::to_f32`] accepts this dtype (F64, F32, F16, BF16).
    pub fn is_float(self) -> bool {
        matches!(self, DType::F64 | DType::F32 | DType::F16 | DType::BF16)
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Most `__metadata__` entries accepted in one file (bounds the memory a header can make us
/// allocate; real files have a handful).
pub const MAX_METADATA_ENTRIES: usize = 65_536;

/// Caps applied while parsing (header bytes, file bytes, tensor count, rank, name length).
#[derive(Clone, Debug)]
pub struct Limits {
    /// Largest accepted JSON header, in bytes (default 16 MiB).
    pub max_header_bytes: usize,
    /// Largest accepted file, in bytes (default 4 GiB).
    pub max_file_bytes: u64,
    /// Most tensors in one file (default 65 536).
    pub max_tensors: usize,
    /// Most dimensions of one tensor (default 8).
    pub max_rank: usize,
    /// Longest tensor name, in UTF-8 bytes (default 1024).
    pub max_name_len: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_header_bytes: 16 << 20,
            max_file_bytes: 4 << 30,
            max_tensors: 65_536,
            max_rank: 8,
            max_name_len: 1024,
        }
    }
}

/// A fully validated safetensors file held in owned memory (no mmap).
#[derive(Clone, Debug)]
pub struct WeightFile {
    /// Tensors in data-offset order.
    tensors: Vec<RawTensor>,
    /// Name → index into `tensors`.
    index: HashMap<String, usize>,
    metadata: BTreeMap<String, String>,
    subnormals: usize,
}

/// Length of the little-endian header-length prefix.
const PREFIX: u64 = 8;

/// Checks the declared header length against the limit and the file length.
fn check_header_len(header_len: u64, file_len: u64, limits: &Limits) -> Result<usize, WeightFileError> {
    let limit = limits.max_header_bytes as u64;
    if header_len > limit {
        return Err(WeightFileError::HeaderTooLarge { header_len, limit });
    }
    if !matches!(header_len.checked_add(PREFIX), Some(end) if end <= file_len) {
        return Err(WeightFileError::InvalidHeaderLength { header_len, file_len });
    }
    usize::try_from(header_len).map_err(|_| WeightFileError::HeaderTooLarge { header_len, limit })
}

/// An empty buffer with room for `len` bytes, or an `Io` error of kind `OutOfMemory` if that
/// cannot be allocated.
fn buffer(len: u64, what: &str) -> Result<Vec<u8>, WeightFileError> {
    let oom = || WeightFileError::Io {
        path: String::new(),
        kind: std::io::ErrorKind::OutOfMemory,
        message: format!("cannot allocate {len} bytes for {what}"),
    };
    let len = usize::try_from(len).map_err(|_| oom())?;
    let mut v = Vec::new();
    v.try_reserve_exact(len).map_err(|_| oom())?;
    Ok(v)
}

/// A zeroed buffer of `len` bytes (see [`buffer`]).
fn zeroed(len: u64, what: &str) -> Result<Vec<u8>, WeightFileError> {
    let mut v = buffer(len, what)?;
    // `buffer` has checked that `len` fits and reserved it, so this does not reallocate.
    v.resize(usize::try_from(len).unwrap_or(0), 0);
    Ok(v)
}

impl WeightFile {
    /// Parses and validates a complete safetensors file with the default [`Limits`].
    pub fn from_bytes(bytes: &[u8]) -> Result<WeightFile, WeightFileError> {
        WeightFile::from_bytes_with(bytes, &Limits::default())
    }

    /// Parses and validates a complete safetensors file with the given limits.
    pub fn from_bytes_with(bytes: &[u8], limits: &Limits) -> Result<WeightFile, WeightFileError> {
        let file_len = bytes.len() as u64;
        if file_len > limits.max_file_bytes {
            return Err(WeightFileError::FileTooLarge { file_len, limit: limits.max_file_bytes });
        }
        let prefix = bytes.first_chunk::<8>().ok_or(WeightFileError::HeaderTooSmall { file_len })?;
        let header_len = check_header_len(u64::from_le_bytes(*prefix), file_len, limits)?;
        let rest = bytes.get(8..).unwrap_or_default();
        let (header, data) = rest
            .split_at_checked(header_len)
            .ok_or(WeightFileError::InvalidHeaderLength { header_len: header_len as u64, file_len })?;
        let layout = parse_header(header, data.len() as u64, limits)?;
        WeightFile::build(layout, |spec| {
            let range = usize::try_from(spec.begin).ok().zip(usize::try_from(spec.end).ok());
            let slice =
                range.and_then(|(b, e)| data.get(b..e)).ok_or_else(|| WeightFileError::InvalidOffset {
                    tensor: spec.name.clone(),
                    reason: "range outside the data section".to_string(),
                })?;
            let mut buf = buffer(slice.len() as u64, &spec.name)?;
            buf.extend_from_slice(slice);
            Ok(buf)
        })
    }

    /// Reads and validates a file with the default [`Limits`] (checks its size against the
    /// limits before reading it all).
    pub fn read(path: &Path) -> Result<WeightFile, WeightFileError> {
        WeightFile::read_with(path, &Limits::default())
    }

    /// Reads and validates a file with the given limits.
    ///
    /// The file size is checked first, then the header is read and validated, then each
    /// tensor is read straight into its own buffer (peak memory ≈ file size). A file that
    /// shrinks or grows while being read is an `Io` error.
    pub fn read_with(path: &Path, limits: &Limits) -> Result<WeightFile, WeightFileError> {
        let io = |doing: &str, e: std::io::Error| WeightFileError::io(path, doing, &e);
        let mut file = std::fs::File::open(path).map_err(|e| io("opening", e))?;
        let meta = file.metadata().map_err(|e| io("reading metadata", e))?;
        if !meta.is_file() {
            return Err(WeightFileError::Io {
                path: path.display().to_string(),
                kind: std::io::ErrorKind::InvalidInput,
                message: "not a regular file".to_string(),
            });
        }
        let file_len = meta.len();
        if file_len > limits.max_file_bytes {
            return Err(WeightFileError::FileTooLarge { file_len, limit: limits.max_file_bytes });
        }
        if file_len < PREFIX {
            return Err(WeightFileError::HeaderTooSmall { file_len });
        }
        let mut prefix = [0u8; 8];
        file.read_exact(&mut prefix).map_err(|e| io("reading the header length", e))?;
        let header_len = check_header_len(u64::from_le_bytes(prefix), file_len, limits)?;
        let mut header = zeroed(header_len as u64, "the header")?;
        file.read_exact(&mut header).map_err(|e| io("reading the header", e))?;
        let data_len = file_len - PREFIX - header_len as u64;
        let layout = parse_header(&header, data_len, limits)?;
        drop(header);
        // Tensors are sorted by offset and tile the data section, so reading in order works.
        let wf = WeightFile::build(layout, |spec| {
            let mut buf = zeroed(spec.end - spec.begin, &spec.name)?;
            file.read_exact(&mut buf).map_err(|e| io(&format!("reading tensor {:?}", spec.name), e))?;
            Ok(buf)
        })?;
        let mut probe = [0u8; 1];
        match file.read(&mut probe) {
            Ok(0) => Ok(wf),
            Ok(_) => Err(WeightFileError::Io {
                path: path.display().to_string(),
                kind: std::io::ErrorKind::InvalidData,
                message: "the file grew while being read".to_string(),
            }),
            Err(e) => Err(io("checking for the end of the file", e)),
        }
    }

    /// Builds the file from a validated layout, fetching each tensor's bytes with `fetch`
    /// (called in offset order).
    fn build<F>(layout: Layout, mut fetch: F) -> Result<WeightFile, WeightFileError>
    where
        F: FnMut(&header::TensorSpec) -> Result<Vec<u8>, WeightFileError>,
    {
        let mut tensors = Vec::with_capacity(layout.tensors.len());
        let mut index = HashMap::with_capacity(layout.tensors.len());
        let mut subnormals = 0usize;
        for spec in layout.tensors {
            let data = fetch(&spec)?;
            let t = RawTensor { name: spec.name, dtype: spec.dtype, shape: spec.shape, data };
            t.check_bool()?;
            subnormals = subnormals.saturating_add(t.subnormal_count());
            index.insert(t.name.clone(), tensors.len());
            tensors.push(t);
        }
        Ok(WeightFile { tensors, index, metadata: layout.metadata, subnormals })
    }

    /// The tensor called `name`, if present.
    pub fn get(&self, name: &str) -> Option<&RawTensor> {
        self.index.get(name).and_then(|&i| self.tensors.get(i))
    }

    /// The tensor called `name`, or [`WeightFileError::TensorNotFound`].
    pub fn require(&self, name: &str) -> Result<&RawTensor, WeightFileError> {
        self.get(name).ok_or_else(|| WeightFileError::TensorNotFound { tensor: name.to_string() })
    }

    /// All tensors, in data-offset order.
    pub fn tensors(&self) -> &[RawTensor] {
        &self.tensors
    }

    /// Consumes the file, returning its tensors in data-offset order.
    pub fn into_tensors(self) -> Vec<RawTensor> {
        self.tensors
    }

    /// Tensor names, in data-offset order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.iter().map(|t| t.name.as_str())
    }

    /// The `__metadata__` entries (empty if the file has none).
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// Whether the file holds no tensors.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// Number of subnormal values in float tensors (reported, not an error), each judged in
    /// its tensor's own format.
    pub fn subnormal_count(&self) -> usize {
        self.subnormals
    }
}
