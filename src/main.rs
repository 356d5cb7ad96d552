//! `ensemble`: the command line. Errors in the input exit with status 2 and a message
//! naming the option; anything else that fails exits with status 1.

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use formation_ensemble::ensemble::{deterministic_baselines, run_reference, Summary};
use formation_ensemble::gpu::{AdapterChoice, GpuContext};
use formation_ensemble::model::{GraphSpec, InitSpec, Schedule, TargetSpec};
use formation_ensemble::scenario::{Resolved, Scenario};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(
    name = "ensemble",
    version,
    about = "Ensembles of the annealed decentralized formation-control system (X. Chen)",
    long_about = "Simulates many independent sample paths of da_i = Σ_j (u_ij dt + λ_ij dw_ij)(a_i − a_j) \
                  and reports how often, and how fast, the agents reach the target formation \
                  (Φ = Σ|a_i − b_i|² < ε).",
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
#[derive(Args, Debug, Clone, Default)]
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
    /// Step length dt > 0 [default: 0.05]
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
}

impl ScenarioArgs {
    fn scenario(&self) -> Scenario {
        let mut s = Scenario::default();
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
            checkpoints,
            seed,
            eps,
            collision_threshold
        );
        if self.agents.is_some() {
            s.agents = self.agents;
        }
        if self.dim.is_some() {
            s.dim = self.dim;
        }
        if self.graph_seed.is_some() {
            s.graph_seed = self.graph_seed;
        }
        if let InitSpec::File { recentre, .. } = &mut s.init {
            *recentre = self.recentre;
        }
        s
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
enum BackendArg {
    #[default]
    Auto,
    Gpu,
    Cpu,
    Reference,
}

#[derive(Args, Debug, Clone, Default)]
struct RunArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    /// Where to compute: auto (a hardware GPU if one is found, else the CPU), gpu (any
    /// adapter, software ones included), cpu (the f32 kernels on all cores), reference
    /// (the f64 reference integrator, slow)
    #[arg(long, value_enum, default_value = "auto")]
    backend: BackendArg,
    /// Pick the GPU adapter whose name contains this (case-insensitive); implies a GPU
    #[arg(long)]
    adapter: Option<String>,
    /// Directory for output files
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print only the summary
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
    };
    if let Err(e) = result {
        let bad_input = e
            .downcast_ref::<formation_ensemble::Error>()
            .is_some_and(|e| e.is_bad_input());
        eprintln!("error: {e:#}");
        std::process::exit(if bad_input { 2 } else { 1 });
    }
}

fn adapters() -> Result<()> {
    let list = formation_ensemble::gpu::context::list_adapters();
    if list.is_empty() {
        println!(
            "no adapters: {}",
            formation_ensemble::gpu::context::NO_ADAPTER_HELP
        );
    }
    for a in list {
        println!("{}", formation_ensemble::gpu::context::describe_adapter(&a));
    }
    Ok(())
}

/// The engine chosen by --backend/--adapter.
enum Engine {
    Gpu(Box<GpuContext>),
    Cpu,
    Reference,
}

fn choose_engine(backend: BackendArg, adapter: &Option<String>, quiet: bool) -> Result<Engine> {
    let want_gpu = backend == BackendArg::Gpu || adapter.is_some();
    match backend {
        BackendArg::Reference => Ok(Engine::Reference),
        BackendArg::Cpu if adapter.is_none() => Ok(Engine::Cpu),
        BackendArg::Auto if !want_gpu => match GpuContext::new(&AdapterChoice {
            name: None,
            allow_software: false,
        }) {
            Ok(ctx) => Ok(Engine::Gpu(Box::new(ctx))),
            Err(e) => {
                if !quiet {
                    eprintln!(
                        "note: no hardware GPU adapter ({}); running on the CPU",
                        first_line(&e.to_string())
                    );
                }
                Ok(Engine::Cpu)
            }
        },
        _ => Ok(Engine::Gpu(Box::new(GpuContext::new(&AdapterChoice {
            name: adapter.clone(),
            allow_software: true,
        })?))),
    }
}

fn first_line(s: &str) -> &str {
    s.split(". ").next().unwrap_or(s)
}

