//! Every convolution variant against the scalar reference: output-channel counts around the
//! blocks, the 3-channel stem, grouped convolutions, all padding edges and strides, and the
//! im2col + GEMM path at MobileViT channel counts (`cin` 48..160).
//!
//! Tolerance: every variant sums the in-bounds taps in the reference's `(ky, kx, ci)` order
//! (fused or not; the im2col path adds exact `0 * w` terms for padding taps), so the usual
//! [`tolerance`] bound for two evaluations of the same sum applies unchanged.

mod common;

use common::{
    act_rounding, act_slope, act_tolerance, assert_detection_matches_cpu, assert_ran_all_supported, close,
    tolerance, Rng,
};
use proptest::prelude::*;
use stairnet_ops::f32::act::apply_inplace_isa;
use stairnet_ops::f32::conv::{choose, conv2d, im2col, scalar, ConvShape, PackedConv, VARIANTS};
use stairnet_ops::pad::conv_out_len;
use stairnet_ops::{Activation, Isa, Pad4};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// Counts the allocations of the current thread while `COUNTING` is set on it.
struct CountingAlloc;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: forwards every call unchanged to the system allocator; the counter only touches
// const-initialised thread-locals (no allocation, `try_with` during thread teardown).
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = COUNTING.try_with(|c| {
            if c.get() {
                let _ = COUNT.try_with(|n| n.set(n.get() + 1));
            }
        });
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

#[derive(Clone, Debug)]
struct Case {
    s: ConvShape,
    rows: (usize, usize),
    act: Activation,
    seed: u64,
}

fn check(c: &Case) -> Result<Vec<&'static str>, String> {
    let s = &c.s;
    let cin_g = s.cin / s.groups;
    let cout_g = s.cout / s.groups;
    let mut rng = Rng::new(c.seed);
    let input = rng.values(s.h * s.w * s.cin);
    let wt = rng.values(s.cout * cin_g * s.kh * s.kw);
    let bias = rng.values(s.cout);
    let rows = c.rows.0..c.rows.1;
    let len = rows.len() * s.ow * s.cout;
    let reference = PackedConv::pack(Isa::Scalar, s.cout, cin_g, s.kh, s.kw, &wt);
    let mut want = vec![f32::NAN; len];
    scalar::conv2d(s, &input, &reference, &bias, c.act, &mut want, rows.clone());
    // The reference's activation inputs (for the activation's tolerance).
    let mut pre = vec![f32::NAN; len];
    scalar::conv2d(s, &input, &reference, &bias, Activation::None, &mut pre, rows.clone());
    // Tolerance of every output element (the same for all variants): the sum's through the
    // activation's slope, plus the activation's own (at the low end of the input's error bar).
    let mut tols = Vec::with_capacity(len);
    for oy in rows.clone() {
        for ox in 0..s.ow {
            for co in 0..s.cout {
                let g = co / cout_g;
                let mut abs = bias[co].abs() as f64;
                let mut terms = 0;
                for ky in 0..s.kh {
                    for kx in 0..s.kw {
                        let iy = (oy * s.sh + ky) as isize - s.pad.top as isize;
                        let ix = (ox * s.sw + kx) as isize - s.pad.left as isize;
                        if iy < 0 || ix < 0 || iy as usize >= s.h || ix as usize >= s.w {
                            continue;
                        }
                        for ci in 0..cin_g {
                            let x = input[(iy as usize * s.w + ix as usize) * s.cin + g * cin_g + ci];
                            let wv = wt[((co * cin_g + ci) * s.kh + ky) * s.kw + kx];
                            abs += (x * wv).abs() as f64;
                            terms += 1;
                        }
                    }
                }
                let t = tolerance(terms, abs);
                let x = pre[tols.len()];
                let y = c.act.apply(x);
                tols.push(
                    act_slope(c.act) * t
                        + act_tolerance(c.act, x - t as f32, y)
                        + 2.0 * act_rounding(c.act, x, y),
                );
            }
        }
    }
    let mut ran = Vec::new();
    for v in VARIANTS {
        let Some(pw) = PackedConv::pack_variant(v, s.cout, cin_g, s.kh, s.kw, &wt) else { continue };
        ran.push(v.name);
        let mut got = vec![f32::NAN; len + 5];
        conv2d(s, &input, &pw, &bias, c.act, &mut got, rows.clone());
        if got[len..].iter().any(|x| !x.is_nan()) {
            return Err(format!("{}: wrote past the requested rows in {c:?}", v.name));
        }
        for (ri, oy) in rows.clone().enumerate() {
            for ox in 0..s.ow {
                for co in 0..s.cout {
                    let i = (ri * s.ow + ox) * s.cout + co;
                    let tol = tols[i];
                    if !close(got[i], want[i], tol) {
                        return Err(format!(
                            "{}: (oy {oy}, ox {ox}, co {co}) got {} want {} tol {tol} in {c:?}",
                            v.name, got[i], want[i]
                        ));
                    }
                }
            }
        }
        let mut chunked = vec![f32::NAN; len];
        let mut r0 = rows.start;
        while r0 < rows.end {
            let r1 = r0 + 1 + rng.below(rows.end - r0);
            let at = (r0 - rows.start) * s.ow * s.cout;
            conv2d(s, &input, &pw, &bias, c.act, &mut chunked[at..], r0..r1);
            r0 = r1;
        }
        if got[..len].iter().zip(&chunked).any(|(x, y)| x.to_bits() != y.to_bits()) {
            return Err(format!("{}: row chunking changed the result of {c:?}", v.name));
        }
        // A non-clamp activation gives the bits of the clamp stage, then the activation pass of
        // the level the weights were packed for (fused in the im2col GEMM or not).
        if !c.act.is_clamp() {
            let mut plain = vec![f32::NAN; len];
            conv2d(s, &input, &pw, &bias, Activation::None, &mut plain, rows.clone());
            apply_inplace_isa(v.isa, c.act, &mut plain);
            if got[..len].iter().zip(&plain).any(|(x, y)| x.to_bits() != y.to_bits()) {
                return Err(format!("{}: the activation differs from its separate pass in {c:?}", v.name));
            }
        }
    }
    Ok(ran)
}

