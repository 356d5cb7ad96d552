//! The time-stepping schemes on the CPU: each agrees path by path with the `f64`
//! reference away from collisions (in `f64` and `f32`), and the noise averaging does what
//! it is for — at constant noise near the target (a linear relaxation) the stationary Φ of
//! Euler–Maruyama grows with the step while that of the averaged schemes does not.

use formation_ensemble::cpu::backend::{CpuKernel, Precision};
use formation_ensemble::kernel::{drive_all, BatchResult, PathKernel};
use formation_ensemble::model::Scheme;
use formation_ensemble::scenario::{Resolved, Scenario};
use formation_ensemble::verify::{compare, reference_records, CheckMode, VerifyOptions};

fn batches(kernel: &mut dyn PathKernel, res: &Resolved) -> Vec<BatchResult> {
    drive_all(res, kernel, None).unwrap()
}

fn near_target(graph: &str, scheme: Scheme) -> Resolved {
    Scenario {
        paths: 64,
        graph: graph.parse().unwrap(),
        init: "gaussian:0.05".parse().unwrap(),
        c1: 0.1,
        t_end: 100.0,
        dt: 0.05,
        checkpoints: 20,
        scheme,
        ..Scenario::default()
    }
    .resolve()
    .unwrap()
}

/// The CPU backend in `f64` (within 1e-6) and `f32` (within 2e-4) against the reference,
/// path by path, on the 64 paths of `res` (`what` names it in messages).
fn agrees_with_the_reference(res: &Resolved, what: &str) {
    let reference = reference_records(res, 0, 64);
    for (precision, tol) in [(Precision::F64, 1e-6), (Precision::F32, 2e-4)] {
        let got = batches(&mut CpuKernel::new(res, precision).unwrap(), res);
        let opts = VerifyOptions {
            mode: CheckMode::Pathwise,
            path_tolerance: tol,
            ..VerifyOptions::default()
        };
        let report = compare(res, &got, &reference, &opts);
        let worst = report.max_rel.iter().copied().fold(0.0, f64::max);
        println!("{what} {precision:?}: worst Φ deviation {worst:.2e}");
        assert!(report.passed(), "{what} in {precision:?}: {:?}", report.failures);
    }
}

#[test]
fn every_scheme_agrees_with_the_reference_path_by_path() {
    for scheme in Scheme::ALL {
        for graph in ["star", "circle", "path"] {
            agrees_with_the_reference(
                &near_target(graph, scheme),
                &format!("{scheme} on the {graph}"),
            );
        }
    }
}

/// Formations larger than the small kernel takes run on the lane kernel too, in the
/// precision asked for: a 40-agent circle and a 60-agent path graph in the plane agree
/// path by path with the reference in `f64` as closely as the small ones do (the large
/// kernel's `f32` twin, which the CPU backend ran them on before, misses 1e-6 by far).
#[test]
fn large_formations_agree_with_the_reference_in_either_precision() {
    for scheme in Scheme::ALL {
        for (graph, agents) in [("circle", 40), ("path", 60)] {
            let res = Scenario {
                agents: Some(agents),
                targets: "polygon:6".parse().unwrap(),
                ..near_target(graph, scheme).scenario
            }
            .resolve()
            .unwrap();
            assert!(!formation_ensemble::kernel::is_small(&res.system));
            agrees_with_the_reference(&res, &format!("{scheme} on the {graph} of {agents}"));
        }
    }
}

#[test]
fn schemes_differ_from_each_other() {
    // The agreement above has teeth: the four schemes give four different paths.
    let finals: Vec<Vec<f64>> = Scheme::ALL
        .iter()
        .map(|&s| {
            reference_records(&near_target("star", s), 0, 4).iter().map(|r| r.final_phi).collect()
        })
        .collect();
    for i in 0..4 {
        for j in i + 1..4 {
            assert_ne!(
                finals[i],
                finals[j],
                "{} and {} gave the same paths",
                Scheme::ALL[i],
                Scheme::ALL[j]
            );
        }
    }
}

/// Mean Φ over the second half of a run at constant noise σ = 0.02 from the target.
fn stationary_phi(graph: &str, scheme: Scheme, dt: f64) -> f64 {
    let res = Scenario {
        paths: 512,
        graph: graph.parse().unwrap(),
        init: "gaussian:0.01".parse().unwrap(),
        schedule: "constant".parse().unwrap(),
        c1: 0.02,
        t_end: 200.0,
        dt,
        checkpoints: 40,
        scheme,
        ..Scenario::default()
    }
    .resolve()
    .unwrap();
    let n_ck = res.grid.n_checkpoints();
    let (mut sum, mut n) = (0.0, 0usize);
    for b in batches(&mut CpuKernel::new(&res, Precision::F64).unwrap(), &res) {
        for p in b.phi.chunks(n_ck) {
            for &v in &p[n_ck / 2..] {
                sum += v as f64;
                n += 1;
            }
        }
    }
    sum / n as f64
}

/// What the noise averaging is for, measured: near the target at constant noise (a
/// linear relaxation) Euler–Maruyama's stationary Φ grows with the step (by about 2% at
/// dt 0.05 and 18% at dt 0.2 against dt 0.005, on both graphs), the averaged scheme's
/// does not. Small at the paper's dt 0.05: this is not where its step-size bias comes
/// from (see docs/numerics.md).
#[test]
fn averaged_noise_keeps_the_stationary_spread_at_large_steps() {
    for graph in ["star", "circle"] {
        let fine = stationary_phi(graph, Scheme::Em, 0.005);
        let em = stationary_phi(graph, Scheme::Em, 0.2) / fine;
        let lm = stationary_phi(graph, Scheme::Lm, 0.2) / fine;
        println!("{graph}: stationary Φ at dt 0.2 over Euler–Maruyama's at dt 0.005: em {em:.3}, lm {lm:.3}");
        assert!(em > 1.1, "{graph}: Euler–Maruyama {em}");
        assert!((0.95..1.05).contains(&lm), "{graph}: averaged noise {lm}");
    }
}
