//! The CPU backend: small formations on the lane kernel ([`super::lanes`], eight paths
//! at a time, vectorized, `f32` or `f64`), large ones on the twin of the large kernel;
//! in parallel over paths (rayon), producing what the GPU engine produces per batch.
//! Each path is independent and its noise a pure function of (seed, path, step, edge),
//! so the thread count and the batch size never change a number.

use super::em_large::{em_large, LargeShape};
use super::em_small::{em_small, SmallShape};
use super::lanes::{em_lanes, LaneGroup, LaneShape, Real, LANES};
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

/// Arithmetic of the CPU backend.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Single precision, as the GPU (default).
    #[default]
    F32,
    /// Double precision.
    F64,
}

/// Runs the paths `first .. first + count` on the CPU, in batches of `batch` paths;
/// `progress` gets path-steps done (return false to stop), `on_batch` each finished batch
/// in path order.
pub fn run_paths(
    res: &Resolved,
    first: u32,
    count: u32,
    batch: u32,
    precision: Precision,
    progress: &(dyn Fn(u64) -> bool + Sync),
    on_batch: &mut dyn FnMut(BatchResult) -> Result<()>,
) -> Result<()> {
    if is_small(&res.system) {
        return match precision {
            Precision::F32 => run_lanes::<f32>(res, first, count, batch, progress, on_batch),
            Precision::F64 => run_lanes::<f64>(res, first, count, batch, progress, on_batch),
        };
    }
    run_twin_paths(res, first, count, batch, progress, on_batch)
}

/// σ(t)·√dt at each step, in the backend's precision (f32 as the shader computes it).
fn sigma_fn<T: Real>(res: &Resolved) -> impl Fn(u32) -> T + Sync {
    let params = base_params(res);
    let cooling = res.system.cooling;
    let dt = res.grid.dt;
    move |step: u32| {
        if std::mem::size_of::<T>() == 4 {
            let t = step as f32 * params.dt;
            T::from_f32(super::em_common::sigma_schedule(&params, t) * params.sqrt_dt)
        } else {
            T::from_f64(cooling.sigma(step as f64 * dt) * dt.sqrt())
        }
    }
}

