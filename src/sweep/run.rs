//! Running a sweep: the grid's cells one after another on one engine, each finished
//! cell written to `sweep.csv` at once, resumable; the cost estimate from a short pilot;
//! and the merge of a sweep's shards.

use super::csv::{
    cell_in_name, cell_of_paths_name, cell_paths_name, cell_rows, read_meta, read_sweep,
    sweep_text, write_sweep, CellRows, SweepMeta, CELL_PATHS_PATTERN, EPS_COLUMN, HALF_DT_COLUMN,
    SWEEP_FILE, SWEEP_META,
};
use super::grid::Grid;
use crate::error::{Error, Result};
use crate::report::DtCheck;
use crate::rundir::{PathsCsv, RunDir};
use crate::runner::{self, Engine, RunOptions};
use crate::scenario::{Resolved, Scenario};
use crate::shard::{check_split, ShardSpec};
use crate::stats::Accumulator;
use std::path::{Path, PathBuf};

/// Called with each finished cell's index, scenario, statistics and step-size check.
pub type OnCell<'a> =
    dyn FnMut(usize, &Scenario, &Accumulator, Option<&crate::report::DtCheck>) + 'a;

/// Options of a sweep.
pub struct SweepOptions<'a> {
    /// The cells already finished in `sweep.csv` (from [`load_finished`]), skipped when
    /// their resolved scenario is the same.
    pub finished: Vec<CellRows>,
    /// Stop after this many newly run cells (default: none).
    pub max_cells: Option<usize>,
    /// How each cell runs: batch size, stop request (Ctrl-C), a progress bar over the
    /// whole sweep (its `range` is ignored).
    pub run: RunOptions,
    /// Called with each finished cell's scenario and statistics.
    pub on_cell: &'a mut OnCell<'a>,
    /// Run only the cells k with k mod M = K (default: all).
    pub shard: Option<crate::shard::ShardSpec>,
    /// Rerun every cell at dt/2 and record whether its probabilities moved (default: false).
    pub dt_check: bool,
    /// At most this many consecutive cells that can share a dispatch run together on a
    /// GPU (default: 1; see [`auto_cells_per_dispatch`]).
    pub cells_per_dispatch: usize,
    /// Also write each cell's `paths.csv` ([`cell_paths_name`]), one row per path as a run
    /// with `--save-paths` writes it; a finished cell without one runs again (default:
    /// false).
    pub save_paths: bool,
    /// Continue the cells that an earlier, stopped sweep left part-done
    /// ([`CELL_PARTIAL_PATTERN`]) instead of running them from the start (default: false).
    pub resume: bool,
    /// Hears, before anything runs, why a cell's kept paths cannot continue (another
    /// backend's arithmetic, rows `save_paths` needs and they lack, an unreadable file):
    /// that cell runs from the start; and, after a cell, why saving its progress failed
    /// ([`runner::unsaved_note`]).
    pub notice: &'a mut dyn FnMut(String),
}

/// The file an interrupted cell K leaves in the sweep directory: the paths it finished
/// ([`CellPartial`]), which `--resume` continues.
pub const CELL_PARTIAL_PATTERN: &str = "cell-K.partial.json";

/// Cell `k`'s [`CELL_PARTIAL_PATTERN`] file, and the file of its finished paths' rows
/// (with `--save-paths`; not a name [`cell_of_paths_name`] takes for a finished cell's).
fn partial_names(k: usize) -> (String, String) {
    (CELL_PARTIAL_PATTERN.replace('K', &k.to_string()), format!("paths-cell-{k}.partial.csv"))
}

/// What an interrupted cell had finished: paths `0 .. paths_done` (all of them when only
/// its step-size check was stopped), their statistics and wall time.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CellPartial {
    /// `formation-ensemble/cell-partial/v1`.
    pub schema: String,
    /// The cell's resolved scenario's hash.
    pub scenario_hash: String,
    /// The noise stream the paths were drawn with.
    pub stream_version: u32,
    /// The backend that ran them.
    pub backend: crate::report::BackendInfo,
    /// Paths finished, the first ones.
    pub paths_done: u64,
    /// Their wall time, seconds.
    pub wall_s: f64,
    /// Their statistics.
    pub stats: Accumulator,
    /// True when their rows are in the cell's partial `paths.csv`.
    pub rows: bool,
}

