//! The command line's arguments: one struct per subcommand, with the scenario flags
//! ([`ScenarioArgs`], its source [`ScenarioSource`]) and the engine flags
//! ([`EngineArgs`]) shared by every subcommand that takes them.

// The field docs are clap's help text, printed as written: their `[:NAME]` are optional
// parts of a value, not links.
#![allow(rustdoc::broken_intra_doc_links)]

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use formation_ensemble::cpu::backend::Precision;
use formation_ensemble::model::{GraphSpec, InitSpec, Schedule, Scheme, TargetSpec};
use formation_ensemble::plot::FigureOptions;
use formation_ensemble::runner::BackendChoice;
use formation_ensemble::scenario::Scenario;
use formation_ensemble::Error;
use std::path::PathBuf;

/// A bad-input error (exit status 2) naming the option.
pub fn bad(field: &str, problem: String, allowed: &str) -> anyhow::Error {
    Error::invalid(field, problem, allowed).into()
}

/// The command line with a negative number after a long option joined to it
/// (`--c2 -1..1:3` → `--c2=-1..1:3`): clap takes a token that starts with `-` for an
/// option unless it is a plain number, so a negative list, range or infinity would be
/// refused as an unknown argument instead of reaching the option's own check, which says
/// what the option allows. Tokens after a bare `--` are left as they are.
pub fn with_negative_values_joined<I, T>(args: I) -> Vec<std::ffi::OsString>
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString>,
{
    fn negative(t: &str) -> bool {
        let Some(rest) = t.strip_prefix('-') else { return false };
        let lower = rest.to_ascii_lowercase();
        rest.starts_with(|c: char| c.is_ascii_digit())
            || rest.strip_prefix('.').is_some_and(|r| r.starts_with(|c: char| c.is_ascii_digit()))
            || lower.starts_with("inf")
            || lower.starts_with("nan")
    }
    let args: Vec<std::ffi::OsString> = args.into_iter().map(Into::into).collect();
    let mut out = Vec::with_capacity(args.len());
    let mut k = 0;
    while k < args.len() {
        let a = args[k].to_str().unwrap_or("");
        if a == "--" {
            out.extend_from_slice(&args[k..]);
            break;
        }
        let next = args.get(k + 1).and_then(|v| v.to_str());
        match next {
            Some(v) if a.len() > 2 && a.starts_with("--") && !a.contains('=') && negative(v) => {
                out.push(format!("{a}={v}").into());
                k += 2;
            }
            _ => {
                out.push(args[k].clone());
                k += 1;
            }
        }
    }
    out
}

/// A count or seed (`value_parser = whole::<T>`): digits, or e.g. `1e6`, as scenario
/// files take them ([`formation_ensemble::whole::parse`]).
pub use formation_ensemble::whole::parse as whole;
use formation_ensemble::whole::parse_paths;

/// One threshold of `--eps` (`value_parser = threshold`): a number, with an error for an
/// empty item (`0.1,,0.01`, a trailing comma) that says so instead of the float parser's
/// "cannot parse float from empty string". The list's other checks are the scenario's.
fn threshold(text: &str) -> std::result::Result<f64, String> {
    use formation_ensemble::scenario::EPS_ALLOWED;
    let problem = match text.trim() {
        "" => "an empty threshold (two commas in a row, or one at either end)".to_string(),
        t => match t.parse::<f64>() {
            Ok(v) if v.is_finite() => return Ok(v),
            // 1e400 reads as inf: name what was typed.
            Ok(_) => format!("'{text}' is not a finite number"),
            Err(_) => format!("'{text}' is not a number"),
        },
    };
    Err(format!("{problem} (allowed: {EPS_ALLOWED})"))
}

/// A real-valued option (`value_parser = number("…")`), with an error that says what
/// was typed and what the option allows, where the float parser's says "invalid float
/// literal". The option's range is checked again where it is used (a scenario file's
/// values too).
fn number(
    allowed: &'static str,
) -> impl Fn(&str) -> std::result::Result<f64, String> + Clone + Send + Sync + 'static {
    move |text: &str| {
        text.trim()
            .parse::<f64>()
            .map_err(|_| format!("'{text}' is not a number (allowed: {allowed})"))
    }
}

/// `--save-every` (`value_parser = seconds`): a number of seconds ≥ 0.
fn seconds(text: &str) -> std::result::Result<std::time::Duration, String> {
    const ALLOWED: &str = "a number of seconds ≥ 0, e.g. 60 or 0.5 (0 saves after every batch)";
    let problem = match text.trim().parse::<f64>() {
        Ok(v) if v >= 0.0 => match std::time::Duration::try_from_secs_f64(v) {
            Ok(d) => return Ok(d),
            Err(_) => format!("'{text}' is more seconds than a duration holds"),
        },
        Ok(v) if v.is_nan() => format!("'{text}' is not a number"),
        Ok(_) => format!("'{text}' is negative"),
        Err(_) => format!("'{text}' is not a number"),
    };
    Err(format!("{problem} (allowed: {ALLOWED})"))
}

/// How a run that writes a directory saves its progress as it goes (`run --out`, a
/// shard, a sweep's cells, and the tasks of `slurm`).
#[derive(Args, Debug, Clone, Default, PartialEq)]
#[command(next_help_heading = "Outputs")]
pub struct SaveArgs {
    /// Save what has finished into the output directory after a batch once this many
    /// seconds have passed since the start or the last save (never sooner than 20 times
    /// the last save took), so that a process killed outright (SIGKILL, a lost node)
    /// leaves an interrupted run that --resume continues (a shard's rerun, a sweep's
    /// --resume); 0 saves after every batch [default: 60]
    #[arg(long = "save-every", value_name = "SECONDS", value_parser = seconds, requires = "out")]
    pub save_every: Option<std::time::Duration>,
}

