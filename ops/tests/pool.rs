//! Every global-average-pool variant against the scalar reference, bit for bit (all variants
//! add in pixel order and multiply by `1 / hw`, without FMA).

mod common;

use common::{assert_detection_matches_cpu, assert_ran_all_supported, Rng};
use proptest::prelude::*;
use stairnet_ops::f32::pool::{global_avg_pool, global_avg_pool_variant, scalar, VARIANTS};
use stairnet_ops::Isa;

fn check(hw: usize, c: usize, seed: u64) -> Result<Vec<&'static str>, String> {
    let input = Rng::new(seed).values(hw * c);
    let mut want = vec![f32::NAN; c];
    scalar::global_avg_pool(hw, c, &input, &mut want);
    let mut ran = Vec::new();
    for v in VARIANTS {
        let mut got = vec![f32::NAN; c + 3];
        if global_avg_pool_variant(v, hw, c, &input, &mut got).is_none() {
            continue;
        }
        ran.push(v.name);
        if got[c..].iter().any(|x| !x.is_nan()) {
            return Err(format!("{}: wrote past c = {c}", v.name));
        }
        if got[..c].iter().zip(&want).any(|(a, b)| a.to_bits() != b.to_bits()) {
            return Err(format!("{}: differs from the reference at hw {hw} c {c}", v.name));
        }
    }
    Ok(ran)
}

proptest! {
    #[test]
    fn pool_variants_match_reference_bitwise(
        hw in prop_oneof![Just(1usize), Just(49), 1usize..70],
        c in prop_oneof![Just(1usize), Just(7), Just(8), Just(9), Just(15), Just(16), Just(17), Just(63), Just(64), Just(65), Just(1280), 1usize..200],
        seed in any::<u64>(),
    ) {
        let ran = check(hw, c, seed).map_err(TestCaseError::fail)?;
        let want: Vec<&str> = VARIANTS.iter().filter(|v| v.is_supported()).map(|v| v.name).collect();
        prop_assert_eq!(ran, want);
    }
}

#[test]
fn pool_all_supported_variants_exercised() {
    assert_detection_matches_cpu();
    let ran = check(49, 1280, 1).unwrap();
    eprintln!("pool variants exercised on this host ({:?}): {ran:?}", Isa::detect());
    let all: Vec<_> = VARIANTS.iter().map(|v| (v.name, v.isa)).collect();
    assert_ran_all_supported(&ran, &all);
}

#[test]
fn pool_default_entry_point_matches_reference() {
    let input: Vec<f32> = (0..49 * 1280).map(|i| (i % 13) as f32 - 6.0).collect();
    let (mut a, mut b) = (vec![0.0; 1280], vec![0.0; 1280]);
    global_avg_pool(stairnet_ops::Isa::detect(), 49, 1280, &input, &mut a);
    scalar::global_avg_pool(49, 1280, &input, &mut b);
    assert_eq!(a, b);
}
