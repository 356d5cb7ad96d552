//! The formation: targets `b` (N × n) and initial positions `a(0)`, with the paper's
//! example (eq. INIT1) as a preset. Positions are flat `f64` slices, agent-major:
//! coordinate `k` of agent `i` is `x[i·dim + k]`.
//!
//! The paper poses the problem for `a(0)` and `b` with equal centroids (§2.1): the
//! centroid never moves (Theorem 2), so a mismatch could never be corrected. Random
//! initial conditions are therefore shifted onto the target centroid; a user-given
//! `a(0)` whose centroid differs is refused unless recentring is asked for.

use crate::error::{Error, Result};
use crate::model::equations::lyapunov_phi;
use crate::rng;
use rand::distr::Uniform;
use rand::Rng;
use rand_distr::StandardNormal;
use std::path::Path;

/// The paper's targets b_1..b_5 in R² (Section 4, "Examples").
pub const PAPER_TARGETS: [[f64; 2]; 5] =
    [[0.0, 0.0], [-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]];

/// The paper's initial condition a_1(0)..a_5(0) (eq. INIT1).
pub const PAPER_INIT1: [[f64; 2]; 5] =
    [[1.0, 2.0], [-2.0, -1.0], [1.0, -1.0], [3.0, -2.0], [-3.0, 2.0]];

/// How the targets are chosen.
#[derive(Clone, Debug, PartialEq)]
pub enum TargetSpec {
    /// The paper's five targets (N = 5, n = 2).
    Paper,
    /// A regular polygon of the given circumradius centred at the origin (n = 2).
    Polygon {
        /// Circumradius (default: 1).
        radius: f64,
    },
    /// Independent normals of the given scale, shifted to centroid zero (targets stream).
    Random {
        /// Standard deviation of each coordinate (default: 1).
        scale: f64,
    },
    /// N lines of n numbers.
    File {
        /// The file.
        path: String,
    },
}

/// How each path's initial condition is chosen.
#[derive(Clone, Debug, PartialEq)]
pub enum InitSpec {
    /// The paper's INIT1 (N = 5, n = 2), the same for every path.
    Paper,
    /// Targets plus independent normals of standard deviation `sigma`, recentred.
    Gaussian {
        /// Standard deviation of each coordinate (default: 0.5).
        sigma: f64,
    },
    /// Uniform in the box [−half, half]^n around the target centroid, recentred.
    Box {
        /// Half the side of the box (default: 2).
        half: f64,
    },
    /// N lines of n numbers, the same for every path.
    File {
        /// The file.
        path: String,
    },
}

crate::serde_via_str!(TargetSpec);
crate::serde_via_str!(InitSpec);

fn parse_param(
    field: &str,
    spec: &str,
    value: Option<&str>,
    default: f64,
    allowed: &str,
) -> Result<f64> {
    match value {
        None => Ok(default),
        Some(v) => match v.parse::<f64>() {
            Ok(x) if x.is_finite() && x > 0.0 => Ok(x),
            _ => Err(Error::invalid(
                field,
                format!("'{v}' in '{spec}' is not a positive finite number"),
                allowed,
            )),
        },
    }
}

impl std::str::FromStr for TargetSpec {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        const ALLOWED: &str = "paper, polygon[:RADIUS], random[:SCALE], file:PATH";
        let (head, tail) = match s.split_once(':') {
            Some((h, t)) => (h, Some(t)),
            None => (s, None),
        };
        match head {
            "paper" if tail.is_none() => Ok(TargetSpec::Paper),
            "polygon" => {
                Ok(TargetSpec::Polygon { radius: parse_param("--targets", s, tail, 1.0, ALLOWED)? })
            }
            "random" => {
                Ok(TargetSpec::Random { scale: parse_param("--targets", s, tail, 1.0, ALLOWED)? })
            }
            "file" if tail.is_some_and(|t| !t.is_empty()) => {
                Ok(TargetSpec::File { path: tail.unwrap_or_default().to_string() })
            }
            _ => Err(Error::invalid("--targets", format!("unknown targets '{s}'"), ALLOWED)),
        }
    }
}

impl std::fmt::Display for TargetSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TargetSpec::Paper => write!(f, "paper"),
            TargetSpec::Polygon { radius } => write!(f, "polygon:{radius}"),
            TargetSpec::Random { scale } => write!(f, "random:{scale}"),
            TargetSpec::File { path } => write!(f, "file:{path}"),
        }
    }
}

