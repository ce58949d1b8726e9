//! N-D value shapes with a named layout.

use std::fmt;

/// How the axes of a value are laid out in memory (row-major, channels last).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Layout {
    /// Images `[n, h, w, c]`.
    Nhwc,
    /// Clips `[n, t, h, w, c]` (frames of images).
    Nthwc,
    /// Sequences `[n, t, c]` (tokens or time steps of `c` features).
    Ntc,
    /// Vectors `[n, c]` (pooled features, logits).
    Nc,
}

impl Layout {
    /// Number of axes.
    pub fn rank(self) -> usize {
        match self {
            Layout::Nhwc => 4,
            Layout::Nthwc => 5,
            Layout::Ntc => 3,
            Layout::Nc => 2,
        }
    }

    /// Lower-case name (`nhwc`, `nthwc`, `ntc`, `nc`).
    pub fn name(self) -> &'static str {
        match self {
            Layout::Nhwc => "nhwc",
            Layout::Nthwc => "nthwc",
            Layout::Ntc => "ntc",
            Layout::Nc => "nc",
        }
    }

    /// The axes of the API-edge tensor for this layout: channels-first for images and
    /// clips (`[N, C, H, W]`, `[N, T, C, H, W]`, as PyTorch takes them), as stored otherwise.
    pub fn api_axes(self) -> &'static str {
        match self {
            Layout::Nhwc => "[N, C, H, W]",
            Layout::Nthwc => "[N, T, C, H, W]",
            Layout::Ntc => "[N, T, C]",
            Layout::Nc => "[N, C]",
        }
    }
}

/// The shape of a value: a layout and its axis lengths.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Shape {
    layout: Layout,
    dims: [usize; 5],
}

impl Shape {
    /// An image batch `[n, h, w, c]`.
    pub fn nhwc(n: usize, h: usize, w: usize, c: usize) -> Shape {
        Shape { layout: Layout::Nhwc, dims: [n, h, w, c, 0] }
    }

    /// A clip batch `[n, t, h, w, c]`.
    pub fn nthwc(n: usize, t: usize, h: usize, w: usize, c: usize) -> Shape {
        Shape { layout: Layout::Nthwc, dims: [n, t, h, w, c] }
    }

    /// A sequence batch `[n, t, c]`.
    pub fn ntc(n: usize, t: usize, c: usize) -> Shape {
        Shape { layout: Layout::Ntc, dims: [n, t, c, 0, 0] }
    }

    /// A vector batch `[n, c]`.
    pub fn nc(n: usize, c: usize) -> Shape {
        Shape { layout: Layout::Nc, dims: [n, c, 0, 0, 0] }
    }

    /// A shape of `layout` from its axis lengths (`None` if the count is not the rank).
    pub fn from_dims(layout: Layout, dims: &[usize]) -> Option<Shape> {
        if dims.len() != layout.rank() {
            return None;
        }
        let mut d = [0; 5];
        d[..dims.len()].copy_from_slice(dims);
        Some(Shape { layout, dims: d })
    }

    /// The layout.
    pub fn layout(&self) -> Layout {
        self.layout
    }

    /// The axis lengths, in layout order.
    pub fn dims(&self) -> &[usize] {
        &self.dims[..self.layout.rank()]
    }

    /// Batch (axis 0).
    pub fn n(&self) -> usize {
        self.dims[0]
    }

    /// Channels (the last axis).
    pub fn c(&self) -> usize {
        self.dims[self.layout.rank() - 1]
    }

    /// Time steps or tokens (1 for images and vectors).
    pub fn t(&self) -> usize {
        match self.layout {
            Layout::Nthwc | Layout::Ntc => self.dims[1],
            Layout::Nhwc | Layout::Nc => 1,
        }
    }

    /// Rows of an image or frame (tokens for sequences, 1 for vectors).
    pub fn h(&self) -> usize {
        match self.layout {
            Layout::Nhwc => self.dims[1],
            Layout::Nthwc => self.dims[2],
            Layout::Ntc => self.dims[1],
            Layout::Nc => 1,
        }
    }

