//! The report of a run: the schema of `summary.json` (documented in
//! `docs/output-formats.md`), how it is built from a run's statistics, and its text.

use crate::cpu::reference::DeterministicBaselines;
use crate::error::{counted, show_num};
use crate::runner::{Engine, RunOutput};
use crate::scenario::{Resolved, Scenario};
use crate::stats::Accumulator;
use serde::{Deserialize, Serialize};

/// The schema tag of `summary.json`.
pub const SUMMARY_SCHEMA: &str = "formation-ensemble/summary/v1";

/// The program that wrote a file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Program {
    /// `formation-ensemble`.
    pub name: String,
    /// The crate version.
    pub version: String,
}

impl Program {
    /// This program.
    pub fn this() -> Self {
        Program { name: env!("CARGO_PKG_NAME").into(), version: env!("CARGO_PKG_VERSION").into() }
    }
}

/// The backend that ran.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BackendInfo {
    /// `gpu`, `cpu` or `reference`.
    pub kind: String,
    /// A readable description (adapter, threads, precision).
    pub description: String,
    /// The GPU adapter, if any.
    pub adapter: Option<String>,
    /// `f32` or `f64`.
    pub precision: String,
}

impl BackendInfo {
    /// The description of an engine.
    pub fn of(engine: &Engine) -> Self {
        BackendInfo {
            kind: engine.kind().into(),
            description: engine.describe(),
            adapter: engine.adapter(),
            precision: engine.precision().name().into(),
        }
    }

    /// True when two backends do the same arithmetic, so that a path's numbers are the
    /// same bits on both: the same kind, precision and adapter (thread counts and the
    /// lane kernel's instruction set change no bits).
    pub fn same_arithmetic(&self, other: &BackendInfo) -> bool {
        (&self.kind, &self.precision, &self.adapter)
            == (&other.kind, &other.precision, &other.adapter)
    }

    /// What decides a path's bits, in one CSV field: kind, precision and adapter
    /// (`cpu f32`, `gpu f32 on llvmpipe (…)`), commas turned into semicolons.
    pub fn arithmetic(&self) -> String {
        let mut s = format!("{} {}", self.kind, self.precision);
        if let Some(a) = &self.adapter {
            s += &format!(" on {a}");
        }
        s.replace([',', '\n', '\r'], ";")
    }

    /// The backend of a merge of shards, given as (shard index, its backend) in shard
    /// order: the shards' own where they agree; where they differ, `kind` and `precision`
    /// are `mixed`, `adapter` lists the distinct adapters, and `description` lists each
    /// distinct description with the shards that ran on it.
    pub fn of_shards(shards: &[(u32, &BackendInfo)]) -> BackendInfo {
        let Some(&(_, first)) = shards.first() else {
            return BackendInfo {
                kind: "mixed".into(),
                description: "no shards".into(),
                adapter: None,
                precision: "mixed".into(),
            };
        };
        let common = |f: &dyn Fn(&BackendInfo) -> &String| {
            if shards.iter().all(|(_, b)| f(b) == f(first)) {
                f(first).clone()
            } else {
                "mixed".to_string()
            }
        };
        let mut groups: Vec<(&str, Vec<u32>)> = Vec::new();
        for &(k, b) in shards {
            match groups.iter_mut().find(|(d, _)| *d == b.description) {
                Some((_, ks)) => ks.push(k),
                None => groups.push((&b.description, vec![k])),
            }
        }
        let description = if groups.len() == 1 {
            first.description.clone()
        } else {
            let part = |(d, ks): &(&str, Vec<u32>)| {
                let list: Vec<String> = ks.iter().map(|k| k.to_string()).collect();
                format!("{d} for shard{} {}", if ks.len() == 1 { "" } else { "s" }, list.join(", "))
            };
            groups.iter().map(part).collect::<Vec<_>>().join("; ")
        };
        let mut adapters: Vec<&str> = Vec::new();
        for a in shards.iter().filter_map(|(_, b)| b.adapter.as_deref()) {
            if !adapters.contains(&a) {
                adapters.push(a);
            }
        }
        let adapter = if shards.iter().all(|(_, b)| b.adapter == first.adapter) {
            first.adapter.clone()
        } else {
            Some(adapters.join("; ")).filter(|a| !a.is_empty())
        };
        BackendInfo {
            kind: common(&|b| &b.kind),
            description,
            adapter,
            precision: common(&|b| &b.precision),
        }
    }
}

