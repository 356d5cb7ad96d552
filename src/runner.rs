//! The ensemble runner: picks an engine, streams its batches into the
//! [`Accumulator`](crate::stats::Accumulator) (and, when asked, into `paths.csv`), shows
//! progress, stops cleanly on request, and reports what it ran.

use crate::cpu::backend::{self, Precision, CPU_BATCH_PATHS};
use crate::cpu::reference::{simulate_sde_path, PathRecord};
use crate::error::{Error, Result};
use crate::gpu::engine::{self, BatchResult, GpuRunOptions};
use crate::gpu::types::{PathStats, NEVER};
use crate::gpu::{AdapterChoice, GpuContext};
use crate::scenario::Resolved;
use crate::stats::{Accumulator, PathRow};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

/// Where the paths are computed.
pub enum Engine {
    /// The WGSL kernels on a GPU adapter.
    Gpu(Box<GpuContext>),
    /// The CPU backend (lane kernel or large-kernel twin), in the given precision.
    Cpu(Precision),
    /// The `f64` reference integrator, one path at a time (slow; for checking).
    Reference,
}

/// The `--backend` choices.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum BackendChoice {
    /// A hardware GPU if one is found, else the CPU (with a one-line notice).
    #[default]
    Auto,
    /// Any GPU adapter, software ones (lavapipe) included; an error when there is none.
    Gpu,
    /// The CPU backend on all cores.
    Cpu,
    /// The `f64` reference integrator.
    Reference,
}

impl Engine {
    /// Resolves `--backend`, `--adapter` and `--precision`. `notice` receives the one-line
    /// message printed when `auto` falls back to the CPU.
    pub fn choose(backend: BackendChoice, adapter: Option<&str>, precision: Precision, notice: &mut dyn FnMut(String)) -> Result<Engine> {
        let gpu = |allow_software: bool| {
            GpuContext::new(&AdapterChoice { name: adapter.map(str::to_string), allow_software }).map(|c| Engine::Gpu(Box::new(c)))
        };
        match backend {
            BackendChoice::Reference => Ok(Engine::Reference),
            BackendChoice::Cpu if adapter.is_none() => Ok(Engine::Cpu(precision)),
            BackendChoice::Auto if adapter.is_none() => {
                match gpu(false) {
                    Ok(e) => Ok(e),
                    Err(_) => {
                        notice("note: no hardware GPU adapter found; running on the CPU (--backend gpu uses a software adapter such as lavapipe)".into());
                        Ok(Engine::Cpu(precision))
                    }
                }
            }
            _ => gpu(true),
        }
    }

    /// A one-line description for reports.
    pub fn describe(&self) -> String {
        match self {
            Engine::Gpu(ctx) => format!("gpu: {}", ctx.describe()),
            Engine::Cpu(p) => {
                format!("cpu ({}, {} threads)", if *p == Precision::F64 { "f64" } else { "f32" }, rayon::current_num_threads())
            }
            Engine::Reference => format!("cpu-reference (f64, {} threads)", rayon::current_num_threads()),
        }
    }

    /// The short name of the backend: gpu, cpu or reference.
    pub fn kind(&self) -> &'static str {
        match self {
            Engine::Gpu(_) => "gpu",
            Engine::Cpu(_) => "cpu",
            Engine::Reference => "reference",
        }
    }

    /// The adapter's name, for a GPU engine.
    pub fn adapter(&self) -> Option<String> {
        match self {
            Engine::Gpu(ctx) => Some(ctx.describe()),
            _ => None,
        }
    }
}

