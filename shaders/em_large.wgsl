// Euler–Maruyama for large formations: one workgroup per path, the configuration in a
// storage buffer. Each step runs in two phases split by a barrier: per edge (in blocks
// of four, one or two Philox calls each) the increment (u dt + lambda sqrt(dt) xi) d is written
// once; then per agent the increments of its edges are summed over the CSR adjacency.
// Both ends read the same edge value, so the centroid stays put without atomics.
// A hub (an agent of degree above HUB_SEGMENT) is not summed by one invocation: in the
// agent phase its edges are summed in segments of HUB_SEGMENT by all invocations, and
// after one more barrier the hub's owner adds the segments' partial sums (hub_phase), so
// that a star's centre costs about D / WORKGROUP of each instead of D.
// Mirrors src/cpu/em_large.rs.
// Requires (from the generated header): N_AGENTS, DIM, N_COORDS, N_EDGES, N_BLOCKS,
// N_EPS, WORKGROUP, N_HUBS, N_SEGMENTS, HUB_SEGMENT, and the offsets of the graph and
// target buffers.

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> state: array<f32>;
@group(0) @binding(2) var<storage, read_write> stats: array<PathStats>;
@group(0) @binding(3) var<storage, read_write> phi_ck: array<f32>;
// edge_i[E], edge_j[E], csr_offsets[N + 1], csr_edges[2E] (edge id), hub_agent[H],
// hub_segments[H + 1] (first segment of each hub), segment_agent[S], segment_begin[S]
// (first CSR slot of each segment).
@group(0) @binding(4) var<storage, read> graph: array<u32>;
// targets b[N * DIM], then target edge vectors b_j - b_i [E * DIM].
@group(0) @binding(5) var<storage, read> targets: array<f32>;
// Per path two slots of [E * DIM]: A, the increment vector of each edge in the current
// step (with the trapezoidal drift, in the corrector phase its drift at the predicted
// point); B, the drift part of each edge's increment (trapezoidal drift only); then two
// slots of [S * DIM]: each hub segment's partial sums of slot A and of slot B.
@group(0) @binding(6) var<storage, read_write> edge_inc: array<f32>;
// Each sweep cell's parameters (n_cells of them).
@group(0) @binding(7) var<storage, read> cells: array<Cell>;

var<workgroup> red_phi: array<f32, WORKGROUP>;
var<workgroup> red_min: array<f32, WORKGROUP>;
var<workgroup> wg_failed: u32;

fn load_agent(base: u32, i: u32) -> vec3<f32> {
    var v = vec3<f32>(0.0);
    for (var k = 0u; k < DIM; k++) {
        v[k] = state[base + i * DIM + k];
    }
    return v;
}

fn target_edge(e: u32) -> vec3<f32> {
    var v = vec3<f32>(0.0);
    for (var k = 0u; k < DIM; k++) {
        v[k] = targets[TARGET_EDGE_OFFSET + e * DIM + k];
    }
    return v;
}

// Phase 1 of eq. (SGS): the increments of the edges this invocation owns; returns the
// shortest of those edges before the step (with the cell's cooling constants).
fn edge_phase(base: u32, inc_base: u32, lid: u32, key: vec2<u32>, path: u32, step: u32, cell: Cell) -> f32 {
    let t = f32(step) * params.dt;
    let sigma_sqrt_dt = sigma_schedule(params, cell, t) * params.sqrt_dt;
    var shortest = 3.4e38;
    for (var b = lid; b < N_BLOCKS; b += WORKGROUP) {
        let z = noise4(key, path, step, 4u * b);
        for (var q = 0u; q < 4u; q++) {
            let e = 4u * b + q;
            if (e < N_EDGES) {
                let d = load_agent(base, graph[EDGE_J_OFFSET + e]) - load_agent(base, graph[EDGE_I_OFFSET + e]);
                let len2 = dot(d, d);
                let len = sqrt(len2);
                shortest = min(shortest, len);
                let u = control_law_u(d, target_edge(e), len2);
                let coef = edge_coefficient(u, noise_amplitude_lambda(sigma_sqrt_dt, len), params.dt, z[q]);
                for (var k = 0u; k < DIM; k++) {
                    edge_inc[inc_base + e * DIM + k] = coef * d[k];
                }
                if (trapezoidal_drift()) {
                    let ud = u * params.dt;
                    for (var k = 0u; k < DIM; k++) {
                        edge_inc[inc_base + N_EDGES * DIM + e * DIM + k] = ud * d[k];
                    }
                }
            }
        }
    }
    return shortest;
}

