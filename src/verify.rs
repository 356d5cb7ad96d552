//! GPU-versus-CPU agreement: the same paths on an engine (the GPU's or the CPU's `f32`, or
//! the CPU's `f64`) and on the `f64` reference, compared path by path and in distribution.
//!
//! # What agreement can mean
//! Annealed paths pass near collisions, where the direction of an edge is discontinuous
//! and `f32`-versus-`f64` rounding is amplified, so individual paths from the paper's
//! INIT1 part ways after a few hundred steps even with identical noise. Away from
//! collisions they stay together. Hence two checks:
//!
//! * **pathwise** (for collision-free settings): every path's Φ at every checkpoint within
//!   `path_tolerance` (default 2e-4) relative of the reference, each path's minimum edge
//!   length within the same tolerance, the same failed flags, and the raw Philox words of
//!   the run bit-identical;
//! * **distribution** (for any setting): for every ε, each engine's convergence fraction
//!   inside the other's 95% Wilson interval, and a two-sample Kolmogorov–Smirnov test on
//!   final Φ that does not reject at level `ks_alpha` (default 0.01).
//!
//! `auto` (the default) uses pathwise when no reference path came closer to a collision
//! than the collision threshold, and distribution otherwise.

use crate::cpu::backend::batch_from_records;
use crate::cpu::reference::{simulate_paths, PathRecord};
use crate::kernel::{sample_initial_conditions, BatchResult, Progress};
use crate::runner::accumulate;
use crate::scenario::Resolved;
use crate::stats::ks_two_sample;

/// Which check to apply.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum CheckMode {
    /// Pathwise when no reference path nears a collision, else distribution.
    Auto,
    /// Path by path.
    Pathwise,
    /// In distribution.
    Distribution,
}

impl CheckMode {
    /// Its `--mode` value, for reports.
    pub fn name(self) -> &'static str {
        match self {
            CheckMode::Auto => "auto",
            CheckMode::Pathwise => "pathwise",
            CheckMode::Distribution => "distribution",
        }
    }
}

/// Tolerances of [`compare`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VerifyOptions {
    /// Which check (default: auto).
    pub mode: CheckMode,
    /// Largest relative deviation of Φ and of the minimum edge length per path (default:
    /// 2e-4: f32 rounding grown along 2000 steps reached 1.05e-4 on the star of
    /// `tests/gpu_agreement.rs`, 128 paths × 41 checkpoints).
    pub path_tolerance: f64,
    /// Level of the Kolmogorov–Smirnov test (default: 0.01).
    pub ks_alpha: f64,
}

impl Default for VerifyOptions {
    fn default() -> Self {
        VerifyOptions { mode: CheckMode::Auto, path_tolerance: 2e-4, ks_alpha: 0.01 }
    }
}

impl VerifyOptions {
    /// Refuses a tolerance that is not a positive number and a test level outside (0, 1)
    /// (a level of 1 or more fails every comparison, one of 0 or less none).
    pub fn check(&self) -> crate::error::Result<()> {
        use crate::error::Error;
        if !(self.path_tolerance.is_finite() && self.path_tolerance > 0.0) {
            return Err(Error::invalid(
                "--tolerance",
                crate::error::show_num(self.path_tolerance),
                "a finite number > 0, e.g. 2e-4",
            ));
        }
        if !(self.ks_alpha > 0.0 && self.ks_alpha < 1.0) {
            return Err(Error::invalid(
                "--ks-alpha",
                crate::error::show_num(self.ks_alpha),
                "a level in (0, 1), e.g. 0.01",
            ));
        }
        Ok(())
    }
}

/// Per-ε convergence fractions of both engines.
#[derive(Clone, Debug, PartialEq)]
pub struct FractionCheck {
    /// The threshold.
    pub eps: f64,
    /// Engine fraction and its 95% Wilson interval.
    pub engine: (f64, (f64, f64)),
    /// Reference fraction and its 95% Wilson interval.
    pub reference: (f64, (f64, f64)),
    /// Each inside the other's interval.
    pub agree: bool,
}

