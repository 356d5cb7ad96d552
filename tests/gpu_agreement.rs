//! GPU (`f32`, WGSL) against the CPU: path by path against the `f64` reference where no
//! path nears a collision, in distribution in the paper's setting, and exactly against
//! itself across batch splits. Needs an adapter (lavapipe in CI, where
//! FORMATION_REQUIRE_GPU=1 makes a missing one a failure).

#![cfg(feature = "gpu")]

mod common;
use common::test_context;

use formation_ensemble::cpu::backend::{CpuKernel, Precision, TwinKernel};
use formation_ensemble::gpu::engine::{
    bin_on_device, run_paths, CheckpointReadback, GpuRunOptions,
};
use formation_ensemble::gpu::GpuContext;
use formation_ensemble::kernel::{drive_all, BatchResult, KernelKind, PathKernel};
use formation_ensemble::model::Scheme;
use formation_ensemble::runner::{self, Engine, RunOptions};
use formation_ensemble::scenario::{Resolved, Scenario};
use formation_ensemble::verify::{
    compare, philox_check, reference_records, CheckMode, VerifyOptions,
};

/// The GPU's batches with every path's checkpoint Φ (compared path by path here).
fn gpu_batches(ctx: &GpuContext, res: &Resolved, opts: &GpuRunOptions) -> Vec<BatchResult> {
    let mut out = Vec::new();
    let opts = GpuRunOptions { checkpoints: CheckpointReadback::PerPath, ..opts.clone() };
    run_paths(ctx, res, 0, res.scenario.paths as u32, &opts, &|_| true, &mut |b| {
        out.push(b);
        Ok(())
    })
    .unwrap();
    out
}

/// A CPU kernel's batches of `batch` paths under the batch driver.
fn cpu_batches(kernel: &mut dyn PathKernel, res: &Resolved, batch: u32) -> Vec<BatchResult> {
    drive_all(res, kernel, Some(batch)).unwrap()
}

fn concat(batches: &[BatchResult]) -> (Vec<f32>, Vec<f32>, Vec<u32>) {
    let mut state = Vec::new();
    let mut phi = Vec::new();
    let mut stats = Vec::new();
    for b in batches {
        state.extend(&b.final_state);
        phi.extend(&b.phi);
        stats.extend(b.stats.iter().flat_map(|s| bytemuck::cast::<_, [u32; 12]>(*s)));
    }
    (state, phi, stats)
}

/// Largest and median relative difference of two Φ records.
fn deviations(a: &[f32], b: &[f32]) -> (f32, f32) {
    let mut d: Vec<f32> = a.iter().zip(b).map(|(x, y)| ((x - y) / y).abs()).collect();
    d.sort_by(f32::total_cmp);
    (d[d.len() - 1], d[d.len() / 2])
}

fn near_target(graph: &str, agents: usize, dim: Option<usize>, targets: &str) -> Resolved {
    Scenario {
        paths: 128,
        graph: graph.parse().unwrap(),
        agents: Some(agents),
        dim,
        targets: targets.parse().unwrap(),
        init: "gaussian:0.05".parse().unwrap(),
        c1: 0.1,
        t_end: 100.0, // 2000 steps of dt = 0.05
        checkpoints: 40,
        graph_seed: Some(3),
        ..Scenario { dt: 0.05, ..Scenario::default() }
    }
    .resolve()
    .unwrap()
}

#[test]
fn pathwise_agreement_away_from_collisions() {
    let Some(ctx) = test_context() else { return };
    for res in [
        near_target("star", 5, None, "paper"),
        near_target("circle", 5, None, "paper"),
        near_target("tree", 7, Some(3), "random:1.5"),
    ] {
        let batches = gpu_batches(&ctx, &res, &GpuRunOptions::default());
        let reference = reference_records(&res, 0, res.scenario.paths as u32);
        let report = compare(&res, &batches, &reference, &VerifyOptions::default());
        let worst = report.max_rel.iter().copied().fold(0.0, f64::max);
        println!(
            "{}: {:?}, worst Φ deviation {worst:.3e}, min-edge deviation {:.3e}",
            res.system.graph.name(),
            report.mode,
            report.min_edge_max_rel
        );
        assert_eq!(report.mode, CheckMode::Pathwise, "{}", report.reason);
        assert!(report.passed(), "{}: {:?}", res.system.graph.name(), report.failures);
        let (checked, bad) = philox_check(&ctx, &res).unwrap();
        assert!(checked > 0 && bad == 0, "{bad} of {checked} Philox words differ");
    }
}

