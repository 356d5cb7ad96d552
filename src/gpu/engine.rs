//! The GPU ensemble engine: the Euler–Maruyama kernels and the checkpoint binning as
//! structs that own their pipelines and encode their dispatches ([`EmKernel`],
//! [`BinKernel`]), and the backend the batch driver runs ([`GpuKernel`]): batches within
//! the adapter's limits, each batch's steps split into short dispatches.
//!
//! Neither split changes a number: the noise is a pure function of (seed, path, step,
//! edge) and the state is carried exactly in `f32` from one dispatch to the next.

use super::context::{GpuContext, Staged};
use super::shaders::{self, PhiloxMul};
use crate::error::{Error, Result};
use crate::kernel::bins::{self, BinLayout};
use crate::kernel::{
    base_params, cell_params, check_fits_f32, drive, final_phi_of, sample_initial_conditions,
    split_batches, BatchResult, BinParams, CellParams, EmParams, KernelKind, LargeShape,
    PathKernel, PathStats, PhiloxQuery, Progress, SmallShape, CUT_SHORT, HUB_SEGMENT,
    SMALL_WORKGROUP,
};
use crate::rng;
use crate::scenario::Resolved;
use crate::stats::{CheckpointStats, LogHistogram};
use std::sync::Arc;
use std::time::Instant;

/// Options of a GPU run.
#[derive(Clone, Debug, PartialEq)]
pub struct GpuRunOptions {
    /// Cap on paths per batch (default: none; the adapter's limits and a memory budget decide).
    pub max_batch_paths: Option<u32>,
    /// Device memory the resident batches may use together, in bytes; two are resident at
    /// a time, so one batch gets half (default: 512 MiB).
    pub memory_budget: u64,
    /// Target length of one dispatch, in milliseconds (default: 40).
    pub target_dispatch_ms: f64,
    /// Steps of every dispatch, rounded down to a noise group (default: none: adapted to
    /// `target_dispatch_ms` within the driver's loop limit). A fixed length is run as
    /// asked, even beyond a driver's loop limit: a path cut short there is an error.
    pub dispatch_steps: Option<u32>,
    /// Force the kernel (default: small when the formation fits, else large).
    pub kernel: Option<KernelKind>,
    /// Force Philox's multiply (default: the context's choice, see [`choose_philox_mul`]).
    pub philox_mul: Option<PhiloxMul>,
    /// How checkpoint Φ comes back (default: auto, see [`CheckpointReadback`]).
    pub checkpoints: CheckpointReadback,
}

impl Default for GpuRunOptions {
    fn default() -> Self {
        GpuRunOptions {
            max_batch_paths: None,
            memory_budget: 512 << 20,
            target_dispatch_ms: 40.0,
            dispatch_steps: None,
            kernel: None,
            philox_mul: None,
            checkpoints: CheckpointReadback::Auto,
        }
    }
}

/// How a batch's checkpoint Φ comes back to the host. The run's statistics are the same
/// bits either way; binned, only the batch's first path's values come back per path.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum CheckpointReadback {
    /// Binned on the device ([`BinKernel`]) when that reads back fewer words than the
    /// paths' values (batches of more paths than a checkpoint has words, about 2400),
    /// else every path's values.
    #[default]
    Auto,
    /// Every path's values (for path-by-path comparisons).
    PerPath,
    /// Binned whenever the device can (the words fit its limits), whatever the batch size.
    Binned,
}

/// The checkpoint-binning kernel (`shaders/bin_checkpoints.wgsl`): its pipeline, the
/// histogram slots' `f32` thresholds on the device, and the words' layout.
pub struct BinKernel {
    pipeline: Arc<wgpu::ComputePipeline>,
    thresholds: wgpu::Buffer,
    /// The words of one checkpoint.
    pub layout: BinLayout,
    template: LogHistogram,
}

impl BinKernel {
    /// The kernel for the accumulator's Φ bins; None when the adapter's workgroup memory
    /// cannot hold one checkpoint's words (then batches come back per path).
    pub fn new(ctx: &GpuContext) -> Result<Option<Self>> {
        let template = LogHistogram::default();
        let layout = BinLayout::device(&template);
        if (layout.stride() * 4) as u64 > ctx.limits.max_compute_workgroup_storage_size as u64 {
            return Ok(None);
        }
        let pipeline = ctx.pipeline(
            "bin_checkpoints",
            &shaders::bin_checkpoints_source(&layout),
            "bin_checkpoints",
        )?;
        let thresholds = ctx.storage_buffer("thresholds", &layout.thresholds(&template), false);
        Ok(Some(BinKernel { pipeline, thresholds, layout, template }))
    }

    /// Encodes the binning of a batch (after its last Euler–Maruyama dispatch).
    pub fn encode(
        &self,
        enc: &mut wgpu::CommandEncoder,
        bind_group: &wgpu::BindGroup,
        grid: (u32, u32),
    ) {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("bin_checkpoints"),
            timestamp_writes: None,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, bind_group, &[]);
        pass.dispatch_workgroups(grid.0, grid.1, 1);
    }

    /// The buffers and bind group that bin a batch of `n_cells` cells of `n` paths each
    /// whose statistics and Φ are in `stats` and `phi`.
    fn batch(
        &self,
        ctx: &GpuContext,
        res: &Resolved,
        n: u32,
        n_cells: u32,
        stats: &wgpu::Buffer,
        phi: &wgpu::Buffer,
    ) -> BatchBins {
        let (params, grid) =
            bins::bin_params(res, n, n_cells, ctx.limits.max_compute_workgroups_per_dimension);
        let params_buf = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("bin_params"),
            size: std::mem::size_of::<BinParams>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        ctx.queue.write_buffer(&params_buf, 0, bytemuck::bytes_of(&params));
        let empty = self.layout.empty(n_cells as usize * res.grid.n_checkpoints());
        let words = ctx.storage_buffer("bins", &empty, true);
        let entries = [
            wgpu::BindGroupEntry { binding: 0, resource: params_buf.as_entire_binding() },
            wgpu::BindGroupEntry { binding: 1, resource: stats.as_entire_binding() },
            wgpu::BindGroupEntry { binding: 2, resource: phi.as_entire_binding() },
            wgpu::BindGroupEntry { binding: 3, resource: self.thresholds.as_entire_binding() },
            wgpu::BindGroupEntry { binding: 4, resource: words.as_entire_binding() },
        ];
        let layout = self.pipeline.get_bind_group_layout(0);
        let bind_group = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("bin_checkpoints"),
            layout: &layout,
            entries: &entries,
        });
        BatchBins { _params: params_buf, words, n_words: empty.len(), bind_group, grid }
    }

    /// Whether a batch of `n_cells` cells of `n` paths each is binned under `mode`: the
    /// words must fit one buffer, and under auto be fewer than the paths' values.
    pub fn bins_batch(
        &self,
        ctx: &GpuContext,
        mode: CheckpointReadback,
        n: u32,
        n_cells: u32,
        n_checkpoints: usize,
    ) -> bool {
        let bytes = (n_cells as usize * n_checkpoints * self.layout.stride() * 4) as u64;
        let fits =
            bytes <= ctx.limits.max_storage_buffer_binding_size.min(ctx.limits.max_buffer_size);
        match mode {
            CheckpointReadback::PerPath => false,
            CheckpointReadback::Binned => fits,
            CheckpointReadback::Auto => fits && n as usize > self.layout.stride(),
        }
    }

    /// The words read back, decoded in the accumulator's bins (None: a value outside the
    /// exact range, see [`BinLayout::decode`]).
    pub fn decode(&self, words: &[u32], n_eps: usize) -> Option<Vec<CheckpointStats>> {
        self.layout.decode(words, &self.template, n_eps)
    }
}

