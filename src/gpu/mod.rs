//! The GPU side (cargo feature `gpu`): one [`GpuContext`] (instance, adapter, device,
//! queue), the kernels of `shaders/` as structs that own their pipelines ([`engine`]),
//! and the composition of the WGSL sources ([`shaders`]). The Pod twins of the shaders'
//! structs live in [`crate::kernel::types`].

pub mod context;
pub mod engine;
pub mod shaders;

pub use context::{AdapterChoice, GpuContext};
