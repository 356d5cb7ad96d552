//! The GPU ensemble engine: the Euler–Maruyama kernels as structs that own their
//! pipelines and encode their dispatches ([`EmKernel`]), and the backend the batch
//! driver runs ([`GpuKernel`]): batches within the adapter's limits, each batch's steps
//! split into short dispatches.
//!
//! Neither split changes a number: the noise is a pure function of (seed, path, step,
//! edge) and the state is carried exactly in `f32` from one dispatch to the next.

use super::context::GpuContext;
use super::shaders::{self, PhiloxMul};
use crate::error::{Error, Result};
use crate::kernel::{
    base_params, check_fits_f32, drive, final_phi_of, BatchResult, EmParams, KernelKind, LargeShape, PathKernel, PathStats, PhiloxQuery,
    Progress, SmallShape, SMALL_WORKGROUP,
};
use crate::rng;
use crate::scenario::Resolved;
use std::sync::Arc;
use std::time::Instant;

/// Options of a GPU run.
#[derive(Clone, Debug, PartialEq)]
pub struct GpuRunOptions {
    /// Cap on paths per batch (default: none; the adapter's limits and a memory budget decide).
    pub max_batch_paths: Option<u32>,
    /// Device memory one batch may use, in bytes (default: 512 MiB).
    pub memory_budget: u64,
    /// Target length of one dispatch, in milliseconds (default: 40).
    pub target_dispatch_ms: f64,
    /// Force the kernel (default: small when the formation fits, else large).
    pub kernel: Option<KernelKind>,
    /// Force Philox's multiply (default: the context's choice, see [`choose_philox_mul`]).
    pub philox_mul: Option<PhiloxMul>,
}

impl Default for GpuRunOptions {
    fn default() -> Self {
        GpuRunOptions { max_batch_paths: None, memory_budget: 512 << 20, target_dispatch_ms: 40.0, kernel: None, philox_mul: None }
    }
}

/// An Euler–Maruyama kernel compiled for one system.
pub struct EmKernel {
    /// Which kernel.
    pub kind: KernelKind,
    pipeline: Arc<wgpu::ComputePipeline>,
    /// Graph and target buffers of the large kernel.
    large_inputs: Option<(wgpu::Buffer, wgpu::Buffer)>,
    n_coords: usize,
    n_edges: usize,
    dim: usize,
}

impl EmKernel {
    /// Compiles (or fetches from the cache) the kernel for `res`'s system with the
    /// context's Philox multiply (measured on first use: [`choose_philox_mul`]).
    pub fn new(ctx: &GpuContext, res: &Resolved, kind: Option<KernelKind>) -> Result<Self> {
        let mul = choose_philox_mul(ctx, res)?;
        Self::with_mul(ctx, res, kind, mul)
    }

    /// [`EmKernel::new`] with a given Philox multiply.
    pub fn with_mul(ctx: &GpuContext, res: &Resolved, kind: Option<KernelKind>, mul: PhiloxMul) -> Result<Self> {
        check_fits_f32(res)?;
        let sys = &res.system;
        let n_eps = res.record.eps.len();
        let kind = KernelKind::check(kind.unwrap_or(KernelKind::for_system(sys)), sys)?;
        let (pipeline, large_inputs) = match kind {
            KernelKind::Small => (
                ctx.pipeline("em_small", &shaders::em_small_source(&SmallShape::new(sys, n_eps), mul, res.scenario.scheme), "em_small")?,
                None,
            ),
            KernelKind::Large => {
                let sh = LargeShape::new(sys, n_eps);
                let g = ctx.storage_buffer("graph", &sh.graph, false);
                let t = ctx.storage_buffer("targets", &sh.targets, false);
                (ctx.pipeline("em_large", &shaders::em_large_source(&sh, mul, res.scenario.scheme), "em_large")?, Some((g, t)))
            }
        };
        Ok(EmKernel { kind, pipeline, large_inputs, n_coords: sys.n_coords(), n_edges: sys.graph.n_edges(), dim: sys.dim() })
    }

    /// Device bytes one path needs.
    pub fn bytes_per_path(&self, n_checkpoints: usize) -> u64 {
        let mut b = (self.n_coords * 4 + std::mem::size_of::<PathStats>() + n_checkpoints * 4) as u64;
        if self.kind == KernelKind::Large {
            b += (2 * self.n_edges * self.dim * 4) as u64;
        }
        b
    }

    /// Workgroups for `n_paths` paths as a 2-D grid within the per-dimension limit, and the
    /// number of paths per grid row.
    pub fn grid(&self, ctx: &GpuContext, n_paths: u32) -> (u32, u32, u32) {
        let max = ctx.limits.max_compute_workgroups_per_dimension.max(1);
        let (groups, per_group) = match self.kind {
            KernelKind::Small => (n_paths.div_ceil(SMALL_WORKGROUP), SMALL_WORKGROUP),
            KernelKind::Large => (n_paths, 1),
        };
        let x = groups.clamp(1, max);
        let y = groups.div_ceil(x).max(1);
        (x, y, x * per_group)
    }

