//! Sharded ensembles: shard K of M runs a contiguous slice of the paths and writes its
//! mergeable statistics to `shard.json`; merging all M shards gives exactly what one run
//! of every path gives, because noise and initial conditions are pure functions of
//! (seed, path) and the statistics are fixed-bin histograms and integer sums. Also the
//! Slurm job-array scripts that run the shards and the merge on a cluster.

use crate::error::{Error, Result};
use crate::report::{BackendInfo, Files, Program, Summary};
use crate::rundir::{RunDir, PATHS_FILE, TIMESERIES_FILE};
use crate::runner::{Engine, RunOptions, RunOutput};
use crate::scenario::{Resolved, Scenario};
use crate::stats::Accumulator;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The schema tag of `shard.json`.
pub const SHARD_SCHEMA: &str = "formation-ensemble/shard/v1";
/// The file a shard writes into its directory.
pub const SHARD_FILE: &str = "shard.json";

/// Shard `index` of `count` (0-based), as `--shard K/M`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardSpec {
    /// K.
    pub index: u32,
    /// M.
    pub count: u32,
}

impl std::str::FromStr for ShardSpec {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let bad = |problem: String| {
            Error::invalid(
                "--shard",
                problem,
                "K/M with 0 ≤ K < M, e.g. 0/4 (K is SLURM_ARRAY_TASK_ID)",
            )
        };
        let (k, m) =
            s.split_once('/').ok_or_else(|| bad(format!("no '/' between K and M in '{s}'")))?;
        let whole = |name: &str, t: &str| {
            t.trim()
                .parse::<u32>()
                .map_err(|_| bad(format!("{name} '{t}' is not a whole number below 2^32")))
        };
        let (index, count) = (whole("K", k)?, whole("M", m)?);
        if index >= count {
            return Err(bad(format!("K = {index} is not below M = {count}")));
        }
        Ok(ShardSpec { index, count })
    }
}

impl std::fmt::Display for ShardSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl ShardSpec {
    /// The paths of this shard: `(first, count)`, contiguous, covering all paths once.
    pub fn range(&self, paths: u64) -> (u32, u32) {
        let lo = paths * self.index as u64 / self.count as u64;
        let hi = paths * (self.index as u64 + 1) / self.count as u64;
        (lo as u32, (hi - lo) as u32)
    }
}

/// Where a shard sits in its ensemble.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardInfo {
    /// K and M.
    pub spec: ShardSpec,
    /// Its first path.
    pub first_path: u32,
    /// Its number of paths.
    pub paths: u32,
}

/// `shard.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardFile {
    /// [`SHARD_SCHEMA`].
    pub schema: String,
    /// Who wrote it.
    pub program: Program,
    /// The whole ensemble's resolved scenario.
    pub scenario: Scenario,
    /// The noise-stream layout the numbers were drawn with ([`crate::rng::STREAM_VERSION`];
    /// files written before it was recorded read as 1).
    #[serde(default = "crate::rng::stream_version_1")]
    pub stream_version: u32,

    /// Its hash, continued over `inputs` where there are any ([`Resolved::hash_hex`]).
    pub scenario_hash: String,
    /// What the shard read from its input files (a `file:` graph, targets or a(0)); absent
    /// where it reads none (and in files written before it was recorded).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub inputs: Vec<crate::scenario::InputFile>,
    /// Which shard.
    pub shard: ShardInfo,
    /// The backend that ran it.
    pub backend: BackendInfo,
    /// Wall time, seconds.
    pub wall_s: f64,
    /// The shard's statistics.
    pub stats: Accumulator,
    /// The final states (path, state) of its paths among the whole ensemble's first
    /// [`crate::figures::FORMATION_FINALS`], for the merged formation picture (empty in
    /// most shards, and in files written before it was recorded).
    #[serde(default)]
    pub finals: Vec<(u32, Vec<f64>)>,
    /// The shard's `paths.csv` beside `shard.json` (its paths' rows, `--save-paths`), which
    /// the merge joins into one; None without it (and in files written before it).
    #[serde(default)]
    pub paths_file: Option<String>,
    /// The paths an interrupted shard finished (its first ones, whose statistics, final
    /// states and rows it holds); its task's rerun runs the others, and the merge refuses
    /// it until then. Absent when the shard is whole.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub paths_done: Option<u32>,
}

impl ShardFile {
    /// Where this shard's `paths.csv` is, read from `path` (its directory or its
    /// `shard.json`); None when it ran without `--save-paths`.
    pub fn paths_csv(&self, path: &Path) -> Option<PathBuf> {
        self.paths_file.as_ref().map(|name| shard_dir(path).join(name))
    }
}

/// A shard's directory, from the directory or its `shard.json` as a merge is given it.
fn shard_dir(path: &Path) -> &Path {
    if path.is_dir() {
        path
    } else {
        path.parent().unwrap_or(Path::new("."))
    }
}

/// A shard's `shard.json`, from its directory or the file itself.
fn shard_json(path: &Path) -> PathBuf {
    if path.is_dir() {
        path.join(SHARD_FILE)
    } else {
        path.to_path_buf()
    }
}

/// What differs between the run of shard `s` and the run `res`, as `key: A there, B
/// here`: the scenario's keys, or where they are the same, the input files' values (as
/// a shard's rerun tells them, `job::inputs_differ`).
pub fn shard_differences(s: &ShardFile, res: &Resolved) -> Vec<String> {
    if s.scenario == res.scenario {
        vec![crate::job::inputs_differ(&s.inputs, res, ["there", "here"])]
    } else {
        crate::job::scenario_differences(&s.scenario, &res.scenario)
    }
}

