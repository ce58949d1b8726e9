//! SplitMix64 weight generator for timm `mobilevit_s` (and the xxs / xs shapes), bit-exact twin
//! of `tools/reference/make_mobilevit.py` (`generate_splitmix_weights`). The fixture
//! `tests/fixtures/mvit_s_64_gen` stores only the input, the reference output and some
//! activations; its weights are these (9.9 MB even in F16 would not fit the fixture budget).
//! Include with `#[path = "common/splitmix.rs"] mod common_splitmix;`. std only.
//!
//! The rule (also in `tests/fixtures/mvit_s_64_gen/generator.txt`, with per-tensor checksums):
//! * tensors: the timm state_dict in its order **without** `num_batches_tracked` (tensor index
//!   `i` counts only float tensors; 279 for MobileViT); tensor `i` has its own SplitMix64
//!   stream with initial state `base_seed + i` (wrapping) and takes one output per element,
//!   row-major; `u = (z >> 40) / 2^24` (exact, in [0, 1));
//! * values, in f64 exactly as written (Rust does not contract `a + b * c` into an FMA):
//!   `running_mean (u-0.5)*0.2`, `running_var 0.5+u`, BN weight `0.5+u`, BN bias `(u-0.5)*0.4`,
//!   LayerNorm weight `0.8+0.4*u`, LayerNorm bias `(u-0.5)*0.2`, Linear bias `(u-0.5)*0.1`,
//!   conv / linear weight `(2u-1) * (gain * sqrt(3/fan_in))` with `fan_in = prod(shape[1..])`
//!   and `gain` from [`GAINS`] by module-path suffix;
//! * stored value `f16(f32(v))`: round to f32 (Rust `as`, nearest-even), then to f16 by hand
//!   ([`f32_to_f16_bits`], nearest-even, subnormals kept), widened back exactly.
#![allow(dead_code)]

/// The base seed of the committed fixture `tests/fixtures/mvit_s_64_gen`.
pub const FIXTURE_SEED: u64 = 5005;

/// SplitMix64 (Steele, Lea, Flood 2014; Vigna's `splitmix64.c`).
#[derive(Clone, Debug)]
pub struct SplitMix64 {
    pub state: u64,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64 { state: seed }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// `(z >> 40) / 2^24`: 24 random bits, exactly representable, in [0, 1).
    pub fn next_unit(&mut self) -> f64 {
        (self.next_u64() >> 40) as f64 / 16_777_216.0
    }
}

/// f32 → IEEE binary16 bits, round to nearest, ties to even; subnormals kept; overflow → ±inf;
/// NaN stays NaN (quiet).
pub fn f32_to_f16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    let sign = ((b >> 16) & 0x8000) as u16;
    let exp = ((b >> 23) & 0xff) as i32;
    let man = b & 0x007f_ffff;
    if exp == 0xff {
        return sign | 0x7c00 | if man != 0 { 0x0200 } else { 0 };
    }
    let e = exp - 127 + 15; // biased f16 exponent
    if e >= 0x1f {
        return sign | 0x7c00;
    }
    if e <= 0 {
        // f16 subnormal (or zero): value = m * 2^(e - 25) with the implicit bit; keep 10 - (1 - e) bits
        if e < -10 {
            return sign; // below half the smallest subnormal (2^-25): rounds to zero
        }
        let m = man | 0x0080_0000;
        let shift = (14 - e) as u32; // 14..=24
        let mut r = m >> shift;
        let rem = m & ((1u32 << shift) - 1);
        let half = 1u32 << (shift - 1);
        if rem > half || (rem == half && (r & 1) == 1) {
            r += 1; // may carry into the smallest normal: still the right bits
        }
        return sign | r as u16;
    }
    let mut r = ((e as u32) << 10) | (man >> 13);
    let rem = man & 0x1fff;
    if rem > 0x1000 || (rem == 0x1000 && (r & 1) == 1) {
        r += 1; // carry into the exponent is correct, up to 0x7c00 = inf
    }
    sign | r as u16
}

