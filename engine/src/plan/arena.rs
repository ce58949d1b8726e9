//! First-fit allocation of value ranges in one arena; freed blocks are reused.

use std::ops::Range;

/// Arena ranges start on multiples of this many elements (64 bytes of f32).
pub(crate) const ALIGN: usize = 16;

/// First-fit allocator over one arena.
#[derive(Default)]
pub(crate) struct Arena {
    /// Free blocks `(start, len)`, sorted by start.
    free: Vec<(usize, usize)>,
    /// Length so far.
    pub(crate) len: usize,
}

impl Arena {
    /// A range of at least `n` elements, aligned.
    pub(crate) fn alloc(&mut self, n: usize) -> Range<usize> {
        let n = n.div_ceil(ALIGN) * ALIGN;
        if let Some(i) = self.free.iter().position(|&(_, l)| l >= n) {
            let (s, l) = self.free[i];
            if l == n {
                self.free.remove(i);
            } else {
                self.free[i] = (s + n, l - n);
            }
            return s..s + n;
        }
        // Grow: extend a free block that ends at the arena's end, if any.
        if let Some(&(s, l)) = self.free.last() {
            if s + l == self.len {
                self.free.pop();
                self.len = s + n;
                return s..s + n;
            }
        }
        let s = self.len;
        self.len += n;
        s..s + n
    }

    /// Returns `r` to the free list, merging neighbours.
    pub(crate) fn release(&mut self, r: Range<usize>) {
        let pos = self.free.partition_point(|&(s, _)| s < r.start);
        self.free.insert(pos, (r.start, r.len()));
        let mut merged: Vec<(usize, usize)> = Vec::with_capacity(self.free.len());
        for &(s, l) in &self.free {
            match merged.last_mut() {
                Some((ms, ml)) if *ms + *ml == s => *ml += l,
                _ => merged.push((s, l)),
            }
        }
        self.free = merged;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn freed_ranges_are_reused_and_merged() {
        let mut a = Arena::default();
        let x = a.alloc(10);
        let y = a.alloc(20);
        assert_eq!((x.clone(), y.clone()), (0..16, 16..48));
        a.release(x);
        assert_eq!(a.alloc(16), 0..16);
        a.release(0..16);
        a.release(y);
        // Merged into one block: a larger request fits without growing.
        assert_eq!(a.alloc(40), 0..48);
        assert_eq!(a.len, 48);
    }
}
