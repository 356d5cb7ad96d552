// Shared by the Euler–Maruyama kernels: the parameter block, the per-path statistics,
// the cooling schedule and the model's scalar equations. Mirrors src/cpu/em_common.rs.
// Requires (from the generated header): N_EPS, SCHEME.

// Twin: kernel::types::EmParams (src/kernel/types.rs).
struct Params {
    seed_lo: u32,
    seed_hi: u32,
    path_offset: u32,
    n_paths: u32,
    step_begin: u32,
    step_count: u32,
    total_steps: u32,
    checkpoint_every: u32,
    n_checkpoints: u32,
    schedule: u32,
    dt: f32,
    sqrt_dt: f32,
    // Sweep cells in this dispatch: invocation `local` runs path
    // path_offset + local % n_paths of cell local / n_paths.
    n_cells: u32,
    collision_threshold: f32,
    paths_per_row: u32,
    // Bit 0 (SCHEME_AVERAGED_NOISE): the normals averaged over two steps; bit 1
    // (SCHEME_TRAPEZOIDAL_DRIFT): Heun's trapezoidal drift. The shader runs the SCHEME of
    // its generated header, built from the same scenario; the CPU twins read this field.
    scheme: u32,
    eps: array<vec4<f32>, 2>,
}

// Twin: kernel::types::CellParams (src/kernel/types.rs). What differs between the sweep
// cells that share a dispatch: the cooling schedule's constants.
struct Cell {
    c1: f32,
    c2: f32,
    pad0: u32,
    pad1: u32,
}

// The sweep cell of invocation `local` (its index in the batch's buffers).
fn cell_of(params: Params, local: u32) -> u32 {
    return local / params.n_paths;
}

// The path (its global index, the noise's counter) of invocation `local`.
fn path_of(params: Params, local: u32) -> u32 {
    return params.path_offset + local % params.n_paths;
}

const SCHEME_AVERAGED_NOISE: u32 = 1u;
const SCHEME_TRAPEZOIDAL_DRIFT: u32 = 2u;

// Twin: kernel::types::PathStats (src/kernel/types.rs).
struct PathStats {
    min_edge: f32,
    failed: u32,
    near_collision_steps: u32,
    final_step: u32,
    hit_step: array<u32, 8>,
}

const NEVER: u32 = 0xffffffffu;
// PathStats.failed of a path whose dispatch ended its steps early (see check_ran_every_step).
const CUT_SHORT: u32 = 2u;

