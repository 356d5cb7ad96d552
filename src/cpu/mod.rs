//! The CPU side: the `f64` reference ([`mod@reference`]), one path at a time; the `f32`
//! twins of the WGSL kernels ([`em_small`], [`em_large`], [`em_common`]) with the same
//! names and structure as `shaders/*.wgsl` (the checkpoint binning's too:
//! [`bin_checkpoints`]); the lane kernel ([`lanes`]); and the CPU backends as kernels of
//! the batch driver ([`backend`]).

pub mod backend;
pub mod bin_checkpoints;
pub mod em_common;
pub mod em_large;
pub mod em_small;
pub mod lanes;
pub mod reference;
