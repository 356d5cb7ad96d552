//! The CPU backends as kernels of the batch driver: every formation on the lane kernel
//! ([`super::lanes`], 8 or 16 paths at a time, vectorized, `f32` or `f64`; [`CpuKernel`]);
//! the one-path twins of the WGSL kernels ([`TwinKernel`]); and the `f64` reference
//! integrator ([`ReferenceKernel`]). All run in
//! parallel over paths (rayon). Each path is independent and its noise a pure function
//! of (seed, path, step, edge), so the thread count and the batch size never change a
//! number.

use super::em_common::{sigma_schedule, Real};
use super::em_large::em_large;
use super::em_small::em_small;
use super::lanes::{
    advance_group, steps_per_chunk, GroupRun, Isa, LaneGroup, LaneShape, Sigma, LANES, LANES_512,
};
use super::reference::{simulate_paths, PathRecord};
use crate::error::{Error, Result};
use crate::kernel::{
    base_params, cell_params, check_fits_f32, final_phi_of, is_small, BatchResult, EmParams,
    LargeShape, PathKernel, PathStats, Progress, SmallShape, NEVER,
};
use crate::scenario::Resolved;
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};

/// Paths per batch of the CPU backend (default batch size).
pub const CPU_BATCH_PATHS: u32 = 4096;

/// Paths per batch of the reference backend (default batch size).
pub const REFERENCE_BATCH_PATHS: u32 = 256;

/// The most memory a default batch's per-path results may take (256 MiB): with many
/// checkpoints (`--checkpoints 1e6` is 4 MB a path) or many agents (a 100 000-agent star
/// in the plane is 1.6 MB a path in `f32`) batches get fewer paths.
pub const BATCH_BYTES: u64 = 256 << 20;

/// A default batch of at most `paths` paths, fewer where its checkpoint Φ at
/// `bytes_per_phi` bytes a value and its configurations at `bytes_per_coord` bytes a
/// coordinate would pass [`BATCH_BYTES`], never under 64 paths (eight lane groups of 8,
/// enough to keep the threads busy).
pub fn batch_within_memory(
    res: &Resolved,
    paths: u32,
    bytes_per_phi: u64,
    bytes_per_coord: u64,
) -> u32 {
    let per_path = res.grid.n_checkpoints() as u64 * bytes_per_phi
        + res.system.n_coords() as u64 * bytes_per_coord;
    (BATCH_BYTES / per_path.max(1)).clamp(64, paths as u64) as u32
}

/// Arithmetic of the CPU backend.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Single precision, as the GPU (default).
    #[default]
    F32,
    /// Double precision.
    F64,
}

impl Precision {
    /// `f32` or `f64`.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F64 => "f64",
        }
    }
}

/// The CPU backend: the lane kernel, for formations of any size, in `f32` or `f64`.
#[derive(Clone, Copy, Debug)]
pub struct CpuKernel {
    /// Arithmetic of the lane kernel (default: f32).
    pub precision: Precision,
    /// Instruction set of the lane kernel (default: the best the CPU has).
    pub isa: Isa,
}

impl Default for CpuKernel {
    fn default() -> Self {
        CpuKernel { precision: Precision::F32, isa: Isa::detect() }
    }
}

impl CpuKernel {
    /// The backend in `precision` on the best instruction set of this CPU; refuses a
    /// scenario whose constants do not fit the `f32` kernels.
    pub fn new(res: &Resolved, precision: Precision) -> Result<Self> {
        if precision == Precision::F32 {
            check_fits_f32(res)?;
        }
        Ok(CpuKernel { precision, isa: Isa::detect() })
    }
}

impl PathKernel for CpuKernel {
    fn default_batch(&self, res: &Resolved) -> u32 {
        // A lane group's Φ and configuration (in the kernel's precision), then the
        // batch's f32 copies of both.
        let precision_bytes = match self.precision {
            Precision::F32 => 4,
            Precision::F64 => 8,
        };
        batch_within_memory(res, CPU_BATCH_PATHS, 8, precision_bytes + 4)
    }