impl SaveArgs {
    /// --save-every, or its default.
    pub fn every(&self) -> std::time::Duration {
        self.save_every.unwrap_or(formation_ensemble::runner::DEFAULT_SAVE_EVERY)
    }

    /// The flag and value to hand on to a task (`slurm`), where given.
    pub fn task_args(&self) -> Option<Vec<String>> {
        self.save_every.map(|d| vec!["--save-every".to_string(), d.as_secs_f64().to_string()])
    }
}

/// A value the library parses (`value_parser = spec::<T>`: graphs, targets, initial
/// conditions, schedules, schemes, shards). Clap's message already names the option and
/// the value, so only what was wrong and what is allowed follow it, not the library's
/// whole message, which would name the option a second time.
fn spec<T: std::str::FromStr<Err = Error>>(text: &str) -> std::result::Result<T, String> {
    text.parse().map_err(|e| match e {
        Error::Invalid { problem, allowed, .. } => format!("{problem} (allowed: {allowed})"),
        other => other.to_string(),
    })
}

/// Where a scenario starts from, before the other options override it.
#[derive(Args, Debug, Clone, Default, PartialEq)]
#[command(next_help_heading = "Scenario")]
pub struct ScenarioSource {
    /// Start from a built-in scenario: paper-star or paper-circle (the paper's examples)
    #[arg(long, conflicts_with = "scenario")]
    pub preset: Option<String>,
    /// Start from a TOML scenario file (keys as the long options, e.g. t_end = 5000);
    /// options given on the command line override it
    #[arg(long)]
    pub scenario: Option<PathBuf>,
}

impl ScenarioSource {
    /// The preset, the scenario file, or the defaults.
    pub fn base(&self) -> Result<Scenario> {
        Ok(match (&self.preset, &self.scenario) {
            (Some(p), _) => Scenario::preset(p)?,
            (None, Some(f)) => Scenario::from_toml_file(f)?,
            (None, None) => Scenario::default(),
        })
    }
}

/// Where and how the paths are computed.
#[derive(Args, Debug, Clone, Default, PartialEq)]
#[command(next_help_heading = "Engine and precision")]
pub struct EngineArgs {
    /// Where to compute: auto (a hardware GPU if one is found, else the CPU), gpu (any
    /// adapter, software ones included), cpu (all cores), reference (the f64 reference
    /// integrator, slow)
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: BackendChoice,
    /// Pick the GPU adapter whose name contains this (case-insensitive); implies a GPU
    /// (with --backend auto or gpu)
    #[arg(long)]
    pub adapter: Option<String>,
    /// Arithmetic of the CPU backend: f64 runs on the CPU (auto then picks it; refused
    /// with --backend gpu or --adapter, since the GPU is always f32; f32 is refused with
    /// --backend reference, which is always f64) [default: f32]
    #[arg(long, value_enum)]
    pub precision: Option<Precision>,
    /// Paths per batch [default: the backend's: adapter limits on a GPU, 4096 on the CPU,
    /// fewer where so many checkpoints or agents would take more than 256 MiB a batch]
    #[arg(long, value_parser = whole::<u32>)]
    pub batch: Option<u32>,
    /// Worker threads for the work on the CPU: the CPU backend, the reference, the
    /// initial conditions and the statistics (results do not depend on it) [default:
    /// RAYON_NUM_THREADS where set, else every CPU this process may use]
    #[arg(long, value_parser = whole::<usize>)]
    pub threads: Option<usize>,
}

/// The most --threads takes (more than any machine's CPUs; a typo's 10^6 threads would
/// only exhaust the process).
const MAX_THREADS: usize = 4096;

impl EngineArgs {
    /// --precision, or its default (f32).
    pub fn precision(&self) -> Precision {
        self.precision.unwrap_or_default()
    }

    /// Refuses a scenario the arithmetic these options run in cannot hold (the `f32`
    /// kernels' [`formation_ensemble::kernel::check_fits_f32`]; nothing on the `f64`
    /// reference or `--precision f64`), before anything is written or run (and for a
    /// `slurm` job, which runs elsewhere, before its scripts are).
    pub fn check_fits(&self, res: &formation_ensemble::scenario::Resolved) -> anyhow::Result<()> {
        if !self.runs_f32() {
            return Ok(());
        }
        Ok(formation_ensemble::kernel::check_fits_f32(res)?)
    }

    /// True when these options run the `f32` kernels (`cpu`, `gpu` or `auto`, unless
    /// `--precision f64`).
    fn runs_f32(&self) -> bool {
        self.backend != BackendChoice::Reference && self.precision() == Precision::F32
    }

    /// What the arithmetic these options run in tells the user of `res` before it runs:
    /// on the `f32` kernels, agents of an edge that a(0) rounded to `f32` puts at one point
    /// ([`formation_ensemble::scenario::Resolved::f32_coincident_start_note`]).
    pub fn precision_note(&self, res: &formation_ensemble::scenario::Resolved) -> Option<String> {
        self.runs_f32().then(|| res.f32_coincident_start_note()).flatten()
    }

    /// Refuses a --batch of 0 and an --adapter or --precision the backend would not use
    /// ([`BackendChoice::check`]; an explicit f32 with the f64 reference), before anything
    /// is written.
    pub fn check(&self) -> anyhow::Result<()> {
        if self.batch == Some(0) {
            return Err(bad("--batch", "0".into(), "an integer ≥ 1"));
        }
        self.check_threads()?;
        if (self.backend, self.precision) == (BackendChoice::Reference, Some(Precision::F32)) {
            return Err(bad(
                "--precision",
                "f32 with --backend reference".into(),
                "f32 on --backend cpu, gpu or auto; the reference integrator is always f64",
            ));
        }
        Ok(self.backend.check(self.adapter.as_deref(), self.precision())?)
    }

