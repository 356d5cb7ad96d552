//! CPU twin of `shaders/em_small.wgsl`: one path at a time, the configuration in a local
//! array, in `f32` with the same operations in the same order. The shader's generated
//! `em_edges()` is the loop in [`em_edges`] unrolled with the graph's constants.

// Indexed loops and long argument lists on purpose: they mirror the WGSL line for line.
#![allow(clippy::needless_range_loop, clippy::too_many_arguments)]

use super::em_common::*;
use crate::kernel::{CellParams, EmParams, PathStats, SmallShape, SMALL_MAX_EDGES};
use crate::rng;

/// The most normals one noise group of a small formation holds (E·G ≤ 4E).
const GROUP_NORMALS_MAX: usize = 4 * SMALL_MAX_EDGES;

/// Agent `i` of a configuration as a 3-vector.
#[inline]
pub fn load_agent(sh: &SmallShape, a: &[f32], i: u32) -> [f32; 3] {
    let mut v = [0f32; 3];
    for (k, vk) in v.iter_mut().enumerate().take(sh.dim) {
        *vk = a[i as usize * sh.dim + k];
    }
    v
}

/// Eq. (PSIEQ): Φ = Σ_i |a_i − b_i|².
#[inline]
pub fn lyapunov_phi(sh: &SmallShape, a: &[f32]) -> f32 {
    let mut phi = 0.0f32;
    for c in 0..sh.n_coords {
        let r = a[c] - sh.target[c];
        phi += r * r;
    }
    phi
}

/// The shortest edge of a configuration.
pub fn min_edge_length(sh: &SmallShape, a: &[f32]) -> f32 {
    let mut m = 3.4e38f32;
    for &(i, j) in &sh.edges {
        let d = sub(load_agent(sh, a, j), load_agent(sh, a, i));
        m = m.min(dot(d, d).sqrt());
    }
    m
}

/// The increment of one edge (i, j) under eq. (SGS): −(coef d) to agent i and +(coef d)
/// to agent j, coef = u dt + λ√dt ξ; with the trapezoidal drift also its drift part
/// (u dt) d into `drift`. Returns |d|.
#[inline]
pub fn edge_update(
    sh: &SmallShape,
    params: &EmParams,
    a: &[f32],
    inc: &mut [f32],
    drift: &mut [f32],
    i: u32,
    j: u32,
    e: [f32; 3],
    xi: f32,
    sigma_sqrt_dt: f32,
) -> f32 {
    let d = sub(load_agent(sh, a, j), load_agent(sh, a, i));
    let len2 = dot(d, d);
    let len = len2.sqrt();
    let u = control_law_u(d, e, len2);
    let coef = edge_coefficient(u, noise_amplitude_lambda(sigma_sqrt_dt, len), params.dt, xi);
    for k in 0..sh.dim {
        inc[i as usize * sh.dim + k] -= coef * d[k];
        inc[j as usize * sh.dim + k] += coef * d[k];
    }
    if trapezoidal_drift(params) {
        let ud = u * params.dt;
        for k in 0..sh.dim {
            drift[i as usize * sh.dim + k] -= ud * d[k];
            drift[j as usize * sh.dim + k] += ud * d[k];
        }
    }
    len
}

/// The drift part of one edge's increment, (u dt) d (−to agent i, + to agent j): Heun's
/// second drift evaluation.
#[inline]
pub fn edge_drift(
    sh: &SmallShape,
    params: &EmParams,
    a: &[f32],
    out: &mut [f32],
    i: u32,
    j: u32,
    e: [f32; 3],
) {
    let d = sub(load_agent(sh, a, j), load_agent(sh, a, i));
    let ud = control_law_u(d, e, dot(d, d)) * params.dt;
    for k in 0..sh.dim {
        out[i as usize * sh.dim + k] -= ud * d[k];
        out[j as usize * sh.dim + k] += ud * d[k];
    }
}