    /// Encodes one dispatch over the batch's buffers.
    pub fn encode(&self, enc: &mut wgpu::CommandEncoder, bind_group: &wgpu::BindGroup, grid: (u32, u32)) {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("em"), timestamp_writes: None });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, bind_group, &[]);
        pass.dispatch_workgroups(grid.0, grid.1, 1);
    }

    fn bind_group(&self, ctx: &GpuContext, bufs: &BatchBuffers) -> wgpu::BindGroup {
        let layout = self.pipeline.get_bind_group_layout(0);
        let mut entries = vec![
            wgpu::BindGroupEntry { binding: 0, resource: bufs.params.as_entire_binding() },
            wgpu::BindGroupEntry { binding: 1, resource: bufs.state.as_entire_binding() },
            wgpu::BindGroupEntry { binding: 2, resource: bufs.stats.as_entire_binding() },
            wgpu::BindGroupEntry { binding: 3, resource: bufs.phi.as_entire_binding() },
        ];
        if let (Some((g, t)), Some(scratch)) = (&self.large_inputs, &bufs.edge_inc) {
            entries.push(wgpu::BindGroupEntry { binding: 4, resource: g.as_entire_binding() });
            entries.push(wgpu::BindGroupEntry { binding: 5, resource: t.as_entire_binding() });
            entries.push(wgpu::BindGroupEntry { binding: 6, resource: scratch.as_entire_binding() });
        }
        ctx.device.create_bind_group(&wgpu::BindGroupDescriptor { label: Some("em"), layout: &layout, entries: &entries })
    }
}

struct BatchBuffers {
    params: wgpu::Buffer,
    state: wgpu::Buffer,
    stats: wgpu::Buffer,
    phi: wgpu::Buffer,
    edge_inc: Option<wgpu::Buffer>,
}

/// The largest batch the adapter's limits, the memory budget and the options allow.
pub fn batch_paths(ctx: &GpuContext, kernel: &EmKernel, res: &Resolved, opts: &GpuRunOptions) -> u32 {
    let n_ck = res.grid.n_checkpoints();
    let max_binding = ctx.limits.max_storage_buffer_binding_size.min(ctx.limits.max_buffer_size);
    let per_buffer = [
        (kernel.n_coords * 4) as u64,
        std::mem::size_of::<PathStats>() as u64,
        (n_ck * 4) as u64,
        // The large kernel's two edge slots per path (see shaders/em_large.wgsl).
        if kernel.kind == KernelKind::Large { (2 * kernel.n_edges * kernel.dim * 4) as u64 } else { 1 },
    ];
    let mut n = per_buffer.iter().map(|&b| max_binding / b.max(1)).min().unwrap_or(1);
    n = n.min(opts.memory_budget / kernel.bytes_per_path(n_ck).max(1));
    n = n.min(u32::MAX as u64);
    if let Some(m) = opts.max_batch_paths {
        n = n.min(m as u64);
    }
    n.max(1) as u32
}

/// Totals of a GPU run.
#[derive(Clone, Debug, PartialEq)]
pub struct GpuRunInfo {
    /// Batches run.
    pub batches: u32,
    /// Dispatches submitted.
    pub dispatches: u64,
    /// Paths per full batch.
    pub batch_paths: u32,
    /// Longest single dispatch, in seconds.
    pub longest_dispatch_s: f64,
    /// The kernel used.
    pub kernel: KernelKind,
    /// Bytes copied from the device to the host (final states, statistics, Φ checkpoints).
    pub bytes_read: u64,
    /// Paths run.
    pub paths: u64,
}

impl GpuRunInfo {
    /// Bytes read back per path.
    pub fn bytes_read_per_path(&self) -> f64 {
        self.bytes_read as f64 / self.paths.max(1) as f64
    }
}

