//! The CPU reference integrators, one path at a time in `f64`, written to be read and
//! trusted rather than fast: Euler–Maruyama for the SDE (eq. SGS), and explicit Euler,
//! classical RK4 and adaptive Dormand–Prince 5(4) for the deterministic system (eq. MODEL).
//!
//! # Stepping through a collision
//! An edge whose vector `d = a_j − a_i` points more than 90° away from `b_j − b_i` shrinks
//! to zero length in finite time; there the direction `d/|d|` jumps and the solution is
//! not unique. The rule used here: the field is only ever evaluated at the integrator's
//! own stage points, an edge exactly at zero contributes nothing (eq. DEFIU), and an edge
//! that reaches zero between two stage points crosses it (`d` changes sign and goes on —
//! the crossing continuation; along the axis of `b_j − b_i` the field is continuous
//! through zero). The adaptive integrator shrinks its step towards such a point but never
//! below `h_min`; a step at `h_min` is accepted whatever its error estimate, and counted
//! in [`PathRecord::forced_steps`]. Different integrators therefore continue differently
//! through a collision and can settle at different equilibria: every record lists its
//! near-collisions so that a report can say so.

use crate::model::equations::{
    edge_lengths, lyapunov_phi, model_drift, sgs_euler_maruyama_step, sgs_heun_step,
};
use crate::model::scheme::averaged_normal;
use crate::model::{Scheme, System};
use crate::rng;
use crate::scenario::{RecordOptions, Resolved, TimeGrid};
use nalgebra::DVector;

/// One excursion of an edge below the collision threshold.
#[derive(Clone, Debug, PartialEq)]
pub struct NearCollision {
    /// Index of the edge in the graph's edge list.
    pub edge: usize,
    /// Its agents (0-based).
    pub agents: (u32, u32),
    /// When it was shortest.
    pub time: f64,
    /// Its shortest length during the excursion.
    pub length: f64,
}

/// What one path left behind.
#[derive(Clone, Debug, PartialEq)]
pub struct PathRecord {
    /// Φ at each checkpoint.
    pub phi: Vec<f64>,
    /// The checkpoint times.
    pub checkpoint_times: Vec<f64>,
    /// For each ε, the first time Φ < ε (`None`: never).
    pub first_hit: Vec<Option<f64>>,
    /// The shortest edge length seen, over all edges and recorded states.
    pub min_edge_length: f64,
    /// The near-collision excursions (at most `max_events`).
    pub near_collisions: Vec<NearCollision>,
    /// How many excursions there were in all.
    pub near_collision_count: usize,
    /// The final configuration.
    pub final_state: Vec<f64>,
    /// Φ of the final configuration.
    pub final_phi: f64,
    /// The time reached (T, or when the path failed).
    pub final_time: f64,
    /// True when a non-finite value appeared: the path stopped there.
    pub failed: bool,
    /// Steps taken (accepted steps for the adaptive integrator).
    pub steps: u64,
    /// Adaptive steps accepted at `h_min` despite their error estimate.
    pub forced_steps: u64,
    /// The configuration at each checkpoint, when asked for.
    pub states: Vec<Vec<f64>>,
}

/// Watches a path's states and keeps what [`PathRecord`] reports.
struct Recorder<'a> {
    sys: &'a System,
    opts: &'a RecordOptions,
    lengths: Vec<f64>,
    open: Vec<Option<(f64, f64)>>,
    rec: PathRecord,
}

impl<'a> Recorder<'a> {
    fn new(sys: &'a System, opts: &'a RecordOptions, a0: &[f64]) -> Self {
        Recorder {
            sys,
            opts,
            lengths: vec![0.0; sys.graph.n_edges()],
            open: vec![None; sys.graph.n_edges()],
            rec: PathRecord {
                phi: Vec::new(),
                checkpoint_times: Vec::new(),
                first_hit: vec![None; opts.eps.len()],
                min_edge_length: f64::INFINITY,
                near_collisions: Vec::new(),
                near_collision_count: 0,
                final_state: a0.to_vec(),
                final_phi: f64::NAN,
                final_time: 0.0,
                failed: false,
                steps: 0,
                forced_steps: 0,
                states: Vec::new(),
            },
        }
    }