/// Reads a shard from its directory (or its `shard.json` itself).
pub fn read_shard(path: &Path) -> Result<ShardFile> {
    let file = shard_json(path);
    if path.is_dir() {
        // Completes a save of the shard cut by a kill, as every opening of a run does.
        crate::rundir::RunDir::open(path, "merge SHARD")?;
    }
    if path.is_dir() && !file.exists() {
        // Say what the directory is instead, when it is something else this tool wrote.
        let what = if path.join(crate::sweep::SWEEP_META).exists() {
            "a sweep's directory (sweep.json), among shards of an ensemble"
        } else if path.join(crate::rundir::SUMMARY_FILE).exists() {
            "a run's directory (summary.json), not a shard"
        } else {
            "no shard"
        };
        return Err(Error::invalid(
            "merge SHARD",
            format!("{} holds no {SHARD_FILE}: {what}", path.display()),
            "the --out directories of `ensemble --shard K/M` (or all of one sweep's `sweep --shard K/M`)",
        ));
    }
    let text = std::fs::read_to_string(&file).map_err(|source| Error::Read {
        field: "merge SHARD".into(),
        path: file.clone(),
        err: source,
    })?;
    let s: ShardFile = serde_json::from_str(&text)
        .map_err(|e| Error::json_file("merge SHARD", file.clone(), &e))?;
    if s.schema != SHARD_SCHEMA {
        return Err(Error::FileContent {
            field: "merge SHARD".into(),
            path: file,
            line: 0,
            problem: format!("schema '{}', expected '{SHARD_SCHEMA}'", s.schema),
        });
    }
    Ok(s)
}

/// The checks every merge makes of a set of shards: one identity (the scenario's or the
/// sweep's hash, named `what`), one split, each shard exactly once, none missing.
/// `entries` are (where it came from, identity, spec); returns the positions of the
/// entries in shard order.
pub fn check_split(entries: &[(&Path, &str, ShardSpec)], what: &str) -> Result<Vec<usize>> {
    let Some(&(p0, id0, spec0)) = entries.first() else {
        return Err(Error::invalid(
            "merge SHARD",
            "no shards given",
            "the shard directories of one ensemble or sweep",
        ));
    };
    let m = spec0.count;
    let mut by_index: Vec<Option<usize>> = vec![None; m as usize];
    for (pos, &(p, id, spec)) in entries.iter().enumerate() {
        if id != id0 {
            return Err(Error::invalid(
                "merge SHARD",
                format!("{} belongs to {what} {id}, not {id0} of {}", p.display(), p0.display()),
                format!("shards of one {what}"),
            ));
        }
        if spec.count != m || spec.index >= m {
            return Err(Error::invalid(
                "merge SHARD",
                format!("{} is shard {spec} but {} is of {m}", p.display(), p0.display()),
                "shards of one split",
            ));
        }
        if let Some(prev) = by_index[spec.index as usize] {
            return Err(Error::invalid(
                "merge SHARD",
                format!(
                    "shard {spec} appears twice: {} and {}",
                    entries[prev].0.display(),
                    p.display()
                ),
                "each shard once",
            ));
        }
        by_index[spec.index as usize] = Some(pos);
    }
    let missing: Vec<String> = by_index
        .iter()
        .enumerate()
        .filter(|(_, e)| e.is_none())
        .map(|(k, _)| format!("{k}/{m}"))
        .collect();
    if !missing.is_empty() {
        return Err(Error::invalid(
            "merge SHARD",
            format!("shard(s) {} missing", missing.join(", ")),
            format!("all {m} shards"),
        ));
    }
    Ok(by_index.into_iter().flatten().collect())
}

/// Refuses a merge's `out` (named `field`) that is one of the shards (as in `merge
/// run/shard-*` without OUT, whose first shard would become OUT): writing the merge
/// there would replace that shard's files.
pub fn check_out_apart(out: &Path, field: &str, shards: &[PathBuf]) -> Result<()> {
    let Ok(out_real) = out.canonicalize() else { return Ok(()) };
    for p in shards {
        if shard_dir(p).canonicalize().is_ok_and(|d| d == out_real) {
            return Err(Error::invalid(
                field,
                format!("{} is the shard {} itself: the merge would replace its files", out.display(), p.display()),
                "a directory of its own for the merged result, e.g. run/merged (`merge run/merged run/shard-*`)",
            ));
        }
    }
    Ok(())
}

