//! Sessions: the mutable side of inference. A session owns its arenas, its cached plans
//! (one per input shape), its thread pool and the graph's state slots; the model stays
//! immutable and shared.
//!
//! - [`mod@self`]: the public API (this file);
//! - `exec`: the f32 executor; `crate::quant::exec` is the integer one;
//! - `parallel`: splitting steps over threads;
//! - `buffers`: arena alignment and splitting an arena into a step's ranges;
//! - `layout`: conversions at the API edge.

mod buffers;
mod exec;
mod layout;
pub(crate) mod parallel;

pub(crate) use buffers::{split_io, Io};

use crate::error::Error;
use crate::model::Model;
use crate::op::RunCx;
use crate::plan::{Plan, StepKind};
use crate::shape::{Layout, Shape};
use crate::tensor::Tensor;
use buffers::{aligned, slack};
use layout::{first_non_finite, to_api, to_engine};
use parallel::install_spinning;
use std::sync::Arc;

/// Plans a session keeps (most recently used first out last); an older one is rebuilt when
/// its shape comes back.
const PLAN_CACHE: usize = 4;

/// Default memory limit of a session's arenas and state: 4 GiB.
pub const DEFAULT_MAX_MEMORY: u64 = 4 << 30;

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
    /// Most bytes the activation arena and state may take; 0 = [`DEFAULT_MAX_MEMORY`]. A plan
    /// over the limit fails with [`Error::MemoryLimit`] before anything is allocated.
    pub max_memory: u64,
    /// Plans kept per session (one per input shape seen); 0 = 4.
    pub plan_cache: usize,
}

/// A session: owns its arena, plans and state; one inference at a time (`&mut self`).
///
/// Outputs are bit-identical for every thread count: work is split over output rows, GEMM
/// column panels or fused bands, and every element is computed by the same operations.
pub struct Session {
    model: Arc<Model>,
    opts: SessionOptions,
    threads: usize,
    pool: Option<rayon::ThreadPool>,
    /// Cached plans with their input shapes, least recently used first.
    plans: Vec<(Vec<Shape>, Plan)>,
    arena: Vec<f32>,
    qarena8: Vec<i8>,
    qarena16: Vec<i16>,
    /// The state slots' values, laid out as the current plan says.
    state: Vec<f32>,
    state_shapes: Vec<Shape>,
    /// Reused for the engine shapes of each run's inputs (runs allocate nothing).
    shape_buf: Vec<Shape>,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("arch", &self.model.info().arch)
            .field("threads", &self.threads)
            .finish()
    }
}

