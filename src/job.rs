//! A whole ensemble job as the `run` command does it, apart from the command line: run
//! the paths (streaming `paths.csv`), build the report with the deterministic baselines,
//! the optional step-size check at dt/2, and write the run directory.

use crate::cpu::reference::{trace_path, DeterministicBaselines, PathRecord};
use crate::error::{counted, Error, Result};
use crate::figures::{formation_picture, FORMATION_FINALS};
use crate::kernel::BatchResult;
use crate::model::InitialCondition;
use crate::report::{self, BackendInfo, DtCheck, Files, Summary};
use crate::rundir::{PathsCsv, RunDir, PATHS_FILE, STATS_FILE, SUMMARY_FILE, TIMESERIES_FILE};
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
    /// Path 0 traced by the `f64` reference for `formation.json` (2-D), once it is written.
    traced: std::cell::OnceCell<PathRecord>,
}

/// The paths an interrupted run finished, as its directory holds them: what `run
/// --resume` continues from ([`earlier_run`]).
#[derive(Clone, Debug)]
pub struct Continued {
    /// Paths `0 .. paths_done` finished.
    pub paths_done: u64,
    /// Their statistics (`stats.json`).
    pub acc: Accumulator,
    /// The final states (path, state) of those among the first [`FORMATION_FINALS`]
    /// (`formation.json`, 2-D only).
    pub finals: Vec<(u32, Vec<f64>)>,
    /// Its wall time, seconds.
    pub wall_s: f64,
    /// True when it wrote their rows into `paths.csv`.
    pub paths_csv: bool,
    /// The paths it was asked for (`--paths`): fewer than this run's where this run adds
    /// paths to it.
    pub paths_requested: u64,
}

/// What `run --resume` found in the run directory (a complete run of fewer paths of the
/// same scenario is [`Earlier::Partial`]: its paths are this run's first).
#[derive(Clone, Debug)]
pub enum Earlier {
    /// No run: every path runs.
    Nothing,
    /// A complete run of this scenario: its summary.
    Complete(Box<Summary>),
    /// An interrupted run of this scenario, to continue.
    Partial(Box<Continued>),
}

