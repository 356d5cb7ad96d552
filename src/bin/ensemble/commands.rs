//! The subcommands: each parses nothing and computes nothing itself; it turns its
//! arguments into library calls and prints what they return.

use crate::args::*;
use anyhow::{Context, Result};
use clap::Parser;
use formation_ensemble::error::{counted, show_num};
use formation_ensemble::job::{earlier_run, run_ensemble, step_size_check, Earlier};
use formation_ensemble::report::{self, summary_text, DtCheck, Summary};
use formation_ensemble::rundir::{self, RunDir};
use formation_ensemble::runner::{Engine, RunOptions};
use formation_ensemble::scenario::{Resolved, Scenario};
use formation_ensemble::shard::{ShardOutcome, ShardSpec};
use formation_ensemble::stats::Accumulator;
use formation_ensemble::{figures, Error};
use std::io::IsTerminal;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

/// Set when stdout failed other than by its reader going away: the command still
/// writes its files, but the results it printed are incomplete, so it exits 1.
static STDOUT_FAILED: AtomicBool = AtomicBool::new(false);

/// Writes results to stdout; a reader that has gone away (`ensemble … | head`) does not
/// stop the command, which still writes its files and exits as it would (`print!` would
/// panic there). Another write error (a full disk under `> FILE`) is said on stderr once,
/// and [`stdout_lost`] makes the command fail at its end.
fn write_out(args: std::fmt::Arguments) {
    use std::io::Write;
    if let Err(e) = std::io::stdout().write_fmt(args) {
        stdout_error(e);
    }
}

fn stdout_error(e: std::io::Error) {
    if e.kind() != std::io::ErrorKind::BrokenPipe && !STDOUT_FAILED.swap(true, Ordering::Relaxed) {
        errln!("error: cannot write to stdout: {e}");
    }
}

/// Flushes stdout and says whether any of the command's results failed to reach it
/// (a reader that went away is not a failure).
pub fn stdout_lost() -> bool {
    use std::io::Write;
    if let Err(e) = std::io::stdout().flush() {
        stdout_error(e);
    }
    STDOUT_FAILED.load(Ordering::Relaxed)
}

/// `print!` through [`write_out`].
macro_rules! out {
    ($($t:tt)*) => { write_out(format_args!($($t)*)) };
}

/// `println!` through [`write_out`].
macro_rules! outln {
    ($($t:tt)*) => { write_out(format_args!("{}\n", format_args!($($t)*))) };
}

/// How long after the first signal another one counts as the same stop: GNU `timeout`
/// signals the process and then its process group, so one stop arrives twice within
/// microseconds (and was taken for a second, at-once stop that lost the finished batches).
const SAME_STOP: std::time::Duration = std::time::Duration::from_millis(500);

/// The one handler of Ctrl-C, SIGTERM and SIGHUP (what a Slurm time limit, `scancel`,
/// `timeout` and a closed terminal send): the first sets the returned flag, which every
/// run polls between batches; a second, [`SAME_STOP`] or more later, ends the process at
/// once (exit status 130).
fn stop_on_signal() -> Arc<AtomicBool> {
    static STOP: OnceLock<Arc<AtomicBool>> = OnceLock::new();
    STOP.get_or_init(|| {
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let mut first: Option<std::time::Instant> = None;
        let _ = ctrlc::set_handler(move || match first {
            None => {
                first = Some(std::time::Instant::now());
                s.store(true, Ordering::Relaxed);
            }
            Some(t) if t.elapsed() < SAME_STOP => {}
            Some(_) => {
                errln!("\nerror: interrupted again: stopped at once, without writing what had finished");
                std::process::exit(130);
            }
        });
        stop
    })
    .clone()
}

/// The engine the flags ask for; the fallback notice is printed unless `quiet`.
fn choose_engine(e: &EngineArgs, quiet: bool) -> Result<Engine> {
    e.check()?;
    Ok(Engine::choose(e.backend, e.adapter.as_deref(), e.precision(), &mut |m| {
        if !quiet {
            errln!("{m}");
        }
    })?)
}

/// Run options with the stop on a signal ([`stop_on_signal`]) and, on a terminal and
/// unless `quiet`, a progress bar.
fn run_options(e: &EngineArgs, quiet: bool) -> RunOptions {
    RunOptions {
        batch: e.batch,
        stop: Some(stop_on_signal()),
        progress_bar: !quiet && std::io::stderr().is_terminal(),
        ..RunOptions::default()
    }
}

/// The flags' scenario resolved, with a notice (unless `quiet`) where its horizon is not
/// a whole number of steps or its step too long for the targets to be stable.
fn resolve(scenario: &ScenarioArgs, quiet: bool) -> Result<Resolved> {
    resolve_told(&scenario.scenario()?, quiet)
}

/// `asked` resolved, with [`resolve`]'s notice.
fn resolve_told(asked: &Scenario, quiet: bool) -> Result<Resolved> {
    let res = asked.resolve()?;
    tell(res.horizon_note(asked.t_end), quiet);
    tell(res.step_note(), quiet);
    tell(res.coincident_targets_note(), quiet);
    tell(res.coincident_start_note(), quiet);
    Ok(res)
}

/// Prints a notice on stderr, if there is one, unless `quiet`.
fn tell(note: Option<String>, quiet: bool) {
    if let (Some(note), false) = (note, quiet) {
        errln!("{note}");
    }
}