/// IEEE binary16 bits → f32 (exact).
pub fn f16_bits_to_f32(h: u16) -> f32 {
    let sign = ((h as u32) & 0x8000) << 16;
    let exp = ((h >> 10) & 0x1f) as u32;
    let man = (h & 0x03ff) as u32;
    let bits = if exp == 0 {
        if man == 0 {
            sign
        } else {
            // subnormal: normalise
            let mut e: i32 = 1;
            let mut m = man;
            while m & 0x0400 == 0 {
                m <<= 1;
                e -= 1;
            }
            sign | (((e + 127 - 15) as u32) << 23) | ((m & 0x03ff) << 13)
        }
    } else if exp == 0x1f {
        sign | 0x7f80_0000 | (man << 13)
    } else {
        sign | ((exp + 127 - 15) << 23) | (man << 13)
    };
    f32::from_bits(bits)
}

/// `f16(f32(v))` widened back to f32.
pub fn round_f64_via_f32_to_f16(v: f64) -> f32 {
    f16_bits_to_f32(f32_to_f16_bits(v as f32))
}

/// Little-endian F16 bytes of values that are already f16-exact (as generated here).
pub fn f16_le_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|&x| f32_to_f16_bits(x).to_le_bytes()).collect()
}

/// Weight gain by module-path suffix (conv / linear weights only).
pub const GAINS: &[(&str, f64)] = &[
    ("stem.conv", 2.0),
    ("conv1_1x1.conv", 1.2),
    ("conv2_kxk.conv", 1.5),
    ("conv3_1x1.conv", 1.0),
    ("conv_kxk.conv", 1.5),
    ("conv_1x1", 0.5),
    ("attn.qkv", 1.5),
    ("attn.proj", 1.0),
    ("mlp.fc1", 1.0),
    ("mlp.fc2", 1.6),
    ("conv_proj.conv", 1.0),
    ("conv_fusion.conv", 1.4),
    ("final_conv.conv", 1.6),
    ("head.fc", 2.0),
];

/// A MobileViT (v1) variant as in ARCHITECTURES.md §4.1 / timm `model_cfgs`.
#[derive(Clone, Copy, Debug)]
pub struct Variant {
    pub name: &'static str,
    pub stem: usize,
    /// Expansion ratio of every IR block: mid = in * br.
    pub br: usize,
    /// IR stages 0 and 1: (out channels, blocks).
    pub ir: [(usize, usize); 2],
    /// MobileViT stages 2..4: (channels c, transformer width d, depth L).
    pub mvit: [(usize, usize, usize); 3],
    pub final_conv: usize,
}

pub const MOBILEVIT_XXS: Variant = Variant {
    name: "mobilevit_xxs",
    stem: 16,
    br: 2,
    ir: [(16, 1), (24, 3)],
    mvit: [(48, 64, 2), (64, 80, 4), (80, 96, 3)],
    final_conv: 320,
};
pub const MOBILEVIT_XS: Variant = Variant {
    name: "mobilevit_xs",
    stem: 16,
    br: 4,
    ir: [(32, 1), (48, 3)],
    mvit: [(64, 96, 2), (80, 120, 4), (96, 144, 3)],
    final_conv: 384,
};
pub const MOBILEVIT_S: Variant = Variant {
    name: "mobilevit_s",
    stem: 16,
    br: 4,
    ir: [(32, 1), (64, 3)],
    mvit: [(96, 144, 2), (128, 192, 4), (160, 240, 3)],
    final_conv: 640,
};

pub fn variant(arch: &str) -> Option<Variant> {
    [MOBILEVIT_XXS, MOBILEVIT_XS, MOBILEVIT_S].into_iter().find(|v| v.name == arch)
}