#[test]
fn the_cpu_twins_mirror_the_gpu_kernels() {
    let Some(ctx) = test_context() else { return };
    let res = near_target("circle", 5, None, "paper");
    let gpu = concat(&gpu_batches(&ctx, &res, &GpuRunOptions::default()));
    let cpu = concat(&cpu_batches(&mut TwinKernel, &res, 50));
    // Same f32 operations in the same order: differences only where a driver fused a
    // multiply-add or rounded exp/sqrt differently, then grown along the path as much
    // as f32-vs-f64 rounding grows (measured on lavapipe: median 4e-6, worst 7e-5).
    let (worst, median) = deviations(&gpu.1, &cpu.1);
    println!("CPU twin vs GPU: worst {worst:e}, median {median:e}");
    assert!(
        worst < 1e-4 && median < 1e-5,
        "Φ of the CPU twin and the GPU differ by {worst:e} (median {median:e})"
    );
    // The fast lane kernel is the twin's computation, lane for lane: bit-identical.
    let lanes = concat(&cpu_batches(&mut CpuKernel::new(&res, Precision::F32).unwrap(), &res, 50));
    assert!(lanes == cpu, "the lane kernel and the em_small twin differ");
}

/// Each scheme's WGSL against its CPU twin and the `f64` reference: the small kernel on
/// the star and the circle, the large kernel on the circle (forced), on a 40-agent
/// circle (where the twin is the large one) and on a 300-agent star (its centre a hub,
/// summed in segments; dt = 0.002, as its centre's 299 edges make the drift stiff).
#[test]
fn every_scheme_mirrors_its_twin_and_agrees_with_the_reference() {
    let Some(ctx) = test_context() else { return };
    for scheme in Scheme::ALL {
        let cases = [
            (near_target("star", 5, None, "paper"), KernelKind::Small),
            (near_target("circle", 5, None, "paper"), KernelKind::Small),
            (near_target("circle", 5, None, "paper"), KernelKind::Large),
            (near_target("circle", 40, None, "polygon:6.37"), KernelKind::Large),
            (
                Scenario {
                    dt: 0.002,
                    t_end: 4.0,
                    ..near_target("star", 300, None, "random:5").scenario
                }
                .resolve()
                .unwrap(),
                KernelKind::Large,
            ),
        ];
        for (res, kind) in cases {
            let res = Scenario { scheme, paths: 48, ..res.scenario }.resolve().unwrap();
            let name = format!(
                "{scheme}, {} of {}, {kind:?} kernel",
                res.system.graph.name(),
                res.system.n_agents()
            );
            let batches = gpu_batches(
                &ctx,
                &res,
                &GpuRunOptions { kernel: Some(kind), ..Default::default() },
            );
            let reference = reference_records(&res, 0, 48);
            let report = compare(
                &res,
                &batches,
                &reference,
                &VerifyOptions { mode: CheckMode::Pathwise, ..Default::default() },
            );
            assert!(report.passed(), "{name}: {:?}", report.failures);
            if (kind == KernelKind::Small) == formation_ensemble::kernel::is_small(&res.system) {
                let (worst, median) = deviations(
                    &concat(&batches).1,
                    &concat(&cpu_batches(&mut TwinKernel, &res, 48)).1,
                );
                println!("{name}: CPU twin vs GPU worst {worst:e}, median {median:e}");
                assert!(
                    worst < 1e-4 && median < 1e-5,
                    "{name}: twin and GPU differ by {worst:e} (median {median:e})"
                );
            }
        }
    }
}

#[test]
fn large_kernel_on_a_thousand_agent_circle() {
    let Some(ctx) = test_context() else { return };
    // Edges of length ≈ 1: a circle of radius 1000/2π.
    let mut res = near_target("circle", 1000, None, "polygon:159.1549");
    res = Scenario { paths: 6, t_end: 15.0, checkpoints: 10, ..res.scenario }.resolve().unwrap();
    let opts = GpuRunOptions { kernel: Some(KernelKind::Large), ..GpuRunOptions::default() };
    let batches = gpu_batches(&ctx, &res, &opts);
    let reference = reference_records(&res, 0, 6);
    // f32 rounding summed over a thousand agents: allow 1e-4 over these 300 steps.
    let report = compare(&res, &batches, &reference, &VerifyOptions::default());
    println!(
        "N = 1000: worst Φ deviation {:.3e}",
        report.max_rel.iter().copied().fold(0.0, f64::max)
    );
    assert!(report.passed(), "{:?}", report.failures);
    // The centroid stays put without atomics.
    for b in &batches {
        for k in 0..b.n_paths as usize {
            let a = &b.final_state[k * 2000..(k + 1) * 2000];
            let (cx, cy) =
                a.chunks(2).fold((0f64, 0f64), |s, p| (s.0 + p[0] as f64, s.1 + p[1] as f64));
            assert!(
                cx.abs() / 1000.0 < 1e-4 && cy.abs() / 1000.0 < 1e-4,
                "centroid moved to ({cx}, {cy})/N"
            );
        }
    }
}

