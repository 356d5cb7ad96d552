//! Parameter sweeps: a grid of scenarios run one cell after another on one engine, each
//! finished cell written to `sweep.csv` at once (atomically), so an interrupted sweep
//! resumes where it stopped.
//!
//! # Common random numbers
//! Every cell uses the same seed, so path p of every cell draws the same initial
//! condition (for random a(0)) and the same normal for (step, edge): differences between
//! cells come from the parameters, not from the noise. (Cells with a different dt or
//! graph map the same normals onto different times or edges.)

use crate::error::{Error, Result};
use crate::model::{GraphSpec, InitSpec, Schedule};
use crate::runner::{self, Engine, RunOptions};
use crate::scenario::Scenario;
use crate::stats::Accumulator;
use std::path::Path;

/// A parameter a sweep can vary.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Param {
    /// The graph.
    Graph,
    /// The number of agents.
    Agents,
    /// The dimension.
    Dim,
    /// The schedule.
    Schedule,
    /// Noise level c1.
    C1,
    /// Cooling rate c2.
    C2,
    /// The initial-condition spread (σ of `gaussian`, half-width of `box`).
    InitSpread,
    /// The step.
    Dt,
    /// The horizon.
    TEnd,
}

impl Param {
    /// The option name.
    pub fn name(self) -> &'static str {
        match self {
            Param::Graph => "graph",
            Param::Agents => "agents",
            Param::Dim => "dim",
            Param::Schedule => "schedule",
            Param::C1 => "c1",
            Param::C2 => "c2",
            Param::InitSpread => "init-spread",
            Param::Dt => "dt",
            Param::TEnd => "t-end",
        }
    }

    /// The parameter of an option name.
    pub fn from_name(name: &str) -> Option<Param> {
        [Param::Graph, Param::Agents, Param::Dim, Param::Schedule, Param::C1, Param::C2, Param::InitSpread, Param::Dt, Param::TEnd]
            .into_iter()
            .find(|p| p.name() == name)
    }

    fn numeric(self) -> bool {
        !matches!(self, Param::Graph | Param::Schedule)
    }
}

/// One value of a swept parameter.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    /// A number.
    Num(f64),
    /// A word (graph or schedule).
    Word(String),
}

impl std::fmt::Display for Value {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Value::Num(x) => write!(f, "{x}"),
            Value::Word(w) => f.write_str(w),
        }
    }
}

/// Parses a list (`a,b,c`) or a range (`lo..hi:N`, `lo..hi:lin:N`, `lo..hi:log:N`).
pub fn parse_values(param: Param, text: &str) -> Result<Vec<Value>> {
    let field = format!("--{}", param.name());
    let allowed = if param.numeric() {
        "a comma-separated list (0.1,0.5) or a range lo..hi:N, lo..hi:lin:N or lo..hi:log:N (N ≥ 2; log needs lo > 0)"
    } else {
        "a comma-separated list"
    };
    let bad = |problem: String| Error::invalid(field.clone(), problem, allowed);
    if text.trim().is_empty() {
        return Err(bad("an empty list".into()));
    }
    if let Some((lo, rest)) = text.split_once("..") {
        if !param.numeric() {
            return Err(bad(format!("'{text}' is a range")));
        }
        let parts: Vec<&str> = rest.split(':').collect();
        let (hi, kind, n) = match parts.as_slice() {
            [hi, n] => (*hi, "lin", *n),
            [hi, kind, n] => (*hi, *kind, *n),
            _ => return Err(bad(format!("'{text}' is not lo..hi:N or lo..hi:lin|log:N"))),
        };
        let num = |s: &str| s.trim().parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| bad(format!("'{s}' is not a number")));
        let (lo, hi) = (num(lo)?, num(hi)?);
        let n: usize = n.trim().parse().ok().filter(|&n| n >= 2).ok_or_else(|| bad(format!("'{n}' is not a count ≥ 2")))?;
        if n > 10_000 {
            return Err(bad(format!("{n} values")));
        }
        let values = match kind {
            "lin" => (0..n).map(|k| round_sig(lo + (hi - lo) * k as f64 / (n - 1) as f64)).collect::<Vec<_>>(),
            "log" => {
                if lo <= 0.0 || hi <= 0.0 {
                    return Err(bad(format!("a log range needs lo, hi > 0, not {lo}..{hi}")));
                }
                (0..n).map(|k| 10f64.powf(lo.log10() + (hi.log10() - lo.log10()) * k as f64 / (n - 1) as f64)).map(round_sig).collect()
            }
            other => return Err(bad(format!("'{other}' is neither lin nor log"))),
        };
        return Ok(values.into_iter().map(Value::Num).collect());
    }
    text.split(',')
        .map(|t| {
            let t = t.trim();
            if param.numeric() {
                t.parse::<f64>().ok().filter(|v| v.is_finite()).map(Value::Num).ok_or_else(|| bad(format!("'{t}' is not a number")))
            } else if t.is_empty() {
                Err(bad("an empty item".into()))
            } else {
                Ok(Value::Word(t.to_string()))
            }
        })
        .collect()
}

