//! The runner end to end: backends agree in distribution, a stopped run keeps what it
//! finished and says so, huge requests are refused before anything is written.

mod common;
#[allow(unused_imports)]
use common::*;

use formation_ensemble::cpu::backend::Precision;
use formation_ensemble::runner::{run, Engine, RunOptions};
use formation_ensemble::scenario::Scenario;
use formation_ensemble::stats::Accumulator;
use std::process::Command;

fn accumulate(engine: &Engine, s: &Scenario) -> Accumulator {
    let res = s.resolve().unwrap();
    run(&res, engine, &RunOptions::default(), &mut |_| Ok(())).unwrap().acc
}

/// Each estimate inside the other's 95% Wilson interval, for every ε.
fn agree(a: &Accumulator, b: &Accumulator) -> bool {
    let inside = |p: f64, ci: (f64, f64)| p >= ci.0 - 1e-12 && p <= ci.1 + 1e-12;
    (0..a.eps.len()).all(|k| {
        let (_, pa, ca) = a.convergence(k);
        let (_, pb, cb) = b.convergence(k);
        inside(pa, cb) && inside(pb, ca)
    })
}

#[test]
fn backends_agree_within_their_confidence_intervals() {
    let s = Scenario {
        paths: 400,
        graph: "star".parse().unwrap(),
        t_end: 1500.0,
        checkpoints: 10,
        eps: vec![0.2, 0.1, 0.05],
        ..Scenario { dt: 0.05, ..Scenario::default() }
    };
    let reference = accumulate(&Engine::Reference, &s);
    let f32_cpu = accumulate(&Engine::Cpu(Precision::F32), &s);
    let f64_cpu = accumulate(&Engine::Cpu(Precision::F64), &s);
    // The fractions are informative (neither 0 nor 1) for at least one ε.
    assert!((0..3).any(|k| reference.convergence(k).1 > 0.05 && reference.convergence(k).1 < 0.95));
    assert!(agree(&f32_cpu, &reference), "cpu f32 vs reference");
    assert!(agree(&f64_cpu, &reference), "cpu f64 vs reference");
    #[cfg(feature = "gpu")]
    if let Some(ctx) = test_context() {
        let gpu = accumulate(&Engine::Gpu(Box::new(ctx)), &s);
        assert!(agree(&gpu, &f32_cpu), "gpu vs cpu");
    }
}

#[test]
#[cfg(unix)]
fn sigterm_and_sighup_stop_a_run_as_ctrl_c_does_and_a_second_signal_at_once() {
    // Ctrl-C; a Slurm time limit and `scancel` send SIGTERM, a closed terminal SIGHUP:
    // the run keeps its finished batches, marked partial, instead of dying with nothing
    // written and a temporary left in --out.
    // Each signal is sent twice at once, as GNU `timeout` does (to the process, then to
    // its process group): one stop, not a second one.
    for signal in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
        let dir = tmp_absent("runner-term");
        let d = dir.display().to_string();
        let o = ensemble_signalled(
            &[
                "--paths",
                "2000000",
                "--batch",
                "64",
                "--t-end",
                "50",
                "--backend",
                "cpu",
                "--quiet",
                "--save-paths",
                "--out",
                &d,
            ],
            &[(1500, signal), (1, signal)],
        );
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "signal {signal}: {err}");
        assert!(err.contains("interrupted"), "{err}");
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap())
                .unwrap();
        assert_eq!(json["run"]["partial"], true);
        let done = json["run"]["paths_completed"].as_u64().unwrap();
        let rows = std::fs::read_to_string(dir.join("paths.csv")).unwrap().lines().count() - 1;
        assert!(done > 0 && done < 2_000_000 && done.is_multiple_of(64), "{done}");
        assert_eq!(rows as u64, done, "paths.csv holds exactly the finished paths");
        let temps: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
            .collect();
        assert!(temps.is_empty(), "{temps:?}");
    }
    // The reference backend stops between paths; with paths of 2e7 steps the first
    // signal waits for one, and a second (more than half a second later, unlike the
    // twin of the first sent at once) ends the process at once (130, not the interrupted
    // run's 1 after its path).
    let o = ensemble_signalled(
        &[
            "--paths",
            "4",
            "--t-end",
            "100000",
            "--backend",
            "reference",
            "--quiet",
            "--checkpoints",
            "10",
        ],
        &[(1000, libc::SIGINT), (1, libc::SIGINT), (700, libc::SIGTERM)],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(130), "{err}");
    assert!(err.contains("interrupted again: stopped at once"), "{err}");
}

