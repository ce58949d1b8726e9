//! Sessions: the mutable side of inference (arena, plan cache, thread pool).

use crate::error::Error;
use crate::graph::{ConvWeights, Op};
use crate::model::Model;
use crate::plan::{Plan, Shape, Step, StepGeom};
use crate::tensor::Tensor;
use rayon::prelude::*;
use stairnet_ops::f32::{attention, conv, dwconv, gemm, layernorm, patches, pool, resize, silu};
use std::ops::Range;
use std::sync::Arc;

/// What a session does with NaN or infinite values.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum NonFinitePolicy {
    /// Reject non-finite inputs with [`Error::NonFiniteInput`] and non-finite outputs with
    /// [`Error::NonFiniteOutput`].
    #[default]
    Error,
    /// Compute as IEEE arithmetic says and return whatever comes out.
    Propagate,
}

/// One step of [`Session::profile`].
#[derive(Clone, Debug)]
pub struct ProfileRow {
    /// Graph node name (the first layer's, for a fused block).
    pub name: String,
    /// Op kind (`pointwise`, `depthwise`, `fused_ir`, `attention`, ...).
    pub kind: &'static str,
    /// Wall time of the step.
    pub secs: f64,
    /// Multiply-accumulates of the step, attention products included.
    pub macs: u64,
}

/// Options of a session.
#[derive(Clone, Copy, Debug, Default)]
pub struct SessionOptions {
    /// Worker threads; 0 = one per available core, 1 = run inline with no pool.
    pub threads: usize,
    /// NaN / infinity policy.
    pub non_finite: NonFinitePolicy,
    /// Run every layer on its own instead of fusing expand → depthwise → project chains
    /// (for comparisons; results are bit-identical either way).
    pub no_fusion: bool,
    /// Segments of each fused block's rows, worked by separate threads with band stealing;
    /// 0 = one per thread. Results are bit-identical for every value (tests use it to force
    /// stealing on one thread).
    pub fused_segments: usize,
}

/// A session: owns its arena and plan; one inference at a time (`&mut self`).
///
/// Outputs are bit-identical for every thread count: work is split over output rows, GEMM
/// column panels or fused bands, and every element is computed by the same operations.
pub struct Session {
    model: Arc<Model>,
    opts: SessionOptions,
    threads: usize,
    pool: Option<rayon::ThreadPool>,
    plan: Option<Plan>,
    arena: Vec<f32>,
    qarena8: Vec<i8>,
    qarena16: Vec<i16>,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("arch", &self.model.info.arch)
            .field("threads", &self.threads)
            .finish()
    }
}

impl Session {
    /// A session on `model`.
    pub fn new(model: Arc<Model>, opts: SessionOptions) -> Result<Session, Error> {
        let threads = if opts.threads == 0 {
            std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
        } else {
            opts.threads
        };
        let pool = if threads > 1 {
            // Every worker runs with FTZ/DAZ (the numeric policy of `stairnet_ops::fpenv`); the
            // pool belongs to this session, so the bits never leak to other code.
            let builder = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .start_handler(|_| stairnet_ops::fpenv::init_worker_thread());
            Some(builder.build().map_err(|e| Error::InvalidConfig {
                key: "threads".into(),
                reason: format!("cannot start thread pool: {e}"),
            })?)
        } else {
            None
        };
        Ok(Session {
            model,
            opts,
            threads,
            pool,
            plan: None,
            arena: Vec::new(),
            qarena8: Vec::new(),
            qarena16: Vec::new(),
        })
    }