/// `ensemble [run]`.
pub fn run(args: &RunArgs) -> Result<()> {
    // The figure options are checked before the run, not after it.
    args.figure.check_used(args.plot, "--plot")?;
    let figure = args.figure.options()?;
    args.engine.check()?;
    let res = resolve(&args.scenario, args.quiet)?;
    if args.dump_scenario {
        out!("{}", res.scenario.to_toml());
        return Ok(());
    }
    // The noise-free system from one a(0): the three integrators and their
    // near-collisions. (From random a(0) it runs as an ensemble like any other, and so
    // it does where files or a step-size check are asked for, which the report has not:
    // --out, --shard and --dt-check.)
    let report_only = args.out.is_none() && args.shard.is_none() && !args.dt_check;
    if let (true, true, formation_ensemble::model::InitialCondition::Fixed(a0)) =
        (report_only, res.system.cooling.is_deterministic(), &res.init)
    {
        let b = formation_ensemble::cpu::reference::DeterministicBaselines::run(&res, a0);
        out!("{}", report::deterministic_text(&res, &report::baseline(&b)));
        return Ok(());
    }
    args.engine.check_fits(&res)?;
    tell(args.engine.precision_note(&res), args.quiet);
    let quiet = args.quiet;
    // The stop on a signal is in place before anything is written or run.
    let opts =
        RunOptions { save_every: Some(args.save.every()), ..run_options(&args.engine, quiet) };
    let dir = args.out.as_deref().map(|d| RunDir::create(d, "--out")).transpose()?;
    if let Some(d) = &dir {
        d.check_holds_none(formation_ensemble::sweep::csv::SWEEP_FILES)?;
        d.check_owned()?;
        if !args.resume {
            formation_ensemble::job::check_replaces(&res, d, "--out", args.overwrite)?;
        }
    }
    let engine = choose_engine(&args.engine, quiet)?;
    if let Some(spec) = args.shard {
        if spec.range(res.scenario.paths).1 == 0 && !quiet {
            errln!(
                "note: shard {spec} holds no paths ({} paths split {} ways); it writes an empty shard, which the merge accepts",
                res.scenario.paths,
                spec.count
            );
        }
        return shard(
            &res,
            &engine,
            spec,
            dir.as_ref().expect("clap requires --out with --shard"),
            &opts,
            args.save_paths,
            quiet,
        );
    }
    let earlier = match &dir {
        Some(d) if args.resume => earlier_run(&res, d, &engine, args.save_paths)?,
        Some(d) => {
            tell(formation_ensemble::job::replaced_interrupted_note(&res, d), quiet);
            Earlier::Nothing
        }
        None => Earlier::Nothing,
    };
    let from = match earlier {
        Earlier::Complete(s) => {
            return keep_complete(
                args,
                &figure,
                &res,
                &engine,
                &opts,
                dir.as_ref().expect("--resume requires --out"),
                *s,
            )
        }
        Earlier::Partial(c) => Some(*c),
        Earlier::Nothing => None,
    };
    if !quiet {
        match &from {
            Some(c) => errln!(
                "resuming: {} of {} had finished{}; running the other {} × {} on {}",
                c.paths_done,
                counted(res.scenario.paths, "path"),
                if c.paths_requested == res.scenario.paths {
                    String::new()
                } else {
                    format!(
                        " (in a run of {}, --paths {} here)",
                        counted(c.paths_requested, "path"),
                        res.scenario.paths
                    )
                },
                counted(res.scenario.paths - c.paths_done, "path"),
                counted(res.grid.steps, "step"),
                engine.describe()
            ),
            None => {
                errln!(
                    "running {} × {} on {}",
                    counted(res.scenario.paths, "path"),
                    counted(res.grid.steps, "step"),
                    engine.describe()
                )
            }
        }
    }
    if let Some(d) = &dir {
        // The run's files go into place together, in finish_run: a run that cannot write
        // them all (a full disk) leaves --out as it was.
        d.stage_writes();
    }
    let mut ens = match run_ensemble(
        &res,
        &engine,
        &opts,
        dir.as_ref(),
        args.save_paths,
        from.as_ref(),
    ) {
        Err(Error::Interrupted) if from.is_some() => {
            anyhow::bail!("interrupted before any further batch of paths finished: the run in --out is as it was (resume it again)")
        }
        Err(Error::Interrupted) => {
            anyhow::bail!("interrupted before any batch of paths finished: nothing was written")
        }
        r => r?,
    };
    out!("{}", summary_text(&ens.summary));
    tell(ens.output.unsaved.as_deref().map(formation_ensemble::runner::unsaved_note), quiet);
    let partial = ens.output.partial;
    let mut check_stopped = false;
    if args.dt_check && !partial {
        if let Some(dir) = &dir {
            // Saved before the check, which takes as long as the run again: a process
            // killed in it keeps the finished run (--resume --dt-check adds the check).
            if let Err(e) = dir.save_progress(|| ens.write(&res, dir)) {
                tell(
                    Some(format!("note: the finished run could not be saved before the step-size check ({e}); it is written after it")),
                    quiet,
                );
            }
        }
        // A stop during the check keeps the finished run: it is written without the check.
        ens.summary.dt_check = dt_check_now(&res, &engine, &opts, &ens.output.acc, quiet)?;
        check_stopped = ens.summary.dt_check.is_none();
    }
    if let Some(dir) = &dir {
        ens.write(&res, dir)?;
        dir.finish_run()?;
        if !quiet {
            errln!(
                "wrote {}{}",
                dir.path().display(),
                if partial { " (partial: marked in summary.json)" } else { "" }
            );
        }
        // Drawn from the files in place; figures that cannot be written leave the run whole.
        if args.plot {
            let files = figures::plot_run(dir, &figure)?;
            if !quiet {
                errln!("drew {} figure files", files.len());
            }
        }
    }
    if check_stopped {
        anyhow::bail!(
            "interrupted during the step-size check: {}",
            if dir.is_some() {
                "the run is written without it (--resume --dt-check adds it)"
            } else {
                "the run's summary above is whole"
            }
        );
    }
    if partial {
        anyhow::bail!(
            "interrupted: {} of {} paths finished; the summary covers those only{}",
            ens.output.paths_done,
            res.scenario.paths,
            if dir.is_some() { " (--resume continues it)" } else { "" }
        );
    }
    Ok(())
}

/// The step-size check of a finished run whose statistics are `at_dt`, printed; None
/// when a stop request ended it.
fn dt_check_now(
    res: &Resolved,
    engine: &Engine,
    opts: &RunOptions,
    at_dt: &Accumulator,
    quiet: bool,
) -> Result<Option<DtCheck>> {
    if !quiet {
        errln!("step-size check: rerunning at dt = {}", show_num(res.grid.dt / 2.0));
    }
    match step_size_check(res, engine, opts, at_dt) {
        Err(Error::Interrupted) => Ok(None),
        r => {
            let check = r?;
            out!("{}", report::dt_check_text(&check));
            Ok(Some(check))
        }
    }
}

