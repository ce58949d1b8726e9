//! Every int8 GEMM variant against the scalar reference, bit for bit, on shapes drawn around the
//! tiles; requantisation corner cases; the int32 overflow bound at the largest StairNet K.

mod common;

use common::{assert_detection_matches_cpu, Rng};
use proptest::prelude::*;
use stairnet_ops::quant::gemm::{
    qgemm, qgemm_f32, variant_by_name, HybridEpilogue, PackedQB, QAdd, QEpilogue, VARIANTS,
};
use stairnet_ops::quant::requant::mbqm;
use stairnet_ops::quant::{AddParams, QuantParams, Requant, Rounding};
use stairnet_ops::{Activation, Isa};

/// Sentinel for output elements a kernel must not write (padding columns of C).
const SENTINEL_I8: i8 = 0x5a;

/// One drawn problem.
#[derive(Clone, Debug)]
struct Case {
    m: usize,
    k: usize,
    n: usize,
    /// Extra row stride of A, C and the residual beyond k / n.
    pad_a: usize,
    pad_c: usize,
    zp_in: i32,
    per_channel: bool,
    rounding: Rounding,
    add: bool,
    seed: u64,
}

/// A random int8 with extra weight on the extremes.
fn i8v(rng: &mut Rng) -> i8 {
    match rng.next_u64() % 8 {
        0 => -128,
        1 => 127,
        _ => rng.next_u64() as i8,
    }
}

/// A random weight: mostly `[-127, 127]` (TFLite's symmetric range), sometimes -128.
fn wv(rng: &mut Rng) -> i8 {
    match rng.next_u64() % 16 {
        0 => -128,
        1 => 127,
        2 => -127,
        _ => rng.next_u64() as i8,
    }
}

/// Log-uniform real multiplier in [1e-6, 4].
fn real_multiplier(rng: &mut Rng) -> f64 {
    let u = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    (1e-6f64.ln() + u * (4.0f64.ln() - 1e-6f64.ln())).exp()
}

/// Random quantization parameters of an int8 tensor (scale in [1e-3, 1]).
fn qparams(rng: &mut Rng, zp: Option<i32>) -> QuantParams {
    let u = (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
    let scale = (1e-3f32.ln() + u * (1.0f32.ln() - 1e-3f32.ln())).exp();
    QuantParams { scale, zero_point: zp.unwrap_or(rng.next_u64() as i8 as i32) }
}

/// A random clamp range inside [-128, 127] (often the full range).
fn clamp_range(rng: &mut Rng) -> (i32, i32) {
    if rng.next_u64().is_multiple_of(2) {
        return (-128, 127);
    }
    let a = rng.next_u64() as i8 as i32;
    let b = rng.next_u64() as i8 as i32;
    (a.min(b), a.max(b))
}

struct Data {
    a: Vec<i8>,
    w: Vec<i8>,
    bias: Vec<i32>,
    res: Vec<i8>,
    requant: Requant,
    add: AddParams,
    lda: usize,
    ldc: usize,
}

/// Length of a buffer of `m` rows of `cols` at stride `ld`: the last row ends at the slice end.
fn rows_len(m: usize, ld: usize, cols: usize) -> usize {
    if m == 0 {
        0
    } else {
        (m - 1) * ld + cols
    }
}

fn data(c: &Case) -> Data {
    let mut rng = Rng::new(c.seed);
    let lda = c.k + c.pad_a;
    let ldc = c.n + c.pad_c;
    let a = (0..rows_len(c.m, lda, c.k)).map(|_| i8v(&mut rng)).collect();
    let w = (0..c.n * c.k).map(|_| wv(&mut rng)).collect();
    let bias = (0..c.n).map(|_| (rng.next_u64() as i32) >> (8 + rng.below(20))).collect();
    let res = (0..rows_len(c.m, ldc, c.n)).map(|_| i8v(&mut rng)).collect();
    let channels = if c.per_channel { c.n.max(1) } else { 1 };
    let real: Vec<f64> = (0..channels).map(|_| real_multiplier(&mut rng)).collect();
    let (lo, hi) = clamp_range(&mut rng);
    let zp_out = rng.next_u64() as i8 as i32;
    let requant = Requant::new(&real, zp_out, lo, hi, c.rounding);
    let (alo, ahi) = clamp_range(&mut rng);
    let qa = qparams(&mut rng, Some(zp_out));
    let qb = qparams(&mut rng, None);
    let qo = qparams(&mut rng, None);
    let add = AddParams::new(qa, qb, qo, 20, alo, ahi, c.rounding);
    Data { a, w, bias, res, requant, add, lda, ldc }
}

fn epilogue<'a>(c: &Case, d: &'a Data) -> QEpilogue<'a> {
    QEpilogue {
        bias: &d.bias,
        zp_in: c.zp_in,
        requant: &d.requant,
        add: c.add.then_some(QAdd { residual: &d.res, ld: d.ldc, params: &d.add }),
    }
}

