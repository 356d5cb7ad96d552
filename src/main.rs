//! `ensemble`: the command line. Errors in the input exit with status 2 and a message
//! naming the option; anything else that fails exits with status 1.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use formation_ensemble::cpu::backend::Precision;
use formation_ensemble::cpu::reference::DeterministicBaselines;
use formation_ensemble::gpu::{AdapterChoice, GpuContext};
use formation_ensemble::model::{GraphSpec, InitSpec, InitialCondition, Schedule, TargetSpec};
use formation_ensemble::output::{self, Files, PathsCsv};
use formation_ensemble::runner::{self, BackendChoice, Engine, RunOptions};
use formation_ensemble::scenario::{Resolved, Scenario};
use formation_ensemble::{figures, Error};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

#[derive(Parser, Debug)]
#[command(
    name = "ensemble",
    version,
    about = "Ensembles of the annealed decentralized formation-control system (X. Chen)",
    long_about = "Simulates many independent sample paths of da_i = Σ_j (u_ij dt + λ_ij dw_ij)(a_i − a_j) \
                  and reports how often, and how fast, the agents reach the target formation \
                  (Φ = Σ|a_i − b_i|² < ε).\n\nExit status: 0 success, 2 bad input, 1 anything else.",
    args_conflicts_with_subcommands = true,
    allow_negative_numbers = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run an ensemble (the default when no subcommand is given).
    Run(RunArgs),
    /// Run the same paths on the GPU and on the f64 CPU reference and compare them; exits
    /// with status 1 when they disagree beyond the tolerance.
    Verify(VerifyArgs),
    /// List the GPU adapters wgpu can see.
    Adapters,
    /// Draw the figures of a run directory (written by --out): the Φ band over time,
    /// convergence against ε, first-hitting times, final Φ, and (2-D) the formation.
    Plot(PlotArgs),
    /// Reproduce the paper's Figure 1 (paper-star) or Figure 2 (paper-circle), with the
    /// ensemble's median and 5–95% band added.
    Figure(FigureArgs),
    /// Run an ensemble for every cell of a parameter grid into DIR/sweep.csv (one row per
    /// cell and ε), resumable, with a plot of the probability against the swept parameter.
    Sweep(SweepArgs),
    /// Merge the shards of one ensemble (directories written by --shard K/M) into OUT:
    /// the same summary.json, timeseries.csv and stats.json as one run of all paths.
    Merge(MergeArgs),
    /// Write (and with --submit, submit) a Slurm job array running the shards of an
    /// ensemble, and a merge job that runs after it succeeded.
    Slurm(SlurmArgs),
}

#[derive(Args, Debug, Clone)]
struct MergeArgs {
    /// Output directory
    out: PathBuf,
    /// Shard directories (or their shard.json files); sweep shards hold sweep.json
    #[arg(required = true)]
    shards: Vec<PathBuf>,
}

#[derive(Args, Debug, Clone)]
struct SlurmArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    /// Number of array tasks (shards)
    #[arg(long)]
    shards: u32,
    /// Directory for the scripts, the shards (shard-K) and the merged result (merged)
    #[arg(long)]
    out: PathBuf,
    /// Slurm partition
    #[arg(long)]
    partition: Option<String>,
    /// GPUs per array task
    #[arg(long)]
    gpus_per_task: Option<u32>,
    /// Time limit per task, HH:MM:SS
    #[arg(long)]
    time: Option<String>,
    /// Backend of the tasks
    #[arg(long, value_enum, default_value = "auto")]
    backend: BackendChoice,
    /// Submit the array and the merge job (sbatch) instead of only writing them
    #[arg(long)]
    submit: bool,
    /// Shard a sweep instead of one ensemble
    #[command(subcommand)]
    job: Option<SlurmJobArgs>,
}

