//! The engine's error type.

use crate::image_input::ImageError;
use crate::weight_file::{DType, WeightFileError};
use std::fmt;

/// One problem found while matching a weight file against an architecture.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub enum TensorProblem {
    /// The architecture needs this tensor and the file lacks it.
    Missing {
        /// Tensor name (in the file's naming scheme).
        tensor: String,
    },
    /// The file holds a tensor the architecture does not use.
    Unexpected {
        /// Tensor name.
        tensor: String,
    },
    /// Present with the wrong shape.
    Shape {
        /// Tensor name.
        tensor: String,
        /// Expected shape (`None` = any size on that axis).
        expected: Vec<Option<usize>>,
        /// Shape in the file.
        found: Vec<usize>,
    },
    /// Present with a dtype the architecture cannot take there.
    Dtype {
        /// Tensor name.
        tensor: String,
        /// What was expected.
        expected: &'static str,
        /// What the file holds.
        found: DType,
    },
    /// A value is unusable (NaN, Inf, a negative variance...).
    Value {
        /// Tensor name.
        tensor: String,
        /// Flat element index.
        index: usize,
        /// Why it is unusable.
        reason: String,
    },
}

impl fmt::Display for TensorProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TensorProblem::Missing { tensor } => write!(f, "missing tensor `{tensor}`"),
            TensorProblem::Unexpected { tensor } => write!(f, "unexpected tensor `{tensor}`"),
            TensorProblem::Shape { tensor, expected, found } => {
                let exp: Vec<String> =
                    expected.iter().map(|d| d.map_or("*".to_string(), |v| v.to_string())).collect();
                write!(f, "tensor `{tensor}` has shape {found:?}, expected [{}]", exp.join(", "))
            }
            TensorProblem::Dtype { tensor, expected, found } => {
                write!(f, "tensor `{tensor}` has dtype {}, expected {expected}", found.name())
            }
            TensorProblem::Value { tensor, index, reason } => {
                write!(f, "tensor `{tensor}` element {index}: {reason}")
            }
        }
    }
}

/// Everything that can go wrong in the engine. `Display` is one line naming the problem;
/// [`Error::code`] is a stable number per variant (the C API returns it).
#[derive(Debug)]
#[non_exhaustive]
pub enum Error {
    /// The weight or tensor file is malformed or unreadable.
    WeightFile(WeightFileError),
    /// An image could not be decoded or preprocessed.
    Image(ImageError),
    /// The weight file does not match the architecture (every problem found, in file order).
    WeightMismatch {
        /// The architecture the file was matched against.
        arch: String,
        /// All problems found.
        problems: Vec<TensorProblem>,
    },
    /// No architecture of that name.
    UnknownArch {
        /// The name asked for.
        name: String,
        /// Names that exist.
        known: Vec<&'static str>,
    },
    /// No architecture was given and the file's metadata has no `arch` key.
    MissingArch,
    /// A configuration value (metadata or option) is invalid.
    InvalidConfig {
        /// The key or option.
        key: String,
        /// Why.
        reason: String,
    },
    /// The input tensor does not fit the model.
    InputShape {
        /// What the model accepts.
        expected: String,
        /// What was given.
        found: Vec<usize>,
        /// Why it does not fit.
        reason: String,
    },
    /// The input holds NaN or an infinity (and the session's policy is to reject it).
    NonFiniteInput {
        /// Flat index of the first non-finite value.
        index: usize,
        /// The value.
        value: f32,
    },
    /// The model produced NaN or an infinity (and the session's policy is to reject it).
    NonFiniteOutput {
        /// Flat index of the first non-finite output.
        index: usize,
    },
    /// A plan for this input would need more memory than the session's limit allows.
    MemoryLimit {
        /// What needs the memory (`activation arena`, `state`).
        what: &'static str,
        /// Bytes it would need (saturated at `u64::MAX`).
        needed: u64,
        /// The limit in bytes.
        limit: u64,
    },
    /// A named input, output, state slot or node that the graph does not have.
    UnknownName {
        /// What kind of name (`input`, `output`, `state`, `node`).
        kind: &'static str,
        /// The name asked for.
        name: String,
        /// Names that exist.
        known: Vec<String>,
    },
    /// A fault inside the engine (a broken invariant), not caused by the input: please report it.
    Internal {
        /// Where and what.
        what: String,
    },
}

