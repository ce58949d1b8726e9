//! The Rust SplitMix64 weight generator (tests/common_splitmix.rs) against the Python one
//! (tools/reference/make_mobilevit.py), via the per-tensor checksums the Python script writes
//! to tests/fixtures/mvit_s_64_gen/generator.txt: every tensor's name, shape, kind, gain,
//! fan_in, stream seed, f16 bit checksum, exact sum and first 4 values, and the total.
//! Also: SplitMix64 known answers, the hand-written f16 rounding against the `half` crate,
//! and the parameter counts of the three variants' shape lists.

#[path = "common/splitmix.rs"]
mod common_splitmix;

use common_splitmix::*;
use std::path::Path;

fn generator_txt() -> String {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/mvit_s_64_gen/generator.txt");
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn splitmix64_known_answers() {
    // Vigna's splitmix64.c, seed 0 and seed 1234567.
    let mut r = SplitMix64::new(0);
    assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
    assert_eq!(r.next_u64(), 0x6E78_9E6A_A1B9_65F4);
    assert_eq!(r.next_u64(), 0x06C4_5D18_8009_454F);
    let mut r = SplitMix64::new(1_234_567);
    assert_eq!(r.next_u64(), 6_457_827_717_110_365_317);
    assert_eq!(r.next_u64(), 3_203_168_211_198_807_973);
    assert_eq!(r.next_u64(), 9_817_491_932_198_370_423);
    let mut r = SplitMix64::new(0);
    assert_eq!(r.next_unit(), (0xE220_A839_7B1D_CDAFu64 >> 40) as f64 / 16_777_216.0);
}

#[test]
fn f16_rounding_matches_half_crate() {
    // every f16 bit pattern widens exactly
    for h in 0..=u16::MAX {
        let ours = f16_bits_to_f32(h);
        let theirs = half::f16::from_bits(h).to_f32();
        if theirs.is_nan() {
            assert!(ours.is_nan(), "{h:#06x}");
        } else {
            assert_eq!(ours.to_bits(), theirs.to_bits(), "{h:#06x}");
        }
    }
    // f32 -> f16 on a stride through all f32 bit patterns plus the rounding boundaries
    let check = |x: f32| {
        let ours = f32_to_f16_bits(x);
        let theirs = half::f16::from_f32(x).to_bits();
        if x.is_nan() {
            assert!(ours & 0x7c00 == 0x7c00 && ours & 0x03ff != 0, "{x:e}");
        } else {
            assert_eq!(ours, theirs, "{x:e} ({:#010x})", x.to_bits());
        }
    };
    let mut b: u32 = 0;
    while let Some(next) = b.checked_add(997) {
        check(f32::from_bits(b));
        b = next;
    }
    for h in 0..=u16::MAX {
        let v = half::f16::from_bits(h).to_f32();
        if !v.is_finite() {
            continue;
        }
        let bits = v.to_bits();
        // the value itself, its f32 neighbours, and the halfway points to the next f16
        for d in [0u32, 1, 2] {
            check(f32::from_bits(bits.wrapping_add(d)));
            check(f32::from_bits(bits.wrapping_sub(d)));
        }
        let next = half::f16::from_bits(h.wrapping_add(1)).to_f32();
        if next.is_finite() && next.abs() > v.abs() {
            let mid = ((v as f64 + next as f64) / 2.0) as f32; // exact: 12 significant bits
            for d in [0u32, 1] {
                check(f32::from_bits(mid.to_bits().wrapping_add(d)));
                check(f32::from_bits(mid.to_bits().wrapping_sub(d)));
            }
        }
    }
    for x in [
        65504.0f32,
        65519.99,
        65520.0,
        1e6,
        -1e6,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
        0.0,
        -0.0,
        2.0f32.powi(-24),
        2.0f32.powi(-25),
        2.0f32.powi(-25) * 1.000001,
        2.0f32.powi(-26),
        6.0e-8,
        6.1e-5,
        6.097555e-5,
        f32::MIN_POSITIVE,
        1e-40,
    ] {
        check(x);
    }
}

#[test]
fn shape_lists_have_timm_parameter_counts() {
    // (variant, PyTorch params, + BN running stats) for 4 classes (ARCHITECTURES.md §1)
    for (v, params, total) in [
        (MOBILEVIT_XXS, 952_308usize, 956_420usize),
        (MOBILEVIT_XS, 1_934_388, 1_942_836),
        (MOBILEVIT_S, 4_940_196, 4_952_452),
    ] {
        let shapes = state_dict_shapes(&v, 4);
        assert_eq!(shapes.len(), 279, "{}", v.name);
        let n = |keep: &dyn Fn(&str) -> bool| -> usize {
            shapes.iter().filter(|(k, _)| keep(k)).map(|(_, s)| s.iter().product::<usize>()).sum()
        };
        assert_eq!(n(&|k| !k.ends_with("running_mean") && !k.ends_with("running_var")), params, "{}", v.name);
        assert_eq!(n(&|_| true), total, "{}", v.name);
        for (name, _) in &shapes {
            let _ = kind_of(name); // every tensor has exactly one rule
        }
    }
    assert_eq!(state_dict_shapes(&MOBILEVIT_S, 7).last().unwrap(), &("head.fc.bias".to_string(), vec![7]));
}

#[test]
fn generator_matches_python_checksums() {
    let text = generator_txt();
    let mut arch = None;
    let mut classes = None;
    let mut base_seed = None;
    let mut tensors = Vec::new();
    let mut total = None;
    for line in text.lines().filter(|l| !l.starts_with('#') && !l.trim().is_empty()) {
        let f: Vec<&str> = line.split_whitespace().collect();
        match f[0] {
            "arch" => arch = Some(f[1].to_string()),
            "classes" => classes = Some(f[1].parse::<usize>().unwrap()),
            "base_seed" => base_seed = Some(f[1].parse::<u64>().unwrap()),
            "tensor" => tensors.push(f.iter().map(|s| s.to_string()).collect::<Vec<_>>()),
            "total" => total = Some(f[1..].iter().map(|s| s.to_string()).collect::<Vec<_>>()),
            other => panic!("generator.txt: unknown line kind {other}"),
        }
    }
    assert_eq!(arch.as_deref(), Some("mobilevit_s"));
    let (classes, base_seed) = (classes.unwrap(), base_seed.unwrap());
    assert_eq!(base_seed, FIXTURE_SEED);

    let weights = mobilevit_s_weights(classes, base_seed);
    assert_eq!(weights.len(), tensors.len(), "tensor count");
    let mut offset = 0u64;
    let mut all_bits = 0u64;
    for (i, ((name, shape, values), t)) in weights.iter().zip(&tensors).enumerate() {
        let ctx = format!("tensor {i} {name}");
        assert_eq!(t[1].parse::<usize>().unwrap(), i, "{ctx}");
        assert_eq!(&t[2], name, "{ctx}: name");
        let py_shape: Vec<usize> = t[3].split(',').map(|d| d.parse().unwrap()).collect();
        assert_eq!(&py_shape, shape, "{ctx}: shape");
        let kind = kind_of(name);
        assert_eq!(t[4], kind.label(), "{ctx}: kind");
        match kind {
            Kind::Weight(g) => {
                assert_eq!(t[5].parse::<f64>().unwrap(), g, "{ctx}: gain");
                assert_eq!(
                    t[6].parse::<usize>().unwrap(),
                    shape[1..].iter().product::<usize>(),
                    "{ctx}: fan_in"
                );
            }
            _ => assert_eq!((t[5].as_str(), t[6].as_str()), ("-", "-"), "{ctx}"),
        }
        assert_eq!(t[7].parse::<u64>().unwrap(), base_seed.wrapping_add(i as u64), "{ctx}: seed");
        let first: Vec<f64> = t[10].split(',').map(|v| v.parse().unwrap()).collect();
        let ours_first: Vec<f64> = values.iter().take(4).map(|&v| v as f64).collect();
        assert_eq!(ours_first, first, "{ctx}: first values");
        let sum: f64 = values.iter().map(|&v| v as f64).sum(); // exact for f16 values
        assert_eq!(sum, t[9].parse::<f64>().unwrap(), "{ctx}: sum");
        assert_eq!(bits_checksum(values, 0), t[8].parse::<u64>().unwrap(), "{ctx}: f16 bit checksum");
        all_bits = all_bits.wrapping_add(bits_checksum(values, offset));
        offset += values.len() as u64;
    }
    let total = total.expect("total line");
    let get = |key: &str| -> u64 {
        total.iter().find_map(|kv| kv.strip_prefix(&format!("{key}="))).unwrap().parse().unwrap()
    };
    assert_eq!(get("tensors"), weights.len() as u64);
    assert_eq!(get("values"), offset);
    assert_eq!(get("bits"), all_bits, "total f16 bit checksum");
}

#[test]
fn generated_values_are_f16_exact_and_in_range() {
    for (name, _shape, values) in mobilevit_s_weights(4, FIXTURE_SEED) {
        for &v in &values {
            assert!(v.is_finite(), "{name}");
            assert_eq!(f16_bits_to_f32(f32_to_f16_bits(v)).to_bits(), v.to_bits(), "{name}");
        }
        if name.ends_with("running_var") {
            assert!(values.iter().all(|&v| (0.5..=1.5).contains(&v)), "{name}");
        }
    }
    let bytes = f16_le_bytes(&[1.0, -2.0, 0.5]);
    assert_eq!(bytes, vec![0x00, 0x3c, 0x00, 0xc0, 0x00, 0x38]);
}