    /// Looks at the state `a` at time `t`; returns false (and marks the path failed) when
    /// it holds a non-finite value.
    fn observe(&mut self, t: f64, a: &[f64], checkpoint: bool) -> bool {
        let phi = lyapunov_phi(a, &self.sys.targets.b);
        if !phi.is_finite() || a.iter().any(|x| !x.is_finite()) {
            self.rec.failed = true;
            self.rec.final_time = t;
            return false;
        }
        if checkpoint {
            self.rec.phi.push(phi);
            self.rec.checkpoint_times.push(t);
            if self.opts.record_states {
                self.rec.states.push(a.to_vec());
            }
        }
        for (hit, &eps) in self.rec.first_hit.iter_mut().zip(&self.opts.eps) {
            if hit.is_none() && phi < eps {
                *hit = Some(t);
            }
        }
        edge_lengths(self.sys, a, &mut self.lengths);
        for e in 0..self.lengths.len() {
            let len = self.lengths[e];
            self.rec.min_edge_length = self.rec.min_edge_length.min(len);
            if len < self.opts.collision_threshold {
                match &mut self.open[e] {
                    Some((tmin, lmin)) => {
                        if len < *lmin {
                            *tmin = t;
                            *lmin = len;
                        }
                    }
                    slot @ None => *slot = Some((t, len)),
                }
            } else if let Some((tmin, lmin)) = self.open[e].take() {
                self.close_event(e, tmin, lmin);
            }
        }
        self.rec.final_phi = phi;
        self.rec.final_time = t;
        true
    }

    fn close_event(&mut self, edge: usize, time: f64, length: f64) {
        self.rec.near_collision_count += 1;
        if self.rec.near_collisions.len() < self.opts.max_events {
            self.rec.near_collisions.push(NearCollision {
                edge,
                agents: self.sys.graph.edges()[edge],
                time,
                length,
            });
        }
    }

    fn finish(mut self, a: &[f64]) -> PathRecord {
        for e in 0..self.open.len() {
            if let Some((tmin, lmin)) = self.open[e].take() {
                self.close_event(e, tmin, lmin);
            }
        }
        self.rec.near_collisions.sort_by(|x, y| x.time.total_cmp(&y.time));
        self.rec.final_state = a.to_vec();
        self.rec
    }
}

/// Path `path` of the SDE (eq. SGS) in `f64` from `a0` by `scheme` (Euler–Maruyama, or
/// its variants in [`Scheme`]), with the shared per-edge normals ξ of the Philox stream
/// (seed, path, step, edge).
pub fn simulate_sde_path(
    sys: &System,
    a0: &[f64],
    seed: u64,
    path: u32,
    grid: &TimeGrid,
    scheme: Scheme,
    opts: &RecordOptions,
) -> PathRecord {
    let n = a0.len();
    let mut a = DVector::from_column_slice(a0);
    let (mut scratch, mut f0, mut f1) = (DVector::zeros(n), DVector::zeros(n), DVector::zeros(n));
    let mut xi32 = vec![0f32; sys.graph.n_edges()];
    let mut next32 = vec![0f32; sys.graph.n_edges()];
    let mut xi = DVector::zeros(sys.graph.n_edges());
    let mut rec = Recorder::new(sys, opts, a0);
    if !rec.observe(0.0, a.as_slice(), true) {
        return rec.finish(a.as_slice());
    }
    // With averaged noise `next32` carries step s + 1's normals into step s + 1.
    if scheme.averaged_noise() {
        rng::edge_normals(seed, path, 0, &mut next32);
    }
    for step in 0..grid.steps {
        let t = step as f64 * grid.dt;
        if scheme.averaged_noise() {
            std::mem::swap(&mut xi32, &mut next32);
            rng::edge_normals(seed, path, step + 1, &mut next32);
            xi32.iter_mut().zip(&next32).for_each(|(x, &y)| *x = averaged_normal(*x, y));
        } else {
            rng::edge_normals(seed, path, step, &mut xi32);
        }
        xi.iter_mut().zip(&xi32).for_each(|(x, z)| *x = *z as f64);
        if scheme.trapezoidal_drift() {
            sgs_heun_step(
                sys,
                a.as_mut_slice(),
                t,
                grid.dt,
                xi.as_slice(),
                scratch.as_mut_slice(),
                f0.as_mut_slice(),
                f1.as_mut_slice(),
            );
        } else {
            sgs_euler_maruyama_step(
                sys,
                a.as_mut_slice(),
                t,
                grid.dt,
                xi.as_slice(),
                scratch.as_mut_slice(),
            );
        }
        rec.rec.steps += 1;
        let done = step + 1;
        if !rec.observe(done as f64 * grid.dt, a.as_slice(), grid.is_checkpoint(done)) {
            break;
        }
    }
    rec.finish(a.as_slice())
}

