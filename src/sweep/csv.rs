//! The files of a sweep: `sweep.csv` (one row per cell and ε, in cell order) with its
//! reader, and `sweep.json` (which grid, which shard).

use super::grid::{parse_values, Grid, Param};
use crate::error::{Error, Result};
use crate::report::DtCheck;
use crate::scenario::{Resolved, Scenario};
use crate::shard::ShardSpec;
use crate::stats::Accumulator;
use std::path::Path;

/// The header of `sweep.csv`.
pub const SWEEP_COLUMNS: &str = "cell,graph,agents,dim,init,schedule,c1,c2,dt,scheme,t_end,seed,paths,eps,converged,probability,wilson95_lo,wilson95_hi,probability_half_dt,z_half_dt,moved_half_dt,hit_time_q10,hit_time_q50,hit_time_q90,final_phi_q05,final_phi_q50,final_phi_q95,failed,unstable_step,scenario_hash,backend,wall_s";

/// The headers of `sweep.csv` files written by earlier versions, newest first: before the
/// `unstable_step` column, and before the `backend` column too. Their rows are read with
/// the missing fields empty (not recorded).
const EARLIER_SWEEP_COLUMNS: [&str; 2] = [
    "cell,graph,agents,dim,init,schedule,c1,c2,dt,scheme,t_end,seed,paths,eps,converged,probability,wilson95_lo,wilson95_hi,probability_half_dt,z_half_dt,moved_half_dt,hit_time_q10,hit_time_q50,hit_time_q90,final_phi_q05,final_phi_q50,final_phi_q95,failed,scenario_hash,backend,wall_s",
    "cell,graph,agents,dim,init,schedule,c1,c2,dt,scheme,t_end,seed,paths,eps,converged,probability,wilson95_lo,wilson95_hi,probability_half_dt,z_half_dt,moved_half_dt,hit_time_q10,hit_time_q50,hit_time_q90,final_phi_q05,final_phi_q50,final_phi_q95,failed,scenario_hash,wall_s",
];

/// For a `sweep.csv` header `header` (this version's or an earlier one), where each of
/// this version's columns is in its rows (None: not in them, read as empty).
fn columns_of_header(header: &str) -> Option<Vec<Option<usize>>> {
    if header != SWEEP_COLUMNS && !EARLIER_SWEEP_COLUMNS.contains(&header) {
        return None;
    }
    let theirs: Vec<&str> = header.split(',').collect();
    Some(SWEEP_COLUMNS.split(',').map(|c| theirs.iter().position(|t| *t == c)).collect())
}

fn num(x: f64) -> String {
    if x.is_finite() {
        format!("{x}")
    } else {
        String::new()
    }
}

/// The rows of one finished cell, one per ε; with the cell's step-size check (`sweep
/// --dt-check`) the probability at dt/2, its z and whether it moved (else empty);
/// `unstable_step` whether the cell's dt is too long for its targets to hold
/// ([`Resolved::unstable_step`]); `backend` is [`crate::report::BackendInfo::arithmetic`]
/// of the backend that ran it.
pub fn cell_rows(
    cell: usize,
    res: &Resolved,
    acc: &Accumulator,
    check: Option<&DtCheck>,
    backend: &str,
    wall_s: f64,
) -> Vec<String> {
    let s = &res.scenario;
    let unstable = res.unstable_step().is_some();
    let fq = acc.final_quantiles();
    (0..acc.eps.len())
        .map(|k| {
            let (c, p, ci) = acc.convergence(k);
            let h = acc.hit_time_quantiles(k).unwrap_or([f64::NAN; 3]);
            let half = check.map_or(",,".to_string(), |c| {
                let r = &c.rows[k];
                format!("{},{},{}", num(r.p_half), num(r.z), r.moved)
            });
            format!(
                "{cell},{},{},{},{},{},{},{},{},{},{},{},{},{},{c},{},{},{},{half},{},{},{},{},{},{},{},{unstable},{},{},{:.3}",
                s.graph,
                s.agents.unwrap_or(0),
                s.dim.unwrap_or(0),
                s.init,
                s.schedule,
                s.c1,
                s.c2,
                s.dt,
                s.scheme,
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
                res.hash_hex(),
                backend.replace(',', ";"),
                wall_s
            )
        })
        .collect()
}