/// A batch's binning: its parameters, words and bind group, and the grid.
struct BatchBins {
    _params: wgpu::Buffer,
    words: wgpu::Buffer,
    n_words: usize,
    bind_group: wgpu::BindGroup,
    grid: (u32, u32),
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
    /// Large kernel: per step, the iterations of the busiest lanes in the CSR loops over
    /// agents and hubs (see [`csr_loop_iterations`]).
    csr_iterations: u64,
    /// Large kernel: the same in the loops over hub segments, per slot summed.
    segment_iterations: u64,
    /// Large kernel: the `f32`s of scratch per path ([`LargeShape::scratch_per_path`]).
    scratch_per_path: usize,
    /// The scheme's trapezoidal drift (Heun's two more phases a step).
    trapezoidal: bool,
}

/// The iterations the CSR loops of the large kernel run per step in lanes that execute
/// together, over agents and hubs, and over hub segments (once per slot summed).
/// Invocation `lid` sums the edges of agents `lid`, `lid + W`, … (W the workgroup size),
/// and lanes run each of those rounds as long as their busiest agent: Σ over rounds of
/// the largest degree in the round, a hub counting none (before hub segments, a hub's
/// degree); the hub phase likewise runs Σ over rounds of hubs of the most segments in the
/// round; and each round of hub segments at most [`HUB_SEGMENT`] edges. Without hubs
/// the last two are 0 (their loops are compiled out).
pub fn csr_loop_iterations(sh: &LargeShape) -> (u64, u64) {
    let w = crate::kernel::LARGE_WORKGROUP as usize;
    let degree = |i: usize| if sh.is_hub(i) { 0 } else { sh.degree(i) as u64 };
    let rounds = sh.n_agents.div_ceil(w);
    let agents: u64 = (0..rounds)
        .map(|r| (r * w..((r + 1) * w).min(sh.n_agents)).map(degree).max().unwrap_or(0))
        .sum();
    let hs = sh.hub_offsets()[1];
    let per_hub: Vec<u64> =
        (0..sh.n_hubs).map(|h| (sh.graph[hs + h + 1] - sh.graph[hs + h]) as u64).collect();
    let hubs: u64 = per_hub.chunks(w).map(|r| r.iter().copied().max().unwrap_or(0)).sum();
    let segments = (sh.n_segments.div_ceil(w) * HUB_SEGMENT) as u64;
    (agents + hubs, segments)
}

/// Loop iterations Mesa's llvmpipe (lavapipe) lets one invocation run: the invocations it
/// runs together in one SIMD register share one counter for all their loops, and once it
/// has counted this many iterations every loop ends at once, silently (gallivm's
/// `LP_MAX_TGSI_LOOP_ITERATIONS`). A dispatch longer
/// than that came back cut short: a 30-agent tree's paths stopped at step 536 of 800.
pub const LLVMPIPE_LOOP_ITERATIONS: u64 = 65_535;

/// The most loop iterations `ctx`'s driver lets one invocation run, where it has a limit.
pub fn loop_iteration_limit(ctx: &GpuContext) -> Option<u64> {
    ctx.info.name.to_lowercase().contains("llvmpipe").then_some(LLVMPIPE_LOOP_ITERATIONS)
}

impl EmKernel {
    /// An upper bound on the loop iterations one invocation (and the invocations run
    /// together with it) runs per step, counting every loop of the kernel as if none
    /// were unrolled: per coordinate (clearing the
    /// increments and the drift, Φ, Heun's predicted point), per edge and dimension
    /// (the edge's vector, the agents it moves, Heun's second drift), per ε, per noise
    /// block, and for the large kernel per agent's edges and the workgroup reduction.
    pub fn loop_iterations_per_step(&self, n_eps: usize) -> u64 {
        let (c, e, d, n_eps) =
            (self.n_coords as u64, self.n_edges as u64, self.dim as u64, n_eps as u64);
        let per = match self.kind {
            KernelKind::Small => 6 * c + e * (8 * d + 4) + n_eps + 8,
            // One workgroup per path: an invocation handles every W-th noise block (its
            // normals, twice four with averaged noise, and per edge its vector, target,
            // increment and drift: 5 per dimension), every W-th agent (its update, and its
            // edges: `csr_iterations`) and every W-th hub segment (`segment_iterations`)
            // in the agent phase, then every W-th hub, with Heun's drift also every W-th
            // edge in its second drift and every W-th agent, segment (both slots) and hub
            // in its corrector; then the workgroup reduction and the ε loop.
            KernelKind::Large => {
                let w = crate::kernel::LARGE_WORKGROUP as u64;
                let (blocks, agents, edges) =
                    (e.div_ceil(4).div_ceil(w), (c / d.max(1)).div_ceil(w), e.div_ceil(w));
                let agent_phase =
                    (agents + self.csr_iterations + self.segment_iterations) * (1 + d);
                let corrector = agent_phase + self.segment_iterations * (1 + d);
                let heun = if self.trapezoidal { edges * (1 + 3 * d) + corrector } else { 0 };
                1 + blocks * (9 + 4 * (1 + 5 * d))
                    + agent_phase
                    + heun
                    + (w.ilog2() as u64 + 1)
                    + n_eps
                    + 1
            }
        };
        per.max(1)
    }