#[derive(Subcommand, Debug, Clone)]
enum SlurmJobArgs {
    /// Shard a sweep: `ensemble slurm --shards M --out DIR [slurm options] sweep [sweep
    /// options]`; each task runs the cells k with k mod M = K, the merge job joins them
    /// into DIR/merged/sweep.csv and draws the plot. The sweep's own --out, --shard,
    /// --resume, --max-cells, --backend and --quiet are set by the tasks.
    Sweep {
        /// The options of `ensemble sweep`
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
}

/// `ensemble sweep`'s options on their own, to check a sweep handed to `ensemble slurm`.
#[derive(Parser, Debug)]
#[command(name = "ensemble sweep")]
struct SweepCli {
    #[command(flatten)]
    args: SweepArgs,
}

/// A sweep: the base scenario, and lists or ranges for the swept parameters. A list is
/// `a,b,c`; a range is `lo..hi:N`, `lo..hi:lin:N` or `lo..hi:log:N`.
#[derive(Args, Debug, Clone)]
struct SweepArgs {
    /// Base scenario: a built-in one (paper-star, paper-circle)
    #[arg(long, conflicts_with = "scenario")]
    preset: Option<String>,
    /// Base scenario: a TOML file
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Paths per cell [default: the base's]
    #[arg(long)]
    paths: Option<u64>,
    /// Seed of every cell (common random numbers) [default: the base's]
    #[arg(long)]
    seed: Option<u64>,
    /// Thresholds ε [default: the base's]
    #[arg(long, value_delimiter = ',')]
    eps: Option<Vec<f64>>,
    /// Initial condition of the base (e.g. gaussian:0.5, to sweep --init-spread)
    #[arg(long)]
    init: Option<InitSpec>,
    /// Targets of the base
    #[arg(long)]
    targets: Option<TargetSpec>,
    /// Graphs, e.g. star,circle
    #[arg(long)]
    graph: Option<String>,
    /// Numbers of agents
    #[arg(long)]
    agents: Option<String>,
    /// Dimensions
    #[arg(long)]
    dim: Option<String>,
    /// Schedules, e.g. none,exp
    #[arg(long)]
    schedule: Option<String>,
    /// Noise levels c1
    #[arg(long)]
    c1: Option<String>,
    /// Cooling rates c2, e.g. 1e-4..1e-1:log:13
    #[arg(long)]
    c2: Option<String>,
    /// Initial-condition spreads (σ of gaussian, half-width of box)
    #[arg(long = "init-spread")]
    init_spread: Option<String>,
    /// Step lengths
    #[arg(long)]
    dt: Option<String>,
    /// Horizons
    #[arg(long = "t-end", conflicts_with = "horizon_c2")]
    t_end: Option<String>,
    /// Horizon T = K/c2 in every cell (the noise falls to c1·e^−K), e.g. 5
    #[arg(long = "horizon-c2")]
    horizon_c2: Option<f64>,
    /// Output directory (sweep.csv, and the plot sweep_plot.png/.svg/.csv)
    #[arg(long)]
    out: PathBuf,
    /// Continue the sweep in --out, skipping cells already in sweep.csv
    #[arg(long)]
    resume: bool,
    /// Stop after this many newly run cells (to split a long sweep into sessions)
    #[arg(long)]
    max_cells: Option<usize>,
    /// Run only the cells k with k mod M = K (for a job array; `ensemble merge` joins them)
    #[arg(long)]
    shard: Option<formation_ensemble::shard::ShardSpec>,
    /// The ε whose probability the plot shows [default: 0.01 when swept, else the first]
    #[arg(long)]
    plot_eps: Option<f64>,
    /// Where to compute
    #[arg(long, value_enum, default_value = "auto")]
    backend: BackendChoice,
    /// Arithmetic of the CPU backend
    #[arg(long, value_enum, default_value = "f32")]
    precision: Precision,
    /// No progress bar and no notices
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    figure: FigureFlags,
}

#[derive(Args, Debug, Clone)]
struct FigureFlags {
    /// Image format(s)
    #[arg(long, value_enum, default_value = "both")]
    format: formation_ensemble::plot::Format,
    /// Width in pixels
    #[arg(long, default_value_t = 900)]
    width: u32,
    /// Height in pixels
    #[arg(long, default_value_t = 560)]
    height: u32,
}

impl FigureFlags {
    fn options(&self) -> Result<formation_ensemble::plot::FigureOptions> {
        if !(100..=8000).contains(&self.width) || !(100..=8000).contains(&self.height) {
            return Err(bad("--width/--height", format!("{}×{}", self.width, self.height), "100 ..= 8000 pixels each"));
        }
        Ok(formation_ensemble::plot::FigureOptions { width: self.width, height: self.height, format: self.format })
    }
}

#[derive(Args, Debug, Clone)]
struct PlotArgs {
    /// The run directory (the --out of a run)
    dir: PathBuf,
    #[command(flatten)]
    figure: FigureFlags,
}

#[derive(Args, Debug, Clone)]
struct FigureArgs {
    /// paper-star (Figure 1) or paper-circle (Figure 2)
    name: String,
    /// Paths of the ensemble behind the band
    #[arg(long, default_value_t = 1000)]
    paths: u64,
    /// Step length
    #[arg(long, default_value_t = 0.005)]
    dt: f64,
    /// Seed
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Where to write NAME.png/.svg and NAME.csv
    #[arg(long, default_value = ".")]
    out: PathBuf,
    /// Where to compute (as for a run)
    #[arg(long, value_enum, default_value = "auto")]
    backend: BackendChoice,
    #[command(flatten)]
    figure: FigureFlags,
}

#[derive(Args, Debug, Clone)]
struct VerifyArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    /// Pick the adapter whose name contains this (case-insensitive)
    #[arg(long)]
    adapter: Option<String>,
    /// auto: pathwise when no reference path nears a collision, else distribution;
    /// pathwise: every path's Φ within --tolerance of the reference; distribution:
    /// convergence fractions within each other's 95% intervals and a KS test on final Φ
    #[arg(long, value_enum, default_value = "auto")]
    mode: formation_ensemble::verify::CheckMode,
    /// Largest relative deviation of Φ per path and checkpoint in pathwise mode
    #[arg(long, default_value_t = 1e-4)]
    tolerance: f64,
    /// Level of the Kolmogorov–Smirnov test in distribution mode
    #[arg(long, default_value_t = 0.01)]
    ks_alpha: f64,
}

/// Options that define the scenario; every one defaults to the paper's setting.
#[derive(Args, Debug, Clone, Default, PartialEq)]
struct ScenarioArgs {
    /// Number of sample paths [default: 1000]
    #[arg(long)]
    paths: Option<u64>,
    /// Interaction graph: star, circle, path, complete, tree (random, from --graph-seed), or
    /// file:PATH (an edge list, `i j` per line, 0-based, # comments) [default: circle]
    #[arg(long)]
    graph: Option<GraphSpec>,
    /// Number of agents N ≥ 2 (3 for a circle) [default: 5; a file graph takes its own]
    #[arg(long)]
    agents: Option<usize>,
    /// Space dimension n: 1, 2 or 3 [default: that of the targets; 2 for paper and polygon]
    #[arg(long)]
    dim: Option<usize>,
    /// Targets b: paper (the paper's five), polygon[:RADIUS] (regular, 2-D),
    /// random[:SCALE] (normals, centroid 0), file:PATH (N lines of n numbers) [default: paper]
    #[arg(long)]
    targets: Option<TargetSpec>,
    /// Initial condition a(0): paper (eq. INIT1), gaussian[:SIGMA] (targets plus noise, per
    /// path), box[:HALF] (uniform, per path), file:PATH (N lines of n numbers) [default: paper]
    #[arg(long)]
    init: Option<InitSpec>,
    /// Shift a file's a(0) onto the targets' centroid instead of refusing a mismatch
    #[arg(long)]
    recentre: bool,
    /// Start from a built-in scenario: paper-star or paper-circle (the paper's examples)
    #[arg(long, conflicts_with = "scenario")]
    preset: Option<String>,
    /// Start from a TOML scenario file (keys as the long options, e.g. t_end = 5000);
    /// options given on the command line override it
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Noise level c1 ≥ 0 [default: 0.5]
    #[arg(long)]
    c1: Option<f64>,
    /// Cooling rate c2 ≥ 0 [default: 0.001]
    #[arg(long)]
    c2: Option<f64>,
    /// Cooling schedule σ(t): exp (c1·exp(−c2·t), the paper's), none (deterministic),
    /// constant (c1), log (c1/sqrt(ln(e + c2·t))) [default: exp]
    #[arg(long)]
    schedule: Option<Schedule>,
    /// Horizon T > 0 [default: 5000]
    #[arg(long = "t-end")]
    t_end: Option<f64>,
    /// Step length dt > 0 [default: 0.005]
    #[arg(long)]
    dt: Option<f64>,
    /// Number of Φ checkpoints after t = 0 [default: 100]
    #[arg(long)]
    checkpoints: Option<u32>,
    /// Seed of all random streams [default: 1]
    #[arg(long)]
    seed: Option<u64>,
    /// Seed of the random tree and random targets [default: --seed]
    #[arg(long = "graph-seed")]
    graph_seed: Option<u64>,
    /// Convergence thresholds ε, comma-separated [default: 0.1,0.01,0.001]
    #[arg(long, value_delimiter = ',')]
    eps: Option<Vec<f64>>,
    /// Edge length below which a near-collision is recorded [default: 0.05]
    #[arg(long = "collision-threshold")]
    collision_threshold: Option<f64>,
    /// Relative tolerance of the adaptive (Dormand–Prince 5(4)) deterministic baseline;
    /// the absolute tolerance is 1% of it [default: 1e-8]
    #[arg(long)]
    rtol: Option<f64>,
}

impl ScenarioArgs {
    /// Defaults, then the preset or scenario file, then the command line.
    fn scenario(&self) -> Result<Scenario> {
        let mut s = match (&self.preset, &self.scenario) {
            (Some(p), _) => Scenario::preset(p)?,
            (None, Some(f)) => Scenario::from_toml_file(f)?,
            (None, None) => Scenario::default(),
        };
        macro_rules! set {
            ($($f:ident),*) => { $( if let Some(v) = self.$f.clone() { s.$f = v; } )* };
        }
        set!(paths, graph, targets, init, c1, c2, schedule, t_end, dt, checkpoints, seed, eps, collision_threshold, rtol);
        macro_rules! set_opt {
            ($($f:ident),*) => { $( if self.$f.is_some() { s.$f = self.$f; } )* };
        }
        set_opt!(agents, dim, graph_seed);
        if self.recentre {
            s.recentre = true;
        }
        Ok(s)
    }
}

#[derive(Args, Debug, Clone, Default)]
struct RunArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    /// Where to compute: auto (a hardware GPU if one is found, else the CPU), gpu (any
    /// adapter, software ones included), cpu (all cores), reference (the f64 reference
    /// integrator, slow)
    #[arg(long, value_enum, default_value = "auto")]
    backend: BackendChoice,
    /// Pick the GPU adapter whose name contains this (case-insensitive); implies a GPU
    #[arg(long)]
    adapter: Option<String>,
    /// Arithmetic of the CPU backend (the GPU is always f32)
    #[arg(long, value_enum, default_value = "f32")]
    precision: Precision,
    /// Paths per batch [default: the backend's: adapter limits on a GPU, 4096 on the CPU]
    #[arg(long)]
    batch: Option<u32>,
    /// Directory for summary.json and timeseries.csv (created if missing)
    #[arg(long)]
    out: Option<PathBuf>,
    /// Also write paths.csv (one row per path) to --out
    #[arg(long, requires = "out")]
    save_paths: bool,
    /// Also draw the run's figures (PNG and SVG) into --out, as `ensemble plot` does
    #[arg(long, requires = "out")]
    plot: bool,
    /// Run only shard K of M (paths split into M contiguous slices) and write its
    /// statistics to --out/shard.json for `ensemble merge`; K is e.g. $SLURM_ARRAY_TASK_ID
    #[arg(long, requires = "out", conflicts_with_all = ["save_paths", "plot", "dt_check"])]
    shard: Option<formation_ensemble::shard::ShardSpec>,
    /// Print the fully resolved scenario as TOML and exit
    #[arg(long)]
    dump_scenario: bool,
    /// Also run the scenario at dt/2 (same seed) and report whether the convergence
    /// probabilities move beyond their 95% intervals (costs twice the run again)
    #[arg(long)]
    dt_check: bool,
    /// No progress bar and no notices; only the summary
    #[arg(long)]
    quiet: bool,
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Some(Command::Run(a)) => run(&a),
        None => run(&cli.run),
        Some(Command::Verify(v)) => verify(&v),
        Some(Command::Adapters) => adapters(),
        Some(Command::Plot(p)) => plot_dir(&p),
        Some(Command::Figure(f)) => figure(&f),
        Some(Command::Sweep(w)) => sweep(&w),
        Some(Command::Merge(m)) => merge(&m),
        Some(Command::Slurm(a)) => slurm(&a),
    };
    if let Err(e) = result {
        let bad_input = e.chain().any(|c| c.downcast_ref::<Error>().is_some_and(Error::is_bad_input));
        eprintln!("error: {e:#}");
        std::process::exit(if bad_input { 2 } else { 1 });
    }
}