    /// Refuses a --threads of 0 or past [`MAX_THREADS`].
    fn check_threads(&self) -> anyhow::Result<()> {
        match self.threads {
            Some(n) if !(1..=MAX_THREADS).contains(&n) => Err(bad(
                "--threads",
                n.to_string(),
                &format!("an integer from 1 to {MAX_THREADS}; leave it out for every CPU this process may use"),
            )),
            _ => Ok(()),
        }
    }

    /// Starts this process's worker threads as --threads asks, before any parallel work
    /// has started them (the other engine options are checked where each subcommand
    /// checks them).
    pub fn install_threads(&self) -> anyhow::Result<()> {
        self.check_threads()?;
        if let Some(n) = self.threads {
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build_global()
                .map_err(|e| anyhow::anyhow!("--threads {n}: {e}"))?;
        }
        Ok(())
    }
}

/// The examples at the end of `ensemble --help` and `ensemble run --help`.
const RUN_EXAMPLES: &str = "\
Examples:
  ensemble --paths 10000 --graph circle              the main job: the paper's circle
  ensemble --preset paper-star --out runs/star --plot
  ensemble --scenario my.toml --c2 0.0005 --dt-check
  ensemble --graph tree --agents 8 --targets random --init box:2 --dump-scenario > my.toml
  ensemble --preset paper-circle --out runs/circle --resume   continue an interrupted run

The guide: docs/guide.md";

/// The examples at the end of `ensemble sweep --help`.
const SWEEP_EXAMPLES: &str = "\
Examples:
  ensemble sweep --preset paper-star --graph star,circle --c2 1e-4..1e-1:log:13 \\
      --horizon-c2 5 --paths 500 --dt-check --out study
  ensemble sweep --preset paper-circle --dt 0.05,0.025,0.01 --scheme em,lm --out steps
  ensemble sweep ... --out study --resume          continue an interrupted sweep

A list is a,b,c; a range is lo..hi:N (evenly spaced, also lo..hi:lin:N) or lo..hi:log:N.";

/// The examples at the end of `ensemble slurm --help`.
const SLURM_EXAMPLES: &str = "\
Examples:
  ensemble slurm --preset paper-circle --paths 1e8 --shards 100 --time 02:00:00 \\
      --partition gpu --gpus-per-task 1 --backend gpu --out run --submit
  ensemble slurm --shards 13 --time 04:00:00 --out study --submit \\
      sweep --preset paper-star --graph star,circle --c2 1e-4..1e-1:log:13 --horizon-c2 5

Without --submit the two sbatch commands are printed. Cluster guide: docs/cluster.md";

#[derive(Parser, Debug)]
#[command(
    name = "ensemble",
    after_help = RUN_EXAMPLES,
    version,
    about = "Ensembles of the annealed decentralized formation-control system (X. Chen)",
    long_about = "Simulates many independent sample paths of da_i = Σ_j (u_ij dt + λ_ij dw_ij)(a_i − a_j) \
                  and reports how often, and how fast, the agents reach the target formation \
                  (Φ = Σ|a_i − b_i|² < ε).\n\nExit status: 0 success, 2 bad input, 1 anything else.",
    args_conflicts_with_subcommands = true,
    allow_negative_numbers = true
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    #[command(flatten)]
    pub run: RunArgs,
}

impl Cli {
    /// The engine options of the command that runs paths in this process (`slurm`'s are
    /// its tasks', which run elsewhere).
    pub fn engine(&self) -> Option<&EngineArgs> {
        match &self.command {
            None => Some(&self.run.engine),
            Some(Command::Run(a)) => Some(&a.engine),
            Some(Command::Verify(a)) => Some(&a.engine),
            Some(Command::Figure(a)) => Some(&a.engine),
            Some(Command::Sweep(a)) => Some(&a.engine),
            Some(Command::Adapters | Command::Plot(_) | Command::Merge(_) | Command::Slurm(_)) => {
                None
            }
        }
    }
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Run an ensemble (the default when no subcommand is given).
    #[command(after_help = RUN_EXAMPLES)]
    Run(RunArgs),
    /// Run the same paths on the chosen backend (--backend; the GPU where there is one)
    /// and on the f64 CPU reference and compare them; exits with status 1 when they
    /// disagree beyond the tolerance.
    Verify(VerifyArgs),
    /// List the GPU adapters wgpu can see.
    Adapters,
    /// Draw the figures of a run directory (written by --out): the Φ band over time,
    /// convergence against ε, first-hitting times, final Φ, and (2-D) the formation; or
    /// of a sweep directory, its plot of the probability against the swept parameter.
    Plot(PlotArgs),
    /// Reproduce the paper's Figure 1 (paper-star) or Figure 2 (paper-circle), with the
    /// ensemble's median and 5–95% band added.
    Figure(FigureArgs),
    /// Run an ensemble for every cell of a parameter grid into DIR/sweep.csv (one row per
    /// cell and ε), resumable, with a plot of the probability against the swept parameter.
    #[command(after_help = SWEEP_EXAMPLES)]
    Sweep(SweepArgs),
    /// Merge the shards of one ensemble or one sweep (directories written by --shard K/M)
    /// into OUT: for an ensemble the same summary.json, timeseries.csv, stats.json and
    /// (2-D) formation.json as one run of all paths; for a sweep its sweep.csv and plot.
    Merge(MergeArgs),
    /// Write (and with --submit, submit) a Slurm job array running the shards of an
    /// ensemble, and a merge job that runs after it succeeded.
    #[command(after_help = SLURM_EXAMPLES)]
    Slurm(SlurmArgs),
}