/// Reference records of consecutive paths from `offset` as a batch of the engines' shape
/// (Φ checkpoints rounded to `f32`; hitting times turned back into steps).
pub fn batch_from_records(res: &Resolved, offset: u32, records: &[PathRecord]) -> BatchResult {
    let n_ck = res.grid.n_checkpoints();
    let dt = res.grid.dt;
    let mut out = BatchResult {
        path_offset: offset,
        n_paths: records.len() as u32,
        final_state: Vec::with_capacity(records.len() * res.system.n_coords()),
        stats: Vec::with_capacity(records.len()),
        phi: Vec::with_capacity(records.len() * n_ck),
        final_phi: Vec::with_capacity(records.len()),
    };
    for r in records {
        out.final_state.extend(r.final_state.iter().map(|&v| v as f32));
        let mut st = PathStats::fresh();
        st.min_edge = r.min_edge_length as f32;
        st.failed = r.failed as u32;
        st.final_step = r.steps as u32;
        for (k, h) in r.first_hit.iter().enumerate() {
            st.hit_step[k] = h.map_or(NEVER, |t| (t / dt).round() as u32);
        }
        out.stats.push(st);
        let mut phi = vec![0f32; n_ck];
        for (k, &v) in r.phi.iter().enumerate().take(n_ck) {
            phi[k] = v as f32;
        }
        out.phi.extend(phi);
        out.final_phi.push(r.final_phi);
    }
    out
}

/// The reference integrator's paths as batches of the engines' shape.
pub fn run_reference_paths(
    res: &Resolved,
    first: u32,
    count: u32,
    batch: u32,
    progress: &(dyn Fn(u64) -> bool + Sync),
    on_batch: &mut dyn FnMut(BatchResult) -> Result<()>,
) -> Result<()> {
    let mut offset = first;
    let end = first as u64 + count as u64;
    let stopped = AtomicBool::new(false);
    while (offset as u64) < end {
        let n = (batch.max(1) as u64).min(end - offset as u64) as u32;
        let records: Vec<_> = (offset..offset + n)
            .into_par_iter()
            .map(|p| {
                if stopped.load(Ordering::Relaxed) {
                    return None;
                }
                let a0 = res.init.sample(&res.system.targets, res.scenario.seed, p);
                let r = simulate_sde_path(&res.system, &a0, res.scenario.seed, p, &res.grid, &res.record);
                if !progress(res.grid.steps as u64) {
                    stopped.store(true, Ordering::Relaxed);
                }
                Some(r)
            })
            .collect();
        if stopped.load(Ordering::Relaxed) {
            return Err(Error::Interrupted);
        }
        let records: Vec<PathRecord> = records.into_iter().flatten().collect();
        let out = batch_from_records(res, offset, &records);
        on_batch(out)?;
        offset += n;
    }
    Ok(())
}

/// Options of [`run`].
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Paths per batch (default: the engine's own choice).
    pub batch: Option<u32>,
    /// Set to stop the run; completed batches are kept (default: never).
    pub stop: Option<Arc<AtomicBool>>,
    /// Show a progress bar on stderr (default: false).
    pub progress_bar: bool,
    /// First path and number of paths (default: all of the scenario's).
    pub range: Option<(u32, u32)>,
    /// A progress bar owned by the caller (a sweep's), advanced by path-steps
    /// (default: none).
    pub bar: Option<indicatif::ProgressBar>,
}

/// What a run produced.
pub struct RunOutput {
    /// The reduced statistics.
    pub acc: Accumulator,
    /// Paths completed (all of them unless `partial`).
    pub paths_done: u64,
    /// True when the run was stopped before every path finished.
    pub partial: bool,
    /// Wall time, seconds.
    pub wall_s: f64,
}

/// Streams one batch into the accumulator: in parallel over chunks of paths, each into an
/// empty copy of the bins, merged in order. The merge is exact (counts, integer sums,
/// min/max), so the result does not depend on the chunks.
pub fn accumulate(res: &Resolved, acc: &mut Accumulator, b: &BatchResult) {
    use rayon::prelude::*;
    // Below this many paths per chunk, copying the (empty) bins costs more than it saves.
    const MIN_CHUNK: usize = 1024;
    let n = b.n_paths as usize;
    let chunks = (n / MIN_CHUNK).clamp(1, rayon::current_num_threads());
    if chunks == 1 {
        accumulate_range(res, acc, b, 0..n);
        return;
    }
    let size = n.div_ceil(chunks);
    let parts: Vec<Accumulator> = (0..chunks)
        .into_par_iter()
        .map(|c| {
            let mut part = acc.cleared();
            accumulate_range(res, &mut part, b, c * size..((c + 1) * size).min(n));
            part
        })
        .collect();
    for part in &parts {
        acc.merge(part);
    }
}

