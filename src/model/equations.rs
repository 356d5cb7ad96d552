//! The paper's equations, one function each, in `f64`. Labels are the paper's LaTeX
//! labels. Edge vectors follow the paper's control law: for edge (i, j),
//! `d = a_j − a_i` and `e = b_j − b_i`.

use super::System;
use nalgebra::{DVectorView, Vector3};

/// Position of agent `i` of a flat configuration as a 3-vector (unused components 0).
#[inline]
pub fn agent_position(a: &[f64], dim: usize, i: usize) -> Vector3<f64> {
    // Component by component: a slice copy of 1–3 values would be a memcpy call.
    let mut v = Vector3::zeros();
    for k in 0..dim {
        v[k] = a[i * dim + k];
    }
    v
}

/// The edge vector `d = a_j − a_i` of edge (i, j).
#[inline]
pub fn edge_vector(a: &[f64], dim: usize, i: usize, j: usize) -> Vector3<f64> {
    agent_position(a, dim, j) - agent_position(a, dim, i)
}

/// The target edge vector `e = b_j − b_i` of edge `k`.
#[inline]
pub fn target_edge_vector(sys: &System, k: usize) -> Vector3<f64> {
    agent_position(&sys.target_edges, sys.dim(), k)
}

/// Eq. (DEFIU): `u_ij = <b_j − b_i, a_j − a_i> / |a_j − a_i|² − 1`, and 0 when `a_i = a_j`.
#[inline]
pub fn control_law_u(d: &Vector3<f64>, e: &Vector3<f64>) -> f64 {
    let len2 = d.norm_squared();
    if len2 == 0.0 {
        return 0.0;
    }
    e.dot(d) / len2 - 1.0
}

/// Eq. (PSIEQ): the quadratic Lyapunov function `Φ = Σ_i |a_i − b_i|²`.
#[inline]
pub fn lyapunov_phi(a: &[f64], b: &[f64]) -> f64 {
    DVectorView::from(a).zip_fold(&DVectorView::from(b), 0.0, |acc, x, y| acc + (x - y) * (x - y))
}

/// Adds `coef·d` to agent j and subtracts it from agent i (the two ends of one edge).
#[inline]
fn add_to_edge_ends(out: &mut [f64], dim: usize, i: usize, j: usize, coef: f64, d: &Vector3<f64>) {
    for c in 0..dim {
        out[i * dim + c] -= coef * d[c];
        out[j * dim + c] += coef * d[c];
    }
}

/// Eq. (MODEL): `da_i/dt = Σ_{j ∈ V_i} u_ij (a_i − a_j)`, written into `out`.
pub fn model_drift(sys: &System, a: &[f64], out: &mut [f64]) {
    let dim = sys.dim();
    out.iter_mut().for_each(|v| *v = 0.0);
    for (k, &(i, j)) in sys.graph.edges().iter().enumerate() {
        let (i, j) = (i as usize, j as usize);
        let d = edge_vector(a, dim, i, j);
        let u = control_law_u(&d, &target_edge_vector(sys, k));
        // a_i moves by u (a_i − a_j) = −u d, and a_j by +u d.
        add_to_edge_ends(out, dim, i, j, u, &d);
    }
}

/// Eq. (GRLI), exactly: `dΦ/dt = −2 Σ_{(i,j) ∈ E} u_ij² |a_i − a_j|²` (the paper drops
/// the factor 2).
pub fn lyapunov_derivative(sys: &System, a: &[f64]) -> f64 {
    let dim = sys.dim();
    let mut sum = 0.0;
    for (k, &(i, j)) in sys.graph.edges().iter().enumerate() {
        let d = edge_vector(a, dim, i as usize, j as usize);
        let u = control_law_u(&d, &target_edge_vector(sys, k));
        sum += u * u * d.norm_squared();
    }
    -2.0 * sum
}

