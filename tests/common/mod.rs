//! Helpers shared by the integration tests: running the `ensemble` binary, temporary
//! directories that remove themselves, and a GPU context for the adapter tests.

// Each test crate uses a different subset of these helpers.
#![allow(dead_code)]

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A 40-agent star with `random:3` targets, 8 paths starting 0.01 from them, no noise:
/// its drift linearized at the targets has λ_max = 25.2, so steps from 2/λ_max = 0.0794 on
/// throw every path off the targets (and, long enough, into overflow).
pub const NEAR_STAR: [&str; 12] = [
    "--paths",
    "8",
    "--graph",
    "star",
    "--agents",
    "40",
    "--targets",
    "random:3",
    "--init",
    "gaussian:0.01",
    "--schedule",
    "none",
];

/// Turns Mesa's Vulkan device-select layer off in this test process where there is no
/// desktop session, by the binary's rule
/// ([`formation_ensemble::gpu::context::quiet_device_select_without_session`]), so the
/// in-process GPU tests print no "XDG_RUNTIME_DIR is invalid" lines. It runs before
/// main, while no other thread can read the environment.
#[cfg(feature = "gpu")]
#[ctor::ctor(unsafe)]
fn quiet_device_select_before_main() {
    formation_ensemble::gpu::context::quiet_device_select_without_session();
}

/// Runs the `ensemble` binary with `args`.
pub fn ensemble(args: &[&str]) -> Output {
    ensemble_with_env(args, &[])
}

