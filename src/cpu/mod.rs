//! CPU integrators: the `f64` reference ([`reference`]), one path at a time, and the `f32`
//! twins of the WGSL kernels ([`em_small`], [`em_large`], [`em_common`]) with the same
//! names and structure as `shaders/*.wgsl`.

pub mod backend;
pub mod em_common;
pub mod em_large;
pub mod em_small;
pub mod lanes;
pub mod reference;