    /// The model this session runs.
    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }

    /// Worker threads in use.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Bytes of the activation arena of the current plan, in its element type (f32, or the
    /// int8 / int16 of an integer model); 0 before [`Session::prepare`].
    pub fn arena_bytes(&self) -> usize {
        let len = self.plan.as_ref().map_or(0, |p| p.arena_len);
        len * match &self.model.quant {
            Some(q) if q.format == crate::quant::QFormat::Int16x8 => 2,
            Some(_) => 1,
            None => 4,
        }
    }

    /// Builds (or keeps) the plan for NCHW input `n x c x h x w` and sizes the arena.
    pub fn prepare(&mut self, n: usize, h: usize, w: usize) -> Result<&Plan, Error> {
        let fits = matches!(&self.plan, Some(p) if p.input_shape.n == n && p.input_shape.h == h && p.input_shape.w == w);
        if !fits {
            if let Some(q) = &self.model.quant {
                // Integer programs run unfused, in an arena of their element type.
                let plan = Plan::unfusable(&self.model.graph, n, h, w)?;
                if q.format == crate::quant::QFormat::Int16x8 {
                    if self.qarena16.len() < plan.arena_len + slack::<i16>() {
                        self.qarena16.resize(plan.arena_len + slack::<i16>(), 0);
                    }
                } else if self.qarena8.len() < plan.arena_len + slack::<i8>() {
                    self.qarena8.resize(plan.arena_len + slack::<i8>(), 0);
                }
                self.plan = Some(plan);
            } else {
                let mut plan = self.model.plan(n, h, w)?;
                if !self.opts.no_fusion {
                    let threads = if self.pool.is_some() { self.threads } else { 1 };
                    plan = plan.fused_segments(&self.model.graph, threads, self.opts.fused_segments);
                }
                if self.arena.len() < plan.arena_len + slack::<f32>() {
                    self.arena.resize(plan.arena_len + slack::<f32>(), 0.0);
                }
                self.plan = Some(plan);
            }
        }
        match &self.plan {
            Some(p) => Ok(p),
            None => Err(Error::InvalidConfig { key: "plan".into(), reason: "no plan".into() }),
        }
    }

    /// Runs on an NCHW tensor `[n, c, h, w]`, returning logits `[n, classes]`.
    pub fn run(&mut self, input: &Tensor) -> Result<Tensor, Error> {
        let (n, _, _) = self.check_input(input.shape(), input.data().len())?;
        let classes = self.model.graph_output_channels();
        // The input length is checked, so n <= the number of input values: no overflow, no
        // allocation larger than the input.
        let mut out = vec![0.0f32; n * classes];
        self.run_into(input.shape(), input.data(), &mut out)?;
        Tensor::new(vec![n, classes], out)
    }

    /// Runs on NCHW `input` of `shape` into `out` (`n * classes` values). Allocates nothing
    /// once the plan for this shape exists.
    pub fn run_into(&mut self, shape: &[usize], input: &[f32], out: &mut [f32]) -> Result<(), Error> {
        let (n, h, w) = self.check_input(shape, input.len())?;
        if self.opts.non_finite == NonFinitePolicy::Error {
            if let Some(index) = first_non_finite(input) {
                return Err(Error::NonFiniteInput { index, value: input[index] });
            }
        }
        self.prepare(n, h, w)?;
        let Some(plan) = self.plan.take() else {
            return Err(Error::InvalidConfig { key: "plan".into(), reason: "no plan".into() });
        };
        let result = self.execute(&plan, input, out);
        self.plan = Some(plan);
        result
    }

    /// Runs like [`Session::run`] and also returns the outputs of the named nodes (NCHW, in
    /// the order of `nodes`), for localising differences against a reference. Allocates.
    pub fn run_capture(&mut self, input: &Tensor, nodes: &[&str]) -> Result<(Tensor, Vec<Tensor>), Error> {
        let (n, h, w) = self.check_input(input.shape(), input.data().len())?;
        let mut wanted = Vec::with_capacity(nodes.len());
        for name in nodes {
            let idx = self.model.graph.nodes.iter().position(|nd| nd.name == *name).ok_or_else(|| {
                Error::InvalidConfig { key: (*name).to_string(), reason: "no node of that name".into() }
            })?;
            wanted.push(idx);
        }
        // Unfused, in its own arena: every node's output exists once.
        let plan = self.model.plan(n, h, w)?;
        let mut arena_buf = vec![0.0f32; plan.arena_len + slack::<f32>()];
        let arena = &mut aligned(&mut arena_buf)[..plan.arena_len];
        nchw_to_nhwc(self.model.isa, input.data(), plan.input_shape, &mut arena[plan.input.clone()]);
        let mut captured: Vec<Option<Tensor>> = vec![None; wanted.len()];
        let _ftz = stairnet_ops::fpenv::DenormalGuard::new();
        for step in &plan.steps {
            run_step(&self.model, step, arena, self.pool.as_ref(), self.threads);
            for (slot, &idx) in captured.iter_mut().zip(&wanted) {
                if idx == step.node {
                    let s = step.out_shape;
                    let src = &arena[step.output.start..step.output.start + s.numel()];
                    let node_out = self.model.graph.nodes[step.node].output;
                    *slot = Some(if plan.tokens[node_out.0] {
                        // Token sequences keep their `[sequences, tokens, d]` layout.
                        Tensor::new(vec![s.n, s.h * s.w, s.c], src.to_vec())?
                    } else {
                        let mut t = vec![0.0f32; s.numel()];
                        nhwc_to_nchw(src, s, &mut t);
                        Tensor::new(vec![s.n, s.c, s.h, s.w], t)?
                    });
                }
            }
        }
        let classes = plan.output_shape.image_len();
        let out = arena[plan.output.start..plan.output.start + n * classes].to_vec();
        let taps = captured.into_iter().map(|t| t.unwrap_or_else(|| Tensor::zeros(vec![0]))).collect();
        Ok((Tensor::new(vec![n, classes], out)?, taps))
    }

    /// Runs once and returns the wall time and multiply-accumulates of every step, for
    /// profiling. Allocates.
    pub fn profile(&mut self, input: &Tensor) -> Result<Vec<ProfileRow>, Error> {
        let (n, h, w) = self.check_input(input.shape(), input.data().len())?;
        if let Some(q) = self.model.quant.clone() {
            self.prepare(n, h, w)?;
            let Some(plan) = self.plan.take() else {
                return Err(Error::InvalidConfig { key: "plan".into(), reason: "no plan".into() });
            };
            let mut out = vec![0.0f32; plan.output_shape.numel()];
            let mut secs = Vec::with_capacity(plan.steps.len() + 1);
            let (a8, a16) = (aligned(&mut self.qarena8), aligned(&mut self.qarena16));
            let (pool, threads) = (self.pool.as_ref(), self.threads);
            let mut run = || {
                crate::quant::exec::execute(
                    &q,
                    &plan,
                    a8,
                    a16,
                    input.data(),
                    &mut out,
                    pool,
                    threads,
                    Some(&mut secs),
                )
            };
            match pool {
                Some(p) => install_spinning(p, threads, run),
                None => run(),
            }
            let mut rows = vec![ProfileRow {
                name: "quantize_input".to_string(),
                kind: "quantize",
                secs: secs.first().copied().unwrap_or(0.0),
                macs: 0,
            }];
            for (step, t) in plan.steps.iter().zip(secs.iter().skip(1)) {
                let node = &self.model.graph.nodes[step.node];
                rows.push(ProfileRow {
                    name: node.name.clone(),
                    kind: node.op.kind(),
                    secs: *t,
                    macs: step.macs + step.attn_macs,
                });
            }
            self.plan = Some(plan);
            return Ok(rows);
        }
        self.prepare(n, h, w)?;
        let Some(plan) = self.plan.take() else {
            return Err(Error::InvalidConfig { key: "plan".into(), reason: "no plan".into() });
        };
        let arena = &mut aligned(&mut self.arena)[..plan.arena_len];
        nchw_to_nhwc(self.model.isa, input.data(), plan.input_shape, &mut arena[plan.input.clone()]);
        let mut times = Vec::with_capacity(plan.steps.len());
        let model = &*self.model;
        let (pool, threads) = (self.pool.as_ref(), self.threads);
        let mut run_all = |arena: &mut [f32]| {
            for step in &plan.steps {
                let t = std::time::Instant::now();
                run_step(model, step, arena, pool, threads);
                let node = &model.graph.nodes[step.node];
                let kind =
                    if matches!(step.geom, StepGeom::FusedIr(_)) { "fused_ir" } else { node.op.kind() };
                let secs = t.elapsed().as_secs_f64();
                times.push(ProfileRow {
                    name: node.name.clone(),
                    kind,
                    secs,
                    macs: step.macs + step.attn_macs,
                });
            }
        };
        let ftz = stairnet_ops::fpenv::DenormalGuard::new();
        match pool {
            // Workers spin between steps as in `execute`, so a step's time holds no wake-up.
            Some(p) => install_spinning(p, threads, || run_all(arena)),
            None => run_all(arena),
        }
        drop(ftz);
        self.plan = Some(plan);
        Ok(times)
    }

    fn check_input(&self, shape: &[usize], len: usize) -> Result<(usize, usize, usize), Error> {
        let c = self.model.graph.input_channels;
        let expected = || format!("[N, {c}, H, W] float32");
        if shape.len() != 4 {
            return Err(Error::InputShape {
                expected: expected(),
                found: shape.to_vec(),
                reason: format!("rank {} (need 4)", shape.len()),
            });
        }
        if shape[0] == 0 || shape[2] == 0 || shape[3] == 0 {
            return Err(Error::InputShape {
                expected: expected(),
                found: shape.to_vec(),
                reason: "batch, height and width must be at least 1".into(),
            });
        }
        if shape[1] != c {
            return Err(Error::InputShape {
                expected: expected(),
                found: shape.to_vec(),
                reason: format!("{} channels (need {c})", shape[1]),
            });
        }
        let numel = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        if numel != Some(len) {
            return Err(Error::InputShape {
                expected: expected(),
                found: shape.to_vec(),
                reason: format!("{len} values for this shape"),
            });
        }
        Ok((shape[0], shape[2], shape[3]))
    }

    fn execute(&mut self, plan: &Plan, input: &[f32], out: &mut [f32]) -> Result<(), Error> {
        let classes = plan.output_shape.image_len();
        let n = plan.input_shape.n;
        if out.len() != n * classes {
            return Err(Error::InputShape {
                expected: format!("an output buffer of {} values", n * classes),
                found: vec![out.len()],
                reason: "output buffer has the wrong length".into(),
            });
        }
        if let Some(q) = &self.model.quant {
            let (a8, a16) = (aligned(&mut self.qarena8), aligned(&mut self.qarena16));
            let (pool, threads) = (self.pool.as_ref(), self.threads);
            let mut run = || crate::quant::exec::execute(q, plan, a8, a16, input, out, pool, threads, None);
            match pool {
                Some(p) => install_spinning(p, threads, run),
                None => run(),
            }
            return Ok(());
        }
        let arena = &mut aligned(&mut self.arena)[..plan.arena_len];
        let model = &*self.model;
        let pool = self.pool.as_ref();
        let threads = self.threads;
        // One entry into the pool per run (not per step): rayon's injector queue allocates a
        // block every 63 injected jobs, so this keeps runs allocation-free but for that.
        let run_all = |arena: &mut [f32]| {
            let s = plan.input_shape;
            let dst = &mut arena[plan.input.clone()];
            for_rows(pool, threads, 1, s.n * s.h, s.w * s.c, 1, dst, |rows, o| {
                nchw_to_nhwc_rows(model.isa, input, s, rows, o)
            });
            for step in &plan.steps {
                run_step(model, step, arena, pool, threads);
            }
        };
        let ftz = stairnet_ops::fpenv::DenormalGuard::new();
        match pool {
            Some(p) => install_spinning(p, threads, || run_all(arena)),
            None => run_all(arena),
        }
        drop(ftz);
        out.copy_from_slice(&arena[plan.output.start..plan.output.start + n * classes]);
        if self.opts.non_finite == NonFinitePolicy::Error {
            if let Some(index) = out.iter().position(|v| !v.is_finite()) {
                return Err(Error::NonFiniteOutput { index });
            }
        }
        Ok(())
    }
}