/// A fixed-step integrator of the deterministic system (eq. MODEL).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FixedMethod {
    /// Explicit Euler (the noise-free limit of Euler–Maruyama).
    Euler,
    /// The classical fourth-order Runge–Kutta method.
    Rk4,
}

/// One explicit Euler step of eq. MODEL.
pub fn euler_step(sys: &System, a: &mut DVector<f64>, h: f64, k1: &mut DVector<f64>) {
    model_drift(sys, a.as_slice(), k1.as_mut_slice());
    a.axpy(h, k1, 1.0);
}

/// Stage storage of [`rk4_step`]: k1..k4 and the stage point.
pub type Rk4Work = [DVector<f64>; 5];

/// Zeroed [`Rk4Work`] for `n` coordinates.
pub fn rk4_work(n: usize) -> Rk4Work {
    std::array::from_fn(|_| DVector::zeros(n))
}

/// One classical RK4 step of eq. MODEL.
pub fn rk4_step(sys: &System, a: &mut DVector<f64>, h: f64, work: &mut Rk4Work) {
    let [k1, k2, k3, k4, y] = work;
    model_drift(sys, a.as_slice(), k1.as_mut_slice());
    y.copy_from(a);
    y.axpy(0.5 * h, k1, 1.0);
    model_drift(sys, y.as_slice(), k2.as_mut_slice());
    y.copy_from(a);
    y.axpy(0.5 * h, k2, 1.0);
    model_drift(sys, y.as_slice(), k3.as_mut_slice());
    y.copy_from(a);
    y.axpy(h, k3, 1.0);
    model_drift(sys, y.as_slice(), k4.as_mut_slice());
    // a += h/6 (k1 + 2 k2 + 2 k3 + k4), the weights summed left to right.
    y.copy_from(k1);
    y.axpy(2.0, k2, 1.0);
    y.axpy(2.0, k3, 1.0);
    y.axpy(1.0, k4, 1.0);
    a.axpy(h / 6.0, y, 1.0);
}

/// The deterministic system (eq. MODEL) from `a0` on a fixed grid.
pub fn integrate_fixed(
    sys: &System,
    a0: &[f64],
    method: FixedMethod,
    grid: &TimeGrid,
    opts: &RecordOptions,
) -> PathRecord {
    let mut a = DVector::from_column_slice(a0);
    let mut work = rk4_work(a0.len());
    let mut rec = Recorder::new(sys, opts, a0);
    if !rec.observe(0.0, a.as_slice(), true) {
        return rec.finish(a.as_slice());
    }
    for step in 0..grid.steps {
        match method {
            FixedMethod::Euler => euler_step(sys, &mut a, grid.dt, &mut work[0]),
            FixedMethod::Rk4 => rk4_step(sys, &mut a, grid.dt, &mut work),
        }
        rec.rec.steps += 1;
        let done = step + 1;
        if !rec.observe(done as f64 * grid.dt, a.as_slice(), grid.is_checkpoint(done)) {
            break;
        }
    }
    rec.finish(a.as_slice())
}