/// `run --resume` where --out already holds the complete run: its summary again, the
/// step-size check added if asked for and missing, its figures drawn with --plot.
fn keep_complete(
    args: &RunArgs,
    figure: &formation_ensemble::plot::FigureOptions,
    res: &Resolved,
    engine: &Engine,
    opts: &RunOptions,
    dir: &RunDir,
    mut s: Summary,
) -> Result<()> {
    if !args.quiet {
        errln!(
            "note: {} already holds this run, complete ({}); no path runs again",
            dir.path().display(),
            counted(s.run.paths_completed, "path")
        );
    }
    out!("{}", summary_text(&s));
    if let Some(check) = &s.dt_check {
        out!("{}", report::dt_check_text(check));
    } else if args.dt_check {
        let Some(check) = dt_check_now(res, engine, opts, &dir.read_stats()?, args.quiet)? else {
            anyhow::bail!("interrupted during the step-size check");
        };
        s.dt_check = Some(check);
        dir.write_summary(&s)?;
    }
    if args.plot {
        // plot_run adds its figures to the manifest.
        let files = figures::plot_run(dir, figure)?;
        if !args.quiet {
            errln!("drew {} figure files", files.len());
        }
    }
    // Keeps every file of the run and adds what was written now (the summary's check).
    dir.add_to_manifest(&[])?;
    Ok(())
}

fn shard(
    res: &Resolved,
    engine: &Engine,
    spec: ShardSpec,
    dir: &RunDir,
    opts: &RunOptions,
    save_paths: bool,
    quiet: bool,
) -> Result<()> {
    match formation_ensemble::shard::run_shard(res, engine, spec, dir, opts, save_paths, &mut |n| tell(Some(n), quiet)) {
        Ok(ShardOutcome::AlreadyDone) => {
            outln!("shard {spec} is already done: {}", dir.file(formation_ensemble::shard::SHARD_FILE).display())
        }
        Ok(ShardOutcome::Written(s)) => outln!(
            "shard {spec}: paths {}..{} done in {:.2} s: {}",
            s.shard.first_path,
            s.shard.first_path as u64 + s.shard.paths as u64,
            s.wall_s,
            dir.file(formation_ensemble::shard::SHARD_FILE).display()
        ),
        Ok(ShardOutcome::Stopped(s)) => anyhow::bail!(
            "interrupted: shard {spec} kept the {} of its {} paths that finished in {}; rerun the task to run the others",
            s.paths_done.unwrap_or(0),
            s.shard.paths,
            dir.file(formation_ensemble::shard::SHARD_FILE).display()
        ),
        Err(Error::Interrupted) => {
            anyhow::bail!("interrupted: no further batch of shard {spec} had finished, so nothing was written (rerun the task)")
        }
        Err(e) => return Err(e.into()),
    }
    Ok(())
}

/// `ensemble adapters`.
#[cfg(feature = "gpu")]
pub fn adapters() -> Result<()> {
    use formation_ensemble::gpu::context::{describe_adapter, list_adapters, NO_ADAPTER_HELP};
    let list = list_adapters();
    if list.is_empty() {
        outln!("no adapters: {NO_ADAPTER_HELP}");
    }
    for a in list {
        outln!("{}", describe_adapter(&a));
    }
    Ok(())
}

/// `ensemble adapters` in a build without the `gpu` feature.
#[cfg(not(feature = "gpu"))]
pub fn adapters() -> Result<()> {
    outln!("no adapters: {}", formation_ensemble::runner::NO_GPU_BUILD);
    Ok(())
}

/// The figure files drawn, one per line on stdout (what `plot`, `figure`, `sweep` and
/// `merge` print).
fn print_files(files: &[std::path::PathBuf]) {
    for f in files {
        outln!("{}", f.display());
    }
}

/// The files of a sweep's plot, or (unless `quiet`) why there is none.
fn print_sweep_plot(files: &[std::path::PathBuf], quiet: bool) {
    if files.is_empty() && !quiet {
        errln!("note: no sweep plot: the sweep varies no parameter (one cell), so there is nothing to plot it against");
    }
    print_files(files);
}

/// `ensemble plot DIR`.
pub fn plot(args: &PlotArgs) -> Result<()> {
    use formation_ensemble::sweep::{read_meta, SWEEP_FILE, SWEEP_META};
    // A sweep's plot is drawn without the directory's lock, so a running sweep can be
    // looked at (its sweep.csv and plot files are each replaced whole, and it keeps no
    // manifest); a run's figures are added to its manifest under the lock.
    let dir = RunDir::open(&args.dir, "plot DIR")?;
    let opts = args.figure.options()?;
    let (run, sweep) = (dir.file(rundir::SUMMARY_FILE).exists(), dir.file(SWEEP_META).exists());
    if !run && !sweep {
        if dir.file(formation_ensemble::shard::SHARD_FILE).exists() {
            return Err(bad(
                "plot DIR",
                format!("{} holds one shard of an ensemble (shard.json), which has no figures of its own", dir.path().display()),
                "the directory `ensemble merge` wrote from all the shards (or `merge --plot`)",
            ));
        }
        if dir.is_being_written() {
            return Err(bad(
                "plot DIR",
                format!("{} is being written by another ensemble process, which has saved nothing there yet", dir.path().display()),
                "the directory once the run has saved its progress (--save-every, default 60 s) or finished",
            ));
        }
        return Err(bad(
            "plot DIR",
            format!(
                "{} holds neither a run ({}) nor a sweep ({SWEEP_META})",
                dir.path().display(),
                rundir::SUMMARY_FILE
            ),
            "the --out directory of a run, a merge or a sweep",
        ));
    }
    dir.check_writable()?;
    if !run {
        // A sweep, finished or not (the rows it has so far); its files are sweep.csv's.
        if !dir.file(SWEEP_FILE).exists() {
            return Err(bad(
                "plot DIR",
                format!(
                    "the sweep in {} has no finished cell yet (no {SWEEP_FILE})",
                    dir.path().display()
                ),
                "a sweep with at least one finished cell",
            ));
        }
        let grid = read_meta(dir.path(), "plot DIR")?.grid()?;
        print_sweep_plot(
            &figures::plot_sweep(dir.path(), &grid, args.plot_eps, &opts)?,
            args.quiet,
        );
        return Ok(());
    }
    if args.plot_eps.is_some() {
        return Err(bad(
            "--plot-eps",
            format!("given for the run directory {}", dir.path().display()),
            "only with a sweep directory",
        ));
    }
    let dir = RunDir::open_to_add(&args.dir, "plot DIR")?;
    let files = figures::plot_run(&dir, &opts)?;
    print_files(&files);
    Ok(())
}