impl Model {
    /// Channels of the graph output (the class count for classifiers).
    pub fn graph_output_channels(&self) -> usize {
        self.num_classes()
    }
}

/// Elements of slack an arena of `T` keeps so that [`aligned`] still leaves the plan's length.
fn slack<T>() -> usize {
    ARENA_ALIGN / std::mem::size_of::<T>()
}

/// Alignment in bytes of the arenas' first element: every plan offset is a multiple of 16
/// elements, so each f32 tensor starts on a cache line and 64-byte vector loads and stores do
/// not straddle two (misaligned, they cost about 0.4 ms of MobileNetV2's 4.7 ms).
const ARENA_ALIGN: usize = 64;

/// `buf` from its first [`ARENA_ALIGN`]-aligned element on (empty if it has none).
fn aligned<T>(buf: &mut [T]) -> &mut [T] {
    let skip = buf.as_ptr().align_offset(ARENA_ALIGN).min(buf.len());
    &mut buf[skip..]
}

/// Index of the first NaN or infinity in `x`. Blocks of 64 are tested branch-free (the
/// compiler vectorises the OR of exponent tests); only a block that has one is searched.
fn first_non_finite(x: &[f32]) -> Option<usize> {
    const EXP: u32 = 0x7f80_0000;
    for (b, c) in x.chunks(64).enumerate() {
        let bad = c.iter().fold(0u32, |a, v| a | u32::from(v.to_bits() & EXP == EXP));
        if bad != 0 {
            return c.iter().position(|v| !v.is_finite()).map(|i| b * 64 + i);
        }
    }
    None
}

