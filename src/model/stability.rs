//! How long a step the schemes can take near the target formation. Linearized at the
//! targets (Φ = 0), the drift of eq. (MODEL) is dx/dt = −M x for the deviation
//! x = a − b, with M = Σ_{(i,j) ∈ E} (e_i − e_j)(e_i − e_j)ᵀ ⊗ P_ij and P_ij the
//! projection onto the target edge b_j − b_i: eq. (DEFIU)'s u_ij ≈ −⟨b_j − b_i, δ⟩/|b_j − b_i|²
//! for the edge's deviation δ, so that −u_ij (a_j − a_i) ≈ P_ij δ (where b_i = b_j,
//! u_ij = −1 and P_ij is the identity). M is symmetric and positive semi-definite, and
//! xᵀM x = Σ δᵀP δ is eq. (GRLI)'s −½ dΦ/dt to first order. Euler–Maruyama's drift
//! maps x to (I − dt·M) x and Heun's to (I − dt·M + dt²M²/2) x: both contract near the
//! targets only when dt·λ_max(M) < 2. Above that step the target formation repels
//! every path (deviations along the fastest mode grow by |1 − dt·λ_max| > 1 a step), so
//! no path can settle there, whatever the noise (the noise of eq. (SGS) is additive
//! near the targets and leaves the condition as it is).

use super::equations::target_edge_vector;
use super::System;
use nalgebra::{DMatrix, Matrix3, SymmetricEigen};

/// Formations of at most this many coordinates N·n get λ_max(M) from the dense matrix's
/// eigenvalues (nalgebra); larger ones a lower bound from power iteration.
pub const DENSE_MAX_COORDS: usize = 300;

/// Power iterations at most for a large formation's λ_max(M).
pub const POWER_ITERATIONS: usize = 2000;

/// Edge-coordinate products at most that power iteration spends (fewer iterations than
/// [`POWER_ITERATIONS`] for formations of over 10^5 edge coordinates, never under 50):
/// what a note before a run may cost, about a second on one core.
pub const POWER_WORK: usize = 200_000_000;

/// The projection P_ij of eq. (DEFIU) linearized at target edge `k` (e = b_j − b_i):
/// eeᵀ/|e|², or the identity where e = 0 (only its first n rows and columns are read).
fn target_edge_projection(sys: &System, k: usize) -> Matrix3<f64> {
    let e = target_edge_vector(sys, k);
    let n2 = e.norm_squared();
    if n2 > 0.0 {
        e * e.transpose() / n2
    } else {
        Matrix3::identity()
    }
}

/// Every edge's [`target_edge_projection`], in edge order.
fn target_edge_projections(sys: &System) -> Vec<Matrix3<f64>> {
    (0..sys.graph.n_edges()).map(|k| target_edge_projection(sys, k)).collect()
}

/// The drift of eq. (MODEL) linearized at the targets, applied to a deviation `x`
/// (flat, agent-major): `out = M x`, so that dx/dt = −`out`.
pub fn linearized_drift_at_targets(sys: &System, x: &[f64], out: &mut [f64]) {
    apply_drift_matrix(sys, &target_edge_projections(sys), x, out);
}

/// `out = M x` from the edges' projections `p` (computed once for all of power
/// iteration's products).
fn apply_drift_matrix(sys: &System, p: &[Matrix3<f64>], x: &[f64], out: &mut [f64]) {
    let dim = sys.dim();
    out.iter_mut().for_each(|v| *v = 0.0);
    for (&(i, j), p) in sys.graph.edges().iter().zip(p) {
        let (i, j) = (i as usize, j as usize);
        for r in 0..dim {
            let pd: f64 = (0..dim).map(|c| p[(r, c)] * (x[i * dim + c] - x[j * dim + c])).sum();
            out[i * dim + r] += pd;
            out[j * dim + r] -= pd;
        }
    }
}

/// M as a dense matrix (N·n × N·n).
fn dense_drift_matrix(sys: &System) -> DMatrix<f64> {
    let (dim, nc) = (sys.dim(), sys.n_coords());
    let mut m = DMatrix::zeros(nc, nc);
    for (&(i, j), p) in sys.graph.edges().iter().zip(target_edge_projections(sys)) {
        let (i, j) = (i as usize, j as usize);
        for r in 0..dim {
            for c in 0..dim {
                m[(i * dim + r, i * dim + c)] += p[(r, c)];
                m[(j * dim + r, j * dim + c)] += p[(r, c)];
                m[(i * dim + r, j * dim + c)] -= p[(r, c)];
                m[(j * dim + r, i * dim + c)] -= p[(r, c)];
            }
        }
    }
    m
}

