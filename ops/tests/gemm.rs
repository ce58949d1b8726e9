//! Every GEMM variant against the scalar reference, on shapes drawn around the tiles.

mod common;

use common::{
    act_rounding, act_slope, act_tolerance, assert_detection_matches_cpu, assert_ran_all_supported, close,
    tolerance, Rng,
};
use proptest::prelude::*;
use stairnet_ops::f32::act::apply_inplace_isa;
use stairnet_ops::f32::gemm::{gemm, scalar, Epilogue, GemmSplit, PackedB, VARIANTS};
use stairnet_ops::{Activation, Isa};

/// One drawn problem.
#[derive(Clone, Debug)]
struct Case {
    m: usize,
    k: usize,
    n: usize,
    /// Extra row stride of A, C and the residual beyond k / n.
    pad_a: usize,
    pad_c: usize,
    bias: bool,
    residual: bool,
    act: Activation,
    /// The per-column multiplier.
    scale: bool,
    seed: u64,
}

struct Data {
    a: Vec<f32>,
    b: Vec<f32>,
    bias: Vec<f32>,
    res: Vec<f32>,
    scale: Vec<f32>,
    lda: usize,
    ldc: usize,
}

fn data(c: &Case) -> Data {
    let mut rng = Rng::new(c.seed);
    let lda = c.k + c.pad_a;
    let ldc = c.n + c.pad_c;
    Data {
        a: rng.values(c.m * lda),
        b: rng.values(c.k * c.n),
        bias: rng.values(c.n),
        res: rng.values(c.m * ldc),
        scale: rng.values(c.n),
        lda,
        ldc,
    }
}

fn epi<'a>(c: &Case, d: &'a Data) -> Epilogue<'a> {
    Epilogue {
        bias: c.bias.then_some(&d.bias[..]),
        residual: c.residual.then_some((&d.res[..], d.ldc)),
        act: c.act,
        scale: c.scale.then_some(&d.scale[..]),
    }
}

