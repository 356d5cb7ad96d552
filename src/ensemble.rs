//! Small statistics shared by the runner and the checks (Wilson intervals, sample
//! quantiles) and the deterministic baselines of a run.

use crate::cpu::reference::{integrate_adaptive, integrate_fixed, AdaptiveOptions, FixedMethod, PathRecord};
use crate::scenario::Resolved;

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
    let lo = if k == 0 { 0.0 } else { (centre - half).max(0.0) };
    let hi = if k as f64 == n { 1.0 } else { (centre + half).min(1.0) };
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

/// The deterministic (noise-free) runs from one initial condition, by three integrators:
/// explicit Euler and RK4 on the run's grid, and Dormand–Prince 5(4) at the scenario's
/// `rtol` (absolute tolerance 1% of it).
/// Where they passed near-collisions their plateaus differ; none of them is "the" answer.
pub fn deterministic_baselines(res: &Resolved, a0: &[f64]) -> Vec<(&'static str, PathRecord)> {
    let mut sys = res.system.clone();
    sys.cooling.schedule = crate::model::Schedule::None;
    vec![
        ("euler", integrate_fixed(&sys, a0, FixedMethod::Euler, &res.grid, &res.record)),
        ("rk4", integrate_fixed(&sys, a0, FixedMethod::Rk4, &res.grid, &res.record)),
        (
            "dopri5",
            integrate_adaptive(
                &sys,
                a0,
                &res.grid,
                &AdaptiveOptions { rtol: res.scenario.rtol, atol: res.scenario.rtol * 1e-2, ..AdaptiveOptions::default() },
                &res.record,
            ),
        ),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_known_values() {
        // Reference values (Wilson 1927; e.g. Newcombe 1998, table I): 81/263 → 0.2553..0.3662.
        let (lo, hi) = wilson_interval(81, 263, Z95);
        assert!((lo - 0.2553).abs() < 5e-4 && (hi - 0.3662).abs() < 5e-4, "{lo} {hi}");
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
}
