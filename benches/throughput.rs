//! Path-steps per second for the paper's circle (10 000 paths) on each backend, with the
//! f64 CPU reference as the baseline run in the same process, then the cost of each
//! time-stepping scheme on the CPU backend against Euler–Maruyama's, and on a GPU eight
//! small sweep cells sharing dispatches against one at a time, and a formation too large
//! for the small kernel on the CPU's lane kernel against the large kernel's twin. Run:
//! `cargo bench --bench throughput` (`-- --paths N --steps S --graph G` to change it).

#[path = "../tests/common/mod.rs"]
mod common;

use formation_ensemble::cpu::backend::Precision;
use formation_ensemble::cpu::lanes::Isa;
use formation_ensemble::model::Scheme;
use formation_ensemble::runner::{run, Engine, RunOptions};
use formation_ensemble::scenario::Scenario;

fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned()
}

/// Path-steps per second of one engine on `paths` paths.
fn rate(engine: &Engine, scenario: &Scenario, paths: u64) -> f64 {
    let res = Scenario { paths, ..scenario.clone() }.resolve().expect("scenario");
    let out = run(&res, engine, &RunOptions::default(), &mut |_| Ok(())).expect("run");
    assert_eq!(out.paths_done, paths);
    paths as f64 * res.grid.steps as f64 / out.wall_s
}

/// The first value of a /proc/cpuinfo field (Linux), e.g. `model name`.
fn cpuinfo_field<'a>(cpuinfo: &'a str, name: &str) -> Option<&'a str> {
    cpuinfo
        .lines()
        .find_map(|l| l.split_once(':').filter(|(k, _)| k.trim() == name).map(|(_, v)| v.trim()))
}

/// The machine of the figures: the CPU's model, and its logical CPUs and cores (from the
/// first package's `siblings` and `cpu cores`: whether the threads shared cores).
fn cpu_description() -> String {
    let text = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo_field(&text, "model name").unwrap_or("CPU model unknown");
    let count = |name| cpuinfo_field(&text, name).and_then(|v| v.parse::<u32>().ok());
    match (count("siblings"), count("cpu cores")) {
        (Some(s), Some(c)) => format!("{model}, {s} logical CPUs on {c} cores"),
        _ => format!("{model}, CPU topology unknown"),
    }
}