/// The outcome of a comparison.
#[derive(Clone, Debug, PartialEq)]
pub struct VerifyReport {
    /// The check applied.
    pub mode: CheckMode,
    /// Why (for auto).
    pub reason: String,
    /// Checkpoint times.
    pub times: Vec<f64>,
    /// Per checkpoint: the largest relative deviation of Φ over paths.
    pub max_rel: Vec<f64>,
    /// Per checkpoint: the median relative deviation of Φ over paths.
    pub median_rel: Vec<f64>,
    /// The largest relative deviation of a path's minimum edge length.
    pub min_edge_max_rel: f64,
    /// Paths whose failed flags differ.
    pub failed_mismatch: u64,
    /// Paths compared path by path: those that failed on neither side (with none, the
    /// deviations are empty: maxima 0, medians NaN).
    pub compared_paths: u64,
    /// Per-ε fractions.
    pub fractions: Vec<FractionCheck>,
    /// Kolmogorov–Smirnov statistic and p-value on final Φ (NaN when a side has no path
    /// that finished without failing).
    pub ks: (f64, f64),
    /// The paths the test compares, those that did not fail: (engine, reference).
    pub ks_paths: (usize, usize),
    /// What failed; empty when the check passed.
    pub failures: Vec<String>,
}

impl VerifyReport {
    /// True when the applied check passed.
    pub fn passed(&self) -> bool {
        self.failures.is_empty()
    }
}

/// The memory `ensemble verify` holds for `res`, at least: every path's Φ at every
/// checkpoint from the engine (`f32`) and from the reference (`f64`, with its checkpoint
/// times), both final states, and the run's statistics. (Near-collision records come on
/// top, a few per path.)
pub fn memory_bytes(res: &Resolved) -> u64 {
    let checkpoints = res.grid.n_checkpoints() as u64;
    let coords = res.system.n_coords() as u64;
    let per_path =
        checkpoints * (4 + 8 + 8) + coords * (4 + 8) + std::mem::size_of::<PathRecord>() as u64;
    res.scenario.paths * per_path + crate::runner::statistics_bytes(res)
}

/// Refuses, before anything runs, a comparison whose per-path records ([`memory_bytes`])
/// would not fit in the memory available now (the process would be killed midway);
/// nothing is refused where that is unknown.
pub fn check_memory(res: &Resolved) -> crate::error::Result<()> {
    let need = memory_bytes(res);
    match crate::runner::memory_short_of(need) {
        Some(free) => Err(crate::error::Error::invalid(
            "--paths",
            format!(
                "verify keeps every path's Φ at each of its {} checkpoints from both backends: {} paths need about {} of memory, but {} is available",
                res.grid.n_checkpoints(),
                res.scenario.paths,
                crate::error::show_bytes(need),
                crate::error::show_bytes(free)
            ),
            "fewer --paths or --checkpoints (the statistics of a run need no per-path memory)",
        )),
        None => Ok(()),
    }
}

/// Runs the reference (`f64`) for paths `first .. first + count`.
pub fn reference_records(res: &Resolved, first: u32, count: u32) -> Vec<PathRecord> {
    reference_records_with(res, first, count, &|_| true).expect("never stopped")
}

/// [`reference_records`] reporting path-steps done to `progress`; None when it asked
/// to stop.
pub fn reference_records_with(
    res: &Resolved,
    first: u32,
    count: u32,
    progress: &Progress<'_>,
) -> Option<Vec<PathRecord>> {
    simulate_paths(res, first, &sample_initial_conditions(res, first, count), progress)
}

fn rel(a: f64, b: f64) -> f64 {
    if a == b {
        0.0
    } else {
        (a - b).abs() / b.abs().max(1e-30)
    }
}