impl std::str::FromStr for InitSpec {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        const ALLOWED: &str = "paper, gaussian[:SIGMA], box[:HALF], file:PATH";
        let (head, tail) = match s.split_once(':') {
            Some((h, t)) => (h, Some(t)),
            None => (s, None),
        };
        match head {
            "paper" if tail.is_none() => Ok(InitSpec::Paper),
            "gaussian" => {
                Ok(InitSpec::Gaussian { sigma: parse_param("--init", s, tail, 0.5, ALLOWED)? })
            }
            "box" => Ok(InitSpec::Box { half: parse_param("--init", s, tail, 2.0, ALLOWED)? }),
            "file" if tail.is_some_and(|t| !t.is_empty()) => {
                Ok(InitSpec::File { path: tail.unwrap_or_default().to_string() })
            }
            _ => Err(Error::invalid("--init", format!("unknown initial condition '{s}'"), ALLOWED)),
        }
    }
}

impl std::fmt::Display for InitSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            InitSpec::Paper => write!(f, "paper"),
            InitSpec::Gaussian { sigma } => write!(f, "gaussian:{sigma}"),
            InitSpec::Box { half } => write!(f, "box:{half}"),
            InitSpec::File { path } => write!(f, "file:{path}"),
        }
    }
}

/// Reads N rows of `dim` finite numbers (whitespace separated, `#` comments).
pub fn read_positions(
    field: &str,
    path: &Path,
    n_agents: Option<usize>,
    dim: Option<usize>,
) -> Result<Vec<Vec<f64>>> {
    let text = crate::error::read_text(field, path)?;
    parse_positions(field, &text, path, n_agents, dim)
}

/// Parses the text of a positions file (see [`read_positions`]).
pub fn parse_positions(
    field: &str,
    text: &str,
    path: &Path,
    n_agents: Option<usize>,
    dim: Option<usize>,
) -> Result<Vec<Vec<f64>>> {
    let bad = |line: usize, problem: String| Error::FileContent {
        field: field.into(),
        path: path.to_path_buf(),
        line,
        problem,
    };
    let mut rows: Vec<Vec<f64>> = Vec::new();
    for (k, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let mut row = Vec::new();
        for tok in line.split(|c: char| c.is_whitespace() || c == ',').filter(|t| !t.is_empty()) {
            match tok.parse::<f64>() {
                Ok(x) if x.is_finite() => row.push(x),
                _ => return Err(bad(k + 1, format!("'{tok}' is not a finite number"))),
            }
        }
        let want = dim.or(rows.first().map(Vec::len)).unwrap_or(row.len());
        if row.len() != want {
            return Err(bad(
                k + 1,
                format!("{} coordinate(s) where the dimension is {want}", row.len()),
            ));
        }
        if !(1..=3).contains(&row.len()) {
            return Err(bad(k + 1, format!("dimension {} (allowed: 1, 2 or 3)", row.len())));
        }
        rows.push(row);
    }
    if rows.is_empty() {
        return Err(bad(0, "no positions".into()));
    }
    if let Some(n) = n_agents {
        if rows.len() != n {
            return Err(bad(
                0,
                format!("{} agents in the file where the graph has {n}", rows.len()),
            ));
        }
    }
    Ok(rows)
}

/// The centroid (1/N)·Σ x_i of a flat position vector (agents as the columns of an
/// n × N matrix).
pub fn centroid(x: &[f64], dim: usize) -> Vec<f64> {
    nalgebra::DMatrixView::from_slice(x, dim, x.len() / dim).column_mean().as_slice().to_vec()
}

/// Shifts `x` so that its centroid equals `target`.
pub fn shift_centroid(x: &mut [f64], dim: usize, target: &[f64]) {
    let c = centroid(x, dim);
    for p in x.chunks_exact_mut(dim) {
        for k in 0..dim {
            p[k] += target[k] - c[k];
        }
    }
}

/// The target formation q = (b_1, …, b_N).
#[derive(Clone, Debug, PartialEq)]
pub struct Targets {
    /// The space dimension n ∈ {1, 2, 3}.
    pub dim: usize,
    /// Flat, agent-major target positions.
    pub b: Vec<f64>,
}

fn check_dim(dim: usize) -> Result<()> {
    if (1..=3).contains(&dim) {
        Ok(())
    } else {
        Err(Error::invalid("--dim", format!("dimension {dim}"), "1, 2 or 3"))
    }
}

