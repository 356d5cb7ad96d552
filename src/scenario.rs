//! A scenario: every option of a run, with documented defaults that reproduce the
//! paper's setting, and its resolution into the model's objects.

use crate::error::{show_num, Error, Result};
use crate::model::{
    Cooling, GraphSpec, InitSpec, InitialCondition, Schedule, Scheme, System, TargetSpec, Targets,
};

/// What `--eps` allows, as every refusal of it says.
pub const EPS_ALLOWED: &str =
    "a comma-separated list of distinct positive numbers, e.g. 0.1,0.01,0.001";

/// Everything that defines an ensemble run.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Scenario {
    /// Number of sample paths (default: 1000).
    #[serde(deserialize_with = "crate::whole::deserialize_paths")]
    pub paths: u64,
    /// The interaction graph (default: circle).
    pub graph: GraphSpec,
    /// Number of agents N (default: 5; a file graph takes its own).
    #[serde(deserialize_with = "crate::whole::deserialize_option")]
    pub agents: Option<usize>,
    /// Space dimension n (default: that of the targets, 2 for the paper's).
    #[serde(deserialize_with = "crate::whole::deserialize_option")]
    pub dim: Option<usize>,
    /// Target formation (default: paper).
    pub targets: TargetSpec,
    /// Initial condition (default: paper, eq. INIT1).
    pub init: InitSpec,
    /// Shift a file's a(0) onto the targets' centroid instead of refusing a mismatch
    /// (default: false).
    pub recentre: bool,
    /// Cooling schedule (default: exp).
    pub schedule: Schedule,
    /// Noise level c1 (default: 0.5).
    pub c1: f64,
    /// Cooling rate c2 (default: 0.001).
    pub c2: f64,
    /// Horizon T (default: 5000).
    pub t_end: f64,
    /// Step length dt (default: 0.005, ten times finer than the paper's 0.05; docs/numerics.md says why).
    pub dt: f64,
    /// Time-stepping scheme: em, lm, heun or lm-heun (default: em; see [`Scheme`]).
    pub scheme: Scheme,
    /// Number of Φ checkpoints after t = 0, at most one per step: Φ is recorded every
    /// ⌊steps/checkpoints⌋ steps and at T, and a run of fewer steps records it at every
    /// step (default: 100).
    #[serde(deserialize_with = "crate::whole::deserialize")]
    pub checkpoints: u32,
    /// Seed of every random stream (default: 1).
    #[serde(deserialize_with = "crate::whole::deserialize")]
    pub seed: u64,
    /// Seed of the random tree and random targets (default: the seed).
    #[serde(deserialize_with = "crate::whole::deserialize_option")]
    pub graph_seed: Option<u64>,
    /// Convergence thresholds ε on Φ (default: 0.1, 0.01, 0.001).
    pub eps: Vec<f64>,
    /// Edge length below which a near-collision is recorded (default: 0.05).
    pub collision_threshold: f64,
    /// Relative tolerance of the adaptive Dormand–Prince run of the deterministic
    /// baseline (default: 1e-8).
    pub rtol: f64,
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
            recentre: false,
            schedule: c.schedule,
            c1: c.c1,
            c2: c.c2,
            t_end: 5000.0,
            dt: 0.005,
            scheme: Scheme::Em,
            checkpoints: 100,
            seed: 1,
            graph_seed: None,
            eps: vec![0.1, 0.01, 0.001],
            collision_threshold: 0.05,
            rtol: 1e-8,
        }
    }
}

/// What to record along a path.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordOptions {
    /// Thresholds ε for the first time Φ < ε (default: 0.1, 0.01, 0.001).
    pub eps: Vec<f64>,
    /// An edge shorter than this is a near-collision (default: 0.05).
    pub collision_threshold: f64,
    /// At most this many near-collision events are kept per path; the rest are counted
    /// (default: 1000).
    pub max_events: usize,
    /// Keep the configuration at every checkpoint in [`crate::cpu::reference::PathRecord::states`] (default: false).
    pub record_states: bool,
}

impl Default for RecordOptions {
    fn default() -> Self {
        RecordOptions {
            eps: vec![0.1, 0.01, 0.001],
            collision_threshold: 0.05,
            max_events: 1000,
            record_states: false,
        }
    }
}

/// The most thresholds ε a run takes (the kernels' per-path first-hit steps).
pub const MAX_THRESHOLDS: usize = 8;

/// The fixed time grid of a run: `steps` steps of length `dt`, Φ recorded every
/// `checkpoint_every` steps and at the last (at steps 0, c, 2c, … ≤ steps, and `steps`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TimeGrid {
    /// Step length (default: 0.005).
    pub dt: f64,
    /// Number of steps (default: 1 000 000, i.e. t_end = 5000).
    pub steps: u32,
    /// Checkpoint spacing in steps (default: 10 000).
    pub checkpoint_every: u32,
}