    /// Columns of an image or frame (1 for sequences and vectors).
    pub fn w(&self) -> usize {
        match self.layout {
            Layout::Nhwc => self.dims[2],
            Layout::Nthwc => self.dims[3],
            Layout::Ntc | Layout::Nc => 1,
        }
    }

    /// Element count, or `None` when it overflows.
    pub fn checked_numel(&self) -> Option<usize> {
        self.dims().iter().try_fold(1usize, |a, &d| a.checked_mul(d))
    }

    /// Element count (the planner has checked it does not overflow).
    pub fn numel(&self) -> usize {
        self.dims().iter().product()
    }

    /// Elements of one batch item.
    pub fn image_len(&self) -> usize {
        self.dims()[1..].iter().product()
    }

    /// Positions (elements over channels): pixels, frames x pixels, or tokens, all items.
    pub fn rows(&self) -> usize {
        self.dims()[..self.layout.rank() - 1].iter().product()
    }

    /// The same axes with the channel count replaced.
    pub fn with_c(mut self, c: usize) -> Shape {
        self.dims[self.layout.rank() - 1] = c;
        self
    }

    /// The axes as the API-edge tensor has them: channels-first for images and clips.
    pub fn api_dims(&self) -> Vec<usize> {
        let d = self.dims();
        match self.layout {
            Layout::Nhwc => vec![d[0], d[3], d[1], d[2]],
            Layout::Nthwc => vec![d[0], d[1], d[4], d[2], d[3]],
            Layout::Ntc | Layout::Nc => d.to_vec(),
        }
    }

    /// The engine shape of an API-edge tensor of `layout` (inverse of [`Shape::api_dims`]).
    pub fn from_api_dims(layout: Layout, d: &[usize]) -> Option<Shape> {
        if d.len() != layout.rank() {
            return None;
        }
        Some(match layout {
            Layout::Nhwc => Shape::nhwc(d[0], d[2], d[3], d[1]),
            Layout::Nthwc => Shape::nthwc(d[0], d[1], d[3], d[4], d[2]),
            Layout::Ntc => Shape::ntc(d[0], d[1], d[2]),
            Layout::Nc => Shape::nc(d[0], d[1]),
        })
    }

    /// The axes after the batch, joined by `x` (`112x112x32`), for tables.
    pub fn item_string(&self) -> String {
        self.dims()[1..].iter().map(|d| d.to_string()).collect::<Vec<_>>().join("x")
    }
}

impl fmt::Debug for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}{:?}", self.layout.name(), self.dims())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accessors_follow_the_layout() {
        let s = Shape::nhwc(2, 7, 5, 3);
        assert_eq!((s.n(), s.h(), s.w(), s.c(), s.t()), (2, 7, 5, 3, 1));
        assert_eq!((s.numel(), s.image_len(), s.rows()), (210, 105, 70));
        let q = Shape::ntc(4, 9, 16);
        assert_eq!((q.n(), q.t(), q.h(), q.w(), q.c(), q.rows()), (4, 9, 9, 1, 16, 36));
        let v = Shape::nthwc(1, 5, 4, 4, 8);
        assert_eq!((v.t(), v.h(), v.w(), v.c(), v.image_len()), (5, 4, 4, 8, 640));
        assert_eq!(Shape::nc(3, 4).dims(), &[3, 4]);
        assert_eq!(Shape::from_dims(Layout::Ntc, &[1, 2]), None);
        assert_eq!(Shape::from_dims(Layout::Ntc, &[1, 2, 3]), Some(Shape::ntc(1, 2, 3)));
        assert_eq!(Shape::nhwc(usize::MAX, 2, 1, 1).checked_numel(), None);
        assert_eq!(format!("{:?}", Shape::nc(1, 4)), "nc[1, 4]");
        assert_eq!(Shape::nhwc(1, 112, 112, 32).item_string(), "112x112x32");
        for s in [Shape::nhwc(2, 7, 5, 3), Shape::nthwc(1, 5, 4, 6, 8), Shape::ntc(4, 9, 16), Shape::nc(3, 4)]
        {
            assert_eq!(Shape::from_api_dims(s.layout(), &s.api_dims()), Some(s));
        }
        assert_eq!(Shape::nhwc(2, 7, 5, 3).api_dims(), [2, 3, 7, 5]);
    }
}