/// Twelve significant digits, so that log-spaced values print as 0.001, not 0.0009999999.
fn round_sig(x: f64) -> f64 {
    format!("{x:.11e}").parse().unwrap_or(x)
}

/// The grid: parameters in a fixed order, each with its values.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Grid {
    /// (parameter, values), in [`Param`] order.
    pub axes: Vec<(Param, Vec<Value>)>,
    /// T = horizon_c2 / c2 in every cell, when set (noise down to c1·e^−K at T).
    pub horizon_c2: Option<f64>,
}

impl Grid {
    /// Adds an axis (replacing an earlier one of the same parameter).
    pub fn set(&mut self, p: Param, values: Vec<Value>) {
        self.axes.retain(|(q, _)| *q != p);
        self.axes.push((p, values));
        self.axes.sort_by_key(|(q, _)| *q);
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        self.axes.iter().map(|(_, v)| v.len()).product()
    }

    /// True when there is no cell (never: an empty grid has one cell, the base).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The values of cell `k` (the last axis varies fastest).
    pub fn cell(&self, mut k: usize) -> Vec<(Param, Value)> {
        let mut out = vec![];
        for (p, vals) in self.axes.iter().rev() {
            out.push((*p, vals[k % vals.len()].clone()));
            k /= vals.len();
        }
        out.reverse();
        out
    }

    /// The scenario of cell `k` on `base`.
    pub fn scenario(&self, base: &Scenario, k: usize) -> Result<Scenario> {
        let mut s = base.clone();
        for (p, v) in self.cell(k) {
            let num = match &v {
                Value::Num(x) => *x,
                Value::Word(_) => f64::NAN,
            };
            let word = v.to_string();
            match p {
                Param::Graph => s.graph = word.parse::<GraphSpec>()?,
                Param::Schedule => s.schedule = word.parse::<Schedule>()?,
                Param::Agents => s.agents = Some(integer("--agents", num)?),
                Param::Dim => s.dim = Some(integer("--dim", num)?),
                Param::C1 => s.c1 = num,
                Param::C2 => s.c2 = num,
                Param::Dt => s.dt = num,
                Param::TEnd => s.t_end = num,
                Param::InitSpread => {
                    s.init = match s.init {
                        InitSpec::Gaussian { .. } => InitSpec::Gaussian { sigma: num },
                        InitSpec::Box { .. } => InitSpec::Box { half: num },
                        _ => {
                            return Err(Error::invalid(
                                "--init-spread",
                                "the initial condition is not random",
                                "--init gaussian or --init box in the base scenario",
                            ))
                        }
                    }
                }
            }
        }
        if let Some(k) = self.horizon_c2 {
            if s.c2.is_nan() || s.c2 <= 0.0 {
                return Err(Error::invalid("--horizon-c2", format!("c2 = {} in a cell", s.c2), "c2 > 0 in every cell"));
            }
            s.t_end = k / s.c2;
        }
        Ok(s)
    }
}

