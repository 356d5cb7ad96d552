//! The ensemble runner: picks an engine, streams its batches into the
//! [`Accumulator`] (and, when asked, into `paths.csv`), shows
//! progress, stops cleanly on request, and reports what it ran.

use crate::cpu::backend::{CpuKernel, Precision, ReferenceKernel};
use crate::error::{Error, Result};
#[cfg(feature = "gpu")]
use crate::gpu::{
    engine::{CheckpointReadback, GpuKernel, GpuRunOptions},
    AdapterChoice, GpuContext,
};
use crate::kernel::{drive, BatchResult, PathKernel, NEVER};
use crate::scenario::Resolved;
use crate::stats::{Accumulator, PathRow};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Where the paths are computed.
pub enum Engine {
    /// The WGSL kernels on a GPU adapter.
    #[cfg(feature = "gpu")]
    Gpu(Box<GpuContext>),
    /// The CPU backend (the lane kernel, any formation), in the given precision.
    Cpu(Precision),
    /// The `f64` reference integrator, one path at a time (slow; for checking).
    Reference,
}

/// The `--backend` choices.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum BackendChoice {
    /// A hardware GPU if one is found, else the CPU (with a one-line notice).
    #[default]
    Auto,
    /// Any GPU adapter, software ones (lavapipe) included; an error when there is none.
    Gpu,
    /// The CPU backend on all cores.
    Cpu,
    /// The `f64` reference integrator.
    Reference,
}

impl BackendChoice {
    /// The name `--backend` takes.
    pub fn name(self) -> &'static str {
        match self {
            BackendChoice::Auto => "auto",
            BackendChoice::Gpu => "gpu",
            BackendChoice::Cpu => "cpu",
            BackendChoice::Reference => "reference",
        }
    }

    /// Refuses `--adapter` and `--precision` where the backend would not use them: an
    /// adapter picks a GPU (auto or gpu), and f64 is the CPU's arithmetic (the GPU kernels
    /// are f32), so it goes with cpu, reference (always f64) or auto without an adapter,
    /// which then runs on the CPU.
    pub fn check(self, adapter: Option<&str>, precision: Precision) -> Result<()> {
        if let (BackendChoice::Cpu | BackendChoice::Reference, Some(a)) = (self, adapter) {
            return Err(Error::invalid(
                "--adapter",
                format!("'{a}' with --backend {}", self.name()),
                "--adapter with --backend auto or gpu (it picks the GPU adapter)",
            ));
        }
        if precision == Precision::F64 && (self == BackendChoice::Gpu || adapter.is_some()) {
            return Err(Error::invalid(
                "--precision",
                format!("f64 with {}", if adapter.is_some() { "--adapter" } else { "--backend gpu" }),
                "f64 on the CPU (--backend cpu, or auto without --adapter); the GPU kernels are f32",
            ));
        }
        Ok(())
    }
}

/// What a build without the `gpu` feature says when a GPU is asked for.
#[cfg(not(feature = "gpu"))]
pub const NO_GPU_BUILD: &str =
    "this ensemble was built without the `gpu` feature (cargo build --no-default-features)";

impl Engine {
    /// Resolves `--backend`, `--adapter` and `--precision` (checked by
    /// [`BackendChoice::check`]; auto with f64 is the CPU). `notice` receives the
    /// one-line message printed when `auto` falls back to the CPU.
    pub fn choose(
        backend: BackendChoice,
        adapter: Option<&str>,
        precision: Precision,
        notice: &mut dyn FnMut(String),
    ) -> Result<Engine> {
        backend.check(adapter, precision)?;
        match backend {
            BackendChoice::Reference => Ok(Engine::Reference),
            BackendChoice::Cpu => Ok(Engine::Cpu(precision)),
            BackendChoice::Auto if precision == Precision::F64 => Ok(Engine::Cpu(precision)),
            BackendChoice::Auto if adapter.is_none() => match Self::gpu(adapter, false) {
                Ok(e) => Ok(e),
                Err(_) => {
                    notice("note: no hardware GPU adapter found; running on the CPU (--backend gpu uses a software adapter such as lavapipe)".into());
                    Ok(Engine::Cpu(precision))
                }
            },
            _ => Self::gpu(adapter, true),
        }
    }

