// Euler–Maruyama for small formations: one invocation per path, the configuration in
// private memory, many steps per dispatch. Mirrors src/cpu/em_small.rs.
// Requires (from the generated header): N_COORDS, DIM, N_EDGES, N_EPS, EDGE_I, EDGE_J,
// TARGET, STEPS_PER_GROUP, GROUP_NORMALS, GROUP_WINDOW, em_edges(): for step gs of a
// noise group edge_update() for each edge with its normal from the noise window, and
// drift_edges(): edge_drift() for each edge, both unrolled with the graph's constants;
// group_normals(): one normal4() per block of the group, stored at constant indices;
// shift_window(); and group_steps(): group_step() for gs = 0 .. STEPS_PER_GROUP - 1.
// (Every call has constant arguments, so that after inlining every index into the
// window is a constant and it stays in registers: no dynamic indexing, no branches.)

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> state: array<f32>;
@group(0) @binding(2) var<storage, read_write> stats: array<PathStats>;
@group(0) @binding(3) var<storage, read_write> phi_ck: array<f32>;
// Each sweep cell's parameters (n_cells of them).
@group(0) @binding(7) var<storage, read> cells: array<Cell>;

fn load_agent(a: ptr<function, array<f32, N_COORDS>>, i: u32) -> vec3<f32> {
    var v = vec3<f32>(0.0);
    for (var k = 0u; k < DIM; k++) {
        v[k] = (*a)[i * DIM + k];
    }
    return v;
}

// Eq. (PSIEQ): phi = sum_i |a_i - b_i|^2.
fn lyapunov_phi(a: ptr<function, array<f32, N_COORDS>>) -> f32 {
    var phi = 0.0;
    for (var c = 0u; c < N_COORDS; c++) {
        let r = (*a)[c] - TARGET[c];
        phi += r * r;
    }
    return phi;
}

// The shortest edge of a configuration.
fn min_edge_length(a: ptr<function, array<f32, N_COORDS>>) -> f32 {
    var m = 3.4e38;
    for (var e = 0u; e < N_EDGES; e++) {
        let d = load_agent(a, EDGE_J[e]) - load_agent(a, EDGE_I[e]);
        m = min(m, sqrt(dot(d, d)));
    }
    return m;
}

// The increment of one edge (i, j) under eq. (SGS): adds -(coef d) to agent i and
// +(coef d) to agent j, with coef = u dt + lambda sqrt(dt) xi, and with the trapezoidal
// drift its drift part (u dt) d into drift; returns |d|. The generated em_edges() calls
// it once per edge with constant arguments, so that every index below is a compile-time
// constant and the configuration stays in registers.
fn edge_update(a: ptr<function, array<f32, N_COORDS>>, inc: ptr<function, array<f32, N_COORDS>>, drift: ptr<function, array<f32, N_COORDS>>, i: u32, j: u32, e: vec3<f32>, xi: f32, sigma_sqrt_dt: f32) -> f32 {
    let d = load_agent(a, j) - load_agent(a, i);
    let len2 = dot(d, d);
    let len = sqrt(len2);
    let u = control_law_u(d, e, len2);
    let coef = edge_coefficient(u, noise_amplitude_lambda(sigma_sqrt_dt, len), params.dt, xi);
    for (var k = 0u; k < DIM; k++) {
        (*inc)[i * DIM + k] -= coef * d[k];
        (*inc)[j * DIM + k] += coef * d[k];
    }
    if (trapezoidal_drift()) {
        let ud = u * params.dt;
        for (var k = 0u; k < DIM; k++) {
            (*drift)[i * DIM + k] -= ud * d[k];
            (*drift)[j * DIM + k] += ud * d[k];
        }
    }
    return len;
}

// The drift part of one edge's increment, (u dt) d: Heun's second drift evaluation,
// called by the generated drift_edges().
fn edge_drift(a: ptr<function, array<f32, N_COORDS>>, out: ptr<function, array<f32, N_COORDS>>, i: u32, j: u32, e: vec3<f32>) {
    let d = load_agent(a, j) - load_agent(a, i);
    let ud = control_law_u(d, e, dot(d, d)) * params.dt;
    for (var k = 0u; k < DIM; k++) {
        (*out)[i * DIM + k] -= ud * d[k];
        (*out)[j * DIM + k] += ud * d[k];
    }
}