/// Runs `f` inside `pool` while the other workers spin, taking jobs as they appear, so each
/// layer's chunks are picked up at once instead of after a wake-up. The spinners stop when `f`
/// returns or panics (a panic is then propagated, not turned into a hang).
fn install_spinning<F: FnOnce() + Send>(pool: &rayon::ThreadPool, threads: usize, f: F) {
    use std::sync::atomic::{AtomicBool, Ordering};
    struct Done<'a>(&'a AtomicBool);
    impl Drop for Done<'_> {
        fn drop(&mut self) {
            self.0.store(true, Ordering::Release);
        }
    }
    pool.install(|| {
        let done = AtomicBool::new(false);
        rayon::join(
            || {
                let _done = Done(&done);
                f()
            },
            || spin_workers(threads.saturating_sub(1), &done),
        );
    })
}

/// Keeps `k` pool workers busy running whatever jobs appear until `done` is set. Built from
/// `rayon::join` (stack jobs, no allocation); a spinner that no worker stole runs last on
/// the caller and returns at once, so this cannot deadlock.
pub(crate) fn spin_workers(k: usize, done: &std::sync::atomic::AtomicBool) {
    use std::sync::atomic::Ordering;
    let spin = || {
        while !done.load(Ordering::Acquire) {
            match rayon::yield_now() {
                Some(rayon::Yield::Executed) => {}
                _ => std::hint::spin_loop(),
            }
        }
    };
    match k {
        0 => {}
        1 => spin(),
        _ => {
            rayon::join(spin, || spin_workers(k - 1, done));
        }
    }
}

fn nchw_to_nhwc(isa: stairnet_ops::Isa, src: &[f32], s: Shape, dst: &mut [f32]) {
    nchw_to_nhwc_rows(isa, src, s, 0..s.n * s.h, dst);
}

/// Image rows `rows` (image-major, `s.h` per image) of the NCHW `src` into `dst`, which holds
/// exactly those rows in NHWC.
fn nchw_to_nhwc_rows(isa: stairnet_ops::Isa, src: &[f32], s: Shape, rows: Range<usize>, dst: &mut [f32]) {
    let hw = s.h * s.w;
    let row_len = s.w * s.c;
    for_images(rows, s.h, |b, r, off| {
        let img = &src[b * s.c * hw..(b + 1) * s.c * hw];
        let out = &mut dst[off * row_len..(off + r.len()) * row_len];
        let px = r.start * s.w..r.end * s.w;
        if s.c == 3 {
            // RGB: one pass writing whole pixels.
            let (red, rest) = img.split_at(hw);
            let (green, blue) = rest.split_at(hw);
            let (red, green, blue) = (&red[px.clone()], &green[px.clone()], &blue[px]);
            stairnet_ops::f32::layout::rgb_planes_to_pixels_isa(isa, red, green, blue, out);
            return;
        }
        for ch in 0..s.c {
            let plane = &img[ch * hw + px.start..ch * hw + px.end];
            for (p, &v) in plane.iter().enumerate() {
                out[p * s.c + ch] = v;
            }
        }
    });
}

fn nhwc_to_nchw(src: &[f32], s: Shape, dst: &mut [f32]) {
    let hw = s.h * s.w;
    for b in 0..s.n {
        for p in 0..hw {
            for ch in 0..s.c {
                dst[(b * s.c + ch) * hw + p] = src[(b * hw + p) * s.c + ch];
            }
        }
    }
}

