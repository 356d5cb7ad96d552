//! Path-steps per second for the paper's circle (10 000 paths) on each backend, with the
//! f64 CPU reference as the in-process baseline. Run: `cargo bench --bench throughput`
//! (`-- --paths N --steps S` to change the size).

use formation_ensemble::ensemble::{run_gpu, run_reference};
use formation_ensemble::gpu::{engine::GpuRunOptions, test_context};
use formation_ensemble::scenario::Scenario;
use std::time::Instant;

fn arg(name: &str, default: u64) -> u64 {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() {
    let paths = arg("--paths", 10_000);
    let steps = arg("--steps", 2_000);
    let scenario = Scenario {
        paths,
        t_end: steps as f64 * 0.05,
        checkpoints: 20,
        ..Scenario::default()
    };
    let res = scenario.resolve().expect("scenario");
    let path_steps = paths as f64 * steps as f64;
    println!("paper circle: {paths} paths × {steps} steps (dt = 0.05)");

    // Baseline: the f64 reference on a slice of the paths (it is slow), scaled per path-step.
    let ref_paths = (paths / 20).max(64);
    let ref_res = Scenario {
        paths: ref_paths,
        ..scenario.clone()
    }
    .resolve()
    .unwrap();
    let t = Instant::now();
    let _ = run_reference(&ref_res);
    let ref_rate = ref_paths as f64 * steps as f64 / t.elapsed().as_secs_f64();
    println!("  cpu-reference (f64, {} threads): {ref_rate:.3e} path-steps/s (baseline, {ref_paths} paths)", rayon::current_num_threads());

    let t = Instant::now();
    let mut done = 0u64;
    formation_ensemble::cpu::backend::run_paths(
        &res,
        0,
        paths as u32,
        formation_ensemble::cpu::backend::CPU_BATCH_PATHS,
        formation_ensemble::cpu::backend::Precision::F32,
        &|_| true,
        &mut |b| {
            done += b.n_paths as u64;
            Ok(())
        },
    )
    .expect("cpu run");
    let rate = path_steps / t.elapsed().as_secs_f64();
    println!(
        "  cpu (f32 kernel twins, {} threads): {rate:.3e} path-steps/s, {:.1}× the reference",
        rayon::current_num_threads(),
        rate / ref_rate
    );
    assert_eq!(done, paths);

    match test_context() {
        Some(ctx) => {
            // Warm-up compiles the pipeline.
            let warm = Scenario {
                paths: 64,
                t_end: 0.05,
                checkpoints: 1,
                ..scenario.clone()
            }
            .resolve()
            .unwrap();
            let _ = run_gpu(&ctx, &warm, &GpuRunOptions::default(), &mut |_| true).unwrap();
            let t = Instant::now();
            let (_, info) =
                run_gpu(&ctx, &res, &GpuRunOptions::default(), &mut |_| true).expect("gpu run");
            let secs = t.elapsed().as_secs_f64();
            let rate = path_steps / secs;
            println!(
                "  gpu {} ({:?} kernel, {} dispatches, longest {:.1} ms): {rate:.3e} path-steps/s, {:.1}× the reference",
                ctx.describe(),
                info.kernel,
                info.dispatches,
                info.longest_dispatch_s * 1e3,
                rate / ref_rate
            );
        }
        None => println!("  gpu: no adapter"),
    }
}