/// Runs `qgemm` for `b` into a fresh sentinel-filled C, whole and split into row chunks at
/// pseudo-random points; checks that padding columns stay untouched and that chunking changes
/// nothing; returns C.
fn run_q8(c: &Case, d: &Data, b: &PackedQB) -> Result<Vec<i8>, String> {
    let ep = epilogue(c, d);
    let len = rows_len(c.m, d.ldc, c.n);
    let mut got = vec![SENTINEL_I8; len];
    qgemm(c.m, &d.a, d.lda, b, &mut got, d.ldc, &ep);
    for (idx, &g) in got.iter().enumerate() {
        if idx % d.ldc >= c.n && g != SENTINEL_I8 {
            return Err(format!("{}: wrote padding element {idx} of {c:?}", b.variant().name));
        }
    }
    let mut rng = Rng::new(c.seed ^ 0x5eed);
    let mut chunked = vec![SENTINEL_I8; len];
    let mut i0 = 0;
    while i0 < c.m {
        let rows = 1 + rng.below(c.m - i0);
        let add = ep.add.map(|a| QAdd { residual: &a.residual[i0 * a.ld..], ..a });
        let e2 = QEpilogue { add, ..ep };
        let alen = rows_len(rows, d.lda, c.k);
        let clen = rows_len(rows, d.ldc, c.n);
        let a = &d.a[i0 * d.lda..i0 * d.lda + alen];
        qgemm(rows, a, d.lda, b, &mut chunked[i0 * d.ldc..i0 * d.ldc + clen], d.ldc, &e2);
        i0 += rows;
    }
    if chunked != got {
        return Err(format!("{}: row chunking changed the result of {c:?}", b.variant().name));
    }
    Ok(got)
}

/// Runs every supported variant on `c` and compares with the reference; returns the names of
/// the variants that ran.
fn check(c: &Case) -> Result<Vec<&'static str>, String> {
    let d = data(c);
    let reference = PackedQB::pack_variant(&VARIANTS[0], c.n, c.k, &d.w).unwrap();
    let want = run_q8(c, &d, &reference)?;
    // The reference against the formula itself: i64 sums, Requant::apply, AddParams::apply.
    for i in 0..c.m {
        for j in 0..c.n {
            let dot: i64 = (0..c.k)
                .map(|p| (d.a[i * d.lda + p] as i64 - c.zp_in as i64) * d.w[j * c.k + p] as i64)
                .sum();
            let acc = i32::try_from(dot + d.bias[j] as i64).expect("no int32 overflow in drawn cases");
            let mut y = d.requant.apply(acc, j);
            if c.add {
                y = d.add.apply(y, d.res[i * d.ldc + j] as i32);
            }
            if want[i * d.ldc + j] as i32 != y {
                return Err(format!("reference: C[{i}][{j}] = {} want {y} in {c:?}", want[i * d.ldc + j]));
            }
        }
    }
    let mut ran = Vec::new();
    for v in VARIANTS {
        let Some(pb) = PackedQB::pack_variant(v, c.n, c.k, &d.w) else { continue };
        ran.push(v.name);
        let got = run_q8(c, &d, &pb)?;
        if let Some(idx) = (0..got.len()).find(|&i| got[i] != want[i]) {
            return Err(format!(
                "{}: C[{}][{}] = {} want {} in {c:?}",
                v.name,
                idx / d.ldc,
                idx % d.ldc,
                got[idx],
                want[idx]
            ));
        }
    }
    Ok(ran)
}