    /// An upper bound on the loop iterations of a dispatch outside its steps (Φ and the
    /// shortest edge before the first step and after the last, loading and storing the
    /// configuration), counted as [`EmKernel::loop_iterations_per_step`] counts.
    pub fn loop_iterations_per_dispatch(&self, n_eps: usize) -> u64 {
        let (c, e, d, n_eps) =
            (self.n_coords as u64, self.n_edges as u64, self.dim as u64, n_eps as u64);
        match self.kind {
            // Load, Φ and store, the shortest edge, the first noise group and ε: fewer
            // loops than a step has.
            KernelKind::Small => self.loop_iterations_per_step(n_eps as usize),
            // Twice (first and last step) Φ over the invocation's coordinates, the
            // shortest of its edges, and the reduction.
            KernelKind::Large => {
                let w = crate::kernel::LARGE_WORKGROUP as u64;
                2 * (c.div_ceil(w) + e.div_ceil(w) * (1 + 2 * d) + w.ilog2() as u64 + 1) + n_eps + 1
            }
        }
    }

    /// The most steps one dispatch may run under a driver's loop limit of `limit`
    /// iterations per invocation (at least 0).
    pub fn steps_within_loop_limit(&self, limit: u64, n_eps: usize) -> u64 {
        limit.saturating_sub(self.loop_iterations_per_dispatch(n_eps))
            / self.loop_iterations_per_step(n_eps)
    }

    /// Compiles (or fetches from the cache) the kernel for `res`'s system with the
    /// context's Philox multiply (measured on first use: [`choose_philox_mul`]).
    pub fn new(ctx: &GpuContext, res: &Resolved, kind: Option<KernelKind>) -> Result<Self> {
        let mul = choose_philox_mul(ctx)?;
        Self::with_mul(ctx, res, kind, mul)
    }

    /// [`EmKernel::new`] with a given Philox multiply.
    pub fn with_mul(
        ctx: &GpuContext,
        res: &Resolved,
        kind: Option<KernelKind>,
        mul: PhiloxMul,
    ) -> Result<Self> {
        check_fits_f32(res)?;
        let sys = &res.system;
        let n_eps = res.record.eps.len();
        let kind = KernelKind::check(kind.unwrap_or(KernelKind::for_system(sys)), sys)?;
        let (pipeline, large_inputs, (csr_iterations, segment_iterations), scratch_per_path) =
            match kind {
                KernelKind::Small => (
                    ctx.pipeline(
                        "em_small",
                        &shaders::em_small_source(
                            &SmallShape::new(sys, n_eps),
                            mul,
                            res.scenario.scheme,
                        ),
                        "em_small",
                    )?,
                    None,
                    (0, 0),
                    0,
                ),
                KernelKind::Large => {
                    let sh = LargeShape::new(sys, n_eps);
                    let g = ctx.storage_buffer("graph", &sh.graph, false);
                    let t = ctx.storage_buffer("targets", &sh.targets, false);
                    let pipeline = ctx.pipeline(
                        "em_large",
                        &shaders::em_large_source(&sh, mul, res.scenario.scheme),
                        "em_large",
                    )?;
                    (pipeline, Some((g, t)), csr_loop_iterations(&sh), sh.scratch_per_path())
                }
            };
        Ok(EmKernel {
            kind,
            pipeline,
            large_inputs,
            n_coords: sys.n_coords(),
            n_edges: sys.graph.n_edges(),
            dim: sys.dim(),
            csr_iterations,
            segment_iterations,
            scratch_per_path,
            trapezoidal: res.scenario.scheme.trapezoidal_drift(),
        })
    }

    /// Device bytes one path needs.
    pub fn bytes_per_path(&self, n_checkpoints: usize) -> u64 {
        let mut b =
            (self.n_coords * 4 + std::mem::size_of::<PathStats>() + n_checkpoints * 4) as u64;
        if self.kind == KernelKind::Large {
            b += (self.scratch_per_path * 4) as u64;
        }
        b
    }

    /// Workgroups for `n_paths` invocations (paths of every cell) as a 2-D grid within the
    /// per-dimension limit, and the number of invocations per grid row.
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
    pub fn encode(
        &self,
        enc: &mut wgpu::CommandEncoder,
        bind_group: &wgpu::BindGroup,
        grid: (u32, u32),
    ) {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("em"),
            timestamp_writes: None,
        });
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
            wgpu::BindGroupEntry { binding: 7, resource: bufs.cells.as_entire_binding() },
        ];
        if let (Some((g, t)), Some(scratch)) = (&self.large_inputs, &bufs.edge_inc) {
            entries.push(wgpu::BindGroupEntry { binding: 4, resource: g.as_entire_binding() });
            entries.push(wgpu::BindGroupEntry { binding: 5, resource: t.as_entire_binding() });
            entries
                .push(wgpu::BindGroupEntry { binding: 6, resource: scratch.as_entire_binding() });
        }
        ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("em"),
            layout: &layout,
            entries: &entries,
        })
    }
}

struct BatchBuffers {
    params: wgpu::Buffer,
    cells: wgpu::Buffer,
    state: wgpu::Buffer,
    stats: wgpu::Buffer,
    phi: wgpu::Buffer,
    edge_inc: Option<wgpu::Buffer>,
}

pub use crate::kernel::FULL_DEVICE_PATHS;

/// Paths per batch of a run of `paths` paths when the caller does not choose: the whole
/// run while it is under two full dispatches ([`FULL_DEVICE_PATHS`]), else at least two
/// batches of at least that many, so that one is read back while the next runs; never
/// above `max` (the adapter's limits and the memory budget, [`batch_paths`]).
pub fn default_batch_paths(paths: u64, max: u32) -> u32 {
    if paths < 2 * FULL_DEVICE_PATHS as u64 {
        return max;
    }
    (paths.div_ceil(2).max(FULL_DEVICE_PATHS as u64)).min(max as u64) as u32
}