/// Eq. (LAMBDA): `λ_ij(t) = σ(t) / |a_i − a_j|`, and 0 when `a_i = a_j`
/// (σ(t) = c1·exp(−c2·t) in the paper; other schedules in [`super::Schedule`]).
#[inline]
pub fn noise_amplitude_lambda(sigma_t: f64, d: &Vector3<f64>) -> f64 {
    let len = d.norm();
    if len == 0.0 {
        0.0
    } else {
        sigma_t / len
    }
}

/// Eq. (SGS), one Itô Euler–Maruyama step of length `dt` from time `t`:
/// `a_i ← a_i + Σ_j (u_ij dt + λ_ij √dt ξ_ij)(a_i − a_j)`, with one standard normal
/// `xi[e]` per edge, shared by both ends (so the centroid never moves). Every increment
/// is computed from the state at `t`. `scratch` has the length of `a`.
pub fn sgs_euler_maruyama_step(
    sys: &System,
    a: &mut [f64],
    t: f64,
    dt: f64,
    xi: &[f64],
    scratch: &mut [f64],
) {
    let dim = sys.dim();
    let sigma_t = sys.cooling.sigma(t);
    let sqrt_dt = dt.sqrt();
    scratch.iter_mut().for_each(|v| *v = 0.0);
    for (k, &(i, j)) in sys.graph.edges().iter().enumerate() {
        let (i, j) = (i as usize, j as usize);
        let d = edge_vector(a, dim, i, j);
        let u = control_law_u(&d, &target_edge_vector(sys, k));
        let lambda = noise_amplitude_lambda(sigma_t, &d);
        add_to_edge_ends(scratch, dim, i, j, u * dt + lambda * sqrt_dt * xi[k], &d);
    }
    a.iter_mut().zip(scratch.iter()).for_each(|(x, dx)| *x += dx);
}

/// Eq. (SGS) by Heun's trapezoidal drift ([`super::Scheme::Heun`]): the Euler–Maruyama
/// step gives `x̄`, then `a ← x̄ + dt/2·(f(x̄) − f(a))` with `f` the drift of eq. (MODEL);
/// the noise term is the Euler–Maruyama one, `g(a)·ΔW`. `f0` and `f1` have the length of `a`.
// One argument per buffer, as the kernels' twins have them.
#[allow(clippy::too_many_arguments)]
pub fn sgs_heun_step(
    sys: &System,
    a: &mut [f64],
    t: f64,
    dt: f64,
    xi: &[f64],
    scratch: &mut [f64],
    f0: &mut [f64],
    f1: &mut [f64],
) {
    model_drift(sys, a, f0);
    sgs_euler_maruyama_step(sys, a, t, dt, xi, scratch);
    model_drift(sys, a, f1);
    a.iter_mut().zip(f1.iter().zip(f0.iter())).for_each(|(x, (g1, g0))| *x += 0.5 * dt * (g1 - g0));
}

