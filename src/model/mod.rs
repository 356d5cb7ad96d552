//! The formation-control model of Chen, "Decentralized Formation Control with A Quadratic
//! Lyapunov Function": one function per equation, named after it, in [`equations`].

pub mod equations;
pub mod formation;
pub mod graph;
pub mod schedule;
pub mod scheme;
pub mod stability;

pub use formation::{InitSpec, InitialCondition, TargetSpec, Targets};
pub use graph::{Graph, GraphSpec};
pub use schedule::{Cooling, Schedule};
pub use scheme::Scheme;

use crate::error::{Error, Result};

/// Serializes a type through its `Display` and deserializes it through its `FromStr`, so
/// that scenario files hold the same strings as the command line (`graph = "circle"`).
#[macro_export]
macro_rules! serde_via_str {
    ($t:ty) => {
        impl serde::Serialize for $t {
            fn serialize<S: serde::Serializer>(
                &self,
                s: S,
            ) -> std::result::Result<S::Ok, S::Error> {
                s.collect_str(self)
            }
        }
        impl<'de> serde::Deserialize<'de> for $t {
            fn deserialize<D: serde::Deserializer<'de>>(
                d: D,
            ) -> std::result::Result<Self, D::Error> {
                let s = <String as serde::Deserialize>::deserialize(d)?;
                s.parse().map_err(serde::de::Error::custom)
            }
        }
    };
}

/// A graph with its targets and cooling schedule: everything the equations need.
#[derive(Clone, Debug)]
pub struct System {
    /// The interaction graph.
    pub graph: Graph,
    /// The target formation q.
    pub targets: Targets,
    /// The cooling schedule σ(t).
    pub cooling: Cooling,
    /// Per edge (i, j): the target edge vector b_j − b_i, flat (|E| × n).
    pub target_edges: Vec<f64>,
}

impl System {
    /// Joins the parts, checking that the sizes agree.
    pub fn new(graph: Graph, targets: Targets, cooling: Cooling) -> Result<Self> {
        if graph.n_agents() != targets.n_agents() {
            return Err(Error::invalid(
                "--targets",
                format!(
                    "{} targets for a graph of {} agents",
                    targets.n_agents(),
                    graph.n_agents()
                ),
                "one target per agent",
            ));
        }
        cooling.validate()?;
        let d = targets.dim;
        let mut target_edges = Vec::with_capacity(graph.n_edges() * d);
        for &(i, j) in graph.edges() {
            for k in 0..d {
                target_edges.push(targets.b[j as usize * d + k] - targets.b[i as usize * d + k]);
            }
        }
        Ok(System { graph, targets, cooling, target_edges })
    }

    /// The space dimension n.
    pub fn dim(&self) -> usize {
        self.targets.dim
    }

    /// The number of agents N.
    pub fn n_agents(&self) -> usize {
        self.graph.n_agents()
    }

    /// The number of coordinates N·n of a configuration.
    pub fn n_coords(&self) -> usize {
        self.graph.n_agents() * self.targets.dim
    }

    /// The edges whose two targets coincide (b_i = b_j): reaching the targets means a
    /// collision of their agents, where eq. (DEFIU) defines u_ij as 0 and the noise
    /// λ_ij = σ(t)/|a_i − a_j| (eq. LAMBDA) grows without bound on the way.
    pub fn coincident_target_edges(&self) -> Vec<usize> {
        let d = self.dim();
        (0..self.graph.n_edges())
            .filter(|&e| self.target_edges[e * d..(e + 1) * d].iter().all(|&x| x == 0.0))
            .collect()
    }

    /// The edges whose two agents are at one point in the configuration `a` (a_i = a_j),
    /// where eqs. (DEFIU) and (LAMBDA) define u_ij and λ_ij as 0: such an edge moves
    /// neither of its agents while they coincide.
    pub fn coincident_edges(&self, a: &[f64]) -> Vec<usize> {
        let d = self.dim();
        let edges = self.graph.edges();
        (0..edges.len())
            .filter(|&e| {
                equations::edge_vector(a, d, edges[e].0 as usize, edges[e].1 as usize)
                    == nalgebra::Vector3::zeros()
            })
            .collect()
    }
}
