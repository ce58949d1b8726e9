//! [`RawTensor`]: one tensor's owned bytes, and typed views of them.

use super::{DType, WeightFileError};

/// One tensor of a file: owned, little-endian bytes, validated shape.
///
/// Tensors returned by [`WeightFile`](super::WeightFile) always satisfy
/// `data.len() == numel() * dtype.size()`; for hand-built values the views check it and
/// return [`WeightFileError::TensorInvalidInfo`] otherwise.
#[derive(Clone, Debug)]
pub struct RawTensor {
    /// Tensor name as stored in the file.
    pub name: String,
    /// Element type.
    pub dtype: DType,
    /// Dimensions, outermost first (`[]` is a scalar).
    pub shape: Vec<usize>,
    /// Row-major element bytes, little-endian, no padding.
    pub data: Vec<u8>,
}

/// Reads a little-endian value from each `N`-byte chunk (alignment-independent).
fn le_chunks<const N: usize, T>(data: &[u8], f: impl Fn([u8; N]) -> T) -> Vec<T> {
    data.chunks_exact(N)
        .map(|c| {
            let mut a = [0u8; N];
            a.copy_from_slice(c);
            f(a)
        })
        .collect()
}

impl RawTensor {
    /// Number of elements: the product of the dimensions (1 for a scalar), saturating at
    /// `usize::MAX` for hand-built shapes that overflow.
    pub fn numel(&self) -> usize {
        self.shape.iter().fold(1usize, |a, &d| a.saturating_mul(d))
    }

    /// Checks that `data` holds exactly `numel() * dtype.size()` bytes.
    fn check_len(&self) -> Result<(), WeightFileError> {
        let expected = self.numel().checked_mul(self.dtype.size());
        if expected == Some(self.data.len()) {
            Ok(())
        } else {
            Err(WeightFileError::TensorInvalidInfo {
                tensor: self.name.clone(),
                expected_bytes: expected.map_or(u64::MAX, |e| e as u64),
                found_bytes: self.data.len() as u64,
            })
        }
    }

    fn wrong(&self, expected: &str) -> WeightFileError {
        WeightFileError::WrongDtype {
            tensor: self.name.clone(),
            expected: expected.to_string(),
            found: self.dtype,
        }
    }

    /// Checks that the tensor has exactly the shape `expected`
    /// (else [`WeightFileError::ShapeMismatch`]).
    pub fn check_shape(&self, expected: &[usize]) -> Result<(), WeightFileError> {
        if self.shape == expected {
            Ok(())
        } else {
            Err(WeightFileError::ShapeMismatch {
                tensor: self.name.clone(),
                expected: expected.to_vec(),
                found: self.shape.clone(),
            })
        }
    }

    /// Converts F32/F16/BF16 (and F64) to f32; other dtypes -> WeightFileError::WrongDtype{tensor, expected:"float", found}.
    ///
    /// F16/BF16 widen exactly; F64 rounds to nearest (out-of-range values become ±Inf).
    /// NaN and Inf pass through; use [`to_f32_finite`](Self::to_f32_finite) to reject them.
    pub fn to_f32(&self) -> Result<Vec<f32>, WeightFileError> {
        self.check_len()?;
        Ok(match self.dtype {
            DType::F32 => le_chunks(&self.data, f32::from_le_bytes),
            DType::F16 => le_chunks(&self.data, |b| half::f16::from_bits(u16::from_le_bytes(b)).to_f32()),
            DType::BF16 => le_chunks(&self.data, |b| half::bf16::from_bits(u16::from_le_bytes(b)).to_f32()),
            DType::F64 => le_chunks(&self.data, |b| f64::from_le_bytes(b) as f32),
            _ => return Err(self.wrong("float")),
        })
    }