    fn run_batch(
        &mut self,
        res: &Resolved,
        offset: u32,
        init: &[f64],
        progress: &Progress<'_>,
    ) -> Result<BatchResult> {
        let chunk = steps_per_chunk(res.system.graph.n_edges());
        match (self.precision, self.isa.lanes()) {
            (Precision::F32, LANES_512) => {
                run_lanes::<f32, LANES_512>(self.isa, res, offset, init, progress, chunk)
            }
            (Precision::F64, LANES_512) => {
                run_lanes::<f64, LANES_512>(self.isa, res, offset, init, progress, chunk)
            }
            (Precision::F32, _) => {
                run_lanes::<f32, LANES>(self.isa, res, offset, init, progress, chunk)
            }
            (Precision::F64, _) => {
                run_lanes::<f64, LANES>(self.isa, res, offset, init, progress, chunk)
            }
        }
    }
}

/// The longest run whose σ(t)·√dt the lane kernel reads from a table.
const SIGMA_TABLE_MAX_STEPS: u32 = 1 << 23;

/// σ(t)·√dt at each step, in the backend's precision (f32 as the shader computes it).
fn sigma_fn<T: Real>(res: &Resolved) -> impl Fn(u32) -> T + Sync {
    let params = base_params(res);
    let cell = cell_params(res);
    let cooling = res.system.cooling;
    let dt = res.grid.dt;
    move |step: u32| {
        if std::mem::size_of::<T>() == 4 {
            let t = step as f32 * params.dt;
            T::from_f32(sigma_schedule(&params, &cell, t) * params.sqrt_dt)
        } else {
            T::from_f64(cooling.sigma(step as f64 * dt) * dt.sqrt())
        }
    }
}

