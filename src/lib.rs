//! formation-ensemble: large ensembles of the annealed decentralized formation-control
//! system of X. Chen, "Decentralized Formation Control with A Quadratic Lyapunov
//! Function", on the GPU (wgpu/WGSL) and on the CPU.
//!
//! * [`model`]: the paper's equations, graphs, formations and cooling schedules;
//! * [`rng`]: the one Philox4x32-10 noise stream and its layout;
//! * [`kernel`]: the backend-neutral kernel interface and the batch driver;
//! * [`cpu`]: the `f64` reference and the CPU kernels; [`gpu`]: the WGSL kernels.

pub mod cpu;
pub mod error;
pub mod figures;
#[cfg(feature = "gpu")]
pub mod gpu;
pub mod job;
pub mod kernel;
pub mod model;
pub mod plot;
pub mod report;
pub mod rng;
pub mod rundir;
pub mod runner;
pub mod scenario;
pub mod shard;
pub mod stats;
pub mod sweep;
pub mod verify;
pub mod whole;

pub use error::{Error, Result};

/// The unit tests' GPU contexts, like the binary, run without Mesa's device-select layer
/// where there is no desktop session (see
/// [`gpu::context::quiet_device_select_without_session`]); before main, while no other
/// thread can read the environment.
#[cfg(all(test, feature = "gpu"))]
#[ctor::ctor(unsafe)]
fn quiet_device_select_before_main() {
    gpu::context::quiet_device_select_without_session();
}