/// Advances one lane group through every step, in chunks; false when stopped.
#[inline(always)]
fn advance_group<T: Real, const AVX2: bool>(
    sh: &LaneShape<T>,
    base: &EmParams,
    sigma: &(dyn Fn(u32) -> T + Sync),
    g: &mut LaneGroup<T>,
    ph: &mut [Vec<f32>],
    path0: u32,
    progress: &(dyn Fn(u64) -> bool + Sync),
) -> bool {
    let total = base.total_steps;
    let mut step = 0;
    while step < total {
        let c = STEPS_PER_CHUNK.min(total - step);
        let params = EmParams { path_offset: path0, step_begin: step, step_count: c, ..*base };
        em_lanes::<T, AVX2>(sh, &params, sigma, g, ph);
        step += c;
        if !progress(c as u64 * g.active as u64) {
            return false;
        }
    }
    true
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn advance_group_avx2<T: Real>(
    sh: &LaneShape<T>,
    base: &EmParams,
    sigma: &(dyn Fn(u32) -> T + Sync),
    g: &mut LaneGroup<T>,
    ph: &mut [Vec<f32>],
    path0: u32,
    progress: &(dyn Fn(u64) -> bool + Sync),
) -> bool {
    advance_group::<T, true>(sh, base, sigma, g, ph, path0, progress)
}

fn run_lanes<T: Real>(
    res: &Resolved,
    first: u32,
    count: u32,
    batch: u32,
    progress: &(dyn Fn(u64) -> bool + Sync),
    on_batch: &mut dyn FnMut(BatchResult) -> Result<()>,
) -> Result<()> {
    let sh = LaneShape::<T>::new(res);
    let base = base_params(res);
    let sigma = sigma_fn::<T>(res);
    let nc = res.system.n_coords();
    let n_ck = res.grid.n_checkpoints();
    #[cfg(target_arch = "x86_64")]
    let avx2 = is_x86_feature_detected!("avx2");
    let mut offset = first;
    let end = first as u64 + count as u64;
    while (offset as u64) < end {
        let n = (batch.max(1) as u64).min(end - offset as u64) as u32;
        let groups: Vec<(u32, usize)> = (0..n).step_by(LANES).map(|g| (offset + g, (n - g).min(LANES as u32) as usize)).collect();
        let stopped = std::sync::atomic::AtomicBool::new(false);
        let done: Vec<(LaneGroup<T>, Vec<Vec<f32>>)> = groups
            .par_iter()
            .map(|&(path0, active)| {
                let mut init = Vec::with_capacity(active * nc);
                for p in path0..path0 + active as u32 {
                    init.extend(res.init.sample(&res.system.targets, res.scenario.seed, p));
                }
                let mut g = LaneGroup::new(&sh, &init, active);
                let mut ph = vec![vec![0f32; n_ck]; LANES];
                if !stopped.load(std::sync::atomic::Ordering::Relaxed) {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: AVX2 was detected on this CPU just above.
                    let ok = if avx2 {
                        unsafe { advance_group_avx2(&sh, &base, &sigma, &mut g, &mut ph, path0, progress) }
                    } else {
                        advance_group::<T, false>(&sh, &base, &sigma, &mut g, &mut ph, path0, progress)
                    };
                    #[cfg(not(target_arch = "x86_64"))]
                    let ok = advance_group::<T, false>(&sh, &base, &sigma, &mut g, &mut ph, path0, progress);
                    if !ok {
                        stopped.store(true, std::sync::atomic::Ordering::Relaxed);
                    }
                }
                (g, ph)
            })
            .collect();
        if stopped.into_inner() {
            return Err(Error::Interrupted);
        }
        let mut out = BatchResult {
            path_offset: offset,
            n_paths: n,
            final_state: Vec::with_capacity(n as usize * nc),
            stats: Vec::with_capacity(n as usize),
            phi: Vec::with_capacity(n as usize * n_ck),
            final_phi: Vec::with_capacity(n as usize),
        };
        for (g, ph) in done {
            let phi = g.lyapunov_phi(&sh);
            for l in 0..g.active {
                out.final_state.extend((0..nc).map(|c| g.a[c][l].to_f64() as f32));
                out.stats.push(g.stats(l));
                out.phi.extend(&ph[l]);
                out.final_phi.push(phi[l].to_f64());
            }
        }
        on_batch(out)?;
        offset += n;
    }
    Ok(())
}

/// Runs paths on the one-path-at-a-time `f32` twins of the WGSL kernels (`em_small` for
/// small formations, `em_large` otherwise), the structural mirror of the GPU engine.
/// The fast path for large formations; for small ones a cross-check of the lane kernel.
pub fn run_twin_paths(
    res: &Resolved,
    first: u32,
    count: u32,
    batch: u32,
    progress: &(dyn Fn(u64) -> bool + Sync),
    on_batch: &mut dyn FnMut(BatchResult) -> Result<()>,
) -> Result<()> {
    let n_eps = res.record.eps.len();
    let small = is_small(&res.system).then(|| SmallShape::new(&res.system, n_eps));
    let large = LargeShape::new(&res.system, n_eps);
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
            state.extend(res.init.sample(&res.system.targets, res.scenario.seed, p).iter().map(|&v| v as f32));
        }
        let mut stats = vec![PathStats::fresh(); n as usize];
        let mut phi = vec![0f32; n as usize * n_ck];
        let stopped = std::sync::atomic::AtomicBool::new(false);
        // Each path runs in chunks of steps, exactly like the GPU's dispatches.
        state.par_chunks_mut(nc).zip(stats.par_iter_mut()).zip(phi.par_chunks_mut(n_ck)).enumerate().for_each(|(k, ((a, st), ph))| {
            let mut edge_inc = vec![0f32; n_edges * dim];
            let mut step = 0;
            while step < total {
                if stopped.load(std::sync::atomic::Ordering::Relaxed) {
                    return;
                }
                let c = STEPS_PER_CHUNK.min(total - step);
                let params = EmParams { path_offset: offset + k as u32, n_paths: 1, step_begin: step, step_count: c, ..base };
                match &small {
                    Some(sh) => em_small(sh, &params, 0, a, st, ph),
                    None => em_large(&large, &params, 0, a, st, ph, &mut edge_inc),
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
        let final_phi =
            state.chunks(nc).map(|a| a.iter().zip(&res.system.targets.b).map(|(&x, &y)| (x as f64 - y).powi(2)).sum()).collect();
        on_batch(BatchResult { path_offset: offset, n_paths: n, final_state: state, stats, phi, final_phi })?;
        offset += n;
    }
    Ok(())
}