/// One drawn float-epilogue problem.
#[derive(Clone, Debug)]
struct HCase {
    m: usize,
    k: usize,
    n: usize,
    pad_c: usize,
    a_zp: i32,
    residual: bool,
    act: Activation,
    seed: u64,
}

fn check_f32(c: &HCase) -> Result<Vec<&'static str>, String> {
    let mut rng = Rng::new(c.seed);
    let ldc = c.n + c.pad_c;
    let a: Vec<i8> = (0..c.m * c.k).map(|_| i8v(&mut rng)).collect();
    let w: Vec<i8> = (0..c.n * c.k).map(|_| wv(&mut rng)).collect();
    let w_scale: Vec<f32> = (0..c.n).map(|_| rng.unit().abs() * 0.05 + 1e-4).collect();
    let bias = rng.values(c.n);
    let res = rng.values(rows_len(c.m, ldc, c.n));
    let a_scale = rng.unit().abs() * 0.1 + 1e-3;
    let ep = HybridEpilogue {
        a_scale,
        a_zp: c.a_zp,
        w_scale: &w_scale,
        bias: &bias,
        residual: c.residual.then_some((&res[..], ldc)),
        act: c.act,
    };
    let run = |b: &PackedQB| {
        let mut out = vec![f32::NAN; rows_len(c.m, ldc, c.n)];
        qgemm_f32(c.m, &a, c.k, b, &mut out, ldc, &ep);
        out
    };
    let want = run(&PackedQB::pack_variant(&VARIANTS[0], c.n, c.k, &w).unwrap());
    let mut ran = Vec::new();
    for v in VARIANTS {
        let Some(pb) = PackedQB::pack_variant(v, c.n, c.k, &w) else { continue };
        ran.push(v.name);
        let got = run(&pb);
        for (idx, (g, w)) in got.iter().zip(&want).enumerate() {
            let pad = idx % ldc >= c.n;
            if (pad && !g.is_nan()) || (!pad && g.to_bits() != w.to_bits()) {
                return Err(format!("{}: c[{idx}] = {g} want {w} in {c:?}", v.name));
            }
        }
    }
    Ok(ran)
}

fn small_m() -> impl Strategy<Value = usize> {
    prop_oneof![
        3 => 1usize..=14,
        1 => prop_oneof![Just(23usize), Just(24), Just(25), Just(49), Just(95), Just(96), Just(97), Just(200)],
    ]
}

fn any_k() -> impl Strategy<Value = usize> {
    prop_oneof![
        3 => 1usize..=5,
        3 => 6usize..=70,
        1 => prop_oneof![Just(127usize), Just(128), Just(129), Just(144), Just(575), Just(1280)],
    ]
}

fn any_n() -> impl Strategy<Value = usize> {
    prop_oneof![
        4 => 1usize..=40,
        1 => prop_oneof![Just(47usize), Just(48), Just(63), Just(64), Just(65), Just(96), Just(144), Just(160)],
    ]
}

fn rounding() -> impl Strategy<Value = Rounding> {
    prop_oneof![Just(Rounding::Double), Just(Rounding::Single)]
}

fn zp() -> impl Strategy<Value = i32> {
    prop_oneof![Just(-128i32), Just(127), Just(0), -128i32..=127]
}

fn act() -> impl Strategy<Value = Activation> {
    prop_oneof![Just(Activation::None), Just(Activation::Relu), Just(Activation::Relu6)]
}

fn case() -> impl Strategy<Value = Case> {
    (
        small_m(),
        any_k(),
        any_n(),
        0usize..3,
        0usize..3,
        zp(),
        any::<bool>(),
        rounding(),
        any::<bool>(),
        any::<u64>(),
    )
        .prop_filter("keep one case under ~3M MACs", |t| t.0 * t.1 * t.2 <= 3_000_000)
        .prop_map(|(m, k, n, pad_a, pad_c, zp_in, per_channel, rounding, add, seed)| Case {
            m,
            k,
            n,
            pad_a,
            pad_c,
            zp_in,
            per_channel,
            rounding,
            add,
            seed,
        })
}