impl Default for TimeGrid {
    fn default() -> Self {
        TimeGrid { dt: 0.005, steps: 1_000_000, checkpoint_every: 10_000 }
    }
}

impl TimeGrid {
    /// The horizon T = steps·dt.
    pub fn t_end(&self) -> f64 {
        self.steps as f64 * self.dt
    }

    /// The number of checkpoints (steps 0, c, 2c, … and the last step, so that the time
    /// series ends at T also where c does not divide the steps).
    pub fn n_checkpoints(&self) -> usize {
        (self.steps / self.checkpoint_every) as usize
            + 1
            + usize::from(!self.steps.is_multiple_of(self.checkpoint_every))
    }

    /// Whether Φ is recorded after `step` steps (as the kernels decide it).
    pub fn is_checkpoint(&self, step: u32) -> bool {
        step.is_multiple_of(self.checkpoint_every) || step == self.steps
    }

    /// The step of checkpoint `k`.
    pub fn checkpoint_step(&self, k: usize) -> u32 {
        (k as u64 * self.checkpoint_every as u64).min(self.steps as u64) as u32
    }

    /// The checkpoint times.
    pub fn checkpoint_times(&self) -> Vec<f64> {
        (0..self.n_checkpoints()).map(|k| self.checkpoint_step(k) as f64 * self.dt).collect()
    }
}