/// `ensemble figure NAME`.
pub fn figure(args: &FigureArgs) -> Result<()> {
    let opts = args.figure.options()?;
    let mut scenario = Scenario::preset(&args.name)
        .map_err(|_| bad("figure NAME", format!("'{}'", args.name), "paper-star, paper-circle"))?;
    scenario.paths = args.paths;
    scenario.dt = args.dt;
    scenario.scheme = args.scheme;
    scenario.seed = args.seed;
    scenario.checkpoints = 500;
    let res = resolve_told(&scenario, args.quiet)?;
    args.engine.check()?;
    args.engine.check_fits(&res)?;
    tell(args.engine.precision_note(&res), args.quiet);
    // The stop on a signal is in place before anything is written or run.
    let run = run_options(&args.engine, args.quiet);
    let out = RunDir::create(&args.out, "--out")?;
    let engine = choose_engine(&args.engine, args.quiet)?;
    if !args.quiet {
        errln!(
            "figure {}: {} × {} on {}",
            args.name,
            counted(res.scenario.paths, "path"),
            counted(res.grid.steps, "step"),
            engine.describe()
        );
    }
    // Stopped before or after its first batch, the figure (of every path) is not drawn.
    let ens = match run_ensemble(&res, &engine, &run, None, false, None) {
        Err(Error::Interrupted) => None,
        r => Some(r?),
    };
    let Some(ens) = ens.filter(|e| !e.output.partial) else {
        anyhow::bail!("interrupted: the figure was not drawn");
    };
    let (sample, deterministic) = (
        ens.sample_phi.as_slice(),
        &ens.baselines.as_ref().expect("the paper's presets share INIT1").rk4.phi,
    );
    let curves = figures::PaperCurves { sample_path: sample, deterministic };
    print_files(&figures::paper_figure(
        &res,
        &ens.summary,
        &ens.output.acc,
        &curves,
        out.path(),
        &args.name,
        &opts,
    )?);
    Ok(())
}

/// `ensemble sweep`: the base scenario and every cell resolved (a bad cell is refused
/// before anything runs).
fn sweep_setup(
    args: &SweepArgs,
) -> Result<(Scenario, formation_ensemble::sweep::Grid, Vec<Resolved>)> {
    use formation_ensemble::sweep::{parse_values, Grid, Param};
    let mut base = args.source.base()?;
    if let Some(v) = args.paths {
        base.paths = v;
    }
    if let Some(v) = args.seed {
        base.seed = v;
    }
    if let Some(v) = &args.eps {
        base.eps = v.clone();
    }
    if let Some(v) = args.checkpoints {
        base.checkpoints = v;
    }
    if let Some(v) = &args.init {
        base.init = v.clone();
    }
    if let Some(v) = &args.targets {
        base.targets = v.clone();
    }
    if let Some(v) = args.graph_seed {
        base.graph_seed = Some(v);
    }
    if args.recentre {
        base.recentre = true;
    }
    let mut grid = Grid { horizon_c2: args.horizon_c2, ..Grid::default() };
    for (p, v) in [
        (Param::Graph, &args.graph),
        (Param::Agents, &args.agents),
        (Param::Dim, &args.dim),
        (Param::Schedule, &args.schedule),
        (Param::C1, &args.c1),
        (Param::C2, &args.c2),
        (Param::InitSpread, &args.init_spread),
        (Param::Dt, &args.dt),
        (Param::Scheme, &args.scheme),
        (Param::TEnd, &args.t_end),
    ] {
        if let Some(text) = v {
            grid.set(p, parse_values(p, text)?);
        }
    }
    let cells = grid.resolve_cells(&base)?;
    // The plot's options before any cell runs, not after the last.
    figures::check_plot_eps(args.plot_eps, &base.eps)?;
    args.figure.options()?;
    Ok((base, grid, cells))
}

/// An estimated wall time in words: "under a second", "about 40 s", "about 12 min",
/// "about 3.5 h".
fn about(secs: f64) -> String {
    if secs < 0.5 {
        "under a second".into()
    } else {
        format!("about {}", duration(secs))
    }
}

/// A count in digits below a million, else in exponent form: "40", "1.000e10".
fn show_count(n: u64) -> String {
    if n < 1_000_000 {
        n.to_string()
    } else {
        format!("{:.3e}", n as f64)
    }
}

fn duration(secs: f64) -> String {
    if secs < 120.0 {
        format!("{secs:.0} s")
    } else if secs < 7200.0 {
        format!("{:.0} min", secs / 60.0)
    } else {
        format!("{:.1} h", secs / 3600.0)
    }
}

/// A sweep's notices before it runs (unless `quiet`), as [`resolve_told`]'s for one
/// scenario: horizons between two steps, steps too long, targets on one point (only a
/// targets file can do that, and it is every cell's, so the first cell tells), agents of
/// an edge at one point in a(0) (the first cell whose graph has such an edge tells).
fn tell_sweep_notes(
    base: &Scenario,
    grid: &formation_ensemble::sweep::Grid,
    cells: &[Resolved],
    quiet: bool,
) -> Result<()> {
    tell(grid.horizon_note(base, cells)?, quiet);
    tell(grid.step_note(cells), quiet);
    tell(cells.first().and_then(|c| c.coincident_targets_note()), quiet);
    tell(cells.iter().find_map(|c| c.coincident_start_note()), quiet);
    Ok(())
}

