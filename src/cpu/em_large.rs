//! CPU twin of `shaders/em_large.wgsl`: one path's "workgroup" emulated invocation by
//! invocation, with the same phases per step (edges, then agents over the CSR adjacency
//! and the hubs' segments, then the hubs) and the same tree reduction of Φ and of the
//! shortest edge.

// Indexed loops and long argument lists on purpose: they mirror the WGSL line for line.
#![allow(clippy::needless_range_loop, clippy::too_many_arguments)]

use super::em_common::*;
use crate::kernel::{
    CellParams, EmParams, LargeShape, PathStats, HUB_SEGMENT, LARGE_WORKGROUP, NEVER,
};

const WORKGROUP: usize = LARGE_WORKGROUP as usize;

fn load_agent(sh: &LargeShape, a: &[f32], i: u32) -> [f32; 3] {
    let mut v = [0f32; 3];
    for (k, vk) in v.iter_mut().enumerate().take(sh.dim) {
        *vk = a[i as usize * sh.dim + k];
    }
    v
}

fn target_edge(sh: &LargeShape, e: usize) -> [f32; 3] {
    let base = sh.n_agents * sh.dim;
    let mut v = [0f32; 3];
    for (k, vk) in v.iter_mut().enumerate().take(sh.dim) {
        *vk = sh.targets[base + e * sh.dim + k];
    }
    v
}

/// Phase 1 of eq. (SGS) for invocation `lid`: the increments of its edge blocks; returns
/// the shortest of its edges before the step (with the cell's cooling constants).
pub fn edge_phase(
    sh: &LargeShape,
    params: &EmParams,
    a: &[f32],
    edge_inc: &mut [f32],
    lid: usize,
    key: u64,
    path: u32,
    step: u32,
    cell: &CellParams,
) -> f32 {
    let [ei, ej, _, _] = sh.offsets();
    let t = step as f32 * params.dt;
    let sigma_sqrt_dt = sigma_schedule(params, cell, t) * params.sqrt_dt;
    let mut shortest = 3.4e38f32;
    let n_blocks = sh.n_edges.div_ceil(4);
    let mut b = lid;
    while b < n_blocks {
        let z = noise4(params, key, path, step, 4 * b as u32, sh.n_edges);
        for (q, &zq) in z.iter().enumerate() {
            let e = 4 * b + q;
            if e < sh.n_edges {
                let d =
                    sub(load_agent(sh, a, sh.graph[ej + e]), load_agent(sh, a, sh.graph[ei + e]));
                let len2 = dot(d, d);
                let len = len2.sqrt();
                shortest = shortest.min(len);
                let u = control_law_u(d, target_edge(sh, e), len2);
                let coef =
                    edge_coefficient(u, noise_amplitude_lambda(sigma_sqrt_dt, len), params.dt, zq);
                for k in 0..sh.dim {
                    edge_inc[e * sh.dim + k] = coef * d[k];
                }
                if trapezoidal_drift(params) {
                    let ud = u * params.dt;
                    for k in 0..sh.dim {
                        edge_inc[(sh.n_edges + e) * sh.dim + k] = ud * d[k];
                    }
                }
            }
        }
        b += WORKGROUP;
    }
    shortest
}

/// The signed sum of slot `slot`'s edge vectors over CSR slots `begin..end` of agent `i`.
fn csr_sum(
    sh: &LargeShape,
    edge_inc: &[f32],
    slot: usize,
    i: usize,
    begin: u32,
    end: u32,
) -> [f32; 3] {
    let [ei, _, _, ce] = sh.offsets();
    let mut sum = [0f32; 3];
    for s in begin..end {
        let e = sh.graph[ce + s as usize] as usize;
        // a_i moves by −(coef d), a_j by +(coef d).
        let sign = if sh.graph[ei + e] as usize == i { -1.0 } else { 1.0 };
        for (k, sk) in sum.iter_mut().enumerate().take(sh.dim) {
            *sk += sign * edge_inc[(slot * sh.n_edges + e) * sh.dim + k];
        }
    }
    sum
}

/// Where hub segment `g`'s partial sum of slot `slot` starts in a path's scratch.
fn partial_at(sh: &LargeShape, slot: usize, g: usize) -> usize {
    (2 * sh.n_edges + slot * sh.n_segments + g) * sh.dim
}

/// The partial sums of slot A (and with `both` of slot B) over invocation `lid`'s hub
/// segments, into the segments' scratch.
fn segment_phase(sh: &LargeShape, edge_inc: &mut [f32], lid: usize, both: bool) {
    let [_, _, sa, sb] = sh.hub_offsets();
    let co = sh.offsets()[2];
    let mut g = lid;
    while g < sh.n_segments {
        let i = sh.graph[sa + g] as usize;
        let begin = sh.graph[sb + g];
        let end = (begin + HUB_SEGMENT as u32).min(sh.graph[co + i + 1]);
        for slot in 0..if both { 2 } else { 1 } {
            let sum = csr_sum(sh, edge_inc, slot, i, begin, end);
            let at = partial_at(sh, slot, g);
            edge_inc[at..at + sh.dim].copy_from_slice(&sum[..sh.dim]);
        }
        g += WORKGROUP;
    }
}