fn adapters() -> Result<()> {
    let list = formation_ensemble::gpu::context::list_adapters();
    if list.is_empty() {
        println!("no adapters: {}", formation_ensemble::gpu::context::NO_ADAPTER_HELP);
    }
    for a in list {
        println!("{}", formation_ensemble::gpu::context::describe_adapter(&a));
    }
    Ok(())
}

fn bad(field: &str, problem: String, allowed: &str) -> anyhow::Error {
    Error::invalid(field, problem, allowed).into()
}

fn run(args: &RunArgs) -> Result<()> {
    let res = args.scenario.scenario()?.resolve()?;
    if args.dump_scenario {
        print!("{}", res.scenario.to_toml());
        return Ok(());
    }
    if args.batch == Some(0) {
        return Err(bad("--batch", "0".into(), "an integer ≥ 1"));
    }
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).with_context(|| format!("--out: cannot create {}", dir.display()))?;
        if args.save_paths {
            let need = res.scenario.paths * PathsCsv::bytes_per_path(res.record.eps.len());
            if let Some(free) = output::free_bytes(dir) {
                if need > free {
                    return Err(bad(
                        "--save-paths",
                        format!(
                            "paths.csv for {} paths needs about {} MB but {} has {} MB free",
                            res.scenario.paths,
                            need >> 20,
                            dir.display(),
                            free >> 20
                        ),
                        "fewer paths, more disk, or leave out --save-paths (the summary needs no per-path storage)",
                    ));
                }
            }
        }
    }
    // The noise-free system from one a(0): the three integrators and their near-collisions.
    // (From random a(0) it runs as an ensemble like any other.)
    if res.system.cooling.is_deterministic() && res.init.is_fixed() {
        return run_deterministic(&res);
    }
    if let Some(spec) = args.shard {
        return run_shard(args, &res, spec);
    }
    let quiet = args.quiet;
    let engine = Engine::choose(args.backend, args.adapter.as_deref(), args.precision, &mut |m| {
        if !quiet {
            eprintln!("{m}");
        }
    })?;
    if !quiet {
        eprintln!("running {} paths × {} steps on {}", res.scenario.paths, res.grid.steps, engine.describe());
    }
    // Ctrl-C: finish nothing more, keep what is done, and say so.
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        let _ = ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed));
    }
    let mut paths_csv = match (&args.out, args.save_paths) {
        (Some(dir), true) => Some(PathsCsv::create(&dir.join("paths.csv"), &res.record.eps)?),
        _ => None,
    };
    let opts =
        RunOptions { batch: args.batch, stop: Some(stop), progress_bar: !quiet && std::io::stderr().is_terminal(), range: None, bar: None };
    let nc = res.system.n_coords();
    let mut finals: Vec<Vec<f64>> = Vec::new();
    let out = runner::run(&res, &engine, &opts, &mut |b| {
        for k in 0..b.n_paths as usize {
            if (b.path_offset as usize + k) < figures::FORMATION_FINALS && finals.len() < figures::FORMATION_FINALS {
                finals.push(b.final_state[k * nc..(k + 1) * nc].iter().map(|&v| v as f64).collect());
            }
        }
        match &mut paths_csv {
            Some(w) => w.write_batch(&res, b),
            None => Ok(()),
        }
    })?;
    if out.partial && out.paths_done == 0 {
        anyhow::bail!("interrupted before any batch of paths finished: nothing was written");
    }
    let runs = match &res.init {
        InitialCondition::Fixed(a0) => Some(DeterministicBaselines::run(&res, a0)),
        _ => None,
    };
    let baseline = runs.as_ref().map(|r| output::baseline(r));
    let files = Files {
        timeseries: args.out.as_ref().map(|_| "timeseries.csv".to_string()),
        paths: paths_csv.as_ref().map(|_| "paths.csv".to_string()),
    };
    let mut summary = output::summarize(&res, output::BackendInfo::of(&engine), &out, baseline, files);
    print!("{}", output::summary_text(&summary));
    if args.dt_check && !out.partial {
        let half = Scenario { dt: res.scenario.dt / 2.0, ..res.scenario.clone() }.resolve()?;
        if !quiet {
            eprintln!("step-size check: rerunning at dt = {}", half.grid.dt);
        }
        let out_half = runner::run(&half, &engine, &opts, &mut |_| Ok(()))?;
        if out_half.partial {
            anyhow::bail!("interrupted during the step-size check");
        }
        let check = output::dt_check(res.grid.dt, &out.acc, &out_half.acc);
        print!("{}", output::dt_check_text(&check));
        summary.dt_check = Some(check);
    }
    if let Some(dir) = &args.out {
        if let Some(w) = paths_csv {
            w.finish()?;
        }
        output::write_atomic(&dir.join("timeseries.csv"), output::timeseries_csv(&res, &out.acc).as_bytes())?;
        output::write_atomic(&dir.join(figures::STATS_FILE), serde_json::to_string(&out.acc)?.as_bytes())?;
        let rk4 = runs.as_ref().map(|r| r.rk4.final_state.as_slice());
        if let Some(f) = figures::formation_picture(&res, &finals, rk4) {
            output::write_atomic(&dir.join(figures::FORMATION_FILE), serde_json::to_string(&f)?.as_bytes())?;
        }
        let json = serde_json::to_string_pretty(&summary)?;
        output::write_atomic(&dir.join("summary.json"), json.as_bytes())?;
        if !quiet {
            eprintln!("wrote {}{}", dir.display(), if out.partial { " (partial: marked in summary.json)" } else { "" });
        }
        if args.plot {
            let files = figures::plot_run(dir, &formation_ensemble::plot::FigureOptions::default())?;
            if !quiet {
                eprintln!("drew {} figure files", files.len());
            }
        }
    }
    if out.partial {
        anyhow::bail!("interrupted: {} of {} paths finished; the summary covers those only", out.paths_done, res.scenario.paths);
    }
    Ok(())
}