/// A number of `summary.json`: as serde_json writes it (not finite: `null`, the schema's
/// undefined number, such as a quantile of no paths), and `null` read back as NaN, so that
/// the file of a run whose every path failed reads back (for `--resume` and `plot`).
mod null_as_nan {
    use serde::{Deserialize, Deserializer, Serializer};
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else {
            s.serialize_none()
        }
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

/// [`null_as_nan`] for each number of a fixed-size array.
mod nulls_as_nan {
    use serde::{Deserialize, Deserializer, Serializer};
    pub fn serialize<S: Serializer, const N: usize>(v: &[f64; N], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(v.iter().map(|x| x.is_finite().then_some(*x)))
    }
    pub fn deserialize<'de, D: Deserializer<'de>, const N: usize>(
        d: D,
    ) -> Result<[f64; N], D::Error> {
        let v = Vec::<Option<f64>>::deserialize(d)?;
        let n = v.len();
        let a: [Option<f64>; N] = v
            .try_into()
            .map_err(|_| serde::de::Error::invalid_length(n, &format!("{N} numbers").as_str()))?;
        Ok(a.map(|x| x.unwrap_or(f64::NAN)))
    }
}

/// Counts, times and rates of a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// Paths asked for.
    pub paths_requested: u64,
    /// Paths that finished (equal to the request unless `partial`).
    pub paths_completed: u64,
    /// True when the run was interrupted, and in a save of a run still going
    /// (`--save-every`); the numbers cover the completed paths only.
    pub partial: bool,
    /// Paths with non-finite values (counted, never averaged).
    pub failed: u64,
    /// Steps per path.
    pub steps: u32,
    /// Step length.
    #[serde(with = "null_as_nan")]
    pub dt: f64,
    /// Horizon T = steps·dt.
    #[serde(with = "null_as_nan")]
    pub t_end: f64,
    /// The seed.
    pub seed: u64,
    /// Wall time, seconds.
    #[serde(with = "null_as_nan")]
    pub wall_s: f64,
    /// Completed path-steps per second.
    #[serde(with = "null_as_nan")]
    pub path_steps_per_s: f64,
}

/// 10/50/90% quantiles of a first-hitting time.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HitQuantiles {
    /// 10%.
    #[serde(with = "null_as_nan")]
    pub q10: f64,
    /// Median.
    #[serde(with = "null_as_nan")]
    pub q50: f64,
    /// 90%.
    #[serde(with = "null_as_nan")]
    pub q90: f64,
}

/// The convergence numbers of one ε.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConvergenceInfo {
    /// The threshold.
    #[serde(with = "null_as_nan")]
    pub eps: f64,
    /// Paths with Φ(T) < ε.
    pub converged: u64,
    /// converged / paths_completed.
    #[serde(with = "null_as_nan")]
    pub probability: f64,
    /// 95% Wilson score interval of the probability.
    #[serde(with = "nulls_as_nan")]
    pub wilson95: [f64; 2],
    /// Paths that were below ε at some checkpointed step (not necessarily at T).
    pub ever_reached: u64,
    /// Quantiles of the first time Φ < ε over the paths that got there (null when none).
    pub first_hit_time: Option<HitQuantiles>,
}

/// Quantiles of Φ(T).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PhiQuantiles {
    /// Smallest.
    #[serde(with = "null_as_nan")]
    pub min: f64,
    /// 5%.
    #[serde(with = "null_as_nan")]
    pub q05: f64,
    /// 25%.
    #[serde(with = "null_as_nan")]
    pub q25: f64,
    /// Median.
    #[serde(with = "null_as_nan")]
    pub q50: f64,
    /// 75%.
    #[serde(with = "null_as_nan")]
    pub q75: f64,
    /// 95%.
    #[serde(with = "null_as_nan")]
    pub q95: f64,
    /// Largest.
    #[serde(with = "null_as_nan")]
    pub max: f64,
    /// Mean.
    #[serde(with = "null_as_nan")]
    pub mean: f64,
}