    #[cfg(feature = "gpu")]
    fn gpu(adapter: Option<&str>, allow_software: bool) -> Result<Engine> {
        GpuContext::new(&AdapterChoice { name: adapter.map(str::to_string), allow_software })
            .map(|c| Engine::Gpu(Box::new(c)))
    }

    #[cfg(not(feature = "gpu"))]
    fn gpu(adapter: Option<&str>, _allow_software: bool) -> Result<Engine> {
        Err(Error::invalid(
            if adapter.is_some() { "--adapter" } else { "--backend" },
            "a GPU was asked for",
            NO_GPU_BUILD.to_string() + "; use --backend cpu or reference",
        ))
    }

    /// The backend's kernel for one run of `res`, ready for the batch driver; with
    /// `per_path_phi` every batch keeps every path's checkpoint Φ (a GPU otherwise bins
    /// large batches' on the device: [`crate::gpu::engine::CheckpointReadback`]).
    pub fn kernel(&self, res: &Resolved, per_path_phi: bool) -> Result<Box<dyn PathKernel + '_>> {
        #[cfg(not(feature = "gpu"))]
        let _ = per_path_phi; // only a GPU bins checkpoints
        Ok(match self {
            #[cfg(feature = "gpu")]
            Engine::Gpu(ctx) => Box::new(GpuKernel::new(ctx, res, &gpu_run_options(per_path_phi))?),
            Engine::Cpu(p) => Box::new(CpuKernel::new(res, *p)?),
            Engine::Reference => Box::new(ReferenceKernel),
        })
    }

    /// A one-line description for reports.
    pub fn describe(&self) -> String {
        match self {
            #[cfg(feature = "gpu")]
            Engine::Gpu(ctx) => format!("gpu: {}", ctx.describe()),
            // The instruction set the lane kernel picks on this CPU, so that every figure
            // says what ran it.
            Engine::Cpu(p) => format!(
                "cpu ({}, {}, {})",
                p.name(),
                crate::cpu::lanes::Isa::detect().name(),
                threads()
            ),
            Engine::Reference => format!("cpu-reference (f64, {})", threads()),
        }
    }

    /// The short name of the backend: gpu, cpu or reference.
    pub fn kind(&self) -> &'static str {
        match self {
            #[cfg(feature = "gpu")]
            Engine::Gpu(_) => "gpu",
            Engine::Cpu(_) => "cpu",
            Engine::Reference => "reference",
        }
    }

    /// The adapter's name, for a GPU engine.
    pub fn adapter(&self) -> Option<String> {
        match self {
            #[cfg(feature = "gpu")]
            Engine::Gpu(ctx) => Some(ctx.describe()),
            _ => None,
        }
    }

    /// Refuses a scenario this engine's arithmetic cannot hold (on the `f32` ones,
    /// [`crate::kernel::check_fits_f32`]), so that a sweep can check every cell before
    /// anything runs.
    pub fn check_fits(&self, res: &Resolved) -> Result<()> {
        match self.precision() {
            Precision::F32 => crate::kernel::check_fits_f32(res),
            Precision::F64 => Ok(()),
        }
    }

    /// The arithmetic: `f32` or `f64`.
    pub fn precision(&self) -> Precision {
        match self {
            Engine::Cpu(p) => *p,
            Engine::Reference => Precision::F64,
            #[cfg(feature = "gpu")]
            Engine::Gpu(_) => Precision::F32,
        }
    }
}

/// The GPU options of a run: every path's checkpoint Φ with `per_path_phi`, else binned
/// on the device where that reads back less.
#[cfg(feature = "gpu")]
fn gpu_run_options(per_path_phi: bool) -> GpuRunOptions {
    let checkpoints =
        if per_path_phi { CheckpointReadback::PerPath } else { CheckpointReadback::Auto };
    GpuRunOptions { checkpoints, ..GpuRunOptions::default() }
}

/// An empty accumulator for `res`'s thresholds, collision threshold and time grid.
pub fn new_accumulator(res: &Resolved) -> Accumulator {
    Accumulator::new(
        &res.record.eps,
        res.record.collision_threshold,
        res.grid.dt,
        res.grid.steps as u64,
        res.grid.n_checkpoints(),
    )
}