/// Reads the run in `dir` for `run --resume` on `engine` (with `save_paths`, as this run
/// asks): nothing, a complete run, or one to continue: interrupted, or of the same
/// scenario with fewer paths (a path's noise and a(0) depend on its index only, so that
/// run's paths are this one's first and the rest are added to them). Refused (field
/// `--resume`), before anything runs, when the directory's run is of another scenario
/// (naming the keys that differ), asks for no more paths than it finished, is of another
/// noise stream, ran on a backend of other arithmetic (the continued paths would not be
/// the bits of one run), or wrote `paths.csv` where this run does not ask for it, or the
/// other way round.
pub fn earlier_run(
    res: &Resolved,
    dir: &RunDir,
    engine: &Engine,
    save_paths: bool,
) -> Result<Earlier> {
    if !dir.file(SUMMARY_FILE).exists() {
        return Ok(Earlier::Nothing);
    }
    let s: Summary = dir.read_json(SUMMARY_FILE)?;
    let there = dir.path().display();
    let refuse = |problem: String, allowed: &str| Err(Error::invalid("--resume", problem, allowed));
    let requested = s.scenario.paths;
    // Another --paths of the same scenario: its finished paths are this run's first.
    let adds_paths = requested != res.scenario.paths && same_but_paths(&s, res);
    let finished = s.run.paths_completed;
    if adds_paths && finished >= res.scenario.paths {
        return refuse(
            format!(
                "{there} holds {} of a run of {}, and this run asks for {}",
                counted(finished, "finished path"),
                requested,
                counted(res.scenario.paths, "path")
            ),
            &format!("--paths {requested} (the run it continues) or any number above {finished}, which adds paths to it; or another --out"),
        );
    }
    if !adds_paths && (s.scenario_hash != res.hash_hex() || s.scenario != res.scenario) {
        if s.scenario == res.scenario {
            return refuse(
                format!(
                    "{there} holds a run of these options whose input files read otherwise ({})",
                    inputs_differ(&s.inputs, res, ["there", "here"])
                ),
                "the input files as the run read them (its summary.json has their values' hashes), or another --out",
            );
        }
        let differ = scenario_differences(&s.scenario, &res.scenario);
        return refuse(
            format!("{there} holds a run of another scenario ({})", differ.join("; ")),
            "the options of the run it continues (its summary.json has them), or another --out",
        );
    }
    if s.stream_version != crate::rng::STREAM_VERSION {
        return refuse(
            format!(
                "{there} holds paths of noise-stream version {}, this program draws version {}",
                s.stream_version,
                crate::rng::STREAM_VERSION
            ),
            "a run written by a program with the same noise stream, or a run without --resume",
        );
    }
    let here = BackendInfo::of(engine);
    if !s.backend.same_arithmetic(&here) {
        return refuse(
            format!(
                "{there} holds paths of {}, this run is on {}",
                s.backend.arithmetic(),
                here.arithmetic()
            ),
            "the backend, precision and adapter of the run it continues",
        );
    }
    let had_paths = s.files.paths.is_some();
    // A complete run keeps its paths.csv whatever this run asks; only one without it
    // cannot give what --save-paths asks.
    if !s.run.partial && !adds_paths && (had_paths || !save_paths) {
        return Ok(Earlier::Complete(Box::new(s)));
    }
    if had_paths != save_paths {
        let problem = if had_paths {
            format!("{there} holds the finished paths' rows in paths.csv, and this run is without --save-paths")
        } else {
            format!("{there} holds no paths.csv of the finished paths, and this run asks for --save-paths")
        };
        let allowed = if had_paths {
            "--resume --save-paths"
        } else if s.run.partial {
            "--resume without --save-paths"
        } else {
            "a run without --resume, which runs every path again and writes paths.csv"
        };
        return refuse(problem, allowed);
    }
    let acc = dir.read_stats()?;
    let done = s.run.paths_completed;
    let bad = |name: &str, problem: String| {
        RunDir::malformed_at(dir.path(), "--resume", name, 0, problem)
    };
    runner::new_accumulator(res).check_same_bins(&acc).map_err(|e| bad(STATS_FILE, e))?;
    if acc.paths != done || done == 0 || done >= res.scenario.paths {
        return Err(bad(
            STATS_FILE,
            format!(
                "{} paths, but summary.json says {done} of {} finished",
                acc.paths, res.scenario.paths
            ),
        ));
    }
    // Only the finished paths' (formation.json holds the first paths' states whatever
    // their number; a save cut between its files is completed when the directory opens).
    let finals = match dir.read_formation()? {
        Some(f) => f
            .finals
            .iter()
            .take(done as usize)
            .enumerate()
            .map(|(p, xy)| (p as u32, xy.iter().flatten().copied().collect()))
            .collect(),
        None => Vec::new(),
    };
    Ok(Earlier::Partial(Box::new(Continued {
        paths_done: done,
        acc,
        finals,
        wall_s: s.run.wall_s,
        paths_csv: had_paths,
        paths_requested: requested,
    })))
}

/// True when the run `s` describes is of `res`'s scenario and input files but for its
/// number of paths (perhaps the same).
fn same_but_paths(s: &Summary, res: &Resolved) -> bool {
    let with_its_paths = res.with_paths(s.scenario.paths);
    s.scenario_hash == with_its_paths.hash_hex() && s.scenario == with_its_paths.scenario
}

/// For a run without `--resume` into `dir`: when `dir` holds a run that `--resume` would
/// continue (an interrupted run of the same scenario, or one of fewer paths than this
/// run's, whose finished paths it would keep), a note that this run replaces it and runs
/// its finished paths again; None otherwise (a complete run of this scenario, or a run
/// of another, is replaced as the user asked).
pub fn replaced_interrupted_note(res: &Resolved, dir: &RunDir) -> Option<String> {
    let s: Summary = dir.read_json(SUMMARY_FILE).ok()?;
    let (done, paths) = (s.run.paths_completed, res.scenario.paths);
    if !same_but_paths(&s, res) || done >= paths || done == 0 {
        return None;
    }
    let there = dir.path().display();
    Some(if s.scenario.paths == paths {
        format!(
            "note: {there} holds an interrupted run of this scenario ({done} of {} paths finished); this run replaces it and runs every path (--resume continues it instead)",
            s.run.paths_requested
        )
    } else {
        format!(
            "note: {there} holds a run of this scenario with --paths {} ({done} finished); this run replaces it and runs every path (--resume instead keeps those and runs the other {})",
            s.scenario.paths,
            paths - done
        )
    })
}