/// `ensemble sweep`.
pub fn sweep(args: &SweepArgs) -> Result<()> {
    use formation_ensemble::sweep::{estimate_cost, load_finished, run_sweep, SweepOptions};
    let (base, grid, cells) = sweep_setup(args)?;
    tell_sweep_notes(&base, &grid, &cells, args.quiet)?;
    if args.max_cells == Some(0) {
        return Err(bad(
            "--max-cells",
            "0".into(),
            "an integer ≥ 1 (leave it out to run every cell)",
        ));
    }
    args.engine.check()?;
    for res in &cells {
        args.engine.check_fits(res)?;
    }
    tell(cells.iter().find_map(|c| args.engine.precision_note(c)), args.quiet);
    let quiet = args.quiet;
    // The stop on a signal is in place before anything is written or run.
    let opts =
        RunOptions { save_every: Some(args.save.every()), ..run_options(&args.engine, quiet) };
    let dir = RunDir::create(&args.out, "sweep --out")?;
    dir.check_names_are_files(&formation_ensemble::sweep::csv::SWEEP_OUTPUTS)?;
    dir.check_holds_none(rundir::RUN_FILES)?;
    // A torn or foreign sweep.csv is refused before the pilot run.
    let finished = load_finished(
        &dir,
        args.resume,
        &formation_ensemble::sweep::SweepMeta::new(&base, &grid, &cells, args.shard),
    )?;
    let engine = choose_engine(&args.engine, quiet)?;
    let cost = match estimate_cost(&cells, &engine, args.dt_check, opts.stop.clone()) {
        Err(Error::Interrupted) => anyhow::bail!("interrupted during the sweep's cost estimate, before any cell ran: nothing was written"),
        r => r?,
    };
    if !quiet {
        errln!(
            "sweep: {}, {} path-steps, {} on {} ({:.2e} path-steps/s measured)",
            counted(cells.len() as u64, "cell"),
            show_count(cost.path_steps),
            about(cost.seconds()),
            engine.describe(),
            cost.rate
        );
    }
    let bar =
        opts.progress_bar.then(|| formation_ensemble::runner::progress_bar(cost.path_steps, false));
    let mut on_cell = |k: usize, s: &Scenario, acc: &Accumulator, check: Option<&DtCheck>| {
        if !quiet {
            let summary: Vec<String> = (0..acc.eps.len())
                .map(|e| format!("P(Φ<{}) = {:.3}", acc.eps[e], acc.convergence(e).1))
                .collect();
            let verdict = match check {
                Some(c) if c.stable => "; dt/2 did not move it",
                Some(_) => "; dt/2 MOVED it",
                None => "",
            };
            let line = format!(
                "cell {k}: graph {} c1 {} c2 {} dt {} ({}) T {}: {}{verdict}",
                s.graph,
                s.c1,
                s.c2,
                s.dt,
                s.scheme,
                formation_ensemble::error::show_rounded(s.t_end),
                summary.join(", ")
            );
            match &bar {
                Some(b) => b.println(line),
                None => errln!("{line}"),
            }
        }
    };
    let report = run_sweep(
        &base,
        &grid,
        &cells,
        &engine,
        &dir,
        SweepOptions {
            finished,
            max_cells: args.max_cells,
            run: RunOptions { bar: bar.clone(), progress_bar: false, ..opts },
            on_cell: &mut on_cell,
            shard: args.shard,
            dt_check: args.dt_check,
            cells_per_dispatch: args.cells_per_dispatch.map_or_else(
                || {
                    formation_ensemble::sweep::auto_cells_per_dispatch(
                        &engine,
                        cells.first().map_or(1, |c| c.scenario.paths),
                    )
                },
                |n| n as usize,
            ),
            save_paths: args.save_paths,
            resume: args.resume,
            notice: &mut |line| match (&bar, quiet) {
                (_, true) => {}
                (Some(b), _) => b.println(line),
                (None, _) => errln!("{line}"),
            },
        },
    )?;
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    for (k, done, paths) in report.kept.iter().filter(|_| !quiet) {
        if done == paths {
            errln!("cell {k}: its step-size check was stopped; its {paths} paths are kept for --resume");
        } else {
            errln!("cell {k}: stopped after {done} of its {paths} paths, kept for --resume");
        }
    }
    let groups = if report.groups < report.ran {
        format!(" (in {} sharing a dispatch)", counted(report.groups as u64, "group"))
    } else {
        String::new()
    };
    let csv = dir.file(formation_ensemble::sweep::SWEEP_FILE);
    // A sweep stopped before its first cell has no sweep.csv to name.
    let written = csv.exists();
    outln!(
        "sweep: {}, {} run now{groups}, {} already done{}; {}",
        counted(report.cells as u64, "cell"),
        report.ran,
        report.skipped,
        if report.partial { " (stopped early: --resume continues)" } else { "" },
        if written {
            csv.display().to_string()
        } else {
            "no cell finished yet, so no sweep.csv".into()
        }
    );
    if args.save_paths && written {
        outln!(
            "{} (each finished cell's paths, K = 0..{})",
            dir.file(formation_ensemble::sweep::CELL_PATHS_PATTERN).display(),
            report.cells - 1
        );
    }
    // Cells of the file computed on other backends (a --resume elsewhere), said once.
    if report.backends.len() > 1 && !args.quiet {
        errln!("note: {}", mixed_cells_note(&report.backends));
    }
    if !report.partial && args.shard.is_none() {
        print_sweep_plot(
            &figures::plot_sweep(dir.path(), &grid, args.plot_eps, &args.figure.options()?)?,
            args.quiet,
        );
    }
    // Stopped by a signal, not by --max-cells: a failure, as for a run (a Slurm task
    // stopped by its time limit must not let the merge job start).
    if report.partial && stop_on_signal().load(Ordering::Relaxed) {
        anyhow::bail!(
            "interrupted: the sweep stopped before its grid was done (--resume continues it)"
        );
    }
    Ok(())
}