/// The worker threads, as the descriptions say it: "1 thread", "2 threads".
fn threads() -> String {
    match rayon::current_num_threads() {
        1 => "1 thread".into(),
        n => format!("{n} threads"),
    }
}

/// Options of [`run`].
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Paths per batch (default: the engine's own choice).
    pub batch: Option<u32>,
    /// Set to stop the run; completed batches are kept (default: never).
    pub stop: Option<Arc<AtomicBool>>,
    /// Show a progress bar on stderr (default: false).
    pub progress_bar: bool,
    /// First path and number of paths (default: all of the scenario's).
    pub range: Option<(u32, u32)>,
    /// A progress bar owned by the caller (a sweep's), advanced by path-steps
    /// (default: none).
    pub bar: Option<indicatif::ProgressBar>,
    /// Hand `sink` every path's checkpoint Φ (default: false: a batch binned on the
    /// device carries only its first path's; the statistics are the same bits).
    pub per_path_phi: bool,
    /// Hand [`run_saving`]'s `save` what the run has finished, after a batch, once this
    /// long has passed since the start or the last save ([`SaveClock`]), so that a process
    /// killed outright keeps it (default: never).
    pub save_every: Option<Duration>,
}

/// How often the command line saves a run's progress unless told (`--save-every`): a
/// minute, so that a killed run loses at most about that much of its paths' work.
pub const DEFAULT_SAVE_EVERY: Duration = Duration::from_secs(60);

/// A save takes at most this share of a run: the next one waits at least this many times
/// as long as the last one took.
pub const SAVE_COST_FACTOR: u32 = 20;

/// When the next save of a run's progress is due ([`RunOptions::save_every`]): `every`
/// after the start or the end of the last save, and never sooner than
/// [`SAVE_COST_FACTOR`] times that save's own time, so that saving a large `paths.csv`
/// again and again costs at most about 5% of the run.
#[derive(Clone, Copy, Debug)]
pub struct SaveClock {
    every: Duration,
    last: Instant,
    wait: Duration,
}

impl SaveClock {
    /// The clock of a run started at `start`.
    pub fn new(every: Duration, start: Instant) -> Self {
        SaveClock { every, last: start, wait: every }
    }

    /// Whether a save is due at `now`.
    pub fn due(&self, now: Instant) -> bool {
        now.saturating_duration_since(self.last) >= self.wait
    }

    /// A save that took `cost` ended at `now`.
    pub fn saved(&mut self, now: Instant, cost: Duration) {
        self.last = now;
        self.wait = self.every.max(cost.saturating_mul(SAVE_COST_FACTOR));
    }
}

/// A run's saving of its progress ([`RunOptions::save_every`]): when the next save is
/// due, and why saving stopped where a save failed.
struct Saving {
    clock: Option<SaveClock>,
    unsaved: Option<String>,
}

impl Saving {
    fn new(every: Option<Duration>, start: Instant) -> Self {
        Saving { clock: every.map(|every| SaveClock::new(every, start)), unsaved: None }
    }

    /// Runs `save` where `may` (paths are left and no stop was asked for) and a save is
    /// due. One that fails ends the saving, its error kept for [`RunOutput::unsaved`]: the
    /// run goes on.
    fn offer(&mut self, may: bool, save: impl FnOnce() -> Result<()>) {
        let Some(clock) = self.clock.as_mut().filter(|c| may && c.due(Instant::now())) else {
            return;
        };
        let began = Instant::now();
        match save() {
            Ok(()) => clock.saved(Instant::now(), began.elapsed()),
            Err(e) => {
                self.unsaved = Some(e.to_string());
                self.clock = None;
            }
        }
    }
}

/// The note on a run whose progress could not be saved ([`RunOutput::unsaved`], `why`).
pub fn unsaved_note(why: &str) -> String {
    format!(
        "note: saving the run's progress failed ({why}), so it went on without saving again: a process killed before its end would have lost what had finished"
    )
}

/// What a run has finished so far, handed to [`run_saving`]'s `save`.
#[derive(Clone)]
pub struct Progress<'a> {
    /// The statistics of the paths finished.
    pub acc: &'a Accumulator,
    /// The paths finished: the run's first ones, in batches.
    pub paths_done: u64,
    /// Wall time since the run started, seconds.
    pub wall_s: f64,
}

