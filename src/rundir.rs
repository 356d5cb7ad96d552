//! A run directory (`--out`): the files a run writes and the readers of them, in one
//! place. `summary.json` (see [`crate::report`]), `timeseries.csv`, `stats.json` (the
//! mergeable statistics), `formation.json` (2-D runs), with `--save-paths` `paths.csv`,
//! and for a shard `shard.json`. Every file is written to a temporary name in the same
//! directory and renamed into place, so an interrupted run never leaves a half-written
//! file that looks whole.

use crate::error::{Error, Result};
use crate::kernel::{BatchResult, NEVER};
use crate::plot::FormationPicture;
use crate::report::Summary;
use crate::scenario::Resolved;
use crate::stats::Accumulator;
use std::io::Write;
use std::path::{Path, PathBuf};

/// `summary.json`.
pub const SUMMARY_FILE: &str = "summary.json";
/// `timeseries.csv`.
pub const TIMESERIES_FILE: &str = "timeseries.csv";
/// `stats.json`: the mergeable statistics behind the summary and the figures.
pub const STATS_FILE: &str = "stats.json";
/// `formation.json`: the formation picture's data (2-D scenarios).
pub const FORMATION_FILE: &str = "formation.json";
/// `paths.csv`: one row per path (`--save-paths`).
pub const PATHS_FILE: &str = "paths.csv";

/// A run's output directory.
#[derive(Clone, Debug, PartialEq)]
pub struct RunDir {
    path: PathBuf,
    /// The option that named it, for error messages (e.g. `--out`).
    field: String,
}

impl RunDir {
    /// The directory `path` for writing, created if missing; `field` is the option that
    /// named it. A path that exists and is not a directory is bad input.
    pub fn create(path: &Path, field: &str) -> Result<RunDir> {
        if path.exists() && !path.is_dir() {
            return Err(Error::invalid(
                field,
                format!("{} exists and is not a directory", path.display()),
                "a directory (created if missing)",
            ));
        }
        std::fs::create_dir_all(path).map_err(|source| Error::Io { field: field.into(), path: path.to_path_buf(), source })?;
        Ok(RunDir { path: path.to_path_buf(), field: field.into() })
    }