#[test]
fn huge_save_paths_request_is_refused_before_running() {
    let dir = tmp_absent("runner-huge");
    let o = Command::new(env!("CARGO_BIN_EXE_ensemble"))
        .args([
            "--paths",
            "4294967295",
            "--save-paths",
            "--out",
            &dir.display().to_string(),
            "--quiet",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--save-paths")
            && err.contains("paths needs about 360 GiB but")
            && err.contains("GiB free"),
        "{err}"
    );
    assert!(!dir.join("summary.json").exists() && !dir.join("paths.csv").exists());
}

/// summary.json without its wall times (which differ between any two runs).
/// A run's `manifest.json` but for `summary.json`'s hash, which covers its wall time.
fn manifest_without_times(dir: &std::path::Path) -> serde_json::Value {
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    json["sha256"].as_object_mut().unwrap().remove("summary.json").expect("summary.json's hash");
    json
}

fn summary_without_times(dir: &std::path::Path) -> serde_json::Value {
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    let run = json["run"].as_object_mut().unwrap();
    run.remove("wall_s");
    run.remove("path_steps_per_s");
    json
}

#[test]
#[cfg(unix)]
fn an_interrupted_run_resumes_to_the_files_of_one_run() {
    stop_and_resume("cpu", true);
}

#[test]
#[cfg(all(unix, feature = "gpu"))]
fn an_interrupted_gpu_run_resumes_to_the_files_of_one_run() {
    if test_context().is_none() {
        return;
    }
    stop_and_resume("gpu", false);
}

/// A run on `backend` stopped by SIGTERM midway, then resumed, against one run of every
/// path; with `refusals`, the resumes that are refused first.
#[cfg(unix)]
fn stop_and_resume(backend: &str, refusals: bool) {
    let (stopped, whole) = (tmp_absent("resume-stopped"), tmp_absent("resume-whole"));
    let (s, w) = (stopped.display().to_string(), whole.display().to_string());
    let args = [
        "--paths",
        "4000",
        "--batch",
        "64",
        "--t-end",
        "100",
        "--backend",
        backend,
        "--save-paths",
        "--quiet",
    ];
    fn with<'a>(args: &[&'a str], out: &'a str, more: &[&'a str]) -> Vec<&'a str> {
        [args, &["--out", out], more].concat()
    }
    // Stopped once batches have finished (their rows reach the disk).
    let o = ensemble_signalled_when(&with(&args, &s, &[]), libc::SIGTERM, |_| {
        temp_file_growing(&stopped, "paths.csv", 8192)
    });
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("(--resume continues it)"), "{err}");
    let done = summary_without_times(&stopped)["run"]["paths_completed"].as_u64().unwrap();
    assert!(
        done > 0 && done < 4000,
        "stopped after {done} paths: choose a run that the signal stops midway"
    );
    // Refused before anything runs, the directory as it was: another scenario (naming
    // the keys), another arithmetic, or paths.csv where the run had none or the other
    // way round.
    if refusals {
        let before = std::fs::read(stopped.join("summary.json")).unwrap();
        let resume = with(&args, &s, &["--resume"]);
        let on_reference: Vec<&str> =
            resume.iter().map(|&a| if a == "cpu" { "reference" } else { a }).collect();
        bad_input(
            &[&resume[..], &["--c2", "0.002"]].concat(),
            "another scenario (c2: 0.001 there, 0.002 here)",
        );
        bad_input(
            &[&resume[..], &["--precision", "f64"]].concat(),
            "holds paths of cpu f32, this run is on cpu f64",
        );
        bad_input(&on_reference, "holds paths of cpu f32, this run is on reference f64");
        let no_paths: Vec<&str> =
            with(&args, &s, &["--resume"]).into_iter().filter(|a| *a != "--save-paths").collect();
        bad_input(
            &no_paths,
            "holds the finished paths' rows in paths.csv, and this run is without --save-paths",
        );
        assert_eq!(
            std::fs::read(stopped.join("summary.json")).unwrap(),
            before,
            "a refused resume changed the run"
        );
        // Without --resume, a copy is replaced by a run of every path, with a note saying so.
        let copy = tmp_absent("resume-replaced");
        let c = copy.display().to_string();
        copy_dir(&stopped, &copy);
        let loud: Vec<&str> =
            with(&args, &c, &[]).into_iter().filter(|a| *a != "--quiet").collect();
        let (_, err) = ensemble_ok(&loud);
        let says = format!("holds an interrupted run of this scenario ({done} of 4000 paths finished); this run replaces it and runs every path (--resume continues it instead)");
        assert!(err.contains(&says), "{err}");
        assert_eq!(summary_without_times(&copy)["run"]["paths_completed"], 4000);
        let (_, err) = ensemble_ok(&loud);
        assert!(
            !err.contains("interrupted run"),
            "a complete run is replaced without a note: {err}"
        );
    }
    // Resumed: the files of one uninterrupted run, byte for byte (summary.json but for
    // its wall time), whatever the batches in between.
    let (resumed, _) = ensemble_ok(&with(&args, &s, &["--resume"]));
    let (one, _) = ensemble_ok(&with(&args, &w, &[]));
    let no_wall =
        |t: &str| t.lines().filter(|l| !l.starts_with("paths:")).collect::<Vec<_>>().join("\n");
    assert_eq!(no_wall(&resumed), no_wall(&one));
    for f in ["paths.csv", "stats.json", "timeseries.csv", "formation.json"] {
        assert!(
            std::fs::read(stopped.join(f)).unwrap() == std::fs::read(whole.join(f)).unwrap(),
            "{f} differs"
        );
    }
    assert_eq!(summary_without_times(&stopped), summary_without_times(&whole));
    assert_eq!(summary_without_times(&stopped)["run"]["partial"], false);
    // Complete now: resumed without --save-paths, it is kept with its paths.csv.
    let no_paths: Vec<&str> =
        with(&args, &s, &["--resume"]).into_iter().filter(|a| *a != "--save-paths").collect();
    ensemble_ok(&no_paths);
    assert!(
        std::fs::read(stopped.join("paths.csv")).unwrap()
            == std::fs::read(whole.join("paths.csv")).unwrap()
    );
}