/// Runs every supported variant on `c` and checks it against the reference; returns the names
/// of the variants that ran.
fn check(c: &Case) -> Result<Vec<&'static str>, String> {
    let d = data(c);
    let e = epi(c, &d);
    let reference = PackedB::pack(Isa::Scalar, c.k, c.n, &d.b);
    let mut want = vec![f32::NAN; c.m * d.ldc];
    scalar::gemm(c.m, &d.a, d.lda, &reference, &mut want, d.ldc, &e);
    // The reference's activation inputs (for the activation's tolerance).
    let mut pre = vec![f32::NAN; c.m * d.ldc];
    scalar::gemm(
        c.m,
        &d.a,
        d.lda,
        &reference,
        &mut pre,
        d.ldc,
        &Epilogue { act: Activation::None, scale: None, ..e },
    );
    let mut ran = Vec::new();
    for v in VARIANTS {
        let Some(pb) = PackedB::pack_variant(v, c.k, c.n, &d.b) else { continue };
        ran.push(v.name);
        // NaN sentinels: an element the kernel forgets to write stays NaN and fails.
        let mut got = vec![f32::NAN; c.m * d.ldc];
        gemm(c.m, &d.a, d.lda, &pb, &mut got, d.ldc, &e);
        for i in 0..c.m {
            for j in 0..d.ldc {
                let g = got[i * d.ldc + j];
                if j >= c.n {
                    if !g.is_nan() {
                        return Err(format!("{}: wrote padding column ({i}, {j}) of {c:?}", v.name));
                    }
                    continue;
                }
                let mut s: f64 = (0..c.k).map(|p| (d.a[i * d.lda + p] * d.b[p * c.n + j]).abs() as f64).sum();
                if c.bias {
                    s += d.bias[j].abs() as f64;
                }
                if c.residual {
                    s += d.res[i * d.ldc + j].abs() as f64;
                }
                let w = want[i * d.ldc + j];
                // The sum's error through the activation's slope, plus the activation's own
                // error at the level (taken at the low end of the input's error bar, where the
                // tolerances of act_tolerance are larger), times the multiplier, plus its
                // rounding.
                let t = tolerance(c.k, s);
                let x = pre[i * d.ldc + j];
                let m = if c.scale { d.scale[j].abs() as f64 } else { 1.0 };
                let at = act_tolerance(c.act, x - t as f32, c.act.apply(x))
                    + 2.0 * act_rounding(c.act, x, c.act.apply(x));
                let tol = (act_slope(c.act) * t + at) * m
                    + if c.scale { f32::EPSILON as f64 * w.abs() as f64 } else { 0.0 };
                if !close(g, w, tol) {
                    return Err(format!("{}: ({i}, {j}) got {g} want {w} tol {tol} in {c:?}", v.name));
                }
            }
        }
        // Row chunking must not change a single bit: split M at pseudo-random points.
        let mut rng = Rng::new(c.seed ^ 0x5eed);
        let mut chunked = vec![f32::NAN; c.m * d.ldc];
        let mut i0 = 0;
        while i0 < c.m {
            let rows = 1 + rng.below(c.m - i0);
            let e2 = Epilogue {
                bias: e.bias,
                residual: e.residual.map(|(r, ld)| (&r[i0 * ld..], ld)),
                act: e.act,
                scale: e.scale,
            };
            gemm(rows, &d.a[i0 * d.lda..], d.lda, &pb, &mut chunked[i0 * d.ldc..], d.ldc, &e2);
            i0 += rows;
        }
        if got.iter().zip(&chunked).any(|(x, y)| x.to_bits() != y.to_bits()) {
            return Err(format!("{}: row chunking changed the result of {c:?}", v.name));
        }
        // Cutting the product into parts run by several threads, in any order, must not
        // change a single bit either (nor write padding columns).
        for parts in [2, 3, 1 + rng.below(7)] {
            let mut split = vec![f32::NAN; c.m * d.ldc];
            {
                let job = GemmSplit::new(parts, c.m, &d.a, d.lda, &pb, &mut split, d.ldc, &e);
                let job = &job;
                std::thread::scope(|s| {
                    for t in 0..2 {
                        // Thread t runs every other part, the second thread from the end.
                        s.spawn(move || {
                            let mine: Vec<usize> = (0..job.parts()).filter(|p| p % 2 == t).collect();
                            for &p in if t == 0 {
                                mine.iter().collect::<Vec<_>>()
                            } else {
                                mine.iter().rev().collect()
                            } {
                                job.run(p);
                            }
                        });
                    }
                });
            }
            if got.iter().zip(&split).any(|(x, y)| x.to_bits() != y.to_bits()) {
                return Err(format!("{}: a split into {parts} parts changed the result of {c:?}", v.name));
            }
        }
        // The fused activation and multiplier give the bits of the clamp stage fused, then a
        // separate activation pass at the variant's level, then the multiplication.
        if !c.act.is_clamp() || c.scale {
            let mut plain = vec![f32::NAN; c.m * d.ldc];
            let e2 = Epilogue { act: c.act.clamp_stage(), scale: None, ..e };
            gemm(c.m, &d.a, d.lda, &pb, &mut plain, d.ldc, &e2);
            for row in plain.chunks_mut(d.ldc) {
                let row = &mut row[..c.n];
                if !c.act.is_clamp() {
                    apply_inplace_isa(v.isa, c.act, row);
                }
                if c.scale {
                    row.iter_mut().zip(&d.scale).for_each(|(y, s)| *y *= s);
                }
            }
            if got.iter().zip(&plain).any(|(x, y)| x.to_bits() != y.to_bits()) {
                return Err(format!(
                    "{}: the fused epilogue differs from the separate passes in {c:?}",
                    v.name
                ));
            }
        }
    }
    Ok(ran)
}

fn around_tiles() -> impl Strategy<Value = usize> {
    prop_oneof![
        Just(1usize),
        Just(2),
        Just(5),
        Just(6),
        Just(7),
        Just(8),
        Just(9),
        Just(11),
        Just(12),
        Just(13),
        Just(15),
        Just(16),
        Just(17),
        Just(23),
        Just(24),
        Just(31),
        Just(32),
        Just(33),
        Just(47),
        Just(97),
        1usize..70,
    ]
}

