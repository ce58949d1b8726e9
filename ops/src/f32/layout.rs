//! Layout changes of whole tensors: the 3-channel NCHW image planes to interleaved NHWC
//! pixels that every model's input goes through.
//!
//! Variants: [`rgb_planes_to_pixels`] (the reference, plain loop) and an AVX-512 version that
//! interleaves 16 pixels from three loads with six two-source permutes (`vpermt2ps`). Pure data movement:
//! every variant writes the same bits. Indicative (Intel(R) Xeon(R) Processor, model 167):
//! 224x224 with the data in L2 (criterion `rgb_planes_to_pixels`) 14.5 us against 16.4 us for
//! the (auto-vectorised) loop; inside MobileNetV2 runs, data cold, 34 us against 47 us for the
//! loop with an earlier version of this kernel (it is bound by memory: 1.2 MB moved).

#[cfg(target_arch = "x86_64")]
use crate::isa::Level;
use crate::Isa;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// `out[3p + c] = plane c [p]` for the `r`, `g`, `b` planes of equal length.
///
/// # Panics
/// If the planes differ in length or `out` is not three times as long.
pub fn rgb_planes_to_pixels(r: &[f32], g: &[f32], b: &[f32], out: &mut [f32]) {
    check(r, g, b, out);
    for (((o, &x), &y), &z) in out.chunks_exact_mut(3).zip(r).zip(g).zip(b) {
        o.copy_from_slice(&[x, y, z]);
    }
}

/// [`rgb_planes_to_pixels`] with the best variant of `isa` this CPU supports.
///
/// # Panics
/// As [`rgb_planes_to_pixels`].
pub fn rgb_planes_to_pixels_isa(isa: Isa, r: &[f32], g: &[f32], b: &[f32], out: &mut [f32]) {
    check(r, g, b, out);
    match isa.intersect(Isa::detect()).level() {
        #[cfg(target_arch = "x86_64")]
        Level::Avx512 => {
            let full = r.len() / 16 * 16;
            // SAFETY: Isa::detect() reported AVX-512F; check() proved the lengths, and the
            // kernel touches the first `full` pixels only.
            unsafe { rgb_avx512(full, r.as_ptr(), g.as_ptr(), b.as_ptr(), out.as_mut_ptr()) };
            rgb_planes_to_pixels(&r[full..], &g[full..], &b[full..], &mut out[3 * full..]);
        }
        _ => rgb_planes_to_pixels(r, g, b, out),
    }
}

fn check(r: &[f32], g: &[f32], b: &[f32], out: &[f32]) {
    assert!(r.len() == g.len() && r.len() == b.len(), "rgb_planes_to_pixels: planes differ in length");
    assert_eq!(out.len(), 3 * r.len(), "rgb_planes_to_pixels: output length");
}

/// Indices of the two permutes of output vector `j` (lanes 16j..16j+16 of the 48 values of a
/// 16-pixel block): lane `l` holds pixel `p = l / 3`, channel `c = l % 3`. The first permute
/// takes red from its first source (index `p`) and green from its second (`16 + p`); the second
/// keeps that result (index `i`) or takes blue (`16 + p`).
#[cfg(target_arch = "x86_64")]
const fn indices(j: usize) -> ([u32; 16], [u32; 16]) {
    let mut rg = [0u32; 16];
    let mut kb = [0u32; 16];
    let mut i = 0;
    while i < 16 {
        let l = 16 * j + i;
        let (p, c) = ((l / 3) as u32, l % 3);
        rg[i] = if c == 1 { 16 + p } else { p };
        kb[i] = if c == 2 { 16 + p } else { i as u32 };
        i += 1;
    }
    (rg, kb)
}

#[cfg(target_arch = "x86_64")]
const IDX: [([u32; 16], [u32; 16]); 3] = [indices(0), indices(1), indices(2)];

/// # Safety
/// The CPU supports AVX-512F; `r`, `g`, `b` are valid for `n` reads and `out` for `3n`
/// writes; `n` is a multiple of 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn rgb_avx512(n: usize, r: *const f32, g: *const f32, b: *const f32, out: *mut f32) {
    // SAFETY (whole body): each block loads pixels p0..p0 + 16 <= n of the three planes and
    // stores the 48 values from 3 * p0, inside 3n.
    unsafe {
        let idx: [(__m512i, __m512i); 3] = std::array::from_fn(|j| {
            (
                _mm512_loadu_si512(IDX[j].0.as_ptr() as *const _),
                _mm512_loadu_si512(IDX[j].1.as_ptr() as *const _),
            )
        });
        let mut p0 = 0;
        while p0 < n {
            let (rv, gv, bv) =
                (_mm512_loadu_ps(r.add(p0)), _mm512_loadu_ps(g.add(p0)), _mm512_loadu_ps(b.add(p0)));
            for (j, &(rg, kb)) in idx.iter().enumerate() {
                let t = _mm512_permutex2var_ps(rv, rg, gv);
                _mm512_storeu_ps(out.add(3 * p0 + 16 * j), _mm512_permutex2var_ps(t, kb, bv));
            }
            p0 += 16;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_variant_interleaves_every_length() {
        for n in [0usize, 1, 5, 15, 16, 17, 31, 32, 33, 48, 100, 224 * 3 + 7] {
            let planes: Vec<Vec<f32>> =
                (0..3).map(|c| (0..n).map(|p| (c * 100_000 + p) as f32 + 0.5).collect()).collect();
            let mut want = vec![f32::NAN; 3 * n];
            rgb_planes_to_pixels(&planes[0], &planes[1], &planes[2], &mut want);
            for (p, px) in want.chunks(3).enumerate() {
                assert_eq!(px, [p as f32 + 0.5, (100_000 + p) as f32 + 0.5, (200_000 + p) as f32 + 0.5]);
            }
            for isa in [Isa::Scalar, Isa::Wide, Isa::Avx2, Isa::Avx512] {
                let mut got = vec![f32::NAN; 3 * n];
                rgb_planes_to_pixels_isa(isa, &planes[0], &planes[1], &planes[2], &mut got);
                assert!(got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "{isa:?} n={n}");
            }
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 64, ..Default::default() })]
        /// Any bits (NaN payloads, signed zeros, subnormals) come through unchanged.
        #[test]
        fn avx512_matches_the_reference(bits in proptest::collection::vec(proptest::prelude::any::<u32>(), 0..3000)) {
            let n = bits.len() / 3;
            let v: Vec<f32> = bits.iter().map(|&x| f32::from_bits(x)).collect();
            let (r, rest) = v[..3 * n].split_at(n);
            let (g, b) = rest.split_at(n);
            let mut want = vec![0.0f32; 3 * n];
            rgb_planes_to_pixels(r, g, b, &mut want);
            let mut got = vec![1.0f32; 3 * n];
            rgb_planes_to_pixels_isa(Isa::Avx512, r, g, b, &mut got);
            proptest::prop_assert!(got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()));
        }
    }
}