/// Near-collisions over the ensemble.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CollisionInfo {
    /// An edge shorter than this is a near-collision.
    #[serde(with = "null_as_nan")]
    pub threshold: f64,
    /// Paths whose minimum edge length fell below it.
    pub near_collision_paths: u64,
    /// Their fraction of the completed paths that did not fail.
    #[serde(with = "null_as_nan")]
    pub fraction: f64,
    /// min, 5/50/95%, max of each path's minimum edge length.
    #[serde(with = "nulls_as_nan")]
    pub min_edge_length: [f64; 5],
}

/// One near-collision of a deterministic run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NearCollisionInfo {
    /// Edge index.
    pub edge: usize,
    /// Its agents (0-based).
    pub agents: [u32; 2],
    /// When it was shortest.
    #[serde(with = "null_as_nan")]
    pub time: f64,
    /// Its shortest length.
    #[serde(with = "null_as_nan")]
    pub length: f64,
}

/// One deterministic (noise-free) run from the common a(0).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DeterministicRun {
    /// `euler`, `rk4` or `dopri5`.
    pub integrator: String,
    /// Where Φ settled.
    #[serde(with = "null_as_nan")]
    pub final_phi: f64,
    /// Shortest edge seen.
    #[serde(with = "null_as_nan")]
    pub min_edge_length: f64,
    /// Number of near-collisions.
    pub near_collision_count: usize,
    /// The first near-collisions (at most 20).
    pub near_collisions: Vec<NearCollisionInfo>,
    /// The run produced non-finite values.
    pub failed: bool,
}

/// The deterministic baseline, present when every path starts from the same a(0).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Baseline {
    /// The runs, one per integrator.
    pub runs: Vec<DeterministicRun>,
    /// True when a run passed a near-collision: then the plateau depends on the
    /// integrator and none of the values is "the" answer.
    pub integrator_dependent: bool,
    /// A sentence saying so.
    pub note: String,
}

/// The output files of the run, relative to the output directory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Files {
    /// Φ quantiles per checkpoint.
    pub timeseries: Option<String>,
    /// Per-path results.
    pub paths: Option<String>,
}

/// `summary.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// [`SUMMARY_SCHEMA`].
    pub schema: String,
    /// Who wrote it.
    pub program: Program,
    /// The fully resolved scenario.
    pub scenario: Scenario,
    /// FNV-1a hash of the scenario's TOML, continued over `inputs` where there are any
    /// ([`Resolved::hash_hex`]).
    pub scenario_hash: String,
    /// What the run read from its input files (a `file:` graph, targets or a(0)); absent
    /// where it reads none (and in files written before it was recorded).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub inputs: Vec<crate::scenario::InputFile>,
    /// The noise-stream layout the numbers were drawn with ([`crate::rng::STREAM_VERSION`];
    /// files written before it was recorded read as 1).
    #[serde(default = "crate::rng::stream_version_1")]
    pub stream_version: u32,
    /// The backend.
    pub backend: BackendInfo,
    /// Counts and times.
    pub run: RunInfo,
    /// One entry per ε.
    pub convergence: Vec<ConvergenceInfo>,
    /// Φ(T) of the paths that did not fail.
    pub final_phi: PhiQuantiles,
    /// Near-collisions.
    pub collisions: CollisionInfo,
    /// The deterministic baseline (null unless a(0) is the same for every path).
    pub deterministic: Option<Baseline>,
    /// The files written.
    pub files: Files,
    /// The step-size check (`--dt-check`), when asked for.
    pub dt_check: Option<DtCheck>,
    /// Where dt is too long for the target formation to hold (dt·λ_max ≥ 2 for the drift
    /// linearized at the targets: [`crate::model::stability`]), its numbers; null where it
    /// is short enough (and in files written before it was recorded).
    #[serde(default)]
    pub unstable_step: Option<crate::model::stability::UnstableStep>,
}