/// The largest batch the adapter's limits, the memory budget and the options allow.
pub fn batch_paths(
    ctx: &GpuContext,
    kernel: &EmKernel,
    res: &Resolved,
    opts: &GpuRunOptions,
) -> u32 {
    let n_ck = res.grid.n_checkpoints();
    let max_binding = ctx.limits.max_storage_buffer_binding_size.min(ctx.limits.max_buffer_size);
    let per_buffer = [
        (kernel.n_coords * 4) as u64,
        std::mem::size_of::<PathStats>() as u64,
        (n_ck * 4) as u64,
        // The large kernel's scratch per path (see shaders/em_large.wgsl).
        if kernel.kind == KernelKind::Large { (kernel.scratch_per_path * 4) as u64 } else { 1 },
    ];
    let mut n = per_buffer.iter().map(|&b| max_binding / b.max(1)).min().unwrap_or(1);
    n = n.min(opts.memory_budget / 2 / kernel.bytes_per_path(n_ck).max(1));
    n = n.min(u32::MAX as u64);
    if let Some(m) = opts.max_batch_paths {
        n = n.min(m as u64);
    }
    n.max(1) as u32
}

/// Totals of a GPU run.
#[derive(Clone, Debug, PartialEq)]
pub struct GpuRunInfo {
    /// Batches run (each with the same paths of every cell).
    pub batches: u32,
    /// Dispatches submitted.
    pub dispatches: u64,
    /// Paths per full batch (the most the limits allow until a batch has run; then the
    /// largest batch run).
    pub batch_paths: u32,
    /// Longest single dispatch, in seconds.
    pub longest_dispatch_s: f64,
    /// The kernel used.
    pub kernel: KernelKind,
    /// Bytes copied from the device to the host (final states, statistics, Φ checkpoints).
    pub bytes_read: u64,
    /// Batches whose checkpoint Φ was binned on the device (every cell's).
    pub binned_batches: u32,
    /// Paths run.
    pub paths: u64,
}

impl GpuRunInfo {
    /// Bytes read back per path.
    pub fn bytes_read_per_path(&self) -> f64 {
        self.bytes_read as f64 / self.paths.max(1) as f64
    }
}

/// Paths and steps of the Philox-multiply probe: workload P's paper circle, 4096 paths ×
/// 256 steps, each run one dispatch.
pub const PROBE_PATHS: u64 = 4096;
/// See [`PROBE_PATHS`].
pub const PROBE_STEPS: u32 = 256;
/// Timed runs of the probe per multiply (the best counts), after one warm-up run.
pub const PROBE_ROUNDS: usize = 3;

/// The Philox multiply of this context: the one set, else — where the adapter offers
/// `SHADER_INT64` — the faster of the two (the same bits) on short runs of the paper
/// circle's small kernel, the best of [`PROBE_ROUNDS`] each, interleaved; remembered with
/// its timings ([`GpuContext::philox_timings`]) for every later kernel.
/// A property of the adapter, so measured on one fixed formation whatever the run's: a
/// large formation gets a measured choice too, and a formation slow to compile is not
/// compiled once per multiply (a 30-agent tree's small kernel takes 6–8 s on lavapipe,
/// the circle's 0.4 s). Never assumed from the adapter's name or type.
pub fn choose_philox_mul(ctx: &GpuContext) -> Result<PhiloxMul> {
    if let Some(m) = ctx.philox_mul() {
        return Ok(m);
    }
    let muls = ctx.philox_muls();
    if muls.len() == 1 {
        ctx.set_philox_mul(muls[0])?;
        return Ok(muls[0]);
    }
    let circle = crate::scenario::Scenario::preset("paper-circle")?;
    let probe = crate::scenario::Scenario {
        paths: PROBE_PATHS,
        t_end: circle.dt * PROBE_STEPS as f64,
        checkpoints: 1,
        ..circle
    }
    .resolve()?;
    let init = crate::kernel::sample_initial_conditions(&probe, 0, PROBE_PATHS as u32);
    let mut kernels = Vec::new();
    for &m in &muls {
        let mut k = GpuKernel::with_kernel(
            ctx,
            EmKernel::with_mul(ctx, &probe, Some(KernelKind::Small), m)?,
            &probe,
            // The multiply alone is timed: no binning (the same work for both), one dispatch.
            &GpuRunOptions {
                checkpoints: CheckpointReadback::PerPath,
                dispatch_steps: Some(PROBE_STEPS),
                ..GpuRunOptions::default()
            },
        )?;
        k.run_batch(&probe, 0, &init, &|_| true)?; // warm-up: pipeline creation, first dispatch
        kernels.push((m, k, f64::INFINITY));
    }
    // Best of three, interleaved, so that a passing slowdown of the machine does not decide.
    for _ in 0..PROBE_ROUNDS {
        for (_, k, best) in &mut kernels {
            let t0 = Instant::now();
            k.run_batch(&probe, 0, &init, &|_| true)?;
            *best = best.min(t0.elapsed().as_secs_f64());
        }
    }
    let timings: Vec<(PhiloxMul, f64)> =
        kernels.into_iter().map(|(m, _, best)| (m, best)).collect();
    let chosen = timings.iter().min_by(|a, b| a.1.total_cmp(&b.1)).expect("two multiplies timed").0;
    ctx.set_philox_timings(timings);
    ctx.set_philox_mul(chosen)?;
    Ok(chosen)
}

/// The GPU backend for one run, or for several sweep cells run together: the compiled
/// kernel, the cells' parameters and the dispatch length it has adapted to, kept across
/// batches.
pub struct GpuKernel<'a> {
    ctx: &'a GpuContext,
    kernel: EmKernel,
    /// The cells of every batch (one for a plain run); a batch holds the same paths of each.
    cells: Vec<CellParams>,
    bins: Option<BinKernel>,
    opts: GpuRunOptions,
    lengths: Option<DispatchLength>,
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
        Self::with_kernel(ctx, kernel, res, opts)
    }

    /// The backend around a compiled kernel (and the binning kernel, unless every path's
    /// checkpoints are asked for).
    pub fn with_kernel(
        ctx: &'a GpuContext,
        kernel: EmKernel,
        res: &Resolved,
        opts: &GpuRunOptions,
    ) -> Result<Self> {
        let batch = batch_paths(ctx, &kernel, res, opts);
        let info = GpuRunInfo {
            batches: 0,
            dispatches: 0,
            batch_paths: batch,
            longest_dispatch_s: 0.0,
            kernel: kernel.kind,
            bytes_read: 0,
            binned_batches: 0,
            paths: 0,
        };
        // Without the binning kernel (an adapter with too little workgroup memory) every
        // batch comes back per path: slower to read, the same numbers.
        let bins = if opts.checkpoints == CheckpointReadback::PerPath {
            None
        } else {
            BinKernel::new(ctx)?
        };
        Ok(GpuKernel {
            ctx,
            kernel,
            cells: vec![cell_params(res)],
            bins,
            opts: opts.clone(),
            lengths: None,
            info,
        })
    }

    /// Paths of each cell per batch at most: the invocation limit shared by the cells.
    fn max_cell_batch(&self, res: &Resolved) -> u32 {
        let n = batch_paths(
            self.ctx,
            &self.kernel,
            res,
            &GpuRunOptions { max_batch_paths: None, ..self.opts.clone() },
        );
        (n / self.cells.len() as u32).max(1)
    }
}