/// Splits `arena` into the output and scratch ranges (mutable) and up to two input ranges
/// (shared). The planner guarantees that these ranges never overlap.
pub(crate) struct Io<'a, T> {
    pub(crate) out: &'a mut [T],
    pub(crate) scratch: &'a mut [T],
    pub(crate) x: &'a [T],
    pub(crate) second: Option<&'a [T]>,
}

pub(crate) fn split_io<'a, T>(
    arena: &'a mut [T],
    out: &Range<usize>,
    scratch: &Range<usize>,
    ins: &[Range<usize>],
) -> Io<'a, T> {
    let (left, rest) = arena.split_at_mut(out.start);
    let (o, right) = rest.split_at_mut(out.len());
    let mut shared: [(usize, &'a [T]); 3] = [(0, &[]), (0, &[]), (0, &[])];
    let mut count = 0;
    let mut sc: &'a mut [T] = &mut [];
    for (off, piece) in [(0usize, left), (out.end, right)] {
        if !scratch.is_empty() && scratch.start >= off && scratch.end <= off + piece.len() {
            let (a, rest) = piece.split_at_mut(scratch.start - off);
            let (s, b) = rest.split_at_mut(scratch.len());
            sc = s;
            shared[count] = (off, a);
            shared[count + 1] = (scratch.end, b);
            count += 2;
        } else {
            shared[count] = (off, piece);
            count += 1;
        }
    }
    let pick = |r: &Range<usize>| -> &'a [T] {
        for &(off, p) in &shared[..count] {
            if r.start >= off && r.end <= off + p.len() {
                return &p[r.start - off..r.end - off];
            }
        }
        &[]
    };
    let x = ins.first().map_or(&[][..], pick);
    let second = ins.get(1).map(pick);
    Io { out: o, scratch: sc, x, second }
}

/// Rows per GEMM chunk are a multiple of this (a multiple of every GEMM variant's tile
/// height: 6, 8, 12), so chunks do not end in partial tiles.
pub(crate) const GEMM_ROW_ALIGN: usize = 24;

/// Row alignment of a GEMM of `m` rows split over `threads`: `align` (whole tiles), or 1
/// when whole `align`-row chunks would leave the threads unbalanced (a 7x7 layer's 49 rows
/// would split 48 + 1); the kernels balance the tiles of any chunk.
pub(crate) fn gemm_row_align(m: usize, threads: usize, align: usize) -> usize {
    if m >= 16 * align * threads.max(1) {
        align
    } else {
        1
    }
}

/// True when a GEMM of `m` rows, reduction `k` and `n` columns on `threads` threads is better
/// cut along its columns ([`gemm::GemmSplit`]) than along its rows: few rows (each row chunk
/// would stream all of `B`, the larger operand when `m` is below `2n`), and not an expansion
/// (`n >= 2k`). An expansion feeds a depthwise layer that splits over rows; cut over columns,
/// half of every thread's depthwise input would come from the other core's cache (MobileNetV2's
/// 7x7 depthwise layers took 14-16 us at 2 threads after column-split expansions, 10-14 us
/// after row-split ones, against 10-13 us on one thread).
pub(crate) fn split_columns(m: usize, k: usize, n: usize, threads: usize) -> bool {
    threads > 1 && m < 16 * GEMM_ROW_ALIGN * threads && m <= 2 * n && n < 2 * k
}

/// Calls `f(rows, out_chunk)` over disjoint chunks of `rows` rows of `row_len` values,
/// in parallel when a pool exists: about `per_thread` chunks per thread (one when there are
/// fewer than `8 · per_thread` rows per thread), each a multiple of `align` rows.
#[allow(clippy::too_many_arguments)]
pub(crate) fn for_rows<T: Send, F>(
    pool: Option<&rayon::ThreadPool>,
    threads: usize,
    per_thread: usize,
    rows: usize,
    row_len: usize,
    align: usize,
    out: &mut [T],
    f: F,
) where
    F: Fn(Range<usize>, &mut [T]) + Sync,
{
    let out = &mut out[..rows * row_len];
    match pool {
        Some(pool) if rows > align => {
            // Few rows: one chunk per thread (14 rows in 4 chunks of 4 would split 8 + 6).
            let per_thread = if rows < 8 * threads * per_thread { 1 } else { per_thread };
            let tasks = threads * per_thread;
            let chunk = rows.div_ceil(tasks).div_ceil(align) * align;
            // Inside `pool.install` (see `execute`), so this runs on the pool's workers.
            pool.install(|| {
                out.par_chunks_mut(chunk * row_len).enumerate().for_each(|(i, o)| {
                    let start = i * chunk;
                    f(start..start + o.len() / row_len, o)
                })
            });
        }
        _ => f(0..rows, out),
    }
}

