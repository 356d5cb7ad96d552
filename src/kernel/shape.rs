//! The formation constants a kernel is built from, rounded to `f32` once: the small
//! kernel's baked-in graph and targets ([`SmallShape`]), the large kernel's graph and
//! target buffers ([`LargeShape`]), and the choice between the two kernels.

use crate::error::{Error, Result};
use crate::model::System;
use crate::scenario::Resolved;

/// Invocations per workgroup of the small kernel.
pub const SMALL_WORKGROUP: u32 = 64;
/// Invocations per workgroup of the large kernel (one workgroup per path).
pub const LARGE_WORKGROUP: u32 = 256;
/// Largest formation (agents) run by the small kernel.
pub const SMALL_MAX_AGENTS: usize = 32;
/// Largest edge count run by the small kernel.
pub const SMALL_MAX_EDGES: usize = 64;

/// Which kernel runs a system.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KernelKind {
    /// `em_small`: one invocation per path, the graph baked in.
    Small,
    /// `em_large`: one workgroup per path, the graph in buffers.
    Large,
}

impl KernelKind {
    /// The kernel a system runs on unless one is forced: small when it fits.
    pub fn for_system(sys: &System) -> KernelKind {
        if is_small(sys) {
            KernelKind::Small
        } else {
            KernelKind::Large
        }
    }

    /// `kind` if the system can run on it, else an error naming the limits.
    pub fn check(kind: KernelKind, sys: &System) -> Result<KernelKind> {
        if kind == KernelKind::Small && !is_small(sys) {
            return Err(Error::invalid(
                "kernel",
                format!("{} agents, {} edges for the small kernel", sys.n_agents(), sys.graph.n_edges()),
                format!("at most {SMALL_MAX_AGENTS} agents and {SMALL_MAX_EDGES} edges"),
            ));
        }
        Ok(kind)
    }
}

/// True when the small (one invocation per path) kernel runs this system.
pub fn is_small(sys: &System) -> bool {
    sys.n_agents() <= SMALL_MAX_AGENTS && sys.graph.n_edges() <= SMALL_MAX_EDGES
}

/// The `f32` kernels hold the targets (and a fixed a(0)) in single precision: refuses a
/// value that is finite in `f64` but not in `f32`, naming the option.
pub fn check_fits_f32(res: &Resolved) -> Result<()> {
    let fits = |x: f64| (x as f32).is_finite();
    if let Some(x) = res.system.targets.b.iter().find(|&&x| !fits(x)) {
        return Err(Error::invalid(
            "--targets",
            format!("coordinate {x:e} does not fit in single precision"),
            format!("|b| < {:e} for the f32 backends (--backend cpu --precision f64 or reference run it)", f32::MAX),
        ));
    }
    if let crate::model::InitialCondition::Fixed(a0) = &res.init {
        if let Some(x) = a0.iter().find(|&&x| !fits(x)) {
            return Err(Error::invalid(
                "--init",
                format!("coordinate {x:e} does not fit in single precision"),
                format!("|a(0)| < {:e} for the f32 backends (--backend cpu --precision f64 or reference run it)", f32::MAX),
            ));
        }
    }
    Ok(())
}

/// Target edge vector `b_j − b_i` of edge `e`, padded with zeros to three components.
pub fn target_edge_padded<T: Copy + Default>(sys: &System, e: usize, conv: impl Fn(f64) -> T) -> [T; 3] {
    let dim = sys.dim();
    let mut t = [T::default(); 3];
    for (k, tk) in t.iter_mut().enumerate().take(dim) {
        *tk = conv(sys.target_edges[e * dim + k]);
    }
    t
}

/// The formation constants the small kernel bakes into its header.
#[derive(Clone, Debug, PartialEq)]
pub struct SmallShape {
    /// Space dimension n.
    pub dim: usize,
    /// N·n.
    pub n_coords: usize,
    /// Edge endpoints (i, j).
    pub edges: Vec<(u32, u32)>,
    /// Targets b, flat.
    pub target: Vec<f32>,
    /// Target edge vectors b_j − b_i, padded to three components.
    pub target_edge: Vec<[f32; 3]>,
    /// Number of thresholds ε.
    pub n_eps: usize,
}

