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
/// Edges of a hub's segment in the large kernel: an agent of higher degree (a hub) has
/// its edges summed in segments of this many by several invocations at once, then its
/// owner adds the segments' partial sums (as many segments as a workgroup has
/// invocations balances the two: a hub of degree D costs about D/256 of each).
pub const HUB_SEGMENT: usize = LARGE_WORKGROUP as usize;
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
                format!(
                    "{} agents, {} edges for the small kernel",
                    sys.n_agents(),
                    sys.graph.n_edges()
                ),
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

/// The `f32` kernels hold the targets (and a fixed a(0)), the schedule's constants and the
/// time grid in single precision: refuses a value that is finite in `f64` but not in
/// `f32`, naming the option. (An infinite c2 made σ(0) = c1·exp(−∞·0) NaN, so every path
/// failed; a c2·t past `f32` made the log schedule's σ 0 instead of c1/√ln(c2·t).)
pub fn check_fits_f32(res: &Resolved) -> Result<()> {
    let fits = |x: f64| (x as f32).is_finite();
    let refuse = |field: &str, what: String, allowed: &str| {
        Error::invalid(
            field,
            format!("{what} does not fit in single precision"),
            format!("{allowed} < {:e} for the f32 backends (--backend cpu --precision f64 or reference run it)", f32::MAX),
        )
    };
    let cooling = &res.system.cooling;
    let noisy = !cooling.is_deterministic();
    if noisy && !fits(cooling.c1) {
        return Err(refuse("--c1", crate::error::show_num(cooling.c1), "c1"));
    }
    let uses_c2 = noisy
        && matches!(cooling.schedule, crate::model::Schedule::Exp | crate::model::Schedule::Log);
    if uses_c2 && !fits(cooling.c2) {
        return Err(refuse("--c2", crate::error::show_num(cooling.c2), "c2"));
    }
    let dt = res.grid.dt;
    if !fits(dt) {
        return Err(refuse("--dt", crate::error::show_num(dt), "dt"));
    }
    // Below the smallest normal f32, Φ < ε is decided among subnormals, which a GPU may
    // flush to 0 (WGSL allows it), and an ε below the smallest f32 rounds to 0 itself.
    let normal = f32::MIN_POSITIVE as f64;
    if let Some(&e) = res.record.eps.iter().find(|&&e| e < normal) {
        return Err(Error::invalid(
            "--eps",
            format!(
                "{} is below single precision's smallest normal number",
                crate::error::show_num(e)
            ),
            format!(
                "ε ≥ {:e} for the f32 backends (--backend cpu --precision f64 or reference run it)",
                f32::MIN_POSITIVE
            ),
        ));
    }
    // The kernels' time of the last step, as they compute it (step·dt in f32).
    let t_last = res.grid.steps as f32 * dt as f32;
    if !t_last.is_finite() {
        return Err(refuse("--t-end", crate::error::show_rounded(res.grid.t_end()), "T"));
    }
    if uses_c2
        && cooling.schedule == crate::model::Schedule::Log
        && !(std::f32::consts::E + cooling.c2 as f32 * t_last).is_finite()
    {
        return Err(refuse(
            "--c2",
            format!("c2·T = {}", crate::error::show_in_digits(cooling.c2 * res.grid.t_end(), 3)),
            "c2·T (the log schedule's ln(e + c2·t))",
        ));
    }
    if let Some(x) = res.system.targets.b.iter().find(|&&x| !fits(x)) {
        return Err(Error::invalid(
            "--targets",
            format!("coordinate {x:e} does not fit in single precision"),
            format!("|b| < {:e} for the f32 backends (--backend cpu --precision f64 or reference run it)", f32::MAX),
        ));
    }
    // u_ij divides <b_j − b_i, a_j − a_i> by |a_j − a_i|² (eq. DEFIU), both about
    // |b_j − b_i|² near the targets: where that square overflows f32, every path fails.
    let sys = &res.system;
    let too_long = |a: &[f64]| {
        let mut lengths = vec![0.0; sys.graph.n_edges()];
        crate::model::equations::edge_lengths(sys, a, &mut lengths);
        lengths.into_iter().enumerate().find(|&(_, l)| !fits(l * l))
    };
    let named = |e: usize, l: f64| {
        let (i, j) = sys.graph.edges()[e];
        format!("edge {e} = ({i}, {j}) is {} long: its square", crate::error::show_in_digits(l, 3))
    };
    if let Some((e, l)) = too_long(&sys.targets.b) {
        return Err(refuse("--targets", format!("the target {}", named(e, l)), "|b_j − b_i|²"));
    }
    if let crate::model::InitialCondition::Fixed(a0) = &res.init {
        if let Some(x) = a0.iter().find(|&&x| !fits(x)) {
            return Err(Error::invalid(
                "--init",
                format!("coordinate {x:e} does not fit in single precision"),
                format!("|a(0)| < {:e} for the f32 backends (--backend cpu --precision f64 or reference run it)", f32::MAX),
            ));
        }
        if let Some((e, l)) = too_long(a0) {
            return Err(refuse("--init", format!("a(0)'s {}", named(e, l)), "|a_j(0) − a_i(0)|²"));
        }
    }
    // A path whose Φ(a(0)) overflows f32 fails at once, however far Φ would fall: refused
    // where a(0) is fixed, and where a random a(0)'s mean Φ does (its paths beyond f32
    // in the tail fail and are counted as failed).
    let phi0 = res.init.mean_initial_phi(&res.system.targets);
    if !fits(phi0) {
        let phi0_text = crate::error::show_in_digits(phi0, 3);
        let spread = match &res.init {
            crate::model::InitialCondition::Fixed(_) => None,
            crate::model::InitialCondition::Gaussian { sigma } => Some(("gaussian σ =", *sigma)),
            crate::model::InitialCondition::Box { half } => Some(("box half-width", *half)),
        };
        let what = match spread {
            None => format!("Φ(a(0)) = {phi0_text}"),
            Some((name, x)) => format!(
                "{name} {} gives a mean Φ(a(0)) of {phi0_text}, which",
                crate::error::show_num(x)
            ),
        };
        return Err(refuse("--init", what, "Φ(a(0))"));
    }
    Ok(())
}