    /// An existing run directory, for reading; `field` names the argument.
    pub fn open(path: &Path, field: &str) -> Result<RunDir> {
        if !path.is_dir() {
            return Err(Error::invalid(field, format!("{} is not a directory", path.display()), "the --out directory of a run"));
        }
        Ok(RunDir { path: path.to_path_buf(), field: field.into() })
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The path of a file in it.
    pub fn file(&self, name: &str) -> PathBuf {
        self.path.join(name)
    }

    /// Bytes free for this directory's files (None when unknown).
    pub fn free_bytes(&self) -> Option<u64> {
        fs4::available_space(&self.path).ok()
    }

    /// Writes `name` atomically.
    pub fn write(&self, name: &str, bytes: &[u8]) -> Result<()> {
        write_atomic_as(&self.field, &self.file(name), bytes)
    }

    /// Writes a JSON file atomically (pretty when `pretty`).
    pub fn write_json<T: serde::Serialize>(&self, name: &str, value: &T, pretty: bool) -> Result<()> {
        let text = if pretty { serde_json::to_string_pretty(value) } else { serde_json::to_string(value) };
        let text = text.map_err(|e| Error::Io { field: self.field.clone(), path: self.file(name), source: std::io::Error::other(e) })?;
        self.write(name, text.as_bytes())
    }

    /// Reads a file as text.
    pub fn read(&self, name: &str) -> Result<String> {
        let path = self.file(name);
        std::fs::read_to_string(&path).map_err(|source| Error::Read { field: self.field.clone(), path, source })
    }

    /// Reads and parses a JSON file; a malformed one is bad input naming the file and line.
    pub fn read_json<T: serde::de::DeserializeOwned>(&self, name: &str) -> Result<T> {
        let text = self.read(name)?;
        serde_json::from_str(&text).map_err(|e| self.malformed(name, e.line(), e.to_string()))
    }

    fn malformed(&self, name: &str, line: usize, problem: impl Into<String>) -> Error {
        Self::malformed_at(&self.path, &self.field, name, line, problem)
    }

    /// The error for line `line` of file `name` in directory `dir` (named by `field`).
    pub fn malformed_at(dir: &Path, field: &str, name: &str, line: usize, problem: impl Into<String>) -> Error {
        Error::FileContent { field: field.into(), path: dir.join(name), line, problem: problem.into() }
    }

    /// Writes `summary.json`.
    pub fn write_summary(&self, s: &Summary) -> Result<()> {
        self.write_json(SUMMARY_FILE, s, true)
    }

    /// Reads `summary.json`.
    pub fn read_summary(&self) -> Result<Summary> {
        self.read_json(SUMMARY_FILE)
    }

    /// Writes `stats.json`.
    pub fn write_stats(&self, acc: &Accumulator) -> Result<()> {
        self.write_json(STATS_FILE, acc, false)
    }

    /// Reads `stats.json`.
    pub fn read_stats(&self) -> Result<Accumulator> {
        self.read_json(STATS_FILE)
    }

    /// Writes `formation.json`.
    pub fn write_formation(&self, f: &FormationPicture) -> Result<()> {
        self.write_json(FORMATION_FILE, f, false)
    }

    /// Reads `formation.json` if the run wrote one.
    pub fn read_formation(&self) -> Result<Option<FormationPicture>> {
        if !self.file(FORMATION_FILE).exists() {
            return Ok(None);
        }
        self.read_json(FORMATION_FILE).map(Some)
    }

    /// Writes `timeseries.csv`.
    pub fn write_timeseries(&self, res: &Resolved, acc: &Accumulator) -> Result<()> {
        self.write(TIMESERIES_FILE, timeseries_csv(res, acc).as_bytes())
    }

    /// Reads `timeseries.csv`: per row t, q05, q25, q50, q75, q95.
    pub fn read_timeseries(&self) -> Result<Vec<[f64; 6]>> {
        let name = TIMESERIES_FILE;
        let text = self.read(name)?;
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
        let col = |c: &str| header.iter().position(|h| *h == c).ok_or_else(|| self.malformed(name, 1, format!("no column '{c}'")));
        let idx = [col("t")?, col("q05")?, col("q25")?, col("q50")?, col("q75")?, col("q95")?];
        let mut rows = Vec::new();
        for (k, line) in lines.enumerate() {
            let fields: Vec<&str> = line.split(',').collect();
            let mut r = [f64::NAN; 6];
            for (slot, &i) in r.iter_mut().zip(&idx) {
                let f = fields.get(i).ok_or_else(|| self.malformed(name, k + 2, "too few columns"))?;
                *slot = if f.is_empty() {
                    f64::NAN
                } else {
                    f.parse().map_err(|_| self.malformed(name, k + 2, format!("'{f}' is not a number")))?
                };
            }
            rows.push(r);
        }
        if rows.is_empty() {
            return Err(self.malformed(name, 0, "no rows"));
        }
        Ok(rows)
    }

    /// Starts `paths.csv` (renamed into place by [`PathsCsv::finish`]).
    pub fn paths_csv(&self, eps: &[f64]) -> Result<PathsCsv> {
        PathsCsv::create(&self.file(PATHS_FILE), eps)
    }
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, synced, then renamed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_as("--out", path, bytes)
}

fn write_atomic_as(field: &str, path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = temp_name(path);
    let io = |source| Error::Io { field: field.into(), path: path.to_path_buf(), source };
    {
        let mut f = std::fs::File::create(&tmp).map_err(io)?;
        f.write_all(bytes).map_err(io)?;
        f.sync_all().map_err(io)?;
    }
    std::fs::rename(&tmp, path).map_err(io)
}

fn temp_name(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.{}.tmp", std::process::id()))
}

/// Column-friendly name of a threshold, e.g. `0.01` → `0.01`.
fn eps_name(e: f64) -> String {
    format!("{e}")
}

/// `timeseries.csv`: per checkpoint the time, the paths counted, Φ quantiles, the mean,
/// and the fraction below each ε.
pub fn timeseries_csv(res: &Resolved, acc: &Accumulator) -> String {
    let mut t = String::from("t,paths,q05,q25,q50,q75,q95,mean");
    for &e in &acc.eps {
        t += &format!(",frac_below_{}", eps_name(e));
    }
    t.push('\n');
    for (cp, time) in acc.checkpoints.iter().zip(res.grid.checkpoint_times()) {
        let n = cp.phi.total();
        let q = |p: f64| cp.phi.quantile(p, cp.min, cp.max);
        let mean = if n > 0 { cp.sum.value() / n as f64 } else { f64::NAN };
        t += &format!("{time},{n},{},{},{},{},{},{}", num(q(0.05)), num(q(0.25)), num(q(0.5)), num(q(0.75)), num(q(0.95)), num(mean));
        for &b in &cp.below {
            t += &format!(",{}", num(b as f64 / n.max(1) as f64));
        }
        t.push('\n');
    }
    t
}

/// A number for CSV: empty for NaN (read as missing by pandas, polars and R).
fn num(x: f64) -> String {
    if x.is_finite() {
        format!("{x:e}")
    } else {
        String::new()
    }
}

/// `paths.csv`, written as the batches arrive and renamed into place at the end.
pub struct PathsCsv {
    tmp: PathBuf,
    path: PathBuf,
    w: std::io::BufWriter<std::fs::File>,
    finished: bool,
}

impl Drop for PathsCsv {
    /// An unfinished file (an interrupted or failed run) leaves no temporary behind.
    fn drop(&mut self) {
        if !self.finished {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

impl PathsCsv {
    /// Starts the file with its header.
    pub fn create(path: &Path, eps: &[f64]) -> Result<Self> {
        let tmp = temp_name(path);
        let io = |source| Error::Io { field: "--save-paths".into(), path: path.to_path_buf(), source };
        let mut w = std::io::BufWriter::new(std::fs::File::create(&tmp).map_err(io)?);
        let mut h = String::from("path,final_phi");
        for &e in eps {
            h += &format!(",hit_time_{}", eps_name(e));
        }
        h += ",min_edge_length,failed\n";
        w.write_all(h.as_bytes()).map_err(io)?;
        Ok(PathsCsv { tmp, path: path.to_path_buf(), w, finished: false })
    }

    /// Appends a batch.
    pub fn write_batch(&mut self, res: &Resolved, b: &BatchResult) -> Result<()> {
        let mut t = String::new();
        for k in 0..b.n_paths as usize {
            let st = &b.stats[k];
            let failed = st.failed != 0 || !b.final_phi[k].is_finite();
            t += &format!("{},{}", b.path_offset as u64 + k as u64, if failed { String::new() } else { format!("{:e}", b.final_phi[k]) });
            for e in 0..res.record.eps.len() {
                let h = st.hit_step[e];
                t += &if h == NEVER || failed { ",".to_string() } else { format!(",{}", h as f64 * res.grid.dt) };
            }
            t += &format!(",{:e},{}\n", st.min_edge, failed as u8);
        }
        self.w.write_all(t.as_bytes()).map_err(|source| Error::Io { field: "--save-paths".into(), path: self.path.clone(), source })
    }

    /// Flushes and renames the file into place.
    pub fn finish(mut self) -> Result<()> {
        let path = self.path.clone();
        let io = |source| Error::Io { field: "--save-paths".into(), path: path.clone(), source };
        self.w.flush().map_err(io)?;
        self.w.get_ref().sync_all().map_err(io)?;
        std::fs::rename(&self.tmp, &self.path).map_err(io)?;
        self.finished = true;
        Ok(())
    }

    /// Bytes one path takes in the file, roughly, for disk estimates.
    pub fn bytes_per_path(n_eps: usize) -> u64 {
        32 + 14 * n_eps as u64 + 16
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn free_space_is_known_and_a_file_is_not_a_run_directory() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = RunDir::create(&tmp.path().join("run"), "--out").unwrap();
        assert!(dir.free_bytes().is_some_and(|b| b > 0));
        let file = tmp.path().join("file");
        std::fs::write(&file, "x").unwrap();
        let e = RunDir::create(&file, "--out").unwrap_err();
        assert!(e.is_bad_input() && e.to_string().contains("not a directory"), "{e}");
    }

    #[test]
    fn an_unfinished_paths_csv_leaves_no_temporary() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = RunDir::create(tmp.path(), "--out").unwrap();
        drop(dir.paths_csv(&[0.1]).unwrap());
        assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 0);
        dir.paths_csv(&[0.1]).unwrap().finish().unwrap();
        let names: Vec<_> = std::fs::read_dir(tmp.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, [PATHS_FILE]);
    }
}