/// The length |a_j − a_i| of every edge, written into `out`.
pub fn edge_lengths(sys: &System, a: &[f64], out: &mut [f64]) {
    let dim = sys.dim();
    for (k, &(i, j)) in sys.graph.edges().iter().enumerate() {
        out[k] = edge_vector(a, dim, i as usize, j as usize).norm();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Cooling, Graph, TargetSpec, Targets};

    fn paper_star() -> System {
        let t = Targets::build(&TargetSpec::Paper, 5, None, 0).unwrap();
        System::new(Graph::star(5).unwrap(), t, Cooling::default()).unwrap()
    }

    #[test]
    fn control_law_vanishes_on_target_and_at_collision() {
        let v = |x: f64, y: f64| Vector3::new(x, y, 0.0);
        assert_eq!(control_law_u(&v(1.0, 2.0), &v(1.0, 2.0)), 0.0);
        assert_eq!(control_law_u(&v(0.0, 0.0), &v(1.0, 2.0)), 0.0);
        // Twice the target length: u = 1/2 − 1.
        assert!((control_law_u(&v(2.0, 0.0), &v(1.0, 0.0)) + 0.5).abs() < 1e-15);
    }

    #[test]
    fn target_is_an_equilibrium_with_zero_phi() {
        let sys = paper_star();
        let b = sys.targets.b.clone();
        let mut f = vec![1.0; 10];
        model_drift(&sys, &b, &mut f);
        assert!(f.iter().all(|v| *v == 0.0));
        assert_eq!(lyapunov_phi(&b, &b), 0.0);
        assert_eq!(lyapunov_derivative(&sys, &b), 0.0);
    }

    #[test]
    fn derivative_is_gradient_times_drift() {
        // dΦ/dt = Σ_i <2(a_i − b_i), da_i/dt> must equal eq. GRLI with its factor 2.
        let sys = paper_star();
        let a = [1.0, 2.0, -2.0, -1.0, 1.0, -1.0, 3.0, -2.0, -3.0, 2.0];
        let mut f = vec![0.0; 10];
        model_drift(&sys, &a, &mut f);
        let chain: f64 = (0..10).map(|k| 2.0 * (a[k] - sys.targets.b[k]) * f[k]).sum();
        let grli = lyapunov_derivative(&sys, &a);
        assert!((chain - grli).abs() < 1e-12 * grli.abs(), "{chain} vs {grli}");
        assert!(grli < 0.0);
    }

    #[test]
    fn em_step_conserves_the_centroid() {
        let sys = paper_star();
        let mut a = vec![1.0, 2.0, -2.0, -1.0, 1.0, -1.0, 3.0, -2.0, -3.0, 2.0];
        let mut s = vec![0.0; 10];
        sgs_euler_maruyama_step(&sys, &mut a, 0.0, 0.05, &[0.3, -1.2, 2.0, 0.7], &mut s);
        let c = crate::model::formation::centroid(&a, 2);
        assert!(c[0].abs() < 1e-14 && c[1].abs() < 1e-14, "{c:?}");
    }

    #[test]
    fn heun_step_conserves_the_centroid() {
        let sys = paper_star();
        let mut a = vec![1.0, 2.0, -2.0, -1.0, 1.0, -1.0, 3.0, -2.0, -3.0, 2.0];
        let (mut s, mut f0, mut f1) = (vec![0.0; 10], vec![0.0; 10], vec![0.0; 10]);
        sgs_heun_step(&sys, &mut a, 0.0, 0.05, &[0.3, -1.2, 2.0, 0.7], &mut s, &mut f0, &mut f1);
        let c = crate::model::formation::centroid(&a, 2);
        assert!(c[0].abs() < 1e-14 && c[1].abs() < 1e-14, "{c:?}");
    }

    /// Without noise the Heun step is the explicit trapezoidal rule, second order: halving
    /// h divides the error at t = 1 by about 4 (Euler–Maruyama's: by about 2).
    #[test]
    fn heun_drift_is_second_order_without_noise() {
        let mut sys = paper_star();
        sys.cooling.schedule = crate::model::Schedule::None;
        let a0 = vec![1.0, 2.0, -2.0, -1.0, 1.0, -1.0, 3.0, -2.0, -3.0, 2.0];
        let run = |h: f64, heun: bool| {
            let mut a = a0.clone();
            let (mut s, mut f0, mut f1) = (vec![0.0; 10], vec![0.0; 10], vec![0.0; 10]);
            let xi = [0.0; 4];
            for k in 0..(1.0 / h).round() as usize {
                if heun {
                    sgs_heun_step(&sys, &mut a, k as f64 * h, h, &xi, &mut s, &mut f0, &mut f1);
                } else {
                    sgs_euler_maruyama_step(&sys, &mut a, k as f64 * h, h, &xi, &mut s);
                }
            }
            a
        };
        let exact = run(1e-4, true);
        let err = |h, heun| {
            run(h, heun).iter().zip(&exact).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
        };
        let heun_ratio = err(0.02, true) / err(0.01, true);
        let em_ratio = err(0.02, false) / err(0.01, false);
        assert!((3.5..4.5).contains(&heun_ratio), "Heun error ratio {heun_ratio}");
        assert!((1.7..2.3).contains(&em_ratio), "Euler error ratio {em_ratio}");
    }
}