/// λ_max(M) by power iteration from a fixed start with a component along every
/// coordinate, stopped after [`POWER_ITERATIONS`] (fewer within [`POWER_WORK`]) or once
/// the Rayleigh quotient moved by less than 1e-10 of itself: a lower bound (a Rayleigh
/// quotient never exceeds λ_max).
pub fn power_iteration_rate(sys: &System) -> f64 {
    let nc = sys.n_coords();
    let iterations =
        (POWER_WORK / (sys.graph.n_edges() * sys.dim()).max(1)).clamp(50, POWER_ITERATIONS);
    // Irrational steps of the golden ratio: no coordinate zero, no pattern the graph shares.
    let mut x: Vec<f64> =
        (0..nc).map(|k| 0.5 + ((k as f64 + 1.0) * 0.618_033_988_749_895).fract()).collect();
    let mut y = vec![0.0; nc];
    let projections = target_edge_projections(sys);
    let mut rate = 0.0;
    for _ in 0..iterations {
        let norm = x.iter().map(|v| v * v).sum::<f64>().sqrt();
        if norm == 0.0 {
            return 0.0;
        }
        x.iter_mut().for_each(|v| *v /= norm);
        apply_drift_matrix(sys, &projections, &x, &mut y);
        let next: f64 = x.iter().zip(&y).map(|(a, b)| a * b).sum();
        std::mem::swap(&mut x, &mut y);
        let settled = (next - rate).abs() <= 1e-10 * next.abs();
        rate = next;
        if settled {
            break;
        }
    }
    rate
}

/// The fastest rate λ_max(M) of the drift linearized at the targets: exact (the dense
/// matrix's eigenvalues) up to [`DENSE_MAX_COORDS`] coordinates, a lower bound from
/// [`power_iteration_rate`] above.
pub fn largest_drift_rate(sys: &System) -> f64 {
    if sys.n_coords() <= DENSE_MAX_COORDS {
        SymmetricEigen::new(dense_drift_matrix(sys)).eigenvalues.max()
    } else {
        power_iteration_rate(sys)
    }
}

/// An upper bound on λ_max(M) that costs nothing: 2 × the largest degree (each
/// projection has norm 1, so xᵀM x = Σ δᵀP δ ≤ Σ |x_i − x_j|² ≤ 2·max degree·|x|²).
pub fn drift_rate_bound(sys: &System) -> f64 {
    2.0 * sys.graph.degrees().into_iter().max().unwrap_or(0) as f64
}

/// Where a step `dt` is too long for the targets to be stable (dt·λ_max(M) ≥ 2, for
/// Euler–Maruyama and Heun alike): `Some(λ_max)`; None where it is short enough, or
/// where a large formation's lower bound on λ_max cannot tell. Steps below
/// 2/[`drift_rate_bound`] are answered without computing λ_max.
pub fn unstable_step_rate(sys: &System, dt: f64) -> Option<f64> {
    if dt * drift_rate_bound(sys) < 2.0 {
        return None;
    }
    let rate = largest_drift_rate(sys);
    (dt * rate >= 2.0).then_some(rate)
}

/// A step too long for the target formation to hold, with its numbers: what the step
/// note says and `summary.json` records (`unstable_step`).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct UnstableStep {
    /// The step dt.
    pub dt: f64,
    /// λ_max(M) of the drift linearized at the targets.
    pub lambda_max: f64,
    /// dt·λ_max (≥ 2).
    pub dt_lambda_max: f64,
    /// 2/λ_max: the steps below it let the targets hold.
    pub stable_below: f64,
}

/// [`unstable_step_rate`] with its numbers: None where `dt` is short enough (or a large
/// formation's lower bound on λ_max cannot tell).
pub fn unstable_step(sys: &System, dt: f64) -> Option<UnstableStep> {
    let rate = unstable_step_rate(sys, dt)?;
    Some(UnstableStep { dt, lambda_max: rate, dt_lambda_max: dt * rate, stable_below: 2.0 / rate })
}

