//! A run directory (`--out`): the files a run writes and the readers of them, in one
//! place. `summary.json` (see [`crate::report`]), `timeseries.csv`, `stats.json` (the
//! mergeable statistics), `formation.json` (2-D runs), with `--save-paths` `paths.csv`,
//! and for a shard `shard.json`. Every file is written to a temporary name in the same
//! directory and renamed into place, so an interrupted run never leaves a half-written
//! file that looks whole; a save's files go into place as one commit (`.commit.json`),
//! which the next opening completes where a kill cut it.

use crate::error::{show_time, Error, Result};
use crate::kernel::{BatchResult, NEVER};
use crate::plot::FormationPicture;
use crate::report::Summary;
use crate::scenario::Resolved;
use crate::stats::Accumulator;
use std::io::Write;
use std::path::{Path, PathBuf};

/// `summary.json`.
pub const SUMMARY_FILE: &str = "summary.json";

/// The files that mark a run's (or a shard's) directory, with what they are: a sweep is
/// never written beside them ([`RunDir::check_holds_none`]).
pub const RUN_FILES: &[(&str, &str)] =
    &[(SUMMARY_FILE, "a run"), (crate::shard::SHARD_FILE, "a shard of a run")];
/// `timeseries.csv`.
pub const TIMESERIES_FILE: &str = "timeseries.csv";
/// `stats.json`: the mergeable statistics behind the summary and the figures.
pub const STATS_FILE: &str = "stats.json";
/// `formation.json`: the formation picture's data (2-D scenarios).
pub const FORMATION_FILE: &str = "formation.json";
/// `paths.csv`: one row per path (`--save-paths`).
pub const PATHS_FILE: &str = "paths.csv";

/// `manifest.json`: the files the last run wrote into the directory.
pub const MANIFEST_FILE: &str = "manifest.json";

/// `.commit.json`: a save's renames and removals while they are being made
/// ([`RunDir::finish_run`]); one left by a process killed meanwhile is completed by the
/// next process that opens the directory, so the directory holds the whole save, never
/// its new `stats.json` beside the summary before it.
const COMMIT_FILE: &str = ".commit.json";

/// `.commit.json`: what a save puts into place, by plain file name in the directory.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
struct Commit {
    /// (temporary, final name), in order.
    renames: Vec<(String, String)>,
    /// The earlier run's files that the save does not write, removed after the renames.
    removals: Vec<String>,
}

/// What a directory held before manifests were written: a run's own file names and the
/// stems of its figures (each with `.png`, `.svg`, `.csv`).
const LEGACY_FILES: [&str; 6] =
    [SUMMARY_FILE, TIMESERIES_FILE, STATS_FILE, FORMATION_FILE, PATHS_FILE, "shard.json"];
const LEGACY_FIGURES: [&str; 5] =
    ["phi_band", "convergence", "hit_times", "final_phi", "formation"];

/// `manifest.json`'s marker: a manifest without it (of another program, or of a build
/// before manifests carried it) proves nothing about the files it lists.
pub const MANIFEST_SCHEMA: &str = "formation-ensemble/manifest/v1";

/// `manifest.json`.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Manifest {
    /// [`MANIFEST_SCHEMA`]; None in a manifest this build did not write.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub schema: Option<String>,
    /// The files of the run in this directory, relative to it.
    pub files: Vec<String>,
    /// Each file's SHA-256 (hex) as the run wrote it: what shows the next run that a file
    /// is still this program's before it replaces or removes it.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub sha256: std::collections::BTreeMap<String, String>,
}

/// The names of the files a run, shard or merge writes into its directory: the only ones
/// a manifest of an earlier build may list.
fn run_file_names() -> impl Iterator<Item = String> {
    let figures = LEGACY_FIGURES
        .iter()
        .flat_map(|stem| ["png", "svg", "csv"].map(|ext| format!("{stem}.{ext}")));
    LEGACY_FILES.iter().map(|s| s.to_string()).chain(figures)
}