fn hcase() -> impl Strategy<Value = HCase> {
    (
        small_m(),
        any_k(),
        any_n(),
        0usize..3,
        prop_oneof![Just(0i32), zp()],
        any::<bool>(),
        act(),
        any::<u64>(),
    )
        .prop_filter("keep one case under ~3M MACs", |t| t.0 * t.1 * t.2 <= 3_000_000)
        .prop_map(|(m, k, n, pad_c, a_zp, residual, act, seed)| HCase {
            m,
            k,
            n,
            pad_c,
            a_zp,
            residual,
            act,
            seed,
        })
}

fn supported() -> Vec<&'static str> {
    VARIANTS.iter().filter(|v| v.is_supported()).map(|v| v.name).collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 160, ..ProptestConfig::default() })]

    #[test]
    fn qgemm_variants_match_reference(c in case()) {
        let ran = check(&c).map_err(TestCaseError::fail)?;
        prop_assert_eq!(ran, supported());
    }

    #[test]
    fn qgemm_f32_variants_match_reference(c in hcase()) {
        let ran = check_f32(&c).map_err(TestCaseError::fail)?;
        prop_assert_eq!(ran, supported());
    }
}

/// Fixed cases at the edges: m = 1, k = 0..=5, odd n, several row blocks and large K.
#[test]
fn qgemm_edge_shapes() {
    let mut seed = 1;
    for &(m, k, n) in &[
        (1, 1, 1),
        (1, 0, 5),
        (3, 0, 17),
        (1, 2, 33),
        (7, 3, 40),
        (13, 5, 16),
        (96, 4, 64),
        (97, 7, 65),
        (1, 1280, 4),
        (49, 960, 24),
        (2, 2048, 3),
        // AMX: whole 16-row tiles, 64-byte K blocks with and without a tail, all panel widths.
        (16, 64, 16),
        (32, 128, 64),
        (17, 65, 33),
        (48, 191, 48),
        (64, 63, 130),
        (200, 577, 100),
        (193, 1280, 40),
        // Short K: row blocks of 1536 (k <= 10), 1008 (k = 16) and 672 (k = 24) rows, the
        // last one partial.
        (3100, 4, 20),
        (2100, 16, 17),
        (1400, 24, 33),
    ] {
        for rounding in [Rounding::Double, Rounding::Single] {
            for add in [false, true] {
                seed += 1;
                let c =
                    Case { m, k, n, pad_a: 0, pad_c: 1, zp_in: -7, per_channel: true, rounding, add, seed };
                check(&c).unwrap();
                let h = HCase { m, k, n, pad_c: 0, a_zp: 3, residual: add, act: Activation::Relu6, seed };
                check_f32(&h).unwrap();
            }
        }
    }
}

/// `Requant::apply` with the `+ zp_out` wrapping instead of overflowing (what a release build
/// of it computes, and what the kernels compute for every input).
fn requant_wrapping(r: &Requant, acc: i32, j: usize) -> i32 {
    let (m, s) = r.channel(j);
    mbqm(acc, m, s, r.rounding).wrapping_add(r.zp_out).clamp(r.act_min, r.act_max)
}

