//! int8 SOFTMAX over the last axis, following TFLite's *optimized* int8 kernel
//! (`optimized_ops::Softmax` with the float table of `PopulateSoftmaxLookupTable`, the
//! x86 / non-`TFLITE_SOFTMAX_USE_UINT16_LUT` path), the choice of QUANTIZATION.md §3:
//!
//! - `table[255 − k] = expf((−s_in · β) · k)` for `k = 0..=255` (f32);
//! - per row: `max` of the row; `sum = Σ_j table[255 − max + x_j]` in f32, in order;
//!   `inv = 1 / (sum · (1/256))`; `out_j = clamp(round_half_away(table[255 − max + x_j] · inv)
//!   − 128, −128, 127)`.
//!
//! Output scale 1/256, zero point −128 (fixed by TFLite for int8). Classification needs only
//! the argmax, which every variant of the op preserves.

/// Softmax of `rows` rows of `len` int8 values with input scale `in_scale` and `beta`.
///
/// # Panics
/// If `input.len() != rows * len` or `out.len() != rows * len`.
pub fn qsoftmax(rows: usize, len: usize, input: &[i8], in_scale: f32, beta: f32, out: &mut [i8]) {
    assert!(input.len() == rows * len && out.len() == rows * len, "qsoftmax: length mismatch");
    let scale = -in_scale * beta;
    let mut table = [0f32; 256];
    for k in 0..=255i32 {
        table[(255 - k) as usize] = (scale * k as f32).exp();
    }
    let out_scale = 1.0f32 / 256.0;
    for (x, o) in input.chunks_exact(len.max(1)).zip(out.chunks_exact_mut(len.max(1))).take(rows) {
        let max = x.iter().map(|&v| v as i32).max().unwrap_or(-128);
        let at = |v: i8| table[(255 - max + v as i32) as usize];
        let mut sum = 0.0f32;
        for &v in x {
            sum += at(v);
        }
        let inv = 1.0f32 / (sum * out_scale);
        for (o, &v) in o.iter_mut().zip(x) {
            let q = (at(v) * inv).round() as i32 - 128;
            *o = q.clamp(-128, 127) as i8;
        }
    }
}