    /// Same as [`to_f32`](Self::to_f32), but NaN/±Inf (after conversion) ->
    /// WeightFileError::NonFiniteWeight{tensor, index, value} for the first such element.
    pub fn to_f32_finite(&self) -> Result<Vec<f32>, WeightFileError> {
        let values = self.to_f32()?;
        if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(WeightFileError::NonFiniteWeight { tensor: self.name.clone(), index, value });
        }
        Ok(values)
    }

    /// The elements of an I8 tensor (else `WrongDtype`).
    pub fn to_i8(&self) -> Result<Vec<i8>, WeightFileError> {
        if self.dtype != DType::I8 {
            return Err(self.wrong("I8"));
        }
        self.check_len()?;
        Ok(le_chunks(&self.data, i8::from_le_bytes))
    }

    /// The elements of a U8 tensor (else `WrongDtype`).
    pub fn to_u8(&self) -> Result<Vec<u8>, WeightFileError> {
        if self.dtype != DType::U8 {
            return Err(self.wrong("U8"));
        }
        self.check_len()?;
        Ok(self.data.clone())
    }

    /// The elements of an I16 tensor (else `WrongDtype`).
    pub fn to_i16(&self) -> Result<Vec<i16>, WeightFileError> {
        if self.dtype != DType::I16 {
            return Err(self.wrong("I16"));
        }
        self.check_len()?;
        Ok(le_chunks(&self.data, i16::from_le_bytes))
    }

    /// The elements of an I32 tensor (else `WrongDtype`).
    pub fn to_i32(&self) -> Result<Vec<i32>, WeightFileError> {
        if self.dtype != DType::I32 {
            return Err(self.wrong("I32"));
        }
        self.check_len()?;
        Ok(le_chunks(&self.data, i32::from_le_bytes))
    }

    /// The elements of an I64 tensor (else `WrongDtype`).
    pub fn to_i64(&self) -> Result<Vec<i64>, WeightFileError> {
        if self.dtype != DType::I64 {
            return Err(self.wrong("I64"));
        }
        self.check_len()?;
        Ok(le_chunks(&self.data, i64::from_le_bytes))
    }

    /// The elements of a BOOL tensor (else `WrongDtype`; a byte other than 0/1 ->
    /// `InvalidBoolValue`).
    pub fn to_bool(&self) -> Result<Vec<bool>, WeightFileError> {
        if self.dtype != DType::Bool {
            return Err(self.wrong("BOOL"));
        }
        self.check_len()?;
        self.check_bool()?;
        Ok(self.data.iter().map(|&b| b == 1).collect())
    }

    /// For BOOL tensors, checks that every byte is 0 or 1.
    pub(crate) fn check_bool(&self) -> Result<(), WeightFileError> {
        if self.dtype == DType::Bool {
            check_bool_bytes(&self.name, &self.data)
        } else {
            Ok(())
        }
    }

    /// Number of subnormal values, judged in the tensor's own float format
    /// (0 for non-float dtypes).
    pub fn subnormal_count(&self) -> usize {
        fn count<const N: usize>(data: &[u8], exp: u64, man: u64) -> usize {
            data.chunks_exact(N)
                .filter(|c| {
                    let bits = c.iter().rev().fold(0u64, |a, &b| (a << 8) | u64::from(b));
                    bits & exp == 0 && bits & man != 0
                })
                .count()
        }
        match self.dtype {
            DType::F16 => count::<2>(&self.data, 0x7C00, 0x03FF),
            DType::BF16 => count::<2>(&self.data, 0x7F80, 0x007F),
            DType::F32 => count::<4>(&self.data, 0x7F80_0000, 0x007F_FFFF),
            DType::F64 => count::<8>(&self.data, 0x7FF0_0000_0000_0000, 0x000F_FFFF_FFFF_FFFF),
            _ => 0,
        }
    }
}

/// Checks that every byte of the BOOL tensor `name` is 0 or 1.
pub(crate) fn check_bool_bytes(name: &str, data: &[u8]) -> Result<(), WeightFileError> {
    match data.iter().position(|&b| b > 1) {
        Some(index) => Err(WeightFileError::InvalidBoolValue {
            tensor: name.to_string(),
            index,
            value: data.get(index).copied().unwrap_or(0),
        }),
        None => Ok(()),
    }
}