/// One ε of the step-size check.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DtCheckRow {
    /// The threshold.
    #[serde(with = "null_as_nan")]
    pub eps: f64,
    /// Probability at dt and its 95% interval.
    #[serde(with = "null_as_nan")]
    pub p_dt: f64,
    /// 95% Wilson interval at dt.
    #[serde(with = "nulls_as_nan")]
    pub ci_dt: [f64; 2],
    /// Probability at dt/2.
    #[serde(with = "null_as_nan")]
    pub p_half: f64,
    /// 95% Wilson interval at dt/2.
    #[serde(with = "nulls_as_nan")]
    pub ci_half: [f64; 2],
    /// p(dt/2) − p(dt) in units of its standard error (two independent proportions).
    #[serde(with = "null_as_nan")]
    pub z: f64,
    /// |z| > 1.96: halving dt moved the answer beyond the intervals.
    pub moved: bool,
}

/// The step-size check: the same scenario rerun at dt/2 (same seed, independent noise).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DtCheck {
    /// The step of the main run.
    #[serde(with = "null_as_nan")]
    pub dt: f64,
    /// Per ε.
    pub rows: Vec<DtCheckRow>,
    /// No probability moved.
    pub stable: bool,
}

/// Compares the convergence of a run at dt with a run at dt/2.
pub fn dt_check(dt: f64, at_dt: &Accumulator, at_half: &Accumulator) -> DtCheck {
    let rows: Vec<DtCheckRow> = (0..at_dt.eps.len())
        .map(|k| {
            let (_, p1, c1) = at_dt.convergence(k);
            let (_, p2, c2) = at_half.convergence(k);
            let z = crate::stats::two_proportion_z(p1, at_dt.paths, p2, at_half.paths);
            DtCheckRow {
                eps: at_dt.eps[k],
                p_dt: p1,
                ci_dt: [c1.0, c1.1],
                p_half: p2,
                ci_half: [c2.0, c2.1],
                z,
                moved: z.abs() > crate::stats::Z95,
            }
        })
        .collect();
    DtCheck { dt, stable: rows.iter().all(|r| !r.moved), rows }
}

/// The step-size check as text.
pub fn dt_check_text(c: &DtCheck) -> String {
    let mut t = format!(
        "step-size check: dt = {} against dt/2 = {} (same seed, independent noise):\n",
        show_num(c.dt),
        show_num(c.dt / 2.0)
    );
    for r in &c.rows {
        t += &format!(
            "  ε = {:<8} p = {:.4} ({:.4}–{:.4}) at dt, {:.4} ({:.4}–{:.4}) at dt/2: z = {:+.2}{}\n",
            show_num(r.eps),
            r.p_dt,
            r.ci_dt[0],
            r.ci_dt[1],
            r.p_half,
            r.ci_half[0],
            r.ci_half[1],
            r.z,
            if r.moved { "  MOVED" } else { "" }
        );
    }
    t += if c.stable {
        "  verdict: halving dt did not move the convergence probabilities beyond their 95% intervals\n"
    } else {
        "  verdict: halving dt MOVED the convergence probability; the answer is not converged in dt (take a smaller dt, and check again)\n"
    };
    t
}

/// The deterministic baseline from the three integrators' records.
pub fn baseline(b: &DeterministicBaselines) -> Baseline {
    let runs = b.named();
    let integrator_dependent = runs.iter().any(|(_, r)| r.near_collision_count > 0);
    Baseline {
        runs: runs
            .iter()
            .map(|(name, r)| DeterministicRun {
                integrator: name.to_string(),
                final_phi: r.final_phi,
                min_edge_length: r.min_edge_length,
                near_collision_count: r.near_collision_count,
                near_collisions: r
                    .near_collisions
                    .iter()
                    .take(20)
                    .map(|c| NearCollisionInfo {
                        edge: c.edge,
                        agents: [c.agents.0, c.agents.1],
                        time: c.time,
                        length: c.length,
                    })
                    .collect(),
                failed: r.failed,
            })
            .collect(),
        integrator_dependent,
        note: if integrator_dependent {
            "the deterministic runs passed near-collisions, where the vector field is discontinuous and the continuation is not unique: the plateau depends on the integrator".into()
        } else {
            "no near-collision: the integrators agree on the equilibrium reached".into()
        },
    }
}