/// Refuses, unless `overwrite`, a run or merge without `--resume` into `dir` (named by
/// `field`) where `dir` holds a run of another scenario, complete or interrupted: the new
/// run would delete its files, `paths.csv` included, so one mistyped option would lose
/// it. A run of this scenario but for its number of paths is not refused: replacing it
/// loses nothing a rerun cannot give bit for bit ([`replaced_interrupted_note`] says what
/// `--resume` would keep).
pub fn check_replaces(res: &Resolved, dir: &RunDir, field: &str, overwrite: bool) -> Result<()> {
    if overwrite || !dir.file(SUMMARY_FILE).exists() {
        return Ok(());
    }
    let s: Summary = dir.read_json(SUMMARY_FILE)?;
    if same_but_paths(&s, res) {
        return Ok(());
    }
    let differ = if s.scenario == res.scenario {
        inputs_differ(&s.inputs, res, ["there", "here"])
    } else {
        scenario_differences(&s.scenario, &res.scenario).join("; ")
    };
    let what = if s.run.partial {
        format!(
            "an interrupted run ({} of {} finished)",
            s.run.paths_completed,
            counted(s.run.paths_requested, "path")
        )
    } else {
        format!("a complete run of {}", counted(s.run.paths_completed, "path"))
    };
    Err(Error::invalid(
        field,
        format!("{} holds {what} of another scenario ({differ}), which this would replace", dir.path().display()),
        "--overwrite to replace it, or another directory (its summary.json holds its options, to --resume it)",
    ))
}

/// How the input files a run read (`there`) differ from what `res` read, for a refusal:
/// [`crate::scenario::input_differences`] with `names`, and where the run recorded none,
/// that it was written before input files' values were recorded.
pub(crate) fn inputs_differ(
    there: &[crate::scenario::InputFile],
    res: &Resolved,
    names: [&str; 2],
) -> String {
    let differ = crate::scenario::input_differences(there, &res.inputs, names);
    if differ.is_empty() {
        "the same values, another hash".into()
    } else if there.is_empty() {
        format!("{}; it was written by a build that did not record them", differ.join("; "))
    } else {
        differ.join("; ")
    }
}

/// The keys of two scenarios' TOML whose values differ, as `key: A there, B here`.
pub(crate) fn scenario_differences(there: &Scenario, here: &Scenario) -> Vec<String> {
    let table = |s: &Scenario| -> std::collections::BTreeMap<String, String> {
        s.to_toml()
            .lines()
            .filter_map(|l| l.split_once(" = "))
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    };
    let (a, b) = (table(there), table(here));
    let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    let none = "none".to_string();
    let differ: Vec<String> = keys
        .into_iter()
        .filter(|k| a.get(*k) != b.get(*k))
        .map(|k| {
            format!("{k}: {} there, {} here", a.get(k).unwrap_or(&none), b.get(k).unwrap_or(&none))
        })
        .collect();
    if differ.is_empty() {
        vec!["the same options, another hash".into()]
    } else {
        differ
    }
}

