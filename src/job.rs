//! A whole ensemble job as the `run` command does it, apart from the command line: run
//! the paths (streaming `paths.csv`), build the report with the deterministic baselines,
//! the optional step-size check at dt/2, and write the run directory.

use crate::cpu::reference::{trace_path, DeterministicBaselines};
use crate::error::{Error, Result};
use crate::figures::{formation_picture, FORMATION_FINALS};
use crate::kernel::BatchResult;
use crate::model::InitialCondition;
use crate::report::{self, BackendInfo, DtCheck, Files, Summary};
use crate::rundir::{PathsCsv, RunDir, PATHS_FILE, TIMESERIES_FILE};
use crate::runner::{self, Engine, RunOptions, RunOutput};
use crate::scenario::{Resolved, Scenario};
use crate::stats::Accumulator;

/// A finished (or interrupted) ensemble with its report.
pub struct Ensemble {
    /// The statistics and counts.
    pub output: RunOutput,
    /// The report (`summary.json`).
    pub summary: Summary,
    /// The first paths' final states, for the formation picture.
    pub finals: Vec<Vec<f64>>,
    /// Φ of path 0 at the checkpoints (one sample path, for the paper's figures).
    pub sample_phi: Vec<f32>,
    /// The noise-free runs, when every path starts from the same a(0).
    pub baselines: Option<DeterministicBaselines>,
}

/// Runs the scenario's paths on `engine` into a report; with `dir` and `save_paths`,
/// streams `paths.csv` into `dir` (refused before any path runs when the disk cannot hold
/// it). Nothing else is written here: see [`Ensemble::write`].
pub fn run_ensemble(res: &Resolved, engine: &Engine, opts: &RunOptions, dir: Option<&RunDir>, save_paths: bool) -> Result<Ensemble> {
    let mut paths_csv = match (dir, save_paths) {
        (Some(d), true) => {
            check_disk(res, d, res.scenario.paths)?;
            Some(d.paths_csv(&res.record.eps)?)
        }
        _ => None,
    };
    let mut finals: Vec<(u32, Vec<f64>)> = Vec::new();
    let mut sample_phi = Vec::new();
    let n_ck = res.grid.n_checkpoints();
    let output = runner::run(res, engine, opts, &mut |b| {
        if b.path_offset == 0 && b.n_paths > 0 {
            sample_phi = b.phi[..n_ck].to_vec();
        }
        collect_finals(res, b, &mut finals);
        match &mut paths_csv {
            Some(w) => w.write_batch(res, b),
            None => Ok(()),
        }
    })?;
    if output.partial && output.paths_done == 0 {
        // Dropping the unfinished paths.csv removes its temporary file.
        return Err(Error::Interrupted);
    }
    if let (Some(w), Some(d)) = (paths_csv, dir) {
        w.finish()?;
        d.record(PATHS_FILE);
    }
    let baselines = match &res.init {
        InitialCondition::Fixed(a0) => Some(DeterministicBaselines::run(res, a0)),
        _ => None,
    };
    let files = Files {
        timeseries: dir.map(|_| TIMESERIES_FILE.to_string()),
        paths: (dir.is_some() && save_paths).then(|| PATHS_FILE.to_string()),
    };
    let summary = report::summarize(res, BackendInfo::of(engine), &output, baselines.as_ref().map(report::baseline), files);
    let finals = first_finals(finals).unwrap_or_default();
    Ok(Ensemble { output, summary, finals, sample_phi, baselines })
}

/// Keeps the final states (path, state) of a batch's paths among the first
/// [`FORMATION_FINALS`], for the formation picture.
pub fn collect_finals(res: &Resolved, b: &BatchResult, finals: &mut Vec<(u32, Vec<f64>)>) {
    let nc = res.system.n_coords();
    for k in 0..b.n_paths as usize {
        let path = b.path_offset as usize + k;
        if path < FORMATION_FINALS {
            finals.push((path as u32, b.final_state[k * nc..(k + 1) * nc].iter().map(|&v| v as f64).collect()));
        }
    }
}