fn run_deterministic(res: &Resolved) -> Result<()> {
    let InitialCondition::Fixed(a0) = &res.init else { unreachable!("called for a fixed a(0) only") };
    let b = output::baseline(&DeterministicBaselines::run(res, a0));
    let s = &res.scenario;
    println!(
        "scenario: graph {} (N = {}), n = {}, targets {}, init {}, schedule none, T = {}",
        s.graph,
        res.system.n_agents(),
        res.system.dim(),
        s.targets,
        s.init,
        res.grid.t_end()
    );
    println!("deterministic system (no noise):");
    for d in &b.runs {
        println!(
            "  {:<7} settles at Φ = {:.6} (min edge length {:.2e}, {} near-collision(s))",
            d.integrator, d.final_phi, d.min_edge_length, d.near_collision_count
        );
        for n in d.near_collisions.iter().take(8) {
            println!("          edge {} = ({}, {}) came within {:.2e} at t = {:.3}", n.edge, n.agents[0], n.agents[1], n.length, n.time);
        }
    }
    println!("  note: {}", b.note);
    Ok(())
}

fn verify(args: &VerifyArgs) -> Result<()> {
    use formation_ensemble::verify::{compare, reference_records, VerifyOptions};
    let res = args.scenario.scenario()?.resolve()?;
    let ctx = GpuContext::new(&AdapterChoice { name: args.adapter.clone(), allow_software: true })?;
    println!("{}", describe(&res));
    println!("adapter: {}", ctx.describe());
    let n = res.scenario.paths as u32;
    let mut batches = Vec::new();
    formation_ensemble::gpu::engine::run_paths(&ctx, &res, 0, n, &Default::default(), &mut |_| true, &mut |b| {
        batches.push(b);
        Ok(())
    })?;
    let reference = reference_records(&res, 0, n);
    let opts = VerifyOptions { mode: args.mode, path_tolerance: args.tolerance, ks_alpha: args.ks_alpha };
    let report = compare(&res, &batches, &reference, &opts);
    let words = formation_ensemble::verify::philox_check(&ctx, &res)?;
    println!("check: {:?} ({})", report.mode, report.reason);
    println!("raw Philox words of the run: {} of {} bit-identical", words.0 - words.1, words.0);
    println!("relative deviation of Φ per path (GPU f32 vs CPU f64):");
    println!("  {:>10}  {:>10}  {:>10}", "t", "max", "median");
    let step = (report.times.len() / 10).max(1);
    let last = report.times.len() - 1;
    let rows = (0..last).step_by(step).chain(std::iter::once(last));
    for k in rows {
        println!("  {:>10.2}  {:>10.3e}  {:>10.3e}", report.times[k], report.max_rel[k], report.median_rel[k]);
    }
    println!("  minimum edge length: max relative deviation {:.3e}", report.min_edge_max_rel);
    for f in &report.fractions {
        println!(
            "  ε = {:<8} GPU {:.4} ({:.4}–{:.4})  CPU {:.4} ({:.4}–{:.4}){}",
            f.eps,
            f.engine.0,
            f.engine.1 .0,
            f.engine.1 .1,
            f.reference.0,
            f.reference.1 .0,
            f.reference.1 .1,
            if f.agree { "" } else { "  DISAGREE" }
        );
    }
    println!("  final Φ: Kolmogorov–Smirnov D = {:.4}, p = {:.3}", report.ks.0, report.ks.1);
    let mut failures = report.failures.clone();
    if words.1 > 0 {
        failures.push(format!("{} raw Philox words differ", words.1));
    }
    if failures.is_empty() {
        println!("agreement: PASS");
        Ok(())
    } else {
        for f in &failures {
            println!("  FAIL: {f}");
        }
        anyhow::bail!("GPU and CPU disagree beyond the tolerance ({} problem(s))", failures.len())
    }
}

