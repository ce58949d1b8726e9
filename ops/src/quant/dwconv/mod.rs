//! Depthwise 2-D convolution, int8, NHWC, one image (TFLite `DEPTHWISE_CONV_2D` int8 with
//! per-channel weights, QUANTIZATION.md §2).
//!
//! For output `(oy, ox, ch)`: `acc = bias[ch] + Σ (x − zp_in) · w` over the taps inside the
//! image (a padded tap holds `zp_in`, real 0, and contributes nothing), in wrapping int32, then
//! `out = requant.apply(acc, ch)`. Integer arithmetic is exact, so every variant returns the
//! same bits for any split of the output rows.
//!
//! # Variants
//! All kernels are listed in [`VARIANTS`]. The SIMD variants vectorise over channels and pack
//! the weights per channel group `g` (`lanes` channels, zero past `c`), kernel column `kx` and
//! group of `rgroup` kernel rows `r`: `data[((g · kw + kx) · nr + r) · lanes · rgroup + l ·
//! rgroup + j]` = weight of channel `g · lanes + l`, tap `(r · rgroup + j, kx)` (0 past `kh`),
//! with `nr = ceil(kh / rgroup)`. A *column vector* holds, for one input column, the
//! `rgroup` input rows of a row group side by side per channel, so one multiply-add
//! instruction (`vpdpbusd` for 4 rows, `vpmaddwd` for 2) covers `rgroup` taps of every lane;
//! each column vector is built once per output row (or pair of rows) and reused by every output
//! pixel whose window contains that column. Padded rows and columns read the zero point, which
//! the bias correction `−zp_in · Σ w` (computed per call from the per-channel weight sums)
//! cancels. The per-channel `Σ |w|` bound the accumulators (`|acc| ≤ |bias| + 255 Σ |w|`),
//! which decides where the AVX-512 kernel may use its faster requantisation forms.
//!
//! On aarch64, `i8_dwconv_c8_neon` (8 channels per vector, `rgroup` 1) skips the padded taps
//! like the reference instead of correcting the bias (see its module).

use crate::f32::dwconv::DwShape;
use crate::quant::Requant;
use crate::Isa;
use std::ops::Range;

pub mod avx2;
pub mod avx512vnni;
#[cfg(target_arch = "aarch64")]
mod neon;
pub mod scalar;
pub(crate) mod vreq;

/// Descriptor of one int8 depthwise kernel variant.
#[derive(Debug)]
pub struct QDwVariant {
    /// Kernel name, e.g. `i8_dwconv_c16r4_avx512vnni`.
    pub name: &'static str,
    /// Features the kernel needs (see also [`QDwVariant::is_supported`]).
    pub isa: Isa,
    /// Channels per vector (1 for the scalar reference).
    pub lanes: usize,
    /// Kernel rows combined per multiply-add (1 for the scalar reference).
    pub rgroup: usize,
    run: QDwFn,
}

/// Signature of a variant's entry point.
///
/// # Safety
/// The caller guarantees what [`qdwconv`] checks (shape, slice lengths, parameter ranges,
/// weights packed by this variant matching the shape) and that the CPU supports the variant.
type QDwFn = unsafe fn(&DwShape, &[i8], i32, &PackedQDw, &[i32], &Requant, &mut [i8], Range<usize>);

impl QDwVariant {
    /// True when this CPU can run the variant (every feature of its set).
    pub fn is_supported(&self) -> bool {
        self.isa.is_supported()
    }

    fn packed_len(&self, c: usize, kh: usize, kw: usize) -> usize {
        c.div_ceil(self.lanes) * self.lanes * kw * kh.div_ceil(self.rgroup) * self.rgroup
    }
}

/// All int8 depthwise variants, reference first. Tests and benches iterate this list.
#[cfg(not(target_arch = "aarch64"))]
pub static VARIANTS: &[QDwVariant] = &[scalar::VARIANT, avx2::VARIANT, avx512vnni::VARIANT];

/// All int8 depthwise variants, reference first. Tests and benches iterate this list (the x86
/// entries are listed, and never supported, so that their names stay known everywhere).
#[cfg(target_arch = "aarch64")]
pub static VARIANTS: &[QDwVariant] = &[scalar::VARIANT, avx2::VARIANT, avx512vnni::VARIANT, neon::VARIANT];

/// Depthwise int8 weights packed for one variant (layout in the module docs), with the
/// per-channel weight sums the zero-point correction uses.
#[derive(Clone, Debug)]
pub struct PackedQDw {
    /// Channels.
    pub(crate) c: usize,
    /// Kernel rows.
    pub(crate) kh: usize,
    /// Kernel columns.
    pub(crate) kw: usize,
    data: Vec<i8>,
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    wsum: Vec<i32>,
    /// Per-channel `Σ |w|` (bounds the accumulators), padded like `wsum`.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    wabs: Vec<i32>,
    variant: &'static QDwVariant,
}

impl PackedQDw {
    /// Packs PyTorch `[c, 1, kh, kw]` weights (`w[(ch * kh + ky) * kw + kx]`) for the best
    /// variant this CPU supports at or below `isa` (a cap).
    ///
    /// # Panics
    /// If `w.len() != c * kh * kw` (a planner bug).
    pub fn pack(isa: Isa, c: usize, kh: usize, kw: usize, w: &[i8]) -> PackedQDw {
        let v = VARIANTS
            .iter()
            .rev()
            .find(|v| v.isa <= isa && v.is_supported())
            .expect("the scalar variant is always supported");
        PackedQDw::pack_variant(v, c, kh, kw, w).expect("a supported variant packs")
    }