const CELL_PARTIAL_SCHEMA: &str = "formation-ensemble/cell-partial/v1";

/// Cell `k`'s kept paths in `dir` ([`CELL_PARTIAL_PATTERN`]): none, kept paths that
/// continue exactly (the same scenario, noise stream and arithmetic, statistics that fit,
/// and with `save_paths` their rows), or why they cannot, and the cell runs from the start.
fn partial_state(
    dir: &RunDir,
    k: usize,
    res: &Resolved,
    engine: &Engine,
    save_paths: bool,
) -> Option<std::result::Result<CellPartial, String>> {
    let (json, rows) = partial_names(k);
    let text = std::fs::read_to_string(dir.file(&json)).ok()?;
    let p: CellPartial = match serde_json::from_str(&text) {
        Ok(p) => p,
        Err(e) => {
            let (line, problem) =
                (crate::error::line_prefix(e.line()), crate::error::json_problem(&e));
            return Some(Err(format!("cell {k}'s {json} cannot be read, {line}{problem}")));
        }
    };
    let n = p.paths_done;
    let here = crate::report::BackendInfo::of(engine);
    let why = if p.schema != CELL_PARTIAL_SCHEMA {
        format!("cell {k}'s {json} is of another format ({})", p.schema)
    } else if p.scenario_hash != res.hash_hex() {
        format!("the {n} kept paths of cell {k} are of another scenario (or input files that read otherwise)")
    } else if p.stream_version != crate::rng::STREAM_VERSION {
        format!(
            "the {n} kept paths of cell {k} were drawn with noise-stream version {}, this program draws version {}",
            p.stream_version,
            crate::rng::STREAM_VERSION
        )
    } else if !p.backend.same_arithmetic(&here) {
        format!(
            "the {n} kept paths of cell {k} ran on {}, this sweep on {}",
            p.backend.arithmetic(),
            here.arithmetic()
        )
    } else if n == 0 || n > res.scenario.paths || runner::check_kept(res, &p.stats, n).is_err() {
        format!("cell {k}'s {json} holds statistics that do not fit its {n} kept paths")
    } else if save_paths && !(p.rows && dir.file(&rows).exists()) {
        format!("the {n} kept paths of cell {k} have no rows in {rows} for --save-paths")
    } else {
        return Some(Ok(p));
    };
    Some(Err(why))
}

/// What a cell stopped with `out` keeps ([`CELL_PARTIAL_PATTERN`]); `rows` when its
/// finished paths' rows are kept beside it.
fn cell_partial(hash: &str, engine: &Engine, out: &runner::RunOutput, rows: bool) -> CellPartial {
    CellPartial {
        schema: CELL_PARTIAL_SCHEMA.into(),
        scenario_hash: hash.to_string(),
        stream_version: crate::rng::STREAM_VERSION,
        backend: crate::report::BackendInfo::of(engine),
        paths_done: out.paths_done,
        wall_s: out.wall_s,
        stats: out.acc.clone(),
        rows,
    }
}

/// Saves cell `k`'s progress `out` as a stop keeps it, while it runs: a copy of its
/// finished paths' rows where it writes them (`rows_so_far`), then its
/// [`CELL_PARTIAL_PATTERN`] file, which says how many there are.
fn save_cell(
    dir: &RunDir,
    k: usize,
    hash: &str,
    engine: &Engine,
    out: &runner::RunOutput,
    rows_so_far: Option<&mut PathsCsv>,
) -> Result<()> {
    let (json, rows) = partial_names(k);
    let has_rows = rows_so_far.is_some();
    if let Some(w) = rows_so_far {
        w.save_copy_as(&dir.file(&rows))?;
    }
    dir.write_json(&json, &cell_partial(hash, engine, out, has_rows), false)
}

/// Removes cell `k`'s partial state (it finished, or starts again).
fn remove_partial(dir: &RunDir, k: usize) {
    let (json, rows) = partial_names(k);
    let _ = std::fs::remove_file(dir.file(&json));
    let _ = std::fs::remove_file(dir.file(&rows));
}

