//! Fusion of expand → depthwise → project chains into band-by-band steps.

use super::{Plan, Step, StepKind, ALIGN};
use crate::graph::{ConvWeights, Graph, Op, ValueId};
use crate::op::conv::ConvGeom;
use crate::op::fused_ir::FusedIr;
use crate::op::Geom;

/// Most bytes of expanded rows a band aims for (tuned on a 2 MB L2, which also holds the two
/// weight matrices).
const FUSED_BAND_MAX: usize = 384 * 1024;

/// Bytes of expanded rows a band aims for on this machine: 3/8 of the per-core L2, at most
/// [`FUSED_BAND_MAX`]. AMD EPYC Zen 3 (512 KiB L2), MobileNetV2 224 f32 1 thread, seven
/// alternating rounds of 150-200 runs on a shared machine: 384 KiB bands 7.77-8.26 ms median
/// (mean 7.96), 192 KiB 7.50-8.01 (mean 7.72), 96 KiB 7.86-8.13: about 3%, near the noise.
/// Machines with 1 MiB or more keep 384 KiB.
fn fused_band_bytes() -> usize {
    static BYTES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *BYTES
        .get_or_init(|| l2_bytes().map_or(FUSED_BAND_MAX, |l2| (l2 / 8 * 3).clamp(64 * 1024, FUSED_BAND_MAX)))
}

/// The level-2 cache of CPU 0 as Linux reports it (`/sys/devices/system/cpu/cpu0/cache`), or
/// `None` where it cannot be read (another OS, a sandbox): the caller falls back to a default.
fn l2_bytes() -> Option<usize> {
    let dir = std::path::Path::new("/sys/devices/system/cpu/cpu0/cache");
    for entry in std::fs::read_dir(dir).ok()?.flatten() {
        let read = |f: &str| std::fs::read_to_string(entry.path().join(f)).ok();
        if read("level")?.trim() != "2" || read("type").is_some_and(|t| t.trim() == "Instruction") {
            continue;
        }
        return parse_cache_size(read("size")?.trim());
    }
    None
}

/// `"512K"`, `"2048K"`, `"2M"` or a plain byte count to bytes.
fn parse_cache_size(s: &str) -> Option<usize> {
    let (num, mult) = match s.as_bytes().last()? {
        b'K' | b'k' => (&s[..s.len() - 1], 1024),
        b'M' | b'm' => (&s[..s.len() - 1], 1024 * 1024),
        _ => (s, 1),
    };
    num.parse::<usize>().ok()?.checked_mul(mult).filter(|&b| b > 0)
}

impl Plan {
    /// Fuses expand → depthwise → project chains whose intermediate values have no other
    /// reader, for a session running `threads` threads. With several threads a block is
    /// fused only when its map has at least 7 output rows per thread (each segment
    /// recomputes the expanded rows it shares with its neighbour; MobileNetV2's 14x14 blocks
    /// run 2-5% faster fused at 2 threads, its 7x7 ones do not).
    pub fn fused(self, graph: &Graph, threads: usize) -> Plan {
        self.fused_segments(graph, threads, 0)
    }