impl Progress<'_> {
    /// As the output of a run stopped here (partial).
    pub fn output(&self) -> RunOutput {
        RunOutput {
            acc: self.acc.clone(),
            paths_done: self.paths_done,
            partial: true,
            wall_s: self.wall_s,
            unsaved: None,
        }
    }
}

/// What a run produced.
pub struct RunOutput {
    /// The reduced statistics.
    pub acc: Accumulator,
    /// Paths completed (all of them unless `partial`).
    pub paths_done: u64,
    /// True when the run was stopped before every path finished.
    pub partial: bool,
    /// Wall time, seconds.
    pub wall_s: f64,
    /// Why saving the run's progress stopped, where a save failed (a full disk): the run
    /// went on to its end without saving again (default: None).
    pub unsaved: Option<String>,
}

/// Checks statistics kept from an interrupted run of `res` (a `--resume`, a shard's or a
/// sweep cell's rerun): the scenario's bins, and counts that fit `paths` paths.
pub fn check_kept(
    res: &Resolved,
    kept: &Accumulator,
    paths: u64,
) -> std::result::Result<(), String> {
    new_accumulator(res).check_same_bins(kept)?;
    kept.validate(paths)
}

impl RunOutput {
    /// The paths `kept` from an interrupted run (its first `kept_paths`, in `kept_wall_s`
    /// seconds) followed by `rest`, the run of the others: the statistics are exact sums
    /// and counts, so the same as one run of every path.
    pub fn after(
        kept: &Accumulator,
        kept_paths: u64,
        kept_wall_s: f64,
        rest: RunOutput,
    ) -> RunOutput {
        let mut acc = kept.clone();
        acc.merge(&rest.acc);
        RunOutput {
            acc,
            paths_done: kept_paths + rest.paths_done,
            partial: rest.partial,
            wall_s: kept_wall_s + rest.wall_s,
            unsaved: rest.unsaved,
        }
    }
}

/// A rate as the summary prints it: `3.85e7 path-steps/s`.
pub fn format_rate(per_sec: f64) -> String {
    format!("{per_sec:.2e} path-steps/s")
}

/// The progress bar's style: as wide as the terminal (the bar takes what the text
/// leaves), the rate as the summary prints it, with the paths done in its message when
/// `paths`.
pub fn progress_style(paths: bool) -> indicatif::ProgressStyle {
    let template = if paths {
        "{elapsed_precise} [{wide_bar}] {percent:>3}% {msg} {rate}, eta {eta}"
    } else {
        "{elapsed_precise} [{wide_bar}] {percent:>3}% {rate}, eta {eta}"
    };
    indicatif::ProgressStyle::with_template(template)
        .expect("progress template")
        .with_key("rate", |s: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
            let _ = w.write_str(&format_rate(s.per_sec()));
        })
        .progress_chars("=> ")
}

/// The progress bar of every subcommand, over `total` path-steps (see [`progress_style`]).
pub fn progress_bar(total: u64, paths: bool) -> indicatif::ProgressBar {
    let b = indicatif::ProgressBar::new(total);
    b.set_style(progress_style(paths));
    b
}

/// The progress bar of a job counted in rows, `total` of them (the merge's join of the
/// shards' `paths.csv`), as wide as the terminal like [`progress_style`]'s.
pub fn row_progress_bar(total: u64) -> indicatif::ProgressBar {
    let style = indicatif::ProgressStyle::with_template(
        "{elapsed_precise} [{wide_bar}] {percent:>3}% {human_pos}/{human_len} rows, eta {eta}",
    )
    .expect("progress template")
    .progress_chars("=> ");
    indicatif::ProgressBar::new(total).with_style(style)
}