/// Checks that the shards are one ensemble, each shard exactly once, and merges them.
/// Returns the resolved scenario (its input files read once, here, and checked against
/// what the shards read), the merged statistics, the shards' backend
/// ([`BackendInfo::of_shards`]), the longest wall time and the stream version.
pub fn merge(
    shards: &[(PathBuf, ShardFile)],
) -> Result<(Resolved, Accumulator, BackendInfo, f64, u32)> {
    // An interrupted shard first: its rerun is what it needs, whatever else is missing.
    if let Some((p, s, k)) = shards.iter().find_map(|(p, s)| s.paths_done.map(|k| (p, s, k))) {
        return Err(Error::invalid(
            "merge SHARD",
            format!("{} is shard {}, interrupted after {k} of its {} paths", p.display(), s.shard.spec, s.shard.paths),
            "whole shards: rerun its task (the same `--shard` command into the same directory runs the paths it lacks)",
        ));
    }
    // Shards of one scenario whose input files read otherwise are told as such, not as
    // shards of two scenarios.
    if let [(p0, s0), rest @ ..] = shards {
        if let Some((p, s)) =
            rest.iter().find(|(_, s)| s.scenario == s0.scenario && s.inputs != s0.inputs)
        {
            let names = [format!("in {}", p0.display()), format!("in {}", p.display())];
            let differ =
                crate::scenario::input_differences(&s0.inputs, &s.inputs, [&names[0], &names[1]]);
            return Err(Error::invalid(
                "merge SHARD",
                format!(
                    "{} and {} ran the same options on input files that read otherwise ({})",
                    p0.display(),
                    p.display(),
                    differ.join("; ")
                ),
                "shards that read the same input files (rerun the odd ones)",
            ));
        }
    }
    let entries: Vec<(&Path, &str, ShardSpec)> =
        shards.iter().map(|(p, s)| (p.as_path(), s.scenario_hash.as_str(), s.shard.spec)).collect();
    let order = check_split(&entries, "scenario")?;
    let first = &shards[order[0]].1;
    if let Some((p, _)) = shards.iter().find(|(_, s)| s.scenario != first.scenario) {
        return Err(Error::invalid(
            "merge SHARD",
            format!("{} has the scenario hash of the others but another scenario", p.display()),
            "shards of one scenario",
        ));
    }
    if let Some((p, s)) = shards.iter().find(|(_, s)| s.stream_version != first.stream_version) {
        return Err(Error::invalid(
            "merge SHARD",
            format!(
                "{} was drawn with noise-stream version {}, {} with version {}",
                p.display(),
                s.stream_version,
                shards[order[0]].0.display(),
                first.stream_version
            ),
            "shards written by versions of the program with the same noise stream (rerun the odd ones)",
        ));
    }
    // Every shard's numbers must fit the scenario and the shard's own path count, so that
    // a damaged or edited file is refused by name rather than merged into nonsense.
    let res = first.scenario.resolve()?;
    // The merge computes the deterministic baselines and the formation picture from the
    // input files as they read now: they must be what the shards read.
    if res.hash_hex() != first.scenario_hash {
        return Err(Error::invalid(
            "merge SHARD",
            format!(
                "the shards' input files read otherwise now than when the shards ran ({})",
                crate::job::inputs_differ(&first.inputs, &res, ["in the shards", "now"])
            ),
            "the input files as the shards read them (their shard.json has their values' hashes), in the directory the shards ran in",
        ));
    }
    let fresh = crate::runner::new_accumulator(&res);
    for (p, s) in shards {
        let file = shard_json(p);
        let bad = |problem: String| Error::FileContent {
            field: "merge SHARD".into(),
            path: file.clone(),
            line: 0,
            problem,
        };
        let (lo, n) = s.shard.spec.range(first.scenario.paths);
        if (s.shard.first_path, s.shard.paths) != (lo, n) {
            return Err(bad(format!(
                "shard.first_path/paths = {}/{} but shard {} of {} paths is {lo}/{n}",
                s.shard.first_path, s.shard.paths, s.shard.spec, first.scenario.paths
            )));
        }
        fresh.check_same_bins(&s.stats).map_err(|e| bad(format!("stats: {e}")))?;
        s.stats.validate(s.shard.paths as u64).map_err(|e| bad(format!("stats.{e}")))?;
    }
    let by_index = order.iter().map(|&k| &shards[k]);
    let mut acc = first.stats.cleared();
    let mut wall = 0f64;
    for e in by_index {
        acc.merge(&e.1.stats);
        wall = wall.max(e.1.wall_s);
    }
    if acc.paths != first.scenario.paths {
        return Err(Error::invalid(
            "merge SHARD",
            format!("the shards hold {} paths, the scenario {}", acc.paths, first.scenario.paths),
            "complete shards",
        ));
    }
    let backends: Vec<(u32, &BackendInfo)> =
        order.iter().map(|&k| (shards[k].1.shard.spec.index, &shards[k].1.backend)).collect();
    Ok((res, acc, BackendInfo::of_shards(&backends), wall, first.stream_version))
}

/// What [`run_shard`] did.
#[derive(Clone, Debug, PartialEq)]
pub enum ShardOutcome {
    /// The shard ran and `shard.json` was written.
    Written(Box<ShardFile>),
    /// The directory already held this shard of this scenario: kept, not run again.
    AlreadyDone,
    /// Stopped after some batches: `shard.json` holds the paths it finished
    /// (`paths_done`), for the rerun to continue.
    Stopped(Box<ShardFile>),
}