/// A batch on the lane kernel in chunks of `chunk` steps (a multiple of
/// [`crate::rng::NOISE_GROUP_ALIGN`]; the backend's is [`steps_per_chunk`]).
fn run_lanes<T: Real, const L: usize>(
    isa: Isa,
    res: &Resolved,
    offset: u32,
    init: &[f64],
    progress: &Progress<'_>,
    chunk: u32,
) -> Result<BatchResult> {
    let sh = LaneShape::<T>::new(res);
    let base = base_params(res);
    let sigma = sigma_fn::<T>(res);
    // Tabulated once per batch and shared by its lane groups, up to 2^23 steps (32 MiB in f32).
    let table: Option<Vec<T>> = (res.grid.steps <= SIGMA_TABLE_MAX_STEPS)
        .then(|| (0..res.grid.steps).map(&sigma).collect());
    let sigma = match &table {
        Some(t) => Sigma::Table(t),
        None => Sigma::Fn(&sigma),
    };
    let run = GroupRun { sh: &sh, base: &base, sigma, progress, chunk };
    let nc = res.system.n_coords();
    let n_ck = res.grid.n_checkpoints();
    let n = (init.len() / nc) as u32;
    let stopped = AtomicBool::new(false);
    // Each lane group writes its paths' checkpoints straight into the batch's rows (path
    // after path, as the GPU's): no per-path buffers to allocate and copy (one run of a
    // million paths × 10 steps allocated nine per group).
    debug_assert!(n_ck >= 1, "the start is always a checkpoint");
    let mut phi = vec![0f32; n as usize * n_ck];
    let done: Vec<LaneGroup<T, L>> = phi
        .par_chunks_mut(L * n_ck)
        .enumerate()
        .map(|(k, ph)| {
            let g0 = (k * L) as u32;
            let active = ph.len() / n_ck;
            let mut g =
                LaneGroup::new(&sh, &init[g0 as usize * nc..(g0 as usize + active) * nc], active);
            if !stopped.load(Ordering::Relaxed)
                && !advance_group(isa, &run, &mut g, ph, offset + g0)
            {
                stopped.store(true, Ordering::Relaxed);
            }
            g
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
        phi,
        final_phi: Vec::with_capacity(n as usize),
        binned: None,
    };
    for g in done {
        let final_phi = g.lyapunov_phi(&sh);
        for (l, phi) in final_phi.iter().enumerate().take(g.active) {
            out.final_state.extend((0..nc).map(|c| g.a[c][l].to_f64() as f32));
            out.stats.push(g.stats(l));
            out.final_phi.push(phi.to_f64());
        }
    }
    Ok(out)
}

/// The one-path-at-a-time `f32` twins of the WGSL kernels (`em_small` for small
/// formations, `em_large` otherwise): the structural mirror of the GPU engine, and for
/// small formations a cross-check of the lane kernel.
#[derive(Clone, Copy, Debug, Default)]
pub struct TwinKernel;

impl PathKernel for TwinKernel {
    fn default_batch(&self, res: &Resolved) -> u32 {
        // Φ and the configurations are written in place, in f32.
        batch_within_memory(res, CPU_BATCH_PATHS, 4, 4)
    }

    fn run_batch(
        &mut self,
        res: &Resolved,
        offset: u32,
        init: &[f64],
        progress: &Progress<'_>,
    ) -> Result<BatchResult> {
        check_fits_f32(res)?;
        run_twins(res, offset, init, progress)
    }
}

fn run_twins(
    res: &Resolved,
    offset: u32,
    init: &[f64],
    progress: &Progress<'_>,
) -> Result<BatchResult> {
    let n_eps = res.record.eps.len();
    let small = is_small(&res.system).then(|| SmallShape::new(&res.system, n_eps));
    let large = LargeShape::new(&res.system, n_eps);
    let nc = res.system.n_coords();
    let n_ck = res.grid.n_checkpoints();
    let n = init.len() / nc;
    let base = base_params(res);
    let cells = [cell_params(res)];
    let total = res.grid.steps;
    let chunk = steps_per_chunk(res.system.graph.n_edges());
    let mut state: Vec<f32> = init.iter().map(|&v| v as f32).collect();
    let mut stats = vec![PathStats::fresh(); n];
    let mut phi = vec![0f32; n * n_ck];
    let stopped = AtomicBool::new(false);
    // Each path runs in chunks of steps, exactly like the GPU's dispatches.
    state
        .par_chunks_mut(nc)
        .zip(stats.par_iter_mut())
        .zip(phi.par_chunks_mut(n_ck))
        .enumerate()
        .for_each(|(k, ((a, st), ph))| {
            let mut edge_inc = vec![0f32; large.scratch_per_path()];
            let mut step = 0;
            while step < total {
                if stopped.load(Ordering::Relaxed) {
                    return;
                }
                let c = chunk.min(total - step);
                let params = EmParams {
                    path_offset: offset + k as u32,
                    n_paths: 1,
                    step_begin: step,
                    step_count: c,
                    ..base
                };
                match &small {
                    Some(sh) => em_small(sh, &params, &cells, 0, a, st, ph),
                    None => em_large(&large, &params, &cells, 0, a, st, ph, &mut edge_inc),
                }
                step += c;
                if !progress(c as u64) {
                    stopped.store(true, Ordering::Relaxed);
                }
            }
        });
    if stopped.into_inner() {
        return Err(Error::Interrupted);
    }
    let final_phi = final_phi_of(res, &state);
    Ok(BatchResult {
        path_offset: offset,
        n_paths: n as u32,
        final_state: state,
        stats,
        phi,
        final_phi,
        binned: None,
    })
}

/// The `f64` reference integrator as a backend, one path per task.
#[derive(Clone, Copy, Debug, Default)]
pub struct ReferenceKernel;

impl PathKernel for ReferenceKernel {
    fn default_batch(&self, res: &Resolved) -> u32 {
        // Each path's record holds its f64 Φ and final state, and the batch their f32 copies.
        batch_within_memory(res, REFERENCE_BATCH_PATHS, 12, 12)
    }

    fn run_batch(
        &mut self,
        res: &Resolved,
        offset: u32,
        init: &[f64],
        progress: &Progress<'_>,
    ) -> Result<BatchResult> {
        let records = simulate_paths(res, offset, init, progress).ok_or(Error::Interrupted)?;
        Ok(batch_from_records(res, offset, &records))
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
        binned: None,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::lanes::STEPS_PER_CHUNK;
    use crate::kernel::{drive_all, CellParams, SMALL_MAX_AGENTS};
    use crate::model::Scheme;
    use crate::scenario::Scenario;

    fn batches(kernel: &mut dyn PathKernel, res: &Resolved, batch: u32) -> Vec<BatchResult> {
        drive_all(res, kernel, Some(batch)).unwrap()
    }

    fn concat(bs: &[BatchResult]) -> (Vec<u32>, Vec<u32>, Vec<PathStats>, Vec<u64>) {
        (
            bs.iter().flat_map(|b| b.final_state.iter().map(|x| x.to_bits())).collect(),
            bs.iter().flat_map(|b| b.phi.iter().map(|x| x.to_bits())).collect(),
            bs.iter().flat_map(|b| b.stats.iter().copied()).collect(),
            bs.iter().flat_map(|b| b.final_phi.iter().map(|x| x.to_bits())).collect(),
        )
    }

    #[test]
    fn many_checkpoints_make_default_batches_smaller_within_their_memory() {
        let with = |checkpoints: u32| {
            Scenario { t_end: 50_000.0, checkpoints, ..Scenario::default() }.resolve().unwrap()
        };
        let cpu = CpuKernel { precision: Precision::F32, isa: Isa::Scalar };
        assert_eq!(
            cpu.default_batch(&with(100)),
            CPU_BATCH_PATHS,
            "the default 101 checkpoints: 888 bytes a path"
        );
        // 1e5 + 1 checkpoints of 8 bytes (the lane group's and the batch's) and 10
        // coordinates of 4 + 4: 256 MiB holds 335 paths.
        assert_eq!(cpu.default_batch(&with(100_000)), 335);
        assert_eq!(cpu.default_batch(&with(500_000)), 67);
        assert_eq!(cpu.default_batch(&with(1_000_000)), 64, "never under 64 paths");
        // 4 bytes each, in place: 400 044 bytes a path.
        assert_eq!(TwinKernel.default_batch(&with(100_000)), 671);
        assert_eq!(ReferenceKernel.default_batch(&with(100)), REFERENCE_BATCH_PATHS);
        assert_eq!(ReferenceKernel.default_batch(&with(100_000)), 223);
    }

    #[test]
    fn large_formations_make_default_batches_smaller_within_their_memory() {
        // 100 000 agents in the plane: 200 000 coordinates a path.
        let star = Scenario {
            graph: "star".parse().unwrap(),
            agents: Some(100_000),
            targets: "polygon".parse().unwrap(),
            init: "gaussian".parse().unwrap(),
            ..Scenario::default()
        }
        .resolve()
        .unwrap();
        let (f32_kernel, f64_kernel) = (
            CpuKernel { precision: Precision::F32, ..CpuKernel::default() },
            CpuKernel { precision: Precision::F64, ..CpuKernel::default() },
        );
        // 101 checkpoints × 8 + 200 000 × (4 + 4) = 1 600 808 bytes: 167 paths in 256 MiB.
        assert_eq!(f32_kernel.default_batch(&star), 167);
        // × (8 + 4): 2 400 808 bytes, 111 paths.
        assert_eq!(f64_kernel.default_batch(&star), 111);
        assert_eq!(TwinKernel.default_batch(&star), 335);
        assert_eq!(ReferenceKernel.default_batch(&star), 111);
    }

    /// The twins run a batch of several sweep cells as the shaders do (invocation `local`
    /// is path `local mod n` of cell `local / n`, with that cell's c1 and c2): each cell's
    /// paths are the cell run alone, on the small and the large twin.
    #[test]
    fn the_twins_index_sweep_cells_as_the_shaders_do() {
        let base = Scenario {
            paths: 6,
            t_end: 5.0,
            checkpoints: 4,
            dt: 0.05,
            init: "gaussian:0.3".parse().unwrap(),
            ..Scenario::default()
        };
        let cells: Vec<Resolved> =
            [Scenario { c1: 0.1, ..base.clone() }, Scenario { c1: 0.9, c2: 0.3, ..base.clone() }]
                .iter()
                .map(|s| s.resolve().unwrap())
                .collect();
        let res = &cells[0];
        let (nc, n_ck, n) = (res.system.n_coords(), res.grid.n_checkpoints(), 6usize);
        let params = EmParams {
            path_offset: 0,
            n_paths: n as u32,
            n_cells: 2,
            step_begin: 0,
            step_count: res.grid.steps,
            ..base_params(res)
        };
        let small = SmallShape::new(&res.system, res.record.eps.len());
        let large = LargeShape::new(&res.system, res.record.eps.len());
        // One batch of `cells` on the small or the large twin: states, statistics, checkpoints.
        let run = |use_small: bool, cells: &[&Resolved]| {
            let k = cells.len();
            let params = EmParams { n_cells: k as u32, ..params };
            let cells_p: Vec<CellParams> = cells.iter().map(|c| cell_params(c)).collect();
            let mut state: Vec<f32> = cells
                .iter()
                .flat_map(|c| crate::kernel::sample_initial_conditions(c, 0, n as u32))
                .map(|v| v as f32)
                .collect();
            let mut stats = vec![PathStats::fresh(); k * n];
            let mut phi = vec![0f32; k * n * n_ck];
            let mut edge_inc = vec![0f32; large.scratch_per_path()];
            for (local, st) in stats.iter_mut().enumerate() {
                if use_small {
                    em_small(&small, &params, &cells_p, local, &mut state, st, &mut phi);
                } else {
                    em_large(
                        &large,
                        &params,
                        &cells_p,
                        local,
                        &mut state,
                        st,
                        &mut phi,
                        &mut edge_inc,
                    );
                }
            }
            (state, stats, phi)
        };
        for use_small in [true, false] {
            let (state, stats, phi) = run(use_small, &[&cells[0], &cells[1]]);
            for (c, cell) in cells.iter().enumerate() {
                let alone = run(use_small, &[cell]);
                assert!(
                    state[c * n * nc..(c + 1) * n * nc] == alone.0[..],
                    "small {use_small}: cell {c}'s states"
                );
                assert!(
                    stats[c * n..(c + 1) * n] == alone.1[..],
                    "small {use_small}: cell {c}'s statistics"
                );
                assert!(
                    phi[c * n * n_ck..(c + 1) * n * n_ck] == alone.2[..],
                    "small {use_small}: cell {c}'s checkpoints"
                );
            }
            assert!(state[..n * nc] != state[n * nc..], "the two cells' paths differ");
        }
        // Alone, the small twin's batch is the backend's one-path twin.
        let alone = run_twins(
            &cells[1],
            0,
            &crate::kernel::sample_initial_conditions(&cells[1], 0, n as u32),
            &|_| true,
        )
        .unwrap();
        assert!(run(true, &[&cells[1]]).0 == alone.final_state);
    }

    /// Every instruction set this CPU has (forced one by one), and on small formations
    /// the one-path twin, give the same bits for every path, whatever the lane count and the batch split —
    /// on the compiled-in paper graphs, on a graph known only at run time and on a large
    /// formation (more agents than the small kernel takes), for every scheme.
    #[test]
    fn every_instruction_set_gives_the_same_bits() {
        let base = Scenario {
            paths: 37,
            t_end: 30.0,
            checkpoints: 6,
            init: "gaussian:0.5".parse().unwrap(),
            dt: 0.05,
            ..Scenario::default()
        };
        let tree = Scenario {
            graph: "tree".parse().unwrap(),
            agents: Some(7),
            dim: Some(3),
            targets: "random".parse().unwrap(),
            ..base.clone()
        };
        let large_tree = Scenario {
            agents: Some(SMALL_MAX_AGENTS + 9),
            targets: "random:4".parse().unwrap(),
            ..tree.clone()
        };
        assert!(!is_small(&large_tree.resolve().unwrap().system));
        for scenario in [
            base.clone(),
            Scenario { graph: "star".parse().unwrap(), ..base.clone() },
            tree,
            large_tree,
        ] {
            for scheme in Scheme::ALL {
                check_isas(&Scenario { scheme, ..scenario.clone() }.resolve().unwrap());
            }
        }
        // Steps too long for some of the paths: lanes that fail mid-run beside lanes
        // that go on (a failed lane must stay where it failed, bit for bit).
        let blow_up = |graph: &str, dt: f64, init: &str| Scenario {
            graph: graph.parse().unwrap(),
            dt,
            t_end: 60.0 * dt,
            init: init.parse().unwrap(),
            ..base.clone()
        };
        for scenario in
            [blow_up("circle", 0.85, "gaussian:1"), blow_up("star", 0.65, "gaussian:0.2")]
        {
            let res = scenario.resolve().unwrap();
            let failed = concat(&batches(
                &mut CpuKernel { precision: Precision::F32, isa: Isa::Scalar },
                &res,
                37,
            ))
            .2
            .iter()
            .filter(|s| s.failed != 0)
            .count();
            assert!(
                failed > 0 && failed < 37,
                "{}: {failed} of 37 paths failed, not some",
                res.scenario.graph
            );
            check_isas(&res);
        }
    }

    /// Chunks of any length give the same bits (each starts on a noise-group boundary, and
    /// averaged noise carries its window across them), on a compiled-in graph, a run-time
    /// one and a large formation; a large formation's chunks are short.
    #[test]
    fn chunks_of_any_length_give_the_same_bits() {
        assert_eq!(steps_per_chunk(5), STEPS_PER_CHUNK);
        assert_eq!(steps_per_chunk(1000), 260);
        assert_eq!(steps_per_chunk(99_999), 4);
        assert_eq!(steps_per_chunk(10_000_000), 4, "at least one noise group");
        let base = Scenario {
            paths: 11,
            t_end: 7.5,
            checkpoints: 5,
            init: "gaussian:0.5".parse().unwrap(),
            dt: 0.05,
            ..Scenario::default()
        };
        let large = Scenario {
            graph: "tree".parse().unwrap(),
            agents: Some(SMALL_MAX_AGENTS + 9),
            targets: "random:4".parse().unwrap(),
            ..base.clone()
        };
        for scenario in
            [base.clone(), Scenario { graph: "path".parse().unwrap(), ..base.clone() }, large]
        {
            for scheme in [Scheme::Em, Scheme::LmHeun] {
                let res = Scenario { scheme, ..scenario.clone() }.resolve().unwrap();
                let init = crate::kernel::sample_initial_conditions(&res, 0, 11);
                let bits = |chunk: u32| {
                    let b =
                        run_lanes::<f32, LANES>(Isa::detect(), &res, 0, &init, &|_| true, chunk)
                            .unwrap();
                    concat(&[b])
                };
                let whole = bits(STEPS_PER_CHUNK);
                for chunk in [4, 12, 148] {
                    assert!(
                        bits(chunk) == whole,
                        "{} {scheme}: chunks of {chunk} steps change the bits",
                        res.scenario.graph
                    );
                }
            }
        }
    }

    /// A hub's edges summed in segments (the large twin, as `em_large.wgsl` sums them)
    /// move the formation as the `f64` reference does, up to `f32` rounding: stars whose
    /// centre has 2, 3 and 6 segments (and one of 200 agents with no hub), in 2-D with
    /// Euler–Maruyama and in 3-D with Heun's drift (whose corrector sums the segments of
    /// both slots). A segment left out moves Φ by far more than the tolerance.
    #[test]
    fn hub_segments_sum_a_hubs_edges_as_the_reference_does() {
        for (agents, dim, scheme) in [
            (200, 2, Scheme::Em),
            (300, 2, Scheme::Em),
            (700, 3, Scheme::LmHeun),
            (1500, 2, Scheme::Em),
        ] {
            let res = Scenario {
                paths: 3,
                graph: "star".parse().unwrap(),
                agents: Some(agents),
                dim: Some(dim),
                targets: "random:10".parse().unwrap(),
                init: "gaussian:0.5".parse().unwrap(),
                scheme,
                t_end: 0.02,
                checkpoints: 4,
                dt: 0.0005,
                ..Scenario::default()
            }
            .resolve()
            .unwrap();
            let sh = crate::kernel::LargeShape::new(&res.system, res.record.eps.len());
            assert_eq!(
                sh.n_segments,
                (agents - 1).div_ceil(crate::kernel::HUB_SEGMENT) * (agents > 257) as usize
            );
            let twin = batches(&mut TwinKernel, &res, 3);
            let reference = batches(&mut ReferenceKernel, &res, 3);
            let (t, r) = (&twin[0].phi, &reference[0].phi);
            let mut worst = 0f32;
            for (a, b) in t.iter().zip(r) {
                worst = worst.max((a - b).abs() / b.abs());
            }
            println!("star of {agents}, {scheme}: twin against the reference, worst relative Φ deviation {worst:e}");
            assert!(
                worst < 2e-5,
                "star of {agents}, {scheme}: Φ deviates by {worst:e}: {t:?} against {r:?}"
            );
            assert!((t[4] - t[0]).abs() > 1e-3 * t[0], "the formation moved: {t:?}");
        }
    }

    fn check_isas(res: &Resolved) {
        let res = res.clone();
        for precision in [Precision::F32, Precision::F64] {
            let scalar = concat(&batches(&mut CpuKernel { precision, isa: Isa::Scalar }, &res, 37));
            for isa in Isa::ALL {
                if !isa.available() {
                    println!("{} not available on this CPU: not compared", isa.name());
                    continue;
                }
                for batch in [37, 20] {
                    let got = concat(&batches(&mut CpuKernel { precision, isa }, &res, batch));
                    assert!(
                        got == scalar,
                        "{} ({precision:?}, batch {batch}, {}) differs from the portable kernel",
                        isa.name(),
                        res.scenario.scheme
                    );
                }
            }
            if precision == Precision::F32 && is_small(&res.system) {
                // The twin's Φ(T) is summed in f64 from its f32 state, the lane kernel's is
                // its f32 Φ widened: compare everything else. (A large formation's twin
                // sums each agent's edges in its own order, as `em_large.wgsl` does.)
                let twin = concat(&batches(&mut TwinKernel, &res, 37));
                assert!(
                    (&twin.0, &twin.1, &twin.2) == (&scalar.0, &scalar.1, &scalar.2),
                    "the lane kernel and the em_small twin differ ({})",
                    res.scenario.scheme
                );
            }
        }
    }
}