/// Float tensors of timm `<variant>(num_classes=classes).state_dict()`, in order, without
/// `num_batches_tracked`.
pub fn state_dict_shapes(v: &Variant, classes: usize) -> Vec<(String, Vec<usize>)> {
    let mut out: Vec<(String, Vec<usize>)> = Vec::new();
    fn bn(out: &mut Vec<(String, Vec<usize>)>, prefix: &str, c: usize) {
        for leaf in ["weight", "bias", "running_mean", "running_var"] {
            out.push((format!("{prefix}.bn.{leaf}"), vec![c]));
        }
    }
    fn cna(out: &mut Vec<(String, Vec<usize>)>, prefix: &str, cout: usize, cin: usize, k: usize) {
        out.push((format!("{prefix}.conv.weight"), vec![cout, cin, k, k]));
        bn(out, prefix, cout);
    }
    let ir = |out: &mut Vec<(String, Vec<usize>)>, prefix: &str, cin: usize, cout: usize| {
        let mid = cin * v.br;
        cna(out, &format!("{prefix}.conv1_1x1"), mid, cin, 1);
        out.push((format!("{prefix}.conv2_kxk.conv.weight"), vec![mid, 1, 3, 3]));
        bn(out, &format!("{prefix}.conv2_kxk"), mid);
        cna(out, &format!("{prefix}.conv3_1x1"), cout, mid, 1);
    };
    cna(&mut out, "stem", v.stem, 3, 3);
    let mut c = v.stem;
    for (si, &(cout, blocks)) in v.ir.iter().enumerate() {
        for b in 0..blocks {
            ir(&mut out, &format!("stages.{si}.{b}"), c, cout);
            c = cout;
        }
    }
    for (j, &(cm, d, depth)) in v.mvit.iter().enumerate() {
        let si = 2 + j;
        ir(&mut out, &format!("stages.{si}.0"), c, cm);
        c = cm;
        let p = format!("stages.{si}.1");
        cna(&mut out, &format!("{p}.conv_kxk"), c, c, 3);
        out.push((format!("{p}.conv_1x1.weight"), vec![d, c, 1, 1]));
        for l in 0..depth {
            let t = format!("{p}.transformer.{l}");
            for (name, shape) in [
                ("norm1.weight", vec![d]),
                ("norm1.bias", vec![d]),
                ("attn.qkv.weight", vec![3 * d, d]),
                ("attn.qkv.bias", vec![3 * d]),
                ("attn.proj.weight", vec![d, d]),
                ("attn.proj.bias", vec![d]),
                ("norm2.weight", vec![d]),
                ("norm2.bias", vec![d]),
                ("mlp.fc1.weight", vec![2 * d, d]),
                ("mlp.fc1.bias", vec![2 * d]),
                ("mlp.fc2.weight", vec![d, 2 * d]),
                ("mlp.fc2.bias", vec![d]),
            ] {
                out.push((format!("{t}.{name}"), shape));
            }
        }
        out.push((format!("{p}.norm.weight"), vec![d]));
        out.push((format!("{p}.norm.bias"), vec![d]));
        cna(&mut out, &format!("{p}.conv_proj"), c, d, 1);
        cna(&mut out, &format!("{p}.conv_fusion"), c, 2 * c, 3);
    }
    cna(&mut out, "final_conv", v.final_conv, c, 1);
    out.push(("head.fc.weight".into(), vec![classes, v.final_conv]));
    out.push(("head.fc.bias".into(), vec![classes]));
    out
}

/// What the rule does with a tensor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Kind {
    BnRunningMean,
    BnRunningVar,
    BnWeight,
    BnBias,
    LnWeight,
    LnBias,
    LinearBias,
    /// conv / linear weight with its gain
    Weight(f64),
}