/// Cells per GPU dispatch when the user does not choose: on a hardware GPU enough cells
/// of `paths` paths that a batch reaches [`crate::kernel::FULL_DEVICE_PATHS`]
/// invocations, at most 64 (1 for cells that fill the device alone); 1 on the CPU and on
/// a software adapter such as lavapipe, which gain nothing from it (lavapipe: 1.03× on
/// the circle, 0.92× on the star, in the bench) while a stopped group keeps none of its
/// cells.
pub fn auto_cells_per_dispatch(engine: &Engine, paths: u64) -> usize {
    #[cfg(feature = "gpu")]
    if let Engine::Gpu(ctx) = engine {
        if !ctx.is_software() {
            return cells_to_fill_a_device(paths);
        }
    }
    let _ = (engine, paths);
    1
}

/// Cells of `paths` paths for [`crate::kernel::FULL_DEVICE_PATHS`] invocations, 1 to 64.
pub fn cells_to_fill_a_device(paths: u64) -> usize {
    (crate::kernel::FULL_DEVICE_PATHS as u64).div_ceil(paths.max(1)).clamp(1, 64) as usize
}

/// What a sweep did.
#[derive(Clone, Debug, PartialEq)]
pub struct SweepReport {
    /// Cells in the grid.
    pub cells: usize,
    /// Cells run now.
    pub ran: usize,
    /// Cells found finished in `sweep.csv`.
    pub skipped: usize,
    /// Groups the cells run now ran in (cells that shared their dispatches; as many as
    /// `ran` when every cell ran alone).
    pub groups: usize,
    /// True when stopped before the grid was done.
    pub partial: bool,
    /// The stopped cells that kept the paths they finished for `--resume`: (cell, paths
    /// finished, paths of the cell).
    pub kept: Vec<(usize, u64, u64)>,
    /// The distinct backends of the rows now in `sweep.csv` ([`super::row_backends`]):
    /// more than one when a `--resume` ran on another backend's arithmetic.
    pub backends: Vec<String>,
}

/// Refuses a grid whose largest cell's statistics would not fit in memory
/// ([`runner::check_statistics_memory`]) before anything runs or is written. (With
/// `--dt-check` a cell's rerun at dt/2 has as many checkpoints.)
fn check_memory(cells: &[Resolved]) -> Result<()> {
    match cells.iter().max_by_key(|r| runner::statistics_bytes(r)) {
        Some(largest) => runner::check_statistics_memory(&[largest]),
        None => Ok(()),
    }
}

