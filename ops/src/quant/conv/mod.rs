//! Dense 2-D convolution, int8, NHWC, one image, `groups = 1` (TFLite `CONV_2D` int8 with
//! per-channel weights, QUANTIZATION.md §2): the 3-channel stem and any other kernel size,
//! stride and padding that is not pointwise (pointwise convolutions are GEMMs).
//!
//! For output `(oy, ox, co)`: `acc = bias[co] + Σ (x − zp_in) · w` over the taps `(ky, kx, ci)`
//! inside the image (padded taps hold `zp_in`, real 0), in wrapping int32, then
//! `out = requant.apply(acc, co)`. Exact integer arithmetic: any split of the rows is
//! bit-identical.
//!
//! # Variants
//! All kernels are listed in [`VARIANTS`]. The reduction index is `k = (ky · kw + kx) · cin +
//! ci` (for one kernel row the `kw · cin` inputs are contiguous in NHWC), padded with zero
//! weights to a multiple of `kgroup`. The SIMD variants gather each output pixel's patch
//! (`K` values, padded taps = the zero point) into a small stack buffer, then broadcast
//! `kgroup` patch values at a time against a block of `lanes` output channels packed as
//! `data[((blk · nk + g) · lanes + l) · kgroup + j]` = weight of output channel `blk · lanes +
//! l`, reduction index `g · kgroup + j` (0 past `cout` or `K`), with `nk = ceil(K / kgroup)`.
//! Several pixels share each weight load. Patches longer than the stack buffer run the
//! reference loop (no StairNet int8 layer has one).

use crate::f32::conv::ConvShape;
use crate::quant::dwconv::check_requant;
use crate::quant::Requant;
use crate::Isa;
use std::ops::Range;

pub mod avx2;
pub mod avx512vnni;
pub mod scalar;

/// Descriptor of one int8 convolution kernel variant.
#[derive(Debug)]
pub struct QConvVariant {
    /// Kernel name, e.g. `i8_conv_c16k4_avx512vnni`.
    pub name: &'static str,
    /// Features the kernel needs (see also [`QConvVariant::is_supported`]).
    pub isa: Isa,
    /// Output channels per weight block (1 for the reference).
    pub lanes: usize,
    /// Reduction values per multiply-add (1 for the reference).
    pub kgroup: usize,
    run: QConvFn,
}

/// Signature of a variant's entry point.
///
/// # Safety
/// The caller guarantees what [`qconv`] checks and that the CPU supports the variant.
type QConvFn = unsafe fn(&ConvShape, &[i8], i32, &PackedQConv, &[i32], &Requant, &mut [i8], Range<usize>);

impl QConvVariant {
    /// True when this CPU can run the variant (every feature of its set).
    pub fn is_supported(&self) -> bool {
        self.isa.is_supported()
    }

    fn packed_len(&self, cout: usize, k: usize) -> usize {
        cout.div_ceil(self.lanes) * self.lanes * k.div_ceil(self.kgroup) * self.kgroup
    }
}

/// All int8 convolution variants, reference first. Tests and benches iterate this list.
pub static VARIANTS: &[QConvVariant] = &[scalar::VARIANT, avx2::VARIANT, avx512vnni::VARIANT];

/// Dense int8 convolution weights packed for one variant (layout in the module docs), with
/// the per-output-channel weight sums of the zero-point correction.
#[derive(Clone, Debug)]
pub struct PackedQConv {
    /// Output channels.
    pub(crate) cout: usize,
    /// Input channels.
    pub(crate) cin: usize,
    /// Kernel rows.
    pub(crate) kh: usize,
    /// Kernel columns.
    pub(crate) kw: usize,
    data: Vec<i8>,
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    wsum: Vec<i32>,
    variant: &'static QConvVariant,
}

impl PackedQConv {
    /// Packs PyTorch `[cout, cin, kh, kw]` weights for the best variant this CPU supports at
    /// or below `isa` (a cap).
    ///
    /// # Panics
    /// If `w.len() != cout * cin * kh * kw` (a planner bug).
    pub fn pack(isa: Isa, cout: usize, cin: usize, kh: usize, kw: usize, w: &[i8]) -> PackedQConv {
        let v = VARIANTS
            .iter()
            .rev()
            .find(|v| v.isa <= isa && v.is_supported())
            .expect("the scalar variant is always supported");
        PackedQConv::pack_variant(v, cout, cin, kh, kw, w).expect("a supported variant packs")
    }

    /// Packs for one given variant, or `None` when this CPU cannot run it (tests, benches).
    ///
    /// # Panics
    /// If `w.len() != cout * cin * kh * kw`.
    pub fn pack_variant(
        v: &'static QConvVariant,
        cout: usize,
        cin: usize,
        kh: usize,
        kw: usize,
        w: &[i8],
    ) -> Option<PackedQConv> {
        assert_eq!(w.len(), cout * cin * kh * kw, "PackedQConv::pack: wrong length");
        if !v.is_supported() {
            return None;
        }
        let k = kh * kw * cin;
        let (l, g) = (v.lanes, v.kgroup);
        let nk = k.div_ceil(g);
        let mut data = vec![0i8; v.packed_len(cout, k)];
        let mut wsum = vec![0i32; cout.div_ceil(l) * l];
        for co in 0..cout {
            for ci in 0..cin {
                for t in 0..kh * kw {
                    let x = w[(co * cin + ci) * kh * kw + t];
                    let kk = t * cin + ci;
                    data[(((co / l) * nk + kk / g) * l + co % l) * g + kk % g] = x;
                    wsum[co] += x as i32;
                }
            }
        }
        Some(PackedQConv { cout, cin, kh, kw, data, wsum, variant: v })
    }