/// Streams one batch into the accumulator: its checkpoints (binned on the device, or
/// added here in parallel over blocks of checkpoints, [`Accumulator::add_checkpoints_of`]),
/// then its paths' outcomes in order. Every reduction is exact (counts, integer sums,
/// min/max), so the result does not depend on how the work is shared out.
pub fn accumulate(res: &Resolved, acc: &mut Accumulator, b: &BatchResult) {
    let n_ck = res.grid.n_checkpoints();
    let paths = 0..b.n_paths as usize;
    match &b.binned {
        Some(bins) => acc.merge_checkpoints(bins),
        None => {
            let rows: Vec<PathRow> = paths.clone().map(|k| path_row(b, n_ck, k, &[])).collect();
            acc.add_checkpoints_of(&rows, res.grid.checkpoint_every as u64);
        }
    }
    let mut hits = vec![None; res.record.eps.len()];
    for k in paths {
        let st = &b.stats[k];
        for (e, h) in hits.iter_mut().enumerate() {
            *h = (st.hit_step[e] != NEVER).then_some(st.hit_step[e] as u64);
        }
        acc.add_outcome(&path_row(b, n_ck, k, &hits));
    }
}

/// Path `k` of the batch as a row (no checkpoints where the device binned them).
fn path_row<'a>(
    b: &'a BatchResult,
    n_ck: usize,
    k: usize,
    hit_step: &'a [Option<u64>],
) -> PathRow<'a> {
    let st = &b.stats[k];
    PathRow {
        phi: if b.binned.is_some() { &[] } else { &b.phi[k * n_ck..(k + 1) * n_ck] },
        final_phi: b.final_phi[k],
        hit_step,
        min_edge: st.min_edge as f64,
        failed: st.failed != 0 || !b.final_phi[k].is_finite(),
        final_step: st.final_step as u64,
    }
}

/// Memory the statistics of one run of `res` take at most: its per-checkpoint Φ
/// histograms dominate, 42 KiB a checkpoint when its Φ fill all 5400 bins (they hold only
/// the bins from the lowest Φ to the highest, a few hundred on the paper's scenarios).
pub fn statistics_bytes(res: &Resolved) -> u64 {
    res.grid.n_checkpoints() as u64 * checkpoint_bytes(res)
}

/// Memory one checkpoint's statistics take.
fn checkpoint_bytes(res: &Resolved) -> u64 {
    let one = crate::stats::CheckpointStats::empty(res.record.eps.len());
    (std::mem::size_of_val(&one) + (one.phi.n_bins() + one.below.len()) * 8) as u64
}

/// The memory the system can still give this process (Linux: `MemAvailable` in
/// /proc/meminfo), None where unknown.
pub fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// The memory available now ([`available_memory`]) when `need` bytes would not fit in it;
/// None when they fit or the available memory is unknown (nothing is refused then).
pub fn memory_short_of(need: u64) -> Option<u64> {
    available_memory().filter(|free| need > *free)
}

/// Refuses, before anything is allocated, a run of `cells` whose statistics would not fit
/// in the memory available now: so many checkpoints (`--checkpoints 1e6` takes 19 GiB)
/// would otherwise get the process killed mid-run, with nothing written. Nothing is
/// refused where the available memory is unknown.
pub fn check_statistics_memory(cells: &[&Resolved]) -> Result<()> {
    let need: u64 = cells.iter().map(|r| statistics_bytes(r)).sum();
    match memory_short_of(need) {
        Some(free) => {
            let res = cells[0];
            Err(Error::invalid(
                "--checkpoints",
                format!(
                    "{} checkpoints{} may need {} of memory for their statistics, but {} is available",
                    res.scenario.checkpoints,
                    if cells.len() > 1 { format!(" in each of {} cells", cells.len()) } else { String::new() },
                    crate::error::show_bytes(need),
                    crate::error::show_bytes(free)
                ),
                format!("fewer checkpoints: each takes up to {} of memory", crate::error::show_bytes(checkpoint_bytes(res))),
            ))
        }
        None => Ok(()),
    }
}

/// Runs the scenario's paths on `engine`, reducing them into an accumulator; `sink` sees
/// every finished batch in path order (for `paths.csv`). A stop request ends the run after
/// the batches already finished, which are kept, and marks it partial.
pub fn run(
    res: &Resolved,
    engine: &Engine,
    opts: &RunOptions,
    sink: &mut dyn FnMut(&BatchResult) -> Result<()>,
) -> Result<RunOutput> {
    run_saving(res, engine, opts, sink, &mut |_| Ok(()))
}