/// The longest dispatch timed to try a longer one, and the longest aimed at whatever the
/// fixed part (below the ~2 s after which some drivers reset a device).
const MAX_PROBE_S: f64 = 0.5;
const MAX_DISPATCH_S: f64 = 1.0;

/// The length of the next dispatch, from the times of the last ones. A dispatch costs a
/// fixed part (launch, per-invocation set-up: about 0.3 µs per path on lavapipe, several
/// steps' worth) and a part per step; both are fitted from the last two dispatches of
/// different lengths, and the next dispatch aims at the target time while keeping the
/// fixed part at most a quarter of it. Growth is at most fourfold per dispatch; while
/// every dispatch so far had one length, a longer one is tried so that the fit has two.
#[derive(Clone, Debug, PartialEq)]
pub struct DispatchLength {
    target_s: f64,
    max_steps: u32,
    next: u32,
    /// The last dispatch, and the last one of another length before it.
    last: Option<(u32, f64)>,
    other: Option<(u32, f64)>,
}

impl DispatchLength {
    /// Starts at `first` steps (rounded to a noise group), never beyond `max_steps`,
    /// aiming at dispatches of `target_s` seconds.
    pub fn new(first: u32, max_steps: u32, target_s: f64) -> Self {
        DispatchLength {
            target_s,
            max_steps,
            next: noise_aligned(first.min(max_steps)),
            last: None,
            other: None,
        }
    }

    /// Steps of the next dispatch (a positive multiple of [`rng::NOISE_GROUP_ALIGN`]).
    pub fn next(&self) -> u32 {
        self.next
    }

    /// The fitted (fixed seconds, seconds per step), when two lengths have been timed
    /// and the longer took longer.
    pub fn fit(&self) -> Option<(f64, f64)> {
        let ((s2, t2), (s1, t1)) = (self.last?, self.other?);
        let per_step = (t2 - t1) / (s2 as f64 - s1 as f64);
        (per_step > 0.0).then(|| ((t2 - per_step * s2 as f64).max(0.0), per_step))
    }

    /// Records that a dispatch of `steps` steps took `secs` and picks the next length.
    pub fn record(&mut self, steps: u32, secs: f64) {
        if let Some(last) = self.last.filter(|l| l.0 != steps) {
            self.other = Some(last);
        }
        self.last = Some((steps, secs.max(1e-6)));
        let (fixed, per_step) = self.fit().unwrap_or((0.0, secs.max(1e-6) / steps.max(1) as f64));
        let ideal =
            ((self.target_s - fixed).max(3.0 * fixed).min(MAX_DISPATCH_S - fixed)) / per_step;
        let mut next = ideal.min(4.0 * steps as f64).max(1.0) as u32;
        let shortest = steps <= rng::NOISE_GROUP_ALIGN;
        if self.other.is_none()
            && noise_aligned(next) <= steps
            && (secs < 2.0 * self.target_s || shortest)
            && secs < MAX_PROBE_S
        {
            // One length so far, and about on target (or as short as a dispatch can be):
            // time a longer one to see the fixed part.
            next = 2 * steps;
        }
        self.next = noise_aligned(next.min(self.max_steps));
    }
}

/// A dispatch length that keeps every dispatch on a noise-group boundary: a positive
/// multiple of [`rng::NOISE_GROUP_ALIGN`] (the last dispatch of a run may be shorter).
fn noise_aligned(steps: u32) -> u32 {
    (steps / rng::NOISE_GROUP_ALIGN).max(1) * rng::NOISE_GROUP_ALIGN
}

/// A batch resident on the device: its buffers, how many of its steps have been
/// submitted, and once its last dispatch is submitted the copies that bring it back.
struct DeviceBatch {
    offset: u32,
    /// Paths of each cell.
    n: u32,
    n_cells: u32,
    bufs: BatchBuffers,
    bind_group: wgpu::BindGroup,
    grid: (u32, u32, u32),
    /// The run's parameter block, before the per-dispatch fields.
    base: EmParams,
    submitted_steps: u32,
    /// Its binning on the device, when it is binned.
    bins: Option<BatchBins>,
    readback: Option<Readback>,
}

/// The copies that bring a finished batch back.
struct Readback {
    state: Staged,
    stats: Staged,
    /// Every path's Φ, or only the first path's when the batch is binned.
    phi: Staged,
    bins: Option<Staged>,
}

impl Readback {
    fn map(&mut self) {
        [&mut self.state, &mut self.stats, &mut self.phi]
            .into_iter()
            .chain(self.bins.as_mut())
            .for_each(Staged::map);
    }
}

/// One submitted dispatch.
struct Submitted {
    index: wgpu::SubmissionIndex,
    path_steps: u64,
    steps: u32,
    last_of_batch: bool,
    at: Instant,
}

/// Dispatches kept queued on the device: while one runs the next is already submitted,
/// so the device does not wait for the host between dispatches (or between batches).
const QUEUED_DISPATCHES: usize = 2;