/// Runs the grid on `base` into `dir/sweep.csv`.
pub fn run_sweep(
    base: &Scenario,
    grid: &Grid,
    cells: &[Resolved],
    engine: &Engine,
    dir: &RunDir,
    opts: SweepOptions<'_>,
) -> Result<SweepReport> {
    let path = dir.file(SWEEP_FILE);
    let backend = crate::report::BackendInfo::of(engine).arithmetic();
    let mut done = opts.finished;
    let mut report = SweepReport {
        cells: cells.len(),
        ran: 0,
        skipped: 0,
        groups: 0,
        partial: false,
        kept: Vec::new(),
        backends: Vec::new(),
    };
    check_memory(cells)?;
    // A cell that cannot run on this engine is refused before any cell runs.
    for res in cells {
        engine.check_fits(res)?;
    }
    // The cells this run must compute, in grid order.
    let mut pending = Vec::new();
    for (k, res) in cells.iter().enumerate() {
        if opts.shard.is_some_and(|s| k as u32 % s.count != s.index) {
            continue;
        }
        let hash = res.hash_hex();
        // Done only when every ε row of the cell is there (a file cut at a line boundary
        // can hold some of them).
        // With --dt-check, only a checked cell is done.
        let complete = |rows: &[String]| {
            rows.len() == res.scenario.eps.len()
                && rows.iter().zip(&res.scenario.eps).all(|(r, e)| {
                    r.split(',').nth(EPS_COLUMN).and_then(|v| v.parse::<f64>().ok()) == Some(*e)
                        && (!opts.dt_check
                            || r.split(',').nth(HALF_DT_COLUMN).is_some_and(|v| !v.is_empty()))
                })
        };
        if done.iter().any(|(c, h, rows)| *c == k && *h == hash && complete(rows))
            && (!opts.save_paths || has_paths(dir, k, res))
        {
            report.skipped += 1;
            if let Some(b) = &opts.run.bar {
                b.inc(cell_cost(res, opts.dt_check));
            }
        } else {
            pending.push((k, hash));
        }
    }
    if let (true, Some((k, _))) = (opts.save_paths, pending.first()) {
        // The cells share their thresholds, so every row has the same size.
        crate::job::check_disk(
            &cells[*k],
            dir,
            pending.iter().map(|(k, _)| cells[*k].scenario.paths).sum(),
        )?;
    }
    // Only once nothing is left to refuse: a refused sweep writes nothing.
    dir.write_json(SWEEP_META, &SweepMeta::new(base, grid, cells, opts.shard), true)?;
    // The kept paths of interrupted cells that continue; why the others cannot is said
    // before anything runs (those cells run from the start).
    let mut kept = std::collections::BTreeMap::new();
    for (k, _) in pending.iter().filter(|_| opts.resume) {
        match partial_state(dir, *k, &cells[*k], engine, opts.save_paths) {
            Some(Ok(p)) => {
                kept.insert(*k, p);
            }
            Some(Err(why)) => (opts.notice)(format!(
                "note: {why}, so its {} paths run again from the start",
                cells[*k].scenario.paths
            )),
            None => {}
        }
    }
    let ropts = RunOptions { range: None, ..opts.run.clone() };
    let mut next = 0;
    while next < pending.len() {
        if opts.max_cells.is_some_and(|m| report.ran >= m)
            || opts.run.stop.as_ref().is_some_and(|s| s.load(std::sync::atomic::Ordering::Relaxed))
        {
            report.partial = true;
            break;
        }
        // The next pending cells that can share its dispatch, up to the group size (and
        // what --max-cells still allows). Only a GPU shares dispatches: elsewhere each cell
        // runs, and is written, on its own.
        let size = if engine.kind() == "gpu" { opts.cells_per_dispatch.max(1) } else { 1 };
        let room = size.min(opts.max_cells.map_or(usize::MAX, |m| m - report.ran));
        let first = &cells[pending[next].0].scenario;
        // A cell an earlier sweep left part-done continues on its own, from its paths.
        let from = kept.remove(&pending[next].0);
        let group: Vec<&(usize, String)> = if from.is_some() {
            vec![&pending[next]]
        } else {
            pending[next..]
                .iter()
                .take_while(|(k, _)| {
                    cells[*k].scenario.shares_dispatch(first) && !kept.contains_key(k)
                })
                .take(room)
                .collect()
        };
        next += group.len();
        let members: Vec<&Resolved> = group.iter().map(|(k, _)| &cells[*k]).collect();
        // With --save-paths each cell streams its rows into its own file, renamed into
        // place only when the cell is written to sweep.csv.
        let mut writers: Vec<Option<PathsCsv>> = Vec::new();
        for (k, _) in &group {
            writers.push(
                opts.save_paths
                    .then(|| {
                        PathsCsv::create(&dir.file(&cell_paths_name(*k)), &cells[*k].record.eps)
                    })
                    .transpose()?,
            );
        }
        // Each cell's progress is saved as it goes, as a stop would keep it, so that a sweep
        // killed outright resumes it.
        let outs = if group.len() == 1 {
            // One cell (always so on the CPU and lavapipe), perhaps from kept paths.
            let ((k, hash), res) = (group[0], members[0]);
            let done = from.as_ref().map_or(0, |p| p.paths_done);
            if let (Some(p), Some(w)) = (&from, &mut writers[0]) {
                w.append_saved(&dir.file(&partial_names(*k).1), 0, p.paths_done, "--resume")?;
            }
            if let (Some(b), true) = (&opts.run.bar, done > 0) {
                b.inc(done * res.grid.steps as u64);
            }
            let with_kept = |out: runner::RunOutput| match &from {
                Some(p) => runner::RunOutput::after(&p.stats, p.paths_done, p.wall_s, out),
                None => out,
            };
            let rest = res.scenario.paths - done;
            let out = if rest == 0 {
                runner::RunOutput {
                    acc: runner::new_accumulator(res),
                    paths_done: 0,
                    partial: false,
                    wall_s: 0.0,
                    unsaved: None,
                }
            } else {
                let writer = std::cell::RefCell::new(writers.pop().flatten());
                let range = RunOptions { range: Some((done as u32, rest as u32)), ..ropts.clone() };
                let out = runner::run_saving(
                    res,
                    engine,
                    &range,
                    &mut |b| match writer.borrow_mut().as_mut() {
                        Some(w) => w.write_batch(res, b),
                        None => Ok(()),
                    },
                    &mut |p| {
                        save_cell(
                            dir,
                            *k,
                            hash,
                            engine,
                            &with_kept(p.output()),
                            writer.borrow_mut().as_mut(),
                        )
                    },
                )?;
                writers.push(writer.into_inner());
                out
            };
            vec![with_kept(out)]
        } else {
            // Cells sharing a GPU dispatch: each one's progress saved after the same batch.
            let shared = std::cell::RefCell::new(std::mem::take(&mut writers));
            let outs = runner::run_cells_saving(
                &members,
                engine,
                &ropts,
                &mut |c, b| match &mut shared.borrow_mut()[c] {
                    Some(w) => w.write_batch(members[c], b),
                    None => Ok(()),
                },
                &mut |cells| {
                    for (c, p) in cells {
                        let (k, hash) = group[*c];
                        save_cell(
                            dir,
                            *k,
                            hash,
                            engine,
                            &p.output(),
                            shared.borrow_mut()[*c].as_mut(),
                        )?;
                    }
                    Ok(())
                },
            )?;
            writers = shared.into_inner();
            outs
        };
        report.groups += 1;
        // With --dt-check, the group's reruns at dt/2 share their dispatches too.
        let checks: Vec<Option<DtCheck>> = if opts.dt_check && outs.iter().all(|o| !o.partial) {
            let halves: Vec<Resolved> =
                members.iter().map(|r| crate::job::half_step(r)).collect::<Result<_>>()?;
            let halves: Vec<&Resolved> = halves.iter().collect();
            runner::run_cells(&halves, engine, &ropts)?
                .iter()
                .zip(members.iter().zip(&outs))
                .map(|(h, (r, o))| {
                    (!h.partial).then(|| crate::report::dt_check(r.grid.dt, &o.acc, &h.acc))
                })
                .collect()
        } else {
            vec![None; group.len()]
        };
        if let Some(why) = outs.iter().find_map(|o| o.unsaved.as_deref()) {
            (opts.notice)(runner::unsaved_note(why));
        }
        let ran_before = report.ran;
        for (((&(k, hash), out), check), writer) in group.iter().zip(&outs).zip(checks).zip(writers)
        {
            let res = &cells[*k];
            if out.partial || (opts.dt_check && check.is_none()) {
                report.partial = true;
                // The paths it finished (all of them when only the check was stopped) are
                // kept for --resume.
                if out.paths_done > 0 {
                    let (json, rows) = partial_names(*k);
                    let kept = cell_partial(hash, engine, out, writer.is_some());
                    if let Some(w) = writer {
                        w.finish_as(&dir.file(&rows))?;
                    }
                    dir.write_json(&json, &kept, false)?;
                    report.kept.push((*k, out.paths_done, res.scenario.paths));
                }
                continue;
            }
            if let Some(w) = writer {
                w.finish()?;
            }
            remove_partial(dir, *k);
            (opts.on_cell)(*k, &res.scenario, &out.acc, check.as_ref());
            done.retain(|(c, _, _)| c != k);
            done.push((
                *k,
                hash.clone(),
                cell_rows(*k, res, &out.acc, check.as_ref(), &backend, out.wall_s),
            ));
            report.ran += 1;
        }
        // The group's finished cells, written together (they finished together).
        if report.ran > ran_before {
            done.sort_by_key(|(c, _, _)| *c);
            write_sweep(&path, &done)?;
        }
        if report.partial {
            break;
        }
    }
    report.backends = super::row_backends(&done);
    Ok(report)
}