/// The Philox multiply of this context: the one set, else — where the adapter offers
/// `SHADER_INT64` — the faster of the two on a short dispatch of `res`'s small kernel
/// (both give the same bits; on lavapipe the 64-bit product was slower), remembered for
/// later kernels. Never assumed from the adapter's name or type.
pub fn choose_philox_mul(ctx: &GpuContext, res: &Resolved) -> Result<PhiloxMul> {
    if let Some(m) = ctx.philox_mul() {
        return Ok(m);
    }
    let muls = ctx.philox_muls();
    let chosen = if muls.len() == 1 || !crate::kernel::is_small(&res.system) {
        PhiloxMul::Halves
    } else {
        let probe =
            crate::scenario::Scenario { paths: 4096, t_end: res.grid.dt * 256.0, checkpoints: 1, ..res.scenario.clone() }.resolve()?;
        let mut best = (f64::INFINITY, PhiloxMul::Halves);
        for &m in &muls {
            let mut k = GpuKernel::with_kernel(
                ctx,
                EmKernel::with_mul(ctx, &probe, Some(KernelKind::Small), m)?,
                &probe,
                &GpuRunOptions::default(),
            );
            let init = crate::kernel::sample_initial_conditions(&probe, 0, 4096);
            k.run_batch(&probe, 0, &init, &|_| true)?; // warm-up: pipeline creation, first dispatch
            let t0 = Instant::now();
            k.run_batch(&probe, 0, &init, &|_| true)?;
            let secs = t0.elapsed().as_secs_f64();
            if secs < best.0 {
                best = (secs, m);
            }
        }
        best.1
    };
    ctx.set_philox_mul(chosen)?;
    Ok(chosen)
}

/// The GPU backend for one run: the compiled kernel and the dispatch length it has
/// adapted to, kept across batches.
pub struct GpuKernel<'a> {
    ctx: &'a GpuContext,
    kernel: EmKernel,
    opts: GpuRunOptions,
    steps_per_dispatch: Option<u32>,
    /// Totals so far.
    pub info: GpuRunInfo,
}

impl<'a> GpuKernel<'a> {
    /// Compiles the kernel for `res` (cached pipelines make this cheap after the first).
    pub fn new(ctx: &'a GpuContext, res: &Resolved, opts: &GpuRunOptions) -> Result<Self> {
        let kernel = match opts.philox_mul {
            Some(m) => EmKernel::with_mul(ctx, res, opts.kernel, m)?,
            None => EmKernel::new(ctx, res, opts.kernel)?,
        };
        Ok(Self::with_kernel(ctx, kernel, res, opts))
    }

    /// The backend around a compiled kernel.
    pub fn with_kernel(ctx: &'a GpuContext, kernel: EmKernel, res: &Resolved, opts: &GpuRunOptions) -> Self {
        let batch = batch_paths(ctx, &kernel, res, opts);
        let info = GpuRunInfo {
            batches: 0,
            dispatches: 0,
            batch_paths: batch,
            longest_dispatch_s: 0.0,
            kernel: kernel.kind,
            bytes_read: 0,
            paths: 0,
        };
        GpuKernel { ctx, kernel, opts: opts.clone(), steps_per_dispatch: None, info }
    }
}

/// A dispatch length that keeps every dispatch on a noise-group boundary: a positive
/// multiple of [`rng::NOISE_GROUP_ALIGN`] (the last dispatch of a run may be shorter).
fn noise_aligned(steps: u32) -> u32 {
    (steps / rng::NOISE_GROUP_ALIGN).max(1) * rng::NOISE_GROUP_ALIGN
}

