//! The GPU side (cargo feature `gpu`): one [`GpuContext`] (instance, adapter, device,
//! queue), the kernels of `shaders/` as structs that own their pipelines ([`engine`]),
//! and the composition of the WGSL sources ([`shaders`]). The Pod twins of the shaders'
//! structs live in [`crate::kernel::types`].

pub mod context;
pub mod engine;
pub mod shaders;

pub use context::{AdapterChoice, GpuContext};

/// The environment variable that turns "no adapter" into a test failure (set in CI).
pub const REQUIRE_GPU_ENV: &str = "FORMATION_REQUIRE_GPU";

/// A context on any adapter (software included) for tests and benches: `None`, with the
/// reason printed, when there is none — unless [`REQUIRE_GPU_ENV`] is set, which makes
/// that a panic so CI can never skip the GPU tests silently.
pub fn test_context() -> Option<GpuContext> {
    match GpuContext::new(&AdapterChoice { name: std::env::var("FORMATION_ADAPTER").ok(), allow_software: true }) {
        Ok(ctx) => Some(ctx),
        Err(e) => {
            if std::env::var_os(REQUIRE_GPU_ENV).is_some_and(|v| !v.is_empty() && v != "0") {
                panic!("{REQUIRE_GPU_ENV} is set but no adapter could be used: {e}");
            }
            eprintln!("skipping GPU test: {e}");
            None
        }
    }
}
