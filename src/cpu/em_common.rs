//! CPU twin of `shaders/em_common.wgsl`: the cooling schedule, the scalar equations and
//! the per-path bookkeeping shared by the Euler–Maruyama kernels. The equations are
//! generic over [`Real`] so that the lane kernel (`f32` or `f64`) calls the same
//! formulas as the one-path twins; in `f32` they are the shader's operations in the
//! shader's order.

use crate::kernel::{CellParams, EmParams, PathStats, CUT_SHORT, NEVER};
use crate::model::scheme::{averaged_normal, SCHEME_AVERAGED_NOISE, SCHEME_TRAPEZOIDAL_DRIFT};
use crate::rng;
use std::ops::{Add, Div, Mul, Sub};

/// The arithmetic the CPU kernels need, for `f32` and `f64`.
pub trait Real:
    Copy
    + Default
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Send
    + Sync
    + 'static
{
    /// 0.
    const ZERO: Self;
    /// 1.
    const ONE: Self;
    /// The largest finite value.
    const MAX: Self;
    /// −0, the additive identity of every value (x + (−0) = x, −0 and NaN included).
    const NEG_ZERO: Self;
    /// Conversion from the noise's `f32`.
    fn from_f32(x: f32) -> Self;
    /// Conversion from a parameter's `f64`.
    fn from_f64(x: f64) -> Self;
    /// The threshold `t` for which `x < t` decides `(x as f64) < e` exactly, for every `x`
    /// of this type (for `f32` [`crate::stats::f32_below_threshold`]: `e` rounded to the
    /// nearest `f32` may lie below it, and an `e` below the smallest `f32` rounds to 0).
    fn below_threshold(e: f64) -> Self;
    /// Widening for reports.
    fn to_f64(self) -> f64;
    /// Square root.
    fn sqrt(self) -> Self;
    /// The smaller of two values; the other where one is NaN (IEEE minNum).
    fn min(self, other: Self) -> Self;
    /// Finite (not NaN, not infinite).
    fn is_finite(self) -> bool;
}

macro_rules! impl_real {
    ($t:ty, $below:expr) => {
        impl Real for $t {
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            const MAX: Self = <$t>::MAX;
            const NEG_ZERO: Self = -0.0;
            #[inline(always)]
            fn from_f32(x: f32) -> Self {
                x as $t
            }
            #[inline(always)]
            fn from_f64(x: f64) -> Self {
                x as $t
            }
            #[inline(always)]
            fn below_threshold(e: f64) -> Self {
                $below(e)
            }
            #[inline(always)]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline(always)]
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            #[inline(always)]
            fn min(self, other: Self) -> Self {
                <$t>::min(self, other)
            }
            #[inline(always)]
            fn is_finite(self) -> bool {
                <$t>::is_finite(self)
            }
        }
    };
}
impl_real!(f32, crate::stats::f32_below_threshold);
impl_real!(f64, std::convert::identity);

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

/// The checkpoint that `done` steps complete: one every `checkpoint_every` steps, and the
/// last step's (so that the time series ends at T); [`NEVER`] after any other step.
#[inline]
pub fn checkpoint_at(params: &EmParams, done: u32) -> u32 {
    if done == params.total_steps {
        return params.n_checkpoints - 1;
    }
    if done.is_multiple_of(params.checkpoint_every) {
        return done / params.checkpoint_every;
    }
    NEVER
}

/// Steps from `done` steps to the next checkpoint (0 at the last step).
#[inline]
pub fn steps_to_checkpoint(params: &EmParams, done: u32) -> u32 {
    (params.checkpoint_every - done % params.checkpoint_every).min(params.total_steps - done)
}

/// The cooling schedule σ(t) of a cell: 0 exp (eq. LAMBDA), 1 none, 2 constant, 3 log.
#[inline]
pub fn sigma_schedule(params: &EmParams, cell: &CellParams, t: f32) -> f32 {
    match params.schedule {
        0 => cell.c1 * (-cell.c2 * t).exp(),
        1 => 0.0,
        2 => cell.c1,
        _ => cell.c1 / (std::f32::consts::E + cell.c2 * t).ln().sqrt(),
    }
}

/// The sweep cell of invocation `local` (its index in the batch's buffers).
#[inline]
pub fn cell_of(params: &EmParams, local: u32) -> u32 {
    local / params.n_paths
}

/// The path (its global index, the noise's counter) of invocation `local`.
#[inline]
pub fn path_of(params: &EmParams, local: u32) -> u32 {
    params.path_offset + local % params.n_paths
}

/// Eq. (DEFIU): u = <e, d>/|d|² − 1, and 0 when d = 0 (`len2` = |d|²).
#[inline(always)]
pub fn control_law_u<T: Real>(d: [T; 3], e: [T; 3], len2: T) -> T {
    control_law_u_of_dot(dot(e, d), len2)
}

/// Eq. (DEFIU) from `<e, d>` and `|d|²` (the lane kernel accumulates both per lane).
#[inline(always)]
pub fn control_law_u_of_dot<T: Real>(e_dot_d: T, len2: T) -> T {
    if len2 == T::ZERO {
        T::ZERO
    } else {
        e_dot_d / len2 - T::ONE
    }
}