fn integer(field: &str, x: f64) -> Result<usize> {
    if x.fract() == 0.0 && (1.0..1e9).contains(&x) {
        Ok(x as usize)
    } else {
        Err(Error::invalid(field, format!("{x}"), "a positive integer"))
    }
}

/// The header of `sweep.csv`.
pub const SWEEP_COLUMNS: &str = "cell,graph,agents,dim,init,schedule,c1,c2,dt,t_end,seed,paths,eps,converged,probability,wilson95_lo,wilson95_hi,hit_time_q10,hit_time_q50,hit_time_q90,final_phi_q05,final_phi_q50,final_phi_q95,failed,scenario_hash,wall_s";

fn num(x: f64) -> String {
    if x.is_finite() {
        format!("{x}")
    } else {
        String::new()
    }
}

/// The rows of one finished cell, one per ε.
pub fn cell_rows(cell: usize, s: &Scenario, acc: &Accumulator, wall_s: f64) -> Vec<String> {
    let fq = acc.final_quantiles();
    (0..acc.eps.len())
        .map(|k| {
            let (c, p, ci) = acc.convergence(k);
            let h = acc.hit_time_quantiles(k).unwrap_or([f64::NAN; 3]);
            format!(
                "{cell},{},{},{},{},{},{},{},{},{},{},{},{},{c},{},{},{},{},{},{},{},{},{},{},{},{:.3}",
                s.graph,
                s.agents.unwrap_or(0),
                s.dim.unwrap_or(0),
                s.init,
                s.schedule,
                s.c1,
                s.c2,
                s.dt,
                s.t_end,
                s.seed,
                s.paths,
                acc.eps[k],
                num(p),
                num(ci.0),
                num(ci.1),
                num(h[0]),
                num(h[1]),
                num(h[2]),
                num(fq[1]),
                num(fq[3]),
                num(fq[5]),
                acc.failed,
                s.hash_hex(),
                wall_s
            )
        })
        .collect()
}

/// The finished cells of an existing `sweep.csv`: (cell index, scenario hash, its rows).
pub fn read_sweep(path: &Path) -> Result<Vec<(usize, String, Vec<String>)>> {
    let text =
        std::fs::read_to_string(path).map_err(|source| Error::Read { field: "--resume".into(), path: path.to_path_buf(), source })?;
    let mut lines = text.lines();
    if lines.next() != Some(SWEEP_COLUMNS) {
        return Err(Error::FileContent {
            field: "--resume".into(),
            path: path.to_path_buf(),
            line: 1,
            problem: "not a sweep.csv of this version (its header differs)".into(),
        });
    }
    let mut cells: Vec<(usize, String, Vec<String>)> = Vec::new();
    for (k, line) in lines.enumerate() {
        let fields: Vec<&str> = line.split(',').collect();
        let bad =
            || Error::FileContent { field: "--resume".into(), path: path.to_path_buf(), line: k + 2, problem: "malformed row".into() };
        if fields.len() != SWEEP_COLUMNS.split(',').count() {
            return Err(bad());
        }
        let cell: usize = fields[0].parse().map_err(|_| bad())?;
        let hash = fields[fields.len() - 2].to_string();
        match cells.last_mut() {
            Some((c, _, rows)) if *c == cell => rows.push(line.to_string()),
            _ => cells.push((cell, hash, vec![line.to_string()])),
        }
    }
    Ok(cells)
}

/// The file beside `sweep.csv` that says which sweep (and which shard of it) it holds.
pub const SWEEP_META: &str = "sweep.json";