#[derive(Args, Debug, Clone)]
#[command(
    override_usage = "ensemble merge [OPTIONS] <OUT> <SHARDS>...\n       ensemble merge [OPTIONS] --out <OUT> <SHARDS>..."
)]
pub struct MergeArgs {
    /// Output directory, as run and sweep take it (instead of the first of PATHS)
    #[arg(long = "out", value_name = "OUT")]
    pub out: Option<PathBuf>,
    /// The output directory OUT (unless --out gives it), then the shard directories (or
    /// their shard.json files); sweep shards hold sweep.json
    #[arg(required = true, value_name = "PATHS")]
    pub paths: Vec<PathBuf>,
    /// No notices; only the merged summary
    #[arg(long)]
    pub quiet: bool,
    /// Also draw the merged ensemble's figures into OUT, as `run --plot` does (the merge
    /// of a sweep's shards always draws its plot)
    #[arg(long)]
    pub plot: bool,
    /// For sweep shards: the ε whose probability the plot shows [default: 0.01 if it is
    /// among the sweep's --eps, else the first ε]
    #[arg(long, value_parser = number("one of the thresholds ε, e.g. 0.01"))]
    pub plot_eps: Option<f64>,
    /// Leave the shards' paths.csv (--save-paths; a sweep's paths-cell-K.csv) out of the
    /// merge: only the statistics
    #[arg(long)]
    pub no_paths: bool,
    /// Replace a run of another scenario in OUT, which is refused without it
    #[arg(long)]
    pub overwrite: bool,
    #[command(flatten)]
    pub figure: FigureFlags,
}

impl MergeArgs {
    /// The output directory and the shards.
    pub fn out_and_shards(&self) -> anyhow::Result<(PathBuf, &[PathBuf])> {
        let (out, shards) = match &self.out {
            Some(out) => (out.clone(), &self.paths[..]),
            None => (self.paths[0].clone(), &self.paths[1..]),
        };
        if shards.is_empty() {
            return Err(bad(
                "merge SHARD",
                "no shard directory given".into(),
                "OUT, then one or more shard directories",
            ));
        }
        Ok((out, shards))
    }
}

#[derive(Args, Debug, Clone)]
pub struct SlurmArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Number of array tasks (shards)
    #[arg(long, help_heading = "Slurm", value_parser = whole::<u32>)]
    pub shards: u32,
    /// Directory for the scripts, the shards (shard-K) and the merged result (merged)
    #[arg(long, help_heading = "Slurm")]
    pub out: PathBuf,
    /// Slurm partition
    #[arg(long, help_heading = "Slurm")]
    pub partition: Option<String>,
    /// GPUs per array task
    #[arg(long, help_heading = "Slurm", value_parser = whole::<u32>)]
    pub gpus_per_task: Option<u32>,
    /// Time limit per task, as sbatch takes it: minutes, minutes:seconds,
    /// hours:minutes:seconds, days-hours, days-hours:minutes or days-hours:minutes:seconds
    #[arg(long, help_heading = "Slurm")]
    pub time: Option<String>,
    /// The tasks' --backend, --adapter, --precision, --batch and --threads, as `run` takes them
    #[command(flatten)]
    pub engine: EngineArgs,
    /// No notices; only what was written (and submitted)
    #[arg(long, help_heading = "Run")]
    pub quiet: bool,
    /// Submit the array and the merge job (sbatch) instead of only writing them
    #[arg(long, help_heading = "Slurm")]
    pub submit: bool,
    /// The merge job also draws the merged ensemble's figures (--format, --width,
    /// --height), as `run --plot` does (a sweep's merge always draws its plot: give its
    /// options after `sweep`)
    #[arg(long, help_heading = "Outputs")]
    pub plot: bool,
    /// Each task also writes its paths' paths.csv (as run --save-paths does), which the
    /// merge job joins into merged/paths.csv (for a sweep: each cell's paths-cell-K.csv,
    /// copied into merged/)
    #[arg(long, help_heading = "Outputs")]
    pub save_paths: bool,
    /// The tasks' --save-every, as `run` and `sweep` take it
    #[command(flatten)]
    pub save: SaveArgs,
    #[command(flatten)]
    pub figure: FigureFlags,
    /// Shard a sweep instead of one ensemble
    #[command(subcommand)]
    pub job: Option<SlurmJobArgs>,
}