/// Compares an engine's batches (in path order, from path 0) with reference records of
/// the same paths.
pub fn compare(
    res: &Resolved,
    batches: &[BatchResult],
    reference: &[PathRecord],
    opts: &VerifyOptions,
) -> VerifyReport {
    let n_ck = res.grid.n_checkpoints();
    let times = res.grid.checkpoint_times();
    let mut devs: Vec<Vec<f64>> = vec![Vec::new(); n_ck];
    let mut min_edge_max_rel = 0f64;
    let (mut failed_mismatch, mut compared_paths) = (0u64, 0u64);
    let new_acc = || crate::runner::new_accumulator(res);
    let (mut eng, mut cpu) = (new_acc(), new_acc());
    let mut p = 0usize;
    for b in batches {
        accumulate(res, &mut eng, b);
        for k in 0..b.n_paths as usize {
            let r = &reference[p];
            let st = &b.stats[k];
            if (st.failed != 0) != r.failed {
                failed_mismatch += 1;
            }
            if st.failed == 0 && !r.failed {
                compared_paths += 1;
                for (c, dev) in devs.iter_mut().enumerate().take(r.phi.len().min(n_ck)) {
                    dev.push(rel(b.phi[k * n_ck + c] as f64, r.phi[c]));
                }
                min_edge_max_rel = min_edge_max_rel.max(rel(st.min_edge as f64, r.min_edge_length));
            }
            p += 1;
        }
    }
    accumulate(res, &mut cpu, &batch_from_records(res, 0, reference));
    let (mut max_rel, mut median_rel) = (Vec::new(), Vec::new());
    for d in &mut devs {
        d.sort_by(f64::total_cmp);
        max_rel.push(d.last().copied().unwrap_or(0.0));
        median_rel.push(crate::stats::quantile_sorted(d, 0.5));
    }
    let fractions: Vec<FractionCheck> = (0..res.record.eps.len())
        .map(|k| {
            let (_, pg, cg) = eng.convergence(k);
            let (_, pc, cc) = cpu.convergence(k);
            let inside = |x: f64, ci: (f64, f64)| x >= ci.0 - 1e-12 && x <= ci.1 + 1e-12;
            FractionCheck {
                eps: res.record.eps[k],
                engine: (pg, cg),
                reference: (pc, cc),
                agree: inside(pg, cc) && inside(pc, cg),
            }
        })
        .collect();
    let engine_finals: Vec<f64> = batches
        .iter()
        .flat_map(|b| {
            b.final_phi.iter().zip(&b.stats).filter(|(_, st)| st.failed == 0).map(|(&f, _)| f)
        })
        .collect();
    let ref_finals: Vec<f64> =
        reference.iter().filter(|r| !r.failed).map(|r| r.final_phi).collect();
    let ks = ks_two_sample(&engine_finals, &ref_finals);
    let thr = res.record.collision_threshold;
    let near = reference.iter().filter(|r| r.min_edge_length < thr).count();
    let (mode, reason) = match opts.mode {
        CheckMode::Auto if near == 0 => (CheckMode::Pathwise, format!("no reference path came within {thr} of a collision")),
        CheckMode::Auto => (
            CheckMode::Distribution,
            format!(
                "{near} of {} reference paths came within {thr} of a collision, where the engine's and the reference's paths part ways",
                reference.len()
            ),
        ),
        m => (m, "requested".to_string()),
    };
    let mut failures = Vec::new();
    if failed_mismatch > 0 {
        failures.push(format!("{failed_mismatch} path(s) failed on one side only"));
    }
    match mode {
        CheckMode::Pathwise => {
            let worst = max_rel.iter().copied().fold(0.0, f64::max);
            if worst > opts.path_tolerance {
                failures.push(format!(
                    "Φ deviates by up to {worst:.3e} relative (tolerance {:.1e})",
                    opts.path_tolerance
                ));
            }
            if min_edge_max_rel > opts.path_tolerance {
                failures.push(format!(
                    "minimum edge lengths deviate by up to {min_edge_max_rel:.3e} relative (tolerance {:.1e})",
                    opts.path_tolerance
                ));
            }
        }
        _ => {
            for f in fractions.iter().filter(|f| !f.agree) {
                failures.push(format!(
                    "ε = {}: fractions {:.4} (engine) and {:.4} (reference) are not inside each other's 95% intervals",
                    crate::error::show_num(f.eps),
                    f.engine.0,
                    f.reference.0
                ));
            }
            if ks.1 < opts.ks_alpha {
                failures.push(format!(
                    "Kolmogorov–Smirnov rejects equal final-Φ distributions: D = {:.4}, p = {:.2e} < {}",
                    ks.0, ks.1, opts.ks_alpha
                ));
            }
        }
    }
    let ks_paths = (engine_finals.len(), ref_finals.len());
    VerifyReport {
        mode,
        reason,
        times,
        max_rel,
        median_rel,
        min_edge_max_rel,
        failed_mismatch,
        compared_paths,
        fractions,
        ks,
        ks_paths,
        failures,
    }
}