/// The finished cells of an existing `sweep.csv`: (cell index, scenario hash, its rows).
pub fn read_sweep(path: &Path) -> Result<Vec<CellRows>> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Read {
        field: "--resume".into(),
        path: path.to_path_buf(),
        err: source,
    })?;
    let mut lines = text.lines();
    let header = lines.next().unwrap_or("");
    let Some(columns) = columns_of_header(header) else {
        return Err(Error::FileContent {
            field: "--resume".into(),
            path: path.to_path_buf(),
            line: 1,
            problem: "not a sweep.csv of this version or an earlier one (its header differs)"
                .into(),
        });
    };
    if !text.is_empty() && !text.ends_with('\n') {
        let last = text.lines().count();
        return Err(Error::FileContent {
            field: "--resume".into(),
            path: path.to_path_buf(),
            line: last,
            problem: "the last line is incomplete (the file was cut); remove it to resume".into(),
        });
    }
    let mut cells: Vec<CellRows> = Vec::new();
    let width = header.split(',').count();
    for (k, line) in lines.enumerate() {
        let bad = |problem: &str| Error::FileContent {
            field: "--resume".into(),
            path: path.to_path_buf(),
            line: k + 2,
            problem: problem.into(),
        };
        let theirs: Vec<&str> = line.split(',').collect();
        if theirs.len() != width {
            return Err(bad("malformed row (wrong number of columns)"));
        }
        // An earlier version's row in this version's columns, those it lacks empty.
        let fields: Vec<&str> = columns.iter().map(|c| c.map_or("", |i| theirs[i])).collect();
        let line = fields.join(",");
        let cell: usize =
            fields[0].parse().map_err(|_| bad("malformed row (cell is not an index)"))?;
        if fields[EPS_COLUMN].parse::<f64>().is_err() {
            return Err(bad("malformed row (eps is not a number)"));
        }
        let hash = fields[HASH_COLUMN].to_string();
        match cells.last_mut() {
            Some((c, h, rows)) if *c == cell => {
                if *h != hash {
                    return Err(bad("rows of one cell with different scenario hashes"));
                }
                rows.push(line)
            }
            _ => {
                if cells.iter().any(|(c, _, _)| *c == cell) {
                    return Err(bad("a cell's rows are not together (cell repeated)"));
                }
                cells.push((cell, hash, vec![line]))
            }
        }
    }
    Ok(cells)
}

/// The column of ε in `sweep.csv`.
pub const EPS_COLUMN: usize = 13;
/// The column of the probability at dt/2 (empty unless the sweep ran `--dt-check`).
pub const HALF_DT_COLUMN: usize = 18;
/// The column of the cell's scenario hash.
const HASH_COLUMN: usize = 29;
/// The column of the backend's arithmetic.
const BACKEND_COLUMN: usize = 30;

/// The sweep's table.
pub const SWEEP_FILE: &str = "sweep.csv";

/// The file beside `sweep.csv` that says which sweep (and which shard of it) it holds.
pub const SWEEP_META: &str = "sweep.json";

/// The file that marks a sweep's directory, with what it is: a run is never written
/// beside it ([`crate::rundir::RunDir::check_holds_none`]).
pub const SWEEP_FILES: &[(&str, &str)] = &[(SWEEP_META, "a sweep")];

/// The files of fixed name a sweep writes: `sweep.csv`, `sweep.json` and its plot.
pub const SWEEP_OUTPUTS: [&str; 5] =
    [SWEEP_FILE, SWEEP_META, "sweep_plot.png", "sweep_plot.svg", "sweep_plot.csv"];

/// How the cells' `paths.csv` are named in a sweep directory, K the cell's number
/// (`sweep --save-paths`; [`cell_paths_name`]).
pub const CELL_PATHS_PATTERN: &str = "paths-cell-K.csv";

/// The name of cell `k`'s `paths.csv` (its paths' rows) in a sweep directory.
pub fn cell_paths_name(k: usize) -> String {
    CELL_PATHS_PATTERN.replace('K', &k.to_string())
}

/// The cell whose `paths.csv` `name` is ([`cell_paths_name`]), if it is one.
pub fn cell_of_paths_name(name: &str) -> Option<usize> {
    cell_in_name(CELL_PATHS_PATTERN, name)
}