/// Whether `dir` holds cell `k`'s `paths.csv` for `res`'s thresholds (it is renamed into
/// place whole, and a cell of another scenario runs again anyway: the header is what is
/// left to check).
fn has_paths(dir: &RunDir, k: usize, res: &Resolved) -> bool {
    use std::io::BufRead;
    let Ok(f) = std::fs::File::open(dir.file(&cell_paths_name(k))) else {
        return false;
    };
    let mut first = String::new();
    std::io::BufReader::new(f).read_line(&mut first).is_ok()
        && first == PathsCsv::header(&res.record.eps)
}

/// The finished cells of the sweep in `dir` to resume (`resume`) as the sweep `here`,
/// checked before anything runs (refused, field `--resume` or `sweep --out`): a torn or
/// malformed `sweep.csv`, one drawn with another noise stream, finished or kept cells of
/// another sweep (another base, grid, horizon or shard: naming what differs), and a
/// `sweep.csv` or kept cells ([`CELL_PARTIAL_PATTERN`]) without `resume`, which would
/// be lost.
pub fn load_finished(dir: &RunDir, resume: bool, here: &SweepMeta) -> Result<Vec<CellRows>> {
    let path = dir.file(SWEEP_FILE);
    let kept = kept_cells(dir);
    if !path.exists() && kept.is_empty() {
        return Ok(Vec::new());
    }
    if !resume {
        let what = if path.exists() {
            format!("{} already exists", path.display())
        } else {
            let name = dir.file(&partial_names(kept[0]).0);
            format!(
                "{} holds the kept paths of an interrupted sweep ({})",
                dir.path().display(),
                name.display()
            )
        };
        return Err(Error::invalid(
            "sweep --out",
            what,
            "--resume to continue it, or another directory",
        ));
    }
    let there =
        dir.file(SWEEP_META).exists().then(|| read_meta(dir.path(), "--resume")).transpose()?;
    if let Some(there) = &there {
        let differ = there.differences(here);
        if !differ.is_empty() {
            return Err(Error::invalid(
                "--resume",
                format!("{} holds another sweep ({})", dir.path().display(), differ.join("; ")),
                "the options and input files of the sweep it continues (its sweep.json has them and their values' hashes), or another --out",
            ));
        }
    }
    if !path.exists() {
        return Ok(Vec::new());
    }
    let done = read_sweep(&path)?;
    if let (false, Some(old)) = (done.is_empty(), &there) {
        if old.stream_version != crate::rng::STREAM_VERSION {
            return Err(Error::invalid(
                "--resume",
                format!(
                    "{} was drawn with noise-stream version {}, this program draws version {}",
                    path.display(),
                    old.stream_version,
                    crate::rng::STREAM_VERSION
                ),
                "a new --out directory (cells of two noise streams are never mixed)",
            ));
        }
    }
    Ok(done)
}