/// Requantisation corner cases through `k = 1`, `a = zp_in` (so `acc = bias` exactly): extreme
/// accumulators (incl. `i32::MIN`/`MAX`), shifts over the whole `-31..=30`, multipliers incl.
/// `i32::MIN` (the SRDHM saturation) in some trials and none in others (the fast path),
/// half-way values, extreme output zero points, both roundings, per channel and per tensor.
#[test]
fn requant_corner_cases() {
    let mut rng = Rng::new(42);
    let n = 37;
    let m = 64;
    let zp_in = -5;
    let a = vec![zp_in as i8; m];
    let w: Vec<i8> = (0..n).map(|_| wv(&mut rng)).collect();
    let specials =
        [i32::MIN, i32::MIN + 1, i32::MAX, i32::MAX - 1, 0, 1, -1, 2, -2, 3, -3, 1 << 30, -(1 << 30)];
    let mut checked_against_apply = 0;
    for trial in 0..120 {
        let rounding = if trial % 2 == 0 { Rounding::Double } else { Rounding::Single };
        let per_channel = trial % 4 < 2;
        let with_min = trial % 3 == 0;
        let ch = if per_channel { n } else { 1 };
        let multiplier: Vec<i32> = (0..ch)
            .map(|_| match rng.next_u64() % 8 {
                0 if with_min => i32::MIN,
                1 => i32::MAX,
                2 => 1 << 30,
                3 => 0,
                4 if with_min => rng.next_u64() as i32,
                _ => (1 << 30) + (rng.next_u64() % (1 << 30)) as i32,
            })
            .collect();
        // Every fifth trial has only non-positive shifts (real multipliers below one, the fast
        // paths), with 0 and -1 at the edge between them.
        let non_positive = trial % 5 == 0;
        let shift: Vec<i32> = (0..ch)
            .map(|_| match rng.next_u64() % 6 {
                0 => -31,
                1 if non_positive => -1,
                1 => 30,
                2 => 0,
                _ if non_positive => -(rng.below(32) as i32),
                _ => rng.below(62) as i32 - 31,
            })
            .collect();
        let zp_out = [0, -128, 127, rng.next_u64() as i8 as i32][trial % 4];
        let (act_min, act_max) = clamp_range(&mut rng);
        let requant = Requant { multiplier, shift, zp_out, act_min, act_max, rounding };
        for row in 0..m {
            let bias: Vec<i32> = (0..n)
                .map(|j| match row % 4 {
                    0 => specials[(row / 4 + j) % specials.len()],
                    1 => {
                        // Half-way values of the row's power of two.
                        let e = (row + j) % 31;
                        let half = 1i32 << e >> 1;
                        let s = if (row + j) % 2 == 0 { 1 } else { -1 };
                        s * (((rng.next_u64() % 64) as i32) << e | half)
                    }
                    2 => rng.next_u64() as i32,
                    _ => (rng.next_u64() as i32) >> rng.below(31),
                })
                .collect();
            let ep = QEpilogue { bias: &bias, zp_in, requant: &requant, add: None };
            let want: Vec<i8> = (0..n).map(|j| requant_wrapping(&requant, bias[j], j) as i8).collect();
            for (j, &b) in bias.iter().enumerate() {
                let (mm, s) = requant.channel(j);
                if mbqm(b, mm, s, rounding).checked_add(zp_out).is_some() {
                    assert_eq!(requant.apply(b, j), requant_wrapping(&requant, b, j));
                    checked_against_apply += 1;
                }
            }
            for v in VARIANTS {
                let Some(pb) = PackedQB::pack_variant(v, n, 1, &w) else { continue };
                let mut c = vec![0i8; n];
                qgemm(1, &a[row..row + 1], 1, &pb, &mut c, n, &ep);
                assert_eq!(c, want, "{}: trial {trial} row {row}: bias {bias:?} {requant:?}", v.name);
            }
        }
    }
    assert!(checked_against_apply > 100_000);

    // Deterministic extremes: every (M, shift) pair of a list against every special
    // accumulator, per tensor (all lanes alike, so each vector takes its fast path when it has
    // one) and per channel (one pair per column), both roundings and zero points.
    let pairs = [
        (i32::MIN, 0),
        (i32::MIN, -1),
        (i32::MIN, 30),
        (i32::MIN, -31),
        (i32::MAX, 0),
        (i32::MAX, -1),
        (i32::MAX, 30),
        (i32::MAX, -31),
        (1 << 30, 0),
        (1 << 30, -1),
        (1 << 30, 1),
        ((1 << 30) + 12345, -20),
        (0, 0),
        (-5, -3),
    ];
    let n = specials.len();
    let w1 = vec![1i8; n];
    for rounding in [Rounding::Double, Rounding::Single] {
        for zp_out in [0, 100, -128] {
            let tables: Vec<(Vec<i32>, Vec<i32>)> = pairs
                .iter()
                .map(|&(m, s)| (vec![m], vec![s]))
                .chain(std::iter::once((
                    pairs.iter().map(|p| p.0).cycle().take(n).collect(),
                    pairs.iter().map(|p| p.1).cycle().take(n).collect(),
                )))
                .collect();
            for (multiplier, shift) in tables {
                let requant = Requant { multiplier, shift, zp_out, act_min: -128, act_max: 127, rounding };
                for rot in 0..n {
                    let bias: Vec<i32> = (0..n).map(|j| specials[(j + rot) % n]).collect();
                    let ep = QEpilogue { bias: &bias, zp_in, requant: &requant, add: None };
                    let want: Vec<i8> =
                        (0..n).map(|j| requant_wrapping(&requant, bias[j], j) as i8).collect();
                    for v in VARIANTS {
                        let Some(pb) = PackedQB::pack_variant(v, n, 1, &w1) else { continue };
                        let mut c = vec![0i8; n];
                        qgemm(1, &a[..1], 1, &pb, &mut c, n, &ep);
                        assert_eq!(c, want, "{}: {requant:?} bias {bias:?}", v.name);
                    }
                }
            }
        }
    }
}

