//! float32 kernels, NHWC activations.

pub mod conv;
pub mod dwconv;
pub mod gemm;
pub mod pool;
pub mod softmax;