impl Targets {
    /// Builds the targets for `n_agents` agents in dimension `dim` (`None`: the spec's own).
    pub fn build(
        spec: &TargetSpec,
        n_agents: usize,
        dim: Option<usize>,
        seed: u64,
    ) -> Result<Self> {
        let n = n_agents;
        match spec {
            TargetSpec::Paper => {
                if n != 5 || dim.is_some_and(|d| d != 2) {
                    return Err(Error::invalid(
                        "--targets",
                        format!(
                            "the paper's targets are 5 agents in 2-D, not {n} agents in {}-D",
                            dim.unwrap_or(2)
                        ),
                        "--agents 5 --dim 2 with --targets paper, or polygon/random/file",
                    ));
                }
                Ok(Targets { dim: 2, b: PAPER_TARGETS.iter().flatten().copied().collect() })
            }
            TargetSpec::Polygon { radius } => {
                if dim.is_some_and(|d| d != 2) {
                    return Err(Error::invalid(
                        "--targets",
                        "polygon targets are planar",
                        "--dim 2 with polygon",
                    ));
                }
                let b = (0..n)
                    .flat_map(|k| {
                        let th = std::f64::consts::TAU * k as f64 / n as f64;
                        [radius * th.cos(), radius * th.sin()]
                    })
                    .collect();
                Ok(Targets { dim: 2, b })
            }
            TargetSpec::Random { scale } => {
                let d = dim.unwrap_or(2);
                check_dim(d)?;
                let mut r = rng::PhiloxRng::new(seed, 0, rng::STREAM_TARGETS);
                let mut b: Vec<f64> =
                    (0..n * d).map(|_| scale * r.sample::<f64, _>(StandardNormal)).collect();
                shift_centroid(&mut b, d, &vec![0.0; d]);
                Ok(Targets { dim: d, b })
            }
            TargetSpec::File { path } => {
                let rows = read_positions("--targets", Path::new(path), Some(n), dim)?;
                Ok(Targets { dim: rows[0].len(), b: rows.into_iter().flatten().collect() })
            }
        }
    }

    /// Number of agents N.
    pub fn n_agents(&self) -> usize {
        self.b.len() / self.dim
    }
}

/// A resolved initial condition: one fixed `a(0)` for every path, or a per-path random one.
#[derive(Clone, Debug, PartialEq)]
pub enum InitialCondition {
    /// The same `a(0)` for every path.
    Fixed(Vec<f64>),
    /// `b + σ ξ` (initial-condition stream of path p), recentred onto the target centroid.
    Gaussian {
        /// Standard deviation.
        sigma: f64,
    },
    /// Uniform in [−half, half]^n around the target centroid, recentred.
    Box {
        /// Half the side of the box.
        half: f64,
    },
}

impl InitialCondition {
    /// Resolves the spec against the targets. A file's centroid must be the targets'
    /// unless `recentre` asks to shift it there.
    pub fn build(spec: &InitSpec, targets: &Targets, recentre: bool) -> Result<Self> {
        let (n, d) = (targets.n_agents(), targets.dim);
        match spec {
            InitSpec::Paper => {
                if n != 5 || d != 2 {
                    return Err(Error::invalid(
                        "--init",
                        format!("the paper's INIT1 is 5 agents in 2-D, not {n} in {d}-D"),
                        "paper with 5 agents in 2-D, or gaussian/box/file",
                    ));
                }
                let mut a: Vec<f64> = PAPER_INIT1.iter().flatten().copied().collect();
                check_or_recentre("--init", &mut a, targets, false)?;
                Ok(InitialCondition::Fixed(a))
            }
            // Specs parsed from text are positive already; a sweep's --init-spread is not.
            InitSpec::Gaussian { sigma } => {
                Ok(InitialCondition::Gaussian { sigma: spread("σ of gaussian", *sigma)? })
            }
            InitSpec::Box { half } => {
                Ok(InitialCondition::Box { half: spread("half-width of box", *half)? })
            }
            InitSpec::File { path } => {
                let rows = read_positions("--init", Path::new(path), Some(n), Some(d))?;
                let mut a: Vec<f64> = rows.into_iter().flatten().collect();
                check_or_recentre("--init", &mut a, targets, recentre)?;
                Ok(InitialCondition::Fixed(a))
            }
        }
    }

    /// True when every path starts from the same a(0).
    pub fn is_fixed(&self) -> bool {
        matches!(self, InitialCondition::Fixed(_))
    }

