//! The engine's error type.

use crate::image_input::ImageError;
use crate::weight_file::{DType, WeightFileError};
use std::fmt;

/// One problem found while matching a weight file against an architecture.
#[derive(Clone, Debug, PartialEq)]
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

/// Everything that can go wrong in the engine. `Display` is one line naming the problem.
#[derive(Debug)]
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