/// Runs shard `spec` of `res`'s paths and writes `shard.json` into `dir`, with
/// `save_paths` also its paths' rows in `paths.csv` (written before `shard.json`, so the
/// rows a shard names are there). A rerun of a finished array task keeps the shard (and
/// runs it again only when it now asks for `paths.csv` and the shard has none); a
/// directory holding another shard is refused. A shard stopped after some of its
/// batches (a Slurm time limit, `scancel`) keeps them: `shard.json` says how many paths
/// it finished (`paths_done`), and its rerun runs only the others, to the bits of an
/// uninterrupted shard (from the start instead where they would not be: another
/// backend's arithmetic, or `paths.csv` asked for that the kept paths did not write).
/// `notice` hears, before the run, why kept paths are run again.
pub fn run_shard(
    res: &Resolved,
    engine: &Engine,
    spec: ShardSpec,
    dir: &RunDir,
    opts: &RunOptions,
    save_paths: bool,
    notice: &mut dyn FnMut(String),
) -> Result<ShardOutcome> {
    let file = dir.file(SHARD_FILE);
    let mut kept: Option<ShardFile> = None;
    if file.exists() {
        let done = read_shard(&file)?;
        if done.scenario_hash == res.hash_hex() && done.shard.spec == spec {
            let has_paths = done.paths_csv(dir.path()).is_some_and(|p| p.exists());
            match done.paths_done {
                None if !save_paths || has_paths => return Ok(ShardOutcome::AlreadyDone),
                None => notice(format!(
                    "note: shard {spec} is done but has no {} in {}; running its {} paths again to write it",
                    PATHS_FILE,
                    dir.path().display(),
                    done.shard.paths
                )),
                Some(k) => {
                    let sound = crate::runner::check_kept(res, &done.stats, k as u64).is_ok()
                        && k < done.shard.paths
                        && (done.shard.first_path, done.shard.paths) == spec.range(res.scenario.paths);
                    if !sound {
                        return Err(Error::FileContent {
                            field: "--shard".into(),
                            path: file,
                            line: 0,
                            problem: format!("an interrupted shard whose statistics do not fit its {k} finished paths"),
                        });
                    }
                    // Why the kept paths cannot continue exactly, and what running again gives.
                    let here = BackendInfo::of(engine);
                    let restart = if !done.backend.same_arithmetic(&here) {
                        Some((format!("ran on {}, this run on {}", done.backend.arithmetic(), here.arithmetic()), ""))
                    } else if save_paths && !has_paths {
                        Some((format!("have no {PATHS_FILE} in {}", dir.path().display()), " to write it"))
                    } else {
                        None
                    };
                    match restart {
                        Some((why, what)) => notice(format!(
                            "note: the {k} finished paths of interrupted shard {spec} {why}, so its {} paths run again from the start{what}",
                            done.shard.paths
                        )),
                        None => kept = Some(done),
                    }
                }
            }
        } else if done.scenario == res.scenario && done.shard.spec == spec {
            return Err(Error::invalid(
                "--shard",
                format!(
                    "{} holds shard {spec} of these options, whose input files read otherwise ({})",
                    file.display(),
                    crate::job::inputs_differ(&done.inputs, res, ["there", "here"])
                ),
                "the input files as the shard read them (its shard.json has their values' hashes), or an empty directory",
            ));
        } else {
            return Err(Error::invalid(
                "--shard",
                format!(
                    "{} holds shard {} of scenario {}",
                    file.display(),
                    done.shard.spec,
                    done.scenario_hash
                ),
                "an empty directory per shard",
            ));
        }
    }
    let (first, count) = spec.range(res.scenario.paths);
    let before = kept.as_ref().and_then(|k| k.paths_done).unwrap_or(0);
    // paths.csv and shard.json go into place together: a shard that cannot write both
    // keeps what the directory held.
    dir.stage_writes();
    let paths_csv = if save_paths {
        crate::job::check_disk(res, dir, count as u64)?;
        let mut w = dir.paths_csv(&res.record.eps)?;
        if before > 0 {
            w.append_saved(&dir.file(PATHS_FILE), first as u64, before as u64, "--shard")?;
        }
        Some(w)
    } else {
        None
    };
    // Shared by the batches' sink and the saves.
    let paths_csv = std::cell::RefCell::new(paths_csv);
    let finals =
        std::cell::RefCell::new(kept.as_ref().map(|k| k.finals.clone()).unwrap_or_default());
    let with_kept = |out: RunOutput| match &kept {
        Some(k) => RunOutput::after(&k.stats, before as u64, k.wall_s, out),
        None => out,
    };
    let shard_file = |out: RunOutput, finals: Vec<(u32, Vec<f64>)>| ShardFile {
        schema: SHARD_SCHEMA.into(),
        program: Program::this(),
        scenario: res.scenario.clone(),
        scenario_hash: res.hash_hex(),
        inputs: res.inputs.clone(),
        stream_version: crate::rng::STREAM_VERSION,
        shard: ShardInfo { spec, first_path: first, paths: count },
        backend: BackendInfo::of(engine),
        wall_s: out.wall_s,
        paths_done: out.partial.then_some(out.paths_done as u32),
        stats: out.acc,
        finals,
        paths_file: save_paths.then(|| PATHS_FILE.to_string()),
    };
    let rest = RunOptions { range: Some((first + before, count - before)), ..opts.clone() };
    let out = crate::runner::run_saving(
        res,
        engine,
        &rest,
        &mut |b| {
            crate::job::collect_finals(res, b, &mut finals.borrow_mut());
            match paths_csv.borrow_mut().as_mut() {
                Some(w) => w.write_batch(res, b),
                None => Ok(()),
            }
        },
        // The shard a stop here would leave: its rerun continues it.
        &mut |p| {
            dir.save_progress(|| {
                if let Some(w) = paths_csv.borrow_mut().as_mut() {
                    w.save_copy_in(dir, PATHS_FILE)?;
                }
                dir.write_json(
                    SHARD_FILE,
                    &shard_file(with_kept(p.output()), finals.borrow().clone()),
                    false,
                )
            })
        },
    )?;
    if out.partial && out.paths_done == 0 {
        // Nothing more finished: the directory stays as it was (dropping the unfinished
        // paths.csv removes its temporary file).
        return Err(Error::Interrupted);
    }
    let out = with_kept(out);
    if let Some(why) = &out.unsaved {
        notice(crate::runner::unsaved_note(why));
    }
    if let Some(w) = paths_csv.into_inner() {
        w.finish_in(dir, PATHS_FILE)?;
    }
    let partial = out.partial;
    let shard = shard_file(out, finals.into_inner());
    dir.write_json(SHARD_FILE, &shard, false)?;
    dir.finish_run()?;
    Ok(if partial {
        ShardOutcome::Stopped(Box::new(shard))
    } else {
        ShardOutcome::Written(Box::new(shard))
    })
}