/// Every edge's increment at step `gs` of the noise group in the window `zw`; returns
/// the shortest edge.
#[inline]
pub fn em_edges(
    sh: &SmallShape,
    params: &EmParams,
    a: &[f32],
    inc: &mut [f32],
    drift: &mut [f32],
    zw: &[f32],
    gs: u32,
    sigma_sqrt_dt: f32,
) -> f32 {
    let n = sh.edges.len();
    let k = gs as usize * n;
    let mut shortest = 3.4e38f32;
    for (e, &(i, j)) in sh.edges.iter().enumerate() {
        // This step's normal and the next step's (in the next group after the last step).
        let xi = scheme_normal(params, zw[k + e], zw[k + n + e]);
        shortest = shortest.min(edge_update(
            sh,
            params,
            a,
            inc,
            drift,
            i,
            j,
            sh.target_edge[e],
            xi,
            sigma_sqrt_dt,
        ));
    }
    shortest
}

/// Every edge's drift part at `a` (Heun's corrector).
#[inline]
pub fn drift_edges(sh: &SmallShape, params: &EmParams, a: &[f32], out: &mut [f32]) {
    for (e, &(i, j)) in sh.edges.iter().enumerate() {
        edge_drift(sh, params, a, out, i, j, sh.target_edge[e]);
    }
}

/// The noise window: the normals of the current noise group (in the order the steps
/// consume them), then with averaged noise those of the next group. Fills half `half`
/// (0 or 1) with noise group `group`'s normals.
#[inline]
pub fn group_normals(zw: &mut [f32], half: usize, key: u64, path: u32, group: u32) {
    let per_group = zw.len() / 2;
    rng::group_normals(key, path, group, &mut zw[half * per_group..(half + 1) * per_group]);
}

/// Eq. (SGS): one step of the scheme (Itô Euler–Maruyama, with averaged noise and/or
/// Heun's trapezoidal drift), step `gs` of the noise group in the window `zw`; returns
/// the shortest edge before the step (with the cell's cooling constants).
#[inline]
pub fn em_step(
    sh: &SmallShape,
    params: &EmParams,
    a: &mut [f32],
    inc: &mut [f32],
    drift: &mut [f32],
    zw: &[f32],
    gs: u32,
    step: u32,
    cell: &CellParams,
) -> f32 {
    let t = step as f32 * params.dt;
    let sigma_sqrt_dt = sigma_schedule(params, cell, t) * params.sqrt_dt;
    inc.iter_mut().for_each(|v| *v = 0.0);
    drift.iter_mut().for_each(|v| *v = 0.0);
    let shortest = em_edges(sh, params, a, inc, drift, zw, gs, sigma_sqrt_dt);
    for c in 0..sh.n_coords {
        a[c] += inc[c];
    }
    if trapezoidal_drift(params) {
        // `a` is the predicted point x̄; `inc` now takes the drift there.
        inc.iter_mut().for_each(|v| *v = 0.0);
        drift_edges(sh, params, a, inc);
        for c in 0..sh.n_coords {
            a[c] = heun_corrector(a[c], inc[c], drift[c]);
        }
    }
    shortest
}

/// The shader's per-path bookkeeping variables, which its `group_step()` takes by pointer.
pub struct Bookkeeping<'a> {
    /// The path's statistics.
    pub st: &'a mut PathStats,
    /// The next checkpoint's index.
    pub ck: u32,
    /// Steps until that checkpoint.
    pub until_ck: u32,
    /// The batch's Φ checkpoints.
    pub phi_ck: &'a mut [f32],
    /// The path within the batch.
    pub local: usize,
}

/// The window's next group becomes the current one (also for the lane kernel's window
/// of lane vectors).
#[inline]
pub fn shift_window<Z: Copy>(zw: &mut [Z]) {
    let per_group = zw.len() / 2;
    zw.copy_within(per_group.., 0);
}

