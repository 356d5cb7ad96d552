//! `ensemble`: the command line. Errors in the input exit with status 2 and a message
//! naming the option; anything else that fails exits with status 1.

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use formation_ensemble::ensemble::{deterministic_baselines, run_reference, Summary};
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

#[derive(Args, Debug, Clone, Default)]
struct RunArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    /// Where to compute: cpu (the f64 reference, for now) [default: cpu]
    #[arg(long, default_value = "cpu")]
    backend: String,
    /// Directory for output files
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print only the summary
    #[arg(long)]
    quiet: bool,
}

fn main() {
    let cli = Cli::parse();
    let args = match cli.command {
        Some(Command::Run(a)) => a,
        None => cli.run,
    };
    if let Err(e) = run(&args) {
        let bad_input = e
            .downcast_ref::<formation_ensemble::Error>()
            .is_some_and(|e| e.is_bad_input());
        eprintln!("error: {e:#}");
        std::process::exit(if bad_input { 2 } else { 1 });
    }
}

fn run(args: &RunArgs) -> Result<()> {
    if args.backend != "cpu" {
        return Err(formation_ensemble::Error::invalid(
            "--backend",
            format!("'{}'", args.backend),
            "cpu",
        )
        .into());
    }
    let res = args.scenario.scenario().resolve()?;
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir)?;
    }
    if res.system.cooling.is_deterministic() {
        return run_deterministic(&res);
    }
    let start = Instant::now();
    if !args.quiet {
        eprintln!(
            "running {} paths × {} steps on the CPU reference (f64)…",
            res.scenario.paths, res.grid.steps
        );
    }
    let outcomes = run_reference(&res);
    let wall = start.elapsed().as_secs_f64();
    let summary =
        Summary::from_outcomes(&outcomes, &res.record.eps, res.record.collision_threshold);
    print_summary(&res, &summary, wall);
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

fn print_summary(res: &Resolved, s: &Summary, wall: f64) {
    println!("{}", describe(res));
    let path_steps = s.paths as f64 * res.grid.steps as f64;
    println!(
        "{} paths, {} failed; backend cpu-reference; wall {:.2} s ({:.3e} path-steps/s)",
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
            print_summary(res, &s, f64::NAN);
        }
    }
    Ok(())
}