fn run(args: &RunArgs) -> Result<()> {
    let res = args.scenario.scenario().resolve()?;
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir)?;
    }
    if res.system.cooling.is_deterministic() {
        return run_deterministic(&res);
    }
    let engine = choose_engine(args.backend, &args.adapter, args.quiet)?;
    let start = Instant::now();
    let (outcomes, backend) = match &engine {
        Engine::Reference => (run_reference(&res), "cpu-reference (f64)".to_string()),
        Engine::Cpu => {
            let mut outcomes = Vec::new();
            formation_ensemble::cpu::backend::run_paths(
                &res,
                0,
                res.scenario.paths as u32,
                formation_ensemble::cpu::backend::CPU_BATCH_PATHS,
                formation_ensemble::cpu::backend::Precision::F32,
                &|_| true,
                &mut |b| {
                    outcomes.extend(formation_ensemble::ensemble::outcomes_from_batch(&res, &b));
                    Ok(())
                },
            )?;
            (
                outcomes,
                format!("cpu (f32, {} threads)", rayon::current_num_threads()),
            )
        }
        Engine::Gpu(ctx) => {
            if !args.quiet {
                eprintln!("adapter: {}", ctx.describe());
            }
            let (outcomes, info) =
                formation_ensemble::ensemble::run_gpu(ctx, &res, &Default::default(), &mut |_| {
                    true
                })?;
            (
                outcomes,
                format!(
                    "gpu {} ({:?} kernel, {} batch(es))",
                    ctx.describe(),
                    info.kernel,
                    info.batches
                ),
            )
        }
    };
    let wall = start.elapsed().as_secs_f64();
    let summary =
        Summary::from_outcomes(&outcomes, &res.record.eps, res.record.collision_threshold);
    print_summary(&res, &summary, wall, &backend);
    if let Some(a0) = fixed_init(&res) {
        print_baselines(&res, &a0);
    }
    Ok(())
}

fn fixed_init(res: &Resolved) -> Option<Vec<f64>> {
    match &res.init {
        formation_ensemble::model::InitialCondition::Fixed(a) => Some(a.clone()),
        _ => None,
    }
}