fn run_step(model: &Model, step: &Step, arena: &mut [f32], pool: Option<&rayon::ThreadPool>, threads: usize) {
    let node = &model.graph.nodes[step.node];
    let Io { out, scratch, x, second: res } = split_io(arena, &step.output, &step.scratch, &step.inputs);
    let (xs, os) = (step.in_shape, step.out_shape);
    let post = |c: &crate::graph::Conv, o: &mut [f32]| {
        if c.silu {
            silu::silu_inplace_isa(model.isa, o);
        }
    };
    match (&node.op, step.geom) {
        (Op::Conv(c), StepGeom::Gemm { m }) if matches!(c.weights, ConvWeights::Hybrid(_)) => {
            let ConvWeights::Hybrid(h) = &c.weights else { return };
            let per_image = m / xs.n.max(1);
            run_hybrid(
                h, xs.n, per_image, c.cin, c.cout, x, res, &c.bias, c.act, scratch, out, pool, threads,
            );
            post(c, out);
        }
        (Op::Dense(d), StepGeom::Gemm { m }) if d.hybrid.is_some() => {
            let Some(h) = &d.hybrid else { return };
            run_hybrid(h, m, 1, d.k, d.m, x, None, &d.bias, d.act, scratch, out, pool, threads);
        }
        (Op::Conv(c), StepGeom::Gemm { m }) => {
            let ConvWeights::Pointwise(b) = &c.weights else { return };
            let k = c.cin;
            let nn = c.cout;
            if let Some(p) = pool.filter(|_| split_columns(m, k, nn, threads)) {
                let epi = gemm::Epilogue {
                    bias: Some(&c.bias),
                    residual: res.map(|r| (r, nn)),
                    act: c.act,
                    silu: c.silu,
                };
                let job = gemm::GemmSplit::new(threads, m, &x[..m * k], k, b, &mut out[..m * nn], nn, &epi);
                p.install(|| (0..job.parts()).into_par_iter().for_each(|i| job.run(i)));
                return;
            }
            for_rows(pool, threads, 1, m, nn, gemm_row_align(m, threads, GEMM_ROW_ALIGN), out, |rows, o| {
                let epi = gemm::Epilogue {
                    bias: Some(&c.bias),
                    residual: res.map(|r| (&r[rows.start * nn..rows.end * nn], nn)),
                    act: c.act,
                    silu: c.silu,
                };
                gemm::gemm(rows.len(), &x[rows.start * k..rows.end * k], k, b, o, nn, &epi);
            });
        }
        (Op::Conv(c), StepGeom::Depthwise(s)) => {
            let ConvWeights::Depthwise(wt) = &c.weights else { return };
            let row_len = s.ow * s.c;
            for_rows(pool, threads, 2, xs.n * s.oh, row_len, 1, out, |rows, o| {
                for_images(rows, s.oh, |img, r, off| {
                    let input = &x[img * xs.image_len()..(img + 1) * xs.image_len()];
                    let o = &mut o[off * row_len..(off + r.len()) * row_len];
                    dwconv::dwconv_silu(&s, input, wt, &c.bias, c.act, c.silu, o, r);
                });
            });
        }
        (Op::Conv(c), StepGeom::Conv(s)) => {
            let ConvWeights::General(wt) = &c.weights else { return };
            let row_len = s.ow * s.cout;
            for_rows(pool, threads, 2, xs.n * s.oh, row_len, 1, out, |rows, o| {
                for_images(rows, s.oh, |img, r, off| {
                    let input = &x[img * xs.image_len()..(img + 1) * xs.image_len()];
                    let o = &mut o[off * row_len..(off + r.len()) * row_len];
                    conv::conv2d(&s, input, wt, &c.bias, c.act, o, r);
                });
                post(c, o);
            });
        }
        (Op::GlobalAvgPool, StepGeom::Pool { hw }) => {
            for b in 0..xs.n {
                pool::global_avg_pool(
                    model.isa,
                    hw,
                    xs.c,
                    &x[b * hw * xs.c..(b + 1) * hw * xs.c],
                    &mut out[b * xs.c..(b + 1) * xs.c],
                );
            }
        }
        (Op::Dense(d), StepGeom::Gemm { m }) => {
            let epi = gemm::Epilogue { bias: Some(&d.bias), residual: None, act: d.act, silu: false };
            gemm::gemm(m, &x[..m * d.k], d.k, &d.weights, &mut out[..m * os.c], os.c, &epi);
        }
        (Op::LayerNorm(l), StepGeom::Rows { rows }) => {
            let c = xs.c;
            for_rows(pool, threads, 2, rows, c, 1, out, |r, o| {
                let xr = &x[r.start * c..r.end * c];
                layernorm::layer_norm_isa(model.isa, r.len(), c, xr, &l.gamma, &l.beta, l.eps, o);
            });
        }
        (Op::Attention { .. }, StepGeom::Attention { seqs, n, d, heads }) => {
            // k (transposed) and v copied once per sequence, then query rows in parallel.
            let per_seq = attention::scratch_len(n, d, heads);
            for_rows(pool, threads, 2, seqs, per_seq, 1, scratch, |r, sc| {
                for (i, seq) in r.enumerate() {
                    let qkv = &x[seq * n * 3 * d..(seq + 1) * n * 3 * d];
                    attention::prepare(n, d, heads, qkv, &mut sc[i * per_seq..(i + 1) * per_seq]);
                }
            });
            let sc: &[f32] = scratch;
            for_rows(pool, threads, 2, seqs * n, d, 1, out, |rows, o| {
                for_images(rows, n, |seq, r, off| {
                    let o = &mut o[off * d..(off + r.len()) * d];
                    let qkv = &x[seq * n * 3 * d..(seq + 1) * n * 3 * d];
                    let sc = &sc[seq * per_seq..(seq + 1) * per_seq];
                    attention::attend_isa(model.isa, n, d, heads, qkv, sc, o, r);
                });
            });
        }
        (Op::Unfold2x2, StepGeom::Map) => patches::unfold_2x2(xs.n, xs.h, xs.w, xs.c, x, out),
        (Op::Fold2x2 { .. }, StepGeom::Map) => patches::fold_2x2(os.n, os.h, os.w, os.c, x, out),
        (Op::Resize(_), StepGeom::Map) => resize::resize_bilinear(xs.n, xs.h, xs.w, xs.c, x, os.h, os.w, out),
        (Op::Concat, StepGeom::Map) => {
            if let Some(b) = res {
                patches::concat_channels(xs.n * xs.h * xs.w, x, xs.c, b, os.c - xs.c, out);
            }
        }
        (Op::Conv(_), StepGeom::FusedIr(f)) => run_fused(model, &f, xs, out, x, res, scratch, pool),
        // The planner pairs every op with its geometry; other pairs cannot occur.
        _ => {}
    }
}

