//! stairnet compute kernels.
//!
//! Every op has a plain scalar reference (`scalar`) that is written to be read, and
//! faster variants that are property-tested against it. Activations are NHWC, batch
//! folded into the row dimension where the op allows. All `unsafe` code of stairnet
//! lives in this crate.
#![warn(missing_docs)]

pub mod act;
pub mod bands;
pub mod f32;
pub mod fpenv;
pub mod isa;
pub mod pad;
pub mod peak;
pub mod quant;

pub use act::Activation;
pub use isa::Isa;
pub use pad::Pad4;