/// A run killed outright (SIGKILL: no handler runs, as when a node is lost or the OOM
/// killer ends it) keeps what its last save of progress held: an interrupted run, which
/// `--resume` continues to the files of one run; and the saves change nothing in what a
/// run writes.
#[test]
#[cfg(unix)]
fn a_run_killed_outright_keeps_its_last_save_and_resume_continues_it() {
    use std::os::unix::process::ExitStatusExt;
    let (killed, whole) = (tmp_absent("killed"), tmp_absent("killed-whole"));
    let (k, w) = (killed.display().to_string(), whole.display().to_string());
    let args = [
        "--paths",
        "4000",
        "--batch",
        "64",
        "--t-end",
        "100",
        "--backend",
        "cpu",
        "--save-paths",
        "--quiet",
    ];
    fn at<'a>(args: &[&'a str], out: &'a str, more: &[&'a str]) -> Vec<&'a str> {
        [args, &["--out", out], more].concat()
    }
    // Saved after every batch, killed once a save is in place.
    let o = ensemble_signalled_when(&at(&args, &k, &["--save-every", "0"]), libc::SIGKILL, |_| {
        killed.join("summary.json").exists()
    });
    assert_eq!(
        o.status.signal(),
        Some(libc::SIGKILL),
        "the run ended before the kill: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let saved = summary_without_times(&killed);
    let done = saved["run"]["paths_completed"].as_u64().unwrap();
    assert_eq!(saved["run"]["partial"], true);
    assert!(
        done > 0 && done < 4000 && done.is_multiple_of(64),
        "saved after {done} paths: choose a run the kill stops midway"
    );
    // At least those paths' rows (a save cut between its files holds some more).
    let rows =
        std::fs::read_to_string(killed.join("paths.csv")).unwrap().lines().count() as u64 - 1;
    assert!(rows >= done, "{rows} rows for {done} paths");
    // Resumed: the files of one run that was neither killed nor saved, byte for byte
    // (summary.json but for its wall time), and no temporary of the killed one left.
    let (resumed, _) = ensemble_ok(&at(&args, &k, &["--resume"]));
    let (one, _) = ensemble_ok(&at(&args, &w, &["--save-every", "1e9"]));
    let no_wall =
        |t: &str| t.lines().filter(|l| !l.starts_with("paths:")).collect::<Vec<_>>().join("\n");
    assert_eq!(no_wall(&resumed), no_wall(&one));
    for f in ["paths.csv", "stats.json", "timeseries.csv", "formation.json"] {
        assert!(
            std::fs::read(killed.join(f)).unwrap() == std::fs::read(whole.join(f)).unwrap(),
            "{f} differs"
        );
    }
    assert_eq!(summary_without_times(&killed), summary_without_times(&whole));
    assert_eq!(manifest_without_times(&killed), manifest_without_times(&whole));
    assert_eq!(
        dir_contents(&killed).keys().collect::<Vec<_>>(),
        dir_contents(&whole).keys().collect::<Vec<_>>()
    );
    // A run saved after every batch and never killed writes the same files.
    let (saving, _) = ensemble_ok(&at(&args, &k, &["--save-every", "0"]));
    assert_eq!(no_wall(&saving), no_wall(&one));
    for f in ["paths.csv", "stats.json", "timeseries.csv", "formation.json"] {
        assert!(
            std::fs::read(killed.join(f)).unwrap() == std::fs::read(whole.join(f)).unwrap(),
            "{f} differs"
        );
    }
    assert_eq!(summary_without_times(&killed), summary_without_times(&whole));
}

