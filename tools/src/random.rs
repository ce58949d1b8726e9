//! Seeded random weights for benchmarking without a weight file.

use crate::cli::CliError;
use stairnet_engine::weight_file::WeightFile;
use std::collections::HashMap;

/// A small deterministic generator (SplitMix64).
struct Rng(u64);

impl Rng {
    fn next_f32(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// Random weights (F32) for `arch` with plausible batch-norm statistics.
pub fn random_weights(arch: &str, seed: u64) -> Result<WeightFile, CliError> {
    let shapes = match arch {
        "mobilenetv2_100" => stairnet_models::mobilenetv2::timm_state_dict_shapes(4),
        "mobilenetv1_025" => stairnet_models::mobilenetv1::timm_state_dict_shapes(4),
        _ => {
            return Err(CliError(format!(
                "no random weights for `{arch}`: pass --weights (random weights exist for mobilenetv2_100, mobilenetv1_025)"
            )))
        }
    };
    let mut rng = Rng(seed);
    let mut data: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, shape) in shapes {
        let n: usize = shape.iter().product();
        let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
        let vals: Vec<f32> = (0..n)
            .map(|_| {
                let u = rng.next_f32();
                let bn_scale = name.contains("bn") && name.ends_with(".weight");
                if name.ends_with("running_var") || bn_scale {
                    0.5 + u
                } else if name.ends_with("running_mean") || name.ends_with(".bias") {
                    (u - 0.5) * 0.2
                } else {
                    (u - 0.5) * 2.0 * (3.0 / fan_in as f32).sqrt()
                }
            })
            .collect();
        data.push((name, shape, bytemuck_bytes(&vals)));
    }
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = data
        .iter()
        .map(|(n, s, b)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| CliError(format!("random weights: {e}")))
        })
        .collect::<Result<_, _>>()?;
    let mut meta = HashMap::new();
    meta.insert("arch".to_string(), arch.to_string());
    let bytes =
        safetensors::serialize(views, Some(meta)).map_err(|e| CliError(format!("random weights: {e}")))?;
    Ok(WeightFile::from_bytes(&bytes)?)
}

fn bytemuck_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}