fn describe(res: &Resolved) -> String {
    let s = &res.scenario;
    format!(
        "graph {} (N = {}, |E| = {}), n = {}, targets {}, init {}, schedule {} (c1 = {}, c2 = {}), T = {}, dt = {}, seed {}",
        res.system.graph.name(),
        res.system.n_agents(),
        res.system.graph.n_edges(),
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

fn print_summary(res: &Resolved, s: &Summary, wall: f64, backend: &str) {
    println!("{}", describe(res));
    let path_steps = s.paths as f64 * res.grid.steps as f64;
    println!(
        "{} paths, {} failed; backend {backend}; wall {:.2} s ({:.3e} path-steps/s)",
        s.paths,
        s.failed,
        wall,
        path_steps / wall.max(1e-9)
    );
    for c in &s.convergence {
        let hits = match c.hit_time_quantiles {
            Some([a, b, d]) => format!("first Φ < ε at t = {a:.1} / {b:.1} / {d:.1} (10/50/90%)"),
            None => "never reached".into(),
        };
        println!(
            "  ε = {:<8} converged {:>7} ({:.4}, 95% CI {:.4}–{:.4}); {}",
            c.eps, c.converged, c.probability, c.wilson95.0, c.wilson95.1, hits
        );
    }
    let q = s.final_phi_quantiles;
    println!(
        "  final Φ: min {:.3e}, 5% {:.3e}, 25% {:.3e}, median {:.3e}, 75% {:.3e}, 95% {:.3e}, max {:.3e}",
        q[0], q[1], q[2], q[3], q[4], q[5], q[6]
    );
    println!(
        "  near-collisions (an edge shorter than {}): {} of {} paths; minimum edge length 5/50/95%: {:.2e} / {:.2e} / {:.2e}",
        res.record.collision_threshold,
        s.near_collision_paths,
        s.paths - s.failed,
        s.min_edge_quantiles[0],
        s.min_edge_quantiles[1],
        s.min_edge_quantiles[2]
    );
}

fn print_baselines(res: &Resolved, a0: &[f64]) {
    println!("deterministic system (no noise) from the same a(0):");
    let mut any_collision = false;
    for (name, r) in deterministic_baselines(res, a0) {
        any_collision |= r.near_collision_count > 0;
        println!(
            "  {name:<7} settles at Φ = {:.6} (min edge length {:.2e}, {} near-collision(s){})",
            r.final_phi,
            r.min_edge_length,
            r.near_collision_count,
            if r.failed { ", FAILED" } else { "" }
        );
        for c in r.near_collisions.iter().take(8) {
            println!(
                "          edge {} = ({}, {}) came within {:.2e} at t = {:.3}",
                c.edge, c.agents.0, c.agents.1, c.length, c.time
            );
        }
    }
    if any_collision {
        println!(
            "  note: the deterministic paths passed near-collisions, where the vector field is \
             discontinuous and the continuation is not unique; the plateau depends on the integrator."
        );
    }
}

fn run_deterministic(res: &Resolved) -> Result<()> {
    println!("{}", describe(res));
    match fixed_init(res) {
        Some(a0) => print_baselines(res, &a0),
        None => {
            // Each path has its own a(0): integrate each deterministically (RK4).
            let mut outcomes = Vec::new();
            for p in 0..res.scenario.paths as u32 {
                let a0 = res.init.sample(&res.system.targets, res.scenario.seed, p);
                let r = formation_ensemble::cpu::reference::integrate_fixed(
                    &res.system,
                    &a0,
                    formation_ensemble::cpu::reference::FixedMethod::Rk4,
                    &res.grid,
                    &res.record,
                );
                outcomes.push(formation_ensemble::ensemble::PathOutcome::from(&r));
            }
            let s =
                Summary::from_outcomes(&outcomes, &res.record.eps, res.record.collision_threshold);
            print_summary(res, &s, f64::NAN, "cpu-reference (f64, RK4)");
        }
    }
    Ok(())
}

fn verify(args: &VerifyArgs) -> Result<()> {
    use formation_ensemble::verify::{compare, reference_records, VerifyOptions};
    let res = args.scenario.scenario().resolve()?;
    let ctx = GpuContext::new(&AdapterChoice {
        name: args.adapter.clone(),
        allow_software: true,
    })?;
    println!("{}", describe(&res));
    println!("adapter: {}", ctx.describe());
    let n = res.scenario.paths as u32;
    let mut batches = Vec::new();
    formation_ensemble::gpu::engine::run_paths(
        &ctx,
        &res,
        0,
        n,
        &Default::default(),
        &mut |_| true,
        &mut |b| {
            batches.push(b);
            Ok(())
        },
    )?;
    let reference = reference_records(&res, 0, n);
    let opts = VerifyOptions {
        mode: args.mode,
        path_tolerance: args.tolerance,
        ks_alpha: args.ks_alpha,
    };
    let report = compare(&res, &batches, &reference, &opts);
    let words = formation_ensemble::verify::philox_check(&ctx, &res)?;
    println!("check: {:?} ({})", report.mode, report.reason);
    println!(
        "raw Philox words of the run: {} of {} bit-identical",
        words.0 - words.1,
        words.0
    );
    println!("relative deviation of Φ per path (GPU f32 vs CPU f64):");
    println!("  {:>10}  {:>10}  {:>10}", "t", "max", "median");
    let step = (report.times.len() / 10).max(1);
    let last = report.times.len() - 1;
    let rows = (0..last).step_by(step).chain(std::iter::once(last));
    for k in rows {
        println!(
            "  {:>10.2}  {:>10.3e}  {:>10.3e}",
            report.times[k], report.max_rel[k], report.median_rel[k]
        );
    }
    println!(
        "  minimum edge length: max relative deviation {:.3e}",
        report.min_edge_max_rel
    );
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
    println!(
        "  final Φ: Kolmogorov–Smirnov D = {:.4}, p = {:.3}",
        report.ks.0, report.ks.1
    );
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
        anyhow::bail!(
            "GPU and CPU disagree beyond the tolerance ({} problem(s))",
            failures.len()
        )
    }
}