/// A dynamic-range 1x1 convolution or linear layer over `images` images of `rows` rows of
/// `k` values: each image is quantized symmetrically on the fly (QUANTIZATION.md §6) into
/// `scratch`, then multiplied by the int8 weights with the f32 epilogue.
#[allow(clippy::too_many_arguments)]
fn run_hybrid(
    h: &crate::graph::HybridWeights,
    images: usize,
    rows: usize,
    k: usize,
    n: usize,
    x: &[f32],
    res: Option<&[f32]>,
    bias: &[f32],
    act: stairnet_ops::Activation,
    scratch: &mut [f32],
    out: &mut [f32],
    pool: Option<&rayon::ThreadPool>,
    threads: usize,
) {
    use stairnet_ops::quant::{gemm as qgemm, quantize};
    let q: &mut [i8] = &mut bytemuck::cast_slice_mut::<f32, i8>(scratch)[..rows * k];
    for img in 0..images {
        let xi = &x[img * rows * k..(img + 1) * rows * k];
        let a_scale = quantize::symmetric_quantize_with_max(xi, quantize::max_abs(xi), q);
        let qi: &[i8] = q;
        let oi = &mut out[img * rows * n..(img + 1) * rows * n];
        let ri = res.map(|r| &r[img * rows * n..(img + 1) * rows * n]);
        // 48: a multiple of every integer GEMM tile height (VNNI 6, AMX 16).
        for_rows(pool, threads, 1, rows, n, gemm_row_align(rows, threads, 48), oi, |r, o| {
            let ep = qgemm::HybridEpilogue {
                a_scale,
                a_zp: 0,
                w_scale: &h.w_scale,
                bias,
                residual: ri.map(|res| (&res[r.start * n..r.end * n], n)),
                act,
            };
            qgemm::qgemm_f32(r.len(), &qi[r.start * k..r.end * k], k, &h.packed, o, n, &ep);
        });
    }
}