/// FNV-1a (64-bit) of `bytes`, continuing from `h` (start from [`FNV_OFFSET`]).
pub(crate) fn fnv1a64(mut h: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// FNV-1a's offset basis.
pub(crate) const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// What a run read from one of its input files (`--graph`, `--targets` or `--init`
/// `file:PATH`): the scenario names only the path, so this is what tells a run of the
/// file's present contents from one of the contents it had (a `--resume`, a shard's
/// rerun, a merge and a sweep's resume refuse the second).
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct InputFile {
    /// The scenario key: `graph`, `targets` or `init`.
    pub key: String,
    /// The option's value, `file:PATH`.
    pub spec: String,
    /// FNV-1a (64-bit, hex) of the values read: the agent count and the edges in file
    /// order, or the coordinates as `f64` bits (the targets' after their dimension; a(0)
    /// after `--recentre`); comments and spacing do not change it, any changed value does.
    pub values_fnv1a: String,
}

impl InputFile {
    fn of(key: &str, spec: String, words: impl Iterator<Item = u64>) -> InputFile {
        let h = words.fold(FNV_OFFSET, |h, w| fnv1a64(h, &w.to_le_bytes()));
        InputFile { key: key.into(), spec, values_fnv1a: format!("{h:016x}") }
    }
}

/// How the input files read `there` differ from those read `here`, one line per file
/// (key and path) whose values differ: `--KEY SPEC: values FNV NAME0, FNV NAME1` with
/// `names` (e.g. `["there", "here"]`; a file only one side read is `not read` on the
/// other).
pub fn input_differences(there: &[InputFile], here: &[InputFile], names: [&str; 2]) -> Vec<String> {
    let mut seen: Vec<(&str, &str)> = Vec::new();
    let mut out = Vec::new();
    for f in there.iter().chain(here) {
        let id = (f.key.as_str(), f.spec.as_str());
        if seen.contains(&id) {
            continue;
        }
        seen.push(id);
        let find = |side: &[InputFile]| {
            side.iter()
                .find(|g| (g.key.as_str(), g.spec.as_str()) == id)
                .map(|g| g.values_fnv1a.clone())
        };
        let (a, b) = (find(there), find(here));
        if a != b {
            let show = |h: Option<String>| h.unwrap_or_else(|| "not read".into());
            out.push(format!(
                "--{} {}: values {} {}, {} {}",
                f.key,
                f.spec,
                show(a),
                names[0],
                show(b),
                names[1]
            ));
        }
    }
    out
}

/// A scenario turned into the objects the integrators use.
#[derive(Clone, Debug)]
pub struct Resolved {
    /// The scenario it came from.
    pub scenario: Scenario,
    /// What it read from its input files, in the order graph, targets, init (empty when
    /// it reads none).
    pub inputs: Vec<InputFile>,
    /// Graph, targets and schedule.
    pub system: System,
    /// Each path's initial condition.
    pub init: InitialCondition,
    /// The time grid.
    pub grid: TimeGrid,
    /// What is recorded along each path.
    pub record: RecordOptions,
    /// [`Resolved::unstable_step`], computed at its first call: the note before a run, its
    /// summary and a sweep's rows all ask, and a large formation's λ_max costs up to a
    /// second of power iteration.
    unstable_step: std::sync::OnceLock<Option<crate::model::stability::UnstableStep>>,
}

impl Resolved {
    /// The run's identity: [`Scenario::hash_hex`] where it reads no input file, else the
    /// same hash continued over what it read ([`InputFile`]), so that runs of one path
    /// with other contents never pass for one another.
    pub fn hash_hex(&self) -> String {
        if self.inputs.is_empty() {
            return self.scenario.hash_hex();
        }
        let mut h = fnv1a64(FNV_OFFSET, self.scenario.to_toml().as_bytes());
        for f in &self.inputs {
            h = fnv1a64(h, format!("\n# input {} {} {}", f.key, f.spec, f.values_fnv1a).as_bytes());
        }
        format!("{h:016x}")
    }

    /// The same run on the grid of step `dt` (the same horizon, to the nearest whole step):
    /// the system, a(0) and input files as this one has them, so nothing is read or built
    /// again; equal to resolving the scenario with `dt` where the input files have not
    /// changed since. The rerun of the step-size check.
    pub fn with_dt(&self, dt: f64) -> Result<Resolved> {
        let mut scenario = Scenario { dt, ..self.scenario.clone() };
        let grid = scenario.time_grid()?;
        scenario.fill_grid(&grid);
        Ok(Resolved {
            scenario,
            inputs: self.inputs.clone(),
            system: self.system.clone(),
            init: self.init.clone(),
            grid,
            record: self.record.clone(),
            unstable_step: std::sync::OnceLock::new(),
        })
    }

    /// The same run with `paths` paths: each path's noise and a(0) depend on its index
    /// only, so the first paths of either are the same. (How `--resume` recognizes a run
    /// it adds paths to.)
    pub fn with_paths(&self, paths: u64) -> Resolved {
        Resolved { scenario: Scenario { paths, ..self.scenario.clone() }, ..self.clone() }
    }

    /// What to tell the user when the horizon asked for, `asked`, is not a whole number of
    /// steps of dt: the run takes the nearest whole number and ends there; None when it is.
    pub fn horizon_note(&self, asked: f64) -> Option<String> {
        let got = self.grid.t_end();
        if (got - asked).abs() <= 1e-9 * asked.abs() {
            return None;
        }
        Some(format!(
            "note: T = {} is {} steps of dt = {}; the run takes the nearest whole number, {} steps, and ends at T = {}",
            show_num(asked),
            crate::error::show_rounded((asked / self.grid.dt * 100.0).round() / 100.0),
            show_num(self.grid.dt),
            self.grid.steps,
            crate::error::show_rounded(got)
        ))
    }

    /// What to tell the user when the targets of an edge coincide (the first three named):
    /// the paths can only approach such a formation through a collision. None when no
    /// edge's targets do.
    pub fn coincident_targets_note(&self) -> Option<String> {
        let edges = self.system.coincident_target_edges();
        if edges.is_empty() {
            return None;
        }
        Some(format!(
            "note: the targets of {} coincide: at the target formation those agents collide, where u_ij is 0 by definition and the noise λ_ij = σ(t)/|a_i − a_j| grows without bound as they approach, so paths can only approach it (targets apart on every edge avoid this)",
            self.first_edges_named(&edges)
        ))
    }

    /// What to tell the user when a(0), the same for every path, puts both agents of an
    /// edge at one point (the first three named): u_ij and λ_ij are 0 there by definition,
    /// so such an edge adds nothing while they coincide, and where every agent starts at
    /// one point no agent ever moves. None when no edge's agents coincide or a(0) is drawn
    /// per path (where that has probability 0).
    pub fn coincident_start_note(&self) -> Option<String> {
        let InitialCondition::Fixed(a0) = &self.init else { return None };
        let edges = self.system.coincident_edges(a0);
        if edges.is_empty() {
            return None;
        }
        if edges.len() == self.system.graph.n_edges() {
            // A connected graph with every edge's ends at one point: all agents at one point.
            return Some(format!(
                "note: a(0) puts every agent at one point, where u_ij and λ_ij are 0 by definition (eqs. DEFIU and LAMBDA): no agent ever moves, and every path stays at Φ = {}",
                crate::error::show_rounded(crate::model::equations::lyapunov_phi(a0, &self.system.targets.b))
            ));
        }
        let which = if edges.len() == 1 { "" } else { "each of " };
        Some(format!(
            "note: a(0) puts both agents of {which}{} at one point, where u_ij and λ_ij are 0 by definition (eqs. DEFIU and LAMBDA): such an edge adds nothing until the agents' other edges move them apart",
            self.first_edges_named(&edges)
        ))
    }

    /// What to tell the user of an `f32` backend when a(0), the same for every path and
    /// rounded to `f32` as those backends start from it, puts both agents of an edge at one
    /// point that `f64` keeps apart (the first three named): there the `f32` backends start
    /// with u_ij and λ_ij 0 on that edge and the `f64` ones do not. None when no edge's
    /// agents meet by the rounding (agents at one point in `f64` already are
    /// [`Resolved::coincident_start_note`]'s) or a(0) is drawn per path.
    pub fn f32_coincident_start_note(&self) -> Option<String> {
        let InitialCondition::Fixed(a0) = &self.init else { return None };
        let rounded: Vec<f64> = a0.iter().map(|&v| v as f32 as f64).collect();
        let apart = self.system.coincident_edges(a0);
        let edges: Vec<usize> = self
            .system
            .coincident_edges(&rounded)
            .into_iter()
            .filter(|e| !apart.contains(e))
            .collect();
        if edges.is_empty() {
            return None;
        }
        let which = if edges.len() == 1 { "" } else { "each of " };
        Some(format!(
            "note: a(0) puts both agents of {which}{} closer than single precision tells apart: the f32 backends, which start from a(0) rounded to f32, start them at one point, where u_ij and λ_ij are 0 by definition (eqs. DEFIU and LAMBDA), and the f64 ones (--backend cpu --precision f64, or reference) keep them apart",
            self.first_edges_named(&edges)
        ))
    }

    /// The first three of `edges` as `edge 1 = (1, 2)`, then how many more there are.
    fn first_edges_named(&self, edges: &[usize]) -> String {
        let named: Vec<String> = edges
            .iter()
            .take(3)
            .map(|&e| {
                let (i, j) = self.system.graph.edges()[e];
                format!("edge {e} = ({i}, {j})")
            })
            .collect();
        let more =
            if edges.len() > 3 { format!(" and {} more", edges.len() - 3) } else { String::new() };
        format!("{}{more}", named.join(", "))
    }

    /// What to tell the user when dt is too long for the target formation to be stable
    /// (dt·λ_max ≥ 2 for the drift linearized at the targets, see
    /// [`crate::model::stability`]): no path can settle at the targets then. None when dt
    /// is short enough (or a large formation's bound on λ_max cannot tell).
    pub fn step_note(&self) -> Option<String> {
        self.unstable_step().map(|u| u.note())
    }

    /// [`crate::model::stability::unstable_step`] of this system and step: what
    /// [`Resolved::step_note`] tells and `summary.json` records.
    pub fn unstable_step(&self) -> Option<crate::model::stability::UnstableStep> {
        *self
            .unstable_step
            .get_or_init(|| crate::model::stability::unstable_step(&self.system, self.grid.dt))
    }
}

fn positive(field: &str, v: f64, allowed: &str) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(field, show_num(v), allowed))
    }
}

