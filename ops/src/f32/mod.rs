//! float32 kernels, NHWC activations.

pub mod act;
pub mod attention;
pub mod conv;
pub mod dwconv;
pub mod eltwise;
pub mod gemm;
pub mod layernorm;
pub mod layout;
pub mod lstm;
pub mod patches;
pub mod pool;
pub mod resize;
pub mod silu;
pub mod softmax;
#[cfg(target_arch = "x86_64")]
pub(crate) mod ymm;