fn act() -> impl Strategy<Value = Activation> {
    prop_oneof![
        3 => prop_oneof![Just(Activation::None), Just(Activation::Relu), Just(Activation::Relu6)],
        2 => (0..Activation::ALL.len()).prop_map(|i| Activation::ALL[i]),
    ]
}

fn case() -> impl Strategy<Value = Case> {
    let cout = prop_oneof![
        Just(1usize),
        Just(7),
        Just(8),
        Just(15),
        Just(16),
        Just(17),
        Just(31),
        Just(32),
        Just(33),
        1usize..50
    ];
    let cin = prop_oneof![Just(1usize), Just(2), Just(3), Just(3), Just(4), Just(5), Just(8), Just(17)];
    let kernel =
        prop_oneof![3 => Just((3usize, 3usize)), 1 => Just((1, 1)), 1 => Just((5, 5)), 1 => Just((2, 3))];
    let groups = prop_oneof![4 => Just(1usize), 1 => Just(2), 1 => Just(3)];
    (
        cout,
        cin,
        groups,
        kernel,
        1usize..15,
        1usize..15,
        1usize..3,
        1usize..3,
        (0usize..3, 0usize..3, 0usize..3, 0usize..3),
    )
        .prop_filter_map("shape", |(cout, cin, groups, (kh, kw), h, w, sh, sw, (t, b, l, r))| {
            let (cin, cout) = (cin * groups, cout * groups);
            let pad =
                Pad4 { top: t.min(kh - 1), bottom: b.min(kh - 1), left: l.min(kw - 1), right: r.min(kw - 1) };
            let oh = conv_out_len(h, kh, sh, pad.top, pad.bottom)?;
            let ow = conv_out_len(w, kw, sw, pad.left, pad.right)?;
            Some(ConvShape { h, w, cin, cout, groups, kh, kw, sh, sw, pad, oh, ow })
        })
        .prop_flat_map(|s| {
            let oh = s.oh;
            (Just(s), (0..oh).prop_flat_map(move |r0| (Just(r0), r0 + 1..=oh)), act(), any::<u64>())
        })
        .prop_map(|(s, rows, act, seed)| Case { s, rows, act, seed })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

    #[test]
    fn conv_variants_match_reference(c in case()) {
        let ran = check(&c).map_err(TestCaseError::fail)?;
        let want: Vec<&str> = VARIANTS.iter().filter(|v| v.is_supported()).map(|v| v.name).collect();
        prop_assert_eq!(ran, want);
    }
}