/// The cells whose kept paths ([`CELL_PARTIAL_PATTERN`]) are in `dir`, in order.
fn kept_cells(dir: &RunDir) -> Vec<usize> {
    let mut cells: Vec<usize> = std::fs::read_dir(dir.path())
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| cell_in_name(CELL_PARTIAL_PATTERN, e.file_name().to_str()?))
        .collect();
    cells.sort_unstable();
    cells
}

/// Path-steps of one cell: its run, and with the step-size check the run at dt/2.
pub fn cell_cost(res: &Resolved, dt_check: bool) -> u64 {
    let steps = res.scenario.paths * res.grid.steps as u64;
    if dt_check {
        3 * steps
    } else {
        steps
    }
}

/// The measured cost of a sweep.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CostEstimate {
    /// Path-steps of all cells.
    pub path_steps: u64,
    /// Path-steps per second measured on the pilot.
    pub rate: f64,
}

impl CostEstimate {
    /// Estimated wall time, seconds.
    pub fn seconds(&self) -> f64 {
        self.path_steps as f64 / self.rate
    }
}

/// Estimates the cost of `cells` (each rerun at dt/2 with `dt_check`) from a short pilot
/// of the first cell (at most 256 paths × 2000 steps, run twice) on `engine`. A `stop`
/// raised meanwhile (Ctrl-C; the pilot of a large system takes a while) ends it with
/// [`Error::Interrupted`].
pub fn estimate_cost(
    cells: &[Resolved],
    engine: &Engine,
    dt_check: bool,
    stop: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
) -> Result<CostEstimate> {
    check_memory(cells)?;
    let path_steps = cells.iter().map(|r| cell_cost(r, dt_check)).sum();
    let Some(first) = cells.first() else {
        return Ok(CostEstimate { path_steps, rate: 1.0 });
    };
    let s = &first.scenario;
    let pilot =
        Scenario { paths: 256.min(s.paths), t_end: s.dt * 2000.0, checkpoints: 1, ..s.clone() }
            .resolve()?;
    // Twice, the faster counting: on a GPU the first run also compiles the kernel and
    // times the Philox multiplies (on lavapipe, once, it estimated 17 s for a sweep of
    // 1.2 s; twice, 0.2 s of kernel time).
    let mut rate = 1.0f64;
    let opts = RunOptions { stop, ..RunOptions::default() };
    for _ in 0..2 {
        let p = runner::run(&pilot, engine, &opts, &mut |_| Ok(()))?;
        if p.partial {
            return Err(Error::Interrupted);
        }
        rate = rate.max(p.paths_done as f64 * pilot.grid.steps as f64 / p.wall_s.max(1e-6));
    }
    Ok(CostEstimate { path_steps, rate })
}

