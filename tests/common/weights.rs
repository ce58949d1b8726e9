//! Shared helpers for the integration tests: synthetic MobileNetV2 weight files.
#![allow(dead_code)]

use std::collections::HashMap;

/// A tensor as (name, dtype, shape, little-endian bytes).
pub type Entry = (String, safetensors::Dtype, Vec<usize>, Vec<u8>);

/// Deterministic values in [-0.5, 0.5).
pub fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        })
        .collect()
}

/// f32 values as little-endian bytes.
pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A valid timm `mobilenetv2_100` state_dict (4 classes) with `num_batches_tracked`.
pub fn mobilenetv2_entries() -> Vec<Entry> {
    let mut out = Vec::new();
    for (i, (name, shape)) in stairnet::models::mobilenetv2::timm_state_dict_shapes(4).into_iter().enumerate()
    {
        let n: usize = shape.iter().product();
        let mut v = values(n, i as u64);
        if name.ends_with("running_var") || name.ends_with(".weight") && shape.len() == 1 {
            v.iter_mut().for_each(|x| *x += 1.0);
        }
        let is_bn_var = name.ends_with("running_var");
        out.push((name.clone(), safetensors::Dtype::F32, shape, f32_bytes(&v)));
        if is_bn_var {
            let prefix = name.trim_end_matches("running_var");
            out.push((
                format!("{prefix}num_batches_tracked"),
                safetensors::Dtype::I64,
                vec![],
                7i64.to_le_bytes().to_vec(),
            ));
        }
    }
    out
}

/// Serialises entries with metadata into safetensors bytes.
pub fn serialize(entries: &[Entry], meta: &[(&str, &str)]) -> Vec<u8> {
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = entries
        .iter()
        .map(|(n, d, s, b)| (n.clone(), safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    let meta: HashMap<String, String> = meta.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
    safetensors::serialize(views, if meta.is_empty() { None } else { Some(meta) }).unwrap()
}