/// The SHA-256 of the file at `path`, in hex.
fn sha256_hex(path: &Path) -> std::io::Result<String> {
    use sha2::Digest;
    let mut hasher = sha2::Sha256::new();
    std::io::copy(&mut std::fs::File::open(path)?, &mut hasher)?;
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// A run's output directory. A run into a directory that held another run leaves only
/// its own files there: it records what it wrote in `manifest.json`
/// ([`RunDir::finish_run`]) and removes the files of the earlier run that it did not
/// write again.
#[derive(Debug)]
pub struct RunDir {
    path: PathBuf,
    /// The option that named it, for error messages (e.g. `--out`).
    field: String,
    written: std::sync::Mutex<Vec<String>>,
    /// With [`RunDir::stage_writes`]: the files written so far, (temporary, final name).
    staged: std::sync::Mutex<Option<Vec<(PathBuf, PathBuf)>>>,
    /// The directory itself, opened and exclusively locked while this process writes it
    /// ([`RunDir::create`]; released when dropped); None for a reader ([`RunDir::open`])
    /// or where the file system cannot lock.
    _lock: Option<DirLock>,
    /// The directories [`RunDir::create`] made for it, the deepest first, each with its
    /// identity: removed when dropped while still empty (and still the one made, not
    /// another put at its path), so that a refused or failed request leaves none.
    created: Vec<(PathBuf, Option<(u64, u64)>)>,
}

/// A directory's exclusive advisory lock ([`lock_directory`]), released when dropped.
#[derive(Debug)]
struct DirLock(std::fs::File);

impl Drop for DirLock {
    /// Unlocks before the handle closes: a child process started meanwhile by any thread
    /// (between its fork and its exec) holds a copy of the handle, and the lock would last
    /// until that copy closed too. Tests that spawned processes beside a test that drops
    /// one directory and locks it again made that one fail now and then.
    fn drop(&mut self) {
        let _ = self.0.unlock();
    }
}

impl Drop for RunDir {
    /// Staged files never committed (the run failed before [`RunDir::finish_run`]) leave
    /// no temporaries behind.
    fn drop(&mut self) {
        if let Some(staged) = self.staged.lock().unwrap_or_else(|p| p.into_inner()).take() {
            for (tmp, _) in staged {
                let _ = std::fs::remove_file(tmp);
            }
        }
        // remove_dir removes only an empty directory: one that holds anything stays.
        for (d, made) in &self.created {
            if identity(d) != *made || std::fs::remove_dir(d).is_err() {
                break;
            }
        }
    }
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
        let missing: Vec<PathBuf> = path
            .ancestors()
            .take_while(|a| !a.as_os_str().is_empty() && !a.exists())
            .map(Path::to_path_buf)
            .collect();
        std::fs::create_dir_all(path).map_err(|source| {
            Error::invalid(
                field,
                format!("cannot create {}: {source}", path.display()),
                "a directory this user can create and write",
            )
        })?;
        let mut dir = RunDir::at(path, field, lock_directory(path, field)?);
        dir.created = missing.into_iter().map(|d| (d.clone(), identity(&d))).collect();
        dir.check_writable()?;
        let names: Vec<String> =
            run_file_names().chain([MANIFEST_FILE.to_string(), COMMIT_FILE.to_string()]).collect();
        dir.check_names_are_files(&names.iter().map(String::as_str).collect::<Vec<_>>())?;
        // Before the stale temporaries go: a cut save's are still to be put in place.
        dir.complete_cut_save()?;
        dir.remove_stale_temporaries();
        Ok(dir)
    }

    /// Refuses the directory where one of `names`, which a run writes as files, is taken
    /// by something else (a directory, a link): the run would otherwise do all its work
    /// and fail at its end, in the middle of putting its files into place.
    pub fn check_names_are_files(&self, names: &[&str]) -> Result<()> {
        for name in names {
            let p = self.file(name);
            if std::fs::symlink_metadata(&p).is_ok_and(|m| !m.is_file()) {
                return Err(Error::invalid(
                    &self.field,
                    format!("{} is not a plain file, and this writes a file of that name", p.display()),
                    "a directory where the files it writes are plain files or absent: move that one away, or another directory",
                ));
            }
        }
        Ok(())
    }

    /// Refuses, before anything in it is replaced or removed, a run directory whose files
    /// this program cannot show are its own: a `manifest.json` it did not write (without
    /// its marker and naming a file no run writes, or naming a path outside the
    /// directory), a file the manifest lists that is not as its run left it (edited, or
    /// another file put in its place), or a file at a name a run writes that no manifest
    /// lists. A directory of a build before manifests (a `summary.json` or `shard.json`
    /// and no manifest) is taken as it was.
    pub fn check_owned(&self) -> Result<()> {
        let refuse = |problem: String| {
            Err(Error::invalid(&self.field, problem, "a directory that a run of this program wrote, or a new one (or move that file away)"))
        };
        let manifest = self.file(MANIFEST_FILE);
        let listed = if manifest.exists() {
            let m: Manifest = self.read_json(MANIFEST_FILE)?;
            if let Some(n) = m.files.iter().find(|n| !plain_name(n)) {
                return refuse(format!(
                    "{} lists '{n}', which is no file of the directory",
                    manifest.display()
                ));
            }
            match m.schema.as_deref() {
                Some(MANIFEST_SCHEMA) => {
                    for name in &m.files {
                        let p = self.file(name);
                        if std::fs::symlink_metadata(&p).is_err() {
                            continue;
                        }
                        let now = sha256_hex(&p).map_err(|e| self.io(name, e))?;
                        if m.sha256.get(name) != Some(&now) {
                            return refuse(format!(
                                "{} is not as the run that wrote it left it (changed since, or another file put in its place)",
                                p.display()
                            ));
                        }
                    }
                }
                None => {
                    let names: Vec<String> = run_file_names().collect();
                    if let Some(n) = m.files.iter().find(|n| !names.contains(n)) {
                        return refuse(format!(
                            "{} was not written by this program: it lists {n}, which no run writes",
                            manifest.display()
                        ));
                    }
                }
                Some(other) => {
                    return refuse(format!("{} is of another format ({other})", manifest.display()))
                }
            }
            m.files
        } else if self.holds_run_files() {
            return Ok(());
        } else {
            Vec::new()
        };
        // A directory there is in the way (and refused where a run is to write), not replaced.
        let replaceable =
            |n: &str| std::fs::symlink_metadata(self.file(n)).is_ok_and(|m| !m.is_dir());
        if let Some(n) = run_file_names().find(|n| !listed.contains(n) && replaceable(n)) {
            return refuse(format!(
                "{} is not a file of a run there: no manifest.json lists it",
                self.file(&n).display()
            ));
        }
        Ok(())
    }

    /// Refuses a directory this process cannot write into (bad input), by creating and
    /// removing a probe file.
    pub fn check_writable(&self) -> Result<()> {
        let probe = self.path.join(format!(".probe.{}.tmp", std::process::id()));
        let r = std::fs::File::create(&probe).and_then(|f| {
            drop(f);
            std::fs::remove_file(&probe)
        });
        r.map_err(|source| {
            Error::invalid(
                &self.field,
                format!("{} is not writable: {source}", self.path.display()),
                "a directory this user can write",
            )
        })
    }

    /// Refuses the directory where it holds any of `files` (name, what it is): a run's
    /// files never go beside a sweep's, nor the other way round, where `plot` and
    /// `merge` would read the one for the other and neither run's clean-up removes the
    /// other's files.
    pub fn check_holds_none(&self, files: &[(&str, &str)]) -> Result<()> {
        match files.iter().find(|(name, _)| self.file(name).exists()) {
            Some((name, what)) => Err(Error::invalid(
                &self.field,
                format!("{} holds {what} ({name})", self.path.display()),
                "another directory (a run and a sweep never share one)",
            )),
            None => Ok(()),
        }
    }

    /// Removes `.NAME.PID.tmp` (and `.NAME.tmp.PID.EXT`) files whose process is gone: the
    /// leftovers of runs killed while writing (SIGKILL skips every clean-up).
    fn remove_stale_temporaries(&self) {
        let Ok(entries) = std::fs::read_dir(&self.path) else { return };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(pid) = temp_owner(&name) {
                if pid != std::process::id() && !process_alive(pid) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }

    /// Records that this run wrote `name` (files written through [`RunDir::write`] are
    /// recorded by it).
    pub fn record(&self, name: &str) {
        let mut w = self.written.lock().unwrap_or_else(|p| p.into_inner());
        if !w.iter().any(|n| n == name) {
            w.push(name.to_string());
        }
    }

    /// Records files written into this directory by path (figures).
    pub fn record_paths(&self, paths: &[PathBuf]) {
        for p in paths {
            if let Some(n) = p.strip_prefix(&self.path).ok().and_then(|r| r.to_str()) {
                self.record(n);
            }
        }
    }

    /// True when the directory holds a run's or a shard's own file (`summary.json`,
    /// `shard.json`): without a manifest, a run of a build before manifests.
    fn holds_run_files(&self) -> bool {
        RUN_FILES.iter().any(|(name, _)| self.file(name).exists())
    }

    /// The manifest this directory holds: `manifest.json`, or for a directory written
    /// before manifests existed, the run files it holds by name.
    fn previous_manifest(&self) -> Manifest {
        if let Ok(m) = self.read_json::<Manifest>(MANIFEST_FILE) {
            return m;
        }
        if !self.holds_run_files() {
            return Manifest::default();
        }
        Manifest { files: run_file_names().collect(), ..Manifest::default() }
    }

    /// The manifest of `files`, each with its SHA-256: `known`'s where it has one and the
    /// file was not written by this process, else the hash of what this process wrote (its
    /// staged temporary where it has one, else the file in place).
    fn manifest_of(
        &self,
        files: Vec<String>,
        known: &std::collections::BTreeMap<String, String>,
    ) -> Result<Manifest> {
        let staged: Vec<(PathBuf, PathBuf)> =
            self.staged.lock().unwrap_or_else(|p| p.into_inner()).clone().unwrap_or_default();
        let written = self.written.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let mut sha256 = std::collections::BTreeMap::new();
        for name in &files {
            let path = self.file(name);
            let digest = match (known.get(name), written.contains(name)) {
                (Some(d), false) => d.clone(),
                _ => {
                    let staged_as = staged
                        .iter()
                        .find(|(_, p)| p.file_name().is_some_and(|n| n == name.as_str()));
                    let at = staged_as.map_or(path.clone(), |(tmp, _)| tmp.clone());
                    match sha256_hex(&at) {
                        Ok(d) => d,
                        Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
                        Err(e) => return Err(self.io(name, e)),
                    }
                }
            };
            sha256.insert(name.clone(), digest);
        }
        Ok(Manifest { schema: Some(MANIFEST_SCHEMA.into()), files, sha256 })
    }

    /// Ends a run: puts its staged files in place ([`RunDir::stage_writes`]), removes the
    /// files of the directory's previous run that this run did not write, and writes
    /// `manifest.json` listing this run's files.
    /// All of it is one commit ([`RunDir::commit_staged`]): a process killed in the middle
    /// leaves a directory that the next process to open it completes.
    pub fn finish_run(&self) -> Result<()> {
        let written = self.written.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let removals = self
            .previous_manifest()
            .files
            .into_iter()
            .filter(|old| plain_name(old) && !written.contains(old))
            .collect();
        self.stage_writes();
        let manifest = self.manifest_of(written, &Default::default())?;
        self.write_json(MANIFEST_FILE, &manifest, true)?;
        self.commit(removals)
    }

    /// Saves a run's progress: `write` writes its files (staged, [`RunDir::stage_writes`]),
    /// which then go into place with the manifest as [`RunDir::finish_run`] puts them, and
    /// the run's next writes are staged again. The directory then holds an interrupted run,
    /// whole. A save that fails (a full disk) removes the temporaries it had written and
    /// leaves the directory as the last save left it.
    pub fn save_progress(&self, write: impl FnOnce() -> Result<()>) -> Result<()> {
        self.stage_writes();
        let before: Vec<PathBuf> = self.staged_temporaries();
        let saved = write().and_then(|()| self.finish_run());
        if saved.is_err() {
            // Only the save's own: files staged before it (a finished paths.csv) stay.
            if let Some(staged) = self.staged.lock().unwrap_or_else(|p| p.into_inner()).as_mut() {
                staged.retain(|(tmp, _)| {
                    let earlier = before.contains(tmp);
                    if !earlier {
                        let _ = std::fs::remove_file(tmp);
                    }
                    earlier
                });
            }
        }
        self.stage_writes();
        saved
    }

    /// The temporary files staged now.
    fn staged_temporaries(&self) -> Vec<PathBuf> {
        self.staged
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .flatten()
            .map(|(tmp, _)| tmp.clone())
            .collect()
    }

    /// Adds files to the manifest of the run already in this directory (the figures
    /// `ensemble plot` draws).
    pub fn add_to_manifest(&self, paths: &[PathBuf]) -> Result<()> {
        self.record_paths(paths);
        let written = self.written.lock().unwrap_or_else(|p| p.into_inner()).clone();
        if written.is_empty() {
            return Ok(());
        }
        let mut m = self.previous_manifest();
        for n in written {
            if !m.files.contains(&n) {
                m.files.push(n);
            }
        }
        let m = self.manifest_of(m.files, &m.sha256)?;
        self.write_json(MANIFEST_FILE, &m, true)
    }

    /// An existing run directory, for reading; `field` names the argument.
    pub fn open(path: &Path, field: &str) -> Result<RunDir> {
        if !path.is_dir() {
            return Err(Error::invalid(
                field,
                format!("{} is not a directory", path.display()),
                "an existing directory: the --out of a run, a shard, a merge or a sweep",
            ));
        }
        let dir = RunDir::at(path, field, None);
        // A save cut by a kill is completed where no process writes the directory now (its
        // lock is free); under a live writer, or where the file system has no locks to
        // tell, the reader sees what the writer left so far.
        if dir.file(COMMIT_FILE).exists() {
            if let Ok(Some(lock)) = lock_directory(path, field) {
                RunDir::at(path, field, Some(lock)).complete_cut_save()?;
            }
        }
        Ok(dir)
    }

    fn at(path: &Path, field: &str, lock: Option<DirLock>) -> RunDir {
        RunDir {
            path: path.to_path_buf(),
            field: field.into(),
            written: Default::default(),
            staged: Default::default(),
            _lock: lock,
            created: Vec::new(),
        }
    }

    /// An existing run directory to add files to (`ensemble plot`'s figures): as
    /// [`RunDir::open`], holding the directory's lock as [`RunDir::create`] does, so a run
    /// writing it meanwhile is not raced.
    pub fn open_to_add(path: &Path, field: &str) -> Result<RunDir> {
        let mut dir = RunDir::open(path, field)?;
        dir._lock = lock_directory(path, field)?;
        dir.complete_cut_save()?;
        dir.check_owned()?;
        Ok(dir)
    }

    /// True when another process holds this directory's lock: a run writing it (perhaps
    /// with nothing saved there yet).
    pub fn is_being_written(&self) -> bool {
        lock_directory(&self.path, &self.field).is_err()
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

    /// Refuses, before `out` is created, copies of `files` that its disk cannot hold: the
    /// free space of its nearest existing ancestor (nothing refused when unknown). `field`
    /// names `out`, `what` the files and `instead` what to do.
    pub fn check_space_before<'a>(
        out: &Path,
        files: impl IntoIterator<Item = &'a Path>,
        field: &str,
        what: &str,
        instead: &str,
    ) -> Result<()> {
        let need: u64 =
            files.into_iter().map(|f| std::fs::metadata(f).map(|m| m.len()).unwrap_or(0)).sum();
        let abs = std::path::absolute(out).unwrap_or_else(|_| out.to_path_buf());
        let free = abs.ancestors().find(|p| p.exists()).and_then(|p| fs4::available_space(p).ok());
        match free {
            Some(free) if need > free => Err(Error::invalid(
                field,
                format!(
                    "{what} take {} but {} has {} free",
                    crate::error::show_bytes(need),
                    out.display(),
                    crate::error::show_bytes(free)
                ),
                instead,
            )),
            _ => Ok(()),
        }
    }

    /// Writes `name` atomically and records it as this run's (held at its temporary name
    /// until [`RunDir::finish_run`] while [`RunDir::stage_writes`] is on).
    pub fn write(&self, name: &str, bytes: &[u8]) -> Result<()> {
        let path = self.file(name);
        let tmp = write_temporary(&self.field, &path, bytes)?;
        self.put(tmp, path)?;
        if name != MANIFEST_FILE {
            self.record(name);
        }
        Ok(())
    }

    /// Copies `from` into the directory as `name`, atomically, and records it as this
    /// run's (staged as [`RunDir::write`] is).
    pub fn copy_in(&self, from: &Path, name: &str) -> Result<()> {
        let path = self.file(name);
        let tmp = copy_temporary(&self.field, from, &path)?;
        self.put(tmp, path)?;
        self.record(name);
        Ok(())
    }

    /// From now on, holds every file this run writes through the directory ([`RunDir::write`],
    /// [`PathsCsv::finish_in`]) at its temporary name, and renames them all into place in
    /// [`RunDir::finish_run`]: a run whose files cannot all be written (a full disk) leaves
    /// the directory as it was, never the new files beside an earlier run's. A directory
    /// dropped before that removes the temporaries.
    pub fn stage_writes(&self) {
        self.staged.lock().unwrap_or_else(|p| p.into_inner()).get_or_insert_with(Vec::new);
    }

    /// Puts a written temporary file in place: at once, or when staged at
    /// [`RunDir::finish_run`].
    fn put(&self, tmp: PathBuf, path: PathBuf) -> Result<()> {
        match self.staged.lock().unwrap_or_else(|p| p.into_inner()).as_mut() {
            Some(staged) => {
                // A file written again replaces its earlier temporary, which goes.
                if let Some(i) = staged.iter().position(|(_, p)| *p == path) {
                    let (old, _) = staged.remove(i);
                    if old != tmp {
                        let _ = std::fs::remove_file(old);
                    }
                }
                staged.push((tmp, path));
                Ok(())
            }
            None => rename_or_remove(&self.field, &tmp, &path),
        }
    }

    /// Renames the staged files into place ([`RunDir::stage_writes`]) and ends staging, as
    /// one commit ([`RunDir::finish_run`] does it with the manifest; a directory that keeps
    /// none, a merged sweep, on its own).
    pub fn commit_staged(&self) -> Result<()> {
        self.commit(Vec::new())
    }

    /// Puts the staged files in place and then removes `removals`, through `.commit.json`:
    /// written (synced) before the first rename and removed after the last, so a process
    /// killed in between leaves what the next one to open the directory completes
    /// ([`RunDir::complete_cut_save`]). Where `.commit.json` cannot be written (a full
    /// disk) nothing is renamed and the staged files stay staged (the caller's clean-up
    /// removes them); where a rename fails, the commit stays for the next process to
    /// complete.
    fn commit(&self, removals: Vec<String>) -> Result<()> {
        let staged =
            self.staged.lock().unwrap_or_else(|p| p.into_inner()).clone().unwrap_or_default();
        if staged.is_empty() && removals.is_empty() {
            self.staged.lock().unwrap_or_else(|p| p.into_inner()).take();
            return Ok(());
        }
        self.check_same_directory()?;
        let name =
            |p: &Path| p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let commit = Commit {
            renames: staged.iter().map(|(tmp, path)| (name(tmp), name(path))).collect(),
            removals,
        };
        let text = serde_json::to_string(&commit)
            .map_err(|e| self.io(COMMIT_FILE, std::io::Error::other(e)))?;
        write_atomic_as(&self.field, &self.file(COMMIT_FILE), text.as_bytes())?;
        sync_directory(&self.path);
        self.staged.lock().unwrap_or_else(|p| p.into_inner()).take();
        self.apply(&commit)
    }

    /// Refuses to put files into place when the directory at this run's path is no longer
    /// the one it locked (moved away, and another put at its path): its files would land
    /// in that other directory, perhaps another run's.
    fn check_same_directory(&self) -> Result<()> {
        #[cfg(unix)]
        if let Some(lock) = &self._lock {
            use std::os::unix::fs::MetadataExt;
            let held = lock.0.metadata().map_err(|e| self.io(".", e))?;
            if identity(&self.path) != Some((held.dev(), held.ino())) {
                let moved = "the directory was moved or replaced while this process wrote it: nothing more is put into place there";
                return Err(Error::Io {
                    field: self.field.clone(),
                    path: self.path.clone(),
                    err: std::io::Error::other(moved),
                });
            }
        }
        Ok(())
    }

    /// Makes `commit`'s renames (those whose temporary is still there: a cut commit made
    /// the others) and removals, then removes `.commit.json`.
    fn apply(&self, commit: &Commit) -> Result<()> {
        for (tmp, name) in &commit.renames {
            #[cfg(test)]
            cut::before(name);
            let tmp = self.file(tmp);
            if tmp.exists() {
                std::fs::rename(&tmp, self.file(name)).map_err(|e| self.io(name, e))?;
            }
        }
        for old in &commit.removals {
            let _ = std::fs::remove_file(self.file(old));
        }
        sync_directory(&self.path);
        match std::fs::remove_file(self.file(COMMIT_FILE)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(self.io(COMMIT_FILE, e)),
            _ => Ok(()),
        }
    }

    /// Completes the save of a process killed while it put its files in place (the
    /// `.commit.json` it left), so that the directory holds that save whole. Only with the
    /// directory's lock held (or where the file system has none): never a live writer's.
    fn complete_cut_save(&self) -> Result<()> {
        let path = self.file(COMMIT_FILE);
        if !path.exists() {
            return Ok(());
        }
        let text = std::fs::read_to_string(&path).map_err(|e| self.io(COMMIT_FILE, e))?;
        let commit: Commit = serde_json::from_str(&text)
            .map_err(|e| self.malformed(COMMIT_FILE, e.line(), e.to_string()))?;
        let bad = commit
            .renames
            .iter()
            .flat_map(|(t, n)| [t, n])
            .chain(&commit.removals)
            .find(|n| !plain_name(n));
        if let Some(n) = bad {
            return Err(self.malformed(
                COMMIT_FILE,
                1,
                format!("'{n}' is not a file name in the directory"),
            ));
        }
        self.apply(&commit).map_err(|e| {
            Error::invalid(
                &self.field,
                format!("{} holds a save cut off by a kill ({COMMIT_FILE}) that cannot be completed: {e}", self.path.display()),
                "a directory this user can write, so that opening it completes the save",
            )
        })
    }

    /// An I/O error on the directory's file `name`.
    fn io(&self, name: &str, err: std::io::Error) -> Error {
        Error::Io { field: self.field.clone(), path: self.file(name), err }
    }

    /// Writes a JSON file atomically (pretty when `pretty`).
    pub fn write_json<T: serde::Serialize>(
        &self,
        name: &str,
        value: &T,
        pretty: bool,
    ) -> Result<()> {
        let text =
            if pretty { serde_json::to_string_pretty(value) } else { serde_json::to_string(value) };
        let text = text.map_err(|e| Error::Io {
            field: self.field.clone(),
            path: self.file(name),
            err: std::io::Error::other(e),
        })?;
        self.write(name, text.as_bytes())
    }

    /// Reads a file as text.
    pub fn read(&self, name: &str) -> Result<String> {
        let path = self.file(name);
        std::fs::read_to_string(&path).map_err(|source| Error::Read {
            field: self.field.clone(),
            path,
            err: source,
        })
    }

    /// Reads and parses a JSON file; a malformed one is bad input naming the file and line.
    pub fn read_json<T: serde::de::DeserializeOwned>(&self, name: &str) -> Result<T> {
        let text = self.read(name)?;
        serde_json::from_str(&text).map_err(|e| Error::json_file(&self.field, self.file(name), &e))
    }

    fn malformed(&self, name: &str, line: usize, problem: impl Into<String>) -> Error {
        Self::malformed_at(&self.path, &self.field, name, line, problem)
    }

    /// The error for line `line` of file `name` in directory `dir` (named by `field`).
    pub fn malformed_at(
        dir: &Path,
        field: &str,
        name: &str,
        line: usize,
        problem: impl Into<String>,
    ) -> Error {
        Error::FileContent {
            field: field.into(),
            path: dir.join(name),
            line,
            problem: problem.into(),
        }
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

    /// Reads `stats.json`, checking that its numbers are consistent.
    pub fn read_stats(&self) -> Result<Accumulator> {
        let acc: Accumulator = self.read_json(STATS_FILE)?;
        acc.validate(acc.paths).map_err(|e| self.malformed(STATS_FILE, 0, e))?;
        Ok(acc)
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
        let col = |c: &str| {
            header
                .iter()
                .position(|h| *h == c)
                .ok_or_else(|| self.malformed(name, 1, format!("no column '{c}'")))
        };
        let idx = [col("t")?, col("q05")?, col("q25")?, col("q50")?, col("q75")?, col("q95")?];
        let mut rows = Vec::new();
        for (k, line) in lines.enumerate() {
            let fields: Vec<&str> = line.split(',').collect();
            let mut r = [f64::NAN; 6];
            for (slot, &i) in r.iter_mut().zip(&idx) {
                let f =
                    fields.get(i).ok_or_else(|| self.malformed(name, k + 2, "too few columns"))?;
                *slot = if f.is_empty() {
                    f64::NAN
                } else {
                    f.parse().map_err(|_| {
                        self.malformed(name, k + 2, format!("'{f}' is not a number"))
                    })?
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

/// Takes an exclusive advisory lock on the directory `path` itself (no lock file is
/// left behind), held as long as the returned handle: a second process that would write
/// the same directory (two sweeps resuming it at once, two runs given one `--out`) is
/// refused instead of the two overwriting each other's files. None where the directory
/// cannot be opened as a file or its file system has no locks (nothing refused there).
/// The device and inode of the directory at `path` (None where unknown: gone, or not
/// Unix), to tell a directory from another put at its path.
fn identity(path: &Path) -> Option<(u64, u64)> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        std::fs::metadata(path).ok().map(|m| (m.dev(), m.ino()))
    }
    #[cfg(not(unix))]
    {
        let _ = path;
        None
    }
}

fn lock_directory(path: &Path, field: &str) -> Result<Option<DirLock>> {
    let Ok(handle) = std::fs::File::open(path) else { return Ok(None) };
    match handle.try_lock() {
        Ok(()) => Ok(Some(DirLock(handle))),
        Err(std::fs::TryLockError::WouldBlock) => Err(Error::invalid(
            field,
            format!("{} is being written by another ensemble process", path.display()),
            "another directory, or this one once that process has finished (or was stopped)",
        )),
        Err(std::fs::TryLockError::Error(_)) => Ok(None),
    }
}

/// A process killed in the middle of a save, for tests: [`cut::arm`] makes this thread's
/// commit panic before a chosen rename, and the unwinding leaves the directory as a kill
/// there would (the commit's temporaries and `.commit.json` stay; the lock goes).
#[cfg(test)]
pub(crate) mod cut {
    use std::cell::RefCell;

    thread_local!(static AT: RefCell<Option<(String, usize)>> = const { RefCell::new(None) });

    /// Cuts this thread's commit before it renames `name` into place, after `skip` such
    /// renames have gone through.
    pub(crate) fn arm(name: &str, skip: usize) {
        AT.with(|a| *a.borrow_mut() = Some((name.to_string(), skip)));
    }

    pub(super) fn before(name: &str) {
        let hit = AT.with(|a| {
            let mut a = a.borrow_mut();
            match a.as_mut() {
                Some((n, 0)) if n == name => a.take().is_some(),
                Some((n, skip)) if n == name => {
                    *skip -= 1;
                    false
                }
                _ => false,
            }
        });
        if hit {
            panic!("cut before {name} went into place");
        }
    }
}

/// Whether `name` is a plain file name (inside the directory, never a path elsewhere).
fn plain_name(name: &str) -> bool {
    !name.is_empty() && !name.contains(['/', '\\']) && name != ".." && name != "."
}

/// Syncs a directory's entries (its renames) to disk, where the platform can (best effort:
/// the files themselves are synced before they are renamed).
fn sync_directory(path: &Path) {
    if let Ok(d) = std::fs::File::open(path) {
        let _ = d.sync_all();
    }
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, synced, then renamed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_as("--out", path, bytes)
}

fn write_atomic_as(field: &str, path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = write_temporary(field, path, bytes)?;
    rename_or_remove(field, &tmp, path)
}

/// Writes `bytes` to a synced temporary file beside `path` and returns its name; a
/// failed write (a full disk) removes it.
fn write_temporary(field: &str, path: &Path, bytes: &[u8]) -> Result<PathBuf> {
    let tmp = temp_name(path);
    let written = std::fs::File::create(&tmp).and_then(|mut f| {
        f.write_all(bytes)?;
        f.sync_all()
    });
    kept_or_removed(field, tmp, path, written)
}

/// The temporary `tmp` for `path` when it was written whole (`written`), else removed and
/// the error, naming `path`.
fn kept_or_removed(
    field: &str,
    tmp: PathBuf,
    path: &Path,
    written: std::io::Result<()>,
) -> Result<PathBuf> {
    match written {
        Ok(()) => Ok(tmp),
        Err(source) => {
            let _ = std::fs::remove_file(&tmp);
            Err(Error::Io { field: field.into(), path: path.to_path_buf(), err: source })
        }
    }
}

/// Renames `tmp` to `path`, removing `tmp` when that fails.
fn rename_or_remove(field: &str, tmp: &Path, path: &Path) -> Result<()> {
    std::fs::rename(tmp, path).map_err(|source| {
        let _ = std::fs::remove_file(tmp);
        Error::Io { field: field.into(), path: path.to_path_buf(), err: source }
    })
}

/// Copies `from` to a synced temporary file beside `to` and returns its name; a failed
/// copy (a full disk) removes it. `field` names `to` in errors.
fn copy_temporary(field: &str, from: &Path, to: &Path) -> Result<PathBuf> {
    let tmp = temp_name(to);
    let copied = match std::fs::copy(from, &tmp) {
        Ok(_) => std::fs::File::open(&tmp).and_then(|f| f.sync_all()),
        Err(source) if !from.is_file() => {
            return Err(Error::Read { field: field.into(), path: from.to_path_buf(), err: source })
        }
        Err(source) => Err(source),
    };
    kept_or_removed(field, tmp, to, copied)
}

/// The process id in a temporary file's name: `.NAME.PID.tmp` or `.NAME.tmp.PID.EXT`
/// (the figures'), else None.
fn temp_owner(name: &str) -> Option<u32> {
    let parts: Vec<&str> = name.strip_prefix('.')?.split('.').collect();
    let n = parts.len();
    let pid = match parts.as_slice() {
        [.., "tmp"] if n >= 3 => parts[n - 2],
        [.., "tmp", _ext] if n >= 4 => parts[n - 3],
        _ => return None,
    };
    pid.parse().ok()
}

/// Whether process `pid` exists (Linux: /proc; elsewhere assumed alive, so nothing of a
/// running process is ever removed).
fn process_alive(pid: u32) -> bool {
    if Path::new("/proc/self").exists() {
        Path::new(&format!("/proc/{pid}")).exists()
    } else {
        true
    }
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
        let time = show_time(time);
        t += &format!(
            "{time},{n},{},{},{},{},{},{}",
            num(q(0.05)),
            num(q(0.25)),
            num(q(0.5)),
            num(q(0.75)),
            num(q(0.95)),
            num(mean)
        );
        // Of no paths (all failed before this checkpoint) the fraction is undefined: empty.
        for &b in &cp.below {
            t += &format!(",{}", num(if n > 0 { b as f64 / n as f64 } else { f64::NAN }));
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
    header: String,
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

/// Rows copied between two updates of the merge's progress bar.
const ROWS_PER_TICK: u64 = 4096;

impl PathsCsv {
    /// Starts the file with its header.
    pub fn create(path: &Path, eps: &[f64]) -> Result<Self> {
        // Not temp_name(path): a saved copy of the rows so far goes through that one.
        let tmp = temp_name(&path.with_file_name(format!(
            "{}.rows",
            path.file_name().unwrap_or_default().to_string_lossy()
        )));
        let io = |source| Error::Io {
            field: "--save-paths".into(),
            path: path.to_path_buf(),
            err: source,
        };
        let mut w = std::io::BufWriter::new(std::fs::File::create(&tmp).map_err(io)?);
        let header = Self::header(eps);
        w.write_all(header.as_bytes()).map_err(io)?;
        Ok(PathsCsv { tmp, path: path.to_path_buf(), w, header, finished: false })
    }

    /// The header line (with its newline) of a file for thresholds `eps`.
    pub fn header(eps: &[f64]) -> String {
        let mut h = String::from("path,final_phi");
        for &e in eps {
            h += &format!(",hit_time_{}", eps_name(e));
        }
        h + ",min_edge_length,failed\n"
    }

    /// Appends the rows of another `paths.csv` (a shard's), which must have this file's
    /// header and exactly the rows of paths `first .. first + count` in order; `field`
    /// names the part in errors. The rows are copied as they are, so the merged file is
    /// the one a run of all paths writes. `bar`, if any, counts the rows.
    pub fn append_part(
        &mut self,
        part: &Path,
        first: u64,
        count: u64,
        field: &str,
        bar: Option<&indicatif::ProgressBar>,
    ) -> Result<()> {
        self.append_rows(part, first, count, field, bar, true)
    }

    /// Appends the rows of paths `first .. first + count` of an interrupted run's
    /// `paths.csv` (a `--resume`, a shard's rerun, a sweep cell's), as
    /// [`PathsCsv::append_part`] does but for rows after them, which are left out: a save
    /// of its progress cut off between its files ([`RunDir::save_progress`] puts `paths.csv`
    /// in place before the file that says how many paths finished) leaves the rows of
    /// paths that count says nothing of, and they run again.
    pub fn append_saved(&mut self, part: &Path, first: u64, count: u64, field: &str) -> Result<()> {
        self.append_rows(part, first, count, field, None, false)
    }

    fn append_rows(
        &mut self,
        part: &Path,
        first: u64,
        count: u64,
        field: &str,
        bar: Option<&indicatif::ProgressBar>,
        whole: bool,
    ) -> Result<()> {
        use std::io::BufRead;
        let bad = |line: usize, problem: String| Error::FileContent {
            field: field.into(),
            path: part.to_path_buf(),
            line,
            problem,
        };
        let f = std::fs::File::open(part).map_err(|source| Error::Read {
            field: field.into(),
            path: part.to_path_buf(),
            err: source,
        })?;
        let mut r = std::io::BufReader::new(f);
        let mut line = String::new();
        let read = |r: &mut std::io::BufReader<std::fs::File>, line: &mut String| {
            line.clear();
            r.read_line(line).map_err(|source| Error::Read {
                field: field.into(),
                path: part.to_path_buf(),
                err: source,
            })
        };
        read(&mut r, &mut line)?;
        if line != self.header {
            return Err(bad(
                1,
                format!("header '{}', expected '{}'", line.trim_end(), self.header.trim_end()),
            ));
        }
        let out =
            |source| Error::Io { field: "merge OUT".into(), path: self.path.clone(), err: source };
        for k in 0..count {
            if read(&mut r, &mut line)? == 0 || !line.ends_with('\n') {
                return Err(bad(k as usize + 2, format!("ends after {k} of its {count} rows")));
            }
            let path = first + k;
            if line.split(',').next() != Some(path.to_string().as_str()) {
                return Err(bad(k as usize + 2, format!("row {} is not path {path}", k + 1)));
            }
            self.w.write_all(line.as_bytes()).map_err(out)?;
            // Counted in blocks: a bar update per row would cost more than the copy.
            if let Some(bar) = bar.filter(|_| (k + 1) % ROWS_PER_TICK == 0) {
                bar.inc(ROWS_PER_TICK);
            }
        }
        if let Some(bar) = bar {
            bar.inc(count % ROWS_PER_TICK);
        }
        if whole && read(&mut r, &mut line)? != 0 {
            return Err(bad(count as usize + 2, format!("more rows than its {count} paths")));
        }
        Ok(())
    }

    /// Appends a batch.
    pub fn write_batch(&mut self, res: &Resolved, b: &BatchResult) -> Result<()> {
        let mut t = String::new();
        for k in 0..b.n_paths as usize {
            let st = &b.stats[k];
            let failed = st.failed != 0 || !b.final_phi[k].is_finite();
            t += &format!(
                "{},{}",
                b.path_offset as u64 + k as u64,
                if failed { String::new() } else { format!("{:e}", b.final_phi[k]) }
            );
            for e in 0..res.record.eps.len() {
                let h = st.hit_step[e];
                t += &if h == NEVER || failed {
                    ",".to_string()
                } else {
                    format!(",{}", show_time(h as f64 * res.grid.dt))
                };
            }
            t += &format!(",{:e},{}\n", st.min_edge, failed as u8);
        }
        self.w.write_all(t.as_bytes()).map_err(|source| Error::Io {
            field: "--save-paths".into(),
            path: self.path.clone(),
            err: source,
        })
    }

    /// Flushes the rows so far and puts a copy of them in place in `dir` as `name` (at
    /// once, or with the run's other files when `dir` stages its writes): a run's saved
    /// progress ([`RunDir::save_progress`]). The file goes on growing.
    pub fn save_copy_in(&mut self, dir: &RunDir, name: &str) -> Result<()> {
        self.flush(&dir.file(name))?;
        dir.copy_in(&self.tmp, name)
    }

    /// As [`PathsCsv::save_copy_in`], to `path` outside a run directory's bookkeeping (a
    /// stopped sweep cell's rows, kept for its resume), atomically.
    pub fn save_copy_as(&mut self, path: &Path) -> Result<()> {
        self.flush(path)?;
        let tmp = copy_temporary("--save-paths", &self.tmp, path)?;
        rename_or_remove("--save-paths", &tmp, path)
    }

    /// Flushes the rows written so far to the temporary file; `path` names it in errors.
    fn flush(&mut self, path: &Path) -> Result<()> {
        self.w.flush().map_err(|source| Error::Io {
            field: "--save-paths".into(),
            path: path.to_path_buf(),
            err: source,
        })
    }

    /// Flushes and renames the file into place.
    pub fn finish(self) -> Result<()> {
        let path = self.path.clone();
        self.finish_as(&path)
    }

    /// Flushes the file and puts it in place in `dir`, recorded as `name` (at once, or
    /// with the run's other files when `dir` stages its writes).
    pub fn finish_in(mut self, dir: &RunDir, name: &str) -> Result<()> {
        let path = self.path.clone();
        self.flush_synced(&path)?;
        dir.put(self.tmp.clone(), path)?;
        dir.record(name);
        Ok(())
    }

    /// Flushes and renames the file to `path` instead (an interrupted sweep cell's rows,
    /// kept for its resume).
    pub fn finish_as(mut self, path: &Path) -> Result<()> {
        self.flush_synced(path)?;
        rename_or_remove("--save-paths", &self.tmp, path)
    }

    /// Flushes and syncs the temporary file, whose fate is then the caller's (a failure
    /// leaves it to the drop, which removes it); `path` names it in errors.
    fn flush_synced(&mut self, path: &Path) -> Result<()> {
        self.flush(path)?;
        self.w.get_ref().sync_all().map_err(|source| Error::Io {
            field: "--save-paths".into(),
            path: path.to_path_buf(),
            err: source,
        })?;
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

    fn names_in(path: &Path) -> Vec<String> {
        let mut n: Vec<String> = std::fs::read_dir(path)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        n.sort();
        n
    }

    #[test]
    fn opening_what_is_no_directory_names_the_field_and_what_it_may_be() {
        // The readers of runs, shards, merges and sweeps share this check: it said "the
        // --out directory of a run" to `plot` of a sweep's path too.
        let tmp = tempfile::tempdir().unwrap();
        let file = tmp.path().join("file");
        std::fs::write(&file, "").unwrap();
        for path in [tmp.path().join("gone"), file] {
            let e = RunDir::open(&path, "sweep DIR").err().unwrap();
            let text = e.to_string();
            assert!(e.is_bad_input() && text.starts_with("invalid sweep DIR: "), "{text}");
            assert!(
                text.ends_with("is not a directory (allowed: an existing directory: the --out of a run, a shard, a merge or a sweep)"),
                "{text}"
            );
        }
    }

    #[test]
    fn a_directory_is_written_by_one_run_at_a_time() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("run");
        // Made here: a directory a RunDir made goes with it when it is dropped empty.
        std::fs::create_dir(&path).unwrap();
        let first = RunDir::create(&path, "sweep --out").unwrap();
        let e = RunDir::create(&path, "sweep --out").unwrap_err();
        assert!(
            e.is_bad_input()
                && e.to_string().contains("is being written by another ensemble process"),
            "{e}"
        );
        // Readers are not refused, one adding files is, and the lock goes with the writer.
        RunDir::open(&path, "plot DIR").unwrap();
        assert!(RunDir::open_to_add(&path, "plot DIR")
            .unwrap_err()
            .to_string()
            .contains("another ensemble process"));
        drop(first);
        RunDir::create(&path, "sweep --out").unwrap();
        assert_eq!(names_in(&path), Vec::<String>::new(), "no lock file is left");
        // A copy of the handle (as a child process holds between its fork and its exec)
        // does not keep the lock once the writer is done.
        let writer = RunDir::create(&path, "sweep --out").unwrap();
        let copy = writer._lock.as_ref().expect("locked").0.try_clone().unwrap();
        drop(writer);
        RunDir::create(&path, "sweep --out").unwrap();
        drop(copy);
    }

    #[test]
    fn directories_made_for_a_run_that_wrote_nothing_go_with_it() {
        let tmp = tempfile::tempdir().unwrap();
        let deep = tmp.path().join("a").join("b");
        drop(RunDir::create(&deep, "--out").unwrap());
        assert!(!tmp.path().join("a").exists(), "the directories made for nothing stayed");
        let kept = RunDir::create(&deep, "--out").unwrap();
        kept.write("x.txt", b"x").unwrap();
        drop(kept);
        assert!(deep.join("x.txt").exists());
        // A directory that was there stays, empty or not.
        drop(RunDir::create(tmp.path(), "--out").unwrap());
        assert!(tmp.path().exists());
    }

    /// Leaves at `path` a finished run of the files `names`, each holding `old`.
    fn old_run(path: &Path, names: &[&str]) {
        let old = RunDir::create(path, "--out").unwrap();
        for name in names {
            old.write(name, b"old").unwrap();
        }
        old.finish_run().unwrap();
    }

    #[test]
    fn staged_files_go_into_place_together_at_finish_run() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("run");
        old_run(&path, &["a.txt", "b.txt", "c.txt"]);
        let dir = RunDir::create(&path, "--out").unwrap();
        dir.stage_writes();
        dir.write("a.txt", b"new a").unwrap();
        dir.write("b.txt", b"new b").unwrap();
        let rows = dir.paths_csv(&[0.1]).unwrap();
        rows.finish_in(&dir, PATHS_FILE).unwrap();
        // Nothing is in place before finish_run.
        assert_eq!(std::fs::read(path.join("a.txt")).unwrap(), b"old");
        assert!(!path.join(PATHS_FILE).exists());
        dir.finish_run().unwrap();
        assert_eq!(std::fs::read(path.join("a.txt")).unwrap(), b"new a");
        assert_eq!(std::fs::read(path.join("b.txt")).unwrap(), b"new b");
        assert_eq!(
            std::fs::read_to_string(path.join(PATHS_FILE)).unwrap(),
            PathsCsv::header(&[0.1])
        );
        // c.txt was the earlier run's only.
        assert_eq!(names_in(&path), ["a.txt", "b.txt", MANIFEST_FILE, PATHS_FILE]);
    }

    /// A process killed in the middle of a save's renames (before any of its files, or
    /// between any two) leaves the directory that the next process to open it completes:
    /// every file of that save in place, the earlier run's others removed, nothing else.
    /// Under a live writer a reader completes nothing.
    #[test]
    fn a_save_cut_between_its_renames_is_completed_by_the_next_opening() {
        let tmp = tempfile::tempdir().unwrap();
        let names = ["stats.json", "summary.json", MANIFEST_FILE];
        for (k, cut_at) in names.iter().enumerate() {
            for reopen in ["create", "open", "open_to_add", "read_shard"] {
                let path = tmp.path().join(format!("run-{k}-{reopen}"));
                old_run(&path, &["stats.json", "summary.json", "old.txt"]);
                let dir = RunDir::create(&path, "--out").unwrap();
                super::cut::arm(cut_at, 0);
                let cut = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    dir.save_progress(|| {
                        dir.write("stats.json", b"new")?;
                        dir.write("summary.json", b"new")
                    })
                }));
                assert!(cut.is_err(), "the save was cut before {cut_at}");
                drop(dir);
                // Cut: the files before the cut are new, the rest old, the commit left.
                for (j, name) in names[..2].iter().enumerate() {
                    let want: &[u8] = if j < k { b"new" } else { b"old" };
                    assert_eq!(
                        std::fs::read(path.join(name)).unwrap(),
                        want,
                        "{name}, cut before {cut_at}"
                    );
                }
                assert!(path.join(COMMIT_FILE).exists());
                // A reader beside a live writer completes nothing.
                let writer = std::fs::File::open(&path).unwrap();
                writer.try_lock().unwrap();
                RunDir::open(&path, "plot DIR").unwrap();
                assert!(path.join(COMMIT_FILE).exists(), "completed under a live writer");
                writer.unlock().unwrap();
                match reopen {
                    "create" => drop(RunDir::create(&path, "--out").unwrap()),
                    "open" => drop(RunDir::open(&path, "plot DIR").unwrap()),
                    "open_to_add" => drop(RunDir::open_to_add(&path, "plot DIR").unwrap()),
                    // A merge's reading of a shard (this is a run's directory: refused
                    // after the completion).
                    _ => assert!(crate::shard::read_shard(&path)
                        .unwrap_err()
                        .to_string()
                        .contains("not a shard")),
                }
                for name in &names[..2] {
                    assert_eq!(
                        std::fs::read(path.join(name)).unwrap(),
                        b"new",
                        "{name}, cut before {cut_at}, then {reopen}"
                    );
                }
                assert_eq!(
                    names_in(&path),
                    [MANIFEST_FILE, "stats.json", "summary.json"],
                    "cut before {cut_at}, then {reopen}"
                );
                let m: Manifest =
                    serde_json::from_slice(&std::fs::read(path.join(MANIFEST_FILE)).unwrap())
                        .unwrap();
                assert_eq!(m.files, ["stats.json", "summary.json"]);
            }
        }
        // A commit that names a path elsewhere is refused, not followed.
        let path = tmp.path().join("bad");
        std::fs::create_dir(&path).unwrap();
        std::fs::write(path.join(COMMIT_FILE), r#"{"renames":[["../x","y"]],"removals":[]}"#)
            .unwrap();
        let e = RunDir::create(&path, "--out").unwrap_err().to_string();
        assert!(e.contains(COMMIT_FILE) && e.contains("'../x' is not a file name"), "{e}");
        // One that cannot be completed (here its file's place is a directory) says so.
        let path = tmp.path().join("stuck");
        std::fs::create_dir_all(path.join("x/y")).unwrap();
        std::fs::write(path.join(".x.1.tmp"), b"x").unwrap();
        std::fs::write(path.join(COMMIT_FILE), r#"{"renames":[[".x.1.tmp","x"]],"removals":[]}"#)
            .unwrap();
        let e = RunDir::open(&path, "plot DIR").unwrap_err().to_string();
        assert!(
            e.contains("plot DIR")
                && e.contains(
                    "holds a save cut off by a kill (.commit.json) that cannot be completed"
                ),
            "{e}"
        );
    }

    #[test]
    fn a_staged_run_that_fails_to_write_a_file_leaves_the_earlier_run_and_no_temporaries() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("run");
        let old = RunDir::create(&path, "--out").unwrap();
        old.write("a.txt", b"old a").unwrap();
        old.write("b.txt", b"old b").unwrap();
        old.finish_run().unwrap();
        drop(old);
        let before = names_in(&path);
        let dir = RunDir::create(&path, "--out").unwrap();
        dir.stage_writes();
        dir.write("a.txt", b"new a").unwrap();
        // b.txt's temporary cannot be created (as on a full disk, the write fails).
        let blocked = temp_name(&path.join("b.txt"));
        std::fs::create_dir(&blocked).unwrap();
        let e = dir.write("b.txt", b"new b").unwrap_err();
        assert!(e.to_string().contains("b.txt"), "{e}");
        std::fs::remove_dir(&blocked).unwrap();
        drop(dir);
        assert_eq!(names_in(&path), before, "no temporaries, no new files");
        assert_eq!(std::fs::read(path.join("a.txt")).unwrap(), b"old a");
        // Unstaged, a failed write leaves no temporary either.
        let plain = RunDir::create(&path, "--out").unwrap();
        std::fs::create_dir(path.join("d.txt")).unwrap();
        plain.write("d.txt", b"d").unwrap_err();
        assert_eq!(
            names_in(&path),
            ["a.txt", "b.txt", "d.txt", MANIFEST_FILE],
            "only the directory in d.txt's way"
        );
    }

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
        let names: Vec<_> =
            std::fs::read_dir(tmp.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, [PATHS_FILE]);
    }

    #[test]
    fn space_is_checked_before_the_directory_exists() {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path().join("not/yet/there");
        // A sparse file larger than the disk's free space, and a small one.
        let (huge, small) = (tmp.path().join("huge"), tmp.path().join("small"));
        let free = fs4::available_space(tmp.path()).unwrap();
        std::fs::File::create(&huge).unwrap().set_len(free + (1 << 20)).unwrap();
        std::fs::write(&small, "x").unwrap();
        let e = RunDir::check_space_before(
            &out,
            [small.as_path(), huge.as_path()],
            "merge OUT",
            "the files",
            "more disk",
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("invalid merge OUT: the files take")
                && e.contains("not/yet/there has")
                && e.contains("more disk"),
            "{e}"
        );
        assert!(!tmp.path().join("not").exists());
        RunDir::check_space_before(&out, [small.as_path()], "merge OUT", "the files", "more disk")
            .unwrap();
    }

    #[test]
    fn joined_parts_must_have_the_header_and_exactly_their_paths() {
        let tmp = tempfile::tempdir().unwrap();
        let part = tmp.path().join("part.csv");
        let header = PathsCsv::header(&[0.1]);
        let row = |p: u32| format!("{p},1e-1,,2e-2,0\n");
        let join = |text: &str, first: u64, count: u64| {
            std::fs::write(&part, text).unwrap();
            let dir = RunDir::create(&tmp.path().join("out"), "merge OUT").unwrap();
            let mut w = dir.paths_csv(&[0.1]).unwrap();
            w.append_part(&part, first, count, "merge SHARD", None)
                .map(|_| w.finish().unwrap())
                .map_err(|e| e.to_string())
        };
        let good = format!("{header}{}{}", row(5), row(6));
        assert_eq!(join(&good, 5, 2), Ok(()));
        assert_eq!(std::fs::read_to_string(tmp.path().join("out/paths.csv")).unwrap(), good);
        // The progress bar counts every row, also past a block of ROWS_PER_TICK.
        let n = ROWS_PER_TICK + 3;
        std::fs::write(&part, (0..n as u32).map(row).fold(header.clone(), |t, r| t + &r)).unwrap();
        let dir = RunDir::create(&tmp.path().join("out"), "merge OUT").unwrap();
        let mut w = dir.paths_csv(&[0.1]).unwrap();
        let bar = indicatif::ProgressBar::hidden();
        w.append_part(&part, 0, n, "merge SHARD", Some(&bar)).unwrap();
        assert_eq!(bar.position(), n);
        // A part refused at its first row adds none.
        w.append_part(&part, 1, n, "merge SHARD", Some(&bar)).unwrap_err();
        assert_eq!(bar.position(), n);
        drop((w, dir));
        let err = |text: &str, first: u64, count: u64| join(text, first, count).unwrap_err();
        assert!(err(&good.replace("hit_time_0.1", "hit_time_0.2"), 5, 2).contains("line 1: header"));
        assert!(err(&good, 4, 2).contains("line 2: row 1 is not path 4"));
        assert!(err(&good, 5, 3).contains("ends after 2 of its 3 rows"));
        assert!(err(&good, 5, 1).contains("more rows than its 1 paths"));
        // A last row cut off mid-line (a full disk) is not a row.
        assert!(err(&good[..good.len() - 3], 5, 2).contains("line 3: ends after 1 of its 2 rows"));
        // A refused part leaves no paths.csv behind.
        std::fs::remove_file(tmp.path().join("out/paths.csv")).unwrap();
        assert!(err(&good, 5, 3).contains("3 rows") && !tmp.path().join("out/paths.csv").exists());
        // An interrupted run's saved rows: the first ones, those after them left out (a
        // save cut between its files); the same checks otherwise.
        let saved = |first: u64, count: u64| {
            let dir = RunDir::create(&tmp.path().join("out"), "--out").unwrap();
            let mut w = dir.paths_csv(&[0.1]).unwrap();
            w.append_saved(&part, first, count, "--resume")
                .map(|_| w.finish().unwrap())
                .map_err(|e| e.to_string())
        };
        std::fs::write(&part, &good).unwrap();
        assert_eq!(saved(5, 1), Ok(()));
        assert_eq!(
            std::fs::read_to_string(tmp.path().join("out/paths.csv")).unwrap(),
            format!("{header}{}", row(5))
        );
        assert!(saved(5, 3).unwrap_err().contains("ends after 2 of its 3 rows"));
        assert!(saved(6, 1).unwrap_err().contains("row 1 is not path 6"));
    }

    /// A run's saved progress: the staged files in place with the manifest, the rows so
    /// far copied beside the file still being written, and the next writes staged again.
    #[test]
    fn a_save_puts_the_files_so_far_in_place_and_stages_the_rest() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("run");
        let dir = RunDir::create(&path, "--out").unwrap();
        dir.stage_writes();
        let mut rows = dir.paths_csv(&[0.1]).unwrap();
        rows.w.write_all(b"0,1e-1,,2e-2,0\n").unwrap();
        rows.save_copy_in(&dir, PATHS_FILE).unwrap();
        let placed =
            || names_in(&path).into_iter().filter(|n| !n.starts_with('.')).collect::<Vec<_>>();
        dir.save_progress(|| {
            dir.write("summary.json", b"first")?;
            assert!(placed().is_empty(), "{:?}", names_in(&path));
            Ok(())
        })
        .unwrap();
        let first = format!("{}0,1e-1,,2e-2,0\n", PathsCsv::header(&[0.1]));
        assert_eq!(std::fs::read_to_string(path.join(PATHS_FILE)).unwrap(), first);
        assert_eq!(placed(), [MANIFEST_FILE, PATHS_FILE, "summary.json"]);
        // The rows go on; the next writes wait for the run's end.
        rows.w.write_all(b"1,2e-1,,2e-2,0\n").unwrap();
        dir.write("summary.json", b"second").unwrap();
        assert_eq!(std::fs::read(path.join("summary.json")).unwrap(), b"first");
        rows.finish_in(&dir, PATHS_FILE).unwrap();
        // A save that fails (here at its second file) removes its own temporaries, keeps
        // what was staged before it, and leaves the last save in place.
        let failed = dir.save_progress(|| {
            dir.write("stats.json", b"third")?;
            Err(Error::Io {
                field: "--out".into(),
                path: path.join("x"),
                err: std::io::Error::other("disk full"),
            })
        });
        assert!(failed.unwrap_err().to_string().contains("disk full"));
        assert_eq!(std::fs::read(path.join("summary.json")).unwrap(), b"first");
        assert_eq!(
            names_in(&path).iter().filter(|n| n.starts_with('.')).count(),
            2,
            "the staged summary and paths.csv: {:?}",
            names_in(&path)
        );
        dir.finish_run().unwrap();
        assert_eq!(std::fs::read(path.join("summary.json")).unwrap(), b"second");
        assert!(!path.join("stats.json").exists());
        assert_eq!(
            std::fs::read_to_string(path.join(PATHS_FILE)).unwrap(),
            first + "1,2e-1,,2e-2,0\n"
        );
        // A sweep cell's copy goes straight into place.
        let mut cell = PathsCsv::create(&path.join("paths-cell-0.csv"), &[0.1]).unwrap();
        cell.save_copy_as(&path.join("paths-cell-0.partial.csv")).unwrap();
        assert_eq!(
            std::fs::read_to_string(path.join("paths-cell-0.partial.csv")).unwrap(),
            PathsCsv::header(&[0.1])
        );
        drop(cell);
        assert_eq!(
            names_in(&path),
            [MANIFEST_FILE, "paths-cell-0.partial.csv", PATHS_FILE, "summary.json"]
        );
    }
}