/// `sweep.json`: the grid, the hash of every cell's resolved scenario, and the shard.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SweepMeta {
    /// `formation-ensemble/sweep/v1`.
    pub schema: String,
    /// The base scenario.
    pub base: Scenario,
    /// The swept parameters and their values, as given (`["c2", ["0.001", "0.01"]]`).
    pub axes: Vec<(String, Vec<String>)>,
    /// T = K/c2 per cell, when set.
    pub horizon_c2: Option<f64>,
    /// FNV-1a hash of all cells' scenario hashes: the sweep's identity.
    pub grid_hash: String,
    /// Number of cells.
    pub cells: usize,
    /// Which shard this directory holds (none: all cells).
    pub shard: Option<crate::shard::ShardSpec>,
}

impl SweepMeta {
    fn new(base: &Scenario, grid: &Grid, cells: &[crate::scenario::Resolved], shard: Option<crate::shard::ShardSpec>) -> Self {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for c in cells {
            for b in c.scenario.hash_hex().bytes() {
                h ^= b as u64;
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
        }
        SweepMeta {
            schema: "formation-ensemble/sweep/v1".into(),
            base: base.clone(),
            axes: grid.axes.iter().map(|(p, v)| (p.name().to_string(), v.iter().map(|x| x.to_string()).collect())).collect(),
            horizon_c2: grid.horizon_c2,
            grid_hash: format!("{h:016x}"),
            cells: cells.len(),
            shard,
        }
    }

    /// The grid back from its description.
    pub fn grid(&self) -> Result<Grid> {
        let mut g = Grid { horizon_c2: self.horizon_c2, ..Grid::default() };
        for (name, values) in &self.axes {
            let p = Param::from_name(name)
                .ok_or_else(|| Error::invalid("sweep.json", format!("unknown parameter '{name}'"), "the parameters of `ensemble sweep`"))?;
            g.set(p, parse_values(p, &values.join(","))?);
        }
        Ok(g)
    }
}

/// Merges the shard directories of one sweep into `out/sweep.csv`: all shards of the same
/// grid, each once, every cell present. Returns the grid (for the plot).
pub fn merge_sweep(out: &Path, shards: &[std::path::PathBuf]) -> Result<Grid> {
    let read_meta = |d: &Path| -> Result<SweepMeta> {
        let path = d.join(SWEEP_META);
        let text =
            std::fs::read_to_string(&path).map_err(|source| Error::Read { field: "merge SHARD".into(), path: path.clone(), source })?;
        serde_json::from_str(&text).map_err(|e| Error::FileContent {
            field: "merge SHARD".into(),
            path,
            line: e.line(),
            problem: e.to_string(),
        })
    };
    let metas: Vec<SweepMeta> = shards.iter().map(|d| read_meta(d)).collect::<Result<_>>()?;
    let first = &metas[0];
    let m = first.shard.map_or(1, |s| s.count);
    let mut seen: Vec<Option<&Path>> = vec![None; m as usize];
    for (d, meta) in shards.iter().zip(&metas) {
        if meta.grid_hash != first.grid_hash {
            return Err(Error::invalid(
                "merge SHARD",
                format!("{} is a shard of sweep {}, not {} of {}", d.display(), meta.grid_hash, first.grid_hash, shards[0].display()),
                "shards of one sweep",
            ));
        }
        let spec = meta.shard.unwrap_or(crate::shard::ShardSpec { index: 0, count: 1 });
        if spec.count != m {
            return Err(Error::invalid(
                "merge SHARD",
                format!("{} is shard {spec} but {} is of {m}", d.display(), shards[0].display()),
                "shards of one split",
            ));
        }
        if let Some(prev) = seen[spec.index as usize] {
            return Err(Error::invalid(
                "merge SHARD",
                format!("shard {spec} appears twice: {} and {}", prev.display(), d.display()),
                "each shard once",
            ));
        }
        seen[spec.index as usize] = Some(d);
    }
    let missing: Vec<String> = seen.iter().enumerate().filter(|(_, s)| s.is_none()).map(|(k, _)| format!("{k}/{m}")).collect();
    if !missing.is_empty() {
        return Err(Error::invalid("merge SHARD", format!("shard(s) {} missing", missing.join(", ")), format!("all {m} shards")));
    }
    let mut cells: Vec<(usize, String, Vec<String>)> = Vec::new();
    for d in shards {
        cells.extend(read_sweep(&d.join("sweep.csv"))?);
    }
    cells.sort_by_key(|(c, _, _)| *c);
    let have: Vec<usize> = cells.iter().map(|(c, _, _)| *c).collect();
    let absent: Vec<String> = (0..first.cells).filter(|k| !have.contains(k)).map(|k| k.to_string()).collect();
    if !absent.is_empty() {
        return Err(Error::invalid(
            "merge SHARD",
            format!("cell(s) {} not finished in any shard", absent.join(", ")),
            "finished shards (rerun a shard with --resume)",
        ));
    }
    let mut text = String::from(SWEEP_COLUMNS);
    text.push('\n');
    for (_, _, rows) in &cells {
        for r in rows {
            text += r;
            text.push('\n');
        }
    }
    std::fs::create_dir_all(out).map_err(|source| Error::Io { field: "merge OUT".into(), path: out.to_path_buf(), source })?;
    crate::output::write_atomic(&out.join("sweep.csv"), text.as_bytes())?;
    let merged = SweepMeta { shard: None, ..first.clone() };
    crate::output::write_atomic(
        &out.join(SWEEP_META),
        serde_json::to_string_pretty(&merged).map_err(|e| Error::Plot(e.to_string()))?.as_bytes(),
    )?;
    first.grid()
}

/// Options of a sweep.
pub struct SweepOptions<'a> {
    /// Skip cells already in `sweep.csv` with the same resolved scenario.
    pub resume: bool,
    /// Stop after this many newly run cells (default: none).
    pub max_cells: Option<usize>,
    /// Progress over the whole sweep.
    pub bar: Option<indicatif::ProgressBar>,
    /// Stop request (Ctrl-C).
    pub stop: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
    /// Called with each finished cell's scenario and statistics.
    pub on_cell: &'a mut dyn FnMut(usize, &Scenario, &Accumulator),
    /// Run only the cells k with k mod M = K (default: all).
    pub shard: Option<crate::shard::ShardSpec>,
}

