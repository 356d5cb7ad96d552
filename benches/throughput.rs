//! Path-steps per second for the paper's circle (10 000 paths) on each backend, with the
//! f64 CPU reference as the baseline run in the same process. Run:
//! `cargo bench --bench throughput` (`-- --paths N --steps S --graph G` to change it).

use formation_ensemble::cpu::backend::Precision;
use formation_ensemble::gpu::test_context;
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

fn main() {
    let paths: u64 = arg("--paths").and_then(|v| v.parse().ok()).unwrap_or(10_000);
    let steps: u64 = arg("--steps").and_then(|v| v.parse().ok()).unwrap_or(1_000);
    let graph = arg("--graph").unwrap_or_else(|| "circle".into());
    let scenario = Scenario {
        graph: graph.parse().expect("graph"),
        t_end: steps as f64 * 0.05,
        checkpoints: 20,
        ..Scenario { dt: 0.05, ..Scenario::default() }
    };
    println!("paper {graph}: {paths} paths × {steps} steps (dt = 0.05), {} threads", rayon::current_num_threads());
    // The baseline: the f64 reference on a slice of the paths (it is slow).
    let base = rate(&Engine::Reference, &scenario, (paths / 20).max(64));
    println!("  reference (f64)        {base:10.3e} path-steps/s  1.0×");
    for p in [Precision::F32, Precision::F64] {
        let r = rate(&Engine::Cpu(p), &scenario, paths);
        println!("  cpu ({p:?})              {r:10.3e} path-steps/s  {:.1}×", r / base);
    }
    match test_context() {
        Some(ctx) => {
            let desc = ctx.describe();
            let engine = Engine::Gpu(Box::new(ctx));
            let _ = rate(&engine, &Scenario { t_end: 0.05, checkpoints: 1, ..scenario.clone() }, 64); // compiles the pipeline
            let r = rate(&engine, &scenario, paths);
            println!("  gpu                    {r:10.3e} path-steps/s  {:.1}×  ({desc})", r / base);
        }
        None => println!("  gpu: no adapter"),
    }
}