/// A run killed outright during its step-size check keeps the finished run, saved before
/// the check began; `--resume --dt-check` adds the check.
#[test]
#[cfg(unix)]
fn a_run_killed_in_its_step_size_check_keeps_the_finished_run() {
    use std::os::unix::process::ExitStatusExt;
    let dir = tmp_absent("check-killed");
    let d = dir.display().to_string();
    let args = [
        "--paths",
        "20000",
        "--t-end",
        "100",
        "--dt",
        "0.05",
        "--backend",
        "cpu",
        "--dt-check",
        "--out",
        &d,
    ];
    let o = ensemble_signalled_when(&args, libc::SIGKILL, |err| {
        err.contains("step-size check: rerunning")
    });
    assert_eq!(o.status.signal(), Some(libc::SIGKILL), "{}", String::from_utf8_lossy(&o.stderr));
    let summary = summary_without_times(&dir);
    assert_eq!(
        (summary["run"]["paths_completed"].as_u64(), summary["run"]["partial"].as_bool()),
        (Some(20000), Some(false))
    );
    assert!(summary["dt_check"].is_null());
    let (again, _) = ensemble_ok(&[&args[..], &["--resume", "--quiet"]].concat());
    assert!(again.contains("step-size check: dt = 0.05 against dt/2 = 0.025"), "{again}");
    assert!(summary_without_times(&dir)["dt_check"].is_object());
}

