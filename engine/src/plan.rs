//! Execution plans: shapes, kernel geometry and arena offsets for one input size.
//!
//! A plan is built once per (batch, height, width). Every activation gets a fixed range of
//! one arena, assigned by liveness (a value's range is reused once its last reader ran), so a
//! steady-state run allocates nothing.

use crate::error::Error;
use crate::graph::{Graph, Op, ValueId};
use stairnet_ops::f32::conv::ConvShape;
use stairnet_ops::f32::dwconv::DwShape;
use stairnet_ops::pad::conv_out_len;
use std::ops::Range;

/// Arena ranges start on multiples of this many floats (64 bytes).
const ALIGN: usize = 16;

/// NHWC shape of a value.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    /// Batch.
    pub n: usize,
    /// Rows.
    pub h: usize,
    /// Columns.
    pub w: usize,
    /// Channels.
    pub c: usize,
}

impl Shape {
    /// Element count.
    pub fn numel(&self) -> usize {
        self.n * self.h * self.w * self.c
    }

    /// Elements of one image.
    pub fn image_len(&self) -> usize {
        self.h * self.w * self.c
    }
}

/// Geometry of one node, resolved for the plan's input size.
#[derive(Clone, Copy, Debug)]
pub enum StepGeom {
    /// GEMM with `m` rows (batch and pixels folded).
    Gemm {
        /// Rows.
        m: usize,
    },
    /// Depthwise convolution per image.
    Depthwise(DwShape),
    /// General convolution per image.
    Conv(ConvShape),
    /// Global average pooling.
    Pool {
        /// Pixels per image.
        hw: usize,
    },
    /// Row-wise op (layer norm) over `rows` rows.
    Rows {
        /// Rows.
        rows: usize,
    },
    /// Attention over `seqs` sequences of `n` tokens of width `d`.
    Attention {
        /// Sequences.
        seqs: usize,
        /// Tokens per sequence.
        n: usize,
        /// Model width (`qkv` has `3d` channels).
        d: usize,
        /// Heads.
        heads: usize,
    },
    /// Data movement defined by the input and output shapes (unfold, fold, resize, concat).
    Map,
    /// Expand (1x1) → depthwise → project (1x1) run band by band in scratch.
    FusedIr(FusedIr),
}

/// A fused inverted-residual block: the expanded and depthwise tensors never leave a band
/// of scratch (sized for L2), instead of going through memory whole.
#[derive(Clone, Copy, Debug)]
pub struct FusedIr {
    /// Node of the first convolution: a 1x1 expansion, or a dense convolution (the stem).
    pub expand: usize,
    /// Geometry of the first convolution when it is a dense convolution (`None`: 1x1).
    pub expand_conv: Option<ConvShape>,
    /// Node of the depthwise convolution.
    pub dw: usize,
    /// Node of the 1x1 projection.
    pub project: usize,
    /// The depthwise geometry over a whole image.
    pub dw_shape: DwShape,
    /// Output rows per band.
    pub band: usize,
    /// Parallel segments (each with its own scratch and carried-over rows).
    pub segments: usize,
    /// Scratch floats per segment.
    pub per_segment: usize,
}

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

/// One step of a plan.
#[derive(Clone, Debug)]
pub struct Step {
    /// Index of the node in the graph.
    pub node: usize,
    /// Resolved geometry.
    pub geom: StepGeom,
    /// Arena ranges of the inputs, in the node's input order.
    pub inputs: Vec<Range<usize>>,
    /// Arena range of the output.
    pub output: Range<usize>,
    /// Input shape (first input).
    pub in_shape: Shape,
    /// Output shape.
    pub out_shape: Shape,
    /// Multiply-accumulates of this step (convolutions and linear layers).
    pub macs: u64,
    /// Multiply-accumulates of attention matrix products (counted apart, as
    /// ARCHITECTURES.md does).
    pub attn_macs: u64,
    /// Arena range of scratch space used only during this step.
    pub scratch: Range<usize>,
}

/// A plan for one input size.
#[derive(Clone, Debug)]
pub struct Plan {
    /// Input shape (NHWC).
    pub input_shape: Shape,
    /// Steps in execution order.
    pub steps: Vec<Step>,
    /// Arena range of the graph input.
    pub input: Range<usize>,
    /// Arena range of the graph output.
    pub output: Range<usize>,
    /// Shape of the graph output.
    pub output_shape: Shape,
    /// Total arena length in floats.
    pub arena_len: usize,
    /// Shapes of every value.
    pub shapes: Vec<Shape>,
    /// Whether each value is a token sequence `[sequences, tokens, 1, d]` rather than a map.
    pub tokens: Vec<bool>,
}