/// Merges the shard directories of one sweep into `out/sweep.csv` (`field` names `out`
/// in errors): all shards of the same grid, each once, every cell present, checked
/// before `out` is created; the cells' `paths.csv` are copied beside it when every cell
/// has one (refused when only some do), unless `without_paths`.
pub fn merge_sweep(
    out: &Path,
    field: &str,
    shards: &[PathBuf],
    without_paths: bool,
) -> Result<MergedSweep> {
    let metas: Vec<SweepMeta> =
        shards.iter().map(|d| read_meta(d, "merge SHARD")).collect::<Result<_>>()?;
    let entries: Vec<(&Path, &str, ShardSpec)> = shards
        .iter()
        .zip(&metas)
        .map(|(d, m)| (d.as_path(), m.grid_hash.as_str(), m.shard_spec()))
        .collect();
    check_split(&entries, "sweep")?;
    crate::shard::check_out_apart(out, field, shards)?;
    if let Some(spec) = read_meta(out, field).ok().and_then(|m| m.shard) {
        return Err(Error::invalid(
            field,
            format!(
                "{} holds shard {spec} of a sweep, which the merge would replace",
                out.display()
            ),
            "a directory of its own for the merged sweep, e.g. study/merged",
        ));
    }
    let first = &metas[0];
    if let Some((d, m)) =
        shards.iter().zip(&metas).find(|(_, m)| m.stream_version != first.stream_version)
    {
        return Err(Error::invalid(
            "merge SHARD",
            format!(
                "{} was drawn with noise-stream version {}, {} with version {}",
                d.display(),
                m.stream_version,
                shards[0].display(),
                first.stream_version
            ),
            "shards of one noise stream",
        ));
    }
    // Each cell with the shard that holds it.
    let mut cells: Vec<(CellRows, &Path)> = Vec::new();
    for d in shards {
        cells.extend(read_sweep(&d.join(SWEEP_FILE))?.into_iter().map(|c| (c, d.as_path())));
    }
    cells.sort_by_key(|((c, _, _), _)| *c);
    // A cell counts only with all its ε rows, once; cells beyond the grid are foreign.
    let n_eps = first.base.eps.len();
    cells.retain(|((c, _, rows), _)| rows.len() == n_eps && *c < first.cells);
    cells.dedup_by_key(|((c, _, _), _)| *c);
    let have: Vec<usize> = cells.iter().map(|((c, _, _), _)| *c).collect();
    let absent: Vec<String> =
        (0..first.cells).filter(|k| !have.contains(k)).map(|k| k.to_string()).collect();
    if !absent.is_empty() {
        return Err(Error::invalid(
            "merge SHARD",
            format!("cell(s) {} not finished in any shard", absent.join(", ")),
            "finished shards (rerun a shard with --resume)",
        ));
    }
    // The cells' paths.csv (sweep --save-paths): all of them or none.
    let parts: Vec<(usize, PathBuf)> =
        cells.iter().map(|((c, _, _), d)| (*c, d.join(cell_paths_name(*c)))).collect();
    let without: Vec<String> =
        parts.iter().filter(|(_, f)| !f.is_file()).map(|(c, _)| c.to_string()).collect();
    let with = parts.len() - without.len();
    let copy = !without_paths && with > 0;
    if copy && with < parts.len() {
        let have = if with == 1 { "has its" } else { "have their" };
        let (cells_none, none) =
            if without.len() == 1 { ("cell", "has") } else { ("cells", "have") };
        return Err(Error::invalid(
            "merge SHARD",
            format!(
                "{} {have} {CELL_PATHS_PATTERN} (sweep --save-paths) but {cells_none} {} {none} none",
                crate::error::counted(with as u64, "cell"),
                without.join(", ")
            ),
            "shards that all ran with --save-paths (rerun the others with it and --resume), or merge --no-paths",
        ));
    }
    if copy {
        let instead = "more disk, or merge --no-paths (sweep.csv needs no per-path storage)";
        RunDir::check_space_before(
            out,
            parts.iter().map(|(_, f)| f.as_path()),
            field,
            "the cells' paths.csv",
            instead,
        )?;
    }
    let out = RunDir::create(out, field)?;
    out.check_holds_none(crate::rundir::RUN_FILES)?;
    out.check_names_are_files(&crate::sweep::csv::SWEEP_OUTPUTS)?;
    // The cells' files, sweep.csv and sweep.json go into place together: a merge that
    // cannot write them all (a full disk) leaves OUT as it was.
    out.stage_writes();
    if copy {
        for (c, f) in &parts {
            out.copy_in(f, &cell_paths_name(*c))?;
        }
    }
    let cells: Vec<CellRows> = cells.into_iter().map(|(c, _)| c).collect();
    out.write(SWEEP_FILE, sweep_text(&cells).as_bytes())?;
    out.write_json(SWEEP_META, &SweepMeta { shard: None, ..first.clone() }, true)?;
    out.commit_staged()?;
    if !copy {
        // An earlier merge's cell files do not belong beside this sweep.csv.
        for k in 0..stale_cells(out.path()) {
            let f = out.file(&cell_paths_name(k));
            if f.is_file() {
                std::fs::remove_file(&f).map_err(|err| Error::Io {
                    field: field.into(),
                    path: f,
                    err,
                })?;
            }
        }
    }
    Ok(MergedSweep { grid: first.grid()?, backends: super::row_backends(&cells), cell_paths: copy })
}