#[derive(Subcommand, Debug, Clone)]
pub enum SlurmJobArgs {
    /// Shard a sweep: `ensemble slurm --shards M --out DIR [slurm options] sweep [sweep
    /// options]`; each task runs the cells k with k mod M = K, the merge job joins them
    /// into DIR/merged/sweep.csv and draws the plot. The sweep's own --out, --shard,
    /// --resume, --max-cells, --backend and --quiet are set by the tasks; --adapter,
    /// --precision, --batch, --threads, --save-paths and --save-every go before or after
    /// `sweep`, not both.
    Sweep {
        /// The options of `ensemble sweep`
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
}

/// `ensemble sweep`'s options on their own, to check a sweep handed to `ensemble slurm`.
#[derive(Parser, Debug)]
#[command(name = "ensemble sweep")]
pub struct SweepCli {
    #[command(flatten)]
    pub args: SweepArgs,
}

/// A sweep: the base scenario, and lists or ranges for the swept parameters. A list is
/// `a,b,c`; a range is `lo..hi:N`, `lo..hi:lin:N` or `lo..hi:log:N`.
#[derive(Args, Debug, Clone)]
pub struct SweepArgs {
    #[command(flatten)]
    pub source: ScenarioSource,
    /// Paths per cell [default: the base's]
    #[arg(long, help_heading = "Base scenario", value_parser = parse_paths)]
    pub paths: Option<u64>,
    /// Seed of every cell (common random numbers) [default: the base's]
    #[arg(long, help_heading = "Base scenario", value_parser = whole::<u64>)]
    pub seed: Option<u64>,
    /// Thresholds ε [default: the base's]
    #[arg(long, help_heading = "Base scenario", value_delimiter = ',', value_parser = threshold)]
    pub eps: Option<Vec<f64>>,
    /// Number of Φ checkpoints after t = 0 in every cell [default: the base's]
    #[arg(long, help_heading = "Base scenario", value_parser = whole::<u32>)]
    pub checkpoints: Option<u32>,
    /// Initial condition of the base (e.g. gaussian:0.5, to sweep --init-spread)
    #[arg(long, help_heading = "Base scenario", value_parser = spec::<InitSpec>)]
    pub init: Option<InitSpec>,
    /// Targets of the base
    #[arg(long, help_heading = "Base scenario", value_parser = spec::<TargetSpec>)]
    pub targets: Option<TargetSpec>,
    /// Seed of the random tree and random targets in every cell [default: the base's]
    #[arg(long = "graph-seed", help_heading = "Base scenario", value_parser = whole::<u64>)]
    pub graph_seed: Option<u64>,
    /// Shift a file's a(0) onto the targets' centroid instead of refusing a mismatch
    #[arg(long, help_heading = "Base scenario")]
    pub recentre: bool,
    /// Graphs to sweep, e.g. star,circle
    #[arg(long, help_heading = "Swept parameters")]
    pub graph: Option<String>,
    /// Numbers of agents N to sweep, e.g. 5,10,20
    #[arg(long, help_heading = "Swept parameters")]
    pub agents: Option<String>,
    /// Space dimensions n to sweep, e.g. 1,2,3
    #[arg(long, help_heading = "Swept parameters")]
    pub dim: Option<String>,
    /// Cooling schedules to sweep, e.g. none,exp
    #[arg(long, help_heading = "Swept parameters")]
    pub schedule: Option<String>,
    /// Noise levels c1 to sweep, e.g. 0.25,0.5,1
    #[arg(long, help_heading = "Swept parameters")]
    pub c1: Option<String>,
    /// Cooling rates c2 to sweep, e.g. 1e-4..1e-1:log:13
    #[arg(long, help_heading = "Swept parameters")]
    pub c2: Option<String>,
    /// Initial-condition spreads to sweep (σ of a gaussian a(0), half-width of a box), e.g.
    /// 0.1..1:4
    #[arg(long = "init-spread", help_heading = "Swept parameters")]
    pub init_spread: Option<String>,
    /// Step lengths dt to sweep (each cell runs at one dt), e.g. 0.01,0.005,0.0025
    #[arg(long, help_heading = "Swept parameters")]
    pub dt: Option<String>,
    /// Time-stepping schemes to sweep, e.g. em,lm,heun
    #[arg(long, help_heading = "Swept parameters")]
    pub scheme: Option<String>,
    /// Horizons T to sweep, e.g. 2500,5000
    #[arg(long = "t-end", help_heading = "Swept parameters", conflicts_with = "horizon_c2")]
    pub t_end: Option<String>,
    /// Horizon T = K/c2 in every cell (the noise falls to c1·e^−K), e.g. 5
    #[arg(long = "horizon-c2", help_heading = "Swept parameters", value_parser = number("a finite number > 0, e.g. 5"))]
    pub horizon_c2: Option<f64>,
    /// Output directory (sweep.csv, and the plot sweep_plot.png/.svg/.csv)
    #[arg(long, help_heading = "Outputs")]
    pub out: PathBuf,
    /// Continue the sweep in --out, skipping cells already in sweep.csv
    #[arg(long, help_heading = "Outputs")]
    pub resume: bool,
    /// Also run every cell at dt/2 (same seed) and record in sweep.csv whether its
    /// probabilities moved beyond their 95% intervals (costs twice the sweep again)
    #[arg(long, help_heading = "Outputs")]
    pub dt_check: bool,
    /// Also write each cell's paths.csv (one row per path, as run --save-paths) as
    /// paths-cell-K.csv; with --resume a finished cell without one runs again
    #[arg(long, help_heading = "Outputs")]
    pub save_paths: bool,
    /// Stop after this many newly run cells (to split a long sweep into sessions)
    #[arg(long, help_heading = "Outputs", value_parser = whole::<usize>)]
    pub max_cells: Option<usize>,
    /// On a GPU, run up to this many consecutive cells that differ only in c1, c2 or the
    /// initial spread in one dispatch (the same numbers as one at a time) [default: on a
    /// hardware GPU enough cells for 2^18 paths per dispatch, at most 64; else 1]
    #[arg(long, help_heading = "Engine and precision", value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub cells_per_dispatch: Option<u32>,
    /// Run only the cells k with k mod M = K (for a job array; `ensemble merge` joins them)
    #[arg(long, help_heading = "Outputs", value_parser = spec::<formation_ensemble::shard::ShardSpec>)]
    pub shard: Option<formation_ensemble::shard::ShardSpec>,
    /// The ε whose probability the plot shows [default: 0.01 if it is among --eps, else the first ε]
    #[arg(long, help_heading = "Outputs", value_parser = number("one of the thresholds ε, e.g. 0.01"))]
    pub plot_eps: Option<f64>,
    #[command(flatten)]
    pub engine: EngineArgs,
    /// No progress bar and no notices
    #[arg(long, help_heading = "Run")]
    pub quiet: bool,
    #[command(flatten)]
    pub save: SaveArgs,
    #[command(flatten)]
    pub figure: FigureFlags,
}

/// The figure options every subcommand that draws takes (`plot`, `figure`, `sweep`,
/// `run --plot`, `merge`).
#[derive(Args, Debug, Clone, PartialEq)]
#[command(next_help_heading = "Figures")]
pub struct FigureFlags {
    /// Image format(s)
    #[arg(long, value_enum, default_value_t = FigureOptions::default().format)]
    pub format: formation_ensemble::plot::Format,
    /// Width in pixels
    #[arg(long, value_parser = whole::<u32>, default_value_t = FigureOptions::default().width)]
    pub width: u32,
    /// Height in pixels
    #[arg(long, value_parser = whole::<u32>, default_value_t = FigureOptions::default().height)]
    pub height: u32,
}

impl Default for FigureFlags {
    /// The flags' defaults, those of [`FigureOptions`].
    fn default() -> Self {
        let o = FigureOptions::default();
        FigureFlags { format: o.format, width: o.width, height: o.height }
    }
}

impl FigureFlags {
    /// Refuses figure options given to a command that will draw nothing (`what` names
    /// the flag that would make it draw, e.g. "--plot").
    pub fn check_used(&self, draws: bool, what: &str) -> Result<()> {
        if !draws && *self != FigureFlags::default() {
            return Err(bad(
                "--format/--width/--height",
                format!("given without {what}"),
                &format!("with {what}, which draws the figures"),
            ));
        }
        Ok(())
    }