/// Step `gs` of the noise group that starts `s` steps into the chunk, and its
/// bookkeeping. A failed path runs on but keeps the state and statistics of its failure
/// (no early exit, as in the shader).
#[inline]
pub fn group_step(
    sh: &SmallShape,
    params: &EmParams,
    a: &mut [f32],
    inc: &mut [f32],
    drift: &mut [f32],
    zw: &[f32],
    bk: &mut Bookkeeping<'_>,
    cell: &CellParams,
    s: u32,
    gs: u32,
) {
    if s + gs >= params.step_count {
        return;
    }
    let step = params.step_begin + s + gs;
    let mut next = [0f32; 96];
    let next = &mut next[..sh.n_coords];
    next.copy_from_slice(a);
    let shortest = em_step(sh, params, next, inc, drift, zw, gs, step, cell);
    let phi = lyapunov_phi(sh, next);
    let st = &mut *bk.st;
    if st.failed == 0 {
        a.copy_from_slice(next);
        st.min_edge = st.min_edge.min(shortest);
        if shortest < params.collision_threshold {
            st.near_collision_steps += 1;
        }
        st.final_step = step + 1;
        if !is_finite_f32(phi) {
            st.failed = 1;
        } else {
            record_hits(params, sh.n_eps, phi, step + 1, st);
        }
    }
    bk.until_ck -= 1;
    if bk.until_ck == 0 {
        if st.failed == 0 {
            bk.phi_ck[bk.local * params.n_checkpoints as usize + bk.ck as usize] = phi;
        }
        bk.ck += 1;
        bk.until_ck = steps_to_checkpoint(params, step + 1);
    }
}

/// Every step of a noise group ([`group_step`] for gs = 0 .. G − 1; the shader's is
/// generated unrolled).
#[inline]
pub fn group_steps(
    sh: &SmallShape,
    params: &EmParams,
    a: &mut [f32],
    inc: &mut [f32],
    drift: &mut [f32],
    zw: &[f32],
    bk: &mut Bookkeeping<'_>,
    cell: &CellParams,
    s: u32,
) {
    for gs in 0..rng::noise_group_steps(sh.edges.len()) {
        group_step(sh, params, a, inc, drift, zw, bk, cell, s, gs);
    }
}

/// The kernel's entry point for one invocation (`local` within the batch, a path of one
/// of `cells`): advances `state[local]` by `params.step_count` steps, updating
/// `stats[local]` and `phi_ck`.
pub fn em_small(
    sh: &SmallShape,
    params: &EmParams,
    cells: &[CellParams],
    local: usize,
    state: &mut [f32],
    st: &mut PathStats,
    phi_ck: &mut [f32],
) {
    if st.failed != 0 {
        return;
    }
    let cell = &cells[cell_of(params, local as u32) as usize];
    let path = path_of(params, local as u32);
    let key = ((params.seed_hi as u64) << 32) | params.seed_lo as u64;
    let nc = sh.n_coords;
    let a = &mut state[local * nc..(local + 1) * nc];
    let mut inc = [0f32; 96];
    let inc = &mut inc[..nc];
    let mut drift = [0f32; 96];
    let drift = &mut drift[..nc];
    let n_ck = params.n_checkpoints as usize;
    if params.step_begin == 0 {
        let phi0 = lyapunov_phi(sh, a);
        phi_ck[local * n_ck] = phi0;
        record_hits(params, sh.n_eps, phi0, 0, st);
    }
    let ck = params.step_begin / params.checkpoint_every + 1;
    let until_ck = steps_to_checkpoint(params, params.step_begin);
    // A chunk starts on a noise-group boundary, so it runs whole groups (the last one
    // perhaps cut short).
    let steps_per_group = rng::noise_group_steps(sh.edges.len());
    debug_assert_eq!(
        params.step_begin % steps_per_group,
        0,
        "a chunk must start on a noise-group boundary"
    );
    let per_group = (4 * rng::noise_group_blocks(sh.edges.len()) as usize).max(4);
    let mut zw = [0f32; 2 * GROUP_NORMALS_MAX];
    let zw = &mut zw[..2 * per_group];
    let group0 = params.step_begin / steps_per_group;
    if averaged_noise(params) {
        group_normals(zw, 1, key, path, group0);
    }
    let mut bk = Bookkeeping { st, ck, until_ck, phi_ck, local };
    for s in (0..params.step_count).step_by(steps_per_group as usize) {
        let group = group0 + s / steps_per_group;
        if averaged_noise(params) {
            // The next group becomes the current one.
            shift_window(zw);
            group_normals(zw, 1, key, path, group + 1);
        } else {
            group_normals(zw, 0, key, path, group);
        }
        group_steps(sh, params, a, inc, drift, zw, &mut bk, cell, s);
    }
    let st = bk.st;
    check_ran_every_step(params, st);
    if st.failed == 0 && st.final_step == params.total_steps {
        st.min_edge = st.min_edge.min(min_edge_length(sh, a));
    }
}