/// Options of the adaptive Dormand–Prince 5(4) integrator.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdaptiveOptions {
    /// Relative tolerance (default: 1e-8).
    pub rtol: f64,
    /// Absolute tolerance (default: 1e-10).
    pub atol: f64,
    /// Smallest step; a step this short is accepted whatever its error (default: 1e-12).
    pub h_min: f64,
    /// Largest step (default: 1.0).
    pub h_max: f64,
}

impl Default for AdaptiveOptions {
    fn default() -> Self {
        AdaptiveOptions { rtol: 1e-8, atol: 1e-10, h_min: 1e-12, h_max: 1.0 }
    }
}

// Dormand–Prince 5(4) tableau (the system is autonomous, so the nodes c_s are not needed).
const DP_A: [[f64; 6]; 7] = [
    [0.0; 6],
    [1.0 / 5.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    [3.0 / 40.0, 9.0 / 40.0, 0.0, 0.0, 0.0, 0.0],
    [44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0, 0.0, 0.0, 0.0],
    [19372.0 / 6561.0, -25360.0 / 2187.0, 64448.0 / 6561.0, -212.0 / 729.0, 0.0, 0.0],
    [9017.0 / 3168.0, -355.0 / 33.0, 46732.0 / 5247.0, 49.0 / 176.0, -5103.0 / 18656.0, 0.0],
    [35.0 / 384.0, 0.0, 500.0 / 1113.0, 125.0 / 192.0, -2187.0 / 6784.0, 11.0 / 84.0],
];
/// Fifth-order minus fourth-order weights: the embedded error estimate.
const DP_E: [f64; 7] = [
    71.0 / 57600.0,
    0.0,
    -71.0 / 16695.0,
    71.0 / 1920.0,
    -17253.0 / 339200.0,
    22.0 / 525.0,
    -1.0 / 40.0,
];

/// The deterministic system (eq. MODEL) from `a0` by adaptive Dormand–Prince 5(4),
/// landing exactly on the checkpoint times of `grid` (its `dt` only sets them).
pub fn integrate_adaptive(
    sys: &System,
    a0: &[f64],
    grid: &TimeGrid,
    adapt: &AdaptiveOptions,
    opts: &RecordOptions,
) -> PathRecord {
    let n = a0.len();
    let mut a = DVector::from_column_slice(a0);
    let mut k: [DVector<f64>; 7] = std::array::from_fn(|_| DVector::zeros(n));
    let mut y = DVector::zeros(n);
    let mut err = DVector::zeros(n);
    let mut rec = Recorder::new(sys, opts, a0);
    if !rec.observe(0.0, a.as_slice(), true) {
        return rec.finish(a.as_slice());
    }
    let times = grid.checkpoint_times();
    let t_end = grid.t_end();
    let mut t = 0.0;
    let mut h = (grid.dt).min(adapt.h_max);
    let mut next_ck = 1;
    model_drift(sys, a.as_slice(), k[0].as_mut_slice());
    while t < t_end {
        let target = if next_ck < times.len() { times[next_ck] } else { t_end };
        let hit_target = t + h >= target;
        let h_try = if hit_target { target - t } else { h };
        for s in 1..7 {
            y.copy_from(&a);
            for r in 0..s {
                y.axpy(h_try * DP_A[s][r], &k[r], 1.0);
            }
            model_drift(sys, y.as_slice(), k[s].as_mut_slice());
        }
        // y now holds the fifth-order solution (row 7 of the tableau is its weights).
        err.fill(0.0);
        for (s, ks) in k.iter().enumerate() {
            err.axpy(DP_E[s], ks, 1.0);
        }
        err *= h_try;
        let mut norm = 0.0f64;
        for ((e, x), yc) in err.iter().zip(a.iter()).zip(y.iter()) {
            norm += (e / (adapt.atol + adapt.rtol * x.abs().max(yc.abs()))).powi(2);
        }
        let norm = (norm / n as f64).sqrt();
        let forced = h_try <= adapt.h_min;
        if norm <= 1.0 || forced {
            if norm > 1.0 {
                rec.rec.forced_steps += 1;
            }
            t = if hit_target { target } else { t + h_try };
            a.copy_from(&y);
            k.swap(0, 6); // first-same-as-last
            rec.rec.steps += 1;
            let is_ck = hit_target && next_ck < times.len();
            if is_ck {
                next_ck += 1;
            }
            if !rec.observe(t, a.as_slice(), is_ck) {
                break;
            }
        }
        let factor = if norm == 0.0 { 5.0 } else { (0.9 * norm.powf(-0.2)).clamp(0.2, 5.0) };
        let factor = if factor.is_finite() { factor } else { 0.2 };
        h = (h_try * factor).clamp(adapt.h_min, adapt.h_max);
        if rec.rec.steps > 200_000_000 {
            break;
        }
    }
    rec.finish(a.as_slice())
}

/// Paths `first ..` of a run from their initial conditions `init` (flat, `N·n` each), in
/// parallel; `progress` gets path-steps done and may return false to stop (then None).
pub fn simulate_paths(
    res: &Resolved,
    first: u32,
    init: &[f64],
    progress: &crate::kernel::Progress<'_>,
) -> Option<Vec<PathRecord>> {
    use rayon::prelude::*;
    use std::sync::atomic::{AtomicBool, Ordering};
    let stopped = AtomicBool::new(false);
    let records: Vec<Option<PathRecord>> = init
        .par_chunks(res.system.n_coords())
        .enumerate()
        .map(|(k, a0)| {
            if stopped.load(Ordering::Relaxed) {
                return None;
            }
            let r = simulate_sde_path(
                &res.system,
                a0,
                res.scenario.seed,
                first + k as u32,
                &res.grid,
                res.scenario.scheme,
                &res.record,
            );
            if !progress(res.grid.steps as u64) {
                stopped.store(true, Ordering::Relaxed);
            }
            Some(r)
        })
        .collect();
    if stopped.into_inner() {
        return None;
    }
    records.into_iter().collect()
}

/// Path `path` of a run traced by the `f64` reference, its state kept at every checkpoint
/// (for the formation picture).
pub fn trace_path(res: &Resolved, path: u32) -> PathRecord {
    let a0 = res.init.sample(&res.system.targets, res.scenario.seed, path);
    let opts = RecordOptions { record_states: true, ..res.record.clone() };
    simulate_sde_path(
        &res.system,
        &a0,
        res.scenario.seed,
        path,
        &res.grid,
        res.scenario.scheme,
        &opts,
    )
}

/// The deterministic (noise-free) runs from one initial condition by three integrators:
/// explicit Euler and RK4 on the run's grid, and Dormand–Prince 5(4) at the scenario's
/// `rtol` (absolute tolerance 1% of it). Where they passed near-collisions their plateaus
/// differ; none of them is "the" answer.
#[derive(Clone, Debug, PartialEq)]
pub struct DeterministicBaselines {
    /// Explicit Euler on the run's grid.
    pub euler: PathRecord,
    /// Classical RK4 on the run's grid.
    pub rk4: PathRecord,
    /// Adaptive Dormand–Prince 5(4).
    pub dopri5: PathRecord,
}

impl DeterministicBaselines {
    /// Runs the three integrators on `res`'s system with the noise switched off.
    pub fn run(res: &Resolved, a0: &[f64]) -> Self {
        let mut sys = res.system.clone();
        sys.cooling.schedule = crate::model::Schedule::None;
        let adapt = AdaptiveOptions {
            rtol: res.scenario.rtol,
            atol: res.scenario.rtol * 1e-2,
            ..AdaptiveOptions::default()
        };
        DeterministicBaselines {
            euler: integrate_fixed(&sys, a0, FixedMethod::Euler, &res.grid, &res.record),
            rk4: integrate_fixed(&sys, a0, FixedMethod::Rk4, &res.grid, &res.record),
            dopri5: integrate_adaptive(&sys, a0, &res.grid, &adapt, &res.record),
        }
    }

    /// The runs with their integrators' names, in report order.
    pub fn named(&self) -> [(&'static str, &PathRecord); 3] {
        [("euler", &self.euler), ("rk4", &self.rk4), ("dopri5", &self.dopri5)]
    }
}