fn big_k() -> impl Strategy<Value = usize> {
    prop_oneof![4 => around_tiles(), 1 => Just(511usize), 1 => Just(512usize), 1 => Just(513usize), 1 => Just(1280usize)]
}

fn big_n() -> impl Strategy<Value = usize> {
    prop_oneof![4 => around_tiles(), 1 => Just(144usize), 1 => Just(160usize), 1 => Just(1280usize)]
}

fn act() -> impl Strategy<Value = Activation> {
    prop_oneof![
        3 => prop_oneof![Just(Activation::None), Just(Activation::Relu), Just(Activation::Relu6)],
        3 => (0..Activation::ALL.len()).prop_map(|i| Activation::ALL[i]),
    ]
}

fn case() -> impl Strategy<Value = Case> {
    (
        around_tiles(),
        big_k(),
        big_n(),
        0usize..3,
        0usize..3,
        any::<bool>(),
        any::<bool>(),
        act(),
        any::<bool>(),
        any::<u64>(),
    )
        .prop_filter("keep one case under ~4M MACs", |t| t.0 * t.1 * t.2 <= 4_000_000)
        .prop_map(|(m, k, n, pad_a, pad_c, bias, residual, act, scale, seed)| Case {
            m,
            k,
            n,
            pad_a,
            pad_c,
            bias,
            residual,
            act,
            scale,
            seed,
        })
}

fn all() -> Vec<(&'static str, Isa)> {
    VARIANTS.iter().map(|v| (v.name, v.isa)).collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

    #[test]
    fn gemm_variants_match_reference(c in case()) {
        let ran = check(&c).map_err(TestCaseError::fail)?;
        let want: Vec<&str> = VARIANTS.iter().filter(|v| v.is_supported()).map(|v| v.name).collect();
        prop_assert_eq!(ran, want);
    }
}

#[test]
fn gemm_all_supported_variants_exercised() {
    assert_detection_matches_cpu();
    let c = Case {
        m: 13,
        k: 17,
        n: 33,
        pad_a: 1,
        pad_c: 2,
        bias: true,
        residual: true,
        act: Activation::Relu6,
        scale: false,
        seed: 7,
    };
    let ran = check(&c).unwrap();
    eprintln!("gemm variants exercised on this host ({:?}): {ran:?}", Isa::detect());
    assert_ran_all_supported(&ran, &all());
}

#[test]
fn gemm_k_zero_writes_bias_and_residual() {
    for n in [1, 16, 17, 33] {
        let c = Case {
            m: 3,
            k: 0,
            n,
            pad_a: 0,
            pad_c: 0,
            bias: true,
            residual: true,
            act: Activation::None,
            scale: false,
            seed: 3,
        };
        check(&c).unwrap();
    }
}

#[test]
fn gemm_mobilenet_shapes() {
    // 256 / 257 rows straddle the switch between the panel-outer and row-tile-outer loop orders
    // of the SIMD driver; k = 520 splits K into two blocks.
    for (m, k, n) in [
        (97, 24, 144),
        (97, 144, 24),
        (49, 160, 960),
        (49, 960, 160),
        (49, 320, 1280),
        (101, 16, 96),
        (256, 520, 40),
        (257, 520, 40),
        (448, 16, 96),
    ] {
        let c = Case {
            m,
            k,
            n,
            pad_a: 0,
            pad_c: 0,
            bias: true,
            residual: n == 24,
            act: Activation::Relu6,
            scale: false,
            seed: 11,
        };
        check(&c).unwrap();
        // MobileViT's SiLU layers, every other activation, the multiplier.
        for act in Activation::ALL {
            check(&Case { act, ..c.clone() }).unwrap();
        }
        check(&Case { act: Activation::HardSwish, scale: true, ..c }).unwrap();
    }
}