/// What [`merge_into`] wrote.
#[derive(Clone, Debug)]
pub struct Merged {
    /// The merged summary.
    pub summary: Summary,
    /// False when the shards ran on backends of different arithmetic (kind, precision
    /// or adapter; see [`BackendInfo::same_arithmetic`]): the merge then agrees with a
    /// run of all paths on any one of them in distribution, not bit for bit.
    pub one_arithmetic: bool,
}

/// Merges the shards of one ensemble into the directory `out` (`field` names it in
/// errors) as one run of all paths would have written it (`summary.json`,
/// `timeseries.csv`, `stats.json`, in 2-D `formation.json` when the shards recorded
/// the first paths' final states, and unless `without_paths` `paths.csv` when every
/// shard wrote one). The shards are checked before `out` is created, so a refused merge
/// leaves nothing behind (the rows of the shards' `paths.csv` are checked as they are
/// copied: a damaged one is refused before any file of the merge is written into `out`).
pub fn merge_into(
    out: &Path,
    field: &str,
    shard_paths: &[PathBuf],
    without_paths: bool,
    overwrite: bool,
    progress_bar: bool,
) -> Result<Merged> {
    // Before the shards' checks: `merge s0 s1 s2` takes s0 as OUT, and the shards would be
    // reported missing where the output was left out.
    check_out_apart(out, field, shard_paths)?;
    if out.join(SHARD_FILE).exists() {
        return Err(Error::invalid(
            field,
            format!(
                "{} holds a shard ({SHARD_FILE}), which the merge would delete; it is taken as OUT, the directory given first",
                out.display()
            ),
            "OUT first, a directory of its own for the merged result: `ensemble merge run/merged run/shard-*`",
        ));
    }
    let shards =
        shard_paths.iter().map(|p| Ok((p.clone(), read_shard(p)?))).collect::<Result<Vec<_>>>()?;
    let (res, acc, backend, wall_s, stream_version) = merge(&shards)?;
    let one_arithmetic =
        shards.iter().all(|(_, s)| s.backend.same_arithmetic(&shards[0].1.backend));
    let parts = if without_paths { None } else { paths_parts(&shards)? };
    if let Some(parts) = &parts {
        let files = parts.iter().map(|(f, _, _)| f.as_path());
        let instead = "more disk, or merge --no-paths (the summary needs no per-path storage)";
        RunDir::check_space_before(out, files, field, "the shards' paths.csv", instead)?;
    }
    let out = RunDir::create(out, field)?;
    out.check_holds_none(crate::sweep::csv::SWEEP_FILES)?;
    out.check_owned()?;
    crate::job::check_replaces(&res, &out, field, overwrite)?;
    // All of the merge's files or none: an earlier merge in OUT stays whole otherwise.
    out.stage_writes();
    if let Some(parts) = &parts {
        join_paths(&res, &out, parts, progress_bar)?;
    }
    let baselines = crate::job::deterministic_baselines(&res);
    let output = RunOutput { paths_done: acc.paths, acc, partial: false, wall_s, unsaved: None };
    let files = Files {
        timeseries: Some(TIMESERIES_FILE.into()),
        paths: parts.is_some().then(|| PATHS_FILE.into()),
    };
    let mut summary = crate::report::summarize(
        &res,
        backend,
        &output,
        baselines.as_ref().map(crate::report::baseline),
        files,
    );
    summary.stream_version = stream_version;
    out.write_timeseries(&res, &output.acc)?;
    out.write_stats(&output.acc)?;
    let finals = crate::job::first_finals(
        shards.iter().flat_map(|(_, s)| s.finals.iter().cloned()).collect(),
    );
    let expected = (res.scenario.paths as usize).min(crate::figures::FORMATION_FINALS);
    if let Some(finals) = finals.filter(|f| f.len() == expected) {
        crate::job::write_formation(&res, &out, &finals, baselines.as_ref())?;
    }
    out.write_summary(&summary)?;
    out.finish_run()?;
    Ok(Merged { summary, one_arithmetic })
}

/// The shards' `paths.csv` in shard order with their paths (file, first, count), when
/// every shard wrote one; None when none did; refused when only some did, or when one
/// is missing.
fn paths_parts(shards: &[(PathBuf, ShardFile)]) -> Result<Option<Vec<(PathBuf, u64, u64)>>> {
    let with: Vec<&Path> =
        shards.iter().filter(|(_, s)| s.paths_file.is_some()).map(|(p, _)| p.as_path()).collect();
    if with.is_empty() {
        return Ok(None);
    }
    if with.len() < shards.len() {
        let without: Vec<String> = shards
            .iter()
            .filter(|(_, s)| s.paths_file.is_none())
            .map(|(p, _)| p.display().to_string())
            .collect();
        return Err(Error::invalid(
            "merge SHARD",
            format!("{} wrote paths.csv (--save-paths) but {} did not", with[0].display(), without.join(", ")),
            "shards that all ran with --save-paths (rerun the others with it: a finished shard runs again only to add paths.csv), or merge --no-paths",
        ));
    }
    let mut parts: Vec<(u32, PathBuf, u64, u64)> = Vec::new();
    for (p, s) in shards {
        let name = s.paths_file.as_deref().unwrap_or_default();
        if name.is_empty() || name.contains(['/', '\\']) || name == ".." {
            return Err(Error::invalid(
                "merge SHARD",
                format!("{} names paths_file '{name}'", p.display()),
                "the name of a file beside shard.json (paths.csv)",
            ));
        }
        let file = s.paths_csv(p).expect("every shard has paths_file");
        if !file.is_file() {
            return Err(Error::invalid(
                "merge SHARD",
                format!("{} names {} but it is not there", p.display(), file.display()),
                "the shard's directory as its task left it",
            ));
        }
        parts.push((s.shard.spec.index, file, s.shard.first_path as u64, s.shard.paths as u64));
    }
    parts.sort_by_key(|p| p.0);
    Ok(Some(parts.into_iter().map(|(_, f, a, n)| (f, a, n)).collect()))
}

