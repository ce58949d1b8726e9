//! A strict, schema-driven parser for the safetensors JSON header, and the layout checks.
//!
//! The parser accepts exactly the safetensors header schema, not general JSON: a top-level
//! object whose values are tensor-info objects (`dtype`, `shape`, `data_offsets`, nothing
//! else) or the `__metadata__` object of string → string. Its nesting depth is therefore fixed
//! (at most three levels) and it never recurses. It rejects leading whitespace, trailing
//! characters other than JSON whitespace, duplicate keys at every level, numbers that are not
//! plain non-negative integers fitting in `u64`, raw control characters in strings and
//! unpaired UTF-16 surrogates in `\u` escapes.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashSet};

use super::{DType, Limits, WeightFileError, MAX_METADATA_ENTRIES};

/// One tensor as declared in the header, checked against its shape and the data section.
#[derive(Debug)]
pub(crate) struct TensorSpec {
    pub(crate) name: String,
    pub(crate) dtype: DType,
    pub(crate) shape: Vec<usize>,
    /// Begin of the byte range, relative to the data section.
    pub(crate) begin: u64,
    /// End (exclusive) of the byte range, relative to the data section.
    pub(crate) end: u64,
}

/// A validated header: tensors sorted by offset (tiling the data section exactly) and metadata.
#[derive(Debug)]
pub(crate) struct Layout {
    pub(crate) tensors: Vec<TensorSpec>,
    pub(crate) metadata: BTreeMap<String, String>,
}

/// Parses and validates `header` (the bytes after the 8-byte length) for a data section of
/// `data_len` bytes.
pub(crate) fn parse_header(header: &[u8], data_len: u64, limits: &Limits) -> Result<Layout, WeightFileError> {
    let text = std::str::from_utf8(header)
        .map_err(|e| WeightFileError::InvalidUtf8 { position: e.valid_up_to() })?;
    match header.first() {
        None => return Err(WeightFileError::header(0, "empty header (header length is 0)")),
        Some(b' ' | b'\t' | b'\n' | b'\r') => return Err(WeightFileError::HeaderMustStartWithBrace),
        Some(b'{') => {}
        Some(&c) => {
            return Err(WeightFileError::header(
                0,
                format!("the header must be a JSON object, found {}", kind(Some(c))),
            ))
        }
    }
    let mut parser = Parser { text, bytes: header, pos: 0 };
    let (mut tensors, metadata) = parser.top_level(limits)?;
    parser.ws();
    if parser.pos != header.len() {
        return Err(
            parser.err(format!("trailing characters after the header object: {}", describe(parser.peek())))
        );
    }
    check_layout(&mut tensors, data_len)?;
    Ok(Layout { tensors, metadata })
}

/// Checks that a tensor name is usable: non-empty, within the length cap, not reserved and
/// free of control characters.
pub(crate) fn validate_name(name: &str, limits: &Limits) -> Result<(), WeightFileError> {
    let bad = |reason: String| WeightFileError::InvalidTensorName { name: name.to_string(), reason };
    if name.is_empty() {
        return Err(bad("the name is empty".to_string()));
    }
    if name.len() > limits.max_name_len {
        return Err(bad(format!("{} bytes, above the limit of {}", name.len(), limits.max_name_len)));
    }
    if name == "__metadata__" {
        return Err(bad("the name __metadata__ is reserved".to_string()));
    }
    if let Some(c) = name.chars().find(|c| c.is_control()) {
        return Err(bad(format!("contains the control character U+{:04X}", u32::from(c))));
    }
    Ok(())
}

/// Byte size of a tensor of `dtype` and `shape`.
///
/// Fails with `ValidationOverflow` unless the product of all dimensions — with zero
/// dimensions counted as 1, so that strides of empty tensors are also representable — times
/// the element size fits in `isize::MAX`. This rejects every product that overflows, including
/// those whose wrapped value would match the real byte length.
pub(crate) fn byte_size(tensor: &str, dtype: DType, shape: &[u64]) -> Result<u64, WeightFileError> {
    let overflow = || WeightFileError::ValidationOverflow { tensor: tensor.to_string() };
    let cap = isize::MAX as u64;
    let mut span: u64 = dtype.size() as u64;
    let mut empty = false;
    for &d in shape {
        if d == 0 {
            empty = true;
        }
        span = span.checked_mul(d.max(1)).filter(|&s| s <= cap).ok_or_else(overflow)?;
    }
    Ok(if empty { 0 } else { span })
}