    pub fn options(&self) -> Result<FigureOptions> {
        if !(100..=8000).contains(&self.width) || !(100..=8000).contains(&self.height) {
            return Err(bad(
                "--width/--height",
                format!("{}×{}", self.width, self.height),
                "100 ..= 8000 pixels each",
            ));
        }
        Ok(FigureOptions { width: self.width, height: self.height, format: self.format })
    }
}

#[derive(Args, Debug, Clone)]
pub struct PlotArgs {
    /// The directory: the --out of a run, a merge or a sweep (a sweep's may be
    /// unfinished or one shard of it)
    pub dir: PathBuf,
    /// No notices; only the list of files drawn
    #[arg(long)]
    pub quiet: bool,
    /// For a sweep: the ε whose probability the plot shows [default: 0.01 if it is among
    /// the sweep's --eps, else the first ε]
    #[arg(long, value_parser = number("one of the thresholds ε, e.g. 0.01"))]
    pub plot_eps: Option<f64>,
    #[command(flatten)]
    pub figure: FigureFlags,
}

#[derive(Args, Debug, Clone)]
pub struct FigureArgs {
    /// paper-star (Figure 1) or paper-circle (Figure 2)
    pub name: String,
    /// Paths of the ensemble behind the band
    #[arg(long, value_parser = parse_paths, default_value_t = 1000)]
    pub paths: u64,
    /// Step length
    #[arg(long, default_value_t = 0.005, value_parser = number("a finite number > 0, e.g. 0.005"))]
    pub dt: f64,
    /// Time-stepping scheme: em, lm, heun, lm-heun
    #[arg(long, default_value = "em", value_parser = spec::<Scheme>)]
    pub scheme: Scheme,
    /// Seed
    #[arg(long, value_parser = whole::<u64>, default_value_t = 1)]
    pub seed: u64,
    /// Where to write NAME.png/.svg and NAME.csv
    #[arg(long, default_value = ".")]
    pub out: PathBuf,
    #[command(flatten)]
    pub engine: EngineArgs,
    /// No progress bar and no notices
    #[arg(long)]
    pub quiet: bool,
    #[command(flatten)]
    pub figure: FigureFlags,
}

#[derive(Args, Debug, Clone)]
pub struct VerifyArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    #[command(flatten)]
    pub engine: EngineArgs,
    /// No progress bar and no notices; only the report
    #[arg(long, help_heading = "Run")]
    pub quiet: bool,
    /// auto: pathwise when no reference path nears a collision, else distribution;
    /// pathwise: every path's Φ within --tolerance of the reference; distribution:
    /// convergence fractions within each other's 95% intervals and a KS test on final Φ
    #[arg(long, help_heading = "Comparison", value_enum, default_value = "auto")]
    pub mode: formation_ensemble::verify::CheckMode,
    /// Largest relative deviation of Φ per path and checkpoint in pathwise mode
    #[arg(long, help_heading = "Comparison", default_value_t = 2e-4, value_parser = number("a finite number > 0, e.g. 2e-4"))]
    pub tolerance: f64,
    /// Level of the Kolmogorov–Smirnov test in distribution mode
    #[arg(long, help_heading = "Comparison", default_value_t = 0.01, value_parser = number("a level in (0, 1), e.g. 0.01"))]
    pub ks_alpha: f64,
}