impl GpuKernel<'_> {
    /// Uploads a batch's initial conditions (each cell's paths in turn) and fresh
    /// statistics.
    fn upload(&self, res: &Resolved, offset: u32, init: &[f64]) -> DeviceBatch {
        let (ctx, kernel) = (self.ctx, &self.kernel);
        let n_ck = res.grid.n_checkpoints();
        let n_cells = self.cells.len() as u32;
        let total = init.len() / kernel.n_coords;
        let n = (total / n_cells as usize) as u32;
        let a0: Vec<f32> = init.iter().map(|&v| v as f32).collect();
        let bufs = BatchBuffers {
            params: ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("params"),
                size: std::mem::size_of::<EmParams>() as u64,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }),
            cells: ctx.storage_buffer("cells", &self.cells, false),
            state: ctx.storage_buffer("state", &a0, true),
            stats: ctx.storage_buffer("stats", &vec![PathStats::fresh(); total], true),
            phi: ctx.storage_buffer("phi", &vec![0f32; total * n_ck], true),
            edge_inc: (kernel.kind == KernelKind::Large).then(|| {
                ctx.storage_buffer("edge_inc", &vec![0f32; total * kernel.scratch_per_path], false)
            }),
        };
        let bind_group = kernel.bind_group(ctx, &bufs);
        let grid = kernel.grid(ctx, total as u32);
        let bins = self
            .bins
            .as_ref()
            .filter(|k| k.bins_batch(ctx, self.opts.checkpoints, n, n_cells, n_ck))
            .map(|k| k.batch(ctx, res, n, n_cells, &bufs.stats, &bufs.phi));
        let base = EmParams { n_cells, ..base_params(res) };
        DeviceBatch {
            offset,
            n,
            n_cells,
            bufs,
            bind_group,
            grid,
            base,
            submitted_steps: 0,
            bins,
            readback: None,
        }
    }

    /// Submits the batch's next dispatch (the adapted number of steps, on a noise-group
    /// boundary); the last one also copies the batch's results out.
    fn submit_next(&mut self, res: &Resolved, b: &mut DeviceBatch) -> Submitted {
        let (ctx, kernel) = (self.ctx, &self.kernel);
        let total_steps = res.grid.steps;
        let per_dispatch = self
            .lengths
            .get_or_insert_with(|| {
                // Start small enough that even a slow adapter returns quickly, then adapt.
                let edges = res.system.graph.n_edges().max(1) as u64;
                let first = ((1u64 << 22) / (b.n as u64 * b.n_cells as u64 * edges))
                    .clamp(1, total_steps as u64) as u32;
                // Under a driver's loop limit.
                let max_steps = loop_iteration_limit(ctx).map_or(total_steps, |limit| {
                    kernel
                        .steps_within_loop_limit(limit, res.record.eps.len())
                        .min(total_steps as u64) as u32
                });
                DispatchLength::new(first, max_steps.max(1), self.opts.target_dispatch_ms / 1e3)
            })
            .next();
        let count = self
            .opts
            .dispatch_steps
            .map_or(per_dispatch, noise_aligned)
            .min(total_steps - b.submitted_steps);
        let params = EmParams {
            path_offset: b.offset,
            n_paths: b.n,
            step_begin: b.submitted_steps,
            step_count: count,
            paths_per_row: b.grid.2,
            ..b.base
        };
        ctx.queue.write_buffer(&b.bufs.params, 0, bytemuck::bytes_of(&params));
        let mut enc = ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("em") });
        kernel.encode(&mut enc, &b.bind_group, (b.grid.0, b.grid.1));
        b.submitted_steps += count;
        let last_of_batch = b.submitted_steps == total_steps;
        if last_of_batch {
            let (n, n_ck) = (b.n as usize * b.n_cells as usize, res.grid.n_checkpoints());
            if let (Some(k), Some(bb)) = (&self.bins, &b.bins) {
                k.encode(&mut enc, &bb.bind_group, bb.grid);
            }
            b.readback = Some(Readback {
                state: ctx.encode_copy_out::<f32>(&mut enc, &b.bufs.state, n * kernel.n_coords),
                stats: ctx.encode_copy_out::<PathStats>(&mut enc, &b.bufs.stats, n),
                // Binned, each cell's first path's values still come back (a sample path for
                // figures).
                phi: if b.bins.is_some() {
                    let firsts: Vec<(usize, usize)> =
                        (0..b.n_cells as usize).map(|c| (c * b.n as usize * n_ck, n_ck)).collect();
                    ctx.encode_copy_ranges_out::<f32>(&mut enc, &b.bufs.phi, &firsts)
                } else {
                    ctx.encode_copy_out::<f32>(&mut enc, &b.bufs.phi, n * n_ck)
                },
                bins: b
                    .bins
                    .as_ref()
                    .map(|bb| ctx.encode_copy_out::<u32>(&mut enc, &bb.words, bb.n_words)),
            });
        }
        let at = Instant::now();
        let index = ctx.queue.submit([enc.finish()]);
        if let Some(r) = &mut b.readback {
            r.map();
        }
        Submitted {
            index,
            path_steps: b.n as u64 * b.n_cells as u64 * count as u64,
            steps: count,
            last_of_batch,
            at,
        }
    }

    /// Counts a dispatch of `steps` steps that took `secs` and adapts the later ones.
    fn adapt(&mut self, steps: u32, secs: f64) {
        self.info.dispatches += 1;
        self.info.longest_dispatch_s = self.info.longest_dispatch_s.max(secs);
        if let Some(l) = &mut self.lengths {
            l.record(steps, secs);
        }
    }

    /// A batch whose last dispatch has completed, read back: one result per cell.
    fn finish(&mut self, res: &Resolved, mut b: DeviceBatch) -> Result<Vec<BatchResult>> {
        let r = b
            .readback
            .take()
            .ok_or_else(|| Error::Gpu("a batch was read back before its last dispatch".into()))?;
        let final_state: Vec<f32> = r.state.read()?;
        let stats: Vec<PathStats> = r.stats.read()?;
        // Every path that did not fail ran every step of every dispatch: a driver that ends
        // a kernel's loops early (see LLVMPIPE_LOOP_ITERATIONS) must not pass for a result.
        if let Some(st) = stats.iter().find(|st| {
            st.failed == CUT_SHORT || (st.failed == 0 && st.final_step != res.grid.steps)
        }) {
            return Err(Error::Gpu(format!(
                "the adapter stopped a path after step {} of {} without a failure: its driver ended the kernel's loops early (llvmpipe \
                 ends them after {LLVMPIPE_LOOP_ITERATIONS} loop iterations per invocation); nothing of this batch is used (the CPU backend, --backend cpu, runs it)",
                st.final_step, res.grid.steps
            )));
        }
        let phi: Vec<f32> = r.phi.read()?;
        let final_phi = final_phi_of(res, &final_state);
        let mut bytes = std::mem::size_of_val(&final_state[..])
            + std::mem::size_of_val(&stats[..])
            + std::mem::size_of_val(&phi[..]);
        let (n, n_ck, nc) = (b.n as usize, res.grid.n_checkpoints(), self.kernel.n_coords);
        let words: Option<Vec<u32>> = r.bins.map(|w| w.read()).transpose()?;
        if let Some(w) = &words {
            bytes += std::mem::size_of_val(&w[..]);
        }
        let mut all_phi: Option<Vec<f32>> = None;
        let mut out = Vec::with_capacity(b.n_cells as usize);
        for c in 0..b.n_cells as usize {
            let paths = c * n..(c + 1) * n;
            let mut binned = None;
            let mut cell_phi = if words.is_some() {
                phi[c * n_ck..(c + 1) * n_ck].to_vec()
            } else {
                phi[paths.start * n_ck..paths.end * n_ck].to_vec()
            };
            if let (Some(k), Some(w)) = (&self.bins, &words) {
                let per_cell = n_ck * k.layout.stride();
                // The device skips a failed path's later checkpoints by its `failed` flag; the
                // host also counts a path as failed when its final Φ is not finite.
                let same_failures = stats[paths.clone()]
                    .iter()
                    .zip(&final_phi[paths.clone()])
                    .all(|(st, f)| st.failed != 0 || f.is_finite());
                binned = k
                    .decode(&w[c * per_cell..(c + 1) * per_cell], res.record.eps.len())
                    .filter(|_| same_failures);
                if binned.is_none() {
                    // A value the words cannot hold exactly: reduce every path's values on
                    // the host (read once for all the batch's cells).
                    if all_phi.is_none() {
                        let v: Vec<f32> =
                            self.ctx.read_buffer(&b.bufs.phi, b.n_cells as usize * n * n_ck)?;
                        bytes += std::mem::size_of_val(&v[..]);
                        all_phi = Some(v);
                    }
                    let v = all_phi.as_deref().expect("read just above");
                    cell_phi = v[paths.start * n_ck..paths.end * n_ck].to_vec();
                }
            }
            out.push(BatchResult {
                path_offset: b.offset,
                n_paths: b.n,
                final_state: final_state[paths.start * nc..paths.end * nc].to_vec(),
                stats: stats[paths.clone()].to_vec(),
                phi: cell_phi,
                final_phi: final_phi[paths].to_vec(),
                binned,
            });
        }
        self.info.batches += 1;
        if words.is_some() && out.iter().all(|r| r.binned.is_some()) {
            self.info.binned_batches += 1;
        }
        self.info.paths += b.n as u64 * b.n_cells as u64;
        self.info.bytes_read += bytes as u64;
        Ok(out)
    }

    /// Runs `batches` with [`QUEUED_DISPATCHES`] dispatches queued and up to two batches
    /// resident: the next batch's initial conditions (each cell's in turn) are sampled and
    /// uploaded, and the previous batch is read back and handed on cell by cell, while the
    /// device runs.
    fn run_queued(
        &mut self,
        res: &Resolved,
        batches: &[(u32, u32)],
        init_of: &mut dyn FnMut(usize) -> Vec<f64>,
        progress: &Progress<'_>,
        on_batch: &mut dyn FnMut(usize, BatchResult) -> Result<()>,
    ) -> Result<()> {
        let total_steps = res.grid.steps;
        if let Some(n) = batches.iter().map(|b| b.1).max() {
            self.info.batch_paths =
                if self.info.batches == 0 { n } else { self.info.batch_paths.max(n) };
        }
        let mut resident: std::collections::VecDeque<DeviceBatch> = Default::default();
        let mut queued: std::collections::VecDeque<Submitted> = Default::default();
        let mut next = 0;
        let mut last_done = Instant::now();
        loop {
            while queued.len() < QUEUED_DISPATCHES {
                if let Some(b) = resident.back_mut().filter(|b| b.submitted_steps < total_steps) {
                    queued.push_back(self.submit_next(res, b));
                } else if next < batches.len() && resident.len() < 2 {
                    let init = init_of(next);
                    resident.push_back(self.upload(res, batches[next].0, &init));
                    next += 1;
                } else {
                    break;
                }
            }
            let Some(d) = queued.pop_front() else { break };
            self.ctx.wait_for(d.index)?;
            let now = Instant::now();
            // Queued behind the previous dispatch, it ran from that one's end.
            self.adapt(d.steps, now.duration_since(d.at.max(last_done)).as_secs_f64());
            last_done = now;
            if !progress(d.path_steps) {
                return Err(Error::Interrupted);
            }
            if d.last_of_batch {
                let b = resident.pop_front().expect("the batch of a finished dispatch is resident");
                for (c, r) in self.finish(res, b)?.into_iter().enumerate() {
                    on_batch(c, r)?;
                }
            }
        }
        Ok(())
    }
}