#[test]
fn large_and_small_kernels_agree_on_the_paper_circle() {
    let Some(ctx) = test_context() else { return };
    let res = Scenario { paths: 32, ..near_target("circle", 5, None, "paper").scenario }
        .resolve()
        .unwrap();
    let small = concat(&gpu_batches(
        &ctx,
        &res,
        &GpuRunOptions { kernel: Some(KernelKind::Small), ..Default::default() },
    ));
    let large = concat(&gpu_batches(
        &ctx,
        &res,
        &GpuRunOptions { kernel: Some(KernelKind::Large), ..Default::default() },
    ));
    let (worst, median) = deviations(&small.1, &large.1);
    println!("small vs large kernel: worst {worst:e}, median {median:e}");
    assert!(
        worst < 1e-4 && median < 1e-5,
        "small and large kernels differ by {worst:e} (median {median:e})"
    );
}

#[test]
fn distribution_agreement_in_the_papers_setting() {
    let Some(ctx) = test_context() else { return };
    for graph in ["star", "circle"] {
        let res = Scenario {
            paths: 600,
            graph: graph.parse().unwrap(),
            t_end: 2000.0,
            checkpoints: 20,
            eps: vec![0.1, 0.05, 0.02],
            ..Scenario { dt: 0.05, ..Scenario::default() }
        }
        .resolve()
        .unwrap();
        let batches = gpu_batches(&ctx, &res, &GpuRunOptions::default());
        let reference = reference_records(&res, 0, 600);
        let report = compare(&res, &batches, &reference, &VerifyOptions::default());
        assert_eq!(report.mode, CheckMode::Distribution, "{}", report.reason);
        assert!(report.passed(), "{graph}: {:?}", report.failures);
        // The check has teeth: the fractions are neither 0 nor 1.
        assert!(
            report.fractions.iter().any(|f| f.reference.0 > 0.05 && f.reference.0 < 0.95),
            "{:?}",
            report.fractions
        );
    }
}

#[test]
fn batch_split_and_dispatch_length_change_nothing() {
    let Some(ctx) = test_context() else { return };
    let res = Scenario {
        paths: 300,
        t_end: 60.0,
        checkpoints: 12,
        init: "box:2".parse().unwrap(),
        ..Scenario { dt: 0.05, ..Scenario::default() }
    }
    .resolve()
    .unwrap();
    let whole = concat(&gpu_batches(&ctx, &res, &GpuRunOptions::default()));
    let split = concat(&gpu_batches(
        &ctx,
        &res,
        &GpuRunOptions { max_batch_paths: Some(37), target_dispatch_ms: 0.5, ..Default::default() },
    ));
    assert!(whole == split, "a different batch split changed the results");
    // What came back to the host: state, statistics and Φ checkpoints of every path.
    let info = run_paths(&ctx, &res, 0, 300, &GpuRunOptions::default(), &|_| true, &mut |_| Ok(()))
        .unwrap();
    let per_path = res.system.n_coords() * 4
        + std::mem::size_of::<formation_ensemble::kernel::PathStats>()
        + res.grid.n_checkpoints() * 4;
    assert_eq!((info.paths, info.bytes_read), (300, 300 * per_path as u64));
    // Paths 100..200 run alone are the same paths.
    let mut part = Vec::new();
    run_paths(&ctx, &res, 100, 100, &GpuRunOptions::default(), &|_| true, &mut |b| {
        part.push(b);
        Ok(())
    })
    .unwrap();
    let part = concat(&part);
    assert_eq!(&part.1[..], &whole.1[100 * 13..200 * 13]);
}

#[test]
fn queued_batches_arrive_in_order_and_a_stop_keeps_the_finished_ones() {
    let Some(ctx) = test_context() else { return };
    let res = Scenario {
        paths: 200,
        t_end: 20.0,
        checkpoints: 4,
        ..Scenario { dt: 0.05, ..Scenario::default() }
    }
    .resolve()
    .unwrap();
    let opts =
        GpuRunOptions { max_batch_paths: Some(50), target_dispatch_ms: 0.5, ..Default::default() };
    // Two batches resident and two dispatches queued: the same numbers as one batch.
    let queued = gpu_batches(&ctx, &res, &opts);
    assert_eq!(
        queued.iter().map(|b| (b.path_offset, b.n_paths)).collect::<Vec<_>>(),
        vec![(0, 50), (50, 50), (100, 50), (150, 50)]
    );
    assert!(concat(&queued) == concat(&gpu_batches(&ctx, &res, &GpuRunOptions::default())));
    // A stop after a batch and a half: the run fails as interrupted, and every batch
    // handed on before is whole and in order.
    let done = std::sync::atomic::AtomicU64::new(0);
    let stop_at = 50 * res.grid.steps as u64 * 3 / 2;
    let mut kept = Vec::new();
    let r = run_paths(
        &ctx,
        &res,
        0,
        200,
        &opts,
        &|n| done.fetch_add(n, std::sync::atomic::Ordering::Relaxed) + n < stop_at,
        &mut |b| {
            kept.push(b);
            Ok(())
        },
    );
    assert!(matches!(r, Err(formation_ensemble::Error::Interrupted)), "{:?}", r.err());
    assert!(!kept.is_empty() && kept.len() < 4, "{} batches kept", kept.len());
    assert!(concat(&kept).1[..] == concat(&queued[..kept.len()]).1[..]);
}