/// The fused ADD on every (conv output, residual) pair of int8 values, with multipliers that
/// make each input term an exact half for odd offsets (`(q - zp) << 20` times `2^-21`: ties
/// of RoundingDivideByPOT for both signs, where the two roundings differ) and an output
/// multiplier of one, so any off-by-one in a term shows in the output.
#[test]
fn fused_add_ties() {
    let n = 256;
    let m = 256;
    let zp_in = 3;
    let a = vec![zp_in as i8; m];
    let w = vec![1i8; n];
    // acc = bias[j] = j - 128; the identity requantisation gives y = j - 128.
    let bias: Vec<i32> = (0..n as i32).map(|j| j - 128).collect();
    let res: Vec<i8> = (0..m * n).map(|i| ((i / n) as i32 - 128) as i8).collect();
    for rounding in [Rounding::Double, Rounding::Single] {
        let requant = Requant::new(&[1.0], 0, -128, 127, rounding);
        for (zp_a, zp_b, zp_out) in [(0, 0, 0), (-128, 127, 5), (7, -3, -128)] {
            let params = AddParams {
                zp_a,
                zp_b,
                zp_out,
                left_shift: 20,
                mul_a: (1 << 30, -20),
                mul_b: (1 << 30, -20),
                mul_out: (1 << 30, 1),
                act_min: -128,
                act_max: 127,
                rounding,
            };
            let ep = QEpilogue {
                bias: &bias,
                zp_in,
                requant: &requant,
                add: Some(QAdd { residual: &res, ld: n, params: &params }),
            };
            let want: Vec<i8> = (0..m * n)
                .map(|i| params.apply(requant.apply(bias[i % n], i % n), res[i] as i32) as i8)
                .collect();
            for v in VARIANTS {
                let Some(pb) = PackedQB::pack_variant(v, n, 1, &w) else { continue };
                let mut c = vec![0i8; m * n];
                qgemm(m, &a, 1, &pb, &mut c, n, &ep);
                if let Some(i) = (0..m * n).find(|&i| c[i] != want[i]) {
                    panic!(
                        "{}: {rounding:?} {params:?}: y {} r {} got {} want {}",
                        v.name,
                        i % n,
                        res[i],
                        c[i],
                        want[i]
                    );
                }
            }
        }
    }
}