/// Slot `slot`'s partial sums of hub `h`'s segments, in order.
fn hub_sum(sh: &LargeShape, edge_inc: &[f32], slot: usize, h: usize) -> [f32; 3] {
    let hs = sh.hub_offsets()[1];
    let (first, end) = (sh.graph[hs + h] as usize, sh.graph[hs + h + 1] as usize);
    let mut sum = [0f32; 3];
    let at = partial_at(sh, slot, first);
    sum[..sh.dim].copy_from_slice(&edge_inc[at..at + sh.dim]);
    for g in first + 1..end {
        let at = partial_at(sh, slot, g);
        for k in 0..sh.dim {
            sum[k] += edge_inc[at + k];
        }
    }
    sum
}

/// Phase 2 for invocation `lid`: its agents add their edges' increments (a hub's are
/// left to [`hub_phase`]; the hub segments it owns are summed instead); returns their
/// share of eq. (PSIEQ).
pub fn agent_phase(sh: &LargeShape, a: &mut [f32], edge_inc: &mut [f32], lid: usize) -> f32 {
    let co = sh.offsets()[2];
    let mut phi = 0f32;
    let mut i = lid;
    while i < sh.n_agents {
        if sh.is_hub(i) {
            i += WORKGROUP;
            continue;
        }
        let sum = csr_sum(sh, edge_inc, 0, i, sh.graph[co + i], sh.graph[co + i + 1]);
        phi = move_agent(sh, a, i, sum, [0f32; 3], false, phi);
        i += WORKGROUP;
    }
    segment_phase(sh, edge_inc, lid, false);
    phi
}

/// Agent `i`'s new position written: its summed increment `sum` added, or with
/// `corrector` Heun's corrector of its summed drifts (`sum` at the predicted point, `at_x`
/// at the start); returns `phi` plus its share of eq. (PSIEQ).
fn move_agent(
    sh: &LargeShape,
    a: &mut [f32],
    i: usize,
    sum: [f32; 3],
    at_x: [f32; 3],
    corrector: bool,
    phi: f32,
) -> f32 {
    let mut total = phi;
    for k in 0..sh.dim {
        let ak = a[i * sh.dim + k];
        let x = if corrector { heun_corrector(ak, sum[k], at_x[k]) } else { ak + sum[k] };
        a[i * sh.dim + k] = x;
        let r = x - sh.targets[i * sh.dim + k];
        total += r * r;
    }
    total
}

/// Phase 3 (formations with hubs) for invocation `lid`: its hubs add their segments'
/// partial sums (with `corrector`, Heun's corrector of both slots'); returns their share
/// of eq. (PSIEQ).
pub fn hub_phase(
    sh: &LargeShape,
    a: &mut [f32],
    edge_inc: &[f32],
    lid: usize,
    corrector: bool,
) -> f32 {
    let ha = sh.hub_offsets()[0];
    let mut phi = 0f32;
    let mut h = lid;
    while h < sh.n_hubs {
        let at_x = if corrector { hub_sum(sh, edge_inc, 1, h) } else { [0f32; 3] };
        phi = move_agent(
            sh,
            a,
            sh.graph[ha + h] as usize,
            hub_sum(sh, edge_inc, 0, h),
            at_x,
            corrector,
            phi,
        );
        h += WORKGROUP;
    }
    phi
}

/// Heun's second drift evaluation for invocation `lid`: slot A of each of its edges
/// becomes the edge's drift part (u dt) d at the predicted point.
pub fn drift_phase(
    sh: &LargeShape,
    params: &EmParams,
    a: &[f32],
    edge_inc: &mut [f32],
    lid: usize,
) {
    let [ei, ej, _, _] = sh.offsets();
    let mut e = lid;
    while e < sh.n_edges {
        let d = sub(load_agent(sh, a, sh.graph[ej + e]), load_agent(sh, a, sh.graph[ei + e]));
        let ud = control_law_u(d, target_edge(sh, e), dot(d, d)) * params.dt;
        for k in 0..sh.dim {
            edge_inc[e * sh.dim + k] = ud * d[k];
        }
        e += WORKGROUP;
    }
}

/// Heun's corrector for invocation `lid`'s agents: the predicted point plus half the
/// change of the summed drift (slot A at the predicted point, slot B at the start);
/// returns their share of eq. (PSIEQ).
pub fn corrector_phase(sh: &LargeShape, a: &mut [f32], edge_inc: &mut [f32], lid: usize) -> f32 {
    let [ei, _, co, ce] = sh.offsets();
    let mut phi = 0f32;
    let mut i = lid;
    while i < sh.n_agents {
        if sh.is_hub(i) {
            i += WORKGROUP;
            continue;
        }
        // Both slots in one loop (as csr_sum sums each).
        let mut at_xbar = [0f32; 3];
        let mut at_x = [0f32; 3];
        for s in sh.graph[co + i]..sh.graph[co + i + 1] {
            let e = sh.graph[ce + s as usize] as usize;
            let sign = if sh.graph[ei + e] as usize == i { -1.0 } else { 1.0 };
            for k in 0..sh.dim {
                at_xbar[k] += sign * edge_inc[e * sh.dim + k];
                at_x[k] += sign * edge_inc[(sh.n_edges + e) * sh.dim + k];
            }
        }
        phi = move_agent(sh, a, i, at_xbar, at_x, true, phi);
        i += WORKGROUP;
    }
    segment_phase(sh, edge_inc, lid, true);
    phi
}