impl PathKernel for GpuKernel<'_> {
    fn default_batch(&self, _res: &Resolved) -> u32 {
        self.info.batch_paths
    }

    fn max_batch(&self, res: &Resolved) -> u32 {
        batch_paths(self.ctx, &self.kernel, res, &GpuRunOptions { max_batch_paths: None, ..self.opts.clone() })
    }

    fn run_batch(&mut self, res: &Resolved, offset: u32, init: &[f64], progress: &Progress<'_>) -> Result<BatchResult> {
        let (ctx, kernel) = (self.ctx, &self.kernel);
        let base = base_params(res);
        let n_ck = res.grid.n_checkpoints();
        let total_steps = res.grid.steps;
        let n = (init.len() / kernel.n_coords) as u32;
        let edges = res.system.graph.n_edges().max(1) as u64;
        // Start small enough that even a slow adapter returns quickly, then adapt.
        let mut steps_per_dispatch = noise_aligned(
            self.steps_per_dispatch.unwrap_or(((1u64 << 22) / (n as u64 * edges)).clamp(1, total_steps as u64) as u32).min(total_steps),
        );
        let a0: Vec<f32> = init.iter().map(|&v| v as f32).collect();
        let bufs = BatchBuffers {
            params: ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("params"),
                size: std::mem::size_of::<EmParams>() as u64,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }),
            state: ctx.storage_buffer("state", &a0, true),
            stats: ctx.storage_buffer("stats", &vec![PathStats::fresh(); n as usize], true),
            phi: ctx.storage_buffer("phi", &vec![0f32; n as usize * n_ck], true),
            edge_inc: (kernel.kind == KernelKind::Large)
                .then(|| ctx.storage_buffer("edge_inc", &vec![0f32; n as usize * 2 * kernel.n_edges * kernel.dim], false)),
        };
        let bind_group = kernel.bind_group(ctx, &bufs);
        let (gx, gy, per_row) = kernel.grid(ctx, n);
        let mut step = 0u32;
        while step < total_steps {
            let count = steps_per_dispatch.min(total_steps - step);
            let params = EmParams { path_offset: offset, n_paths: n, step_begin: step, step_count: count, paths_per_row: per_row, ..base };
            ctx.queue.write_buffer(&bufs.params, 0, bytemuck::bytes_of(&params));
            let mut enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("em") });
            kernel.encode(&mut enc, &bind_group, (gx, gy));
            let t0 = Instant::now();
            ctx.queue.submit([enc.finish()]);
            ctx.wait()?;
            let secs = t0.elapsed().as_secs_f64();
            self.info.dispatches += 1;
            self.info.longest_dispatch_s = self.info.longest_dispatch_s.max(secs);
            step += count;
            // Aim the next dispatch at the target length, growing at most fourfold.
            let ideal = count as f64 * self.opts.target_dispatch_ms / (secs * 1e3).max(1e-3);
            steps_per_dispatch = noise_aligned((ideal.min(count as f64 * 4.0).max(1.0) as u32).min(total_steps));
            if !progress(n as u64 * count as u64) {
                return Err(Error::Interrupted);
            }
        }
        self.steps_per_dispatch = Some(steps_per_dispatch);
        let final_state: Vec<f32> = ctx.read_buffer(&bufs.state, n as usize * kernel.n_coords)?;
        let final_phi = final_phi_of(res, &final_state);
        let stats: Vec<PathStats> = ctx.read_buffer(&bufs.stats, n as usize)?;
        let phi: Vec<f32> = ctx.read_buffer(&bufs.phi, n as usize * n_ck)?;
        self.info.batches += 1;
        self.info.paths += n as u64;
        self.info.bytes_read +=
            (std::mem::size_of_val(&final_state[..]) + std::mem::size_of_val(&stats[..]) + std::mem::size_of_val(&phi[..])) as u64;
        Ok(BatchResult { path_offset: offset, n_paths: n, final_state, stats, phi, final_phi })
    }
}

/// Runs the paths `first .. first + count` of the scenario on the GPU under the batch
/// driver. `progress` gets the path-steps done after every dispatch and may return false
/// to stop; `on_batch` gets each finished batch in path order.
pub fn run_paths(
    ctx: &GpuContext,
    res: &Resolved,
    first: u32,
    count: u32,
    opts: &GpuRunOptions,
    progress: &Progress<'_>,
    on_batch: &mut dyn FnMut(BatchResult) -> Result<()>,
) -> Result<GpuRunInfo> {
    let mut k = GpuKernel::new(ctx, res, opts)?;
    drive(res, &mut k, first, count, None, progress, on_batch)?;
    Ok(k.info)
}

/// What the Philox test kernel returns per query.
#[derive(Clone, Debug, PartialEq)]
pub struct PhiloxOutputs {
    /// The raw Philox4x32-10 words.
    pub words: Vec<[u32; 4]>,
    /// The four normals of the same counter.
    pub normals: Vec<[f32; 4]>,
}

/// Evaluates Philox4x32-10 and the normals of each query on the GPU
/// (`shaders/philox_words.wgsl`).
pub fn philox_words(ctx: &GpuContext, queries: &[PhiloxQuery]) -> Result<PhiloxOutputs> {
    philox_words_with(ctx, queries, ctx.philox_mul().unwrap_or(PhiloxMul::Halves))
}

/// [`philox_words`] with a given Philox multiply.
pub fn philox_words_with(ctx: &GpuContext, queries: &[PhiloxQuery], mul: PhiloxMul) -> Result<PhiloxOutputs> {
    let pipeline = ctx.pipeline("philox_words", &shaders::philox_words_source(mul), "philox_words")?;
    let n = queries.len();
    let q = ctx.storage_buffer("queries", queries, false);
    let w = ctx.storage_buffer("words", &vec![[0u32; 4]; n], true);
    let z = ctx.storage_buffer("normals", &vec![[0f32; 4]; n], true);
    let bg = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("philox_words"),
        layout: &pipeline.get_bind_group_layout(0),
        entries: &[
            wgpu::BindGroupEntry { binding: 0, resource: q.as_entire_binding() },
            wgpu::BindGroupEntry { binding: 1, resource: w.as_entire_binding() },
            wgpu::BindGroupEntry { binding: 2, resource: z.as_entire_binding() },
        ],
    });
    let mut enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("philox_words") });
    {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("philox_words"), timestamp_writes: None });
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &bg, &[]);
        pass.dispatch_workgroups((n as u32).div_ceil(64), 1, 1);
    }
    ctx.queue.submit([enc.finish()]);
    Ok(PhiloxOutputs { words: ctx.read_buffer(&w, n)?, normals: ctx.read_buffer(&z, n)? })
}