    /// Eq. (PSIEQ) at t = 0, `Φ(a(0))`, or its mean over paths for a random a(0): `n(N−1)σ²`
    /// for `gaussian` (b plus noise, recentred), `Σ|b_i − b̄|² + n(N−1)h²/3` for `box`.
    pub fn mean_initial_phi(&self, targets: &Targets) -> f64 {
        let (d, n) = (targets.dim, targets.n_agents());
        // Recentring removes one agent's worth of the spread: Σ_i |x_i − x̄|² has mean (N−1)·n·var.
        let spread_terms = (d * (n - 1)) as f64;
        match self {
            InitialCondition::Fixed(a) => lyapunov_phi(a, &targets.b),
            InitialCondition::Gaussian { sigma } => spread_terms * sigma * sigma,
            InitialCondition::Box { half } => {
                let tc = centroid(&targets.b, d);
                let about_centroid: f64 =
                    targets.b.iter().enumerate().map(|(k, b)| (b - tc[k % d]).powi(2)).sum();
                about_centroid + spread_terms * half * half / 3.0
            }
        }
    }

    /// Path `path`'s initial condition: a pure function of (seed, path).
    pub fn sample(&self, targets: &Targets, seed: u64, path: u32) -> Vec<f64> {
        let d = targets.dim;
        match self {
            InitialCondition::Fixed(a) => a.clone(),
            InitialCondition::Gaussian { sigma } => {
                let mut r = rng::PhiloxRng::new(seed, path, rng::STREAM_INIT);
                let mut a: Vec<f64> = targets
                    .b
                    .iter()
                    .map(|b| b + sigma * r.sample::<f64, _>(StandardNormal))
                    .collect();
                shift_centroid(&mut a, d, &centroid(&targets.b, d));
                a
            }
            InitialCondition::Box { half } => {
                let mut r = rng::PhiloxRng::new(seed, path, rng::STREAM_INIT);
                let box_ = Uniform::new_inclusive(-half, *half)
                    .expect("half > 0 and finite, checked in build()");
                let mut a: Vec<f64> = (0..targets.b.len()).map(|_| r.sample(box_)).collect();
                shift_centroid(&mut a, d, &centroid(&targets.b, d));
                a
            }
        }
    }
}

fn spread(what: &str, x: f64) -> Result<f64> {
    if x.is_finite() && x > 0.0 {
        Ok(x)
    } else {
        Err(Error::invalid(
            "--init",
            format!("{what} = {}", crate::error::show_num(x)),
            "a positive finite number (also for --init-spread)",
        ))
    }
}

/// A point as `(0.1, 0)`, each coordinate to 6 significant digits.
fn show_point(x: &[f64]) -> String {
    let parts: Vec<String> = x.iter().map(|&v| crate::error::show_in_digits(v, 6)).collect();
    format!("({})", parts.join(", "))
}