/// The note on a sweep whose cells ran on backends of different arithmetic.
fn mixed_cells_note(backends: &[String]) -> String {
    format!(
        "the cells of this sweep ran on backends of different arithmetic ({}; per row in the backend column of sweep.csv): cells agree with a sweep on one of them in distribution, not bit for bit",
        backends.join(", ")
    )
}

/// `ensemble merge OUT SHARD…`.
pub fn merge(args: &MergeArgs) -> Result<()> {
    use formation_ensemble::sweep::{read_meta, SWEEP_FILE, SWEEP_META};
    let quiet = args.quiet;
    let (out, shards) = args.out_and_shards()?;
    let out = out.as_path();
    let figure = args.figure.options()?;
    if shards.iter().all(|d| d.join(SWEEP_META).exists()) {
        // Checked before anything is merged; merge_sweep checks that every shard has
        // the first's grid, and so its thresholds.
        figures::check_plot_eps(args.plot_eps, &read_meta(&shards[0], "merge SHARD")?.base.eps)?;
        let merged =
            formation_ensemble::sweep::merge_sweep(out, "merge OUT", shards, args.no_paths)?;
        if merged.backends.len() > 1 && !quiet {
            errln!("note: {}", mixed_cells_note(&merged.backends));
        }
        outln!("merged {} sweep shards into {}", shards.len(), out.join(SWEEP_FILE).display());
        if merged.cell_paths {
            outln!(
                "{} (each cell's paths)",
                out.join(formation_ensemble::sweep::CELL_PATHS_PATTERN).display()
            );
        }
        print_sweep_plot(&figures::plot_sweep(out, &merged.grid, args.plot_eps, &figure)?, quiet);
        return Ok(());
    }
    if args.plot_eps.is_some() {
        return Err(bad(
            "--plot-eps",
            "given for the shards of an ensemble".into(),
            "only when merging the shards of a sweep",
        ));
    }
    args.figure.check_used(args.plot, "--plot")?;
    // A bar for the join of the shards' paths.csv, which can be gigabytes.
    let bar = !quiet && std::io::stderr().is_terminal();
    let merged = formation_ensemble::shard::merge_into(
        out,
        "merge OUT",
        shards,
        args.no_paths,
        args.overwrite,
        bar,
    )?;
    out!("{}", summary_text(&merged.summary));
    if !quiet {
        if !merged.one_arithmetic {
            errln!(
                "note: the shards ran on backends of different arithmetic ({}): the merge agrees with one run of all paths in distribution, not bit for bit",
                merged.summary.backend.description
            );
        }
        errln!("merged {} into {}", counted(shards.len() as u64, "shard"), out.display());
    }
    if args.plot {
        let dir = RunDir::open_to_add(out, "merge OUT")?;
        let files = figures::plot_run(&dir, &figure)?;
        if !quiet {
            errln!("drew {} figure files", files.len());
        }
    }
    Ok(())
}
/// `ensemble verify`.
pub fn verify(args: &VerifyArgs) -> Result<()> {
    use formation_ensemble::verify::{compare, reference_records_with, VerifyOptions};
    let verify_opts =
        VerifyOptions { mode: args.mode, path_tolerance: args.tolerance, ks_alpha: args.ks_alpha };
    // Before the run, not after it.
    verify_opts.check()?;
    // The engine's own options first, as every subcommand checks them.
    args.engine.check()?;
    if args.engine.backend == formation_ensemble::runner::BackendChoice::Reference {
        // The reference against itself: the same bits on both sides, nothing checked.
        return Err(bad(
            "--backend",
            "reference with verify, which compares a backend with the reference: the reference against itself checks nothing".into(),
            "auto, gpu or cpu (verify runs the reference beside it)",
        ));
    }
    let res = resolve(&args.scenario, args.quiet)?;
    formation_ensemble::verify::check_memory(&res)?;
    args.engine.check_fits(&res)?;
    tell(args.engine.precision_note(&res), args.quiet);
    let engine = choose_engine(&args.engine, args.quiet)?;
    outln!("{}", report::scenario_line(&res.scenario));
    outln!("backend: {}", engine.describe());
    let n = res.scenario.paths as u32;
    let opts = run_options(&args.engine, args.quiet);
    // One bar over both: the engine's paths, then the reference's.
    let total = 2 * res.scenario.paths * res.grid.steps as u64;
    let bar = opts.progress_bar.then(|| formation_ensemble::runner::progress_bar(total, false));
    let mut batches = Vec::new();
    // Compared path by path: every path's checkpoints, never device-binned.
    let run = RunOptions { bar: bar.clone(), progress_bar: false, per_path_phi: true, ..opts };
    let out = formation_ensemble::runner::run(&res, &engine, &run, &mut |b| {
        batches.push(b.clone());
        Ok(())
    })?;
    if out.partial {
        anyhow::bail!("interrupted: nothing was compared");
    }
    let stop = stop_on_signal();
    let reference = reference_records_with(&res, 0, n, &|k| {
        if let Some(b) = &bar {
            b.inc(k);
        }
        !stop.load(Ordering::Relaxed)
    })
    .ok_or_else(|| anyhow::anyhow!("interrupted: nothing was compared"))?;
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    let report = compare(&res, &batches, &reference, &verify_opts);
    let words = philox_words(&engine, &res)?;
    outln!("check: {} ({})", report.mode.name(), report.reason);
    if words.0 > 0 {
        outln!("raw Philox words of the run: {} of {} bit-identical", words.0 - words.1, words.0);
    }
    // The engine's own name: verify runs on whichever backend was chosen.
    let label = format!("{} {}", engine.kind(), engine.precision().name());
    if report.compared_paths == 0 {
        outln!("relative deviation of Φ per path ({label} vs the f64 reference): none compared (no path finished without failing on both)");
    } else {
        outln!("relative deviation of Φ per path ({label} vs the f64 reference):");
        outln!("  {:>10}  {:>10}  {:>10}", "t", "max", "median");
        let step = (report.times.len() / 10).max(1);
        let last = report.times.len() - 1;
        let rows = (0..last).step_by(step).chain(std::iter::once(last));
        for k in rows {
            outln!(
                "  {:>10.2}  {:>10.3e}  {:>10.3e}",
                report.times[k],
                report.max_rel[k],
                report.median_rel[k]
            );
        }
        outln!("  minimum edge length: max relative deviation {:.3e}", report.min_edge_max_rel);
    }
    for f in &report.fractions {
        outln!(
            "  ε = {:<8} {label} {:.4} ({:.4}–{:.4})  reference {:.4} ({:.4}–{:.4}){}",
            show_num(f.eps),
            f.engine.0,
            f.engine.1 .0,
            f.engine.1 .1,
            f.reference.0,
            f.reference.1 .0,
            f.reference.1 .1,
            if f.agree { "" } else { "  DISAGREE" }
        );
    }
    if report.ks.0.is_nan() {
        // A side with no path that finished: nothing to compare.
        let (n, m) = report.ks_paths;
        outln!("  final Φ: Kolmogorov–Smirnov not computed ({n} {label} and {m} reference paths finished without failing)");
    } else {
        outln!("  final Φ: Kolmogorov–Smirnov D = {:.4}, p = {:.3}", report.ks.0, report.ks.1);
    }
    // As a run's summary ends with it, under --quiet too: a step this long may be why
    // the two disagree.
    if let Some(note) = res.step_note() {
        outln!("{note}");
    }
    let mut failures = report.failures.clone();
    if words.1 > 0 {
        failures.push(format!("{} raw Philox words differ", words.1));
    }
    if failures.is_empty() {
        outln!("agreement: PASS");
        Ok(())
    } else {
        for f in &failures {
            outln!("  FAIL: {f}");
        }
        anyhow::bail!(
            "{label} and the f64 reference disagree beyond the tolerance ({} problem(s))",
            failures.len()
        )
    }
}