/// Target edge vector `b_j − b_i` of edge `e`, padded with zeros to three components.
pub fn target_edge_padded<T: Copy + Default>(
    sys: &System,
    e: usize,
    conv: impl Fn(f64) -> T,
) -> [T; 3] {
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
            target_edge: (0..sys.graph.n_edges())
                .map(|e| target_edge_padded(sys, e, |v| v as f32))
                .collect(),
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
    /// `edge_i[E], edge_j[E], csr_offsets[N + 1], csr_edges[2E]`, then the hubs
    /// (agents of degree above [`HUB_SEGMENT`]): `hub_agent[H], hub_segments[H + 1]`
    /// (each hub's first segment; the last entry is S), `segment_agent[S],
    /// segment_begin[S]` (a segment's hub and first CSR slot; it ends [`HUB_SEGMENT`]
    /// slots later or at the hub's last edge).
    pub graph: Vec<u32>,
    /// Hubs H.
    pub n_hubs: usize,
    /// Hub segments S.
    pub n_segments: usize,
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
        let hubs = hub_segments(&csr.offsets);
        let (n_hubs, n_segments) = (hubs.agent.len(), hubs.segment_agent.len());
        graph.extend(&hubs.agent);
        graph.extend(&hubs.first_segment);
        graph.extend(&hubs.segment_agent);
        graph.extend(&hubs.segment_begin);
        let mut targets: Vec<f32> = sys.targets.b.iter().map(|&v| v as f32).collect();
        targets.extend(sys.target_edges.iter().map(|&v| v as f32));
        LargeShape {
            n_agents: sys.n_agents(),
            dim: sys.dim(),
            n_edges: sys.graph.n_edges(),
            graph,
            n_hubs,
            n_segments,
            targets,
            n_eps,
        }
    }

    /// Offsets in [`LargeShape::graph`] of `edge_i`, `edge_j`, the CSR offsets and the CSR
    /// edges (the shader header's `*_OFFSET` constants).
    pub fn offsets(&self) -> [usize; 4] {
        let e = self.n_edges;
        [0, e, 2 * e, 2 * e + self.n_agents + 1]
    }

    /// Offsets in [`LargeShape::graph`] of `hub_agent`, `hub_segments`, `segment_agent`
    /// and `segment_begin` (the shader header's `HUB_*`/`SEGMENT_*` offsets).
    pub fn hub_offsets(&self) -> [usize; 4] {
        let hub_agent = 4 * self.n_edges + self.n_agents + 1;
        let hub_segments = hub_agent + self.n_hubs;
        let segment_agent = hub_segments + self.n_hubs + 1;
        [hub_agent, hub_segments, segment_agent, segment_agent + self.n_segments]
    }

    /// Agent `i`'s degree (from the CSR offsets).
    pub fn degree(&self, i: usize) -> u32 {
        let co = self.offsets()[2];
        self.graph[co + i + 1] - self.graph[co + i]
    }

    /// True when agent `i` is a hub (degree above [`HUB_SEGMENT`]), as the shader's
    /// `is_hub` asks it (no lookup without hubs).
    pub fn is_hub(&self, i: usize) -> bool {
        self.n_hubs > 0 && is_hub_degree(self.degree(i))
    }

    /// `f32`s of scratch one path needs on the device: two slots of `E·n` (each edge's
    /// increment, and Heun's drift part) and two of `S·n` (each hub segment's partial
    /// sums of those).
    pub fn scratch_per_path(&self) -> usize {
        2 * (self.n_edges + self.n_segments) * self.dim
    }

    /// N·n.
    pub fn n_coords(&self) -> usize {
        self.n_agents * self.dim
    }
}