fn accumulate_range(res: &Resolved, acc: &mut Accumulator, b: &BatchResult, paths: std::ops::Range<usize>) {
    let n_ck = res.grid.n_checkpoints();
    let n_eps = res.record.eps.len();
    let mut hits = vec![None; n_eps];
    for k in paths {
        let st = &b.stats[k];
        for (e, h) in hits.iter_mut().enumerate() {
            *h = (st.hit_step[e] != NEVER).then_some(st.hit_step[e] as u64);
        }
        acc.add(
            &PathRow {
                phi: &b.phi[k * n_ck..(k + 1) * n_ck],
                final_phi: b.final_phi[k],
                hit_step: &hits,
                min_edge: st.min_edge as f64,
                failed: st.failed != 0 || !b.final_phi[k].is_finite(),
                final_step: st.final_step as u64,
            },
            res.grid.checkpoint_every as u64,
        );
    }
}

/// Runs the scenario's paths on `engine`, reducing them into an accumulator; `sink` sees
/// every finished batch in path order (for `paths.csv`). A stop request ends the run after
/// the batches already finished, which are kept, and marks it partial.
pub fn run(res: &Resolved, engine: &Engine, opts: &RunOptions, sink: &mut dyn FnMut(&BatchResult) -> Result<()>) -> Result<RunOutput> {
    let (first, count) = opts.range.unwrap_or((0, res.scenario.paths as u32));
    let mut acc =
        Accumulator::new(&res.record.eps, res.record.collision_threshold, res.grid.dt, res.grid.steps as u64, res.grid.n_checkpoints());
    let total = count as u64 * res.grid.steps as u64;
    let own = opts.bar.is_none();
    let bar = if let Some(b) = &opts.bar {
        Some(b.clone())
    } else if opts.progress_bar {
        let b = indicatif::ProgressBar::new(total);
        b.set_style(
            indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {percent:>3}% {msg} {per_sec} path-steps, eta {eta}")
                .expect("progress template")
                .progress_chars("=> "),
        );
        Some(b)
    } else {
        None
    };
    let done = AtomicU64::new(0);
    let steps = res.grid.steps as u64;
    let stop = opts.stop.clone();
    let progress = |n: u64| {
        let d = done.fetch_add(n, Ordering::Relaxed) + n;
        if let Some(b) = &bar {
            if own {
                b.set_position(d);
                b.set_message(format!("{} paths", d / steps.max(1)));
            } else {
                b.inc(n);
            }
        }
        !stop.as_ref().is_some_and(|s| s.load(Ordering::Relaxed))
    };
    let mut paths_done = 0u64;
    let start = Instant::now();
    let mut on_batch = |b: BatchResult| -> Result<()> {
        accumulate(res, &mut acc, &b);
        paths_done += b.n_paths as u64;
        sink(&b)
    };
    let result = match engine {
        Engine::Gpu(ctx) => {
            let mut gpu_progress = |n: u64| progress(n);
            let gopts = GpuRunOptions { max_batch_paths: opts.batch, ..GpuRunOptions::default() };
            engine::run_paths(ctx, res, first, count, &gopts, &mut gpu_progress, &mut on_batch).map(|_| ())
        }
        Engine::Cpu(p) => backend::run_paths(res, first, count, opts.batch.unwrap_or(CPU_BATCH_PATHS), *p, &progress, &mut on_batch),
        Engine::Reference => run_reference_paths(res, first, count, opts.batch.unwrap_or(256), &progress, &mut on_batch),
    };
    if let (Some(b), true) = (&bar, own) {
        b.finish_and_clear();
    }
    let partial = match result {
        Ok(()) => false,
        Err(Error::Interrupted) => true,
        Err(e) => return Err(e),
    };
    Ok(RunOutput { acc, paths_done, partial, wall_s: start.elapsed().as_secs_f64() })
}