/// Raw Philox words of the run on the GPU against Rust's: (checked, differing).
#[cfg(feature = "gpu")]
fn philox_words(engine: &Engine, res: &Resolved) -> Result<(usize, usize)> {
    match engine {
        Engine::Gpu(ctx) => Ok(formation_ensemble::verify::philox_check(ctx, res)?),
        _ => Ok((0, 0)),
    }
}

#[cfg(not(feature = "gpu"))]
fn philox_words(_engine: &Engine, _res: &Resolved) -> Result<(usize, usize)> {
    Ok((0, 0))
}

/// `ensemble slurm`.
pub fn slurm(args: &SlurmArgs) -> Result<()> {
    use formation_ensemble::shard::{write_slurm, SlurmJob, SlurmOptions};
    if args.shards == 0 {
        return Err(bad("--shards", "0".into(), "an integer ≥ 1"));
    }
    // Options that ask for nothing (no GPUs: leave the option out; no partition), which
    // sbatch would question, if at all, only when the job is submitted.
    if args.gpus_per_task == Some(0) {
        return Err(bad(
            "--gpus-per-task",
            "0".into(),
            "an integer ≥ 1 (leave it out for tasks without GPUs)",
        ));
    }
    if args.partition.as_deref().is_some_and(|p| p.trim().is_empty()) {
        return Err(bad(
            "--partition",
            "an empty name".into(),
            "a partition's name (leave it out for the cluster's default)",
        ));
    }
    let exe = std::env::current_exe().context("cannot locate the ensemble binary")?;
    let engine = &args.engine;
    let opts = SlurmOptions {
        partition: args.partition.clone(),
        gpus_per_task: args.gpus_per_task,
        time: args.time.clone(),
        backend: engine.backend.name().to_string(),
    };
    let (array, merge_job) = match &args.job {
        None => {
            args.figure.check_used(args.plot, "--plot")?;
            args.figure.options()?;
            engine.check()?;
            let res = resolve(&args.scenario, args.quiet)?;
            engine.check_fits(&res)?;
            tell(engine.precision_note(&res), args.quiet);
            // As a sweep has at most one shard per cell: a task without paths would only
            // wait in the queue.
            if args.shards as u64 > res.scenario.paths {
                return Err(bad(
                    "--shards",
                    format!("{} for {}", args.shards, counted(res.scenario.paths, "path")),
                    "at most one shard per path",
                ));
            }
            formation_ensemble::shard::check_slurm_shards(
                &args.out,
                args.shards,
                "scenario",
                &res.hash_hex(),
                |p| {
                    let s = formation_ensemble::shard::read_shard(p).ok()?;
                    let differ = formation_ensemble::shard::shard_differences(&s, &res);
                    Some((s.scenario_hash, s.shard.spec, differ))
                },
            )?;
            let mut merge = Vec::new();
            if args.plot {
                merge.push("--plot".to_string());
                merge.extend(figure_args(&args.figure));
            }
            let mut task = engine_task_args(engine).concat();
            if args.save_paths {
                task.push("--save-paths".into());
            }
            task.extend(args.save.task_args().unwrap_or_default());
            write_slurm(
                &args.out,
                &SlurmJob::Run { scenario: &res.scenario, task: &task, merge: &merge },
                args.shards,
                &exe,
                &opts,
            )?
        }
        Some(SlurmJobArgs::Sweep { args: tokens }) => {
            if args.plot || args.figure != FigureFlags::default() {
                return Err(bad(
                    "slurm sweep",
                    "--plot or figure options given before `sweep`".into(),
                    "the plot's options (--plot-eps, --format, --width, --height) after `sweep`; a sweep's merge always draws its plot",
                ));
            }
            // The scenario of a sweep comes from the sweep's options; run options given
            // before `sweep` would be silently unused.
            if args.scenario != ScenarioArgs::default() {
                return Err(bad(
                    "slurm sweep",
                    "run options (e.g. --paths, --graph) given before `sweep`".into(),
                    "the sweep's options after `sweep`, e.g. `slurm --shards 4 --out DIR sweep --preset paper-star --c2 1e-4..1e-1:log:13`",
                ));
            }
            let mut tokens = sweep_task_args(tokens)?;
            // The engine options and --save-paths given before `sweep` go to the sweep's
            // tasks.
            let mut before = engine_task_args(engine);
            if args.save_paths {
                before.push(vec!["--save-paths".into()]);
            }
            before.extend(args.save.task_args());
            for flag in before {
                if tokens.iter().any(|t| t.split('=').next() == Some(flag[0].as_str())) {
                    return Err(bad(
                        "slurm sweep",
                        format!("{} given both before and after `sweep`", flag[0]),
                        "--adapter, --precision, --batch, --threads, --save-paths and --save-every once, before or after `sweep`",
                    ));
                }
                tokens.extend(flag);
            }
            let mut check = vec!["ensemble sweep".to_string()];
            check.extend(tokens.iter().cloned());
            check.extend(["--out".to_string(), args.out.join("shard-0").display().to_string()]);
            let cli =
                SweepCli::try_parse_from(with_negative_values_joined(&check)).map_err(|e| {
                    bad(
                        "slurm sweep",
                        e.to_string().trim().to_string(),
                        "the options of `ensemble sweep`",
                    )
                })?;
            // The tasks' backend is the one before `sweep`.
            let tasks_engine = EngineArgs { backend: engine.backend, ..cli.args.engine.clone() };
            tasks_engine.check()?;
            let (base, grid, cells) = sweep_setup(&cli.args)?;
            for res in &cells {
                tasks_engine.check_fits(res)?;
            }
            tell_sweep_notes(&base, &grid, &cells, args.quiet)?;
            tell(cells.iter().find_map(|c| tasks_engine.precision_note(c)), args.quiet);
            if args.shards as usize > grid.len() {
                return Err(bad(
                    "--shards",
                    format!(
                        "{} for a sweep of {}",
                        args.shards,
                        counted(grid.len() as u64, "cell")
                    ),
                    "at most one shard per cell",
                ));
            }
            // Described once (every cell's hash); each shard's own is the same but its shard.
            let here = formation_ensemble::sweep::SweepMeta::new(&base, &grid, &cells, None);
            formation_ensemble::shard::check_slurm_shards(
                &args.out,
                args.shards,
                "sweep",
                &here.grid_hash,
                |p| {
                    let m = formation_ensemble::sweep::read_meta(p, "slurm --out").ok()?;
                    let differ = m.differences(&formation_ensemble::sweep::SweepMeta {
                        shard: m.shard,
                        ..here.clone()
                    });
                    Some((m.grid_hash.clone(), m.shard_spec(), differ))
                },
            )?;
            // The merge job draws the plot the sweep asks for.
            let merge = merge_figure_args(&cli.args);
            write_slurm(
                &args.out,
                &SlurmJob::Sweep { task: &tokens, merge: &merge },
                args.shards,
                &exe,
                &opts,
            )?
        }
    };
    outln!("wrote {} and {}", array.display(), merge_job.display());
    if !args.submit {
        let word =
            |p: &std::path::Path| formation_ensemble::shard::sh_word(&p.display().to_string());
        outln!(
            "submit with: id=$(sbatch --parsable {}) && sbatch --dependency=afterok:$id {}",
            word(&array),
            word(&merge_job)
        );
        return Ok(());
    }
    let (id, mid) = formation_ensemble::shard::submit_slurm(&array, &merge_job)?;
    outln!(
        "submitted array job {id} ({} tasks) and merge job {mid} (afterok:{id}); the merged result will be in {}",
        args.shards,
        args.out.join("merged").display()
    );
    Ok(())
}