#[test]
fn gemm_nan_and_inf_propagate() {
    // NaN in A must reach C through every activation, and +inf must keep its sign.
    let k = 5;
    let n = 17;
    let mut a = vec![1.0f32; 2 * k];
    a[1] = f32::NAN;
    a[k + 2] = f32::INFINITY;
    let b = vec![0.5f32; k * n];
    for v in VARIANTS.iter().filter(|v| v.is_supported()) {
        for act in Activation::ALL {
            let pb = PackedB::pack_variant(v, k, n, &b).unwrap();
            let mut c = vec![0.0; 2 * n];
            gemm(2, &a, k, &pb, &mut c, n, &Epilogue { bias: None, residual: None, act, scale: None });
            assert!(c[..n].iter().all(|x| x.is_nan()), "{} {act:?}", v.name);
            // +inf through each activation as the reference maps it (hard-swish: inf * 6 / 6).
            let want = act.apply(f32::INFINITY);
            assert!(c[n..].iter().all(|&x| x == want), "{} {act:?}: {:?}", v.name, &c[n..n + 1]);
        }
    }
}

#[test]
fn gemm_accumulate_continues_the_chain_and_reads_overlapping_rows() {
    use stairnet_ops::f32::gemm::gemm_accumulate;
    // A 3x3 convolution's view of its input rows: lda = cin < k = 3 * cin. Splitting k into
    // three calls (the epilogue on the last) must give the bits of one call.
    let (m, cin, n) = (13, 7, 37);
    let k = 3 * cin;
    let mut rng = Rng::new(99);
    let row = rng.values((m + 2) * cin);
    let a: Vec<f32> = (0..m).flat_map(|i| row[i * cin..i * cin + k].to_vec()).collect();
    let b = rng.values(k * n);
    let bias = rng.values(n);
    let epi = Epilogue { bias: Some(&bias), residual: None, act: Activation::Relu6, scale: None };
    for v in VARIANTS.iter().filter(|v| v.is_supported()) {
        let whole = PackedB::pack_variant(v, k, n, &b).unwrap();
        let mut want = vec![0.0; m * n];
        gemm(m, &a, k, &whole, &mut want, n, &epi);
        let mut got = vec![f32::NAN; m * n];
        for part in 0..3 {
            let bp = PackedB::pack_variant(v, cin, n, &b[part * cin * n..(part + 1) * cin * n]).unwrap();
            let ap = &row[part * cin..];
            let e = if part == 2 { epi } else { Epilogue::none() };
            if part == 0 {
                gemm(m, ap, cin, &bp, &mut got, n, &e);
            } else {
                gemm_accumulate(m, ap, cin, &bp, &mut got, n, &e);
            }
        }
        assert!(got.iter().zip(&want).all(|(x, y)| x.to_bits() == y.to_bits()), "{}", v.name);
    }
}

#[test]
fn gemm_variant_mismatch_is_typed() {
    use stairnet_ops::f32::gemm::gemm_variant;
    let b = PackedB::pack(Isa::Scalar, 2, 2, &[1.0; 4]);
    let other = VARIANTS.iter().find(|v| v.isa != Isa::Scalar).unwrap();
    let mut c = [0.0; 2];
    let err = gemm_variant(other, 1, &[1.0, 1.0], 2, &b, &mut c, 2, &Epilogue::none()).unwrap_err();
    assert_eq!(err.found, "f32_gemm_1x1_scalar");
}

#[test]
fn gemm_split_parts_run_once() {
    let b = PackedB::pack(Isa::detect(), 8, 40, &vec![1.0; 8 * 40]);
    let a = vec![1.0f32; 5 * 8];
    let mut c = vec![0.0f32; 5 * 40];
    {
        let job = GemmSplit::new(2, 5, &a, 8, &b, &mut c, 40, &Epilogue::none());
        job.run(1);
        let twice = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job.run(1)));
        assert!(twice.is_err(), "a part ran twice");
        let outside = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job.run(2)));
        assert!(outside.is_err(), "part 2 of 2 ran");
        job.run(0);
    }
    assert!(c.iter().all(|&x| x == 8.0));
}