/// The int32 accumulator cannot overflow for the largest reduction of any StairNet model (the
/// MoViNet classifier, K = 2048), checked arithmetically and on all-extreme inputs against an
/// i64 reference for every variant.
#[test]
fn no_int32_overflow_at_k_2048() {
    const K: i64 = 2048;
    // Reference: |a - zp| <= 255 (a, zp in [-128, 127]), |w| <= 128.
    let max_true = 255 * 128 * K;
    assert!(max_true + (1 << 24) < i32::MAX as i64, "sum of products plus a bias of 2^24");
    // VNNI: the raw u8 x i8 sum is Σ a (w + 128) with |a| <= 128, w + 128 <= 255; the
    // corrections are 128 · rowsum (|rowsum| <= 128 K) and zp · colsum (|colsum| <= 128 K).
    let raw = 128 * 255 * K;
    let rowterm = 128 * 128 * K;
    let colterm = 128 * 128 * K;
    assert!(raw + rowterm + colterm + (1 << 24) < i32::MAX as i64, "every VNNI partial fits int32");
    // The activation-flip form (u = a + 128 <= 255, |w| <= 127 plus (128 + zp) · colsum) too.
    assert!(255 * 127 * K + 256 * 128 * K < i32::MAX as i64);
    // vpdpbusd adds 4 products of at most 255 · 128 to the accumulator; vpmaddwd pairs of at
    // most 128 · 128: both far from int32 (and both wrap, never saturate).
    assert!(4 * 255 * 128 < i32::MAX as i64);

    let (m, n, k) = (9usize, 35usize, K as usize);
    let mut rng = Rng::new(7);
    let mut extremes_hit = 0i64;
    for trial in 0..12 {
        let zp_in: i32 = if trial % 2 == 0 { 127 } else { -128 };
        let a: Vec<i8> = (0..m * k)
            .map(|i| match trial / 2 {
                0 => -128,
                1 => 127,
                2 => [127, -128][(i / k) % 2],
                3 => [127, -128][i % 2],
                _ => [127, -128][(rng.next_u64() % 2) as usize],
            })
            .collect();
        let w: Vec<i8> = (0..n * k)
            .map(|i| match (i / k) % 5 {
                0 => 127,
                1 => -127,
                2 => -128,
                3 => [127, -128][i % 2],
                _ => [127, -127, -128][(rng.next_u64() % 3) as usize],
            })
            .collect();
        let exact: Vec<i64> = (0..m * n)
            .map(|ij| {
                let (i, j) = (ij / n, ij % n);
                (0..k).map(|p| (a[i * k + p] as i64 - zp_in as i64) * w[j * k + p] as i64).sum()
            })
            .collect();
        for &e in &exact {
            assert!(e.abs() <= max_true);
            extremes_hit = extremes_hit.max(e.abs());
        }
        // acc - exact through an identity requantisation (M = 2^30, shift 1, i.e. 1.0): the
        // output is 0 exactly when the kernel's int32 accumulator equals the i64 sum.
        let requant = Requant::new(&[1.0], 0, -128, 127, Rounding::Double);
        let w_scale = vec![1.0f32; n];
        let fbias = vec![0.0f32; n];
        for v in VARIANTS {
            let Some(pb) = PackedQB::pack_variant(v, n, k, &w) else { continue };
            for i in 0..m {
                let bias: Vec<i32> = (0..n).map(|j| -(exact[i * n + j] as i32)).collect();
                let ep = QEpilogue { bias: &bias, zp_in, requant: &requant, add: None };
                let mut c = vec![1i8; n];
                qgemm(1, &a[i * k..(i + 1) * k], k, &pb, &mut c, n, &ep);
                assert!(c.iter().all(|&x| x == 0), "{}: trial {trial} row {i}: {c:?}", v.name);
            }
            let ep = HybridEpilogue {
                a_scale: 1.0,
                a_zp: zp_in,
                w_scale: &w_scale,
                bias: &fbias,
                residual: None,
                act: Activation::None,
            };
            let mut c = vec![0.0f32; m * n];
            qgemm_f32(m, &a, k, &pb, &mut c, n, &ep);
            for (g, e) in c.iter().zip(&exact) {
                assert_eq!(g.to_bits(), (*e as f32).to_bits(), "{}: float readout", v.name);
            }
        }
    }
    assert_eq!(extremes_hit, max_true, "the adversarial inputs reach the bound");
}