/// Stable numeric codes of [`Error`] variants, shared with the C API. Values never change
/// meaning; new variants get new numbers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(i32)]
#[non_exhaustive]
pub enum ErrorCode {
    /// A configuration value (metadata or option) is invalid, or no architecture is known.
    BadConfig = 2,
    /// The weight file is malformed, unreadable or does not match the architecture.
    BadWeights = 3,
    /// The input (tensor or image) is unusable: wrong shape, non-finite, undecodable.
    BadInput = 4,
    /// The computation produced non-finite values.
    NonFiniteOutput = 5,
    /// The plan would exceed the memory limit.
    MemoryLimit = 6,
    /// A name that the graph does not have.
    UnknownName = 7,
    /// An internal fault.
    Internal = 99,
}

impl Error {
    /// The stable code of this error's kind.
    pub fn code(&self) -> ErrorCode {
        match self {
            Error::WeightFile(_) | Error::WeightMismatch { .. } => ErrorCode::BadWeights,
            Error::Image(_) | Error::InputShape { .. } | Error::NonFiniteInput { .. } => ErrorCode::BadInput,
            Error::UnknownArch { .. } | Error::MissingArch | Error::InvalidConfig { .. } => {
                ErrorCode::BadConfig
            }
            Error::NonFiniteOutput { .. } => ErrorCode::NonFiniteOutput,
            Error::MemoryLimit { .. } => ErrorCode::MemoryLimit,
            Error::UnknownName { .. } => ErrorCode::UnknownName,
            Error::Internal { .. } => ErrorCode::Internal,
        }
    }

    /// An [`Error::Internal`] naming `what`.
    pub fn internal(what: impl Into<String>) -> Error {
        Error::Internal { what: what.into() }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::WeightFile(e) => write!(f, "{e}"),
            Error::Image(e) => write!(f, "{e}"),
            Error::WeightMismatch { arch, problems } => {
                write!(f, "weights do not match {arch}: {} problem(s): ", problems.len())?;
                // Long lists stay readable on one line; the error value keeps them all.
                const SHOWN: usize = 12;
                for (i, p) in problems.iter().take(SHOWN).enumerate() {
                    if i > 0 {
                        write!(f, "; ")?;
                    }
                    write!(f, "{p}")?;
                }
                if problems.len() > SHOWN {
                    write!(f, "; and {} more", problems.len() - SHOWN)?;
                }
                Ok(())
            }
            Error::UnknownArch { name, known } => {
                write!(f, "unknown architecture {name:?} (known: {})", known.join(", "))
            }
            Error::MissingArch => {
                write!(f, "no architecture given: pass --arch or store metadata key `arch` in the weights")
            }
            Error::InvalidConfig { key, reason } => write!(f, "invalid configuration `{key}`: {reason}"),
            Error::InputShape { expected, found, reason } => {
                write!(f, "input shape {found:?} does not fit: {reason} (expected {expected})")
            }
            Error::NonFiniteInput { index, value } => {
                write!(f, "input element {index} is {value}: inputs must be finite")
            }
            Error::NonFiniteOutput { index } => {
                write!(f, "output element {index} is not finite: refusing to report a class")
            }
            Error::MemoryLimit { what, needed, limit } => write!(
                f,
                "the {what} would need {} MiB, over the memory limit of {} MiB (raise it, or use a smaller input)",
                needed.div_ceil(1 << 20),
                limit / (1 << 20)
            ),
            Error::UnknownName { kind, name, known } => {
                write!(f, "no {kind} named {name:?} (known: {})", known.join(", "))
            }
            Error::Internal { what } => write!(f, "internal error (please report): {what}"),
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::WeightFile(e) => Some(e),
            Error::Image(e) => Some(e),
            _ => None,
        }
    }
}

impl From<WeightFileError> for Error {
    fn from(e: WeightFileError) -> Self {
        Error::WeightFile(e)
    }
}

impl From<ImageError> for Error {
    fn from(e: ImageError) -> Self {
        Error::Image(e)
    }
}