#[test]
fn a_path_that_blows_up_is_counted_as_failed() {
    let Some(ctx) = test_context() else { return };
    // dt = 1e6: each step multiplies the edge lengths until f32 overflows.
    let res = Scenario {
        paths: 70,
        dt: 1e6,
        t_end: 2e8,
        checkpoints: 10,
        ..Scenario { dt: 0.05, ..Scenario::default() }
    }
    .resolve()
    .unwrap();
    let batches = gpu_batches(&ctx, &res, &GpuRunOptions::default());
    let mut acc = formation_ensemble::stats::Accumulator::new(
        &res.record.eps,
        res.record.collision_threshold,
        res.grid.dt,
        res.grid.steps as u64,
        res.grid.n_checkpoints(),
    );
    for b in &batches {
        formation_ensemble::runner::accumulate(&res, &mut acc, b);
    }
    assert_eq!((acc.paths, acc.failed), (70, 70));
    assert!(batches[0].stats[0].final_step < 200, "the path stopped where it failed");
    assert!(acc.converged.iter().all(|&c| c == 0));
    assert_eq!(acc.final_phi.total(), 0, "a failed path's Φ is never averaged");
}

/// The small kernel with Philox's multiply as one 64-bit product (where the adapter has
/// SHADER_INT64) is the same computation as with 16-bit halves: identical results.
#[test]
fn int64_philox_kernel_equals_the_halves_kernel() {
    use formation_ensemble::gpu::shaders::PhiloxMul;
    let Some(ctx) = test_context() else { return };
    if !ctx.int64 {
        println!("{}: no SHADER_INT64, nothing to compare", ctx.describe());
        return;
    }
    let res = near_target("circle", 5, None, "paper");
    let halves = concat(&gpu_batches(
        &ctx,
        &res,
        &GpuRunOptions { philox_mul: Some(PhiloxMul::Halves), ..Default::default() },
    ));
    let int64 = concat(&gpu_batches(
        &ctx,
        &res,
        &GpuRunOptions { philox_mul: Some(PhiloxMul::Int64), ..Default::default() },
    ));
    assert!(halves == int64, "the int64 and halves kernels differ");
    // The large kernel too (a formation the measured choice now reaches).
    let res = Scenario { paths: 6, ..near_target("circle", 40, None, "polygon:6.37").scenario }
        .resolve()
        .unwrap();
    let run = |m| {
        concat(&gpu_batches(
            &ctx,
            &res,
            &GpuRunOptions {
                kernel: Some(KernelKind::Large),
                philox_mul: Some(m),
                ..Default::default()
            },
        ))
    };
    assert!(
        run(PhiloxMul::Halves) == run(PhiloxMul::Int64),
        "the int64 and halves large kernels differ"
    );
    // The choice made by measurement is one of the two, and sticks.
    let chosen = formation_ensemble::gpu::engine::choose_philox_mul(&ctx).unwrap();
    println!("{}: measured choice {} ({:?})", ctx.describe(), chosen.name(), ctx.philox_timings());
    assert_eq!(ctx.philox_mul(), Some(chosen));
}

/// The multiply is measured once per context, on the paper circle whatever the run's
/// formation: a large formation gets a measured choice (not Halves by assumption), and a
/// small formation's kernel is compiled once, with the chosen multiply only.
#[test]
fn the_philox_multiply_is_measured_once_on_the_circle_whatever_the_formation() {
    use formation_ensemble::gpu::engine::EmKernel;
    let Some(ctx) = test_context() else { return };
    let muls = ctx.philox_muls();
    // A large formation first: before, it took Halves unmeasured.
    let large = near_target("circle", 40, None, "polygon:6.37");
    let k = EmKernel::new(&ctx, &large, None).unwrap();
    assert_eq!(k.kind, KernelKind::Large);
    let chosen = ctx.philox_mul().expect("a multiply is chosen");
    let timings = ctx.philox_timings();
    println!("{}: {} from {timings:?}", ctx.describe(), chosen.name());
    if muls.len() > 1 {
        assert_eq!(timings.iter().map(|t| t.0).collect::<Vec<_>>(), muls, "every multiply timed");
        assert!(timings.iter().all(|t| t.1.is_finite() && t.1 > 0.0), "{timings:?}");
        let fastest = timings.iter().min_by(|a, b| a.1.total_cmp(&b.1)).unwrap().0;
        assert_eq!(chosen, fastest, "the faster one chosen");
        // The probe's two circle kernels and the formation's.
        assert_eq!(ctx.cached_pipelines(), 3);
    } else {
        assert!(timings.is_empty(), "nothing to time with one multiply");
        assert_eq!(ctx.cached_pipelines(), 1);
    }
    // A small formation later: no second probe, its kernel compiled once.
    let before = ctx.cached_pipelines();
    let small = near_target("tree", 7, Some(3), "random:1.5");
    assert_eq!(EmKernel::new(&ctx, &small, None).unwrap().kind, KernelKind::Small);
    assert_eq!(
        ctx.cached_pipelines(),
        before + 1,
        "one more kernel: the tree's with the chosen multiply"
    );
    assert_eq!(ctx.philox_timings(), timings, "measured once");
    assert_eq!(ctx.philox_mul(), Some(chosen));
}