impl Kind {
    /// The kind names of generator.txt.
    pub fn label(&self) -> &'static str {
        match self {
            Kind::BnRunningMean => "bn_running_mean",
            Kind::BnRunningVar => "bn_running_var",
            Kind::BnWeight => "bn_weight",
            Kind::BnBias => "bn_bias",
            Kind::LnWeight => "ln_weight",
            Kind::LnBias => "ln_bias",
            Kind::LinearBias => "linear_bias",
            Kind::Weight(_) => "weight",
        }
    }
}

pub fn kind_of(name: &str) -> Kind {
    let (module, leaf) = name.rsplit_once('.').expect("dotted tensor name");
    let last = module.rsplit('.').next().unwrap();
    match (last, leaf) {
        (_, "running_mean") => Kind::BnRunningMean,
        (_, "running_var") => Kind::BnRunningVar,
        ("bn", "weight") => Kind::BnWeight,
        ("bn", _) => Kind::BnBias,
        ("norm1" | "norm2" | "norm", "weight") => Kind::LnWeight,
        ("norm1" | "norm2" | "norm", _) => Kind::LnBias,
        (_, "bias") => Kind::LinearBias,
        (_, "weight") => {
            let hits: Vec<f64> = GAINS
                .iter()
                .filter(|(suffix, _)| module == *suffix || module.ends_with(&format!(".{suffix}")))
                .map(|&(_, g)| g)
                .collect();
            assert_eq!(hits.len(), 1, "{name}: gain suffixes matched {hits:?}");
            Kind::Weight(hits[0])
        }
        _ => panic!("{name}: no rule"),
    }
}

/// One tensor of the rule: `n` values from stream `seed`, f16-rounded, as f32.
pub fn generate_tensor(name: &str, shape: &[usize], seed: u64) -> Vec<f32> {
    let n: usize = shape.iter().product();
    let kind = kind_of(name);
    let scale = match kind {
        Kind::Weight(gain) => {
            let fan_in: usize = shape[1..].iter().product();
            gain * (3.0 / fan_in as f64).sqrt()
        }
        _ => 0.0,
    };
    let mut rng = SplitMix64::new(seed);
    (0..n)
        .map(|_| {
            let u = rng.next_unit();
            let v = match kind {
                Kind::BnRunningMean => (u - 0.5) * 0.2,
                Kind::BnRunningVar | Kind::BnWeight => 0.5 + u,
                Kind::BnBias => (u - 0.5) * 0.4,
                Kind::LnWeight => 0.8 + 0.4 * u,
                Kind::LnBias => (u - 0.5) * 0.2,
                Kind::LinearBias => (u - 0.5) * 0.1,
                Kind::Weight(_) => (2.0 * u - 1.0) * scale,
            };
            round_f64_via_f32_to_f16(v)
        })
        .collect()
}

/// The whole state_dict of `v` under the rule (no `num_batches_tracked`).
pub fn mobilevit_weights(v: &Variant, classes: usize, seed: u64) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    state_dict_shapes(v, classes)
        .into_iter()
        .enumerate()
        .map(|(i, (name, shape))| {
            let values = generate_tensor(&name, &shape, seed.wrapping_add(i as u64));
            (name, shape, values)
        })
        .collect()
}

/// timm `mobilevit_s(num_classes=classes)` state_dict (float tensors, timm order, without
/// `num_batches_tracked`) with the SplitMix64 rule's f16-exact values; `seed` = base seed
/// ([`FIXTURE_SEED`] for the committed fixture).
pub fn mobilevit_s_weights(classes: usize, seed: u64) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    mobilevit_weights(&MOBILEVIT_S, classes, seed)
}

/// `sum_k (start + k + 1) * f16bits(values[k])  mod 2^64` (generator.txt `bits`; start = 0
/// per tensor, the running element offset for the `total` line).
pub fn bits_checksum(values: &[f32], start: u64) -> u64 {
    values.iter().enumerate().fold(0u64, |acc, (k, &x)| {
        acc.wrapping_add((start + k as u64 + 1).wrapping_mul(f32_to_f16_bits(x) as u64))
    })
}
