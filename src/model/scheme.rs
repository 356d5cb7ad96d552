//! Time-stepping schemes for eq. (SGS). Each is Euler–Maruyama's step with at most two
//! changes, which the kernels switch independently:
//!
//! - *averaged noise* (Leimkuhler–Matthews): the edge's normal ξ_n is replaced by
//!   (ξ_n + ξ_{n+1})/2, the mean of this step's and the next step's normal of the same
//!   Philox stream. One fresh normal per edge and step, as Euler–Maruyama; for a linear
//!   relaxation of any rate k the stationary variance is exact for every k·h < 2, where
//!   Euler–Maruyama's is 1/(1 − k·h/2) too large.
//! - *trapezoidal drift* (Heun's predictor–corrector on the drift): the Euler–Maruyama
//!   step gives x̄; the step taken is x̄ + h/2·(f(x̄) − f(x)), i.e. the drift is the mean of
//!   its values at both ends and the noise term stays g(x)·ΔW. This is the explicit
//!   weak-order-2 scheme for additive noise (Kloeden–Platen 15.1); it costs a second drift
//!   evaluation.
//!
//! The noise stream is the same for every scheme, so that paths of different schemes
//! share their Brownian increments.

use crate::error::{Error, Result};

/// A time-stepping scheme.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Scheme {
    /// Itô Euler–Maruyama (eq. SGS as written), the default.
    #[default]
    Em,
    /// Euler–Maruyama with Leimkuhler–Matthews noise averaging.
    Lm,
    /// Euler–Maruyama with the trapezoidal (Heun) drift.
    Heun,
    /// Both: averaged noise and the trapezoidal drift.
    LmHeun,
}

crate::serde_via_str!(Scheme);

/// Bit of [`Scheme::code`]: the noise is averaged over two steps.
pub const SCHEME_AVERAGED_NOISE: u32 = 1;
/// Bit of [`Scheme::code`]: the drift is corrected at the predicted point.
pub const SCHEME_TRAPEZOIDAL_DRIFT: u32 = 2;

impl Scheme {
    /// Every scheme.
    pub const ALL: [Scheme; 4] = [Scheme::Em, Scheme::Lm, Scheme::Heun, Scheme::LmHeun];

    /// Its name, as the command line takes it.
    pub fn name(self) -> &'static str {
        match self {
            Scheme::Em => "em",
            Scheme::Lm => "lm",
            Scheme::Heun => "heun",
            Scheme::LmHeun => "lm-heun",
        }
    }

    /// True when the normals are averaged over two steps.
    pub fn averaged_noise(self) -> bool {
        matches!(self, Scheme::Lm | Scheme::LmHeun)
    }

    /// True when the drift is the trapezoidal (Heun) one.
    pub fn trapezoidal_drift(self) -> bool {
        matches!(self, Scheme::Heun | Scheme::LmHeun)
    }

    /// The kernels' code: [`SCHEME_AVERAGED_NOISE`] | [`SCHEME_TRAPEZOIDAL_DRIFT`].
    pub fn code(self) -> u32 {
        (self.averaged_noise() as u32) * SCHEME_AVERAGED_NOISE
            + (self.trapezoidal_drift() as u32) * SCHEME_TRAPEZOIDAL_DRIFT
    }

    /// Drift evaluations per step.
    pub fn drift_evaluations(self) -> u32 {
        1 + self.trapezoidal_drift() as u32
    }
}

/// The Leimkuhler–Matthews normal of an edge: `(ξ_n + ξ_{n+1})/2`, in `f32` as every
/// kernel computes it (the `f64` reference widens the result).
#[inline(always)]
pub fn averaged_normal(xi_n: f32, xi_next: f32) -> f32 {
    0.5 * (xi_n + xi_next)
}

impl std::str::FromStr for Scheme {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        Scheme::ALL.into_iter().find(|x| x.name() == s).ok_or_else(|| {
            Error::invalid(
                "--scheme",
                format!("unknown scheme '{s}'"),
                "em (Euler–Maruyama), lm (Leimkuhler–Matthews noise averaging), heun (trapezoidal drift), lm-heun (both)",
            )
        })
    }
}

impl std::fmt::Display for Scheme {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_codes_are_the_two_bits() {
        for s in Scheme::ALL {
            assert_eq!(s.name().parse::<Scheme>().unwrap(), s);
        }
        assert_eq!(Scheme::ALL.map(Scheme::code), [0, 1, 2, 3]);
        let e = "rk4".parse::<Scheme>().unwrap_err().to_string();
        assert!(e.contains("--scheme") && e.contains("rk4") && e.contains("lm-heun"), "{e}");
    }
}