/// The binning kernel against its CPU twin, word for word, on values that probe every
/// case (slot and ε thresholds ± 1 ulp, ±0, subnormals, NaN, ∞, failed paths), then on a
/// real run: a binned run's statistics are the per-path run's, bit for bit.
#[test]
fn checkpoints_binned_on_the_device_are_the_hosts_statistics() {
    use formation_ensemble::cpu::bin_checkpoints::{bin_batch, probe_values};
    use formation_ensemble::kernel::bins::BinLayout;
    use formation_ensemble::kernel::PathStats;
    use formation_ensemble::stats::{f32_below_threshold, LogHistogram};
    let Some(ctx) = test_context() else { return };
    let h = LogHistogram::default();
    // The device's layout: the default's first slots, the last for every value above.
    let layout = BinLayout::device(&h);
    let thresholds = layout.thresholds(&h);
    assert!(layout.n_slots < h.n_slots());
    let n = 9000usize; // three workgroups per checkpoint, the last partial
    let res = Scenario {
        paths: n as u64,
        t_end: 1.0,
        dt: 0.05,
        checkpoints: 5,
        eps: vec![0.1, 1e-3, 2.5e-7],
        ..Scenario::default()
    }
    .resolve()
    .unwrap();
    let below: Vec<f32> = res.record.eps.iter().map(|&e| f32_below_threshold(e)).collect();
    let phi = probe_values(&thresholds, &below, n * res.grid.n_checkpoints(), 11);
    let stats: Vec<PathStats> = (0..n)
        .map(|k| PathStats {
            failed: (k % 7 == 3) as u32,
            final_step: (k as u32 * 5) % 21,
            ..PathStats::fresh()
        })
        .collect();
    let device = bin_on_device(&ctx, &res, 1, &stats, &phi).unwrap();
    let twin = bin_batch(&res, 1, &stats, &phi, &thresholds, layout);
    assert!(device == twin, "the device's words differ from the CPU twin's");
    // The same values as three sweep cells of 3000 paths: the twin's words per cell.
    let cells = bin_on_device(&ctx, &res, 3, &stats, &phi).unwrap();
    assert_eq!(cells.len(), 3 * res.grid.n_checkpoints() * layout.stride());
    assert!(
        cells == bin_batch(&res, 3, &stats, &phi, &thresholds, layout),
        "the device's cell words differ from the CPU twin's"
    );
    // Values at or above 2^64 are among the probes: the words say so.
    assert_eq!(layout.decode(&device, &h, 3), None);

    // A real run, in batches of which the first two are binned and the last is not.
    let res = Scenario {
        paths: 6000,
        t_end: 2.0,
        checkpoints: 8,
        ..near_target("circle", 5, None, "paper").scenario
    }
    .resolve()
    .unwrap();
    let engine = Engine::Gpu(Box::new(ctx));
    let run = |per_path_phi: bool| {
        let mut first_phi = Vec::new();
        let out = runner::run(
            &res,
            &engine,
            &RunOptions { batch: Some(2500), per_path_phi, ..RunOptions::default() },
            &mut |b| {
                if b.path_offset == 0 {
                    first_phi = b.phi[..res.grid.n_checkpoints()].to_vec();
                }
                Ok(())
            },
        )
        .unwrap();
        (out.acc, first_phi)
    };
    let (binned, per_path) = (run(false), run(true));
    assert!(binned == per_path, "binned and per-path statistics differ");
    let Engine::Gpu(ctx) = &engine else { unreachable!() };
    let info = run_paths(
        ctx,
        &res,
        0,
        6000,
        &GpuRunOptions { max_batch_paths: Some(2500), ..Default::default() },
        &|_| true,
        &mut |_| Ok(()),
    )
    .unwrap();
    assert_eq!((info.batches, info.binned_batches), (3, 2));
}