/// Options that define the scenario; every one defaults to the paper's setting.
#[derive(Args, Debug, Clone, Default, PartialEq)]
#[command(next_help_heading = "Scenario")]
pub struct ScenarioArgs {
    /// Number of sample paths [default: 1000; the presets: 10000]
    #[arg(long, value_parser = parse_paths)]
    pub paths: Option<u64>,
    /// Interaction graph: star, circle, path, complete, tree (random, from --graph-seed), or
    /// file:PATH (an edge list, `i j` per line, 0-based, # comments) [default: circle]
    #[arg(long, value_parser = spec::<GraphSpec>)]
    pub graph: Option<GraphSpec>,
    /// Number of agents N ≥ 2 (3 for a circle) [default: 5; a file graph takes its own]
    #[arg(long, value_parser = whole::<usize>)]
    pub agents: Option<usize>,
    /// Space dimension n: 1, 2 or 3 [default: that of the targets; 2 for paper and polygon]
    #[arg(long, value_parser = whole::<usize>)]
    pub dim: Option<usize>,
    /// Targets b: paper (the paper's five), polygon[:RADIUS] (regular, 2-D),
    /// random[:SCALE] (normals, centroid 0), file:PATH (N lines of n numbers) [default: paper]
    #[arg(long, value_parser = spec::<TargetSpec>)]
    pub targets: Option<TargetSpec>,
    /// Initial condition a(0): paper (eq. INIT1), gaussian[:SIGMA] (targets plus noise, per
    /// path), box[:HALF] (uniform, per path), file:PATH (N lines of n numbers) [default: paper]
    #[arg(long, value_parser = spec::<InitSpec>)]
    pub init: Option<InitSpec>,
    /// Shift a file's a(0) onto the targets' centroid instead of refusing a mismatch
    #[arg(long)]
    pub recentre: bool,
    #[command(flatten)]
    pub source: ScenarioSource,
    /// Noise level c1 ≥ 0 [default: 0.5]
    #[arg(long, value_parser = number("a finite number ≥ 0, e.g. 0.5"))]
    pub c1: Option<f64>,
    /// Cooling rate c2 ≥ 0 [default: 0.001]
    #[arg(long, value_parser = number("a finite number ≥ 0, e.g. 0.001"))]
    pub c2: Option<f64>,
    /// Cooling schedule σ(t): exp (c1·exp(−c2·t), the paper's), none (deterministic),
    /// constant (c1), log (c1/sqrt(ln(e + c2·t))) [default: exp]
    #[arg(long, value_parser = spec::<Schedule>)]
    pub schedule: Option<Schedule>,
    /// Horizon T > 0 [default: 5000]
    #[arg(long = "t-end", value_parser = number("a finite number > 0, e.g. 5000"))]
    pub t_end: Option<f64>,
    /// Step length dt > 0 [default: 0.005, ten times finer than the paper's 0.05]
    #[arg(long, value_parser = number("a finite number > 0, e.g. 0.005"))]
    pub dt: Option<f64>,
    /// Time-stepping scheme: em (Euler–Maruyama), lm (Leimkuhler–Matthews noise
    /// averaging), heun (trapezoidal drift), lm-heun (both) [default: em]
    #[arg(long, value_parser = spec::<Scheme>)]
    pub scheme: Option<Scheme>,
    /// Number of Φ checkpoints after t = 0: Φ is recorded every ⌊steps/CHECKPOINTS⌋ steps
    /// and at T, at most once per step (more records every step) [default: 100]
    #[arg(long, value_parser = whole::<u32>)]
    pub checkpoints: Option<u32>,
    /// Seed of all random streams [default: 1]
    #[arg(long, value_parser = whole::<u64>)]
    pub seed: Option<u64>,
    /// Seed of the random tree and random targets [default: --seed]
    #[arg(long = "graph-seed", value_parser = whole::<u64>)]
    pub graph_seed: Option<u64>,
    /// Convergence thresholds ε, comma-separated [default: 0.1,0.01,0.001]
    #[arg(long, value_delimiter = ',', value_parser = threshold)]
    pub eps: Option<Vec<f64>>,
    /// Edge length below which a near-collision is recorded [default: 0.05]
    #[arg(long = "collision-threshold", value_parser = number("a finite number > 0, e.g. 0.05"))]
    pub collision_threshold: Option<f64>,
    /// Relative tolerance of the adaptive (Dormand–Prince 5(4)) deterministic baseline;
    /// the absolute tolerance is 1% of it [default: 1e-8]
    #[arg(long, value_parser = number("a number in (0, 1), e.g. 1e-8"))]
    pub rtol: Option<f64>,
}