/// Runs the `ensemble` binary with `args` and extra environment variables.
pub fn ensemble_with_env(args: &[&str], env: &[(&str, &OsStr)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_ensemble"));
    c.args(args);
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("run ensemble")
}

/// Runs the `ensemble` binary, requires success, and returns (stdout, stderr).
pub fn ensemble_ok(args: &[&str]) -> (String, String) {
    let o = ensemble(args);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{args:?}: {err}");
    (out, err)
}

/// Starts the `ensemble` binary, sends it SIGINT (Ctrl-C) after `ms` milliseconds, and
/// returns what it printed and its status.
#[cfg(unix)]
pub fn ensemble_interrupted_after(args: &[&str], ms: u64) -> Output {
    ensemble_signalled(args, &[(ms, libc::SIGINT)])
}

/// Runs `ensemble` and sends it each `(ms, signal)` in turn, `ms` after the one before.
#[cfg(unix)]
pub fn ensemble_signalled(args: &[&str], signals: &[(u64, i32)]) -> Output {
    use std::process::Stdio;
    let child = Command::new(env!("CARGO_BIN_EXE_ensemble"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start ensemble");
    for &(ms, signal) in signals {
        std::thread::sleep(std::time::Duration::from_millis(ms));
        // SAFETY: kill has no memory-safety preconditions; the pid is our own child's.
        unsafe { libc::kill(child.id() as i32, signal) };
    }
    child.wait_with_output().expect("wait for ensemble")
}

/// Runs `ensemble` and sends it `signal` once `ready` (polled every 10 ms with its
/// standard error so far) says so: at a point of the run, not after a guessed time. A run
/// that ends first (or after two minutes) gets no signal, which the caller's checks
/// then catch. Returns what it printed and its status.
#[cfg(unix)]
pub fn ensemble_signalled_when(
    args: &[&str],
    signal: i32,
    mut ready: impl FnMut(&str) -> bool,
) -> Output {
    use std::io::BufRead;
    use std::process::Stdio;
    use std::sync::{Arc, Mutex};
    let mut child = Command::new(env!("CARGO_BIN_EXE_ensemble"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start ensemble");
    let seen = Arc::new(Mutex::new(String::new()));
    let (stderr, into) = (child.stderr.take().expect("piped stderr"), seen.clone());
    let reader = std::thread::spawn(move || {
        let mut r = std::io::BufReader::new(stderr);
        let mut line = String::new();
        while r.read_line(&mut line).is_ok_and(|n| n > 0) {
            into.lock().unwrap().push_str(&line);
            line.clear();
        }
    });
    let start = std::time::Instant::now();
    while child.try_wait().expect("poll ensemble").is_none() && start.elapsed().as_secs() < 120 {
        if ready(&seen.lock().unwrap()) {
            // SAFETY: kill has no memory-safety preconditions; the pid is our own child's.
            unsafe { libc::kill(child.id() as i32, signal) };
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    let out = child.wait_with_output().expect("wait for ensemble");
    reader.join().expect("stderr reader");
    let stderr = seen.lock().unwrap().clone().into_bytes();
    Output { status: out.status, stdout: out.stdout, stderr }
}

/// True when `dir` holds the file `name` being written (its temporary `.NAME.PID.tmp`)
/// with at least `bytes` in it: for a paths file, batches have finished (the writer
/// flushes in blocks of 8 KiB).
pub fn temp_file_growing(dir: &Path, name: &str, bytes: u64) -> bool {
    let prefix = format!(".{name}.");
    std::fs::read_dir(dir).into_iter().flatten().flatten().any(|e| {
        let n = e.file_name().to_string_lossy().into_owned();
        n.starts_with(&prefix)
            && n.ends_with(".tmp")
            && e.metadata().is_ok_and(|m| m.len() >= bytes)
    })
}

/// Runs `ensemble`, requires exit status 2 (bad input) with `needle` in its message, and
/// returns the message.
pub fn bad_input(args: &[&str], needle: &str) -> String {
    let o = ensemble(args);
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(2), "{args:?}: {out}{err}");
    assert!(err.contains(needle), "{args:?}: expected '{needle}' in: {err}");
    err
}

/// Every file in `dir` (not its subdirectories) by name, with its bytes: to compare a
/// directory before and after a command that must leave it as it was.
pub fn dir_contents(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .filter(|e| e.path().is_file())
        .map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap()))
        .collect()
}

/// Copies the files of `from` (not its subdirectories) into a new directory `to`.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for (name, bytes) in dir_contents(from) {
        std::fs::write(to.join(name), bytes).unwrap();
    }
}

/// Standard output and standard error as text.
pub fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// A path inside a fresh temporary directory, removed with everything in it on drop.
pub struct TestDir {
    _root: tempfile::TempDir,
    path: PathBuf,
}

impl std::ops::Deref for TestDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<Path> for TestDir {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

impl TestDir {
    /// The path as an owned `PathBuf`.
    pub fn to_path_buf(&self) -> PathBuf {
        self.path.clone()
    }
}

fn test_root(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("fe-{name}-"))
        .tempdir()
        .expect("create a temporary directory")
}

/// An empty directory that exists.
pub fn tmpdir(name: &str) -> TestDir {
    let root = test_root(name);
    let path = root.path().join(name);
    std::fs::create_dir_all(&path).unwrap();
    TestDir { _root: root, path }
}

/// A path that does not exist yet, in a temporary directory (for outputs the program
/// creates itself).
pub fn tmp_absent(name: &str) -> TestDir {
    let root = test_root(name);
    let path = root.path().join(name);
    TestDir { _root: root, path }
}

/// A context on any adapter (software included): `None`, with the reason printed, when
/// there is none — unless `FORMATION_REQUIRE_GPU` is set (as in CI), which makes that a
/// panic so the GPU tests can never be skipped silently.
#[cfg(feature = "gpu")]
pub fn test_context() -> Option<formation_ensemble::gpu::GpuContext> {
    use formation_ensemble::gpu::{AdapterChoice, GpuContext};
    match GpuContext::new(&AdapterChoice {
        name: std::env::var("FORMATION_ADAPTER").ok(),
        allow_software: true,
    }) {
        Ok(ctx) => Some(ctx),
        Err(e) => {
            if gpu_required() {
                panic!("FORMATION_REQUIRE_GPU is set but no adapter could be used: {e}");
            }
            eprintln!("skipping GPU test: {e}");
            None
        }
    }
}

/// True when `FORMATION_REQUIRE_GPU` is set to something other than empty or 0.
pub fn gpu_required() -> bool {
    std::env::var_os("FORMATION_REQUIRE_GPU").is_some_and(|v| !v.is_empty() && v != "0")
}