impl PathKernel for GpuKernel<'_> {
    fn default_batch(&self, res: &Resolved) -> u32 {
        default_batch_paths(res.scenario.paths, self.info.batch_paths)
    }

    fn max_batch(&self, res: &Resolved) -> u32 {
        self.max_cell_batch(res)
    }

    fn run_batch(
        &mut self,
        res: &Resolved,
        offset: u32,
        init: &[f64],
        progress: &Progress<'_>,
    ) -> Result<BatchResult> {
        self.cells = vec![cell_params(res)];
        let n = (init.len() / self.kernel.n_coords) as u32;
        let mut out = None;
        self.run_queued(res, &[(offset, n)], &mut |_| init.to_vec(), progress, &mut |_, b| {
            out = Some(b);
            Ok(())
        })?;
        out.ok_or_else(|| Error::Gpu("a batch never finished".into()))
    }

    fn run_batches(
        &mut self,
        res: &Resolved,
        batches: &[(u32, u32)],
        progress: &Progress<'_>,
        on_batch: &mut dyn FnMut(BatchResult) -> Result<()>,
    ) -> Result<()> {
        self.cells = vec![cell_params(res)];
        self.run_queued(
            res,
            batches,
            &mut |k| sample_initial_conditions(res, batches[k].0, batches[k].1),
            progress,
            &mut |_, b| on_batch(b),
        )
    }
}

