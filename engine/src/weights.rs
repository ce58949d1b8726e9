//! Matching a weight file against an architecture: names, shapes, dtypes, batch-norm folding.
//!
//! A builder asks a [`WeightReader`] for every tensor it needs; the reader records each
//! problem instead of stopping at the first, and [`WeightReader::finish`] reports them all
//! in one [`Error::WeightMismatch`], together with tensors the file holds but the
//! architecture does not use (`num_batches_tracked` is always ignored).

use crate::error::{Error, TensorProblem};
use crate::weight_file::{DType, WeightFile};
use std::collections::BTreeSet;

/// Default batch-norm epsilon of PyTorch, timm and torchvision.
pub const PYTORCH_BN_EPS: f64 = 1e-5;

/// Inference-time batch norm as an affine map per channel: `y = x * scale + shift`.
#[derive(Clone, Debug)]
pub struct BatchNorm {
    /// `weight / sqrt(running_var + eps)`.
    pub scale: Vec<f64>,
    /// `bias - running_mean * scale`.
    pub shift: Vec<f64>,
}

impl BatchNorm {
    /// Folds this batch norm into a convolution whose weights are `[cout, rest]` row-major
    /// (PyTorch layout) with an optional bias; returns the new bias.
    pub fn fold_into(&self, weights: &mut [f32], bias: Option<&[f32]>) -> Vec<f32> {
        let cout = self.scale.len();
        let per_out = weights.len().checked_div(cout).unwrap_or(0);
        for (co, chunk) in weights.chunks_mut(per_out.max(1)).enumerate().take(cout) {
            let s = self.scale[co];
            for v in chunk {
                *v = (*v as f64 * s) as f32;
            }
        }
        (0..cout)
            .map(|co| {
                let b = bias.map_or(0.0, |b| b[co] as f64);
                (b * self.scale[co] + self.shift[co]) as f32
            })
            .collect()
    }
}

/// Counts gathered while reading weights.
#[derive(Clone, Copy, Debug, Default)]
pub struct WeightUsage {
    /// Trainable parameters (PyTorch `sum(p.numel())`).
    pub params: u64,
    /// Batch-norm running means and variances.
    pub bn_running_stats: u64,
    /// Bytes of all used tensors as stored in the file.
    pub file_bytes: u64,
}

/// Reads tensors for a builder, recording every problem.
pub struct WeightReader<'f> {
    file: &'f WeightFile,
    arch: String,
    rename: Box<dyn Fn(&str) -> String + 'f>,
    used: BTreeSet<String>,
    problems: Vec<TensorProblem>,
    usage: WeightUsage,
    eps: f64,
}

