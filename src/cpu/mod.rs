//! CPU integrators: the `f64` reference ([`reference`]), one path at a time.

pub mod reference;