/// Checks sizes against shapes, then sorts by offset and checks that the tensors tile
/// `[0, data_len)` exactly: no reversed range, gap, overlap, alias, missing or trailing byte.
fn check_layout(tensors: &mut [TensorSpec], data_len: u64) -> Result<(), WeightFileError> {
    for t in tensors.iter() {
        let dims: Vec<u64> = t.shape.iter().map(|&d| d as u64).collect();
        let expected = byte_size(&t.name, t.dtype, &dims)?;
        if t.end < t.begin {
            return Err(WeightFileError::InvalidOffset {
                tensor: t.name.clone(),
                reason: format!("end {} is before begin {}", t.end, t.begin),
            });
        }
        let found = t.end - t.begin;
        if found != expected {
            return Err(WeightFileError::TensorInvalidInfo {
                tensor: t.name.clone(),
                expected_bytes: expected,
                found_bytes: found,
            });
        }
    }
    // Stable: zero-size tensors at the same offset keep their header order.
    tensors.sort_by_key(|t| (t.begin, t.end));
    let mut cursor: u64 = 0;
    let mut previous: Option<&TensorSpec> = None;
    for t in tensors.iter() {
        if t.begin != cursor {
            let reason = match previous {
                None => format!("the first tensor begins at {} instead of 0 (gap)", t.begin),
                Some(p) if t.begin > cursor => {
                    format!("begins at {} but {:?} ends at {} (gap)", t.begin, p.name, cursor)
                }
                Some(p) if p.begin == t.begin && p.end == t.end => {
                    format!("aliases {:?} (both cover {}..{})", p.name, t.begin, t.end)
                }
                Some(p) => format!("{}..{} overlaps {:?} ({}..{})", t.begin, t.end, p.name, p.begin, p.end),
            };
            return Err(WeightFileError::InvalidOffset { tensor: t.name.clone(), reason });
        }
        cursor = t.end;
        previous = Some(t);
    }
    if cursor != data_len {
        return Err(WeightFileError::MetadataIncompleteBuffer { expected_end: cursor, data_len });
    }
    Ok(())
}

/// What a value starting with byte `c` is, for error messages.
fn kind(c: Option<u8>) -> String {
    match c {
        Some(b'{') => "an object".to_string(),
        Some(b'[') => "an array".to_string(),
        Some(b'"') => "a string".to_string(),
        Some(b'-' | b'0'..=b'9') => "a number".to_string(),
        Some(b't' | b'f') => "a boolean".to_string(),
        Some(b'n') => "null".to_string(),
        other => describe(other),
    }
}

/// A byte (or the end of the header) for error messages.
fn describe(c: Option<u8>) -> String {
    match c {
        None => "the end of the header".to_string(),
        Some(c) if c.is_ascii_graphic() => format!("'{}'", char::from(c)),
        Some(c) => format!("byte 0x{c:02X}"),
    }
}