/// Evaluates on the GPU the raw Philox words of the first paths, steps and edge blocks of
/// the run and compares them with `src/rng.rs`: returns (words checked, words differing).
#[cfg(feature = "gpu")]
pub fn philox_check(ctx: &crate::gpu::GpuContext, res: &Resolved) -> crate::Result<(usize, usize)> {
    use crate::kernel::PhiloxQuery;
    let key = crate::rng::seed_key(res.scenario.seed);
    let blocks = res.system.graph.n_edges().div_ceil(4) as u32;
    let paths = (res.scenario.paths as u32).min(64);
    let steps = res.grid.steps.min(64);
    let mut queries = Vec::new();
    for p in 0..paths {
        for s in 0..steps {
            for b in 0..blocks.min(16) {
                queries.push(PhiloxQuery {
                    ctr: [p, s, b, crate::rng::STREAM_NOISE],
                    key,
                    pad: [0; 2],
                });
            }
        }
    }
    let out = crate::gpu::engine::philox_words(ctx, &queries)?;
    let bad = queries
        .iter()
        .zip(&out.words)
        .map(|(q, w)| {
            let want = crate::rng::philox4x32_10(q.ctr, q.key);
            (0..4).filter(|&k| want[k] != w[k]).count()
        })
        .sum();
    Ok((queries.len() * 4, bad))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_check_is_reported_by_its_mode_value() {
        use clap::ValueEnum;
        for m in CheckMode::value_variants() {
            assert_eq!(m.name(), m.to_possible_value().unwrap().get_name());
        }
    }

    /// An engine's checkpoint Φ and minimum edge lengths come as `f32`
    /// ([`BatchResult::phi`]), also from an `f64` engine: the reference's own batches
    /// deviate from its records by that rounding alone (at most 2^-24 relative, the
    /// floor `verify --precision f64` shows), while Φ(T) is kept in `f64` exactly.
    #[test]
    fn an_engines_checkpoints_are_compared_through_f32_and_its_final_phi_exactly() {
        let res = crate::scenario::Scenario {
            paths: 12,
            t_end: 5.0,
            dt: 0.05,
            checkpoints: 5,
            init: "gaussian:0.5".parse().unwrap(),
            ..Default::default()
        }
        .resolve()
        .unwrap();
        let reference = reference_records(&res, 0, 12);
        let own = batch_from_records(&res, 0, &reference);
        let r = compare(&res, &[own], &reference, &VerifyOptions::default());
        let floor = 2f64.powi(-24);
        assert!(
            r.max_rel.iter().all(|&d| d <= floor) && r.max_rel.iter().any(|&d| d > 0.0),
            "{:?}",
            r.max_rel
        );
        assert!(r.min_edge_max_rel <= floor, "{}", r.min_edge_max_rel);
        assert_eq!((r.ks.0, r.failed_mismatch, r.compared_paths), (0.0, 0, 12));
        assert!(r.passed(), "{:?}", r.failures);
    }
}