/// Eq. (LAMBDA) times √dt: σ(t)√dt / |d|, and 0 when d = 0.
#[inline(always)]
pub fn noise_amplitude_lambda<T: Real>(sigma_sqrt_dt: T, len: T) -> T {
    if len == T::ZERO {
        T::ZERO
    } else {
        sigma_sqrt_dt / len
    }
}

/// Eq. (SGS) for one edge: the coefficient of `d` in its Euler–Maruyama increment,
/// `u dt + λ√dt ξ` (−coef·d to agent i, +coef·d to agent j).
#[inline(always)]
pub fn edge_coefficient<T: Real>(u: T, lambda_sqrt_dt: T, dt: T, xi: T) -> T {
    u * dt + lambda_sqrt_dt * xi
}

/// The normals of edges `first_edge .. first_edge + 3` (of `n_edges`) at step `step`:
/// numbers (step mod G)·E + e of noise group step / G, so one or two Philox blocks
/// (see [`rng`]).
#[inline]
pub fn step_normals4(key: u64, path: u32, step: u32, first_edge: u32, n_edges: usize) -> [f32; 4] {
    let g = rng::noise_group_steps(n_edges);
    let (group, k) = (step / g, (step % g) * n_edges as u32 + first_edge);
    let z = rng::normal4(key, path, group, k / 4, rng::STREAM_NOISE);
    let r = (k % 4) as usize;
    if r == 0 {
        return z;
    }
    let w = rng::normal4(key, path, group, k / 4 + 1, rng::STREAM_NOISE);
    let mut out = [0f32; 4];
    for (q, o) in out.iter_mut().enumerate() {
        let i = r + q;
        *o = if i < 4 { z[i] } else { w[i - 4] };
    }
    out
}

/// True when the scheme averages each normal with the next step's.
#[inline]
pub fn averaged_noise(params: &EmParams) -> bool {
    params.scheme & SCHEME_AVERAGED_NOISE != 0
}

/// The normal an edge uses: ξ_n, or with averaged noise (Leimkuhler–Matthews)
/// (ξ_n + ξ_{n+1})/2.
#[inline(always)]
pub fn scheme_normal(params: &EmParams, now: f32, next: f32) -> f32 {
    if averaged_noise(params) {
        averaged_normal(now, next)
    } else {
        now
    }
}

/// The normals of edges `first_edge .. first_edge + 3` at step `step` as the scheme uses
/// them.
#[inline]
pub fn noise4(
    params: &EmParams,
    key: u64,
    path: u32,
    step: u32,
    first_edge: u32,
    n_edges: usize,
) -> [f32; 4] {
    let z = step_normals4(key, path, step, first_edge, n_edges);
    if !averaged_noise(params) {
        return z;
    }
    let w = step_normals4(key, path, step + 1, first_edge, n_edges);
    [0, 1, 2, 3].map(|q| scheme_normal(params, z[q], w[q]))
}

/// True when the scheme corrects the drift at the predicted point (Heun). (The shader
/// has the scheme compiled in as `SCHEME`; the twin reads it from `params.scheme`.)
#[inline]
pub fn trapezoidal_drift(params: &EmParams) -> bool {
    params.scheme & SCHEME_TRAPEZOIDAL_DRIFT != 0
}

/// Heun's corrector: the predicted point `xbar` moved by half the change of the drift
/// increment, `x̄ + ½(f(x̄)dt − f(x)dt)`.
#[inline(always)]
pub fn heun_corrector<T: Real>(xbar: T, drift_at_xbar: T, drift_at_x: T) -> T {
    xbar + T::from_f32(0.5) * (drift_at_xbar - drift_at_x)
}

/// Marks a live path that did not complete every step of the dispatch [`CUT_SHORT`]
/// (on the CPU it never happens; a driver that ends a shader's loops early does it).
#[inline]
pub fn check_ran_every_step(params: &EmParams, st: &mut PathStats) {
    if st.failed == 0 && st.final_step != params.step_begin + params.step_count {
        st.failed = CUT_SHORT;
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
#[inline(always)]
pub fn dot<T: Real>(a: [T; 3], b: [T; 3]) -> T {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// `a − b` componentwise.
#[inline(always)]
pub fn sub<T: Real>(a: [T; 3], b: [T; 3]) -> [T; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_live_path_short_of_its_dispatch_is_marked_cut_short() {
        let params = EmParams { step_begin: 8, step_count: 4, ..bytemuck::Zeroable::zeroed() };
        let after = |failed: u32, final_step: u32| {
            let mut st = PathStats { failed, final_step, ..PathStats::fresh() };
            check_ran_every_step(&params, &mut st);
            st.failed
        };
        assert_eq!(after(0, 12), 0, "every step run");
        assert_eq!(after(0, 10), CUT_SHORT, "two steps short");
        assert_eq!(after(1, 10), 1, "a failure stays a failure");
    }
}
