//! The paper's claims as tests: Lyapunov decrease (Theorem 1), centroid invariance of the
//! SDE (Theorem 2), the tree equilibrium condition (Lemma 3 / Theorem 4), and the two
//! examples of Section 4.

use formation_ensemble::cpu::reference::*;
use formation_ensemble::model::equations::*;
use formation_ensemble::model::formation::centroid;
use formation_ensemble::model::*;
use formation_ensemble::scenario::{RecordOptions, TimeGrid};
use nalgebra::DVector;

fn system(graph: Graph, targets: Targets, cooling: Cooling) -> System {
    System::new(graph, targets, cooling).unwrap()
}

fn deterministic() -> Cooling {
    Cooling { schedule: Schedule::None, ..Cooling::default() }
}

fn min_edge(sys: &System, a: &[f64]) -> f64 {
    let mut l = vec![0.0; sys.graph.n_edges()];
    edge_lengths(sys, a, &mut l);
    l.into_iter().fold(f64::INFINITY, f64::min)
}

/// Theorem 1: along RK4 solutions Φ never increases, and eq. GRLI (with its factor 2)
/// matches a central difference of Φ.
#[test]
fn lyapunov_decreases_along_rk4_solutions() {
    let graphs = [
        Graph::star(6).unwrap(),
        Graph::circle(6).unwrap(),
        Graph::path(6).unwrap(),
        Graph::complete(6).unwrap(),
        Graph::random_tree(6, 3).unwrap(),
    ];
    let mut checked_fd = 0;
    for (gk, g) in graphs.into_iter().enumerate() {
        for dim in [2, 3] {
            let targets =
                Targets::build(&TargetSpec::Random { scale: 1.0 }, 6, Some(dim), 10 + gk as u64)
                    .unwrap();
            let sys = system(g.clone(), targets.clone(), deterministic());
            for path in 0..4 {
                let mut a = DVector::from_vec(
                    InitialCondition::Gaussian { sigma: 0.4 }.sample(&targets, 77, path),
                );
                let mut work = rk4_work(a.len());
                let h = 0.005;
                let mut phi = lyapunov_phi(a.as_slice(), &targets.b);
                for step in 0..4000 {
                    let before = a.clone();
                    rk4_step(&sys, &mut a, h, &mut work);
                    let next = lyapunov_phi(a.as_slice(), &targets.b);
                    // Where an edge is nearly collapsed the field is discontinuous and a
                    // fixed step can overshoot; Theorem 1 concerns the smooth flow.
                    let smooth =
                        min_edge(&sys, before.as_slice()).min(min_edge(&sys, a.as_slice())) > 0.05;
                    if smooth {
                        assert!(
                            next <= phi * (1.0 + 1e-12) + 1e-15,
                            "{} dim {dim} path {path} step {step}: Φ rose {phi} → {next}",
                            g.name()
                        );
                    }
                    if smooth && step % 500 == 100 {
                        // Central difference of Φ with two half steps of RK4 either side.
                        let eps = 1e-4;
                        let (mut fwd, mut bwd) = (before.clone(), before.clone());
                        rk4_step(&sys, &mut fwd, eps, &mut work);
                        rk4_step(&sys, &mut bwd, -eps, &mut work);
                        let fd = (lyapunov_phi(fwd.as_slice(), &targets.b)
                            - lyapunov_phi(bwd.as_slice(), &targets.b))
                            / (2.0 * eps);
                        let exact = lyapunov_derivative(&sys, before.as_slice());
                        assert!(
                            (fd - exact).abs() <= 1e-6 * exact.abs().max(1e-3),
                            "dΦ/dt {exact} vs finite difference {fd}"
                        );
                        checked_fd += 1;
                    }
                    phi = next;
                }
            }
        }
    }
    assert!(checked_fd > 50, "only {checked_fd} derivative checks ran");
}

/// Theorem 2: the centroid of the SDE never moves (10^5 Euler–Maruyama steps).
#[test]
fn centroid_is_invariant_under_the_sde() {
    for (g, dim) in [(Graph::circle(5).unwrap(), 2), (Graph::random_tree(7, 5).unwrap(), 3)] {
        let n = g.n_agents();
        let targets = if n == 5 {
            Targets::build(&TargetSpec::Paper, 5, None, 0).unwrap()
        } else {
            Targets::build(&TargetSpec::Random { scale: 1.0 }, n, Some(dim), 2).unwrap()
        };
        let sys = system(g, targets.clone(), Cooling { c1: 1.0, ..Cooling::default() });
        let a0 = InitialCondition::Box { half: 3.0 }.sample(&targets, 4, 0);
        let grid = TimeGrid { dt: 0.05, steps: 100_000, checkpoint_every: 10_000 };
        let r = simulate_sde_path(&sys, &a0, 9, 0, &grid, Scheme::Em, &RecordOptions::default());
        assert!(!r.failed);
        let (c0, c1) = (centroid(&a0, dim), centroid(&r.final_state, dim));
        let moved: f64 = c0.iter().zip(&c1).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
        assert!(moved < 1e-9, "centroid moved by {moved}");
        // The path really moved: Φ changed.
        assert!((r.phi[0] - r.final_phi).abs() > 1e-3);
    }
}