// Eq. (SGS): one step of the scheme (Ito Euler–Maruyama, with averaged noise and/or
// Heun's trapezoidal drift), step gs of the noise group in the window zw; returns the
// shortest edge before the step (with the cell's cooling constants).
fn em_step(a: ptr<function, array<f32, N_COORDS>>, zw: ptr<function, array<f32, GROUP_WINDOW>>, gs: u32, step: u32, cell: Cell) -> f32 {
    let t = f32(step) * params.dt;
    let sigma_sqrt_dt = sigma_schedule(params, cell, t) * params.sqrt_dt;
    var inc: array<f32, N_COORDS>;
    var drift: array<f32, N_COORDS>;
    let shortest = em_edges(a, &inc, &drift, zw, gs, sigma_sqrt_dt);
    for (var c = 0u; c < N_COORDS; c++) {
        (*a)[c] += inc[c];
    }
    if (trapezoidal_drift()) {
        // a is the predicted point; inc now takes the drift there.
        for (var c = 0u; c < N_COORDS; c++) {
            inc[c] = 0.0;
        }
        drift_edges(a, &inc);
        for (var c = 0u; c < N_COORDS; c++) {
            (*a)[c] = heun_corrector((*a)[c], inc[c], drift[c]);
        }
    }
    return shortest;
}

// Step gs of the noise group that starts s steps into the dispatch, and its
// bookkeeping. A failed path runs on but keeps the state and statistics of its failure
// (no early exit: the loops stay uniform).
fn group_step(a: ptr<function, array<f32, N_COORDS>>, zw: ptr<function, array<f32, GROUP_WINDOW>>, st: ptr<function, PathStats>, ck: ptr<function, u32>, until_ck: ptr<function, u32>, local: u32, cell: Cell, s: u32, gs: u32) {
    if (s + gs >= params.step_count) {
        return;
    }
    let step = params.step_begin + s + gs;
    var next = *a;
    let shortest = em_step(&next, zw, gs, step, cell);
    let phi = lyapunov_phi(&next);
    if ((*st).failed == 0u) {
        *a = next;
        (*st).min_edge = min((*st).min_edge, shortest);
        if (shortest < params.collision_threshold) {
            (*st).near_collision_steps += 1u;
        }
        (*st).final_step = step + 1u;
        if (!is_finite_f32(phi)) {
            (*st).failed = 1u;
        } else {
            record_hits(params, phi, step + 1u, st);
        }
    }
    *until_ck -= 1u;
    if (*until_ck == 0u) {
        if ((*st).failed == 0u) {
            phi_ck[local * params.n_checkpoints + *ck] = phi;
        }
        *ck += 1u;
        *until_ck = steps_to_checkpoint(params, step + 1u);
    }
}

@compute @workgroup_size(WORKGROUP)
fn em_small(@builtin(global_invocation_id) gid: vec3<u32>) {
    let local = gid.x + gid.y * params.paths_per_row;
    if (local >= params.n_paths * params.n_cells) {
        return;
    }
    var st = stats[local];
    if (st.failed != 0u) {
        return;
    }
    let cell = cells[cell_of(params, local)];
    let path = path_of(params, local);
    let key = vec2<u32>(params.seed_lo, params.seed_hi);
    var a: array<f32, N_COORDS>;
    for (var c = 0u; c < N_COORDS; c++) {
        a[c] = state[local * N_COORDS + c];
    }
    if (params.step_begin == 0u) {
        let phi0 = lyapunov_phi(&a);
        phi_ck[local * params.n_checkpoints] = phi0;
        record_hits(params, phi0, 0u, &st);
    }
    // The next checkpoint, tracked by countdown (an integer division per step is costly).
    var ck = params.step_begin / params.checkpoint_every + 1u;
    var until_ck = steps_to_checkpoint(params, params.step_begin);
    // A dispatch starts on a noise-group boundary (the host's step counts are multiples
    // of NOISE_GROUP_ALIGN), so it runs whole groups (the last one perhaps cut short).
    var zw: array<f32, GROUP_WINDOW>;
    let group0 = params.step_begin / STEPS_PER_GROUP;
    if (averaged_noise()) {
        group_normals(&zw, 1u, key, path, group0);
    }
    for (var s = 0u; s < params.step_count; s += STEPS_PER_GROUP) {
        let group = group0 + s / STEPS_PER_GROUP;
        if (averaged_noise()) {
            // The next group becomes the current one.
            shift_window(&zw);
            group_normals(&zw, 1u, key, path, group + 1u);
        } else {
            group_normals(&zw, 0u, key, path, group);
        }
        group_steps(&a, &zw, &st, &ck, &until_ck, local, cell, s);
    }
    check_ran_every_step(params, &st);
    if (st.failed == 0u && st.final_step == params.total_steps) {
        st.min_edge = min(st.min_edge, min_edge_length(&a));
    }
    for (var c = 0u; c < N_COORDS; c++) {
        state[local * N_COORDS + c] = a[c];
    }
    stats[local] = st;
}