fn describe(res: &Resolved) -> String {
    let s = &res.scenario;
    format!(
        "scenario: graph {} (N = {}), n = {}, targets {}, init {}, schedule {} (c1 = {}, c2 = {}), T = {}, dt = {}, seed {}",
        s.graph,
        res.system.n_agents(),
        res.system.dim(),
        s.targets,
        s.init,
        s.schedule,
        s.c1,
        s.c2,
        res.grid.t_end(),
        s.dt,
        s.seed
    )
}

fn plot_dir(args: &PlotArgs) -> Result<()> {
    let files = figures::plot_run(&args.dir, &args.figure.options()?)?;
    for f in files {
        println!("{}", f.display());
    }
    Ok(())
}

fn figure(args: &FigureArgs) -> Result<()> {
    let opts = args.figure.options()?;
    let mut scenario =
        Scenario::preset(&args.name).map_err(|_| bad("figure NAME", format!("'{}'", args.name), "paper-star, paper-circle"))?;
    scenario.paths = args.paths;
    scenario.dt = args.dt;
    scenario.seed = args.seed;
    scenario.checkpoints = 500;
    let res = scenario.resolve()?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("--out: cannot create {}", args.out.display()))?;
    let engine = Engine::choose(args.backend, None, Precision::F32, &mut |m| eprintln!("{m}"))?;
    eprintln!("figure {}: {} paths × {} steps on {}", args.name, res.scenario.paths, res.grid.steps, engine.describe());
    let n_ck = res.grid.n_checkpoints();
    let mut sample = Vec::new();
    let out = runner::run(&res, &engine, &RunOptions::default(), &mut |b| {
        if b.path_offset == 0 {
            sample = b.phi[..n_ck].to_vec();
        }
        Ok(())
    })?;
    let InitialCondition::Fixed(a0) = &res.init else { unreachable!("the paper's presets share INIT1") };
    let runs = DeterministicBaselines::run(&res, a0);
    let rk4 = &runs.rk4;
    let summary = output::summarize(
        &res,
        output::BackendInfo::of(&engine),
        &out,
        Some(output::baseline(&runs)),
        Files { timeseries: None, paths: None },
    );
    let files = figures::paper_figure(
        &res,
        &summary,
        &out.acc,
        &figures::PaperCurves { sample_path: &sample, deterministic: &rk4.phi },
        &args.out,
        &args.name,
        &opts,
    )?;
    for f in files {
        println!("{}", f.display());
    }
    Ok(())
}

