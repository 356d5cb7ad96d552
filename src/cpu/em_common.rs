//! CPU twin of `shaders/em_common.wgsl`: the cooling schedule, the scalar equations and
//! the per-path bookkeeping shared by the Euler–Maruyama kernels, in `f32`.

use crate::gpu::types::{EmParams, PathStats, NEVER};

/// Not NaN and not infinite, by bits (as the shader tests it).
#[inline]
pub fn is_finite_f32(x: f32) -> bool {
    (x.to_bits() & 0x7f80_0000) != 0x7f80_0000
}

/// Threshold `k` of the parameter block.
#[inline]
pub fn eps_at(params: &EmParams, k: usize) -> f32 {
    params.eps[k / 4][k % 4]
}

/// The cooling schedule σ(t): 0 exp (eq. LAMBDA), 1 none, 2 constant, 3 log.
#[inline]
pub fn sigma_schedule(params: &EmParams, t: f32) -> f32 {
    match params.schedule {
        0 => params.c1 * (-params.c2 * t).exp(),
        1 => 0.0,
        2 => params.c1,
        _ => params.c1 / (std::f32::consts::E + params.c2 * t).ln().sqrt(),
    }
}

/// Eq. (DEFIU): u = <e, d>/|d|² − 1, and 0 when d = 0 (`len2` = |d|²).
#[inline]
pub fn control_law_u(d: [f32; 3], e: [f32; 3], len2: f32) -> f32 {
    if len2 == 0.0 {
        return 0.0;
    }
    dot(e, d) / len2 - 1.0
}

/// Eq. (LAMBDA) times √dt: σ(t)√dt / |d|, and 0 when d = 0.
#[inline]
pub fn noise_amplitude_lambda(sigma_sqrt_dt: f32, len: f32) -> f32 {
    if len == 0.0 {
        0.0
    } else {
        sigma_sqrt_dt / len
    }
}

/// Records the first step at which Φ < ε for each of the `n_eps` thresholds.
#[inline]
pub fn record_hits(params: &EmParams, n_eps: usize, phi: f32, step: u32, st: &mut PathStats) {
    for k in 0..n_eps {
        if st.hit_step[k] == NEVER && phi < eps_at(params, k) {
            st.hit_step[k] = step;
        }
    }
}

/// The dot product of two 3-vectors (unused components are 0).
#[inline]
pub fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// `a − b` componentwise.
#[inline]
pub fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