/// The element size of the activation arena of `model`.
fn arena_elem_bytes(model: &Model) -> usize {
    match model.quant() {
        Some(q) if q.format == crate::quant::QFormat::Int16x8 => 2,
        Some(_) => 1,
        None => 4,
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
            plans: Vec::new(),
            arena: Vec::new(),
            qarena8: Vec::new(),
            qarena16: Vec::new(),
            state: Vec::new(),
            state_shapes: Vec::new(),
            shape_buf: Vec::new(),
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
        self.plans.last().map_or(0, |(_, p)| p.arena_len) * arena_elem_bytes(&self.model)
    }

    /// Bytes of the state slots of the current plan.
    pub fn state_bytes(&self) -> usize {
        4 * self.state.len()
    }

    /// Builds (or keeps) the plan for an image input of `n` images of `h x w` (the API
    /// takes them NCHW `[n, c, h, w]`; clips of one frame for a temporal model) and sizes the
    /// arena.
    pub fn prepare(&mut self, n: usize, h: usize, w: usize) -> Result<&Plan, Error> {
        let shapes = self.model.input_shapes(n, 1, h, w);
        self.prepare_shapes(&shapes)
    }

    /// Builds (or keeps) the plan for inputs of engine shapes `shapes` (graph input order),
    /// sizes the arena and the state. A plan whose state slots differ in shape from the
    /// current ones starts from zero state.
    pub fn prepare_shapes(&mut self, shapes: &[Shape]) -> Result<&Plan, Error> {
        self.cache_plan(shapes)?;
        let Some((_, plan)) = self.plans.last() else {
            return Err(Error::internal("plan cache empty after insert"));
        };
        let limit = self.memory_limit();
        let (arena_bytes, state_bytes) = plan_bytes(&self.model, plan);
        if arena_bytes.saturating_add(state_bytes) > limit {
            let what = if state_bytes > arena_bytes { "state" } else { "activation arena" };
            let needed = arena_bytes.saturating_add(state_bytes);
            // Not kept: a later `arena_bytes()` reports what is allocated.
            self.plans.pop();
            return Err(Error::MemoryLimit { what, needed, limit });
        }
        match self.model.quant() {
            Some(q) if q.format == crate::quant::QFormat::Int16x8 => grow(&mut self.qarena16, plan.arena_len),
            Some(_) => grow(&mut self.qarena8, plan.arena_len),
            None => grow(&mut self.arena, plan.arena_len),
        }
        if plan.state_shapes != self.state_shapes || self.state.len() != plan.state_len {
            self.state = vec![0.0; plan.state_len];
            self.state_shapes = plan.state_shapes.clone();
        }
        match self.plans.last() {
            Some((_, p)) => Ok(p),
            None => Err(Error::internal("plan cache empty after insert")),
        }
    }

    /// Bytes the activation arena and the state would take for an image input of `n`
    /// images of `h x w`, from the plan alone: nothing is allocated, and no memory limit
    /// applies (for reports such as `stairnet info`).
    pub fn plan_memory(&mut self, n: usize, h: usize, w: usize) -> Result<u64, Error> {
        let shapes = self.model.input_shapes(n, 1, h, w);
        self.cache_plan(&shapes)?;
        let Some((_, plan)) = self.plans.last() else {
            return Err(Error::internal("plan cache empty after insert"));
        };
        let (a, s) = plan_bytes(&self.model, plan);
        // Planned, not allocated: do not leave it as the current plan.
        self.plans.pop();
        Ok(a.saturating_add(s))
    }

    /// The memory limit in bytes.
    fn memory_limit(&self) -> u64 {
        if self.opts.max_memory == 0 {
            DEFAULT_MAX_MEMORY
        } else {
            self.opts.max_memory
        }
    }

    /// Moves the plan for `shapes` to the back of the cache, building it if needed.
    fn cache_plan(&mut self, shapes: &[Shape]) -> Result<(), Error> {
        let entry = match self.plans.iter().position(|(s, _)| s == shapes) {
            Some(i) => self.plans.remove(i),
            None => (shapes.to_vec(), self.build_plan(shapes)?),
        };
        self.plans.push(entry);
        let cap = if self.opts.plan_cache == 0 { PLAN_CACHE } else { self.opts.plan_cache };
        if self.plans.len() > cap {
            self.plans.remove(0);
        }
        Ok(())
    }

    fn build_plan(&self, shapes: &[Shape]) -> Result<Plan, Error> {
        let graph = self.model.graph();
        if self.model.quant().is_some() {
            // Integer programs run unfused, in an arena of their element type.
            return Plan::build(graph, shapes, false);
        }
        let mut plan = Plan::build(graph, shapes, !self.opts.no_fusion)?;
        if !self.opts.no_fusion {
            let threads = if self.pool.is_some() { self.threads } else { 1 };
            plan = plan.fused_segments(graph, threads, self.opts.fused_segments);
        }
        Ok(plan)
    }

    /// Zeroes every state slot: the next run starts a new sequence or video.
    pub fn reset(&mut self) {
        self.state.fill(0.0);
    }

    /// The current value of state slot `name` (engine layout), zeros before the first run.
    pub fn state(&self, name: &str) -> Result<Tensor, Error> {
        let graph = self.model.graph();
        let slot = graph.states.iter().position(|s| s.name == name).ok_or_else(|| Error::UnknownName {
            kind: "state",
            name: name.to_string(),
            known: graph.states.iter().map(|s| s.name.clone()).collect(),
        })?;
        let Some((_, plan)) = self.plans.last() else {
            return Err(Error::InvalidConfig { key: "state".into(), reason: "no run prepared yet".into() });
        };
        let (r, s) = (plan.states[slot].clone(), plan.state_shapes[slot]);
        Tensor::new(s.dims().to_vec(), self.state[r.start..r.start + s.numel()].to_vec())
    }

    /// Runs on the single input `input` (NCHW `[n, c, h, w]` for images), returning the first
    /// output (`[n, classes]` for classifiers).
    pub fn run(&mut self, input: &Tensor) -> Result<Tensor, Error> {
        let mut outs = self.run_all(&[input])?;
        if outs.is_empty() {
            return Err(Error::internal("graph has no output"));
        }
        Ok(outs.swap_remove(0))
    }

    /// Runs on one tensor per graph input (in [`Model::input_names`] order) and returns
    /// every output (in [`Model::output_names`] order). Images and clips are channels-first
    /// at this edge (`[N, C, H, W]`, `[N, T, C, H, W]`), sequences `[N, T, C]`.
    pub fn run_all(&mut self, inputs: &[&Tensor]) -> Result<Vec<Tensor>, Error> {
        let shapes =
            self.check_inputs(&inputs.iter().map(|t| (t.shape(), t.data().len())).collect::<Vec<_>>())?;
        self.prepare_shapes(&shapes)?;
        let out_shapes = self.plans.last().map(|(_, p)| p.output_shapes()).unwrap_or_default();
        let mut bufs: Vec<Vec<f32>> = out_shapes.iter().map(|s| vec![0.0; s.numel()]).collect();
        {
            let datas: Vec<&[f32]> = inputs.iter().map(|t| t.data()).collect();
            let mut outs: Vec<&mut [f32]> = bufs.iter_mut().map(|b| b.as_mut_slice()).collect();
            self.execute(&datas, &mut outs)?;
        }
        out_shapes.iter().zip(bufs).map(|(s, b)| Tensor::new(api_output_dims(*s), b)).collect()
    }

    /// [`Session::run_all`] with inputs and outputs by name.
    pub fn run_named(&mut self, inputs: &[(&str, &Tensor)]) -> Result<Vec<(String, Tensor)>, Error> {
        let graph = self.model.graph();
        let mut ordered: Vec<Option<&Tensor>> = vec![None; graph.inputs.len()];
        let known = || graph.inputs.iter().map(|i| i.name.clone()).collect::<Vec<_>>();
        for (name, t) in inputs {
            let i = graph.inputs.iter().position(|gi| gi.name == *name).ok_or_else(|| {
                Error::UnknownName { kind: "input", name: name.to_string(), known: known() }
            })?;
            ordered[i] = Some(t);
        }
        let mut list = Vec::with_capacity(ordered.len());
        for (gi, t) in graph.inputs.iter().zip(&ordered) {
            list.push(t.ok_or_else(|| Error::InvalidConfig {
                key: gi.name.clone(),
                reason: "input not given".into(),
            })?);
        }
        let names: Vec<String> = graph.outputs().iter().map(|o| o.0.to_string()).collect();
        Ok(names.into_iter().zip(self.run_all(&list)?).collect())
    }

    /// Runs on the single input `input` of API shape `shape` into `out` (the first output's
    /// values). Allocates nothing once the plan for this shape exists.
    pub fn run_into(&mut self, shape: &[usize], input: &[f32], out: &mut [f32]) -> Result<(), Error> {
        let mut shapes = std::mem::take(&mut self.shape_buf);
        let checked = self.check_inputs_into(&[(shape, input.len())], &mut shapes);
        let prepared = checked.and_then(|_| self.prepare_shapes(&shapes).map(|_| ()));
        self.shape_buf = shapes;
        prepared?;
        self.execute(&[input], &mut [out])
    }

    /// Runs like [`Session::run`] and also returns the outputs of the named nodes (API
    /// layouts, in the order of `nodes`), for localising differences against a reference.
    /// Allocates.
    pub fn run_capture(&mut self, input: &Tensor, nodes: &[&str]) -> Result<(Tensor, Vec<Tensor>), Error> {
        let shapes = self.check_inputs(&[(input.shape(), input.data().len())])?;
        let graph = self.model.graph();
        let mut wanted = Vec::with_capacity(nodes.len());
        for name in nodes {
            let idx = graph.nodes.iter().position(|nd| nd.name == *name).ok_or_else(|| {
                Error::UnknownName { kind: "node", name: (*name).to_string(), known: Vec::new() }
            })?;
            wanted.push(idx);
        }
        if self.model.quant().is_some() {
            return Err(Error::InvalidConfig {
                key: "capture".into(),
                reason: "captures run the float graph; this model is an integer program".into(),
            });
        }
        // Unfused, in its own arena and state: every node's output exists once.
        let plan = Plan::build(graph, &shapes, true)?;
        let mut arena_buf = vec![0.0f32; plan.arena_len + slack::<f32>()];
        let arena = &mut aligned(&mut arena_buf)[..plan.arena_len];
        let mut state = self.state_for(&plan);
        let cx = RunCx { isa: self.model.isa(), pool: self.pool.as_ref(), threads: self.threads };
        to_engine(
            cx.isa,
            input.data(),
            plan.inputs[0].shape,
            &mut arena[plan.inputs[0].range.clone()],
            None,
            1,
        );
        let mut captured: Vec<Option<Tensor>> = vec![None; wanted.len()];
        let _ftz = stairnet_ops::fpenv::DenormalGuard::new();
        for step in &plan.steps {
            exec::run_step(graph, step, arena, &mut state, &cx)?;
            for (slot, &idx) in captured.iter_mut().zip(&wanted) {
                if idx == step.node {
                    let s = step.out_shape;
                    let mut t = vec![0.0f32; s.numel()];
                    to_api(&arena[step.output.start..step.output.start + s.numel()], s, &mut t);
                    *slot = Some(Tensor::new(api_output_dims(s), t)?);
                }
            }
        }
        let o = &plan.outputs[0];
        let mut out = vec![0.0f32; o.shape.numel()];
        to_api(&arena[o.range.start..o.range.start + o.shape.numel()], o.shape, &mut out);
        let taps = captured.into_iter().map(|t| t.unwrap_or_else(|| Tensor::zeros(vec![0]))).collect();
        Ok((Tensor::new(api_output_dims(o.shape), out)?, taps))
    }

    /// A copy of the session's state laid out for `plan` (zeros if the layouts differ).
    fn state_for(&self, plan: &Plan) -> Vec<f32> {
        if plan.state_shapes == self.state_shapes && plan.state_len == self.state.len() {
            self.state.clone()
        } else {
            vec![0.0; plan.state_len]
        }
    }

    /// Runs once and returns the wall time and multiply-accumulates of every step, for
    /// profiling. Allocates.
    pub fn profile(&mut self, input: &Tensor) -> Result<Vec<ProfileRow>, Error> {
        let shapes = self.check_inputs(&[(input.shape(), input.data().len())])?;
        self.prepare_shapes(&shapes)?;
        let model = Arc::clone(&self.model);
        let Some((_, plan)) = self.plans.last() else { return Err(Error::internal("no plan")) };
        let (pool, threads) = (self.pool.as_ref(), self.threads);
        if let Some(q) = model.quant() {
            let mut out = vec![0.0f32; plan.output_shape().numel()];
            let mut secs = Vec::with_capacity(plan.steps.len() + 1);
            let (a8, a16) = (aligned(&mut self.qarena8), aligned(&mut self.qarena16));
            let mut result = Ok(());
            let mut run = || {
                result = crate::quant::exec::execute(
                    q,
                    plan,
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
            result?;
            let mut rows = vec![ProfileRow {
                name: "quantize_input".to_string(),
                kind: "quantize",
                secs: secs.first().copied().unwrap_or(0.0),
                macs: 0,
            }];
            for (step, t) in plan.steps.iter().zip(secs.iter().skip(1)) {
                let node = &model.graph().nodes[step.node];
                rows.push(ProfileRow {
                    name: node.name.clone(),
                    kind: node.op.kind(),
                    secs: *t,
                    macs: step.macs + step.attn_macs,
                });
            }
            return Ok(rows);
        }
        let arena = &mut aligned(&mut self.arena)[..plan.arena_len];
        let state = &mut self.state[..];
        let cx = RunCx { isa: model.isa(), pool, threads };
        let p0 = &plan.inputs[0];
        to_engine(cx.isa, input.data(), p0.shape, &mut arena[p0.range.clone()], None, 1);
        let mut times = Vec::with_capacity(plan.steps.len());
        let graph = model.graph();
        let mut result = Ok(());
        let mut run_all = |arena: &mut [f32]| {
            for step in &plan.steps {
                let t = std::time::Instant::now();
                if let Err(e) = exec::run_step(graph, step, arena, state, &cx) {
                    result = Err(e);
                    return;
                }
                let node = &graph.nodes[step.node];
                let kind = if matches!(step.kind, StepKind::Fused(_)) { "fused_ir" } else { node.op.kind() };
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
        result?;
        Ok(times)
    }

    /// Checks API-edge input shapes against the graph inputs; returns their engine shapes.
    fn check_inputs(&self, given: &[(&[usize], usize)]) -> Result<Vec<Shape>, Error> {
        let mut shapes = Vec::with_capacity(given.len());
        self.check_inputs_into(given, &mut shapes)?;
        Ok(shapes)
    }

    /// [`Session::check_inputs`] into a reused buffer.
    fn check_inputs_into(&self, given: &[(&[usize], usize)], shapes: &mut Vec<Shape>) -> Result<(), Error> {
        shapes.clear();
        let graph = self.model.graph();
        if given.len() != graph.inputs.len() {
            return Err(Error::InputShape {
                expected: format!("{} input tensor(s)", graph.inputs.len()),
                found: vec![given.len()],
                reason: "wrong number of inputs".into(),
            });
        }
        for (gi, &(shape, len)) in graph.inputs.iter().zip(given) {
            shapes.push(check_input(gi.layout, gi.channels, shape, len)?);
        }
        Ok(())
    }

    /// Runs the current plan (the last prepared) on API-edge `inputs` into `outs`.
    fn execute(&mut self, inputs: &[&[f32]], outs: &mut [&mut [f32]]) -> Result<(), Error> {
        if self.opts.non_finite == NonFinitePolicy::Error {
            for x in inputs {
                if let Some(index) = first_non_finite(x) {
                    return Err(Error::NonFiniteInput { index, value: x[index] });
                }
            }
        }
        let model = &*self.model;
        let Some((_, plan)) = self.plans.last() else { return Err(Error::internal("no plan")) };
        if outs.len() != plan.outputs.len() || inputs.len() != plan.inputs.len() {
            return Err(Error::internal("input or output count differs from the plan"));
        }
        for (o, p) in outs.iter().zip(&plan.outputs) {
            if o.len() != p.shape.numel() {
                return Err(Error::InputShape {
                    expected: format!("an output buffer of {} values", p.shape.numel()),
                    found: vec![o.len()],
                    reason: "output buffer has the wrong length".into(),
                });
            }
        }
        let (pool, threads) = (self.pool.as_ref(), self.threads);
        if let Some(q) = model.quant() {
            let (a8, a16) = (aligned(&mut self.qarena8), aligned(&mut self.qarena16));
            let (x, out) = (inputs[0], &mut *outs[0]);
            let mut result = Ok(());
            let mut run =
                || result = crate::quant::exec::execute(q, plan, a8, a16, x, out, pool, threads, None);
            match pool {
                Some(p) => install_spinning(p, threads, run),
                None => run(),
            }
            return result;
        }
        let arena = &mut aligned(&mut self.arena)[..plan.arena_len];
        let state = &mut self.state[..];
        let graph = model.graph();
        let cx = RunCx { isa: model.isa(), pool, threads };
        // One entry into the pool per run (not per step): rayon's injector queue allocates a
        // block every 63 injected jobs, so this keeps runs allocation-free but for that.
        let mut result = Ok(());
        let mut run_all = |arena: &mut [f32]| {
            for (x, p) in inputs.iter().zip(&plan.inputs) {
                to_engine(cx.isa, x, p.shape, &mut arena[p.range.clone()], pool, threads);
            }
            for step in &plan.steps {
                if let Err(e) = exec::run_step(graph, step, arena, state, &cx) {
                    result = Err(e);
                    return;
                }
            }
        };
        let ftz = stairnet_ops::fpenv::DenormalGuard::new();
        match pool {
            Some(p) => install_spinning(p, threads, || run_all(arena)),
            None => run_all(arena),
        }
        drop(ftz);
        result?;
        for (o, p) in outs.iter_mut().zip(&plan.outputs) {
            to_api(&arena[p.range.start..p.range.start + p.shape.numel()], p.shape, o);
        }
        if self.opts.non_finite == NonFinitePolicy::Error {
            for o in outs.iter() {
                if let Some(index) = o.iter().position(|v| !v.is_finite()) {
                    return Err(Error::NonFiniteOutput { index });
                }
            }
        }
        Ok(())
    }
}

/// Bytes of the arena (in the model's element type) and of the state of `plan`.
fn plan_bytes(model: &Model, plan: &Plan) -> (u64, u64) {
    let elem = arena_elem_bytes(model) as u64;
    ((plan.arena_len as u64).saturating_mul(elem), (plan.state_len as u64).saturating_mul(4))
}

/// Grows `buf` to hold `len` elements after alignment.
fn grow<T: Default + Clone>(buf: &mut Vec<T>, len: usize) {
    if buf.len() < len + slack::<T>() {
        buf.resize(len + slack::<T>(), T::default());
    }
}

/// API-edge dims of an engine value: channels-first images, as stored otherwise.
fn api_output_dims(s: Shape) -> Vec<usize> {
    s.api_dims()
}

/// Position of the channel axis in the API-edge tensor of `layout`.
fn api_channel_axis(layout: Layout) -> usize {
    match layout {
        Layout::Nhwc | Layout::Nc => 1,
        Layout::Nthwc | Layout::Ntc => 2,
    }
}

/// Checks one API-edge input of `shape` with `len` values against a graph input.
fn check_input(layout: Layout, c: usize, shape: &[usize], len: usize) -> Result<Shape, Error> {
    let expected = || match layout {
        Layout::Nhwc => format!("[N, {c}, H, W] float32"),
        Layout::Nthwc => format!("[N, T, {c}, H, W] float32"),
        Layout::Ntc => format!("[N, T, {c}] float32"),
        Layout::Nc => format!("[N, {c}] float32"),
    };
    let err = |reason: String| Error::InputShape { expected: expected(), found: shape.to_vec(), reason };
    if shape.len() != layout.rank() {
        return Err(err(format!("rank {} (need {})", shape.len(), layout.rank())));
    }
    if shape.contains(&0) {
        return Err(err(match layout {
            Layout::Nhwc => "batch, height and width must be at least 1".into(),
            _ => "every axis must be at least 1".into(),
        }));
    }
    let ca = api_channel_axis(layout);
    if shape[ca] != c {
        return Err(err(format!("{} channels (need {c})", shape[ca])));
    }
    let numel = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if numel != Some(len) {
        return Err(err(format!("{len} values for this shape")));
    }
    Shape::from_api_dims(layout, shape).ok_or_else(|| Error::internal("rank checked above"))
}