// Not NaN and not infinite, by bits (immune to fast-math assumptions).
fn is_finite_f32(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn eps_at(params: Params, k: u32) -> f32 {
    return params.eps[k / 4u][k % 4u];
}

// The checkpoint that `done` steps complete: one every checkpoint_every steps, and the
// last step's (so that the time series ends at T); NEVER after any other step.
fn checkpoint_at(params: Params, done: u32) -> u32 {
    if (done == params.total_steps) {
        return params.n_checkpoints - 1u;
    }
    if (done % params.checkpoint_every == 0u) {
        return done / params.checkpoint_every;
    }
    return NEVER;
}

// Steps from `done` steps to the next checkpoint (0 at the last step).
fn steps_to_checkpoint(params: Params, done: u32) -> u32 {
    return min(params.checkpoint_every - done % params.checkpoint_every, params.total_steps - done);
}

// The cooling schedule sigma(t) of a cell: 0 exp (eq. LAMBDA), 1 none, 2 constant, 3 log.
fn sigma_schedule(params: Params, cell: Cell, t: f32) -> f32 {
    switch params.schedule {
        case 0u: { return cell.c1 * exp(-cell.c2 * t); }
        case 1u: { return 0.0; }
        case 2u: { return cell.c1; }
        default: { return cell.c1 / sqrt(log(2.7182817 + cell.c2 * t)); }
    }
}

// Eq. (DEFIU): u = <e, d>/|d|^2 - 1, and 0 when d = 0.
fn control_law_u(d: vec3<f32>, e: vec3<f32>, len2: f32) -> f32 {
    return control_law_u_of_dot(dot(e, d), len2);
}

// Eq. (DEFIU) from <e, d> and |d|^2.
fn control_law_u_of_dot(e_dot_d: f32, len2: f32) -> f32 {
    if (len2 == 0.0) {
        return 0.0;
    }
    return e_dot_d / len2 - 1.0;
}

// Eq. (LAMBDA) times sqrt(dt): sigma(t) sqrt(dt) / |d|, and 0 when d = 0.
fn noise_amplitude_lambda(sigma_sqrt_dt: f32, len: f32) -> f32 {
    if (len == 0.0) {
        return 0.0;
    }
    return sigma_sqrt_dt / len;
}

// Eq. (SGS) for one edge: the coefficient of d in its Euler–Maruyama increment,
// u dt + lambda sqrt(dt) xi (-coef d to agent i, +coef d to agent j).
fn edge_coefficient(u: f32, lambda_sqrt_dt: f32, dt: f32, xi: f32) -> f32 {
    return u * dt + lambda_sqrt_dt * xi;
}

// The normals of edges first_edge .. first_edge + 3 at step `step`: numbers
// (step mod G) E + e of noise group step / G (G = STEPS_PER_GROUP), so one or two Philox
// blocks (see src/rng.rs).
fn step_normals4(key: vec2<u32>, path: u32, step: u32, first_edge: u32) -> vec4<f32> {
    let group = step / STEPS_PER_GROUP;
    let k = (step % STEPS_PER_GROUP) * N_EDGES + first_edge;
    let z = normal4(key, path, group, k / 4u, STREAM_NOISE);
    let r = k % 4u;
    if (r == 0u) {
        return z;
    }
    let w = normal4(key, path, group, k / 4u + 1u, STREAM_NOISE);
    var out = vec4<f32>(0.0);
    for (var q = 0u; q < 4u; q++) {
        let i = r + q;
        if (i < 4u) {
            out[q] = z[i];
        } else {
            out[q] = w[i - 4u];
        }
    }
    return out;
}

fn averaged_noise() -> bool {
    return (SCHEME & SCHEME_AVERAGED_NOISE) != 0u;
}

// The normal an edge uses: xi_n, or with averaged noise (Leimkuhler–Matthews)
// (xi_n + xi_{n+1})/2.
fn scheme_normal(now: f32, next: f32) -> f32 {
    if (averaged_noise()) {
        return 0.5 * (now + next);
    }
    return now;
}

// The normals of edges first_edge .. first_edge + 3 at step `step` as the scheme uses
// them.
fn noise4(key: vec2<u32>, path: u32, step: u32, first_edge: u32) -> vec4<f32> {
    let z = step_normals4(key, path, step, first_edge);
    if (!averaged_noise()) {
        return z;
    }
    let w = step_normals4(key, path, step + 1u, first_edge);
    return vec4<f32>(scheme_normal(z.x, w.x), scheme_normal(z.y, w.y), scheme_normal(z.z, w.z), scheme_normal(z.w, w.w));
}

fn trapezoidal_drift() -> bool {
    return (SCHEME & SCHEME_TRAPEZOIDAL_DRIFT) != 0u;
}

// Heun's corrector: the predicted point moved by half the change of the drift increment.
fn heun_corrector(xbar: f32, drift_at_xbar: f32, drift_at_x: f32) -> f32 {
    return xbar + 0.5 * (drift_at_xbar - drift_at_x);
}

// A live path that did not complete every step of the dispatch was cut short by the
// driver (llvmpipe ends every loop after a fixed count of iterations): it is marked so
// that later dispatches skip it and the host refuses the batch, even when a later
// dispatch runs to the end.
fn check_ran_every_step(params: Params, st: ptr<function, PathStats>) {
    if ((*st).failed == 0u && (*st).final_step != params.step_begin + params.step_count) {
        (*st).failed = CUT_SHORT;
    }
}

// Records the first step at which phi < eps for each threshold.
fn record_hits(params: Params, phi: f32, step: u32, st: ptr<function, PathStats>) {
    for (var k = 0u; k < N_EPS; k++) {
        if ((*st).hit_step[k] == NEVER && phi < eps_at(params, k)) {
            (*st).hit_step[k] = step;
        }
    }
}