fn stem(h: usize, pad: Pad4) -> ConvShape {
    let oh = conv_out_len(h, 3, 2, pad.top, pad.bottom).unwrap();
    let ow = conv_out_len(h, 3, 2, pad.left, pad.right).unwrap();
    ConvShape { h, w: h, cin: 3, cout: 32, groups: 1, kh: 3, kw: 3, sh: 2, sw: 2, pad, oh, ow }
}

#[test]
fn conv_all_supported_variants_exercised() {
    assert_detection_matches_cpu();
    let c = Case { s: stem(17, Pad4::same(1)), rows: (2, 9), act: Activation::Relu6, seed: 9 };
    let ran = check(&c).unwrap();
    eprintln!("conv variants exercised on this host ({:?}): {ran:?}", Isa::detect());
    let all: Vec<_> = VARIANTS.iter().map(|v| (v.name, v.isa)).collect();
    assert_ran_all_supported(&ran, &all);
}

#[test]
fn conv_stem_shapes() {
    // PyTorch (pad 1) and TF SAME (pad 0 / 1) stems on even and odd inputs.
    for (h, pad) in
        [(32, Pad4::same(1)), (32, Pad4 { top: 0, bottom: 1, left: 0, right: 1 }), (33, Pad4::same(1))]
    {
        let s = stem(h, pad);
        check(&Case { s, rows: (0, s.oh), act: Activation::Relu6, seed: h as u64 }).unwrap();
    }
}

/// Dense (`groups == 1`) shapes at MobileViT channel counts, where [`PackedConv::pack`] takes
/// the im2col + GEMM path: `cin` 48..160, mostly 3x3, strides 1 and 2, maps down to 1x1.
fn im2col_case() -> impl Strategy<Value = Case> {
    let cout = prop_oneof![
        Just(1usize),
        Just(16),
        Just(17),
        Just(31),
        Just(32),
        Just(33),
        Just(48),
        Just(64),
        Just(80),
        1usize..100
    ];
    let cin = prop_oneof![Just(48usize), Just(64), Just(80), Just(96), Just(160), 48usize..=160];
    let kernel = prop_oneof![4 => Just((3usize, 3usize)), 1 => Just((1, 1)), 1 => Just((2, 3))];
    (
        cout,
        cin,
        kernel,
        1usize..12,
        1usize..12,
        1usize..3,
        1usize..3,
        (0usize..3, 0usize..3, 0usize..3, 0usize..3),
    )
        .prop_filter_map("shape", |(cout, cin, (kh, kw), h, w, sh, sw, (t, b, l, r))| {
            let pad =
                Pad4 { top: t.min(kh - 1), bottom: b.min(kh - 1), left: l.min(kw - 1), right: r.min(kw - 1) };
            let oh = conv_out_len(h, kh, sh, pad.top, pad.bottom)?;
            let ow = conv_out_len(w, kw, sw, pad.left, pad.right)?;
            Some(ConvShape { h, w, cin, cout, groups: 1, kh, kw, sh, sw, pad, oh, ow })
        })
        .prop_flat_map(|s| {
            let oh = s.oh;
            (Just(s), (0..oh).prop_flat_map(move |r0| (Just(r0), r0 + 1..=oh)), act(), any::<u64>())
        })
        .prop_map(|(s, rows, act, seed)| Case { s, rows, act, seed })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn conv_im2col_shapes_match_reference(c in im2col_case()) {
        let ran = check(&c).map_err(TestCaseError::fail)?;
        let want: Vec<&str> = VARIANTS.iter().filter(|v| v.is_supported()).map(|v| v.name).collect();
        prop_assert_eq!(ran, want);
    }
}

fn same3x3(h: usize, w: usize, cin: usize, cout: usize, stride: usize) -> ConvShape {
    let pad = Pad4::same(1);
    let oh = conv_out_len(h, 3, stride, 1, 1).unwrap();
    let ow = conv_out_len(w, 3, stride, 1, 1).unwrap();
    ConvShape { h, w, cin, cout, groups: 1, kh: 3, kw: 3, sh: stride, sw: stride, pad, oh, ow }
}

#[test]
fn conv_im2col_several_bands() {
    // One output row of im2col is ow * 9 * cin values; at these sizes a band
    // (im2col::BAND_VALUES values) holds 2-5 rows, so every call runs several bands.
    for (h, w, cin, cout, stride) in [(37, 29, 96, 80, 1), (23, 41, 160, 48, 2), (32, 32, 48, 48, 1)] {
        let s = same3x3(h, w, cin, cout, stride);
        assert!(im2col::BAND_VALUES / (s.ow * 9 * cin) < s.oh);
        check(&Case { s, rows: (0, s.oh), act: Activation::Relu6, seed: (h * w) as u64 }).unwrap();
        check(&Case { s, rows: (1, s.oh - 1), act: Activation::None, seed: cin as u64 }).unwrap();
        // MobileViT's SiLU 3x3 layers (im2col with the activation in the GEMM epilogue).
        check(&Case { s, rows: (0, s.oh), act: Activation::Silu, seed: cin as u64 }).unwrap();
    }
}