/// Cursor over the header. `text` and `bytes` are the same buffer; `text` is valid UTF-8.
struct Parser<'a> {
    text: &'a str,
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Parser<'a> {
    fn peek(&self) -> Option<u8> {
        self.bytes.get(self.pos).copied()
    }

    fn err(&self, reason: impl Into<String>) -> WeightFileError {
        WeightFileError::header(self.pos, reason)
    }

    /// Skips JSON whitespace.
    fn ws(&mut self) {
        while matches!(self.peek(), Some(b' ' | b'\t' | b'\n' | b'\r')) {
            self.pos += 1;
        }
    }

    fn expect(&mut self, c: u8) -> Result<(), WeightFileError> {
        if self.peek() == Some(c) {
            self.pos += 1;
            Ok(())
        } else {
            Err(self.err(format!("expected '{}', found {}", char::from(c), describe(self.peek()))))
        }
    }

    /// Parses an object (cursor on `{`), calling `entry` with each key (duplicates are the
    /// caller's business) with the cursor on the value, which `entry` must consume.
    fn object<F>(&mut self, mut entry: F) -> Result<(), WeightFileError>
    where
        F: FnMut(&mut Self, Cow<'a, str>, usize) -> Result<(), WeightFileError>,
    {
        self.expect(b'{')?;
        self.ws();
        if self.peek() == Some(b'}') {
            self.pos += 1;
            return Ok(());
        }
        loop {
            self.ws();
            if self.peek() != Some(b'"') {
                return Err(self.err(format!("expected a string key, found {}", describe(self.peek()))));
            }
            let key_pos = self.pos;
            let key = self.string()?;
            self.ws();
            self.expect(b':')?;
            self.ws();
            entry(self, key, key_pos)?;
            self.ws();
            match self.peek() {
                Some(b',') => self.pos += 1,
                Some(b'}') => {
                    self.pos += 1;
                    return Ok(());
                }
                other => return Err(self.err(format!("expected ',' or '}}', found {}", describe(other)))),
            }
        }
    }

    /// Parses a JSON string (cursor on the opening quote); borrows it when it has no escapes.
    fn string(&mut self) -> Result<Cow<'a, str>, WeightFileError> {
        let start = self.pos;
        self.expect(b'"')?;
        let mut out: Option<String> = None;
        let mut run = self.pos;
        loop {
            match self.peek() {
                None => return Err(WeightFileError::header(start, "unterminated string")),
                Some(b'"') => {
                    let piece = self.piece(run)?;
                    self.pos += 1;
                    return Ok(match out {
                        None => Cow::Borrowed(piece),
                        Some(mut s) => {
                            s.push_str(piece);
                            Cow::Owned(s)
                        }
                    });
                }
                Some(b'\\') => {
                    let piece = self.piece(run)?;
                    self.pos += 1;
                    let c = self.escape()?;
                    let s = out.get_or_insert_with(String::new);
                    s.push_str(piece);
                    s.push(c);
                    run = self.pos;
                }
                Some(c) if c < 0x20 => {
                    return Err(self.err(format!("raw control character 0x{c:02X} in a string")))
                }
                Some(_) => self.pos += 1,
            }
        }
    }

    /// The unescaped run `run..pos` (split at ASCII bytes, so at char boundaries).
    fn piece(&self, run: usize) -> Result<&'a str, WeightFileError> {
        let text: &'a str = self.text;
        text.get(run..self.pos).ok_or_else(|| self.err("string split inside a character"))
    }

    /// Decodes one escape (cursor after the backslash).
    fn escape(&mut self) -> Result<char, WeightFileError> {
        let at = self.pos.saturating_sub(1);
        let c = match self.peek() {
            Some(b'"') => '"',
            Some(b'\\') => '\\',
            Some(b'/') => '/',
            Some(b'b') => '\u{8}',
            Some(b'f') => '\u{c}',
            Some(b'n') => '\n',
            Some(b'r') => '\r',
            Some(b't') => '\t',
            Some(b'u') => {
                self.pos += 1;
                let unit = self.hex4()?;
                let code = match unit {
                    0xD800..=0xDBFF => {
                        if self.peek() != Some(b'\\') || self.bytes.get(self.pos + 1) != Some(&b'u') {
                            return Err(WeightFileError::header(at, "unpaired high surrogate in \\u escape"));
                        }
                        self.pos += 2;
                        let low = self.hex4()?;
                        if !(0xDC00..=0xDFFF).contains(&low) {
                            return Err(WeightFileError::header(
                                at,
                                "high surrogate not followed by a low one",
                            ));
                        }
                        0x10000 + ((u32::from(unit) - 0xD800) << 10) + (u32::from(low) - 0xDC00)
                    }
                    0xDC00..=0xDFFF => {
                        return Err(WeightFileError::header(at, "unpaired low surrogate in \\u escape"))
                    }
                    _ => u32::from(unit),
                };
                return char::from_u32(code).ok_or_else(|| WeightFileError::header(at, "invalid \\u escape"));
            }
            other => {
                return Err(WeightFileError::header(at, format!("invalid escape \\{}", describe(other))))
            }
        };
        self.pos += 1;
        Ok(c)
    }

    /// Four hex digits of a `\u` escape.
    fn hex4(&mut self) -> Result<u16, WeightFileError> {
        let mut v: u16 = 0;
        for _ in 0..4 {
            let d = match self.peek() {
                Some(c @ b'0'..=b'9') => c - b'0',
                Some(c @ b'a'..=b'f') => c - b'a' + 10,
                Some(c @ b'A'..=b'F') => c - b'A' + 10,
                other => return Err(self.err(format!("expected a hex digit, found {}", describe(other)))),
            };
            v = (v << 4) | u16::from(d);
            self.pos += 1;
        }
        Ok(v)
    }

    /// A plain non-negative JSON integer that fits in `u64`.
    fn uint(&mut self) -> Result<u64, WeightFileError> {
        let start = self.pos;
        match self.peek() {
            Some(b'0'..=b'9') => {}
            Some(b'-') => return Err(self.err("negative numbers are not allowed here")),
            other => return Err(self.err(format!("expected a non-negative integer, found {}", kind(other)))),
        }
        if self.peek() == Some(b'0') && matches!(self.bytes.get(self.pos + 1), Some(b'0'..=b'9')) {
            return Err(self.err("leading zeros are not allowed"));
        }
        let mut v: u64 = 0;
        while let Some(c @ b'0'..=b'9') = self.peek() {
            v = v
                .checked_mul(10)
                .and_then(|v| v.checked_add(u64::from(c - b'0')))
                .ok_or_else(|| WeightFileError::header(start, "integer does not fit in 64 bits"))?;
            self.pos += 1;
        }
        match self.peek() {
            Some(b'.') => Err(self.err("fractional numbers are not allowed here")),
            Some(b'e' | b'E') => Err(self.err("exponents are not allowed here")),
            _ => Ok(v),
        }
    }

    /// An array of integers, passing each with its index to `each`; returns the count.
    /// Errors name `tensor` and the field `what`.
    fn uint_array<F>(&mut self, tensor: &str, what: &str, each: F) -> Result<usize, WeightFileError>
    where
        F: FnMut(usize, u64),
    {
        self.uint_array_inner(each).map_err(|e| match e {
            WeightFileError::InvalidHeader { position, reason } => WeightFileError::InvalidHeader {
                position,
                reason: format!("tensor {tensor:?}: {what}: {reason}"),
            },
            other => other,
        })
    }

    fn uint_array_inner<F>(&mut self, mut each: F) -> Result<usize, WeightFileError>
    where
        F: FnMut(usize, u64),
    {
        if self.peek() != Some(b'[') {
            return Err(self.err(format!("must be an array, found {}", kind(self.peek()))));
        }
        self.pos += 1;
        let mut count = 0usize;
        self.ws();
        if self.peek() == Some(b']') {
            self.pos += 1;
            return Ok(0);
        }
        loop {
            self.ws();
            let v = self.uint()?;
            each(count, v);
            count += 1;
            self.ws();
            match self.peek() {
                Some(b',') => self.pos += 1,
                Some(b']') => {
                    self.pos += 1;
                    return Ok(count);
                }
                other => return Err(self.err(format!("expected ',' or ']', found {}", describe(other)))),
            }
        }
    }

    /// The top-level object: tensors in header order, and the metadata.
    fn top_level(
        &mut self,
        limits: &Limits,
    ) -> Result<(Vec<TensorSpec>, BTreeMap<String, String>), WeightFileError> {
        let mut tensors = Vec::new();
        let mut seen: HashSet<Cow<'a, str>> = HashSet::new();
        let mut metadata: Option<BTreeMap<String, String>> = None;
        self.object(|p, key, _| {
            if key == "__metadata__" {
                if metadata.is_some() {
                    return Err(WeightFileError::InvalidMetadata {
                        key: key.into_owned(),
                        reason: "the __metadata__ object appears twice".to_string(),
                    });
                }
                metadata = Some(p.metadata()?);
                return Ok(());
            }
            if tensors.len() >= limits.max_tensors {
                return Err(WeightFileError::TooManyTensors {
                    count: tensors.len() + 1,
                    limit: limits.max_tensors,
                });
            }
            validate_name(&key, limits)?;
            if seen.contains(&key) {
                return Err(WeightFileError::DuplicateTensor { tensor: key.into_owned() });
            }
            let spec = p.tensor_info(key.to_string(), limits)?;
            seen.insert(key);
            tensors.push(spec);
            Ok(())
        })?;
        Ok((tensors, metadata.unwrap_or_default()))
    }

    /// `__metadata__`: an object of string → string without duplicate keys.
    fn metadata(&mut self) -> Result<BTreeMap<String, String>, WeightFileError> {
        if self.peek() != Some(b'{') {
            return Err(WeightFileError::InvalidMetadata {
                key: "__metadata__".to_string(),
                reason: format!("must be an object of string to string, found {}", kind(self.peek())),
            });
        }
        let mut map = BTreeMap::new();
        self.object(|p, key, _| {
            let key = key.into_owned();
            if p.peek() != Some(b'"') {
                let reason = format!("the value must be a string, found {}", kind(p.peek()));
                return Err(WeightFileError::InvalidMetadata { key, reason });
            }
            let value = p.string()?.into_owned();
            if map.len() >= MAX_METADATA_ENTRIES {
                let reason = format!("more than {MAX_METADATA_ENTRIES} entries");
                return Err(WeightFileError::InvalidMetadata { key: "__metadata__".to_string(), reason });
            }
            if map.contains_key(&key) {
                return Err(WeightFileError::InvalidMetadata {
                    key,
                    reason: "the key appears twice".to_string(),
                });
            }
            map.insert(key, value);
            Ok(())
        })?;
        Ok(map)
    }

    /// One tensor-info object: exactly `dtype`, `shape` and `data_offsets`.
    fn tensor_info(&mut self, name: String, limits: &Limits) -> Result<TensorSpec, WeightFileError> {
        if self.peek() != Some(b'{') {
            return Err(self.err(format!("tensor {name:?}: expected an object, found {}", kind(self.peek()))));
        }
        let mut dtype: Option<DType> = None;
        let mut shape: Option<Vec<usize>> = None;
        let mut offsets: Option<(u64, u64)> = None;
        self.object(|p, key, key_pos| {
            let duplicate = match &*key {
                "dtype" => dtype.is_some(),
                "shape" => shape.is_some(),
                "data_offsets" => offsets.is_some(),
                other => {
                    return Err(WeightFileError::header(
                        key_pos,
                        format!("tensor {name:?}: unknown field {other:?}"),
                    ))
                }
            };
            if duplicate {
                return Err(WeightFileError::header(
                    key_pos,
                    format!("tensor {name:?}: duplicate field {key:?}"),
                ));
            }
            match &*key {
                "dtype" => {
                    if p.peek() != Some(b'"') {
                        let found = kind(p.peek());
                        return Err(p.err(format!("tensor {name:?}: dtype must be a string, found {found}")));
                    }
                    let text = p.string()?;
                    let d = DType::from_name(&text).ok_or_else(|| WeightFileError::UnsupportedDtype {
                        tensor: name.clone(),
                        dtype: text.into_owned(),
                    })?;
                    dtype = Some(d);
                }
                "shape" => {
                    let mut dims = Vec::new();
                    let mut too_big = false;
                    let rank = p.uint_array(&name, "shape", |i, d| {
                        if i < limits.max_rank {
                            match usize::try_from(d) {
                                Ok(d) => dims.push(d),
                                Err(_) => too_big = true,
                            }
                        }
                    })?;
                    if rank > limits.max_rank {
                        return Err(WeightFileError::RankTooLarge {
                            tensor: name.clone(),
                            rank,
                            limit: limits.max_rank,
                        });
                    }
                    if too_big {
                        return Err(WeightFileError::ValidationOverflow { tensor: name.clone() });
                    }
                    shape = Some(dims);
                }
                _ => {
                    let at = p.pos;
                    let mut pair = [0u64; 2];
                    let count = p.uint_array(&name, "data_offsets", |i, v| {
                        if let Some(slot) = pair.get_mut(i) {
                            *slot = v;
                        }
                    })?;
                    if count != 2 {
                        return Err(WeightFileError::header(
                            at,
                            format!("tensor {name:?}: data_offsets: must have 2 entries, found {count}"),
                        ));
                    }
                    offsets = Some((pair[0], pair[1]));
                }
            }
            Ok(())
        })?;
        let missing = |field: &str| {
            WeightFileError::header(
                self.pos.saturating_sub(1),
                format!("tensor {name:?}: missing field {field:?}"),
            )
        };
        let dtype = dtype.ok_or_else(|| missing("dtype"))?;
        let shape = shape.ok_or_else(|| missing("shape"))?;
        let (begin, end) = offsets.ok_or_else(|| missing("data_offsets"))?;
        Ok(TensorSpec { name, dtype, shape, begin, end })
    }
}
