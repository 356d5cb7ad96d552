//! Runs an ensemble of sample paths and summarizes it: how many paths reach Φ < ε, with
//! Wilson intervals, and when.

use crate::cpu::reference::{
    integrate_adaptive, integrate_fixed, simulate_sde_path, AdaptiveOptions, FixedMethod,
    PathRecord,
};
use crate::scenario::Resolved;
use rayon::prelude::*;

/// What the summary needs of one path, whichever backend ran it.
#[derive(Clone, Debug, PartialEq)]
pub struct PathOutcome {
    /// Φ at T (meaningless when `failed`).
    pub final_phi: f64,
    /// For each ε, the first time Φ < ε.
    pub first_hit: Vec<Option<f64>>,
    /// The shortest edge length seen.
    pub min_edge_length: f64,
    /// A non-finite value appeared.
    pub failed: bool,
}

impl From<&PathRecord> for PathOutcome {
    fn from(r: &PathRecord) -> Self {
        PathOutcome {
            final_phi: r.final_phi,
            first_hit: r.first_hit.clone(),
            min_edge_length: r.min_edge_length,
            failed: r.failed,
        }
    }
}

/// The Wilson score interval for `k` successes in `n` trials at normal quantile `z`
/// (1.959964 for 95%). Returns `(low, high)`; `(0, 1)` when `n = 0`.
pub fn wilson_interval(k: u64, n: u64, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let n = n as f64;
    let p = k as f64 / n;
    let z2 = z * z;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denom;
    // At k = 0 and k = n the bounds are exactly 0 and 1; keep rounding from moving them.
    let lo = if k == 0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if k as f64 == n {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    (lo, hi)
}

/// The 95% normal quantile.
pub const Z95: f64 = 1.959_963_984_540_054;

/// The `q`-quantile of sorted data (linear interpolation between order statistics).
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// Per-ε convergence numbers.
#[derive(Clone, Debug, PartialEq)]
pub struct Convergence {
    /// The threshold.
    pub eps: f64,
    /// Paths with Φ(T) < ε (failed paths never count).
    pub converged: u64,
    /// converged / paths.
    pub probability: f64,
    /// 95% Wilson interval of the probability.
    pub wilson95: (f64, f64),
    /// 10/50/90% quantiles of the first time Φ < ε, over the paths that got there.
    pub hit_time_quantiles: Option<[f64; 3]>,
    /// Paths that reached Φ < ε at some time.
    pub ever_hit: u64,
}

/// A short summary of an ensemble.
#[derive(Clone, Debug, PartialEq)]
pub struct Summary {
    /// Paths run.
    pub paths: u64,
    /// Paths that failed (non-finite values): counted, never averaged.
    pub failed: u64,
    /// Per-ε numbers.
    pub convergence: Vec<Convergence>,
    /// Final Φ: min, 5/25/50/75/95%, max, over the paths that did not fail.
    pub final_phi_quantiles: [f64; 7],
    /// Paths whose minimum edge length fell below the collision threshold.
    pub near_collision_paths: u64,
    /// 5/50/95% quantiles of each path's minimum edge length.
    pub min_edge_quantiles: [f64; 3],
}

impl Summary {
    /// Summarizes path outcomes against thresholds `eps`.
    pub fn from_outcomes(outcomes: &[PathOutcome], eps: &[f64], collision_threshold: f64) -> Self {
        let paths = outcomes.len() as u64;
        let ok: Vec<&PathOutcome> = outcomes.iter().filter(|o| !o.failed).collect();
        let failed = paths - ok.len() as u64;
        let mut finals: Vec<f64> = ok.iter().map(|o| o.final_phi).collect();
        finals.sort_by(f64::total_cmp);
        let fq = [0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0].map(|q| quantile_sorted(&finals, q));
        let convergence = eps
            .iter()
            .enumerate()
            .map(|(k, &e)| {
                let converged = ok.iter().filter(|o| o.final_phi < e).count() as u64;
                let mut hits: Vec<f64> = ok.iter().filter_map(|o| o.first_hit[k]).collect();
                hits.sort_by(f64::total_cmp);
                Convergence {
                    eps: e,
                    converged,
                    probability: converged as f64 / paths as f64,
                    wilson95: wilson_interval(converged, paths, Z95),
                    hit_time_quantiles: (!hits.is_empty())
                        .then(|| [0.1, 0.5, 0.9].map(|q| quantile_sorted(&hits, q))),
                    ever_hit: hits.len() as u64,
                }
            })
            .collect();
        let mut mins: Vec<f64> = ok.iter().map(|o| o.min_edge_length).collect();
        mins.sort_by(f64::total_cmp);
        Summary {
            paths,
            failed,
            convergence,
            final_phi_quantiles: fq,
            near_collision_paths: ok
                .iter()
                .filter(|o| o.min_edge_length < collision_threshold)
                .count() as u64,
            min_edge_quantiles: [0.05, 0.5, 0.95].map(|q| quantile_sorted(&mins, q)),
        }
    }
}

/// Runs every path of the scenario on the `f64` CPU reference, in parallel over paths.
pub fn run_reference(res: &Resolved) -> Vec<PathOutcome> {
    let seed = res.scenario.seed;
    (0..res.scenario.paths as u32)
        .into_par_iter()
        .map(|p| {
            let a0 = res.init.sample(&res.system.targets, seed, p);
            let r = simulate_sde_path(&res.system, &a0, seed, p, &res.grid, &res.record);
            PathOutcome::from(&r)
        })
        .collect()
}

/// The deterministic (noise-free) runs from one initial condition, by three integrators:
/// explicit Euler and RK4 on the run's grid, and Dormand–Prince 5(4) at a tight tolerance.
/// Where they passed near-collisions their plateaus differ; none of them is "the" answer.
pub fn deterministic_baselines(res: &Resolved, a0: &[f64]) -> Vec<(&'static str, PathRecord)> {
    let mut sys = res.system.clone();
    sys.cooling.schedule = crate::model::Schedule::None;
    vec![
        (
            "euler",
            integrate_fixed(&sys, a0, FixedMethod::Euler, &res.grid, &res.record),
        ),
        (
            "rk4",
            integrate_fixed(&sys, a0, FixedMethod::Rk4, &res.grid, &res.record),
        ),
        (
            "dopri5",
            integrate_adaptive(
                &sys,
                a0,
                &res.grid,
                &AdaptiveOptions::default(),
                &res.record,
            ),
        ),
    ]
}

/// The outcomes of one batch (GPU or CPU backend), in path order; a hitting step `s`
/// becomes the time `s·dt`.
pub fn outcomes_from_batch(
    res: &Resolved,
    batch: &crate::gpu::engine::BatchResult,
) -> Vec<PathOutcome> {
    (0..batch.n_paths as usize)
        .map(|k| {
            let st = &batch.stats[k];
            let phi = batch.final_phi[k];
            PathOutcome {
                final_phi: phi,
                first_hit: (0..res.record.eps.len())
                    .map(|e| {
                        (st.hit_step[e] != crate::gpu::types::NEVER)
                            .then(|| st.hit_step[e] as f64 * res.grid.dt)
                    })
                    .collect(),
                min_edge_length: st.min_edge as f64,
                failed: st.failed != 0 || !phi.is_finite(),
            }
        })
        .collect()
}

/// Runs every path of the scenario on the GPU and returns their outcomes.
pub fn run_gpu(
    ctx: &crate::gpu::GpuContext,
    res: &Resolved,
    opts: &crate::gpu::engine::GpuRunOptions,
    progress: &mut dyn FnMut(u64) -> bool,
) -> crate::Result<(Vec<PathOutcome>, crate::gpu::engine::GpuRunInfo)> {
    let mut outcomes = Vec::with_capacity(res.scenario.paths as usize);
    let info = crate::gpu::engine::run_paths(
        ctx,
        res,
        0,
        res.scenario.paths as u32,
        opts,
        progress,
        &mut |batch| {
            outcomes.extend(outcomes_from_batch(res, &batch));
            Ok(())
        },
    )?;
    Ok((outcomes, info))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_known_values() {
        // Reference values (Wilson 1927; e.g. Newcombe 1998, table I): 81/263 → 0.2553..0.3662.
        let (lo, hi) = wilson_interval(81, 263, Z95);
        assert!(
            (lo - 0.2553).abs() < 5e-4 && (hi - 0.3662).abs() < 5e-4,
            "{lo} {hi}"
        );
        // 0 of 10 → 0 .. 0.2775; 10 of 10 → 0.7225 .. 1.
        let (lo, hi) = wilson_interval(0, 10, Z95);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 5e-4);
        let (lo, hi) = wilson_interval(10, 10, Z95);
        assert!((lo - 0.7225).abs() < 5e-4 && hi == 1.0);
    }

    #[test]
    fn quantiles_interpolate() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(quantile_sorted(&v, 0.0), 1.0);
        assert_eq!(quantile_sorted(&v, 1.0), 4.0);
        assert_eq!(quantile_sorted(&v, 0.5), 2.5);
    }

    #[test]
    fn failed_paths_are_counted_not_averaged() {
        let ok = PathOutcome {
            final_phi: 0.001,
            first_hit: vec![Some(1.0)],
            min_edge_length: 1.0,
            failed: false,
        };
        let bad = PathOutcome {
            final_phi: f64::NAN,
            first_hit: vec![None],
            min_edge_length: f64::NAN,
            failed: true,
        };
        let s = Summary::from_outcomes(&[ok.clone(), bad, ok], &[0.01], 0.05);
        assert_eq!(s.failed, 1);
        assert_eq!(s.convergence[0].converged, 2);
        assert!((s.convergence[0].probability - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(s.final_phi_quantiles[6], 0.001);
    }
}