fn graph_n(sys: &System) -> usize {
    sys.n_agents()
}

/// The names of the built-in scenarios.
pub const PRESETS: &[&str] = &["paper-star", "paper-circle"];

impl Scenario {
    /// A built-in scenario: `paper-star` and `paper-circle` are the paper's two examples
    /// (Section 4: the five targets, INIT1, c1 = 0.5, c2 = 0.001), with 10 000 paths.
    pub fn preset(name: &str) -> Result<Scenario> {
        let graph = match name {
            "paper-star" => GraphSpec::Star,
            "paper-circle" => GraphSpec::Circle,
            _ => {
                return Err(Error::invalid(
                    "--preset",
                    format!("unknown preset '{name}'"),
                    PRESETS.join(", "),
                ))
            }
        };
        Ok(Scenario { paths: 10_000, graph, ..Scenario::default() })
    }

    /// Reads a TOML scenario file; unknown keys and bad values are errors naming the key.
    pub fn from_toml_file(path: &std::path::Path) -> Result<Scenario> {
        let text = crate::error::read_text("--scenario", path)?;
        Self::from_toml_str(&text, path)
    }

    /// Parses the text of a TOML scenario (see [`Scenario::from_toml_file`]).
    pub fn from_toml_str(text: &str, path: &std::path::Path) -> Result<Scenario> {
        toml::from_str(text).map_err(|e| {
            let line = e.span().map(|r| text[..r.start].matches('\n').count() + 1).unwrap_or(0);
            Error::FileContent {
                field: "--scenario".into(),
                path: path.to_path_buf(),
                line,
                problem: e.message().to_string(),
            }
        })
    }