/// Runs the scenario's paths on `engine` into a report; with `dir` and `save_paths`,
/// streams `paths.csv` into `dir` (refused before any path runs when the disk cannot hold
/// it). With `from`, only the paths after those of the interrupted run it describes,
/// whose statistics, final states, wall time and `paths.csv` rows the report then
/// includes: the same numbers as one run of every path. With `dir` and
/// [`RunOptions::save_every`], the run's progress is saved into `dir` as it goes
/// ([`RunDir::save_progress`]): the files a stop at that batch would write, so that a
/// process killed outright leaves an interrupted run that `--resume` continues (a save
/// that fails is told in [`RunOutput::unsaved`]). Nothing else is written here: see
/// [`Ensemble::write`].
pub fn run_ensemble(
    res: &Resolved,
    engine: &Engine,
    opts: &RunOptions,
    dir: Option<&RunDir>,
    save_paths: bool,
    from: Option<&Continued>,
) -> Result<Ensemble> {
    let done = from.map_or(0, |c| c.paths_done);
    let paths_csv = match (dir, save_paths) {
        (Some(d), true) => {
            check_disk(res, d, res.scenario.paths)?;
            let mut w = d.paths_csv(&res.record.eps)?;
            if let Some(c) = from.filter(|c| c.paths_csv) {
                w.append_saved(&d.file(PATHS_FILE), 0, c.paths_done, "--resume")?;
            }
            Some(w)
        }
        _ => None,
    };
    // Shared by the batches' sink and the saves.
    let paths_csv = std::cell::RefCell::new(paths_csv);
    let finals = std::cell::RefCell::new(from.map(|c| c.finals.clone()).unwrap_or_default());
    let mut sample_phi = Vec::new();
    let mut baselines: Option<Option<DeterministicBaselines>> = None;
    let traced = std::cell::OnceCell::new();
    let n_ck = res.grid.n_checkpoints();
    let opts = &RunOptions {
        range: from.map(|_| (done as u32, (res.scenario.paths - done) as u32)).or(opts.range),
        ..opts.clone()
    };
    let files = Files {
        timeseries: dir.map(|_| TIMESERIES_FILE.to_string()),
        paths: (dir.is_some() && save_paths).then(|| PATHS_FILE.to_string()),
    };
    let with_kept = |out: RunOutput| match from {
        Some(c) => RunOutput::after(&c.acc, c.paths_done, c.wall_s, out),
        None => out,
    };
    let mut save = |p: &runner::Progress<'_>| -> Result<()> {
        let Some(d) = dir else { return Ok(()) };
        d.save_progress(|| {
            if let Some(w) = paths_csv.borrow_mut().as_mut() {
                w.save_copy_in(d, PATHS_FILE)?;
            }
            let b = baselines.get_or_insert_with(|| deterministic_baselines(res));
            let ens = Ensemble::of(
                res,
                engine,
                with_kept(p.output()),
                finals.borrow().clone(),
                Vec::new(),
                b.clone(),
                files.clone(),
            );
            if res.system.dim() == 2 {
                // Path 0's trace is the same at every save: computed once.
                let _ = ens.traced.set(traced.get_or_init(|| trace_path(res, 0)).clone());
            }
            ens.write(res, d)
        })
    };
    let output = runner::run_saving(
        res,
        engine,
        opts,
        &mut |b| {
            if b.path_offset == 0 && b.n_paths > 0 {
                sample_phi = b.phi[..n_ck].to_vec();
            }
            collect_finals(res, b, &mut finals.borrow_mut());
            match paths_csv.borrow_mut().as_mut() {
                Some(w) => w.write_batch(res, b),
                None => Ok(()),
            }
        },
        &mut save,
    )?;
    if output.partial && output.paths_done == 0 {
        // Dropping the unfinished paths.csv removes its temporary file.
        return Err(Error::Interrupted);
    }
    let output = with_kept(output);
    if let (Some(w), Some(d)) = (paths_csv.into_inner(), dir) {
        w.finish_in(d, PATHS_FILE)?;
    }
    let baselines = baselines.unwrap_or_else(|| deterministic_baselines(res));
    let ens = Ensemble::of(res, engine, output, finals.into_inner(), sample_phi, baselines, files);
    if let Some(t) = traced.into_inner() {
        let _ = ens.traced.set(t);
    }
    Ok(ens)
}

/// The noise-free runs of [`Ensemble::baselines`]: from a(0) when every path starts there.
pub(crate) fn deterministic_baselines(res: &Resolved) -> Option<DeterministicBaselines> {
    match &res.init {
        InitialCondition::Fixed(a0) => Some(DeterministicBaselines::run(res, a0)),
        _ => None,
    }
}

/// Keeps the final states (path, state) of a batch's paths among the first
/// [`FORMATION_FINALS`], for the formation picture.
pub fn collect_finals(res: &Resolved, b: &BatchResult, finals: &mut Vec<(u32, Vec<f64>)>) {
    let nc = res.system.n_coords();
    for k in 0..b.n_paths as usize {
        let path = b.path_offset as usize + k;
        if path < FORMATION_FINALS {
            finals.push((
                path as u32,
                b.final_state[k * nc..(k + 1) * nc].iter().map(|&v| v as f64).collect(),
            ));
        }
    }
}

