//! Atomic safetensors writing.

use std::collections::{BTreeMap, HashSet};
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, ErrorKind, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use super::header::{byte_size, parse_header, validate_name};
use super::tensor::check_bool_bytes;
use super::{DType, Limits, WeightFileError};

/// A tensor to write.
#[derive(Clone, Copy, Debug)]
pub struct TensorToWrite<'a> {
    /// Tensor name (non-empty, at most 1024 bytes, no control characters, not `__metadata__`).
    pub name: &'a str,
    /// Element type.
    pub dtype: DType,
    /// Dimensions, outermost first.
    pub shape: &'a [usize],
    /// Row-major little-endian element bytes; must be exactly `numel * dtype.size()` long.
    pub data: &'a [u8],
}

/// Writes a safetensors file atomically: to a temporary file in the same directory, fsync,
/// rename.
///
/// Everything is validated first, against the default [`Limits`], so that whatever this
/// writes [`WeightFile::read`](super::WeightFile::read) accepts: names, duplicates, ranks,
/// counts, data lengths against shapes (`TensorInvalidInfo`), BOOL bytes. Tensors are stored
/// in the given order; the header is padded with spaces so the data section starts 8-aligned;
/// `__metadata__` is written only when `metadata` is non-empty.
///
/// Fails before writing if the directory is missing. On any error nothing new is left at
/// `path` (a file already there is untouched) and the temporary file is removed. After the
/// rename the directory is fsynced on a best-effort basis.
pub fn write_atomic(
    path: &Path,
    tensors: &[TensorToWrite<'_>],
    metadata: &BTreeMap<String, String>,
) -> Result<(), WeightFileError> {
    let limits = Limits::default();
    let header = build_header(tensors, metadata, &limits)?;
    let dir = target_dir(path)?;
    let mut temp = TempFile::create(&dir, path)?;
    let temp_path = temp.path.clone();
    let io = |doing: &str, e: std::io::Error| WeightFileError::io(&temp_path, doing, &e);
    {
        let mut w = BufWriter::with_capacity(1 << 20, &temp.file);
        w.write_all(&(header.len() as u64).to_le_bytes()).map_err(|e| io("writing", e))?;
        w.write_all(&header).map_err(|e| io("writing", e))?;
        for t in tensors {
            w.write_all(t.data).map_err(|e| io("writing", e))?;
        }
        w.flush().map_err(|e| io("writing", e))?;
    }
    temp.file.sync_all().map_err(|e| io("syncing", e))?;
    std::fs::rename(&temp.path, path)
        .map_err(|e| WeightFileError::io(path, "renaming the temporary file", &e))?;
    temp.armed = false;
    if let Ok(d) = File::open(&dir) {
        // Best effort: some platforms and filesystems cannot sync directories.
        let _ = d.sync_all();
    }
    Ok(())
}

/// Convenience: f32 tensors as `(name, shape, values)`, written with [`write_atomic`].
pub fn write_f32_atomic(
    path: &Path,
    tensors: &[(&str, &[usize], &[f32])],
    metadata: &BTreeMap<String, String>,
) -> Result<(), WeightFileError> {
    let bytes: Vec<Vec<u8>> =
        tensors.iter().map(|(_, _, values)| values.iter().flat_map(|v| v.to_le_bytes()).collect()).collect();
    let views: Vec<TensorToWrite<'_>> = tensors
        .iter()
        .zip(&bytes)
        .map(|(&(name, shape, _), data)| TensorToWrite { name, dtype: DType::F32, shape, data })
        .collect();
    write_atomic(path, &views, metadata)
}

/// The directory `path` will live in; it must exist.
fn target_dir(path: &Path) -> Result<PathBuf, WeightFileError> {
    if path.file_name().is_none() {
        return Err(WeightFileError::Io {
            path: path.display().to_string(),
            kind: ErrorKind::InvalidInput,
            message: "the path has no file name".to_string(),
        });
    }
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let meta = std::fs::metadata(&dir)
        .map_err(|e| WeightFileError::io(&dir, "checking the output directory", &e))?;
    if !meta.is_dir() {
        return Err(WeightFileError::Io {
            path: dir.display().to_string(),
            kind: ErrorKind::InvalidInput,
            message: "the output directory is not a directory".to_string(),
        });
    }
    Ok(dir)
}

/// A temporary file that is removed on drop unless disarmed.
struct TempFile {
    path: PathBuf,
    file: File,
    armed: bool,
}

impl TempFile {
    fn create(dir: &Path, target: &Path) -> Result<TempFile, WeightFileError> {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let base = target.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        let mut last = None;
        for _ in 0..16 {
            let n = COUNTER.fetch_add(1, Ordering::Relaxed);
            let path = dir.join(format!(".{base}.{}.{nanos}.{n}.tmp", std::process::id()));
            match OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(file) => return Ok(TempFile { path, file, armed: true }),
                Err(e) if e.kind() == ErrorKind::AlreadyExists => last = Some((path, e)),
                Err(e) => return Err(WeightFileError::io(&path, "creating the temporary file", &e)),
            }
        }
        let (path, e) =
            last.unwrap_or_else(|| (dir.to_path_buf(), std::io::Error::from(ErrorKind::AlreadyExists)));
        Err(WeightFileError::io(&path, "creating the temporary file", &e))
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        if self.armed {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// Validates the tensors and builds the padded JSON header.
fn build_header(
    tensors: &[TensorToWrite<'_>],
    metadata: &BTreeMap<String, String>,
    limits: &Limits,
) -> Result<Vec<u8>, WeightFileError> {
    if tensors.len() > limits.max_tensors {
        return Err(WeightFileError::TooManyTensors { count: tensors.len(), limit: limits.max_tensors });
    }
    let mut json = String::from("{");
    if !metadata.is_empty() {
        json.push_str("\"__metadata__\":{");
        for (i, (k, v)) in metadata.iter().enumerate() {
            if i > 0 {
                json.push(',');
            }
            push_json_string(&mut json, k);
            json.push(':');
            push_json_string(&mut json, v);
        }
        json.push('}');
    }
    let mut seen = HashSet::new();
    let mut offset: u64 = 0;
    for t in tensors {
        validate_name(t.name, limits)?;
        if !seen.insert(t.name) {
            return Err(WeightFileError::DuplicateTensor { tensor: t.name.to_string() });
        }
        if t.shape.len() > limits.max_rank {
            return Err(WeightFileError::RankTooLarge {
                tensor: t.name.to_string(),
                rank: t.shape.len(),
                limit: limits.max_rank,
            });
        }
        let dims: Vec<u64> = t.shape.iter().map(|&d| d as u64).collect();
        let expected = byte_size(t.name, t.dtype, &dims)?;
        if t.data.len() as u64 != expected {
            return Err(WeightFileError::TensorInvalidInfo {
                tensor: t.name.to_string(),
                expected_bytes: expected,
                found_bytes: t.data.len() as u64,
            });
        }
        if t.dtype == DType::Bool {
            check_bool_bytes(t.name, t.data)?;
        }
        let end = offset
            .checked_add(expected)
            .ok_or_else(|| WeightFileError::ValidationOverflow { tensor: t.name.to_string() })?;
        if json.len() > 1 {
            json.push(',');
        }
        push_json_string(&mut json, t.name);
        json.push_str(":{\"dtype\":\"");
        json.push_str(t.dtype.name());
        json.push_str("\",\"shape\":[");
        let dims: Vec<String> = t.shape.iter().map(|d| d.to_string()).collect();
        json.push_str(&dims.join(","));
        json.push_str(&format!("],\"data_offsets\":[{offset},{end}]}}"));
        offset = end;
    }
    json.push('}');
    while (json.len() + 8) % 8 != 0 {
        json.push(' ');
    }
    let header_len = json.len() as u64;
    if json.len() > limits.max_header_bytes {
        return Err(WeightFileError::HeaderTooLarge { header_len, limit: limits.max_header_bytes as u64 });
    }
    let file_len = 8u64.checked_add(header_len).and_then(|n| n.checked_add(offset)).unwrap_or(u64::MAX);
    if file_len > limits.max_file_bytes {
        return Err(WeightFileError::FileTooLarge { file_len, limit: limits.max_file_bytes });
    }
    // Never write a header we would not read back.
    parse_header(json.as_bytes(), offset, limits)?;
    Ok(json.into_bytes())
}

/// Appends `s` as a JSON string literal.
fn push_json_string(out: &mut String, s: &str) {
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if u32::from(c) < 0x20 || c == '\u{7f}' => out.push_str(&format!("\\u{:04x}", u32::from(c))),
            c => out.push(c),
        }
    }
    out.push('"');
}