impl<'f> WeightReader<'f> {
    /// A reader of `file` for architecture `arch`. `rename` maps a canonical tensor name to
    /// the file's naming scheme (identity for canonical files). Reads `bn_eps` from the
    /// metadata (default [`PYTORCH_BN_EPS`]).
    pub fn new(
        file: &'f WeightFile,
        arch: &str,
        rename: impl Fn(&str) -> String + 'f,
    ) -> Result<WeightReader<'f>, Error> {
        let eps = match file.metadata().get("bn_eps") {
            None => PYTORCH_BN_EPS,
            Some(s) => match s.trim().parse::<f64>() {
                Ok(v) if v.is_finite() && v > 0.0 => v,
                _ => {
                    return Err(Error::InvalidConfig {
                        key: "bn_eps".into(),
                        reason: format!("{s:?} is not a positive finite number"),
                    })
                }
            },
        };
        Ok(WeightReader {
            file,
            arch: arch.to_string(),
            rename: Box::new(rename),
            used: BTreeSet::new(),
            problems: Vec::new(),
            usage: WeightUsage::default(),
            eps,
        })
    }

    /// The batch-norm epsilon in force.
    pub fn bn_eps(&self) -> f64 {
        self.eps
    }

    /// True when no problem has been recorded so far.
    pub fn ok(&self) -> bool {
        self.problems.is_empty()
    }

    /// Reads tensor `canonical` as finite f32 values, checking its shape against `expected`
    /// (`None` = any length on that axis). Counts it as trainable parameters.
    pub fn tensor(&mut self, canonical: &str, expected: &[Option<usize>]) -> Option<(Vec<f32>, Vec<usize>)> {
        let r = self.read(canonical, expected)?;
        self.usage.params += r.0.len() as u64;
        Some(r)
    }

    fn read(&mut self, canonical: &str, expected: &[Option<usize>]) -> Option<(Vec<f32>, Vec<usize>)> {
        let name = (self.rename)(canonical);
        let Some(t) = self.file.get(&name) else {
            self.problems.push(TensorProblem::Missing { tensor: name });
            return None;
        };
        self.used.insert(name.clone());
        let shape_ok = t.shape.len() == expected.len()
            && t.shape.iter().zip(expected).all(|(&d, e)| e.is_none_or(|e| e == d))
            && t.shape.iter().all(|&d| d > 0);
        if !shape_ok {
            self.problems.push(TensorProblem::Shape {
                tensor: name,
                expected: expected.to_vec(),
                found: t.shape.clone(),
            });
            return None;
        }
        if !matches!(t.dtype, DType::F32 | DType::F16 | DType::BF16) {
            self.problems.push(TensorProblem::Dtype {
                tensor: name,
                expected: "F32, F16 or BF16",
                found: t.dtype,
            });
            return None;
        }
        match t.to_f32() {
            Ok(v) => {
                if let Some(index) = v.iter().position(|x| !x.is_finite()) {
                    self.problems.push(TensorProblem::Value {
                        tensor: name,
                        index,
                        reason: format!("{} is not finite", v[index]),
                    });
                    return None;
                }
                self.usage.file_bytes += t.data.len() as u64;
                Some((v, t.shape.clone()))
            }
            Err(e) => {
                self.problems.push(TensorProblem::Value { tensor: name, index: 0, reason: e.to_string() });
                None
            }
        }
    }

    /// The shape the file gives tensor `canonical`, if it holds it (nothing is checked).
    pub fn shape_of(&self, canonical: &str) -> Option<Vec<usize>> {
        self.file.get(&(self.rename)(canonical)).map(|t| t.shape.clone())
    }

    /// Reads batch norm `prefix.{weight,bias,running_mean,running_var}` of `c` channels
    /// (`None`: width unknown because an earlier tensor was unusable; the tensors are still
    /// checked for presence, and `None` is returned).
    pub fn batch_norm(&mut self, prefix: &str, c: Option<usize>) -> Option<BatchNorm> {
        let shape = [c];
        let w = self.tensor(&format!("{prefix}.weight"), &shape);
        let b = self.tensor(&format!("{prefix}.bias"), &shape);
        let m = self.read(&format!("{prefix}.running_mean"), &shape);
        let v = self.read(&format!("{prefix}.running_var"), &shape);
        self.usage.bn_running_stats += 2 * c.unwrap_or(0) as u64;
        // Accepted as saved by PyTorch, never read.
        let nbt = (self.rename)(&format!("{prefix}.num_batches_tracked"));
        if self.file.get(&nbt).is_some() {
            self.used.insert(nbt);
        }
        let (w, b, m, v, c) = (w?.0, b?.0, m?.0, v?.0, c?);
        if let Some(index) = v.iter().position(|&x| x < 0.0) {
            self.problems.push(TensorProblem::Value {
                tensor: (self.rename)(&format!("{prefix}.running_var")),
                index,
                reason: format!("negative variance {}", v[index]),
            });
            return None;
        }
        let scale: Vec<f64> = (0..c).map(|i| w[i] as f64 / (v[i] as f64 + self.eps).sqrt()).collect();
        let shift = (0..c).map(|i| b[i] as f64 - m[i] as f64 * scale[i]).collect();
        Some(BatchNorm { scale, shift })
    }

    /// Ends reading: an error listing every problem and every unused tensor, or the counts.
    pub fn finish(mut self) -> Result<WeightUsage, Error> {
        for name in self.file.names() {
            if !self.used.contains(name) && !name.ends_with("num_batches_tracked") {
                self.problems.push(TensorProblem::Unexpected { tensor: name.to_string() });
            }
        }
        if self.problems.is_empty() {
            Ok(self.usage)
        } else {
            Err(Error::WeightMismatch { arch: self.arch, problems: self.problems })
        }
    }
}