/// The cell K of a file `name` that follows `pattern` (a cell's file name with K for its
/// number), if it does.
pub fn cell_in_name(pattern: &str, name: &str) -> Option<usize> {
    let (prefix, suffix) = pattern.split_once('K')?;
    name.strip_prefix(prefix)?.strip_suffix(suffix)?.parse().ok()
}

/// `sweep.json`: the grid, the hash of every cell's resolved scenario, and the shard.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SweepMeta {
    /// `formation-ensemble/sweep/v1`.
    pub schema: String,
    /// The base scenario.
    pub base: Scenario,
    /// The noise-stream layout the numbers were drawn with ([`crate::rng::STREAM_VERSION`];
    /// files written before it was recorded read as 1).
    #[serde(default = "crate::rng::stream_version_1")]
    pub stream_version: u32,

    /// The swept parameters and their values, as given (`["c2", ["0.001", "0.01"]]`).
    pub axes: Vec<(String, Vec<String>)>,
    /// T = K/c2 per cell, when set.
    pub horizon_c2: Option<f64>,
    /// FNV-1a hash of all cells' scenario hashes ([`Resolved::hash_hex`]): the sweep's
    /// identity.
    pub grid_hash: String,
    /// What its cells read from input files (`file:` graphs, targets or a(0)), each file
    /// once; absent where they read none (and in files written before it was recorded).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub inputs: Vec<crate::scenario::InputFile>,
    /// Number of cells.
    pub cells: usize,
    /// Which shard this directory holds (none: all cells).
    pub shard: Option<ShardSpec>,
}

impl SweepMeta {
    /// Which shard this directory holds: 0/1 for a whole sweep.
    pub fn shard_spec(&self) -> ShardSpec {
        self.shard.unwrap_or(ShardSpec { index: 0, count: 1 })
    }

    /// The description of a sweep of `cells` on `base` (this shard of it, if any).
    pub fn new(base: &Scenario, grid: &Grid, cells: &[Resolved], shard: Option<ShardSpec>) -> Self {
        let h = cells.iter().fold(crate::scenario::FNV_OFFSET, |h, c| {
            crate::scenario::fnv1a64(h, c.hash_hex().as_bytes())
        });
        let mut inputs: Vec<crate::scenario::InputFile> = Vec::new();
        for f in cells.iter().flat_map(|c| &c.inputs) {
            if !inputs.contains(f) {
                inputs.push(f.clone());
            }
        }
        SweepMeta {
            schema: "formation-ensemble/sweep/v1".into(),
            base: base.clone(),
            stream_version: crate::rng::STREAM_VERSION,
            axes: grid
                .axes
                .iter()
                .map(|(p, v)| (p.name().to_string(), v.iter().map(|x| x.to_string()).collect()))
                .collect(),
            horizon_c2: grid.horizon_c2,
            grid_hash: format!("{h:016x}"),
            inputs,
            cells: cells.len(),
            shard,
        }
    }

    /// What differs between the sweep described `there` (a directory's `sweep.json`) and
    /// this one, as `key: A there, B here` (the base's keys, the swept parameters, the
    /// horizon and the shard); empty when both are the same sweep.
    pub fn differences(&self, here: &SweepMeta) -> Vec<String> {
        if self.grid_hash == here.grid_hash && self.shard == here.shard && self.cells == here.cells
        {
            return Vec::new();
        }
        let mut differ: Vec<String> = Vec::new();
        if self.base != here.base {
            differ.extend(
                crate::job::scenario_differences(&self.base, &here.base)
                    .into_iter()
                    .map(|d| format!("base {d}")),
            );
        }
        let axes = |m: &SweepMeta| -> std::collections::BTreeMap<String, String> {
            m.axes.iter().map(|(p, v)| (p.clone(), v.join(","))).collect()
        };
        let (a, b) = (axes(self), axes(here));
        let names: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
        let unswept = "not swept".to_string();
        for n in names.into_iter().filter(|n| a.get(*n) != b.get(*n)) {
            differ.push(format!(
                "--{n}: {} there, {} here",
                a.get(n).unwrap_or(&unswept),
                b.get(n).unwrap_or(&unswept)
            ));
        }
        let show = |h: Option<f64>| h.map_or_else(|| "none".to_string(), |k| k.to_string());
        if self.horizon_c2 != here.horizon_c2 {
            differ.push(format!(
                "--horizon-c2: {} there, {} here",
                show(self.horizon_c2),
                show(here.horizon_c2)
            ));
        }
        if self.shard != here.shard {
            let show =
                |s: Option<ShardSpec>| s.map_or_else(|| "none".to_string(), |s| s.to_string());
            differ.push(format!("--shard: {} there, {} here", show(self.shard), show(here.shard)));
        }
        if differ.is_empty() {
            differ =
                crate::scenario::input_differences(&self.inputs, &here.inputs, ["there", "here"]);
        }
        if differ.is_empty() {
            differ.push(
                "the same options, other cells (written by another version of this program)".into(),
            );
        }
        differ
    }