#[test]
fn conv_pack_rule() {
    let name = |isa, cout, k| choose(isa, cout, k).name;
    // The 3-channel stems stay on the direct kernels (3 -> 16 on the AVX2 one under AVX-512).
    assert_eq!(name(Isa::Avx512, 32, 27), "f32_conv_4px32c_avx512");
    assert_eq!(name(Isa::Avx512, 16, 27), "f32_conv_4px16c_avx2");
    assert_eq!(name(Isa::Avx2, 32, 27), "f32_conv_4px16c_avx2");
    assert_eq!(name(Isa::Scalar, 48, 432), "f32_conv_1x1c_scalar");
    // Full 32-channel blocks at small k stay direct; half-empty blocks go to the GEMM.
    assert_eq!(name(Isa::Avx512, 64, 72), "f32_conv_4px32c_avx512");
    assert_eq!(name(Isa::Avx512, 48, 72), "f32_conv_im2col_12x32_avx512");
    assert_eq!(name(Isa::Avx512, 16, 72), "f32_conv_4px16c_avx2");
    assert_eq!(name(Isa::Avx2, 48, 72), "f32_conv_4px16c_avx2");
    // MobileViT conv_kxk / conv_fusion.
    for (cin, cout) in [(48, 48), (64, 64), (80, 80), (96, 48), (128, 64), (160, 80)] {
        assert_eq!(name(Isa::Avx512, cout, 9 * cin), "f32_conv_im2col_12x32_avx512");
        assert_eq!(name(Isa::Avx2, cout, 9 * cin), "f32_conv_im2col_6x16_avx2");
        assert_eq!(name(Isa::Wide, cout, 9 * cin), "f32_conv_im2col_6x8_wide");
    }
    assert_eq!(name(Isa::Wide, 32, 27), "f32_conv_im2col_6x8_wide");
    // `pack` applies the rule under the CPU's ISA.
    let w = vec![0.5; 48 * 48 * 9];
    let p = PackedConv::pack(Isa::Avx512, 48, 48, 3, 3, &w);
    assert_eq!(p.variant().name, choose(Isa::detect().intersect(Isa::Avx512), 48, 432).name);
    assert_eq!(p.variant().is_im2col(), Isa::detect() >= Isa::Wide);
}

#[test]
fn conv_im2col_steady_state_does_not_allocate() {
    for isa in [Isa::Wide, Isa::Avx2, Isa::Avx512] {
        if !isa.is_supported() {
            continue;
        }
        // Two layers of different sizes on this thread, as in a model run.
        let layers = [same3x3(32, 32, 48, 48, 1), same3x3(8, 8, 160, 80, 1)];
        let packed: Vec<_> = layers
            .iter()
            .map(|s| PackedConv::pack(isa, s.cout, s.cin, 3, 3, &vec![0.25; s.cout * s.cin * 9]))
            .collect();
        let inputs: Vec<_> = layers.iter().map(|s| vec![1.0f32; s.h * s.w * s.cin]).collect();
        let mut outs: Vec<_> = layers.iter().map(|s| vec![0.0f32; s.oh * s.ow * s.cout]).collect();
        let bias = vec![0.0f32; 80];
        let mut run_all = || {
            for (((s, p), x), o) in layers.iter().zip(&packed).zip(&inputs).zip(&mut outs) {
                assert!(p.variant().is_im2col());
                conv2d(s, x, p, &bias, Activation::None, o, 0..s.oh);
            }
        };
        run_all();
        COUNT.with(|n| n.set(0));
        COUNTING.with(|c| c.set(true));
        for _ in 0..3 {
            run_all();
        }
        COUNTING.with(|c| c.set(false));
        assert_eq!(COUNT.with(|n| n.get()), 0, "{isa:?}: im2col allocated in steady state");
        // Interior pixel of layer 0: 9 taps * 48 channels * 1.0 * 0.25.
        assert_eq!(outs[0][(5 * 32 + 5) * 48], 108.0);
    }
}