/// A complete run resumed with a larger --paths runs only the paths it lacks, to the
/// files of one run of them all; a --paths no larger than its finished paths is refused,
/// the run as it was.
#[test]
fn resuming_with_more_paths_adds_them_to_the_files_of_one_run() {
    let (grown, whole) = (tmp_absent("resume-more"), tmp_absent("resume-more-whole"));
    let (g, w) = (grown.display().to_string(), whole.display().to_string());
    let args = |paths: &'static str, out: &str| -> Vec<String> {
        [
            "--paths",
            paths,
            "--t-end",
            "20",
            "--dt",
            "0.05",
            "--backend",
            "cpu",
            "--save-paths",
            "--out",
            out,
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let run = |a: Vec<String>, more: &[&str]| {
        let mut v: Vec<&str> = a.iter().map(String::as_str).collect();
        v.extend(more);
        ensemble_ok(&v)
    };
    run(args("300", &g), &["--quiet"]);
    let (grown_text, err) = run(args("700", &g), &["--resume"]);
    assert!(
        err.contains("resuming: 300 of 700 paths had finished (in a run of 300 paths, --paths 700 here); running the other 400 paths"),
        "{err}"
    );
    let (one, _) = run(args("700", &w), &["--quiet"]);
    let no_wall =
        |t: &str| t.lines().filter(|l| !l.starts_with("paths:")).collect::<Vec<_>>().join("\n");
    assert_eq!(no_wall(&grown_text), no_wall(&one));
    for f in ["paths.csv", "stats.json", "timeseries.csv", "formation.json"] {
        assert!(
            std::fs::read(grown.join(f)).unwrap() == std::fs::read(whole.join(f)).unwrap(),
            "{f} differs"
        );
    }
    assert_eq!(summary_without_times(&grown), summary_without_times(&whole));
    let before = std::fs::read(grown.join("summary.json")).unwrap();
    let fewer: Vec<String> = args("500", &g).into_iter().chain(["--resume".to_string()]).collect();
    bad_input(
        &fewer.iter().map(String::as_str).collect::<Vec<_>>(),
        "holds 700 finished paths of a run of 700, and this run asks for 500 paths (allowed: --paths 700 (the run it continues) or any number above 700",
    );
    assert_eq!(
        std::fs::read(grown.join("summary.json")).unwrap(),
        before,
        "a refused resume changed the run"
    );
    // The merge of a job's shards is such a run too.
    let merged = tmp_absent("resume-more-merged");
    let m = merged.display().to_string();
    let shard_dirs: Vec<_> = (0..2).map(|k| tmp_absent(&format!("resume-more-shard{k}"))).collect();
    let shards: Vec<String> = shard_dirs.iter().map(|d| d.display().to_string()).collect();
    for (k, d) in shards.iter().enumerate() {
        run(args("300", d), &["--quiet", "--shard", &format!("{k}/2")]);
    }
    ensemble_ok(&["merge", "--quiet", &m, &shards[0], &shards[1]]);
    run(args("700", &m), &["--quiet", "--resume"]);
    for f in ["paths.csv", "stats.json", "timeseries.csv", "formation.json"] {
        assert!(
            std::fs::read(merged.join(f)).unwrap() == std::fs::read(whole.join(f)).unwrap(),
            "merged, then resumed: {f} differs"
        );
    }
    // Without --resume, a larger run replaces it, after a note of what --resume keeps.
    let (_, err) = run(args("1000", &g), &[]);
    assert!(
        err.contains("holds a run of this scenario with --paths 700 (700 finished); this run replaces it and runs every path (--resume instead keeps those and runs the other 300)"),
        "{err}"
    );
    assert_eq!(summary_without_times(&grown)["run"]["paths_completed"], 1000);
}

#[test]
fn resuming_a_complete_run_keeps_it_and_adds_a_missing_step_size_check() {
    let dir = tmp_absent("resume-complete");
    let d = dir.display().to_string();
    let args = [
        "--paths",
        "300",
        "--t-end",
        "20",
        "--dt",
        "0.05",
        "--backend",
        "cpu",
        "--quiet",
        "--out",
        &d,
    ];
    let (first, _) = ensemble_ok(&args);
    let stats = std::fs::read(dir.join("stats.json")).unwrap();
    let summary = summary_without_times(&dir);
    // Nothing runs again: the same summary printed, the same files.
    let (again, err) = ensemble_ok(&[&args[..], &["--resume"]].concat());
    assert_eq!(again, first);
    assert!(err.is_empty(), "{err}");
    assert_eq!(std::fs::read(dir.join("stats.json")).unwrap(), stats);
    // paths.csv for a complete run without one needs its paths run again.
    bad_input(
        &[&args[..], &["--resume", "--save-paths"]].concat(),
        "holds no paths.csv of the finished paths",
    );
    // --dt-check adds the check the run lacked, and keeps every file of the run.
    let (checked, _) = ensemble_ok(&[&args[..], &["--resume", "--dt-check"]].concat());
    assert!(checked.starts_with(&first) && checked.contains("dt/2"), "{checked}");
    let mut with_check = summary_without_times(&dir);
    assert!(with_check["dt_check"].is_object());
    with_check["dt_check"] = serde_json::Value::Null;
    assert_eq!(with_check, summary);
    for f in ["stats.json", "timeseries.csv", "formation.json"] {
        assert!(dir.join(f).exists(), "{f} removed");
    }
    // And an empty directory runs every path.
    let fresh = tmp_absent("resume-fresh");
    let f = fresh.display().to_string();
    let (all, _) = ensemble_ok(&[
        "--paths",
        "300",
        "--t-end",
        "20",
        "--dt",
        "0.05",
        "--backend",
        "cpu",
        "--quiet",
        "--out",
        &f,
        "--resume",
    ]);
    assert_eq!(
        all.lines().filter(|l| !l.starts_with("paths:")).collect::<Vec<_>>(),
        first.lines().filter(|l| !l.starts_with("paths:")).collect::<Vec<_>>()
    );
}

#[test]
#[cfg(unix)]
fn a_stop_during_the_step_size_check_keeps_the_finished_run() {
    let dir = tmp_absent("check-stopped");
    let d = dir.display().to_string();
    let args = [
        "--paths",
        "20000",
        "--t-end",
        "100",
        "--dt",
        "0.05",
        "--backend",
        "cpu",
        "--dt-check",
        "--out",
        &d,
    ];
    let o = ensemble_signalled_when(&args, libc::SIGTERM, |err| {
        err.contains("step-size check: rerunning")
    });
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("interrupted during the step-size check: the run is written without it (--resume --dt-check adds it)"), "{err}");
    let summary = summary_without_times(&dir);
    assert_eq!(
        (summary["run"]["paths_completed"].as_u64(), summary["run"]["partial"].as_bool()),
        (Some(20000), Some(false))
    );
    assert!(summary["dt_check"].is_null());
    assert!(out.contains("convergence") && !out.contains("step-size check"), "{out}");
    // --resume --dt-check runs the check alone and adds it.
    let (again, _) = ensemble_ok(&[&args[..], &["--resume", "--quiet"]].concat());
    assert!(again.contains("step-size check: dt = 0.05 against dt/2 = 0.025"), "{again}");
    let mut checked = summary_without_times(&dir);
    assert!(checked["dt_check"].is_object());
    checked["dt_check"] = serde_json::Value::Null;
    assert_eq!(checked, summary);
}