/// Joins the shards' `paths.csv` into `out`'s (its disk checked before `out` was
/// created); with `progress_bar`, a bar counts the rows.
fn join_paths(
    res: &Resolved,
    out: &RunDir,
    parts: &[(PathBuf, u64, u64)],
    progress_bar: bool,
) -> Result<()> {
    let mut w = out.paths_csv(&res.record.eps)?;
    let bar =
        progress_bar.then(|| crate::runner::row_progress_bar(parts.iter().map(|p| p.2).sum()));
    for (file, first, count) in parts {
        w.append_part(file, *first, *count, "merge SHARD", bar.as_ref())?;
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    w.finish_in(out, PATHS_FILE)
}

/// Submits the array script and the merge script with `--dependency=afterok` on the
/// array; returns the two job ids.
pub fn submit_slurm(array: &Path, merge_job: &Path) -> Result<(String, String)> {
    let sbatch = |extra: &[String], script: &Path| -> Result<String> {
        let o = std::process::Command::new("sbatch")
            .arg("--parsable")
            .args(extra)
            .arg(script)
            .output()
            .map_err(|e| Error::Io {
                field: "--submit".into(),
                path: "sbatch".into(),
                err: std::io::Error::new(
                    e.kind(),
                    format!("cannot run sbatch (is Slurm installed and on PATH?): {e}"),
                ),
            })?;
        if !o.status.success() {
            return Err(Error::Io {
                field: "--submit".into(),
                path: script.to_path_buf(),
                err: std::io::Error::other(format!(
                    "sbatch failed: {}",
                    String::from_utf8_lossy(&o.stderr).trim()
                )),
            });
        }
        Ok(String::from_utf8_lossy(&o.stdout).trim().split(';').next().unwrap_or("").to_string())
    };
    let id = sbatch(&[], array)?;
    let mid = sbatch(&[format!("--dependency=afterok:{id}")], merge_job)?;
    Ok((id, mid))
}

/// Options of the Slurm scripts.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct SlurmOptions {
    /// `--partition` (default: the cluster's).
    pub partition: Option<String>,
    /// `--gpus-per-task` (default: none).
    pub gpus_per_task: Option<u32>,
    /// `--time` limit of each task, in one of sbatch's forms ([`check_slurm_time`];
    /// default: the cluster's).
    pub time: Option<String>,
    /// `--backend` of the tasks (default: auto).
    pub backend: String,
}

/// The time limit forms sbatch documents, as the error names them.
const SLURM_TIME_FORMS: &str = "a time limit as sbatch takes it: minutes, minutes:seconds, hours:minutes:seconds, days-hours, \
     days-hours:minutes or days-hours:minutes:seconds, in digits, e.g. 02:00:00 or 2-12 (minutes and seconds below 60 after \
     the first field, hours below 24 after days)";

/// Refuses a `--time` that is none of sbatch's forms (minutes, minutes:seconds,
/// hours:minutes:seconds, days-hours, days-hours:minutes, days-hours:minutes:seconds), or
/// a minute or second of 60 and above, or an hour of 24 and above after days, where it
/// does not lead: sbatch would refuse the job only at submission, or read a typo.
pub fn check_slurm_time(t: &str) -> Result<()> {
    let bad = |why: String| Error::invalid("--time", format!("'{t}' {why}"), SLURM_TIME_FORMS);
    let (days, rest) = match t.split_once('-') {
        Some((d, rest)) => (Some(d), rest),
        None => (None, t),
    };
    let fields: Vec<&str> = rest.split(':').collect();
    let all: Vec<&str> = days.into_iter().chain(fields.iter().copied()).collect();
    if all.iter().any(|f| f.is_empty() || !f.chars().all(|c| c.is_ascii_digit())) {
        return Err(bad("is not of that form".into()));
    }
    // Each field's name and bound (None: the leading field, which has none).
    let names: &[(&str, Option<u64>)] = match (days.is_some(), fields.len()) {
        (false, 1) => &[("minutes", None)],
        (false, 2) => &[("minutes", None), ("seconds", Some(60))],
        (false, 3) => &[("hours", None), ("minutes", Some(60)), ("seconds", Some(60))],
        (true, 1) => &[("days", None), ("hours", Some(24))],
        (true, 2) => &[("days", None), ("hours", Some(24)), ("minutes", Some(60))],
        (true, 3) => {
            &[("days", None), ("hours", Some(24)), ("minutes", Some(60)), ("seconds", Some(60))]
        }
        _ => return Err(bad("is not of that form".into())),
    };
    for (f, (name, bound)) in all.iter().zip(names) {
        let v: u64 = f.parse().map_err(|_| bad(format!("has too many digits in its {name}")))?;
        if let Some(b) = bound {
            if v >= *b {
                return Err(bad(format!("has {v} {name}")));
            }
        }
    }
    Ok(())
}