/// The base scenario and the grid of a sweep, every cell resolved (so a bad cell is
/// refused before anything runs); also the total path-steps.
fn sweep_setup(args: &SweepArgs) -> Result<(Scenario, formation_ensemble::sweep::Grid, u64)> {
    use formation_ensemble::sweep::{parse_values, Grid, Param};
    let mut base = match (&args.preset, &args.scenario) {
        (Some(p), _) => Scenario::preset(p)?,
        (None, Some(f)) => Scenario::from_toml_file(f)?,
        (None, None) => Scenario::default(),
    };
    if let Some(v) = args.paths {
        base.paths = v;
    }
    if let Some(v) = args.seed {
        base.seed = v;
    }
    if let Some(v) = &args.eps {
        base.eps = v.clone();
    }
    if let Some(v) = &args.init {
        base.init = v.clone();
    }
    if let Some(v) = &args.targets {
        base.targets = v.clone();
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
        (Param::TEnd, &args.t_end),
    ] {
        if let Some(text) = v {
            grid.set(p, parse_values(p, text)?);
        }
    }
    let mut path_steps = 0u64;
    for k in 0..grid.len() {
        let r = grid.scenario(&base, k)?.resolve()?;
        path_steps += r.scenario.paths * r.grid.steps as u64;
    }
    Ok((base, grid, path_steps))
}