impl ScenarioArgs {
    /// Defaults, then the preset or scenario file, then the command line.
    pub fn scenario(&self) -> Result<Scenario> {
        let mut s = self.source.base()?;
        macro_rules! set {
            ($($f:ident),*) => { $( if let Some(v) = self.$f.clone() { s.$f = v; } )* };
        }
        set!(
            paths,
            graph,
            targets,
            init,
            c1,
            c2,
            schedule,
            t_end,
            dt,
            scheme,
            checkpoints,
            seed,
            eps,
            collision_threshold,
            rtol
        );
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
pub struct RunArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    #[command(flatten)]
    pub engine: EngineArgs,
    /// Directory for summary.json and timeseries.csv (created if missing)
    #[arg(long, help_heading = "Outputs")]
    pub out: Option<PathBuf>,
    /// Also write paths.csv (one row per path) to --out (with --shard the shard's paths,
    /// which `ensemble merge` joins into one)
    #[arg(long, help_heading = "Outputs", requires = "out")]
    pub save_paths: bool,
    /// Also draw the run's figures into --out (--format, --width, --height), as `ensemble
    /// plot` does
    #[arg(long, help_heading = "Outputs", requires = "out")]
    pub plot: bool,
    /// Run only shard K of M (paths split into M contiguous slices) and write its
    /// statistics to --out/shard.json for `ensemble merge`; K is e.g. $SLURM_ARRAY_TASK_ID
    #[arg(long, help_heading = "Outputs", requires = "out", conflicts_with_all = ["plot", "dt_check"], value_parser = spec::<formation_ensemble::shard::ShardSpec>)]
    pub shard: Option<formation_ensemble::shard::ShardSpec>,
    /// Continue the interrupted run in --out (the same options): run only the paths it
    /// had not finished and write what one run of every path writes; a complete run
    /// there is kept, a larger --paths adds paths to it (its paths are the first of the
    /// larger run), and no run there runs every path
    #[arg(long, help_heading = "Outputs", requires = "out", conflicts_with = "shard")]
    pub resume: bool,
    /// Replace a run of another scenario in --out, which is refused without it (its
    /// files, paths.csv included, would be deleted)
    #[arg(long, help_heading = "Outputs", requires = "out", conflicts_with = "resume")]
    pub overwrite: bool,
    /// Print the fully resolved scenario as TOML and exit
    #[arg(long, help_heading = "Run")]
    pub dump_scenario: bool,
    /// Also run the scenario at dt/2 (same seed) and report whether the convergence
    /// probabilities move beyond their 95% intervals (costs twice the run again)
    #[arg(long, help_heading = "Run")]
    pub dt_check: bool,
    /// No progress bar and no notices; only the summary
    #[arg(long, help_heading = "Run")]
    pub quiet: bool,
    #[command(flatten)]
    pub save: SaveArgs,
    #[command(flatten)]
    pub figure: FigureFlags,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn joined(args: &[&str]) -> Vec<String> {
        with_negative_values_joined(args).into_iter().map(|a| a.into_string().unwrap()).collect()
    }

    #[test]
    fn a_negative_value_is_joined_to_its_long_option_and_nothing_else_moves() {
        assert_eq!(
            joined(&[
                "ensemble", "sweep", "--c2", "-1..1:3", "--quiet", "--c1", "-.5", "--eps",
                "-0.1,0.2"
            ]),
            ["ensemble", "sweep", "--c2=-1..1:3", "--quiet", "--c1=-.5", "--eps=-0.1,0.2"]
        );
        assert_eq!(
            joined(&["ensemble", "--c1", "-inf", "--t-end", "-NaN"]),
            ["ensemble", "--c1=-inf", "--t-end=-NaN"]
        );
        // Not negative numbers: options, an option's own `=` value, a short option, and
        // anything after `--`.
        let kept = [
            "ensemble", "--eps", "--paths", "10", "--dt=-1", "-h", "--seed", "-x", "--", "--c1",
            "-1",
        ];
        assert_eq!(joined(&kept), kept);
    }

    #[test]
    fn figure_flags_default_to_the_figure_options_defaults() {
        // clap's default values and the Default impl that check_used compares with.
        let cli = Cli::try_parse_from(["ensemble", "plot", "dir"]).unwrap();
        let Some(Command::Plot(plot)) = cli.command else { panic!("not a plot") };
        assert_eq!(plot.figure, FigureFlags::default());
        let o = plot.figure.options().unwrap();
        assert_eq!(
            (o.width, o.height, o.format),
            (900, 560, formation_ensemble::plot::Format::Both)
        );
        assert_eq!(
            Cli::try_parse_from(["ensemble", "--paths", "5"]).unwrap().run.figure,
            FigureFlags::default()
        );
        assert!(FigureFlags::default().check_used(false, "--plot").is_ok());
        let svg =
            FigureFlags { format: formation_ensemble::plot::Format::Svg, ..FigureFlags::default() };
        assert!(svg.check_used(true, "--plot").is_ok());
        assert!(svg
            .check_used(false, "--plot")
            .unwrap_err()
            .to_string()
            .contains("given without --plot"));
    }

    #[test]
    fn save_every_takes_seconds_from_zero_and_says_what_it_allows() {
        let every = |args: &[&str]| {
            Cli::try_parse_from([&["ensemble", "--out", "d"], args].concat())
                .map(|c| c.run.save.every())
        };
        // Only a run that writes a directory saves into it.
        let e = Cli::try_parse_from(["ensemble", "--save-every", "5"]).unwrap_err().to_string();
        assert!(e.contains("--out"), "{e}");
        assert_eq!(every(&[]).unwrap(), formation_ensemble::runner::DEFAULT_SAVE_EVERY);
        assert_eq!(
            formation_ensemble::runner::DEFAULT_SAVE_EVERY,
            std::time::Duration::from_secs(60),
            "the help says 60"
        );
        assert_eq!(every(&["--save-every", "0"]).unwrap(), std::time::Duration::ZERO);
        assert_eq!(
            every(&["--save-every", "2.5"]).unwrap(),
            std::time::Duration::from_millis(2500)
        );
        for (v, says) in [
            ("-1", "is negative"),
            ("x", "is not a number"),
            ("NaN", "is not a number"),
            ("inf", "more seconds than"),
        ] {
            let e = every(&["--save-every", v]).unwrap_err().to_string();
            assert!(e.contains(says) && e.contains("allowed: a number of seconds ≥ 0"), "{v}: {e}");
        }
        let sweep = SweepCli::try_parse_from(["ensemble sweep", "--out", "d", "--save-every", "5"])
            .unwrap();
        assert_eq!(sweep.args.save.every(), std::time::Duration::from_secs(5));
        assert_eq!(
            sweep.args.save.task_args(),
            Some(vec!["--save-every".to_string(), "5".to_string()])
        );
        assert_eq!(SaveArgs::default().task_args(), None);
    }

    #[test]
    fn joined_negative_values_reach_the_options_checks() {
        let cli = Cli::try_parse_from(with_negative_values_joined([
            "ensemble", "run", "--c2", "-1", "--eps", "-0.1,0.2",
        ]))
        .unwrap();
        let Some(Command::Run(run)) = cli.command else { panic!("not a run") };
        assert_eq!(run.scenario.c2, Some(-1.0));
        assert_eq!(run.scenario.eps, Some(vec![-0.1, 0.2]));
        let sweep = SweepCli::try_parse_from(with_negative_values_joined([
            "ensemble sweep",
            "--out",
            "d",
            "--c2",
            "-1..1:3",
        ]))
        .unwrap();
        assert_eq!(sweep.args.c2.as_deref(), Some("-1..1:3"));
    }
}