/// The formation picture's final states in path order, from finals collected in any
/// order (by [`collect_finals`], perhaps from several shards): None unless they are
/// exactly the first paths, each once.
pub fn first_finals(mut finals: Vec<(u32, Vec<f64>)>) -> Option<Vec<Vec<f64>>> {
    finals.sort_by_key(|(p, _)| *p);
    finals
        .iter()
        .enumerate()
        .all(|(k, (p, _))| *p as usize == k)
        .then(|| finals.into_iter().map(|(_, f)| f).collect())
}

/// Writes `formation.json` of a 2-D scenario: `finals` the first paths' final states,
/// path 0 traced again by the `f64` reference, and the RK4 plateau when a(0) is shared.
pub fn write_formation(
    res: &Resolved,
    dir: &RunDir,
    finals: &[Vec<f64>],
    baselines: Option<&DeterministicBaselines>,
) -> Result<()> {
    if res.system.dim() != 2 {
        return Ok(());
    }
    write_formation_traced(res, dir, finals, baselines, &trace_path(res, 0))
}

/// [`write_formation`] with path 0 already traced.
fn write_formation_traced(
    res: &Resolved,
    dir: &RunDir,
    finals: &[Vec<f64>],
    baselines: Option<&DeterministicBaselines>,
    traced: &PathRecord,
) -> Result<()> {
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
            format!(
                "paths.csv for {} paths needs about {} but {} has {} free",
                paths,
                crate::error::show_bytes(need),
                dir.path().display(),
                crate::error::show_bytes(free)
            ),
            "fewer paths, more disk, or leave out --save-paths (the summary needs no per-path storage)",
        )),
        _ => Ok(()),
    }
}

impl Ensemble {
    /// The report of `output` (paths `finals` collected by [`collect_finals`]), whose
    /// files are `files`.
    fn of(
        res: &Resolved,
        engine: &Engine,
        output: RunOutput,
        finals: Vec<(u32, Vec<f64>)>,
        sample_phi: Vec<f32>,
        baselines: Option<DeterministicBaselines>,
        files: Files,
    ) -> Ensemble {
        let summary = report::summarize(
            res,
            BackendInfo::of(engine),
            &output,
            baselines.as_ref().map(report::baseline),
            files,
        );
        let finals = first_finals(finals).unwrap_or_default();
        Ensemble {
            output,
            summary,
            finals,
            sample_phi,
            baselines,
            traced: std::cell::OnceCell::new(),
        }
    }

    /// Writes `formation.json` (2-D), `timeseries.csv`, `stats.json` and `summary.json`, in
    /// that order: staged, they go into place in it, `summary.json` last, which says how
    /// many paths the others hold.
    pub fn write(&self, res: &Resolved, dir: &RunDir) -> Result<()> {
        if res.system.dim() == 2 {
            let traced = self.traced.get_or_init(|| trace_path(res, 0));
            write_formation_traced(res, dir, &self.finals, self.baselines.as_ref(), traced)?;
        }
        dir.write_timeseries(res, &self.output.acc)?;
        dir.write_stats(&self.output.acc)?;
        dir.write_summary(&self.summary)
    }
}

/// The scenario at dt/2 (same seed, the same horizon in twice the steps): the rerun of
/// the step-size check, on the run's own system and a(0) ([`Resolved::with_dt`]): its
/// input files are not read again, so the check compares one system at two steps even
/// where a file was edited since the run read it.
pub fn half_step(res: &Resolved) -> Result<Resolved> {
    res.with_dt(res.scenario.dt / 2.0)
}