fn bad_input(input: Shape, reason: String) -> Error {
    Error::InputShape {
        expected: "an image large enough for every layer".into(),
        found: vec![input.n, input.c, input.h, input.w],
        reason,
    }
}

/// First-fit allocator over one arena; freed blocks are reused.
struct Arena {
    /// Free blocks `(start, len)`, sorted by start.
    free: Vec<(usize, usize)>,
    len: usize,
}

impl Arena {
    fn alloc(&mut self, n: usize) -> Range<usize> {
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

    fn release(&mut self, r: Range<usize>) {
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

impl Plan {
    /// Builds the plan of `graph` for an NHWC input `n x h x w x graph.input_channels`.
    pub fn new(graph: &Graph, n: usize, h: usize, w: usize) -> Result<Plan, Error> {
        Plan::build(graph, n, h, w, true)
    }

    /// Like [`Plan::new`] without keeping the inputs of fusable blocks live for
    /// [`Plan::fused`] (a smaller arena, for plans that are never fused).
    pub fn unfusable(graph: &Graph, n: usize, h: usize, w: usize) -> Result<Plan, Error> {
        Plan::build(graph, n, h, w, false)
    }

    fn build(graph: &Graph, n: usize, h: usize, w: usize, fusable: bool) -> Result<Plan, Error> {
        let input_shape = Shape { n, h, w, c: graph.input_channels };
        if n == 0 || h == 0 || w == 0 {
            return Err(bad_input(input_shape, "batch, height and width must be at least 1".into()));
        }
        let mut shapes: Vec<Option<Shape>> = vec![None; graph.num_values];
        let mut tokens = vec![false; graph.num_values];
        shapes[Graph::INPUT.0] = Some(input_shape);

        // Last reader of every value, so its range can be reused afterwards.
        let mut last_use = vec![0usize; graph.num_values];
        for (i, node) in graph.nodes.iter().enumerate() {
            for v in &node.inputs {
                last_use[v.0] = i;
            }
        }
        last_use[graph.output.0] = usize::MAX;
        // A block that may be fused reads its input until its projection has written the
        // output, so the input must stay live that long.
        for i in fusion_candidates(graph).into_iter().filter(|_| fusable) {
            let x = graph.nodes[i].inputs[0];
            last_use[x.0] = last_use[x.0].max(i + 2);
        }

        let mut arena = Arena { free: Vec::new(), len: 0 };
        let mut ranges: Vec<Option<Range<usize>>> = vec![None; graph.num_values];
        let numel = |s: Shape| -> Result<usize, Error> {
            s.n.checked_mul(s.h)
                .and_then(|v| v.checked_mul(s.w))
                .and_then(|v| v.checked_mul(s.c))
                .filter(|&v| v <= isize::MAX as usize / 8)
                .ok_or_else(|| bad_input(input_shape, "activation size overflows".into()))
        };
        ranges[Graph::INPUT.0] = Some(arena.alloc(numel(input_shape)?));

        let mut steps = Vec::with_capacity(graph.nodes.len());
        for (i, node) in graph.nodes.iter().enumerate() {
            let get = |v: ValueId| -> Result<(Shape, Range<usize>), Error> {
                match (shapes.get(v.0).copied().flatten(), ranges.get(v.0).cloned().flatten()) {
                    (Some(s), Some(r)) => Ok((s, r)),
                    _ => Err(Error::InvalidConfig {
                        key: node.name.clone(),
                        reason: "graph reads a value before it is written".into(),
                    }),
                }
            };
            let (x, _) = get(*node.inputs.first().ok_or_else(|| Error::InvalidConfig {
                key: node.name.clone(),
                reason: "node has no input".into(),
            })?)?;
            let mut attn_macs = 0u64;
            let mut scratch_len = 0usize;
            let is_tokens = match &node.op {
                Op::Unfold2x2 => true,
                Op::Fold2x2 { .. } | Op::GlobalAvgPool | Op::Dense(_) => false,
                _ => tokens[node.inputs[0].0],
            };
            let shape_of = |v: ValueId| shapes.get(v.0).copied().flatten();
            let bad_config = |reason: String| Error::InvalidConfig { key: node.name.clone(), reason };
            let (geom, out, macs) = match &node.op {
                Op::Conv(c) => {
                    if x.c != c.cin {
                        return Err(Error::InvalidConfig {
                            key: node.name.clone(),
                            reason: format!("expects {} input channels, gets {}", c.cin, x.c),
                        });
                    }
                    let (kh, kw) = c.kernel;
                    let (sh, sw) = c.stride;
                    let pad = c.pad.resolve(x.h, x.w, kh, kw, sh, sw);
                    let oh = conv_out_len(x.h, kh, sh, pad.top, pad.bottom);
                    let ow = conv_out_len(x.w, kw, sw, pad.left, pad.right);
                    let (Some(oh), Some(ow)) = (oh, ow) else {
                        return Err(bad_input(
                            input_shape,
                            format!(
                                "layer {} gets a {}x{} map, smaller than its kernel",
                                node.name, x.h, x.w
                            ),
                        ));
                    };
                    let out = Shape { n: x.n, h: oh, w: ow, c: c.cout };
                    let macs = (out.numel() as u64) * (kh * kw * (c.cin / c.groups)) as u64;
                    let geom = match &c.weights {
                        crate::graph::ConvWeights::Pointwise(_) => StepGeom::Gemm { m: x.n * x.h * x.w },
                        crate::graph::ConvWeights::Hybrid(_) => {
                            // The input quantized to int8, four values per arena float.
                            scratch_len = x.image_len().div_ceil(4);
                            StepGeom::Gemm { m: x.n * x.h * x.w }
                        }
                        crate::graph::ConvWeights::Depthwise(_) => StepGeom::Depthwise(DwShape {
                            h: x.h,
                            w: x.w,
                            c: x.c,
                            kh,
                            kw,
                            sh,
                            sw,
                            pad,
                            oh,
                            ow,
                        }),
                        crate::graph::ConvWeights::General(_) => StepGeom::Conv(ConvShape {
                            h: x.h,
                            w: x.w,
                            cin: c.cin,
                            cout: c.cout,
                            groups: c.groups,
                            kh,
                            kw,
                            sh,
                            sw,
                            pad,
                            oh,
                            ow,
                        }),
                    };
                    if let Some(r) = node.inputs.get(1) {
                        let (rs, _) = get(*r)?;
                        if rs != out {
                            return Err(Error::InvalidConfig {
                                key: node.name.clone(),
                                reason: format!("residual shape {rs:?} differs from output {out:?}"),
                            });
                        }
                    }
                    (geom, out, macs)
                }
                Op::GlobalAvgPool => {
                    (StepGeom::Pool { hw: x.h * x.w }, Shape { n: x.n, h: 1, w: 1, c: x.c }, 0)
                }
                Op::Dense(d) => {
                    if x.h * x.w * x.c != d.k {
                        return Err(Error::InvalidConfig {
                            key: node.name.clone(),
                            reason: format!("expects {} features, gets {}", d.k, x.h * x.w * x.c),
                        });
                    }
                    if d.hybrid.is_some() {
                        scratch_len = d.k.div_ceil(4);
                    }
                    (
                        StepGeom::Gemm { m: x.n },
                        Shape { n: x.n, h: 1, w: 1, c: d.m },
                        (x.n * d.k * d.m) as u64,
                    )
                }
                Op::LayerNorm(l) => {
                    if l.gamma.len() != x.c {
                        return Err(bad_config(format!(
                            "normalises {} channels, gets {}",
                            l.gamma.len(),
                            x.c
                        )));
                    }
                    (StepGeom::Rows { rows: x.n * x.h * x.w }, x, 0)
                }
                Op::Attention { heads } => {
                    let d = x.c / 3;
                    let hd = if *heads > 0 { d / heads } else { 0 };
                    if !x.c.is_multiple_of(3)
                        || hd == 0
                        || !d.is_multiple_of(*heads)
                        || hd > stairnet_ops::f32::attention::MAX_HEAD_DIM
                    {
                        return Err(bad_config(format!(
                            "{} qkv channels do not split into {heads} heads",
                            x.c
                        )));
                    }
                    let n = x.h * x.w;
                    attn_macs = 2 * (x.n * n * n * d) as u64;
                    scratch_len = stairnet_ops::f32::attention::scratch_len(n, d, *heads) * x.n;
                    (
                        StepGeom::Attention { seqs: x.n, n, d, heads: *heads },
                        Shape { n: x.n, h: x.h, w: x.w, c: d },
                        0,
                    )
                }
                Op::Unfold2x2 => {
                    if x.h % 2 != 0 || x.w % 2 != 0 {
                        return Err(bad_input(
                            input_shape,
                            format!("layer {} needs an even map, gets {}x{}", node.name, x.h, x.w),
                        ));
                    }
                    (StepGeom::Map, Shape { n: x.n * 4, h: x.h * x.w / 4, w: 1, c: x.c }, 0)
                }
                Op::Fold2x2 { like } => {
                    let l =
                        shape_of(*like).ok_or_else(|| bad_config("fold target not computed yet".into()))?;
                    if x.n != 4 * l.n || x.h * x.w * 4 != l.h * l.w || l.h % 2 != 0 || l.w % 2 != 0 {
                        return Err(bad_config(format!("tokens {x:?} do not fold into {l:?}")));
                    }
                    (StepGeom::Map, Shape { n: l.n, h: l.h, w: l.w, c: x.c }, 0)
                }
                Op::Resize(to) => {
                    let (h, w) = match to {
                        crate::graph::ResizeTo::EvenCeil => (x.h.div_ceil(2) * 2, x.w.div_ceil(2) * 2),
                        crate::graph::ResizeTo::Like(v) => {
                            let l = shape_of(*v)
                                .ok_or_else(|| bad_config("resize target not computed yet".into()))?;
                            (l.h, l.w)
                        }
                    };
                    (StepGeom::Map, Shape { n: x.n, h, w, c: x.c }, 0)
                }
                Op::Concat => {
                    let b = node
                        .inputs
                        .get(1)
                        .and_then(|v| shape_of(*v))
                        .ok_or_else(|| bad_config("concat needs two inputs".into()))?;
                    if (b.n, b.h, b.w) != (x.n, x.h, x.w) {
                        return Err(bad_config(format!("cannot concatenate {x:?} and {b:?}")));
                    }
                    (StepGeom::Map, Shape { c: x.c + b.c, ..x }, 0)
                }
            };
            let inputs =
                node.inputs.iter().map(|v| get(*v).map(|(_, r)| r)).collect::<Result<Vec<_>, _>>()?;
            let output = arena.alloc(numel(out)?);
            shapes[node.output.0] = Some(out);
            ranges[node.output.0] = Some(output.clone());
            tokens[node.output.0] = is_tokens;
            let scratch = if scratch_len > 0 { arena.alloc(scratch_len) } else { 0..0 };
            if !scratch.is_empty() {
                arena.release(scratch.clone());
            }
            // Release inputs whose last reader is this node (after allocating the output,
            // so that an output never aliases its own inputs).
            for (j, v) in node.inputs.iter().enumerate() {
                let first_occurrence = !node.inputs[..j].contains(v);
                if last_use[v.0] == i && first_occurrence {
                    if let Some(r) = ranges[v.0].clone() {
                        arena.release(r);
                    }
                }
            }
            steps.push(Step {
                node: i,
                geom,
                inputs,
                output,
                in_shape: x,
                out_shape: out,
                macs,
                attn_macs,
                scratch,
            });
        }
        let input = ranges[Graph::INPUT.0].clone().unwrap_or(0..0);
        let (Some(output_shape), Some(output)) = (shapes[graph.output.0], ranges[graph.output.0].clone())
        else {
            return Err(Error::InvalidConfig {
                key: "graph".into(),
                reason: "output is never written".into(),
            });
        };
        let shapes = shapes.into_iter().map(|s| s.unwrap_or(Shape { n: 0, h: 0, w: 0, c: 0 })).collect();
        Ok(Plan { input_shape, steps, input, output, output_shape, arena_len: arena.len, shapes, tokens })
    }

    /// Multiply-accumulates of convolutions and linear layers in one run.
    pub fn macs(&self) -> u64 {
        self.steps.iter().map(|s| s.macs).sum()
    }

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
            let dw_shape = match self.steps.get(i + 1).map(|s| s.geom) {
                Some(StepGeom::Depthwise(d)) if fusable => Some(d),
                _ => None,
            };
            let rows = dw_shape.map_or(0, |d| d.oh * self.steps[i].in_shape.n);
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
                        geom: StepGeom::FusedIr(FusedIr {
                            expand: a.node,
                            expand_conv: match a.geom {
                                StepGeom::Conv(cs) => Some(cs),
                                _ => None,
                            },
                            dw: self.steps[i + 1].node,
                            project: c.node,
                            dw_shape: d,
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

    /// Multiply-accumulates of attention matrix products in one run.
    pub fn attention_macs(&self) -> u64 {
        self.steps.iter().map(|s| s.attn_macs).sum()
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
    // SiLU after the expansion and the depthwise step is applied inside the band; the
    // projection's epilogue has no SiLU slot.
    let plain = |i: usize| conv(i).is_some_and(|c| !c.silu);
    // A dense (non-grouped) convolution such as the stem can feed the band too: its kernel
    // computes any range of output rows from the whole input image.
    let dense = |i: usize| {
        conv(i).is_some_and(|c| matches!(c.weights, crate::graph::ConvWeights::General(_)) && c.groups == 1)
    };
    let pointwise =
        |i: usize| conv(i).is_some_and(|c| matches!(c.weights, crate::graph::ConvWeights::Pointwise(_)));
    let depthwise =
        |i: usize| conv(i).is_some_and(|c| matches!(c.weights, crate::graph::ConvWeights::Depthwise(_)));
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
                && na.output != graph.output
                && nb.output != graph.output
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