/// The hubs of a CSR adjacency and their segments (see [`LargeShape::graph`]).
struct HubSegments {
    agent: Vec<u32>,
    first_segment: Vec<u32>,
    segment_agent: Vec<u32>,
    segment_begin: Vec<u32>,
}

/// True for a hub's degree: above [`HUB_SEGMENT`].
fn is_hub_degree(degree: u32) -> bool {
    degree as usize > HUB_SEGMENT
}

fn hub_segments(csr_offsets: &[u32]) -> HubSegments {
    let mut h = HubSegments {
        agent: vec![],
        first_segment: vec![],
        segment_agent: vec![],
        segment_begin: vec![],
    };
    for (i, w) in csr_offsets.windows(2).enumerate() {
        if is_hub_degree(w[1] - w[0]) {
            h.agent.push(i as u32);
            h.first_segment.push(h.segment_agent.len() as u32);
            for begin in (w[0]..w[1]).step_by(HUB_SEGMENT) {
                h.segment_agent.push(i as u32);
                h.segment_begin.push(begin);
            }
        }
    }
    h.first_segment.push(h.segment_agent.len() as u32);
    h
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
        assert_eq!(sh.graph.len(), 2 * 40 + 41 + 80 + 1);
        assert_eq!((sh.n_hubs, sh.n_segments), (0, 0));
        assert_eq!(sh.scratch_per_path(), 2 * 40 * 2);
        assert_eq!(KernelKind::for_system(&res.system), KernelKind::Large);
        assert!(KernelKind::check(KernelKind::Small, &res.system).is_err());
    }

    /// A star's hub (degree 2·256 + 88) gets three segments; in an edge-list graph an
    /// agent of degree 256 is no hub and one of 258 has two segments; the tables point
    /// into the CSR adjacency as documented.
    #[test]
    fn hubs_are_split_into_segments_of_their_csr_edges() {
        let star = Scenario {
            graph: "star".parse().unwrap(),
            agents: Some(2 * HUB_SEGMENT + 89),
            targets: "random".parse().unwrap(),
            init: "gaussian:0.05".parse().unwrap(),
            ..Scenario::default()
        }
        .resolve()
        .unwrap();
        let sh = LargeShape::new(&star.system, 3);
        let [ha, hs, sa, sb] = sh.hub_offsets();
        let co = sh.offsets()[2];
        assert_eq!((sh.n_hubs, sh.n_segments), (1, 3));
        assert_eq!(sh.graph.len(), sb + 3);
        assert_eq!(sh.graph[ha], 0, "the star's centre is agent 0");
        assert_eq!(&sh.graph[hs..hs + 2], &[0, 3]);
        assert_eq!(&sh.graph[sa..sa + 3], &[0, 0, 0]);
        let first = sh.graph[co];
        assert_eq!(
            &sh.graph[sb..sb + 3],
            &[first, first + HUB_SEGMENT as u32, first + 2 * HUB_SEGMENT as u32]
        );
        assert!(sh.is_hub(0) && !sh.is_hub(1));
        assert_eq!(sh.scratch_per_path(), 2 * (2 * HUB_SEGMENT + 88 + 3) * 2);

        // Edges as a file: agent 0 of degree exactly 256 (no hub), agent 300 of 258.
        let dir = std::env::temp_dir().join(format!("hubs-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("edges.txt");
        let mut text = String::new();
        for j in 1..=256 {
            text += &format!("0 {j}\n");
        }
        text += "256 300\n";
        for j in 257..300 {
            text += &format!("300 {j}\n");
        }
        for j in 301..515 {
            text += &format!("300 {j}\n");
        }
        std::fs::write(&file, text).unwrap();
        let res = Scenario {
            graph: format!("file:{}", file.display()).parse().unwrap(),
            targets: "random".parse().unwrap(),
            init: "gaussian:0.05".parse().unwrap(),
            ..Scenario::default()
        }
        .resolve()
        .unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        let sh = LargeShape::new(&res.system, 1);
        assert!(!sh.is_hub(0) && sh.is_hub(300));
        let [ha, hs, sa, _] = sh.hub_offsets();
        assert_eq!((sh.n_hubs, sh.n_segments), (1, 2));
        assert_eq!(
            (sh.graph[ha], &sh.graph[hs..hs + 2], &sh.graph[sa..sa + 2]),
            (300, &[0u32, 2][..], &[300u32, 300][..])
        );
    }

    /// A threshold below the smallest normal `f32` is refused on the `f32` backends; the
    /// kernels' thresholds decide `Φ < ε` as the `f64` comparison of the `f32` Φ does,
    /// also where ε's nearest `f32` lies below it (1 + 2^−52 rounds to 1, and Φ = 1 is
    /// below it).
    #[test]
    fn thresholds_decide_phi_below_eps_as_f64_does_and_subnormal_ones_are_refused() {
        let with_eps =
            |eps: Vec<f64>| Scenario { eps, t_end: 1.0, ..Scenario::default() }.resolve().unwrap();
        let e = check_fits_f32(&with_eps(vec![0.1, 1e-39])).unwrap_err();
        assert!(e.is_bad_input(), "{e}");
        assert!(
            e.to_string()
                .starts_with("invalid --eps: 1e-39 is below single precision's smallest normal number (allowed: ε ≥ 1.1754944e-38"),
            "{e}"
        );
        assert!(check_fits_f32(&with_eps(vec![f32::MIN_POSITIVE as f64, 1e-3])).is_ok());
        let above_one = 1.0f64.next_up();
        let res = with_eps(vec![above_one, 0.5]);
        // The GPU's and the scalar twin's thresholds (the lane kernel's: its own test).
        let t = crate::kernel::base_params(&res).eps[0];
        assert!(1.0f32 < t[0] && (1.0f32.next_up() as f64) >= above_one, "{t:?}");
        assert_eq!(t[1], 0.5);
    }

    #[test]
    fn targets_beyond_f32_are_refused_not_a_panic() {
        let res = Scenario {
            targets: "polygon:1e39".parse().unwrap(),
            init: "gaussian:1".parse().unwrap(),
            ..Scenario::default()
        }
        .resolve()
        .unwrap();
        let e = check_fits_f32(&res).unwrap_err();
        assert!(e.is_bad_input() && e.to_string().contains("--targets"), "{e}");
        let ok = Scenario::default().resolve().unwrap();
        assert!(check_fits_f32(&ok).is_ok());
    }

    /// An edge whose squared length overflows `f32`, among the targets or in a fixed a(0),
    /// is refused (the `f32` kernels failed every such path, where `f64` ran them); one
    /// just inside runs, and fails no path.
    #[test]
    fn edges_whose_square_overflows_f32_are_refused() {
        let check = |targets: &str, init: &str| {
            let s = Scenario {
                targets: targets.parse().unwrap(),
                init: init.parse().unwrap(),
                t_end: 1.0,
                paths: 16,
                ..Scenario::default()
            };
            let res = s.resolve().unwrap();
            check_fits_f32(&res).map(|_| res).map_err(|e| {
                assert!(e.is_bad_input(), "{e}");
                e.to_string()
            })
        };
        // A pentagon of radius 1e20: sides 2·sin(36°)·1e20 = 1.18e20, squares 1.4e40.
        let e = check("polygon:1e20", "gaussian:1").unwrap_err();
        assert!(
            e.starts_with("invalid --targets: the target edge 0 = (0, 1) is 1.18e20 long: its square does not fit in single precision (allowed: |b_j − b_i|² < 3.4028235e38"),
            "{e}"
        );
        // Radius 1.5e19: sides 1.76e19, squares 3.1e38.
        let res = check("polygon:1.5e19", "gaussian:1").unwrap();
        let out = crate::runner::run(
            &res,
            &crate::runner::Engine::Cpu(crate::cpu::backend::Precision::F32),
            &Default::default(),
            &mut |_| Ok(()),
        )
        .unwrap();
        assert_eq!((out.paths_done, out.acc.failed), (16, 0));
        // A fixed a(0) with agents 3 and 4 at ±1e20 on the x axis (centroid 0, the
        // targets'): the circle's edge 2 = (2, 3) is the first that long.
        let dir = tempfile::tempdir().unwrap();
        let a0 = dir.path().join("a0.txt");
        std::fs::write(&a0, "0 0\n0 1\n0 -1\n1e20 0\n-1e20 0\n").unwrap();
        let e = check("paper", &format!("file:{}", a0.display())).unwrap_err();
        assert!(
            e.starts_with(
                "invalid --init: a(0)'s edge 2 = (2, 3) is 1e20 long: its square does not fit"
            ),
            "{e}"
        );
    }

    /// Φ(a(0)) past `f32` (which fails every path at once in the `f32` kernels, however far
    /// Φ would fall) is refused for a fixed a(0), and for a random one whose mean Φ is;
    /// one just inside runs.
    #[test]
    fn an_initial_phi_beyond_f32_is_refused() {
        let check = |targets: &str, init: &str| {
            let s = Scenario {
                targets: targets.parse().unwrap(),
                init: init.parse().unwrap(),
                ..Scenario::default()
            };
            check_fits_f32(&s.resolve().unwrap()).err().map(|e| {
                assert!(e.is_bad_input() && e.to_string().starts_with("invalid --init: "), "{e}");
                e.to_string()
            })
        };
        // The paper's a(0) against a pentagon of radius 1e19: Φ ≈ 5·1e38.
        let e = check("polygon:1e19", "paper").unwrap();
        assert!(e.contains("Φ(a(0)) = 5e38 does not fit in single precision"), "{e}");
        // Gaussian: mean n(N−1)σ² = 8σ²; box: 8h²/3 (plus the paper targets' own spread).
        let e = check("paper", "gaussian:1e19").unwrap();
        assert!(
            e.contains("gaussian σ = 1e19 gives a mean Φ(a(0)) of 8e38, which does not fit"),
            "{e}"
        );
        assert!(check("paper", "box:1.2e19")
            .unwrap()
            .contains("box half-width 1.2e19 gives a mean Φ(a(0)) of 3.84e38"));
        for fine in [("polygon:5e18", "paper"), ("paper", "gaussian:6e18"), ("paper", "box:1e19")] {
            assert_eq!(check(fine.0, fine.1), None, "{fine:?}");
        }
    }

    /// The schedule's constants and the time grid are checked as the targets are: each
    /// just past `f32` is refused naming its option, each just inside (and a c2 or c1 that
    /// the schedule does not use) runs.
    #[test]
    fn schedule_constants_and_time_beyond_f32_are_refused() {
        use crate::model::Schedule;
        let past = 1e39;
        let field = |s: Scenario| {
            check_fits_f32(&s.resolve().unwrap()).err().map(|e| {
                assert!(e.is_bad_input() && e.to_string().contains("single precision"), "{e}");
                e.to_string().split(':').next().unwrap().to_string()
            })
        };
        let base = Scenario { t_end: 1.0, dt: 0.05, ..Scenario::default() };
        assert_eq!(field(Scenario { c2: past, ..base.clone() }).as_deref(), Some("invalid --c2"));
        assert_eq!(
            field(Scenario { c2: past, schedule: Schedule::Log, ..base.clone() }).as_deref(),
            Some("invalid --c2")
        );
        assert_eq!(field(Scenario { c1: past, ..base.clone() }).as_deref(), Some("invalid --c1"));
        assert_eq!(
            field(Scenario { dt: past, t_end: 2.0 * past, ..base.clone() }).as_deref(),
            Some("invalid --dt")
        );
        // Each step fits, the horizon does not.
        assert_eq!(
            field(Scenario { dt: 1e30, t_end: 1e39, ..base.clone() }).as_deref(),
            Some("invalid --t-end")
        );
        // The log schedule's c2·t past f32 with c2 and T inside it.
        let log_over =
            Scenario { c2: 1e30, t_end: 1e10, dt: 10.0, schedule: Schedule::Log, ..base.clone() };
        assert_eq!(field(log_over.clone()).as_deref(), Some("invalid --c2"));
        // The same c2 and T with exp: exp(−c2·t) is 0 there in any precision.
        assert_eq!(field(Scenario { schedule: Schedule::Exp, ..log_over }), None);
        for fine in [
            Scenario { c2: 3e38, ..base.clone() },
            Scenario { c1: 3e38, ..base.clone() },
            Scenario { dt: 1e30, t_end: 1e32, ..base.clone() },
            // Constants a schedule does not read.
            Scenario { c2: past, schedule: Schedule::Constant, ..base.clone() },
            Scenario { c1: 0.0, c2: past, ..base.clone() },
            Scenario { c1: past, schedule: Schedule::None, ..base.clone() },
        ] {
            assert_eq!(field(fine.clone()), None, "{fine:?}");
        }
    }
}