/// Runs the paths `first .. first + count` of every one of `cells` — sweep cells that
/// share a dispatch ([`crate::scenario::Scenario::shares_dispatch`]) — together: each
/// batch holds the same paths of every cell, so that a large GPU gets enough invocations
/// from cells that are small on their own. A cell's numbers are the same bits as when it
/// runs alone. `on_batch` gets each finished batch as (cell index, that cell's paths), in
/// path order within a cell; `batch` caps the paths of each cell per batch (default: the
/// adapter's limits and the memory budget, shared by the cells).
#[allow(clippy::too_many_arguments)] // run_paths' arguments and the cells
pub fn run_cells(
    ctx: &GpuContext,
    cells: &[&Resolved],
    first: u32,
    count: u32,
    batch: Option<u32>,
    opts: &GpuRunOptions,
    progress: &Progress<'_>,
    on_batch: &mut dyn FnMut(usize, BatchResult) -> Result<()>,
) -> Result<GpuRunInfo> {
    let Some(res) = cells.first().copied() else {
        return Err(Error::invalid("sweep cells", "none were given", "at least one cell"));
    };
    if let Some(c) = cells.iter().position(|c| !c.scenario.shares_dispatch(&res.scenario)) {
        return Err(Error::invalid(
            "sweep cells",
            format!("cell {c} differs from cell 0 in more than c1, c2 and the initial condition"),
            "cells that share one kernel and time grid",
        ));
    }
    // The kernel checks cell 0; the others' c1 and c2 go to it too.
    for c in cells {
        check_fits_f32(c)?;
    }
    let mut k = GpuKernel::new(ctx, res, opts)?;
    k.cells = cells.iter().map(|c| cell_params(c)).collect();
    let per_cell = batch.unwrap_or_else(|| {
        default_batch_paths(count as u64 * cells.len() as u64, u32::MAX) / cells.len() as u32
    });
    let batches = split_batches(first, count, per_cell.min(k.max_cell_batch(res)).max(1));
    k.run_queued(
        res,
        &batches,
        &mut |b| {
            let (offset, n) = batches[b];
            cells.iter().flat_map(|c| sample_initial_conditions(c, offset, n)).collect()
        },
        progress,
        on_batch,
    )?;
    Ok(k.info)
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

/// Bins given statistics and Φ (`stats.len() × n_checkpoints` of `res`, `n_cells` cells
/// of equally many paths one after another) on the device and returns the words
/// (`shaders/bin_checkpoints.wgsl`; for the check against the CPU twin,
/// [`crate::cpu::bin_checkpoints`]).
pub fn bin_on_device(
    ctx: &GpuContext,
    res: &Resolved,
    n_cells: u32,
    stats: &[PathStats],
    phi: &[f32],
) -> Result<Vec<u32>> {
    let k = BinKernel::new(ctx)?.ok_or_else(|| {
        Error::Gpu(format!("{} has too little workgroup memory to bin checkpoints", ctx.info.name))
    })?;
    let n_cells = n_cells.max(1);
    let n = stats.len() as u32 / n_cells;
    let stats_buf = ctx.storage_buffer("stats", stats, false);
    let phi_buf = ctx.storage_buffer("phi", phi, false);
    let bb = k.batch(ctx, res, n, n_cells, &stats_buf, &phi_buf);
    let mut enc = ctx
        .device
        .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("bin_checkpoints") });
    k.encode(&mut enc, &bb.bind_group, bb.grid);
    ctx.queue.submit([enc.finish()]);
    ctx.read_buffer(&bb.words, n_cells as usize * res.grid.n_checkpoints() * k.layout.stride())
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
pub fn philox_words_with(
    ctx: &GpuContext,
    queries: &[PhiloxQuery],
    mul: PhiloxMul,
) -> Result<PhiloxOutputs> {
    let pipeline =
        ctx.pipeline("philox_words", &shaders::philox_words_source(mul), "philox_words")?;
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
    let mut enc = ctx
        .device
        .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("philox_words") });
    {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("philox_words"),
            timestamp_writes: None,
        });
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &bg, &[]);
        pass.dispatch_workgroups((n as u32).div_ceil(64), 1, 1);
    }
    ctx.queue.submit([enc.finish()]);
    Ok(PhiloxOutputs { words: ctx.read_buffer(&w, n)?, normals: ctx.read_buffer(&z, n)? })
}

#[cfg(test)]
mod tests {
    use super::{default_batch_paths, DispatchLength, FULL_DEVICE_PATHS};

    /// The lengths chosen for dispatches that cost `fixed + per_step·steps` seconds.
    fn lengths(first: u32, fixed: f64, per_step: f64, n: usize) -> Vec<u32> {
        let mut l = DispatchLength::new(first, 1_000_000, 0.040);
        (0..n)
            .map(|_| {
                let s = l.next();
                l.record(s, fixed + per_step * s as f64);
                s
            })
            .collect()
    }

    #[test]
    fn dispatches_grow_to_the_target_length() {
        // No fixed part: 1 ms per step reaches 40 steps, growing at most fourfold.
        let l = lengths(4, 0.0, 1e-3, 8);
        assert!(l.windows(2).all(|w| w[1] <= 4 * w[0]), "{l:?}");
        assert_eq!(*l.last().unwrap(), 40, "{l:?}");
        assert!(l.iter().all(|s| s % 4 == 0), "{l:?}");
    }

    #[test]
    fn a_large_fixed_part_is_amortized() {
        // lavapipe with 60 000 paths: ~24 ms per dispatch plus ~3.1 ms per step. The
        // proportional rule stayed at 4 steps (36 ms, two thirds of it fixed).
        let (fixed, per_step) = (0.024, 0.0031);
        let l = lengths(4, fixed, per_step, 8);
        let s = *l.last().unwrap() as f64;
        assert!(s >= 16.0, "{l:?}");
        assert!(fixed / (fixed + per_step * s) < 1.0 / 3.0, "{l:?}");
        // …and then stays where it is.
        assert_eq!(l[l.len() - 1], l[l.len() - 2], "{l:?}");
        // 300 000 paths: even the shortest dispatch is over the target, mostly fixed cost.
        let (fixed, per_step) = (0.12, 0.015);
        let l = lengths(4, fixed, per_step, 8);
        let s = *l.last().unwrap() as f64;
        assert!(fixed / (fixed + per_step * s) < 1.0 / 3.0, "{l:?}");
        // A fixed part of 0.4 s: dispatches stay under a second.
        let l = lengths(4, 0.4, 0.01, 8);
        assert!(l.iter().all(|&s| 0.4 + 0.01 * s as f64 <= 1.0), "{l:?}");
    }

    #[test]
    fn large_runs_split_into_full_batches_small_ones_do_not() {
        let full = FULL_DEVICE_PATHS as u64;
        // Under two full dispatches: one batch, as large as allowed.
        assert_eq!(default_batch_paths(10_000, 3_000_000), 3_000_000);
        assert_eq!(default_batch_paths(2 * full - 1, 3_000_000), 3_000_000);
        // Two halves, each at least a full dispatch.
        assert_eq!(default_batch_paths(2 * full, 3_000_000) as u64, full);
        assert_eq!(default_batch_paths(1_000_000, 3_000_000), 500_000);
        // The limit wins over both.
        assert_eq!(default_batch_paths(10_000_000, 1_500_000), 1_500_000);
        assert_eq!(default_batch_paths(1_000_000, 100_000), 100_000);
    }
}
