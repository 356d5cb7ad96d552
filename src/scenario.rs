//! A scenario: every option of a run, with documented defaults that reproduce the
//! paper's setting, and its resolution into the model's objects.

use crate::cpu::reference::{RecordOptions, TimeGrid};
use crate::error::{Error, Result};
use crate::model::{
    Cooling, GraphSpec, InitSpec, InitialCondition, Schedule, System, TargetSpec, Targets,
};

/// Everything that defines an ensemble run.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Scenario {
    /// Number of sample paths (default: 1000).
    pub paths: u64,
    /// The interaction graph (default: circle).
    pub graph: GraphSpec,
    /// Number of agents N (default: 5; a file graph takes its own).
    pub agents: Option<usize>,
    /// Space dimension n (default: that of the targets, 2 for the paper's).
    pub dim: Option<usize>,
    /// Target formation (default: paper).
    pub targets: TargetSpec,
    /// Initial condition (default: paper, eq. INIT1).
    pub init: InitSpec,
    /// Cooling schedule (default: exp).
    pub schedule: Schedule,
    /// Noise level c1 (default: 0.5).
    pub c1: f64,
    /// Cooling rate c2 (default: 0.001).
    pub c2: f64,
    /// Horizon T (default: 5000).
    pub t_end: f64,
    /// Step length dt (default: 0.05).
    pub dt: f64,
    /// Number of Φ checkpoints after t = 0 (default: 100).
    pub checkpoints: u32,
    /// Seed of every random stream (default: 1).
    pub seed: u64,
    /// Seed of the random tree and random targets (default: the seed).
    pub graph_seed: Option<u64>,
    /// Convergence thresholds ε on Φ (default: 0.1, 0.01, 0.001).
    pub eps: Vec<f64>,
    /// Edge length below which a near-collision is recorded (default: 0.05).
    pub collision_threshold: f64,
}

impl Default for Scenario {
    fn default() -> Self {
        let c = Cooling::default();
        Scenario {
            paths: 1000,
            graph: GraphSpec::Circle,
            agents: None,
            dim: None,
            targets: TargetSpec::Paper,
            init: InitSpec::Paper,
            schedule: c.schedule,
            c1: c.c1,
            c2: c.c2,
            t_end: 5000.0,
            dt: 0.05,
            checkpoints: 100,
            seed: 1,
            graph_seed: None,
            eps: vec![0.1, 0.01, 0.001],
            collision_threshold: 0.05,
        }
    }
}

/// A scenario turned into the objects the integrators use.
#[derive(Clone, Debug)]
pub struct Resolved {
    /// The scenario it came from.
    pub scenario: Scenario,
    /// Graph, targets and schedule.
    pub system: System,
    /// Each path's initial condition.
    pub init: InitialCondition,
    /// The time grid.
    pub grid: TimeGrid,
    /// What is recorded along each path.
    pub record: RecordOptions,
}

fn positive(field: &str, v: f64, allowed: &str) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(field, format!("{v}"), allowed))
    }
}