fn sweep(args: &SweepArgs) -> Result<()> {
    use formation_ensemble::sweep::{run_sweep, SweepOptions};
    let (base, grid, path_steps) = sweep_setup(args)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("--out: cannot create {}", args.out.display()))?;
    let quiet = args.quiet;
    let engine = Engine::choose(args.backend, None, args.precision, &mut |m| {
        if !quiet {
            eprintln!("{m}");
        }
    })?;
    // The cost: measured on a short pilot of the first cell.
    let pilot =
        Scenario { paths: 256.min(base.paths), t_end: grid.scenario(&base, 0)?.dt * 2000.0, checkpoints: 1, ..grid.scenario(&base, 0)? }
            .resolve()?;
    let p = runner::run(&pilot, &engine, &RunOptions::default(), &mut |_| Ok(()))?;
    let rate = (p.paths_done as f64 * pilot.grid.steps as f64 / p.wall_s.max(1e-6)).max(1.0);
    let secs = path_steps as f64 / rate;
    eprintln!(
        "sweep: {} cells, {:.3e} path-steps, about {} on {} ({:.2e} path-steps/s measured)",
        grid.len(),
        path_steps as f64,
        if secs < 120.0 {
            format!("{secs:.0} s")
        } else if secs < 7200.0 {
            format!("{:.0} min", secs / 60.0)
        } else {
            format!("{:.1} h", secs / 3600.0)
        },
        engine.describe(),
        rate
    );
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        let _ = ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed));
    }
    let bar = (!quiet && std::io::stderr().is_terminal()).then(|| {
        let b = indicatif::ProgressBar::new(path_steps);
        b.set_style(
            indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {percent:>3}% {per_sec} path-steps, eta {eta}")
                .expect("template")
                .progress_chars("=> "),
        );
        b
    });
    let mut on_cell = |k: usize, s: &Scenario, acc: &formation_ensemble::stats::Accumulator| {
        if !quiet {
            let summary: Vec<String> = (0..acc.eps.len()).map(|e| format!("P(Φ<{}) = {:.3}", acc.eps[e], acc.convergence(e).1)).collect();
            let line = format!("cell {k}: graph {} c1 {} c2 {} dt {} T {}: {}", s.graph, s.c1, s.c2, s.dt, s.t_end, summary.join(", "));
            match &bar {
                Some(b) => b.println(line),
                None => eprintln!("{line}"),
            }
        }
    };
    let report = run_sweep(
        &base,
        &grid,
        &engine,
        &args.out,
        SweepOptions {
            resume: args.resume,
            max_cells: args.max_cells,
            bar: bar.clone(),
            stop: Some(stop),
            on_cell: &mut on_cell,
            shard: args.shard,
        },
    )?;
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    println!(
        "sweep: {} cells, {} run now, {} already done{}; {}",
        report.cells,
        report.ran,
        report.skipped,
        if report.partial { " (stopped early: --resume continues)" } else { "" },
        args.out.join("sweep.csv").display()
    );
    if !report.partial && args.shard.is_none() {
        let files = figures::plot_sweep(&args.out, &grid, args.plot_eps, &args.figure.options()?)?;
        for f in files {
            println!("{}", f.display());
        }
    }
    Ok(())
}

/// The sweep options of `ensemble slurm … sweep` as the array tasks pass them on: the
/// options the tasks set themselves are refused, and a --scenario file is made absolute
/// (a task need not start in this directory).
fn sweep_task_args(tokens: &[String]) -> Result<Vec<String>> {
    const SET_BY_TASKS: [&str; 6] = ["--out", "--shard", "--resume", "--max-cells", "--backend", "--quiet"];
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
                let abs = std::path::absolute(&f).with_context(|| format!("--scenario: cannot resolve {f}"))?;
                out.extend(["--scenario".to_string(), abs.display().to_string()]);
            }
            None => out.push(t.clone()),
        }
    }
    Ok(out)
}

fn run_shard(args: &RunArgs, res: &Resolved, spec: formation_ensemble::shard::ShardSpec) -> Result<()> {
    use formation_ensemble::shard::{read_shard, ShardFile, ShardInfo, SHARD_FILE, SHARD_SCHEMA};
    let dir = args.out.as_ref().expect("clap requires --out with --shard");
    let file = dir.join(SHARD_FILE);
    if file.exists() {
        // A rerun of a finished array task: keep the shard, never write it twice.
        let done = read_shard(&file)?;
        if done.scenario_hash == res.scenario.hash_hex() && done.shard.spec == spec {
            println!("shard {spec} is already done: {}", file.display());
            return Ok(());
        }
        return Err(bad(
            "--shard",
            format!("{} holds shard {} of scenario {}", file.display(), done.shard.spec, done.scenario_hash),
            "an empty directory per shard",
        ));
    }
    let (first, count) = spec.range(res.scenario.paths);
    let quiet = args.quiet;
    let engine = Engine::choose(args.backend, args.adapter.as_deref(), args.precision, &mut |m| {
        if !quiet {
            eprintln!("{m}");
        }
    })?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        let _ = ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed));
    }
    let opts = RunOptions {
        batch: args.batch,
        stop: Some(stop),
        progress_bar: !quiet && std::io::stderr().is_terminal(),
        range: Some((first, count)),
        bar: None,
    };
    let out = runner::run(res, &engine, &opts, &mut |_| Ok(()))?;
    if out.partial {
        anyhow::bail!("interrupted: shard {spec} was not written (rerun the task)");
    }
    let shard = ShardFile {
        schema: SHARD_SCHEMA.into(),
        program: output::Program { name: env!("CARGO_PKG_NAME").into(), version: env!("CARGO_PKG_VERSION").into() },
        scenario: res.scenario.clone(),
        scenario_hash: res.scenario.hash_hex(),
        shard: ShardInfo { spec, first_path: first, paths: count },
        backend: output::BackendInfo::of(&engine),
        wall_s: out.wall_s,
        stats: out.acc,
    };
    output::write_atomic(&file, serde_json::to_string(&shard)?.as_bytes())?;
    println!("shard {spec}: paths {first}..{} done in {:.2} s: {}", first as u64 + count as u64, out.wall_s, file.display());
    Ok(())
}