fn is_hub(i: u32) -> bool {
    return N_HUBS > 0u && graph[CSR_OFFSETS_OFFSET + i + 1u] - graph[CSR_OFFSETS_OFFSET + i] > HUB_SEGMENT;
}

// The signed sum of slot `slot`'s edge vectors over CSR slots [begin, end) of agent i.
fn csr_sum(inc_base: u32, slot: u32, i: u32, begin: u32, end: u32) -> vec3<f32> {
    var sum = vec3<f32>(0.0);
    for (var s = begin; s < end; s++) {
        let e = graph[CSR_EDGES_OFFSET + s];
        var inc = vec3<f32>(0.0);
        for (var k = 0u; k < DIM; k++) {
            inc[k] = edge_inc[inc_base + slot * N_EDGES * DIM + e * DIM + k];
        }
        // a_i moves by -(coef d), a_j by +(coef d).
        if (graph[EDGE_I_OFFSET + e] == i) {
            sum -= inc;
        } else {
            sum += inc;
        }
    }
    return sum;
}

// Where hub segment g's partial sum of slot `slot` starts in a path's scratch.
fn partial_at(slot: u32, g: u32) -> u32 {
    return (2u * N_EDGES + slot * N_SEGMENTS + g) * DIM;
}

// The partial sums of slot A (and with `both` of slot B) over the hub segments this
// invocation owns, into the segments' scratch.
fn segment_phase(inc_base: u32, lid: u32, both: bool) {
    for (var g = lid; g < N_SEGMENTS; g += WORKGROUP) {
        let i = graph[SEGMENT_AGENT_OFFSET + g];
        let begin = graph[SEGMENT_BEGIN_OFFSET + g];
        let end = min(begin + HUB_SEGMENT, graph[CSR_OFFSETS_OFFSET + i + 1u]);
        for (var slot = 0u; slot < select(1u, 2u, both); slot++) {
            let sum = csr_sum(inc_base, slot, i, begin, end);
            for (var k = 0u; k < DIM; k++) {
                edge_inc[inc_base + partial_at(slot, g) + k] = sum[k];
            }
        }
    }
}

// Slot `slot`'s partial sums of hub h's segments, in order.
fn hub_sum(inc_base: u32, slot: u32, h: u32) -> vec3<f32> {
    let first = graph[HUB_SEGMENTS_OFFSET + h];
    var sum = vec3<f32>(0.0);
    for (var k = 0u; k < DIM; k++) {
        sum[k] = edge_inc[inc_base + partial_at(slot, first) + k];
    }
    for (var g = first + 1u; g < graph[HUB_SEGMENTS_OFFSET + h + 1u]; g++) {
        for (var k = 0u; k < DIM; k++) {
            sum[k] += edge_inc[inc_base + partial_at(slot, g) + k];
        }
    }
    return sum;
}

// Phase 2: each agent this invocation owns adds its edges' increments (a hub's are left
// to hub_phase; the hub segments it owns are summed instead); returns the agents' share
// of eq. (PSIEQ).
fn agent_phase(base: u32, inc_base: u32, lid: u32) -> f32 {
    var phi = 0.0;
    for (var i = lid; i < N_AGENTS; i += WORKGROUP) {
        if (is_hub(i)) {
            continue;
        }
        let sum = csr_sum(inc_base, 0u, i, graph[CSR_OFFSETS_OFFSET + i], graph[CSR_OFFSETS_OFFSET + i + 1u]);
        phi = move_agent(base, i, sum, vec3<f32>(0.0), false, phi);
    }
    segment_phase(inc_base, lid, false);
    return phi;
}