    /// The grid back from its description.
    pub fn grid(&self) -> Result<Grid> {
        let mut g = Grid { horizon_c2: self.horizon_c2, ..Grid::default() };
        for (name, values) in &self.axes {
            let p = Param::from_name(name).ok_or_else(|| {
                Error::invalid(
                    "sweep.json",
                    format!("unknown parameter '{name}'"),
                    "the parameters of `ensemble sweep`",
                )
            })?;
            g.set(p, parse_values(p, &values.join(","))?);
        }
        Ok(g)
    }
}

/// A finished cell of `sweep.csv`: its index, its scenario's hash, its rows (one per ε).
pub type CellRows = (usize, String, Vec<String>);

/// The distinct backends (the `backend` column, where recorded) of finished cells, in
/// order of first appearance.
pub fn row_backends(cells: &[CellRows]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for r in cells.iter().flat_map(|(_, _, rows)| rows) {
        match r.split(',').nth(BACKEND_COLUMN) {
            Some(b) if !b.is_empty() && !out.iter().any(|o| o == b) => out.push(b.to_string()),
            _ => {}
        }
    }
    out
}

/// Writes `sweep.csv` atomically from finished cells in cell order.
pub fn write_sweep(path: &Path, cells: &[CellRows]) -> Result<()> {
    crate::rundir::write_atomic(path, sweep_text(cells).as_bytes())
}

/// `sweep.csv`'s text: the header and the cells' rows.
pub fn sweep_text(cells: &[CellRows]) -> String {
    let mut text = String::from(SWEEP_COLUMNS);
    text.push('\n');
    for (_, _, rows) in cells {
        for r in rows {
            text += r;
            text.push('\n');
        }
    }
    text
}