    /// The variant whose layout this buffer holds.
    pub fn variant(&self) -> &'static QConvVariant {
        self.variant
    }

    /// Weight of output channel `co`, reduction index `k = (ky · kw + kx) · cin + ci`.
    fn weight(&self, co: usize, k: usize) -> i8 {
        let (l, g) = (self.variant.lanes, self.variant.kgroup);
        let nk = (self.kh * self.kw * self.cin).div_ceil(g);
        self.data[(((co / l) * nk + k / g) * l + co % l) * g + k % g]
    }
}

/// Computes output rows `rows` of the int8 convolution into `out` (`rows.len() * ow * cout`
/// values, NHWC): `acc = Σ_(ky,kx,ci) (x − zp_in) · w + bias[co]`, `out = requant.apply(acc,
/// co)`. `input` is one NHWC image; `zp_in` is in `[-128, 127]`; `s.groups` must be 1.
///
/// # Panics
/// On inconsistent lengths or parameters (planner bugs).
#[allow(clippy::too_many_arguments)] // the TFLite op's inputs
pub fn qconv(
    s: &ConvShape,
    input: &[i8],
    zp_in: i32,
    w: &PackedQConv,
    bias: &[i32],
    requant: &Requant,
    out: &mut [i8],
    rows: Range<usize>,
) {
    assert_eq!(s.groups, 1, "qconv: only groups = 1");
    assert!(input.len() >= s.h * s.w * s.cin, "qconv: input too short");
    assert!(
        w.cout == s.cout && w.cin == s.cin && w.kh == s.kh && w.kw == s.kw,
        "qconv: weights do not match shape"
    );
    assert!(bias.len() >= s.cout, "qconv: bias too short");
    assert!(rows.start <= rows.end, "qconv: bad row range");
    assert!(rows.end <= s.oh && out.len() >= rows.len() * s.ow * s.cout, "qconv: out too short");
    assert!(s.sh > 0 && s.sw > 0 && s.kh > 0 && s.kw > 0, "qconv: zero stride or kernel");
    assert!((-128..=127).contains(&zp_in), "qconv: input zero point outside int8");
    check_requant(requant, s.cout, "qconv");
    assert!(
        s.oh == 0 || (s.oh - 1) * s.sh + s.kh <= s.h + s.pad.top + s.pad.bottom,
        "qconv: oh too large for h, pad and stride"
    );
    assert!(
        s.ow == 0 || (s.ow - 1) * s.sw + s.kw <= s.w + s.pad.left + s.pad.right,
        "qconv: ow too large for w, pad and stride"
    );
    let v = w.variant;
    assert!(v.is_supported(), "qconv: {} is not supported by this CPU", v.name);
    assert!(w.data.len() >= v.packed_len(w.cout, w.kh * w.kw * w.cin), "qconv: packed data too short");
    if rows.is_empty() || s.ow == 0 || s.cout == 0 {
        return;
    }
    // SAFETY: the asserts above establish every precondition of QConvFn.
    unsafe { (v.run)(s, input, zp_in, w, bias, requant, out, rows) }
}

/// Fills `patch[..K]` with output pixel `(oy, ox)`'s inputs in reduction order, padded taps
/// set to `zp_in`, each value mapped through `f` (the variants' encodings).
#[inline]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn gather<T: Copy>(
    s: &ConvShape,
    input: &[i8],
    zp_in: i32,
    oy: usize,
    ox: usize,
    patch: &mut [T],
    f: impl Fn(i32) -> T,
) {
    let (cin, kw) = (s.cin, s.kw);
    let row = kw * cin;
    let ix0 = (ox * s.sw) as isize - s.pad.left as isize;
    let inside_x = ix0 >= 0 && ix0 as usize + kw <= s.w;
    let pad = f(zp_in);
    for ky in 0..s.kh {
        let dst = &mut patch[ky * row..(ky + 1) * row];
        let iy = (oy * s.sh + ky) as isize - s.pad.top as isize;
        if iy < 0 || iy >= s.h as isize {
            dst.fill(pad);
            continue;
        }
        let base = iy as usize * s.w * cin;
        if inside_x {
            let src = &input[base + ix0 as usize * cin..][..row];
            for (d, &x) in dst.iter_mut().zip(src) {
                *d = f(x as i32);
            }
            continue;
        }
        for kx in 0..kw {
            let ix = ix0 + kx as isize;
            let d = &mut dst[kx * cin..(kx + 1) * cin];
            if ix < 0 || ix >= s.w as isize {
                d.fill(pad);
            } else {
                for (d, &x) in d.iter_mut().zip(&input[base + ix as usize * cin..][..cin]) {
                    *d = f(x as i32);
                }
            }
        }
    }
}
