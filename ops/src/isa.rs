//! CPU features as a set, detected once per process.
//!
//! An [`Isa`] is a set of [`Feature`]s. It plays three roles:
//! - what this CPU has ([`Isa::detect`]);
//! - what a kernel variant requires (its `isa` field: a variant runs when its set is a subset
//!   of the cap);
//! - the cap a user gives (`--isa avx2`, [`Isa::from_suffix`]): kernels may use only
//!   features inside it.
//!
//! `a <= b` means "every feature of `a` is in `b`" (a partial order: AVX-512 without VNNI and
//! AVX2 with AVX-VNNI are not comparable). [`Isa::intersect`] caps one set by another.

use std::sync::OnceLock;

/// One CPU feature (or a group that kernels only ever use together).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum Feature {
    /// The `wide` crate's 128-bit vectors at the build's compile-time target features (SSE2 on
    /// x86-64, NEON on aarch64): every CPU has it.
    Wide = 1 << 0,
    /// AVX2 with FMA.
    Avx2 = 1 << 1,
    /// AVX-512 F with BW, DQ and VL.
    Avx512 = 1 << 2,
    /// AVX-512 VNNI (`vpdpbusd` on zmm).
    Avx512Vnni = 1 << 3,
    /// AVX-512 VBMI (byte permutes).
    Avx512Vbmi = 1 << 4,
    /// AVX-512 IFMA.
    Avx512Ifma = 1 << 5,
    /// AVX-VNNI (`vpdpbusd` on ymm, VEX encoded).
    AvxVnni = 1 << 6,
    /// aarch64 Advanced SIMD.
    Neon = 1 << 7,
    /// aarch64 `sdot` / `udot`.
    Dotprod = 1 << 8,
    /// aarch64 int8 matrix multiply (`smmla`).
    I8mm = 1 << 9,
}

impl Feature {
    /// Every feature, in bit order.
    pub const ALL: [Feature; 10] = [
        Feature::Wide,
        Feature::Avx2,
        Feature::Avx512,
        Feature::Avx512Vnni,
        Feature::Avx512Vbmi,
        Feature::Avx512Ifma,
        Feature::AvxVnni,
        Feature::Neon,
        Feature::Dotprod,
        Feature::I8mm,
    ];

    /// Lower-case name (`avx512vnni`), as in `/proc/cpuinfo` where one exists.
    pub fn name(self) -> &'static str {
        match self {
            Feature::Wide => "wide",
            Feature::Avx2 => "avx2",
            Feature::Avx512 => "avx512",
            Feature::Avx512Vnni => "avx512vnni",
            Feature::Avx512Vbmi => "avx512vbmi",
            Feature::Avx512Ifma => "avx512ifma",
            Feature::AvxVnni => "avxvnni",
            Feature::Neon => "neon",
            Feature::Dotprod => "dotprod",
            Feature::I8mm => "i8mm",
        }
    }
}

/// A set of CPU features (see the module docs).
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Isa(u32);

#[allow(non_upper_case_globals)]
impl Isa {
    /// No features: plain Rust loops, the reference.
    pub const Scalar: Isa = Isa(0);
    /// The `wide` crate's 128-bit vectors.
    pub const Wide: Isa = Isa(Feature::Wide as u32);
    /// AVX2 + FMA (and `wide`).
    pub const Avx2: Isa = Isa(Feature::Wide as u32 | Feature::Avx2 as u32);
    /// AVX-512 F/BW/DQ/VL (and AVX2 + FMA, `wide`).
    pub const Avx512: Isa = Isa(Isa::Avx2.0 | Feature::Avx512 as u32);
    /// Every feature this build knows: the cap that limits nothing.
    pub const All: Isa = Isa((1 << Feature::ALL.len()) - 1);

    /// The features this CPU has, detected once and cached.
    pub fn detect() -> Isa {
        static DETECTED: OnceLock<Isa> = OnceLock::new();
        *DETECTED.get_or_init(detect_uncached)
    }

    /// True when this CPU has every feature of `self`.
    pub fn is_supported(self) -> bool {
        self <= Isa::detect()
    }

    /// True when `f` is in the set.
    pub fn has(self, f: Feature) -> bool {
        self.0 & f as u32 != 0
    }

    /// The set with `f` added.
    pub const fn with(self, f: Feature) -> Isa {
        Isa(self.0 | f as u32)
    }

    /// The features in both sets: `cap.intersect(Isa::detect())` is what kernels may use.
    pub fn intersect(self, other: Isa) -> Isa {
        Isa(self.0 & other.0)
    }

    /// The widest vector level in the set, for families whose variants differ only by it.
    pub fn level(self) -> Level {
        if self.has(Feature::Avx512) && self.has(Feature::Avx2) {
            Level::Avx512
        } else if self.has(Feature::Avx2) {
            Level::Avx2
        } else if self.has(Feature::Wide) || self.has(Feature::Neon) {
            Level::Wide
        } else {
            Level::Scalar
        }
    }