fn main() {
    #[cfg(feature = "gpu")]
    formation_ensemble::gpu::context::quiet_device_select_without_session();
    let paths: u64 = arg("--paths").and_then(|v| v.parse().ok()).unwrap_or(10_000);
    let steps: u64 = arg("--steps").and_then(|v| v.parse().ok()).unwrap_or(1_000);
    let reps: usize = arg("--reps").and_then(|v| v.parse().ok()).unwrap_or(3).max(1);
    let graph = arg("--graph").unwrap_or_else(|| "circle".into());
    let scenario = Scenario {
        graph: graph.parse().expect("graph"),
        t_end: steps as f64 * 0.05,
        checkpoints: 20,
        ..Scenario { dt: 0.05, ..Scenario::default() }
    };
    println!(
        "paper {graph}: {paths} paths × {steps} steps (dt = 0.05), {} threads, lane kernel on {} ({}); best of {reps} interleaved runs",
        rayon::current_num_threads(),
        Isa::detect().name(),
        cpu_description()
    );
    #[cfg_attr(not(feature = "gpu"), allow(unused_mut))]
    let mut engines: Vec<(String, Engine, u64)> = vec![
        // The baseline: the f64 reference on a slice of the paths (it is slow).
        ("reference (f64)".into(), Engine::Reference, (paths / 20).max(64)),
        ("cpu (f32)".into(), Engine::Cpu(Precision::F32), paths),
        ("cpu (f64)".into(), Engine::Cpu(Precision::F64), paths),
    ];
    #[cfg(feature = "gpu")]
    match common::test_context() {
        Some(ctx) => {
            let name = format!("gpu ({})", ctx.describe());
            let engine = Engine::Gpu(Box::new(ctx));
            let _ =
                rate(&engine, &Scenario { t_end: 0.05, checkpoints: 1, ..scenario.clone() }, 64); // compiles the pipeline
            if let Engine::Gpu(ctx) = &engine {
                let m = ctx.philox_mul().map_or("none", |m| m.name());
                let timed: Vec<String> = ctx
                    .philox_timings()
                    .iter()
                    .map(|(m, s)| format!("{} {s:.3} s", m.name()))
                    .collect();
                println!(
                    "  gpu: Philox multiply {m} (measured among {:?}: {})",
                    ctx.philox_muls(),
                    timed.join(", ")
                );
                // What a batch copies back to the host, per path: every path's checkpoint Φ,
                // and binned on the device (the default for batches of this size).
                use formation_ensemble::gpu::engine::{
                    run_paths, CheckpointReadback, GpuRunOptions,
                };
                let res = Scenario { paths, t_end: 0.05 * 40.0, ..scenario.clone() }
                    .resolve()
                    .expect("scenario");
                let read = |checkpoints| {
                    let opts = GpuRunOptions { checkpoints, ..Default::default() };
                    run_paths(ctx, &res, 0, paths as u32, &opts, &|_| true, &mut |_| Ok(()))
                        .expect("gpu run")
                };
                let (per_path, auto) =
                    (read(CheckpointReadback::PerPath), read(CheckpointReadback::Auto));
                println!(
                    "  gpu: bytes read back per path at {} checkpoints: {:.0} with every path's Φ, {:.1} as run ({} of {} batches binned on the device)",
                    res.grid.n_checkpoints(),
                    per_path.bytes_read_per_path(),
                    auto.bytes_read_per_path(),
                    auto.binned_batches,
                    auto.batches
                );
            }
            engines.push((name, engine, paths));
        }
        None => println!("  gpu: no adapter"),
    }
    // Interleaved repetitions, best of each: a shared machine's noise only ever slows a run.
    let mut best = vec![0f64; engines.len()];
    for _ in 0..reps {
        for (b, (_, engine, n)) in best.iter_mut().zip(&engines) {
            *b = b.max(rate(engine, &scenario, *n));
        }
    }
    for ((name, _, _), r) in engines.iter().zip(&best) {
        println!("  {name:<16} {r:10.3e} path-steps/s  {:5.1}× reference", r / best[0]);
    }
    if engines.len() == 4 {
        println!("  cpu (f32) / gpu: {:.2}", best[1] / best[3]);
    }
    // Sweep cells too small for the device alone: 8 cells (c1 = 0.1 … 0.8) of paths/8
    // paths each, one cell at a time and sharing dispatches, as a ratio.
    #[cfg(feature = "gpu")]
    if let Some((_, gpu @ Engine::Gpu(_), _)) = engines.get(3) {
        use formation_ensemble::runner::run_cells;
        let n = (paths / 8).max(1);
        let cells: Vec<_> = (1..=8)
            .map(|k| {
                Scenario { paths: n, c1: 0.1 * k as f64, ..scenario.clone() }
                    .resolve()
                    .expect("scenario")
            })
            .collect();
        let refs: Vec<_> = cells.iter().collect();
        let total = 8.0 * n as f64 * cells[0].grid.steps as f64;
        let timed = |together: bool| {
            let t0 = std::time::Instant::now();
            if together {
                run_cells(&refs, gpu, &RunOptions::default()).expect("cells");
            } else {
                for c in &refs {
                    run(c, gpu, &RunOptions::default(), &mut |_| Ok(())).expect("cell");
                }
            }
            total / t0.elapsed().as_secs_f64()
        };
        let mut best = [0f64; 2];
        for _ in 0..reps {
            best[0] = best[0].max(timed(false));
            best[1] = best[1].max(timed(true));
        }
        println!(
            "  gpu: 8 sweep cells of {n} paths: {:.3e} path-steps/s one at a time, {:.3e} sharing dispatches ({:.2}×)",
            best[0],
            best[1],
            best[1] / best[0]
        );
    }
    // Each scheme's path-steps per second on the CPU backend, as a ratio to Euler–Maruyama's.
    let cpu = Engine::Cpu(Precision::F32);
    let mut best = [0f64; 4];
    for _ in 0..reps {
        for (b, scheme) in best.iter_mut().zip(Scheme::ALL) {
            *b = b.max(rate(&cpu, &Scenario { scheme, ..scenario.clone() }, paths));
        }
    }
    for (scheme, r) in Scheme::ALL.iter().zip(&best) {
        println!(
            "  cpu (f32) {:<8} {r:10.3e} path-steps/s  {:5.2}× em",
            scheme.name(),
            r / best[0]
        );
    }
    // A formation too large for the small kernel, on the CPU backend's lane kernel and
    // on the large kernel's one-path f32 twin (what the backend ran before), as a ratio:
    // a 1000-agent circle, 64 paths × 200 steps.
    {
        use formation_ensemble::cpu::backend::{CpuKernel, TwinKernel};
        use formation_ensemble::kernel::{drive_all, PathKernel};
        let res = Scenario {
            paths: 64,
            graph: "circle".parse().expect("graph"),
            agents: Some(1000),
            targets: "polygon:100".parse().expect("targets"),
            init: "gaussian:0.3".parse().expect("init"),
            t_end: 1.0,
            dt: 0.005,
            checkpoints: 20,
            ..Scenario::default()
        }
        .resolve()
        .expect("scenario");
        let total = res.scenario.paths as f64 * res.grid.steps as f64;
        let timed = |kernel: &mut dyn PathKernel| {
            let t0 = std::time::Instant::now();
            drive_all(&res, kernel, None).expect("large formation");
            total / t0.elapsed().as_secs_f64()
        };
        let mut best = [0f64; 2];
        for _ in 0..reps {
            best[0] = best[0].max(timed(&mut TwinKernel));
            best[1] =
                best[1].max(timed(&mut CpuKernel::new(&res, Precision::F32).expect("cpu kernel")));
        }
        println!(
            "  cpu (f32), 1000-agent circle: {:.3e} path-steps/s on the lane kernel, {:.3e} on the large twin ({:.1}×)",
            best[1],
            best[0],
            best[1] / best[0]
        );
    }
    // How the CPU backend scales: one thread against all of them, interleaved. On a
    // machine whose logical CPUs share cores this is well below the thread count.
    let threads = rayon::current_num_threads();
    if threads > 1 {
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("one-thread pool");
        let mut best = [0f64; 2];
        for _ in 0..reps {
            best[0] = best[0].max(one.install(|| rate(&cpu, &scenario, paths)));
            best[1] = best[1].max(rate(&cpu, &scenario, paths));
        }
        println!(
            "  cpu (f32) on 1 thread {:10.3e} path-steps/s, on {threads}: {:.2}× that",
            best[0],
            best[1] / best[0]
        );
    }
}