/// Builds the summary of a run.
pub fn summarize(
    res: &Resolved,
    backend: BackendInfo,
    out: &RunOutput,
    baseline: Option<Baseline>,
    files: Files,
) -> Summary {
    let acc = &out.acc;
    let q = acc.final_quantiles();
    let mq = acc.min_edge_quantiles();
    let ok = acc.ok();
    Summary {
        schema: SUMMARY_SCHEMA.into(),
        program: Program::this(),
        scenario: res.scenario.clone(),
        scenario_hash: res.hash_hex(),
        inputs: res.inputs.clone(),
        stream_version: crate::rng::STREAM_VERSION,
        backend,
        run: RunInfo {
            paths_requested: res.scenario.paths,
            paths_completed: out.paths_done,
            partial: out.partial,
            failed: acc.failed,
            steps: res.grid.steps,
            dt: res.grid.dt,
            t_end: res.grid.t_end(),
            seed: res.scenario.seed,
            wall_s: out.wall_s,
            path_steps_per_s: out.paths_done as f64 * res.grid.steps as f64 / out.wall_s.max(1e-9),
        },
        convergence: (0..acc.eps.len())
            .map(|k| {
                let (c, p, ci) = acc.convergence(k);
                ConvergenceInfo {
                    eps: acc.eps[k],
                    converged: c,
                    probability: p,
                    wilson95: [ci.0, ci.1],
                    ever_reached: acc.hits[k].total(),
                    first_hit_time: acc.hit_time_quantiles(k).map(|[a, b, c]| HitQuantiles {
                        q10: a,
                        q50: b,
                        q90: c,
                    }),
                }
            })
            .collect(),
        final_phi: PhiQuantiles {
            min: q[0],
            q05: q[1],
            q25: q[2],
            q50: q[3],
            q75: q[4],
            q95: q[5],
            max: q[6],
            mean: if ok > 0 { acc.final_sum.value() / ok as f64 } else { f64::NAN },
        },
        collisions: CollisionInfo {
            threshold: acc.collision_threshold,
            near_collision_paths: acc.near_collision_paths,
            // Of no path that finished, undefined (null), as the quantiles beside it.
            fraction: if ok > 0 { acc.near_collision_paths as f64 / ok as f64 } else { f64::NAN },
            min_edge_length: [acc.min_edge_min, mq[0], mq[1], mq[2], acc.min_edge_max],
        },
        deterministic: baseline,
        files,
        dt_check: None,
        unstable_step: res.unstable_step(),
    }
}

/// One line naming a resolved scenario: graph, sizes, targets, start, schedule, T, dt,
/// scheme, seed.
pub fn scenario_line(sc: &Scenario) -> String {
    format!(
        "scenario: graph {} (N = {}), n = {}, targets {}, init {}, schedule {} (c1 = {}, c2 = {}), T = {}, dt = {}, scheme {}, seed {}",
        sc.graph,
        sc.agents.unwrap_or(0),
        sc.dim.unwrap_or(0),
        sc.targets,
        sc.init,
        sc.schedule,
        show_num(sc.c1),
        show_num(sc.c2),
        crate::error::show_rounded(sc.t_end),
        show_num(sc.dt),
        sc.scheme,
        sc.seed
    )
}

