//! Element-wise activations fused into kernel epilogues.

/// An activation applied to each output element after bias (and before any residual add).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Activation {
    /// Identity.
    None,
    /// `max(x, 0)`.
    Relu,
    /// `min(max(x, 0), 6)`.
    Relu6,
}

impl Activation {
    /// The clamp bounds `(lo, hi)` this activation is equivalent to.
    pub fn bounds(self) -> (f32, f32) {
        match self {
            Activation::None => (f32::NEG_INFINITY, f32::INFINITY),
            Activation::Relu => (0.0, f32::INFINITY),
            Activation::Relu6 => (0.0, 6.0),
        }
    }

    /// Applies the activation to one value. NaN propagates.
    #[inline]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::None => x,
            // Written so that NaN stays NaN (f32::max would turn NaN into 0).
            Activation::Relu => {
                if x < 0.0 {
                    0.0
                } else {
                    x
                }
            }
            // f32::clamp keeps NaN and -0.0, like the comparisons above.
            Activation::Relu6 => x.clamp(0.0, 6.0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relu6_clamps_and_propagates_nan() {
        assert_eq!(Activation::Relu6.apply(-1.0), 0.0);
        assert_eq!(Activation::Relu6.apply(3.5), 3.5);
        assert_eq!(Activation::Relu6.apply(7.0), 6.0);
        assert!(Activation::Relu6.apply(f32::NAN).is_nan());
        assert!(Activation::Relu.apply(f32::NAN).is_nan());
        assert_eq!(Activation::Relu.apply(f32::INFINITY), f32::INFINITY);
    }
}
