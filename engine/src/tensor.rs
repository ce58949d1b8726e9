//! A minimal owned float32 tensor for the API edge.

use crate::error::Error;

/// A dense row-major float32 tensor (NCHW at the API edge).
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    shape: Vec<usize>,
    data: Vec<f32>,
}

impl Tensor {
    /// Wraps `data` with `shape`; the element count must match.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Result<Tensor, Error> {
        let numel = shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
        match numel {
            Some(n) if n == data.len() => Ok(Tensor { shape, data }),
            _ => Err(Error::InputShape {
                expected: format!("{} elements", data.len()),
                found: shape,
                reason: "element count does not match the shape".into(),
            }),
        }
    }

    /// A tensor of zeros.
    pub fn zeros(shape: Vec<usize>) -> Tensor {
        let n = shape.iter().product();
        Tensor { shape, data: vec![0.0; n] }
    }

    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// The values, row-major.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// The values, mutable.
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    /// Consumes the tensor, returning its values.
    pub fn into_data(self) -> Vec<f32> {
        self.data
    }
}