/// A value for an `#SBATCH` line as sbatch reads it: in double quotes, since unquoted
/// whitespace ends the value and an unquoted `#` starts a comment, with `"` and `\`
/// escaped by a backslash.
fn sbatch_value(v: &str) -> String {
    format!("\"{}\"", v.replace('\\', "\\\\").replace('"', "\\\""))
}

/// The log file `name` (an sbatch file-name pattern such as `shard-%a.log`) in `dir`,
/// the directory's own `%` doubled so that sbatch replaces only the pattern's.
fn log_pattern(dir: &Path, name: &str) -> String {
    format!("{}/{name}", dir.display().to_string().replace('%', "%%"))
}

/// The `#SBATCH` lines of a job `name` logging to `log`, run in `cwd`: the directory the
/// scripts were written from, so that the relative paths they were given (a `file:` input
/// in `scenario.toml`, a sweep's `--scenario`) read the same files wherever the scripts
/// are submitted from.
fn sbatch_header(name: &str, o: &SlurmOptions, log: &str, cwd: &Path) -> String {
    let mut h = format!(
        "#!/bin/bash\n#SBATCH --job-name={name}\n#SBATCH --output={}\n#SBATCH --chdir={}\n",
        sbatch_value(log),
        sbatch_value(&cwd.display().to_string())
    );
    if let Some(p) = &o.partition {
        h += &format!("#SBATCH --partition={}\n", sbatch_value(p));
    }
    if let Some(t) = &o.time {
        h += &format!("#SBATCH --time={t}\n");
    }
    h
}

/// What the array tasks of [`write_slurm`] run.
#[derive(Debug, Clone, Copy)]
pub enum SlurmJob<'a> {
    /// Shard K of one ensemble: the paths of [`ShardSpec::range`]; `task`: options each
    /// task adds (e.g. `--save-paths`); `merge`: the options of the merge (e.g. `--plot`
    /// and the figure options).
    Run { scenario: &'a Scenario, task: &'a [String], merge: &'a [String] },
    /// Shard K of a sweep: the cells k with k mod M = K. `task`: the options of `ensemble
    /// sweep`, without --out, --shard, --resume, --backend and --quiet, which each task
    /// sets; `merge`: the options of the merge that draws the plot (the sweep's
    /// --plot-eps, --format, --width, --height).
    Sweep { task: &'a [String], merge: &'a [String] },
}

/// One word for bash: as it is when it holds nothing bash would interpret, else quoted.
pub fn sh_word(w: &str) -> String {
    let plain =
        !w.is_empty() && w.chars().all(|c| c.is_ascii_alphanumeric() || "_-./:,=+@%".contains(c));
    if plain {
        w.to_string()
    } else {
        format!("'{}'", w.replace('\'', "'\\''"))
    }
}

/// Refuses a Slurm directory whose `shard-K` directories hold the shards of another job
/// (another `what`, e.g. scenario, than `id`, or another number of shards than `count`),
/// before any script is written: every task would fail on its directory. `found` reads
/// the identity and shard of a directory, with what differs from this job as `key: A
/// there, B here` (None where it holds no shard). Shards of this same job are fine: its
/// tasks keep them.
pub fn check_slurm_shards(
    dir: &Path,
    count: u32,
    what: &str,
    id: &str,
    found: impl Fn(&Path) -> Option<(String, ShardSpec, Vec<String>)>,
) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Ok(()) };
    let mut names: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .and_then(|n| n.strip_prefix("shard-"))
                    .is_some_and(|k| k.parse::<u32>().is_ok())
        })
        .collect();
    names.sort();
    for p in names {
        if let Some((other, spec, differ)) = found(&p) {
            if other != id || spec.count != count {
                let differ = if other != id && !differ.is_empty() {
                    format!(" ({})", differ.join("; "))
                } else {
                    String::new()
                };
                return Err(Error::invalid(
                    "--out",
                    format!("{} holds shard {spec} of {what} {other}{differ}, not one of this {what} {id} in {count} shards", p.display()),
                    "a new --out (or the same job as before: its finished shards are kept)",
                ));
            }
        }
    }
    Ok(())
}

