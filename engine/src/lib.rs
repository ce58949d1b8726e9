//! stairnet engine: tensors, weight files, graphs, plans, sessions and errors.
//!
//! Dependency direction: `ops` (kernels) <- `engine` <- `models` <- `tools`.
#![warn(missing_docs)]

pub mod error;
pub mod graph;
pub mod image_input;
pub mod model;
pub mod op;
pub mod plan;
pub mod quant;
pub mod session;
pub mod shape;
pub mod stream;
pub mod tensor;
pub mod weight_file;
pub mod weights;

pub use error::{Error, ErrorCode, TensorProblem};
pub use model::{LayerRow, Model, ModelInfo};
pub use session::{NonFinitePolicy, ProfileRow, Session, SessionOptions, DEFAULT_MAX_MEMORY};
pub use shape::{Layout, Shape};
pub use stream::{Stream, StreamSpec};
pub use tensor::Tensor;