    /// The name of [`Isa::level`] (`scalar`, `wide`, `avx2`, `avx512`), used in kernel names.
    pub fn suffix(self) -> &'static str {
        self.level().name()
    }

    /// The cap a user names: `scalar`, `wide`, `avx2` (everything but AVX-512), `avx512` or
    /// `native` (everything), and on aarch64's side `neon` (NEON without dotprod and i8mm) and
    /// `dotprod` (NEON and dotprod, without i8mm); `None` for anything else.
    pub fn from_suffix(s: &str) -> Option<Isa> {
        let avx512_family = Feature::Avx512 as u32
            | Feature::Avx512Vnni as u32
            | Feature::Avx512Vbmi as u32
            | Feature::Avx512Ifma as u32;
        match s {
            "scalar" => Some(Isa::Scalar),
            "wide" => Some(Isa::Wide),
            "avx2" => Some(Isa(Isa::All.0 & !avx512_family)),
            "avx512" | "native" => Some(Isa::All),
            "neon" => Some(Isa::Wide.with(Feature::Neon)),
            "dotprod" => Some(Isa::Wide.with(Feature::Neon).with(Feature::Dotprod)),
            _ => None,
        }
    }

    /// The features of the set, in bit order.
    pub fn features(self) -> impl Iterator<Item = Feature> {
        Feature::ALL.into_iter().filter(move |&f| self.has(f))
    }
}

impl std::fmt::Debug for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.0 == 0 {
            return write!(f, "Isa(scalar)");
        }
        let names: Vec<&str> = self.features().map(Feature::name).collect();
        write!(f, "Isa({})", names.join("+"))
    }
}

impl PartialOrd for Isa {
    /// Subset order: `Some(Less)` when `self` is a proper subset of `other`.
    fn partial_cmp(&self, other: &Isa) -> Option<std::cmp::Ordering> {
        use std::cmp::Ordering;
        let (a, b) = (self.0, other.0);
        if a == b {
            Some(Ordering::Equal)
        } else if a & b == a {
            Some(Ordering::Less)
        } else if a & b == b {
            Some(Ordering::Greater)
        } else {
            None
        }
    }
}

/// Vector levels, least to most capable; [`Isa::level`] maps a feature set onto them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Level {
    /// No vectors.
    Scalar,
    /// 128-bit `wide` (or NEON).
    Wide,
    /// 256-bit AVX2 + FMA.
    Avx2,
    /// 512-bit AVX-512.
    Avx512,
}

impl Level {
    /// `scalar`, `wide`, `avx2`, `avx512`.
    pub fn name(self) -> &'static str {
        match self {
            Level::Scalar => "scalar",
            Level::Wide => "wide",
            Level::Avx2 => "avx2",
            Level::Avx512 => "avx512",
        }
    }
}

fn detect_uncached() -> Isa {
    let mut isa = Isa::Wide;
    #[cfg(target_arch = "x86_64")]
    {
        use std::is_x86_feature_detected as has;
        if has!("avx2") && has!("fma") {
            isa = isa.with(Feature::Avx2);
            if has!("avxvnni") {
                isa = isa.with(Feature::AvxVnni);
            }
            if has!("avx512f") && has!("avx512bw") && has!("avx512dq") && has!("avx512vl") {
                isa = isa.with(Feature::Avx512);
                for (name, f) in [
                    (has!("avx512vnni"), Feature::Avx512Vnni),
                    (has!("avx512vbmi"), Feature::Avx512Vbmi),
                    (has!("avx512ifma"), Feature::Avx512Ifma),
                ] {
                    if name {
                        isa = isa.with(f);
                    }
                }
            }
        }
    }
    #[cfg(target_arch = "aarch64")]
    {
        use std::arch::is_aarch64_feature_detected as has;
        if has!("neon") {
            isa = isa.with(Feature::Neon);
            if has!("dotprod") {
                isa = isa.with(Feature::Dotprod);
            }
            if has!("i8mm") {
                isa = isa.with(Feature::I8mm);
            }
        }
    }
    isa
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sets_order_by_inclusion() {
        assert!(Isa::Scalar < Isa::Wide && Isa::Wide < Isa::Avx2 && Isa::Avx2 < Isa::Avx512);
        let vnni = Isa::Avx2.with(Feature::AvxVnni);
        assert!(Isa::Avx2 < vnni);
        assert_eq!(vnni.partial_cmp(&Isa::Avx512), None);
        assert_eq!(Isa::Avx512.intersect(vnni), Isa::Avx2);
        assert_eq!(vnni.level(), Level::Avx2);
    }

    #[test]
    fn caps_parse_and_keep_what_they_name() {
        let avx2 = Isa::from_suffix("avx2").unwrap();
        assert!(avx2.has(Feature::AvxVnni) && !avx2.has(Feature::Avx512) && !avx2.has(Feature::Avx512Vnni));
        assert_eq!(Isa::from_suffix("avx512"), Some(Isa::All));
        assert_eq!(Isa::from_suffix("scalar"), Some(Isa::Scalar));
        assert_eq!(Isa::from_suffix("sse9"), None);
        let neon = Isa::from_suffix("neon").unwrap();
        assert!(neon.has(Feature::Neon) && !neon.has(Feature::Dotprod) && !neon.has(Feature::I8mm));
        let dot = Isa::from_suffix("dotprod").unwrap();
        assert!(neon < dot && dot.has(Feature::Dotprod) && !dot.has(Feature::I8mm));
        for l in ["scalar", "wide", "avx2", "avx512"] {
            assert_eq!(Isa::from_suffix(l).unwrap().intersect(Isa::Avx512).suffix(), l);
        }
    }

    #[test]
    fn the_detected_set_is_consistent() {
        let d = Isa::detect();
        assert!(d.has(Feature::Wide) && Isa::Wide.is_supported() && Isa::Scalar.is_supported());
        if d.has(Feature::Avx512Vnni) {
            assert!(d.has(Feature::Avx512));
        }
        if d.has(Feature::Avx512) || d.has(Feature::AvxVnni) {
            assert!(d.has(Feature::Avx2));
        }
        assert!(format!("{d:?}").starts_with("Isa(wide"));
    }
}
