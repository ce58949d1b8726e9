//! stairnet engine: tensors, weight files, graphs, plans, sessions and errors.
#![warn(missing_docs)]

pub mod image_input;
pub mod weight_file;