/// The formation picture's final states in path order, from finals collected in any
/// order (by [`collect_finals`], perhaps from several shards): None unless they are
/// exactly the first paths, each once.
pub fn first_finals(mut finals: Vec<(u32, Vec<f64>)>) -> Option<Vec<Vec<f64>>> {
    finals.sort_by_key(|(p, _)| *p);
    finals.iter().enumerate().all(|(k, (p, _))| *p as usize == k).then(|| finals.into_iter().map(|(_, f)| f).collect())
}

/// Writes `formation.json` of a 2-D scenario: `finals` the first paths' final states,
/// path 0 traced again by the `f64` reference, and the RK4 plateau when a(0) is shared.
pub fn write_formation(res: &Resolved, dir: &RunDir, finals: &[Vec<f64>], baselines: Option<&DeterministicBaselines>) -> Result<()> {
    if res.system.dim() != 2 {
        return Ok(());
    }
    let traced = trace_path(res, 0);
    let rk4 = baselines.map(|b| b.rk4.final_state.as_slice());
    match formation_picture(res, finals, &traced.states, rk4) {
        Some(f) => dir.write_formation(&f),
        None => Ok(()),
    }
}

/// Refuses `--save-paths` for `paths` paths before any runs when `dir`'s disk cannot hold
/// their `paths.csv`.
pub fn check_disk(res: &Resolved, dir: &RunDir, paths: u64) -> Result<()> {
    let need = paths * PathsCsv::bytes_per_path(res.record.eps.len());
    match dir.free_bytes() {
        Some(free) if need > free => Err(Error::invalid(
            "--save-paths",
            format!("paths.csv for {} paths needs about {} MB but {} has {} MB free", paths, need >> 20, dir.path().display(), free >> 20),
            "fewer paths, more disk, or leave out --save-paths (the summary needs no per-path storage)",
        )),
        _ => Ok(()),
    }
}

impl Ensemble {
    /// Writes `timeseries.csv`, `stats.json`, `formation.json` (2-D) and `summary.json`.
    pub fn write(&self, res: &Resolved, dir: &RunDir) -> Result<()> {
        dir.write_timeseries(res, &self.output.acc)?;
        dir.write_stats(&self.output.acc)?;
        write_formation(res, dir, &self.finals, self.baselines.as_ref())?;
        dir.write_summary(&self.summary)
    }
}

/// The scenario at dt/2 (same seed, the same horizon in twice the steps): the rerun of
/// the step-size check.
pub fn half_step(res: &Resolved) -> Result<Resolved> {
    Scenario { dt: res.scenario.dt / 2.0, ..res.scenario.clone() }.resolve()
}

/// The step-size check: reruns the scenario at dt/2 (same seed) on `engine` and compares
/// its convergence probabilities with `at_dt`'s.
pub fn step_size_check(res: &Resolved, engine: &Engine, opts: &RunOptions, at_dt: &Accumulator) -> Result<DtCheck> {
    let half = half_step(res)?;
    let out = runner::run(&half, engine, opts, &mut |_| Ok(()))?;
    if out.partial {
        return Err(Error::Interrupted);
    }
    Ok(report::dt_check(res.grid.dt, at_dt, &out.acc))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_finals_are_the_first_paths_in_order_or_none() {
        let f = |p: u32| (p, vec![p as f64]);
        // From two shards, in any order.
        assert_eq!(first_finals(vec![f(5), f(3), f(4), f(0), f(1), f(2)]), Some((0..6).map(|p| vec![p as f64]).collect()));
        assert_eq!(first_finals(Vec::new()), Some(Vec::new()));
        assert_eq!(first_finals(vec![f(1), f(2)]), None, "path 0 missing");
        assert_eq!(first_finals(vec![f(0), f(0), f(1)]), None, "path 0 twice");
    }
}