/// Every variant the CPU supports (by its raw feature flags) runs, and `pack` picks the best.
#[test]
fn qgemm_all_supported_variants_exercised() {
    assert_detection_matches_cpu();
    let c = Case {
        m: 13,
        k: 37,
        n: 70,
        pad_a: 1,
        pad_c: 2,
        zp_in: 9,
        per_channel: true,
        rounding: Rounding::Double,
        add: true,
        seed: 3,
    };
    let ran = check(&c).unwrap();
    #[allow(unused_mut)]
    let mut want = vec!["i8_gemm_1x1_scalar"];
    #[cfg(target_arch = "x86_64")]
    {
        let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
        let avx512 = Isa::detect() == Isa::Avx512;
        if avx2 {
            want.push("i8_gemm_6x16c2_avx2");
        }
        if avx2 && std::is_x86_feature_detected!("avxvnni") {
            want.push("i8_gemm_6x16c4_avxvnni");
        }
        if avx512 && std::is_x86_feature_detected!("avx512vnni") {
            want.push("i8_gemm_6x64c4_avx512vnni");
            // Linux lists amx_int8 only where the kernel manages the tile state; the variant
            // then requests (and must get) the permission to use it.
            let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
            if cpuinfo.split_whitespace().any(|f| f == "amx_int8") {
                want.push("i8_gemm_16x64c4_amx");
            }
        }
    }
    #[cfg(target_arch = "aarch64")]
    {
        use std::arch::is_aarch64_feature_detected as has;
        if has!("neon") {
            want.push("i8_gemm_4x8c4_neon");
            if has!("dotprod") {
                want.push("i8_gemm_8x8c4_dotprod");
            }
            if has!("i8mm") {
                want.push("i8_gemm_8x8c8_i8mm");
            }
        }
        if std::env::var("STAIRNET_EXPECT_ARM").is_ok_and(|f| f.contains("i8mm")) {
            assert!(want.contains(&"i8_gemm_8x8c8_i8mm"), "i8mm expected but not detected");
        }
    }
    println!("variants run: {ran:?}");
    assert_eq!(ran, want, "variants run vs variants this CPU supports");
    assert_eq!(ran, supported());
    if std::env::var_os("STAIRNET_EXPECT_AVX512").is_some() {
        assert!(ran.contains(&"i8_gemm_6x64c4_avx512vnni"), "AVX-512 VNNI expected but not run");
    }
    let w = vec![1i8; 6];
    let best = PackedQB::pack(Isa::All, 2, 3, &w);
    let default = want.iter().rev().find(|n| !n.ends_with("_amx")).unwrap();
    assert_eq!(best.variant().name, *default, "pack picks the fastest supported non-AMX variant");
    assert_eq!(PackedQB::pack(Isa::Scalar, 2, 3, &w).variant().name, "i8_gemm_1x1_scalar");
    assert_eq!(PackedQB::pack(Isa::Wide, 2, 3, &w).variant().name, "i8_gemm_1x1_scalar");
    let capped = PackedQB::pack(Isa::Avx2, 2, 3, &w).variant().isa;
    assert!(capped <= Isa::Avx2);
    // The cap "NEON without dotprod" keeps the plain NEON kernel on any aarch64 CPU.
    let neon = Isa::Wide.with(stairnet_ops::isa::Feature::Neon);
    let capped = PackedQB::pack(neon, 2, 3, &w).variant();
    assert!(capped.isa <= neon);
    #[cfg(target_arch = "aarch64")]
    assert_eq!(capped.name, "i8_gemm_4x8c4_neon");
}

#[test]
fn pack_metadata() {
    // W (n = 2, k = 3) = [[1, 2, 3], [-4, 5, -128]].
    let w = [1i8, 2, 3, -4, 5, -128];
    for v in VARIANTS {
        assert_eq!(variant_by_name(v.name).map(|x| x.name), Some(v.name));
        let Some(pb) = PackedQB::pack_variant(v, 2, 3, &w) else { continue };
        assert_eq!((pb.n(), pb.k(), pb.variant().isa), (2, 3, v.isa));
        assert_eq!(pb.col_sums(), &[6, -127]);
        assert_eq!(pb.variant().name, v.name);
        // x = [1, 1, 1] - zp 0, bias 0, identity requant: [6, -127] -> clamped to int8.
        let requant = Requant::new(&[1.0], 0, -128, 127, Rounding::Double);
        let ep = QEpilogue { bias: &[0, 0], zp_in: 0, requant: &requant, add: None };
        let mut c = [0i8; 2];
        qgemm(1, &[1, 1, 1], 3, &pb.clone(), &mut c, 2, &ep);
        assert_eq!(c, [6, -127], "{}", v.name);
    }
    assert!(variant_by_name("nope").is_none());
}

#[test]
#[should_panic(expected = "a too short")]
fn short_a_panics() {
    let pb = PackedQB::pack(Isa::Avx512, 2, 3, &[0; 6]);
    let requant = Requant::new(&[1.0], 0, -128, 127, Rounding::Double);
    let ep = QEpilogue { bias: &[0, 0], zp_in: 0, requant: &requant, add: None };
    qgemm(2, &[0; 5], 3, &pb, &mut [0; 4], 2, &ep);
}

#[test]
#[should_panic(expected = "not an int8 range")]
fn wide_clamp_panics() {
    let pb = PackedQB::pack(Isa::Avx512, 2, 3, &[0; 6]);
    let requant = Requant::new(&[1.0], 0, -300, 127, Rounding::Double);
    let ep = QEpilogue { bias: &[0, 0], zp_in: 0, requant: &requant, add: None };
    qgemm(1, &[0; 3], 3, &pb, &mut [0; 2], 2, &ep);
}