/// The engine options other than --backend (which the task line sets), each as its
/// flag and value, where they are not the defaults.
fn engine_task_args(e: &EngineArgs) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    if let Some(a) = &e.adapter {
        out.push(vec!["--adapter".to_string(), a.clone()]);
    }
    if let Some(p) =
        e.precision.filter(|p| *p != formation_ensemble::cpu::backend::Precision::default())
    {
        out.push(vec!["--precision".to_string(), p.name().to_string()]);
    }
    if let Some(b) = e.batch {
        out.push(vec!["--batch".to_string(), b.to_string()]);
    }
    if let Some(n) = e.threads {
        out.push(vec!["--threads".to_string(), n.to_string()]);
    }
    out
}

/// The `ensemble merge` options that draw a sweep's plot as `sweep` would: its
/// --plot-eps and figure options, where they are not the defaults.
fn merge_figure_args(sweep: &SweepArgs) -> Vec<String> {
    let mut out = Vec::new();
    if let Some(e) = sweep.plot_eps {
        out.push(format!("--plot-eps={e:e}"));
    }
    out.extend(figure_args(&sweep.figure));
    out
}

/// The figure options as flags, where they are not the defaults.
fn figure_args(f: &FigureFlags) -> Vec<String> {
    if *f == FigureFlags::default() {
        return Vec::new();
    }
    use clap::ValueEnum;
    let format = f.format.to_possible_value().expect("every format has a name");
    vec![
        format!("--format={}", format.get_name()),
        format!("--width={}", f.width),
        format!("--height={}", f.height),
    ]
}

fn sweep_task_args(tokens: &[String]) -> Result<Vec<String>> {
    const SET_BY_TASKS: [&str; 6] =
        ["--out", "--shard", "--resume", "--max-cells", "--backend", "--quiet"];
    let mut out = Vec::with_capacity(tokens.len());
    let mut it = tokens.iter();
    while let Some(t) = it.next() {
        let name = t.split('=').next().unwrap_or(t);
        if SET_BY_TASKS.contains(&name) {
            return Err(bad(
                "slurm sweep",
                format!("{name} among the sweep's options"),
                "--backend before `sweep`; the others are set by each task",
            ));
        }
        let file = if name == "--scenario" {
            match t.split_once('=') {
                Some((_, f)) => Some(f.to_string()),
                None => it.next().cloned(),
            }
        } else {
            None
        };
        match file {
            Some(f) => {
                let abs = std::path::absolute(&f)
                    .with_context(|| format!("--scenario: cannot resolve {f}"))?;
                out.extend(["--scenario".to_string(), abs.display().to_string()]);
            }
            None => out.push(t.clone()),
        }
    }
    Ok(out)
}