impl UnstableStep {
    /// The notice: which step, λ_max, dt·λ_max and the steps that would do (λ_max and
    /// what follows from it in 3 significant digits).
    pub fn note(&self) -> String {
        use crate::error::{show_in_digits, show_num};
        format!(
            "note: dt = {} is too long for the target formation to hold: linearized at the targets the drift's fastest rate is λ_max = {}, and with dt·λ_max = {} ≥ 2 every scheme pushes the paths away from the targets, so none can settle there; steps below 2/λ_max = {} can",
            show_num(self.dt),
            show_in_digits(self.lambda_max, 3),
            show_in_digits(self.dt_lambda_max, 3),
            show_in_digits(self.stable_below, 3)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::equations::{lyapunov_phi, model_drift, sgs_heun_step};
    use crate::model::{Cooling, Graph, Schedule, TargetSpec, Targets};

    fn system(graph: Graph, dim: usize, seed: u64) -> System {
        let targets =
            Targets::build(&"random:3".parse().unwrap(), graph.n_agents(), Some(dim), seed)
                .unwrap();
        System::new(graph, targets, Cooling::default()).unwrap()
    }

    /// The linearization is eq. (MODEL)'s drift near the targets: f(b + εx)/ε → −M x.
    #[test]
    fn the_linearized_drift_is_the_models_near_the_targets() {
        for (graph, dim) in [
            (Graph::star(7).unwrap(), 2),
            (Graph::circle(9).unwrap(), 3),
            (Graph::complete(5).unwrap(), 1),
        ] {
            let sys = system(graph, dim, 3);
            let nc = sys.n_coords();
            let x: Vec<f64> = (0..nc).map(|k| ((k * 7919) % 13) as f64 / 13.0 - 0.5).collect();
            let (mut mx, mut f) = (vec![0.0; nc], vec![0.0; nc]);
            linearized_drift_at_targets(&sys, &x, &mut mx);
            let eps = 1e-7;
            let a: Vec<f64> = sys.targets.b.iter().zip(&x).map(|(b, x)| b + eps * x).collect();
            model_drift(&sys, &a, &mut f);
            let scale = mx.iter().map(|v| v.abs()).fold(0.0, f64::max);
            for (got, want) in f.iter().zip(&mx) {
                assert!(
                    (got / eps + want).abs() < 1e-5 * scale,
                    "{}-D {}: {got:e}/ε against −{want:e}",
                    dim,
                    sys.graph.name()
                );
            }
        }
    }

    /// The paper's examples: the star's λ_max is 3 and the circle's 2.71, so their step
    /// limits (0.667 and 0.739) are thirteen times the paper's dt = 0.05.
    #[test]
    fn the_papers_examples_are_stable_at_their_step() {
        let paper = |graph: Graph| {
            System::new(
                graph,
                Targets::build(&TargetSpec::Paper, 5, None, 0).unwrap(),
                Cooling::default(),
            )
            .unwrap()
        };
        for (sys, want) in
            [(paper(Graph::star(5).unwrap()), 3.0), (paper(Graph::circle(5).unwrap()), 2.71)]
        {
            let rate = largest_drift_rate(&sys);
            assert!((rate - want).abs() < 0.005, "{}: λ_max {rate}", sys.graph.name());
            assert_eq!(unstable_step_rate(&sys, 0.05), None);
            assert!(2.0 / rate > 13.0 * 0.05);
        }
    }

    /// Power iteration finds the dense eigenvalue, and neither passes the bound 2·(largest degree).
    #[test]
    fn power_iteration_finds_the_largest_rate() {
        for (graph, dim) in [
            (Graph::star(60).unwrap(), 2),
            (Graph::circle(40).unwrap(), 3),
            (Graph::random_tree(80, 5).unwrap(), 2),
        ] {
            let sys = system(graph, dim, 11);
            let exact = largest_drift_rate(&sys);
            let power = power_iteration_rate(&sys);
            println!(
                "{} in {dim}-D: λ_max {exact} (power iteration {power}, bound {})",
                sys.graph.name(),
                drift_rate_bound(&sys)
            );
            assert!(
                power <= exact * (1.0 + 1e-12) && power > exact * (1.0 - 1e-3),
                "{}: {power} against {exact}",
                sys.graph.name()
            );
            assert!(exact <= drift_rate_bound(&sys) * (1.0 + 1e-12));
        }
    }

    /// The step limit 2/λ_max is where the target formation turns from attracting to
    /// repelling: without noise, from near the targets, Euler's and Heun's schemes at
    /// 0.97 of the limit bring Φ down, at 1.03 of it Φ grows a thousandfold and more.
    #[test]
    fn below_the_step_limit_paths_settle_and_above_it_they_leave() {
        let sys = System {
            cooling: Cooling { schedule: Schedule::None, ..Cooling::default() },
            ..system(Graph::star(30).unwrap(), 2, 2)
        };
        let limit = 2.0 / largest_drift_rate(&sys);
        let nc = sys.n_coords();
        let start: Vec<f64> = sys
            .targets
            .b
            .iter()
            .enumerate()
            .map(|(k, b)| b + 1e-4 * (((k * 31) % 7) as f64 - 3.0))
            .collect();
        for heun in [false, true] {
            let run = |dt: f64| {
                let mut a = start.clone();
                let (mut s, mut f0, mut f1) = (vec![0.0; nc], vec![0.0; nc], vec![0.0; nc]);
                let xi = vec![0.0; sys.graph.n_edges()];
                for _ in 0..400 {
                    if heun {
                        sgs_heun_step(&sys, &mut a, 0.0, dt, &xi, &mut s, &mut f0, &mut f1);
                    } else {
                        crate::model::equations::sgs_euler_maruyama_step(
                            &sys, &mut a, 0.0, dt, &xi, &mut s,
                        );
                    }
                }
                lyapunov_phi(&a, &sys.targets.b)
            };
            let phi0 = lyapunov_phi(&start, &sys.targets.b);
            let (below, above) = (run(0.97 * limit), run(1.03 * limit));
            println!("heun {heun}: limit {limit:e}, Φ {phi0:e} → {below:e} below, {above:e} above");
            // Below, the fast modes die out (the slow ones, along the targets' null
            // directions, barely move in 400 steps); above, the fastest grows.
            assert!(
                below < phi0 && above > 1e3 * phi0,
                "heun {heun}: Φ {phi0:e} → {below:e} / {above:e}"
            );
            assert_eq!(unstable_step_rate(&sys, 0.97 * limit), None);
            assert!(unstable_step_rate(&sys, 1.03 * limit).is_some());
        }
    }
}