/// Sweep cells run together in one dispatch (c1, c2 and the initial spread differing):
/// each cell's paths are the cell run alone, bit for bit, on both kernels, with every
/// path's Φ or binned on the device, over several batches.
#[test]
fn sweep_cells_in_one_dispatch_are_each_the_cell_run_alone() {
    use formation_ensemble::gpu::engine::run_cells;
    let Some(ctx) = test_context() else { return };
    let base = Scenario { paths: 300, t_end: 5.0, dt: 0.05, checkpoints: 5, ..Scenario::default() };
    let cells: Vec<Resolved> = [
        Scenario { c1: 0.1, ..base.clone() },
        Scenario { c1: 0.8, c2: 0.05, ..base.clone() },
        Scenario { init: "gaussian:0.5".parse().unwrap(), ..base.clone() },
    ]
    .iter()
    .map(|s| s.resolve().unwrap())
    .collect();
    let refs: Vec<&Resolved> = cells.iter().collect();
    for kind in [KernelKind::Small, KernelKind::Large] {
        for checkpoints in [CheckpointReadback::PerPath, CheckpointReadback::Binned] {
            let opts = GpuRunOptions {
                kernel: Some(kind),
                checkpoints,
                target_dispatch_ms: 0.5,
                ..Default::default()
            };
            let mut got: Vec<Vec<BatchResult>> = (0..3).map(|_| Vec::new()).collect();
            let info = run_cells(&ctx, &refs, 0, 300, Some(125), &opts, &|_| true, &mut |c, b| {
                got[c].push(b);
                Ok(())
            })
            .unwrap();
            let binned = if checkpoints == CheckpointReadback::Binned { 3 } else { 0 };
            assert_eq!(
                (info.batches, info.paths, info.binned_batches),
                (3, 900, binned),
                "{kind:?} {checkpoints:?}"
            );
            for (c, res) in cells.iter().enumerate() {
                let mut alone = Vec::new();
                run_paths(
                    &ctx,
                    res,
                    0,
                    300,
                    &GpuRunOptions { max_batch_paths: Some(125), ..opts.clone() },
                    &|_| true,
                    &mut |b| {
                        alone.push(b);
                        Ok(())
                    },
                )
                .unwrap();
                assert_eq!(got[c].len(), 3);
                assert!(
                    got[c] == alone,
                    "{kind:?} {checkpoints:?}: cell {c} differs from the cell run alone"
                );
                assert_eq!(
                    checkpoints == CheckpointReadback::Binned,
                    got[c].iter().all(|b| b.binned.is_some())
                );
            }
            // Not trivially: the cells' paths differ.
            assert!(
                concat(&got[0]).0 != concat(&got[1]).0 && concat(&got[0]).0 != concat(&got[2]).0
            );
        }
    }
    // Cells that need another kernel or time grid are refused.
    let other = Scenario { dt: 0.1, ..base.clone() }.resolve().unwrap();
    let err = run_cells(
        &ctx,
        &[&cells[0], &other],
        0,
        10,
        None,
        &GpuRunOptions::default(),
        &|_| true,
        &mut |_, _| Ok(()),
    );
    assert!(matches!(err, Err(formation_ensemble::Error::Invalid { .. })), "{:?}", err.err());
    // So is a later cell whose c2 the f32 kernel cannot hold (cell 0 is the kernel's).
    let past_f32 = Scenario { c2: 1e39, ..base.clone() }.resolve().unwrap();
    let err = run_cells(
        &ctx,
        &[&cells[0], &past_f32],
        0,
        10,
        None,
        &GpuRunOptions::default(),
        &|_| true,
        &mut |_, _| Ok(()),
    );
    assert!(err.as_ref().is_err_and(|e| e.to_string().contains("invalid --c2")), "{:?}", err.err());
    // Through the runner: all three cells as run alone; a stop request mid-group leaves
    // every cell of the group partial (so a sweep writes none of them).
    let engine = Engine::Gpu(Box::new(ctx));
    let together = runner::run_cells(&refs, &engine, &RunOptions::default()).unwrap();
    for (t, res) in together.iter().zip(&cells) {
        let alone = runner::run(res, &engine, &RunOptions::default(), &mut |_| Ok(())).unwrap();
        assert!(
            !t.partial && t.paths_done == 300 && t.acc == alone.acc,
            "a cell's statistics differ from the cell run alone"
        );
    }
    let stop = Some(std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true)));
    let stopped = runner::run_cells(
        &refs,
        &engine,
        &RunOptions { stop, batch: Some(125), ..RunOptions::default() },
    )
    .unwrap();
    assert!(
        stopped.iter().all(|o| o.partial && o.paths_done < 300),
        "{:?}",
        stopped.iter().map(|o| o.paths_done).collect::<Vec<_>>()
    );
}