    /// Packs for one given variant, or `None` when this CPU cannot run it (tests, benches).
    ///
    /// # Panics
    /// If `w.len() != c * kh * kw`.
    pub fn pack_variant(
        v: &'static QDwVariant,
        c: usize,
        kh: usize,
        kw: usize,
        w: &[i8],
    ) -> Option<PackedQDw> {
        assert_eq!(w.len(), c * kh * kw, "PackedQDw::pack: wrong length");
        if !v.is_supported() {
            return None;
        }
        let (l, r) = (v.lanes, v.rgroup);
        let nr = kh.div_ceil(r);
        let mut data = vec![0i8; v.packed_len(c, kh, kw)];
        let mut wsum = vec![0i32; c.div_ceil(l) * l];
        let mut wabs = vec![0i32; c.div_ceil(l) * l];
        for ch in 0..c {
            for ky in 0..kh {
                for kx in 0..kw {
                    let x = w[(ch * kh + ky) * kw + kx];
                    let (g, lane) = (ch / l, ch % l);
                    let idx = (((g * kw + kx) * nr + ky / r) * l + lane) * r + ky % r;
                    data[idx] = x;
                    wsum[ch] += x as i32;
                    wabs[ch] += (x as i32).abs();
                }
            }
        }
        Some(PackedQDw { c, kh, kw, data, wsum, wabs, variant: v })
    }

    /// The variant whose layout this buffer holds.
    pub fn variant(&self) -> &'static QDwVariant {
        self.variant
    }

    /// Weight of channel `ch`, tap `(ky, kx)` in this buffer's layout.
    fn weight(&self, ch: usize, ky: usize, kx: usize) -> i8 {
        let (l, r) = (self.variant.lanes, self.variant.rgroup);
        let nr = self.kh.div_ceil(r);
        self.data[((((ch / l) * self.kw + kx) * nr + ky / r) * l + ch % l) * r + ky % r]
    }
}

/// Checks what every int8 kernel entry point requires of a [`Requant`] for `c` channels and
/// int8 output: per-tensor or per-channel vectors, shifts in `[-31, 30]` (the range
/// `MultiplyByQuantizedMultiplier` is defined on), and an activation range inside int8.
pub(crate) fn check_requant(r: &Requant, c: usize, who: &str) {
    assert!(
        r.multiplier.len() == r.shift.len() && (r.multiplier.len() == 1 || r.multiplier.len() >= c),
        "{who}: requant must be per tensor or have one multiplier per channel"
    );
    // A fold rather than `all`: no early exit, so the scan vectorises (it runs on every call).
    let ok = r.shift.iter().fold(true, |ok, &s| ok & ((-31..=30).contains(&s)));
    assert!(ok, "{who}: requant shift outside [-31, 30]");
    assert!(
        -128 <= r.act_min && r.act_min <= r.act_max && r.act_max <= 127,
        "{who}: activation range must lie inside int8"
    );
}

/// Computes output rows `rows` of the int8 depthwise convolution into `out`
/// (`rows.len() * ow * c` values, NHWC): `acc = Σ_taps (x − zp_in) · w + bias[ch]`,
/// `out = requant.apply(acc, ch)`.
///
/// `input` is one NHWC image `h x w x c`; `zp_in` is the input zero point (in `[-128, 127]`);
/// `requant` is per tensor or per channel.
///
/// # Panics
/// On inconsistent lengths or parameters (planner bugs).
#[allow(clippy::too_many_arguments)] // the TFLite op's inputs
pub fn qdwconv(
    s: &DwShape,
    input: &[i8],
    zp_in: i32,
    w: &PackedQDw,
    bias: &[i32],
    requant: &Requant,
    out: &mut [i8],
    rows: Range<usize>,
) {
    assert!(input.len() >= s.h * s.w * s.c, "qdwconv: input too short");
    assert!(w.c == s.c && w.kh == s.kh && w.kw == s.kw, "qdwconv: weights do not match shape");
    assert!(bias.len() >= s.c, "qdwconv: bias too short");
    assert!(rows.start <= rows.end, "qdwconv: bad row range");
    assert!(rows.end <= s.oh && out.len() >= rows.len() * s.ow * s.c, "qdwconv: out too short");
    assert!(s.sh > 0 && s.sw > 0 && s.kh > 0 && s.kw > 0, "qdwconv: zero stride or kernel");
    assert!((-128..=127).contains(&zp_in), "qdwconv: input zero point outside int8");
    check_requant(requant, s.c, "qdwconv");
    assert!(
        s.oh == 0 || (s.oh - 1) * s.sh + s.kh <= s.h + s.pad.top + s.pad.bottom,
        "qdwconv: oh too large for h, pad and stride"
    );
    assert!(
        s.ow == 0 || (s.ow - 1) * s.sw + s.kw <= s.w + s.pad.left + s.pad.right,
        "qdwconv: ow too large for w, pad and stride"
    );
    let v = w.variant;
    assert!(v.is_supported(), "qdwconv: {} is not supported by this CPU", v.name);
    assert!(w.data.len() >= v.packed_len(w.c, w.kh, w.kw), "qdwconv: packed data too short");
    if rows.is_empty() || s.ow == 0 || s.c == 0 {
        return;
    }
    // SAFETY: the asserts above establish every precondition of QDwFn: shape, slices and
    // parameters agree, the weights have v's layout and length, the CPU supports v.
    unsafe { (v.run)(s, input, zp_in, w, bias, requant, out, rows) }
}