/// Writes `DIR/shards.sbatch` (a job array of `count` tasks, each running shard
/// `$SLURM_ARRAY_TASK_ID` into `DIR/shard-K`) and `DIR/merge.sbatch` (the merge into
/// `DIR/merged`), and for an ensemble `DIR/scenario.toml`, which the tasks read; returns
/// the two scripts. Both run in the working directory of this process (`--chdir`).
pub fn write_slurm(
    dir: &Path,
    job: &SlurmJob,
    count: u32,
    exe: &Path,
    o: &SlurmOptions,
) -> Result<(PathBuf, PathBuf)> {
    if let Some(t) = &o.time {
        check_slurm_time(t)?;
    }
    let io = |source| Error::Io { field: "--out".into(), path: dir.to_path_buf(), err: source };
    std::fs::create_dir_all(dir).map_err(io)?;
    let dir = std::path::absolute(dir).map_err(io)?;
    let cwd = std::env::current_dir().map_err(io)?;
    let exe_w = sh_word(&exe.display().to_string());
    let dir_w = sh_word(&dir.display().to_string());
    let task = match job {
        SlurmJob::Run { scenario, task: extra, .. } => {
            let scen = dir.join("scenario.toml");
            crate::rundir::write_atomic(&scen, scenario.to_toml().as_bytes())?;
            format!(
                "# Shard K of {count} of one ensemble; rerunning a task is safe: a finished shard is kept.\n{exe_w} --scenario {} --shard \"$K/{count}\" --backend {}{} --quiet --out {dir_w}/shard-\"$K\"\n",
                sh_word(&scen.display().to_string()),
                o.backend,
                extra.iter().map(|a| format!(" {}", sh_word(a))).collect::<String>()
            )
        }
        SlurmJob::Sweep { task: args, .. } => format!(
            "# The cells k mod {count} = K of a sweep; rerunning a task is safe: --resume skips the cells it finished.\n{exe_w} sweep {} --shard \"$K/{count}\" --backend {} --quiet --resume --out {dir_w}/shard-\"$K\"\n",
            args.iter().map(|a| sh_word(a)).collect::<Vec<_>>().join(" "),
            o.backend
        ),
    };
    let mut shards = sbatch_header("fe-shards", o, &log_pattern(&dir, "shard-%a.log"), &cwd);
    shards += &format!("#SBATCH --array=0-{}\n", count - 1);
    if let Some(g) = o.gpus_per_task {
        shards += &format!("#SBATCH --gpus-per-task={g}\n");
    }
    shards += "set -euo pipefail\nK=\"$SLURM_ARRAY_TASK_ID\"\n";
    shards += &task;
    let (SlurmJob::Run { merge, .. } | SlurmJob::Sweep { merge, .. }) = job;
    let merge_opts: String = merge.iter().map(|a| format!(" {}", sh_word(a))).collect();
    let mut merge = sbatch_header("fe-merge", o, &log_pattern(&dir, "merge.log"), &cwd);
    merge += &format!(
        "# Merges the {count} shards once the array has succeeded (submitted with --dependency=afterok).\nset -euo pipefail\n{exe_w} merge{merge_opts} {dir_w}/merged {}\n",
        (0..count).map(|k| format!("{dir_w}/shard-{k}")).collect::<Vec<_>>().join(" ")
    );
    let (a, b) = (dir.join("shards.sbatch"), dir.join("merge.sbatch"));
    crate::rundir::write_atomic(&a, shards.as_bytes())?;
    crate::rundir::write_atomic(&b, merge.as_bytes())?;
    Ok((a, b))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_every_path_once() {
        for (paths, m) in [(10u64, 3u32), (1, 4), (1000, 7), (5, 5)] {
            let mut next = 0u64;
            for k in 0..m {
                let (first, n) = ShardSpec { index: k, count: m }.range(paths);
                assert_eq!(first as u64, next);
                next += n as u64;
            }
            assert_eq!(next, paths);
        }
        for (text, problem) in [
            ("4/4", "K = 4 is not below M = 4"),
            ("1/0", "K = 1 is not below M = 0"),
            ("x", "no '/' between K and M in 'x'"),
            ("1/-2", "M '-2' is not a whole number below 2^32"),
        ] {
            let e = text.parse::<ShardSpec>().unwrap_err().to_string();
            assert!(e.starts_with(&format!("invalid --shard: {problem} (allowed: K/M")), "{e}");
        }
        assert_eq!("2/5".parse::<ShardSpec>().unwrap(), ShardSpec { index: 2, count: 5 });
    }

    #[test]
    fn sbatch_lines_quote_what_sbatch_would_split_or_drop() {
        assert_eq!(sbatch_value("/plain/dir/shard-%a.log"), "\"/plain/dir/shard-%a.log\"");
        // Whitespace and `#` inside the quotes; `"` and `\` escaped.
        assert_eq!(sbatch_value(r#"/a b/c#d/e"f\g"#), r#""/a b/c#d/e\"f\\g""#);
        assert_eq!(
            log_pattern(Path::new("/runs/100%/x"), "shard-%a.log"),
            "/runs/100%%/x/shard-%a.log"
        );
    }

    #[test]
    fn time_limits_take_sbatchs_forms() {
        for t in [
            "90",
            "0",
            "90:30",
            "01:30:00",
            "48:00:00",
            "2-12",
            "2-12:30",
            "0-00:10:00",
            "1-23:59:59",
        ] {
            assert!(check_slurm_time(t).is_ok(), "{t}");
        }
        for (t, why) in [
            ("1:60:00", "has 60 minutes"),
            ("1:00:60", "has 60 seconds"),
            ("90:75", "has 75 seconds"),
            ("1-24", "has 24 hours"),
            ("1-2:3:4:5", "is not of that form"),
            ("1:2:3:4", "is not of that form"),
            ("90min", "is not of that form"),
            ("1--2", "is not of that form"),
            ("-1", "is not of that form"),
            ("1:", "is not of that form"),
            ("", "is not of that form"),
            (" 1", "is not of that form"),
            ("99999999999999999999", "has too many digits in its minutes"),
        ] {
            let e = check_slurm_time(t).unwrap_err().to_string();
            assert!(
                e.contains(&format!("'{t}' {why}")) && e.contains("days-hours:minutes:seconds"),
                "{t}: {e}"
            );
        }
    }

    #[test]
    fn shell_words_survive_bash() {
        for w in
            ["plain/path-1.toml", "1e-4..1e-1:log:13", "with space", "it's", "$HOME", "a\"b", ""]
        {
            let out = std::process::Command::new("bash")
                .arg("-c")
                .arg(format!("printf %s {}", sh_word(w)))
                .output()
                .unwrap();
            assert_eq!(String::from_utf8_lossy(&out.stdout), w, "{}", sh_word(w));
        }
    }
}