/// [`run`], handing `save` what the run has finished after a batch (once `sink` has seen
/// it) whenever [`RunOptions::save_every`] says a save is due: never after the last batch
/// (the run's own end follows) nor once a stop is asked for (the stop writes what
/// finished). A save that fails (a full disk) does not end the run, which goes on
/// without saving again and says why in [`RunOutput::unsaved`].
pub fn run_saving(
    res: &Resolved,
    engine: &Engine,
    opts: &RunOptions,
    sink: &mut dyn FnMut(&BatchResult) -> Result<()>,
    save: &mut dyn FnMut(&Progress<'_>) -> Result<()>,
) -> Result<RunOutput> {
    let (first, count) = opts.range.unwrap_or((0, res.scenario.paths as u32));
    check_statistics_memory(&[res])?;
    let mut acc = new_accumulator(res);
    let total = count as u64 * res.grid.steps as u64;
    let own = opts.bar.is_none();
    let bar = match (&opts.bar, opts.progress_bar) {
        (Some(b), _) => Some(b.clone()),
        (None, true) => Some(progress_bar(total, true)),
        (None, false) => None,
    };
    let done = AtomicU64::new(0);
    let steps = res.grid.steps as u64;
    let stop = opts.stop.clone();
    let progress = |n: u64| {
        let d = done.fetch_add(n, Ordering::Relaxed) + n;
        if let Some(b) = &bar {
            if own {
                b.set_position(d);
                b.set_message(format!("{} paths,", d / steps.max(1)));
            } else {
                b.inc(n);
            }
        }
        !stop.as_ref().is_some_and(|s| s.load(Ordering::Relaxed))
    };
    let mut paths_done = 0u64;
    let start = Instant::now();
    let mut saving = Saving::new(opts.save_every, start);
    let stopped = || opts.stop.as_ref().is_some_and(|s| s.load(Ordering::Relaxed));
    let mut on_batch = |b: BatchResult| -> Result<()> {
        accumulate(res, &mut acc, &b);
        paths_done += b.n_paths as u64;
        sink(&b)?;
        saving.offer(paths_done < count as u64 && !stopped(), || {
            save(&Progress { acc: &acc, paths_done, wall_s: start.elapsed().as_secs_f64() })
        });
        Ok(())
    };
    let result = engine.kernel(res, opts.per_path_phi).and_then(|mut k| {
        drive(res, k.as_mut(), first, count, opts.batch, &progress, &mut on_batch)
    });
    if let (Some(b), true) = (&bar, own) {
        b.finish_and_clear();
    }
    let partial = match result {
        Ok(()) => false,
        Err(Error::Interrupted) => true,
        Err(e) => return Err(e),
    };
    Ok(RunOutput {
        acc,
        paths_done,
        partial,
        wall_s: start.elapsed().as_secs_f64(),
        unsaved: saving.unsaved,
    })
}

/// Runs several sweep cells that share a dispatch
/// ([`crate::scenario::Scenario::shares_dispatch`]) on `engine`: on a GPU together, each
/// batch holding the same paths of every cell ([`crate::gpu::engine::run_cells`]), else one
/// after another with [`run`]. Each cell's statistics are the same bits either way. A cell
/// run with others gets an equal share of their wall time. A stop request ends the run
/// after the batches already finished and marks every unfinished cell partial.
pub fn run_cells(
    cells: &[&Resolved],
    engine: &Engine,
    opts: &RunOptions,
) -> Result<Vec<RunOutput>> {
    run_cells_saving(cells, engine, opts, &mut |_, _| Ok(()), &mut |_| Ok(()))
}

/// The `save` of [`run_cells_saving`]: the cells' progress, each with its index.
pub type SaveCells<'a> = dyn FnMut(&[(usize, Progress<'_>)]) -> Result<()> + 'a;

/// [`run_cells`], handing each batch to `sink` with the index of its cell among `cells`
/// (a cell's batches in path order, as [`run`] hands them), and `save` what the cells
/// have finished, each with its index, whenever [`RunOptions::save_every`] says a save is
/// due (as [`run_saving`] does): on a GPU every cell of the group after the same batch
/// (each with an equal share of the wall time so far), elsewhere the one cell running.
pub fn run_cells_saving(
    cells: &[&Resolved],
    engine: &Engine,
    opts: &RunOptions,
    sink: &mut dyn FnMut(usize, &BatchResult) -> Result<()>,
    save: &mut SaveCells<'_>,
) -> Result<Vec<RunOutput>> {
    #[cfg(feature = "gpu")]
    if let (Engine::Gpu(ctx), true) = (engine, cells.len() > 1) {
        return run_cells_gpu(cells, ctx, opts, sink, save);
    }
    let one = RunOptions { range: None, ..opts.clone() };
    cells
        .iter()
        .enumerate()
        .map(|(c, res)| {
            run_saving(res, engine, &one, &mut |b| sink(c, b), &mut |p| save(&[(c, p.clone())]))
        })
        .collect()
}

