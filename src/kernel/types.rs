//! `#[repr(C)]` Pod structs shared by the CPU twins and the shaders. Each names its WGSL twin; a test
//! checks the sizes against naga's layout of the shader.

use bytemuck::{Pod, Zeroable};

/// Twin of `Params` in `shaders/em_common.wgsl`: one dispatch's parameters.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct EmParams {
    /// Low half of the seed (Philox key word 0).
    pub seed_lo: u32,
    /// High half of the seed (Philox key word 1).
    pub seed_hi: u32,
    /// Global index of the batch's first path.
    pub path_offset: u32,
    /// Paths of each cell in this batch.
    pub n_paths: u32,
    /// First step of this dispatch.
    pub step_begin: u32,
    /// Steps in this dispatch.
    pub step_count: u32,
    /// Steps of the whole run.
    pub total_steps: u32,
    /// Checkpoint spacing in steps.
    pub checkpoint_every: u32,
    /// Checkpoints per path (steps 0, c, 2c, …).
    pub n_checkpoints: u32,
    /// Schedule code: 0 exp, 1 none, 2 constant, 3 log.
    pub schedule: u32,
    /// Step length.
    pub dt: f32,
    /// √dt.
    pub sqrt_dt: f32,
    /// Sweep cells in this dispatch ([`CellParams`] each): invocation `local` runs path
    /// `path_offset + local mod n_paths` of cell `local / n_paths`.
    pub n_cells: u32,
    /// Near-collision threshold on edge length.
    pub collision_threshold: f32,
    /// Invocations per row of the 2-D dispatch grid.
    pub paths_per_row: u32,
    /// Time-stepping scheme ([`crate::model::Scheme::code`]: bit 0 averaged noise, bit 1
    /// trapezoidal drift).
    pub scheme: u32,
    /// Thresholds ε, each as the `f32` that decides `Φ < ε` exactly ([`crate::stats::f32_below_threshold`]; unused slots are 0).
    pub eps: [[f32; 4]; 2],
}

/// Twin of `Cell` in `shaders/em_common.wgsl`: what differs between the sweep cells that
/// share a dispatch (the cooling schedule's constants; everything else is the same).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct CellParams {
    /// Noise level c1.
    pub c1: f32,
    /// Cooling rate c2.
    pub c2: f32,
    /// Padding to the WGSL struct's 16-byte array stride.
    pub pad: [u32; 2],
}

/// Twin of `PathStats` in `shaders/em_common.wgsl`: what a kernel keeps per path.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct PathStats {
    /// Shortest edge length seen.
    pub min_edge: f32,
    /// 0 while the path runs, 1 when a non-finite value appeared (the path stopped),
    /// [`CUT_SHORT`] when a dispatch ended its steps early without a failure.
    pub failed: u32,
    /// Steps that began with an edge shorter than the collision threshold.
    pub near_collision_steps: u32,
    /// The last step completed.
    pub final_step: u32,
    /// For each ε, the first step with Φ < ε ([`NEVER`]: not yet).
    pub hit_step: [u32; 8],
}

/// "Not reached" in [`PathStats::hit_step`].
pub const NEVER: u32 = u32::MAX;

/// [`PathStats::failed`] of a path that neither failed nor ran every step of a dispatch:
/// the driver ended the kernel's loops early (see `gpu::LLVMPIPE_LOOP_ITERATIONS`). Later
/// dispatches skip it like a failed path, and the host refuses its batch.
pub const CUT_SHORT: u32 = 2;
// Neither 0 (running) nor 1 (non-finite).
const _: () = assert!(CUT_SHORT > 1);

impl PathStats {
    /// The state of a path before its first step.
    pub fn fresh() -> Self {
        PathStats {
            min_edge: f32::MAX,
            failed: 0,
            near_collision_steps: 0,
            final_step: 0,
            hit_step: [NEVER; 8],
        }
    }
}

/// Twin of `PhiloxQuery` in `shaders/philox_words.wgsl`: one counter and key to evaluate.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct PhiloxQuery {
    /// The 128-bit counter.
    pub ctr: [u32; 4],
    /// The 64-bit key.
    pub key: [u32; 2],
    /// Padding to the WGSL struct's 16-byte alignment.
    pub pad: [u32; 2],
}

/// Twin of `BinParams` in `shaders/bin_checkpoints.wgsl`: what the checkpoint-binning
/// kernel needs besides the batch's buffers.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct BinParams {
    /// Paths of each cell in the batch.
    pub n_paths: u32,
    /// Checkpoints per path.
    pub n_checkpoints: u32,
    /// Checkpoint spacing in steps.
    pub checkpoint_every: u32,
    /// Thresholds ε in use.
    pub n_eps: u32,
    /// Paths one workgroup bins (at one checkpoint).
    pub paths_per_group: u32,
    /// Workgroups per checkpoint.
    pub groups_per_checkpoint: u32,
    /// Workgroups per row of the 2-D dispatch grid.
    pub groups_per_row: u32,
    /// Sweep cells in the batch: paths `c·n_paths ..` are cell c's, binned into its own
    /// block of words.
    pub n_cells: u32,
    /// Per ε, the `f32` threshold of `Φ < ε` ([`crate::stats::f32_below_threshold`]).
    pub below: [[f32; 4]; 2],
}