/// The step-size check: reruns the scenario at dt/2 (same seed) on `engine` and compares
/// its convergence probabilities with `at_dt`'s.
pub fn step_size_check(
    res: &Resolved,
    engine: &Engine,
    opts: &RunOptions,
    at_dt: &Accumulator,
) -> Result<DtCheck> {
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

    /// The rerun at dt/2 is the scenario resolved at dt/2, on the system the run read:
    /// a file edited since changes nothing in it.
    #[test]
    fn the_step_size_check_reruns_the_system_the_run_read() {
        let dir = tempfile::tempdir().unwrap();
        let (edges, b) = (dir.path().join("edges.txt"), dir.path().join("b.txt"));
        std::fs::write(&edges, "0 1\n1 2\n2 3\n3 4\n").unwrap();
        std::fs::write(&b, "0 0\n1 0\n2 0\n3 0\n4 0\n").unwrap();
        let file = |p: &std::path::Path| p.display().to_string();
        let files = Scenario {
            graph: crate::model::GraphSpec::File(file(&edges)),
            targets: crate::model::TargetSpec::File { path: file(&b) },
            init: crate::model::InitSpec::Gaussian { sigma: 0.5 },
            t_end: 1.0,
            dt: 0.03,
            checkpoints: 40,
            ..Scenario::default()
        };
        for s in [
            files,
            Scenario { graph: crate::model::GraphSpec::Tree, t_end: 2.0, ..Scenario::default() },
        ] {
            let res = s.resolve().unwrap();
            let half = half_step(&res).unwrap();
            let again =
                Scenario { dt: res.scenario.dt / 2.0, ..res.scenario.clone() }.resolve().unwrap();
            assert_eq!(
                (half.grid, half.hash_hex(), &half.scenario),
                (again.grid, again.hash_hex(), &again.scenario)
            );
            assert_eq!(
                (half.grid.steps, half.grid.t_end(), half.scenario.checkpoints),
                (2 * res.grid.steps, res.grid.t_end(), res.scenario.checkpoints)
            );
            assert_eq!(
                (half.system.graph.edges(), &half.system.targets.b, &half.init),
                (again.system.graph.edges(), &again.system.targets.b, &again.init)
            );
        }
        // Edited after the run read them: the rerun is of the run's system still.
        std::fs::write(&edges, "0 1\n0 2\n0 3\n0 4\n").unwrap();
        let res = Scenario {
            graph: crate::model::GraphSpec::File(file(&edges)),
            t_end: 1.0,
            ..Scenario::default()
        }
        .resolve()
        .unwrap();
        std::fs::write(&edges, "0 1\n1 2\n2 3\n3 4\n").unwrap();
        let half = half_step(&res).unwrap();
        assert_eq!(
            (half.system.graph.edges(), &half.inputs),
            (res.system.graph.edges(), &res.inputs)
        );
    }

    /// Writes into `path` a run of `res` on `engine` in batches of 8 paths, stopped after
    /// its first batch (with those in flight beside it on other threads): an interrupted
    /// run of some paths, far from all, whose number it returns.
    fn interrupted_run(res: &Resolved, engine: &Engine, path: &std::path::Path) -> u64 {
        use std::sync::{atomic::AtomicBool, atomic::Ordering, Arc};
        let stop = Arc::new(AtomicBool::new(false));
        let stopped =
            RunOptions { batch: Some(8), stop: Some(stop.clone()), ..RunOptions::default() };
        let dir = RunDir::create(path, "--out").unwrap();
        dir.stage_writes();
        let first = runner::run(res, engine, &stopped, &mut |_| {
            stop.store(true, Ordering::SeqCst);
            Ok(())
        })
        .unwrap();
        assert!(first.partial && first.paths_done < res.scenario.paths / 2, "{}", first.paths_done);
        let done = first.paths_done;
        let first = Ensemble::of(
            res,
            engine,
            first,
            Vec::new(),
            Vec::new(),
            deterministic_baselines(res),
            Files { timeseries: Some(TIMESERIES_FILE.into()), paths: None },
        );
        first.write(res, &dir).unwrap();
        dir.finish_run().unwrap();
        done
    }

    /// A run killed in the middle of a save, its new `stats.json` in place beside the
    /// `summary.json` of the save before (which `--resume` refused as malformed), is
    /// continued: the next opening completes the cut save, and the resumed run ends with
    /// the statistics of one uninterrupted run.
    #[test]
    fn a_run_killed_between_the_files_of_a_save_resumes_to_the_uninterrupted_statistics() {
        let res =
            Scenario { paths: 640, t_end: 1.0, dt: 0.05, ..Scenario::default() }.resolve().unwrap();
        let engine = Engine::Cpu(crate::cpu::backend::Precision::F32);
        let batched = RunOptions { batch: Some(8), ..RunOptions::default() };
        let whole = run_ensemble(&res, &engine, &batched, None, false, None).unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("run");
        interrupted_run(&res, &engine, &path);
        // Its resumption saves after its first batch, and is killed before that save's
        // summary.json goes into place.
        let saving = RunOptions { save_every: Some(std::time::Duration::ZERO), ..batched.clone() };
        let dir = RunDir::create(&path, "--out").unwrap();
        dir.stage_writes();
        let Earlier::Partial(c) = earlier_run(&res, &dir, &engine, false).unwrap() else {
            panic!("no partial run")
        };
        let before = c.paths_done;
        crate::rundir::cut::arm(SUMMARY_FILE, 0);
        let cut = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            run_ensemble(&res, &engine, &saving, Some(&dir), false, Some(&c))
        }));
        assert!(cut.is_err(), "the save was cut");
        drop(dir);
        let dir = RunDir::create(&path, "--out").unwrap();
        dir.stage_writes();
        let Earlier::Partial(c) = earlier_run(&res, &dir, &engine, false).unwrap() else {
            panic!("no partial run")
        };
        assert!(c.paths_done > before, "the cut save's {} paths, after {before}", c.paths_done);
        let resumed = run_ensemble(&res, &engine, &batched, Some(&dir), false, Some(&c)).unwrap();
        assert_eq!((resumed.output.paths_done, &resumed.output.acc), (640, &whole.output.acc));
    }

    /// An interrupted run resumed with more paths (or fewer, but more than it finished)
    /// ends with the statistics of one run of that many; fewer than it finished are
    /// refused.
    #[test]
    fn an_interrupted_run_resumed_with_another_paths_count_ends_as_one_run_of_that_many() {
        let res =
            Scenario { paths: 640, t_end: 1.0, dt: 0.05, ..Scenario::default() }.resolve().unwrap();
        let engine = Engine::Cpu(crate::cpu::backend::Precision::F32);
        let batched = RunOptions { batch: Some(8), ..RunOptions::default() };
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("run");
        let done = interrupted_run(&res, &engine, &path);
        for paths in [1000, 320] {
            let more = res.with_paths(paths);
            let whole = run_ensemble(&more, &engine, &batched, None, false, None).unwrap();
            let copy = tmp.path().join(format!("copy-{paths}"));
            std::fs::create_dir(&copy).unwrap();
            for f in [SUMMARY_FILE, STATS_FILE, TIMESERIES_FILE, crate::rundir::FORMATION_FILE] {
                std::fs::copy(path.join(f), copy.join(f)).unwrap();
            }
            let dir = RunDir::create(&copy, "--out").unwrap();
            let Earlier::Partial(c) = earlier_run(&more, &dir, &engine, false).unwrap() else {
                panic!("not continued")
            };
            assert_eq!((c.paths_done, c.paths_requested), (done, 640));
            let resumed =
                run_ensemble(&more, &engine, &batched, Some(&dir), false, Some(&c)).unwrap();
            assert_eq!(
                (resumed.output.paths_done, &resumed.output.acc),
                (paths, &whole.output.acc)
            );
        }
        let dir = RunDir::create(&path, "--out").unwrap();
        let Err(e) = earlier_run(&res.with_paths(done), &dir, &engine, false) else {
            panic!("as many paths as finished continued")
        };
        let e = e.to_string();
        assert!(
            e.contains(&format!(
                "holds {done} finished paths of a run of 640, and this run asks for {done} paths"
            )),
            "{e}"
        );
        assert!(e.contains(&format!("any number above {done}")), "{e}");
    }

    #[test]
    fn first_finals_are_the_first_paths_in_order_or_none() {
        let f = |p: u32| (p, vec![p as f64]);
        // From two shards, in any order.
        assert_eq!(
            first_finals(vec![f(5), f(3), f(4), f(0), f(1), f(2)]),
            Some((0..6).map(|p| vec![p as f64]).collect())
        );
        assert_eq!(first_finals(Vec::new()), Some(Vec::new()));
        assert_eq!(first_finals(vec![f(1), f(2)]), None, "path 0 missing");
        assert_eq!(first_finals(vec![f(0), f(0), f(1)]), None, "path 0 twice");
    }

    #[test]
    fn scenario_differences_name_each_key_with_both_values() {
        let a = Scenario::default();
        let b = Scenario { c2: 0.002, paths: 7, ..Scenario::default() };
        assert_eq!(
            scenario_differences(&a, &b),
            ["c2: 0.001 there, 0.002 here", "paths: 1000 there, 7 here"]
        );
        assert_eq!(scenario_differences(&a, &a), ["the same options, another hash"]);
    }
}
