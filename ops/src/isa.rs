//! Instruction-set detection, done once per process.

use std::sync::OnceLock;

/// The instruction-set levels stairnet has kernels for, ordered from least to most capable.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// Plain Rust loops: the reference.
    Scalar,
    /// The `wide` crate at the build's compile-time target features (SSE2 on default x86-64).
    Wide,
    /// AVX2 + FMA.
    Avx2,
    /// AVX-512 F (with BW, DQ, VL).
    Avx512,
}

impl Isa {
    /// The best level this CPU supports, detected once and cached.
    pub fn detect() -> Isa {
        static DETECTED: OnceLock<Isa> = OnceLock::new();
        *DETECTED.get_or_init(detect_uncached)
    }

    /// True when this CPU can run kernels of level `self`.
    pub fn is_supported(self) -> bool {
        self <= Isa::detect()
    }

    /// The suffix used in kernel names (`scalar`, `wide`, `avx2`, `avx512`).
    pub fn suffix(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Wide => "wide",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// Parses a suffix as printed by [`Isa::suffix`].
    pub fn from_suffix(s: &str) -> Option<Isa> {
        match s {
            "scalar" => Some(Isa::Scalar),
            "wide" => Some(Isa::Wide),
            "avx2" => Some(Isa::Avx2),
            "avx512" => Some(Isa::Avx512),
            _ => None,
        }
    }
}

fn detect_uncached() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512dq")
            && std::is_x86_feature_detected!("avx512vl")
            && std::is_x86_feature_detected!("fma")
        {
            return Isa::Avx512;
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            return Isa::Avx2;
        }
    }
    Isa::Wide
}