    /// The scenario as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a scenario always serializes")
    }

    /// True when the two scenarios' paths can run in one GPU dispatch as sweep cells: they
    /// differ at most in what a cell carries on its own (c1, c2 and the initial
    /// condition), so that both compile to the same kernel, step on the same grid and
    /// draw the same paths' noise.
    pub fn shares_dispatch(&self, other: &Scenario) -> bool {
        let strip =
            |s: &Scenario| Scenario { c1: 0.0, c2: 0.0, init: InitSpec::Paper, ..s.clone() };
        strip(self) == strip(other)
    }

    /// A stable hash of the scenario (FNV-1a of its TOML), to recognize runs of the same one.
    pub fn hash_hex(&self) -> String {
        format!("{:016x}", fnv1a64(FNV_OFFSET, self.to_toml().as_bytes()))
    }

    /// The time grid of `dt` and `t_end` (the nearest whole number of steps), checked;
    /// errors name the offending option.
    fn time_grid(&self) -> Result<TimeGrid> {
        positive("--dt", self.dt, "a finite number > 0")?;
        positive("--t-end", self.t_end, "a finite number > 0")?;
        if self.dt > self.t_end {
            return Err(Error::invalid(
                "--dt",
                format!("{} is longer than --t-end {}", show_num(self.dt), show_num(self.t_end)),
                "dt ≤ t-end",
            ));
        }
        let steps = (self.t_end / self.dt).round();
        if steps > u32::MAX as f64 {
            return Err(Error::invalid(
                "--t-end",
                format!("{} steps of dt = {}", show_num(steps), show_num(self.dt)),
                "at most 2^32 − 1 steps",
            ));
        }
        let steps = steps as u32;
        if self.checkpoints == 0 {
            return Err(Error::invalid(
                "--checkpoints",
                "0",
                "an integer ≥ 1 (a number above the steps records every step)",
            ));
        }
        Ok(TimeGrid { dt: self.dt, steps, checkpoint_every: (steps / self.checkpoints).max(1) })
    }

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
        let grid = self.time_grid()?;
        if self.eps.is_empty() {
            return Err(Error::invalid("--eps", "no threshold", EPS_ALLOWED));
        }
        if let Some(e) = self.eps.iter().find(|e| !(e.is_finite() && **e > 0.0)) {
            return Err(Error::invalid(
                "--eps",
                format!("{} is not a finite positive number", show_num(*e)),
                EPS_ALLOWED,
            ));
        }
        if let Some((k, e)) = self.eps.iter().enumerate().find(|(k, e)| self.eps[..*k].contains(e))
        {
            return Err(Error::invalid(
                "--eps",
                format!(
                    "{} is given twice (threshold {} of {})",
                    show_num(*e),
                    k + 1,
                    self.eps.len()
                ),
                EPS_ALLOWED,
            ));
        }
        if self.eps.len() > MAX_THRESHOLDS {
            return Err(Error::invalid(
                "--eps",
                format!("{} thresholds", self.eps.len()),
                format!("at most {MAX_THRESHOLDS} thresholds"),
            ));
        }
        positive("--collision-threshold", self.collision_threshold, "a finite number > 0")?;
        if !(self.rtol.is_finite() && self.rtol > 0.0 && self.rtol < 1.0) {
            return Err(Error::invalid(
                "--rtol",
                show_num(self.rtol),
                "a number in (0, 1), e.g. 1e-8",
            ));
        }
        if let Some(d) = self.dim {
            if !(1..=3).contains(&d) {
                return Err(Error::invalid("--dim", format!("{d}"), "1, 2 or 3"));
            }
        }
        let cooling = Cooling { schedule: self.schedule, c1: self.c1, c2: self.c2 };
        cooling.validate()?;
        let graph_seed = self.graph_seed.unwrap_or(self.seed);
        let agents = match (&self.graph, self.agents) {
            (GraphSpec::File(_), a) => a,
            (_, a) => Some(a.unwrap_or(5)),
        };
        // Where the agent count is known without the graph, the targets first: a bad
        // --targets is reported at once, not after building a large graph (a complete
        // graph of 4096 agents takes seconds).
        let known = match &self.graph {
            GraphSpec::File(_) => None,
            _ => agents.filter(|n| (2..=crate::model::graph::MAX_AGENTS).contains(n)),
        };
        let early =
            known.map(|n| Targets::build(&self.targets, n, self.dim, graph_seed)).transpose()?;
        let graph = self.graph.build(agents, graph_seed)?;
        let targets = match early {
            Some(t) => t,
            None => Targets::build(&self.targets, graph.n_agents(), self.dim, graph_seed)?,
        };
        let init = InitialCondition::build(&self.init, &targets, self.recentre)?;
        let system = System::new(graph, targets, cooling)?;
        let record = RecordOptions {
            eps: self.eps.clone(),
            collision_threshold: self.collision_threshold,
            ..RecordOptions::default()
        };
        let mut scenario = self.clone();
        // Fill in what the defaults decided, so the scenario repeats the run exactly.
        scenario.agents = Some(graph_n(&system));
        scenario.dim = Some(system.dim());
        scenario.graph_seed = Some(graph_seed);
        scenario.fill_grid(&grid);
        let mut inputs = Vec::new();
        if let GraphSpec::File(p) = &self.graph {
            let g = &system.graph;
            let words = std::iter::once(g.n_agents() as u64)
                .chain(g.edges().iter().map(|&(i, j)| (i as u64) << 32 | j as u64));
            inputs.push(InputFile::of("graph", format!("file:{p}"), words));
        }
        if let TargetSpec::File { path } = &self.targets {
            let b = &system.targets;
            inputs.push(InputFile::of(
                "targets",
                format!("file:{path}"),
                std::iter::once(b.dim as u64).chain(b.b.iter().map(|x| x.to_bits())),
            ));
        }
        if let (InitSpec::File { path }, InitialCondition::Fixed(a)) = (&self.init, &init) {
            inputs.push(InputFile::of(
                "init",
                format!("file:{path}"),
                a.iter().map(|x| x.to_bits()),
            ));
        }
        Ok(Resolved {
            scenario,
            inputs,
            system,
            init,
            grid,
            record,
            unstable_step: std::sync::OnceLock::new(),
        })
    }

    /// Fills in what `grid` decided, so the scenario repeats it exactly: the horizon its
    /// whole number of steps reaches, and no more checkpoints than steps (more is every
    /// step: the default 100 on a short run).
    fn fill_grid(&mut self, grid: &TimeGrid) {
        self.t_end = grid.steps as f64 * grid.dt;
        self.checkpoints = self.checkpoints.min(grid.steps);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn agents_of_an_edge_at_one_point_in_a0_are_told() {
        let mut r = Scenario::default().resolve().unwrap();
        assert_eq!(r.coincident_start_note(), None, "INIT1 has no two agents at one point");
        let InitialCondition::Fixed(paper) = r.init.clone() else { panic!("INIT1 is fixed") };
        // Agent 1 moved onto agent 0: the circle's edge 0 = (0, 1) only.
        let mut a0 = paper.clone();
        a0[2..4].copy_from_slice(&paper[0..2]);
        r.init = InitialCondition::Fixed(a0);
        let note = r.coincident_start_note().unwrap();
        assert!(
            note.contains("both agents of edge 0 = (0, 1) at one point") && !note.contains("more"),
            "{note}"
        );
        // Agents 0, 1, 2 at one point: edges 0 and 1, and no third (edge 4 = (0, 4) is apart).
        let mut a0 = paper.clone();
        for k in 1..3 {
            a0.copy_within(0..2, 2 * k);
        }
        r.init = InitialCondition::Fixed(a0);
        let note = r.coincident_start_note().unwrap();
        assert!(
            note.contains("both agents of each of edge 0 = (0, 1), edge 1 = (1, 2) at one point"),
            "{note}"
        );
        // Every agent at one point: none ever moves; Φ is that of a(0).
        let a0 = vec![0.0; 10];
        let phi = crate::model::equations::lyapunov_phi(&a0, &r.system.targets.b);
        r.init = InitialCondition::Fixed(a0);
        let note = r.coincident_start_note().unwrap();
        assert!(
            note.contains("every agent at one point")
                && note.contains(&format!("Φ = {}", crate::error::show_rounded(phi))),
            "{note}"
        );
        // A random a(0) is drawn per path: no note.
        r.init = InitialCondition::Gaussian { sigma: 0.5 };
        assert_eq!(r.coincident_start_note(), None);
    }

    #[test]
    fn agents_of_an_edge_that_f32_puts_at_one_point_are_told() {
        let mut r = Scenario::default().resolve().unwrap();
        assert_eq!(r.f32_coincident_start_note(), None, "INIT1's agents are apart in f32");
        let InitialCondition::Fixed(paper) = r.init.clone() else { panic!("INIT1 is fixed") };
        // Agent 2 a rounding error of f64 but not of f32 away from agent 1: edge 1 = (1, 2).
        let mut a0 = paper.clone();
        a0[4] = paper[2] + 1e-3 * (paper[2] as f32).abs() as f64 * f32::EPSILON as f64;
        a0[5] = paper[3];
        assert_ne!(a0[4], paper[2]);
        assert_eq!(a0[4] as f32, paper[2] as f32);
        r.init = InitialCondition::Fixed(a0.clone());
        assert_eq!(r.coincident_start_note(), None, "apart in f64");
        let note = r.f32_coincident_start_note().unwrap();
        assert!(
            note.contains(
                "both agents of edge 1 = (1, 2) closer than single precision tells apart"
            ),
            "{note}"
        );
        // Agents at one point in f64 already are the other note's, not this one's.
        a0[4] = paper[2];
        r.init = InitialCondition::Fixed(a0);
        assert!(r.coincident_start_note().is_some());
        assert_eq!(r.f32_coincident_start_note(), None);
        r.init = InitialCondition::Box { half: 1.0 };
        assert_eq!(r.f32_coincident_start_note(), None);
    }

    #[test]
    fn defaults_are_the_papers_circle() {
        let r = Scenario::default().resolve().unwrap();
        assert_eq!(r.system.graph.edges(), &[(0, 1), (1, 2), (2, 3), (3, 4), (0, 4)]);
        assert_eq!(r.grid.steps, 1_000_000);
        assert_eq!(r.grid.n_checkpoints(), 101);
        assert!(r.init.is_fixed());
    }

    #[test]
    fn the_targets_are_checked_before_the_graph_is_built() {
        // A complete graph of 5000 agents is refused, but the paper's targets for it are
        // the first mistake told: the targets are built before the graph.
        let bad = |graph: &str, agents| {
            Scenario { graph: graph.parse().unwrap(), agents: Some(agents), ..Scenario::default() }
                .resolve()
                .unwrap_err()
                .to_string()
        };
        let e = bad("complete", 5000);
        assert!(e.contains("invalid --targets") && e.contains("not 5000 agents"), "{e}");
        // The graph's own errors stand where the targets are fine or cannot be built first.
        let e = Scenario {
            graph: "complete".parse().unwrap(),
            agents: Some(5000),
            targets: "random".parse().unwrap(),
            ..Scenario::default()
        }
        .resolve()
        .unwrap_err()
        .to_string();
        assert!(e.contains("invalid --agents") && e.contains("N ≤ 4096"), "{e}");
        let e = bad("star", 1);
        assert!(e.contains("invalid --agents") && e.contains("N ≥ 2"), "{e}");
        // The early targets are the ones the run uses.
        for graph in ["star", "circle", "path", "complete", "tree"] {
            let s = Scenario {
                graph: graph.parse().unwrap(),
                agents: Some(7),
                targets: "random".parse().unwrap(),
                init: "box".parse().unwrap(),
                ..Scenario::default()
            };
            let r = s.resolve().unwrap();
            let late = Targets::build(
                &s.targets,
                r.system.graph.n_agents(),
                None,
                r.scenario.graph_seed.unwrap(),
            )
            .unwrap();
            assert_eq!(r.system.targets.b, late.b, "{graph}");
        }
    }

    #[test]
    fn a_horizon_between_two_steps_is_told() {
        let asked = Scenario { t_end: 1.0, dt: 0.3, checkpoints: 3, ..Scenario::default() };
        let r = asked.resolve().unwrap();
        assert_eq!(r.grid.steps, 3);
        let note =
            r.horizon_note(asked.t_end).expect("T = 1 is not a whole number of steps of 0.3");
        assert!(
            note.contains("T = 1 is 3.33 steps of dt = 0.3")
                && note.ends_with("3 steps, and ends at T = 0.9"),
            "{note}"
        );
        // A whole number of steps, up to the rounding of steps·dt, says nothing.
        for (t_end, dt) in [(5000.0, 0.005), (0.9, 0.3), (27777.775, 0.005), (1.0, 0.1)] {
            let asked = Scenario { t_end, dt, checkpoints: 1, ..Scenario::default() };
            assert_eq!(asked.resolve().unwrap().horizon_note(t_end), None, "{t_end} {dt}");
        }
    }

    #[test]
    fn a_run_shorter_than_its_checkpoints_records_every_step() {
        // The default 100 checkpoints on a 20-step run: Φ at every step, and the
        // resolved scenario says so (so that it resolves to the same grid again).
        let r = Scenario { t_end: 1.0, dt: 0.05, ..Scenario::default() }.resolve().unwrap();
        assert_eq!((r.grid.steps, r.grid.checkpoint_every, r.grid.n_checkpoints()), (20, 1, 21));
        assert_eq!(r.scenario.checkpoints, 20);
        assert_eq!(r.scenario.resolve().unwrap().grid, r.grid);
        // Fewer checkpoints than steps are kept as given.
        let r = Scenario { t_end: 1.0, dt: 0.05, checkpoints: 4, ..Scenario::default() }
            .resolve()
            .unwrap();
        assert_eq!(
            (r.scenario.checkpoints, r.grid.checkpoint_every, r.grid.n_checkpoints()),
            (4, 5, 5)
        );
        let e =
            Scenario { checkpoints: 0, ..Scenario::default() }.resolve().unwrap_err().to_string();
        assert!(e.contains("--checkpoints") && e.contains("≥ 1"), "{e}");
    }

    #[test]
    fn toml_round_trip_and_resolution_fill_in_defaults() {
        let r = Scenario {
            graph: GraphSpec::Tree,
            agents: Some(7),
            init: "gaussian:0.3".parse().unwrap(),
            targets: "random:2".parse().unwrap(),
            ..Scenario::default()
        }
        .resolve()
        .unwrap();
        assert_eq!(r.scenario.dim, Some(2));
        assert_eq!(r.scenario.graph_seed, Some(1));
        let text = r.scenario.to_toml();
        assert!(
            text.contains("graph = \"tree\"") && text.contains("init = \"gaussian:0.3\""),
            "{text}"
        );
        let back = Scenario::from_toml_str(&text, std::path::Path::new("x.toml")).unwrap();
        assert_eq!(back, r.scenario);
        assert_eq!(back.resolve().unwrap().system.graph, r.system.graph);
    }

    #[test]
    fn input_files_are_known_by_the_values_read_from_them() {
        let dir = tempfile::tempdir().unwrap();
        let file = |name: &str, text: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, text).unwrap();
            p.display().to_string()
        };
        let (graph, targets, init) = (
            file("g.txt", "0 1\n1 2\n2 3\n"),
            file("b.txt", "0 0\n1 0\n2 0\n3 0\n"),
            file("a.txt", "0 1\n1 1\n2 1\n3 1\n"),
        );
        let s = Scenario {
            graph: GraphSpec::File(graph.clone()),
            targets: TargetSpec::File { path: targets.clone() },
            init: InitSpec::File { path: init.clone() },
            recentre: true,
            ..Scenario::default()
        };
        let res = s.resolve().unwrap();
        let keys: Vec<(&str, String)> =
            res.inputs.iter().map(|f| (f.key.as_str(), f.spec.clone())).collect();
        assert_eq!(
            keys,
            [
                ("graph", format!("file:{graph}")),
                ("targets", format!("file:{targets}")),
                ("init", format!("file:{init}"))
            ]
        );
        assert_ne!(res.hash_hex(), res.scenario.hash_hex(), "the values are part of the identity");
        // Comments and spacing read as the same values; any other value does not.
        file("g.txt", "# the path\n0   1\n\n1 2 # middle\n2 3\n");
        assert_eq!(s.resolve().unwrap().hash_hex(), res.hash_hex());
        for (name, text, key) in [
            ("g.txt", "0 1\n1 3\n2 3\n", "graph"),
            ("b.txt", "0 0\n1 0\n2 0.5\n3 -0.5\n", "targets"),
            ("a.txt", "0 1\n1 1\n2 1\n3 2\n", "init"),
        ] {
            let before = std::fs::read_to_string(dir.path().join(name)).unwrap();
            file(name, text);
            let other = s.resolve().unwrap();
            assert_eq!(other.scenario, res.scenario);
            assert_ne!(other.hash_hex(), res.hash_hex(), "{key}");
            let differ = input_differences(&res.inputs, &other.inputs, ["there", "here"]);
            assert_eq!(differ.len(), 1, "{differ:?}");
            assert!(
                differ[0].starts_with(&format!("--{key} file:"))
                    && differ[0].contains(" there, ")
                    && differ[0].ends_with(" here"),
                "{differ:?}"
            );
            file(name, &before);
        }
        assert_eq!(s.resolve().unwrap().hash_hex(), res.hash_hex());
        // A scenario that reads no file keeps the scenario's own hash (runs written before
        // input files were recorded stay continuable).
        let plain = Scenario::default().resolve().unwrap();
        assert!(plain.inputs.is_empty());
        assert_eq!(plain.hash_hex(), plain.scenario.hash_hex());
        let only_there = input_differences(&res.inputs, &[], ["there", "here"]);
        assert_eq!(only_there.len(), 3);
        assert!(only_there.iter().all(|d| d.ends_with("not read here")), "{only_there:?}");
    }

    #[test]
    fn toml_errors_name_the_key_and_line() {
        let p = std::path::Path::new("s.toml");
        let e =
            Scenario::from_toml_str("paths = 10\ngraf = \"star\"\n", p).unwrap_err().to_string();
        assert!(e.contains("graf") && e.contains("line 2"), "{e}");
        let e = Scenario::from_toml_str("graph = \"ring\"\n", p).unwrap_err().to_string();
        assert!(e.contains("unknown graph"), "{e}");
        let e = Scenario::from_toml_str("dt = \"fast\"\n", p).unwrap_err().to_string();
        assert!(e.contains("line 1"), "{e}");
    }

    #[test]
    fn bad_fields_are_named() {
        let cases: Vec<(Scenario, &str)> = vec![
            (Scenario { paths: 0, ..Default::default() }, "--paths"),
            (Scenario { dt: 0.0, ..Default::default() }, "--dt"),
            (Scenario { dt: f64::NAN, ..Default::default() }, "--dt"),
            (Scenario { t_end: -1.0, ..Default::default() }, "--t-end"),
            (Scenario { eps: vec![0.1, -1.0], ..Default::default() }, "--eps"),
            (
                Scenario { agents: Some(1), graph: GraphSpec::Star, ..Default::default() },
                "--agents",
            ),
            (Scenario { agents: Some(6), ..Default::default() }, "--targets"),
            (Scenario { dim: Some(4), ..Default::default() }, "--dim"),
            (Scenario { c1: -0.5, ..Default::default() }, "--c1"),
        ];
        for (s, field) in cases {
            let e = s.resolve().unwrap_err();
            assert!(e.is_bad_input(), "{e}");
            assert!(e.to_string().contains(field), "{field}: {e}");
        }
    }
}