/// Φ is recorded at T also where the checkpoint spacing does not divide the steps (10
/// steps, 3 checkpoints: steps 0, 3, 6, 9 and 10): on every CPU engine the last
/// checkpoint is each path's Φ(T), the lane kernel's the twin's bits, and the run's
/// `timeseries.csv` ends at T with the summary's fractions.
#[test]
fn the_time_series_ends_at_t_where_the_checkpoints_do_not_divide_the_steps() {
    use formation_ensemble::cpu::backend::{CpuKernel, ReferenceKernel, TwinKernel};
    use formation_ensemble::kernel::{drive_all, PathKernel};
    let s = Scenario {
        paths: 20,
        t_end: 0.5,
        dt: 0.05,
        checkpoints: 3,
        init: "gaussian:0.3".parse().unwrap(),
        ..Scenario::default()
    };
    let res = s.resolve().unwrap();
    assert_eq!((res.grid.steps, res.grid.checkpoint_every, res.grid.n_checkpoints()), (10, 3, 5));
    assert_eq!((0..5).map(|k| res.grid.checkpoint_step(k)).collect::<Vec<_>>(), [0, 3, 6, 9, 10]);
    // Where the spacing divides the steps, no checkpoint is added.
    let even = Scenario { checkpoints: 5, ..s.clone() }.resolve().unwrap();
    assert_eq!((even.grid.n_checkpoints(), even.grid.checkpoint_step(5)), (6, 10));
    let kernels: Vec<(&str, Box<dyn PathKernel>)> = vec![
        ("cpu f32", Box::new(CpuKernel::new(&res, Precision::F32).unwrap())),
        ("cpu f64", Box::new(CpuKernel::new(&res, Precision::F64).unwrap())),
        ("twin", Box::new(TwinKernel)),
        ("reference", Box::new(ReferenceKernel)),
    ];
    let mut phis = Vec::new();
    for (name, mut kernel) in kernels {
        let batches = drive_all(&res, kernel.as_mut(), Some(8)).unwrap();
        let mut phi: Vec<f32> = Vec::new();
        for b in &batches {
            for p in 0..b.n_paths as usize {
                let ck = &b.phi[p * 5..(p + 1) * 5];
                let at_t = b.final_phi[p];
                assert!(
                    (ck[4] as f64 - at_t).abs() <= 1e-6 * at_t,
                    "{name}: path {p}: Φ(T) {at_t} but the last checkpoint {}",
                    ck[4]
                );
                assert_ne!(ck[3], ck[4], "{name}: the last checkpoint repeats step 9's");
            }
            phi.extend(&b.phi);
        }
        phis.push(phi);
    }
    assert!(phis[0] == phis[2], "the lane kernel and the twin differ");
    // A formation the lane kernel runs from run-time tables, and its large twin.
    let big = Scenario {
        graph: "circle".parse().unwrap(),
        agents: Some(40),
        targets: "polygon".parse().unwrap(),
        init: "gaussian:0.1".parse().unwrap(),
        ..s.clone()
    }
    .resolve()
    .unwrap();
    assert_eq!(big.grid.n_checkpoints(), 5);
    for (name, mut kernel) in [
        ("cpu f32", Box::new(CpuKernel::new(&big, Precision::F32).unwrap()) as Box<dyn PathKernel>),
        ("twin", Box::new(TwinKernel)),
    ] {
        for b in drive_all(&big, kernel.as_mut(), Some(8)).unwrap() {
            for p in 0..b.n_paths as usize {
                let (last, at_t) = (b.phi[p * 5 + 4] as f64, b.final_phi[p]);
                assert!(
                    (last - at_t).abs() <= 1e-6 * at_t && b.phi[p * 5 + 3] != b.phi[p * 5 + 4],
                    "{name}, 40 agents: Φ(T) {at_t}, last checkpoint {last}"
                );
            }
        }
    }
    let dir = tmp_absent("ends-at-t");
    let d = dir.display().to_string();
    ensemble_ok(&[
        "--paths",
        "20",
        "--t-end",
        "0.5",
        "--dt",
        "0.05",
        "--checkpoints",
        "3",
        "--init",
        "gaussian:0.3",
        "--eps",
        "1,0.5",
        "--out",
        &d,
        "--save-paths",
    ]);
    let csv = std::fs::read_to_string(dir.join("timeseries.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv.lines().skip(1).map(|l| l.split(',').collect()).collect();
    // The times as the user's grid has them (3 × 0.05 is 0.15000000000000002 in doubles).
    let t: Vec<&str> = rows.iter().map(|r| r[0]).collect();
    assert_eq!(t, ["0", "0.15", "0.3", "0.45", "0.5"], "{csv}");
    // So are the paths' first times below ε: steps of 0.05, at most two decimals.
    let paths = std::fs::read_to_string(dir.join("paths.csv")).unwrap();
    let hits: Vec<&str> = paths
        .lines()
        .skip(1)
        .flat_map(|l| l.split(',').skip(2).take(2))
        .filter(|h| !h.is_empty())
        .collect();
    assert!(!hits.is_empty(), "{paths}");
    for h in hits {
        let steps = (h.parse::<f64>().unwrap() / 0.05).round() as u64;
        assert_eq!(h, format!("{}", steps as f64 / 20.0), "{paths}");
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    for (k, c) in summary["convergence"].as_array().unwrap().iter().enumerate() {
        let at_t: f64 = rows[4][8 + k].parse().unwrap();
        assert_eq!(at_t, c["probability"].as_f64().unwrap(), "ε = {}: {csv}", c["eps"]);
    }
    // The check has teeth: the fractions at T are neither 0 nor 1.
    assert!(
        rows[4][8..].iter().all(|f| f.parse::<f64>().is_ok_and(|f| f > 0.0 && f < 1.0)),
        "{csv}"
    );
}

#[test]
fn a_resume_refuses_a_run_whose_input_file_reads_otherwise_now() {
    let dir = tmpdir("resume-inputs");
    let (init, out) = (dir.join("a0.txt"), dir.join("run"));
    let a0 = "-1 0.5\n1 0.5\n1.2 -0.3\n0.1 -1\n-1.3 0.3\n";
    std::fs::write(&init, a0).unwrap();
    let spec = format!("file:{}", init.display());
    let o = out.display().to_string();
    let args = [
        "--init",
        spec.as_str(),
        "--recentre",
        "--paths",
        "40",
        "--t-end",
        "5",
        "--backend",
        "cpu",
        "--quiet",
        "--out",
        o.as_str(),
    ];
    ensemble_ok(&args);
    let before = dir_contents(&out);
    let summary: serde_json::Value = serde_json::from_slice(&before["summary.json"]).unwrap();
    assert_eq!(summary["inputs"][0]["key"], "init");
    let resume = [&args[..], &["--resume"]].concat();
    // Another a(0) under the same name: its paths are not this run's.
    std::fs::write(&init, a0.replace("0.1 -1", "0.1 -1.5")).unwrap();
    let err = bad_input(&resume, "holds a run of these options whose input files read otherwise");
    assert!(err.contains(&format!("--init {spec}: values ")) && err.contains(" there, "), "{err}");
    assert_eq!(dir_contents(&out), before, "a refused resume changed the run");
    // The same values with a comment: the run it was, kept as it is.
    std::fs::write(&init, format!("# INIT\n{a0}")).unwrap();
    ensemble_ok(&resume);
    assert_eq!(dir_contents(&out)["stats.json"], before["stats.json"]);
    // A scenario of no input file records none.
    let plain = dir.join("plain").display().to_string();
    ensemble_ok(&["--paths", "8", "--t-end", "1", "--backend", "cpu", "--quiet", "--out", &plain]);
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("plain/summary.json")).unwrap()).unwrap();
    assert!(s.get("inputs").is_none(), "{s}");
}

/// A run writes only into the directory it locked: moved away while it runs, and another
/// directory put at its path, the run fails at its next commit (status 1, saying so)
/// instead of putting its files into the directory now at the path, and leaves nothing
/// there; the moved directory keeps the last save.
#[test]
#[cfg(unix)]
fn a_run_whose_directory_is_moved_away_writes_nothing_into_the_one_now_there() {
    let base = tmpdir("moved-away");
    let (out, moved) = (base.join("out"), base.join("moved"));
    let o = out.display().to_string();
    let args = [
        "--paths",
        "20000",
        "--batch",
        "64",
        "--t-end",
        "500",
        "--backend",
        "cpu",
        "--quiet",
        "--save-every",
        "0",
        "--out",
        &o,
    ];
    // Signal 0 is no signal: the move is the point.
    let done = ensemble_signalled_when(&args, 0, |_| {
        let saved = out.join("summary.json").exists();
        if saved {
            std::fs::rename(&out, &moved).unwrap();
            std::fs::create_dir(&out).unwrap();
        }
        saved
    });
    let err = String::from_utf8_lossy(&done.stderr);
    assert!(
        moved.join("summary.json").exists(),
        "the run ended before its directory was moved: {err}"
    );
    assert_eq!(done.status.code(), Some(1), "{err}");
    assert!(err.contains("moved or replaced"), "{err}");
    let left: Vec<_> = std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert!(left.is_empty(), "files put into the directory now at the path: {left:?}");
}

/// `plot` of a directory a run is writing before its first save says so (it said the
/// directory held neither a run nor a sweep).
#[test]
#[cfg(unix)]
fn plot_of_a_run_before_its_first_save_says_it_is_being_written() {
    let dir = tmp_absent("plot-before-save");
    let d = dir.display().to_string();
    let args = [
        "--paths",
        "20000",
        "--t-end",
        "500",
        "--backend",
        "cpu",
        "--save-every",
        "1e9",
        "--out",
        &d,
    ];
    let mut said = None;
    let o = ensemble_signalled_when(&args, libc::SIGTERM, |err| {
        if !err.contains("running") {
            return false;
        }
        said = Some(ensemble(&["plot", &d]));
        true
    });
    let plot = said.expect("the run ended before it was plotted");
    let (_, err) = text(&plot);
    assert_eq!(plot.status.code(), Some(2), "{err}");
    assert!(
        err.contains(
            "is being written by another ensemble process, which has saved nothing there yet"
        ),
        "{err}"
    );
    assert_ne!(o.status.code(), Some(0), "the run was stopped");
}