/// Mesa's llvmpipe (lavapipe) ends every loop of an invocation once it has run 65535
/// loop iterations in all: a 30-agent tree's 800 steps in one dispatch came back
/// stopped at step 536 (its later checkpoints never written) and passed for a result.
/// Its dispatches now stay under the limit, and a live path cut short is an error.
#[test]
fn a_large_formations_long_run_takes_every_step_on_the_device() {
    let Some(ctx) = test_context() else { return };
    let res = Scenario {
        paths: 8,
        graph: "tree".parse().unwrap(),
        agents: Some(30),
        targets: "random".parse().unwrap(),
        init: "gaussian:0.2".parse().unwrap(),
        seed: 2,
        t_end: 8.0,
        checkpoints: 80,
        ..Scenario { dt: 0.01, ..Scenario::default() }
    }
    .resolve()
    .unwrap();
    let gpu = gpu_batches(&ctx, &res, &GpuRunOptions::default());
    for st in gpu.iter().flat_map(|b| &b.stats) {
        assert!(st.failed == 0 && st.final_step == res.grid.steps, "{st:?}");
    }
    let (g, t) = (concat(&gpu).1, concat(&cpu_batches(&mut TwinKernel, &res, 8)).1);
    assert!(g.iter().all(|&x| x > 0.0), "every checkpoint written");
    // The first checkpoints before f32 differences grow along the paths (later ones
    // part ways near collisions): the twin's.
    let n_ck = res.grid.n_checkpoints();
    let early = |v: &[f32]| v.chunks(n_ck).flat_map(|p| p[..20].to_vec()).collect::<Vec<f32>>();
    let (worst, _) = deviations(&early(&g), &early(&t));
    assert!(worst < 1e-3, "the twin's Φ differs by {worst:e}");
}

/// A large formation on the large kernel (one workgroup per path), one path, dt = 0.001.
fn large(graph: &str, agents: usize, dim: usize, scheme: Scheme, t_end: f64) -> Resolved {
    large_dt(graph, agents, dim, scheme, t_end, 0.001)
}

/// [`large`] with steps of `dt`.
fn large_dt(
    graph: &str,
    agents: usize,
    dim: usize,
    scheme: Scheme,
    t_end: f64,
    dt: f64,
) -> Resolved {
    Scenario {
        paths: 1,
        graph: graph.parse().unwrap(),
        agents: Some(agents),
        dim: Some(dim),
        targets: "random".parse().unwrap(),
        init: "gaussian:0.05".parse().unwrap(),
        schedule: "none".parse().unwrap(),
        scheme,
        t_end,
        checkpoints: 40,
        ..Scenario { dt, ..Scenario::default() }
    }
    .resolve()
    .unwrap()
}

/// The large kernel's bound on its loop iterations per step holds where llvmpipe's loop
/// limit bites (a hub's edges in one invocation, a hub's edges in segments, many agents
/// per invocation, a dense graph, Heun's extra phases in 3-D, with a hub too, a star
/// of 40 000 agents that did not fit one noise group before hub segments), and is
/// close enough to let dispatches run hundreds of steps (the bound once counted every
/// edge per invocation: a 1000-agent circle ran 4 steps per dispatch). Each run takes
/// three dispatches at the bound's length and runs every step as the CPU twin does.
#[test]
fn large_formations_run_every_step_within_the_loop_limit() {
    use formation_ensemble::gpu::engine::{
        loop_iteration_limit, EmKernel, LLVMPIPE_LOOP_ITERATIONS,
    };
    use formation_ensemble::gpu::shaders::PhiloxMul;
    let Some(ctx) = test_context() else { return };
    // A star's centre makes the drift stiff (about its degree): steps short enough.
    for (graph, agents, dim, scheme, dt) in [
        ("star", 250, 2, Scheme::Em, 0.001),
        ("star", 1500, 2, Scheme::Em, 0.0002),
        ("circle", 1000, 2, Scheme::Em, 0.001),
        ("complete", 40, 2, Scheme::Lm, 0.001),
        ("path", 600, 1, Scheme::Em, 0.001),
        ("circle", 200, 3, Scheme::LmHeun, 0.001),
        ("star", 700, 3, Scheme::LmHeun, 0.0005),
        ("star", 40_000, 2, Scheme::Em, 0.00001),
    ] {
        let probe = large_dt(graph, agents, dim, scheme, 1.0, dt);
        let kernel =
            EmKernel::with_mul(&ctx, &probe, Some(KernelKind::Large), PhiloxMul::Halves).unwrap();
        let per_dispatch =
            kernel.steps_within_loop_limit(LLVMPIPE_LOOP_ITERATIONS, probe.record.eps.len());
        if graph == "circle" && agents == 1000 {
            assert!(
                per_dispatch >= 256,
                "a 1000-agent circle's dispatches under llvmpipe's limit: {per_dispatch} steps"
            );
        }
        if graph == "star" && agents == 40_000 {
            // Its centre summed alone, llvmpipe cut it short at step 2 of a dispatch; a
            // dispatch is at least one noise group.
            assert!(
                per_dispatch >= formation_ensemble::rng::NOISE_GROUP_ALIGN as u64,
                "a 40 000-agent star: {per_dispatch} steps"
            );
        }
        // Three dispatches of the bound's length (where there is a limit), the last one short.
        let steps = loop_iteration_limit(&ctx).map_or(300, |_| 2 * per_dispatch + per_dispatch / 2);
        let res = large_dt(graph, agents, dim, scheme, steps as f64 * dt, dt);
        assert_eq!(res.grid.steps as u64, steps);
        let opts = GpuRunOptions {
            kernel: Some(KernelKind::Large),
            philox_mul: Some(PhiloxMul::Halves),
            ..GpuRunOptions::default()
        };
        let gpu = gpu_batches(&ctx, &res, &opts);
        let st = &gpu[0].stats[0];
        assert!(st.failed == 0 && st.final_step == res.grid.steps, "{graph} N = {agents}: {st:?}");
        let (g, t) = (concat(&gpu).1, concat(&cpu_batches(&mut TwinKernel, &res, 1)).1);
        assert!(g.iter().all(|&x| x > 0.0), "{graph} N = {agents}: every checkpoint written");
        let (worst, _) = deviations(&g, &t);
        assert!(worst < 1e-3, "{graph} N = {agents}: the twin's Φ differs by {worst:e}");
    }
}

