//! Cooling schedules σ(t): the magnitude λ_ij·|a_i − a_j| of each edge's noise. The
//! paper's schedule is `exp` (eq. LAMBDA); `log` is the classical logarithmic schedule of
//! simulated annealing; `none` is the deterministic system (eq. MODEL).

use crate::error::{Error, Result};

/// A cooling schedule.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Schedule {
    /// σ(t) = c1·exp(−c2·t), the paper's (eq. LAMBDA).
    Exp,
    /// σ(t) = 0: the deterministic system.
    None,
    /// σ(t) = c1.
    Constant,
    /// σ(t) = c1 / sqrt(ln(e + c2·t)).
    Log,
}

/// A schedule with its constants.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Cooling {
    /// The schedule's shape (default: `exp`).
    pub schedule: Schedule,
    /// Noise level c1 (default: 0.5, the paper's).
    pub c1: f64,
    /// Cooling rate c2 (default: 0.001, the paper's).
    pub c2: f64,
}

impl Default for Cooling {
    fn default() -> Self {
        Cooling { schedule: Schedule::Exp, c1: 0.5, c2: 0.001 }
    }
}

impl std::str::FromStr for Schedule {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "exp" => Ok(Schedule::Exp),
            "none" => Ok(Schedule::None),
            "constant" => Ok(Schedule::Constant),
            "log" => Ok(Schedule::Log),
            _ => Err(Error::invalid(
                "--schedule",
                format!("unknown schedule '{s}'"),
                "exp (c1·exp(−c2·t)), none, constant (c1), log (c1/sqrt(ln(e + c2·t)))",
            )),
        }
    }
}

impl std::fmt::Display for Schedule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Schedule::Exp => "exp",
            Schedule::None => "none",
            Schedule::Constant => "constant",
            Schedule::Log => "log",
        })
    }
}

impl Cooling {
    /// Checks the constants: c1 ≥ 0 and c2 ≥ 0, finite.
    pub fn validate(&self) -> Result<()> {
        for (field, v) in [("--c1", self.c1), ("--c2", self.c2)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::invalid(
                    field,
                    crate::error::show_num(v),
                    "a finite number ≥ 0",
                ));
            }
        }
        Ok(())
    }

    /// The noise magnitude σ(t) at time t.
    pub fn sigma(&self, t: f64) -> f64 {
        match self.schedule {
            Schedule::Exp => self.c1 * (-self.c2 * t).exp(),
            Schedule::None => 0.0,
            Schedule::Constant => self.c1,
            Schedule::Log => self.c1 / (std::f64::consts::E + self.c2 * t).ln().sqrt(),
        }
    }

    /// True for the deterministic system (σ ≡ 0).
    pub fn is_deterministic(&self) -> bool {
        self.schedule == Schedule::None || self.c1 == 0.0
    }

    /// The schedule's code for the GPU kernels (0 exp, 1 none, 2 constant, 3 log).
    pub fn code(&self) -> u32 {
        match self.schedule {
            Schedule::Exp => 0,
            Schedule::None => 1,
            Schedule::Constant => 2,
            Schedule::Log => 3,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedules() {
        let c = Cooling::default();
        assert_eq!(c.sigma(0.0), 0.5);
        assert!((c.sigma(1000.0) - 0.5 * (-1.0f64).exp()).abs() < 1e-15);
        let log = Cooling { schedule: Schedule::Log, c1: 1.0, c2: 1.0 };
        assert!((log.sigma(0.0) - 1.0).abs() < 1e-15);
        assert!(log.sigma(100.0) < log.sigma(10.0));
        assert_eq!(Cooling { schedule: Schedule::None, ..c }.sigma(3.0), 0.0);
        assert!(Cooling { c1: -1.0, ..c }.validate().is_err());
        assert!("fast".parse::<Schedule>().is_err());
    }
}