    /// [`Plan::fused`] with `segments` parallel segments per fused block (0: one per thread).
    pub fn fused_segments(mut self, graph: &Graph, threads: usize, segments: usize) -> Plan {
        let candidates = fusion_candidates(graph);
        let mut steps = Vec::with_capacity(self.steps.len());
        let mut scratch_needed = 0usize;
        let mut fused_at = Vec::new();
        let mut i = 0;
        while i < self.steps.len() {
            // Steps map one to one onto nodes until the first fusion.
            let fusable = i + 2 < self.steps.len()
                && candidates.contains(&self.steps[i].node)
                && self.steps[i + 1].node == self.steps[i].node + 1
                && self.steps[i + 2].node == self.steps[i].node + 2;
            let dw_shape = match self.steps.get(i + 1).map(|s| s.kind) {
                Some(StepKind::Op(Geom::Conv(ConvGeom::Depthwise(d, _)))) if fusable => Some(d),
                _ => None,
            };
            let images = self.steps[i].in_shape.n();
            let rows = dw_shape.map_or(0, |d| d.oh * images);
            match dw_shape {
                Some(d) if threads <= 1 || rows >= 7 * threads => {
                    let segments = if segments > 0 { segments } else { threads.max(1) };
                    let band_in = fused_band_bytes() / (4 * d.w * d.c * d.sh).max(1);
                    let band = band_in.clamp(1, d.oh);
                    let e_rows = (band - 1) * d.sh + d.kh;
                    let per_segment = (e_rows * d.w * d.c + band * d.ow * d.c).div_ceil(ALIGN) * ALIGN;
                    scratch_needed = scratch_needed.max(per_segment * segments);
                    let (a, c) = (&self.steps[i], &self.steps[i + 2]);
                    let mut inputs = vec![a.inputs[0].clone()];
                    inputs.extend(c.inputs.get(1).cloned());
                    fused_at.push(steps.len());
                    steps.push(Step {
                        node: c.node,
                        kind: StepKind::Fused(FusedIr {
                            expand: a.node,
                            expand_conv: match a.kind {
                                StepKind::Op(Geom::Conv(ConvGeom::Direct(cs, _))) => Some(cs),
                                _ => None,
                            },
                            dw: self.steps[i + 1].node,
                            project: c.node,
                            dw_shape: d,
                            images,
                            in_image_len: a.in_shape.image_len(),
                            band,
                            segments,
                            per_segment,
                        }),
                        inputs,
                        output: c.output.clone(),
                        in_shape: a.in_shape,
                        out_shape: c.out_shape,
                        macs: a.macs + self.steps[i + 1].macs + c.macs,
                        attn_macs: 0,
                        scratch: 0..0,
                        state: 0..0,
                    });
                    i += 3;
                }
                _ => {
                    steps.push(self.steps[i].clone());
                    i += 1;
                }
            }
        }
        // One scratch region after everything else, shared by the fused steps (they run one
        // after the other).
        let start = self.arena_len.div_ceil(ALIGN) * ALIGN;
        for &k in &fused_at {
            steps[k].scratch = start..start + scratch_needed;
        }
        if scratch_needed > 0 {
            self.arena_len = start + scratch_needed;
        }
        self.steps = steps;
        self
    }
}

/// Start nodes of expand (1x1) → depthwise → project (1x1) chains whose intermediate values
/// have no other reader and are not the graph output.
pub fn fusion_candidates(graph: &Graph) -> Vec<usize> {
    let mut readers = vec![0usize; graph.num_values];
    for node in &graph.nodes {
        for v in &node.inputs {
            readers[v.0] += 1;
        }
    }
    let conv = |i: usize| match &graph.nodes[i].op {
        Op::Conv(c) => Some(c),
        _ => None,
    };
    // Any activation of the expansion and the depthwise step is applied inside the band; a
    // projection with a non-clamp activation (SiLU) is not fused (as before activations were
    // an enum: the same fusion decisions for MobileNetV2 and MobileViT).
    let plain = |i: usize| conv(i).is_some_and(|c| c.act.is_clamp());
    // A dense (non-grouped) convolution such as the stem can feed the band too: its kernel
    // computes any range of output rows from the whole input image.
    let dense =
        |i: usize| conv(i).is_some_and(|c| matches!(c.weights, ConvWeights::General(_)) && c.groups == 1);
    let pointwise = |i: usize| conv(i).is_some_and(|c| matches!(c.weights, ConvWeights::Pointwise(_)));
    let depthwise = |i: usize| conv(i).is_some_and(|c| matches!(c.weights, ConvWeights::Depthwise(_)));
    let outputs: Vec<ValueId> = graph.outputs().iter().map(|o| o.1).collect();
    (0..graph.nodes.len().saturating_sub(2))
        .filter(|&i| {
            let (na, nb, nc) = (&graph.nodes[i], &graph.nodes[i + 1], &graph.nodes[i + 2]);
            (pointwise(i) || dense(i))
                && depthwise(i + 1)
                && pointwise(i + 2)
                && plain(i + 2)
                && na.inputs.len() == 1
                && nb.inputs.len() == 1
                && nb.inputs[0] == na.output
                && nc.inputs[0] == nb.output
                && readers[na.output.0] == 1
                && readers[nb.output.0] == 1
                && !outputs.contains(&na.output)
                && !outputs.contains(&nb.output)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cache_sizes_parse_as_linux_writes_them() {
        assert_eq!(parse_cache_size("512K"), Some(512 * 1024));
        assert_eq!(parse_cache_size("2048K"), Some(2 * 1024 * 1024));
        assert_eq!(parse_cache_size("2M"), Some(2 * 1024 * 1024));
        assert_eq!(parse_cache_size("65536"), Some(65536));
        for bad in ["", "K", "0K", "-1K", "12Q", "99999999999999999999M"] {
            assert_eq!(parse_cache_size(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn band_bytes_stay_in_range() {
        let b = fused_band_bytes();
        assert!((64 * 1024..=FUSED_BAND_MAX).contains(&b), "{b}");
    }
}