/// Reads `sweep.json` from a sweep directory.
pub fn read_meta(dir: &Path, field: &str) -> Result<SweepMeta> {
    crate::rundir::RunDir::open(dir, field)?.read_json(SWEEP_META)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cell_paths_names_read_back() {
        assert_eq!(cell_paths_name(17), "paths-cell-17.csv");
        assert_eq!(cell_of_paths_name("paths-cell-17.csv"), Some(17));
        for other in
            ["paths.csv", "paths-cell-.csv", "paths-cell-x.csv", ".paths-cell-3.csv.99.tmp"]
        {
            assert_eq!(cell_of_paths_name(other), None, "{other}");
        }
    }

    #[test]
    fn two_sweeps_differ_in_what_their_options_change() {
        let base = Scenario { paths: 10, ..Scenario::default() };
        let meta = |base: &Scenario,
                    axes: &[(Param, &str)],
                    horizon: Option<f64>,
                    shard: Option<ShardSpec>| {
            let mut g = Grid { horizon_c2: horizon, ..Grid::default() };
            for (p, v) in axes {
                g.set(*p, crate::sweep::parse_values(*p, v).unwrap());
            }
            SweepMeta::new(base, &g, &g.resolve_cells(base).unwrap(), shard)
        };
        let there = meta(&base, &[(Param::C2, "0.01,0.02")], None, None);
        assert!(there.differences(&there.clone()).is_empty());
        let here = meta(&base, &[(Param::C2, "0.01,0.02"), (Param::Graph, "star")], None, None);
        assert_eq!(there.differences(&here), ["--graph: not swept there, star here"]);
        let here = meta(
            &Scenario { seed: 7, ..base.clone() },
            &[(Param::C2, "0.01,0.02")],
            Some(4.0),
            Some(ShardSpec { index: 1, count: 2 }),
        );
        assert_eq!(
            there.differences(&here),
            [
                "base seed: 1 there, 7 here",
                "--horizon-c2: none there, 4 here",
                "--shard: none there, 1/2 here"
            ]
        );
        // The same options whose cells hash otherwise (another program version).
        let other = SweepMeta { grid_hash: "0".into(), ..there.clone() };
        assert_eq!(other.differences(&there).len(), 1);
        assert!(other.differences(&there)[0].contains("other cells"));
    }

    #[test]
    fn column_indices_name_their_columns() {
        let cols: Vec<&str> = SWEEP_COLUMNS.split(',').collect();
        assert_eq!(cols[EPS_COLUMN], "eps");
        assert_eq!(cols[HALF_DT_COLUMN], "probability_half_dt");
        assert_eq!(cols[HASH_COLUMN], "scenario_hash");
        assert_eq!(cols[BACKEND_COLUMN], "backend");
        assert_eq!(cols[HASH_COLUMN - 1], "unstable_step");
        let res = Scenario::default().resolve().unwrap();
        let s = &res.scenario;
        let acc = Accumulator::new(&s.eps, 0.05, s.dt, 10, 2);
        for row in cell_rows(3, &res, &acc, None, "gpu f32 on a, b", 1.0) {
            assert_eq!(row.split(',').count(), cols.len(), "{row}");
            assert!(
                row.ends_with(
                    ",false,{},gpu f32 on a; b,1.000".replace("{}", &s.hash_hex()).as_str()
                ),
                "{row}"
            );
        }
        let cells: Vec<CellRows> = ["cpu f32", "", "gpu f32 on a", "cpu f32"]
            .iter()
            .enumerate()
            .map(|(k, b)| (k, String::new(), cell_rows(k, &res, &acc, None, b, 1.0)))
            .collect();
        assert_eq!(
            row_backends(&cells),
            ["cpu f32", "gpu f32 on a"],
            "distinct, in order, an empty one not counted"
        );
        // The earlier headers are this one without the columns added since, and their
        // rows read with those fields empty.
        for (header, added) in EARLIER_SWEEP_COLUMNS
            .iter()
            .zip([&["unstable_step"][..], &["unstable_step", "backend"]])
        {
            let old: Vec<&str> = header.split(',').collect();
            assert_eq!(
                old,
                cols.iter().filter(|c| !added.contains(c)).copied().collect::<Vec<_>>()
            );
            let at = columns_of_header(header).unwrap();
            assert_eq!(at.iter().filter(|c| c.is_none()).count(), added.len());
            assert!(added.iter().all(|a| at[cols.iter().position(|c| c == a).unwrap()].is_none()));
        }
        assert!(columns_of_header("cell,graph").is_none());
    }

    #[test]
    fn a_sweep_csv_of_no_version_is_refused_and_an_earlier_ones_rows_read_in_this_ones_columns() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(SWEEP_FILE);
        std::fs::write(&path, "cell,graph\n0,circle\n").unwrap();
        let e = read_sweep(&path).unwrap_err();
        assert!(e.is_bad_input());
        assert!(
            e.to_string().contains("line 1: not a sweep.csv of this version or an earlier one"),
            "{e}"
        );
        // A row of the oldest layout, its fields moved to this layout's columns.
        let cols: Vec<&str> = SWEEP_COLUMNS.split(',').collect();
        let oldest: Vec<&str> = EARLIER_SWEEP_COLUMNS[1].split(',').collect();
        let row: Vec<String> = oldest
            .iter()
            .map(|c| {
                if *c == "cell" {
                    "4".into()
                } else if *c == "eps" {
                    "0.1".into()
                } else {
                    format!("<{c}>")
                }
            })
            .collect();
        std::fs::write(&path, format!("{}\n{}\n", EARLIER_SWEEP_COLUMNS[1], row.join(",")))
            .unwrap();
        let cells = read_sweep(&path).unwrap();
        assert_eq!((cells.len(), cells[0].0, cells[0].1.as_str()), (1, 4, "<scenario_hash>"));
        let fields: Vec<&str> = cells[0].2[0].split(',').collect();
        for (c, f) in cols.iter().zip(&fields) {
            let want = match *c {
                "cell" => "4".to_string(),
                "eps" => "0.1".to_string(),
                "unstable_step" | "backend" => String::new(),
                c => format!("<{c}>"),
            };
            assert_eq!(*f, want, "column {c}");
        }
    }
}