// Agent i's new position written: its summed increment `sum` added, or with `corrector`
// Heun's corrector of its summed drifts (`sum` at the predicted point, `at_x` at the
// start); returns `phi` plus its share of eq. (PSIEQ).
fn move_agent(base: u32, i: u32, sum: vec3<f32>, at_x: vec3<f32>, corrector: bool, phi: f32) -> f32 {
    var total = phi;
    for (var k = 0u; k < DIM; k++) {
        let a = state[base + i * DIM + k];
        let x = select(a + sum[k], heun_corrector(a, sum[k], at_x[k]), corrector);
        state[base + i * DIM + k] = x;
        let r = x - targets[TARGET_OFFSET + i * DIM + k];
        total += r * r;
    }
    return total;
}

// Phase 3 (formations with hubs): each hub this invocation owns adds its segments'
// partial sums (with `corrector`, Heun's corrector of both slots'); returns the hubs'
// share of eq. (PSIEQ).
fn hub_phase(base: u32, inc_base: u32, lid: u32, corrector: bool) -> f32 {
    var phi = 0.0;
    for (var h = lid; h < N_HUBS; h += WORKGROUP) {
        var at_x = vec3<f32>(0.0);
        if (corrector) {
            at_x = hub_sum(inc_base, 1u, h);
        }
        phi = move_agent(base, graph[HUB_AGENT_OFFSET + h], hub_sum(inc_base, 0u, h), at_x, corrector, phi);
    }
    return phi;
}

// Heun's second drift evaluation, at the predicted point: slot A of each edge this
// invocation owns becomes its drift part (u dt) d there.
fn drift_phase(base: u32, inc_base: u32, lid: u32) {
    for (var e = lid; e < N_EDGES; e += WORKGROUP) {
        let d = load_agent(base, graph[EDGE_J_OFFSET + e]) - load_agent(base, graph[EDGE_I_OFFSET + e]);
        let ud = control_law_u(d, target_edge(e), dot(d, d)) * params.dt;
        for (var k = 0u; k < DIM; k++) {
            edge_inc[inc_base + e * DIM + k] = ud * d[k];
        }
    }
}

// Heun's corrector for the agents this invocation owns: the predicted point plus half
// the change of the summed drift (slot A at the predicted point, slot B at the start);
// returns their share of eq. (PSIEQ).
fn corrector_phase(base: u32, inc_base: u32, lid: u32) -> f32 {
    var phi = 0.0;
    for (var i = lid; i < N_AGENTS; i += WORKGROUP) {
        if (is_hub(i)) {
            continue;
        }
        // Both slots in one loop (as csr_sum sums each).
        var at_xbar = vec3<f32>(0.0);
        var at_x = vec3<f32>(0.0);
        for (var s = graph[CSR_OFFSETS_OFFSET + i]; s < graph[CSR_OFFSETS_OFFSET + i + 1u]; s++) {
            let e = graph[CSR_EDGES_OFFSET + s];
            var ga = vec3<f32>(0.0);
            var gb = vec3<f32>(0.0);
            for (var k = 0u; k < DIM; k++) {
                ga[k] = edge_inc[inc_base + e * DIM + k];
                gb[k] = edge_inc[inc_base + N_EDGES * DIM + e * DIM + k];
            }
            if (graph[EDGE_I_OFFSET + e] == i) {
                at_xbar -= ga;
                at_x -= gb;
            } else {
                at_xbar += ga;
                at_x += gb;
            }
        }
        phi = move_agent(base, i, at_xbar, at_x, true, phi);
    }
    segment_phase(inc_base, lid, true);
    return phi;
}