/// Invocation `lid`'s share of Φ and its shortest edge, without stepping.
pub fn initial_phase(sh: &LargeShape, a: &[f32], lid: usize) -> (f32, f32) {
    let [ei, ej, _, _] = sh.offsets();
    let mut phi = 0f32;
    let mut c = lid;
    while c < sh.n_agents * sh.dim {
        let r = a[c] - sh.targets[c];
        phi += r * r;
        c += WORKGROUP;
    }
    let mut shortest = 3.4e38f32;
    let mut e = lid;
    while e < sh.n_edges {
        let d = sub(load_agent(sh, a, sh.graph[ej + e]), load_agent(sh, a, sh.graph[ei + e]));
        shortest = shortest.min(dot(d, d).sqrt());
        e += WORKGROUP;
    }
    (phi, shortest)
}

/// The shader's tree reduction: sums `red_phi` and takes the minimum of `red_min` into slot 0.
pub fn reduce_workgroup(red_phi: &mut [f32; WORKGROUP], red_min: &mut [f32; WORKGROUP]) {
    let mut width = WORKGROUP / 2;
    while width > 0 {
        for lid in 0..width {
            red_phi[lid] += red_phi[lid + width];
            red_min[lid] = red_min[lid].min(red_min[lid + width]);
        }
        width /= 2;
    }
}

/// The kernel's entry point for one invocation (`local` within the batch, a path of one
/// of `cells`); `edge_inc` holds the shader's scratch of one path
/// ([`LargeShape::scratch_per_path`]).
pub fn em_large(
    sh: &LargeShape,
    params: &EmParams,
    cells: &[CellParams],
    local: usize,
    state: &mut [f32],
    st: &mut PathStats,
    phi_ck: &mut [f32],
    edge_inc: &mut [f32],
) {
    if st.failed != 0 {
        return;
    }
    let cell = &cells[cell_of(params, local as u32) as usize];
    let path = path_of(params, local as u32);
    let key = ((params.seed_hi as u64) << 32) | params.seed_lo as u64;
    let nc = sh.n_agents * sh.dim;
    let a = &mut state[local * nc..(local + 1) * nc];
    let n_ck = params.n_checkpoints as usize;
    let mut red_phi = [0f32; WORKGROUP];
    let mut red_min = [0f32; WORKGROUP];
    if params.step_begin == 0 {
        for lid in 0..WORKGROUP {
            (red_phi[lid], red_min[lid]) = initial_phase(sh, a, lid);
        }
        reduce_workgroup(&mut red_phi, &mut red_min);
        phi_ck[local * n_ck] = red_phi[0];
        record_hits(params, sh.n_eps, red_phi[0], 0, st);
    }
    for s in 0..params.step_count {
        let step = params.step_begin + s;
        for lid in 0..WORKGROUP {
            red_min[lid] = edge_phase(sh, params, a, edge_inc, lid, key, path, step, cell);
        }
        for lid in 0..WORKGROUP {
            red_phi[lid] = agent_phase(sh, a, edge_inc, lid);
        }
        if sh.n_hubs > 0 {
            for lid in 0..WORKGROUP {
                red_phi[lid] += hub_phase(sh, a, edge_inc, lid, false);
            }
        }
        if trapezoidal_drift(params) {
            for lid in 0..WORKGROUP {
                drift_phase(sh, params, a, edge_inc, lid);
            }
            for lid in 0..WORKGROUP {
                red_phi[lid] = corrector_phase(sh, a, edge_inc, lid);
            }
            if sh.n_hubs > 0 {
                for lid in 0..WORKGROUP {
                    red_phi[lid] += hub_phase(sh, a, edge_inc, lid, true);
                }
            }
        }
        reduce_workgroup(&mut red_phi, &mut red_min);
        let total = red_phi[0];
        st.min_edge = st.min_edge.min(red_min[0]);
        if red_min[0] < params.collision_threshold {
            st.near_collision_steps += 1;
        }
        st.final_step = step + 1;
        if !is_finite_f32(total) {
            st.failed = 1;
            break;
        }
        record_hits(params, sh.n_eps, total, step + 1, st);
        let k = checkpoint_at(params, step + 1);
        if k != NEVER {
            phi_ck[local * n_ck + k as usize] = total;
        }
    }
    check_ran_every_step(params, st);
    if st.failed == 0 && params.step_begin + params.step_count == params.total_steps {
        for lid in 0..WORKGROUP {
            (red_phi[lid], red_min[lid]) = initial_phase(sh, a, lid);
        }
        reduce_workgroup(&mut red_phi, &mut red_min);
        st.min_edge = st.min_edge.min(red_min[0]);
    }
}