/// Runs a fused expand → depthwise → project block: each of `f.segments` contiguous parts
/// of the output rows is computed band by band, expanded rows carried over between bands, so
/// every expanded value of a segment is computed once.
#[allow(clippy::too_many_arguments)]
fn run_fused(
    model: &Model,
    f: &crate::plan::FusedIr,
    xs: Shape,
    out: &mut [f32],
    x: &[f32],
    res: Option<&[f32]>,
    scratch: &mut [f32],
    pool: Option<&rayon::ThreadPool>,
) {
    let conv = |i: usize| match &model.graph.nodes[i].op {
        Op::Conv(c) => Some(c),
        _ => None,
    };
    let (Some(ex), Some(dw), Some(pr)) = (conv(f.expand), conv(f.dw), conv(f.project)) else { return };
    let (ConvWeights::Depthwise(w2), ConvWeights::Pointwise(b3)) = (&dw.weights, &pr.weights) else {
        return;
    };
    let s = f.dw_shape;
    let (cin, e, cout) = (ex.cin, ex.cout, pr.cout);
    let rows_total = xs.n * s.oh;
    let row_len = s.ow * cout;
    // Output rows oy0..oy1 of image `img` into `o` (exactly those rows). `carry` is the image
    // and the input rows [ha, hb) whose expanded values `ebuf` holds; a band that starts
    // inside them (the next band of the same run) reuses the overlap.
    let band = |img: usize,
                oy0: usize,
                oy1: usize,
                o: &mut [f32],
                carry: &mut (usize, usize, usize),
                sc: &mut [f32]| {
        let (ebuf, dbuf) = sc.split_at_mut(((f.band - 1) * s.sh + s.kh) * s.w * e);
        let x_img = &x[img * xs.image_len()..(img + 1) * xs.image_len()];
        let a = (oy0 * s.sh).saturating_sub(s.pad.top);
        let b = ((oy1 - 1) * s.sh + s.kh).saturating_sub(s.pad.top).min(s.h);
        let (cimg, ha, hb) = *carry;
        let first_new = if cimg == img && a >= ha && a < hb {
            ebuf.copy_within((a - ha) * s.w * e..(hb - ha) * s.w * e, 0);
            hb
        } else {
            a
        };
        if b > first_new {
            let dst = &mut ebuf[(first_new - a) * s.w * e..(b - a) * s.w * e];
            match (&ex.weights, f.expand_conv) {
                (ConvWeights::Pointwise(b1), None) => {
                    let epi =
                        gemm::Epilogue { bias: Some(&ex.bias), residual: None, act: ex.act, silu: ex.silu };
                    let src = &x_img[first_new * s.w * cin..b * s.w * cin];
                    gemm::gemm((b - first_new) * s.w, src, cin, b1, dst, e, &epi);
                }
                (ConvWeights::General(wc), Some(cs)) => {
                    conv::conv2d(&cs, x_img, wc, &ex.bias, ex.act, dst, first_new..b);
                    if ex.silu {
                        silu::silu_inplace_isa(model.isa, dst);
                    }
                }
                _ => return,
            }
        }
        *carry = (img, a, b);
        let band_rows = oy1 - oy0;
        let top = (a + s.pad.top) - oy0 * s.sh;
        let bottom = ((band_rows - 1) * s.sh + s.kh).saturating_sub(b - a + top);
        let bs = dwconv::DwShape {
            h: b - a,
            pad: stairnet_ops::Pad4 { top, bottom, ..s.pad },
            oh: band_rows,
            ..s
        };
        let d = &mut dbuf[..band_rows * s.ow * e];
        let src = &ebuf[..(b - a) * s.w * e];
        dwconv::dwconv_silu(&bs, src, w2, &dw.bias, dw.act, dw.silu, d, 0..band_rows);
        let res_img = res.map(|rr| &rr[img * s.oh * row_len..(img + 1) * s.oh * row_len]);
        let epi = gemm::Epilogue {
            bias: Some(&pr.bias),
            residual: res_img.map(|rr| (&rr[oy0 * row_len..oy1 * row_len], cout)),
            act: pr.act,
            silu: pr.silu,
        };
        gemm::gemm(band_rows * s.ow, d, e, b3, o, cout, &epi);
    };
    // A claimed band of global rows (it may span two images) through `band`.
    let claimed = |rows: Range<usize>, o: &mut [f32], carry: &mut (usize, usize, usize), sc: &mut [f32]| {
        for_images(rows, s.oh, |img, r, off| {
            band(img, r.start, r.end, &mut o[off * row_len..(off + r.len()) * row_len], carry, sc)
        });
    };
    let tail = if f.segments > 1 { FUSED_TAIL_ROWS } else { 0 };
    let bands = stairnet_ops::bands::Bands::with_tail(out, rows_total, row_len, f.segments, f.band, tail);
    // Each segment's owner works it from the front (expanded rows carry over between its
    // bands), then takes the other segments' remaining bands from the back, so a thread
    // that runs slow (a busy core) is relieved at the cost of a halo per stolen band.
    let work = |seg: usize, sc: &mut [f32]| {
        let mut carry = (usize::MAX, 0, 0);
        while let Some((r, o)) = bands.take_front(seg) {
            claimed(r, o, &mut carry, sc);
        }
        for other in (1..bands.segments()).map(|i| (seg + i) % bands.segments()) {
            while let Some((r, o)) = bands.take_back(other) {
                claimed(r, o, &mut carry, sc);
            }
        }
    };
    match pool {
        Some(p) if bands.segments() > 1 => p.install(|| {
            scratch[..f.per_segment * bands.segments()]
                .par_chunks_mut(f.per_segment)
                .enumerate()
                .for_each(|(seg, sc)| work(seg, sc))
        }),
        _ => work(0, &mut scratch[..f.per_segment]),
    }
}

/// Rows at the end of each fused segment handed out one at a time when several threads share
/// a block: the 14x14 and 28x28 blocks have one band per segment, so without them a thread
/// that finished first had nothing to take (a single run lost about 135 us of 2.7 ms waiting
/// at block ends). With one row: MobileNetV2 at 2 threads, 3,600-3,000 runs per setting,
/// fastest tenth 2.602 -> 2.563 and 2.607 -> 2.593 ms, median 2.745 -> 2.723 and
/// 2.805 -> 2.767 ms; two rows gained less.
const FUSED_TAIL_ROWS: usize = 1;

/// Splits a range of global output rows (image-major, `oh` rows per image) into
/// per-image segments: `f(image, rows within image, offset of the segment in the chunk)`.
pub(crate) fn for_images(rows: Range<usize>, oh: usize, mut f: impl FnMut(usize, Range<usize>, usize)) {
    let mut r = rows.start;
    while r < rows.end {
        let img = r / oh;
        let end = ((img + 1) * oh).min(rows.end);
        f(img, (r - img * oh)..(end - img * oh), r - rows.start);
        r = end;
    }
}

#[cfg(test)]
mod tests {
    use super::first_non_finite;

    #[test]
    fn first_non_finite_finds_the_first_bad_value() {
        let mut x = vec![1.5f32; 300];
        assert_eq!(first_non_finite(&x), None);
        assert_eq!(first_non_finite(&[]), None);
        x[0] = f32::MAX;
        x[1] = -f32::MAX;
        x[2] = f32::MIN_POSITIVE / 4.0;
        assert_eq!(first_non_finite(&x), None);
        for (i, bad) in [(299, f32::NAN), (200, f32::NEG_INFINITY), (64, f32::INFINITY), (63, -f32::NAN)] {
            x[i] = bad;
            assert_eq!(first_non_finite(&x), Some(i));
        }
    }
}