// The share of eq. (PSIEQ) and of the shortest edge of the agents/edges this invocation owns.
fn initial_phase(base: u32, lid: u32) -> vec2<f32> {
    var phi = 0.0;
    for (var c = lid; c < N_COORDS; c += WORKGROUP) {
        let r = state[base + c] - targets[TARGET_OFFSET + c];
        phi += r * r;
    }
    var shortest = 3.4e38;
    for (var e = lid; e < N_EDGES; e += WORKGROUP) {
        let d = load_agent(base, graph[EDGE_J_OFFSET + e]) - load_agent(base, graph[EDGE_I_OFFSET + e]);
        shortest = min(shortest, sqrt(dot(d, d)));
    }
    return vec2<f32>(phi, shortest);
}

// Tree reduction of red_phi (sum) and red_min (min) into slot 0.
fn reduce_workgroup(lid: u32) {
    for (var width = WORKGROUP / 2u; width > 0u; width /= 2u) {
        workgroupBarrier();
        if (lid < width) {
            red_phi[lid] += red_phi[lid + width];
            red_min[lid] = min(red_min[lid], red_min[lid + width]);
        }
    }
    workgroupBarrier();
}

@compute @workgroup_size(WORKGROUP)
fn em_large(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let local = wid.x + wid.y * params.paths_per_row;
    // Uniform across the workgroup, so the early return keeps barriers uniform.
    if (local >= params.n_paths * params.n_cells) {
        return;
    }
    let cell = cells[cell_of(params, local)];
    let path = path_of(params, local);
    let key = vec2<u32>(params.seed_lo, params.seed_hi);
    let base = local * N_COORDS;
    let inc_base = local * 2u * (N_EDGES + N_SEGMENTS) * DIM;
    var st = stats[local];
    if (lid == 0u) {
        wg_failed = st.failed;
    }
    if (workgroupUniformLoad(&wg_failed) != 0u) {
        return;
    }
    if (params.step_begin == 0u) {
        let init = initial_phase(base, lid);
        red_phi[lid] = init.x;
        red_min[lid] = init.y;
        reduce_workgroup(lid);
        if (lid == 0u) {
            phi_ck[local * params.n_checkpoints] = red_phi[0];
            record_hits(params, red_phi[0], 0u, &st);
        }
    }
    for (var s = 0u; s < params.step_count; s++) {
        let step = params.step_begin + s;
        let shortest = edge_phase(base, inc_base, lid, key, path, step, cell);
        storageBarrier();
        var phi = agent_phase(base, inc_base, lid);
        if (N_HUBS > 0u) {
            storageBarrier();
            phi += hub_phase(base, inc_base, lid, false);
        }
        if (trapezoidal_drift()) {
            storageBarrier();
            drift_phase(base, inc_base, lid);
            storageBarrier();
            phi = corrector_phase(base, inc_base, lid);
            if (N_HUBS > 0u) {
                storageBarrier();
                phi += hub_phase(base, inc_base, lid, true);
            }
        }
        red_phi[lid] = phi;
        red_min[lid] = shortest;
        reduce_workgroup(lid);
        if (lid == 0u) {
            let total = red_phi[0];
            st.min_edge = min(st.min_edge, red_min[0]);
            if (red_min[0] < params.collision_threshold) {
                st.near_collision_steps += 1u;
            }
            st.final_step = step + 1u;
            if (!is_finite_f32(total)) {
                st.failed = 1u;
                wg_failed = 1u;
            } else {
                record_hits(params, total, step + 1u, &st);
                let k = checkpoint_at(params, step + 1u);
                if (k != NEVER) {
                    phi_ck[local * params.n_checkpoints + k] = total;
                }
            }
        }
        // The state written in phase 2 must be visible before the next step reads it.
        storageBarrier();
        if (workgroupUniformLoad(&wg_failed) != 0u) {
            break;
        }
    }
    if (params.step_begin + params.step_count == params.total_steps) {
        let fin = initial_phase(base, lid);
        red_phi[lid] = fin.x;
        red_min[lid] = fin.y;
        reduce_workgroup(lid);
    }
    if (lid == 0u) {
        check_ran_every_step(params, &st);
        if (st.failed == 0u && params.step_begin + params.step_count == params.total_steps) {
            st.min_edge = min(st.min_edge, red_min[0]);
        }
        stats[local] = st;
    }
}