/// The summary as the text printed at the end of a run.
pub fn summary_text(s: &Summary) -> String {
    let mut t = String::new();
    let sc = &s.scenario;
    let r = &s.run;
    t += &scenario_line(sc);
    t.push('\n');
    t += &format!("backend: {}\n", s.backend.description);
    t += &format!(
        "paths: {} of {}{}, {} failed; {} each; wall {:.2} s ({:.3e} path-steps/s); {} {}\n",
        r.paths_completed,
        r.paths_requested,
        if r.partial { " (PARTIAL: interrupted)" } else { "" },
        r.failed,
        crate::error::counted(r.steps, "step"),
        r.wall_s,
        r.path_steps_per_s,
        s.program.name,
        s.program.version
    );
    t += "convergence, Φ(T) < ε:\n";
    for c in &s.convergence {
        let hits = match &c.first_hit_time {
            Some(h) => {
                format!(
                    "first Φ < ε at t = {:.1} / {:.1} / {:.1} (10/50/90%, {} got there)",
                    h.q10,
                    h.q50,
                    h.q90,
                    counted(c.ever_reached, "path")
                )
            }
            None => "never below ε".into(),
        };
        t += &format!(
            "  ε = {:<8} {:>8} paths, p = {:.4} (95% CI {:.4}–{:.4}); {}\n",
            show_num(c.eps),
            c.converged,
            c.probability,
            c.wilson95[0],
            c.wilson95[1],
            hits
        );
    }
    let f = &s.final_phi;
    let c = &s.collisions;
    // Failed paths have no Φ(T) or minimum edge length: quantiles of none are NaN.
    if r.failed >= r.paths_completed {
        t += "final Φ: none (no path finished without failing)\n";
        t += &format!(
            "near-collisions (an edge shorter than {}): none measured (no path finished without failing)\n",
            show_num(c.threshold)
        );
    } else {
        t += &format!(
            "final Φ: min {:.3e}, 5% {:.3e}, 25% {:.3e}, median {:.3e}, 75% {:.3e}, 95% {:.3e}, max {:.3e}, mean {:.3e}\n",
            f.min, f.q05, f.q25, f.q50, f.q75, f.q95, f.max, f.mean
        );
        t += &format!(
            "near-collisions (an edge shorter than {}): {} ({:.1}%); minimum edge length 5/50/95%: {:.2e} / {:.2e} / {:.2e}\n",
            show_num(c.threshold),
            counted(c.near_collision_paths, "path"),
            100.0 * c.fraction,
            c.min_edge_length[1],
            c.min_edge_length[2],
            c.min_edge_length[3]
        );
    }
    if let Some(b) = &s.deterministic {
        t += "deterministic system (no noise) from the same a(0) — the baseline annealing must beat:\n";
        for d in &b.runs {
            t += &deterministic_run_text(d, 6);
        }
        t += &format!("  note: {}\n", b.note);
    }
    if let Some(u) = &s.unstable_step {
        t += &u.note();
        t.push('\n');
    }
    t
}

/// A deterministic run's lines of a report: where Φ settled, its shortest edge, and its
/// first `shown` near-collisions.
fn deterministic_run_text(d: &DeterministicRun, shown: usize) -> String {
    let mut t = format!(
        "  {:<7} settles at Φ = {} (min edge length {:.2e}, {} near-collision(s){})\n",
        d.integrator,
        settled_phi(d.final_phi),
        d.min_edge_length,
        d.near_collision_count,
        if d.failed { ", FAILED" } else { "" }
    );
    for n in d.near_collisions.iter().take(shown) {
        t += &format!(
            "          edge {} = ({}, {}) came within {:.2e} at t = {:.3}\n",
            n.edge, n.agents[0], n.agents[1], n.length, n.time
        );
    }
    t
}

/// Where a deterministic run's Φ ended, as the reports print it: six decimals, in exponent
/// form from 10⁶ on (a run that a step too long throws off the targets ends near 1e171,
/// which six decimals wrote out in 180 digits).
fn settled_phi(x: f64) -> String {
    if x.abs() < 1e6 || !x.is_finite() {
        format!("{x:.6}")
    } else {
        format!("{x:.6e}")
    }
}