impl Scenario {
    /// Checks every field and builds the model; errors name the offending option.
    pub fn resolve(&self) -> Result<Resolved> {
        if self.paths == 0 {
            return Err(Error::invalid("--paths", "0", "an integer ≥ 1"));
        }
        if self.paths > u32::MAX as u64 {
            return Err(Error::invalid(
                "--paths",
                format!("{}", self.paths),
                "at most 2^32 − 1 paths (the Philox path counter is 32 bits)",
            ));
        }
        positive("--dt", self.dt, "a finite number > 0")?;
        positive("--t-end", self.t_end, "a finite number > 0")?;
        if self.dt > self.t_end {
            return Err(Error::invalid(
                "--dt",
                format!("{} is longer than --t-end {}", self.dt, self.t_end),
                "dt ≤ t-end",
            ));
        }
        let steps = (self.t_end / self.dt).round();
        if steps > u32::MAX as f64 {
            return Err(Error::invalid(
                "--t-end",
                format!("{steps} steps of dt = {}", self.dt),
                "at most 2^32 − 1 steps",
            ));
        }
        let steps = steps as u32;
        if self.checkpoints == 0 || self.checkpoints > steps {
            return Err(Error::invalid(
                "--checkpoints",
                format!("{}", self.checkpoints),
                format!("1 ..= the number of steps ({steps})"),
            ));
        }
        if self.eps.is_empty() || self.eps.iter().any(|e| !(e.is_finite() && *e > 0.0)) {
            return Err(Error::invalid(
                "--eps",
                format!("{:?}", self.eps),
                "a comma-separated list of positive numbers, e.g. 0.1,0.01,0.001",
            ));
        }
        if self.eps.len() > 8 {
            return Err(Error::invalid(
                "--eps",
                format!("{} thresholds", self.eps.len()),
                "at most 8 thresholds",
            ));
        }
        positive(
            "--collision-threshold",
            self.collision_threshold,
            "a finite number > 0",
        )?;
        if let Some(d) = self.dim {
            if !(1..=3).contains(&d) {
                return Err(Error::invalid("--dim", format!("{d}"), "1, 2 or 3"));
            }
        }
        let cooling = Cooling {
            schedule: self.schedule,
            c1: self.c1,
            c2: self.c2,
        };
        cooling.validate()?;
        let graph_seed = self.graph_seed.unwrap_or(self.seed);
        let agents = match (&self.graph, self.agents) {
            (GraphSpec::File(_), a) => a,
            (_, a) => Some(a.unwrap_or(5)),
        };
        let graph = self.graph.build(agents, graph_seed)?;
        let targets = Targets::build(&self.targets, graph.n_agents(), self.dim, graph_seed)?;
        let init = InitialCondition::build(&self.init, &targets)?;
        let system = System::new(graph, targets, cooling)?;
        let grid = TimeGrid {
            dt: self.dt,
            steps,
            checkpoint_every: (steps / self.checkpoints).max(1),
        };
        let record = RecordOptions {
            eps: self.eps.clone(),
            collision_threshold: self.collision_threshold,
            ..RecordOptions::default()
        };
        Ok(Resolved {
            scenario: self.clone(),
            system,
            init,
            grid,
            record,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers_circle() {
        let r = Scenario::default().resolve().unwrap();
        assert_eq!(
            r.system.graph.edges(),
            &[(0, 1), (1, 2), (2, 3), (3, 4), (0, 4)]
        );
        assert_eq!(r.grid.steps, 100_000);
        assert_eq!(r.grid.n_checkpoints(), 101);
        assert!(r.init.is_fixed());
    }

    #[test]
    fn bad_fields_are_named() {
        let cases: Vec<(Scenario, &str)> = vec![
            (
                Scenario {
                    paths: 0,
                    ..Default::default()
                },
                "--paths",
            ),
            (
                Scenario {
                    dt: 0.0,
                    ..Default::default()
                },
                "--dt",
            ),
            (
                Scenario {
                    dt: f64::NAN,
                    ..Default::default()
                },
                "--dt",
            ),
            (
                Scenario {
                    t_end: -1.0,
                    ..Default::default()
                },
                "--t-end",
            ),
            (
                Scenario {
                    eps: vec![0.1, -1.0],
                    ..Default::default()
                },
                "--eps",
            ),
            (
                Scenario {
                    agents: Some(1),
                    graph: GraphSpec::Star,
                    ..Default::default()
                },
                "--agents",
            ),
            (
                Scenario {
                    agents: Some(6),
                    ..Default::default()
                },
                "--targets",
            ),
            (
                Scenario {
                    dim: Some(4),
                    ..Default::default()
                },
                "--dim",
            ),
            (
                Scenario {
                    c1: -0.5,
                    ..Default::default()
                },
                "--c1",
            ),
        ];
        for (s, field) in cases {
            let e = s.resolve().unwrap_err();
            assert!(e.is_bad_input(), "{e}");
            assert!(e.to_string().contains(field), "{field}: {e}");
        }
    }
}