impl SmallShape {
    /// The constants of a system, rounded to `f32` as the shader header rounds them.
    pub fn new(sys: &System, n_eps: usize) -> Self {
        SmallShape {
            dim: sys.dim(),
            n_coords: sys.n_coords(),
            edges: sys.graph.edges().to_vec(),
            target: sys.targets.b.iter().map(|&v| v as f32).collect(),
            target_edge: (0..sys.graph.n_edges()).map(|e| target_edge_padded(sys, e, |v| v as f32)).collect(),
            n_eps,
        }
    }
}

/// The graph and target buffers of the large kernel, as the shader reads them.
#[derive(Clone, Debug, PartialEq)]
pub struct LargeShape {
    /// Agents N.
    pub n_agents: usize,
    /// Dimension n.
    pub dim: usize,
    /// Edges |E|.
    pub n_edges: usize,
    /// `edge_i[E], edge_j[E], csr_offsets[N + 1], csr_edges[2E]`.
    pub graph: Vec<u32>,
    /// `b[N·n]` then `b_j − b_i [E·n]`.
    pub targets: Vec<f32>,
    /// Number of thresholds ε.
    pub n_eps: usize,
}

impl LargeShape {
    /// The buffers of a system, as the GPU engine uploads them.
    pub fn new(sys: &System, n_eps: usize) -> Self {
        let csr = sys.graph.csr();
        let mut graph: Vec<u32> = sys.graph.edges().iter().map(|e| e.0).collect();
        graph.extend(sys.graph.edges().iter().map(|e| e.1));
        graph.extend(&csr.offsets);
        graph.extend(&csr.edge_ids);
        let mut targets: Vec<f32> = sys.targets.b.iter().map(|&v| v as f32).collect();
        targets.extend(sys.target_edges.iter().map(|&v| v as f32));
        LargeShape { n_agents: sys.n_agents(), dim: sys.dim(), n_edges: sys.graph.n_edges(), graph, targets, n_eps }
    }

    /// Offsets in [`LargeShape::graph`] of `edge_i`, `edge_j`, the CSR offsets and the CSR
    /// edges (the shader header's `*_OFFSET` constants).
    pub fn offsets(&self) -> [usize; 4] {
        let e = self.n_edges;
        [0, e, 2 * e, 2 * e + self.n_agents + 1]
    }

    /// N·n.
    pub fn n_coords(&self) -> usize {
        self.n_agents * self.dim
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::Scenario;

    #[test]
    fn large_buffers_have_the_documented_layout() {
        let res = Scenario {
            graph: "circle".parse().unwrap(),
            agents: Some(40),
            targets: "polygon:6".parse().unwrap(),
            init: "gaussian:0.05".parse().unwrap(),
            ..Scenario::default()
        }
        .resolve()
        .unwrap();
        let sh = LargeShape::new(&res.system, 3);
        assert_eq!(sh.offsets(), [0, 40, 80, 121]);
        assert_eq!(sh.graph.len(), 2 * 40 + 41 + 80);
        assert_eq!(KernelKind::for_system(&res.system), KernelKind::Large);
        assert!(KernelKind::check(KernelKind::Small, &res.system).is_err());
    }

    #[test]
    fn targets_beyond_f32_are_refused_not_a_panic() {
        let res = Scenario { targets: "polygon:1e39".parse().unwrap(), init: "gaussian:1".parse().unwrap(), ..Scenario::default() }
            .resolve()
            .unwrap();
        let e = check_fits_f32(&res).unwrap_err();
        assert!(e.is_bad_input() && e.to_string().contains("--targets"), "{e}");
        let ok = Scenario::default().resolve().unwrap();
        assert!(check_fits_f32(&ok).is_ok());
    }
}
