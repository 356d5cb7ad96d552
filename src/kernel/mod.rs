//! The backend-neutral kernel interface: the parameter block and per-path statistics
//! shared with the shaders ([`types`]), the formation constants a kernel is built from
//! and the choice between the small and the large kernel ([`shape`]), what a batch
//! leaves behind ([`BatchResult`]), the layout of checkpoint Φ binned on a device
//! ([`bins`]), and the one batch driver every backend runs under ([`driver`]).
//!
//! `cpu/` and `gpu/` both depend on this module and never on each other.

pub mod bins;
pub mod driver;
pub mod shape;
pub mod types;

pub use driver::{
    drive, drive_all, sample_initial_conditions, split_batches, PathKernel, Progress,
};
pub use shape::{
    check_fits_f32, is_small, KernelKind, LargeShape, SmallShape, HUB_SEGMENT, LARGE_WORKGROUP,
    SMALL_MAX_AGENTS, SMALL_MAX_EDGES, SMALL_WORKGROUP,
};
pub use types::{BinParams, CellParams, EmParams, PathStats, PhiloxQuery, CUT_SHORT, NEVER};

use crate::scenario::Resolved;
use crate::stats::CheckpointStats;

/// What one batch of paths left behind.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchResult {
    /// Global index of the first path.
    pub path_offset: u32,
    /// Paths in the batch.
    pub n_paths: u32,
    /// Final configurations, `n_paths × N·n`.
    pub final_state: Vec<f32>,
    /// Per-path statistics.
    pub stats: Vec<PathStats>,
    /// Φ at the checkpoints, `n_paths × n_checkpoints`; only the batch's first path's
    /// (`n_checkpoints`) when the backend binned them on the device (`binned`).
    pub phi: Vec<f32>,
    /// The batch's checkpoint statistics, reduced on the device (None: reduce `phi`).
    pub binned: Option<Vec<CheckpointStats>>,
    /// Φ(T) per path, in `f64` (from the final state; exact for an `f64` engine).
    pub final_phi: Vec<f64>,
}

/// Φ(T) of each `f32` final configuration, summed in `f64` against the `f64` targets.
pub fn final_phi_of(res: &Resolved, final_state: &[f32]) -> Vec<f64> {
    let b = &res.system.targets.b;
    final_state
        .chunks(res.system.n_coords())
        .map(|a| a.iter().zip(b).map(|(&x, &y)| (x as f64 - y).powi(2)).sum())
        .collect()
}

/// The parameters of a run, before the per-dispatch fields are filled in.
pub fn base_params(res: &Resolved) -> EmParams {
    let s = &res.scenario;
    let mut eps = [[0f32; 4]; 2];
    for (k, &e) in res.record.eps.iter().enumerate() {
        // Φ < ε as the f64 comparison of the f32 Φ decides it, as the checkpoints' counts
        // do: ε rounded to the nearest f32 can lie below it (an ε below the smallest f32
        // rounds to 0, and no Φ, 0 included, was ever below it).
        eps[k / 4][k % 4] = crate::stats::f32_below_threshold(e);
    }
    EmParams {
        seed_lo: s.seed as u32,
        seed_hi: (s.seed >> 32) as u32,
        path_offset: 0,
        n_paths: 0,
        step_begin: 0,
        step_count: 0,
        total_steps: res.grid.steps,
        checkpoint_every: res.grid.checkpoint_every,
        n_checkpoints: res.grid.n_checkpoints() as u32,
        schedule: res.system.cooling.code(),
        dt: res.grid.dt as f32,
        sqrt_dt: res.grid.dt.sqrt() as f32,
        n_cells: 1,
        collision_threshold: res.record.collision_threshold as f32,
        paths_per_row: 0,
        scheme: s.scheme.code(),
        eps,
    }
}

/// Paths that keep a large GPU busy in one dispatch: at least 8 warps of 32 on each of
/// ~500 warp schedulers of a datacenter GPU is ~1.3e5 invocations (wgpu reports no
/// scheduler count, so this is a floor, not a measurement).
pub const FULL_DEVICE_PATHS: u32 = 1 << 18;

/// The cell parameters of `res`: its cooling constants in `f32`.
pub fn cell_params(res: &Resolved) -> CellParams {
    CellParams { c1: res.system.cooling.c1 as f32, c2: res.system.cooling.c2 as f32, pad: [0; 2] }
}