#[cfg(feature = "gpu")]
fn run_cells_gpu(
    cells: &[&Resolved],
    ctx: &GpuContext,
    opts: &RunOptions,
    sink: &mut dyn FnMut(usize, &BatchResult) -> Result<()>,
    save: &mut SaveCells<'_>,
) -> Result<Vec<RunOutput>> {
    let res = cells[0];
    let count = res.scenario.paths as u32;
    check_statistics_memory(cells)?;
    let mut accs: Vec<Accumulator> = cells.iter().map(|r| new_accumulator(r)).collect();
    let mut done = vec![0u64; cells.len()];
    let stop = opts.stop.clone();
    let bar = opts.bar.clone().or_else(|| {
        opts.progress_bar
            .then(|| progress_bar(count as u64 * cells.len() as u64 * res.grid.steps as u64, false))
    });
    let progress = |n: u64| {
        if let Some(b) = &bar {
            b.inc(n);
        }
        !stop.as_ref().is_some_and(|s| s.load(Ordering::Relaxed))
    };
    let start = Instant::now();
    let mut saving = Saving::new(opts.save_every, start);
    let result = crate::gpu::engine::run_cells(
        ctx,
        cells,
        0,
        count,
        opts.batch,
        &gpu_run_options(opts.per_path_phi),
        &progress,
        &mut |c, b| {
            accumulate(cells[c], &mut accs[c], &b);
            done[c] += b.n_paths as u64;
            sink(c, &b)?;
            // After the batch's last cell every cell holds the same paths.
            let stopped = stop.as_ref().is_some_and(|s| s.load(Ordering::Relaxed));
            saving.offer(c + 1 == cells.len() && done[c] < count as u64 && !stopped, || {
                let wall_s = start.elapsed().as_secs_f64() / cells.len() as f64;
                let all: Vec<(usize, Progress<'_>)> = accs
                    .iter()
                    .zip(&done)
                    .enumerate()
                    .map(|(i, (acc, &paths_done))| (i, Progress { acc, paths_done, wall_s }))
                    .collect();
                save(&all)
            });
            Ok(())
        },
    );
    if let (Some(b), None) = (&bar, &opts.bar) {
        b.finish_and_clear();
    }
    match result {
        Ok(_) | Err(Error::Interrupted) => {}
        Err(e) => return Err(e),
    }
    let wall_s = start.elapsed().as_secs_f64() / cells.len() as f64;
    Ok(accs
        .into_iter()
        .zip(done)
        .map(|(acc, paths_done)| RunOutput {
            acc,
            paths_done,
            partial: paths_done < count as u64,
            wall_s,
            unsaved: saving.unsaved.clone(),
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The `f32` engine refuses what its kernels cannot hold, the `f64` ones run it; a
    /// sweep's cells go through this before any of them runs.
    #[test]
    fn only_the_f32_engines_refuse_constants_beyond_f32() {
        let res =
            crate::scenario::Scenario { c2: 1e39, t_end: 1.0, dt: 0.05, ..Default::default() }
                .resolve()
                .unwrap();
        let e = Engine::Cpu(Precision::F32).check_fits(&res).unwrap_err();
        assert!(e.is_bad_input() && e.to_string().contains("invalid --c2"), "{e}");
        assert!(Engine::Cpu(Precision::F64).check_fits(&res).is_ok());
        assert!(Engine::Reference.check_fits(&res).is_ok());
        let fine =
            crate::scenario::Scenario { c2: 1e38, ..res.scenario.clone() }.resolve().unwrap();
        assert!(Engine::Cpu(Precision::F32).check_fits(&fine).is_ok());
    }

    #[test]
    fn saves_are_due_every_interval_and_never_sooner_than_twenty_times_their_cost() {
        let t0 = Instant::now();
        let s = |x: f64| Duration::from_secs_f64(x);
        let mut c = SaveClock::new(s(60.0), t0);
        assert!(!c.due(t0) && !c.due(t0 + s(59.9)) && c.due(t0 + s(60.0)));
        // A save of 1 s ending at 61 s: the next one a minute later.
        c.saved(t0 + s(61.0), s(1.0));
        assert!(!c.due(t0 + s(120.9)) && c.due(t0 + s(121.0)));
        // A save of 10 s (a large paths.csv): the next one 200 s after it.
        c.saved(t0 + s(131.0), s(10.0));
        assert!(!c.due(t0 + s(330.9)) && c.due(t0 + s(331.0)));
        // Every batch, where saving costs nothing; still 20 times a save's cost.
        let mut c = SaveClock::new(Duration::ZERO, t0);
        assert!(c.due(t0));
        c.saved(t0 + s(0.01), s(0.01));
        assert!(!c.due(t0 + s(0.2)) && c.due(t0 + s(0.21)));
    }

    /// Saves see the paths finished so far, never the run's end; one that fails stops the
    /// saving, not the run, and says why; neither changes the statistics.
    #[test]
    fn saves_see_the_finished_batches_and_a_failed_one_stops_only_the_saving() {
        let res =
            crate::scenario::Scenario { paths: 40, t_end: 1.0, dt: 0.05, ..Default::default() }
                .resolve()
                .unwrap();
        let engine = Engine::Cpu(Precision::F32);
        let opts = RunOptions {
            batch: Some(8),
            save_every: Some(Duration::ZERO),
            ..RunOptions::default()
        };
        let plain = run(
            &res,
            &engine,
            &RunOptions { batch: Some(8), ..RunOptions::default() },
            &mut |_| Ok(()),
        )
        .unwrap();
        let mut seen = Vec::new();
        let saving = run_saving(&res, &engine, &opts, &mut |_| Ok(()), &mut |p| {
            assert_eq!(p.acc.paths, p.paths_done);
            assert!(p.output().partial);
            seen.push(p.paths_done);
            Ok(())
        })
        .unwrap();
        // The first after the first batch; the others as the saves' cost allows, never
        // after the last batch.
        assert!(seen[0] == 8 && seen.windows(2).all(|w| w[0] < w[1]), "{seen:?}");
        assert!(seen.iter().all(|&n| n % 8 == 0 && n < 40), "{seen:?}");
        assert_eq!((saving.acc, saving.unsaved), (plain.acc.clone(), None));
        let mut calls = 0;
        let failing = run_saving(&res, &engine, &opts, &mut |_| Ok(()), &mut |_| {
            calls += 1;
            Err(Error::invalid("--out", "disk full".to_string(), "room"))
        })
        .unwrap();
        assert_eq!((calls, failing.paths_done, failing.partial), (1, 40, false));
        assert!(
            failing.unsaved.as_deref().is_some_and(|w| w.contains("disk full")),
            "{:?}",
            failing.unsaved
        );
        assert!(unsaved_note("disk full").contains("saving the run's progress failed (disk full)"));
        assert_eq!(failing.acc, plain.acc);
    }

    #[test]
    fn rates_print_as_in_the_summary_and_the_bar_fits_the_terminal() {
        assert_eq!(format_rate(38_547_645.458_6), "3.85e7 path-steps/s");
        for cols in [80u16, 60] {
            let term = indicatif::InMemoryTerm::new(3, cols);
            let bar = indicatif::ProgressBar::with_draw_target(
                Some(10_000_000),
                indicatif::ProgressDrawTarget::term_like(Box::new(term.clone())),
            );
            bar.set_style(progress_style(true));
            bar.set_message("123456 paths,");
            bar.set_position(4_321_000);
            bar.tick();
            let screen = term.contents();
            let line = screen.lines().next().unwrap_or("");
            assert!(line.contains("path-steps/s") && line.contains("123456 paths"), "{screen:?}");
            assert!(
                line.chars().count() <= cols as usize,
                "{} columns on a {cols}-column terminal: {line}",
                line.chars().count()
            );
        }
    }
}
