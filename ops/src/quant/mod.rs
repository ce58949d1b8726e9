//! Integer (quantized) kernels, following the TFLite rules in QUANTIZATION.md.
//!
//! Real values are `scale * (q - zero_point)`. Activations are int8 (asymmetric, per tensor)
//! or int16 (symmetric, zero point 0); weights are int8 symmetric per output channel in
//! `[-127, 127]`; biases are int32 (int8 activations) or int64 (int16 activations).
//! [`requant`] holds the fixed-point arithmetic every integer kernel shares; the scalar
//! functions there are the references the SIMD kernels are tested against bit for bit.

pub mod conv;
pub mod dwconv;
pub mod elementwise;
pub mod f16;
pub mod gemm;
pub mod i16;
pub mod lut;
pub mod pool;
pub mod quantize;
pub mod requant;
pub mod softmax;
#[cfg(target_arch = "aarch64")]
pub(crate) mod vreq_neon;

pub use requant::{AddParams, QuantParams, Requant, Rounding};