/// Refuses (or, when asked, removes) a centroid mismatch between `a` and the targets.
fn check_or_recentre(field: &str, a: &mut [f64], targets: &Targets, recentre: bool) -> Result<()> {
    let dim = targets.dim;
    let target_centroid = centroid(&targets.b, dim);
    let c = centroid(a, dim);
    let off: f64 = c.iter().zip(&target_centroid).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
    // Rounding of the larger of the two formations (a polygon of radius 1e5 sums to a
    // centroid 4e-12 off zero) is no mismatch.
    let scale = a.iter().chain(&targets.b).fold(1.0f64, |m, v| m.max(v.abs()));
    if off > 1e-12 * scale {
        if recentre {
            shift_centroid(a, dim, &target_centroid);
        } else {
            return Err(Error::invalid(
                field,
                format!(
                    "the centroid of a(0) is {}, {} away from the target centroid {}; \
                     the centroid never moves (Theorem 2), so these targets cannot be reached",
                    show_point(&c),
                    crate::error::show_in_digits(off, 6),
                    show_point(&target_centroid)
                ),
                "an a(0) with the targets' centroid, or --recentre to shift it there",
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The mean Φ(a(0)) of a random a(0) is the mean of the sampled paths' Φ (within four
    /// standard errors over 20 000 paths), and a fixed a(0)'s is its Φ.
    #[test]
    fn the_mean_initial_phi_is_the_sampled_paths_mean() {
        let t = Targets::build(&TargetSpec::Paper, 5, None, 0).unwrap();
        for spec in [InitSpec::Gaussian { sigma: 0.7 }, InitSpec::Box { half: 3.0 }] {
            let init = InitialCondition::build(&spec, &t, false).unwrap();
            let phis: Vec<f64> =
                (0..20_000).map(|p| lyapunov_phi(&init.sample(&t, 5, p), &t.b)).collect();
            let n = phis.len() as f64;
            let mean = phis.iter().sum::<f64>() / n;
            let se = (phis.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) / n).sqrt();
            let want = init.mean_initial_phi(&t);
            assert!(
                (mean - want).abs() < 4.0 * se,
                "{spec:?}: sampled {mean} ± {se}, formula {want}"
            );
        }
        let fixed = InitialCondition::build(&InitSpec::Paper, &t, false).unwrap();
        assert_eq!(fixed.mean_initial_phi(&t), lyapunov_phi(&fixed.sample(&t, 0, 0), &t.b));
    }

    #[test]
    fn paper_preset_is_centred() {
        let t = Targets::build(&TargetSpec::Paper, 5, None, 0).unwrap();
        assert_eq!(centroid(&t.b, 2), vec![0.0, 0.0]);
        let a = InitialCondition::build(&InitSpec::Paper, &t, false).unwrap();
        assert_eq!(a.sample(&t, 0, 0), vec![1.0, 2.0, -2.0, -1.0, 1.0, -1.0, 3.0, -2.0, -3.0, 2.0]);
    }

    #[test]
    fn random_initial_conditions_share_the_target_centroid() {
        let t = Targets::build(&TargetSpec::Random { scale: 2.0 }, 7, Some(3), 9).unwrap();
        for init in [InitialCondition::Gaussian { sigma: 0.7 }, InitialCondition::Box { half: 3.0 }]
        {
            let a = init.sample(&t, 5, 11);
            let (ca, cb) = (centroid(&a, 3), centroid(&t.b, 3));
            for k in 0..3 {
                assert!((ca[k] - cb[k]).abs() < 1e-12);
            }
            assert_eq!(a, init.sample(&t, 5, 11));
            assert_ne!(a, init.sample(&t, 5, 12));
        }
    }

    #[test]
    fn file_centroid_mismatch_is_refused_or_recentred() {
        let t = Targets::build(&TargetSpec::Paper, 5, None, 0).unwrap();
        let mut a: Vec<f64> = PAPER_INIT1.iter().flatten().copied().collect();
        a[0] += 0.5;
        let e = check_or_recentre("--init", &mut a.clone(), &t, false).unwrap_err();
        assert!(
            e.to_string().contains(
                "the centroid of a(0) is (0.1, 0), 0.1 away from the target centroid (0, 0)"
            ),
            "{e}"
        );
        check_or_recentre("--init", &mut a, &t, true).unwrap();
        assert!(centroid(&a, 2).iter().all(|c| c.abs() < 1e-12));
    }

    /// Large polygon targets sum to a centroid off zero by their rounding only: the paper's
    /// a(0) (centroid 0) is theirs, while one off by a millionth of their radius is not.
    #[test]
    fn the_centroid_check_allows_the_rounding_of_large_targets() {
        for radius in [1e5, 1e9, 1e19] {
            let t = Targets::build(&TargetSpec::Polygon { radius }, 5, None, 0).unwrap();
            assert!(
                centroid(&t.b, 2).iter().any(|&c| c != 0.0),
                "radius {radius}: the centroid rounds to exactly 0"
            );
            InitialCondition::build(&InitSpec::Paper, &t, false)
                .unwrap_or_else(|e| panic!("radius {radius}: {e}"));
            let mut off: Vec<f64> = PAPER_INIT1.iter().flatten().copied().collect();
            off[0] += 5.0 * radius * 1e-6;
            assert!(check_or_recentre("--init", &mut off, &t, false).is_err(), "radius {radius}");
        }
    }

    #[test]
    fn positions_files_are_checked() {
        let p = Path::new("a.txt");
        assert_eq!(parse_positions("--init", "1 2\n3 4\n", p, Some(2), Some(2)).unwrap().len(), 2);
        let e = parse_positions("--init", "1 2\n3 NaN\n", p, Some(2), Some(2)).unwrap_err();
        assert!(e.to_string().contains("line 2"), "{e}");
        let e = parse_positions("--init", "1 2 3\n", p, Some(1), Some(2)).unwrap_err();
        assert!(e.to_string().contains("dimension is 2"), "{e}");
        let e = parse_positions("--init", "1 2\n", p, Some(3), Some(2)).unwrap_err();
        assert!(e.to_string().contains("graph has 3"), "{e}");
    }

    #[test]
    fn specs_parse() {
        assert_eq!(
            "gaussian:0.25".parse::<InitSpec>().unwrap(),
            InitSpec::Gaussian { sigma: 0.25 }
        );
        assert_eq!("polygon".parse::<TargetSpec>().unwrap(), TargetSpec::Polygon { radius: 1.0 });
        assert!("gaussian:-1".parse::<InitSpec>().is_err());
        assert!("blob".parse::<TargetSpec>().is_err());
    }
}
