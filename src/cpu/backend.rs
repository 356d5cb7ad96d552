//! The CPU backend: the `f32` kernel twins run over paths in parallel (rayon), producing
//! exactly what the GPU engine produces per batch. Each path is independent and its
//! noise a pure function of (seed, path, step, edge), so the thread count never changes
//! a number.

use super::em_large::{em_large, LargeShape};
use super::em_small::{em_small, SmallShape};
use crate::error::{Error, Result};
use crate::gpu::engine::{base_params, BatchResult};
use crate::gpu::shaders::is_small;
use crate::gpu::types::{EmParams, PathStats};
use crate::scenario::Resolved;
use rayon::prelude::*;

/// Paths per batch of the CPU backend (default batch size).
pub const CPU_BATCH_PATHS: u32 = 4096;

/// Steps per progress report.
const STEPS_PER_CHUNK: u32 = 2048;

/// Runs the paths `first .. first + count` on the CPU twins of the kernels, in batches of
/// `batch` paths; `progress` gets path-steps done (return false to stop), `on_batch` each
/// finished batch in path order.
pub fn run_paths(
    res: &Resolved,
    first: u32,
    count: u32,
    batch: u32,
    progress: &(dyn Fn(u64) -> bool + Sync),
    on_batch: &mut dyn FnMut(BatchResult) -> Result<()>,
) -> Result<()> {
    let n_eps = res.record.eps.len();
    let small = is_small(&res.system).then(|| SmallShape::new(&res.system, n_eps));
    let large = small.is_none().then(|| LargeShape::new(&res.system, n_eps));
    let nc = res.system.n_coords();
    let n_ck = res.grid.n_checkpoints();
    let base = base_params(res);
    let total = res.grid.steps;
    let n_edges = res.system.graph.n_edges();
    let dim = res.system.dim();
    let mut offset = first;
    let end = first as u64 + count as u64;
    while (offset as u64) < end {
        let n = (batch.max(1) as u64).min(end - offset as u64) as u32;
        let mut state: Vec<f32> = Vec::with_capacity(n as usize * nc);
        for p in offset..offset + n {
            state.extend(
                res.init
                    .sample(&res.system.targets, res.scenario.seed, p)
                    .iter()
                    .map(|&v| v as f32),
            );
        }
        let mut stats = vec![PathStats::fresh(); n as usize];
        let mut phi = vec![0f32; n as usize * n_ck];
        let stopped = std::sync::atomic::AtomicBool::new(false);
        // Each path runs in chunks of steps, exactly like the GPU's dispatches.
        state
            .par_chunks_mut(nc)
            .zip(stats.par_iter_mut())
            .zip(phi.par_chunks_mut(n_ck))
            .enumerate()
            .for_each(|(k, ((a, st), ph))| {
                let mut edge_inc = vec![0f32; if large.is_some() { n_edges * dim } else { 0 }];
                let mut step = 0;
                while step < total {
                    if stopped.load(std::sync::atomic::Ordering::Relaxed) {
                        return;
                    }
                    let c = STEPS_PER_CHUNK.min(total - step);
                    let params = EmParams {
                        path_offset: offset + k as u32,
                        n_paths: 1,
                        step_begin: step,
                        step_count: c,
                        ..base
                    };
                    match (&small, &large) {
                        (Some(sh), _) => em_small(sh, &params, 0, a, st, ph),
                        (_, Some(sh)) => em_large(sh, &params, 0, a, st, ph, &mut edge_inc),
                        _ => unreachable!(),
                    }
                    step += c;
                    if !progress(c as u64) {
                        stopped.store(true, std::sync::atomic::Ordering::Relaxed);
                    }
                }
            });
        if stopped.into_inner() {
            return Err(Error::Interrupted);
        }
        on_batch(BatchResult {
            path_offset: offset,
            n_paths: n,
            final_state: state,
            stats,
            phi,
        })?;
        offset += n;
    }
    Ok(())
}