/// What a sweep did.
#[derive(Clone, Debug, PartialEq)]
pub struct SweepReport {
    /// Cells in the grid.
    pub cells: usize,
    /// Cells run now.
    pub ran: usize,
    /// Cells found finished in `sweep.csv`.
    pub skipped: usize,
    /// True when stopped before the grid was done.
    pub partial: bool,
}

/// Runs the grid on `base` into `dir/sweep.csv`.
pub fn run_sweep(base: &Scenario, grid: &Grid, engine: &Engine, dir: &Path, opts: SweepOptions<'_>) -> Result<SweepReport> {
    let path = dir.join("sweep.csv");
    let mut done: Vec<(usize, String, Vec<String>)> = if opts.resume && path.exists() { read_sweep(&path)? } else { Vec::new() };
    if !opts.resume && path.exists() {
        return Err(Error::invalid(
            "sweep --out",
            format!("{} already exists", path.display()),
            "--resume to continue it, or another directory",
        ));
    }
    // Resolve every cell first: a bad cell is refused before anything runs.
    let mut cells = Vec::with_capacity(grid.len());
    for k in 0..grid.len() {
        let s = grid.scenario(base, k)?;
        let res = s.resolve()?;
        cells.push(res);
    }
    let mut report = SweepReport { cells: cells.len(), ran: 0, skipped: 0, partial: false };
    let meta = SweepMeta::new(base, grid, &cells, opts.shard);
    crate::output::write_atomic(
        &dir.join(SWEEP_META),
        serde_json::to_string_pretty(&meta).map_err(|e| Error::Plot(e.to_string()))?.as_bytes(),
    )?;
    for (k, res) in cells.iter().enumerate() {
        if opts.shard.is_some_and(|s| k as u32 % s.count != s.index) {
            continue;
        }
        let hash = res.scenario.hash_hex();
        if done.iter().any(|(c, h, _)| *c == k && *h == hash) {
            report.skipped += 1;
            if let Some(b) = &opts.bar {
                b.inc(res.scenario.paths * res.grid.steps as u64);
            }
            continue;
        }
        if opts.max_cells.is_some_and(|m| report.ran >= m)
            || opts.stop.as_ref().is_some_and(|s| s.load(std::sync::atomic::Ordering::Relaxed))
        {
            report.partial = true;
            break;
        }
        let ropts = RunOptions { stop: opts.stop.clone(), bar: opts.bar.clone(), ..RunOptions::default() };
        let out = runner::run(res, engine, &ropts, &mut |_| Ok(()))?;
        if out.partial {
            report.partial = true;
            break;
        }
        (opts.on_cell)(k, &res.scenario, &out.acc);
        done.retain(|(c, _, _)| *c != k);
        done.push((k, hash, cell_rows(k, &res.scenario, &out.acc, out.wall_s)));
        done.sort_by_key(|(c, _, _)| *c);
        let mut text = String::from(SWEEP_COLUMNS);
        text.push('\n');
        for (_, _, rows) in &done {
            for r in rows {
                text += r;
                text.push('\n');
            }
        }
        crate::output::write_atomic(&path, text.as_bytes())?;
        report.ran += 1;
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_and_ranges_parse() {
        assert_eq!(parse_values(Param::C1, "0.1,0.5").unwrap(), vec![Value::Num(0.1), Value::Num(0.5)]);
        let v = parse_values(Param::C2, "1e-4..1e-1:log:4").unwrap();
        assert_eq!(v, vec![Value::Num(1e-4), Value::Num(1e-3), Value::Num(1e-2), Value::Num(1e-1)]);
        assert_eq!(parse_values(Param::Dt, "0.1..0.3:3").unwrap(), vec![Value::Num(0.1), Value::Num(0.2), Value::Num(0.3)]);
        assert_eq!(parse_values(Param::Graph, "star,circle").unwrap(), vec![Value::Word("star".into()), Value::Word("circle".into())]);
    }

    #[test]
    fn bad_ranges_are_refused_with_the_option_named() {
        for (p, text) in [
            (Param::C2, "1e-4..1e-1:log:1"),
            (Param::C2, "0..1:log:3"),
            (Param::C2, "1..2:cubic:3"),
            (Param::C1, "a,b"),
            (Param::C1, ""),
            (Param::Graph, "star..circle:2"),
            (Param::Dt, "0.1..:3"),
            (Param::Dt, "1..2:3:4:5"),
        ] {
            let e = parse_values(p, text).unwrap_err().to_string();
            assert!(e.contains(&format!("--{}", p.name())), "{text}: {e}");
        }
    }

    #[test]
    fn cells_enumerate_the_product_last_axis_fastest() {
        let mut g = Grid::default();
        g.set(Param::Graph, parse_values(Param::Graph, "star,circle").unwrap());
        g.set(Param::C2, parse_values(Param::C2, "0.001,0.01,0.1").unwrap());
        assert_eq!(g.len(), 6);
        assert_eq!(g.cell(1), vec![(Param::Graph, Value::Word("star".into())), (Param::C2, Value::Num(0.01))]);
        assert_eq!(g.cell(3), vec![(Param::Graph, Value::Word("circle".into())), (Param::C2, Value::Num(0.001))]);
        g.horizon_c2 = Some(5.0);
        let s = g.scenario(&Scenario::default(), 5).unwrap();
        assert_eq!((s.graph.to_string().as_str(), s.c2, s.t_end), ("circle", 0.1, 50.0));
        let mut g = Grid::default();
        g.set(Param::InitSpread, vec![Value::Num(0.3)]);
        assert!(g.scenario(&Scenario::default(), 0).unwrap_err().to_string().contains("--init-spread"));
    }
}