fn merge(args: &MergeArgs) -> Result<()> {
    use formation_ensemble::shard::{merge, read_shard};
    if args.shards.iter().all(|d| d.join(formation_ensemble::sweep::SWEEP_META).exists()) {
        let grid = formation_ensemble::sweep::merge_sweep(&args.out, &args.shards)?;
        println!("merged {} sweep shards into {}", args.shards.len(), args.out.join("sweep.csv").display());
        for f in figures::plot_sweep(&args.out, &grid, None, &formation_ensemble::plot::FigureOptions::default())? {
            println!("{}", f.display());
        }
        return Ok(());
    }
    let shards = args.shards.iter().map(|p| Ok((p.clone(), read_shard(p)?))).collect::<formation_ensemble::Result<Vec<_>>>()?;
    let (scenario, acc, backend, wall_s) = merge(&shards)?;
    let res = scenario.resolve()?;
    let runs = match &res.init {
        InitialCondition::Fixed(a0) => Some(DeterministicBaselines::run(&res, a0)),
        _ => None,
    };
    let out = runner::RunOutput { paths_done: acc.paths, acc, partial: false, wall_s };
    let files = Files { timeseries: Some("timeseries.csv".into()), paths: None };
    let summary = output::summarize(&res, backend, &out, runs.as_ref().map(|r| output::baseline(r)), files);
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    output::write_atomic(&args.out.join("timeseries.csv"), output::timeseries_csv(&res, &out.acc).as_bytes())?;
    output::write_atomic(&args.out.join(figures::STATS_FILE), serde_json::to_string(&out.acc)?.as_bytes())?;
    output::write_atomic(&args.out.join("summary.json"), serde_json::to_string_pretty(&summary)?.as_bytes())?;
    print!("{}", output::summary_text(&summary));
    eprintln!("merged {} shards into {}", shards.len(), args.out.display());
    Ok(())
}

fn slurm(args: &SlurmArgs) -> Result<()> {
    use formation_ensemble::shard::{write_slurm, SlurmJob, SlurmOptions};
    if args.shards == 0 {
        return Err(bad("--shards", "0".into(), "an integer ≥ 1"));
    }
    let exe = std::env::current_exe().context("cannot locate the ensemble binary")?;
    let backend = format!("{:?}", args.backend).to_lowercase();
    let opts = SlurmOptions { partition: args.partition.clone(), gpus_per_task: args.gpus_per_task, time: args.time.clone(), backend };
    let (array, merge_job) = match &args.job {
        None => {
            let res = args.scenario.scenario()?.resolve()?;
            write_slurm(&args.out, &SlurmJob::Run(&res.scenario), args.shards, &exe, &opts)?
        }
        Some(SlurmJobArgs::Sweep { args: tokens }) => {
            // The scenario of a sweep comes from the sweep's options; run options given
            // before `sweep` would be silently unused.
            if args.scenario != ScenarioArgs::default() {
                return Err(bad(
                    "slurm sweep",
                    "run options (e.g. --paths, --graph) given before `sweep`".into(),
                    "the sweep's options after `sweep`, e.g. `slurm --shards 4 --out DIR sweep --preset paper-star --c2 1e-4..1e-1:log:13`",
                ));
            }
            let tokens = sweep_task_args(tokens)?;
            let mut check = vec!["ensemble sweep".to_string()];
            check.extend(tokens.iter().cloned());
            check.extend(["--out".to_string(), args.out.join("shard-0").display().to_string()]);
            let cli = SweepCli::try_parse_from(&check)
                .map_err(|e| bad("slurm sweep", e.to_string().trim().to_string(), "the options of `ensemble sweep`"))?;
            let (_, grid, _) = sweep_setup(&cli.args)?;
            if args.shards as usize > grid.len() {
                return Err(bad("--shards", format!("{} for a sweep of {} cells", args.shards, grid.len()), "at most one shard per cell"));
            }
            write_slurm(&args.out, &SlurmJob::Sweep(&tokens), args.shards, &exe, &opts)?
        }
    };
    println!("wrote {} and {}", array.display(), merge_job.display());
    if !args.submit {
        println!("submit with: id=$(sbatch --parsable {}) && sbatch --dependency=afterok:$id {}", array.display(), merge_job.display());
        return Ok(());
    }
    let sbatch = |extra: &[String], script: &std::path::Path| -> Result<String> {
        let o = std::process::Command::new("sbatch")
            .arg("--parsable")
            .args(extra)
            .arg(script)
            .output()
            .context("cannot run sbatch (is Slurm installed and on PATH?)")?;
        if !o.status.success() {
            anyhow::bail!("sbatch {} failed: {}", script.display(), String::from_utf8_lossy(&o.stderr).trim());
        }
        Ok(String::from_utf8_lossy(&o.stdout).trim().split(';').next().unwrap_or("").to_string())
    };
    let id = sbatch(&[], &array)?;
    let mid = sbatch(&[format!("--dependency=afterok:{id}")], &merge_job)?;
    println!(
        "submitted array job {id} ({} tasks) and merge job {mid} (afterok:{id}); the merged result will be in {}",
        args.shards,
        args.out.join("merged").display()
    );
    Ok(())
}