/// One past the highest K of the `paths-cell-K.csv` in `dir` (0 when none).
fn stale_cells(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .filter_map(|e| cell_of_paths_name(e.ok()?.file_name().to_str()?))
        .map(|k| k + 1)
        .max()
        .unwrap_or(0)
}

/// What [`merge_sweep`] wrote.
#[derive(Clone, Debug)]
pub struct MergedSweep {
    /// The grid (for the plot).
    pub grid: Grid,
    /// The distinct backends of the merged rows ([`super::row_backends`]).
    pub backends: Vec<String>,
    /// True when the cells' `paths.csv` were copied beside the merged `sweep.csv`.
    pub cell_paths: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_cells_are_grouped_to_fill_a_device_large_ones_run_alone() {
        assert_eq!(cells_to_fill_a_device(100_000), 3);
        assert_eq!(cells_to_fill_a_device(10_000), 27);
        assert_eq!(cells_to_fill_a_device(1_000), 64, "at most 64");
        assert_eq!(cells_to_fill_a_device(1 << 18), 1);
        assert_eq!(cells_to_fill_a_device(1 << 22), 1);
        assert_eq!(
            auto_cells_per_dispatch(&Engine::Cpu(crate::cpu::backend::Precision::F32), 1_000),
            1,
            "the CPU runs cells alone"
        );
    }
}