/// A dispatch that llvmpipe's loop limit cuts short marks its live paths, so that the
/// batch is refused even when a later dispatch of the batch runs to its end (the final
/// step alone would then look complete): on each kernel, a first dispatch past the limit
/// and a short last one within it. A 300-agent star's hub segment sums 256 edges a step,
/// so 400 steps are past the limit; the paper's circle on the small kernel (its loops unrolled but
/// one per noise group of four steps), 300,000 steps.
#[test]
fn a_dispatch_cut_short_by_the_driver_is_an_error_even_when_a_later_one_completes() {
    use formation_ensemble::gpu::engine::loop_iteration_limit;
    let Some(ctx) = test_context() else { return };
    let circle =
        Scenario { paths: 1, t_end: 300.1, ..Scenario { dt: 0.001, ..Scenario::default() } }
            .resolve()
            .unwrap();
    for (res, kind, first) in [
        (large("star", 300, 2, Scheme::Em, 0.5), KernelKind::Large, 400),
        (circle, KernelKind::Small, 300_000),
    ] {
        assert!(res.grid.steps > first);
        let opts = GpuRunOptions {
            kernel: Some(kind),
            dispatch_steps: Some(first),
            ..GpuRunOptions::default()
        };
        let out = run_paths(&ctx, &res, 0, 1, &opts, &|_| true, &mut |_| Ok(()));
        match loop_iteration_limit(&ctx) {
            Some(_) => {
                let err = out
                    .expect_err("a dispatch past the loop limit must not pass for a result")
                    .to_string();
                assert!(
                    err.contains("without a failure")
                        && err.contains(&format!("of {}", res.grid.steps)),
                    "{err}"
                );
                assert!(
                    err.contains("--backend cpu"),
                    "the error names a backend that runs it: {err}"
                );
            }
            None => {
                out.unwrap();
            }
        }
    }
}

/// Both WGSL kernels record Φ at T where the checkpoint spacing does not divide the steps
/// (2000 steps, 7 checkpoints: every 285 steps and at step 2000), across dispatch and
/// batch boundaries: the last checkpoint is each path's Φ(T), and every checkpoint the
/// twin's within the drivers' rounding.
#[test]
fn the_kernels_record_the_last_step_where_the_checkpoints_do_not_divide_the_steps() {
    let Some(ctx) = test_context() else { return };
    let res =
        Scenario { paths: 100, checkpoints: 7, ..near_target("circle", 5, None, "paper").scenario }
            .resolve()
            .unwrap();
    let n_ck = res.grid.n_checkpoints();
    assert_eq!((res.grid.steps, res.grid.checkpoint_every, n_ck), (2000, 285, 9));
    let twin = concat(&cpu_batches(&mut TwinKernel, &res, 30));
    for kind in [KernelKind::Small, KernelKind::Large] {
        let opts = GpuRunOptions {
            kernel: Some(kind),
            max_batch_paths: Some(30),
            target_dispatch_ms: 0.5,
            ..Default::default()
        };
        let batches = gpu_batches(&ctx, &res, &opts);
        for b in &batches {
            for p in 0..b.n_paths as usize {
                let last = b.phi[p * n_ck + n_ck - 1] as f64;
                assert!(
                    (last - b.final_phi[p]).abs() <= 1e-6 * b.final_phi[p],
                    "{kind:?}: Φ(T) {} but {last}",
                    b.final_phi[p]
                );
            }
        }
        let gpu = concat(&batches);
        let (worst, median) = deviations(&gpu.1, &twin.1);
        assert!(worst < 1e-4 && median < 1e-5, "{kind:?}: the GPU's checkpoints and the twin's differ by {worst:e} (median {median:e})");
    }
}