/// The report of the noise-free system from one a(0) (`--schedule none` with a fixed
/// a(0)): the three integrators and their near-collisions.
pub fn deterministic_text(res: &Resolved, b: &Baseline) -> String {
    let s = &res.scenario;
    let mut t = format!(
        "scenario: graph {} (N = {}), n = {}, targets {}, init {}, schedule none, T = {}\n",
        s.graph,
        res.system.n_agents(),
        res.system.dim(),
        s.targets,
        s.init,
        crate::error::show_rounded(res.grid.t_end())
    );
    t += "deterministic system (no noise):\n";
    for d in &b.runs {
        t += &deterministic_run_text(d, 8);
    }
    t += &format!("  note: {}\n", b.note);
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(kind: &str, description: &str, adapter: Option<&str>, precision: &str) -> BackendInfo {
        BackendInfo {
            kind: kind.into(),
            description: description.into(),
            adapter: adapter.map(Into::into),
            precision: precision.into(),
        }
    }

    #[test]
    fn a_settled_phi_is_six_decimals_or_in_exponent_form_when_large() {
        assert_eq!(settled_phi(4.985851), "4.985851");
        assert_eq!(settled_phi(999_999.5), "999999.500000");
        assert_eq!(settled_phi(2.066_478_833e171), "2.066479e171");
        assert_eq!(
            (settled_phi(f64::INFINITY), settled_phi(f64::NAN)),
            ("inf".to_string(), "NaN".to_string())
        );
    }

    /// Undefined numbers are written as serde_json writes a non-finite f64 (`null`) and
    /// read back as NaN; numbers round-trip exactly; an array of the wrong length is refused.
    #[test]
    fn undefined_numbers_are_null_in_the_file_and_nan_read_back() {
        let c = CollisionInfo {
            threshold: 0.05,
            near_collision_paths: 0,
            fraction: f64::NAN,
            min_edge_length: [f64::NAN, 0.1 + 0.2, f64::INFINITY, f64::NEG_INFINITY, 1e-300],
        };
        let text = serde_json::to_string(&c).unwrap();
        assert_eq!(
            text,
            r#"{"threshold":0.05,"near_collision_paths":0,"fraction":null,"min_edge_length":[null,0.30000000000000004,null,null,1e-300]}"#
        );
        let back: CollisionInfo = serde_json::from_str(&text).unwrap();
        assert!(
            back.fraction.is_nan()
                && back.min_edge_length[0].is_nan()
                && back.min_edge_length[2].is_nan()
        );
        assert_eq!(
            (back.threshold, back.min_edge_length[1], back.min_edge_length[4]),
            (0.05, 0.1 + 0.2, 1e-300)
        );
        let short =
            r#"{"threshold":0.05,"near_collision_paths":0,"fraction":1,"min_edge_length":[1,2]}"#;
        let e = serde_json::from_str::<CollisionInfo>(short).unwrap_err().to_string();
        assert!(e.contains("invalid length 2, expected 5 numbers"), "{e}");
    }

    #[test]
    fn shards_of_one_backend_keep_it_and_mixed_ones_are_named() {
        let cpu2 = info("cpu", "cpu (f32, avx2, 2 threads)", None, "f32");
        let cpu16 = info("cpu", "cpu (f32, avx512, 16 threads)", None, "f32");
        let gpu = info("gpu", "gpu: H100", Some("H100"), "f32");
        let f64 = info("reference", "cpu-reference (f64, 2 threads)", None, "f64");
        assert_eq!(BackendInfo::of_shards(&[(0, &cpu2), (1, &cpu2)]), cpu2);
        // Thread counts and instruction sets change no bits: listed, but one arithmetic.
        assert!(
            cpu2.same_arithmetic(&cpu16)
                && !cpu2.same_arithmetic(&gpu)
                && !cpu2.same_arithmetic(&f64)
        );
        assert_eq!(
            (cpu2.arithmetic(), cpu16.arithmetic()),
            ("cpu f32".to_string(), "cpu f32".to_string())
        );
        let lavapipe =
            info("gpu", "gpu: llvmpipe", Some("llvmpipe (LLVM 15.0.6, 256 bits)"), "f32");
        assert_eq!(lavapipe.arithmetic(), "gpu f32 on llvmpipe (LLVM 15.0.6; 256 bits)");
        let m = BackendInfo::of_shards(&[(0, &cpu2), (1, &cpu16), (2, &cpu2)]);
        assert_eq!(
            (m.kind.as_str(), m.precision.as_str(), m.adapter.as_deref()),
            ("cpu", "f32", None)
        );
        assert_eq!(
            m.description,
            "cpu (f32, avx2, 2 threads) for shards 0, 2; cpu (f32, avx512, 16 threads) for shard 1"
        );
        let m = BackendInfo::of_shards(&[(0, &gpu), (1, &f64), (2, &cpu2)]);
        assert_eq!(
            (m.kind.as_str(), m.precision.as_str(), m.adapter.as_deref()),
            ("mixed", "mixed", Some("H100"))
        );
        assert_eq!(
            m.description,
            "gpu: H100 for shard 0; cpu-reference (f64, 2 threads) for shard 1; cpu (f32, avx2, 2 threads) for shard 2"
        );
    }
}
