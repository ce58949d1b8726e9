//! Explicit per-side padding.

/// Zero padding of a 2-D convolution or pooling window, one amount per side.
///
/// PyTorch symmetric padding is `Pad4::same(k / 2)`; TF "SAME" padding may be
/// asymmetric (for example `top = 0, bottom = 1` for a 3x3 stride-2 conv on an even input).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct Pad4 {
    /// Rows added above the input.
    pub top: usize,
    /// Rows added below the input.
    pub bottom: usize,
    /// Columns added left of the input.
    pub left: usize,
    /// Columns added right of the input.
    pub right: usize,
}

impl Pad4 {
    /// The same amount on all four sides.
    pub const fn same(p: usize) -> Self {
        Pad4 { top: p, bottom: p, left: p, right: p }
    }

    /// TF "SAME" padding for one input of `h x w`, kernel `kh x kw`, stride `sh x sw`.
    pub fn tf_same(h: usize, w: usize, kh: usize, kw: usize, sh: usize, sw: usize) -> Self {
        fn axis(n: usize, k: usize, s: usize) -> (usize, usize) {
            let out = n.div_ceil(s);
            let total = ((out.saturating_sub(1)) * s + k).saturating_sub(n);
            (total / 2, total - total / 2)
        }
        let (top, bottom) = axis(h, kh, sh);
        let (left, right) = axis(w, kw, sw);
        Pad4 { top, bottom, left, right }
    }
}

/// Output length of one convolution axis: `floor((n + before + after - k) / s) + 1`,
/// or `None` when the padded input is shorter than the kernel or `s == 0`.
pub fn conv_out_len(n: usize, k: usize, s: usize, before: usize, after: usize) -> Option<usize> {
    if s == 0 || k == 0 {
        return None;
    }
    let padded = n.checked_add(before)?.checked_add(after)?;
    if padded < k {
        return None;
    }
    Some((padded - k) / s + 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tf_same_even_stride2_pads_after_only() {
        assert_eq!(Pad4::tf_same(224, 224, 3, 3, 2, 2), Pad4 { top: 0, bottom: 1, left: 0, right: 1 });
        assert_eq!(Pad4::tf_same(7, 7, 3, 3, 2, 2), Pad4::same(1));
        assert_eq!(Pad4::tf_same(7, 7, 3, 3, 1, 1), Pad4::same(1));
    }

    #[test]
    fn out_len() {
        assert_eq!(conv_out_len(224, 3, 2, 1, 1), Some(112));
        assert_eq!(conv_out_len(7, 3, 2, 1, 1), Some(4));
        assert_eq!(conv_out_len(1, 3, 1, 0, 0), None);
        assert_eq!(conv_out_len(5, 3, 0, 0, 0), None);
    }
}