/// Lemma 3 / Theorem 4: on a tree every equilibrium has all u_ij = 0, i.e. each edge
/// vector d = a_j − a_i lies on the sphere |d − (b_j − b_i)/2| = |b_j − b_i|/2.
#[test]
fn tree_runs_end_on_the_equilibrium_spheres() {
    let mut runs = 0;
    for seed in 0..6u64 {
        for dim in [1, 2, 3] {
            let n = 5 + seed as usize;
            let g = Graph::random_tree(n, seed).unwrap();
            let targets =
                Targets::build(&TargetSpec::Random { scale: 1.0 }, n, Some(dim), seed).unwrap();
            let sys = system(g, targets.clone(), deterministic());
            let a0 = InitialCondition::Gaussian { sigma: 0.8 }.sample(&targets, seed, dim as u32);
            // RK4 at a fixed step: its fixed points are exactly the equilibria of eq. MODEL,
            // so u_ij → 0 to rounding once the path settles.
            let grid = TimeGrid { dt: 0.01, steps: 20_000, checkpoint_every: 20_000 };
            let r = integrate_fixed(&sys, &a0, FixedMethod::Rk4, &grid, &RecordOptions::default());
            assert!(!r.failed);
            let a = &r.final_state;
            for (k, &(i, j)) in sys.graph.edges().iter().enumerate() {
                let d = edge_vector(a, dim, i as usize, j as usize);
                let e = target_edge_vector(&sys, k);
                let u = control_law_u(&d, &e);
                let e_len = e.norm();
                let off = (d - e / 2.0).norm();
                let len = d.norm();
                assert!(u.abs() < 1e-6, "tree seed {seed} dim {dim} edge {k}: u = {u}");
                assert!(
                    len == 0.0 || (off - e_len / 2.0).abs() < 1e-6 * e_len.max(1.0),
                    "edge {k} off the sphere by {}",
                    off - e_len / 2.0
                );
            }
            runs += 1;
        }
    }
    assert_eq!(runs, 18);
}

fn paper(graph: Graph, cooling: Cooling) -> (System, Vec<f64>) {
    let t = Targets::build(&TargetSpec::Paper, 5, None, 0).unwrap();
    let a0 = InitialCondition::build(&InitSpec::Paper, &t, false).unwrap().sample(&t, 0, 0);
    (system(graph, t, cooling), a0)
}

/// Section 4: from INIT1 the deterministic system stays well above Φ = 0 whatever the
/// integrator, after near-collisions; the annealed system with c1 = 0.5, c2 = 0.001
/// drives Φ far below that on most paths.
#[test]
fn paper_examples_star_and_circle() {
    let opts = RecordOptions::default();
    for g in [Graph::star(5).unwrap(), Graph::circle(5).unwrap()] {
        let (det, a0) = paper(g.clone(), deterministic());
        assert_eq!(lyapunov_phi(&a0, &det.targets.b), 32.0);
        let grid = TimeGrid { dt: 0.01, steps: 10_000, checkpoint_every: 1000 };
        let mut plateaus = vec![];
        for r in [
            integrate_fixed(&det, &a0, FixedMethod::Euler, &grid, &opts),
            integrate_fixed(&det, &a0, FixedMethod::Rk4, &grid, &opts),
            integrate_adaptive(&det, &a0, &grid, &AdaptiveOptions::default(), &opts),
        ] {
            assert!(!r.failed);
            assert!(r.final_phi > 0.5, "{}: deterministic Φ(T) = {}", g.name(), r.final_phi);
            // It settled: Φ no longer changes over the last half of the horizon.
            let half = r.phi[r.phi.len() / 2];
            assert!((half - r.final_phi).abs() < 1e-6 * r.final_phi);
            assert!(!r.near_collisions.is_empty(), "{}: no near-collision reported", g.name());
            assert!(r
                .near_collisions
                .iter()
                .all(|c| c.time < 20.0 && c.length < opts.collision_threshold));
            plateaus.push(r.final_phi);
        }
        let floor = plateaus.iter().copied().fold(f64::INFINITY, f64::min);

        let (annealed, a0) = paper(g.clone(), Cooling::default());
        let grid = TimeGrid { dt: 0.05, steps: 40_000, checkpoint_every: 4000 };
        let paths = 24;
        let below = (0..paths)
            .filter(|&p| {
                let r = simulate_sde_path(&annealed, &a0, 2016, p, &grid, Scheme::Em, &opts);
                !r.failed && r.final_phi < 0.1 * floor
            })
            .count();
        assert!(
            below >= paths as usize * 4 / 5,
            "{}: only {below}/{paths} annealed paths below {}",
            g.name(),
            0.1 * floor
        );
    }
}
